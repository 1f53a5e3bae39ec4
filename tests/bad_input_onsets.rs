//! Onset times on the file's own clock (rounded, jittered, offset stamps,
//! every format, resampled, sharded, the monitor), a still quantized or
//! clipped sensor (no invented collisions), and a file failing part-way
//! (its earlier collisions kept, one input or several): cases 1–3. The
//! other bad inputs of this area are in `bad_input_onsets_inputs.rs`.

mod common;
mod onsets;

use std::path::PathBuf;

use common::bad_input::gru_weights;
use common::cli::{rlcnn, s, stderr, stdout};
use onsets::*;
use rlcnn::core::rng::SplitMix64;

#[test]
fn case01_onset_times_are_the_recorded_stamp_less_the_first_on_long_rounded_jittered_and_offset_files(
) {
    let dir = tempfile::tempdir().unwrap();
    // 170 s at 1 500 Hz, collisions at 20 s and 160 s.
    let planted = [30_000, 240_000];
    let samples = noisy(255_000, &planted, 1);
    let jitter: Vec<f64> = {
        let mut rng = SplitMix64::new(7);
        (0..samples.len())
            .map(|_| rng.uniform_in(-30e-6, 30e-6))
            .collect()
    };
    let variants: Vec<(&str, TimeText)> = vec![
        ("rounded", Box::new(rounded(0.0))),
        ("offset", Box::new(rounded(100.0))),
        (
            "jittered",
            Box::new(move |i| format!("{:.6}", 100.0 + i as f64 / RATE + jitter[i])),
        ),
        ("epoch", Box::new(rounded(1.7e9))),
    ];
    for (name, time_text) in &variants {
        let path = dir.path().join(format!("{name}.csv"));
        let stamps = write_csv(&path, &samples, time_text.as_ref());
        let run = segment(dir.path(), name, &[&path], &[]);
        assert_eq!(run.code(), Some(0), "{name}: {}", run.err());
        assert_found(&run.rows, &planted);
        for row in &run.rows {
            let want = expected_time(&stamps, row.onset_sample);
            // Written with 6 decimals: within a microsecond.
            assert!(
                (row.onset_time_s - want).abs() <= 1e-6,
                "{name}: onset at sample {} reported at {} s, its stamp is {want} s after the first",
                row.onset_sample,
                row.onset_time_s
            );
        }
    }
}

#[test]
fn case01_the_rate_of_rounded_stamps_is_measured_without_their_rounding_bias() {
    use rlcnn::pipeline::recording::{CsvColumns, CsvSource, SampleSource};
    let dir = tempfile::tempdir().unwrap();
    let samples = noisy(6_000, &[], 2);
    for offset in [0.0, 100.0, 1.7e9] {
        let path = dir.path().join("r.csv");
        write_csv(&path, &samples, &rounded(offset));
        let source = CsvSource::open(&path, &CsvColumns::default()).unwrap();
        let rate = source.sample_rate_hz();
        // The median step (0.000667 s) said 1 499.25 Hz, 500 ppm off.
        assert!(
            (rate / RATE - 1.0).abs() < 2e-6,
            "offset {offset}: measured {rate} Hz"
        );
    }
}

#[test]
fn case01_every_format_and_a_resampled_recording_report_the_recorded_time() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [3_000, 80_000];
    let samples = noisy(90_000, &planted, 3);
    // Stamps from 100 s, jittered by up to ±30 µs (a real clock).
    let mut rng = SplitMix64::new(11);
    let stamps: Vec<f64> = (0..samples.len())
        .map(|i| 100.0 + i as f64 / RATE + rng.uniform_in(-30e-6, 30e-6))
        .collect();
    let check = |name: &str, run: &Run, stamp_of: &dyn Fn(usize) -> f64, tolerance: f64| {
        assert_eq!(run.code(), Some(0), "{name}: {}", run.err());
        assert_found(&run.rows, &planted);
        for row in &run.rows {
            let want = stamp_of(row.onset_sample) - stamp_of(0);
            assert!(
                (row.onset_time_s - want).abs() <= tolerance,
                "{name}: onset at sample {} reported at {} s, its stamp is {want} s after the first",
                row.onset_sample,
                row.onset_time_s
            );
        }
    };
    let mcap = dir.path().join("rec.mcap");
    write_mcap(&mcap, &samples, &stamps);
    let run = segment(dir.path(), "mcap", &[&mcap], &[]);
    // Stamps as whole nanoseconds, printed with 6 decimals.
    check("mcap", &run, &|n| stamps[n], 1.5e-6);
    let parquet = dir.path().join("rec.parquet");
    let times: Vec<Option<f64>> = stamps.iter().map(|&t| Some(t)).collect();
    write_parquet(&parquet, &samples, &times);
    let run = segment(dir.path(), "parquet", &[&parquet], &[]);
    check("parquet", &run, &|n| stamps[n], 1e-6);
    // NPY has no time column: the onset sample over --rate-hz.
    let npy = dir.path().join("rec.npy");
    let values: Vec<f64> = samples.iter().flatten().map(|&v| v as f64).collect();
    common::cli::write_f64_npy(&npy, &[samples.len() as u64, 6], &values);
    let run = segment(dir.path(), "npy", &[&npy], &["--rate-hz", "1500"]);
    check("npy", &run, &|n| n as f64 / RATE, 1e-6);
    // At 3 000 Hz, resampled: the stamp at the onset's input sample (which
    // is rounded to the nearest input sample: within one input period).
    let fast_planted = [6_000, 160_000];
    let fast = common::synthetic_recording_at(180_000, &fast_planted, 4, 3000.0).samples;
    let fast_stamps: Vec<String> = (0..fast.len())
        .map(|i| format!("{:.6}", 100.0 + i as f64 / 3000.0))
        .collect();
    let path = dir.path().join("fast.csv");
    write_csv(&path, &fast, &|i| fast_stamps[i].clone());
    let run = segment(dir.path(), "fast", &[&path], &["--resample"]);
    assert_eq!(run.code(), Some(0), "{}", run.err());
    assert_eq!(run.rows.len(), 2, "{:?}", run.rows);
    for row in &run.rows {
        let want = expected_time(&fast_stamps, row.onset_sample);
        assert!(
            (row.onset_time_s - want).abs() <= 1.0 / 3000.0 + 1e-6,
            "resampled: onset at input sample {} reported at {} s, its stamp is {want} s",
            row.onset_sample,
            row.onset_time_s
        );
    }
}

#[test]
fn case01_the_monitor_and_a_sharded_run_report_the_recorded_time() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let planted = [3_000, 85_000];
    let samples = noisy(90_000, &planted, 5);
    let path = dir.path().join("rec.csv");
    let stamps = write_csv(&path, &samples, &rounded(100.0));
    let o = rlcnn(&[
        "monitor",
        s(&path),
        "--weights",
        s(&weights),
        "--pace",
        "fast",
        "--backend",
        "cpu",
    ]);
    assert!(matches!(o.status.code(), Some(0 | 3)), "{}", stderr(&o));
    let found = monitor_collisions(&stdout(&o));
    assert_eq!(found.len(), 2, "{}", stdout(&o));
    for (sample, time) in found {
        assert!(sample.abs_diff(planted[0]).min(sample.abs_diff(planted[1])) <= 3);
        // Printed with 4 decimals.
        let want = expected_time(&stamps, sample);
        assert!(
            (time - want).abs() <= 6e-5,
            "monitor: onset at sample {sample} printed at {time} s, its stamp is {want} s"
        );
    }
    // Two shards merged give one run's rows, times included.
    let single = dir.path().join("single.csv");
    let (o, rows) = score(&weights, &[&path], &["--output", s(&single)]);
    assert!(matches!(o.status.code(), Some(0 | 3)), "{}", stderr(&o));
    let _ = rows;
    let rows: Vec<(usize, f64)> = {
        let mut reader = csv::Reader::from_path(&single).unwrap();
        reader
            .records()
            .map(|r| {
                let r = r.unwrap();
                (r[3].parse().unwrap(), r[4].parse().unwrap())
            })
            .collect()
    };
    assert_eq!(rows.len(), 2);
    for (sample, time) in rows {
        assert!((time - expected_time(&stamps, sample)).abs() <= 1e-6);
    }
    let parts: Vec<PathBuf> = (1..=2)
        .map(|k| {
            let part = dir.path().join(format!("part{k}.csv"));
            let shard = format!("{k}/2");
            let (o, _) = score(
                &weights,
                &[&path],
                &["--shard", &shard, "--output", s(&part)],
            );
            assert!(matches!(o.status.code(), Some(0 | 3)), "{}", stderr(&o));
            part
        })
        .collect();
    let merged = dir.path().join("merged.csv");
    let mut args = vec!["merge", "--output", s(&merged), "-q"];
    args.extend(parts.iter().map(|p| s(p)));
    let o = rlcnn(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(&merged).unwrap(),
        std::fs::read(&single).unwrap()
    );
}

#[test]
fn case02_a_still_quantized_or_clipped_sensor_invents_no_collision_and_a_real_one_is_found() {
    let dir = tempfile::tempdir().unwrap();
    let clipped = [
        AT_REST[0], AT_REST[1], FULL_SCALE, AT_REST[3], AT_REST[4], AT_REST[5],
    ];
    for (name, base) in [("still", AT_REST), ("clipped", clipped)] {
        // 30 s, 2 % of samples one step (0.01 m/s²) off.
        let mut samples = still(45_000, base, 0.01, 0.02, 1);
        let path = dir.path().join(format!("{name}.csv"));
        write_csv(&path, &samples, &rounded(0.0));
        let run = segment(dir.path(), name, &[&path], &[]);
        assert_eq!(run.code(), Some(0), "{name}: {}", run.err());
        assert!(
            run.rows.is_empty(),
            "{name}: {} collisions invented, the first {:?}",
            run.rows.len(),
            run.rows.first()
        );
        hit(&mut samples, 20_000, 0.01);
        write_csv(&path, &samples, &rounded(0.0));
        let run = segment(dir.path(), &format!("{name}-hit"), &[&path], &[]);
        assert_eq!(run.code(), Some(0), "{name}: {}", run.err());
        assert_found(&run.rows, &[20_000]);
    }
}

#[test]
fn case02_the_monitor_detector_has_the_same_noise_floor() {
    use rlcnn::monitor::detector::{CausalDetector, DetectorParams, MIN_NOISE_SCALE};
    let onsets = |samples: &[Sample]| -> Vec<usize> {
        let mut detector = CausalDetector::new(DetectorParams::default(), 8192).unwrap();
        samples.iter().filter_map(|s| detector.push(s)).collect()
    };
    let mut samples = still(45_000, AT_REST, 0.01, 0.02, 2);
    assert_eq!(onsets(&samples), Vec::<usize>::new());
    hit(&mut samples, 20_000, 0.01);
    let found = onsets(&samples);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].abs_diff(20_000) <= 3, "{found:?}");
    // Readings that are not quantized and barely move: the documented minimum.
    let mut detector = CausalDetector::new(DetectorParams::default(), 8192).unwrap();
    let mut rng = SplitMix64::new(3);
    for _ in 0..5_000 {
        let wobble = (rng.normal() * 1e-6) as f32;
        assert_eq!(detector.push(&[wobble, 0.0, 9.81, 0.0, 0.0, 0.0]), None);
    }
    assert_eq!(detector.noise_scale(), Some(MIN_NOISE_SCALE));
}

#[test]
fn case03_a_bad_line_deep_in_the_only_input_keeps_the_collisions_before_it() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    // A collision a second for 40 s; line 50 001 (sample 49 999) is "abc".
    let planted: Vec<usize> = (0..40).map(|k| 1_000 + k * 1_500).collect();
    let samples = noisy(60_000, &planted, 6);
    let path = dir.path().join("bad.csv");
    write_csv(&path, &samples, &|i| {
        if i == 49_999 {
            "abc".into()
        } else {
            format!("{:.6}", i as f64 / RATE)
        }
    });
    let before: Vec<usize> = planted
        .iter()
        .copied()
        .filter(|&o| o + 400 < 49_999)
        .collect();
    let (o, rows) = score(&weights, &[&path], &[]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    assert!(stderr(&o).contains("line 50001"), "{}", stderr(&o));
    let scored: Vec<usize> = rows.iter().map(|r| r.0).collect();
    for onset in &before {
        assert!(
            scored.iter().any(|s| s.abs_diff(*onset) <= 3),
            "collision at {onset} lost: {scored:?}"
        );
    }
    assert!(scored.iter().all(|&s| s < 49_999), "{scored:?}");
    // `segment`: the same rows, both outputs written, exit 4.
    let run = segment(dir.path(), "bad", &[&path], &[]);
    assert_eq!(run.code(), Some(4), "{}", run.err());
    let ok: Vec<usize> = run
        .rows
        .iter()
        .filter(|r| r.status == "ok")
        .map(|r| r.onset_sample)
        .collect();
    assert_eq!(ok.len(), before.len(), "{:?}", run.rows);
    assert!(dir.path().join("bad-windows.npy").exists());
    // With --output: the file is written (not dropped as for a run that read nothing).
    let out = dir.path().join("scores.csv");
    let (o, _) = score(&weights, &[&path], &["--output", s(&out)]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let written = std::fs::read_to_string(&out).unwrap();
    assert_eq!(written.lines().count(), rows.len() + 1);
}

#[test]
fn case03_an_mcap_or_parquet_input_failing_part_way_keeps_its_earlier_collisions() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let planted: Vec<usize> = (0..6).map(|k| 1_000 + k * 1_600).collect();
    let samples = noisy(10_500, &planted, 7);
    let stamps: Vec<f64> = (0..samples.len()).map(|i| i as f64 / RATE).collect();
    // An MCAP cut off two thirds of the way (a recorder that died).
    let whole = dir.path().join("whole.mcap");
    write_mcap(&whole, &samples, &stamps);
    let bytes = std::fs::read(&whole).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    // A Parquet file with no time at row 6 000.
    let parquet = dir.path().join("no-time.parquet");
    let times: Vec<Option<f64>> = stamps
        .iter()
        .enumerate()
        .map(|(i, &t)| (i != 6_000).then_some(t))
        .collect();
    write_parquet(&parquet, &samples, &times);
    for (path, needle) in [(&cut, "truncated"), (&parquet, "no time (null)")] {
        let (o, rows) = score(&weights, &[path], &[]);
        assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{}", stderr(&o));
        assert!(!rows.is_empty() && rows.len() < 6, "{rows:?}");
        for (sample, _, _) in &rows {
            assert!(planted.iter().any(|p| p.abs_diff(*sample) <= 3));
        }
        if path == &parquet {
            // Every collision whose window ends before the null time is kept,
            // the rows before it in its batch included.
            let kept: Vec<usize> = rows
                .iter()
                .filter(|r| r.2.is_empty())
                .map(|r| r.0)
                .collect();
            assert_eq!(kept.len(), 3, "{rows:?}");
        }
        let run = segment(dir.path(), "part-way", &[path], &[]);
        assert_eq!(run.code(), Some(4), "{}", run.err());
        assert_eq!(run.rows.len(), rows.len());
    }
}

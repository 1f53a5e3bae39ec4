//! Recordings, segmentation and the monitor under hostile input: onset
//! times on the file's own clock (rounded, jittered, offset stamps, every
//! format, resampled, sharded, the monitor), a still quantized or clipped
//! sensor (no invented collisions), a file failing part-way (its earlier
//! collisions kept, one input or several), and everyday oddities of CSV
//! files (BOM, CRLF, stamps going backwards or repeated, a header only, one
//! sample, epoch time stamps, a gap near the start, a --rate-hz that
//! disagrees with the stamps).

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::cli::{rlcnn, s, stderr, stdout};
use common::hardening::{gru_weights, HEADER};
use rlcnn::core::rng::SplitMix64;

type Sample = [f32; 6];
const RATE: f64 = 1500.0;

/// Writes `samples` as a CSV with sample `i` stamped `time_text(i)`, lines
/// ended by `eol`; returns the stamps written.
fn write_csv_with(
    path: &Path,
    samples: &[Sample],
    time_text: &dyn Fn(usize) -> String,
    prefix: &str,
    eol: &str,
) -> Vec<String> {
    let mut out = String::with_capacity(samples.len() * 64);
    out += prefix;
    out += HEADER;
    out += eol;
    let mut stamps = Vec::with_capacity(samples.len());
    for (i, v) in samples.iter().enumerate() {
        let t = time_text(i);
        out += &format!(
            "{t},{},{},{},{},{},{}{eol}",
            v[0], v[1], v[2], v[3], v[4], v[5]
        );
        stamps.push(t);
    }
    std::fs::write(path, out).unwrap();
    stamps
}

fn write_csv(path: &Path, samples: &[Sample], time_text: &dyn Fn(usize) -> String) -> Vec<String> {
    write_csv_with(path, samples, time_text, "", "\n")
}

/// Stamps i/1500 written with 6 decimals (the shipped samples' format), from `offset_s`.
fn rounded(offset_s: f64) -> impl Fn(usize) -> String {
    move |i| format!("{:.6}", offset_s + i as f64 / RATE)
}

/// The synthetic recording of the other tests: noise, and a damped burst at each onset.
fn noisy(samples: usize, onsets: &[usize], seed: u64) -> Vec<Sample> {
    common::synthetic_recording(samples, onsets, seed).samples
}

/// One row of `segment`'s index.
#[derive(Debug, Clone)]
struct IndexRow {
    onset_sample: usize,
    onset_time_s: f64,
    status: String,
}

struct Run {
    output: Output,
    rows: Vec<IndexRow>,
}

impl Run {
    fn code(&self) -> Option<i32> {
        self.output.status.code()
    }
    fn err(&self) -> String {
        stderr(&self.output)
    }
}

/// `rlcnn segment INPUTS… EXTRA…` into `dir/NAME-windows.npy` and `dir/NAME-index.csv`.
fn segment(dir: &Path, name: &str, inputs: &[&Path], extra: &[&str]) -> Run {
    let windows = dir.join(format!("{name}-windows.npy"));
    let index = dir.join(format!("{name}-index.csv"));
    let mut args = vec!["segment"];
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend(["--output", s(&windows), "--index", s(&index)]);
    args.extend_from_slice(extra);
    let output = rlcnn(&args);
    let rows = if index.exists() {
        let mut reader = csv::Reader::from_path(&index).unwrap();
        reader
            .records()
            .map(|r| {
                let r = r.unwrap();
                IndexRow {
                    onset_sample: r[2].parse().unwrap(),
                    onset_time_s: r[3].parse().unwrap(),
                    status: r[4].to_string(),
                }
            })
            .collect()
    } else {
        Vec::new()
    };
    Run { output, rows }
}

/// `rlcnn score` with the small model on the CPU; the CSV rows as
/// (onset_sample, onset_time_s, reason).
fn score(weights: &Path, inputs: &[&Path], extra: &[&str]) -> (Output, Vec<(usize, f64, String)>) {
    let mut args = vec!["score", "--weights", s(weights), "--backend", "cpu", "-q"];
    args.push("--input");
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend_from_slice(extra);
    let o = rlcnn(&args);
    let text = stdout(&o);
    let mut reader = csv::Reader::from_reader(text.as_bytes());
    let rows = reader
        .records()
        .filter_map(|r| r.ok())
        .map(|r| (r[3].parse().unwrap(), r[4].parse().unwrap(), r[13].to_string()))
        .collect();
    (o, rows)
}

/// The recorded time of row `n` less the first, as the test computes it.
fn expected_time(stamps: &[String], n: usize) -> f64 {
    stamps[n].parse::<f64>().unwrap() - stamps[0].parse::<f64>().unwrap()
}

fn assert_found(rows: &[IndexRow], planted: &[usize]) {
    assert_eq!(rows.len(), planted.len(), "{rows:?}");
    for (row, &onset) in rows.iter().zip(planted) {
        assert!(
            row.onset_sample.abs_diff(onset) <= 3,
            "planted at {onset}: {row:?}"
        );
    }
}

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
    let variants: Vec<(&str, Box<dyn Fn(usize) -> String>)> = vec![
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

/// MCAP with `stamps` as header stamps.
fn write_mcap(path: &Path, samples: &[Sample], stamps: &[f64]) {
    use rlcnn::pipeline::recording::encode_imu;
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = mcap::WriteOptions::new().create(file).unwrap();
    let schema = writer
        .add_schema("sensor_msgs/msg/Imu", "ros2msg", b"# Imu")
        .unwrap();
    let imu = writer
        .add_channel(schema, "/imu", "cdr", &Default::default())
        .unwrap();
    for (i, (sample, &stamp)) in samples.iter().zip(stamps).enumerate() {
        let log_time = (stamp * 1e9).round() as u64;
        let header = mcap::records::MessageHeader {
            channel_id: imu,
            sequence: i as u32,
            log_time,
            publish_time: log_time,
        };
        writer
            .write_to_known_channel(&header, &encode_imu(stamp, "imu", sample))
            .unwrap();
    }
    writer.finish().unwrap();
}

/// Parquet with time column `times` (f64 seconds), `None` a null time.
fn write_parquet(path: &Path, samples: &[Sample], times: &[Option<f64>]) {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch};
    use arrow_schema::{DataType, Field, Schema};
    use std::sync::Arc;
    let mut columns: Vec<ArrayRef> = vec![Arc::new(Float64Array::from(times.to_vec()))];
    for a in 0..6 {
        columns.push(Arc::new(Float64Array::from_iter_values(
            samples.iter().map(|v| v[a] as f64),
        )));
    }
    let schema = Schema::new(
        ["t", "ax", "ay", "az", "gx", "gy", "gz"]
            .iter()
            .map(|n| Field::new(*n, DataType::Float64, true))
            .collect::<Vec<_>>(),
    );
    let batch = RecordBatch::try_new(Arc::new(schema), columns).unwrap();
    let props = parquet::file::properties::WriterProperties::builder()
        .set_max_row_group_row_count(Some(4096))
        .build();
    let file = std::fs::File::create(path).unwrap();
    let mut writer =
        parquet::arrow::ArrowWriter::try_new(file, batch.schema(), Some(props)).unwrap();
    writer.write(&batch).unwrap();
    writer.close().unwrap();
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

/// The (sample, time) of each collision line `rlcnn monitor` printed.
fn monitor_collisions(out: &str) -> Vec<(usize, f64)> {
    out.lines()
        .filter_map(|l| {
            let rest = l.split("collision at sample ").nth(1)?;
            let (sample, rest) = rest.split_once(" (")?;
            let (time, _) = rest.split_once(" s)")?;
            Some((sample.parse().unwrap(), time.parse().unwrap()))
        })
        .collect()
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

/// A still sensor read through a quantizer of step `lsb`: constant readings
/// (`base`, rounded to the step), `flicker` of the samples one step off on
/// one acceleration axis.
fn still(samples: usize, base: Sample, lsb: f32, flicker: f64, seed: u64) -> Vec<Sample> {
    let q = |v: f32| (v / lsb).round() * lsb;
    let mut rng = SplitMix64::new(seed);
    (0..samples)
        .map(|_| {
            let mut s = base.map(q);
            if rng.uniform() < flicker {
                let axis = (rng.next_u64() % 3) as usize;
                let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                s[axis] = q(s[axis] + sign * lsb);
            }
            s
        })
        .collect()
}

/// Adds a collision (a damped 120 Hz burst of 3 m/s² on ax, 45 Hz on ay)
/// at `onset`, quantized to `lsb`.
fn hit(samples: &mut [Sample], onset: usize, lsb: f32) {
    for (t, s) in samples.iter_mut().enumerate().skip(onset).take(600) {
        let dt = (t - onset) as f64 / RATE;
        let env = 3.0 * (-dt / 0.03).exp();
        let x = env * (2.0 * std::f64::consts::PI * 120.0 * dt).sin();
        let y = 0.5 * env * (2.0 * std::f64::consts::PI * 45.0 * dt).sin();
        s[0] = ((s[0] + x as f32) / lsb).round() * lsb;
        s[1] = ((s[1] + y as f32) / lsb).round() * lsb;
    }
}

const AT_REST: Sample = [0.12, -0.05, 9.81, 0.001, -0.002, 0.0005];
/// 16 g, a common accelerometer's full scale.
const FULL_SCALE: f32 = 156.96;

#[test]
fn case02_a_still_quantized_or_clipped_sensor_invents_no_collision_and_a_real_one_is_found() {
    let dir = tempfile::tempdir().unwrap();
    let clipped = [AT_REST[0], AT_REST[1], FULL_SCALE, AT_REST[3], AT_REST[4], AT_REST[5]];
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
            let kept: Vec<usize> = rows.iter().filter(|r| r.2.is_empty()).map(|r| r.0).collect();
            assert_eq!(kept.len(), 3, "{rows:?}");
        }
        let run = segment(dir.path(), "part-way", &[path], &[]);
        assert_eq!(run.code(), Some(4), "{}", run.err());
        assert_eq!(run.rows.len(), rows.len());
    }
}

#[test]
fn case04_case05_stamps_going_backwards_or_repeated_end_the_file_there() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [1_000, 5_000];
    let samples = noisy(12_000, &planted, 8);
    for (name, at, stamp_of, needle) in [
        ("backwards", 8_000usize, 7_990usize, "line 8002: time 5.326667 does not increase"),
        ("repeated", 8_000, 7_999, "line 8002: time 5.332667 does not increase"),
    ] {
        let path = dir.path().join(format!("{name}.csv"));
        write_csv(&path, &samples, &|i| {
            let i = if i == at { stamp_of } else { i };
            format!("{:.6}", i as f64 / RATE)
        });
        // Deep in the file: the collisions before it are kept (exit 4).
        let run = segment(dir.path(), name, &[&path], &[]);
        assert_eq!(run.code(), Some(4), "{name}: {}", run.err());
        assert!(run.err().contains(needle), "{name}: {}", run.err());
        assert_found(&run.rows, &planted);
        // At the start: nothing read, exit 1, no output.
        let path = dir.path().join(format!("{name}-early.csv"));
        write_csv(&path, &samples[..100], &|i| {
            let i = if i == 2 { i - 1 - (name == "backwards") as usize } else { i };
            format!("{:.6}", i as f64 / RATE)
        });
        let run = segment(dir.path(), &format!("{name}-early"), &[&path], &[]);
        assert_eq!(run.code(), Some(1), "{name}: {}", run.err());
        assert!(run.err().contains("line 4"), "{name}: {}", run.err());
        assert!(!dir.path().join(format!("{name}-early-windows.npy")).exists());
    }
}

#[test]
fn case06_case12_a_header_only_or_one_sample_csv_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let samples = noisy(1, &[], 9);
    for (name, rows, needle) in [
        ("header-only", 0usize, "0 data row(s): a recording needs at least 2"),
        ("one-sample", 1, "1 data row(s): a recording needs at least 2"),
    ] {
        let path = dir.path().join(format!("{name}.csv"));
        write_csv(&path, &samples[..rows], &rounded(0.0));
        let run = segment(dir.path(), name, &[&path], &[]);
        assert_eq!(run.code(), Some(1), "{name}: {}", run.err());
        assert!(
            run.err().contains(needle) && run.err().contains(s(&path)),
            "{name}: {}",
            run.err()
        );
    }
}

#[test]
fn case07_case08_a_bom_and_crlf_line_ends_read_as_a_plain_csv() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [2_000, 6_000];
    let samples = noisy(9_000, &planted, 10);
    let plain = dir.path().join("plain.csv");
    write_csv(&plain, &samples, &rounded(0.0));
    let want = segment(dir.path(), "plain", &[&plain], &[]);
    assert_eq!(want.code(), Some(0), "{}", want.err());
    assert_found(&want.rows, &planted);
    for (name, prefix, eol) in [
        ("bom", "\u{feff}", "\n"),
        ("crlf", "", "\r\n"),
        ("bom-crlf", "\u{feff}", "\r\n"),
    ] {
        let path = dir.path().join(format!("{name}.csv"));
        write_csv_with(&path, &samples, &rounded(0.0), prefix, eol);
        let run = segment(dir.path(), name, &[&path], &[]);
        assert_eq!(run.code(), Some(0), "{name}: {}", run.err());
        assert_eq!(
            std::fs::read(dir.path().join(format!("{name}-windows.npy"))).unwrap(),
            std::fs::read(dir.path().join("plain-windows.npy")).unwrap(),
            "{name}"
        );
        let times = |r: &Run| r.rows.iter().map(|r| r.onset_time_s).collect::<Vec<_>>();
        assert_eq!(times(&run), times(&want), "{name}");
    }
}

#[test]
fn case09_case10_a_constant_zero_recording_and_seconds_at_full_scale() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    // All zeros (a sensor not powered): no collision, exit 0.
    let zeros = vec![[0f32; 6]; 30_000];
    let path = dir.path().join("zeros.csv");
    write_csv(&path, &zeros, &rounded(0.0));
    let run = segment(dir.path(), "zeros", &[&path], &[]);
    assert_eq!(run.code(), Some(0), "{}", run.err());
    assert!(run.rows.is_empty(), "{:?}", run.rows);
    // A still quantized sensor driven to full scale on ax for 3 s (a hard
    // push): a collision where it starts and where it ends, none while the
    // reading is pinned; with --accel-full-scale their windows are
    // rejected as clipped, naming the sample.
    let mut samples = still(30_000, AT_REST, 0.01, 0.02, 4);
    for s in &mut samples[10_000..14_500] {
        s[0] = FULL_SCALE;
    }
    let path = dir.path().join("pinned.csv");
    write_csv(&path, &samples, &rounded(0.0));
    let run = segment(dir.path(), "pinned", &[&path], &[]);
    assert_eq!(run.code(), Some(0), "{}", run.err());
    assert_found(&run.rows, &[10_000, 14_500]);
    let (o, rows) = score(&weights, &[&path], &["--accel-full-scale", "156.96"]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(rows.iter().all(|r| r.2.contains("clipped")), "{rows:?}");
}

#[test]
fn case11_epoch_time_stamps_in_seconds_or_nanoseconds_keep_microsecond_onset_times() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [3_000, 40_000];
    let samples = noisy(45_000, &planted, 12);
    let epoch_s = 1_700_000_000.0;
    let seconds = dir.path().join("epoch-s.csv");
    let stamps = write_csv(&seconds, &samples, &rounded(epoch_s));
    let run = segment(dir.path(), "epoch-s", &[&seconds], &[]);
    assert_eq!(run.code(), Some(0), "{}", run.err());
    assert_found(&run.rows, &planted);
    for row in &run.rows {
        let want = expected_time(&stamps, row.onset_sample);
        assert!((row.onset_time_s - want).abs() <= 1e-6, "{row:?} vs {want}");
    }
    // Whole nanoseconds since the epoch (1.7e18: an f64 holds them to 256 ns).
    let nanos = dir.path().join("epoch-ns.csv");
    let ns = |i: usize| 1_700_000_000_000_000_000u64 + (i as u64 * 2_000_000_000).div_ceil(3_000);
    write_csv(&nanos, &samples, &|i| ns(i).to_string());
    let run = segment(dir.path(), "epoch-ns", &[&nanos], &["--time-unit", "ns"]);
    assert_eq!(run.code(), Some(0), "{}", run.err());
    assert_found(&run.rows, &planted);
    for row in &run.rows {
        let want = (ns(row.onset_sample) - ns(0)) as f64 * 1e-9;
        // 256 ns for each stamp, and 0.5 µs in printing.
        assert!((row.onset_time_s - want).abs() <= 1.5e-6, "{row:?} vs {want}");
    }
}

#[test]
fn case13_a_rate_hz_for_a_recording_with_time_stamps_is_named_as_unused() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [2_000];
    let samples = noisy(6_000, &planted, 13);
    let path = dir.path().join("rec.csv");
    write_csv(&path, &samples, &rounded(0.0));
    let run = segment(dir.path(), "rate", &[&path], &["--rate-hz", "3000"]);
    assert_eq!(run.code(), Some(0), "{}", run.err());
    assert!(
        run.err().contains("--rate-hz") && run.err().contains("time stamps"),
        "{}",
        run.err()
    );
    assert_found(&run.rows, &planted);
    assert!((run.rows[0].onset_time_s - run.rows[0].onset_sample as f64 / RATE).abs() < 1e-6);
}

#[test]
fn case14_resample_leaves_a_recording_at_the_models_rate_with_rounded_stamps_as_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [2_000, 7_000];
    let samples = noisy(9_000, &planted, 14);
    let path = dir.path().join("rec.csv");
    write_csv(&path, &samples, &rounded(0.0));
    let plain = segment(dir.path(), "plain", &[&path], &[]);
    let resampled = segment(dir.path(), "resampled", &[&path], &["--resample"]);
    assert_eq!(plain.code(), Some(0), "{}", plain.err());
    assert_eq!(resampled.code(), Some(0), "{}", resampled.err());
    // Read as 1 499.25 Hz, it was resampled by 500 ppm: other windows.
    assert_eq!(
        std::fs::read(dir.path().join("resampled-windows.npy")).unwrap(),
        std::fs::read(dir.path().join("plain-windows.npy")).unwrap()
    );
}

#[test]
fn case15_a_gap_among_the_first_rows_neither_skews_the_rate_nor_the_times() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [3_000, 9_000];
    let samples = noisy(12_000, &planted, 15);
    // 2 s missing after sample 1 000 (a recorder that paused).
    let time_of = |i: usize| format!("{:.6}", i as f64 / RATE + if i >= 1_000 { 2.0 } else { 0.0 });
    let path = dir.path().join("gap.csv");
    let stamps = write_csv(&path, &samples, &time_of);
    let run = segment(dir.path(), "gap", &[&path], &[]);
    assert_eq!(run.code(), Some(0), "{}", run.err());
    assert_found(&run.rows, &planted);
    for row in &run.rows {
        let want = expected_time(&stamps, row.onset_sample);
        assert!((row.onset_time_s - want).abs() <= 1e-6, "{row:?} vs {want}");
    }
}

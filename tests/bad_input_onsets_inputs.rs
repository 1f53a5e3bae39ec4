//! Everyday oddities of recordings, through `segment` and `score`: stamps
//! going backwards or repeated, a header only, one sample, a BOM, CRLF line
//! ends, a constant-zero recording, seconds at full scale, epoch time
//! stamps, a --rate-hz that the stamps contradict, --resample at the
//! model's rate, a gap among the first rows (cases 4–15; cases 1–3 are in
//! `bad_input_onsets.rs`).

mod common;
mod onsets;

use common::bad_input::gru_weights;
use common::cli::{s, stderr};
use onsets::*;

#[test]
fn case04_case05_stamps_going_backwards_or_repeated_end_the_file_there() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [1_000, 5_000];
    let samples = noisy(12_000, &planted, 8);
    for (name, at, stamp_of, needle) in [
        (
            "backwards",
            8_000usize,
            7_990usize,
            "line 8002: time 5.326667 does not increase",
        ),
        (
            "repeated",
            8_000,
            7_999,
            "line 8002: time 5.332667 does not increase",
        ),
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
            let i = if i == 2 {
                i - 1 - (name == "backwards") as usize
            } else {
                i
            };
            format!("{:.6}", i as f64 / RATE)
        });
        let run = segment(dir.path(), &format!("{name}-early"), &[&path], &[]);
        assert_eq!(run.code(), Some(1), "{name}: {}", run.err());
        assert!(run.err().contains("line 4"), "{name}: {}", run.err());
        assert!(!dir
            .path()
            .join(format!("{name}-early-windows.npy"))
            .exists());
    }
}

#[test]
fn case06_case12_a_header_only_or_one_sample_csv_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let samples = noisy(1, &[], 9);
    for (name, rows, needle) in [
        (
            "header-only",
            0usize,
            "0 data row(s): a recording needs at least 2",
        ),
        (
            "one-sample",
            1,
            "1 data row(s): a recording needs at least 2",
        ),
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
        assert!(
            (row.onset_time_s - want).abs() <= 1.5e-6,
            "{row:?} vs {want}"
        );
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
fn case14_resample_leaves_a_recording_at_the_models_rate_with_rounded_or_jittered_stamps_as_it_is()
{
    let dir = tempfile::tempdir().unwrap();
    let planted = [2_000, 7_000];
    let samples = noisy(9_000, &planted, 14);
    let mut rng = rlcnn::core::rng::SplitMix64::new(14);
    let jitter: Vec<f64> = (0..samples.len())
        .map(|_| rng.uniform_in(-30e-6, 30e-6))
        .collect();
    let jittered = move |i: usize| format!("{:.6}", i as f64 / RATE + jitter[i]);
    let variants: [(&str, &dyn Fn(usize) -> String); 2] =
        [("rounded", &rounded(0.0)), ("jittered", &jittered)];
    for (name, time_text) in variants {
        let path = dir.path().join(format!("{name}.csv"));
        write_csv(&path, &samples, time_text);
        let plain = segment(dir.path(), &format!("{name}-plain"), &[&path], &[]);
        let resampled = segment(
            dir.path(),
            &format!("{name}-resampled"),
            &[&path],
            &["--resample"],
        );
        assert_eq!(plain.code(), Some(0), "{}", plain.err());
        assert_eq!(resampled.code(), Some(0), "{}", resampled.err());
        assert_found(&plain.rows, &planted);
        // Rounded, it read as 1 499.25 Hz and was resampled by 500 ppm;
        // jittered, some 20 ppm off: other windows.
        assert!(
            std::fs::read(dir.path().join(format!("{name}-resampled-windows.npy"))).unwrap()
                == std::fs::read(dir.path().join(format!("{name}-plain-windows.npy"))).unwrap(),
            "{name}: resampled"
        );
    }
}

#[test]
fn case15_a_gap_among_the_first_rows_neither_skews_the_rate_nor_the_times() {
    let dir = tempfile::tempdir().unwrap();
    let planted = [3_000, 9_000];
    let samples = noisy(12_000, &planted, 15);
    // 2 s missing after sample 1 000 (a recorder that paused).
    let time_of = |i: usize| {
        format!(
            "{:.6}",
            i as f64 / RATE + if i >= 1_000 { 2.0 } else { 0.0 }
        )
    };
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

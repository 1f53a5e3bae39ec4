//! Bad input, ordinary mistakes and failures, end to end through the `rlcnn`
//! binary: each case of issue 14 ends in a clear error or a correct result,
//! never lost or overwritten data, a panic or a hang. The README's table
//! "What rlcnn does with bad input" lists the same cases by number.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use rlcnn::pipeline::recording::Recording;

use common::cli::{rlcnn, s, stderr, stdout};

/// A small model (a GRU baseline: 30 KB, scored on the CPU in milliseconds).
fn gru_weights(dir: &Path) -> PathBuf {
    let w = dir.join("gru.safetensors");
    let o = rlcnn(&[
        "init-weights",
        "--seed",
        "3",
        "--architecture",
        "gru",
        "--out",
        s(&w),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    w
}

const HEADER: &str = "t,ax,ay,az,gx,gy,gz";

/// A recording's CSV with sample `i` at time `time_of(i)` seconds.
fn csv_timed(rec: &Recording, time_of: impl Fn(usize) -> f64) -> String {
    let mut out = format!("{HEADER}\n");
    for (i, v) in rec.samples.iter().enumerate() {
        let t = time_of(i);
        out += &format!(
            "{t},{},{},{},{},{},{}\n",
            v[0], v[1], v[2], v[3], v[4], v[5]
        );
    }
    out
}

/// A recording's CSV with its time column scaled by `time_scale` (1e3: ms).
fn csv_scaled(rec: &Recording, time_scale: f64) -> String {
    csv_timed(rec, |i| i as f64 / rec.sample_rate_hz * time_scale)
}

fn write_recording(path: &Path, samples: usize, onsets: &[usize], seed: u64) -> Recording {
    let rec = common::synthetic_recording(samples, onsets, seed);
    std::fs::write(path, common::csv_of(&rec, HEADER)).unwrap();
    rec
}

fn score_cpu<'a>(weights: &'a Path, extra: &[&'a str]) -> Output {
    let mut args = vec!["score", "--weights", s(weights), "--backend", "cpu", "-q"];
    args.extend_from_slice(extra);
    rlcnn(&args)
}

/// Data rows of a CSV output, split into fields (no quoted commas in these tests).
fn rows(csv: &str) -> Vec<Vec<String>> {
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

/// The files in `dir` whose names start with a dot: temporary files left behind.
fn hidden_files(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect()
}

#[test]
fn case01_no_output_ever_replaces_an_input_the_weights_or_another_output() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let weights = gru_weights(d);
    let rec = d.join("rec.csv");
    write_recording(&rec, 3_000, &[1_000], 1);
    let original = std::fs::read(&rec).unwrap();
    let weights_bytes = std::fs::read(&weights).unwrap();
    std::fs::hard_link(&rec, d.join("hard.csv")).unwrap();
    std::os::unix::fs::symlink(&rec, d.join("soft.csv")).unwrap();
    let (r, w) = (s(&rec), s(&weights));
    let hard = d.join("hard.csv");
    let soft = d.join("soft.csv");
    let other = d.join("x.csv");
    let cases: Vec<Vec<&str>> = vec![
        vec!["score", "--weights", w, "--input", r, "--output", r],
        vec!["score", "--weights", w, "--input", r, "--output", s(&hard)],
        vec!["score", "--weights", w, "--input", r, "--output", s(&soft)],
        vec!["score", "--weights", w, "--input", r, "--output", w],
        vec!["score", "--weights", w, "--input", r, "--summary-json", r],
        vec![
            "score",
            "--weights",
            w,
            "--input",
            r,
            "--output",
            s(&other),
            "--summary-json",
            s(&other),
        ],
        vec!["segment", r, "--output", s(&other), "--index", r],
        vec!["segment", r, "--output", r, "--index", s(&other)],
        vec!["segment", r, "--output", s(&other), "--index", s(&other)],
        vec![
            "segment",
            r,
            "--weights",
            w,
            "--output",
            w,
            "--index",
            s(&other),
        ],
        vec!["bench", "--weights", w, "--backend", "cpu", "--json", w],
        vec!["report", r, "--out", s(&hard)],
    ];
    // An output inside an input folder is not read back; one that would
    // replace a recording there is refused.
    let folder_cases: Vec<Vec<&str>> = vec![
        vec![
            "score",
            "--weights",
            w,
            "--input",
            d.to_str().unwrap(),
            "--output",
            r,
        ],
        vec![
            "segment",
            d.to_str().unwrap(),
            "--output",
            s(&other),
            "--index",
            r,
        ],
    ];
    for args in folder_cases {
        let o = rlcnn(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("not an rlcnn output"),
            "{args:?}: {}",
            stderr(&o)
        );
        assert_eq!(
            std::fs::read(&rec).unwrap(),
            original,
            "{args:?} changed the input"
        );
        assert!(!other.exists() && hidden_files(d).is_empty(), "{args:?}");
    }
    for args in cases {
        let o = rlcnn(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("same file"), "{args:?}: {}", stderr(&o));
        assert_eq!(
            std::fs::read(&rec).unwrap(),
            original,
            "{args:?} changed the input"
        );
        assert_eq!(std::fs::read(&weights).unwrap(), weights_bytes, "{args:?}");
        assert!(!other.exists(), "{args:?} wrote an output");
        assert!(
            hidden_files(d).is_empty(),
            "{args:?}: {:?}",
            hidden_files(d)
        );
    }
}

#[test]
fn case02_non_finite_samples_in_a_csv_lose_no_collision() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let rec = common::synthetic_recording(13_000, &[2_000, 5_000, 8_000, 11_000], 2);
    let clean = dir.path().join("clean.csv");
    std::fs::write(&clean, common::csv_of(&rec, HEADER)).unwrap();
    // Dropped samples as an export writes them: nan, inf, a value beyond
    // f32's range, an empty field; one of them inside the third collision's window.
    let mut lines: Vec<String> = common::csv_of(&rec, HEADER)
        .lines()
        .map(String::from)
        .collect();
    let edit = |lines: &mut Vec<String>, sample: usize, axis: usize, text: &str| {
        let mut fields: Vec<String> = lines[sample + 1].split(',').map(String::from).collect();
        fields[axis + 1] = text.to_string();
        lines[sample + 1] = fields.join(",");
    };
    edit(&mut lines, 3_000, 0, "nan");
    edit(&mut lines, 3_500, 1, "inf");
    edit(&mut lines, 4_000, 2, "1e39");
    edit(&mut lines, 6_500, 0, "");
    edit(&mut lines, 8_100, 0, "NaN");
    let dirty = dir.path().join("dirty.csv");
    std::fs::write(&dirty, lines.join("\n") + "\n").unwrap();

    let o = score_cpu(&weights, &["--input", s(&clean)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let want = rows(&stdout(&o));
    let o = score_cpu(&weights, &["--input", s(&dirty)]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "one window rejected: {}",
        stderr(&o)
    );
    let got = rows(&stdout(&o));
    assert_eq!(got.len(), 4, "every collision has a row: {}", stdout(&o));
    for (k, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(
            g[3..5],
            w[3..5],
            "collision {k}: same onset sample and time"
        );
        if k == 2 {
            let reason = g[13..].join(",");
            assert!(
                reason.contains("non-finite") && reason.contains("axis ax"),
                "{g:?}"
            );
        } else {
            assert_eq!(g[5..], w[5..], "collision {k}: same scores");
        }
    }
}

#[test]
fn case03_time_columns_in_ms_or_ns_are_recognized_and_resampling_is_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let rec = common::synthetic_recording(6_000, &[2_000, 4_000], 3);
    let seconds = dir.path().join("s.csv");
    std::fs::write(&seconds, csv_scaled(&rec, 1.0)).unwrap();
    let o = score_cpu(&weights, &["--input", s(&seconds)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let want = stdout(&o);
    for (scale, unit) in [(1e3, "ms"), (1e6, "us"), (1e9, "ns")] {
        let path = dir.path().join(format!("{unit}.csv"));
        std::fs::write(&path, csv_scaled(&rec, scale)).unwrap();
        for resample in [false, true] {
            let mut args = vec!["--input", s(&path)];
            if resample {
                args.push("--resample");
            }
            let o = score_cpu(&weights, &args);
            let err = stderr(&o);
            assert_eq!(o.status.code(), Some(1), "{unit}: {err}");
            assert!(
                err.contains(&format!("--time-unit {unit}")) && !err.contains("pass --resample"),
                "{unit} (resample {resample}): {err}"
            );
        }
        let o = score_cpu(&weights, &["--input", s(&path), "--time-unit", unit]);
        assert!(o.status.success(), "{unit}: {}", stderr(&o));
        let got = stdout(&o).replace(&format!("{unit}.csv"), "s.csv");
        assert_eq!(got, want, "{unit}: the same rows as in seconds");
    }
    // A rate --resample can handle is suggested; one it cannot is refused
    // without suggesting it.
    for (rate, resamplable) in [(3_000.0, true), (30_000.0, false), (50.0, false)] {
        let path = dir.path().join(format!("r{rate}.csv"));
        let r = common::synthetic_recording_at(4_000, &[], 4, rate);
        std::fs::write(&path, common::csv_of(&r, HEADER)).unwrap();
        let o = score_cpu(&weights, &["--input", s(&path)]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert_eq!(
            stderr(&o).contains("pass --resample"),
            resamplable,
            "{rate}: {}",
            stderr(&o)
        );
        let o = score_cpu(&weights, &["--input", s(&path), "--resample"]);
        if resamplable {
            assert!(o.status.success(), "{rate}: {}", stderr(&o));
        } else {
            assert_eq!(o.status.code(), Some(1), "{rate}: {}", stderr(&o));
            assert!(
                stderr(&o).contains("93.750 to 24000.000 Hz"),
                "{}",
                stderr(&o)
            );
        }
    }
}

#[test]
fn case04_gaps_split_the_recording_and_a_non_finite_time_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let rec = common::synthetic_recording(13_000, &[2_000, 5_000, 8_000, 11_000], 5);
    let clean = dir.path().join("clean.csv");
    std::fs::write(&clean, csv_scaled(&rec, 1.0)).unwrap();
    // 10 s missing after row 2 400.
    let gap = csv_timed(&rec, |i| {
        i as f64 / 1_500.0 + if i >= 2_400 { 10.0 } else { 0.0 }
    });
    let gapped = dir.path().join("gap.csv");
    std::fs::write(&gapped, &gap).unwrap();
    let o = score_cpu(&weights, &["--input", s(&clean)]);
    let want = rows(&stdout(&o));
    let o = score_cpu(&weights, &["--input", s(&gapped)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = rows(&stdout(&o));
    assert_eq!(got.len(), want.len(), "{}", stdout(&o));
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g[3], w[3], "the file's own sample number");
        let (tg, tw): (f64, f64) = (g[4].parse().unwrap(), w[4].parse().unwrap());
        let shift = if w[3].parse::<usize>().unwrap() >= 2_400 {
            10.0
        } else {
            0.0
        };
        assert!(
            (tg - tw - shift).abs() < 1e-5,
            "onset time {tg}, want {}",
            tw + shift
        );
    }
    // A collision just before the gap has no whole window: a row says so.
    let before = common::synthetic_recording(5_000, &[2_250, 4_000], 6);
    let text = csv_timed(&before, |i| {
        i as f64 / 1_500.0 + if i >= 2_400 { 3.0 } else { 0.0 }
    });
    let edge = dir.path().join("edge.csv");
    std::fs::write(&edge, text).unwrap();
    let o = score_cpu(&weights, &["--input", s(&edge)]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let got = rows(&stdout(&o));
    assert_eq!(got.len(), 2, "{}", stdout(&o));
    assert!(got[0][13].contains("too close"), "{:?}", got[0]);
    assert!(got[1][13].is_empty(), "{:?}", got[1]);

    // One late sample (a 1.4-period step): continuous by default, a gap
    // with --max-gap-periods 1.2, which moves the later onsets by 0.4 periods.
    let late = csv_timed(&rec, |i| {
        (i as f64 + if i >= 3_000 { 0.4 } else { 0.0 }) / 1_500.0
    });
    let late_path = dir.path().join("late.csv");
    std::fs::write(&late_path, late).unwrap();
    let onset_time = |extra: &[&str]| -> f64 {
        let mut args = vec!["--input", s(&late_path)];
        args.extend_from_slice(extra);
        let o = score_cpu(&weights, &args);
        assert!(o.status.success(), "{}", stderr(&o));
        rows(&stdout(&o))[1][4].parse().unwrap()
    };
    let base: f64 = want[1][4].parse().unwrap();
    assert!((onset_time(&[]) - base).abs() < 1e-5);
    assert!((onset_time(&["--max-gap-periods", "1.2"]) - base - 0.4 / 1_500.0).abs() < 1e-5);

    // A time that is not a finite number is an error naming the line.
    for bad in ["nan", "inf", ""] {
        let mut lines: Vec<String> = gap.lines().map(String::from).collect();
        let mut fields: Vec<String> = lines[5].split(',').map(String::from).collect();
        fields[0] = bad.to_string();
        lines[5] = fields.join(",");
        let path = dir.path().join("badtime.csv");
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        let o = score_cpu(&weights, &["--input", s(&path)]);
        assert_eq!(o.status.code(), Some(1), "{bad:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("line 6"), "{bad:?}: {}", stderr(&o));
    }
}

#[test]
fn case04_gaps_in_a_resampled_recording_keep_the_onsets() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let rec = common::synthetic_recording_at(20_000, &[3_000, 9_000, 15_000], 7, 3_000.0);
    let text = csv_timed(&rec, |i| {
        i as f64 / 3_000.0 + if i >= 6_000 { 5.0 } else { 0.0 }
    });
    let path = dir.path().join("fast-gap.csv");
    std::fs::write(&path, text).unwrap();
    let o = score_cpu(&weights, &["--input", s(&path), "--resample"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = rows(&stdout(&o));
    assert_eq!(got.len(), 3, "{}", stdout(&o));
    for (row, want) in got.iter().zip([3_000i64, 9_000, 15_000]) {
        let onset: i64 = row[3].parse().unwrap();
        assert!((onset - want).abs() <= 4, "{row:?}");
        let t: f64 = row[4].parse().unwrap();
        let want_t = want as f64 / 3_000.0 + if want >= 6_000 { 5.0 } else { 0.0 };
        assert!((t - want_t).abs() < 3.0 / 1_500.0, "{row:?}");
    }
}

#[test]
fn case05_absurd_time_steps_are_refused_not_resampled_for_days() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    for step in ["1e-12", "1e-300"] {
        let mut text = format!("{HEADER}\n");
        for i in 0..1_000 {
            text += &format!("{}{},0,0,9.81,0,0,0\n", i, &step[1..]);
        }
        let path = dir.path().join("tiny-step.csv");
        std::fs::write(&path, text).unwrap();
        let o = score_cpu(&weights, &["--input", s(&path), "--resample"]);
        assert_eq!(o.status.code(), Some(1), "{step}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("--resample handles"),
            "{step}: {}",
            stderr(&o)
        );
    }
}

#[test]
fn case06_and_07_npy_headers_that_lie_are_refused_before_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let tiny = dir.path().join("tiny.npy");
    std::fs::write(&tiny, b"\x93NUMPY\x02\x00\xff\xff\xff\xff").unwrap();
    let npy_v1 = |shape: &str, data: usize| {
        let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
        let pad = 64 - (10 + dict.len() + 1) % 64;
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&((dict.len() + pad + 1) as u16).to_le_bytes());
        bytes.extend_from_slice(dict.as_bytes());
        bytes.extend(std::iter::repeat_n(b' ', pad));
        bytes.push(b'\n');
        bytes.extend(std::iter::repeat_n(0u8, data));
        bytes
    };
    let huge = dir.path().join("huge.npy");
    std::fs::write(&huge, npy_v1("(144115188075855872, 400, 6)", 9_600)).unwrap();
    let wraps = dir.path().join("wraps.npy");
    // 2^62 · 6 · 4 bytes wraps to 0 in 64 bits.
    std::fs::write(&wraps, npy_v1("(4611686018427387904, 6)", 0)).unwrap();
    for (file, needle) in [
        (&tiny, "at most 65536"),
        (&huge, "more bytes than any file holds"),
        (&wraps, "more bytes than any file holds"),
    ] {
        let o = score_cpu(&weights, &["--input", s(file)]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{}", stderr(&o));
        let o = rlcnn(&[
            "segment",
            s(file),
            "--output",
            s(&dir.path().join("w.npy")),
            "--index",
            s(&dir.path().join("i.csv")),
        ]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    }
    let o = rlcnn(&["verify", "--weights", s(&weights), "--input", s(&huge)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
}

#[test]
fn case08_every_numeric_option_has_a_range() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let rec = dir.path().join("rec.csv");
    write_recording(&rec, 3_000, &[1_000], 8);
    let (w, r) = (s(&weights), s(&rec));
    let out = dir.path().join("o");
    let o_ = s(&out);
    let segment = |extra: &[&'static str]| {
        let mut a = vec!["segment", r, "--output", o_, "--index", o_];
        a.extend_from_slice(extra);
        a
    };
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            segment(&["--refractory-samples", "18446744073709551615"]),
            "--refractory-samples",
        ),
        (
            segment(&["--refractory-samples", "0"]),
            "--refractory-samples",
        ),
        (
            segment(&["--baseline-samples", "10000000000"]),
            "--baseline-samples",
        ),
        (
            segment(&["--noise-block-samples", "10"]),
            "--noise-block-samples",
        ),
        (segment(&["--threshold-k", "nan"]), "--threshold-k"),
        (segment(&["--threshold-k=-1"]), "--threshold-k"),
        (segment(&["--threshold-k", "1e300"]), "--threshold-k"),
        (
            segment(&["--pre-trigger-samples", "400"]),
            "--pre-trigger-samples",
        ),
        (segment(&["--rate-hz", "0"]), "--rate-hz"),
        (segment(&["--rate-hz", "inf"]), "--rate-hz"),
        (segment(&["--max-gap-periods", "1"]), "--max-gap-periods"),
        (
            vec!["score", "--weights", w, "--input", r, "--threshold-k", "0"],
            "--threshold-k",
        ),
        (
            vec![
                "score",
                "--weights",
                w,
                "--input",
                r,
                "--accel-full-scale",
                "nan",
            ],
            "--accel-full-scale",
        ),
        (
            vec![
                "score",
                "--weights",
                w,
                "--input",
                r,
                "--gyro-full-scale",
                "0",
            ],
            "--gyro-full-scale",
        ),
        (
            vec!["score", "--weights", w, "--input", r, "--batch-size", "0"],
            "--batch-size",
        ),
        (
            vec!["score", "--weights", w, "--input", r, "--max-batch", "0"],
            "--max-batch",
        ),
        (
            vec![
                "score",
                "--weights",
                w,
                "--input",
                r,
                "--gpu-timeout-s",
                "0",
            ],
            "--gpu-timeout-s",
        ),
        (
            vec!["score", "--weights", w, "--input", r, "--threads", "0"],
            "--threads",
        ),
        (
            vec!["verify", "--weights", w, "--input", r, "--max-batch", "0"],
            "--max-batch",
        ),
        (
            vec!["verify", "--weights", w, "--input", r, "--abs-tol", "nan"],
            "--abs-tol",
        ),
        (
            vec!["verify", "--weights", w, "--input", r, "--rel-tol=-1"],
            "--rel-tol",
        ),
        (vec!["bench", "--runs", "0"], "--runs"),
        (vec!["bench", "--batches", "1,0"], "--batches"),
        (vec!["bench", "--budget-s", "nan"], "--budget-s"),
        (
            vec!["bench", "--profile-batches", "100000"],
            "--profile-batches",
        ),
        (
            vec!["synth", "--out", o_, "--trials-per-point", "0"],
            "--trials-per-point",
        ),
        (
            vec!["synth", "--out", o_, "--trials-per-point", "100000000000"],
            "--trials-per-point",
        ),
        (
            vec!["eval", "--weights", w, "--data", o_, "--case", "6"],
            "--case",
        ),
        (
            vec!["train", "--data", o_, "--out", o_, "--case", "0"],
            "--case",
        ),
        (
            vec!["train", "--data", o_, "--out", o_, "--epochs", "0"],
            "--epochs",
        ),
        (
            vec!["train", "--data", o_, "--out", o_, "--learning-rate", "nan"],
            "--learning-rate",
        ),
        (
            vec!["train", "--data", o_, "--out", o_, "--batch-size", "0"],
            "--batch-size",
        ),
        (
            vec![
                "train",
                "--data",
                o_,
                "--out",
                o_,
                "--lstm-forget-bias",
                "inf",
            ],
            "--lstm-forget-bias",
        ),
    ];
    for (args, option) in cases {
        let o = rlcnn(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(option), "{args:?}: {}", stderr(&o));
        assert!(!out.exists());
    }
    // A file with no windows verifies nothing: an error, not a PASS.
    let empty = dir.path().join("empty.npy");
    rlcnn::pipeline::input::write_npy_windows(&empty, &[]).unwrap();
    let o = rlcnn(&["verify", "--weights", w, "--input", s(&empty)]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert!(stderr(&o).contains("nothing to verify"), "{}", stderr(&o));
}

#[test]
fn case09_weights_that_are_not_a_regular_file_or_lie_about_their_size_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec.csv");
    write_recording(&rec, 3_000, &[1_000], 9);
    let fifo = dir.path().join("fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    // A 4 GiB sparse file (no disk used) that says its header is 100 bytes.
    let sparse = dir.path().join("sparse.safetensors");
    {
        use std::io::Write;
        let mut f = std::fs::File::create(&sparse).unwrap();
        f.write_all(&100u64.to_le_bytes()).unwrap();
        f.write_all(&[b' '; 100]).unwrap();
        f.set_len(4 << 30).unwrap();
    }
    let huge_header = dir.path().join("huge-header.safetensors");
    std::fs::write(&huge_header, u64::MAX.to_le_bytes()).unwrap();
    for (weights, needle) in [
        (Path::new("/dev/zero"), "not a regular file"),
        (fifo.as_path(), "not a regular file"),
        (sparse.as_path(), "not JSON"),
        (huge_header.as_path(), "header length"),
    ] {
        let o = score_cpu(weights, &["--input", s(&rec)]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{}", stderr(&o));
        assert!(stderr(&o).contains(s(weights)), "{}", stderr(&o));
    }
}

#[test]
fn case10_a_gpu_that_does_not_finish_in_time_ends_the_run_and_leaves_the_old_output() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = dir.path().join("w.npy");
    rlcnn::pipeline::input::write_npy_windows(&input, &common::random_windows(8, 10)).unwrap();
    let out = dir.path().join("scores.csv");
    std::fs::write(&out, "an earlier run's scores\n").unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--backend",
        "gpu",
        "--gpu-timeout-s",
        "0.000001",
        "--output",
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("did not finish"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(&out).unwrap(),
        "an earlier run's scores\n"
    );
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
fn case11_exit_codes_have_one_meaning_each() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let good = dir.path().join("good.npy");
    rlcnn::pipeline::input::write_npy_windows(&good, &common::random_windows(3, 11)).unwrap();
    let mut windows = common::random_windows(3, 12);
    windows[1].values_mut()[5] = f32::NAN;
    let rejected = dir.path().join("rejected.npy");
    rlcnn::pipeline::input::write_npy_windows(&rejected, &windows).unwrap();
    let broken = dir.path().join("broken.csv");
    std::fs::write(&broken, "t,ax\n0,1\n").unwrap();
    let code = |inputs: &[&Path]| {
        let mut args = vec!["--input"];
        args.extend(inputs.iter().map(|p| s(p)));
        score_cpu(&weights, &args).status.code()
    };
    assert_eq!(code(&[&good]), Some(0), "every window scored");
    assert_eq!(
        code(&[&good, &rejected]),
        Some(3),
        "windows rejected, every input read"
    );
    assert_eq!(code(&[&good, &broken]), Some(4), "an input failed");
    assert_eq!(
        code(&[&rejected, &broken]),
        Some(4),
        "an input failed and windows rejected"
    );
    assert_eq!(code(&[&broken]), Some(1), "nothing could be read");
    let o = score_cpu(&weights, &["--input", s(&good), "--no-such-option"]);
    assert_eq!(o.status.code(), Some(2), "usage");
}

#[test]
fn case12_segment_writes_its_outputs_whole_or_not_at_all() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (windows, index) = (d.join("w.npy"), d.join("index.csv"));
    std::fs::write(&windows, "old windows").unwrap();
    std::fs::write(&index, "old index").unwrap();
    let broken = d.join("broken.csv");
    std::fs::write(&broken, "t,ax\n0,1\n").unwrap();
    let o = rlcnn(&[
        "segment",
        s(&broken),
        "--output",
        s(&windows),
        "--index",
        s(&index),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("nothing was written"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&windows).unwrap(), "old windows");
    assert_eq!(std::fs::read_to_string(&index).unwrap(), "old index");
    assert!(hidden_files(d).is_empty(), "{:?}", hidden_files(d));

    let recs = d.join("recs");
    std::fs::create_dir(&recs).unwrap();
    write_recording(&recs.join("a.csv"), 6_000, &[1_000, 3_000, 5_800], 12);
    write_recording(&recs.join("b.csv"), 4_000, &[2_000], 13);
    let o = rlcnn(&[
        "segment",
        s(&recs),
        "--output",
        s(&windows),
        "--index",
        s(&index),
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "one edge collision: {}",
        stderr(&o)
    );
    let npy = npyz::NpyFile::new(std::fs::File::open(&windows).unwrap()).unwrap();
    assert_eq!(
        npy.shape(),
        &[3, 400, 6],
        "the streamed header's count was patched in"
    );
    let values: Vec<f32> = npy.into_vec().unwrap();
    assert_eq!(values.len(), 3 * 2_400);
    let index_rows = rows(&std::fs::read_to_string(&index).unwrap());
    assert_eq!(index_rows.len(), 4);
    let numbered: Vec<&str> = index_rows.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(numbered, ["0", "1", "", "2"]);
    // The windows are the recordings' own samples, as `score` reads them.
    let rec =
        rlcnn::pipeline::recording::read_csv(&recs.join("b.csv"), &Default::default()).unwrap();
    let onset: usize = index_rows[3][2].parse().unwrap();
    assert_eq!(values[2 * 2_400], rec.samples[onset - 30][0]);
    assert!(hidden_files(d).is_empty(), "{:?}", hidden_files(d));
}

#[test]
fn case13_outputs_go_through_unique_temporary_files_and_a_folder_is_refused_first() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("scores.csv");
    let a = rlcnn::core::files::PendingFile::create(&target).unwrap();
    let b = rlcnn::core::files::PendingFile::create(&target).unwrap();
    assert_ne!(
        a.temp_path(),
        b.temp_path(),
        "two runs never share a temporary file"
    );
    for p in [&a, &b] {
        assert_eq!(p.temp_path().parent(), Some(dir.path()));
        assert!(p
            .temp_path()
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with(".scores.csv."));
    }
    a.write_all_and_commit(b"first\n").unwrap();
    {
        // The permissions of any new file (0666 less the umask), not a
        // temporary file's owner-only 0600.
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&target).unwrap().permissions().mode() & 0o777;
        let umask = Command::new("sh").args(["-c", "umask"]).output().unwrap();
        let umask = u32::from_str_radix(String::from_utf8_lossy(&umask.stdout).trim(), 8).unwrap();
        assert_eq!(mode, 0o666 & !umask, "mode {mode:o}, umask {umask:o}");
    }
    drop(b); // an interrupted run: its temporary file goes, the output stays
    assert_eq!(std::fs::read_to_string(&target).unwrap(), "first\n");
    assert!(hidden_files(dir.path()).is_empty());

    // An --output that is a folder is refused before anything else, even
    // before the (here missing) weights are looked at.
    let folder = dir.path().join("out");
    std::fs::create_dir(&folder).unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&dir.path().join("missing.safetensors")),
        "--input",
        s(&target),
        "--output",
        s(&folder),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("is a folder"), "{}", stderr(&o));
    // An --output in a folder that does not exist, likewise.
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&dir.path().join("missing.safetensors")),
        "--input",
        s(&target),
        "--output",
        s(&dir.path().join("no/such/folder/x.csv")),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cannot be used"), "{}", stderr(&o));
}

#[test]
fn case14_folder_inputs_any_case_each_once_and_never_the_runs_own_output() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    write_recording(&data.join("A.CSV"), 3_000, &[1_000], 14);
    write_recording(&data.join("b.csv"), 3_000, &[1_500], 15);
    rlcnn::pipeline::input::write_npy_windows(data.join("c.Npy"), &common::random_windows(2, 16))
        .unwrap();
    write_recording(&data.join(".hidden.csv"), 3_000, &[1_000], 17);
    std::fs::write(data.join("notes.txt"), "not data").unwrap();
    let out = data.join("scores.csv");
    let score = || {
        score_cpu(
            &weights,
            &[
                "--input",
                s(&data),
                s(&data.join("b.csv")),
                "--output",
                s(&out),
            ],
        )
    };
    let o = score();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("named twice"), "{}", stderr(&o));
    let first = std::fs::read_to_string(&out).unwrap();
    let sources: std::collections::BTreeSet<String> =
        rows(&first).iter().map(|r| r[1].clone()).collect();
    let names: Vec<String> = sources
        .iter()
        .map(|p| {
            Path::new(p)
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    assert_eq!(names, ["A.CSV", "b.csv", "c.Npy"], "{first}");
    assert_eq!(rows(&first).len(), 4, "b.csv once: {first}");
    // Run again: scores.csv is now in the folder, and is not read back.
    let o = score();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), first);
}

#[test]
fn case15_a_recording_too_short_for_a_collision_is_said_so() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let short = dir.path().join("short.csv");
    write_recording(&short, 250, &[], 18);
    let summary = dir.path().join("summary.json");
    let o = score_cpu(
        &weights,
        &["--input", s(&short), "--summary-json", s(&summary)],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(rows(&stdout(&o)).len(), 0);
    assert!(
        stderr(&o).contains("short.csv: 250 samples")
            && stderr(&o).contains("no collision can be found"),
        "{}",
        stderr(&o)
    );
    let sj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(sj["inputs_too_short"], 1, "{sj}");
    assert!(
        sj["notes"][0].as_str().unwrap().contains("250 samples"),
        "{sj}"
    );
    let o = rlcnn(&[
        "segment",
        s(&short),
        "--output",
        s(&dir.path().join("w.npy")),
        "--index",
        s(&dir.path().join("i.csv")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("250 samples"), "{}", stderr(&o));
}

#[test]
fn case16_only_valid_shards_can_be_made() {
    use rlcnn::pipeline::recording::Shard;
    assert!(Shard::new(0, 0).is_err());
    assert!(Shard::new(1, 0).is_err());
    assert!(Shard::new(0, 3).is_err());
    assert!(Shard::new(4, 3).is_err());
    for bad in [
        "0/0",
        "1/0",
        "3/2",
        "x/2",
        "1/",
        "/",
        "-1/3",
        "1/4294967296",
    ] {
        assert!(Shard::parse(bad).is_err(), "{bad}");
    }
    let all: Vec<Shard> = (1..=3).map(|k| Shard::new(k, 3).unwrap()).collect();
    for name in ["a.csv", "b.csv", "rec-0001.npy", ""] {
        let owners = all.iter().filter(|s| s.contains(Path::new(name))).count();
        assert_eq!(owners, 1, "{name}");
    }
}

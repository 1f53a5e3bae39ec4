//! Bad input, ordinary mistakes and failures, end to end through the `rlcnn`
//! binary: each case ends in a clear error or a correct result, never lost
//! or overwritten data, a panic or a hang. The book's table (docs/src/bad-input.md)
//! "What rlcnn does with bad input" lists the same cases by number: cases
//! 1–8 (files, recordings, headers, options) here, 9–16 (weights, devices,
//! exit codes, outputs, folders, shards) in `bad_input_runs.rs`.

mod common;

use common::bad_input::*;
use common::cli::{rlcnn, s, stderr, stdout};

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
    // with --max-gap-periods 1.2; either way a later onset carries the time
    // recorded for it, 0.4 periods later.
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
    assert!((onset_time(&[]) - base - 0.4 / 1_500.0).abs() < 1e-5);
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
            vec!["score", "--weights", w, "--input", r, "--threads", "100000"],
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
        (
            vec!["train", "--data", o_, "--out", o_, "--weight-decay", "2"],
            "--weight-decay",
        ),
        (
            vec!["train", "--data", o_, "--out", o_, "--optimizer", "sgd"],
            "--optimizer",
        ),
        (
            vec!["train", "--data", o_, "--out", o_, "--threads", "100000"],
            "--threads",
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

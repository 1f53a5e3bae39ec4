//! The `rlcnn` binary end to end: init-weights and score, on windows in
//! every layout and format, and bad input.

mod common;

use std::path::Path;

use npyz::WriterBuilder;
use rlcnn::pipeline::input::write_npy_windows;

use common::cli::{init_weights, rlcnn, s, stderr, stdout, write_f64_npy};

#[test]
fn init_weights_then_score_writes_one_row_per_window() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let mut windows = common::random_windows(6, 1);
    windows[3].values_mut()[17 * 6 + 4] = f32::NAN;
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &windows).unwrap();
    let out = dir.path().join("out.csv");
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--output",
        s(&out),
        "--backend",
        "cpu",
        "--batch-size",
        "4",
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "rejected windows give exit code 3: {}",
        stderr(&o)
    );
    let csv = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "index,source,window,onset_sample,onset_time_s,p_upper,half,p_leaf_1,p_leaf_2,p_leaf_3,p_leaf_4,region,p_region,reason"
    );
    assert_eq!(lines.len(), 7);
    let mut rejected_row = vec!["3".to_string(), s(&input).to_string(), "3".into()];
    rejected_row.extend(std::iter::repeat_n(String::new(), 10));
    rejected_row.push("\"non-finite value (NaN or Inf) at sample 17, axis gy\"".into());
    assert_eq!(lines[4], rejected_row.join(","));
    for (i, line) in lines[1..].iter().enumerate() {
        let cols: Vec<&str> = line.split(',').collect();
        assert_eq!(cols[0], i.to_string());
        if i == 3 {
            continue;
        }
        assert_eq!(cols.len(), 14);
        assert_eq!(
            (cols[1], cols[2], cols[3], cols[4]),
            (s(&input), i.to_string().as_str(), "", "")
        );
        let p_upper: f32 = cols[5].parse().unwrap();
        assert_eq!(cols[6], if p_upper >= 0.5 { "U" } else { "L" });
        let leaf: Vec<f32> = cols[7..11].iter().map(|c| c.parse().unwrap()).collect();
        assert!((leaf.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let region: usize = cols[11].trim_start_matches('R').parse().unwrap();
        assert!(if cols[6] == "U" {
            (1..=4).contains(&region)
        } else {
            (5..=8).contains(&region)
        });
        assert_eq!(cols[13], "");
    }
    assert!(!dir.path().join("out.csv.partial").exists());

    // Same input, byte-identical output; JSON Lines carries the same rows.
    let out2 = dir.path().join("out2.csv");
    rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--output",
        s(&out2),
        "--backend",
        "cpu",
        "-q",
    ]);
    assert_eq!(std::fs::read(&out2).unwrap(), csv.as_bytes());
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--format",
        "jsonl",
        "--backend",
        "cpu",
    ]);
    let jsonl = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<serde_json::Value> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 6);
    assert_eq!(rows[3]["reason_code"], "non-finite");
    assert_eq!(
        rows[0]["region"].as_str().unwrap(),
        lines[1].split(',').nth(11).unwrap()
    );
}

#[test]
fn f64_windows_are_accepted() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let input = dir.path().join("f64.npy");
    write_f64_npy(&input, &[2, 400, 6], &common::random_vec(4800, 3, 0.0, 1.0));
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(String::from_utf8(o.stdout).unwrap().lines().count(), 3);
}

#[test]
fn bad_inputs_fail_with_a_message_naming_the_file_and_problem() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let wrong_shape = dir.path().join("wrong_shape.npy");
    write_f64_npy(&wrong_shape, &[2, 400, 5], &vec![0.0; 4000]);
    let int_dtype = dir.path().join("ints.npy");
    {
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[1, 400, 6])
            .writer(std::io::BufWriter::new(
                std::fs::File::create(&int_dtype).unwrap(),
            ))
            .begin_nd()
            .unwrap();
        w.extend(vec![1i32; 2400]).unwrap();
        w.finish().unwrap();
    }
    let truncated = dir.path().join("truncated.npy");
    write_npy_windows(&truncated, &common::random_windows(3, 2)).unwrap();
    let bytes = std::fs::read(&truncated).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() - 100]).unwrap();
    let text = dir.path().join("text.npy");
    std::fs::write(&text, "index,ax\n1,2\n").unwrap();
    let missing = dir.path().join("missing.npy");
    let cases: [(&Path, &str); 5] = [
        (&wrong_shape, "expected [N, 400, 6]"),
        (&int_dtype, "expected float32 or float64"),
        (&truncated, "truncated: the header declares 3 windows"),
        (&text, "not an NPY file"),
        (&missing, "No such file"),
    ];
    for (input, needle) in cases {
        let out = dir.path().join("out.csv");
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(input),
            "--output",
            s(&out),
            "--backend",
            "cpu",
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(
            err.contains(s(input)) && err.contains(needle),
            "{input:?}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        assert!(!out.exists() && !dir.path().join("out.csv.partial").exists());
    }
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&dir.path().join("nope.safetensors")),
        "--input",
        s(&truncated),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("nope.safetensors"));
}

#[test]
fn channels_first_windows_score_like_their_transpose() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let windows = common::random_windows(3, 50);
    let samples_first = dir.path().join("sf.npy");
    write_npy_windows(&samples_first, &windows).unwrap();
    let channels_first = dir.path().join("cf.npy");
    let transposed: Vec<f64> = windows
        .iter()
        .flat_map(|w| (0..6).flat_map(move |a| (0..400).map(move |t| w.value(t, a) as f64)))
        .collect();
    write_f64_npy(&channels_first, &[3, 6, 400], &transposed);
    let run = |input: &Path, layout: &str| {
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(input),
            "--backend",
            "cpu",
            "--layout",
            layout,
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let out = String::from_utf8(o.stdout).unwrap();
        out.lines()
            .map(|l| l.split(',').skip(5).collect::<Vec<_>>().join(","))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        run(&samples_first, "samples-first"),
        run(&channels_first, "channels-first")
    );
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&channels_first),
        "--backend",
        "cpu",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("expected [N, 400, 6]"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn npy_output_holds_the_probabilities_row_for_row() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let mut windows = common::random_windows(4, 60);
    windows[2].values_mut()[5] = f32::NAN;
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &windows).unwrap();
    let (npy, csv) = (dir.path().join("p.npy"), dir.path().join("p.csv"));
    for (out, format) in [(&npy, "npy"), (&csv, "csv")] {
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&input),
            "--backend",
            "cpu",
            "--format",
            format,
            "--output",
            s(out),
        ]);
        assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    }
    let file = npyz::NpyFile::new(std::fs::File::open(&npy).unwrap()).unwrap();
    assert_eq!(file.shape(), &[4, 6]);
    let values: Vec<f32> = file.into_vec().unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    for (row, line) in values.chunks_exact(6).zip(text.lines().skip(1)) {
        let cols: Vec<&str> = line.split(',').collect();
        if cols[5].is_empty() {
            assert!(row.iter().all(|v| v.is_nan()));
            continue;
        }
        assert_eq!(row[0].to_string(), cols[5]);
        assert_eq!(row[4].to_string(), cols[10]);
        assert_eq!(format!("R{}", row[5]), cols[11]);
    }
}

#[test]
fn full_scale_options_reject_clipped_windows() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &common::random_windows(2, 70)).unwrap();
    // Values are in [0, 1): a full scale of 0.5 on the accelerometer clips both.
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--backend",
        "cpu",
        "--accel-full-scale",
        "0.5",
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert_eq!(
        out.lines().filter(|l| l.contains("sensor clipped")).count(),
        2,
        "{out}"
    );
    assert!(stderr(&o).contains("2 clipped"), "{}", stderr(&o));
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--backend",
        "cpu",
        "--gyro-full-scale",
        "2",
    ]);
    assert!(o.status.success(), "nothing reaches 2: {}", stderr(&o));
}

#[test]
fn a_file_failing_part_way_keeps_the_rows_before_the_failure() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    // Two noise blocks and a bit: the first collision is decided and scored
    // before the reader reaches the bad line.
    let rec = common::synthetic_recording(150_000, &[2_000, 149_000], 6);
    let mut text = common::csv_of(&rec, "t,ax,ay,az,gx,gy,gz");
    let bad_line = 140_000;
    let at = text.match_indices('\n').nth(bad_line - 2).unwrap().0 + 1;
    text.insert_str(at, "0.0,oops,0,0,0,0,0\n");
    let path = dir.path().join("late.csv");
    std::fs::write(&path, text).unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&path),
        "--backend",
        "cpu",
        "-q",
    ]);
    // The only input failed part-way: the collision before the bad line
    // keeps its row, and the file is listed as failed (exit 4).
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(4), "{err}");
    let rows: Vec<String> = stdout(&o).lines().skip(1).map(String::from).collect();
    assert_eq!(rows.len(), 1, "{}", stdout(&o));
    let onset: usize = rows[0].split(',').nth(3).unwrap().parse().unwrap();
    assert!(
        rows[0].contains("late.csv") && onset.abs_diff(2_000) <= 3,
        "{}",
        rows[0]
    );
    assert!(
        err.contains("late.csv")
            && err.contains(&format!("line {bad_line}"))
            && err.contains("oops"),
        "{err}"
    );
    // Beside a good file, the run goes on: the rows before the failure stay.
    let good = dir.path().join("good.csv");
    std::fs::write(
        &good,
        common::csv_of(
            &common::synthetic_recording(3_000, &[1_000], 1),
            "t,ax,ay,az,gx,gy,gz",
        ),
    )
    .unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&good),
        s(&path),
        "--backend",
        "cpu",
    ]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    assert!(stderr(&o).contains("input failed"), "{}", stderr(&o));
    let out = String::from_utf8(o.stdout).unwrap();
    let sources: Vec<&str> = out
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap())
        .collect();
    assert_eq!(sources.len(), 2, "{out}");
    assert!(sources[0].ends_with("good.csv") && sources[1].ends_with("late.csv"));
}

//! The `rlcnn` binary end to end: init-weights, score, info, and bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use npyz::WriterBuilder;
use rlcnn::pipeline::input::write_npy_windows;

use common::cli::{rlcnn, s, stderr};

fn init_weights(dir: &Path) -> PathBuf {
    let w = dir.join("w.safetensors");
    let o = rlcnn(&[
        "init-weights",
        "--seed",
        "5",
        "--out",
        s(&w),
        "--dtype",
        "f16",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    w
}

fn write_f64_npy(path: &Path, shape: &[u64], values: &[f64]) {
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(std::io::BufWriter::new(
            std::fs::File::create(path).unwrap(),
        ))
        .begin_nd()
        .unwrap();
    w.extend(values.iter().copied()).unwrap();
    w.finish().unwrap();
}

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
fn info_describes_the_model_and_the_weights() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let o = rlcnn(&["info", "--weights", s(&weights)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8(o.stdout).unwrap();
    for needle in [
        "rl-cnn (39578441 parameters)",
        "13108224",
        "provenance = untrained",
        "stored as f16",
        "100×2×64",
    ] {
        assert!(text.contains(needle), "{needle:?} not in\n{text}");
    }
}

#[test]
fn gpu_scoring_agrees_with_cpu_and_verify_passes() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &common::random_windows(5, 11)).unwrap();
    let run = |backend: &str| {
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&input),
            "--backend",
            backend,
        ]);
        assert!(o.status.success(), "{backend}: {}", stderr(&o));
        (String::from_utf8(o.stdout.clone()).unwrap(), stderr(&o))
    };
    let (gpu, gpu_err) = run("gpu");
    let (cpu, cpu_err) = run("cpu");
    let (reference, reference_err) = run("reference");
    assert!(gpu_err.contains("backend: gpu"), "{gpu_err}");
    assert!(cpu_err.contains("backend: cpu ("), "{cpu_err}");
    assert!(
        reference_err.contains("backend: reference"),
        "{reference_err}"
    );
    // Auto takes a hardware GPU; with only a software adapter (lavapipe, as in
    // CI) it takes the native CPU backend unless an adapter is named.
    let (_, auto_err) = run("auto");
    let software_only = rlcnn::backend::gpu::list_adapters()
        .iter()
        .all(|a| a.software);
    let expected = if software_only {
        "backend: cpu"
    } else {
        "backend: gpu"
    };
    assert!(auto_err.contains(expected), "auto: {auto_err}");
    if software_only {
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&input),
            "--adapter",
            "llvmpipe",
        ]);
        assert!(
            stderr(&o).contains("backend: gpu"),
            "a named adapter is used: {}",
            stderr(&o)
        );
        assert_eq!(String::from_utf8(o.stdout).unwrap(), gpu);
    }
    assert_eq!(regions(&gpu), regions(&reference));
    assert_eq!(regions(&cpu), regions(&reference));

    let o = rlcnn(&["verify", "--weights", s(&weights), "--input", s(&input)]);
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert!(o.status.success(), "{out}{}", stderr(&o));
    assert!(
        out.contains("verify: PASS") && out.contains("p_leaf_4") && out.contains("compared:  gpu"),
        "{out}"
    );
    // The native CPU backend against the reference, in each precision and
    // on the portable path too.
    for args in [
        vec!["--backend", "cpu"],
        vec![
            "--backend",
            "cpu",
            "--precision",
            "int8",
            "--abs-tol",
            "1e-2",
        ],
        vec![
            "--backend",
            "cpu",
            "--cpu-isa",
            "portable",
            "--threads",
            "3",
        ],
    ] {
        let mut all = vec!["verify", "--weights", s(&weights), "--input", s(&input)];
        all.extend(&args);
        let o = rlcnn(&all);
        let out = String::from_utf8(o.stdout.clone()).unwrap();
        assert!(o.status.success(), "{args:?}: {out}{}", stderr(&o));
        assert!(
            out.contains("verify: PASS") && out.contains("compared:  cpu ("),
            "{out}"
        );
        if args.contains(&"portable") {
            assert!(out.contains("cpu (portable, "), "{out}");
        }
    }
    // A tolerance nothing can meet makes verify fail with its own exit code:
    // f32 GPU sums are never all bit-equal to the f64 reference's rounding.
    let o = rlcnn(&[
        "verify",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--abs-tol",
        "0",
        "--rel-tol",
        "0",
    ]);
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert_eq!(o.status.code(), Some(5), "{out}{}", stderr(&o));
    assert!(out.contains("verify: FAIL"), "{out}");
    assert!(!out.contains("values beyond tolerance: 0\n"), "{out}");
}

#[test]
fn adapter_selection_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &common::random_windows(1, 12)).unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&input),
        "--backend",
        "gpu",
        "--adapter",
        "no-such-gpu",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("no adapter name contains \"no-such-gpu\"") && err.contains("found:"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // No adapter at all (a backend this machine lacks): say how to get one.
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args([
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&input),
            "--backend",
            "gpu",
        ])
        .env("WGPU_BACKEND", "dx12")
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("no GPU adapter found") && err.contains("mesa-vulkan-drivers"),
        "{err}"
    );
    // Auto falls back to the CPU reference then.
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(["score", "--weights", s(&weights), "--input", s(&input)])
        .env("WGPU_BACKEND", "dx12")
        .output()
        .unwrap();
    assert!(
        o.status.success() && stderr(&o).contains("backend: cpu"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn info_lists_the_compute_adapters() {
    let o = rlcnn(&["info"]);
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(o.status.success());
    assert!(
        text.contains("compute adapters (") && text.contains("backend Vulkan"),
        "{text}"
    );
    // Lavapipe (CI) says which kernel variant its subgroups select.
    assert!(
        text.contains("subgroups of 8 lanes (subgroup8 kernels)"),
        "{text}"
    );
}

#[test]
fn bench_reports_latency_throughput_and_memory_as_json() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let o = rlcnn(&[
        "bench",
        "--runs",
        "3",
        "--warmup",
        "1",
        "--batches",
        "1,2",
        "--budget-s",
        "0.05",
        "--max-batch",
        "4",
        "--profile-batches",
        "1",
        "--json",
        s(&json),
    ]);
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert!(o.status.success(), "{out}{}", stderr(&o));
    assert!(
        out.contains("adapter: ") && out.contains("p99") && out.contains("windows/s"),
        "{out}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["latency_batch1"]["runs"], 3);
    let p50 = v["latency_batch1"]["p50_ms"].as_f64().unwrap();
    let max = v["latency_batch1"]["max_ms"].as_f64().unwrap();
    assert!(p50 > 0.0 && p50 <= max);
    assert_eq!(v["throughput"].as_array().unwrap().len(), 2);
    assert!(
        v["memory"]["model_bytes"].as_u64().unwrap() > 150_000_000,
        "the f32 model is ~158 MB on the device"
    );
    assert_eq!(v["memory"]["max_batch"], 4);
    let model = v["memory"]["model_bytes"].as_u64().unwrap();
    let b2 = v["memory"]["model_plus_batch_bytes"]["2"].as_u64().unwrap();
    let b1 = v["memory"]["model_plus_batch_bytes"]["1"].as_u64().unwrap();
    assert!(
        b1 > model && b2 - b1 == b1 - model,
        "linear in B: {model} {b1} {b2}"
    );
    assert!(v["ceilings"]["fma_gflop_s"].as_f64().unwrap() > 0.0);
    assert!(v["kernel_profiles"]["1"]
        .as_array()
        .is_some_and(|k| !k.is_empty()));
    assert!(v["floor"]["flops_per_inference"].as_u64().unwrap() > 140_000_000);
    let o = rlcnn(&["bench", "--budget-s", "0"]);
    assert_eq!(o.status.code(), Some(2), "a usage error: {}", stderr(&o));
    assert!(stderr(&o).contains("--budget-s"), "{}", stderr(&o));
}

#[test]
fn segment_then_score_recordings_in_a_folder() {
    let dir = tempfile::tempdir().unwrap();
    let rec_dir = dir.path().join("recordings");
    std::fs::create_dir(&rec_dir).unwrap();
    let header = "t,ax,ay,az,gx,gy,gz";
    std::fs::write(
        rec_dir.join("a.csv"),
        common::csv_of(
            &common::synthetic_recording(3_000, &[800, 1_900], 1),
            header,
        ),
    )
    .unwrap();
    std::fs::write(
        rec_dir.join("b.csv"),
        common::csv_of(
            &common::synthetic_recording(2_000, &[1_000, 1_800], 2),
            header,
        ),
    )
    .unwrap();
    std::fs::write(rec_dir.join("c.csv"), "t,ax\n0,1\n").unwrap();
    let (windows, index) = (dir.path().join("w.npy"), dir.path().join("index.csv"));
    let o = rlcnn(&[
        "segment",
        s(&rec_dir),
        "--output",
        s(&windows),
        "--index",
        s(&index),
    ]);
    let err = stderr(&o);
    assert_eq!(
        o.status.code(),
        Some(4),
        "a failed file (4 wins over the edge collision's 3): {err}"
    );
    assert!(
        err.contains("c.csv") && err.contains("missing column"),
        "{err}"
    );
    let text = std::fs::read_to_string(&index).unwrap();
    let rows: Vec<Vec<String>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    assert_eq!(rows.len(), 4, "{text}");
    let onsets: Vec<i64> = rows.iter().map(|r| r[2].parse().unwrap()).collect();
    for (got, want) in onsets.iter().zip([800, 1_900, 1_000, 1_800]) {
        assert!((got - want).abs() <= 2, "{text}");
    }
    assert!(rows[0][1].ends_with("a.csv") && rows[2][1].ends_with("b.csv"));
    assert_eq!(rows[3][0], "", "1 800 + 370 > 2 000: no window");
    assert!(rows[3][4].contains("too close"), "{text}");
    assert_eq!(rows[2][0], "2");
    let weights = init_weights(dir.path());
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&windows),
        "--backend",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        String::from_utf8(o.stdout).unwrap().lines().count(),
        4,
        "header + 3 windows"
    );

    // The recordings scored directly: every collision a row, with provenance;
    // the unreadable file is reported and the others go on (exit 4).
    let summary = dir.path().join("summary.json");
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&rec_dir),
        "--backend",
        "cpu",
        "--summary-json",
        s(&summary),
    ]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    let sj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let counts = (
        sj["windows"].as_u64(),
        sj["scored"].as_u64(),
        sj["inputs_failed"].as_u64(),
    );
    assert_eq!(counts, (Some(4), Some(3), Some(1)), "{sj}");
    assert_eq!(sj["rejected_by_reason"]["too-close-to-edge"], 1);
    assert!(stderr(&o).contains("1 too-close-to-edge"), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("input failed") && stderr(&o).contains("c.csv"),
        "{}",
        stderr(&o)
    );
    let out = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<Vec<&str>> = out
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 4, "{out}");
    assert!(rows[0][1].ends_with("a.csv") && rows[3][1].ends_with("b.csv"));
    assert_eq!(
        (rows[2][2], rows[3][2]),
        ("0", "1"),
        "collision index within its recording"
    );
    assert!((rows[1][3].parse::<i64>().unwrap() - 1_900).abs() <= 2);
    let t: f64 = rows[1][4].parse().unwrap();
    assert!(
        (t - 1_900.0 / 1500.0).abs() < 3.0 / 1500.0,
        "onset time {t}"
    );
    assert!(
        rows[0][11].starts_with('R') && rows[3][11].is_empty() && rows[3][13].contains("too close"),
        "{out}"
    );
}

#[test]
fn shards_cover_the_inputs_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let data = dir.path().join("windows");
    std::fs::create_dir(&data).unwrap();
    for i in 0..7 {
        write_npy_windows(
            data.join(format!("part{i}.npy")),
            &common::random_windows(1, 40 + i),
        )
        .unwrap();
    }
    let mut seen: Vec<String> = Vec::new();
    for k in 1..=3 {
        let shard = format!("{k}/3");
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&data),
            "--backend",
            "cpu",
            "--shard",
            &shard,
        ]);
        assert!(o.status.success(), "{shard}: {}", stderr(&o));
        let out = String::from_utf8(o.stdout).unwrap();
        assert!(
            out.starts_with("index,source"),
            "every shard writes a header"
        );
        seen.extend(
            out.lines()
                .skip(1)
                .map(|l| l.split(',').nth(1).unwrap().to_string()),
        );
    }
    seen.sort();
    let mut all: Vec<String> = (0..7)
        .map(|i| data.join(format!("part{i}.npy")).display().to_string())
        .collect();
    all.sort();
    assert_eq!(seen, all, "each file in exactly one shard");
    for bad in ["0/3", "4/3", "x", "1/0"] {
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&data),
            "--shard",
            bad,
        ]);
        assert_eq!(o.status.code(), Some(1), "{bad}");
    }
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
fn recordings_at_another_rate_need_resample_and_keep_their_sample_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let fast = dir.path().join("fast.csv");
    let rec = common::synthetic_recording_at(12_000, &[3_000, 8_000], 4, 3_000.0);
    std::fs::write(&fast, common::csv_of(&rec, "t,ax,ay,az,gx,gy,gz")).unwrap();
    let score = |extra: &[&str]| {
        let mut a = vec![
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&fast),
            "--backend",
            "cpu",
            "-q",
        ];
        a.extend_from_slice(extra);
        rlcnn(&a)
    };
    let o = score(&[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("fast.csv") && stderr(&o).contains("--resample"),
        "{}",
        stderr(&o)
    );
    let o = score(&["--resample"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8(o.stdout).unwrap();
    let rows: Vec<Vec<&str>> = out
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 2, "{out}");
    for (row, want) in rows.iter().zip([3_000i64, 8_000]) {
        // Onsets in the file's own 3 000 Hz samples (±2 model samples = ±4 here).
        let onset: i64 = row[3].parse().unwrap();
        assert!((onset - want).abs() <= 4, "{out}");
        let t: f64 = row[4].parse().unwrap();
        assert!((t - want as f64 / 3_000.0).abs() < 3.0 / 1_500.0, "{out}");
        assert!(row[11].starts_with('R'), "{out}");
    }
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
    // The only input failed: an error, and no output file is left behind.
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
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

#[test]
fn a_recurrent_baseline_scores_and_verifies_through_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("bigru.safetensors");
    let o = rlcnn(&[
        "init-weights",
        "--architecture",
        "bi-gru",
        "--seed",
        "9",
        "--out",
        s(&weights),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = rlcnn(&["info", "--weights", s(&weights)]);
    let info = String::from_utf8(o.stdout).unwrap();
    assert!(
        info.contains("bidirectional GRU 30 units") && info.contains("7328 parameters"),
        "{info}"
    );
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &common::random_windows(4, 21)).unwrap();
    let o = rlcnn(&["verify", "--weights", s(&weights), "--input", s(&input)]);
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert!(
        o.status.success() && out.contains("verify: PASS"),
        "{out}{}",
        stderr(&o)
    );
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
    // A header, then one row per window.
    assert_eq!(String::from_utf8(o.stdout).unwrap().lines().count(), 1 + 4);
}

/// The region column of each row of a `score` CSV.
fn regions(csv: &str) -> Vec<String> {
    csv.lines()
        .map(|l| l.split(',').nth(11).unwrap().to_string())
        .collect()
}

/// `RLCNN_CPU_ISA` forces the CPU backend's kernels (`portable`: the scalar
/// path); a name it does not know, or an ISA this CPU lacks, is an error
/// (exit 1) that names what it expected, before anything is written.
#[test]
fn rlcnn_cpu_isa_forces_the_kernels_and_refuses_what_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let input = dir.path().join("in.npy");
    write_npy_windows(&input, &common::random_windows(3, 5)).unwrap();
    let score = |isa: &str, extra: &[&str]| {
        let out = dir.path().join(format!("out-{isa}.csv"));
        let mut args = vec![
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&input),
            "--backend",
            "cpu",
            "--output",
        ];
        args.push(s(&out));
        args.extend(extra);
        let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
            .args(&args)
            .env("RLCNN_CPU_ISA", isa)
            .output()
            .unwrap();
        (o, out)
    };
    let (o, out) = score("portable", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("backend: cpu (portable, "),
        "{}",
        stderr(&o)
    );
    let portable = std::fs::read_to_string(&out).unwrap();
    // --cpu-isa wins over the variable.
    let best = rlcnn::backend::cpu::kernels::Isa::detect();
    let (o, out) = score("portable", &["--cpu-isa", best.as_str()]);
    assert!(
        stderr(&o).contains(&format!("backend: cpu ({best}, ")),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        regions(&portable),
        regions(&std::fs::read_to_string(&out).unwrap())
    );
    let (o, out) = score("sse9", &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("RLCNN_CPU_ISA=sse9"), "{}", stderr(&o));
    assert!(!out.exists());
    let lacking = if cfg!(target_arch = "x86_64") {
        "neon"
    } else {
        "avx512"
    };
    let (o, out) = score(lacking, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&format!("cannot run the {lacking} kernels")),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

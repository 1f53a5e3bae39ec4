//! The `rlcnn` binary's tools end to end: info, verify, bench, the
//! backend, adapter and CPU-ISA choices.

mod common;

use std::process::Command;

use rlcnn::pipeline::input::write_npy_windows;

use common::cli::{init_weights, regions, rlcnn, s, stderr};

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
    // A name matching nothing, or an index past the adapters found: exit 1,
    // the adapters listed (numbered, for the index).
    for (flag, value, says) in [
        (
            "--adapter",
            "no-such-gpu",
            ["no adapter name contains \"no-such-gpu\"", "found:"],
        ),
        (
            "--adapter-index",
            "999",
            ["no adapter at index 999", "[0] "],
        ),
    ] {
        let o = rlcnn(&[
            "score",
            "--weights",
            s(&weights),
            "--input",
            s(&input),
            "--backend",
            "gpu",
            flag,
            value,
        ]);
        assert_eq!(o.status.code(), Some(1), "{flag}");
        let err = stderr(&o);
        assert!(says.iter().all(|w| err.contains(w)), "{flag}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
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
    // Auto falls back to the native CPU backend then (never the reference).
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
    // Each dispatch's geometry, and the fixed cost of a batch.
    let conv1 = &v["kernel_profiles"]["1"][0];
    assert_eq!(conv1["label"], "root.conv1");
    assert!(conv1["invocations"].as_u64().unwrap() >= 64 * 400 * 6 / 64);
    assert_eq!(conv1["workgroups"].as_array().unwrap().len(), 3);
    assert!(v["fixed_overhead"]["p50_ms"].as_f64().unwrap() > 0.0);
    assert!(v["floor"]["flops_per_inference"].as_u64().unwrap() > 140_000_000);
    let o = rlcnn(&["bench", "--budget-s", "0"]);
    assert_eq!(o.status.code(), Some(2), "a usage error: {}", stderr(&o));
    assert!(stderr(&o).contains("--budget-s"), "{}", stderr(&o));
}

/// `bench --train` times a training step per layer and writes the figures
/// to put beside PyTorch's; its options need `--train` and are range-checked.
#[test]
fn bench_train_times_a_training_step_and_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("train.json");
    let o = rlcnn(&[
        "bench",
        "--train",
        "--architecture",
        "bn-dcnn",
        "--batch",
        "3",
        "--steps",
        "1",
        "--threads",
        "2",
        "--json",
        s(&json),
    ]);
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert!(o.status.success(), "{out}{}", stderr(&o));
    assert!(out.contains("windows/s") && out.contains("fc1"), "{out}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["architecture"], "bn-dcnn");
    assert_eq!(
        (v["batch"].as_u64(), v["threads"].as_u64()),
        (Some(3), Some(2))
    );
    assert!(v["train_windows_per_s"].as_f64().unwrap() > 0.0);
    assert!(v["fma_ceiling_gflop_s"].as_f64().unwrap() > 0.0);
    // conv2 forward alone is 44 MFLOP a window; the step is about 3 times the forward.
    let flop = v["flop_per_window"].as_f64().unwrap();
    assert!((2.0e8..2.5e8).contains(&flop), "{flop}");
    let layers: Vec<&str> = v["layers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["layer"].as_str().unwrap())
        .collect();
    assert_eq!(layers, ["conv", "fc1", "fc2"]);
    let o = rlcnn(&["bench", "--train", "--batch", "1"]);
    assert_eq!(o.status.code(), Some(2), "a usage error: {}", stderr(&o));
    assert!(stderr(&o).contains("--batch"), "{}", stderr(&o));
    let o = rlcnn(&["bench", "--architecture", "gru"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "--architecture needs --train: {}",
        stderr(&o)
    );
    let o = rlcnn(&["bench", "--train", "--backend", "gpu"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "inference options refused: {}",
        stderr(&o)
    );
    // The instruction set the environment names is the one the step and
    // its ceiling run on (portable: every machine has it).
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(["bench", "--train", "--architecture", "gru", "--batch", "2"])
        .args(["--steps", "1", "--json", s(&json)])
        .env("RLCNN_CPU_ISA", "portable")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["isa"], "portable");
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

//! The same input gives byte-identical output across runs, thread counts,
//! `--batch-size` and (on the GPU) `--max-batch`, in every output format:
//! a batch-scoring user can rerun, reshard or retune and diff the results.

mod common;

use std::path::{Path, PathBuf};

use common::cli::{rlcnn, s};

fn weights(dir: &Path, architecture: &str) -> PathBuf {
    let w = dir.join(format!("{architecture}.safetensors"));
    let o = rlcnn(&[
        "init-weights",
        "--seed",
        "9",
        "--architecture",
        architecture,
        "--out",
        s(&w),
        "--dtype",
        "f16",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    w
}

/// Windows (some rejected), a CSV recording and an NPY recording.
fn inputs(dir: &Path) -> Vec<PathBuf> {
    let mut windows = common::random_windows(10, 40);
    windows[4].values_mut()[100] = f32::INFINITY;
    let npy = dir.join("windows.npy");
    rlcnn::pipeline::input::write_npy_windows(&npy, &windows).unwrap();
    let rec = common::synthetic_recording(9_000, &[1_000, 2_500, 4_000, 6_000, 8_800], 41);
    let csv = dir.join("rec.csv");
    std::fs::write(&csv, common::csv_of(&rec, "t,ax,ay,az,gx,gy,gz")).unwrap();
    vec![npy, csv]
}

fn score(weights: &Path, inputs: &[PathBuf], out: &Path, extra: &[&str]) -> Vec<u8> {
    let mut args = vec![
        "score",
        "--weights",
        s(weights),
        "-q",
        "--output",
        s(out),
        "--input",
    ];
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend_from_slice(extra);
    let o = rlcnn(&args);
    assert_eq!(
        o.status.code(),
        Some(3),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::read(out).unwrap()
}

fn assert_all_equal(runs: &[(String, Vec<u8>)]) {
    let (first_name, first) = &runs[0];
    assert!(!first.is_empty());
    for (name, bytes) in &runs[1..] {
        assert!(bytes == first, "{name} differs from {first_name}");
    }
}

#[test]
fn cpu_output_is_byte_identical_across_runs_threads_and_batch_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = inputs(dir.path());
    for architecture in ["rl-cnn", "gru"] {
        let w = weights(dir.path(), architecture);
        for format in ["csv", "jsonl", "npy"] {
            let out = dir.path().join(format!("out.{format}"));
            let runs: Vec<(String, Vec<u8>)> = [
                ("1", "1"),
                ("2", "1"),
                ("2", "7"),
                ("2", "256"),
                ("2", "256"),
            ]
            .into_iter()
            .map(|(threads, batch)| {
                let name =
                    format!("{architecture} {format} --threads {threads} --batch-size {batch}");
                let bytes = score(
                    &w,
                    &inputs,
                    &out,
                    &[
                        "--backend",
                        "cpu",
                        "--format",
                        format,
                        "--threads",
                        threads,
                        "--batch-size",
                        batch,
                    ],
                );
                (name, bytes)
            })
            .collect();
            assert_all_equal(&runs);
        }
    }
}

/// The tiled kernels (what hardware GPUs run) reduce every window in the
/// same order whatever the batch; lavapipe's default subgroup8 kernels switch
/// the dense layers to a subgroup reduction from 8 windows on, which rounds
/// differently in the last bit, so there the batch sizes are fixed.
#[test]
fn gpu_output_is_byte_identical_across_runs_and_batch_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = inputs(dir.path());
    for architecture in ["rl-cnn", "gru"] {
        let w = weights(dir.path(), architecture);
        let out = dir.path().join("out.csv");
        let run = |kernels: &str, max_batch: &str, batch: &str| {
            let name = format!(
                "{architecture} --kernels {kernels} --max-batch {max_batch} --batch-size {batch}"
            );
            let bytes = score(
                &w,
                &inputs,
                &out,
                &[
                    "--backend",
                    "gpu",
                    "--kernels",
                    kernels,
                    "--max-batch",
                    max_batch,
                    "--batch-size",
                    batch,
                ],
            );
            (name, bytes)
        };
        assert_all_equal(&[
            run("tiled", "1", "3"),
            run("tiled", "4", "4"),
            run("tiled", "64", "256"),
            run("tiled", "64", "256"),
        ]);
        assert_all_equal(&[run("auto", "64", "256"), run("auto", "64", "256")]);
    }
}

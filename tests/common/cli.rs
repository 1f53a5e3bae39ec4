//! Running the `rlcnn` binary from the integration tests.

use std::path::{Path, PathBuf};

use npyz::WriterBuilder;
use std::process::{Command, Output};

pub fn rlcnn(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(args)
        .output()
        .expect("run rlcnn")
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Seeded RL-CNN weights (f16) in `dir`, made by `rlcnn init-weights`.
pub fn init_weights(dir: &Path) -> PathBuf {
    init_weights_with(dir, &[])
}

/// As [`init_weights`], with `extra` arguments (`--layout FILE`, say).
pub fn init_weights_with(dir: &Path, extra: &[&str]) -> PathBuf {
    let w = dir.join("w.safetensors");
    let mut args = vec![
        "init-weights",
        "--seed",
        "5",
        "--out",
        s(&w),
        "--dtype",
        "f16",
    ];
    args.extend_from_slice(extra);
    let o = rlcnn(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    w
}

/// An f64 NPY file of `shape` holding `values`.
pub fn write_f64_npy(path: &Path, shape: &[u64], values: &[f64]) {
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

/// The region column of each row of a `score` CSV.
pub fn regions(csv: &str) -> Vec<String> {
    csv.lines()
        .map(|l| l.split(',').nth(11).unwrap().to_string())
        .collect()
}

/// `rlcnn score` of `input` on the CPU backend, quiet, with `extra` options.
pub fn score_input(weights: &Path, input: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "score",
        "--weights",
        s(weights),
        "--input",
        s(input),
        "--backend",
        "cpu",
        "-q",
    ];
    args.extend_from_slice(extra);
    rlcnn(&args)
}

/// (onset sample, answer columns) of each row of a `score` CSV: what must
/// match between two formats of the same samples.
pub fn answers(csv: &str) -> Vec<(String, String)> {
    csv.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[3].to_string(), f[5..].join(","))
        })
        .collect()
}

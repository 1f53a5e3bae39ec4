//! What the end-to-end bad-input tests (`tests/bad_input*.rs`) share: a
//! small model, recordings written as CSV, and reading the outputs back.

use std::path::{Path, PathBuf};
use std::process::Output;

use rlcnn::pipeline::recording::Recording;

use super::cli::{rlcnn, s, stderr};

/// A small model (a GRU baseline: 30 KB, scored on the CPU in milliseconds).
pub fn gru_weights(dir: &Path) -> PathBuf {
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

pub const HEADER: &str = "t,ax,ay,az,gx,gy,gz";

/// A recording's CSV with sample `i` at time `time_of(i)` seconds.
pub fn csv_timed(rec: &Recording, time_of: impl Fn(usize) -> f64) -> String {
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
pub fn csv_scaled(rec: &Recording, time_scale: f64) -> String {
    csv_timed(rec, |i| i as f64 / rec.sample_rate_hz * time_scale)
}

pub fn write_recording(path: &Path, samples: usize, onsets: &[usize], seed: u64) -> Recording {
    let rec = super::synthetic_recording(samples, onsets, seed);
    std::fs::write(path, super::csv_of(&rec, HEADER)).unwrap();
    rec
}

pub fn score_cpu<'a>(weights: &'a Path, extra: &[&'a str]) -> Output {
    let mut args = vec!["score", "--weights", s(weights), "--backend", "cpu", "-q"];
    args.extend_from_slice(extra);
    rlcnn(&args)
}

/// Data rows of a CSV output, split into fields (no quoted commas in these tests).
pub fn rows(csv: &str) -> Vec<Vec<String>> {
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

/// The files in `dir` whose names start with a dot: temporary files left behind.
pub fn hidden_files(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect()
}

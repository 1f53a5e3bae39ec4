//! Soak tests through the binary: the real-time monitor fed one hour of
//! recording as fast as it goes, and `score` over more than 10 000
//! collisions, each with its resident memory sampled over the run.
//!
//! What they hold a long run to: every collision in the recording is
//! accounted for (one event or row each, at its true onset), and memory does
//! not grow once the run is warm. The bound: the largest resident set of the
//! run's second half exceeds the largest of its first half (after a warm-up
//! of the first tenth) by at most [`MONITOR_GROWTH_BOUND_BYTES`] for the
//! monitor and [`SCORE_GROWTH_BOUND_BYTES`] for `score`. A leak of one window
//! (9.6 KB) per collision would break either: 1 200 collisions in the second
//! half of the hour leak 11.5 MB, 5 700 in the second half of the score run
//! 55 MB.

mod common;

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::cli::s;
use rlcnn::core::rng::SplitMix64;

const RATE_HZ: f64 = 1_500.0;
/// How much more the monitor's second half may hold than its first
/// (allocator noise, the event log's lines): 8 MiB.
const MONITOR_GROWTH_BOUND_BYTES: u64 = 8 << 20;
/// The same for `score`, whose reading and scoring threads hand buffers to
/// each other: the allocator then sometimes takes one more step of about
/// 10 MiB late in the run (seen in one run of three here, never growing
/// further), so 16 MiB.
const SCORE_GROWTH_BOUND_BYTES: u64 = 16 << 20;

/// Writes a float32 NPY recording `[T, 6]` at 1 500 Hz: noise (σ 0.02) with
/// a damped burst every `spacing` ± 20 % samples; returns the true onsets.
fn write_recording(path: &Path, samples: usize, spacing: usize, seed: u64) -> Vec<usize> {
    let header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({samples}, 6), }}");
    // Magic (6) + version (2) + length (2) + header + padding + '\n', a multiple of 64.
    let padded = (10 + header.len() + 1).div_ceil(64) * 64 - 10;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(path).unwrap());
    out.write_all(b"\x93NUMPY\x01\x00").unwrap();
    out.write_all(&(padded as u16).to_le_bytes()).unwrap();
    out.write_all(header.as_bytes()).unwrap();
    out.write_all(&vec![b' '; padded - header.len() - 1])
        .unwrap();
    out.write_all(b"\n").unwrap();
    let mut rng = SplitMix64::new(seed);
    let mut onsets = Vec::new();
    let mut next_onset = 1_000usize;
    let mut burst: Option<(usize, [f64; 3], [f64; 3])> = None;
    let jitter = spacing as f64 * 0.2;
    for t in 0..samples {
        // A burst is only started where its whole window fits in the file.
        if t == next_onset && t + 400 < samples {
            let amp = std::array::from_fn(|_| rng.uniform_in(1.0, 3.0));
            let freq = std::array::from_fn(|_| rng.uniform_in(40.0, 200.0));
            burst = Some((t, amp, freq));
            onsets.push(t);
            next_onset = t + (spacing as f64 + rng.uniform_in(-jitter, jitter)) as usize;
        }
        let mut v = [0f64; 6];
        for (a, x) in v.iter_mut().enumerate() {
            *x = 0.02 * rng.normal() + if a == 2 { 9.81 } else { 0.0 };
        }
        if let Some((onset, amp, freq)) = burst {
            let dt = (t - onset) as f64 / RATE_HZ;
            let envelope = (-dt / 0.03).exp();
            for k in 0..3 {
                let x = envelope * amp[k] * (2.0 * std::f64::consts::PI * freq[k] * dt).sin();
                v[k] += x;
                v[k + 3] += 0.3 * x;
            }
        }
        for x in v {
            out.write_all(&(x as f32).to_le_bytes()).unwrap();
        }
    }
    out.flush().unwrap();
    onsets
}

/// The resident set of a running process, from /proc.
fn resident_bytes(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Runs the binary, sampling its resident set every 20 ms; returns
/// (stdout, stderr, exit code, the samples in time order).
fn run_sampled(args: &[&str]) -> (String, String, Option<i32>, Vec<u64>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run rlcnn");
    let pid = child.id();
    // The pipes are drained on threads of their own, so a full pipe never
    // stalls the child while the sampler waits.
    let mut out_pipe = child.stdout.take().unwrap();
    let mut err_pipe = child.stderr.take().unwrap();
    let out = std::thread::spawn(move || {
        let mut text = String::new();
        std::io::Read::read_to_string(&mut out_pipe, &mut text).unwrap();
        text
    });
    let err = std::thread::spawn(move || {
        let mut text = String::new();
        std::io::Read::read_to_string(&mut err_pipe, &mut text).unwrap();
        text
    });
    let mut rss = Vec::new();
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if let Some(bytes) = resident_bytes(pid) {
            rss.push(bytes);
        }
        assert!(
            started.elapsed() < Duration::from_secs(1_200),
            "the run did not end within 20 minutes"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    (out.join().unwrap(), err.join().unwrap(), status.code(), rss)
}

/// Checks the memory samples against the growth bound; returns a summary.
fn assert_no_growth(what: &str, rss: &[u64], bound_bytes: u64) -> String {
    assert!(
        rss.len() >= 20,
        "{what}: only {} memory samples; the run was too short to judge",
        rss.len()
    );
    let warm = rss.len() / 10;
    let half = rss.len() / 2;
    let first = *rss[warm..half].iter().max().unwrap();
    let second = *rss[half..].iter().max().unwrap();
    let summary = format!(
        "{what}: {} samples, peak {:.1} MiB in the first half (after warm-up), {:.1} MiB in the second",
        rss.len(),
        first as f64 / 1048576.0,
        second as f64 / 1048576.0
    );
    assert!(
        second <= first + bound_bytes,
        "{summary}: memory grew by more than {} MiB",
        bound_bytes >> 20
    );
    summary
}

/// Each true onset is matched by exactly one reported onset within a few
/// samples (the detector's trigger is a sample or two from the burst's start).
fn assert_each_found(what: &str, truth: &[usize], found: &[usize]) {
    assert_eq!(
        found.len(),
        truth.len(),
        "{what}: {} collisions reported, {} in the recording",
        found.len(),
        truth.len()
    );
    for (i, (&t, &f)) in truth.iter().zip(found).enumerate() {
        assert!(
            t.abs_diff(f) <= 8,
            "{what}: collision {i} reported at sample {f}, its true onset is {t}"
        );
    }
}

#[test]
fn the_monitor_runs_an_hour_of_recording_without_losing_a_collision_or_growing() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("hour.npy");
    let hour = 3_600 * RATE_HZ as usize;
    let truth = write_recording(&rec, hour, 2_250, 41);
    let json = dir.path().join("monitor.json");
    let started = Instant::now();
    let (out, err, code, rss) = run_sampled(&[
        "monitor",
        "--weights",
        "weights/rlcnn-case1.f16.safetensors",
        "--rate-hz",
        "1500",
        "--pace",
        "fast",
        "--backend",
        "cpu",
        "--json",
        s(&json),
        s(&rec),
    ]);
    let elapsed = started.elapsed();
    assert_eq!(code, Some(0), "{err}");
    let found: Vec<usize> = out
        .lines()
        .filter_map(|l| l.split("collision at sample ").nth(1))
        .map(|rest| rest.split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    assert_each_found("monitor", &truth, &found);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let stats = &report["streams"][0]["stats"];
    assert_eq!(stats["samples"], hour, "{report}");
    assert_eq!(stats["collisions"], truth.len(), "{report}");
    let memory = assert_no_growth("monitor", &rss, MONITOR_GROWTH_BOUND_BYTES);
    // Printed, not asserted: the speed is a benchmark's business.
    eprintln!(
        "{memory}; {} collisions; one hour fed in {:.1} s ({:.0}x real time)",
        truth.len(),
        elapsed.as_secs_f64(),
        3_600.0 / elapsed.as_secs_f64()
    );
}

#[test]
fn score_runs_over_ten_thousand_collisions_without_losing_one_or_growing() {
    let dir = tempfile::tempdir().unwrap();
    // Four files, so the file-to-file hand-over is soaked too.
    let mut truth = Vec::new();
    let mut inputs = Vec::new();
    for f in 0..4u64 {
        let rec = dir.path().join(format!("part-{f}.npy"));
        let onsets = write_recording(&rec, 2_560_000, 900, 100 + f);
        truth.push(onsets);
        inputs.push(rec);
    }
    let total: usize = truth.iter().map(Vec::len).sum();
    assert!(
        total >= 10_000,
        "the generator made only {total} collisions"
    );
    let out = dir.path().join("scores.csv");
    let mut args = vec![
        "score",
        "--weights",
        "weights/rlcnn-case1.f16.safetensors",
        "--rate-hz",
        "1500",
        "--backend",
        "cpu",
        "-q",
        "--output",
        s(&out),
        "--input",
    ];
    args.extend(inputs.iter().map(|p| s(p)));
    let (_, err, code, rss) = run_sampled(&args);
    assert_eq!(code, Some(0), "{err}");
    let csv = std::fs::read_to_string(&out).unwrap();
    let mut header = csv.lines().next().unwrap().split(',');
    let onset_col = header.position(|c| c == "onset_sample").unwrap();
    for (f, onsets) in truth.iter().enumerate() {
        let name = format!("part-{f}.npy");
        let found: Vec<usize> = csv
            .lines()
            .skip(1)
            .filter(|l| l.contains(&name))
            .map(|l| l.split(',').nth(onset_col).unwrap().parse().unwrap())
            .collect();
        assert_each_found(&name, onsets, &found);
    }
    let memory = assert_no_growth("score", &rss, SCORE_GROWTH_BOUND_BYTES);
    eprintln!("{memory}; {total} collisions scored");
}

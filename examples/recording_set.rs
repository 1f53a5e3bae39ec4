//! Writes a large set of CSV recordings for the streaming benchmark: noise at
//! 1 500 Hz with a collision burst (damped modes) every 1.5 s ± 0.3 s.
//! Deterministic for a seed. The physics-based generator is `rlcnn synth`;
//! this one only needs to be fast and large.
//!
//! cargo run --release --example recording_set -- OUT_DIR TOTAL_MB [FILES] [SEED]
//!
//! The true onsets go to `OUT_DIR/onsets.txt` (CSV: file, onset_sample).

use std::io::Write;

use rlcnn::core::rng::SplitMix64;

const RATE_HZ: f64 = 1_500.0;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        return Err("usage: recording_set OUT_DIR TOTAL_MB [FILES] [SEED]".into());
    }
    let dir = std::path::PathBuf::from(&args[1]);
    let total_bytes = args[2].parse::<u64>()? << 20;
    let files: u64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(8);
    let seed: u64 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(0);
    std::fs::create_dir_all(&dir)?;
    // The truth, beside the set (not .csv, so `score DIR` does not take it as a recording).
    let mut truth = std::io::BufWriter::new(std::fs::File::create(dir.join("onsets.txt"))?);
    writeln!(truth, "file,onset_sample")?;
    let (mut collisions, mut rows) = (0u64, 0u64);
    for f in 0..files {
        let path = dir.join(format!("session-{f:03}.csv"));
        let mut out = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&path)?);
        let mut rng = SplitMix64::new(seed).fork(f);
        let mut written = out.write(b"t,ax,ay,az,gx,gy,gz\n")? as u64;
        let mut next_onset = 1_000usize;
        let mut burst: Option<(usize, [f64; 3], [f64; 3])> = None;
        let mut line = String::with_capacity(128);
        let mut t = 0usize;
        while written < total_bytes / files {
            if t == next_onset {
                let amp = std::array::from_fn(|_| rng.uniform_in(-3.0, 3.0));
                let freq = std::array::from_fn(|_| rng.uniform_in(40.0, 200.0));
                burst = Some((t, amp, freq));
                next_onset = t + (2_250.0 + rng.uniform_in(-450.0, 450.0)) as usize;
                collisions += 1;
                writeln!(truth, "session-{f:03}.csv,{t}")?;
            }
            let mut s = [0f64; 6];
            for (a, v) in s.iter_mut().enumerate() {
                *v = 0.02 * rng.normal() + if a == 2 { 9.81 } else { 0.0 };
            }
            if let Some((onset, amp, freq)) = burst {
                let dt = (t - onset) as f64 / RATE_HZ;
                let env = (-dt / 0.03).exp();
                for k in 0..3 {
                    let v = env * amp[k] * (2.0 * std::f64::consts::PI * freq[k] * dt).sin();
                    s[k] += v;
                    s[k + 3] += 0.3 * v;
                }
            }
            line.clear();
            use std::fmt::Write as _;
            writeln!(
                line,
                "{:.6},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}",
                t as f64 / RATE_HZ,
                s[0],
                s[1],
                s[2],
                s[3],
                s[4],
                s[5]
            )?;
            out.write_all(line.as_bytes())?;
            written += line.len() as u64;
            t += 1;
        }
        rows += t as u64;
        out.flush()?;
    }
    truth.flush()?;
    eprintln!(
        "{files} files, {rows} samples ({:.2} h at 1 500 Hz), {collisions} collisions, in {}",
        rows as f64 / RATE_HZ / 3600.0,
        dir.display()
    );
    Ok(())
}

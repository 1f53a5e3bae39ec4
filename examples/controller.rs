//! How a robot controller embeds rlcnn: IMU samples arrive in control
//! periods of 15 samples (10 ms at 1 500 Hz), replayed here from recordings
//! at their real speed (or with `--fast`, as fast as possible); a
//! `CollisionMonitor` detects each collision as its samples arrive,
//! localizes it once its 400-sample window is complete, and reports the
//! region and the decision latency (from the push that brought the window's
//! last sample to the answer). On a GPU backend the localization runs off
//! the control thread, so `push` never waits on the device.
//!
//! cargo run --release --example controller [-- [--fast] WEIGHTS RECORDING.csv ...]

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rlcnn::backend::BackendChoice;
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::monitor::{CollisionMonitor, MonitorEvent, MonitorOptions};
use rlcnn::pipeline::recording::{read_csv, CsvColumns};
use rlcnn::{Localizer, ModelWeights};

const CONTROL_PERIOD_SAMPLES: usize = 15;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let fast = args.first().is_some_and(|a| a == "--fast");
    if fast {
        args.remove(0);
    }
    let weights_path = args
        .first()
        .cloned()
        .unwrap_or_else(|| "weights/rlcnn-case1.f16.safetensors".into());
    let recordings: Vec<PathBuf> = if args.len() > 1 {
        args[1..].iter().map(PathBuf::from).collect()
    } else {
        let mut files: Vec<PathBuf> = std::fs::read_dir("weights/samples")?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "csv"))
            .collect();
        files.sort();
        files
    };

    // Once, at start-up: load and upload the weights, and pay for shader
    // compilation and first allocations before the robot moves.
    let weights = Arc::new(ModelWeights::load(&weights_path)?);
    let localizer = Arc::new(
        Localizer::builder(weights)
            .backend(BackendChoice::Auto)
            .max_batch(1)
            // One CPU thread, so a core stays free for the control loop
            // (on two cores, two threads made pushes wait: BENCHMARKS.md).
            .threads(1)
            .build()?,
    );
    let _ = localizer.localize_one(&[0.5; WINDOW_VALUES])?;
    println!("backend: {}", localizer.backend().describe());

    let period = Duration::from_secs_f64(CONTROL_PERIOD_SAMPLES as f64 / 1500.0);
    let mut latencies = Vec::new();
    for path in &recordings {
        let recording = read_csv(path, &CsvColumns::default())?;
        let mut monitor = CollisionMonitor::new(localizer.clone(), MonitorOptions::default())?;
        let mut events = Vec::with_capacity(8);
        let start = Instant::now();
        // The control loop: each period hands the newest samples over.
        for (k, chunk) in recording.samples.chunks(CONTROL_PERIOD_SAMPLES).enumerate() {
            if !fast {
                let due = start + period * k as u32;
                std::thread::sleep(due.saturating_duration_since(Instant::now()));
            }
            monitor.push(chunk, &mut events);
            for event in events.drain(..) {
                report(path, &event, &mut latencies);
            }
        }
        for event in monitor.finish(Duration::from_secs(10))? {
            report(path, &event, &mut latencies);
        }
    }
    latencies.sort();
    if let (Some(first), Some(last)) = (latencies.first(), latencies.last()) {
        let median = latencies[latencies.len() / 2];
        println!(
            "decision latency over {} collisions: min {:.2} ms, median {:.2} ms, max {:.2} ms",
            latencies.len(),
            first.as_secs_f64() * 1e3,
            median.as_secs_f64() * 1e3,
            last.as_secs_f64() * 1e3
        );
    }
    Ok(())
}

fn report(path: &std::path::Path, event: &MonitorEvent, latencies: &mut Vec<Duration>) {
    let name = path.display();
    match event {
        MonitorEvent::Collision(c) => match &c.answer {
            Ok(l) => {
                let latency = c.decision_latency.unwrap_or_default();
                latencies.push(latency);
                println!(
                    "{name}: collision at {:.3} s: {} (p {:.3}, p_upper {:.3}), decided in {:.2} ms",
                    c.onset_time_s,
                    l.region,
                    l.p_region,
                    l.p_upper,
                    latency.as_secs_f64() * 1e3
                );
            }
            Err(why) => println!(
                "{name}: collision at {:.3} s: no localization ({why})",
                c.onset_time_s
            ),
        },
        MonitorEvent::LocalizationFailed {
            onset_sample,
            error,
        } => {
            println!("{name}: collision at sample {onset_sample}: localization failed: {error}")
        }
        MonitorEvent::BadSamplesBegan { reason } => println!("{name}: bad samples: {reason}"),
        MonitorEvent::BadSamplesEnded {
            first_sample,
            samples,
        } => {
            println!("{name}: bad samples from {first_sample} ended after {samples}")
        }
    }
}

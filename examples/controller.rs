//! How a robot controller embeds rlcnn: IMU samples arrive in small chunks
//! (here 15 samples, one 10 ms control period at 1 500 Hz, replayed from the
//! shipped sample recordings), a streaming `Segmenter` cuts a window when a
//! collision's whole 400-sample window (267 ms) has arrived, and the
//! `Localizer` answers with the region. The GPU is used when it is a real one, else the native CPU backend.
//! Prints, per collision, the region, how long after its window was complete
//! the segmenter handed it over, and how long the localizer took.
//!
//! The segmenter re-estimates the noise once per block of samples and decides
//! a block only when it is whole. Its default block (65 536 samples, 44 s)
//! suits recorded files; a controller wants a short one, here 800 samples
//! (0.53 s), which bounds the detection delay by one block.
//!
//! cargo run --release --example controller [-- WEIGHTS RECORDING.csv ...]

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use rlcnn::backend::BackendChoice;
use rlcnn::core::model::WINDOW_SAMPLES;
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::pipeline::recording::{read_csv, CsvColumns};
use rlcnn::pipeline::segment::{DetectorParams, Segment, Segmenter};
use rlcnn::{Localizer, ModelWeights, Window};

const CONTROL_PERIOD_SAMPLES: usize = 15;
const NOISE_BLOCK_SAMPLES: usize = 800;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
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

    // Once, at start-up: load and upload the weights. One window at a time
    // is the controller's case, so buffers for a batch of 1 suffice.
    let weights = Arc::new(ModelWeights::load(&weights_path)?);
    let localizer = Localizer::builder(weights.clone())
        .backend(BackendChoice::Auto)
        .max_batch(1)
        .build()?;
    println!("backend: {}", localizer.backend().describe());
    // A first inference pays for lazy shader compilation and allocation on
    // some drivers; pay it before the robot moves.
    let start = Instant::now();
    let idle = Window::from_values(vec![0.5; WINDOW_VALUES]).expect("exact length");
    localizer.localize(vec![idle])?;
    println!(
        "warm-up inference: {:.1} ms",
        start.elapsed().as_secs_f64() * 1e3
    );
    let pre_trigger = weights.metadata.pre_trigger_samples;

    let params = DetectorParams {
        noise_block_samples: NOISE_BLOCK_SAMPLES,
        ..DetectorParams::default()
    };
    for path in &recordings {
        let recording = read_csv(path, &CsvColumns::default())?;
        let rate_hz = recording.sample_rate_hz;
        let mut segmenter = Segmenter::new(params, pre_trigger)?;
        let mut pushed = 0;
        let answer = |segment: Segment, pushed: usize| -> rlcnn::Result<()> {
            let name = path.display();
            let window = match segment.window {
                Ok(w) => w,
                Err(why) => {
                    println!("{name}: onset {}: no window ({why})", segment.onset_sample);
                    return Ok(());
                }
            };
            let window_end = segment.onset_sample - pre_trigger + WINDOW_SAMPLES;
            let delay_ms = (pushed - window_end) as f64 / rate_hz * 1e3;
            let start = Instant::now();
            let scored = localizer.localize(vec![window])?.remove(0);
            let ms = start.elapsed().as_secs_f64() * 1e3;
            match scored {
                Ok(l) => println!(
                    "{name}: onset at {:.3} s: {} (p {:.3}; {:?}, p_upper {:.3}); handed over {delay_ms:.0} ms after its window, answered in {ms:.2} ms",
                    segment.onset_sample as f64 / rate_hz,
                    l.region,
                    l.p_region,
                    l.half,
                    l.p_upper,
                ),
                Err(why) => println!("{name}: rejected: {why}"),
            }
            Ok(())
        };
        // The control loop: each period hands the newest samples over.
        for chunk in recording.samples.chunks(CONTROL_PERIOD_SAMPLES) {
            pushed += chunk.len();
            for segment in segmenter.push(chunk) {
                answer(segment, pushed)?;
            }
        }
        // End of the stream: collisions still undecided, or too close to its end.
        for segment in segmenter.finish() {
            answer(segment, pushed)?;
        }
    }
    Ok(())
}

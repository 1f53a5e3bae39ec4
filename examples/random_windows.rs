//! Writes N random windows (uniform in [0, 1], the model's input range) as an
//! NPY [N, 400, 6] f32 file, for trying `rlcnn score` and for benchmarks.
//!
//! cargo run --release --example random_windows -- 1000 /tmp/windows.npy [seed]

use rlcnn::core::rng::SplitMix64;
use rlcnn::core::window::{Window, WINDOW_VALUES};
use rlcnn::pipeline::input::write_npy_windows;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        return Err("usage: random_windows N OUT.npy [SEED]".into());
    }
    let n: usize = args[1].parse()?;
    let seed: u64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let mut rng = SplitMix64::new(seed);
    let windows: Vec<Window> = (0..n)
        .map(|_| {
            let values = (0..WINDOW_VALUES).map(|_| rng.uniform() as f32).collect();
            Window::from_values(values).expect("exact length")
        })
        .collect();
    write_npy_windows(&args[2], &windows)?;
    Ok(())
}

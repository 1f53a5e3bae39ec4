//! Helpers shared by the integration tests.
#![allow(dead_code)]

use rlcnn::model::Architecture;
use rlcnn::rng::SplitMix64;
use rlcnn::weights::{InitOptions, ModelWeights};
use rlcnn::window::{Window, WINDOW_VALUES};

/// Random weights with random biases and batch-norm statistics, so every term matters.
pub fn random_weights(architecture: Architecture, seed: u64) -> ModelWeights {
    ModelWeights::random(
        architecture,
        InitOptions {
            seed,
            randomize_statistics: true,
        },
    )
}

/// Windows with values uniform in [0, 1), all different.
pub fn random_windows(n: usize, seed: u64) -> Vec<Window> {
    let mut rng = SplitMix64::new(seed);
    (0..n)
        .map(|_| {
            Window::from_values((0..WINDOW_VALUES).map(|_| rng.uniform() as f32).collect()).unwrap()
        })
        .collect()
}

pub fn random_vec(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f64> {
    let mut rng = SplitMix64::new(seed);
    (0..n).map(|_| rng.uniform_in(lo, hi)).collect()
}

pub fn random_f32(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f32> {
    random_vec(n, seed, lo, hi)
        .into_iter()
        .map(|v| v as f32)
        .collect()
}

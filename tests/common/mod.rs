//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod alloc;
pub mod bad_input;
pub mod cli;

use rlcnn::backend::{Backend, BatchOutputs};
use rlcnn::core::model::Architecture;
use rlcnn::core::rng::SplitMix64;
use rlcnn::core::weights::{InitOptions, ModelWeights};
use rlcnn::core::window::{Window, WINDOW_VALUES};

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

use std::sync::{Arc, OnceLock};

use rlcnn::backend::gpu::params::KernelVariant;
use rlcnn::backend::gpu::{AdapterRequest, GpuContext};

/// One device per test binary. Fails (never skips) without an adapter.
pub fn gpu() -> Arc<GpuContext> {
    static CTX: OnceLock<Arc<GpuContext>> = OnceLock::new();
    CTX.get_or_init(|| {
        GpuContext::new(&AdapterRequest::default()).unwrap_or_else(|e| {
            panic!(
                "this test needs a GPU adapter; on a machine without a GPU install lavapipe \
                 (Debian: apt-get install mesa-vulkan-drivers) — {e}"
            )
        })
    })
    .clone()
}

/// A device whose subgroups are exactly 8 lanes, for the subgroup dense
/// kernel: the default adapter if it has them, else lavapipe by name. Fails
/// (never skips) without one.
pub fn gpu_with_subgroups_of_8() -> Arc<GpuContext> {
    static CTX: OnceLock<Arc<GpuContext>> = OnceLock::new();
    CTX.get_or_init(|| {
        let default = gpu();
        if default.subgroup_size == Some(8) {
            return default;
        }
        let how = "the subgroup dense kernel is tested on lavapipe (8-lane subgroups on AVX2); \
                   install it (Debian: apt-get install mesa-vulkan-drivers)";
        let ctx = GpuContext::new(&AdapterRequest {
            name: Some("llvmpipe".into()),
            ..Default::default()
        })
        .unwrap_or_else(|e| panic!("{how} — {e}"));
        assert_eq!(
            ctx.subgroup_size,
            Some(8),
            "{how}; {} has subgroups of {:?} lanes",
            ctx.adapter,
            ctx.subgroup_size
        );
        ctx
    })
    .clone()
}

/// A device with wgpu's SUBGROUP feature (any width), for the
/// `wide-subgroup` kernels: the default adapter. Fails (never skips)
/// without one.
pub fn gpu_with_subgroups() -> Arc<GpuContext> {
    let ctx = gpu();
    assert!(
        ctx.subgroups,
        "the wide-subgroup kernels need an adapter with wgpu's SUBGROUP feature; {} has none \
         (lavapipe has it: apt-get install mesa-vulkan-drivers, WGPU_ADAPTER_NAME=llvmpipe)",
        ctx.adapter
    );
    ctx
}

/// Each kernel variant with a device that runs it.
pub fn kernel_variant_devices() -> Vec<(KernelVariant, Arc<GpuContext>)> {
    vec![
        (KernelVariant::Tiled, gpu()),
        (KernelVariant::Subgroup8, gpu_with_subgroups_of_8()),
        (KernelVariant::Wide, gpu()),
        (KernelVariant::WideSubgroup, gpu_with_subgroups()),
    ]
}

/// Tolerance on probabilities, GPU (f32) against the CPU reference (f64 accumulation).
pub const ABS_TOL: f32 = 1e-5;
pub const REL_TOL: f32 = 1e-4;

pub fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= ABS_TOL + REL_TOL * b.abs()
}

/// Asserts every value of `got` is within abs + rel tolerance of `want`.
pub fn assert_all_close(what: &str, got: &[f32], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = (0usize, 0.0f64);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let diff = (*g as f64 - w).abs();
        if diff > worst.1 {
            worst = (i, diff);
        }
        assert!(
            diff <= ABS_TOL as f64 + REL_TOL as f64 * w.abs(),
            "{what}: at {i}: gpu {g} vs cpu {w} (diff {diff})"
        );
    }
    eprintln!(
        "{what}: {} values, max abs diff {:.3e} at {}",
        got.len(),
        worst.1,
        worst.0
    );
}

/// The values of `windows`, back to back: what `Backend::run` reads.
pub fn flat(windows: &[Window]) -> Vec<f32> {
    windows.iter().flat_map(|w| w.values()).copied().collect()
}

/// `backend`'s outputs for `windows`, or its error.
pub fn try_run(backend: &dyn Backend, windows: &[Window]) -> rlcnn::Result<BatchOutputs> {
    let mut outputs = BatchOutputs::for_backend(backend);
    outputs.run(backend, &flat(windows))?;
    Ok(outputs)
}

/// `backend`'s outputs for `windows`.
pub fn run(backend: &dyn Backend, windows: &[Window]) -> BatchOutputs {
    try_run(backend, windows).unwrap()
}

/// Which leaf ran on each window of `outputs` (`None`: no leaf).
pub fn leaves_ran(outputs: &BatchOutputs) -> Vec<Option<usize>> {
    (0..outputs.len())
        .map(|i| outputs.window(i).leaf_ran)
        .collect()
}

/// Sample rate of the synthetic recordings (the paper's IMU).
pub const RATE: f64 = 1500.0;

/// Gravity on z, sensor noise on every axis, and at each onset a lightly
/// damped vibration (two modes, different axes) starting at that sample.
pub fn synthetic_recording(
    samples: usize,
    onsets: &[usize],
    seed: u64,
) -> rlcnn::pipeline::recording::Recording {
    synthetic_recording_at(samples, onsets, seed, RATE)
}

/// [`synthetic_recording`] sampled at `rate_hz` (the bursts keep their frequencies).
pub fn synthetic_recording_at(
    samples: usize,
    onsets: &[usize],
    seed: u64,
    rate_hz: f64,
) -> rlcnn::pipeline::recording::Recording {
    let mut rng = SplitMix64::new(seed);
    let noise = 0.02;
    let data = (0..samples)
        .map(|t| {
            let mut s = [0f32; 6];
            for (a, v) in s.iter_mut().enumerate() {
                let base = if a == 2 { 9.81 } else { 0.0 };
                *v = (base + noise * rng.normal()) as f32;
            }
            for (k, &onset) in onsets.iter().enumerate() {
                if t >= onset {
                    let dt = (t - onset) as f64 / rate_hz;
                    let env = 3.0 * (-dt / 0.03).exp();
                    let phase = 0.3 * k as f64;
                    s[0] += (env * (2.0 * std::f64::consts::PI * 120.0 * dt + phase).sin()) as f32;
                    s[1] += (0.5 * env * (2.0 * std::f64::consts::PI * 45.0 * dt).sin()) as f32;
                    s[4] += (0.8 * env * (2.0 * std::f64::consts::PI * 60.0 * dt).sin()) as f32;
                }
            }
            s
        })
        .collect();
    rlcnn::pipeline::recording::Recording {
        source: "synthetic".into(),
        sample_rate_hz: rate_hz,
        start_time_s: 0.0,
        samples: data,
    }
}

pub fn csv_of(rec: &rlcnn::pipeline::recording::Recording, header: &str) -> String {
    let mut out = format!("{header}\n");
    for (i, s) in rec.samples.iter().enumerate() {
        let t = i as f64 / rec.sample_rate_hz;
        out += &format!(
            "{t},{},{},{},{},{},{}\n",
            s[0], s[1], s[2], s[3], s[4], s[5]
        );
    }
    out
}

/// The shipped sample recordings (`weights/samples/*.csv`), in name order:
/// all 8 of them.
pub fn shipped_sample_recordings() -> Vec<std::path::PathBuf> {
    let mut files: Vec<_> = std::fs::read_dir("weights/samples")
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    files.sort();
    assert_eq!(files.len(), 8, "{files:?}");
    files
}

/// The reference's 3×3 / pad 1 convolution of each window of `input`
/// (channel-major maps of `shape`), then a ReLU and a 2×2 / 2 'same' max pool
/// where asked: what the GPU's fused conv kernels compute.
pub fn conv_relu_pool_reference(
    input: &[f32],
    shape: rlcnn::core::model::MapShape,
    (weight, bias): (&[f32], &[f32]),
    out_channels: usize,
    (relu, pool): (bool, bool),
) -> Vec<f64> {
    use rlcnn::backend::reference::ops;
    input
        .chunks_exact(shape.len())
        .flat_map(|w| {
            let w: Vec<f64> = w.iter().map(|v| *v as f64).collect();
            let (mut out, conv_shape) = ops::conv2d(&w, shape, weight, bias, out_channels, 3, 1);
            if relu {
                ops::relu(&mut out);
            }
            if pool {
                ops::max_pool_same(&out, conv_shape, 2, 2).0
            } else {
                out
            }
        })
        .collect()
}

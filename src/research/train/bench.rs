//! Timing of one stage's training step (forward, backward, optimizer) on
//! random windows, after warm-up: what `rlcnn bench --train` reports, to be
//! put beside a PyTorch twin of the same network and batch.

use std::time::Instant;

use serde::Serialize;

use super::optimizer::Adam;
use super::stage::StageNet;
use super::{adam_config, initial_stage_tensors, Machine, TrainConfig, BN_EPS};
use crate::backend::cpu::kernels::Isa;
use crate::core::model::{Architecture, Layer, Model, Stage, AXES, WINDOW_SAMPLES};
use crate::core::rng::SplitMix64;
use crate::error::{Error, Result};

/// What to time.
#[derive(Clone, Debug)]
pub struct TrainBenchOptions {
    /// The architecture whose root stage is timed.
    pub architecture: Architecture,
    /// Windows per step.
    pub batch: usize,
    /// Steps timed after the warm-up.
    pub steps: usize,
    /// Steps run before timing.
    pub warmup_steps: usize,
    /// Threads (`None` or 0: every core).
    pub threads: Option<usize>,
    /// Kernels' instruction set (`None`: the best here).
    pub isa: Option<Isa>,
}

/// One layer's share of a step.
#[derive(Clone, Debug, Serialize)]
pub struct LayerTiming {
    /// The layer (`conv` is the two convolution blocks).
    pub layer: String,
    /// Mean seconds of its forward pass per step.
    pub forward_s: f64,
    /// Mean seconds of its backward pass per step.
    pub backward_s: f64,
    /// Windows per second through its forward pass alone.
    pub forward_windows_per_s: f64,
    /// Windows per second through its backward pass alone.
    pub backward_windows_per_s: f64,
    /// Its forward multiply-add work, FLOP per window.
    pub forward_flop_per_window: f64,
    /// Its backward work, FLOP per window (weight gradient, and the input
    /// gradient where a layer before it needs one).
    pub backward_flop_per_window: f64,
}

/// What [`bench_training_step`] measured.
#[derive(Clone, Debug, Serialize)]
pub struct TrainBenchReport {
    /// The architecture.
    pub architecture: String,
    /// The stage timed.
    pub stage: String,
    /// The optimizer stepped.
    pub optimizer: String,
    /// Windows per step.
    pub batch: usize,
    /// Threads of the pool.
    pub threads: usize,
    /// Instruction set of the kernels.
    pub isa: String,
    /// Steps timed.
    pub steps: usize,
    /// Seconds of the timed steps.
    pub seconds: f64,
    /// Training throughput: windows per second through forward, backward and
    /// the optimizer.
    pub train_windows_per_s: f64,
    /// The step's arithmetic, FLOP per window (forward + backward).
    pub flop_per_window: f64,
    /// `train_windows_per_s × flop_per_window`, GFLOP/s.
    pub effective_gflop_s: f64,
    /// Mean seconds of the optimizer's update per step.
    pub optimizer_s: f64,
    /// Per layer.
    pub layers: Vec<LayerTiming>,
}

/// Forward and backward FLOP per window of each trainable layer of `stage`,
/// in the order the stage's layers come (the convolution blocks as one).
pub fn layer_flops(stage: &Stage) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut first = true;
    let mut conv_forward = 0.0;
    let mut conv_backward = 0.0;
    let mut in_conv = false;
    // Output positions of each convolution: 400 × 6, then 200 × 3.
    let mut positions = (WINDOW_SAMPLES * AXES) as f64;
    for layer in &stage.layers {
        match layer {
            Layer::Conv2d(c) => {
                in_conv = true;
                let f =
                    2.0 * positions * (c.in_channels * c.kernel * c.kernel * c.out_channels) as f64;
                conv_forward += f;
                // Weight gradient always; input gradient except for the first.
                conv_backward += if first { f } else { 2.0 * f };
                first = false;
                positions /= 4.0;
            }
            Layer::Flatten if in_conv => {
                out.push((conv_forward, conv_backward));
                in_conv = false;
            }
            Layer::Dense(d) => {
                let f = 2.0 * (d.in_features * d.out_features) as f64;
                out.push((f, if first { f } else { 2.0 * f }));
                first = false;
            }
            Layer::Recurrent(r) => {
                let directions = 1 + r.bidirectional as usize;
                let per_unit =
                    2.0 * (WINDOW_SAMPLES * directions * r.cell.gates() * r.hidden) as f64;
                let (input, hidden) = (r.input_size as f64, r.hidden as f64);
                let f = per_unit * (input + hidden);
                // Weight gradients (as the forward), the hidden state's
                // gradient through time, and the input's unless first.
                let b = f + per_unit * hidden + if first { 0.0 } else { per_unit * input };
                out.push((f, b));
                first = false;
            }
            _ => {}
        }
    }
    out
}

/// Times `options.steps` training steps of the root stage of
/// `options.architecture` on seeded random windows in [0, 1] with random
/// classes, after `options.warmup_steps`, with the optimizer and
/// hyper-parameters `rlcnn train` uses by default.
pub fn bench_training_step(options: &TrainBenchOptions) -> Result<TrainBenchReport> {
    if options.batch < 2 || options.steps == 0 {
        return Err(Error::InvalidArgument(
            "--batch must be at least 2 and --steps at least 1".into(),
        ));
    }
    let config = TrainConfig {
        threads: options.threads,
        isa: options.isa,
        ..TrainConfig::new(options.architecture)
    };
    let machine = Machine::new(config.threads, config.isa)?;
    let model = Model::new(options.architecture);
    let stage = &model.root;
    let initial = initial_stage_tensors(&config, stage, 1)?;
    let mut net = StageNet::new(stage, &initial, BN_EPS)?;
    let mut optimizer = Adam::new(adam_config(&config), &net.params_mut());
    let mut rng = SplitMix64::new(7);
    let values = WINDOW_SAMPLES * AXES;
    let windows: Vec<f32> = (0..options.batch * values)
        .map(|_| rng.uniform() as f32)
        .collect();
    let classes_per_window = net.outputs().max(2) as u64;
    let classes: Vec<u32> = (0..options.batch)
        .map(|_| (rng.next_u64() % classes_per_window) as u32)
        .collect();
    let mut dropout = rng.fork(0xD80);
    let kernels = machine.kernels;
    let mut optimizer_s = 0.0;
    let seconds = machine.pool.install(|| {
        for _ in 0..options.warmup_steps {
            net.forward_backward(kernels, &windows, &classes, &mut dropout);
            optimizer.step(net.params_mut());
        }
        net.start_timing();
        let started = Instant::now();
        for _ in 0..options.steps {
            net.forward_backward(kernels, &windows, &classes, &mut dropout);
            let t = Instant::now();
            optimizer.step(net.params_mut());
            optimizer_s += t.elapsed().as_secs_f64();
        }
        started.elapsed().as_secs_f64()
    });
    let steps = options.steps as f64;
    let per_step_windows = options.batch as f64;
    let flops = layer_flops(stage);
    let layers: Vec<LayerTiming> = net
        .layer_seconds()
        .into_iter()
        .zip(flops.iter().chain(std::iter::repeat(&(0.0, 0.0))))
        .map(|((layer, f, b), (ff, bf))| LayerTiming {
            layer,
            forward_s: f / steps,
            backward_s: b / steps,
            forward_windows_per_s: per_step_windows * steps / f,
            backward_windows_per_s: per_step_windows * steps / b,
            forward_flop_per_window: *ff,
            backward_flop_per_window: *bf,
        })
        .collect();
    let flop_per_window: f64 = flops.iter().map(|(f, b)| f + b).sum();
    let train_windows_per_s = per_step_windows * steps / seconds;
    Ok(TrainBenchReport {
        architecture: options.architecture.as_str().into(),
        stage: stage.name.clone(),
        optimizer: config.optimizer.as_str().into(),
        batch: options.batch,
        threads: machine.pool.current_num_threads(),
        isa: kernels.isa().as_str().into(),
        steps: options.steps,
        seconds,
        train_windows_per_s,
        flop_per_window,
        effective_gflop_s: train_windows_per_s * flop_per_window / 1e9,
        optimizer_s: optimizer_s / steps,
        layers,
    })
}

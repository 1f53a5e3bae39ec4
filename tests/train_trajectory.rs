//! The native trainer against candle's autograd and AdamW: from the same
//! initial weights, batches and dropout masks, the first optimizer steps
//! of each kind of stage follow candle's loss and weights.
//!
//! candle builds the stage from the same layer description with its own
//! conv2d, batch norm, pooling, linear layers, recurrent cells written in
//! its tensor algebra, losses and AdamW (`train_oracle/candle_net.rs`), so a
//! wrong gradient anywhere in the native passes shows as a loss or a weight
//! that drifts from candle's.

#[path = "train_oracle/candle_net.rs"]
mod candle_net;

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor as CTensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};

use rlcnn::backend::cpu::kernels::Kernels;
use rlcnn::core::model::{Architecture, Model, Stage, AXES, WINDOW_SAMPLES};
use rlcnn::core::rng::SplitMix64;
use rlcnn::core::weights::Tensor;
use rlcnn::research::train::optimizer::{Adam, AdamConfig, OptimizerKind};
use rlcnn::research::train::stage::StageNet;
use rlcnn::research::train::{initial_weights, TrainConfig};

const BN_EPS: f64 = 1e-5;

/// Seeded windows in [0, 1] and classes for `steps` batches of `batch`.
fn batches(steps: usize, batch: usize, classes: u64, seed: u64) -> Vec<(Vec<f32>, Vec<u32>)> {
    let mut rng = SplitMix64::new(seed);
    (0..steps)
        .map(|_| {
            let x = (0..batch * WINDOW_SAMPLES * AXES)
                .map(|_| rng.uniform() as f32)
                .collect();
            let y = (0..batch)
                .map(|_| (rng.next_u64() % classes) as u32)
                .collect();
            (x, y)
        })
        .collect()
}

fn candle_loss(logits: &CTensor, y: &CTensor, outputs: usize) -> candle_core::Result<CTensor> {
    if outputs == 1 {
        let target = y.to_dtype(DType::F32)?.affine(-1.0, 1.0)?;
        candle_nn::loss::binary_cross_entropy_with_logit(&logits.squeeze(1)?, &target)
    } else {
        candle_nn::loss::cross_entropy(logits, y)
    }
}

struct Trajectory {
    losses: Vec<f64>,
    tensors: BTreeMap<String, Vec<f32>>,
}

fn stage_tensors(architecture: Architecture, stage: &Stage) -> BTreeMap<String, Tensor> {
    let config = TrainConfig::new(architecture);
    initial_weights(&config, 3)
        .tensors()
        .filter(|(k, _)| k.starts_with(&format!("{}.", stage.name)))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

fn native(
    stage: &Stage,
    initial: &BTreeMap<String, Tensor>,
    data: &[(Vec<f32>, Vec<u32>)],
    config: AdamConfig,
) -> Trajectory {
    let kernels = Kernels::best();
    let mut net = StageNet::new(stage, initial, BN_EPS).unwrap();
    let mut adam = Adam::new(config, &net.params_mut());
    let mut dropout = SplitMix64::new(11);
    let losses = data
        .iter()
        .map(|(x, y)| {
            let loss = net.forward_backward(kernels, x, y, &mut dropout);
            adam.step(net.params_mut());
            loss
        })
        .collect();
    let tensors = net
        .tensors()
        .into_iter()
        .map(|(k, t)| (k, t.data))
        .collect();
    Trajectory { losses, tensors }
}

fn candle(
    stage: &Stage,
    initial: &BTreeMap<String, Tensor>,
    data: &[(Vec<f32>, Vec<u32>)],
    config: AdamConfig,
) -> Trajectory {
    assert_eq!(config.kind, OptimizerKind::AdamW, "candle has AdamW");
    let device = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let net = candle_net::Net::new(stage, vb, BN_EPS).unwrap();
    for (name, var) in varmap.data().lock().unwrap().iter() {
        let t = &initial[name];
        var.set(&CTensor::from_vec(t.data.clone(), t.shape.as_slice(), &device).unwrap())
            .unwrap();
    }
    let mut optimizer = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: config.learning_rate,
            weight_decay: config.weight_decay,
            beta1: config.beta1,
            beta2: config.beta2,
            eps: config.eps,
        },
    )
    .unwrap();
    let outputs = match stage.layers.last() {
        Some(rlcnn::core::model::Layer::Dense(d)) => d.out_features,
        _ => unreachable!("every stage ends in a dense layer"),
    };
    let mut dropout = SplitMix64::new(11);
    let losses = data
        .iter()
        .map(|(x, y)| {
            let n = y.len();
            let xt = CTensor::from_vec(x.clone(), (n, 1, WINDOW_SAMPLES, AXES), &device).unwrap();
            let yt = CTensor::from_vec(y.clone(), n, &device).unwrap();
            let logits = net.forward(&xt, Some(&mut dropout)).unwrap();
            let loss = candle_loss(&logits, &yt, outputs).unwrap();
            optimizer.backward_step(&loss).unwrap();
            loss.to_scalar::<f32>().unwrap() as f64
        })
        .collect();
    let tensors = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let data = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            (k.clone(), data)
        })
        .collect();
    Trajectory { losses, tensors }
}

/// Runs both trainers and checks the losses step by step and the distance
/// the weights travelled, tensor by tensor.
fn follows_candle(architecture: Architecture, stage_index: usize, steps: usize, batch: usize) {
    let model = Model::new(architecture);
    let stage = model.stages().nth(stage_index).unwrap().clone();
    let initial = stage_tensors(architecture, &stage);
    let outputs = match stage.layers.last() {
        Some(rlcnn::core::model::Layer::Dense(d)) => d.out_features,
        _ => unreachable!(),
    };
    let data = batches(steps, batch, outputs.max(2) as u64, 5);
    let defaults = TrainConfig::new(architecture);
    let config = AdamConfig::new(
        OptimizerKind::AdamW,
        defaults.learning_rate,
        defaults.weight_decay,
    );
    let ours = native(&stage, &initial, &data, config);
    let theirs = candle(&stage, &initial, &data, config);
    for (step, (a, b)) in ours.losses.iter().zip(&theirs.losses).enumerate() {
        assert!(
            (a - b).abs() <= 2e-3 * b.abs().max(1e-2),
            "{architecture} {}: step {step}: loss {a} against candle's {b}",
            stage.name
        );
    }
    // The losses must move, or the comparison says nothing.
    let (first, last) = (theirs.losses[0], theirs.losses[steps - 1]);
    assert!(first != last, "the loss did not change in {steps} steps");
    for (name, start) in &initial {
        // A convolution's bias followed by batch norm has a zero gradient
        // (the norm removes every per-channel shift), so what either trainer
        // computes for it is rounding noise, which Adam turns into steps of
        // the learning rate in random directions: nothing to compare.
        if batch_normalized_bias(&stage, name) {
            continue;
        }
        let (a, b) = (&ours.tensors[name], &theirs.tensors[name]);
        assert_eq!(a.len(), b.len(), "{name}");
        // How far each trainer moved the tensor, and how far apart they ended.
        let moved: f64 = b
            .iter()
            .zip(&start.data)
            .map(|(b, s)| ((b - s) as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        let apart: f64 = a
            .iter()
            .zip(b)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            apart <= 2e-2 * moved + 1e-6,
            "{architecture} {name}: {apart:e} apart after {steps} steps, having moved {moved:e}"
        );
    }
}

/// Whether `name` is the bias of a convolution that batch norm follows.
fn batch_normalized_bias(stage: &Stage, name: &str) -> bool {
    let has_bn = stage
        .layers
        .iter()
        .any(|l| matches!(l, rlcnn::core::model::Layer::BatchNorm(_)));
    has_bn && name.ends_with(".bias") && name.contains(".conv")
}

#[test]
fn rl_cnn_root_follows_candle_for_50_steps() {
    follows_candle(Architecture::RlCnn, 0, 50, 2);
}

#[test]
fn rl_cnn_leaf_follows_candle() {
    follows_candle(Architecture::RlCnn, 1, 10, 3);
}

#[test]
fn dcnn_without_batch_norm_follows_candle() {
    follows_candle(Architecture::Dcnn, 0, 10, 3);
}

#[test]
fn bi_lstm_follows_candle() {
    follows_candle(Architecture::BiLstm, 0, 20, 4);
}

#[test]
fn gru_follows_candle() {
    follows_candle(Architecture::Gru, 0, 20, 4);
}

//! Training RL-CNN and its six baselines (DCNN, BN-DCNN, LSTM, BiLSTM, GRU,
//! BiGRU) with candle (`--features train`); the network as candle modules is
//! `net.rs`. Depends on [`crate::core`] and [`crate::research::synth`].
//!
//! The network is built from the same [`Model`] description the engine runs,
//! layer by layer, with the engine's tensor names, so a trained VarMap is a
//! weights file without renaming. Two deliberate equivalences:
//! - the 'same' max pool is zero padding after ReLU then a 2×2/2 pool
//!   (candle's pool backward needs kernel = stride; ReLU outputs are ≥ 0, so
//!   a zero pad never wins a max the engine's "padding never wins" would
//!   have given to a real cell);
//! - dropout (0.5, after the first pool) is active only in training.
//!
//! Protocol (paper Section 5.1): only a case's collision points train; an 8:2
//! train/validation split selects the epoch (best validation accuracy); the
//! case's zero-shot points are never seen. For RL-CNN the root trains on U/L
//! and each leaf on its half's four regions, each with its own selection.
//! Normalization is fitted on the training windows: a per-axis min-max to
//! [0, 1] for the CNNs (the paper's), a per-axis standardization for the
//! recurrent baselines.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor as CTensor, D};
use candle_nn::{Optimizer, VarBuilder, VarMap};

use crate::core::localization::Half;
use crate::core::model::{
    recurrent_directions, recurrent_tensor_names, Architecture, Layer, Model, RecurrentCell, Stage,
    AXES, WINDOW_SAMPLES,
};
use crate::core::rng::SplitMix64;
use crate::core::weights::{
    InitOptions, Metadata, ModelWeights, Normalization, Provenance, Tensor,
};
use crate::error::{Error, Result};
use crate::research::synth::Example;

mod net;
use net::Net;

mod conv;
mod dense;
mod gemm;
pub mod layer;
mod loss;
mod recurrent;
pub mod stage;

/// How training windows are scaled before the network; the fitted
/// parameters go into the weights' metadata, so scoring does the same.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputScaling {
    /// Per-axis min-max to [0, 1] (the paper's).
    MinMax,
    /// Per-axis zero mean, unit variance.
    Standard,
}

/// Training hyper-parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainConfig {
    /// The architecture trained.
    pub architecture: Architecture,
    /// Min-max for the CNNs, standardization for the recurrent baselines.
    pub input_scaling: InputScaling,
    /// Epochs.
    pub epochs: usize,
    /// Windows per step.
    pub batch_size: usize,
    /// AdamW's learning rate.
    pub learning_rate: f64,
    /// AdamW's weight decay.
    pub weight_decay: f64,
    /// The seed (initialization and shuffling).
    pub seed: u64,
    /// Start the LSTM forget gates at this bias (Keras' `unit_forget_bias`
    /// uses 1) instead of PyTorch's uniform draw, so that memory fades slowly
    /// from the first step; `None` keeps PyTorch's. Ignored by other models.
    pub lstm_forget_bias: Option<f32>,
}

impl TrainConfig {
    /// Defaults that converge on the synthetic data in CPU time: AdamW at
    /// 1e-4, batch 64, for the CNNs; AdamW at 1e-2, batch 16, for the
    /// recurrent baselines, whose 30-unit cells learn nothing in the first
    /// epochs at the CNNs' rate (measured: RESULTS.md).
    pub fn new(architecture: Architecture) -> Self {
        let recurrent = architecture.recurrent().is_some();
        TrainConfig {
            architecture,
            input_scaling: if recurrent {
                InputScaling::Standard
            } else {
                InputScaling::MinMax
            },
            epochs: 12,
            batch_size: if recurrent { 16 } else { 64 },
            learning_rate: if recurrent { 1e-2 } else { 1e-4 },
            weight_decay: 1e-4,
            seed: 1,
            lstm_forget_bias: None,
        }
    }

    /// The paper's Table 4: Adam, batch 64, learning rate 1e-6 for RL-CNN and
    /// 1e-5 for the six baselines (the paper gives no epoch count; ours stays).
    pub fn paper(architecture: Architecture) -> Self {
        TrainConfig {
            learning_rate: if architecture == Architecture::RlCnn {
                1e-6
            } else {
                1e-5
            },
            weight_decay: 0.0,
            batch_size: 64,
            ..TrainConfig::new(architecture)
        }
    }
}

/// What one epoch of one stage did, for progress reports.
#[derive(Clone, Debug, PartialEq)]
pub struct EpochReport {
    /// The stage trained (`root`, a leaf, or the whole model).
    pub stage: String,
    /// The epoch just finished (1-based).
    pub epoch: usize,
    /// Epochs in all.
    pub epochs: usize,
    /// The epoch's mean training loss.
    pub train_loss: f64,
    /// Accuracy on the validation set after it.
    pub validation_accuracy: f64,
    /// Whether this epoch is the best so far (its parameters are kept).
    pub best: bool,
}

/// A trained model and how its stages were selected.
pub struct Trained {
    /// The trained weights.
    pub weights: ModelWeights,
    /// Best validation accuracy per stage (stage name → accuracy).
    pub stage_validation_accuracy: BTreeMap<String, f64>,
    /// Epoch (1-based) each stage's kept parameters come from.
    pub stage_best_epoch: BTreeMap<String, usize>,
}

fn candle_err(e: candle_core::Error) -> Error {
    Error::InvalidArgument(format!("training: {e}"))
}

/// Per-axis min and max over the training windows.
pub fn fit_min_max(examples: &[&Example]) -> Normalization {
    Normalization::fit_min_max(examples.iter().map(|e| e.window.values()))
}

/// Per-axis mean and standard deviation over the training windows.
pub fn fit_standard(examples: &[&Example]) -> Normalization {
    Normalization::fit_standard(examples.iter().map(|e| e.window.values()))
}

/// Windows, normalized, as one flat buffer, and each one's class.
struct StageData {
    windows: Vec<f32>,
    classes: Vec<u32>,
}

impl StageData {
    fn len(&self) -> usize {
        self.classes.len()
    }

    fn batch(&self, order: &[usize], device: &Device) -> candle_core::Result<(CTensor, CTensor)> {
        let n = WINDOW_SAMPLES * AXES;
        let mut data = Vec::with_capacity(order.len() * n);
        for &i in order {
            data.extend_from_slice(&self.windows[i * n..(i + 1) * n]);
        }
        let x = CTensor::from_vec(data, (order.len(), 1, WINDOW_SAMPLES, AXES), device)?;
        let y: Vec<u32> = order.iter().map(|&i| self.classes[i]).collect();
        Ok((x, CTensor::from_vec(y, order.len(), device)?))
    }
}

fn stage_data(
    examples: &[&Example],
    normalization: &Normalization,
    class_of: impl Fn(&Example) -> Option<u32>,
) -> StageData {
    let mut windows = Vec::new();
    let mut classes = Vec::new();
    for e in examples {
        if let Some(c) = class_of(e) {
            let mut w = e.window.clone();
            normalization.apply(&mut w);
            windows.extend_from_slice(w.values());
            classes.push(c);
        }
    }
    StageData { windows, classes }
}

fn binary(stage: &Stage) -> bool {
    matches!(stage.layers.last(), Some(Layer::Dense(d)) if d.out_features == 1)
}

/// The loss of a batch of logits (binary cross-entropy for the root's one
/// output, cross-entropy otherwise).
fn loss(logits: &CTensor, classes: &CTensor, is_binary: bool) -> candle_core::Result<CTensor> {
    if is_binary {
        // Class 0 is U and the logit is that of P(upper): the target is 1 − class.
        let target = classes.to_dtype(DType::F32)?.affine(-1.0, 1.0)?;
        candle_nn::loss::binary_cross_entropy_with_logit(&logits.squeeze(1)?, &target)
    } else {
        candle_nn::loss::cross_entropy(logits, classes)
    }
}

/// The predicted class of each row of logits.
fn predictions(logits: &CTensor, is_binary: bool) -> candle_core::Result<Vec<u32>> {
    if is_binary {
        let l: Vec<f32> = logits.squeeze(1)?.to_vec1()?;
        Ok(l.iter().map(|&l| u32::from(l < 0.0)).collect())
    } else {
        logits.argmax(D::Minus1)?.to_vec1()
    }
}

fn accuracy(
    net: &Net,
    data: &StageData,
    is_binary: bool,
    device: &Device,
) -> candle_core::Result<f64> {
    if data.len() == 0 {
        return Ok(0.0);
    }
    let mut correct = 0;
    let all: Vec<usize> = (0..data.len()).collect();
    for chunk in all.chunks(128) {
        let (x, y) = data.batch(chunk, device)?;
        let logits = net.forward(&x, None)?;
        let p = predictions(&logits, is_binary)?;
        let truth: Vec<u32> = y.to_vec1()?;
        correct += p.iter().zip(&truth).filter(|(a, b)| a == b).count();
    }
    Ok(correct as f64 / data.len() as f64)
}

fn snapshot(varmap: &VarMap, prefix: &str) -> candle_core::Result<BTreeMap<String, Tensor>> {
    let vars = varmap.data().lock().expect("varmap lock");
    let mut out = BTreeMap::new();
    for (name, var) in vars.iter() {
        if name.starts_with(&format!("{prefix}.")) {
            let t = var.as_tensor();
            out.insert(
                name.clone(),
                Tensor {
                    shape: t.dims().to_vec(),
                    data: t.flatten_all()?.to_vec1::<f32>()?,
                },
            );
        }
    }
    Ok(out)
}

/// The weights training starts from: the engine's seeded initialization
/// (`init-weights`), with [`TrainConfig::lstm_forget_bias`] applied.
///
/// The forget-gate bias is split as PyTorch's two biases would carry it:
/// `bias_ih` holds it and `bias_hh` is 0 in the forget block, so their sum,
/// which is all the cell sees, is the bias asked for.
pub fn initial_weights(config: &TrainConfig, seed: u64) -> ModelWeights {
    let mut weights = ModelWeights::random(
        config.architecture,
        InitOptions {
            seed,
            randomize_statistics: false,
        },
    );
    let (Some(bias), Some((RecurrentCell::Lstm, _))) =
        (config.lstm_forget_bias, config.architecture.recurrent())
    else {
        return weights;
    };
    for (prefix, hidden, bidirectional) in weights.model.recurrent_layers() {
        for &reverse in recurrent_directions(bidirectional) {
            let [_, _, b_ih, b_hh] = recurrent_tensor_names(reverse);
            // Gate order i, f, g, o: the forget block is rows hidden..2·hidden.
            for (tensor, value) in [(b_ih, bias), (b_hh, 0.0)] {
                if let Some(t) = weights.tensor_mut(&format!("{prefix}.{tensor}")) {
                    t.data[hidden..2 * hidden].fill(value);
                }
            }
        }
    }
    weights
}

/// Trains one stage; returns its best parameters, accuracy and epoch.
#[allow(clippy::too_many_arguments)]
fn train_stage(
    stage: &Stage,
    bn_eps: f64,
    config: &TrainConfig,
    train: &StageData,
    validation: &StageData,
    seed: u64,
    on_epoch: &mut dyn FnMut(&EpochReport),
) -> candle_core::Result<(BTreeMap<String, Tensor>, f64, usize)> {
    let device = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let net = Net::new(stage, vb, bn_eps)?;
    // candle's CPU initializers cannot be seeded either: start from the
    // engine's own seeded He-normal weights (`init-weights`), by name.
    let initial = initial_weights(config, seed);
    for (name, var) in varmap.data().lock().expect("varmap lock").iter() {
        let t = initial.tensor(name);
        var.set(&CTensor::from_vec(
            t.data.clone(),
            t.shape.as_slice(),
            &device,
        )?)?;
    }
    let is_binary = binary(stage);
    let mut optimizer = candle_nn::AdamW::new(
        varmap.all_vars(),
        candle_nn::ParamsAdamW {
            lr: config.learning_rate,
            weight_decay: config.weight_decay,
            ..Default::default()
        },
    )?;
    let mut rng = SplitMix64::new(seed);
    let mut dropout_rng = rng.fork(0xD80);
    let (mut best, mut best_accuracy, mut best_epoch) = (snapshot(&varmap, &stage.name)?, -1.0, 0);
    for epoch in 1..=config.epochs {
        let mut order: Vec<usize> = (0..train.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
        }
        let (mut loss_sum, mut batches) = (0.0, 0);
        for chunk in order.chunks(config.batch_size) {
            if chunk.len() < 2 {
                continue; // batch norm needs two windows for a variance
            }
            let (x, y) = train.batch(chunk, &device)?;
            let logits = net.forward(&x, Some(&mut dropout_rng))?;
            let batch_loss = loss(&logits, &y, is_binary)?;
            optimizer.backward_step(&batch_loss)?;
            loss_sum += batch_loss.to_scalar::<f32>()? as f64;
            batches += 1;
        }
        let validation_accuracy = accuracy(&net, validation, is_binary, &device)?;
        let improved = validation_accuracy > best_accuracy;
        if improved {
            best = snapshot(&varmap, &stage.name)?;
            best_accuracy = validation_accuracy;
            best_epoch = epoch;
        }
        on_epoch(&EpochReport {
            stage: stage.name.clone(),
            epoch,
            epochs: config.epochs,
            train_loss: loss_sum / batches.max(1) as f64,
            validation_accuracy,
            best: improved,
        });
    }
    Ok((best, best_accuracy.max(0.0), best_epoch))
}

/// Trains `config.architecture` on `train` (selection on `validation`).
/// `provenance` is recorded in the weights (its `epochs` and
/// `val_accuracy` are filled in here).
pub fn train(
    config: &TrainConfig,
    train: &[&Example],
    validation: &[&Example],
    mut provenance: Provenance,
    on_epoch: &mut dyn FnMut(&EpochReport),
) -> Result<Trained> {
    if train.is_empty() || config.epochs == 0 || config.batch_size < 2 {
        return Err(Error::InvalidArgument(
            "training needs windows, at least one epoch and a batch of at least 2".into(),
        ));
    }
    let model = Model::new(config.architecture);
    // The CNNs take the paper's [0, 1] inputs; the recurrent baselines get
    // zero-mean, unit-variance inputs, without which they did not learn.
    let normalization = match config.input_scaling {
        InputScaling::MinMax => fit_min_max(train),
        InputScaling::Standard => fit_standard(train),
    };
    let bn_eps = 1e-5;
    let mut tensors = BTreeMap::new();
    let mut stage_validation_accuracy = BTreeMap::new();
    let mut stage_best_epoch = BTreeMap::new();
    let upper = |e: &Example| e.region.half() == Half::Upper;
    for (k, stage) in model.stages().enumerate() {
        // Which windows a stage sees, and their class in its head.
        let class_of = |e: &Example| -> Option<u32> {
            match (model.leaves.len(), stage.name.as_str()) {
                (0, _) => Some(e.region.index() as u32),
                (_, "root") => Some(u32::from(!upper(e))),
                (_, "upper") => upper(e).then(|| e.region.index() as u32),
                _ => (!upper(e)).then(|| e.region.index() as u32 - 4),
            }
        };
        let train_data = stage_data(train, &normalization, class_of);
        let validation_data = stage_data(validation, &normalization, class_of);
        if train_data.len() < 2 {
            return Err(Error::InvalidArgument(format!(
                "stage {}: fewer than 2 training windows",
                stage.name
            )));
        }
        let (best, acc, epoch) = train_stage(
            stage,
            bn_eps,
            config,
            &train_data,
            &validation_data,
            config.seed.wrapping_add(k as u64 * 0x9E37),
            on_epoch,
        )
        .map_err(candle_err)?;
        tensors.extend(best);
        stage_validation_accuracy.insert(stage.name.clone(), acc);
        stage_best_epoch.insert(stage.name.clone(), epoch);
    }
    provenance.untrained = false;
    provenance.epochs = Some(config.epochs as u32);
    provenance.seed = Some(config.seed);
    let mut metadata = Metadata::paper_defaults(config.architecture, provenance);
    metadata.bn_eps = bn_eps;
    metadata.normalization = normalization;
    for (stage, acc) in &stage_validation_accuracy {
        metadata
            .extra
            .insert(format!("val_accuracy_{stage}"), format!("{acc:.6}"));
    }
    metadata
        .extra
        .insert("learning_rate".into(), format!("{}", config.learning_rate));
    metadata
        .extra
        .insert("batch_size".into(), config.batch_size.to_string());
    let weights = ModelWeights::from_tensors(metadata, tensors)?;
    Ok(Trained {
        weights,
        stage_validation_accuracy,
        stage_best_epoch,
    })
}

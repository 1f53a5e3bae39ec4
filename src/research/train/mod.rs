//! Training RL-CNN and its six baselines (DCNN, BN-DCNN, LSTM, BiLSTM, GRU,
//! BiGRU) natively on the CPU backend's kernels: forward and backward passes
//! of every layer ([`layer`], one file per layer kind), the stage built from
//! the engine's own [`Stage`] description ([`stage`]), Adam and AdamW
//! ([`optimizer`]), on a thread pool whose size never changes a result.
//! Depends on [`crate::core`], the CPU backend's kernels and
//! [`crate::research::synth`].
//!
//! The trainer is built from the same [`Model`] description the engine runs,
//! layer by layer, with the engine's tensor names, so its tensors are a
//! weights file without renaming. Dropout (0.5, after the first pool) is
//! active only in training; batch norm uses batch statistics in training and
//! keeps running averages as PyTorch does (momentum 0.1, unbiased variance).
//!
//! Protocol (paper Section 5.1): only a case's collision points train; an 8:2
//! train/validation split selects the epoch (best validation accuracy); the
//! case's zero-shot points are never seen ([`crate::research::protocol`]).
//! The tree follows the port layout ([`TrainConfig::layout`]): for RL-CNN
//! the root trains on the layout's groups (U/L for the paper's) and each
//! leaf on its group's regions, each with its own selection.
//! Normalization is fitted on the training windows: a per-axis min-max to
//! [0, 1] for the CNNs (the paper's), a per-axis standardization for the
//! recurrent baselines.
//!
//! Results depend only on the seed: the same seed gives bit-identical
//! weights whatever the thread count (each layer splits its work by the
//! shapes, never by the pool, and reduces over the batch in a fixed order).

use std::collections::BTreeMap;

use crate::backend::cpu::kernels::{Isa, Kernels};
use crate::core::layout::Layout;
use crate::core::model::{
    recurrent_directions, recurrent_tensor_names, Architecture, Model, RecurrentCell, Stage, AXES,
    WINDOW_SAMPLES,
};
use crate::core::rng::SplitMix64;
use crate::core::weights::{
    InitOptions, Metadata, ModelWeights, Normalization, Provenance, Tensor,
};
use crate::error::{Error, Result};
use crate::research::dataset::Example;

pub mod bench;
mod conv;
mod dense;
mod gemm;
pub mod layer;
mod loss;
/// candle's autograd over the same stage: the layers' tests' oracle.
#[cfg(test)]
#[path = "../../../tests/train_oracle/candle_net.rs"]
mod net;
pub mod optimizer;
mod recurrent;
pub mod stage;

use optimizer::{Adam, AdamConfig, OptimizerKind};
use stage::StageNet;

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
    /// Adam or AdamW.
    pub optimizer: OptimizerKind,
    /// The optimizer's learning rate.
    pub learning_rate: f64,
    /// Adam's L2 penalty or AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// The seed (initialization and shuffling).
    pub seed: u64,
    /// Start the LSTM forget gates at this bias (Keras' `unit_forget_bias`
    /// uses 1) instead of PyTorch's uniform draw, so that memory fades slowly
    /// from the first step; `None` keeps PyTorch's. Ignored by other models.
    pub lstm_forget_bias: Option<f32>,
    /// Threads of the training pool (`None` or 0: every core); the result
    /// does not depend on it.
    pub threads: Option<usize>,
    /// The instruction set of the kernels (`None`: the best this machine has).
    pub isa: Option<Isa>,
    /// The port layout the model localizes on (the data set's): its shape
    /// is the tree's, its groups the root's classes, and it is recorded in
    /// the weights. The paper's by default.
    pub layout: Layout,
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
            optimizer: OptimizerKind::AdamW,
            learning_rate: if recurrent { 1e-2 } else { 1e-4 },
            weight_decay: 1e-4,
            seed: 1,
            lstm_forget_bias: None,
            threads: None,
            isa: None,
            layout: Layout::paper(),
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
            optimizer: OptimizerKind::Adam,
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

/// Per-axis min and max over the training windows.
pub fn fit_min_max(examples: &[&Example]) -> Normalization {
    Normalization::fit_min_max(examples.iter().map(|e| e.window.values()))
}

/// Per-axis mean and standard deviation over the training windows.
pub fn fit_standard(examples: &[&Example]) -> Normalization {
    Normalization::fit_standard(examples.iter().map(|e| e.window.values()))
}

/// One stage's windows: indices into the normalized set, each one's class.
struct StageData<'a> {
    /// The normalized windows of the whole set, back to back (held once).
    windows: &'a [f32],
    indices: Vec<usize>,
    classes: Vec<u32>,
}

impl StageData<'_> {
    fn len(&self) -> usize {
        self.classes.len()
    }

    /// Copies the windows `order` (positions in this stage's list) into `x`
    /// and their classes into `y`.
    fn batch(&self, order: &[usize], x: &mut Vec<f32>, y: &mut Vec<u32>) {
        x.clear();
        y.clear();
        for &i in order {
            let w = self.indices[i];
            x.extend_from_slice(&self.windows[w * WINDOW_VALUES..(w + 1) * WINDOW_VALUES]);
            y.push(self.classes[i]);
        }
    }
}

const WINDOW_VALUES: usize = WINDOW_SAMPLES * AXES;

/// Every window of `examples`, normalized, back to back.
fn normalized_windows(examples: &[&Example], normalization: &Normalization) -> Vec<f32> {
    let mut windows = Vec::with_capacity(examples.len() * WINDOW_VALUES);
    for e in examples {
        let mut w = e.window.clone();
        normalization.apply(&mut w);
        windows.extend_from_slice(w.values());
    }
    windows
}

fn stage_data<'a>(
    examples: &[&Example],
    windows: &'a [f32],
    class_of: impl Fn(&Example) -> Option<u32>,
) -> StageData<'a> {
    let (mut indices, mut classes) = (Vec::new(), Vec::new());
    for (i, e) in examples.iter().enumerate() {
        if let Some(c) = class_of(e) {
            indices.push(i);
            classes.push(c);
        }
    }
    StageData {
        windows,
        indices,
        classes,
    }
}

/// Windows per evaluation pass.
const EVAL_BATCH: usize = 128;

fn accuracy(net: &mut StageNet, kernels: Kernels, data: &StageData) -> f64 {
    if data.len() == 0 {
        return 0.0;
    }
    let (mut x, mut y) = (Vec::new(), Vec::new());
    let mut correct = 0;
    let all: Vec<usize> = (0..data.len()).collect();
    for chunk in all.chunks(EVAL_BATCH) {
        data.batch(chunk, &mut x, &mut y);
        let outputs = net.outputs();
        let logits = net.forward(kernels, &x, chunk.len(), None);
        let p = loss::predictions(logits, outputs);
        correct += p.iter().zip(&y).filter(|(a, b)| a == b).count();
    }
    correct as f64 / data.len() as f64
}

/// The weights training starts from: the engine's seeded initialization
/// (`init-weights`) for [`TrainConfig::layout`], with
/// [`TrainConfig::lstm_forget_bias`] applied.
///
/// The forget-gate bias is split as PyTorch's two biases would carry it:
/// `bias_ih` holds it and `bias_hh` is 0 in the forget block, so their sum,
/// which is all the cell sees, is the bias asked for.
///
/// # Panics
/// When the architecture cannot take the layout (an invalid layout, or one
/// group for RL-CNN); [`try_initial_weights`] returns that as an error.
pub fn initial_weights(config: &TrainConfig, seed: u64) -> ModelWeights {
    try_initial_weights(config, seed).unwrap_or_else(|e| panic!("{e}"))
}

/// [`initial_weights`], failing when the architecture cannot take the layout.
pub fn try_initial_weights(config: &TrainConfig, seed: u64) -> Result<ModelWeights> {
    let mut weights = ModelWeights::random_for_layout(
        config.architecture,
        &config.layout,
        InitOptions {
            seed,
            randomize_statistics: false,
        },
    )
    .map_err(|e| Error::InvalidArgument(format!("layout {:?}: {e}", config.layout.name)))?;
    let (Some(bias), Some((RecurrentCell::Lstm, _))) =
        (config.lstm_forget_bias, config.architecture.recurrent())
    else {
        return Ok(weights);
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
    Ok(weights)
}

/// The kernels and the pool a training run computes on.
struct Machine {
    kernels: Kernels,
    pool: rayon::ThreadPool,
}

impl Machine {
    fn new(threads: Option<usize>, isa: Option<Isa>) -> Result<Self> {
        let kernels = match crate::backend::cpu::requested_isa(isa)? {
            None => Kernels::best(),
            Some(isa) => Kernels::new(isa).ok_or_else(|| {
                Error::InvalidArgument(format!("this machine cannot run the {isa} kernels"))
            })?,
        };
        let threads = crate::backend::cpu_threads(threads)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("rlcnn-train-{i}"))
            .build()
            .map_err(|e| Error::InvalidArgument(format!("training threads: {e}")))?;
        Ok(Machine { kernels, pool })
    }
}

/// Batch norm's eps in training (written to the weights' metadata).
const BN_EPS: f64 = 1e-5;

/// The starting tensors of `stage` (full names): its share of
/// [`initial_weights`] for `seed`.
fn initial_stage_tensors(
    config: &TrainConfig,
    stage: &Stage,
    seed: u64,
) -> Result<BTreeMap<String, Tensor>> {
    let prefix = format!("{}.", stage.name);
    Ok(try_initial_weights(config, seed)?
        .tensors()
        .filter(|(name, _)| name.starts_with(&prefix))
        .map(|(name, t)| (name.clone(), t.clone()))
        .collect())
}

/// The optimizer `config` asks for.
fn adam_config(config: &TrainConfig) -> AdamConfig {
    AdamConfig::new(config.optimizer, config.learning_rate, config.weight_decay)
}

/// Trains one stage; returns its best parameters, accuracy and epoch.
#[allow(clippy::too_many_arguments)]
fn train_stage(
    machine: &Machine,
    stage: &Stage,
    initial: &BTreeMap<String, Tensor>,
    bn_eps: f64,
    config: &TrainConfig,
    train: &StageData,
    validation: &StageData,
    seed: u64,
    on_epoch: &mut dyn FnMut(&EpochReport),
) -> Result<(BTreeMap<String, Tensor>, f64, usize)> {
    let kernels = machine.kernels;
    let mut net = StageNet::new(stage, initial, bn_eps)?;
    let mut optimizer = Adam::new(adam_config(config), &net.params_mut());
    let mut rng = SplitMix64::new(seed);
    let mut dropout_rng = rng.fork(0xD80);
    let (mut best, mut best_accuracy, mut best_epoch) = (net.tensors(), -1.0, 0);
    let (mut x, mut y) = (Vec::new(), Vec::new());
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
            train.batch(chunk, &mut x, &mut y);
            let batch_loss = machine.pool.install(|| {
                let loss = net.forward_backward(kernels, &x, &y, &mut dropout_rng);
                optimizer.step(net.params_mut());
                loss
            });
            if !batch_loss.is_finite() {
                return Err(Error::InvalidArgument(format!(
                    "stage {}: the training loss became {batch_loss} at epoch {epoch}; lower the learning rate",
                    stage.name
                )));
            }
            loss_sum += batch_loss;
            batches += 1;
        }
        let validation_accuracy = machine
            .pool
            .install(|| accuracy(&mut net, kernels, validation));
        // Without validation windows there is nothing to select on: the
        // last epoch is kept.
        let improved = validation.len() == 0 || validation_accuracy > best_accuracy;
        if improved {
            best = net.tensors();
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

/// Trains `config.architecture` over `config.layout` on `train` (selection
/// on `validation`). Each stage's class of a window comes from the layout:
/// the root's is the window's group, a leaf's its index in the leaf's
/// group, a single-stage model's its global region. `provenance` and the
/// layout are recorded in the weights (its `epochs` and `val_accuracy` are
/// filled in here).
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
    let layout = &config.layout;
    let bad_layout = |e: String| Error::InvalidArgument(format!("layout {:?}: {e}", layout.name));
    layout.validate().map_err(bad_layout)?;
    let model = Model::for_shape(config.architecture, &layout.shape()).map_err(bad_layout)?;
    let regions = layout.region_count();
    if let Some(e) = train
        .iter()
        .chain(validation)
        .find(|e| e.region.index() >= regions)
    {
        return Err(Error::InvalidArgument(format!(
            "a window of region {} (index {}) is outside layout {:?}'s {regions} regions",
            e.region,
            e.region.index(),
            layout.name
        )));
    }
    let machine = Machine::new(config.threads, config.isa)?;
    // The CNNs take the paper's [0, 1] inputs; the recurrent baselines get
    // zero-mean, unit-variance inputs, without which they did not learn.
    let normalization = match config.input_scaling {
        InputScaling::MinMax => fit_min_max(train),
        InputScaling::Standard => fit_standard(train),
    };
    let train_windows = normalized_windows(train, &normalization);
    let validation_windows = normalized_windows(validation, &normalization);
    let bn_eps = BN_EPS;
    let mut tensors = BTreeMap::new();
    let mut stage_validation_accuracy = BTreeMap::new();
    let mut stage_best_epoch = BTreeMap::new();
    let single_stage = model.leaves.is_empty();
    for (k, stage) in model.stages().enumerate() {
        // Which windows a stage sees, and their class in its head: stage 0
        // is the root (or the single stage), stage k ≥ 1 group k − 1's leaf.
        // For the paper's layout the root's class 0 is U: P(upper).
        let class_of = |e: &Example| -> Option<u32> {
            let region = e.region.index();
            let (group, in_group) = layout.group_of_region(region)?;
            match k {
                0 if single_stage => Some(region as u32),
                0 => Some(group as u32),
                leaf => (group == leaf - 1).then_some(in_group as u32),
            }
        };
        let train_data = stage_data(train, &train_windows, class_of);
        let validation_data = stage_data(validation, &validation_windows, class_of);
        if train_data.len() < 2 {
            return Err(Error::InvalidArgument(format!(
                "stage {}: fewer than 2 training windows",
                stage.name
            )));
        }
        let seed = config.seed.wrapping_add(k as u64 * 0x9E37);
        let initial = initial_stage_tensors(config, stage, seed)?;
        let (best, acc, epoch) = train_stage(
            &machine,
            stage,
            &initial,
            bn_eps,
            config,
            &train_data,
            &validation_data,
            seed,
            on_epoch,
        )?;
        tensors.extend(best);
        stage_validation_accuracy.insert(stage.name.clone(), acc);
        stage_best_epoch.insert(stage.name.clone(), epoch);
    }
    provenance.untrained = false;
    provenance.epochs = Some(config.epochs as u32);
    provenance.seed = Some(config.seed);
    let mut metadata =
        Metadata::paper_defaults(config.architecture, provenance).with_layout(layout.clone());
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
    metadata
        .extra
        .insert("optimizer".into(), config.optimizer.as_str().into());
    let weights = ModelWeights::from_tensors(metadata, tensors)?;
    Ok(Trained {
        weights,
        stage_validation_accuracy,
        stage_best_epoch,
    })
}

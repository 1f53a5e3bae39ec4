//! The reference backend: plain loops that follow the layer definitions
//! literally, accumulating in f64. It is the oracle the GPU and native CPU
//! backends are tested against; nothing picks it unless asked
//! (`--backend reference`).
//!
//! Its feature maps live in buffers it keeps between calls (one set per
//! thread, behind a lock), and every tensor name is composed once at
//! construction, so a call at a batch size seen before allocates nothing on
//! one thread; with several, only starting the extra threads allocates.

pub mod ops;

use std::sync::{Arc, Mutex};

use crate::core::localization::route;
use crate::core::model::{recurrent_tensor_names, Activation, Layer, Stage, BATCH_NORM_TENSORS};
use crate::core::weights::ModelWeights;
use crate::core::window::{Window, WINDOW_VALUES};
use crate::error::Result;

use super::{Backend, BatchOutputsMut, OutputShape, NO_LEAF};

/// Windows per thread per pass: bounds the f64 feature maps held at once
/// (~0.3 MB per window after conv2) while letting each dense weight row serve
/// many windows.
const SUB_BATCH: usize = 32;

/// The full names of each layer's tensors, in the order the layer reads
/// them (convolution and dense: weight, bias; batch norm:
/// [`BATCH_NORM_TENSORS`]; recurrent: each direction's four).
struct StageNames(Vec<Vec<String>>);

impl StageNames {
    fn of(stage: &Stage) -> Self {
        let full = |layer: &str, t: &str| format!("{}.{layer}.{t}", stage.name);
        StageNames(
            stage
                .layers
                .iter()
                .map(|layer| match layer {
                    Layer::Conv2d(c) => vec![full(&c.name, "weight"), full(&c.name, "bias")],
                    Layer::Dense(d) => vec![full(&d.name, "weight"), full(&d.name, "bias")],
                    Layer::BatchNorm(bn) => BATCH_NORM_TENSORS
                        .iter()
                        .map(|t| full(&bn.name, t))
                        .collect(),
                    Layer::Recurrent(r) => r
                        .directions()
                        .iter()
                        .flat_map(|&reverse| recurrent_tensor_names(reverse))
                        .map(|t| full(&r.name, &t))
                        .collect(),
                    _ => Vec::new(),
                })
                .collect(),
        )
    }
}

/// One thread's buffers for running a stage, grown and never shrunk.
#[derive(Default)]
struct StageScratch {
    /// The current feature maps (or rows), `[window][values]`.
    maps: Vec<f64>,
    /// Where the next layer writes, swapped with `maps` after it.
    next: Vec<f64>,
    /// One convolution patch.
    patch: Vec<f64>,
    /// A recurrent cell's state and gate sums.
    recurrent: Vec<f64>,
    /// The head's logits, `[window][outputs]`.
    logits: Vec<f64>,
}

/// One thread's buffers.
#[derive(Default)]
struct Scratch {
    stage: StageScratch,
    /// The windows of a sub-batch a stage runs on.
    members: Vec<usize>,
}

fn grow(v: &mut Vec<f64>, len: usize) {
    if v.len() < len {
        v.resize(len, 0.0);
    }
}

/// The reference backend.
pub struct ReferenceBackend {
    weights: Arc<ModelWeights>,
    threads: usize,
    shape: OutputShape,
    /// The root's tensor names, then each leaf's.
    names: Vec<StageNames>,
    /// One set per thread, locked for a whole call.
    scratch: Mutex<Vec<Scratch>>,
}

impl ReferenceBackend {
    /// Uses every available core.
    pub fn new(weights: Arc<ModelWeights>) -> Self {
        Self::with_threads(weights, super::available_cores())
    }

    /// The reference on `threads` threads (0: every core; more than
    /// [`super::max_cpu_threads`] is lowered to it: each call starts its
    /// threads anew, and [`super::build_with`] refuses such a count first).
    pub fn with_threads(weights: Arc<ModelWeights>, threads: usize) -> Self {
        let threads = match threads {
            0 => super::available_cores(),
            n => n.min(super::max_cpu_threads()),
        };
        let model = &weights.model;
        let names = std::iter::once(&model.root)
            .chain(&model.leaves)
            .map(StageNames::of)
            .collect();
        ReferenceBackend {
            shape: OutputShape::of(model),
            threads,
            names,
            scratch: Mutex::new((0..threads).map(|_| Scratch::default()).collect()),
            weights,
        }
    }

    /// Runs one stage on a batch of windows; returns `[batch][stage outputs]` flat.
    pub fn run_stage(&self, stage: &Stage, windows: &[&Window]) -> Vec<f64> {
        self.run_stage_with_logits(stage, windows).0
    }

    /// As [`ReferenceBackend::run_stage`], with the last layer's logits
    /// (before its sigmoid or softmax), also `[batch][stage outputs]`.
    pub fn run_stage_with_logits(
        &self,
        stage: &Stage,
        windows: &[&Window],
    ) -> (Vec<f64>, Vec<f64>) {
        let flat: Vec<f32> = windows.iter().flat_map(|w| w.values()).copied().collect();
        let members: Vec<usize> = (0..windows.len()).collect();
        let mut scratch = StageScratch::default();
        let len = self.stage_into(stage, &StageNames::of(stage), &flat, &members, &mut scratch);
        let n = windows.len() * len;
        scratch.maps.truncate(n);
        scratch.logits.truncate(n);
        (scratch.maps, scratch.logits)
    }

    /// Runs `stage` on the windows of `windows` (back to back) at `members`:
    /// its outputs are left in `s.maps` and its head's logits in `s.logits`,
    /// both `[members][outputs]`; returns the outputs per window.
    fn stage_into(
        &self,
        stage: &Stage,
        names: &StageNames,
        windows: &[f32],
        members: &[usize],
        s: &mut StageScratch,
    ) -> usize {
        let w = &self.weights;
        let eps = w.metadata.bn_eps;
        let batch = members.len();
        let mut shape = stage.input;
        let mut stride = WINDOW_VALUES;
        grow(&mut s.maps, batch * stride);
        for (b, &i) in members.iter().enumerate() {
            let window = &windows[i * WINDOW_VALUES..][..WINDOW_VALUES];
            for (m, v) in s.maps[b * stride..][..stride].iter_mut().zip(window) {
                *m = *v as f64;
            }
        }
        for (layer, names) in stage.layers.iter().zip(&names.0) {
            let tensor = |k: usize| w.tensor(&names[k]).data.as_slice();
            match layer {
                Layer::Conv2d(c) => {
                    let conv = ops::Conv {
                        weight: tensor(0),
                        bias: tensor(1),
                        out_channels: c.out_channels,
                        kernel: c.kernel,
                        padding: c.padding,
                    };
                    let out_shape = ops::conv2d_shape(shape, c.out_channels, c.kernel, c.padding);
                    let len = out_shape.len();
                    grow(&mut s.next, batch * len);
                    grow(&mut s.patch, shape.channels * c.kernel * c.kernel);
                    for b in 0..batch {
                        let input = &s.maps[b * stride..][..stride];
                        let out = &mut s.next[b * len..][..len];
                        ops::conv2d_into(input, shape, conv, &mut s.patch, out);
                    }
                    std::mem::swap(&mut s.maps, &mut s.next);
                    (shape, stride) = (out_shape, len);
                }
                Layer::BatchNorm(_) => {
                    let [gamma, beta, mean, var] = [0, 1, 2, 3].map(tensor);
                    for m in s.maps[..batch * stride].chunks_exact_mut(stride) {
                        ops::batch_norm(m, shape, gamma, beta, mean, var, eps);
                    }
                }
                Layer::Relu => ops::relu(&mut s.maps[..batch * stride]),
                Layer::MaxPool(pool) => {
                    let out_shape = ops::max_pool_shape(shape, pool.stride);
                    let len = out_shape.len();
                    grow(&mut s.next, batch * len);
                    for b in 0..batch {
                        let input = &s.maps[b * stride..][..stride];
                        let out = &mut s.next[b * len..][..len];
                        ops::max_pool_same_into(input, shape, pool.size, pool.stride, out);
                    }
                    std::mem::swap(&mut s.maps, &mut s.next);
                    (shape, stride) = (out_shape, len);
                }
                Layer::Dropout { .. } => {}
                Layer::Recurrent(r) => {
                    let directions = r.directions();
                    let width = r.hidden * directions.len();
                    grow(&mut s.next, batch * width);
                    grow(
                        &mut s.recurrent,
                        ops::recurrent_scratch_len(r.cell, r.hidden),
                    );
                    for b in 0..batch {
                        for (d, &reverse) in directions.iter().enumerate() {
                            let weights = ops::RecurrentWeights {
                                w_ih: tensor(4 * d),
                                w_hh: tensor(4 * d + 1),
                                b_ih: tensor(4 * d + 2),
                                b_hh: tensor(4 * d + 3),
                            };
                            ops::recurrent_into(
                                &s.maps[b * stride..][..stride],
                                r.input_size,
                                r.cell,
                                weights,
                                reverse,
                                &mut s.recurrent,
                                &mut s.next[b * width + d * r.hidden..][..r.hidden],
                            );
                        }
                    }
                    std::mem::swap(&mut s.maps, &mut s.next);
                    stride = width;
                }
                // Maps are already channel-major, window after window:
                // flattening is reading them as rows.
                Layer::Flatten => debug_assert_eq!(stride, shape.len()),
                Layer::Dense(d) => {
                    debug_assert_eq!(stride, d.in_features);
                    let len = batch * d.out_features;
                    grow(&mut s.next, len);
                    ops::dense_into(
                        &s.maps[..batch * stride],
                        d.in_features,
                        tensor(0),
                        tensor(1),
                        &mut s.next[..len],
                    );
                    if matches!(d.activation, Activation::Sigmoid | Activation::Softmax) {
                        grow(&mut s.logits, len);
                        s.logits[..len].copy_from_slice(&s.next[..len]);
                    }
                    ops::activate(&mut s.next[..len], d.activation, d.out_features);
                    std::mem::swap(&mut s.maps, &mut s.next);
                    stride = d.out_features;
                }
            }
        }
        stride
    }

    /// Both stages for one contiguous run of windows, in sub-batches.
    fn run_serial(&self, windows: &[f32], out: BatchOutputsMut<'_>, scratch: &mut Scratch) {
        let model = &self.weights.model;
        let OutputShape {
            root_values: r,
            leaf_values: l,
            ..
        } = self.shape;
        let n = windows.len() / WINDOW_VALUES;
        let Scratch { stage: s, members } = scratch;
        for start in (0..n).step_by(SUB_BATCH) {
            let m = SUB_BATCH.min(n - start);
            let chunk = &windows[start * WINDOW_VALUES..(start + m) * WINDOW_VALUES];
            members.clear();
            members.extend(0..m);
            self.stage_into(&model.root, &self.names[0], chunk, members, s);
            for b in 0..m {
                let at = (start + b) * r;
                for (o, v) in out.root_probabilities[at..at + r]
                    .iter_mut()
                    .zip(&s.maps[b * r..])
                {
                    *o = *v as f32;
                }
                for (o, v) in out.root_logits[at..at + r]
                    .iter_mut()
                    .zip(&s.logits[b * r..])
                {
                    *o = *v as f32;
                }
                out.leaf_ran[start + b] = NO_LEAF;
            }
            if model.leaves.is_empty() {
                continue;
            }
            for (leaf, stage) in model.leaves.iter().enumerate() {
                members.clear();
                members.extend(
                    (0..m).filter(|&b| {
                        route(&out.root_probabilities[(start + b) * r..][..r]) == leaf
                    }),
                );
                if members.is_empty() {
                    continue;
                }
                // This leaf's classes; the currency's entries past them are 0.
                let classes = self.stage_into(stage, &self.names[1 + leaf], chunk, members, s);
                for (k, &b) in members.iter().enumerate() {
                    let at = (start + b) * l;
                    let (p, logits) = (
                        &mut out.leaf_probabilities[at..at + l],
                        &mut out.leaf_logits[at..at + l],
                    );
                    p.fill(0.0);
                    logits.fill(0.0);
                    for (o, v) in p.iter_mut().zip(&s.maps[k * classes..][..classes]) {
                        *o = *v as f32;
                    }
                    for (o, v) in logits.iter_mut().zip(&s.logits[k * classes..][..classes]) {
                        *o = *v as f32;
                    }
                    out.leaf_ran[start + b] = leaf as u32;
                }
            }
        }
    }
}

impl Backend for ReferenceBackend {
    fn describe(&self) -> String {
        format!("reference (f64 accumulation, {} threads)", self.threads)
    }

    fn output_shape(&self) -> OutputShape {
        self.shape
    }

    fn run(&self, windows: &[f32], out: BatchOutputsMut<'_>) -> Result<()> {
        let n = out.check(&self.shape, windows)?;
        if n == 0 {
            return Ok(());
        }
        let mut scratch = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        let per_thread = n.div_ceil(self.threads).max(1);
        if per_thread >= n {
            self.run_serial(windows, out, &mut scratch[0]);
            return Ok(());
        }
        std::thread::scope(|scope| {
            let mut rest = out;
            let mut parts = windows
                .chunks(per_thread * WINDOW_VALUES)
                .zip(scratch.iter_mut());
            // The first part runs on this thread; the others on threads of their own.
            let (first_windows, first_scratch) = parts.next().expect("at least one window");
            let (first_out, tail) = rest.split_at(per_thread, &self.shape);
            rest = tail;
            let handles: Vec<_> = parts
                .map(|(part, scratch)| {
                    let count = part.len() / WINDOW_VALUES;
                    let (mine, tail) = std::mem::take(&mut rest).split_at(count, &self.shape);
                    rest = tail;
                    scope.spawn(move || self.run_serial(part, mine, scratch))
                })
                .collect();
            self.run_serial(first_windows, first_out, first_scratch);
            for h in handles {
                h.join().expect("a reference thread panicked");
            }
        });
        Ok(())
    }
}

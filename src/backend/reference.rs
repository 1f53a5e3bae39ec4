//! The reference backend: plain loops that follow the layer definitions
//! literally, accumulating in f64. It is the oracle the GPU and native CPU
//! backends are tested against; nothing picks it unless asked
//! (`--backend reference`).

use std::sync::Arc;

use crate::core::localization::Half;
use crate::core::model::{
    recurrent_tensor_names, same_pool_padding, Activation, Layer, MapShape, RecurrentCell, Stage,
    BATCH_NORM_TENSORS,
};
use crate::core::weights::ModelWeights;
use crate::core::window::Window;
use crate::error::Result;

use super::{Backend, StageOutputs};

/// Per-layer reference operations on one feature map, channel-major
/// (`data[(c * height + y) * width + x]`).
pub mod ops {
    use super::*;

    /// 2-D convolution, square kernel, stride 1, symmetric zero padding.
    /// `weight` is PyTorch's `[out, in, k, k]`.
    ///
    /// Written as the definition: each output is the bias plus the dot product
    /// of the filter `weight[co]` with the input patch under it, gathered in the
    /// filter's (ci, ky, kx) order, zero where the patch leaves the input.
    pub fn conv2d(
        input: &[f64],
        shape: MapShape,
        weight: &[f32],
        bias: &[f32],
        out_channels: usize,
        kernel: usize,
        padding: usize,
    ) -> (Vec<f64>, MapShape) {
        let out_shape = MapShape {
            channels: out_channels,
            height: shape.height + 2 * padding + 1 - kernel,
            width: shape.width + 2 * padding + 1 - kernel,
        };
        let taps = shape.channels * kernel * kernel;
        let mut patch = vec![0.0f64; taps];
        let mut out = vec![0.0f64; out_shape.len()];
        let plane = out_shape.height * out_shape.width;
        for y in 0..out_shape.height {
            for x in 0..out_shape.width {
                for ci in 0..shape.channels {
                    for ky in 0..kernel {
                        for kx in 0..kernel {
                            let sy = (y + ky) as isize - padding as isize;
                            let sx = (x + kx) as isize - padding as isize;
                            let inside = sy >= 0
                                && sx >= 0
                                && (sy as usize) < shape.height
                                && (sx as usize) < shape.width;
                            patch[(ci * kernel + ky) * kernel + kx] = if inside {
                                input[(ci * shape.height + sy as usize) * shape.width + sx as usize]
                            } else {
                                0.0
                            };
                        }
                    }
                }
                for co in 0..out_channels {
                    out[co * plane + y * out_shape.width + x] =
                        bias[co] as f64 + dot(&weight[co * taps..][..taps], &patch);
                }
            }
        }
        (out, out_shape)
    }

    /// Batch normalization in eval mode: `(x - mean) / sqrt(var + eps) * gamma + beta`.
    #[allow(clippy::too_many_arguments)]
    pub fn batch_norm(
        data: &mut [f64],
        shape: MapShape,
        gamma: &[f32],
        beta: &[f32],
        mean: &[f32],
        var: &[f32],
        eps: f64,
    ) {
        let plane = shape.height * shape.width;
        for c in 0..shape.channels {
            let scale = gamma[c] as f64 / (var[c] as f64 + eps).sqrt();
            for v in &mut data[c * plane..(c + 1) * plane] {
                *v = (*v - mean[c] as f64) * scale + beta[c] as f64;
            }
        }
    }

    /// ReLU in place.
    pub fn relu(data: &mut [f64]) {
        for v in data {
            *v = v.max(0.0);
        }
    }

    /// Max pooling with TensorFlow 'same' padding; padded cells never win.
    pub fn max_pool_same(
        input: &[f64],
        shape: MapShape,
        size: usize,
        stride: usize,
    ) -> (Vec<f64>, MapShape) {
        let (pad_y, _) = same_pool_padding(shape.height, size, stride);
        let (pad_x, _) = same_pool_padding(shape.width, size, stride);
        let out_shape = MapShape {
            channels: shape.channels,
            height: shape.height.div_ceil(stride),
            width: shape.width.div_ceil(stride),
        };
        let mut out = Vec::with_capacity(out_shape.len());
        for c in 0..shape.channels {
            for oy in 0..out_shape.height {
                for ox in 0..out_shape.width {
                    let mut best = f64::NEG_INFINITY;
                    for ky in 0..size {
                        for kx in 0..size {
                            let y = (oy * stride + ky) as isize - pad_y as isize;
                            let x = (ox * stride + kx) as isize - pad_x as isize;
                            if y >= 0
                                && x >= 0
                                && (y as usize) < shape.height
                                && (x as usize) < shape.width
                            {
                                best = best.max(
                                    input[(c * shape.height + y as usize) * shape.width
                                        + x as usize],
                                );
                            }
                        }
                    }
                    out.push(best);
                }
            }
        }
        (out, out_shape)
    }

    /// Dense layer over a batch: `inputs` is `[batch][in_features]` flat,
    /// `weight` PyTorch's `[out, in]`. Returns `[batch][out_features]` flat.
    pub fn dense(inputs: &[f64], in_features: usize, weight: &[f32], bias: &[f32]) -> Vec<f64> {
        let out_features = bias.len();
        let batch = inputs.len() / in_features;
        let mut out = vec![0.0f64; batch * out_features];
        // Row-outer so each weight row is read from memory once per batch.
        for (o, row) in weight.chunks_exact(in_features).enumerate() {
            for b in 0..batch {
                let x = &inputs[b * in_features..(b + 1) * in_features];
                out[b * out_features + o] = bias[o] as f64 + dot(row, x);
            }
        }
        out
    }

    /// Dot product in f64 with eight independent partial sums (summed in a fixed
    /// order), so the adds pipeline instead of waiting on one another.
    pub fn dot(w: &[f32], x: &[f64]) -> f64 {
        let mut lanes = [0.0f64; 8];
        let (wc, xc) = (w.chunks_exact(8), x.chunks_exact(8));
        let (wr, xr) = (wc.remainder(), xc.remainder());
        for (w8, x8) in wc.zip(xc) {
            for i in 0..8 {
                lanes[i] += w8[i] as f64 * x8[i];
            }
        }
        let tail: f64 = wr.iter().zip(xr).map(|(a, b)| *a as f64 * b).sum();
        lanes.iter().sum::<f64>() + tail
    }

    /// The stacked weights of one direction of a recurrent layer, PyTorch
    /// layout: `w_ih` `[gates·hidden, input]`, `w_hh` `[gates·hidden, hidden]`,
    /// gate blocks in the cell's order (LSTM i, f, g, o; GRU r, z, n).
    #[derive(Clone, Copy)]
    pub struct RecurrentWeights<'a> {
        /// Input-to-gate weights, `[gates · hidden][input]`.
        pub w_ih: &'a [f32],
        /// Hidden-to-gate weights, `[gates · hidden][hidden]`.
        pub w_hh: &'a [f32],
        /// Input-side gate biases.
        pub b_ih: &'a [f32],
        /// Hidden-side gate biases.
        pub b_hh: &'a [f32],
    }

    /// Runs one direction of a recurrent layer over `sequence` (`[step][input]`
    /// flat) from a zero state and returns the last hidden state: after the
    /// last step, or with `reverse` after step 0.
    pub fn recurrent(
        sequence: &[f64],
        input_size: usize,
        cell: RecurrentCell,
        hidden: usize,
        w: RecurrentWeights<'_>,
        reverse: bool,
    ) -> Vec<f64> {
        let rows = cell.gates() * hidden;
        let steps = sequence.len() / input_size;
        let mut h = vec![0.0f64; hidden];
        let mut c = vec![0.0f64; hidden];
        let mut pre_x = vec![0.0f64; rows];
        let mut pre_h = vec![0.0f64; rows];
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        for s in 0..steps {
            let t = if reverse { steps - 1 - s } else { s };
            let x = &sequence[t * input_size..(t + 1) * input_size];
            for r in 0..rows {
                pre_x[r] = w.b_ih[r] as f64 + dot(&w.w_ih[r * input_size..][..input_size], x);
                pre_h[r] = w.b_hh[r] as f64 + dot(&w.w_hh[r * hidden..][..hidden], &h);
            }
            let gate = |k: usize, j: usize| pre_x[k * hidden + j] + pre_h[k * hidden + j];
            for j in 0..hidden {
                match cell {
                    RecurrentCell::Lstm => {
                        let (i, f) = (sig(gate(0, j)), sig(gate(1, j)));
                        let (g, o) = (gate(2, j).tanh(), sig(gate(3, j)));
                        c[j] = f * c[j] + i * g;
                        h[j] = o * c[j].tanh();
                    }
                    RecurrentCell::Gru => {
                        let (r, z) = (sig(gate(0, j)), sig(gate(1, j)));
                        let n = (pre_x[2 * hidden + j] + r * pre_h[2 * hidden + j]).tanh();
                        h[j] = (1.0 - z) * n + z * h[j];
                    }
                }
            }
        }
        h
    }

    /// The logistic sigmoid in place.
    pub fn sigmoid(data: &mut [f64]) {
        for v in data {
            *v = 1.0 / (1.0 + (-*v).exp());
        }
    }

    /// Softmax over each consecutive group of `classes` values.
    pub fn softmax(data: &mut [f64], classes: usize) {
        for row in data.chunks_exact_mut(classes) {
            let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let mut sum = 0.0;
            for v in row.iter_mut() {
                *v = (*v - max).exp();
                sum += *v;
            }
            for v in row.iter_mut() {
                *v /= sum;
            }
        }
    }

    /// `activation` in place over rows of `classes` values.
    pub fn activate(data: &mut [f64], activation: Activation, classes: usize) {
        match activation {
            Activation::Identity => {}
            Activation::Relu => relu(data),
            Activation::Sigmoid => sigmoid(data),
            Activation::Softmax => softmax(data, classes),
        }
    }
}

/// Windows per thread per pass: bounds the f64 feature maps held at once
/// (~0.3 MB per window after conv2) while letting each dense weight row serve
/// many windows.
const SUB_BATCH: usize = 32;

/// The reference backend.
pub struct ReferenceBackend {
    weights: Arc<ModelWeights>,
    threads: usize,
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
        ReferenceBackend { weights, threads }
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
        let w = &self.weights;
        let tensor = |layer: &str, t: &str| &w.tensor(&format!("{}.{layer}.{t}", stage.name)).data;
        let eps = w.metadata.bn_eps;
        // Feature maps per window until flatten, then one flat batch matrix.
        let mut maps: Vec<Vec<f64>> = windows
            .iter()
            .map(|w| w.values().iter().map(|v| *v as f64).collect())
            .collect();
        let mut shape = stage.input;
        let mut flat: Option<(Vec<f64>, usize)> = None;
        let mut logits = Vec::new();
        for layer in &stage.layers {
            match layer {
                Layer::Conv2d(c) => {
                    let (weight, bias) = (tensor(&c.name, "weight"), tensor(&c.name, "bias"));
                    let mut next_shape = shape;
                    for m in maps.iter_mut() {
                        let (out, s) = ops::conv2d(
                            m,
                            shape,
                            weight,
                            bias,
                            c.out_channels,
                            c.kernel,
                            c.padding,
                        );
                        *m = out;
                        next_shape = s;
                    }
                    shape = next_shape;
                }
                Layer::BatchNorm(bn) => {
                    let [gamma, beta, mean, var] = BATCH_NORM_TENSORS.map(|t| tensor(&bn.name, t));
                    for m in maps.iter_mut() {
                        ops::batch_norm(m, shape, gamma, beta, mean, var, eps);
                    }
                }
                Layer::Relu => match &mut flat {
                    Some((x, _)) => ops::relu(x),
                    None => maps.iter_mut().for_each(|m| ops::relu(m)),
                },
                Layer::MaxPool(pool) => {
                    let mut next_shape = shape;
                    for m in maps.iter_mut() {
                        let (out, s) = ops::max_pool_same(m, shape, pool.size, pool.stride);
                        *m = out;
                        next_shape = s;
                    }
                    shape = next_shape;
                }
                Layer::Dropout { .. } => {}
                Layer::Recurrent(r) => {
                    let (name, cell, input_size, hidden) =
                        (&r.name, &r.cell, &r.input_size, &r.hidden);
                    // Looked up once per batch, not per window.
                    let directions: Vec<(bool, ops::RecurrentWeights)> = r
                        .directions()
                        .iter()
                        .map(|&reverse| {
                            let [w_ih, w_hh, b_ih, b_hh] =
                                recurrent_tensor_names(reverse).map(|t| tensor(name, &t));
                            let weights = ops::RecurrentWeights {
                                w_ih,
                                w_hh,
                                b_ih,
                                b_hh,
                            };
                            (reverse, weights)
                        })
                        .collect();
                    let mut out = Vec::with_capacity(maps.len() * hidden * directions.len());
                    for m in &maps {
                        for &(reverse, weights) in &directions {
                            out.extend(ops::recurrent(
                                m,
                                *input_size,
                                *cell,
                                *hidden,
                                weights,
                                reverse,
                            ));
                        }
                    }
                    maps.clear();
                    flat = Some((out, hidden * directions.len()));
                }
                Layer::Flatten => {
                    // Maps are already channel-major: flattening is concatenation.
                    let features = shape.len();
                    flat = Some((std::mem::take(&mut maps).concat(), features));
                }
                Layer::Dense(d) => {
                    let (x, features) = flat.as_mut().expect("dense follows flatten (validated)");
                    debug_assert_eq!(*features, d.in_features);
                    let mut y = ops::dense(
                        x,
                        d.in_features,
                        tensor(&d.name, "weight"),
                        tensor(&d.name, "bias"),
                    );
                    if matches!(d.activation, Activation::Sigmoid | Activation::Softmax) {
                        logits = y.clone();
                    }
                    ops::activate(&mut y, d.activation, d.out_features);
                    *x = y;
                    *features = d.out_features;
                }
            }
        }
        let probabilities = flat.expect("stage ends in a dense layer (validated)").0;
        (probabilities, logits)
    }

    /// Both stages for one contiguous run of windows, in sub-batches.
    fn infer_serial(&self, windows: &[Window]) -> Vec<StageOutputs> {
        let model = &self.weights.model;
        let mut results = Vec::with_capacity(windows.len());
        for chunk in windows.chunks(SUB_BATCH) {
            let refs: Vec<&Window> = chunk.iter().collect();
            let root_len = model.root.output_len();
            let to_f32 = |v: &[f64]| v.iter().map(|v| *v as f32).collect::<Vec<f32>>();
            let (root, root_logits) = self.run_stage_with_logits(&model.root, &refs);
            let mut outputs: Vec<StageOutputs> = root
                .chunks_exact(root_len)
                .zip(root_logits.chunks_exact(root_len))
                .map(|(p, logits)| StageOutputs {
                    root: to_f32(p),
                    root_logits: to_f32(logits),
                    leaf: None,
                    leaf_logits: None,
                })
                .collect();
            if !model.leaves.is_empty() {
                for half in [Half::Upper, Half::Lower] {
                    let leaf = &model.leaves[half.leaf_index()];
                    let members: Vec<usize> = (0..chunk.len())
                        .filter(|&i| Half::from_p_upper(outputs[i].root[0]) == half)
                        .collect();
                    if members.is_empty() {
                        continue;
                    }
                    let subset: Vec<&Window> = members.iter().map(|&i| &chunk[i]).collect();
                    let (probs, logits) = self.run_stage_with_logits(leaf, &subset);
                    let len = leaf.output_len();
                    for ((&i, p), logits) in members
                        .iter()
                        .zip(probs.chunks_exact(len))
                        .zip(logits.chunks_exact(len))
                    {
                        outputs[i].leaf = Some((half.leaf_index(), to_f32(p)));
                        outputs[i].leaf_logits = Some(to_f32(logits));
                    }
                }
            }
            results.extend(outputs);
        }
        results
    }
}

impl Backend for ReferenceBackend {
    fn describe(&self) -> String {
        format!("reference (f64 accumulation, {} threads)", self.threads)
    }

    fn infer(&self, windows: &[Window]) -> Result<Vec<StageOutputs>> {
        if windows.is_empty() {
            return Ok(Vec::new());
        }
        let per_thread = windows.len().div_ceil(self.threads).max(1);
        let parts: Vec<Vec<StageOutputs>> = std::thread::scope(|scope| {
            let handles: Vec<_> = windows
                .chunks(per_thread)
                .map(|part| scope.spawn(move || self.infer_serial(part)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("CPU inference thread panicked"))
                .collect()
        });
        Ok(parts.concat())
    }
}

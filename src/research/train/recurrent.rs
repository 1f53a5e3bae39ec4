//! LSTM and GRU layers, one or both directions, trained by backpropagation
//! through time, with the engine's equations (`reference::ops::recurrent`)
//! and PyTorch's tensors, layouts and gate orders.
//!
//! Where the time goes: the matrices are tiny (30 hidden units, 120 or 90
//! gate rows) and the 400 steps sequential, so per-step overhead, not
//! arithmetic, sets the pace. The work is arranged to leave nothing per step
//! but the recurrence itself:
//! - forward, per direction and group of up to 6 windows (one register
//!   tile row each): a step's gate sums from one tile call per panel of 64
//!   gate rows on the row `[x_t | h]`, then the cell in loops over whole
//!   vectors of hidden units (polynomial sigmoid and tanh; `cell`, `steps`);
//! - backward, per direction and group: the gate gradients step by step,
//!   with one tile call per step for `dh = dA · W_hh`, stored for all steps;
//! - the weight and bias gradients afterwards as GEMMs over all windows and
//!   steps (`grads`), each output tile summed in window order, so no
//!   gradient depends on how the pieces were spread over threads.
//!
//! The internal layouts (four gate blocks padded to whole vectors) are
//! `layout`'s; only the parameters and their gradients are in PyTorch's.

mod cell;
mod grads;
mod layout;
#[cfg(test)]
mod reference;
mod steps;
#[cfg(test)]
mod tests;

use std::collections::BTreeMap;

use rayon::prelude::*;

use super::layer::{Param, Pass, TrainLayer};
use crate::backend::cpu::kernels::Kernels;
use crate::core::model::{recurrent_tensor_names, Recurrent, WINDOW_SAMPLES};
use crate::core::weights::Tensor;
use crate::error::{Error, Result};
use layout::{Dims, Packed};
use steps::{BackwardPiece, ForwardPiece, GROUP};

/// A recurrent layer over a window's 400 steps of 6 axes; gives the last
/// hidden state of each direction, forward first.
pub struct RecurrentLayer {
    /// The tensor-name prefix (`rnn`).
    name: String,
    dims: Dims,
    /// Per direction, forward first: whether it runs backward in time.
    reverse: Vec<bool>,
    /// Per direction: `weight_ih`, `weight_hh`, `bias_ih`, `bias_hh`, in
    /// PyTorch's layouts.
    params: Vec<Param>,
    /// Per direction: the weights in the tile's layouts.
    packed: Vec<Packed>,
    /// What the last training forward pass kept, for the backward pass.
    kept: Kept,
}

/// What a training forward pass keeps for its backward pass; the buffers
/// stay allocated from one training step to the next.
#[derive(Default)]
struct Kept {
    /// Windows of the training forward pass these hold, 0 after evaluation.
    batch: usize,
    /// The input transposed, `[window][input][time]`.
    inputs: Vec<f32>,
    /// Per direction: the cell's values, per group of windows `[time][window][kept]`.
    cells: Vec<Vec<f32>>,
    /// Per direction: the hidden state before each time, `[window][hidden][time]`.
    before: Vec<Vec<f32>>,
    /// Per direction: the gate sums' gradients, `[window][panel][time][PANEL]`.
    grads: Vec<Vec<f32>>,
}

/// How a batch is split into groups of windows (each group one piece per
/// direction): as few groups of at most [`GROUP`] as the batch needs, an
/// even number where there are several (so that two threads share them
/// evenly), sizes as equal as possible. The batch size alone fixes them, and
/// no window's values depend on its group (each is its own tile row).
fn group_sizes(batch: usize) -> Vec<usize> {
    let mut groups = batch.div_ceil(GROUP);
    if groups > 1 && groups % 2 == 1 {
        groups += 1;
    }
    let groups = groups.min(batch);
    (0..groups)
        .map(|g| batch / groups + usize::from(g < batch % groups))
        .collect()
}

/// `s` cut into consecutive pieces of `sizes[i] · stride` values.
fn split_mut<'a>(mut s: &'a mut [f32], sizes: &[usize], stride: usize) -> Vec<&'a mut [f32]> {
    sizes
        .iter()
        .map(|&n| {
            let (piece, rest) = std::mem::take(&mut s).split_at_mut(n * stride);
            s = rest;
            piece
        })
        .collect()
}

/// `s` cut as [`split_mut`] does.
fn split<'a>(mut s: &'a [f32], sizes: &[usize], stride: usize) -> Vec<&'a [f32]> {
    sizes
        .iter()
        .map(|&n| {
            let (piece, rest) = s.split_at(n * stride);
            s = rest;
            piece
        })
        .collect()
}

/// Resizes `v` to `len` values (contents unspecified: every pass
/// overwrites what it reads).
fn sized(v: &mut Vec<f32>, len: usize) {
    v.resize(len, 0.0);
}

impl RecurrentLayer {
    /// `spec` with the stage's tensors (`{name}.weight_ih_l0` … in
    /// PyTorch's layout and gate order).
    pub fn new(spec: &Recurrent, tensors: &BTreeMap<String, Tensor>) -> Result<Self> {
        Self::with_steps(spec, tensors, WINDOW_SAMPLES)
    }

    /// [`RecurrentLayer::new`] over windows of `steps` steps.
    fn with_steps(
        spec: &Recurrent,
        tensors: &BTreeMap<String, Tensor>,
        steps: usize,
    ) -> Result<Self> {
        if spec.input_size == 0 || spec.hidden == 0 || steps == 0 {
            return Err(Error::InvalidArgument(format!(
                "recurrent layer {}: {} inputs, {} hidden units and {steps} steps: none may be 0",
                spec.name, spec.input_size, spec.hidden
            )));
        }
        let dims = Dims::new(spec.cell, steps, spec.input_size, spec.hidden);
        let rows = dims.gate_rows();
        let mut params = Vec::new();
        for &reverse in spec.directions() {
            let shapes = [
                vec![rows, spec.input_size],
                vec![rows, spec.hidden],
                vec![rows],
                vec![rows],
            ];
            for (tensor, shape) in recurrent_tensor_names(reverse).iter().zip(shapes) {
                let name = format!("{}.{tensor}", spec.name);
                let t = tensors.get(&name).ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "recurrent layer {}: no tensor {name} (expected shape {shape:?})",
                        spec.name
                    ))
                })?;
                if t.shape != shape || t.data.len() != shape.iter().product::<usize>() {
                    return Err(Error::InvalidArgument(format!(
                        "recurrent layer {}: tensor {name} has shape {:?} ({} values), expected {shape:?}",
                        spec.name,
                        t.shape,
                        t.data.len()
                    )));
                }
                params.push(Param::new(t.data.clone()));
            }
        }
        let directions = spec.directions().len();
        Ok(RecurrentLayer {
            name: spec.name.clone(),
            dims,
            reverse: spec.directions().to_vec(),
            params,
            packed: (0..directions).map(|_| Packed::default()).collect(),
            kept: Kept::default(),
        })
    }

    /// The parameters of direction `d`: `w_ih`, `w_hh`, `b_ih`, `b_hh`.
    fn direction_params(&self, d: usize) -> [&Param; 4] {
        let p = &self.params[4 * d..4 * d + 4];
        [&p[0], &p[1], &p[2], &p[3]]
    }

    fn pack(&mut self) {
        for (p, packed) in self.params.chunks_exact(4).zip(&mut self.packed) {
            packed.fill(
                &self.dims,
                &p[0].value,
                &p[1].value,
                &p[2].value,
                &p[3].value,
            );
        }
    }
}

impl TrainLayer for RecurrentLayer {
    fn input_len(&self) -> usize {
        self.dims.steps * self.dims.input
    }

    fn output_len(&self) -> usize {
        self.dims.hidden * self.reverse.len()
    }

    fn forward(&mut self, pass: &mut Pass<'_>, input: &[f32], batch: usize, output: &mut Vec<f32>) {
        let window_len = self.input_len();
        assert_eq!(
            input.len(),
            batch * window_len,
            "recurrent input: batch × steps × inputs"
        );
        self.pack();
        let d = self.dims;
        let (hd, steps) = (d.hidden, d.steps);
        let training = pass.training.is_some();
        let width = self.output_len();
        let kept = &mut self.kept;
        kept.batch = 0;
        let directions = self.reverse.len();
        if training {
            sized(&mut kept.inputs, batch * window_len);
            for (w, window) in input.chunks_exact(window_len).enumerate() {
                let dst = &mut kept.inputs[w * window_len..(w + 1) * window_len];
                for (t, x) in window.chunks_exact(d.input).enumerate() {
                    for (i, &v) in x.iter().enumerate() {
                        dst[i * steps + t] = v;
                    }
                }
            }
            for list in [&mut kept.cells, &mut kept.before, &mut kept.grads] {
                list.resize_with(directions, Vec::new);
            }
            for dir in 0..directions {
                sized(&mut kept.cells[dir], batch * steps * d.kept());
                sized(&mut kept.before[dir], batch * hd * steps);
            }
        }
        // One piece per direction and group of windows: shapes alone fix them.
        let mut pieces = Vec::new();
        let sizes = group_sizes(batch);
        let groups = split(input, &sizes, window_len);
        let mut stores = kept.cells.iter_mut().zip(kept.before.iter_mut());
        for (&reverse, packed) in self.reverse.iter().zip(&self.packed) {
            let keeps: Vec<Option<(&mut [f32], &mut [f32])>> = match stores.next() {
                Some((cells, before)) if training => split_mut(cells, &sizes, steps * d.kept())
                    .into_iter()
                    .zip(split_mut(before, &sizes, hd * steps))
                    .map(Some)
                    .collect(),
                _ => sizes.iter().map(|_| None).collect(),
            };
            for (&windows, keep) in groups.iter().zip(keeps) {
                pieces.push(ForwardPiece {
                    dims: d,
                    packed,
                    reverse,
                    windows,
                    count: windows.len() / window_len,
                    keep,
                });
            }
        }
        let kernels = pass.kernels;
        let lasts: Vec<Vec<f32>> = pieces
            .into_par_iter()
            .map(|piece| steps::forward(kernels, piece))
            .collect();
        output.clear();
        output.resize(batch * width, 0.0);
        let starts: Vec<usize> = sizes
            .iter()
            .scan(0, |at, &n| Some(std::mem::replace(at, *at + n)))
            .collect();
        for (i, last) in lasts.iter().enumerate() {
            let (dir, group) = (i / sizes.len(), i % sizes.len());
            for (r, h) in last.chunks_exact(hd).enumerate() {
                let w = starts[group] + r;
                output[w * width + dir * hd..][..hd].copy_from_slice(h);
            }
        }
        if training {
            kept.batch = batch;
        }
    }

    fn backward(
        &mut self,
        kernels: Kernels,
        d_output: &[f32],
        batch: usize,
        d_input: Option<&mut Vec<f32>>,
    ) {
        assert!(
            self.kept.batch == batch && batch > 0,
            "recurrent backward needs a training forward pass over the same batch"
        );
        let width = self.output_len();
        assert_eq!(
            d_output.len(),
            batch * width,
            "recurrent d_output: batch × output_len"
        );
        let d = self.dims;
        let (hd, steps) = (d.hidden, d.steps);
        let kept = &mut self.kept;
        let window_grads = d.gate_grad_len();
        let sizes = group_sizes(batch);
        let mut pieces = Vec::new();
        let per_direction = kept.cells.iter().zip(kept.grads.iter_mut());
        for (dir, ((&reverse, packed), (cells, grads))) in self
            .reverse
            .iter()
            .zip(&self.packed)
            .zip(per_direction)
            .enumerate()
        {
            sized(grads, batch * window_grads);
            let cells = split(cells, &sizes, steps * d.kept());
            let mut first = 0;
            for (cells, grads) in cells
                .into_iter()
                .zip(split_mut(grads, &sizes, window_grads))
            {
                let count = grads.len() / window_grads;
                let mut d_last = Vec::with_capacity(count * hd);
                let windows = first..first + count;
                first += count;
                for w in windows {
                    d_last.extend_from_slice(&d_output[w * width + dir * hd..][..hd]);
                }
                pieces.push(BackwardPiece {
                    dims: d,
                    packed,
                    reverse,
                    count,
                    d_last,
                    kept: cells,
                    grads,
                });
            }
        }
        pieces
            .into_par_iter()
            .for_each(|piece| steps::backward(kernels, piece));
        let kept = &self.kept;
        let sources: Vec<grads::Sources<'_>> = (0..self.reverse.len())
            .map(|dir| grads::Sources {
                inputs: &kept.inputs,
                before: &kept.before[dir],
                grads: &kept.grads[dir],
            })
            .collect();
        let gradients = grads::weight_gradients(kernels, &d, batch, &sources);
        for (param, grad) in self.params.iter_mut().zip(gradients) {
            param.grad = grad;
        }
        if let Some(d_input) = d_input {
            let packed: Vec<&Packed> = self.packed.iter().collect();
            grads::input_gradient(&d, batch, &sources, &packed, d_input);
        }
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        self.params.iter_mut().collect()
    }

    fn tensors(&self) -> BTreeMap<String, Tensor> {
        let d = &self.dims;
        let mut out = BTreeMap::new();
        for (dir, &reverse) in self.reverse.iter().enumerate() {
            let shapes = [
                vec![d.gate_rows(), d.input],
                vec![d.gate_rows(), d.hidden],
                vec![d.gate_rows()],
                vec![d.gate_rows()],
            ];
            let names = recurrent_tensor_names(reverse);
            for ((tensor, shape), param) in names.iter().zip(shapes).zip(self.direction_params(dir))
            {
                out.insert(
                    format!("{}.{tensor}", self.name),
                    Tensor {
                        shape,
                        data: param.value.clone(),
                    },
                );
            }
        }
        out
    }
}

//! The recurrent layer's weight, bias and input gradients from the gate
//! gradients of every window and step, as GEMMs on the register tile:
//! `dW_hhᵀ = Σ h_beforeᵀ · dA_h`, `dW_ihᵀ = Σ xᵀ · dA_x`, `db = Σ dA`.
//! Each output tile is one piece summing the windows in order, so the
//! result does not depend on the thread pool.

use rayon::prelude::*;

use super::cell::Dims;
use super::cell::Packed;
use crate::backend::cpu::kernels::{Kernels, MAX_TILE_ROWS, PANEL};
use crate::core::model::RecurrentCell;

/// One direction's inputs to the gradients.
pub(super) struct Sources<'a> {
    /// The windows transposed, `[window][input][time]`.
    pub inputs: &'a [f32],
    /// The hidden state before each time, `[window][hidden][time]`.
    pub before: &'a [f32],
    /// The hidden side's gate gradients, `[window][panel][time][PANEL]`.
    pub grad_h: &'a [f32],
    /// The input side's, in the same layout (LSTM: the same as `grad_h`).
    pub grad_x: &'a [f32],
}

/// What a row of one output tile is the sum over.
#[derive(Clone, Copy)]
enum Rows {
    /// Hidden units `first..first + count` (for `dW_hh`).
    Before,
    /// Inputs (for `dW_ih`).
    Inputs,
    /// One row of ones (for a bias).
    Ones,
}

/// One output tile: `count` rows from `first`, the gate rows of `panel`.
#[derive(Clone, Copy)]
struct Job {
    direction: usize,
    rows: Rows,
    first: usize,
    count: usize,
    panel: usize,
    /// Against the input side's gate gradients (else the hidden side's).
    input_side: bool,
}

/// Every parameter's gradient, per direction `weight_ih`, `weight_hh`,
/// `bias_ih`, `bias_hh`, in PyTorch's layouts.
pub(super) fn weight_gradients(
    kernels: Kernels,
    d: &Dims,
    batch: usize,
    sources: &[Sources<'_>],
) -> Vec<Vec<f32>> {
    let lstm = d.cell == RecurrentCell::Lstm;
    let mut jobs = Vec::new();
    for direction in 0..sources.len() {
        for panel in 0..d.panels {
            let mut add = |rows, total: usize, input_side| {
                for first in (0..total).step_by(MAX_TILE_ROWS) {
                    let count = MAX_TILE_ROWS.min(total - first);
                    jobs.push(Job {
                        direction,
                        rows,
                        first,
                        count,
                        panel,
                        input_side,
                    });
                }
            };
            add(Rows::Inputs, d.input, true);
            add(Rows::Before, d.hidden, false);
            add(Rows::Ones, 1, false);
            if !lstm {
                add(Rows::Ones, 1, true);
            }
        }
    }
    let steps = d.steps;
    let ones = vec![1.0f32; steps];
    let window_grads = d.gate_grad_len();
    let tiles: Vec<Vec<[f32; PANEL]>> = jobs
        .par_iter()
        .map(|job| {
            let src = &sources[job.direction];
            let grads = if job.input_side {
                src.grad_x
            } else {
                src.grad_h
            };
            let mut acc = vec![[0.0f32; PANEL]; job.count];
            for w in 0..batch {
                let mut a: [&[f32]; MAX_TILE_ROWS] = [&[]; MAX_TILE_ROWS];
                for (r, row) in a.iter_mut().take(job.count).enumerate() {
                    let k = job.first + r;
                    *row = match job.rows {
                        Rows::Before => &src.before[(w * d.hidden + k) * steps..][..steps],
                        Rows::Inputs => &src.inputs[(w * d.input + k) * steps..][..steps],
                        Rows::Ones => &ones,
                    };
                }
                let block = &grads[w * window_grads + job.panel * steps * PANEL..][..steps * PANEL];
                kernels.tile_rows(&a[..job.count], block, &mut acc);
            }
            acc
        })
        .collect();
    let mut out = Vec::new();
    for _ in sources {
        out.push(vec![0.0f32; d.rows * d.input]);
        out.push(vec![0.0f32; d.rows * d.hidden]);
        out.push(vec![0.0f32; d.rows]);
        out.push(vec![0.0f32; d.rows]);
    }
    for (job, acc) in jobs.iter().zip(&tiles) {
        let gates = job.panel * PANEL..((job.panel + 1) * PANEL).min(d.rows);
        let base = 4 * job.direction;
        for (r, tile) in acc.iter().enumerate() {
            let k = job.first + r;
            for (j, g) in gates.clone().enumerate() {
                let v = tile[j];
                match (job.rows, job.input_side) {
                    (Rows::Inputs, _) => out[base][g * d.input + k] = v,
                    (Rows::Before, _) => out[base + 1][g * d.hidden + k] = v,
                    (Rows::Ones, true) => out[base + 2][g] = v,
                    (Rows::Ones, false) => {
                        out[base + 3][g] = v;
                        if lstm {
                            // Both biases add to the same sum.
                            out[base + 2][g] = v;
                        }
                    }
                }
            }
        }
    }
    out
}

/// d(loss)/d(input), `batch × steps × input`: `Σ_directions dA_x · W_ih`
/// per window and step, directions in order.
pub(super) fn input_gradient(
    d: &Dims,
    batch: usize,
    sources: &[Sources<'_>],
    packed: &[&Packed],
    d_input: &mut Vec<f32>,
) {
    let (steps, input) = (d.steps, d.input);
    let window_grads = d.gate_grad_len();
    d_input.clear();
    d_input.resize(batch * steps * input, 0.0);
    d_input
        .par_chunks_mut(steps * input)
        .enumerate()
        .for_each(|(w, dx)| {
            for (src, pk) in sources.iter().zip(packed) {
                let grads = &src.grad_x[w * window_grads..(w + 1) * window_grads];
                for (t, dx_t) in dx.chunks_exact_mut(input).enumerate() {
                    for (i, v) in dx_t.iter_mut().enumerate() {
                        // 16 partial sums in a fixed order: vectorizable, deterministic.
                        let mut lanes = [0.0f32; 16];
                        for p in 0..d.panels {
                            let a = &grads[(p * steps + t) * PANEL..][..PANEL];
                            let b = &pk.w_x[(p * input + i) * PANEL..][..PANEL];
                            for (ac, bc) in a.chunks_exact(16).zip(b.chunks_exact(16)) {
                                for l in 0..16 {
                                    lanes[l] += ac[l] * bc[l];
                                }
                            }
                        }
                        *v += lanes.iter().sum::<f32>();
                    }
                }
            }
        });
}

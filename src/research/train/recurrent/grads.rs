//! The recurrent layer's weight, bias and input gradients from the gate
//! gradients of every window and step, as GEMMs on the register tile:
//! `dW_hhᵀ = Σ h_beforeᵀ · dA`, `dW_ihᵀ = Σ xᵀ · dA`, `db = Σ dA` over the
//! internal rows, then read out on each side's rows in PyTorch's layouts.
//! Each output tile is one piece summing the windows in order, so the
//! result does not depend on the thread pool.

use rayon::prelude::*;

use super::layout::{Dims, Packed};
use crate::backend::cpu::kernels::{Kernels, MAX_TILE_ROWS, PANEL};

/// One direction's inputs to the gradients.
pub(super) struct Sources<'a> {
    /// The windows transposed, `[window][input][time]`.
    pub inputs: &'a [f32],
    /// The hidden state before each time, `[window][hidden][time]`.
    pub before: &'a [f32],
    /// The gate sums' gradients, `[window][panel][time][PANEL]`.
    pub grads: &'a [f32],
}

/// What the rows of one output tile are sums against.
#[derive(Clone, Copy)]
enum Rows {
    /// The hidden state before each step (for `dW_hh`).
    Before,
    /// The inputs (for `dW_ih`).
    Inputs,
    /// One row of ones (for the biases).
    Ones,
}

/// One output tile: `count` rows from `first`, the internal rows of `panel`.
#[derive(Clone, Copy)]
struct Job {
    direction: usize,
    rows: Rows,
    first: usize,
    count: usize,
    panel: usize,
}

/// Every parameter's gradient, per direction `weight_ih`, `weight_hh`,
/// `bias_ih`, `bias_hh`, in PyTorch's layouts.
pub(super) fn weight_gradients(
    kernels: Kernels,
    d: &Dims,
    batch: usize,
    sources: &[Sources<'_>],
) -> Vec<Vec<f32>> {
    let mut jobs = Vec::new();
    for direction in 0..sources.len() {
        for panel in 0..d.panels {
            for (rows, total) in [
                (Rows::Inputs, d.input),
                (Rows::Before, d.hidden),
                (Rows::Ones, 1),
            ] {
                for first in (0..total).step_by(MAX_TILE_ROWS) {
                    jobs.push(Job {
                        direction,
                        rows,
                        first,
                        count: MAX_TILE_ROWS.min(total - first),
                        panel,
                    });
                }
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
                let block =
                    &src.grads[w * window_grads + job.panel * steps * PANEL..][..steps * PANEL];
                kernels.tile_rows(&a[..job.count], block, &mut acc);
            }
            acc
        })
        .collect();
    // The full internal matrices per direction, then each side's rows.
    let width = d.panels * PANEL;
    let mut w_x = vec![vec![0.0f32; d.input * width]; sources.len()];
    let mut w_h = vec![vec![0.0f32; d.hidden * width]; sources.len()];
    let mut bias = vec![vec![0.0f32; width]; sources.len()];
    for (job, acc) in jobs.iter().zip(&tiles) {
        let dst = match job.rows {
            Rows::Inputs => &mut w_x[job.direction],
            Rows::Before => &mut w_h[job.direction],
            Rows::Ones => &mut bias[job.direction],
        };
        for (r, tile) in acc.iter().enumerate() {
            dst[(job.first + r) * width + job.panel * PANEL..][..PANEL].copy_from_slice(tile);
        }
    }
    let (x_rows, h_rows): (Vec<usize>, Vec<usize>) = (0..d.gate_rows())
        .map(|g| (d.input_row(g), d.hidden_row(g)))
        .unzip();
    // PyTorch's `[gate row][column]` from an internal `[column][row]` matrix.
    let by_row = |m: &[f32], columns: usize, side: &[usize]| -> Vec<f32> {
        side.iter()
            .flat_map(|&row| (0..columns).map(move |k| m[k * width + row]))
            .collect()
    };
    let mut out = Vec::new();
    for dir in 0..sources.len() {
        out.push(by_row(&w_x[dir], d.input, &x_rows));
        out.push(by_row(&w_h[dir], d.hidden, &h_rows));
        out.push(by_row(&bias[dir], 1, &x_rows));
        out.push(by_row(&bias[dir], 1, &h_rows));
    }
    out
}

/// d(loss)/d(input), `batch × steps × input`: `Σ_directions dA · W_ih`
/// per window and step, directions in order.
pub(super) fn input_gradient(
    d: &Dims,
    batch: usize,
    sources: &[Sources<'_>],
    packed: &[&Packed],
    d_input: &mut Vec<f32>,
) {
    let (steps, input, kc) = (d.steps, d.input, d.input + d.hidden);
    let window_grads = d.gate_grad_len();
    d_input.clear();
    d_input.resize(batch * steps * input, 0.0);
    d_input
        .par_chunks_mut(steps * input)
        .enumerate()
        .for_each(|(w, dx)| {
            for (src, pk) in sources.iter().zip(packed) {
                let grads = &src.grads[w * window_grads..(w + 1) * window_grads];
                for (t, dx_t) in dx.chunks_exact_mut(input).enumerate() {
                    for (i, v) in dx_t.iter_mut().enumerate() {
                        // 16 partial sums in a fixed order: vectorizable, deterministic.
                        let mut lanes = [0.0f32; 16];
                        for p in 0..d.panels {
                            let a = &grads[(p * steps + t) * PANEL..][..PANEL];
                            let b = &pk.w[(p * kc + i) * PANEL..][..PANEL];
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

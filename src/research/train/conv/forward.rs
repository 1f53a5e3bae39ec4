//! The forward pass: conv1 and its pool on the register tile (one window
//! row of 6 positions × 9 taps per call), conv2 as an implicit GEMM over
//! the zero-bordered slab of pool1's output (a ky row of taps is one
//! contiguous 192-value run of the slab, as in inference), batch statistics
//! reduced per window then in window order.

use rayon::prelude::*;

use super::{
    on_isa, BatchNorm, Cell, ConvFeatures, Norm, Pass, C, H1, H2, H3, MOMENTUM, OUT, P2, SLAB, SW,
    W1, W2, W3,
};
use crate::backend::cpu::kernels::Kernels;

/// Σ and Σ² (index 0, 1) per channel, and a third row the backward pass uses.
pub(super) type Sums = [[f64; C]; 3];

/// The 9 taps of conv1 around each position of window row `y`, zero
/// outside the window: `[position][ky · 3 + kx]`.
#[inline(always)]
pub(super) fn conv1_patches(x: &[f32], y: usize) -> [[f32; 9]; W1] {
    let mut patch = [[0.0f32; 9]; W1];
    for ky in 0..3 {
        let Some(yy) = (y + ky).checked_sub(1).filter(|v| *v < H1) else {
            continue;
        };
        for (xp, p) in patch.iter_mut().enumerate() {
            for kx in 0..3 {
                if let Some(xx) = (xp + kx).checked_sub(1).filter(|v| *v < W1) {
                    p[ky * 3 + kx] = x[yy * W1 + xx];
                }
            }
        }
    }
    patch
}

/// conv1's output (bias added) at the 6 positions of window row `y`.
#[inline(always)]
pub(super) fn conv1_row(k: Kernels, x: &[f32], w1: &[f32], bias: &Cell, y: usize) -> [Cell; W1] {
    let patch = conv1_patches(x, y);
    let rows: [&[f32]; W1] = std::array::from_fn(|i| &patch[i][..]);
    let mut out = [[0.0f32; C]; W1];
    k.tile_rows(&rows, w1, &mut out);
    for o in out.iter_mut() {
        for c in 0..C {
            o[c] += bias[c];
        }
    }
    out
}

/// Adds Σ and Σ² of `cells` per channel to `sums` (f32 over the few cells,
/// then f64).
#[inline(always)]
fn add_sums(sums: &mut Sums, cells: &[Cell]) {
    let (mut s, mut q) = ([0.0f32; C], [0.0f32; C]);
    for z in cells {
        for c in 0..C {
            s[c] += z[c];
            q[c] += z[c] * z[c];
        }
    }
    for c in 0..C {
        sums[0][c] += s[c] as f64;
        sums[1][c] += q[c] as f64;
    }
}

/// Σ and Σ² of conv1's output over one window.
#[inline(always)]
fn conv1_sums(k: Kernels, x: &[f32], w1: &[f32], bias: &Cell, sums: &mut Sums) {
    *sums = [[0.0; C]; 3];
    for y in 0..H1 {
        add_sums(sums, &conv1_row(k, x, w1, bias, y));
    }
}

/// The batch's statistics from per-window sums over `count` values per
/// channel (summed in window order), with the running averages updated
/// as PyTorch does (momentum 0.1, the unbiased variance).
fn batch_statistics(sums: &[Sums], count: usize, bn: &mut BatchNorm, eps: f64) -> Norm {
    let mut norm = Norm::IDENTITY;
    let m = (sums.len() * count) as f64;
    for c in 0..C {
        let (s, q) = sums
            .iter()
            .fold((0.0, 0.0), |(s, q), w| (s + w[0][c], q + w[1][c]));
        let mean = s / m;
        let var = (q / m - mean * mean).max(0.0);
        norm.mean[c] = mean as f32;
        norm.invstd[c] = (1.0 / (var + eps).sqrt()) as f32;
        let (rm, rv) = (&mut bn.running_mean[c], &mut bn.running_var[c]);
        *rm = ((1.0 - MOMENTUM) * *rm as f64 + MOMENTUM * mean) as f32;
        let unbiased = var * m / (m - 1.0);
        *rv = ((1.0 - MOMENTUM) * *rv as f64 + MOMENTUM * unbiased) as f32;
    }
    norm.gamma.copy_from_slice(&bn.gamma.value);
    norm.beta.copy_from_slice(&bn.beta.value);
    norm
}

/// Evaluation: the running statistics.
fn running_statistics(bn: &BatchNorm, eps: f64) -> Norm {
    let mut norm = Norm::IDENTITY;
    for c in 0..C {
        norm.mean[c] = bn.running_mean[c];
        norm.invstd[c] = (1.0 / (bn.running_var[c] as f64 + eps).sqrt()) as f32;
    }
    norm.gamma.copy_from_slice(&bn.gamma.value);
    norm.beta.copy_from_slice(&bn.beta.value);
    norm
}

fn statistics(bn: &mut Option<BatchNorm>, sums: Option<(&[Sums], usize)>, eps: f64) -> Norm {
    match (bn, sums) {
        (None, _) => Norm::IDENTITY,
        (Some(bn), Some((sums, count))) => batch_statistics(sums, count, bn, eps),
        (Some(bn), None) => running_statistics(bn, eps),
    }
}

/// The first block of one window: conv1, its norm, ReLU, the 2 × 2 pool and
/// dropout (`keep`: the window's flags `[c][200][3]`, kept values times
/// `scale`) into the real cells of `slab`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn pool1_window(
    k: Kernels,
    x: &[f32],
    w1: &[f32],
    bias: &Cell,
    norm: &Norm,
    keep: Option<&[u8]>,
    scale: f32,
    slab: &mut [Cell],
) {
    for h in 0..H2 {
        let rows = [
            conv1_row(k, x, w1, bias, 2 * h),
            conv1_row(k, x, w1, bias, 2 * h + 1),
        ];
        for w in 0..W2 {
            let mut best = norm.apply(&rows[0][2 * w]);
            for z in [&rows[0][2 * w + 1], &rows[1][2 * w], &rows[1][2 * w + 1]] {
                let y = norm.apply(z);
                for c in 0..C {
                    best[c] = best[c].max(y[c]);
                }
            }
            let out = &mut slab[(h + 1) * SW + w + 1];
            match keep {
                Some(keep) => {
                    for c in 0..C {
                        let kept = keep[c * P2 + h * W2 + w] != 0;
                        out[c] = best[c].max(0.0) * if kept { scale } else { 0.0 };
                    }
                }
                None => {
                    for c in 0..C {
                        out[c] = best[c].max(0.0);
                    }
                }
            }
        }
    }
}

/// conv2 over one window's slab (bias added): a tile is 6 positions (two
/// rows of 3), each ky one 192-value run of the slab per position.
#[inline(always)]
pub(super) fn conv2_window(k: Kernels, slab: &[Cell], w2: &[f32], bias: &Cell, z2: &mut [Cell]) {
    let s = slab.as_flattened();
    for (t, out) in z2.chunks_exact_mut(6).enumerate() {
        let mut acc = [[0.0f32; C]; 6];
        for ky in 0..3 {
            let rows: [&[f32]; 6] = std::array::from_fn(|r| {
                let (y, x) = (2 * t + r / 3, r % 3);
                &s[((y + ky) * SW + x) * C..][..3 * C]
            });
            k.tile_rows(&rows, &w2[ky * 3 * C * C..][..3 * C * C], &mut acc);
        }
        for (o, a) in out.iter_mut().zip(&acc) {
            for c in 0..C {
                o[c] = a[c] + bias[c];
            }
        }
    }
}

/// The positions of conv2's output under pool2's window `(h, w3)`, in
/// row-major order (the 'same' padding column holds none).
#[inline(always)]
pub(super) fn pool2_cells(h: usize, w3: usize) -> ([usize; 4], usize) {
    let (y0, y1) = (2 * h * W2, (2 * h + 1) * W2);
    if w3 == 0 {
        ([y0, y0 + 1, y1, y1 + 1], 4)
    } else {
        ([y0 + 2, y1 + 2, 0, 0], 2)
    }
}

/// The second block's norm, ReLU, 'same' pool and flatten for one window;
/// `win` gets each pool window's first maximal cell (255 where the max is
/// ≤ 0: ReLU then passes no gradient).
#[inline(always)]
fn pool2_window(z2: &[Cell], norm: &Norm, out: &mut [f32], win: &mut [[u8; C]]) {
    for h in 0..H3 {
        for w3 in 0..W3 {
            let (cells, n) = pool2_cells(h, w3);
            let ys: [Cell; 4] = std::array::from_fn(|i| norm.apply(&z2[cells[i.min(n - 1)]]));
            let mut best = ys[0];
            for y in &ys[1..n] {
                for c in 0..C {
                    best[c] = best[c].max(y[c]);
                }
            }
            // The first cell holding the maximum, from the last one back,
            // with masks rather than branches so that the loops vectorize.
            let mut arg = [n as u32 - 1; C];
            for i in (0..n - 1).rev() {
                for c in 0..C {
                    let m = u32::from(ys[i][c] == best[c]).wrapping_neg();
                    arg[c] = (i as u32 & m) | (arg[c] & !m);
                }
            }
            let wn = &mut win[h * W3 + w3];
            for c in 0..C {
                let m = u32::from(best[c] > 0.0).wrapping_neg();
                wn[c] = ((arg[c] & m) | (u8::MAX as u32 & !m)) as u8;
            }
            for c in 0..C {
                out[c * H3 * W3 + h * W3 + w3] = best[c].max(0.0);
            }
        }
    }
}

impl ConvFeatures {
    pub(super) fn forward_pass(
        &mut self,
        pass: &mut Pass<'_>,
        input: &[f32],
        batch: usize,
        output: &mut Vec<f32>,
    ) {
        assert_eq!(
            input.len(),
            batch * H1 * W1,
            "convolution block: input is not batch × 2400"
        );
        let k = pass.kernels;
        self.pack_weights();
        self.buffers.reserve(batch);
        let training = pass.training.as_deref_mut();
        let is_training = training.is_some();
        let keep_probability = 1.0 - self.dropout_rate as f64;
        let scale = (1.0 / keep_probability) as f32;
        let b = &mut self.buffers;
        b.input[..input.len()].copy_from_slice(input);
        let bias1: &Cell = self.conv1.2.value[..].try_into().expect("64 biases");
        let bias2: &Cell = self.conv2.2.value[..].try_into().expect("64 biases");
        let w1 = &self.w1[..];

        // Dropout's draws (one generator, in order) beside conv1's batch
        // statistics, which pool1 needs before any window can go on.
        let keep = &mut b.keep[..batch * C * P2];
        let sums = &mut b.sums[..batch];
        let stats1 = is_training && self.bn1.is_some();
        rayon::join(
            || {
                if let Some(rng) = training {
                    for v in keep.iter_mut() {
                        *v = u8::from(rng.uniform() < keep_probability);
                    }
                }
            },
            || {
                if stats1 {
                    sums.par_iter_mut().enumerate().for_each(|(n, s)| {
                        on_isa(k, || {
                            conv1_sums(k, &input[n * H1 * W1..][..H1 * W1], w1, bias1, s)
                        })
                    });
                }
            },
        );
        let eps = self.bn_eps;
        self.norm1 = statistics(
            &mut self.bn1,
            stats1.then_some((&b.sums[..batch], H1 * W1)),
            eps,
        );

        let norm1 = self.norm1;
        let keep_all = &b.keep[..];
        let w2 = &self.w2_forward[..];
        let stats2 = is_training && self.bn2.is_some();
        b.slab[..batch * SLAB]
            .par_chunks_mut(SLAB)
            .zip(b.z2[..batch * P2].par_chunks_mut(P2))
            .zip(b.sums[..batch].par_iter_mut())
            .enumerate()
            .for_each(|(n, ((slab, z2), sums))| {
                on_isa(k, || {
                    let x = &input[n * H1 * W1..][..H1 * W1];
                    let keep = is_training.then(|| &keep_all[n * C * P2..][..C * P2]);
                    pool1_window(k, x, w1, bias1, &norm1, keep, scale, slab);
                    conv2_window(k, slab, w2, bias2, z2);
                    *sums = [[0.0; C]; 3];
                    if stats2 {
                        for cells in z2.chunks_exact(6) {
                            add_sums(sums, cells);
                        }
                    }
                })
            });
        self.norm2 = statistics(&mut self.bn2, stats2.then_some((&b.sums[..batch], P2)), eps);

        let norm2 = self.norm2;
        output.clear();
        output.resize(batch * OUT, 0.0);
        output
            .par_chunks_mut(OUT)
            .zip(b.z2[..batch * P2].par_chunks(P2))
            .zip(b.win2[..batch * H3 * W3].par_chunks_mut(H3 * W3))
            .for_each(|((out, z2), win)| on_isa(k, || pool2_window(z2, &norm2, out, win)));
        self.trained_batch = if is_training { batch } else { 0 };
    }
}

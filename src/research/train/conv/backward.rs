//! The backward pass. conv2's two gradients are implicit GEMMs on the
//! register tile, like its forward pass:
//! - input gradient: `dX[q] = Σ_taps dZ[q − off] · W_tapᵀ` over a
//!   zero-bordered slab of dZ; for one ky the three kx taps are again one
//!   contiguous 192-value run of that slab, read in reversed kx order, so
//!   the weights are packed `[ky][2 − kx][cout][cin]`;
//! - weight gradient: `dWᵀ[cout][tap][cin] = Σ_q dZᵀ[cout][q] · S[q + off_tap][cin]`
//!   with positions in slab indexing (row width 4, the fourth column zero in
//!   dZᵀ): the B operand of every tap is the forward slab itself at an
//!   offset, already `[k][64]`.
//!
//! Work splits by window (each window's weight gradient is a partial sum);
//! every reduction over the batch runs in window order, so the result does
//! not depend on the thread pool.

use rayon::prelude::*;

use super::forward::{conv1_patches, conv1_row, pool2_cells, Sums};
use super::{
    on_isa, BatchNorm, Cell, ConvFeatures, Norm, C, H1, H2, H3, OUT, P2, QT, SLAB, SW, W1, W2, W3,
};
use crate::backend::cpu::kernels::Kernels;

/// Positions of the weight gradient's k dimension per tile call: its B
/// block (plus the largest tap offset) stays within L1.
const QC: usize = 100;

/// Batch norm's backward per channel: `dz = k · (dy − a − xhat · b)`
/// (the identity, bit for bit, without batch norm).
#[derive(Clone, Copy)]
struct NormBack {
    k: Cell,
    a: Cell,
    b: Cell,
}

impl NormBack {
    const IDENTITY: NormBack = NormBack {
        k: [1.0; C],
        a: [0.0; C],
        b: [0.0; C],
    };

    #[inline(always)]
    fn dz(&self, dy: &Cell, xhat: &Cell) -> Cell {
        std::array::from_fn(|c| self.k[c] * (dy[c] - self.a[c] - xhat[c] * self.b[c]))
    }
}

/// From per-window Σ dy and Σ dy·xhat (summed in window order over
/// `count` values a window): writes the batch norm's gradients and gives
/// the coefficients of dz.
fn norm_backward(bn: &mut Option<BatchNorm>, norm: &Norm, sums: &[Sums], count: usize) -> NormBack {
    let Some(bn) = bn else {
        return NormBack::IDENTITY;
    };
    let m = (sums.len() * count) as f64;
    let mut back = NormBack::IDENTITY;
    for c in 0..C {
        let (dy, dyx) = sums
            .iter()
            .fold((0.0, 0.0), |(a, b), w| (a + w[0][c], b + w[1][c]));
        bn.beta.grad[c] = dy as f32;
        bn.gamma.grad[c] = dyx as f32;
        back.k[c] = norm.gamma[c] * norm.invstd[c];
        back.a[c] = (dy / m) as f32;
        back.b[c] = (dyx / m) as f32;
    }
    back
}

/// The output's gradient at pool2 window `(h, w3)`, per channel.
#[inline(always)]
fn pooled_gradient(d: &[f32], h: usize, w3: usize) -> Cell {
    std::array::from_fn(|c| d[c * H3 * W3 + h * W3 + w3])
}

/// `dp` where candidate `i` won the pool window, else 0 (a mask, not a
/// branch, so that the loop vectorizes).
#[inline(always)]
fn winner_only(dp: &Cell, win: &[u8; C], i: usize) -> Cell {
    std::array::from_fn(|c| {
        f32::from_bits(dp[c].to_bits() & u32::from(win[c] == i as u8).wrapping_neg())
    })
}

/// Σ dy and Σ dy·xhat of bn2 over one window: dy is the output's gradient
/// at each pool2 winner.
#[inline(always)]
fn bn2_sums(z2: &[Cell], win2: &[[u8; C]], d: &[f32], norm: &Norm, sums: &mut Sums) {
    *sums = [[0.0; C]; 3];
    for h in 0..H3 {
        let (mut s0, mut s1) = ([0.0f32; C], [0.0f32; C]);
        for w3 in 0..W3 {
            let (cells, n) = pool2_cells(h, w3);
            let dp = pooled_gradient(d, h, w3);
            for (i, &p) in cells[..n].iter().enumerate() {
                let dy = winner_only(&dp, &win2[h * W3 + w3], i);
                let xhat = norm.xhat(&z2[p]);
                for c in 0..C {
                    s0[c] += dy[c];
                    s1[c] += dy[c] * xhat[c];
                }
            }
        }
        for c in 0..C {
            sums[0][c] += s0[c] as f64;
            sums[1][c] += s1[c] as f64;
        }
    }
}

/// d(loss)/d(conv2 output) of one window into the real cells of `dz_slab`
/// and into `dz_t` (`[64][QT]`); Σ dz per channel (conv2's bias gradient)
/// into `bias_sum`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn dz2_window(
    z2: &[Cell],
    win2: &[[u8; C]],
    d: &[f32],
    norm: &Norm,
    back: &NormBack,
    dz_slab: &mut [Cell],
    dz_t: &mut [f32],
    bias_sum: &mut [f64; C],
) {
    // Every real cell is a candidate of exactly one pool2 window.
    for h in 0..H3 {
        for w3 in 0..W3 {
            let (cells, n) = pool2_cells(h, w3);
            let dp = pooled_gradient(d, h, w3);
            for (i, &p) in cells[..n].iter().enumerate() {
                dz_slab[(p / W2 + 1) * SW + p % W2 + 1] = winner_only(&dp, &win2[h * W3 + w3], i);
            }
        }
    }
    *bias_sum = [0.0; C];
    for y in 0..H2 {
        let mut row_sum = [0.0f32; C];
        for x in 0..W2 {
            let cell = &mut dz_slab[(y + 1) * SW + x + 1];
            let dz = back.dz(cell, &norm.xhat(&z2[y * W2 + x]));
            *cell = dz;
            for c in 0..C {
                row_sum[c] += dz[c];
                dz_t[c * QT + y * SW + x] = dz[c];
            }
        }
        for c in 0..C {
            bias_sum[c] += row_sum[c] as f64;
        }
    }
}

/// conv2's weight gradient of one window, `[tap][cout]` cells of 64 cin.
#[inline(always)]
pub(super) fn dw2_window(k: Kernels, dz_t: &[f32], slab: &[Cell], dw2: &mut [Cell]) {
    dw2.fill([0.0; C]);
    let s = slab.as_flattened();
    for q0 in (0..QT).step_by(QC) {
        for cout0 in (0..C).step_by(6) {
            let rows = (C - cout0).min(6);
            let a: [&[f32]; 6] =
                std::array::from_fn(|r| &dz_t[(cout0 + r).min(C - 1) * QT + q0..][..QC]);
            for tap in 0..9 {
                let off = (tap / 3) * SW + tap % 3;
                let b = &s[(q0 + off) * C..][..QC * C];
                k.tile_rows(&a[..rows], b, &mut dw2[tap * C + cout0..][..rows]);
            }
        }
    }
}

/// conv2's input gradient at the 6 positions of pool1 rows `2t`, `2t + 1`.
#[inline(always)]
pub(super) fn input_grad_tile(k: Kernels, dz: &[f32], w2: &[f32], t: usize) -> [Cell; 6] {
    let mut acc = [[0.0f32; C]; 6];
    for ky in 0..3 {
        let rows: [&[f32]; 6] = std::array::from_fn(|r| {
            let (qy, qx) = (2 * t + r / 3, r % 3);
            &dz[((qy + 2 - ky) * SW + qx) * C..][..3 * C]
        });
        k.tile_rows(&rows, &w2[ky * 3 * C * C..][..3 * C * C], &mut acc);
    }
    acc
}

/// What the pool1 side of one window needs besides its own buffers.
struct Block1<'a> {
    k: Kernels,
    x: &'a [f32],
    w1: &'a [f32],
    bias1: &'a Cell,
    norm1: &'a Norm,
}

impl Block1<'_> {
    #[inline(always)]
    fn conv1_row(&self, y: usize) -> [Cell; W1] {
        conv1_row(self.k, self.x, self.w1, self.bias1, y)
    }
}

/// conv2's input gradient for one window, then back through dropout,
/// ReLU and pool1: `dy1`/`win1` get d(loss)/d(bn1 output) at each pool1
/// winner; `sums` Σ dy1 and Σ dy1·xhat1.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn input_grad_window(
    b1: &Block1<'_>,
    dz_slab: &[Cell],
    w2: &[f32],
    slab: &[Cell],
    scale: f32,
    dy1: &mut [Cell],
    win1: &mut [[u8; C]],
    sums: &mut Sums,
) {
    let dz = dz_slab.as_flattened();
    sums[0] = [0.0; C];
    sums[1] = [0.0; C];
    for t in 0..H2 / 2 {
        let acc = input_grad_tile(b1.k, dz, w2, t);
        for dy in 0..2 {
            let h = 2 * t + dy;
            let rows = [b1.conv1_row(2 * h), b1.conv1_row(2 * h + 1)];
            let (mut s0, mut s1) = ([0.0f32; C], [0.0f32; C]);
            for w in 0..W2 {
                let q = h * W2 + w;
                let g = &acc[dy * 3 + w];
                let kept = &slab[(h + 1) * SW + w + 1];
                let cells = [
                    &rows[0][2 * w],
                    &rows[0][2 * w + 1],
                    &rows[1][2 * w],
                    &rows[1][2 * w + 1],
                ];
                // Selects, not branches, so that the loops vectorize.
                let norm = b1.norm1;
                let xs = cells.map(|z| norm.xhat(z));
                let ys: [Cell; 4] = std::array::from_fn(|i| {
                    std::array::from_fn(|c| xs[i][c] * norm.gamma[c] + norm.beta[c])
                });
                let mut best = ys[0];
                for y in &ys[1..] {
                    for c in 0..C {
                        best[c] = best[c].max(y[c]);
                    }
                }
                // The first cell holding the maximum, from the last one back.
                let (mut xbest, mut arg) = (xs[3], [3u32; C]);
                for i in (0..3).rev() {
                    for c in 0..C {
                        let m = u32::from(ys[i][c] == best[c]).wrapping_neg();
                        xbest[c] =
                            f32::from_bits((xs[i][c].to_bits() & m) | (xbest[c].to_bits() & !m));
                        arg[c] = (i as u32 & m) | (arg[c] & !m);
                    }
                }
                let mut code = [0u32; C];
                for c in 0..C {
                    // Kept by dropout and positive after ReLU: the gradient passes.
                    let m = u32::from(kept[c] > 0.0).wrapping_neg();
                    let v = f32::from_bits((g[c] * scale).to_bits() & m);
                    dy1[q][c] = v;
                    code[c] = (arg[c] & m) | (u8::MAX as u32 & !m);
                    s0[c] += v;
                    s1[c] += v * xbest[c];
                }
                for c in 0..C {
                    win1[q][c] = code[c] as u8;
                }
            }
            for c in 0..C {
                sums[0][c] += s0[c] as f64;
                sums[1][c] += s1[c] as f64;
            }
        }
    }
}

/// conv1's weight and bias gradients of one window (`dw1`: 9 taps, then
/// the bias), and where asked d(loss)/d(window).
#[inline(always)]
fn dw1_window(
    b1: &Block1<'_>,
    back: &NormBack,
    dy1: &[Cell],
    win1: &[[u8; C]],
    dw1: &mut [Cell],
    mut dx: Option<&mut [f32]>,
) {
    dw1.fill([0.0; C]);
    let mut bias = [0.0f32; C];
    for h in 0..H2 {
        let mut dz = [[0.0f32; C]; 2 * W1];
        let mut taps = [[0.0f32; 2 * W1]; 9];
        for dy in 0..2 {
            let y = 2 * h + dy;
            let z = b1.conv1_row(y);
            let patch = conv1_patches(b1.x, y);
            for xp in 0..W1 {
                let q = h * W2 + xp / 2;
                let cell = (dy * 2 + xp % 2) as u8;
                // A mask, not a branch (a quarter of the cells match, at random).
                let (w, dq) = (&win1[q], &dy1[q]);
                let g: Cell = std::array::from_fn(|c| {
                    f32::from_bits(dq[c].to_bits() & u32::from(w[c] == cell).wrapping_neg())
                });
                let i = dy * W1 + xp;
                dz[i] = back.dz(&g, &b1.norm1.xhat(&z[xp]));
                for tap in 0..9 {
                    taps[tap][i] = patch[xp][tap];
                }
            }
        }
        let dz_flat = dz.as_flattened();
        let first: [&[f32]; 6] = std::array::from_fn(|t| &taps[t][..]);
        b1.k.tile_rows(&first, dz_flat, &mut dw1[..6]);
        let last: [&[f32]; 3] = std::array::from_fn(|t| &taps[6 + t][..]);
        b1.k.tile_rows(&last, dz_flat, &mut dw1[6..9]);
        for d in &dz {
            for c in 0..C {
                bias[c] += d[c];
            }
        }
        if let Some(dx) = dx.as_deref_mut() {
            for (i, d) in dz.iter().enumerate() {
                let (y, xp) = (2 * h + i / W1, i % W1);
                for tap in 0..9 {
                    let (Some(yy), Some(xx)) =
                        ((y + tap / 3).checked_sub(1), (xp + tap % 3).checked_sub(1))
                    else {
                        continue;
                    };
                    if yy < H1 && xx < W1 {
                        let w = &b1.w1[tap * C..][..C];
                        dx[yy * W1 + xx] += (0..C).map(|c| d[c] * w[c]).sum::<f32>();
                    }
                }
            }
        }
    }
    dw1[9] = bias;
}

impl ConvFeatures {
    pub(super) fn backward_pass(
        &mut self,
        k: Kernels,
        d_output: &[f32],
        batch: usize,
        d_input: Option<&mut Vec<f32>>,
    ) {
        assert!(
            batch > 0 && self.trained_batch == batch,
            "convolution block: backward without a training forward pass over this batch"
        );
        assert_eq!(
            d_output.len(),
            batch * OUT,
            "convolution block: d_output is not batch × 12 800"
        );
        self.buffers.reserve_backward(batch);
        let b = &mut self.buffers;
        let norm2 = self.norm2;

        // bn2's backward needs its sums over the whole batch first.
        if self.bn2.is_some() {
            b.sums[..batch]
                .par_iter_mut()
                .zip(b.z2[..batch * P2].par_chunks(P2))
                .zip(b.win2[..batch * H3 * W3].par_chunks(H3 * W3))
                .enumerate()
                .for_each(|(n, ((s, z2), win2))| {
                    on_isa(k, || {
                        bn2_sums(z2, win2, &d_output[n * OUT..][..OUT], &norm2, s)
                    })
                });
        }
        let back2 = norm_backward(&mut self.bn2, &self.norm2, &b.sums[..batch], P2);

        let bias1: &Cell = self.conv1.2.value[..].try_into().expect("64 biases");
        let (w1, w2) = (&self.w1[..], &self.w2_input_grad[..]);
        let norm1 = self.norm1;
        let scale = (1.0 / (1.0 - self.dropout_rate as f64)) as f32;
        let (input, slab_all, z2_all, win2_all) = (&b.input, &b.slab, &b.z2, &b.win2);
        let block1 = |n: usize| Block1 {
            k,
            x: &input[n * H1 * W1..][..H1 * W1],
            w1,
            bias1,
            norm1: &norm1,
        };
        b.dz_slab[..batch * SLAB]
            .par_chunks_mut(SLAB)
            .zip(b.dz_t[..batch * C * QT].par_chunks_mut(C * QT))
            .zip(b.dw2[..batch * 9 * C].par_chunks_mut(9 * C))
            .zip(b.dy1[..batch * P2].par_chunks_mut(P2))
            .zip(b.win1[..batch * P2].par_chunks_mut(P2))
            .zip(b.sums[..batch].par_iter_mut())
            .enumerate()
            .for_each(|(n, (((((dz_slab, dz_t), dw2), dy1), win1), sums))| {
                on_isa(k, || {
                    let slab = &slab_all[n * SLAB..][..SLAB];
                    let z2 = &z2_all[n * P2..][..P2];
                    let win2 = &win2_all[n * H3 * W3..][..H3 * W3];
                    let d = &d_output[n * OUT..][..OUT];
                    dz2_window(z2, win2, d, &norm2, &back2, dz_slab, dz_t, &mut sums[2]);
                    dw2_window(k, dz_t, slab, dw2);
                    input_grad_window(&block1(n), dz_slab, w2, slab, scale, dy1, win1, sums);
                })
            });
        let sums = &b.sums[..batch];
        for c in 0..C {
            self.conv2.2.grad[c] = sums.iter().map(|s| s[2][c]).sum::<f64>() as f32;
        }
        let back1 = norm_backward(&mut self.bn1, &self.norm1, sums, H1 * W1);

        let (dy1_all, win1_all) = (&b.dy1, &b.win1);
        let dw1_all = &mut b.dw1[..batch * 10];
        let window = |n: usize, dw1: &mut [Cell], dx: Option<&mut [f32]>| {
            let (dy1, win1) = (&dy1_all[n * P2..][..P2], &win1_all[n * P2..][..P2]);
            on_isa(k, || dw1_window(&block1(n), &back1, dy1, win1, dw1, dx))
        };
        match d_input {
            Some(dx) => {
                dx.clear();
                dx.resize(batch * H1 * W1, 0.0);
                dw1_all
                    .par_chunks_mut(10)
                    .zip(dx.par_chunks_mut(H1 * W1))
                    .enumerate()
                    .for_each(|(n, (dw1, dx))| window(n, dw1, Some(dx)));
            }
            None => dw1_all
                .par_chunks_mut(10)
                .enumerate()
                .for_each(|(n, dw1)| window(n, dw1, None)),
        }

        // The batch's sums, in window order.
        let dw1 = &b.dw1[..batch * 10];
        for c in 0..C {
            for tap in 0..9 {
                self.conv1.1.grad[c * 9 + tap] = dw1.chunks(10).map(|w| w[tap][c]).sum();
            }
            self.conv1.2.grad[c] = dw1.chunks(10).map(|w| w[9][c]).sum();
        }
        let dw2 = &b.dw2[..batch * 9 * C];
        self.conv2
            .1
            .grad
            .par_chunks_mut(C * 9)
            .enumerate()
            .for_each(|(cout, g)| {
                let mut acc = [[0.0f32; C]; 9];
                for w in dw2.chunks(9 * C) {
                    for (tap, a) in acc.iter_mut().enumerate() {
                        let src = &w[tap * C + cout];
                        for cin in 0..C {
                            a[cin] += src[cin];
                        }
                    }
                }
                for cin in 0..C {
                    for tap in 0..9 {
                        g[cin * 9 + tap] = acc[tap][cin];
                    }
                }
            });
    }
}

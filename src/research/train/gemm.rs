//! The three GEMMs of a dense layer's training step on the CPU backend's
//! register tile, and the transposes that feed them.
//!
//! A weight matrix `W[out][in]` lives as `panels = ⌈out / 64⌉` panels
//! `Wp[p][k][j] = W[64p + j][k]` (zero where `64p + j ≥ out`), the layout the
//! tile reads as its `[kc][64]` block. Then:
//! - forward: `Y[b][64p + j] = Σ_k X[b][k] · Wp[p][k][j]`: tile rows are
//!   windows, blocks are runs of `Wp[p]`;
//! - weight gradient: `dWp[p][k][j] = Σ_b Xᵀ[k][b] · dZ[b][64p + j]`: tile
//!   rows are input features (read from the kept `Xᵀ`), the block is the
//!   batch's gradient for panel `p`, and the tile's accumulators are rows of
//!   `dWp` itself, so the gradient is born in the parameters' layout;
//! - input gradient: `dXᵀ[k][b] = Σ_p Σ_j Wp[p][k][j] · dZ[b][64p + j]`:
//!   tile rows are input features again, read straight from `Wp` (no
//!   second copy of the weights), the block is `dZ`'s panel `p` transposed.
//!
//! Determinism: every output value is summed by one piece, over `k` in
//! ascending order (and over panels in ascending order), whatever the
//! pieces are; the pieces themselves are fixed by the shapes.

use rayon::prelude::*;

use crate::backend::cpu::kernels::{Kernels, MAX_TILE_ROWS, PANEL};

/// Input features per forward block: a 64 KB run of a weight panel, read
/// once from memory (prefetched while the block before it is in use) and
/// reused from L1/L2 by every tile of windows. Measured on one Zen 5 core,
/// fc1 at batch 64: 128 → 176, 192–512 → 181–184 GFLOP/s.
const FORWARD_KC: usize = 256;
/// Input features per piece of the weight gradient (8 tiles): the piece's
/// rows of `Xᵀ` (12 KB at batch 64) stay in L1 while every panel's gradient
/// rows are written. Measured: 48 → 181, 96 → 178 GFLOP/s; panel by panel
/// instead (each panel re-reading all of `Xᵀ`), 168.
const WEIGHT_K_CHUNK: usize = 8 * MAX_TILE_ROWS;
/// Input features per piece of the input gradient (32 tiles): its 48 KB of
/// accumulators stay in L1 while each weight panel's rows stream past.
/// Measured: 96–384 → 172–175 GFLOP/s with the next panel's rows
/// prefetched, 129–134 without.
const INPUT_K_CHUNK: usize = 32 * MAX_TILE_ROWS;
/// Windows per block of the weight gradient's sum (its `kc`): a 64 KB block.
const BATCH_KC: usize = 256;
/// Forward: below this many panels, windows are split too, so that small
/// layers still give every thread work.
const PANELS_FOR_WHOLE_BATCH: usize = 4;
/// Forward: windows per piece when windows are split (two tiles).
const ROWS_PER_PIECE: usize = 2 * MAX_TILE_ROWS;
/// Side of the square blocks the transposes move through L1.
const TRANSPOSE_BLOCK: usize = 64;
/// Rows of `dX` per piece of its transpose: one 64-byte line of `dXᵀ`.
const TRANSPOSE_ROWS: usize = 16;

/// Asks for every cache line of `values` ahead of its use: a hint, which
/// reads nothing architecturally and never faults.
#[inline(always)]
fn prefetch(values: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    for line in values.chunks(16) {
        // SAFETY: a prefetch has no memory effect; SSE is part of x86-64.
        unsafe {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            _mm_prefetch::<_MM_HINT_T0>(line.as_ptr().cast::<i8>());
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = values;
}

/// Views a run of f32 as tile accumulator rows.
fn rows_mut(v: &mut [f32]) -> &mut [[f32; PANEL]] {
    bytemuck::cast_slice_mut(v)
}

/// `acc[p][b][j] = Σ_k x[b][k] · wp[p][k][j]` for `batch` windows of
/// `k_len` values; `acc` is `panels × batch × 64`.
pub(super) fn forward(
    kernels: Kernels,
    x: &[f32],
    batch: usize,
    k_len: usize,
    wp: &[f32],
    acc: &mut [f32],
) {
    let panels = wp.len() / (k_len * PANEL);
    debug_assert_eq!(acc.len(), panels * batch * PANEL);
    let rows_per_piece = if panels >= PANELS_FOR_WHOLE_BATCH {
        batch
    } else {
        ROWS_PER_PIECE
    };
    acc.par_chunks_mut(batch * PANEL)
        .enumerate()
        .for_each(|(p, panel_acc)| {
            let w = &wp[p * k_len * PANEL..][..k_len * PANEL];
            panel_acc
                .par_chunks_mut(rows_per_piece * PANEL)
                .enumerate()
                .for_each(|(g, piece)| {
                    let r0 = g * rows_per_piece;
                    piece.fill(0.0);
                    let tiles = rows_mut(piece);
                    let rows = tiles.len();
                    for kb in (0..k_len).step_by(FORWARD_KC) {
                        let kc = FORWARD_KC.min(k_len - kb);
                        let block = &w[kb * PANEL..][..kc * PANEL];
                        // The next block, a share per tile call, so that it
                        // arrives while this one is computed.
                        let next = &w[(kb + kc) * PANEL..];
                        let next = &next[..next.len().min(FORWARD_KC * PANEL)];
                        let share = next.len().div_ceil(rows.div_ceil(MAX_TILE_ROWS));
                        let mut shares = next.chunks(share.max(1));
                        for t in (0..rows).step_by(MAX_TILE_ROWS) {
                            let n = MAX_TILE_ROWS.min(rows - t);
                            let mut a: [&[f32]; MAX_TILE_ROWS] = [&[]; MAX_TILE_ROWS];
                            for (i, row) in a.iter_mut().take(n).enumerate() {
                                *row = &x[(r0 + t + i) * k_len + kb..][..kc];
                            }
                            if let Some(ahead) = shares.next() {
                                prefetch(ahead);
                            }
                            kernels.tile_rows(&a[..n], block, &mut tiles[t..t + n]);
                        }
                    }
                });
        });
}

/// `grad[p][k][j] = Σ_b xt[k][b] · dzp[p][b][j]`: `xt` is `[k_len][batch]`,
/// `dzp` is `panels × batch × 64`, `grad` is `panels × k_len × 64`.
pub(super) fn weight_grad(
    kernels: Kernels,
    xt: &[f32],
    batch: usize,
    k_len: usize,
    dzp: &[f32],
    grad: &mut [f32],
) {
    let panels = grad.len() / (k_len * PANEL);
    // Pieces by input features, each holding its rows of every panel.
    let mut by_chunk: Vec<Vec<&mut [f32]>> = (0..k_len.div_ceil(WEIGHT_K_CHUNK))
        .map(|_| Vec::with_capacity(panels))
        .collect();
    for panel_grad in grad.chunks_mut(k_len * PANEL) {
        for (c, piece) in panel_grad.chunks_mut(WEIGHT_K_CHUNK * PANEL).enumerate() {
            by_chunk[c].push(piece);
        }
    }
    by_chunk
        .into_par_iter()
        .enumerate()
        .for_each(|(c, pieces)| {
            let k0 = c * WEIGHT_K_CHUNK;
            for (p, piece) in pieces.into_iter().enumerate() {
                let dz = &dzp[p * batch * PANEL..][..batch * PANEL];
                piece.fill(0.0);
                let tiles = rows_mut(piece);
                let rows = tiles.len();
                for bb in (0..batch).step_by(BATCH_KC) {
                    let kc = BATCH_KC.min(batch - bb);
                    let block = &dz[bb * PANEL..][..kc * PANEL];
                    for t in (0..rows).step_by(MAX_TILE_ROWS) {
                        let n = MAX_TILE_ROWS.min(rows - t);
                        let mut a: [&[f32]; MAX_TILE_ROWS] = [&[]; MAX_TILE_ROWS];
                        for (i, row) in a.iter_mut().take(n).enumerate() {
                            *row = &xt[(k0 + t + i) * batch + bb..][..kc];
                        }
                        kernels.tile_rows(&a[..n], block, &mut tiles[t..t + n]);
                    }
                }
            }
        });
}

/// `dxt[c][k][j] = Σ_p Σ_n wp[p][k][n] · dztp[p][c][n][j]`: `wp` is
/// `panels × k_len × 64`, `dztp` is `panels × cpanels × 64 × 64` (`dZ`'s
/// panel `p` transposed, windows `64c ..` as columns), `dxt` is
/// `cpanels × k_len × 64`.
pub(super) fn input_grad_t(
    kernels: Kernels,
    wp: &[f32],
    k_len: usize,
    dztp: &[f32],
    dxt: &mut [f32],
) {
    let panels = wp.len() / (k_len * PANEL);
    let cpanels = dxt.len() / (k_len * PANEL);
    dxt.par_chunks_mut(k_len * PANEL)
        .enumerate()
        .for_each(|(c, column_panel)| {
            column_panel
                .par_chunks_mut(INPUT_K_CHUNK * PANEL)
                .enumerate()
                .for_each(|(piece_index, piece)| {
                    let k0 = piece_index * INPUT_K_CHUNK;
                    piece.fill(0.0);
                    let tiles = rows_mut(piece);
                    let rows = tiles.len();
                    for p in 0..panels {
                        let block = &dztp[(p * cpanels + c) * PANEL * PANEL..][..PANEL * PANEL];
                        let w = &wp[(p * k_len + k0) * PANEL..][..rows * PANEL];
                        for t in (0..rows).step_by(MAX_TILE_ROWS) {
                            let n = MAX_TILE_ROWS.min(rows - t);
                            let mut a: [&[f32]; MAX_TILE_ROWS] = [&[]; MAX_TILE_ROWS];
                            for (i, row) in a.iter_mut().take(n).enumerate() {
                                *row = &w[(t + i) * PANEL..][..PANEL];
                            }
                            // The same rows of the next panel: the stream
                            // jumps there, further than the hardware looks.
                            if p + 1 < panels {
                                prefetch(&wp[((p + 1) * k_len + k0 + t) * PANEL..][..n * PANEL]);
                            }
                            kernels.tile_rows(&a[..n], block, &mut tiles[t..t + n]);
                        }
                    }
                });
        });
}

/// `xt[k][b] = x[b][k]` for `x` `[batch][k_len]`; `xt` is `[k_len][batch]`.
pub(super) fn transpose_input(x: &[f32], batch: usize, k_len: usize, xt: &mut [f32]) {
    xt.par_chunks_mut(TRANSPOSE_BLOCK * batch)
        .enumerate()
        .for_each(|(c, piece)| {
            let k0 = c * TRANSPOSE_BLOCK;
            let ks = piece.len() / batch;
            for b in 0..batch {
                let src = &x[b * k_len + k0..][..ks];
                for (k, v) in src.iter().enumerate() {
                    piece[k * batch + b] = *v;
                }
            }
        });
}

/// `dx[b][k] = dxt[b / 64][k][b % 64]` for `batch` windows of `k_len`.
pub(super) fn transpose_input_grad(dxt: &[f32], batch: usize, k_len: usize, dx: &mut [f32]) {
    debug_assert_eq!(dx.len(), batch * k_len);
    dx.par_chunks_mut(TRANSPOSE_ROWS * k_len)
        .enumerate()
        .for_each(|(g, rows)| {
            let b0 = g * TRANSPOSE_ROWS;
            let n = rows.len() / k_len;
            for kb in (0..k_len).step_by(TRANSPOSE_BLOCK) {
                let kc = TRANSPOSE_BLOCK.min(k_len - kb);
                for i in 0..n {
                    let b = b0 + i;
                    let src = &dxt[((b / PANEL) * k_len + kb) * PANEL + b % PANEL..];
                    let dst = &mut rows[i * k_len + kb..][..kc];
                    for (k, d) in dst.iter_mut().enumerate() {
                        *d = src[k * PANEL];
                    }
                }
            }
        });
}

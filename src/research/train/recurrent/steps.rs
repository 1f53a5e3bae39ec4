//! One direction of the recurrent layer over a group of at most [`GROUP`]
//! windows, step by step: the forward pass (keeping what backpropagation
//! through time needs) and the backward pass (the gate gradients of every
//! step). Each step's matrix product is one register-tile call per panel,
//! one row per window; the cell's arithmetic is `cell`'s.
//!
//! Both are compiled once per ISA (`#[target_feature]` copies of one
//! generic body), as the CPU kernels are, and chosen by the ISA of the
//! [`Kernels`] they are given.

use super::cell;
use super::layout::{Dims, Packed};
use crate::backend::cpu::kernels::{Isa, Kernels, MAX_TILE_ROWS, PANEL};
use crate::core::model::RecurrentCell;

/// Windows per group: one tile row each.
pub(super) const GROUP: usize = MAX_TILE_ROWS;

/// A group's forward pass in one direction.
pub(super) struct ForwardPiece<'a> {
    pub dims: Dims,
    pub packed: &'a Packed,
    pub reverse: bool,
    /// The group's windows, `[window][step][input]`.
    pub windows: &'a [f32],
    /// Windows in the group, at most [`GROUP`].
    pub count: usize,
    /// Training: the kept values `[time][window][kept]` (one stream for the
    /// backward pass to walk) and the hidden
    /// state before each time `[window][hidden][time]`.
    pub keep: Option<(&'a mut [f32], &'a mut [f32])>,
}

/// Runs `piece`; returns each window's last hidden state, `count × hidden`.
pub(super) fn forward(kernels: Kernels, piece: ForwardPiece<'_>) -> Vec<f32> {
    match kernels.isa() {
        // SAFETY: a `Kernels` exists only for an ISA this machine runs.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { avx512::forward(kernels, piece) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { avx2::forward(kernels, piece) },
        _ => forward_generic(kernels, piece),
    }
}

#[inline(always)]
fn forward_generic(kernels: Kernels, piece: ForwardPiece<'_>) -> Vec<f32> {
    let ForwardPiece {
        dims: d,
        packed,
        reverse,
        windows,
        count,
        mut keep,
    } = piece;
    let (hd, hp, input, panels, steps) = (d.hidden, d.padded, d.input, d.panels, d.steps);
    let kc = input + hd;
    // Each window's tile row `[x_t | h]`: the cell writes h in place.
    let row_len = input + hp;
    let kept_len = d.kept();
    let mut xh = vec![0.0f32; GROUP * row_len];
    let mut c = vec![0.0f32; GROUP * hp];
    let mut acc = vec![[0.0f32; PANEL]; panels * GROUP];
    let mut sum = vec![0.0f32; panels * PANEL];
    let mut scratch_kept = vec![0.0f32; kept_len];
    for s in 0..steps {
        let t = d.time(reverse, s);
        for r in 0..count {
            xh[r * row_len..][..input]
                .copy_from_slice(&windows[(r * steps + t) * input..][..input]);
        }
        {
            let mut a: [&[f32]; MAX_TILE_ROWS] = [&[]; MAX_TILE_ROWS];
            for (r, row) in a.iter_mut().take(count).enumerate() {
                *row = &xh[r * row_len..(r + 1) * row_len];
            }
            for p in 0..panels {
                let tiles = &mut acc[p * GROUP..p * GROUP + count];
                for tile in tiles.iter_mut() {
                    tile.copy_from_slice(&packed.b[p * PANEL..(p + 1) * PANEL]);
                }
                kernels.tile_rows(
                    &a[..count],
                    &packed.w[p * kc * PANEL..(p + 1) * kc * PANEL],
                    tiles,
                );
            }
        }
        for r in 0..count {
            for p in 0..panels {
                sum[p * PANEL..(p + 1) * PANEL].copy_from_slice(&acc[p * GROUP + r]);
            }
            let h_r = &mut xh[r * row_len + input..(r + 1) * row_len];
            let kept: &mut [f32] = match keep.as_mut() {
                Some((kept, before)) => {
                    let before = &mut before[r * hd * steps..(r + 1) * hd * steps];
                    for (k, &v) in h_r[..hd].iter().enumerate() {
                        before[k * steps + t] = v;
                    }
                    &mut kept[(t * count + r) * kept_len..][..kept_len]
                }
                None => &mut scratch_kept,
            };
            match d.cell {
                RecurrentCell::Lstm => {
                    let c_r = &mut c[r * hp..(r + 1) * hp];
                    cell::lstm_step(hp, &sum, h_r, c_r, kept);
                }
                RecurrentCell::Gru => cell::gru_step(hp, &sum, h_r, kept),
            }
        }
    }
    (0..count)
        .flat_map(|r| &xh[r * row_len + input..][..hd])
        .copied()
        .collect()
}

/// A group's backward pass in one direction, after its forward pass.
pub(super) struct BackwardPiece<'a> {
    pub dims: Dims,
    pub packed: &'a Packed,
    pub reverse: bool,
    pub count: usize,
    /// d(loss)/d(last hidden state), `count × hidden`.
    pub d_last: Vec<f32>,
    /// What the forward pass kept, `[time][window][kept]`.
    pub kept: &'a [f32],
    /// Out: the gate sums' gradients, `[window][panel][time][PANEL]`.
    pub grads: &'a mut [f32],
}

/// Runs `piece`.
pub(super) fn backward(kernels: Kernels, piece: BackwardPiece<'_>) {
    match kernels.isa() {
        // SAFETY: a `Kernels` exists only for an ISA this machine runs.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { avx512::backward(kernels, piece) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { avx2::backward(kernels, piece) },
        _ => backward_generic(kernels, piece),
    }
}

#[inline(always)]
fn backward_generic(kernels: Kernels, piece: BackwardPiece<'_>) {
    let BackwardPiece {
        dims: d,
        packed,
        reverse,
        count,
        d_last,
        kept,
        grads,
    } = piece;
    let (hd, hp, rows, steps) = (d.hidden, d.padded, d.rows, d.steps);
    let kept_len = d.kept();
    let window_grads = d.gate_grad_len();
    let mut dh = vec![0.0f32; count * hp];
    for (dst, src) in dh.chunks_exact_mut(hp).zip(d_last.chunks_exact(hd)) {
        dst[..hd].copy_from_slice(src);
    }
    let mut dc = vec![0.0f32; count * hp];
    let zeros = vec![0.0f32; hp];
    let mut da = vec![0.0f32; GROUP * rows];
    let mut acc = vec![[0.0f32; PANEL]; d.hidden_panels * GROUP];
    for s in (0..steps).rev() {
        let t = d.time(reverse, s);
        if s >= PREFETCH_STEPS {
            // The forward pass wrote these long ago: fetch them ahead.
            let ahead = d.time(reverse, s - PREFETCH_STEPS);
            for line in kept[ahead * count * kept_len..][..count * kept_len].chunks(16) {
                prefetch(line.as_ptr());
            }
        }
        for r in 0..count {
            let k = &kept[(t * count + r) * kept_len..][..kept_len];
            let dh_r = &mut dh[r * hp..(r + 1) * hp];
            let da_r = &mut da[r * rows..(r + 1) * rows];
            match d.cell {
                RecurrentCell::Lstm => {
                    let c_prev = if s > 0 {
                        let tp = d.time(reverse, s - 1);
                        &kept[(tp * count + r) * kept_len + 4 * hp..][..hp]
                    } else {
                        &zeros[..]
                    };
                    let dc_r = &mut dc[r * hp..(r + 1) * hp];
                    cell::lstm_back(hp, k, c_prev, dh_r, dc_r, da_r);
                }
                RecurrentCell::Gru => cell::gru_back(hp, k, dh_r, da_r),
            }
            let window = &mut grads[r * window_grads..(r + 1) * window_grads];
            for (p, chunk) in da_r.chunks(PANEL).enumerate() {
                window[(p * steps + t) * PANEL..][..chunk.len()].copy_from_slice(chunk);
            }
        }
        if s == 0 {
            break; // the state before the first step is fixed at zero
        }
        // dh before the step: the part not through the gates plus dA · W_hh.
        let mut a: [&[f32]; MAX_TILE_ROWS] = [&[]; MAX_TILE_ROWS];
        for (r, row) in a.iter_mut().take(count).enumerate() {
            *row = &da[r * rows..(r + 1) * rows];
        }
        for q in 0..d.hidden_panels {
            let units = q * PANEL..((q + 1) * PANEL).min(hp);
            for r in 0..count {
                let tile = &mut acc[q * GROUP + r];
                tile[..units.len()].copy_from_slice(&dh[r * hp + units.start..r * hp + units.end]);
                tile[units.len()..].fill(0.0);
            }
            let w = &packed.w_back[q * rows * PANEL..(q + 1) * rows * PANEL];
            kernels.tile_rows(&a[..count], w, &mut acc[q * GROUP..q * GROUP + count]);
            for r in 0..count {
                let tile = &acc[q * GROUP + r];
                dh[r * hp + units.start..r * hp + units.end].copy_from_slice(&tile[..units.len()]);
            }
        }
    }
}

/// Steps ahead the backward pass prefetches what the forward pass kept
/// (a step of a group takes microseconds, well over a memory latency).
const PREFETCH_STEPS: usize = 2;

/// A hint to bring `p`'s cache line in; no effect on memory.
#[inline(always)]
fn prefetch(p: *const f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `_mm_prefetch` only hints; it never faults or writes.
    unsafe {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>(p as *const i8)
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;

    #[target_feature(enable = "avx512f,avx512vl,fma")]
    pub unsafe fn forward(kernels: Kernels, piece: ForwardPiece<'_>) -> Vec<f32> {
        forward_generic(kernels, piece)
    }

    #[target_feature(enable = "avx512f,avx512vl,fma")]
    pub unsafe fn backward(kernels: Kernels, piece: BackwardPiece<'_>) {
        backward_generic(kernels, piece)
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;

    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn forward(kernels: Kernels, piece: ForwardPiece<'_>) -> Vec<f32> {
        forward_generic(kernels, piece)
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn backward(kernels: Kernels, piece: BackwardPiece<'_>) {
        backward_generic(kernels, piece)
    }
}

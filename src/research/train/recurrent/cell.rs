//! One direction of the recurrent layer over a group of at most
//! [`GROUP`] windows, step by step: the forward pass (keeping what
//! backpropagation through time needs) and the backward pass (the gate
//! gradients of every step). The gate activations are branch-free
//! polynomials so that the per-unit loops vectorize; the matrix products
//! are the CPU backend's register tile, one row per window.
//!
//! Each function is compiled once per ISA (`#[target_feature]` copies of
//! one generic body), as the CPU kernels are, and chosen by the ISA of the
//! [`Kernels`] it is given.

use crate::backend::cpu::kernels::{Isa, Kernels, MAX_TILE_ROWS, PANEL};
use crate::core::model::RecurrentCell;

/// Windows per group: one tile row each.
pub(super) const GROUP: usize = MAX_TILE_ROWS;

/// A layer's sizes.
#[derive(Clone, Copy, Debug)]
pub(super) struct Dims {
    pub cell: RecurrentCell,
    pub steps: usize,
    pub input: usize,
    pub hidden: usize,
    /// Gate rows, `gates · hidden`.
    pub rows: usize,
    /// Panels of [`PANEL`] gate rows covering `rows`.
    pub panels: usize,
    /// Panels of [`PANEL`] hidden units covering `hidden`.
    pub hidden_panels: usize,
}

impl Dims {
    pub fn new(cell: RecurrentCell, steps: usize, input: usize, hidden: usize) -> Dims {
        let rows = cell.gates() * hidden;
        Dims {
            cell,
            steps,
            input,
            hidden,
            rows,
            panels: rows.div_ceil(PANEL),
            hidden_panels: hidden.div_ceil(PANEL),
        }
    }

    /// Values kept per window and step: LSTM i, f, g, o, c, tanh(c); GRU
    /// r, z, n, the hidden side of n (`W_hn·h + b_hn`) and the previous h.
    pub fn kept(&self) -> usize {
        match self.cell {
            RecurrentCell::Lstm => 6 * self.hidden,
            RecurrentCell::Gru => 5 * self.hidden,
        }
    }

    /// Gate-gradient values per window in the panel layout `[panel][step][PANEL]`.
    pub fn gate_grad_len(&self) -> usize {
        self.panels * self.steps * PANEL
    }

    /// The time a direction reads at its `s`-th step.
    pub fn time(&self, reverse: bool, s: usize) -> usize {
        if reverse {
            self.steps - 1 - s
        } else {
            s
        }
    }
}

/// One direction's weights in the tile's layouts, refreshed from the
/// parameters before every forward pass.
#[derive(Default)]
pub(super) struct Packed {
    /// `W_ihᵀ` by panel: `[panel][input][PANEL]`, zero past the gate rows.
    pub w_x: Vec<f32>,
    /// `W_hhᵀ` by panel: `[panel][hidden][PANEL]`.
    pub w_h: Vec<f32>,
    /// What the input side starts from: `b_ih + b_hh`, except GRU's n
    /// block, whose `b_hn` sits inside `r ⊙ (…)` and stays on the hidden side.
    pub b_x: Vec<f32>,
    /// What the hidden side starts from: GRU's `b_hn`, 0 elsewhere.
    pub b_h: Vec<f32>,
    /// `W_hh` by hidden-unit panel, for `dh = dA · W_hh`:
    /// `[hidden panel][gate row][PANEL]`.
    pub w_back: Vec<f32>,
}

impl Packed {
    /// From PyTorch's layouts: `w_ih` `[rows][input]`, `w_hh` `[rows][hidden]`.
    pub fn fill(&mut self, d: &Dims, w_ih: &[f32], w_hh: &[f32], b_ih: &[f32], b_hh: &[f32]) {
        let (rows, input, hidden) = (d.rows, d.input, d.hidden);
        let width = d.panels * PANEL;
        let reset = |v: &mut Vec<f32>, len: usize| {
            v.clear();
            v.resize(len, 0.0);
        };
        reset(&mut self.w_x, width * input);
        reset(&mut self.w_h, width * hidden);
        reset(&mut self.b_x, width);
        reset(&mut self.b_h, width);
        reset(&mut self.w_back, d.hidden_panels * rows * PANEL);
        let n_block = match d.cell {
            RecurrentCell::Gru => 2 * hidden..3 * hidden,
            RecurrentCell::Lstm => 0..0,
        };
        for g in 0..rows {
            let (p, j) = (g / PANEL, g % PANEL);
            for i in 0..input {
                self.w_x[(p * input + i) * PANEL + j] = w_ih[g * input + i];
            }
            for k in 0..hidden {
                self.w_h[(p * hidden + k) * PANEL + j] = w_hh[g * hidden + k];
                self.w_back[((k / PANEL) * rows + g) * PANEL + k % PANEL] = w_hh[g * hidden + k];
            }
            if n_block.contains(&g) {
                self.b_x[g] = b_ih[g];
                self.b_h[g] = b_hh[g];
            } else {
                self.b_x[g] = b_ih[g] + b_hh[g];
            }
        }
    }
}

/// e^x in f32 to about 2 ulp (Cephes' `expf` polynomial), branch-free so
/// that loops over it vectorize; x is clamped to where e^x is a normal float.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // 1.5 · 2^23: adding it rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    // ln 2 in two parts, so that x − n·ln 2 is exact to f32.
    let r = (x - n * 0.693_359_4) - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_2e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e_r = p * r * r + r + 1.0;
    let exponent = shifted
        .to_bits()
        .wrapping_sub(ROUND.to_bits())
        .wrapping_add(127)
        << 23;
    e_r * f32::from_bits(exponent)
}

/// The logistic sigmoid.
#[inline(always)]
pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh, as (1 − e^{−2|x|}) / (1 + e^{−2|x|}) with x's sign.
#[inline(always)]
pub(super) fn tanh(x: f32) -> f32 {
    let e = exp(-2.0 * x.abs());
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

/// One LSTM step of one window: `x`, `h` are the two sides' gate sums,
/// `kept` receives i, f, g, o, c, tanh(c).
#[inline(always)]
fn lstm_step(hd: usize, x: &[f32], h_side: &[f32], h: &mut [f32], c: &mut [f32], kept: &mut [f32]) {
    let (x, hs) = (&x[..4 * hd], &h_side[..4 * hd]);
    let (h, c) = (&mut h[..hd], &mut c[..hd]);
    let (k_i, rest) = kept[..6 * hd].split_at_mut(hd);
    let (k_f, rest) = rest.split_at_mut(hd);
    let (k_g, rest) = rest.split_at_mut(hd);
    let (k_o, rest) = rest.split_at_mut(hd);
    let (k_c, k_tc) = rest.split_at_mut(hd);
    let (xi, xf, xg, xo) = (&x[..hd], &x[hd..2 * hd], &x[2 * hd..3 * hd], &x[3 * hd..]);
    let (hi, hf, hg, ho) = (
        &hs[..hd],
        &hs[hd..2 * hd],
        &hs[2 * hd..3 * hd],
        &hs[3 * hd..],
    );
    for j in 0..hd {
        let i = sigmoid(xi[j] + hi[j]);
        let f = sigmoid(xf[j] + hf[j]);
        let g = tanh(xg[j] + hg[j]);
        let o = sigmoid(xo[j] + ho[j]);
        let cn = f * c[j] + i * g;
        let tc = tanh(cn);
        c[j] = cn;
        h[j] = o * tc;
        (k_i[j], k_f[j], k_g[j], k_o[j], k_c[j], k_tc[j]) = (i, f, g, o, cn, tc);
    }
}

/// One GRU step of one window; `kept` receives r, z, n, `W_hn·h + b_hn`, h before.
#[inline(always)]
fn gru_step(hd: usize, x: &[f32], h_side: &[f32], h: &mut [f32], kept: &mut [f32]) {
    let (x, hs, h) = (&x[..3 * hd], &h_side[..3 * hd], &mut h[..hd]);
    let (k_r, rest) = kept[..5 * hd].split_at_mut(hd);
    let (k_z, rest) = rest.split_at_mut(hd);
    let (k_n, rest) = rest.split_at_mut(hd);
    let (k_hn, k_hp) = rest.split_at_mut(hd);
    let (xr, xz, xn) = (&x[..hd], &x[hd..2 * hd], &x[2 * hd..]);
    let (hr, hz, hn) = (&hs[..hd], &hs[hd..2 * hd], &hs[2 * hd..]);
    for j in 0..hd {
        let r = sigmoid(xr[j] + hr[j]);
        let z = sigmoid(xz[j] + hz[j]);
        let n = tanh(xn[j] + r * hn[j]);
        let hp = h[j];
        h[j] = (1.0 - z) * n + z * hp;
        (k_r[j], k_z[j], k_n[j], k_hn[j], k_hp[j]) = (r, z, n, hn[j], hp);
    }
}

/// LSTM's step backward for one window. In: `dh`, `dc` after the step;
/// out: `dc` before it, `dh` the part not through the gates (0), `da` the
/// gate pre-activations' gradient (both sides alike).
#[inline(always)]
fn lstm_back(
    hd: usize,
    kept: &[f32],
    c_prev: &[f32],
    dh: &mut [f32],
    dc: &mut [f32],
    da: &mut [f32],
) {
    let k = &kept[..6 * hd];
    let (ki, kf, kg) = (&k[..hd], &k[hd..2 * hd], &k[2 * hd..3 * hd]);
    let (ko, ktc) = (&k[3 * hd..4 * hd], &k[5 * hd..6 * hd]);
    let (c_prev, dh, dc) = (&c_prev[..hd], &mut dh[..hd], &mut dc[..hd]);
    let (da_i, rest) = da[..4 * hd].split_at_mut(hd);
    let (da_f, rest) = rest.split_at_mut(hd);
    let (da_g, da_o) = rest.split_at_mut(hd);
    for j in 0..hd {
        let (i, f, g, o, tc) = (ki[j], kf[j], kg[j], ko[j], ktc[j]);
        let d_h = dh[j];
        let d_o = d_h * tc;
        let d_c = dc[j] + d_h * o * (1.0 - tc * tc);
        dc[j] = d_c * f;
        dh[j] = 0.0;
        da_i[j] = d_c * g * i * (1.0 - i);
        da_f[j] = d_c * c_prev[j] * f * (1.0 - f);
        da_g[j] = d_c * i * (1.0 - g * g);
        da_o[j] = d_o * o * (1.0 - o);
    }
}

/// GRU's step backward for one window. In: `dh` after the step; out: `dh`
/// the part not through the gates (`z ⊙ dh`), `da_h` the hidden side's
/// gate gradient, `da_x` the input side's (they differ in the n block).
#[inline(always)]
fn gru_back(hd: usize, kept: &[f32], dh: &mut [f32], da_h: &mut [f32], da_x: &mut [f32]) {
    let k = &kept[..5 * hd];
    let (kr, kz, kn) = (&k[..hd], &k[hd..2 * hd], &k[2 * hd..3 * hd]);
    let (khn, khp) = (&k[3 * hd..4 * hd], &k[4 * hd..5 * hd]);
    let dh = &mut dh[..hd];
    let (dh_r, rest) = da_h[..3 * hd].split_at_mut(hd);
    let (dh_z, dh_n) = rest.split_at_mut(hd);
    let (dx_r, rest) = da_x[..3 * hd].split_at_mut(hd);
    let (dx_z, dx_n) = rest.split_at_mut(hd);
    for j in 0..hd {
        let (r, z, n, hn, hp) = (kr[j], kz[j], kn[j], khn[j], khp[j]);
        let d_h = dh[j];
        dh[j] = d_h * z;
        let d_an = d_h * (1.0 - z) * (1.0 - n * n);
        let d_ar = d_an * hn * r * (1.0 - r);
        let d_az = d_h * (hp - n) * z * (1.0 - z);
        (dh_r[j], dh_z[j], dh_n[j]) = (d_ar, d_az, d_an * r);
        (dx_r[j], dx_z[j], dx_n[j]) = (d_ar, d_az, d_an);
    }
}

/// A group's forward pass in one direction.
pub(super) struct ForwardPiece<'a> {
    pub dims: Dims,
    pub packed: &'a Packed,
    pub reverse: bool,
    /// The group's windows, `[window][step][input]`.
    pub windows: &'a [f32],
    /// Windows in the group, at most [`GROUP`].
    pub count: usize,
    /// Training: the kept values `[window][time][kept]` and the hidden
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
    let (hd, input, panels, steps) = (d.hidden, d.input, d.panels, d.steps);
    let width = panels * PANEL;
    let kept_len = d.kept();
    let mut h = vec![0.0f32; GROUP * hd];
    let mut c = vec![0.0f32; GROUP * hd];
    let mut acc_x = vec![[0.0f32; PANEL]; panels * GROUP];
    let mut acc_h = vec![[0.0f32; PANEL]; panels * GROUP];
    let (mut sum_x, mut sum_h) = (vec![0.0f32; width], vec![0.0f32; width]);
    let mut scratch_kept = vec![0.0f32; kept_len];
    for s in 0..steps {
        let t = d.time(reverse, s);
        for p in 0..panels {
            let tiles = p * GROUP..p * GROUP + count;
            let mut rows: [&[f32]; GROUP] = [&[]; GROUP];
            for (r, row) in rows.iter_mut().take(count).enumerate() {
                *row = &windows[(r * steps + t) * input..][..input];
            }
            for acc in &mut acc_x[tiles.clone()] {
                acc.copy_from_slice(&packed.b_x[p * PANEL..(p + 1) * PANEL]);
            }
            let w_x = &packed.w_x[p * input * PANEL..(p + 1) * input * PANEL];
            kernels.tile_rows(&rows[..count], w_x, &mut acc_x[tiles.clone()]);
            for (r, row) in rows.iter_mut().take(count).enumerate() {
                *row = &h[r * hd..(r + 1) * hd];
            }
            for acc in &mut acc_h[tiles.clone()] {
                acc.copy_from_slice(&packed.b_h[p * PANEL..(p + 1) * PANEL]);
            }
            let w_h = &packed.w_h[p * hd * PANEL..(p + 1) * hd * PANEL];
            kernels.tile_rows(&rows[..count], w_h, &mut acc_h[tiles]);
        }
        for r in 0..count {
            for p in 0..panels {
                sum_x[p * PANEL..(p + 1) * PANEL].copy_from_slice(&acc_x[p * GROUP + r]);
                sum_h[p * PANEL..(p + 1) * PANEL].copy_from_slice(&acc_h[p * GROUP + r]);
            }
            let h_r = &mut h[r * hd..(r + 1) * hd];
            let kept: &mut [f32] = match keep.as_mut() {
                Some((kept, before)) => {
                    let before = &mut before[r * hd * steps..(r + 1) * hd * steps];
                    for (k, &v) in h_r.iter().enumerate() {
                        before[k * steps + t] = v;
                    }
                    &mut kept[(r * steps + t) * kept_len..][..kept_len]
                }
                None => &mut scratch_kept,
            };
            match d.cell {
                RecurrentCell::Lstm => {
                    let c_r = &mut c[r * hd..(r + 1) * hd];
                    lstm_step(hd, &sum_x, &sum_h, h_r, c_r, kept);
                }
                RecurrentCell::Gru => gru_step(hd, &sum_x, &sum_h, h_r, kept),
            }
        }
    }
    h.truncate(count * hd);
    h
}

/// A group's backward pass in one direction, after its forward pass.
pub(super) struct BackwardPiece<'a> {
    pub dims: Dims,
    pub packed: &'a Packed,
    pub reverse: bool,
    pub count: usize,
    /// d(loss)/d(last hidden state), `count × hidden`.
    pub d_last: Vec<f32>,
    /// What the forward pass kept, `[window][time][kept]`.
    pub kept: &'a [f32],
    /// Out: the hidden side's gate gradients, `[window][panel][time][PANEL]`
    /// (LSTM's input side too).
    pub grad_h: &'a mut [f32],
    /// Out, GRU only: the input side's, in the same layout.
    pub grad_x: Option<&'a mut [f32]>,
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

/// `row` (`rows` values) into the panel layout of one window at time `t`.
#[inline(always)]
fn scatter(row: &[f32], panels_of_window: &mut [f32], steps: usize, t: usize) {
    for (p, chunk) in row.chunks(PANEL).enumerate() {
        panels_of_window[(p * steps + t) * PANEL..][..chunk.len()].copy_from_slice(chunk);
    }
}

#[inline(always)]
fn backward_generic(kernels: Kernels, piece: BackwardPiece<'_>) {
    let BackwardPiece {
        dims: d,
        packed,
        reverse,
        count,
        d_last: mut dh,
        kept,
        grad_h,
        mut grad_x,
    } = piece;
    let (hd, rows, steps, hp) = (d.hidden, d.rows, d.steps, d.hidden_panels);
    let kept_len = d.kept();
    let window_grads = d.gate_grad_len();
    let mut dc = vec![0.0f32; count * hd];
    let zeros = vec![0.0f32; hd];
    let mut da_h = vec![0.0f32; GROUP * rows];
    let mut da_x = vec![0.0f32; rows];
    let mut acc = vec![[0.0f32; PANEL]; hp * GROUP];
    for s in (0..steps).rev() {
        let t = d.time(reverse, s);
        for r in 0..count {
            let k = &kept[(r * steps + t) * kept_len..][..kept_len];
            let dh_r = &mut dh[r * hd..(r + 1) * hd];
            let da_r = &mut da_h[r * rows..(r + 1) * rows];
            let grads = &mut grad_h[r * window_grads..(r + 1) * window_grads];
            match d.cell {
                RecurrentCell::Lstm => {
                    let c_prev = if s > 0 {
                        let tp = d.time(reverse, s - 1);
                        &kept[(r * steps + tp) * kept_len + 4 * hd..][..hd]
                    } else {
                        &zeros[..]
                    };
                    let dc_r = &mut dc[r * hd..(r + 1) * hd];
                    lstm_back(hd, k, c_prev, dh_r, dc_r, da_r);
                }
                RecurrentCell::Gru => {
                    gru_back(hd, k, dh_r, da_r, &mut da_x);
                    let gx = grad_x
                        .as_mut()
                        .expect("GRU keeps the input side's gradients");
                    scatter(
                        &da_x,
                        &mut gx[r * window_grads..(r + 1) * window_grads],
                        steps,
                        t,
                    );
                }
            }
            scatter(da_r, grads, steps, t);
        }
        if s == 0 {
            break; // the state before the first step is fixed at zero
        }
        // dh before the step: the part not through the gates plus dA · W_hh.
        let mut a: [&[f32]; GROUP] = [&[]; GROUP];
        for (r, row) in a.iter_mut().take(count).enumerate() {
            *row = &da_h[r * rows..(r + 1) * rows];
        }
        for q in 0..hp {
            let units = q * PANEL..((q + 1) * PANEL).min(hd);
            for r in 0..count {
                let tile = &mut acc[q * GROUP + r];
                tile.fill(0.0);
                tile[..units.len()].copy_from_slice(&dh[r * hd + units.start..r * hd + units.end]);
            }
            let w = &packed.w_back[q * rows * PANEL..(q + 1) * rows * PANEL];
            kernels.tile_rows(&a[..count], w, &mut acc[q * GROUP..q * GROUP + count]);
            for r in 0..count {
                let tile = &acc[q * GROUP + r];
                dh[r * hd + units.start..r * hd + units.end].copy_from_slice(&tile[..units.len()]);
            }
        }
    }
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

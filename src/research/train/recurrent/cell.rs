//! The cell's arithmetic for one window and one step over whole vectors
//! of units: the forward step (keeping what its backward step needs) and
//! the backward step, with branch-free polynomial activations so that the
//! loops vectorize. The internal layouts are `layout`'s.

use super::layout::LANES;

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
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh, as (1 − e^{−2|x|}) / (1 + e^{−2|x|}) with x's sign.
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let e = exp(-2.0 * x.abs());
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

/// `LANES` values of `s` from `at`: a fixed length, so that the loops over
/// it vectorize without a remainder (the hidden units are padded to a
/// multiple of `LANES`).
#[inline(always)]
fn lanes(s: &[f32], at: usize) -> &[f32; LANES] {
    s[at..at + LANES].try_into().expect("LANES values")
}

#[inline(always)]
fn lanes_mut(s: &mut [f32], at: usize) -> &mut [f32; LANES] {
    (&mut s[at..at + LANES]).try_into().expect("LANES values")
}

/// One LSTM step of one window over `hp` (padded) units: `sum` holds the
/// gate sums (i, f, g, o blocks); `kept` receives i, f, g, o, c, tanh(c).
#[inline(always)]
pub(super) fn lstm_step(hp: usize, sum: &[f32], h: &mut [f32], c: &mut [f32], kept: &mut [f32]) {
    for u in (0..hp).step_by(LANES) {
        let (si, sf) = (lanes(sum, u), lanes(sum, hp + u));
        let (sg, so) = (lanes(sum, 2 * hp + u), lanes(sum, 3 * hp + u));
        let mut v = [[0.0f32; LANES]; 6];
        let (hv, cv) = (lanes_mut(h, u), lanes_mut(c, u));
        for j in 0..LANES {
            let (i, f) = (sigmoid(si[j]), sigmoid(sf[j]));
            let (g, o) = (tanh(sg[j]), sigmoid(so[j]));
            let cn = f * cv[j] + i * g;
            let tc = tanh(cn);
            cv[j] = cn;
            hv[j] = o * tc;
            (v[0][j], v[1][j], v[2][j], v[3][j], v[4][j], v[5][j]) = (i, f, g, o, cn, tc);
        }
        for (q, values) in v.iter().enumerate() {
            *lanes_mut(kept, q * hp + u) = *values;
        }
    }
}

/// One GRU step of one window: `sum` holds r, z, n's input side, n's
/// hidden side; `kept` receives r, z, n, n's hidden side, h before.
#[inline(always)]
pub(super) fn gru_step(hp: usize, sum: &[f32], h: &mut [f32], kept: &mut [f32]) {
    for u in (0..hp).step_by(LANES) {
        let (sr, sz) = (lanes(sum, u), lanes(sum, hp + u));
        let (sn, hn) = (lanes(sum, 2 * hp + u), lanes(sum, 3 * hp + u));
        let mut v = [[0.0f32; LANES]; 3];
        let hv = lanes_mut(h, u);
        let before = *hv;
        for j in 0..LANES {
            let (r, z) = (sigmoid(sr[j]), sigmoid(sz[j]));
            let n = tanh(sn[j] + r * hn[j]);
            hv[j] = (1.0 - z) * n + z * before[j];
            (v[0][j], v[1][j], v[2][j]) = (r, z, n);
        }
        for (q, values) in [v[0], v[1], v[2], *hn, before].iter().enumerate() {
            *lanes_mut(kept, q * hp + u) = *values;
        }
    }
}

/// LSTM's step backward for one window. In: `dh`, `dc` after the step;
/// out: `dc` before it, `dh` the part not through the gates (0), `da` the
/// gate sums' gradient (i, f, g, o blocks).
#[inline(always)]
pub(super) fn lstm_back(
    hp: usize,
    kept: &[f32],
    c_prev: &[f32],
    dh: &mut [f32],
    dc: &mut [f32],
    da: &mut [f32],
) {
    for u in (0..hp).step_by(LANES) {
        let (i, f, g) = (lanes(kept, u), lanes(kept, hp + u), lanes(kept, 2 * hp + u));
        let (o, tc, cp) = (
            lanes(kept, 3 * hp + u),
            lanes(kept, 5 * hp + u),
            lanes(c_prev, u),
        );
        let mut v = [[0.0f32; LANES]; 4];
        let (dhv, dcv) = (lanes_mut(dh, u), lanes_mut(dc, u));
        for j in 0..LANES {
            let d_h = dhv[j];
            let d_c = dcv[j] + d_h * o[j] * (1.0 - tc[j] * tc[j]);
            dcv[j] = d_c * f[j];
            dhv[j] = 0.0;
            v[0][j] = d_c * g[j] * i[j] * (1.0 - i[j]);
            v[1][j] = d_c * cp[j] * f[j] * (1.0 - f[j]);
            v[2][j] = d_c * i[j] * (1.0 - g[j] * g[j]);
            v[3][j] = d_h * tc[j] * o[j] * (1.0 - o[j]);
        }
        for (q, values) in v.iter().enumerate() {
            *lanes_mut(da, q * hp + u) = *values;
        }
    }
}

/// GRU's step backward for one window. In: `dh` after the step; out: `dh`
/// the part not through the gates (`z ⊙ dh`), `da` the gate sums'
/// gradient (r, z, n's input side, n's hidden side).
#[inline(always)]
pub(super) fn gru_back(hp: usize, kept: &[f32], dh: &mut [f32], da: &mut [f32]) {
    for u in (0..hp).step_by(LANES) {
        let (r, z, n) = (lanes(kept, u), lanes(kept, hp + u), lanes(kept, 2 * hp + u));
        let (hn, before) = (lanes(kept, 3 * hp + u), lanes(kept, 4 * hp + u));
        let mut v = [[0.0f32; LANES]; 4];
        let dhv = lanes_mut(dh, u);
        for j in 0..LANES {
            let d_h = dhv[j];
            dhv[j] = d_h * z[j];
            let d_n = d_h * (1.0 - z[j]) * (1.0 - n[j] * n[j]);
            v[0][j] = d_n * hn[j] * r[j] * (1.0 - r[j]);
            v[1][j] = d_h * (before[j] - n[j]) * z[j] * (1.0 - z[j]);
            v[2][j] = d_n;
            v[3][j] = d_n * r[j];
        }
        for (q, values) in v.iter().enumerate() {
            *lanes_mut(da, q * hp + u) = *values;
        }
    }
}

//! The dense layers as GEMMs over the batch: each 64-column weight panel
//! is widened block by block (f16, int8) and read once per batch by the
//! register-blocked tile, split into pieces for every thread; and the
//! activations that follow.

use crate::core::model::Activation;

use super::kernels::{self, Kernels, PANEL};
use super::packed::{PackedDense, PackedStage, PanelStore};
use super::{grow, CpuBackend, DENSE_KC};

impl CpuBackend {
    /// One dense layer on `batch` rows of `x` (`[batch][in]`), through the
    /// same pool and kernels as inference: `[batch][out]`, activated. For
    /// per-layer tests at shapes the model does not have.
    pub fn dense_layer(&self, layer: &PackedDense, x: &[f32], batch: usize) -> Vec<f32> {
        assert_eq!(x.len(), batch * layer.in_features, "x is [batch][in]");
        let mut acc = Vec::new();
        let mut y = vec![0.0; batch * layer.out_features];
        self.pool
            .install(|| self.dense(layer, layer.activation, x, batch, &mut acc, &mut y));
        y
    }

    /// `y = activation(x · Wᵀ · scale + b)` for `batch` rows of `x`.
    pub(super) fn dense(
        &self,
        layer: &PackedDense,
        activation: Activation,
        x: &[f32],
        batch: usize,
        acc: &mut Vec<f32>,
        y: &mut [f32],
    ) {
        let k_len = layer.in_features;
        grow(acc, layer.panels * batch * PANEL);
        let acc = &mut acc[..layer.panels * batch * PANEL];
        // Enough pieces for every thread, each a whole number of tiles.
        let tile_rows = self.kernels.isa().tile_rows();
        let splits = (2 * self.threads).div_ceil(layer.panels).max(1);
        let rows_per_piece = batch.div_ceil(splits).div_ceil(tile_rows) * tile_rows;
        self.for_each_piece(acc, batch * PANEL, |p, panel_acc| {
            self.for_each_piece(panel_acc, rows_per_piece * PANEL, |c, piece| {
                piece.fill(0.0);
                let r0 = c * rows_per_piece;
                let rows = piece.len() / PANEL;
                let tiles: &mut [[f32; PANEL]] = bytemuck::cast_slice_mut(piece);
                let streaming = matches!(layer.store, PanelStore::F32(_));
                let mut scratch = self.thread_scratch();
                for kb in (0..k_len).step_by(DENSE_KC) {
                    let kc = DENSE_KC.min(k_len - kb);
                    let at = (p * k_len + kb) * PANEL;
                    let block: &[f32] = match &layer.store {
                        PanelStore::F32(w) => &w[at..at + kc * PANEL],
                        PanelStore::F16(w) => {
                            self.kernels
                                .widen_f16(&w[at..at + kc * PANEL], &mut scratch.block);
                            &scratch.block[..kc * PANEL]
                        }
                        PanelStore::Int8 { values, .. } => {
                            self.kernels
                                .widen_i8(&values[at..at + kc * PANEL], &mut scratch.block);
                            &scratch.block[..kc * PANEL]
                        }
                    };
                    for t in (0..rows).step_by(tile_rows) {
                        let n = tile_rows.min(rows - t);
                        // The next tile's rows: a short run of lines each,
                        // a row (in_features values) apart, which the
                        // hardware prefetcher does not follow in time.
                        // Fetched while this tile computes.
                        for i in t + n..(t + n + tile_rows).min(rows) {
                            let row = &x[(r0 + i) * k_len + kb..][..kc];
                            for line in (0..kc).step_by(16) {
                                kernels::prefetch_hint(row[line..].as_ptr(), 0);
                            }
                        }
                        let mut a: [&[f32]; kernels::MAX_TILE_ROWS] = [&[]; kernels::MAX_TILE_ROWS];
                        for (i, row) in a.iter_mut().take(n).enumerate() {
                            *row = &x[(r0 + t + i) * k_len + kb..][..kc];
                        }
                        if streaming {
                            self.kernels
                                .tile_rows_streaming(&a[..n], block, &mut tiles[t..t + n]);
                        } else {
                            self.kernels.tile_rows(&a[..n], block, &mut tiles[t..t + n]);
                        }
                    }
                }
            });
        });
        let n_out = layer.out_features;
        let scale = match &layer.store {
            PanelStore::Int8 { scale, .. } => Some(scale.as_slice()),
            _ => None,
        };
        let acc = &*acc;
        self.for_each_piece(y, n_out, |b, row| {
            for (n, v) in row.iter_mut().enumerate() {
                let a = acc[((n / PANEL) * batch + b) * PANEL + n % PANEL];
                *v = match scale {
                    Some(s) => a * s[n] + layer.bias[n],
                    None => a + layer.bias[n],
                };
            }
            activate(row, activation);
        });
    }
}

/// One panel's tile calls for all rows of `a`, in groups the ISA fits.
pub(super) fn tile_panel(
    kernels: &Kernels,
    a: &[&[f32]],
    block: &[f32],
    tiles: &mut [[f32; PANEL]],
    panel: usize,
    panels: usize,
) {
    // `tiles` is [row][panel]: row i's tile for this panel is i · panels + panel.
    let step = kernels.isa().tile_rows();
    let mut acc = [[0.0f32; PANEL]; kernels::MAX_TILE_ROWS];
    for t in (0..a.len()).step_by(step) {
        let n = step.min(a.len() - t);
        for i in 0..n {
            acc[i] = tiles[(t + i) * panels + panel];
        }
        kernels.tile_rows(&a[t..t + n], block, &mut acc[..n]);
        for i in 0..n {
            tiles[(t + i) * panels + panel] = acc[i];
        }
    }
}

pub(super) fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// The stage head's sigmoid or softmax over one window's `logits`, into
/// `p` (as long as `logits`).
pub(super) fn head_probabilities_into(stage: &PackedStage, logits: &[f32], p: &mut [f32]) {
    p.copy_from_slice(logits);
    if let Some(last) = stage.dense.last() {
        activate(p, last.activation);
    }
}

pub(super) fn activate(row: &mut [f32], activation: Activation) {
    match activation {
        Activation::Identity => {}
        Activation::Relu => row.iter_mut().for_each(|v| *v = v.max(0.0)),
        Activation::Sigmoid => row.iter_mut().for_each(|v| *v = sigmoid(*v)),
        Activation::Softmax => {
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0;
            for v in row.iter_mut() {
                *v = (*v - max).exp();
                sum += *v;
            }
            row.iter_mut().for_each(|v| *v /= sum);
        }
    }
}

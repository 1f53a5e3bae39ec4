//! Lowering helpers shared by the optimized backends: the weight storage
//! precisions, int8 quantization and batch-norm folding. The GPU and the
//! native CPU backend both lower a [`crate::core::model::Model`] with these, so the
//! two quantize and fold identically.

/// How an optimized backend stores dense weights (f32 accumulation in every case).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Precision {
    /// f32 everywhere.
    #[default]
    F32,
    /// Every dense layer's weights as f16, unpacked to f32 in the shader.
    F16,
    /// fc1 (the 12 800-wide layer, 99 % of the weight bytes) as int8 with one
    /// scale per output row; the other dense layers in f32.
    Int8,
}

impl Precision {
    /// The precision's name on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::Int8 => "int8",
        }
    }
}

/// Quantizes one row to int8 with a symmetric scale: q = round(w / max|row| · 127),
/// clamped to ±127, written to `out`. Returns max |w|, the dequantization
/// scale (`w ≈ q / 127 · max`).
pub fn quantize_row_int8(row: &[f32], out: &mut [i8]) -> f32 {
    let max = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let scale = if max > 0.0 { 127.0 / max } else { 0.0 };
    for (q, v) in out.iter_mut().zip(row) {
        *q = (v * scale).round().clamp(-127.0, 127.0) as i8;
    }
    max
}

/// Batch norm in eval mode as a per-channel affine map `x · scale + shift`,
/// computed once in f64 at load time.
pub fn fold_batch_norm(
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f64,
) -> (Vec<f32>, Vec<f32>) {
    let scale: Vec<f64> = gamma
        .iter()
        .zip(var)
        .map(|(g, v)| *g as f64 / (*v as f64 + eps).sqrt())
        .collect();
    let shift = beta
        .iter()
        .zip(mean)
        .zip(&scale)
        .map(|((b, m), s)| (*b as f64 - *m as f64 * s) as f32)
        .collect();
    (scale.into_iter().map(|s| s as f32).collect(), shift)
}

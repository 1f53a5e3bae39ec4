//! The two convolution blocks of every CNN stage, trained as one layer:
//! conv1 (1 → 64, 3 × 3, padding 1) with optional batch norm, ReLU, the
//! 2 × 2 pool, dropout, conv2 (64 → 64) with optional batch norm, ReLU, the
//! 'same' pool and the flatten.
//!
//! Internal layouts are channels-last (`[row][column][64]`), so that the
//! three convolution GEMMs of conv2 (forward, input gradient, weight
//! gradient) read their operands in place on the CPU backend's register
//! tile; see `forward.rs` and `backward.rs` for each one's geometry.
//! conv1 is cheap (2.8 MFLOP a window) and is recomputed where the backward
//! pass needs it instead of keeping its 400 × 6 × 64 output.

use std::collections::BTreeMap;

use super::layer::{Param, Pass, TrainLayer};
use crate::backend::cpu::kernels::Kernels;
use crate::core::model::{Conv2d, Layer, MaxPool};
use crate::core::weights::Tensor;
use crate::error::{Error, Result};

mod backward;
mod forward;
#[cfg(test)]
mod reference;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_candle;

/// Channels of both convolutions.
const C: usize = 64;
/// The window: rows (samples) and columns (axes).
const H1: usize = 400;
const W1: usize = 6;
/// After the first pool.
const H2: usize = 200;
const W2: usize = 3;
/// conv2's output positions per window.
const P2: usize = H2 * W2;
/// After the second ('same') pool.
const H3: usize = 100;
const W3: usize = 2;
/// Values a window gives.
const OUT: usize = C * H3 * W3;
/// Cells per row of a slab: a zero column, the 3 real ones; the next row's
/// zero column is the right neighbour of the last real column.
const SW: usize = 4;
/// Cells of a slab: a zero row above and below the 200 real ones, and two
/// cells so that the last tap of the last position stays inside.
const SLAB: usize = (H2 + 2) * SW + 2;
/// conv2 positions in slab indexing (`y · SW + x`, the `x = 3` ones zero),
/// the k dimension of the weight gradient's GEMM.
const QT: usize = H2 * SW;
/// Momentum of the running statistics (PyTorch's default).
const MOMENTUM: f64 = 0.1;

/// A 64-value cell of a channels-last map.
type Cell = [f32; C];

/// A batch norm's parameters and running statistics.
struct BatchNorm {
    name: String,
    gamma: Param,
    beta: Param,
    running_mean: Vec<f32>,
    running_var: Vec<f32>,
}

/// The per-channel affine map a pass applies after a convolution:
/// `y = (z − mean) · invstd · gamma + beta`, `xhat = (z − mean) · invstd`
/// (mean 0 and the rest 1 without batch norm, which leaves `z` unchanged
/// bit for bit).
#[derive(Clone, Copy)]
struct Norm {
    mean: Cell,
    invstd: Cell,
    gamma: Cell,
    beta: Cell,
}

impl Norm {
    const IDENTITY: Norm = Norm {
        mean: [0.0; C],
        invstd: [1.0; C],
        gamma: [1.0; C],
        beta: [0.0; C],
    };

    #[inline(always)]
    fn xhat(&self, z: &Cell) -> Cell {
        std::array::from_fn(|c| (z[c] - self.mean[c]) * self.invstd[c])
    }

    #[inline(always)]
    fn apply(&self, z: &Cell) -> Cell {
        let x = self.xhat(z);
        std::array::from_fn(|c| x[c] * self.gamma[c] + self.beta[c])
    }
}

/// What the passes keep between steps (sized for the largest batch seen,
/// so no step allocates after the first).
#[derive(Default)]
struct Buffers {
    /// The batch's windows (conv1 is recomputed from them).
    input: Vec<f32>,
    /// Dropout's keep flags, `[window][c][200][3]` (the draw order).
    keep: Vec<u8>,
    /// Per window, pool1's output after dropout in a zero-bordered slab.
    slab: Vec<Cell>,
    /// Per window, conv2's output (bias added, before batch norm), `[600]`.
    z2: Vec<Cell>,
    /// Per window, Σ and Σ² (or Σ dy and Σ dy·xhat) per channel, and a bias's Σ dz.
    sums: Vec<forward::Sums>,
    /// Per window, which cell of each pool2 window won (255: none, the max
    /// was ≤ 0 so ReLU passes no gradient), `[100][2]`.
    win2: Vec<[u8; C]>,
    /// Per window, d(loss)/d(conv2 output) in a zero-bordered slab.
    dz_slab: Vec<Cell>,
    /// Per window, the same transposed, `[64][QT]`, zero where `x = 3`.
    dz_t: Vec<f32>,
    /// Per window, conv2's weight gradient `[9 taps][64 cout]` of 64 cin.
    dw2: Vec<Cell>,
    /// Per window, d(loss)/d(BN1 output) at the pool1 winners, `[600]`.
    dy1: Vec<Cell>,
    /// Per window, which cell of each pool1 window won (255: none), `[600]`.
    win1: Vec<[u8; C]>,
    /// Per window, conv1's weight gradient `[9 taps]` then its bias's.
    dw1: Vec<Cell>,
}

/// Runs `f` compiled for the kernels' instruction set: the element-wise
/// loops of the passes (inlined into `f`) then vectorize at its width.
/// No result changes with the width: Rust never contracts `a * b + c`
/// into a fused multiply-add, so every value is rounded as on the
/// portable path.
#[inline(always)]
fn on_isa<R>(k: Kernels, f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::backend::cpu::kernels::Isa;
        // SAFETY: `Kernels` exists only for an ISA this machine runs.
        match k.isa() {
            Isa::Avx512 => return unsafe { x86::avx512(f) },
            Isa::Avx2 => return unsafe { x86::avx2(f) },
            _ => {}
        }
    }
    let _ = k;
    f()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
    pub(super) unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
        f()
    }
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
        f()
    }
}

fn grow<T: Clone>(v: &mut Vec<T>, len: usize, zero: T) {
    if v.len() < len {
        v.resize(len, zero);
    }
}

impl Buffers {
    fn reserve(&mut self, batch: usize) {
        grow(&mut self.input, batch * H1 * W1, 0.0);
        grow(&mut self.keep, batch * C * P2, 0);
        grow(&mut self.slab, batch * SLAB, [0.0; C]);
        grow(&mut self.z2, batch * P2, [0.0; C]);
        grow(&mut self.sums, batch, [[0.0; C]; 3]);
        grow(&mut self.win2, batch * H3 * W3, [0; C]);
    }

    fn reserve_backward(&mut self, batch: usize) {
        grow(&mut self.dz_slab, batch * SLAB, [0.0; C]);
        grow(&mut self.dz_t, batch * C * QT, 0.0);
        grow(&mut self.dw2, batch * 9 * C, [0.0; C]);
        grow(&mut self.dy1, batch * P2, [0.0; C]);
        grow(&mut self.win1, batch * P2, [0; C]);
        grow(&mut self.dw1, batch * 10, [0.0; C]);
    }
}

/// conv1 (+ bn1) + ReLU + pool + dropout + conv2 (+ bn2) + ReLU + pool +
/// flatten: a window `[400][6]` in, 12 800 features `(c, h, w)` out.
pub struct ConvFeatures {
    conv1: (String, Param, Param),
    bn1: Option<BatchNorm>,
    conv2: (String, Param, Param),
    bn2: Option<BatchNorm>,
    dropout_rate: f32,
    bn_eps: f64,
    /// conv1's weights as `[9 taps][64]`.
    w1: Vec<f32>,
    /// conv2's weights for the forward GEMM: `[ky][kx · 64 + cin][cout]`.
    w2_forward: Vec<f32>,
    /// conv2's weights for the input gradient: `[ky][j · 64 + cout][cin]`,
    /// `kx = 2 − j` (the taps of one ky read a dZ run in reverse).
    w2_input_grad: Vec<f32>,
    /// The affine maps of the last forward pass.
    norm1: Norm,
    norm2: Norm,
    /// Batch of the last training forward pass (0: none since).
    trained_batch: usize,
    buffers: Buffers,
}

fn invalid(what: String) -> Error {
    Error::InvalidArgument(format!("convolution block: {what}"))
}

fn tensor(tensors: &BTreeMap<String, Tensor>, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
    let t = tensors
        .get(name)
        .ok_or_else(|| invalid(format!("tensor {name} is missing")))?;
    if t.shape != shape || t.data.len() != shape.iter().product::<usize>() {
        return Err(invalid(format!(
            "tensor {name} has shape {:?}, expected {shape:?}",
            t.shape
        )));
    }
    Ok(t.data.clone())
}

fn batch_norm(name: &str, tensors: &BTreeMap<String, Tensor>) -> Result<BatchNorm> {
    let get = |t: &str| tensor(tensors, &format!("{name}.{t}"), &[C]);
    Ok(BatchNorm {
        name: name.to_string(),
        gamma: Param::new(get("weight")?),
        beta: Param::new(get("bias")?),
        running_mean: get("running_mean")?,
        running_var: get("running_var")?,
    })
}

impl ConvFeatures {
    /// The block `layers` (a stage's layers from `conv1` through `Flatten`)
    /// with the stage's tensors (named relative to the stage, PyTorch
    /// layouts); `bn_eps` from the weights' metadata.
    pub fn new(layers: &[Layer], tensors: &BTreeMap<String, Tensor>, bn_eps: f64) -> Result<Self> {
        let mut rest = layers.iter().peekable();
        let mut conv = |cin: usize| -> Result<(String, Param, Param)> {
            match rest.next() {
                Some(Layer::Conv2d(
                    c @ Conv2d {
                        kernel: 3,
                        padding: 1,
                        ..
                    },
                )) if c.in_channels == cin && c.out_channels == C => {
                    let w = tensor(tensors, &format!("{}.weight", c.name), &[C, cin, 3, 3])?;
                    let b = tensor(tensors, &format!("{}.bias", c.name), &[C])?;
                    Ok((c.name.clone(), Param::new(w), Param::new(b)))
                }
                other => Err(invalid(format!(
                    "expected a 3×3 convolution {cin} → {C} with padding 1, found {other:?}"
                ))),
            }
        };
        let conv1 = conv(1)?;
        let conv2_etc = |rest: &mut std::iter::Peekable<std::slice::Iter<'_, Layer>>,
                         conv: &str,
                         after_pool: bool|
         -> Result<(Option<BatchNorm>, Option<f32>)> {
            let bn = match rest.peek() {
                Some(Layer::BatchNorm(b)) if b.channels == C => {
                    rest.next();
                    Some(batch_norm(&b.name, tensors)?)
                }
                _ => None,
            };
            for want in ["ReLU", "2×2/2 max pool"] {
                let ok = match rest.next() {
                    Some(Layer::Relu) => want == "ReLU",
                    Some(Layer::MaxPool(MaxPool { size: 2, stride: 2 })) => want != "ReLU",
                    _ => false,
                };
                if !ok {
                    return Err(invalid(format!("expected {want} after {conv}")));
                }
            }
            let dropout = match (after_pool, rest.next()) {
                (true, Some(Layer::Dropout { rate })) if (0.0..1.0).contains(rate) => Some(*rate),
                (false, Some(Layer::Flatten)) => None,
                (true, other) => {
                    return Err(invalid(format!(
                        "expected dropout after pool1, found {other:?}"
                    )))
                }
                (false, other) => {
                    return Err(invalid(format!(
                        "expected flatten after pool2, found {other:?}"
                    )))
                }
            };
            Ok((bn, dropout))
        };
        let (bn1, rate) = conv2_etc(&mut rest, &conv1.0, true)?;
        let conv2 = match rest.next() {
            Some(Layer::Conv2d(
                c @ Conv2d {
                    kernel: 3,
                    padding: 1,
                    ..
                },
            )) if c.in_channels == C && c.out_channels == C => {
                let w = tensor(tensors, &format!("{}.weight", c.name), &[C, C, 3, 3])?;
                let b = tensor(tensors, &format!("{}.bias", c.name), &[C])?;
                (c.name.clone(), Param::new(w), Param::new(b))
            }
            other => {
                return Err(invalid(format!(
                    "expected a 3×3 convolution {C} → {C} with padding 1, found {other:?}"
                )))
            }
        };
        let (bn2, _) = conv2_etc(&mut rest, &conv2.0, false)?;
        if let Some(extra) = rest.next() {
            return Err(invalid(format!(
                "unexpected layer {extra:?} after the flatten"
            )));
        }
        if bn_eps.is_nan() || bn_eps <= 0.0 {
            return Err(invalid(format!(
                "batch-norm eps must be positive, is {bn_eps}"
            )));
        }
        Ok(ConvFeatures {
            conv1,
            bn1,
            conv2,
            bn2,
            dropout_rate: rate.unwrap_or(0.0),
            bn_eps,
            w1: vec![0.0; 9 * C],
            w2_forward: vec![0.0; 9 * C * C],
            w2_input_grad: vec![0.0; 9 * C * C],
            norm1: Norm::IDENTITY,
            norm2: Norm::IDENTITY,
            trained_batch: 0,
            buffers: Buffers::default(),
        })
    }

    /// The weights in the GEMMs' layouts, from the parameters' PyTorch ones.
    fn pack_weights(&mut self) {
        let w1 = &self.conv1.1.value;
        for tap in 0..9 {
            for c in 0..C {
                self.w1[tap * C + c] = w1[c * 9 + tap];
            }
        }
        let w2 = &self.conv2.1.value;
        for cout in 0..C {
            for cin in 0..C {
                for ky in 0..3 {
                    for kx in 0..3 {
                        let v = w2[(cout * C + cin) * 9 + ky * 3 + kx];
                        self.w2_forward[((ky * 3 + kx) * C + cin) * C + cout] = v;
                        self.w2_input_grad[((ky * 3 + (2 - kx)) * C + cout) * C + cin] = v;
                    }
                }
            }
        }
    }
}

impl TrainLayer for ConvFeatures {
    fn input_len(&self) -> usize {
        H1 * W1
    }
    fn output_len(&self) -> usize {
        OUT
    }
    fn forward(&mut self, pass: &mut Pass<'_>, input: &[f32], batch: usize, output: &mut Vec<f32>) {
        self.forward_pass(pass, input, batch, output)
    }
    fn backward(
        &mut self,
        kernels: Kernels,
        d_output: &[f32],
        batch: usize,
        d_input: Option<&mut Vec<f32>>,
    ) {
        self.backward_pass(kernels, d_output, batch, d_input)
    }
    fn params_mut(&mut self) -> Vec<&mut Param> {
        let mut out = vec![&mut self.conv1.1, &mut self.conv1.2];
        if let Some(bn) = &mut self.bn1 {
            out.extend([&mut bn.gamma, &mut bn.beta]);
        }
        out.extend([&mut self.conv2.1, &mut self.conv2.2]);
        if let Some(bn) = &mut self.bn2 {
            out.extend([&mut bn.gamma, &mut bn.beta]);
        }
        out
    }
    fn tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        let mut put = |name: String, shape: Vec<usize>, data: &[f32]| {
            out.insert(
                name,
                Tensor {
                    shape,
                    data: data.to_vec(),
                },
            );
        };
        for (conv, cin) in [(&self.conv1, 1), (&self.conv2, C)] {
            put(
                format!("{}.weight", conv.0),
                vec![C, cin, 3, 3],
                &conv.1.value,
            );
            put(format!("{}.bias", conv.0), vec![C], &conv.2.value);
        }
        for bn in self.bn1.iter().chain(&self.bn2) {
            put(format!("{}.weight", bn.name), vec![C], &bn.gamma.value);
            put(format!("{}.bias", bn.name), vec![C], &bn.beta.value);
            put(
                format!("{}.running_mean", bn.name),
                vec![C],
                &bn.running_mean,
            );
            put(format!("{}.running_var", bn.name), vec![C], &bn.running_var);
        }
        out
    }
}

//! Dense layers: `Y = X · Wᵀ + b` (then ReLU, or nothing for the logits)
//! over a batch, forward and backward, as three GEMMs on the CPU backend's
//! register tile (see [`super::gemm`]).
//!
//! The weight parameter is kept in the tile's panel layout
//! (`[⌈out / 64⌉][in][64]`, zero in the padding columns) and its gradient is
//! written in the same layout, so neither the forward pass nor the
//! optimizer (elementwise) ever converts; only [`Dense::new`] and
//! [`TrainLayer::tensors`] see PyTorch's `[out][in]`. The padding stays
//! zero: its gradient is always zero, and Adam and AdamW move a zero
//! parameter with a zero gradient nowhere.

use std::collections::BTreeMap;

use rayon::prelude::*;

use super::gemm;
use super::layer::{Param, Pass, TrainLayer};
use crate::backend::cpu::kernels::{Kernels, PANEL};
use crate::core::model::Dense as DenseSpec;
use crate::core::weights::Tensor;
use crate::error::{Error, Result};

#[cfg(test)]
mod tests;

/// Output values per piece of the bias-and-activation pass.
const EPILOGUE_MIN_VALUES: usize = 4096;

/// One fully connected layer, with ReLU after it or none (the last layer
/// gives logits; its sigmoid or softmax is the loss's).
pub struct Dense {
    name: String,
    in_features: usize,
    out_features: usize,
    /// `⌈out_features / 64⌉`.
    panels: usize,
    relu: bool,
    /// The weight (panel layout) and the bias (`[out]`).
    params: Vec<Param>,
    /// Windows of the training forward pass kept for backward, if any.
    kept_batch: Option<usize>,
    /// The kept input, transposed: `[in][batch]` (the weight gradient's rows).
    input_t: Vec<f32>,
    /// The kept output (`[batch][out]`), for ReLU's mask.
    output: Vec<f32>,
    /// The forward GEMM's accumulators, `[panels][batch][64]`.
    acc: Vec<f32>,
    /// d(loss)/d(pre-activation) by panel: `[panels][batch][64]`.
    dz_panels: Vec<f32>,
    /// The same, each panel transposed: `[panels][⌈batch / 64⌉][64 outputs][64 windows]`.
    dz_t_panels: Vec<f32>,
    /// d(loss)/d(input), transposed: `[⌈batch / 64⌉][in][64 windows]`.
    d_input_t: Vec<f32>,
}

fn tensor<'a>(
    tensors: &'a BTreeMap<String, Tensor>,
    name: &str,
    shape: &[usize],
) -> Result<&'a Tensor> {
    let t = tensors
        .get(name)
        .ok_or_else(|| Error::InvalidArgument(format!("dense layer: tensor {name} is missing")))?;
    let len: usize = shape.iter().product();
    if t.shape != shape || t.data.len() != len {
        return Err(Error::InvalidArgument(format!(
            "dense layer: tensor {name} has shape {:?} ({} values), expected {shape:?}",
            t.shape,
            t.data.len()
        )));
    }
    Ok(t)
}

impl Dense {
    /// `spec` with the stage's tensors (`{name}.weight` `[out][in]`,
    /// `{name}.bias`); `relu`: whether ReLU follows (false for the last).
    pub fn new(spec: &DenseSpec, relu: bool, tensors: &BTreeMap<String, Tensor>) -> Result<Self> {
        let (name, n_in, n_out) = (&spec.name, spec.in_features, spec.out_features);
        if n_in == 0 || n_out == 0 {
            return Err(Error::InvalidArgument(format!(
                "dense layer {name}: {n_in} inputs and {n_out} outputs; both must be positive"
            )));
        }
        let weight = tensor(tensors, &format!("{name}.weight"), &[n_out, n_in])?;
        let bias = tensor(tensors, &format!("{name}.bias"), &[n_out])?;
        let panels = n_out.div_ceil(PANEL);
        let mut packed = vec![0.0; panels * n_in * PANEL];
        for (n, row) in weight.data.chunks_exact(n_in).enumerate() {
            let (p, j) = (n / PANEL, n % PANEL);
            for (k, v) in row.iter().enumerate() {
                packed[(p * n_in + k) * PANEL + j] = *v;
            }
        }
        Ok(Dense {
            name: name.clone(),
            in_features: n_in,
            out_features: n_out,
            panels,
            relu,
            params: vec![Param::new(packed), Param::new(bias.data.clone())],
            kept_batch: None,
            input_t: Vec::new(),
            output: Vec::new(),
            acc: Vec::new(),
            dz_panels: Vec::new(),
            dz_t_panels: Vec::new(),
            d_input_t: Vec::new(),
        })
    }

    /// Packs d(loss)/d(pre-activation) for the two gradient GEMMs and sums
    /// the bias gradient over the batch, window by window in order.
    fn pack_output_grad(&mut self, d_output: &[f32], batch: usize) {
        let (n_out, panels, relu) = (self.out_features, self.panels, self.relu);
        let cpanels = batch.div_ceil(PANEL);
        let kept = &self.output;
        let dz = |b: usize, n: usize| {
            let i = b * n_out + n;
            if relu && kept[i] <= 0.0 {
                0.0
            } else {
                d_output[i]
            }
        };
        self.dz_panels.resize(panels * batch * PANEL, 0.0);
        self.dz_panels
            .par_chunks_mut(batch * PANEL)
            .enumerate()
            .for_each(|(p, panel)| {
                for (b, row) in panel.chunks_exact_mut(PANEL).enumerate() {
                    for (j, v) in row.iter_mut().enumerate() {
                        let n = p * PANEL + j;
                        *v = if n < n_out { dz(b, n) } else { 0.0 };
                    }
                }
            });
        self.dz_t_panels
            .resize(panels * cpanels * PANEL * PANEL, 0.0);
        let dzp = &self.dz_panels;
        self.dz_t_panels
            .par_chunks_mut(PANEL * PANEL)
            .enumerate()
            .for_each(|(pc, block)| {
                let (p, c) = (pc / cpanels, pc % cpanels);
                let windows = PANEL.min(batch - c * PANEL);
                if windows < PANEL {
                    block.fill(0.0);
                }
                let panel = &dzp[(p * batch + c * PANEL) * PANEL..][..windows * PANEL];
                for (i, row) in panel.chunks_exact(PANEL).enumerate() {
                    for (j, v) in row.iter().enumerate() {
                        block[j * PANEL + i] = *v;
                    }
                }
            });
        let d_bias = &mut self.params[1].grad;
        d_bias.fill(0.0);
        for b in 0..batch {
            for (n, g) in d_bias.iter_mut().enumerate() {
                *g += dzp[((n / PANEL) * batch + b) * PANEL + n % PANEL];
            }
        }
    }
}

impl TrainLayer for Dense {
    fn input_len(&self) -> usize {
        self.in_features
    }

    fn output_len(&self) -> usize {
        self.out_features
    }

    fn forward(&mut self, pass: &mut Pass<'_>, input: &[f32], batch: usize, output: &mut Vec<f32>) {
        let (n_in, n_out) = (self.in_features, self.out_features);
        assert_eq!(
            input.len(),
            batch * n_in,
            "{}: input is [batch][in]",
            self.name
        );
        self.acc.resize(self.panels * batch * PANEL, 0.0);
        gemm::forward(
            pass.kernels,
            input,
            batch,
            n_in,
            &self.params[0].value,
            &mut self.acc,
        );
        output.resize(batch * n_out, 0.0);
        let (acc, bias, relu) = (&self.acc, &self.params[1].value, self.relu);
        output
            .par_chunks_mut(n_out)
            .with_min_len(EPILOGUE_MIN_VALUES.div_ceil(n_out))
            .enumerate()
            .for_each(|(b, row)| {
                for (n, v) in row.iter_mut().enumerate() {
                    let y = acc[((n / PANEL) * batch + b) * PANEL + n % PANEL] + bias[n];
                    *v = if relu { y.max(0.0) } else { y };
                }
            });
        if pass.training.is_some() {
            self.input_t.resize(n_in * batch, 0.0);
            gemm::transpose_input(input, batch, n_in, &mut self.input_t);
            if self.relu {
                self.output.clear();
                self.output.extend_from_slice(output);
            }
            self.kept_batch = Some(batch);
        } else {
            self.kept_batch = None;
        }
    }

    fn backward(
        &mut self,
        kernels: Kernels,
        d_output: &[f32],
        batch: usize,
        d_input: Option<&mut Vec<f32>>,
    ) {
        assert_eq!(
            self.kept_batch,
            Some(batch),
            "{}: backward needs a training forward pass over the same batch",
            self.name
        );
        let n_in = self.in_features;
        assert_eq!(
            d_output.len(),
            batch * self.out_features,
            "{}: d_output is [batch][out]",
            self.name
        );
        self.pack_output_grad(d_output, batch);
        let (weight, _) = self.params.split_at_mut(1);
        let weight = &mut weight[0];
        gemm::weight_grad(
            kernels,
            &self.input_t,
            batch,
            n_in,
            &self.dz_panels,
            &mut weight.grad,
        );
        if let Some(d_input) = d_input {
            let cpanels = batch.div_ceil(PANEL);
            self.d_input_t.resize(cpanels * n_in * PANEL, 0.0);
            gemm::input_grad_t(
                kernels,
                &weight.value,
                n_in,
                &self.dz_t_panels,
                &mut self.d_input_t,
            );
            d_input.resize(batch * n_in, 0.0);
            gemm::transpose_input_grad(&self.d_input_t, batch, n_in, d_input);
        }
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        self.params.iter_mut().collect()
    }

    fn tensors(&self) -> BTreeMap<String, Tensor> {
        let (n_in, n_out) = (self.in_features, self.out_features);
        let packed = &self.params[0].value;
        let mut weight = vec![0.0; n_out * n_in];
        for (n, row) in weight.chunks_exact_mut(n_in).enumerate() {
            let (p, j) = (n / PANEL, n % PANEL);
            for (k, v) in row.iter_mut().enumerate() {
                *v = packed[(p * n_in + k) * PANEL + j];
            }
        }
        BTreeMap::from([
            (
                format!("{}.weight", self.name),
                Tensor {
                    shape: vec![n_out, n_in],
                    data: weight,
                },
            ),
            (
                format!("{}.bias", self.name),
                Tensor {
                    shape: vec![n_out],
                    data: self.params[1].value.clone(),
                },
            ),
        ])
    }
}

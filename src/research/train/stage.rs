//! One stage of a model as the native trainer's layers: built from the
//! same [`Stage`] description the engine runs and from the weights file's
//! tensors, and written back as tensors with the engine's names.

use std::collections::BTreeMap;

use super::conv::ConvFeatures;
use super::dense::Dense;
use super::layer::{Param, Pass, TrainLayer};
use super::loss;
use super::recurrent::RecurrentLayer;
use crate::backend::cpu::kernels::Kernels;
use crate::core::model::{Layer, Stage};
use crate::core::rng::SplitMix64;
use crate::core::weights::Tensor;
use crate::error::{Error, Result};

/// A stage's layers, its head's width, and the buffers kept between steps.
pub struct StageNet {
    /// The stage's name, the prefix of its tensors in the weights file.
    pub name: String,
    layers: Vec<Box<dyn TrainLayer>>,
    /// Logits per window: 1 (binary, the root's P(upper)) or the classes.
    outputs: usize,
    /// `activations[i]` is layer `i`'s output; the input is not copied.
    activations: Vec<Vec<f32>>,
    /// Gradients flowing backward, two buffers swapped layer by layer.
    d_next: Vec<f32>,
    d_here: Vec<f32>,
    d_logits: Vec<f32>,
}

impl StageNet {
    /// `stage` with `tensors` (full names, `{stage}.{layer}.{tensor}`, in
    /// the weights file's layouts); `bn_eps` from the weights' metadata.
    pub fn new(stage: &Stage, tensors: &BTreeMap<String, Tensor>, bn_eps: f64) -> Result<Self> {
        let prefix = format!("{}.", stage.name);
        let local: BTreeMap<String, Tensor> = tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(&prefix).map(|k| (k.to_string(), v.clone())))
            .collect();
        let mut layers: Vec<Box<dyn TrainLayer>> = Vec::new();
        let mut i = 0;
        let specs = &stage.layers;
        while i < specs.len() {
            match &specs[i] {
                Layer::Conv2d(_) => {
                    let end = specs[i..]
                        .iter()
                        .position(|l| matches!(l, Layer::Flatten))
                        .map(|p| i + p + 1)
                        .ok_or_else(|| {
                            Error::InvalidArgument(format!(
                                "stage {}: convolutions without a flatten",
                                stage.name
                            ))
                        })?;
                    layers.push(Box::new(ConvFeatures::new(&specs[i..end], &local, bn_eps)?));
                    i = end;
                }
                Layer::Dense(d) => {
                    let last = i + 1 == specs.len();
                    layers.push(Box::new(Dense::new(d, !last, &local)?));
                    i += 1;
                }
                Layer::Recurrent(r) => {
                    layers.push(Box::new(RecurrentLayer::new(r, &local)?));
                    i += 1;
                }
                other => return Err(Error::InvalidArgument(format!(
                    "stage {}: the native trainer has no {other:?} outside the convolution blocks",
                    stage.name
                ))),
            }
        }
        let outputs = layers.last().map_or(0, |l| l.output_len());
        let activations = vec![Vec::new(); layers.len()];
        Ok(StageNet {
            name: stage.name.clone(),
            layers,
            outputs,
            activations,
            d_next: Vec::new(),
            d_here: Vec::new(),
            d_logits: Vec::new(),
        })
    }

    /// Logits per window.
    pub fn outputs(&self) -> usize {
        self.outputs
    }

    /// The logits of `batch` windows (`batch × outputs()`); `training`
    /// as [`Pass::training`].
    pub fn forward(
        &mut self,
        kernels: Kernels,
        windows: &[f32],
        batch: usize,
        training: Option<&mut SplitMix64>,
    ) -> &[f32] {
        let mut pass = Pass { kernels, training };
        for i in 0..self.layers.len() {
            let (before, after) = self.activations.split_at_mut(i);
            let input = if i == 0 { windows } else { &before[i - 1][..] };
            self.layers[i].forward(&mut pass, input, batch, &mut after[0]);
        }
        self.activations.last().map_or(&[], |a| &a[..])
    }

    /// One training forward and backward pass: returns the batch's mean
    /// loss; every parameter's gradient is that of this loss.
    pub fn forward_backward(
        &mut self,
        kernels: Kernels,
        windows: &[f32],
        classes: &[u32],
        dropout: &mut SplitMix64,
    ) -> f64 {
        let batch = classes.len();
        self.forward(kernels, windows, batch, Some(dropout));
        let logits = self.activations.last().expect("a stage has layers");
        let loss = loss::loss_and_gradient(logits, classes, self.outputs, &mut self.d_logits);
        std::mem::swap(&mut self.d_next, &mut self.d_logits);
        for i in (0..self.layers.len()).rev() {
            let d_input = (i > 0).then_some(&mut self.d_here);
            self.layers[i].backward(kernels, &self.d_next, batch, d_input);
            std::mem::swap(&mut self.d_next, &mut self.d_here);
        }
        std::mem::swap(&mut self.d_next, &mut self.d_logits);
        loss
    }

    /// Every parameter, layer by layer, in a fixed order.
    pub fn params_mut(&mut self) -> Vec<&mut Param> {
        self.layers
            .iter_mut()
            .flat_map(|l| l.params_mut())
            .collect()
    }

    /// The stage's tensors with their full names, in the weights file's layouts.
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.layers
            .iter()
            .flat_map(|l| l.tensors())
            .map(|(k, v)| (format!("{}.{k}", self.name), v))
            .collect()
    }
}

//! The two convolution blocks of every CNN stage, trained as one layer
//! (placeholder: its forward and backward passes are being written).

use std::collections::BTreeMap;

use super::layer::{Param, Pass, TrainLayer};
use crate::backend::cpu::kernels::Kernels;
use crate::core::model::Layer;
use crate::core::weights::Tensor;
use crate::error::Result;

/// conv1 (+ bn1) + ReLU + pool + dropout + conv2 (+ bn2) + ReLU + pool +
/// flatten: a window `[400][6]` in, 12 800 features `(c, h, w)` out.
pub struct ConvFeatures {
    params: Vec<Param>,
}

impl ConvFeatures {
    /// The block `layers` (a stage's layers from `conv1` through `Flatten`)
    /// with the stage's tensors (named relative to the stage, PyTorch
    /// layouts); `bn_eps` from the weights' metadata.
    pub fn new(layers: &[Layer], tensors: &BTreeMap<String, Tensor>, bn_eps: f64) -> Result<Self> {
        let _ = (layers, tensors, bn_eps);
        unimplemented!("convolution training")
    }
}

impl TrainLayer for ConvFeatures {
    fn input_len(&self) -> usize {
        2400
    }
    fn output_len(&self) -> usize {
        12_800
    }
    fn forward(&mut self, _: &mut Pass<'_>, _: &[f32], _: usize, _: &mut Vec<f32>) {
        unimplemented!("convolution training")
    }
    fn backward(&mut self, _: Kernels, _: &[f32], _: usize, _: Option<&mut Vec<f32>>) {
        unimplemented!("convolution training")
    }
    fn params_mut(&mut self) -> Vec<&mut Param> {
        self.params.iter_mut().collect()
    }
    fn tensors(&self) -> BTreeMap<String, Tensor> {
        unimplemented!("convolution training")
    }
}

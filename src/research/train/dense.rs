//! Dense layers (placeholder: the GEMM passes are being written).

use std::collections::BTreeMap;

use super::layer::{Param, Pass, TrainLayer};
use crate::backend::cpu::kernels::Kernels;
use crate::core::model::Dense as DenseSpec;
use crate::core::weights::Tensor;
use crate::error::Result;

/// One fully connected layer, with ReLU after it or none (the last layer
/// gives logits; its sigmoid or softmax is the loss's).
pub struct Dense {
    params: Vec<Param>,
}

impl Dense {
    /// `spec` with the stage's tensors (`{name}.weight` `[out][in]`,
    /// `{name}.bias`); `relu`: whether ReLU follows (false for the last).
    pub fn new(spec: &DenseSpec, relu: bool, tensors: &BTreeMap<String, Tensor>) -> Result<Self> {
        let _ = (spec, relu, tensors);
        unimplemented!("dense training")
    }
}

impl TrainLayer for Dense {
    fn input_len(&self) -> usize {
        unimplemented!("dense training")
    }
    fn output_len(&self) -> usize {
        unimplemented!("dense training")
    }
    fn forward(&mut self, _: &mut Pass<'_>, _: &[f32], _: usize, _: &mut Vec<f32>) {
        unimplemented!("dense training")
    }
    fn backward(&mut self, _: Kernels, _: &[f32], _: usize, _: Option<&mut Vec<f32>>) {
        unimplemented!("dense training")
    }
    fn params_mut(&mut self) -> Vec<&mut Param> {
        self.params.iter_mut().collect()
    }
    fn tensors(&self) -> BTreeMap<String, Tensor> {
        unimplemented!("dense training")
    }
}

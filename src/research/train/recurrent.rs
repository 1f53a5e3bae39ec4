//! LSTM and GRU layers, one or both directions, trained by backpropagation
//! through time (placeholder: being written).

use std::collections::BTreeMap;

use super::layer::{Param, Pass, TrainLayer};
use crate::backend::cpu::kernels::Kernels;
use crate::core::model::Recurrent;
use crate::core::weights::Tensor;
use crate::error::Result;

/// A recurrent layer over a window's 400 steps of 6 axes; gives the last
/// hidden state of each direction, forward first.
pub struct RecurrentLayer {
    params: Vec<Param>,
}

impl RecurrentLayer {
    /// `spec` with the stage's tensors (`{name}.weight_ih_l0` … in
    /// PyTorch's layout and gate order).
    pub fn new(spec: &Recurrent, tensors: &BTreeMap<String, Tensor>) -> Result<Self> {
        let _ = (spec, tensors);
        unimplemented!("recurrent training")
    }
}

impl TrainLayer for RecurrentLayer {
    fn input_len(&self) -> usize {
        2400
    }
    fn output_len(&self) -> usize {
        unimplemented!("recurrent training")
    }
    fn forward(&mut self, _: &mut Pass<'_>, _: &[f32], _: usize, _: &mut Vec<f32>) {
        unimplemented!("recurrent training")
    }
    fn backward(&mut self, _: Kernels, _: &[f32], _: usize, _: Option<&mut Vec<f32>>) {
        unimplemented!("recurrent training")
    }
    fn params_mut(&mut self) -> Vec<&mut Param> {
        self.params.iter_mut().collect()
    }
    fn tensors(&self) -> BTreeMap<String, Tensor> {
        unimplemented!("recurrent training")
    }
}

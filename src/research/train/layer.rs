//! What every trainable layer of the native trainer provides: a forward
//! pass over a batch that keeps what its backward pass needs, the backward
//! pass, its parameters with their gradients, and its tensors in the weights
//! file's layout.
//!
//! Between layers, a batch is `batch × values` f32 back to back, each
//! window's values in the weights file's (PyTorch's) order: a window is
//! `[400 samples][6 axes]`, the convolution features are flattened
//! `(channel, row, column)`, a recurrent layer's output is its directions'
//! last hidden states side by side. So each layer owns its internal layouts
//! and no layer knows another's.
//!
//! Determinism: every layer splits its work into pieces fixed by the shapes
//! (never by the number of threads), computes each output value in one
//! piece in a fixed order, and reduces over the batch in a fixed order, so a
//! step's results are bit-identical whatever the thread pool's size.

use std::collections::BTreeMap;

use crate::backend::cpu::kernels::Kernels;
use crate::core::rng::SplitMix64;
use crate::core::weights::Tensor;

/// One trainable tensor: its values in the layer's own layout and the
/// gradient of the batch's mean loss in the same layout.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    /// The values the layer computes with.
    pub value: Vec<f32>,
    /// d(mean loss)/d(value), written (not accumulated) by each backward pass.
    pub grad: Vec<f32>,
}

impl Param {
    /// A parameter holding `value`, with a zero gradient.
    pub fn new(value: Vec<f32>) -> Self {
        let grad = vec![0.0; value.len()];
        Param { value, grad }
    }
}

/// What a forward pass needs besides its input.
pub struct Pass<'a> {
    /// The CPU kernels (the same register tiles inference runs on).
    pub kernels: Kernels,
    /// `Some` in training: batch norm uses (and updates) batch statistics and
    /// dropout draws its masks from this generator, in the order the
    /// weights file's layout lists the values (window, then channel, row,
    /// column), one `uniform()` per value, kept where `uniform() < 1 − rate`.
    /// `None` in evaluation: running statistics, no dropout, nothing kept
    /// for a backward pass.
    pub training: Option<&'a mut SplitMix64>,
}

/// One trainable layer (or a fixed block of layers, such as the two
/// convolution blocks) of a stage.
pub trait TrainLayer: Send {
    /// Values per window this layer takes.
    fn input_len(&self) -> usize;

    /// Values per window this layer gives.
    fn output_len(&self) -> usize;

    /// `input` is `batch × input_len()`; `output` is resized to
    /// `batch × output_len()` and overwritten. In training, keeps what
    /// [`TrainLayer::backward`] needs.
    fn forward(&mut self, pass: &mut Pass<'_>, input: &[f32], batch: usize, output: &mut Vec<f32>);

    /// After a training forward pass over the same batch: `d_output` is
    /// d(mean loss)/d(output) (`batch × output_len()`). Overwrites every
    /// parameter's gradient; where `d_input` is `Some`, resizes it to
    /// `batch × input_len()` and writes d(mean loss)/d(input) (the first
    /// layer is given `None` and skips that work).
    fn backward(
        &mut self,
        kernels: Kernels,
        d_output: &[f32],
        batch: usize,
        d_input: Option<&mut Vec<f32>>,
    );

    /// The parameters, in a fixed order, for the optimizer.
    fn params_mut(&mut self) -> Vec<&mut Param>;

    /// The layer's tensors (parameters and running statistics) in the
    /// weights file's layout, named relative to the stage
    /// (`conv1.weight`, `bn1.running_var`, `fc1.bias`, `rnn.weight_ih_l0`).
    fn tensors(&self) -> BTreeMap<String, Tensor>;
}

//! One stage of the model as candle modules (the trainer's oracle), built from the same layer
//! description the engine runs and with the engine's tensor names.

use candle_core::{DType, Tensor as CTensor};
use candle_nn::{Module, ModuleT, VarBuilder};

use rlcnn::core::model::{
    recurrent_directions, recurrent_tensor_names, same_pool_padding, Activation, Layer,
    RecurrentCell, Stage,
};
use rlcnn::core::rng::SplitMix64;

/// One stage as candle modules.
enum Op {
    Conv(candle_nn::Conv2d),
    BatchNorm(candle_nn::BatchNorm),
    Relu,
    Pool { size: usize, stride: usize },
    Dropout(f32),
    Flatten,
    Dense(candle_nn::Linear, Activation),
    Recurrent(Recurrent),
}

/// A recurrent layer's variables, one entry per direction, and its cell.
/// Written out rather than taken from `candle_nn::rnn`, whose GRU cannot
/// name a reverse direction's tensors (`*_reverse`) as PyTorch and the
/// engine do; the equations are the engine's (`reference::ops::recurrent`).
struct Recurrent {
    cell: RecurrentCell,
    /// (w_ihᵀ, w_hhᵀ, b_ih, b_hh, reverse) per direction.
    directions: Vec<(CTensor, CTensor, CTensor, CTensor, bool)>,
}

impl Recurrent {
    fn new(
        cell: RecurrentCell,
        input_size: usize,
        hidden: usize,
        bidirectional: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let rows = cell.gates() * hidden;
        let init = candle_nn::Init::Const(0.0); // replaced by the seeded init
        let directions = recurrent_directions(bidirectional)
            .iter()
            .map(|&reverse| {
                let [w_ih, w_hh, b_ih, b_hh] = recurrent_tensor_names(reverse);
                Ok((
                    vb.get_with_hints((rows, input_size), &w_ih, init)?,
                    vb.get_with_hints((rows, hidden), &w_hh, init)?,
                    vb.get_with_hints(rows, &b_ih, init)?,
                    vb.get_with_hints(rows, &b_hh, init)?,
                    reverse,
                ))
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Recurrent { cell, directions })
    }

    /// `x` is `[batch, 1, steps, features]`; returns the last hidden state of
    /// each direction, concatenated: `[batch, hidden · directions]`.
    fn forward(&self, x: &CTensor) -> candle_core::Result<CTensor> {
        let (batch, _, steps, _) = x.dims4()?;
        // Input slices carry no gradient, so cutting them per step costs nothing
        // in the backward pass (slicing a projected [batch, steps, gates]
        // tensor instead would pad every step's gradient to full size).
        let inputs: Vec<CTensor> = (0..steps)
            .map(|t| x.narrow(2, t, 1)?.flatten_from(1)?.contiguous())
            .collect::<candle_core::Result<_>>()?;
        let mut outputs = Vec::with_capacity(self.directions.len());
        for (w_ih, w_hh, b_ih, b_hh, reverse) in &self.directions {
            let hidden = w_hh.dim(1)?;
            let (w_ih_t, w_hh_t) = (w_ih.t()?, w_hh.t()?);
            let mut h = CTensor::zeros((batch, hidden), DType::F32, x.device())?;
            let mut c = h.clone();
            for s in 0..steps {
                let t = if *reverse { steps - 1 - s } else { s };
                let gx = inputs[t].matmul(&w_ih_t)?.broadcast_add(b_ih)?;
                let gh = h.matmul(&w_hh_t)?.broadcast_add(b_hh)?;
                match self.cell {
                    RecurrentCell::Lstm => {
                        let g = (gx + gh)?.chunk(4, 1)?;
                        let i = candle_nn::ops::sigmoid(&g[0])?;
                        let f = candle_nn::ops::sigmoid(&g[1])?;
                        let o = candle_nn::ops::sigmoid(&g[3])?;
                        c = ((f * &c)? + (i * g[2].tanh()?)?)?;
                        h = (o * c.tanh()?)?;
                    }
                    RecurrentCell::Gru => {
                        let (gx, gh) = (gx.chunk(3, 1)?, gh.chunk(3, 1)?);
                        let r = candle_nn::ops::sigmoid(&(&gx[0] + &gh[0])?)?;
                        let z = candle_nn::ops::sigmoid(&(&gx[1] + &gh[1])?)?;
                        let n = (&gx[2] + (r * &gh[2])?)?.tanh()?;
                        // (1 − z)·n + z·h
                        h = (&n + (z * (&h - &n)?)?)?;
                    }
                }
            }
            outputs.push(h);
        }
        CTensor::cat(&outputs, 1)
    }
}

pub struct Net {
    ops: Vec<Op>,
}

impl Net {
    pub fn new(stage: &Stage, vb: VarBuilder, bn_eps: f64) -> candle_core::Result<Self> {
        let vb = vb.pp(&stage.name);
        let ops = stage
            .layers
            .iter()
            .map(|layer| {
                Ok(match layer {
                    Layer::Conv2d(c) => Op::Conv(candle_nn::conv2d(
                        c.in_channels,
                        c.out_channels,
                        c.kernel,
                        candle_nn::Conv2dConfig {
                            padding: c.padding,
                            ..Default::default()
                        },
                        vb.pp(&c.name),
                    )?),
                    Layer::BatchNorm(bn) => Op::BatchNorm(candle_nn::batch_norm(
                        bn.channels,
                        candle_nn::BatchNormConfig {
                            eps: bn_eps,
                            remove_mean: true,
                            affine: true,
                            momentum: 0.1,
                        },
                        vb.pp(&bn.name),
                    )?),
                    Layer::Relu => Op::Relu,
                    Layer::MaxPool(pool) => Op::Pool {
                        size: pool.size,
                        stride: pool.stride,
                    },
                    Layer::Dropout { rate } => Op::Dropout(*rate),
                    Layer::Flatten => Op::Flatten,
                    Layer::Dense(d) => Op::Dense(
                        candle_nn::linear(d.in_features, d.out_features, vb.pp(&d.name))?,
                        d.activation,
                    ),
                    Layer::Recurrent(r) => Op::Recurrent(Recurrent::new(
                        r.cell,
                        r.input_size,
                        r.hidden,
                        r.bidirectional,
                        vb.pp(&r.name),
                    )?),
                })
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Net { ops })
    }

    /// Logits: the last dense layer's activation (sigmoid, softmax) is left
    /// to the loss.
    /// `dropout_rng` is `Some` in training: candle's CPU random numbers
    /// cannot be seeded, so the dropout masks are drawn here, from the seed.
    pub fn forward(
        &self,
        x: &CTensor,
        mut dropout_rng: Option<&mut SplitMix64>,
    ) -> candle_core::Result<CTensor> {
        let mut x = x.clone();
        let last = self.ops.len() - 1;
        for (i, op) in self.ops.iter().enumerate() {
            x = match op {
                Op::Conv(c) => c.forward(&x)?,
                Op::BatchNorm(b) => b.forward_t(&x, dropout_rng.is_some())?,
                Op::Relu => x.relu()?,
                Op::Pool { size, stride } => {
                    let (h, w) = (x.dim(2)?, x.dim(3)?);
                    let (top, bottom) = same_pool_padding(h, *size, *stride);
                    let (left, right) = same_pool_padding(w, *size, *stride);
                    x.pad_with_zeros(2, top, bottom)?
                        .pad_with_zeros(3, left, right)?
                        .max_pool2d_with_stride(*size, *stride)?
                }
                Op::Dropout(rate) => match dropout_rng.as_deref_mut() {
                    Some(rng) => {
                        let keep = 1.0 - *rate as f64;
                        let scale = (1.0 / keep) as f32;
                        let mask: Vec<f32> = (0..x.elem_count())
                            .map(|_| if rng.uniform() < keep { scale } else { 0.0 })
                            .collect();
                        (x.clone() * CTensor::from_vec(mask, x.shape(), x.device())?)?
                    }
                    None => x,
                },
                Op::Flatten => x.flatten_from(1)?,
                Op::Recurrent(r) => r.forward(&x)?,
                Op::Dense(l, activation) => {
                    let y = l.forward(&x)?;
                    match activation {
                        _ if i == last => y,
                        Activation::Relu => y.relu()?,
                        Activation::Identity => y,
                        Activation::Sigmoid => candle_nn::ops::sigmoid(&y)?,
                        Activation::Softmax => candle_nn::ops::softmax_last_dim(&y)?,
                    }
                }
            };
        }
        Ok(x)
    }
}

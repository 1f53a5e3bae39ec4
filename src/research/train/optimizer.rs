//! Adam and AdamW over the native trainer's parameters.
//!
//! The update is written as candle-nn's AdamW computes it, operation by
//! operation in f32 with the hyper-parameters rounded to f32 where candle
//! rounds them, so that the two trainers' trajectories can be compared
//! step by step from the same start. Adam (PyTorch's `torch.optim.Adam`)
//! adds `weight_decay · θ` to the gradient; AdamW (Loshchilov & Hutter)
//! decays the weights apart from the gradient. With a zero weight decay the
//! two are the same update.

use rayon::prelude::*;

use super::layer::Param;

/// Which of the two updates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OptimizerKind {
    /// Adam with an L2 penalty folded into the gradient (the paper's Table 4).
    Adam,
    /// Adam with decoupled weight decay.
    AdamW,
}

impl OptimizerKind {
    /// `adam` or `adamw`.
    pub fn as_str(self) -> &'static str {
        match self {
            OptimizerKind::Adam => "adam",
            OptimizerKind::AdamW => "adamw",
        }
    }
}

/// The optimizer's hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Adam or AdamW.
    pub kind: OptimizerKind,
    /// Step size.
    pub learning_rate: f64,
    /// First-moment decay (0.9).
    pub beta1: f64,
    /// Second-moment decay (0.999).
    pub beta2: f64,
    /// Added to the second moment's root (1e-8).
    pub eps: f64,
    /// L2 penalty (Adam) or decoupled decay rate (AdamW).
    pub weight_decay: f64,
}

impl AdamConfig {
    /// `kind` at `learning_rate` with `weight_decay` and the usual betas and eps.
    pub fn new(kind: OptimizerKind, learning_rate: f64, weight_decay: f64) -> Self {
        AdamConfig {
            kind,
            learning_rate,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        }
    }
}

/// Values per parallel piece of the update: fixed, so the pieces (and the
/// arithmetic, which is elementwise anyway) never depend on the pool.
const PIECE: usize = 1 << 14;

/// The optimizer's state: the step count and both moments of every parameter.
pub struct Adam {
    config: AdamConfig,
    step: i32,
    /// (first, second) moment per parameter, in `params_mut` order.
    moments: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Adam {
    /// Zero moments for `params` (their order is the order `step` expects).
    pub fn new(config: AdamConfig, params: &[&mut Param]) -> Self {
        let moments = params
            .iter()
            .map(|p| (vec![0.0; p.value.len()], vec![0.0; p.value.len()]))
            .collect();
        Adam {
            config,
            step: 0,
            moments,
        }
    }

    /// Steps taken.
    pub fn steps(&self) -> i32 {
        self.step
    }

    /// One update of every parameter from its gradient.
    ///
    /// # Panics
    /// If `params` are not the parameters this optimizer was made for
    /// (count or sizes): a programming error, not bad input.
    pub fn step(&mut self, params: Vec<&mut Param>) {
        assert_eq!(params.len(), self.moments.len(), "parameters changed");
        self.step += 1;
        let c = self.config;
        // As candle: scalars enter the f32 arithmetic rounded to f32.
        let beta1 = c.beta1 as f32;
        let beta2 = c.beta2 as f32;
        let one_minus_beta1 = (1.0 - c.beta1) as f32;
        let one_minus_beta2 = (1.0 - c.beta2) as f32;
        let scale_m = (1.0 / (1.0 - c.beta1.powi(self.step))) as f32;
        let scale_v = (1.0 / (1.0 - c.beta2.powi(self.step))) as f32;
        let eps = c.eps as f32;
        let lr = c.learning_rate as f32;
        let (l2, keep) = match c.kind {
            OptimizerKind::Adam => (c.weight_decay as f32, 1.0f32),
            OptimizerKind::AdamW => (0.0, (1.0 - c.learning_rate * c.weight_decay) as f32),
        };
        for (param, (m, v)) in params.into_iter().zip(self.moments.iter_mut()) {
            assert_eq!(param.value.len(), m.len(), "parameter resized");
            let Param { value, grad } = param;
            value
                .par_chunks_mut(PIECE)
                .zip(grad.par_chunks(PIECE))
                .zip(m.par_chunks_mut(PIECE).zip(v.par_chunks_mut(PIECE)))
                .for_each(|((theta, g), (m, v))| {
                    for i in 0..theta.len() {
                        let g = if l2 != 0.0 {
                            g[i] + l2 * theta[i]
                        } else {
                            g[i]
                        };
                        let next_m = m[i] * beta1 + g * one_minus_beta1;
                        let next_v = v[i] * beta2 + (g * g) * one_minus_beta2;
                        let m_hat = next_m * scale_m;
                        let v_hat = next_v * scale_v;
                        let decayed = theta[i] * keep;
                        let adjusted = m_hat / (v_hat.sqrt() + eps);
                        theta[i] = decayed - adjusted * lr;
                        m[i] = next_m;
                        v[i] = next_v;
                    }
                });
        }
    }
}

//! The dense layers, the ReLU and the heads, one kernel at a time.

use crate::backend::lowering::HeadActivation;
use crate::core::model::{Activation, Dense};
use crate::error::Result;

use super::super::params::*;
use super::super::plan::{
    wide_dense_steps, wide_dense_steps_any_rows, HeadTarget, Loc, PlannedStep,
};
use super::super::shaders::Kernel;
use super::{floats, for_batch, GpuOps, HostBuffers};

impl GpuOps {
    /// `input` is `[batch][in_features]`, `weight` `[out][in]`, run by
    /// `kernel` whatever the row count (the engine keeps small layers on the
    /// tiled kernel).
    #[allow(clippy::too_many_arguments)]
    pub fn dense(
        &self,
        input: &[f32],
        batch: u32,
        in_features: usize,
        weight: &[f32],
        bias: &[f32],
        relu: bool,
        precision: Precision,
        kernel: KernelVariant,
    ) -> Result<Vec<f32>> {
        self.ctx.check_variant(kernel)?;
        let lowered_as = if kernel.is_wide() {
            KernelVariant::Tiled
        } else {
            kernel
        };
        // The engine's own policy picks the kernels: the steps whose batch
        // range holds `batch`.
        let steps = |step| {
            if kernel.is_wide() {
                for_batch(
                    wide_dense_steps(step, kernel, precision, in_features),
                    batch,
                )
            } else {
                vec![step]
            }
        };
        self.dense_steps(
            input,
            batch,
            in_features,
            (weight, bias),
            relu,
            (precision, lowered_as),
            steps,
        )?
        .ok_or_else(|| crate::error::Error::InvalidArgument("no dense step for this batch".into()))
    }

    /// As [`GpuOps::dense`], run by one dense kernel whatever the batch
    /// (`Dense`, `DenseSubgroup`, `DenseGemv` with its reduction,
    /// `DenseGemvSubgroup` likewise, or `DenseGemm`, in `precision`).
    #[allow(clippy::too_many_arguments)]
    pub fn dense_by(
        &self,
        input: &[f32],
        batch: u32,
        in_features: usize,
        (weight, bias): (&[f32], &[f32]),
        relu: bool,
        precision: Precision,
        by: Kernel,
    ) -> Result<Vec<f32>> {
        let (kernel, wide) = match by {
            Kernel::Dense(_) | Kernel::DenseGemm(_) => (KernelVariant::Tiled, KernelVariant::Wide),
            Kernel::DenseGemv(_) => (KernelVariant::Tiled, KernelVariant::Wide),
            Kernel::DenseSubgroup(_) => (KernelVariant::Subgroup8, KernelVariant::Wide),
            Kernel::DenseGemvSubgroup(_) => (KernelVariant::Tiled, KernelVariant::WideSubgroup),
            other => {
                return Err(crate::error::Error::InvalidArgument(format!(
                    "{other:?} is not a dense kernel"
                )))
            }
        };
        self.ctx.check_variant(kernel)?;
        self.ctx.check_variant(wide)?;
        // The forced kernel's steps (the GEMV with its reduction); none
        // when the layer is too small to split.
        let pick = |step| -> Vec<PlannedStep> {
            let picked: Vec<PlannedStep> = match by {
                Kernel::DenseGemv(_) | Kernel::DenseGemvSubgroup(_) | Kernel::DenseGemm(_) => {
                    wide_dense_steps_any_rows(step, wide, precision, in_features)
                        .into_iter()
                        .filter(|s| {
                            s.kernel == by
                                || (s.kernel == Kernel::DenseReduce
                                    && by != Kernel::DenseGemm(precision))
                        })
                        .collect()
                }
                _ => vec![step],
            };
            if picked.first().is_some_and(|s| s.kernel == by) {
                picked
            } else {
                Vec::new()
            }
        };
        self.dense_steps(
            input,
            batch,
            in_features,
            (weight, bias),
            relu,
            (precision, kernel),
            pick,
        )?
        .ok_or_else(|| {
            crate::error::Error::InvalidArgument(format!(
                "a {in_features}-input layer is not split: {by:?} does not run it"
            ))
        })
    }

    /// Lowers one dense layer in `precision` as `variant` and runs the
    /// steps `pick` makes of it; `None` when `pick` makes none.
    #[allow(clippy::too_many_arguments)]
    fn dense_steps(
        &self,
        input: &[f32],
        batch: u32,
        in_features: usize,
        (weight, bias): (&[f32], &[f32]),
        relu: bool,
        (precision, kernel): (Precision, KernelVariant),
        pick: impl FnOnce(PlannedStep) -> Vec<PlannedStep>,
    ) -> Result<Option<Vec<f32>>> {
        let dense = Dense {
            name: "dense".into(),
            in_features,
            out_features: bias.len(),
            activation: if relu {
                Activation::Relu
            } else {
                Activation::Identity
            },
        };
        let mut tensors = Vec::new();
        let step = Self::lowering(&mut tensors, precision, kernel).dense(
            &dense,
            in_features,
            (weight, bias),
            relu,
            precision,
            kernel,
            (Loc::Input, Loc::Ping),
        )?;
        let steps = pick(step);
        if steps.is_empty() {
            return Ok(None);
        }
        let host = HostBuffers::new(batch, input, batch as usize * bias.len());
        Ok(Some(floats(
            self.run(&steps, &tensors, host, false)?.output,
        )))
    }

    /// ReLU over `data`.
    pub fn relu(&self, data: &[f32]) -> Result<Vec<f32>> {
        let mut tensors = Vec::new();
        let step = Self::lowering(&mut tensors, Precision::F32, KernelVariant::Tiled).relu(
            "relu",
            data.len() as u32,
            Loc::Input,
        );
        let host = HostBuffers::new(1, data, 0);
        Ok(floats(self.run(&[step], &tensors, host, false)?.output))
    }

    /// A stage head over `[batch][classes]` logits; returns the results buffer
    /// ([`RESULT_STRIDE`] floats per window, probabilities from
    /// `result_offset`, logits [`LOGIT_OFFSET`] further on), scattered
    /// through `scatter` when given (recording leaf 1 as the one that ran).
    pub fn head(
        &self,
        softmax: bool,
        logits: &[f32],
        batch: u32,
        classes: usize,
        result_offset: u32,
        scatter: Option<&[u32]>,
    ) -> Result<Vec<f32>> {
        let windows = scatter.map_or(batch as usize, |s| {
            s.iter()
                .max()
                .map_or(0, |m| *m as usize + 1)
                .max(batch as usize)
        });
        let activation = if softmax {
            HeadActivation::Softmax
        } else {
            HeadActivation::Sigmoid
        };
        let dense = Dense {
            name: "fc".into(),
            in_features: classes,
            out_features: classes,
            activation: match activation {
                HeadActivation::Softmax => Activation::Softmax,
                HeadActivation::Sigmoid => Activation::Sigmoid,
            },
        };
        let target = HeadTarget {
            scatter_offset: if scatter.is_some() { 0 } else { NONE },
            result_offset,
            leaf_slot: if scatter.is_some() { LEAF_SLOT } else { NONE },
            leaf_id: 1,
            result_stride: RESULT_STRIDE,
            logit_offset: LOGIT_OFFSET,
        };
        let mut tensors = Vec::new();
        let step = Self::lowering(&mut tensors, Precision::F32, KernelVariant::Tiled).head(
            &dense,
            activation,
            target,
            Loc::Input,
        );
        let mut host = HostBuffers::new(batch, logits, 0);
        host.results = vec![0.0; windows * RESULT_STRIDE as usize];
        host.indices = scatter.unwrap_or(&[0]).to_vec();
        Ok(floats(self.run(&[step], &tensors, host, false)?.output))
    }
}

//! The GPU backend: the model lowered to a plan ([`super::plan`]), the plan
//! built on the device ([`super::build`]), and per batch one submission
//! running root → routing → every leaf ([`super::run`]).

use std::sync::{Arc, Mutex};

use crate::backend::OutputShape;
use crate::core::model::Architecture;
use crate::core::weights::ModelWeights;
use crate::error::{Error, Result};

use super::build::{build, BatchBuffers, Built, MemoryUse, Step};
use super::context::GpuContext;
use super::params::{KernelVariant, Precision, ResultLayout};
use super::pipelines::Pipelines;
use super::plan::{leaf_classes, lower, max_batch_for, output_shape, LowerOptions};
use super::shaders::Kernel;

/// Batch size the engine is built for unless told otherwise; larger inputs
/// are scored in chunks of this many windows.
pub const DEFAULT_MAX_BATCH: u32 = 256;

pub use crate::backend::lowering::fold_batch_norm;

/// RL-CNN (or a single-stage baseline) on a wgpu device.
pub struct GpuBackend {
    pub(super) ctx: Arc<GpuContext>,
    pub(super) pipelines: Pipelines,
    pub(super) architecture: Architecture,
    /// What the model writes per window.
    pub(super) shape: OutputShape,
    /// Where each window's values lie in the results buffer.
    pub(super) results: ResultLayout,
    /// Each leaf's class count (the entries it writes of `shape.leaf_values`).
    pub(super) leaf_classes: Vec<usize>,
    pub(super) max_batch: u32,
    pub(super) buffers: BatchBuffers,
    pub(super) root: Vec<Step>,
    pub(super) route: Option<Step>,
    /// Each leaf's steps, in the model's order; their workgroup counts come
    /// from `dispatch_args`.
    pub(super) leaves: Vec<Vec<Step>>,
    pub(super) memory: MemoryUse,
    pub(super) precision: Precision,
    pub(super) kernels: KernelVariant,
    /// One batch at a time: the buffers are shared.
    pub(super) busy: Mutex<()>,
    /// The prepared tensors and parameter blocks, kept with the bind groups.
    _model: Vec<wgpu::Buffer>,
}

/// Bytes of the largest single tensor, which must fit one storage binding.
fn largest_tensor_bytes(weights: &ModelWeights) -> (String, u64) {
    weights
        .tensors()
        .map(|(n, t)| (n.clone(), t.data.len() as u64 * 4))
        .max_by_key(|(_, b)| *b)
        .unwrap_or_default()
}

impl GpuBackend {
    /// Uploads the weights and builds every kernel launch. `max_batch` is
    /// lowered if the adapter's buffer limits cannot hold that many windows.
    pub fn new(ctx: Arc<GpuContext>, weights: &ModelWeights, max_batch: u32) -> Result<Self> {
        Self::with_precision(ctx, weights, max_batch, Precision::F32)
    }

    /// As [`GpuBackend::new`], storing the dense weights in `precision`.
    pub fn with_precision(
        ctx: Arc<GpuContext>,
        weights: &ModelWeights,
        max_batch: u32,
        precision: Precision,
    ) -> Result<Self> {
        let kernels = KernelVariant::preferred(ctx.subgroup_size);
        Self::with_kernel_variant(ctx, weights, max_batch, precision, kernels)
    }

    /// As [`GpuBackend::with_precision`], running the `kernels` variant of
    /// the dense and convolution kernels instead of the one the adapter
    /// prefers (to compare them, or to test both on one adapter).
    pub fn with_kernel_variant(
        ctx: Arc<GpuContext>,
        weights: &ModelWeights,
        max_batch: u32,
        precision: Precision,
        kernels: KernelVariant,
    ) -> Result<Self> {
        weights.model.validate().map_err(Error::InvalidArgument)?;
        ctx.check_variant(kernels)?;
        let limits = &ctx.limits;
        let binding_limit = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let (name, bytes) = largest_tensor_bytes(weights);
        if bytes > binding_limit {
            return Err(Error::NoAdapter(format!(
                "adapter {} cannot hold the model: tensor {name} needs {bytes} bytes in one storage binding, \
                 the adapter allows {} (max_storage_buffer_binding_size) and {} (max_buffer_size)",
                ctx.adapter, limits.max_storage_buffer_binding_size, limits.max_buffer_size
            )));
        }
        let max_batch = max_batch_for(&weights.model, max_batch.max(1), binding_limit);
        if max_batch == 0 {
            return Err(Error::NoAdapter(format!(
                "adapter {} cannot hold one window's activations ({} bytes per binding allowed)",
                ctx.adapter, binding_limit
            )));
        }
        let plan = lower(
            weights,
            LowerOptions {
                max_batch,
                precision,
                variant: kernels,
            },
        )?;
        // What the plan runs, and the ceilings' micro-kernels for `bench`.
        let mut needed: Vec<Kernel> = plan.steps().map(|s| s.kernel).collect();
        needed.extend([Kernel::CopyVec4, Kernel::FmaLoop]);
        let pipelines = ctx.checked("compiling the shaders", || {
            Ok(Pipelines::new(&ctx.device, &needed, ctx.native_f16))
        })?;
        let Built {
            batch,
            root,
            route,
            leaves,
            memory,
            model,
        } = ctx.checked("uploading the model", || {
            Ok(build(&ctx.device, &pipelines, &plan))
        })?;
        Ok(GpuBackend {
            architecture: weights.model.architecture,
            shape: output_shape(&weights.model),
            results: plan.results,
            leaf_classes: leaf_classes(&weights.model),
            max_batch,
            buffers: batch,
            root,
            route,
            leaves,
            memory,
            ctx,
            pipelines,
            precision,
            kernels,
            busy: Mutex::new(()),
            _model: model,
        })
    }

    /// Device memory held by the model and by the batch buffers.
    pub fn memory(&self) -> MemoryUse {
        self.memory
    }

    /// The network the engine runs.
    pub fn architecture(&self) -> Architecture {
        self.architecture
    }

    /// The variant of the dense and convolution kernels it runs.
    pub fn kernel_variant(&self) -> KernelVariant {
        self.kernels
    }

    /// The batch size buffers were allocated for.
    pub fn max_batch(&self) -> u32 {
        self.max_batch
    }

    /// The device it runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }
}

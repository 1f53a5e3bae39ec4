//! The GPU backend: weights uploaded once, buffers preallocated for a maximum
//! batch, and per batch one submission running root → routing → both leaves.

use std::sync::{Arc, Mutex};

use crate::backend::{Backend, StageOutputs};
use crate::error::{Error, Result};
use crate::model::{
    recurrent_directions, recurrent_tensor_names, Activation, Architecture, Layer, Shape, Stage,
    UPPER_THRESHOLD,
};
use crate::weights::ModelWeights;
use crate::window::{Window, WINDOW_VALUES};

use super::context::GpuContext;
use super::params::*;
use super::pipelines::{
    dense_weight_buffers, scratch_buffer, storage_buffer, uniform_buffer, Cost, Pipelines, Step,
    ALL_BATCHES,
};
use super::shaders::Kernel;
use super::timing::PassTimer;

/// Batch size the engine is built for unless told otherwise; larger inputs
/// are scored in chunks of this many windows.
pub const DEFAULT_MAX_BATCH: u32 = 256;

pub use crate::backend::lowering::fold_batch_norm;

/// Where a stage's last activation goes.
#[derive(Clone, Copy)]
struct HeadTarget {
    scatter_offset: u32,
    result_offset: u32,
    leaf_slot: u32,
    leaf_id: u32,
}

/// Which activation buffer a layer reads or writes.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Loc {
    Input,
    Ping,
    Pong,
}

impl Loc {
    fn next(self) -> Loc {
        match self {
            Loc::Ping => Loc::Pong,
            _ => Loc::Ping,
        }
    }
}

/// One kernel launch of a batch.
struct Launch<'a> {
    step: &'a Step,
    /// Offset of its indirect dispatch arguments; `None`: sized on the host.
    indirect: Option<u64>,
    /// The leaf it belongs to, if any.
    leaf: Option<usize>,
}

/// Buffers shared by every step, plus what building the steps creates.
struct Builder<'a> {
    ctx: &'a GpuContext,
    pipelines: &'a Pipelines,
    weights: &'a ModelWeights,
    input: &'a wgpu::Buffer,
    ping: &'a wgpu::Buffer,
    pong: &'a wgpu::Buffer,
    batch_info: &'a wgpu::Buffer,
    indices: &'a wgpu::Buffer,
    results: &'a wgpu::Buffer,
    precision: Precision,
    kernels: KernelVariant,
    /// Weight and parameter buffers, kept alive for the bind groups.
    owned: Vec<wgpu::Buffer>,
}

impl Builder<'_> {
    fn buf(&self, loc: Loc) -> &wgpu::Buffer {
        match loc {
            Loc::Input => self.input,
            Loc::Ping => self.ping,
            Loc::Pong => self.pong,
        }
    }

    fn tensor(&mut self, stage: &Stage, layer: &str, name: &str) -> wgpu::Buffer {
        let full = format!("{}.{layer}.{name}", stage.name);
        storage_buffer(&self.ctx.device, &full, &self.weights.tensor(&full).data)
    }

    fn step<P: bytemuck::Pod>(
        &mut self,
        kernel: Kernel,
        label: String,
        params: &P,
        rest: &[&wgpu::Buffer],
        size: DispatchSize,
    ) -> Step {
        let params = uniform_buffer(&self.ctx.device, &label, params);
        let mut buffers = vec![&params];
        buffers.extend_from_slice(rest);
        let bind_group = self.pipelines.bind(&self.ctx.device, kernel, &buffers);
        drop(buffers);
        self.owned.push(params);
        Step {
            kernel,
            bind_group,
            size,
            label,
            cost: Default::default(),
            batches: ALL_BATCHES,
        }
    }

    /// Translates a stage description into kernel launches.
    fn compile(
        &mut self,
        stage: &Stage,
        batch_slot: u32,
        gather_offset: u32,
        head: HeadTarget,
    ) -> Result<Vec<Step>> {
        let shapes = stage.shapes().map_err(Error::InvalidArgument)?;
        let eps = self.weights.metadata.bn_eps;
        let mut steps = Vec::new();
        let mut loc = Loc::Input;
        let mut shape = Shape::Map(stage.input);
        // Layers already done by the kernel of an earlier layer (batch norm
        // folded into a conv, ReLU fused into a conv or batch norm).
        let mut skip = 0usize;
        let mut first_dense = true;
        // Row stride of the activation when a layer wrote padded rows.
        let mut padded_stride: Option<usize> = None;
        for (i, layer) in stage.layers.iter().enumerate() {
            let out_shape = shapes[i];
            if skip > 0 {
                skip -= 1;
                shape = out_shape;
                continue;
            }
            let label = |what: &str| format!("{}.{what}", stage.name);
            if padded_stride.is_some()
                && !matches!(layer, Layer::Dense { .. } | Layer::Dropout { .. })
            {
                return Err(Error::InvalidArgument(format!(
                    "{}: the GPU engine runs a recurrent layer's output only into a dense layer, not {}",
                    stage.name,
                    layer.kind()
                )));
            }
            match layer {
                Layer::Conv2d {
                    name,
                    in_channels,
                    out_channels,
                    kernel,
                    padding,
                } => {
                    let (Shape::Map(m), Shape::Map(o)) = (shape, out_shape) else {
                        unreachable!("validated")
                    };
                    // Batch norm right after the conv is folded into its
                    // weights and bias at load time; a ReLU after that runs
                    // in the conv's store.
                    let folded_bn = match stage.layers.get(i + 1) {
                        Some(Layer::BatchNorm { name: bn, .. }) => {
                            let t = |n: &str| {
                                &self
                                    .weights
                                    .tensor(&format!("{}.{bn}.{n}", stage.name))
                                    .data
                            };
                            Some(fold_batch_norm(
                                t("weight"),
                                t("bias"),
                                t("running_mean"),
                                t("running_var"),
                                eps,
                            ))
                        }
                        _ => None,
                    };
                    let relu_at = i + 1 + folded_bn.is_some() as usize;
                    let relu = matches!(stage.layers.get(relu_at), Some(Layer::Relu));
                    skip = folded_bn.is_some() as usize + relu as usize;
                    let params = Conv2dParams {
                        in_channels: *in_channels as u32,
                        height: m.height as u32,
                        width: m.width as u32,
                        out_channels: *out_channels as u32,
                        kernel: *kernel as u32,
                        padding: *padding as u32,
                        out_height: o.height as u32,
                        out_width: o.width as u32,
                        batch_slot,
                        gather_offset: if loc == Loc::Input {
                            gather_offset
                        } else {
                            NONE
                        },
                        relu: relu as u32,
                        _pad: 0,
                    };
                    let full = format!("{}.{name}.weight", stage.name);
                    let mut weight = self.weights.tensor(&full).data.clone();
                    let mut bias = self
                        .weights
                        .tensor(&format!("{}.{name}.bias", stage.name))
                        .data
                        .clone();
                    if let Some((scale, shift)) = &folded_bn {
                        let per_filter = weight.len() / out_channels;
                        for (co, filter) in weight.chunks_exact_mut(per_filter).enumerate() {
                            filter.iter_mut().for_each(|v| *v *= scale[co]);
                            bias[co] = bias[co] * scale[co] + shift[co];
                        }
                    }
                    let reordered =
                        conv_weight_out_last(&weight, *out_channels, *in_channels, *kernel);
                    let w = storage_buffer(&self.ctx.device, &full, &reordered);
                    let b = storage_buffer(&self.ctx.device, "conv bias", &bias);
                    let out = loc.next();
                    let (src, dst) = (self.buf(loc).clone(), self.buf(out).clone());
                    let (bi, idx) = (self.batch_info.clone(), self.indices.clone());
                    let per_window =
                        conv_invocations_per_window(o.channels, o.height, o.width, self.kernels);
                    steps.push(self.step(
                        self.kernels.conv_kernel(),
                        label(name),
                        &params,
                        &[&bi, &idx, &src, &w, &b, &dst],
                        DispatchSize::Elementwise { per_window },
                    ));
                    steps.last_mut().expect("just pushed").cost = Cost {
                        flops_per_window: 2 * (*in_channels * kernel * kernel * o.len()) as u64,
                        weight_bytes: w.size(),
                    };
                    self.owned.extend([w, b]);
                    loc = out;
                }
                Layer::BatchNorm { name, channels } => {
                    let Shape::Map(m) = shape else {
                        unreachable!("validated")
                    };
                    let t = |n: &str| {
                        &self
                            .weights
                            .tensor(&format!("{}.{name}.{n}", stage.name))
                            .data
                    };
                    let (gamma, beta, mean, var) =
                        (t("weight"), t("bias"), t("running_mean"), t("running_var"));
                    let (scale, shift) = fold_batch_norm(gamma, beta, mean, var, eps);
                    debug_assert_eq!(scale.len(), *channels);
                    // ReLU right after batch norm runs in the same kernel.
                    let fuse = matches!(stage.layers.get(i + 1), Some(Layer::Relu));
                    skip = fuse as usize;
                    let params = BatchNormParams {
                        channels: *channels as u32,
                        plane: (m.height * m.width) as u32,
                        batch_slot,
                        relu: fuse as u32,
                    };
                    let scale = storage_buffer(&self.ctx.device, "bn scale", &scale);
                    let shift = storage_buffer(&self.ctx.device, "bn shift", &shift);
                    let (bi, data) = (self.batch_info.clone(), self.buf(loc).clone());
                    steps.push(self.step(
                        Kernel::BatchNorm,
                        label(name),
                        &params,
                        &[&bi, &scale, &shift, &data],
                        DispatchSize::Elementwise {
                            per_window: m.len() as u32,
                        },
                    ));
                    self.owned.extend([scale, shift]);
                }
                Layer::Relu => {
                    let params = ActivationParams::relu(shape.len() as u32, batch_slot);
                    let (bi, data) = (self.batch_info.clone(), self.buf(loc).clone());
                    steps.push(self.step(
                        Kernel::Relu,
                        label(&format!("relu#{i}")),
                        &params,
                        &[&bi, &data],
                        DispatchSize::Elementwise {
                            per_window: shape.len() as u32,
                        },
                    ));
                }
                Layer::MaxPool { size, stride } => {
                    let (Shape::Map(m), Shape::Map(o)) = (shape, out_shape) else {
                        unreachable!("validated")
                    };
                    let (pad_top, _) = crate::model::same_pool_padding(m.height, *size, *stride);
                    let (pad_left, _) = crate::model::same_pool_padding(m.width, *size, *stride);
                    let params = MaxPoolParams {
                        channels: m.channels as u32,
                        height: m.height as u32,
                        width: m.width as u32,
                        out_height: o.height as u32,
                        out_width: o.width as u32,
                        size: *size as u32,
                        stride: *stride as u32,
                        pad_top: pad_top as u32,
                        pad_left: pad_left as u32,
                        batch_slot,
                        _pad: [0; 2],
                    };
                    let out = loc.next();
                    let (bi, src, dst) = (
                        self.batch_info.clone(),
                        self.buf(loc).clone(),
                        self.buf(out).clone(),
                    );
                    steps.push(self.step(
                        Kernel::MaxPool,
                        label(&format!("pool#{i}")),
                        &params,
                        &[&bi, &src, &dst],
                        DispatchSize::Elementwise {
                            per_window: o.len() as u32,
                        },
                    ));
                    loc = out;
                }
                Layer::Dropout { .. } | Layer::Flatten => {}
                Layer::Recurrent {
                    name,
                    cell,
                    input_size,
                    hidden,
                    bidirectional,
                } => {
                    let Shape::Map(m) = shape else {
                        unreachable!("validated")
                    };
                    if *hidden > RECURRENT_MAX_HIDDEN {
                        return Err(Error::InvalidArgument(format!(
                            "{}.{name}: the GPU recurrent kernel holds at most {RECURRENT_MAX_HIDDEN} hidden units, got {hidden}",
                            stage.name
                        )));
                    }
                    let directions = recurrent_directions(*bidirectional);
                    let out = loc.next();
                    for &reverse in directions {
                        let tensors =
                            recurrent_tensor_names(reverse).map(|t| self.tensor(stage, name, &t));
                        let params = RecurrentParams::direction(
                            m.height,
                            *input_size,
                            *cell,
                            *hidden,
                            directions.len(),
                            reverse,
                            batch_slot,
                            if loc == Loc::Input {
                                gather_offset
                            } else {
                                NONE
                            },
                        );
                        let (bi, idx, src, dst) = (
                            self.batch_info.clone(),
                            self.indices.clone(),
                            self.buf(loc).clone(),
                            self.buf(out).clone(),
                        );
                        let [w_ih, w_hh, b_ih, b_hh] = &tensors;
                        steps.push(self.step(
                            Kernel::Recurrent,
                            label(&format!("{name}{}", if reverse { ".reverse" } else { "" })),
                            &params,
                            &[&bi, &idx, &src, w_ih, w_hh, b_ih, b_hh, &dst],
                            DispatchSize::WorkgroupPerWindow,
                        ));
                        let rows = cell.gates() * hidden;
                        steps.last_mut().expect("just pushed").cost = Cost {
                            flops_per_window: 2 * (m.height * rows * (input_size + hidden)) as u64,
                            weight_bytes: tensors.iter().map(|t| t.size()).sum(),
                        };
                        self.owned.extend(tensors);
                    }
                    padded_stride = Some(recurrent_out_stride(hidden * directions.len()));
                    loc = out;
                }
                Layer::Dense {
                    name,
                    in_features,
                    out_features,
                    activation,
                } => {
                    // A recurrent layer writes rows padded to whole vec4s
                    // (zeros); the weights get matching zero columns.
                    let in_stride = padded_stride.take().unwrap_or(*in_features);
                    if !in_stride.is_multiple_of(4) {
                        return Err(Error::InvalidArgument(format!(
                            "{}.{name}: the GPU dense kernel needs in_features divisible by 4, got {in_features}",
                            stage.name
                        )));
                    }
                    let params = DenseParams {
                        in_features: in_stride as u32,
                        out_features: *out_features as u32,
                        batch_slot,
                        relu: (*activation == Activation::Relu) as u32,
                    };
                    // int8 applies to the first dense layer (fc1), f16 to all.
                    let precision = match self.precision {
                        Precision::Int8 if first_dense => Precision::Int8,
                        Precision::Int8 => Precision::F32,
                        p => p,
                    };
                    first_dense = false;
                    let full = format!("{}.{name}.weight", stage.name);
                    let weight = &self.weights.tensor(&full).data;
                    let padded: Vec<f32>;
                    let weight = if in_stride == *in_features {
                        weight
                    } else {
                        padded = weight
                            .chunks_exact(*in_features)
                            .flat_map(|row| {
                                row.iter()
                                    .copied()
                                    .chain(std::iter::repeat_n(0.0, in_stride - in_features))
                            })
                            .collect();
                        &padded
                    };
                    let weight_buffers =
                        dense_weight_buffers(&self.ctx.device, &full, weight, in_stride, precision);
                    let b = self.tensor(stage, name, "bias");
                    let out = loc.next();
                    let (bi, src, dst) = (
                        self.batch_info.clone(),
                        self.buf(loc).clone(),
                        self.buf(out).clone(),
                    );
                    let mut bound = vec![&bi, &src, &weight_buffers[0], &b, &dst];
                    bound.extend(weight_buffers.get(1));
                    let rows = *out_features as u32;
                    let cost = Cost {
                        flops_per_window: 2 * (*in_features * *out_features) as u64,
                        weight_bytes: weight_buffers.iter().map(|w| w.size()).sum(),
                    };
                    let mut tiled = self.step(
                        Kernel::Dense(precision),
                        label(name),
                        &params,
                        &bound,
                        DispatchSize::Dense { rows },
                    );
                    tiled.cost = cost;
                    // A 16-row block would mostly idle on the small heads,
                    // and a 16-window tile on small batches.
                    if self.kernels == KernelVariant::Subgroup8 && rows >= 16 {
                        tiled.batches = 0..=DENSE_SUBGROUP_MIN_BATCH - 1;
                        let mut subgroup = self.step(
                            Kernel::DenseSubgroup(precision),
                            label(name),
                            &params,
                            &bound,
                            DispatchSize::DenseSubgroup { rows },
                        );
                        subgroup.cost = cost;
                        subgroup.batches = DENSE_SUBGROUP_MIN_BATCH..=u32::MAX;
                        steps.push(tiled);
                        steps.push(subgroup);
                    } else {
                        steps.push(tiled);
                    }
                    self.owned.extend(weight_buffers);
                    self.owned.push(b);
                    loc = out;
                    let head_kernel = match activation {
                        Activation::Sigmoid => Some(Kernel::SigmoidHead),
                        Activation::Softmax => Some(Kernel::SoftmaxHead),
                        _ => None,
                    };
                    if let Some(kernel) = head_kernel {
                        let params = ActivationParams {
                            per_window: *out_features as u32,
                            batch_slot,
                            scatter_offset: head.scatter_offset,
                            result_offset: head.result_offset,
                            leaf_slot: head.leaf_slot,
                            leaf_id: head.leaf_id,
                            result_stride: RESULT_STRIDE,
                            _pad: 0,
                        };
                        let (bi, idx, src, res) = (
                            self.batch_info.clone(),
                            self.indices.clone(),
                            self.buf(loc).clone(),
                            self.results.clone(),
                        );
                        steps.push(self.step(
                            kernel,
                            label(&format!("{name}.{activation}")),
                            &params,
                            &[&bi, &idx, &src, &res],
                            DispatchSize::Elementwise { per_window: 1 },
                        ));
                    }
                }
            }
            shape = out_shape;
        }
        Ok(steps)
    }
}

/// One kernel's device time in a profiled batch.
#[derive(Clone, Debug, serde::Serialize)]
pub struct KernelTime {
    pub label: String,
    /// Windows it ran on (a leaf's share of the batch).
    pub windows: u32,
    pub ms: f64,
    pub gflop_s: f64,
    /// Weight bytes read / time, counting each weight once.
    pub weight_gb_s: f64,
}

/// Device memory the engine allocated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryUse {
    /// Weights and kernel parameters, uploaded once.
    pub model_bytes: u64,
    /// Input, activation, routing and result buffers for `max_batch` windows.
    pub batch_bytes: u64,
    /// What each window of `max_batch` costs in those buffers.
    pub bytes_per_window: u64,
}

/// Buffers the engine holds, preallocated for `max_batch` windows.
struct Buffers {
    input: wgpu::Buffer,
    batch_info: wgpu::Buffer,
    results: wgpu::Buffer,
    staging: wgpu::Buffer,
    dispatch_args: wgpu::Buffer,
    /// Kept alive for the bind groups.
    _others: Vec<wgpu::Buffer>,
}

/// RL-CNN (or a single-stage baseline) on a wgpu device.
pub struct GpuBackend {
    ctx: Arc<GpuContext>,
    pipelines: Pipelines,
    architecture: Architecture,
    max_batch: u32,
    buffers: Buffers,
    root: Vec<Step>,
    route: Option<Step>,
    /// Upper then lower leaf; their workgroup counts come from `dispatch_args`.
    leaves: Vec<Vec<Step>>,
    memory: MemoryUse,
    precision: Precision,
    kernels: KernelVariant,
    /// One batch at a time: the buffers are shared.
    busy: Mutex<()>,
}

/// Bytes of the largest single tensor, which must fit one storage binding.
fn largest_tensor_bytes(weights: &ModelWeights) -> (String, u64) {
    weights
        .tensors()
        .map(|(n, t)| (n.clone(), t.data.len() as u64 * 4))
        .max_by_key(|(_, b)| *b)
        .unwrap_or_default()
}

/// The largest activation of any stage, in floats per window.
fn largest_activation(weights: &ModelWeights) -> u64 {
    weights
        .model
        .stages()
        .flat_map(|s| s.shapes().unwrap_or_default())
        .map(|s| recurrent_out_stride(s.len()) as u64)
        .max()
        .unwrap_or(1)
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
        let per_window = largest_activation(weights);
        // Indices inside the kernels are u32: keep every activation buffer
        // below 2^31 values.
        let fit = (binding_limit / (per_window * 4)).min((1u64 << 31) / per_window);
        let max_batch = (max_batch as u64).min(fit).max(1) as u32;
        if fit == 0 {
            return Err(Error::NoAdapter(format!(
                "adapter {} cannot hold one window's activations ({} bytes per binding allowed)",
                ctx.adapter, binding_limit
            )));
        }
        let pipelines = ctx.checked("compiling the shaders", || {
            Ok(Pipelines::new(
                &ctx.device,
                &[Precision::F32, precision],
                kernels == KernelVariant::Subgroup8,
            ))
        })?;
        let (buffers, root, route, leaves, memory) = ctx.checked("uploading the model", || {
            Self::build(
                &ctx, &pipelines, weights, max_batch, per_window, precision, kernels,
            )
        })?;
        Ok(GpuBackend {
            architecture: weights.model.architecture,
            ctx,
            pipelines,
            max_batch,
            buffers,
            root,
            route,
            leaves,
            memory,
            precision,
            kernels,
            busy: Mutex::new(()),
        })
    }

    #[allow(clippy::type_complexity)]
    fn build(
        ctx: &GpuContext,
        pipelines: &Pipelines,
        weights: &ModelWeights,
        max_batch: u32,
        per_window: u64,
        precision: Precision,
        kernels: KernelVariant,
    ) -> Result<(Buffers, Vec<Step>, Option<Step>, Vec<Vec<Step>>, MemoryUse)> {
        let device = &ctx.device;
        let b = max_batch as u64;
        let usage = wgpu::BufferUsages::empty();
        let input = scratch_buffer(device, "input windows", b * WINDOW_VALUES as u64 * 4, usage);
        let ping = scratch_buffer(device, "activations ping", b * per_window * 4, usage);
        let pong = scratch_buffer(device, "activations pong", b * per_window * 4, usage);
        let batch_info = scratch_buffer(device, "batch info", 16, usage);
        let indices = scratch_buffer(device, "leaf window lists", 2 * b * 4, usage);
        let results = scratch_buffer(device, "results", b * RESULT_STRIDE as u64 * 4, usage);
        let staging = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("results read-back"),
            size: b * RESULT_STRIDE as u64 * 4,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut builder = Builder {
            ctx,
            pipelines,
            weights,
            input: &input,
            ping: &ping,
            pong: &pong,
            batch_info: &batch_info,
            indices: &indices,
            results: &results,
            precision,
            kernels,
            owned: Vec::new(),
        };
        let model = &weights.model;
        let root = builder.compile(
            &model.root,
            0,
            NONE,
            HeadTarget {
                scatter_offset: NONE,
                result_offset: 0,
                leaf_slot: NONE,
                leaf_id: 0,
            },
        )?;
        let mut leaves = Vec::new();
        for (leaf_id, leaf) in model.leaves.iter().enumerate() {
            let list_offset = leaf_id as u32 * max_batch;
            leaves.push(builder.compile(
                leaf,
                1 + leaf_id as u32,
                list_offset,
                HeadTarget {
                    scatter_offset: list_offset,
                    result_offset: 1,
                    leaf_slot: LEAF_SLOT,
                    leaf_id: leaf_id as u32,
                },
            )?);
        }
        let model_bytes: u64 = builder.owned.iter().map(|b| b.size()).sum();
        let mut owned = std::mem::take(&mut builder.owned);
        let (route, dispatch_args) = if leaves.is_empty() {
            (
                None,
                scratch_buffer(device, "dispatch args", 16, wgpu::BufferUsages::INDIRECT),
            )
        } else {
            // Every leaf has the same kernel sequence; the plan lists it once.
            let plan: Vec<PlanEntry> = leaves[0].iter().map(Step::plan_entry).collect();
            let plan_buffer = storage_buffer(device, "leaf dispatch plan", &plan);
            let dispatch_args = scratch_buffer(
                device,
                "dispatch args",
                (2 * plan.len() as u64 * 12).max(16),
                wgpu::BufferUsages::INDIRECT,
            );
            let params = RoutingParams {
                result_stride: RESULT_STRIDE,
                lower_offset: max_batch,
                plan_len: plan.len() as u32,
                threshold: UPPER_THRESHOLD,
            };
            let params_buffer = uniform_buffer(device, "routing", &params);
            let bind_group = pipelines.bind(
                device,
                Kernel::Route,
                &[
                    &params_buffer,
                    &batch_info,
                    &indices,
                    &results,
                    &plan_buffer,
                    &dispatch_args,
                ],
            );
            owned.extend([plan_buffer, params_buffer]);
            (
                Some(Step {
                    kernel: Kernel::Route,
                    bind_group,
                    size: DispatchSize::Single,
                    label: "routing".into(),
                    cost: Default::default(),
                    batches: ALL_BATCHES,
                }),
                dispatch_args,
            )
        };
        let batch_buffers = [
            &input,
            &ping,
            &pong,
            &batch_info,
            &indices,
            &results,
            &staging,
            &dispatch_args,
        ];
        let batch_bytes: u64 = batch_buffers.iter().map(|b| b.size()).sum();
        let memory = MemoryUse {
            model_bytes,
            batch_bytes,
            bytes_per_window: (WINDOW_VALUES as u64
                + 2 * per_window
                + 2
                + 2 * RESULT_STRIDE as u64)
                * 4,
        };
        owned.extend([ping, pong, indices]);
        Ok((
            Buffers {
                input,
                batch_info,
                results,
                staging,
                dispatch_args,
                _others: owned,
            },
            root,
            route,
            leaves,
            memory,
        ))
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

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Every kernel launch of a batch of `windows`, in order, with its label.
    pub fn step_labels(&self, windows: u32) -> Vec<String> {
        self.launches(windows)
            .iter()
            .map(|l| l.step.label.clone())
            .collect()
    }

    fn upload(&self, windows: &[Window]) {
        let n = windows.len() as u32;
        let values: Vec<f32> = windows
            .iter()
            .flat_map(|w| w.values().iter().copied())
            .collect();
        let queue = &self.ctx.queue;
        queue.write_buffer(&self.buffers.input, 0, bytemuck::cast_slice(&values));
        queue.write_buffer(
            &self.buffers.batch_info,
            0,
            bytemuck::cast_slice(&[n, 0, 0, 0]),
        );
    }

    /// Every launch of a batch of `n` windows in order, with where its
    /// workgroup count comes from: `None` for the host (root, routing),
    /// `Some(offset)` for the indirect arguments the routing kernel wrote
    /// (leaves; every leaf step has a slot, used or not).
    fn launches(&self, n: u32) -> Vec<Launch<'_>> {
        let mut out: Vec<Launch<'_>> = self
            .root
            .iter()
            .chain(self.route.iter())
            .map(|step| Launch {
                step,
                indirect: None,
                leaf: None,
            })
            .collect();
        let mut slot = 0u64;
        for (leaf, steps) in self.leaves.iter().enumerate() {
            for step in steps {
                out.push(Launch {
                    step,
                    indirect: Some(slot * 12),
                    leaf: Some(leaf),
                });
                slot += 1;
            }
        }
        out.retain(|l| l.step.batches.contains(&n));
        out
    }

    /// Records one batch of `n` windows: two passes (host-sized, then
    /// indirect), or with a timer one timed pass per launch.
    fn encode(&self, encoder: &mut wgpu::CommandEncoder, n: u32, timer: Option<&PassTimer>) {
        let record = |pass: &mut wgpu::ComputePass<'_>, launch: &Launch<'_>| match launch.indirect {
            None => launch.step.dispatch(&self.pipelines, pass, n),
            Some(offset) => launch.step.dispatch_indirect(
                &self.pipelines,
                pass,
                &self.buffers.dispatch_args,
                offset,
            ),
        };
        let launches = self.launches(n);
        match timer {
            Some(t) => {
                for (i, launch) in launches.iter().enumerate() {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(&launch.step.label),
                        timestamp_writes: Some(t.writes(i as u32)),
                    });
                    record(&mut pass, launch);
                }
            }
            None => {
                for (label, indirect_pass) in [("root", false), ("leaves", true)] {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(label),
                        timestamp_writes: None,
                    });
                    for launch in launches
                        .iter()
                        .filter(|l| l.indirect.is_some() == indirect_pass)
                    {
                        record(&mut pass, launch);
                    }
                }
            }
        }
    }

    /// Device time of every kernel for one batch (at most `max_batch`
    /// windows), from timestamp queries; `None` when the adapter has none.
    pub fn profile(&self, windows: &[Window]) -> Result<Option<Vec<KernelTime>>> {
        if windows.is_empty() || windows.len() > self.max_batch as usize {
            return Err(Error::InvalidArgument(format!(
                "profiling takes 1 to {} windows, got {}",
                self.max_batch,
                windows.len()
            )));
        }
        let n = windows.len() as u32;
        let launches = self.launches(n);
        let Some(timer) = PassTimer::new(&self.ctx, launches.len() as u32) else {
            return Ok(None);
        };
        let _guard = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        self.ctx.checked("profiling a batch", || {
            self.upload(windows);
            let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
            self.encode(&mut encoder, n, Some(&timer));
            timer.resolve(&mut encoder);
            self.ctx.queue.submit([encoder.finish()]);
            self.ctx.wait("profiling a batch")?;
            let ms = timer.read_ms(&self.ctx)?;
            let info: Vec<u32> =
                bytemuck::cast_slice(&self.ctx.read_back(&self.buffers.batch_info, 16)?).to_vec();
            Ok(Some(
                launches
                    .iter()
                    .zip(ms)
                    .map(|(launch, ms)| {
                        let step = launch.step;
                        let windows = match launch.leaf {
                            None => n,
                            Some(leaf) => info[1 + leaf],
                        };
                        let s = ms / 1e3;
                        KernelTime {
                            label: step.label.clone(),
                            windows,
                            ms,
                            gflop_s: (step.cost.flops_per_window * windows as u64) as f64 / s / 1e9,
                            weight_gb_s: if windows > 0 {
                                step.cost.weight_bytes as f64 / s / 1e9
                            } else {
                                0.0
                            },
                        }
                    })
                    .collect(),
            ))
        })
    }

    /// FLOPs and weight bytes of one inference: the root plus one leaf.
    pub fn inference_cost(&self) -> Cost {
        // A layer with a small- and a large-batch step counts once.
        let sum = |steps: &[Step]| {
            steps
                .iter()
                .filter(|s| s.batches.contains(&1))
                .fold(Cost::default(), |a, s| Cost {
                    flops_per_window: a.flops_per_window + s.cost.flops_per_window,
                    weight_bytes: a.weight_bytes + s.cost.weight_bytes,
                })
        };
        let (root, leaf) = (
            sum(&self.root),
            self.leaves.first().map(|l| sum(l)).unwrap_or_default(),
        );
        Cost {
            flops_per_window: root.flops_per_window + leaf.flops_per_window,
            weight_bytes: root.weight_bytes + leaf.weight_bytes,
        }
    }

    /// The adapter's streaming-copy bandwidth and FMA rate, measured now.
    pub fn ceilings(&self) -> Result<super::ceiling::Ceilings> {
        let _guard = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        super::ceiling::measure(&self.ctx, &self.pipelines)
    }

    fn infer_chunk(&self, windows: &[Window]) -> Result<Vec<StageOutputs>> {
        let n = windows.len() as u32;
        self.upload(windows);
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        self.encode(&mut encoder, n, None);
        let bytes = n as u64 * RESULT_STRIDE as u64 * 4;
        encoder.copy_buffer_to_buffer(&self.buffers.results, 0, &self.buffers.staging, 0, bytes);
        self.ctx.queue.submit([encoder.finish()]);
        let raw = self.ctx.map_and_read(&self.buffers.staging, bytes)?;
        let results: &[f32] = bytemuck::cast_slice(&raw);
        Ok(results
            .chunks_exact(RESULT_STRIDE as usize)
            .map(|r| {
                if self.architecture.is_two_stage() {
                    StageOutputs {
                        root: vec![r[0]],
                        leaf: Some((r[LEAF_SLOT as usize] as usize, r[1..5].to_vec())),
                    }
                } else {
                    StageOutputs {
                        root: r.to_vec(),
                        leaf: None,
                    }
                }
            })
            .collect())
    }
}

impl Backend for GpuBackend {
    fn describe(&self) -> String {
        format!(
            "gpu: {} (max batch {}, {} dense weights, {} kernels)",
            self.ctx.adapter,
            self.max_batch,
            self.precision.as_str(),
            self.kernels.as_str()
        )
    }

    fn infer(&self, windows: &[Window]) -> Result<Vec<StageOutputs>> {
        let _guard = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        let mut out = Vec::with_capacity(windows.len());
        for chunk in windows.chunks(self.max_batch as usize) {
            out.extend(
                self.ctx
                    .checked("scoring a batch", || self.infer_chunk(chunk))?,
            );
        }
        Ok(out)
    }
}

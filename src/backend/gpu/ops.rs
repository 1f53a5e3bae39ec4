//! Each kernel on its own, on host data: the per-operation tests check these
//! against the CPU reference ([`crate::backend::reference::ops`]). They use the same
//! pipelines and parameter blocks as the engine.

use std::sync::Arc;

use crate::error::Result;
use crate::model::{same_pool_padding, MapShape};

use super::context::GpuContext;
use super::params::*;
use super::pipelines::{
    dense_weight_buffers, scratch_buffer, storage_buffer, uniform_buffer, Pipelines, Step,
    ALL_BATCHES,
};
use super::shaders::Kernel;

/// Runs single kernels on one device.
pub struct GpuOps {
    ctx: Arc<GpuContext>,
    pipelines: Pipelines,
}

/// What the routing kernel produced.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Routed {
    pub upper: Vec<u32>,
    pub lower: Vec<u32>,
    /// Indirect dispatch arguments (x, y, z) per plan entry: upper leaf's, then lower's.
    pub dispatch_args: Vec<[u32; 3]>,
}

impl GpuOps {
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        let pipelines = ctx.checked("compiling the shaders", || {
            Ok(Pipelines::new(
                &ctx.device,
                &[Precision::F32, Precision::F16, Precision::Int8],
                ctx.subgroup_size == Some(8),
            ))
        })?;
        Ok(GpuOps { ctx, pipelines })
    }

    fn run<P: bytemuck::Pod>(
        &self,
        kernel: Kernel,
        params: &P,
        buffers: &[&wgpu::Buffer],
        size: DispatchSize,
        windows: u32,
        read: &wgpu::Buffer,
    ) -> Result<Vec<f32>> {
        self.ctx.checked(kernel.entry_point(), || {
            let device = &self.ctx.device;
            let params = uniform_buffer(device, "params", params);
            let mut all = vec![&params];
            all.extend_from_slice(buffers);
            let step = Step {
                kernel,
                bind_group: self.pipelines.bind(device, kernel, &all),
                size,
                label: kernel.entry_point().into(),
                cost: Default::default(),
                batches: ALL_BATCHES,
            };
            let mut encoder = device.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                step.dispatch(&self.pipelines, &mut pass, windows);
            }
            // One submission, as the engine's: the wait (and its timeout)
            // then covers the kernel (a second submission can block on lavapipe
            // until the first has run).
            let staging = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("read-back"),
                size: read.size(),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            encoder.copy_buffer_to_buffer(read, 0, &staging, 0, read.size());
            self.ctx.queue.submit([encoder.finish()]);
            let bytes = self.ctx.map_and_read(&staging, read.size())?;
            Ok(bytemuck::cast_slice(&bytes).to_vec())
        })
    }

    fn batch_info(&self, batch: u32) -> wgpu::Buffer {
        storage_buffer(&self.ctx.device, "batch info", &[batch, 0, 0, 0])
    }

    fn output(&self, floats: usize) -> wgpu::Buffer {
        scratch_buffer(
            &self.ctx.device,
            "output",
            floats as u64 * 4,
            wgpu::BufferUsages::empty(),
        )
    }

    /// Convolution of `batch` maps of `shape` (channel-major, concatenated),
    /// by the `variant` kernel.
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d(
        &self,
        input: &[f32],
        batch: u32,
        shape: MapShape,
        weight: &[f32],
        bias: &[f32],
        out_channels: usize,
        kernel: usize,
        padding: usize,
        variant: KernelVariant,
    ) -> Result<Vec<f32>> {
        self.ctx.check_variant(variant)?;
        let (oh, ow) = (
            shape.height + 2 * padding + 1 - kernel,
            shape.width + 2 * padding + 1 - kernel,
        );
        let params = Conv2dParams {
            in_channels: shape.channels as u32,
            height: shape.height as u32,
            width: shape.width as u32,
            out_channels: out_channels as u32,
            kernel: kernel as u32,
            padding: padding as u32,
            out_height: oh as u32,
            out_width: ow as u32,
            batch_slot: 0,
            gather_offset: NONE,
            relu: 0,
            _pad: 0,
        };
        let d = &self.ctx.device;
        let per_window = out_channels * oh * ow;
        let out = self.output(batch as usize * per_window);
        let buffers = [
            &self.batch_info(batch),
            &storage_buffer(d, "indices", &[0u32]),
            &storage_buffer(d, "input", input),
            &storage_buffer(
                d,
                "weight",
                &conv_weight_out_last(weight, out_channels, shape.channels, kernel),
            ),
            &storage_buffer(d, "bias", bias),
            &out,
        ];
        let per_window = conv_invocations_per_window(out_channels, oh, ow, variant);
        self.run(
            variant.conv_kernel(),
            &params,
            &buffers,
            DispatchSize::Elementwise { per_window },
            batch,
            &out,
        )
    }

    /// Batch norm as the affine map the engine folds it into, optionally with ReLU.
    pub fn batch_norm(
        &self,
        data: &[f32],
        batch: u32,
        shape: MapShape,
        scale: &[f32],
        shift: &[f32],
        relu: bool,
    ) -> Result<Vec<f32>> {
        let params = BatchNormParams {
            channels: shape.channels as u32,
            plane: (shape.height * shape.width) as u32,
            batch_slot: 0,
            relu: relu as u32,
        };
        let d = &self.ctx.device;
        let buf = storage_buffer(d, "data", data);
        let buffers = [
            &self.batch_info(batch),
            &storage_buffer(d, "scale", scale),
            &storage_buffer(d, "shift", shift),
            &buf,
        ];
        self.run(
            Kernel::BatchNorm,
            &params,
            &buffers,
            DispatchSize::Elementwise {
                per_window: shape.len() as u32,
            },
            batch,
            &buf,
        )
    }

    /// One recurrent layer over `batch` sequences of `steps` × `input_size`
    /// values, one [`reference::ops::RecurrentWeights`](crate::backend::reference::ops::RecurrentWeights)
    /// per direction (forward, then reverse). Returns `[batch][stride]` with
    /// `stride` = [`recurrent_out_stride`]`(hidden · directions)`; the padding
    /// starts as 7.0 so a test sees that the kernel zeroes it.
    #[allow(clippy::too_many_arguments)]
    pub fn recurrent(
        &self,
        input: &[f32],
        batch: u32,
        steps: usize,
        input_size: usize,
        cell: crate::model::RecurrentCell,
        hidden: usize,
        directions: &[crate::backend::reference::ops::RecurrentWeights<'_>],
    ) -> Result<Vec<f32>> {
        let d = &self.ctx.device;
        let stride = recurrent_out_stride(hidden * directions.len());
        let out = storage_buffer(d, "output", &vec![7.0f32; batch as usize * stride]);
        let (batch_info, indices, input) = (
            self.batch_info(batch),
            storage_buffer(d, "indices", &[0u32]),
            storage_buffer(d, "input", input),
        );
        let mut result = Vec::new();
        for (reverse, w) in directions.iter().enumerate() {
            let params = RecurrentParams::direction(
                steps,
                input_size,
                cell,
                hidden,
                directions.len(),
                reverse == 1,
                0,
                NONE,
            );
            let buffers = [
                &batch_info,
                &indices,
                &input,
                &storage_buffer(d, "w_ih", w.w_ih),
                &storage_buffer(d, "w_hh", w.w_hh),
                &storage_buffer(d, "b_ih", w.b_ih),
                &storage_buffer(d, "b_hh", w.b_hh),
                &out,
            ];
            result = self.run(
                Kernel::Recurrent,
                &params,
                &buffers,
                DispatchSize::WorkgroupPerWindow,
                batch,
                &out,
            )?;
        }
        Ok(result)
    }

    pub fn max_pool(
        &self,
        input: &[f32],
        batch: u32,
        shape: MapShape,
        size: usize,
        stride: usize,
    ) -> Result<Vec<f32>> {
        let (oh, ow) = (shape.height.div_ceil(stride), shape.width.div_ceil(stride));
        let params = MaxPoolParams {
            channels: shape.channels as u32,
            height: shape.height as u32,
            width: shape.width as u32,
            out_height: oh as u32,
            out_width: ow as u32,
            size: size as u32,
            stride: stride as u32,
            pad_top: same_pool_padding(shape.height, size, stride).0 as u32,
            pad_left: same_pool_padding(shape.width, size, stride).0 as u32,
            batch_slot: 0,
            _pad: [0; 2],
        };
        let per_window = shape.channels * oh * ow;
        let out = self.output(batch as usize * per_window);
        let buffers = [
            &self.batch_info(batch),
            &storage_buffer(&self.ctx.device, "input", input),
            &out,
        ];
        self.run(
            Kernel::MaxPool,
            &params,
            &buffers,
            DispatchSize::Elementwise {
                per_window: per_window as u32,
            },
            batch,
            &out,
        )
    }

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
        let out_features = bias.len();
        let params = DenseParams {
            in_features: in_features as u32,
            out_features: out_features as u32,
            batch_slot: 0,
            relu: relu as u32,
        };
        let d = &self.ctx.device;
        let out = self.output(batch as usize * out_features);
        let weights = dense_weight_buffers(d, "weight", weight, in_features, precision);
        let (info, input, bias) = (
            self.batch_info(batch),
            storage_buffer(d, "input", input),
            storage_buffer(d, "bias", bias),
        );
        let mut buffers = vec![&info, &input, &weights[0], &bias, &out];
        buffers.extend(weights.get(1));
        let rows = out_features as u32;
        let (kernel, size) = match kernel {
            KernelVariant::Tiled => (Kernel::Dense(precision), DispatchSize::Dense { rows }),
            KernelVariant::Subgroup8 => (
                Kernel::DenseSubgroup(precision),
                DispatchSize::DenseSubgroup { rows },
            ),
        };
        self.run(kernel, &params, &buffers, size, batch, &out)
    }

    pub fn relu(&self, data: &[f32]) -> Result<Vec<f32>> {
        let params = ActivationParams::relu(data.len() as u32, 0);
        let buf = storage_buffer(&self.ctx.device, "data", data);
        self.run(
            Kernel::Relu,
            &params,
            &[&self.batch_info(1), &buf],
            DispatchSize::Elementwise {
                per_window: data.len() as u32,
            },
            1,
            &buf,
        )
    }

    /// A stage head over `[batch][classes]` logits; returns the results buffer
    /// (RESULT_STRIDE floats per window, probabilities from `result_offset`),
    /// scattered through `scatter` when given.
    pub fn head(
        &self,
        softmax: bool,
        logits: &[f32],
        batch: u32,
        classes: usize,
        result_offset: u32,
        scatter: Option<&[u32]>,
    ) -> Result<Vec<f32>> {
        let d = &self.ctx.device;
        let windows = scatter.map_or(batch as usize, |s| {
            s.iter()
                .max()
                .map_or(0, |m| *m as usize + 1)
                .max(batch as usize)
        });
        let results = self.output(windows * RESULT_STRIDE as usize);
        let params = ActivationParams {
            per_window: classes as u32,
            batch_slot: 0,
            scatter_offset: if scatter.is_some() { 0 } else { NONE },
            result_offset,
            leaf_slot: if scatter.is_some() { LEAF_SLOT } else { NONE },
            leaf_id: 1,
            result_stride: RESULT_STRIDE,
            _pad: 0,
        };
        let indices = storage_buffer(d, "indices", scatter.unwrap_or(&[0]));
        let buffers = [
            &self.batch_info(batch),
            &indices,
            &storage_buffer(d, "logits", logits),
            &results,
        ];
        let kernel = if softmax {
            Kernel::SoftmaxHead
        } else {
            Kernel::SigmoidHead
        };
        self.run(
            kernel,
            &params,
            &buffers,
            DispatchSize::Elementwise { per_window: 1 },
            batch,
            &results,
        )
    }

    /// Routes windows by P(upper) (`p_upper[b]`), with a dispatch plan.
    pub fn route(&self, p_upper: &[f32], plan: &[DispatchSize]) -> Result<Routed> {
        let d = &self.ctx.device;
        let n = p_upper.len();
        let mut results = vec![0.0f32; n.max(1) * RESULT_STRIDE as usize];
        for (b, p) in p_upper.iter().enumerate() {
            results[b * RESULT_STRIDE as usize] = *p;
        }
        let entries: Vec<PlanEntry> = plan.iter().map(DispatchSize::plan_entry).collect();
        let batch_info = storage_buffer(d, "batch info", &[n as u32, 0, 0, 0]);
        let indices = storage_buffer(d, "indices", &vec![u32::MAX; 2 * n.max(1)]);
        let args = scratch_buffer(
            d,
            "args",
            (entries.len() * 24).max(16) as u64,
            wgpu::BufferUsages::INDIRECT,
        );
        let params = RoutingParams {
            result_stride: RESULT_STRIDE,
            lower_offset: n as u32,
            plan_len: entries.len() as u32,
            threshold: crate::model::UPPER_THRESHOLD,
        };
        let buffers = [
            &batch_info,
            &indices,
            &storage_buffer(d, "results", &results),
            &storage_buffer(d, "plan", &entries),
            &args,
        ];
        self.run(
            Kernel::Route,
            &params,
            &buffers,
            DispatchSize::Single,
            n as u32,
            &args,
        )?;
        let info: Vec<u32> = bytemuck::cast_slice(&self.ctx.read_back(&batch_info, 16)?).to_vec();
        let idx: Vec<u32> =
            bytemuck::cast_slice(&self.ctx.read_back(&indices, indices.size())?).to_vec();
        let raw: Vec<u32> = bytemuck::cast_slice(&self.ctx.read_back(&args, args.size())?).to_vec();
        let (up, down) = (info[1] as usize, info[2] as usize);
        Ok(Routed {
            upper: idx[..up].to_vec(),
            lower: idx[n..n + down].to_vec(),
            dispatch_args: raw
                .chunks_exact(3)
                .take(2 * entries.len())
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
        })
    }

    /// The ceiling FMA loop, `iterations` per invocation over `invocations`
    /// invocations: a kernel whose running time is chosen by the caller (the
    /// wait-timeout tests give it more time than the timeout allows).
    pub fn fma_loop(&self, invocations: u32, iterations: u32) -> Result<Vec<f32>> {
        let out = self.output(invocations as usize * 4);
        self.run(
            Kernel::FmaLoop,
            &super::ceiling::CeilingParams {
                n: iterations,
                _pad: [0; 3],
            },
            &[&out],
            DispatchSize::Elementwise { per_window: 1 },
            invocations,
            &out,
        )
    }
}

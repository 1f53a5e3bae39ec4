//! Each kernel on its own, on host data, for the per-operation tests: every
//! method lowers one layer with the engine's own [`StageLowering`] (the same
//! weight preparation and parameter blocks), binds the planned step with the
//! engine's `bind_step`, runs it and reads its output back. The tests
//! compare the results with the CPU reference
//! ([`crate::backend::reference::ops`]).

use std::sync::Arc;

use crate::backend::reference::ops::RecurrentWeights;
use crate::core::model::{BatchNorm, Conv2d, MapShape, MaxPool, Recurrent, RecurrentCell};
use crate::error::Result;

use super::build::{bind_step, Step};
use super::context::GpuContext;
use super::params::*;
use super::pipelines::{scratch_buffer, storage_buffer, uniform_buffer, Pipelines};
use super::plan::{
    dispatch_plan_table, route_step, wide_conv_steps, Binding, Loc, LowerOptions, PlannedStep,
    PreparedTensor, StageLowering, ALL_BATCHES,
};
use super::shaders::Kernel;

mod dense;

/// Runs single kernels on one device.
pub struct GpuOps {
    ctx: Arc<GpuContext>,
    pipelines: Pipelines,
}

/// Words of the single-kernel runs' `batch_info`: the batch, then up to
/// [`MAX_LEAVES`] leaves' counts, padded to 16 bytes.
const BATCH_INFO_WORDS: usize = (1 + MAX_LEAVES as usize).div_ceil(4) * 4;

/// What the routing kernel produced for a two-leaf model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Routed {
    /// Windows routed to the upper leaf.
    pub upper: Vec<u32>,
    /// Windows routed to the lower leaf.
    pub lower: Vec<u32>,
    /// Indirect dispatch arguments (x, y, z) per plan entry: upper leaf's, then lower's.
    pub dispatch_args: Vec<[u32; 3]>,
}

/// What the routing kernel produced for any number of leaves.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RoutedLeaves {
    /// Each leaf's windows, in window order.
    pub lists: Vec<Vec<u32>>,
    /// Each leaf's window count, as the kernel stored it for the leaf's kernels.
    pub counts: Vec<u32>,
    /// Indirect dispatch arguments (x, y, z) per plan entry, leaf 0's first.
    pub dispatch_args: Vec<[u32; 3]>,
}

/// The host data of one run: what the batch buffers start as.
struct HostBuffers<'a> {
    windows: u32,
    input: &'a [f32],
    /// The activation buffer a step writes (`Loc::Ping`), as it starts.
    output: Vec<f32>,
    indices: Vec<u32>,
    results: Vec<f32>,
    dispatch_arg_bytes: u64,
}

impl<'a> HostBuffers<'a> {
    fn new(windows: u32, input: &'a [f32], output_floats: usize) -> Self {
        HostBuffers {
            windows,
            input,
            output: vec![0.0; output_floats.max(1)],
            indices: vec![0],
            results: vec![0.0],
            dispatch_arg_bytes: 16,
        }
    }
}

/// What a run read back: the last step's output, and the window counts and
/// lists (which only the routing kernel writes).
struct ReadBack {
    output: Vec<u32>,
    batch_info: Vec<u32>,
    indices: Vec<u32>,
}

/// The steps that run for a host batch of `batch` windows.
fn for_batch(steps: Vec<PlannedStep>, batch: u32) -> Vec<PlannedStep> {
    steps
        .into_iter()
        .filter(|s| s.batches.contains(&batch))
        .collect()
}

fn floats(words: Vec<u32>) -> Vec<f32> {
    words.into_iter().map(f32::from_bits).collect()
}

impl GpuOps {
    /// A harness on `ctx`.
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        let pipelines = ctx.checked("compiling the shaders", || {
            let kernels = Pipelines::available(
                &[Precision::F32, Precision::F16, Precision::Int8],
                ctx.subgroups,
            )
            .into_iter()
            // The 8-lane kernels compile anywhere with subgroups but are
            // only right with exactly 8 lanes.
            .filter(|k| {
                ctx.subgroup_size == Some(8)
                    || !matches!(k, Kernel::Conv2dSubgroup | Kernel::DenseSubgroup(_))
            })
            .collect::<Vec<_>>();
            Ok(Pipelines::new(&ctx.device, &kernels, ctx.native_f16))
        })?;
        Ok(GpuOps { ctx, pipelines })
    }

    /// A lowering of one stage named `op`, reading windows in batch order.
    fn lowering<'t>(
        tensors: &'t mut Vec<PreparedTensor>,
        precision: Precision,
        variant: KernelVariant,
    ) -> StageLowering<'t> {
        let options = LowerOptions {
            max_batch: 1,
            precision,
            variant,
        };
        StageLowering::new("op", 0, NONE, tensors, options)
    }

    /// Copies `read` out in the same submission as the recorded kernels (one
    /// submission, as the engine's: the wait, and its timeout, then covers
    /// the kernels), submits, and returns its words.
    fn submit_and_read(
        &self,
        mut encoder: wgpu::CommandEncoder,
        read: &wgpu::Buffer,
    ) -> Result<Vec<u32>> {
        let staging = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("read-back"),
            size: read.size(),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        encoder.copy_buffer_to_buffer(read, 0, &staging, 0, read.size());
        self.ctx.queue.submit([encoder.finish()]);
        let bytes = self.ctx.map_and_read(&staging, read.size())?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }

    /// Runs planned `steps` in order on `host` data, in one submission as
    /// the engine does (the wait, and its timeout, then covers the kernels).
    fn run(
        &self,
        steps: &[PlannedStep],
        tensors: &[PreparedTensor],
        host: HostBuffers<'_>,
        read_lists: bool,
    ) -> Result<ReadBack> {
        let label = steps.first().map_or("op", |s| s.label.as_str()).to_owned();
        self.ctx.checked(&label, || {
            let d = &self.ctx.device;
            let input = storage_buffer(d, "input", host.input);
            let output = storage_buffer(d, "output", &host.output);
            // The batch's window count, then room for every leaf's.
            let mut info = vec![0u32; BATCH_INFO_WORDS];
            info[0] = host.windows;
            let batch_info = storage_buffer(d, "batch info", &info);
            let indices = storage_buffer(d, "indices", &host.indices);
            let results = storage_buffer(d, "results", &host.results);
            let args = scratch_buffer(
                d,
                "dispatch args",
                host.dispatch_arg_bytes,
                wgpu::BufferUsages::INDIRECT,
            );
            let tensors: Vec<wgpu::Buffer> = tensors
                .iter()
                .map(|t| storage_buffer(d, &t.label, &t.words))
                .collect();
            let partial_floats = steps
                .iter()
                .filter_map(|s| match s.size {
                    DispatchSize::DenseGemv { rows, splits } => {
                        Some(rows as u64 * splits as u64 * host.windows as u64)
                    }
                    _ => None,
                })
                .max()
                .unwrap_or(0);
            let partials = scratch_buffer(
                d,
                "partial sums",
                partial_floats * 4,
                wgpu::BufferUsages::empty(),
            );
            let resolve = |b: Binding| match b {
                Binding::Partials => &partials,
                Binding::Activation(Loc::Input) => &input,
                Binding::Activation(_) => &output,
                Binding::BatchInfo => &batch_info,
                Binding::Indices => &indices,
                Binding::Results => &results,
                Binding::DispatchArgs => &args,
                Binding::Tensor(i) => &tensors[i],
                Binding::Params => unreachable!("bound by bind_step"),
            };
            let bound: Vec<(Step, wgpu::Buffer)> = steps
                .iter()
                .map(|s| bind_step(d, &self.pipelines, s, &resolve))
                .collect();
            let mut encoder = d.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                for (step, _) in &bound {
                    step.dispatch(&self.pipelines, &mut pass, host.windows);
                }
            }
            let read = resolve(steps.last().expect("at least one step").output);
            let output = self.submit_and_read(encoder, read)?;
            let words = |bytes: Vec<u8>| bytemuck::cast_slice::<u8, u32>(&bytes).to_vec();
            let (batch_info, indices) = if read_lists {
                (
                    words(self.ctx.read_back(&batch_info, batch_info.size())?),
                    words(self.ctx.read_back(&indices, indices.size())?),
                )
            } else {
                (Vec::new(), Vec::new())
            };
            Ok(ReadBack {
                output,
                batch_info,
                indices,
            })
        })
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
        self.conv2d_fused(
            input,
            batch,
            shape,
            (weight, bias),
            (out_channels, kernel, padding),
            (false, false),
            variant,
        )
    }

    /// As [`GpuOps::conv2d`] with what the engine fuses into the kernel:
    /// `(relu, pool)`, a ReLU and a 2×2 / 2 TensorFlow-'same' max pool in
    /// the store (the output is then the pooled map).
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d_fused(
        &self,
        input: &[f32],
        batch: u32,
        shape: MapShape,
        (weight, bias): (&[f32], &[f32]),
        (out_channels, kernel, padding): (usize, usize, usize),
        (relu, pool): (bool, bool),
        variant: KernelVariant,
    ) -> Result<Vec<f32>> {
        self.ctx.check_variant(variant)?;
        let lowered_as = if variant.is_wide() {
            KernelVariant::Tiled
        } else {
            variant
        };
        // The engine's own policy picks the kernel: the steps whose batch
        // range holds `batch`.
        self.conv2d_steps(
            input,
            batch,
            shape,
            (weight, bias),
            (out_channels, kernel, padding),
            (relu, pool),
            lowered_as,
            |step| {
                if variant.is_wide() {
                    for_batch(wide_conv_steps(step).into(), batch)
                } else {
                    vec![step]
                }
            },
        )
    }

    /// As [`GpuOps::conv2d_fused`], run by one convolution kernel whatever
    /// the batch (`Conv2d`, `Conv2dSubgroup`, `Conv2dSplit` or `Conv2dGemm`).
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d_by(
        &self,
        input: &[f32],
        batch: u32,
        shape: MapShape,
        (weight, bias): (&[f32], &[f32]),
        (out_channels, kernel, padding): (usize, usize, usize),
        (relu, pool): (bool, bool),
        by: Kernel,
    ) -> Result<Vec<f32>> {
        let variant = match by {
            Kernel::Conv2dSubgroup => KernelVariant::Subgroup8,
            Kernel::Conv2d | Kernel::Conv2dSplit | Kernel::Conv2dGemm => KernelVariant::Tiled,
            other => {
                return Err(crate::error::Error::InvalidArgument(format!(
                    "{other:?} is not a convolution kernel"
                )))
            }
        };
        self.ctx.check_variant(variant)?;
        self.conv2d_steps(
            input,
            batch,
            shape,
            (weight, bias),
            (out_channels, kernel, padding),
            (relu, pool),
            variant,
            |step| match by {
                Kernel::Conv2dSplit | Kernel::Conv2dGemm => wide_conv_steps(step)
                    .into_iter()
                    .filter(|s| s.kernel == by)
                    .collect(),
                _ => vec![step],
            },
        )
    }

    /// Lowers one convolution as `variant` and runs the steps `pick` makes
    /// of it.
    #[allow(clippy::too_many_arguments)]
    fn conv2d_steps(
        &self,
        input: &[f32],
        batch: u32,
        shape: MapShape,
        (weight, bias): (&[f32], &[f32]),
        (out_channels, kernel, padding): (usize, usize, usize),
        (relu, pool): (bool, bool),
        variant: KernelVariant,
        pick: impl FnOnce(PlannedStep) -> Vec<PlannedStep>,
    ) -> Result<Vec<f32>> {
        let conv = Conv2d {
            name: "conv".into(),
            in_channels: shape.channels,
            out_channels,
            kernel,
            padding,
        };
        let out = conv
            .output_shape(shape)
            .map_err(crate::error::Error::InvalidArgument)?;
        let max_pool = MaxPool { size: 2, stride: 2 };
        let out_len = if pool {
            max_pool.output_shape(out).len()
        } else {
            out.len()
        };
        let mut tensors = Vec::new();
        let step = Self::lowering(&mut tensors, Precision::F32, variant).conv2d(
            &conv,
            shape,
            weight,
            bias,
            None,
            relu,
            pool.then_some(&max_pool),
            variant,
            (Loc::Input, Loc::Ping),
        );
        let steps = pick(step);
        let host = HostBuffers::new(batch, input, batch as usize * out_len);
        Ok(floats(self.run(&steps, &tensors, host, false)?.output))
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
        let bn = BatchNorm {
            name: "bn".into(),
            channels: shape.channels,
        };
        let mut tensors = Vec::new();
        let step = Self::lowering(&mut tensors, Precision::F32, KernelVariant::Tiled).batch_norm(
            &bn,
            shape,
            scale,
            shift,
            relu,
            Loc::Input,
        );
        let host = HostBuffers::new(batch, data, 0);
        Ok(floats(self.run(&[step], &tensors, host, false)?.output))
    }

    /// One recurrent layer over `batch` sequences of `steps` × `input_size`
    /// values, one [`RecurrentWeights`] per direction (forward, then
    /// reverse). Returns `[batch][stride]` with `stride` =
    /// [`recurrent_out_stride`]`(hidden · directions)`; the padding starts as
    /// 7.0 so a test sees that the kernel zeroes it.
    #[allow(clippy::too_many_arguments)]
    pub fn recurrent(
        &self,
        input: &[f32],
        batch: u32,
        steps: usize,
        input_size: usize,
        cell: RecurrentCell,
        hidden: usize,
        directions: &[RecurrentWeights<'_>],
    ) -> Result<Vec<f32>> {
        let layer = Recurrent {
            name: "rnn".into(),
            cell,
            input_size,
            hidden,
            bidirectional: directions.len() == 2,
        };
        let weights: Vec<[&[f32]; 4]> = directions
            .iter()
            .map(|w| [w.w_ih, w.w_hh, w.b_ih, w.b_hh])
            .collect();
        let mut tensors = Vec::new();
        let planned = Self::lowering(&mut tensors, Precision::F32, KernelVariant::Tiled)
            .recurrent(&layer, steps, &weights, (Loc::Input, Loc::Ping))?;
        let stride = recurrent_out_stride(hidden * directions.len());
        let mut host = HostBuffers::new(batch, input, 0);
        host.output = vec![7.0; batch as usize * stride];
        Ok(floats(self.run(&planned, &tensors, host, false)?.output))
    }

    /// One max pool over `[batch][channels][h][w]`.
    pub fn max_pool(
        &self,
        input: &[f32],
        batch: u32,
        shape: MapShape,
        size: usize,
        stride: usize,
    ) -> Result<Vec<f32>> {
        let pool = MaxPool { size, stride };
        let mut tensors = Vec::new();
        let step = Self::lowering(&mut tensors, Precision::F32, KernelVariant::Tiled).max_pool(
            "pool",
            &pool,
            shape,
            (Loc::Input, Loc::Ping),
        );
        let out = pool.output_shape(shape).len();
        let host = HostBuffers::new(batch, input, batch as usize * out);
        Ok(floats(self.run(&[step], &tensors, host, false)?.output))
    }

    /// Routes windows by P(upper) (`p_upper[b]`) between two leaves with
    /// the same dispatch plan.
    pub fn route(&self, p_upper: &[f32], plan: &[DispatchSize]) -> Result<Routed> {
        let routed = self.route_leaves(p_upper, 1, &[plan.to_vec(), plan.to_vec()])?;
        let [upper, lower]: [Vec<u32>; 2] = routed.lists.try_into().expect("two leaves");
        Ok(Routed {
            upper,
            lower,
            dispatch_args: routed.dispatch_args,
        })
    }

    /// Routes windows by the root's output `root` (`root_classes` values
    /// per window: 1 for a sigmoid root's P(group 0), which routes between
    /// two leaves; else a softmax root's probabilities, one leaf per class)
    /// into the leaves' lists, and writes the indirect arguments of each
    /// leaf's own dispatch plan (`plans[leaf]`).
    pub fn route_leaves(
        &self,
        root: &[f32],
        root_classes: usize,
        plans: &[Vec<DispatchSize>],
    ) -> Result<RoutedLeaves> {
        let n = root.len() / root_classes;
        let stride = (root_classes.div_ceil(4) * 4).max(RESULT_STRIDE as usize);
        let mut results = vec![0.0f32; n.max(1) * stride];
        for (b, values) in root.chunks_exact(root_classes).enumerate() {
            results[b * stride..][..root_classes].copy_from_slice(values);
        }
        let tensors = vec![dispatch_plan_table(plans)];
        let plan_len: usize = plans.iter().map(Vec::len).sum();
        let leaves = plans.len();
        let params = RoutingParams::new(
            stride as u32,
            n as u32,
            plan_len as u32,
            leaves as u32,
            if root_classes == 1 {
                0
            } else {
                root_classes as u32
            },
        );
        let step = route_step(params, Binding::Tensor(0));
        let mut host = HostBuffers::new(n as u32, &[0.0], 0);
        host.results = results;
        host.indices = vec![u32::MAX; leaves.max(1) * n.max(1)];
        host.dispatch_arg_bytes = (plan_len * 12).max(16) as u64;
        let read = self.run(&[step], &tensors, host, true)?;
        let counts: Vec<u32> = read.batch_info[1..=leaves].to_vec();
        Ok(RoutedLeaves {
            lists: counts
                .iter()
                .enumerate()
                .map(|(leaf, &count)| read.indices[leaf * n..][..count as usize].to_vec())
                .collect(),
            counts,
            dispatch_args: read
                .output
                .chunks_exact(3)
                .take(plan_len)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
        })
    }

    /// The ceiling FMA loop, `iterations` per invocation over `invocations`
    /// invocations: a kernel whose running time is chosen by the caller (the
    /// wait-timeout tests give it more time than the timeout allows). Not a
    /// model layer, so bound by hand.
    pub fn fma_loop(&self, invocations: u32, iterations: u32) -> Result<Vec<f32>> {
        self.ctx.checked("fma_loop", || {
            let d = &self.ctx.device;
            let out = scratch_buffer(
                d,
                "output",
                invocations as u64 * 16,
                wgpu::BufferUsages::empty(),
            );
            let params = uniform_buffer(
                d,
                "fma",
                &super::ceiling::CeilingParams {
                    n: iterations,
                    _pad: [0; 3],
                },
            );
            let step = Step {
                kernel: Kernel::FmaLoop,
                bind_group: self.pipelines.bind(d, Kernel::FmaLoop, &[&params, &out]),
                size: DispatchSize::Elementwise { per_window: 1 },
                label: "fma_loop".into(),
                cost: Default::default(),
                batches: ALL_BATCHES,
            };
            let mut encoder = d.create_command_encoder(&Default::default());
            {
                let mut pass = encoder.begin_compute_pass(&Default::default());
                step.dispatch(&self.pipelines, &mut pass, invocations);
            }
            Ok(floats(self.submit_and_read(encoder, &out)?))
        })
    }
}

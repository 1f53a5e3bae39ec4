//! Building: a [`Plan`] becomes device buffers (the prepared tensors
//! uploaded once, the batch buffers preallocated for `max_batch` windows),
//! and every planned step a bind group over them. No policy is decided here:
//! what runs, on which buffers, comes from the plan.

use crate::core::window::WINDOW_VALUES;

use super::pipelines::{scratch_buffer, storage_buffer, uniform_bytes, Pipelines};
use super::plan::{Binding, Cost, Loc, Plan, PlannedStep};
use super::shaders::Kernel;

/// One kernel launch, ready to record.
pub struct Step {
    pub kernel: Kernel,
    pub bind_group: wgpu::BindGroup,
    pub size: super::params::DispatchSize,
    /// What it computes, e.g. `root.conv1`, for timings and errors.
    pub label: String,
    pub cost: Cost,
    /// The host-side batch sizes it runs for.
    pub batches: std::ops::RangeInclusive<u32>,
}

impl Step {
    /// Records the step with a workgroup count computed on the host.
    pub fn dispatch(&self, pipelines: &Pipelines, pass: &mut wgpu::ComputePass<'_>, windows: u32) {
        let (x, y, z) = self.size.workgroups(windows);
        pass.set_pipeline(pipelines.pipeline(self.kernel));
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(x, y, z);
    }

    /// Records the step with its workgroup count read from `args` at `offset`
    /// (written on the GPU by the routing kernel).
    pub fn dispatch_indirect(
        &self,
        pipelines: &Pipelines,
        pass: &mut wgpu::ComputePass<'_>,
        args: &wgpu::Buffer,
        offset: u64,
    ) {
        pass.set_pipeline(pipelines.pipeline(self.kernel));
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups_indirect(args, offset);
    }
}

/// Binds one planned step: its parameter block is uploaded, every other
/// binding is looked up with `resolve`. Returns the step and the parameter
/// buffer (kept alive with the bind group).
pub fn bind_step<'b>(
    device: &wgpu::Device,
    pipelines: &Pipelines,
    planned: &PlannedStep,
    resolve: &dyn Fn(Binding) -> &'b wgpu::Buffer,
) -> (Step, wgpu::Buffer) {
    let params = uniform_bytes(device, &planned.label, &planned.params);
    let buffers: Vec<&wgpu::Buffer> = planned
        .bindings
        .iter()
        .map(|b| match b {
            Binding::Params => &params,
            other => resolve(*other),
        })
        .collect();
    let bind_group = pipelines.bind(device, planned.kernel, &buffers);
    drop(buffers);
    (
        Step {
            kernel: planned.kernel,
            bind_group,
            size: planned.size,
            label: planned.label.clone(),
            cost: planned.cost,
            batches: planned.batches.clone(),
        },
        params,
    )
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

/// The buffers of one batch, preallocated for `max_batch` windows.
pub struct BatchBuffers {
    pub input: wgpu::Buffer,
    pub ping: wgpu::Buffer,
    pub pong: wgpu::Buffer,
    pub batch_info: wgpu::Buffer,
    pub indices: wgpu::Buffer,
    pub results: wgpu::Buffer,
    /// The results' read-back copies, two so that one chunk's results are
    /// mapped and read while the next chunk runs.
    pub staging: [wgpu::Buffer; 2],
    pub dispatch_args: wgpu::Buffer,
    /// The split-K GEMV's partial sums (see [`Plan::partial_floats`]).
    pub partials: wgpu::Buffer,
}

impl BatchBuffers {
    pub fn new(device: &wgpu::Device, plan: &Plan) -> Self {
        let b = plan.max_batch as u64;
        let usage = wgpu::BufferUsages::empty();
        let per_window = plan.activation_floats;
        let result_bytes = b * plan.results.stride as u64 * 4;
        BatchBuffers {
            input: scratch_buffer(device, "input windows", b * WINDOW_VALUES as u64 * 4, usage),
            ping: scratch_buffer(device, "activations ping", b * per_window * 4, usage),
            pong: scratch_buffer(device, "activations pong", b * per_window * 4, usage),
            batch_info: scratch_buffer(device, "batch info", plan.batch_info_words() * 4, usage),
            indices: scratch_buffer(
                device,
                "leaf window lists",
                plan.list_count() * b * 4,
                usage,
            ),
            results: scratch_buffer(device, "results", result_bytes, usage),
            staging: ["results read-back 0", "results read-back 1"].map(|label| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size: result_bytes,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            }),
            dispatch_args: scratch_buffer(
                device,
                "dispatch args",
                (plan.dispatch_slots * 12).max(16),
                wgpu::BufferUsages::INDIRECT,
            ),
            partials: scratch_buffer(device, "partial sums", plan.partial_floats * 4, usage),
        }
    }

    /// The buffer of a batch binding; `None` for params and tensors.
    pub fn get(&self, binding: Binding) -> Option<&wgpu::Buffer> {
        Some(match binding {
            Binding::Activation(Loc::Input) => &self.input,
            Binding::Activation(Loc::Ping) => &self.ping,
            Binding::Activation(Loc::Pong) => &self.pong,
            Binding::BatchInfo => &self.batch_info,
            Binding::Indices => &self.indices,
            Binding::Results => &self.results,
            Binding::DispatchArgs => &self.dispatch_args,
            Binding::Partials => &self.partials,
            Binding::Params | Binding::Tensor(_) => return None,
        })
    }

    pub fn bytes(&self) -> u64 {
        [
            &self.input,
            &self.ping,
            &self.pong,
            &self.batch_info,
            &self.indices,
            &self.results,
            &self.staging[0],
            &self.staging[1],
            &self.dispatch_args,
            &self.partials,
        ]
        .iter()
        .map(|b| b.size())
        .sum()
    }
}

/// A plan on a device.
pub struct Built {
    pub batch: BatchBuffers,
    pub root: Vec<Step>,
    pub route: Option<Step>,
    pub leaves: Vec<Vec<Step>>,
    pub memory: MemoryUse,
    /// The prepared tensors and parameter blocks, to keep with the bind groups.
    pub model: Vec<wgpu::Buffer>,
}

/// Uploads the plan's tensors, allocates its batch buffers and binds every step.
pub fn build(device: &wgpu::Device, pipelines: &Pipelines, plan: &Plan) -> Built {
    let batch = BatchBuffers::new(device, plan);
    let tensors: Vec<wgpu::Buffer> = plan
        .tensors
        .iter()
        .map(|t| storage_buffer(device, &t.label, &t.words))
        .collect();
    let resolve = |b: Binding| match b {
        Binding::Tensor(i) => &tensors[i],
        other => batch.get(other).expect("params are bound by bind_step"),
    };
    let mut params = Vec::new();
    let mut bind_all = |steps: &[PlannedStep]| -> Vec<Step> {
        steps
            .iter()
            .map(|s| {
                let (step, p) = bind_step(device, pipelines, s, &resolve);
                params.push(p);
                step
            })
            .collect()
    };
    let root = bind_all(&plan.root);
    let route = plan
        .route
        .as_ref()
        .map(|s| bind_all(std::slice::from_ref(s)).remove(0));
    let leaves = plan.leaves.iter().map(|l| bind_all(l)).collect();
    let memory = MemoryUse {
        model_bytes: plan.model_bytes(),
        batch_bytes: batch.bytes(),
        bytes_per_window: plan.bytes_per_window(),
    };
    let mut model = tensors;
    model.extend(params);
    Built {
        batch,
        root,
        route,
        leaves,
        memory,
        model,
    }
}

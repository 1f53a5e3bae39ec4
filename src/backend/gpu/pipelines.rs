//! Compute pipelines for every kernel, and the two things done with them:
//! binding buffers and recording a dispatch.

use std::collections::HashMap;

use wgpu::util::DeviceExt;

use super::params::{DispatchSize, PlanEntry, Precision};
use super::shaders::{Kernel, ShaderFile};

pub struct Pipelines {
    pipelines: HashMap<Kernel, wgpu::ComputePipeline>,
}

impl Pipelines {
    /// Compiles every kernel, with the dense kernels in each of `dense`
    /// precisions only (an adapter lacking what one precision needs can still
    /// run the others), and the subgroup kernel only where `subgroups`.
    pub fn new(device: &wgpu::Device, dense: &[Precision], subgroups: bool) -> Self {
        let wanted = |f: &ShaderFile| match f {
            ShaderFile::Dense(p) => dense.contains(p),
            ShaderFile::DenseSubgroup(p) => subgroups && dense.contains(p),
            ShaderFile::Conv2dSubgroup => subgroups,
            _ => true,
        };
        let modules: HashMap<ShaderFile, wgpu::ShaderModule> = ShaderFile::ALL
            .iter()
            .filter(|f| wanted(f))
            .map(|f| {
                let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(f.file_name()),
                    source: wgpu::ShaderSource::Wgsl(f.source().into()),
                });
                (*f, module)
            })
            .collect();
        let pipelines = Kernel::ALL
            .iter()
            .filter(|k| wanted(&k.file()))
            .map(|k| {
                let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(k.entry_point()),
                    layout: None,
                    module: &modules[&k.file()],
                    entry_point: Some(k.entry_point()),
                    compilation_options: Default::default(),
                    cache: None,
                });
                (*k, pipeline)
            })
            .collect();
        Pipelines { pipelines }
    }

    /// A bind group with `buffers` at the kernel's bindings, in order.
    pub fn bind(
        &self,
        device: &wgpu::Device,
        kernel: Kernel,
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        let bindings = kernel.bindings();
        assert_eq!(
            bindings.len(),
            buffers.len(),
            "{kernel:?} takes {} buffers",
            bindings.len()
        );
        let entries: Vec<wgpu::BindGroupEntry> = bindings
            .iter()
            .zip(buffers)
            .map(|(binding, buffer)| wgpu::BindGroupEntry {
                binding: *binding,
                resource: buffer.as_entire_binding(),
            })
            .collect();
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(kernel.entry_point()),
            layout: &self.pipelines[&kernel].get_bind_group_layout(0),
            entries: &entries,
        })
    }

    pub fn pipeline(&self, kernel: Kernel) -> &wgpu::ComputePipeline {
        &self.pipelines[&kernel]
    }
}

/// What one window costs a kernel, for stating its speed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cost {
    /// Floating-point operations per window (an FMA counts 2).
    pub flops_per_window: u64,
    /// Weight bytes the kernel reads, once per dispatch at best.
    pub weight_bytes: u64,
}

/// One recorded kernel launch.
pub struct Step {
    pub kernel: Kernel,
    pub bind_group: wgpu::BindGroup,
    pub size: DispatchSize,
    /// What it computes, e.g. `root.conv1`, for timings and errors.
    pub label: String,
    pub cost: Cost,
    /// The host-side batch sizes it runs for: a layer can have one step for
    /// small batches and another for large ones.
    pub batches: std::ops::RangeInclusive<u32>,
}

/// Every batch size.
pub const ALL_BATCHES: std::ops::RangeInclusive<u32> = 0..=u32::MAX;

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

    pub fn plan_entry(&self) -> PlanEntry {
        self.size.plan_entry()
    }
}

/// A read-only storage buffer holding `data`.
pub fn storage_buffer<T: bytemuck::Pod>(
    device: &wgpu::Device,
    label: &str,
    data: &[T],
) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::cast_slice(data),
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC,
    })
}

/// A uniform buffer holding one parameter block.
pub fn uniform_buffer<T: bytemuck::Pod>(
    device: &wgpu::Device,
    label: &str,
    params: &T,
) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::bytes_of(params),
        usage: wgpu::BufferUsages::UNIFORM,
    })
}

/// A zeroed read-write storage buffer of `bytes` bytes.
pub fn scratch_buffer(
    device: &wgpu::Device,
    label: &str,
    bytes: u64,
    extra: wgpu::BufferUsages,
) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16),
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC
            | extra,
        mapped_at_creation: false,
    })
}

/// A dense layer's weight buffers in `precision`: the weights (binding 3)
/// and, for int8, the per-row scales (binding 6).
pub fn dense_weight_buffers(
    device: &wgpu::Device,
    label: &str,
    weight: &[f32],
    in_features: usize,
    precision: super::params::Precision,
) -> Vec<wgpu::Buffer> {
    use super::params::{pack_f16, quantize_int8_rows, Precision};
    match precision {
        Precision::F32 => vec![storage_buffer(device, label, weight)],
        Precision::F16 => vec![storage_buffer(device, label, &pack_f16(weight))],
        Precision::Int8 => {
            let (packed, row_max) = quantize_int8_rows(weight, in_features);
            vec![
                storage_buffer(device, label, &packed),
                storage_buffer(device, label, &row_max),
            ]
        }
    }
}

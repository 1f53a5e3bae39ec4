//! Compute pipelines for every kernel, binding buffers to them, and the
//! buffer kinds the engine allocates.

use std::collections::HashMap;

use wgpu::util::DeviceExt;

use super::params::Precision;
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
        let modules: HashMap<ShaderFile, wgpu::ShaderModule> = ShaderFile::all()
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
    uniform_bytes(device, label, bytemuck::bytes_of(params))
}

/// A uniform buffer holding one parameter block's bytes.
pub fn uniform_bytes(device: &wgpu::Device, label: &str, bytes: &[u8]) -> wgpu::Buffer {
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytes,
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

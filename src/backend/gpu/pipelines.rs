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
    /// Compiles `kernels` (each once, in their files' modules); with
    /// `native_f16`, f16 dense weights are read as WGSL `f16` (the device
    /// must have `SHADER_F16`). Compiling only what a plan runs keeps engine
    /// builds short where compiling is slow (lavapipe's LLVM).
    pub fn new(device: &wgpu::Device, kernels: &[Kernel], native_f16: bool) -> Self {
        let mut modules: HashMap<ShaderFile, wgpu::ShaderModule> = HashMap::new();
        let mut pipelines = HashMap::new();
        for kernel in kernels {
            if pipelines.contains_key(kernel) {
                continue;
            }
            let file = kernel.file();
            let module = modules.entry(file).or_insert_with(|| {
                device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(&file.file_name()),
                    source: wgpu::ShaderSource::Wgsl(file.source_with(native_f16).into()),
                })
            });
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(kernel.entry_point()),
                layout: None,
                module,
                entry_point: Some(kernel.entry_point()),
                compilation_options: Default::default(),
                cache: None,
            });
            pipelines.insert(*kernel, pipeline);
        }
        Pipelines { pipelines }
    }

    /// Every kernel an adapter can compile: the dense kernels in each of
    /// `dense` precisions, the subgroup kernels only where `subgroups`.
    pub fn available(dense: &[Precision], subgroups: bool) -> Vec<Kernel> {
        Kernel::ALL
            .into_iter()
            .filter(|k| {
                let file = k.file();
                let precision_ok = match file {
                    ShaderFile::Dense(p)
                    | ShaderFile::DenseSubgroup(p)
                    | ShaderFile::DenseGemv(p)
                    | ShaderFile::DenseGemvSubgroup(p)
                    | ShaderFile::DenseGemm(p) => dense.contains(&p),
                    _ => true,
                };
                precision_ok && (subgroups || !file.needs_subgroups())
            })
            .collect()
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

//! The wgpu backend: hand-written WGSL kernels (`shaders/`) for every layer,
//! root → leaf routing on the GPU, one submission per batch.

pub mod ceiling;
mod context;
mod engine;
pub mod ops;
pub mod params;
mod pipelines;
pub use pipelines::Cost;
pub mod shaders;
mod timing;

pub use context::{
    list_adapters, AdapterRequest, AdapterSummary, GpuContext, DEFAULT_WAIT_TIMEOUT,
};
pub use engine::{fold_batch_norm, GpuBackend, KernelTime, MemoryUse, DEFAULT_MAX_BATCH};

//! Device-side timing with timestamp queries: one query pair per compute pass.

use crate::error::{Error, Result};

use super::context::GpuContext;

/// Begin/end timestamps for up to `passes` compute passes.
pub struct PassTimer {
    query_set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    passes: u32,
}

impl PassTimer {
    /// `None` when the device has no timestamp queries.
    pub fn new(ctx: &GpuContext, passes: u32) -> Option<Self> {
        if !ctx.timestamps || passes == 0 {
            return None;
        }
        let count = 2 * passes;
        let query_set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("pass timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamp resolve"),
            size: count as u64 * wgpu::QUERY_SIZE as u64,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        Some(PassTimer {
            query_set,
            resolve,
            passes,
        })
    }

    /// The timestamp writes for pass `i`.
    pub fn writes(&self, i: u32) -> wgpu::ComputePassTimestampWrites<'_> {
        assert!(i < self.passes, "pass {i} beyond the {} timed", self.passes);
        wgpu::ComputePassTimestampWrites {
            query_set: &self.query_set,
            beginning_of_pass_write_index: Some(2 * i),
            end_of_pass_write_index: Some(2 * i + 1),
        }
    }

    pub fn resolve(&self, encoder: &mut wgpu::CommandEncoder) {
        encoder.resolve_query_set(&self.query_set, 0..2 * self.passes, &self.resolve, 0);
    }

    /// Milliseconds of each pass, after the submission that resolved them.
    pub fn read_ms(&self, ctx: &GpuContext) -> Result<Vec<f64>> {
        let bytes = ctx.read_back(&self.resolve, self.resolve.size())?;
        let ticks: &[u64] =
            bytemuck::try_cast_slice(&bytes).map_err(|e| Error::Gpu(format!("timestamps: {e}")))?;
        let period_ns = ctx.queue.get_timestamp_period() as f64;
        Ok(ticks
            .chunks_exact(2)
            .map(|p| p[1].saturating_sub(p[0]) as f64 * period_ns / 1e6)
            .collect())
    }
}

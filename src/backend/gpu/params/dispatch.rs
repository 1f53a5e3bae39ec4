//! Dispatch sizes: the kernels' tiles and how many workgroups a step
//! launches for a window count, on the host and (as [`PlanEntry`]s) in the
//! routing kernel.

use super::super::shaders::WORKGROUP;
use super::blocks::PlanEntry;
use super::variant::KernelVariant;

/// Windows per dense workgroup (WGSL `TILE` in dense.wgsl).
pub const DENSE_TILE: u32 = 8;
/// Output rows per dense workgroup (WGSL `ROWS` in dense.wgsl).
pub const DENSE_ROWS: u32 = 4;
/// Lanes per subgroup the `Subgroup8` kernels are written for (WGSL
/// `SUBGROUP_LANES`).
pub const SUBGROUP_LANES: u32 = 8;
/// Output rows per subgroup of dense_subgroup.wgsl (WGSL `BLOCK_ROWS`).
pub const DENSE_SUBGROUP_BLOCK_ROWS: u32 = 16;
/// Output rows per workgroup of dense_subgroup.wgsl: one block per subgroup.
pub const DENSE_SUBGROUP_ROWS: u32 = WORKGROUP / SUBGROUP_LANES * DENSE_SUBGROUP_BLOCK_ROWS;
/// Windows per workgroup of dense_subgroup.wgsl (WGSL `BLOCK_WINDOWS`).
pub const DENSE_SUBGROUP_TILE: u32 = 16;
/// Rows per GEMV workgroup (WGSL `GEMV_ROWS`).
pub const GEMV_ROWS: u32 = 4;
/// Windows per GEMV workgroup (WGSL `GEMV_WINDOWS`).
pub const GEMV_WINDOWS: u32 = 4;
/// Output tile of dense_gemm.wgsl, windows and rows (WGSL `GEMM_TILE`).
pub const DENSE_GEMM_TILE: u32 = 64;
/// Position groups per conv2d_gemm.wgsl tile (WGSL `GEMM_GROUPS`).
pub const CONV_GEMM_GROUPS: u32 = 16;
/// Channel quads per conv2d_gemm.wgsl tile (WGSL `GEMM_QUADS`).
pub const CONV_GEMM_QUADS: u32 = 16;

/// Output channels per conv invocation (WGSL `CO_BLOCK` in conv2d.wgsl).
pub const CONV_CO_BLOCK: u32 = 16;
/// Consecutive output positions per conv invocation (WGSL `POS_BLOCK`).
pub const CONV_POS_BLOCK: u32 = 4;

/// Conv invocations per window: one per block of [`CONV_POS_BLOCK`] output
/// positions and [`CONV_CO_BLOCK`] output channels. The subgroup kernel pads
/// each channel block's position groups to whole 8-lane subgroups (WGSL
/// `conv_site`'s `group_multiple`).
pub fn conv_invocations_per_window(
    out_channels: usize,
    position_groups: usize,
    variant: KernelVariant,
) -> u32 {
    let group_multiple = match variant {
        KernelVariant::Subgroup8 => 8,
        _ => 1,
    };
    let blocks = out_channels.div_ceil(CONV_CO_BLOCK as usize);
    (blocks * position_groups.next_multiple_of(group_multiple)) as u32
}

/// Position groups per channel block of a conv's output: [`CONV_POS_BLOCK`]
/// consecutive positions each, or with a fused 2×2 pool one pool cell
/// (its 4 positions) each.
pub fn conv_position_groups(
    out_height: usize,
    out_width: usize,
    pooled: Option<(usize, usize)>,
) -> usize {
    match pooled {
        Some((h, w)) => h * w,
        None => (out_height * out_width).div_ceil(CONV_POS_BLOCK as usize),
    }
}

/// Largest workgroup count per dispatch dimension WebGPU guarantees.
pub const MAX_WORKGROUPS: u32 = 65_535;

/// The workgroup count of a dispatch, as a function of its window count.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DispatchSize {
    /// One invocation per value, `per_window` values per window.
    Elementwise {
        /// Values per window.
        per_window: u32,
    },
    /// Dense layer: one workgroup per block of output rows and tile of windows.
    Dense {
        /// Output rows of the layer.
        rows: u32,
    },
    /// The same for dense_subgroup.wgsl's larger blocks.
    DenseSubgroup {
        /// Output rows of the layer.
        rows: u32,
    },
    /// dense_gemv.wgsl: row blocks × (input slices · window tiles).
    DenseGemv {
        /// Output rows of the layer.
        rows: u32,
        /// Input slices.
        splits: u32,
    },
    /// dense_gemm.wgsl: 64-row × 64-window tiles.
    DenseGemm {
        /// Output rows of the layer.
        rows: u32,
    },
    /// conv2d_gemm.wgsl: tiles of 16 position groups × channel tiles,
    /// numbered linearly over (x, y).
    ConvGemm {
        /// Position groups per window.
        groups: u32,
        /// Tiles of 64 channels.
        channel_tiles: u32,
    },
    /// A single workgroup (routing).
    Single,
    /// One workgroup per window (the recurrent kernel).
    WorkgroupPerWindow,
}

impl DispatchSize {
    /// Workgroups (x, y, z) for `windows` windows; y > 1 only when x would
    /// exceed the per-dimension limit.
    pub fn workgroups(&self, windows: u32) -> (u32, u32, u32) {
        match *self {
            DispatchSize::Elementwise { per_window } => {
                let n = (windows as u64 * per_window as u64).div_ceil(WORKGROUP as u64);
                let y = n.div_ceil(MAX_WORKGROUPS as u64);
                (n.min(MAX_WORKGROUPS as u64) as u32, y.max(1) as u32, 1)
            }
            DispatchSize::Dense { rows } => (
                rows.div_ceil(DENSE_ROWS),
                windows.div_ceil(DENSE_TILE).max(1),
                1,
            ),
            DispatchSize::DenseSubgroup { rows } => (
                rows.div_ceil(DENSE_SUBGROUP_ROWS),
                windows.div_ceil(DENSE_SUBGROUP_TILE).max(1),
                1,
            ),
            DispatchSize::DenseGemv { rows, splits } => (
                rows.div_ceil(GEMV_ROWS),
                windows.div_ceil(GEMV_WINDOWS).max(1) * splits,
                1,
            ),
            DispatchSize::DenseGemm { rows } => (
                rows.div_ceil(DENSE_GEMM_TILE),
                windows.div_ceil(DENSE_GEMM_TILE).max(1),
                1,
            ),
            DispatchSize::ConvGemm {
                groups,
                channel_tiles,
            } => {
                let n = (windows as u64 * groups as u64).div_ceil(CONV_GEMM_GROUPS as u64)
                    * channel_tiles as u64;
                let y = n.div_ceil(MAX_WORKGROUPS as u64);
                (n.min(MAX_WORKGROUPS as u64) as u32, y.max(1) as u32, 1)
            }
            DispatchSize::Single => (1, 1, 1),
            DispatchSize::WorkgroupPerWindow => DispatchSize::Elementwise {
                per_window: WORKGROUP,
            }
            .workgroups(windows),
        }
    }

    /// The same rule for the routing kernel to apply on the GPU, for a
    /// kernel of `leaf`.
    pub fn plan_entry(&self, leaf: u32) -> PlanEntry {
        match *self {
            DispatchSize::Elementwise { per_window } => PlanEntry {
                mode: 0,
                per_window,
                divisor: WORKGROUP,
                fixed_x: 0,
                leaf,
            },
            DispatchSize::Dense { rows } => PlanEntry {
                mode: 1,
                per_window: 1,
                divisor: DENSE_TILE,
                fixed_x: rows.div_ceil(DENSE_ROWS),
                leaf,
            },
            DispatchSize::DenseSubgroup { rows } => PlanEntry {
                mode: 1,
                per_window: 1,
                divisor: DENSE_SUBGROUP_TILE,
                fixed_x: rows.div_ceil(DENSE_SUBGROUP_ROWS),
                leaf,
            },
            DispatchSize::DenseGemv { rows, splits } => PlanEntry {
                mode: 1,
                per_window: splits,
                divisor: GEMV_WINDOWS,
                fixed_x: rows.div_ceil(GEMV_ROWS),
                leaf,
            },
            DispatchSize::DenseGemm { rows } => PlanEntry {
                mode: 1,
                per_window: 1,
                divisor: DENSE_GEMM_TILE,
                fixed_x: rows.div_ceil(DENSE_GEMM_TILE),
                leaf,
            },
            DispatchSize::ConvGemm {
                groups,
                channel_tiles,
            } => PlanEntry {
                mode: 3,
                per_window: groups,
                divisor: CONV_GEMM_GROUPS,
                fixed_x: channel_tiles,
                leaf,
            },
            DispatchSize::WorkgroupPerWindow => DispatchSize::Elementwise {
                per_window: WORKGROUP,
            }
            .plan_entry(leaf),
            DispatchSize::Single => PlanEntry {
                mode: 2,
                per_window: 0,
                divisor: 1,
                fixed_x: 1,
                leaf,
            },
        }
    }
}

/// Reorders PyTorch's conv weight (laid out for the conv kernels' tile) `[out][in][k][k]` to the kernel's
/// `[in][k][k][out']`, `out'` padded with zeros to a multiple of
/// [`CONV_CO_BLOCK`].
pub fn conv_weight_out_last(
    weight: &[f32],
    out_channels: usize,
    in_channels: usize,
    kernel: usize,
) -> Vec<f32> {
    let padded = out_channels.div_ceil(CONV_CO_BLOCK as usize) * CONV_CO_BLOCK as usize;
    let taps = in_channels * kernel * kernel;
    let mut out = vec![0.0f32; taps * padded];
    for co in 0..out_channels {
        for tap in 0..taps {
            out[tap * padded + co] = weight[co * taps + tap];
        }
    }
    out
}

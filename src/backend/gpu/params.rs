//! Uniform parameter blocks, laid out exactly as the WGSL structs (all u32 or
//! f32, padded to 16 bytes).

use bytemuck::{Pod, Zeroable};

use super::shaders::ShaderFile;

pub use crate::backend::lowering::Precision;

/// Which variant of the dense and convolution kernels the engine runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum KernelVariant {
    /// dense.wgsl (4 rows × 8 windows per workgroup, the 64 invocations
    /// splitting the inputs and reducing in workgroup memory) and conv2d.wgsl.
    /// Runs anywhere.
    #[default]
    Tiled,
    /// dense_subgroup.wgsl and conv2d_subgroup.wgsl: each lane loads a
    /// different value and shares it with `subgroupBroadcast`. Needs wgpu's
    /// `SUBGROUP` feature and subgroups of exactly 8 lanes (lavapipe on
    /// AVX2), where loads, made lane by lane, set the speed. Dense layers of
    /// fewer than 16 rows, and every dense layer in batches under
    /// [`DENSE_SUBGROUP_MIN_BATCH`], keep the tiled kernel.
    Subgroup8,
    /// Kernels shaped to fill a large GPU, by batch size (every dense layer
    /// of at least 16 rows, every convolution):
    /// - up to [`WIDE_SMALL_MAX_BATCH`] windows: dense_gemv.wgsl (a GEMV
    ///   over row blocks × input slices, fc1 in ≥ 1 024 workgroups, then
    ///   dense_reduce) and conv2d_split.wgsl (4 channels × 4 positions per
    ///   invocation, the taps split over up to 16 invocations, ≥ 256
    ///   workgroups at batch 1);
    /// - from [`WIDE_GEMM_MIN_BATCH`]: dense_gemm.wgsl and conv2d_gemm.wgsl,
    ///   GEMMs with 64 × 64 workgroup-memory tiles;
    /// - in between, the tiled kernels.
    ///
    /// Runs anywhere; the GEMV's reduction goes through workgroup memory.
    Wide,
    /// `Wide` with the GEMV's reduction by `subgroupAdd`, at any subgroup
    /// width: needs wgpu's `SUBGROUP` feature.
    WideSubgroup,
}

impl KernelVariant {
    /// The variant's name on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            KernelVariant::Tiled => "tiled",
            KernelVariant::Subgroup8 => "subgroup8",
            KernelVariant::Wide => "wide",
            KernelVariant::WideSubgroup => "wide-subgroup",
        }
    }

    /// Every variant, in the order a measured pick tries them.
    pub const ALL: [KernelVariant; 4] = [
        KernelVariant::Tiled,
        KernelVariant::Subgroup8,
        KernelVariant::Wide,
        KernelVariant::WideSubgroup,
    ];

    /// The variant named `name` ([`KernelVariant::as_str`]).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|v| v.as_str() == name)
    }

    /// Whether the variant runs the split-K and GEMM kernels.
    pub fn is_wide(&self) -> bool {
        matches!(self, KernelVariant::Wide | KernelVariant::WideSubgroup)
    }

    /// The faster variant this adapter can run: `Subgroup8` where subgroups
    /// are 8 lanes, which on the adapters we know means a CPU rasterizer.
    pub fn preferred(subgroup_size: Option<u32>) -> Self {
        if subgroup_size == Some(8) {
            KernelVariant::Subgroup8
        } else {
            KernelVariant::Tiled
        }
    }
}

/// Packs f32 weights as f16 pairs, low half first (WGSL `unpack2x16float`).
pub fn pack_f16(weights: &[f32]) -> Vec<u32> {
    weights
        .chunks(2)
        .map(|pair| {
            let lo = half::f16::from_f32(pair[0]).to_bits() as u32;
            let hi = pair
                .get(1)
                .map_or(0, |v| half::f16::from_f32(*v).to_bits() as u32);
            lo | (hi << 16)
        })
        .collect()
}

/// Quantizes `[rows][cols]` weights to int8 per row (see
/// [`crate::backend::lowering::quantize_row_int8`]), four per u32, lowest byte
/// first (WGSL `unpack4x8snorm`). Returns the packed values and each row's
/// max |w| (the dequantization scale).
pub fn quantize_int8_rows(weights: &[f32], cols: usize) -> (Vec<u32>, Vec<f32>) {
    let mut packed = Vec::with_capacity(weights.len() / 4 + 1);
    let mut row_max = Vec::with_capacity(weights.len() / cols.max(1));
    let mut bytes = vec![0i8; cols];
    for row in weights.chunks_exact(cols) {
        row_max.push(crate::backend::lowering::quantize_row_int8(row, &mut bytes));
        for quad in bytes.chunks(4) {
            let mut word = 0u32;
            for (k, q) in quad.iter().enumerate() {
                word |= (*q as u8 as u32) << (8 * k);
            }
            packed.push(word);
        }
    }
    (packed, row_max)
}

/// The weights the int8 kernel effectively uses (for exact host-side checks).
pub fn dequantize_int8_rows(packed: &[u32], row_max: &[f32], cols: usize) -> Vec<f32> {
    let words_per_row = cols.div_ceil(4);
    let mut out = Vec::with_capacity(row_max.len() * cols);
    for (r, max) in row_max.iter().enumerate() {
        for c in 0..cols {
            let byte = (packed[r * words_per_row + c / 4] >> (8 * (c % 4))) as u8 as i8;
            out.push((byte as f32 / 127.0).max(-1.0) * max);
        }
    }
    out
}

/// Marks "no index list" / "no leaf slot" (WGSL `NONE`).
pub const NONE: u32 = u32::MAX;

/// Floats per window in the results buffer (WGSL `result_stride`):
/// probabilities from slot 0, logits from [`LOGIT_OFFSET`].
pub const RESULT_STRIDE: u32 = 16;
/// How far after its probabilities a head writes its logits (WGSL
/// `LOGIT_OFFSET` in activation.wgsl).
pub const LOGIT_OFFSET: u32 = 8;
/// Where a two-stage result records which leaf ran.
pub const LEAF_SLOT: u32 = 5;

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The conv2d kernels' parameter block (`Conv2dParams` in conv2d.wgsl).
pub struct Conv2dParams {
    /// Input channels.
    pub in_channels: u32,
    /// Input height (samples).
    pub height: u32,
    /// Input width.
    pub width: u32,
    /// Output channels.
    pub out_channels: u32,
    /// Kernel size (square).
    pub kernel: u32,
    /// Zero padding on each side.
    pub padding: u32,
    /// Output height.
    pub out_height: u32,
    /// Output width.
    pub out_width: u32,
    /// Which slot of the batch-size uniform holds this stage's batch.
    pub batch_slot: u32,
    /// Offset of the routed window list (leaf stages), in entries.
    pub gather_offset: u32,
    /// 1: ReLU on the output (after the folded batch norm).
    pub relu: u32,
    /// 1: a 2×2 / 2 max pool in the store (the output is the pooled map).
    pub pool: u32,
    /// Pooled map height (with `pool`).
    pub pooled_height: u32,
    /// Pooled map width (with `pool`).
    pub pooled_width: u32,
    /// Pool padding before the first row (TensorFlow 'same': 0 for 2×2 / 2).
    pub pool_pad_top: u32,
    /// Pool padding before the first column.
    pub pool_pad_left: u32,
    /// conv2d_split.wgsl: invocations adding slices of one site's sum (a
    /// power of two ≤ [`CONV_MAX_K_SLICES`]; 1 for the other kernels).
    pub k_slices: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The batch-norm kernel's parameter block.
pub struct BatchNormParams {
    /// Channels.
    pub channels: u32,
    /// Values per channel plane.
    pub plane: u32,
    /// Which slot of the batch-size uniform holds this stage's batch.
    pub batch_slot: u32,
    /// 1 when a ReLU follows (fused into the store).
    pub relu: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The max-pool kernel's parameter block.
pub struct MaxPoolParams {
    /// Channels.
    pub channels: u32,
    /// Input height.
    pub height: u32,
    /// Input width.
    pub width: u32,
    /// Output height.
    pub out_height: u32,
    /// Output width.
    pub out_width: u32,
    /// Pool size.
    pub size: u32,
    /// Pool stride.
    pub stride: u32,
    /// Padding above (SAME pooling).
    pub pad_top: u32,
    /// Padding on the left.
    pub pad_left: u32,
    /// Which slot of the batch-size uniform holds this stage's batch.
    pub batch_slot: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The recurrent kernel's parameter block.
pub struct RecurrentParams {
    /// Time steps (window samples).
    pub steps: u32,
    /// Values per step.
    pub input_size: u32,
    /// Hidden units.
    pub hidden: u32,
    /// 0: LSTM, 1: GRU.
    pub cell: u32,
    /// 1 for the backward direction.
    pub reverse: u32,
    /// Values per window in the output.
    pub out_stride: u32,
    /// Where this direction's state goes in a window's output.
    pub out_offset: u32,
    /// 1 to zero the output's tail (padding for the dense tiles).
    pub zero_tail: u32,
    /// Which slot of the batch-size uniform holds this stage's batch.
    pub batch_slot: u32,
    /// Offset of the routed window list (leaf stages), in entries.
    pub gather_offset: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 2],
}

impl RecurrentParams {
    /// The parameters of one direction (`reverse`) of a recurrent layer
    /// with `directions` directions: each writes its `hidden` values at its
    /// offset of a padded row, and the last one zeroes the padding.
    #[allow(clippy::too_many_arguments)]
    pub fn direction(
        steps: usize,
        input_size: usize,
        cell: crate::core::model::RecurrentCell,
        hidden: usize,
        directions: usize,
        reverse: bool,
        batch_slot: u32,
        gather_offset: u32,
    ) -> Self {
        let index = reverse as usize;
        RecurrentParams {
            steps: steps as u32,
            input_size: input_size as u32,
            hidden: hidden as u32,
            cell: match cell {
                crate::core::model::RecurrentCell::Lstm => 0,
                crate::core::model::RecurrentCell::Gru => 1,
            },
            reverse: reverse as u32,
            out_stride: recurrent_out_stride(hidden * directions) as u32,
            out_offset: (index * hidden) as u32,
            zero_tail: (index + 1 == directions) as u32,
            batch_slot,
            gather_offset,
            _pad: [0; 2],
        }
    }
}

/// Largest hidden size the recurrent kernel holds in workgroup memory
/// (WGSL `MAX_HIDDEN` in recurrent.wgsl).
pub const RECURRENT_MAX_HIDDEN: usize = 64;

/// Floats per row a recurrent layer writes: its outputs padded to whole
/// vec4s, as the dense kernel reads them.
pub fn recurrent_out_stride(features: usize) -> usize {
    features.div_ceil(4) * 4
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The dense kernels' parameter block.
pub struct DenseParams {
    /// Inputs per row.
    pub in_features: u32,
    /// Outputs per row.
    pub out_features: u32,
    /// Which slot of the batch-size uniform holds this stage's batch.
    pub batch_slot: u32,
    /// 1 when a ReLU follows (fused into the store).
    pub relu: u32,
    /// dense_gemv.wgsl: the input slices the partial sums are split into
    /// (1 for the other kernels).
    pub splits: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The activation and head kernels' parameter block.
pub struct ActivationParams {
    /// Values per window.
    pub per_window: u32,
    /// Which slot of the batch-size uniform holds this stage's batch.
    pub batch_slot: u32,
    /// Offset of the routed window list, for scattering into the results.
    pub scatter_offset: u32,
    /// Where the head's values go in a window's result.
    pub result_offset: u32,
    /// Which slot holds the leaf's window count (leaf heads).
    pub leaf_slot: u32,
    /// The leaf's number, written into the result.
    pub leaf_id: u32,
    /// Values per window in the result buffer.
    pub result_stride: u32,
    /// Padding to 16 bytes.
    pub _pad: u32,
}

impl ActivationParams {
    /// In-place ReLU over `per_window` values per window: no scatter, no results.
    pub fn relu(per_window: u32, batch_slot: u32) -> Self {
        ActivationParams {
            per_window,
            batch_slot,
            scatter_offset: NONE,
            result_offset: 0,
            leaf_slot: NONE,
            leaf_id: 0,
            result_stride: RESULT_STRIDE,
            _pad: 0,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The routing kernel's parameter block.
pub struct RoutingParams {
    /// Values per window in the result buffer.
    pub result_stride: u32,
    /// Where the lower leaf's list starts.
    pub lower_offset: u32,
    /// Windows in the batch.
    pub plan_len: u32,
    /// P(upper) at or above which a window goes to the upper leaf.
    pub threshold: f32,
}

/// How one leaf kernel's workgroup count follows from its window count (WGSL `PlanEntry`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Pod, Zeroable)]
pub struct PlanEntry {
    /// How the workgroup count is derived from the batch (see the kernel).
    pub mode: u32,
    /// Values per window.
    pub per_window: u32,
    /// What the count is divided by (the workgroup's size).
    pub divisor: u32,
    /// A fixed count in x, when not derived.
    pub fixed_x: u32,
}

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

/// Reorders PyTorch's conv weight `[out][in][k][k]` to the kernel's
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

/// Threads per workgroup of the elementwise kernels (WGSL `WORKGROUP`).
pub const WORKGROUP: u32 = 64;
/// Threads of the routing kernel's single workgroup (routing.wgsl).
pub const ROUTE_WORKGROUP: u32 = 256;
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
/// Host-side batch size from which the engine runs `KernelVariant::Subgroup8`;
/// below it the tiled kernel, which at batch 1 streams the weights faster
/// (measured on lavapipe, BENCHMARKS.md).
pub const DENSE_SUBGROUP_MIN_BATCH: u32 = 8;
/// Host-side batch sizes up to which the `Wide` variants run the split-K
/// kernels (dense_gemv.wgsl, conv2d_split.wgsl; WGSL `GEMV_WINDOWS` windows
/// per GEMV workgroup).
pub const WIDE_SMALL_MAX_BATCH: u32 = 4;
/// Dense layers with fewer rows keep the tiled kernel in the `Wide` variants.
pub const WIDE_MIN_ROWS: u32 = 16;
/// Host-side batch size from which the `Wide` variants run the GEMM kernels.
pub const WIDE_GEMM_MIN_BATCH: u32 = 32;
/// Rows per GEMV workgroup (WGSL `GEMV_ROWS`).
pub const GEMV_ROWS: u32 = 4;
/// Windows per GEMV workgroup (WGSL `GEMV_WINDOWS`).
pub const GEMV_WINDOWS: u32 = 4;
/// Workgroups a GEMV aims for at batch 1 (split-K until reached).
pub const GEMV_TARGET_WORKGROUPS: u32 = 1024;
/// Most input slices of a GEMV.
pub const GEMV_MAX_SPLITS: u32 = 64;
/// Output tile of dense_gemm.wgsl, windows and rows (WGSL `GEMM_TILE`).
pub const DENSE_GEMM_TILE: u32 = 64;
/// Invocations per workgroup of the GEMM kernels.
pub const GEMM_WORKGROUP: u32 = 256;
/// Position groups per conv2d_gemm.wgsl tile (WGSL `GEMM_GROUPS`).
pub const CONV_GEMM_GROUPS: u32 = 16;
/// Channel quads per conv2d_gemm.wgsl tile (WGSL `GEMM_QUADS`).
pub const CONV_GEMM_QUADS: u32 = 16;
/// Most invocations sharing a conv2d_split.wgsl site.
pub const CONV_MAX_K_SLICES: u32 = 16;
/// Workgroups conv2d_split.wgsl aims for at batch 1.
pub const CONV_SPLIT_TARGET_WORKGROUPS: u32 = 256;

/// The input slices of a GEMV over `rows` × `in_features`: enough for
/// [`GEMV_TARGET_WORKGROUPS`] at batch 1, each slice at least one vec4 per
/// invocation, at most [`GEMV_MAX_SPLITS`]. 1 means: not worth splitting.
pub fn gemv_splits(rows: usize, in_features: usize) -> u32 {
    let blocks = (rows as u32).div_ceil(GEMV_ROWS);
    let wanted = GEMV_TARGET_WORKGROUPS.div_ceil(blocks.max(1));
    let most = (in_features as u32 / 4 / WORKGROUP).max(1);
    wanted.min(most).clamp(1, GEMV_MAX_SPLITS)
}

/// Invocations sharing one conv2d_split.wgsl site: the smallest power of two
/// giving [`CONV_SPLIT_TARGET_WORKGROUPS`] at batch 1, no more than the
/// layer's (input channel, kernel row) pairs nor [`CONV_MAX_K_SLICES`].
pub fn conv_k_slices(sites_per_window: usize, kernel_rows: usize) -> u32 {
    let mut slices = 1u32;
    while (sites_per_window as u64 * slices as u64).div_ceil(WORKGROUP as u64)
        < CONV_SPLIT_TARGET_WORKGROUPS as u64
        && slices * 2 <= CONV_MAX_K_SLICES
        && (slices * 2) as usize <= kernel_rows
    {
        slices *= 2;
    }
    slices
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

    /// The same rule for the routing kernel to apply on the GPU.
    pub fn plan_entry(&self) -> PlanEntry {
        match *self {
            DispatchSize::Elementwise { per_window } => PlanEntry {
                mode: 0,
                per_window,
                divisor: WORKGROUP,
                fixed_x: 0,
            },
            DispatchSize::Dense { rows } => PlanEntry {
                mode: 1,
                per_window: 1,
                divisor: DENSE_TILE,
                fixed_x: rows.div_ceil(DENSE_ROWS),
            },
            DispatchSize::DenseSubgroup { rows } => PlanEntry {
                mode: 1,
                per_window: 1,
                divisor: DENSE_SUBGROUP_TILE,
                fixed_x: rows.div_ceil(DENSE_SUBGROUP_ROWS),
            },
            DispatchSize::DenseGemv { rows, splits } => PlanEntry {
                mode: 1,
                per_window: splits,
                divisor: GEMV_WINDOWS,
                fixed_x: rows.div_ceil(GEMV_ROWS),
            },
            DispatchSize::DenseGemm { rows } => PlanEntry {
                mode: 1,
                per_window: 1,
                divisor: DENSE_GEMM_TILE,
                fixed_x: rows.div_ceil(DENSE_GEMM_TILE),
            },
            DispatchSize::ConvGemm {
                groups,
                channel_tiles,
            } => PlanEntry {
                mode: 3,
                per_window: groups,
                divisor: CONV_GEMM_GROUPS,
                fixed_x: channel_tiles,
            },
            DispatchSize::WorkgroupPerWindow => DispatchSize::Elementwise {
                per_window: WORKGROUP,
            }
            .plan_entry(),
            DispatchSize::Single => PlanEntry {
                mode: 2,
                per_window: 0,
                divisor: 1,
                fixed_x: 1,
            },
        }
    }
}

/// A constant both sides use, with the shader file that declares it.
pub struct SharedConstant {
    /// Its name in the WGSL.
    pub wgsl: &'static str,
    /// The WGSL file the constant appears in.
    pub file: ShaderFile,
    /// Its value.
    pub value: u32,
}

const fn shared(wgsl: &'static str, file: ShaderFile, value: u32) -> SharedConstant {
    SharedConstant { wgsl, file, value }
}

/// Every constant the host and the kernels must agree on; `tests/shaders.rs`
/// reads each file through naga and compares the values.
pub const SHARED_CONSTANTS: [SharedConstant; 20] = [
    // common.wgsl is prepended to every file.
    shared("WORKGROUP", ShaderFile::BatchNorm, WORKGROUP),
    shared("NONE", ShaderFile::BatchNorm, NONE),
    shared("CO_BLOCK", ShaderFile::Conv2d, CONV_CO_BLOCK),
    shared("POS_BLOCK", ShaderFile::Conv2d, CONV_POS_BLOCK),
    shared("CO_BLOCK", ShaderFile::Conv2dSubgroup, CONV_CO_BLOCK),
    shared("SUBGROUP_LANES", ShaderFile::Conv2dSubgroup, SUBGROUP_LANES),
    shared("TILE", ShaderFile::Dense(Precision::F32), DENSE_TILE),
    shared("ROWS", ShaderFile::Dense(Precision::F32), DENSE_ROWS),
    shared(
        "SUBGROUP_LANES",
        ShaderFile::DenseSubgroup(Precision::F32),
        SUBGROUP_LANES,
    ),
    shared(
        "BLOCK_ROWS",
        ShaderFile::DenseSubgroup(Precision::F32),
        DENSE_SUBGROUP_BLOCK_ROWS,
    ),
    shared(
        "BLOCK_WINDOWS",
        ShaderFile::DenseSubgroup(Precision::F32),
        DENSE_SUBGROUP_TILE,
    ),
    shared(
        "MAX_HIDDEN",
        ShaderFile::Recurrent,
        RECURRENT_MAX_HIDDEN as u32,
    ),
    shared("LOGIT_OFFSET", ShaderFile::Activation, LOGIT_OFFSET),
    shared("MAX_X", ShaderFile::Routing, MAX_WORKGROUPS),
    shared("ROUTE_WG", ShaderFile::Routing, ROUTE_WORKGROUP),
    shared(
        "GEMV_ROWS",
        ShaderFile::DenseGemv(Precision::F32),
        GEMV_ROWS,
    ),
    shared(
        "GEMV_WINDOWS",
        ShaderFile::DenseGemv(Precision::F32),
        GEMV_WINDOWS,
    ),
    shared(
        "GEMM_TILE",
        ShaderFile::DenseGemm(Precision::F32),
        DENSE_GEMM_TILE,
    ),
    shared("GEMM_GROUPS", ShaderFile::Conv2dGemm, CONV_GEMM_GROUPS),
    shared("GEMM_QUADS", ShaderFile::Conv2dGemm, CONV_GEMM_QUADS),
];

/// A `#[repr(C)]` parameter block and its WGSL twin: the struct's name,
/// size and each named member's offset, as Rust lays them out.
pub struct UniformLayout {
    /// The WGSL struct's name.
    pub name: &'static str,
    /// The WGSL file that declares it.
    pub file: ShaderFile,
    /// Its size in bytes, as the Rust mirror has it.
    pub size: usize,
    /// Its members and their offsets, in bytes.
    pub members: Vec<(&'static str, usize)>,
}

macro_rules! uniform_layout {
    ($ty:ty, $name:literal in $file:expr; $($field:ident),+ $(,)?) => {
        UniformLayout {
            name: $name,
            file: $file,
            size: std::mem::size_of::<$ty>(),
            members: vec![$((stringify!($field), std::mem::offset_of!($ty, $field))),+],
        }
    };
}

/// Every parameter block the host uploads, for comparison with the WGSL
/// structs (`tests/shaders.rs`; padding members are compared by size only).
pub fn uniform_layouts() -> Vec<UniformLayout> {
    let dense = ShaderFile::Dense(Precision::F32);
    vec![
        uniform_layout!(Conv2dParams, "Conv2dParams" in ShaderFile::Conv2d;
            in_channels, height, width, out_channels, kernel, padding, out_height,
            out_width, batch_slot, gather_offset, relu, pool, pooled_height, pooled_width,
            pool_pad_top, pool_pad_left, k_slices),
        uniform_layout!(BatchNormParams, "BatchNormParams" in ShaderFile::BatchNorm;
            channels, plane, batch_slot, relu),
        uniform_layout!(MaxPoolParams, "MaxPoolParams" in ShaderFile::MaxPool;
            channels, height, width, out_height, out_width, size, stride, pad_top,
            pad_left, batch_slot),
        uniform_layout!(RecurrentParams, "RecurrentParams" in ShaderFile::Recurrent;
            steps, input_size, hidden, cell, reverse, out_stride, out_offset, zero_tail,
            batch_slot, gather_offset),
        uniform_layout!(DenseParams, "DenseParams" in dense;
            in_features, out_features, batch_slot, relu, splits),
        uniform_layout!(ActivationParams, "ActivationParams" in ShaderFile::Activation;
            per_window, batch_slot, scatter_offset, result_offset, leaf_slot, leaf_id,
            result_stride),
        uniform_layout!(RoutingParams, "RoutingParams" in ShaderFile::Routing;
            result_stride, lower_offset, plan_len, threshold),
        uniform_layout!(PlanEntry, "PlanEntry" in ShaderFile::Routing;
            mode, per_window, divisor, fixed_x),
        uniform_layout!(super::ceiling::CeilingParams, "CeilingParams" in ShaderFile::Ceiling; n),
    ]
}

//! The uniform parameter blocks, laid out exactly as the WGSL structs (all
//! u32 or f32, padded to 16 bytes), the result-buffer layout they refer
//! to, and the conv weight layout the kernels read.

use bytemuck::{Pod, Zeroable};

/// Marks "no index list" / "no leaf slot" (WGSL `NONE`).
pub const NONE: u32 = u32::MAX;

/// Floats per window in the results buffer of the paper's 2 × 4 model and
/// of an 8-region single-stage model (see [`ResultLayout`]): probabilities
/// from slot 0, logits from [`LOGIT_OFFSET`].
pub const RESULT_STRIDE: u32 = 16;
/// How far after its probabilities a head writes its logits in those
/// models' results ([`ResultLayout::logit_offset`]).
pub const LOGIT_OFFSET: u32 = 8;
/// Where the 2 × 4 model's result records which leaf ran
/// ([`ResultLayout::leaf_slot`]).
pub const LEAF_SLOT: u32 = 5;
/// Most leaves the routing kernel lists windows for (WGSL `MAX_LEAVES` in
/// routing.wgsl): a layout's most groups.
pub const MAX_LEAVES: u32 = crate::core::layout::MAX_GROUPS as u32;

/// Where each value of a window's row in the results buffer lies, from the
/// model's output shape: the root's probabilities from slot 0, then the
/// leaf's (the largest leaf's class count of slots), then which leaf ran;
/// the logits in the same order from `logit_offset`, a multiple of 4 past
/// all of them. For the 2 × 4 model that is [`RESULT_STRIDE`],
/// [`LOGIT_OFFSET`] and [`LEAF_SLOT`]:
/// `[p_upper, p_leaf_1..4, leaf, 0, 0, logit_upper, logit_leaf_1..4, 0, 0, 0]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResultLayout {
    /// Floats per window.
    pub stride: u32,
    /// Where the logits start.
    pub logit_offset: u32,
    /// Where the leaf's probabilities start (after the root's).
    pub leaf_offset: u32,
    /// Where the leaf that ran is recorded; [`NONE`] for single-stage models.
    pub leaf_slot: u32,
}

impl ResultLayout {
    /// The layout for a model whose root writes `root_values` values per
    /// window and whose largest leaf `leaf_values` (0: single-stage).
    pub fn new(root_values: usize, leaf_values: usize) -> Self {
        let two_stage = leaf_values > 0;
        let probabilities = root_values + leaf_values;
        let logit_offset = (probabilities + two_stage as usize).div_ceil(4) * 4;
        ResultLayout {
            stride: 2 * logit_offset as u32,
            logit_offset: logit_offset as u32,
            leaf_offset: root_values as u32,
            leaf_slot: if two_stage {
                probabilities as u32
            } else {
                NONE
            },
        }
    }
}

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
    /// power of two ≤ [`CONV_MAX_K_SLICES`](super::CONV_MAX_K_SLICES); 1
    /// for the other kernels).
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
    /// How far after its probabilities the head writes its logits.
    pub logit_offset: u32,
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
            logit_offset: LOGIT_OFFSET,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The routing kernel's parameter block.
pub struct RoutingParams {
    /// Values per window in the result buffer.
    pub result_stride: u32,
    /// Entries between one leaf's window list and the next's.
    pub list_stride: u32,
    /// Entries in the dispatch plan: every leaf's kernels, leaf 0's first.
    pub plan_len: u32,
    /// A sigmoid root: P(group 0) at or above which a window goes to leaf 0.
    pub threshold: f32,
    /// Leaves (window lists), at most [`MAX_LEAVES`].
    pub leaves: u32,
    /// 0 for a sigmoid root; else a softmax root's classes, routed by
    /// argmax (the first on ties).
    pub root_classes: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 2],
}

/// How one leaf kernel's workgroup count follows from its leaf's window
/// count (WGSL `PlanEntry`).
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
    /// The leaf whose window count sizes the kernel.
    pub leaf: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
/// The ceiling kernels' parameter block.
pub struct CeilingParams {
    /// Elements (vec4s) per invocation's loop.
    pub n: u32,
    /// Padding to 16 bytes.
    pub _pad: [u32; 3],
}

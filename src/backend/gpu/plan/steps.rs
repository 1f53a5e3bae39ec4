//! The plan's vocabulary: kernel steps, their bindings and buffers, and the
//! tensors prepared for them; what the lowering writes and `build` binds.

use std::ops::RangeInclusive;

use super::super::params::{DispatchSize, KernelVariant, Precision, ResultLayout, NONE};
use super::super::shaders::Kernel;

/// Which activation buffer a step reads or writes.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Loc {
    /// The batch's input windows.
    Input,
    /// The first of the two activation buffers.
    Ping,
    /// The second of the two activation buffers.
    Pong,
}

impl Loc {
    /// The buffer a layer writes when it reads `self`.
    pub fn next(self) -> Loc {
        match self {
            Loc::Ping => Loc::Pong,
            _ => Loc::Ping,
        }
    }
}

/// What one binding of a step is.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Binding {
    /// The step's own uniform parameter block ([`PlannedStep::params`]).
    Params,
    /// Window counts: the batch's, then each leaf's.
    BatchInfo,
    /// Each leaf's list of the batch windows routed to it.
    Indices,
    /// An activation buffer.
    Activation(Loc),
    /// The results: [`ResultLayout::stride`] floats per window.
    Results,
    /// A prepared tensor, by its index in the plan's (or lowering's) list.
    Tensor(usize),
    /// The leaves' indirect dispatch arguments, written by the routing kernel.
    DispatchArgs,
    /// The split-K GEMV's partial sums, between its two passes.
    Partials,
}

/// A weight or table prepared on the host, uploaded once.
#[derive(Clone, Debug, PartialEq)]
pub struct PreparedTensor {
    /// Where it comes from, e.g. `root.conv1.weight (bn1 folded, [in][k][k][out])`.
    pub label: String,
    /// Little-endian f32 or u32 words, as the kernel reads them.
    pub words: Vec<u32>,
}

impl PreparedTensor {
    pub(super) fn f32(label: String, values: &[f32]) -> Self {
        PreparedTensor {
            label,
            words: values.iter().map(|v| v.to_bits()).collect(),
        }
    }

    pub(super) fn u32(label: String, words: Vec<u32>) -> Self {
        PreparedTensor { label, words }
    }

    /// The words read as f32 (for f32 tensors).
    pub fn as_f32(&self) -> Vec<f32> {
        self.words.iter().map(|w| f32::from_bits(*w)).collect()
    }

    /// Bytes the tensor takes on the device.
    pub fn bytes(&self) -> u64 {
        self.words.len() as u64 * 4
    }
}

/// One kernel launch of a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct PlannedStep {
    /// Which kernel runs.
    pub kernel: Kernel,
    /// What it computes, e.g. `root.conv1`, for timings and errors.
    pub label: String,
    /// The uniform parameter block, as the WGSL struct lays it out.
    pub params: Vec<u8>,
    /// One per binding of the kernel ([`Kernel::bindings`]), in order.
    pub bindings: Vec<Binding>,
    /// How many workgroups, from the batch.
    pub size: DispatchSize,
    /// What the step costs per window (for the profile).
    pub cost: Cost,
    /// The host-side batch sizes it runs for: a layer can have one step for
    /// small batches and another for large ones.
    pub batches: RangeInclusive<u32>,
    /// Where its result lands (what a single-kernel test reads back).
    pub output: Binding,
}

/// What one window costs a kernel, for stating its speed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cost {
    /// Floating-point operations per window (an FMA counts 2).
    pub flops_per_window: u64,
    /// Weight bytes the kernel reads, once per dispatch at best.
    pub weight_bytes: u64,
}

/// Every batch size.
pub const ALL_BATCHES: RangeInclusive<u32> = 0..=u32::MAX;

/// Where a stage's head writes its probabilities (and logits, from
/// `logit_offset` further on) in each window's results.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HeadTarget {
    /// `NONE`, or the offset in `indices` mapping the stage's compact rows
    /// back to batch windows.
    pub scatter_offset: u32,
    /// Where the head writes in each window's result.
    pub result_offset: u32,
    /// `NONE`, or where to record which leaf ran.
    pub leaf_slot: u32,
    /// The leaf's number, for leaf heads.
    pub leaf_id: u32,
    /// Floats per window of the results.
    pub result_stride: u32,
    /// How far after the probabilities the logits go.
    pub logit_offset: u32,
}

impl HeadTarget {
    /// The root of a model whose results are laid out as `results`: rows
    /// are batch windows, results from slot 0.
    pub fn root(results: ResultLayout) -> HeadTarget {
        HeadTarget {
            scatter_offset: NONE,
            result_offset: 0,
            leaf_slot: NONE,
            leaf_id: 0,
            result_stride: results.stride,
            logit_offset: results.logit_offset,
        }
    }
}

/// How to lower a model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LowerOptions {
    /// Windows per submission the plan is sized for.
    pub max_batch: u32,
    /// Storage of the dense weights: int8 applies to each stage's first dense
    /// layer (fc1, 99 % of the bytes), f16 to all.
    pub precision: Precision,
    /// The kernel variant the plan uses.
    pub variant: KernelVariant,
}

//! Lowering: a [`Model`] and its weights become a [`Plan`], the list of
//! kernel steps of one batch with the tensors they read, prepared on the host
//! (batch norm folded into the convs, conv weights permuted, dense weights
//! padded and stored as f32, f16 or int8). Pure data: no device is touched,
//! so the plan is tested without a GPU; `build` turns it into buffers and
//! bind groups.
//!
//! Which layers share a kernel is not decided here: [`lower`] maps each
//! stage's fused steps ([`lower_stage`], the one fusion policy of both
//! optimized backends) to kernel steps (`stage`), then expands them into
//! the kernel variant's steps by batch size (`wide`); the
//! [`StageLowering`] methods (`layers`) plan one step each and are what the
//! single-kernel tests run too. Depends on [`crate::core`],
//! [`crate::backend::lowering`] and the kernel tables (`params`,
//! `shaders`); never on wgpu.

use crate::backend::lowering::{lower_stage, StageTensors};
use crate::backend::OutputShape;
use crate::core::model::{Head, Model, Stage, UPPER_THRESHOLD};
use crate::core::weights::ModelWeights;
use crate::core::window::WINDOW_VALUES;
use crate::error::{Error, Result};

use super::params::*;
use super::shaders::Kernel;

mod layers;
mod stage;
mod steps;
mod wide;

pub use stage::StageLowering;
pub use steps::*;
pub use wide::{wide_conv_steps, wide_dense_steps, wide_dense_steps_any_rows};

/// Every kernel launch of a batch, and the tensors they read.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The root stage's steps, in order.
    pub root: Vec<PlannedStep>,
    /// Present for two-stage models.
    pub route: Option<PlannedStep>,
    /// Each leaf's steps, in the model's order (upper then lower for 2 × 4);
    /// their workgroup counts come from the routing kernel's indirect
    /// arguments, one slot per step, leaf 0's first.
    pub leaves: Vec<Vec<PlannedStep>>,
    /// Where each window's values lie in the results buffer.
    pub results: ResultLayout,
    /// Every tensor the steps read, prepared on the host.
    pub tensors: Vec<PreparedTensor>,
    /// Windows the batch buffers hold.
    pub max_batch: u32,
    /// Floats per window of the ping and pong buffers (the largest activation).
    pub activation_floats: u64,
    /// Indirect argument slots (3 u32 each) the routing kernel writes.
    pub dispatch_slots: u64,
    /// Floats of the split-K GEMV's partial-sum buffer: the largest GEMV's
    /// slices × rows for the most windows it runs on (0 without one).
    pub partial_floats: u64,
}

impl Plan {
    /// Bytes of the prepared tensors and parameter blocks, uploaded once.
    pub fn model_bytes(&self) -> u64 {
        let params: u64 = self.steps().map(|s| s.params.len().max(16) as u64).sum();
        self.tensors.iter().map(PreparedTensor::bytes).sum::<u64>() + params
    }

    /// Every step: root, routing, then each leaf's.
    pub fn steps(&self) -> impl Iterator<Item = &PlannedStep> {
        self.root
            .iter()
            .chain(self.route.iter())
            .chain(self.leaves.iter().flatten())
    }

    /// Bytes per window of the batch buffers: input, ping and pong, one
    /// entry in each leaf's window list (two for a single-stage model,
    /// whose lists go unused), results and their two read-back copies.
    /// (The partial sums, a fixed few windows' worth, are not per window.)
    pub fn bytes_per_window(&self) -> u64 {
        (WINDOW_VALUES as u64
            + 2 * self.activation_floats
            + self.list_count()
            + 3 * self.results.stride as u64)
            * 4
    }

    /// Window lists the `indices` buffer holds, `max_batch` entries each.
    pub fn list_count(&self) -> u64 {
        self.leaves.len().max(2) as u64
    }

    /// Words of the `batch_info` buffer: the batch's window count, then
    /// each leaf's, padded to a multiple of 4 (16 bytes at least).
    pub fn batch_info_words(&self) -> u64 {
        (1 + self.leaves.len() as u64).div_ceil(4).max(1) * 4
    }
}

/// Values a stage's head writes per window (1 for a sigmoid head).
fn head_values(stage: &Stage) -> usize {
    match stage.head() {
        Some(Head::Binary) => 1,
        Some(Head::Classes(n)) => n,
        None => stage.output_len(),
    }
}

/// What the GPU backend writes per window for `model`: the root's values,
/// and the LARGEST leaf's class count (a window whose leaf has fewer
/// classes gets 0.0 in the entries beyond them).
pub fn output_shape(model: &Model) -> OutputShape {
    OutputShape {
        root_values: head_values(&model.root),
        leaves: model.leaves.len(),
        leaf_values: model.leaves.iter().map(head_values).max().unwrap_or(0),
    }
}

/// Each leaf's class count, in the model's order.
pub fn leaf_classes(model: &Model) -> Vec<usize> {
    model.leaves.iter().map(head_values).collect()
}

/// The largest activation any step writes, in floats per window (recurrent
/// rows padded to whole vec4s): after fusion ([`lower_stage`]), a conv with
/// its pool writes the pooled map, never the full-size one.
pub fn activation_floats(model: &Model) -> u64 {
    model
        .stages()
        .filter_map(|stage| lower_stage(stage, Precision::F32).ok())
        .flatten()
        .filter_map(|step| step.output())
        .map(|written| recurrent_out_stride(written.len()) as u64)
        .fold(1, u64::max)
}

/// The batch the buffers can hold for `model` when one storage binding may
/// be `binding_limit` bytes: `wanted`, lowered so every activation buffer
/// fits one binding and stays below 2^31 values (kernel indices are u32);
/// 0 when not even one window fits.
pub fn max_batch_for(model: &Model, wanted: u32, binding_limit: u64) -> u32 {
    let per_window = activation_floats(model);
    let fit = (binding_limit / (per_window * 4)).min((1u64 << 31) / per_window);
    (wanted as u64).min(fit) as u32
}

/// Lowers the model: each stage's fused steps as kernel steps, and the
/// routing between the root and the leaves.
pub fn lower(weights: &ModelWeights, options: LowerOptions) -> Result<Plan> {
    let model = &weights.model;
    model.validate().map_err(Error::InvalidArgument)?;
    if model.leaves.len() > MAX_LEAVES as usize {
        return Err(Error::InvalidArgument(format!(
            "the GPU routing kernel lists windows for at most {MAX_LEAVES} leaves; the model has {}",
            model.leaves.len()
        )));
    }
    let shape = output_shape(model);
    let results = ResultLayout::new(shape.root_values, shape.leaf_values);
    let mut tensors = Vec::new();
    let root = StageLowering::new(&model.root.name, 0, NONE, &mut tensors, options).stage(
        &model.root,
        StageTensors::new(weights, &model.root),
        HeadTarget::root(results),
    )?;
    let mut leaves = Vec::new();
    for (leaf_id, leaf) in model.leaves.iter().enumerate() {
        let list_offset = leaf_id as u32 * options.max_batch;
        let head = HeadTarget {
            scatter_offset: list_offset,
            result_offset: results.leaf_offset,
            leaf_slot: results.leaf_slot,
            leaf_id: leaf_id as u32,
            result_stride: results.stride,
            logit_offset: results.logit_offset,
        };
        leaves.push(
            StageLowering::new(
                &leaf.name,
                1 + leaf_id as u32,
                list_offset,
                &mut tensors,
                options,
            )
            .stage(leaf, StageTensors::new(weights, leaf), head)?,
        );
    }
    let route = (!leaves.is_empty()).then(|| {
        // Each leaf's own kernel sequence (the leaves differ at least in
        // their last layer's size), leaf 0's first.
        let sizes: Vec<Vec<DispatchSize>> = leaves
            .iter()
            .map(|steps| steps.iter().map(|s| s.size).collect())
            .collect();
        tensors.push(dispatch_plan_table(&sizes));
        let root_classes = match model.root.head() {
            Some(Head::Classes(n)) => n as u32,
            _ => 0,
        };
        route_step(
            RoutingParams::new(
                results.stride,
                options.max_batch,
                sizes.iter().map(Vec::len).sum::<usize>() as u32,
                leaves.len() as u32,
                root_classes,
            ),
            Binding::Tensor(tensors.len() - 1),
        )
    });
    let dispatch_slots = leaves.iter().map(Vec::len).sum::<usize>() as u64;
    // A GEMV runs for host batches up to WIDE_SMALL_MAX_BATCH, and a leaf
    // never gets more windows than its batch.
    let gemv_windows = options.max_batch.min(WIDE_SMALL_MAX_BATCH) as u64;
    let partial_floats = root
        .iter()
        .chain(leaves.iter().flatten())
        .filter_map(|s| match s.size {
            DispatchSize::DenseGemv { rows, splits } => Some(rows as u64 * splits as u64),
            _ => None,
        })
        .max()
        .map_or(0, |per_window| per_window * gemv_windows);
    Ok(Plan {
        root,
        route,
        leaves,
        results,
        tensors,
        max_batch: options.max_batch,
        activation_floats: activation_floats(model),
        dispatch_slots,
        partial_floats,
    })
}

/// The routing kernel's table (WGSL `PlanEntry`s): how each leaf step's
/// workgroup count follows from its leaf's window count, leaf 0's steps
/// first. Never empty (a storage binding cannot be).
pub fn dispatch_plan_table(leaves: &[Vec<DispatchSize>]) -> PreparedTensor {
    let mut words: Vec<u32> = leaves
        .iter()
        .enumerate()
        .flat_map(|(leaf, sizes)| sizes.iter().map(move |s| s.plan_entry(leaf as u32)))
        .flat_map(|entry| bytemuck::cast::<PlanEntry, [u32; 5]>(entry))
        .collect();
    if words.is_empty() {
        words.push(0);
    }
    PreparedTensor::u32("leaf dispatch plan".into(), words)
}

impl RoutingParams {
    /// The routing of a model whose results rows are `result_stride`
    /// floats, with `leaves` window lists of `list_stride` entries and a
    /// dispatch plan of `plan_len` entries; `root_classes` 0 for a sigmoid
    /// root (P(group 0) ≥ 0.5 goes to leaf 0), else a softmax root's classes.
    pub fn new(
        result_stride: u32,
        list_stride: u32,
        plan_len: u32,
        leaves: u32,
        root_classes: u32,
    ) -> Self {
        RoutingParams {
            result_stride,
            list_stride,
            plan_len,
            threshold: UPPER_THRESHOLD,
            leaves,
            root_classes,
            _pad: [0; 2],
        }
    }
}

/// The routing kernel: splits the batch by the root's output into the
/// leaves' window lists and writes each leaf step's indirect arguments
/// from the `plan` table.
pub fn route_step(params: RoutingParams, plan: Binding) -> PlannedStep {
    PlannedStep {
        kernel: Kernel::Route,
        label: "routing".into(),
        params: bytemuck::bytes_of(&params).to_vec(),
        bindings: vec![
            Binding::Params,
            Binding::BatchInfo,
            Binding::Indices,
            Binding::Results,
            plan,
            Binding::DispatchArgs,
        ],
        size: DispatchSize::Single,
        cost: Cost::default(),
        batches: ALL_BATCHES,
        output: Binding::DispatchArgs,
    }
}

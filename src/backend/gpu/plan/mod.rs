//! Lowering: a [`Model`] and its weights become a [`Plan`], the list of
//! kernel steps of one batch with the tensors they read, prepared on the host
//! (batch norm folded into the convs, conv weights permuted, dense weights
//! padded and stored as f32, f16 or int8). Pure data: no device is touched,
//! so the plan is tested without a GPU; `build` turns it into buffers and
//! bind groups.
//!
//! [`lower`] is the fusion policy (which layers share a kernel, which kernel
//! variant runs for which batch sizes); the [`StageLowering`] methods lower
//! one layer each and are what the single-kernel tests run too. Depends on
//! [`crate::core`], [`crate::backend::lowering`] and the kernel tables
//! (`params`, `shaders`); never on wgpu.

use std::ops::RangeInclusive;

use crate::backend::lowering::fold_batch_norm;
use crate::core::model::{
    recurrent_tensor_names, BatchNorm, Layer, MaxPool, Model, Shape, Stage, BATCH_NORM_TENSORS,
    UPPER_THRESHOLD,
};
use crate::core::weights::ModelWeights;
use crate::core::window::WINDOW_VALUES;
use crate::error::{Error, Result};

use super::params::*;
use super::shaders::Kernel;

mod layers;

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
    /// [`RESULT_STRIDE`] floats per window.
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
    fn f32(label: String, values: &[f32]) -> Self {
        PreparedTensor {
            label,
            words: values.iter().map(|v| v.to_bits()).collect(),
        }
    }

    fn u32(label: String, words: Vec<u32>) -> Self {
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
/// [`LOGIT_OFFSET`] further on) in each window's results.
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
}

impl HeadTarget {
    /// The root of a model: rows are batch windows, results from slot 0.
    pub const ROOT: HeadTarget = HeadTarget {
        scatter_offset: NONE,
        result_offset: 0,
        leaf_slot: NONE,
        leaf_id: 0,
    };
}

/// Every kernel launch of a batch, and the tensors they read.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The root stage's steps, in order.
    pub root: Vec<PlannedStep>,
    /// Present for two-stage models.
    pub route: Option<PlannedStep>,
    /// Upper then lower leaf; their workgroup counts come from the routing
    /// kernel's indirect arguments, one slot per step.
    pub leaves: Vec<Vec<PlannedStep>>,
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

    /// Bytes per window of the batch buffers: input, ping and pong, two
    /// leaf-list entries, results and their two read-back copies.
    /// (The partial sums, a fixed few windows' worth, are not per window.)
    pub fn bytes_per_window(&self) -> u64 {
        (WINDOW_VALUES as u64 + 2 * self.activation_floats + 2 + 3 * RESULT_STRIDE as u64) * 4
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

/// What runs in a convolution's kernel besides the convolution: the layers
/// right after it that the fusion policy folds in (a batch norm into the
/// weights, a ReLU and a 2×2 / 2 max pool into the store), as
/// `(batch norm, relu, pool, layers folded)`.
pub fn conv_fusion(
    layers: &[Layer],
    conv_at: usize,
) -> (Option<&BatchNorm>, bool, Option<&MaxPool>, usize) {
    let mut next = conv_at + 1;
    let batch_norm = match layers.get(next) {
        Some(Layer::BatchNorm(bn)) => {
            next += 1;
            Some(bn)
        }
        _ => None,
    };
    let relu = matches!(layers.get(next), Some(Layer::Relu));
    next += relu as usize;
    let pool = match layers.get(next) {
        Some(Layer::MaxPool(pool)) if fusable_pool(pool) => {
            next += 1;
            Some(pool)
        }
        _ => None,
    };
    (batch_norm, relu, pool, next - conv_at - 1)
}

/// Whether a max pool can run in the conv kernel's store: 2×2 with stride 2,
/// whose cell is exactly an invocation's 4 positions.
pub fn fusable_pool(pool: &MaxPool) -> bool {
    pool.size == 2 && pool.stride == 2
}

/// The largest activation any step writes, in floats per window (recurrent
/// rows padded to whole vec4s): after fusion, a conv with its pool writes
/// the pooled map, never the full-size one.
pub fn activation_floats(model: &Model) -> u64 {
    let mut largest = 1u64;
    for stage in model.stages() {
        let shapes = stage.shapes().unwrap_or_default();
        let mut i = 0;
        while i < stage.layers.len().min(shapes.len()) {
            let folded = match &stage.layers[i] {
                Layer::Conv2d(_) => conv_fusion(&stage.layers, i).3,
                _ => 0,
            };
            // What the step writes is the shape after its last folded layer.
            let written = shapes[(i + folded).min(shapes.len() - 1)];
            largest = largest.max(recurrent_out_stride(written.len()) as u64);
            i += 1 + folded;
        }
    }
    largest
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

/// Lowers the model: the fusion policy over [`StageLowering`]'s layers.
pub fn lower(weights: &ModelWeights, options: LowerOptions) -> Result<Plan> {
    let model = &weights.model;
    model.validate().map_err(Error::InvalidArgument)?;
    let mut tensors = Vec::new();
    let tensor = |name: &str| weights.tensor(name).data.as_slice();
    let eps = weights.metadata.bn_eps;
    let root = StageLowering::new(&model.root.name, 0, NONE, &mut tensors, options).stage(
        &model.root,
        &tensor,
        eps,
        HeadTarget::ROOT,
    )?;
    let mut leaves = Vec::new();
    for (leaf_id, leaf) in model.leaves.iter().enumerate() {
        let list_offset = leaf_id as u32 * options.max_batch;
        let head = HeadTarget {
            scatter_offset: list_offset,
            result_offset: 1,
            leaf_slot: LEAF_SLOT,
            leaf_id: leaf_id as u32,
        };
        leaves.push(
            StageLowering::new(
                &leaf.name,
                1 + leaf_id as u32,
                list_offset,
                &mut tensors,
                options,
            )
            .stage(leaf, &tensor, eps, head)?,
        );
    }
    let route = leaves.first().map(|steps| {
        // Every leaf has the same kernel sequence; the plan lists it once.
        let sizes: Vec<DispatchSize> = steps.iter().map(|s| s.size).collect();
        tensors.push(dispatch_plan_table(&sizes));
        route_step(
            options.max_batch,
            steps.len() as u32,
            Binding::Tensor(tensors.len() - 1),
        )
    });
    let dispatch_slots = 2 * leaves.first().map_or(0, |l| l.len()) as u64;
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
        tensors,
        max_batch: options.max_batch,
        activation_floats: activation_floats(model),
        dispatch_slots,
        partial_floats,
    })
}

/// The routing kernel's table (WGSL `PlanEntry`s): how each leaf step's
/// workgroup count follows from the leaf's window count. Never empty (a
/// storage binding cannot be).
pub fn dispatch_plan_table(sizes: &[DispatchSize]) -> PreparedTensor {
    let mut words: Vec<u32> = sizes
        .iter()
        .flat_map(|s| bytemuck::cast::<PlanEntry, [u32; 4]>(s.plan_entry()))
        .collect();
    if words.is_empty() {
        words.push(0);
    }
    PreparedTensor::u32("leaf dispatch plan".into(), words)
}

/// The routing kernel: splits the batch by P(upper) into the leaves' window
/// lists (the lower one from `lower_offset`) and writes each leaf step's
/// indirect arguments from the `plan` table of `plan_len` entries.
pub fn route_step(lower_offset: u32, plan_len: u32, plan: Binding) -> PlannedStep {
    let params = RoutingParams {
        result_stride: RESULT_STRIDE,
        lower_offset,
        plan_len,
        threshold: UPPER_THRESHOLD,
    };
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

/// Lowers the layers of one stage, adding the tensors it prepares to a list.
pub struct StageLowering<'a> {
    stage: String,
    batch_slot: u32,
    /// `NONE`, or where in `indices` the stage's windows are listed (a leaf
    /// reads its windows from the batch through that list).
    gather_offset: u32,
    tensors: &'a mut Vec<PreparedTensor>,
    options: LowerOptions,
}

impl<'a> StageLowering<'a> {
    /// A lowering for weights in `precision` with `variant` kernels.
    pub fn new(
        stage: &str,
        batch_slot: u32,
        gather_offset: u32,
        tensors: &'a mut Vec<PreparedTensor>,
        options: LowerOptions,
    ) -> Self {
        StageLowering {
            stage: stage.into(),
            batch_slot,
            gather_offset,
            tensors,
            options,
        }
    }

    fn label(&self, what: &str) -> String {
        format!("{}.{what}", self.stage)
    }

    fn add(&mut self, tensor: PreparedTensor) -> Binding {
        self.tensors.push(tensor);
        Binding::Tensor(self.tensors.len() - 1)
    }

    fn gather(&self, from: Loc) -> u32 {
        if from == Loc::Input {
            self.gather_offset
        } else {
            NONE
        }
    }

    fn step<P: bytemuck::Pod>(
        &self,
        kernel: Kernel,
        label: String,
        params: &P,
        rest: &[Binding],
        size: DispatchSize,
        output: Binding,
    ) -> PlannedStep {
        let mut bindings = vec![Binding::Params];
        bindings.extend_from_slice(rest);
        PlannedStep {
            kernel,
            label,
            params: bytemuck::bytes_of(params).to_vec(),
            bindings,
            size,
            cost: Cost::default(),
            batches: ALL_BATCHES,
            output,
        }
    }

    /// The fusion policy for one stage: batch norm right after a conv is
    /// folded into its weights, a ReLU after either runs in its store, so
    /// does a 2×2 / 2 max pool after a conv (and its ReLU), and a sigmoid or
    /// softmax dense layer is followed by its head.
    fn stage<'t>(
        mut self,
        stage: &Stage,
        tensor: &dyn Fn(&str) -> &'t [f32],
        eps: f64,
        head: HeadTarget,
    ) -> Result<Vec<PlannedStep>> {
        let shapes = stage.shapes().map_err(Error::InvalidArgument)?;
        let t = |layer: &str, name: &str| tensor(&format!("{}.{layer}.{name}", stage.name));
        let mut steps = Vec::new();
        let mut loc = Loc::Input;
        let mut shape = Shape::Map(stage.input);
        // Layers already done by the kernel of an earlier layer.
        let mut skip = 0usize;
        let mut first_dense = true;
        // Row stride of the activation when a recurrent layer wrote padded rows.
        let mut padded_stride: Option<usize> = None;
        for (i, layer) in stage.layers.iter().enumerate() {
            let out_shape = shapes[i];
            let next = |k: usize| stage.layers.get(i + k);
            if skip > 0 {
                skip -= 1;
                shape = out_shape;
                continue;
            }
            if padded_stride.is_some() && !matches!(layer, Layer::Dense(_) | Layer::Dropout { .. })
            {
                return Err(Error::InvalidArgument(format!(
                    "{}: the GPU engine runs a recurrent layer's output only into a dense layer, not {}",
                    stage.name,
                    layer.kind()
                )));
            }
            let map = |s: Shape| match s {
                Shape::Map(m) => m,
                Shape::Vector(_) => unreachable!("validated: the layer takes a map"),
            };
            match layer {
                Layer::Conv2d(conv) => {
                    let (batch_norm, relu, pool, folded_layers) = conv_fusion(&stage.layers, i);
                    let folded = batch_norm.map(|bn| {
                        let [g, b, m, v] = BATCH_NORM_TENSORS.map(|n| t(&bn.name, n));
                        (fold_batch_norm(g, b, m, v, eps), bn.name.as_str())
                    });
                    skip = folded_layers;
                    let out = loc.next();
                    let variant = self.options.variant;
                    let step = self.conv2d(
                        conv,
                        map(shape),
                        t(&conv.name, "weight"),
                        t(&conv.name, "bias"),
                        folded
                            .as_ref()
                            .map(|((s, h), n)| (s.as_slice(), h.as_slice(), *n)),
                        relu,
                        pool,
                        variant,
                        (loc, out),
                    );
                    if variant.is_wide() {
                        steps.extend(wide_conv_steps(step));
                    } else {
                        steps.push(step);
                    }
                    loc = out;
                }
                Layer::BatchNorm(bn) => {
                    let [g, b, m, v] = BATCH_NORM_TENSORS.map(|n| t(&bn.name, n));
                    let (scale, shift) = fold_batch_norm(g, b, m, v, eps);
                    let relu = matches!(next(1), Some(Layer::Relu));
                    skip = relu as usize;
                    steps.push(self.batch_norm(bn, map(shape), &scale, &shift, relu, loc));
                }
                Layer::Relu => {
                    steps.push(self.relu(&format!("relu#{i}"), shape.len() as u32, loc));
                }
                Layer::MaxPool(pool) => {
                    let out = loc.next();
                    steps.push(self.max_pool(&format!("pool#{i}"), pool, map(shape), (loc, out)));
                    loc = out;
                }
                Layer::Dropout { .. } | Layer::Flatten => {}
                Layer::Recurrent(r) => {
                    let directions: Vec<[&[f32]; 4]> = r
                        .directions()
                        .iter()
                        .map(|&reverse| recurrent_tensor_names(reverse).map(|n| t(&r.name, &n)))
                        .collect();
                    let out = loc.next();
                    steps.extend(self.recurrent(r, map(shape).height, &directions, (loc, out))?);
                    padded_stride = Some(recurrent_out_stride(r.output_features()));
                    loc = out;
                }
                Layer::Dense(dense) => {
                    let in_stride = padded_stride.take().unwrap_or(dense.in_features);
                    let precision = match self.options.precision {
                        Precision::Int8 if !first_dense => Precision::F32,
                        p => p,
                    };
                    first_dense = false;
                    let (w, b) = (t(&dense.name, "weight"), t(&dense.name, "bias"));
                    let out = loc.next();
                    let tiled = self.dense(
                        dense,
                        in_stride,
                        w,
                        b,
                        precision,
                        KernelVariant::Tiled,
                        (loc, out),
                    )?;
                    // A 16-row block would mostly idle on the small heads,
                    // and a 16-window tile on small batches.
                    let rows = dense.out_features as u32;
                    let variant = self.options.variant;
                    if variant.is_wide() {
                        steps.extend(wide_dense_steps(tiled, variant, precision, in_stride));
                    } else if variant == KernelVariant::Subgroup8 && rows >= 16 {
                        let mut subgroup = tiled.clone();
                        subgroup.kernel = Kernel::DenseSubgroup(precision);
                        subgroup.size = DispatchSize::DenseSubgroup { rows };
                        subgroup.batches = DENSE_SUBGROUP_MIN_BATCH..=u32::MAX;
                        let mut tiled = tiled;
                        tiled.batches = 0..=DENSE_SUBGROUP_MIN_BATCH - 1;
                        steps.extend([tiled, subgroup]);
                    } else {
                        steps.push(tiled);
                    }
                    loc = out;
                    steps.extend(self.head(dense, head, loc));
                }
            }
            shape = out_shape;
        }
        Ok(steps)
    }
}

/// A convolution's steps under a `Wide` variant, from its tiled step (same
/// tensors and bindings): conv2d_split.wgsl up to [`WIDE_SMALL_MAX_BATCH`]
/// windows, the tiled kernel up to [`WIDE_GEMM_MIN_BATCH`], then
/// conv2d_gemm.wgsl.
pub fn wide_conv_steps(tiled: PlannedStep) -> [PlannedStep; 3] {
    let params: Conv2dParams = bytemuck::pod_read_unaligned(&tiled.params);
    let pooled =
        (params.pool != 0).then_some((params.pooled_height as usize, params.pooled_width as usize));
    let groups = conv_position_groups(
        params.out_height as usize,
        params.out_width as usize,
        pooled,
    ) as u32;
    let quads = params.out_channels.div_ceil(4);
    let k_slices = conv_k_slices(
        (quads * groups) as usize,
        (params.in_channels * params.kernel) as usize,
    );
    let mut split = tiled.clone();
    split.kernel = Kernel::Conv2dSplit;
    split.params = bytemuck::bytes_of(&Conv2dParams { k_slices, ..params }).to_vec();
    split.size = DispatchSize::Elementwise {
        per_window: quads * groups * k_slices,
    };
    split.batches = 0..=WIDE_SMALL_MAX_BATCH;
    let padded_quads = params.out_channels.div_ceil(CONV_CO_BLOCK) * CONV_CO_BLOCK / 4;
    let mut gemm = tiled.clone();
    gemm.kernel = Kernel::Conv2dGemm;
    gemm.size = DispatchSize::ConvGemm {
        groups,
        channel_tiles: padded_quads.div_ceil(CONV_GEMM_QUADS),
    };
    gemm.batches = WIDE_GEMM_MIN_BATCH..=u32::MAX;
    let mut tiled = tiled;
    tiled.batches = WIDE_SMALL_MAX_BATCH + 1..=WIDE_GEMM_MIN_BATCH - 1;
    [split, tiled, gemm]
}

/// A dense layer's steps under a `Wide` variant, from its tiled step (same
/// tensors): up to [`WIDE_SMALL_MAX_BATCH`] windows the split-K GEMV
/// ([`gemv_splits`] slices into [`Binding::Partials`]) and its reduction,
/// unless one slice is all the layer allows; the tiled kernel up to
/// [`WIDE_GEMM_MIN_BATCH`]; then dense_gemm.wgsl. A layer of fewer than
/// [`WIDE_MIN_ROWS`] rows (a head) keeps the tiled kernel throughout: a
/// 4-row GEMV block or a 64-row tile would mostly idle.
pub fn wide_dense_steps(
    tiled: PlannedStep,
    variant: KernelVariant,
    precision: Precision,
    in_features: usize,
) -> Vec<PlannedStep> {
    let params: DenseParams = bytemuck::pod_read_unaligned(&tiled.params);
    if params.out_features < WIDE_MIN_ROWS {
        return vec![tiled];
    }
    wide_dense_steps_any_rows(tiled, variant, precision, in_features)
}

/// [`wide_dense_steps`] whatever the row count (what the single-kernel
/// tests force).
pub fn wide_dense_steps_any_rows(
    tiled: PlannedStep,
    variant: KernelVariant,
    precision: Precision,
    in_features: usize,
) -> Vec<PlannedStep> {
    let params: DenseParams = bytemuck::pod_read_unaligned(&tiled.params);
    let rows = params.out_features;
    let splits = gemv_splits(rows as usize, in_features);
    let mut steps = Vec::new();
    let mut tiled = tiled;
    tiled.batches = 0..=WIDE_GEMM_MIN_BATCH - 1;
    if splits > 1 {
        let small = 0..=WIDE_SMALL_MAX_BATCH;
        let split_params = bytemuck::bytes_of(&DenseParams { splits, ..params }).to_vec();
        let mut gemv = tiled.clone();
        gemv.kernel = variant.gemv_kernel(precision);
        gemv.params = split_params.clone();
        // Binding 5, the output, is the partial sums.
        gemv.bindings[5] = Binding::Partials;
        gemv.output = Binding::Partials;
        gemv.size = DispatchSize::DenseGemv { rows, splits };
        gemv.batches = small.clone();
        let reduce = PlannedStep {
            kernel: Kernel::DenseReduce,
            label: format!("{}.reduce", tiled.label),
            params: split_params,
            bindings: vec![
                Binding::Params,
                Binding::BatchInfo,
                Binding::Partials,
                tiled.output,
            ],
            size: DispatchSize::Elementwise { per_window: rows },
            cost: Cost::default(),
            batches: small,
            output: tiled.output,
        };
        steps.extend([gemv, reduce]);
        tiled.batches = WIDE_SMALL_MAX_BATCH + 1..=WIDE_GEMM_MIN_BATCH - 1;
    }
    let mut gemm = tiled.clone();
    gemm.kernel = Kernel::DenseGemm(precision);
    gemm.size = DispatchSize::DenseGemm { rows };
    gemm.batches = WIDE_GEMM_MIN_BATCH..=u32::MAX;
    steps.extend([tiled, gemm]);
    steps
}

//! The GPU engine's lowering, without a GPU: which steps a model becomes,
//! their parameter blocks and the tensors prepared for them (batch norm
//! folded, conv weights permuted, dense weights padded and quantized).

mod common;

use rlcnn::backend::gpu::params::{
    conv_weight_out_last, Conv2dParams, DenseParams, KernelVariant, Precision,
    DENSE_SUBGROUP_MIN_BATCH, NONE,
};
use rlcnn::backend::gpu::plan::{
    activation_floats, lower, max_batch_for, Binding, Loc, LowerOptions, Plan, PlannedStep,
};
use rlcnn::backend::gpu::shaders::Kernel;
use rlcnn::core::model::Architecture;
use rlcnn::ModelWeights;

fn plan(weights: &ModelWeights, precision: Precision, variant: KernelVariant) -> Plan {
    lower(
        weights,
        LowerOptions {
            max_batch: 16,
            precision,
            variant,
        },
    )
    .unwrap()
}

fn labels(steps: &[PlannedStep]) -> Vec<&str> {
    steps.iter().map(|s| s.label.as_str()).collect()
}

fn tensor<'p>(plan: &'p Plan, step: &PlannedStep, binding: usize) -> &'p [u32] {
    match step.bindings[binding] {
        Binding::Tensor(i) => &plan.tensors[i].words,
        other => panic!("{}: binding {binding} is {other:?}", step.label),
    }
}

#[test]
fn rl_cnn_lowers_to_fused_convolutions_dense_layers_heads_and_routing() {
    let weights = common::random_weights(Architecture::RlCnn, 3);
    let plan = plan(&weights, Precision::F32, KernelVariant::Tiled);
    // Batch norm, ReLU and the 2×2 pool live in the convolutions; dropout
    // and flatten are no steps.
    assert_eq!(
        labels(&plan.root),
        [
            "root.conv1",
            "root.conv2",
            "root.fc1",
            "root.fc2",
            "root.fc3",
            "root.fc3.sigmoid"
        ]
    );
    assert_eq!(labels(&plan.leaves[1])[4], "lower.fc2.softmax");
    assert_eq!(plan.route.as_ref().unwrap().kernel, Kernel::Route);
    assert_eq!(plan.dispatch_slots, 2 * plan.leaves[0].len() as u64);
    // Activations ping-pong from the input.
    assert_eq!(
        plan.root[0].bindings[3..],
        [
            Binding::Activation(Loc::Input),
            Binding::Tensor(0),
            Binding::Tensor(1),
            Binding::Activation(Loc::Ping)
        ]
    );
    // The root reads windows in order; the lower leaf gathers its own from
    // its list, which starts max_batch entries in.
    let conv = |s: &PlannedStep| *bytemuck::from_bytes::<Conv2dParams>(&s.params);
    assert_eq!(conv(&plan.root[0]).gather_offset, NONE);
    assert_eq!(conv(&plan.leaves[1][0]).gather_offset, 16);
    assert_eq!(conv(&plan.root[1]).gather_offset, NONE, "conv2 reads ping");
    assert_eq!(conv(&plan.root[0]).relu, 1);
    // Each conv writes its pooled map: 400×6 → 200×3, 200×3 → 100×2 (the
    // 'same' pool's last column cell holds one position).
    let pooled = |s: &PlannedStep| {
        let c = conv(s);
        (
            c.pool,
            c.pooled_height,
            c.pooled_width,
            c.pool_pad_top,
            c.pool_pad_left,
        )
    };
    assert_eq!(pooled(&plan.root[0]), (1, 200, 3, 0, 0));
    assert_eq!(pooled(&plan.root[1]), (1, 100, 2, 0, 0));
    assert_eq!(pooled(&plan.leaves[0][1]), (1, 100, 2, 0, 0));
    // The parameter blocks and tensors are what the engine uploads.
    let tensor_bytes: u64 = plan.tensors.iter().map(|t| t.bytes()).sum();
    assert!(plan.model_bytes() > tensor_bytes);
    // The largest activation written is conv1's pooled map, a quarter of
    // its full-size output.
    assert_eq!(activation_floats(&weights.model), 64 * 200 * 3);
    assert_eq!(plan.activation_floats, 64 * 200 * 3);
}

#[test]
fn batch_norm_is_folded_into_the_convolution_weights_and_bias() {
    let weights = common::random_weights(Architecture::RlCnn, 4);
    let plan = plan(&weights, Precision::F32, KernelVariant::Tiled);
    let step = &plan.root[0];
    let t = |n: &str| weights.tensor(&format!("root.{n}")).data.clone();
    let (w, b) = (t("conv1.weight"), t("conv1.bias"));
    let (gamma, beta, mean, var) = (
        t("bn1.weight"),
        t("bn1.bias"),
        t("bn1.running_mean"),
        t("bn1.running_var"),
    );
    let eps = weights.metadata.bn_eps;
    let scale: Vec<f64> = (0..64)
        .map(|c| gamma[c] as f64 / (var[c] as f64 + eps).sqrt())
        .collect();
    let folded: Vec<f32> = w
        .iter()
        .enumerate()
        .map(|(i, v)| (*v as f64 * scale[i / 9]) as f32)
        .collect();
    let want_w = conv_weight_out_last(&folded, 64, 1, 3);
    let got_w: Vec<f32> = tensor(&plan, step, 4)
        .iter()
        .map(|x| f32::from_bits(*x))
        .collect();
    let got_b: Vec<f32> = tensor(&plan, step, 5)
        .iter()
        .map(|x| f32::from_bits(*x))
        .collect();
    assert_eq!(got_w.len(), want_w.len());
    for (g, w) in got_w.iter().zip(&want_w) {
        assert!((g - w).abs() <= 1e-6 * (1.0 + w.abs()), "{g} vs {w}");
    }
    for c in 0..64 {
        let want = (b[c] as f64 - mean[c] as f64) * scale[c] + beta[c] as f64;
        assert!((got_b[c] as f64 - want).abs() <= 1e-5 * (1.0 + want.abs()));
    }
}

#[test]
fn subgroup_and_int8_plans_choose_their_kernels_per_layer_and_batch() {
    let weights = common::random_weights(Architecture::RlCnn, 5);
    let plan = plan(&weights, Precision::Int8, KernelVariant::Subgroup8);
    let fc: Vec<&PlannedStep> = plan.root.iter().filter(|s| s.label == "root.fc1").collect();
    // fc1 (1 024 rows): the tiled kernel for small batches, the subgroup one
    // from DENSE_SUBGROUP_MIN_BATCH; int8 weights with their row scales.
    assert_eq!(fc.len(), 2);
    assert_eq!(fc[0].kernel, Kernel::Dense(Precision::Int8));
    assert_eq!(fc[1].kernel, Kernel::DenseSubgroup(Precision::Int8));
    assert_eq!(*fc[0].batches.end(), DENSE_SUBGROUP_MIN_BATCH - 1);
    assert_eq!(*fc[1].batches.start(), DENSE_SUBGROUP_MIN_BATCH);
    assert_eq!(fc[0].bindings.len(), 7, "int8 binds the row scales");
    assert_eq!(tensor(&plan, fc[0], 3).len(), 1024 * 12800 / 4);
    assert_eq!(tensor(&plan, fc[0], 6).len(), 1024);
    // Only the first dense layer is int8; fc3 (1 row) keeps the tiled kernel.
    let kernels = |label: &str| -> Vec<Kernel> {
        plan.root
            .iter()
            .filter(|s| s.label == label)
            .map(|s| s.kernel)
            .collect()
    };
    assert_eq!(
        kernels("root.fc2"),
        [
            Kernel::Dense(Precision::F32),
            Kernel::DenseSubgroup(Precision::F32)
        ]
    );
    assert_eq!(kernels("root.fc3"), [Kernel::Dense(Precision::F32)]);
    assert_eq!(kernels("root.conv1"), [Kernel::Conv2dSubgroup]);
}

#[test]
fn a_recurrent_layer_pads_its_rows_and_the_dense_weights_get_zero_columns() {
    let weights = common::random_weights(Architecture::Gru, 6);
    let plan = plan(&weights, Precision::F32, KernelVariant::Tiled);
    assert_eq!(
        labels(&plan.root),
        ["root.rnn", "root.fc", "root.fc.softmax"]
    );
    assert!(plan.route.is_none() && plan.leaves.is_empty());
    let fc = &plan.root[1];
    let params = *bytemuck::from_bytes::<DenseParams>(&fc.params);
    // 30 hidden units are written as rows of 32 floats.
    assert_eq!((params.in_features, params.out_features), (32, 8));
    let w = tensor(&plan, fc, 3);
    let original = &weights.tensor("root.fc.weight").data;
    for row in 0..8 {
        for col in 0..32 {
            let got = f32::from_bits(w[row * 32 + col]);
            let want = if col < 30 {
                original[row * 30 + col]
            } else {
                0.0
            };
            assert_eq!(got, want, "row {row} col {col}");
        }
    }
    let bi = common::random_weights(Architecture::BiLstm, 7);
    let bi_plan = lower(
        &bi,
        LowerOptions {
            max_batch: 4,
            precision: Precision::F16,
            variant: KernelVariant::Tiled,
        },
    )
    .unwrap();
    assert_eq!(
        labels(&bi_plan.root),
        ["root.rnn", "root.rnn.reverse", "root.fc", "root.fc.softmax"]
    );
    assert_eq!(bi_plan.root[2].kernel, Kernel::Dense(Precision::F16));
}

#[test]
fn the_batch_capacity_follows_the_binding_limit() {
    let model = rlcnn::core::model::Model::new(Architecture::RlCnn);
    // Floats per window of the largest activation: conv1's pooled map.
    let per_window = 64 * 200 * 3 * 4u64;
    assert_eq!(max_batch_for(&model, 256, 300 * per_window), 256);
    assert_eq!(
        max_batch_for(&model, 4096, 128 << 20),
        (128 << 20) / per_window as u32
    );
    assert_eq!(max_batch_for(&model, 256, 10 * per_window), 10);
    assert_eq!(max_batch_for(&model, 256, 10 * per_window + 3), 10);
    assert_eq!(max_batch_for(&model, 256, per_window - 1), 0);
    // Indices are u32: never 2^31 values in one buffer, whatever the limit.
    assert_eq!(
        max_batch_for(&model, u32::MAX, u64::MAX),
        ((1u64 << 31) / (64 * 200 * 3)) as u32
    );
}

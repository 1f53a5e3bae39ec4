//! Each WGSL kernel on its own against the CPU reference, on random inputs,
//! several shapes (odd sizes included) and more than one batch size.

mod common;

use rlcnn::backend::gpu::fold_batch_norm;
use rlcnn::backend::gpu::ops::GpuOps;
use rlcnn::backend::gpu::params::{
    dequantize_int8_rows, quantize_int8_rows, DispatchSize, Precision,
};
use rlcnn::backend::reference::ops;
use rlcnn::core::model::MapShape;

fn gpu_ops() -> GpuOps {
    GpuOps::new(common::gpu()).unwrap()
}

fn shape(channels: usize, height: usize, width: usize) -> MapShape {
    MapShape {
        channels,
        height,
        width,
    }
}

fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|x| *x as f64).collect()
}

#[test]
fn conv2d_matches_cpu() {
    // Both kernel variants. Tap counts odd (1 and 3 channels × 9) and even;
    // planes that fill their last 4-position group or not, and (subgroup
    // kernel) leave padding lanes; output channels in one block, a padded one,
    // or four.
    let cases = [
        (shape(1, 7, 5), 3, 1),
        (shape(3, 9, 4), 5, 3),
        (shape(64, 11, 3), 64, 1),
        (shape(2, 1, 1), 3, 2),
        (shape(5, 13, 3), 20, 3),
        (shape(1, 40, 6), 64, 2),
    ];
    for (variant, ctx) in common::kernel_variant_devices() {
        let gpu = GpuOps::new(ctx).unwrap();
        for (i, (s, cout, batch)) in cases.into_iter().enumerate() {
            let seed = 100 + i as u64 * 10;
            let input = common::random_f32(batch * s.len(), seed, -1.0, 1.0);
            let weight = common::random_f32(cout * s.channels * 9, seed + 1, -0.5, 0.5);
            let bias = common::random_f32(cout, seed + 2, -0.5, 0.5);
            let got = gpu
                .conv2d(&input, batch as u32, s, &weight, &bias, cout, 3, 1, variant)
                .unwrap();
            let want: Vec<f64> = input
                .chunks_exact(s.len())
                .flat_map(|w| ops::conv2d(&to_f64(w), s, &weight, &bias, cout, 3, 1).0)
                .collect();
            common::assert_all_close(
                &format!("conv2d {variant:?} {s:?} batch {batch}"),
                &got,
                &want,
            );
        }
    }
}

#[test]
fn conv2d_with_relu_and_a_fused_pool_matches_the_layers_one_by_one() {
    // The engine's conv + ReLU + 2×2 / 2 pool in one kernel, both variants,
    // against the reference's conv, then ReLU, then 'same' pool: odd heights
    // and widths (the last cell holds 1 or 2 positions), one cell per
    // plane, more cells than a subgroup, and with and without the ReLU (the
    // maximum of negative values must survive without it).
    let cases = [
        (shape(1, 7, 5), 3, 1, true),
        (shape(3, 9, 4), 20, 3, true),
        (shape(64, 11, 3), 64, 2, false),
        (shape(2, 1, 1), 3, 2, true),
        (shape(1, 40, 6), 64, 3, true),
        (shape(5, 13, 3), 17, 1, false),
    ];
    for (variant, ctx) in common::kernel_variant_devices() {
        let gpu = GpuOps::new(ctx).unwrap();
        for (i, (s, cout, batch, relu)) in cases.into_iter().enumerate() {
            let seed = 900 + i as u64 * 10;
            let input = common::random_f32(batch * s.len(), seed, -1.0, 1.0);
            let weight = common::random_f32(cout * s.channels * 9, seed + 1, -0.5, 0.5);
            let bias = common::random_f32(cout, seed + 2, -0.5, 0.5);
            let got = gpu
                .conv2d_fused(
                    &input,
                    batch as u32,
                    s,
                    (&weight, &bias),
                    (cout, 3, 1),
                    (relu, true),
                    variant,
                )
                .unwrap();
            let want =
                common::conv_relu_pool_reference(&input, s, (&weight, &bias), cout, (relu, true));
            common::assert_all_close(
                &format!("conv2d + relu {relu} + pool, {variant:?} {s:?} batch {batch}"),
                &got,
                &want,
            );
        }
    }
}

#[test]
fn batch_norm_matches_cpu_with_and_without_relu() {
    let gpu = gpu_ops();
    for (i, (s, batch)) in [(shape(3, 5, 7), 2), (shape(64, 4, 3), 1)]
        .into_iter()
        .enumerate()
    {
        let seed = 200 + i as u64 * 10;
        let data = common::random_f32(batch * s.len(), seed, -2.0, 2.0);
        let gamma = common::random_f32(s.channels, seed + 1, 0.5, 1.5);
        let beta = common::random_f32(s.channels, seed + 2, -0.5, 0.5);
        let mean = common::random_f32(s.channels, seed + 3, -0.5, 0.5);
        let var = common::random_f32(s.channels, seed + 4, 0.1, 2.0);
        let eps = 1e-3;
        let (scale, shift) = fold_batch_norm(&gamma, &beta, &mean, &var, eps);
        for relu in [false, true] {
            let got = gpu
                .batch_norm(&data, batch as u32, s, &scale, &shift, relu)
                .unwrap();
            let mut want = Vec::new();
            for w in data.chunks_exact(s.len()) {
                let mut x = to_f64(w);
                ops::batch_norm(&mut x, s, &gamma, &beta, &mean, &var, eps);
                if relu {
                    ops::relu(&mut x);
                }
                want.extend(x);
            }
            common::assert_all_close(&format!("batch norm {s:?} relu {relu}"), &got, &want);
        }
    }
}

#[test]
fn max_pool_matches_cpu_at_odd_sizes() {
    let gpu = gpu_ops();
    for (i, (s, batch)) in [
        (shape(2, 7, 5), 3),
        (shape(1, 3, 3), 1),
        (shape(64, 200, 3), 2),
        (shape(5, 1, 1), 2),
    ]
    .into_iter()
    .enumerate()
    {
        // Negative values: a padded zero would win if padding took part.
        let input = common::random_f32(batch * s.len(), 300 + i as u64, -3.0, -0.1);
        let got = gpu.max_pool(&input, batch as u32, s, 2, 2).unwrap();
        let want: Vec<f64> = input
            .chunks_exact(s.len())
            .flat_map(|w| ops::max_pool_same(&to_f64(w), s, 2, 2).0)
            .collect();
        common::assert_all_close(&format!("max pool {s:?}"), &got, &want);
    }
}

#[test]
fn dense_matches_cpu_for_batches_across_tiles() {
    // Both kernel variants. The tiled kernel works in 4 rows × 8 windows, the
    // subgroup one in 16 rows × 16 windows (workgroups of 128 rows): sizes on,
    // below and past those edges, so clamped reads and dropped stores are
    // exercised.
    let cases = [
        (12, 5, 1, false),
        (16, 3, 3, true),
        (1024, 4, 9, false),
        (128, 7, 17, true),
        (12_800, 2, 2, true),
        (64, 1, 8, false),
        (32, 9, 16, true),
        (4, 16, 16, false),
        (64, 17, 3, false),
        (1024, 128, 17, true),
        (36, 130, 33, false),
        (12_800, 300, 2, true),
        (8, 1, 40, false),
    ];
    for (variant, ctx) in common::kernel_variant_devices() {
        let gpu = GpuOps::new(ctx).unwrap();
        for (i, (inf, outf, batch, relu)) in cases.into_iter().enumerate() {
            let seed = 400 + i as u64 * 10;
            let x = common::random_f32(batch * inf, seed, -1.0, 1.0);
            let w = common::random_f32(outf * inf, seed + 1, -0.1, 0.1);
            let b = common::random_f32(outf, seed + 2, -0.5, 0.5);
            let got = gpu
                .dense(&x, batch as u32, inf, &w, &b, relu, Precision::F32, variant)
                .unwrap();
            let mut want = ops::dense(&to_f64(&x), inf, &w, &b);
            if relu {
                ops::relu(&mut want);
            }
            common::assert_all_close(
                &format!("dense {variant:?} {inf}→{outf} batch {batch}"),
                &got,
                &want,
            );
        }
    }
}

#[test]
fn relu_sigmoid_and_softmax_heads_match_cpu() {
    let gpu = gpu_ops();
    let data = common::random_f32(130, 500, -2.0, 2.0);
    let mut want = to_f64(&data);
    ops::relu(&mut want);
    common::assert_all_close("relu", &gpu.relu(&data).unwrap(), &want);

    let stride = rlcnn::backend::gpu::params::RESULT_STRIDE as usize;
    for (batch, classes) in [(3usize, 4usize), (70, 8)] {
        let logits = common::random_f32(batch * classes, 501 + batch as u64, -20.0, 20.0);
        let got = gpu
            .head(true, &logits, batch as u32, classes, 0, None)
            .unwrap();
        let mut want = to_f64(&logits);
        ops::softmax(&mut want, classes);
        let got_probs: Vec<f32> = got
            .chunks_exact(stride)
            .flat_map(|r| r[..classes].to_vec())
            .collect();
        common::assert_all_close(
            &format!("softmax {classes} batch {batch}"),
            &got_probs,
            &want,
        );
    }
    let logits = common::random_f32(5, 502, -30.0, 30.0);
    let got = gpu.head(false, &logits, 5, 1, 0, None).unwrap();
    let mut want = to_f64(&logits);
    ops::sigmoid(&mut want);
    let got_p: Vec<f32> = got.chunks_exact(stride).map(|r| r[0]).collect();
    common::assert_all_close("sigmoid", &got_p, &want);

    // Scattered: compact row k lands at window scatter[k], with the leaf id.
    let logits = common::random_f32(2 * 4, 503, -3.0, 3.0);
    let got = gpu.head(true, &logits, 2, 4, 1, Some(&[4, 1])).unwrap();
    let mut want = to_f64(&logits);
    ops::softmax(&mut want, 4);
    common::assert_all_close(
        "scattered row 0",
        &got[4 * stride + 1..4 * stride + 5],
        &want[..4],
    );
    common::assert_all_close("scattered row 1", &got[stride + 1..stride + 5], &want[4..]);
    assert_eq!(got[4 * stride + 5], 1.0, "leaf id recorded");
    assert_eq!(got[0], 0.0, "windows not routed here stay untouched");
}

#[test]
fn routing_compacts_in_order_and_writes_dispatch_args() {
    let gpu = gpu_ops();
    let plan = [
        DispatchSize::Elementwise {
            per_window: 153_600,
        },
        DispatchSize::Dense { rows: 1024 },
        DispatchSize::Elementwise { per_window: 1 },
        DispatchSize::Single,
    ];
    let cases: Vec<Vec<f32>> = vec![
        vec![0.9, 0.1, 0.5, 0.4999, 0.7],
        vec![0.6; 7],
        vec![0.2; 3],
        common::random_f32(300, 600, 0.0, 1.0), // more than one 256-window chunk
        vec![0.5],
    ];
    for p in cases {
        let routed = gpu.route(&p, &plan).unwrap();
        let up: Vec<u32> = (0..p.len() as u32)
            .filter(|&b| p[b as usize] >= 0.5)
            .collect();
        let down: Vec<u32> = (0..p.len() as u32)
            .filter(|&b| p[b as usize] < 0.5)
            .collect();
        assert_eq!(routed.upper, up);
        assert_eq!(routed.lower, down);
        for (k, size) in plan.iter().enumerate() {
            for (leaf, count) in [(0, up.len()), (1, down.len())] {
                let got = routed.dispatch_args[leaf * plan.len() + k];
                let want = size.workgroups(count as u32);
                if count == 0 {
                    assert_eq!(got[0], 0, "an empty leaf dispatches nothing");
                } else {
                    assert_eq!(
                        got,
                        [want.0, want.1, want.2],
                        "entry {k}, leaf {leaf}, {count} windows"
                    );
                }
            }
        }
    }
}

#[test]
fn workgroup_counts_stay_within_the_per_dimension_limit() {
    // conv1 of 4 096 windows: 629 M invocations.
    let (x, y, z) = DispatchSize::Elementwise {
        per_window: 153_600,
    }
    .workgroups(4096);
    assert!(x <= 65_535 && y <= 65_535 && z == 1);
    assert!(x as u64 * y as u64 * 64 >= 4096 * 153_600);
    assert_eq!(
        DispatchSize::Dense { rows: 1024 }.workgroups(4096),
        (256, 512, 1)
    );
}

#[test]
fn reduced_precision_dense_matches_cpu_on_the_weights_it_stores() {
    // f16 and int8 change the weights, not the arithmetic: against the CPU on
    // the rounded / dequantized weights the usual tolerance holds, with
    // either dense kernel.
    let devices: Vec<_> = common::kernel_variant_devices()
        .into_iter()
        .map(|(kernel, ctx)| (kernel, GpuOps::new(ctx).unwrap()))
        .collect();
    for (i, (inf, outf, batch)) in [(12_800usize, 6usize, 1usize), (1024, 5, 3), (64, 9, 10)]
        .into_iter()
        .enumerate()
    {
        let seed = 700 + i as u64 * 10;
        let x = common::random_f32(batch * inf, seed, 0.0, 1.0);
        let w = common::random_f32(outf * inf, seed + 1, -0.05, 0.05);
        let b = common::random_f32(outf, seed + 2, -0.5, 0.5);
        let rounded: Vec<f32> = w.iter().map(|v| half::f16::from_f32(*v).to_f32()).collect();
        let (packed, row_max) = quantize_int8_rows(&w, inf);
        let dequantized = dequantize_int8_rows(&packed, &row_max, inf);
        for (precision, effective) in [(Precision::F16, &rounded), (Precision::Int8, &dequantized)]
        {
            for (kernel, gpu) in &devices {
                let kernel = *kernel;
                let got = gpu
                    .dense(&x, batch as u32, inf, &w, &b, false, precision, kernel)
                    .unwrap();
                let want = ops::dense(&to_f64(&x), inf, effective, &b);
                common::assert_all_close(
                    &format!("dense {precision:?} {kernel:?} {inf}→{outf} batch {batch}"),
                    &got,
                    &want,
                );
            }
        }
        // The quantization itself stays within half a step per weight.
        for (r, row) in w.chunks_exact(inf).enumerate() {
            for (v, q) in row.iter().zip(&dequantized[r * inf..]) {
                assert!((v - q).abs() <= row_max[r] / 127.0 * 0.5 + 1e-7);
            }
        }
    }
}

#[test]
fn recurrent_matches_cpu_for_both_cells_and_directions() {
    use rlcnn::backend::gpu::params::recurrent_out_stride;
    use rlcnn::core::model::RecurrentCell;
    let gpu = gpu_ops();
    // (cell, steps, input, hidden, bidirectional, batch): hidden 30 is the
    // baselines'; 3 and 5 leave padding; 64 × 4 gates = 256 rows, the most
    // the kernel holds, 4 rows per invocation.
    let cases = [
        (RecurrentCell::Lstm, 40, 6, 30, false, 3),
        (RecurrentCell::Gru, 40, 6, 30, true, 2),
        (RecurrentCell::Lstm, 9, 2, 5, true, 5),
        (RecurrentCell::Gru, 17, 3, 3, false, 1),
        (RecurrentCell::Lstm, 6, 6, 64, true, 2),
    ];
    for (k, (cell, steps, input, hidden, bi, batch)) in cases.into_iter().enumerate() {
        let seed = 900 + k as u64 * 10;
        let x = common::random_f32(batch * steps * input, seed, 0.0, 1.0);
        let rows = cell.gates() * hidden;
        let dirs = 1 + bi as usize;
        let tensors: Vec<[Vec<f32>; 4]> = (0..dirs as u64)
            .map(|d| {
                let s = seed + 1 + d * 4;
                [
                    common::random_f32(rows * input, s, -0.8, 0.8),
                    common::random_f32(rows * hidden, s + 1, -0.5, 0.5),
                    common::random_f32(rows, s + 2, -0.3, 0.3),
                    common::random_f32(rows, s + 3, -0.3, 0.3),
                ]
            })
            .collect();
        let weights: Vec<ops::RecurrentWeights> = tensors
            .iter()
            .map(|[w_ih, w_hh, b_ih, b_hh]| ops::RecurrentWeights {
                w_ih,
                w_hh,
                b_ih,
                b_hh,
            })
            .collect();
        let got = gpu
            .recurrent(&x, batch as u32, steps, input, cell, hidden, &weights)
            .unwrap();
        let stride = recurrent_out_stride(hidden * dirs);
        let mut want = Vec::new();
        for seq in x.chunks_exact(steps * input) {
            for (d, w) in weights.iter().enumerate() {
                want.extend(ops::recurrent(
                    &to_f64(seq),
                    input,
                    cell,
                    hidden,
                    *w,
                    d == 1,
                ));
            }
            want.extend(std::iter::repeat_n(0.0, stride - hidden * dirs));
        }
        common::assert_all_close(
            &format!("{cell} steps {steps} input {input} hidden {hidden} bidirectional {bi} batch {batch}"),
            &got,
            &want,
        );
    }
}

//! Each kernel of the native CPU backend against the f64 reference layers,
//! on every instruction set this machine runs (the portable scalar path
//! always among them): the tile at every row count and odd depths, dense
//! layers of odd shapes at batches 1, 3, 64 and 67 in f32, f16 and int8, and
//! the fused conv + batch norm + ReLU + pool blocks.

mod common;

use approx::relative_eq;
use rlcnn::backend::cpu::kernels::{Isa, Kernels, MAX_TILE_ROWS, PANEL};
use rlcnn::backend::cpu::packed::{pack_conv, pack_dense, PanelStore};
use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
use rlcnn::backend::lowering::{fold_batch_norm, Precision};
use rlcnn::backend::reference::ops;
use rlcnn::core::model::{Activation, Architecture, MapShape};

fn kernel_sets() -> Vec<Kernels> {
    let sets: Vec<Kernels> = [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Portable]
        .into_iter()
        .filter_map(Kernels::new)
        .collect();
    eprintln!(
        "kernels tested: {:?} (detected {})",
        sets.iter().map(|k| k.isa().as_str()).collect::<Vec<_>>(),
        Isa::detect()
    );
    assert!(sets.iter().any(|k| k.isa() == Isa::Portable));
    sets
}

fn assert_close(what: &str, got: &[f32], want: &[f64], abs: f64, rel: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            relative_eq!(*g as f64, *w, epsilon = abs, max_relative = rel),
            "{what}: at {i}: got {g}, reference {w}"
        );
    }
}

#[test]
fn tile_accumulates_every_row_count_at_odd_depths() {
    for kernels in kernel_sets() {
        for rows in 1..=MAX_TILE_ROWS {
            for kc in [1usize, 7, 64, 129] {
                let seed = (rows * 1000 + kc) as u64;
                let a: Vec<Vec<f32>> = (0..rows)
                    .map(|r| common::random_f32(kc + 3, seed + r as u64, -1.0, 1.0))
                    .collect();
                let b = common::random_f32(kc * PANEL, seed + 99, -1.0, 1.0);
                let start = common::random_f32(rows * PANEL, seed + 98, -1.0, 1.0);
                let mut acc: Vec<[f32; PANEL]> = start
                    .chunks_exact(PANEL)
                    .map(|c| c.try_into().unwrap())
                    .collect();
                let a_rows: Vec<&[f32]> = a.iter().map(|r| r.as_slice()).collect();
                kernels.tile_rows(&a_rows, &b, &mut acc);
                for r in 0..rows {
                    let want: Vec<f64> = (0..PANEL)
                        .map(|j| {
                            start[r * PANEL + j] as f64
                                + (0..kc)
                                    .map(|k| a[r][k] as f64 * b[k * PANEL + j] as f64)
                                    .sum::<f64>()
                        })
                        .collect();
                    assert_close(
                        &format!("{} tile {rows}×{kc}, row {r}", kernels.isa()),
                        &acc[r],
                        &want,
                        1e-5,
                        1e-5,
                    );
                }
            }
        }
    }
}

/// The weights a precision effectively holds, for an exact reference.
fn effective(w: &[f32], in_features: usize, precision: Precision) -> Vec<f32> {
    match precision {
        Precision::F32 => w.to_vec(),
        Precision::F16 => w.iter().map(|v| half::f16::from_f32(*v).to_f32()).collect(),
        Precision::Int8 => {
            let mut q = vec![0i8; in_features];
            w.chunks_exact(in_features)
                .flat_map(|row| {
                    let max = rlcnn::backend::lowering::quantize_row_int8(row, &mut q);
                    q.iter()
                        .map(move |v| *v as f32 * (max / 127.0))
                        .collect::<Vec<_>>()
                })
                .collect()
        }
    }
}

#[test]
fn dense_layers_of_odd_shapes_match_the_reference_in_every_precision_and_batch() {
    let weights = common::random_weights(Architecture::Dcnn, 1);
    for kernels in kernel_sets() {
        let backend = CpuBackend::with_options(
            &weights,
            CpuOptions {
                threads: Some(3),
                precision: Precision::F32,
                isa: Some(kernels.isa()),
            },
        )
        .unwrap();
        for (n_in, n_out, activation) in [
            (1usize, 1usize, Activation::Sigmoid),
            (37, 5, Activation::Softmax),
            (130, 65, Activation::Relu),
            (300, 129, Activation::Identity),
        ] {
            let seed = (n_in * 7 + n_out) as u64;
            let w = common::random_f32(n_in * n_out, seed, -0.5, 0.5);
            let bias = common::random_f32(n_out, seed + 1, -0.5, 0.5);
            for precision in [Precision::F32, Precision::F16, Precision::Int8] {
                // A permuted column order, as fc1's is.
                let column = |k: usize| (k * 7 + 3) % n_in;
                let column = |k: usize| if n_in % 7 == 0 { k } else { column(k) };
                let layer = pack_dense(&w, &bias, n_in, n_out, column, activation, precision);
                match (&layer.store, precision) {
                    (PanelStore::F32(_), Precision::F32)
                    | (PanelStore::F16(_), Precision::F16)
                    | (PanelStore::Int8 { .. }, Precision::Int8) => {}
                    _ => panic!("stored in the wrong precision"),
                }
                let w_eff = effective(&w, n_in, precision);
                for batch in [1usize, 3, 64, 67] {
                    let x_model = common::random_f32(batch * n_in, seed + batch as u64, -1.0, 1.0);
                    // The kernel's input k is the model's column(k).
                    let x_kernel: Vec<f32> = x_model
                        .chunks_exact(n_in)
                        .flat_map(|row| (0..n_in).map(|k| row[column(k)]).collect::<Vec<_>>())
                        .collect();
                    let got = backend.dense_layer(&layer, &x_kernel, batch);
                    let x64: Vec<f64> = x_model.iter().map(|v| *v as f64).collect();
                    let mut want = ops::dense(&x64, n_in, &w_eff, &bias);
                    ops::activate(&mut want, activation, n_out);
                    assert_close(
                        &format!(
                            "{} dense {n_in}→{n_out} {} batch {batch}",
                            kernels.isa(),
                            precision.as_str()
                        ),
                        &got,
                        &want,
                        // f32 sums of up to 300 terms against f64 ones.
                        2e-5,
                        1e-4,
                    );
                }
            }
        }
    }
}

/// HWC values of a CHW map.
fn hwc(chw: &[f64], shape: MapShape) -> Vec<f64> {
    let mut out = Vec::with_capacity(chw.len());
    for y in 0..shape.height {
        for x in 0..shape.width {
            for c in 0..shape.channels {
                out.push(chw[(c * shape.height + y) * shape.width + x]);
            }
        }
    }
    out
}

#[test]
fn fused_conv_blocks_match_conv_batch_norm_relu_pool() {
    let window = common::random_f32(400 * 6, 3, -2.0, 2.0);
    let w1 = common::random_f32(64 * 9, 4, -0.5, 0.5);
    let b1 = common::random_f32(64, 5, -0.2, 0.2);
    let w2 = common::random_f32(64 * 64 * 9, 6, -0.06, 0.06);
    let b2 = common::random_f32(64, 7, -0.2, 0.2);
    // Batch norms with negative scales too: pooling after the fold must
    // still take the maximum of the normalized values.
    let bn = |seed: u64| {
        let gamma = common::random_f32(64, seed, -1.5, 1.5);
        let beta = common::random_f32(64, seed + 1, -0.5, 0.5);
        let mean = common::random_f32(64, seed + 2, -0.3, 0.3);
        let var = common::random_f32(64, seed + 3, 0.2, 2.0);
        (gamma, beta, mean, var)
    };
    let (bn1, bn2) = (bn(10), bn(20));
    let eps = 1e-3;

    // The reference chain, CHW, f64.
    let x: Vec<f64> = window.iter().map(|v| *v as f64).collect();
    let mut s = MapShape {
        channels: 1,
        height: 400,
        width: 6,
    };
    let (mut m, s1) = ops::conv2d(&x, s, &w1, &b1, 64, 3, 1);
    s = s1;
    ops::batch_norm(&mut m, s, &bn1.0, &bn1.1, &bn1.2, &bn1.3, eps);
    ops::relu(&mut m);
    let (m1, s1) = ops::max_pool_same(&m, s, 2, 2);
    let pool1 = hwc(&m1, s1);
    let (mut m, s2) = ops::conv2d(&m1, s1, &w2, &b2, 64, 3, 1);
    ops::batch_norm(&mut m, s2, &bn2.0, &bn2.1, &bn2.2, &bn2.3, eps);
    ops::relu(&mut m);
    let (m2, s3) = ops::max_pool_same(&m, s2, 2, 2);
    assert_eq!((s3.height, s3.width), (100, 2));
    let pool2 = hwc(&m2, s3);

    let (sc1, sh1) = fold_batch_norm(&bn1.0, &bn1.1, &bn1.2, &bn1.3, eps);
    let (sc2, sh2) = fold_batch_norm(&bn2.0, &bn2.1, &bn2.2, &bn2.3, eps);
    let conv1 = pack_conv(&w1, &b1, 1, &sc1, &sh1);
    let conv2 = pack_conv(&w2, &b2, 64, &sc2, &sh2);
    for kernels in kernel_sets() {
        // The whole map in one slab: 200 pooled rows + a zero row each side.
        let mut slab = vec![0.0f32; 202 * 5 * 64];
        kernels.conv1_pool(&window, &conv1.weights, &conv1.bias, 0, 200, &mut slab, 1);
        let inner: Vec<f32> = (0..200)
            .flat_map(|r| slab[((r + 1) * 5 + 1) * 64..((r + 1) * 5 + 4) * 64].to_vec())
            .collect();
        assert_close(
            &format!("{} conv1 block", kernels.isa()),
            &inner,
            &pool1,
            1e-5,
            1e-5,
        );
        let mut out = vec![0.0f32; 100 * 2 * 64];
        kernels.conv2_pool(&slab, &conv2.weights, &conv2.bias, 100, &mut out);
        assert_close(
            &format!("{} conv2 block", kernels.isa()),
            &out,
            &pool2,
            1e-5,
            1e-4,
        );
        // A slab that starts inside the map (rows 49 .. 101 of pool1) gives
        // the same pooled rows 25 .. 50.
        let mut part = vec![0.0f32; 52 * 5 * 64];
        kernels.conv1_pool(&window, &conv1.weights, &conv1.bias, 49, 52, &mut part, 0);
        let mut out_part = vec![0.0f32; 25 * 2 * 64];
        kernels.conv2_pool(&part, &conv2.weights, &conv2.bias, 25, &mut out_part);
        assert_eq!(&out_part[..], &out[25 * 128..50 * 128], "{}", kernels.isa());
    }
}

//! The fast f32 passes against the independent f64 model (itself checked
//! against finite differences), determinism across thread counts, and the
//! tensors' round trip.

use std::collections::BTreeMap;

use super::reference::{self, Grads, Params, Shape};
use super::*;
use crate::backend::cpu::kernels::Isa;
use crate::core::model::{Architecture, Model};
use crate::core::rng::SplitMix64;

pub(super) const EPS: f64 = 1e-5;

/// One parameter vector of the f64 model.
type Field = fn(&mut Params) -> &mut Vec<f64>;

/// The block's layers (conv1 through the flatten) of a CNN's first stage.
pub(super) fn block_layers(batch_norm: bool) -> Vec<Layer> {
    let arch = if batch_norm {
        Architecture::RlCnn
    } else {
        Architecture::Dcnn
    };
    let layers = Model::new(arch).root.layers;
    let end = layers
        .iter()
        .position(|l| matches!(l, Layer::Flatten))
        .unwrap()
        + 1;
    layers[..end].to_vec()
}

fn normals(rng: &mut SplitMix64, n: usize, sd: f64) -> Vec<f32> {
    (0..n).map(|_| (rng.normal() * sd) as f32).collect()
}

fn uniforms(rng: &mut SplitMix64, n: usize, lo: f64, hi: f64) -> Vec<f32> {
    (0..n).map(|_| rng.uniform_in(lo, hi) as f32).collect()
}

/// Random stage-relative tensors for the block, with random running statistics.
pub(super) fn random_tensors(batch_norm: bool, seed: u64) -> BTreeMap<String, Tensor> {
    let mut rng = SplitMix64::new(seed);
    let mut t = BTreeMap::new();
    let mut put = |name: &str, shape: Vec<usize>, data: Vec<f32>| {
        t.insert(name.to_string(), Tensor { shape, data });
    };
    put(
        "conv1.weight",
        vec![C, 1, 3, 3],
        normals(&mut rng, 9 * C, (2.0f64 / 9.0).sqrt()),
    );
    put("conv1.bias", vec![C], uniforms(&mut rng, C, -0.2, 0.2));
    put(
        "conv2.weight",
        vec![C, C, 3, 3],
        normals(&mut rng, 9 * C * C, (2.0f64 / 576.0).sqrt()),
    );
    put("conv2.bias", vec![C], uniforms(&mut rng, C, -0.2, 0.2));
    if batch_norm {
        for bn in ["bn1", "bn2"] {
            put(
                &format!("{bn}.weight"),
                vec![C],
                uniforms(&mut rng, C, 0.5, 1.5),
            );
            put(
                &format!("{bn}.bias"),
                vec![C],
                uniforms(&mut rng, C, -0.5, 0.5),
            );
            put(
                &format!("{bn}.running_mean"),
                vec![C],
                uniforms(&mut rng, C, -0.2, 0.2),
            );
            put(
                &format!("{bn}.running_var"),
                vec![C],
                uniforms(&mut rng, C, 0.5, 1.5),
            );
        }
    }
    t
}

/// Windows as the min-max scaled data gives them, in [0, 1].
pub(super) fn random_windows(batch: usize, seed: u64) -> Vec<f32> {
    uniforms(&mut SplitMix64::new(seed), batch * H1 * W1, 0.0, 1.0)
}

/// The f64 model's parameters from the block's tensors.
fn to_reference(t: &BTreeMap<String, Tensor>) -> Params {
    let get = |n: &str| -> Vec<f64> {
        t.get(n)
            .map_or(vec![0.0; C], |t| t.data.iter().map(|&v| v as f64).collect())
    };
    Params {
        w1: get("conv1.weight"),
        b1: get("conv1.bias"),
        g1: get("bn1.weight"),
        be1: get("bn1.bias"),
        rm1: get("bn1.running_mean"),
        rv1: get("bn1.running_var"),
        w2: get("conv2.weight"),
        b2: get("conv2.bias"),
        g2: get("bn2.weight"),
        be2: get("bn2.bias"),
        rm2: get("bn2.running_mean"),
        rv2: get("bn2.running_var"),
    }
}

/// `got` within `rel · |want| + abs · max|want|` of `want`, element by element.
#[track_caller]
pub(super) fn assert_close(what: &str, got: &[f32], want: &[f64], rel: f64, abs: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(scale > 0.0, "{what}: all zero, nothing compared");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let tol = rel * w.abs() + abs * scale;
        assert!(
            (g as f64 - w).abs() <= tol,
            "{what}[{i}]: {g} against {w} (tolerance {tol:e}, largest {scale:e})"
        );
    }
}

/// Dropout's multipliers as the block draws them: `[n][c][200][3]`.
pub(super) fn dropout_mask(rng: &SplitMix64, batch: usize) -> Vec<f64> {
    let mut rng = rng.clone();
    (0..batch * C * P2)
        .map(|_| if rng.uniform() < 0.5 { 2.0 } else { 0.0 })
        .collect()
}

/// The loss Σ out · R's weights.
pub(super) fn loss_weights(batch: usize, seed: u64) -> Vec<f32> {
    normals(&mut SplitMix64::new(seed), batch * OUT, 1.0)
}

/// One training step of the fast block: output, then (block, d_input).
fn fast_step(
    kernels: Kernels,
    tensors: &BTreeMap<String, Tensor>,
    batch_norm: bool,
    x: &[f32],
    batch: usize,
    seed: u64,
    d_out: &[f32],
) -> (Vec<f32>, ConvFeatures, Vec<f32>) {
    let mut block = ConvFeatures::new(&block_layers(batch_norm), tensors, EPS).unwrap();
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::new();
    let mut pass = Pass {
        kernels,
        training: Some(&mut rng),
    };
    block.forward(&mut pass, x, batch, &mut out);
    let mut dx = Vec::new();
    block.backward(kernels, d_out, batch, Some(&mut dx));
    (out, block, dx)
}

fn shape(h: usize, w: usize, c1: usize, c2: usize, batch_norm: bool) -> Shape {
    Shape {
        h,
        w,
        c1,
        c2,
        batch_norm,
        eps: EPS,
    }
}

#[test]
fn reference_backward_matches_finite_differences() {
    for (h, w, batch_norm) in [(8, 6, true), (8, 6, false), (7, 5, true)] {
        let s = shape(h, w, 3, 4, batch_norm);
        let batch = 3;
        let mut rng = SplitMix64::new(7 + h as u64);
        let mut r = |n: usize, sd: f64| -> Vec<f64> { (0..n).map(|_| rng.normal() * sd).collect() };
        let p = Params {
            w1: r(27, 0.5),
            b1: r(3, 0.2),
            g1: r(3, 0.3).iter().map(|v| 1.0 + v).collect(),
            be1: r(3, 0.3),
            rm1: vec![0.0; 3],
            rv1: vec![1.0; 3],
            w2: r(108, 0.3),
            b2: r(4, 0.2),
            g2: r(4, 0.3).iter().map(|v| 1.0 + v).collect(),
            be2: r(4, 0.3),
            rm2: vec![0.0; 4],
            rv2: vec![1.0; 4],
        };
        let x = r(batch * h * w, 1.0);
        let mask: Vec<f64> = r(batch * 3 * h.div_ceil(2) * w.div_ceil(2), 1.0)
            .iter()
            .map(|v| if *v > 0.0 { 2.0 } else { 0.0 })
            .collect();
        let (out, cache) = reference::forward(&s, &mut p.clone(), &x, batch, Some(&mask), true);
        let weights = r(out.len(), 1.0);
        let loss = |p: &Params, x: &[f64]| -> f64 {
            let (out, _) = reference::forward(&s, &mut p.clone(), x, batch, Some(&mask), true);
            out.iter().zip(&weights).map(|(a, b)| a * b).sum()
        };
        let g = reference::backward(&s, &p, &cache, &weights);
        let step = 1e-6;
        let check = |what: &str, analytic: &[f64], numeric: &dyn Fn(usize) -> f64| {
            let scale = analytic.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
            for (i, a) in analytic.iter().enumerate() {
                let n = numeric(i);
                assert!(
                    (a - n).abs() <= 1e-5 * scale,
                    "{what}[{i}] ({h}×{w}, bn {batch_norm}): {a} against {n}"
                );
            }
        };
        let params: [(&str, Field, &Vec<f64>); 8] = [
            ("w1", |p| &mut p.w1, &g.w1),
            ("b1", |p| &mut p.b1, &g.b1),
            ("g1", |p| &mut p.g1, &g.g1),
            ("be1", |p| &mut p.be1, &g.be1),
            ("w2", |p| &mut p.w2, &g.w2),
            ("b2", |p| &mut p.b2, &g.b2),
            ("g2", |p| &mut p.g2, &g.g2),
            ("be2", |p| &mut p.be2, &g.be2),
        ];
        for (name, field, analytic) in params {
            if !batch_norm && (name.starts_with('g') || name.starts_with("be")) {
                continue;
            }
            check(name, analytic, &|i| {
                let (mut a, mut b) = (p.clone(), p.clone());
                field(&mut a)[i] += step;
                field(&mut b)[i] -= step;
                (loss(&a, &x) - loss(&b, &x)) / (2.0 * step)
            });
        }
        check("x", &g.x, &|i| {
            let (mut a, mut b) = (x.clone(), x.clone());
            a[i] += step;
            b[i] -= step;
            (loss(&p, &a) - loss(&p, &b)) / (2.0 * step)
        });
        // The running statistics move by momentum 0.1 towards the batch's.
        if batch_norm {
            let mut q = p.clone();
            reference::forward(&s, &mut q, &x, batch, Some(&mask), true);
            assert!(q.rm1.iter().zip(&p.rm1).all(|(a, b)| a != b));
        }
    }
}

fn compare_grads(block: &mut ConvFeatures, g: &Grads, dx: &[f32], batch_norm: bool) {
    let (rel, abs) = (2e-3, 2e-4);
    let p = block.params_mut();
    let names = if batch_norm {
        vec![
            "conv1.weight",
            "conv1.bias",
            "bn1.weight",
            "bn1.bias",
            "conv2.weight",
            "conv2.bias",
            "bn2.weight",
            "bn2.bias",
        ]
    } else {
        vec!["conv1.weight", "conv1.bias", "conv2.weight", "conv2.bias"]
    };
    let want: Vec<&Vec<f64>> = if batch_norm {
        vec![&g.w1, &g.b1, &g.g1, &g.be1, &g.w2, &g.b2, &g.g2, &g.be2]
    } else {
        vec![&g.w1, &g.b1, &g.w2, &g.b2]
    };
    assert_eq!(p.len(), names.len());
    for ((param, name), want) in p.iter().zip(&names).zip(want) {
        if batch_norm && (*name == "conv1.bias" || *name == "conv2.bias") {
            // Batch norm removes the bias's effect: its gradient is 0 up to rounding.
            let largest = param.grad.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let bn_beta = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(largest < 1e-3, "{name}: {largest} (reference {bn_beta:e})");
            continue;
        }
        assert_close(name, &param.grad, want, rel, abs);
    }
    assert_close("d_input", dx, &g.x, rel, abs);
}

#[test]
fn fast_path_matches_the_f64_reference_on_the_real_shapes() {
    for (batch_norm, batch) in [(true, 3), (false, 2)] {
        let tensors = random_tensors(batch_norm, 11);
        let x = random_windows(batch, 12);
        let d_out = loss_weights(batch, 13);
        let seed = 14;
        let s = shape(H1, W1, C, C, batch_norm);
        let mut p = to_reference(&tensors);
        let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        let mask = dropout_mask(&SplitMix64::new(seed), batch);
        let (want, cache) = reference::forward(&s, &mut p, &x64, batch, Some(&mask), true);
        let d64: Vec<f64> = d_out.iter().map(|&v| v as f64).collect();
        let g = reference::backward(&s, &p, &cache, &d64);
        let mut eval_params = p.clone();
        let (want_eval, _) = reference::forward(&s, &mut eval_params, &x64, batch, None, false);
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
            let Some(kernels) = Kernels::new(isa) else {
                continue;
            };
            let (out, mut block, dx) =
                fast_step(kernels, &tensors, batch_norm, &x, batch, seed, &d_out);
            assert_close(&format!("{isa} output"), &out, &want, 1e-4, 1e-5);
            compare_grads(&mut block, &g, &dx, batch_norm);
            let t = block.tensors();
            if batch_norm {
                for (name, v) in [
                    ("bn1.running_mean", &p.rm1),
                    ("bn1.running_var", &p.rv1),
                    ("bn2.running_mean", &p.rm2),
                    ("bn2.running_var", &p.rv2),
                ] {
                    assert_close(name, &t[name].data, v, 1e-5, 1e-6);
                }
            }
            // Evaluation: the running statistics, no dropout.
            let mut out = Vec::new();
            block.forward(
                &mut Pass {
                    kernels,
                    training: None,
                },
                &x,
                batch,
                &mut out,
            );
            assert_close(
                &format!("{isa} evaluation output"),
                &out,
                &want_eval,
                1e-4,
                1e-5,
            );
        }
    }
}

/// Every bit of a step's results: output, gradients, d_input, tensors.
fn step_bits(threads: usize, batch_norm: bool) -> (Vec<u32>, BTreeMap<String, Tensor>) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let batch = 5;
        let tensors = random_tensors(batch_norm, 21);
        let x = random_windows(batch, 22);
        let d_out = loss_weights(batch, 23);
        let (out, mut block, dx) =
            fast_step(Kernels::best(), &tensors, batch_norm, &x, batch, 24, &d_out);
        let mut bits: Vec<u32> = out.iter().chain(&dx).map(|v| v.to_bits()).collect();
        for p in block.params_mut() {
            bits.extend(p.grad.iter().map(|v| v.to_bits()));
        }
        (bits, block.tensors())
    })
}

#[test]
fn results_are_bit_identical_across_thread_counts_and_runs() {
    for batch_norm in [true, false] {
        let one = step_bits(1, batch_norm);
        let two = step_bits(2, batch_norm);
        let again = step_bits(2, batch_norm);
        assert!(one.0.iter().any(|&b| b != 0));
        assert!(
            one == two,
            "1 and 2 threads differ (batch norm {batch_norm})"
        );
        assert!(two == again, "two runs differ (batch norm {batch_norm})");
    }
}

#[test]
fn tensors_round_trip_and_bad_tensors_are_named() {
    for batch_norm in [true, false] {
        let tensors = random_tensors(batch_norm, 31);
        let layers = block_layers(batch_norm);
        let block = ConvFeatures::new(&layers, &tensors, EPS).unwrap();
        assert_eq!(block.tensors(), tensors);
        // After a training step the running statistics have moved; they go out and back.
        let batch = 2;
        let (_, block, _) = fast_step(
            Kernels::best(),
            &tensors,
            batch_norm,
            &random_windows(batch, 32),
            batch,
            33,
            &loss_weights(batch, 34),
        );
        let stepped = block.tensors();
        if batch_norm {
            assert_ne!(stepped["bn2.running_var"], tensors["bn2.running_var"]);
        }
        let again = ConvFeatures::new(&layers, &stepped, EPS).unwrap().tensors();
        assert_eq!(again, stepped);
    }
    let layers = block_layers(true);
    let mut missing = random_tensors(true, 35);
    missing.remove("bn2.running_var");
    let err = ConvFeatures::new(&layers, &missing, EPS)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("bn2.running_var"), "{err}");
    let mut wrong = random_tensors(true, 36);
    wrong.get_mut("conv2.weight").unwrap().shape = vec![C, C, 9];
    let err = ConvFeatures::new(&layers, &wrong, EPS)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("conv2.weight") && err.contains("[64, 64, 9]"),
        "{err}"
    );
    let err = ConvFeatures::new(&layers[1..], &random_tensors(true, 37), EPS)
        .err()
        .unwrap();
    assert!(err.to_string().contains("convolution"), "{err}");
}

//! The dense layer against an f64 reference (itself checked by central
//! finite differences), against candle, across thread counts, and through
//! its tensors.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor as CTensor, Var};
use candle_nn::Module;

use super::Dense;
use crate::backend::cpu::kernels::{Isa, Kernels};
use crate::core::model::{Activation, Dense as DenseSpec};
use crate::core::rng::SplitMix64;
use crate::core::weights::Tensor;
use crate::research::train::layer::{Pass, TrainLayer};
use crate::research::train::loss;

/// A layer's parameters and a batch, in f64, PyTorch layout.
#[derive(Clone)]
struct Case {
    n_in: usize,
    n_out: usize,
    batch: usize,
    w: Vec<f64>,
    b: Vec<f64>,
    x: Vec<f64>,
    dy: Vec<f64>,
}

impl Case {
    fn random(n_in: usize, n_out: usize, batch: usize, seed: u64) -> Case {
        let mut rng = SplitMix64::new(seed);
        let scale = (2.0 / n_in as f64).sqrt();
        let mut draw = |n: usize, f: &mut dyn FnMut(&mut SplitMix64) -> f64| {
            (0..n).map(|_| f(&mut rng)).collect::<Vec<f64>>()
        };
        let w = draw(n_out * n_in, &mut |r| r.normal() * scale);
        let b = draw(n_out, &mut |r| r.uniform_in(-0.5, 0.5));
        // Features after a ReLU are ≥ 0; a few exact zeros as well.
        let x = draw(batch * n_in, &mut |r| (r.uniform_in(-0.2, 1.0)).max(0.0));
        let dy = draw(batch * n_out, &mut |r| r.uniform_in(-1.0, 1.0));
        Case {
            n_in,
            n_out,
            batch,
            w,
            b,
            x,
            dy,
        }
    }

    fn tensors(&self, name: &str) -> BTreeMap<String, Tensor> {
        let f32s = |v: &[f64]| v.iter().map(|&v| v as f32).collect::<Vec<f32>>();
        BTreeMap::from([
            (
                format!("{name}.weight"),
                Tensor {
                    shape: vec![self.n_out, self.n_in],
                    data: f32s(&self.w),
                },
            ),
            (
                format!("{name}.bias"),
                Tensor {
                    shape: vec![self.n_out],
                    data: f32s(&self.b),
                },
            ),
        ])
    }

    /// The case rounded to f32 and back, so the reference sees the fast
    /// path's exact inputs.
    fn rounded(&self) -> Case {
        let r = |v: &[f64]| v.iter().map(|&v| v as f32 as f64).collect();
        Case {
            w: r(&self.w),
            b: r(&self.b),
            x: r(&self.x),
            dy: r(&self.dy),
            ..*self
        }
    }
}

fn spec(name: &str, n_in: usize, n_out: usize) -> DenseSpec {
    DenseSpec {
        name: name.into(),
        in_features: n_in,
        out_features: n_out,
        activation: Activation::Identity,
    }
}

/// Pre-activations `z[b][n] = Σ_k x[b][k] · w[n][k] + b[n]`, naively in f64.
fn reference_pre(c: &Case) -> Vec<f64> {
    let mut z = vec![0.0; c.batch * c.n_out];
    for b in 0..c.batch {
        let x = &c.x[b * c.n_in..][..c.n_in];
        for n in 0..c.n_out {
            let w = &c.w[n * c.n_in..][..c.n_in];
            z[b * c.n_out + n] = c.b[n] + x.iter().zip(w).map(|(x, w)| x * w).sum::<f64>();
        }
    }
    z
}

fn reference_forward(c: &Case, relu: bool) -> Vec<f64> {
    let mut y = reference_pre(c);
    if relu {
        y.iter_mut().for_each(|v| *v = v.max(0.0));
    }
    y
}

/// `(dW [out][in], db, dX [batch][in])` for d(loss)/dY = `c.dy`.
fn reference_backward(c: &Case, relu: bool) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let z = reference_pre(c);
    let dz: Vec<f64> =
        c.dy.iter()
            .zip(&z)
            .map(|(&d, &z)| if relu && z <= 0.0 { 0.0 } else { d })
            .collect();
    let (mut dw, mut db, mut dx) = (
        vec![0.0; c.n_out * c.n_in],
        vec![0.0; c.n_out],
        vec![0.0; c.batch * c.n_in],
    );
    for b in 0..c.batch {
        let x = &c.x[b * c.n_in..][..c.n_in];
        for n in 0..c.n_out {
            let g = dz[b * c.n_out + n];
            db[n] += g;
            let w = &c.w[n * c.n_in..][..c.n_in];
            for k in 0..c.n_in {
                dw[n * c.n_in + k] += g * x[k];
                dx[b * c.n_in + k] += g * w[k];
            }
        }
    }
    (dw, db, dx)
}

/// The fast path: `(y, dW [out][in], db, dX)` in f32.
fn fast(
    kernels: Kernels,
    c: &Case,
    relu: bool,
    want_dx: bool,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut layer = Dense::new(&spec("fc", c.n_in, c.n_out), relu, &c.tensors("fc")).unwrap();
    assert_eq!((layer.input_len(), layer.output_len()), (c.n_in, c.n_out));
    let x: Vec<f32> = c.x.iter().map(|&v| v as f32).collect();
    let dy: Vec<f32> = c.dy.iter().map(|&v| v as f32).collect();
    let mut rng = SplitMix64::new(7);
    let mut pass = Pass {
        kernels,
        training: Some(&mut rng),
    };
    let mut y = Vec::new();
    layer.forward(&mut pass, &x, c.batch, &mut y);
    let mut dx = Vec::new();
    layer.backward(kernels, &dy, c.batch, want_dx.then_some(&mut dx));
    // The gradients, back in PyTorch layout, through the same conversion as the values.
    for p in layer.params.iter_mut() {
        std::mem::swap(&mut p.value, &mut p.grad);
    }
    let grads = layer.tensors();
    (
        y,
        grads["fc.weight"].data.clone(),
        grads["fc.bias"].data.clone(),
        dx,
    )
}

/// `|fast − reference| ≤ tol · (rms(reference) + |reference|)` everywhere,
/// and the reference is not all zero (so a zero answer would fail).
fn assert_close(what: &str, fast: &[f32], reference: &[f64], tol: f64) {
    assert_eq!(fast.len(), reference.len(), "{what}: length");
    let rms = (reference.iter().map(|v| v * v).sum::<f64>() / reference.len() as f64).sqrt();
    assert!(rms > 0.0, "{what}: an all-zero reference checks nothing");
    let mut worst = 0.0f64;
    for (i, (&f, &r)) in fast.iter().zip(reference).enumerate() {
        let err = (f as f64 - r).abs() / (rms + r.abs());
        assert!(
            err <= tol,
            "{what}[{i}]: fast {f}, reference {r} (rms {rms})"
        );
        worst = worst.max(err);
    }
    eprintln!("{what}: worst scaled error {worst:.2e}");
}

fn check_fast_against_reference(n_in: usize, n_out: usize, batch: usize, relu: bool, tol: f64) {
    check_on(Kernels::best(), n_in, n_out, batch, relu, tol);
}

/// Every ISA this machine runs (the AVX2 and portable tiles as well as the best).
fn every_isa() -> Vec<Kernels> {
    [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Portable]
        .into_iter()
        .filter_map(Kernels::new)
        .collect()
}

fn check_on(kernels: Kernels, n_in: usize, n_out: usize, batch: usize, relu: bool, tol: f64) {
    let c = Case::random(n_in, n_out, batch, (n_in * 31 + n_out * 7 + batch) as u64).rounded();
    let (y, dw, db, dx) = fast(kernels, &c, relu, true);
    let (rdw, rdb, rdx) = reference_backward(&c, relu);
    let tag = format!("{} {n_in}→{n_out} batch {batch} relu {relu}", kernels.isa());
    assert_close(&format!("{tag} y"), &y, &reference_forward(&c, relu), tol);
    assert_close(&format!("{tag} dW"), &dw, &rdw, tol);
    assert_close(&format!("{tag} db"), &db, &rdb, tol);
    assert_close(&format!("{tag} dX"), &dx, &rdx, tol);
}

/// Σ dy · y, whose gradient with respect to y is dy.
fn probe_loss(c: &Case, relu: bool) -> f64 {
    reference_forward(c, relu)
        .iter()
        .zip(&c.dy)
        .map(|(y, d)| y * d)
        .sum()
}

#[test]
fn reference_gradients_match_central_finite_differences() {
    for relu in [false, true] {
        let c = Case::random(7, 5, 3, 11);
        // No pre-activation near ReLU's kink, where a difference quotient straddles it.
        let z = reference_pre(&c);
        assert!(
            z.iter().all(|z| z.abs() > 1e-3),
            "the case straddles the kink"
        );
        assert!(!relu || z.iter().any(|&z| z < 0.0), "ReLU unused");
        let (dw, db, dx) = reference_backward(&c, relu);
        let h = 1e-6;
        let fd = |field: fn(&mut Case) -> &mut Vec<f64>, i: usize| {
            let (mut plus, mut minus) = (c.clone(), c.clone());
            field(&mut plus)[i] += h;
            field(&mut minus)[i] -= h;
            (probe_loss(&plus, relu) - probe_loss(&minus, relu)) / (2.0 * h)
        };
        for (name, analytic, field) in [
            (
                "dW",
                &dw,
                (|c: &mut Case| &mut c.w) as fn(&mut Case) -> &mut Vec<f64>,
            ),
            ("db", &db, |c: &mut Case| &mut c.b),
            ("dX", &dx, |c: &mut Case| &mut c.x),
        ] {
            for (i, &a) in analytic.iter().enumerate() {
                let numeric = fd(field, i);
                assert!(
                    (numeric - a).abs() <= 1e-7 * (1.0 + a.abs()),
                    "relu {relu} {name}[{i}]: analytic {a}, finite difference {numeric}"
                );
            }
        }
    }
}

#[test]
fn fast_path_matches_reference_on_small_shapes() {
    // Partial panels (5, 70 outputs), more than one forward block (300
    // inputs), partial tiles (3, 7 windows), two window panels (70).
    for kernels in every_isa() {
        for &(n_in, n_out, batch) in &[(7, 5, 3), (300, 70, 7), (130, 64, 2), (20, 129, 70)] {
            for relu in [false, true] {
                check_on(kernels, n_in, n_out, batch, relu, 1e-5);
            }
        }
        check_on(kernels, 1024, 128, 64, true, 1e-5);
    }
}

#[test]
fn fast_path_matches_reference_on_the_models_shapes() {
    for batch in [2, 5, 64] {
        check_fast_against_reference(12_800, 1024, batch, true, 3e-5);
    }
    check_fast_against_reference(1024, 128, 64, true, 1e-5);
    check_fast_against_reference(128, 1, 64, false, 1e-5);
    check_fast_against_reference(1024, 8, 64, false, 1e-5);
    check_fast_against_reference(30, 8, 16, false, 1e-5);
    check_fast_against_reference(60, 8, 16, false, 1e-5);
}

#[test]
fn the_first_layer_skips_the_input_gradient() {
    let c = Case::random(40, 10, 4, 3).rounded();
    let (y, dw, db, dx) = fast(Kernels::best(), &c, true, false);
    let (rdw, rdb, _) = reference_backward(&c, true);
    assert!(dx.is_empty());
    assert_close("y", &y, &reference_forward(&c, true), 1e-5);
    assert_close("dW", &dw, &rdw, 1e-5);
    assert_close("db", &db, &rdb, 1e-5);
}

fn candle_to_vec(t: &CTensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// fc2 1024→128 + ReLU, fc3 128→1, binary cross-entropy (the root's
/// head), batch 64; and 1024→8 with softmax cross-entropy (a leaf's).
#[test]
fn matches_candle_on_the_heads() {
    let dev = Device::Cpu;
    let c2 = Case::random(1024, 128, 64, 21).rounded();
    let c3 = Case::random(128, 1, 64, 22).rounded();
    let classes: Vec<u32> = (0..64).map(|i| (i * 7 % 3 == 0) as u32).collect();
    let x: Vec<f32> = c2.x.iter().map(|&v| v as f32).collect();
    // Native.
    let mut fc2 = Dense::new(&spec("fc2", 1024, 128), true, &c2.tensors("fc2")).unwrap();
    let mut fc3 = Dense::new(&spec("fc3", 128, 1), false, &c3.tensors("fc3")).unwrap();
    let mut rng = SplitMix64::new(1);
    let mut pass = Pass {
        kernels: Kernels::best(),
        training: Some(&mut rng),
    };
    let (mut h, mut logits, mut d_logits, mut dh, mut dx) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    fc2.forward(&mut pass, &x, 64, &mut h);
    fc3.forward(&mut pass, &h, 64, &mut logits);
    let native_loss = loss::loss_and_gradient(&logits, &classes, 1, &mut d_logits);
    fc3.backward(Kernels::best(), &d_logits, 64, Some(&mut dh));
    fc2.backward(Kernels::best(), &dh, 64, Some(&mut dx));
    // candle.
    let t = |case: &Case, name: &str, key: &str| {
        let t = &case.tensors(name)[&format!("{name}.{key}")];
        Var::from_tensor(&CTensor::from_vec(t.data.clone(), t.shape.as_slice(), &dev).unwrap())
            .unwrap()
    };
    let (w2, b2, w3, b3) = (
        t(&c2, "fc2", "weight"),
        t(&c2, "fc2", "bias"),
        t(&c3, "fc3", "weight"),
        t(&c3, "fc3", "bias"),
    );
    let xv = Var::from_tensor(&CTensor::from_vec(x.clone(), (64, 1024), &dev).unwrap()).unwrap();
    let l2 = candle_nn::Linear::new(w2.as_tensor().clone(), Some(b2.as_tensor().clone()));
    let l3 = candle_nn::Linear::new(w3.as_tensor().clone(), Some(b3.as_tensor().clone()));
    let hidden = l2.forward(xv.as_tensor()).unwrap().relu().unwrap();
    let out = l3.forward(&hidden).unwrap().squeeze(1).unwrap();
    let target = CTensor::from_vec(classes.clone(), 64, &dev)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let target = target.affine(-1.0, 1.0).unwrap();
    let candle_loss = candle_nn::loss::binary_cross_entropy_with_logit(&out, &target).unwrap();
    let grads = candle_loss.backward().unwrap();
    let g = |v: &Var| candle_to_vec(grads.get(v.as_tensor()).unwrap());
    let cl = candle_loss.to_scalar::<f32>().unwrap() as f64;
    assert!(
        (native_loss - cl).abs() <= 1e-5 * cl.abs(),
        "loss {native_loss} vs candle {cl}"
    );
    assert_close(
        "logits",
        &logits,
        &candle_to_vec(&out)
            .iter()
            .map(|&v| v as f64)
            .collect::<Vec<_>>(),
        1e-5,
    );
    let grad = |layer: &mut Dense, key: &str| {
        for p in layer.params.iter_mut() {
            std::mem::swap(&mut p.value, &mut p.grad);
        }
        let v = layer.tensors()[&format!("{}.{key}", layer.name)]
            .data
            .clone();
        for p in layer.params.iter_mut() {
            std::mem::swap(&mut p.value, &mut p.grad);
        }
        v
    };
    let f64s = |v: Vec<f32>| v.into_iter().map(f64::from).collect::<Vec<f64>>();
    for (what, native, oracle) in [
        ("fc3 dW", grad(&mut fc3, "weight"), g(&w3)),
        ("fc3 db", grad(&mut fc3, "bias"), g(&b3)),
        ("fc2 dW", grad(&mut fc2, "weight"), g(&w2)),
        ("fc2 db", grad(&mut fc2, "bias"), g(&b2)),
        ("dX", dx.clone(), g(&xv)),
    ] {
        assert_close(what, &native, &f64s(oracle), 1e-4);
    }

    // A leaf's head: 1024 → 8 with softmax cross-entropy.
    let c = Case::random(1024, 8, 64, 23).rounded();
    let classes: Vec<u32> = (0..64).map(|i| (i * 5 % 8) as u32).collect();
    let mut fc = Dense::new(&spec("fc2", 1024, 8), false, &c.tensors("fc2")).unwrap();
    let mut pass = Pass {
        kernels: Kernels::best(),
        training: Some(&mut rng),
    };
    fc.forward(&mut pass, &x, 64, &mut logits);
    let native_loss = loss::loss_and_gradient(&logits, &classes, 8, &mut d_logits);
    fc.backward(Kernels::best(), &d_logits, 64, Some(&mut dx));
    let (w, b) = (t(&c, "fc2", "weight"), t(&c, "fc2", "bias"));
    let l = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
    let out = l.forward(xv.as_tensor()).unwrap();
    let y = CTensor::from_vec(classes, 64, &dev).unwrap();
    let candle_loss = candle_nn::loss::cross_entropy(&out, &y).unwrap();
    let grads = candle_loss.backward().unwrap();
    let g = |v: &Var| candle_to_vec(grads.get(v.as_tensor()).unwrap());
    let cl = candle_loss.to_scalar::<f32>().unwrap() as f64;
    assert!(
        (native_loss - cl).abs() <= 1e-5 * cl.abs(),
        "loss {native_loss} vs candle {cl}"
    );
    assert_close("leaf dW", &grad(&mut fc, "weight"), &f64s(g(&w)), 1e-4);
    assert_close("leaf db", &grad(&mut fc, "bias"), &f64s(g(&b)), 1e-4);
    assert_close("leaf dX", &dx, &f64s(g(&xv)), 1e-4);
}

/// Forward and backward of `layer` on `x`, inside a pool of `threads`:
/// the output, every parameter gradient and d_input, as bits.
fn step_bits(layer: &mut Dense, x: &[f32], dy: &[f32], batch: usize, threads: usize) -> Vec<u32> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut rng = SplitMix64::new(5);
        let mut pass = Pass {
            kernels: Kernels::best(),
            training: Some(&mut rng),
        };
        let (mut y, mut dx) = (Vec::new(), Vec::new());
        layer.forward(&mut pass, x, batch, &mut y);
        layer.backward(Kernels::best(), dy, batch, Some(&mut dx));
        let mut bits: Vec<u32> = y.iter().chain(&dx).map(|v| v.to_bits()).collect();
        for p in layer.params_mut() {
            bits.extend(p.grad.iter().map(|v| v.to_bits()));
        }
        bits
    })
}

#[test]
fn results_are_bit_identical_across_thread_counts_and_runs() {
    // fc1 (panels split whole batches), a leaf's fc2 (one panel: windows split), fc3.
    for &(n_in, n_out, batch, relu) in &[
        (12_800, 1024, 64, true),
        (1024, 8, 64, false),
        (128, 1, 61, false),
    ] {
        let c = Case::random(n_in, n_out, batch, 99);
        let x: Vec<f32> = c.x.iter().map(|&v| v as f32).collect();
        let dy: Vec<f32> = c.dy.iter().map(|&v| v as f32).collect();
        let mut layer = Dense::new(&spec("fc", n_in, n_out), relu, &c.tensors("fc")).unwrap();
        let one = step_bits(&mut layer, &x, &dy, batch, 1);
        let two = step_bits(&mut layer, &x, &dy, batch, 2);
        let again = step_bits(&mut layer, &x, &dy, batch, 2);
        assert!(one.iter().any(|&b| b != 0), "{n_in}→{n_out}: all zero");
        assert!(one == two, "{n_in}→{n_out}: 1 and 2 threads differ");
        assert!(two == again, "{n_in}→{n_out}: two runs differ");
    }
}

#[test]
fn tensors_round_trip() {
    for &(n_in, n_out) in &[(12_800, 1024), (128, 1), (30, 8), (20, 129)] {
        let c = Case::random(n_in, n_out, 1, 4);
        let tensors = c.tensors("fc1");
        let layer = Dense::new(&spec("fc1", n_in, n_out), true, &tensors).unwrap();
        assert_eq!(layer.tensors(), tensors, "{n_in}→{n_out}");
    }
}

#[test]
fn bad_tensors_are_named() {
    let c = Case::random(30, 8, 1, 4);
    let mut tensors = c.tensors("fc");
    let s = spec("fc", 30, 8);
    tensors.get_mut("fc.weight").unwrap().shape = vec![30, 8];
    let err = Dense::new(&s, false, &tensors)
        .err()
        .expect("a transposed weight");
    assert!(err.to_string().contains("fc.weight"), "{err}");
    tensors.remove("fc.bias");
    let err = Dense::new(&spec("fc", 8, 30), false, &tensors)
        .err()
        .expect("no bias");
    assert!(err.to_string().contains("fc.bias"), "{err}");
}

//! The recurrent layer against its f64 reference (itself checked against
//! finite differences), on small and on the real shapes; determinism;
//! the tensors. The oracles outside this module (candle, the engine's
//! inference op) are in `oracles`.

mod oracles;

use std::collections::BTreeMap;

use super::reference::{self, Direction};
use super::RecurrentLayer;
use crate::backend::cpu::kernels::{Isa, Kernels};
use crate::core::model::{
    recurrent_tensor_names, Recurrent, RecurrentCell, AXES, RECURRENT_HIDDEN, WINDOW_SAMPLES,
};
use crate::core::rng::SplitMix64;
use crate::core::weights::Tensor;
use crate::research::train::layer::{Pass, TrainLayer};

pub(super) const KINDS: [(RecurrentCell, bool); 4] = [
    (RecurrentCell::Lstm, false),
    (RecurrentCell::Lstm, true),
    (RecurrentCell::Gru, false),
    (RecurrentCell::Gru, true),
];

pub(super) fn spec(
    cell: RecurrentCell,
    bidirectional: bool,
    input: usize,
    hidden: usize,
) -> Recurrent {
    Recurrent {
        name: "rnn".into(),
        cell,
        input_size: input,
        hidden,
        bidirectional,
    }
}

pub(super) fn uniform(rng: &mut SplitMix64, n: usize, bound: f64) -> Vec<f32> {
    (0..n)
        .map(|_| rng.uniform_in(-bound, bound) as f32)
        .collect()
}

/// Stage-relative tensors with values in ±`bound`.
pub(super) fn random_tensors(s: &Recurrent, bound: f64, seed: u64) -> BTreeMap<String, Tensor> {
    let mut rng = SplitMix64::new(seed);
    let rows = s.gate_rows();
    let mut out = BTreeMap::new();
    for &reverse in s.directions() {
        let shapes = [
            vec![rows, s.input_size],
            vec![rows, s.hidden],
            vec![rows],
            vec![rows],
        ];
        for (name, shape) in recurrent_tensor_names(reverse).iter().zip(shapes) {
            let data = uniform(&mut rng, shape.iter().product(), bound);
            out.insert(format!("{}.{name}", s.name), Tensor { shape, data });
        }
    }
    out
}

pub(super) fn reference_layer(
    s: &Recurrent,
    steps: usize,
    tensors: &BTreeMap<String, Tensor>,
) -> reference::Layer {
    let get = |reverse: bool, k: usize| -> Vec<f64> {
        let name = format!("{}.{}", s.name, recurrent_tensor_names(reverse)[k]);
        tensors[&name].data.iter().map(|&v| v as f64).collect()
    };
    reference::Layer {
        cell: s.cell,
        steps,
        input: s.input_size,
        hidden: s.hidden,
        directions: s
            .directions()
            .iter()
            .map(|&reverse| Direction {
                reverse,
                w_ih: get(reverse, 0),
                w_hh: get(reverse, 1),
                b_ih: get(reverse, 2),
                b_hh: get(reverse, 3),
            })
            .collect(),
    }
}

/// The fast layer's training forward and backward pass: output, every
/// parameter's gradient (in `params_mut` order), d(input).
pub(super) struct Run {
    pub out: Vec<f32>,
    pub grads: Vec<Vec<f32>>,
    pub d_input: Vec<f32>,
}

pub(super) fn run_on(
    kernels: Kernels,
    layer: &mut RecurrentLayer,
    x: &[f32],
    batch: usize,
    d_out: &[f32],
    want_dx: bool,
) -> Run {
    let mut rng = SplitMix64::new(0);
    let mut out = Vec::new();
    let mut pass = Pass {
        kernels,
        training: Some(&mut rng),
    };
    layer.forward(&mut pass, x, batch, &mut out);
    let mut d_input = Vec::new();
    layer.backward(kernels, d_out, batch, want_dx.then_some(&mut d_input));
    let grads = layer
        .params_mut()
        .into_iter()
        .map(|p| p.grad.clone())
        .collect();
    Run {
        out,
        grads,
        d_input,
    }
}

/// [`run_on`] with the best kernels this machine runs.
pub(super) fn run(
    layer: &mut RecurrentLayer,
    x: &[f32],
    batch: usize,
    d_out: &[f32],
    want_dx: bool,
) -> Run {
    run_on(Kernels::best(), layer, x, batch, d_out, want_dx)
}

/// The reference's output, gradients (in `params_mut` order) and d(input)
/// over a batch, each window's gradients summed in f64.
pub(super) fn reference_run(
    r: &reference::Layer,
    x: &[f32],
    batch: usize,
    d_out: &[f32],
) -> (Vec<f64>, Vec<Vec<f64>>, Vec<f64>) {
    let window = r.steps * r.input;
    let width = r.hidden * r.directions.len();
    let (mut out, mut grads, mut dx) = (Vec::new(), Vec::<Vec<f64>>::new(), Vec::new());
    for w in 0..batch {
        let xw: Vec<f64> = x[w * window..(w + 1) * window]
            .iter()
            .map(|&v| v as f64)
            .collect();
        let dw: Vec<f64> = d_out[w * width..(w + 1) * width]
            .iter()
            .map(|&v| v as f64)
            .collect();
        out.extend(r.forward(&xw));
        let (g, d) = r.backward(&xw, &dw);
        let flat: Vec<Vec<f64>> = g.into_iter().flatten().collect();
        if grads.is_empty() {
            grads = flat;
        } else {
            for (acc, v) in grads.iter_mut().zip(flat) {
                acc.iter_mut().zip(v).for_each(|(a, b)| *a += b);
            }
        }
        dx.extend(d);
    }
    (out, grads, dx)
}

/// Every value of `got` within `rel · max|want| + 1e-6` of `want`, where the
/// reference is not vanishingly small (so the check cannot pass on zeros).
pub(super) fn assert_close(what: &str, got: &[f32], want: &[f64], rel: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(
        scale > 1e-4,
        "{what}: the reference is ~0 ({scale:e}), the check would be empty"
    );
    let tol = rel * scale + 1e-6;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g as f64 - w).abs() <= tol,
            "{what}[{i}]: {g} vs {w} (tolerance {tol:e}, scale {scale:e})"
        );
    }
}

#[test]
fn reference_gradients_match_finite_differences() {
    let (steps, input, hidden, batch) = (5, 2, 3, 2);
    for (cell, bidirectional) in KINDS {
        let s = spec(cell, bidirectional, input, hidden);
        let tensors = random_tensors(&s, 0.9, 11);
        let base = reference_layer(&s, steps, &tensors);
        let mut rng = SplitMix64::new(12);
        let x: Vec<f64> = (0..batch * steps * input)
            .map(|_| rng.uniform_in(-2.0, 2.0))
            .collect();
        let width = s.output_features();
        let r: Vec<f64> = (0..batch * width)
            .map(|_| rng.uniform_in(-1.0, 1.0))
            .collect();
        let loss = |layer: &reference::Layer, x: &[f64]| -> f64 {
            (0..batch)
                .map(|w| {
                    let out = layer.forward(&x[w * steps * input..(w + 1) * steps * input]);
                    out.iter()
                        .zip(&r[w * width..])
                        .map(|(a, b)| a * b)
                        .sum::<f64>()
                })
                .sum()
        };
        let (mut grads, mut dx) = (Vec::<Vec<f64>>::new(), Vec::new());
        for w in 0..batch {
            let (g, d) = base.backward(
                &x[w * steps * input..(w + 1) * steps * input],
                &r[w * width..(w + 1) * width],
            );
            let flat: Vec<Vec<f64>> = g.into_iter().flatten().collect();
            if grads.is_empty() {
                grads = flat;
            } else {
                grads
                    .iter_mut()
                    .zip(flat)
                    .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(p, q)| *p += q));
            }
            dx.extend(d);
        }
        let eps = 1e-6;
        let check = |what: String, analytic: f64, plus: f64, minus: f64| {
            let numeric = (plus - minus) / (2.0 * eps);
            assert!(
                (analytic - numeric).abs() <= 1e-6 * (1.0 + numeric.abs()),
                "{cell} bidirectional={bidirectional} {what}: analytic {analytic} vs numeric {numeric}"
            );
        };
        for (k, analytic) in grads.iter().enumerate() {
            for (i, &a) in analytic.iter().enumerate() {
                let nudged = |delta: f64| {
                    let mut l = base.clone();
                    let d = &mut l.directions[k / 4];
                    let t = [&mut d.w_ih, &mut d.w_hh, &mut d.b_ih, &mut d.b_hh];
                    t.into_iter().nth(k % 4).expect("four tensors")[i] += delta;
                    loss(&l, &x)
                };
                check(format!("param {k}[{i}]"), a, nudged(eps), nudged(-eps));
            }
        }
        for (i, &a) in dx.iter().enumerate() {
            let nudged = |delta: f64| {
                let mut xs = x.clone();
                xs[i] += delta;
                loss(&base, &xs)
            };
            check(format!("input[{i}]"), a, nudged(eps), nudged(-eps));
        }
    }
}

/// The fast path against the reference on `steps × input` windows.
fn check_against_reference(
    kernels: Kernels,
    steps: usize,
    input: usize,
    hidden: usize,
    batch: usize,
    bound: f64,
    seed: u64,
) {
    for (cell, bidirectional) in KINDS {
        let s = spec(cell, bidirectional, input, hidden);
        let tensors = random_tensors(&s, bound, seed);
        let mut layer = RecurrentLayer::with_steps(&s, &tensors, steps).expect("layer");
        let mut rng = SplitMix64::new(seed + 1);
        let x = uniform(&mut rng, batch * steps * input, 2.0);
        let d_out = uniform(&mut rng, batch * s.output_features(), 1.0);
        let fast = run_on(kernels, &mut layer, &x, batch, &d_out, true);
        let (out, grads, dx) =
            reference_run(&reference_layer(&s, steps, &tensors), &x, batch, &d_out);
        let what = format!(
            "{cell} bidirectional={bidirectional} batch {batch} steps {steps} hidden {hidden} on {}",
            kernels.isa()
        );
        assert_close(&format!("{what} output"), &fast.out, &out, 4e-6);
        for (k, (g, want)) in fast.grads.iter().zip(&grads).enumerate() {
            assert_close(
                &format!("{what} gradient of {}", tensor_label(&s, k)),
                g,
                want,
                1e-5,
            );
        }
        assert_close(&format!("{what} d_input"), &fast.d_input, &dx, 1e-5);
    }
}

fn tensor_label(s: &Recurrent, k: usize) -> String {
    recurrent_tensor_names(s.directions()[k / 4])[k % 4].clone()
}

#[test]
fn fast_path_matches_reference_on_small_shapes() {
    // 7 windows: a full group and a partial one; 70 hidden units: two
    // hidden-unit panels and gate rows across five panels.
    let best = Kernels::best();
    check_against_reference(best, 5, 2, 3, 7, 0.9, 21);
    check_against_reference(best, 4, 3, 70, 2, 0.3, 22);
}

#[test]
fn fast_path_matches_reference_on_real_shapes() {
    for (batch, seed) in [(1, 31), (3, 32), (16, 33)] {
        check_against_reference(
            Kernels::best(),
            WINDOW_SAMPLES,
            AXES,
            RECURRENT_HIDDEN,
            batch,
            0.4,
            seed,
        );
    }
}

#[test]
fn every_isa_matches_reference() {
    let isas = [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Portable];
    let kernels: Vec<Kernels> = isas.into_iter().filter_map(Kernels::new).collect();
    assert!(kernels.iter().any(|k| k.isa() == Isa::Portable));
    for k in kernels {
        check_against_reference(k, WINDOW_SAMPLES, AXES, RECURRENT_HIDDEN, 2, 0.4, 34);
    }
}

#[test]
fn groups_cover_the_batch() {
    for batch in 1..=40 {
        let sizes = super::group_sizes(batch);
        assert_eq!(sizes.iter().sum::<usize>(), batch);
        assert!(
            sizes.iter().all(|&n| (1..=super::GROUP).contains(&n)),
            "{batch}: {sizes:?}"
        );
        assert!(
            sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1,
            "{batch}: {sizes:?}"
        );
    }
}

#[test]
fn evaluation_gives_the_training_output_and_keeps_nothing() {
    let s = spec(RecurrentCell::Lstm, true, AXES, RECURRENT_HIDDEN);
    let tensors = random_tensors(&s, 0.3, 41);
    let mut layer = RecurrentLayer::new(&s, &tensors).expect("layer");
    let mut rng = SplitMix64::new(42);
    let batch = 4;
    let x = uniform(&mut rng, batch * layer.input_len(), 2.0);
    let d_out = uniform(&mut rng, batch * layer.output_len(), 1.0);
    let trained = run(&mut layer, &x, batch, &d_out, false);
    let mut out = Vec::new();
    let mut pass = Pass {
        kernels: Kernels::best(),
        training: None,
    };
    layer.forward(&mut pass, &x, batch, &mut out);
    assert_eq!(out, trained.out);
    let backward = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        layer.backward(Kernels::best(), &d_out, batch, None);
    }));
    assert!(
        backward.is_err(),
        "a backward pass after evaluation must refuse"
    );
}

#[test]
fn bit_identical_across_pools_and_runs() {
    let batch = 16;
    for (cell, bidirectional) in [(RecurrentCell::Lstm, true), (RecurrentCell::Gru, false)] {
        let s = spec(cell, bidirectional, AXES, RECURRENT_HIDDEN);
        let tensors = random_tensors(&s, 0.4, 51);
        let mut rng = SplitMix64::new(52);
        let x = uniform(&mut rng, batch * WINDOW_SAMPLES * AXES, 2.0);
        let d_out = uniform(&mut rng, batch * s.output_features(), 1.0);
        let in_pool = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            pool.install(|| {
                let mut layer = RecurrentLayer::new(&s, &tensors).expect("layer");
                let first = run(&mut layer, &x, batch, &d_out, true);
                let again = run(&mut layer, &x, batch, &d_out, true);
                (first, again)
            })
        };
        let bits = |r: &Run| -> Vec<u32> {
            r.out
                .iter()
                .chain(r.grads.iter().flatten())
                .chain(&r.d_input)
                .map(|v| v.to_bits())
                .collect()
        };
        let (one, one_again) = in_pool(1);
        let (two, two_again) = in_pool(2);
        assert!(one.grads.iter().flatten().any(|&g| g != 0.0));
        assert_eq!(bits(&one), bits(&one_again), "{cell}: a second run differs");
        assert_eq!(bits(&one), bits(&two), "{cell}: 1 and 2 threads differ");
        assert_eq!(
            bits(&two),
            bits(&two_again),
            "{cell}: a second run on 2 threads differs"
        );
    }
}

#[test]
fn tensors_round_trip_and_bad_tensors_are_named() {
    for (cell, bidirectional) in KINDS {
        let s = spec(cell, bidirectional, AXES, RECURRENT_HIDDEN);
        let tensors = random_tensors(&s, 0.2, 61);
        let layer = RecurrentLayer::new(&s, &tensors).expect("layer");
        assert_eq!(layer.tensors(), tensors);
        assert_eq!(layer.input_len(), WINDOW_SAMPLES * AXES);
        assert_eq!(layer.output_len(), s.output_features());
    }
    let s = spec(RecurrentCell::Gru, true, AXES, RECURRENT_HIDDEN);
    let tensors = random_tensors(&s, 0.2, 62);
    let mut missing = tensors.clone();
    missing.remove("rnn.bias_hh_l0_reverse");
    let e = RecurrentLayer::new(&s, &missing)
        .err()
        .expect("missing tensor")
        .to_string();
    assert!(e.contains("rnn.bias_hh_l0_reverse"), "{e}");
    let mut wrong = tensors;
    wrong.get_mut("rnn.weight_hh_l0").expect("present").shape = vec![30, 90];
    let e = RecurrentLayer::new(&s, &wrong)
        .err()
        .expect("wrong shape")
        .to_string();
    assert!(
        e.contains("rnn.weight_hh_l0") && e.contains("[90, 30]"),
        "{e}"
    );
}

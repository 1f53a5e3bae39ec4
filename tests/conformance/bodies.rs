//! The test bodies every backend of the suite runs.

use std::sync::Arc;

use rlcnn::backend::{BatchOutputs, Precision};
use rlcnn::core::model::Architecture;
use rlcnn::core::model::AXES;
use rlcnn::core::window::{Rejection, WINDOW_VALUES};
use rlcnn::Localizer;

use super::fixtures::{Fixture, Routing};
use super::harness::{
    assert_conforms, outputs_of, run_backend, run_into, Agreement, BackendUnderTest, Kind,
};

/// Runs every instance of `backend` on `n` windows of `architecture`
/// routed as `routing` says, checks them against the reference, and
/// returns each instance's agreement.
fn check(
    backend: &BackendUnderTest,
    architecture: Architecture,
    n: usize,
    routing: Routing,
) -> Vec<Agreement> {
    let fixture = Fixture::of(architecture);
    let batch = fixture.batch(n, routing);
    let mut agreements = Vec::new();
    for (name, instance) in backend.instances(&fixture.weights) {
        let got = outputs_of(instance.as_ref(), fixture.shape, &batch.windows);
        let what = format!("{name}: {architecture} batch {n} {routing:?}");
        let a = assert_conforms(&what, &got, &batch.reference, backend.tolerance());
        assert_eq!(a.windows, n, "{what}");
        eprintln!("{what}: {a:?}");
        assert_reduced_precision_shows(backend, &what, &a);
        assert_distinct_windows_differ(&what, &got);
        agreements.push(a);
    }
    agreements
}

/// f16 and int8 must really round the weights: some output moves.
fn assert_reduced_precision_shows(backend: &BackendUnderTest, what: &str, a: &Agreement) {
    if backend.precision != Precision::F32 {
        assert!(
            a.max_logit_error > 0.0,
            "{what}: {} outputs equal the f64 reference's exactly",
            backend.precision.as_str()
        );
    }
}

/// Different windows get different answers (a backend repeating one
/// window's outputs would match a reference whose windows all agree).
fn assert_distinct_windows_differ(what: &str, got: &BatchOutputs) {
    for i in 1..got.len() {
        assert_ne!(
            got.window(i).root_logits,
            got.window(i - 1).root_logits,
            "{what}: windows {} and {i}",
            i - 1
        );
    }
}

/// RL-CNN at each of the entry's batch sizes, the upper and lower windows
/// in turn: every window on the leaf the reference chose.
pub fn batches_match_the_reference(backend: &BackendUnderTest) {
    assert!(!backend.batches.is_empty());
    for &n in backend.batches {
        for a in check(backend, Architecture::RlCnn, n, Routing::Mixed) {
            // The fixtures keep every window clear of the threshold (a
            // region may still differ on a near-tie of the leaf's top two).
            assert_eq!(
                (a.upper, a.lower),
                (n.div_ceil(2), n / 2),
                "batch {n}: {a:?}"
            );
        }
    }
}

/// RL-CNN routed all-up and all-down: the idle leaf's empty launch harmless.
pub fn routing_all_up_and_all_down(backend: &BackendUnderTest) {
    assert!(!backend.routed_batches.is_empty());
    for &n in backend.routed_batches {
        for routing in [Routing::AllUp, Routing::AllDown] {
            for a in check(backend, Architecture::RlCnn, n, routing) {
                let want = match routing {
                    Routing::AllUp => (n, 0),
                    _ => (0, n),
                };
                assert_eq!((a.upper, a.lower), want, "{routing:?} batch {n}: {a:?}");
            }
        }
    }
}

/// Each of the 7 architectures, single-stage ones writing no leaf.
pub fn every_architecture_matches_the_reference(backend: &BackendUnderTest) {
    let n = backend.architectures_batch;
    assert!(n > 0);
    for architecture in Architecture::ALL {
        for a in check(backend, architecture, n, Routing::Mixed) {
            if architecture.is_two_stage() {
                assert_eq!(a.upper + a.lower, n);
            } else {
                assert_eq!((a.upper, a.lower), (0, 0), "{architecture}: no leaf runs");
            }
        }
    }
}

/// Through the [`Localizer`], which checks windows before the backend
/// sees them: a window with a NaN and one with a value at the sensor's full
/// scale are rejected, naming the sample and axis, and the windows around
/// them get the reference's answers.
pub fn nan_and_clipped_windows_are_rejected(backend: &BackendUnderTest) {
    let fixture = Fixture::of(Architecture::RlCnn);
    let weights = Arc::new(fixture.weights.clone());
    let full_scale = [16.0f32; AXES];
    let mut recorded: Vec<f32> = crate::common::random_windows(5, 77)
        .iter()
        .flat_map(|w| w.values().to_vec())
        .collect();
    let (nan_at, clipped_at) = ((7, 4), (399, 2));
    recorded[WINDOW_VALUES + nan_at.0 * AXES + nan_at.1] = f32::NAN;
    recorded[3 * WINDOW_VALUES + clipped_at.0 * AXES + clipped_at.1] = -16.0;
    let placeholder = || {
        Err(Rejection::TooCloseToEdge {
            onset_sample: 0,
            recording_samples: 0,
        })
    };
    let answers = |localizer: &Localizer| {
        let mut out: Vec<_> = (0..5).map(|_| placeholder()).collect();
        localizer.localize_into(&recorded, &mut out).unwrap();
        out
    };
    let reference = Localizer::reference(weights.clone()).with_full_scale(full_scale);
    let want = answers(&reference);
    for (name, instance) in backend.instances(&weights) {
        let localizer = Localizer::new(weights.clone(), instance).with_full_scale(full_scale);
        let got = answers(&localizer);
        let (sample, axis) = nan_at;
        assert_eq!(got[1], Err(Rejection::NonFinite { sample, axis }), "{name}");
        let (sample, axis) = clipped_at;
        assert_eq!(got[3], Err(Rejection::Clipped { sample, axis }), "{name}");
        let tol = backend.tolerance();
        for i in [0, 2, 4] {
            let (g, w) = (got[i].as_ref().unwrap(), want[i].as_ref().unwrap());
            let within =
                |x: f32, y: f32| (x - y).abs() <= tol.probability_abs + tol.probability_rel;
            assert!(
                within(g.p_upper, w.p_upper),
                "{name}: window {i}: {g:?} vs {w:?}"
            );
            if g.group == w.group {
                for (x, y) in g.p_leaf.iter().zip(&w.p_leaf) {
                    assert!(within(*x, *y), "{name}: window {i}: {g:?} vs {w:?}");
                }
            }
        }
    }
}

/// The answers do not depend on the thread count, nor on which windows
/// share a batch: bit for bit against one thread and against one window at
/// a time (CPU backends; the GPU's kernels change with the batch size).
pub fn threads_and_batch_split_change_nothing(backend: &BackendUnderTest) {
    let one_thread = BackendUnderTest {
        kind: match backend.kind {
            Kind::Reference { .. } => Kind::Reference { threads: 1 },
            Kind::Cpu { .. } => Kind::Cpu { threads: 1 },
            Kind::Gpu { .. } => panic!("the GPU has no thread count"),
        },
        ..*backend
    };
    for architecture in [Architecture::RlCnn, Architecture::BiGru] {
        let fixture = Fixture::of(architecture);
        let batch = fixture.batch(13, Routing::Mixed);
        let baselines = one_thread.instances(&fixture.weights);
        for ((name, instance), (_, baseline)) in backend
            .instances(&fixture.weights)
            .into_iter()
            .zip(baselines)
        {
            let want = outputs_of(baseline.as_ref(), fixture.shape, &batch.windows);
            let got = outputs_of(instance.as_ref(), fixture.shape, &batch.windows);
            assert_eq!(got, want, "{name}: {architecture}: against one thread");
            // One window at a time, into the same buffers over and over.
            let mut single = BatchOutputs::new(fixture.shape);
            for (i, window) in batch.windows.chunks_exact(WINDOW_VALUES).enumerate() {
                run_into(instance.as_ref(), window, &mut single).unwrap();
                assert_eq!(single.window(0), got.window(i), "{name}: window {i} alone");
            }
        }
    }
}

/// A batch whose values are not whole windows, or whose output slices do
/// not fit it, is an error naming what is wrong, not a panic.
pub fn mismatched_buffers_are_errors(backend: &BackendUnderTest) {
    let fixture = Fixture::of(Architecture::Dcnn);
    let batch = fixture.batch(2, Routing::Mixed);
    for (name, instance) in backend.instances(&fixture.weights) {
        let mut out = BatchOutputs::new(fixture.shape);
        out.resize(3).unwrap();
        let err = run_backend(instance.as_ref(), &batch.windows, out.as_mut())
            .expect_err("2 windows into outputs for 3");
        assert!(err.to_string().contains("windows"), "{name}: {err}");
    }
}

//! Two-stage routing and window validation through the public API (CPU backend).

mod common;

use std::sync::Arc;

use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::Normalization;
use rlcnn::{Half, Localizer, Rejection, Scored, Window};

fn force_root(weights: &mut rlcnn::ModelWeights, bias: f32) {
    weights.tensor_mut("root.fc3.bias").unwrap().data[0] = bias;
}

#[test]
fn routing_runs_the_leaf_of_the_half_the_root_chose() {
    let windows = common::random_windows(5, 2);
    for (bias, half) in [(50.0, Half::Upper), (-50.0, Half::Lower)] {
        let mut w = common::random_weights(Architecture::RlCnn, 8);
        force_root(&mut w, bias);
        let w = Arc::new(w);
        let cpu = ReferenceBackend::new(w.clone());
        let outputs = common::run(&cpu, &windows);
        let leaf = cpu.run_stage(
            &w.model.leaves[half.leaf_index()],
            &windows.iter().collect::<Vec<_>>(),
        );
        for i in 0..outputs.len() {
            let out = outputs.window(i);
            assert_eq!(out.leaf_ran, Some(half.leaf_index()));
            assert_eq!(out.leaf_probabilities.len(), 4);
            for (a, b) in out.leaf_probabilities.iter().zip(&leaf[i * 4..i * 4 + 4]) {
                assert_eq!(*a, *b as f32);
            }
            let l = out.localization(&[4, 4]);
            assert_eq!(l.half(), Some(half));
            assert_eq!(l.region.half(), half);
        }
    }
}

#[test]
fn thread_count_does_not_change_results() {
    let w = Arc::new(common::random_weights(Architecture::RlCnn, 9));
    let windows = common::random_windows(7, 3);
    let one = common::run(&ReferenceBackend::with_threads(w.clone(), 1), &windows);
    let three = common::run(&ReferenceBackend::with_threads(w, 3), &windows);
    assert_eq!(one, three);
}

#[test]
fn non_finite_windows_are_rejected_and_the_rest_scored_in_order() {
    let w = Arc::new(common::random_weights(Architecture::RlCnn, 10));
    let localizer = Localizer::reference(w.clone());
    let mut windows = common::random_windows(4, 4);
    windows[1].values_mut()[0] = f32::INFINITY;
    windows[2].values_mut()[399 * 6 + 5] = f32::NAN;
    let alone = localizer.localize(vec![windows[3].clone()]).unwrap();
    let answers = localizer.localize(windows).unwrap();
    assert_eq!(answers.len(), 4);
    assert_eq!(answers[1], Err(Rejection::NonFinite { sample: 0, axis: 0 }));
    assert_eq!(
        answers[2],
        Err(Rejection::NonFinite {
            sample: 399,
            axis: 5
        })
    );
    assert!(answers[0].is_ok());
    assert_eq!(answers[3], alone[0]);
}

#[test]
fn recorded_normalization_is_applied_before_the_model() {
    let mut w = common::random_weights(Architecture::RlCnn, 11);
    let min = [-10.0, -8.0, -6.0, -4.0, -2.0, -1.0];
    let max = [10.0, 8.0, 6.0, 4.0, 2.0, 1.0];
    let raw = common::random_windows(3, 5);
    // Recorded values whose min-max normalization is exactly the raw windows.
    let recorded: Vec<Window> = raw
        .iter()
        .map(|win| {
            let v = win
                .values()
                .iter()
                .enumerate()
                .map(|(i, x)| (*x as f64 * (max[i % 6] - min[i % 6]) + min[i % 6]) as f32)
                .collect();
            Window::from_values(v).unwrap()
        })
        .collect();
    let plain = Localizer::reference(Arc::new(w.clone()))
        .localize(raw)
        .unwrap();
    w.metadata.normalization = Normalization::MinMax { min, max };
    let normalized = Localizer::reference(Arc::new(w))
        .localize(recorded)
        .unwrap();
    for (a, b) in plain.iter().zip(&normalized) {
        let (a, b) = (a.as_ref().unwrap(), b.as_ref().unwrap());
        assert!(
            (a.p_upper - b.p_upper).abs() < 1e-5,
            "{} vs {}",
            a.p_upper,
            b.p_upper
        );
        assert_eq!(a.region, b.region);
    }
}

#[test]
fn single_stage_baselines_localize_eight_regions() {
    let w = Arc::new(common::random_weights(Architecture::BnDcnn, 12));
    let outputs = common::run(&ReferenceBackend::new(w), &common::random_windows(3, 6));
    assert_eq!(outputs.len(), 3);
    for i in 0..outputs.len() {
        let out = outputs.window(i);
        let root = out.root_probabilities;
        assert_eq!(root.len(), 8);
        assert!(out.leaf_ran.is_none() && out.leaf_probabilities.is_empty());
        assert!((root.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let l = out.localization(&[4, 4]);
        let best = root.iter().cloned().fold(f32::MIN, f32::max);
        assert_eq!(root[l.region.index()], best);
        assert_eq!(l.p_region, best);
        assert!((l.p_upper - root[..4].iter().sum::<f32>()).abs() < 1e-7);
    }
}

#[test]
fn windows_reaching_full_scale_are_rejected_as_clipped() {
    let w = Arc::new(common::random_weights(Architecture::RlCnn, 13));
    let localizer = Localizer::reference(w).with_full_scale([0.99, 0.99, 0.99, 2.0, 2.0, 2.0]);
    let mut windows = common::random_windows(3, 7);
    for v in windows.iter_mut().flat_map(|w| w.values_mut().iter_mut()) {
        *v = v.min(0.98); // below full scale everywhere...
    }
    windows[1].values_mut()[10 * 6 + 2] = -0.99; // ...but one value on the limit (az)
    let answers = localizer.localize(windows).unwrap();
    assert!(answers[0].is_ok() && answers[2].is_ok());
    assert_eq!(
        answers[1],
        Err(Rejection::Clipped {
            sample: 10,
            axis: 2
        })
    );
}

/// One localizer driven from 4 threads at once gives every thread the same
/// answers as one thread alone, on the CPU backend and on the reference.
#[test]
fn four_threads_sharing_one_localizer_get_the_single_thread_answers() {
    let weights = Arc::new(common::random_weights(Architecture::RlCnn, 41));
    let windows = common::random_windows(8, 42);
    for localizer in [
        Localizer::cpu(weights.clone()).unwrap(),
        Localizer::reference(weights.clone()),
    ] {
        let alone = localizer.localize(windows.clone()).unwrap();
        let localizer = Arc::new(localizer);
        let per_thread: Vec<Vec<Scored>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..4)
                .map(|t| {
                    let (localizer, windows) = (localizer.clone(), &windows);
                    scope.spawn(move || {
                        // Each thread scores in its own order and batch size,
                        // several times, so the calls interleave.
                        let mut answers = vec![None; windows.len()];
                        for _ in 0..2 {
                            for chunk in (0..windows.len()).collect::<Vec<_>>().chunks(t + 1) {
                                let batch: Vec<Window> =
                                    chunk.iter().map(|&i| windows[i].clone()).collect();
                                for (&i, a) in chunk.iter().zip(localizer.localize(batch).unwrap())
                                {
                                    answers[i] = Some(a);
                                }
                            }
                        }
                        answers.into_iter().map(Option::unwrap).collect()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (t, answers) in per_thread.iter().enumerate() {
            assert_eq!(
                answers,
                &alone,
                "thread {t} of {}",
                localizer.backend().describe()
            );
        }
    }
}

/// The builder makes the backend on the localizer's own weights, with the
/// options it was given, and answers as a hand-assembled localizer does.
#[test]
fn the_builder_makes_the_backend_it_was_asked_for() {
    use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
    use rlcnn::backend::{BackendChoice, Precision};
    let weights = Arc::new(common::random_weights(Architecture::RlCnn, 43));
    let windows = common::random_windows(5, 44);
    let built = Localizer::builder(weights.clone())
        .backend(BackendChoice::Cpu)
        .threads(1)
        .precision(Precision::F16)
        .build()
        .unwrap();
    assert!(
        built.backend().describe().contains("1 threads, f16"),
        "{}",
        built.backend().describe()
    );
    let by_hand = Localizer::new(
        weights.clone(),
        Box::new(
            CpuBackend::with_options(
                &weights,
                CpuOptions {
                    threads: Some(1),
                    precision: Precision::F16,
                    isa: None,
                },
            )
            .unwrap(),
        ),
    );
    assert_eq!(
        built.localize(windows.clone()).unwrap(),
        by_hand.localize(windows.clone()).unwrap()
    );
    let reference = Localizer::builder(weights.clone())
        .backend(BackendChoice::Reference)
        .build()
        .unwrap();
    assert!(reference.backend().describe().starts_with("reference"));
    // Full scale reaches the localizer: a window at it is rejected.
    let clipping = Localizer::builder(weights)
        .backend(BackendChoice::Cpu)
        .full_scale([0.99; 6])
        .build()
        .unwrap();
    let mut loud = windows[0].clone();
    loud.values_mut()[7] = 0.995;
    assert!(matches!(
        clipping.localize(vec![loud]).unwrap()[0],
        Err(Rejection::Clipped { .. })
    ));
}

#[test]
fn localize_into_refuses_a_length_that_is_not_whole_windows() {
    let weights = Arc::new(common::random_weights(Architecture::RlCnn, 1));
    let localizer = Localizer::reference(weights);
    let mut out = vec![Err(Rejection::NonFinite { sample: 0, axis: 0 }); 2];
    let err = localizer
        .localize_into(&vec![0.5; rlcnn::core::window::WINDOW_VALUES + 6], &mut out)
        .unwrap_err();
    let message = err.to_string();
    assert!(
        message.contains("2406 values for 2 windows") && message.contains("4800"),
        "{message}"
    );
}

#[test]
fn a_localizer_thread_answers_submissions_without_blocking_the_caller() {
    use rlcnn::worker::LocalizerThread;
    use std::time::Duration;
    let weights = Arc::new(common::random_weights(Architecture::RlCnn, 4));
    let localizer = Arc::new(Localizer::reference(weights));
    let windows = common::random_windows(8, 21);
    let want = localizer.localize(windows.clone()).unwrap();
    let thread = LocalizerThread::spawn(localizer.clone()).unwrap();
    let flat: Vec<f32> = windows.iter().flat_map(|w| w.values().to_vec()).collect();
    let mut pending = thread.submit(flat.clone()).unwrap();
    assert_eq!(pending.windows(), 8);
    // The f64 reference takes far longer than this for 8 windows: the wait
    // ends with the typed error, and the work goes on.
    let err = pending.wait(Duration::ZERO).unwrap_err();
    assert!(matches!(err, rlcnn::Error::NotReady { .. }), "{err}");
    assert!(err.to_string().contains("8 window(s)"), "{err}");
    let done = pending.wait(Duration::from_secs(120)).unwrap();
    assert_eq!(done.answers.unwrap(), want);
    assert_eq!(done.windows, flat, "the buffer comes back");
    assert!(matches!(pending.poll(), Some(Err(rlcnn::Error::Worker(_)))));
    // poll() until done gives the same answers.
    let mut second = thread.submit(flat[..2400].to_vec()).unwrap();
    let done = loop {
        if let Some(done) = second.poll() {
            break done.unwrap();
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(done.answers.unwrap()[0], want[0]);
    let err = thread.submit(vec![0.0; 100]).unwrap_err();
    assert!(err.to_string().contains("100 values"), "{err}");
}

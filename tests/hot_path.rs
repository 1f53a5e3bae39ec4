//! The embedder's hot path: `Localizer::localize_one` and
//! `Localizer::localize_into` give the answers `Localizer::localize` gives,
//! and after warm-up allocate nothing on the native CPU backend with one
//! thread, counted by a global allocator. One test function, so that no
//! other test of this binary allocates while it counts.

mod common;

use std::sync::Arc;

use rlcnn::backend::{BackendChoice, Precision};
use rlcnn::core::model::Architecture;
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::{Localizer, Rejection, Scored};

use common::alloc::allocations_in;

#[global_allocator]
static GLOBAL: common::alloc::Counting = common::alloc::Counting;

fn placeholder() -> Scored {
    Err(Rejection::NonFinite { sample: 0, axis: 0 })
}

#[test]
fn hot_path_matches_localize_and_allocates_nothing_after_warm_up() {
    const BATCH: usize = 5;
    // Every localizer lives to the end: dropping one stops its pool's
    // thread, whose teardown allocates, on another thread, while the next
    // case counts (the counter sees every thread).
    let mut alive = Vec::new();
    for (architecture, precision) in [
        (Architecture::RlCnn, Precision::F32),
        (Architecture::RlCnn, Precision::Int8),
        (Architecture::Dcnn, Precision::F16),
        (Architecture::Gru, Precision::F32),
    ] {
        let weights = Arc::new(common::random_weights(architecture, 11));
        let localizer = Localizer::builder(weights)
            .backend(BackendChoice::Cpu)
            .threads(1)
            .precision(precision)
            .full_scale([3.0; 6])
            .build()
            .unwrap();
        let mut windows = common::random_windows(BATCH, 5);
        // One window of the batch is rejected (NaN), one clipped: their
        // slots get the reason, the others still their answers.
        windows[1].values_mut()[700] = f32::NAN;
        windows[3].values_mut()[13] = 3.5;
        let flat: Vec<f32> = windows
            .iter()
            .flat_map(|w| w.values().iter().copied())
            .collect();
        let expected = localizer.localize(windows.clone()).unwrap();
        assert!(matches!(expected[1], Err(Rejection::NonFinite { .. })));
        assert!(matches!(expected[3], Err(Rejection::Clipped { .. })));

        let mut out: Vec<Scored> = (0..BATCH).map(|_| placeholder()).collect();
        let first: &[f32; WINDOW_VALUES] = flat[..WINDOW_VALUES].try_into().unwrap();
        // Warm-up: the localizer's and the backend's buffers grow here.
        localizer.localize_into(&flat, &mut out).unwrap();
        localizer.localize_one(first).unwrap().unwrap();

        // The count covers every thread, so a thread of another part of the
        // process (an earlier localizer's pool finishing its start-up on a
        // loaded machine) can add to it: the least of three trials is taken.
        // An allocation on the hot path itself shows in every trial.
        let made = (0..3)
            .map(|_| {
                allocations_in(|| {
                    for _ in 0..20 {
                        localizer.localize_into(&flat, &mut out).unwrap();
                        let one = localizer.localize_one(first).unwrap();
                        assert_eq!(one, expected[0]);
                    }
                    // Smaller batches fit the buffers already grown.
                    localizer
                        .localize_into(&flat[..2 * WINDOW_VALUES], &mut out[..2])
                        .unwrap();
                    localizer.localize_into(&flat, &mut out).unwrap();
                })
            })
            .min()
            .unwrap();
        let label = format!("{architecture} {}", precision.as_str());
        assert_eq!(out, expected, "{label}: localize_into against localize");
        assert_eq!(
            made, 0,
            "{label}: {made} heap allocations in 22 hot-path calls after warm-up (least of 3 trials)"
        );
        alive.push(localizer);
    }
}

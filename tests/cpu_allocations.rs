//! After its first call, the native CPU backend allocates only the answers
//! it returns: one Vec of results and the per-window probability vectors.
//! The pool, the packed weights and every scratch buffer are built once.

mod common;

use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
use rlcnn::backend::{Backend, Precision};
use rlcnn::core::model::Architecture;

#[global_allocator]
static GLOBAL: common::alloc::Counting = common::alloc::Counting;

#[test]
fn inference_after_warm_up_allocates_only_its_answers() {
    // Every backend lives to the end: dropping one stops its pool's threads,
    // whose teardown allocates while the next case counts.
    let mut alive = Vec::new();
    for (architecture, precision) in [
        (Architecture::RlCnn, Precision::F32),
        (Architecture::RlCnn, Precision::Int8),
        (Architecture::BnDcnn, Precision::F16),
        (Architecture::BiLstm, Precision::F32),
    ] {
        let weights = common::random_weights(architecture, 2);
        let backend = CpuBackend::with_options(
            &weights,
            CpuOptions {
                threads: Some(2),
                precision,
                isa: None,
            },
        )
        .unwrap();
        let windows = common::random_windows(19, 4);
        backend.infer(&windows).unwrap(); // warm-up: buffers grow here
        for batch in [19usize, 1, 7] {
            let before = common::alloc::allocations();
            let outputs = backend.infer(&windows[..batch]).unwrap();
            let made = common::alloc::allocations() - before;
            // The result Vec, each window's root probabilities and logits
            // and, for two-stage models, its leaf's.
            let answers = 1 + batch * 2 * (1 + architecture.is_two_stage() as usize);
            assert_eq!(outputs.len(), batch);
            eprintln!(
                "{architecture} {} batch {batch}: {made} allocations",
                precision.as_str()
            );
            assert!(
                made <= answers,
                "{architecture} {} batch {batch}: {made} allocations, answers need {answers}",
                precision.as_str()
            );
        }
        alive.push(backend);
    }
}

//! After its first call, the native CPU backend allocates only the answers
//! it returns: one Vec of results and the per-window probability vectors.
//! The pool, the packed weights and every scratch buffer are built once.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
use rlcnn::backend::{Backend, Precision};
use rlcnn::core::model::Architecture;

/// Counts allocations on every thread (the pool's included).
struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn inference_after_warm_up_allocates_only_its_answers() {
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
            let before = ALLOCATIONS.load(Ordering::Relaxed);
            let outputs = backend.infer(&windows[..batch]).unwrap();
            let made = ALLOCATIONS.load(Ordering::Relaxed) - before;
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
    }
}

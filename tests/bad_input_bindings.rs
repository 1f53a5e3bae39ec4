//! What the Python module and the C API stand on, in the library and the
//! `rlcnn` binary: the end of a stream reports every collision the detector
//! found (one cut short included), waits take any timeout without a panic,
//! a batch too large for memory is an error, and one bound on CPU threads
//! (with 0 meaning every core) holds for the library, `--threads`, Python
//! and C alike. The bindings' own cases are in `python/tests/test_bad_input.py`
//! and `capi/tests/bad_input.rs`.

mod common;

use std::sync::Arc;
use std::time::Duration;

use common::bad_input::{gru_weights, score_cpu, write_recording};
use common::cli::{s, stderr};
use rlcnn::backend::{available_cores, cpu_threads, max_cpu_threads, BackendChoice};
use rlcnn::core::window::{Rejection, Sample};
use rlcnn::monitor::detector::{CausalDetector, DetectorParams};
use rlcnn::monitor::{wait_timeout_s, CollisionMonitor, Execution, MonitorEvent, MonitorOptions};
use rlcnn::{Error, Localizer, ModelWeights};

const SHIPPED: &str = "weights/rlcnn-case1.f16.safetensors";

fn shipped() -> Arc<ModelWeights> {
    Arc::new(ModelWeights::load(SHIPPED).expect("shipped weights load"))
}

fn localizer() -> Arc<Localizer> {
    Arc::new(
        Localizer::builder(shipped())
            .backend(BackendChoice::Cpu)
            .threads(1)
            .build()
            .unwrap(),
    )
}

/// Quiet noise with a hit from `onset` on for 100 samples (the doctest's
/// stream, which the detector finds to the sample).
fn stream(samples: usize, onset: usize) -> Vec<Sample> {
    (0..samples)
        .map(|t| {
            let noise = ((t * 7919) % 13) as f32 * 0.01;
            let hit = if (onset..onset + 100).contains(&t) {
                3.0
            } else {
                0.0
            };
            [noise + hit, 0.0, 9.81, 0.0, 0.0, 0.0]
        })
        .collect()
}

fn monitor(execution: Execution) -> CollisionMonitor {
    let options = MonitorOptions {
        execution,
        ..MonitorOptions::default()
    };
    CollisionMonitor::new(localizer(), options).unwrap()
}

/// Onsets of the collision events (localized, rejected or failed).
fn collision_onsets(events: &[MonitorEvent]) -> Vec<usize> {
    events
        .iter()
        .filter_map(|e| match e {
            MonitorEvent::Collision(c) => Some(c.onset_sample),
            MonitorEvent::LocalizationFailed { onset_sample, .. } => Some(*onset_sample),
            _ => None,
        })
        .collect()
}

/// The onsets the monitor's detector finds in `samples`.
fn detected_onsets(samples: &[Sample]) -> Vec<usize> {
    let mut detector = CausalDetector::new(
        DetectorParams::default(),
        MonitorOptions::default().noise_window_samples,
    )
    .unwrap();
    samples.iter().filter_map(|s| detector.push(s)).collect()
}

#[test]
fn case01_a_collision_the_stream_cut_short_comes_out_of_end_stream_with_its_reason() {
    // The hit starts at 560; the detector backtracks to where the
    // deviation left the noise, a sample or two before.
    let samples = stream(700, 560);
    let onsets = detected_onsets(&samples);
    let [onset] = onsets[..] else {
        panic!("one collision in the stream, found {onsets:?}")
    };
    assert!((557..=560).contains(&onset), "{onset}");
    for execution in [Execution::Thread, Execution::Inline] {
        let mut m = monitor(execution);
        let mut events = Vec::new();
        m.push(&samples, &mut events);
        m.wait(Duration::from_secs(10), &mut events).unwrap();
        assert_eq!(
            collision_onsets(&events),
            Vec::<usize>::new(),
            "{execution:?}"
        );
        assert!(!m.has_ended());
        m.end_stream(Duration::from_secs(10), &mut events);
        assert!(m.has_ended());
        let [MonitorEvent::Collision(hit)] = &events[..] else {
            panic!("{execution:?}: one collision event, got {events:?}");
        };
        assert_eq!(hit.onset_sample, onset);
        assert_eq!(
            hit.answer,
            Err(Rejection::TooCloseToEdge {
                onset_sample: onset,
                recording_samples: 700
            })
        );
        assert_eq!(hit.decision_latency, None);
        // Once reported, never again.
        let mut again = Vec::new();
        m.end_stream(Duration::from_secs(10), &mut again);
        assert!(again.is_empty(), "{again:?}");
    }
}

#[test]
fn case02_end_stream_with_no_time_left_still_reports_a_running_localization() {
    // The window completes in the last push; with a zero timeout its
    // localization may or may not be done, and either way it is reported
    // once (a localization, or a failure saying it was abandoned).
    for _ in 0..5 {
        let mut m = monitor(Execution::Thread);
        let mut events = Vec::new();
        m.push(&stream(1500 + 370, 1500), &mut events);
        m.end_stream(Duration::ZERO, &mut events);
        assert_eq!(collision_onsets(&events), vec![1500], "{events:?}");
        for event in &events {
            if let MonitorEvent::LocalizationFailed { error, .. } = event {
                assert!(error.to_string().contains("abandoned"), "{error}");
            }
        }
    }
    // finish is end_stream on a monitor that is done with: no error even so.
    let mut m = monitor(Execution::Thread);
    let mut events = Vec::new();
    m.push(&stream(1500 + 370, 1500), &mut events);
    events.extend(m.finish(Duration::ZERO).unwrap());
    assert_eq!(collision_onsets(&events), vec![1500], "{events:?}");
}

#[test]
fn case03_waits_take_any_timeout_and_the_bindings_timeouts_are_checked() {
    let mut m = monitor(Execution::Thread);
    let mut events = Vec::new();
    m.push(&stream(1500 + 370, 1500), &mut events);
    // Duration::MAX is past what an Instant holds: a wait without a limit.
    m.wait(Duration::MAX, &mut events).unwrap();
    assert_eq!(collision_onsets(&events), vec![1500]);
    m.end_stream(Duration::MAX, &mut events);
    for bad in [f64::NAN, -1.0, f64::INFINITY, 1e300, 86_400.5] {
        let err = wait_timeout_s(bad, "timeout_s").unwrap_err();
        assert!(matches!(err, Error::InvalidArgument(_)), "{bad}: {err}");
        assert!(err.to_string().contains("timeout_s"), "{err}");
    }
    assert_eq!(wait_timeout_s(0.0, "t").unwrap(), Duration::ZERO);
    assert_eq!(
        wait_timeout_s(86_400.0, "t").unwrap(),
        Duration::from_secs(86_400)
    );
}

#[test]
fn case04_one_bound_on_cpu_threads_and_zero_means_every_core() {
    let max = max_cpu_threads();
    assert!(max >= 4 * available_cores() && max >= 8);
    assert_eq!(cpu_threads(None).unwrap(), available_cores());
    assert_eq!(cpu_threads(Some(0)).unwrap(), available_cores());
    assert_eq!(cpu_threads(Some(max)).unwrap(), max);
    for choice in [
        BackendChoice::Cpu,
        BackendChoice::Reference,
        BackendChoice::Gpu,
        BackendChoice::Auto,
    ] {
        // Refused before any thread starts or any GPU is looked for.
        let err = Localizer::builder(shipped())
            .backend(choice)
            .threads(max + 1)
            .build()
            .err()
            .unwrap_or_else(|| panic!("{choice:?}: {} threads were taken", max + 1));
        assert!(
            matches!(err, Error::InvalidArgument(_)),
            "{choice:?}: {err}"
        );
        assert!(
            err.to_string().contains(&format!("from 1 to {max}")),
            "{err}"
        );
    }
    let every_core = format!("{} threads", available_cores());
    for choice in [BackendChoice::Cpu, BackendChoice::Reference] {
        let zero = Localizer::builder(shipped())
            .backend(choice)
            .threads(0)
            .build()
            .unwrap();
        let described = zero.backend().describe();
        assert!(described.contains(&every_core), "{choice:?}: {described}");
    }
}

#[test]
fn case05_threads_on_the_command_line_share_the_librarys_bound() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let rec = dir.path().join("rec.csv");
    write_recording(&rec, 3_000, &[1_000], 1);
    let out = dir.path().join("out.csv");
    let too_many = (max_cpu_threads() + 1).to_string();
    let o = score_cpu(
        &weights,
        &[
            "--input",
            s(&rec),
            "--output",
            s(&out),
            "--threads",
            &too_many,
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("--threads"), "{err}");
    assert!(
        err.contains(&format!("from 1 to {}", max_cpu_threads())),
        "{err}"
    );
    assert!(!out.exists());
    // 0: every core, as in Python and C.
    let o = score_cpu(
        &weights,
        &["--input", s(&rec), "--output", s(&out), "--threads", "0"],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(out.exists());
}

#[test]
fn case06_a_buffer_too_large_for_memory_is_an_error_not_an_abort() {
    // More than any address space holds: refused by the allocator at once.
    let mut buffer: Vec<f32> = Vec::new();
    let err = rlcnn::error::try_reserve_for(&mut buffer, usize::MAX / 8, "the test's windows")
        .unwrap_err();
    assert!(matches!(err, Error::OutOfMemory { .. }), "{err}");
    let message = err.to_string();
    assert!(message.contains("the test's windows"), "{message}");
    assert!(message.contains("out of memory"), "{message}");
}

//! The C entry points called as C would call them (through the rlib): bad
//! pointers and sizes are refused with a status and a message, batches give
//! one result per window, monitor events wait in a queue when the caller's
//! array is full, and the last error is per thread.

use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};

use rlcnn_c::*;

fn last_error() -> String {
    // SAFETY: rlcnn_last_error returns a live NUL-terminated string.
    unsafe { CStr::from_ptr(rlcnn_last_error()) }
        .to_string_lossy()
        .into_owned()
}

fn weights() -> CString {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../weights/rlcnn-case1.f16.safetensors"
    );
    CString::new(path).unwrap()
}

fn cpu_localizer() -> *mut RlcnnLocalizer {
    let mut options = rlcnn_options_default();
    options.backend = RlcnnBackend::Cpu as i32;
    options.threads = 1;
    let mut localizer = null_mut();
    // SAFETY: valid path, options and out pointer.
    let status = unsafe { rlcnn_localizer_new(weights().as_ptr(), &options, &mut localizer) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    localizer
}

#[test]
fn null_pointers_and_bad_options_are_refused_with_a_message() {
    // SAFETY (all calls): the pointers are null or valid, as each case says.
    unsafe {
        let mut localizer = null_mut();
        assert_eq!(
            rlcnn_localizer_new(null(), null(), &mut localizer),
            RlcnnStatus::InvalidArgument
        );
        assert!(last_error().contains("weights_path is NULL"));
        assert_eq!(
            rlcnn_localizer_new(weights().as_ptr(), null(), null_mut()),
            RlcnnStatus::InvalidArgument
        );
        let mut options = rlcnn_options_default();
        options.precision = 9;
        assert_eq!(
            rlcnn_localizer_new(weights().as_ptr(), &options, &mut localizer),
            RlcnnStatus::InvalidArgument
        );
        assert!(
            last_error().contains("options.precision is 9"),
            "{}",
            last_error()
        );
        assert!(localizer.is_null());
        // A path is any bytes (capi/tests/bad_input.rs loads one); an
        // adapter name must be UTF-8.
        let bad_utf8 = [0xffu8, 0xfe, 0];
        let mut options = rlcnn_options_default();
        options.adapter = bad_utf8.as_ptr().cast();
        assert_eq!(
            rlcnn_localizer_new(weights().as_ptr(), &options, &mut localizer),
            RlcnnStatus::InvalidArgument
        );
        assert!(last_error().contains("not UTF-8"));
        let mut result = std::mem::zeroed::<RlcnnResult>();
        assert_eq!(
            rlcnn_localize(null(), null(), 1, &mut result),
            RlcnnStatus::InvalidArgument
        );
        let localizer = cpu_localizer();
        assert_eq!(
            rlcnn_localize(localizer, null(), 1, &mut result),
            RlcnnStatus::InvalidArgument
        );
        // Nothing to do is no error, whatever the pointers.
        assert_eq!(
            rlcnn_localize(localizer, null(), 0, null_mut()),
            RlcnnStatus::Ok
        );
        let mut written = 7usize;
        assert_eq!(
            rlcnn_monitor_push(null_mut(), null(), 0, null_mut(), 0, &mut written),
            RlcnnStatus::InvalidArgument
        );
        rlcnn_localizer_free(localizer);
        rlcnn_localizer_free(null_mut());
        rlcnn_monitor_free(null_mut());
    }
}

#[test]
fn every_window_of_a_batch_gets_a_result_in_place() {
    let localizer = cpu_localizer();
    let n = 5;
    let mut windows: Vec<f32> = (0..n * RLCNN_WINDOW_VALUES)
        .map(|i| 0.02 * ((i % 97) as f32 / 97.0 - 0.5))
        .collect();
    windows[3 * RLCNN_WINDOW_VALUES + 6 * 10 + 2] = f32::INFINITY;
    // SAFETY: a zeroed RlcnnResult is a valid value (all-zero fields).
    let mut results = vec![unsafe { std::mem::zeroed::<RlcnnResult>() }; n];
    // SAFETY: n windows and n results.
    let status = unsafe { rlcnn_localize(localizer, windows.as_ptr(), n, results.as_mut_ptr()) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    for (i, r) in results.iter().enumerate() {
        if i == 3 {
            assert_eq!(r.rejection, RlcnnRejection::NonFinite);
            assert_eq!((r.sample, r.axis, r.region), (10, 2, -1));
        } else {
            assert_eq!(r.rejection, RlcnnRejection::None);
            assert!((0..8).contains(&r.region));
            assert_eq!(r.half, r.region / 4);
            let leaf_sum: f32 = r.p_leaf.iter().sum();
            assert!((leaf_sum - 1.0).abs() < 1e-4);
            assert_eq!(r.p_region, r.p_leaf[(r.region % 4) as usize]);
        }
    }
    // SAFETY: made by rlcnn_localizer_new, not used after.
    unsafe { rlcnn_localizer_free(localizer) };
}

#[test]
fn monitor_events_wait_in_a_queue_until_there_is_room() {
    let localizer = cpu_localizer();
    let mut monitor = null_mut();
    // SAFETY: a live localizer and a valid out pointer.
    let status = unsafe { rlcnn_monitor_new(localizer, 1, &mut monitor) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    // The localizer may go: the monitor holds its own reference.
    // SAFETY: made by rlcnn_localizer_new, not used after.
    unsafe { rlcnn_localizer_free(localizer) };
    // Quiet noise, one hit at sample 1 500, then quiet again.
    let samples: Vec<f32> = (0..3000usize)
        .flat_map(|t| {
            let noise = ((t * 7919) % 13) as f32 * 0.01;
            let hit = if (1500..1600).contains(&t) { 3.0 } else { 0.0 };
            [noise + hit, 0.0, 9.81, 0.0, 0.0, 0.0]
        })
        .collect();
    let mut written = 0usize;
    // SAFETY: 3 000 samples; no room for events (capacity 0, NULL).
    let status =
        unsafe { rlcnn_monitor_push(monitor, samples.as_ptr(), 3000, null_mut(), 0, &mut written) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    assert_eq!(written, 0, "no room: the event stays queued");
    // SAFETY: a zeroed event is a valid value.
    let mut events = vec![unsafe { std::mem::zeroed::<RlcnnEvent>() }; 4];
    // SAFETY: no samples; room for 4 events.
    let status =
        unsafe { rlcnn_monitor_wait(monitor, 10_000, events.as_mut_ptr(), 4, &mut written) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    assert_eq!(written, 1);
    let hit = events[0];
    assert_eq!(hit.onset_sample, 1500);
    assert_eq!(hit.localization_failed, 0);
    assert_eq!(hit.result.rejection, RlcnnRejection::None);
    assert!((0..8).contains(&hit.result.region));
    assert!(hit.decision_latency_ms >= 0.0);
    // SAFETY: made by rlcnn_monitor_new, not used after.
    unsafe { rlcnn_monitor_free(monitor) };
}

#[test]
fn the_last_error_belongs_to_the_thread_that_made_it() {
    // SAFETY: null pointers are refused, not dereferenced.
    let status = unsafe { rlcnn_localize(null(), null(), 1, null_mut()) };
    assert_eq!(status, RlcnnStatus::InvalidArgument);
    let here = last_error();
    let there = std::thread::spawn(last_error).join().unwrap();
    assert!(here.contains("localizer is NULL"));
    assert_eq!(there, "", "another thread has no error");
    // SAFETY: a static NUL-terminated string.
    let version = unsafe { CStr::from_ptr(rlcnn_version()) };
    assert_eq!(version.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
}

//! Misusing calls into the C API, made as C makes them (through the rlib):
//! a stream's end reports the collision it cut short, counts and timeouts
//! past what can be done get a status (never an abort or a panic), the
//! thread count has the library's bound, freed handles are refused, and
//! non-UTF-8 or folder weights paths are handled.

use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};

use rlcnn_c::*;

fn last_error() -> String {
    // SAFETY: rlcnn_last_error returns a live NUL-terminated string.
    unsafe { CStr::from_ptr(rlcnn_last_error()) }
        .to_string_lossy()
        .into_owned()
}

fn weights_path() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/rlcnn-case1.f16.safetensors")
}

fn c_path(path: &std::path::Path) -> CString {
    use std::os::unix::ffi::OsStrExt;
    CString::new(path.as_os_str().as_bytes()).unwrap()
}

fn new_localizer(path: &CString, threads: u32) -> (RlcnnStatus, *mut RlcnnLocalizer) {
    let mut options = rlcnn_options_default();
    options.backend = RlcnnBackend::Cpu as i32;
    options.threads = threads;
    let mut localizer = null_mut();
    // SAFETY: a NUL-terminated path, valid options and out pointer.
    let status = unsafe { rlcnn_localizer_new(path.as_ptr(), &options, &mut localizer) };
    (status, localizer)
}

fn cpu_localizer() -> *mut RlcnnLocalizer {
    let (status, localizer) = new_localizer(&c_path(&weights_path()), 1);
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    localizer
}

fn new_monitor(localizer: *const RlcnnLocalizer, inline: i32) -> *mut RlcnnMonitor {
    let mut monitor = null_mut();
    // SAFETY: a live localizer and a valid out pointer.
    let status = unsafe { rlcnn_monitor_new(localizer, inline, &mut monitor) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    monitor
}

/// `n` samples of quiet noise with a hit from `onset` on, flat.
fn stream(n: usize, onset: usize) -> Vec<f32> {
    (0..n)
        .flat_map(|t| {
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

fn zeroed_events(n: usize) -> Vec<RlcnnEvent> {
    // SAFETY: a zeroed event is a valid value (all-zero fields).
    vec![unsafe { std::mem::zeroed::<RlcnnEvent>() }; n]
}

#[test]
fn case01_finish_reports_the_collision_the_stream_cut_short() {
    let localizer = cpu_localizer();
    for inline in [0, 1] {
        let monitor = new_monitor(localizer, inline);
        let samples = stream(700, 560);
        let mut events = zeroed_events(4);
        let mut written = 9usize;
        // SAFETY (all calls): 700 samples; room for 4 events.
        unsafe {
            let status = rlcnn_monitor_push(
                monitor,
                samples.as_ptr(),
                700,
                events.as_mut_ptr(),
                4,
                &mut written,
            );
            assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
            assert_eq!(written, 0);
            let status = rlcnn_monitor_wait(monitor, 10_000, events.as_mut_ptr(), 4, &mut written);
            assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
            assert_eq!(
                written, 0,
                "wait reports no collision whose window is filling"
            );
            let status =
                rlcnn_monitor_finish(monitor, 10_000, events.as_mut_ptr(), 4, &mut written);
            assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
            assert_eq!(written, 1, "inline {inline}");
            let hit = events[0];
            // The hit starts at 560; the detector backtracks a sample or two.
            assert!(
                (557..=560).contains(&hit.onset_sample),
                "{}",
                hit.onset_sample
            );
            assert_eq!(hit.localization_failed, 0);
            assert_eq!(hit.result.rejection, RlcnnRejection::TooCloseToEdge);
            assert_eq!(
                (hit.result.sample, hit.result.region),
                (hit.onset_sample, -1)
            );
            assert_eq!(hit.decision_latency_ms, -1.0);
            // The stream has ended: more samples are refused, draining is not.
            let status =
                rlcnn_monitor_push(monitor, samples.as_ptr(), 1, null_mut(), 0, &mut written);
            assert_eq!(status, RlcnnStatus::InvalidArgument);
            assert!(
                last_error().contains("rlcnn_monitor_finish was called"),
                "{}",
                last_error()
            );
            let status =
                rlcnn_monitor_push(monitor, null(), 0, events.as_mut_ptr(), 4, &mut written);
            assert_eq!(status, RlcnnStatus::Ok);
            assert_eq!(written, 0, "finish again reports nothing new");
            rlcnn_monitor_free(monitor);
        }
    }
    // SAFETY: made by rlcnn_localizer_new, not used after.
    unsafe { rlcnn_localizer_free(localizer) };
}

#[test]
fn case02_a_count_beyond_memory_is_a_status_not_an_abort() {
    let localizer = cpu_localizer();
    let window = vec![0.5f32; RLCNN_WINDOW_VALUES];
    // SAFETY: a zeroed result is a valid value.
    let mut result = unsafe { std::mem::zeroed::<RlcnnResult>() };
    // SAFETY (both calls): the counts are refused before either array is read.
    unsafe {
        // Its windows would be more bytes than an address space holds.
        let status = rlcnn_localize(localizer, window.as_ptr(), usize::MAX / 2400, &mut result);
        assert_eq!(status, RlcnnStatus::InvalidArgument);
        assert!(last_error().contains("too large"), "{}", last_error());
        // 2⁴⁴ windows: a size that exists, whose answers (some 700 TB) no
        // allocator gives.
        let status = rlcnn_localize(localizer, window.as_ptr(), 1 << 44, &mut result);
        assert_eq!(status, RlcnnStatus::OutOfMemory, "{}", last_error());
        assert!(last_error().contains("out of memory"), "{}", last_error());
        // The localizer still works.
        let status = rlcnn_localize(localizer, window.as_ptr(), 1, &mut result);
        assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
        rlcnn_localizer_free(localizer);
    }
}

#[test]
fn case03_timeouts_past_a_day_are_refused_without_a_panic() {
    let localizer = cpu_localizer();
    let monitor = new_monitor(localizer, 0);
    let mut written = 0usize;
    // SAFETY (all calls): a live monitor; no events asked for.
    unsafe {
        for call in [rlcnn_monitor_wait, rlcnn_monitor_finish] {
            let status = call(monitor, u64::MAX, null_mut(), 0, &mut written);
            assert_eq!(status, RlcnnStatus::InvalidArgument, "{}", last_error());
            assert!(last_error().contains("timeout_ms"), "{}", last_error());
            let status = call(monitor, 86_400_001, null_mut(), 0, &mut written);
            assert_eq!(status, RlcnnStatus::InvalidArgument);
        }
        let status = rlcnn_monitor_wait(monitor, 86_400_000, null_mut(), 0, &mut written);
        assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
        rlcnn_monitor_free(monitor);
        rlcnn_localizer_free(localizer);
    }
}

#[test]
fn case04_threads_have_the_librarys_bound_and_zero_is_every_core() {
    let path = c_path(&weights_path());
    let max = rlcnn::backend::max_cpu_threads() as u32;
    for threads in [max + 1, 1_000_000, u32::MAX] {
        let (status, localizer) = new_localizer(&path, threads);
        assert_eq!(status, RlcnnStatus::InvalidArgument, "{threads}");
        assert!(localizer.is_null());
        assert!(
            last_error().contains(&format!("from 1 to {max}")),
            "{}",
            last_error()
        );
    }
    for threads in [0, max] {
        let (status, localizer) = new_localizer(&path, threads);
        assert_eq!(status, RlcnnStatus::Ok, "{threads}: {}", last_error());
        // SAFETY: made by rlcnn_localizer_new, not used after.
        unsafe { rlcnn_localizer_free(localizer) };
    }
}

#[test]
fn case05_freed_and_mistaken_handles_are_refused_and_a_second_free_does_nothing() {
    let localizer = cpu_localizer();
    let monitor = new_monitor(localizer, 1);
    let window = vec![0.5f32; RLCNN_WINDOW_VALUES];
    // SAFETY: a zeroed result is a valid value.
    let mut result = unsafe { std::mem::zeroed::<RlcnnResult>() };
    let mut written = 0usize;
    // SAFETY (all calls): each handle is checked against the live ones
    // before it is used; the freed ones are never dereferenced.
    unsafe {
        // A monitor passed where a localizer goes, and the other way round.
        let status = rlcnn_localize(monitor.cast(), window.as_ptr(), 1, &mut result);
        assert_eq!(status, RlcnnStatus::InvalidArgument);
        assert!(
            last_error().contains("not a live localizer handle"),
            "{}",
            last_error()
        );
        let status = rlcnn_monitor_push(localizer.cast(), null(), 0, null_mut(), 0, &mut written);
        assert_eq!(status, RlcnnStatus::InvalidArgument);
        assert!(
            last_error().contains("not a live monitor handle"),
            "{}",
            last_error()
        );
        rlcnn_monitor_free(monitor);
        rlcnn_localizer_free(localizer);
        let status = rlcnn_localize(localizer, window.as_ptr(), 1, &mut result);
        assert_eq!(status, RlcnnStatus::InvalidArgument);
        assert!(last_error().contains("freed already"), "{}", last_error());
        let status = rlcnn_monitor_wait(monitor, 0, null_mut(), 0, &mut written);
        assert_eq!(status, RlcnnStatus::InvalidArgument);
        let mut another = null_mut();
        let status = rlcnn_monitor_new(localizer, 0, &mut another);
        assert_eq!(status, RlcnnStatus::InvalidArgument);
        assert!(another.is_null());
        // Freed twice: nothing happens.
        rlcnn_monitor_free(monitor);
        rlcnn_localizer_free(localizer);
    }
}

#[test]
fn case06_a_weights_path_that_is_not_utf8_loads_and_a_folder_is_refused_by_name() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let odd = dir
        .path()
        .join(std::ffi::OsStr::from_bytes(b"w\xff\xfe.safetensors"));
    std::fs::copy(weights_path(), &odd).unwrap();
    let (status, localizer) = new_localizer(&c_path(&odd), 1);
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    // SAFETY: made by rlcnn_localizer_new, not used after.
    unsafe { rlcnn_localizer_free(localizer) };
    let folder = dir.path().join("weights.safetensors");
    std::fs::create_dir(&folder).unwrap();
    let (status, localizer) = new_localizer(&c_path(&folder), 1);
    assert_eq!(status, RlcnnStatus::BadInput);
    assert!(localizer.is_null());
    assert!(
        last_error().contains("weights.safetensors"),
        "{}",
        last_error()
    );
}

#[test]
fn case07_nan_samples_in_a_collision_window_give_its_event_a_reason() {
    let localizer = cpu_localizer();
    let monitor = new_monitor(localizer, 1);
    let mut samples = stream(3000, 1500);
    samples[1600 * RLCNN_AXES + 4] = f32::NAN;
    let mut events = zeroed_events(4);
    let mut written = 0usize;
    // SAFETY: 3 000 samples, room for 4 events.
    unsafe {
        let status = rlcnn_monitor_push(
            monitor,
            samples.as_ptr(),
            3000,
            events.as_mut_ptr(),
            4,
            &mut written,
        );
        assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
        assert_eq!(written, 1);
        assert_eq!(events[0].onset_sample, 1500);
        assert_eq!(events[0].result.rejection, RlcnnRejection::NonFinite);
        assert_eq!(events[0].result.axis, 4);
        rlcnn_monitor_free(monitor);
        rlcnn_localizer_free(localizer);
    }
}

#[test]
fn case08_several_threads_pushing_into_one_monitor_take_turns() {
    let localizer = cpu_localizer();
    let monitor = new_monitor(localizer, 1) as usize;
    let samples = stream(4000, 1500);
    std::thread::scope(|scope| {
        for part in samples.chunks(1000 * RLCNN_AXES) {
            scope.spawn(move || {
                let mut events = zeroed_events(8);
                let mut written = 0usize;
                for chunk in part.chunks(10 * RLCNN_AXES) {
                    // SAFETY: a live monitor; the chunk's samples; room for 8.
                    let status = unsafe {
                        rlcnn_monitor_push(
                            monitor as *mut RlcnnMonitor,
                            chunk.as_ptr(),
                            chunk.len() / RLCNN_AXES,
                            events.as_mut_ptr(),
                            8,
                            &mut written,
                        )
                    };
                    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
                }
            });
        }
    });
    // SAFETY: made by the _new calls, not used after.
    unsafe {
        rlcnn_monitor_free(monitor as *mut RlcnnMonitor);
        rlcnn_localizer_free(localizer);
    }
}

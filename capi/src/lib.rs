//! rlcnn's C ABI, thin over the Rust library: a localizer made from a
//! weights file, batch localization into caller-owned arrays, a collision
//! monitor fed IMU samples, and the last error as a string.
//!
//! The rules every entry point keeps:
//! - Handles are opaque pointers made by `*_new` and released by `*_free`;
//!   no Rust type crosses the boundary, only `#[repr(C)]` plain data.
//! - Every call returns an [`RlcnnStatus`]; on anything but `RLCNN_STATUS_OK`
//!   [`rlcnn_last_error`] gives the message (per thread).
//! - No panic unwinds into C: each body runs under `catch_unwind`, and a
//!   panic becomes `RLCNN_STATUS_PANIC` with its message.
//! - Null pointers and sizes are checked before use.
//!
//! The header, `capi/include/rlcnn.h`, is generated from this file by
//! cbindgen (`capi/cbindgen.toml`).

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rlcnn::backend::{BackendChoice, Precision};
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::monitor::Execution;
use rlcnn::{
    CollisionMonitor, Half, Localization, Localizer, MonitorEvent, MonitorOptions, Rejection,
    Scored,
};

/// Values in one window: 400 samples × 6 axes, sample-major.
pub const RLCNN_WINDOW_VALUES: usize = 2400;
/// Axes per sample: ax, ay, az, gx, gy, gz.
pub const RLCNN_AXES: usize = 6;

const _: () = assert!(RLCNN_WINDOW_VALUES == WINDOW_VALUES);

/// What a call returned.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RlcnnStatus {
    /// Done.
    Ok = 0,
    /// A null pointer, a bad size or a bad option; nothing was done.
    InvalidArgument = 1,
    /// The weights or another file could not be read or are not valid.
    BadInput = 2,
    /// The GPU failed, timed out or was lost, or no adapter was found.
    Device = 3,
    /// A bug in rlcnn: it panicked (the message says where).
    Panic = 4,
}

/// Which backend runs the network.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RlcnnBackend {
    /// A hardware GPU when there is one, else the native CPU backend.
    Auto = 0,
    /// The native CPU backend.
    Cpu = 1,
    /// The GPU (wgpu): any adapter, software ones included when named.
    Gpu = 2,
    /// The f64 reference (slow; for checks).
    Reference = 3,
}

/// How the dense weights are stored.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RlcnnPrecision {
    /// f32 everywhere.
    F32 = 0,
    /// Every dense layer in f16.
    F16 = 1,
    /// fc1 in int8 with a scale per row.
    Int8 = 2,
}

/// How to build a localizer; start from `rlcnn_options_default()`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RlcnnOptions {
    /// Which backend: an `RlcnnBackend` value (an int, so that a value out
    /// of range is an error, not undefined behaviour).
    pub backend: i32,
    /// Dense weight storage: an `RlcnnPrecision` value.
    pub precision: i32,
    /// NUL-terminated part of the GPU adapter's name, or NULL for any.
    pub adapter: *const c_char,
    /// Windows per GPU submission; 0: the default (256).
    pub max_batch: u32,
    /// Threads of the CPU backends; 0: every core.
    pub threads: u32,
}

/// Why a window got no localization.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RlcnnRejection {
    /// Scored: the localization fields hold the answer.
    None = 0,
    /// A NaN or infinite value (at `sample`, `axis`).
    NonFinite = 1,
    /// A value at the sensor's full scale (at `sample`, `axis`).
    Clipped = 2,
    /// The collision is too close to the stream's start or end for a whole window.
    TooCloseToEdge = 3,
}

/// One window's answer.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlcnnResult {
    /// `RLCNN_REJECTION_NONE` when scored; else why not, and the other
    /// fields but `sample` and `axis` are zero (region -1).
    pub rejection: RlcnnRejection,
    /// Rejected: the first bad value's sample (or the onset); else 0.
    pub sample: u64,
    /// Rejected for a value: its axis (0–5); else -1.
    pub axis: i32,
    /// P(upper half), the root's output.
    pub p_upper: f32,
    /// The half: 0 upper, 1 lower.
    pub half: i32,
    /// The leaf's four region probabilities, in region order within the half.
    pub p_leaf: [f32; 4],
    /// The region, 0 (R1) to 7 (R8); -1 when rejected.
    pub region: i32,
    /// Probability of `region` within its leaf.
    pub p_region: f32,
}

/// One collision the monitor found.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlcnnEvent {
    /// The onset, counted in samples pushed since the monitor started.
    pub onset_sample: u64,
    /// The onset in seconds since the first sample.
    pub onset_time_s: f64,
    /// 1 when the backend failed on the window (the error is in
    /// `rlcnn_last_error` after the call that returned it); `result` is
    /// then a rejection-free zero answer with region -1.
    pub localization_failed: i32,
    /// The localization, or why there is none.
    pub result: RlcnnResult,
    /// From the push that completed the window to the answer, milliseconds;
    /// -1 for a window the stream's end cut short.
    pub decision_latency_ms: f64,
}

/// A localizer (opaque).
pub struct RlcnnLocalizer {
    localizer: Arc<Localizer>,
    /// Kept between calls so a batch call allocates nothing once it has
    /// seen a batch size.
    answers: Mutex<Vec<Scored>>,
}

/// A collision monitor (opaque).
pub struct RlcnnMonitor {
    monitor: CollisionMonitor,
    /// Events found but not yet handed over (a caller's array was full).
    queued: std::collections::VecDeque<RlcnnEvent>,
    scratch: Vec<MonitorEvent>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(message: &str) {
    let text = CString::new(message.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = text);
}

fn status_of(error: &rlcnn::Error) -> RlcnnStatus {
    use rlcnn::Error as E;
    match error {
        E::InvalidArgument(_) => RlcnnStatus::InvalidArgument,
        E::Gpu(_) | E::NoAdapter(_) | E::GpuTimeout { .. } | E::DeviceLost { .. } => {
            RlcnnStatus::Device
        }
        _ => RlcnnStatus::BadInput,
    }
}

/// Runs `body`, turning errors and panics into a status and the last error.
fn guarded(body: impl FnOnce() -> Result<(), (RlcnnStatus, String)>) -> RlcnnStatus {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => RlcnnStatus::Ok,
        Ok(Err((status, message))) => {
            set_error(&message);
            status
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_error(&format!("rlcnn panicked (a bug; please report it): {what}"));
            RlcnnStatus::Panic
        }
    }
}

fn invalid(message: impl Into<String>) -> (RlcnnStatus, String) {
    (RlcnnStatus::InvalidArgument, message.into())
}

fn failed(error: rlcnn::Error) -> (RlcnnStatus, String) {
    (status_of(&error), error.to_string())
}

/// A result with no answer and no rejection (region -1).
fn no_answer() -> RlcnnResult {
    RlcnnResult {
        rejection: RlcnnRejection::None,
        sample: 0,
        axis: -1,
        p_upper: 0.0,
        half: 0,
        p_leaf: [0.0; 4],
        region: -1,
        p_region: 0.0,
    }
}

fn result_of(answer: &Scored) -> RlcnnResult {
    let empty = no_answer();
    match answer {
        Ok(Localization {
            p_upper,
            half,
            p_leaf,
            region,
            p_region,
        }) => RlcnnResult {
            p_upper: *p_upper,
            half: match half {
                Half::Upper => 0,
                Half::Lower => 1,
            },
            p_leaf: *p_leaf,
            region: region.index() as i32,
            p_region: *p_region,
            ..empty
        },
        Err(Rejection::NonFinite { sample, axis }) => RlcnnResult {
            rejection: RlcnnRejection::NonFinite,
            sample: *sample as u64,
            axis: *axis as i32,
            ..empty
        },
        Err(Rejection::Clipped { sample, axis }) => RlcnnResult {
            rejection: RlcnnRejection::Clipped,
            sample: *sample as u64,
            axis: *axis as i32,
            ..empty
        },
        Err(Rejection::TooCloseToEdge { onset_sample, .. }) => RlcnnResult {
            rejection: RlcnnRejection::TooCloseToEdge,
            sample: *onset_sample as u64,
            ..empty
        },
    }
}

/// The options a localizer gets unless told otherwise: auto backend, f32,
/// any adapter, default batch, every core.
#[no_mangle]
pub extern "C" fn rlcnn_options_default() -> RlcnnOptions {
    RlcnnOptions {
        backend: RlcnnBackend::Auto as i32,
        precision: RlcnnPrecision::F32 as i32,
        adapter: std::ptr::null(),
        max_batch: 0,
        threads: 0,
    }
}

/// rlcnn's version, a static NUL-terminated string.
#[no_mangle]
pub extern "C" fn rlcnn_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The message of the last call on this thread that did not return
/// `RLCNN_STATUS_OK` (empty if none). Valid until the next rlcnn call on
/// this thread.
#[no_mangle]
pub extern "C" fn rlcnn_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// # Safety
/// `text` is NULL or a NUL-terminated string.
unsafe fn optional_str(
    text: *const c_char,
    what: &str,
) -> Result<Option<String>, (RlcnnStatus, String)> {
    if text.is_null() {
        return Ok(None);
    }
    // SAFETY: the caller passes a NUL-terminated string (see above).
    let s = unsafe { CStr::from_ptr(text) };
    s.to_str()
        .map(|s| Some(s.to_string()))
        .map_err(|_| invalid(format!("{what} is not UTF-8")))
}

/// Loads the weights at `weights_path` and builds a localizer on the backend
/// `options` names (NULL: `rlcnn_options_default()`), into `*out`.
///
/// # Safety
/// `weights_path` is a NUL-terminated path; `options` is NULL or points to
/// an `RlcnnOptions` whose `adapter` is NULL or NUL-terminated; `out` is a
/// valid pointer to write the handle to.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_localizer_new(
    weights_path: *const c_char,
    options: *const RlcnnOptions,
    out: *mut *mut RlcnnLocalizer,
) -> RlcnnStatus {
    guarded(|| {
        if out.is_null() {
            return Err(invalid("rlcnn_localizer_new: out is NULL"));
        }
        // SAFETY: checked non-null; the caller owns the slot.
        unsafe { *out = std::ptr::null_mut() };
        // SAFETY: the caller passes a NUL-terminated string or NULL.
        let path = unsafe { optional_str(weights_path, "the weights path") }?
            .ok_or_else(|| invalid("rlcnn_localizer_new: weights_path is NULL"))?;
        let options = if options.is_null() {
            rlcnn_options_default()
        } else {
            // SAFETY: checked non-null; points to an RlcnnOptions.
            unsafe { *options }
        };
        // SAFETY: the caller passes a NUL-terminated string or NULL.
        let adapter = unsafe { optional_str(options.adapter, "the adapter name") }?;
        let backend = match options.backend {
            b if b == RlcnnBackend::Auto as i32 => BackendChoice::Auto,
            b if b == RlcnnBackend::Cpu as i32 => BackendChoice::Cpu,
            b if b == RlcnnBackend::Gpu as i32 => BackendChoice::Gpu,
            b if b == RlcnnBackend::Reference as i32 => BackendChoice::Reference,
            other => {
                return Err(invalid(format!(
                    "options.backend is {other}; expected an RlcnnBackend (0 to 3)"
                )))
            }
        };
        let precision = match options.precision {
            p if p == RlcnnPrecision::F32 as i32 => Precision::F32,
            p if p == RlcnnPrecision::F16 as i32 => Precision::F16,
            p if p == RlcnnPrecision::Int8 as i32 => Precision::Int8,
            other => {
                return Err(invalid(format!(
                    "options.precision is {other}; expected an RlcnnPrecision (0 to 2)"
                )))
            }
        };
        let weights = Arc::new(rlcnn::ModelWeights::load(PathBuf::from(path)).map_err(failed)?);
        let mut builder = Localizer::builder(weights)
            .backend(backend)
            .precision(precision);
        if let Some(name) = &adapter {
            builder = builder.adapter_name(name);
        }
        if options.max_batch > 0 {
            builder = builder.max_batch(options.max_batch);
        }
        if options.threads > 0 {
            builder = builder.threads(options.threads as usize);
        }
        let localizer = builder.build().map_err(failed)?;
        let handle = Box::new(RlcnnLocalizer {
            localizer: Arc::new(localizer),
            answers: Mutex::new(Vec::new()),
        });
        // SAFETY: checked non-null above.
        unsafe { *out = Box::into_raw(handle) };
        Ok(())
    })
}

/// Localizes `count` windows of `RLCNN_WINDOW_VALUES` floats each
/// (sample-major, recorded units, as the weights' normalization expects)
/// into `results[0..count]`. Every window gets a result: a localization or
/// its rejection. Safe to call from several threads on one localizer (the
/// calls take turns).
///
/// # Safety
/// `localizer` is a handle from `rlcnn_localizer_new`; `windows` points to
/// `count × RLCNN_WINDOW_VALUES` floats and `results` to `count` results
/// (either may be NULL when `count` is 0).
#[no_mangle]
pub unsafe extern "C" fn rlcnn_localize(
    localizer: *const RlcnnLocalizer,
    windows: *const f32,
    count: usize,
    results: *mut RlcnnResult,
) -> RlcnnStatus {
    guarded(|| {
        if localizer.is_null() {
            return Err(invalid("rlcnn_localize: localizer is NULL"));
        }
        if count == 0 {
            return Ok(());
        }
        if windows.is_null() || results.is_null() {
            return Err(invalid("rlcnn_localize: windows or results is NULL"));
        }
        let values = count
            .checked_mul(RLCNN_WINDOW_VALUES)
            .ok_or_else(|| invalid("rlcnn_localize: count is too large"))?;
        // SAFETY: checked non-null; the caller passes a live handle.
        let handle = unsafe { &*localizer };
        // SAFETY: the caller passes count × 2400 readable floats.
        let windows = unsafe { std::slice::from_raw_parts(windows, values) };
        // SAFETY: the caller passes count writable results.
        let results = unsafe { std::slice::from_raw_parts_mut(results, count) };
        let mut answers = handle.answers.lock().unwrap_or_else(|p| p.into_inner());
        answers.resize(count, Err(Rejection::NonFinite { sample: 0, axis: 0 }));
        handle
            .localizer
            .localize_into(windows, &mut answers[..count])
            .map_err(failed)?;
        for (slot, answer) in results.iter_mut().zip(answers.iter()) {
            *slot = result_of(answer);
        }
        Ok(())
    })
}

/// Releases a localizer (NULL: nothing). A monitor made from it keeps its
/// own reference and stays usable.
///
/// # Safety
/// `localizer` is NULL or a handle from `rlcnn_localizer_new`, not used after.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_localizer_free(localizer: *mut RlcnnLocalizer) {
    if !localizer.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            // SAFETY: made by Box::into_raw in rlcnn_localizer_new.
            drop(unsafe { Box::from_raw(localizer) })
        }));
    }
}

/// A collision monitor over `localizer` with the default detector, into
/// `*out`. With `inline_localization` non-zero, a collision is localized in
/// the push that completes its window (its event comes out of that push);
/// otherwise on the monitor's own thread, and `rlcnn_monitor_push` never
/// waits for it (events come out of later pushes or `rlcnn_monitor_wait`).
///
/// # Safety
/// `localizer` is a handle from `rlcnn_localizer_new`; `out` a valid pointer.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_monitor_new(
    localizer: *const RlcnnLocalizer,
    inline_localization: i32,
    out: *mut *mut RlcnnMonitor,
) -> RlcnnStatus {
    guarded(|| {
        if localizer.is_null() || out.is_null() {
            return Err(invalid("rlcnn_monitor_new: localizer or out is NULL"));
        }
        // SAFETY: checked non-null; the caller owns the slot.
        unsafe { *out = std::ptr::null_mut() };
        // SAFETY: checked non-null; the caller passes a live handle.
        let handle = unsafe { &*localizer };
        let options = MonitorOptions {
            execution: if inline_localization != 0 {
                Execution::Inline
            } else {
                Execution::Thread
            },
            ..MonitorOptions::default()
        };
        let monitor = CollisionMonitor::new(handle.localizer.clone(), options).map_err(failed)?;
        let handle = Box::new(RlcnnMonitor {
            monitor,
            queued: Default::default(),
            scratch: Vec::new(),
        });
        // SAFETY: checked non-null above.
        unsafe { *out = Box::into_raw(handle) };
        Ok(())
    })
}

impl RlcnnMonitor {
    /// Moves what the monitor reported into the queue, as C events. A
    /// backend failure is an event too; its message becomes the last error.
    fn collect(&mut self) {
        for event in self.scratch.drain(..) {
            match event {
                MonitorEvent::Collision(c) => self.queued.push_back(RlcnnEvent {
                    onset_sample: c.onset_sample as u64,
                    onset_time_s: c.onset_time_s,
                    localization_failed: 0,
                    result: result_of(&c.answer),
                    decision_latency_ms: c.decision_latency.map_or(-1.0, |d| d.as_secs_f64() * 1e3),
                }),
                MonitorEvent::LocalizationFailed {
                    onset_sample,
                    error,
                } => {
                    set_error(&error.to_string());
                    self.queued.push_back(RlcnnEvent {
                        onset_sample: onset_sample as u64,
                        onset_time_s: 0.0,
                        localization_failed: 1,
                        result: no_answer(),
                        decision_latency_ms: -1.0,
                    });
                }
                // Runs of bad samples show in the collisions they spoil.
                MonitorEvent::BadSamplesBegan { .. } | MonitorEvent::BadSamplesEnded { .. } => {}
            }
        }
    }

    /// Hands over up to `capacity` queued events; the rest stay queued.
    ///
    /// # Safety
    /// `events` points to `capacity` writable events (NULL when 0).
    unsafe fn hand_over(&mut self, events: *mut RlcnnEvent, capacity: usize) -> usize {
        let n = capacity.min(self.queued.len());
        if n == 0 {
            return 0;
        }
        // SAFETY: the caller passes capacity ≥ n writable events.
        let out = unsafe { std::slice::from_raw_parts_mut(events, n) };
        for slot in out {
            *slot = self.queued.pop_front().expect("n ≤ queued");
        }
        n
    }
}

/// Pushes `count` samples (`count × RLCNN_AXES` floats: ax, ay, az, gx, gy,
/// gz each, recorded units) and writes up to `capacity` collision events to
/// `events`, their number to `*written`. Events that do not fit stay queued
/// for the next push or wait (none is lost); push 0 samples to drain them.
///
/// # Safety
/// `monitor` is a handle from `rlcnn_monitor_new`; `samples` points to
/// `count × 6` floats (NULL when 0); `events` to `capacity` events (NULL
/// when 0); `written` is a valid pointer.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_monitor_push(
    monitor: *mut RlcnnMonitor,
    samples: *const f32,
    count: usize,
    events: *mut RlcnnEvent,
    capacity: usize,
    written: *mut usize,
) -> RlcnnStatus {
    guarded(|| {
        if monitor.is_null() || written.is_null() {
            return Err(invalid("rlcnn_monitor_push: monitor or written is NULL"));
        }
        // SAFETY: checked non-null.
        unsafe { *written = 0 };
        if (count > 0 && samples.is_null()) || (capacity > 0 && events.is_null()) {
            return Err(invalid("rlcnn_monitor_push: samples or events is NULL"));
        }
        // SAFETY: checked non-null; the caller passes a live handle.
        let handle = unsafe { &mut *monitor };
        if count > 0 {
            let values = count
                .checked_mul(RLCNN_AXES)
                .ok_or_else(|| invalid("rlcnn_monitor_push: count is too large"))?;
            // SAFETY: the caller passes count × 6 readable floats.
            let flat = unsafe { std::slice::from_raw_parts(samples, values) };
            // Viewed as samples in place: a push copies nothing.
            let (samples, _) = flat.as_chunks::<RLCNN_AXES>();
            let mut scratch = std::mem::take(&mut handle.scratch);
            handle.monitor.push(samples, &mut scratch);
            handle.scratch = scratch;
            handle.collect();
        }
        // SAFETY: the caller passes capacity writable events.
        let n = unsafe { handle.hand_over(events, capacity) };
        // SAFETY: checked non-null.
        unsafe { *written = n };
        Ok(())
    })
}

/// Waits up to `timeout_ms` for the localizations still running on the
/// monitor's thread, then hands over events as `rlcnn_monitor_push` does.
/// Call it when the stream ends (or pauses) so no collision stays pending.
///
/// # Safety
/// As `rlcnn_monitor_push`.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_monitor_wait(
    monitor: *mut RlcnnMonitor,
    timeout_ms: u64,
    events: *mut RlcnnEvent,
    capacity: usize,
    written: *mut usize,
) -> RlcnnStatus {
    guarded(|| {
        if monitor.is_null() || written.is_null() {
            return Err(invalid("rlcnn_monitor_wait: monitor or written is NULL"));
        }
        // SAFETY: checked non-null.
        unsafe { *written = 0 };
        if capacity > 0 && events.is_null() {
            return Err(invalid("rlcnn_monitor_wait: events is NULL"));
        }
        // SAFETY: checked non-null; the caller passes a live handle.
        let handle = unsafe { &mut *monitor };
        let mut scratch = std::mem::take(&mut handle.scratch);
        let waited = handle
            .monitor
            .wait(Duration::from_millis(timeout_ms), &mut scratch);
        handle.scratch = scratch;
        handle.collect();
        // SAFETY: the caller passes capacity writable events.
        let n = unsafe { handle.hand_over(events, capacity) };
        // SAFETY: checked non-null.
        unsafe { *written = n };
        waited.map_err(failed)
    })
}

/// Releases a monitor (NULL: nothing), waiting briefly for its thread.
///
/// # Safety
/// `monitor` is NULL or a handle from `rlcnn_monitor_new`, not used after.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_monitor_free(monitor: *mut RlcnnMonitor) {
    if !monitor.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            // SAFETY: made by Box::into_raw in rlcnn_monitor_new.
            drop(unsafe { Box::from_raw(monitor) })
        }));
    }
}

//! The collision monitor's entry points: samples in, events out, and the
//! end of a stream, after which every collision the detector found has
//! had its event.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Mutex, MutexGuard};
use std::time::Duration;

use rlcnn::monitor::{wait_timeout_s, Execution};
use rlcnn::{CollisionMonitor, MonitorEvent, MonitorOptions};

use crate::handles::{self, Kind};
use crate::{
    failed, guarded, invalid, no_answer, result_of, set_error, RlcnnLocalizer, RlcnnResult,
    RlcnnStatus, RLCNN_AXES,
};

/// One collision the monitor found.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlcnnEvent {
    /// The onset, counted in samples pushed since the monitor started.
    pub onset_sample: u64,
    /// The onset in seconds since the first sample.
    pub onset_time_s: f64,
    /// 1 when the backend failed on the window, or its localization was
    /// still running when `rlcnn_monitor_finish`'s timeout ran out (the
    /// error is in `rlcnn_last_error` after the call that returned it);
    /// `result` is then a rejection-free zero answer with region -1.
    pub localization_failed: i32,
    /// The localization, or why there is none
    /// (`RLCNN_REJECTION_TOO_CLOSE_TO_EDGE`: the stream ended before the
    /// collision's window did).
    pub result: RlcnnResult,
    /// From the push that completed the window to the answer, milliseconds;
    /// -1 for a window the stream's end cut short.
    pub decision_latency_ms: f64,
}

/// A collision monitor (opaque). Calls on one monitor from several threads
/// take turns.
pub struct RlcnnMonitor {
    state: Mutex<MonitorState>,
}

struct MonitorState {
    monitor: CollisionMonitor,
    /// Events found but not yet handed over (a caller's array was full).
    queued: VecDeque<RlcnnEvent>,
    scratch: Vec<MonitorEvent>,
}

/// A collision monitor over `localizer` with the default detector, into
/// `*out`. With `inline_localization` non-zero, a collision is localized in
/// the push that completes its window (its event comes out of that push);
/// otherwise on the monitor's own thread, and `rlcnn_monitor_push` never
/// waits for it (events come out of later pushes, `rlcnn_monitor_wait` or
/// `rlcnn_monitor_finish`).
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
        if out.is_null() {
            return Err(invalid("rlcnn_monitor_new: out is NULL"));
        }
        // SAFETY: checked non-null; the caller owns the slot.
        unsafe { *out = std::ptr::null_mut() };
        // SAFETY: checked against the live handles; not freed meanwhile.
        let handle =
            unsafe { handles::get(localizer, Kind::Localizer, "rlcnn_monitor_new", "localizer") }?;
        let options = MonitorOptions {
            execution: if inline_localization != 0 {
                Execution::Inline
            } else {
                Execution::Thread
            },
            ..MonitorOptions::default()
        };
        let monitor = CollisionMonitor::new(handle.localizer.clone(), options).map_err(failed)?;
        let handle = Box::into_raw(Box::new(RlcnnMonitor {
            state: Mutex::new(MonitorState {
                monitor,
                queued: VecDeque::new(),
                scratch: Vec::new(),
            }),
        }));
        handles::register(handle, Kind::Monitor);
        // SAFETY: checked non-null above.
        unsafe { *out = handle };
        Ok(())
    })
}

impl MonitorState {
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
        for (slot, event) in out.iter_mut().zip(self.queued.drain(..n)) {
            *slot = event;
        }
        n
    }
}

/// The monitor behind `monitor`, locked, once `written` is cleared and the
/// event array checked.
///
/// # Safety
/// As `rlcnn_monitor_push`'s `monitor`, `events` and `written`.
unsafe fn open<'a>(
    monitor: *const RlcnnMonitor,
    call: &str,
    events: *mut RlcnnEvent,
    capacity: usize,
    written: *mut usize,
) -> Result<MutexGuard<'a, MonitorState>, (RlcnnStatus, String)> {
    if written.is_null() {
        return Err(invalid(format!("{call}: written is NULL")));
    }
    // SAFETY: checked non-null.
    unsafe { *written = 0 };
    if capacity > 0 && events.is_null() {
        return Err(invalid(format!(
            "{call}: events is NULL with capacity {capacity}"
        )));
    }
    // SAFETY: checked against the live handles; not freed meanwhile.
    let handle = unsafe { handles::get(monitor, Kind::Monitor, call, "monitor") }?;
    Ok(handle.state.lock().unwrap_or_else(|p| p.into_inner()))
}

/// A timeout in milliseconds, 0 to a day (86 400 000): a longer one is a
/// unit mistake, and `UINT64_MAX` ms would overflow the clock.
fn timeout_of(timeout_ms: u64, call: &str) -> Result<Duration, (RlcnnStatus, String)> {
    wait_timeout_s(
        timeout_ms as f64 / 1e3,
        &format!("{call}: timeout_ms / 1000"),
    )
    .map(|_| Duration::from_millis(timeout_ms))
    .map_err(failed)
}

/// Pushes `count` samples (`count × RLCNN_AXES` floats: ax, ay, az, gx, gy,
/// gz each, recorded units) and writes up to `capacity` collision events to
/// `events`, their number to `*written`. Events that do not fit stay queued
/// for the next push, wait or finish (none is lost); push 0 samples to
/// drain them. After `rlcnn_monitor_finish`, samples are refused
/// (`RLCNN_STATUS_INVALID_ARGUMENT`); pushing 0 still drains.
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
        let call = "rlcnn_monitor_push";
        // SAFETY: as this function's contract.
        let mut state = unsafe { open(monitor, call, events, capacity, written) }?;
        if count > 0 {
            if samples.is_null() {
                return Err(invalid(format!(
                    "{call}: samples is NULL with count {count}"
                )));
            }
            if state.monitor.has_ended() {
                return Err(invalid(format!(
                    "{call}: the stream has ended (rlcnn_monitor_finish was called); make a new monitor for a new stream"
                )));
            }
            let values = count
                .checked_mul(RLCNN_AXES)
                .filter(|v| {
                    v.checked_mul(size_of::<f32>())
                        .is_some_and(|b| b <= isize::MAX as usize)
                })
                .ok_or_else(|| invalid(format!("{call}: count {count} is too large")))?;
            // SAFETY: the caller passes count × 6 readable floats.
            let flat = unsafe { std::slice::from_raw_parts(samples, values) };
            // Viewed as samples in place: a push copies nothing.
            let (samples, _) = flat.as_chunks::<RLCNN_AXES>();
            let state = &mut *state;
            state.monitor.push(samples, &mut state.scratch);
            state.collect();
        }
        // SAFETY: the caller passes capacity writable events.
        let n = unsafe { state.hand_over(events, capacity) };
        // SAFETY: checked non-null in `open`.
        unsafe { *written = n };
        Ok(())
    })
}

/// Waits up to `timeout_ms` (at most a day) for the localizations still
/// running on the monitor's thread, then hands over events as
/// `rlcnn_monitor_push` does. A collision whose window is still filling is
/// not reported: call `rlcnn_monitor_finish` when the stream ends.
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
        let call = "rlcnn_monitor_wait";
        // SAFETY: as this function's contract.
        let mut state = unsafe { open(monitor, call, events, capacity, written) }?;
        let timeout = timeout_of(timeout_ms, call)?;
        let state = &mut *state;
        let waited = state.monitor.wait(timeout, &mut state.scratch);
        state.collect();
        // SAFETY: the caller passes capacity writable events.
        let n = unsafe { state.hand_over(events, capacity) };
        // SAFETY: checked non-null in `open`.
        unsafe { *written = n };
        waited.map_err(failed)
    })
}

/// Ends the stream so that every collision found has its event: waits up to
/// `timeout_ms` (at most a day) for running localizations (one still
/// running then comes out with `localization_failed` 1), reports each
/// collision the end cut short (`RLCNN_REJECTION_TOO_CLOSE_TO_EDGE`,
/// `result.sample` its onset), and hands over events as
/// `rlcnn_monitor_push` does (call it, or push 0 samples, again to drain
/// the rest). Later pushes of samples are refused.
///
/// # Safety
/// As `rlcnn_monitor_push`.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_monitor_finish(
    monitor: *mut RlcnnMonitor,
    timeout_ms: u64,
    events: *mut RlcnnEvent,
    capacity: usize,
    written: *mut usize,
) -> RlcnnStatus {
    guarded(|| {
        let call = "rlcnn_monitor_finish";
        // SAFETY: as this function's contract.
        let mut state = unsafe { open(monitor, call, events, capacity, written) }?;
        let timeout = timeout_of(timeout_ms, call)?;
        let state = &mut *state;
        state.monitor.end_stream(timeout, &mut state.scratch);
        state.collect();
        // SAFETY: the caller passes capacity writable events.
        let n = unsafe { state.hand_over(events, capacity) };
        // SAFETY: checked non-null in `open`.
        unsafe { *written = n };
        Ok(())
    })
}

/// Releases a monitor (NULL, or one freed already: nothing), waiting
/// briefly for its thread. Events still queued are dropped: finish and
/// drain first.
///
/// # Safety
/// `monitor` is NULL or a handle from `rlcnn_monitor_new`, not used by
/// another thread meanwhile.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_monitor_free(monitor: *mut RlcnnMonitor) {
    if handles::unregister(monitor, Kind::Monitor) {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            // SAFETY: made by Box::into_raw in rlcnn_monitor_new, and
            // unregistered just now, so freed once.
            drop(unsafe { Box::from_raw(monitor) })
        }));
    }
}

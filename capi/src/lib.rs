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
//! - Null pointers and sizes are checked before use, and so is every
//!   handle: one freed already, or of the wrong kind, is refused
//!   (`RLCNN_STATUS_INVALID_ARGUMENT`), and freeing it again does nothing.
//! - Memory that grows with a call's input is allocated fallibly: a batch
//!   that does not fit is `RLCNN_STATUS_OUT_OF_MEMORY`, not an abort.
//!
//! The header, `capi/include/rlcnn.h`, is generated from this file by
//! cbindgen (`capi/cbindgen.toml`).

mod handles;
mod layout;
mod monitor;

pub use layout::*;
pub use monitor::*;

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use rlcnn::backend::{BackendChoice, Precision};
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::{Localizer, Rejection, Scored};

use handles::Kind;
use layout::LayoutNames;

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
    /// Memory for the call's batch could not be allocated; nothing was
    /// done (a smaller batch may go through).
    OutOfMemory = 5,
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
    /// Threads of the CPU backends: 0, every core; at most 4 per core (and
    /// at least 8 are allowed); more is `RLCNN_STATUS_INVALID_ARGUMENT`. The
    /// command line's `--threads` and Python's `threads=` mean the same.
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

/// The version of this header's structs and calls: 2 since `RlcnnResult`
/// holds any port layout's answer (16 leaf probabilities and their count,
/// the group). A program built against another version must be rebuilt;
/// compare with `rlcnn_abi_version()` at run time.
pub const RLCNN_ABI_VERSION: u32 = 2;
/// The most groups a layout has (the root's classes).
pub const RLCNN_MAX_GROUPS: usize = 16;
/// The most regions one group has (one leaf's classes): `p_leaf`'s capacity.
pub const RLCNN_MAX_REGIONS_PER_GROUP: usize = 16;

const _: () = assert!(RLCNN_MAX_GROUPS == rlcnn::core::layout::MAX_GROUPS);
const _: () = assert!(RLCNN_MAX_REGIONS_PER_GROUP == rlcnn::core::layout::MAX_REGIONS_PER_GROUP);

/// One window's answer. Groups and regions are the model's layout's
/// (`rlcnn_localizer_layout` names them); for the paper's 2 × 4 layout
/// every field means what it did before `group` came.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RlcnnResult {
    /// `RLCNN_REJECTION_NONE` when scored; else why not, and the other
    /// fields but `sample` and `axis` are zero (region and group -1).
    pub rejection: RlcnnRejection,
    /// Rejected: the first bad value's sample (or the onset); else 0.
    pub sample: u64,
    /// Rejected for a value: its axis (0–5); else -1.
    pub axis: i32,
    /// P(upper half), the root's output: the probability of group 0.
    pub p_upper: f32,
    /// The half: 0 upper, 1 lower; for a layout of other than two groups,
    /// the group (as `group`).
    pub half: i32,
    /// The chosen group's region probabilities, in region order within the
    /// group: the first `p_leaf_count`, the rest 0.
    pub p_leaf: [f32; RLCNN_MAX_REGIONS_PER_GROUP],
    /// How many of `p_leaf` hold the group's regions (4 in the paper's layout).
    pub p_leaf_count: u32,
    /// The region, a global index in the layout (0 (R1) to 7 (R8) in the
    /// paper's); -1 when rejected.
    pub region: i32,
    /// Probability of `region` within its leaf.
    pub p_region: f32,
    /// The group the answer lies in (the leaf that ran), 0-based; -1 when
    /// rejected.
    pub group: i32,
    /// Probability of `group`: the root's (for a single-stage model the
    /// summed probability of the group's regions).
    pub p_group: f32,
}

/// A localizer (opaque).
pub struct RlcnnLocalizer {
    localizer: Arc<Localizer>,
    /// The layout's names as C strings, made once (`rlcnn_localizer_layout`
    /// hands out pointers into them).
    names: LayoutNames,
    /// Kept between calls so a batch call allocates nothing once it has
    /// seen a batch size.
    answers: Mutex<Vec<Scored>>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

pub(crate) fn set_error(message: &str) {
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
        E::OutOfMemory { .. } => RlcnnStatus::OutOfMemory,
        _ => RlcnnStatus::BadInput,
    }
}

/// Runs `body`, turning errors and panics into a status and the last error.
pub(crate) fn guarded(body: impl FnOnce() -> Result<(), (RlcnnStatus, String)>) -> RlcnnStatus {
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

pub(crate) fn invalid(message: impl Into<String>) -> (RlcnnStatus, String) {
    (RlcnnStatus::InvalidArgument, message.into())
}

pub(crate) fn failed(error: rlcnn::Error) -> (RlcnnStatus, String) {
    (status_of(&error), error.to_string())
}

/// A result with no answer and no rejection (region -1).
pub(crate) fn no_answer() -> RlcnnResult {
    RlcnnResult {
        rejection: RlcnnRejection::None,
        sample: 0,
        axis: -1,
        p_upper: 0.0,
        half: 0,
        p_leaf: [0.0; RLCNN_MAX_REGIONS_PER_GROUP],
        p_leaf_count: 0,
        region: -1,
        p_region: 0.0,
        group: -1,
        p_group: 0.0,
    }
}

pub(crate) fn result_of(answer: &Scored) -> RlcnnResult {
    let empty = no_answer();
    match answer {
        Ok(l) => {
            let mut p_leaf = [0.0; RLCNN_MAX_REGIONS_PER_GROUP];
            for (o, p) in p_leaf.iter_mut().zip(&l.p_leaf) {
                *o = *p;
            }
            RlcnnResult {
                p_upper: l.p_upper,
                half: l.group as i32,
                p_leaf,
                p_leaf_count: l.p_leaf.len() as u32,
                region: l.region.index() as i32,
                p_region: l.p_region,
                group: l.group as i32,
                p_group: l.p_group(),
                ..empty
            }
        }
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

/// A path as the system takes it: any bytes on Unix (a file name need not
/// be UTF-8 there); UTF-8 elsewhere.
fn path_of(text: &CStr) -> Result<PathBuf, (RlcnnStatus, String)> {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        Ok(PathBuf::from(std::ffi::OsStr::from_bytes(text.to_bytes())))
    }
    #[cfg(not(unix))]
    {
        text.to_str()
            .map(PathBuf::from)
            .map_err(|_| invalid("the weights path is not UTF-8"))
    }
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
        if weights_path.is_null() {
            return Err(invalid("rlcnn_localizer_new: weights_path is NULL"));
        }
        // SAFETY: checked non-null; the caller passes a NUL-terminated string.
        let path = unsafe { path_of(CStr::from_ptr(weights_path)) }?;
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
        let weights = Arc::new(rlcnn::ModelWeights::load(path).map_err(failed)?);
        let mut builder = Localizer::builder(weights)
            .backend(backend)
            .precision(precision);
        if let Some(name) = &adapter {
            builder = builder.adapter_name(name);
        }
        if options.max_batch > 0 {
            builder = builder.max_batch(options.max_batch);
        }
        // 0 (every core) and the bound are the library's, as for the CLI.
        builder = builder.threads(options.threads as usize);
        let localizer = builder.build().map_err(failed)?;
        let names = LayoutNames::of(localizer.layout());
        let handle = Box::into_raw(Box::new(RlcnnLocalizer {
            localizer: Arc::new(localizer),
            names,
            answers: Mutex::new(Vec::new()),
        }));
        handles::register(handle, Kind::Localizer);
        // SAFETY: checked non-null above.
        unsafe { *out = handle };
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
        // SAFETY: checked against the live handles; not freed meanwhile.
        let handle =
            unsafe { handles::get(localizer, Kind::Localizer, "rlcnn_localize", "localizer") }?;
        if count == 0 {
            return Ok(());
        }
        if windows.is_null() || results.is_null() {
            return Err(invalid("rlcnn_localize: windows or results is NULL"));
        }
        // No array in memory is larger than isize::MAX bytes: a count past
        // that cannot be the caller's array (a slice of it would be undefined).
        let values = count
            .checked_mul(RLCNN_WINDOW_VALUES)
            .filter(|v| v.checked_mul(size_of::<f32>()).is_some_and(|b| b <= isize::MAX as usize))
            .ok_or_else(|| {
                invalid(format!(
                    "rlcnn_localize: count {count} is too large (its windows would be more bytes than memory can hold)"
                ))
            })?;
        if count
            .checked_mul(size_of::<RlcnnResult>())
            .is_none_or(|b| b > isize::MAX as usize)
        {
            return Err(invalid(format!(
                "rlcnn_localize: count {count} is too large for its results"
            )));
        }
        let mut answers = handle.answers.lock().unwrap_or_else(|p| p.into_inner());
        // Before the caller's arrays are read: a batch too large for memory
        // is refused here, whatever the arrays hold.
        rlcnn::error::try_reserve_for(&mut answers, count, "the batch's answers")
            .map_err(failed)?;
        // SAFETY: the caller passes count × 2400 readable floats.
        let windows = unsafe { std::slice::from_raw_parts(windows, values) };
        // SAFETY: the caller passes count writable results.
        let results = unsafe { std::slice::from_raw_parts_mut(results, count) };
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

/// Releases a localizer (NULL, or one freed already: nothing). A monitor
/// made from it keeps its own reference and stays usable.
///
/// # Safety
/// `localizer` is NULL or a handle from `rlcnn_localizer_new`, not used by
/// another thread meanwhile.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_localizer_free(localizer: *mut RlcnnLocalizer) {
    if handles::unregister(localizer, Kind::Localizer) {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            // SAFETY: made by Box::into_raw in rlcnn_localizer_new.
            drop(unsafe { Box::from_raw(localizer) })
        }));
    }
}

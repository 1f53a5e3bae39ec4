//! Which handles are live: every handle `*_new` makes is recorded until its
//! `*_free`, and each call checks the pointer it gets against the record
//! before touching it. A handle used after its free, freed twice, or of the
//! wrong kind (a localizer passed as a monitor) is then refused with
//! `RLCNN_STATUS_INVALID_ARGUMENT` instead of reading freed memory. (A free
//! racing another thread's call on the same handle is still the caller's
//! bug: the record is checked, then the handle used.)

use std::collections::BTreeSet;
use std::sync::Mutex;

use crate::{invalid, RlcnnStatus};

/// What a handle is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Kind {
    Localizer,
    Monitor,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Localizer => "localizer",
            Kind::Monitor => "monitor",
        }
    }
}

static LIVE: Mutex<BTreeSet<(usize, Kind)>> = Mutex::new(BTreeSet::new());

fn live() -> std::sync::MutexGuard<'static, BTreeSet<(usize, Kind)>> {
    // The set is only inserted into and removed from: a panic elsewhere
    // leaves it whole.
    LIVE.lock().unwrap_or_else(|p| p.into_inner())
}

/// Records a handle `*_new` made.
pub(crate) fn register<T>(handle: *const T, kind: Kind) {
    live().insert((handle as usize, kind));
}

/// Forgets a handle being freed; false if it was not live (NULL, freed
/// already, or never made by rlcnn), and then it must not be freed.
pub(crate) fn unregister<T>(handle: *const T, kind: Kind) -> bool {
    live().remove(&(handle as usize, kind))
}

/// The handle behind `handle` if it is a live one of `kind`; else why not,
/// naming `call` and `what`.
///
/// # Safety
/// A live handle is not freed by another thread while the reference is used.
pub(crate) unsafe fn get<'a, T>(
    handle: *const T,
    kind: Kind,
    call: &str,
    what: &str,
) -> Result<&'a T, (RlcnnStatus, String)> {
    if handle.is_null() {
        return Err(invalid(format!("{call}: {what} is NULL")));
    }
    if !live().contains(&(handle as usize, kind)) {
        return Err(invalid(format!(
            "{call}: {what} is not a live {} handle (freed already, or not made by rlcnn_{}_new)",
            kind.name(),
            kind.name()
        )));
    }
    // SAFETY: recorded by *_new (a Box::into_raw of a T) and not freed since.
    Ok(unsafe { &*handle })
}

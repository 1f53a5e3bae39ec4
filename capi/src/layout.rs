//! A localizer's port layout for C: its groups and regions, counted and
//! named, as C strings made once per localizer.

use std::ffi::{c_char, CString};

use crate::handles::{self, Kind};
use crate::{guarded, invalid, RlcnnLocalizer, RlcnnStatus, RLCNN_ABI_VERSION, RLCNN_MAX_GROUPS};

/// What a localizer's model tells apart, its port layout: groups (the
/// root's classes) and their regions, named. The strings live as long as
/// the localizer.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RlcnnLayout {
    /// The layout's name, NUL-terminated (`paper` for the paper's).
    pub name: *const c_char,
    /// Groups, 1 to `RLCNN_MAX_GROUPS`.
    pub group_count: u32,
    /// Regions over the whole face.
    pub region_count: u32,
    /// Regions of each group (the first `group_count`; the rest 0).
    pub regions_per_group: [u32; RLCNN_MAX_GROUPS],
    /// Each group's name, NUL-terminated (the first `group_count`; the rest NULL).
    pub group_names: [*const c_char; RLCNN_MAX_GROUPS],
    /// `region_count` NUL-terminated region names, in global order (a
    /// region's index in `RlcnnResult.region`).
    pub region_names: *const *const c_char,
}

/// A layout's names as C strings, and the pointer arrays handed out.
pub(crate) struct LayoutNames {
    name: CString,
    groups: Vec<CString>,
    regions: Vec<CString>,
    region_pointers: Vec<*const c_char>,
    regions_per_group: Vec<u32>,
}

// SAFETY: the raw pointers point into the `CString`s this struct owns,
// which are never changed after it is made; reading them from any thread
// is reading immutable bytes.
unsafe impl Send for LayoutNames {}
// SAFETY: as above: nothing is ever written through or into them.
unsafe impl Sync for LayoutNames {}

impl LayoutNames {
    pub(crate) fn of(layout: &rlcnn::core::layout::Layout) -> Self {
        // Layout names are validated: no NUL (no control character) in them.
        let c = |s: &str| CString::new(s).unwrap_or_default();
        let regions: Vec<CString> = layout.region_names().into_iter().map(c).collect();
        LayoutNames {
            name: c(&layout.name),
            groups: layout.group_names().into_iter().map(c).collect(),
            region_pointers: regions.iter().map(|r| r.as_ptr()).collect(),
            regions,
            regions_per_group: layout.shape().into_iter().map(|n| n as u32).collect(),
        }
    }

    fn to_c(&self) -> RlcnnLayout {
        let mut group_names = [std::ptr::null(); RLCNN_MAX_GROUPS];
        let mut regions_per_group = [0; RLCNN_MAX_GROUPS];
        for (g, name) in self.groups.iter().enumerate() {
            group_names[g] = name.as_ptr();
            regions_per_group[g] = self.regions_per_group[g];
        }
        RlcnnLayout {
            name: self.name.as_ptr(),
            group_count: self.groups.len() as u32,
            region_count: self.regions.len() as u32,
            regions_per_group,
            group_names,
            region_names: self.region_pointers.as_ptr(),
        }
    }
}

/// `RLCNN_ABI_VERSION` of the library itself: a program whose header says
/// another must not use it.
#[no_mangle]
pub extern "C" fn rlcnn_abi_version() -> u32 {
    RLCNN_ABI_VERSION
}

/// The port layout of `localizer`'s model into `*out`: its groups and
/// regions, counted and named (pointers valid while the localizer lives).
///
/// # Safety
/// `localizer` is a handle from `rlcnn_localizer_new`; `out` a valid pointer.
#[no_mangle]
pub unsafe extern "C" fn rlcnn_localizer_layout(
    localizer: *const RlcnnLocalizer,
    out: *mut RlcnnLayout,
) -> RlcnnStatus {
    guarded(|| {
        // SAFETY: checked against the live handles; not freed meanwhile.
        let handle = unsafe {
            handles::get(
                localizer,
                Kind::Localizer,
                "rlcnn_localizer_layout",
                "localizer",
            )
        }?;
        if out.is_null() {
            return Err(invalid("rlcnn_localizer_layout: out is NULL"));
        }
        // SAFETY: checked non-null; the caller owns the slot.
        unsafe { *out = handle.names.to_c() };
        Ok(())
    })
}

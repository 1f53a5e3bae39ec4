//! Other port layouts through the C API: a 3-group [4, 2, 3] RL-CNN's
//! answers carry their group, as many leaf probabilities as the group has
//! regions (the rest 0) and the global region, the same as the Rust
//! localizer's; `rlcnn_localizer_layout` counts and names the groups and
//! regions; the paper's layout reads as before.

use std::ffi::{CStr, CString};
use std::ptr::null_mut;
use std::sync::Arc;

use rlcnn::backend::BackendChoice;
use rlcnn::core::layout::Layout;
use rlcnn::core::weights::{InitOptions, ModelWeights, StorageDtype};
use rlcnn::Localizer;
use rlcnn_c::*;

fn last_error() -> String {
    // SAFETY: rlcnn_last_error returns a live NUL-terminated string.
    unsafe { CStr::from_ptr(rlcnn_last_error()) }
        .to_string_lossy()
        .into_owned()
}

fn localizer(path: &std::path::Path) -> *mut RlcnnLocalizer {
    let mut options = rlcnn_options_default();
    options.backend = RlcnnBackend::Reference as i32;
    let path = CString::new(path.to_str().unwrap()).unwrap();
    let mut out = null_mut();
    // SAFETY: a valid path, options and out pointer.
    let status = unsafe { rlcnn_localizer_new(path.as_ptr(), &options, &mut out) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    out
}

fn layout_of(localizer: *const RlcnnLocalizer) -> RlcnnLayout {
    // SAFETY: a zeroed RlcnnLayout is a valid value (null pointers, zeros).
    let mut layout = unsafe { std::mem::zeroed::<RlcnnLayout>() };
    // SAFETY: a live localizer and a valid out pointer.
    let status = unsafe { rlcnn_localizer_layout(localizer, &mut layout) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    layout
}

fn text(p: *const std::ffi::c_char) -> String {
    // SAFETY: the localizer's live NUL-terminated names.
    unsafe { CStr::from_ptr(p) }.to_str().unwrap().to_string()
}

/// The layout's names as C reads them: (group names, region names).
fn names(layout: &RlcnnLayout) -> (Vec<String>, Vec<String>) {
    let groups = (0..layout.group_count as usize)
        .map(|g| text(layout.group_names[g]))
        .collect();
    // SAFETY: `region_count` pointers, alive with the localizer.
    let regions =
        unsafe { std::slice::from_raw_parts(layout.region_names, layout.region_count as usize) };
    (groups, regions.iter().map(|&p| text(p)).collect())
}

fn windows(n: usize) -> Vec<f32> {
    (0..n * RLCNN_WINDOW_VALUES)
        .map(|i| ((i * 7919 + i / 2400 * 104_729) % 1000) as f32 / 1000.0)
        .collect()
}

#[test]
fn a_three_group_model_answers_with_its_group_and_names_its_layout() {
    let dir = tempfile::tempdir().unwrap();
    let mut layout = Layout::from_shape(&[4, 2, 3]);
    layout.name = "three-face".into();
    layout.groups[1].name = "middle".into();
    layout.groups[2].regions[0].name = "B1".into();
    let w = ModelWeights::random_for_layout(
        rlcnn::core::model::Architecture::RlCnn,
        &layout,
        InitOptions {
            seed: 9,
            randomize_statistics: true,
        },
    )
    .unwrap();
    let path = dir.path().join("three.safetensors");
    w.save(&path, StorageDtype::F32).unwrap();
    let handle = localizer(&path);

    let c_layout = layout_of(handle);
    assert_eq!(text(c_layout.name), "three-face");
    assert_eq!((c_layout.group_count, c_layout.region_count), (3, 9));
    assert_eq!(c_layout.regions_per_group[..4], [4, 2, 3, 0]);
    assert!(c_layout.group_names[3].is_null());
    let (groups, regions) = names(&c_layout);
    assert_eq!(groups, ["G1", "middle", "G3"]);
    assert_eq!(regions, layout.region_names());

    let n = 24;
    let x = windows(n);
    // SAFETY: a zeroed RlcnnResult is a valid value.
    let mut results = vec![unsafe { std::mem::zeroed::<RlcnnResult>() }; n];
    // SAFETY: n windows and n results.
    let status = unsafe { rlcnn_localize(handle, x.as_ptr(), n, results.as_mut_ptr()) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    let rust = Localizer::builder(Arc::new(ModelWeights::load(&path).unwrap()))
        .backend(BackendChoice::Reference)
        .build()
        .unwrap();
    for (i, r) in results.iter().enumerate() {
        let want = rust
            .localize_one(&x[i * RLCNN_WINDOW_VALUES..(i + 1) * RLCNN_WINDOW_VALUES])
            .unwrap()
            .unwrap();
        assert_eq!(r.rejection, RlcnnRejection::None);
        assert_eq!(r.group as usize, want.group, "window {i}");
        assert_eq!(r.half, r.group, "half holds the group beyond two groups");
        assert_eq!(r.region as usize, want.region.index(), "window {i}");
        let count = [4, 2, 3][r.group as usize];
        assert_eq!(r.p_leaf_count, count as u32);
        assert_eq!(&r.p_leaf[..count], want.p_leaf.as_slice());
        assert!(r.p_leaf[count..].iter().all(|&p| p == 0.0));
        let offset = layout.region_offset(r.group as usize);
        assert_eq!(r.p_region, r.p_leaf[r.region as usize - offset]);
        assert_eq!(r.p_group, want.p_groups[want.group]);
        assert_eq!(r.p_upper, want.p_groups[0]);
    }
    // A rejected window: group and region -1, no leaf probabilities.
    let mut bad = windows(1);
    bad[6] = f32::NAN;
    // SAFETY: one window, one result.
    let status = unsafe { rlcnn_localize(handle, bad.as_ptr(), 1, results.as_mut_ptr()) };
    assert_eq!(status, RlcnnStatus::Ok);
    assert_eq!(
        (results[0].group, results[0].region, results[0].p_leaf_count),
        (-1, -1, 0)
    );
    // SAFETY: made by rlcnn_localizer_new, not used after.
    unsafe { rlcnn_localizer_free(handle) };
    // A freed handle is refused, not read.
    // SAFETY: zeroed is a valid RlcnnLayout; the freed handle is checked first.
    let mut out = unsafe { std::mem::zeroed::<RlcnnLayout>() };
    assert_eq!(
        unsafe { rlcnn_localizer_layout(handle, &mut out) },
        RlcnnStatus::InvalidArgument
    );
}

#[test]
fn the_paper_layout_reads_as_before() {
    let path = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../weights/rlcnn-case1.f16.safetensors"
    ));
    let handle = localizer(path);
    let layout = layout_of(handle);
    assert_eq!(text(layout.name), "paper");
    assert_eq!(layout.regions_per_group[..2], [4, 4]);
    let (groups, regions) = names(&layout);
    assert_eq!(groups, ["U", "L"]);
    assert_eq!(regions, ["R1", "R2", "R3", "R4", "R5", "R6", "R7", "R8"]);
    let x = windows(3);
    // SAFETY: a zeroed RlcnnResult is a valid value.
    let mut results = [unsafe { std::mem::zeroed::<RlcnnResult>() }; 3];
    // SAFETY: 3 windows and 3 results.
    let status = unsafe { rlcnn_localize(handle, x.as_ptr(), 3, results.as_mut_ptr()) };
    assert_eq!(status, RlcnnStatus::Ok, "{}", last_error());
    for r in &results {
        assert_eq!(
            (r.p_leaf_count, r.half, r.group),
            (4, r.region / 4, r.region / 4)
        );
        let p_group = if r.group == 0 {
            r.p_upper
        } else {
            1.0 - r.p_upper
        };
        assert_eq!(r.p_group, p_group);
    }
    assert_eq!(rlcnn_abi_version(), RLCNN_ABI_VERSION);
    // SAFETY: a live localizer; a NULL out pointer is refused.
    let status = unsafe { rlcnn_localizer_layout(handle, std::ptr::null_mut()) };
    assert_eq!(status, RlcnnStatus::InvalidArgument);
    assert!(last_error().contains("out is NULL"));
    // SAFETY: made by rlcnn_localizer_new, not used after.
    unsafe { rlcnn_localizer_free(handle) };
}

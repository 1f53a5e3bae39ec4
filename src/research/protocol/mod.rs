//! The zero-shot protocol: what a run holds out ([`HoldOut`]), how the rest
//! splits into training and validation ([`split()`], grouped by recording
//! and trial so near-duplicate windows never straddle the split), and the
//! statistics of repeated runs ([`stats`]).
//!
//! The test set is every window at a held-out point (or recorded in a
//! held-out configuration); no other window of a recording holding one
//! trains or validates. The rest splits about 8:2 by group, seeded by the
//! data set, the hold-out and the repeat: repeats differ in their split
//! (and, in `rlcnn train`, in their training seed).

mod holdout;
mod split;
pub mod stats;

pub use holdout::{one_per_region, HoldOut, ResolvedHoldOut};
pub use split::{fnv1a, split, split_seed, ExampleKey, Split, SplitSeed, VALIDATION_SHARE};

use crate::core::layout::Layout;
use crate::error::{Error, Result};
use crate::research::dataset::LabeledSet;

/// The key of the weights' metadata (`extra`) recording the hold-out a
/// model was trained with ([`HoldOut::describe`]).
pub const HOLD_OUT_KEY: &str = "hold_out";
/// The key recording the repeat (1-based; a file without it is repeat 1).
pub const REPEAT_KEY: &str = "repeat";

/// The layout of a data set's windows.
pub fn dataset_layout(set: &LabeledSet) -> Layout {
    let p = &set.manifest.params;
    Layout::paper_with(p.inner_radius_mm, p.point_spacing_mm)
}

/// The data set's named presets, as point names: case `n` is `[n − 1]`.
pub fn dataset_cases(set: &LabeledSet) -> Vec<Vec<String>> {
    let layout = dataset_layout(set);
    let points = layout.points();
    set.manifest
        .cases
        .iter()
        .map(|c| {
            c.zero_shot_points
                .iter()
                .filter_map(|&i| points.get(i).map(|p| p.spec.name.clone()))
                .collect()
        })
        .collect()
}

/// The seed a data set's splits draw from (the synthetic set's generator seed).
pub fn dataset_seed(set: &LabeledSet) -> u64 {
    set.manifest.params.seed
}

/// The split of `set` for `hold_out` in `repeat` (1-based).
pub fn split_set(set: &LabeledSet, hold_out: &HoldOut, repeat: usize) -> Result<Split> {
    if repeat == 0 {
        return Err(Error::InvalidArgument(
            "repeat 0: repeats count from 1".into(),
        ));
    }
    let layout = dataset_layout(set);
    let resolved = hold_out
        .resolve(&layout, &dataset_cases(set))
        .map_err(|e| Error::input(&set.dir, e))?;
    let points = crate::research::synth::points(&set.manifest.params);
    let recordings: Vec<String> = set
        .examples
        .iter()
        .map(|e| crate::research::synth::trial_file_name(points[e.point], e.trial))
        .collect();
    let trials: Vec<String> = set.examples.iter().map(|e| e.trial.to_string()).collect();
    let keys: Vec<ExampleKey> = set
        .examples
        .iter()
        .zip(recordings.iter().zip(&trials))
        .map(|(e, (recording, trial))| ExampleKey {
            point: e.point,
            region: e.region.index(),
            recording,
            trial: Some(trial),
            configuration: None,
        })
        .collect();
    split(
        &keys,
        &resolved,
        split_seed(dataset_seed(set), hold_out, repeat),
    )
    .map_err(|e| Error::input(&set.dir, e))
}

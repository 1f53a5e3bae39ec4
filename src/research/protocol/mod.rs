//! The zero-shot protocol: what a run holds out ([`HoldOut`]), how the rest
//! splits into training and validation ([`split()`], each recording
//! whole, so near-duplicate windows never straddle the split), and the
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
    set.layout.clone()
}

/// The data set's named presets, as point names: case `n` is `[n − 1]`.
pub fn dataset_cases(set: &LabeledSet) -> Vec<Vec<String>> {
    let mut cases: Vec<(usize, Vec<String>)> = set
        .manifest
        .cases
        .iter()
        .map(|c| (c.case, c.points.clone()))
        .collect();
    cases.sort_by_key(|(case, _)| *case);
    cases.into_iter().map(|(_, points)| points).collect()
}

/// The seed a data set's splits draw from: the synthetic set's generator
/// seed, else a hash of its source files' SHA-256 (the same set splits the
/// same way wherever it is read).
pub fn dataset_seed(set: &LabeledSet) -> u64 {
    match &set.manifest.synth_params {
        Some(params) => params.seed,
        None => {
            let mut text = set.manifest.generator.clone();
            for source in &set.manifest.sources {
                text.push('\n');
                text.push_str(&source.sha256);
            }
            fnv1a(text.as_bytes())
        }
    }
}

/// The split of `set` for `hold_out` in `repeat` (1-based).
pub fn split_set(set: &LabeledSet, hold_out: &HoldOut, repeat: usize) -> Result<Split> {
    if repeat == 0 {
        return Err(Error::InvalidArgument(
            "repeat 0: repeats count from 1".into(),
        ));
    }
    let resolved = hold_out
        .resolve(&set.layout, &dataset_cases(set))
        .map_err(|e| Error::input(&set.dir, e))?;
    // A held-out point without windows would make an empty or partial
    // test set that still reports an accuracy: refuse it by name.
    let points = set.layout.points();
    let empty: Vec<&str> = resolved
        .points
        .iter()
        .filter(|&&p| !set.examples.iter().any(|e| e.point == p))
        .map(|&p| points[p].spec.name.as_str())
        .collect();
    if !empty.is_empty() {
        return Err(Error::input(
            &set.dir,
            format!(
                "hold-out {}: the data set has no window at {} (hold out points it has windows at, e.g. with points:NAME,…)",
                hold_out.describe(),
                empty.join(", ")
            ),
        ));
    }
    let keys: Vec<ExampleKey> = set
        .examples
        .iter()
        .map(|e| ExampleKey {
            point: e.point,
            region: e.region.index(),
            recording: &e.recording,
            trial: e.trial.as_deref(),
            configuration: e.configuration.as_deref(),
        })
        .collect();
    split(
        &keys,
        &resolved,
        split_seed(dataset_seed(set), hold_out, repeat),
    )
    .map_err(|e| Error::input(&set.dir, e))
}

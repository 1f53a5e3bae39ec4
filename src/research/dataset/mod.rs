//! The one labelled data-set format: what `rlcnn synth` and `rlcnn dataset
//! build` write and `rlcnn train` and `rlcnn eval` read. A folder with
//!
//! - `layout.toml`: the port face ([`Layout::to_toml_string`]);
//! - `windows.npy`: `[N, 400, 6]` f32, raw (unnormalized) windows;
//! - `labels.csv`: one row per window, `window, point, region, group,
//!   recording, trial, configuration, onset_sample, true_onset_sample`, then
//!   any extra columns the lab's labels table carried, verbatim. `point`,
//!   `region` and `group` are names from the layout; `trial`,
//!   `configuration` and `true_onset_sample` may be empty;
//! - `dataset.json`: the [`Manifest`] (format 2): what made the set, the
//!   windows per point, every source file with its size and SHA-256, every
//!   label row that gave no window and why, and the named hold-out presets;
//! - `recordings/`: `rlcnn synth`'s trial recordings, when written.
//!
//! [`read`] also reads the format-1 folders earlier versions of `rlcnn synth`
//! wrote (no `layout.toml`, points as integers): the paper's layout.

pub mod build;
mod labels_table;
mod read;
mod write;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::core::layout::Layout;
use crate::error::{Error, Result};
use crate::research::synth::{self, CaseSplit, SynthParams, CASES};

pub use read::read;
pub use write::{sha256_of_file, write, DatasetWriter};

/// The format [`write()`] and [`DatasetWriter`] write.
pub const FORMAT: u32 = 2;

/// The fixed columns of `labels.csv`, in order; extra columns follow.
pub const LABEL_COLUMNS: [&str; 9] = [
    "window",
    "point",
    "region",
    "group",
    "recording",
    "trial",
    "configuration",
    "onset_sample",
    "true_onset_sample",
];

pub use crate::research::example::Example;

/// Windows at one point.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PointWindows {
    /// The point's name in the layout.
    pub point: String,
    /// Windows in the set at it.
    pub windows: usize,
}

/// A file the set was made from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Source {
    /// Its path as the labels table names it (relative to the table).
    pub path: String,
    /// Its size in bytes.
    pub bytes: u64,
    /// Its SHA-256, lower-case hex.
    pub sha256: String,
}

/// A label row that gave no window.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RejectedRow {
    /// Its line in the labels table (1 is the header).
    pub line: usize,
    /// The recording it names.
    pub recording: String,
    /// Why it gave no window.
    pub reason: String,
}

/// A named hold-out preset: the points whose windows test, unseen in
/// training (the paper's zero-shot cases).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CasePreset {
    /// 1-based, as in the paper.
    pub case: usize,
    /// The held-out points, by name.
    pub points: Vec<String>,
    /// Windows at those points.
    pub test_windows: usize,
    /// Windows at the other points.
    pub other_windows: usize,
}

/// `dataset.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// The format: 2 (a format-1 folder reads back as 1).
    pub format: u32,
    /// What wrote the set, and its version (`rlcnn synth 0.1.0`).
    pub generator: String,
    /// The generator's parameters, for a set `rlcnn synth` made (its cases
    /// and splits are re-derived from them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub synth_params: Option<SynthParams>,
    /// Windows in the set.
    pub windows: usize,
    /// Windows per point, every point of the layout in its order.
    pub windows_per_point: Vec<PointWindows>,
    /// The labels' extra columns (after the fixed ones), in order.
    #[serde(default)]
    pub extra_columns: Vec<String>,
    /// Every source file (the labels table first, for a built set).
    #[serde(default)]
    pub sources: Vec<Source>,
    /// Every label row that gave no window.
    #[serde(default)]
    pub rejected: Vec<RejectedRow>,
    /// Trials `rlcnn synth` generated that the detector did not cut exactly
    /// one whole window from (the paper's data cleaning).
    #[serde(default)]
    pub dropped_trials: usize,
    /// Named hold-out presets.
    #[serde(default)]
    pub cases: Vec<CasePreset>,
}

impl Manifest {
    /// The windows at point `name`, 0 for a point the set has none of.
    pub fn windows_at(&self, name: &str) -> usize {
        self.windows_per_point
            .iter()
            .find(|p| p.point == name)
            .map_or(0, |p| p.windows)
    }
}

/// A data set read back: windows and labels, in file order.
pub struct LabeledSet {
    /// The data set's folder.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
    /// Its port face.
    pub layout: Layout,
    /// Every window, with its label.
    pub examples: Vec<Example>,
}

impl LabeledSet {
    /// The train / validation / test indices of case `case` (1-based).
    pub fn split(&self, case: usize) -> Result<CaseSplit> {
        self.split_repeat(case, 1)
    }

    /// The split of case `case` in repeat `repeat` (both 1-based) of a set
    /// `rlcnn synth` made: the same test set, another train / validation
    /// split per repeat ([`synth::split_case_repeat`]).
    pub fn split_repeat(&self, case: usize, repeat: usize) -> Result<CaseSplit> {
        if repeat == 0 {
            return Err(Error::InvalidArgument(
                "repeat 0: repeats count from 1".into(),
            ));
        }
        if !(1..=CASES).contains(&case) {
            return Err(Error::InvalidArgument(format!(
                "case {case}: expected 1 to {CASES}"
            )));
        }
        let params = self.manifest.synth_params.as_ref().ok_or_else(|| {
            Error::input(
                self.dir.join("dataset.json"),
                format!(
                    "made by {}, not rlcnn synth: its cases are hold-out presets (point lists), not generator splits",
                    self.manifest.generator
                ),
            )
        })?;
        Ok(synth::split_case_repeat(
            params,
            &self.examples,
            case - 1,
            repeat - 1,
        ))
    }
}

/// Windows per point of `layout` among `examples`.
pub fn count_per_point(layout: &Layout, examples: &[Example]) -> Vec<PointWindows> {
    let mut counts = vec![0usize; layout.point_count()];
    for e in examples {
        if let Some(c) = counts.get_mut(e.point) {
            *c += 1;
        }
    }
    layout
        .points()
        .iter()
        .zip(counts)
        .map(|(p, windows)| PointWindows {
            point: p.spec.name.clone(),
            windows,
        })
        .collect()
}

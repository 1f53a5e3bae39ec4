//! A labelled data set on disk, as `rlcnn synth` writes it and `rlcnn train`
//! and `rlcnn eval` read it:
//!
//! - `windows.npy`: `[N, 400, 6]` f32, raw (unnormalized) windows;
//! - `labels.csv`: `window, point, region, half, radial_index, trial,
//!   onset_sample, true_onset_sample, recording`, one row per window;
//! - `dataset.json`: the generator's parameters (so the case splits can be
//!   re-derived), counts, and each case's zero-shot points;
//! - `recordings/`: the trial recordings (CSV), when written.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::core::localization::Region;
use crate::core::window::Window;
use crate::error::{Error, Result};
use crate::pipeline::input::{write_npy_windows, NpyWindows};
use crate::research::synth::{self, CaseSplit, Example, SynthParams, CASES};

/// `dataset.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Manifest {
    /// The generator and its version.
    pub generator: String,
    /// Its parameters.
    pub params: SynthParams,
    /// Windows in the set.
    pub windows: usize,
    /// Trials the detector did not cut exactly one whole window from.
    pub dropped_trials: usize,
    /// The five cases (zero-shot splits).
    pub cases: Vec<CaseManifest>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
/// One case of the data set.
pub struct CaseManifest {
    /// 1-based, as in the paper.
    pub case: usize,
    /// The points held out of training, one per region.
    pub zero_shot_points: Vec<usize>,
    /// Windows at those points.
    pub zero_shot_windows: usize,
    /// Windows at the other points.
    pub collision_point_windows: usize,
}

/// A data set read back: windows and labels, in file order.
pub struct LabeledSet {
    /// The data set's folder.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
    /// Every window, with its label.
    pub examples: Vec<Example>,
}

impl LabeledSet {
    /// The train / validation / test indices of case `case` (1-based).
    pub fn split(&self, case: usize) -> Result<CaseSplit> {
        self.split_repeat(case, 1)
    }

    /// The split of case `case` in repeat `repeat` (both 1-based): the same
    /// test set, another train / validation split per repeat.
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
        Ok(synth::split_case_repeat(
            &self.manifest.params,
            &self.examples,
            case - 1,
            repeat - 1,
        ))
    }
}

fn manifest_of(params: &SynthParams, examples: &[Example], dropped: usize) -> Manifest {
    Manifest {
        generator: format!("rlcnn synth {}", env!("CARGO_PKG_VERSION")),
        params: params.clone(),
        windows: examples.len(),
        dropped_trials: dropped,
        cases: (0..CASES)
            .map(|c| {
                let split = synth::split_case(params, examples, c);
                CaseManifest {
                    case: c + 1,
                    zero_shot_points: split.zero_shot_points.to_vec(),
                    zero_shot_windows: split.test.len(),
                    collision_point_windows: split.train.len() + split.validation.len(),
                }
            })
            .collect(),
    }
}

/// Writes `windows.npy`, `labels.csv` and `dataset.json` into `dir`.
pub fn write(dir: &Path, params: &SynthParams, set: &synth::DataSet) -> Result<Manifest> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let windows: Vec<Window> = set.examples.iter().map(|e| e.window.clone()).collect();
    write_npy_windows(dir.join("windows.npy"), &windows)?;
    let labels_path = dir.join("labels.csv");
    let mut labels = csv::Writer::from_path(&labels_path)
        .map_err(|e| Error::input(&labels_path, e.to_string()))?;
    let csv_err = |e: csv::Error| Error::input(&labels_path, e.to_string());
    labels
        .write_record([
            "window",
            "point",
            "region",
            "half",
            "radial_index",
            "trial",
            "onset_sample",
            "true_onset_sample",
            "recording",
        ])
        .map_err(csv_err)?;
    let points = synth::points(params);
    for (i, e) in set.examples.iter().enumerate() {
        let point = points[e.point];
        labels
            .write_record([
                i.to_string(),
                e.point.to_string(),
                e.region.to_string(),
                e.region.half().label().to_string(),
                point.radial_index.to_string(),
                e.trial.to_string(),
                e.onset_sample.to_string(),
                e.true_onset_sample.to_string(),
                synth::trial_file_name(point, e.trial),
            ])
            .map_err(csv_err)?;
    }
    labels.flush().map_err(|e| Error::io(&labels_path, e))?;
    let manifest = manifest_of(params, &set.examples, set.dropped);
    let json = serde_json::to_string_pretty(&manifest).expect("serializable");
    let manifest_path = dir.join("dataset.json");
    std::fs::write(&manifest_path, json + "\n").map_err(|e| Error::io(&manifest_path, e))?;
    Ok(manifest)
}

/// Reads a data set written by [`write()`], checking windows against labels.
pub fn read(dir: &Path) -> Result<LabeledSet> {
    let manifest_path = dir.join("dataset.json");
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| Error::io(&manifest_path, e))?;
    let manifest: Manifest = serde_json::from_str(&text)
        .map_err(|e| Error::input(&manifest_path, format!("not a data set manifest: {e}")))?;
    let windows_path = dir.join("windows.npy");
    let mut npy = NpyWindows::open(&windows_path)?;
    let windows = npy.next_chunk(npy.len())?;
    let labels_path = dir.join("labels.csv");
    let mut reader = csv::Reader::from_path(&labels_path)
        .map_err(|e| Error::input(&labels_path, e.to_string()))?;
    let mut examples = Vec::with_capacity(windows.len());
    let mut windows = windows.into_iter();
    for (row, record) in reader.records().enumerate() {
        let line = row + 2;
        let record = record.map_err(|e| Error::input(&labels_path, format!("line {line}: {e}")))?;
        let field = |k: usize, name: &str| -> Result<usize> {
            record.get(k).and_then(|v| v.parse().ok()).ok_or_else(|| {
                Error::input(
                    &labels_path,
                    format!("line {line}: column {name} is not a whole number"),
                )
            })
        };
        let region = record.get(2).and_then(Region::parse).ok_or_else(|| {
            Error::input(&labels_path, format!("line {line}: region is not R1–R8"))
        })?;
        let window = windows.next().ok_or_else(|| {
            Error::input(
                &labels_path,
                format!(
                    "line {line}: more labels than the {} windows",
                    manifest.windows
                ),
            )
        })?;
        examples.push(Example {
            window,
            point: field(1, "point")?,
            region,
            trial: field(5, "trial")?,
            onset_sample: field(6, "onset_sample")?,
            true_onset_sample: field(7, "true_onset_sample")?,
        });
    }
    if windows.next().is_some() || examples.len() != manifest.windows {
        return Err(Error::input(
            dir,
            format!(
                "windows.npy, labels.csv and dataset.json disagree on the number of windows ({} labels, {} in the manifest)",
                examples.len(),
                manifest.windows
            ),
        ));
    }
    Ok(LabeledSet {
        dir: dir.to_path_buf(),
        manifest,
        examples,
    })
}

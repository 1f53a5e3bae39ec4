//! Building a data set from a lab's recordings and labels table (`rlcnn
//! dataset build`).
//!
//! The table has one row per collision: `recording` (a path relative to the
//! table, in any format `score` reads), `point` (a point name in the
//! layout), optionally `onset_s` or `onset_sample` (where a recording holds
//! several collisions: the window is cut there), `trial`, `configuration`,
//! and any other columns, kept as metadata. A row without an onset has its
//! recording segmented with the shipped detector, which must find exactly
//! one collision.
//!
//! Every row is accounted for: each that gives no window is in the
//! manifest's `rejected` with its line and why. Recordings are read one at a
//! time, a chunk of samples at a time, and each window is appended to
//! `windows.npy` as it is cut, so memory stays bounded whatever the set's
//! size. The set is written into a hidden folder beside `--out` and renamed
//! to it when complete: it appears whole or not at all.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::labels_table::{read_labels, LabelRow, Onset};
use super::{sha256_of_file, DatasetWriter, Example, Manifest, RejectedRow, FORMAT};
use crate::core::layout::Layout;
use crate::core::localization::Region;
use crate::core::model::{AXES, SAMPLE_RATE_HZ, WINDOW_SAMPLES};
use crate::core::window::{check_values, Window};
use crate::error::{Error, Result};
use crate::pipeline::collisions::CollisionScanner;
use crate::pipeline::recording::{CsvFormat, McapOptions, Sample};
use crate::pipeline::resample::{AtModelRate, RecordingOptions};
use crate::pipeline::segment::DetectorParams;

/// How recordings are read and segmented.
#[derive(Clone, Debug, PartialEq)]
pub struct BuildOptions {
    /// How recordings are read (CSV columns, the rate of NPY recordings,
    /// the ROS 2 topic). Recordings must be at the model's rate.
    pub recording: RecordingOptions,
    /// The collision detector, for rows without an onset.
    pub detector: DetectorParams,
    /// Samples before the onset in each window.
    pub pre_trigger_samples: usize,
    /// Samples read from a recording at a time.
    pub chunk_samples: usize,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            recording: RecordingOptions {
                csv: CsvFormat::default(),
                npy_rate_hz: SAMPLE_RATE_HZ,
                resample: false,
                mcap: McapOptions::default(),
            },
            detector: DetectorParams::default(),
            pre_trigger_samples: crate::core::model::PRE_TRIGGER_SAMPLES,
            chunk_samples: 1 << 14,
        }
    }
}

/// What a build made: the manifest (counts, sources, rejections) and how
/// many label rows the table had.
#[derive(Clone, Debug, PartialEq)]
pub struct Built {
    /// The data set's manifest.
    pub manifest: Manifest,
    /// Label rows in the table.
    pub label_rows: usize,
}

/// Builds the data set `out` from the labels table `labels` and `layout`.
/// `out` must not exist yet, or be an empty folder. Refused, writing
/// nothing, when no row gives a window.
pub fn build(labels: &Path, layout: &Layout, out: &Path, options: &BuildOptions) -> Result<Built> {
    layout
        .validate()
        .map_err(|e| Error::InvalidArgument(format!("the layout: {e}")))?;
    let empty_folder = check_out(out)?;
    let table = read_labels(labels, layout)?;
    let label_rows = table.rows.len() + table.rejected.len();
    let base = labels.parent().map_or_else(PathBuf::new, Path::to_path_buf);
    let table_name = labels
        .file_name()
        .map_or_else(|| "labels.csv".into(), |n| n.to_string_lossy().into_owned());
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = out
        .file_name()
        .ok_or_else(|| Error::InvalidArgument(format!("--out {} names no folder", out.display())))?
        .to_string_lossy()
        .into_owned();
    let staging = tempfile::Builder::new()
        .prefix(&format!(".{name}."))
        .suffix(".partial")
        .tempdir_in(&parent)
        .map_err(|e| Error::io(&parent, e))?;
    let mut writer = DatasetWriter::create(staging.path(), layout, &table.extra_columns)?;
    let mut sources = vec![sha256_of_file(labels, &table_name)?];
    let mut rejected = table.rejected;
    // Rows by recording, in the order recordings first appear.
    let mut order: Vec<(String, Vec<&LabelRow>)> = Vec::new();
    let mut slot: HashMap<&str, usize> = HashMap::new();
    for row in &table.rows {
        let i = *slot.entry(row.recording.as_str()).or_insert_with(|| {
            order.push((row.recording.clone(), Vec::new()));
            order.len() - 1
        });
        order[i].1.push(row);
    }
    for (recording, rows) in &order {
        let path = base.join(recording);
        let outcomes = match source_files(&path, recording) {
            Ok(files) => {
                for (file, name) in files {
                    sources.push(sha256_of_file(&file, &name)?);
                }
                cut_recording(&path, rows, options)
            }
            Err(reason) => rows.iter().map(|_| Err(reason.clone())).collect(),
        };
        for (row, outcome) in rows.iter().zip(outcomes) {
            match outcome {
                Ok((window, onset_sample)) => {
                    writer.push(&example(layout, row, window, onset_sample))?
                }
                Err(reason) => rejected.push(RejectedRow {
                    line: row.line,
                    recording: row.recording.clone(),
                    reason,
                }),
            }
        }
    }
    rejected.sort_by_key(|r| r.line);
    if writer.windows() == 0 {
        let reasons: Vec<String> = rejected
            .iter()
            .take(20)
            .map(|r| format!("line {}: {}: {}", r.line, r.recording, r.reason))
            .collect();
        return Err(Error::input(
            labels,
            format!(
                "none of its {label_rows} label rows gave a window, so no data set was written:\n  {}",
                reasons.join("\n  ")
            ),
        ));
    }
    let manifest = writer.finish(Manifest {
        format: FORMAT,
        generator: format!("rlcnn dataset build {}", env!("CARGO_PKG_VERSION")),
        synth_params: None,
        windows: 0,
        windows_per_point: Vec::new(),
        extra_columns: Vec::new(),
        sources,
        rejected,
        dropped_trials: 0,
        cases: Vec::new(),
    })?;
    let staged = staging.keep();
    if empty_folder {
        std::fs::remove_dir(out).map_err(|e| Error::io(out, e))?;
    }
    std::fs::rename(&staged, out).map_err(|e| {
        let _ = std::fs::remove_dir_all(&staged);
        Error::io(out, e)
    })?;
    Ok(Built {
        manifest,
        label_rows,
    })
}

/// Refuses an `--out` that exists and is not an empty folder; `true` when it
/// is one (replaced by the set).
fn check_out(out: &Path) -> Result<bool> {
    match std::fs::symlink_metadata(out) {
        Err(_) => Ok(false),
        Ok(meta) if meta.is_dir() => {
            let mut entries = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
            if entries.next().is_some() {
                Err(Error::InvalidArgument(format!(
                    "--out {} exists and is not empty: name a new folder (a data set is written whole, never into or over another)",
                    out.display()
                )))
            } else {
                Ok(true)
            }
        }
        Ok(_) => Err(Error::InvalidArgument(format!(
            "--out {} exists and is not a folder: name a new folder for the data set",
            out.display()
        ))),
    }
}

/// The files of a recording with their names for the manifest: the file, or
/// every file of a rosbag2 folder. `Err`: why it cannot be used.
fn source_files(path: &Path, name: &str) -> std::result::Result<Vec<(PathBuf, String)>, String> {
    let meta = std::fs::metadata(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => format!("no such file: {}", path.display()),
        _ => format!("cannot be read: {}: {e}", path.display()),
    })?;
    if !meta.is_dir() {
        return Ok(vec![(path.to_path_buf(), name.to_string())]);
    }
    let mut files: Vec<(PathBuf, String)> = std::fs::read_dir(path)
        .map_err(|e| format!("cannot be read: {}: {e}", path.display()))?
        .filter_map(|entry| entry.ok())
        .filter(|entry| entry.path().is_file())
        .map(|entry| {
            let file = entry.file_name().to_string_lossy().into_owned();
            (
                entry.path(),
                format!("{}/{file}", name.trim_end_matches('/')),
            )
        })
        .collect();
    files.sort();
    Ok(files)
}

fn example(layout: &Layout, row: &LabelRow, window: Window, onset_sample: usize) -> Example {
    let p = layout.points()[row.point];
    Example {
        window,
        point: row.point,
        region: Region::from_index(p.region).expect("a layout's region index fits"),
        group: p.group,
        recording: row.recording.clone(),
        trial: row.trial.clone(),
        configuration: row.configuration.clone(),
        onset_sample,
        true_onset_sample: None,
        extra: row.extra.clone(),
    }
}

type Outcome = std::result::Result<(Window, usize), String>;

/// Each row's window (and its onset) or why it has none: the recording read
/// once for its row without an onset, once for its rows with one.
fn cut_recording(path: &Path, rows: &[&LabelRow], options: &BuildOptions) -> Vec<Outcome> {
    let mut outcomes: Vec<Option<Outcome>> = vec![None; rows.len()];
    let unreadable = |e: Error| format!("cannot be read: {e}");
    if let Some(i) = rows.iter().position(|r| r.onset.is_none()) {
        outcomes[i] = Some(
            detect_one(path, options)
                .map_err(unreadable)
                .and_then(|r| r),
        );
    }
    let cuts: Vec<usize> = (0..rows.len())
        .filter(|&i| rows[i].onset.is_some())
        .collect();
    if !cuts.is_empty() {
        let onsets: Vec<Onset> = cuts
            .iter()
            .map(|&i| rows[i].onset.expect("filtered"))
            .collect();
        match cut_at(path, &onsets, options) {
            Ok(windows) => {
                for (&i, w) in cuts.iter().zip(windows) {
                    outcomes[i] = Some(w);
                }
            }
            Err(e) => {
                let reason = unreadable(e);
                for &i in &cuts {
                    outcomes[i] = Some(Err(reason.clone()));
                }
            }
        }
    }
    outcomes
        .into_iter()
        .map(|o| o.expect("every row has an outcome"))
        .collect()
}

/// The recording's one collision, found by the detector.
fn detect_one(path: &Path, options: &BuildOptions) -> Result<Outcome> {
    let recording = AtModelRate::open(path, &options.recording, SAMPLE_RATE_HZ)?;
    let mut scanner =
        CollisionScanner::new(recording, options.detector, options.pre_trigger_samples)?;
    let mut first = None;
    let mut onsets = Vec::new();
    while let Some(collisions) = scanner.next_collisions(options.chunk_samples)? {
        for c in collisions {
            onsets.push(c.onset_sample);
            if first.is_none() {
                first = Some(c);
            }
        }
    }
    Ok(match (first, onsets.len()) {
        (None, _) => Err("no collision found by the detector".into()),
        (Some(c), 1) => match c.window {
            Ok(window) => Ok((window, c.onset_sample)),
            Err(rejection @ crate::core::window::Rejection::TooCloseToEdge { .. }) => Err(format!(
                "window too close to the recording's edge: {rejection}"
            )),
            Err(rejection) => Err(format!("window refused: {rejection}")),
        },
        (Some(_), n) => Err(format!(
            "{n} collisions where one was expected (onsets at samples {}); give each its onset_s or onset_sample",
            onsets
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        )),
    })
}

/// The windows at `onsets`, read in one pass a chunk at a time.
fn cut_at(path: &Path, onsets: &[Onset], options: &BuildOptions) -> Result<Vec<Outcome>> {
    let mut recording = AtModelRate::open(path, &options.recording, SAMPLE_RATE_HZ)?;
    let rate = recording.source.sample_rate_hz();
    let pre = options.pre_trigger_samples;
    struct Cut {
        onset: usize,
        start: usize,
        values: Vec<f32>,
        outcome: Option<Outcome>,
    }
    let mut cuts: Vec<Cut> = onsets
        .iter()
        .map(|o| {
            let onset = match *o {
                Onset::Sample(n) => n,
                Onset::Seconds(s) => (s * rate).round() as usize,
            };
            let outcome = (onset < pre).then(|| {
                Err(format!(
                    "window too close to the recording's edge: onset at sample {onset}, {pre} samples of the window come before it"
                ))
            });
            Cut {
                onset,
                start: onset.saturating_sub(pre),
                values: Vec::new(),
                outcome,
            }
        })
        .collect();
    let mut chunk: Vec<Sample> = Vec::with_capacity(options.chunk_samples);
    // The file's sample number of the chunk's first sample.
    let mut at = 0usize;
    loop {
        chunk.clear();
        let n = recording
            .source
            .read_chunk(options.chunk_samples, &mut chunk)?;
        if n == 0 {
            // A gap in time ends the run: a window begun in it cannot go on.
            let next = recording.source.next_run()?;
            for cut in cuts
                .iter_mut()
                .filter(|c| c.outcome.is_none() && !c.values.is_empty())
            {
                cut.outcome = Some(Err(match next {
                    Some(run) => format!(
                        "window at onset sample {} crosses a gap in the recording's time (sample {})",
                        cut.onset, run.first_sample
                    ),
                    None => format!(
                        "window too close to the recording's edge: onset at sample {}, the recording ends at sample {at}",
                        cut.onset
                    ),
                }));
            }
            match next {
                Some(run) => {
                    at = run.first_sample;
                    continue;
                }
                None => break,
            }
        }
        let end = at + n;
        for cut in cuts.iter_mut().filter(|c| c.outcome.is_none()) {
            let have = cut.values.len() / AXES;
            let from = cut.start + have;
            // `from < at`: the window began before this run; refused below.
            if from >= end || from < at {
                continue;
            }
            let hi = (cut.start + WINDOW_SAMPLES).min(end);
            for s in &chunk[from - at..hi - at] {
                cut.values.extend_from_slice(s);
            }
            if cut.values.len() == WINDOW_SAMPLES * AXES {
                let values = std::mem::take(&mut cut.values);
                cut.outcome = Some(match check_values(&values, None) {
                    Some(rejection) => Err(format!("window refused: {rejection}")),
                    None => Ok((
                        Window::from_values(values).expect("a whole window"),
                        cut.onset,
                    )),
                });
            }
        }
        at = end;
    }
    Ok(cuts
        .into_iter()
        .map(|c| {
            c.outcome.unwrap_or_else(|| {
                Err(format!(
                    "window too close to the recording's edge: onset at sample {}, the recording ends at sample {at}",
                    c.onset
                ))
            })
        })
        .collect())
}

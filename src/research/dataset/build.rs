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
    let places = places(layout);
    for (recording, rows) in &order {
        let path = base.join(recording);
        // Each window goes to the writer as soon as it is cut.
        let mut emit = |row: &LabelRow, outcome: Outcome| -> Result<()> {
            match outcome {
                Ok((window, onset_sample)) => {
                    writer.push(&example(&places, row, window, onset_sample))
                }
                Err(reason) => {
                    rejected.push(RejectedRow {
                        line: row.line,
                        recording: row.recording.clone(),
                        reason,
                    });
                    Ok(())
                }
            }
        };
        match source_files(&path, recording) {
            Ok(files) => {
                for (file, name) in files {
                    sources.push(sha256_of_file(&file, &name)?);
                }
                cut_recording(&path, rows, options, &mut emit)?;
            }
            Err(reason) => {
                for row in rows {
                    emit(row, Err(reason.clone()))?;
                }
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

/// (region, group) of each point, in layout order.
fn places(layout: &Layout) -> Vec<(Region, usize)> {
    layout
        .points()
        .iter()
        .map(|p| {
            let region = Region::from_index(p.region).expect("a layout's region index fits");
            (region, p.group)
        })
        .collect()
}

fn example(
    places: &[(Region, usize)],
    row: &LabelRow,
    window: Window,
    onset_sample: usize,
) -> Example {
    let (region, group) = places[row.point];
    Example {
        window,
        point: row.point,
        region,
        group,
        recording: row.recording.clone(),
        trial: row.trial.clone(),
        configuration: row.configuration.clone(),
        onset_sample,
        true_onset_sample: None,
        extra: row.extra.clone(),
    }
}

type Outcome = std::result::Result<(Window, usize), String>;

/// Gives each row its window (and its onset) or why it has none, each window
/// as soon as it is cut: the recording read once for its row without an
/// onset, once for its rows with one. `Err` only when `emit` fails.
fn cut_recording(
    path: &Path,
    rows: &[&LabelRow],
    options: &BuildOptions,
    emit: &mut dyn FnMut(&LabelRow, Outcome) -> Result<()>,
) -> Result<()> {
    let unreadable = |e: Error| format!("cannot be read: {e}");
    if let Some(row) = rows.iter().find(|r| r.onset.is_none()) {
        emit(
            row,
            detect_one(path, options)
                .map_err(unreadable)
                .and_then(|r| r),
        )?;
    }
    let cuts: Vec<&LabelRow> = rows.iter().copied().filter(|r| r.onset.is_some()).collect();
    if cuts.is_empty() {
        return Ok(());
    }
    let mut done = vec![false; cuts.len()];
    let mut failed_emit = None;
    let read = cut_at(path, &cuts, options, &mut |i, outcome| {
        done[i] = true;
        if failed_emit.is_none() {
            failed_emit = emit(cuts[i], outcome).err();
        }
    });
    if let Some(e) = failed_emit {
        return Err(e);
    }
    if let Err(e) = read {
        // What was cut before the failure stays; the rest cannot be.
        let reason = unreadable(e);
        for (row, _) in cuts.iter().zip(&done).filter(|(_, done)| !**done) {
            emit(row, Err(reason.clone()))?;
        }
    }
    Ok(())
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

/// One window to cut.
struct Cut {
    /// Its row among the recording's rows with an onset.
    row: usize,
    onset: usize,
    start: usize,
    values: Vec<f32>,
}

/// Cuts the window of each of `rows` at its onset, in one pass over the
/// recording a chunk at a time, calling `emit` with each row's outcome as
/// soon as it is known (in onset order). Only the windows under way are
/// held, however many the recording has. `Err`: the recording failed to
/// read (the rows not yet emitted have no outcome).
fn cut_at(
    path: &Path,
    rows: &[&LabelRow],
    options: &BuildOptions,
    emit: &mut dyn FnMut(usize, Outcome),
) -> Result<()> {
    let mut recording = AtModelRate::open(path, &options.recording, SAMPLE_RATE_HZ)?;
    let rate = recording.source.sample_rate_hz();
    let pre = options.pre_trigger_samples;
    let edge = |onset: usize, end: usize| {
        format!(
            "window too close to the recording's edge: onset at sample {onset}, the recording ends at sample {end}"
        )
    };
    let mut pending: Vec<Cut> = Vec::new();
    for (row, r) in rows.iter().enumerate() {
        let onset = match r.onset.expect("rows with an onset") {
            Onset::Sample(n) => n,
            Onset::Seconds(s) => (s * rate).round() as usize,
        };
        if onset < pre {
            emit(row, Err(format!(
                "window too close to the recording's edge: onset at sample {onset}, {pre} samples of the window come before it"
            )));
            continue;
        }
        pending.push(Cut {
            row,
            onset,
            start: onset - pre,
            values: Vec::new(),
        });
    }
    // Latest start first, so the next to begin is at the end.
    pending.sort_by_key(|c| std::cmp::Reverse((c.start, c.row)));
    let mut active: Vec<Cut> = Vec::new();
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
            for cut in active.drain(..) {
                emit(cut.row, Err(match next {
                    Some(run) => format!(
                        "window at onset sample {} crosses a gap in the recording's time (sample {})",
                        cut.onset, run.first_sample
                    ),
                    None => edge(cut.onset, at),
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
        while pending.last().is_some_and(|c| c.start < end) {
            let cut = pending.pop().expect("checked");
            if cut.start < at {
                // It began before this run (in a gap, or a run too short).
                emit(
                    cut.row,
                    Err(format!(
                    "window at onset sample {} crosses a gap in the recording's time (sample {at})",
                    cut.onset
                )),
                );
            } else {
                active.push(cut);
            }
        }
        let mut i = 0;
        while i < active.len() {
            let cut = &mut active[i];
            let from = cut.start + cut.values.len() / AXES;
            let hi = (cut.start + WINDOW_SAMPLES).min(end);
            for s in &chunk[from - at..hi - at] {
                cut.values.extend_from_slice(s);
            }
            if cut.values.len() < WINDOW_SAMPLES * AXES {
                i += 1;
                continue;
            }
            // In start order: windows are written in onset order.
            let cut = active.remove(i);
            emit(
                cut.row,
                match check_values(&cut.values, None) {
                    Some(rejection) => Err(format!("window refused: {rejection}")),
                    None => Ok((
                        Window::from_values(cut.values).expect("a whole window"),
                        cut.onset,
                    )),
                },
            );
        }
        at = end;
    }
    for cut in pending.into_iter().rev() {
        emit(cut.row, Err(edge(cut.onset, at)));
    }
    Ok(())
}

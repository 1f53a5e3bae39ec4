//! A lab's labels table: one row per collision, read and checked before any
//! recording is opened. A row that cannot give a window (a point not in the
//! layout, a bad onset, a duplicate) is kept as a rejection with its line;
//! a table that is not one (no `recording` or `point` column, a column twice,
//! a malformed CSV line) is an error naming the file and line.

use std::collections::HashMap;
use std::path::Path;

use super::{RejectedRow, LABEL_COLUMNS};
use crate::core::layout::Layout;
use crate::error::{Error, Result};

/// Where in its recording a row's collision is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Onset {
    /// Seconds from the recording's first sample.
    Seconds(f64),
    /// The recording's own sample number (0-based).
    Sample(usize),
}

/// One usable row.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct LabelRow {
    /// Its line in the table (1 is the header).
    pub line: usize,
    /// The recording, as the table names it (relative to the table).
    pub recording: String,
    /// The collision's onset; `None`: the detector finds the recording's one collision.
    pub onset: Option<Onset>,
    /// The point (global index in the layout).
    pub point: usize,
    /// The trial, where given.
    pub trial: Option<String>,
    /// The joint configuration, where given.
    pub configuration: Option<String>,
    /// The extra columns' values.
    pub extra: Vec<String>,
}

/// The table, read.
pub(super) struct LabelsTable {
    /// Usable rows, in file order.
    pub rows: Vec<LabelRow>,
    /// Rows refused already, with why.
    pub rejected: Vec<RejectedRow>,
    /// The columns kept as metadata, in order.
    pub extra_columns: Vec<String>,
}

/// Columns the table gives meaning to.
const KNOWN: [&str; 6] = [
    "recording",
    "point",
    "onset_s",
    "onset_sample",
    "trial",
    "configuration",
];

/// Reads the labels table at `path` for `layout`.
pub(super) fn read_labels(path: &Path, layout: &Layout) -> Result<LabelsTable> {
    crate::core::files::require_regular_file(path)?;
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| Error::input(path, e.to_string()))?;
    let header: Vec<String> = reader
        .headers()
        .map_err(|e| Error::input(path, format!("line 1: {e}")))?
        .iter()
        .map(String::from)
        .collect();
    let column = |name: &str| header.iter().position(|h| h == name);
    for (i, name) in header.iter().enumerate() {
        if name.is_empty() {
            return Err(Error::input(
                path,
                format!("line 1: column {} has no name", i + 1),
            ));
        }
        if header[..i].contains(name) {
            return Err(Error::input(
                path,
                format!("line 1: column {name:?} appears twice"),
            ));
        }
        if !KNOWN.contains(&name.as_str()) && LABEL_COLUMNS.contains(&name.as_str()) {
            return Err(Error::input(
                path,
                format!(
                    "line 1: column {name:?} is one the data set writes itself ({}); rename it to keep it",
                    LABEL_COLUMNS.join(", ")
                ),
            ));
        }
    }
    let (recording, point) = match (column("recording"), column("point")) {
        (Some(r), Some(p)) => (r, p),
        _ => {
            return Err(Error::input(
                path,
                format!(
                    "line 1: a labels table needs the columns recording and point (it has {})",
                    header.join(", ")
                ),
            ))
        }
    };
    let (onset_s, onset_sample) = (column("onset_s"), column("onset_sample"));
    if onset_s.is_some() && onset_sample.is_some() {
        return Err(Error::input(
            path,
            "line 1: give the onset as onset_s or as onset_sample, not both",
        ));
    }
    let (trial, configuration) = (column("trial"), column("configuration"));
    let extra: Vec<usize> = (0..header.len())
        .filter(|&i| !KNOWN.contains(&header[i].as_str()))
        .collect();
    let point_of: HashMap<String, usize> = layout
        .points()
        .iter()
        .map(|p| (p.spec.name.clone(), p.index))
        .collect();
    let mut table = LabelsTable {
        rows: Vec::new(),
        rejected: Vec::new(),
        extra_columns: extra.iter().map(|&i| header[i].clone()).collect(),
    };
    // (recording, onset text) → the first line that named it.
    let mut seen: HashMap<(String, String), usize> = HashMap::new();
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e
                .position()
                .map_or(String::new(), |p| format!("line {}: ", p.line()));
            Error::input(path, format!("{line}{e}"))
        })?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        let get = |k: Option<usize>| k.and_then(|k| record.get(k)).unwrap_or("");
        let recording_name = get(Some(recording)).to_string();
        let mut reject = |reason: String| {
            table.rejected.push(RejectedRow {
                line,
                recording: recording_name.clone(),
                reason,
            })
        };
        if recording_name.is_empty() {
            reject("names no recording".into());
            continue;
        }
        let Some(&point_index) = point_of.get(get(Some(point))) else {
            reject(format!(
                "point {:?} is not in the layout {:?}",
                get(Some(point)),
                layout.name
            ));
            continue;
        };
        let onset = match (get(onset_s), get(onset_sample)) {
            ("", "") => None,
            (s, "") => match s.parse::<f64>() {
                Ok(v) if v.is_finite() && v >= 0.0 => Some(Onset::Seconds(v)),
                _ => {
                    reject(format!(
                        "onset_s {s:?} is not a time in seconds (0 or more)"
                    ));
                    continue;
                }
            },
            (_, n) => match n.parse::<usize>() {
                Ok(v) => Some(Onset::Sample(v)),
                Err(_) => {
                    reject(format!(
                        "onset_sample {n:?} is not a sample number (0 or more)"
                    ));
                    continue;
                }
            },
        };
        let key = (
            recording_name.clone(),
            format!("{}{}", get(onset_s), get(onset_sample)),
        );
        if let Some(first) = seen.get(&key) {
            reject(format!(
                "duplicate of line {first}: the same recording{}",
                if key.1.is_empty() {
                    " without an onset (its one collision is labelled once)".to_string()
                } else {
                    format!(" and onset {}", key.1)
                }
            ));
            continue;
        }
        seen.insert(key, line);
        let optional = |k: Option<usize>| Some(get(k).to_string()).filter(|v| !v.is_empty());
        table.rows.push(LabelRow {
            line,
            recording: recording_name,
            onset,
            point: point_index,
            trial: optional(trial),
            configuration: optional(configuration),
            extra: extra
                .iter()
                .map(|&k| record.get(k).unwrap_or("").to_string())
                .collect(),
        });
    }
    Ok(table)
}

//! Reading a data set back: format 2, and the format-1 folders earlier
//! versions of `rlcnn synth` wrote.

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

use super::{count_per_point, CasePreset, Example, LabeledSet, Manifest, FORMAT, LABEL_COLUMNS};
use crate::core::layout::Layout;
use crate::core::localization::Region;
use crate::core::window::Window;
use crate::error::{Error, Result};
use crate::pipeline::input::NpyWindows;
use crate::research::synth::SynthParams;

/// Reads a data set (format 2, or format 1 without a `layout.toml`),
/// checking its windows, labels, layout and manifest against each other.
pub fn read(dir: &Path) -> Result<LabeledSet> {
    if !dir.join("layout.toml").exists() && dir.join("dataset.json").is_file() {
        return read_format_1(dir);
    }
    let layout_path = dir.join("layout.toml");
    let text = std::fs::read_to_string(&layout_path).map_err(|e| Error::io(&layout_path, e))?;
    let layout = Layout::from_toml_str(&text).map_err(|e| Error::input(&layout_path, e))?;
    let manifest_path = dir.join("dataset.json");
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| Error::io(&manifest_path, e))?;
    let manifest: Manifest = serde_json::from_str(&text)
        .map_err(|e| Error::input(&manifest_path, format!("not a data set manifest: {e}")))?;
    if manifest.format != FORMAT {
        return Err(Error::input(
            &manifest_path,
            format!(
                "data set format {}; this rlcnn reads formats 1 and {FORMAT}",
                manifest.format
            ),
        ));
    }
    let mut windows = read_windows(dir)?.into_iter();
    let labels_path = dir.join("labels.csv");
    let mut reader = csv::Reader::from_path(&labels_path)
        .map_err(|e| Error::input(&labels_path, e.to_string()))?;
    let header = reader
        .headers()
        .map_err(|e| Error::input(&labels_path, format!("line 1: {e}")))?
        .clone();
    let fixed: Vec<&str> = header.iter().take(LABEL_COLUMNS.len()).collect();
    let extra: Vec<String> = header
        .iter()
        .skip(LABEL_COLUMNS.len())
        .map(String::from)
        .collect();
    if fixed != LABEL_COLUMNS || extra != manifest.extra_columns {
        return Err(Error::input(
            &labels_path,
            format!(
                "line 1: expected the columns {} then the manifest's extra columns {:?}",
                LABEL_COLUMNS.join(","),
                manifest.extra_columns
            ),
        ));
    }
    let points = layout.points();
    let by_name: HashMap<&str, usize> = points
        .iter()
        .map(|p| (p.spec.name.as_str(), p.index))
        .collect();
    let regions = layout.region_names();
    let mut examples = Vec::with_capacity(manifest.windows);
    for (row, record) in reader.records().enumerate() {
        let line = row + 2;
        let bad = |what: String| Error::input(&labels_path, format!("line {line}: {what}"));
        let record = record.map_err(|e| bad(e.to_string()))?;
        let get = |k: usize| record.get(k).unwrap_or("");
        let whole = |k: usize| -> Result<usize> {
            get(k).parse().map_err(|_| {
                bad(format!(
                    "column {} is {:?}, not a whole number",
                    LABEL_COLUMNS[k],
                    get(k)
                ))
            })
        };
        let point = *by_name
            .get(get(1))
            .ok_or_else(|| bad(format!("point {:?} is not in layout.toml", get(1))))?;
        let p = points[point];
        let group = &layout.groups[p.group].name;
        if get(2) != regions[p.region] || get(3) != group {
            return Err(bad(format!(
                "point {} lies in region {} of group {} in layout.toml, not {} of {}",
                get(1),
                regions[p.region],
                group,
                get(2),
                get(3)
            )));
        }
        let optional = |k: usize| (!get(k).is_empty()).then(|| get(k).to_string());
        let true_onset_sample = match get(8) {
            "" => None,
            _ => Some(whole(8)?),
        };
        let window = next_window(&mut windows, &labels_path, line, manifest.windows)?;
        examples.push(Example {
            window,
            point,
            region: Region::from_index(p.region).expect("a layout's region index fits"),
            group: p.group,
            recording: get(4).to_string(),
            trial: optional(5),
            configuration: optional(6),
            onset_sample: whole(7)?,
            true_onset_sample,
            extra: (LABEL_COLUMNS.len()..record.len())
                .map(|k| get(k).to_string())
                .collect(),
        });
    }
    check_counts(
        dir,
        windows.next().is_some(),
        examples.len(),
        manifest.windows,
    )?;
    Ok(LabeledSet {
        dir: dir.to_path_buf(),
        manifest,
        layout,
        examples,
    })
}

fn read_windows(dir: &Path) -> Result<Vec<Window>> {
    let mut npy = NpyWindows::open(dir.join("windows.npy"))?;
    npy.next_chunk(npy.len())
}

fn next_window(
    windows: &mut impl Iterator<Item = Window>,
    labels_path: &Path,
    line: usize,
    expected: usize,
) -> Result<Window> {
    windows.next().ok_or_else(|| {
        Error::input(
            labels_path,
            format!("line {line}: more labels than the {expected} windows"),
        )
    })
}

fn check_counts(dir: &Path, windows_left: bool, labels: usize, manifest: usize) -> Result<()> {
    if windows_left || labels != manifest {
        return Err(Error::input(
            dir,
            format!(
                "windows.npy, labels.csv and dataset.json disagree on the number of windows ({labels} labels, {manifest} in the manifest)"
            ),
        ));
    }
    Ok(())
}

/// `dataset.json` of format 1.
#[derive(Deserialize)]
struct ManifestV1 {
    generator: String,
    params: SynthParams,
    windows: usize,
    dropped_trials: usize,
    cases: Vec<CaseV1>,
}

#[derive(Deserialize)]
struct CaseV1 {
    case: usize,
    zero_shot_points: Vec<usize>,
    zero_shot_windows: usize,
    collision_point_windows: usize,
}

/// Format 1: `labels.csv` is `window, point, region, half, radial_index,
/// trial, onset_sample, true_onset_sample, recording` with integer points
/// and trials, the layout the paper's for the generator's parameters.
fn read_format_1(dir: &Path) -> Result<LabeledSet> {
    let manifest_path = dir.join("dataset.json");
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| Error::io(&manifest_path, e))?;
    let old: ManifestV1 = serde_json::from_str(&text)
        .map_err(|e| Error::input(&manifest_path, format!("not a data set manifest: {e}")))?;
    let params = old.params;
    let layout = Layout::paper_with(params.inner_radius_mm, params.point_spacing_mm);
    let points = layout.points();
    let mut windows = read_windows(dir)?.into_iter();
    let labels_path = dir.join("labels.csv");
    let mut reader = csv::Reader::from_path(&labels_path)
        .map_err(|e| Error::input(&labels_path, e.to_string()))?;
    let mut examples = Vec::with_capacity(old.windows);
    for (row, record) in reader.records().enumerate() {
        let line = row + 2;
        let bad = |what: String| Error::input(&labels_path, format!("line {line}: {what}"));
        let record = record.map_err(|e| bad(e.to_string()))?;
        let field = |k: usize, name: &str| -> Result<usize> {
            record
                .get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| bad(format!("column {name} is not a whole number")))
        };
        let point = field(1, "point")?;
        let p = *points
            .get(point)
            .ok_or_else(|| bad(format!("point {point}: the paper's layout has 48 points")))?;
        let region = record
            .get(2)
            .and_then(Region::parse)
            .filter(|r| r.index() == p.region)
            .ok_or_else(|| bad(format!("region is not point {point}'s")))?;
        let window = next_window(&mut windows, &labels_path, line, old.windows)?;
        examples.push(Example {
            window,
            point,
            region,
            group: p.group,
            recording: format!("recordings/{}", record.get(8).unwrap_or("")),
            trial: Some(field(5, "trial")?.to_string()),
            configuration: None,
            onset_sample: field(6, "onset_sample")?,
            true_onset_sample: Some(field(7, "true_onset_sample")?),
            extra: Vec::new(),
        });
    }
    check_counts(dir, windows.next().is_some(), examples.len(), old.windows)?;
    let name = |p: usize| {
        points
            .get(p)
            .map_or_else(|| p.to_string(), |p| p.spec.name.clone())
    };
    let manifest = Manifest {
        format: 1,
        generator: old.generator,
        synth_params: Some(params),
        windows: old.windows,
        windows_per_point: count_per_point(&layout, &examples),
        extra_columns: Vec::new(),
        sources: Vec::new(),
        rejected: Vec::new(),
        dropped_trials: old.dropped_trials,
        cases: old
            .cases
            .into_iter()
            .map(|c| CasePreset {
                case: c.case,
                points: c.zero_shot_points.iter().map(|&p| name(p)).collect(),
                test_windows: c.zero_shot_windows,
                other_windows: c.collision_point_windows,
            })
            .collect(),
    };
    Ok(LabeledSet {
        dir: dir.to_path_buf(),
        manifest,
        layout,
        examples,
    })
}

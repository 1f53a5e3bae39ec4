//! Writing a data set: windows and label rows appended as they come (so a
//! set of any size streams through in bounded memory), the manifest last.

use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::{count_per_point, CasePreset, Example, Manifest, Source, FORMAT, LABEL_COLUMNS};
use crate::core::files::PendingFile;
use crate::core::layout::Layout;
use crate::core::model::{AXES, WINDOW_SAMPLES};
use crate::error::{Error, Result};
use crate::pipeline::npy::NpyStreamWriter;
use crate::research::synth::{self, SynthParams, CASES};

/// A data set being written into a folder: each file goes to a temporary
/// file beside its target and appears whole at [`DatasetWriter::finish`]
/// (dropped before, nothing of it appears).
pub struct DatasetWriter {
    dir: PathBuf,
    layout: Layout,
    extra_columns: Vec<String>,
    npy_file: PendingFile,
    npy: NpyStreamWriter<BufWriter<File>>,
    labels_file: PendingFile,
    labels: csv::Writer<BufWriter<File>>,
    examples_written: usize,
    counts: Vec<usize>,
}

impl DatasetWriter {
    /// Starts a data set in `dir` (which must exist) for `layout`, with the
    /// labels' `extra_columns` after the fixed ones.
    pub fn create(dir: &Path, layout: &Layout, extra_columns: &[String]) -> Result<Self> {
        let npy_path = dir.join("windows.npy");
        let npy_file = PendingFile::create(&npy_path)?;
        let npy = NpyStreamWriter::new(npy_file.writer()?, &[WINDOW_SAMPLES as u64, AXES as u64])
            .map_err(|e| Error::io(&npy_path, e))?;
        let labels_path = dir.join("labels.csv");
        let labels_file = PendingFile::create(&labels_path)?;
        let mut labels = csv::Writer::from_writer(labels_file.writer()?);
        let header = LABEL_COLUMNS
            .iter()
            .copied()
            .chain(extra_columns.iter().map(String::as_str));
        labels
            .write_record(header)
            .map_err(|e| Error::input(&labels_path, e.to_string()))?;
        Ok(DatasetWriter {
            dir: dir.to_path_buf(),
            layout: layout.clone(),
            extra_columns: extra_columns.to_vec(),
            npy_file,
            npy,
            labels_file,
            labels,
            examples_written: 0,
            counts: vec![0; layout.point_count()],
        })
    }

    /// Appends one window and its label row.
    pub fn push(&mut self, e: &Example) -> Result<()> {
        let labels_path = self.dir.join("labels.csv");
        let points = self.layout.points();
        let point = points.get(e.point).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "point index {} outside the layout's {} points",
                e.point,
                points.len()
            ))
        })?;
        if e.extra.len() != self.extra_columns.len() {
            return Err(Error::InvalidArgument(format!(
                "{} extra label values for {} extra columns",
                e.extra.len(),
                self.extra_columns.len()
            )));
        }
        let region = &self.layout.region_names()[point.region];
        let group = &self.layout.groups[point.group].name;
        let row = [
            self.examples_written.to_string(),
            point.spec.name.clone(),
            region.to_string(),
            group.clone(),
            e.recording.clone(),
            e.trial.clone().unwrap_or_default(),
            e.configuration.clone().unwrap_or_default(),
            e.onset_sample.to_string(),
            e.true_onset_sample
                .map(|s| s.to_string())
                .unwrap_or_default(),
        ];
        self.labels
            .write_record(row.iter().chain(&e.extra))
            .map_err(|err| Error::input(&labels_path, err.to_string()))?;
        self.npy
            .write_row(e.window.values())
            .map_err(|err| Error::io(self.dir.join("windows.npy"), err))?;
        self.counts[e.point] += 1;
        self.examples_written += 1;
        Ok(())
    }

    /// Windows appended so far.
    pub fn windows(&self) -> usize {
        self.examples_written
    }

    /// Windows appended so far at each point, in layout order.
    pub fn counts(&self) -> &[usize] {
        &self.counts
    }

    /// Completes the set: `manifest` gets the format, the layout's
    /// per-point counts, the window count and the extra columns; then
    /// `windows.npy`, `labels.csv`, `layout.toml` and `dataset.json` appear.
    pub fn finish(self, mut manifest: Manifest) -> Result<Manifest> {
        manifest.format = FORMAT;
        manifest.windows = self.examples_written;
        manifest.extra_columns = self.extra_columns.clone();
        manifest.windows_per_point = self
            .layout
            .points()
            .iter()
            .zip(&self.counts)
            .map(|(p, &windows)| super::PointWindows {
                point: p.spec.name.clone(),
                windows,
            })
            .collect();
        let npy_path = self.dir.join("windows.npy");
        let mut npy = self.npy.finish().map_err(|e| Error::io(&npy_path, e))?;
        std::io::Write::flush(&mut npy).map_err(|e| Error::io(&npy_path, e))?;
        drop(npy);
        let labels_path = self.dir.join("labels.csv");
        let labels = self
            .labels
            .into_inner()
            .map_err(|e| Error::io(&labels_path, e.into_error()))?;
        drop(labels);
        self.npy_file.commit()?;
        self.labels_file.commit()?;
        PendingFile::create(&self.dir.join("layout.toml"))?
            .write_all_and_commit(self.layout.to_toml_string().as_bytes())?;
        let json = serde_json::to_string_pretty(&manifest).expect("a manifest serializes") + "\n";
        PendingFile::create(&self.dir.join("dataset.json"))?
            .write_all_and_commit(json.as_bytes())?;
        Ok(manifest)
    }
}

/// The size and SHA-256 of a file, read a block at a time; `path` is the
/// name the manifest gives it.
pub fn sha256_of_file(file: &Path, path: &str) -> Result<Source> {
    let mut f = File::open(file).map_err(|e| Error::io(file, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(file, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        bytes += n as u64;
    }
    let sha256 = hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    Ok(Source {
        path: path.to_string(),
        bytes,
        sha256,
    })
}

/// Writes `rlcnn synth`'s data set into `dir` (created if missing): the
/// paper's layout for `params`, the five cases as hold-out presets.
/// `sources`: the recordings written beside it (none with `--no-recordings`).
pub fn write(
    dir: &Path,
    params: &SynthParams,
    set: &synth::DataSet,
    sources: Vec<Source>,
) -> Result<Manifest> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let layout = Layout::paper_with(params.inner_radius_mm, params.point_spacing_mm);
    let mut writer = DatasetWriter::create(dir, &layout, &[])?;
    for e in &set.examples {
        writer.push(e)?;
    }
    let names: Vec<String> = layout
        .points()
        .iter()
        .map(|p| p.spec.name.clone())
        .collect();
    let cases = (0..CASES)
        .map(|c| {
            let split = synth::split_case(params, &set.examples, c);
            CasePreset {
                case: c + 1,
                points: split
                    .zero_shot_points
                    .iter()
                    .map(|&p| names[p].clone())
                    .collect(),
                test_windows: split.test.len(),
                other_windows: split.train.len() + split.validation.len(),
            }
        })
        .collect();
    let manifest = Manifest {
        format: FORMAT,
        generator: format!("rlcnn synth {}", env!("CARGO_PKG_VERSION")),
        synth_params: Some(params.clone()),
        windows: set.examples.len(),
        windows_per_point: count_per_point(&layout, &set.examples),
        extra_columns: Vec::new(),
        sources,
        rejected: Vec::new(),
        dropped_trials: set.dropped,
        cases,
    };
    writer.finish(manifest)
}

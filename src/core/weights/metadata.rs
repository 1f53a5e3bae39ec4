//! The string metadata of a weights file: what scoring must reproduce from training.

use std::collections::BTreeMap;

use crate::core::layout::Layout;
use crate::core::model::{Architecture, AXES, AXIS_NAMES, WINDOW_SAMPLES};
use crate::core::window::Window;

mod parser;
use parser::Parser;

/// Metadata keys, documented in docs/src/weights.md.
pub mod keys {
    /// Metadata key: the file format's name.
    pub const FORMAT: &str = "format";
    /// Metadata key: the format's version.
    pub const FORMAT_VERSION: &str = "format_version";
    /// Metadata key: the architecture.
    pub const ARCHITECTURE: &str = "architecture";
    /// Metadata key: how feature maps are flattened.
    pub const FLATTEN: &str = "flatten";
    /// Metadata key: the batch norms' epsilon.
    pub const BN_EPS: &str = "bn_eps";
    /// Metadata key: the sample rate, Hz.
    pub const SAMPLE_RATE_HZ: &str = "sample_rate_hz";
    /// Metadata key: samples per window.
    pub const WINDOW_SAMPLES: &str = "window_samples";
    /// Metadata key: samples before the onset.
    pub const PRE_TRIGGER_SAMPLES: &str = "pre_trigger_samples";
    /// Metadata key: the axis names.
    pub const AXES: &str = "axes";
    /// Metadata key: the normalization's kind.
    pub const NORMALIZATION: &str = "normalization";
    /// Metadata key: per-axis minima (min-max).
    pub const NORMALIZATION_MIN: &str = "normalization_min";
    /// Metadata key: per-axis maxima (min-max).
    pub const NORMALIZATION_MAX: &str = "normalization_max";
    /// Metadata key: per-axis means (standard).
    pub const NORMALIZATION_MEAN: &str = "normalization_mean";
    /// Metadata key: per-axis standard deviations (standard).
    pub const NORMALIZATION_STD: &str = "normalization_std";
    /// Metadata key: the class names.
    pub const CLASSES: &str = "classes";
    /// Metadata key: the port layout (one line of JSON), written only when
    /// it is not the paper's (a file without it has the paper's layout).
    pub const LAYOUT: &str = "layout";
    /// Metadata key: the provenance: trained or untrained.
    pub const PROVENANCE: &str = "provenance";
    /// Metadata key: the data set trained on.
    pub const DATASET: &str = "dataset";
    /// Metadata key: the data set's case.
    pub const CASE: &str = "case";
    /// Metadata key: epochs trained.
    pub const EPOCHS: &str = "epochs";
    /// Metadata key: the validation accuracy reached.
    pub const VAL_ACCURACY: &str = "val_accuracy";
    /// Metadata key: the seed.
    pub const SEED: &str = "seed";
    /// Metadata key: the command that made the file.
    pub const COMMAND: &str = "command";
    /// Metadata key: another tool's `format` value (e.g. Hugging Face's
    /// "pt"), kept when rlcnn writes its own.
    pub const SOURCE_FORMAT: &str = "source_format";
    /// Metadata key: that tool's `format_version`, kept likewise.
    pub const SOURCE_FORMAT_VERSION: &str = "source_format_version";

    /// The keys every rlcnn file must have: a file that lacks any of them
    /// and is not marked `format: rlcnn` is taken for a foreign export
    /// (e.g. a plain PyTorch `state_dict`) that `rlcnn import` converts.
    pub const REQUIRED: [&str; 9] = [
        ARCHITECTURE,
        BN_EPS,
        SAMPLE_RATE_HZ,
        WINDOW_SAMPLES,
        PRE_TRIGGER_SAMPLES,
        AXES,
        NORMALIZATION,
        CLASSES,
        PROVENANCE,
    ];
}

/// The value of `format`.
pub const FORMAT_NAME: &str = "rlcnn";
/// The value of `format_version` this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// How a recorded window becomes model input. Scoring applies the one recorded
/// in the weights, so it matches what training saw.
#[derive(Clone, Debug, PartialEq)]
pub enum Normalization {
    /// Inputs are already in model units.
    None,
    /// Per-axis min-max fitted on the training set: `(x - min) / (max - min)`;
    /// values outside the fitted range map outside [0, 1] and are kept.
    MinMax {
        /// Per-axis minima of the training set.
        min: [f64; AXES],
        /// Per-axis maxima of the training set.
        max: [f64; AXES],
    },
    /// Per-window, per-axis min-max to [0, 1]; a constant axis maps to 0.
    WindowMinMax,
    /// Per-axis standardization fitted on the training set:
    /// `(x - mean) / std`. The recurrent baselines use it: with min-max
    /// inputs (spread ≈ 0.1 around 0.5) they did not learn (see RESULTS.md).
    Standard {
        /// Per-axis means of the training set.
        mean: [f64; AXES],
        /// Per-axis standard deviations of the training set.
        std: [f64; AXES],
    },
}

impl Normalization {
    /// The kind's name in the metadata.
    pub fn kind(&self) -> &'static str {
        match self {
            Normalization::None => "none",
            Normalization::MinMax { .. } => "minmax",
            Normalization::WindowMinMax => "window-minmax",
            Normalization::Standard { .. } => "standard",
        }
    }

    /// Per-axis min and max over windows' values (sample-major, 6 per
    /// sample). A constant axis gets max = min + 1 (it maps to 0); no
    /// windows at all give [0, 1].
    pub fn fit_min_max<W: AsRef<[f32]>>(windows: impl IntoIterator<Item = W>) -> Self {
        let mut min = [f64::INFINITY; AXES];
        let mut max = [f64::NEG_INFINITY; AXES];
        for values in windows {
            for row in values.as_ref().chunks_exact(AXES) {
                for a in 0..AXES {
                    min[a] = min[a].min(row[a] as f64);
                    max[a] = max[a].max(row[a] as f64);
                }
            }
        }
        for a in 0..AXES {
            if !min[a].is_finite() {
                (min[a], max[a]) = (0.0, 1.0);
            } else if max[a] <= min[a] {
                max[a] = min[a] + 1.0;
            }
        }
        Normalization::MinMax { min, max }
    }

    /// Per-axis mean and (population) standard deviation over windows'
    /// values. A constant axis keeps std 1 (it maps to 0).
    pub fn fit_standard<W: AsRef<[f32]>>(windows: impl IntoIterator<Item = W>) -> Self {
        let mut sum = [0.0f64; AXES];
        let mut sum_sq = [0.0f64; AXES];
        let mut n = 0usize;
        for values in windows {
            for row in values.as_ref().chunks_exact(AXES) {
                for a in 0..AXES {
                    sum[a] += row[a] as f64;
                    sum_sq[a] += (row[a] as f64).powi(2);
                }
                n += 1;
            }
        }
        let mut mean = [0.0; AXES];
        let mut std = [1.0; AXES];
        for a in 0..AXES {
            if n > 0 {
                mean[a] = sum[a] / n as f64;
                let var = (sum_sq[a] / n as f64 - mean[a] * mean[a]).max(0.0);
                if var.sqrt() > 1e-12 * mean[a].abs().max(1.0) {
                    std[a] = var.sqrt();
                }
            }
        }
        Normalization::Standard { mean, std }
    }

    /// The metadata entries that record this normalization.
    pub fn to_entries(&self) -> Vec<(&'static str, String)> {
        let mut entries = vec![(keys::NORMALIZATION, self.kind().to_string())];
        match self {
            Normalization::MinMax { min, max } => {
                entries.push((keys::NORMALIZATION_MIN, join_floats(min)));
                entries.push((keys::NORMALIZATION_MAX, join_floats(max)));
            }
            Normalization::Standard { mean, std } => {
                entries.push((keys::NORMALIZATION_MEAN, join_floats(mean)));
                entries.push((keys::NORMALIZATION_STD, join_floats(std)));
            }
            Normalization::None | Normalization::WindowMinMax => {}
        }
        entries
    }

    /// Normalizes a window in place. The window must hold finite values.
    pub fn apply(&self, window: &mut Window) {
        self.apply_to_values(window.values_mut())
    }

    /// Normalizes one window's values (sample-major, 6 per sample) in place,
    /// without allocating: the hot path's form of [`Normalization::apply`].
    pub fn apply_to_values(&self, values: &mut [f32]) {
        match self {
            Normalization::None => {}
            Normalization::MinMax { min, max } => {
                for row in values.chunks_exact_mut(AXES) {
                    for (axis, v) in row.iter_mut().enumerate() {
                        *v = ((*v as f64 - min[axis]) / (max[axis] - min[axis])) as f32;
                    }
                }
            }
            Normalization::Standard { mean, std } => {
                for row in values.chunks_exact_mut(AXES) {
                    for (axis, v) in row.iter_mut().enumerate() {
                        *v = ((*v as f64 - mean[axis]) / std[axis]) as f32;
                    }
                }
            }
            Normalization::WindowMinMax => {
                let mut lo = [f32::INFINITY; AXES];
                let mut hi = [f32::NEG_INFINITY; AXES];
                for row in values.chunks_exact(AXES) {
                    for (axis, v) in row.iter().enumerate() {
                        lo[axis] = lo[axis].min(*v);
                        hi[axis] = hi[axis].max(*v);
                    }
                }
                for row in values.chunks_exact_mut(AXES) {
                    for (axis, v) in row.iter_mut().enumerate() {
                        let span = (hi[axis] - lo[axis]) as f64;
                        *v = if span > 0.0 {
                            ((*v - lo[axis]) as f64 / span) as f32
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
    }
}

/// Where the weights came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Provenance {
    /// `true` for weights written by `rlcnn init-weights`.
    pub untrained: bool,
    /// The data set trained on.
    pub dataset: Option<String>,
    /// Its case (zero-shot split).
    pub case: Option<u32>,
    /// Epochs trained.
    pub epochs: Option<u32>,
    /// The validation accuracy reached.
    pub val_accuracy: Option<f64>,
    /// The seed of the training run or of the initialization.
    pub seed: Option<u64>,
    /// The command that produced the file, to reproduce it.
    pub command: Option<String>,
}

impl Provenance {
    /// Provenance of weights initialized with `seed`, marked untrained.
    pub fn untrained(seed: u64) -> Self {
        Provenance {
            untrained: true,
            dataset: None,
            case: None,
            epochs: None,
            val_accuracy: None,
            seed: Some(seed),
            command: None,
        }
    }
}

/// Everything a weights file says besides its tensors.
#[derive(Clone, Debug, PartialEq)]
pub struct Metadata {
    /// Which architecture the tensors are for.
    pub architecture: Architecture,
    /// The batch norms' epsilon.
    pub bn_eps: f64,
    /// The sample rate the model was trained at, Hz.
    pub sample_rate_hz: f64,
    /// Samples per window (400).
    pub window_samples: usize,
    /// Samples before the onset in each window (30).
    pub pre_trigger_samples: usize,
    /// The axis names, in order.
    pub axes: Vec<String>,
    /// How windows are normalized before the model.
    pub normalization: Normalization,
    /// The class names (regions), in output order: the layout's region names.
    pub classes: Vec<String>,
    /// The port layout the model localizes on: its groups are the root's
    /// classes, each group's regions one leaf's.
    pub layout: Layout,
    /// Where the weights came from.
    pub provenance: Provenance,
    /// Keys this version does not know, kept so a load/save round trip loses nothing.
    pub extra: BTreeMap<String, String>,
}

/// The order the flattened conv features are in, in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlattenOrder {
    /// PyTorch: feature = c·H·W + h·W + w.
    Chw,
    /// Keras: feature = (h·W + w)·C + c.
    Hwc,
}

/// Class names of the paper layout's eight regions, in output order.
pub fn region_class_names() -> Vec<String> {
    Layout::paper()
        .region_names()
        .into_iter()
        .map(String::from)
        .collect()
}

impl Metadata {
    /// Defaults for a model on the paper's sensor setup: 1 500 Hz, 400-sample
    /// windows with 30 samples before the onset, no normalization.
    pub fn paper_defaults(architecture: Architecture, provenance: Provenance) -> Self {
        Metadata {
            architecture,
            bn_eps: 1e-5,
            sample_rate_hz: crate::core::model::SAMPLE_RATE_HZ,
            window_samples: WINDOW_SAMPLES,
            pre_trigger_samples: crate::core::model::PRE_TRIGGER_SAMPLES,
            axes: AXIS_NAMES.iter().map(|s| s.to_string()).collect(),
            normalization: Normalization::None,
            classes: region_class_names(),
            layout: Layout::paper(),
            provenance,
            extra: BTreeMap::new(),
        }
    }

    /// Sets the layout, and the class names to its region names.
    pub fn with_layout(mut self, layout: Layout) -> Self {
        self.classes = layout
            .region_names()
            .into_iter()
            .map(str::to_string)
            .collect();
        self.layout = layout;
        self
    }

    /// The string map stored in the file (`flatten` is always written as `chw`).
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = self.extra.clone();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put(keys::FORMAT, FORMAT_NAME.into());
        put(keys::FORMAT_VERSION, FORMAT_VERSION.to_string());
        put(keys::ARCHITECTURE, self.architecture.as_str().into());
        put(keys::FLATTEN, "chw".into());
        put(keys::BN_EPS, self.bn_eps.to_string());
        put(keys::SAMPLE_RATE_HZ, self.sample_rate_hz.to_string());
        put(keys::WINDOW_SAMPLES, self.window_samples.to_string());
        put(
            keys::PRE_TRIGGER_SAMPLES,
            self.pre_trigger_samples.to_string(),
        );
        put(keys::AXES, self.axes.join(","));
        for (k, v) in self.normalization.to_entries() {
            put(k, v);
        }
        put(keys::CLASSES, self.classes.join(","));
        if self.layout != Layout::paper() {
            put(keys::LAYOUT, self.layout.to_json());
        }
        let p = &self.provenance;
        put(
            keys::PROVENANCE,
            if p.untrained { "untrained" } else { "trained" }.into(),
        );
        let mut opt = |k: &str, v: Option<String>| {
            if let Some(v) = v {
                m.insert(k.to_string(), v);
            }
        };
        opt(keys::DATASET, p.dataset.clone());
        opt(keys::CASE, p.case.map(|v| v.to_string()));
        opt(keys::EPOCHS, p.epochs.map(|v| v.to_string()));
        opt(keys::VAL_ACCURACY, p.val_accuracy.map(|v| v.to_string()));
        opt(keys::SEED, p.seed.map(|v| v.to_string()));
        opt(keys::COMMAND, p.command.clone());
        m
    }

    /// Parses the stored string map. Every problem is appended to `problems`;
    /// the result is `None` when any required key is unusable.
    pub fn from_map(
        map: &BTreeMap<String, String>,
        problems: &mut Vec<String>,
    ) -> Option<(Metadata, FlattenOrder)> {
        let mut p = Parser { map, problems };
        // Another tool's `format` (Hugging Face writes "pt") says nothing
        // about rlcnn's keys: it is kept (as `source_format`) and ignored.
        // Only rlcnn's own format carries a version to check.
        let foreign_format = p.optional(keys::FORMAT).filter(|f| *f != FORMAT_NAME);
        if foreign_format.is_none() {
            if let Some(v) = p.optional(keys::FORMAT_VERSION) {
                if v.parse::<u32>().ok() != Some(FORMAT_VERSION) {
                    p.problem(format!(
                        "metadata `format_version` is {v:?}; this build reads version {FORMAT_VERSION}"
                    ));
                }
            }
        }
        let architecture = p.parse_with(
            keys::ARCHITECTURE,
            &format!("one of {}", Architecture::names()),
            Architecture::parse,
        );
        let flatten = match p.optional(keys::FLATTEN) {
            None | Some("chw") => Some(FlattenOrder::Chw),
            Some("hwc") => Some(FlattenOrder::Hwc),
            Some(other) => {
                p.problem(format!(
                    "metadata `flatten` is {other:?}, expected \"chw\" or \"hwc\""
                ));
                None
            }
        };
        let bn_eps = p.number(keys::BN_EPS, |v| v > 0.0, "a positive number");
        let sample_rate_hz = p.number(keys::SAMPLE_RATE_HZ, |v| v > 0.0, "a positive number");
        let window_samples = p.integer(
            keys::WINDOW_SAMPLES,
            |v| v == WINDOW_SAMPLES as u64,
            "400 (the model's input length)",
        );
        let pre_trigger_samples = p.integer(
            keys::PRE_TRIGGER_SAMPLES,
            |v| v < WINDOW_SAMPLES as u64,
            "fewer than 400",
        );
        let axes = p.list(keys::AXES, AXES);
        if let Some(axes) = &axes {
            if axes.iter().map(String::as_str).ne(AXIS_NAMES) {
                p.problem(format!(
                    "metadata `axes` is {:?}, expected {:?}",
                    axes.join(","),
                    AXIS_NAMES.join(",")
                ));
            }
        }
        let layout = match p.optional(keys::LAYOUT) {
            None => Some(Layout::paper()),
            Some(text) => match Layout::from_json(text) {
                Ok(layout) => Some(layout),
                Err(e) => {
                    p.problem(format!("metadata `{}`: {e}", keys::LAYOUT));
                    None
                }
            },
        };
        let classes = p.list(
            keys::CLASSES,
            layout
                .as_ref()
                .map_or_else(|| Layout::paper().region_count(), Layout::region_count),
        );
        let normalization = match p.required(keys::NORMALIZATION) {
            None => None,
            Some("none") => Some(Normalization::None),
            Some("window-minmax") => Some(Normalization::WindowMinMax),
            Some("minmax") => {
                let min = p.floats(keys::NORMALIZATION_MIN);
                let max = p.floats(keys::NORMALIZATION_MAX);
                match (min, max) {
                    (Some(min), Some(max)) => {
                        let bad: Vec<_> = (0..AXES)
                            .filter(|&a| max[a] <= min[a])
                            .map(|a| AXIS_NAMES[a])
                            .collect();
                        if bad.is_empty() {
                            Some(Normalization::MinMax { min, max })
                        } else {
                            p.problem(format!("metadata normalization: max must exceed min on every axis; not on {}", bad.join(", ")));
                            None
                        }
                    }
                    _ => None,
                }
            }
            Some("standard") => {
                let mean = p.floats(keys::NORMALIZATION_MEAN);
                let std = p.floats(keys::NORMALIZATION_STD);
                match (mean, std) {
                    (Some(mean), Some(std)) => {
                        let bad: Vec<_> = (0..AXES)
                            .filter(|&a| std[a] <= 0.0)
                            .map(|a| AXIS_NAMES[a])
                            .collect();
                        if bad.is_empty() {
                            Some(Normalization::Standard { mean, std })
                        } else {
                            p.problem(format!(
                                "metadata normalization: std must be positive on every axis; not on {}",
                                bad.join(", ")
                            ));
                            None
                        }
                    }
                    _ => None,
                }
            }
            Some(other) => {
                p.problem(format!(
                    "metadata `normalization` is {other:?}, expected none, minmax, window-minmax or standard"
                ));
                None
            }
        };
        let untrained = match p.required(keys::PROVENANCE) {
            Some("untrained") => Some(true),
            Some("trained") => Some(false),
            Some(other) => {
                p.problem(format!(
                    "metadata `provenance` is {other:?}, expected \"trained\" or \"untrained\""
                ));
                None
            }
            None => None,
        };
        let provenance = untrained.map(|untrained| Provenance {
            untrained,
            dataset: p.optional(keys::DATASET).map(str::to_string),
            case: p.optional_parse(keys::CASE),
            epochs: p.optional_parse(keys::EPOCHS),
            val_accuracy: p.optional_parse(keys::VAL_ACCURACY),
            seed: p.optional_parse(keys::SEED),
            command: p.optional(keys::COMMAND).map(str::to_string),
        });
        let known = [
            keys::FORMAT,
            keys::FORMAT_VERSION,
            keys::ARCHITECTURE,
            keys::FLATTEN,
            keys::BN_EPS,
            keys::SAMPLE_RATE_HZ,
            keys::WINDOW_SAMPLES,
            keys::PRE_TRIGGER_SAMPLES,
            keys::AXES,
            keys::NORMALIZATION,
            keys::NORMALIZATION_MIN,
            keys::NORMALIZATION_MEAN,
            keys::NORMALIZATION_STD,
            keys::NORMALIZATION_MAX,
            keys::CLASSES,
            keys::LAYOUT,
            keys::PROVENANCE,
            keys::DATASET,
            keys::CASE,
            keys::EPOCHS,
            keys::VAL_ACCURACY,
            keys::SEED,
            keys::COMMAND,
        ];
        let mut extra: BTreeMap<String, String> = map
            .iter()
            .filter(|(k, _)| !known.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        if let Some(f) = foreign_format {
            extra.insert(keys::SOURCE_FORMAT.to_string(), f.to_string());
            if let Some(v) = map.get(keys::FORMAT_VERSION) {
                extra.insert(keys::SOURCE_FORMAT_VERSION.to_string(), v.clone());
            }
        }
        Some((
            Metadata {
                architecture: architecture?,
                bn_eps: bn_eps?,
                sample_rate_hz: sample_rate_hz?,
                window_samples: window_samples? as usize,
                pre_trigger_samples: pre_trigger_samples? as usize,
                axes: axes?,
                normalization: normalization?,
                classes: classes?,
                layout: layout?,
                provenance: provenance?,
                extra,
            },
            flatten?,
        ))
    }
}

fn join_floats(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

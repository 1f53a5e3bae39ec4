//! Weights in from other frameworks and models out to ONNX (feature
//! `interop`). Depends on [`crate::core`] only.
//!
//! Every importer reads its source into a [`ForeignModel`] (tensors renamed
//! and laid out as PyTorch's `state_dict`, plus what the source says about
//! itself); [`complete`] then fills the rlcnn metadata from the options, the
//! source and stated defaults, refusing what it cannot know, and validates
//! the result like any weights file.
//!
//! - `state_dict.rs`: a plain PyTorch `state_dict` safetensors file;
//! - `keras.rs`: Keras weights, dumped from `.weights.h5` / `.keras` by
//!   `tools/keras_weights.py` (h5py), mapped by layer kind and shape;
//! - `onnx/`: ONNX graphs in and out.

mod hints;
mod keras;
pub mod onnx;
mod order;
mod shape;
mod state_dict;
mod structure;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::core::layout::Layout;
use crate::core::model::{Architecture, Model};
use crate::core::weights::{
    flatten_site, keys, reorder_flattened_columns, FlattenOrder, Metadata, ModelWeights,
    Normalization, Tensor,
};
use crate::error::{Error, Result};

pub use onnx::{export_onnx, ExportOptions};

/// What the user says about a model that its file may not: every field
/// given here wins over what the source file says.
#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// The architecture; inferred from the tensors' names and shapes (or the
    /// graph) when `None`.
    pub architecture: Option<Architecture>,
    /// The order `fc1` reads the flattened features in.
    pub flatten: Option<FlattenOrder>,
    /// The batch norms' epsilon.
    pub bn_eps: Option<f64>,
    /// The normalization of the training data: the one thing no source
    /// reliably records, so import fails without it unless the source is an
    /// rlcnn export that recorded it.
    pub normalization: Option<Normalization>,
    /// The sample rate the model was trained at, Hz.
    pub sample_rate_hz: Option<f64>,
    /// Samples before the onset in each window.
    pub pre_trigger_samples: Option<usize>,
    /// Recorded as the file's `command` (how it was made).
    pub command: Option<String>,
    /// For a PyTorch `state_dict` whose stage modules are not named `root`,
    /// `upper`, `lower`: `(stage, prefix)`, e.g. `("root", "model_root.")`
    /// (the tensors under `prefix` are that stage's).
    pub stage_prefixes: Vec<(String, String)>,
    /// Modules of a PyTorch `state_dict` pinned to rlcnn's layers where the
    /// file leaves two readings: `(module as the file names it, layer)`,
    /// e.g. `("root.bn_pre", "bn1")`.
    pub layers: Vec<(String, String)>,
    /// For a root ending in two softmax units: the unit that is P(upper)
    /// (0 or 1; taken as 1, and said, when `None`).
    pub root_upper_unit: Option<usize>,
    /// The port layout the model localizes on (its groups the root's
    /// classes, each group's regions a leaf's): wins over the one an rlcnn
    /// export records; without either, the tensors' heads give the shape
    /// (`Layout::from_shape`; the paper's layout for 2 × 4). The tensors
    /// must fit it.
    pub layout: Option<Layout>,
}

/// What a source file holds, before the rlcnn metadata is complete.
#[derive(Clone, Debug, Default)]
pub struct ForeignModel {
    /// What kind of file: `pytorch`, `onnx` or `keras`.
    pub source_format: &'static str,
    /// The files read.
    pub files: Vec<PathBuf>,
    /// The architecture the tensors' names, shapes or graph say.
    pub architecture: Option<Architecture>,
    /// Tensors under rlcnn's (PyTorch's) names and layouts; `fc1`'s columns
    /// in the order `flatten` says.
    pub tensors: BTreeMap<String, Tensor>,
    /// The flatten order the source shows (a Transpose before Flatten, Keras).
    pub flatten: Option<FlattenOrder>,
    /// The epsilon the source records (ONNX's BatchNormalization, Keras' config).
    pub bn_eps: Option<f64>,
    /// String metadata the source carries (rlcnn keys from an rlcnn export).
    pub metadata: BTreeMap<String, String>,
    /// What the reader noticed and the user should know.
    pub notes: Vec<String>,
    /// Batch norms the source had folded into the convolutions (tensor
    /// prefixes such as `root.bn1`): identity placeholders, their variance
    /// set to `1 − eps` once the epsilon is known.
    pub folded_batch_norms: Vec<String>,
    /// The file's own name of each tensor the reader renamed (rlcnn name →
    /// the file's), so problems name what the user knows.
    pub source_names: BTreeMap<String, String>,
}

/// An imported model and what the import filled in.
#[derive(Debug)]
pub struct Imported {
    /// The complete, validated weights.
    pub weights: ModelWeights,
    /// Each value that came from neither the options nor the source: a default.
    pub assumptions: Vec<String>,
    /// What the readers noticed (ignored tensors, graph nodes left out).
    pub notes: Vec<String>,
}

/// Reads a model from another framework (see the module docs for the
/// formats) and completes it as rlcnn weights.
///
/// `source`: a `.onnx` file, a folder of them (`root.onnx`, `upper.onnx`,
/// `lower.onnx`), or a safetensors file: a PyTorch `state_dict` or a Keras
/// dump written by `tools/keras_weights.py`.
pub fn import(source: &Path, options: &ImportOptions) -> Result<Imported> {
    let foreign = read_source_with(source, options)?;
    complete(foreign, options)
}

/// The source file read as a [`ForeignModel`], its kind told by its name
/// and contents.
pub fn read_source(source: &Path) -> Result<ForeignModel> {
    read_source_with(source, &ImportOptions::default())
}

/// [`read_source`] with the options that steer reading a PyTorch
/// `state_dict` (`stage_prefixes`, `layers`).
pub fn read_source_with(source: &Path, options: &ImportOptions) -> Result<ForeignModel> {
    let ext = source
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    let onnx = source.is_dir() || ext.as_deref() == Some("onnx");
    if onnx {
        refuse_state_dict_options(source, options, "ONNX graphs")?;
        return onnx::read_onnx(source);
    }
    match ext.as_deref() {
        Some("h5") | Some("keras") => Err(Error::input(
            source,
            "Keras files are read through a dump of their weights: run\n  python3 tools/keras_weights.py root=MODEL.keras --out MODEL.keras.safetensors\n(h5py and numpy only; for RL-CNN name all three: root=… upper=… lower=…) and import that file",
        )),
        _ => {
            let bytes = read_safetensors_bytes(source)?;
            if let Err(e) = parse_safetensors(&bytes, source) {
                return Err(hints::sniff(&bytes, source).unwrap_or(e));
            }
            if keras::is_keras_dump(&bytes, source)? {
                refuse_state_dict_options(source, options, "a Keras dump")?;
                keras::read(&bytes, source)
            } else {
                state_dict::read(&bytes, source, options)
            }
        }
    }
}

/// `--stage-prefix` and `--layer` steer a PyTorch `state_dict` only: the
/// other sources name their stages by file and order their layers.
fn refuse_state_dict_options(source: &Path, options: &ImportOptions, what: &str) -> Result<()> {
    if options.stage_prefixes.is_empty() && options.layers.is_empty() {
        return Ok(());
    }
    Err(Error::InvalidArgument(format!(
        "{}: --stage-prefix and --layer are for a PyTorch state_dict; {what} name their stages by file and order their layers themselves",
        source.display()
    )))
}

/// Fills the rlcnn metadata of `foreign` (options first, then what the
/// source says, then stated defaults), converts `fc1` to channel-major
/// order, and validates the whole like a weights file.
pub fn complete(mut foreign: ForeignModel, options: &ImportOptions) -> Result<Imported> {
    let origin = foreign
        .files
        .first()
        .cloned()
        .unwrap_or_else(|| PathBuf::from("<in memory>"));
    let mut assumptions = Vec::new();
    let architecture = match (options.architecture, foreign.architecture) {
        (Some(given), Some(found)) if given != found => {
            return Err(Error::InvalidArgument(format!(
                "{}: --architecture {given} was given, but the tensors are those of {found}",
                origin.display()
            )))
        }
        (Some(a), _) | (None, Some(a)) => a,
        (None, None) => {
            return Err(Error::InvalidArgument(format!(
                "{}: the architecture cannot be told from its tensors; give --architecture ({})",
                origin.display(),
                Architecture::names()
            )))
        }
    };
    let mut notes = Vec::new();
    if architecture == Architecture::RlCnn {
        notes.extend(shape::two_numbered_leaves_as_paper_names(
            &mut foreign.tensors,
        ));
    }
    let layout = layout_of(&foreign, options, architecture, &origin, &mut assumptions)?;
    let model = Model::for_shape(architecture, &layout.shape()).map_err(|e| {
        Error::InvalidArgument(format!(
            "{}: the layout `{}` does not make a {architecture} model: {e}",
            origin.display(),
            layout.name
        ))
    })?;
    let has_flatten = model.stages().any(|s| flatten_site(s).is_some());

    let mut map = BTreeMap::new();
    let source_meta = |k: &str| foreign.metadata.get(k).cloned();
    map.insert(
        keys::ARCHITECTURE.to_string(),
        architecture.as_str().to_string(),
    );

    let flatten = options
        .flatten
        .or(foreign.flatten)
        .or_else(|| match source_meta(keys::FLATTEN).as_deref() {
            Some("hwc") => Some(FlattenOrder::Hwc),
            Some("chw") => Some(FlattenOrder::Chw),
            _ => None,
        })
        .unwrap_or_else(|| {
            if has_flatten {
                assumptions.push("flatten: chw (PyTorch's: fc1 reads the features channel-major; give --flatten hwc for a Keras-ordered fc1)".into());
            }
            FlattenOrder::Chw
        });

    let bn_eps = options
        .bn_eps
        .or(foreign.bn_eps)
        .or_else(|| source_meta(keys::BN_EPS).and_then(|v| v.parse().ok()))
        .unwrap_or_else(|| {
            let (eps, whose) = if foreign.source_format == "keras" {
                (1e-3, "Keras'")
            } else {
                (1e-5, "PyTorch's")
            };
            // Folded batch norms are identities whatever the epsilon.
            if model.has_batch_norm() && foreign.folded_batch_norms.is_empty() {
                assumptions.push(format!(
                    "bn_eps: {eps} ({whose} default; give --bn-eps if the model used another)"
                ));
            }
            eps
        });
    map.insert(keys::BN_EPS.to_string(), bn_eps.to_string());

    let mut defaulted = |key: &str, given: Option<String>, default: String, why: &str| {
        let value = given.or_else(|| source_meta(key)).unwrap_or_else(|| {
            assumptions.push(format!("{key}: {default} ({why})"));
            default
        });
        map.insert(key.to_string(), value);
    };
    defaulted(
        keys::SAMPLE_RATE_HZ,
        options.sample_rate_hz.map(|v| v.to_string()),
        crate::core::model::SAMPLE_RATE_HZ.to_string(),
        "the paper's IMU rate; give --sample-rate-hz if the model was trained at another",
    );
    defaulted(
        keys::PRE_TRIGGER_SAMPLES,
        options.pre_trigger_samples.map(|v| v.to_string()),
        crate::core::model::PRE_TRIGGER_SAMPLES.to_string(),
        "the paper's 20 ms before the onset; give --pre-trigger-samples otherwise",
    );
    for (key, default) in [
        (
            keys::WINDOW_SAMPLES,
            crate::core::model::WINDOW_SAMPLES.to_string(),
        ),
        (keys::AXES, crate::core::model::AXIS_NAMES.join(",")),
    ] {
        map.insert(key.to_string(), source_meta(key).unwrap_or(default));
    }
    // The paper's layout is not written (files as before); any other is,
    // and its region names are the classes.
    if layout == Layout::paper() {
        map.insert(
            keys::CLASSES.to_string(),
            source_meta(keys::CLASSES)
                .unwrap_or_else(|| crate::core::weights::region_class_names().join(",")),
        );
    } else {
        map.insert(keys::CLASSES.to_string(), layout.region_names().join(","));
        map.insert(keys::LAYOUT.to_string(), layout.to_json());
    }
    match (&options.normalization, source_meta(keys::NORMALIZATION)) {
        (Some(n), _) => {
            for (k, v) in n.to_entries() {
                map.insert(k.to_string(), v);
            }
        }
        (None, Some(_)) => {
            for k in [
                keys::NORMALIZATION,
                keys::NORMALIZATION_MIN,
                keys::NORMALIZATION_MAX,
                keys::NORMALIZATION_MEAN,
                keys::NORMALIZATION_STD,
            ] {
                if let Some(v) = source_meta(k) {
                    map.insert(k.to_string(), v);
                }
            }
        }
        (None, None) => {
            return Err(Error::InvalidArgument(format!(
                "{}: the normalization the model was trained with is not recorded in the file and cannot be inferred; give one of\n  --normalization none   (the model takes windows in recorded units)\n  --normalization window-minmax\n  --normalization minmax --normalization-min A,B,C,D,E,F --normalization-max A,B,C,D,E,F\n  --normalization standard --normalization-mean … --normalization-std …\n  --normalization minmax|standard --fit-normalization TRAINING_WINDOWS.npy   (fitted on the training windows)",
                origin.display()
            )))
        }
    }
    let provenance = source_meta(keys::PROVENANCE).unwrap_or_else(|| {
        assumptions.push("provenance: trained (an imported model is taken to be trained)".into());
        "trained".into()
    });
    map.insert(keys::PROVENANCE.to_string(), provenance);
    for key in [
        keys::DATASET,
        keys::CASE,
        keys::EPOCHS,
        keys::VAL_ACCURACY,
        keys::SEED,
    ] {
        if let Some(v) = source_meta(key) {
            map.insert(key.to_string(), v);
        }
    }
    if let Some(c) = options
        .command
        .clone()
        .or_else(|| source_meta(keys::COMMAND))
    {
        map.insert(keys::COMMAND.to_string(), c);
    }
    map.insert(
        IMPORTED_FROM.to_string(),
        format!(
            "{} ({})",
            foreign.source_format,
            foreign
                .files
                .iter()
                .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    );

    if let Some(f) = source_meta(keys::FORMAT).filter(|f| f != "rlcnn") {
        map.insert(keys::SOURCE_FORMAT.to_string(), f);
    }
    let mut problems = Vec::new();
    let parsed = Metadata::from_map(&map, &mut problems);
    let invalid = |problems: Vec<String>| Error::InvalidWeights {
        path: origin.clone(),
        problems,
    };
    let Some((metadata, _)) = parsed else {
        return Err(invalid(problems));
    };
    if !problems.is_empty() {
        return Err(invalid(problems));
    }

    let mut tensors = foreign.tensors;
    notes.splice(0..0, foreign.notes);
    if architecture == Architecture::RlCnn && layout.group_count() > 2 {
        if options.root_upper_unit.is_some() {
            return Err(Error::InvalidArgument(format!(
                "{}: --root-upper-unit is for a root over two groups; this layout has {} ({}), whose root's softmax routes to the most probable",
                origin.display(),
                layout.group_count(),
                layout.group_names().join(", ")
            )));
        }
    } else if architecture == Architecture::RlCnn {
        let unit = options.root_upper_unit.unwrap_or(1);
        match hints::softmax_root_as_sigmoid(&mut tensors, unit) {
            Some(Ok(note)) if options.root_upper_unit.is_none() => assumptions.push(note),
            Some(Ok(note)) => notes.push(note),
            Some(Err(e)) => return Err(Error::InvalidArgument(e)),
            None if options.root_upper_unit.is_some() => {
                return Err(Error::InvalidArgument(format!(
                    "{}: --root-upper-unit is for a root ending in two softmax units; this root ends in one (a sigmoid)",
                    origin.display()
                )))
            }
            None => {}
        }
    }
    if flatten == FlattenOrder::Hwc {
        for stage in model.stages() {
            if let Some((map, dense)) = flatten_site(stage) {
                if let Some(t) = tensors.get_mut(&format!("{}.{dense}.weight", stage.name)) {
                    if t.data.len() % map.len() == 0 {
                        t.data = reorder_flattened_columns(&t.data, map, FlattenOrder::Hwc);
                    }
                }
            }
        }
    }
    if !foreign.folded_batch_norms.is_empty() {
        let identity_var = (1.0 - metadata.bn_eps) as f32;
        for bn in &foreign.folded_batch_norms {
            if let Some(var) = tensors.get_mut(&format!("{bn}.running_var")) {
                var.data.iter_mut().for_each(|v| *v = identity_var);
            }
        }
        notes.push(format!(
            "batch norms {} were folded into the convolutions in the source (as torch.onnx.export does in eval mode): identity batch norms (gamma 1, beta 0, mean 0, var 1 - eps) hold their place",
            foreign.folded_batch_norms.join(", ")
        ));
    }
    let pooling = hints::pooling_hint(&tensors);
    let weights = ModelWeights::from_tensors(metadata, tensors).map_err(|e| match e {
        Error::InvalidWeights { problems, .. } => invalid(hints::bounded_problems(
            problems,
            &foreign.source_names,
            pooling,
        )),
        other => other,
    })?;
    Ok(Imported {
        weights,
        assumptions,
        notes,
    })
}

/// The layout of the imported model: `options.layout`, else the source's
/// (an rlcnn export records it), else the one the tensors' heads imply
/// (said among the assumptions unless it is the paper's). Refused where
/// the tensors do not fit it, naming the tensor.
fn layout_of(
    foreign: &ForeignModel,
    options: &ImportOptions,
    architecture: Architecture,
    origin: &Path,
    assumptions: &mut Vec<String>,
) -> Result<Layout> {
    let (layout, whose) = match (&options.layout, foreign.metadata.get(keys::LAYOUT)) {
        (Some(given), _) => (given.clone(), format!("--layout `{}`", given.name)),
        (None, Some(json)) => match Layout::from_json(json) {
            Ok(layout) => (layout, "the file's metadata `layout`".to_string()),
            Err(e) => {
                return Err(Error::InvalidWeights {
                    path: origin.to_path_buf(),
                    problems: vec![format!("metadata `{}`: {e}", keys::LAYOUT)],
                })
            }
        },
        (None, None) => {
            // Heads that make no model (a transposed weight's 1024
            // "regions") leave the paper's layout, and validation names
            // the tensor.
            let found = shape::of_tensors(architecture, &foreign.tensors)
                .filter(|s| Model::for_shape(architecture, s).is_ok())
                .unwrap_or_else(|| vec![4, 4]);
            let layout = shape::implied(architecture, &found);
            if layout != Layout::paper() {
                assumptions.push(format!(
                    "layout: {} group(s) of {} region(s), named {} (from the tensors' heads; give --layout FILE.toml for the port's own groups, regions and points)",
                    found.len(),
                    found.iter().map(usize::to_string).collect::<Vec<_>>().join(", "),
                    layout.region_names().join(",")
                ));
            }
            return Ok(layout);
        }
    };
    match shape::misfit(architecture, &foreign.tensors, &layout, &whose) {
        Some(why) => Err(Error::InvalidArgument(format!(
            "{}: {why}",
            origin.display()
        ))),
        None => Ok(layout),
    }
}

/// Metadata key recording what an imported file was converted from.
pub const IMPORTED_FROM: &str = "imported_from";

/// Reads a safetensors file whole (it is checked again by the parser).
fn read_safetensors_bytes(path: &Path) -> Result<Vec<u8>> {
    crate::core::files::require_regular_file(path)?;
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Per-axis normalization fitted on windows (each `[400 × 6]` values,
/// sample major): `minmax` or `standard`. The windows are consumed one at a
/// time, so a training set streamed from disk is never held whole.
pub fn fit_normalization<W: AsRef<[f32]>>(
    kind: &str,
    windows: impl IntoIterator<Item = W>,
) -> Result<Normalization> {
    match kind {
        "minmax" => Ok(Normalization::fit_min_max(windows)),
        "standard" => Ok(Normalization::fit_standard(windows)),
        other => Err(Error::InvalidArgument(format!(
            "--fit-normalization fits minmax or standard, not {other} (none and window-minmax have nothing to fit)"
        ))),
    }
}

/// Reads tensors from a parsed safetensors file as f32 (F32, F16, BF16 or
/// F64), in their own names and shapes; integer tensors are skipped.
pub(crate) fn safetensors_f32(
    st: &safetensors::SafeTensors,
    origin: &Path,
) -> Result<BTreeMap<String, Tensor>> {
    let mut out = BTreeMap::new();
    for (name, view) in st.iter() {
        let Some(values) = crate::core::weights::float_values(&view) else {
            if name.ends_with("num_batches_tracked") {
                continue;
            }
            return Err(Error::input(
                origin,
                format!(
                    "tensor `{name}` has dtype {:?}; expected a float type (F32, F16, BF16, F64)",
                    view.dtype()
                ),
            ));
        };
        out.insert(
            name.to_string(),
            Tensor {
                shape: view.shape().to_vec(),
                data: values,
            },
        );
    }
    Ok(out)
}

/// The safetensors file in `bytes`, or why it is not one.
pub(crate) fn parse_safetensors<'a>(
    bytes: &'a [u8],
    origin: &Path,
) -> Result<safetensors::SafeTensors<'a>> {
    safetensors::SafeTensors::deserialize(bytes).map_err(|e| Error::CorruptWeights {
        path: origin.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The string metadata of a parsed safetensors file.
pub(crate) fn safetensors_metadata(
    bytes: &[u8],
    origin: &Path,
) -> Result<BTreeMap<String, String>> {
    let (_, header) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| Error::CorruptWeights {
            path: origin.to_path_buf(),
            reason: e.to_string(),
        })?;
    Ok(header
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect())
}

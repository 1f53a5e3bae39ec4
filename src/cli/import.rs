use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::files::PathGuard;
use rlcnn::core::layout::Layout;
use rlcnn::core::model::AXES;
use rlcnn::core::weights::{FlattenOrder, Normalization, StorageDtype};
use rlcnn::interop::{self, ImportOptions};
use rlcnn::pipeline::input::NpyWindows;
use rlcnn::Error;

use super::{ArchitectureArg, DtypeArg};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The model to convert: a PyTorch `state_dict` safetensors file, an ONNX
    /// file or a folder of them (root.onnx, upper.onnx, lower.onnx), or a
    /// Keras dump from tools/keras_weights.py.
    input: PathBuf,
    /// Where to write the rlcnn weights file.
    #[arg(long)]
    out: PathBuf,
    /// The architecture; inferred from the tensors (or the graph) when left out.
    #[arg(long, value_enum)]
    architecture: Option<ArchitectureArg>,
    /// The order fc1 reads the flattened conv features in: chw (PyTorch) or hwc (Keras).
    #[arg(long, value_enum)]
    flatten: Option<FlattenArg>,
    /// The batch norms' epsilon (PyTorch's default 1e-5, Keras' 1e-3).
    #[arg(long)]
    bn_eps: Option<f64>,
    /// How the training windows were normalized; required unless the file
    /// records it (an rlcnn ONNX export does).
    #[arg(long, value_enum)]
    normalization: Option<NormalizationArg>,
    /// Per-axis minima for minmax: 6 comma-separated numbers (ax,ay,az,gx,gy,gz).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    normalization_min: Option<Vec<f64>>,
    /// Per-axis maxima for minmax.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    normalization_max: Option<Vec<f64>>,
    /// Per-axis means for standard.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    normalization_mean: Option<Vec<f64>>,
    /// Per-axis standard deviations for standard.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    normalization_std: Option<Vec<f64>>,
    /// Fit the minmax or standard normalization on these training windows
    /// (NPY [N, 400, 6], recorded units) instead of giving its numbers.
    #[arg(long)]
    fit_normalization: Option<PathBuf>,
    /// The sample rate the model was trained at, Hz.
    #[arg(long)]
    sample_rate_hz: Option<f64>,
    /// Samples before the collision onset in each window.
    #[arg(long)]
    pre_trigger_samples: Option<usize>,
    /// Storage type of the tensors written.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// For a PyTorch state_dict whose stage modules are not named root,
    /// upper and lower: STAGE=PREFIX, the tensors under PREFIX are that
    /// stage's (e.g. --stage-prefix root=model_root. --stage-prefix
    /// upper=leaf_up. --stage-prefix lower=leaf_down.).
    #[arg(long = "stage-prefix", value_name = "STAGE=PREFIX", value_parser = stage_prefix)]
    stage_prefixes: Vec<(String, String)>,
    /// For a PyTorch state_dict whose structure leaves two readings (import
    /// says which): MODULE=LAYER pins the file's module MODULE as rlcnn's
    /// LAYER (conv1, bn1, conv2, bn2, fc1, fc2, fc3; bnN follows convN),
    /// e.g. --layer root.bn_pre=bn1.
    #[arg(long = "layer", value_name = "MODULE=LAYER", value_parser = module_layer)]
    layers: Vec<(String, String)>,
    /// For an RL-CNN root ending in two softmax units: the unit that is
    /// P(upper), 0 or 1 (1 when left out, and import says so).
    #[arg(long, value_parser = clap::value_parser!(u8).range(0..=1))]
    root_upper_unit: Option<u8>,
    /// The port layout the model localizes on (TOML: groups, regions,
    /// points); recorded in the weights. Without it: the layout an rlcnn
    /// ONNX export records, else the groups and regions the tensors' heads
    /// give (the paper's layout for 2 × 4).
    #[arg(long, value_name = "FILE.toml")]
    layout: Option<PathBuf>,
}

/// `STAGE=PREFIX`: a stage rlcnn has and a tensor-name prefix, ending at a
/// module boundary (a `.` is added where missing).
fn stage_prefix(v: &str) -> Result<(String, String), String> {
    let (stage, prefix) = v
        .split_once('=')
        .ok_or("takes STAGE=PREFIX, e.g. root=model_root.")?;
    let numbered_leaf = stage
        .strip_prefix("leaf")
        .and_then(|n| n.parse::<usize>().ok())
        .is_some_and(|n| {
            (1..=rlcnn::core::layout::MAX_GROUPS).contains(&n) && stage == format!("leaf{n}")
        });
    if !["root", "upper", "lower"].contains(&stage) && !numbered_leaf {
        return Err(format!(
            "stage `{stage}` is not one of rlcnn's: root, upper, lower (two groups), leaf1 … leaf{} (more)",
            rlcnn::core::layout::MAX_GROUPS
        ));
    }
    if prefix.is_empty() || prefix == "." {
        return Err("the prefix is empty; name the module the stage's tensors are under".into());
    }
    let prefix = if prefix.ends_with('.') {
        prefix.to_string()
    } else {
        format!("{prefix}.")
    };
    Ok((stage.to_string(), prefix))
}

/// `MODULE=LAYER`.
fn module_layer(v: &str) -> Result<(String, String), String> {
    let (module, layer) = v
        .split_once('=')
        .ok_or("takes MODULE=LAYER, e.g. root.bn_pre=bn1")?;
    let known = [
        "conv1", "conv2", "bn1", "bn2", "fc1", "fc2", "fc3", "rnn", "fc",
    ];
    if module.is_empty() || !known.contains(&layer) {
        return Err(format!(
            "LAYER must be one of rlcnn's layers ({}), MODULE the file's module name",
            known.join(", ")
        ));
    }
    Ok((module.trim_end_matches('.').to_string(), layer.to_string()))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FlattenArg {
    Chw,
    Hwc,
}

impl From<FlattenArg> for FlattenOrder {
    fn from(f: FlattenArg) -> Self {
        match f {
            FlattenArg::Chw => FlattenOrder::Chw,
            FlattenArg::Hwc => FlattenOrder::Hwc,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum NormalizationArg {
    None,
    Minmax,
    WindowMinmax,
    Standard,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let mut guard = PathGuard::default();
    guard.input("IN", &args.input)?;
    if let Some(fit) = &args.fit_normalization {
        guard.input("--fit-normalization", fit)?;
    }
    if let Some(layout) = &args.layout {
        guard.input("--layout", layout)?;
    }
    guard.output("--out", &args.out)?;
    for (i, (stage, prefix)) in args.stage_prefixes.iter().enumerate() {
        for (other, other_prefix) in &args.stage_prefixes[..i] {
            if other == stage || other_prefix == prefix {
                return Err(Error::InvalidArgument(format!(
                    "--stage-prefix {stage}={prefix} repeats a stage or a prefix of --stage-prefix {other}={other_prefix}"
                )));
            }
        }
    }
    for (i, (module, _)) in args.layers.iter().enumerate() {
        if args.layers[..i].iter().any(|(m, _)| m == module) {
            return Err(Error::InvalidArgument(format!(
                "--layer {module}=… is given twice"
            )));
        }
    }
    let options = ImportOptions {
        architecture: args.architecture.map(Into::into),
        flatten: args.flatten.map(Into::into),
        bn_eps: args.bn_eps,
        normalization: normalization(&args)?,
        sample_rate_hz: args.sample_rate_hz,
        pre_trigger_samples: args.pre_trigger_samples,
        command: Some(std::env::args().collect::<Vec<_>>().join(" ")),
        stage_prefixes: args.stage_prefixes.clone(),
        layers: args.layers.clone(),
        root_upper_unit: args.root_upper_unit.map(usize::from),
        layout: args.layout.as_deref().map(read_layout).transpose()?,
    };
    let imported = interop::import(&args.input, &options)?;
    let dtype = match args.dtype {
        DtypeArg::F32 => StorageDtype::F32,
        DtypeArg::F16 => StorageDtype::F16,
    };
    imported.weights.save(&args.out, dtype)?;
    let w = &imported.weights;
    eprintln!(
        "wrote {} ({}, {} parameters, {}, normalization {})",
        args.out.display(),
        w.model.architecture,
        w.model.parameter_count(),
        dtype.as_str(),
        w.metadata.normalization.kind()
    );
    if w.metadata.layout != Layout::paper() {
        let l = &w.metadata.layout;
        eprintln!(
            "layout `{}`: {} group(s) ({}), regions {}",
            l.name,
            l.group_count(),
            l.group_names().join(", "),
            l.region_names().join(", ")
        );
    }
    for a in &imported.assumptions {
        eprintln!("assumed {a}");
    }
    for n in &imported.notes {
        eprintln!("note: {n}");
    }
    Ok(ExitCode::SUCCESS)
}

/// A layout TOML file, read and validated; the error names the file.
pub fn read_layout(path: &std::path::Path) -> rlcnn::Result<Layout> {
    rlcnn::core::files::require_regular_file(path)?;
    let text = std::fs::read_to_string(path).map_err(|e| Error::InvalidInput {
        path: path.to_path_buf(),
        reason: format!("cannot read the layout: {e}"),
    })?;
    Layout::from_toml_str(&text).map_err(|e| Error::InvalidInput {
        path: path.to_path_buf(),
        reason: format!("not a layout: {e}"),
    })
}

/// The normalization the options give, fitted or stated; `None` when none
/// is given (the file may record one).
fn normalization(args: &Args) -> rlcnn::Result<Option<Normalization>> {
    let axes = |name: &str, v: &Option<Vec<f64>>| -> rlcnn::Result<Option<[f64; AXES]>> {
        match v {
            None => Ok(None),
            Some(v) => <[f64; AXES]>::try_from(v.as_slice())
                .map(Some)
                .map_err(|_| {
                    Error::InvalidArgument(format!(
                        "--{name} takes {AXES} comma-separated numbers (ax,ay,az,gx,gy,gz), got {}",
                        v.len()
                    ))
                }),
        }
    };
    let min = axes("normalization-min", &args.normalization_min)?;
    let max = axes("normalization-max", &args.normalization_max)?;
    let mean = axes("normalization-mean", &args.normalization_mean)?;
    let std = axes("normalization-std", &args.normalization_std)?;
    let given_values = min.is_some() || max.is_some() || mean.is_some() || std.is_some();
    let Some(kind) = args.normalization else {
        if given_values || args.fit_normalization.is_some() {
            return Err(Error::InvalidArgument(
                "normalization values or --fit-normalization were given without --normalization minmax|standard".into(),
            ));
        }
        return Ok(None);
    };
    if let Some(path) = &args.fit_normalization {
        if given_values {
            return Err(Error::InvalidArgument(
                "give either --fit-normalization or the normalization's numbers, not both".into(),
            ));
        }
        let kind = match kind {
            NormalizationArg::Minmax => "minmax",
            NormalizationArg::Standard => "standard",
            NormalizationArg::None | NormalizationArg::WindowMinmax => "none or window-minmax",
        };
        let mut npy = NpyWindows::open(path)?;
        if npy.is_empty() {
            return Err(Error::InvalidInput {
                path: path.clone(),
                reason: "holds no windows to fit a normalization on".into(),
            });
        }
        // Streamed in chunks: a training set is never held whole. The first
        // unreadable chunk or non-finite value stops the fit with its error.
        let failure: std::cell::RefCell<Option<Error>> = Default::default();
        let mut index = 0usize;
        let windows = std::iter::from_fn(|| {
            if failure.borrow().is_some() {
                return None;
            }
            match npy.next_chunk(4096) {
                Ok(chunk) if chunk.is_empty() => None,
                Ok(chunk) => Some(chunk),
                Err(e) => {
                    *failure.borrow_mut() = Some(e);
                    None
                }
            }
        })
        .flatten()
        .map_while(|w| {
            let i = index;
            index += 1;
            match w.first_non_finite() {
                None => Some(w),
                Some((sample, axis)) => {
                    failure.borrow_mut().get_or_insert(Error::InvalidInput {
                        path: path.clone(),
                        reason: format!(
                            "window {i} holds a non-finite value (sample {sample}, axis {axis}); a normalization fitted on it would be meaningless"
                        ),
                    });
                    None
                }
            }
        });
        let fitted = interop::fit_normalization(kind, windows.map(|w| w.values().to_vec()));
        if let Some(e) = failure.into_inner() {
            return Err(e);
        }
        return fitted.map(Some);
    }
    let need =
        |what: &str, v: Option<[f64; AXES]>| {
            v.ok_or_else(|| {
                Error::InvalidArgument(format!(
                "--normalization {} needs --{what} (or --fit-normalization TRAINING_WINDOWS.npy)",
                if what.contains("min") || what.contains("max") { "minmax" } else { "standard" }
            ))
            })
        };
    let unexpected = |ok: bool| {
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidArgument(
                "normalization numbers given that this --normalization does not use".into(),
            ))
        }
    };
    Ok(Some(match kind {
        NormalizationArg::None => {
            unexpected(!given_values)?;
            Normalization::None
        }
        NormalizationArg::WindowMinmax => {
            unexpected(!given_values)?;
            Normalization::WindowMinMax
        }
        NormalizationArg::Minmax => {
            unexpected(mean.is_none() && std.is_none())?;
            Normalization::MinMax {
                min: need("normalization-min", min)?,
                max: need("normalization-max", max)?,
            }
        }
        NormalizationArg::Standard => {
            unexpected(min.is_none() && max.is_none())?;
            Normalization::Standard {
                mean: need("normalization-mean", mean)?,
                std: need("normalization-std", std)?,
            }
        }
    }))
}

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::core::layout::Layout;
use rlcnn::research::metrics::Evaluation;
use rlcnn::research::protocol::{self, HoldOut};
use rlcnn::{Error, ModelWeights};

use super::BackendOptions;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SplitArg {
    /// The held-out windows (a case's zero-shot points: the paper's test set).
    Test,
    Validation,
    Train,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// Data set folder (written by `rlcnn synth` or `rlcnn dataset build`).
    #[arg(long)]
    data: PathBuf,
    /// Zero-shot case (1–5): short for `--hold-out case:N`.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=5), conflicts_with = "hold_out")]
    case: Option<u8>,
    /// The hold-out to evaluate on (as `train --hold-out`); default: the one
    /// recorded in the weights by `rlcnn train`.
    #[arg(long, value_parser = HoldOut::parse)]
    hold_out: Option<HoldOut>,
    #[arg(long, value_enum, default_value_t = SplitArg::Test)]
    split: SplitArg,
    /// Write the figures as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the confusion matrices as PREFIX-regions.png and PREFIX-halves.png
    /// (needs `--features figures`).
    #[arg(long)]
    png_prefix: Option<PathBuf>,
    #[command(flatten)]
    backend: BackendOptions,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    if args.png_prefix.is_some() && !cfg!(feature = "figures") {
        // Refused before the evaluation runs, not after.
        return Err(Error::InvalidArgument(
            "--png-prefix needs an rlcnn built with `--features figures`".into(),
        ));
    }
    let mut guard = PathGuard::default();
    guard.input("--weights", &args.weights)?;
    for name in ["dataset.json", "windows.npy", "labels.csv"] {
        let file = args.data.join(name);
        if file.exists() {
            guard.input("--data", &file)?;
        }
    }
    if let Some(json) = &args.json {
        guard.output("--json", json)?;
    }
    if let Some(prefix) = &args.png_prefix {
        for suffix in PNG_SUFFIXES {
            guard.output("--png-prefix", &with_suffix(prefix, suffix))?;
        }
    }
    let weights = Arc::new(ModelWeights::load(&args.weights)?);
    let hold_out = hold_out_of(&args, &weights)?;
    let repeat = repeat_of(&args.weights, &weights)?;
    let set = rlcnn::research::dataset::read(&args.data)?;
    let layout = weights.metadata.layout.clone();
    let data_layout = protocol::dataset_layout(&set);
    if data_layout.region_names() != layout.region_names()
        || data_layout.shape() != layout.shape()
        || data_layout.group_names() != layout.group_names()
    {
        return Err(Error::InvalidArgument(format!(
            "{} localizes on regions {} in groups {} (layout {:?}); {} labels regions {} in groups {} (layout {:?})",
            args.weights.display(),
            layout.region_names().join(","),
            group_summary(&layout),
            layout.name,
            args.data.display(),
            data_layout.region_names().join(","),
            group_summary(&data_layout),
            data_layout.name
        )));
    }
    let split = protocol::split_set(&set, &hold_out, repeat)?;
    let indices = match args.split {
        SplitArg::Test => &split.test,
        SplitArg::Validation => &split.validation,
        SplitArg::Train => &split.train,
    };
    if indices.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: the {} split of {} on {} holds no windows: nothing to evaluate",
            args.weights.display(),
            format!("{:?}", args.split).to_lowercase(),
            hold_out.describe(),
            args.data.display()
        )));
    }
    let localizer = args.backend.localizer(weights.clone())?;
    let started = std::time::Instant::now();
    let mut pairs = Vec::with_capacity(indices.len());
    let mut rejected = 0usize;
    for chunk in indices.chunks(256) {
        let windows = chunk
            .iter()
            .map(|&i| set.examples[i].window.clone())
            .collect();
        for (answer, &i) in localizer.localize(windows)?.into_iter().zip(chunk) {
            match answer {
                Ok(l) => pairs.push((set.examples[i].region.index(), l.region.index())),
                Err(_) => rejected += 1,
            }
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let evaluation = Evaluation::from_layout_pairs(&layout, pairs)
        .map_err(|e| Error::InvalidArgument(format!("{}: {e}", args.weights.display())))?;
    let on = on_what(&hold_out, repeat);
    let title = format!(
        "{} on {on}, {:?} split ({})",
        weights.model.architecture,
        args.split,
        args.weights.display()
    );
    println!("{}", evaluation.to_markdown_for(&title, &layout));
    println!(
        "{rejected} window(s) rejected; {seconds:.2} s on {}",
        localizer.backend().describe()
    );
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "weights": args.weights.display().to_string(),
            "architecture": weights.model.architecture.to_string(),
            "case": hold_out.case(),
            "hold_out": hold_out.describe(),
            "repeat": repeat,
            "split": format!("{:?}", args.split).to_lowercase(),
            "layout": layout.name,
            "region_names": layout.region_names(),
            "group_names": layout.group_names(),
            "regions_per_group": layout.shape(),
            "rejected": rejected,
            "seconds": seconds,
            "backend": localizer.backend().describe(),
            "evaluation": evaluation,
        });
        PendingFile::create(path)?.write_all_and_commit(format!("{json:#}\n").as_bytes())?;
    }
    if let Some(prefix) = &args.png_prefix {
        let split = format!("{:?}", args.split).to_lowercase();
        draw(
            prefix,
            &evaluation,
            &layout,
            &format!(
                "{} on {on}, {split} split",
                weights.model.architecture.paper_name()
            ),
        )?;
    }
    Ok(if rejected > 0 {
        ExitCode::from(super::EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}

/// The hold-out to evaluate on: `--hold-out`, `--case`, or what the weights record.
fn hold_out_of(args: &Args, weights: &ModelWeights) -> rlcnn::Result<HoldOut> {
    if let Some(h) = &args.hold_out {
        return Ok(h.clone());
    }
    if let Some(c) = args.case {
        return Ok(HoldOut::Case(c.into()));
    }
    if let Some(text) = weights.metadata.extra.get(protocol::HOLD_OUT_KEY) {
        return HoldOut::parse(text).map_err(|e| Error::InvalidInput {
            path: args.weights.clone(),
            reason: format!("metadata `{}`: {e}", protocol::HOLD_OUT_KEY),
        });
    }
    match weights.metadata.provenance.case {
        Some(c) => Ok(HoldOut::Case(c as usize)),
        None => Err(Error::InvalidArgument(format!(
            "{} records no hold-out or case: pass --hold-out or --case 1..5",
            args.weights.display()
        ))),
    }
}

/// The repeat the weights record (`rlcnn train --repeat`); 1 when none.
fn repeat_of(path: &std::path::Path, weights: &ModelWeights) -> rlcnn::Result<usize> {
    match weights.metadata.extra.get(protocol::REPEAT_KEY) {
        None => Ok(1),
        Some(text) => match text.parse::<usize>() {
            Ok(r) if r >= 1 => Ok(r),
            _ => Err(Error::InvalidInput {
                path: path.to_path_buf(),
                reason: format!(
                    "metadata `{}` is {text:?}, not a repeat (1, 2, …)",
                    protocol::REPEAT_KEY
                ),
            }),
        },
    }
}

/// "case 2" or "points:R1.1,R2.3", with ", repeat K" beyond the first.
fn on_what(hold_out: &HoldOut, repeat: usize) -> String {
    let base = match hold_out.case() {
        Some(c) => format!("case {c}"),
        None => hold_out.describe(),
    };
    if repeat == 1 {
        base
    } else {
        format!("{base}, repeat {repeat}")
    }
}

/// The files `--png-prefix P` writes: P-regions.png and P-halves.png.
pub(super) const PNG_SUFFIXES: [&str; 2] = ["-regions.png", "-halves.png"];

pub(super) fn with_suffix(prefix: &std::path::Path, suffix: &str) -> PathBuf {
    let mut name = prefix.as_os_str().to_os_string();
    name.push(suffix);
    PathBuf::from(name)
}

/// Both confusion matrices of an evaluation, titled `title` (model, hold-out
/// and split) and labelled with `layout`'s names (`eval --png-prefix`,
/// `report --png-dir`).
#[cfg(feature = "figures")]
pub(super) fn draw(
    prefix: &std::path::Path,
    evaluation: &Evaluation,
    layout: &Layout,
    title: &str,
) -> rlcnn::Result<()> {
    let names = |v: Vec<&str>| v.into_iter().map(str::to_string).collect::<Vec<_>>();
    let halves = &evaluation.halves;
    let groups = if layout.group_names() == ["U", "L"] {
        "halves"
    } else {
        "groups"
    };
    rlcnn::research::plot::confusion_png(
        &with_suffix(prefix, PNG_SUFFIXES[0]),
        &evaluation.regions,
        &names(layout.region_names()),
        &format!(
            "{title}: regions, accuracy {:.2} %",
            100.0 * evaluation.accuracy
        ),
    )?;
    rlcnn::research::plot::confusion_png(
        &with_suffix(prefix, PNG_SUFFIXES[1]),
        halves,
        &names(layout.group_names()),
        &format!(
            "{title}: {groups}, accuracy {:.2} %",
            100.0 * halves.accuracy()
        ),
    )
}

#[cfg(not(feature = "figures"))]
pub(super) fn draw(
    _prefix: &std::path::Path,
    _evaluation: &Evaluation,
    _layout: &Layout,
    _title: &str,
) -> rlcnn::Result<()> {
    unreachable!("run() refuses --png-prefix without the figures feature")
}

/// `U:4,L:4`: each group's name and region count, for messages.
fn group_summary(layout: &rlcnn::core::layout::Layout) -> String {
    layout
        .groups
        .iter()
        .map(|g| format!("{}:{}", g.name, g.regions.len()))
        .collect::<Vec<_>>()
        .join(",")
}

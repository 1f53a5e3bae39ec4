use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::research::metrics::Evaluation;
use rlcnn::{Error, ModelWeights};

use super::BackendOptions;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SplitArg {
    /// The case's zero-shot points (the paper's test set).
    Test,
    Validation,
    Train,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// Data set folder written by `rlcnn synth`.
    #[arg(long)]
    data: PathBuf,
    /// Zero-shot case (1–5); default: the case recorded in the weights.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=5))]
    case: Option<u8>,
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
    let case = args
        .case
        .map(usize::from)
        .or(weights.metadata.provenance.case.map(|c| c as usize))
        .ok_or_else(|| {
            Error::InvalidArgument(format!(
                "{} records no case: pass --case 1..5",
                args.weights.display()
            ))
        })?;
    let set = rlcnn::research::dataset::read(&args.data)?;
    let split = set.split(case)?;
    let indices = match args.split {
        SplitArg::Test => &split.test,
        SplitArg::Validation => &split.validation,
        SplitArg::Train => &split.train,
    };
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
                Ok(l) => pairs.push((set.examples[i].region, l.region)),
                Err(_) => rejected += 1,
            }
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let evaluation = Evaluation::from_pairs(pairs);
    let title = format!(
        "{} on case {case}, {:?} split ({})",
        weights.model.architecture,
        args.split,
        args.weights.display()
    );
    println!("{}", evaluation.to_markdown(&title));
    println!(
        "{rejected} window(s) rejected; {seconds:.2} s on {}",
        localizer.backend().describe()
    );
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "weights": args.weights.display().to_string(),
            "architecture": weights.model.architecture.to_string(),
            "case": case,
            "split": format!("{:?}", args.split).to_lowercase(),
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
            weights.model.architecture,
            case,
            &split,
        )?;
    }
    Ok(if rejected > 0 {
        ExitCode::from(super::EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}

/// The files `--png-prefix P` writes: P-regions.png and P-halves.png.
pub(super) const PNG_SUFFIXES: [&str; 2] = ["-regions.png", "-halves.png"];

pub(super) fn with_suffix(prefix: &std::path::Path, suffix: &str) -> PathBuf {
    let mut name = prefix.as_os_str().to_os_string();
    name.push(suffix);
    PathBuf::from(name)
}

/// Both confusion matrices of an evaluation, titled with the model, case
/// and split (`eval --png-prefix`, `report --png-dir`).
#[cfg(feature = "figures")]
pub(super) fn draw(
    prefix: &std::path::Path,
    evaluation: &Evaluation,
    architecture: rlcnn::core::model::Architecture,
    case: usize,
    split: &str,
) -> rlcnn::Result<()> {
    let model = format!(
        "{} on case {case}, {split} split",
        architecture.paper_name()
    );
    let regions: Vec<String> = (1..=8).map(|i| format!("R{i}")).collect();
    let halves = &evaluation.halves;
    rlcnn::research::plot::confusion_png(
        &with_suffix(prefix, PNG_SUFFIXES[0]),
        &evaluation.regions,
        &regions,
        &format!(
            "{model}: regions, accuracy {:.2} %",
            100.0 * evaluation.accuracy
        ),
    )?;
    rlcnn::research::plot::confusion_png(
        &with_suffix(prefix, PNG_SUFFIXES[1]),
        halves,
        &["U".into(), "L".into()],
        &format!(
            "{model}: halves, accuracy {:.2} %",
            100.0 * halves.accuracy()
        ),
    )
}

#[cfg(not(feature = "figures"))]
pub(super) fn draw(
    _prefix: &std::path::Path,
    _evaluation: &Evaluation,
    _architecture: rlcnn::core::model::Architecture,
    _case: usize,
    _split: &str,
) -> rlcnn::Result<()> {
    unreachable!("run() refuses --png-prefix without the figures feature")
}

//! `rlcnn dataset build`: a data set from a lab's recordings, labels table
//! and layout (docs/src/datasets.md).

use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::layout::Layout;
use rlcnn::research::dataset::build::{build, BuildOptions};
use rlcnn::Error;

use super::recording_args::{DetectorArgs, RecordingArgs};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    command: DatasetCommand,
}

#[derive(clap::Subcommand, Debug)]
enum DatasetCommand {
    /// Cut one window per labelled collision from a lab's recordings into a
    /// data set (layout.toml, windows.npy, labels.csv, dataset.json), listing
    /// every label row that gave none and why.
    Build(BuildArgs),
}

#[derive(clap::Args, Debug)]
pub struct BuildArgs {
    /// The labels table (CSV): one row per collision with the columns
    /// recording (a path relative to the table) and point (a name in the
    /// layout), optionally onset_s or onset_sample, trial, configuration,
    /// and any others (kept as metadata).
    #[arg(long)]
    labels: PathBuf,
    /// The port layout (TOML), or `paper` for the paper's 2 × 4 × 6 face.
    #[arg(long)]
    layout: String,
    /// The data set's folder: must not exist yet (or be empty).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    recording: RecordingArgs,
    #[command(flatten)]
    detector: DetectorArgs,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    match args.command {
        DatasetCommand::Build(a) => run_build(a),
    }
}

fn load_layout(arg: &str) -> rlcnn::Result<Layout> {
    if arg == "paper" {
        return Ok(Layout::paper());
    }
    let path = PathBuf::from(arg);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::Io {
        path: path.clone(),
        source: e,
    })?;
    Layout::from_toml_str(&text).map_err(|reason| Error::InvalidInput { path, reason })
}

fn run_build(args: BuildArgs) -> rlcnn::Result<ExitCode> {
    if args.recording.resample {
        return Err(Error::InvalidArgument(
            "--resample: dataset build cuts windows at the recordings' own sample numbers, so recordings must be at the model's rate (1500 Hz)".into(),
        ));
    }
    let mut guard = rlcnn::core::files::PathGuard::default();
    guard.input("--labels", &args.labels)?;
    if args.layout != "paper" {
        guard.input("--layout", args.layout.as_ref())?;
    }
    let layout = load_layout(&args.layout)?;
    let options = BuildOptions {
        recording: args.recording.options(rlcnn::core::model::SAMPLE_RATE_HZ)?,
        detector: args.detector.params()?,
        ..BuildOptions::default()
    };
    let built = build(&args.labels, &layout, &args.out, &options)?;
    let m = &built.manifest;
    eprintln!(
        "{} windows from {} label rows ({} rejected) of {} source files in {}",
        m.windows,
        built.label_rows,
        m.rejected.len(),
        m.sources.len(),
        args.out.display()
    );
    for p in &m.windows_per_point {
        eprintln!("  {}: {} windows", p.point, p.windows);
    }
    for r in &m.rejected {
        eprintln!(
            "  rejected: {} line {}: {}: {}",
            args.labels.display(),
            r.line,
            r.recording,
            r.reason
        );
    }
    Ok(if m.rejected.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(super::EXIT_REJECTED)
    })
}

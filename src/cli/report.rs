use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::core::model::Architecture;
use rlcnn::research::report::{paired, repeats, CaseEvaluation, Report};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// `rlcnn eval --json` files, one per model, hold-out (case) and repeat
    /// (zero-shot split).
    #[arg(required = true)]
    evaluations: Vec<PathBuf>,
    /// Write the Markdown here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also write the figures as JSON: each model and hold-out's per-repeat
    /// figures with mean ± sd, and the paired comparisons.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Compare two models over the (hold-out, repeat) pairs both were
    /// evaluated on: `rl-cnn,bn-dcnn` gives RL-CNN's accuracy minus
    /// BN-DCNN's per pair, their mean and a bootstrap 95 % interval
    /// (10 000 resamples, seeded). May be given several times.
    #[arg(long, value_name = "A,B", value_parser = paired::parse_pair)]
    paired: Vec<(Architecture, Architecture)>,
    /// Also draw each evaluation's confusion matrices from its JSON, as
    /// `DIR/<name>-regions.png` and `DIR/<name>-halves.png` for
    /// `<name>.eval.json` (dots in the name as dashes), as `eval
    /// --png-prefix` draws them (needs `--features figures`).
    #[arg(long, value_name = "DIR")]
    png_dir: Option<PathBuf>,
}

/// The figure prefix in `dir` for an evaluation file: its name without
/// `.eval.json` (or `.json`), dots as dashes (`rlcnn-case1.f16.eval.json`:
/// `rlcnn-case1-f16`).
fn png_prefix(dir: &std::path::Path, evaluation: &std::path::Path) -> PathBuf {
    let name = evaluation
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = name
        .strip_suffix(".eval.json")
        .or_else(|| name.strip_suffix(".json"))
        .unwrap_or(&name);
    dir.join(stem.replace('.', "-"))
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let mut guard = PathGuard::default();
    for e in &args.evaluations {
        guard.input("evaluation", e)?;
    }
    if let Some(out) = &args.out {
        guard.output("--out", out)?;
    }
    if let Some(json) = &args.json {
        guard.output("--json", json)?;
    }
    if let Some(dir) = &args.png_dir {
        if !cfg!(feature = "figures") {
            return Err(rlcnn::Error::InvalidArgument(
                "--png-dir needs an rlcnn built with `--features figures`".into(),
            ));
        }
        for e in &args.evaluations {
            for suffix in super::eval::PNG_SUFFIXES {
                guard.output(
                    "--png-dir",
                    &super::eval::with_suffix(&png_prefix(dir, e), suffix),
                )?;
            }
        }
    }
    // Each file is read once; the tables are checked (one file per model,
    // hold-out and repeat) and the comparisons made before anything is written.
    let cells = args
        .evaluations
        .iter()
        .map(|path| CaseEvaluation::read(path))
        .collect::<rlcnn::Result<Vec<_>>>()?;
    let report = Report::new(cells.clone())?;
    let pairings = args
        .paired
        .iter()
        .map(|&(a, b)| paired::compare(&report, a, b))
        .collect::<rlcnn::Result<Vec<_>>>()?;
    let mut markdown = report.to_markdown();
    for pairing in &pairings {
        markdown += &paired::markdown(pairing);
    }
    if let Some(dir) = &args.png_dir {
        for cell in &cells {
            // `CaseEvaluation` accepts only the zero-shot (test) split.
            let title = format!(
                "{} on {}, test split",
                cell.architecture.paper_name(),
                cell.on_what()
            );
            super::eval::draw(
                &png_prefix(dir, &cell.source),
                &cell.evaluation,
                &cell.layout,
                &title,
            )?;
        }
    }
    if let Some(path) = &args.json {
        let layout = &report.cells()[0].layout;
        let json = serde_json::json!({
            "region_names": layout.region_names(),
            "group_names": layout.group_names(),
            "runs": repeats::repeated_runs(&report),
            "paired": pairings,
            "sources": cells.iter().map(|c| c.source.display().to_string()).collect::<Vec<_>>(),
        });
        PendingFile::create(path)?.write_all_and_commit(format!("{json:#}\n").as_bytes())?;
    }
    match &args.out {
        Some(path) => PendingFile::create(path)?.write_all_and_commit(markdown.as_bytes())?,
        None => print!("{markdown}"),
    }
    Ok(ExitCode::SUCCESS)
}

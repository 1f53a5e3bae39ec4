use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::research::report::{CaseEvaluation, Report};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// `rlcnn eval --json` files, one per model and case (zero-shot split).
    #[arg(required = true)]
    evaluations: Vec<PathBuf>,
    /// Write the Markdown here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Also draw each evaluation's confusion matrices from its JSON, as
    /// `DIR/<name>-regions.png` and `DIR/<name>-halves.png` for
    /// `<name>.eval.json` (dots in the name as dashes), as `eval
    /// --png-prefix` draws them (needs `--features train`).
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
    if let Some(dir) = &args.png_dir {
        if !cfg!(feature = "train") {
            return Err(rlcnn::Error::InvalidArgument(
                "--png-dir needs an rlcnn built with `--features train`".into(),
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
    let markdown = Report::read(&args.evaluations)?.to_markdown();
    if let Some(dir) = &args.png_dir {
        for path in &args.evaluations {
            let cell = CaseEvaluation::read(path)?;
            let split = serde_json::from_str::<serde_json::Value>(
                &std::fs::read_to_string(path).unwrap_or_default(),
            )
            .ok()
            .and_then(|v| v["split"].as_str().map(String::from))
            .unwrap_or_else(|| "test".into());
            let model = format!(
                "{} on case {}, {split} split",
                cell.architecture.paper_name(),
                cell.case
            );
            super::eval::draw(&png_prefix(dir, path), &cell.evaluation, &model)?;
        }
    }
    match &args.out {
        Some(path) => PendingFile::create(path)?.write_all_and_commit(markdown.as_bytes())?,
        None => print!("{markdown}"),
    }
    Ok(ExitCode::SUCCESS)
}

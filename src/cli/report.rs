use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::research::report::Report;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// `rlcnn eval --json` files, one per model and case (zero-shot split).
    #[arg(required = true)]
    evaluations: Vec<PathBuf>,
    /// Write the Markdown here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let mut guard = PathGuard::default();
    for e in &args.evaluations {
        guard.input("evaluation", e)?;
    }
    if let Some(out) = &args.out {
        guard.output("--out", out)?;
    }
    let markdown = Report::read(&args.evaluations)?.to_markdown();
    match &args.out {
        Some(path) => PendingFile::create(path)?.write_all_and_commit(markdown.as_bytes())?,
        None => print!("{markdown}"),
    }
    Ok(ExitCode::SUCCESS)
}

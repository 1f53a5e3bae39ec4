use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::report::Report;
use rlcnn::Error;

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
    let markdown = Report::read(&args.evaluations)?.to_markdown();
    match &args.out {
        Some(path) => std::fs::write(path, markdown).map_err(|e| Error::Io {
            path: path.clone(),
            source: e,
        })?,
        None => print!("{markdown}"),
    }
    Ok(ExitCode::SUCCESS)
}

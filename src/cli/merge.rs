//! `rlcnn merge`: the parts of a sharded `score` run into one output.

use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::files::{PathGuard, PendingFile};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The parts written by `score --shard K/N --output PART`, each with its
    /// manifest `PART.shard.json` beside it; all N of them, in any order.
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// The merged output: what one `score` run over the same inputs writes.
    #[arg(long, value_parser = super::process::output_path)]
    output: PathBuf,
    /// No summary on standard error.
    #[arg(short, long)]
    quiet: bool,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let mut guard = PathGuard::default();
    for part in &args.parts {
        guard.input("PARTS", part)?;
        guard.input("PARTS", &rlcnn::pipeline::merge::manifest_path(part))?;
    }
    guard.output("--output", &args.output)?;
    let pending = PendingFile::create(&args.output)?;
    let summary = rlcnn::pipeline::merge::merge(&args.parts, pending.writer()?)?;
    pending.commit()?;
    // As from one run: the rows of the inputs that could be read are
    // written, and those that failed are named, always, with exit 4.
    for failed in &summary.failed_inputs {
        eprintln!("input failed (when its part was scored): {failed}");
    }
    if !args.quiet {
        eprintln!(
            "merged {} shards: {} rows into {}",
            summary.shards,
            summary.rows,
            args.output.display()
        );
    }
    Ok(if summary.failed_inputs.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(super::EXIT_INPUTS_FAILED)
    })
}

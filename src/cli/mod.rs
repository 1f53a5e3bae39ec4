//! Subcommands of `rlcnn`.

mod info;
mod init_weights;
mod score;

use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

/// A fatal error: nothing (or not everything) could be done.
pub const EXIT_FAILURE: u8 = 1;
/// The run completed, but some windows were rejected (each has a row with its reason).
pub const EXIT_REJECTED: u8 = 3;

#[derive(Parser, Debug)]
#[command(
    name = "rlcnn",
    version,
    about = "RL-CNN collision localization on the CPU or any GPU (wgpu)"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Model summary (layers, shapes, parameters, metadata) and the compute adapters found.
    Info(info::Args),
    /// Score pre-segmented windows: one output row per window.
    Score(score::Args),
    /// Write randomly initialized (He-normal) weights marked `untrained`.
    InitWeights(init_weights::Args),
}

/// Which backend runs the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendArg {
    /// The CPU reference (f64 accumulation, all cores).
    Cpu,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    Csv,
    Jsonl,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DtypeArg {
    F32,
    F16,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ArchitectureArg {
    RlCnn,
    Dcnn,
    BnDcnn,
}

impl From<ArchitectureArg> for rlcnn::model::Architecture {
    fn from(a: ArchitectureArg) -> Self {
        match a {
            ArchitectureArg::RlCnn => rlcnn::model::Architecture::RlCnn,
            ArchitectureArg::Dcnn => rlcnn::model::Architecture::Dcnn,
            ArchitectureArg::BnDcnn => rlcnn::model::Architecture::BnDcnn,
        }
    }
}

pub fn run(cli: Cli) -> rlcnn::Result<ExitCode> {
    match cli.command {
        Command::Info(a) => info::run(a),
        Command::Score(a) => score::run(a),
        Command::InitWeights(a) => init_weights::run(a),
    }
}

use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::weights::{InitOptions, ModelWeights, StorageDtype};

use super::{ArchitectureArg, DtypeArg};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Seed of the initialization; the same seed writes the same file.
    #[arg(long)]
    seed: u64,
    /// Where to write the safetensors file.
    #[arg(long)]
    out: PathBuf,
    /// Storage type of the tensors.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    #[arg(long, value_enum, default_value_t = ArchitectureArg::RlCnn)]
    architecture: ArchitectureArg,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let weights = ModelWeights::random(
        args.architecture.into(),
        InitOptions {
            seed: args.seed,
            randomize_statistics: false,
        },
    );
    let dtype = match args.dtype {
        DtypeArg::F32 => StorageDtype::F32,
        DtypeArg::F16 => StorageDtype::F16,
    };
    weights.save(&args.out, dtype)?;
    eprintln!(
        "wrote {} ({}, {} parameters, {}, untrained, seed {})",
        args.out.display(),
        weights.model.architecture,
        weights.model.parameter_count(),
        dtype.as_str(),
        args.seed
    );
    Ok(ExitCode::SUCCESS)
}

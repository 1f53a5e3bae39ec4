use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::layout::Layout;
use rlcnn::core::weights::{InitOptions, ModelWeights, StorageDtype};
use rlcnn::Error;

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
    /// A port layout (TOML, as `layout.toml` of a data set): the model's
    /// groups and regions follow it and the file records it. Left out: the
    /// paper's 2 × 4 layout.
    #[arg(long, value_name = "FILE.toml")]
    layout: Option<PathBuf>,
}

/// The layout in `path`; errors name the file (and the TOML line or entry).
fn read_layout(path: &std::path::Path) -> rlcnn::Result<Layout> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.into(),
        source,
    })?;
    Layout::from_toml_str(&text).map_err(|reason| Error::InvalidInput {
        path: path.into(),
        reason,
    })
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let options = InitOptions {
        seed: args.seed,
        randomize_statistics: false,
    };
    let weights = match &args.layout {
        None => ModelWeights::random(args.architecture.into(), options),
        Some(path) => {
            let layout = read_layout(path)?;
            ModelWeights::random_for_layout(args.architecture.into(), &layout, options)
                .map_err(|e| Error::InvalidArgument(format!("--layout {}: {e}", path.display())))?
        }
    };
    let dtype = match args.dtype {
        DtypeArg::F32 => StorageDtype::F32,
        DtypeArg::F16 => StorageDtype::F16,
    };
    weights.save(&args.out, dtype)?;
    let layout = &weights.metadata.layout;
    eprintln!(
        "wrote {} ({} over layout {} ({}), {} parameters, {}, untrained, seed {})",
        args.out.display(),
        weights.model.architecture,
        layout.name,
        shape_text(&layout.shape()),
        weights.model.parameter_count(),
        dtype.as_str(),
        args.seed
    );
    Ok(ExitCode::SUCCESS)
}

/// `2 × 4`, `4 + 2 + 3`: regions per group.
pub fn shape_text(shape: &[usize]) -> String {
    let equal = shape.windows(2).all(|w| w[0] == w[1]);
    match shape {
        [first, ..] if equal => format!("{} × {first}", shape.len()),
        _ => shape
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(" + "),
    }
}

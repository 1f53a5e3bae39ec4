use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::files::PathGuard;
use rlcnn::core::layout::Layout;
use rlcnn::interop::onnx::output_names;
use rlcnn::interop::{export_onnx, ExportOptions};
use rlcnn::ModelWeights;

use super::import::FlattenArg;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The rlcnn weights file to export.
    #[arg(long)]
    weights: PathBuf,
    /// The folder to write root.onnx (and for RL-CNN one graph per leaf:
    /// upper.onnx and lower.onnx for two groups, leaf1.onnx … for more) into.
    #[arg(long)]
    out: PathBuf,
    /// The order fc1 reads the flattened features in: chw flattens NCHW maps
    /// (PyTorch), hwc transposes to NHWC first (Keras).
    #[arg(long, value_enum, default_value_t = FlattenArg::Chw)]
    flatten: FlattenArg,
    /// Where the normalization goes: graph (the graphs take recorded units and
    /// normalize), or metadata (they take normalized windows; it is recorded only).
    #[arg(long, value_enum, default_value_t = NormalizationIn::Graph)]
    normalization_in: NormalizationIn,
    /// Fold each batch norm into the convolution before it (fewer nodes for
    /// deployment; the file then imports back with identity batch norms and
    /// rescaled convolutions, the same network but not the same tensors).
    #[arg(long)]
    fold_batch_norm: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum NormalizationIn {
    Graph,
    Metadata,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let weights = ModelWeights::load(&args.weights)?;
    let mut guard = PathGuard::default();
    guard.input("--weights", &args.weights)?;
    if args.out.exists() && !args.out.is_dir() {
        return Err(rlcnn::Error::InvalidArgument(format!(
            "--out {} is a file; name a folder to write the graphs into",
            args.out.display()
        )));
    }
    std::fs::create_dir_all(&args.out).map_err(|e| {
        rlcnn::Error::InvalidArgument(format!(
            "--out {}: cannot create the folder: {e}",
            args.out.display()
        ))
    })?;
    for stage in weights.model.stages() {
        guard.output("--out", &args.out.join(format!("{}.onnx", stage.name)))?;
    }
    let options = ExportOptions {
        flatten: args.flatten.into(),
        normalization_in_graph: args.normalization_in == NormalizationIn::Graph,
        fold_batch_norm: args.fold_batch_norm,
    };
    let written = export_onnx(&weights, &args.out, options)?;
    let paper = weights.metadata.layout == Layout::paper();
    for (path, stage) in written.iter().zip(weights.model.stages()) {
        if paper {
            eprintln!("wrote {}", path.display());
        } else {
            // Another port's layout: what each graph's outputs are.
            let names = output_names(&weights, stage).join(", ");
            let root_of_two = stage.name == "root" && weights.model.leaves.len() == 2;
            eprintln!(
                "wrote {} (probabilities of {})",
                path.display(),
                if root_of_two {
                    format!("{names}: the first group; its leaf runs at 0.5 and above")
                } else if stage.name == "root" && weights.model.leaves.len() > 2 {
                    format!("{names}; the most probable group's leaf runs")
                } else {
                    names
                }
            );
        }
    }
    eprintln!(
        "{} as ONNX opset {}: input `window` [batch, 400, 6] in {}, outputs `logits` and `probabilities`",
        weights.model.architecture,
        rlcnn::interop::onnx::OPSET,
        if options.normalization_in_graph {
            "recorded units (the graphs normalize)".to_string()
        } else {
            format!(
                "model units (normalize first: {}, recorded in the metadata)",
                weights.metadata.normalization.kind()
            )
        }
    );
    Ok(ExitCode::SUCCESS)
}

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use rlcnn::diagnostics::verify::{compare, Tolerance};
use rlcnn::pipeline::input::NpyWindows;
use rlcnn::{Localizer, ModelWeights};

use super::EXIT_MISMATCH;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// Pre-segmented windows: NPY [N, 400, 6].
    #[arg(long)]
    input: PathBuf,
    /// The backend compared with the f64 reference.
    #[arg(long, value_enum, default_value_t = super::BackendArg::Gpu)]
    backend: super::BackendArg,
    #[arg(long)]
    adapter: Option<String>,
    /// Use the adapter at this position in `rlcnn info`'s list (for machines
    /// with several GPUs of one name); with --adapter, both must agree.
    #[arg(long, value_name = "N")]
    adapter_index: Option<usize>,
    /// Threads of the CPU backends: 0 or left out, every core; at most 4 per
    /// core (at least 8).
    #[arg(long, value_parser = super::ranges::threads)]
    threads: Option<u32>,
    /// Instruction set of the CPU backend's kernels.
    #[arg(long, value_enum, default_value_t = super::CpuIsaArg::Auto)]
    cpu_isa: super::CpuIsaArg,
    #[arg(long, default_value_t = rlcnn::backend::gpu::DEFAULT_MAX_BATCH, value_parser = clap::value_parser!(u32).range(1..=65_535))]
    max_batch: u32,
    /// Storage of the dense weights (GPU or CPU backend): f16 and int8 show their accuracy cost here.
    #[arg(long, value_enum, default_value_t = super::PrecisionArg::F32)]
    precision: super::PrecisionArg,
    /// GPU kernels: `auto` (measured once per adapter and model, cached) or
    /// one variant by name, to verify each.
    #[arg(long, value_enum, default_value_t = super::KernelVariantArg::Auto)]
    kernels: super::KernelVariantArg,
    /// Absolute tolerance on probabilities (0 to 1).
    #[arg(long, default_value_t = Tolerance::default().abs, value_parser = super::ranges::tolerance)]
    abs_tol: f32,
    /// Relative tolerance on probabilities (0 to 1).
    #[arg(long, default_value_t = Tolerance::default().rel, value_parser = super::ranges::tolerance)]
    rel_tol: f32,
    /// Seconds to wait for the GPU to finish one batch before stopping with an error.
    #[arg(long, default_value_t = rlcnn::backend::gpu::DEFAULT_WAIT_TIMEOUT.as_secs_f64(), value_parser = super::ranges::timeout_s)]
    gpu_timeout_s: f64,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    // Opened first: a file with no windows verifies nothing, which is no PASS.
    let mut input = NpyWindows::open(&args.input)?;
    if input.is_empty() {
        return Err(rlcnn::Error::InvalidInput {
            path: args.input.clone(),
            reason: "holds no windows: nothing to verify".into(),
        });
    }
    let weights = Arc::new(ModelWeights::load(&args.weights)?);
    let options = super::BackendOptions {
        backend: args.backend,
        adapter: args.adapter.clone(),
        adapter_index: args.adapter_index,
        max_batch: args.max_batch,
        precision: args.precision,
        gpu_timeout_s: args.gpu_timeout_s,
        threads: args.threads,
        cpu_isa: args.cpu_isa,
        kernels: args.kernels,
    };
    let gpu = options.localizer(weights.clone())?;
    // The f64 reference on every core.
    let cpu = Localizer::builder(weights.clone())
        .backend(rlcnn::backend::BackendChoice::Reference)
        .build()?;
    let (mut reference, mut other) = (Vec::new(), Vec::new());
    loop {
        let chunk = input.next_chunk(args.max_batch as usize)?;
        if chunk.is_empty() {
            break;
        }
        other.extend(gpu.localize(chunk.clone())?);
        reference.extend(cpu.localize(chunk)?);
    }
    let tolerance = Tolerance {
        abs: args.abs_tol,
        rel: args.rel_tol,
    };
    let c = compare(cpu.layout(), &reference, &other, tolerance);
    println!("reference: {}", cpu.backend().describe());
    println!("compared:  {}", gpu.backend().describe());
    println!("windows: {} ({} scored by both)", c.windows, c.compared);
    println!(
        "max abs difference per column (tolerance {} + {} × |reference|):",
        tolerance.abs, tolerance.rel
    );
    for (name, v) in c.columns.iter().zip(&c.max_abs) {
        println!("  {name:<9} {v:.3e}");
    }
    println!("values beyond tolerance: {}", c.beyond_tolerance);
    println!(
        "region disagreements: {} ({} at near-ties, allowed)",
        c.region_disagreements.len(),
        c.near_ties()
    );
    for d in &c.region_disagreements {
        println!(
            "  window {}: reference {} compared {}{}",
            d.index,
            d.reference,
            d.other,
            if d.near_tie { " (near-tie)" } else { "" }
        );
    }
    if c.rejection_mismatches > 0 {
        println!(
            "windows rejected by one backend only: {}",
            c.rejection_mismatches
        );
    }
    Ok(if c.passed() {
        println!("verify: PASS");
        ExitCode::SUCCESS
    } else {
        println!("verify: FAIL");
        ExitCode::from(EXIT_MISMATCH)
    })
}

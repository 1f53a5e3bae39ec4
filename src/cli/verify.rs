use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use rlcnn::backend::{cpu::CpuBackend, BackendChoice};
use rlcnn::input::NpyWindows;
use rlcnn::verify::{compare, Tolerance, COLUMNS};
use rlcnn::{Localizer, ModelWeights};

use super::EXIT_MISMATCH;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long)]
    weights: PathBuf,
    /// Pre-segmented windows: NPY [N, 400, 6].
    #[arg(long)]
    input: PathBuf,
    #[arg(long)]
    adapter: Option<String>,
    #[arg(long, default_value_t = rlcnn::backend::gpu::DEFAULT_MAX_BATCH)]
    max_batch: u32,
    /// Storage of the GPU's dense weights: f16 and int8 show their accuracy cost here.
    #[arg(long, value_enum, default_value_t = super::PrecisionArg::F32)]
    precision: super::PrecisionArg,
    /// Absolute tolerance on probabilities.
    #[arg(long, default_value_t = Tolerance::default().abs)]
    abs_tol: f32,
    /// Relative tolerance on probabilities.
    #[arg(long, default_value_t = Tolerance::default().rel)]
    rel_tol: f32,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let weights = Arc::new(ModelWeights::load(&args.weights)?);
    let request = rlcnn::backend::gpu::AdapterRequest {
        name: args.adapter.clone(),
    };
    let gpu = Localizer::new(
        weights.clone(),
        rlcnn::backend::build(
            BackendChoice::Gpu,
            weights.clone(),
            &request,
            args.max_batch,
            args.precision.into(),
        )?,
    );
    let cpu = Localizer::new(weights.clone(), Box::new(CpuBackend::new(weights.clone())));
    let mut input = NpyWindows::open(&args.input)?;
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
    let c = compare(&reference, &other, tolerance);
    println!("reference: {}", cpu.backend().describe());
    println!("compared:  {}", gpu.backend().describe());
    println!("windows: {} ({} scored by both)", c.windows, c.compared);
    println!(
        "max abs difference per column (tolerance {} + {} × |cpu|):",
        tolerance.abs, tolerance.rel
    );
    for (name, v) in COLUMNS.iter().zip(c.max_abs) {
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
            "  window {}: cpu {} gpu {}{}",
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

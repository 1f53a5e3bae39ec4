//! `rlcnn bench --train`: one stage's training step timed beside the FMA
//! ceiling of the same threads and kernels.

use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::backend::cpu::kernels::Isa;
use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::InitOptions;
use rlcnn::research::train::bench::{bench_training_step, TrainBenchOptions};
use rlcnn::ModelWeights;

/// What `bench --train` was asked.
pub struct TrainArgs {
    pub architecture: Architecture,
    pub batch: usize,
    pub steps: usize,
    pub threads: Option<usize>,
    pub isa: Option<Isa>,
    pub json: Option<PathBuf>,
}

pub fn run(args: TrainArgs) -> rlcnn::Result<ExitCode> {
    let mut guard = PathGuard::default();
    let pending_json = match &args.json {
        Some(path) => {
            guard.output("--json", path)?;
            Some(PendingFile::create(path)?)
        }
        None => None,
    };
    let report = bench_training_step(&TrainBenchOptions {
        architecture: args.architecture,
        batch: args.batch,
        steps: args.steps,
        warmup_steps: 3,
        threads: args.threads,
        isa: args.isa,
    })?;
    // The ceiling of the same threads and instruction set, measured by the
    // inference backend's loops.
    let weights = ModelWeights::random(
        Architecture::Dcnn,
        InitOptions {
            seed: 1,
            randomize_statistics: false,
        },
    );
    let cpu = CpuBackend::with_options(
        &weights,
        CpuOptions {
            threads: args.threads,
            isa: args.isa,
            ..CpuOptions::default()
        },
    )?;
    let ceilings = cpu.ceilings(256 << 20);
    let share = report.effective_gflop_s / ceilings.fma_gflop_s;
    println!(
        "train {} {} stage: batch {}, {} threads, {} kernels, {} optimizer",
        report.architecture,
        report.stage,
        report.batch,
        report.threads,
        report.isa,
        report.optimizer
    );
    println!(
        "  {:.1} windows/s ({} steps in {:.2} s); {:.1} MFLOP/window, {:.1} GFLOP/s = {:.0}% of the FMA ceiling ({:.1} GFLOP/s); read {:.1} GB/s",
        report.train_windows_per_s,
        report.steps,
        report.seconds,
        report.flop_per_window / 1e6,
        report.effective_gflop_s,
        100.0 * share,
        ceilings.fma_gflop_s,
        ceilings.read_gb_s
    );
    for l in &report.layers {
        println!(
            "  {:<6} forward {:>8.2} ms ({:>7.1} windows/s, {:>6.1} GFLOP/s)  backward {:>8.2} ms ({:>7.1} windows/s, {:>6.1} GFLOP/s)",
            l.layer,
            1e3 * l.forward_s,
            l.forward_windows_per_s,
            l.forward_flop_per_window * l.forward_windows_per_s / 1e9,
            1e3 * l.backward_s,
            l.backward_windows_per_s,
            l.backward_flop_per_window * l.backward_windows_per_s / 1e9,
        );
    }
    println!("  optimizer {:.2} ms per step", 1e3 * report.optimizer_s);
    if let Some(pending) = pending_json {
        let mut json = serde_json::to_value(&report).expect("a report serializes");
        json["fma_ceiling_gflop_s"] = serde_json::json!(ceilings.fma_gflop_s);
        json["read_gb_s"] = serde_json::json!(ceilings.read_gb_s);
        json["share_of_fma_ceiling"] = serde_json::json!(share);
        let text = serde_json::to_string_pretty(&json).expect("JSON text");
        pending.write_all_and_commit((text + "\n").as_bytes())?;
    }
    Ok(ExitCode::SUCCESS)
}

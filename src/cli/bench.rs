use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
use rlcnn::backend::gpu::{GpuBackend, GpuContext};
use rlcnn::backend::{reference::ReferenceBackend, Backend};
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::InitOptions;
use rlcnn::diagnostics::bench::{latency, throughput};
use rlcnn::ModelWeights;

use rlcnn::core::files::{PathGuard, PendingFile};

use super::{ranges, BackendArg, CpuIsaArg, KernelVariantArg};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights to time; random (untrained) RL-CNN weights when absent.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// `auto` here means the GPU, software adapters included: bench measures what it is asked.
    #[arg(long, value_enum, default_value_t = BackendArg::Gpu)]
    backend: BackendArg,
    #[arg(long)]
    adapter: Option<String>,
    /// Use the adapter at this position in `rlcnn info`'s list (for machines
    /// with several GPUs of one name); with --adapter, both must agree.
    #[arg(long, value_name = "N")]
    adapter_index: Option<usize>,
    /// Timed batch-1 runs.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    runs: u32,
    /// Untimed batch-1 runs first.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(0..=1_000_000))]
    warmup: u32,
    /// Batch sizes for throughput (each 1 to 65 536).
    #[arg(long, value_delimiter = ',', default_value = "1,8,64,256,1024,4096", value_parser = ranges::batch_size_list(65_536))]
    batches: Vec<usize>,
    /// Seconds per batch size.
    #[arg(long, default_value_t = 5.0, value_parser = ranges::budget_s)]
    budget_s: f64,
    /// Storage of the dense weights on the GPU or the CPU backend.
    #[arg(long, value_enum, default_value_t = super::PrecisionArg::F32)]
    precision: super::PrecisionArg,
    /// Threads of the CPU backends: 0 or left out, every core; at most 4 per
    /// core (at least 8).
    #[arg(long, value_parser = ranges::threads)]
    threads: Option<u32>,
    /// Instruction set of the CPU backend's kernels.
    #[arg(long, value_enum, default_value_t = CpuIsaArg::Auto)]
    cpu_isa: CpuIsaArg,
    /// GPU kernels for the dense and convolution layers: `auto` times every
    /// variant the adapter runs once and keeps the fastest (cached per
    /// adapter, driver and model; the times are printed and in `--json`);
    /// or one variant by name, to compare them.
    #[arg(long, value_enum, default_value_t = KernelVariantArg::Auto)]
    kernels: KernelVariantArg,
    /// Buffers allocated for this many windows (larger batches go in chunks).
    #[arg(long, default_value_t = 4096, value_parser = clap::value_parser!(u32).range(1..=65_535))]
    max_batch: u32,
    /// Batch sizes for the per-kernel device-time breakdown (GPU only).
    #[arg(long, value_delimiter = ',', default_value = "1,256", value_parser = ranges::batch_size_list(65_536))]
    profile_batches: Vec<usize>,
    /// Seconds to wait for the GPU to finish one submission before stopping with an error.
    #[arg(long, default_value_t = rlcnn::backend::gpu::DEFAULT_WAIT_TIMEOUT.as_secs_f64(), value_parser = ranges::timeout_s)]
    gpu_timeout_s: f64,
    /// Write every figure as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Time one stage's training step (forward, backward, optimizer) on
    /// random windows instead of inference, on the CPU; with the FMA ceiling
    /// of the same threads and kernels.
    #[arg(long, conflicts_with_all = ["weights", "backend", "adapter", "adapter_index", "runs", "warmup", "batches", "budget_s", "precision", "kernels", "max_batch", "profile_batches"])]
    train: bool,
    /// With --train: the architecture whose root stage is timed.
    #[arg(long, value_enum, default_value_t = super::ArchitectureArg::RlCnn, requires = "train")]
    architecture: super::ArchitectureArg,
    /// With --train: windows per step.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(2..=4096), requires = "train")]
    batch: u32,
    /// With --train: steps timed (after 3 untimed).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..=100_000), requires = "train")]
    steps: u32,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    if args.train {
        return super::bench_train::run(super::bench_train::TrainArgs {
            architecture: args.architecture.into(),
            batch: args.batch as usize,
            steps: args.steps as usize,
            threads: args.threads.map(|t| t as usize),
            isa: args.cpu_isa.isa(),
            json: args.json,
        });
    }
    let mut guard = PathGuard::default();
    if let Some(w) = &args.weights {
        guard.input("--weights", w)?;
    }
    let pending_json = match &args.json {
        Some(path) => {
            guard.output("--json", path)?;
            Some(PendingFile::create(path)?)
        }
        None => None,
    };
    let weights = Arc::new(match &args.weights {
        Some(p) => ModelWeights::load(p)?,
        None => ModelWeights::random(
            Architecture::RlCnn,
            InitOptions {
                seed: 1,
                randomize_statistics: false,
            },
        ),
    });
    let mut report = serde_json::json!({
        "weights": args.weights.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "random (seed 1)".into()),
        "architecture": weights.model.architecture.as_str(),
        "host_threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
    });
    let mut gpu_backend: Option<Arc<GpuBackend>> = None;
    let backend: Arc<dyn Backend> = match args.backend {
        BackendArg::Cpu => {
            let cpu = CpuBackend::with_options(
                &weights,
                CpuOptions {
                    threads: args.threads.map(|t| t as usize),
                    precision: args.precision.into(),
                    isa: args.cpu_isa.isa(),
                },
            )?;
            println!(
                "cpu: {} kernels, {} threads, packed weights {:.1} MB",
                cpu.isa(),
                cpu.threads(),
                cpu.weight_bytes() as f64 / 1e6
            );
            let ceilings = cpu.ceilings(512 << 20);
            println!(
                "ceilings ({} threads): FMA loop {:.1} GFLOP/s, read {:.1} GB/s (summing {} MB)",
                ceilings.threads,
                ceilings.fma_gflop_s,
                ceilings.read_gb_s,
                ceilings.read_bytes >> 20
            );
            report["cpu"] = serde_json::json!({
                "isa": cpu.isa().as_str(), "threads": cpu.threads(),
                "precision": cpu.precision().as_str(), "weight_bytes": cpu.weight_bytes(),
                "ceilings": ceilings,
            });
            Arc::new(cpu)
        }
        BackendArg::Reference => Arc::new(match args.threads {
            Some(t) => ReferenceBackend::with_threads(weights.clone(), t as usize),
            None => ReferenceBackend::new(weights.clone()),
        }),
        BackendArg::Gpu | BackendArg::Auto => {
            let ctx = GpuContext::new(&rlcnn::backend::gpu::AdapterRequest {
                name: args.adapter.clone(),
                index: args.adapter_index,
                wait_timeout: Some(Duration::from_secs_f64(args.gpu_timeout_s)),
            })?;
            if ctx.adapter.software {
                eprintln!(
                    "warning: benchmarking {}, a software adapter (the CPU emulating a GPU)",
                    ctx.adapter
                );
            }
            let (gpu, pick) = match args.kernels.variant() {
                Some(kernels) => (
                    GpuBackend::with_kernel_variant(
                        ctx,
                        &weights,
                        args.max_batch,
                        args.precision.into(),
                        kernels,
                    )?,
                    None,
                ),
                None => {
                    let cache = rlcnn::backend::gpu::pick::cache_dir();
                    let (gpu, pick) = GpuBackend::with_measured_kernels_reporting(
                        ctx,
                        &weights,
                        args.max_batch,
                        args.precision.into(),
                        cache.as_deref(),
                        &mut |e| super::print_pick_event(&e),
                    )?;
                    (gpu, Some(pick))
                }
            };
            let a = &gpu.context().adapter;
            println!(
                "adapter: {} (backend {}, {}, driver {} {})",
                a.name, a.backend, a.device_type, a.driver, a.driver_info
            );
            let m = gpu.memory();
            println!(
                "device memory: model {:.1} MB; batch buffers {:.1} MB for {} windows ({:.2} MB per window)",
                m.model_bytes as f64 / 1e6,
                m.batch_bytes as f64 / 1e6,
                gpu.max_batch(),
                m.bytes_per_window as f64 / 1e6
            );
            report["adapter"] = serde_json::json!({
                "name": a.name, "backend": a.backend, "device_type": a.device_type,
                "driver": a.driver, "driver_info": a.driver_info, "software": a.software,
            });
            report["kernels"] = serde_json::json!(gpu.kernel_variant().as_str());
            if let Some(pick) = &pick {
                let source = match (&pick.cache_file, pick.from_cache) {
                    (Some(f), true) => format!("cached in {}", f.display()),
                    (Some(f), false) => format!("measured now, cached in {}", f.display()),
                    (None, _) => "measured now, no cache folder".into(),
                };
                let times: Vec<String> = pick
                    .timings
                    .iter()
                    .map(|t| {
                        format!(
                            "{} {:.3} ms at batch 1, {:.3} ms/window at batch {}",
                            t.variant,
                            t.batch_1_ms,
                            t.batch_ms / t.batch as f64,
                            t.batch
                        )
                    })
                    .collect();
                println!(
                    "kernel pick ({}): {} — {} ({source})",
                    pick.criterion,
                    pick.chosen,
                    times.join("; ")
                );
                report["kernel_pick"] = serde_json::json!({
                    "chosen": pick.chosen, "criterion": pick.criterion,
                    "timings": pick.timings, "from_cache": pick.from_cache,
                });
            }
            report["memory"] = serde_json::json!({
                "model_bytes": m.model_bytes, "batch_bytes": m.batch_bytes,
                "bytes_per_window": m.bytes_per_window, "max_batch": gpu.max_batch(),
            });
            let gpu = Arc::new(gpu);
            gpu_backend = Some(gpu.clone());
            gpu
        }
    };
    println!("backend: {}", backend.describe());
    let lat = latency(backend.as_ref(), args.warmup as usize, args.runs as usize)?;
    println!(
        "batch-1 latency, end to end ({} runs after {} warm-up): p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms",
        lat.runs, lat.warmup, lat.p50_ms, lat.p99_ms, lat.max_ms
    );
    let tput = throughput(
        backend.as_ref(),
        &args.batches,
        Duration::from_secs_f64(args.budget_s),
    )?;
    println!("throughput ({:.1} s budget per batch size):", args.budget_s);
    for t in &tput {
        match (t.windows_per_s, &t.skipped) {
            (Some(r), _) => println!(
                "  batch {:>5}: {:>10.1} windows/s  ({} batches in {:.2} s)",
                t.batch, r, t.batches, t.seconds
            ),
            (None, Some(why)) => println!("  batch {:>5}: skipped: {why}", t.batch),
            _ => {}
        }
    }
    if let Some(gpu) = &gpu_backend {
        // Device memory a batch of B takes, beside the model: B windows' share
        // of the batch buffers (chunks never exceed max_batch).
        let m = gpu.memory();
        let per_batch: serde_json::Map<String, serde_json::Value> = args
            .batches
            .iter()
            .map(|&b| {
                let windows = b.min(gpu.max_batch() as usize) as u64;
                (
                    b.to_string(),
                    serde_json::json!(m.model_bytes + windows * m.bytes_per_window),
                )
            })
            .collect();
        println!(
            "device memory, model + batch of B: {}",
            per_batch
                .iter()
                .map(|(b, v)| format!("B={b}: {:.1} MB", v.as_u64().unwrap_or(0) as f64 / 1e6))
                .collect::<Vec<_>>()
                .join(", ")
        );
        report["memory"]["model_plus_batch_bytes"] = serde_json::Value::Object(per_batch);
        gpu_details(gpu, &args, &tput, &lat, &mut report)?;
    }
    report["backend"] = serde_json::json!(backend.describe());
    report["latency_batch1"] = serde_json::to_value(&lat).expect("serializable");
    report["throughput"] = serde_json::to_value(&tput).expect("serializable");
    if let Some(pending) = pending_json {
        let text = serde_json::to_string_pretty(&report).expect("serializable");
        pending.write_all_and_commit((text + "\n").as_bytes())?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Per-kernel device times, the adapter's ceilings and the "floor" lines.
fn gpu_details(
    gpu: &GpuBackend,
    args: &Args,
    tput: &[rlcnn::diagnostics::bench::Throughput],
    lat: &rlcnn::diagnostics::bench::Latency,
    report: &mut serde_json::Value,
) -> rlcnn::Result<()> {
    // What every batch pays before any kernel: upload, one submission, the
    // wait and the read-back of one result row.
    let overhead =
        rlcnn::diagnostics::bench::time_calls(args.warmup as usize, args.runs as usize, || {
            gpu.round_trip()
        })?;
    println!(
        "fixed overhead per batch (a window up, no kernel, one result row back): p50 {:.3} ms, p99 {:.3} ms; batch 1 spends {:.1}% of its p50 there",
        overhead.p50_ms,
        overhead.p99_ms,
        100.0 * overhead.p50_ms / lat.p50_ms
    );
    report["fixed_overhead"] = serde_json::to_value(&overhead).expect("serializable");
    let ceilings = gpu.ceilings()?;
    println!(
        "ceilings ({} clock): vec4 copy {:.2} GB/s, FMA loop {:.2} GFLOP/s",
        ceilings.clock, ceilings.copy_gb_s, ceilings.fma_gflop_s
    );
    report["ceilings"] = serde_json::to_value(ceilings).expect("serializable");
    let mut profiles = serde_json::Map::new();
    for &batch in &args.profile_batches {
        let batch = batch.min(gpu.max_batch() as usize).max(1);
        let windows = rlcnn::diagnostics::bench::random_windows(batch, 3);
        gpu.profile(&windows[..1])?; // warm-up
        match gpu.profile(&windows)? {
            None => {
                println!("per-kernel device times: the adapter has no timestamp queries");
                break;
            }
            Some(times) => {
                println!("device time per kernel, batch {batch} (share of copy bandwidth and of FMA rate):");
                let total: f64 = times.iter().map(|t| t.ms).sum();
                for t in &times {
                    println!(
                        "  {:<22} {:>5} win {:>10.3} ms {:>9.2} GFLOP/s {:>6.1}% fma {:>8.2} GB/s weights {:>6.1}% copy {:>8} wg {:>9} inv",
                        t.label,
                        t.windows,
                        t.ms,
                        t.gflop_s,
                        100.0 * t.gflop_s / ceilings.fma_gflop_s,
                        t.weight_gb_s,
                        100.0 * t.weight_gb_s / ceilings.copy_gb_s,
                        t.workgroups.iter().map(|&g| g as u64).product::<u64>(),
                        t.invocations
                    );
                }
                println!("  {:<22} {:>5} win {:>10.3} ms", "total", batch, total);
                profiles.insert(
                    batch.to_string(),
                    serde_json::to_value(&times).expect("serializable"),
                );
            }
        }
    }
    report["kernel_profiles"] = serde_json::Value::Object(profiles);
    let cost = gpu.inference_cost();
    let best = tput
        .iter()
        .filter_map(|t| t.windows_per_s)
        .fold(0.0, f64::max);
    let batch1_s = lat.p50_ms / 1e3;
    let bw = cost.weight_bytes as f64 / batch1_s / 1e9;
    let rate = cost.flops_per_window as f64 * best / 1e9;
    println!(
        "floor: one inference ({}) = {:.1} MFLOP and {:.3} MB of weights",
        if gpu.architecture().is_two_stage() {
            "root + one leaf"
        } else {
            "one stage"
        },
        cost.flops_per_window as f64 / 1e6,
        cost.weight_bytes as f64 / 1e6
    );
    println!(
        "floor: batch 1 (p50) reads weights at {bw:.2} GB/s = {:.1}% of copy bandwidth; best throughput computes {rate:.2} GFLOP/s = {:.1}% of the FMA rate",
        100.0 * bw / ceilings.copy_gb_s,
        100.0 * rate / ceilings.fma_gflop_s
    );
    report["floor"] = serde_json::json!({
        "flops_per_inference": cost.flops_per_window,
        "weight_bytes_per_inference": cost.weight_bytes,
        "batch1_weight_gb_s": bw,
        "batch1_fraction_of_copy": bw / ceilings.copy_gb_s,
        "best_throughput_gflop_s": rate,
        "best_fraction_of_fma": rate / ceilings.fma_gflop_s,
    });
    Ok(())
}

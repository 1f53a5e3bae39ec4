use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use rlcnn::backend::gpu::{GpuBackend, GpuContext};
use rlcnn::backend::{cpu::CpuBackend, Backend};
use rlcnn::bench::{latency, throughput};
use rlcnn::model::Architecture;
use rlcnn::weights::InitOptions;
use rlcnn::{Error, ModelWeights};

use super::BackendArg;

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
    /// Timed batch-1 runs.
    #[arg(long, default_value_t = 100)]
    runs: usize,
    /// Untimed batch-1 runs first.
    #[arg(long, default_value_t = 10)]
    warmup: usize,
    /// Batch sizes for throughput.
    #[arg(long, value_delimiter = ',', default_value = "1,8,64,256,1024,4096")]
    batches: Vec<usize>,
    /// Seconds per batch size.
    #[arg(long, default_value_t = 5.0)]
    budget_s: f64,
    /// Buffers allocated for this many windows (larger batches go in chunks).
    #[arg(long, default_value_t = 4096)]
    max_batch: u32,
    /// Write every figure as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    if !args.budget_s.is_finite() || args.budget_s <= 0.0 || args.batches.contains(&0) {
        return Err(Error::InvalidArgument(
            "--budget-s must be positive and --batches must be ≥ 1".into(),
        ));
    }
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
    let backend: Box<dyn Backend> = match args.backend {
        BackendArg::Cpu => Box::new(CpuBackend::new(weights.clone())),
        BackendArg::Gpu | BackendArg::Auto => {
            let ctx = GpuContext::new(&rlcnn::backend::gpu::AdapterRequest {
                name: args.adapter.clone(),
            })?;
            let gpu = GpuBackend::new(ctx, &weights, args.max_batch)?;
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
            report["memory"] = serde_json::json!({
                "model_bytes": m.model_bytes, "batch_bytes": m.batch_bytes,
                "bytes_per_window": m.bytes_per_window, "max_batch": gpu.max_batch(),
            });
            Box::new(gpu)
        }
    };
    println!("backend: {}", backend.describe());
    let lat = latency(backend.as_ref(), args.warmup, args.runs)?;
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
    report["backend"] = serde_json::json!(backend.describe());
    report["latency_batch1"] = serde_json::to_value(&lat).expect("serializable");
    report["throughput"] = serde_json::to_value(&tput).expect("serializable");
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report).expect("serializable");
        std::fs::write(path, text + "\n").map_err(|e| Error::Io {
            path: path.clone(),
            source: e,
        })?;
    }
    Ok(ExitCode::SUCCESS)
}

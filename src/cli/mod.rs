//! Subcommands of `rlcnn`, one file each, thin over the library: they parse
//! arguments, call it, print and map errors to the documented exit codes.

mod bench;
mod bench_train;
mod dataset;
mod eval;
mod export_onnx;
mod import;
mod info;
mod init_weights;
mod inputs;
mod merge;
mod monitor;
mod own_outputs;
pub mod process;
mod ranges;
mod recording_args;
mod report;
mod score;
mod segment;
mod synth;
mod train;
mod verify;

use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

// Exit codes, one meaning each (the table in docs/src/output.md):
/// An error: nothing was written (bad weights, arguments or output path,
/// every input unreadable, or a failure that stopped the run: the GPU lost,
/// the output unwritable).
pub const EXIT_FAILURE: u8 = 1;
// 2 is clap's: a command-line usage error, before any work.
/// The run completed and every input was read, but some windows were
/// rejected or some collisions got no window (each has a row with its reason).
pub const EXIT_REJECTED: u8 = 3;
/// The run completed, but some inputs could not be read (or failed part-way);
/// they are listed on standard error and in the summary, and the other
/// inputs' rows are written.
pub const EXIT_INPUTS_FAILED: u8 = 4;
/// `verify` found differences beyond tolerance.
pub const EXIT_MISMATCH: u8 = 5;

#[derive(Parser, Debug)]
#[command(
    name = "rlcnn",
    version,
    about = "Find collisions in IMU recordings and localize each on the charging port with RL-CNN, on the CPU or any GPU (wgpu)"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Show a weights file's model (each stage's layers, output shapes, parameters) and metadata, and the compute adapters found.
    Info(info::Args),
    /// Localize the collisions in recordings (CSV, NPY, MCAP, Parquet): one row per collision (per window for NPY windows), as CSV, JSON Lines or NPY.
    Score(score::Args),
    /// Merge the parts of a sharded `score` run (`--shard K/N`) into the file one run writes, byte for byte.
    Merge(merge::Args),
    /// Write a model with random (He-normal) weights, marked `untrained`: for trying commands and timing, not for answers.
    InitWeights(init_weights::Args),
    /// Make an rlcnn weights file from a model trained elsewhere: a PyTorch state_dict (safetensors), ONNX graphs or a Keras dump (tools/keras_weights.py).
    Import(import::Args),
    /// Write the model's stages as ONNX graphs (opset 17), for ONNX Runtime or TensorRT.
    ExportOnnx(export_onnx::Args),
    /// Check a backend (the GPU by default, or the native CPU one) against the f64 reference on the same windows: every difference beyond tolerance, exit 5 if any.
    Verify(verify::Args),
    /// Time a backend on this machine: batch-1 latency and windows/s per batch size; on the GPU also its memory and each kernel's time.
    Bench(bench::Args),
    /// Find the collisions in continuous recordings and write their windows (NPY [N, 400, 6]) and an index of them (CSV).
    Segment(segment::Args),
    /// Generate the synthetic collision data set: recordings, their windows and labels, and the five zero-shot cases.
    Synth(synth::Args),
    /// Build a data set from a lab's recordings, a labels table and a port layout (`rlcnn dataset build`).
    Dataset(dataset::Args),
    /// Train RL-CNN or one of its six baselines on a case of a data set into a weights file.
    Train(train::Args),
    /// Evaluate weights on a case's zero-shot (or other) windows through the engine: accuracy, F-scores, confusion matrices.
    Eval(eval::Args),
    /// Replay recordings through the real-time collision monitor: a line per collision as it is decided, then decision-latency and push-cost percentiles.
    Monitor(monitor::Args),
    /// Gather `eval --json` files of several models and cases into the paper's Tables 5–7 (Markdown).
    Report(report::Args),
}

/// Which backend runs the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendArg {
    /// A hardware GPU when one exists (or `--adapter` names one), else the native CPU backend.
    Auto,
    /// wgpu on the chosen adapter (honours WGPU_BACKEND, WGPU_ADAPTER_NAME, WGPU_POWER_PREF).
    Gpu,
    /// The native CPU backend (SIMD kernels, f32 arithmetic, all cores).
    Cpu,
    /// The f64 reference (the oracle: plain loops, slow).
    Reference,
}

impl BackendArg {
    pub fn choice(self) -> rlcnn::backend::BackendChoice {
        use rlcnn::backend::BackendChoice;
        match self {
            BackendArg::Auto => BackendChoice::Auto,
            BackendArg::Gpu => BackendChoice::Gpu,
            BackendArg::Cpu => BackendChoice::Cpu,
            BackendArg::Reference => BackendChoice::Reference,
        }
    }
}

/// The CPU backend's instruction set.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CpuIsaArg {
    /// The best this CPU has (or what RLCNN_CPU_ISA names).
    Auto,
    Avx512,
    Avx2,
    Neon,
    /// Plain Rust, no SIMD target features: the scalar path.
    Portable,
}

impl CpuIsaArg {
    pub fn isa(self) -> Option<rlcnn::backend::cpu::kernels::Isa> {
        use rlcnn::backend::cpu::kernels::Isa;
        match self {
            CpuIsaArg::Auto => None,
            CpuIsaArg::Avx512 => Some(Isa::Avx512),
            CpuIsaArg::Avx2 => Some(Isa::Avx2),
            CpuIsaArg::Neon => Some(Isa::Neon),
            CpuIsaArg::Portable => Some(Isa::Portable),
        }
    }
}

/// Options choosing and sizing the compute backend.
#[derive(clap::Args, Debug, Clone)]
pub struct BackendOptions {
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    pub backend: BackendArg,
    /// Use the adapter whose name contains this (case-insensitive); overrides WGPU_ADAPTER_NAME.
    #[arg(long)]
    pub adapter: Option<String>,
    /// Use the adapter at this position in `rlcnn info`'s list (for machines
    /// with several GPUs of one name); with --adapter, both must agree.
    #[arg(long, value_name = "N")]
    pub adapter_index: Option<usize>,
    /// Windows per GPU submission; buffers are allocated for this many (lowered
    /// to what the adapter's limits allow).
    #[arg(long, default_value_t = rlcnn::backend::gpu::DEFAULT_MAX_BATCH, value_parser = clap::value_parser!(u32).range(1..=65_535))]
    pub max_batch: u32,
    /// Storage of the dense weights on the GPU or the CPU backend (f32 accumulation in every case).
    #[arg(long, value_enum, default_value_t = PrecisionArg::F32)]
    pub precision: PrecisionArg,
    /// Seconds to wait for the GPU to finish one batch before the run stops
    /// with an error (a hung or lost device never blocks forever).
    #[arg(long, default_value_t = rlcnn::backend::gpu::DEFAULT_WAIT_TIMEOUT.as_secs_f64(), value_parser = ranges::timeout_s)]
    pub gpu_timeout_s: f64,
    /// Threads of the CPU backends: 0 or left out, every core; at most 4 per
    /// core (at least 8).
    #[arg(long, value_parser = ranges::threads)]
    pub threads: Option<u32>,
    /// Instruction set of the CPU backend's kernels.
    #[arg(long, value_enum, default_value_t = CpuIsaArg::Auto)]
    pub cpu_isa: CpuIsaArg,
    /// GPU kernels for the dense and convolution layers: `auto` times every
    /// variant the adapter runs on this model once and keeps the fastest,
    /// cached per adapter and driver in the user's cache folder
    /// (`$RLCNN_CACHE_DIR`, else `~/.cache/rlcnn`); or one variant by name.
    #[arg(long, value_enum, default_value_t = KernelVariantArg::Auto)]
    pub kernels: KernelVariantArg,
}

/// The sensor's full scale, for `score` and `monitor`.
#[derive(clap::Args, Debug, Clone)]
pub struct FullScaleArgs {
    /// Accelerometer full scale (recorded units, e.g. 156.9 for ±16 g in m/s²):
    /// windows reaching it are rejected as clipped (and `monitor` reports such samples).
    #[arg(long, value_parser = ranges::full_scale)]
    pub accel_full_scale: Option<f32>,
    /// Gyroscope full scale (recorded units): windows reaching it are rejected
    /// as clipped (and `monitor` reports such samples).
    #[arg(long, value_parser = ranges::full_scale)]
    pub gyro_full_scale: Option<f32>,
}

impl FullScaleArgs {
    /// `localizer` checking windows against the full scale given, if any
    /// (an axis group not given is not checked).
    pub fn apply(&self, localizer: rlcnn::Localizer) -> rlcnn::Localizer {
        if self.accel_full_scale.is_none() && self.gyro_full_scale.is_none() {
            return localizer;
        }
        let a = self.accel_full_scale.unwrap_or(f32::INFINITY);
        let g = self.gyro_full_scale.unwrap_or(f32::INFINITY);
        localizer.with_full_scale([a, a, a, g, g, g])
    }
}

/// Which GPU kernel variant runs the dense and convolution layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum KernelVariantArg {
    /// Measured once per adapter, driver and model, then cached.
    Auto,
    /// Portable: 4 rows × 8 windows dense tiles, 16 channels × 4 positions per conv invocation.
    Tiled,
    /// For 8-lane subgroups (lavapipe): loads shared by subgroupBroadcast.
    Subgroup8,
    /// For large GPUs: split-K GEMV and split convs at batches ≤ 4, workgroup-tiled GEMMs from 32.
    Wide,
    /// `wide` with the GEMV reduced by subgroupAdd (needs SUBGROUP, any width).
    WideSubgroup,
}

impl KernelVariantArg {
    pub fn variant(self) -> Option<rlcnn::backend::gpu::params::KernelVariant> {
        use rlcnn::backend::gpu::params::KernelVariant;
        match self {
            KernelVariantArg::Auto => None,
            KernelVariantArg::Tiled => Some(KernelVariant::Tiled),
            KernelVariantArg::Subgroup8 => Some(KernelVariant::Subgroup8),
            KernelVariantArg::Wide => Some(KernelVariant::Wide),
            KernelVariantArg::WideSubgroup => Some(KernelVariant::WideSubgroup),
        }
    }
}

/// How the GPU stores dense weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PrecisionArg {
    /// f32 everywhere.
    F32,
    /// Every dense layer in f16.
    F16,
    /// fc1 as int8 with a scale per output row; other layers f32.
    Int8,
}

impl From<PrecisionArg> for rlcnn::backend::Precision {
    fn from(p: PrecisionArg) -> Self {
        use rlcnn::backend::Precision;
        match p {
            PrecisionArg::F32 => Precision::F32,
            PrecisionArg::F16 => Precision::F16,
            PrecisionArg::Int8 => Precision::Int8,
        }
    }
}

impl BackendOptions {
    /// A localizer builder on `weights` with every option given.
    pub fn builder(&self, weights: std::sync::Arc<rlcnn::ModelWeights>) -> rlcnn::LocalizerBuilder {
        let mut builder = rlcnn::Localizer::builder(weights)
            .backend(self.backend.choice())
            .gpu_timeout(std::time::Duration::from_secs_f64(self.gpu_timeout_s))
            .max_batch(self.max_batch)
            .precision(self.precision.into());
        if let Some(name) = &self.adapter {
            builder = builder.adapter_name(name);
        }
        if let Some(index) = self.adapter_index {
            builder = builder.adapter_index(index);
        }
        if let Some(variant) = self.kernels.variant() {
            builder = builder.kernels(variant);
        }
        if let Some(threads) = self.threads {
            builder = builder.threads(threads as usize);
        }
        if let Some(isa) = self.cpu_isa.isa() {
            builder = builder.cpu_isa(isa);
        }
        builder
    }

    /// The localizer on `weights`, on the chosen backend.
    pub fn localizer(
        &self,
        weights: std::sync::Arc<rlcnn::ModelWeights>,
    ) -> rlcnn::Result<rlcnn::Localizer> {
        Ok(self.localizer_with_pick(weights)?.0)
    }

    /// [`BackendOptions::localizer`], also returning the kernel pick (with
    /// the seconds it took) when the GPU backend measured or read one.
    pub fn localizer_with_pick(
        &self,
        weights: std::sync::Arc<rlcnn::ModelWeights>,
    ) -> rlcnn::Result<(rlcnn::Localizer, Option<rlcnn::backend::gpu::VariantPick>)> {
        build_reporting(self.builder(weights))
    }
}

/// Builds a localizer, printing on stderr what the library reports on the
/// way; also returns the kernel pick when the GPU backend measured or read one.
pub fn build_reporting(
    builder: rlcnn::LocalizerBuilder,
) -> rlcnn::Result<(rlcnn::Localizer, Option<rlcnn::backend::gpu::VariantPick>)> {
    use rlcnn::backend::BuildEvent;
    let mut chosen = None;
    let localizer = builder.build_reporting(&mut |event| match event {
        BuildEvent::SoftwareAdapter { adapter, named } => eprintln!(
            "warning: running on {adapter}, a software adapter (the CPU emulating a GPU), \
             far slower than `--backend cpu`{}",
            if named {
                ""
            } else {
                "; it is the only adapter found (no GPU driver: for Vulkan, check \
                 `vulkaninfo` or VK_ICD_FILENAMES)"
            }
        ),
        BuildEvent::KernelPick(e) => print_pick_event(&e),
        BuildEvent::KernelsChosen(pick) => {
            print_pick_done(&pick);
            chosen = Some(pick);
        }
    })?;
    Ok((localizer, chosen))
}

/// Prints what the kernel pick reports: that it is measuring, how long it
/// may take and where it caches; cache problems as warnings.
pub fn print_pick_event(event: &rlcnn::backend::gpu::pick::PickEvent) {
    use rlcnn::backend::gpu::pick::PickEvent;
    match event {
        PickEvent::Measuring {
            adapter,
            software,
            variants,
            probe_batch,
            time_budget,
            cache_file,
        } => {
            let cached = match cache_file {
                Some(f) => format!("the choice is cached in {}", f.display()),
                None => "with no cache folder it is measured on every run".into(),
            };
            eprintln!(
                "note: choosing GPU kernels: timing {} variant(s) ({}) on {adapter}, batches of 1 \
                 and {probe_batch}; {} (variants left after {} s are skipped); {cached}; \
                 `--kernels NAME` skips this",
                variants.len(),
                variants.join(", "),
                if *software {
                    "a software adapter takes up to about half a minute"
                } else {
                    "a few seconds on a GPU"
                },
                time_budget.as_secs()
            );
        }
        PickEvent::CacheWarning(w) => eprintln!("warning: {w}"),
    }
}

/// Says which kernels a measured pick chose, and in how long.
pub fn print_pick_done(pick: &rlcnn::backend::gpu::VariantPick) {
    if !pick.from_cache {
        eprintln!(
            "note: GPU kernels {} chosen ({}) in {:.1} s",
            pick.chosen, pick.criterion, pick.seconds
        );
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    Csv,
    Jsonl,
    /// Probabilities only, NPY [N, 6] float32 (see docs/src/output.md).
    Npy,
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
    Lstm,
    BiLstm,
    Gru,
    BiGru,
}

impl From<ArchitectureArg> for rlcnn::core::model::Architecture {
    fn from(a: ArchitectureArg) -> Self {
        match a {
            ArchitectureArg::RlCnn => rlcnn::core::model::Architecture::RlCnn,
            ArchitectureArg::Dcnn => rlcnn::core::model::Architecture::Dcnn,
            ArchitectureArg::BnDcnn => rlcnn::core::model::Architecture::BnDcnn,
            ArchitectureArg::Lstm => rlcnn::core::model::Architecture::Lstm,
            ArchitectureArg::BiLstm => rlcnn::core::model::Architecture::BiLstm,
            ArchitectureArg::Gru => rlcnn::core::model::Architecture::Gru,
            ArchitectureArg::BiGru => rlcnn::core::model::Architecture::BiGru,
        }
    }
}

pub fn run(cli: Cli) -> rlcnn::Result<ExitCode> {
    match cli.command {
        Command::Info(a) => info::run(a),
        Command::Score(a) => score::run(a),
        Command::Merge(a) => merge::run(a),
        Command::InitWeights(a) => init_weights::run(a),
        Command::Import(a) => import::run(a),
        Command::ExportOnnx(a) => export_onnx::run(a),
        Command::Verify(a) => verify::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Segment(a) => segment::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Dataset(a) => dataset::run(a),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Report(a) => report::run(a),
        Command::Monitor(a) => monitor::run(a),
    }
}

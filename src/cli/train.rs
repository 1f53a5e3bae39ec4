use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::research::protocol::{self, HoldOut};

use super::{ArchitectureArg, DtypeArg};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PresetArg {
    /// AdamW, 12 epochs; 1e-4, batch 64 for the CNNs; 1e-2, batch 16 for the
    /// recurrent baselines: converges on the synthetic data in CPU time.
    Default,
    /// The paper's Table 4 (Adam; 1e-6 for RL-CNN, 1e-5 for the baselines; batch 64).
    Paper,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum InputScalingArg {
    /// Per-axis min-max to [0, 1] (the paper's; the CNNs' default).
    Minmax,
    /// Per-axis zero mean, unit variance (the recurrent baselines' default).
    Standard,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Data set folder (written by `rlcnn synth` or `rlcnn dataset build`).
    #[arg(long)]
    data: PathBuf,
    /// Zero-shot case of the synthetic set (1–5): short for `--hold-out case:N`.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=5), conflicts_with = "hold_out")]
    case: Option<u8>,
    /// What is never trained or validated on (the test set): `case:N` (the
    /// data set's preset N), `points:R1.2,R5.3`, `one-per-region:SEED` (one
    /// random point of every region) or `configurations:A,B` (every window
    /// recorded in those joint configurations). Default: `case:1`.
    #[arg(long, value_parser = hold_out_arg)]
    hold_out: Option<HoldOut>,
    /// Repeat of the hold-out (1 to 100): each repeat validates on another
    /// split of the other windows and trains from seed `--seed` + repeat −
    /// 1, so the paper's five cross-validations are `--repeat 1`…`5`.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
    repeat: u32,
    #[arg(long, value_enum, default_value_t = ArchitectureArg::RlCnn)]
    architecture: ArchitectureArg,
    #[arg(long, value_enum, default_value_t = PresetArg::Default)]
    preset: PresetArg,
    /// Overrides the preset's epoch count (1 to 10 000).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    epochs: Option<u32>,
    /// Overrides the preset's learning rate.
    #[arg(long, value_parser = super::ranges::learning_rate)]
    learning_rate: Option<f64>,
    /// Overrides the preset's windows per step (2 to 4 096: batch norm needs
    /// two windows; the convolution buffers take about 1.2 MB a window).
    #[arg(long, value_parser = clap::value_parser!(u32).range(2..=4096))]
    batch_size: Option<u32>,
    /// Overrides how the training windows are scaled (fitted on them and
    /// recorded in the weights).
    #[arg(long, value_enum)]
    input_scaling: Option<InputScalingArg>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// LSTM and BiLSTM only: start the forget gates at this bias (Keras uses
    /// 1) instead of PyTorch's uniform draw.
    #[arg(long, value_parser = super::ranges::forget_bias)]
    lstm_forget_bias: Option<f32>,
    /// Use at most this many training windows (a quick run; evenly spaced).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    max_train_windows: Option<u64>,
    /// Weights file out (safetensors).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    dtype: DtypeArg,
    /// Also write an f16 copy of the weights here (the shipped format).
    #[arg(long)]
    f16_copy: Option<PathBuf>,
    /// The optimizer (the preset's when left out: AdamW for `default`,
    /// Adam for `paper`).
    #[arg(long, value_enum)]
    optimizer: Option<OptimizerArg>,
    /// Overrides the preset's weight decay (Adam's L2 penalty, AdamW's decoupled decay).
    #[arg(long, value_parser = super::ranges::weight_decay)]
    weight_decay: Option<f64>,
    /// Training threads: 0 or left out, every core; the result does not depend on it.
    #[arg(long, value_parser = super::ranges::threads)]
    threads: Option<u32>,
    /// Instruction set of the training kernels.
    #[arg(long, value_enum, default_value_t = super::CpuIsaArg::Auto)]
    cpu_isa: super::CpuIsaArg,
    /// No progress bar.
    #[arg(short, long)]
    quiet: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OptimizerArg {
    /// Adam, the weight decay added to the gradient (the paper's).
    Adam,
    /// Adam with decoupled weight decay.
    Adamw,
}

/// `--hold-out`'s parser.
fn hold_out_arg(text: &str) -> Result<HoldOut, String> {
    HoldOut::parse(text)
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    use rlcnn::core::weights::{Provenance, StorageDtype};
    use rlcnn::research::train::{train, TrainConfig};
    use std::sync::Arc;

    let mut guard = rlcnn::core::files::PathGuard::default();
    for name in ["dataset.json", "windows.npy", "labels.csv"] {
        let file = args.data.join(name);
        if file.exists() {
            guard.input("--data", &file)?;
        }
    }
    guard.output("--out", &args.out)?;
    if let Some(copy) = &args.f16_copy {
        guard.output("--f16-copy", copy)?;
    }
    let hold_out = match (&args.hold_out, args.case) {
        (Some(h), _) => h.clone(),
        (None, c) => HoldOut::Case(c.map_or(1, usize::from)),
    };
    let set = rlcnn::research::dataset::read(&args.data)?;
    let layout = protocol::dataset_layout(&set);
    let split = protocol::split_set(&set, &hold_out, args.repeat as usize)?;
    let seed = args.seed.wrapping_add(u64::from(args.repeat) - 1);
    let pick = |indices: &[usize]| -> Vec<&rlcnn::research::dataset::Example> {
        indices.iter().map(|&i| &set.examples[i]).collect()
    };
    let mut train_set = pick(&split.train);
    if let Some(max) = args.max_train_windows {
        let step = train_set.len().div_ceil(max as usize).max(1);
        train_set = train_set.into_iter().step_by(step).collect();
    }
    let validation = pick(&split.validation);
    let architecture = args.architecture.into();
    let mut config = match args.preset {
        PresetArg::Default => TrainConfig::new(architecture),
        PresetArg::Paper => TrainConfig::paper(architecture),
    };
    config.seed = seed;
    config.layout = layout.clone();
    if let Some(bias) = args.lstm_forget_bias {
        if !matches!(
            architecture.recurrent(),
            Some((rlcnn::core::model::RecurrentCell::Lstm, _))
        ) {
            return Err(rlcnn::Error::InvalidArgument(format!(
                "--lstm-forget-bias applies to lstm and bi-lstm, not {}",
                architecture.as_str()
            )));
        }
        config.lstm_forget_bias = Some(bias);
    }
    if let Some(e) = args.epochs {
        config.epochs = e as usize;
    }
    if let Some(lr) = args.learning_rate {
        config.learning_rate = lr;
    }
    if let Some(b) = args.batch_size {
        config.batch_size = b as usize;
    }
    if let Some(o) = args.optimizer {
        config.optimizer = match o {
            OptimizerArg::Adam => rlcnn::research::train::optimizer::OptimizerKind::Adam,
            OptimizerArg::Adamw => rlcnn::research::train::optimizer::OptimizerKind::AdamW,
        };
    }
    if let Some(d) = args.weight_decay {
        config.weight_decay = d;
    }
    config.threads = args.threads.map(|t| t as usize);
    config.isa = args.cpu_isa.isa();
    if let Some(scaling) = args.input_scaling {
        config.input_scaling = match scaling {
            InputScalingArg::Minmax => rlcnn::research::train::InputScaling::MinMax,
            InputScalingArg::Standard => rlcnn::research::train::InputScaling::Standard,
        };
    }
    let stages = rlcnn::core::model::Model::for_shape(architecture, &layout.shape())
        .map_err(|e| {
            rlcnn::Error::InvalidArgument(format!(
                "--architecture {}: {e} (layout {:?} of {})",
                architecture.as_str(),
                layout.name,
                args.data.display()
            ))
        })?
        .stages()
        .count();
    let progress = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        let bar = indicatif::ProgressBar::new((stages * config.epochs) as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} stage-epochs  {msg}  {elapsed} ETA {eta}",
            )
            .expect("valid template"),
        );
        bar
    };
    let started = std::time::Instant::now();
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let provenance = Provenance {
        untrained: false,
        dataset: Some(args.data.display().to_string()),
        case: hold_out.case().map(|c| c as u32),
        epochs: None,
        val_accuracy: None,
        seed: Some(seed),
        command: Some(command),
    };
    let trained = train(&config, &train_set, &validation, provenance, &mut |r| {
        progress.inc(1);
        progress.set_message(format!(
            "{} epoch {}/{}: loss {:.4}, validation {:.2}%",
            r.stage,
            r.epoch,
            r.epochs,
            r.train_loss,
            100.0 * r.validation_accuracy
        ));
        let line = format!(
            "{} epoch {:>2}/{}: train loss {:.4}, validation accuracy {:.2}%{}",
            r.stage,
            r.epoch,
            r.epochs,
            r.train_loss,
            100.0 * r.validation_accuracy,
            if r.best { " (kept)" } else { "" }
        );
        progress.suspend(|| eprintln!("{line}"));
    })?;
    progress.finish_and_clear();
    let seconds = started.elapsed().as_secs_f64();
    // The whole model's validation accuracy, through the engine that ships.
    let mut weights = trained.weights;
    let localizer = rlcnn::Localizer::reference(Arc::new(weights.clone()));
    let windows: Vec<rlcnn::Window> = validation.iter().map(|e| e.window.clone()).collect();
    let answers = localizer.localize(windows)?;
    let correct = answers
        .iter()
        .zip(&validation)
        .filter(|(a, e)| matches!(a, Ok(l) if l.region == e.region))
        .count();
    let val_accuracy = correct as f64 / validation.len().max(1) as f64;
    weights.metadata.provenance.val_accuracy = Some(val_accuracy);
    weights
        .metadata
        .extra
        .insert("train_seconds".into(), format!("{seconds:.1}"));
    weights
        .metadata
        .extra
        .insert(protocol::REPEAT_KEY.into(), args.repeat.to_string());
    weights
        .metadata
        .extra
        .insert(protocol::HOLD_OUT_KEY.into(), hold_out.describe());
    let dtype = match args.dtype {
        DtypeArg::F32 => StorageDtype::F32,
        DtypeArg::F16 => StorageDtype::F16,
    };
    weights.save(&args.out, dtype)?;
    if let Some(copy) = &args.f16_copy {
        weights.save(copy, StorageDtype::F16)?;
    }
    eprintln!(
        "trained {} holding out {} (repeat {}; {} training, {} validation, {} held-out windows{}) in {seconds:.1} s; validation accuracy {:.2}% ({} regions, through the reference engine); wrote {}",
        weights.model.architecture,
        hold_out.describe(),
        args.repeat,
        train_set.len(),
        validation.len(),
        split.test.len(),
        if split.excluded.is_empty() {
            String::new()
        } else {
            format!(
                ", {} more set aside for sharing a recording with them",
                split.excluded.len()
            )
        },
        100.0 * val_accuracy,
        layout.region_count(),
        args.out.display()
    );
    // The points a lab scores as zero-shot after training: by name.
    let points = layout.points();
    let held_out: Vec<&str> = split
        .held_out_points
        .iter()
        .map(|&p| points[p].spec.name.as_str())
        .collect();
    if !held_out.is_empty() {
        eprintln!("held-out points: {}", held_out.join(", "));
    }
    Ok(ExitCode::SUCCESS)
}

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::pipeline::input::Layout;
use rlcnn::pipeline::output::{self, OutputColumns, OutputFormat, Provenance, RowSink};
use rlcnn::pipeline::scorer::{BatchScorer, FileOutcome, ScoreOptions};
use rlcnn::{Error, Localizer, ModelWeights, Scored};

use super::inputs::{self, Inputs};
use super::recording_args::{DetectorArgs, RecordingArgs};
use super::{BackendOptions, FormatArg, FullScaleArgs, EXIT_INPUTS_FAILED, EXIT_REJECTED};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights file (safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// Inputs, one or more (files or folders): pre-segmented windows (NPY
    /// [N, 400, 6], f32/f64) or continuous recordings (CSV, NPY [T, 6],
    /// MCAP or a rosbag2 folder, Parquet, Arrow IPC), which are segmented
    /// first. A folder means its recordings and window files (any case),
    /// hidden files and the run's own outputs left out.
    #[arg(long, num_args = 1.., required = true)]
    input: Vec<PathBuf>,
    #[command(flatten)]
    full_scale: FullScaleArgs,
    /// Axis order of pre-segmented NPY windows.
    #[arg(long, value_enum, default_value_t = LayoutArg::SamplesFirst)]
    layout: LayoutArg,
    #[command(flatten)]
    recording: RecordingArgs,
    #[command(flatten)]
    detector: DetectorArgs,
    /// Score only shard K of N of the inputs (K/N, 1-based), split by bytes
    /// with cuts inside files, for N machines given the same inputs; with
    /// --output, a manifest is written beside the part for `rlcnn merge`.
    #[arg(long, value_parser = parse_shard)]
    shard: Option<rlcnn::pipeline::shard::Shard>,
    /// Output file; standard output when absent or `-`. Written to a hidden
    /// temporary file beside it and renamed when complete; a device or FIFO
    /// (`/dev/null`) is written into directly.
    #[arg(long, value_parser = super::process::output_path)]
    output: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = FormatArg::Csv)]
    format: FormatArg,
    #[command(flatten)]
    backend: BackendOptions,
    /// Windows read and passed to the backend at a time.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    batch_size: u32,
    /// No progress bar and no summary on standard error (failed inputs and
    /// notes on inputs are still reported).
    #[arg(short, long)]
    quiet: bool,
    /// Write the run's summary as JSON (`-`: standard output).
    #[arg(long, value_parser = super::process::output_path)]
    summary_json: Option<PathBuf>,
}

/// `--shard K/N`: a bad value is a usage error (exit 2) before any work.
fn parse_shard(s: &str) -> Result<rlcnn::pipeline::shard::Shard, String> {
    rlcnn::pipeline::shard::Shard::parse(s).map_err(|e| e.to_string())
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LayoutArg {
    /// [N, 400, 6]
    SamplesFirst,
    /// [N, 6, 400]
    ChannelsFirst,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    // Every path is checked before any work: no output may name an input,
    // the weights or another output.
    let mut guard = PathGuard::default();
    guard.input("--weights", &args.weights)?;
    if let Some(out) = &args.output {
        guard.output("--output", out)?;
        // A part written into a device or FIFO is not kept for `merge`, so
        // it has no manifest.
        if args.shard.is_some() && !rlcnn::core::files::is_written_in_place(out) {
            guard.output(
                "--output (its shard manifest)",
                &rlcnn::pipeline::merge::manifest_path(out),
            )?;
        }
    }
    if let Some(summary) = &args.summary_json {
        guard.output("--summary-json", summary)?;
    }
    let Inputs { files, notes } = inputs::expand(&args.input, &mut guard)?;
    if files.is_empty() {
        return Err(Error::InvalidArgument(
            "no input files (a folder holds no .csv or .npy)".into(),
        ));
    }
    // A shard may own no window: it then writes an empty (header-only) result.
    let shard = args.shard;
    let detector = args.detector.params()?;
    // Created now, so an unwritable folder fails before the model loads.
    let pending_output = args
        .output
        .as_deref()
        .map(PendingFile::create)
        .transpose()?;
    let pending_summary = args
        .summary_json
        .as_deref()
        .map(PendingFile::create)
        .transpose()?;

    let weights = Arc::new(ModelWeights::load(&args.weights)?);
    let options = args.recording.options(weights.metadata.sample_rate_hz)?;
    let (localizer, kernel_pick) = args.backend.localizer_with_pick(weights)?;
    let localizer = args.full_scale.apply(localizer);

    let out_name = args.output.clone().unwrap_or_else(|| "<stdout>".into());
    let io_err = |e| Error::Io {
        path: out_name.clone(),
        source: e,
    };
    let format = match args.format {
        FormatArg::Csv => OutputFormat::Csv,
        FormatArg::Jsonl => OutputFormat::Jsonl,
        FormatArg::Npy => OutputFormat::Npy,
    };
    // Columns named from the model's layout (the paper's: today's columns).
    let columns = OutputColumns::for_layout(localizer.layout());
    let mut sink: Box<dyn RowSink> = match &pending_output {
        Some(pending) if pending.is_seekable() => {
            output::file_rows(format, columns, pending.writer()?).map_err(io_err)?
        }
        // A FIFO or terminal: NPY rows are held until the end, as for stdout.
        Some(pending) => output::stream_rows(format, columns, pending.writer()?),
        None => output::stream_rows(format, columns, BufWriter::new(std::io::stdout().lock())),
    };
    for note in &notes {
        eprintln!("note: {note}");
    }
    if let Some(note) = args.recording.rate_note(&files) {
        eprintln!("note: {note}");
    }

    let started = Instant::now();
    let mut index = 0usize;
    let file_bytes = rlcnn::pipeline::shard::file_sizes(&files);
    // A part's manifest says what the part was made from, measured before
    // scoring: the inputs as they were read.
    let mut manifest = match (shard, &pending_output) {
        (Some(shard), Some(_)) => Some(rlcnn::pipeline::merge::ShardManifest::new(
            shard,
            format,
            &files,
            &file_bytes,
            shard_settings(&args, &detector, &options, &localizer)?,
            localizer.backend().describe(),
        )),
        _ => None,
    };
    let progress = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        // Draws only when stderr is a terminal. Its length is the input bytes,
        // so one huge file and many small ones both give a meaningful ETA.
        let bar = indicatif::ProgressBar::new(file_bytes.iter().sum::<u64>().max(1));
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {bytes}/{total_bytes}  {msg}  ETA {eta}",
            )
            .expect("valid template"),
        );
        bar
    };
    let show = |windows: usize| {
        progress.set_message(format!(
            "{windows} windows, {:.1} windows/s",
            windows as f64 / started.elapsed().as_secs_f64().max(1e-9)
        ))
    };
    let scorer = BatchScorer::new(
        &localizer,
        ScoreOptions {
            batch_size: args.batch_size as usize,
            layout: match args.layout {
                LayoutArg::SamplesFirst => Layout::SamplesFirst,
                LayoutArg::ChannelsFirst => Layout::ChannelsFirst,
            },
            detector,
            recording: options,
        },
    );
    let mut write = |from: &Provenance, scored: &Scored| -> rlcnn::Result<()> {
        sink.write_row(index, from, scored).map_err(io_err)?;
        index += 1;
        if index.is_multiple_of(64) {
            show(index);
        }
        Ok(())
    };
    let mut on_file = |path: &Path, outcome: FileOutcome<'_>| {
        // A shard skips the files it has no part of, so find this one.
        if let Some(i) = files.iter().position(|f| f == path) {
            progress.inc(file_bytes[i]);
        }
        if let FileOutcome::Scored {
            too_short_note: Some(note),
        } = outcome
        {
            progress.suspend(|| eprintln!("note: {note}"));
        }
    };
    let result = scorer
        .score_shard(&files, shard, &mut write, &mut on_file)
        .and_then(|mut summary| {
            show(summary.windows);
            if !files.is_empty() && summary.failed.len() == files.len() && summary.windows == 0 {
                // Nothing could be read: an error, not an empty result. (A
                // file that failed part-way keeps its rows, and the run
                // ends with exit code 4 as when another input failed.)
                for e in &summary.failed[1..] {
                    eprintln!("input failed: {e}");
                }
                return Err(summary.failed.remove(0));
            }
            // Some inputs failed, the others were scored: say which, always.
            for e in &summary.failed {
                eprintln!("input failed: {e}");
            }
            Ok(summary)
        });
    progress.finish_and_clear();
    // On an error the temporary files are dropped, so removed: no output
    // file appears, and an earlier one under that name stays as it was.
    let summary = result?;
    sink.finish().map_err(io_err)?;
    if let Some(pending) = pending_output {
        // A shard's part has its manifest beside it, for `rlcnn merge`;
        // written first, so a part never exists without one (and a part
        // left beside an older manifest is refused by its checksum). A part
        // written into a device or FIFO has nothing to merge, so no manifest.
        if let Some(manifest) = manifest.as_mut().filter(|_| !pending.is_in_place()) {
            let failed = summary.failed.iter().map(|e| e.to_string()).collect();
            manifest.seal(pending.temp_path(), index as u64, failed)?;
            let manifest_file =
                PendingFile::create(&rlcnn::pipeline::merge::manifest_path(pending.target()))?;
            manifest_file.write_all_and_commit(manifest.to_json().as_bytes())?;
        }
        pending.commit()?;
    }
    let secs = started.elapsed().as_secs_f64();
    let rejected = summary.rejected();
    let (windows, failures, short_notes) =
        (summary.windows, &summary.failed, &summary.too_short_notes);
    let json = serde_json::json!({
        "windows": windows,
        "scored": windows - rejected,
        "rejected": rejected,
        "rejected_by_reason": summary.rejected_by_reason,
        "inputs": files.len(),
        "inputs_failed": failures.len(),
        "failed": failures.iter().map(|e| e.to_string()).collect::<Vec<_>>(),
        "inputs_too_short": short_notes.len(),
        "notes": notes.iter().chain(short_notes).collect::<Vec<_>>(),
        "seconds": secs,
        "windows_per_s": windows as f64 / secs.max(1e-9),
        "backend": localizer.backend().describe(),
        // Choosing GPU kernels happens before the first window, so outside
        // `seconds`; a measured pick can take far longer than the run.
        "kernel_pick": kernel_pick.as_ref().map(|p| serde_json::json!({
            "chosen": p.chosen,
            "from_cache": p.from_cache,
            "seconds": p.seconds,
            "cache_file": p.cache_file.as_ref().map(|f| f.display().to_string()),
        })),
    });
    if let Some(pending) = pending_summary {
        let target = pending.target().to_path_buf();
        let rows_at = args
            .output
            .as_ref()
            .map_or("standard output".to_string(), |o| o.display().to_string());
        pending
            .write_all_and_commit(format!("{json:#}\n").as_bytes())
            .map_err(|e| Error::Io {
                path: target,
                source: std::io::Error::other(format!(
                    "the summary could not be written ({e}); the rows are complete in {rows_at}"
                )),
            })?;
    }
    if !args.quiet {
        let reasons: Vec<String> = summary
            .rejected_by_reason
            .iter()
            .map(|(k, v)| format!("{v} {k}"))
            .collect();
        let pick_time = match &kernel_pick {
            Some(p) if !p.from_cache => format!(" (after {:.1} s choosing GPU kernels)", p.seconds),
            _ => String::new(),
        };
        eprintln!(
            "scored {} of {} windows ({rejected} rejected{}) from {} of {} input(s){} in {secs:.2} s{pick_time}, {:.1} windows/s, backend: {}",
            windows - rejected,
            windows,
            if reasons.is_empty() { String::new() } else { format!(": {}", reasons.join(", ")) },
            files.len() - failures.len(),
            files.len(),
            if short_notes.is_empty() {
                String::new()
            } else {
                format!(" ({} too short to hold a collision)", short_notes.len())
            },
            windows as f64 / secs.max(1e-9),
            localizer.backend().describe()
        );
    }
    Ok(if !failures.is_empty() {
        ExitCode::from(EXIT_INPUTS_FAILED)
    } else if rejected > 0 {
        ExitCode::from(EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}

/// Everything besides the inputs that changes a part's rows, by name, for
/// its manifest: parts that differ in any of these are not merged.
fn shard_settings(
    args: &Args,
    detector: &rlcnn::pipeline::segment::DetectorParams,
    options: &rlcnn::pipeline::resample::RecordingOptions,
    localizer: &Localizer,
) -> rlcnn::Result<std::collections::BTreeMap<String, String>> {
    let description = localizer.backend().describe();
    // "cpu (…)", "gpu: …", "reference (…)": the kind, not the machine.
    let kind = description
        .split([' ', ':'])
        .next()
        .unwrap_or_default()
        .to_string();
    Ok([
        (
            "weights_sha256",
            rlcnn::pipeline::merge::file_sha256(&args.weights)?,
        ),
        ("detector", format!("{detector:?}")),
        ("recording", format!("{options:?}")),
        ("layout", format!("{:?}", args.layout)),
        (
            "full_scale",
            format!(
                "accel {:?}, gyro {:?}",
                args.full_scale.accel_full_scale, args.full_scale.gyro_full_scale
            ),
        ),
        ("backend", kind),
        ("precision", format!("{:?}", args.backend.precision)),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect())
}

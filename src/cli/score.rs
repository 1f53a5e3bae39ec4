use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::time::Instant;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::pipeline::collisions::{Collision, CollisionScanner, ScanReport};
use rlcnn::pipeline::input::NpyWindows;
use rlcnn::pipeline::output::{self, OutputFormat, Provenance, RowSink};
use rlcnn::pipeline::recording::has_extension;
use rlcnn::pipeline::resample::{AtModelRate, RecordingOptions};
use rlcnn::pipeline::segment::DetectorParams;
use rlcnn::{Error, Localizer, ModelWeights};
use rlcnn::{Scored, Window};

use super::inputs::{self, Inputs};
use super::recording_args::{DetectorArgs, RecordingArgs};
use super::{ranges, BackendOptions, FormatArg, EXIT_INPUTS_FAILED, EXIT_REJECTED};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights file (safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// Inputs, one or more (files or folders): pre-segmented windows (NPY
    /// [N, 400, 6], f32/f64) or continuous recordings (CSV, or NPY [T, 6]),
    /// which are segmented first. A folder means its .csv and .npy files
    /// (any case), hidden files and the run's own outputs left out.
    #[arg(long, num_args = 1.., required = true)]
    input: Vec<PathBuf>,
    /// Accelerometer full scale (recorded units, e.g. 156.9 for ±16 g in m/s²):
    /// windows reaching it are rejected as clipped.
    #[arg(long, value_parser = ranges::full_scale)]
    accel_full_scale: Option<f32>,
    /// Gyroscope full scale (recorded units): windows reaching it are rejected as clipped.
    #[arg(long, value_parser = ranges::full_scale)]
    gyro_full_scale: Option<f32>,
    /// Axis order of pre-segmented NPY windows.
    #[arg(long, value_enum, default_value_t = LayoutArg::SamplesFirst)]
    layout: LayoutArg,
    #[command(flatten)]
    recording: RecordingArgs,
    #[command(flatten)]
    detector: DetectorArgs,
    /// Score only shard K of N of the input files (K/N, 1-based), for N machines
    /// sharing a data set; see the README for running and merging.
    #[arg(long)]
    shard: Option<String>,
    /// Output file; standard output when absent. Written to a hidden
    /// temporary file beside it and renamed when complete.
    #[arg(long)]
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
    /// Write the run's summary as JSON.
    #[arg(long)]
    summary_json: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LayoutArg {
    /// [N, 400, 6]
    SamplesFirst,
    /// [N, 6, 400]
    ChannelsFirst,
}

/// Why scoring a file stopped: its input (the run goes on with the next
/// file), or the backend or the output (the run stops).
enum FileError {
    Input(Error),
    Fatal(Error),
}

/// What a run scored, for the summary.
#[derive(Default)]
struct Tally {
    windows: usize,
    rejected_by_reason: std::collections::BTreeMap<&'static str, usize>,
}

impl Tally {
    fn count(&mut self, scored: &Scored) {
        self.windows += 1;
        if let Err(r) = scored {
            *self.rejected_by_reason.entry(r.code()).or_default() += 1;
        }
    }

    fn rejected(&self) -> usize {
        self.rejected_by_reason.values().sum()
    }
}

/// What the reading thread hands to the scoring thread.
enum Batch {
    /// Pre-segmented windows, in file order.
    Windows(Vec<Window>),
    /// Detected collisions, in onset order.
    Collisions(Vec<Collision>),
    /// A recording has been read to its end.
    Done(ScanReport),
}

/// Samples read from a recording at a time. With `--batch-size` windows in
/// flight (two batches queued), this bounds what a file of any size keeps in
/// memory to a few MB beyond the model.
const RECORDING_CHUNK_SAMPLES: usize = 1 << 16;
const QUEUED_BATCHES: usize = 2;

/// What `read_batches` needs besides the file.
struct ReadPlan<'a> {
    batch_size: usize,
    layout: rlcnn::pipeline::input::Layout,
    detector: DetectorParams,
    pre_trigger_samples: usize,
    recording: Option<AtModelRate>,
    file: &'a Path,
}

/// Reads the file into batches on its own thread while the caller scores the
/// previous batch. Stops early if the receiver hangs up.
fn read_batches(plan: ReadPlan<'_>, tx: SyncSender<rlcnn::Result<Batch>>) {
    let batch_size = plan.batch_size;
    let result = (|| -> rlcnn::Result<()> {
        let Some(recording) = plan.recording else {
            let mut input = NpyWindows::open_with_layout(plan.file, plan.layout)?;
            loop {
                let chunk = input.next_chunk(batch_size)?;
                if chunk.is_empty() || tx.send(Ok(Batch::Windows(chunk))).is_err() {
                    return Ok(());
                }
            }
        };
        let mut scanner =
            CollisionScanner::new(recording, plan.detector, plan.pre_trigger_samples)?;
        let mut ready: Vec<Collision> = Vec::new();
        loop {
            let more = match scanner.next_collisions(RECORDING_CHUNK_SAMPLES) {
                Ok(more) => more,
                Err(e) => {
                    // The collisions decided before the failure still get their rows.
                    if !ready.is_empty() && tx.send(Ok(Batch::Collisions(ready))).is_err() {
                        return Ok(());
                    }
                    return Err(e);
                }
            };
            let at_end = more.is_none();
            ready.extend(more.unwrap_or_default());
            while ready.len() >= batch_size || (at_end && !ready.is_empty()) {
                let rest = ready.split_off(batch_size.min(ready.len()));
                let batch = std::mem::replace(&mut ready, rest);
                if tx.send(Ok(Batch::Collisions(batch))).is_err() {
                    return Ok(());
                }
            }
            if at_end {
                let _ = tx.send(Ok(Batch::Done(scanner.report().clone())));
                return Ok(());
            }
        }
    })();
    if let Err(e) = result {
        let _ = tx.send(Err(e));
    }
}

/// Scores one input file, writing its rows and counting them in `tally`.
/// A file that fails part-way keeps the rows of the collisions before the
/// failure, and is reported as failed. Returns the scan report of a recording.
fn score_file(
    file: &Path,
    args: &Args,
    options: &RecordingOptions,
    detector: DetectorParams,
    localizer: &Localizer,
    writer: &mut dyn FnMut(&Provenance, &Scored) -> rlcnn::Result<()>,
    tally: &mut Tally,
) -> Result<Option<ScanReport>, FileError> {
    use FileError::{Fatal, Input};
    let source = file.display().to_string();
    let meta = &localizer.weights().metadata;
    let is_windows = has_extension(file, "npy")
        && rlcnn::pipeline::input::npy_shape(file)
            .map_err(Input)?
            .len()
            == 3;
    // Opened here so a bad rate is refused before reading starts.
    let recording = if is_windows {
        None
    } else {
        Some(AtModelRate::open(file, options, meta.sample_rate_hz).map_err(Input)?)
    };
    let plan = ReadPlan {
        batch_size: args.batch_size as usize,
        layout: match args.layout {
            LayoutArg::SamplesFirst => rlcnn::pipeline::input::Layout::SamplesFirst,
            LayoutArg::ChannelsFirst => rlcnn::pipeline::input::Layout::ChannelsFirst,
        },
        detector,
        pre_trigger_samples: meta.pre_trigger_samples,
        recording,
        file,
    };
    let (tx, rx) = sync_channel(QUEUED_BATCHES);
    std::thread::scope(|scope| {
        scope.spawn(|| read_batches(plan, tx));
        let mut window = 0usize;
        let mut report = None;
        let mut emit = |onset: Option<(usize, f64)>, scored: Scored| -> rlcnn::Result<()> {
            let from = Provenance {
                source: source.clone(),
                window,
                onset,
            };
            window += 1;
            tally.count(&scored);
            writer(&from, &scored)
        };
        // Leaving the loop early drops `rx`, which stops the reader.
        for batch in rx {
            match batch.map_err(Input)? {
                Batch::Windows(windows) => {
                    for scored in localizer.localize(windows).map_err(Fatal)? {
                        emit(None, scored).map_err(Fatal)?;
                    }
                }
                Batch::Collisions(collisions) => {
                    // The windows move to the backend; each reason stays in place.
                    let mut cut: Vec<Window> = Vec::with_capacity(collisions.len());
                    let outcomes: Vec<((usize, f64), Option<rlcnn::Rejection>)> = collisions
                        .into_iter()
                        .map(|c| {
                            let onset = (c.onset_sample, c.onset_time_s);
                            match c.window {
                                Ok(w) => {
                                    cut.push(w);
                                    (onset, None)
                                }
                                Err(reason) => (onset, Some(reason)),
                            }
                        })
                        .collect();
                    let mut scored = localizer.localize(cut).map_err(Fatal)?.into_iter();
                    for (onset, reason) in outcomes {
                        let answer = match reason {
                            None => scored.next().expect("one answer per cut window"),
                            Some(reason) => Err(reason),
                        };
                        emit(Some(onset), answer).map_err(Fatal)?;
                    }
                }
                Batch::Done(r) => report = Some(r),
            }
        }
        Ok(report)
    })
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    // Every path is checked before any work: no output may name an input,
    // the weights or another output.
    let mut guard = PathGuard::default();
    guard.input("--weights", &args.weights)?;
    if let Some(out) = &args.output {
        guard.output("--output", out)?;
    }
    if let Some(summary) = &args.summary_json {
        guard.output("--summary-json", summary)?;
    }
    let Inputs { mut files, notes } = inputs::expand(&args.input, &mut guard)?;
    if files.is_empty() {
        return Err(Error::InvalidArgument(
            "no input files (a folder holds no .csv or .npy)".into(),
        ));
    }
    if let Some(shard) = &args.shard {
        // A shard may get no file: it then writes an empty (header-only) result.
        let shard = rlcnn::pipeline::recording::Shard::parse(shard)?;
        files.retain(|f| shard.contains(f));
    }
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
    let backend = args.backend.build(weights.clone())?;
    let mut localizer = Localizer::new(weights, backend);
    if args.accel_full_scale.is_some() || args.gyro_full_scale.is_some() {
        let (a, g) = (
            args.accel_full_scale.unwrap_or(f32::INFINITY),
            args.gyro_full_scale.unwrap_or(f32::INFINITY),
        );
        localizer = localizer.with_full_scale([a, a, a, g, g, g]);
    }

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
    let mut sink: Box<dyn RowSink> = match &pending_output {
        Some(pending) => output::file_rows(format, pending.writer()?).map_err(io_err)?,
        None => output::stream_rows(format, BufWriter::new(std::io::stdout().lock())),
    };
    for note in &notes {
        eprintln!("note: {note}");
    }

    let started = Instant::now();
    let mut index = 0usize;
    let mut tally = Tally::default();
    let mut failures: Vec<Error> = Vec::new();
    let mut short_notes: Vec<String> = Vec::new();
    let file_bytes: Vec<u64> = files
        .iter()
        .map(|f| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0))
        .collect();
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
    let result = (|| -> rlcnn::Result<()> {
        for (file, bytes) in files.iter().zip(&file_bytes) {
            let show = |windows: usize| {
                progress.set_message(format!(
                    "{windows} windows, {:.1} windows/s",
                    windows as f64 / started.elapsed().as_secs_f64().max(1e-9)
                ))
            };
            let mut write = |from: &Provenance, scored: &Scored| -> rlcnn::Result<()> {
                sink.write_row(index, from, scored).map_err(io_err)?;
                index += 1;
                if index.is_multiple_of(64) {
                    show(index);
                }
                Ok(())
            };
            let outcome = score_file(
                file, &args, &options, detector, &localizer, &mut write, &mut tally,
            );
            progress.inc(*bytes);
            show(tally.windows);
            match outcome {
                Ok(report) => {
                    if let Some(note) = report.and_then(|r| r.too_short_note(file)) {
                        progress.suspend(|| eprintln!("note: {note}"));
                        short_notes.push(note);
                    }
                }
                Err(FileError::Fatal(e)) => return Err(e),
                Err(FileError::Input(e)) => failures.push(e),
            }
        }
        if !files.is_empty() && failures.len() == files.len() {
            // Nothing could be read: an error, not an empty result.
            for e in &failures[1..] {
                eprintln!("input failed: {e}");
            }
            return Err(failures.remove(0));
        }
        // Some inputs failed, the others were scored: say which, always.
        for e in &failures {
            eprintln!("input failed: {e}");
        }
        Ok(())
    })();
    progress.finish_and_clear();
    // On an error the temporary files are dropped, so removed: no output
    // file appears, and an earlier one under that name stays as it was.
    result?;
    sink.finish().map_err(io_err)?;
    if let Some(pending) = pending_output {
        pending.commit()?;
    }
    let secs = started.elapsed().as_secs_f64();
    let rejected = tally.rejected();
    let summary = serde_json::json!({
        "windows": tally.windows,
        "scored": tally.windows - rejected,
        "rejected": rejected,
        "rejected_by_reason": tally.rejected_by_reason,
        "inputs": files.len(),
        "inputs_failed": failures.len(),
        "failed": failures.iter().map(|e| e.to_string()).collect::<Vec<_>>(),
        "inputs_too_short": short_notes.len(),
        "notes": notes.iter().chain(&short_notes).collect::<Vec<_>>(),
        "seconds": secs,
        "windows_per_s": tally.windows as f64 / secs.max(1e-9),
        "backend": localizer.backend().describe(),
    });
    if let Some(pending) = pending_summary {
        let target = pending.target().to_path_buf();
        let rows_at = args
            .output
            .as_ref()
            .map_or("standard output".to_string(), |o| o.display().to_string());
        pending
            .write_all_and_commit(format!("{summary:#}\n").as_bytes())
            .map_err(|e| Error::Io {
                path: target,
                source: std::io::Error::other(format!(
                    "the summary could not be written ({e}); the rows are complete in {rows_at}"
                )),
            })?;
    }
    if !args.quiet {
        let reasons: Vec<String> = tally
            .rejected_by_reason
            .iter()
            .map(|(k, v)| format!("{v} {k}"))
            .collect();
        eprintln!(
            "scored {} of {} windows ({rejected} rejected{}) from {} of {} input(s){} in {secs:.2} s, {:.1} windows/s, backend: {}",
            tally.windows - rejected,
            tally.windows,
            if reasons.is_empty() { String::new() } else { format!(": {}", reasons.join(", ")) },
            files.len() - failures.len(),
            files.len(),
            if short_notes.is_empty() {
                String::new()
            } else {
                format!(" ({} too short to hold a collision)", short_notes.len())
            },
            tally.windows as f64 / secs.max(1e-9),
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

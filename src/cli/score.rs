use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::mpsc::{sync_channel, SyncSender};
use std::sync::Arc;
use std::time::Instant;

use rlcnn::input::NpyWindows;
use rlcnn::output::{OutputFormat, Provenance, RowWriter};
use rlcnn::recording::CsvColumns;
use rlcnn::resample::AtModelRate;
use rlcnn::segment::{DetectorParams, Segment, Segmenter};
use rlcnn::{Error, Localizer, ModelWeights};
use rlcnn::{Scored, Window};

use super::{BackendOptions, FormatArg, EXIT_REJECTED};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights file (safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// Inputs, one or more (files or folders): pre-segmented windows (NPY
    /// [N, 400, 6], f32/f64) or continuous recordings (CSV, or NPY [T, 6]),
    /// which are segmented first. A folder means its .csv and .npy files.
    #[arg(long, num_args = 1.., required = true)]
    input: Vec<PathBuf>,
    /// Accelerometer full scale (recorded units, e.g. 156.9 for ±16 g in m/s²):
    /// windows reaching it are rejected as clipped.
    #[arg(long)]
    accel_full_scale: Option<f32>,
    /// Gyroscope full scale (recorded units): windows reaching it are rejected as clipped.
    #[arg(long)]
    gyro_full_scale: Option<f32>,
    /// Axis order of pre-segmented NPY windows.
    #[arg(long, value_enum, default_value_t = LayoutArg::SamplesFirst)]
    layout: LayoutArg,
    /// Sample rate of NPY recordings (default: the weights' rate).
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Resample recordings at another rate to the model's (Kaiser-windowed
    /// sinc, anti-aliased; see the README). Without it such a recording fails.
    #[arg(long)]
    resample: bool,
    /// CSV column names, NAME=COLUMN pairs, e.g. t=time,ax=acc_x.
    #[arg(long, default_value = "")]
    columns: String,
    /// Score only shard K of N of the input files (K/N, 1-based), for N machines
    /// sharing a data set; see the README for running and merging.
    #[arg(long)]
    shard: Option<String>,
    /// Collision threshold of the segmenter, in robust noise scales.
    #[arg(long, default_value_t = DetectorParams::default().threshold_k)]
    threshold_k: f64,
    /// Output file; standard output when absent. Written to a temporary file
    /// and renamed when complete.
    #[arg(long)]
    output: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = FormatArg::Csv)]
    format: FormatArg,
    #[command(flatten)]
    backend: BackendOptions,
    /// Windows read and passed to the backend at a time.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    batch_size: u32,
    /// No progress bar and no summary on standard error (failed inputs are still reported).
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

/// The output file under construction: rows go to `<name>.partial`, renamed on success.
struct PendingOutput {
    partial: PathBuf,
    target: PathBuf,
}

fn partial_path(target: &Path) -> PathBuf {
    let mut name = target.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    target.with_file_name(name)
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
    Segments(Vec<Segment>),
}

/// Samples read from a recording at a time. With `--batch-size` windows in
/// flight (two batches queued), this bounds what a file of any size keeps in
/// memory to a few MB beyond the model.
const RECORDING_CHUNK_SAMPLES: usize = 1 << 16;
const QUEUED_BATCHES: usize = 2;

/// Reads `file` into batches on its own thread while the caller scores the
/// previous batch. Stops early if the receiver hangs up.
fn read_batches(
    file: &Path,
    args: &Args,
    meta: &rlcnn::weights::Metadata,
    tx: SyncSender<rlcnn::Result<Batch>>,
    recording: Option<AtModelRate>,
) {
    let batch_size = args.batch_size as usize;
    let result = (|| -> rlcnn::Result<()> {
        let Some(mut recording) = recording else {
            let layout = match args.layout {
                LayoutArg::SamplesFirst => rlcnn::input::Layout::SamplesFirst,
                LayoutArg::ChannelsFirst => rlcnn::input::Layout::ChannelsFirst,
            };
            let mut input = NpyWindows::open_with_layout(file, layout)?;
            loop {
                let chunk = input.next_chunk(batch_size)?;
                if chunk.is_empty() || tx.send(Ok(Batch::Windows(chunk))).is_err() {
                    return Ok(());
                }
            }
        };
        let params = DetectorParams {
            threshold_k: args.threshold_k,
            ..DetectorParams::default()
        };
        let mut segmenter = Some(Segmenter::new(params, meta.pre_trigger_samples));
        let mut samples = Vec::with_capacity(RECORDING_CHUNK_SAMPLES);
        let mut ready: Vec<Segment> = Vec::new();
        while let Some(mut active) = segmenter.take() {
            samples.clear();
            let read = recording
                .source
                .read_chunk(RECORDING_CHUNK_SAMPLES, &mut samples);
            let read = match read {
                Ok(n) => n,
                Err(e) => {
                    // The collisions decided before the failure still get their rows.
                    if !ready.is_empty() && tx.send(Ok(Batch::Segments(ready))).is_err() {
                        return Ok(());
                    }
                    return Err(e);
                }
            };
            if read == 0 {
                ready.extend(active.finish());
            } else {
                ready.extend(active.push(&samples));
                segmenter = Some(active);
            }
            while ready.len() >= batch_size || (segmenter.is_none() && !ready.is_empty()) {
                let rest = ready.split_off(batch_size.min(ready.len()));
                let batch = std::mem::replace(&mut ready, rest);
                if tx.send(Ok(Batch::Segments(batch))).is_err() {
                    return Ok(());
                }
            }
        }
        Ok(())
    })();
    if let Err(e) = result {
        let _ = tx.send(Err(e));
    }
}

/// Scores one input file, writing its rows and counting them in `tally`.
/// A file that fails part-way keeps the rows of the collisions before the
/// failure, and is reported as failed.
fn score_file(
    file: &Path,
    args: &Args,
    columns: &CsvColumns,
    localizer: &Localizer,
    writer: &mut dyn FnMut(&Provenance, &Scored) -> rlcnn::Result<()>,
    tally: &mut Tally,
) -> Result<(), FileError> {
    use FileError::{Fatal, Input};
    let source = file.display().to_string();
    let meta = &localizer.weights().metadata;
    let is_windows = file.extension().and_then(|e| e.to_str()) == Some("npy")
        && rlcnn::input::npy_shape(file).map_err(Input)?.len() == 3;
    // Opened here so the rate and start time are known before reading starts.
    let recording = if is_windows {
        None
    } else {
        let npy_rate = args.rate_hz.unwrap_or(meta.sample_rate_hz);
        Some(
            AtModelRate::open(file, columns, npy_rate, meta.sample_rate_hz, args.resample)
                .map_err(Input)?,
        )
    };
    let clock = recording.as_ref().map(|r| r.clock);
    let (tx, rx) = sync_channel(QUEUED_BATCHES);
    std::thread::scope(|scope| {
        scope.spawn(|| read_batches(file, args, meta, tx, recording));
        let mut window = 0usize;
        let mut emit = |onset: Option<usize>, scored: Scored| -> rlcnn::Result<()> {
            let from = Provenance {
                source: source.clone(),
                window,
                onset: onset.zip(clock).map(|(o, clock)| clock.locate(o)),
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
                Batch::Segments(segments) => {
                    // The windows move to the backend; each reason stays in place.
                    let mut cut: Vec<Window> = Vec::with_capacity(segments.len());
                    let outcomes: Vec<(usize, Option<rlcnn::Rejection>)> = segments
                        .into_iter()
                        .map(|seg| match seg.window {
                            Ok(w) => {
                                cut.push(w);
                                (seg.onset_sample, None)
                            }
                            Err(reason) => (seg.onset_sample, Some(reason)),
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
            }
        }
        Ok(())
    })
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let weights = Arc::new(ModelWeights::load(&args.weights)?);
    let backend = args.backend.build(weights.clone())?;
    let mut localizer = Localizer::new(weights, backend);
    if args.accel_full_scale.is_some() || args.gyro_full_scale.is_some() {
        let (a, g) = (
            args.accel_full_scale.unwrap_or(f32::INFINITY),
            args.gyro_full_scale.unwrap_or(f32::INFINITY),
        );
        if !(a > 0.0 && g > 0.0) {
            return Err(Error::InvalidArgument(
                "full scales must be positive".into(),
            ));
        }
        localizer = localizer.with_full_scale([a, a, a, g, g, g]);
    }
    let mut files = super::segment::expand_inputs(&args.input)?;
    if files.is_empty() {
        return Err(Error::InvalidArgument(
            "no input files (a folder holds no .csv or .npy)".into(),
        ));
    }
    if let Some(shard) = &args.shard {
        // A shard may get no file: it then writes an empty (header-only) result.
        let shard = rlcnn::recording::Shard::parse(shard)?;
        files.retain(|f| shard.contains(f));
    }

    let columns = CsvColumns::with_mapping(&args.columns)?;

    let (sink, pending): (Box<dyn Write>, Option<PendingOutput>) = match &args.output {
        Some(target) => {
            let partial = partial_path(target);
            let file = File::create(&partial).map_err(|e| Error::Io {
                path: partial.clone(),
                source: e,
            })?;
            (
                Box::new(BufWriter::new(file)),
                Some(PendingOutput {
                    partial,
                    target: target.clone(),
                }),
            )
        }
        None => (Box::new(BufWriter::new(std::io::stdout().lock())), None),
    };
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
    let mut writer = RowWriter::new(format, sink);
    writer.write_header().map_err(io_err)?;

    let started = Instant::now();
    let mut index = 0usize;
    let mut tally = Tally::default();
    let mut failures: Vec<Error> = Vec::new();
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
                writer.write_row(index, from, scored).map_err(io_err)?;
                index += 1;
                if index % 64 == 0 {
                    show(index);
                }
                Ok(())
            };
            let outcome = score_file(file, &args, &columns, &localizer, &mut write, &mut tally);
            progress.inc(*bytes);
            show(tally.windows);
            match outcome {
                Ok(()) => {}
                Err(FileError::Fatal(e)) => return Err(e),
                Err(FileError::Input(e)) => failures.push(e),
            }
        }
        if !files.is_empty() && failures.len() == files.len() {
            // Nothing could be read: an error, not an empty result.
            return Err(failures.remove(0));
        }
        // Some inputs failed, the others were scored: say which, always.
        for e in &failures {
            eprintln!("input failed: {e}");
        }
        writer
            .finish()
            .and_then(|mut out| out.flush())
            .map_err(io_err)
    })();
    progress.finish_and_clear();
    if let Err(e) = result {
        if let Some(p) = &pending {
            let _ = std::fs::remove_file(&p.partial);
        }
        return Err(e);
    }
    if let Some(p) = pending {
        std::fs::rename(&p.partial, &p.target).map_err(|e| Error::Io {
            path: p.target.clone(),
            source: e,
        })?;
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
        "seconds": secs,
        "windows_per_s": tally.windows as f64 / secs.max(1e-9),
        "backend": localizer.backend().describe(),
    });
    if let Some(path) = &args.summary_json {
        std::fs::write(path, format!("{summary:#}\n")).map_err(|e| Error::Io {
            path: path.clone(),
            source: e,
        })?;
    }
    if !args.quiet {
        let reasons: Vec<String> = tally
            .rejected_by_reason
            .iter()
            .map(|(k, v)| format!("{v} {k}"))
            .collect();
        eprintln!(
            "scored {} of {} windows ({rejected} rejected{}) from {} of {} input(s) in {secs:.2} s, {:.1} windows/s, backend: {}",
            tally.windows - rejected,
            tally.windows,
            if reasons.is_empty() { String::new() } else { format!(": {}", reasons.join(", ")) },
            files.len() - failures.len(),
            files.len(),
            tally.windows as f64 / secs.max(1e-9),
            localizer.backend().describe()
        );
    }
    Ok(if rejected > 0 || !failures.is_empty() {
        ExitCode::from(EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}

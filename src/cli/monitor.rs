//! `rlcnn monitor`: replays recordings into the real-time collision monitor
//! as a controller would feed it, prints each event, and the decision
//! latency and push cost percentiles.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::core::layout::Layout;
use rlcnn::core::window::Sample;
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::diagnostics::replay::{Pace, Percentiles, Replay, ReplayStats};
use rlcnn::monitor::detector::MAX_BACKTRACK;
use rlcnn::monitor::{CollisionMonitor, Execution, MonitorEvent, MonitorOptions};
use rlcnn::pipeline::recording::{RunStart, SampleSource, StampTrack};
use rlcnn::pipeline::resample::{AtModelRate, OnsetClock};
use rlcnn::{Localizer, ModelWeights, Rejection};

use super::inputs;
use super::recording_args::{DetectorArgs, RecordingArgs};
use super::{BackendOptions, FullScaleArgs, EXIT_INPUTS_FAILED, EXIT_REJECTED};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Recordings: CSV (header with t, ax, ay, az, gx, gy, gz) or NPY [T, 6],
    /// or folders of them; each continuous run is a stream of its own.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    #[arg(long)]
    weights: PathBuf,
    /// `real-time`: one chunk per control period (chunk ÷ rate: 10 ms for
    /// 15 samples at 1 500 Hz); `fast`: as fast as possible.
    #[arg(long, value_enum, default_value_t = PaceArg::RealTime)]
    pace: PaceArg,
    /// Samples per push (one control period).
    #[arg(long, default_value_t = 15, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    chunk_samples: u32,
    /// Where localization runs: `thread` (the monitor's own, as a controller
    /// runs it: pushes never wait), `inline` (in the push that completes the
    /// window), or `auto`: `thread` at real-time pace, `inline` with `fast`
    /// (which feeds faster than any backend localizes, so on a thread the
    /// windows would queue and each latency would hold the queue).
    #[arg(long, value_enum, default_value_t = ExecutionArg::Auto)]
    execution: ExecutionArg,
    /// Do not warm the backend up while a collision's window fills (with
    /// `thread` execution; see docs/src/embedding-rust.md).
    #[arg(long)]
    no_warm_up: bool,
    /// The noise scale is the median of this many of the latest deviations
    /// (the monitor's; `--noise-block-samples` is the batch segmenter's and
    /// is not used here).
    #[arg(long, default_value_t = MonitorOptions::default().noise_window_samples as u64,
          value_parser = clap::value_parser!(u64).range(64..=rlcnn::pipeline::segment::DetectorParams::MAX_SAMPLES as u64))]
    noise_window_samples: u64,
    #[command(flatten)]
    full_scale: FullScaleArgs,
    #[command(flatten)]
    recording: RecordingArgs,
    #[command(flatten)]
    detector: DetectorArgs,
    #[command(flatten)]
    backend: BackendOptions,
    /// Print only the summary, not each event.
    #[arg(short, long)]
    quiet: bool,
    /// Write the measurements (per input and overall) as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PaceArg {
    RealTime,
    Fast,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExecutionArg {
    Auto,
    Inline,
    Thread,
}

/// What `--json` writes.
#[derive(serde::Serialize)]
struct Report {
    backend: String,
    pace: &'static str,
    chunk_samples: usize,
    localizes_off_thread: bool,
    /// `localize_one` on the same localizer, after the replays.
    batch1_latency: Percentiles,
    streams: Vec<StreamReport>,
    /// The port layout the events name, when it is not the paper's.
    #[serde(skip_serializing_if = "Option::is_none")]
    layout: Option<LayoutReport>,
}

/// A layout's names, for `--json`.
#[derive(serde::Serialize)]
struct LayoutReport {
    name: String,
    /// Each group's name and its regions' names, in the model's order.
    groups: Vec<GroupReport>,
}

#[derive(serde::Serialize)]
struct GroupReport {
    name: String,
    regions: Vec<String>,
}

impl LayoutReport {
    /// `None` for the paper's layout (the report stays as it was).
    fn of(layout: &Layout) -> Option<Self> {
        (*layout != Layout::paper()).then(|| LayoutReport {
            name: layout.name.clone(),
            groups: layout
                .groups
                .iter()
                .map(|g| GroupReport {
                    name: g.name.clone(),
                    regions: g.regions.iter().map(|r| r.name.clone()).collect(),
                })
                .collect(),
        })
    }
}

#[derive(serde::Serialize)]
struct StreamReport {
    source: String,
    first_sample: usize,
    stats: ReplayStats,
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let mut guard = PathGuard::default();
    guard.input("--weights", &args.weights)?;
    if let Some(json) = &args.json {
        guard.output("--json", json)?;
    }
    let inputs = inputs::expand(&args.inputs, &mut guard)?;
    for note in &inputs.notes {
        eprintln!("note: {note}");
    }
    if let Some(note) = args.recording.rate_note(&inputs.files) {
        eprintln!("note: {note}");
    }
    let pending_json = args.json.as_deref().map(PendingFile::create).transpose()?;

    let weights = Arc::new(ModelWeights::load(&args.weights)?);
    let rate_hz = weights.metadata.sample_rate_hz;
    let recording_options = args.recording.options(rate_hz)?;
    let localizer = args.backend.localizer(weights.clone())?;
    let localizer = Arc::new(args.full_scale.apply(localizer));
    let options = MonitorOptions {
        detector: args.detector.params()?,
        noise_window_samples: args.noise_window_samples as usize,
        pre_trigger_samples: None,
        warm_up: !args.no_warm_up,
        execution: match args.execution {
            ExecutionArg::Auto if args.pace == PaceArg::Fast => Execution::Inline,
            ExecutionArg::Auto => Execution::Thread,
            ExecutionArg::Inline => Execution::Inline,
            ExecutionArg::Thread => Execution::Thread,
        },
    };
    let pace = match args.pace {
        PaceArg::RealTime => Pace::RealTime,
        PaceArg::Fast => Pace::AsFastAsPossible,
    };
    // Shader compilation and first allocations happen before the robot moves.
    let _warm_up = localizer.localize_one(&[0.5; WINDOW_VALUES])?;
    println!("backend: {}", localizer.backend().describe());

    let chunk = args.chunk_samples as usize;
    let timeout = Duration::from_secs_f64(args.backend.gpu_timeout_s) * 2;
    let mut streams = Vec::new();
    let (mut failed, mut unlocalized) = (0usize, 0usize);
    for path in &inputs.files {
        let result = (|| -> rlcnn::Result<()> {
            let AtModelRate { source, clock } =
                AtModelRate::open(path, &recording_options, rate_hz)?;
            let mut clock: OnsetClock = clock;
            // Events give the recorded time of their onset sample less the
            // file's first time stamp, as `score` and `segment` do.
            let file_start_s = clock.start_time_s;
            // The file is parsed on a thread of its own, a few chunks ahead,
            // so that parsing never delays a control period.
            let (tx, rx) = std::sync::mpsc::sync_channel(4);
            std::thread::scope(|scope| -> rlcnn::Result<()> {
                scope.spawn(move || read_ahead(source, tx));
                let mut chunks = rx.into_iter();
                loop {
                    let monitor = CollisionMonitor::new(localizer.clone(), options)?;
                    let mut replay = Replay::new(monitor, chunk, rate_hz, pace);
                    let mut track = StampTrack::new(clock.start_time_s, rate_hz, 0);
                    let mut show = |event: &MonitorEvent, track: &StampTrack| {
                        if !matches!(event, MonitorEvent::Collision(c) if c.answer.is_ok()) {
                            unlocalized += matches!(
                                event,
                                MonitorEvent::Collision(_)
                                    | MonitorEvent::LocalizationFailed { .. }
                            ) as usize;
                        }
                        if !args.quiet {
                            let time_s = |n: usize| {
                                track.time_s(n).unwrap_or_else(|| clock.locate(n).1) - file_start_s
                            };
                            println!(
                                "{}: {}",
                                path.display(),
                                describe(event, &clock, time_s, &weights.metadata.layout)
                            );
                        }
                    };
                    let next_run = loop {
                        match chunks.next() {
                            Some(Ok(ReadAhead::Samples(samples, times))) => {
                                track.extend(samples.len(), &times);
                                replay.feed(&samples, |e| show(e, &track));
                                // Keep the times an event may still need.
                                let monitor = replay.monitor();
                                let next_onsets =
                                    monitor.samples_pushed().saturating_sub(MAX_BACKTRACK);
                                let keep_from = monitor
                                    .oldest_open_onset()
                                    .map_or(next_onsets, |o| o.min(next_onsets));
                                track.forget_before(keep_from);
                            }
                            Some(Ok(ReadAhead::RunEnded(next))) => break next,
                            Some(Err(e)) => return Err(e),
                            None => break None,
                        }
                    };
                    let stats = replay.finish(timeout, |e| show(e, &track))?;
                    println!(
                        "{}: {}",
                        path.display(),
                        summary(&stats, chunk, clock.locate(0).0)
                    );
                    streams.push(StreamReport {
                        source: path.display().to_string(),
                        first_sample: clock.locate(0).0,
                        stats,
                    });
                    match next_run {
                        Some(run) => clock = clock.for_run(run),
                        None => return Ok(()),
                    }
                }
            })
        })();
        if let Err(e) = result {
            eprintln!("error: {e}");
            failed += 1;
        }
    }

    let batch1 = batch1_latency(&localizer, 30)?;
    println!(
        "batch-1 localize_one on this backend: p50 {}, p99 {} ({} calls)",
        ms(batch1.p50),
        ms(batch1.p99),
        batch1.count
    );
    let worst_p99 = streams
        .iter()
        .filter(|s| s.stats.decision_latency.count > 0)
        .map(|s| s.stats.decision_latency.p99)
        .max();
    if let (Some(worst), true) = (worst_p99, batch1.p50 > Duration::ZERO) {
        println!(
            "worst stream's decision-latency p99 = {:.2} × the batch-1 p50",
            worst.as_secs_f64() / batch1.p50.as_secs_f64()
        );
    }
    if let Some(pending) = pending_json {
        let report = Report {
            backend: localizer.backend().describe(),
            pace: match pace {
                Pace::RealTime => "real-time",
                Pace::AsFastAsPossible => "fast",
            },
            chunk_samples: chunk,
            localizes_off_thread: options.execution == Execution::Thread,
            batch1_latency: batch1,
            streams,
            layout: LayoutReport::of(&weights.metadata.layout),
        };
        let text = serde_json::to_string_pretty(&report).expect("serializable");
        pending.write_all_and_commit(text.as_bytes())?;
    }
    Ok(if failed > 0 {
        ExitCode::from(EXIT_INPUTS_FAILED)
    } else if unlocalized > 0 {
        ExitCode::from(EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}

/// What the reading thread hands over.
enum ReadAhead {
    /// Samples and their recorded times (none for a format without).
    Samples(Vec<Sample>, Vec<f64>),
    /// The current run ended; where the next one starts, if any.
    RunEnded(Option<RunStart>),
}

fn read_ahead(
    mut source: Box<dyn SampleSource>,
    tx: std::sync::mpsc::SyncSender<rlcnn::Result<ReadAhead>>,
) {
    let result = (|| -> rlcnn::Result<()> {
        loop {
            let mut samples = Vec::with_capacity(1 << 14);
            let mut times = Vec::with_capacity(1 << 14);
            if source.read_chunk_timed(1 << 14, &mut samples, &mut times)? > 0 {
                if tx.send(Ok(ReadAhead::Samples(samples, times))).is_err() {
                    return Ok(());
                }
                continue;
            }
            let next = source.next_run()?;
            let last = next.is_none();
            if tx.send(Ok(ReadAhead::RunEnded(next))).is_err() || last {
                return Ok(());
            }
        }
    })();
    if let Err(e) = result {
        let _ = tx.send(Err(e));
    }
}

fn batch1_latency(localizer: &Localizer, calls: usize) -> rlcnn::Result<Percentiles> {
    let window = [0.5f32; WINDOW_VALUES];
    let mut times = Vec::with_capacity(calls);
    for _ in 0..calls {
        let t = Instant::now();
        let _answer = localizer.localize_one(&window)?;
        times.push(t.elapsed());
    }
    Ok(Percentiles::of(&mut times))
}

fn ms(d: Duration) -> String {
    format!("{:.3} ms", d.as_secs_f64() * 1e3)
}

fn us(d: Duration) -> String {
    format!("{:.1} µs", d.as_secs_f64() * 1e6)
}

fn summary(stats: &ReplayStats, chunk: usize, first_sample: usize) -> String {
    let d = &stats.decision_latency;
    let (l, o) = (&stats.localization_time, &stats.monitor_overhead);
    let q = &stats.quiet_push;
    let mut line = format!(
        "stream from sample {first_sample}: {} samples, {} collision(s); decision latency p50 {} p90 {} p99 {} max {} (localization p50 {} p99 {}; the monitor's part p50 {} p99 {}); push of {chunk} samples without a window p50 {} p99 {} max {} ({} pushes)",
        stats.samples,
        stats.collisions,
        ms(d.p50),
        ms(d.p90),
        ms(d.p99),
        ms(d.max),
        ms(l.p50),
        ms(l.p99),
        ms(o.p50),
        ms(o.p99),
        us(q.p50),
        us(q.p99),
        us(q.max),
        q.count
    );
    if stats.late_periods > 0 {
        line += &format!("; {} control period(s) started late", stats.late_periods);
    }
    line
}

/// An event as a line; `time_s` gives a stream sample's time, seconds from
/// the file's first time stamp. Regions and groups are named from
/// `layout` (the paper's read as they always did).
fn describe(
    event: &MonitorEvent,
    clock: &OnsetClock,
    time_s: impl Fn(usize) -> f64,
    layout: &Layout,
) -> String {
    match event {
        MonitorEvent::Collision(c) => {
            let (sample, time_s) = (clock.locate(c.onset_sample).0, time_s(c.onset_sample));
            let at = format!("collision at sample {sample} ({time_s:.4} s)");
            match &c.answer {
                Ok(l) if *layout != Layout::paper() => {
                    let name = |names: Vec<&str>, i: usize| {
                        names
                            .get(i)
                            .map_or_else(|| format!("#{i}"), |n| n.to_string())
                    };
                    format!(
                        "{at}: {} p={:.3} (group {} P={:.3}), decided in {}",
                        name(layout.region_names(), l.region.index()),
                        l.p_region,
                        name(layout.group_names(), l.group),
                        l.p_group(),
                        c.decision_latency.map(ms).unwrap_or_default()
                    )
                }
                Ok(l) => format!(
                    "{at}: {} p={:.3} (P(upper)={:.3}), decided in {}",
                    l.region,
                    l.p_region,
                    l.p_upper,
                    c.decision_latency.map(ms).unwrap_or_default()
                ),
                Err(reason) => format!("{at}: not localized: {reason}"),
            }
        }
        MonitorEvent::LocalizationFailed {
            onset_sample,
            error,
        } => {
            let (sample, time_s) = (clock.locate(*onset_sample).0, time_s(*onset_sample));
            format!("collision at sample {sample} ({time_s:.4} s): localization failed: {error}")
        }
        MonitorEvent::BadSamplesBegan { reason } => {
            let reason = match *reason {
                Rejection::NonFinite { sample, axis } => Rejection::NonFinite {
                    sample: clock.locate(sample).0,
                    axis,
                },
                Rejection::Clipped { sample, axis } => Rejection::Clipped {
                    sample: clock.locate(sample).0,
                    axis,
                },
                ref other => other.clone(),
            };
            format!("bad samples begin: {reason}")
        }
        MonitorEvent::BadSamplesEnded {
            first_sample,
            samples,
        } => format!(
            "bad samples from sample {} end after {samples} sample(s)",
            clock.locate(*first_sample).0
        ),
    }
}

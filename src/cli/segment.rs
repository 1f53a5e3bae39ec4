use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use rlcnn::core::files::{PathGuard, PendingFile};
use rlcnn::core::model::{AXES, WINDOW_SAMPLES};
use rlcnn::pipeline::collisions::{Collision, CollisionScanner, ScanReport};
use rlcnn::pipeline::npy::NpyStreamWriter;
use rlcnn::pipeline::resample::{AtModelRate, RecordingOptions};
use rlcnn::pipeline::segment::DetectorParams;
use rlcnn::{Error, ModelWeights};

use super::inputs::{self, Inputs};
use super::own_outputs::INDEX_COLUMNS;
use super::recording_args::{DetectorArgs, RecordingArgs};
use super::{EXIT_INPUTS_FAILED, EXIT_REJECTED};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Recordings: CSV (header with t, ax, ay, az, gx, gy, gz), NPY [T, 6],
    /// MCAP, .db3 or a rosbag2 folder, Parquet or Arrow IPC; a folder means every
    /// recording in it (any case), in name order, hidden files and the run's
    /// own outputs left out.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Windows out: NPY [N, 400, 6], raw (unnormalized) values.
    #[arg(long)]
    output: PathBuf,
    /// Index out (CSV): one row per detected collision, in input order
    /// (`-`: standard output).
    #[arg(long, value_parser = super::process::output_path)]
    index: PathBuf,
    /// Take the sample rate and pre-trigger length from these weights.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Samples before the onset in each window (default: the weights', else 30).
    #[arg(long, value_parser = clap::value_parser!(u64).range(0..WINDOW_SAMPLES as u64))]
    pre_trigger_samples: Option<u64>,
    #[command(flatten)]
    recording: RecordingArgs,
    #[command(flatten)]
    detector: DetectorArgs,
}

/// The two outputs, written as collisions are found: windows to a streamed
/// NPY whose count is patched in at the end, rows to the index.
struct Outputs {
    windows: NpyStreamWriter<std::io::BufWriter<std::fs::File>>,
    index: csv::Writer<std::io::BufWriter<std::fs::File>>,
    windows_path: PathBuf,
    index_path: PathBuf,
}

impl Outputs {
    fn row(&mut self, fields: [String; 5]) -> rlcnn::Result<()> {
        self.index
            .write_record(fields)
            .map_err(|e| csv_error(&self.index_path, e))
    }
}

fn csv_error(path: &Path, e: csv::Error) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    }
}

/// Why segmenting a file stopped: its input (the run goes on with the next
/// file), or an output (the run stops).
enum FileError {
    Input(Error),
    Fatal(Error),
}

/// Streams one recording's collisions into the outputs, counting those that
/// got no window in `rejected`. A file failing part-way keeps the rows of the
/// collisions before the failure.
fn segment_file(
    file: &Path,
    options: &RecordingOptions,
    model_rate_hz: f64,
    params: DetectorParams,
    pre_trigger_samples: usize,
    out: &mut Outputs,
    rejected: &mut usize,
) -> Result<ScanReport, FileError> {
    use FileError::{Fatal, Input};
    let recording = AtModelRate::open(file, options, model_rate_hz).map_err(Input)?;
    let mut scanner =
        CollisionScanner::new(recording, params, pre_trigger_samples).map_err(Input)?;
    let source = file.display().to_string();
    while let Some(collisions) = scanner.next_collisions(1 << 16).map_err(Input)? {
        for Collision {
            onset_sample,
            onset_time_s,
            window,
        } in collisions
        {
            let (number, status) = match window {
                Ok(w) => {
                    let number = out.windows.rows().to_string();
                    out.windows.write_row(w.values()).map_err(|e| {
                        Fatal(Error::Io {
                            path: out.windows_path.clone(),
                            source: e,
                        })
                    })?;
                    (number, "ok".to_string())
                }
                Err(reason) => {
                    *rejected += 1;
                    (String::new(), reason.to_string())
                }
            };
            out.row([
                number,
                source.clone(),
                onset_sample.to_string(),
                format!("{onset_time_s:.6}"),
                status,
            ])
            .map_err(Fatal)?;
        }
    }
    Ok(scanner.report().clone())
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    // Every path is checked before any work.
    let mut guard = PathGuard::default();
    if let Some(w) = &args.weights {
        guard.input("--weights", w)?;
    }
    guard.output("--output", &args.output)?;
    guard.output("--index", &args.index)?;
    let Inputs { files, notes } = inputs::expand(&args.inputs, &mut guard)?;
    if files.is_empty() {
        return Err(Error::InvalidArgument(
            "no input files (a folder holds no .csv or .npy)".into(),
        ));
    }
    let params = args.detector.params()?;
    let meta = args
        .weights
        .as_ref()
        .map(ModelWeights::load)
        .transpose()?
        .map(|w| w.metadata);
    let model_rate_hz = meta
        .as_ref()
        .map_or(rlcnn::core::model::SAMPLE_RATE_HZ, |m| m.sample_rate_hz);
    let options = args.recording.options(model_rate_hz)?;
    // Recordings must be at the model's rate (or be resampled to it); NPY
    // recordings are taken to be at --rate-hz.
    let pre = args
        .pre_trigger_samples
        .map(|p| p as usize)
        .or(meta.as_ref().map(|m| m.pre_trigger_samples))
        .unwrap_or(30);
    for note in &notes {
        eprintln!("note: {note}");
    }
    if let Some(note) = args.recording.rate_note(&files) {
        eprintln!("note: {note}");
    }

    let windows_file = PendingFile::create(&args.output)?;
    if !windows_file.is_seekable() {
        return Err(Error::InvalidArgument(format!(
            "--output {}: the windows NPY is streamed and its row count patched into the \
             header at the end, which needs a file or device it can seek in, not a FIFO \
             or terminal; write it to a file",
            args.output.display()
        )));
    }
    let index_file = PendingFile::create(&args.index)?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e| Error::Io { path, source: e }
    };
    let mut out = Outputs {
        windows: NpyStreamWriter::new(
            windows_file.writer()?,
            &[WINDOW_SAMPLES as u64, AXES as u64],
        )
        .map_err(io(&args.output))?,
        index: csv::Writer::from_writer(index_file.writer()?),
        windows_path: args.output.clone(),
        index_path: args.index.clone(),
    };
    out.row(INDEX_COLUMNS.map(String::from))?;
    let (mut rejected, mut failed) = (0usize, Vec::new());
    let mut short = 0usize;
    for file in &files {
        match segment_file(
            file,
            &options,
            model_rate_hz,
            params,
            pre,
            &mut out,
            &mut rejected,
        ) {
            Ok(report) => {
                if let Some(note) = report.too_short_note(file) {
                    eprintln!("note: {note}");
                    short += 1;
                }
            }
            Err(FileError::Fatal(e)) => return Err(e),
            Err(FileError::Input(e)) => {
                eprintln!("input failed: {e}");
                failed.push(e);
            }
        }
    }
    if failed.len() == files.len() && out.windows.rows() + rejected as u64 == 0 {
        // Nothing was read: nothing is written, and earlier outputs stay.
        // (A file that failed part-way keeps the rows of the collisions
        // before the failure, and the run ends with exit code 4.)
        return Err(Error::InvalidArgument(format!(
            "no input could be read ({} failed); nothing was written",
            failed.len()
        )));
    }
    let windows = out.windows.rows();
    let Outputs {
        windows: npy,
        index: mut index_csv,
        ..
    } = out;
    npy.finish()
        .and_then(|mut w| w.flush())
        .map_err(io(&args.output))?;
    index_csv.flush().map_err(io(&args.index))?;
    drop(index_csv);
    // The index last: an index never points into windows that are not there.
    windows_file.commit()?;
    index_file.commit()?;
    eprintln!(
        "{} file(s): {windows} window(s) written to {}, {rejected} collision(s) without a whole window, {} file(s) failed{}",
        files.len(),
        args.output.display(),
        failed.len(),
        if short > 0 { format!(", {short} too short to hold a collision") } else { String::new() }
    );
    Ok(if !failed.is_empty() {
        ExitCode::from(EXIT_INPUTS_FAILED)
    } else if rejected > 0 {
        ExitCode::from(EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}

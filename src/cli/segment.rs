use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use rlcnn::input::write_npy_windows;
use rlcnn::recording::CsvColumns;
use rlcnn::resample::AtModelRate;
use rlcnn::segment::{DetectorParams, Segmenter};
use rlcnn::{Error, ModelWeights};

use super::EXIT_REJECTED;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Recordings: CSV (header with t, ax, ay, az, gx, gy, gz) or NPY [T, 6];
    /// a folder means every .csv and .npy in it, in name order.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Windows out: NPY [N, 400, 6], raw (unnormalized) values.
    #[arg(long)]
    output: PathBuf,
    /// Index out (CSV): one row per detected collision, in input order.
    #[arg(long)]
    index: PathBuf,
    /// Take the sample rate and pre-trigger length from these weights.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Sample rate of NPY recordings and the rate every recording must have
    /// (default: the weights', else 1500).
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Samples before the onset in each window (default: the weights', else 30).
    #[arg(long)]
    pre_trigger_samples: Option<usize>,
    /// Resample recordings at another rate to the model's (see the README).
    #[arg(long)]
    resample: bool,
    /// CSV column names, NAME=COLUMN pairs, e.g. t=time,ax=acc_x.
    #[arg(long, default_value = "")]
    columns: String,
    /// Onset threshold in robust noise scales.
    #[arg(long, default_value_t = DetectorParams::default().threshold_k)]
    threshold_k: f64,
    /// Samples in the running mean the deviation is measured from.
    #[arg(long, default_value_t = DetectorParams::default().baseline_samples)]
    baseline_samples: usize,
    /// Samples after an onset during which no other onset is taken.
    #[arg(long, default_value_t = DetectorParams::default().refractory_samples)]
    refractory_samples: usize,
    /// Samples per block over which the noise scale is estimated.
    #[arg(long, default_value_t = DetectorParams::default().noise_block_samples)]
    noise_block_samples: usize,
}

/// Expands folders into their .csv and .npy files, sorted by name.
pub fn expand_inputs(inputs: &[PathBuf]) -> rlcnn::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(|e| Error::Io {
                    path: input.clone(),
                    source: e,
                })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("csv" | "npy")))
                .collect();
            found.sort();
            files.extend(found);
        } else {
            files.push(input.clone());
        }
    }
    Ok(files)
}

type Cut = (usize, f64, Result<rlcnn::Window, rlcnn::Rejection>);

/// Streams one recording through the segmenter: (onset in the file's own
/// samples, onset time, window or reason) per collision.
fn segment_file(
    file: &Path,
    columns: &CsvColumns,
    rate_hz: f64,
    resample: bool,
    params: DetectorParams,
    pre_trigger_samples: usize,
) -> rlcnn::Result<Vec<Cut>> {
    let mut recording = AtModelRate::open(file, columns, rate_hz, rate_hz, resample)?;
    let mut segmenter = Segmenter::new(params, pre_trigger_samples);
    let mut segments = Vec::new();
    let mut chunk = Vec::new();
    loop {
        chunk.clear();
        if recording.source.read_chunk(1 << 16, &mut chunk)? == 0 {
            break;
        }
        segments.extend(segmenter.push(&chunk));
    }
    segments.extend(segmenter.finish());
    Ok(segments
        .into_iter()
        .map(|s| {
            let (onset_sample, onset_time_s) = recording.clock.locate(s.onset_sample);
            (onset_sample, onset_time_s, s.window)
        })
        .collect())
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let meta = args
        .weights
        .as_ref()
        .map(ModelWeights::load)
        .transpose()?
        .map(|w| w.metadata);
    let rate_hz = args
        .rate_hz
        .or(meta.as_ref().map(|m| m.sample_rate_hz))
        .unwrap_or(1500.0);
    let pre = args
        .pre_trigger_samples
        .or(meta.as_ref().map(|m| m.pre_trigger_samples))
        .unwrap_or(30);
    if pre >= rlcnn::model::WINDOW_SAMPLES || !rate_hz.is_finite() || rate_hz <= 0.0 {
        return Err(Error::InvalidArgument(
            "--pre-trigger-samples must be < 400 and --rate-hz > 0".into(),
        ));
    }
    let columns = CsvColumns::with_mapping(&args.columns)?;
    let params = DetectorParams {
        threshold_k: args.threshold_k,
        baseline_samples: args.baseline_samples,
        refractory_samples: args.refractory_samples,
        noise_block_samples: args.noise_block_samples,
        ..DetectorParams::default()
    };
    let files = expand_inputs(&args.inputs)?;
    let mut windows = Vec::new();
    let mut index = csv::Writer::from_writer(Vec::new());
    let csv_err = |e: csv::Error| Error::InvalidArgument(format!("writing the index: {e}"));
    index
        .write_record(["window", "source", "onset_sample", "onset_time_s", "status"])
        .map_err(csv_err)?;
    let (mut rejected, mut failed) = (0usize, 0usize);
    for file in &files {
        let segments = match segment_file(file, &columns, rate_hz, args.resample, params, pre) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("skipped: {e}");
                failed += 1;
                continue;
            }
        };
        for (onset_sample, time_s, window) in segments {
            let source = file.display().to_string();
            let time = format!("{time_s:.6}");
            let onset = onset_sample.to_string();
            match window {
                Ok(w) => {
                    index
                        .write_record([windows.len().to_string(), source, onset, time, "ok".into()])
                        .map_err(csv_err)?;
                    windows.push(w);
                }
                Err(reason) => {
                    rejected += 1;
                    index
                        .write_record([String::new(), source, onset, time, reason.to_string()])
                        .map_err(csv_err)?;
                }
            }
        }
    }
    let index_bytes = index
        .into_inner()
        .map_err(|e| Error::InvalidArgument(format!("writing the index: {e}")))?;
    write_npy_windows(&args.output, &windows)?;
    std::fs::File::create(&args.index)
        .and_then(|mut f| f.write_all(&index_bytes))
        .map_err(|e| Error::Io {
            path: args.index.clone(),
            source: e,
        })?;
    eprintln!(
        "{} file(s): {} window(s) written to {}, {rejected} collision(s) without a whole window, {failed} file(s) failed",
        files.len(),
        windows.len(),
        args.output.display()
    );
    Ok(if rejected + failed > 0 {
        ExitCode::from(EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}

use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::research::synth::{self, SynthParams};
use rlcnn::Error;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Folder for layout.toml, windows.npy, labels.csv, dataset.json and recordings/
    /// (the data-set format of docs/src/datasets.md).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = SynthParams::default().seed)]
    seed: u64,
    /// Trials per collision point (48 points); 118 gives the paper's size (1 to 100 000).
    #[arg(long, default_value_t = SynthParams::default().trials_per_point as u32,
          value_parser = clap::value_parser!(u32).range(1..=100_000))]
    trials_per_point: u32,
    /// Every generator parameter from a JSON file (as in dataset.json's
    /// "params"); --seed and --trials-per-point still apply on top.
    #[arg(long)]
    params: Option<PathBuf>,
    /// Do not write the trial recordings (CSV), only the segmented data set.
    #[arg(long)]
    no_recordings: bool,
    /// Draw one window per region (the outermost point's first trial) as PNG
    /// (needs `--features figures`).
    #[arg(long)]
    picture: Option<PathBuf>,
}

#[cfg(feature = "figures")]
fn draw(path: &std::path::Path, set: &synth::DataSet) -> rlcnn::Result<()> {
    let panels: Vec<(String, &rlcnn::Window)> = (0..synth::REGIONS)
        .filter_map(|r| {
            let point = r * synth::POINTS_PER_REGION + synth::POINTS_PER_REGION - 1;
            set.examples
                .iter()
                .find(|e| e.point == point)
                .map(|e| (format!("{} p{point}", e.region), &e.window))
        })
        .collect();
    rlcnn::research::plot::windows_png(
        path,
        &panels,
        4,
        rlcnn::research::plot::SignalAxes::SYNTHETIC,
    )
}

#[cfg(not(feature = "figures"))]
fn draw(_path: &std::path::Path, _set: &synth::DataSet) -> rlcnn::Result<()> {
    unreachable!("run() refuses --picture without the figures feature")
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    if args.picture.is_some() && !cfg!(feature = "figures") {
        // Refused before anything is generated, not after.
        return Err(Error::InvalidArgument(
            "--picture needs an rlcnn built with `--features figures`".into(),
        ));
    }
    let mut params = match &args.params {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
                path: path.clone(),
                source: e,
            })?;
            serde_json::from_str(&text).map_err(|e| Error::InvalidInput {
                path: path.clone(),
                reason: format!("not generator parameters: {e}"),
            })?
        }
        None => SynthParams::default(),
    };
    params.seed = args.seed;
    params.trials_per_point = args.trials_per_point as usize;
    if params.pre_trigger_samples >= rlcnn::core::model::WINDOW_SAMPLES {
        return Err(Error::InvalidArgument(format!(
            "{}: pre_trigger_samples must be below {}",
            args.params
                .as_ref()
                .map_or("--params".into(), |p| p.display().to_string()),
            rlcnn::core::model::WINDOW_SAMPLES
        )));
    }
    let recordings = args.out.join("recordings");
    if !args.no_recordings {
        std::fs::create_dir_all(&recordings).map_err(|e| Error::Io {
            path: recordings.clone(),
            source: e,
        })?;
    }
    let progress = indicatif::ProgressBar::new((synth::POINTS * params.trials_per_point) as u64);
    // Each recording is hashed as written, so the manifest says what the
    // windows were cut from.
    let mut sources = Vec::new();
    let set = synth::generate(&params, |trial| {
        progress.inc(1);
        if args.no_recordings {
            return Ok(());
        }
        let name = synth::trial_recording_path(trial.point, trial.trial);
        let path = args.out.join(&name);
        synth::write_recording_csv(&path, &trial.recording)?;
        sources.push(rlcnn::research::dataset::sha256_of_file(&path, &name)?);
        Ok(())
    })?;
    progress.finish_and_clear();
    let manifest = rlcnn::research::dataset::write(&args.out, &params, &set, sources)?;
    if let Some(picture) = &args.picture {
        draw(picture, &set)?;
    }
    eprintln!(
        "{} windows from {} trials ({} dropped: not exactly one whole window) in {}",
        manifest.windows,
        synth::POINTS * params.trials_per_point,
        manifest.dropped_trials,
        args.out.display()
    );
    for c in &manifest.cases {
        eprintln!(
            "case {}: {} zero-shot windows (points {}), {} collision-point windows",
            c.case,
            c.test_windows,
            c.points.join(" "),
            c.other_windows
        );
    }
    Ok(ExitCode::SUCCESS)
}

//! Options of `score` and `segment` for continuous recordings: how to read
//! them, and the collision detector.

use rlcnn::pipeline::recording::{
    CsvColumns, CsvFormat, McapOptions, TimeSource, TimeUnit, DEFAULT_MAX_GAP_PERIODS,
};
use rlcnn::pipeline::resample::RecordingOptions;
use rlcnn::pipeline::segment::DetectorParams;

use super::ranges;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TimeUnitArg {
    S,
    Ms,
    Us,
    Ns,
}

impl From<TimeUnitArg> for TimeUnit {
    fn from(u: TimeUnitArg) -> Self {
        match u {
            TimeUnitArg::S => TimeUnit::Seconds,
            TimeUnitArg::Ms => TimeUnit::Milliseconds,
            TimeUnitArg::Us => TimeUnit::Microseconds,
            TimeUnitArg::Ns => TimeUnit::Nanoseconds,
        }
    }
}

/// How recordings are read.
#[derive(clap::Args, Debug, Clone)]
pub struct RecordingArgs {
    /// Sample rate of NPY recordings, Hz (default: the weights' rate, else 1500).
    #[arg(long, value_parser = ranges::rate_hz)]
    pub rate_hz: Option<f64>,
    /// Resample recordings at another rate (1/16 to 16 times the model's) to
    /// the model's (Kaiser-windowed sinc, anti-aliased; see docs/src/recordings.md).
    /// Without it such a recording fails.
    #[arg(long)]
    pub resample: bool,
    /// CSV column names, NAME=COLUMN pairs, e.g. t=time,ax=acc_x.
    #[arg(long, default_value = "")]
    pub columns: String,
    /// Unit of the CSV time column.
    #[arg(long, value_enum, default_value_t = TimeUnitArg::S)]
    pub time_unit: TimeUnitArg,
    /// A time step longer than this many sample periods is a gap: the
    /// recording is split there and each part segmented on its own.
    #[arg(long, default_value_t = DEFAULT_MAX_GAP_PERIODS, value_parser = ranges::gap_periods)]
    pub max_gap_periods: f64,
    /// The topic of a ROS 2 recording: an MCAP or .db3 file or a rosbag2
    /// folder (default: its one sensor_msgs/msg/Imu topic).
    #[arg(long)]
    pub topic: Option<String>,
    /// Time of each ROS 2 sample: the message's header stamp, or when the
    /// recorder received it (the MCAP log time, a .db3 bag's timestamp).
    #[arg(long, value_enum, default_value_t = TimeSourceArg::Header)]
    pub time_source: TimeSourceArg,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TimeSourceArg {
    Header,
    Log,
}

impl RecordingArgs {
    /// A note when `--rate-hz` was given and some of `files` are recordings
    /// with a time per sample, whose rate comes from their stamps instead.
    pub fn rate_note(&self, files: &[std::path::PathBuf]) -> Option<String> {
        let rate = self.rate_hz?;
        let stamped: Vec<_> = files
            .iter()
            .filter(|f| !rlcnn::pipeline::recording::has_extension(f, "npy"))
            .collect();
        let first = stamped.first()?;
        Some(format!(
            "--rate-hz {rate} is the rate of NPY recordings only; {}{} take(s) the rate of their own time stamps",
            first.display(),
            match stamped.len() {
                1 => String::new(),
                n => format!(" and {} other input(s)", n - 1),
            }
        ))
    }

    pub fn options(&self, default_rate_hz: f64) -> rlcnn::Result<RecordingOptions> {
        Ok(RecordingOptions {
            csv: CsvFormat {
                columns: CsvColumns::with_mapping(&self.columns)?,
                time_unit: self.time_unit.into(),
                max_gap_periods: self.max_gap_periods,
            },
            npy_rate_hz: self.rate_hz.unwrap_or(default_rate_hz),
            resample: self.resample,
            mcap: McapOptions {
                topic: self.topic.clone(),
                time_source: match self.time_source {
                    TimeSourceArg::Header => TimeSource::Header,
                    TimeSourceArg::Log => TimeSource::Log,
                },
            },
        })
    }
}

/// The collision detector's parameters (docs/src/recordings.md, "Detector").
#[derive(clap::Args, Debug, Clone)]
pub struct DetectorArgs {
    /// Onset threshold in robust noise scales (3 to 10000).
    #[arg(long, default_value_t = DetectorParams::default().threshold_k, value_parser = ranges::threshold_k)]
    pub threshold_k: f64,
    /// Samples in the running mean the deviation is measured from.
    #[arg(long, default_value_t = DetectorParams::default().baseline_samples as u64,
          value_parser = clap::value_parser!(u64).range(1..=DetectorParams::MAX_SAMPLES as u64))]
    pub baseline_samples: u64,
    /// Samples after an onset during which no other onset is taken.
    #[arg(long, default_value_t = DetectorParams::default().refractory_samples as u64,
          value_parser = clap::value_parser!(u64).range(1..=DetectorParams::MAX_SAMPLES as u64))]
    pub refractory_samples: u64,
    /// Samples per block over which the noise scale is estimated.
    #[arg(long, default_value_t = DetectorParams::default().noise_block_samples as u64,
          value_parser = clap::value_parser!(u64).range(rlcnn::core::model::WINDOW_SAMPLES as u64..=DetectorParams::MAX_SAMPLES as u64))]
    pub noise_block_samples: u64,
}

impl DetectorArgs {
    pub fn params(&self) -> rlcnn::Result<DetectorParams> {
        let params = DetectorParams {
            threshold_k: self.threshold_k,
            baseline_samples: self.baseline_samples as usize,
            refractory_samples: self.refractory_samples as usize,
            noise_block_samples: self.noise_block_samples as usize,
            ..DetectorParams::default()
        };
        params.validate()?;
        Ok(params)
    }
}

//! Continuous IMU recordings: CSV with a header (`csv_source.rs`), or NPY `[T, 6]`,
//! read as [`SampleSource`]s a chunk at a time. Depends on [`crate::core`]
//! and [`crate::pipeline::npy`].
//!
//! Units are whatever the model was trained on; rlcnn's own generator and
//! defaults use acceleration in m/s² and angular rate in rad/s, time in seconds.

use std::path::{Path, PathBuf};

use crate::core::model::AXES;
use crate::error::{Error, Result};

mod csv_source;
pub use csv_source::*;
#[cfg(feature = "mcap")]
mod mcap_source;
#[cfg(feature = "mcap")]
pub use mcap_source::*;
#[cfg(feature = "mcap")]
mod ros_bag;
#[cfg(feature = "mcap")]
pub use ros_bag::*;
#[cfg(feature = "rosbag2-sqlite")]
mod sqlite_source;
#[cfg(feature = "rosbag2-sqlite")]
pub use sqlite_source::*;
#[cfg(feature = "parquet")]
mod table_source;
#[cfg(feature = "parquet")]
pub use table_source::*;
mod timed;
pub use timed::*;

/// Which clock gives a sample its time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TimeSource {
    /// The message's `header.stamp` (when the IMU sampled).
    #[default]
    Header,
    /// The time the recorder received the message: the MCAP log time, the
    /// sqlite3 storage's `timestamp` column.
    Log,
}

/// How ROS 2 recordings are read.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct McapOptions {
    /// The topic; `None`: the one `sensor_msgs/msg/Imu` topic.
    pub topic: Option<String>,
    /// Which clock gives each sample its time.
    pub time_source: TimeSource,
}

/// Whether `path` names a Parquet or Arrow IPC recording, by extension.
#[cfg(not(feature = "parquet"))]
pub fn is_table_recording(path: &Path) -> bool {
    ["parquet", "arrow", "arrows", "feather", "ipc"]
        .iter()
        .any(|e| has_extension(path, e))
}

/// Whether `path` is a ROS 2 recording: an `.mcap` file, a `.db3` file
/// (rosbag2's sqlite3 storage) or a rosbag2 folder.
pub fn is_ros_recording(path: &Path) -> bool {
    has_extension(path, "mcap")
        || has_extension(path, "db3")
        || (path.is_dir() && path.join("metadata.yaml").is_file())
}

/// One recording: samples at a fixed rate, axis order ax, ay, az, gx, gy, gz.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    /// The file it was read from.
    pub source: PathBuf,
    /// Samples per second.
    pub sample_rate_hz: f64,
    /// Time of sample 0, seconds (0 when the file has no time column).
    pub start_time_s: f64,
    /// The samples, in order.
    pub samples: Vec<[f32; AXES]>,
}

impl Recording {
    /// Samples held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether it holds no sample.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Time of sample `i`, seconds.
    pub fn time_s(&self, i: usize) -> f64 {
        self.start_time_s + i as f64 / self.sample_rate_hz
    }
}

/// Relative tolerance between the rate a time column shows and the expected one.
pub const RATE_TOLERANCE: f64 = 0.01;

/// The largest resampling ratio either way (`--resample`, see
/// [`crate::pipeline::resample`]). Beyond it a recording is not a
/// resampling job but a mistake (a time column in ms or ns, a wrong
/// `--rate-hz`): 10⁹× up-sampling would run for days.
pub const MAX_RATIO: f64 = 16.0;

/// Whether input rate / output rate `ratio` is within 1/[`MAX_RATIO`] to [`MAX_RATIO`].
pub fn ratio_in_range(ratio: f64) -> bool {
    ratio.is_finite() && (1.0 / MAX_RATIO..=MAX_RATIO).contains(&ratio)
}

/// The input rates that can be resampled to `output_rate_hz`.
pub fn rate_range(output_rate_hz: f64) -> (f64, f64) {
    (output_rate_hz / MAX_RATIO, output_rate_hz * MAX_RATIO)
}

pub use crate::core::window::Sample;

/// Where a continuous run of samples starts in its recording: the first run
/// at sample 0, a later one after each gap in the time column.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunStart {
    /// The file's own sample number (0-based data row) of the run's first sample.
    pub first_sample: usize,
    /// Its time, seconds.
    pub time_s: f64,
}

/// A recording read a chunk at a time, so a file of any length streams
/// through segmentation in bounded memory.
pub trait SampleSource: Send {
    /// The file the samples come from.
    fn source(&self) -> &Path;
    /// Samples per second.
    fn sample_rate_hz(&self) -> f64;
    /// Time of sample 0, seconds.
    fn start_time_s(&self) -> f64;
    /// Appends up to `max` samples of the current run to `out` and returns
    /// how many: 0 at the end of the run.
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize>;
    /// [`SampleSource::read_chunk`], also appending each sample's recorded
    /// time (seconds, on the file's own clock) to `times`. A source without
    /// a time per sample (NPY) appends none: its samples lie at the nominal
    /// rate from the run's start ([`StampTrack`] fills them in).
    fn read_chunk_timed(
        &mut self,
        max: usize,
        out: &mut Vec<Sample>,
        times: &mut Vec<f64>,
    ) -> Result<usize> {
        let _ = times;
        self.read_chunk(max, out)
    }
    /// After [`SampleSource::read_chunk`] returned 0: where the next run starts
    /// when a gap in time ended the last one (reading then goes on with it),
    /// or `None` at the end of the recording. Sources without a time column
    /// have one run.
    fn next_run(&mut self) -> Result<Option<RunStart>> {
        Ok(None)
    }
    /// For a source told where a shard's part ends: the first sample whose
    /// record starts at or after that byte, once reading has got there.
    fn sample_at_byte(&self) -> Option<usize> {
        None
    }
}

impl<S: SampleSource + ?Sized> SampleSource for Box<S> {
    fn source(&self) -> &Path {
        (**self).source()
    }
    fn sample_rate_hz(&self) -> f64 {
        (**self).sample_rate_hz()
    }
    fn start_time_s(&self) -> f64 {
        (**self).start_time_s()
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize> {
        (**self).read_chunk(max, out)
    }
    fn read_chunk_timed(
        &mut self,
        max: usize,
        out: &mut Vec<Sample>,
        times: &mut Vec<f64>,
    ) -> Result<usize> {
        (**self).read_chunk_timed(max, out, times)
    }
    fn next_run(&mut self) -> Result<Option<RunStart>> {
        (**self).next_run()
    }
    fn sample_at_byte(&self) -> Option<usize> {
        (**self).sample_at_byte()
    }
}

/// An NPY `[T, 6]` recording (f32 or f64, C order) taken at a known rate,
/// streamed a chunk at a time. Its size is checked against the header at open.
pub struct NpySource {
    npy: crate::pipeline::npy::NpyArray,
    sample_rate_hz: f64,
    values: Vec<f32>,
}

impl NpySource {
    /// Opens an NPY `[T, 6]` recording sampled at `sample_rate_hz`.
    pub fn open(path: &Path, sample_rate_hz: f64) -> Result<Self> {
        if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "{}: the sample rate must be a positive number of Hz, not {sample_rate_hz}",
                path.display()
            )));
        }
        let npy = crate::pipeline::npy::NpyArray::open(path, "samples", |shape| {
            (shape.len() == 2 && shape[1] == AXES as u64)
                .then_some(())
                .ok_or_else(|| format!("expected [T, {AXES}] (samples × axes)"))
        })?;
        Ok(NpySource {
            npy,
            sample_rate_hz,
            values: Vec::new(),
        })
    }
}

impl NpySource {
    /// Where the samples start in the file and the bytes of one sample.
    pub fn layout(&self) -> (u64, u64) {
        (
            self.npy.data_offset(),
            AXES as u64 * self.npy.dtype.item_bytes(),
        )
    }

    /// Goes on reading from sample `sample`.
    pub fn seek_sample(&mut self, sample: usize) -> Result<()> {
        self.npy.seek_value(sample as u64 * AXES as u64)
    }
}

impl SampleSource for NpySource {
    fn source(&self) -> &Path {
        &self.npy.path
    }
    fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }
    fn start_time_s(&self) -> f64 {
        0.0
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize> {
        let n = (max as u64).min(self.npy.remaining() / AXES as u64) as usize;
        self.values.clear();
        self.npy.read_values(n * AXES, &mut self.values)?;
        out.extend(
            self.values
                .chunks_exact(AXES)
                .map(|v| std::array::from_fn(|a| v[a])),
        );
        Ok(n)
    }
}

/// Opens a recording by extension (case-insensitive): `.npy` at
/// `npy_rate_hz`, anything else as CSV.
pub fn open_recording(
    path: &Path,
    format: &CsvFormat,
    npy_rate_hz: f64,
) -> Result<Box<dyn SampleSource>> {
    Ok(if has_extension(path, "npy") {
        Box::new(NpySource::open(path, npy_rate_hz)?)
    } else {
        Box::new(CsvSource::open_with(path, format)?)
    })
}

/// Whether `path` ends in `.ext`, whatever its case (`B.CSV`, `x.Npy`).
pub fn has_extension(path: &Path, ext: &str) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case(ext))
}

/// Reads a whole source into memory. A [`Recording`] is one continuous run:
/// a gap in the time column is an error naming the sample where it is.
pub fn read_all(mut source: impl SampleSource) -> Result<Recording> {
    let mut samples = Vec::new();
    while source.read_chunk(1 << 16, &mut samples)? > 0 {}
    if let Some(run) = source.next_run()? {
        return Err(Error::input(
            source.source(),
            format!(
                "a gap in time before sample {} (t = {} s); read it as a stream (SampleSource::next_run) to keep the runs apart",
                run.first_sample, run.time_s
            ),
        ));
    }
    Ok(Recording {
        source: source.source().to_path_buf(),
        sample_rate_hz: source.sample_rate_hz(),
        start_time_s: source.start_time_s(),
        samples,
    })
}

/// Reads a whole CSV recording (see [`CsvSource`]).
pub fn read_csv(path: &Path, columns: &CsvColumns) -> Result<Recording> {
    read_all(CsvSource::open(path, columns)?)
}

/// Reads a whole NPY `[T, 6]` recording (see [`NpySource`]).
pub fn read_npy(path: &Path, sample_rate_hz: f64) -> Result<Recording> {
    read_all(NpySource::open(path, sample_rate_hz)?)
}

/// Refuses a recording whose rate is more than [`RATE_TOLERANCE`] away from
/// the model's (no resampling).
pub fn check_rate(recording: &Recording, model_rate_hz: f64) -> Result<()> {
    plan_rate(
        &recording.source,
        recording.sample_rate_hz,
        model_rate_hz,
        false,
        None,
    )
    .map(|_| ())
}

/// Whether a recording at `rate_hz` can be used by a model at
/// `model_rate_hz`: as it is (within [`RATE_TOLERANCE`]: `Ok(false)`), or
/// resampled when `resample` allows it and the ratio is within
/// [`MAX_RATIO`] either way (`Ok(true)`). Otherwise the
/// error says what would work, and only that: a time unit under which the
/// time column gives a usable rate (when `time_unit` says which one the
/// column was read in), `--resample`, or nothing.
pub fn plan_rate(
    source: &Path,
    rate_hz: f64,
    model_rate_hz: f64,
    resample: bool,
    time_unit: Option<TimeUnit>,
) -> Result<bool> {
    let usable = |rate: f64| -> Option<bool> {
        let ratio = rate / model_rate_hz;
        if (ratio - 1.0).abs() <= RATE_TOLERANCE {
            Some(false)
        } else if ratio_in_range(ratio) {
            Some(true)
        } else {
            None
        }
    };
    let as_is = usable(rate_hz);
    match as_is {
        Some(false) => return Ok(false),
        Some(true) if resample => return Ok(true),
        _ => {}
    }
    let mut msg = format!(
        "sampled at {} Hz, the model at {model_rate_hz} Hz",
        fmt_rate(rate_hz)
    );
    // A time column in another unit shifts the rate by a power of 1 000;
    // name the unit under which it would work, nearest the model's rate.
    let other_unit = time_unit.and_then(|current| {
        TimeUnit::ALL
            .into_iter()
            .filter(|u| *u != current)
            .filter_map(|u| {
                // Read in `current`, a step of x units was taken as x·current
                // seconds; in `u` it is x·u seconds.
                let rate = rate_hz * current.seconds() / u.seconds();
                usable(rate).map(|needs_resample| (u, rate, needs_resample))
            })
            .min_by(|a, b| {
                let off = |r: f64| (r / model_rate_hz).ln().abs();
                off(a.1).total_cmp(&off(b.1))
            })
    });
    if let Some((unit, rate, needs_resample)) = other_unit {
        msg += &format!(
            "; the time column looks like {} (that gives {} Hz): pass --time-unit {}{}",
            unit_name(unit),
            fmt_rate(rate),
            unit.as_str(),
            if needs_resample { " --resample" } else { "" }
        );
    } else if as_is == Some(true) {
        msg += "; pass --resample to resample it to the model's rate";
    } else {
        let (lo, hi) = rate_range(model_rate_hz);
        msg += &format!(
            "; --resample handles {} to {} Hz (1/{max} to {max} times the model's rate), so this recording cannot be used{}",
            fmt_rate(lo),
            fmt_rate(hi),
            if time_unit.is_some() {
                " (check the time column's unit: --time-unit s|ms|us|ns)"
            } else {
                " (check --rate-hz)"
            },
            max = MAX_RATIO
        );
    }
    Err(Error::input(source, msg))
}

fn unit_name(unit: TimeUnit) -> &'static str {
    match unit {
        TimeUnit::Seconds => "seconds",
        TimeUnit::Milliseconds => "milliseconds",
        TimeUnit::Microseconds => "microseconds",
        TimeUnit::Nanoseconds => "nanoseconds",
    }
}

/// A rate with enough digits to tell 1.5 mHz from 0 (`{:.3}` printed 0.000).
fn fmt_rate(hz: f64) -> String {
    if hz != 0.0 && hz.abs() < 0.1 {
        format!("{hz:.3e}")
    } else {
        format!("{hz:.3}")
    }
}

pub use crate::pipeline::shard::Shard;

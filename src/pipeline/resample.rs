//! Resampling a recording to the model's rate (`--resample`).
//!
//! The filter: a Kaiser-windowed sinc (β = 8, about −80 dB stop band) with its
//! cut-off at 0.45 × the lower of the two rates, so everything above the
//! output's Nyquist frequency is removed before it can alias (at 1 500 Hz out:
//! flat to about 600 Hz, stop band from 750 Hz). It spans 12 zero crossings
//! either side of each output sample, its taps are normalized to a DC gain of
//! exactly 1 (gravity stays 9.81), and the recording's first and last samples
//! are repeated beyond its ends, so the ends show no step a detector would take
//! for a collision. Output sample `n` lies at input position
//! `n × in_rate / out_rate` (in_rate as measured at open), and its time is the
//! input's recorded time there, interpolated between the two input samples
//! around it (for a time stamp per sample; NPY: the nominal rate).

use std::collections::VecDeque;
use std::path::Path;

use crate::error::{Error, Result};
use crate::pipeline::recording::{
    rate_range, ratio_in_range, RunStart, Sample, SampleSource, MAX_RATIO,
};

const KAISER_BETA: f64 = 8.0;
const ZERO_CROSSINGS: f64 = 12.0;
const CUTOFF_FRACTION: f64 = 0.45;
/// Table points per input sample; taps are interpolated linearly between them.
const TABLE_STEPS: usize = 256;

/// Zeroth-order modified Bessel function of the first kind (power series).
fn bessel_i0(x: f64) -> f64 {
    let (mut sum, mut term, q) = (1.0, 1.0, x * x / 4.0);
    for k in 1..64 {
        term *= q / (k * k) as f64;
        sum += term;
        if term < sum * 1e-17 {
            break;
        }
    }
    sum
}

/// A source resampled to `output_rate_hz` (see the module documentation).
pub struct Resampler<S> {
    inner: S,
    ratio: f64,
    output_rate_hz: f64,
    /// Filter half-width in input samples.
    half_width: usize,
    /// The kernel at distances 0, 1/TABLE_STEPS, … half_width input samples.
    table: Vec<f64>,
    /// Input samples from absolute index `buffer_start` on, and their
    /// recorded times (seconds).
    buffer: VecDeque<Sample>,
    buffer_times: VecDeque<f64>,
    buffer_start: usize,
    /// The time of the current run's first sample: input samples without a
    /// recorded time lie at the nominal rate from it.
    run_start_s: f64,
    first: Option<Sample>,
    input_done: bool,
    input_len: usize,
    next_output: usize,
}

impl<S: SampleSource> Resampler<S> {
    /// A resampler of `inner` to `output_rate_hz`.
    pub fn new(inner: S, output_rate_hz: f64) -> Result<Self> {
        let input_rate = inner.sample_rate_hz();
        if !(input_rate.is_finite()
            && input_rate > 0.0
            && output_rate_hz.is_finite()
            && output_rate_hz > 0.0
            && ratio_in_range(input_rate / output_rate_hz))
        {
            let (lo, hi) = rate_range(output_rate_hz);
            return Err(Error::input(
                inner.source(),
                format!(
                    "cannot resample from {input_rate} Hz to {output_rate_hz} Hz: the input rate must be within {lo} to {hi} Hz (1/{MAX_RATIO} to {MAX_RATIO} times the output rate)"
                ),
            ));
        }
        // Cut-off in cycles per input sample.
        let cutoff = CUTOFF_FRACTION * input_rate.min(output_rate_hz) / input_rate;
        let half_width = (ZERO_CROSSINGS / (2.0 * cutoff)).ceil() as usize;
        let table = (0..=half_width * TABLE_STEPS)
            .map(|i| {
                let u = i as f64 / TABLE_STEPS as f64;
                let z = 2.0 * cutoff * u;
                let sinc = if z == 0.0 {
                    1.0
                } else {
                    (std::f64::consts::PI * z).sin() / (std::f64::consts::PI * z)
                };
                let r = u / half_width as f64;
                let window =
                    bessel_i0(KAISER_BETA * (1.0 - r * r).max(0.0).sqrt()) / bessel_i0(KAISER_BETA);
                sinc * window
            })
            .collect();
        Ok(Resampler {
            run_start_s: inner.start_time_s(),
            inner,
            ratio: input_rate / output_rate_hz,
            output_rate_hz,
            half_width,
            table,
            buffer: VecDeque::new(),
            buffer_times: VecDeque::new(),
            buffer_start: 0,
            first: None,
            input_done: false,
            input_len: 0,
            next_output: 0,
        })
    }

    /// The input sample index at the same instant as output sample `n`.
    pub fn input_position(&self, n: usize) -> f64 {
        n as f64 * self.ratio
    }

    fn kernel(&self, distance: f64) -> f64 {
        let x = distance.abs() * TABLE_STEPS as f64;
        let i = x as usize;
        if i + 1 >= self.table.len() {
            return 0.0;
        }
        let f = x - i as f64;
        self.table[i] * (1.0 - f) + self.table[i + 1] * f
    }

    /// Input sample `k`, the end samples repeated beyond the ends.
    fn input(&self, k: isize) -> Sample {
        if k < 0 {
            return self.first.expect("a sample was read");
        }
        let k = (k as usize).min(self.input_len - 1);
        self.buffer[k - self.buffer_start]
    }

    fn fill_to(&mut self, index: usize) -> Result<()> {
        let (mut chunk, mut times) = (Vec::new(), Vec::new());
        while !self.input_done && self.input_len <= index {
            chunk.clear();
            times.clear();
            if self
                .inner
                .read_chunk_timed(1 << 14, &mut chunk, &mut times)?
                == 0
            {
                self.input_done = true;
            }
            if self.first.is_none() {
                self.first = chunk.first().copied();
            }
            let input_rate_hz = self.ratio * self.output_rate_hz;
            times.truncate(chunk.len());
            for k in self.input_len + times.len()..self.input_len + chunk.len() {
                times.push(self.run_start_s + k as f64 / input_rate_hz);
            }
            self.input_len += chunk.len();
            self.buffer.extend(chunk.iter().copied());
            self.buffer_times.extend(times.iter().copied());
        }
        Ok(())
    }

    /// The recorded time at input position `x` (within the samples read),
    /// interpolated between the two input samples around it.
    fn time_at(&self, x: f64) -> f64 {
        let k = (x.floor() as usize).min(self.input_len - 1);
        let at = |k: usize| self.buffer_times[k - self.buffer_start];
        let f = x - k as f64;
        if f > 0.0 && k + 1 < self.input_len {
            at(k) + f * (at(k + 1) - at(k))
        } else {
            at(k)
        }
    }
}

impl<S: SampleSource> SampleSource for Resampler<S> {
    fn source(&self) -> &Path {
        self.inner.source()
    }
    /// Each run of the input is resampled on its own (the filter never
    /// reaches across a gap), its output starting at the run's first instant.
    fn next_run(&mut self) -> Result<Option<RunStart>> {
        let run = self.inner.next_run()?;
        if let Some(run) = run {
            self.run_start_s = run.time_s;
            self.buffer.clear();
            self.buffer_times.clear();
            self.buffer_start = 0;
            self.first = None;
            self.input_done = false;
            self.input_len = 0;
            self.next_output = 0;
        }
        Ok(run)
    }
    fn sample_rate_hz(&self) -> f64 {
        self.output_rate_hz
    }
    fn start_time_s(&self) -> f64 {
        self.inner.start_time_s()
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize> {
        self.read_chunk_timed(max, out, &mut Vec::new())
    }
    /// Each output sample's time is the input's recorded time at the same
    /// position, interpolated between the two input samples around it.
    fn read_chunk_timed(
        &mut self,
        max: usize,
        out: &mut Vec<Sample>,
        times: &mut Vec<f64>,
    ) -> Result<usize> {
        let hw = self.half_width as isize;
        let mut n = 0;
        while n < max {
            let x = self.input_position(self.next_output);
            let centre = x.floor() as isize;
            self.fill_to((centre + hw).max(0) as usize)?;
            // The last output lies at or before the last input sample.
            if self.input_len == 0 || x > (self.input_len - 1) as f64 {
                break;
            }
            let (mut acc, mut gain) = ([0f64; 6], 0f64);
            for k in centre - hw + 1..=centre + hw {
                let h = self.kernel(x - k as f64);
                let s = self.input(k);
                for (a, v) in acc.iter_mut().zip(s) {
                    *a += h * v as f64;
                }
                gain += h;
            }
            out.push(std::array::from_fn(|a| (acc[a] / gain) as f32));
            times.push(self.time_at(x));
            self.next_output += 1;
            n += 1;
            // Drop input no later output can reach.
            let keep_from = (centre - hw).max(0) as usize;
            while self.buffer_start < keep_from && self.buffer.len() > 1 {
                self.buffer.pop_front();
                self.buffer_times.pop_front();
                self.buffer_start += 1;
            }
        }
        Ok(n)
    }
}

/// A measured rate within this fraction of the model's (100 ppm) is the
/// model's: jittered stamps (±30 µs at 1 500 Hz) measure 20 ppm off over
/// the rate probe, and resampling by so little only low-passes the signal
/// (a 400-sample window drifts by 0.04 samples at 100 ppm).
pub const SAME_RATE: f64 = 1e-4;

/// Where model-rate sample `n` of a run lies in its input file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OnsetClock {
    /// Time of the run's first sample, seconds.
    pub start_time_s: f64,
    /// The rate the samples are at (the model's, when resampled).
    pub sample_rate_hz: f64,
    /// Input-file samples per sample (1 when not resampled).
    pub input_samples_per_sample: f64,
    /// The input file's sample number of the run's first sample.
    pub first_input_sample: usize,
}

impl OnsetClock {
    /// (the input file's sample number, time in seconds at the nominal rate
    /// from the run's start) of sample `n` of the run. The time an onset is
    /// reported at is the recorded one (see [`StampTrack`]), not this.
    ///
    /// [`StampTrack`]: crate::pipeline::recording::StampTrack
    pub fn locate(&self, n: usize) -> (usize, f64) {
        (
            self.first_input_sample + (n as f64 * self.input_samples_per_sample).round() as usize,
            self.start_time_s + n as f64 / self.sample_rate_hz,
        )
    }

    /// The clock of a later run of the same recording.
    pub fn for_run(&self, run: RunStart) -> OnsetClock {
        OnsetClock {
            start_time_s: run.time_s,
            first_input_sample: run.first_sample,
            ..*self
        }
    }
}

/// How to open a recording: CSV format, the rate of NPY recordings, and
/// whether a recording at another rate may be resampled.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordingOptions {
    /// How CSV recordings are read.
    pub csv: crate::pipeline::recording::CsvFormat,
    /// The rate of NPY recordings, which have no time column.
    pub npy_rate_hz: f64,
    /// Whether a recording at another rate is resampled (else refused).
    pub resample: bool,
    /// How ROS 2 recordings (MCAP files, rosbag2 folders) are read.
    pub mcap: crate::pipeline::recording::McapOptions,
}

/// A recording opened at the model's rate.
pub struct AtModelRate {
    /// The samples, at the model's rate.
    pub source: Box<dyn SampleSource>,
    /// To report onsets in the file's own sample numbers and time (first run;
    /// later runs: [`OnsetClock::for_run`]).
    pub clock: OnsetClock,
}

impl AtModelRate {
    /// Opens `path` (see [`crate::pipeline::recording::open_recording`]). A rate more
    /// than [`crate::pipeline::recording::RATE_TOLERANCE`] off the model's is refused
    /// unless `options.resample` and within [`MAX_RATIO`]; the error names
    /// what would work (see [`crate::pipeline::recording::plan_rate`]).
    pub fn open(path: &Path, options: &RecordingOptions, model_rate_hz: f64) -> Result<Self> {
        let source = open_any(path, options)?;
        let rate = source.sample_rate_hz();
        // Only a CSV or Parquet time column has a unit to get wrong.
        let time_unit = (!crate::pipeline::recording::has_extension(path, "npy")
            && !crate::pipeline::recording::is_ros_recording(path))
        .then_some(options.csv.time_unit);
        crate::pipeline::recording::plan_rate(
            path,
            rate,
            model_rate_hz,
            options.resample,
            time_unit,
        )?;
        // With --resample, any rate other than the model's is resampled, even
        // one within the tolerance, but not one the stamps cannot tell from
        // it (see SAME_RATE).
        let resample = options.resample && (rate / model_rate_hz - 1.0).abs() > SAME_RATE;
        let (source, input_samples_per_sample): (Box<dyn SampleSource>, f64) = if resample {
            (
                Box::new(Resampler::new(source, model_rate_hz)?),
                rate / model_rate_hz,
            )
        } else {
            (source, 1.0)
        };
        let clock = OnsetClock {
            start_time_s: source.start_time_s(),
            sample_rate_hz: source.sample_rate_hz(),
            input_samples_per_sample,
            first_input_sample: 0,
        };
        Ok(AtModelRate { source, clock })
    }
}

/// Opens a recording of any format by its name: a ROS 2 recording (`.mcap`,
/// `.db3`, a rosbag2 folder), Parquet or Arrow IPC, NPY `[T, 6]` or CSV.
fn open_any(path: &Path, options: &RecordingOptions) -> Result<Box<dyn SampleSource>> {
    use crate::pipeline::recording as rec;
    if rec::is_ros_recording(path) {
        #[cfg(feature = "mcap")]
        return rec::open_ros_recording(path, &options.mcap, options.csv.max_gap_periods);
        #[cfg(not(feature = "mcap"))]
        return Err(crate::error::Error::input(
            path,
            "a ROS 2 recording, and this build of rlcnn has no MCAP reader (build with --features mcap)",
        ));
    }
    if rec::is_table_recording(path) {
        #[cfg(feature = "parquet")]
        return Ok(Box::new(rec::open_table(path, &options.csv)?));
        #[cfg(not(feature = "parquet"))]
        return Err(crate::error::Error::input(
            path,
            "a Parquet or Arrow IPC recording, and this build of rlcnn has no reader for it (build with --features parquet)",
        ));
    }
    rec::open_recording(path, &options.csv, options.npy_rate_hz)
}

//! A recording whose samples each carry a time (MCAP messages, Parquet
//! rows): the same rules as a CSV time column, once for every such format.
//! The rate is measured over the first [`RATE_PROBE_ROWS`] samples,
//! time must be finite and increase strictly, and a step beyond
//! [`CsvFormat::max_gap_periods`] periods ends a run.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

use super::*;

/// Samples read ahead and handed out run by run, a gap ending a run: what
/// every format with a time per sample (CSV, MCAP, Parquet) shares.
#[derive(Default)]
pub(crate) struct Runs {
    /// Samples read but not handed out: (time, sample).
    pub(crate) read_ahead: VecDeque<(f64, Sample)>,
    /// Steps longer than this, seconds, are gaps.
    pub(crate) max_step_s: f64,
    /// Samples handed out so far (the next one's sample number).
    pub(crate) handed_out: usize,
    /// Time of the last sample handed out.
    pub(crate) last_handed_time_s: Option<f64>,
    /// A gap was found before the front of `read_ahead`: the run is over.
    pub(crate) run_ended: Option<RunStart>,
}

impl Runs {
    /// [`SampleSource::read_chunk`], reading samples with `next`.
    /// With `times`, each sample's time is appended to it.
    pub(crate) fn read_chunk(
        &mut self,
        max: usize,
        out: &mut Vec<Sample>,
        mut times: Option<&mut Vec<f64>>,
        next: &mut dyn FnMut() -> Result<Option<(f64, Sample)>>,
    ) -> Result<usize> {
        let mut n = 0;
        while n < max && self.run_ended.is_none() {
            if self.read_ahead.is_empty() {
                match next()? {
                    Some(row) => self.read_ahead.push_back(row),
                    None => break,
                }
            }
            let &(time_s, sample) = self.read_ahead.front().expect("filled above");
            if let Some(last) = self.last_handed_time_s {
                if time_s - last > self.max_step_s {
                    self.run_ended = Some(RunStart {
                        first_sample: self.handed_out,
                        time_s,
                    });
                    break;
                }
            }
            self.read_ahead.pop_front();
            self.last_handed_time_s = Some(time_s);
            self.handed_out += 1;
            out.push(sample);
            if let Some(times) = times.as_mut() {
                times.push(time_s);
            }
            n += 1;
        }
        Ok(n)
    }

    /// Reads ahead up to [`RATE_PROBE_ROWS`] samples with `next` and
    /// measures the period from them: the span of time over the longest
    /// stretch without a gap (no step beyond 1.5 × the median step),
    /// divided by its steps. The median step alone is biased by however
    /// the stamps were rounded (i/1500 written with 6 decimals steps by
    /// 0.000667, 500 ppm long, or by 0.000666 now and then; a clock ticking
    /// in whole nanoseconds by 0.5 ppm); the span is off by at most two
    /// roundings over thousands of steps. Jitter averages out the same way.
    /// Sets the gap threshold; returns (start time, rate). Fewer than 2
    /// samples is an error naming `path` and counting `what`.
    pub(crate) fn probe(
        &mut self,
        path: &Path,
        what: &str,
        max_gap_periods: f64,
        next: &mut dyn FnMut() -> Result<Option<(f64, Sample)>>,
    ) -> Result<(f64, f64)> {
        while self.read_ahead.len() < RATE_PROBE_ROWS {
            match next()? {
                Some(row) => self.read_ahead.push_back(row),
                None => break,
            }
        }
        if self.read_ahead.len() < 2 {
            return Err(Error::input(
                path,
                format!(
                    "{} {what}: a recording needs at least 2",
                    self.read_ahead.len()
                ),
            ));
        }
        let times: Vec<f64> = self.read_ahead.iter().map(|r| r.0).collect();
        let period = gapless_period(&times);
        self.max_step_s = period * max_gap_periods;
        Ok((times[0], 1.0 / period))
    }

    /// [`SampleSource::next_run`] of the file at `path`.
    pub(crate) fn next_run(&mut self, path: &Path) -> Result<Option<RunStart>> {
        // Any sample of the current run still unread would be skipped.
        if self.run_ended.is_none() && !self.read_ahead.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "{}: next_run called before the run was read to its end",
                path.display()
            )));
        }
        let run = self.run_ended.take();
        if run.is_some() {
            // The gap is behind us: the new run's first step is measured from its first sample.
            self.last_handed_time_s = None;
        }
        Ok(run)
    }
}

/// Where timed samples come from: one sample at a time, with its time in
/// seconds, and where the last one was in the file (for error messages).
pub trait TimedRows: Send {
    /// The next sample and its time, seconds; `None` at the end.
    fn next_row(&mut self) -> Result<Option<(f64, Sample)>>;
    /// Where the last sample returned is, e.g. "message 12" or "row 40".
    fn position(&self) -> String;
}

/// A [`SampleSource`] over [`TimedRows`].
pub struct TimedSource<R: TimedRows> {
    path: PathBuf,
    rows: R,
    previous_time_s: Option<f64>,
    runs: Runs,
    sample_rate_hz: f64,
    start_time_s: f64,
}

impl<R: TimedRows> TimedSource<R> {
    /// Reads ahead to measure the rate; refuses fewer than 2 samples.
    pub fn open(path: &Path, rows: R, max_gap_periods: f64) -> Result<Self> {
        if !(max_gap_periods.is_finite() && max_gap_periods > 1.0) {
            return Err(Error::InvalidArgument(format!(
                "the gap tolerance must be a finite number of sample periods above 1, not {max_gap_periods}"
            )));
        }
        let mut source = TimedSource {
            path: path.to_path_buf(),
            rows,
            previous_time_s: None,
            runs: Runs::default(),
            sample_rate_hz: 0.0,
            start_time_s: 0.0,
        };
        let mut runs = std::mem::take(&mut source.runs);
        let probed = runs.probe(path, "sample(s)", max_gap_periods, &mut || {
            source.next_checked()
        });
        source.runs = runs;
        (source.start_time_s, source.sample_rate_hz) = probed?;
        Ok(source)
    }

    fn next_checked(&mut self) -> Result<Option<(f64, Sample)>> {
        let Some((time_s, sample)) = self.rows.next_row()? else {
            return Ok(None);
        };
        if !time_s.is_finite() {
            return Err(Error::input(
                &self.path,
                format!(
                    "{}: time {time_s} is not a finite number",
                    self.rows.position()
                ),
            ));
        }
        if let Some(prev) = self.previous_time_s {
            if time_s <= prev {
                return Err(Error::input(
                    &self.path,
                    format!(
                        "{}: time {time_s} s does not increase (previous {prev} s)",
                        self.rows.position()
                    ),
                ));
            }
        }
        self.previous_time_s = Some(time_s);
        Ok(Some((time_s, sample)))
    }
}

impl<R: TimedRows> SampleSource for TimedSource<R> {
    fn source(&self) -> &Path {
        &self.path
    }
    fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }
    fn start_time_s(&self) -> f64 {
        self.start_time_s
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize> {
        let mut runs = std::mem::take(&mut self.runs);
        let read = runs.read_chunk(max, out, None, &mut || self.next_checked());
        self.runs = runs;
        read
    }
    fn read_chunk_timed(
        &mut self,
        max: usize,
        out: &mut Vec<Sample>,
        times: &mut Vec<f64>,
    ) -> Result<usize> {
        let mut runs = std::mem::take(&mut self.runs);
        let read = runs.read_chunk(max, out, Some(times), &mut || self.next_checked());
        self.runs = runs;
        read
    }
    fn next_run(&mut self) -> Result<Option<RunStart>> {
        self.runs.next_run(&self.path)
    }
}

/// The sample period shown by increasing `times` (at least 2): the span of
/// the longest stretch whose steps are all within 1.5 × the median step,
/// over its steps (see `Runs::probe`).
pub(crate) fn gapless_period(times: &[f64]) -> f64 {
    let steps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let mut sorted = steps.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    // The longest stretch [from, to) of steps without a gap.
    let (mut best, mut from) = ((0usize, 0usize), 0usize);
    for (i, &step) in steps.iter().enumerate() {
        if step > median * 1.5 {
            from = i + 1;
        } else if i + 1 - from > best.1 - best.0 {
            best = (from, i + 1);
        }
    }
    let (from, to) = best;
    if to > from {
        (times[to] - times[from]) / (to - from) as f64
    } else {
        median
    }
}

/// The recorded times of a run's latest samples, so that an onset found
/// later gets the time its file recorded for that sample. Samples whose
/// source gave no time (NPY) lie at the nominal rate from the run's start.
#[derive(Clone, Debug)]
pub struct StampTrack {
    /// The run's sample number of `times[0]`.
    first: usize,
    times: VecDeque<f64>,
    run_start_s: f64,
    sample_rate_hz: f64,
}

impl StampTrack {
    /// A track of the run starting at `run_start_s`, its samples at nominally
    /// `sample_rate_hz`, whose next sample is run sample `first`.
    pub fn new(run_start_s: f64, sample_rate_hz: f64, first: usize) -> Self {
        StampTrack {
            first,
            times: VecDeque::new(),
            run_start_s,
            sample_rate_hz,
        }
    }

    /// Takes in the next `read` samples' times: `times` as a
    /// [`SampleSource::read_chunk_timed`] appended them (one per sample, or
    /// none, when the nominal rate is filled in).
    pub fn extend(&mut self, read: usize, times: &[f64]) {
        let given = times.len().min(read);
        self.times.extend(&times[..given]);
        for _ in given..read {
            let n = self.first + self.times.len();
            self.times
                .push_back(self.run_start_s + n as f64 / self.sample_rate_hz);
        }
    }

    /// The recorded time of run sample `n`, seconds; `None` once forgotten
    /// or not read yet.
    pub fn time_s(&self, n: usize) -> Option<f64> {
        self.times.get(n.checked_sub(self.first)?).copied()
    }

    /// Forgets the times of samples before run sample `n`.
    pub fn forget_before(&mut self, n: usize) {
        while self.first < n && !self.times.is_empty() {
            self.times.pop_front();
            self.first += 1;
        }
    }
}

//! Finding collisions in a recording and cutting one window per collision
//! (400 samples, 30 before the onset and 370 from it: see
//! [`crate::core::model::WINDOW_SAMPLES`]).
//!
//! The detector: the deviation of the 3-axis acceleration from its running
//! mean over the previous `baseline_samples` samples,
//! d\[t\] = ‖a\[t\] − mean(a\[t−W..t\])‖, compared with `threshold_k` times a robust
//! noise scale, σ = median(d) / 1.538 (the median of a 3-axis Gaussian
//! deviation's norm is 1.538 σ; collisions are rare, so the median sees noise),
//! never below the noise floor of the block's readings (their quantization
//! step q, q/√12, and at least [`MIN_NOISE_SCALE`]: see
//! [`crate::monitor::detector`]).
//!
//! [`MIN_NOISE_SCALE`]: crate::monitor::detector::MIN_NOISE_SCALE
//! The onset is the first sample above threshold, moved back over at most
//! 10 samples while d stays above `backtrack_k`·σ. After an onset, detection
//! rests for `refractory_samples` (one window per collision). σ is taken per
//! block of `noise_block_samples` (about 44 s at 1 500 Hz), which lets a
//! recording of any length stream through [`Segmenter`] in bounded memory.
//!
//! Non-finite samples (NaN or ±Inf in any acceleration axis, as dropped
//! samples are often written, or values beyond f32's range) never enter the
//! running mean or the noise estimate, and cannot start or extend an onset:
//! the mean is taken over the finite samples among the last
//! `baseline_samples`, and σ over the finite deviations of the block. A
//! collision's window that holds a non-finite value in any axis is
//! [`Rejection::NonFinite`], naming the sample and axis.
//!
//! [`Rejection::NonFinite`]: crate::core::window::Rejection::NonFinite

use std::collections::VecDeque;

use crate::core::model::WINDOW_SAMPLES;
use crate::core::window::Window;
use crate::error::{Error, Result};
use crate::pipeline::recording::{Recording, Sample};

pub use crate::monitor::detector::DetectorParams;
pub use crate::monitor::detector::MAX_BACKTRACK;
use crate::monitor::detector::{
    noise_floor, RunningBaseline, StepQuantum, CHI3_MEDIAN, MIN_NOISE_SAMPLES,
};

/// One detected collision.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    /// The onset's sample in the recording.
    pub onset_sample: usize,
    /// The window, or why none could be cut.
    pub window: Result<Window, crate::core::window::Rejection>,
}

/// The detector and window cutter over a stream of samples: push chunks of
/// any size, get each collision's [`Segment`] once its window is complete,
/// in onset order. The result does not depend on how the stream is chunked,
/// and memory stays at about one noise block whatever the recording's length.
///
/// ```
/// use rlcnn::pipeline::segment::{DetectorParams, Segmenter};
/// let mut segmenter = Segmenter::new(DetectorParams::default(), 30).unwrap();
/// let quiet = vec![[0.0, 0.0, 9.81, 0.0, 0.0, 0.0]; 5000];
/// assert!(segmenter.push(&quiet).is_empty());
/// assert!(segmenter.finish().is_empty());
/// ```
pub struct Segmenter {
    params: DetectorParams,
    pre_trigger_samples: usize,
    baseline: usize,
    /// Samples pushed so far.
    pushed: usize,
    /// The running mean the deviations are measured from.
    running: RunningBaseline,
    /// The step of the readings of the block under decision (from its
    /// first sample on, each from the sample before).
    quantum: StepQuantum,
    /// Samples from absolute index `history_start` on, for cutting windows.
    history: VecDeque<Sample>,
    history_start: usize,
    /// d[t] from absolute index `deviation_start`; the block under decision
    /// starts at `block_start` (earlier entries are kept for backtracking).
    deviation: Vec<f64>,
    deviation_start: usize,
    block_start: usize,
    /// Detection resumes at this sample (refractory period).
    resume_at: usize,
    previous_sigma: Option<f64>,
    /// Onsets whose window is not complete yet.
    pending: VecDeque<usize>,
    /// A resumed segmenter's check on its first block (see [`Segmenter::resume`]):
    /// `None` until that block is decided.
    resync: Option<bool>,
    checks_resync: bool,
}

/// Where a run read from its middle resumes (see [`Segmenter::resume`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResumePoint {
    /// The run's sample pushed first.
    pub feed_from: usize,
    /// The first block decided: a block start of the run (`baseline + j ×
    /// noise_block_samples`) at least `3 × baseline` samples after `feed_from`.
    pub first_block: usize,
}

impl ResumePoint {
    /// The resume point whose first block is the `blocks_back`-th block
    /// (1: the one just before) ending at or before run sample `own_from`,
    /// or `None` when there is no such block far enough from the run's
    /// start: then the run is read from its start.
    pub fn before(params: &DetectorParams, own_from: usize, blocks_back: usize) -> Option<Self> {
        let (w, b) = (params.baseline_samples, params.noise_block_samples);
        // Blocks are [w + j·b, w + (j+1)·b); the last one ending by own_from:
        let ends_by = own_from.checked_sub(w)? / b;
        let j = ends_by.checked_sub(blocks_back)?;
        let first_block = w + j * b;
        let feed_from = first_block.checked_sub(3 * w)?;
        Some(ResumePoint {
            feed_from,
            first_block,
        })
    }
}

impl Segmenter {
    /// A segmenter cutting windows with `pre_trigger_samples` before each
    /// onset; refuses parameters [`DetectorParams::validate`] refuses and a
    /// pre-trigger of a whole window or more.
    pub fn new(params: DetectorParams, pre_trigger_samples: usize) -> Result<Self> {
        params.validate()?;
        if pre_trigger_samples >= WINDOW_SAMPLES {
            return Err(Error::InvalidArgument(format!(
                "the pre-trigger length must be below the window's {WINDOW_SAMPLES} samples, not {pre_trigger_samples}"
            )));
        }
        let baseline = params.baseline_samples;
        Ok(Segmenter {
            params,
            pre_trigger_samples,
            baseline,
            pushed: 0,
            running: RunningBaseline::new(baseline),
            quantum: StepQuantum::default(),
            history: VecDeque::new(),
            history_start: 0,
            deviation: Vec::new(),
            deviation_start: 0,
            block_start: 0,
            resume_at: baseline,
            previous_sigma: None,
            pending: VecDeque::new(),
            resync: None,
            checks_resync: false,
        })
    }

    /// A segmenter for a run read from its middle (a shard's cut): samples are
    /// pushed from run sample `at.feed_from` on, and onsets are decided from
    /// the block at `at.first_block`, where the running mean is already exact
    /// (see `RunningBaseline::resume`).
    ///
    /// What a run read from its start would still carry into that block is
    /// the refractory period of an earlier onset. After a stretch of
    /// `refractory_samples` samples none of which crosses the threshold, a
    /// scan started anywhere before it decides as the run's own scan does
    /// (neither can jump over such a stretch, and both walk out of it at the
    /// same sample). [`Segmenter::resynced`] says whether the first block
    /// holds such a stretch after its first `refractory_samples` samples
    /// (where the run's own scan may still rest): if it does, every onset
    /// decided after the first block is the run's own; if not, resume from an
    /// earlier block.
    pub fn resume(
        params: DetectorParams,
        pre_trigger_samples: usize,
        at: ResumePoint,
    ) -> Result<Self> {
        let mut segmenter = Self::new(params, pre_trigger_samples)?;
        let w = segmenter.baseline;
        let grid = at.first_block >= w
            && (at.first_block - w).is_multiple_of(params.noise_block_samples)
            && at.feed_from + 3 * w <= at.first_block;
        if !grid {
            return Err(Error::InvalidArgument(format!(
                "resume point {at:?}: the first block must start a noise block and follow 3 baselines of samples"
            )));
        }
        segmenter.pushed = at.feed_from;
        segmenter.running = RunningBaseline::resume(w, at.feed_from);
        segmenter.history_start = at.feed_from;
        segmenter.deviation_start = at.feed_from;
        segmenter.block_start = at.first_block;
        segmenter.resume_at = at.first_block;
        segmenter.checks_resync = true;
        Ok(segmenter)
    }

    /// For a resumed segmenter, whether its first block showed that the
    /// onsets after it are the run's own (`None` until that block is decided).
    pub fn resynced(&self) -> Option<bool> {
        self.resync
    }

    /// Onsets are decided for every sample before this one: later pushes
    /// can add only onsets from here back ([`MAX_BACKTRACK`] samples) on.
    pub fn decided_until(&self) -> usize {
        self.block_start
    }

    /// The earliest onset found whose window is not complete yet.
    pub fn first_pending(&self) -> Option<usize> {
        self.pending.front().copied()
    }

    /// Samples pushed so far.
    pub fn samples_pushed(&self) -> usize {
        self.pushed
    }

    /// The fewest samples in which a collision can be found with a whole
    /// window: the baseline, then a window (less its pre-trigger part, which
    /// may overlap the baseline).
    pub fn min_useful_samples(&self) -> usize {
        self.baseline + WINDOW_SAMPLES - self.pre_trigger_samples.min(self.baseline)
    }

    /// Feeds samples; returns the segments completed by them.
    pub fn push(&mut self, samples: &[Sample]) -> Vec<Segment> {
        let mut done = Vec::new();
        let block = self.params.noise_block_samples;
        for s in samples {
            let d = self.running.push(s);
            // The same samples count for a run read from its middle (a
            // shard's) as for the run read from its start: the block's own.
            self.quantum
                .push(s, self.pushed >= self.block_start.max(self.baseline));
            self.deviation.push(d);
            self.history.push_back(*s);
            self.pushed += 1;
            // (A resumed segmenter pushes samples before its first block.)
            if self.pushed >= self.block_start.max(self.baseline) + block {
                self.decide_block(None);
            }
        }
        self.emit_ready(&mut done, false);
        self.trim_history();
        done
    }

    /// Ends the stream: decides the last block and returns every remaining
    /// segment (those without a whole window as [`Rejection::TooCloseToEdge`]).
    ///
    /// [`Rejection::TooCloseToEdge`]: crate::core::window::Rejection::TooCloseToEdge
    pub fn finish(mut self) -> Vec<Segment> {
        let first = self.block_start.max(self.baseline);
        if self.pushed > first {
            let short = (self.pushed - first) * 2 < self.params.noise_block_samples;
            let sigma = if short { self.previous_sigma } else { None };
            self.decide_block(sigma);
        }
        let mut done = Vec::new();
        self.emit_ready(&mut done, true);
        done
    }

    /// Detects onsets in [block_start, pushed), with σ from the block's own
    /// median unless one is given.
    fn decide_block(&mut self, sigma: Option<f64>) {
        let w = self.baseline;
        let first = self.block_start.max(w);
        let d = |t: usize, this: &Self| this.deviation[t - this.deviation_start];
        let sigma = sigma.or_else(|| {
            let mut block: Vec<f64> = self.deviation[first - self.deviation_start..]
                .iter()
                .copied()
                .filter(|d| d.is_finite())
                .collect();
            if block.len() < MIN_NOISE_SAMPLES {
                return self.previous_sigma;
            }
            let mid = block.len() / 2;
            let (_, median, _) = block.select_nth_unstable_by(mid, f64::total_cmp);
            Some((*median / CHI3_MEDIAN).max(noise_floor(self.quantum.min_step)))
        });
        self.quantum.restart();
        // No estimate (a block of almost nothing but non-finite samples, and
        // none before it): nothing can be told from noise, so nothing is detected.
        let sigma = sigma.unwrap_or(f64::INFINITY);
        if sigma.is_finite() {
            self.previous_sigma = Some(sigma);
        }
        let (high, low) = (
            self.params.threshold_k * sigma,
            self.params.backtrack_k * sigma,
        );
        if self.checks_resync && self.resync.is_none() {
            self.resync = Some(
                sigma.is_finite() && {
                    let r = self.params.refractory_samples;
                    let mut quiet = 0usize;
                    // `!(d > high)`: a NaN deviation never triggers, so it is quiet.
                    (first + r..self.pushed).any(|t| {
                        quiet = if d(t, self) > high { 0 } else { quiet + 1 };
                        quiet >= r
                    })
                },
            );
        }
        let mut t = first.max(self.resume_at);
        while t < self.pushed {
            if d(t, self) > high {
                let mut onset = t;
                while onset > w.max(self.deviation_start)
                    && t - onset < MAX_BACKTRACK
                    && d(onset - 1, self) > low
                {
                    onset -= 1;
                }
                self.pending.push_back(onset);
                t = onset + self.params.refractory_samples;
                self.resume_at = t;
            } else {
                t += 1;
            }
        }
        // Keep the deviations backtracking may still reach.
        let keep_from = self
            .pushed
            .saturating_sub(MAX_BACKTRACK)
            .max(self.deviation_start);
        self.deviation.drain(..keep_from - self.deviation_start);
        self.deviation_start = keep_from;
        self.block_start = self.pushed;
    }

    fn emit_ready(&mut self, done: &mut Vec<Segment>, at_end: bool) {
        while let Some(&onset) = self.pending.front() {
            let start = onset.checked_sub(self.pre_trigger_samples);
            let window = match start {
                Some(start) if start + WINDOW_SAMPLES <= self.pushed => {
                    let from = start - self.history_start;
                    let values = self
                        .history
                        .range(from..from + WINDOW_SAMPLES)
                        .flat_map(|s| s.iter().copied())
                        .collect();
                    let window = Window::from_values(values).expect("400 × 6 values");
                    match window.first_non_finite() {
                        Some((sample, axis)) => {
                            Err(crate::core::window::Rejection::NonFinite { sample, axis })
                        }
                        None => Ok(window),
                    }
                }
                Some(_) if !at_end => break,
                _ => Err(crate::core::window::Rejection::TooCloseToEdge {
                    onset_sample: onset,
                    recording_samples: self.pushed,
                }),
            };
            self.pending.pop_front();
            done.push(Segment {
                onset_sample: onset,
                window,
            });
        }
    }

    /// Drops samples no pending or future window can start at.
    fn trim_history(&mut self) {
        let earliest_onset = self
            .pending
            .front()
            .copied()
            .unwrap_or(usize::MAX)
            .min(self.deviation_start);
        let keep_from = earliest_onset.saturating_sub(self.pre_trigger_samples);
        while self.history_start < keep_from && !self.history.is_empty() {
            self.history.pop_front();
            self.history_start += 1;
        }
    }
}

/// Onset samples of every collision in a whole recording, in order.
pub fn detect_onsets(recording: &Recording, params: &DetectorParams) -> Result<Vec<usize>> {
    Ok(segment(recording, params, 0)?
        .into_iter()
        .map(|s| s.onset_sample)
        .collect())
}

/// Cuts the window of each onset: `pre_trigger_samples` before it, 400 in all.
pub fn segment(
    recording: &Recording,
    params: &DetectorParams,
    pre_trigger_samples: usize,
) -> Result<Vec<Segment>> {
    let mut segmenter = Segmenter::new(*params, pre_trigger_samples)?;
    let mut segments = segmenter.push(&recording.samples);
    segments.extend(segmenter.finish());
    Ok(segments)
}

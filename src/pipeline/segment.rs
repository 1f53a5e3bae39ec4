//! Finding collisions in a recording and cutting one window per collision
//! (400 samples, 30 before the onset and 370 from it: see
//! [`crate::core::model::WINDOW_SAMPLES`]).
//!
//! The detector: the deviation of the 3-axis acceleration from its running
//! mean over the previous `baseline_samples` samples,
//! d\[t\] = ‖a\[t\] − mean(a\[t−W..t\])‖, compared with `threshold_k` times a robust
//! noise scale, σ = median(d) / 1.538 (the median of a 3-axis Gaussian
//! deviation's norm is 1.538 σ; collisions are rare, so the median sees noise).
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
use crate::monitor::detector::{RunningBaseline, CHI3_MEDIAN, MAX_BACKTRACK, MIN_NOISE_SAMPLES};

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
            history: VecDeque::new(),
            history_start: 0,
            deviation: Vec::new(),
            deviation_start: 0,
            block_start: 0,
            resume_at: baseline,
            previous_sigma: None,
            pending: VecDeque::new(),
        })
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
            self.deviation.push(d);
            self.history.push_back(*s);
            self.pushed += 1;
            if self.pushed >= self.baseline
                && self.pushed - self.block_start.max(self.baseline) >= block
            {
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
            Some((*median / CHI3_MEDIAN).max(f64::MIN_POSITIVE))
        });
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

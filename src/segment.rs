//! Finding collisions in a recording and cutting one window per collision
//! (paper Section 3.2: 20 ms before the onset, 267 ms after, 400 samples at
//! 1 500 Hz).
//!
//! The detector: the deviation of the 3-axis acceleration from its running
//! mean over the previous `baseline_samples` samples,
//! d[t] = ‖a[t] − mean(a[t−W..t])‖, compared with `threshold_k` times a robust
//! noise scale, σ = median(d) / 1.538 (the median of a 3-axis Gaussian
//! deviation's norm is 1.538 σ; collisions are rare, so the median sees noise).
//! The onset is the first sample above threshold, moved back over at most
//! 10 samples while d stays above `backtrack_k`·σ. After an onset, detection
//! rests for `refractory_samples` (one window per collision). σ is taken per
//! block of `noise_block_samples` (about 44 s at 1 500 Hz), which lets a
//! recording of any length stream through [`Segmenter`] in bounded memory.

use std::collections::VecDeque;

use crate::model::WINDOW_SAMPLES;
use crate::recording::{Recording, Sample};
use crate::window::Window;

/// Detector parameters; the defaults are the ones `rlcnn segment` records.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectorParams {
    pub threshold_k: f64,
    pub backtrack_k: f64,
    pub baseline_samples: usize,
    pub refractory_samples: usize,
    /// The noise scale σ is re-estimated for each block of this many samples,
    /// so a recording streams and slow changes in the noise are followed.
    /// A recording shorter than one block gets one σ from all of it; a last
    /// block shorter than half a block keeps the previous block's σ.
    pub noise_block_samples: usize,
}

impl Default for DetectorParams {
    fn default() -> Self {
        DetectorParams {
            threshold_k: 8.0,
            backtrack_k: 3.0,
            baseline_samples: 300,
            refractory_samples: WINDOW_SAMPLES,
            noise_block_samples: 1 << 16,
        }
    }
}

/// Median of the norm of a 3-D standard normal vector.
const CHI3_MEDIAN: f64 = 1.538;
const MAX_BACKTRACK: usize = 10;

/// One detected collision.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub onset_sample: usize,
    /// The window, or why none could be cut.
    pub window: Result<Window, crate::window::Rejection>,
}

/// The detector and window cutter over a stream of samples: push chunks of
/// any size, get each collision's [`Segment`] once its window is complete,
/// in onset order. The result does not depend on how the stream is chunked,
/// and memory stays at about one noise block whatever the recording's length.
///
/// ```
/// use rlcnn::segment::{DetectorParams, Segmenter};
/// let mut segmenter = Segmenter::new(DetectorParams::default(), 30);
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
    /// The last `baseline` accelerations and their running sum.
    recent_accel: VecDeque<[f64; 3]>,
    accel_sum: [f64; 3],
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
    pub fn new(params: DetectorParams, pre_trigger_samples: usize) -> Self {
        let baseline = params.baseline_samples.max(1);
        Segmenter {
            params,
            pre_trigger_samples,
            baseline,
            pushed: 0,
            recent_accel: VecDeque::with_capacity(baseline + 1),
            accel_sum: [0.0; 3],
            history: VecDeque::new(),
            history_start: 0,
            deviation: Vec::new(),
            deviation_start: 0,
            block_start: 0,
            resume_at: baseline,
            previous_sigma: None,
            pending: VecDeque::new(),
        }
    }

    /// Feeds samples; returns the segments completed by them.
    pub fn push(&mut self, samples: &[Sample]) -> Vec<Segment> {
        let mut done = Vec::new();
        let block = self.params.noise_block_samples.max(1);
        for s in samples {
            let a: [f64; 3] = std::array::from_fn(|k| s[k] as f64);
            let t = self.pushed;
            let d = if t >= self.baseline {
                a.iter()
                    .zip(&self.accel_sum)
                    .map(|(v, sum)| (v - sum / self.baseline as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            } else {
                0.0
            };
            self.deviation.push(d);
            self.recent_accel.push_back(a);
            for (sum, v) in self.accel_sum.iter_mut().zip(a) {
                *sum += v;
            }
            if self.recent_accel.len() > self.baseline {
                let old = self.recent_accel.pop_front().expect("non-empty");
                for (sum, v) in self.accel_sum.iter_mut().zip(old) {
                    *sum -= v;
                }
            }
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
    /// [`Rejection::TooCloseToEdge`]: crate::window::Rejection::TooCloseToEdge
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
        let sigma = sigma.unwrap_or_else(|| {
            let mut block: Vec<f64> = self.deviation[first - self.deviation_start..].to_vec();
            let mid = block.len() / 2;
            let (_, median, _) = block.select_nth_unstable_by(mid, f64::total_cmp);
            (*median / CHI3_MEDIAN).max(f64::MIN_POSITIVE)
        });
        self.previous_sigma = Some(sigma);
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
                t = onset + self.params.refractory_samples.max(1);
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
                    Ok(Window::from_values(values).expect("400 × 6 values"))
                }
                Some(_) if !at_end => break,
                _ => Err(crate::window::Rejection::TooCloseToEdge {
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
pub fn detect_onsets(recording: &Recording, params: &DetectorParams) -> Vec<usize> {
    segment(recording, params, 0)
        .into_iter()
        .map(|s| s.onset_sample)
        .collect()
}

/// Cuts the window of each onset: `pre_trigger_samples` before it, 400 in all.
pub fn segment(
    recording: &Recording,
    params: &DetectorParams,
    pre_trigger_samples: usize,
) -> Vec<Segment> {
    let mut segmenter = Segmenter::new(*params, pre_trigger_samples);
    let mut segments = segmenter.push(&recording.samples);
    segments.extend(segmenter.finish());
    segments
}

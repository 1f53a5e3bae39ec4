//! The collision detector, shared by the batch segmenter
//! (`pipeline::segment::Segmenter`, feature `formats`) and the
//! real-time [`crate::monitor::CollisionMonitor`].
//!
//! Both measure the deviation of the 3-axis acceleration from its running
//! mean over the previous `baseline_samples` samples,
//! d\[t\] = ‖a\[t\] − mean(a\[t−W..t\])‖ (`RunningBaseline`, the same code
//! for both), and compare it with `threshold_k` times a robust noise scale
//! σ = median(d) / 1.538 (the median of a 3-axis Gaussian deviation's norm is
//! 1.538 σ). The onset is the first sample above threshold, moved back over
//! at most 10 samples while d stays above `backtrack_k`·σ; after an onset,
//! detection rests for `refractory_samples`.
//!
//! σ never goes below a noise floor ([`noise_floor`]): the quantization
//! noise of the readings' own step, q/√12 (q: the smallest change between
//! two consecutive readings of an acceleration axis), and at least
//! [`MIN_NOISE_SCALE`]. A still sensor's readings are constant but for a
//! flicker of one step now and then: their median deviation is about 0, and
//! without a floor every flicker would cross k·σ and be taken for a
//! collision. With the default k = 8, a flicker of one step on all three
//! axes at once (√3·q = 1.73 q) stays below 8·q/√12 = 2.31 q.
//!
//! They differ only in where σ's median comes from. The batch segmenter
//! takes it over a whole block of `noise_block_samples` (44 s), future
//! samples included, and so decides a block only once it is whole. The
//! [`CausalDetector`] takes it over the finite deviations *before* each
//! sample, the last `noise_window_samples` of them ([`RunningMedian`]), and
//! decides every sample as it arrives: no look-ahead at all.

use std::collections::VecDeque;

use crate::core::model::WINDOW_SAMPLES;
use crate::core::window::Sample;
use crate::error::{Error, Result};

/// Detector parameters; the defaults are the ones `rlcnn segment` records.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectorParams {
    /// Onset threshold, in noise scales σ.
    pub threshold_k: f64,
    /// The level, in σ, back to which an onset is moved.
    pub backtrack_k: f64,
    /// Samples in the running mean the deviation is measured from.
    pub baseline_samples: usize,
    /// Samples after an onset during which no other onset is taken.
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

impl DetectorParams {
    /// The largest `baseline_samples`, `refractory_samples` and
    /// `noise_block_samples` accepted: 2²² samples, 47 minutes at 1 500 Hz.
    /// The segmenter holds about a block of deviations (8 bytes each) and a
    /// baseline of accelerations (32 bytes each), so this bounds its memory
    /// to about 270 MB.
    pub const MAX_SAMPLES: usize = 1 << 22;

    /// Refuses parameters that make no sense or cannot run: a threshold that
    /// is not finite, below the backtracking level or above 10⁴ σ; zero or
    /// more than [`DetectorParams::MAX_SAMPLES`] samples anywhere; a noise
    /// block shorter than one window.
    pub fn validate(&self) -> Result<()> {
        let mut problems = Vec::new();
        if !(self.backtrack_k.is_finite() && self.backtrack_k > 0.0) {
            problems.push(format!(
                "the backtracking level must be a positive number of noise scales, not {}",
                self.backtrack_k
            ));
        }
        if !(self.threshold_k.is_finite()
            && self.threshold_k >= self.backtrack_k
            && self.threshold_k <= 1e4)
        {
            problems.push(format!(
                "--threshold-k must be a number of noise scales from {} (the backtracking level: below it noise alone starts collisions) to 10000, not {}",
                self.backtrack_k, self.threshold_k
            ));
        }
        for (name, value, min) in [
            ("--baseline-samples", self.baseline_samples, 1),
            ("--refractory-samples", self.refractory_samples, 1),
            (
                "--noise-block-samples",
                self.noise_block_samples,
                WINDOW_SAMPLES,
            ),
        ] {
            if !(min..=Self::MAX_SAMPLES).contains(&value) {
                problems.push(format!(
                    "{name} must be from {min} to {} samples, not {value}",
                    Self::MAX_SAMPLES
                ));
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(Error::InvalidArgument(problems.join("; ")))
        }
    }
}

/// Neumaier's compensated sum: what rounding drops from the running sum is
/// kept in `compensation`, so adding and then removing a value much larger
/// than the others gives back their sum.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct CompensatedSum {
    sum: f64,
    compensation: f64,
}

impl CompensatedSum {
    pub(crate) fn add(&mut self, v: f64) {
        let t = self.sum + v;
        if self.sum.abs() >= v.abs() {
            self.compensation += (self.sum - t) + v;
        } else {
            self.compensation += (v - t) + self.sum;
        }
        self.sum = t;
    }

    pub(crate) fn value(&self) -> f64 {
        self.sum + self.compensation
    }
}

/// Median of the norm of a 3-D standard normal vector.
pub(crate) const CHI3_MEDIAN: f64 = 1.538;
/// The smallest noise scale σ the detector takes, in the recordings'
/// acceleration units (m/s² for rlcnn's own data: 10⁻³ m/s², 0.1 mg, some
/// 20 times below a MEMS accelerometer's noise at 1 500 Hz), whatever the
/// readings show: with the default k = 8 no deviation below 8·10⁻³ m/s²
/// starts a collision.
pub const MIN_NOISE_SCALE: f64 = 1e-3;

/// The floor under σ given `min_step`, the smallest non-zero change
/// between consecutive readings of one acceleration axis seen
/// (`f64::INFINITY` if none): q/√12, the standard deviation of rounding to
/// a step q, and at least [`MIN_NOISE_SCALE`].
pub fn noise_floor(min_step: f64) -> f64 {
    if min_step.is_finite() {
        (min_step / 12f64.sqrt()).max(MIN_NOISE_SCALE)
    } else {
        MIN_NOISE_SCALE
    }
}

/// The smallest non-zero change between consecutive finite readings of any
/// acceleration axis: the quantization step of a quantized sensor (or a
/// multiple of it), and something tiny for readings that are not quantized.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StepQuantum {
    previous: Option<[f32; 3]>,
    /// The smallest step seen since [`StepQuantum::restart`].
    pub(crate) min_step: f64,
}

impl Default for StepQuantum {
    fn default() -> Self {
        StepQuantum {
            previous: None,
            min_step: f64::INFINITY,
        }
    }
}

impl StepQuantum {
    /// Takes the next reading in; with `counts`, its step from the one
    /// before counts towards `min_step`.
    pub(crate) fn push(&mut self, sample: &Sample, counts: bool) {
        let a = [sample[0], sample[1], sample[2]];
        if let (Some(previous), true) = (self.previous, counts) {
            for (now, before) in a.iter().zip(previous) {
                let step = (*now as f64 - before as f64).abs();
                if step > 0.0 && step.is_finite() {
                    self.min_step = self.min_step.min(step);
                }
            }
        }
        self.previous = a.iter().all(|v| v.is_finite()).then_some(a);
    }

    /// Forgets the smallest step seen (a new noise block of the batch
    /// segmenter starts; the monitor keeps its step over the whole stream).
    #[cfg(feature = "formats")]
    pub(crate) fn restart(&mut self) {
        self.min_step = f64::INFINITY;
    }
}

/// How far back an onset may be moved from the first sample above threshold.
pub const MAX_BACKTRACK: usize = 10;
/// A noise estimate needs at least this many finite deviations: a median of
/// a handful of samples is no noise estimate.
pub(crate) const MIN_NOISE_SAMPLES: usize = 64;

/// The running mean of the finite accelerations among the last
/// `baseline_samples`, and each new sample's deviation from it.
#[derive(Clone, Debug)]
pub(crate) struct RunningBaseline {
    baseline: usize,
    pushed: usize,
    /// The last `baseline` accelerations (`None`: not finite), the running
    /// sum of the finite ones (compensated) and their count.
    recent: VecDeque<Option<[f64; 3]>>,
    sum: [CompensatedSum; 3],
    finite: usize,
    /// Pushes since the running sum was last recomputed from scratch.
    since_resum: usize,
}

impl RunningBaseline {
    pub(crate) fn new(baseline_samples: usize) -> Self {
        RunningBaseline {
            baseline: baseline_samples,
            pushed: 0,
            recent: VecDeque::with_capacity(baseline_samples + 1),
            sum: Default::default(),
            finite: 0,
            since_resum: 0,
        }
    }

    /// A baseline whose next sample is sample `at` of its run, as if the run
    /// had been pushed from its start, for reading a run from the middle
    /// (a shard's cut). Its sums are recomputed from scratch on the same
    /// samples as in a run read from the start (every `baseline_samples`
    /// pushes, counted from the run's start), so once `2 × baseline_samples`
    /// samples have been pushed its deviations are bit for bit those of
    /// the run read from its start.
    #[cfg(feature = "formats")]
    pub(crate) fn resume(baseline_samples: usize, at: usize) -> Self {
        RunningBaseline {
            pushed: at,
            since_resum: at % baseline_samples.max(1),
            ..Self::new(baseline_samples)
        }
    }

    /// d\[t\] of the next sample (0 while the baseline fills; NaN, a
    /// deviation that does not exist, for a non-finite acceleration or a
    /// baseline without finite samples), then takes the sample in.
    pub(crate) fn push(&mut self, sample: &Sample) -> f64 {
        let finite = sample[..3].iter().all(|v| v.is_finite());
        let a: [f64; 3] = std::array::from_fn(|k| sample[k] as f64);
        let t = self.pushed;
        let d = if t >= self.baseline && finite && self.finite > 0 {
            let n = self.finite as f64;
            a.iter()
                .zip(&self.sum)
                .map(|(v, sum)| (v - sum.value() / n).powi(2))
                .sum::<f64>()
                .sqrt()
        } else if t >= self.baseline {
            f64::NAN
        } else {
            0.0
        };
        self.recent.push_back(finite.then_some(a));
        if finite {
            for (sum, v) in self.sum.iter_mut().zip(a) {
                sum.add(v);
            }
            self.finite += 1;
        }
        if self.recent.len() > self.baseline {
            if let Some(old) = self.recent.pop_front().expect("non-empty") {
                for (sum, v) in self.sum.iter_mut().zip(old) {
                    sum.add(-v);
                }
                self.finite -= 1;
            }
        }
        // A plain running sum that adds a huge value (1e30 is finite) and
        // later subtracts it has lost every smaller term; the compensated
        // sum keeps them, and recomputing once per baseline keeps any
        // remaining drift from outliving one baseline.
        self.since_resum += 1;
        if self.since_resum >= self.baseline {
            self.since_resum = 0;
            self.sum = Default::default();
            for a in self.recent.iter().flatten() {
                for (sum, v) in self.sum.iter_mut().zip(a) {
                    sum.add(*v);
                }
            }
        }
        self.pushed += 1;
        d
    }
}

/// The median of the last `window` values pushed (finite, non-negative),
/// to within half a bin: values are counted in bins 0.8 % wide (an f64's
/// exponent and top 7 mantissa bits), and the bin holding the median is
/// tracked as values enter and leave. Push and median cost O(1) (the
/// median's bin moves by a few bins per push), where a sorted window would
/// move half its length on every push.
#[derive(Clone, Debug)]
pub struct RunningMedian {
    window: usize,
    /// Bins of the values in the window, oldest first.
    ring: VecDeque<u32>,
    counts: Vec<u32>,
    /// The median's bin, and how many values lie in lower bins.
    at: usize,
    below: usize,
}

/// Mantissa bits dropped from a value's bits to give its bin.
const BIN_SHIFT: u32 = 45;
/// Non-negative finite f64s have bits below 2⁶³; shifted, below 2¹⁸.
const BINS: usize = 1 << (63 - BIN_SHIFT);

impl RunningMedian {
    /// An empty median over the last `window` values.
    pub fn new(window: usize) -> Self {
        RunningMedian {
            window: window.max(1),
            ring: VecDeque::with_capacity(window.max(1)),
            counts: vec![0; BINS],
            at: 0,
            below: 0,
        }
    }

    fn bin(value: f64) -> usize {
        (value.abs().to_bits() >> BIN_SHIFT) as usize
    }

    /// How many values the window holds.
    pub fn len(&self) -> usize {
        self.ring.len()
    }

    /// Whether no value has been pushed.
    pub fn is_empty(&self) -> bool {
        self.ring.is_empty()
    }

    /// Takes `value` (finite) in, and the oldest value out once the window is full.
    pub fn push(&mut self, value: f64) {
        debug_assert!(value.is_finite());
        let bin = Self::bin(value);
        if self.ring.is_empty() {
            // Start at the first value's bin, not at bin 0: the walk there
            // would cross some 10⁵ empty bins in one push.
            self.at = bin;
            self.below = 0;
        }
        self.counts[bin] += 1;
        if bin < self.at {
            self.below += 1;
        }
        self.ring.push_back(bin as u32);
        if self.ring.len() > self.window {
            let old = self.ring.pop_front().expect("non-empty") as usize;
            self.counts[old] -= 1;
            if old < self.at {
                self.below -= 1;
            }
        }
        // The median is the value of rank len / 2 (as the batch segmenter's
        // select_nth takes it): move `at` to the bin holding that rank.
        let rank = self.ring.len() / 2;
        loop {
            if self.below > rank {
                self.at -= 1;
                self.below -= self.counts[self.at] as usize;
            } else if self.below + self.counts[self.at] as usize <= rank {
                self.below += self.counts[self.at] as usize;
                self.at += 1;
            } else {
                break;
            }
        }
    }

    /// The median (the middle of its bin), or `None` while empty.
    pub fn median(&self) -> Option<f64> {
        if self.ring.is_empty() {
            return None;
        }
        Some(f64::from_bits(
            ((self.at as u64) << BIN_SHIFT) | (1 << (BIN_SHIFT - 1)),
        ))
    }
}

/// The batch detector made causal: push samples one at a time, and each
/// push says whether a collision's onset was just found (the onset may lie
/// up to 10 samples back). Memory and time per sample are constant.
///
/// ```
/// use rlcnn::monitor::detector::{CausalDetector, DetectorParams};
/// let mut detector = CausalDetector::new(DetectorParams::default(), 8192).unwrap();
/// let mut onsets = Vec::new();
/// for t in 0..3000usize {
///     let wobble = ((t * 7919) % 13) as f32 * 0.01; // a little "noise"
///     let hit = if (1500..1520).contains(&t) { 5.0 } else { 0.0 };
///     if let Some(onset) = detector.push(&[wobble + hit, 0.0, 9.81, 0.0, 0.0, 0.0]) {
///         onsets.push(onset);
///     }
/// }
/// assert_eq!(onsets, vec![1500]);
/// ```
#[derive(Clone, Debug)]
pub struct CausalDetector {
    params: DetectorParams,
    baseline: RunningBaseline,
    noise: RunningMedian,
    /// The last [`MAX_BACKTRACK`] deviations, for backtracking: sample t's at
    /// `t % MAX_BACKTRACK`.
    recent: [f64; MAX_BACKTRACK],
    pushed: usize,
    resume_at: usize,
    /// The readings' step, over the whole stream (a sensor's step does not change).
    quantum: StepQuantum,
}

impl CausalDetector {
    /// A detector with σ taken over the last `noise_window_samples` finite
    /// deviations; refuses what [`DetectorParams::validate`] refuses and a
    /// noise window shorter than 64 samples or longer than
    /// [`DetectorParams::MAX_SAMPLES`].
    pub fn new(params: DetectorParams, noise_window_samples: usize) -> Result<Self> {
        params.validate()?;
        if !(MIN_NOISE_SAMPLES..=DetectorParams::MAX_SAMPLES).contains(&noise_window_samples) {
            return Err(Error::InvalidArgument(format!(
                "the noise window must be from {MIN_NOISE_SAMPLES} to {} samples, not {noise_window_samples}",
                DetectorParams::MAX_SAMPLES
            )));
        }
        Ok(CausalDetector {
            params,
            baseline: RunningBaseline::new(params.baseline_samples),
            noise: RunningMedian::new(noise_window_samples),
            recent: [f64::NAN; MAX_BACKTRACK],
            pushed: 0,
            resume_at: params.baseline_samples,
            quantum: StepQuantum::default(),
        })
    }

    /// The parameters it detects with.
    pub fn params(&self) -> &DetectorParams {
        &self.params
    }

    /// Samples pushed so far.
    pub fn samples_pushed(&self) -> usize {
        self.pushed
    }

    /// The current noise scale σ, once enough finite deviations were seen
    /// (never below [`noise_floor`] of the readings' step).
    pub fn noise_scale(&self) -> Option<f64> {
        if self.noise.len() < MIN_NOISE_SAMPLES {
            return None;
        }
        let floor = noise_floor(self.quantum.min_step);
        self.noise.median().map(|m| (m / CHI3_MEDIAN).max(floor))
    }

    /// Takes the next sample; returns the onset (absolute sample index) of
    /// a collision detected at it.
    pub fn push(&mut self, sample: &Sample) -> Option<usize> {
        let t = self.pushed;
        let w = self.params.baseline_samples;
        let d = self.baseline.push(sample);
        self.quantum.push(sample, true);
        let mut onset = None;
        if t >= self.resume_at {
            if let Some(sigma) = self.noise_scale() {
                if d > self.params.threshold_k * sigma {
                    let low = self.params.backtrack_k * sigma;
                    let mut at = t;
                    while at > w
                        && t - at < MAX_BACKTRACK
                        && self.recent[(at - 1) % MAX_BACKTRACK] > low
                    {
                        at -= 1;
                    }
                    onset = Some(at);
                    self.resume_at = at + self.params.refractory_samples;
                }
            }
        }
        if t >= w && d.is_finite() {
            self.noise.push(d);
        }
        self.recent[t % MAX_BACKTRACK] = d;
        self.pushed += 1;
        onset
    }
}

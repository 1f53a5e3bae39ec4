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
//! rests for `refractory_samples` (one window per collision).

use crate::model::WINDOW_SAMPLES;
use crate::recording::Recording;
use crate::window::Window;

/// Detector parameters; the defaults are the ones `rlcnn segment` records.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectorParams {
    pub threshold_k: f64,
    pub backtrack_k: f64,
    pub baseline_samples: usize,
    pub refractory_samples: usize,
}

impl Default for DetectorParams {
    fn default() -> Self {
        DetectorParams {
            threshold_k: 8.0,
            backtrack_k: 3.0,
            baseline_samples: 300,
            refractory_samples: WINDOW_SAMPLES,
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

/// The acceleration deviation d[t] (0 for t < baseline_samples).
fn deviation(recording: &Recording, baseline: usize) -> Vec<f64> {
    let accel = |t: usize| -> [f64; 3] { std::array::from_fn(|a| recording.samples[t][a] as f64) };
    // Running sum of the previous `baseline` samples, per axis.
    let mut sum = [0.0f64; 3];
    (0..recording.len())
        .map(|t| {
            let a = accel(t);
            let d = if t >= baseline {
                a.iter()
                    .zip(&sum)
                    .map(|(v, s)| (v - s / baseline as f64).powi(2))
                    .sum::<f64>()
                    .sqrt()
            } else {
                0.0
            };
            let old = if t >= baseline {
                accel(t - baseline)
            } else {
                [0.0; 3]
            };
            for ((s, v), o) in sum.iter_mut().zip(a).zip(old) {
                *s += v - o;
            }
            d
        })
        .collect()
}

/// Onset samples of every collision, in order.
pub fn detect_onsets(recording: &Recording, params: &DetectorParams) -> Vec<usize> {
    let w = params.baseline_samples.max(1);
    if recording.len() <= w {
        return Vec::new();
    }
    let d = deviation(recording, w);
    let mut tail: Vec<f64> = d[w..].to_vec();
    let mid = tail.len() / 2;
    let (_, median, _) = tail.select_nth_unstable_by(mid, f64::total_cmp);
    let sigma = (*median / CHI3_MEDIAN).max(f64::MIN_POSITIVE);
    let (high, low) = (params.threshold_k * sigma, params.backtrack_k * sigma);
    let mut onsets = Vec::new();
    let mut t = w;
    while t < d.len() {
        if d[t] > high {
            let mut onset = t;
            while onset > w && t - onset < MAX_BACKTRACK && d[onset - 1] > low {
                onset -= 1;
            }
            onsets.push(onset);
            t = onset + params.refractory_samples.max(1);
        } else {
            t += 1;
        }
    }
    onsets
}

/// Cuts the window of each onset: `pre_trigger_samples` before it, 400 in all.
pub fn segment(
    recording: &Recording,
    params: &DetectorParams,
    pre_trigger_samples: usize,
) -> Vec<Segment> {
    detect_onsets(recording, params)
        .into_iter()
        .map(|onset| {
            let window = match onset.checked_sub(pre_trigger_samples) {
                Some(start) if start + WINDOW_SAMPLES <= recording.len() => {
                    let values = recording.samples[start..start + WINDOW_SAMPLES]
                        .iter()
                        .flat_map(|s| s.iter().copied())
                        .collect();
                    Ok(Window::from_values(values).expect("400 × 6 values"))
                }
                _ => Err(crate::window::Rejection::TooCloseToEdge {
                    onset_sample: onset,
                    recording_samples: recording.len(),
                }),
            };
            Segment {
                onset_sample: onset,
                window,
            }
        })
        .collect()
}

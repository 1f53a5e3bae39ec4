//! The statistics of repeated runs: mean ± sample standard deviation, and
//! the paired comparison of two models with a bootstrap interval.

use serde::Serialize;

use crate::core::rng::SplitMix64;

/// Resamples of [`paired`]'s bootstrap.
pub const BOOTSTRAP_RESAMPLES: usize = 10_000;
/// The bootstrap's default seed (the interval is reproducible).
pub const BOOTSTRAP_SEED: u64 = 1;

/// The mean of `values` (`None` when empty).
pub fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

/// The sample standard deviation (n − 1 in the denominator; `None` for
/// fewer than two values).
///
/// ```
/// use rlcnn::research::protocol::stats::sample_sd;
/// assert!((sample_sd(&[1.0, 2.0, 3.0, 4.0]).unwrap() - 1.290_994).abs() < 1e-6);
/// assert_eq!(sample_sd(&[0.5]), None);
/// ```
pub fn sample_sd(values: &[f64]) -> Option<f64> {
    if values.len() < 2 {
        return None;
    }
    let m = mean(values)?;
    let squares: f64 = values.iter().map(|v| (v - m) * (v - m)).sum();
    Some((squares / (values.len() - 1) as f64).sqrt())
}

/// Mean ± sample standard deviation of one figure over repeats.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MeanSd {
    /// Values summarized.
    pub n: usize,
    /// Their mean.
    pub mean: f64,
    /// Their sample standard deviation (`None` for one value).
    pub sd: Option<f64>,
}

impl MeanSd {
    /// Of `values`; `None` when empty.
    pub fn of(values: &[f64]) -> Option<MeanSd> {
        Some(MeanSd {
            n: values.len(),
            mean: mean(values)?,
            sd: sample_sd(values),
        })
    }
}

/// The percentile bootstrap interval of the mean of `values`: `resamples`
/// resamples with replacement drawn with `seed`, the `(1 − level) / 2` and
/// `(1 + level) / 2` quantiles of their means (nearest rank). `None` when
/// `values` is empty or `resamples` is 0.
pub fn bootstrap_mean_interval(
    values: &[f64],
    resamples: usize,
    seed: u64,
    level: f64,
) -> Option<(f64, f64)> {
    if values.is_empty() || resamples == 0 {
        return None;
    }
    let n = values.len();
    let mut rng = SplitMix64::new(seed);
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| {
            let sum: f64 = (0..n)
                .map(|_| values[(rng.next_u64() % n as u64) as usize])
                .sum();
            sum / n as f64
        })
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((resamples - 1) as f64 * q).round() as usize];
    Some((at((1.0 - level) / 2.0), at((1.0 + level) / 2.0)))
}

/// Two models compared over the same (case, repeat) pairs.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairedComparison {
    /// Each pair's difference, first model minus second.
    pub differences: Vec<f64>,
    /// Their mean.
    pub mean: f64,
    /// Their sample standard deviation (`None` for one pair).
    pub sd: Option<f64>,
    /// The bootstrap 95 % interval of the mean difference.
    pub interval_95: (f64, f64),
    /// Resamples drawn.
    pub resamples: usize,
    /// The bootstrap's seed.
    pub seed: u64,
}

/// Compares two models from their per-pair differences (first minus
/// second); `None` when there are none.
///
/// ```
/// use rlcnn::research::protocol::stats::paired;
/// let c = paired(vec![1.0, 2.0, 3.0, 4.0], 10_000, 1).unwrap();
/// assert_eq!(c.mean, 2.5);
/// assert!(c.interval_95.0 <= 2.5 && 2.5 <= c.interval_95.1);
/// ```
pub fn paired(differences: Vec<f64>, resamples: usize, seed: u64) -> Option<PairedComparison> {
    let mean = mean(&differences)?;
    let interval_95 = bootstrap_mean_interval(&differences, resamples, seed, 0.95)?;
    Some(PairedComparison {
        sd: sample_sd(&differences),
        mean,
        interval_95,
        resamples,
        seed,
        differences,
    })
}

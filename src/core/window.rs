//! One input window: 400 samples × 6 axes, time-major, as the model sees it.

use crate::core::model::{AXES, AXIS_NAMES, WINDOW_SAMPLES};

/// Values in one window.
pub const WINDOW_VALUES: usize = WINDOW_SAMPLES * AXES;

/// One IMU sample: ax, ay, az (m/s²), gx, gy, gz (rad/s), as recorded.
pub type Sample = [f32; AXES];

/// 400 × 6 values, sample-major (`values[sample * 6 + axis]`), axis order
/// ax, ay, az, gx, gy, gz. Before [`crate::core::weights::Normalization::apply`] these
/// are recorded values; after it, the model input.
#[derive(Clone, Debug, PartialEq)]
pub struct Window {
    values: Vec<f32>,
}

impl Window {
    /// Takes exactly [`WINDOW_VALUES`] values; returns them back otherwise.
    pub fn from_values(values: Vec<f32>) -> Result<Self, Vec<f32>> {
        if values.len() == WINDOW_VALUES {
            Ok(Window { values })
        } else {
            Err(values)
        }
    }

    /// The values, sample-major.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// The values, sample-major, to change in place.
    pub fn values_mut(&mut self) -> &mut [f32] {
        &mut self.values
    }

    /// The value of `axis` at `sample`.
    pub fn value(&self, sample: usize, axis: usize) -> f32 {
        self.values[sample * AXES + axis]
    }

    /// The first (sample, axis) whose magnitude reaches `full_scale[axis]`.
    pub fn first_clipped(&self, full_scale: &[f32; AXES]) -> Option<(usize, usize)> {
        first_clipped(&self.values, full_scale)
    }

    /// The first (sample, axis) holding NaN or ±Inf.
    pub fn first_non_finite(&self) -> Option<(usize, usize)> {
        first_non_finite(&self.values)
    }

    /// Why the window cannot be localized as it stands: a non-finite value
    /// first, else a clipped one (with `full_scale`), else `None`.
    pub fn check(&self, full_scale: Option<&[f32; AXES]>) -> Option<Rejection> {
        check_values(&self.values, full_scale)
    }
}

/// The first (sample, axis) of sample-major `values` whose magnitude reaches
/// `full_scale[axis]`.
pub fn first_clipped(values: &[f32], full_scale: &[f32; AXES]) -> Option<(usize, usize)> {
    values
        .iter()
        .enumerate()
        .position(|(i, v)| v.abs() >= full_scale[i % AXES])
        .map(|i| (i / AXES, i % AXES))
}

/// The first (sample, axis) of sample-major `values` holding NaN or ±Inf.
pub fn first_non_finite(values: &[f32]) -> Option<(usize, usize)> {
    values
        .iter()
        .position(|v| !v.is_finite())
        .map(|i| (i / AXES, i % AXES))
}

/// [`Window::check`] on one window's sample-major values.
pub fn check_values(values: &[f32], full_scale: Option<&[f32; AXES]>) -> Option<Rejection> {
    if let Some((sample, axis)) = first_non_finite(values) {
        return Some(Rejection::NonFinite { sample, axis });
    }
    let (sample, axis) = first_clipped(values, full_scale?)?;
    Some(Rejection::Clipped { sample, axis })
}

/// Why a window got no localization. Each rejected window still gets an output row.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// NaN or ±Inf in the recorded values.
    NonFinite {
        /// The first such value's sample (within the window, or the stream).
        sample: usize,
        /// Its axis (0–5: ax, ay, az, gx, gy, gz).
        axis: usize,
    },
    /// A value at or beyond the sensor's full scale: the sensor clipped, and
    /// the waveform is not the one the model learnt.
    Clipped {
        /// The first such value's sample (within the window, or the stream).
        sample: usize,
        /// Its axis (0–5: ax, ay, az, gx, gy, gz).
        axis: usize,
    },
    /// The collision is too close to the start or end of its recording for
    /// a whole window.
    TooCloseToEdge {
        /// The collision's onset.
        onset_sample: usize,
        /// Samples in the recording (or pushed when the stream ended).
        recording_samples: usize,
    },
}

impl Rejection {
    /// A short machine-friendly code for summaries.
    pub fn code(&self) -> &'static str {
        match self {
            Rejection::NonFinite { .. } => "non-finite",
            Rejection::Clipped { .. } => "clipped",
            Rejection::TooCloseToEdge { .. } => "too-close-to-edge",
        }
    }
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::NonFinite { sample, axis } => write!(
                f,
                "non-finite value (NaN or Inf) at sample {sample}, axis {}",
                AXIS_NAMES[*axis]
            ),
            Rejection::Clipped { sample, axis } => write!(
                f,
                "sensor clipped: value at or beyond full scale at sample {sample}, axis {}",
                AXIS_NAMES[*axis]
            ),
            Rejection::TooCloseToEdge {
                onset_sample,
                recording_samples,
            } => write!(
                f,
                "onset at sample {onset_sample} is too close to the start or end of the recording \
                 ({recording_samples} samples) for a whole window"
            ),
        }
    }
}

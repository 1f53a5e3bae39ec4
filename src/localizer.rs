//! The public entry point: raw windows in, one answer per window out.

use std::sync::Arc;

use crate::backend::reference::ReferenceBackend;
use crate::backend::Backend;
use crate::core::localization::Localization;
use crate::core::weights::ModelWeights;
use crate::core::window::{Rejection, Window};
use crate::error::Result;

/// The answer for one window: a localization, or why there is none.
pub type Scored = std::result::Result<Localization, Rejection>;

/// Validates, normalizes (as the weights' metadata says) and localizes windows.
///
/// ```
/// use std::sync::Arc;
/// use rlcnn::{Localizer, Window, core::model::Architecture};
/// use rlcnn::core::weights::{InitOptions, ModelWeights};
/// let weights = Arc::new(ModelWeights::random(Architecture::RlCnn, InitOptions { seed: 3, randomize_statistics: false }));
/// let localizer = Localizer::reference(weights);
/// let window = Window::from_values(vec![0.5; 2400]).unwrap();
/// let answers = localizer.localize(vec![window]).unwrap();
/// assert!(answers[0].is_ok());
/// ```
pub struct Localizer {
    weights: Arc<ModelWeights>,
    backend: Box<dyn Backend>,
    /// Per-axis full scale of the sensor, in recorded units; windows reaching
    /// it are rejected as clipped. `None`: no check.
    full_scale: Option<[f32; crate::core::model::AXES]>,
}

impl Localizer {
    pub fn new(weights: Arc<ModelWeights>, backend: Box<dyn Backend>) -> Self {
        Localizer {
            weights,
            backend,
            full_scale: None,
        }
    }

    /// A localizer on the f64 CPU reference backend (the oracle: slow).
    pub fn reference(weights: Arc<ModelWeights>) -> Self {
        let backend = Box::new(ReferenceBackend::new(weights.clone()));
        Localizer::new(weights, backend)
    }

    /// A localizer on the native CPU backend (every core, f32, the best SIMD).
    pub fn cpu(weights: Arc<ModelWeights>) -> Result<Self> {
        let backend = Box::new(crate::backend::cpu::CpuBackend::new(weights.clone())?);
        Ok(Localizer::new(weights, backend))
    }

    /// Rejects windows whose values reach the sensor's full scale (per axis,
    /// in the recording's units, before normalization).
    pub fn with_full_scale(mut self, full_scale: [f32; crate::core::model::AXES]) -> Self {
        self.full_scale = Some(full_scale);
        self
    }

    pub fn weights(&self) -> &ModelWeights {
        &self.weights
    }

    pub fn backend(&self) -> &dyn Backend {
        self.backend.as_ref()
    }

    /// One answer per input window, in input order. Windows with non-finite
    /// values are rejected; the others are normalized and scored.
    pub fn localize(&self, windows: Vec<Window>) -> Result<Vec<Scored>> {
        let mut answers: Vec<Option<Scored>> = Vec::with_capacity(windows.len());
        let mut valid = Vec::with_capacity(windows.len());
        let mut valid_at = Vec::with_capacity(windows.len());
        for (i, mut window) in windows.into_iter().enumerate() {
            let clipped = self
                .full_scale
                .as_ref()
                .and_then(|fs| window.first_clipped(fs));
            match (window.first_non_finite(), clipped) {
                (Some((sample, axis)), _) => {
                    answers.push(Some(Err(Rejection::NonFinite { sample, axis })))
                }
                (None, Some((sample, axis))) => {
                    answers.push(Some(Err(Rejection::Clipped { sample, axis })))
                }
                (None, None) => {
                    self.weights.metadata.normalization.apply(&mut window);
                    valid.push(window);
                    valid_at.push(i);
                    answers.push(None);
                }
            }
        }
        let outputs = self.backend.infer(&valid)?;
        let architecture = self.weights.model.architecture;
        for (i, out) in valid_at.into_iter().zip(outputs) {
            answers[i] = Some(Ok(out.localization(architecture)));
        }
        Ok(answers
            .into_iter()
            .map(|a| a.expect("every window answered"))
            .collect())
    }
}

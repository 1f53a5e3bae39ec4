//! The public entry point: raw windows in, one answer per window out.

use std::sync::Arc;

use crate::backend::reference::ReferenceBackend;
use crate::backend::{Backend, BackendChoice, BuildOptions, Precision};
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

// A controller shares one localizer between its threads: this fails to
// compile if a field ever stops being Send + Sync.
const _: () = {
    const fn shared_between_threads<T: Send + Sync>() {}
    shared_between_threads::<Localizer>();
};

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

/// Builds a [`Localizer`] together with its backend, so the backend always
/// runs the weights whose normalization the localizer applies.
///
/// ```
/// use std::sync::Arc;
/// use rlcnn::backend::{BackendChoice, Precision};
/// use rlcnn::core::model::Architecture;
/// use rlcnn::core::weights::{InitOptions, ModelWeights};
/// use rlcnn::{Localizer, Window};
/// let weights = Arc::new(ModelWeights::random(Architecture::Gru, InitOptions { seed: 1, randomize_statistics: false }));
/// let localizer = Localizer::builder(weights)
///     .backend(BackendChoice::Cpu)
///     .threads(1)
///     .precision(Precision::F16)
///     .build()?;
/// assert!(localizer.backend().describe().contains("1 threads, f16"));
/// let answers = localizer.localize(vec![Window::from_values(vec![0.5; 2400]).unwrap()])?;
/// assert!(answers[0].is_ok());
/// # Ok::<(), rlcnn::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct LocalizerBuilder {
    weights: Arc<ModelWeights>,
    choice: BackendChoice,
    options: BuildOptions,
    full_scale: Option<[f32; crate::core::model::AXES]>,
}

impl Localizer {
    /// A builder on `weights`: [`BackendChoice::Auto`] (a hardware GPU, else
    /// the native CPU backend), f32, every core, unless told otherwise.
    pub fn builder(weights: Arc<ModelWeights>) -> LocalizerBuilder {
        LocalizerBuilder {
            weights,
            choice: BackendChoice::Auto,
            options: BuildOptions::default(),
            full_scale: None,
        }
    }
}

impl LocalizerBuilder {
    /// Which backend runs the model.
    pub fn backend(mut self, choice: BackendChoice) -> Self {
        self.choice = choice;
        self
    }

    /// The GPU adapter whose name contains `name` (case-insensitive).
    pub fn adapter_name(mut self, name: &str) -> Self {
        self.options.adapter.name = Some(name.into());
        self
    }

    /// The GPU adapter at `index` in [`crate::backend::gpu::list_adapters`]'s
    /// order (as `rlcnn info` numbers them).
    pub fn adapter_index(mut self, index: usize) -> Self {
        self.options.adapter.index = Some(index);
        self
    }

    /// How long one GPU submission may take before the typed timeout error.
    pub fn gpu_timeout(mut self, timeout: std::time::Duration) -> Self {
        self.options.adapter.wait_timeout = Some(timeout);
        self
    }

    /// Storage of the dense weights (GPU and CPU backends).
    pub fn precision(mut self, precision: Precision) -> Self {
        self.options.precision = precision;
        self
    }

    /// Windows per GPU submission (lowered to what the adapter allows).
    pub fn max_batch(mut self, max_batch: u32) -> Self {
        self.options.max_batch = max_batch;
        self
    }

    /// Threads of the CPU backends.
    pub fn threads(mut self, threads: usize) -> Self {
        self.options.cpu_threads = Some(threads);
        self
    }

    /// The CPU backend's instruction set (one the CPU lacks is refused at build).
    pub fn cpu_isa(mut self, isa: crate::backend::cpu::kernels::Isa) -> Self {
        self.options.cpu_isa = Some(isa);
        self
    }

    /// Rejects windows reaching the sensor's full scale (see
    /// [`Localizer::with_full_scale`]).
    pub fn full_scale(mut self, full_scale: [f32; crate::core::model::AXES]) -> Self {
        self.full_scale = Some(full_scale);
        self
    }

    /// Builds the backend on the weights, then the localizer.
    pub fn build(self) -> Result<Localizer> {
        let backend = crate::backend::build_with(self.choice, self.weights.clone(), &self.options)?;
        let localizer = Localizer::new(self.weights, backend);
        Ok(match self.full_scale {
            Some(fs) => localizer.with_full_scale(fs),
            None => localizer,
        })
    }
}

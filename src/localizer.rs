//! The public entry point: raw windows in, one answer per window out.

use std::sync::{Arc, Mutex};

use crate::backend::reference::ReferenceBackend;
use crate::backend::{
    Backend, BackendChoice, BatchOutputs, BuildEvent, BuildOptions, OutputShape, Precision,
};
use crate::core::layout::Layout;
use crate::core::localization::Localization;
use crate::core::model::AXES;
use crate::core::weights::ModelWeights;
use crate::core::window::{check_values, Rejection, Window, WINDOW_VALUES};
use crate::error::{try_reserve_for, Error, Result};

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
    /// Regions per group of the answers ([`ModelWeights::region_shape`]).
    region_shape: Vec<usize>,
    /// The layout those groups and regions are named from.
    layout: Layout,
    backend: Box<dyn Backend>,
    /// Per-axis full scale of the sensor, in recorded units; windows reaching
    /// it are rejected as clipped. `None`: no check.
    full_scale: Option<[f32; AXES]>,
    /// The hot path's buffers, kept and grown between calls.
    hot: Mutex<HotPath>,
}

/// The layout answers of `weights` are named from: the metadata's when it
/// fits the model, else names only for the model's own shape.
fn answer_layout(weights: &ModelWeights) -> Layout {
    let shape = weights.region_shape();
    if weights.metadata.layout.shape() == shape {
        weights.metadata.layout.clone()
    } else {
        Layout::from_shape(&shape)
    }
}

/// What [`Localizer::localize_into`] keeps between calls so that it
/// allocates nothing once it has seen a batch size.
struct HotPath {
    /// The valid windows, normalized, back to back.
    normalized: Vec<f32>,
    /// Where each valid window sits in the caller's batch.
    valid_at: Vec<usize>,
    /// The valid windows' stage outputs.
    outputs: BatchOutputs,
}

// A controller shares one localizer between its threads: this fails to
// compile if a field ever stops being Send + Sync.
const _: () = {
    const fn shared_between_threads<T: Send + Sync>() {}
    shared_between_threads::<Localizer>();
};

impl Localizer {
    /// A localizer running `backend`, which must have been built on `weights` (prefer [`Localizer::builder`], which guarantees it).
    pub fn new(weights: Arc<ModelWeights>, backend: Box<dyn Backend>) -> Self {
        let hot = HotPath {
            normalized: Vec::new(),
            valid_at: Vec::new(),
            outputs: BatchOutputs::new(OutputShape::of(&weights.model)),
        };
        Localizer {
            layout: answer_layout(&weights),
            region_shape: weights.region_shape(),
            weights,
            backend,
            full_scale: None,
            hot: Mutex::new(hot),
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
    pub fn with_full_scale(mut self, full_scale: [f32; AXES]) -> Self {
        self.full_scale = Some(full_scale);
        self
    }

    /// The weights (model, normalization, provenance).
    pub fn weights(&self) -> &ModelWeights {
        &self.weights
    }

    /// The port layout the answers' groups and regions belong to (names
    /// for outputs: [`Localization`]'s indices are this layout's): the
    /// weights' metadata layout, or one of names only
    /// ([`Layout::from_shape`]) when that does not fit the model.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Regions per group of the answers (the layout's shape).
    pub fn region_shape(&self) -> &[usize] {
        &self.region_shape
    }

    /// The backend that runs the model.
    pub fn backend(&self) -> &dyn Backend {
        self.backend.as_ref()
    }

    /// The sensor's full scale windows are checked against, if set.
    pub fn full_scale(&self) -> Option<&[f32; AXES]> {
        self.full_scale.as_ref()
    }

    /// One window's answer, from its 400 × 6 recorded values (sample-major,
    /// as [`Window`] holds them). Allocates nothing after the first call on
    /// the reference and native CPU backends with one thread (see
    /// [`Localizer::localize_into`]).
    ///
    /// ```
    /// use std::sync::Arc;
    /// use rlcnn::{Localizer, core::model::Architecture};
    /// use rlcnn::backend::BackendChoice;
    /// use rlcnn::core::weights::{InitOptions, ModelWeights};
    /// let weights = Arc::new(ModelWeights::random(Architecture::RlCnn, InitOptions { seed: 3, randomize_statistics: false }));
    /// let localizer = Localizer::builder(weights).backend(BackendChoice::Cpu).threads(1).build()?;
    /// let answer = localizer.localize_one(&[0.5; 2400])?;
    /// assert!(answer.is_ok());
    /// # Ok::<(), rlcnn::Error>(())
    /// ```
    pub fn localize_one(&self, window: &[f32; WINDOW_VALUES]) -> Result<Scored> {
        let mut out = [Err(Rejection::NonFinite { sample: 0, axis: 0 })];
        self.localize_into(window, &mut out)?;
        let [answer] = out;
        Ok(answer)
    }

    /// The answers for `out.len()` windows whose recorded values lie back to
    /// back in `windows` (`out.len()` × 2 400 values), into `out`, in order:
    /// the batch call of a real-time loop. Windows are checked and
    /// normalized into buffers the localizer keeps, and the backend writes
    /// its outputs ([`Backend::run`]) into buffers kept too, so once a batch
    /// size has been seen this allocates nothing on the reference and native
    /// CPU backends with one thread. With several threads the reference
    /// starts its extra threads per call and the CPU backend's pool
    /// allocates a queue block about every 63 calls; the GPU backend
    /// allocates only inside wgpu (a command encoder and submission, the
    /// upload's staging and the read-back's mapping, per submission of up to
    /// its maximum batch).
    pub fn localize_into(&self, windows: &[f32], out: &mut [Scored]) -> Result<()> {
        if windows.len() != out.len() * WINDOW_VALUES {
            return Err(Error::InvalidArgument(format!(
                "localize_into: {} values for {} windows; expected {} ({} per window)",
                windows.len(),
                out.len(),
                out.len() * WINDOW_VALUES,
                WINDOW_VALUES
            )));
        }
        let mut hot = self.hot.lock().unwrap_or_else(|e| e.into_inner());
        let HotPath {
            normalized,
            valid_at,
            outputs,
        } = &mut *hot;
        normalized.clear();
        valid_at.clear();
        // A batch too large for memory is an error, not an abort: every
        // buffer the batch needs is reserved before any is written.
        try_reserve_for(normalized, windows.len(), "the normalized windows")?;
        try_reserve_for(valid_at, out.len(), "the batch's window positions")?;
        outputs.resize(out.len())?;
        let normalization = &self.weights.metadata.normalization;
        for (i, (values, answer)) in windows
            .chunks_exact(WINDOW_VALUES)
            .zip(out.iter_mut())
            .enumerate()
        {
            match check_values(values, self.full_scale.as_ref()) {
                Some(rejection) => *answer = Err(rejection),
                None => {
                    let at = normalized.len();
                    normalized.extend_from_slice(values);
                    normalization.apply_to_values(&mut normalized[at..]);
                    valid_at.push(i);
                }
            }
        }
        if valid_at.is_empty() {
            return Ok(());
        }
        outputs.resize(valid_at.len())?;
        self.backend.run(normalized, outputs.as_mut())?;
        for (k, &i) in valid_at.iter().enumerate() {
            out[i] = Ok(outputs.localization(k, &self.region_shape));
        }
        Ok(())
    }

    /// One answer per input window, in input order. Windows with non-finite
    /// values are rejected; the others are normalized and scored: the path
    /// of [`Localizer::localize_into`], on the windows laid back to back.
    pub fn localize(&self, windows: Vec<Window>) -> Result<Vec<Scored>> {
        let mut values = Vec::new();
        try_reserve_for(&mut values, windows.len() * WINDOW_VALUES, "the windows")?;
        for window in &windows {
            values.extend_from_slice(window.values());
        }
        drop(windows);
        let mut answers =
            vec![Err(Rejection::NonFinite { sample: 0, axis: 0 }); values.len() / WINDOW_VALUES];
        self.localize_into(&values, &mut answers)?;
        Ok(answers)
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
    full_scale: Option<[f32; AXES]>,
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
    #[cfg(feature = "gpu")]
    pub fn adapter_name(mut self, name: &str) -> Self {
        self.options.adapter.name = Some(name.into());
        self
    }

    /// The GPU adapter at `index` in [`crate::backend::gpu::list_adapters`]'s
    /// order (as `rlcnn info` numbers them).
    #[cfg(feature = "gpu")]
    pub fn adapter_index(mut self, index: usize) -> Self {
        self.options.adapter.index = Some(index);
        self
    }

    /// How long one GPU submission may take before the typed timeout error.
    #[cfg(feature = "gpu")]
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
    #[cfg(feature = "gpu")]
    pub fn max_batch(mut self, max_batch: u32) -> Self {
        self.options.max_batch = max_batch;
        self
    }

    /// The GPU kernel variant for the dense and convolution layers, instead
    /// of the one measured once per adapter, driver and model and cached
    /// ([`crate::backend::gpu::GpuBackend::with_measured_kernels`]).
    #[cfg(feature = "gpu")]
    pub fn kernels(mut self, variant: crate::backend::gpu::params::KernelVariant) -> Self {
        self.options.kernels = Some(variant);
        self
    }

    /// Threads of the CPU backends: 0 is every core; more than
    /// [`crate::backend::max_cpu_threads`] makes [`LocalizerBuilder::build`]
    /// fail, whichever backend was chosen ([`crate::backend::cpu_threads`]).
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
    pub fn full_scale(mut self, full_scale: [f32; AXES]) -> Self {
        self.full_scale = Some(full_scale);
        self
    }

    /// Builds the backend on the weights, then the localizer.
    pub fn build(self) -> Result<Localizer> {
        self.build_reporting(&mut |_| {})
    }

    /// [`LocalizerBuilder::build`], telling `on_event` what a program
    /// should show on the way (a software adapter, the kernel pick and its
    /// choice: see [`crate::backend::build_reporting`]).
    pub fn build_reporting(self, on_event: &mut dyn FnMut(BuildEvent)) -> Result<Localizer> {
        let backend = crate::backend::build_reporting(
            self.choice,
            self.weights.clone(),
            &self.options,
            on_event,
        )?;
        let localizer = Localizer::new(self.weights, backend);
        Ok(match self.full_scale {
            Some(fs) => localizer.with_full_scale(fs),
            None => localizer,
        })
    }
}

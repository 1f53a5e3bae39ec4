//! rlcnn for Python: the [`rlcnn::Localizer`], the collision monitor and the
//! segmenter over numpy arrays, thin over the Rust library (PyO3 + rust-numpy).
//!
//! What the binding keeps:
//! - Windows are read without a copy when the array is float32,
//!   C-contiguous and aligned; every other layout numpy hands over
//!   (Fortran order, strides, broadcasts, byte-swapped) and float64 are
//!   copied once, C-ordered, by numpy.
//! - The GIL is released while a backend runs, so Python threads can
//!   localize at once (calls on one localizer take turns inside it).
//! - Every rlcnn error becomes a Python exception carrying rlcnn's message:
//!   `ValueError` for bad arguments and arrays, and under `RlcnnError`,
//!   `WeightsError` for weights files, `InputError` for recordings,
//!   `DeviceError` for the GPU; `MemoryError` when a batch does not fit in
//!   memory. No panic reaches Python (PyO3 would turn one into
//!   `PanicException`, which `except Exception` misses): arguments are
//!   checked first, and allocations that scale with the input are fallible.

mod arrays;
mod columns;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use numpy::{PyArray1, PyArray3, PyArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyMemoryError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use arrays::read_array;
use columns::{layout_dict, Columns};
use rlcnn::backend::{BackendChoice, Precision};
use rlcnn::core::layout::Layout;
use rlcnn::core::model::{AXES, WINDOW_SAMPLES};
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::monitor::{wait_timeout_s, Execution};
use rlcnn::{CollisionMonitor, Localizer, ModelWeights, MonitorEvent, MonitorOptions, Scored};

create_exception!(rlcnn, RlcnnError, PyException, "Any error rlcnn reports.");
create_exception!(
    rlcnn,
    WeightsError,
    RlcnnError,
    "A weights file that cannot be used."
);
create_exception!(
    rlcnn,
    InputError,
    RlcnnError,
    "A recording or windows file that cannot be read."
);
create_exception!(
    rlcnn,
    DeviceError,
    RlcnnError,
    "The GPU failed, timed out, was lost, or none was found."
);

/// [`to_py`] for an error loading weights: a file that cannot be opened is
/// a weights problem too.
fn weights_to_py(error: rlcnn::Error) -> PyErr {
    match error {
        rlcnn::Error::Io { .. } => WeightsError::new_err(error.to_string()),
        other => to_py(other),
    }
}

fn to_py(error: rlcnn::Error) -> PyErr {
    use rlcnn::Error as E;
    let message = error.to_string();
    match error {
        E::InvalidArgument(_) => PyValueError::new_err(message),
        E::CorruptWeights { .. } | E::InvalidWeights { .. } | E::NotImported { .. } => {
            WeightsError::new_err(message)
        }
        E::InvalidInput { .. } | E::Io { .. } => InputError::new_err(message),
        E::NoAdapter(_) | E::Gpu(_) | E::DeviceLost { .. } | E::GpuTimeout { .. } => {
            DeviceError::new_err(message)
        }
        E::OutOfMemory { .. } => PyMemoryError::new_err(message),
        _ => RlcnnError::new_err(message),
    }
}

/// The backend, precision and other options of [`Localizer::builder`].
fn build_localizer(
    weights_path: PathBuf,
    backend: &str,
    precision: &str,
    adapter: Option<String>,
    max_batch: Option<u32>,
    threads: Option<usize>,
) -> PyResult<Localizer> {
    let choice = match backend {
        "auto" => BackendChoice::Auto,
        "cpu" => BackendChoice::Cpu,
        "gpu" => BackendChoice::Gpu,
        "reference" => BackendChoice::Reference,
        other => {
            return Err(PyValueError::new_err(format!(
                "backend {other:?}: expected \"auto\", \"cpu\", \"gpu\" or \"reference\""
            )))
        }
    };
    let precision = match precision {
        "f32" => Precision::F32,
        "f16" => Precision::F16,
        "int8" => Precision::Int8,
        other => {
            return Err(PyValueError::new_err(format!(
                "precision {other:?}: expected \"f32\", \"f16\" or \"int8\""
            )))
        }
    };
    let weights = Arc::new(ModelWeights::load(&weights_path).map_err(weights_to_py)?);
    let mut builder = Localizer::builder(weights)
        .backend(choice)
        .precision(precision);
    if let Some(name) = &adapter {
        builder = builder.adapter_name(name);
    }
    if let Some(n) = max_batch {
        builder = builder.max_batch(n);
    }
    if let Some(n) = threads {
        builder = builder.threads(n);
    }
    builder.build().map_err(to_py)
}

/// Validates, normalizes (as the weights' metadata says) and localizes
/// 400 × 6 IMU windows in recorded units.
#[pyclass(name = "Localizer", module = "rlcnn", frozen)]
struct PyLocalizer {
    inner: Arc<Localizer>,
    /// One batch's answers, kept between calls.
    answers: Mutex<Vec<Scored>>,
}

#[pymethods]
impl PyLocalizer {
    #[new]
    #[pyo3(signature = (weights_path, backend = "auto", precision = "f32", adapter = None, max_batch = None, threads = None))]
    fn new(
        py: Python<'_>,
        weights_path: PathBuf,
        backend: &str,
        precision: &str,
        adapter: Option<String>,
        max_batch: Option<u32>,
        threads: Option<usize>,
    ) -> PyResult<Self> {
        let (backend, precision) = (backend.to_string(), precision.to_string());
        let localizer = py.detach(|| {
            build_localizer(
                weights_path,
                &backend,
                &precision,
                adapter,
                max_batch,
                threads,
            )
        })?;
        Ok(PyLocalizer {
            inner: Arc::new(localizer),
            answers: Mutex::new(Vec::new()),
        })
    }

    /// The backend, as rlcnn describes it (e.g. `cpu (avx2, 2 threads, ...)`).
    #[getter]
    fn backend(&self) -> String {
        self.inner.backend().describe()
    }

    /// The port layout the model localizes on: a dict with `name`,
    /// `groups` (each `{"name": …, "regions": [...]}`), `group_names`,
    /// `region_names` (global order: `localize`'s `region` indexes it) and
    /// `shape` (regions per group).
    #[getter]
    fn layout<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        layout_dict(py, self.inner.layout())
    }

    /// Localizes `x`, float32 or float64, `[N, 400, 6]` or `[400, 6]`.
    /// Returns a dict: `p_upper` [N] (P(group 0)), `half` [N] (the group's
    /// name: "U", "L" in the paper's layout; "" when rejected), `leaf_probs`
    /// [N, M] (the chosen group's region probabilities; M the largest
    /// group's region count, 4 in the paper's layout; NaN past a smaller
    /// group's), `region` [N] (global index into `layout["region_names"]`:
    /// 0 = R1 … 7 = R8 in the paper's; -1 when rejected), `p_region` [N],
    /// `group` [N] (-1 when rejected), `group_name` [N], `p_group` [N],
    /// `region_name` [N], `reason` [N] ("" when scored). For a `[400, 6]`
    /// input the leading axis is dropped. Rejected windows hold NaN
    /// probabilities.
    fn localize<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (values, leading) = read_array(x, &[WINDOW_SAMPLES, AXES], "x")?;
        let n = leading.unwrap_or(1);
        let flat = values
            .as_slice()
            .expect("read_array hands over C-ordered arrays");
        // The backend runs without the GIL, and the answers' buffer is
        // locked only there: a thread holding the GIL never waits on it
        // (which would deadlock against a call that needs the GIL back).
        // `flat` stays borrowed from the array meanwhile (a Python thread
        // writing into that array during the call gets whichever values the
        // backend read).
        let columns = py
            .detach(|| {
                let mut answers = self.answers.lock().unwrap_or_else(|p| p.into_inner());
                rlcnn::error::try_reserve_for(&mut answers, n, "the answers")?;
                answers.resize(n, Err(rlcnn::Rejection::NonFinite { sample: 0, axis: 0 }));
                self.inner.localize_into(flat, &mut answers[..n])?;
                Ok(Columns::of(&answers[..n], self.inner.layout()))
            })
            .map_err(to_py)?;
        columns.into_dict(py, leading.is_none())
    }

    /// Times `runs` calls of the Rust `localize_into` on `x`'s values, in
    /// Rust, with the GIL released; returns each call's seconds. For
    /// `python/bench.py`, which compares them with `localize` called from
    /// Python (what the binding adds).
    #[pyo3(signature = (x, runs = 5))]
    fn _time_native(
        &self,
        py: Python<'_>,
        x: &Bound<'_, PyAny>,
        runs: usize,
    ) -> PyResult<Vec<f64>> {
        let (values, leading) = read_array(x, &[WINDOW_SAMPLES, AXES], "x")?;
        let n = leading.unwrap_or(1);
        let flat = values
            .as_slice()
            .expect("read_array hands over C-ordered arrays");
        py.detach(|| {
            let mut answers = Vec::new();
            rlcnn::error::try_reserve_for(&mut answers, n, "the answers")?;
            answers.resize(n, Err(rlcnn::Rejection::NonFinite { sample: 0, axis: 0 }));
            (0..runs)
                .map(|_| {
                    let start = std::time::Instant::now();
                    self.inner.localize_into(flat, &mut answers)?;
                    Ok(start.elapsed().as_secs_f64())
                })
                .collect::<rlcnn::Result<Vec<f64>>>()
        })
        .map_err(to_py)
    }

    /// A collision monitor on this localizer: push IMU samples, get
    /// collision events. With `inline=True` a collision is localized in the
    /// push that completes its window; otherwise on the monitor's own
    /// thread, and `push` never waits for it.
    #[pyo3(signature = (inline = false))]
    fn monitor(&self, inline: bool) -> PyResult<PyMonitor> {
        let options = MonitorOptions {
            execution: if inline {
                Execution::Inline
            } else {
                Execution::Thread
            },
            ..MonitorOptions::default()
        };
        let monitor = CollisionMonitor::new(self.inner.clone(), options).map_err(to_py)?;
        Ok(PyMonitor {
            inner: Mutex::new(monitor),
            layout: self.inner.layout().clone(),
        })
    }

    fn __repr__(&self) -> String {
        format!("rlcnn.Localizer({})", self.inner.backend().describe())
    }
}

/// One collision the monitor found.
#[pyclass(name = "Event", module = "rlcnn", frozen, get_all)]
#[derive(Clone)]
struct PyEvent {
    /// The onset, counted in samples pushed since the monitor started.
    onset_sample: u64,
    /// The onset in seconds since the first sample.
    onset_time_s: f64,
    /// The region, a global index in the layout (0 (R1) to 7 (R8) in the
    /// paper's), or None when there is none.
    region: Option<i64>,
    /// The region's name in the layout; None when there is none.
    region_name: Option<String>,
    /// Probability of the region within its group; None when there is none.
    p_region: Option<f32>,
    /// The group (the leaf that ran), 0-based; None when there is none.
    group: Option<i64>,
    /// The group's name ("U", "L" in the paper's layout); None when there is none.
    group_name: Option<String>,
    /// P(upper half): the probability of group 0; None when there is none.
    p_upper: Option<f32>,
    /// "" when localized; else why not (a bad value, the stream's end, or
    /// the backend's error).
    reason: String,
    /// From the push that completed the window to the answer, ms; None for
    /// a window the stream's end cut short or a failed localization.
    decision_latency_ms: Option<f64>,
}

#[pymethods]
impl PyEvent {
    fn __repr__(&self) -> String {
        match self.region {
            Some(r) => format!(
                "Event(onset_sample={}, region={}, p_region={:.3})",
                self.onset_sample,
                self.region_name
                    .clone()
                    .unwrap_or_else(|| format!("R{}", r + 1)),
                self.p_region.unwrap_or(f32::NAN)
            ),
            None => format!(
                "Event(onset_sample={}, reason={:?})",
                self.onset_sample, self.reason
            ),
        }
    }
}

fn events_of(events: Vec<MonitorEvent>, layout: &Layout) -> Vec<PyEvent> {
    let (groups, regions) = (layout.group_names(), layout.region_names());
    let name = |names: &[&str], i: usize| names.get(i).map(|s| s.to_string());
    events
        .into_iter()
        .filter_map(|event| match event {
            MonitorEvent::Collision(c) => Some(match &c.answer {
                Ok(l) => PyEvent {
                    onset_sample: c.onset_sample as u64,
                    onset_time_s: c.onset_time_s,
                    region: Some(l.region.index() as i64),
                    region_name: name(&regions, l.region.index()),
                    p_region: Some(l.p_region),
                    group: Some(l.group as i64),
                    group_name: name(&groups, l.group),
                    p_upper: Some(l.p_upper),
                    reason: String::new(),
                    decision_latency_ms: c.decision_latency.map(|d| d.as_secs_f64() * 1e3),
                },
                Err(r) => PyEvent {
                    onset_sample: c.onset_sample as u64,
                    onset_time_s: c.onset_time_s,
                    region: None,
                    region_name: None,
                    p_region: None,
                    group: None,
                    group_name: None,
                    p_upper: None,
                    reason: r.to_string(),
                    decision_latency_ms: c.decision_latency.map(|d| d.as_secs_f64() * 1e3),
                },
            }),
            MonitorEvent::LocalizationFailed {
                onset_sample,
                error,
            } => Some(PyEvent {
                onset_sample: onset_sample as u64,
                onset_time_s: f64::NAN,
                region: None,
                region_name: None,
                p_region: None,
                group: None,
                group_name: None,
                p_upper: None,
                reason: format!("localization failed: {error}"),
                decision_latency_ms: None,
            }),
            MonitorEvent::BadSamplesBegan { .. } | MonitorEvent::BadSamplesEnded { .. } => None,
        })
        .collect()
}

/// IMU samples in, collision events out (see `Localizer.monitor`).
#[pyclass(name = "Monitor", module = "rlcnn", frozen)]
struct PyMonitor {
    inner: Mutex<CollisionMonitor>,
    /// The localizer's layout, naming the events' groups and regions.
    layout: Layout,
}

#[pymethods]
impl PyMonitor {
    /// Pushes `samples`, `[M, 6]` (ax, ay, az, gx, gy, gz, recorded units),
    /// and returns the collisions whose answers are ready.
    /// Raises `ValueError` after `finish`: that stream has ended.
    fn push(&self, py: Python<'_>, samples: &Bound<'_, PyAny>) -> PyResult<Vec<PyEvent>> {
        let (values, _) = read_array(samples, &[AXES], "samples")?;
        let flat = values
            .as_slice()
            .expect("read_array hands over C-ordered arrays");
        let (samples, _) = flat.as_chunks::<AXES>();
        let mut events = Vec::new();
        py.detach(|| {
            let mut monitor = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            if monitor.has_ended() {
                return Err(PyValueError::new_err(
                    "push after finish: this monitor's stream has ended; make a new monitor for a new stream",
                ));
            }
            monitor.push(samples, &mut events);
            Ok(())
        })?;
        Ok(events_of(events, &self.layout))
    }

    /// Waits up to `timeout_s` (0 to 86400 seconds) for the localizations
    /// still running and returns their collisions. A collision whose window
    /// is still filling is not among them: `finish` reports it when the
    /// stream ends.
    #[pyo3(signature = (timeout_s = 10.0))]
    fn wait(&self, py: Python<'_>, timeout_s: f64) -> PyResult<Vec<PyEvent>> {
        let timeout = wait_timeout_s(timeout_s, "timeout_s").map_err(to_py)?;
        let mut events = Vec::new();
        py.detach(|| {
            let mut monitor = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            monitor.wait(timeout, &mut events)
        })
        .map_err(to_py)?;
        Ok(events_of(events, &self.layout))
    }

    /// Ends the stream and returns every collision not yet returned: waits
    /// up to `timeout_s` (0 to 86400 seconds) for running localizations
    /// (one still running then gets reason "localization failed: ..."),
    /// and a collision the end cut short gets reason "too close to the
    /// end". Call it when the stream ends; `push` refuses samples after it.
    #[pyo3(signature = (timeout_s = 10.0))]
    fn finish(&self, py: Python<'_>, timeout_s: f64) -> PyResult<Vec<PyEvent>> {
        let timeout = wait_timeout_s(timeout_s, "timeout_s").map_err(to_py)?;
        let mut events = Vec::new();
        py.detach(|| {
            let mut monitor = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            monitor.end_stream(timeout, &mut events)
        });
        Ok(events_of(events, &self.layout))
    }

    /// Samples pushed so far.
    #[getter]
    fn samples_pushed(&self) -> usize {
        self.inner
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .samples_pushed()
    }
}

/// Detects the collisions in a recording (CSV `t,ax,ay,az,gx,gy,gz`, or NPY
/// `[N, 6]` at `sample_rate_hz`) and cuts their windows, as `rlcnn segment`
/// does. Returns a dict: `windows` float32 [K, 400, 6] (zeros where a window
/// could not be cut), `onset_sample` int64 [K], `reason` [K] ("" when cut).
#[pyfunction]
#[pyo3(signature = (recording_path, pre_trigger_samples = 30, sample_rate_hz = 1500.0))]
fn segment<'py>(
    py: Python<'py>,
    recording_path: PathBuf,
    pre_trigger_samples: usize,
    sample_rate_hz: f64,
) -> PyResult<Bound<'py, PyDict>> {
    use rlcnn::pipeline::recording::{open_recording, read_all, CsvFormat};
    use rlcnn::pipeline::segment::segment as cut;
    if pre_trigger_samples >= WINDOW_SAMPLES {
        return Err(PyValueError::new_err(format!(
            "pre_trigger_samples must be below {WINDOW_SAMPLES}, got {pre_trigger_samples}"
        )));
    }
    let segments = py
        .detach(|| -> rlcnn::Result<_> {
            let source = open_recording(&recording_path, &CsvFormat::default(), sample_rate_hz)?;
            let recording = read_all(source)?;
            cut(
                &recording,
                &rlcnn::monitor::detector::DetectorParams::default(),
                pre_trigger_samples,
            )
        })
        .map_err(to_py)?;
    let k = segments.len();
    let mut windows = vec![0f32; k * WINDOW_VALUES];
    let mut onsets = Vec::with_capacity(k);
    let mut reasons = Vec::with_capacity(k);
    for (i, s) in segments.iter().enumerate() {
        onsets.push(s.onset_sample as i64);
        match &s.window {
            Ok(w) => {
                windows[i * WINDOW_VALUES..(i + 1) * WINDOW_VALUES].copy_from_slice(w.values());
                reasons.push(String::new());
            }
            Err(r) => reasons.push(r.to_string()),
        }
    }
    let dict = PyDict::new(py);
    let windows: Bound<'py, PyArray3<f32>> =
        PyArray1::from_vec(py, windows).reshape([k, WINDOW_SAMPLES, AXES])?;
    dict.set_item("windows", windows)?;
    dict.set_item("onset_sample", PyArray1::from_vec(py, onsets))?;
    let numpy = py.import("numpy")?;
    dict.set_item(
        "reason",
        numpy.call_method1("array", (PyList::new(py, reasons)?, "U"))?,
    )?;
    Ok(dict)
}

/// The metadata of a weights file: architecture, sample rate, window and
/// pre-trigger lengths, axes, normalization, classes, batch-norm epsilon.
#[pyfunction]
fn read_weights_metadata<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let weights = py
        .detach(|| ModelWeights::load(&path))
        .map_err(weights_to_py)?;
    let m = &weights.metadata;
    let dict = PyDict::new(py);
    dict.set_item("architecture", m.architecture.as_str())?;
    dict.set_item("sample_rate_hz", m.sample_rate_hz)?;
    dict.set_item("window_samples", m.window_samples)?;
    dict.set_item("pre_trigger_samples", m.pre_trigger_samples)?;
    dict.set_item("axes", m.axes.clone())?;
    dict.set_item("normalization", format!("{:?}", m.normalization))?;
    dict.set_item("classes", m.classes.clone())?;
    dict.set_item("bn_eps", m.bn_eps)?;
    Ok(dict)
}

#[pymodule]
#[pyo3(name = "rlcnn")]
fn rlcnn_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<PyLocalizer>()?;
    m.add_class::<PyMonitor>()?;
    m.add_class::<PyEvent>()?;
    m.add_function(wrap_pyfunction!(segment, m)?)?;
    m.add_function(wrap_pyfunction!(read_weights_metadata, m)?)?;
    let py = m.py();
    m.add("RlcnnError", py.get_type::<RlcnnError>())?;
    m.add("WeightsError", py.get_type::<WeightsError>())?;
    m.add("InputError", py.get_type::<InputError>())?;
    m.add("DeviceError", py.get_type::<DeviceError>())?;
    Ok(())
}

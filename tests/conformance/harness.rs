//! What a backend under test is, how it is built and run, and how its
//! outputs are compared with the f64 reference.
//!
//! Every backend call of the suite goes through [`run_backend`], so a change
//! to the batch currency is adapted here alone.

use std::sync::Arc;

use rlcnn::backend::cpu::kernels::Isa;
use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
use rlcnn::backend::gpu::params::KernelVariant;
use rlcnn::backend::gpu::GpuBackend;
use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::backend::{Backend, BatchOutputs, BatchOutputsMut, OutputShape, Precision};
use rlcnn::core::window::WINDOW_VALUES;
use rlcnn::{ModelWeights, Result};

/// What `leaf_ran` holds before a backend runs: a backend that leaves an
/// entry unwritten is caught, as it is by the NaN every other value starts as.
const UNWRITTEN_LEAF: u32 = 0xDEAD;

/// The largest batch a GPU backend of the suite is built for: each batch of
/// the bodies runs as one chunk (chunking has its own GPU cases).
pub const GPU_MAX_BATCH: u32 = 128;

/// Which backend, and how it is configured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Kind {
    /// The f64 reference on `threads` threads.
    Reference { threads: usize },
    /// The native CPU backend on `threads` threads, on every instruction set
    /// this machine runs (the portable scalar path always among them).
    Cpu { threads: usize },
    /// The GPU backend with `variant`'s kernels forced, on a device that runs it.
    Gpu { variant: KernelVariant },
}

/// Allowed differences from the reference: `abs + rel × |reference|`, for
/// probabilities and for logits (which a saturated sigmoid or softmax
/// would hide in the probabilities).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerance {
    pub probability_abs: f32,
    pub probability_rel: f32,
    pub logit_abs: f32,
    pub logit_rel: f32,
}

impl Tolerance {
    const EXACT: Tolerance = Tolerance {
        probability_abs: 0.0,
        probability_rel: 0.0,
        logit_abs: 0.0,
        logit_rel: 0.0,
    };

    fn probability_ok(&self, got: f32, want: f32) -> bool {
        (got - want).abs() <= self.probability_abs + self.probability_rel * want.abs()
    }

    fn logit_ok(&self, got: f32, want: f32) -> bool {
        (got - want).abs() <= self.logit_abs + self.logit_rel * want.abs()
    }

    /// How far from 0.5 a reference P(upper) may be for a backend to route
    /// the window the other way.
    fn routing_tie(&self) -> f32 {
        self.probability_abs + 0.5 * self.probability_rel
    }
}

/// The tolerances each backend declares, per precision. Logits sum up to
/// 12 800 products, of which f16 and int8 round every weight. Measured on
/// the suite's fixtures, the worst probability / logit errors are: native
/// CPU (every ISA) 4.4e-6 / 1.3e-5 (f32), 4.0e-4 / 1.9e-3 (f16), 1.8e-2 /
/// 7.2e-2 (int8); lavapipe (every variant) 1.5e-6 / 6.7e-6, 3.1e-4 /
/// 1.7e-3, 1.8e-2 / 7.2e-2. The bounds are about twice those or more.
pub fn tolerance(kind: Kind, precision: Precision) -> Tolerance {
    let (probability_abs, logit) = match (kind, precision) {
        // The reference is checked against itself at one thread.
        (Kind::Reference { .. }, _) => return Tolerance::EXACT,
        (Kind::Cpu { .. }, Precision::F32) => (1e-5, 5e-5),
        (Kind::Cpu { .. }, Precision::F16) => (1e-3, 5e-3),
        (Kind::Cpu { .. }, Precision::Int8) => (4e-2, 1.5e-1),
        (Kind::Gpu { .. }, Precision::F32) => (1e-5, 1e-4),
        (Kind::Gpu { .. }, Precision::F16) => (1e-3, 5e-3),
        (Kind::Gpu { .. }, Precision::Int8) => (4e-2, 1.5e-1),
    };
    Tolerance {
        probability_abs,
        probability_rel: match precision {
            Precision::F32 => 1e-4,
            _ => 0.0,
        },
        logit_abs: logit,
        logit_rel: logit,
    }
}

/// One backend of the suite: its kind, precision and how much of the
/// matrix it runs (lavapipe is slow, so the GPU entries share the large
/// batches out between them).
#[derive(Clone, Copy, Debug)]
pub struct BackendUnderTest {
    pub kind: Kind,
    pub precision: Precision,
    /// Batch sizes run with mixed routing.
    pub batches: &'static [usize],
    /// Batch sizes run routed all-up and all-down (and mixed).
    pub routed_batches: &'static [usize],
    /// Batch size each of the 7 architectures runs at (0: none).
    pub architectures_batch: usize,
}

impl BackendUnderTest {
    /// Its declared tolerance.
    pub fn tolerance(&self) -> Tolerance {
        tolerance(self.kind, self.precision)
    }

    /// The backends this entry stands for, each with a name saying which:
    /// one per instruction set for the CPU, else one.
    pub fn instances(&self, weights: &ModelWeights) -> Vec<(String, Box<dyn Backend>)> {
        let precision = self.precision.as_str();
        match self.kind {
            Kind::Reference { threads } => vec![(
                format!("reference, {threads} threads"),
                Box::new(ReferenceBackend::with_threads(
                    Arc::new(weights.clone()),
                    threads,
                )),
            )],
            Kind::Cpu { threads } => cpu_isas()
                .into_iter()
                .map(|isa| {
                    let name = format!("cpu {isa}, {threads} threads, {precision}");
                    (
                        name,
                        Box::new(cpu(weights, self.precision, isa, threads)) as _,
                    )
                })
                .collect(),
            Kind::Gpu { variant } => {
                let gpu = gpu(weights, self.precision, variant, GPU_MAX_BATCH);
                assert_eq!(gpu.kernel_variant(), variant);
                assert_eq!(gpu.max_batch(), GPU_MAX_BATCH, "each batch is one chunk");
                vec![(format!("gpu {variant:?}, {precision}"), Box::new(gpu))]
            }
        }
    }
}

/// The instruction sets this machine runs, best first; `portable` is always
/// among them.
pub fn cpu_isas() -> Vec<Isa> {
    let all = [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Portable];
    all.into_iter().filter(|i| i.is_supported()).collect()
}

/// The native CPU backend with exactly `isa`'s kernels.
pub fn cpu(weights: &ModelWeights, precision: Precision, isa: Isa, threads: usize) -> CpuBackend {
    let options = CpuOptions {
        threads: Some(threads),
        precision,
        isa: Some(isa),
    };
    let backend = CpuBackend::with_options(weights, options).unwrap();
    assert_eq!(
        backend.isa(),
        isa,
        "the kernels that run are the ones asked for"
    );
    assert_eq!(backend.threads(), threads);
    backend
}

/// The GPU backend with `variant`'s kernels, on a device that runs them.
pub fn gpu(
    weights: &ModelWeights,
    precision: Precision,
    variant: KernelVariant,
    max_batch: u32,
) -> GpuBackend {
    let ctx = match variant {
        KernelVariant::Subgroup8 => crate::common::gpu_with_subgroups_of_8(),
        KernelVariant::WideSubgroup => crate::common::gpu_with_subgroups(),
        KernelVariant::Tiled | KernelVariant::Wide => crate::common::gpu(),
    };
    GpuBackend::with_kernel_variant(ctx, weights, max_batch, precision, variant).unwrap()
}

/// Runs `backend` on the normalized windows laid back to back in
/// `windows`, writing `out`: the one place the suite calls a backend.
pub fn run_backend(backend: &dyn Backend, windows: &[f32], out: BatchOutputsMut<'_>) -> Result<()> {
    backend.run(windows, out)
}

/// [`run_backend`] into `out`, resized to the windows and every value first
/// set to a marker no backend writes, so an entry left unwritten is caught.
pub fn run_into(backend: &dyn Backend, windows: &[f32], out: &mut BatchOutputs) -> Result<()> {
    assert_eq!(windows.len() % WINDOW_VALUES, 0, "whole windows");
    out.resize(windows.len() / WINDOW_VALUES)?;
    let slices = out.as_mut();
    slices.root_probabilities.fill(f32::NAN);
    slices.root_logits.fill(f32::NAN);
    slices.leaf_ran.fill(UNWRITTEN_LEAF);
    slices.leaf_probabilities.fill(f32::NAN);
    slices.leaf_logits.fill(f32::NAN);
    run_backend(backend, windows, out.as_mut())
}

/// [`run_into`] new buffers of `shape`, failing the test on an error.
pub fn outputs_of(backend: &dyn Backend, shape: OutputShape, windows: &[f32]) -> BatchOutputs {
    let mut out = BatchOutputs::new(shape);
    run_into(backend, windows, &mut out).unwrap_or_else(|e| panic!("{}: {e}", backend.describe()));
    out
}

/// How a backend's outputs compared with the reference's.
#[derive(Debug, Default)]
pub struct Agreement {
    pub windows: usize,
    /// Windows each leaf ran on, in the backend's outputs: the first leaf,
    /// any other, and per leaf.
    pub upper: usize,
    pub lower: usize,
    pub per_leaf: Vec<usize>,
    pub max_probability_error: f32,
    pub max_logit_error: f32,
    /// Windows routed or localized differently, each on a near-tie.
    pub near_ties: usize,
}

/// Checks every output of `got` against the reference's `want`: root
/// probabilities and logits everywhere; the same leaf, except where the
/// reference's P(upper) is within the tolerance of 0.5; that leaf's
/// probabilities and logits wherever both ran it; and the same region
/// except on a near-tie of the leaf's top two probabilities.
pub fn assert_conforms(
    what: &str,
    got: &BatchOutputs,
    want: &BatchOutputs,
    tol: Tolerance,
) -> Agreement {
    assert_conforms_over(what, got, want, tol, &[4, 4])
}

/// [`assert_conforms`] for a model over a layout of `region_shape`
/// (regions per group): a softmax root may route differently where the
/// reference's top two group probabilities nearly tie, and a smaller
/// leaf's padding must be 0.0 on both.
pub fn assert_conforms_over(
    what: &str,
    got: &BatchOutputs,
    want: &BatchOutputs,
    tol: Tolerance,
    region_shape: &[usize],
) -> Agreement {
    assert_eq!(got.shape(), want.shape(), "{what}: output shape");
    assert_eq!(got.len(), want.len(), "{what}: windows");
    let mut a = Agreement {
        windows: got.len(),
        per_leaf: vec![0; got.shape().leaves],
        ..Agreement::default()
    };
    let count = |a: &mut Agreement, leaf: Option<usize>| {
        if let Some(leaf) = leaf {
            a.per_leaf[leaf] += 1;
            if leaf == 0 {
                a.upper += 1;
            } else {
                a.lower += 1;
            }
        }
    };
    for i in 0..got.len() {
        let (g, w) = (got.window(i), want.window(i));
        let (root_p, root_x) = (g.root_probabilities, g.root_logits);
        for (k, (x, y)) in root_p.iter().zip(w.root_probabilities).enumerate() {
            a.max_probability_error = a.max_probability_error.max((x - y).abs());
            assert!(
                tol.probability_ok(*x, *y),
                "{what}: window {i}: root probability {k} {x} vs reference {y}"
            );
        }
        for (k, (x, y)) in root_x.iter().zip(w.root_logits).enumerate() {
            a.max_logit_error = a.max_logit_error.max((x - y).abs());
            assert!(
                tol.logit_ok(*x, *y),
                "{what}: window {i}: root logit {k} {x} vs reference {y}"
            );
        }
        let leaves = got.shape().leaves;
        assert!(
            g.leaf_ran.is_none_or(|l| l < leaves),
            "{what}: window {i}: leaf_ran {:?} of {leaves} leaves (unwritten?)",
            g.leaf_ran
        );
        match (g.leaf_ran, w.leaf_ran) {
            (Some(gl), Some(wl)) if gl == wl => {
                count(&mut a, Some(gl));
                let pairs = g.leaf_probabilities.iter().zip(w.leaf_probabilities);
                for (k, (x, y)) in pairs.enumerate() {
                    a.max_probability_error = a.max_probability_error.max((x - y).abs());
                    assert!(
                        tol.probability_ok(*x, *y),
                        "{what}: window {i}: leaf {gl} probability {k} {x} vs reference {y}"
                    );
                }
                for (k, (x, y)) in g.leaf_logits.iter().zip(w.leaf_logits).enumerate() {
                    a.max_logit_error = a.max_logit_error.max((x - y).abs());
                    assert!(
                        tol.logit_ok(*x, *y),
                        "{what}: window {i}: leaf {gl} logit {k} {x} vs reference {y}"
                    );
                }
            }
            (None, None) => {}
            (gl, wl) => {
                let root = w.root_probabilities;
                let tie = match root {
                    [p_upper] => (p_upper - 0.5).abs() <= tol.routing_tie(),
                    _ => {
                        let mut p = root.to_vec();
                        p.sort_by(|x, y| y.total_cmp(x));
                        p[0] - p[1] <= 2.0 * tol.probability_abs + tol.probability_rel
                    }
                };
                assert!(
                    wl.is_some() && gl.is_some() && tie,
                    "{what}: window {i}: leaf {gl:?} vs reference {wl:?} away from a tie \
                     (root {root:?})"
                );
                count(&mut a, gl);
                a.near_ties += 1;
                continue;
            }
        }
        let (lg, lw) = (g.localization(region_shape), w.localization(region_shape));
        if lg.region != lw.region {
            // Single-stage: the top two over every region.
            let mut p = match w.leaf_ran {
                Some(_) => lw.p_leaf.to_vec(),
                None => w.root_probabilities.to_vec(),
            };
            p.sort_by(|x, y| y.total_cmp(x));
            assert!(
                p.len() >= 2 && p[0] - p[1] <= 2.0 * tol.probability_abs + tol.probability_rel,
                "{what}: window {i}: region {} vs reference {} away from a tie",
                lg.region,
                lw.region
            );
            a.near_ties += 1;
        }
    }
    a
}

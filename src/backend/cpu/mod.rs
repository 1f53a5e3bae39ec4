//! The native CPU backend: f32 arithmetic, SIMD kernels chosen at run time
//! ([`kernels`]), weights lowered once at load ([`packed`]), a thread pool
//! built once, and buffers kept between calls; the dense GEMMs in
//! `dense.rs`. Depends on [`crate::core`] and [`crate::backend::lowering`].
//!
//! Each CNN stage runs as: conv1 + ReLU + pool and conv2 + ReLU + pool
//! fused per slab of rows (the slab stays in the core's L2), then the dense
//! layers as GEMMs over the batch, each weight panel read once per batch (at
//! batch 1 this is the bandwidth-bound GEMV, on the same kernel). Two-stage
//! models route as on the GPU: each leaf runs only on its own windows.
//!
//! The work is split into pieces whose arithmetic does not depend on how
//! many there are: each output is the same sequence of operations whatever
//! the thread count or the batch size, so results are bit-identical across
//! `--threads` and batch sizes (tested).

mod dense;
pub mod kernels;
pub mod packed;

use std::sync::{Arc, Mutex, MutexGuard};

use rayon::prelude::*;

use crate::backend::lowering::Precision;
use crate::core::localization::Half;
use crate::core::model::{Activation, Architecture, RecurrentCell};
use crate::core::weights::ModelWeights;
use crate::core::window::Window;
use crate::error::{Error, Result};

use super::{Backend, StageOutputs};
use dense::{head_probabilities, sigmoid, tile_panel};
use kernels::geometry::*;
use kernels::{Isa, Kernels, PANEL};
use packed::{Features, PackedRecurrent, PackedStage};

/// Windows per pass through the stages: bounds the feature buffers
/// (51 KB per window) while each dense panel still serves 256 windows.
const MAX_PASS: usize = 256;
/// Inputs per dense block: a 128 × 64 f32 block (32 KB) stays in L1 while
/// every row of the batch passes over it, and is what f16 and int8 panels
/// are widened into (measured: 256, a 64 KB block in L2, made int8 at batch
/// 1 take 3.4–3.6 ms instead of 2.0–2.1, at the same throughput).
const DENSE_KC: usize = 128;
/// Ways one window's conv work may be split (pooled rows per piece = 100 / parts).
const CONV_PARTS: [usize; 5] = [4, 5, 10, 20, 25];
/// Largest slab: 2 · 25 conv2 rows + 2 halo rows, 5 columns, 64 channels.
const SLAB_LEN: usize = (2 * (POOL2_H / CONV_PARTS[0]) + 2) * SLAB_W * CHANNELS;

/// What [`CpuBackend::ceilings`] measured.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct CpuCeilings {
    pub fma_gflop_s: f64,
    pub read_gb_s: f64,
    pub read_bytes: usize,
    pub threads: usize,
}

/// How to build the backend.
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuOptions {
    /// Threads of the pool; `None`: every core.
    pub threads: Option<usize>,
    pub precision: Precision,
    /// `None`: the best ISA this machine has, unless `RLCNN_CPU_ISA` names one.
    pub isa: Option<Isa>,
}

/// Environment variable that forces an instruction set (`portable` forces
/// the scalar path) when [`CpuOptions::isa`] is `None`.
pub const ISA_ENV: &str = "RLCNN_CPU_ISA";

/// Per-thread scratch, locked by the pool thread that owns it.
struct ThreadScratch {
    slab: Vec<f32>,
    block: Vec<f32>,
    recurrent: Vec<f32>,
}

/// Per-call buffers, kept and grown, never shrunk.
#[derive(Default)]
struct Buffers {
    members: [Vec<usize>; 3],
    features: Vec<f32>,
    acc: Vec<f32>,
    act: [Vec<f32>; 2],
    root_out: Vec<f32>,
    leaf_out: Vec<f32>,
}

/// The native CPU backend: weights packed once, a thread pool built once,
/// kernels for the best ISA this machine has (or the one asked for).
///
/// ```
/// use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
/// use rlcnn::backend::{Backend, Precision};
/// use rlcnn::core::model::Architecture;
/// use rlcnn::core::weights::{InitOptions, ModelWeights};
/// use rlcnn::Window;
///
/// let weights = ModelWeights::random(Architecture::Gru, InitOptions { seed: 1, randomize_statistics: false });
/// let options = CpuOptions { threads: Some(2), precision: Precision::F32, isa: None };
/// let backend = CpuBackend::with_options(&weights, options)?;
/// let window = Window::from_values(vec![0.5; 2400]).unwrap();
/// let outputs = backend.infer(&[window])?;
/// assert_eq!(outputs[0].root.len(), 8); // a single-stage model: 8 region probabilities
/// # Ok::<(), rlcnn::Error>(())
/// ```
pub struct CpuBackend {
    architecture: Architecture,
    root: PackedStage,
    leaves: Vec<PackedStage>,
    kernels: Kernels,
    precision: Precision,
    threads: usize,
    pool: rayon::ThreadPool,
    scratch: Vec<Mutex<ThreadScratch>>,
    buffers: Mutex<Buffers>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in another call leaves only scratch behind: still usable.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl CpuBackend {
    /// Every core, f32, the best ISA.
    pub fn new(weights: Arc<ModelWeights>) -> Result<Self> {
        Self::with_options(&weights, CpuOptions::default())
    }

    pub fn with_options(weights: &ModelWeights, options: CpuOptions) -> Result<Self> {
        let isa = match options.isa {
            Some(isa) => Some(isa),
            None => match std::env::var(ISA_ENV) {
                Ok(name) => Some(Isa::parse(&name).ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "{ISA_ENV}={name}: expected avx512, avx2, neon or portable"
                    ))
                })?),
                Err(_) => None,
            },
        };
        let kernels = match isa {
            None => Kernels::best(),
            Some(isa) => Kernels::new(isa).ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "this CPU cannot run the {isa} kernels (it has {})",
                    Isa::detect()
                ))
            })?,
        };
        let threads = options
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
            .max(1);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("rlcnn-cpu-{i}"))
            .build()
            .map_err(|e| {
                Error::InvalidArgument(format!("cannot start {threads} CPU threads: {e}"))
            })?;
        let model = &weights.model;
        let root = packed::pack_stage(weights, &model.root, options.precision)?;
        let leaves = model
            .leaves
            .iter()
            .map(|leaf| packed::pack_stage(weights, leaf, options.precision))
            .collect::<Result<Vec<_>>>()?;
        let scratch = (0..threads)
            .map(|_| {
                Mutex::new(ThreadScratch {
                    slab: vec![0.0; SLAB_LEN],
                    block: vec![0.0; DENSE_KC * PANEL],
                    recurrent: Vec::new(),
                })
            })
            .collect();
        Ok(CpuBackend {
            architecture: model.architecture,
            root,
            leaves,
            kernels,
            precision: options.precision,
            threads,
            pool,
            scratch,
            buffers: Mutex::new(Buffers::default()),
        })
    }

    pub fn isa(&self) -> Isa {
        self.kernels.isa()
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Bytes of packed weights held (all stages).
    pub fn weight_bytes(&self) -> usize {
        std::iter::once(&self.root)
            .chain(&self.leaves)
            .map(PackedStage::weight_bytes)
            .sum()
    }

    /// This machine's ceilings on the backend's threads and kernels: the
    /// FMA rate of a register-resident loop and the rate of summing a
    /// buffer far larger than any cache (`read_bytes`), each the best of
    /// three. A benchmark's figures are read against these, measured in
    /// the same run.
    pub fn ceilings(&self, read_bytes: usize) -> CpuCeilings {
        const ITERATIONS: usize = 2_000_000;
        let best = |f: &dyn Fn()| {
            (0..3)
                .map(|_| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min)
        };
        let threads = self.threads;
        let fma_s = best(&|| {
            self.pool.install(|| {
                (0..threads).into_par_iter().for_each(|_| {
                    std::hint::black_box(self.kernels.fma_loop(ITERATIONS));
                })
            })
        });
        let flops = (threads * ITERATIONS * self.kernels.fma_loop_flops_per_iteration()) as f64;
        let data = vec![1.0f32; read_bytes / 4];
        let read_s = best(&|| {
            self.pool.install(|| {
                data.par_chunks(data.len().div_ceil(threads))
                    .for_each(|part| {
                        std::hint::black_box(self.kernels.read_sum(part));
                    })
            })
        });
        CpuCeilings {
            fma_gflop_s: flops / fma_s / 1e9,
            read_gb_s: (data.len() * 4) as f64 / read_s / 1e9,
            read_bytes: data.len() * 4,
            threads,
        }
    }

    fn thread_scratch(&self) -> MutexGuard<'_, ThreadScratch> {
        let i = rayon::current_thread_index().unwrap_or(0) % self.scratch.len();
        lock(&self.scratch[i])
    }

    /// One stage on `windows[members[..]]`; its outputs, `[members][out]`,
    /// are left in `out`.
    fn run_stage(
        &self,
        stage: &PackedStage,
        windows: &[Window],
        members: &[usize],
        bufs: &mut Buffers,
        out: &mut Vec<f32>,
    ) {
        let batch = members.len();
        let feature_len = stage.feature_len();
        grow(&mut bufs.features, batch * feature_len);
        let features = &mut bufs.features[..batch * feature_len];
        match &stage.features {
            Features::Cnn { conv1, conv2 } => {
                let parts = CONV_PARTS
                    .iter()
                    .copied()
                    .find(|p| batch * p >= 2 * self.threads)
                    .unwrap_or(CONV_PARTS[CONV_PARTS.len() - 1]);
                let rows = POOL2_H / parts;
                features
                    .par_chunks_mut(FEATURES / parts)
                    .enumerate()
                    .for_each(|(piece, out)| {
                        let window = windows[members[piece / parts]].values();
                        let ph0 = (piece % parts) * rows;
                        let mut scratch = self.thread_scratch();
                        let slab = &mut scratch.slab[..(2 * rows + 2) * SLAB_W * CHANNELS];
                        slab.fill(0.0);
                        // Slab row s holds pool1 row 2·ph0 − 1 + s.
                        let first = (2 * ph0).saturating_sub(1);
                        let end = (2 * ph0 + 2 * rows + 1).min(POOL1_H);
                        let slab_row0 = first + 1 - 2 * ph0;
                        self.kernels.conv1_pool(
                            window,
                            &conv1.weights,
                            &conv1.bias,
                            first,
                            end - first,
                            slab,
                            slab_row0,
                        );
                        self.kernels
                            .conv2_pool(slab, &conv2.weights, &conv2.bias, rows, out);
                    });
            }
            Features::Recurrent(rnn) => {
                let group = self.kernels.isa().tile_rows();
                features
                    .par_chunks_mut(group * feature_len)
                    .enumerate()
                    .for_each(|(g, out)| {
                        let ids = &members[g * group..(g * group + group).min(batch)];
                        let mut scratch = self.thread_scratch();
                        self.recurrent_group(rnn, windows, ids, out, &mut scratch.recurrent);
                    });
            }
        }
        let Buffers {
            features, acc, act, ..
        } = bufs;
        let [a0, a1] = act;
        // Layer i reads the features (i = 0) or a0/a1 in turn, and writes the
        // other one; the last layer writes `out`.
        for (i, layer) in stage.dense.iter().enumerate() {
            let len = batch * layer.out_features;
            let (input, target): (&[f32], &mut Vec<f32>) = match (i, i + 1 == stage.dense.len()) {
                (0, true) => (&features[..], &mut *out),
                (0, false) => (&features[..], &mut *a0),
                (i, true) if i % 2 == 1 => (&a0[..], &mut *out),
                (_, true) => (&a1[..], &mut *out),
                (i, false) if i % 2 == 1 => (&a0[..], &mut *a1),
                (_, false) => (&a1[..], &mut *a0),
            };
            grow(target, len);
            let in_len = batch * layer.in_features;
            // The head's sigmoid or softmax is left to `infer_pass`, which
            // keeps the logits too.
            let activation = match layer.activation {
                Activation::Sigmoid | Activation::Softmax => Activation::Identity,
                a => a,
            };
            self.dense(
                layer,
                activation,
                &input[..in_len],
                batch,
                acc,
                &mut target[..len],
            );
        }
    }

    /// The recurrent layer for up to one tile of windows: every step's gate
    /// pre-activations for all of them in one tile call per panel.
    fn recurrent_group(
        &self,
        rnn: &PackedRecurrent,
        windows: &[Window],
        ids: &[usize],
        out: &mut [f32],
        scratch: &mut Vec<f32>,
    ) {
        let (hidden, input, panels, count) = (rnn.hidden, rnn.input_size, rnn.panels, ids.len());
        let gate_len = panels * PANEL;
        // h, c, then the x- and h-side gate sums, one panel-tile per window.
        grow(scratch, 2 * count * hidden + 2 * count * gate_len);
        let (state, gates) = scratch.split_at_mut(2 * count * hidden);
        let (h, c) = state.split_at_mut(count * hidden);
        let (gx, gh) = gates[..2 * count * gate_len].split_at_mut(count * gate_len);
        let steps = windows[ids[0]].values().len() / input;
        let out_width = hidden * rnn.directions.len();
        for (d, dir) in rnn.directions.iter().enumerate() {
            h.fill(0.0);
            c.fill(0.0);
            for s in 0..steps {
                let t = if dir.reverse { steps - 1 - s } else { s };
                // The tiles accumulate onto the biases, so no gate adds them.
                for (x, hh) in gx
                    .chunks_exact_mut(gate_len)
                    .zip(gh.chunks_exact_mut(gate_len))
                {
                    x.copy_from_slice(&dir.b_ih);
                    hh.copy_from_slice(&dir.b_hh);
                }
                for p in 0..panels {
                    let mut a: [&[f32]; kernels::MAX_TILE_ROWS] = [&[]; kernels::MAX_TILE_ROWS];
                    for (i, &id) in ids.iter().enumerate() {
                        a[i] = &windows[id].values()[t * input..(t + 1) * input];
                    }
                    let wx = &dir.w_ih[p * input * PANEL..(p + 1) * input * PANEL];
                    let tiles: &mut [[f32; PANEL]] = bytemuck::cast_slice_mut(gx);
                    tile_panel(&self.kernels, &a[..count], wx, tiles, p, panels);
                    for (i, row) in a.iter_mut().take(count).enumerate() {
                        *row = &h[i * hidden..(i + 1) * hidden];
                    }
                    let wh = &dir.w_hh[p * hidden * PANEL..(p + 1) * hidden * PANEL];
                    let tiles: &mut [[f32; PANEL]] = bytemuck::cast_slice_mut(gh);
                    tile_panel(&self.kernels, &a[..count], wh, tiles, p, panels);
                }
                for i in 0..count {
                    let x = &gx[i * gate_len..][..gate_len];
                    let hh = &gh[i * gate_len..][..gate_len];
                    let gate = |k: usize, j: usize| x[k * hidden + j] + hh[k * hidden + j];
                    for j in 0..hidden {
                        let at = i * hidden + j;
                        match rnn.cell {
                            RecurrentCell::Lstm => {
                                let (ig, fg) = (sigmoid(gate(0, j)), sigmoid(gate(1, j)));
                                let (gg, og) = (gate(2, j).tanh(), sigmoid(gate(3, j)));
                                c[at] = fg * c[at] + ig * gg;
                                h[at] = og * c[at].tanh();
                            }
                            RecurrentCell::Gru => {
                                let (rg, zg) = (sigmoid(gate(0, j)), sigmoid(gate(1, j)));
                                let n = 2 * hidden + j;
                                let ng = (x[n] + rg * hh[n]).tanh();
                                h[at] = (1.0 - zg) * ng + zg * h[at];
                            }
                        }
                    }
                }
            }
            for i in 0..count {
                out[i * out_width + d * hidden..][..hidden]
                    .copy_from_slice(&h[i * hidden..(i + 1) * hidden]);
            }
        }
    }

    /// Both stages (and the routing) for one pass of windows.
    fn infer_pass(&self, windows: &[Window], bufs: &mut Buffers, results: &mut Vec<StageOutputs>) {
        let n = windows.len();
        let mut members = std::mem::take(&mut bufs.members);
        let mut root_out = std::mem::take(&mut bufs.root_out);
        members[0].clear();
        members[0].extend(0..n);
        self.run_stage(&self.root, windows, &members[0], bufs, &mut root_out);
        let root_len = self.root.output_len();
        let first = results.len();
        results.extend(
            root_out[..n * root_len]
                .chunks_exact(root_len)
                .map(|logits| StageOutputs {
                    root: head_probabilities(&self.root, logits),
                    root_logits: logits.to_vec(),
                    leaf: None,
                    leaf_logits: None,
                }),
        );
        if self.architecture.is_two_stage() {
            for half in [Half::Upper, Half::Lower] {
                let ids = &mut members[1 + half.leaf_index()];
                ids.clear();
                ids.extend(
                    (0..n).filter(|&i| Half::from_p_upper(results[first + i].root[0]) == half),
                );
                if ids.is_empty() {
                    continue;
                }
                let leaf = &self.leaves[half.leaf_index()];
                let mut leaf_out = std::mem::take(&mut bufs.leaf_out);
                let ids_now = std::mem::take(ids);
                self.run_stage(leaf, windows, &ids_now, bufs, &mut leaf_out);
                for (&i, logits) in ids_now.iter().zip(leaf_out.chunks_exact(leaf.output_len())) {
                    results[first + i].leaf =
                        Some((half.leaf_index(), head_probabilities(leaf, logits)));
                    results[first + i].leaf_logits = Some(logits.to_vec());
                }
                bufs.leaf_out = leaf_out;
                members[1 + half.leaf_index()] = ids_now;
            }
        }
        bufs.members = members;
        bufs.root_out = root_out;
    }
}

pub(super) fn grow(v: &mut Vec<f32>, len: usize) {
    if v.len() < len {
        v.resize(len, 0.0);
    }
}

impl Backend for CpuBackend {
    fn describe(&self) -> String {
        format!(
            "cpu ({}, {} threads, {} dense weights)",
            self.kernels.isa(),
            self.threads,
            self.precision.as_str()
        )
    }

    fn infer(&self, windows: &[Window]) -> Result<Vec<StageOutputs>> {
        let mut results = Vec::with_capacity(windows.len());
        if windows.is_empty() {
            return Ok(results);
        }
        let mut guard = lock(&self.buffers);
        let bufs: &mut Buffers = &mut guard;
        self.pool.install(|| {
            for pass in windows.chunks(MAX_PASS) {
                self.infer_pass(pass, bufs, &mut results);
            }
        });
        Ok(results)
    }
}

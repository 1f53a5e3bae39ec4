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
use crate::core::localization::{route, Probabilities};
use crate::core::model::{Activation, Architecture, RecurrentCell};
use crate::core::weights::ModelWeights;
use crate::core::window::WINDOW_VALUES;
use crate::error::{Error, Result};

use super::{Backend, BatchOutputsMut, OutputShape, NO_LEAF};
use dense::{head_probabilities_into, sigmoid, tile_panel};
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
    /// Register-resident FMA rate, GFLOP/s (all threads).
    pub fma_gflop_s: f64,
    /// Rate of summing a buffer far larger than any cache, GB/s.
    pub read_gb_s: f64,
    /// Bytes of that buffer.
    pub read_bytes: usize,
    /// Threads measured.
    pub threads: usize,
}

/// How to build the backend.
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuOptions {
    /// Threads of the pool; `None` or 0: every core; at most
    /// [`super::max_cpu_threads`] (see [`super::cpu_threads`]).
    pub threads: Option<usize>,
    /// Storage of the dense weights.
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

/// Per-call buffers, kept and grown, never shrunk: after the first call at
/// a batch size, a call allocates nothing.
#[derive(Default)]
struct Buffers {
    /// The windows each stage runs on: the root's, then each leaf's.
    members: Vec<Vec<usize>>,
    features: Vec<f32>,
    acc: Vec<f32>,
    act: [Vec<f32>; 2],
    /// The pass's root logits, `[window][root outputs]`.
    root_out: Vec<f32>,
    leaf_out: Vec<f32>,
    /// The pass's leaf logits, `[window][largest leaf's outputs]` (0.0
    /// past the classes of the leaf that ran), and which leaf ran on each
    /// window (two-stage models).
    pass_leaf: Vec<f32>,
    pass_leaf_ran: Vec<u32>,
}

/// The windows a pass reads: [`WINDOW_VALUES`] values each, back to back.
#[derive(Clone, Copy)]
struct Contiguous<'a>(&'a [f32]);

impl Contiguous<'_> {
    fn window(&self, i: usize) -> &[f32] {
        &self.0[i * WINDOW_VALUES..(i + 1) * WINDOW_VALUES]
    }
}

/// The native CPU backend: weights packed once, a thread pool built once,
/// kernels for the best ISA this machine has (or the one asked for).
///
/// ```
/// use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
/// use rlcnn::backend::{BatchOutputs, OutputShape, Precision};
/// use rlcnn::core::model::Architecture;
/// use rlcnn::core::weights::{InitOptions, ModelWeights};
///
/// let weights = ModelWeights::random(Architecture::Gru, InitOptions { seed: 1, randomize_statistics: false });
/// let options = CpuOptions { threads: Some(2), precision: Precision::F32, isa: None };
/// let backend = CpuBackend::with_options(&weights, options)?;
/// let mut outputs = BatchOutputs::new(OutputShape::of(&weights.model));
/// outputs.run(&backend, &[0.5; 2400])?;
/// // A single-stage model over the paper's layout: 8 region probabilities, no leaf.
/// assert_eq!(outputs.window(0).root_probabilities.len(), 8);
/// assert_eq!(outputs.window(0).leaf_ran, None);
/// # Ok::<(), rlcnn::Error>(())
/// ```
pub struct CpuBackend {
    architecture: Architecture,
    shape: OutputShape,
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

/// The instruction set asked for: `isa` where given, else what
/// [`ISA_ENV`] names, else `None` (the best this machine has). Training
/// resolves its kernels the same way.
pub fn requested_isa(isa: Option<Isa>) -> Result<Option<Isa>> {
    match isa {
        Some(isa) => Ok(Some(isa)),
        None => match std::env::var(ISA_ENV) {
            Ok(name) => Ok(Some(Isa::parse(&name).ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "{ISA_ENV}={name}: expected avx512, avx2, neon or portable"
                ))
            })?)),
            Err(_) => Ok(None),
        },
    }
}

impl CpuBackend {
    /// Every core, f32, the best ISA.
    pub fn new(weights: Arc<ModelWeights>) -> Result<Self> {
        Self::with_options(&weights, CpuOptions::default())
    }

    /// The backend with the given threads, precision and ISA.
    pub fn with_options(weights: &ModelWeights, options: CpuOptions) -> Result<Self> {
        let isa = requested_isa(options.isa)?;
        let kernels = match isa {
            None => Kernels::best(),
            Some(isa) => Kernels::new(isa).ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "this CPU cannot run the {isa} kernels (it has {})",
                    Isa::detect()
                ))
            })?,
        };
        let threads = super::cpu_threads(options.threads)?;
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
            shape: OutputShape::of(model),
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

    /// The instruction set its kernels run.
    pub fn isa(&self) -> Isa {
        self.kernels.isa()
    }

    /// Threads of its pool.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Storage of its dense weights.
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

    /// `f(index, piece)` on each `chunk`-long piece of `data`: in the pool
    /// with several threads, inline on the caller's thread with one. The
    /// inline path never enters the pool, so it allocates nothing (rayon
    /// allocates a queue block every 63 entries into a pool from outside).
    fn for_each_piece<T: Send>(
        &self,
        data: &mut [T],
        chunk: usize,
        f: impl Fn(usize, &mut [T]) + Sync + Send,
    ) {
        if self.threads == 1 {
            data.chunks_mut(chunk)
                .enumerate()
                .for_each(|(i, c)| f(i, c));
        } else {
            data.par_chunks_mut(chunk)
                .enumerate()
                .for_each(|(i, c)| f(i, c));
        }
    }

    /// Runs `f` in the pool, or inline with one thread (see
    /// [`CpuBackend::for_each_piece`]).
    fn in_pool(&self, f: impl FnOnce() + Send) {
        if self.threads == 1 {
            f()
        } else {
            self.pool.install(f)
        }
    }

    /// One stage on `windows[members[..]]`; its outputs, `[members][out]`,
    /// are left in `out`.
    fn run_stage(
        &self,
        stage: &PackedStage,
        windows: Contiguous<'_>,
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
                self.for_each_piece(features, FEATURES / parts, |piece, out| {
                    let window = windows.window(members[piece / parts]);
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
                self.for_each_piece(features, group * feature_len, |g, out| {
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
            // The head's sigmoid or softmax is left to `write_pass`, which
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
        windows: Contiguous<'_>,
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
        let steps = windows.window(ids[0]).len() / input;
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
                        a[i] = &windows.window(id)[t * input..(t + 1) * input];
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

    /// Both stages (and the routing) for the `n` windows of one pass: the
    /// root logits are left in `bufs.root_out`, and for two-stage models the
    /// leaf that ran on each window in `bufs.pass_leaf_ran` and its logits in
    /// `bufs.pass_leaf`. A window goes to the leaf its root probabilities
    /// route to ([`route`]: the sigmoid's threshold, or a softmax root's
    /// argmax, the first on ties), computed as [`CpuBackend::write_pass`]
    /// writes them.
    fn run_pass(&self, windows: Contiguous<'_>, n: usize, bufs: &mut Buffers) {
        let mut members = std::mem::take(&mut bufs.members);
        if members.len() < 1 + self.leaves.len() {
            members.resize_with(1 + self.leaves.len(), Vec::new);
        }
        let mut root_out = std::mem::take(&mut bufs.root_out);
        members[0].clear();
        members[0].extend(0..n);
        self.run_stage(&self.root, windows, &members[0], bufs, &mut root_out);
        if self.architecture.is_two_stage() {
            let (r, leaf_len) = (self.shape.root_values, self.shape.leaf_values);
            bufs.pass_leaf_ran.clear();
            bufs.pass_leaf_ran
                .extend(root_out[..n * r].chunks_exact(r).map(|logits| {
                    let mut p = Probabilities::from_slice(logits);
                    head_probabilities_into(&self.root, logits, &mut p);
                    route(&p) as u32
                }));
            grow(&mut bufs.pass_leaf, n * leaf_len);
            for (leaf_index, leaf) in self.leaves.iter().enumerate() {
                let mut ids = std::mem::take(&mut members[1 + leaf_index]);
                ids.clear();
                ids.extend((0..n).filter(|&i| bufs.pass_leaf_ran[i] as usize == leaf_index));
                if !ids.is_empty() {
                    let classes = leaf.output_len();
                    let mut leaf_out = std::mem::take(&mut bufs.leaf_out);
                    self.run_stage(leaf, windows, &ids, bufs, &mut leaf_out);
                    for (&i, logits) in ids.iter().zip(leaf_out.chunks_exact(classes)) {
                        let row = &mut bufs.pass_leaf[i * leaf_len..][..leaf_len];
                        row[..classes].copy_from_slice(logits);
                        row[classes..].fill(0.0);
                    }
                    bufs.leaf_out = leaf_out;
                }
                members[1 + leaf_index] = ids;
            }
        }
        bufs.members = members;
        bufs.root_out = root_out;
    }

    /// What [`CpuBackend::run_pass`] left in `bufs`, written into `out`
    /// (the pass's windows): the logits as they are, the probabilities
    /// through each head's sigmoid or softmax (0.0 past the classes of the
    /// leaf that ran).
    fn write_pass(&self, bufs: &Buffers, out: BatchOutputsMut<'_>) {
        let (r, l) = (self.shape.root_values, self.shape.leaf_values);
        let n = out.leaf_ran.len();
        let logits = &bufs.root_out[..n * r];
        out.root_logits.copy_from_slice(logits);
        for (p, logits) in out
            .root_probabilities
            .chunks_exact_mut(r)
            .zip(logits.chunks_exact(r))
        {
            head_probabilities_into(&self.root, logits, p);
        }
        if !self.architecture.is_two_stage() {
            out.leaf_ran.fill(NO_LEAF);
            return;
        }
        out.leaf_logits.copy_from_slice(&bufs.pass_leaf[..n * l]);
        for (i, &leaf) in bufs.pass_leaf_ran[..n].iter().enumerate() {
            out.leaf_ran[i] = leaf;
            let stage = &self.leaves[leaf as usize];
            let classes = stage.output_len();
            let p = &mut out.leaf_probabilities[i * l..][..l];
            head_probabilities_into(
                stage,
                &bufs.pass_leaf[i * l..][..classes],
                &mut p[..classes],
            );
            p[classes..].fill(0.0);
        }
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

    fn output_shape(&self) -> OutputShape {
        self.shape
    }

    /// After the first call at a batch size this allocates nothing with
    /// one thread (tested with a counting allocator); with several, the
    /// pool's queue allocates a block about every 63 calls.
    fn run(&self, windows: &[f32], out: BatchOutputsMut<'_>) -> Result<()> {
        let n = out.check(&self.shape, windows)?;
        if n == 0 {
            return Ok(());
        }
        let mut guard = lock(&self.buffers);
        let bufs: &mut Buffers = &mut guard;
        self.in_pool(|| {
            let mut rest = out;
            for pass in windows.chunks(MAX_PASS * WINDOW_VALUES) {
                let count = pass.len() / WINDOW_VALUES;
                let (mine, tail) = std::mem::take(&mut rest).split_at(count, &self.shape);
                rest = tail;
                self.run_pass(Contiguous(pass), count, bufs);
                self.write_pass(bufs, mine);
            }
        });
        Ok(())
    }
}

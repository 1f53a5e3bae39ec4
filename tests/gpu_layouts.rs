//! The GPU backend on layouts other than the paper's 2 × 4: RL-CNN trees
//! with a sigmoid root over 2 groups or a softmax root over 3 and more
//! (leaves of different class counts among them), and single-stage models
//! over any number of regions, against the f64 reference, at the batch
//! sizes where the kernels change (1, 7 and more than a routing chunk of
//! 256). The routing kernel is also checked on its own: G window lists in
//! window order, argmax with the first index on ties, and each leaf's own
//! indirect arguments.
//!
//! The expected outputs are the reference backend's stage outputs
//! (`run_stage_with_logits`), routed as DESIGN's batch currency says: a
//! sigmoid root sends P(group 0) ≥ 0.5 to leaf 0, a softmax root its
//! argmax, first index on ties; leaf values are as many as the largest
//! leaf's classes, 0.0 beyond the leaf that ran.

mod common;

use std::sync::{Arc, OnceLock};

use rlcnn::backend::gpu::ops::GpuOps;
use rlcnn::backend::gpu::params::{DispatchSize, KernelVariant, Precision};
use rlcnn::backend::gpu::GpuBackend;
use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::backend::{Backend, BatchOutputsMut, NO_LEAF};
use rlcnn::core::layout::Layout;
use rlcnn::core::localization::argmax;
use rlcnn::core::model::{Architecture, Head, UPPER_THRESHOLD};
use rlcnn::core::rng::SplitMix64;
use rlcnn::core::weights::{InitOptions, ModelWeights};
use rlcnn::core::window::{Window, WINDOW_VALUES};

/// How far apart the reference's top two root logits (a sigmoid root: its
/// logit and 0) must be for a window to count as routed one way whatever
/// the precision, f32 weights: logits within 1e-4 × (1 + |logit|).
const F32_ROUTING_MARGIN: f64 = 0.02;
/// The same with f16 or int8 dense weights: int8's logit error, the
/// largest, is at most 3.2e-2 × (1 + |logit|) (the conformance suite's
/// measurement), twice that for a difference of two.
const LOW_PRECISION_ROUTING_MARGIN: f64 = 0.3;

fn routing_margin(precision: Precision) -> f64 {
    match precision {
        Precision::F32 => F32_ROUTING_MARGIN,
        _ => LOW_PRECISION_ROUTING_MARGIN,
    }
}

/// Allowed differences from the reference, `abs + rel × |reference|`: the
/// bounds the conformance suite declares for the GPU backend
/// (tests/conformance/harness.rs).
#[derive(Clone, Copy, Debug)]
struct Tolerance {
    probability_abs: f32,
    probability_rel: f32,
    logit: f32,
}

fn tolerance(precision: Precision) -> Tolerance {
    let (probability_abs, probability_rel, logit) = match precision {
        Precision::F32 => (1e-5, 1e-4, 1e-4),
        Precision::F16 => (1e-3, 0.0, 5e-3),
        Precision::Int8 => (4e-2, 0.0, 1.5e-1),
    };
    Tolerance {
        probability_abs,
        probability_rel,
        logit,
    }
}

/// The raw batch currency of `n` windows, as a backend writes it.
#[derive(Clone, Debug, Default, PartialEq)]
struct Raw {
    root_probabilities: Vec<f32>,
    root_logits: Vec<f32>,
    leaf_ran: Vec<u32>,
    leaf_probabilities: Vec<f32>,
    leaf_logits: Vec<f32>,
}

impl Raw {
    /// `n` windows of `r` root and `l` leaf values, every entry a marker
    /// no backend writes (NaN, 0xDEAD), so an unwritten entry is caught.
    fn unwritten(n: usize, r: usize, l: usize) -> Raw {
        Raw {
            root_probabilities: vec![f32::NAN; n * r],
            root_logits: vec![f32::NAN; n * r],
            leaf_ran: vec![0xDEAD; n],
            leaf_probabilities: vec![f32::NAN; n * l],
            leaf_logits: vec![f32::NAN; n * l],
        }
    }

    fn as_mut(&mut self) -> BatchOutputsMut<'_> {
        BatchOutputsMut {
            root_probabilities: &mut self.root_probabilities,
            root_logits: &mut self.root_logits,
            leaf_ran: &mut self.leaf_ran,
            leaf_probabilities: &mut self.leaf_probabilities,
            leaf_logits: &mut self.leaf_logits,
        }
    }
}

/// One model over one layout, a pool of different windows, the reference's
/// expected outputs for each and which pool windows each leaf gets.
struct Fixture {
    name: String,
    weights: ModelWeights,
    /// Normalized windows back to back.
    pool: Vec<f32>,
    /// What the GPU must write for each pool window.
    expected: Raw,
    root_values: usize,
    /// The largest leaf's class count (0 for single-stage models).
    leaf_values: usize,
    /// Each leaf's class count.
    leaf_classes: Vec<usize>,
    /// Pool windows routed to each leaf (single-stage: one list of every
    /// window), with how clear of a tie each is.
    routed: Vec<Vec<(usize, f64)>>,
}

fn windows_of(values: &[f32]) -> Vec<Window> {
    values
        .chunks_exact(WINDOW_VALUES)
        .map(|v| Window::from_values(v.to_vec()).unwrap())
        .collect()
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|x| *x as f32).collect()
}

/// The leaf a root's outputs route to (DESIGN decision 2), and how clear
/// of a tie the logits are.
fn route(head: Head, probabilities: &[f32], logits: &[f64]) -> (usize, f64) {
    match head {
        Head::Binary => (
            if probabilities[0] >= UPPER_THRESHOLD {
                0
            } else {
                1
            },
            logits[0].abs(),
        ),
        Head::Classes(_) => {
            let best = argmax(probabilities);
            let second = (0..logits.len())
                .filter(|&k| k != best)
                .map(|k| logits[k])
                .fold(f64::NEG_INFINITY, f64::max);
            (best, logits[best] - second)
        }
    }
}

/// Shifts the root's output biases so the pool's windows spread over every
/// group: a sigmoid root centred on the pool's median logit, a softmax
/// root's biases moved from the most to the least chosen group until the
/// counts are about even.
fn spread_root(weights: &mut ModelWeights, pool: &[f32]) {
    let model = weights.model.clone();
    let reference = ReferenceBackend::new(Arc::new(weights.clone()));
    let windows = windows_of(pool);
    let refs: Vec<&Window> = windows.iter().collect();
    let (_, logits) = reference.run_stage_with_logits(&model.root, &refs);
    let bias = weights.tensor_mut("root.fc3.bias").unwrap();
    match model.root.head().unwrap() {
        Head::Binary => {
            let mut sorted = logits.clone();
            sorted.sort_by(f64::total_cmp);
            let mid = sorted.len() / 2;
            bias.data[0] -= ((sorted[mid - 1] + sorted[mid]) / 2.0) as f32;
        }
        Head::Classes(g) => {
            let n = logits.len() / g;
            let spread = logits.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-3);
            let mut shift = vec![0.0f64; g];
            for _ in 0..2000 {
                let mut counts = vec![0usize; g];
                for row in logits.chunks_exact(g) {
                    let shifted: Vec<f32> = row
                        .iter()
                        .zip(&shift)
                        .map(|(z, d)| (z + d) as f32)
                        .collect();
                    counts[argmax(&shifted)] += 1;
                }
                let most = (0..g).max_by_key(|&k| counts[k]).unwrap();
                let least = (0..g).min_by_key(|&k| counts[k]).unwrap();
                if counts[most] - counts[least] <= n / (2 * g) {
                    break;
                }
                shift[most] -= 0.002 * spread;
                shift[least] += 0.002 * spread;
            }
            for (b, d) in bias.data.iter_mut().zip(&shift) {
                *b += *d as f32;
            }
        }
    }
}

impl Fixture {
    fn new(architecture: Architecture, shape: &[usize], pool_size: usize, seed: u64) -> Fixture {
        let layout = Layout::from_shape(shape);
        let mut weights = ModelWeights::random_for_layout(
            architecture,
            &layout,
            InitOptions {
                seed,
                randomize_statistics: true,
            },
        )
        .unwrap();
        // Values straddling zero, as after normalization.
        let pool: Vec<f32> = common::random_windows(pool_size, seed + 1000)
            .iter()
            .flat_map(|w| w.values().iter().map(|v| 3.0 * v - 1.5).collect::<Vec<_>>())
            .collect();
        let two_stage = !weights.model.leaves.is_empty();
        if two_stage {
            spread_root(&mut weights, &pool);
        }
        let model = weights.model.clone();
        let reference = ReferenceBackend::new(Arc::new(weights.clone()));
        let windows = windows_of(&pool);
        let refs: Vec<&Window> = windows.iter().collect();
        let (p, x) = reference.run_stage_with_logits(&model.root, &refs);
        let r = p.len() / pool_size;
        let leaf_classes: Vec<usize> = model
            .leaves
            .iter()
            .map(|leaf| match leaf.head() {
                Some(Head::Classes(c)) => c,
                other => panic!("{}: head {other:?}", leaf.name),
            })
            .collect();
        let l = leaf_classes.iter().copied().max().unwrap_or(0);
        let mut expected = Raw::unwritten(pool_size, r, l);
        expected.root_probabilities = to_f32(&p);
        expected.root_logits = to_f32(&x);
        expected.leaf_ran.fill(NO_LEAF);
        expected.leaf_probabilities.fill(0.0);
        expected.leaf_logits.fill(0.0);
        let mut routed = vec![Vec::new(); leaf_classes.len().max(1)];
        if two_stage {
            let head = model.root.head().unwrap();
            let mut members = vec![Vec::new(); leaf_classes.len()];
            for i in 0..pool_size {
                let probabilities = &expected.root_probabilities[i * r..][..r];
                let (leaf, margin) = route(head, probabilities, &x[i * r..][..r]);
                expected.leaf_ran[i] = leaf as u32;
                members[leaf].push(i);
                routed[leaf].push((i, margin));
            }
            for (leaf, members) in members.iter().enumerate() {
                if members.is_empty() {
                    continue;
                }
                let refs: Vec<&Window> = members.iter().map(|&i| &windows[i]).collect();
                let (p, x) = reference.run_stage_with_logits(&model.leaves[leaf], &refs);
                let c = leaf_classes[leaf];
                for (k, &i) in members.iter().enumerate() {
                    expected.leaf_probabilities[i * l..][..c]
                        .copy_from_slice(&to_f32(&p[k * c..][..c]));
                    expected.leaf_logits[i * l..][..c].copy_from_slice(&to_f32(&x[k * c..][..c]));
                }
            }
        } else {
            routed[0] = (0..pool_size).map(|i| (i, f64::INFINITY)).collect();
        }
        let name = format!("{architecture} {shape:?}");
        for margin in [F32_ROUTING_MARGIN, LOW_PRECISION_ROUTING_MARGIN] {
            let counts: Vec<usize> = routed
                .iter()
                .map(|l| l.iter().filter(|(_, m)| *m > margin).count())
                .collect();
            eprintln!("{name}: pool windows per leaf {margin} clear of a tie: {counts:?}");
        }
        Fixture {
            name,
            weights,
            pool,
            expected,
            root_values: r,
            leaf_values: l,
            leaf_classes,
            routed,
        }
    }

    /// `n` windows and what the GPU must write for them: window k goes to
    /// leaf `(first + k) % G` for the first G, to a random leaf after that
    /// (so every leaf gets windows and the lists interleave unevenly), each
    /// leaf's pool windows taken in turn (repeated when `n` is large).
    fn batch(&self, n: usize, first: usize, margin: f64) -> (Vec<f32>, Raw) {
        let groups = self.routed.len();
        let clear: Vec<Vec<usize>> = self
            .routed
            .iter()
            .map(|l| {
                l.iter()
                    .filter(|(_, m)| *m > margin)
                    .map(|(i, _)| *i)
                    .collect()
            })
            .collect();
        assert!(
            clear.iter().all(|l| !l.is_empty()),
            "{}: every leaf needs pool windows routed to it {margin} clear of a tie",
            self.name
        );
        let mut rng = SplitMix64::new(n as u64);
        let mut taken = vec![0usize; groups];
        let (r, l) = (self.root_values, self.leaf_values);
        let mut windows = Vec::with_capacity(n * WINDOW_VALUES);
        let mut want = Raw::unwritten(n, r, l);
        for k in 0..n {
            let g = if k < groups {
                (first + k) % groups
            } else {
                ((rng.uniform() * groups as f64) as usize).min(groups - 1)
            };
            let list = &clear[g];
            let i = list[taken[g] % list.len()];
            taken[g] += 1;
            windows.extend_from_slice(&self.pool[i * WINDOW_VALUES..][..WINDOW_VALUES]);
            let e = &self.expected;
            want.root_probabilities[k * r..][..r]
                .copy_from_slice(&e.root_probabilities[i * r..][..r]);
            want.root_logits[k * r..][..r].copy_from_slice(&e.root_logits[i * r..][..r]);
            want.leaf_ran[k] = e.leaf_ran[i];
            want.leaf_probabilities[k * l..][..l]
                .copy_from_slice(&e.leaf_probabilities[i * l..][..l]);
            want.leaf_logits[k * l..][..l].copy_from_slice(&e.leaf_logits[i * l..][..l]);
        }
        (windows, want)
    }

    /// Runs `gpu` on a batch of `n` (its first window routed to leaf
    /// `first`) and checks every value it writes against the reference.
    fn check(&self, gpu: &GpuBackend, precision: Precision, n: usize, first: usize) {
        let what = format!("{} {} {n} windows", self.name, gpu.describe());
        let shape = gpu.output_shape();
        assert_eq!(
            (shape.root_values, shape.leaves, shape.leaf_values),
            (self.root_values, self.leaf_classes.len(), self.leaf_values),
            "{what}: output shape"
        );
        let (windows, want) = self.batch(n, first, routing_margin(precision));
        let mut got = Raw::unwritten(n, self.root_values, self.leaf_values);
        gpu.run(&windows, got.as_mut()).unwrap();
        assert_eq!(got.leaf_ran, want.leaf_ran, "{what}: leaf_ran");
        let mut ran: Vec<u32> = got.leaf_ran.clone();
        ran.sort_unstable();
        ran.dedup();
        assert_eq!(
            ran.len(),
            n.min(self.routed.len()),
            "{what}: the batch reaches as many leaves as it can"
        );
        let tol = tolerance(precision);
        let close = |kind: &str, got: &[f32], want: &[f32], abs: f32, rel: f32| {
            for (k, (g, w)) in got.iter().zip(want).enumerate() {
                assert!(
                    (g - w).abs() <= abs + rel * w.abs(),
                    "{what}: {kind} {k}: gpu {g} vs reference {w}"
                );
            }
        };
        let p = (tol.probability_abs, tol.probability_rel);
        close(
            "root probability",
            &got.root_probabilities,
            &want.root_probabilities,
            p.0,
            p.1,
        );
        close(
            "root logit",
            &got.root_logits,
            &want.root_logits,
            tol.logit,
            tol.logit,
        );
        let l = self.leaf_values;
        for (i, &leaf) in got.leaf_ran.iter().enumerate() {
            if leaf == NO_LEAF {
                continue;
            }
            let c = self.leaf_classes[leaf as usize];
            let (gp, wp) = (
                &got.leaf_probabilities[i * l..][..l],
                &want.leaf_probabilities[i * l..][..l],
            );
            let (gx, wx) = (
                &got.leaf_logits[i * l..][..l],
                &want.leaf_logits[i * l..][..l],
            );
            let at = format!("window {i} leaf {leaf}");
            close(&format!("{at} probability"), &gp[..c], &wp[..c], p.0, p.1);
            close(
                &format!("{at} logit"),
                &gx[..c],
                &wx[..c],
                tol.logit,
                tol.logit,
            );
            assert!(
                gp[c..].iter().chain(&gx[c..]).all(|v| *v == 0.0),
                "{what}: {at} has {c} classes; the entries beyond are 0.0: {gp:?} {gx:?}"
            );
        }
        eprintln!("{what}: matches the reference");
    }
}

fn gpu_backend(
    fixture: &Fixture,
    precision: Precision,
    variant: Option<KernelVariant>,
    max_batch: u32,
) -> GpuBackend {
    let ctx = common::gpu();
    match variant {
        None => GpuBackend::with_precision(ctx, &fixture.weights, max_batch, precision),
        Some(v) => GpuBackend::with_kernel_variant(ctx, &fixture.weights, max_batch, precision, v),
    }
    .unwrap_or_else(|e| panic!("{}: {e}", fixture.name))
}

/// The RL-CNN fixture of `shape`, built once per test binary.
fn rl_cnn(shape: &'static [usize]) -> &'static Fixture {
    static FIXTURES: OnceLock<std::sync::Mutex<Vec<(&'static [usize], &'static Fixture)>>> =
        OnceLock::new();
    let fixtures = FIXTURES.get_or_init(Default::default);
    let mut list = fixtures.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, f)) = list.iter().find(|(s, _)| *s == shape) {
        return f;
    }
    let seed = 70 + shape.iter().fold(0, |a, &r| a * 17 + r as u64);
    let fixture: &'static Fixture = Box::leak(Box::new(Fixture::new(
        Architecture::RlCnn,
        shape,
        8 * shape.len(),
        seed,
    )));
    list.push((shape, fixture));
    fixture
}

/// A batch of 7 and then of 1, f32 weights, the adapter's preferred
/// kernels. The batch of 1 runs after the 7 on the same buffers, its window
/// on leaf 0 where the 7's first window ran the last leaf: a leaf with
/// fewer classes than the one before it in that row must still write 0.0
/// beyond its own.
fn check_rl_cnn(shape: &'static [usize]) {
    let fixture = rl_cnn(shape);
    let gpu = gpu_backend(fixture, Precision::F32, None, 8);
    fixture.check(&gpu, Precision::F32, 7, shape.len() - 1);
    fixture.check(&gpu, Precision::F32, 1, 0);
}

#[test]
fn rl_cnn_2x4_matches_the_reference() {
    check_rl_cnn(&[4, 4]);
}

#[test]
fn rl_cnn_2x3_matches_the_reference() {
    check_rl_cnn(&[3, 3]);
}

#[test]
fn rl_cnn_3x4_softmax_root_matches_the_reference() {
    check_rl_cnn(&[4, 4, 4]);
}

#[test]
fn rl_cnn_4x2_softmax_root_matches_the_reference() {
    check_rl_cnn(&[2, 2, 2, 2]);
}

#[test]
fn rl_cnn_with_a_one_region_group_matches_the_reference() {
    check_rl_cnn(&[1, 3]);
}

#[test]
fn rl_cnn_with_leaves_of_different_sizes_matches_the_reference() {
    check_rl_cnn(&[4, 2, 3]);
}

/// From 8 windows the subgroup dense kernels run in every leaf (on
/// lavapipe): three leaves of 4, 2 and 3 classes. (More than a routing
/// chunk of 256 windows is checked on the routing kernel alone below and on
/// a single-stage model: RL-CNN at 300 windows takes minutes on lavapipe.)
#[test]
fn rl_cnn_4_2_3_at_12_windows_matches_the_reference() {
    let fixture = rl_cnn(&[4, 2, 3]);
    let gpu = gpu_backend(fixture, Precision::F32, None, 12);
    fixture.check(&gpu, Precision::F32, 12, 0);
}

/// f16 and int8 dense weights, and the `wide` kernels (split-K GEMV at
/// batch 1, its partial sums shared by the leaves in turn).
#[test]
fn rl_cnn_4_2_3_in_other_precisions_and_kernels_matches_the_reference() {
    let fixture = rl_cnn(&[4, 2, 3]);
    for precision in [Precision::F16, Precision::Int8] {
        let gpu = gpu_backend(fixture, precision, None, 8);
        fixture.check(&gpu, precision, 7, 1);
    }
    let gpu = gpu_backend(fixture, Precision::F32, Some(KernelVariant::Wide), 8);
    fixture.check(&gpu, Precision::F32, 1, 2);
    fixture.check(&gpu, Precision::F32, 7, 0);
}

#[test]
fn single_stage_models_over_other_region_counts_match_the_reference() {
    let bn_dcnn = Fixture::new(Architecture::BnDcnn, &[2, 2, 2], 8, 91);
    let gpu = gpu_backend(&bn_dcnn, Precision::F32, None, 8);
    for n in [7, 1] {
        bn_dcnn.check(&gpu, Precision::F32, n, 0);
    }
    let gru = Fixture::new(Architecture::Gru, &[6], 8, 92);
    let gpu = gpu_backend(&gru, Precision::F32, None, 300);
    for n in [300, 7, 1] {
        gru.check(&gpu, Precision::F32, n, 0);
    }
    // A head of 40 regions: past the row counts where the dense kernels
    // change (16 rows).
    let wide = Fixture::new(Architecture::Gru, &[16, 16, 8], 8, 93);
    let gpu = gpu_backend(&wide, Precision::F32, None, 8);
    wide.check(&gpu, Precision::F32, 7, 0);
}

/// The routing kernel alone: each leaf's list in window order, its count,
/// and the indirect arguments of each leaf's own plan.
#[test]
fn routing_lists_every_leaf_in_window_order_by_argmax_first_on_ties() {
    let ops = GpuOps::new(common::gpu()).unwrap();
    let plan_of = |leaf: usize| -> Vec<DispatchSize> {
        let mut plan = vec![
            DispatchSize::Elementwise {
                per_window: 153_600,
            },
            DispatchSize::Dense { rows: 1024 },
            DispatchSize::Dense {
                rows: 1 + leaf as u32,
            },
        ];
        // Leaves of different lengths, as with a 16-row head's extra step.
        plan.extend((0..leaf % 3).map(|_| DispatchSize::Single));
        plan
    };
    let check = |what: &str, root: &[f32], classes: usize, leaves: usize| {
        let plans: Vec<Vec<DispatchSize>> = (0..leaves).map(plan_of).collect();
        let routed = ops.route_leaves(root, classes, &plans).unwrap();
        let n = root.len() / classes;
        let leaf_of = |b: usize| -> usize {
            let row = &root[b * classes..][..classes];
            if classes == 1 {
                if row[0] >= UPPER_THRESHOLD {
                    0
                } else {
                    1
                }
            } else {
                argmax(row)
            }
        };
        let mut slot = 0;
        for (leaf, plan) in plans.iter().enumerate() {
            let want: Vec<u32> = (0..n)
                .filter(|&b| leaf_of(b) == leaf)
                .map(|b| b as u32)
                .collect();
            assert_eq!(routed.lists[leaf], want, "{what}: leaf {leaf}'s windows");
            assert_eq!(routed.counts[leaf] as usize, want.len(), "{what}: count");
            for (k, size) in plan.iter().enumerate() {
                let got = routed.dispatch_args[slot];
                slot += 1;
                if want.is_empty() {
                    assert_eq!(got[0], 0, "{what}: an empty leaf {leaf} dispatches nothing");
                } else {
                    let (x, y, z) = size.workgroups(want.len() as u32);
                    assert_eq!(got, [x, y, z], "{what}: leaf {leaf} entry {k}");
                }
            }
        }
        assert_eq!(
            routed.dispatch_args.len(),
            slot,
            "{what}: one slot per entry"
        );
    };
    // Ties go to the first of the tied classes.
    let ties = [
        0.25,
        0.25,
        0.5, //
        0.4,
        0.4,
        0.2, //
        0.2,
        0.4,
        0.4, //
        1.0 / 3.0,
        1.0 / 3.0,
        1.0 / 3.0, //
        0.0,
        0.0,
        1.0,
    ];
    check("ties", &ties, 3, 3);
    for (seed, n) in [(1u64, 1usize), (2, 7), (3, 300), (4, 600)] {
        for leaves in [3, 4, 5, 16] {
            // Quantized so that ties happen often.
            let root: Vec<f32> =
                common::random_f32(n * leaves, seed * 31 + leaves as u64, 0.0, 4.0)
                    .iter()
                    .map(|v| v.floor() / 4.0)
                    .collect();
            check(
                &format!("{leaves} leaves, {n} windows"),
                &root,
                leaves,
                leaves,
            );
        }
        // A sigmoid root over 2 leaves with plans of different lengths.
        let p = common::random_f32(n, seed + 100, 0.0, 1.0);
        check(&format!("sigmoid, {n} windows"), &p, 1, 2);
    }
}

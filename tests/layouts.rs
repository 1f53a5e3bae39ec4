//! Port layouts other than the paper's through the inference engine: for
//! trees of shape [4, 4], [3, 3], [4, 4, 4], [2, 2, 2, 2] and [1, 3],
//! RL-CNN (a sigmoid root for two groups, a softmax root beyond) and the
//! single-stage models (BN-DCNN, a GRU) on seeded random weights; the
//! native CPU backend on every instruction set this machine runs (on one
//! thread; the best one on three too) against
//! the f64 reference at batches 1, 7 and 72 whose windows route to every
//! leaf; forced routing to each leaf; the weights' metadata keeping the
//! layout; and `score`, `info` and `init-weights --layout` naming
//! columns and groups from it.

#[path = "common/mod.rs"]
mod common;

// The conformance suite's harness: building backends per ISA, running them
// into marked buffers and comparing with the reference.
#[allow(dead_code)]
#[path = "conformance/harness.rs"]
mod harness;

use std::sync::Arc;

use common::cli::{rlcnn, s, stderr, stdout};
use harness::{assert_conforms_over, cpu, cpu_isas, outputs_of, tolerance, Kind};
use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::backend::{Backend, BatchOutputs, OutputShape, Precision, NO_LEAF};
use rlcnn::core::layout::Layout;
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::{InitOptions, ModelWeights, StorageDtype};
use rlcnn::core::window::{Window, WINDOW_VALUES};
use rlcnn::Localizer;

/// The tree shapes every test runs.
const SHAPES: [&[usize]; 5] = [&[4, 4], &[3, 3], &[4, 4, 4], &[2, 2, 2, 2], &[1, 3]];
/// RL-CNN, a CNN baseline with batch norm, a recurrent baseline.
const ARCHITECTURES: [Architecture; 3] =
    [Architecture::RlCnn, Architecture::BnDcnn, Architecture::Gru];
/// Windows in a model's pool; the largest batch is all of them.
const POOL: usize = 72;

/// Seeded random weights over a layout of `shape` (names only), every
/// bias and batch-norm statistic random so every term matters.
fn weights_for(architecture: Architecture, shape: &[usize], seed: u64) -> ModelWeights {
    let options = InitOptions {
        seed,
        randomize_statistics: true,
    };
    ModelWeights::random_for_layout(architecture, &Layout::from_shape(shape), options).unwrap()
}

/// `n` normalized-like windows straddling zero, back to back.
fn pool(n: usize, seed: u64) -> Vec<f32> {
    common::random_windows(n, seed)
        .iter()
        .flat_map(|w| w.values().iter().map(|v| 3.0 * v - 1.5).collect::<Vec<_>>())
        .collect()
}

/// Moves the root's output layer so the pool's windows spread over every
/// leaf: a sigmoid root's bias to the median logit (half each way); a
/// softmax root's rows scaled to unit spread over the pool and centred, so
/// each group wins on some windows.
fn spread_root(weights: &mut ModelWeights, windows: &[f32]) {
    let reference = ReferenceBackend::with_threads(Arc::new(weights.clone()), 2);
    let windows: Vec<Window> = windows
        .chunks_exact(WINDOW_VALUES)
        .map(|v| Window::from_values(v.to_vec()).unwrap())
        .collect();
    let refs: Vec<&Window> = windows.iter().collect();
    let (_, logits) = reference.run_stage_with_logits(&weights.model.root, &refs);
    let classes = logits.len() / windows.len();
    let weight_len = weights.tensor("root.fc3.weight").data.len() / classes;
    for c in 0..classes {
        let mut column: Vec<f64> = logits.iter().skip(c).step_by(classes).copied().collect();
        column.sort_by(f64::total_cmp);
        let mid = column.len() / 2;
        let centre = (column[mid - 1] + column[mid]) / 2.0;
        let spread = (column[column.len() * 3 / 4] - column[column.len() / 4]).max(1e-6);
        let scale = if classes == 1 { 1.0 } else { 1.0 / spread };
        let bias = &mut weights.tensor_mut("root.fc3.bias").unwrap().data[c];
        *bias = ((*bias as f64 - centre) * scale) as f32;
        let weight = weights.tensor_mut("root.fc3.weight").unwrap();
        for w in &mut weight.data[c * weight_len..][..weight_len] {
            *w = (*w as f64 * scale) as f32;
        }
    }
}

/// The outputs of `all` at `indices`, as a batch of their own.
fn select(all: &BatchOutputs, indices: &[usize]) -> BatchOutputs {
    let shape = all.shape();
    let (r, l) = (shape.root_values, shape.leaf_values);
    let mut out = BatchOutputs::new(shape);
    out.resize(indices.len()).unwrap();
    let to = out.as_mut();
    for (k, &i) in indices.iter().enumerate() {
        let from = all.window(i);
        to.root_probabilities[k * r..][..r].copy_from_slice(from.root_probabilities);
        to.root_logits[k * r..][..r].copy_from_slice(from.root_logits);
        to.leaf_ran[k] = from.leaf_ran.map_or(NO_LEAF, |leaf| leaf as u32);
        to.leaf_probabilities[k * l..][..l].copy_from_slice(from.leaf_probabilities);
        to.leaf_logits[k * l..][..l].copy_from_slice(from.leaf_logits);
    }
    out
}

fn windows_at(pool: &[f32], indices: &[usize]) -> Vec<f32> {
    indices
        .iter()
        .flat_map(|&i| &pool[i * WINDOW_VALUES..][..WINDOW_VALUES])
        .copied()
        .collect()
}

/// Batch index lists: single windows of different leaves, 7 windows
/// taking each leaf in turn, and the whole pool.
fn batches(reference: &BatchOutputs, leaves: usize) -> Vec<Vec<usize>> {
    let by_leaf: Vec<Vec<usize>> = (0..leaves.max(1))
        .map(|leaf| {
            (0..POOL)
                .filter(|&i| reference.window(i).leaf_ran.is_none_or(|l| l == leaf))
                .collect()
        })
        .collect();
    let mut turn = (0..).flat_map(|k| by_leaf.iter().filter_map(move |w| w.get(k).copied()));
    let seven: Vec<usize> = turn.by_ref().take(7).collect();
    let mut out: Vec<Vec<usize>> = by_leaf.iter().map(|w| vec![w[0]]).collect();
    out.push(seven);
    out.push((0..POOL).collect());
    out
}

// One test per architecture, so that the three run side by side.
#[test]
fn cpu_matches_the_reference_on_every_layout_isa_and_batch_rl_cnn() {
    cpu_matches_the_reference_on_every_layout_isa_and_batch(0);
}

#[test]
fn cpu_matches_the_reference_on_every_layout_isa_and_batch_bn_dcnn() {
    cpu_matches_the_reference_on_every_layout_isa_and_batch(1);
}

#[test]
fn cpu_matches_the_reference_on_every_layout_isa_and_batch_gru() {
    cpu_matches_the_reference_on_every_layout_isa_and_batch(2);
}

/// ARCHITECTURES[a_i] over every shape: every ISA on one thread, and the
/// best ISA on three too (the split of a batch over threads is the same
/// code whatever the kernels, and each ISA's kernels are the same code
/// whatever the thread count).
fn cpu_matches_the_reference_on_every_layout_isa_and_batch(a_i: usize) {
    let isas = cpu_isas();
    let architecture = ARCHITECTURES[a_i];
    for (s_i, shape) in SHAPES.iter().enumerate() {
        let seed = 100 + 10 * s_i as u64 + a_i as u64;
        let mut weights = weights_for(architecture, shape, seed);
        let windows = pool(POOL, seed + 1000);
        if architecture.is_two_stage() {
            spread_root(&mut weights, &windows);
        }
        let out_shape = OutputShape::of(&weights.model);
        let reference = ReferenceBackend::with_threads(Arc::new(weights.clone()), 2);
        let all = outputs_of(&reference, out_shape, &windows);
        let what = format!("{architecture} over {shape:?}");
        if architecture.is_two_stage() {
            // The pool routes to every leaf, each with its own class count.
            assert_eq!(out_shape.leaves, shape.len(), "{what}");
            assert_eq!(out_shape.leaf_values, *shape.iter().max().unwrap());
            for leaf in 0..shape.len() {
                let ran = (0..POOL)
                    .filter(|&i| all.window(i).leaf_ran == Some(leaf))
                    .count();
                assert!(ran > 0, "{what}: no pool window routes to leaf {leaf}");
            }
        } else {
            assert_eq!(out_shape.root_values, shape.iter().sum::<usize>());
        }
        for (i_i, isa) in isas.iter().enumerate() {
            let thread_counts: &[usize] = if i_i == 0 { &[1, 3] } else { &[1] };
            for &threads in thread_counts {
                let backend = cpu(&weights, Precision::F32, *isa, threads);
                let tol = tolerance(Kind::Cpu { threads }, Precision::F32);
                for indices in batches(&all, out_shape.leaves) {
                    let got = outputs_of(&backend, out_shape, &windows_at(&windows, &indices));
                    let want = select(&all, &indices);
                    let label = format!("{what}: {}, batch {}", backend.describe(), indices.len());
                    let a = assert_conforms_over(&label, &got, &want, tol, shape);
                    if architecture.is_two_stage() && indices.len() >= 7 {
                        let leaves_seen = a.per_leaf.iter().filter(|&&n| n > 0).count();
                        assert_eq!(leaves_seen, shape.len(), "{label}: {a:?}");
                    }
                    check_answers(&label, &got, shape);
                }
            }
        }
    }
}

/// Every answer of `outputs` is consistent with the layout of `shape`:
/// the region lies in the answer's group, `p_leaf` has that group's
/// length and `p_region` is its largest entry; padding is zero.
fn check_answers(what: &str, outputs: &BatchOutputs, shape: &[usize]) {
    for i in 0..outputs.len() {
        let w = outputs.window(i);
        let l = w.localization(shape);
        let first: usize = shape[..l.group].iter().sum();
        assert!(
            (first..first + shape[l.group]).contains(&l.region.index()),
            "{what}: window {i}: region {} outside group {}",
            l.region.index(),
            l.group
        );
        assert_eq!(l.p_leaf.len(), shape[l.group], "{what}: window {i}");
        assert_eq!(l.p_groups.len(), shape.len(), "{what}: window {i}");
        let best = l.p_leaf.iter().copied().fold(f32::MIN, f32::max);
        assert_eq!(l.p_region, best, "{what}: window {i}");
        if let Some(leaf) = w.leaf_ran {
            assert_eq!(leaf, l.group);
            assert!(w.leaf_probabilities[shape[leaf]..]
                .iter()
                .all(|&p| p == 0.0));
            assert!(w.leaf_logits[shape[leaf]..].iter().all(|&p| p == 0.0));
        }
    }
}

/// Sets the root's output bias so every window routes to `group`.
fn force_group(weights: &mut ModelWeights, groups: usize, group: usize) {
    let bias = &mut weights.tensor_mut("root.fc3.bias").unwrap().data;
    if groups == 2 {
        bias[0] = if group == 0 { 1e3 } else { -1e3 };
    } else {
        for (g, b) in bias.iter_mut().enumerate() {
            *b = if g == group { 1e3 } else { 0.0 };
        }
    }
}

#[test]
fn every_backend_runs_the_leaf_the_root_chose() {
    let isa = *cpu_isas().first().unwrap();
    let windows = pool(5, 7);
    for shape in SHAPES {
        for group in 0..shape.len() {
            let mut weights = weights_for(Architecture::RlCnn, shape, 11);
            force_group(&mut weights, shape.len(), group);
            let out_shape = OutputShape::of(&weights.model);
            let reference = ReferenceBackend::with_threads(Arc::new(weights.clone()), 1);
            let cpu = cpu(&weights, Precision::F32, isa, 2);
            let backends: [&dyn Backend; 2] = [&reference, &cpu];
            for backend in backends {
                let out = outputs_of(backend, out_shape, &windows);
                for i in 0..out.len() {
                    let w = out.window(i);
                    let what = format!("{}: {shape:?} window {i}", backend.describe());
                    assert_eq!(w.leaf_ran, Some(group), "{what}");
                    let l = w.localization(shape);
                    assert_eq!((l.group, l.p_leaf.len()), (group, shape[group]), "{what}");
                    if shape[group] == 1 {
                        // A group of one region: its leaf's softmax is exactly 1.
                        assert_eq!(l.p_region, 1.0, "{what}");
                        assert_eq!(l.region.index(), shape[..group].iter().sum::<usize>());
                    }
                    assert_eq!(l.half().is_some(), shape.len() == 2, "{what}");
                }
            }
        }
    }
}

#[test]
fn the_localizer_names_answers_from_the_layout() {
    let layout = two_by_three();
    for architecture in ARCHITECTURES {
        let weights = ModelWeights::random_for_layout(
            architecture,
            &layout,
            InitOptions {
                seed: 3,
                randomize_statistics: false,
            },
        )
        .unwrap();
        let localizer = Localizer::reference(Arc::new(weights));
        assert_eq!(localizer.layout(), &layout);
        assert_eq!(localizer.region_shape(), [3, 3]);
        for answer in localizer.localize(common::random_windows(6, 4)).unwrap() {
            let l = answer.unwrap();
            assert_eq!(layout.group_of_region(l.region.index()).unwrap().0, l.group);
            assert_eq!(l.p_leaf.len(), 3);
            let sum: f32 = l.p_groups.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5, "{architecture}: {:?}", l.p_groups);
        }
    }
}

/// A 2 × 3 face with names of its own (and points).
fn two_by_three() -> Layout {
    Layout::from_toml_str(TWO_BY_THREE).unwrap()
}

const TWO_BY_THREE: &str = r#"
name = "two-by-three"
[[groups]]
name = "top"
[[groups.regions]]
name = "A"
points = [{ name = "A1", x_mm = -3.0, y_mm = 2.0 }, { name = "A2", x_mm = -4.0, y_mm = 2.5 }]
[[groups.regions]]
name = "B"
points = [{ name = "B1", x_mm = 0.0, y_mm = 3.0 }]
[[groups.regions]]
name = "C"
points = [{ name = "C1", x_mm = 3.0, y_mm = 2.0 }]
[[groups]]
name = "bottom"
[[groups.regions]]
name = "D"
points = [{ name = "D1", x_mm = 3.0, y_mm = -2.0 }]
[[groups.regions]]
name = "E"
points = [{ name = "E1", x_mm = 0.0, y_mm = -3.0 }]
[[groups.regions]]
name = "F"
points = [{ name = "F1", x_mm = -3.0, y_mm = -2.0 }]
"#;

/// The metadata keys of a safetensors file.
fn metadata_keys(path: &std::path::Path) -> Vec<String> {
    let bytes = std::fs::read(path).unwrap();
    let (_, metadata) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut keys: Vec<String> = metadata
        .metadata()
        .iter()
        .flatten()
        .map(|(k, _)| k.clone())
        .collect();
    keys.sort();
    keys
}

#[test]
fn saved_weights_keep_their_layout_and_the_paper_writes_none() {
    let dir = tempfile::tempdir().unwrap();
    let mut layouts: Vec<Layout> = SHAPES.iter().map(|s| Layout::from_shape(s)).collect();
    layouts.push(two_by_three());
    for (k, layout) in layouts.iter().enumerate() {
        for architecture in ARCHITECTURES {
            let options = InitOptions {
                seed: k as u64,
                randomize_statistics: false,
            };
            let w = ModelWeights::random_for_layout(architecture, layout, options).unwrap();
            let path = dir.path().join(format!("{k}-{architecture}.safetensors"));
            w.save(&path, StorageDtype::F32).unwrap();
            let back = ModelWeights::load(&path).unwrap();
            assert_eq!(
                &back.metadata.layout, layout,
                "{architecture} over {layout:?}"
            );
            assert_eq!(back.model, w.model);
            assert_eq!(back.region_shape(), layout.shape());
            assert!(metadata_keys(&path).contains(&"layout".to_string()));
        }
    }
    let paper = ModelWeights::random(
        Architecture::RlCnn,
        InitOptions {
            seed: 1,
            randomize_statistics: false,
        },
    );
    let path = dir.path().join("paper.safetensors");
    paper.save(&path, StorageDtype::F32).unwrap();
    assert!(!metadata_keys(&path).contains(&"layout".to_string()));
    assert_eq!(
        ModelWeights::load(&path).unwrap().metadata.layout,
        Layout::paper()
    );
}

/// `init-weights --layout` of `toml` and `architecture` in `dir`.
fn init_weights_with_layout(
    dir: &std::path::Path,
    toml: &str,
    architecture: &str,
) -> std::path::PathBuf {
    let layout = dir.join(format!("{architecture}-layout.toml"));
    std::fs::write(&layout, toml).unwrap();
    let w = dir.join(format!("{architecture}.safetensors"));
    let o = rlcnn(&[
        "init-weights",
        "--seed",
        "9",
        "--out",
        s(&w),
        "--architecture",
        architecture,
        "--layout",
        s(&layout),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    w
}

#[test]
fn score_names_columns_from_a_two_by_three_layout() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("windows.npy");
    rlcnn::pipeline::input::write_npy_windows(&input, &common::random_windows(9, 21)).unwrap();
    let names = ["A", "B", "C", "D", "E", "F"];
    for architecture in ["rl-cnn", "bn-dcnn"] {
        let w = init_weights_with_layout(dir.path(), TWO_BY_THREE, architecture);
        let o = common::cli::score_input(&w, &input, &[]);
        assert!(o.status.success(), "{}", stderr(&o));
        let csv = stdout(&o);
        let mut lines = csv.lines();
        assert_eq!(
            lines.next().unwrap(),
            "index,source,window,onset_sample,onset_time_s,p_upper,half,\
             p_leaf_1,p_leaf_2,p_leaf_3,region,p_region,reason"
        );
        let mut rows = 0;
        for line in lines {
            let f: Vec<&str> = line.split(',').collect();
            assert_eq!(f.len(), 13, "{line}");
            let region = names.iter().position(|n| *n == f[10]).expect(line);
            assert_eq!(f[6], if region < 3 { "top" } else { "bottom" }, "{line}");
            let p_leaf: Vec<f32> = f[7..10].iter().map(|v| v.parse().unwrap()).collect();
            assert_eq!(f[11].parse::<f32>().unwrap(), p_leaf[region % 3], "{line}");
            rows += 1;
        }
        assert_eq!(rows, 9);
        // JSON Lines: group, p_groups and region by name.
        let o = common::cli::score_input(&w, &input, &["--format", "jsonl"]);
        assert!(o.status.success(), "{}", stderr(&o));
        for line in stdout(&o).lines() {
            let row: serde_json::Value = serde_json::from_str(line).unwrap();
            let region = row["region"].as_str().unwrap();
            assert!(names.contains(&region), "{line}");
            assert!(
                ["top", "bottom"].contains(&row["group"].as_str().unwrap()),
                "{line}"
            );
            assert_eq!(row["p_groups"].as_array().unwrap().len(), 2, "{line}");
            assert_eq!(row["p_leaf"].as_array().unwrap().len(), 3, "{line}");
        }
    }
    // `info` prints the layout the file carries.
    let o = rlcnn(&[
        "info",
        "--weights",
        s(&dir.path().join("rl-cnn.safetensors")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("layout: two-by-three (2 groups, 6 regions: 2 × 3; 7 points)"),
        "{out}"
    );
    assert!(out.contains("group bottom (3 regions)"), "{out}");
    assert!(
        out.contains("region A: 2 points, x/y mm: A1 (-3.0, 2.0), A2 (-4.0, 2.5)"),
        "{out}"
    );
}

#[test]
fn score_of_three_unequal_groups_writes_p_group_and_empty_leaf_columns() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("windows.npy");
    rlcnn::pipeline::input::write_npy_windows(&input, &common::random_windows(12, 22)).unwrap();
    let toml = Layout::from_shape(&[1, 3, 2]).to_toml_string();
    let w = init_weights_with_layout(dir.path(), &toml, "rl-cnn");
    let o = common::cli::score_input(&w, &input, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = stdout(&o);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "index,source,window,onset_sample,onset_time_s,p_group,half,\
         p_leaf_1,p_leaf_2,p_leaf_3,region,p_region,reason"
    );
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let group = ["G1", "G2", "G3"]
            .iter()
            .position(|g| *g == f[6])
            .expect(line);
        let regions = [1, 3, 2][group];
        assert!(
            f[7..7 + regions].iter().all(|v| v.parse::<f32>().is_ok()),
            "{line}"
        );
        assert!(f[7 + regions..10].iter().all(|v| v.is_empty()), "{line}");
    }
    // NPY rows: p_group, three leaf columns (NaN past the group's), region number.
    let out = dir.path().join("rows.npy");
    let o = common::cli::score_input(&w, &input, &["--format", "npy", "--output", s(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let header = rlcnn::pipeline::npy::read_npy_header(&out).unwrap();
    assert_eq!(header.shape, [12, 5]);
    let bad = init_weights_with_layout_error(dir.path());
    assert!(bad.contains("bad-layout.toml"), "{bad}");
}

/// A folder scored into an NPY inside it, with weights over layouts other
/// than the paper's (other row widths, NaN in the leaf columns a smaller
/// group leaves empty): run again, the output is recognised as the run's
/// own and not read back as input.
#[test]
fn a_folder_scored_again_skips_its_own_npy_rows_of_any_layout() {
    let dir = tempfile::tempdir().unwrap();
    for (k, toml) in [
        TWO_BY_THREE.to_string(),
        Layout::from_shape(&[1, 3, 2]).to_toml_string(),
    ]
    .iter()
    .enumerate()
    {
        let run = dir.path().join(format!("run-{k}"));
        let data = run.join("data");
        std::fs::create_dir_all(&data).unwrap();
        rlcnn::pipeline::input::write_npy_windows(
            data.join("windows.npy"),
            &common::random_windows(5, 23),
        )
        .unwrap();
        let w = init_weights_with_layout(&run, toml, "rl-cnn");
        let out = data.join("rows.npy");
        let score = || {
            let o = common::cli::score_input(&w, &data, &["--format", "npy", "--output", s(&out)]);
            assert!(o.status.success(), "{}", stderr(&o));
            std::fs::read(&out).unwrap()
        };
        let first = score();
        assert_eq!(score(), first, "layout {k}: rows.npy was read back");
    }
}

/// `init-weights --layout` of a file that is no layout: the error.
fn init_weights_with_layout_error(dir: &std::path::Path) -> String {
    let layout = dir.join("bad-layout.toml");
    std::fs::write(&layout, "name = \"x\"\n[[groups]]\nname = 3\n").unwrap();
    let o = rlcnn(&[
        "init-weights",
        "--seed",
        "1",
        "--out",
        s(&dir.join("bad.safetensors")),
        "--layout",
        s(&layout),
    ]);
    assert!(!o.status.success());
    assert!(!dir.join("bad.safetensors").exists());
    stderr(&o)
}

//! The outside numerical reference: every architecture exported with
//! `export_onnx`, run in ONNX Runtime (from PyPI, in a cached virtual
//! environment that `tools/python-env.sh` makes), and compared with rlcnn's
//! reference, CPU and GPU backends — logits and probabilities within
//! abs 1e-5 + rel 1e-4, regions identical except at near-ties — on random
//! windows and on the case-1 zero-shot windows; both flatten orders, f16
//! files, the normalization in the graph and in the metadata. And every
//! export imports back with byte-identical tensors.
//!
//! ONNX Runtime shares nothing with rlcnn: not the loader, not the flatten
//! permutation, not the pooling-padding rule, not the gate order.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};

use rlcnn::backend::cpu::CpuBackend;
use rlcnn::backend::gpu::GpuBackend;
use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::backend::BatchOutputs;
use rlcnn::core::model::{Architecture, AXES};
use rlcnn::core::weights::{FlattenOrder, ModelWeights, Normalization, StorageDtype};
use rlcnn::core::window::Window;
use rlcnn::interop::{export_onnx, import, ExportOptions, ImportOptions};
use rlcnn::pipeline::input::write_npy_windows;

const ABS: f64 = 1e-5;
const REL: f64 = 1e-4;
/// P(upper) this close to 0.5, or two leaf probabilities this close, is a
/// near-tie: the region may differ between engines there.
const TIE: f64 = 1e-5;

/// The Python of the cached environment with onnxruntime and numpy. Fails,
/// saying how to get one, where it cannot be made.
fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        let out = Command::new("bash")
            .arg("tools/python-env.sh")
            .output()
            .expect("bash runs tools/python-env.sh");
        assert!(
            out.status.success(),
            "this test needs python3 (with venv) and PyPI to install onnxruntime and numpy \
             into a cached environment (tools/python-env.sh; Debian: apt-get install python3-venv):\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        PathBuf::from(stdout.lines().last().expect("the script prints the python").trim())
    })
}

/// One stage's ONNX Runtime outputs: `[window][outputs]` flat.
struct OrtStage {
    logits: Vec<f32>,
    probabilities: Vec<f32>,
    width: usize,
}

/// Runs every graph in `model_dir` on `windows` in ONNX Runtime.
fn run_ort(model_dir: &Path, windows: &[Window], work: &Path) -> Vec<(String, OrtStage)> {
    let x = work.join("windows.npy");
    write_npy_windows(&x, windows).unwrap();
    let out = work.join("ort");
    let status = Command::new(python())
        .args(["tools/onnx_run.py", "--model-dir"])
        .arg(model_dir)
        .arg("--windows")
        .arg(&x)
        .arg("--out")
        .arg(&out)
        .status()
        .expect("python runs");
    assert!(
        status.success(),
        "tools/onnx_run.py failed on {}",
        model_dir.display()
    );
    let mut stages = Vec::new();
    for stage in ["root", "upper", "lower"] {
        let logits = out.join(format!("{stage}.logits.npy"));
        if !logits.exists() {
            continue;
        }
        let (logits, width) = read_npy_2d(&logits);
        let (probabilities, _) = read_npy_2d(&out.join(format!("{stage}.probabilities.npy")));
        stages.push((
            stage.to_string(),
            OrtStage {
                logits,
                probabilities,
                width,
            },
        ));
    }
    stages
}

/// An `[N, K]` f32 array, read with npyz (not rlcnn's own NPY reader).
fn read_npy_2d(path: &Path) -> (Vec<f32>, usize) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    assert_eq!(shape.len(), 2, "{}", path.display());
    (npy.into_vec::<f32>().unwrap(), shape[1] as usize)
}

fn close(got: f32, want: f32) -> bool {
    let (g, w) = (got as f64, want as f64);
    (g - w).abs() <= ABS + REL * w.abs()
}

/// The largest |difference| beyond tolerance, with where it is; `None` when all are within.
fn worst(what: &str, got: &[f32], want: &[f32]) -> Option<String> {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    got.iter()
        .zip(want)
        .enumerate()
        .filter(|(_, (g, w))| !close(**g, **w))
        .max_by(|a, b| {
            let d = |(_, (g, w)): &(usize, (&f32, &f32))| (**g - **w).abs();
            d(a).total_cmp(&d(b))
        })
        .map(|(i, (g, w))| format!("{what}[{i}]: rlcnn {g}, ONNX Runtime {w}"))
}

/// Compares one backend's outputs with ONNX Runtime's: the root's logits
/// and probabilities, the leaf that ran against the same leaf in ORT, and
/// the regions except at near-ties. Returns the regions compared.
fn compare(
    backend: &str,
    architecture: Architecture,
    got: &BatchOutputs,
    ort: &[(String, OrtStage)],
) -> usize {
    let stage = |name: &str| &ort.iter().find(|(s, _)| s == name).expect("stage run").1;
    let root = stage("root");
    let mut problems = Vec::new();
    let mut regions_compared = 0;
    let mut max_diff = 0.0f32;
    let mut track = |a: &[f32], b: &[f32]| {
        for (x, y) in a.iter().zip(b) {
            max_diff = max_diff.max((x - y).abs());
        }
    };
    for i in 0..got.len() {
        let out = got.window(i);
        let row = |s: &OrtStage, v: &'_ [f32]| v[i * s.width..(i + 1) * s.width].to_vec();
        let (root_logits, root_p) = (row(root, &root.logits), row(root, &root.probabilities));
        track(out.root_logits, &root_logits);
        track(out.root_probabilities, &root_p);
        problems.extend(worst(
            &format!("window {i} root logits"),
            out.root_logits,
            &root_logits,
        ));
        problems.extend(worst(
            &format!("window {i} root probabilities"),
            out.root_probabilities,
            &root_p,
        ));
        let (ort_region, tie) = if architecture.is_two_stage() {
            let p_upper = root_p[0] as f64;
            let leaf_index = out.leaf_ran.expect("two-stage output has a leaf");
            let leaf_p = out.leaf_probabilities;
            let leaf_stage = stage(if leaf_index == 0 { "upper" } else { "lower" });
            track(out.leaf_logits, &row(leaf_stage, &leaf_stage.logits));
            track(leaf_p, &row(leaf_stage, &leaf_stage.probabilities));
            problems.extend(worst(
                &format!("window {i} leaf logits"),
                out.leaf_logits,
                &row(leaf_stage, &leaf_stage.logits),
            ));
            problems.extend(worst(
                &format!("window {i} leaf probabilities"),
                leaf_p,
                &row(leaf_stage, &leaf_stage.probabilities),
            ));
            // The region ORT's own outputs give, from its own routing.
            let upper = p_upper >= 0.5;
            let chosen = stage(if upper { "upper" } else { "lower" });
            let p = row(chosen, &chosen.probabilities);
            let (best, tie) = argmax_with_tie(&p);
            (
                best + if upper { 1 } else { 5 },
                tie || (p_upper - 0.5).abs() < TIE,
            )
        } else {
            let (best, tie) = argmax_with_tie(&root_p);
            (best + 1, tie)
        };
        if !tie {
            regions_compared += 1;
            let region = out.localization(&[4, 4]).region.number();
            if region != ort_region {
                problems.push(format!(
                    "window {i}: rlcnn region R{region}, ONNX Runtime R{ort_region}"
                ));
            }
        }
    }
    eprintln!(
        "{backend} vs ONNX Runtime ({architecture}): max |difference| {max_diff:.2e}, {regions_compared} regions compared"
    );
    assert!(
        problems.is_empty(),
        "{backend} against ONNX Runtime ({architecture}), {} difference(s) beyond abs {ABS} + rel {REL}:\n  {}",
        problems.len(),
        problems.iter().take(12).cloned().collect::<Vec<_>>().join("\n  ")
    );
    regions_compared
}

fn argmax_with_tie(p: &[f32]) -> (usize, bool) {
    let mut order: Vec<usize> = (0..p.len()).collect();
    order.sort_by(|&a, &b| p[b].total_cmp(&p[a]));
    let tie = p.len() > 1 && ((p[order[0]] - p[order[1]]) as f64).abs() < TIE;
    (order[0], tie)
}

/// Moves the root's decision threshold to the median window, so both
/// leaves run (random root weights send nearly every window to one).
fn center_root(weights: &mut ModelWeights, normalized: &[Window]) {
    if !weights.model.architecture.is_two_stage() {
        return;
    }
    let reference = ReferenceBackend::new(Arc::new(weights.clone()));
    let outputs = common::run(&reference, normalized);
    let mut logits: Vec<f32> = (0..outputs.len())
        .map(|i| outputs.window(i).root_logits[0])
        .collect();
    logits.sort_by(f32::total_cmp);
    let mid = logits.len() / 2;
    let cut = (logits[mid - 1] + logits[mid]) / 2.0;
    weights.tensor_mut("root.fc3.bias").unwrap().data[0] -= cut;
}

fn normalized(weights: &ModelWeights, windows: &[Window]) -> Vec<Window> {
    windows
        .iter()
        .map(|w| {
            let mut w = w.clone();
            weights.metadata.normalization.apply(&mut w);
            w
        })
        .collect()
}

/// Windows in recorded units: accelerations of a few m/s², rates of a few
/// rad/s, around an offset per axis, all values different.
fn recorded_windows(n: usize, seed: u64) -> Vec<Window> {
    let offsets = [0.3, -9.8, 1.2, 0.01, -0.02, 0.05];
    let scales = [4.0, 6.0, 3.0, 0.8, 1.5, 0.6];
    common::random_windows(n, seed)
        .into_iter()
        .map(|w| {
            let values = w
                .values()
                .chunks_exact(AXES)
                .flat_map(|row| (0..AXES).map(move |a| offsets[a] + scales[a] * (row[a] - 0.5)))
                .collect();
            Window::from_values(values).unwrap()
        })
        .collect()
}

/// A normalization for each case, each kind covered.
fn normalization_for(architecture: Architecture, windows: &[Window]) -> Normalization {
    match architecture {
        Architecture::RlCnn | Architecture::Lstm => {
            Normalization::fit_min_max(windows.iter().map(|w| w.values()))
        }
        Architecture::BnDcnn | Architecture::BiGru => Normalization::WindowMinMax,
        _ => Normalization::fit_standard(windows.iter().map(|w| w.values())),
    }
}

struct Case {
    architecture: Architecture,
    flatten: FlattenOrder,
    stored_as: StorageDtype,
    normalization_in_graph: bool,
    fold_batch_norm: bool,
}

impl Case {
    fn export_options(&self) -> ExportOptions {
        ExportOptions {
            flatten: self.flatten,
            normalization_in_graph: self.normalization_in_graph,
            fold_batch_norm: self.fold_batch_norm,
        }
    }
}

/// The cases: every architecture, with each flatten order, f16 files, the
/// normalization in the metadata and folded batch norms covered somewhere.
fn cases() -> Vec<Case> {
    use Architecture::*;
    let case = |architecture, flatten, stored_as, normalization_in_graph, fold_batch_norm| Case {
        architecture,
        flatten,
        stored_as,
        normalization_in_graph,
        fold_batch_norm,
    };
    vec![
        case(RlCnn, FlattenOrder::Chw, StorageDtype::F32, true, false),
        case(RlCnn, FlattenOrder::Hwc, StorageDtype::F16, false, false),
        case(RlCnn, FlattenOrder::Chw, StorageDtype::F32, true, true),
        case(Dcnn, FlattenOrder::Hwc, StorageDtype::F32, true, false),
        case(BnDcnn, FlattenOrder::Chw, StorageDtype::F16, true, false),
        case(Lstm, FlattenOrder::Chw, StorageDtype::F32, true, false),
        case(BiLstm, FlattenOrder::Chw, StorageDtype::F16, false, false),
        case(Gru, FlattenOrder::Chw, StorageDtype::F16, true, false),
        case(BiGru, FlattenOrder::Chw, StorageDtype::F32, true, false),
    ]
}

/// Random weights of `case`, saved in its dtype and loaded back, so an f16
/// case holds f16-rounded values as a user's f16 file would.
fn case_weights(case: &Case, seed: u64, windows: &[Window], dir: &Path) -> ModelWeights {
    let mut w = common::random_weights(case.architecture, seed);
    w.metadata.normalization = normalization_for(case.architecture, windows);
    let norm = normalized(&w, windows);
    center_root(&mut w, &norm);
    let path = dir.join(format!("{}.safetensors", case.architecture.as_str()));
    w.save(&path, case.stored_as).unwrap();
    ModelWeights::load(&path).unwrap()
}

#[test]
fn every_architecture_matches_onnx_runtime_on_random_windows() {
    let dir = tempfile::tempdir().unwrap();
    for (k, case) in cases().iter().enumerate() {
        let seed = 100 + k as u64;
        // Two batch sizes through the backends: all windows at once, and
        // the GPU in batches of 5.
        let windows = recorded_windows(12, seed);
        let weights = case_weights(case, seed, &windows, dir.path());
        let model_dir = dir.path().join(format!("onnx-{k}"));
        export_onnx(&weights, &model_dir, case.export_options()).unwrap();
        let norm = normalized(&weights, &windows);
        let ort_input = if case.normalization_in_graph {
            &windows
        } else {
            &norm
        };
        let ort = run_ort(&model_dir, ort_input, dir.path());
        let weights = Arc::new(weights);
        let label = |b: &str| {
            format!(
                "{b} ({:?} flatten, {} file, normalization in the {}{})",
                case.flatten,
                case.stored_as.as_str(),
                if case.normalization_in_graph {
                    "graph"
                } else {
                    "metadata"
                },
                if case.fold_batch_norm {
                    ", batch norms folded"
                } else {
                    ""
                }
            )
        };
        let reference = common::run(&ReferenceBackend::new(weights.clone()), &norm);
        let compared = compare(&label("reference"), case.architecture, &reference, &ort);
        assert!(
            compared >= windows.len() / 2,
            "too many near-ties: {compared} regions compared"
        );
        let cpu = common::run(&CpuBackend::new(weights.clone()).unwrap(), &norm);
        compare(&label("cpu"), case.architecture, &cpu, &ort);
        let gpu = common::run(&GpuBackend::new(common::gpu(), &weights, 5).unwrap(), &norm);
        compare(&label("gpu"), case.architecture, &gpu, &ort);
        if case.architecture.is_two_stage() {
            let ups = common::leaves_ran(&reference)
                .iter()
                .filter(|leaf| leaf.unwrap() == 0)
                .count();
            assert!(
                ups > 0 && ups < windows.len(),
                "both leaves ran: {ups} upper"
            );
        }
    }
}

#[test]
fn shipped_model_matches_onnx_runtime_on_the_case1_zero_shot_windows() {
    use rlcnn::research::synth::{self, SynthParams};
    let dir = tempfile::tempdir().unwrap();
    let weights = ModelWeights::load("weights/rlcnn-case1.f16.safetensors").unwrap();
    let params = SynthParams::default();
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let split = synth::split_case(&params, &set.examples, 0);
    let windows: Vec<Window> = split
        .test
        .iter()
        .map(|&i| set.examples[i].window.clone())
        .collect();
    assert_eq!(windows.len(), 944);
    let model_dir = dir.path().join("onnx");
    // The graphs normalize: ONNX Runtime gets the windows as recorded.
    export_onnx(&weights, &model_dir, ExportOptions::default()).unwrap();
    let ort = run_ort(&model_dir, &windows, dir.path());
    let norm = normalized(&weights, &windows);
    let weights = Arc::new(weights);
    let cpu = common::run(&CpuBackend::new(weights.clone()).unwrap(), &norm);
    let compared = compare("cpu, case-1 zero-shot", Architecture::RlCnn, &cpu, &ort);
    assert!(compared > 900, "{compared} of 944 regions compared");
    // The slower backends on a part, the GPU in batches of 16.
    let some = 48;
    let ort_some: Vec<(String, OrtStage)> = ort
        .into_iter()
        .map(|(s, o)| {
            let n = some * o.width;
            (
                s,
                OrtStage {
                    logits: o.logits[..n].to_vec(),
                    probabilities: o.probabilities[..n].to_vec(),
                    width: o.width,
                },
            )
        })
        .collect();
    let reference = common::run(&ReferenceBackend::new(weights.clone()), &norm[..some]);
    compare(
        "reference, case-1 zero-shot",
        Architecture::RlCnn,
        &reference,
        &ort_some,
    );
    let gpu = common::run(
        &GpuBackend::new(common::gpu(), &weights, 16).unwrap(),
        &norm[..some],
    );
    compare(
        "gpu, case-1 zero-shot",
        Architecture::RlCnn,
        &gpu,
        &ort_some,
    );
}

/// Every tensor's f32 bit pattern, by name.
fn bits(w: &ModelWeights) -> Vec<(String, Vec<usize>, Vec<u32>)> {
    w.tensors()
        .map(|(n, t)| {
            (
                n.clone(),
                t.shape.clone(),
                t.data.iter().map(|v| v.to_bits()).collect(),
            )
        })
        .collect()
}

#[test]
fn every_export_imports_back_with_identical_tensors() {
    let dir = tempfile::tempdir().unwrap();
    for (k, case) in cases().iter().enumerate() {
        let windows = recorded_windows(4, 200 + k as u64);
        let weights = case_weights(case, 200 + k as u64, &windows, dir.path());
        let model_dir = dir.path().join(format!("onnx-{k}"));
        export_onnx(&weights, &model_dir, case.export_options()).unwrap();
        // The folder, and for single-stage models the one file, with no
        // options: the architecture from the graph, the rest from its metadata.
        let mut sources = vec![model_dir.clone()];
        if !case.architecture.is_two_stage() {
            sources.push(model_dir.join("root.onnx"));
        }
        for source in sources {
            let back = import(&source, &ImportOptions::default()).unwrap();
            assert!(
                back.assumptions.is_empty(),
                "{}: an rlcnn export records everything, yet import assumed {:?}",
                source.display(),
                back.assumptions
            );
            let back = back.weights;
            assert_eq!(back.model.architecture, case.architecture);
            if case.fold_batch_norm {
                // Folded: the same network with other tensors (rescaled
                // convolutions, identity batch norms).
                let norm = normalized(&weights, &windows);
                let want = common::run(&ReferenceBackend::new(Arc::new(weights.clone())), &norm);
                let got = common::run(&ReferenceBackend::new(Arc::new(back.clone())), &norm);
                assert_eq!(got.len(), want.len());
                for i in 0..got.len() {
                    let (g, w) = (got.window(i).root_logits, want.window(i).root_logits);
                    assert!(
                        g.iter().zip(w).all(|(a, b)| close(*a, *b)),
                        "{g:?} vs {w:?}"
                    );
                }
                assert!(bits(&back) != bits(&weights), "folding changed the tensors");
                continue;
            }
            assert!(
                bits(&back) == bits(&weights),
                "{}: tensors differ",
                source.display()
            );
            let (a, b) = (&back.metadata, &weights.metadata);
            assert_eq!(a.normalization, b.normalization);
            assert_eq!(a.bn_eps, b.bn_eps);
            assert_eq!(a.provenance.untrained, b.provenance.untrained);
            assert_eq!(a.sample_rate_hz, b.sample_rate_hz);
            assert_eq!(a.pre_trigger_samples, b.pre_trigger_samples);
        }
    }
}

//! Port layouts other than the paper's through `export_onnx` and `import`:
//! a 3-group [4, 2, 3] RL-CNN and a 2 × 3 BN-DCNN exported to ONNX, run in
//! ONNX Runtime (the cached environment of tools/python-env.sh, as in
//! tests/onnx_interop.rs) and compared with the reference backend (every
//! stage on every window) and with the reference, CPU and GPU backends (the
//! whole model's routing and answers); imported back with the layout and the tensors
//! kept; PyTorch `state_dict` files of other shapes imported with the
//! layout their heads give or the one the user names.

mod common;
mod import_helpers;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};

use prost::Message;
use rlcnn::backend::cpu::CpuBackend;
use rlcnn::backend::gpu::GpuBackend;
use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::core::layout::Layout;
use rlcnn::core::localization::argmax;
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::{InitOptions, ModelWeights, Normalization, Tensor};
use rlcnn::core::window::Window;
use rlcnn::interop::onnx::proto::ModelProto;
use rlcnn::interop::{export_onnx, import, ExportOptions, ImportOptions};
use rlcnn::pipeline::input::write_npy_windows;

use common::cli::{rlcnn, s, stderr};
use import_helpers::{none, write};

const ABS: f64 = 1e-5;
const REL: f64 = 1e-4;
/// Two probabilities this close are a near-tie: the choice may differ.
const TIE: f64 = 1e-5;

/// The Python of the cached environment with onnxruntime and numpy.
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
             into a cached environment (tools/python-env.sh):\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        PathBuf::from(
            stdout
                .lines()
                .last()
                .expect("the script prints the python")
                .trim(),
        )
    })
}

/// One graph's ONNX Runtime outputs, `[window][outputs]` flat.
struct OrtStage {
    logits: Vec<f32>,
    probabilities: Vec<f32>,
    width: usize,
}

impl OrtStage {
    fn row<'a>(&self, v: &'a [f32], i: usize) -> &'a [f32] {
        &v[i * self.width..(i + 1) * self.width]
    }
}

/// Every graph of `model_dir` run in ONNX Runtime on `windows`, by stage.
fn run_ort(model_dir: &Path, windows: &[Window], work: &Path) -> BTreeMap<String, OrtStage> {
    let x = work.join("windows.npy");
    write_npy_windows(&x, windows).unwrap();
    let out = work.join("ort");
    let _ = std::fs::remove_dir_all(&out);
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
        "tools/onnx_run.py on {}",
        model_dir.display()
    );
    let read = |p: PathBuf| {
        let bytes = std::fs::read(&p).unwrap();
        let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
        let width = npy.shape()[1] as usize;
        (npy.into_vec::<f32>().unwrap(), width)
    };
    let mut stages = BTreeMap::new();
    for entry in std::fs::read_dir(model_dir).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().into_owned();
        let Some(stage) = name.strip_suffix(".onnx") else {
            continue;
        };
        let (logits, width) = read(out.join(format!("{stage}.logits.npy")));
        let (probabilities, _) = read(out.join(format!("{stage}.probabilities.npy")));
        stages.insert(
            stage.to_string(),
            OrtStage {
                logits,
                probabilities,
                width,
            },
        );
    }
    stages
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (k, (g, w)) in got.iter().zip(want).enumerate() {
        let (g, w) = (*g as f64, *w as f64);
        assert!(
            (g - w).abs() <= ABS + REL * w.abs(),
            "{what}[{k}]: rlcnn {g}, ONNX Runtime {w}"
        );
    }
}

/// The best index and whether the runner-up is within [`TIE`].
fn best(p: &[f32]) -> (usize, bool) {
    let i = argmax(p);
    let tie = p
        .iter()
        .enumerate()
        .any(|(j, v)| j != i && ((p[i] - v) as f64).abs() < TIE);
    (i, tie)
}

/// A layout of `shape` with names of its own (not `R1` …, not `U`/`L`),
/// one point per region.
fn named_layout(name: &str, groups: &[&str], shape: &[usize]) -> Layout {
    let mut layout = Layout::from_shape(shape);
    layout.name = name.into();
    for (g, group) in layout.groups.iter_mut().enumerate() {
        group.name = groups[g].into();
        for (k, region) in group.regions.iter_mut().enumerate() {
            region.name = format!("{}{}", groups[g], k + 1);
            region.points = vec![rlcnn::core::layout::PointSpec {
                name: format!("{}{}.p", groups[g], k + 1),
                x_mm: g as f64 * 3.0,
                y_mm: k as f64 * 2.0 - 1.5,
            }];
        }
    }
    layout.validate().unwrap();
    layout
}

fn random_for(architecture: Architecture, layout: &Layout, seed: u64) -> ModelWeights {
    ModelWeights::random_for_layout(
        architecture,
        layout,
        InitOptions {
            seed,
            randomize_statistics: true,
        },
    )
    .unwrap()
}

/// Windows in recorded units (the graphs normalize them; the reference
/// gets them normalized as the metadata says).
fn windows_and_normalized(w: &ModelWeights, n: usize, seed: u64) -> (Vec<Window>, Vec<Window>) {
    let windows = common::random_windows(n, seed);
    let normalized = windows
        .iter()
        .map(|x| {
            let mut x = x.clone();
            w.metadata.normalization.apply(&mut x);
            x
        })
        .collect();
    (windows, normalized)
}

/// One leaf of an RL-CNN as a BN-DCNN over its group's regions (the same
/// layers under `root.`), so the reference runs it on every window.
fn leaf_as_single_stage(w: &ModelWeights, leaf: &str, regions: usize) -> ModelWeights {
    let tensors: BTreeMap<String, Tensor> = w
        .tensors()
        .filter_map(|(n, t)| {
            n.strip_prefix(&format!("{leaf}."))
                .map(|rest| (format!("root.{rest}"), t.clone()))
        })
        .collect();
    let metadata = w
        .metadata
        .clone()
        .with_layout(Layout::from_shape(&[regions]));
    let mut metadata = metadata;
    metadata.architecture = Architecture::BnDcnn;
    ModelWeights::from_tensors(metadata, tensors).unwrap()
}

/// Every tensor's bits, by name.
fn bits(w: &ModelWeights) -> Vec<(String, Vec<u32>)> {
    w.tensors()
        .map(|(n, t)| (n.clone(), t.data.iter().map(|v| v.to_bits()).collect()))
        .collect()
}

fn onnx_metadata(path: &Path) -> BTreeMap<String, String> {
    let m = ModelProto::decode(&std::fs::read(path).unwrap()[..]).unwrap();
    m.metadata_props
        .into_iter()
        .map(|e| (e.key, e.value))
        .collect()
}

#[test]
fn three_group_rlcnn_matches_onnx_runtime_and_imports_back_with_its_layout() {
    let dir = tempfile::tempdir().unwrap();
    let layout = named_layout("three-face", &["T", "M", "B"], &[4, 2, 3]);
    let mut w = random_for(Architecture::RlCnn, &layout, 31);
    let fitted = common::random_windows(24, 32);
    w.metadata.normalization = Normalization::fit_min_max(fitted.iter().map(|x| x.values()));
    let (windows, norm) = windows_and_normalized(&w, 24, 32);
    let model_dir = dir.path().join("onnx");
    let options = ExportOptions::default();
    export_onnx(&w, &model_dir, options).unwrap();
    // Center each group's root logit on its median so every leaf runs.
    let ort = run_ort(&model_dir, &windows, dir.path());
    let root = &ort["root"];
    for g in 0..3 {
        let mut column: Vec<f32> = (0..windows.len())
            .map(|i| root.row(&root.logits, i)[g])
            .collect();
        column.sort_by(f32::total_cmp);
        w.tensor_mut("root.fc3.bias").unwrap().data[g] -= column[column.len() / 2];
    }
    export_onnx(&w, &model_dir, options).unwrap();
    let mut files: Vec<String> = std::fs::read_dir(&model_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert_eq!(
        files,
        ["leaf1.onnx", "leaf2.onnx", "leaf3.onnx", "root.onnx"]
    );
    // The outputs are named from the layout.
    let meta = |f: &str| onnx_metadata(&model_dir.join(f));
    assert_eq!(meta("root.onnx")["rlcnn_outputs"], "T,M,B");
    assert_eq!(meta("leaf2.onnx")["rlcnn_outputs"], "M1,M2");
    assert_eq!(meta("leaf3.onnx")["rlcnn_stage"], "leaf3");
    assert_eq!(
        Layout::from_json(&meta("leaf1.onnx")["layout"]).unwrap(),
        layout
    );

    let ort = run_ort(&model_dir, &windows, dir.path());
    // Every leaf on every window against the reference.
    for (g, regions) in [4usize, 2, 3].into_iter().enumerate() {
        let leaf = format!("leaf{}", g + 1);
        let single = leaf_as_single_stage(&w, &leaf, regions);
        let got = common::run(&ReferenceBackend::new(Arc::new(single)), &norm);
        let o = &ort[&leaf];
        assert_eq!(o.width, regions);
        for i in 0..windows.len() {
            let out = got.window(i);
            assert_close(
                &format!("{leaf} window {i} probabilities"),
                out.root_probabilities,
                o.row(&o.probabilities, i),
            );
            assert_close(
                &format!("{leaf} window {i} logits"),
                out.root_logits,
                o.row(&o.logits, i),
            );
        }
    }
    // The whole model on every backend: the root's softmax over 3 groups,
    // the leaf its argmax picks, the region it gives.
    let shared = Arc::new(w.clone());
    let runs = [
        (
            "reference",
            common::run(&ReferenceBackend::new(shared.clone()), &norm),
        ),
        (
            "cpu",
            common::run(&CpuBackend::new(shared.clone()).unwrap(), &norm),
        ),
        (
            "gpu",
            common::run(&GpuBackend::new(common::gpu(), &shared, 5).unwrap(), &norm),
        ),
    ];
    for (backend, outputs) in &runs {
        whole_model_matches(backend, outputs, &ort, &layout, windows.len());
    }

    // Back in: the folder, no options; the layout and tensors kept.
    let back = import(&model_dir, &ImportOptions::default()).unwrap();
    assert!(back.assumptions.is_empty(), "{:?}", back.assumptions);
    assert_eq!(back.weights.metadata.layout, layout);
    assert_eq!(back.weights.metadata.classes, layout.region_names());
    assert_eq!(back.weights.model.region_shape(), [4, 2, 3]);
    assert!(bits(&back.weights) == bits(&w), "tensors differ");
    // Saved and loaded, the layout stays.
    let file = dir.path().join("back.safetensors");
    back.weights
        .save(&file, rlcnn::core::weights::StorageDtype::F32)
        .unwrap();
    assert_eq!(ModelWeights::load(&file).unwrap().metadata.layout, layout);
    // A leaf missing from the folder: refused by name.
    std::fs::remove_file(model_dir.join("leaf2.onnx")).unwrap();
    let err = import(&model_dir, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("leaf3.onnx") && err.contains("leaf2.onnx"),
        "{err}"
    );
}

/// One backend's outputs of a layout's whole model against ONNX Runtime's
/// stages, routed as ONNX Runtime's root says; every leaf must run.
fn whole_model_matches(
    backend: &str,
    outputs: &rlcnn::backend::BatchOutputs,
    ort: &BTreeMap<String, OrtStage>,
    layout: &Layout,
    windows: usize,
) {
    let mut ran = vec![0usize; layout.group_count()];
    let mut compared = 0;
    for i in 0..windows {
        let out = outputs.window(i);
        let what = |w: &str| format!("{backend}: {w} window {i}");
        let (root_p, root_z) = (
            root_row(ort, "probabilities", i),
            root_row(ort, "logits", i),
        );
        assert_close(&what("root"), out.root_probabilities, &root_p);
        assert_close(&what("root logits"), out.root_logits, &root_z);
        let (group, group_tie) = best(&root_p);
        let leaf = &ort[&format!("leaf{}", group + 1)];
        let leaf_p = leaf.row(&leaf.probabilities, i);
        let (in_group, leaf_tie) = best(leaf_p);
        if group_tie || leaf_tie {
            continue;
        }
        compared += 1;
        assert_eq!(out.leaf_ran, Some(group), "{}", what("the leaf that ran"));
        ran[group] += 1;
        let regions = leaf.width;
        assert_close(&what("leaf"), &out.leaf_probabilities[..regions], leaf_p);
        // Beyond the group's regions the batch holds zeros.
        assert!(out.leaf_probabilities[regions..].iter().all(|&v| v == 0.0));
        let region = layout.region_offset(group) + in_group;
        let l = out.localization(&layout.shape());
        assert_eq!(
            (l.group, l.region.index()),
            (group, region),
            "{}: region {}",
            what("localization"),
            layout.region_names()[region]
        );
    }
    assert!(compared >= windows / 2, "{backend}: {compared} compared");
    assert!(
        ran.iter().all(|&n| n > 0),
        "{backend}: every leaf ran: {ran:?}"
    );
}

fn root_row(ort: &BTreeMap<String, OrtStage>, what: &str, i: usize) -> Vec<f32> {
    let root = &ort["root"];
    let v = if what == "logits" {
        &root.logits
    } else {
        &root.probabilities
    };
    root.row(v, i).to_vec()
}

#[test]
fn two_by_three_bn_dcnn_matches_onnx_runtime_and_imports_back_with_its_layout() {
    let dir = tempfile::tempdir().unwrap();
    let layout = named_layout("two-by-three", &["U", "L"], &[3, 3]);
    let mut w = random_for(Architecture::BnDcnn, &layout, 41);
    w.metadata.normalization = Normalization::WindowMinMax;
    let (windows, norm) = windows_and_normalized(&w, 16, 42);
    let model_dir = dir.path().join("onnx");
    export_onnx(&w, &model_dir, ExportOptions::default()).unwrap();
    assert!(!model_dir.join("upper.onnx").exists());
    let meta = onnx_metadata(&model_dir.join("root.onnx"));
    assert_eq!(meta["rlcnn_outputs"], "U1,U2,U3,L1,L2,L3");
    let ort = run_ort(&model_dir, &windows, dir.path());
    let o = &ort["root"];
    assert_eq!(o.width, 6);
    let shared = Arc::new(w.clone());
    let runs = [
        (
            "reference",
            common::run(&ReferenceBackend::new(shared.clone()), &norm),
        ),
        (
            "cpu",
            common::run(&CpuBackend::new(shared.clone()).unwrap(), &norm),
        ),
        (
            "gpu",
            common::run(&GpuBackend::new(common::gpu(), &shared, 5).unwrap(), &norm),
        ),
    ];
    for (backend, outputs) in &runs {
        for i in 0..windows.len() {
            let out = outputs.window(i);
            let p = o.row(&o.probabilities, i);
            assert_close(&format!("{backend} window {i}"), out.root_probabilities, p);
            assert_close(
                &format!("{backend} window {i} logits"),
                out.root_logits,
                o.row(&o.logits, i),
            );
            let (region, tie) = best(p);
            let l = out.localization(&layout.shape());
            if !tie {
                assert_eq!(l.region.index(), region, "{backend} window {i}");
                assert_eq!(l.group, region / 3, "{backend} window {i}");
            }
        }
    }
    for source in [model_dir.clone(), model_dir.join("root.onnx")] {
        let back = import(&source, &ImportOptions::default()).unwrap();
        assert!(back.assumptions.is_empty(), "{:?}", back.assumptions);
        assert_eq!(back.weights.metadata.layout, layout, "{}", source.display());
        assert!(bits(&back.weights) == bits(&w));
    }
    // A layout given on import wins, if the tensors fit it: 6 regions in
    // one group fits, 2 × 4 does not (the message names the head).
    let one_group = named_layout("one-row", &["A"], &[6]);
    let given = |layout: &Layout| ImportOptions {
        layout: Some(layout.clone()),
        ..Default::default()
    };
    let back = import(&model_dir, &given(&one_group)).unwrap();
    assert_eq!(back.weights.metadata.layout, one_group);
    let err = import(&model_dir, &given(&Layout::paper()))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("8 regions") && err.contains("`root.fc2.weight` has 6 outputs"),
        "{err}"
    );
}

#[test]
fn paper_exports_write_no_layout_of_their_own() {
    let dir = tempfile::tempdir().unwrap();
    for architecture in [Architecture::RlCnn, Architecture::BnDcnn] {
        let w = common::random_weights(architecture, 7);
        let out = dir.path().join(architecture.as_str());
        export_onnx(&w, &out, ExportOptions::default()).unwrap();
        for stage in w.model.stages() {
            let meta = onnx_metadata(&out.join(format!("{}.onnx", stage.name)));
            assert!(!meta.contains_key("layout") && !meta.contains_key("rlcnn_outputs"));
        }
        let back = import(&out, &ImportOptions::default()).unwrap();
        assert_eq!(back.weights.metadata.layout, Layout::paper());
        assert!(!back.weights.metadata.to_map().contains_key("layout"));
    }
}

/// `w`'s tensors, the stage prefixes renamed by `stage`.
fn tensors_with_stages(
    w: &ModelWeights,
    stage: impl Fn(&str) -> String,
) -> BTreeMap<String, Tensor> {
    w.tensors()
        .map(|(n, t)| {
            let (s, rest) = n.split_once('.').unwrap();
            (format!("{}.{rest}", stage(s)), t.clone())
        })
        .collect()
}

#[test]
fn state_dicts_of_other_shapes_import_with_the_layout_their_heads_give() {
    let dir = tempfile::tempdir().unwrap();
    // Three groups under leaf1 … leaf3; no layout given: from the heads.
    let w = random_for(Architecture::RlCnn, &Layout::from_shape(&[4, 2, 3]), 51);
    let path = dir.path().join("three.safetensors");
    write(&path, &tensors_with_stages(&w, str::to_string));
    let back = import(&path, &none()).unwrap();
    assert_eq!(back.weights.metadata.layout, Layout::from_shape(&[4, 2, 3]));
    assert!(bits(&back.weights) == bits(&w));
    assert!(
        back.assumptions
            .iter()
            .any(|a| a.starts_with("layout: 3 group(s)")),
        "{:?}",
        back.assumptions
    );
    // Two groups of 3 as upper/lower, and as leaf1/leaf2 (read as upper, lower).
    let w = random_for(Architecture::RlCnn, &Layout::from_shape(&[3, 3]), 52);
    for (name, numbered) in [("paper-names", false), ("numbered", true)] {
        let path = dir.path().join(format!("{name}.safetensors"));
        let tensors = tensors_with_stages(&w, |s| match (s, numbered) {
            ("upper", true) => "leaf1".into(),
            ("lower", true) => "leaf2".into(),
            (s, _) => s.into(),
        });
        write(&path, &tensors);
        let back = import(&path, &none()).unwrap();
        assert_eq!(back.weights.model.region_shape(), [3, 3], "{name}");
        assert_eq!(back.weights.metadata.layout.group_names(), ["U", "L"]);
        assert!(bits(&back.weights) == bits(&w), "{name}");
    }
    // A layout named by the user: kept; one that does not fit: refused,
    // naming the leaf's head.
    let layout = named_layout("lab", &["top", "bottom"], &[3, 3]);
    let given = |layout: Layout| ImportOptions {
        layout: Some(layout),
        ..none()
    };
    let path = dir.path().join("paper-names.safetensors");
    let back = import(&path, &given(layout.clone())).unwrap();
    assert_eq!(back.weights.metadata.layout, layout);
    assert!(back.assumptions.iter().all(|a| !a.starts_with("layout")));
    let err = import(&path, &given(named_layout("x", &["a", "b"], &[3, 4])))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("group b 4 regions") && err.contains("`lower.fc2.weight` has 3 outputs"),
        "{err}"
    );
    let err = import(&path, &given(Layout::from_shape(&[2, 2, 2])))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("3 groups") && err.contains("2 leaves"),
        "{err}"
    );
    // A module's own names (an nn.Sequential per stage) map by structure
    // for three leaves too.
    let w = random_for(Architecture::RlCnn, &Layout::from_shape(&[2, 2, 2]), 53);
    let renamed = import_helpers::renamed(&w, |stage, layer| {
        let index = ["conv1", "bn1", "conv2", "bn2", "fc1", "fc2", "fc3"]
            .iter()
            .position(|l| *l == layer)
            .unwrap();
        format!("{stage}.net.{index}")
    });
    let path = dir.path().join("sequential.safetensors");
    write(&path, &renamed);
    let back = import(&path, &none()).unwrap();
    assert_eq!(back.weights.model.region_shape(), [2, 2, 2]);
    assert!(bits(&back.weights) == bits(&w));
}

#[test]
fn cli_import_takes_a_layout_file_and_export_names_the_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let layout = named_layout("lab-port", &["U", "L"], &[3, 3]);
    let layout_file = dir.path().join("layout.toml");
    std::fs::write(&layout_file, layout.to_toml_string()).unwrap();
    let w = random_for(Architecture::RlCnn, &Layout::from_shape(&[3, 3]), 61);
    let sd = dir.path().join("sd.safetensors");
    write(&sd, &tensors_with_stages(&w, str::to_string));
    let out = dir.path().join("w.safetensors");
    let o = rlcnn(&[
        "import",
        s(&sd),
        "--out",
        s(&out),
        "--normalization",
        "none",
        "--layout",
        s(&layout_file),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("layout `lab-port`"), "{}", stderr(&o));
    let back = ModelWeights::load(&out).unwrap();
    assert_eq!(back.metadata.layout, layout);
    assert_eq!(back.model.region_shape(), [3, 3]);
    let onnx = dir.path().join("onnx");
    let o = rlcnn(&["export-onnx", "--weights", s(&out), "--out", s(&onnx)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let said = stderr(&o);
    assert!(
        said.contains("upper.onnx (probabilities of U1, U2, U3)")
            && said.contains("root.onnx (probabilities of U: the first group"),
        "{said}"
    );
    // A layout file that is not one: named, with its line.
    std::fs::write(&layout_file, "name = \"x\"\n[[groups]]\nnme = \"U\"\n").unwrap();
    let o = rlcnn(&[
        "import",
        s(&sd),
        "--out",
        s(&dir.path().join("bad.safetensors")),
        "--normalization",
        "none",
        "--layout",
        s(&layout_file),
    ]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("layout.toml") && said.contains("line 3"),
        "{said}"
    );
    assert!(!dir.path().join("bad.safetensors").exists());
}

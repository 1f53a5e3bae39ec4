//! `rlcnn import` against models written the way PyTorch users write them,
//! and against hostile files: layers placed by what the file proves (never
//! by sorting names), ONNX external data read safely, messages in PyTorch
//! terms and bounded in length.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use common::cli::{rlcnn, s, stderr};
use rlcnn::backend::reference::ReferenceBackend;
use rlcnn::backend::Backend;
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::{ModelWeights, Normalization, Tensor};
use rlcnn::interop::onnx::proto::{
    AttributeProto, GraphProto, ModelProto, NodeProto, StringStringEntryProto, TensorProto,
};
use rlcnn::interop::{import, ImportOptions};
use safetensors::tensor::{Dtype, TensorView};

/// One node of a test graph: its op, its weights' shapes, its attributes.
type Op = (&'static str, Vec<Vec<usize>>, Vec<AttributeProto>);
/// A hostile variant: its name, the external-data entries changed, what the error says.
type Variant<'a> = (&'a str, Vec<(&'a str, String)>, &'a str);

/// Writes `tensors` as `save_file` does, each in `dtype` (F32, F64, BF16, I32).
fn write_as(path: &Path, tensors: &BTreeMap<String, Tensor>, dtype: Dtype) {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t)| {
            let b: Vec<u8> = match dtype {
                Dtype::F32 => bytemuck::cast_slice(&t.data).to_vec(),
                Dtype::F64 => t
                    .data
                    .iter()
                    .flat_map(|v| (*v as f64).to_le_bytes())
                    .collect(),
                Dtype::BF16 => t
                    .data
                    .iter()
                    .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
                    .collect(),
                Dtype::I32 => t
                    .data
                    .iter()
                    .flat_map(|v| (*v as i32).to_le_bytes())
                    .collect(),
                other => panic!("{other:?}"),
            };
            (n.clone(), t.shape.clone(), b)
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| (n.clone(), TensorView::new(dtype, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

fn write(path: &Path, tensors: &BTreeMap<String, Tensor>) {
    write_as(path, tensors, Dtype::F32)
}

fn none() -> ImportOptions {
    ImportOptions {
        normalization: Some(Normalization::None),
        ..Default::default()
    }
}

/// `w`'s tensors with each `stage.layer` renamed by `rename(stage, layer)`.
fn renamed(w: &ModelWeights, rename: impl Fn(&str, &str) -> String) -> BTreeMap<String, Tensor> {
    w.tensors()
        .map(|(n, t)| {
            let mut parts = n.splitn(3, '.');
            let (stage, layer, leaf) = (
                parts.next().unwrap(),
                parts.next().unwrap(),
                parts.next().unwrap(),
            );
            (format!("{}.{leaf}", rename(stage, layer)), t.clone())
        })
        .collect()
}

fn same_tensors(a: &ModelWeights, b: &ModelWeights) -> bool {
    a.tensors().eq(b.tensors())
}

/// The file's layers under the names a user's own module gives them: the
/// paper's order conv → bn → relu → pool, `bn_pre` after the first conv.
fn users_names(conv: [&str; 2], bn: [&str; 2]) -> impl Fn(&str, &str) -> String {
    let (conv, bn) = (conv.map(String::from), bn.map(String::from));
    move |stage, layer| {
        let module = match layer {
            "conv1" => conv[0].clone(),
            "conv2" => conv[1].clone(),
            "bn1" => bn[0].clone(),
            "bn2" => bn[1].clone(),
            "fc1" => "dense_in".into(),
            "fc2" => "dense_mid".into(),
            "fc3" => "dense_out".into(),
            other => panic!("{other}"),
        };
        format!("{stage}.{module}")
    }
}

fn import_cli(model: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "import",
        s(model),
        "--out",
        s(out),
        "--normalization",
        "none",
    ];
    args.extend_from_slice(extra);
    rlcnn(&args)
}

/// A message short enough to read: a few lines, whatever the input.
fn assert_bounded(text: &str) {
    assert!(
        text.lines().count() <= 16 && text.len() <= 4000,
        "{} lines, {} bytes:\n{text}",
        text.lines().count(),
        text.len()
    );
}

#[test]
fn case10_batch_norms_named_against_their_order_are_refused_with_both_readings() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 101);
    // bn_pre follows conv_a, bn_post conv_b; by name bn_post sorts first.
    let path = dir.path().join("ab.safetensors");
    write(
        &path,
        &renamed(&w, users_names(["conv_a", "conv_b"], ["bn_pre", "bn_post"])),
    );
    let out = dir.path().join("ab.rlcnn.safetensors");
    let o = import_cli(&path, &out, &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(!out.exists());
    assert!(
        said.contains("(a) root.conv_a → root.bn_post, root.conv_b → root.bn_pre")
            && said.contains("(b) root.conv_a → root.bn_pre, root.conv_b → root.bn_post")
            && said.contains("--layer bn_pre=bn1 --layer bn_post=bn2"),
        "{said}"
    );
    assert_bounded(&said);
    // Told which: the same network as PyTorch's.
    let o = import_cli(
        &path,
        &out,
        &["--layer", "bn_pre=bn1", "--layer", "bn_post=bn2"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(same_tensors(&ModelWeights::load(&out).unwrap(), &w));
    // Pinned in one stage only: the other stages still leave two readings.
    let o = import_cli(&path, &out, &["--layer", "root.bn_pre=bn1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("stage `upper`"), "{}", stderr(&o));
    // A pin that does not fit is refused, naming it.
    let o = import_cli(&path, &out, &["--layer", "bn_pre=conv1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("is a batch norm, not a convolution"),
        "{}",
        stderr(&o)
    );
    let o = import_cli(&path, &out, &["--layer", "root.nothing=bn1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no module `root.nothing`"),
        "{}",
        stderr(&o)
    );
    assert_bounded(&stderr(&o));
    let o = import_cli(&path, &out, &["--layer", "bn_pre=bn9"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "a malformed option is a usage error"
    );
}

#[test]
fn case10_what_the_file_proves_places_the_layers_whatever_their_names_sort_to() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 102);
    // conv_post sorts before conv_pre: the input channels say conv_pre is
    // first; bn_pre pairs with conv_pre by the part of the names that differs.
    let cases: Vec<(&str, BTreeMap<String, Tensor>, &str)> = vec![
        (
            "pre-post",
            renamed(
                &w,
                users_names(["conv_pre", "conv_post"], ["bn_pre", "bn_post"]),
            ),
            "the part of their names that differs",
        ),
        // Blocks: each batch norm shares its module with one convolution.
        (
            "blocks",
            renamed(
                &w,
                users_names(
                    ["z_block.conv", "a_block.conv"],
                    ["z_block.norm", "a_block.norm"],
                ),
            ),
            "the module they share",
        ),
        // nn.Sequential: the module tree's numbers are its order.
        (
            "sequential",
            renamed(
                &w,
                users_names(["features.0", "features.4"], ["features.1", "features.5"]),
            ),
            "the module tree's numbering",
        ),
    ];
    for (name, tensors, how) in cases {
        let path = dir.path().join(format!("{name}.safetensors"));
        write(&path, &tensors);
        let back = import(&path, &none()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(same_tensors(&back.weights, &w), "{name}: tensors differ");
        let notes = back.notes.join("\n");
        assert!(notes.contains(how), "{name}: {notes}");
    }
}

#[test]
fn case12_torch_save_files_are_named_with_the_way_to_save_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    // torch.save's zip: its first entry is `archive/data.pkl`.
    let mut zip = b"PK\x03\x04\x14\x00\x00\x00\x00\x00\x00\x00\x00\x00".to_vec();
    zip.extend_from_slice(&[0u8; 12]);
    zip.extend_from_slice(&16u16.to_le_bytes());
    zip.extend_from_slice(&0u16.to_le_bytes());
    zip.extend_from_slice(b"archive/data.pkl");
    zip.extend_from_slice(&[0x80, 0x02, b'}', b'q', 0]);
    // The legacy format: a pickle from its first byte.
    let legacy = [
        0x80u8, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8,
    ];
    for (name, bytes) in [("model.pt", zip.as_slice()), ("model.pth", &legacy)] {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
        let said = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{said}");
        assert!(
            said.contains(name)
                && said.contains("torch.save")
                && said.contains("save_file(")
                && said.contains("state_dict")
                && !said.contains("header too large"),
            "{said}"
        );
        assert_bounded(&said);
    }
}

#[test]
fn case12_stage_prefixes_of_the_users_own_are_named_and_mapped() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 103);
    let prefixed = renamed(&w, |stage, layer| {
        let stage = match stage {
            "root" => "model_root",
            "upper" => "leaf_up",
            _ => "leaf_down",
        };
        format!("{stage}.{layer}")
    });
    let path = dir.path().join("prefixed.safetensors");
    write(&path, &prefixed);
    let out = dir.path().join("o.safetensors");
    let o = import_cli(&path, &out, &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("`leaf_down.`, `leaf_up.`, `model_root.`")
            && said.contains("--stage-prefix root=model_root. --stage-prefix upper=leaf_up. --stage-prefix lower=leaf_down."),
        "{said}"
    );
    assert_bounded(&said);
    let o = import_cli(
        &path,
        &out,
        &[
            "--stage-prefix",
            "root=model_root",
            "--stage-prefix",
            "upper=leaf_up.",
            "--stage-prefix",
            "lower=leaf_down.",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(same_tensors(&ModelWeights::load(&out).unwrap(), &w));
    // A prefix that matches nothing, a stage rlcnn has not, one given twice.
    let o = import_cli(&path, &out, &["--stage-prefix", "root=nowhere."]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("matches no tensor"), "{}", stderr(&o));
    let o = import_cli(&path, &out, &["--stage-prefix", "middle=model_root."]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let o = import_cli(
        &path,
        &out,
        &["--stage-prefix", "root=a.", "--stage-prefix", "root=b."],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("repeats"), "{}", stderr(&o));

    // nn.DataParallel's `module.` (or a training wrapper's `model.`) over
    // the stages: read without it.
    let wrapped: BTreeMap<String, Tensor> = w
        .tensors()
        .map(|(n, t)| (format!("module.{n}"), t.clone()))
        .collect();
    let path = dir.path().join("wrapped.safetensors");
    write(&path, &wrapped);
    let back = import(&path, &none()).unwrap();
    assert!(same_tensors(&back.weights, &w));
    assert!(
        back.notes.iter().any(|n| n.contains("`module.`")),
        "{:?}",
        back.notes
    );
}

/// The root's logit with `fc3` replaced by one unit `row` of `two`.
fn root_logits_with_unit(
    w: &ModelWeights,
    two: &(Tensor, Tensor),
    unit: usize,
    windows: &[rlcnn::core::window::Window],
) -> Vec<f32> {
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    let cols = two.0.shape[1];
    t.insert(
        "root.fc3.weight".into(),
        Tensor {
            shape: vec![1, cols],
            data: two.0.data[unit * cols..(unit + 1) * cols].to_vec(),
        },
    );
    t.insert(
        "root.fc3.bias".into(),
        Tensor {
            shape: vec![1],
            data: vec![two.1.data[unit]],
        },
    );
    let m = ModelWeights::from_tensors(w.metadata.clone(), t).unwrap();
    ReferenceBackend::new(Arc::new(m))
        .infer(windows)
        .unwrap()
        .iter()
        .map(|o| o.root_logits[0])
        .collect()
}

#[test]
fn case12_a_two_unit_softmax_root_is_the_same_sigmoid_root() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::RlCnn, 104);
    let mut tensors: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    let two = (
        Tensor {
            shape: vec![2, 128],
            data: common::random_f32(256, 7, -0.2, 0.2),
        },
        Tensor {
            shape: vec![2],
            data: vec![0.31, -0.17],
        },
    );
    tensors.insert("root.fc3.weight".into(), two.0.clone());
    tensors.insert("root.fc3.bias".into(), two.1.clone());
    let path = dir.path().join("softmax.safetensors");
    write(&path, &tensors);
    let windows = common::random_windows(6, 9);
    let z0 = root_logits_with_unit(&w, &two, 0, &windows);
    let z1 = root_logits_with_unit(&w, &two, 1, &windows);
    for (upper, given) in [(1usize, None), (0, Some(0usize))] {
        let back = import(
            &path,
            &ImportOptions {
                root_upper_unit: given,
                ..none()
            },
        )
        .unwrap();
        let said = format!("{:?} {:?}", back.assumptions, back.notes);
        assert!(said.contains("two softmax units"), "{said}");
        assert_eq!(
            given.is_none(),
            back.assumptions.iter().any(|a| a.contains("softmax")),
            "{said}"
        );
        let got = ReferenceBackend::new(Arc::new(back.weights))
            .infer(&windows)
            .unwrap();
        for (i, o) in got.iter().enumerate() {
            // softmax over the two logits, computed here in f64.
            let (a, b) = (z0[i] as f64, z1[i] as f64);
            let m = a.max(b);
            let (ea, eb) = ((a - m).exp(), (b - m).exp());
            let p_upper = if upper == 1 {
                eb / (ea + eb)
            } else {
                ea / (ea + eb)
            };
            assert!(
                (o.root[0] as f64 - p_upper).abs() < 2e-6,
                "window {i}: {} vs softmax {p_upper}",
                o.root[0]
            );
        }
    }
    // Not for a one-unit root.
    let plain = dir.path().join("plain.safetensors");
    write(
        &plain,
        &w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect(),
    );
    let err = import(
        &plain,
        &ImportOptions {
            root_upper_unit: Some(0),
            ..none()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("ends in one"), "{err}");
}

// ---- ONNX: external data, whole models, ops rlcnn's model has not ----

use prost::Message;

/// The model at `dir/root.onnx` rewritten with every initializer of more
/// than 64 bytes in `dir/root.onnx.data`, as torch 2.x's exporter writes it.
fn externalize(model: &Path, dir: &Path) -> ModelProto {
    let mut m = ModelProto::decode(&std::fs::read(model).unwrap()[..]).unwrap();
    let mut data = Vec::new();
    for t in &mut m.graph.as_mut().unwrap().initializer {
        if t.raw_data.len() <= 64 {
            continue;
        }
        // Aligned as the exporter aligns them.
        while data.len() % 64 != 0 {
            data.push(0);
        }
        let entry = |k: &str, v: String| StringStringEntryProto {
            key: k.into(),
            value: v,
        };
        t.external_data = vec![
            entry("location", "root.onnx.data".into()),
            entry("offset", data.len().to_string()),
            entry("length", t.raw_data.len().to_string()),
        ];
        t.data_location = 1;
        data.append(&mut t.raw_data);
    }
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("root.onnx.data"), &data).unwrap();
    std::fs::write(dir.join("root.onnx"), m.encode_to_vec()).unwrap();
    m
}

#[test]
fn case11_onnx_external_data_beside_the_model_is_read_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::Lstm, 111);
    let inline = dir.path().join("inline");
    rlcnn::interop::export_onnx(&w, &inline, Default::default()).unwrap();
    let ext = dir.path().join("external");
    let m = externalize(&inline.join("root.onnx"), &ext);
    let moved = m
        .graph
        .as_ref()
        .unwrap()
        .initializer
        .iter()
        .filter(|t| t.data_location == 1)
        .count();
    assert!(moved >= 3, "{moved} initializers moved out");
    let back = import(&ext.join("root.onnx"), &ImportOptions::default()).unwrap();
    assert!(
        same_tensors(&back.weights, &w),
        "the same tensors as inline"
    );
    // And on the command line, as the exporter leaves it.
    let out = dir.path().join("w.safetensors");
    let o = rlcnn(&["import", s(&ext.join("root.onnx")), "--out", s(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));

    // Hostile: each variant of the first external tensor.
    std::fs::write(
        dir.path().join("root.onnx.data"),
        std::fs::read(ext.join("root.onnx.data")).unwrap(),
    )
    .unwrap();
    let size = std::fs::metadata(ext.join("root.onnx.data")).unwrap().len();
    let outside = dir.path().join("outside.data");
    std::fs::write(&outside, vec![0u8; size as usize]).unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(&outside, ext.join("link.data")).unwrap();
    let variants: Vec<Variant> = vec![
        (
            "dotdot",
            vec![("location", "../root.onnx.data".into())],
            "leads out of the model's folder (`..`)",
        ),
        (
            "absolute",
            vec![("location", s(&outside).to_string())],
            "is an absolute path",
        ),
        (
            "past-end",
            vec![("offset", size.to_string())],
            "beyond the end of `root.onnx.data`",
        ),
        (
            "huge-length",
            vec![("length", u64::MAX.to_string())],
            "beyond the end",
        ),
        (
            "short",
            vec![("length", "8".into())],
            "but its shape and type need",
        ),
        (
            "missing",
            vec![("location", "gone.data".into())],
            "`gone.data` beside the model cannot be read",
        ),
        (
            "not-a-number",
            vec![("offset", "-3".into())],
            "is not a byte count",
        ),
        #[cfg(unix)]
        (
            "link",
            vec![("location", "link.data".into())],
            "a link that leads out",
        ),
    ];
    for (name, changes, want) in variants {
        let mut bad = m.clone();
        let t = bad
            .graph
            .as_mut()
            .unwrap()
            .initializer
            .iter_mut()
            .find(|t| t.data_location == 1)
            .unwrap();
        let tensor = t.name.clone();
        for (k, v) in changes {
            t.external_data
                .iter_mut()
                .find(|e| e.key == k)
                .unwrap()
                .value = v;
        }
        let path = ext.join(format!("{name}.onnx"));
        std::fs::write(&path, bad.encode_to_vec()).unwrap();
        let err = import(&path, &ImportOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(&format!("{name}.onnx")) && err.contains(&tensor) && err.contains(want),
            "{name}: {err}"
        );
        assert_bounded(&err);
    }
}

fn floats(name: &str, shape: &[usize]) -> TensorProto {
    let n: usize = shape.iter().product();
    TensorProto {
        name: name.into(),
        dims: shape.iter().map(|&d| d as i64).collect(),
        data_type: 1,
        raw_data: bytemuck::cast_slice(&common::random_f32(n, n as u64, -0.1, 0.1)).to_vec(),
        ..Default::default()
    }
}

fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: 7,
        ints: v.to_vec(),
        ..Default::default()
    }
}

/// A graph of `ops` in a row: each `(op, weight shapes, attributes)`.
fn graph(path: &Path, ops: &[Op]) {
    let mut nodes = Vec::new();
    let mut inits = Vec::new();
    let mut x = "window".to_string();
    for (i, (op, weights, attribute)) in ops.iter().enumerate() {
        let mut input = vec![x.clone()];
        for (j, shape) in weights.iter().enumerate() {
            let name = format!("w{i}_{j}");
            inits.push(floats(&name, shape));
            input.push(name);
        }
        let out = format!("x{i}");
        nodes.push(NodeProto {
            name: format!("{op}_{i}"),
            op_type: op.to_string(),
            input,
            output: vec![out.clone()],
            attribute: attribute.clone(),
            ..Default::default()
        });
        x = out;
    }
    let m = ModelProto {
        ir_version: 8,
        graph: Some(GraphProto {
            node: nodes,
            initializer: inits,
            name: "g".into(),
            ..Default::default()
        }),
        ..Default::default()
    };
    std::fs::write(path, m.encode_to_vec()).unwrap();
}

/// One CNN stage's nodes as torch.onnx.export writes them in eval mode
/// (batch norms folded into the convolutions), ending in `outputs`.
fn cnn_stage(widths: &[usize]) -> Vec<Op> {
    let pool = || {
        vec![
            ints("kernel_shape", &[2, 2]),
            ints("strides", &[2, 2]),
            ints("pads", &[0, 0, 1, 0]),
        ]
    };
    let mut ops = vec![
        (
            "Conv",
            vec![vec![64, 1, 3, 3], vec![64]],
            vec![ints("pads", &[1, 1, 1, 1])],
        ),
        ("Relu", vec![], vec![]),
        ("MaxPool", vec![], pool()),
        (
            "Conv",
            vec![vec![64, 64, 3, 3], vec![64]],
            vec![ints("pads", &[1, 1, 1, 1])],
        ),
        ("Relu", vec![], vec![]),
        ("MaxPool", vec![], pool()),
        ("Flatten", vec![], vec![]),
    ];
    let mut inputs = 32; // small stand-ins: the naming counts layers first
    for (i, &out) in widths.iter().enumerate() {
        ops.push((
            "Gemm",
            vec![vec![out, inputs], vec![out]],
            vec![AttributeProto {
                name: "transB".into(),
                r#type: 2,
                i: 1,
                ..Default::default()
            }],
        ));
        if i + 1 < widths.len() {
            ops.push(("Relu", vec![], vec![]));
        }
        inputs = out;
    }
    ops
}

#[test]
fn case12_a_whole_rlcnn_in_one_onnx_graph_is_told_to_export_each_stage() {
    let dir = tempfile::tempdir().unwrap();
    let mut ops = cnn_stage(&[16, 8, 1]);
    ops.push(("Sigmoid", vec![], vec![]));
    ops.extend(cnn_stage(&[16, 4]));
    ops.extend(cnn_stage(&[16, 4]));
    let path = dir.path().join("whole.onnx");
    graph(&path, &ops);
    let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("6 convolution(s)")
            && said.contains("one per stage")
            && said.contains("torch.onnx.export(model.root"),
        "{said}"
    );
    assert_bounded(&said);
    // The root alone: told the leaves must come as graphs of their own.
    let mut root = cnn_stage(&[16, 8, 1]);
    root.push(("Sigmoid", vec![], vec![]));
    graph(&path, &root);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(err.contains("one graph per stage"), "{err}");
    // A whole model with its branch as an If node.
    let mut branch = cnn_stage(&[16, 8, 1]);
    branch.push(("If", vec![], vec![]));
    graph(&path, &branch);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("a branch or loop") && err.contains("upper.onnx"),
        "{err}"
    );
}

#[test]
fn case12_a_floor_pooled_fc1_gets_the_ceil_mode_hint() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 112);
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    // nn.MaxPool2d(2): 400×6 → 200×3 → 100×1, so fc1 reads 64 × 100 = 6 400.
    t.insert(
        "root.fc1.weight".into(),
        Tensor {
            shape: vec![1024, 6400],
            data: vec![0.01; 1024 * 6400],
        },
    );
    let path = dir.path().join("floor.safetensors");
    write(&path, &t);
    let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("6400 features") && said.contains("nn.MaxPool2d(2, ceil_mode=True)"),
        "{said}"
    );
    assert_bounded(&said);
}

#[test]
fn own_files_of_other_kinds_are_named_for_what_they_are() {
    let dir = tempfile::tempdir().unwrap();
    let onnx = dir.path().join("onnx");
    rlcnn::interop::export_onnx(
        &common::random_weights(Architecture::Gru, 3),
        &onnx,
        Default::default(),
    )
    .unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty.safetensors", vec![], "the file is empty"),
        ("model.weights.bin", b"\x89HDF\r\n\x1a\n\0\0\0\0\0\0\0\0".to_vec(), "tools/keras_weights.py"),
        ("windows.safetensors", b"\x93NUMPY\x01\x00v\x00{'descr'".to_vec(), "a NumPy `.npy` array"),
        ("model.bin", std::fs::read(onnx.join("root.onnx")).unwrap(), "give it a `.onnx` name"),
        ("keras.zip", b"PK\x03\x04\x14\x00\x00\x00\x00\x00\x00\x00\x00\x00\0\0\0\0\0\0\0\0\0\0\0\0\x0d\x00\x00\x00metadata.json".to_vec(), "a Keras `.keras` archive"),
    ];
    for (name, bytes, want) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
        let said = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{name}: {said}");
        assert!(said.contains(name) && said.contains(want), "{name}: {said}");
        assert_bounded(&said);
    }
}

/// A BN-DCNN as an `nn.Sequential` names it: 0 conv, 1 bn, 4 conv, 5 bn,
/// 9 linear, 11 linear.
fn sequential_names(_: &str, layer: &str) -> String {
    match layer {
        "conv1" => "features.0",
        "bn1" => "features.1",
        "conv2" => "features.4",
        "bn2" => "features.5",
        "fc1" => "features.9",
        "fc2" => "features.11",
        other => panic!("{other}"),
    }
    .to_string()
}

#[test]
fn own_bias_free_convolutions_and_affine_free_batch_norms_are_the_same_layers() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 113);
    // nn.Conv2d(…, bias=False) before each batch norm, BatchNorm2d(affine=False).
    let mut t = renamed(&w, sequential_names);
    for gone in [
        "features.0.bias",
        "features.4.bias",
        "features.1.weight",
        "features.1.bias",
    ] {
        t.remove(gone).unwrap();
    }
    let path = dir.path().join("nobias.safetensors");
    write(&path, &t);
    let back = import(&path, &none()).unwrap();
    let mut want: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    for (name, v) in [
        ("root.conv1.bias", 0.0),
        ("root.conv2.bias", 0.0),
        ("root.bn1.weight", 1.0),
        ("root.bn1.bias", 0.0),
    ] {
        want.get_mut(name)
            .unwrap()
            .data
            .iter_mut()
            .for_each(|x| *x = v);
    }
    let want = ModelWeights::from_tensors(w.metadata.clone(), want).unwrap();
    assert!(same_tensors(&back.weights, &want));
    let notes = back.notes.join("\n");
    assert!(
        notes.contains("bias=False") && notes.contains("affine=False"),
        "{notes}"
    );
    // Without running statistics a batch norm cannot score one window.
    let mut t = renamed(&w, sequential_names);
    t.remove("features.1.running_mean").unwrap();
    t.remove("features.1.running_var").unwrap();
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`features.1`") && err.contains("track_running_stats=True"),
        "{err}"
    );
}

#[test]
fn own_bad_tensors_are_named_as_the_file_names_them() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 114);
    let path = dir.path().join("bad.safetensors");
    // A NaN in the second convolution.
    let mut t = renamed(&w, sequential_names);
    t.get_mut("features.4.weight").unwrap().data[5] = f32::NAN;
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`root.conv2.weight` (the file's `features.4.weight`) holds 1 non-finite value(s), the first at flat index 5"),
        "{err}"
    );
    // The last linear layer saved transposed.
    let mut t = renamed(&w, sequential_names);
    let fc2 = t["features.11.weight"].clone();
    let mut data = vec![0.0; fc2.data.len()];
    for i in 0..8 {
        for j in 0..1024 {
            data[j * 8 + i] = fc2.data[i * 1024 + j];
        }
    }
    t.insert(
        "features.11.weight".into(),
        Tensor {
            shape: vec![1024, 8],
            data,
        },
    );
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`features.11.weight` is [1024, 8], but the layer before it, `features.9`, gives 1024 features: is it stored transposed?"),
        "{err}"
    );
    // The same under rlcnn's names: validation names it, with the hint.
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    t.get_mut("root.fc2.weight").unwrap().shape = vec![1024, 8];
    write(&path, &t);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("`root.fc2.weight` has shape [1024, 8], expected [8, 1024] (transposed?"),
        "{err}"
    );
    // An integer tensor.
    write_as(&path, &renamed(&w, sequential_names), Dtype::I32);
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("has dtype I32; expected a float type"),
        "{err}"
    );
    // Two tensors under one name (a hand-made header): refused, not one dropped.
    let header = br#"{"a.weight":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a.weight":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(&[0u8; 8]);
    std::fs::write(&path, &bytes).unwrap();
    let err = import(&path, &none()).unwrap_err().to_string();
    assert!(
        err.contains("bad.safetensors") && err.contains("not a readable safetensors"),
        "{err}"
    );
}

#[test]
fn own_f64_and_bf16_state_dicts_import_at_f32() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::BnDcnn, 115);
    let t = renamed(&w, sequential_names);
    let path = dir.path().join("f64.safetensors");
    write_as(&path, &t, Dtype::F64);
    assert!(
        same_tensors(&import(&path, &none()).unwrap().weights, &w),
        "f32 → f64 → f32 is exact"
    );
    write_as(&path, &t, Dtype::BF16);
    let back = import(&path, &none()).unwrap().weights;
    for (name, t) in w.tensors() {
        let want: Vec<f32> = t
            .data
            .iter()
            .map(|v| half::bf16::from_f32(*v).to_f32())
            .collect();
        assert_eq!(back.tensor(name).data, want, "{name}");
    }
}

#[test]
fn own_many_problems_make_a_bounded_message() {
    let dir = tempfile::tempdir().unwrap();
    let w = common::random_weights(Architecture::Dcnn, 116);
    let mut t: BTreeMap<String, Tensor> =
        w.tensors().map(|(n, t)| (n.clone(), t.clone())).collect();
    for i in 0..150 {
        t.insert(
            format!("root.extra{i}.scale"),
            Tensor {
                shape: vec![2],
                data: vec![1.0, 2.0],
            },
        );
    }
    let path = dir.path().join("junk.safetensors");
    write(&path, &t);
    let o = import_cli(&path, &dir.path().join("o.safetensors"), &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(said.contains("… and 142 more"), "{said}");
    assert_bounded(&said);
    // Two stages under their own names beside a `root.`: named, not a list of what is missing.
    let w = common::random_weights(Architecture::RlCnn, 117);
    let t = renamed(&w, |stage, layer| {
        let stage = match stage {
            "upper" => "up",
            "lower" => "down",
            s => s,
        };
        format!("{stage}.{layer}")
    });
    let path = dir.path().join("updown.safetensors");
    write(&path, &t);
    let out = dir.path().join("o.safetensors");
    let o = import_cli(&path, &out, &[]);
    let said = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{said}");
    assert!(
        said.contains("--stage-prefix upper=up. --stage-prefix lower=down."),
        "{said}"
    );
    assert_bounded(&said);
    let o = import_cli(
        &path,
        &out,
        &["--stage-prefix", "upper=up", "--stage-prefix", "lower=down"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(same_tensors(&ModelWeights::load(&out).unwrap(), &w));
}

#[test]
fn own_onnx_ops_rlcnn_has_not_are_refused_not_skipped() {
    let dir = tempfile::tempdir().unwrap();
    // A full-size BN-DCNN whose first ReLU is a LeakyRelu: it imported
    // with exit 0 before (the op was skipped), scoring another function.
    let w = common::random_weights(Architecture::BnDcnn, 118);
    let onnx = dir.path().join("onnx");
    rlcnn::interop::export_onnx(&w, &onnx, Default::default()).unwrap();
    let mut m = ModelProto::decode(&std::fs::read(onnx.join("root.onnx")).unwrap()[..]).unwrap();
    m.graph
        .as_mut()
        .unwrap()
        .node
        .iter_mut()
        .find(|n| n.op_type == "Relu")
        .unwrap()
        .op_type = "LeakyRelu".into();
    let leaky = dir.path().join("leaky.onnx");
    std::fs::write(&leaky, m.encode_to_vec()).unwrap();
    let err = import(&leaky, &ImportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("leaky.onnx") && err.contains("(LeakyRelu)") && err.contains("nn.ReLU"),
        "{err}"
    );
    // Small graphs: each refused at its node.
    let conv = || {
        (
            "Conv",
            vec![vec![64, 1, 3, 3], vec![64]],
            vec![ints("pads", &[1, 1, 1, 1])],
        )
    };
    let gemm = |o: usize, i: usize| {
        (
            "Gemm",
            vec![vec![o, i], vec![o]],
            vec![AttributeProto {
                name: "transB".into(),
                r#type: 2,
                i: 1,
                ..Default::default()
            }],
        )
    };
    let bn = |training: i64| {
        (
            "BatchNormalization",
            vec![vec![64], vec![64], vec![64], vec![64]],
            vec![AttributeProto {
                name: "training_mode".into(),
                r#type: 2,
                i: training,
                ..Default::default()
            }],
        )
    };
    let cases: Vec<(&str, Vec<Op>, &str)> = vec![
        (
            "no-relu",
            vec![
                conv(),
                ("Relu", vec![], vec![]),
                ("Flatten", vec![], vec![]),
                gemm(16, 32),
                gemm(8, 16),
            ],
            "without a ReLU between them",
        ),
        ("conv-conv", vec![conv(), bn(0), conv()], "without a ReLU"),
        (
            "average",
            vec![
                conv(),
                ("Relu", vec![], vec![]),
                ("AveragePool", vec![], vec![ints("kernel_shape", &[2, 2])]),
            ],
            "has no AveragePool",
        ),
        (
            "stride-1",
            vec![
                conv(),
                ("Relu", vec![], vec![]),
                (
                    "MaxPool",
                    vec![],
                    vec![ints("kernel_shape", &[2, 2]), ints("strides", &[1, 1])],
                ),
            ],
            "strides other than [2, 2]",
        ),
        ("training", vec![conv(), bn(1)], "training mode"),
        (
            "tanh",
            vec![conv(), ("Tanh", vec![], vec![])],
            "has no Tanh",
        ),
    ];
    for (name, ops, want) in cases {
        let path = dir.path().join(format!("{name}.onnx"));
        graph(&path, &ops);
        let err = import(&path, &none()).unwrap_err().to_string();
        assert!(
            err.contains(&format!("{name}.onnx")) && err.contains(want),
            "{name}: {err}"
        );
        assert_bounded(&err);
    }
    // --stage-prefix and --layer are for a state_dict.
    let o = import_cli(
        &onnx.join("root.onnx"),
        &dir.path().join("o.safetensors"),
        &["--stage-prefix", "root=x."],
    );
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("are for a PyTorch state_dict"),
        "{}",
        stderr(&o)
    );
}

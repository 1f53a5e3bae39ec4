//! `rlcnn import` of the sources other than a PyTorch `state_dict`: ONNX
//! graphs as torch 2.x exports them and malicious ones (external data read
//! from beside the model only, a whole model in one graph, ops rlcnn's
//! model has not), and Keras dumps numbered against their order.

mod common;
mod import_helpers;

use std::collections::BTreeMap;
use std::path::Path;

use common::cli::{rlcnn, s, stderr};
use import_helpers::*;
use prost::Message;
use rlcnn::core::model::Architecture;
use rlcnn::core::weights::Tensor;
use rlcnn::interop::onnx::proto::{
    AttributeProto, GraphProto, ModelProto, NodeProto, StringStringEntryProto, TensorProto,
};
use rlcnn::interop::{import, ImportOptions};

/// One node of a test graph: its op, its weights' shapes, its attributes.
type Op = (&'static str, Vec<Vec<usize>>, Vec<AttributeProto>);
/// A malicious variant: its name, the external-data entries changed, what the error says.
type Variant<'a> = (&'a str, Vec<(&'a str, String)>, &'a str);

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

    // Malicious: each variant of the first external tensor.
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
    // A sparse file of two terabytes: its size is no bound on what to allocate.
    std::fs::File::create(ext.join("sparse.data"))
        .unwrap()
        .set_len(1 << 41)
        .unwrap();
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
        (
            "sparse-huge",
            vec![
                ("location", "sparse.data".into()),
                ("offset", "0".into()),
                ("length", (1u64 << 40).to_string()),
            ],
            "more than the 1073741824",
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

#[test]
fn own_rlcnns_own_exports_still_import_through_the_stricter_reader() {
    use rlcnn::core::weights::FlattenOrder;
    use rlcnn::interop::ExportOptions;
    let dir = tempfile::tempdir().unwrap();
    for (k, architecture) in Architecture::ALL.into_iter().enumerate() {
        let w = common::random_weights(architecture, 130 + k as u64);
        // Folded and not, both flatten orders, normalization in the graph or not.
        let options = ExportOptions {
            flatten: if k % 2 == 0 {
                FlattenOrder::Chw
            } else {
                FlattenOrder::Hwc
            },
            normalization_in_graph: k % 3 != 0,
            fold_batch_norm: architecture == Architecture::BnDcnn,
        };
        let out = dir.path().join(architecture.as_str());
        rlcnn::interop::export_onnx(&w, &out, options).unwrap();
        let back = import(&out, &ImportOptions::default())
            .unwrap_or_else(|e| panic!("{architecture}: {e}"));
        // A BN-DCNN with its batch norms folded is a DCNN: the same function.
        let want = if options.fold_batch_norm {
            Architecture::Dcnn
        } else {
            architecture
        };
        assert_eq!(back.weights.model.architecture, want);
        std::fs::remove_dir_all(&out).unwrap();
    }
}

#[test]
fn own_a_keras_dump_whose_dense_layers_are_numbered_against_their_order_imports_by_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let t = |shape: Vec<usize>, seed: u64| Tensor {
        data: common::random_f32(shape.iter().product(), seed, 0.1, 0.9),
        shape,
    };
    // A BN-DCNN as tools/keras_weights.py dumps it: HWIO kernels, [in, out]
    // dense kernels; `dense_1` is the first dense layer, `dense` the head.
    let dump = |first: &str, head: &str| {
        let mut d = BTreeMap::new();
        let mut put = |layer: &str, i: usize, v: Tensor| {
            d.insert(format!("layers/{layer}/vars/{i}"), v);
        };
        put("conv2d", 0, t(vec![3, 3, 1, 64], 1));
        put("conv2d", 1, t(vec![64], 2));
        put("conv2d_1", 0, t(vec![3, 3, 64, 64], 3));
        put("conv2d_1", 1, t(vec![64], 4));
        for (k, bn) in ["batch_normalization", "batch_normalization_1"]
            .iter()
            .enumerate()
        {
            for i in 0..4 {
                put(bn, i, t(vec![64], 10 + (k * 4 + i) as u64));
            }
        }
        put(first, 0, t(vec![12800, 1024], 20));
        put(first, 1, t(vec![1024], 21));
        put(head, 0, t(vec![1024, 8], 22));
        put(head, 1, t(vec![8], 23));
        d
    };
    let write_dump = |path: &std::path::Path, d: &BTreeMap<String, Tensor>| {
        write_with(path, d, &[("source", "keras")])
    };
    let in_order = dir.path().join("in-order.safetensors");
    write_dump(&in_order, &dump("dense", "dense_1"));
    let swapped = dir.path().join("swapped.safetensors");
    write_dump(&swapped, &dump("dense_1", "dense"));
    let a = import(&in_order, &none()).unwrap().weights;
    let b = import(&swapped, &none())
        .unwrap_or_else(|e| panic!("{e}"))
        .weights;
    assert_eq!(a.model.architecture, Architecture::BnDcnn);
    assert!(same_tensors(&a, &b));
}

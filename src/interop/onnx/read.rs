//! ONNX graphs in: each stage's layers found by walking its nodes in order
//! (Conv, BatchNormalization, Gemm or MatMul + Add, LSTM, GRU), their
//! initializers (or Constant nodes) read in PyTorch's layouts, and named by
//! their place in the network (`structure.rs`), whatever the graph called
//! them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use prost::Message;

use super::proto::{AttributeProto, ModelProto, NodeProto};
use super::tensor::{tensor_of, ExternalData};
use super::{gates, meta_keys};
use crate::core::model::RecurrentCell;
use crate::core::weights::{FlattenOrder, Tensor};
use crate::error::{Error, Result};
use crate::interop::structure::{architecture_of, name_stage, transpose, FoundLayer};
use crate::interop::ForeignModel;

/// The file names a folder of stages may use, per stage (rlcnn's own, then
/// the peer scripts').
const STAGE_FILES: [(&str, &[&str]); 3] = [
    ("root", &["root.onnx"]),
    ("upper", &["upper.onnx", "leaf_upper.onnx"]),
    ("lower", &["lower.onnx", "leaf_lower.onnx"]),
];

/// Reads one `.onnx` file (a single-stage model, or one stage) or a folder
/// of stage files (`root.onnx` with `upper.onnx` and `lower.onnx`, or with
/// `leaf1.onnx` … `leafG.onnx` for three or more groups).
pub fn read_onnx(source: &Path) -> Result<ForeignModel> {
    let files: Vec<(String, PathBuf)> = if source.is_dir() {
        let mut found: Vec<(String, PathBuf)> = STAGE_FILES
            .iter()
            .filter_map(|(stage, names)| {
                names
                    .iter()
                    .map(|n| source.join(n))
                    .find(|p| p.is_file())
                    .map(|p| (stage.to_string(), p))
            })
            .collect();
        // Numbered leaves, from leaf1 on until one is missing; a later one
        // past the gap is named so the model is not read short.
        let numbered = |n: usize| source.join(format!("leaf{n}.onnx"));
        let mut n = 1;
        while n <= crate::core::layout::MAX_GROUPS && numbered(n).is_file() {
            found.push((format!("leaf{n}"), numbered(n)));
            n += 1;
        }
        if let Some(after_gap) = (n + 1..=crate::core::layout::MAX_GROUPS)
            .map(numbered)
            .find(|p| p.is_file())
        {
            return Err(Error::input(
                source,
                format!(
                    "the folder holds {} but no leaf{n}.onnx: the leaves are numbered leaf1 … leafG without a gap, one per group",
                    after_gap.display()
                ),
            ));
        }
        if found.is_empty() {
            return Err(Error::input(
                source,
                "the folder holds no root.onnx (with upper.onnx and lower.onnx for RL-CNN)",
            ));
        }
        found
    } else {
        vec![("root".to_string(), source.to_path_buf())]
    };

    let mut kinds = BTreeMap::new();
    let mut out = ForeignModel {
        source_format: "onnx",
        ..Default::default()
    };
    let mut flatten_seen: Option<FlattenOrder> = None;
    for (stage, path) in &files {
        // Only a regular file: a device such as /dev/zero would never end.
        crate::core::files::require_regular_file(path)?;
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let model = ModelProto::decode(&bytes[..]).map_err(|e| {
            Error::input(path, format!("not a readable ONNX model (protobuf): {e}"))
        })?;
        let graph = model
            .graph
            .as_ref()
            .ok_or_else(|| Error::input(path, "the ONNX model has no graph"))?;
        let meta: BTreeMap<String, String> = model
            .metadata_props
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        // A single file exported by rlcnn says which stage it is.
        let stage = if files.len() == 1 {
            meta.get(meta_keys::STAGE).cloned().unwrap_or(stage.clone())
        } else {
            stage.clone()
        };
        let walked = walk(graph, path)?;
        let bad = |e: String| Error::input(path, e);
        if let Some(eps) = walked.bn_eps {
            match out.bn_eps {
                Some(prev) if (prev - eps).abs() > 1e-12 * prev.abs() => {
                    return Err(bad(format!(
                        "batch-norm epsilon {eps} differs from {prev} in another graph; rlcnn files have one"
                    )))
                }
                _ => out.bn_eps = Some(eps),
            }
        }
        if walked.convs > 0 {
            match flatten_seen {
                Some(prev) if prev != walked.flatten => {
                    return Err(bad(
                        "this graph flattens in another order than the others".into()
                    ))
                }
                _ => flatten_seen = Some(walked.flatten),
            }
        }
        out.notes.extend(
            walked
                .notes
                .into_iter()
                .map(|n| format!("{}: {n}", path.display())),
        );
        let named =
            name_stage(&stage, walked.layers).map_err(|e| bad(format!("stage `{stage}`: {e}")))?;
        kinds.insert(stage, named.kind);
        out.tensors.extend(named.tensors);
        out.folded_batch_norms.extend(named.folded_batch_norms);
        for (k, v) in meta {
            out.metadata.entry(k).or_insert(v);
        }
        out.files.push(path.clone());
    }
    out.architecture = Some(architecture_of(&kinds).map_err(|e| Error::input(source, e))?);
    out.flatten = flatten_seen;
    // The graph's own structure tells the flatten order; the metadata's
    // `flatten` described it too and must not override it.
    out.metadata.remove(crate::core::weights::keys::FLATTEN);
    Ok(out)
}

/// What one graph's nodes hold.
struct Walked {
    layers: Vec<FoundLayer>,
    convs: usize,
    flatten: FlattenOrder,
    bn_eps: Option<f64>,
    notes: Vec<String>,
}

fn walk(graph: &super::proto::GraphProto, path: &Path) -> Result<Walked> {
    let bad = |e: String| Error::input(path, e);
    let mut constants: BTreeMap<String, Tensor> = BTreeMap::new();
    let mut external = ExternalData::beside(path);
    for init in &graph.initializer {
        constants.insert(
            init.name.clone(),
            tensor_of(init, Some(&mut external))
                .map_err(|e| bad(format!("initializer `{}`: {e}", init.name)))?,
        );
    }
    // The layer whose output still waits for its ReLU (a convolution's
    // batch norm, a hidden linear layer): the next layer must not come
    // first, or the graph computes another function than rlcnn's model.
    let mut awaiting_relu: Option<String> = None;
    let mut layers = Vec::new();
    let mut convs = 0;
    let mut flatten = FlattenOrder::Chw;
    let mut bn_eps: Option<f64> = None;
    let mut notes = Vec::new();
    let mut before_first_layer: Vec<String> = Vec::new();
    // The output of the last MatMul, whose bias a following Add brings.
    let mut pending_matmul: Option<String> = None;
    for node in &graph.node {
        let what = |e: String| bad(format!("node `{}` ({}): {e}", node.name, node.op_type));
        let constant = |i: usize| -> Result<Tensor> {
            let name = node
                .input
                .get(i)
                .filter(|n| !n.is_empty())
                .ok_or_else(|| what(format!("input {i} is missing")))?;
            constants.get(name).cloned().ok_or_else(|| {
                what(format!(
                    "input `{name}` is not an initializer or a constant"
                ))
            })
        };
        let optional_constant = |i: usize| -> Result<Option<Tensor>> {
            match node.input.get(i).filter(|n| !n.is_empty()) {
                None => Ok(None),
                Some(_) => constant(i).map(Some),
            }
        };
        match node.op_type.as_str() {
            "Constant" => {
                if let (Some(out), Some(t)) = (
                    node.output.first(),
                    attr(node, "value").and_then(|a| a.t.as_ref()),
                ) {
                    constants.insert(out.clone(), tensor_of(t, None).map_err(&what)?);
                }
            }
            "Identity" => {
                if let (Some(i), Some(o)) = (node.input.first(), node.output.first()) {
                    if let Some(t) = constants.get(i).cloned() {
                        constants.insert(o.clone(), t);
                    }
                }
            }
            "Conv" => {
                let weight = constant(1)?;
                if weight.shape.len() != 4 {
                    return Err(what(format!(
                        "weight of shape {:?}, expected 4-D",
                        weight.shape
                    )));
                }
                let out_channels = weight.shape[0];
                let bias = optional_constant(2)?.unwrap_or(Tensor {
                    shape: vec![out_channels],
                    data: vec![0.0; out_channels],
                });
                if let Some(g) = attr(node, "group").map(|a| a.i) {
                    if g != 1 {
                        return Err(what(format!(
                            "group {g}; rlcnn's convolutions are dense (group 1)"
                        )));
                    }
                }
                check_ints(node, "strides", &[1, 1]).map_err(&what)?;
                check_ints(node, "dilations", &[1, 1]).map_err(&what)?;
                if let Some(a) = attr(node, "pads") {
                    let p = (weight.shape[2] / 2) as i64;
                    if a.ints != [p, p, p, p] {
                        return Err(what(format!(
                            "pads {:?}; rlcnn's convolutions pad {p} on every side",
                            a.ints
                        )));
                    }
                }
                no_relu_missing(&mut awaiting_relu, node).map_err(&what)?;
                awaiting_relu = Some(describe(node));
                convs += 1;
                layers.push(FoundLayer::Conv { weight, bias });
            }
            "BatchNormalization" => {
                let eps = attr(node, "epsilon").map_or(1e-5, |a| a.f as f64);
                // Stored as f32 in ONNX: compare at that precision.
                match bn_eps {
                    Some(prev) if (prev as f32) != (eps as f32) => {
                        return Err(what(format!(
                            "epsilon {eps} differs from an earlier batch norm's {prev}; rlcnn files have one"
                        )))
                    }
                    _ => bn_eps = Some(round_f32_decimal(eps as f32)),
                }
                if attr(node, "training_mode").is_some_and(|a| a.i != 0) || node.output.len() > 1 {
                    return Err(what("exported in training mode (batch statistics); export the model in eval mode: model.eval() before torch.onnx.export".into()));
                }
                // A batch norm right after its convolution: the ReLU comes after it.
                if awaiting_relu.is_some() {
                    awaiting_relu = Some(describe(node));
                }
                layers.push(FoundLayer::BatchNorm([
                    constant(1)?,
                    constant(2)?,
                    constant(3)?,
                    constant(4)?,
                ]));
            }
            "Gemm" => {
                for (name, want) in [("transA", 0)] {
                    if let Some(a) = attr(node, name) {
                        if a.i != want {
                            return Err(what(format!("{name} = {}, expected {want}", a.i)));
                        }
                    }
                }
                for name in ["alpha", "beta"] {
                    if let Some(a) = attr(node, name) {
                        if a.f != 1.0 {
                            return Err(what(format!("{name} = {}, expected 1", a.f)));
                        }
                    }
                }
                let b = constant(1)?;
                if b.shape.len() != 2 {
                    return Err(what(format!("B of shape {:?}, expected 2-D", b.shape)));
                }
                let trans_b = attr(node, "transB").is_some_and(|a| a.i == 1);
                let weight = if trans_b { b } else { transpose(&b) };
                let out = weight.shape[0];
                let bias = optional_constant(2)?.unwrap_or(Tensor {
                    shape: vec![out],
                    data: vec![0.0; out],
                });
                let bias = Tensor {
                    shape: vec![out],
                    data: bias.data,
                };
                no_relu_missing(&mut awaiting_relu, node).map_err(&what)?;
                awaiting_relu = Some(describe(node));
                layers.push(FoundLayer::Dense { weight, bias });
            }
            "MatMul" => {
                let b = constant(1)?;
                if b.shape.len() != 2 {
                    return Err(what(format!("B of shape {:?}, expected 2-D", b.shape)));
                }
                let weight = transpose(&b);
                let out = weight.shape[0];
                no_relu_missing(&mut awaiting_relu, node).map_err(&what)?;
                awaiting_relu = Some(describe(node));
                layers.push(FoundLayer::Dense {
                    weight,
                    bias: Tensor {
                        shape: vec![out],
                        data: vec![0.0; out],
                    },
                });
                pending_matmul = node.output.first().cloned();
            }
            "Add" if pending_matmul.is_some() => {
                let from = pending_matmul.take().expect("checked");
                let other = node.input.iter().position(|i| *i != from);
                if node.input.contains(&from) {
                    if let Some(FoundLayer::Dense { bias, .. }) = layers.last_mut() {
                        let t = other.and_then(|i| constants.get(&node.input[i]));
                        match t {
                            Some(t) if t.data.len() == bias.data.len() => {
                                bias.data = t.data.clone();
                            }
                            _ => {
                                return Err(what(
                                    "adds to a MatMul something that is not a bias of its outputs"
                                        .into(),
                                ))
                            }
                        }
                    }
                }
            }
            "LSTM" | "GRU" => {
                let cell = if node.op_type == "LSTM" {
                    RecurrentCell::Lstm
                } else {
                    RecurrentCell::Gru
                };
                layers.push(
                    recurrent(
                        node,
                        cell,
                        constant(1)?,
                        constant(2)?,
                        optional_constant(3)?,
                    )
                    .map_err(&what)?,
                );
            }
            "Transpose" => {
                // An NCHW → NHWC transpose between the convolutions and the
                // first dense layer: Keras' flatten order.
                let perm = attr(node, "perm")
                    .map(|a| a.ints.clone())
                    .unwrap_or_default();
                let dense_seen = layers.iter().any(|l| matches!(l, FoundLayer::Dense { .. }));
                if convs > 0 && !dense_seen && perm == [0, 2, 3, 1] {
                    flatten = FlattenOrder::Hwc;
                }
            }
            "Relu" => awaiting_relu = None,
            "MaxPool" => {
                check_ints(node, "kernel_shape", &[2, 2]).map_err(&what)?;
                if attr(node, "strides").map(|a| a.ints.as_slice()) != Some(&[2, 2]) {
                    return Err(what("strides other than [2, 2]; rlcnn pools 2×2 with stride 2 (nn.MaxPool2d(2, ceil_mode=True))".into()));
                }
            }
            "If" | "Loop" | "Scan" => {
                return Err(what("a branch or loop in the graph (a whole model's control flow?); rlcnn reads one plain graph per stage: export model.root, model.upper and model.lower each with torch.onnx.export and import the folder of root.onnx, upper.onnx, lower.onnx".into()))
            }
            other if REFUSED_OPS.contains(&other) => {
                return Err(what(format!(
                    "rlcnn's model has no {other}: ReLU (nn.ReLU) after each convolution's batch norm and after the hidden linear layers, 2×2 max pooling (nn.MaxPool2d(2, ceil_mode=True)); a graph with {other} computes another function"
                )))
            }
            other => {
                if layers.is_empty()
                    && !matches!(other, "Reshape" | "Unsqueeze" | "Cast" | "Flatten")
                {
                    before_first_layer.push(other.to_string());
                }
            }
        }
    }
    if !before_first_layer.is_empty() {
        notes.push(format!(
            "nodes before the first layer ({}) were not read: if they normalize the input, the file's metadata or --normalization must say how",
            before_first_layer.join(", ")
        ));
    }
    Ok(Walked {
        layers,
        convs,
        flatten,
        bn_eps,
        notes,
    })
}

/// ONNX stores epsilon as f32; 1e-5 comes back as 9.99999974e-6. The
/// shortest decimal that rounds to the same f32 is what was meant.
fn round_f32_decimal(v: f32) -> f64 {
    format!("{v}").parse().unwrap_or(v as f64)
}

fn recurrent(
    node: &NodeProto,
    cell: RecurrentCell,
    w: Tensor,
    r: Tensor,
    b: Option<Tensor>,
) -> std::result::Result<FoundLayer, String> {
    let direction = attr(node, "direction")
        .map(|a| String::from_utf8_lossy(&a.s).into_owned())
        .unwrap_or_else(|| "forward".into());
    let dirs = match direction.as_str() {
        "forward" => 1,
        "bidirectional" => 2,
        other => {
            return Err(format!(
                "direction {other:?}; rlcnn's layers run forward or bidirectional"
            ))
        }
    };
    if cell == RecurrentCell::Gru && attr(node, "linear_before_reset").map_or(0, |a| a.i) != 1 {
        return Err("linear_before_reset = 0: that GRU applies its reset gate before the recurrent product, unlike PyTorch's (and rlcnn's); export with linear_before_reset = 1".into());
    }
    if attr(node, "activations").is_some() || attr(node, "clip").is_some() {
        return Err("custom activations or clipping; rlcnn's cells use the defaults".into());
    }
    if attr(node, "layout").is_some_and(|a| a.i != 0) {
        return Err("layout = 1 (batch-major); rlcnn reads the time-major layout (0)".into());
    }
    if w.shape.len() != 3 || r.shape.len() != 3 || w.shape[0] != dirs || r.shape[0] != dirs {
        return Err(format!(
            "W {:?} and R {:?} do not hold {dirs} direction(s)",
            w.shape, r.shape
        ));
    }
    let rows = w.shape[1];
    let input = w.shape[2];
    let hidden = r.shape[2];
    if rows != cell.gates() * hidden || r.shape[1] != rows {
        return Err(format!(
            "W {:?} and R {:?} are not a {cell}'s gates",
            w.shape, r.shape
        ));
    }
    let b = b.unwrap_or(Tensor {
        shape: vec![dirs, 2 * rows],
        data: vec![0.0; dirs * 2 * rows],
    });
    if b.data.len() != dirs * 2 * rows {
        return Err(format!(
            "B of shape {:?}, expected [{dirs}, {}]",
            b.shape,
            2 * rows
        ));
    }
    let order = gates::onnx_to_pytorch(cell);
    let directions = (0..dirs)
        .map(|d| {
            fn slice(t: &Tensor, d: usize, per_dir: usize) -> &[f32] {
                &t.data[d * per_dir..(d + 1) * per_dir]
            }
            let w_ih = gates::reorder(slice(&w, d, rows * input), hidden * input, order);
            let w_hh = gates::reorder(slice(&r, d, rows * hidden), hidden * hidden, order);
            let bias = slice(&b, d, 2 * rows);
            let b_ih = gates::reorder(&bias[..rows], hidden, order);
            let b_hh = gates::reorder(&bias[rows..], hidden, order);
            [
                Tensor {
                    shape: vec![rows, input],
                    data: w_ih,
                },
                Tensor {
                    shape: vec![rows, hidden],
                    data: w_hh,
                },
                Tensor {
                    shape: vec![rows],
                    data: b_ih,
                },
                Tensor {
                    shape: vec![rows],
                    data: b_hh,
                },
            ]
        })
        .collect();
    Ok(FoundLayer::Recurrent { cell, directions })
}

/// Ops that change what a layer computes in a way rlcnn's model never
/// does: other activations, other pooling, other normalizations.
const REFUSED_OPS: &[&str] = &[
    "LeakyRelu",
    "PRelu",
    "Elu",
    "Selu",
    "Celu",
    "Gelu",
    "Tanh",
    "HardSigmoid",
    "HardSwish",
    "Softplus",
    "Softsign",
    "ThresholdedRelu",
    "Mish",
    "Clip",
    "AveragePool",
    "GlobalAveragePool",
    "GlobalMaxPool",
    "LpPool",
    "LayerNormalization",
    "InstanceNormalization",
    "GroupNormalization",
    "LRN",
    "ConvTranspose",
];

fn describe(node: &NodeProto) -> String {
    format!("`{}` ({})", node.name, node.op_type)
}

/// An error when a layer comes before the ReLU the previous layer's output
/// needs.
fn no_relu_missing(
    awaiting: &mut Option<String>,
    node: &NodeProto,
) -> std::result::Result<(), String> {
    match awaiting.take() {
        // A convolution after the last linear layer: the next stage of a
        // whole model in one graph, which the naming refuses with a hint.
        Some(before) if node.op_type == "Conv" && !before.contains("(Conv)") && !before.contains("(BatchNormalization)") => Ok(()),
        Some(before) => Err(format!(
            "follows {before} without a ReLU between them; rlcnn's model has nn.ReLU after each convolution's batch norm and after each linear layer but the last, so this graph computes another function (node `{}` is the next layer)",
            node.name
        )),
        None => Ok(()),
    }
}

fn attr<'a>(node: &'a NodeProto, name: &str) -> Option<&'a AttributeProto> {
    node.attribute.iter().find(|a| a.name == name)
}

fn check_ints(node: &NodeProto, name: &str, want: &[i64]) -> std::result::Result<(), String> {
    match attr(node, name) {
        Some(a) if a.ints != want => Err(format!("{name} {:?}, expected {want:?}", a.ints)),
        _ => Ok(()),
    }
}

//! Lowering a model's stages to ONNX graphs (opset 17), one file per stage.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use prost::Message;

use super::proto::{
    attribute_type, data_type, AttributeProto, Dimension, DimensionValue, GraphProto, ModelProto,
    NodeProto, OperatorSetIdProto, StringStringEntryProto, TensorProto, TensorShapeProto,
    TypeProto, TypeProtoTensor, ValueInfoProto,
};
use super::{gates, meta_keys, INPUT_NAME, LOGITS_NAME, OPSET, PROBABILITIES_NAME};
use crate::core::layout::Layout;
use crate::core::model::{
    recurrent_tensor_names, Activation, Layer, Shape, Stage, AXES, BATCH_NORM_TENSORS,
    WINDOW_SAMPLES,
};
use crate::core::weights::{
    flatten_site, reorder_flattened_columns, FlattenOrder, ModelWeights, Normalization,
};
use crate::error::{Error, Result};

/// How [`export_onnx`] writes the graphs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExportOptions {
    /// The order the first dense layer reads the flattened conv features in:
    /// [`FlattenOrder::Chw`] flattens the NCHW map as PyTorch does;
    /// [`FlattenOrder::Hwc`] transposes it to NHWC first, as Keras does, and
    /// stores `fc1` with its columns in that order.
    pub flatten: FlattenOrder,
    /// `true`: the graph takes windows in recorded units and normalizes them
    /// itself (Sub/Div, or ReduceMin/ReduceMax for `window-minmax`);
    /// `false`: it takes normalized windows and the normalization is only
    /// recorded in the metadata. Recorded in the metadata either way.
    pub normalization_in_graph: bool,
    /// `true`: each batch norm is folded into the convolution before it
    /// (weights and bias rescaled in f64), as deployment runtimes prefer;
    /// `false`: BatchNormalization nodes, so the file imports back with
    /// byte-identical tensors.
    pub fold_batch_norm: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            flatten: FlattenOrder::Chw,
            normalization_in_graph: true,
            fold_batch_norm: false,
        }
    }
}

/// Writes each stage of `weights` as an ONNX model under `dir` (created if
/// missing): `root.onnx`, and for RL-CNN one file per leaf, `upper.onnx`
/// and `lower.onnx` for two groups, `leaf1.onnx` … for more.
/// Each takes `window` `[batch, 400, 6]` (f32) and gives `logits` and
/// `probabilities` `[batch, outputs]`. Returns the files written; an existing
/// file is replaced only through a temporary file renamed when whole.
pub fn export_onnx(
    weights: &ModelWeights,
    dir: &Path,
    options: ExportOptions,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut written = Vec::new();
    for stage in weights.model.stages() {
        let model = stage_model(weights, stage, options);
        let path = dir.join(format!("{}.onnx", stage.name));
        crate::core::files::PendingFile::create(&path)?
            .write_all_and_commit(&model.encode_to_vec())?;
        written.push(path);
    }
    Ok(written)
}

/// One stage as an ONNX model, in memory.
pub fn stage_model(weights: &ModelWeights, stage: &Stage, options: ExportOptions) -> ModelProto {
    let mut g = GraphBuilder::default();
    let mut x = INPUT_NAME.to_string();
    if options.normalization_in_graph {
        x = g.normalization(&x, &weights.metadata.normalization);
    }
    let tensor = |layer: &str, t: &str| weights.tensor(&format!("{}.{layer}.{t}", stage.name));
    let shapes = stage.shapes().expect("validated model");
    let flatten = flatten_site(stage);
    let mut shape = Shape::Map(stage.input);
    let mut outputs_len = 0;
    let mut logits = None;
    // The CNN input: [N, 400, 6] is [N, 1, 400, 6] in memory.
    if matches!(stage.layers.first(), Some(Layer::Conv2d(_))) {
        let dims = g.int64s(&[-1, 1, WINDOW_SAMPLES as i64, AXES as i64]);
        x = g.node("Reshape", &[&x, &dims], vec![]);
    }
    for (i, layer) in stage.layers.iter().enumerate() {
        match layer {
            Layer::Conv2d(c) => {
                let (weight, bias) = (tensor(&c.name, "weight"), tensor(&c.name, "bias"));
                let (w, b) = match stage.layers.get(i + 1) {
                    Some(Layer::BatchNorm(bn)) if options.fold_batch_norm => {
                        let [gamma, beta, mean, var] =
                            BATCH_NORM_TENSORS.map(|t| &tensor(&bn.name, t).data);
                        let (w, b) = fold_into_conv(
                            weight,
                            bias,
                            [gamma, beta, mean, var],
                            weights.metadata.bn_eps,
                        );
                        (
                            g.initializer_data(&format!("{}.weight", c.name), &weight.shape, &w),
                            g.initializer_data(&format!("{}.bias", c.name), &bias.shape, &b),
                        )
                    }
                    _ => (
                        g.initializer(&format!("{}.weight", c.name), weight),
                        g.initializer(&format!("{}.bias", c.name), bias),
                    ),
                };
                let (k, p) = (c.kernel as i64, c.padding as i64);
                x = g.node(
                    "Conv",
                    &[&x, &w, &b],
                    vec![
                        ints("kernel_shape", &[k, k]),
                        ints("pads", &[p, p, p, p]),
                        ints("strides", &[1, 1]),
                    ],
                );
            }
            Layer::BatchNorm(_) if options.fold_batch_norm => {}
            Layer::BatchNorm(bn) => {
                let [scale, bias, mean, var] = BATCH_NORM_TENSORS
                    .map(|t| g.initializer(&format!("{}.{t}", bn.name), tensor(&bn.name, t)));
                x = g.node(
                    "BatchNormalization",
                    &[&x, &scale, &bias, &mean, &var],
                    vec![float("epsilon", weights.metadata.bn_eps as f32)],
                );
            }
            Layer::Relu => x = g.node("Relu", &[&x], vec![]),
            Layer::MaxPool(pool) => {
                let Shape::Map(m) = shape else {
                    unreachable!("pooling takes a map (validated)")
                };
                let Shape::Map(out) = shapes[i] else {
                    unreachable!("pooling gives a map")
                };
                let (h0, w0) = pool.padding_before(m);
                let end = |len_in: usize, len_out: usize, before: usize| {
                    ((len_out - 1) * pool.stride + pool.size - len_in - before) as i64
                };
                let (h1, w1) = (end(m.height, out.height, h0), end(m.width, out.width, w0));
                let (s, k) = (pool.stride as i64, pool.size as i64);
                // Padded cells are -inf in ONNX's MaxPool: they never win,
                // as in TensorFlow's 'same' pooling.
                x = g.node(
                    "MaxPool",
                    &[&x],
                    vec![
                        ints("kernel_shape", &[k, k]),
                        ints("strides", &[s, s]),
                        ints("pads", &[h0 as i64, w0 as i64, h1, w1]),
                    ],
                );
            }
            Layer::Dropout { .. } => {}
            Layer::Flatten => {
                if options.flatten == FlattenOrder::Hwc {
                    x = g.node("Transpose", &[&x], vec![ints("perm", &[0, 2, 3, 1])]);
                }
                x = g.node("Flatten", &[&x], vec![int("axis", 1)]);
            }
            Layer::Dense(d) => {
                let weight = tensor(&d.name, "weight");
                let reordered;
                let weight = match &flatten {
                    Some((map, dense))
                        if dense == &d.name && options.flatten == FlattenOrder::Hwc =>
                    {
                        reordered =
                            reorder_flattened_columns(&weight.data, *map, FlattenOrder::Chw);
                        &reordered[..]
                    }
                    _ => &weight.data[..],
                };
                let w = g.initializer_data(&format!("{}.weight", d.name), &weight_shape(d), weight);
                let b = g.initializer(&format!("{}.bias", d.name), tensor(&d.name, "bias"));
                x = g.node("Gemm", &[&x, &w, &b], vec![int("transB", 1)]);
                outputs_len = d.out_features;
                match d.activation {
                    Activation::Identity => {}
                    Activation::Relu => x = g.node("Relu", &[&x], vec![]),
                    Activation::Sigmoid => {
                        logits = Some(x.clone());
                        x = g.node("Sigmoid", &[&x], vec![]);
                    }
                    Activation::Softmax => {
                        logits = Some(x.clone());
                        x = g.node("Softmax", &[&x], vec![int("axis", -1)]);
                    }
                }
            }
            Layer::Recurrent(r) => {
                // ONNX's recurrent ops are time-major: [400, N, 6].
                let seq = g.node("Transpose", &[&x], vec![ints("perm", &[1, 0, 2])]);
                let order = gates::pytorch_to_onnx(r.cell);
                let rows = r.gate_rows();
                let (mut w, mut rr, mut bias) = (Vec::new(), Vec::new(), Vec::new());
                for &reverse in r.directions() {
                    let [w_ih, w_hh, b_ih, b_hh] =
                        recurrent_tensor_names(reverse).map(|t| tensor(&r.name, &t));
                    w.extend(gates::reorder(&w_ih.data, r.hidden * r.input_size, order));
                    rr.extend(gates::reorder(&w_hh.data, r.hidden * r.hidden, order));
                    bias.extend(gates::reorder(&b_ih.data, r.hidden, order));
                    bias.extend(gates::reorder(&b_hh.data, r.hidden, order));
                }
                let d = r.directions().len();
                let w = g.initializer_data(&format!("{}.W", r.name), &[d, rows, r.input_size], &w);
                let rr = g.initializer_data(&format!("{}.R", r.name), &[d, rows, r.hidden], &rr);
                let b = g.initializer_data(&format!("{}.B", r.name), &[d, 2 * rows], &bias);
                let mut attrs = vec![
                    int("hidden_size", r.hidden as i64),
                    string(
                        "direction",
                        if r.bidirectional {
                            "bidirectional"
                        } else {
                            "forward"
                        },
                    ),
                ];
                let op = match r.cell {
                    crate::core::model::RecurrentCell::Lstm => "LSTM",
                    crate::core::model::RecurrentCell::Gru => {
                        // PyTorch's GRU applies the reset gate after the
                        // recurrent matrix product.
                        attrs.push(int("linear_before_reset", 1));
                        "GRU"
                    }
                };
                // Outputs Y (unused, left unnamed) and Y_h [D, N, H].
                let y_h = g.fresh("Y_h");
                g.nodes.push(NodeProto {
                    input: vec![seq, w, rr, b],
                    output: vec![String::new(), y_h.clone()],
                    name: format!("{}_{op}", r.name),
                    op_type: op.into(),
                    attribute: attrs,
                    ..Default::default()
                });
                // [D, N, H] → [N, D, H] → [N, D·H]: forward state first.
                let t = g.node("Transpose", &[&y_h], vec![ints("perm", &[1, 0, 2])]);
                x = g.node("Flatten", &[&t], vec![int("axis", 1)]);
            }
        }
        shape = shapes[i];
    }
    let logits = logits.expect("every stage ends in a sigmoid or softmax head (validated)");
    g.rename_output(&logits, LOGITS_NAME);
    g.rename_output(&x, PROBABILITIES_NAME);
    let graph = GraphProto {
        node: g.nodes,
        name: format!("rlcnn_{}_{}", weights.model.architecture.as_str(), stage.name),
        initializer: g.initializers,
        input: vec![value_info(INPUT_NAME, WINDOW_SAMPLES, AXES)],
        output: vec![
            value_info_2d(LOGITS_NAME, outputs_len),
            value_info_2d(PROBABILITIES_NAME, outputs_len),
        ],
        doc_string: format!(
            "rlcnn {} stage `{}`: window [batch, 400, 6] ({}) → logits and probabilities [batch, {outputs_len}]{}",
            weights.model.architecture.paper_name(),
            stage.name,
            if options.normalization_in_graph {
                "recorded units; the graph normalizes"
            } else {
                "normalized as the metadata says"
            },
            layout_note(weights, stage)
        ),
    };
    ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "rlcnn".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        metadata_props: metadata_props(weights, stage, options),
        ..Default::default()
    }
}

/// A convolution followed by an eval-mode batch norm, as one convolution:
/// each output channel's kernel and bias scaled by `gamma / sqrt(var + eps)`
/// and shifted by `beta - mean · scale`, in f64.
fn fold_into_conv(
    weight: &crate::core::weights::Tensor,
    bias: &crate::core::weights::Tensor,
    [gamma, beta, mean, var]: [&Vec<f32>; 4],
    eps: f64,
) -> (Vec<f32>, Vec<f32>) {
    let out_channels = bias.data.len();
    let per_channel = weight.data.len() / out_channels;
    let scale: Vec<f64> = (0..out_channels)
        .map(|o| gamma[o] as f64 / (var[o] as f64 + eps).sqrt())
        .collect();
    let w = weight
        .data
        .chunks_exact(per_channel)
        .zip(&scale)
        .flat_map(|(k, s)| k.iter().map(move |v| (*v as f64 * s) as f32))
        .collect();
    let b = (0..out_channels)
        .map(|o| ((bias.data[o] as f64 - mean[o] as f64) * scale[o] + beta[o] as f64) as f32)
        .collect();
    (w, b)
}

fn weight_shape(d: &crate::core::model::Dense) -> [usize; 2] {
    [d.out_features, d.in_features]
}

/// What each of `stage`'s outputs is, by the layout's names: the root of a
/// two-group RL-CNN gives P(first group); one over more groups a
/// probability per group; a leaf one per region of its group; a
/// single-stage model one per region of the face.
pub fn output_names(weights: &ModelWeights, stage: &Stage) -> Vec<String> {
    let layout = &weights.metadata.layout;
    let model = &weights.model;
    let owned = |names: Vec<&str>| names.into_iter().map(str::to_string).collect();
    if model.leaves.is_empty() {
        return owned(layout.region_names());
    }
    match model.leaves.iter().position(|l| l.name == stage.name) {
        Some(g) => layout
            .groups
            .get(g)
            .map(|group| group.regions.iter().map(|r| r.name.clone()).collect())
            .unwrap_or_default(),
        None if layout.group_count() == 2 => owned(layout.group_names()[..1].to_vec()),
        None => owned(layout.group_names()),
    }
}

/// For a layout other than the paper's (whose files stay as they were):
/// what the outputs are, and how a root over three or more groups routes.
fn layout_note(weights: &ModelWeights, stage: &Stage) -> String {
    if weights.metadata.layout == Layout::paper() {
        return String::new();
    }
    let names = output_names(weights, stage).join(", ");
    let model = &weights.model;
    let routing = if stage.name == model.root.name && model.leaves.len() > 2 {
        "; the leaf of the most probable group runs (argmax, the first on ties)"
    } else if stage.name == model.root.name && model.leaves.len() == 2 {
        "; the first group's leaf runs when it is at least 0.5"
    } else {
        ""
    };
    let what = if stage.name == model.root.name && model.leaves.len() == 2 {
        format!("P({names})")
    } else {
        names
    };
    format!(
        " ({what} of layout `{}`{routing})",
        weights.metadata.layout.name
    )
}

/// The weights' metadata with the graph's own facts: which stage, in which
/// flatten order, and whether the graph normalizes; for a layout other
/// than the paper's, what the outputs are.
fn metadata_props(
    weights: &ModelWeights,
    stage: &Stage,
    options: ExportOptions,
) -> Vec<StringStringEntryProto> {
    let mut map: BTreeMap<String, String> = weights.metadata.to_map();
    let flatten = match options.flatten {
        FlattenOrder::Chw => "chw",
        FlattenOrder::Hwc => "hwc",
    };
    map.insert(crate::core::weights::keys::FLATTEN.into(), flatten.into());
    map.insert(meta_keys::STAGE.into(), stage.name.clone());
    map.insert(
        meta_keys::NORMALIZATION_IN_GRAPH.into(),
        options.normalization_in_graph.to_string(),
    );
    if weights.metadata.layout != Layout::paper() {
        map.insert(
            meta_keys::OUTPUTS.into(),
            output_names(weights, stage).join(","),
        );
    }
    map.into_iter()
        .map(|(key, value)| StringStringEntryProto { key, value })
        .collect()
}

fn value_info(name: &str, steps: usize, axes: usize) -> ValueInfoProto {
    tensor_value_info(
        name,
        vec![
            dim_param("batch"),
            dim_value(steps as i64),
            dim_value(axes as i64),
        ],
    )
}

fn value_info_2d(name: &str, outputs: usize) -> ValueInfoProto {
    tensor_value_info(name, vec![dim_param("batch"), dim_value(outputs as i64)])
}

fn tensor_value_info(name: &str, dim: Vec<Dimension>) -> ValueInfoProto {
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TypeProtoTensor {
                elem_type: data_type::FLOAT,
                shape: Some(TensorShapeProto { dim }),
            }),
        }),
        doc_string: String::new(),
    }
}

fn dim_param(name: &str) -> Dimension {
    Dimension {
        value: Some(DimensionValue::DimParam(name.into())),
    }
}

fn dim_value(v: i64) -> Dimension {
    Dimension {
        value: Some(DimensionValue::DimValue(v)),
    }
}

fn int(name: &str, i: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_type::INT,
        i,
        ..Default::default()
    }
}

fn ints(name: &str, ints: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_type::INTS,
        ints: ints.to_vec(),
        ..Default::default()
    }
}

fn float(name: &str, f: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_type::FLOAT,
        f,
        ..Default::default()
    }
}

fn string(name: &str, s: &str) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_type::STRING,
        s: s.as_bytes().to_vec(),
        ..Default::default()
    }
}

/// Nodes and initializers of one graph, with unique value names.
#[derive(Default)]
struct GraphBuilder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    next: usize,
}

impl GraphBuilder {
    fn fresh(&mut self, what: &str) -> String {
        self.next += 1;
        format!("{what}_{}", self.next)
    }

    /// Appends a node with one output and returns that output's name.
    fn node(&mut self, op: &str, inputs: &[&str], attribute: Vec<AttributeProto>) -> String {
        let out = self.fresh(op);
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            name: out.clone(),
            op_type: op.into(),
            attribute,
            ..Default::default()
        });
        out
    }

    fn initializer(&mut self, name: &str, t: &crate::core::weights::Tensor) -> String {
        self.initializer_data(name, &t.shape, &t.data)
    }

    fn initializer_data(&mut self, name: &str, shape: &[usize], data: &[f32]) -> String {
        self.initializers.push(TensorProto {
            dims: shape.iter().map(|&d| d as i64).collect(),
            data_type: data_type::FLOAT,
            name: name.into(),
            raw_data: bytemuck::cast_slice(data).to_vec(),
            ..Default::default()
        });
        name.into()
    }

    fn floats(&mut self, what: &str, values: &[f32]) -> String {
        let name = self.fresh(what);
        self.initializer_data(&name, &[values.len()], values)
    }

    fn int64s(&mut self, values: &[i64]) -> String {
        let name = self.fresh("shape");
        self.initializers.push(TensorProto {
            dims: vec![values.len() as i64],
            data_type: data_type::INT64,
            name: name.clone(),
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// Renames the value `from` to `to` wherever a node produces or reads it.
    fn rename_output(&mut self, from: &str, to: &str) {
        for node in &mut self.nodes {
            for v in node.output.iter_mut().chain(node.input.iter_mut()) {
                if v == from {
                    *v = to.into();
                }
            }
        }
    }

    /// The nodes that normalize a window `[N, 400, 6]` as rlcnn does.
    fn normalization(&mut self, x: &str, normalization: &Normalization) -> String {
        let as_f32 = |v: &[f64; AXES]| v.map(|v| v as f32);
        match normalization {
            Normalization::None => x.into(),
            Normalization::MinMax { min, max } => {
                let span: [f64; AXES] = std::array::from_fn(|a| max[a] - min[a]);
                let lo = self.floats("normalization_min", &as_f32(min));
                let span = self.floats("normalization_span", &as_f32(&span));
                let shifted = self.node("Sub", &[x, &lo], vec![]);
                self.node("Div", &[&shifted, &span], vec![])
            }
            Normalization::Standard { mean, std } => {
                let mean = self.floats("normalization_mean", &as_f32(mean));
                let std = self.floats("normalization_std", &as_f32(std));
                let shifted = self.node("Sub", &[x, &mean], vec![]);
                self.node("Div", &[&shifted, &std], vec![])
            }
            Normalization::WindowMinMax => {
                // Per window and axis: (x - min) / (max - min), 0 where the
                // axis is constant (Where picks 0 over the 0/0 there).
                let keep = || vec![ints("axes", &[1]), int("keepdims", 1)];
                let lo = self.node("ReduceMin", &[x], keep());
                let hi = self.node("ReduceMax", &[x], keep());
                let span = self.node("Sub", &[&hi, &lo], vec![]);
                let shifted = self.node("Sub", &[x, &lo], vec![]);
                let scaled = self.node("Div", &[&shifted, &span], vec![]);
                let zero = self.floats("zero", &[0.0]);
                let varies = self.node("Greater", &[&span, &zero], vec![]);
                self.node("Where", &[&varies, &scaled, &zero], vec![])
            }
        }
    }
}

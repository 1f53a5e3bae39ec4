//! Keras 3 weights, from the safetensors dump `tools/keras_weights.py`
//! writes of a `.weights.h5` or `.keras` file: each HDF5 dataset under its
//! path (`root/layers/conv2d/vars/0`), with `source: keras` and the batch
//! norms' epsilon (`bn_eps`) when the file has a config (a `.keras` file).
//!
//! Layers are told apart by their variables, not their names: a 4-D kernel
//! and a bias is a convolution (HWIO, transposed to OIHW), four vectors a
//! batch norm (gamma, beta, moving mean, moving variance), a 2-D kernel and
//! a bias a dense layer (`[in, out]`, transposed), a `cell` with kernel,
//! recurrent kernel and bias an LSTM or GRU (gates reordered to PyTorch's),
//! `forward_layer` and `backward_layer` a bidirectional one. Keras' Flatten
//! reads NHWC maps, so `fc1` is in `hwc` order.

use std::collections::BTreeMap;
use std::path::Path;

use super::onnx::gates;
use super::order::chain_by_shapes;
use super::structure::{architecture_of, name_stage, transpose, FoundLayer};
use super::{parse_safetensors, safetensors_f32, safetensors_metadata, ForeignModel};
use crate::core::model::RecurrentCell;
use crate::core::weights::{FlattenOrder, Tensor};
use crate::error::{Error, Result};

/// Metadata key the dump carries: `keras`.
pub const SOURCE_KEY: &str = "source";

pub(super) fn is_keras_dump(bytes: &[u8], origin: &Path) -> Result<bool> {
    let meta = safetensors_metadata(bytes, origin)?;
    if meta.get(SOURCE_KEY).map(String::as_str) == Some("keras") {
        return Ok(true);
    }
    let st = parse_safetensors(bytes, origin)?;
    Ok(st.names().iter().any(|n| n.contains("/vars/")))
}

pub(super) fn read(bytes: &[u8], origin: &Path) -> Result<ForeignModel> {
    let st = parse_safetensors(bytes, origin)?;
    let metadata = safetensors_metadata(bytes, origin)?;
    let all = safetensors_f32(&st, origin)?;
    let bad = |reason: String| Error::input(origin, reason);

    // stage → top-level layer name → (path below the layer → vars by index).
    type Vars = BTreeMap<usize, Tensor>;
    let mut stages: BTreeMap<String, BTreeMap<String, BTreeMap<String, Vars>>> = BTreeMap::new();
    let mut notes = Vec::new();
    for (name, t) in all {
        let (stage, rest) = match name.split_once("/layers/") {
            Some((stage, rest)) => (stage.to_string(), rest.to_string()),
            None => match name.strip_prefix("layers/") {
                Some(rest) => ("root".to_string(), rest.to_string()),
                None => {
                    notes.push(format!("`{name}` left out (not a layer's variable)"));
                    continue;
                }
            },
        };
        let Some((path, index)) = rest.rsplit_once("/vars/") else {
            notes.push(format!("`{name}` left out (not a layer's variable)"));
            continue;
        };
        let index: usize = index.parse().map_err(|_| {
            bad(format!(
                "`{name}`: variable index {index:?} is not a number"
            ))
        })?;
        let (layer, sub) = path.split_once('/').unwrap_or((path, ""));
        stages
            .entry(stage)
            .or_default()
            .entry(layer.to_string())
            .or_default()
            .entry(sub.to_string())
            .or_default()
            .insert(index, t);
    }

    let mut kinds = BTreeMap::new();
    let mut tensors = BTreeMap::new();
    let mut folded_batch_norms = Vec::new();
    for (stage, layers) in stages {
        let order = layer_order(&layers);
        let mut found = Vec::new();
        let mut names = Vec::new();
        for layer_name in order {
            let groups = &layers[&layer_name];
            let found_layer = classify(&layer_name, groups)
                .map_err(|e| bad(format!("stage `{stage}`, layer `{layer_name}`: {e}")))?;
            if let Some(l) = found_layer {
                found.push(l);
                names.push(format!("{stage}/layers/{layer_name}"));
            }
        }
        // The names' numbers are Keras' order; the shapes prove it, and
        // win where a hand-made or renamed dump disagrees.
        chain_by_shapes(&stage, &mut found, &names).map_err(bad)?;
        let named = name_stage(&stage, found).map_err(|e| bad(format!("stage `{stage}`: {e}")))?;
        kinds.insert(stage, named.kind);
        tensors.extend(named.tensors);
        folded_batch_norms.extend(named.folded_batch_norms);
    }
    let architecture = architecture_of(&kinds).map_err(bad)?;
    let bn_eps = metadata
        .get(crate::core::weights::keys::BN_EPS)
        .and_then(|v| v.parse().ok());
    Ok(ForeignModel {
        source_format: "keras",
        files: vec![origin.to_path_buf()],
        architecture: Some(architecture),
        tensors,
        flatten: Some(FlattenOrder::Hwc),
        bn_eps,
        metadata: BTreeMap::new(),
        notes,
        folded_batch_norms,
        source_names: BTreeMap::new(),
    })
}

/// The stage's layers in model order. Keras 3 names each layer's group in
/// the weights file after its class and its place among the model's layers
/// of that class (`dense`, `dense_1`, … `dense_10`), whatever the layer's own
/// name: ordered by class and number, each class's layers are in model
/// order, which is all the naming needs.
fn layer_order<V>(layers: &BTreeMap<String, V>) -> Vec<String> {
    let mut names: Vec<String> = layers.keys().cloned().collect();
    names.sort_by_key(|n| natural_key(n));
    names
}

fn natural_key(name: &str) -> (String, u64) {
    match name.rsplit_once('_') {
        Some((base, n)) if n.chars().all(|c| c.is_ascii_digit()) && !n.is_empty() => {
            (base.to_string(), n.parse::<u64>().unwrap_or(0) + 1)
        }
        _ => (name.to_string(), 0),
    }
}

/// What one Keras layer is, from its variables; `None` for a layer without
/// any (ReLU, pooling, flatten, dropout).
fn classify(
    layer: &str,
    groups: &BTreeMap<String, BTreeMap<usize, Tensor>>,
) -> std::result::Result<Option<FoundLayer>, String> {
    let vars = |sub: &str| -> Vec<&Tensor> {
        groups
            .get(sub)
            .map(|v| v.values().collect())
            .unwrap_or_default()
    };
    if groups.contains_key("forward_layer/cell") || groups.contains_key("backward_layer/cell") {
        let (cell, forward) = recurrent(&vars("forward_layer/cell"))?;
        let (back_cell, backward) = recurrent(&vars("backward_layer/cell"))?;
        if back_cell != cell {
            return Err("forward and backward layers are different cells".into());
        }
        return Ok(Some(FoundLayer::Recurrent {
            cell,
            directions: vec![forward, backward],
        }));
    }
    if groups.contains_key("cell") {
        let (cell, forward) = recurrent(&vars("cell"))?;
        return Ok(Some(FoundLayer::Recurrent {
            cell,
            directions: vec![forward],
        }));
    }
    let own = vars("");
    let ranks: Vec<usize> = own.iter().map(|t| t.shape.len()).collect();
    match ranks.as_slice() {
        [] => Ok(None),
        [4, 1] => {
            // HWIO → OIHW.
            let k = own[0];
            let (h, w, i, o) = (k.shape[0], k.shape[1], k.shape[2], k.shape[3]);
            let mut data = vec![0.0; k.data.len()];
            for y in 0..h {
                for x in 0..w {
                    for ci in 0..i {
                        for co in 0..o {
                            data[((co * i + ci) * h + y) * w + x] =
                                k.data[((y * w + x) * i + ci) * o + co];
                        }
                    }
                }
            }
            Ok(Some(FoundLayer::Conv {
                weight: Tensor {
                    shape: vec![o, i, h, w],
                    data,
                },
                bias: own[1].clone(),
            }))
        }
        [1, 1, 1, 1] => Ok(Some(FoundLayer::BatchNorm([
            own[0].clone(),
            own[1].clone(),
            own[2].clone(),
            own[3].clone(),
        ]))),
        [2, 1] => Ok(Some(FoundLayer::Dense {
            weight: transpose(own[0]),
            bias: own[1].clone(),
        })),
        other => Err(format!(
            "{} variable(s) of rank {other:?}: not a convolution, batch norm, dense or recurrent layer{}",
            other.len(),
            if layer.contains("batch_normalization") {
                " (a batch norm with center=False or scale=False has fewer than 4 variables; rlcnn needs all four)"
            } else {
                ""
            }
        )),
    }
}

/// One direction of a Keras LSTM/GRU cell (kernel `[in, G·H]`, recurrent
/// kernel `[H, G·H]`, bias) as PyTorch's four tensors.
fn recurrent(vars: &[&Tensor]) -> std::result::Result<(RecurrentCell, [Tensor; 4]), String> {
    let [kernel, recurrent_kernel, bias] = vars else {
        return Err(format!(
            "a recurrent cell with {} variable(s), expected kernel, recurrent kernel and bias (use_bias=True)",
            vars.len()
        ));
    };
    if kernel.shape.len() != 2 || recurrent_kernel.shape.len() != 2 {
        return Err("recurrent kernels must be 2-D".into());
    }
    let hidden = recurrent_kernel.shape[0];
    let rows = recurrent_kernel.shape[1];
    let cell = match rows / hidden.max(1) {
        4 if rows == 4 * hidden => RecurrentCell::Lstm,
        3 if rows == 3 * hidden => RecurrentCell::Gru,
        _ => {
            return Err(format!(
                "recurrent kernel {:?} is neither an LSTM's [H, 4H] nor a GRU's [H, 3H]",
                recurrent_kernel.shape
            ))
        }
    };
    if kernel.shape[1] != rows {
        return Err(format!(
            "kernel {:?} and recurrent kernel {:?} disagree on the gate rows",
            kernel.shape, recurrent_kernel.shape
        ));
    }
    let order = gates::keras_to_pytorch(cell);
    let input = kernel.shape[0];
    let w_ih = transpose(kernel);
    let w_hh = transpose(recurrent_kernel);
    let gate_rows = |t: &Tensor, per_row: usize| Tensor {
        shape: t.shape.clone(),
        data: gates::reorder(&t.data, hidden * per_row, order),
    };
    let vector = |data: &[f32]| Tensor {
        shape: vec![rows],
        data: gates::reorder(data, hidden, order),
    };
    let (b_ih, b_hh) = match (cell, bias.shape.as_slice()) {
        (RecurrentCell::Lstm, [n]) if *n == rows => (vector(&bias.data), vector(&vec![0.0; rows])),
        (RecurrentCell::Gru, [2, n]) if *n == rows => {
            (vector(&bias.data[..rows]), vector(&bias.data[rows..]))
        }
        (RecurrentCell::Gru, [n]) if *n == rows => {
            return Err("a GRU with reset_after=False: its reset gate acts before the recurrent product, unlike PyTorch's and rlcnn's GRU; train with reset_after=True (Keras 3's default)".into())
        }
        (_, shape) => return Err(format!("recurrent bias of shape {shape:?} does not fit {rows} gate rows")),
    };
    Ok((
        cell,
        [
            gate_rows(&w_ih, input),
            gate_rows(&w_hh, hidden),
            b_ih,
            b_hh,
        ],
    ))
}

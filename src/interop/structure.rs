//! Naming a stage's layers by their place in the network, not by the names
//! another framework gave them: the ONNX and Keras readers list the layers
//! they find, in order, already in PyTorch's layouts; this names them
//! (`conv1`, `bn2`, `fc1`, `rnn`, …) and tells the architecture.

use std::collections::BTreeMap;

use crate::core::model::{recurrent_tensor_names, Architecture, RecurrentCell, BATCH_NORM_TENSORS};
use crate::core::weights::Tensor;

/// One layer found in a foreign model, in PyTorch's layouts.
#[derive(Clone, Debug)]
pub enum FoundLayer {
    /// A convolution: weight `[out, in, kh, kw]`, bias `[out]`.
    Conv { weight: Tensor, bias: Tensor },
    /// A batch norm: gamma, beta, running mean, running variance.
    BatchNorm([Tensor; 4]),
    /// A dense layer: weight `[out, in]`, bias `[out]`.
    Dense { weight: Tensor, bias: Tensor },
    /// A recurrent layer: per direction (forward first) PyTorch's
    /// `weight_ih`, `weight_hh`, `bias_ih`, `bias_hh`.
    Recurrent {
        cell: RecurrentCell,
        directions: Vec<[Tensor; 4]>,
    },
}

/// What one stage's layers make, with the number of its outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StageKind {
    /// RL-CNN's root: two convs with batch norms, three dense layers ending
    /// in one output (two groups; or two softmax units) or one per group.
    RlCnnRoot {
        /// The last dense layer's outputs.
        outputs: usize,
    },
    /// Two convs (with batch norms or not) and two dense layers: an RL-CNN
    /// leaf over its group's regions, or a whole BN-DCNN / DCNN (as the
    /// root) over every region.
    Cnn {
        /// Whether the convolutions have batch norms.
        batch_norm: bool,
        /// The last dense layer's outputs (regions).
        outputs: usize,
    },
    /// A whole recurrent single-stage model over `outputs` regions.
    Recurrent {
        /// LSTM, GRU or their bidirectional forms.
        architecture: Architecture,
        /// The dense head's outputs (regions).
        outputs: usize,
    },
}

/// Whether `name` is a stage of an RL-CNN: `root`, `upper`, `lower` (two
/// groups) or `leaf1` … `leaf16`.
pub fn is_stage_name(name: &str) -> bool {
    matches!(name, "root" | "upper" | "lower") || leaf_number(name).is_some()
}

/// `N` of a stage named `leafN` (1 ≤ N ≤ the most groups a layout has).
pub fn leaf_number(name: &str) -> Option<usize> {
    let n: usize = name.strip_prefix("leaf")?.parse().ok()?;
    let canonical = name == format!("leaf{n}");
    (canonical && (1..=crate::core::layout::MAX_GROUPS).contains(&n)).then_some(n)
}

/// The order stages are listed and read in: the root, the paper's leaves,
/// then `leaf1`, `leaf2`, … by number; other names last.
pub fn stage_order(name: &str) -> usize {
    match name {
        "root" => 0,
        "upper" => 1,
        "lower" => 2,
        other => leaf_number(other).map_or(usize::MAX, |n| 2 + n),
    }
}

/// A stage named: its kind, its tensors under the stage prefix, and the
/// batch norms that were folded into the convolutions in the source (their
/// tensor prefixes, e.g. `root.bn1`), held by identity placeholders that
/// [`crate::interop::complete`] finishes once the epsilon is known.
pub struct NamedStage {
    /// What the layers make.
    pub kind: StageKind,
    /// The tensors, named.
    pub tensors: BTreeMap<String, Tensor>,
    /// Batch norms the source had folded away.
    pub folded_batch_norms: Vec<String>,
}

/// The stage's kind and its tensors named under `prefix`. RL-CNN stages
/// without batch norms (a root of three dense layers; any stage but the
/// root with two) are taken as exported with the batch norms folded into
/// the convolutions (as `torch.onnx.export` does in eval mode); a root of
/// two dense layers without them is a DCNN.
pub fn name_stage(prefix: &str, mut layers: Vec<FoundLayer>) -> Result<NamedStage, String> {
    let convs_only = layers
        .iter()
        .filter(|l| matches!(l, FoundLayer::BatchNorm(_)))
        .count()
        == 0;
    let dense_outputs: Vec<usize> = layers
        .iter()
        .filter_map(|l| match l {
            FoundLayer::Dense { weight, .. } => weight.shape.first().copied(),
            _ => None,
        })
        .collect();
    // A root may end in two softmax units instead of one sigmoid
    // (`crate::interop::complete` converts it exactly), or in one unit per
    // group; a leaf in one unit per region of its group.
    let rl_cnn_stage = match dense_outputs.as_slice() {
        [_, _, _] => true,
        [_, _] => prefix != "root",
        _ => false,
    };
    let mut folded_batch_norms = Vec::new();
    if convs_only && rl_cnn_stage {
        folded_batch_norms = insert_identity_batch_norms(&mut layers)
            .into_iter()
            .map(|i| format!("{prefix}.bn{i}"))
            .collect();
    }
    let (kind, tensors) = name_layers(prefix, layers)?;
    Ok(NamedStage {
        kind,
        tensors,
        folded_batch_norms,
    })
}

/// Puts an identity batch norm after each convolution; returns their
/// numbers (1, 2, …). The variance is set to `1 − eps` later.
pub fn insert_identity_batch_norms(layers: &mut Vec<FoundLayer>) -> Vec<usize> {
    let mut out = Vec::with_capacity(layers.len() + 2);
    let mut numbers = Vec::new();
    for layer in layers.drain(..) {
        let channels = match &layer {
            FoundLayer::Conv { bias, .. } => Some(bias.data.len()),
            _ => None,
        };
        out.push(layer);
        if let Some(n) = channels {
            let filled = |v: f32| Tensor {
                shape: vec![n],
                data: vec![v; n],
            };
            out.push(FoundLayer::BatchNorm([
                filled(1.0),
                filled(0.0),
                filled(0.0),
                filled(1.0),
            ]));
            numbers.push(numbers.len() + 1);
        }
    }
    *layers = out;
    numbers
}

fn name_layers(
    prefix: &str,
    layers: Vec<FoundLayer>,
) -> Result<(StageKind, BTreeMap<String, Tensor>), String> {
    let count = |f: fn(&FoundLayer) -> bool| layers.iter().filter(|l| f(l)).count();
    let convs = count(|l| matches!(l, FoundLayer::Conv { .. }));
    let bns = count(|l| matches!(l, FoundLayer::BatchNorm(_)));
    let denses = count(|l| matches!(l, FoundLayer::Dense { .. }));
    let recurrent = layers.iter().find_map(|l| match l {
        FoundLayer::Recurrent { cell, directions } => Some((*cell, directions.len())),
        _ => None,
    });
    let last_outputs = layers.iter().rev().find_map(|l| match l {
        FoundLayer::Dense { weight, .. } => weight.shape.first().copied(),
        _ => None,
    });
    let summary = format!(
        "{convs} convolution(s), {bns} batch norm(s), {denses} dense layer(s){}, last output {}",
        match recurrent {
            Some((cell, d)) => format!(", a {cell} with {d} direction(s)"),
            None => String::new(),
        },
        last_outputs.map_or("none".to_string(), |n| n.to_string())
    );
    let most = crate::core::layout::MAX_GROUPS * crate::core::layout::MAX_REGIONS_PER_GROUP;
    let kind = match (recurrent, convs, bns, denses, last_outputs) {
        (Some((cell, d)), 0, 0, 1, Some(outputs @ 1..)) if outputs <= most => {
            StageKind::Recurrent {
                architecture: match (cell, d) {
                    (RecurrentCell::Lstm, 1) => Architecture::Lstm,
                    (RecurrentCell::Lstm, _) => Architecture::BiLstm,
                    (RecurrentCell::Gru, 1) => Architecture::Gru,
                    (RecurrentCell::Gru, _) => Architecture::BiGru,
                },
                outputs,
            }
        }
        (None, 2, 2, 3, Some(outputs @ 1..)) if outputs <= crate::core::layout::MAX_GROUPS => {
            StageKind::RlCnnRoot { outputs }
        }
        (None, 2, 2 | 0, 2, Some(outputs @ 1..)) if outputs <= most => StageKind::Cnn {
            batch_norm: bns == 2,
            outputs,
        },
        _ => {
            let whole = convs > 2 || denses > 3;
            return Err(format!(
                "found {summary}{}: not a stage of any of rlcnn's architectures (RL-CNN root: 2 conv + 2 batch norm + 3 dense ending in 1, or one per group for 3 or more; leaf: 2 + 2 + 2 ending in its group's regions, 4 in the paper; BN-DCNN/DCNN: 2 conv (+ 2 batch norm) + 2 dense ending in the regions, 8 in the paper; LSTM/GRU (bidirectional or not) + 1 dense ending in the regions)",
                if whole {
                    " (more layers than one stage has: is this a whole RL-CNN in one graph or module? rlcnn reads one per stage: root, upper and lower, e.g. torch.onnx.export(model.root, x, \"onnx/root.onnx\") and the same for model.upper and model.lower, then import the folder)"
                } else {
                    ""
                }
            ));
        }
    };
    let recurrent_model = recurrent.is_some();
    let mut tensors = BTreeMap::new();
    let (mut conv_i, mut bn_i, mut dense_i) = (0, 0, 0);
    let mut put = |layer: &str, t: &str, v: Tensor| {
        tensors.insert(format!("{prefix}.{layer}.{t}"), v);
    };
    for layer in layers {
        match layer {
            FoundLayer::Conv { weight, bias } => {
                conv_i += 1;
                put(&format!("conv{conv_i}"), "weight", weight);
                put(&format!("conv{conv_i}"), "bias", bias);
            }
            FoundLayer::BatchNorm(ts) => {
                bn_i += 1;
                for (t, v) in BATCH_NORM_TENSORS.iter().zip(ts) {
                    put(&format!("bn{bn_i}"), t, v);
                }
            }
            FoundLayer::Dense { weight, bias } => {
                dense_i += 1;
                let name = if recurrent_model {
                    "fc".to_string()
                } else {
                    format!("fc{dense_i}")
                };
                put(&name, "weight", weight);
                put(&name, "bias", bias);
            }
            FoundLayer::Recurrent { directions, .. } => {
                for (d, ts) in directions.into_iter().enumerate() {
                    for (t, v) in recurrent_tensor_names(d == 1).iter().zip(ts) {
                        put("rnn", t, v);
                    }
                }
            }
        }
    }
    Ok((kind, tensors))
}

/// The architecture of a model whose stages are `kinds`, by prefix: an
/// RL-CNN's root with its leaves (`upper` and `lower` for two groups, or
/// `leaf1` … `leafG`, one per root output for three or more), or one
/// single-stage root.
pub fn architecture_of(kinds: &BTreeMap<String, StageKind>) -> Result<Architecture, String> {
    let get = |k: &str| kinds.get(k).copied();
    let leaves: Vec<(&String, StageKind)> = kinds
        .iter()
        .filter(|(name, _)| name.as_str() != "root")
        .map(|(name, kind)| (name, *kind))
        .collect();
    let all_leaves = leaves.iter().all(|(_, k)| {
        matches!(
            k,
            StageKind::Cnn {
                batch_norm: true,
                ..
            }
        )
    });
    let numbered: Vec<usize> = leaves.iter().filter_map(|(n, _)| leaf_number(n)).collect();
    let numbered_in_order =
        numbered.len() == leaves.len() && (1..=numbered.len()).all(|n| numbered.contains(&n));
    match (get("root"), get("upper"), get("lower")) {
        (Some(StageKind::RlCnnRoot { outputs: 1 | 2 }), Some(_), Some(_))
            if leaves.len() == 2 && all_leaves =>
        {
            Ok(Architecture::RlCnn)
        }
        (Some(StageKind::RlCnnRoot { outputs }), None, None)
            if numbered_in_order && all_leaves && leaves.len() >= 2 =>
        {
            let groups = leaves.len();
            if outputs == groups || (groups == 2 && outputs <= 2) {
                Ok(Architecture::RlCnn)
            } else {
                Err(format!(
                    "the root routes between {outputs} groups (its last layer's outputs), but there are {groups} leaves (leaf1 … leaf{groups}): an RL-CNN has one leaf per group"
                ))
            }
        }
        (Some(StageKind::Cnn { batch_norm: true, .. }), None, None) if kinds.len() == 1 => {
            Ok(Architecture::BnDcnn)
        }
        (Some(StageKind::Cnn { batch_norm: false, .. }), None, None) if kinds.len() == 1 => {
            Ok(Architecture::Dcnn)
        }
        (Some(StageKind::Recurrent { architecture, .. }), None, None) if kinds.len() == 1 => {
            Ok(architecture)
        }
        (Some(StageKind::RlCnnRoot { .. }), _, _) if leaves.is_empty() => Err(
            "the root is RL-CNN's, so the upper and lower leaves must come with it (root, upper, lower; or leaf1 … leafG for 3 or more groups): a folder of root.onnx, upper.onnx and lower.onnx, one graph per stage (torch.onnx.export(model.root, x, \"onnx/root.onnx\"), the same for model.upper and model.lower), or a state_dict with all three".into(),
        ),
        (Some(StageKind::RlCnnRoot { .. }), _, _) => Err(format!(
            "stages {:?} do not make an RL-CNN: its leaves are upper and lower (two groups) or leaf1 … leafG (one per group, numbered from 1), each 2 conv + 2 batch norm + 2 dense",
            kinds
        )),
        _ => Err(format!(
            "stages {:?} do not make a model: RL-CNN needs root, upper and lower (or leaf1 … leafG); the baselines one root",
            kinds
        )),
    }
}

/// A 2-D tensor transposed: `[a, b]` → `[b, a]`.
pub fn transpose(t: &Tensor) -> Tensor {
    let (a, b) = (t.shape[0], t.shape[1]);
    let mut data = vec![0.0; t.data.len()];
    for i in 0..a {
        for j in 0..b {
            data[j * a + i] = t.data[i * b + j];
        }
    }
    Tensor {
        shape: vec![b, a],
        data,
    }
}

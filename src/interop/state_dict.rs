//! A plain PyTorch `state_dict` in safetensors, as
//! `safetensors.torch.save_file(model.state_dict(), path)` writes it: rlcnn's
//! tensor names (README "Weights format"), no rlcnn metadata, any float type.

use std::collections::BTreeMap;
use std::path::Path;

use super::structure::{architecture_of, name_stage, FoundLayer};
use super::{parse_safetensors, safetensors_f32, safetensors_metadata, ForeignModel};
use crate::core::model::{recurrent_tensor_names, Architecture, Model, RecurrentCell};
use crate::core::weights::Tensor;
use crate::error::Result;

pub(super) fn read(bytes: &[u8], origin: &Path) -> Result<ForeignModel> {
    let st = parse_safetensors(bytes, origin)?;
    let metadata = safetensors_metadata(bytes, origin)?;
    let mut tensors = safetensors_f32(&st, origin)?;
    let mut notes = Vec::new();
    let skipped: Vec<&str> = st
        .names()
        .into_iter()
        .filter(|n| n.ends_with(".num_batches_tracked"))
        .collect();
    if !skipped.is_empty() {
        notes.push(format!(
            "{} `num_batches_tracked` counter(s) left out (training state)",
            skipped.len()
        ));
    }
    // A single-stage model saved as one module has no `root.` prefix.
    let staged = tensors.keys().any(|n| {
        ["root.", "upper.", "lower."]
            .iter()
            .any(|p| n.starts_with(p))
    });
    if !staged {
        tensors = tensors
            .into_iter()
            .map(|(n, t)| (format!("root.{n}"), t))
            .collect();
        notes.push("tensor names have no stage prefix: read as the single stage `root.`".into());
    }
    let mut architecture = infer_architecture(&tensors);
    if !has_rlcnn_names(&tensors, architecture) {
        // Not rlcnn's names (an nn.Sequential's `features.0.weight`, a
        // module's own names): map by structure when that makes a model;
        // otherwise keep the names, so validation lists what is missing.
        if let Ok((mapped, arch, mapping)) = map_by_structure(&tensors) {
            notes.push(format!(
                "tensor names are not rlcnn's; mapped by layer kind, shape and order: {}",
                mapping.join(", ")
            ));
            tensors = mapped;
            architecture = Some(arch);
        }
    }
    Ok(ForeignModel {
        source_format: "pytorch",
        files: vec![origin.to_path_buf()],
        architecture,
        tensors,
        flatten: None,
        bn_eps: None,
        metadata,
        notes,
        folded_batch_norms: Vec::new(),
    })
}

/// The architecture rlcnn's tensor names say.
fn infer_architecture(tensors: &BTreeMap<String, Tensor>) -> Option<Architecture> {
    crate::core::weights::architecture_from_names(
        tensors
            .iter()
            .map(|(n, t)| (n.as_str(), t.shape.as_slice())),
    )
}

/// Whether the tensors carry exactly the names `architecture`'s model expects.
fn has_rlcnn_names(tensors: &BTreeMap<String, Tensor>, architecture: Option<Architecture>) -> bool {
    let Some(architecture) = architecture else {
        return false;
    };
    let model = Model::new(architecture);
    let expected: Vec<String> = model
        .stages()
        .flat_map(|s| s.tensors())
        .map(|t| t.name)
        .collect();
    expected.len() == tensors.len() && expected.iter().all(|n| tensors.contains_key(n))
}

/// Module paths compared with their numbers as numbers: `features.2` before
/// `features.10`.
fn natural_key(path: &str) -> Vec<(u64, String)> {
    path.split('.')
        .map(|part| match part.parse::<u64>() {
            Ok(n) => (n, String::new()),
            Err(_) => (u64::MAX, part.to_string()),
        })
        .collect()
}

type Mapped = (BTreeMap<String, Tensor>, Architecture, Vec<String>);

/// The tensors renamed by structure: per stage (`root.`, `upper.`, `lower.`,
/// or all of them as the root), each module's tensors classified (conv:
/// 4-D weight and bias; batch norm: weight, bias, running mean and
/// variance; linear: 2-D weight and bias; LSTM/GRU: `weight_ih_l0`, …),
/// modules in path order, linear layers chained by their shapes.
fn map_by_structure(tensors: &BTreeMap<String, Tensor>) -> std::result::Result<Mapped, String> {
    let mut stages: BTreeMap<String, BTreeMap<String, BTreeMap<String, Tensor>>> = BTreeMap::new();
    for (name, t) in tensors {
        let (stage, rest) = name.split_once('.').ok_or("a tensor without a module")?;
        let (module, leaf) = rest.rsplit_once('.').unwrap_or(("", rest));
        stages
            .entry(stage.to_string())
            .or_default()
            .entry(module.to_string())
            .or_default()
            .insert(leaf.to_string(), t.clone());
    }
    let mut kinds = BTreeMap::new();
    let mut out = BTreeMap::new();
    let mut mapping = Vec::new();
    for (stage, modules) in stages {
        let mut paths: Vec<&String> = modules.keys().collect();
        paths.sort_by_key(|p| natural_key(p));
        let mut layers: Vec<(String, FoundLayer)> = Vec::new();
        for path in paths {
            let m = &modules[path];
            let get = |k: &str| m.get(k).cloned();
            let layer = if m.contains_key("weight_ih_l0") {
                let hh = &m["weight_hh_l0"];
                let cell = if hh.shape.len() == 2 && hh.shape[0] == 4 * hh.shape[1] {
                    RecurrentCell::Lstm
                } else {
                    RecurrentCell::Gru
                };
                let directions = [false, true]
                    .iter()
                    .filter(|&&reverse| m.contains_key(&recurrent_tensor_names(reverse)[0]))
                    .map(|&reverse| {
                        recurrent_tensor_names(reverse)
                            .map(|n| get(&n).ok_or(format!("`{stage}.{path}.{n}` is missing")))
                    })
                    .map(|ts| {
                        let [a, b, c, d] = ts;
                        Ok::<_, String>([a?, b?, c?, d?])
                    })
                    .collect::<std::result::Result<Vec<_>, _>>()?;
                FoundLayer::Recurrent { cell, directions }
            } else if let (Some(g), Some(b), Some(mean), Some(var)) = (
                get("weight"),
                get("bias"),
                get("running_mean"),
                get("running_var"),
            ) {
                FoundLayer::BatchNorm([g, b, mean, var])
            } else if let (Some(weight), Some(bias)) = (get("weight"), get("bias")) {
                match weight.shape.len() {
                    4 => FoundLayer::Conv { weight, bias },
                    2 => FoundLayer::Dense { weight, bias },
                    n => return Err(format!("`{stage}.{path}.weight` is {n}-D")),
                }
            } else {
                return Err(format!("module `{stage}.{path}` is no layer rlcnn knows"));
            };
            layers.push((format!("{stage}.{path}"), layer));
        }
        chain_dense_layers(&mut layers);
        let recurrent = layers
            .iter()
            .any(|(_, l)| matches!(l, FoundLayer::Recurrent { .. }));
        let (mut convs, mut bns, mut denses) = (0, 0, 0);
        for (from, layer) in &layers {
            let to = match layer {
                FoundLayer::Conv { .. } => {
                    convs += 1;
                    format!("conv{convs}")
                }
                FoundLayer::BatchNorm(_) => {
                    bns += 1;
                    format!("bn{bns}")
                }
                FoundLayer::Dense { .. } if recurrent => "fc".to_string(),
                FoundLayer::Dense { .. } => {
                    denses += 1;
                    format!("fc{denses}")
                }
                FoundLayer::Recurrent { .. } => "rnn".to_string(),
            };
            mapping.push(format!("{from} → {stage}.{to}"));
        }
        let named = name_stage(&stage, layers.into_iter().map(|(_, l)| l).collect())?;
        kinds.insert(stage, named.kind);
        out.extend(named.tensors);
    }
    let architecture = architecture_of(&kinds)?;
    Ok((out, architecture, mapping))
}

/// Orders the linear layers so each reads what the one before it gives
/// (names may sort `classifier` before `fc`), leaving everything else in
/// place; a set that does not chain is left as it was.
fn chain_dense_layers(layers: &mut [(String, FoundLayer)]) {
    let dims = |l: &FoundLayer| match l {
        FoundLayer::Dense { weight, .. } => Some((weight.shape[1], weight.shape[0])),
        _ => None,
    };
    let slots: Vec<usize> = (0..layers.len())
        .filter(|&i| dims(&layers[i].1).is_some())
        .collect();
    let denses: Vec<(usize, usize, usize)> = slots
        .iter()
        .map(|&i| {
            let (inp, out) = dims(&layers[i].1).expect("a dense slot");
            (i, inp, out)
        })
        .collect();
    // The first reads what no other linear layer writes.
    let Some(&first) = denses
        .iter()
        .find(|(_, inp, _)| !denses.iter().any(|(_, _, out)| out == inp))
    else {
        return;
    };
    let mut order = vec![first];
    while order.len() < denses.len() {
        let last_out = order.last().expect("not empty").2;
        match denses
            .iter()
            .find(|d| d.1 == last_out && !order.iter().any(|o| o.0 == d.0))
        {
            Some(&next) => order.push(next),
            None => return,
        }
    }
    let moved: Vec<(String, FoundLayer)> = order.iter().map(|d| layers[d.0].clone()).collect();
    for (slot, layer) in slots.into_iter().zip(moved) {
        layers[slot] = layer;
    }
}

//! A plain PyTorch `state_dict` in safetensors, as
//! `safetensors.torch.save_file(model.state_dict(), path)` writes it: rlcnn's
//! tensor names (docs/src/weights.md) or a module's own, no rlcnn
//! metadata, any float type.

use std::collections::BTreeMap;
use std::path::Path;

use super::order::{place, Module, Pins};
use super::structure::{architecture_of, is_stage_name, name_stage, stage_order, FoundLayer};
use super::{
    parse_safetensors, safetensors_f32, safetensors_metadata, ForeignModel, ImportOptions,
};
use crate::core::model::{recurrent_tensor_names, Architecture, Model, RecurrentCell};
use crate::core::weights::Tensor;
use crate::error::{Error, Result};

const STAGES: [&str; 3] = ["root", "upper", "lower"];

pub(super) fn read(bytes: &[u8], origin: &Path, options: &ImportOptions) -> Result<ForeignModel> {
    let st = parse_safetensors(bytes, origin)?;
    let metadata = safetensors_metadata(bytes, origin)?;
    let tensors = safetensors_f32(&st, origin)?;
    let mut notes = Vec::new();
    let skipped = st
        .names()
        .into_iter()
        .filter(|n| n.ends_with(".num_batches_tracked") || *n == "num_batches_tracked")
        .count();
    if skipped > 0 {
        notes.push(format!(
            "{skipped} `num_batches_tracked` counter(s) left out (training state)"
        ));
    }
    let bad = |reason: String| Error::input(origin, reason);
    // new name → the file's name, for messages.
    let (mut tensors, original) = stage_tensors(tensors, options, &mut notes).map_err(bad)?;
    let pins: Pins = options.layers.iter().cloned().collect();
    let mut architecture = infer_architecture(&tensors);
    let mut source_names = BTreeMap::new();
    if !pins.is_empty() || !has_rlcnn_names(&tensors, architecture) {
        // Not rlcnn's names (an nn.Sequential's `features.0.weight`, a
        // module's own names): map by structure. Where the names are
        // nearly rlcnn's (an extra tensor), keep them so validation names
        // what is wrong; otherwise the structure's refusal is the message.
        match map_by_structure(&tensors, &original, &pins) {
            Ok(mapped) => {
                notes.push(format!(
                    "tensor names are not rlcnn's; mapped by layer kind, shape and order: {}",
                    mapped.mapping.join(", ")
                ));
                notes.extend(mapped.notes);
                tensors = mapped.tensors;
                source_names = mapped.source_names;
                architecture = Some(mapped.architecture);
            }
            Err(e) if e.refusal || architecture.is_none() || !pins.is_empty() => {
                return Err(bad(e.message))
            }
            Err(_) => {}
        }
    }
    if source_names.is_empty() {
        source_names = original
            .into_iter()
            .filter(|(new, old)| new != old)
            .collect();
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
        source_names,
    })
}

type Renamed = (BTreeMap<String, Tensor>, BTreeMap<String, String>);

/// The tensors under the stage prefixes `root.`, `upper.`, `lower.`: as
/// `--stage-prefix` maps them; else as they are; else without a wrapper
/// module all of them share (`module.` of `nn.DataParallel`, a training
/// wrapper's `model.`); else, for a single-stage model, all as `root.`.
/// A model with several stage-like modules under other names is refused,
/// naming them. Also returns each new name's name in the file.
fn stage_tensors(
    tensors: BTreeMap<String, Tensor>,
    options: &ImportOptions,
    notes: &mut Vec<String>,
) -> std::result::Result<Renamed, String> {
    let top_level = |tensors: &BTreeMap<String, Tensor>| -> Vec<String> {
        let mut firsts: Vec<String> = Vec::new();
        for n in tensors.keys() {
            let f = n.split('.').next().unwrap_or("").to_string() + ".";
            if !firsts.contains(&f) {
                firsts.push(f);
            }
        }
        firsts
    };
    if !options.stage_prefixes.is_empty() {
        let mut out = BTreeMap::new();
        let mut original = BTreeMap::new();
        let mut used = vec![0usize; options.stage_prefixes.len()];
        for (name, t) in tensors.iter() {
            // The longest prefix that matches.
            let hit = options
                .stage_prefixes
                .iter()
                .enumerate()
                .filter(|(_, (_, p))| name.starts_with(p.as_str()))
                .max_by_key(|(_, (_, p))| p.len());
            let new = match hit {
                Some((i, (stage, prefix))) => {
                    used[i] += 1;
                    format!("{stage}.{}", &name[prefix.len()..])
                }
                None => name.clone(),
            };
            original.insert(new.clone(), name.clone());
            out.insert(new, t.clone());
        }
        if let Some(i) = used.iter().position(|&u| u == 0) {
            let (stage, prefix) = &options.stage_prefixes[i];
            return Err(format!(
                "--stage-prefix {stage}={prefix} matches no tensor; the file's top-level modules are {}",
                bounded_list(&top_level(&tensors), 8)
            ));
        }
        return Ok((out, original));
    }
    let staged = |ts: &BTreeMap<String, Tensor>| {
        ts.keys()
            .any(|n| n.split_once('.').is_some_and(|(s, _)| is_stage_name(s)))
    };
    let identity = |ts: &BTreeMap<String, Tensor>| -> BTreeMap<String, String> {
        ts.keys().map(|n| (n.clone(), n.clone())).collect()
    };
    // Top-level modules that each hold a stage's convolutions.
    let stage_like = |tensors: &BTreeMap<String, Tensor>| -> Vec<String> {
        top_level(tensors)
            .into_iter()
            .filter(|f| {
                let modules: std::collections::BTreeSet<&str> = tensors
                    .iter()
                    .filter(|(n, t)| n.starts_with(f.as_str()) && t.shape.len() == 4)
                    .filter_map(|(n, _)| n.rsplit_once('.').map(|(m, _)| m))
                    .collect();
                modules.len() >= 2
            })
            .collect()
    };
    if staged(&tensors) {
        let unknown: Vec<String> = stage_like(&tensors)
            .into_iter()
            .filter(|p| !is_stage_name(p.trim_end_matches('.')))
            .collect();
        if !unknown.is_empty() {
            let missing: Vec<&str> = STAGES
                .iter()
                .copied()
                .filter(|s| !tensors.keys().any(|n| n.starts_with(&format!("{s}."))))
                .collect();
            let guess = |stage: &str| -> String {
                let hints: &[&str] = match stage {
                    "root" => &["root"],
                    "upper" => &["up"],
                    _ => &["low", "down"],
                };
                let hit = unknown
                    .iter()
                    .find(|p| hints.iter().any(|h| p.to_ascii_lowercase().contains(h)));
                format!(
                    "--stage-prefix {stage}={}",
                    hit.map_or("PREFIX.", |p| p.as_str())
                )
            };
            return Err(format!(
                "the tensors under {} hold convolutions but are no stage rlcnn knows (its stages are `root.`, `upper.` for R1–R4, `lower.`){}; say which stage each is, e.g.\n  {}",
                bounded_list(&unknown, 6),
                if missing.is_empty() {
                    String::new()
                } else {
                    format!(", and stage(s) {} are missing", missing.join(", "))
                },
                missing.iter().map(|s| guess(s)).collect::<Vec<_>>().join(" ")
            ));
        }
        let original = identity(&tensors);
        return Ok((tensors, original));
    }
    // A wrapper every tensor is under, with the stages below it.
    let mut stripped = tensors.clone();
    let mut wrapper = String::new();
    while let [only] = top_level(&stripped).as_slice() {
        let inner: BTreeMap<String, Tensor> = stripped
            .iter()
            .filter_map(|(n, t)| {
                n.strip_prefix(only.as_str())
                    .map(|r| (r.to_string(), t.clone()))
            })
            .collect();
        if inner.len() != stripped.len() {
            break;
        }
        wrapper.push_str(only);
        stripped = inner;
        if staged(&stripped) {
            notes.push(format!(
                "every tensor is under `{wrapper}` (a wrapper module): read without it"
            ));
            let original = stripped
                .keys()
                .map(|n| (n.clone(), format!("{wrapper}{n}")))
                .collect();
            return Ok((stripped, original));
        }
    }
    // Several top-level modules that each hold a stage's layers.
    // (Below a wrapper, such as an nn.ModuleList's `stages.0.`, `stages.1.`.)
    let stage_like: Vec<String> = stage_like(&stripped)
        .into_iter()
        .map(|p| format!("{wrapper}{p}"))
        .collect();
    if stage_like.len() >= 2 {
        let guess = |stage: &str, hints: &[&str]| -> String {
            let hit = stage_like
                .iter()
                .find(|p| hints.iter().any(|h| p.to_ascii_lowercase().contains(h)));
            format!(
                "--stage-prefix {stage}={}",
                hit.map_or("PREFIX.".to_string(), |p| p.clone())
            )
        };
        return Err(format!(
            "the tensors are under {} top-level modules that each hold convolutions: {}; rlcnn's stages are `root.`, `upper.` (the leaf for R1–R4, which runs when P(upper) ≥ 0.5) and `lower.`. Say which is which, e.g.\n  {} {} {}\n(or save the state_dict of a module whose submodules are named root, upper and lower)",
            stage_like.len(),
            bounded_list(&stage_like, 6),
            guess("root", &["root"]),
            guess("upper", &["up"]),
            guess("lower", &["low", "down"]),
        ));
    }
    notes.push("tensor names have no stage prefix: read as the single stage `root.`".into());
    let out: BTreeMap<String, Tensor> = tensors
        .into_iter()
        .map(|(n, t)| (format!("root.{n}"), t))
        .collect();
    let original = out
        .keys()
        .map(|n| (n.clone(), n["root.".len()..].to_string()))
        .collect();
    Ok((out, original))
}

/// `items` as `` `a`, `b`, … and N more ``: at most `max` shown.
pub(super) fn bounded_list(items: &[String], max: usize) -> String {
    let shown: Vec<String> = items.iter().take(max).map(|i| format!("`{i}`")).collect();
    let more = items.len().saturating_sub(max);
    if more > 0 {
        format!("{} and {more} more", shown.join(", "))
    } else {
        shown.join(", ")
    }
}

/// The architecture rlcnn's tensor names say (leaves `leaf1.` … are an
/// RL-CNN's over three or more groups).
fn infer_architecture(tensors: &BTreeMap<String, Tensor>) -> Option<Architecture> {
    let numbered_leaves = tensors.keys().any(|n| {
        n.split_once('.')
            .is_some_and(|(s, _)| super::structure::leaf_number(s).is_some())
    });
    if numbered_leaves {
        return Some(Architecture::RlCnn);
    }
    crate::core::weights::architecture_from_names(
        tensors
            .iter()
            .map(|(n, t)| (n.as_str(), t.shape.as_slice())),
    )
}

/// Whether the tensors carry exactly the names `architecture`'s model
/// expects, for the groups and regions the tensors' heads give.
fn has_rlcnn_names(tensors: &BTreeMap<String, Tensor>, architecture: Option<Architecture>) -> bool {
    let Some(architecture) = architecture else {
        return false;
    };
    // Heads that make no model (a transposed weight) are checked against
    // the paper's shape: the names are what matters here.
    let model = super::shape::of_tensors(architecture, tensors)
        .and_then(|shape| Model::for_shape(architecture, &shape).ok())
        .unwrap_or_else(|| Model::new(architecture));
    let expected: Vec<String> = model
        .stages()
        .flat_map(|s| s.tensors())
        .map(|t| t.name)
        .collect();
    expected.len() == tensors.len() && expected.iter().all(|n| tensors.contains_key(n))
}

struct Mapped {
    tensors: BTreeMap<String, Tensor>,
    architecture: Architecture,
    mapping: Vec<String>,
    notes: Vec<String>,
    source_names: BTreeMap<String, String>,
}

/// A stage's modules: path below the stage → tensor leaf name → tensor.
type StageModules = BTreeMap<String, BTreeMap<String, Tensor>>;

struct Unmapped {
    message: String,
    /// The structure leaves two readings, or the user's pins do not fit:
    /// never fall back to the names.
    refusal: bool,
}

fn unmapped(message: String) -> Unmapped {
    Unmapped {
        message,
        refusal: false,
    }
}

/// The tensors renamed by structure: per stage, each module's tensors
/// classified (conv: 4-D weight, optional bias; batch norm: running mean
/// and variance, optional weight and bias; linear: 2-D weight, optional
/// bias; LSTM/GRU: `weight_ih_l0`, …), put in network order by what the
/// file proves (`order.rs`) and named by their place.
fn map_by_structure(
    tensors: &BTreeMap<String, Tensor>,
    original: &BTreeMap<String, String>,
    pins: &Pins,
) -> std::result::Result<Mapped, Unmapped> {
    let mut stages: BTreeMap<String, StageModules> = BTreeMap::new();
    for (name, t) in tensors {
        let (stage, rest) = name
            .split_once('.')
            .ok_or_else(|| unmapped(format!("`{name}` is a tensor without a module")))?;
        let (module, leaf) = rest.rsplit_once('.').unwrap_or(("", rest));
        stages
            .entry(stage.to_string())
            .or_default()
            .entry(module.to_string())
            .or_default()
            .insert(leaf.to_string(), t.clone());
    }
    let shown_module = |stage: &str, path: &str, leaf_example: &str| -> String {
        let full = format!("{stage}.{path}.{leaf_example}");
        let file = original.get(&full).cloned().unwrap_or(full);
        file.rsplit_once('.')
            .map_or(file.clone(), |(m, _)| m.to_string())
    };
    let mut known: Vec<String> = Vec::new();
    let mut kinds = BTreeMap::new();
    let mut out = Mapped {
        tensors: BTreeMap::new(),
        architecture: Architecture::Dcnn,
        mapping: Vec::new(),
        notes: Vec::new(),
        source_names: BTreeMap::new(),
    };
    // rlcnn's stages first, in its order, so a question is asked of the root first.
    let mut stages: Vec<(String, StageModules)> = stages.into_iter().collect();
    stages.sort_by_key(|(s, _)| stage_order(s));
    let mut questions: Vec<(String, String)> = Vec::new();
    for (stage, modules) in stages {
        let mut found = Vec::new();
        for (path, m) in &modules {
            let leaf = m.keys().next().map(String::as_str).unwrap_or("weight");
            let shown = shown_module(&stage, path, leaf);
            known.push(shown.clone());
            known.push(path.clone());
            let (layer, note) =
                classify(m).map_err(|e| unmapped(format!("module `{shown}`: {e}")))?;
            if let Some(n) = note {
                out.notes.push(format!("`{shown}`: {n}"));
            }
            found.push(Module {
                path: path.clone(),
                shown,
                layer,
            });
        }
        let (ordered, how) = match place(&stage, found, pins) {
            Ok(placed) => placed,
            Err(message) => {
                questions.push((stage.clone(), message));
                continue;
            }
        };
        out.notes.extend(how);
        let recurrent = ordered
            .iter()
            .any(|m| matches!(m.layer, FoundLayer::Recurrent { .. }));
        let (mut convs, mut bns, mut denses) = (0, 0, 0);
        let mut layer_of_module = BTreeMap::new();
        for m in &ordered {
            let to = match m.layer {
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
            out.mapping.push(format!("{} → {stage}.{to}", m.shown));
            layer_of_module.insert(to, m.shown.clone());
        }
        let named = name_stage(&stage, ordered.into_iter().map(|m| m.layer).collect())
            .map_err(|e| unmapped(format!("stage `{stage}`: {e}")))?;
        for name in named.tensors.keys() {
            let mut parts = name.splitn(3, '.');
            let (_, layer, leaf) = (parts.next(), parts.next(), parts.next());
            if let (Some(layer), Some(leaf)) = (layer, leaf) {
                if let Some(m) = layer_of_module.get(layer) {
                    out.source_names.insert(name.clone(), format!("{m}.{leaf}"));
                }
            }
        }
        kinds.insert(stage, named.kind);
        out.tensors.extend(named.tensors);
    }
    for pinned in pins.keys() {
        if !known.contains(pinned) {
            return Err(Unmapped {
                message: format!(
                    "--layer {pinned}=…: the file has no module `{pinned}`; its modules are {}",
                    bounded_list(&known.iter().step_by(2).cloned().collect::<Vec<_>>(), 10)
                ),
                refusal: true,
            });
        }
    }
    if let Some((_, first)) = questions.first() {
        let others: Vec<&str> = questions[1..].iter().map(|(s, _)| s.as_str()).collect();
        return Err(Unmapped {
            message: if others.is_empty() {
                first.clone()
            } else {
                format!(
                    "{first}\n(stage(s) {} leave the same kind of question; a --layer without the stage prefix answers it in every stage)",
                    others.join(", ")
                )
            },
            refusal: true,
        });
    }
    out.architecture = architecture_of(&kinds).map_err(unmapped)?;
    Ok(out)
}

/// What one module is, from its tensors, and what was filled in for it.
fn classify(
    m: &BTreeMap<String, Tensor>,
) -> std::result::Result<(FoundLayer, Option<String>), String> {
    let get = |k: &str| m.get(k).cloned();
    let filled = |n: usize, v: f32| Tensor {
        shape: vec![n],
        data: vec![v; n],
    };
    if let Some(hh) = m.get("weight_hh_l0") {
        let cell = if hh.shape.len() == 2 && hh.shape[0] == 4 * hh.shape[1] {
            RecurrentCell::Lstm
        } else {
            RecurrentCell::Gru
        };
        let mut directions = Vec::new();
        for reverse in [false, true] {
            let names = recurrent_tensor_names(reverse);
            if !m.contains_key(&names[0]) {
                continue;
            }
            let mut ts = Vec::new();
            for n in &names {
                ts.push(get(n).ok_or(format!(
                    "`{n}` is missing (rlcnn's recurrent layers have biases: bias=True)"
                ))?);
            }
            let [a, b, c, d]: [Tensor; 4] = ts.try_into().expect("four names");
            directions.push([a, b, c, d]);
        }
        if directions.is_empty() {
            return Err("a recurrent layer without `weight_ih_l0`".into());
        }
        return Ok((FoundLayer::Recurrent { cell, directions }, None));
    }
    if let (Some(mean), Some(var)) = (get("running_mean"), get("running_var")) {
        let n = mean.data.len();
        return match (get("weight"), get("bias")) {
            (Some(g), Some(b)) => Ok((FoundLayer::BatchNorm([g, b, mean, var]), None)),
            (None, None) => Ok((
                FoundLayer::BatchNorm([filled(n, 1.0), filled(n, 0.0), mean, var]),
                Some("a batch norm without weight and bias (affine=False): gamma 1, beta 0".into()),
            )),
            _ => Err("a batch norm with only one of weight and bias".into()),
        };
    }
    let Some(weight) = get("weight") else {
        let names: Vec<String> = m.keys().cloned().collect();
        return Err(format!(
            "tensors {}: no layer rlcnn knows (a convolution, batch norm, linear, LSTM or GRU)",
            bounded_list(&names, 6)
        ));
    };
    let out_n = weight.shape.first().copied().unwrap_or(0);
    let (bias, note) = match get("bias") {
        Some(b) => (b, None),
        None => (
            filled(out_n, 0.0),
            Some("no bias (bias=False): a zero bias, the same layer".to_string()),
        ),
    };
    match weight.shape.len() {
        4 => Ok((FoundLayer::Conv { weight, bias }, note)),
        2 => Ok((FoundLayer::Dense { weight, bias }, note)),
        1 => Err("a 1-D weight without running statistics: a batch norm built with track_running_stats=False normalizes each batch by its own statistics, which scoring one window at a time cannot do; train with track_running_stats=True (the default)".into()),
        n => Err(format!("a {n}-D weight: not a convolution (4-D) or linear layer (2-D)")),
    }
}

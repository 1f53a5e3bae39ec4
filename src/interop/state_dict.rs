//! A plain PyTorch `state_dict` in safetensors, as
//! `safetensors.torch.save_file(model.state_dict(), path)` writes it: rlcnn's
//! tensor names (README "Weights format"), no rlcnn metadata, any float type.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::SafeTensors;

use super::{safetensors_f32, safetensors_metadata, ForeignModel};
use crate::core::model::Architecture;
use crate::core::weights::Tensor;
use crate::error::{Error, Result};

pub(super) fn read(bytes: &[u8], origin: &Path) -> Result<ForeignModel> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| Error::CorruptWeights {
        path: origin.to_path_buf(),
        reason: e.to_string(),
    })?;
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
    Ok(ForeignModel {
        source_format: "pytorch",
        files: vec![origin.to_path_buf()],
        architecture: infer_architecture(&tensors),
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
    let has = |n: &str| tensors.contains_key(n);
    if tensors
        .keys()
        .any(|n| n.starts_with("upper.") || n.starts_with("lower."))
    {
        return Some(Architecture::RlCnn);
    }
    if let Some(hh) = tensors.get("root.rnn.weight_hh_l0") {
        // [gates · hidden, hidden]: 4 gates for an LSTM, 3 for a GRU.
        let lstm = hh.shape.len() == 2 && hh.shape[0] == 4 * hh.shape[1];
        let bidirectional = has("root.rnn.weight_hh_l0_reverse");
        return Some(match (lstm, bidirectional) {
            (true, false) => Architecture::Lstm,
            (true, true) => Architecture::BiLstm,
            (false, false) => Architecture::Gru,
            (false, true) => Architecture::BiGru,
        });
    }
    if has("root.bn1.weight") {
        Some(Architecture::BnDcnn)
    } else if has("root.conv1.weight") {
        Some(Architecture::Dcnn)
    } else {
        None
    }
}

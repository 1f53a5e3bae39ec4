//! The port layout of an imported model: the one the user gives
//! (`--layout`), else the one an rlcnn export records, else the shape its
//! tensors' heads give (`Layout::from_shape`, the paper's for 2 × 4) — and
//! a check that the tensors fit it, naming the tensor that does not.

use std::collections::BTreeMap;

use crate::core::layout::Layout;
use crate::core::model::{leaf_name, Architecture};
use crate::core::weights::Tensor;

use super::structure::leaf_number;

/// The head tensor of a stage: the last dense layer's weight.
fn head_weight(architecture: Architecture, stage: &str) -> String {
    match architecture {
        Architecture::RlCnn | Architecture::Dcnn | Architecture::BnDcnn => {
            format!("{stage}.fc2.weight")
        }
        _ => format!("{stage}.fc.weight"),
    }
}

/// The outputs of `name`'s `[out, in]` weight.
fn outputs(tensors: &BTreeMap<String, Tensor>, name: &str) -> Option<usize> {
    tensors
        .get(name)
        .filter(|t| t.shape.len() == 2)
        .map(|t| t.shape[0])
}

/// The leaf stages the tensors hold, in group order: `upper`, `lower`, or
/// `leaf1` … numbered from 1 without a gap.
pub fn leaf_stages(tensors: &BTreeMap<String, Tensor>) -> Vec<String> {
    let has = |stage: &str| tensors.keys().any(|n| n.starts_with(&format!("{stage}.")));
    if has("upper") || has("lower") {
        return vec!["upper".into(), "lower".into()];
    }
    let mut numbers: Vec<usize> = tensors
        .keys()
        .filter_map(|n| n.split_once('.').and_then(|(s, _)| leaf_number(s)))
        .collect();
    numbers.sort_unstable();
    numbers.dedup();
    numbers.into_iter().map(|n| format!("leaf{n}")).collect()
}

/// Regions per group as the tensors' heads give them: each leaf's outputs
/// for an RL-CNN, all the head's outputs as one group for a single-stage
/// model; `None` where a head tensor is missing or misshapen (validation
/// then names it).
pub fn of_tensors(
    architecture: Architecture,
    tensors: &BTreeMap<String, Tensor>,
) -> Option<Vec<usize>> {
    if architecture.is_two_stage() {
        let leaves = leaf_stages(tensors);
        if leaves.len() < 2 {
            return None;
        }
        leaves
            .iter()
            .map(|leaf| outputs(tensors, &head_weight(architecture, leaf)))
            .collect()
    } else {
        outputs(tensors, &head_weight(architecture, "root")).map(|n| vec![n])
    }
}

/// An RL-CNN's two leaves `leaf1`, `leaf2` under rlcnn's names for two
/// groups, `upper` and `lower`; a note says so.
pub fn two_numbered_leaves_as_paper_names(
    tensors: &mut BTreeMap<String, Tensor>,
) -> Option<String> {
    if leaf_stages(tensors) != ["leaf1", "leaf2"] {
        return None;
    }
    let renamed: BTreeMap<String, Tensor> = std::mem::take(tensors)
        .into_iter()
        .map(|(name, t)| {
            let name = match name.split_once('.') {
                Some((stage, rest)) => match leaf_number(stage) {
                    Some(n) => format!("{}.{rest}", leaf_name(2, n - 1)),
                    None => name,
                },
                None => name,
            };
            (name, t)
        })
        .collect();
    *tensors = renamed;
    Some(
        "leaves leaf1 and leaf2 read as rlcnn's upper and lower (a two-group RL-CNN's names)"
            .into(),
    )
}

/// The layout a model without one of its own has: the paper's for its 2 × 4
/// shape (and for a single-stage model over 8 regions, as every file before
/// layouts), else one that only names the classes.
pub fn implied(architecture: Architecture, shape: &[usize]) -> Layout {
    let paper = if architecture.is_two_stage() {
        shape == [4, 4]
    } else {
        shape == [8] || shape == [4, 4]
    };
    if paper {
        Layout::paper()
    } else {
        Layout::from_shape(shape)
    }
}

/// Why the tensors do not fit `layout` (`whose`: where the layout came
/// from, for the message), or `None` when they do: an RL-CNN needs one leaf
/// per group with that group's regions, a single-stage model one output
/// per region.
pub fn misfit(
    architecture: Architecture,
    tensors: &BTreeMap<String, Tensor>,
    layout: &Layout,
    whose: &str,
) -> Option<String> {
    let found = of_tensors(architecture, tensors)?;
    let want = layout.shape();
    let describe = |shape: &[usize]| {
        shape
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(" + ")
    };
    if architecture.is_two_stage() {
        if found == want {
            return None;
        }
        let leaves = leaf_stages(tensors);
        if found.len() != want.len() {
            return Some(format!(
                "{whose} has {} groups ({}), but the model has {} leaves ({}): an RL-CNN has one leaf per group",
                want.len(),
                layout.group_names().join(", "),
                found.len(),
                leaves.join(", ")
            ));
        }
        let g = (0..want.len()).find(|&g| found[g] != want[g])?;
        Some(format!(
            "{whose} gives group {} {} regions, but `{}` has {} outputs (regions per group: the layout's {}, the leaves' {})",
            layout.groups[g].name,
            want[g],
            head_weight(architecture, &leaves[g]),
            found[g],
            describe(&want),
            describe(&found)
        ))
    } else {
        let regions = layout.region_count();
        (found[0] != regions).then(|| {
            format!(
                "{whose} has {regions} regions ({}), but `{}` has {} outputs: a {architecture} model has one output per region",
                describe(&want),
                head_weight(architecture, "root"),
                found[0]
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(out: usize) -> Tensor {
        Tensor {
            shape: vec![out, 1024],
            data: vec![0.0; out * 1024],
        }
    }

    #[test]
    fn shapes_from_heads() {
        let mut t = BTreeMap::new();
        for (i, r) in [4, 2, 3].into_iter().enumerate() {
            t.insert(format!("leaf{}.fc2.weight", i + 1), head(r));
        }
        assert_eq!(of_tensors(Architecture::RlCnn, &t), Some(vec![4, 2, 3]));
        let layout = Layout::from_shape(&[4, 3, 3]);
        let why = misfit(Architecture::RlCnn, &t, &layout, "--layout x.toml").unwrap();
        assert!(why.contains("group G2 3 regions") && why.contains("leaf2.fc2.weight"));
        assert!(misfit(
            Architecture::RlCnn,
            &t,
            &Layout::from_shape(&[4, 2, 3]),
            "x"
        )
        .is_none());
        assert_eq!(implied(Architecture::RlCnn, &[4, 4]), Layout::paper());
        assert_eq!(implied(Architecture::BnDcnn, &[8]), Layout::paper());
        assert_eq!(implied(Architecture::BnDcnn, &[6]).shape(), [6]);
        let mut two: BTreeMap<String, Tensor> = [
            ("leaf1.fc2.weight".to_string(), head(3)),
            ("leaf2.fc2.weight".to_string(), head(3)),
        ]
        .into();
        assert!(two_numbered_leaves_as_paper_names(&mut two).is_some());
        assert!(two.contains_key("upper.fc2.weight") && two.contains_key("lower.fc2.weight"));
    }
}

//! Comparing two backends window by window (`rlcnn verify`).

use crate::core::layout::Layout;
use crate::core::localization::Localization;
use crate::localizer::Scored;

/// Columns compared for a model over `layout`, in output order: the
/// root's (`p_upper`, P(group 0), for up to two groups; `p_group_1` … one
/// per group otherwise), `p_leaf_1` … `p_leaf_M` (M: the largest group's
/// regions) and `p_region`. The paper's layout: `p_upper`, `p_leaf_1` …
/// `p_leaf_4`, `p_region`.
pub fn columns(layout: &Layout) -> Vec<String> {
    let groups = layout.group_count();
    let mut names: Vec<String> = if groups <= 2 {
        vec!["p_upper".into()]
    } else {
        (1..=groups).map(|g| format!("p_group_{g}")).collect()
    };
    let widest = layout.shape().into_iter().max().unwrap_or(0);
    names.extend((1..=widest).map(|k| format!("p_leaf_{k}")));
    names.push("p_region".into());
    names
}

/// Closeness threshold for two probabilities: `|a − b| ≤ abs + rel · |reference|`.
#[derive(Clone, Copy, Debug)]
pub struct Tolerance {
    /// Absolute tolerance.
    pub abs: f32,
    /// Relative tolerance (times the reference's magnitude).
    pub rel: f32,
}

impl Default for Tolerance {
    /// 1e-5 absolute + 1e-4 relative: f32 GPU arithmetic against the f64 reference.
    fn default() -> Self {
        Tolerance {
            abs: 1e-5,
            rel: 1e-4,
        }
    }
}

/// Near-tie width: a region may differ when P(upper) is this close to 0.5 or
/// the top two leaf probabilities are this close.
pub const NEAR_TIE: f32 = 1e-5;

/// A window whose answers differ in region.
#[derive(Clone, Debug, PartialEq)]
pub struct RegionDisagreement {
    /// The window's index.
    pub index: usize,
    /// The reference's region.
    pub reference: String,
    /// The other backend's region.
    pub other: String,
    /// Allowed: the reference sits on a decision boundary.
    pub near_tie: bool,
}

/// The outcome of comparing `other` against `reference`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Comparison {
    /// Windows compared.
    pub windows: usize,
    /// Windows both backends scored (not rejected).
    pub compared: usize,
    /// The columns compared ([`columns`]).
    pub columns: Vec<String>,
    /// Largest absolute difference per column of `columns`.
    pub max_abs: Vec<f32>,
    /// Values beyond tolerance (columns where both ran the same leaf).
    pub beyond_tolerance: usize,
    /// Windows whose region differs.
    pub region_disagreements: Vec<RegionDisagreement>,
    /// Windows one backend rejected and the other scored.
    pub rejection_mismatches: usize,
}

impl Comparison {
    /// Within tolerance everywhere, regions equal except at near-ties.
    pub fn passed(&self) -> bool {
        self.beyond_tolerance == 0
            && self.rejection_mismatches == 0
            && self.region_disagreements.iter().all(|d| d.near_tie)
    }

    /// Disagreements where the reference's top two regions nearly tie.
    pub fn near_ties(&self) -> usize {
        self.region_disagreements
            .iter()
            .filter(|d| d.near_tie)
            .count()
    }
}

/// One answer's values in the order of [`columns`] for a layout of
/// `groups` groups and `widest` regions in its largest group; `None` past
/// the chosen group's regions.
fn values(l: &Localization, groups: usize, widest: usize) -> Vec<Option<f32>> {
    let mut v: Vec<Option<f32>> = if groups <= 2 {
        vec![Some(l.p_upper)]
    } else {
        l.p_groups.iter().map(|&p| Some(p)).collect()
    };
    v.extend((0..widest).map(|k| l.p_leaf.get(k).copied()));
    v.push(Some(l.p_region));
    v
}

/// The top two of `p` are within [`NEAR_TIE`] (false for fewer than two).
fn top_two_close(p: &[f32]) -> bool {
    let mut sorted = p.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    sorted.len() >= 2 && sorted[0] - sorted[1] < NEAR_TIE
}

fn near_tie(l: &Localization) -> bool {
    let root = if l.p_groups.len() <= 2 {
        (l.p_upper - 0.5).abs() < NEAR_TIE
    } else {
        top_two_close(&l.p_groups)
    };
    root || top_two_close(&l.p_leaf)
}

/// Compares two backends' answers for the same windows of a model over
/// `layout` (regions are named from it).
pub fn compare(
    layout: &Layout,
    reference: &[Scored],
    other: &[Scored],
    tolerance: Tolerance,
) -> Comparison {
    let names = columns(layout);
    let groups = layout.group_count();
    let widest = layout.shape().into_iter().max().unwrap_or(0);
    let root_columns = names.len() - widest - 1;
    let region_name = |l: &Localization| {
        layout
            .region_names()
            .get(l.region.index())
            .map_or_else(|| l.region.to_string(), |n| n.to_string())
    };
    let mut c = Comparison {
        windows: reference.len(),
        max_abs: vec![0.0; names.len()],
        columns: names,
        ..Default::default()
    };
    for (index, (r, o)) in reference.iter().zip(other).enumerate() {
        let (r, o) = match (r, o) {
            (Ok(r), Ok(o)) => (r, o),
            (Err(a), Err(b)) if a == b => continue,
            _ => {
                c.rejection_mismatches += 1;
                continue;
            }
        };
        c.compared += 1;
        let (rc, oc) = (values(r, groups, widest), values(o, groups, widest));
        // Leaf columns only mean the same thing when both ran the same leaf.
        let comparable = if r.group == o.group {
            rc.len()
        } else {
            root_columns
        };
        for k in 0..comparable {
            let (Some(a), Some(b)) = (rc[k], oc[k]) else {
                continue;
            };
            let diff = (a - b).abs();
            c.max_abs[k] = c.max_abs[k].max(diff);
            if diff > tolerance.abs + tolerance.rel * a.abs() {
                c.beyond_tolerance += 1;
            }
        }
        if r.region != o.region {
            c.region_disagreements.push(RegionDisagreement {
                index,
                reference: region_name(r),
                other: region_name(o),
                near_tie: near_tie(r),
            });
        }
    }
    c
}

//! Comparing two backends window by window (`rlcnn verify`).

use crate::core::localization::Localization;
use crate::localizer::Scored;

/// Columns compared, in output order.
pub const COLUMNS: [&str; 6] = [
    "p_upper", "p_leaf_1", "p_leaf_2", "p_leaf_3", "p_leaf_4", "p_region",
];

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
    /// Largest absolute difference per column of [`COLUMNS`].
    pub max_abs: [f32; 6],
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

fn columns(l: &Localization) -> [f32; 6] {
    [
        l.p_upper,
        l.p_leaf[0],
        l.p_leaf[1],
        l.p_leaf[2],
        l.p_leaf[3],
        l.p_region,
    ]
}

fn near_tie(l: &Localization) -> bool {
    let mut p = l.p_leaf;
    p.sort_by(|a, b| b.total_cmp(a));
    (l.p_upper - 0.5).abs() < NEAR_TIE || p[0] - p[1] < NEAR_TIE
}

/// Compares two backends' answers for the same windows.
pub fn compare(reference: &[Scored], other: &[Scored], tolerance: Tolerance) -> Comparison {
    let mut c = Comparison {
        windows: reference.len(),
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
        let (rc, oc) = (columns(r), columns(o));
        // Leaf columns only mean the same thing when both ran the same leaf.
        let comparable = if r.half == o.half { 6 } else { 1 };
        for k in 0..comparable {
            let diff = (rc[k] - oc[k]).abs();
            c.max_abs[k] = c.max_abs[k].max(diff);
            if diff > tolerance.abs + tolerance.rel * rc[k].abs() {
                c.beyond_tolerance += 1;
            }
        }
        if r.region != o.region {
            c.region_disagreements.push(RegionDisagreement {
                index,
                reference: r.region.to_string(),
                other: o.region.to_string(),
                near_tie: near_tie(r),
            });
        }
    }
    c
}

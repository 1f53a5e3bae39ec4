//! What the localizer tells about one collision: the group of regions the
//! root chose, and the region within it, for any port layout.
//!
//! A [`Localization`] is `Copy` and holds its probabilities inline (at most
//! [`Probabilities::CAPACITY`] per stage), so answering a window allocates
//! nothing. Its indices are the layout's global ones; the names of groups
//! and regions come from the model's
//! [`Layout`](crate::core::layout::Layout).

use std::fmt;
use std::ops::{Deref, DerefMut};

use crate::core::layout::{MAX_GROUPS, MAX_REGIONS_PER_GROUP};
use crate::core::model::UPPER_THRESHOLD;

/// Upper (R1–R4) or lower (R5–R8) half of the port face: the root stage's
/// decision in a layout of two groups (the paper's).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Half {
    /// The first group: in the paper's layout the upper half, R1–R4.
    Upper,
    /// The second group: in the paper's layout the lower half, R5–R8.
    Lower,
}

impl Half {
    /// `U` or `L`, as in the paper's labels.
    pub fn label(&self) -> &'static str {
        match self {
            Half::Upper => "U",
            Half::Lower => "L",
        }
    }

    /// The half the root routes to for a given P(upper).
    pub fn from_p_upper(p_upper: f32) -> Self {
        if p_upper >= UPPER_THRESHOLD {
            Half::Upper
        } else {
            Half::Lower
        }
    }

    /// Index of this half's leaf in `Model::leaves` (its group index).
    pub fn leaf_index(&self) -> usize {
        match self {
            Half::Upper => 0,
            Half::Lower => 1,
        }
    }
}

impl fmt::Display for Half {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.label())
    }
}

/// A region of the port face, by its zero-based global index in its layout
/// (group 0's regions first). Its `Display` (`R1` …) is the paper's naming;
/// other layouts name regions through their
/// [`Layout`](crate::core::layout::Layout).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Region(u8);

impl Region {
    /// Region from its zero-based global index in its layout (0 → R1 … 7 →
    /// R8 in the paper's); `None` past the largest layout's 256 regions.
    pub fn from_index(index: usize) -> Option<Self> {
        u8::try_from(index).ok().map(Region)
    }

    /// Zero-based global index (R1 → 0).
    pub fn index(&self) -> usize {
        self.0 as usize
    }

    /// Region number as in the paper (R1 → 1): the global index plus one.
    pub fn number(&self) -> usize {
        self.index() + 1
    }

    /// The half the region lies in, in the paper's 2 × 4 layout only
    /// (R1–R4 upper). Other layouts: [`Localization::group`] or
    /// [`Layout::group_of_region`](crate::core::layout::Layout::group_of_region).
    pub fn half(&self) -> Half {
        if self.index() < 4 {
            Half::Upper
        } else {
            Half::Lower
        }
    }

    /// `R1` … `R256` (the paper's naming).
    pub fn parse(s: &str) -> Option<Self> {
        let n: usize = s.strip_prefix('R')?.parse().ok()?;
        n.checked_sub(1).and_then(Region::from_index)
    }
}

impl fmt::Display for Region {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "R{}", self.number())
    }
}

/// Up to [`Probabilities::CAPACITY`] probabilities held inline, so a
/// [`Localization`] stays `Copy` and allocation-free. Reads as a slice of
/// its [`len`](slice::len) values (`p[0]`, `p.iter()`, `p.as_slice()`);
/// the unused capacity is always 0.0.
#[derive(Clone, Copy)]
pub struct Probabilities {
    values: [f32; Probabilities::CAPACITY],
    len: u8,
}

const _: () = assert!(MAX_GROUPS <= Probabilities::CAPACITY);
const _: () = assert!(MAX_REGIONS_PER_GROUP <= Probabilities::CAPACITY);

impl Probabilities {
    /// The most values one holds: the most groups, and the most regions in
    /// a group, a layout may have.
    pub const CAPACITY: usize = 16;

    /// A copy of `values`; panics past [`Probabilities::CAPACITY`] (a
    /// validated model's heads never reach it).
    pub fn from_slice(values: &[f32]) -> Self {
        assert!(
            values.len() <= Self::CAPACITY,
            "{} probabilities: at most {} fit",
            values.len(),
            Self::CAPACITY
        );
        let mut p = Probabilities {
            values: [0.0; Self::CAPACITY],
            len: values.len() as u8,
        };
        p.values[..values.len()].copy_from_slice(values);
        p
    }

    /// The values, in class order.
    pub fn as_slice(&self) -> &[f32] {
        &self.values[..self.len as usize]
    }
}

impl Default for Probabilities {
    fn default() -> Self {
        Probabilities::from_slice(&[])
    }
}

impl Deref for Probabilities {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl DerefMut for Probabilities {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.values[..self.len as usize]
    }
}

impl PartialEq for Probabilities {
    fn eq(&self, other: &Self) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl fmt::Debug for Probabilities {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.as_slice()).finish()
    }
}

impl<'a> IntoIterator for &'a Probabilities {
    type Item = &'a f32;
    type IntoIter = std::slice::Iter<'a, f32>;
    fn into_iter(self) -> Self::IntoIter {
        self.as_slice().iter()
    }
}

impl IntoIterator for Probabilities {
    type Item = f32;
    type IntoIter = std::iter::Take<std::array::IntoIter<f32, { Probabilities::CAPACITY }>>;
    fn into_iter(self) -> Self::IntoIter {
        self.values.into_iter().take(self.len as usize)
    }
}

impl serde::Serialize for Probabilities {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.as_slice())
    }
}

/// The localizer's answer for one window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Localization {
    /// Probability of group 0 (in the paper's layout P(upper)): the root's
    /// sigmoid output for two groups, its first class otherwise; for a
    /// single-stage model the summed probability of group 0's regions.
    pub p_upper: f32,
    /// The group the answer lies in: the leaf that ran (two-stage models)
    /// or the chosen region's group (single-stage models).
    pub group: usize,
    /// Per-group probabilities: the root's (`[P(upper), 1 − P(upper)]` for
    /// a sigmoid root); for a single-stage model each group's summed region
    /// probabilities.
    pub p_groups: Probabilities,
    /// Probabilities of `group`'s regions in region order: the leaf's
    /// output, or for a single-stage model those regions' probabilities
    /// (not renormalized).
    pub p_leaf: Probabilities,
    /// The region (global index): the most probable one in `group`.
    pub region: Region,
    /// Probability of `region` within its leaf (single-stage: over all regions).
    pub p_region: f32,
}

/// Index of the largest value; the first one on ties, so CPU and GPU agree.
pub fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (i, v) in values.iter().enumerate() {
        if *v > values[best] {
            best = i;
        }
    }
    best
}

/// The group (leaf) a root's probabilities route to: a sigmoid root's one
/// value P(group 0) routes to group 0 at and above [`UPPER_THRESHOLD`],
/// else to group 1; a softmax root to its [`argmax`] (the first on ties).
pub fn route(root_probabilities: &[f32]) -> usize {
    match root_probabilities {
        // Group 0 only at or above the threshold, so a NaN goes to group 1,
        // as the GPU routing kernel and `Half::from_p_upper` send it.
        [p] if *p >= UPPER_THRESHOLD => 0,
        [_] => 1,
        p => argmax(p),
    }
}

/// Global index of group `group`'s first region in `region_shape`.
fn group_offset(region_shape: &[usize], group: usize) -> usize {
    region_shape[..group].iter().sum()
}

impl Localization {
    /// The answer of a two-stage model over `region_shape` (regions per
    /// group): the root's probabilities (one for a sigmoid root, one per
    /// group otherwise), the leaf that ran, and that leaf's probabilities
    /// (entries past its `region_shape[leaf]` classes, the batch
    /// currency's padding, are ignored). Panics on sizes a validated model
    /// cannot give.
    pub fn two_stage(
        region_shape: &[usize],
        root_probabilities: &[f32],
        leaf: usize,
        leaf_probabilities: &[f32],
    ) -> Self {
        let classes = region_shape[leaf];
        let p_leaf = Probabilities::from_slice(&leaf_probabilities[..classes]);
        let p_groups = match root_probabilities {
            [p] => Probabilities::from_slice(&[*p, 1.0 - *p]),
            p => Probabilities::from_slice(p),
        };
        let class = argmax(&p_leaf);
        let region = Region::from_index(group_offset(region_shape, leaf) + class)
            .expect("a validated layout has at most 256 regions");
        Localization {
            p_upper: root_probabilities[0],
            group: leaf,
            p_groups,
            p_leaf,
            region,
            p_region: p_leaf[class],
        }
    }

    /// The answer of a single-stage model whose `probabilities` are over
    /// every region of a layout of `region_shape` (regions per group): the
    /// region is the argmax (the first on ties), its group the one it lies
    /// in, `p_groups` each group's summed probabilities and `p_leaf` the
    /// chosen group's region probabilities. Panics when the sizes disagree.
    pub fn single_stage(region_shape: &[usize], probabilities: &[f32]) -> Self {
        assert_eq!(
            region_shape.iter().sum::<usize>(),
            probabilities.len(),
            "one probability per region"
        );
        let index = argmax(probabilities);
        let region = Region::from_index(index).expect("a validated layout has at most 256 regions");
        let mut sums = [0.0f32; MAX_GROUPS];
        let (mut group, mut start) = (0, 0);
        for (g, &n) in region_shape.iter().enumerate() {
            sums[g] = probabilities[start..start + n].iter().sum();
            if (start..start + n).contains(&index) {
                group = g;
            }
            start += n;
        }
        let first = group_offset(region_shape, group);
        Localization {
            p_upper: sums[0],
            group,
            p_groups: Probabilities::from_slice(&sums[..region_shape.len()]),
            p_leaf: Probabilities::from_slice(&probabilities[first..first + region_shape[group]]),
            region,
            p_region: probabilities[index],
        }
    }

    /// The half of a two-group layout (the paper's: `U` or `L`); `None`
    /// for any other number of groups.
    pub fn half(&self) -> Option<Half> {
        (self.p_groups.len() == 2).then_some(if self.group == 0 {
            Half::Upper
        } else {
            Half::Lower
        })
    }

    /// Probability of the chosen group (the root's, or for a single-stage
    /// model the summed probability of its regions).
    pub fn p_group(&self) -> f32 {
        self.p_groups[self.group]
    }

    /// The index of `region` within its group (its leaf's class).
    pub fn class_in_group(&self, region_shape: &[usize]) -> usize {
        self.region.index() - group_offset(region_shape, self.group)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_two_stage_answers_as_before() {
        let l = Localization::two_stage(&[4, 4], &[0.25], 1, &[0.1, 0.6, 0.2, 0.1]);
        assert_eq!(l.half(), Some(Half::Lower));
        assert_eq!(l.group, 1);
        assert_eq!(l.region.to_string(), "R6");
        assert_eq!(l.p_region, 0.6);
        assert_eq!(l.p_upper, 0.25);
        assert_eq!(l.p_groups.as_slice(), &[0.25, 0.75]);
    }

    #[test]
    fn a_group_of_one_region_gives_p_region_one() {
        // A one-class leaf's softmax is exactly 1.
        let l = Localization::two_stage(&[1, 3], &[0.9], 0, &[1.0, 0.0, 0.0]);
        assert_eq!((l.group, l.region.index(), l.p_region), (0, 0, 1.0));
        assert_eq!(l.p_leaf.len(), 1);
        let l = Localization::two_stage(&[3, 1, 2], &[0.2, 0.5, 0.3], 1, &[1.0, 0.0, 0.0]);
        assert_eq!((l.group, l.region.index(), l.p_region), (1, 3, 1.0));
        assert_eq!(l.half(), None);
        assert_eq!(l.p_group(), 0.5);
    }

    #[test]
    fn single_stage_groups_come_from_the_shape() {
        let p = [0.125, 0.0625, 0.0625, 0.5, 0.125, 0.125];
        let l = Localization::single_stage(&[2, 3, 1], &p);
        assert_eq!((l.group, l.region.index()), (1, 3));
        assert_eq!(l.p_leaf.as_slice(), &[0.0625, 0.5, 0.125]);
        assert_eq!(l.p_groups.as_slice(), &[0.1875, 0.6875, 0.125]);
        assert_eq!(l.p_upper, 0.1875);
        assert_eq!(l.class_in_group(&[2, 3, 1]), 1);
    }

    #[test]
    fn routing_takes_the_first_of_ties() {
        assert_eq!(route(&[0.5]), 0);
        assert_eq!(route(&[0.49]), 1);
        assert_eq!(route(&[0.3, 0.35, 0.35]), 1);
    }
}

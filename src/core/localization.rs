//! What the localizer tells about one collision: the half and the radial region.

use std::fmt;

use crate::core::model::{REGIONS_PER_HALF, UPPER_THRESHOLD};

/// Upper (R1–R4) or lower (R5–R8) half of the port face: the root stage's decision.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Half {
    /// The upper half: regions R1–R4.
    Upper,
    /// The lower half: regions R5–R8.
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

    /// Index of this half's leaf in `Model::leaves`.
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

/// One of the eight radial regions R1–R8 (R1–R4 upper, R5–R8 lower).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Region(u8);

impl Region {
    /// Region from its zero-based global index in its layout (0 → R1 … 7 →
    /// R8 in the paper's); `None` past the largest layout's 256 regions.
    pub fn from_index(index: usize) -> Option<Self> {
        u8::try_from(index).ok().map(Region)
    }

    /// Region from the half and the leaf's class (0..4).
    pub fn in_half(half: Half, class: usize) -> Self {
        assert!(class < REGIONS_PER_HALF, "leaf class out of range");
        Region((half.leaf_index() * REGIONS_PER_HALF + class) as u8)
    }

    /// Zero-based index (R1 → 0).
    pub fn index(&self) -> usize {
        self.0 as usize
    }

    /// Region number as in the paper (R1 → 1).
    pub fn number(&self) -> usize {
        self.index() + 1
    }

    /// The half the region lies in.
    pub fn half(&self) -> Half {
        if self.index() < REGIONS_PER_HALF {
            Half::Upper
        } else {
            Half::Lower
        }
    }

    /// `R1` … `R8` (any case).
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

/// The localizer's answer for one window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Localization {
    /// Root output: probability that the hit was on the upper half.
    pub p_upper: f32,
    /// The half the root chose.
    pub half: Half,
    /// Probabilities of the four regions of `half` (leaf output), in region order.
    pub p_leaf: [f32; REGIONS_PER_HALF],
    /// The region: the leaf's most probable one in `half`.
    pub region: Region,
    /// Probability of `region` within its leaf.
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

impl Localization {
    /// Builds the answer of a two-stage model from the root's P(upper) and the
    /// output of the leaf that P(upper) routed to.
    pub fn from_two_stage(p_upper: f32, p_leaf: [f32; REGIONS_PER_HALF]) -> Self {
        let half = Half::from_p_upper(p_upper);
        let class = argmax(&p_leaf);
        Localization {
            p_upper,
            half,
            p_leaf,
            region: Region::in_half(half, class),
            p_region: p_leaf[class],
        }
    }

    /// Builds the answer of a single-stage eight-region model: the region is the
    /// argmax, P(upper) the summed probability of R1–R4, and `p_leaf` the four
    /// probabilities of the chosen region's half (not renormalized).
    pub fn from_eight_regions(p: &[f32; 2 * REGIONS_PER_HALF]) -> Self {
        let region = Region::from_index(argmax(p)).expect("argmax of 8 values");
        let half = region.half();
        let start = half.leaf_index() * REGIONS_PER_HALF;
        let mut p_leaf = [0.0; REGIONS_PER_HALF];
        p_leaf.copy_from_slice(&p[start..start + REGIONS_PER_HALF]);
        Localization {
            p_upper: p[..REGIONS_PER_HALF].iter().sum(),
            half,
            p_leaf,
            region,
            p_region: p[region.index()],
        }
    }
}

//! Classification metrics as the paper reports them, over a port layout's
//! regions and groups: accuracy over the regions (Table 5), F-score per
//! region (Table 6), F-score per group (Table 7; the paper's U and L), and
//! the confusion matrices behind them.

use serde::{Deserialize, Serialize};

use crate::core::layout::Layout;
use crate::core::localization::Region;

/// Counts of (truth, prediction) pairs over `classes` classes.
///
/// ```
/// use rlcnn::research::metrics::Confusion;
/// let mut c = Confusion::new(2);
/// c.add(0, 0);
/// c.add(0, 1);
/// c.add(1, 1);
/// assert_eq!(c.accuracy(), 2.0 / 3.0);
/// assert_eq!(c.recall(0), 0.5);
/// assert_eq!(c.precision(1), 0.5);
/// ```
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Confusion {
    /// `counts[truth][prediction]`.
    pub counts: Vec<Vec<u64>>,
}

impl Confusion {
    /// An empty matrix of `classes` × `classes`.
    pub fn new(classes: usize) -> Self {
        Confusion {
            counts: vec![vec![0; classes]; classes],
        }
    }

    /// Classes.
    pub fn classes(&self) -> usize {
        self.counts.len()
    }

    /// Counts one window of class `truth` predicted as `prediction`.
    pub fn add(&mut self, truth: usize, prediction: usize) {
        self.counts[truth][prediction] += 1;
    }

    /// Windows counted.
    pub fn total(&self) -> u64 {
        self.counts.iter().flatten().sum()
    }

    /// Fraction on the diagonal (0 when empty).
    pub fn accuracy(&self) -> f64 {
        let diagonal: u64 = (0..self.classes()).map(|i| self.counts[i][i]).sum();
        ratio(diagonal, self.total())
    }

    /// Of the windows predicted as `class`, the fraction that are (0 when none is).
    pub fn precision(&self, class: usize) -> f64 {
        let predicted: u64 = self.counts.iter().map(|row| row[class]).sum();
        ratio(self.counts[class][class], predicted)
    }

    /// Of the windows of `class`, the fraction predicted as it (0 when none exists).
    pub fn recall(&self, class: usize) -> f64 {
        ratio(self.counts[class][class], self.counts[class].iter().sum())
    }

    /// F1: the harmonic mean of precision and recall (0 when both are 0).
    pub fn f_score(&self, class: usize) -> f64 {
        let (p, r) = (self.precision(class), self.recall(class));
        if p + r == 0.0 {
            0.0
        } else {
            2.0 * p * r / (p + r)
        }
    }

    /// A Markdown table, rows = truth, columns = prediction.
    pub fn to_markdown(&self, labels: &[String]) -> String {
        let mut out = String::from("| truth \\ predicted |");
        for l in labels {
            out += &format!(" {l} |");
        }
        out += "\n|---|";
        out += &"---:|".repeat(labels.len());
        out += "\n";
        for (l, row) in labels.iter().zip(&self.counts) {
            out += &format!("| **{l}** |");
            for v in row {
                out += &format!(" {v} |");
            }
            out += "\n";
        }
        out
    }
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

/// The paper's figures for one model on one set of windows, over a
/// layout's regions and groups. The group figures keep the paper's names
/// (`half_f_score`, `halves`): for its layout the groups are the halves U
/// and L.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    /// Windows evaluated.
    pub windows: u64,
    /// Table 5: accuracy over the regions.
    pub accuracy: f64,
    /// Table 6: F-score of each region, in global order.
    pub region_f_score: Vec<f64>,
    /// Table 7: F-score of each group (U and L for the paper's layout).
    pub half_f_score: Vec<f64>,
    /// The region confusion matrix.
    pub regions: Confusion,
    /// The group confusion matrix (upper/lower for the paper's layout).
    pub halves: Confusion,
}

impl Evaluation {
    /// From (truth, prediction) region pairs on the paper's layout; halves
    /// follow from regions.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (Region, Region)>) -> Self {
        let mut regions = Confusion::new(8);
        for (truth, predicted) in pairs {
            regions.add(truth.index(), predicted.index());
        }
        Self::from_regions(regions)
    }

    /// From an 8×8 region confusion matrix (`counts[truth][prediction]`,
    /// R1…R8); the halves' matrix and every figure follow from it.
    ///
    /// # Panics
    /// When `regions` is not 8×8 (callers reading files check that first).
    pub fn from_regions(regions: Confusion) -> Self {
        assert_eq!(regions.classes(), 8, "a region confusion matrix is 8×8");
        Self::for_layout(regions, &Layout::paper()).expect("8 regions fit the paper's layout")
    }

    /// From (truth, prediction) pairs of global region indices of `layout`.
    /// Fails when an index is outside the layout.
    pub fn from_layout_pairs(
        layout: &Layout,
        pairs: impl IntoIterator<Item = (usize, usize)>,
    ) -> Result<Self, String> {
        let n = layout.region_count();
        let mut regions = Confusion::new(n);
        for (truth, predicted) in pairs {
            if truth >= n || predicted >= n {
                return Err(format!(
                    "region index {} is outside layout {:?}'s {n} regions",
                    truth.max(predicted),
                    layout.name
                ));
            }
            regions.add(truth, predicted);
        }
        Self::for_layout(regions, layout)
    }

    /// From a region confusion matrix over `layout`'s regions (global
    /// order); the groups' matrix and every figure follow from it. Fails
    /// when the matrix is not square over the layout's regions.
    pub fn for_layout(regions: Confusion, layout: &Layout) -> Result<Self, String> {
        let n = layout.region_count();
        if regions.classes() != n || regions.counts.iter().any(|row| row.len() != n) {
            return Err(format!(
                "the region confusion matrix is not {n}×{n} (layout {:?}: {})",
                layout.name,
                layout.region_names().join(", ")
            ));
        }
        let group_of: Vec<usize> = (0..n)
            .map(|r| layout.group_of_region(r).map_or(0, |(g, _)| g))
            .collect();
        let mut groups = Confusion::new(layout.group_count());
        for (truth, row) in regions.counts.iter().enumerate() {
            for (predicted, &count) in row.iter().enumerate() {
                groups.counts[group_of[truth]][group_of[predicted]] += count;
            }
        }
        Ok(Evaluation {
            windows: regions.total(),
            accuracy: regions.accuracy(),
            region_f_score: (0..n).map(|c| regions.f_score(c)).collect(),
            half_f_score: (0..groups.classes()).map(|c| groups.f_score(c)).collect(),
            regions,
            halves: groups,
        })
    }

    /// Markdown on the paper's layout: the three tables' figures and both
    /// confusion matrices.
    pub fn to_markdown(&self, title: &str) -> String {
        self.to_markdown_for(title, &Layout::paper())
    }

    /// Markdown with `layout`'s region and group names (the layout this
    /// evaluation was made over).
    pub fn to_markdown_for(&self, title: &str, layout: &Layout) -> String {
        let pct = |v: f64| format!("{:.2}%", 100.0 * v);
        let region_labels: Vec<String> = layout
            .region_names()
            .into_iter()
            .map(str::to_string)
            .collect();
        let group_labels: Vec<String> = layout
            .group_names()
            .into_iter()
            .map(str::to_string)
            .collect();
        let mut out = format!(
            "## {title}\n\n{} windows, accuracy over {} regions **{}**\n\n| | {} | {} |\n|---|{}\n| F-score |",
            self.windows,
            region_labels.len(),
            pct(self.accuracy),
            region_labels.join(" | "),
            group_labels.join(" | "),
            "---:|".repeat(region_labels.len() + group_labels.len())
        );
        for f in self.region_f_score.iter().chain(&self.half_f_score) {
            out += &format!(" {} |", pct(*f));
        }
        out += "\n\nRegions:\n\n";
        out += &self.regions.to_markdown(&region_labels);
        out += if layout.is_paper_shape() && group_labels == ["U", "L"] {
            "\nHalves:\n\n"
        } else {
            "\nGroups:\n\n"
        };
        out += &self.halves.to_markdown(&group_labels);
        out
    }
}

//! Classification metrics as the paper reports them: accuracy over the 8
//! regions (Table 5), F-score per region (Table 6), F-score for U and L
//! (Table 7), and the confusion matrices behind them.

use serde::{Deserialize, Serialize};

use crate::core::localization::{Half, Region};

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

/// The paper's figures for one model on one set of windows.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    /// Windows evaluated.
    pub windows: u64,
    /// Table 5: accuracy over the 8 regions.
    pub accuracy: f64,
    /// Table 6: F-score of R1…R8.
    pub region_f_score: Vec<f64>,
    /// Table 7: F-score of U and L.
    pub half_f_score: Vec<f64>,
    /// The 8-region confusion matrix.
    pub regions: Confusion,
    /// The upper/lower confusion matrix.
    pub halves: Confusion,
}

impl Evaluation {
    /// From (truth, prediction) region pairs; halves follow from regions.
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
        let half =
            |i: usize| usize::from(Region::from_index(i).expect("index < 8").half() == Half::Lower);
        let mut halves = Confusion::new(2);
        for (truth, row) in regions.counts.iter().enumerate() {
            for (predicted, &n) in row.iter().enumerate() {
                halves.counts[half(truth)][half(predicted)] += n;
            }
        }
        Evaluation {
            windows: regions.total(),
            accuracy: regions.accuracy(),
            region_f_score: (0..8).map(|c| regions.f_score(c)).collect(),
            half_f_score: (0..2).map(|c| halves.f_score(c)).collect(),
            regions,
            halves,
        }
    }

    /// Markdown: the three tables' figures and both confusion matrices.
    pub fn to_markdown(&self, title: &str) -> String {
        let pct = |v: f64| format!("{:.2}%", 100.0 * v);
        let region_labels: Vec<String> = (1..=8).map(|i| format!("R{i}")).collect();
        let mut out = format!(
            "## {title}\n\n{} windows, accuracy over 8 regions **{}**\n\n| | {} | U | L |\n|---|{}---:|---:|\n| F-score |",
            self.windows,
            pct(self.accuracy),
            region_labels.join(" | "),
            "---:|".repeat(8)
        );
        for f in self.region_f_score.iter().chain(&self.half_f_score) {
            out += &format!(" {} |", pct(*f));
        }
        out += "\n\nRegions:\n\n";
        out += &self.regions.to_markdown(&region_labels);
        out += "\nHalves:\n\n";
        out += &self.halves.to_markdown(&["U".into(), "L".into()]);
        out
    }
}

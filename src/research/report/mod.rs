//! The paper's Tables 5–7 over many evaluations: `rlcnn eval --json` files
//! (one per model, hold-out and repeat) in, one Markdown document out.
//!
//! RESULTS.md's tables are made this way, so the figures a reader sees are
//! the figures of the evaluation files beside them, not copies typed by hand.
//! Every figure is recomputed from the region confusion matrix of each file,
//! and a file whose stored accuracy disagrees with its matrix is refused.
//!
//! With one evaluation per model and case the tables are the paper's
//! ([`Report::to_markdown`]); with repeats each cell is the mean ± sample
//! standard deviation over them, with the per-repeat figures and the
//! paper's numbers beside ([`repeats`]), and two models compare over the
//! same (hold-out, repeat) pairs ([`paired`]).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::core::layout::Layout;
use crate::core::model::Architecture;
use crate::error::{Error, Result};
use crate::research::metrics::{Confusion, Evaluation};
use crate::research::protocol::HoldOut;

pub mod paired;
pub mod paper;
pub mod repeats;

/// The paper's zero-shot cases (Table 1), numbered 1..=CASES.
pub const CASES: usize = 5;

/// One model's evaluation on one hold-out's windows in one repeat, read
/// from an `rlcnn eval --json` file.
#[derive(Clone, Debug, PartialEq)]
pub struct CaseEvaluation {
    /// The architecture evaluated.
    pub architecture: Architecture,
    /// The case (1-based) when the hold-out is one of the data set's cases;
    /// 0 for another hold-out.
    pub case: usize,
    /// The hold-out ([`HoldOut::describe`]; `case:N` for a case).
    pub hold_out: String,
    /// The repeat (1-based).
    pub repeat: usize,
    /// The layout's names (regions, groups; no points) the matrix is over.
    pub layout: Layout,
    /// What it reached.
    pub evaluation: Evaluation,
    /// The file it was read from, as given.
    pub source: PathBuf,
}

#[derive(Deserialize)]
struct EvalFile {
    architecture: String,
    case: Option<usize>,
    #[serde(default)]
    hold_out: Option<String>,
    #[serde(default)]
    repeat: Option<usize>,
    #[serde(default)]
    region_names: Option<Vec<String>>,
    #[serde(default)]
    group_names: Option<Vec<String>>,
    #[serde(default)]
    regions_per_group: Option<Vec<usize>>,
    split: String,
    evaluation: EvalFigures,
}

/// The names-only layout an evaluation file describes; the paper's when it
/// names none (every file written before layouts were recorded).
fn file_layout(file: &EvalFile, bad: &dyn Fn(String) -> Error) -> Result<Layout> {
    let (regions, groups, shape) = match (
        &file.region_names,
        &file.group_names,
        &file.regions_per_group,
    ) {
        (None, None, None) => {
            let mut paper = Layout::paper();
            for group in &mut paper.groups {
                for region in &mut group.regions {
                    region.points.clear();
                }
            }
            return Ok(paper);
        }
        (Some(r), Some(g), Some(s)) => (r, g, s),
        _ => {
            return Err(bad(
                "region_names, group_names and regions_per_group come together".into(),
            ))
        }
    };
    if groups.len() != shape.len() || shape.iter().sum::<usize>() != regions.len() {
        return Err(bad(format!(
            "regions_per_group {shape:?} does not fit {} group_names and {} region_names",
            groups.len(),
            regions.len()
        )));
    }
    let mut layout = Layout::from_shape(shape);
    layout.name = "evaluated".into();
    let mut names = regions.iter();
    for (group, name) in layout.groups.iter_mut().zip(groups) {
        group.name = name.clone();
        for region in &mut group.regions {
            region.name = names.next().expect("counted above").clone();
        }
    }
    layout
        .validate()
        .map_err(|e| bad(format!("its layout: {e}")))?;
    Ok(layout)
}

#[derive(Deserialize)]
struct EvalFigures {
    windows: u64,
    accuracy: f64,
    regions: Confusion,
}

impl CaseEvaluation {
    /// Reads an `rlcnn eval --json` file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(path, &text)
    }

    /// Parses the text of an `rlcnn eval --json` file; `path` names it in errors.
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let bad = |reason: String| Error::input(path, reason);
        let file: EvalFile = serde_json::from_str(text)
            .map_err(|e| bad(format!("not an `rlcnn eval --json` file: {e}")))?;
        let architecture = Architecture::parse(&file.architecture).ok_or_else(|| {
            bad(format!(
                "architecture {:?} is none of {}",
                file.architecture,
                Architecture::names()
            ))
        })?;
        // A file without a hold-out is one case of the paper's five.
        let (case, hold_out) = match (&file.hold_out, file.case) {
            (None, Some(c)) if (1..=CASES).contains(&c) => (c, format!("case:{c}")),
            (None, Some(c)) => return Err(bad(format!("case {c} is not one of 1..={CASES}"))),
            (None, None) => return Err(bad("names neither a case nor a hold_out".into())),
            (Some(text), case) => {
                let parsed = HoldOut::parse(text).map_err(|e| bad(format!("hold_out: {e}")))?;
                if parsed.case() != case {
                    return Err(bad(format!(
                        "case {case:?} disagrees with hold_out {text:?}"
                    )));
                }
                (case.unwrap_or(0), parsed.describe())
            }
        };
        let repeat = match file.repeat {
            None => 1,
            Some(0) => return Err(bad("repeat 0: repeats count from 1".into())),
            Some(r) => r,
        };
        if file.split != "test" {
            return Err(bad(format!(
                "split {:?}: the tables are over a case's zero-shot points, written by `rlcnn eval --split test`",
                file.split
            )));
        }
        let layout = file_layout(&file, &bad)?;
        let evaluation =
            Evaluation::for_layout(file.evaluation.regions, &layout).map_err(|_| {
                let n = layout.region_count();
                bad(format!(
                    "evaluation.regions.counts is not an {n}×{n} matrix ({})",
                    layout.region_names().join(", ")
                ))
            })?;
        if evaluation.windows == 0 {
            // An accuracy over no windows is no figure: averaging it in
            // would pull every mean and paired difference toward 0.
            return Err(bad(
                "evaluation.windows is 0: the evaluation scored no windows".into(),
            ));
        }
        if evaluation.windows != file.evaluation.windows
            || (evaluation.accuracy - file.evaluation.accuracy).abs() > 1e-9
        {
            return Err(bad(format!(
                "evaluation.windows and .accuracy ({}, {}) disagree with evaluation.regions ({}, {})",
                file.evaluation.windows,
                file.evaluation.accuracy,
                evaluation.windows,
                evaluation.accuracy
            )));
        }
        Ok(CaseEvaluation {
            architecture,
            case,
            hold_out,
            repeat,
            layout,
            evaluation,
            source: path.to_path_buf(),
        })
    }
}

/// Evaluations of up to seven models on hold-outs (the paper's five cases,
/// or any other) and repeats, at most one per (model, hold-out, repeat),
/// rendered as the paper's Tables 5–7.
///
/// ```
/// use rlcnn::research::metrics::{Confusion, Evaluation};
/// use rlcnn::core::model::Architecture;
/// use rlcnn::research::report::{CaseEvaluation, Report};
///
/// let mut regions = Confusion::new(8);
/// for r in 0..8 {
///     regions.add(r, r);
///     regions.add(r, (r + 1) % 8);
/// }
/// let cell = CaseEvaluation {
///     architecture: Architecture::Gru,
///     case: 2,
///     hold_out: "case:2".into(),
///     repeat: 1,
///     layout: rlcnn::core::layout::Layout::paper(),
///     evaluation: Evaluation::from_regions(regions),
///     source: "gru-case2.eval.json".into(),
/// };
/// let report = Report::new(vec![cell])?;
/// assert!(report.to_markdown().contains("| 2 | 16 | **50.00 %** |"));
/// # Ok::<(), rlcnn::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct Report {
    /// Sorted by case (then hold-out), repeat, then the paper's column order.
    cells: Vec<CaseEvaluation>,
}

impl CaseEvaluation {
    /// What was evaluated on: "case 2", "case 2, repeat 3" or
    /// "one-per-region:4, repeat 3".
    pub fn on_what(&self) -> String {
        let base = if self.case > 0 {
            format!("case {}", self.case)
        } else {
            self.hold_out.clone()
        };
        if self.repeat == 1 {
            base
        } else {
            format!("{base}, repeat {}", self.repeat)
        }
    }
}

impl Report {
    /// Refuses two evaluations of the same model on the same hold-out and
    /// repeat, and evaluations over different layouts, naming both files.
    pub fn new(mut cells: Vec<CaseEvaluation>) -> Result<Self> {
        cells.sort_by(|a, b| {
            (a.case, &a.hold_out, a.repeat, column(a.architecture)).cmp(&(
                b.case,
                &b.hold_out,
                b.repeat,
                column(b.architecture),
            ))
        });
        for pair in cells.windows(2) {
            let key = |c: &CaseEvaluation| (c.hold_out.clone(), c.repeat, c.architecture);
            if key(&pair[0]) == key(&pair[1]) {
                return Err(Error::InvalidArgument(format!(
                    "{} and {} both evaluate {} on {}: pass one of them",
                    pair[0].source.display(),
                    pair[1].source.display(),
                    pair[0].architecture,
                    pair[0].on_what()
                )));
            }
        }
        let names = |c: &CaseEvaluation| {
            (
                c.layout.region_names().join(","),
                c.layout.group_names().join(","),
                c.layout.shape(),
            )
        };
        if let Some(other) = cells.iter().find(|c| names(c) != names(&cells[0])) {
            return Err(Error::InvalidArgument(format!(
                "{} evaluates regions {} (groups {}), {} regions {} (groups {}): one report is over one layout",
                cells[0].source.display(),
                cells[0].layout.region_names().join(","),
                cells[0].layout.group_names().join(","),
                other.source.display(),
                other.layout.region_names().join(","),
                other.layout.group_names().join(",")
            )));
        }
        Ok(Report { cells })
    }

    /// Every evaluation, sorted by case (then hold-out), repeat and model.
    pub fn cells(&self) -> &[CaseEvaluation] {
        &self.cells
    }

    /// Whether these are the paper's tables: one evaluation per model and
    /// case, repeat 1, on the paper's layout. [`Report::to_markdown`] then
    /// prints the tables as they always were; otherwise over repeats.
    pub fn is_single_run(&self) -> bool {
        self.cells.iter().all(|c| {
            c.repeat == 1
                && c.case > 0
                && c.layout.region_names() == Layout::paper().region_names()
                && c.layout.group_names() == ["U", "L"]
        })
    }

    /// Reads every file, then checks as [`Report::new`] does.
    pub fn read(paths: &[PathBuf]) -> Result<Self> {
        Self::new(
            paths
                .iter()
                .map(|p| CaseEvaluation::read(p))
                .collect::<Result<_>>()?,
        )
    }

    /// The evaluation of `architecture` on `case`, if one was given.
    pub fn get(&self, architecture: Architecture, case: usize) -> Option<&Evaluation> {
        self.cells
            .iter()
            .find(|c| c.architecture == architecture && c.case == case)
            .map(|c| &c.evaluation)
    }

    /// The models with at least one evaluation, in the paper's column order.
    fn models(&self, case: Option<usize>) -> Vec<Architecture> {
        Architecture::ALL
            .into_iter()
            .filter(|&a| {
                self.cells
                    .iter()
                    .any(|c| c.architecture == a && case.is_none_or(|k| c.case == k))
            })
            .collect()
    }

    fn cases(&self) -> Vec<usize> {
        let mut cases: Vec<usize> = self.cells.iter().map(|c| c.case).collect();
        cases.dedup();
        cases
    }

    /// The tables: [`Report::single_run_markdown`] for one run per model
    /// and case ([`Report::is_single_run`]), else [`repeats::markdown`].
    pub fn to_markdown(&self) -> String {
        if self.is_single_run() {
            self.single_run_markdown()
        } else {
            repeats::markdown(self)
        }
    }

    /// Table 5 (accuracy per case, with the mean over the five cases for the
    /// models evaluated on all of them), then Tables 6 and 7 for each case.
    /// The best figure of each row is bold; a model not evaluated on a case
    /// shows "–".
    pub fn single_run_markdown(&self) -> String {
        let models = self.models(None);
        let mut out = String::from("### Table 5: zero-shot accuracy over the 8 regions\n\n");
        out += &header("case | windows", &models);
        for case in self.cases() {
            let windows: Vec<u64> = models
                .iter()
                .filter_map(|&a| self.get(a, case).map(|e| e.windows))
                .collect();
            let (low, high) = (windows.iter().min(), windows.iter().max());
            let windows = match (low, high) {
                (Some(l), Some(h)) if l == h => l.to_string(),
                (Some(l), Some(h)) => format!("{l}–{h}"),
                _ => unreachable!("a listed case has an evaluation"),
            };
            let figures = models
                .iter()
                .map(|&a| self.get(a, case).map(|e| e.accuracy))
                .collect::<Vec<_>>();
            out += &row(&format!("{case} | {windows}"), &figures);
        }
        let means: Vec<Option<f64>> = models
            .iter()
            .map(|&a| {
                let accuracies: Vec<f64> = (1..=CASES)
                    .filter_map(|case| self.get(a, case).map(|e| e.accuracy))
                    .collect();
                (accuracies.len() == CASES).then(|| accuracies.iter().sum::<f64>() / CASES as f64)
            })
            .collect();
        out += &row(&format!("mean of 1–{CASES} |"), &means);
        out += "\nThe mean is over the five cases, unweighted as in the paper, for the models evaluated on all five.\n";

        for case in self.cases() {
            let models = self.models(Some(case));
            let evaluations: Vec<&Evaluation> = models
                .iter()
                .map(|&a| self.get(a, case).expect("listed for this case"))
                .collect();
            out += &format!("\n### Table 6: F-score per region, case {case}\n\n");
            out += &header("region", &models);
            for region in 0..8 {
                let figures: Vec<Option<f64>> = evaluations
                    .iter()
                    .map(|e| Some(e.region_f_score[region]))
                    .collect();
                out += &row(&format!("R{}", region + 1), &figures);
            }
            out +=
                &format!("\n### Table 7: F-score of the upper and lower halves, case {case}\n\n");
            out += &header("half", &models);
            for (half, label) in ["U", "L"].iter().enumerate() {
                let figures: Vec<Option<f64>> = evaluations
                    .iter()
                    .map(|e| Some(e.half_f_score[half]))
                    .collect();
                out += &row(label, &figures);
            }
        }
        out += &self.generated_by();
        out
    }

    /// The closing line naming every file read.
    pub(crate) fn generated_by(&self) -> String {
        let mut out = String::from("\nGenerated by `rlcnn report");
        for cell in &self.cells {
            out += &format!(" {}", cell.source.display());
        }
        out += "`.\n";
        out
    }
}

pub(crate) fn column(architecture: Architecture) -> usize {
    Architecture::ALL
        .iter()
        .position(|&a| a == architecture)
        .expect("ALL lists every architecture")
}

pub(crate) fn percent(value: f64) -> String {
    format!("{:.2} %", 100.0 * value)
}

pub(crate) fn header(first: &str, models: &[Architecture]) -> String {
    let columns = first.split(" | ").count() + models.len();
    let mut out = format!("| {first} |");
    for &a in models {
        out += &format!(" {} |", a.paper_name());
    }
    out += "\n|";
    out += &" --- |".repeat(columns);
    out += "\n";
    out
}

/// A row of percentages; the best (as printed, so ties at two decimals are
/// all bold) in bold, a missing figure as "–".
pub(crate) fn row(first: &str, figures: &[Option<f64>]) -> String {
    let best = figures
        .iter()
        .flatten()
        .copied()
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
        .map(percent);
    let mut out = format!("| {first} |");
    for figure in figures {
        out += &match figure.map(percent) {
            Some(text) if Some(&text) == best.as_ref() => format!(" **{text}** |"),
            Some(text) => format!(" {text} |"),
            None => " – |".into(),
        };
    }
    out += "\n";
    out
}

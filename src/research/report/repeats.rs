//! Tables 5–7 over repeated runs: each cell the mean ± sample standard
//! deviation over repeats, the per-repeat figures, and the paper's numbers
//! beside (for its layout and cases).

use serde::Serialize;

use super::{header, paper, percent, CaseEvaluation, Report};
use crate::core::model::Architecture;
use crate::research::protocol::stats::MeanSd;

/// One model on one hold-out, over its repeats.
#[derive(Clone, Debug, Serialize)]
pub struct RepeatedRuns {
    /// The model (`rl-cnn`, …).
    pub model: String,
    /// The hold-out ([`crate::research::protocol::HoldOut::describe`]).
    pub hold_out: String,
    /// The case, when the hold-out is one (else `None`).
    pub case: Option<usize>,
    /// The repeats, ascending.
    pub repeats: Vec<usize>,
    /// Windows evaluated in each repeat.
    pub windows: Vec<u64>,
    /// Accuracy of each repeat.
    pub accuracy: Vec<f64>,
    /// Their mean ± sd.
    pub accuracy_summary: MeanSd,
    /// Each region's F-score, mean ± sd over repeats.
    pub region_f_score: Vec<MeanSd>,
    /// Each group's F-score, mean ± sd over repeats.
    pub group_f_score: Vec<MeanSd>,
    /// The paper's Table 5 figure for this model and case, where it has one.
    pub paper_accuracy: Option<f64>,
    /// The evaluation files, per repeat.
    pub sources: Vec<String>,
}

/// Whether the report's layout and hold-outs are the paper's (so its
/// figures can stand beside ours).
fn paper_comparable(report: &Report) -> bool {
    report.cells.iter().all(|c| {
        (1..=paper::TABLE_5.len()).contains(&c.case)
            && c.layout.region_names() == ["R1", "R2", "R3", "R4", "R5", "R6", "R7", "R8"]
            && c.layout.group_names() == ["U", "L"]
    })
}

/// The hold-outs in report order, each with its case number (0: none).
fn hold_outs(report: &Report) -> Vec<(usize, String)> {
    let mut out: Vec<(usize, String)> = Vec::new();
    for c in &report.cells {
        if !out.iter().any(|(_, h)| *h == c.hold_out) {
            out.push((c.case, c.hold_out.clone()));
        }
    }
    out
}

fn models(report: &Report) -> Vec<Architecture> {
    Architecture::ALL
        .into_iter()
        .filter(|&a| report.cells.iter().any(|c| c.architecture == a))
        .collect()
}

fn runs_of<'a>(report: &'a Report, model: Architecture, hold_out: &str) -> Vec<&'a CaseEvaluation> {
    report
        .cells
        .iter()
        .filter(|c| c.architecture == model && c.hold_out == hold_out)
        .collect()
}

fn summary_of(values: &[f64]) -> MeanSd {
    MeanSd::of(values).expect("a listed cell has a run")
}

/// Every (model, hold-out) with its repeats, in the report's order.
pub fn repeated_runs(report: &Report) -> Vec<RepeatedRuns> {
    let comparable = paper_comparable(report);
    let mut out = Vec::new();
    for (case, hold_out) in hold_outs(report) {
        for model in models(report) {
            let runs = runs_of(report, model, &hold_out);
            if runs.is_empty() {
                continue;
            }
            let accuracy: Vec<f64> = runs.iter().map(|c| c.evaluation.accuracy).collect();
            let per = |f: &dyn Fn(&CaseEvaluation) -> &Vec<f64>| -> Vec<MeanSd> {
                (0..f(runs[0]).len())
                    .map(|k| summary_of(&runs.iter().map(|c| f(c)[k]).collect::<Vec<_>>()))
                    .collect()
            };
            out.push(RepeatedRuns {
                model: model.as_str().into(),
                hold_out: hold_out.clone(),
                case: (case > 0).then_some(case),
                repeats: runs.iter().map(|c| c.repeat).collect(),
                windows: runs.iter().map(|c| c.evaluation.windows).collect(),
                accuracy_summary: summary_of(&accuracy),
                accuracy,
                region_f_score: per(&|c| &c.evaluation.region_f_score),
                group_f_score: per(&|c| &c.evaluation.half_f_score),
                paper_accuracy: comparable.then(|| paper::accuracy(model, case)).flatten(),
                sources: runs
                    .iter()
                    .map(|c| c.source.display().to_string())
                    .collect(),
            });
        }
    }
    out
}

/// `70.12 ± 1.03 %`, or `70.12 %` for one run.
fn mean_sd_text(m: &MeanSd) -> String {
    match m.sd {
        Some(sd) => format!("{:.2} ± {:.2} %", 100.0 * m.mean, 100.0 * sd),
        None => percent(m.mean),
    }
}

/// A row of mean ± sd cells, the best mean (as printed) in bold.
fn summary_row(first: &str, cells: &[Option<MeanSd>]) -> String {
    let best = cells
        .iter()
        .flatten()
        .map(|m| m.mean)
        .fold(None, |b: Option<f64>, v| Some(b.map_or(v, |b| b.max(v))))
        .map(percent);
    let mut out = format!("| {first} |");
    for cell in cells {
        out += &match cell {
            Some(m) if Some(percent(m.mean)) == best => format!(" **{}** |", mean_sd_text(m)),
            Some(m) => format!(" {} |", mean_sd_text(m)),
            None => " – |".into(),
        };
    }
    out + "\n"
}

/// A row of the paper's figures (percentages, "–" where it gives none).
fn paper_row(first: &str, cells: &[Option<f64>]) -> String {
    let mut out = format!("| {first} |");
    for cell in cells {
        out += &match cell {
            Some(v) => format!(" {} |", percent(*v)),
            None => " – |".into(),
        };
    }
    out + "\n"
}

fn range_text(values: impl Iterator<Item = u64> + Clone) -> String {
    let (low, high) = (values.clone().min(), values.max());
    match (low, high) {
        (Some(l), Some(h)) if l == h => l.to_string(),
        (Some(l), Some(h)) => format!("{l}–{h}"),
        _ => "–".into(),
    }
}

/// For each repeat in which `model` has every hold-out of `hold_outs`, the
/// mean over them of `figure`; then mean ± sd over those repeats.
fn across_hold_outs(
    report: &Report,
    model: Architecture,
    hold_outs: &[(usize, String)],
    figure: &dyn Fn(&CaseEvaluation) -> f64,
    every: bool,
) -> Option<MeanSd> {
    let mut repeats: Vec<usize> = report.cells.iter().map(|c| c.repeat).collect();
    repeats.sort_unstable();
    repeats.dedup();
    let per_repeat: Vec<f64> = repeats
        .into_iter()
        .filter_map(|r| {
            let values: Vec<f64> = hold_outs
                .iter()
                .filter_map(|(_, h)| {
                    report
                        .cells
                        .iter()
                        .find(|c| c.architecture == model && c.repeat == r && &c.hold_out == h)
                        .map(figure)
                })
                .collect();
            let complete = if every {
                values.len() == hold_outs.len()
            } else {
                !values.is_empty()
            };
            complete.then(|| values.iter().sum::<f64>() / values.len() as f64)
        })
        .collect();
    MeanSd::of(&per_repeat)
}

fn hold_out_label(case: usize, hold_out: &str) -> String {
    if case > 0 {
        case.to_string()
    } else {
        format!("`{hold_out}`")
    }
}

/// Tables 5–7 over repeats: Table 5 per hold-out (mean ± sd, the paper's
/// figure beside), its per-repeat figures, Tables 6 and 7 averaged over
/// hold-outs within each repeat, then mean ± sd over repeats.
pub fn markdown(report: &Report) -> String {
    let models = models(report);
    let holds = hold_outs(report);
    let comparable = paper_comparable(report);
    let layout = &report.cells[0].layout;
    let runs = repeated_runs(report);
    let cell = |model: Architecture, hold_out: &str| {
        runs.iter()
            .find(|r| r.model == model.as_str() && r.hold_out == hold_out)
    };
    let mut out = format!(
        "### Table 5: zero-shot accuracy over the {} regions, mean ± sd over repeats\n\n",
        layout.region_count()
    );
    out += &header("hold-out | windows | repeats", &models);
    for (case, hold_out) in &holds {
        let here: Vec<&RepeatedRuns> = models.iter().filter_map(|&m| cell(m, hold_out)).collect();
        let windows = range_text(here.iter().flat_map(|r| r.windows.iter().copied()));
        let repeats = range_text(here.iter().map(|r| r.repeats.len() as u64));
        let cells: Vec<Option<MeanSd>> = models
            .iter()
            .map(|&m| cell(m, hold_out).map(|r| r.accuracy_summary.clone()))
            .collect();
        out += &summary_row(
            &format!(
                "{} | {windows} | {repeats}",
                hold_out_label(*case, hold_out)
            ),
            &cells,
        );
        if comparable {
            let paper: Vec<Option<f64>> =
                models.iter().map(|&m| paper::accuracy(m, *case)).collect();
            out += &paper_row(&format!("{case}, the paper | |"), &paper);
        }
    }
    if holds.len() > 1 {
        let means: Vec<Option<MeanSd>> = models
            .iter()
            .map(|&m| across_hold_outs(report, m, &holds, &|c| c.evaluation.accuracy, true))
            .collect();
        out += &summary_row(&format!("mean of the {} | |", holds.len()), &means);
        let all_five = comparable && holds.len() == paper::TABLE_5.len();
        if all_five {
            let paper: Vec<Option<f64>> = models
                .iter()
                .map(|&m| Some(paper::mean_accuracy(m)))
                .collect();
            out += &paper_row("mean, the paper | |", &paper);
        }
    }
    out += "\nEach cell: the mean ± sample standard deviation over repeats (one run: its figure). \
The mean row averages each repeat's hold-outs (repeats with all of them), then over repeats.";
    if comparable {
        out += " The paper's rows are its Table 5 (its data, one figure per case).";
    }
    out += "\n\n### Table 5 per repeat\n\n";
    out += &header("hold-out | repeat", &models);
    let mut repeats: Vec<(usize, String, usize)> = report
        .cells
        .iter()
        .map(|c| (c.case, c.hold_out.clone(), c.repeat))
        .collect();
    repeats.dedup();
    for (case, hold_out, repeat) in repeats {
        let figures: Vec<Option<f64>> = models
            .iter()
            .map(|&m| {
                report
                    .cells
                    .iter()
                    .find(|c| c.architecture == m && c.hold_out == hold_out && c.repeat == repeat)
                    .map(|c| c.evaluation.accuracy)
            })
            .collect();
        out += &super::row(
            &format!("{} | {repeat}", hold_out_label(case, &hold_out)),
            &figures,
        );
    }
    let per_region = |k: usize| -> Vec<Option<MeanSd>> {
        models
            .iter()
            .map(|&m| {
                across_hold_outs(
                    report,
                    m,
                    &holds,
                    &|c| c.evaluation.region_f_score[k],
                    false,
                )
            })
            .collect()
    };
    out += &format!(
        "\n### Table 6: F-score per region, averaged over the {} hold-out{}, mean ± sd over repeats\n\n",
        holds.len(),
        if holds.len() == 1 { "" } else { "s" }
    );
    out += &header("region", &models);
    for (k, name) in layout.region_names().iter().enumerate() {
        out += &summary_row(name, &per_region(k));
        if comparable {
            let paper: Vec<Option<f64>> = models
                .iter()
                .map(|&m| paper::region_f_score(m, k))
                .collect();
            out += &paper_row(&format!("{name}, the paper"), &paper);
        }
    }
    let per_group = |k: usize| -> Vec<Option<MeanSd>> {
        models
            .iter()
            .map(|&m| across_hold_outs(report, m, &holds, &|c| c.evaluation.half_f_score[k], false))
            .collect()
    };
    out += &format!(
        "\n### Table 7: F-score per group, averaged over the {} hold-out{}, mean ± sd over repeats\n\n",
        holds.len(),
        if holds.len() == 1 { "" } else { "s" }
    );
    out += &header("group", &models);
    for (k, name) in layout.group_names().iter().enumerate() {
        out += &summary_row(name, &per_group(k));
        if comparable {
            let paper: Vec<Option<f64>> =
                models.iter().map(|&m| paper::half_f_score(m, k)).collect();
            out += &paper_row(&format!("{name}, the paper"), &paper);
        }
    }
    out += "\nEach repeat's F-scores are averaged over the hold-outs it has; ± is over repeats.";
    if comparable {
        out += " The paper gives Tables 6 and 7 for three models, without saying which case.";
    }
    out += "\n";
    out += &report.generated_by();
    out
}

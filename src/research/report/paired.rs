//! Two models compared over the same (hold-out, repeat) pairs: the
//! per-pair differences of accuracy, their mean, and a seeded percentile
//! bootstrap 95 % interval of the mean.

use serde::Serialize;

use super::Report;
use crate::core::model::Architecture;
use crate::error::{Error, Result};
use crate::research::protocol::stats::{
    paired, PairedComparison, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED,
};

/// One (hold-out, repeat) both models were evaluated on.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PairedRun {
    /// The hold-out.
    pub hold_out: String,
    /// The repeat.
    pub repeat: usize,
    /// The first model's accuracy.
    pub first: f64,
    /// The second model's.
    pub second: f64,
    /// First minus second.
    pub difference: f64,
}

/// The first model against the second.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Pairing {
    /// The first model (`rl-cnn`, …).
    pub first: String,
    /// The second model.
    pub second: String,
    /// The pairs, in the report's order.
    pub pairs: Vec<PairedRun>,
    /// Their statistics.
    pub comparison: PairedComparison,
}

/// Parses `rl-cnn,bn-dcnn`.
pub fn parse_pair(text: &str) -> std::result::Result<(Architecture, Architecture), String> {
    let (a, b) = text
        .split_once(',')
        .ok_or_else(|| format!("{text:?}: expected two models, e.g. rl-cnn,bn-dcnn"))?;
    let model = |name: &str| {
        Architecture::parse(name.trim())
            .ok_or_else(|| format!("{text:?}: {name:?} is none of {}", Architecture::names()))
    };
    let (a, b) = (model(a)?, model(b)?);
    if a == b {
        return Err(format!("{text:?}: a model compared with itself"));
    }
    Ok((a, b))
}

/// Compares `first` with `second` over every (hold-out, repeat) both have,
/// with [`BOOTSTRAP_RESAMPLES`] resamples seeded with [`BOOTSTRAP_SEED`].
/// Fails when they share none.
pub fn compare(report: &Report, first: Architecture, second: Architecture) -> Result<Pairing> {
    let pairs: Vec<PairedRun> = report
        .cells
        .iter()
        .filter(|c| c.architecture == first)
        .filter_map(|a| {
            let b = report.cells.iter().find(|b| {
                b.architecture == second && b.hold_out == a.hold_out && b.repeat == a.repeat
            })?;
            Some(PairedRun {
                hold_out: a.hold_out.clone(),
                repeat: a.repeat,
                first: a.evaluation.accuracy,
                second: b.evaluation.accuracy,
                difference: a.evaluation.accuracy - b.evaluation.accuracy,
            })
        })
        .collect();
    let comparison = paired(
        pairs.iter().map(|p| p.difference).collect(),
        BOOTSTRAP_RESAMPLES,
        BOOTSTRAP_SEED,
    )
    .ok_or_else(|| {
        Error::InvalidArgument(format!(
            "--paired {},{}: no hold-out and repeat has an evaluation of both",
            first.as_str(),
            second.as_str()
        ))
    })?;
    Ok(Pairing {
        first: first.as_str().into(),
        second: second.as_str().into(),
        pairs,
        comparison,
    })
}

fn points(v: f64) -> String {
    format!("{:+.2}", 100.0 * v)
}

/// The comparison as Markdown: the pairs, then the mean difference, its
/// sample sd and the bootstrap interval, in percentage points.
pub fn markdown(pairing: &Pairing) -> String {
    let name =
        |m: &str| Architecture::parse(m).map_or(m.to_string(), |a| a.paper_name().to_string());
    let (a, b) = (name(&pairing.first), name(&pairing.second));
    let mut out = format!(
        "\n### Paired comparison: {a} − {b}, accuracy\n\n| hold-out | repeat | {a} | {b} | difference (points) |\n| --- | --- | --- | --- | --- |\n"
    );
    for p in &pairing.pairs {
        out += &format!(
            "| `{}` | {} | {} | {} | {} |\n",
            p.hold_out,
            p.repeat,
            super::percent(p.first),
            super::percent(p.second),
            points(p.difference)
        );
    }
    let c = &pairing.comparison;
    out += &format!(
        "\nOver {} (hold-out, repeat) pair{}: mean difference **{} points**{}, bootstrap 95 % interval [{}, {}] points ({} resamples of the pairs, seed {}, percentile method).\n",
        c.differences.len(),
        if c.differences.len() == 1 { "" } else { "s" },
        points(c.mean),
        c.sd.map_or(String::new(), |sd| format!(" (sd {:.2})", 100.0 * sd)),
        points(c.interval_95.0),
        points(c.interval_95.1),
        c.resamples,
        c.seed
    );
    out
}

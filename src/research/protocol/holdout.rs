//! What a run holds out of training: the zero-shot test set's definition.

use crate::core::layout::Layout;
use crate::core::rng::SplitMix64;

/// The points (or joint configurations) a run never trains or validates on.
///
/// Written on the command line and in the weights' metadata as text that
/// [`HoldOut::parse`] reads back ([`HoldOut::describe`]):
///
/// ```
/// use rlcnn::research::protocol::HoldOut;
/// for text in ["case:2", "points:R1.2,R5.3", "one-per-region:7", "configurations:A,B"] {
///     assert_eq!(HoldOut::parse(text).unwrap().describe(), text);
/// }
/// ```
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum HoldOut {
    /// These points, by name (`R1.2`).
    Points(Vec<String>),
    /// One point of every region, drawn with this seed.
    OnePerRegion {
        /// The draw's seed.
        seed: u64,
    },
    /// Every window recorded in these joint configurations.
    Configurations(Vec<String>),
    /// Preset `n` (1-based) of the data set's named cases (for the
    /// synthetic set, the paper's five).
    Case(usize),
}

/// A hold-out resolved against a layout: what the test set is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ResolvedHoldOut {
    /// Global point indices held out, ascending.
    pub points: Vec<usize>,
    /// Configuration names held out.
    pub configurations: Vec<String>,
    /// [`HoldOut::describe`] of what was resolved.
    pub description: String,
}

impl ResolvedHoldOut {
    /// Whether a window at `point` recorded in `configuration` is held out.
    pub fn holds(&self, point: usize, configuration: Option<&str>) -> bool {
        self.points.binary_search(&point).is_ok()
            || configuration.is_some_and(|c| self.configurations.iter().any(|h| h == c))
    }
}

/// The comma-separated names of `list`, the whole hold-out `text` named in errors.
fn names(list: &str, text: &str) -> Result<Vec<String>, String> {
    let names: Vec<String> = list.split(',').map(|s| s.trim().to_string()).collect();
    if names.iter().any(String::is_empty) {
        return Err(format!("hold-out {text:?}: an empty name in the list"));
    }
    Ok(names)
}

impl HoldOut {
    /// Parses `case:N`, `points:R1.2,R5.3`, `one-per-region:SEED` or
    /// `configurations:A,B`.
    pub fn parse(text: &str) -> Result<HoldOut, String> {
        let usage = "expected case:N, points:NAME,…, one-per-region:SEED or configurations:NAME,…";
        let (kind, value) = text
            .split_once(':')
            .ok_or_else(|| format!("hold-out {text:?}: {usage}"))?;
        match kind {
            "case" => match value.parse::<usize>() {
                Ok(n) if n >= 1 => Ok(HoldOut::Case(n)),
                _ => Err(format!(
                    "hold-out {text:?}: the case is a whole number from 1"
                )),
            },
            "points" => Ok(HoldOut::Points(names(value, text)?)),
            "configurations" => Ok(HoldOut::Configurations(names(value, text)?)),
            "one-per-region" => value
                .parse::<u64>()
                .map(|seed| HoldOut::OnePerRegion { seed })
                .map_err(|_| format!("hold-out {text:?}: the seed is a whole number")),
            _ => Err(format!("hold-out {text:?}: {usage}")),
        }
    }

    /// The text [`HoldOut::parse`] reads back.
    pub fn describe(&self) -> String {
        match self {
            HoldOut::Points(p) => format!("points:{}", p.join(",")),
            HoldOut::OnePerRegion { seed } => format!("one-per-region:{seed}"),
            HoldOut::Configurations(c) => format!("configurations:{}", c.join(",")),
            HoldOut::Case(n) => format!("case:{n}"),
        }
    }

    /// The paper's case number, for [`HoldOut::Case`].
    pub fn case(&self) -> Option<usize> {
        match self {
            HoldOut::Case(n) => Some(*n),
            _ => None,
        }
    }

    /// Resolves the hold-out on `layout`; `cases` are the data set's presets,
    /// case `n` holding out the points `cases[n − 1]` (by name).
    pub fn resolve(
        &self,
        layout: &Layout,
        cases: &[Vec<String>],
    ) -> Result<ResolvedHoldOut, String> {
        let by_name = |list: &[String]| -> Result<Vec<usize>, String> {
            let mut points = list
                .iter()
                .map(|name| {
                    layout.point_index(name).ok_or_else(|| {
                        format!(
                            "hold-out {}: point {name:?} is not in layout {:?}",
                            self.describe(),
                            layout.name
                        )
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            points.sort_unstable();
            points.dedup();
            Ok(points)
        };
        let (points, configurations) = match self {
            HoldOut::Points(list) => (by_name(list)?, Vec::new()),
            HoldOut::Case(n) => {
                let preset = cases.get(n.wrapping_sub(1)).ok_or_else(|| {
                    if cases.is_empty() {
                        format!(
                            "hold-out case:{n}: the data set has no case presets (a set made by `dataset build`); hold points out with --hold-out points:NAME,…, one-per-region:SEED or configurations:NAME,…"
                        )
                    } else {
                        format!(
                            "hold-out case:{n}: the data set has {} case{} (1 to {})",
                            cases.len(),
                            if cases.len() == 1 { "" } else { "s" },
                            cases.len()
                        )
                    }
                })?;
                (by_name(preset)?, Vec::new())
            }
            HoldOut::OnePerRegion { seed } => (one_per_region(layout, *seed)?, Vec::new()),
            HoldOut::Configurations(list) => (Vec::new(), list.clone()),
        };
        Ok(ResolvedHoldOut {
            points,
            configurations,
            description: self.describe(),
        })
    }
}

/// One point of every region, drawn uniformly with `seed` (each region from
/// its own stream, so a region's pick does not depend on the others').
pub fn one_per_region(layout: &Layout, seed: u64) -> Result<Vec<usize>, String> {
    let rng = SplitMix64::new(seed).fork(0x00E0_F5E6);
    let points = layout.points();
    let mut picked = Vec::with_capacity(layout.region_count());
    for (region, _, spec) in layout.regions() {
        let count = spec.points.len();
        if count == 0 {
            return Err(format!(
                "hold-out one-per-region: region {} of layout {:?} has no points",
                spec.name, layout.name
            ));
        }
        let k = (rng.fork(region as u64).next_u64() % count as u64) as usize;
        let first = points
            .iter()
            .find(|p| p.region == region)
            .expect("a region with points has a first one")
            .index;
        picked.push(first + k);
    }
    Ok(picked)
}

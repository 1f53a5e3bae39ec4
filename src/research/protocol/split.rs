//! Train / validation / test splits, each recording kept whole.

use std::collections::{HashMap, HashSet};

use super::holdout::{HoldOut, ResolvedHoldOut};
use crate::core::rng::SplitMix64;

/// Share of the training groups that validate (the paper's 8:2).
pub const VALIDATION_SHARE: f64 = 0.2;

/// What a split needs to know of one window.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ExampleKey<'a> {
    /// Global point index in the layout.
    pub point: usize,
    /// Global region index.
    pub region: usize,
    /// The recording the window was cut from.
    pub recording: &'a str,
    /// The trial, where the labels give one.
    pub trial: Option<&'a str>,
    /// The joint configuration, where the labels give one.
    pub configuration: Option<&'a str>,
}

/// The seed of a split: the data set's seed and a stream for the hold-out
/// and repeat ([`split_seed`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SplitSeed {
    /// The data set's seed (for the synthetic set, its generator's).
    pub dataset: u64,
    /// The stream forked from it.
    pub stream: u64,
}

/// The split's seed for `hold_out` in `repeat` (1-based). For `case:N` it
/// is the stream [`crate::research::synth::split_case_repeat`] draws from,
/// so the synthetic set's cases split as they always have; other hold-outs
/// hash their description.
pub fn split_seed(dataset: u64, hold_out: &HoldOut, repeat: usize) -> SplitSeed {
    let r = repeat.saturating_sub(1) as u64;
    let stream = match hold_out {
        HoldOut::Case(n) => 0xCA5E_0000 + n.saturating_sub(1) as u64 + (r << 20),
        other => fnv1a(other.describe().as_bytes()) ^ r.wrapping_mul(0x9E37_79B9_7F4A_7C15),
    };
    SplitSeed { dataset, stream }
}

/// FNV-1a, 64 bits: a stable hash of a name (std's hasher may change).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xCBF2_9CE4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01B3)
    })
}

/// Which windows train, validate and test.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Split {
    /// Indices of the training windows.
    pub train: Vec<usize>,
    /// Indices of the validation windows.
    pub validation: Vec<usize>,
    /// Indices of the held-out (zero-shot) windows.
    pub test: Vec<usize>,
    /// Windows neither trained on nor tested: not held out themselves, but
    /// cut from a recording that has a held-out window.
    pub excluded: Vec<usize>,
    /// The held-out points (global indices, ascending).
    pub held_out_points: Vec<usize>,
}

/// The group of each window: the windows of one recording are one group
/// (whatever trials it holds), numbered by the recording's first window. A
/// trial lies within a recording: labs number trials per point or per
/// recording, so one trial label across recordings names no single trial.
fn groups(keys: &[ExampleKey]) -> Vec<usize> {
    let mut first_of_recording: HashMap<&str, usize> = HashMap::new();
    keys.iter()
        .enumerate()
        .map(|(i, k)| *first_of_recording.entry(k.recording).or_insert(i))
        .collect()
}

/// Splits windows: those `hold_out` holds are the test set; every other
/// window of a recording that holds one is excluded; the rest go to
/// training or validation by recording (its windows and trials together),
/// one draw per recording in the order recordings first appear, about
/// [`VALIDATION_SHARE`] of them to validation. Fails when a held-out
/// configuration names none of the windows, or nothing is left to train.
pub fn split(
    keys: &[ExampleKey],
    hold_out: &ResolvedHoldOut,
    seed: SplitSeed,
) -> Result<Split, String> {
    for c in &hold_out.configurations {
        if !keys.iter().any(|k| k.configuration == Some(c.as_str())) {
            return Err(format!(
                "hold-out {}: no window is recorded in configuration {c:?}",
                hold_out.description
            ));
        }
    }
    let held = |k: &ExampleKey| hold_out.holds(k.point, k.configuration);
    let held_recordings: HashSet<&str> = keys
        .iter()
        .filter(|k| held(k))
        .map(|k| k.recording)
        .collect();
    let group = groups(keys);
    let mut rng = SplitMix64::new(seed.dataset).fork(seed.stream);
    let mut side: HashMap<usize, bool> = HashMap::new();
    let mut out = Split {
        train: Vec::new(),
        validation: Vec::new(),
        test: Vec::new(),
        excluded: Vec::new(),
        held_out_points: hold_out.points.clone(),
    };
    for (i, k) in keys.iter().enumerate() {
        if held(k) {
            out.test.push(i);
        } else if held_recordings.contains(k.recording) {
            out.excluded.push(i);
        } else if *side
            .entry(group[i])
            .or_insert_with(|| rng.uniform() < VALIDATION_SHARE)
        {
            out.validation.push(i);
        } else {
            out.train.push(i);
        }
    }
    if out.train.is_empty() {
        return Err(format!(
            "hold-out {}: no window is left to train on ({} held out, {} excluded with them, {} validating)",
            hold_out.description,
            out.test.len(),
            out.excluded.len(),
            out.validation.len()
        ));
    }
    Ok(out)
}

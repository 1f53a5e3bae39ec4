//! The zero-shot protocol: hold-outs, grouped splits, repeats, and the
//! statistics of repeated runs, on hand-made keys and the synthetic set.

use std::collections::{HashMap, HashSet};

use rlcnn::core::layout::{Group, Layout, PointSpec, RegionSpec};
use rlcnn::research::protocol::stats::{bootstrap_mean_interval, mean, paired, sample_sd, MeanSd};
use rlcnn::research::protocol::{
    one_per_region, split, split_seed, split_set, ExampleKey, HoldOut, Split,
};
use rlcnn::research::synth::{self, SynthParams};

/// Two groups of three regions, two points each: `A1.1`, `A1.2`, … `B3.2`.
fn layout_2x3() -> Layout {
    let group = |g: &str| Group {
        name: g.into(),
        regions: (1..=3)
            .map(|r| RegionSpec {
                name: format!("{g}{r}"),
                points: (1..=2)
                    .map(|p| PointSpec {
                        name: format!("{g}{r}.{p}"),
                        x_mm: r as f64,
                        y_mm: p as f64,
                    })
                    .collect(),
            })
            .collect(),
    };
    Layout {
        name: "two-by-three".into(),
        groups: vec![group("A"), group("B")],
    }
}

/// Owned labels of a hand-made lab set on [`layout_2x3`]: 12 points, each
/// hit in 4 recordings; some recordings also hold a hit at the next point
/// (a recording with several collisions), trials numbered within a
/// recording, two configurations alternating by recording.
struct LabSet {
    rows: Vec<(usize, String, Option<String>, Option<String>)>,
}

impl LabSet {
    fn new() -> Self {
        let mut rows = Vec::new();
        for point in 0..12 {
            for rec in 0..4 {
                let recording = format!("p{point}-r{rec}.db3");
                let configuration = Some(if rec % 2 == 0 {
                    "elbow-up"
                } else {
                    "elbow-down"
                });
                for trial in 0..3 {
                    rows.push((
                        point,
                        recording.clone(),
                        Some(trial.to_string()),
                        configuration.map(str::to_string),
                    ));
                }
                if rec == 3 {
                    // A second collision in the same recording, at another point.
                    rows.push(((point + 1) % 12, recording.clone(), None, None));
                }
            }
        }
        LabSet { rows }
    }

    fn keys(&self) -> Vec<ExampleKey<'_>> {
        self.rows
            .iter()
            .map(|(point, recording, trial, configuration)| ExampleKey {
                point: *point,
                region: point / 2,
                recording,
                trial: trial.as_deref(),
                configuration: configuration.as_deref(),
            })
            .collect()
    }
}

/// Every index in exactly one part.
fn assert_partition(s: &Split, n: usize) {
    let mut all: Vec<usize> = [&s.train, &s.validation, &s.test, &s.excluded]
        .into_iter()
        .flatten()
        .copied()
        .collect();
    all.sort_unstable();
    assert_eq!(all, (0..n).collect::<Vec<_>>());
}

fn held_out_splits() -> Vec<HoldOut> {
    vec![
        HoldOut::Points(vec!["A1.2".into(), "B3.1".into(), "A2.1".into()]),
        HoldOut::OnePerRegion { seed: 3 },
        HoldOut::OnePerRegion { seed: 4 },
        HoldOut::Configurations(vec!["elbow-down".into()]),
    ]
}

#[test]
fn nothing_held_out_reaches_training_or_validation() {
    let layout = layout_2x3();
    let set = LabSet::new();
    let keys = set.keys();
    for hold_out in held_out_splits() {
        let resolved = hold_out.resolve(&layout, &[]).unwrap();
        for repeat in 1..=3 {
            let s = split(&keys, &resolved, split_seed(9, &hold_out, repeat)).unwrap();
            assert_partition(&s, keys.len());
            let held = |k: &ExampleKey| {
                resolved.points.contains(&k.point)
                    || k.configuration
                        .is_some_and(|c| resolved.configurations.iter().any(|h| h == c))
            };
            let test_recordings: HashSet<&str> =
                s.test.iter().map(|&i| keys[i].recording).collect();
            for &i in s.train.iter().chain(&s.validation) {
                let k = &keys[i];
                assert!(!held(k), "{}: {k:?} trains", hold_out.describe());
                assert!(
                    !test_recordings.contains(k.recording),
                    "{}: {k:?} shares a recording with a test window",
                    hold_out.describe()
                );
            }
            // The test set is exactly the held-out windows.
            let expected: Vec<usize> = (0..keys.len()).filter(|&i| held(&keys[i])).collect();
            assert_eq!(s.test, expected, "{}", hold_out.describe());
            assert!(!s.test.is_empty() && !s.validation.is_empty());
        }
    }
    // The recordings with a second collision put their other window aside.
    let points = HoldOut::Points(vec!["A1.2".into()]);
    let s = split(
        &keys,
        &points.resolve(&layout, &[]).unwrap(),
        split_seed(9, &points, 1),
    )
    .unwrap();
    assert!(s.excluded.iter().any(|&i| keys[i].point != 1));
}

#[test]
fn a_recording_never_straddles_train_and_validation() {
    let set = LabSet::new();
    let keys = set.keys();
    let hold_out = HoldOut::Points(vec!["B1.1".into()]);
    let resolved = hold_out.resolve(&layout_2x3(), &[]).unwrap();
    let mut shares = Vec::new();
    for repeat in 1..=20 {
        let s = split(
            &keys,
            &resolved,
            split_seed(repeat as u64, &hold_out, repeat),
        )
        .unwrap();
        // One side per recording, whatever trials it holds.
        let mut by_recording: HashMap<&str, bool> = HashMap::new();
        for (part, validating) in [(&s.train, false), (&s.validation, true)] {
            for &i in part {
                let k = &keys[i];
                assert_eq!(
                    *by_recording.entry(k.recording).or_insert(validating),
                    validating,
                    "repeat {repeat}: recording {} on both sides",
                    k.recording
                );
            }
        }
        shares.push(s.validation.len() as f64 / (s.train.len() + s.validation.len()) as f64);
    }
    // About 2 in 10 validate.
    let share = mean(&shares).unwrap();
    assert!((0.12..0.28).contains(&share), "{share}");
}

#[test]
fn repeats_differ_in_their_split_but_not_in_their_test_set() {
    let set = LabSet::new();
    let keys = set.keys();
    let hold_out = HoldOut::OnePerRegion { seed: 1 };
    let resolved = hold_out.resolve(&layout_2x3(), &[]).unwrap();
    let splits: Vec<Split> = (1..=5)
        .map(|r| split(&keys, &resolved, split_seed(7, &hold_out, r)).unwrap())
        .collect();
    for (a, b) in splits.iter().zip(&splits[1..]) {
        assert_eq!(a.test, b.test);
        assert_ne!(a.validation, b.validation);
    }
    // The same repeat splits the same way every time.
    assert_eq!(
        split(&keys, &resolved, split_seed(7, &hold_out, 2)).unwrap(),
        splits[1]
    );
}

#[test]
fn one_per_region_picks_one_point_of_every_region() {
    for layout in [Layout::paper(), layout_2x3()] {
        let mut picks = HashSet::new();
        for seed in 0..20 {
            let picked = one_per_region(&layout, seed).unwrap();
            let points = layout.points();
            let regions: Vec<usize> = picked.iter().map(|&p| points[p].region).collect();
            assert_eq!(regions, (0..layout.region_count()).collect::<Vec<_>>());
            picks.insert(picked);
        }
        assert!(picks.len() > 10, "{}: seeds pick alike", layout.name);
    }
    // A region without points cannot give one.
    let err = one_per_region(&Layout::from_shape(&[2, 2]), 1).unwrap_err();
    assert!(err.contains("R1") && err.contains("no points"), "{err}");
}

#[test]
fn the_paper_cases_reproduce_the_synthetic_splits() {
    let params = SynthParams {
        trials_per_point: 3,
        ..SynthParams::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let generated = synth::generate(&params, |_| Ok(())).unwrap();
    rlcnn::research::dataset::write(dir.path(), &params, &generated, Vec::new()).unwrap();
    let set = rlcnn::research::dataset::read(dir.path()).unwrap();
    for case in 1..=synth::CASES {
        for repeat in 1..=3 {
            let ours = split_set(&set, &HoldOut::Case(case), repeat).unwrap();
            let theirs =
                synth::split_case_repeat(&params, &generated.examples, case - 1, repeat - 1);
            assert_eq!(ours.train, theirs.train, "case {case} repeat {repeat}");
            assert_eq!(
                ours.validation, theirs.validation,
                "case {case} repeat {repeat}"
            );
            assert_eq!(ours.test, theirs.test, "case {case} repeat {repeat}");
            assert!(ours.excluded.is_empty());
            assert_eq!(ours.held_out_points, theirs.zero_shot_points.to_vec());
        }
    }
    // The case's points, named, hold out the same windows as the case.
    let case_3 = split_set(&set, &HoldOut::Case(3), 1).unwrap();
    let paper = Layout::paper();
    let points = paper.points();
    let names: Vec<String> = case_3
        .held_out_points
        .iter()
        .map(|&p| points[p].spec.name.clone())
        .collect();
    let by_name = split_set(&set, &HoldOut::Points(names), 1).unwrap();
    assert_eq!(by_name.test, case_3.test);
    let err = split_set(&set, &HoldOut::Case(6), 1)
        .unwrap_err()
        .to_string();
    assert!(err.contains("case:6") && err.contains("5 cases"), "{err}");
}

#[test]
fn hold_outs_parse_and_bad_ones_are_refused_with_the_reason() {
    assert_eq!(HoldOut::parse("case:3"), Ok(HoldOut::Case(3)));
    assert_eq!(
        HoldOut::parse("points:R1.2, R5.3"),
        Ok(HoldOut::Points(vec!["R1.2".into(), "R5.3".into()]))
    );
    for (bad, why) in [
        ("case:0", "from 1"),
        ("case:x", "from 1"),
        ("points:", "empty name"),
        ("points:R1.1,,R2.1", "empty name"),
        ("one-per-region:-1", "whole number"),
        ("regions:R1", "expected case:N"),
        ("R1.1", "expected case:N"),
    ] {
        let err = HoldOut::parse(bad).unwrap_err();
        assert!(err.contains(bad) && err.contains(why), "{bad}: {err}");
    }
    let err = HoldOut::parse("points:R1.1,R9.1")
        .unwrap()
        .resolve(&Layout::paper(), &[])
        .unwrap_err();
    assert!(err.contains("\"R9.1\"") && err.contains("paper"), "{err}");
    let set = LabSet::new();
    let keys = set.keys();
    let unknown = HoldOut::Configurations(vec!["wrist-flip".into()]);
    let err = split(
        &keys,
        &unknown.resolve(&layout_2x3(), &[]).unwrap(),
        split_seed(1, &unknown, 1),
    )
    .unwrap_err();
    assert!(err.contains("\"wrist-flip\""), "{err}");
}

#[test]
fn mean_and_sample_sd_of_known_values() {
    let d = [1.0, 2.0, 3.0, 4.0];
    assert_eq!(mean(&d), Some(2.5));
    // sqrt(((1.5² + 0.5²) · 2) / 3) = sqrt(5 / 3)
    assert!((sample_sd(&d).unwrap() - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
    assert!((sample_sd(&d).unwrap() - 1.291).abs() < 5e-4);
    assert_eq!(mean(&[]), None);
    assert_eq!(sample_sd(&[3.0]), None);
    assert_eq!(
        MeanSd::of(&[0.5]),
        Some(MeanSd {
            n: 1,
            mean: 0.5,
            sd: None
        })
    );
}

#[test]
fn the_bootstrap_interval_brackets_the_mean_within_the_range() {
    let d = vec![1.0, 2.0, 3.0, 4.0];
    let c = paired(d.clone(), 10_000, 1).unwrap();
    assert_eq!(c.mean, 2.5);
    let (lo, hi) = c.interval_95;
    assert!(
        (1.0..2.5).contains(&lo) && 2.5 < hi && hi <= 4.0,
        "{lo} {hi}"
    );
    // Means of 4 draws from 1..4 step by 0.25; the 95 % interval of the
    // resampled means is about mean ± 1.96 · sd/√n = 2.5 ± 1.1.
    assert!(
        (1.25..=1.75).contains(&lo) && (3.25..=3.75).contains(&hi),
        "{lo} {hi}"
    );
    // Seeded: the same interval every time, another with another seed
    // still close.
    assert_eq!(paired(d.clone(), 10_000, 1).unwrap().interval_95, (lo, hi));
    let other = bootstrap_mean_interval(&d, 10_000, 2, 0.95).unwrap();
    assert!((other.0 - lo).abs() <= 0.25 && (other.1 - hi).abs() <= 0.25);
    // One constant difference: a zero-width interval at it.
    assert_eq!(
        paired(vec![0.1; 5], 100, 1).unwrap().interval_95,
        (0.1, 0.1)
    );
    assert_eq!(paired(Vec::new(), 100, 1), None);
}

/// A 2 × 3 data set from the synthetic generator's windows: regions R1–R3
/// become A1–A3, R5–R7 B1–B3, their two innermost points each, 6 trials a
/// point, each trial its own recording, configurations alternating.
fn write_2x3_set(dir: &std::path::Path) -> Layout {
    use rlcnn::research::dataset::{DatasetWriter, Manifest};
    let layout = layout_2x3();
    let params = SynthParams {
        trials_per_point: 6,
        ..SynthParams::default()
    };
    let generated = synth::generate(&params, |_| Ok(())).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    let mut writer = DatasetWriter::create(dir, &layout, &[]).unwrap();
    for e in &generated.examples {
        let (region, radial) = (e.point / 6, e.point % 6);
        let new_region = match region {
            0..=2 => region,
            4..=6 => region - 1,
            _ => continue,
        };
        if radial >= 2 {
            continue;
        }
        let point = new_region * 2 + radial;
        let mut relabelled = e.clone();
        relabelled.point = point;
        relabelled.region = rlcnn::Region::from_index(new_region).unwrap();
        relabelled.group = new_region / 3;
        relabelled.configuration = Some(
            if e.trial.as_deref() < Some("3") {
                "up"
            } else {
                "down"
            }
            .into(),
        );
        writer.push(&relabelled).unwrap();
    }
    writer
        .finish(Manifest {
            format: 2,
            generator: "tests/protocol.rs".into(),
            synth_params: None,
            windows: 0,
            windows_per_point: Vec::new(),
            extra_columns: Vec::new(),
            sources: Vec::new(),
            rejected: Vec::new(),
            dropped_trials: 0,
            cases: Vec::new(),
        })
        .unwrap();
    layout
}

fn rlcnn_cli(args: &[&std::ffi::OsStr]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn a_2x3_set_trains_and_evaluates_end_to_end() {
    use std::ffi::OsStr;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let layout = write_2x3_set(&data);
    let weights = dir.path().join("w.safetensors");
    let json = dir.path().join("e.eval.json");
    let o = rlcnn_cli(&[
        OsStr::new("train"),
        OsStr::new("--data"),
        data.as_os_str(),
        OsStr::new("--hold-out"),
        OsStr::new("one-per-region:1"),
        OsStr::new("--repeat"),
        OsStr::new("2"),
        OsStr::new("--epochs"),
        OsStr::new("1"),
        OsStr::new("--max-train-windows"),
        OsStr::new("24"),
        OsStr::new("--quiet"),
        OsStr::new("--out"),
        weights.as_os_str(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let w = rlcnn::ModelWeights::load(&weights).unwrap();
    assert_eq!(w.metadata.layout, layout);
    assert_eq!(w.model.region_shape(), vec![3, 3]);
    assert_eq!(w.metadata.extra["hold_out"], "one-per-region:1");
    assert_eq!(w.metadata.extra["repeat"], "2");
    let o = rlcnn_cli(&[
        OsStr::new("eval"),
        OsStr::new("--backend"),
        OsStr::new("cpu"),
        OsStr::new("--weights"),
        weights.as_os_str(),
        OsStr::new("--data"),
        data.as_os_str(),
        OsStr::new("--json"),
        json.as_os_str(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(value["hold_out"], "one-per-region:1");
    assert_eq!(value["repeat"], 2);
    assert_eq!(
        value["region_names"],
        serde_json::json!(["A1", "A2", "A3", "B1", "B2", "B3"])
    );
    assert_eq!(value["group_names"], serde_json::json!(["A", "B"]));
    // One point of each of the 6 regions, 6 trials each.
    assert_eq!(value["evaluation"]["windows"], 36);
    assert_eq!(
        value["evaluation"]["regions"]["counts"]
            .as_array()
            .unwrap()
            .len(),
        6
    );
    // The report reads it back over the same layout.
    let o = rlcnn_cli(&[OsStr::new("report"), json.as_os_str()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(
        md.contains("over the 6 regions") && md.contains("| B3 |"),
        "{md}"
    );
    // A configuration hold-out trains too, and eval finds it in the weights.
    let o = rlcnn_cli(&[
        OsStr::new("train"),
        OsStr::new("--data"),
        data.as_os_str(),
        OsStr::new("--hold-out"),
        OsStr::new("configurations:down"),
        OsStr::new("--architecture"),
        OsStr::new("gru"),
        OsStr::new("--epochs"),
        OsStr::new("1"),
        OsStr::new("--max-train-windows"),
        OsStr::new("16"),
        OsStr::new("--quiet"),
        OsStr::new("--out"),
        weights.as_os_str(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = rlcnn_cli(&[
        OsStr::new("eval"),
        OsStr::new("--backend"),
        OsStr::new("reference"),
        OsStr::new("--weights"),
        weights.as_os_str(),
        OsStr::new("--data"),
        data.as_os_str(),
        OsStr::new("--json"),
        json.as_os_str(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    // Trials 3–5 of each of the 12 points.
    assert_eq!(value["evaluation"]["windows"], 36);
}

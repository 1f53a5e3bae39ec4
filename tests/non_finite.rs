//! Non-finite samples (NaN, ±Inf, values beyond f32's range) and huge finite
//! ones, anywhere in a recording: they never enter the running mean or the
//! noise estimate, every collision is still found where it is, and a window
//! holding one is rejected naming its sample and axis.
//!
//! On the code before this rule, one NaN in an acceleration axis made every
//! later deviation NaN (every later collision lost), and a block with more
//! than half its samples NaN had a NaN median, so σ collapsed to the smallest
//! float and an onset was "found" every refractory period.

mod common;

use rlcnn::pipeline::recording::{Recording, Sample};
use rlcnn::pipeline::segment::{segment, DetectorParams, Segment, Segmenter};
use rlcnn::Rejection;

use common::synthetic_recording as synthetic;

const ONSETS: [usize; 6] = [2_000, 5_000, 8_000, 11_000, 14_000, 17_000];

/// Small noise blocks, so one recording spans five: [300, 4 300), [4 300, 8 300), …
fn params() -> DetectorParams {
    DetectorParams {
        noise_block_samples: 4_000,
        ..DetectorParams::default()
    }
}

fn clean() -> Recording {
    synthetic(20_000, &ONSETS, 21)
}

fn onsets(segments: &[Segment]) -> Vec<usize> {
    segments.iter().map(|s| s.onset_sample).collect()
}

/// Segments pushed in chunks of `chunk`: the rule must not depend on chunking.
fn in_chunks(rec: &Recording, chunk: usize) -> Vec<Segment> {
    let mut segmenter = Segmenter::new(params(), 30).unwrap();
    let mut out = Vec::new();
    for c in rec.samples.chunks(chunk) {
        out.extend(segmenter.push(c));
    }
    out.extend(segmenter.finish());
    out
}

fn with(rec: &Recording, edits: &[(usize, usize, f32)]) -> Recording {
    let mut rec = rec.clone();
    for &(sample, axis, value) in edits {
        rec.samples[sample][axis] = value;
    }
    rec
}

/// Every collision found at the clean recording's onset, in every chunking;
/// the windows of `rejected` (collision index → (window sample, axis)) are
/// rejected as non-finite, the others equal the clean recording's.
fn assert_like_clean(rec: &Recording, rejected: &[(usize, (usize, usize))], what: &str) {
    let reference = segment(&clean(), &params(), 30).unwrap();
    assert_eq!(reference.len(), ONSETS.len(), "{:?}", onsets(&reference));
    for (r, o) in reference.iter().zip(ONSETS) {
        assert!(
            (r.onset_sample as i64 - o as i64).abs() <= 2,
            "{:?}",
            onsets(&reference)
        );
    }
    for chunk in [1, 777, rec.samples.len()] {
        let got = in_chunks(rec, chunk);
        assert_eq!(
            onsets(&got),
            onsets(&reference),
            "{what}, chunks of {chunk}"
        );
        for (k, (g, r)) in got.iter().zip(&reference).enumerate() {
            match rejected.iter().find(|(i, _)| *i == k) {
                Some(&(_, (sample, axis))) => assert_eq!(
                    g.window,
                    Err(Rejection::NonFinite { sample, axis }),
                    "{what}: collision {k}"
                ),
                None => assert_eq!(g.window, r.window, "{what}: collision {k}"),
            }
        }
    }
}

#[test]
fn a_nan_between_collisions_changes_nothing() {
    let rec = with(&clean(), &[(3_000, 0, f32::NAN), (9_500, 2, f32::NAN)]);
    assert_like_clean(&rec, &[], "NaN between collisions");
}

#[test]
fn a_nan_in_the_baseline_just_before_an_onset_changes_nothing() {
    // 4 900 is in the 300 samples the deviation at 5 000 is measured from,
    // but not in its window (which starts at 4 970).
    let rec = with(&clean(), &[(4_900, 1, f32::NAN), (4_901, 0, f32::INFINITY)]);
    assert_like_clean(&rec, &[], "NaN in the baseline");
}

#[test]
fn a_window_holding_a_non_finite_value_is_rejected_naming_sample_and_axis() {
    let reference = segment(&clean(), &params(), 30).unwrap();
    let (o1, o2, o3) = (
        reference[1].onset_sample,
        reference[2].onset_sample,
        reference[4].onset_sample,
    );
    // In collision 1's pre-trigger part, in collision 2's burst (a gyro axis:
    // no effect on detection), and +Inf in collision 4's burst.
    let rec = with(
        &clean(),
        &[
            (o1 - 10, 0, f32::NAN),
            (o2 + 100, 4, f32::NAN),
            (o3 + 7, 2, f32::NEG_INFINITY),
        ],
    );
    assert_like_clean(
        &rec,
        &[(1, (20, 0)), (2, (130, 4)), (4, (37, 2))],
        "non-finite inside windows",
    );
}

#[test]
fn most_of_a_noise_block_being_nan_invents_no_onset() {
    // The block [12 300, 16 300) holds the collision at 14 000 (window
    // [13 970, 14 370)); 2 550 of its 4 000 samples are NaN around it.
    let mut rec = clean();
    let holes = (12_300..13_950).chain(14_400..15_000).chain(15_100..15_400);
    for t in holes {
        rec.samples[t] = [f32::NAN; 6];
    }
    assert_like_clean(&rec, &[], "64 % of a block NaN");
}

#[test]
fn a_whole_block_of_nan_keeps_the_previous_noise_scale() {
    let mut rec = clean();
    for t in 8_600..10_900 {
        rec.samples[t][0] = f32::NAN;
    }
    assert_like_clean(&rec, &[], "a NaN stretch of most of a block");
}

#[test]
fn a_huge_finite_value_leaves_no_residue_in_the_running_mean() {
    // 1e30 is finite, so it is part of the baseline while it is in it; once
    // it leaves, the mean must be what it was (a running sum that adds and
    // later subtracts 1e30 loses every smaller term: the mean was off by
    // ~10 m/s² and every sample looked like a collision).
    let rec = with(&clean(), &[(3_000, 0, 1e30), (3_001, 2, -3e38)]);
    let got = in_chunks(&rec, 1_000);
    let reference = segment(&clean(), &params(), 30).unwrap();
    // The spike itself is a deviation like a collision: one extra onset at it.
    let extra: Vec<&Segment> = got
        .iter()
        .filter(|s| !reference.iter().any(|r| r.onset_sample == s.onset_sample))
        .collect();
    assert!(
        extra.len() == 1 && (2_990..=3_001).contains(&extra[0].onset_sample),
        "only the spike is new: {:?}",
        onsets(&got)
    );
    for r in &reference {
        let g = got
            .iter()
            .find(|s| s.onset_sample == r.onset_sample)
            .unwrap_or_else(|| panic!("onset {} lost: {:?}", r.onset_sample, onsets(&got)));
        assert_eq!(g.window, r.window);
    }
}

#[test]
fn a_recording_of_nothing_but_nan_detects_nothing_and_does_not_hang() {
    let rec = Recording {
        samples: vec![[f32::NAN; 6] as Sample; 10_000],
        ..clean()
    };
    assert!(in_chunks(&rec, 999).is_empty());
}

//! The synthetic data set: deterministic, labels consistent with the
//! geometry, zero-shot cases that never leak, segmentation end to end, and
//! the physical property the root stage exists for.

use rlcnn::core::localization::Half;
use rlcnn::pipeline::recording::{read_csv, CsvColumns};
use rlcnn::pipeline::segment::{segment, DetectorParams};
use rlcnn::research::synth::{self, SynthParams, CASES, POINTS, POINTS_PER_REGION, REGIONS};

fn small(seed: u64) -> SynthParams {
    SynthParams {
        seed,
        trials_per_point: 2,
        ..SynthParams::default()
    }
}

#[test]
fn generation_is_deterministic_for_a_seed() {
    let a = synth::generate(&small(3), |_| Ok(())).unwrap();
    let b = synth::generate(&small(3), |_| Ok(())).unwrap();
    let c = synth::generate(&small(4), |_| Ok(())).unwrap();
    assert_eq!(a.examples.len(), POINTS * 2);
    assert_eq!(a.examples, b.examples);
    assert_ne!(a.examples[0].window, c.examples[0].window);
}

#[test]
fn labels_follow_the_geometry() {
    let params = SynthParams::default();
    let points = synth::points(&params);
    assert_eq!(points.len(), 48);
    for p in &points {
        assert_eq!(p.region.index(), p.index / POINTS_PER_REGION);
        let upper = p.region.half() == Half::Upper;
        assert_eq!(upper, p.y_mm > 0.0, "{p:?}");
        let radius = p.x_mm.hypot(p.y_mm);
        let want = params.inner_radius_mm + p.radial_index as f64 * params.point_spacing_mm;
        assert!((radius - want).abs() < 1e-9);
    }
    // Neighbouring points of a region are 1 mm apart along the radius.
    let d = (points[1].x_mm - points[0].x_mm).hypot(points[1].y_mm - points[0].y_mm);
    assert!((d - 1.0).abs() < 1e-9);
    let set = synth::generate(&small(1), |_| Ok(())).unwrap();
    for e in &set.examples {
        assert_eq!(e.region, points[e.point].region);
        assert!(
            e.onset_sample.abs_diff(e.true_onset_sample.unwrap()) <= 2,
            "onset {} vs contact {:?}",
            e.onset_sample,
            e.true_onset_sample
        );
    }
    assert_eq!(set.dropped, 0);
}

#[test]
fn zero_shot_cases_hold_out_one_point_per_region_and_never_leak() {
    let params = small(1);
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let mut held_out = vec![Vec::new(); REGIONS];
    for case in 0..CASES {
        let split = synth::split_case(&params, &set.examples, case);
        for (r, &p) in split.zero_shot_points.iter().enumerate() {
            assert_eq!(
                p / POINTS_PER_REGION,
                r,
                "case {case}: point {p} not in region {r}"
            );
            held_out[r].push(p);
        }
        let zs = |i: &usize| split.zero_shot_points.contains(&set.examples[*i].point);
        assert!(split.test.iter().all(zs));
        assert!(!split.train.iter().any(zs) && !split.validation.iter().any(zs));
        assert_eq!(
            split.train.len() + split.validation.len() + split.test.len(),
            set.examples.len()
        );
        assert_eq!(split.test.len(), REGIONS * 2);
        // 8:2 within sampling noise (80 collision-point windows here).
        let share =
            split.validation.len() as f64 / (split.train.len() + split.validation.len()) as f64;
        assert!((0.05..0.4).contains(&share), "validation share {share}");
    }
    for (r, points) in held_out.iter_mut().enumerate() {
        points.sort();
        points.dedup();
        assert_eq!(
            points.len(),
            CASES,
            "region {r}: cases share a zero-shot point"
        );
    }
}

#[test]
fn a_written_recording_segments_to_the_same_window() {
    let params = small(2);
    let point = synth::points(&params)[13];
    let trial = synth::trial(&params, point, 1);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(synth::trial_file_name(point, 1));
    synth::write_recording_csv(&path, &trial.recording).unwrap();
    let read = read_csv(&path, &CsvColumns::default()).unwrap();
    assert!(
        (read.sample_rate_hz - 1_500.0).abs() < 0.01,
        "{}",
        read.sample_rate_hz
    );
    let from_file = segment(&read, &DetectorParams::default(), 30).unwrap();
    let example = synth::cut(&params, &trial).unwrap().unwrap();
    assert_eq!(from_file.len(), 1);
    assert_eq!(from_file[0].onset_sample, example.onset_sample);
    let w = from_file[0].window.as_ref().unwrap();
    for (a, b) in w.values().iter().zip(example.window.values()) {
        assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
    }
}

/// The offset compensator axis: upper and lower hits pitch the charger the
/// same way (gx starts with the same sign), and differ in how much.
#[test]
fn upper_and_lower_hits_pitch_the_same_way() {
    let params = SynthParams {
        accel_noise_m_s2: 0.0,
        gyro_noise_rad_s: 0.0,
        gyro_bias_rad_s: 0.0,
        arm_vibration_rad_s: 0.0,
        ..small(5)
    };
    let points = synth::points(&params);
    let first_gx_peak = |point_index: usize| {
        let t = synth::trial(&params, points[point_index], 0);
        let onset = t.true_onset_sample;
        let gx: Vec<f32> = t.recording.samples[onset..onset + 15]
            .iter()
            .map(|s| s[3])
            .collect();
        *gx.iter()
            .max_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap()
    };
    let upper = first_gx_peak(POINTS_PER_REGION + 5); // R2, outermost
    let lower = first_gx_peak(6 * POINTS_PER_REGION + 5); // R7, outermost
    assert!(upper > 0.0 && lower > 0.0, "gx {upper} and {lower}");
    assert!(
        upper > 1.2 * lower,
        "the upper hit has the longer lever arm: {upper} vs {lower}"
    );
}

#[test]
fn the_data_set_reads_back_as_written() {
    let params = small(6);
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let manifest = rlcnn::research::dataset::write(dir.path(), &params, &set, Vec::new()).unwrap();
    assert_eq!(manifest.cases.len(), CASES);
    let back = rlcnn::research::dataset::read(dir.path()).unwrap();
    assert_eq!(back.examples, set.examples);
    assert_eq!(back.manifest.synth_params, Some(params.clone()));
    assert_eq!(
        back.split(2).unwrap(),
        synth::split_case(&params, &set.examples, 1)
    );
    assert!(back.split(6).is_err());
    // A labels file that lost a row no longer matches its windows.
    let labels = dir.path().join("labels.csv");
    let text = std::fs::read_to_string(&labels).unwrap();
    let cut: Vec<&str> = text.lines().collect();
    std::fs::write(&labels, cut[..cut.len() - 1].join("\n") + "\n").unwrap();
    let err = rlcnn::research::dataset::read(dir.path())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("disagree"), "{err}");
}

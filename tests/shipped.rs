//! The shipped weights: they load, say where they came from, reach the
//! zero-shot accuracy RESULTS.md states on case 1 of the data set (which is
//! regenerated here: the generator is deterministic), and localize the
//! shipped sample recordings.

mod common;

use std::path::Path;
use std::sync::Arc;

use rlcnn::core::weights::{Normalization, StorageDtype};
use rlcnn::pipeline::recording::{read_csv, CsvColumns};
use rlcnn::pipeline::segment::{segment, DetectorParams};
use rlcnn::research::synth::{self, SynthParams};
use rlcnn::{Localizer, ModelWeights};

const SHIPPED: &str = "weights/rlcnn-case1.f16.safetensors";
/// Case-1 zero-shot accuracy of the shipped file through the CPU engine, as
/// RESULTS.md states it: correct windows of 944.
const STATED_CORRECT: usize = 666;

#[test]
fn shipped_weights_reach_the_stated_zero_shot_accuracy() {
    let weights = Arc::new(ModelWeights::load(SHIPPED).expect("shipped weights load"));
    let meta = &weights.metadata;
    assert_eq!(weights.stored_as, StorageDtype::F16);
    assert!(!meta.provenance.untrained);
    assert_eq!(meta.provenance.case, Some(1));
    assert!(meta
        .provenance
        .command
        .as_deref()
        .unwrap_or("")
        .contains("train"));
    assert!(matches!(meta.normalization, Normalization::MinMax { .. }));

    let params = SynthParams::default();
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let split = synth::split_case(&params, &set.examples, 0);
    assert_eq!(split.test.len(), 944);
    let localizer = Localizer::reference(weights);
    let windows = split
        .test
        .iter()
        .map(|&i| set.examples[i].window.clone())
        .collect();
    let answers = localizer.localize(windows).unwrap();
    let correct = answers
        .iter()
        .zip(&split.test)
        .filter(|(a, &i)| a.as_ref().unwrap().region == set.examples[i].region)
        .count();
    assert_eq!(
        correct,
        STATED_CORRECT,
        "accuracy {:.2}% against the stated {:.2}%",
        100.0 * correct as f64 / 944.0,
        100.0 * STATED_CORRECT as f64 / 944.0
    );
}

/// The recurrent baselines' weights in `results/` reach the accuracies
/// RESULTS.md states (correct zero-shot windows of 944, through the CPU
/// engine), with the standardization they were trained with.
#[test]
fn recurrent_baseline_results_reach_their_stated_accuracy() {
    let params = SynthParams::default();
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    for (name, architecture, case, stated) in [
        ("lstm-case1", "lstm", 1, 382),
        ("bilstm-case1", "bi-lstm", 1, 648),
        ("gru-case1", "gru", 1, 908),
        ("bigru-case1", "bi-gru", 1, 926),
        ("lstm-case2", "lstm", 2, 580),
        ("bilstm-case2", "bi-lstm", 2, 685),
        ("gru-case2", "gru", 2, 937),
        ("bigru-case2", "bi-gru", 2, 935),
        ("lstm-case3", "lstm", 3, 532),
        ("bilstm-case3", "bi-lstm", 3, 471),
        ("gru-case3", "gru", 3, 941),
        ("bigru-case3", "bi-gru", 3, 942),
        ("lstm-case4", "lstm", 4, 627),
        ("bilstm-case4", "bi-lstm", 4, 609),
        ("gru-case4", "gru", 4, 929),
        ("bigru-case4", "bi-gru", 4, 933),
        ("lstm-case5", "lstm", 5, 590),
        ("bilstm-case5", "bi-lstm", 5, 744),
        ("gru-case5", "gru", 5, 923),
        ("bigru-case5", "bi-gru", 5, 939),
        ("gru-case1-seed2", "gru", 1, 905),
        ("gru-case1-seed3", "gru", 1, 924),
        ("lstm-fb1-case1", "lstm", 1, 524),
        ("bilstm-fb1-case1", "bi-lstm", 1, 643),
    ] {
        let file = format!("results/{name}.f32.safetensors");
        let split = synth::split_case(&params, &set.examples, case - 1);
        let weights = Arc::new(ModelWeights::load(&file).expect("results weights load"));
        assert_eq!(weights.model.architecture.as_str(), architecture);
        assert_eq!(weights.metadata.provenance.case, Some(case as u32));
        assert!(matches!(
            weights.metadata.normalization,
            Normalization::Standard { .. }
        ));
        let windows = split
            .test
            .iter()
            .map(|&i| set.examples[i].window.clone())
            .collect();
        // The CPU engine, as the doc says: the recurrent models through the
        // f64 reference took 40 s of the suite, and the CPU backend is
        // checked against the reference elsewhere.
        let answers = Localizer::cpu(weights).unwrap().localize(windows).unwrap();
        let correct = answers
            .iter()
            .zip(&split.test)
            .filter(|(a, &i)| a.as_ref().unwrap().region == set.examples[i].region)
            .count();
        assert_eq!(correct, stated, "{file}");
    }
}

#[test]
fn shipped_samples_hold_one_collision_each_and_are_localized() {
    let weights = Arc::new(ModelWeights::load(SHIPPED).unwrap());
    let localizer = Localizer::reference(weights);
    let files = common::shipped_sample_recordings();
    // What the shipped model answers, as the README says: 4 of the 8
    // zero-shot samples right (p01 → R2, p08 → R7, p24 → R4, p30 → R3 wrong).
    let expected = ["R2", "R7", "R3", "R4", "R4", "R3", "R7", "R8"];
    for (file, want) in files.into_iter().zip(expected) {
        let rec = read_csv(&file, &CsvColumns::default()).unwrap();
        let segs = segment(&rec, &DetectorParams::default(), 30).unwrap();
        assert_eq!(segs.len(), 1, "{}", file.display());
        let window = segs[0].window.clone().unwrap();
        let answer = localizer.localize(vec![window]).unwrap().remove(0).unwrap();
        // The file name carries the truth: pNN is point NN, in region NN / 6.
        let point: usize = Path::new(&file).file_name().unwrap().to_str().unwrap()[1..3]
            .parse()
            .unwrap();
        assert_eq!(
            answer.region.to_string(),
            want,
            "{}: {answer:?} (truth: point {point}, region R{})",
            file.display(),
            point / 6 + 1
        );
    }
}

/// The native CPU backend on the shipped model over the case-1 zero-shot
/// set, against the f64 reference: every probability within the issue's
/// bound for its precision (f32 1e-5, f16 1e-3, int8 1e-2), regions equal
/// except at near-ties (counted), and in f32 the same 666 of 944 correct.
#[test]
fn cpu_backend_on_the_shipped_model_matches_the_reference_on_case_1() {
    use rlcnn::backend::cpu::{CpuBackend, CpuOptions};
    use rlcnn::backend::reference::ReferenceBackend;
    use rlcnn::backend::Precision;

    let weights = Arc::new(ModelWeights::load(SHIPPED).unwrap());
    let params = SynthParams::default();
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let split = synth::split_case(&params, &set.examples, 0);
    let windows: Vec<_> = split
        .test
        .iter()
        .map(|&i| set.examples[i].window.clone())
        .collect();
    let reference = Localizer::new(
        weights.clone(),
        Box::new(ReferenceBackend::new(weights.clone())),
    )
    .localize(windows.clone())
    .unwrap();
    for (precision, bound) in [
        (Precision::F32, 1e-5f32),
        (Precision::F16, 1e-3),
        (Precision::Int8, 1e-2),
    ] {
        let backend = CpuBackend::with_options(
            &weights,
            CpuOptions {
                precision,
                ..CpuOptions::default()
            },
        )
        .unwrap();
        let answers = Localizer::new(weights.clone(), Box::new(backend))
            .localize(windows.clone())
            .unwrap();
        let (mut max_diff, mut near_ties, mut correct) = (0.0f32, 0, 0);
        for ((got, want), &i) in answers.iter().zip(&reference).zip(&split.test) {
            let (got, want) = (got.as_ref().unwrap(), want.as_ref().unwrap());
            let same_leaf = (got.p_upper >= 0.5) == (want.p_upper >= 0.5);
            max_diff = max_diff.max((got.p_upper - want.p_upper).abs());
            if same_leaf {
                for (a, b) in got.p_leaf.iter().zip(&want.p_leaf) {
                    max_diff = max_diff.max((a - b).abs());
                }
            }
            if got.region != want.region {
                let mut p = want.p_leaf;
                p.sort_by(|x, y| y.partial_cmp(x).unwrap());
                assert!(
                    (want.p_upper - 0.5).abs() <= bound || p[0] - p[1] <= 2.0 * bound,
                    "{}: window {i}: region {} vs reference {} away from a tie",
                    precision.as_str(),
                    got.region,
                    want.region
                );
                near_ties += 1;
            }
            correct += (got.region == set.examples[i].region) as usize;
        }
        eprintln!(
            "{}: max |Δp| {max_diff:.3e}, {near_ties} region changes at near-ties, {correct} of 944 correct",
            precision.as_str()
        );
        assert!(
            max_diff <= bound,
            "{}: max |Δp| {max_diff}",
            precision.as_str()
        );
        if precision == Precision::F32 {
            assert_eq!(correct, STATED_CORRECT);
        }
    }
}

//! The shipped weights: they load, say where they came from, reach the
//! zero-shot accuracy RESULTS.md states on case 1 of the data set (which is
//! regenerated here: the generator is deterministic), and localize the
//! shipped sample recordings.

use std::path::Path;
use std::sync::Arc;

use rlcnn::recording::{read_csv, CsvColumns};
use rlcnn::segment::{segment, DetectorParams};
use rlcnn::synth::{self, SynthParams};
use rlcnn::weights::{Normalization, StorageDtype};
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
    let localizer = Localizer::cpu(weights);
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
    for (file, architecture, case, stated) in [
        ("results/lstm-case1.f32.safetensors", "lstm", 1, 382),
        ("results/bilstm-case1.f32.safetensors", "bi-lstm", 1, 648),
        ("results/gru-case1.f32.safetensors", "gru", 1, 908),
        ("results/bigru-case1.f32.safetensors", "bi-gru", 1, 926),
        ("results/lstm-case2.f32.safetensors", "lstm", 2, 580),
        ("results/bilstm-case2.f32.safetensors", "bi-lstm", 2, 685),
        ("results/gru-case2.f32.safetensors", "gru", 2, 937),
        ("results/bigru-case2.f32.safetensors", "bi-gru", 2, 935),
        ("results/lstm-case3.f32.safetensors", "lstm", 3, 532),
        ("results/bilstm-case3.f32.safetensors", "bi-lstm", 3, 471),
        ("results/gru-case3.f32.safetensors", "gru", 3, 941),
        ("results/bigru-case3.f32.safetensors", "bi-gru", 3, 942),
        ("results/lstm-case4.f32.safetensors", "lstm", 4, 627),
        ("results/bilstm-case4.f32.safetensors", "bi-lstm", 4, 609),
        ("results/gru-case4.f32.safetensors", "gru", 4, 929),
        ("results/bigru-case4.f32.safetensors", "bi-gru", 4, 933),
        ("results/lstm-case5.f32.safetensors", "lstm", 5, 590),
        ("results/bilstm-case5.f32.safetensors", "bi-lstm", 5, 744),
        ("results/gru-case5.f32.safetensors", "gru", 5, 923),
        ("results/bigru-case5.f32.safetensors", "bi-gru", 5, 939),
        ("results/gru-case1-seed2.f32.safetensors", "gru", 1, 905),
        ("results/gru-case1-seed3.f32.safetensors", "gru", 1, 924),
        ("results/lstm-fb1-case1.f32.safetensors", "lstm", 1, 524),
        ("results/bilstm-fb1-case1.f32.safetensors", "bi-lstm", 1, 643),
    ] {
        let split = synth::split_case(&params, &set.examples, case - 1);
        let weights = Arc::new(ModelWeights::load(file).expect("results weights load"));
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
        let answers = Localizer::cpu(weights).localize(windows).unwrap();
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
    let localizer = Localizer::cpu(weights);
    let mut files: Vec<_> = std::fs::read_dir("weights/samples")
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert_eq!(files.len(), 8);
    // What the shipped model answers, as the README shows it: 4 of the 8
    // zero-shot samples right (p01 → R2, p08 → R7, p24 → R4, p30 → R3 wrong).
    let expected = ["R2", "R7", "R3", "R4", "R4", "R3", "R7", "R8"];
    for (file, want) in files.into_iter().zip(expected) {
        let rec = read_csv(&file, &CsvColumns::default()).unwrap();
        let segs = segment(&rec, &DetectorParams::default(), 30);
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

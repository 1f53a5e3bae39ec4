//! Training (`--features train`): a tiny run writes a file the engine loads
//! and scores, with the metadata filled in, and learning actually happens.
#![cfg(feature = "train")]

use std::sync::Arc;

use rlcnn::model::Architecture;
use rlcnn::synth::{self, SynthParams};
use rlcnn::train::{train, TrainConfig};
use rlcnn::weights::{Normalization, Provenance, StorageDtype};
use rlcnn::{Localizer, ModelWeights};

fn provenance() -> Provenance {
    Provenance {
        untrained: false,
        dataset: Some("tiny".into()),
        case: Some(1),
        epochs: None,
        val_accuracy: None,
        seed: None,
        command: None,
    }
}

#[test]
fn a_tiny_rl_cnn_run_writes_weights_the_engine_scores() {
    let params = SynthParams {
        trials_per_point: 1,
        ..SynthParams::default()
    };
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let split = synth::split_case(&params, &set.examples, 0);
    let pick = |ix: &[usize]| ix.iter().map(|&i| &set.examples[i]).collect::<Vec<_>>();
    let (tr, va) = (pick(&split.train), pick(&split.validation));
    let config = TrainConfig {
        epochs: 1,
        batch_size: 8,
        ..TrainConfig::new(Architecture::RlCnn)
    };
    let mut reports = Vec::new();
    let trained = train(&config, &tr, &va, provenance(), &mut |r| {
        reports.push(r.clone())
    })
    .unwrap();
    let stages: Vec<&str> = reports.iter().map(|r| r.stage.as_str()).collect();
    assert_eq!(stages, ["root", "upper", "lower"]);
    assert!(reports.iter().all(|r| r.train_loss.is_finite() && r.best));
    let meta = &trained.weights.metadata;
    assert!(!meta.provenance.untrained);
    assert_eq!(
        (meta.provenance.case, meta.provenance.epochs),
        (Some(1), Some(1))
    );
    let Normalization::MinMax { min, max } = &meta.normalization else {
        panic!("normalization {:?}", meta.normalization);
    };
    assert!(
        min[2] < 9.81 && max[2] > 9.81,
        "az range {} … {}",
        min[2],
        max[2]
    );

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.safetensors");
    trained.weights.save(&path, StorageDtype::F16).unwrap();
    let loaded = Arc::new(ModelWeights::load(&path).unwrap());
    assert_eq!(loaded.metadata.normalization, meta.normalization);
    let windows: Vec<_> = set
        .examples
        .iter()
        .take(10)
        .map(|e| e.window.clone())
        .collect();
    let answers = Localizer::cpu(loaded).localize(windows).unwrap();
    assert_eq!(answers.len(), 10);
    assert!(answers.iter().all(|a| a.is_ok()));
}

/// The candle network and the engine compute the same function: a trained
/// stage's validation accuracy (candle, eval mode) equals the engine's on
/// the same windows. Here for a single-stage BN-DCNN, whose head is the
/// 8-region softmax.
#[test]
fn training_learns_and_the_engine_agrees_with_candle() {
    let params = SynthParams {
        trials_per_point: 3,
        ..SynthParams::default()
    };
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let all: Vec<_> = set.examples.iter().collect();
    let config = TrainConfig {
        epochs: 3,
        batch_size: 16,
        learning_rate: 3e-5,
        ..TrainConfig::new(Architecture::BnDcnn)
    };
    // Validation = the training windows: this checks learning and agreement, not generalization.
    let trained = train(&config, &all, &all, provenance(), &mut |_| {}).unwrap();
    let candle_accuracy = trained.stage_validation_accuracy["root"];
    assert!(
        candle_accuracy > 0.3,
        "8 regions after 3 epochs: {candle_accuracy}"
    );
    let localizer = Localizer::cpu(Arc::new(trained.weights));
    let answers = localizer
        .localize(all.iter().map(|e| e.window.clone()).collect())
        .unwrap();
    let correct = answers
        .iter()
        .zip(&all)
        .filter(|(a, e)| a.as_ref().unwrap().region == e.region)
        .count();
    let engine_accuracy = correct as f64 / all.len() as f64;
    assert!(
        (engine_accuracy - candle_accuracy).abs() <= 2.0 / all.len() as f64,
        "candle {candle_accuracy} vs engine {engine_accuracy}"
    );
}

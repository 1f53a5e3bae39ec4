//! Training: a tiny run writes a file the engine loads
//! and scores, with the metadata filled in, and learning actually happens.

use std::sync::Arc;

use rlcnn::core::model::Architecture;
use rlcnn::core::weights::{Normalization, Provenance, StorageDtype};
use rlcnn::research::synth::{self, Example, SynthParams};
use rlcnn::research::train::{train, TrainConfig};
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

/// One trial per point.
fn tiny_params() -> SynthParams {
    SynthParams {
        trials_per_point: 1,
        ..SynthParams::default()
    }
}

/// A data set of one trial per point.
fn tiny_set() -> synth::DataSet {
    synth::generate(&tiny_params(), |_| Ok(())).unwrap()
}

/// Case 1's training and validation windows of `set`.
fn case_1(set: &synth::DataSet) -> (Vec<&Example>, Vec<&Example>) {
    let split = synth::split_case(&tiny_params(), &set.examples, 0);
    let pick = |ix: &[usize]| ix.iter().map(|&i| &set.examples[i]).collect::<Vec<_>>();
    (pick(&split.train), pick(&split.validation))
}

#[test]
fn a_tiny_rl_cnn_run_writes_weights_the_engine_scores() {
    let set = tiny_set();
    let (tr, va) = case_1(&set);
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
    let answers = Localizer::reference(loaded).localize(windows).unwrap();
    assert_eq!(answers.len(), 10);
    assert!(answers.iter().all(|a| a.is_ok()));
}

/// The engine's 8-region accuracy on `examples` is the trainer's `trainer_accuracy`
/// on the same windows, within 2 windows (float differences near ties).
fn assert_engine_agrees(
    weights: ModelWeights,
    examples: &[&rlcnn::research::synth::Example],
    trainer_accuracy: f64,
) {
    let answers = Localizer::reference(Arc::new(weights))
        .localize(examples.iter().map(|e| e.window.clone()).collect())
        .unwrap();
    let correct = answers
        .iter()
        .zip(examples)
        .filter(|(a, e)| a.as_ref().unwrap().region == e.region)
        .count();
    let engine_accuracy = correct as f64 / examples.len() as f64;
    assert!(
        (engine_accuracy - trainer_accuracy).abs() <= 2.0 / examples.len() as f64,
        "trainer {trainer_accuracy} vs engine {engine_accuracy}"
    );
}

/// The trainer's network and the engine compute the same function: a trained
/// stage's validation accuracy (the trainer, eval mode) equals the engine's on
/// the same windows. Here for a single-stage BN-DCNN, whose head is the
/// 8-region softmax.
#[test]
fn training_learns_and_the_engine_agrees_with_the_trainer() {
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
    let trainer_accuracy = trained.stage_validation_accuracy["root"];
    assert!(
        trainer_accuracy > 0.3,
        "8 regions after 3 epochs: {trainer_accuracy}"
    );
    assert_engine_agrees(trained.weights, &all, trainer_accuracy);
}

/// The engine's recurrent reference against a second implementation:
/// candle-nn's own LSTM and GRU (PyTorch's equations), on random weights
/// and sequences, the reverse direction as candle on the reversed sequence.
#[test]
fn engine_recurrent_cells_match_candle_nn() {
    use candle_core::{DType, Device, Tensor};
    use candle_nn::rnn::{GRUConfig, LSTMConfig, RNN};
    use candle_nn::{VarBuilder, VarMap};
    use rlcnn::backend::reference::ops;
    use rlcnn::core::model::RecurrentCell;
    use rlcnn::core::rng::SplitMix64;

    let (steps, input, hidden, batch) = (50, 6, 30, 3);
    let mut rng = SplitMix64::new(77);
    let mut random = |n: usize, scale: f64| -> Vec<f32> {
        (0..n)
            .map(|_| rng.uniform_in(-scale, scale) as f32)
            .collect()
    };
    for cell in [RecurrentCell::Lstm, RecurrentCell::Gru] {
        let rows = cell.gates() * hidden;
        let (w_ih, w_hh) = (random(rows * input, 0.6), random(rows * hidden, 0.3));
        let (b_ih, b_hh) = (random(rows, 0.3), random(rows, 0.3));
        let x = random(batch * steps * input, 2.0);
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
        let states: Vec<Vec<f32>> = {
            let last_h = |seq: &Tensor| -> Vec<f32> {
                match cell {
                    RecurrentCell::Lstm => {
                        let l =
                            candle_nn::rnn::lstm(input, hidden, LSTMConfig::default(), vb.clone())
                                .unwrap();
                        l.seq(seq)
                            .unwrap()
                            .last()
                            .unwrap()
                            .h()
                            .flatten_all()
                            .unwrap()
                            .to_vec1()
                            .unwrap()
                    }
                    RecurrentCell::Gru => {
                        let g =
                            candle_nn::rnn::gru(input, hidden, GRUConfig::default(), vb.clone())
                                .unwrap();
                        g.seq(seq)
                            .unwrap()
                            .last()
                            .unwrap()
                            .h()
                            .flatten_all()
                            .unwrap()
                            .to_vec1()
                            .unwrap()
                    }
                }
            };
            // Create the variables, then overwrite them with ours.
            let probe = Tensor::zeros((1, 1, input), DType::F32, &device).unwrap();
            last_h(&probe);
            for (name, data, shape) in [
                ("weight_ih_l0", &w_ih, vec![rows, input]),
                ("weight_hh_l0", &w_hh, vec![rows, hidden]),
                ("bias_ih_l0", &b_ih, vec![rows]),
                ("bias_hh_l0", &b_hh, vec![rows]),
            ] {
                let vars = varmap.data().lock().unwrap();
                vars[name]
                    .set(&Tensor::from_vec(data.clone(), shape, &device).unwrap())
                    .unwrap();
            }
            let forward = Tensor::from_vec(x.clone(), (batch, steps, input), &device).unwrap();
            let reversed: Vec<f32> = x
                .chunks_exact(steps * input)
                .flat_map(|seq| {
                    seq.chunks_exact(input)
                        .rev()
                        .flatten()
                        .copied()
                        .collect::<Vec<_>>()
                })
                .collect();
            let reversed = Tensor::from_vec(reversed, (batch, steps, input), &device).unwrap();
            vec![last_h(&forward), last_h(&reversed)]
        };
        let w = ops::RecurrentWeights {
            w_ih: &w_ih,
            w_hh: &w_hh,
            b_ih: &b_ih,
            b_hh: &b_hh,
        };
        for (direction, candle) in states.iter().enumerate() {
            for (b, seq) in x.chunks_exact(steps * input).enumerate() {
                let seq: Vec<f64> = seq.iter().map(|v| *v as f64).collect();
                let ours = ops::recurrent(&seq, input, cell, hidden, w, direction == 1);
                for (j, (o, c)) in ours.iter().zip(&candle[b * hidden..][..hidden]).enumerate() {
                    assert!(
                        (o - *c as f64).abs() < 1e-4,
                        "{cell} direction {direction} window {b} unit {j}: engine {o} vs candle {c}"
                    );
                }
            }
        }
    }
}

/// A recurrent baseline learns on the synthetic data (standardized inputs)
/// and the engine computes what candle trained.
#[test]
fn a_gru_learns_and_the_engine_agrees_with_candle() {
    let params = SynthParams {
        trials_per_point: 3,
        ..SynthParams::default()
    };
    let set = synth::generate(&params, |_| Ok(())).unwrap();
    let all: Vec<_> = set.examples.iter().collect();
    let config = TrainConfig {
        epochs: 8,
        ..TrainConfig::new(Architecture::Gru)
    };
    let trained = train(&config, &all, &all, provenance(), &mut |_| {}).unwrap();
    assert!(matches!(
        trained.weights.metadata.normalization,
        Normalization::Standard { .. }
    ));
    let trainer_accuracy = trained.stage_validation_accuracy["root"];
    assert!(
        trainer_accuracy > 0.25,
        "8 regions after 8 epochs: {trainer_accuracy}"
    );
    assert_engine_agrees(trained.weights, &all, trainer_accuracy);
}

/// The engine's seeded initialization, which training starts from.
fn plain_start(architecture: Architecture) -> ModelWeights {
    ModelWeights::random(
        architecture,
        rlcnn::core::weights::InitOptions {
            seed: 4,
            randomize_statistics: false,
        },
    )
}

#[test]
fn lstm_forget_bias_sets_only_the_forget_gates() {
    use rlcnn::research::train::initial_weights;
    let hidden = rlcnn::core::model::RECURRENT_HIDDEN;
    for architecture in [Architecture::Lstm, Architecture::BiLstm] {
        let config = TrainConfig {
            lstm_forget_bias: Some(1.0),
            ..TrainConfig::new(architecture)
        };
        let plain = plain_start(architecture);
        let biased = initial_weights(&config, 4);
        let mut checked = 0;
        for (name, tensor) in biased.tensors() {
            let before = &plain.tensor(name).data;
            if name.contains(".bias_ih_l0") || name.contains(".bias_hh_l0") {
                let hh = name.contains(".bias_hh_l0");
                let other = name.replace(
                    if hh { ".bias_hh_l0" } else { ".bias_ih_l0" },
                    if hh { ".bias_ih_l0" } else { ".bias_hh_l0" },
                );
                let partner = &biased.tensor(&other).data;
                for row in 0..4 * hidden {
                    if (hidden..2 * hidden).contains(&row) {
                        assert_eq!(tensor.data[row] + partner[row], 1.0, "{name} row {row}");
                    } else {
                        assert_eq!(tensor.data[row], before[row], "{name} row {row}");
                    }
                }
                checked += 1;
            } else {
                assert_eq!(&tensor.data, before, "{name} must keep its initialization");
            }
        }
        let directions = if architecture == Architecture::BiLstm {
            2
        } else {
            1
        };
        assert_eq!(checked, 2 * directions, "{architecture:?}");
        // Without the option the start is the engine's plain initialization.
        let unbiased = initial_weights(&TrainConfig::new(architecture), 4);
        for (name, tensor) in unbiased.tensors() {
            assert_eq!(&tensor.data, &plain.tensor(name).data, "{name}");
        }
    }
    // Other models ignore it.
    let gru = TrainConfig {
        lstm_forget_bias: Some(1.0),
        ..TrainConfig::new(Architecture::Gru)
    };
    let plain = plain_start(Architecture::Gru);
    for (name, tensor) in initial_weights(&gru, 4).tensors() {
        assert_eq!(&tensor.data, &plain.tensor(name).data, "{name}");
    }
}

/// A short run gives bit-identical weights on 1 and 2 threads, and again
/// on a second run: every reduction's order is fixed by the shapes.
#[test]
fn training_is_bit_identical_across_thread_counts() {
    let set = tiny_set();
    let (tr, va) = case_1(&set);
    let tr: Vec<_> = tr.into_iter().step_by(4).collect();
    let run = |architecture: Architecture, threads: usize| {
        let config = TrainConfig {
            epochs: 1,
            batch_size: 7,
            threads: Some(threads),
            ..TrainConfig::new(architecture)
        };
        let trained = train(&config, &tr, &va, provenance(), &mut |_| {}).unwrap();
        trained
            .weights
            .tensors()
            .map(|(k, t)| {
                (
                    k.clone(),
                    t.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                )
            })
            .collect::<Vec<_>>()
    };
    for architecture in [Architecture::RlCnn, Architecture::BiGru] {
        let one = run(architecture, 1);
        let two = run(architecture, 2);
        assert!(one == two, "{architecture}: 1 and 2 threads differ");
        assert!(
            run(architecture, 2) == two,
            "{architecture}: two runs differ"
        );
        let initial = rlcnn::research::train::initial_weights(&TrainConfig::new(architecture), 1);
        let moved = one.iter().any(|(k, bits)| {
            bits.iter()
                .zip(&initial.tensor(k).data)
                .any(|(b, v)| *b != v.to_bits())
        });
        assert!(moved, "{architecture}: training changed no weight");
    }
}

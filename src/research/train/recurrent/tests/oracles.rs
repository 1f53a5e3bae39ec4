//! The recurrent layer against candle (the equations of the candle
//! trainer's network, forward and autograd backward) and against the
//! engine's inference op, on the real shapes.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor as CTensor};
use candle_nn::{VarBuilder, VarMap};

use super::{random_tensors, run, spec, uniform, KINDS};
use crate::backend::cpu::kernels::Kernels;
use crate::backend::reference::ops::{self, RecurrentWeights};
use crate::core::model::{
    recurrent_tensor_names, Architecture, Layer, Model, RecurrentCell, Stage, AXES,
    RECURRENT_HIDDEN, WINDOW_SAMPLES,
};
use crate::core::rng::SplitMix64;
use crate::core::weights::{InitOptions, ModelWeights, Tensor};
use crate::research::train::layer::{Pass, TrainLayer};
use crate::research::train::net::Net;
use crate::research::train::recurrent::RecurrentLayer;

fn architecture(cell: RecurrentCell, bidirectional: bool) -> Architecture {
    match (cell, bidirectional) {
        (RecurrentCell::Lstm, false) => Architecture::Lstm,
        (RecurrentCell::Lstm, true) => Architecture::BiLstm,
        (RecurrentCell::Gru, false) => Architecture::Gru,
        (RecurrentCell::Gru, true) => Architecture::BiGru,
    }
}

/// candle's output and its gradients by stage-relative name.
type CandleRun = (Vec<f32>, BTreeMap<String, Vec<f32>>);

/// candle's output and the gradients of `Σ out · d_out`, by stage-relative name.
fn candle_run(
    cell: RecurrentCell,
    bidirectional: bool,
    tensors: &BTreeMap<String, Tensor>,
    x: &[f32],
    batch: usize,
    d_out: &[f32],
) -> candle_core::Result<CandleRun> {
    let model = Model::new(architecture(cell, bidirectional));
    let stage = Stage {
        layers: model.root.layers[..1].to_vec(),
        ..model.root.clone()
    };
    let device = Device::Cpu;
    let varmap = VarMap::new();
    let net = Net::new(
        &stage,
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        1e-5,
    )?;
    let vars = varmap.data().lock().expect("varmap lock").clone();
    for (name, var) in &vars {
        let t = &tensors[name.strip_prefix("root.").expect("stage prefix")];
        var.set(&CTensor::from_vec(
            t.data.clone(),
            t.shape.as_slice(),
            &device,
        )?)?;
    }
    let input = CTensor::from_vec(x.to_vec(), (batch, 1, WINDOW_SAMPLES, AXES), &device)?;
    let out = net.forward(&input, None)?;
    let width = out.dim(1)?;
    let weights = CTensor::from_vec(d_out.to_vec(), (batch, width), &device)?;
    let loss = (&out * &weights)?.sum_all()?;
    let grads = loss.backward()?;
    let mut by_name = BTreeMap::new();
    for (name, var) in &vars {
        let g = grads
            .get(var.as_tensor())
            .expect("every variable has a gradient");
        by_name.insert(
            name["root.".len()..].to_string(),
            g.flatten_all()?.to_vec1::<f32>()?,
        );
    }
    Ok((out.flatten_all()?.to_vec1::<f32>()?, by_name))
}

#[test]
fn matches_candle_on_real_shapes() {
    let batch = 3;
    for (cell, bidirectional) in KINDS {
        let s = spec(cell, bidirectional, AXES, RECURRENT_HIDDEN);
        let tensors = random_tensors(&s, 0.4, 71);
        let mut rng = SplitMix64::new(72);
        let x = uniform(&mut rng, batch * WINDOW_SAMPLES * AXES, 2.0);
        let d_out = uniform(&mut rng, batch * s.output_features(), 1.0);
        let mut layer = RecurrentLayer::new(&s, &tensors).expect("layer");
        let fast = run(&mut layer, &x, batch, &d_out, false);
        let (out, grads) =
            candle_run(cell, bidirectional, &tensors, &x, batch, &d_out).expect("candle");
        let widen = |v: &[f32]| v.iter().map(|&a| a as f64).collect::<Vec<f64>>();
        let what = format!("{cell} bidirectional={bidirectional}");
        super::assert_close(
            &format!("{what} output vs candle"),
            &fast.out,
            &widen(&out),
            4e-6,
        );
        let mut k = 0;
        for &reverse in s.directions() {
            for tensor in recurrent_tensor_names(reverse) {
                let name = format!("rnn.{tensor}");
                super::assert_close(
                    &format!("{what} {name} gradient vs candle"),
                    &fast.grads[k],
                    &widen(&grads[&name]),
                    1e-5,
                );
                k += 1;
            }
        }
    }
}

#[test]
fn evaluation_is_the_engines_recurrent_op() {
    let batch = 5;
    for (cell, bidirectional) in KINDS {
        let weights = ModelWeights::random(
            architecture(cell, bidirectional),
            InitOptions {
                seed: 81,
                randomize_statistics: true,
            },
        );
        let Layer::Recurrent(s) = &weights.model.root.layers[0] else {
            panic!("the recurrent baselines start with their recurrent layer");
        };
        let tensors: BTreeMap<String, Tensor> = weights
            .tensors()
            .filter_map(|(k, v)| k.strip_prefix("root.").map(|k| (k.to_string(), v.clone())))
            .collect();
        let mut layer = RecurrentLayer::new(s, &tensors).expect("layer");
        let mut rng = SplitMix64::new(82);
        let x = uniform(&mut rng, batch * layer.input_len(), 2.0);
        let mut out = Vec::new();
        let mut pass = Pass {
            kernels: Kernels::best(),
            training: None,
        };
        layer.forward(&mut pass, &x, batch, &mut out);
        let mut want = Vec::new();
        for window in x.chunks_exact(layer.input_len()) {
            let sequence: Vec<f64> = window.iter().map(|&v| v as f64).collect();
            for &reverse in s.directions() {
                let [w_ih, w_hh, b_ih, b_hh] = recurrent_tensor_names(reverse)
                    .map(|t| &tensors[&format!("{}.{t}", s.name)].data);
                let w = RecurrentWeights {
                    w_ih,
                    w_hh,
                    b_ih,
                    b_hh,
                };
                want.extend(ops::recurrent(
                    &sequence,
                    s.input_size,
                    s.cell,
                    s.hidden,
                    w,
                    reverse,
                ));
            }
        }
        super::assert_close(
            &format!("{cell} bidirectional={bidirectional} vs the engine"),
            &out,
            &want,
            4e-6,
        );
    }
}

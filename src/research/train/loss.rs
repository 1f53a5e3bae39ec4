//! The stage heads' losses, mean over the batch, with their gradients, and
//! the predicted classes.
//!
//! One output: binary cross-entropy on the logit `x` of P(upper), target
//! `t = 1 − class` (class 0 is U). It is candle's
//! `binary_cross_entropy_with_logit`, `−[t·log σ(x) + (1 − t)·log(1 − σ(x))]`,
//! written in the form that cannot overflow or take the log of 0:
//! `max(x, 0) − t·x + log(1 + e^(−|x|))` (the same value; candle's form
//! gives ∞ once σ(x) rounds to 0 or 1, past |x| ≈ 17 in f32). Its gradient
//! is `σ(x) − t`.
//!
//! More outputs: softmax cross-entropy, `logsumexp(x) − x[class]` with the
//! maximum subtracted first; its gradient is `softmax(x) − onehot(class)`.
//!
//! Sums run in f64, window by window in order.

/// The batch's mean loss for `logits` (`batch × outputs`) and the true
/// `classes`; writes d(mean loss)/d(logits) into `d_logits` (resized).
/// One output: binary cross-entropy on the logit of P(upper), whose target
/// is 1 − class (class 0 is U). More: softmax cross-entropy.
pub fn loss_and_gradient(
    logits: &[f32],
    classes: &[u32],
    outputs: usize,
    d_logits: &mut Vec<f32>,
) -> f64 {
    let batch = classes.len();
    assert!(outputs > 0, "a head has at least one output");
    assert_eq!(logits.len(), batch * outputs, "logits are [batch][outputs]");
    d_logits.resize(logits.len(), 0.0);
    if batch == 0 {
        return 0.0;
    }
    let scale = 1.0 / batch as f64;
    let mut total = 0.0f64;
    if outputs == 1 {
        for ((&x, &class), d) in logits.iter().zip(classes).zip(d_logits.iter_mut()) {
            assert!(class < 2, "class {class} of a binary head");
            let (x, t) = (f64::from(x), f64::from(1 - class));
            total += x.max(0.0) - t * x + (-x.abs()).exp().ln_1p();
            *d = ((sigmoid(x) - t) * scale) as f32;
        }
    } else {
        for ((row, &class), d) in logits
            .chunks_exact(outputs)
            .zip(classes)
            .zip(d_logits.chunks_exact_mut(outputs))
        {
            let class = class as usize;
            assert!(class < outputs, "class {class} of a {outputs}-way head");
            let max = row
                .iter()
                .map(|&v| f64::from(v))
                .fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = row.iter().map(|&v| (f64::from(v) - max).exp()).sum();
            let log_sum = sum.ln();
            total += log_sum - (f64::from(row[class]) - max);
            for (i, (g, &v)) in d.iter_mut().zip(row).enumerate() {
                let p = (f64::from(v) - max - log_sum).exp();
                let target = if i == class { 1.0 } else { 0.0 };
                *g = ((p - target) * scale) as f32;
            }
        }
    }
    total * scale
}

/// σ(x) without overflow for either sign.
fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// The predicted class of each window's logits (one output: class 0, U,
/// where the logit is ≥ 0).
pub fn predictions(logits: &[f32], outputs: usize) -> Vec<u32> {
    assert!(outputs > 0, "a head has at least one output");
    if outputs == 1 {
        return logits.iter().map(|&l| u32::from(l < 0.0)).collect();
    }
    logits
        .chunks_exact(outputs)
        .map(|row| {
            // The first maximum wins a tie.
            let mut best = 0;
            for (i, &v) in row.iter().enumerate() {
                if v > row[best] {
                    best = i;
                }
            }
            best as u32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::{loss_and_gradient, predictions};
    use crate::core::rng::SplitMix64;

    /// The naive f64 losses, candle's formulas as written: binary
    /// cross-entropy through σ and two logs, softmax through exp and a
    /// normalizing sum; and their gradients, as derived by hand.
    fn reference(logits: &[f64], classes: &[u32], outputs: usize) -> (f64, Vec<f64>) {
        let batch = classes.len() as f64;
        let mut loss = 0.0;
        let mut grad = Vec::new();
        for (row, &class) in logits.chunks(outputs).zip(classes) {
            if outputs == 1 {
                let (s, t) = (1.0 / (1.0 + (-row[0]).exp()), 1.0 - class as f64);
                loss -= t * s.ln() + (1.0 - t) * (1.0 - s).ln();
                grad.push((s - t) / batch);
            } else {
                let sum: f64 = row.iter().map(|v| v.exp()).sum();
                loss -= (row[class as usize].exp() / sum).ln();
                for (i, v) in row.iter().enumerate() {
                    let onehot = f64::from(u8::from(i == class as usize));
                    grad.push((v.exp() / sum - onehot) / batch);
                }
            }
        }
        (loss / batch, grad)
    }

    fn random_case(outputs: usize, batch: usize, spread: f64, seed: u64) -> (Vec<f64>, Vec<u32>) {
        let mut rng = SplitMix64::new(seed);
        let classes_n = if outputs == 1 { 2 } else { outputs as u64 };
        let logits = (0..batch * outputs)
            .map(|_| rng.uniform_in(-spread, spread) as f32 as f64)
            .collect();
        let classes = (0..batch)
            .map(|_| (rng.next_u64() % classes_n) as u32)
            .collect();
        (logits, classes)
    }

    #[test]
    fn reference_gradients_match_central_finite_differences() {
        for outputs in [1, 4, 8] {
            let (logits, classes) = random_case(outputs, 5, 3.0, outputs as u64);
            let (_, grad) = reference(&logits, &classes, outputs);
            let h = 1e-6;
            for i in 0..logits.len() {
                let (mut plus, mut minus) = (logits.clone(), logits.clone());
                plus[i] += h;
                minus[i] -= h;
                let numeric = (reference(&plus, &classes, outputs).0
                    - reference(&minus, &classes, outputs).0)
                    / (2.0 * h);
                assert!(
                    (numeric - grad[i]).abs() <= 1e-8,
                    "{outputs} outputs [{i}]: analytic {}, finite difference {numeric}",
                    grad[i]
                );
            }
        }
    }

    #[test]
    fn losses_match_the_reference() {
        for outputs in [1, 4, 8] {
            for batch in [2, 7, 64] {
                let (logits, classes) =
                    random_case(outputs, batch, 6.0, (outputs * 100 + batch) as u64);
                let (want_loss, want_grad) = reference(&logits, &classes, outputs);
                let l32: Vec<f32> = logits.iter().map(|&v| v as f32).collect();
                let mut grad = vec![1.0; 3]; // resized and overwritten
                let loss = loss_and_gradient(&l32, &classes, outputs, &mut grad);
                assert!(
                    (loss - want_loss).abs() <= 1e-12 * want_loss.abs().max(1.0),
                    "{loss} vs {want_loss}"
                );
                assert_eq!(grad.len(), want_grad.len());
                for (i, (g, w)) in grad.iter().zip(&want_grad).enumerate() {
                    assert!(
                        (f64::from(*g) - w).abs() <= 1e-7 * w.abs().max(1e-3),
                        "[{i}] {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn large_logits_stay_finite() {
        // Right with confidence: ~0 loss; wrong: the logit's size.
        let mut grad = Vec::new();
        let loss = loss_and_gradient(&[200.0, -200.0], &[0, 1], 1, &mut grad);
        assert!(
            loss.abs() < 1e-80 && grad.iter().all(|g| g.abs() < 1e-30),
            "{loss} {grad:?}"
        );
        let loss = loss_and_gradient(&[200.0, -300.0], &[1, 0], 1, &mut grad);
        assert!((loss - 250.0).abs() < 1e-9, "{loss}");
        assert_eq!(grad, [0.5, -0.5]);
        let loss = loss_and_gradient(&[1000.0, 0.0, -1000.0], &[2], 3, &mut grad);
        assert!((loss - 2000.0).abs() < 1e-9, "{loss}");
        assert_eq!(grad, [1.0, 0.0, -1.0]);
    }

    #[test]
    fn matches_candle() {
        use candle_core::{DType, Device, Tensor};
        let dev = Device::Cpu;
        for outputs in [1, 8] {
            let (logits, classes) = random_case(outputs, 64, 4.0, 3 + outputs as u64);
            let l32: Vec<f32> = logits.iter().map(|&v| v as f32).collect();
            let mut grad = Vec::new();
            let loss = loss_and_gradient(&l32, &classes, outputs, &mut grad);
            let x = candle_core::Var::from_vec(l32.clone(), (64, outputs), &dev).unwrap();
            let y = Tensor::from_vec(classes.clone(), 64, &dev).unwrap();
            let candle_loss = if outputs == 1 {
                let t = y.to_dtype(DType::F32).unwrap().affine(-1.0, 1.0).unwrap();
                let x = x.as_tensor().squeeze(1).unwrap();
                candle_nn::loss::binary_cross_entropy_with_logit(&x, &t).unwrap()
            } else {
                candle_nn::loss::cross_entropy(x.as_tensor(), &y).unwrap()
            };
            let want: Vec<f32> = candle_loss
                .backward()
                .unwrap()
                .get(x.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let want_loss = f64::from(candle_loss.to_scalar::<f32>().unwrap());
            assert!(
                (loss - want_loss).abs() <= 1e-6 * want_loss,
                "{loss} vs candle {want_loss}"
            );
            for (g, w) in grad.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-6 * w.abs().max(1e-2),
                    "{g} vs candle {w}"
                );
            }
        }
    }

    #[test]
    fn predictions_follow_the_heads() {
        assert_eq!(
            predictions(&[0.0, -0.0, 1e-30, -1e-30, -5.0, 3.0], 1),
            [0, 0, 0, 1, 1, 0]
        );
        let logits = [
            0.1, 0.7, 0.7, 0.2, /**/ 3.0, 3.0, 3.0, 3.0, /**/ -1.0, -2.0, -3.0, -0.5,
        ];
        assert_eq!(predictions(&logits, 4), [1, 0, 3]);
    }
}

//! The losses (placeholder: being written).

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
    let _ = (logits, classes, outputs, d_logits);
    unimplemented!("losses")
}

/// The predicted class of each window's logits (one output: class 0, U,
/// where the logit is ≥ 0).
pub fn predictions(logits: &[f32], outputs: usize) -> Vec<u32> {
    let _ = (logits, outputs);
    unimplemented!("losses")
}

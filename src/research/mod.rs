//! The research tools (the `research` feature): the synthetic data set
//! ([`synth`], [`dataset`]), scores ([`metrics`]), the results tables
//! ([`report`]), and with the `train` feature, training ([`train`], on
//! candle) and figures ([`plot`]). Depends on [`crate::core`],
//! [`crate::pipeline`] and the public API; inference never depends on it.

pub mod dataset;
pub mod metrics;
#[cfg(feature = "train")]
pub mod plot;
pub mod report;
pub mod synth;
#[cfg(feature = "train")]
pub mod train;

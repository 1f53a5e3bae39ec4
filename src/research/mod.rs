//! The research tools (the `research` feature): the synthetic data set
//! ([`synth`], [`dataset`]), hold-outs, splits and the statistics of
//! repeated runs ([`protocol`]), scores ([`metrics`]), the results tables
//! ([`report`]), training on the CPU backend's kernels ([`train`]), and
//! with the `figures` feature the PNG figures ([`plot`]). Depends on [`crate::core`],
//! [`crate::pipeline`] and the public API; inference never depends on it.

pub mod dataset;
pub mod example;
pub mod metrics;
#[cfg(feature = "figures")]
pub mod plot;
pub mod protocol;
pub mod report;
pub mod synth;
pub mod train;

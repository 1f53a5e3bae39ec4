#![warn(missing_docs)]
//! rlcnn: the RL-CNN collision localizer (root CNN: upper/lower half; leaf CNN:
//! one of four radial regions in that half) on the CPU and, with the `gpu`
//! feature (on by default), on any GPU through wgpu.
//!
//! The modules follow the data (ARCHITECTURE.md draws it):
//! [`core`] (the architecture as data, windows, localizations, weights) →
//! [`backend`] (f64 reference, native CPU, GPU) → [`localizer`] (validation,
//! normalization, routing results into [`Localization`]s) → `pipeline`
//! (recordings and NPY windows in, result files out; feature `formats`).
//! [`diagnostics`] measures and cross-checks backends; `research` (feature
//! `research`) makes the synthetic data set, trains and reports.
//!
//! [`monitor`] turns a live stream of IMU samples into collision events
//! (a causal detector, then the localizer), and [`worker`] runs a localizer
//! on its own thread for callers that must not block.
//!
//! `--no-default-features` builds the lean core an embedder needs: `core`,
//! `backend`, `localizer`, `monitor`, `worker` and `diagnostics`, with the
//! reference and CPU backends and no GPU crate; `--features gpu` adds the
//! GPU backend (`backend::gpu`, wgpu and naga).

// The unit tests share the integration tests' candle oracle
// (`tests/train_oracle/candle_net.rs`), which names this crate `rlcnn`.
#[cfg(test)]
extern crate self as rlcnn;

pub mod backend;
pub mod core;
pub mod diagnostics;
pub mod error;
#[cfg(feature = "interop")]
pub mod interop;
pub mod localizer;
pub mod monitor;
#[cfg(feature = "formats")]
pub mod pipeline;
#[cfg(feature = "research")]
pub mod research;
pub mod worker;

pub use crate::core::localization::{Half, Localization, Region};
pub use crate::core::weights::ModelWeights;
pub use crate::core::window::{Rejection, Window};
pub use error::{Error, Result};
pub use localizer::{Localizer, LocalizerBuilder, Scored};
pub use monitor::{CollisionEvent, CollisionMonitor, MonitorEvent, MonitorOptions};

// The book's Rust programs (docs/src/) are doctests, so `cargo test --doc`
// compiles and runs each as printed; `tests/book.rs` checks that every
// chapter holding a `rust` block is listed here.
#[cfg(doctest)]
mod book {
    #[doc = include_str!("../docs/src/embedding-rust.md")]
    mod embedding_rust {}
}

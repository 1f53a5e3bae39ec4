//! rlcnn: the RL-CNN collision localizer (root CNN: upper/lower half; leaf CNN:
//! one of four radial regions in that half) on the CPU and on any GPU through
//! wgpu.
//!
//! The layers of the crate follow the data: [`model`] (the architecture as
//! data) → [`weights`] (safetensors in, validated tensors out) → [`backend`]
//! (f64 reference, native CPU, GPU) → [`localizer`] (validation, normalization, routing
//! results into [`Localization`]s) → [`input`] / [`output`] (files, through
//! [`files`], which never writes over an input and never leaves a half file).

pub mod backend;
pub mod bench;
pub mod collisions;
pub mod dataset;
pub mod error;
pub mod files;
pub mod input;
pub mod localization;
pub mod localizer;
pub mod metrics;
pub mod model;
pub mod npy;
pub mod output;
#[cfg(feature = "train")]
pub mod plot;
pub mod recording;
pub mod report;
pub mod resample;
pub mod rng;
pub mod segment;
pub mod synth;
#[cfg(feature = "train")]
pub mod train;
pub mod verify;
pub mod weights;
pub mod window;

pub use error::{Error, Result};
pub use localization::{Half, Localization, Region};
pub use localizer::{Localizer, Scored};
pub use weights::ModelWeights;
pub use window::{Rejection, Window};

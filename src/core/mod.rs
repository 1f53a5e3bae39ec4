//! The inference core's data: the architecture as data ([`model`]), one
//! input window ([`window`]), what a window is found to be ([`localization`]),
//! the validated weights ([`weights`]), a seeded generator ([`rng`]) and safe
//! file writing ([`files`]). Depends on nothing else in the crate.

pub mod files;
pub mod layout;
pub mod localization;
pub mod model;
pub mod rng;
pub mod weights;
pub mod window;

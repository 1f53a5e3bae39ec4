//! Recorded data in and scored rows out (the `formats` feature): continuous
//! recordings ([`recording`], [`resample`]), collision detection and
//! windowing ([`segment`], [`collisions`]), NPY windows ([`input`], [`npy`])
//! and result files ([`output`]); [`scorer`] puts them together: files in,
//! one row per window or collision out, nothing lost. Depends on [`crate::core`] and the public
//! [`crate::Localizer`] API, never on a backend's internals.

pub mod collisions;
pub mod input;
pub mod merge;
pub mod npy;
pub mod output;
pub mod recording;
pub mod resample;
pub mod scorer;
pub mod segment;
pub mod shard;

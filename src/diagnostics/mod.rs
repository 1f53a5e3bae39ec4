//! Measuring and cross-checking backends: latency and throughput
//! ([`bench`](mod@bench)), window-by-window agreement of two backends
//! ([`verify`]), and a monitor's real-time replay of recorded samples with
//! its latency percentiles ([`replay`]).
//! Depends on [`crate::core`], the [`crate::backend::Backend`] trait and the
//! public [`crate::Localizer`] API.

pub mod bench;
pub mod replay;
pub mod verify;

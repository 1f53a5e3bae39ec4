//! One labelled window, the unit every data set holds: shared by the
//! generator ([`crate::research::synth`]), which makes them, and the data-set
//! files ([`crate::research::dataset`]), which store them, so neither module
//! depends on the other for it.

use crate::core::localization::Region;
use crate::core::window::Window;

/// One window of a data set with its labels. Indices are global indices in
/// the set's [`Layout`](crate::core::layout::Layout).
#[derive(Clone, Debug, PartialEq)]
pub struct Example {
    /// The raw window, cut at `onset_sample`.
    pub window: Window,
    /// The point hit (global point index).
    pub point: usize,
    /// Its region (global region index; the single-stage models' class).
    pub region: Region,
    /// Its group (the root's class).
    pub group: usize,
    /// The recording the window was cut from, as the labels table names it
    /// (relative to the table; `recordings/…` for `rlcnn synth`).
    pub recording: String,
    /// The trial, where the labels say (kept as metadata; a trial lies
    /// within its recording, which the train/validation split keeps whole).
    pub trial: Option<String>,
    /// The joint configuration, where the labels say.
    pub configuration: Option<String>,
    /// The onset the window was cut at, in the recording's own samples.
    pub onset_sample: usize,
    /// The true contact sample, where known (the generator knows it).
    pub true_onset_sample: Option<usize>,
    /// The labels table's extra columns, in [`Manifest::extra_columns`](crate::research::dataset::Manifest::extra_columns) order.
    pub extra: Vec<String>,
}

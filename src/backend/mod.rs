//! Backends run a [`crate::model::Model`] on normalized windows.
//!
//! [`cpu`] is the plain reference (the oracle for every GPU test);
//! the GPU backend runs the same description through WGSL.

pub mod cpu;
pub mod gpu;

use crate::error::Result;
use crate::localization::Localization;
use crate::model::{Architecture, REGIONS, REGIONS_PER_HALF};
use crate::window::Window;

/// What the model's stages output for one window, before interpretation.
#[derive(Clone, Debug, PartialEq)]
pub struct StageOutputs {
    /// The root stage's output: 1 value (P(upper)) for RL-CNN, 8 for a single-stage model.
    pub root: Vec<f32>,
    /// For two-stage models: the leaf that ran (0 = upper, 1 = lower) and its 4 probabilities.
    pub leaf: Option<(usize, Vec<f32>)>,
}

impl StageOutputs {
    /// Interprets the outputs as a localization.
    pub fn localization(&self, architecture: Architecture) -> Localization {
        match architecture {
            Architecture::RlCnn => {
                let (_, leaf) = self.leaf.as_ref().expect("two-stage output has a leaf");
                let mut p_leaf = [0.0; REGIONS_PER_HALF];
                p_leaf.copy_from_slice(leaf);
                Localization::from_two_stage(self.root[0], p_leaf)
            }
            Architecture::Dcnn | Architecture::BnDcnn => {
                let mut p = [0.0; REGIONS];
                p.copy_from_slice(&self.root);
                Localization::from_eight_regions(&p)
            }
        }
    }
}

/// Runs the model on batches of normalized, finite windows.
pub trait Backend: Send + Sync {
    /// A one-line description (e.g. "cpu (2 threads)" or the adapter name).
    fn describe(&self) -> String;

    /// One [`StageOutputs`] per window, in order.
    fn infer(&self, windows: &[Window]) -> Result<Vec<StageOutputs>>;
}

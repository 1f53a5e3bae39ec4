//! The one batch currency every backend writes: flat, window-major outputs
//! of each stage, in buffers the caller owns, sized from the model.
//!
//! A backend reads `N` normalized windows laid back to back (`N` ×
//! [`WINDOW_VALUES`] values) and writes,
//! per window, the root's probabilities and logits, which leaf ran, and that
//! leaf's probabilities and logits ([`Backend::run`]).
//! Every size comes from the model's stages ([`OutputShape::of`]), never from
//! the 2 × 4 region layout, so a model with other groups and regions changes
//! no signature here.

use crate::core::localization::Localization;
use crate::core::model::{Head, Model, Stage};
use crate::core::window::WINDOW_VALUES;
use crate::error::{try_reserve_for, Error, Result};

use super::Backend;

/// What [`BatchOutputsMut::leaf_ran`] holds for a window no leaf ran on
/// (every window of a single-stage model).
pub const NO_LEAF: u32 = u32::MAX;

/// How many values each stage of a model writes per window (all 0 by
/// default: no outputs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct OutputShape {
    /// Values the root writes per window: 1 (P(group 0), the paper's
    /// P(upper)) for a sigmoid root over two groups, the number of classes
    /// for a softmax root (one per group, or one per region for a
    /// single-stage model).
    pub root_values: usize,
    /// The number of leaves (0 for a single-stage model).
    pub leaves: usize,
    /// Values per window of the leaf that ran: the largest leaf's class
    /// count (0 without leaves). A window whose leaf has fewer classes has
    /// its entries past them written as 0.0.
    pub leaf_values: usize,
}

/// Values a stage's head writes per window.
fn head_values(stage: &Stage) -> usize {
    match stage.head() {
        Some(Head::Binary) => 1,
        Some(Head::Classes(n)) => n,
        // A validated model always ends in a head; a stage without one
        // writes its last layer's outputs.
        None => stage.output_len(),
    }
}

impl OutputShape {
    /// The shape of `model`'s outputs.
    pub fn of(model: &Model) -> Self {
        OutputShape {
            root_values: head_values(&model.root),
            leaves: model.leaves.len(),
            leaf_values: model.leaves.iter().map(head_values).max().unwrap_or(0),
        }
    }

    /// Whether a leaf runs after the root.
    pub fn is_two_stage(&self) -> bool {
        self.leaves > 0
    }
}

/// The outputs of a batch of `N` windows, window-major, in slices the
/// caller owns: what [`Backend::run`] writes. Every
/// entry of every slice is written.
#[derive(Debug, Default)]
pub struct BatchOutputsMut<'a> {
    /// The root's probabilities: `N` × [`OutputShape::root_values`].
    pub root_probabilities: &'a mut [f32],
    /// The root's logits (before its sigmoid or softmax), as many.
    pub root_logits: &'a mut [f32],
    /// The leaf that ran on each window, its group index (0 = upper,
    /// 1 = lower in the paper's layout, as in [`Model::leaves`]), or
    /// [`NO_LEAF`]: `N` values.
    pub leaf_ran: &'a mut [u32],
    /// The probabilities of the leaf that ran: `N` × [`OutputShape::leaf_values`],
    /// 0.0 past that leaf's classes.
    pub leaf_probabilities: &'a mut [f32],
    /// That leaf's logits (before its softmax), as many, 0.0 past its classes.
    pub leaf_logits: &'a mut [f32],
}

impl BatchOutputsMut<'_> {
    /// The number of windows these slices hold outputs for, checked against
    /// `shape`: an error names the first slice whose length is not `N` times
    /// its values per window.
    pub fn windows(&self, shape: &OutputShape) -> Result<usize> {
        let n = self.leaf_ran.len();
        let expect = |what: &str, len: usize, per_window: usize| {
            if len == n * per_window {
                Ok(())
            } else {
                Err(Error::InvalidArgument(format!(
                    "{what} holds {len} values for {n} windows; expected {} ({per_window} per window)",
                    n * per_window
                )))
            }
        };
        expect(
            "root_probabilities",
            self.root_probabilities.len(),
            shape.root_values,
        )?;
        expect("root_logits", self.root_logits.len(), shape.root_values)?;
        expect(
            "leaf_probabilities",
            self.leaf_probabilities.len(),
            shape.leaf_values,
        )?;
        expect("leaf_logits", self.leaf_logits.len(), shape.leaf_values)?;
        Ok(n)
    }

    /// [`BatchOutputsMut::windows`], and that `windows` holds that many
    /// whole windows: what every backend checks before it runs.
    pub fn check(&self, shape: &OutputShape, windows: &[f32]) -> Result<usize> {
        let n = self.windows(shape)?;
        if windows.len() != n * WINDOW_VALUES {
            return Err(Error::InvalidArgument(format!(
                "run: {} values for {n} windows; expected {} ({WINDOW_VALUES} per window)",
                windows.len(),
                n * WINDOW_VALUES
            )));
        }
        Ok(n)
    }

    /// The slices of the first `windows` windows, and those of the rest
    /// (for a backend that hands parts of a batch to threads or
    /// submissions). Panics if there are fewer windows.
    pub fn split_at(self, windows: usize, shape: &OutputShape) -> (Self, Self) {
        let (r, l) = (shape.root_values, shape.leaf_values);
        let (root_probabilities, rp) = self.root_probabilities.split_at_mut(windows * r);
        let (root_logits, rl) = self.root_logits.split_at_mut(windows * r);
        let (leaf_ran, lr) = self.leaf_ran.split_at_mut(windows);
        let (leaf_probabilities, lp) = self.leaf_probabilities.split_at_mut(windows * l);
        let (leaf_logits, ll) = self.leaf_logits.split_at_mut(windows * l);
        (
            BatchOutputsMut {
                root_probabilities,
                root_logits,
                leaf_ran,
                leaf_probabilities,
                leaf_logits,
            },
            BatchOutputsMut {
                root_probabilities: rp,
                root_logits: rl,
                leaf_ran: lr,
                leaf_probabilities: lp,
                leaf_logits: ll,
            },
        )
    }
}

/// One window's outputs, borrowed from a [`BatchOutputs`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WindowOutputs<'a> {
    /// The root's probabilities.
    pub root_probabilities: &'a [f32],
    /// The root's logits.
    pub root_logits: &'a [f32],
    /// The leaf that ran, if one did.
    pub leaf_ran: Option<usize>,
    /// The probabilities of the leaf that ran (empty without leaves).
    pub leaf_probabilities: &'a [f32],
    /// That leaf's logits.
    pub leaf_logits: &'a [f32],
}

impl WindowOutputs<'_> {
    /// The answer these outputs give, for a model over `region_shape`
    /// (regions per group: the weights' layout's
    /// [`shape`](crate::core::layout::Layout::shape), which also groups a
    /// single-stage model's regions). Panics when the outputs do not fit
    /// the shape (a validated model's always do).
    pub fn localization(&self, region_shape: &[usize]) -> Localization {
        match self.leaf_ran {
            Some(leaf) => Localization::two_stage(
                region_shape,
                self.root_probabilities,
                leaf,
                self.leaf_probabilities,
            ),
            None => Localization::single_stage(region_shape, self.root_probabilities),
        }
    }
}

/// Buffers for the outputs of batches of windows, owned and reused: they
/// grow to the largest batch seen and then allocate nothing.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchOutputs {
    shape: OutputShape,
    windows: usize,
    root_probabilities: Vec<f32>,
    root_logits: Vec<f32>,
    leaf_ran: Vec<u32>,
    leaf_probabilities: Vec<f32>,
    leaf_logits: Vec<f32>,
}

impl BatchOutputs {
    /// Empty buffers for outputs of `shape`.
    pub fn new(shape: OutputShape) -> Self {
        BatchOutputs {
            shape,
            ..BatchOutputs::default()
        }
    }

    /// Empty buffers for what `backend` writes.
    pub fn for_backend(backend: &dyn Backend) -> Self {
        BatchOutputs::new(backend.output_shape())
    }

    /// The shape these buffers hold.
    pub fn shape(&self) -> OutputShape {
        self.shape
    }

    /// Sizes the buffers for `windows` windows (their values unspecified
    /// until a backend writes them). Growing past what they ever held
    /// reserves memory, and fails with [`Error::OutOfMemory`] rather than
    /// aborting; shrinking keeps the memory for the next batch.
    pub fn resize(&mut self, windows: usize) -> Result<()> {
        fn size<T: Clone>(buffer: &mut Vec<T>, len: usize, fill: T, what: &str) -> Result<()> {
            try_reserve_for(buffer, len, what)?;
            buffer.resize(len, fill);
            Ok(())
        }
        let (root, leaf) = (
            windows * self.shape.root_values,
            windows * self.shape.leaf_values,
        );
        size(
            &mut self.root_probabilities,
            root,
            0.0,
            "the root's probabilities",
        )?;
        size(&mut self.root_logits, root, 0.0, "the root's logits")?;
        size(&mut self.leaf_ran, windows, NO_LEAF, "the leaves that ran")?;
        size(
            &mut self.leaf_probabilities,
            leaf,
            0.0,
            "the leaf's probabilities",
        )?;
        size(&mut self.leaf_logits, leaf, 0.0, "the leaf's logits")?;
        self.windows = windows;
        Ok(())
    }

    /// The number of windows the buffers are sized for.
    pub fn len(&self) -> usize {
        self.windows
    }

    /// Whether the buffers are sized for no window.
    pub fn is_empty(&self) -> bool {
        self.windows == 0
    }

    /// The slices a backend writes.
    pub fn as_mut(&mut self) -> BatchOutputsMut<'_> {
        BatchOutputsMut {
            root_probabilities: &mut self.root_probabilities,
            root_logits: &mut self.root_logits,
            leaf_ran: &mut self.leaf_ran,
            leaf_probabilities: &mut self.leaf_probabilities,
            leaf_logits: &mut self.leaf_logits,
        }
    }

    /// Sizes the buffers for the windows laid back to back in `windows`
    /// (`N` × [`WINDOW_VALUES`] values) and has `backend` fill them.
    pub fn run(&mut self, backend: &dyn Backend, windows: &[f32]) -> Result<()> {
        if !windows.len().is_multiple_of(WINDOW_VALUES) {
            return Err(Error::InvalidArgument(format!(
                "run: {} values are not whole windows of {WINDOW_VALUES}",
                windows.len()
            )));
        }
        self.resize(windows.len() / WINDOW_VALUES)?;
        backend.run(windows, self.as_mut())
    }

    /// Window `i`'s outputs. Panics when `i` ≥ [`BatchOutputs::len`].
    pub fn window(&self, i: usize) -> WindowOutputs<'_> {
        let (r, l) = (self.shape.root_values, self.shape.leaf_values);
        WindowOutputs {
            root_probabilities: &self.root_probabilities[i * r..][..r],
            root_logits: &self.root_logits[i * r..][..r],
            leaf_ran: (self.leaf_ran[i] != NO_LEAF).then_some(self.leaf_ran[i] as usize),
            leaf_probabilities: &self.leaf_probabilities[i * l..][..l],
            leaf_logits: &self.leaf_logits[i * l..][..l],
        }
    }

    /// Window `i`'s answer for a model over `region_shape` (see
    /// [`WindowOutputs::localization`]). Panics when `i` ≥
    /// [`BatchOutputs::len`].
    pub fn localization(&self, i: usize, region_shape: &[usize]) -> Localization {
        self.window(i).localization(region_shape)
    }
}

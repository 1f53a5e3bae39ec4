//! The RL-CNN architecture as data: layer kinds (`layers.rs`), stages,
//! architectures and the models built from them. Depends on nothing.
//!
//! A [`Stage`] is a list of [`Layer`]s applied to one input window; a [`Model`]
//! is a root stage plus one leaf stage per root outcome. Backends interpret this
//! description instead of hard-wiring the network, so the paper's single-stage
//! baselines (DCNN, BN-DCNN) run through the same code as RL-CNN.

use std::fmt;

mod layers;
pub use layers::*;

/// Samples per window at [`SAMPLE_RATE_HZ`]: 400 samples are 267 ms, the
/// paper's "effective period" (Section 3: "the effective period is set to
/// 267 ms ... we set the pre-collision period to 20 ms"), of which
/// [`PRE_TRIGGER_SAMPLES`] (20 ms) come before the collision onset and 370
/// (247 ms) from it.
pub const WINDOW_SAMPLES: usize = 400;
/// The IMU's sampling rate.
pub const SAMPLE_RATE_HZ: f64 = 1500.0;
/// Samples of a window before the collision onset (20 ms at 1 500 Hz).
pub const PRE_TRIGGER_SAMPLES: usize = 30;
/// IMU axes per sample, in the order of [`AXIS_NAMES`].
pub const AXES: usize = 6;
/// Axis order of every window: accelerometer x, y, z then gyroscope x, y, z.
pub const AXIS_NAMES: [&str; AXES] = ["ax", "ay", "az", "gx", "gy", "gz"];

/// What the last layer of a stage produces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// One sigmoid output: P(first outcome), e.g. P(upper) for the root.
    Binary,
    /// Softmax over this many classes.
    Classes(usize),
}

/// A chain of layers over one input window, with its tensor-name prefix.
#[derive(Clone, Debug, PartialEq)]
pub struct Stage {
    /// Tensor-name prefix in the weights file: `root`, `upper`, `lower`.
    pub name: String,
    /// The shape the stage reads.
    pub input: MapShape,
    /// Its layers, in order.
    pub layers: Vec<Layer>,
}

impl Stage {
    /// The shape after each layer; fails on the first layer that cannot take its input.
    pub fn shapes(&self) -> Result<Vec<Shape>, String> {
        let mut shape = Shape::Map(self.input);
        let mut shapes = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            shape = layer
                .output_shape(shape)
                .map_err(|e| format!("stage {}, layer {i} ({}): {e}", self.name, layer.kind()))?;
            shapes.push(shape);
        }
        Ok(shapes)
    }

    /// Parameters in the stage.
    pub fn parameter_count(&self) -> usize {
        self.layers.iter().map(Layer::parameter_count).sum()
    }

    /// The head, read off the last layer; `None` if the stage does not end in a
    /// sigmoid-1 or softmax dense layer.
    pub fn head(&self) -> Option<Head> {
        match self.layers.last()? {
            Layer::Dense(d) => match d.activation {
                Activation::Sigmoid if d.out_features == 1 => Some(Head::Binary),
                Activation::Softmax => Some(Head::Classes(d.out_features)),
                _ => None,
            },
            _ => None,
        }
    }

    /// Number of values the stage outputs per window.
    pub fn output_len(&self) -> usize {
        match self.head() {
            Some(Head::Binary) => 1,
            Some(Head::Classes(n)) => n,
            None => 0,
        }
    }

    /// Every tensor the stage expects, with the stage prefix.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        self.layers
            .iter()
            .flat_map(Layer::tensors)
            .map(|t| TensorSpec {
                name: format!("{}.{}", self.name, t.name),
                shape: t.shape,
            })
            .collect()
    }

    /// Whether any layer needs batch-norm eps.
    pub fn has_batch_norm(&self) -> bool {
        self.layers.iter().any(|l| matches!(l, Layer::BatchNorm(_)))
    }
}

/// Which network a weights file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Architecture {
    /// The paper's two-stage root/leaf network (Table 3).
    RlCnn,
    /// Single-stage baseline without batch norm (Table 2, 8 regions).
    Dcnn,
    /// Single-stage baseline with batch norm.
    BnDcnn,
    /// Recurrent baselines (Table 4): one layer of 30 units over the 400
    /// steps, then a dense 8-way softmax.
    Lstm,
    /// A bidirectional LSTM (baseline).
    BiLstm,
    /// A GRU (baseline).
    Gru,
    /// A bidirectional GRU (baseline).
    BiGru,
}

impl Architecture {
    /// Every architecture, RL-CNN first.
    pub const ALL: [Architecture; 7] = [
        Architecture::RlCnn,
        Architecture::Dcnn,
        Architecture::BnDcnn,
        Architecture::Lstm,
        Architecture::BiLstm,
        Architecture::Gru,
        Architecture::BiGru,
    ];

    /// Whether a root routes to leaves (RL-CNN) or one stage gives every region.
    pub fn is_two_stage(&self) -> bool {
        *self == Architecture::RlCnn
    }

    /// The recurrent cell and direction of the recurrent baselines.
    pub fn recurrent(&self) -> Option<(RecurrentCell, bool)> {
        match self {
            Architecture::Lstm => Some((RecurrentCell::Lstm, false)),
            Architecture::BiLstm => Some((RecurrentCell::Lstm, true)),
            Architecture::Gru => Some((RecurrentCell::Gru, false)),
            Architecture::BiGru => Some((RecurrentCell::Gru, true)),
            _ => None,
        }
    }

    /// The names [`Architecture::parse`] accepts, for messages.
    pub fn names() -> String {
        Self::ALL.map(|a| a.as_str()).join(", ")
    }

    /// The name used in weights metadata and on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            Architecture::RlCnn => "rl-cnn",
            Architecture::Dcnn => "dcnn",
            Architecture::BnDcnn => "bn-dcnn",
            Architecture::Lstm => "lstm",
            Architecture::BiLstm => "bi-lstm",
            Architecture::Gru => "gru",
            Architecture::BiGru => "bi-gru",
        }
    }

    /// The name the paper's tables give it.
    pub fn paper_name(&self) -> &'static str {
        match self {
            Architecture::RlCnn => "RL-CNN",
            Architecture::Dcnn => "DCNN",
            Architecture::BnDcnn => "BN-DCNN",
            Architecture::Lstm => "LSTM",
            Architecture::BiLstm => "BiLSTM",
            Architecture::Gru => "GRU",
            Architecture::BiGru => "BiGRU",
        }
    }

    /// The architecture named as on the command line (`rl-cnn`, `bi-lstm`, …).
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.as_str() == s)
    }
}

impl fmt::Display for Architecture {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A root stage and, for two-stage models, one leaf per root outcome.
///
/// ```
/// use rlcnn::core::model::{Architecture, Model};
/// let model = Model::new(Architecture::RlCnn);
/// assert_eq!(model.leaves.len(), 2);
/// assert_eq!(model.root.parameter_count(), 13_277_633);
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct Model {
    /// Which architecture this is.
    pub architecture: Architecture,
    /// The first stage (RL-CNN: the group of regions, in the paper's layout
    /// upper or lower half; single-stage models: every region).
    pub root: Stage,
    /// Empty for single-stage models; otherwise one leaf per group (the
    /// paper's `[upper, lower]`): a window runs the leaf its root routes to
    /// (P(group 0) ≥ 0.5 for a sigmoid root, else the argmax).
    pub leaves: Vec<Stage>,
}

/// The name of group `group`'s leaf among `groups`: `upper` and `lower`
/// for two groups (the paper's tensor names), `leaf1` … otherwise.
pub fn leaf_name(groups: usize, group: usize) -> String {
    match (groups, group) {
        (2, 0) => "upper".into(),
        (2, _) => "lower".into(),
        _ => format!("leaf{}", group + 1),
    }
}

/// Threshold on the root's P(upper) at and above which the upper leaf runs.
pub const UPPER_THRESHOLD: f32 = 0.5;

fn feature_extractor(batch_norm: bool) -> Vec<Layer> {
    let mut layers = vec![Layer::conv("conv1", 1, 64)];
    if batch_norm {
        layers.push(Layer::batch_norm("bn1", 64));
    }
    layers.extend([Layer::Relu, Layer::pool(), Layer::Dropout { rate: 0.5 }]);
    layers.push(Layer::conv("conv2", 64, 64));
    if batch_norm {
        layers.push(Layer::batch_norm("bn2", 64));
    }
    layers.extend([Layer::Relu, Layer::pool(), Layer::Flatten]);
    layers
}

const WINDOW_SHAPE: MapShape = MapShape {
    channels: 1,
    height: WINDOW_SAMPLES,
    width: AXES,
};
const FLAT_FEATURES: usize = 64 * 100 * 2;
/// Hidden units of the recurrent baselines (paper Table 4).
pub const RECURRENT_HIDDEN: usize = 30;

impl Model {
    /// The model of `architecture` over the paper's 2 × 4 layout.
    pub fn new(architecture: Architecture) -> Self {
        Model::for_shape(architecture, &[4, 4])
            .expect("the paper's shape builds every architecture")
    }

    /// The model of `architecture` over a layout with `regions_per_group[g]`
    /// regions in group `g` (a [`Layout`](crate::core::layout::Layout)'s
    /// [`shape`](crate::core::layout::Layout::shape)).
    ///
    /// RL-CNN: a root over the groups (one sigmoid output, P(first group),
    /// for 2 groups; a softmax over them otherwise) and one leaf per group,
    /// a softmax over that group's regions. Its leaves are named `upper` and
    /// `lower` for 2 groups (the paper's tensor names), `leaf1` … otherwise.
    /// The single-stage models end in one softmax over every region.
    ///
    /// ```
    /// use rlcnn::core::model::{Architecture, Head, Model};
    /// let model = Model::for_shape(Architecture::RlCnn, &[4, 2, 3]).unwrap();
    /// assert_eq!(model.root.head(), Some(Head::Classes(3)));
    /// assert_eq!(model.leaves[2].head(), Some(Head::Classes(3)));
    /// assert_eq!(model.leaves[1].name, "leaf2");
    /// assert_eq!(model.region_shape(), vec![4, 2, 3]);
    /// ```
    pub fn for_shape(
        architecture: Architecture,
        regions_per_group: &[usize],
    ) -> Result<Self, String> {
        use crate::core::layout::{MAX_GROUPS, MAX_REGIONS_PER_GROUP};
        let groups = regions_per_group.len();
        if groups == 0 || groups > MAX_GROUPS {
            return Err(format!("{groups} groups: expected 1 to {MAX_GROUPS}"));
        }
        if let Some(g) = regions_per_group
            .iter()
            .position(|&r| r == 0 || r > MAX_REGIONS_PER_GROUP)
        {
            return Err(format!(
                "group {} has {} regions: expected 1 to {MAX_REGIONS_PER_GROUP}",
                g + 1,
                regions_per_group[g]
            ));
        }
        let regions: usize = regions_per_group.iter().sum();
        let stage = |name: &str, layers: Vec<Layer>| Stage {
            name: name.into(),
            input: WINDOW_SHAPE,
            layers,
        };
        let model = match architecture {
            Architecture::RlCnn => {
                if groups < 2 {
                    return Err(
                        "rl-cnn routes between groups: its layout needs at least 2 groups".into(),
                    );
                }
                let mut root = feature_extractor(true);
                root.extend([
                    Layer::dense("fc1", FLAT_FEATURES, 1024, Activation::Relu),
                    Layer::dense("fc2", 1024, 128, Activation::Relu),
                    if groups == 2 {
                        Layer::dense("fc3", 128, 1, Activation::Sigmoid)
                    } else {
                        Layer::dense("fc3", 128, groups, Activation::Softmax)
                    },
                ]);
                let leaf = |g: usize, classes: usize| {
                    let mut layers = feature_extractor(true);
                    layers.extend([
                        Layer::dense("fc1", FLAT_FEATURES, 1024, Activation::Relu),
                        Layer::dense("fc2", 1024, classes, Activation::Softmax),
                    ]);
                    stage(&leaf_name(groups, g), layers)
                };
                Model {
                    architecture,
                    root: stage("root", root),
                    leaves: regions_per_group
                        .iter()
                        .enumerate()
                        .map(|(g, &r)| leaf(g, r))
                        .collect(),
                }
            }
            Architecture::Dcnn | Architecture::BnDcnn => {
                let mut layers = feature_extractor(architecture == Architecture::BnDcnn);
                layers.extend([
                    Layer::dense("fc1", FLAT_FEATURES, 1024, Activation::Relu),
                    Layer::dense("fc2", 1024, regions, Activation::Softmax),
                ]);
                Model {
                    architecture,
                    root: stage("root", layers),
                    leaves: Vec::new(),
                }
            }
            Architecture::Lstm | Architecture::BiLstm | Architecture::Gru | Architecture::BiGru => {
                let (cell, bidirectional) = architecture.recurrent().expect("recurrent");
                let features = RECURRENT_HIDDEN * (1 + bidirectional as usize);
                Model {
                    architecture,
                    root: stage(
                        "root",
                        vec![
                            Layer::Recurrent(Recurrent {
                                name: "rnn".into(),
                                cell,
                                input_size: AXES,
                                hidden: RECURRENT_HIDDEN,
                                bidirectional,
                            }),
                            Layer::dense("fc", features, regions, Activation::Softmax),
                        ],
                    ),
                    leaves: Vec::new(),
                }
            }
        };
        Ok(model)
    }

    /// Regions per group as the heads give them: each leaf's classes for a
    /// two-stage model, `[regions]` (one group) for a single-stage one. The
    /// groups of a single-stage model come from its layout, not its heads.
    pub fn region_shape(&self) -> Vec<usize> {
        if self.leaves.is_empty() {
            vec![self.root.output_len()]
        } else {
            self.leaves.iter().map(Stage::output_len).collect()
        }
    }

    /// Regions the model tells apart.
    pub fn region_count(&self) -> usize {
        self.region_shape().iter().sum()
    }

    /// All stages, root first.
    pub fn stages(&self) -> impl Iterator<Item = &Stage> {
        std::iter::once(&self.root).chain(self.leaves.iter())
    }

    /// Parameters in every stage.
    pub fn parameter_count(&self) -> usize {
        self.stages().map(Stage::parameter_count).sum()
    }

    /// Every recurrent layer: its tensor-name prefix (`root.rnn`), hidden
    /// size and whether it is bidirectional.
    pub fn recurrent_layers(&self) -> Vec<(String, usize, bool)> {
        self.stages()
            .flat_map(|s| {
                s.layers.iter().filter_map(move |l| match l {
                    Layer::Recurrent(r) => {
                        Some((format!("{}.{}", s.name, r.name), r.hidden, r.bidirectional))
                    }
                    _ => None,
                })
            })
            .collect()
    }

    /// Whether some stage has a batch norm.
    pub fn has_batch_norm(&self) -> bool {
        self.stages().any(Stage::has_batch_norm)
    }

    /// Checks that the description is consistent: shapes chain, heads fit the routing.
    pub fn validate(&self) -> Result<(), String> {
        for stage in self.stages() {
            stage.shapes()?;
            if stage.head().is_none() {
                return Err(format!(
                    "stage {} must end in a sigmoid-1 or softmax dense layer",
                    stage.name
                ));
            }
        }
        let leaf_heads_ok = || {
            for leaf in &self.leaves {
                if !matches!(leaf.head(), Some(Head::Classes(n)) if n >= 1) {
                    return Err(format!(
                        "leaf {} must end in a softmax over its regions",
                        leaf.name
                    ));
                }
            }
            Ok(())
        };
        match (self.leaves.len(), self.root.head()) {
            (0, Some(Head::Classes(n))) if n >= 1 => Ok(()),
            (2, Some(Head::Binary)) => leaf_heads_ok(),
            (n, Some(Head::Classes(g))) if n >= 3 && g == n => leaf_heads_ok(),
            (n, head) => Err(format!(
                "a root with head {head:?} and {n} leaves does not route: two leaves need a sigmoid-1 root, three or more a softmax over as many"
            )),
        }
    }
}

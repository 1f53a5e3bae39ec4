//! The RL-CNN architecture as data.
//!
//! A [`Stage`] is a list of [`Layer`]s applied to one input window; a [`Model`]
//! is a root stage plus one leaf stage per root outcome. Backends interpret this
//! description instead of hard-wiring the network, so the paper's single-stage
//! baselines (DCNN, BN-DCNN) run through the same code as RL-CNN.

use std::fmt;

/// Samples per window: 20 ms before the collision onset + 267 ms after, at 1 500 Hz.
pub const WINDOW_SAMPLES: usize = 400;
/// IMU axes per sample, in the order of [`AXIS_NAMES`].
pub const AXES: usize = 6;
/// Axis order of every window: accelerometer x, y, z then gyroscope x, y, z.
pub const AXIS_NAMES: [&str; AXES] = ["ax", "ay", "az", "gx", "gy", "gz"];
/// Number of radial regions on the port face.
pub const REGIONS: usize = 8;
/// Regions per half (and classes per leaf).
pub const REGIONS_PER_HALF: usize = 4;

/// Shape of a feature map: channels × height (time) × width (axis).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MapShape {
    pub channels: usize,
    pub height: usize,
    pub width: usize,
}

impl MapShape {
    pub fn len(&self) -> usize {
        self.channels * self.height * self.width
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The shape of the activation after a layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    Map(MapShape),
    Vector(usize),
}

impl Shape {
    pub fn len(&self) -> usize {
        match self {
            Shape::Map(m) => m.len(),
            Shape::Vector(n) => *n,
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Shape::Map(m) => write!(f, "{}×{}×{}", m.height, m.width, m.channels),
            Shape::Vector(n) => write!(f, "{n}"),
        }
    }
}

/// What a dense layer applies to its output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    Identity,
    Relu,
    Sigmoid,
    Softmax,
}

impl fmt::Display for Activation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Activation::Identity => "identity",
            Activation::Relu => "relu",
            Activation::Sigmoid => "sigmoid",
            Activation::Softmax => "softmax",
        })
    }
}

/// The cell of a [`Layer::Recurrent`], with PyTorch's gate order and equations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RecurrentCell {
    /// Gates i, f, g, o: `c' = f·c + i·g`, `h' = o·tanh(c')`.
    Lstm,
    /// Gates r, z, n: `n = tanh(W_in x + b_in + r·(W_hn h + b_hn))`, `h' = (1 − z)·n + z·h`.
    Gru,
}

impl RecurrentCell {
    /// Gate rows per hidden unit in the stacked weight matrices.
    pub fn gates(&self) -> usize {
        match self {
            RecurrentCell::Lstm => 4,
            RecurrentCell::Gru => 3,
        }
    }
}

impl fmt::Display for RecurrentCell {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RecurrentCell::Lstm => "LSTM",
            RecurrentCell::Gru => "GRU",
        })
    }
}

/// One layer of a stage. Named layers own tensors `{stage}.{name}.*` in the weights file.
#[derive(Clone, Debug, PartialEq)]
pub enum Layer {
    /// Square kernel, stride 1, symmetric zero padding, with bias.
    Conv2d {
        name: String,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        padding: usize,
    },
    /// Batch normalization in eval mode, per channel; eps comes from the weights metadata.
    BatchNorm {
        name: String,
        channels: usize,
    },
    Relu,
    /// Max pooling with TensorFlow 'same' padding: output `ceil(n / stride)`,
    /// padding split with the larger half at the end, padded cells never win.
    MaxPool {
        size: usize,
        stride: usize,
    },
    /// Identity at inference; kept so the description matches the trained network.
    Dropout {
        rate: f32,
    },
    /// Channel-major flatten: feature = c·H·W + h·W + w (PyTorch order).
    Flatten,
    Dense {
        name: String,
        in_features: usize,
        out_features: usize,
        activation: Activation,
    },
    /// One recurrent layer over the window's time steps (a map with one
    /// channel: `height` steps of `width` features), zero initial state. Its
    /// output is the last hidden state; bidirectional layers concatenate the
    /// forward direction's last state (after step T−1) with the backward
    /// direction's (after step 0), as Keras' `Bidirectional(LSTM(n))` does.
    Recurrent {
        name: String,
        cell: RecurrentCell,
        input_size: usize,
        hidden: usize,
        bidirectional: bool,
    },
}

/// A recurrent layer's directions, forward first: `false` is forward,
/// `true` reverse.
pub fn recurrent_directions(bidirectional: bool) -> &'static [bool] {
    if bidirectional {
        &[false, true]
    } else {
        &[false]
    }
}

/// One direction's four tensor names, relative to the layer, in PyTorch's
/// order and spelling: `weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`,
/// `bias_hh_l0`, each with `_reverse` for the reverse direction.
pub fn recurrent_tensor_names(reverse: bool) -> [String; 4] {
    let d = if reverse { "_reverse" } else { "" };
    ["weight_ih", "weight_hh", "bias_ih", "bias_hh"].map(|t| format!("{t}_l0{d}"))
}

/// A tensor a layer expects in the weights file, relative to its stage prefix.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
}

impl Layer {
    pub fn conv(name: &str, in_channels: usize, out_channels: usize) -> Self {
        Layer::Conv2d {
            name: name.into(),
            in_channels,
            out_channels,
            kernel: 3,
            padding: 1,
        }
    }
    pub fn batch_norm(name: &str, channels: usize) -> Self {
        Layer::BatchNorm {
            name: name.into(),
            channels,
        }
    }
    pub fn dense(
        name: &str,
        in_features: usize,
        out_features: usize,
        activation: Activation,
    ) -> Self {
        Layer::Dense {
            name: name.into(),
            in_features,
            out_features,
            activation,
        }
    }
    /// TensorFlow-'same' 2×2/2 max pool.
    pub fn pool() -> Self {
        Layer::MaxPool { size: 2, stride: 2 }
    }

    /// Short human-readable kind, for summaries.
    pub fn kind(&self) -> String {
        match self {
            Layer::Conv2d {
                name,
                kernel,
                out_channels,
                ..
            } => {
                format!("{name}: conv {kernel}×{kernel}, {out_channels} ch")
            }
            Layer::BatchNorm { name, .. } => format!("{name}: batch norm"),
            Layer::Relu => "relu".into(),
            Layer::MaxPool { size, stride } => format!("max pool {size}×{size}/{stride} same"),
            Layer::Dropout { rate } => format!("dropout {rate} (identity)"),
            Layer::Flatten => "flatten (chw)".into(),
            Layer::Dense {
                name,
                in_features,
                out_features,
                activation,
            } => format!("{name}: dense {in_features}→{out_features} {activation}"),
            Layer::Recurrent {
                name,
                cell,
                hidden,
                bidirectional,
                ..
            } => format!(
                "{name}: {}{cell} {hidden} units, last state",
                if *bidirectional { "bidirectional " } else { "" }
            ),
        }
    }

    /// The tensors this layer owns, with their PyTorch shapes.
    pub fn tensors(&self) -> Vec<TensorSpec> {
        let spec = |layer: &str, tensor: &str, shape: Vec<usize>| TensorSpec {
            name: format!("{layer}.{tensor}"),
            shape,
        };
        match self {
            Layer::Conv2d {
                name,
                in_channels,
                out_channels,
                kernel,
                ..
            } => vec![
                spec(
                    name,
                    "weight",
                    vec![*out_channels, *in_channels, *kernel, *kernel],
                ),
                spec(name, "bias", vec![*out_channels]),
            ],
            Layer::BatchNorm { name, channels } => {
                ["weight", "bias", "running_mean", "running_var"]
                    .iter()
                    .map(|t| spec(name, t, vec![*channels]))
                    .collect()
            }
            Layer::Dense {
                name,
                in_features,
                out_features,
                ..
            } => vec![
                spec(name, "weight", vec![*out_features, *in_features]),
                spec(name, "bias", vec![*out_features]),
            ],
            Layer::Recurrent {
                name,
                cell,
                input_size,
                hidden,
                bidirectional,
            } => {
                let rows = cell.gates() * hidden;
                let shapes = [
                    vec![rows, *input_size],
                    vec![rows, *hidden],
                    vec![rows],
                    vec![rows],
                ];
                recurrent_directions(*bidirectional)
                    .iter()
                    .flat_map(|&reverse| recurrent_tensor_names(reverse).into_iter())
                    .zip(shapes.iter().cycle())
                    .map(|(tensor, shape)| spec(name, &tensor, shape.clone()))
                    .collect()
            }
            _ => Vec::new(),
        }
    }

    /// Trainable parameters plus batch-norm statistics, counted as the paper does.
    pub fn parameter_count(&self) -> usize {
        self.tensors()
            .iter()
            .map(|t| t.shape.iter().product::<usize>())
            .sum()
    }

    /// Output shape for a given input shape, or why the layer cannot take it.
    pub fn output_shape(&self, input: Shape) -> Result<Shape, String> {
        match (self, input) {
            (
                Layer::Conv2d {
                    in_channels,
                    out_channels,
                    kernel,
                    padding,
                    ..
                },
                Shape::Map(m),
            ) => {
                if m.channels != *in_channels {
                    return Err(format!(
                        "expects {in_channels} input channels, got {}",
                        m.channels
                    ));
                }
                let out = |n: usize| {
                    (n + 2 * padding + 1)
                        .checked_sub(*kernel)
                        .filter(|v| *v > 0)
                };
                match (out(m.height), out(m.width)) {
                    (Some(height), Some(width)) => Ok(Shape::Map(MapShape {
                        channels: *out_channels,
                        height,
                        width,
                    })),
                    _ => Err(format!(
                        "kernel {kernel} larger than padded input {}×{}",
                        m.height, m.width
                    )),
                }
            }
            (Layer::BatchNorm { channels, .. }, Shape::Map(m)) => {
                if m.channels == *channels {
                    Ok(input)
                } else {
                    Err(format!("expects {channels} channels, got {}", m.channels))
                }
            }
            (Layer::Relu | Layer::Dropout { .. }, s) => Ok(s),
            (Layer::MaxPool { stride, .. }, Shape::Map(m)) => Ok(Shape::Map(MapShape {
                channels: m.channels,
                height: m.height.div_ceil(*stride),
                width: m.width.div_ceil(*stride),
            })),
            (Layer::Flatten, s) => Ok(Shape::Vector(s.len())),
            (
                Layer::Dense {
                    in_features,
                    out_features,
                    ..
                },
                Shape::Vector(n),
            ) => {
                if n == *in_features {
                    Ok(Shape::Vector(*out_features))
                } else {
                    Err(format!("expects {in_features} input features, got {n}"))
                }
            }
            (
                Layer::Recurrent {
                    input_size,
                    hidden,
                    bidirectional,
                    ..
                },
                Shape::Map(m),
            ) => {
                if m.channels == 1 && m.width == *input_size && m.height > 0 {
                    Ok(Shape::Vector(hidden * (1 + *bidirectional as usize)))
                } else {
                    Err(format!(
                        "expects a sequence map of 1 channel × steps × {input_size} features, got {}×{}×{}",
                        m.channels, m.height, m.width
                    ))
                }
            }
            (layer, s) => Err(format!(
                "{} cannot take an input of shape {s}",
                layer.kind()
            )),
        }
    }
}

/// The padding before and after for TensorFlow-'same' pooling along one axis.
pub fn same_pool_padding(len: usize, size: usize, stride: usize) -> (usize, usize) {
    let out = len.div_ceil(stride);
    let total = ((out - 1) * stride + size).saturating_sub(len);
    (total / 2, total - total / 2)
}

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
    pub input: MapShape,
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

    pub fn parameter_count(&self) -> usize {
        self.layers.iter().map(Layer::parameter_count).sum()
    }

    /// The head, read off the last layer; `None` if the stage does not end in a
    /// sigmoid-1 or softmax dense layer.
    pub fn head(&self) -> Option<Head> {
        match self.layers.last()? {
            Layer::Dense {
                out_features: 1,
                activation: Activation::Sigmoid,
                ..
            } => Some(Head::Binary),
            Layer::Dense {
                out_features,
                activation: Activation::Softmax,
                ..
            } => Some(Head::Classes(*out_features)),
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
        self.layers
            .iter()
            .any(|l| matches!(l, Layer::BatchNorm { .. }))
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
    BiLstm,
    Gru,
    BiGru,
}

impl Architecture {
    pub const ALL: [Architecture; 7] = [
        Architecture::RlCnn,
        Architecture::Dcnn,
        Architecture::BnDcnn,
        Architecture::Lstm,
        Architecture::BiLstm,
        Architecture::Gru,
        Architecture::BiGru,
    ];

    /// Whether a root routes to leaves (RL-CNN) or one stage gives the 8 regions.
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
/// use rlcnn::model::{Architecture, Model};
/// let model = Model::new(Architecture::RlCnn);
/// assert_eq!(model.leaves.len(), 2);
/// assert_eq!(model.root.parameter_count(), 13_277_633);
/// ```
#[derive(Clone, Debug, PartialEq)]
pub struct Model {
    pub architecture: Architecture,
    pub root: Stage,
    /// Empty for single-stage models; otherwise `[upper, lower]`: the upper leaf
    /// (R1–R4) runs when the root's P(upper) ≥ 0.5.
    pub leaves: Vec<Stage>,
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
    pub fn new(architecture: Architecture) -> Self {
        match architecture {
            Architecture::RlCnn => {
                let mut root = feature_extractor(true);
                root.extend([
                    Layer::dense("fc1", FLAT_FEATURES, 1024, Activation::Relu),
                    Layer::dense("fc2", 1024, 128, Activation::Relu),
                    Layer::dense("fc3", 128, 1, Activation::Sigmoid),
                ]);
                let leaf = |name: &str| {
                    let mut layers = feature_extractor(true);
                    layers.extend([
                        Layer::dense("fc1", FLAT_FEATURES, 1024, Activation::Relu),
                        Layer::dense("fc2", 1024, REGIONS_PER_HALF, Activation::Softmax),
                    ]);
                    Stage {
                        name: name.into(),
                        input: WINDOW_SHAPE,
                        layers,
                    }
                };
                Model {
                    architecture,
                    root: Stage {
                        name: "root".into(),
                        input: WINDOW_SHAPE,
                        layers: root,
                    },
                    leaves: vec![leaf("upper"), leaf("lower")],
                }
            }
            Architecture::Dcnn | Architecture::BnDcnn => {
                let mut layers = feature_extractor(architecture == Architecture::BnDcnn);
                layers.extend([
                    Layer::dense("fc1", FLAT_FEATURES, 1024, Activation::Relu),
                    Layer::dense("fc2", 1024, REGIONS, Activation::Softmax),
                ]);
                Model {
                    architecture,
                    root: Stage {
                        name: "root".into(),
                        input: WINDOW_SHAPE,
                        layers,
                    },
                    leaves: Vec::new(),
                }
            }
            Architecture::Lstm | Architecture::BiLstm | Architecture::Gru | Architecture::BiGru => {
                let (cell, bidirectional) = architecture.recurrent().expect("recurrent");
                let features = RECURRENT_HIDDEN * (1 + bidirectional as usize);
                Model {
                    architecture,
                    root: Stage {
                        name: "root".into(),
                        input: WINDOW_SHAPE,
                        layers: vec![
                            Layer::Recurrent {
                                name: "rnn".into(),
                                cell,
                                input_size: AXES,
                                hidden: RECURRENT_HIDDEN,
                                bidirectional,
                            },
                            Layer::dense("fc", features, REGIONS, Activation::Softmax),
                        ],
                    },
                    leaves: Vec::new(),
                }
            }
        }
    }

    /// All stages, root first.
    pub fn stages(&self) -> impl Iterator<Item = &Stage> {
        std::iter::once(&self.root).chain(self.leaves.iter())
    }

    pub fn parameter_count(&self) -> usize {
        self.stages().map(Stage::parameter_count).sum()
    }

    /// Every recurrent layer: its tensor-name prefix (`root.rnn`), hidden
    /// size and whether it is bidirectional.
    pub fn recurrent_layers(&self) -> Vec<(String, usize, bool)> {
        self.stages()
            .flat_map(|s| {
                s.layers.iter().filter_map(move |l| match l {
                    Layer::Recurrent {
                        name,
                        hidden,
                        bidirectional,
                        ..
                    } => Some((format!("{}.{name}", s.name), *hidden, *bidirectional)),
                    _ => None,
                })
            })
            .collect()
    }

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
        match (self.leaves.len(), self.root.head()) {
            (0, Some(Head::Classes(REGIONS))) => Ok(()),
            (2, Some(Head::Binary)) => {
                for leaf in &self.leaves {
                    if leaf.head() != Some(Head::Classes(REGIONS_PER_HALF)) {
                        return Err(format!(
                            "leaf {} must end in a {REGIONS_PER_HALF}-way softmax",
                            leaf.name
                        ));
                    }
                }
                Ok(())
            }
            (n, head) => Err(format!(
                "a root with head {head:?} and {n} leaves does not localize {REGIONS} regions"
            )),
        }
    }
}

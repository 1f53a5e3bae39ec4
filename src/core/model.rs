//! The RL-CNN architecture as data.
//!
//! A [`Stage`] is a list of [`Layer`]s applied to one input window; a [`Model`]
//! is a root stage plus one leaf stage per root outcome. Backends interpret this
//! description instead of hard-wiring the network, so the paper's single-stage
//! baselines (DCNN, BN-DCNN) run through the same code as RL-CNN.

use std::fmt;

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

/// A square-kernel convolution, stride 1, symmetric zero padding, with bias.
#[derive(Clone, Debug, PartialEq)]
pub struct Conv2d {
    pub name: String,
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub padding: usize,
}

impl Conv2d {
    /// The output shape for an input map, or why it cannot take it.
    pub fn output_shape(&self, m: MapShape) -> Result<MapShape, String> {
        if m.channels != self.in_channels {
            return Err(format!(
                "expects {} input channels, got {}",
                self.in_channels, m.channels
            ));
        }
        let out = |n: usize| {
            (n + 2 * self.padding + 1)
                .checked_sub(self.kernel)
                .filter(|v| *v > 0)
        };
        match (out(m.height), out(m.width)) {
            (Some(height), Some(width)) => Ok(MapShape {
                channels: self.out_channels,
                height,
                width,
            }),
            _ => Err(format!(
                "kernel {} larger than padded input {}×{}",
                self.kernel, m.height, m.width
            )),
        }
    }

    /// Multiply-adds × 2 for one window whose output map is `out`.
    pub fn flops(&self, out: MapShape) -> u64 {
        2 * (self.in_channels * self.kernel * self.kernel * out.len()) as u64
    }
}

/// Batch normalization in eval mode, per channel; eps comes from the weights metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchNorm {
    pub name: String,
    pub channels: usize,
}

/// The four tensors of a batch-norm layer, in PyTorch's names.
pub const BATCH_NORM_TENSORS: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// Max pooling with TensorFlow 'same' padding: output `ceil(n / stride)`,
/// padding split with the larger half at the end, padded cells never win.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MaxPool {
    pub size: usize,
    pub stride: usize,
}

impl MaxPool {
    pub fn output_shape(&self, m: MapShape) -> MapShape {
        MapShape {
            channels: m.channels,
            height: m.height.div_ceil(self.stride),
            width: m.width.div_ceil(self.stride),
        }
    }

    /// The padding before the first row and column, for an input map.
    pub fn padding_before(&self, m: MapShape) -> (usize, usize) {
        (
            same_pool_padding(m.height, self.size, self.stride).0,
            same_pool_padding(m.width, self.size, self.stride).0,
        )
    }
}

/// A fully connected layer, `[out_features][in_features]` weights, with its activation.
#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub name: String,
    pub in_features: usize,
    pub out_features: usize,
    pub activation: Activation,
}

impl Dense {
    pub fn flops(&self) -> u64 {
        2 * (self.in_features * self.out_features) as u64
    }
}

/// One recurrent layer over the window's time steps (a map with one
/// channel: `height` steps of `width` features), zero initial state. Its
/// output is the last hidden state; bidirectional layers concatenate the
/// forward direction's last state (after step T−1) with the backward
/// direction's (after step 0), as Keras' `Bidirectional(LSTM(n))` does.
#[derive(Clone, Debug, PartialEq)]
pub struct Recurrent {
    pub name: String,
    pub cell: RecurrentCell,
    pub input_size: usize,
    pub hidden: usize,
    pub bidirectional: bool,
}

impl Recurrent {
    /// Forward first: `false` is forward, `true` reverse.
    pub fn directions(&self) -> &'static [bool] {
        recurrent_directions(self.bidirectional)
    }

    /// Gate rows of the stacked weight matrices.
    pub fn gate_rows(&self) -> usize {
        self.cell.gates() * self.hidden
    }

    /// Output features: the last hidden state of every direction.
    pub fn output_features(&self) -> usize {
        self.hidden * self.directions().len()
    }
}

/// One layer of a stage. Named layers own tensors `{stage}.{name}.*` in the weights file.
#[derive(Clone, Debug, PartialEq)]
pub enum Layer {
    Conv2d(Conv2d),
    BatchNorm(BatchNorm),
    Relu,
    MaxPool(MaxPool),
    /// Identity at inference; kept so the description matches the trained network.
    Dropout {
        rate: f32,
    },
    /// Channel-major flatten: feature = c·H·W + h·W + w (PyTorch order).
    Flatten,
    Dense(Dense),
    Recurrent(Recurrent),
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
        Layer::Conv2d(Conv2d {
            name: name.into(),
            in_channels,
            out_channels,
            kernel: 3,
            padding: 1,
        })
    }
    pub fn batch_norm(name: &str, channels: usize) -> Self {
        Layer::BatchNorm(BatchNorm {
            name: name.into(),
            channels,
        })
    }
    pub fn dense(
        name: &str,
        in_features: usize,
        out_features: usize,
        activation: Activation,
    ) -> Self {
        Layer::Dense(Dense {
            name: name.into(),
            in_features,
            out_features,
            activation,
        })
    }
    /// TensorFlow-'same' 2×2/2 max pool.
    pub fn pool() -> Self {
        Layer::MaxPool(MaxPool { size: 2, stride: 2 })
    }

    /// The layer's name in the weights file, for layers that own tensors.
    pub fn name(&self) -> Option<&str> {
        match self {
            Layer::Conv2d(c) => Some(&c.name),
            Layer::BatchNorm(b) => Some(&b.name),
            Layer::Dense(d) => Some(&d.name),
            Layer::Recurrent(r) => Some(&r.name),
            _ => None,
        }
    }

    /// Short human-readable kind, for summaries.
    pub fn kind(&self) -> String {
        match self {
            Layer::Conv2d(c) => {
                format!(
                    "{}: conv {k}×{k}, {} ch",
                    c.name,
                    c.out_channels,
                    k = c.kernel
                )
            }
            Layer::BatchNorm(b) => format!("{}: batch norm", b.name),
            Layer::Relu => "relu".into(),
            Layer::MaxPool(p) => format!("max pool {s}×{s}/{} same", p.stride, s = p.size),
            Layer::Dropout { rate } => format!("dropout {rate} (identity)"),
            Layer::Flatten => "flatten (chw)".into(),
            Layer::Dense(d) => format!(
                "{}: dense {}→{} {}",
                d.name, d.in_features, d.out_features, d.activation
            ),
            Layer::Recurrent(r) => format!(
                "{}: {}{} {} units, last state",
                r.name,
                if r.bidirectional {
                    "bidirectional "
                } else {
                    ""
                },
                r.cell,
                r.hidden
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
            Layer::Conv2d(c) => vec![
                spec(
                    &c.name,
                    "weight",
                    vec![c.out_channels, c.in_channels, c.kernel, c.kernel],
                ),
                spec(&c.name, "bias", vec![c.out_channels]),
            ],
            Layer::BatchNorm(b) => BATCH_NORM_TENSORS
                .iter()
                .map(|t| spec(&b.name, t, vec![b.channels]))
                .collect(),
            Layer::Dense(d) => vec![
                spec(&d.name, "weight", vec![d.out_features, d.in_features]),
                spec(&d.name, "bias", vec![d.out_features]),
            ],
            Layer::Recurrent(r) => {
                let rows = r.gate_rows();
                let shapes = [
                    vec![rows, r.input_size],
                    vec![rows, r.hidden],
                    vec![rows],
                    vec![rows],
                ];
                r.directions()
                    .iter()
                    .flat_map(|&reverse| recurrent_tensor_names(reverse).into_iter())
                    .zip(shapes.iter().cycle())
                    .map(|(tensor, shape)| spec(&r.name, &tensor, shape.clone()))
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
            (Layer::Conv2d(c), Shape::Map(m)) => c.output_shape(m).map(Shape::Map),
            (Layer::BatchNorm(b), Shape::Map(m)) => {
                if m.channels == b.channels {
                    Ok(input)
                } else {
                    Err(format!(
                        "expects {} channels, got {}",
                        b.channels, m.channels
                    ))
                }
            }
            (Layer::Relu | Layer::Dropout { .. }, s) => Ok(s),
            (Layer::MaxPool(p), Shape::Map(m)) => Ok(Shape::Map(p.output_shape(m))),
            (Layer::Flatten, s) => Ok(Shape::Vector(s.len())),
            (Layer::Dense(d), Shape::Vector(n)) => {
                if n == d.in_features {
                    Ok(Shape::Vector(d.out_features))
                } else {
                    Err(format!("expects {} input features, got {n}", d.in_features))
                }
            }
            (Layer::Recurrent(r), Shape::Map(m)) => {
                if m.channels == 1 && m.width == r.input_size && m.height > 0 {
                    Ok(Shape::Vector(r.output_features()))
                } else {
                    Err(format!(
                        "expects a sequence map of 1 channel × steps × {} features, got {}×{}×{}",
                        r.input_size, m.channels, m.height, m.width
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
/// use rlcnn::core::model::{Architecture, Model};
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
                            Layer::Recurrent(Recurrent {
                                name: "rnn".into(),
                                cell,
                                input_size: AXES,
                                hidden: RECURRENT_HIDDEN,
                                bidirectional,
                            }),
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
                    Layer::Recurrent(r) => {
                        Some((format!("{}.{}", s.name, r.name), r.hidden, r.bidirectional))
                    }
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

//! The layer kinds a stage is made of, each a small struct with its
//! tensors, output shape and cost, and the shapes they map between.

use std::fmt;

/// Shape of a feature map: channels × height (time) × width (axis).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MapShape {
    /// Channels.
    pub channels: usize,
    /// Rows (window samples).
    pub height: usize,
    /// Columns (axes).
    pub width: usize,
}

impl MapShape {
    /// Values in the map.
    pub fn len(&self) -> usize {
        self.channels * self.height * self.width
    }
    /// Whether the map holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The shape of the activation after a layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// A feature map.
    Map(MapShape),
    /// A vector of features.
    Vector(usize),
}

impl Shape {
    /// Values held.
    pub fn len(&self) -> usize {
        match self {
            Shape::Map(m) => m.len(),
            Shape::Vector(n) => *n,
        }
    }
    /// Whether no value is held.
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
    /// No activation.
    Identity,
    /// max(0, x).
    Relu,
    /// The logistic sigmoid (RL-CNN's root head).
    Sigmoid,
    /// Softmax over the layer's outputs.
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
    /// The tensor name prefix (`conv1`).
    pub name: String,
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel size (square).
    pub kernel: usize,
    /// Zero padding on each side.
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
    /// The tensor name prefix (`bn1`).
    pub name: String,
    /// Channels normalized.
    pub channels: usize,
}

/// The four tensors of a batch-norm layer, in PyTorch's names.
pub const BATCH_NORM_TENSORS: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// Max pooling with TensorFlow 'same' padding: output `ceil(n / stride)`,
/// padding split with the larger half at the end, padded cells never win.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MaxPool {
    /// Pool size (square).
    pub size: usize,
    /// Stride.
    pub stride: usize,
}

impl MaxPool {
    /// The shape after pooling `m`.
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
    /// The tensor name prefix (`fc1`).
    pub name: String,
    /// Inputs.
    pub in_features: usize,
    /// Outputs.
    pub out_features: usize,
    /// What follows it.
    pub activation: Activation,
}

impl Dense {
    /// Multiply-adds times two, per window.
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
    /// The tensor name prefix (`lstm`).
    pub name: String,
    /// LSTM or GRU.
    pub cell: RecurrentCell,
    /// Values per time step.
    pub input_size: usize,
    /// Hidden units per direction.
    pub hidden: usize,
    /// Whether a backward direction runs too.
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
    /// A convolution.
    Conv2d(Conv2d),
    /// Batch normalization.
    BatchNorm(BatchNorm),
    /// ReLU.
    Relu,
    /// Max pooling.
    MaxPool(MaxPool),
    /// Identity at inference; kept so the description matches the trained network.
    Dropout {
        /// The fraction dropped in training.
        rate: f32,
    },
    /// Channel-major flatten: feature = c·H·W + h·W + w (PyTorch order).
    Flatten,
    /// A dense layer.
    Dense(Dense),
    /// A recurrent layer.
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
    /// The tensor's name in the weights file.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
}

impl Layer {
    /// A convolution's weight tensor.
    pub fn conv(name: &str, in_channels: usize, out_channels: usize) -> Self {
        Layer::Conv2d(Conv2d {
            name: name.into(),
            in_channels,
            out_channels,
            kernel: 3,
            padding: 1,
        })
    }
    /// A batch norm's weight tensor.
    pub fn batch_norm(name: &str, channels: usize) -> Self {
        Layer::BatchNorm(BatchNorm {
            name: name.into(),
            channels,
        })
    }
    /// A dense layer's weight tensor.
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

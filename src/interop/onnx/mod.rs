//! ONNX out ([`export_onnx`]: each stage as an opset-17 graph) and in
//! ([`read_onnx`]: initializers mapped to rlcnn's tensors by the graph's
//! structure). `proto.rs` declares the protobuf messages both use.

mod export;
pub mod proto;
mod read;
mod tensor;

pub use export::{export_onnx, output_names, stage_model, ExportOptions};
pub use read::read_onnx;

/// The opset the graphs are written for: 17 has every op used (LSTM/GRU,
/// BatchNormalization, MaxPool with explicit pads, Softmax over the last
/// axis, ReduceMin/ReduceMax with `axes` as an attribute).
pub const OPSET: i64 = 17;
/// The graphs' input: windows `[batch, 400, 6]`, f32.
pub const INPUT_NAME: &str = "window";
/// The graphs' first output: the head's logits (before sigmoid or softmax).
pub const LOGITS_NAME: &str = "logits";
/// The graphs' second output: P(upper) (the first group) for a two-group
/// root, class probabilities otherwise (see `meta_keys::OUTPUTS`).
pub const PROBABILITIES_NAME: &str = "probabilities";

/// Metadata keys that exist only in the ONNX files (besides the weights file's).
pub mod meta_keys {
    /// The stage the graph is (`root`, `upper`, `lower`, `leaf1`, …).
    pub const STAGE: &str = "rlcnn_stage";
    /// `true` when the graph normalizes its input itself.
    pub const NORMALIZATION_IN_GRAPH: &str = "rlcnn_normalization_in_graph";
    /// What each output is, comma-separated, by the layout's names (the
    /// groups for a root, the group's regions for a leaf); written only for
    /// a layout other than the paper's.
    pub const OUTPUTS: &str = "rlcnn_outputs";
}

/// Gate orders of the recurrent cells in each framework, and the
/// reordering between them.
pub mod gates {
    use crate::core::model::RecurrentCell;

    /// For each ONNX gate block, the PyTorch block it is: ONNX stacks an
    /// LSTM's gates as i, o, f, c and PyTorch as i, f, g(=c), o; a GRU's as
    /// z, r, h against PyTorch's r, z, n.
    pub fn pytorch_to_onnx(cell: RecurrentCell) -> &'static [usize] {
        match cell {
            RecurrentCell::Lstm => &[0, 3, 1, 2],
            RecurrentCell::Gru => &[1, 0, 2],
        }
    }

    /// For each PyTorch gate block, the ONNX block it is (the inverse).
    pub fn onnx_to_pytorch(cell: RecurrentCell) -> &'static [usize] {
        match cell {
            RecurrentCell::Lstm => &[0, 2, 3, 1],
            RecurrentCell::Gru => &[1, 0, 2],
        }
    }

    /// For each PyTorch gate block, the Keras block it is: Keras stacks an
    /// LSTM's gates as i, f, c, o (PyTorch's order) and a GRU's as z, r, h.
    pub fn keras_to_pytorch(cell: RecurrentCell) -> &'static [usize] {
        match cell {
            RecurrentCell::Lstm => &[0, 1, 2, 3],
            RecurrentCell::Gru => &[1, 0, 2],
        }
    }

    /// Blocks of `block_len` values reordered: block `k` of the result is
    /// block `order[k]` of `data`.
    pub fn reorder(data: &[f32], block_len: usize, order: &[usize]) -> Vec<f32> {
        order
            .iter()
            .flat_map(|&k| &data[k * block_len..(k + 1) * block_len])
            .copied()
            .collect()
    }
}

//! Helpers of the import bad-input tests: safetensors files as PyTorch
//! writes them, the command line, bounded messages.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::Path;

use rlcnn::core::weights::{ModelWeights, Normalization, Tensor};
use rlcnn::interop::ImportOptions;
use safetensors::tensor::{Dtype, TensorView};

use crate::common::cli::{rlcnn, s};

/// Writes `tensors` as `save_file` does, each in `dtype` (F32, F64, BF16, I32).
pub fn write_as(path: &Path, tensors: &BTreeMap<String, Tensor>, dtype: Dtype) {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t)| {
            let b: Vec<u8> = match dtype {
                Dtype::F32 => bytemuck::cast_slice(&t.data).to_vec(),
                Dtype::F64 => t
                    .data
                    .iter()
                    .flat_map(|v| (*v as f64).to_le_bytes())
                    .collect(),
                Dtype::BF16 => t
                    .data
                    .iter()
                    .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
                    .collect(),
                Dtype::I32 => t
                    .data
                    .iter()
                    .flat_map(|v| (*v as i32).to_le_bytes())
                    .collect(),
                other => panic!("{other:?}"),
            };
            (n.clone(), t.shape.clone(), b)
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| (n.clone(), TensorView::new(dtype, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

pub fn write(path: &Path, tensors: &BTreeMap<String, Tensor>) {
    write_as(path, tensors, Dtype::F32)
}

pub fn none() -> ImportOptions {
    ImportOptions {
        normalization: Some(Normalization::None),
        ..Default::default()
    }
}

/// `w`'s tensors with each `stage.layer` renamed by `rename(stage, layer)`.
pub fn renamed(
    w: &ModelWeights,
    rename: impl Fn(&str, &str) -> String,
) -> BTreeMap<String, Tensor> {
    w.tensors()
        .map(|(n, t)| {
            let mut parts = n.splitn(3, '.');
            let (stage, layer, leaf) = (
                parts.next().unwrap(),
                parts.next().unwrap(),
                parts.next().unwrap(),
            );
            (format!("{}.{leaf}", rename(stage, layer)), t.clone())
        })
        .collect()
}

pub fn same_tensors(a: &ModelWeights, b: &ModelWeights) -> bool {
    a.tensors().eq(b.tensors())
}

/// The file's layers under the names a user's own module gives them: the
/// paper's order conv → bn → relu → pool, `bn_pre` after the first conv.
pub fn users_names(conv: [&str; 2], bn: [&str; 2]) -> impl Fn(&str, &str) -> String {
    let (conv, bn) = (conv.map(String::from), bn.map(String::from));
    move |stage, layer| {
        let module = match layer {
            "conv1" => conv[0].clone(),
            "conv2" => conv[1].clone(),
            "bn1" => bn[0].clone(),
            "bn2" => bn[1].clone(),
            "fc1" => "dense_in".into(),
            "fc2" => "dense_mid".into(),
            "fc3" => "dense_out".into(),
            other => panic!("{other}"),
        };
        format!("{stage}.{module}")
    }
}

pub fn import_cli(model: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "import",
        s(model),
        "--out",
        s(out),
        "--normalization",
        "none",
    ];
    args.extend_from_slice(extra);
    rlcnn(&args)
}

/// A message short enough to read: a few lines, whatever the input.
pub fn assert_bounded(text: &str) {
    assert!(
        text.lines().count() <= 16 && text.len() <= 4000,
        "{} lines, {} bytes:\n{text}",
        text.lines().count(),
        text.len()
    );
}

/// Writes `tensors` (F32) with the string metadata `meta`.
pub fn write_with(path: &Path, tensors: &BTreeMap<String, Tensor>, meta: &[(&str, &str)]) {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t)| {
            (
                n.clone(),
                t.shape.clone(),
                bytemuck::cast_slice(&t.data).to_vec(),
            )
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                TensorView::new(Dtype::F32, s.clone(), b).unwrap(),
            )
        })
        .collect();
    let meta = meta
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    safetensors::serialize_to_file(views, Some(meta), path).unwrap();
}

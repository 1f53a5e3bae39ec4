//! Model weights: one safetensors file with PyTorch `state_dict` names and
//! layouts, plus string metadata (see [`Metadata`]); seeded initialization
//! (`init.rs`). Depends on [`crate::core::model`] and [`crate::core::files`].

mod init;
mod metadata;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use half::f16;
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;

pub use init::InitOptions;
pub use metadata::{keys, region_class_names, FlattenOrder, Metadata, Normalization, Provenance};

use crate::core::model::{Architecture, Dense, Layer, MapShape, Model, Shape, Stage};
use crate::error::{Error, Result};

/// The element type tensors are stored with in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StorageDtype {
    /// Stored as f32.
    F32,
    /// Stored as f16 (widened to f32 on load).
    F16,
}

impl StorageDtype {
    /// `f32` or `f16`.
    pub fn as_str(&self) -> &'static str {
        match self {
            StorageDtype::F32 => "f32",
            StorageDtype::F16 => "f16",
        }
    }
}

/// A dense f32 tensor in PyTorch layout (row-major over `shape`).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values, row-major.
    pub data: Vec<f32>,
}

/// Tensors whose presence in a PyTorch `state_dict` is expected but which
/// inference does not use.
fn is_ignored_tensor(name: &str) -> bool {
    name.ends_with(".num_batches_tracked")
}

/// A loaded, validated model: description, metadata and every tensor in f32.
///
/// Tensors are held in channel-major flatten order (PyTorch's) whatever the
/// file said; a Keras-ordered `fc1` is permuted once at load time.
#[derive(Clone, Debug)]
pub struct ModelWeights {
    /// The model the tensors fill.
    pub model: Model,
    /// The file's metadata.
    pub metadata: Metadata,
    /// How the tensors were stored in the file they came from.
    pub stored_as: StorageDtype,
    tensors: BTreeMap<String, Tensor>,
}

impl ModelWeights {
    /// Reads and validates a weights file. Only a regular file is read, and
    /// only after its header has been checked to promise exactly the file's
    /// size: a device such as `/dev/zero`, a huge file that is not
    /// safetensors, or a truncated one is refused before its bulk is read.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let corrupt = |reason: String| Error::CorruptWeights {
            path: path.to_path_buf(),
            reason,
        };
        let file_len = crate::core::files::require_regular_file(path).map_err(|e| match e {
            Error::InvalidInput { reason, .. } => corrupt(reason),
            other => other,
        })?;
        let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let header_len = read_header_len(&mut file, file_len).map_err(corrupt)?;
        let mut header = vec![0u8; header_len as usize];
        file.read_exact(&mut header)
            .map_err(|e| Error::io(path, e))?;
        let data_len = promised_data_len(&header).map_err(corrupt)?;
        let expected = 8 + header_len + data_len;
        if expected != file_len {
            return Err(corrupt(format!(
                "the header promises {expected} bytes ({header_len} of header, {data_len} of tensor data) but the file has {file_len}{}",
                if expected > file_len { " (truncated?)" } else { "" }
            )));
        }
        let mut bytes = Vec::with_capacity(file_len as usize);
        bytes.extend_from_slice(&header_len.to_le_bytes());
        bytes.extend_from_slice(&header);
        file.read_to_end(&mut bytes)
            .map_err(|e| Error::io(path, e))?;
        if bytes.len() as u64 != file_len {
            return Err(corrupt(format!(
                "the file changed while being read ({} bytes, {file_len} expected)",
                bytes.len()
            )));
        }
        Self::from_bytes(&bytes, path)
    }

    /// Parses and validates weights already in memory; `origin` names them in errors.
    pub fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self> {
        let corrupt = |reason: String| Error::CorruptWeights {
            path: origin.to_path_buf(),
            reason,
        };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
        let raw_meta: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();

        if let Some(missing) = foreign_file(&raw_meta) {
            return Err(Error::NotImported {
                path: origin.to_path_buf(),
                missing,
                suggested_out: imported_name(origin),
            });
        }
        let mut problems = Vec::new();
        let parsed = Metadata::from_map(&raw_meta, &mut problems);
        // Without a readable architecture, check the tensors against the one
        // their names suggest, so one run still reports every problem.
        let architecture = parsed
            .as_ref()
            .map(|(m, _)| m.architecture)
            .unwrap_or_else(|| guess_architecture(&st));
        // The layout's shape decides the tree; a layout the architecture
        // cannot take (one group for rl-cnn) is reported with the rest.
        let shape = parsed
            .as_ref()
            .map_or_else(|| vec![4, 4], |(m, _)| m.layout.shape());
        let model = Model::for_shape(architecture, &shape).unwrap_or_else(|e| {
            problems.push(format!("metadata `layout`: {e}"));
            Model::new(architecture)
        });
        let tensors = read_tensors(&st, &model, &mut problems);
        let stored_as = stored_dtype(&st);

        let invalid = |problems| Error::InvalidWeights {
            path: origin.to_path_buf(),
            problems,
        };
        let (Some((metadata, flatten)), Some(mut tensors)) = (parsed, tensors) else {
            return Err(invalid(problems));
        };
        if !problems.is_empty() {
            return Err(invalid(problems));
        }
        if flatten == FlattenOrder::Hwc {
            permute_flatten_hwc_to_chw(&model, &mut tensors);
        }
        Ok(ModelWeights {
            model,
            metadata,
            stored_as,
            tensors,
        })
    }

    /// Builds weights from tensors in memory (e.g. from a trainer); validates
    /// names, shapes and values like [`ModelWeights::load`].
    pub fn from_tensors(metadata: Metadata, tensors: BTreeMap<String, Tensor>) -> Result<Self> {
        let model = Model::for_shape(metadata.architecture, &metadata.layout.shape())
            .map_err(|e| Error::InvalidArgument(format!("layout: {e}")))?;
        let mut problems = Vec::new();
        let expected: BTreeMap<String, Vec<usize>> = model
            .stages()
            .flat_map(|s| s.tensors())
            .map(|t| (t.name, t.shape))
            .collect();
        for (name, shape) in &expected {
            match tensors.get(name) {
                None => problems.push(format!(
                    "tensor `{name}` is missing (expected shape {shape:?})"
                )),
                Some(t) if &t.shape != shape || t.data.len() != shape.iter().product::<usize>() => {
                    problems.push(format!(
                        "tensor `{name}` has shape {:?}, expected {shape:?}",
                        t.shape
                    ))
                }
                _ => {}
            }
        }
        for name in tensors.keys().filter(|n| !expected.contains_key(*n)) {
            problems.push(format!(
                "tensor `{name}` is not part of a {} model",
                model.architecture
            ));
        }
        problems.extend(tensors.iter().filter_map(|(name, t)| check_values(name, t)));
        if problems.is_empty() {
            Ok(ModelWeights {
                model,
                metadata,
                stored_as: StorageDtype::F32,
                tensors,
            })
        } else {
            Err(Error::InvalidWeights {
                path: "<in memory>".into(),
                problems,
            })
        }
    }

    /// Regions per group of the model's answers: the metadata layout's
    /// [`shape`](crate::core::layout::Layout::shape) (which also groups a
    /// single-stage model's regions), or the model's own
    /// [`region_shape`](Model::region_shape) when the layout does not fit
    /// the model (weights assembled by hand).
    pub fn region_shape(&self) -> Vec<usize> {
        let layout = self.metadata.layout.shape();
        let fits = if self.model.leaves.is_empty() {
            layout.iter().sum::<usize>() == self.model.region_count()
        } else {
            layout == self.model.region_shape()
        };
        if fits {
            layout
        } else {
            self.model.region_shape()
        }
    }

    /// The tensor of that full name (e.g. `root.fc1.weight`).
    ///
    /// # Panics
    /// If the model has no such tensor: every name from the model description
    /// exists after a successful load.
    pub fn tensor(&self, name: &str) -> &Tensor {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("validated weights lack tensor {name}"))
    }

    /// Mutable access, for tests and tools that edit a model (e.g. to force routing).
    pub fn tensor_mut(&mut self, name: &str) -> Option<&mut Tensor> {
        self.tensors.get_mut(name)
    }

    /// Every tensor, by name.
    pub fn tensors(&self) -> impl Iterator<Item = (&String, &Tensor)> {
        self.tensors.iter()
    }

    /// Writes the weights to `path` in `dtype`, through a temporary file renamed
    /// at the end so a crash never leaves a half-written file under that name.
    pub fn save(&self, path: impl AsRef<Path>, dtype: StorageDtype) -> Result<()> {
        let path = path.as_ref();
        let encoded: Vec<(String, Vec<u8>, Vec<usize>)> = self
            .tensors
            .iter()
            .map(|(name, t)| {
                let bytes = match dtype {
                    StorageDtype::F32 => bytemuck::cast_slice(&t.data).to_vec(),
                    StorageDtype::F16 => t
                        .data
                        .iter()
                        .flat_map(|v| f16::from_f32(*v).to_le_bytes())
                        .collect(),
                };
                (name.clone(), bytes, t.shape.clone())
            })
            .collect();
        let st_dtype = match dtype {
            StorageDtype::F32 => Dtype::F32,
            StorageDtype::F16 => Dtype::F16,
        };
        let views: Vec<(String, TensorView)> = encoded
            .iter()
            .map(|(name, bytes, shape)| {
                let view = TensorView::new(st_dtype, shape.clone(), bytes)
                    .expect("sizes match by construction");
                (name.clone(), view)
            })
            .collect();
        let meta = self.metadata.to_map().into_iter().collect();
        let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| {
            Error::InvalidArgument(format!("{}: cannot serialize weights: {e}", path.display()))
        })?;
        crate::core::files::PendingFile::create(path)?.write_all_and_commit(&bytes)
    }
}

/// The required rlcnn keys a file lacks, when it is not marked as rlcnn's
/// own: such a file is a foreign export to convert, not a damaged rlcnn file.
fn foreign_file(meta: &BTreeMap<String, String>) -> Option<Vec<String>> {
    if meta.get(keys::FORMAT).map(String::as_str) == Some(metadata::FORMAT_NAME) {
        return None;
    }
    let missing: Vec<String> = keys::REQUIRED
        .iter()
        .filter(|k| !meta.contains_key(**k))
        .map(|k| k.to_string())
        .collect();
    (!missing.is_empty()).then_some(missing)
}

/// `model.safetensors` → `model.rlcnn.safetensors`, beside it.
fn imported_name(origin: &Path) -> std::path::PathBuf {
    let stem = origin
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into());
    origin.with_file_name(format!("{stem}.rlcnn.safetensors"))
}

/// The largest safetensors header accepted (the safetensors crate's own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// The header length a safetensors file declares in its first 8 bytes,
/// checked against the file's size.
fn read_header_len(file: &mut impl Read, file_len: u64) -> std::result::Result<u64, String> {
    if file_len < 8 {
        return Err(format!(
            "{file_len} bytes: too short for a safetensors header length"
        ));
    }
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(|e| e.to_string())?;
    let header_len = u64::from_le_bytes(len);
    if header_len > MAX_HEADER_BYTES || header_len > file_len - 8 {
        return Err(format!(
            "the header length reads {header_len} bytes, but the file has {file_len} bytes in all{}",
            if header_len > MAX_HEADER_BYTES { " (and at most 100 MB of header is accepted)" } else { "" }
        ));
    }
    Ok(header_len)
}

/// The tensor data a safetensors header promises: the largest end offset.
fn promised_data_len(header: &[u8]) -> std::result::Result<u64, String> {
    let json: serde_json::Value =
        serde_json::from_slice(header).map_err(|e| format!("the header is not JSON: {e}"))?;
    let entries = json
        .as_object()
        .ok_or("the header is not a JSON object of tensors")?;
    let mut end = 0u64;
    for (name, entry) in entries {
        if name == "__metadata__" {
            continue;
        }
        let offsets = entry
            .get("data_offsets")
            .and_then(|o| o.as_array())
            .filter(|o| o.len() == 2)
            .ok_or_else(|| format!("tensor `{name}` has no [start, end] data_offsets"))?;
        let tensor_end = offsets[1]
            .as_u64()
            .ok_or_else(|| format!("tensor `{name}`: its end offset is not a byte count"))?;
        end = end.max(tensor_end);
    }
    Ok(end)
}

/// Checks values that no shape check catches: NaN/Inf anywhere, negative
/// batch-norm variances.
fn check_values(name: &str, t: &Tensor) -> Option<String> {
    if let Some(first) = t.data.iter().position(|v| !v.is_finite()) {
        let bad = t.data.iter().filter(|v| !v.is_finite()).count();
        Some(format!(
            "tensor `{name}` holds {bad} non-finite value(s), the first at flat index {first}"
        ))
    } else if name.ends_with(".running_var") && t.data.iter().any(|v| *v < 0.0) {
        Some(format!("tensor `{name}` holds negative variances"))
    } else {
        None
    }
}

fn guess_architecture(st: &SafeTensors) -> Architecture {
    let tensors: Vec<(String, Vec<usize>)> = st
        .iter()
        .map(|(n, v)| (n.to_string(), v.shape().to_vec()))
        .collect();
    architecture_from_names(tensors.iter().map(|(n, s)| (n.as_str(), s.as_slice())))
        .unwrap_or(Architecture::Dcnn)
}

/// The architecture rlcnn's tensor names (and the recurrent weights'
/// shape) say, from `(name, shape)` pairs; `None` when they name no layer
/// rlcnn knows.
pub(crate) fn architecture_from_names<'a>(
    tensors: impl Iterator<Item = (&'a str, &'a [usize])> + Clone,
) -> Option<Architecture> {
    let any = |f: &dyn Fn(&str) -> bool| tensors.clone().any(|(n, _)| f(n));
    if any(&|n| n.starts_with("upper.") || n.starts_with("lower.")) {
        Some(Architecture::RlCnn)
    } else if let Some((_, shape)) = tensors.clone().find(|(n, _)| n.ends_with(".weight_hh_l0")) {
        // [gates · hidden, hidden]: 4 gates for an LSTM, 3 for a GRU.
        let lstm = shape.len() == 2 && shape[0] == 4 * shape[1];
        let bidirectional = any(&|n| n.ends_with("_reverse"));
        Some(match (lstm, bidirectional) {
            (true, false) => Architecture::Lstm,
            (true, true) => Architecture::BiLstm,
            (false, false) => Architecture::Gru,
            (false, true) => Architecture::BiGru,
        })
    } else if any(&|n| n.contains(".bn1.")) {
        Some(Architecture::BnDcnn)
    } else if any(&|n| n.contains(".conv1.")) {
        Some(Architecture::Dcnn)
    } else {
        None
    }
}

fn stored_dtype(st: &SafeTensors) -> StorageDtype {
    let any_f32 = st.iter().any(|(_, v)| v.dtype() == Dtype::F32);
    if any_f32 {
        StorageDtype::F32
    } else {
        StorageDtype::F16
    }
}

/// Reads every tensor the model expects, converting to f32, appending a problem
/// for each missing, misshapen, mistyped or unexpected tensor.
fn read_tensors(
    st: &SafeTensors,
    model: &Model,
    problems: &mut Vec<String>,
) -> Option<BTreeMap<String, Tensor>> {
    let start = problems.len();
    let mut tensors = BTreeMap::new();
    let expected: Vec<_> = model.stages().flat_map(|s| s.tensors()).collect();
    for spec in &expected {
        let view = match st.tensor(&spec.name) {
            Ok(v) => v,
            Err(_) => {
                problems.push(format!(
                    "tensor `{}` is missing (expected shape {:?})",
                    spec.name, spec.shape
                ));
                continue;
            }
        };
        if view.shape() != spec.shape.as_slice() {
            problems.push(format!(
                "tensor `{}` has shape {:?}, expected {:?}",
                spec.name,
                view.shape(),
                spec.shape
            ));
            continue;
        }
        let data = match view.dtype() {
            Dtype::F32 | Dtype::F16 => float_values(&view).expect("a float dtype"),
            other => {
                problems.push(format!(
                    "tensor `{}` has dtype {other:?}, expected F32 or F16",
                    spec.name
                ));
                continue;
            }
        };
        let tensor = Tensor {
            shape: spec.shape.clone(),
            data,
        };
        problems.extend(check_values(&spec.name, &tensor));
        tensors.insert(spec.name.clone(), tensor);
    }
    let mut unknown: Vec<&str> = st
        .names()
        .into_iter()
        .filter(|n| !is_ignored_tensor(n) && !expected.iter().any(|s| s.name == *n))
        .collect();
    unknown.sort_unstable();
    for name in unknown {
        problems.push(format!(
            "tensor `{name}` is not part of a {} model (unknown extra tensors are refused so a mislabelled file is caught)",
            model.architecture
        ));
    }
    (problems.len() == start).then_some(tensors)
}

/// Where a stage flattens its feature maps: the map's shape and the name of
/// the dense layer that reads the flattened features (`None` for a stage
/// without a flatten, e.g. a recurrent one).
pub fn flatten_site(stage: &Stage) -> Option<(MapShape, String)> {
    let shapes = stage.shapes().expect("model description is consistent");
    let flatten_at = stage
        .layers
        .iter()
        .position(|l| matches!(l, Layer::Flatten))?;
    let Shape::Map(map) = (if flatten_at == 0 {
        Shape::Map(stage.input)
    } else {
        shapes[flatten_at - 1]
    }) else {
        return None;
    };
    stage.layers[flatten_at + 1..].iter().find_map(|l| match l {
        Layer::Dense(Dense { name, .. }) => Some((map, name.clone())),
        _ => None,
    })
}

/// The columns of a dense weight (`[rows][map.len()]`, row-major) that reads
/// a flattened `map`, reordered from the flatten order `from` to the other
/// one: Keras' (h, w, c) to PyTorch's (c, h, w), or back.
pub fn reorder_flattened_columns(weight: &[f32], map: MapShape, from: FlattenOrder) -> Vec<f32> {
    let features = map.len();
    let (c_n, h_n, w_n) = (map.channels, map.height, map.width);
    let mut out = vec![0.0f32; weight.len()];
    for (row_in, row_out) in weight
        .chunks_exact(features)
        .zip(out.chunks_exact_mut(features))
    {
        for c in 0..c_n {
            for h in 0..h_n {
                for w in 0..w_n {
                    let chw = (c * h_n + h) * w_n + w;
                    let hwc = (h * w_n + w) * c_n + c;
                    match from {
                        FlattenOrder::Hwc => row_out[chw] = row_in[hwc],
                        FlattenOrder::Chw => row_out[hwc] = row_in[chw],
                    }
                }
            }
        }
    }
    out
}

/// A tensor's values widened to f32, for the float dtypes (F32, F16, BF16,
/// F64; little-endian, as safetensors stores them); `None` for the others.
/// Weights files take F32 and F16; importers take all four.
pub(crate) fn float_values(view: &TensorView<'_>) -> Option<Vec<f32>> {
    let data = view.data();
    Some(match view.dtype() {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::BF16 => data
            .chunks_exact(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::F64 => data
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
            .collect(),
        _ => return None,
    })
}

/// Reorders the columns of the first dense layer after each flatten from
/// Keras' (h, w, c) feature order to PyTorch's (c, h, w).
pub(crate) fn permute_flatten_hwc_to_chw(model: &Model, tensors: &mut BTreeMap<String, Tensor>) {
    for stage in model.stages() {
        let Some((map, dense)) = flatten_site(stage) else {
            continue;
        };
        let t = tensors
            .get_mut(&format!("{}.{dense}.weight", stage.name))
            .expect("validated");
        t.data = reorder_flattened_columns(&t.data, map, FlattenOrder::Hwc);
    }
}

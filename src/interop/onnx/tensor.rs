//! An ONNX tensor's values, inline or in an external data file beside the
//! model (as torch 2.x's exporter writes `root.onnx.data`).
//!
//! External data is read only from regular files inside the model's own
//! folder (no absolute path, no `..`, no link that leads out), only the
//! region the tensor names, and only after its length is checked against
//! the file's size and the tensor's shape: a malicious file cannot make
//! rlcnn read elsewhere or allocate more than the data file holds.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Component, Path, PathBuf};

use super::proto::{data_type, TensorProto};
use crate::core::weights::Tensor;

/// The most bytes one tensor's external data may hold (1 GiB).
const MAX_EXTERNAL_BYTES: u64 = 1 << 30;

/// The external data files of one model, opened once each.
pub struct ExternalData {
    folder: PathBuf,
    files: BTreeMap<String, (File, u64)>,
}

impl ExternalData {
    /// For the model file at `model`: data files are looked for beside it.
    pub fn beside(model: &Path) -> Self {
        let folder = model
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        ExternalData {
            folder,
            files: BTreeMap::new(),
        }
    }

    /// The `length` bytes at `offset` of the tensor's data file.
    fn read(&mut self, t: &TensorProto, want_bytes: usize) -> Result<Vec<u8>, String> {
        let entry = |key: &str| {
            t.external_data
                .iter()
                .find(|e| e.key == key)
                .map(|e| e.value.as_str())
        };
        let location = entry("location")
            .filter(|l| !l.is_empty())
            .ok_or("its values are external but it names no data file (`location`)")?;
        let shown: String = location.chars().take(200).collect();
        let relative = Path::new(location);
        if location.contains('\0') || relative.is_absolute() || relative.has_root() {
            return Err(format!(
                "its data file `{shown}` is an absolute path; rlcnn reads external data only from the model's own folder"
            ));
        }
        if relative
            .components()
            .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
        {
            return Err(format!(
                "its data file `{shown}` leads out of the model's folder (`..`); rlcnn reads external data only from beside the model"
            ));
        }
        let number = |key: &str| -> Result<Option<u64>, String> {
            entry(key)
                .map(|v| {
                    v.trim().parse::<u64>().map_err(|_| {
                        format!(
                            "external data `{key}` {:?} is not a byte count",
                            v.chars().take(40).collect::<String>()
                        )
                    })
                })
                .transpose()
        };
        let offset = number("offset")?.unwrap_or(0);
        let length = number("length")?;
        if !self.files.contains_key(location) {
            let path = self.folder.join(relative);
            let size = crate::core::files::require_regular_file(&path).map_err(|e| {
                format!("its data file `{shown}` beside the model cannot be read: {e}")
            })?;
            let inside = match (path.canonicalize(), self.folder.canonicalize()) {
                (Ok(p), Ok(f)) => p.starts_with(f),
                _ => false,
            };
            if !inside {
                return Err(format!(
                    "its data file `{shown}` is a link that leads out of the model's folder; rlcnn reads external data only from beside the model"
                ));
            }
            let file = File::open(&path)
                .map_err(|e| format!("its data file `{}`: {e}", path.display()))?;
            self.files.insert(location.to_string(), (file, size));
        }
        let (file, size) = self.files.get_mut(location).expect("just opened");
        let size = *size;
        let length = length.unwrap_or(size.saturating_sub(offset));
        let end = offset.checked_add(length).filter(|&e| e <= size);
        if end.is_none() {
            return Err(format!(
                "its external data (offset {offset}, length {length}) lies beyond the end of `{shown}` ({size} bytes): the data file is truncated or belongs to another model"
            ));
        }
        // Far more than any rlcnn model's largest tensor (fc1: 52 MB in f32):
        // a sparse data file of terabytes must not become an allocation.
        if length > MAX_EXTERNAL_BYTES {
            return Err(format!(
                "its external data is {length} bytes, more than the {MAX_EXTERNAL_BYTES} any tensor of rlcnn's models needs"
            ));
        }
        if length != want_bytes as u64 {
            return Err(format!(
                "its external data is {length} bytes, but its shape and type need {want_bytes}"
            ));
        }
        let mut bytes = Vec::new();
        bytes
            .try_reserve_exact(want_bytes)
            .map_err(|_| format!("{want_bytes} bytes of external data do not fit in memory"))?;
        bytes.resize(want_bytes, 0);
        file.seek(SeekFrom::Start(offset))
            .and_then(|_| file.read_exact(&mut bytes))
            .map_err(|e| format!("reading `{shown}` at byte {offset}: {e}"))?;
        Ok(bytes)
    }
}

/// Bytes per value of the types rlcnn reads.
fn value_bytes(dtype: i32) -> Option<usize> {
    match dtype {
        data_type::FLOAT => Some(4),
        data_type::FLOAT16 | data_type::BFLOAT16 => Some(2),
        data_type::DOUBLE | data_type::INT64 => Some(8),
        _ => None,
    }
}

/// An ONNX tensor's values as f32 (FLOAT, FLOAT16, BFLOAT16, DOUBLE,
/// INT64), read from `external` where they are stored outside the model.
pub fn tensor_of(
    t: &TensorProto,
    external: Option<&mut ExternalData>,
) -> std::result::Result<Tensor, String> {
    let shape: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("negative dimension {d}")))
        .collect::<std::result::Result<_, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| format!("shape {shape:?} has more values than this machine can address"))?;
    let outside;
    let raw: &[u8] = if !t.external_data.is_empty() || t.data_location == 1 {
        let per = value_bytes(t.data_type)
            .ok_or_else(|| format!("data type {}; expected a float type", t.data_type))?;
        let want = n.checked_mul(per).ok_or_else(|| {
            format!("shape {shape:?} has more values than this machine can address")
        })?;
        let external = external
            .ok_or("its values are stored in an external file, which a Constant node cannot use")?;
        outside = external.read(t, want)?;
        &outside
    } else {
        &t.raw_data
    };
    let data: Vec<f32> = match t.data_type {
        data_type::FLOAT if !raw.is_empty() => raw
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        data_type::FLOAT => t.float_data.clone(),
        data_type::FLOAT16 | data_type::BFLOAT16 => {
            let bits: Vec<u16> = if raw.is_empty() {
                t.int32_data.iter().map(|&v| v as u16).collect()
            } else {
                raw.chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect()
            };
            if t.data_type == data_type::FLOAT16 {
                bits.iter()
                    .map(|&b| half::f16::from_bits(b).to_f32())
                    .collect()
            } else {
                bits.iter()
                    .map(|&b| half::bf16::from_bits(b).to_f32())
                    .collect()
            }
        }
        data_type::DOUBLE if !raw.is_empty() => raw
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
            .collect(),
        data_type::DOUBLE => t.double_data.iter().map(|&v| v as f32).collect(),
        data_type::INT64 if !raw.is_empty() => raw
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
            .collect(),
        data_type::INT64 => t.int64_data.iter().map(|&v| v as f32).collect(),
        other => return Err(format!("data type {other}; expected a float type")),
    };
    if data.len() != n {
        return Err(format!("{} values for shape {shape:?}", data.len()));
    }
    Ok(Tensor { shape, data })
}

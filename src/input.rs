//! Reading windows from files.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::model::{AXES, WINDOW_SAMPLES};
use crate::window::{Window, WINDOW_VALUES};

/// Axis order of a pre-segmented NPY file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Layout {
    /// `[N, 400, 6]`: samples, then axes (the model's order).
    #[default]
    SamplesFirst,
    /// `[N, 6, 400]`: axes, then samples.
    ChannelsFirst,
}

/// The values of an NPY file as f32, read one at a time.
pub(crate) enum Values {
    F32(npyz::NpyReader<f32, BufReader<File>>),
    F64(npyz::NpyReader<f64, BufReader<File>>),
}

impl Values {
    pub(crate) fn next_value(&mut self) -> Option<std::io::Result<f32>> {
        match self {
            Values::F32(r) => r.next(),
            Values::F64(r) => r.next().map(|r| r.map(|v| v as f32)),
        }
    }
}

/// Pre-segmented windows from an NPY file of shape `[N, 400, 6]`, f32 or f64,
/// read a chunk at a time so the file never has to fit in memory.
pub struct NpyWindows {
    path: PathBuf,
    layout: Layout,
    values: Values,
    total: usize,
    read: usize,
}

/// Byte offset of the data in an NPY file: magic (6) + version (2) + header
/// length (2 bytes in v1, 4 in v2/v3) + header.
pub(crate) fn npy_data_offset(path: &Path) -> Result<u64> {
    let mut f = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = [0u8; 12];
    let n = read_up_to(&mut f, &mut head).map_err(|e| Error::io(path, e))?;
    if n < 10 || &head[..6] != b"\x93NUMPY" {
        return Err(Error::input(path, "not an NPY file (no \\x93NUMPY magic)"));
    }
    match head[6] {
        1 => Ok(10 + u16::from_le_bytes([head[8], head[9]]) as u64),
        2 | 3 if n == 12 => {
            Ok(12 + u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as u64)
        }
        v => Err(Error::input(path, format!("unsupported NPY version {v}"))),
    }
}

fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// The shape in an NPY file's header (after checking it is NPY at all).
pub fn npy_shape(path: impl AsRef<Path>) -> Result<Vec<u64>> {
    let path = path.as_ref();
    npy_data_offset(path)?;
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let npy = npyz::NpyFile::new(BufReader::new(file))
        .map_err(|e| Error::input(path, format!("unreadable NPY header: {e}")))?;
    Ok(npy.shape().to_vec())
}

/// An NPY file whose header has been checked: C order, f32 or f64, and a
/// shape the caller accepts.
pub(crate) struct OpenNpy {
    pub(crate) path: PathBuf,
    pub(crate) shape: Vec<u64>,
    pub(crate) values: Values,
    item_bytes: u64,
    data_offset: u64,
    file_len: u64,
}

impl OpenNpy {
    /// `accept_shape` returns what was expected when it refuses a shape.
    pub(crate) fn open(
        path: &Path,
        accept_shape: impl FnOnce(&[u64]) -> std::result::Result<(), String>,
    ) -> Result<Self> {
        let data_offset = npy_data_offset(path)?;
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let npy = npyz::NpyFile::new(BufReader::new(file))
            .map_err(|e| Error::input(path, format!("unreadable NPY header: {e}")))?;
        let shape = npy.shape().to_vec();
        accept_shape(&shape)
            .map_err(|want| Error::input(path, format!("array has shape {shape:?}, {want}")))?;
        if npy.order() == npyz::Order::Fortran {
            return Err(Error::input(
                path,
                "array is in Fortran order; save it C-contiguous (np.ascontiguousarray)",
            ));
        }
        let type_str = match &npy.dtype() {
            npyz::DType::Plain(t) => t.to_string(),
            other => format!("{other:?}"),
        };
        let item_bytes = match type_str.as_str() {
            "<f4" | ">f4" => 4,
            "<f8" | ">f8" => 8,
            _ => {
                return Err(Error::input(
                    path,
                    format!("array has dtype {type_str}, expected float32 or float64"),
                ))
            }
        };
        let bad_dtype = |e: npyz::DTypeError| Error::input(path, e.to_string());
        let values = if item_bytes == 4 {
            Values::F32(npy.data::<f32>().map_err(bad_dtype)?)
        } else {
            Values::F64(npy.data::<f64>().map_err(bad_dtype)?)
        };
        Ok(OpenNpy {
            path: path.to_path_buf(),
            shape,
            values,
            item_bytes,
            data_offset,
            file_len,
        })
    }

    /// Checks the file size against `items` items of `values_per_item` values,
    /// so a truncated file is refused before anything is scored.
    pub(crate) fn check_length(&self, what: &str, items: u64, values_per_item: u64) -> Result<()> {
        let item = values_per_item * self.item_bytes;
        let expected_len = self.data_offset + items * item;
        if self.file_len < expected_len {
            let whole = self.file_len.saturating_sub(self.data_offset) / item.max(1);
            return Err(Error::input(
                &self.path,
                format!(
                    "truncated: the header declares {items} {what} ({expected_len} bytes) but the file has {} bytes ({whole} whole {what})",
                    self.file_len
                ),
            ));
        }
        if self.file_len > expected_len {
            return Err(Error::input(
                &self.path,
                format!(
                    "{} bytes after the {items} {what} the header declares",
                    self.file_len - expected_len
                ),
            ));
        }
        Ok(())
    }
}

impl NpyWindows {
    /// Opens and checks the header and the file size against it.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_with_layout(path, Layout::SamplesFirst)
    }

    /// Opens `[N, 400, 6]` (samples first) or `[N, 6, 400]` (channels first).
    pub fn open_with_layout(path: impl AsRef<Path>, layout: Layout) -> Result<Self> {
        let path = path.as_ref();
        let (rows, cols, what) = match layout {
            Layout::SamplesFirst => (WINDOW_SAMPLES, AXES, "windows × samples × axes"),
            Layout::ChannelsFirst => (
                AXES,
                WINDOW_SAMPLES,
                "windows × axes × samples, --layout channels-first",
            ),
        };
        let npy = OpenNpy::open(path, |shape| {
            (shape.len() == 3 && shape[1] == rows as u64 && shape[2] == cols as u64)
                .then_some(())
                .ok_or_else(|| format!("expected [N, {rows}, {cols}] ({what})"))
        })?;
        let total = npy.shape[0] as usize;
        npy.check_length("windows", total as u64, WINDOW_VALUES as u64)?;
        Ok(NpyWindows {
            path: path.to_path_buf(),
            layout,
            values: npy.values,
            total,
            read: 0,
        })
    }

    /// Number of windows in the file.
    pub fn len(&self) -> usize {
        self.total
    }

    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// The next up to `max` windows; empty at the end of the file.
    pub fn next_chunk(&mut self, max: usize) -> Result<Vec<Window>> {
        let n = max.min(self.total - self.read);
        let mut windows = Vec::with_capacity(n);
        for _ in 0..n {
            let mut values = Vec::with_capacity(WINDOW_VALUES);
            for _ in 0..WINDOW_VALUES {
                match self.values.next_value() {
                    Some(Ok(v)) => values.push(v),
                    Some(Err(e)) => return Err(Error::io(&self.path, e)),
                    None => {
                        return Err(Error::input(
                            &self.path,
                            format!("ended inside window {} of {}", self.read, self.total),
                        ))
                    }
                }
            }
            if self.layout == Layout::ChannelsFirst {
                values = (0..WINDOW_VALUES)
                    .map(|i| values[(i % AXES) * WINDOW_SAMPLES + i / AXES])
                    .collect();
            }
            windows.push(Window::from_values(values).expect("read exactly one window"));
            self.read += 1;
        }
        Ok(windows)
    }
}

/// Writes windows as an NPY `[N, 400, 6]` f32 file (test data, segment output).
pub fn write_npy_windows(path: impl AsRef<Path>, windows: &[Window]) -> Result<()> {
    use npyz::WriterBuilder;
    let path = path.as_ref();
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&[windows.len() as u64, WINDOW_SAMPLES as u64, AXES as u64])
        .writer(std::io::BufWriter::new(file))
        .begin_nd()
        .map_err(|e| Error::io(path, e))?;
    for w in windows {
        writer
            .extend(w.values().iter().copied())
            .map_err(|e| Error::io(path, e))?;
    }
    writer.finish().map_err(|e| Error::io(path, e))
}

//! Reading windows from files.

use std::fs::File;
use std::path::Path;

use crate::core::model::{AXES, WINDOW_SAMPLES};
use crate::core::window::{Window, WINDOW_VALUES};
use crate::error::{Error, Result};
use crate::pipeline::npy::NpyArray;

/// Axis order of a pre-segmented NPY file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Layout {
    /// `[N, 400, 6]`: samples, then axes (the model's order).
    #[default]
    SamplesFirst,
    /// `[N, 6, 400]`: axes, then samples.
    ChannelsFirst,
}

/// Pre-segmented windows from an NPY file of shape `[N, 400, 6]`, f32 or f64,
/// read a chunk at a time so the file never has to fit in memory.
pub struct NpyWindows {
    layout: Layout,
    npy: NpyArray,
    total: usize,
    read: usize,
    /// Reading stops before this window (the file's end unless restricted).
    end: usize,
}

/// The shape in an NPY file's header (after checking it is NPY at all and
/// that its header fits in the file).
pub fn npy_shape(path: impl AsRef<Path>) -> Result<Vec<u64>> {
    Ok(crate::pipeline::npy::read_npy_header(path.as_ref())?.shape)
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
        let npy = NpyArray::open(path, "windows", |shape| {
            (shape.len() == 3 && shape[1] == rows as u64 && shape[2] == cols as u64)
                .then_some(())
                .ok_or_else(|| format!("expected [N, {rows}, {cols}] ({what})"))
        })?;
        // The data size matched the file's, so the count fits in memory terms.
        let total = usize::try_from(npy.shape[0])
            .map_err(|_| Error::input(path, "more windows than this machine can address"))?;
        Ok(NpyWindows {
            layout,
            npy,
            total,
            read: 0,
            end: total,
        })
    }

    /// Number of windows in the file.
    pub fn len(&self) -> usize {
        self.total
    }

    /// Whether the file holds no window.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Where the windows start in the file and the bytes of one window.
    pub fn layout(&self) -> (u64, u64) {
        (
            self.npy.data_offset(),
            WINDOW_VALUES as u64 * self.npy.dtype.item_bytes(),
        )
    }

    /// Reads only windows `range` (clamped to the file's) from now on.
    pub fn restrict(&mut self, range: std::ops::Range<usize>) -> Result<()> {
        let end = range.end.min(self.total);
        let start = range.start.min(end);
        self.npy.seek_value((start * WINDOW_VALUES) as u64)?;
        self.read = start;
        self.end = end;
        Ok(())
    }

    /// The index in the file of the next window read.
    pub fn position(&self) -> usize {
        self.read
    }

    /// The next up to `max` windows; empty at the end of the file.
    pub fn next_chunk(&mut self, max: usize) -> Result<Vec<Window>> {
        let n = max.min(self.end - self.read);
        let mut windows = Vec::with_capacity(n);
        for _ in 0..n {
            let mut values = Vec::with_capacity(WINDOW_VALUES);
            self.npy.read_values(WINDOW_VALUES, &mut values)?;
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

/// Writes windows as an NPY `[N, 400, 6]` f32 file (test data, the synthetic data set).
pub fn write_npy_windows(path: impl AsRef<Path>, windows: &[Window]) -> Result<()> {
    use std::io::Write;
    let path = path.as_ref();
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut out = std::io::BufWriter::new(file);
    crate::pipeline::npy::write_f32_array(
        &mut out,
        &[WINDOW_SAMPLES as u64, AXES as u64],
        windows.len() as u64,
        windows.iter().map(Window::values),
    )
    .and_then(|()| out.flush())
    .map_err(|e| Error::io(path, e))
}

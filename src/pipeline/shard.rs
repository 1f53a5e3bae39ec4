//! Splitting a data set between N machines by bytes (`score --shard K/N`),
//! with cuts inside files, so that N machines given the same inputs score
//! every window and every collision exactly once and `rlcnn merge` can put
//! their parts together into what one run writes.
//!
//! The inputs, in the order a run reads them, are laid end to end; shard K
//! takes the bytes `[⌈(K−1)·T/N⌉, ⌈K·T/N⌉)` of the T in all. A unit of data
//! (a CSV row, an NPY sample or window) belongs to the shard holding its
//! first byte; a file that cannot be cut (a recording read with
//! `--resample`, a format without sample offsets) belongs whole to the shard
//! holding its first byte. How a recording is read from a cut so that its
//! collisions are the ones a run from the file's start finds is
//! [`crate::pipeline::segment::Segmenter::resume`]'s business.

use std::ops::Range;
use std::path::Path;

use crate::error::{Error, Result};

/// Shard K of N (1 ≤ K ≤ N), as `--shard K/N` names it. Only valid shards
/// can be made.
///
/// ```
/// use rlcnn::pipeline::shard::Shard;
/// let shard = Shard::new(3, 8).unwrap();
/// assert_eq!((shard.index(), shard.count()), (3, 8));
/// assert!(Shard::new(0, 0).is_err());
/// assert_eq!(Shard::parse("3/8").unwrap(), shard);
/// // Bytes [250, 375) of 1 000.
/// assert_eq!(shard.byte_range(1000), 250..375);
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    index: u32,
    count: u32,
}

impl Shard {
    /// Shard `index` (1-based, as on the command line) of `count`.
    pub fn new(index: u32, count: u32) -> Result<Self> {
        if index == 0 || index > count {
            return Err(Error::InvalidArgument(format!(
                "shard {index}/{count}: expected K/N with 1 ≤ K ≤ N, e.g. 3/8"
            )));
        }
        Ok(Shard { index, count })
    }

    /// Parses `K/N` with 1 ≤ K ≤ N.
    pub fn parse(s: &str) -> Result<Self> {
        let bad = || {
            Error::InvalidArgument(format!(
                "--shard {s:?}: expected K/N with 1 ≤ K ≤ N, e.g. 3/8"
            ))
        };
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (u32, u32) = (
            k.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        Shard::new(index, count).map_err(|_| bad())
    }

    /// 1-based.
    pub fn index(&self) -> u32 {
        self.index
    }

    /// How many shards there are (N).
    pub fn count(&self) -> u32 {
        self.count
    }

    /// This shard's bytes of `total_bytes` laid end to end. The N ranges
    /// tile `0..total_bytes` and differ in length by at most one byte.
    pub fn byte_range(&self, total_bytes: u64) -> Range<u64> {
        let edge = |k: u64| -> u64 {
            let t = total_bytes as u128 * k as u128;
            t.div_ceil(self.count as u128) as u64
        };
        edge(self.index as u64 - 1)..edge(self.index as u64)
    }

    /// This shard's part of each input, given their sizes in reading order.
    pub fn parts(&self, sizes: &[u64]) -> Vec<FilePart> {
        let total: u64 = sizes.iter().sum();
        let range = self.byte_range(total);
        let mut offset = 0u64;
        let mut parts = Vec::with_capacity(sizes.len());
        for &size in sizes {
            let (start, end) = (offset, offset + size);
            offset = end;
            parts.push(FilePart {
                bytes: start.max(range.start).min(end) - start
                    ..end.min(range.end).max(start) - start,
                file_bytes: size,
                owns_start: range.contains(&start)
                    // An empty file at the very end belongs to the last shard.
                    || (start == total && range.end == total && size == 0),
            });
        }
        parts
    }
}

/// A shard's part of one input file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FilePart {
    /// The bytes of the file the shard owns (possibly empty).
    pub bytes: Range<u64>,
    /// The file's size.
    pub file_bytes: u64,
    /// Whether the shard owns the file's first byte: it then reports what
    /// concerns the file as a whole (a file that cannot be read, or cannot
    /// be cut), and scores a file that cannot be cut.
    pub owns_start: bool,
}

impl FilePart {
    /// The whole of a file of `file_bytes` bytes.
    pub fn whole(file_bytes: u64) -> Self {
        FilePart {
            bytes: 0..file_bytes,
            file_bytes,
            owns_start: true,
        }
    }

    /// Whether this is the whole file.
    pub fn is_whole(&self) -> bool {
        self.bytes.start == 0 && self.bytes.end >= self.file_bytes && self.owns_start
    }

    /// The units (samples or windows) of `unit_bytes` bytes each, laid from
    /// byte `data_offset` on, `units` in all, whose first byte is in this part.
    pub fn units(&self, data_offset: u64, unit_bytes: u64, units: usize) -> Range<usize> {
        let first_at_or_after = |byte: u64| -> usize {
            if byte <= data_offset {
                0
            } else {
                ((byte - data_offset).div_ceil(unit_bytes.max(1)) as usize).min(units)
            }
        };
        let end = if self.bytes.end >= self.file_bytes {
            units
        } else {
            first_at_or_after(self.bytes.end)
        };
        first_at_or_after(self.bytes.start).min(end)..end
    }
}

/// The sizes of `files`, for [`Shard::parts`]; a file whose size cannot be
/// read counts as empty (reading it then fails in the shard that owns its start).
/// A folder (a rosbag2 recording) counts as the files in it.
pub fn file_sizes(files: &[impl AsRef<Path>]) -> Vec<u64> {
    let size = |path: &Path| -> u64 {
        if path.is_dir() {
            std::fs::read_dir(path)
                .map(|entries| {
                    entries
                        .filter_map(|e| e.ok()?.metadata().ok())
                        .filter(|m| m.is_file())
                        .map(|m| m.len())
                        .sum()
                })
                .unwrap_or(0)
        } else {
            std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
        }
    };
    files.iter().map(|f| size(f.as_ref())).collect()
}

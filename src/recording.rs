//! Continuous IMU recordings: CSV with a header, or NPY `[T, 6]`.
//!
//! Units are whatever the model was trained on; rlcnn's own generator and
//! defaults use acceleration in m/s² and angular rate in rad/s, time in seconds.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::model::{AXES, AXIS_NAMES};

/// One recording: samples at a fixed rate, axis order ax, ay, az, gx, gy, gz.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    pub source: PathBuf,
    pub sample_rate_hz: f64,
    /// Time of sample 0, seconds (0 when the file has no time column).
    pub start_time_s: f64,
    pub samples: Vec<[f32; AXES]>,
}

impl Recording {
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Time of sample `i`, seconds.
    pub fn time_s(&self, i: usize) -> f64 {
        self.start_time_s + i as f64 / self.sample_rate_hz
    }
}

/// Which CSV columns hold time and the six axes.
#[derive(Clone, Debug, PartialEq)]
pub struct CsvColumns {
    pub time: String,
    pub axes: [String; AXES],
}

impl Default for CsvColumns {
    /// `t, ax, ay, az, gx, gy, gz`.
    fn default() -> Self {
        CsvColumns {
            time: "t".into(),
            axes: AXIS_NAMES.map(String::from),
        }
    }
}

impl CsvColumns {
    /// Applies `NAME=COLUMN` pairs (e.g. `t=time,ax=acc_x`) to the defaults.
    pub fn with_mapping(mapping: &str) -> Result<Self> {
        let mut c = CsvColumns::default();
        for pair in mapping.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (k, v) = pair.split_once('=').ok_or_else(|| {
                Error::InvalidArgument(format!("--columns: {pair:?} is not NAME=COLUMN"))
            })?;
            match k.trim() {
                "t" => c.time = v.trim().into(),
                axis => match AXIS_NAMES.iter().position(|a| *a == axis) {
                    Some(i) => c.axes[i] = v.trim().into(),
                    None => {
                        return Err(Error::InvalidArgument(format!(
                            "--columns: unknown name {axis:?}; expected t, {}",
                            AXIS_NAMES.join(", ")
                        )))
                    }
                },
            }
        }
        Ok(c)
    }
}

/// Relative tolerance between the rate a time column shows and the expected one.
pub const RATE_TOLERANCE: f64 = 0.01;

/// Reads a CSV recording. The sample rate is measured from the time column
/// (median step); time must increase strictly.
pub fn read_csv(path: &Path, columns: &CsvColumns) -> Result<Recording> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(BufReader::new(file));
    let headers = reader
        .headers()
        .map_err(|e| Error::input(path, format!("unreadable CSV header: {e}")))?
        .clone();
    if headers.is_empty() || headers.iter().all(str::is_empty) {
        return Err(Error::input(path, "empty file: no CSV header"));
    }
    let find = |name: &str| headers.iter().position(|h| h == name);
    let wanted: Vec<&str> = std::iter::once(columns.time.as_str())
        .chain(columns.axes.iter().map(String::as_str))
        .collect();
    let missing: Vec<&str> = wanted
        .iter()
        .copied()
        .filter(|n| find(n).is_none())
        .collect();
    if !missing.is_empty() {
        return Err(Error::input(
            path,
            format!(
                "missing column(s) {}; the header has: {} (map other names with --columns, e.g. t=time,ax=acc_x)",
                missing.join(", "),
                headers.iter().collect::<Vec<_>>().join(", ")
            ),
        ));
    }
    let idx: Vec<usize> = wanted.iter().map(|n| find(n).expect("checked")).collect();
    let mut times = Vec::new();
    let mut samples = Vec::new();
    for (row, record) in reader.records().enumerate() {
        let line = row + 2; // 1-based, after the header
        let record = record.map_err(|e| Error::input(path, format!("line {line}: {e}")))?;
        let mut values = [0f64; AXES + 1];
        for (k, &col) in idx.iter().enumerate() {
            let text = record.get(col).unwrap_or("");
            values[k] = text.parse::<f64>().map_err(|_| {
                Error::input(
                    path,
                    format!(
                        "line {line}, column {:?}: {text:?} is not a number",
                        wanted[k]
                    ),
                )
            })?;
        }
        if let Some(prev) = times.last() {
            if values[0] <= *prev {
                return Err(Error::input(
                    path,
                    format!(
                        "line {line}: time {} does not increase (previous {prev})",
                        values[0]
                    ),
                ));
            }
        }
        times.push(values[0]);
        let mut s = [0f32; AXES];
        for a in 0..AXES {
            s[a] = values[a + 1] as f32;
        }
        samples.push(s);
    }
    if samples.len() < 2 {
        return Err(Error::input(
            path,
            format!(
                "{} data row(s): a recording needs at least 2",
                samples.len()
            ),
        ));
    }
    let mut steps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    steps.sort_by(f64::total_cmp);
    let step = steps[steps.len() / 2];
    Ok(Recording {
        source: path.to_path_buf(),
        sample_rate_hz: 1.0 / step,
        start_time_s: times[0],
        samples,
    })
}

/// Reads an NPY `[T, 6]` recording (f32 or f64) taken at `sample_rate_hz`.
pub fn read_npy(path: &Path, sample_rate_hz: f64) -> Result<Recording> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let npy = npyz::NpyFile::new(BufReader::new(file))
        .map_err(|e| Error::input(path, format!("unreadable NPY: {e}")))?;
    let shape = npy.shape().to_vec();
    if shape.len() != 2 || shape[1] != AXES as u64 {
        return Err(Error::input(
            path,
            format!("array has shape {shape:?}, expected [T, {AXES}] (samples × axes)"),
        ));
    }
    if npy.order() == npyz::Order::Fortran {
        return Err(Error::input(
            path,
            "array is in Fortran order; save it C-contiguous",
        ));
    }
    let truncated =
        |e: std::io::Error| Error::input(path, format!("truncated or unreadable data: {e}"));
    let values: Vec<f64> = match npy.dtype() {
        npyz::DType::Plain(t) if t.to_string().ends_with("f4") => npy
            .into_vec::<f32>()
            .map_err(truncated)?
            .into_iter()
            .map(f64::from)
            .collect(),
        npyz::DType::Plain(t) if t.to_string().ends_with("f8") => {
            npy.into_vec::<f64>().map_err(truncated)?
        }
        other => {
            return Err(Error::input(
                path,
                format!("array has dtype {other:?}, expected float32 or float64"),
            ))
        }
    };
    let samples = values
        .chunks_exact(AXES)
        .map(|c| std::array::from_fn(|a| c[a] as f32))
        .collect();
    Ok(Recording {
        source: path.to_path_buf(),
        sample_rate_hz,
        start_time_s: 0.0,
        samples,
    })
}

/// Checks a recording's rate against the model's.
pub fn check_rate(recording: &Recording, model_rate_hz: f64) -> Result<()> {
    let ratio = recording.sample_rate_hz / model_rate_hz;
    if (ratio - 1.0).abs() > RATE_TOLERANCE {
        return Err(Error::input(
            &recording.source,
            format!(
                "sampled at {:.3} Hz, the model at {model_rate_hz} Hz (resampling is not implemented yet)",
                recording.sample_rate_hz
            ),
        ));
    }
    Ok(())
}

/// A deterministic 1-of-N split of input files, so N machines (a Slurm job
/// array, a Kubernetes indexed Job) cover a data set exactly once: file `f`
/// belongs to shard `FNV-1a(file name) mod N`. Hashing the file name, not the
/// path or the position in a listing, gives the same split however each
/// machine mounts or lists the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// 1-based, as on the command line (`--shard 3/8`).
    pub index: u32,
    pub count: u32,
}

impl Shard {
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
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    pub fn contains(&self, path: &Path) -> bool {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
        for byte in name.bytes() {
            hash ^= byte as u64;
            hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
        }
        hash % self.count as u64 == (self.index - 1) as u64
    }
}

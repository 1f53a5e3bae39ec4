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

/// Rows a CSV source reads ahead at open to measure the sample rate
/// (median step), so the rate is known before the first chunk is handed out.
pub const RATE_PROBE_ROWS: usize = 4096;

/// One IMU sample, axis order ax, ay, az, gx, gy, gz.
pub type Sample = [f32; AXES];

/// A recording read a chunk at a time, so a file of any length streams
/// through segmentation in bounded memory.
pub trait SampleSource: Send {
    /// The file the samples come from.
    fn source(&self) -> &Path;
    fn sample_rate_hz(&self) -> f64;
    /// Time of sample 0, seconds.
    fn start_time_s(&self) -> f64;
    /// Appends up to `max` samples to `out` and returns how many: 0 at the end.
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize>;
}

impl<S: SampleSource + ?Sized> SampleSource for Box<S> {
    fn source(&self) -> &Path {
        (**self).source()
    }
    fn sample_rate_hz(&self) -> f64 {
        (**self).sample_rate_hz()
    }
    fn start_time_s(&self) -> f64 {
        (**self).start_time_s()
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize> {
        (**self).read_chunk(max, out)
    }
}

/// A CSV recording with a header, streamed row by row. Time must increase
/// strictly; the rate is the median step of the first [`RATE_PROBE_ROWS`] rows.
pub struct CsvSource {
    path: PathBuf,
    reader: csv::Reader<BufReader<File>>,
    /// Column index of time and the six axes in the file.
    columns: [usize; AXES + 1],
    names: [String; AXES + 1],
    record: csv::StringRecord,
    /// The last line read (1-based, the header is line 1).
    line: usize,
    previous_time_s: Option<f64>,
    read_ahead: std::collections::VecDeque<Sample>,
    sample_rate_hz: f64,
    start_time_s: f64,
}

impl CsvSource {
    pub fn open(path: &Path, columns: &CsvColumns) -> Result<Self> {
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
        let names: [String; AXES + 1] = std::array::from_fn(|k| {
            if k == 0 {
                columns.time.clone()
            } else {
                columns.axes[k - 1].clone()
            }
        });
        let find = |name: &str| headers.iter().position(|h| h == name);
        let missing: Vec<&str> = names
            .iter()
            .map(String::as_str)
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
        let mut source = CsvSource {
            path: path.to_path_buf(),
            reader,
            columns: std::array::from_fn(|k| find(&names[k]).expect("checked")),
            names,
            record: csv::StringRecord::new(),
            line: 1,
            previous_time_s: None,
            read_ahead: Default::default(),
            sample_rate_hz: 0.0,
            start_time_s: 0.0,
        };
        let mut times = Vec::new();
        while times.len() < RATE_PROBE_ROWS {
            match source.next_row()? {
                Some((t, sample)) => {
                    times.push(t);
                    source.read_ahead.push_back(sample);
                }
                None => break,
            }
        }
        if times.len() < 2 {
            return Err(Error::input(
                path,
                format!("{} data row(s): a recording needs at least 2", times.len()),
            ));
        }
        let mut steps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        steps.sort_by(f64::total_cmp);
        source.sample_rate_hz = 1.0 / steps[steps.len() / 2];
        source.start_time_s = times[0];
        Ok(source)
    }

    fn next_row(&mut self) -> Result<Option<(f64, Sample)>> {
        let more = self
            .reader
            .read_record(&mut self.record)
            .map_err(|e| Error::input(&self.path, format!("line {}: {e}", self.line + 1)))?;
        if !more {
            return Ok(None);
        }
        self.line += 1;
        let line = self.line;
        let mut values = [0f64; AXES + 1];
        for (k, &col) in self.columns.iter().enumerate() {
            let text = self.record.get(col).unwrap_or("");
            values[k] = text.parse::<f64>().map_err(|_| {
                Error::input(
                    &self.path,
                    format!(
                        "line {line}, column {:?}: {text:?} is not a number",
                        self.names[k]
                    ),
                )
            })?;
        }
        if let Some(prev) = self.previous_time_s {
            if values[0] <= prev {
                return Err(Error::input(
                    &self.path,
                    format!(
                        "line {line}: time {} does not increase (previous {prev})",
                        values[0]
                    ),
                ));
            }
        }
        self.previous_time_s = Some(values[0]);
        Ok(Some((
            values[0],
            std::array::from_fn(|a| values[a + 1] as f32),
        )))
    }
}

impl SampleSource for CsvSource {
    fn source(&self) -> &Path {
        &self.path
    }
    fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }
    fn start_time_s(&self) -> f64 {
        self.start_time_s
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize> {
        let mut n = 0;
        while n < max {
            let sample = match self.read_ahead.pop_front() {
                Some(s) => s,
                None => match self.next_row()? {
                    Some((_, s)) => s,
                    None => break,
                },
            };
            out.push(sample);
            n += 1;
        }
        Ok(n)
    }
}

/// An NPY `[T, 6]` recording (f32 or f64, C order) taken at a known rate,
/// streamed value by value. Its size is checked against the header at open.
pub struct NpySource {
    npy: crate::input::OpenNpy,
    remaining: u64,
    sample_rate_hz: f64,
}

impl NpySource {
    pub fn open(path: &Path, sample_rate_hz: f64) -> Result<Self> {
        let npy = crate::input::OpenNpy::open(path, |shape| {
            (shape.len() == 2 && shape[1] == AXES as u64)
                .then_some(())
                .ok_or_else(|| format!("expected [T, {AXES}] (samples × axes)"))
        })?;
        let samples = npy.shape[0];
        npy.check_length("samples", samples, AXES as u64)?;
        Ok(NpySource {
            npy,
            remaining: samples,
            sample_rate_hz,
        })
    }
}

impl SampleSource for NpySource {
    fn source(&self) -> &Path {
        &self.npy.path
    }
    fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }
    fn start_time_s(&self) -> f64 {
        0.0
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> Result<usize> {
        let n = (max as u64).min(self.remaining) as usize;
        for _ in 0..n {
            let mut s = [0f32; AXES];
            for v in s.iter_mut() {
                *v = match self.npy.values.next_value() {
                    Some(Ok(v)) => v,
                    Some(Err(e)) => return Err(Error::io(&self.npy.path, e)),
                    None => {
                        return Err(Error::input(
                            &self.npy.path,
                            "ended before the samples its header declares",
                        ))
                    }
                };
            }
            out.push(s);
        }
        self.remaining -= n as u64;
        Ok(n)
    }
}

/// Opens a recording by extension: `.npy` at `npy_rate_hz`, anything else as CSV.
pub fn open_recording(
    path: &Path,
    columns: &CsvColumns,
    npy_rate_hz: f64,
) -> Result<Box<dyn SampleSource>> {
    Ok(match path.extension().and_then(|e| e.to_str()) {
        Some("npy") => Box::new(NpySource::open(path, npy_rate_hz)?),
        _ => Box::new(CsvSource::open(path, columns)?),
    })
}

/// Reads a whole source into memory.
pub fn read_all(mut source: impl SampleSource) -> Result<Recording> {
    let mut samples = Vec::new();
    while source.read_chunk(1 << 16, &mut samples)? > 0 {}
    Ok(Recording {
        source: source.source().to_path_buf(),
        sample_rate_hz: source.sample_rate_hz(),
        start_time_s: source.start_time_s(),
        samples,
    })
}

/// Reads a whole CSV recording (see [`CsvSource`]).
pub fn read_csv(path: &Path, columns: &CsvColumns) -> Result<Recording> {
    read_all(CsvSource::open(path, columns)?)
}

/// Reads a whole NPY `[T, 6]` recording (see [`NpySource`]).
pub fn read_npy(path: &Path, sample_rate_hz: f64) -> Result<Recording> {
    read_all(NpySource::open(path, sample_rate_hz)?)
}

/// Checks a recording's rate against the model's.
pub fn check_rate(recording: &Recording, model_rate_hz: f64) -> Result<()> {
    check_source_rate(&recording.source, recording.sample_rate_hz, model_rate_hz)
}

/// Refuses a rate more than [`RATE_TOLERANCE`] away from the model's.
pub fn check_source_rate(source: &Path, rate_hz: f64, model_rate_hz: f64) -> Result<()> {
    let ratio = rate_hz / model_rate_hz;
    if (ratio - 1.0).abs() > RATE_TOLERANCE {
        return Err(Error::input(
            source,
            format!(
                "sampled at {rate_hz:.3} Hz, the model at {model_rate_hz} Hz; pass --resample to resample it to the model's rate"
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

//! Tabular recordings: Parquet files and Arrow IPC files or streams, one row
//! per sample, the columns named as for CSV (`--columns`, `--time-unit`).
//! Both are read as Arrow record batches, a batch at a time (a Parquet
//! file's row groups page by page), so memory stays at about one batch
//! whatever the file's length. A null axis value is a dropped sample (NaN,
//! as an empty CSV field); a null time is an error naming the row.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int32Type, Int64Type, TimestampMicrosecondType,
    TimestampMillisecondType, TimestampNanosecondType, TimestampSecondType, UInt32Type, UInt64Type,
};
use arrow_array::{Array, RecordBatch};
use arrow_schema::{DataType, SchemaRef, TimeUnit as ArrowTimeUnit};

use crate::core::model::AXES;
use crate::error::{Error, Result};

use super::timed::{TimedRows, TimedSource};
use super::*;

/// Rows read per batch.
const BATCH_ROWS: usize = 8192;

/// Whether `path` names a Parquet or Arrow IPC recording, by extension.
pub fn is_table_recording(path: &Path) -> bool {
    ["parquet", "arrow", "arrows", "feather", "ipc"]
        .iter()
        .any(|e| has_extension(path, e))
}

/// A Parquet or Arrow IPC recording read as a [`SampleSource`].
pub type TableSource = TimedSource<TableRows>;

type Batches = Box<dyn Iterator<Item = std::result::Result<RecordBatch, String>> + Send>;

/// Opens a Parquet (`.parquet`) or Arrow IPC (`.arrow`, `.feather`, `.ipc`:
/// the file format; `.arrows`: the stream format) recording with `format`'s
/// columns, time unit and gap rule.
pub fn open_table(path: &Path, format: &CsvFormat) -> Result<TableSource> {
    crate::core::files::require_regular_file(path)?;
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    // The readers assert on some malformed files instead of returning an
    // error; a corrupt file is an input error here, never a crash.
    let opened =
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| open_batches(path, file)))
            .unwrap_or_else(|_| {
                Err(Error::input(
                    path,
                    "a corrupt Parquet or Arrow file (its reader gave up)",
                ))
            });
    let (schema, batches) = opened?;
    let names = format.columns.names();
    let found: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    let columns = format.columns.find_in(path, &found, "the file has")?;
    for (k, &c) in columns.iter().enumerate() {
        let ty = schema.field(c).data_type();
        if !numeric(ty) {
            return Err(Error::input(
                path,
                format!(
                    "column {:?} ({}) holds {ty}, expected numbers (floats, integers{})",
                    names[k],
                    if k == 0 {
                        "t"
                    } else {
                        crate::core::model::AXIS_NAMES[k - 1]
                    },
                    if k == 0 { " or timestamps" } else { "" }
                ),
            ));
        }
    }
    let rows = TableRows {
        path: path.to_path_buf(),
        batches,
        columns,
        names,
        seconds_per_unit: format.time_unit.seconds(),
        times: Vec::new(),
        samples: Vec::new(),
        next: 0,
        row: 0,
        failed: None,
    };
    TimedSource::open(path, rows, format.max_gap_periods)
}

fn open_batches(path: &Path, file: File) -> Result<(SchemaRef, Batches)> {
    Ok(if has_extension(path, "parquet") {
        let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| Error::input(path, format!("not a readable Parquet file: {e}")))?;
        let schema = builder.schema().clone();
        let reader = builder
            .with_batch_size(BATCH_ROWS)
            .build()
            .map_err(|e| Error::input(path, format!("not a readable Parquet file: {e}")))?;
        (
            schema,
            Box::new(reader.map(|b| b.map_err(|e| e.to_string()))),
        )
    } else {
        let mut magic = [0u8; 6];
        let is_file_format = File::open(path)
            .and_then(|mut f| f.read_exact(&mut magic))
            .is_ok()
            && &magic == b"ARROW1";
        if is_file_format {
            let reader = arrow_ipc::reader::FileReader::try_new(BufReader::new(file), None)
                .map_err(|e| Error::input(path, format!("not a readable Arrow IPC file: {e}")))?;
            (
                reader.schema(),
                Box::new(reader.map(|b| b.map_err(|e| e.to_string()))),
            )
        } else {
            let reader = arrow_ipc::reader::StreamReader::try_new(BufReader::new(file), None)
                .map_err(|e| {
                    Error::input(
                        path,
                        format!("not a readable Arrow IPC file or stream: {e}"),
                    )
                })?;
            (
                reader.schema(),
                Box::new(reader.map(|b| b.map_err(|e| e.to_string()))),
            )
        }
    })
}

fn numeric(ty: &DataType) -> bool {
    matches!(
        ty,
        DataType::Float32
            | DataType::Float64
            | DataType::Int32
            | DataType::Int64
            | DataType::UInt32
            | DataType::UInt64
            | DataType::Timestamp(_, _)
    )
}

/// The samples of a table, batch after batch.
pub struct TableRows {
    path: PathBuf,
    batches: Batches,
    columns: [usize; AXES + 1],
    names: [String; AXES + 1],
    seconds_per_unit: f64,
    /// The current batch, converted.
    times: Vec<f64>,
    samples: Vec<Sample>,
    next: usize,
    /// Rows handed out so far.
    row: usize,
    /// A null time in the current batch: the error, returned once the rows
    /// before it are handed out.
    failed: Option<Error>,
}

impl TableRows {
    /// Converts one batch; `Ok(false)` at the end of the table.
    fn load(&mut self) -> Result<bool> {
        let next = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.batches.next()))
            .unwrap_or_else(|_| Some(Err("a corrupt batch (its reader gave up)".into())));
        let Some(batch) = next else {
            return Ok(false);
        };
        let batch =
            batch.map_err(|e| Error::input(&self.path, format!("after row {}: {e}", self.row)))?;
        let n = batch.num_rows();
        let time = batch.column(self.columns[0]);
        // Rows up to the first null time are read as usual; the error comes after them.
        let n = match (0..n).find(|&i| time.is_null(i)) {
            Some(at) => {
                let error = Error::input(
                    &self.path,
                    format!(
                        "row {}, column {:?}: no time (null)",
                        self.row + at,
                        self.names[0]
                    ),
                );
                if at == 0 {
                    return Err(error);
                }
                self.failed = Some(error);
                at
            }
            None => n,
        };
        self.times = values_f64(time.as_ref(), self.seconds_per_unit);
        self.times.truncate(n);
        let axes: Vec<Vec<f64>> = (1..=AXES)
            .map(|k| values_f64(batch.column(self.columns[k]).as_ref(), 1.0))
            .collect();
        self.samples = (0..n)
            .map(|i| std::array::from_fn(|a| axes[a][i] as f32))
            .collect();
        self.next = 0;
        Ok(true)
    }
}

/// A numeric column as f64 (nulls NaN); a timestamp column in seconds by
/// its own unit, other numbers times `scale`.
fn values_f64(array: &dyn Array, scale: f64) -> Vec<f64> {
    fn collect<T: arrow_array::ArrowPrimitiveType>(
        array: &dyn Array,
        to_f64: impl Fn(T::Native) -> f64,
    ) -> Vec<f64> {
        let typed = array.as_primitive::<T>();
        (0..typed.len())
            .map(|i| {
                if typed.is_null(i) {
                    f64::NAN
                } else {
                    to_f64(typed.value(i))
                }
            })
            .collect()
    }
    match array.data_type() {
        DataType::Float64 => collect::<Float64Type>(array, |v| v * scale),
        DataType::Float32 => collect::<Float32Type>(array, |v| v as f64 * scale),
        DataType::Int64 => collect::<Int64Type>(array, |v| v as f64 * scale),
        DataType::Int32 => collect::<Int32Type>(array, |v| v as f64 * scale),
        DataType::UInt64 => collect::<UInt64Type>(array, |v| v as f64 * scale),
        DataType::UInt32 => collect::<UInt32Type>(array, |v| v as f64 * scale),
        DataType::Timestamp(ArrowTimeUnit::Second, _) => {
            collect::<TimestampSecondType>(array, |v| v as f64)
        }
        DataType::Timestamp(ArrowTimeUnit::Millisecond, _) => {
            collect::<TimestampMillisecondType>(array, |v| v as f64 * 1e-3)
        }
        DataType::Timestamp(ArrowTimeUnit::Microsecond, _) => {
            collect::<TimestampMicrosecondType>(array, |v| v as f64 * 1e-6)
        }
        DataType::Timestamp(ArrowTimeUnit::Nanosecond, _) => {
            collect::<TimestampNanosecondType>(array, |v| v as f64 * 1e-9)
        }
        // Refused at open (`numeric`).
        _ => vec![f64::NAN; array.len()],
    }
}

impl TimedRows for TableRows {
    fn next_row(&mut self) -> Result<Option<(f64, Sample)>> {
        while self.next >= self.times.len() {
            if let Some(error) = self.failed.take() {
                return Err(error);
            }
            if !self.load()? {
                return Ok(None);
            }
        }
        let row = (self.times[self.next], self.samples[self.next]);
        self.next += 1;
        self.row += 1;
        Ok(Some(row))
    }

    fn position(&self) -> String {
        format!("row {}", self.row.saturating_sub(1))
    }
}

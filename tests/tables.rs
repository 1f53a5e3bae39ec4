//! Parquet and Arrow IPC recordings score like CSV ones: the same
//! collisions and answers, whatever the row groups, compression, column
//! names and number types; a null axis value is a dropped sample (its
//! window is rejected with the reason, as an empty CSV field), and a
//! missing or non-numeric column, or a null time, is a clear error. Every
//! file is written here with the Arrow project's own writers.

mod common;

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use common::bad_input::HEADER;
use common::cli::{answers, init_weights, score_input as score, stderr, stdout};
use rlcnn::pipeline::recording::Recording;

fn recording() -> Recording {
    let onsets: Vec<usize> = (0..6).map(|k| 800 + k * 1600).collect();
    common::synthetic_recording(10_500, &onsets, 21)
}

/// Columns `names` (time first): time as f64 seconds, axes as f64, with
/// `nulls` (sample, axis) left out.
fn batch(rec: &Recording, names: &[&str; 7], nulls: &[(usize, usize)]) -> RecordBatch {
    let time: ArrayRef = Arc::new(Float64Array::from_iter_values(
        (0..rec.len()).map(|i| i as f64 / rec.sample_rate_hz),
    ));
    let mut columns = vec![time];
    for a in 0..6 {
        columns.push(Arc::new(Float64Array::from_iter(
            (0..rec.len()).map(|i| (!nulls.contains(&(i, a))).then_some(rec.samples[i][a] as f64)),
        )) as ArrayRef);
    }
    let schema = Schema::new(
        names
            .iter()
            .map(|n| Field::new(*n, DataType::Float64, true))
            .collect::<Vec<_>>(),
    );
    RecordBatch::try_new(Arc::new(schema), columns).unwrap()
}

const NAMES: [&str; 7] = ["t", "ax", "ay", "az", "gx", "gy", "gz"];

fn write_parquet(path: &Path, batch: &RecordBatch, compression: parquet::basic::Compression) {
    let props = parquet::file::properties::WriterProperties::builder()
        .set_max_row_group_row_count(Some(1000))
        .set_compression(compression)
        .build();
    let file = std::fs::File::create(path).unwrap();
    let mut writer =
        parquet::arrow::ArrowWriter::try_new(file, batch.schema(), Some(props)).unwrap();
    writer.write(batch).unwrap();
    writer.close().unwrap();
}

fn write_ipc_file(path: &Path, batch: &RecordBatch) {
    let file = std::fs::File::create(path).unwrap();
    let mut writer = arrow_ipc::writer::FileWriter::try_new(file, &batch.schema()).unwrap();
    // In several batches, as a logger appends them.
    for start in (0..batch.num_rows()).step_by(2500) {
        writer
            .write(&batch.slice(start, 2500.min(batch.num_rows() - start)))
            .unwrap();
    }
    writer.finish().unwrap();
}

fn write_ipc_stream(path: &Path, batch: &RecordBatch) {
    let file = std::fs::File::create(path).unwrap();
    let mut writer = arrow_ipc::writer::StreamWriter::try_new(file, &batch.schema()).unwrap();
    writer.write(batch).unwrap();
    writer.finish().unwrap();
}

#[test]
fn parquet_and_arrow_recordings_score_like_the_same_samples_in_csv() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let csv = dir.path().join("rec.csv");
    std::fs::write(&csv, common::csv_of(&rec, HEADER)).unwrap();
    let want = score(&weights, &csv, &[]);
    assert!(want.status.success(), "{}", stderr(&want));
    let want = answers(&stdout(&want));
    assert_eq!(want.len(), 6);
    let b = batch(&rec, &NAMES, &[]);
    use parquet::basic::{Compression, ZstdLevel};
    let files = [
        ("snappy.parquet", 0),
        ("zstd.parquet", 1),
        ("plain.parquet", 2),
        ("rec.arrow", 3),
        ("rec.arrows", 4),
    ];
    for (name, kind) in files {
        let path = dir.path().join(name);
        match kind {
            0 => write_parquet(&path, &b, Compression::SNAPPY),
            1 => write_parquet(&path, &b, Compression::ZSTD(ZstdLevel::default())),
            2 => write_parquet(&path, &b, Compression::UNCOMPRESSED),
            3 => write_ipc_file(&path, &b),
            _ => write_ipc_stream(&path, &b),
        }
        let got = score(&weights, &path, &[]);
        assert!(got.status.success(), "{name}: {}", stderr(&got));
        assert_eq!(answers(&stdout(&got)), want, "{name}");
    }
}

#[test]
fn other_column_names_and_number_types_are_mapped() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    // Time as int64 nanoseconds, axes as float32, other names, an extra column.
    let names = [
        "stamp_ns", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z",
    ];
    let mut columns: Vec<ArrayRef> = vec![Arc::new(Int64Array::from_iter_values(
        (0..rec.len()).map(|i| (i as f64 / rec.sample_rate_hz * 1e9).round() as i64),
    ))];
    for a in 0..6 {
        columns.push(Arc::new(Float32Array::from_iter_values(
            rec.samples.iter().map(|s| s[a]),
        )));
    }
    columns.push(Arc::new(StringArray::from_iter_values(
        (0..rec.len()).map(|i| format!("frame {i}")),
    )));
    let mut fields: Vec<Field> = vec![Field::new(names[0], DataType::Int64, false)];
    fields.extend(
        names[1..]
            .iter()
            .map(|n| Field::new(*n, DataType::Float32, false)),
    );
    fields.push(Field::new("note", DataType::Utf8, false));
    let b = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).unwrap();
    let path = dir.path().join("mapped.parquet");
    write_parquet(&path, &b, parquet::basic::Compression::SNAPPY);
    let mapping = "t=stamp_ns,ax=acc_x,ay=acc_y,az=acc_z,gx=gyr_x,gy=gyr_y,gz=gyr_z";
    let o = score(
        &weights,
        &path,
        &["--columns", mapping, "--time-unit", "ns"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(answers(&stdout(&o)).len(), 6);
    // Without the mapping: the missing columns and what the file has.
    let o = score(&weights, &path, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o)
            .contains("missing column(s) t, ax, ay, az, gx, gy, gz; the file has: stamp_ns, acc_x"),
        "{}",
        stderr(&o)
    );
    // A text column named as an axis.
    let o = score(
        &weights,
        &path,
        &[
            "--columns",
            &mapping.replace("gyr_z", "note"),
            "--time-unit",
            "ns",
        ],
    );
    assert!(
        stderr(&o).contains("column \"note\" (gz) holds Utf8, expected numbers"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_null_axis_value_is_a_dropped_sample_and_a_null_time_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    // Inside the third collision's window.
    let b = batch(&rec, &NAMES, &[(800 + 2 * 1600 + 50, 4)]);
    let path = dir.path().join("dropped.parquet");
    write_parquet(&path, &b, parquet::basic::Compression::SNAPPY);
    let o = score(&weights, &path, &[]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let out = stdout(&o);
    assert_eq!(out.lines().count(), 7, "{out}");
    assert!(out.lines().nth(3).unwrap().contains("non-finite"), "{out}");
    // A null time.
    let time: ArrayRef = Arc::new(Float64Array::from_iter(
        (0..rec.len()).map(|i| (i != 6000).then_some(i as f64 / rec.sample_rate_hz)),
    ));
    let mut columns = vec![time];
    columns.extend((1..7).map(|k| b.column(k).clone()));
    let b = RecordBatch::try_new(b.schema(), columns).unwrap();
    let path = dir.path().join("no-time.arrow");
    write_ipc_file(&path, &b);
    let o = score(&weights, &path, &[]);
    assert!(
        stderr(&o).contains("row 6000, column \"t\": no time (null)"),
        "{}",
        stderr(&o)
    );
}

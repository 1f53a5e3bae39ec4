//! What `bad_input_onsets.rs` and `bad_input_onsets_inputs.rs` share:
//! recordings written as CSV, MCAP or Parquet with chosen time stamps, a
//! still quantized sensor, and `segment` / `score` runs read back.

// Each test file uses a part of these helpers.
#![allow(dead_code)]

use std::path::Path;
use std::process::Output;

use crate::common::bad_input::HEADER;
use crate::common::cli::{rlcnn, s, stderr, stdout};
use rlcnn::core::rng::SplitMix64;

pub type Sample = [f32; 6];
/// Sample number → the time stamp written for it.
pub type TimeText = Box<dyn Fn(usize) -> String>;
pub const RATE: f64 = 1500.0;

/// Writes `samples` as a CSV with sample `i` stamped `time_text(i)`, lines
/// ended by `eol`; returns the stamps written.
pub fn write_csv_with(
    path: &Path,
    samples: &[Sample],
    time_text: &dyn Fn(usize) -> String,
    prefix: &str,
    eol: &str,
) -> Vec<String> {
    let mut out = String::with_capacity(samples.len() * 64);
    out += prefix;
    out += HEADER;
    out += eol;
    let mut stamps = Vec::with_capacity(samples.len());
    for (i, v) in samples.iter().enumerate() {
        let t = time_text(i);
        out += &format!(
            "{t},{},{},{},{},{},{}{eol}",
            v[0], v[1], v[2], v[3], v[4], v[5]
        );
        stamps.push(t);
    }
    std::fs::write(path, out).unwrap();
    stamps
}

pub fn write_csv(
    path: &Path,
    samples: &[Sample],
    time_text: &dyn Fn(usize) -> String,
) -> Vec<String> {
    write_csv_with(path, samples, time_text, "", "\n")
}

/// Stamps i/1500 written with 6 decimals (the shipped samples' format), from `offset_s`.
pub fn rounded(offset_s: f64) -> impl Fn(usize) -> String {
    move |i| format!("{:.6}", offset_s + i as f64 / RATE)
}

/// The synthetic recording of the other tests: noise, and a damped burst at each onset.
pub fn noisy(samples: usize, onsets: &[usize], seed: u64) -> Vec<Sample> {
    crate::common::synthetic_recording(samples, onsets, seed).samples
}

/// One row of `segment`'s index.
#[derive(Debug, Clone)]
pub struct IndexRow {
    pub onset_sample: usize,
    pub onset_time_s: f64,
    pub status: String,
}

pub struct Run {
    pub output: Output,
    pub rows: Vec<IndexRow>,
}

impl Run {
    pub fn code(&self) -> Option<i32> {
        self.output.status.code()
    }
    pub fn err(&self) -> String {
        stderr(&self.output)
    }
}

/// `rlcnn segment INPUTS… EXTRA…` into `dir/NAME-windows.npy` and `dir/NAME-index.csv`.
pub fn segment(dir: &Path, name: &str, inputs: &[&Path], extra: &[&str]) -> Run {
    let windows = dir.join(format!("{name}-windows.npy"));
    let index = dir.join(format!("{name}-index.csv"));
    let mut args = vec!["segment"];
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend(["--output", s(&windows), "--index", s(&index)]);
    args.extend_from_slice(extra);
    let output = rlcnn(&args);
    let rows = if index.exists() {
        let mut reader = csv::Reader::from_path(&index).unwrap();
        reader
            .records()
            .map(|r| {
                let r = r.unwrap();
                IndexRow {
                    onset_sample: r[2].parse().unwrap(),
                    onset_time_s: r[3].parse().unwrap(),
                    status: r[4].to_string(),
                }
            })
            .collect()
    } else {
        Vec::new()
    };
    Run { output, rows }
}

/// `rlcnn score` with the small model on the CPU; the CSV rows as
/// (onset_sample, onset_time_s, reason).
pub fn score(
    weights: &Path,
    inputs: &[&Path],
    extra: &[&str],
) -> (Output, Vec<(usize, f64, String)>) {
    let mut args = vec!["score", "--weights", s(weights), "--backend", "cpu", "-q"];
    args.push("--input");
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend_from_slice(extra);
    let o = rlcnn(&args);
    let text = stdout(&o);
    let mut reader = csv::Reader::from_reader(text.as_bytes());
    let rows = reader
        .records()
        .filter_map(|r| r.ok())
        .map(|r| {
            (
                r[3].parse().unwrap(),
                r[4].parse().unwrap(),
                r[13].to_string(),
            )
        })
        .collect();
    (o, rows)
}

/// The recorded time of row `n` less the first, as the test computes it.
pub fn expected_time(stamps: &[String], n: usize) -> f64 {
    stamps[n].parse::<f64>().unwrap() - stamps[0].parse::<f64>().unwrap()
}

pub fn assert_found(rows: &[IndexRow], planted: &[usize]) {
    assert_eq!(rows.len(), planted.len(), "{rows:?}");
    for (row, &onset) in rows.iter().zip(planted) {
        assert!(
            row.onset_sample.abs_diff(onset) <= 3,
            "planted at {onset}: {row:?}"
        );
    }
}

/// MCAP with `stamps` as header stamps.
pub fn write_mcap(path: &Path, samples: &[Sample], stamps: &[f64]) {
    use rlcnn::pipeline::recording::encode_imu;
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = mcap::WriteOptions::new().create(file).unwrap();
    let schema = writer
        .add_schema("sensor_msgs/msg/Imu", "ros2msg", b"# Imu")
        .unwrap();
    let imu = writer
        .add_channel(schema, "/imu", "cdr", &Default::default())
        .unwrap();
    for (i, (sample, &stamp)) in samples.iter().zip(stamps).enumerate() {
        let log_time = (stamp * 1e9).round() as u64;
        let header = mcap::records::MessageHeader {
            channel_id: imu,
            sequence: i as u32,
            log_time,
            publish_time: log_time,
        };
        writer
            .write_to_known_channel(&header, &encode_imu(stamp, "imu", sample))
            .unwrap();
    }
    writer.finish().unwrap();
}

/// Parquet with time column `times` (f64 seconds), `None` a null time.
pub fn write_parquet(path: &Path, samples: &[Sample], times: &[Option<f64>]) {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch};
    use arrow_schema::{DataType, Field, Schema};
    use std::sync::Arc;
    let mut columns: Vec<ArrayRef> = vec![Arc::new(Float64Array::from(times.to_vec()))];
    for a in 0..6 {
        columns.push(Arc::new(Float64Array::from_iter_values(
            samples.iter().map(|v| v[a] as f64),
        )));
    }
    let schema = Schema::new(
        ["t", "ax", "ay", "az", "gx", "gy", "gz"]
            .iter()
            .map(|n| Field::new(*n, DataType::Float64, true))
            .collect::<Vec<_>>(),
    );
    let batch = RecordBatch::try_new(Arc::new(schema), columns).unwrap();
    let props = parquet::file::properties::WriterProperties::builder()
        .set_max_row_group_row_count(Some(4096))
        .build();
    let file = std::fs::File::create(path).unwrap();
    let mut writer =
        parquet::arrow::ArrowWriter::try_new(file, batch.schema(), Some(props)).unwrap();
    writer.write(&batch).unwrap();
    writer.close().unwrap();
}

/// The (sample, time) of each collision line `rlcnn monitor` printed.
pub fn monitor_collisions(out: &str) -> Vec<(usize, f64)> {
    out.lines()
        .filter_map(|l| {
            let rest = l.split("collision at sample ").nth(1)?;
            let (sample, rest) = rest.split_once(" (")?;
            let (time, _) = rest.split_once(" s)")?;
            Some((sample.parse().unwrap(), time.parse().unwrap()))
        })
        .collect()
}

/// A still sensor read through a quantizer of step `lsb`: constant readings
/// (`base`, rounded to the step), `flicker` of the samples one step off on
/// one acceleration axis.
pub fn still(samples: usize, base: Sample, lsb: f32, flicker: f64, seed: u64) -> Vec<Sample> {
    let q = |v: f32| (v / lsb).round() * lsb;
    let mut rng = SplitMix64::new(seed);
    (0..samples)
        .map(|_| {
            let mut s = base.map(q);
            if rng.uniform() < flicker {
                let axis = (rng.next_u64() % 3) as usize;
                let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                s[axis] = q(s[axis] + sign * lsb);
            }
            s
        })
        .collect()
}

/// Adds a collision (a damped 120 Hz burst of 3 m/s² on ax, 45 Hz on ay)
/// at `onset`, quantized to `lsb`.
pub fn hit(samples: &mut [Sample], onset: usize, lsb: f32) {
    for (t, s) in samples.iter_mut().enumerate().skip(onset).take(600) {
        let dt = (t - onset) as f64 / RATE;
        let env = 3.0 * (-dt / 0.03).exp();
        let x = env * (2.0 * std::f64::consts::PI * 120.0 * dt).sin();
        let y = 0.5 * env * (2.0 * std::f64::consts::PI * 45.0 * dt).sin();
        s[0] = ((s[0] + x as f32) / lsb).round() * lsb;
        s[1] = ((s[1] + y as f32) / lsb).round() * lsb;
    }
}

pub const AT_REST: Sample = [0.12, -0.05, 9.81, 0.001, -0.002, 0.0005];
/// 16 g, a common accelerometer's full scale.
pub const FULL_SCALE: f32 = 156.96;

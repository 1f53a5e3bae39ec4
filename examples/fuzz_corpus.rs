//! Writes the seed inputs of the fuzz targets (`fuzz/seeds/<target>/`) from
//! valid files, so the fuzzers start from inputs that reach deep code.
//!
//! `cargo run --example fuzz_corpus` (from the repository root).

use std::path::Path;

use rlcnn::core::model::Architecture;
use rlcnn::core::weights::{InitOptions, ModelWeights, StorageDtype};
use rlcnn::pipeline::recording::Recording;

fn write(target: &str, name: &str, bytes: &[u8]) -> Result<(), Box<dyn std::error::Error>> {
    let dir = Path::new("fuzz/seeds").join(target);
    std::fs::create_dir_all(&dir)?;
    std::fs::write(dir.join(name), bytes)?;
    Ok(())
}

fn npy_bytes(shape: &[u64], values: &[f32], f64: bool) -> Vec<u8> {
    fn write<T: npyz::Serialize + npyz::AutoSerialize>(
        shape: &[u64],
        values: impl Iterator<Item = T>,
    ) -> Vec<u8> {
        use npyz::WriterBuilder;
        let mut bytes = Vec::new();
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(shape)
            .writer(&mut bytes)
            .begin_nd()
            .expect("in memory");
        w.extend(values).expect("in memory");
        w.finish().expect("in memory");
        bytes
    }
    if f64 {
        write(shape, values.iter().map(|v| *v as f64))
    } else {
        write(shape, values.iter().copied())
    }
}

fn recording(samples: usize) -> Recording {
    let data = (0..samples)
        .map(|t| {
            let burst = if t >= samples / 2 {
                3.0 * (-((t - samples / 2) as f32) / 40.0).exp()
            } else {
                0.0
            };
            let wobble = ((t * 7919) % 13) as f32 * 0.003;
            [
                burst + wobble,
                wobble,
                9.81 - wobble,
                0.01,
                burst * 0.5,
                -0.02,
            ]
        })
        .collect();
    Recording {
        source: "seed".into(),
        sample_rate_hz: 1500.0,
        start_time_s: 0.0,
        samples: data,
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let windows: Vec<f32> = (0..2 * 2400).map(|i| (i % 97) as f32 * 0.01).collect();
    write(
        "npy_windows",
        "two-f32.npy",
        &npy_bytes(&[2, 400, 6], &windows, false),
    )?;
    write(
        "npy_windows",
        "two-f64.npy",
        &npy_bytes(&[2, 400, 6], &windows, true),
    )?;
    write(
        "npy_windows",
        "two-channels-first.npy",
        &npy_bytes(&[2, 6, 400], &windows, false),
    )?;
    write(
        "npy_windows",
        "none.npy",
        &npy_bytes(&[0, 400, 6], &[], false),
    )?;
    let rec = recording(700);
    let flat: Vec<f32> = rec.samples.iter().flatten().copied().collect();
    write(
        "npy_recording",
        "f32.npy",
        &npy_bytes(&[700, 6], &flat, false),
    )?;
    write(
        "npy_recording",
        "f64.npy",
        &npy_bytes(&[700, 6], &flat, true),
    )?;
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 400, 6), }";
    write("npy_header", "windows.txt", header.as_bytes())?;
    write(
        "npy_header",
        "v1-fortran.txt",
        b"{'descr': '>f8', 'fortran_order': True, 'shape': (7,), }",
    )?;
    let mut csv = String::from("t,ax,ay,az,gx,gy,gz\n");
    for (i, s) in rec.samples.iter().enumerate() {
        // A gap after row 400, a dropped sample, a NaN.
        let t = i as f64 / 1500.0 + if i >= 400 { 0.5 } else { 0.0 };
        let ax = match i {
            123 => String::new(),
            321 => "nan".into(),
            _ => s[0].to_string(),
        };
        csv += &format!("{t},{ax},{},{},{},{},{}\n", s[1], s[2], s[3], s[4], s[5]);
    }
    write("csv_recording", "gap-and-nan.csv", csv.as_bytes())?;
    let weights = ModelWeights::random(
        Architecture::Gru,
        InitOptions {
            seed: 1,
            randomize_statistics: false,
        },
    );
    let path = std::env::temp_dir().join("rlcnn-fuzz-seed.safetensors");
    weights.save(&path, StorageDtype::F16)?;
    write("safetensors", "gru-f16.safetensors", &std::fs::read(&path)?)?;
    std::fs::remove_file(&path)?;
    let meta: String = weights
        .metadata
        .to_map()
        .into_iter()
        .map(|(k, v)| format!("{k}={v}\n"))
        .collect();
    write("metadata", "gru.txt", meta.as_bytes())?;
    write(
        "columns_and_shard",
        "columns.txt",
        b"t=time,ax=acc_x,gz=gyro_z",
    )?;
    write("columns_and_shard", "shard.txt", b"3/8")?;
    println!("seeds written to fuzz/seeds/");
    Ok(())
}

#![no_main]
//! CSV recordings, every run read to its end, resampled when the rate allows.

use libfuzzer_sys::fuzz_target;
use rlcnn::pipeline::recording::{CsvFormat, CsvSource, SampleSource};

#[path = "common.rs"]
mod common;

fn drain(mut source: impl SampleSource) {
    let mut samples = Vec::new();
    loop {
        samples.clear();
        match source.read_chunk(61, &mut samples) {
            Ok(0) => match source.next_run() {
                Ok(Some(_)) => continue,
                _ => return,
            },
            Ok(_) => {}
            Err(_) => return,
        }
    }
}

fuzz_target!(|data: &[u8]| {
    common::with_file(data, ".csv", |path| {
        if let Ok(source) = CsvSource::open_with(path, &CsvFormat::default()) {
            drain(source);
        }
        if let Ok(source) = CsvSource::open_with(path, &CsvFormat::default()) {
            if let Ok(resampled) = rlcnn::pipeline::resample::Resampler::new(source, 1500.0) {
                drain(resampled);
            }
        }
    });
});

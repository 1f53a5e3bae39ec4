#![no_main]
//! NPY recordings, streamed through the segmenter as `score` does.

use libfuzzer_sys::fuzz_target;
use rlcnn::pipeline::recording::{NpySource, SampleSource};
use rlcnn::pipeline::segment::{DetectorParams, Segmenter};

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    common::with_file(data, ".npy", |path| {
        let Ok(mut source) = NpySource::open(path, 1500.0) else {
            return;
        };
        let params = DetectorParams {
            noise_block_samples: 400,
            baseline_samples: 16,
            ..DetectorParams::default()
        };
        let mut segmenter = Segmenter::new(params, 30).expect("valid parameters");
        let mut samples = Vec::new();
        loop {
            samples.clear();
            match source.read_chunk(97, &mut samples) {
                Ok(0) | Err(_) => break,
                Ok(_) => drop(segmenter.push(&samples)),
            }
        }
        let _ = segmenter.finish();
    });
});

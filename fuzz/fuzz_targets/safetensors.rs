#![no_main]
//! Weights files: loaded and validated, or an error naming the file.

use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    common::with_file(data, ".safetensors", |path| {
        let _ = rlcnn::ModelWeights::load(path);
    });
});

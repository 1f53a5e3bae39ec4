#![no_main]
//! The NPY header's Python-literal dict, parsed by rlcnn itself.

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = rlcnn::pipeline::npy::parse_header(text);
    }
});

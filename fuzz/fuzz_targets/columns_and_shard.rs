#![no_main]
//! `--columns` and `--shard` values.

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = rlcnn::pipeline::recording::CsvColumns::with_mapping(text);
        if let Ok(shard) = rlcnn::pipeline::recording::Shard::parse(text) {
            assert!(shard.index() >= 1 && shard.index() <= shard.count());
            let _ = shard.contains(std::path::Path::new(text));
        }
    }
});

#![no_main]
//! Pre-segmented windows: any file either reads whole or is an error.

use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

fuzz_target!(|data: &[u8]| {
    common::with_file(data, ".npy", |path| {
        for layout in [
            rlcnn::pipeline::input::Layout::SamplesFirst,
            rlcnn::pipeline::input::Layout::ChannelsFirst,
        ] {
            if let Ok(mut npy) = rlcnn::pipeline::input::NpyWindows::open_with_layout(path, layout) {
                while let Ok(chunk) = npy.next_chunk(3) {
                    if chunk.is_empty() {
                        break;
                    }
                }
            }
        }
    });
});

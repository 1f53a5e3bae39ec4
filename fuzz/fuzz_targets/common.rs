//! Writes the fuzzer's bytes to a file: rlcnn's parsers take paths (they
//! check the file's size against its header before reading).

use std::io::Write;

pub fn with_file(data: &[u8], suffix: &str, f: impl FnOnce(&std::path::Path)) {
    let mut file = tempfile::Builder::new()
        .suffix(suffix)
        .tempfile()
        .expect("a temporary file");
    file.write_all(data).expect("written");
    file.flush().expect("flushed");
    f(file.path());
}

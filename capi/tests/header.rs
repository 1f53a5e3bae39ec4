//! The committed C header is what cbindgen generates from the crate's source
//! now: CI fails when an entry point or type changed without the header.
//! `RLCNN_BLESS=1 cargo test -p rlcnn-capi --test header` rewrites it.

use std::path::Path;

#[test]
fn the_committed_header_is_what_cbindgen_generates() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).unwrap();
    let bindings = cbindgen::Builder::new()
        .with_crate(crate_dir)
        .with_config(config)
        .generate()
        .expect("cbindgen generates the header");
    let mut generated = Vec::new();
    bindings.write(&mut generated);
    let header = crate_dir.join("include").join("rlcnn.h");
    if std::env::var_os("RLCNN_BLESS").is_some_and(|v| v == "1") {
        std::fs::write(&header, &generated).unwrap();
    }
    let committed = std::fs::read(&header).unwrap_or_default();
    assert!(
        committed == generated,
        "{} is out of date with capi/src/lib.rs; regenerate it with \
         `RLCNN_BLESS=1 cargo test -p rlcnn-capi --test header` and commit it",
        header.display()
    );
    let text = String::from_utf8(generated).unwrap();
    for item in [
        "rlcnn_localizer_new",
        "rlcnn_localize",
        "rlcnn_monitor_push",
        "rlcnn_last_error",
        "RLCNN_STATUS_OK",
        "RLCNN_WINDOW_VALUES 2400",
    ] {
        assert!(text.contains(item), "{item} missing from the header");
    }
}

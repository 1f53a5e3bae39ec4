//! Running the `rlcnn` binary from the integration tests.

use std::path::Path;
use std::process::{Command, Output};

pub fn rlcnn(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(args)
        .output()
        .expect("run rlcnn")
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

//! Behaviour kept byte for byte: `rlcnn score` on committed inputs gives
//! exactly the committed CSV files in `tests/golden/` (made with the code
//! before the module layout changed, and kept since). A change of any
//! digit, column, row or reason fails here; a deliberate change of output
//! regenerates the files (the commands are in `tests/golden/README.md`).

use std::path::Path;
use std::process::Command;

const WEIGHTS: &str = "weights/rlcnn-case1.f16.safetensors";

/// Runs `rlcnn score` from the package root (the paths in the CSV's
/// `source` column are as given) and returns the CSV it wrote.
fn score(input: &str, backend: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("scores.csv");
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["score", "--weights", WEIGHTS, "--input", input, "--output"])
        .arg(&out)
        .args(backend)
        .output()
        .unwrap();
    // Window 3 of windows.npy holds a NaN: exit 3, a row with its reason.
    assert!(
        matches!(o.status.code(), Some(0 | 3)),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::read_to_string(out).unwrap()
}

fn golden(name: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn assert_same(got: &str, name: &str) {
    let want = golden(name);
    if got != want {
        let line = got
            .lines()
            .zip(want.lines())
            .position(|(g, w)| g != w)
            .unwrap_or(got.lines().count().min(want.lines().count()));
        panic!(
            "output differs from tests/golden/{name} from line {}:\n got: {:?}\nwant: {:?}",
            line + 1,
            got.lines().nth(line),
            want.lines().nth(line)
        );
    }
}

#[test]
fn shipped_samples_score_exactly_as_the_golden_file_on_the_reference() {
    assert_same(
        &score("weights/samples", &["--backend", "reference"]),
        "samples-reference.csv",
    );
}

#[test]
fn windows_with_a_rejection_score_exactly_as_the_golden_file_on_the_reference() {
    let got = score("tests/golden/windows.npy", &["--backend", "reference"]);
    assert!(got.contains("non-finite value"), "{got}");
    assert_same(&got, "windows-reference.csv");
}

// The portable CPU kernels are plain Rust without target features on
// x86-64, so their rounding is the same on every x86-64 machine (on aarch64
// the portable path is NEON code and rounds otherwise).
#[cfg(target_arch = "x86_64")]
#[test]
fn the_portable_cpu_backend_scores_exactly_as_the_golden_files() {
    let cpu = ["--backend", "cpu", "--cpu-isa", "portable"];
    assert_same(&score("weights/samples", &cpu), "samples-cpu-portable.csv");
    assert_same(
        &score("tests/golden/windows.npy", &cpu),
        "windows-cpu-portable.csv",
    );
}

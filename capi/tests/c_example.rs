//! `examples/c/controller.c` and `capi/tests/smoke.cpp`, compiled with the
//! system's C and C++ compilers against the generated header and
//! `librlcnn_c.so`, run on the shipped weights and sample recordings: the C
//! controller prints, per collision, the onset and region the Rust
//! library's monitor finds (what `rlcnn monitor` prints), to the last digit.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use rlcnn::monitor::Execution;
use rlcnn::{CollisionMonitor, Localizer, ModelWeights, MonitorEvent, MonitorOptions};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Where cargo put librlcnn_c.so for this test build: beside the test
/// executable, in `deps/` (a `cargo test` builds every crate type of the
/// library there, fresh, and copies none of them up to the profile folder).
fn library_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().to_path_buf();
    assert!(
        dir.join("librlcnn_c.so").exists(),
        "no librlcnn_c.so in {}: build it with `cargo build -p rlcnn-capi` (same profile)",
        dir.display()
    );
    dir
}

/// A compiled program to run: cargo's LD_LIBRARY_PATH is dropped, so the
/// library found is the one the program's rpath names, this build's.
fn program(path: &Path) -> Command {
    let mut command = Command::new(path);
    command.env_remove("LD_LIBRARY_PATH");
    command
}

fn compile(compiler: &str, source: &Path, out: &Path, extra: &[&str]) {
    let lib = library_dir();
    let o = Command::new(compiler)
        .args(extra)
        .arg("-Wall")
        .arg("-Wextra")
        .arg("-Werror")
        .arg(source)
        .arg("-I")
        .arg(repo().join("capi/include"))
        .arg("-L")
        .arg(&lib)
        .arg("-lrlcnn_c")
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-o")
        .arg(out)
        .output()
        .unwrap_or_else(|e| {
            panic!("{compiler} not found ({e}): install a C/C++ compiler (Debian: build-essential)")
        });
    assert!(
        o.status.success(),
        "{compiler} {}: {}",
        source.display(),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// What the library's monitor reports for a CSV recording, in the C
/// example's format.
fn expected_lines(localizer: &Arc<Localizer>, csv: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(csv).unwrap();
    let samples: Vec<[f32; 6]> = text
        .lines()
        .skip(1)
        .map(|line| {
            let v: Vec<f32> = line
                .split(',')
                .skip(1)
                .map(|x| x.parse().unwrap())
                .collect();
            v.try_into().unwrap()
        })
        .collect();
    let options = MonitorOptions {
        execution: Execution::Inline,
        ..MonitorOptions::default()
    };
    let mut monitor = CollisionMonitor::new(localizer.clone(), options).unwrap();
    let mut events = Vec::new();
    for chunk in samples.chunks(15) {
        monitor.push(chunk, &mut events);
    }
    monitor.end_stream(std::time::Duration::from_secs(10), &mut events);
    events
        .iter()
        .filter_map(MonitorEvent::collision)
        .map(|c| match &c.answer {
            Ok(l) => format!(
                "collision at sample {}: R{} p={:.3}",
                c.onset_sample,
                l.region.number(),
                l.p_region
            ),
            Err(r) => format!("collision at sample {}: rejected ({r:?})", c.onset_sample),
        })
        .collect()
}

#[test]
fn the_c_controller_prints_what_the_library_finds_on_every_sample_recording() {
    let dir = tempfile::tempdir().unwrap();
    let controller = dir.path().join("controller");
    compile(
        "cc",
        &repo().join("examples/c/controller.c"),
        &controller,
        &["-std=c99"],
    );
    let weights = repo().join("weights/rlcnn-case1.f16.safetensors");
    let localizer =
        Arc::new(Localizer::cpu(Arc::new(ModelWeights::load(&weights).unwrap())).unwrap());
    let mut recordings: Vec<PathBuf> = std::fs::read_dir(repo().join("weights/samples"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "csv"))
        .collect();
    recordings.sort();
    assert_eq!(recordings.len(), 8, "the 8 shipped sample recordings");
    for csv in &recordings {
        let o = program(&controller)
            .arg(&weights)
            .arg(csv)
            .output()
            .unwrap();
        let stdout = String::from_utf8(o.stdout).unwrap();
        assert!(
            o.status.success(),
            "{}: {stdout}{}",
            csv.display(),
            String::from_utf8_lossy(&o.stderr)
        );
        let got: Vec<&str> = stdout.lines().collect();
        let want = expected_lines(&localizer, csv);
        assert_eq!(got, want, "{}", csv.display());
        assert_eq!(got.len(), 1, "one collision in {}", csv.display());
    }
    // A file that is not weights: rlcnn's message, exit 1.
    let o = program(&controller)
        .arg(&recordings[0])
        .arg(&recordings[0])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.starts_with("loading the weights: ") && stderr.contains("p01-t000.csv"),
        "{stderr}"
    );
}

#[test]
fn the_header_serves_cpp_and_errors_carry_their_message() {
    let dir = tempfile::tempdir().unwrap();
    let smoke = dir.path().join("smoke");
    compile(
        "c++",
        &repo().join("capi/tests/smoke.cpp"),
        &smoke,
        &["-std=c++17"],
    );
    let o = program(&smoke)
        .arg(repo().join("weights/rlcnn-case1.f16.safetensors"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}");
    assert!(
        stdout.contains("bad option: options.backend is 42; expected an RlcnnBackend"),
        "{stdout}"
    );
    assert!(
        stdout.contains("window 1 rejected at sample 116 axis 4"),
        "{stdout}"
    );
}

//! The GPU path when the machine has no GPU, end to end: a software adapter
//! is named in a warning, the kernel pick says it is running, how long it
//! may take and where it caches, its time is in the summary, a damaged or
//! unwritable cache is repaired or reported (never re-measured silently on
//! every run), and adapter requests that name nothing fail clearly (the
//! numbered cases of this file in docs/src/bad-input.md, "GPU adapter and
//! kernel choice").
//!
//! The runs use the machine's default adapter: lavapipe, a software
//! adapter, wherever the GPU tests run without a GPU.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::bad_input::*;
use common::cli::{s, stderr};

fn windows_input(dir: &Path, n: usize) -> PathBuf {
    let input = dir.join("w.npy");
    rlcnn::pipeline::input::write_npy_windows(&input, &common::random_windows(n, 71)).unwrap();
    input
}

/// `rlcnn score` on the GPU backend with the kernel cache in `cache` (or
/// with the variables naming a cache folder removed when `None`), a
/// private XDG_RUNTIME_DIR unless `runtime_dir` is false.
fn score_gpu(weights: &Path, input: &Path, cache: Option<&Path>, extra: &[&str]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_rlcnn"));
    cmd.args(["score", "--weights", s(weights), "--input", s(input)])
        .args([
            "--backend",
            "gpu",
            "--max-batch",
            "16",
            "--output",
            s(&input.with_extension("csv")),
        ])
        .args(extra);
    match cache {
        Some(dir) => cmd.env("RLCNN_CACHE_DIR", dir),
        None => cmd
            .env_remove("RLCNN_CACHE_DIR")
            .env_remove("XDG_CACHE_HOME")
            .env_remove("HOME"),
    };
    cmd.output().expect("run rlcnn")
}

/// The cache entries (`kernels-*.json`) in `dir`.
fn entries(dir: &Path) -> Vec<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.path()).collect())
        .unwrap_or_default();
    found.retain(|p| {
        p.file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("kernels-") && n.ends_with(".json"))
    });
    found.sort();
    found
}

fn chosen(entry: &Path) -> String {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(entry).unwrap()).unwrap();
    json["chosen"].as_str().unwrap().to_string()
}

const MEASURING: &str = "choosing GPU kernels";

fn assert_no_error_line(o: &Output) {
    let err = stderr(o);
    assert!(
        !err.lines().any(|l| l.to_lowercase().starts_with("error")),
        "a successful run printed an error line:\n{err}"
    );
}

#[test]
fn case1_a_software_adapter_is_named_and_the_kernel_pick_says_what_it_does() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 3);
    let cache = dir.path().join("cache");
    let summary = dir.path().join("summary.json");
    // No XDG_RUNTIME_DIR: the Wayland client library wgpu's GL backend
    // probes would print "error: XDG_RUNTIME_DIR is invalid …".
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_rlcnn"));
    cmd.args(["score", "--weights", s(&weights), "--input", s(&input)])
        .args([
            "--backend",
            "gpu",
            "--max-batch",
            "16",
            "--output",
            s(&input.with_extension("csv")),
        ])
        .args(["--summary-json", s(&summary)])
        // lavapipe (Vulkan) or llvmpipe (GL): a software adapter even on a
        // machine with a GPU.
        .args(["--adapter", "llvmpipe"])
        .env("RLCNN_CACHE_DIR", &cache)
        .env_remove("XDG_RUNTIME_DIR");
    let o = cmd.output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("warning: running on llvmpipe"), "{err}");
    assert!(err.contains("software adapter"), "{err}");
    assert!(err.contains(MEASURING), "{err}");
    assert!(err.contains(s(&cache)), "the cache folder is named: {err}");
    assert!(
        err.contains("choosing GPU kernels)"),
        "the summary counts the pick: {err}"
    );
    assert_no_error_line(&o);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(json["kernel_pick"]["from_cache"], false);
    assert!(json["kernel_pick"]["seconds"].as_f64().unwrap() > 0.0);
    // The second run reads the cache: no measuring, nothing to count.
    let o = score_gpu(
        &weights,
        &input,
        Some(&cache),
        &["--summary-json", s(&summary), "--adapter", "llvmpipe"],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stderr(&o).contains(MEASURING), "{}", stderr(&o));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(json["kernel_pick"]["from_cache"], true);
    // The runs left no temporary file in the cache.
    assert_eq!(std::fs::read_dir(&cache).unwrap().count(), 1);
}

#[test]
fn case2_a_damaged_cache_entry_is_measured_once_more_and_replaced() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let cache = dir.path().join("cache");
    let o = score_gpu(&weights, &input, Some(&cache), &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let entry = entries(&cache).pop().expect("a cache entry");
    let good = std::fs::read_to_string(&entry).unwrap();
    let edited = good.replace(&format!("\"{}\"", chosen(&entry)), "\"fastest-please\"");
    let truncated = good[..good.len() / 2].to_string();
    for (what, damaged) in [
        ("an edited chosen value", edited),
        ("truncated JSON", truncated),
        ("an empty file", String::new()),
    ] {
        std::fs::write(&entry, damaged).unwrap();
        let o = score_gpu(&weights, &input, Some(&cache), &[]);
        assert_eq!(o.status.code(), Some(0), "{what}: {}", stderr(&o));
        assert!(stderr(&o).contains("replace it"), "{what}: {}", stderr(&o));
        let variant = chosen(&entry);
        assert!(
            rlcnn::backend::gpu::params::KernelVariant::from_name(&variant).is_some(),
            "{what}: the entry was replaced by a valid one, not {variant:?}"
        );
        // Repaired: the next run starts from the cache.
        let o = score_gpu(&weights, &input, Some(&cache), &[]);
        assert_eq!(o.status.code(), Some(0), "{what}: {}", stderr(&o));
        assert!(!stderr(&o).contains(MEASURING), "{what}: {}", stderr(&o));
    }
}

#[test]
fn case3_a_cache_that_cannot_be_used_or_written_warns_and_the_run_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    // The entry is a folder.
    let cache = dir.path().join("cache");
    let o = score_gpu(&weights, &input, Some(&cache), &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let entry = entries(&cache).pop().expect("a cache entry");
    std::fs::remove_file(&entry).unwrap();
    std::fs::create_dir(&entry).unwrap();
    let o = score_gpu(&weights, &input, Some(&cache), &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("is a folder"), "{}", stderr(&o));
    assert!(stderr(&o).contains("warning: "), "{}", stderr(&o));
    assert!(entry.is_dir(), "a folder is never removed");
    // The cache folder cannot be made (its parent is a file; root too).
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let unwritable = file.join("cache");
    let o = score_gpu(&weights, &input, Some(&unwritable), &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("cannot be cached"), "{}", stderr(&o));
    // No folder named at all (HOME unset).
    let o = score_gpu(&weights, &input, None, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("no cache folder"), "{}", stderr(&o));
}

#[test]
fn case4_two_first_runs_at_once_agree_on_one_entry() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let cache = dir.path().join("cache");
    let runs: Vec<_> = (0..2)
        .map(|_| {
            let (w, i, c) = (weights.clone(), input.clone(), cache.clone());
            std::thread::spawn(move || score_gpu(&w, &i, Some(&c), &[]))
        })
        .collect();
    for run in runs {
        let o = run.join().unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        assert!(
            !stderr(&o).contains("warning: the kernel"),
            "{}",
            stderr(&o)
        );
    }
    let found = entries(&cache);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(rlcnn::backend::gpu::params::KernelVariant::from_name(&chosen(&found[0])).is_some());
    assert_eq!(
        std::fs::read_dir(&cache).unwrap().count(),
        1,
        "no temporary file left"
    );
}

#[test]
fn case5_an_adapter_request_that_names_nothing_lists_what_there_is() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let cache = dir.path().join("cache");
    for (extra, needle) in [
        (["--adapter", "no-such-gpu"], "no adapter name contains"),
        (["--adapter-index", "99"], "no adapter at index 99"),
    ] {
        let o = score_gpu(&weights, &input, Some(&cache), &extra);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains(needle), "{}", stderr(&o));
        assert!(
            stderr(&o).contains("found"),
            "the adapters are listed: {}",
            stderr(&o)
        );
    }
}

#[test]
fn case6_with_no_vulkan_driver_the_gl_fallback_is_named_or_the_error_says_how_to_get_one() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let cache = dir.path().join("cache");
    let nowhere = dir.path().join("no-such-driver.json");
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(["score", "--weights", s(&weights), "--input", s(&input)])
        .args([
            "--backend",
            "gpu",
            "--max-batch",
            "16",
            "--output",
            s(&input.with_extension("csv")),
        ])
        .env("RLCNN_CACHE_DIR", &cache)
        .env("VK_ICD_FILENAMES", &nowhere)
        .env("VK_DRIVER_FILES", &nowhere)
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let err = stderr(&o);
    match o.status.code() {
        // Mesa's OpenGL (llvmpipe) is installed: it runs, said so.
        Some(0) => {
            assert!(err.contains("(Gl, "), "an OpenGL adapter runs it: {err}");
            // Mesa's llvmpipe (a machine with a GPU may have its own GL).
            if err.contains("(Gl, Cpu") {
                assert!(err.contains("warning: running on llvmpipe"), "{err}");
            }
            assert!(err.contains(MEASURING), "{err}");
            assert!(err.contains("choosing GPU kernels)"), "{err}");
            assert_no_error_line(&o);
        }
        // Nothing at all: the error says how to get an adapter.
        Some(1) => assert!(err.contains("mesa-vulkan-drivers"), "{err}"),
        other => panic!("exit {other:?}: {err}"),
    }
}

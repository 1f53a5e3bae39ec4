//! How outputs are written, end to end: devices, FIFOs and symbolic links
//! as outputs, kept permissions, signals, and awkward output paths (the
//! numbered cases of this file in docs/src/bad-input.md, "Outputs, signals").

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::bad_input::*;
use common::cli::{rlcnn, s, stderr, stdout};

/// Pre-segmented windows to score (the fastest input).
fn windows_input(dir: &Path, n: usize) -> PathBuf {
    let input = dir.join("w.npy");
    rlcnn::pipeline::input::write_npy_windows(&input, &common::random_windows(n, 61)).unwrap();
    input
}

#[cfg(unix)]
fn file_kind(path: &Path) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let Ok(m) = std::fs::symlink_metadata(path) else {
        return "missing";
    };
    let t = m.file_type();
    if t.is_symlink() {
        "symlink"
    } else if t.is_char_device() {
        "char device"
    } else if t.is_fifo() {
        "fifo"
    } else if t.is_file() {
        "file"
    } else {
        "other"
    }
}

/// A character device inside `dir` (`mknod c MAJOR MINOR`) where the
/// process may make one (root), else the system's own (`/dev/null`,
/// `/dev/full`), which a correct rlcnn leaves as it is either way.
#[cfg(target_os = "linux")]
fn char_device(dir: &Path, name: &str, minor: u32, system: &str) -> PathBuf {
    use std::ffi::CString;
    let path = dir.join(name);
    let c = CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path; mknod only creates a file.
    let made = unsafe { libc::mknod(c.as_ptr(), libc::S_IFCHR | 0o666, libc::makedev(1, minor)) };
    if made == 0 {
        path
    } else {
        PathBuf::from(system)
    }
}

#[cfg(target_os = "linux")]
fn fifo(dir: &Path, name: &str) -> PathBuf {
    use std::ffi::CString;
    let path = dir.join(name);
    let c = CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo");
    path
}

/// Reads a FIFO to its end on a thread (opening it waits for the writer).
#[cfg(target_os = "linux")]
fn drain(path: &Path) -> std::thread::JoinHandle<Vec<u8>> {
    let path = path.to_path_buf();
    std::thread::spawn(move || std::fs::read(path).unwrap())
}

#[test]
#[cfg(target_os = "linux")]
fn case1_an_output_onto_a_character_device_writes_into_it_and_leaves_it_a_device() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 4);
    let null = char_device(dir.path(), "null", 3, "/dev/null");
    let o = score_cpu(
        &weights,
        &[
            "--input",
            s(&input),
            "--output",
            s(&null),
            "--summary-json",
            s(&null),
        ],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(file_kind(&null), "char device");
    // The NPY streams into a device it can seek in (the count patched at the end).
    let o = score_cpu(
        &weights,
        &[
            "--input",
            s(&input),
            "--output",
            s(&null),
            "--format",
            "npy",
        ],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(file_kind(&null), "char device");
    // `segment` and `merge` write through the same code.
    let rec = dir.path().join("rec.csv");
    write_recording(&rec, 3000, &[800, 2000], 62);
    let o = rlcnn(&[
        "segment",
        s(&rec),
        "--output",
        s(&null),
        "--index",
        s(&null),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(file_kind(&null), "char device");
    let part = dir.path().join("part1.csv");
    let o = score_cpu(
        &weights,
        &["--input", s(&input), "--shard", "1/1", "--output", s(&part)],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let o = rlcnn(&["merge", s(&part), "--output", s(&null)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(file_kind(&null), "char device");
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
#[cfg(target_os = "linux")]
fn case2_an_output_onto_a_fifo_streams_into_it() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 5);
    let reference = dir.path().join("scores.csv");
    let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&reference)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for format in ["csv", "npy"] {
        let pipe = fifo(dir.path(), &format!("rows-{format}"));
        let reader = drain(&pipe);
        let o = score_cpu(
            &weights,
            &[
                "--input",
                s(&input),
                "--output",
                s(&pipe),
                "--format",
                format,
            ],
        );
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        // Checked first: a FIFO replaced by a file would leave the reader waiting.
        assert_eq!(file_kind(&pipe), "fifo");
        let got = reader.join().unwrap();
        if format == "csv" {
            assert_eq!(got, std::fs::read(&reference).unwrap());
        } else {
            // A FIFO cannot seek: the NPY is held and written whole at the end.
            let npy = npyz::NpyFile::new(&got[..]).unwrap();
            assert_eq!(npy.shape(), &[5, 6]);
        }
    }
    // A summary into a FIFO too.
    let pipe = fifo(dir.path(), "summary");
    let reader = drain(&pipe);
    let o = score_cpu(
        &weights,
        &["--input", s(&input), "--summary-json", s(&pipe)],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(file_kind(&pipe), "fifo");
    let summary: serde_json::Value = serde_json::from_slice(&reader.join().unwrap()).unwrap();
    assert_eq!(summary["windows"], 5);
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
#[cfg(unix)]
fn case3_symbolic_links_are_followed_to_what_they_name_and_a_dangling_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 3);
    // A link to this process's standard output: the rows come out there.
    let to_stdout = dir.path().join("to-stdout");
    std::os::unix::fs::symlink("/proc/self/fd/1", &to_stdout).unwrap();
    let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&to_stdout)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(
        stdout(&o).lines().count(),
        4,
        "header and 3 rows: {}",
        stdout(&o)
    );
    assert_eq!(file_kind(&to_stdout), "symlink");
    // A link to a file: the file is replaced, the link stays a link to it.
    let real = dir.path().join("real.csv");
    std::fs::write(&real, "old\n").unwrap();
    let link = dir.path().join("link.csv");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&link)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(file_kind(&link), "symlink");
    assert_eq!(std::fs::read_to_string(&real).unwrap().lines().count(), 4);
    // A link to nothing is refused before any work, and nothing is created.
    let dangling = dir.path().join("dangling.csv");
    let nowhere = dir.path().join("nowhere.csv");
    std::os::unix::fs::symlink(&nowhere, &dangling).unwrap();
    let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&dangling)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("symbolic link"), "{}", stderr(&o));
    assert!(!nowhere.exists());
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
#[cfg(unix)]
fn case4_a_replaced_output_keeps_its_permissions() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    for mode in [0o600, 0o640, 0o444] {
        let out = dir.path().join(format!("scores-{mode:o}.csv"));
        std::fs::write(&out, "old\n").unwrap();
        std::fs::set_permissions(&out, std::fs::Permissions::from_mode(mode)).unwrap();
        let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&out)]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let now = std::fs::metadata(&out).unwrap().permissions().mode() & 0o7777;
        assert_eq!(now, mode, "mode of {}", out.display());
        assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 3);
    }
}

/// Waits until `dir` holds a non-empty hidden temporary file (rows are
/// being written), or panics after a minute.
fn wait_for_rows_in_a_temporary_file(dir: &Path, child: &mut std::process::Child) {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let writing = hidden_files(dir).iter().any(|n| {
            n.ends_with(".partial") && std::fs::metadata(dir.join(n)).is_ok_and(|m| m.len() > 0)
        });
        if writing {
            return;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended ({status}) before it was signalled");
        }
        assert!(
            Instant::now() < deadline,
            "no rows were written within a minute"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// `score` on the f64 reference one window a batch (slow enough to be
/// signalled while it writes rows) into `out`, stderr captured.
fn reference_score_one_window_a_batch(weights: &Path, input: &Path, out: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_rlcnn"));
    cmd.args(["score", "--weights", s(weights), "--input", s(input)])
        .args(["--backend", "reference", "--batch-size", "1", "-q"])
        .args(["--output", s(out)])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    cmd
}

#[test]
#[cfg(target_os = "linux")]
fn case5_sigint_and_sigterm_remove_the_temporary_file_and_keep_the_earlier_output() {
    use std::os::unix::process::{CommandExt, ExitStatusExt};
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    // Slow enough on the f64 reference to be signalled while writing rows.
    let input = windows_input(dir.path(), 3000);
    let out = dir.path().join("scores.csv");
    for signal in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        std::fs::write(&out, "an earlier run's scores\n").unwrap();
        let mut cmd = reference_score_one_window_a_batch(&weights, &input, &out);
        // rlcnn keeps an ignored signal ignored (src/cli/process.rs, the
        // test below), and a test run may inherit some ignored: SIGINT in a
        // non-interactive shell's background job, SIGHUP under nohup. The
        // child starts with the three at their defaults, however the tests
        // were started.
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                for signal in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
                    libc::signal(signal, libc::SIG_DFL);
                }
                Ok(())
            });
        }
        let mut child = cmd.spawn().unwrap();
        wait_for_rows_in_a_temporary_file(dir.path(), &mut child);
        // SAFETY: signals a child process of this test.
        assert_eq!(unsafe { libc::kill(child.id() as i32, signal) }, 0);
        let o = child.wait_with_output().unwrap();
        assert_eq!(
            o.status.signal(),
            Some(signal),
            "{:?} {}",
            o.status,
            stderr(&o)
        );
        assert_eq!(
            hidden_files(dir.path()),
            Vec::<String>::new(),
            "signal {signal} left a temporary file"
        );
        assert_eq!(
            std::fs::read_to_string(&out).unwrap(),
            "an earlier run's scores\n"
        );
    }
}

#[test]
#[cfg(target_os = "linux")]
fn case6_a_full_device_is_an_error_naming_the_output() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 3);
    let full = char_device(dir.path(), "full", 7, "/dev/full");
    let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&full)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains(s(&full)), "{}", stderr(&o));
    assert!(stderr(&o).contains("No space left"), "{}", stderr(&o));
    assert_eq!(file_kind(&full), "char device");
}

#[test]
fn case7_an_output_path_ending_in_a_slash_is_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let existing = dir.path().join("existing.csv");
    std::fs::write(&existing, "old\n").unwrap();
    for out in [
        format!("{}/", dir.path().join("new.csv").display()),
        format!("{}/", existing.display()),
    ] {
        let o = score_cpu(&weights, &["--input", s(&input), "--output", &out]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains("ends in a slash"), "{}", stderr(&o));
    }
    assert!(!dir.path().join("new.csv").exists());
    assert_eq!(std::fs::read_to_string(&existing).unwrap(), "old\n");
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
#[cfg(target_os = "linux")]
fn case8_the_summary_and_the_rows_share_a_file_only_when_it_is_a_device() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let out = dir.path().join("scores.csv");
    let o = score_cpu(
        &weights,
        &[
            "--input",
            s(&input),
            "--output",
            s(&out),
            "--summary-json",
            s(&out),
        ],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("two outputs cannot share a file"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
    let null = char_device(dir.path(), "null", 3, "/dev/null");
    let o = score_cpu(
        &weights,
        &[
            "--input",
            s(&input),
            "--output",
            s(&null),
            "--summary-json",
            s(&null),
        ],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(file_kind(&null), "char device");
}

#[test]
fn case9_a_file_name_of_250_bytes_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let out = dir.path().join(format!("{}.csv", "s".repeat(246)));
    let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 3);
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
#[cfg(unix)]
fn case10_a_socket_or_an_unwritable_place_is_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let socket = dir.path().join("sock");
    let _listener = std::os::unix::net::UnixListener::bind(&socket).unwrap();
    let o = score_cpu(&weights, &["--input", s(&input), "--output", s(&socket)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("is a socket"), "{}", stderr(&o));
    // /proc takes no new files, whoever runs the test (root included).
    let o = score_cpu(
        &weights,
        &["--input", s(&input), "--output", "/proc/rlcnn-scores.csv"],
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("/proc"), "{}", stderr(&o));
}

#[test]
#[cfg(target_os = "linux")]
fn case11_segment_refuses_windows_into_a_fifo_and_a_shard_into_a_device_has_no_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let rec = dir.path().join("rec.csv");
    write_recording(&rec, 3000, &[800], 63);
    let pipe = fifo(dir.path(), "windows");
    // Opening the FIFO waits for a reader: give it one that reads nothing.
    let reader = drain(&pipe);
    let index = dir.path().join("index.csv");
    let o = rlcnn(&[
        "segment",
        s(&rec),
        "--output",
        s(&pipe),
        "--index",
        s(&index),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("seek"), "{}", stderr(&o));
    assert_eq!(file_kind(&pipe), "fifo");
    assert!(reader.join().unwrap().is_empty());
    assert!(!index.exists());
    let null = char_device(dir.path(), "null", 3, "/dev/null");
    let input = windows_input(dir.path(), 2);
    let o = score_cpu(
        &weights,
        &["--input", s(&input), "--shard", "1/2", "--output", s(&null)],
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let manifest = rlcnn::pipeline::merge::manifest_path(&null);
    assert!(!manifest.exists(), "{} was written", manifest.display());
}

#[test]
#[cfg(unix)]
fn case12_a_reader_that_goes_away_ends_the_run_quietly_by_sigpipe() {
    use std::io::Read;
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    // Far more rows than a pipe's buffer holds, so the run is still writing.
    let input = windows_input(dir.path(), 3000);
    for output in [None, Some("/dev/stdout")] {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_rlcnn"));
        cmd.args(["score", "--weights", s(&weights), "--input", s(&input)])
            .args(["--backend", "cpu", "-q"]);
        if let Some(out) = output {
            cmd.args(["--output", out]);
        }
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut head = [0u8; 16];
        child.stdout.take().unwrap().read_exact(&mut head).unwrap();
        // The read end is dropped here, as `| head -c 16` does.
        let o = child.wait_with_output().unwrap();
        assert_eq!(o.status.signal(), Some(libc::SIGPIPE), "{:?}", o.status);
        assert_eq!(stderr(&o), "", "no error line for a reader that left");
    }
}

#[test]
#[cfg(unix)]
fn case13_output_dash_is_standard_output() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 3);
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(["score", "--weights", s(&weights), "--input", s(&input)])
        .args([
            "--backend",
            "cpu",
            "-q",
            "--output",
            "-",
            "--summary-json",
            "-",
        ])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.starts_with("index,source"), "{out}");
    assert!(
        out.contains("\"windows\": 3"),
        "the summary follows the rows: {out}"
    );
    assert!(!dir.path().join("-").exists(), "no file named -");
}

#[test]
#[cfg(unix)]
fn case14_dev_stdout_onto_a_file_opened_for_appending_appends() {
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 2);
    let log = dir.path().join("log.csv");
    std::fs::write(&log, "earlier lines\n").unwrap();
    let appending = std::fs::OpenOptions::new().append(true).open(&log).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_rlcnn"))
        .args(["score", "--weights", s(&weights), "--input", s(&input)])
        .args(["--backend", "cpu", "-q", "--output", "/dev/stdout"])
        .stdout(appending)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.starts_with("earlier lines\nindex,source"), "{text}");
    assert_eq!(text.lines().count(), 4, "{text}");
    assert!(
        hidden_files(dir.path()).is_empty(),
        "{:?}",
        hidden_files(dir.path())
    );
}

#[test]
#[cfg(target_os = "linux")]
fn case15_a_run_started_with_sighup_ignored_as_by_nohup_goes_on_after_a_hangup() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let weights = gru_weights(dir.path());
    let input = windows_input(dir.path(), 300);
    let out = dir.path().join("scores.csv");
    let mut cmd = reference_score_one_window_a_batch(&weights, &input, &out);
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGHUP, libc::SIG_IGN);
            Ok(())
        });
    }
    let mut child = cmd.spawn().unwrap();
    wait_for_rows_in_a_temporary_file(dir.path(), &mut child);
    // SAFETY: signals a child process of this test.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGHUP) }, 0);
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{:?} {}", o.status, stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 301);
}

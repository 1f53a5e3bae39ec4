//! What the `rlcnn` process sets up before any command runs: a private
//! runtime folder where `XDG_RUNTIME_DIR` names none, and the removal of
//! temporary files when a signal ends the run.

use std::path::{Path, PathBuf};

/// A private `XDG_RUNTIME_DIR` (mode 0700) when the environment has no
/// usable one, removed when dropped. wgpu's OpenGL backend asks the
/// Wayland client library whether a display exists, and that library
/// prints "error: XDG_RUNTIME_DIR is invalid or not set in the environment"
/// when the variable is unset or not an absolute path: an "error" line from
/// a run that succeeds. Set here, before any thread or wgpu instance exists.
pub fn private_runtime_dir() -> Option<tempfile::TempDir> {
    let usable = std::env::var_os("XDG_RUNTIME_DIR")
        .map(PathBuf::from)
        .is_some_and(|dir| dir.is_absolute() && dir.is_dir());
    if usable {
        return None;
    }
    // tempfile creates folders owner-only (0700) on Unix.
    let dir = tempfile::Builder::new()
        .prefix("rlcnn-runtime-")
        .tempdir()
        .ok()?;
    // SAFETY (of the call, which is safe in this edition): the process has
    // one thread here, so nothing reads the environment meanwhile.
    std::env::set_var("XDG_RUNTIME_DIR", dir.path());
    Some(dir)
}

/// On SIGINT, SIGTERM or SIGHUP: removes every temporary output file of
/// the run (and the private runtime folder), then ends the process with
/// the signal's default action, so the exit status names the signal (130
/// for SIGINT in a shell). The earlier output under each name stays as it
/// was. SIGKILL cannot be caught: it leaves the hidden `.NAME.XXXXXX.partial`
/// files behind.
#[cfg(unix)]
pub fn remove_temporary_files_on_signals(runtime_dir: Option<&Path>) {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    // A signal the run was started ignoring stays ignored: under `nohup`
    // (SIGHUP) or as a shell script's background job (SIGINT) a handler
    // would make the run end where its user asked it not to.
    let caught: Vec<i32> = [SIGINT, SIGTERM, SIGHUP]
        .into_iter()
        .filter(|&s| !ignored(s))
        .collect();
    let Ok(mut signals) = signal_hook::iterator::Signals::new(caught) else {
        // Without the handler a signal ends the run as it always did.
        return;
    };
    let runtime_dir = runtime_dir.map(Path::to_path_buf);
    let started = std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            if let Some(signal) = signals.forever().next() {
                rlcnn::core::files::remove_temporary_files();
                if let Some(dir) = &runtime_dir {
                    let _ = std::fs::remove_dir_all(dir);
                }
                let _ = signal_hook::low_level::emulate_default_handler(signal);
                // Only reached if the default action did not end the process.
                std::process::exit(128 + signal);
            }
        });
    drop(started);
}

/// Whether `signal` is ignored (SIG_IGN) as the process starts.
#[cfg(target_os = "linux")]
fn ignored(signal: i32) -> bool {
    // SAFETY: sigaction with no new action only reads the current one into
    // `old`, a zeroed struct of the right type.
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        libc::sigaction(signal, std::ptr::null(), &mut old) == 0
            && old.sa_sigaction == libc::SIG_IGN
    }
}

/// Where the current action cannot be read, SIGHUP is left as it is (so
/// `nohup` keeps working) and the others are caught.
#[cfg(all(unix, not(target_os = "linux")))]
fn ignored(signal: i32) -> bool {
    signal == signal_hook::consts::SIGHUP
}

/// Signals are not caught where there are none.
#[cfg(not(unix))]
pub fn remove_temporary_files_on_signals(_runtime_dir: Option<&Path>) {}

/// Whether `e` is a write into a pipe whose reader has gone.
pub fn is_broken_pipe(e: &rlcnn::Error) -> bool {
    matches!(e, rlcnn::Error::Io { source, .. } if source.kind() == std::io::ErrorKind::BrokenPipe)
}

/// Ends the process by SIGPIPE's default action, as a filter whose reader
/// went away ends (Rust programs ignore SIGPIPE and see the error instead).
/// Returns only where there is no such signal.
pub fn end_by_sigpipe() {
    #[cfg(unix)]
    {
        let _ = signal_hook::low_level::emulate_default_handler(signal_hook::consts::SIGPIPE);
    }
}

/// An output path as given, `-` meaning standard output (`/dev/stdout`,
/// written in place like any descriptor).
pub fn output_path(text: &str) -> Result<PathBuf, String> {
    if text == "-" && cfg!(unix) {
        return Ok(PathBuf::from("/dev/stdout"));
    }
    Ok(PathBuf::from(text))
}

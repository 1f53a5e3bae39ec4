//! Outputs under construction, and the process-wide list of the temporary
//! files they live in until committed (so a program stopped by a signal can
//! remove them).
//!
//! Where an output goes depends on what its path names, resolved the way a
//! shell's `>` resolves it, symbolic links followed:
//! - nothing yet, or a regular file: a hidden temporary file beside it,
//!   renamed over it when complete (an existing file's permissions, and its
//!   owner where allowed, are kept); through a symbolic link, the file the
//!   link points to is replaced and the link stays;
//! - a character device or a FIFO (`/dev/null`, a named pipe), or one of the
//!   process's open descriptors (`/dev/stdout`, `/proc/self/fd/N`): written
//!   in place, as it comes (a descriptor open on a regular file is appended
//!   to, as after `>>`); nothing is renamed and nothing can be taken back;
//! - a folder, a block device, a socket, or a symbolic link to nothing:
//!   refused, before anything is written.

use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::error::{Error, Result};

/// The temporary files of this process not yet committed or dropped.
struct Registry {
    /// Set once [`remove_temporary_files`] ran: no temporary file is created
    /// or committed after it.
    removed: bool,
    next_id: u64,
    live: Vec<(u64, PathBuf)>,
}

static REGISTRY: Mutex<Registry> = Mutex::new(Registry {
    removed: false,
    next_id: 0,
    live: Vec::new(),
});

fn registry() -> std::sync::MutexGuard<'static, Registry> {
    REGISTRY.lock().unwrap_or_else(|p| p.into_inner())
}

/// Removes every temporary file an uncommitted [`PendingFile`] (or the
/// kernel cache) of this process holds, and makes every later
/// [`PendingFile::create`] and [`PendingFile::commit`] fail: for a program
/// about to end on a signal, so that neither a `.partial` file nor a half
/// output is left. Returns how many files were removed. The library never
/// calls it; the `rlcnn` command line does on SIGINT, SIGTERM and SIGHUP.
pub fn remove_temporary_files() -> usize {
    let mut reg = registry();
    reg.removed = true;
    let live = std::mem::take(&mut reg.live);
    live.iter()
        .filter(|(_, path)| std::fs::remove_file(path).is_ok())
        .count()
}

/// Whether [`remove_temporary_files`] has run in this process (the run is
/// being stopped).
pub fn temporary_files_removed() -> bool {
    registry().removed
}

fn stopped(path: &Path) -> Error {
    Error::io(
        path,
        std::io::Error::new(
            std::io::ErrorKind::Interrupted,
            "the run is being stopped; nothing more is written",
        ),
    )
}

/// A temporary file on the process's list; taken off it when dropped.
pub(crate) struct TrackedTemporaryFile(u64);

impl Drop for TrackedTemporaryFile {
    fn drop(&mut self) {
        registry().live.retain(|(id, _)| *id != self.0);
    }
}

/// Creates a temporary file with `create` and puts it on the list, both
/// under the list's lock, so a signal never finds a file not yet listed.
pub(crate) fn track_temporary_file<T>(
    folder: &Path,
    create: impl FnOnce() -> std::io::Result<T>,
    path_of: impl FnOnce(&T) -> PathBuf,
) -> Result<(T, TrackedTemporaryFile)> {
    let mut reg = registry();
    if reg.removed {
        return Err(stopped(folder));
    }
    let value = create().map_err(|e| Error::io(folder, e))?;
    let id = reg.next_id;
    reg.next_id += 1;
    reg.live.push((id, path_of(&value)));
    Ok((value, TrackedTemporaryFile(id)))
}

/// An output file under construction. For a file (new or existing), writes
/// go to a hidden temporary file beside it, `.NAME.XXXXXX.partial`, unique
/// per run, which [`PendingFile::commit`] renames over it; dropped
/// uncommitted (an error, a panic), the temporary file is removed and the
/// target untouched. A character device or FIFO is written in place (see
/// the module docs for every kind of path).
pub struct PendingFile {
    target: PathBuf,
    sink: Sink,
}

enum Sink {
    /// Renamed over `destination` on commit (the target, or the file a
    /// symbolic link target points to).
    Replace {
        temp: tempfile::NamedTempFile,
        destination: PathBuf,
        _tracked: TrackedTemporaryFile,
    },
    /// Written in place: a device, a FIFO, an open descriptor.
    Direct { file: File, seekable: bool },
}

/// How an output path is written.
enum Plan {
    Replace {
        destination: PathBuf,
        existing: Option<std::fs::Metadata>,
    },
    Direct {
        append: bool,
    },
}

fn refuse(target: &Path, why: impl std::fmt::Display) -> Error {
    Error::InvalidArgument(format!("output {}: {why}", target.display()))
}

/// Whether `path` names a descriptor of this process (`/dev/stdout`,
/// `/dev/fd/N`, `/proc/self/fd/N`), following symbolic links to it.
fn names_a_descriptor(path: &Path) -> bool {
    let Ok(fd_dir) = std::fs::canonicalize("/proc/self/fd") else {
        return false;
    };
    let mut p = path.to_path_buf();
    for _ in 0..40 {
        let parent = match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if std::fs::canonicalize(&parent).is_ok_and(|d| d == fd_dir) {
            return true;
        }
        match std::fs::read_link(&p) {
            Ok(next) => p = parent.join(next),
            Err(_) => return false,
        }
    }
    false
}

/// Whether a path's text ends in a separator (`out.csv/`), which names a folder.
pub(super) fn ends_in_separator(path: &Path) -> bool {
    let text = path.as_os_str().to_string_lossy();
    text.len() > 1 && (text.ends_with('/') || text.ends_with(std::path::MAIN_SEPARATOR))
}

fn plan(target: &Path) -> Result<Plan> {
    if ends_in_separator(target) {
        return Err(refuse(
            target,
            "ends in a slash, so it names a folder; name a file to write",
        ));
    }
    let link = match std::fs::symlink_metadata(target) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(Plan::Replace {
                destination: target.to_path_buf(),
                existing: None,
            })
        }
        Err(e) => return Err(Error::io(target, e)),
    };
    let is_link = link.file_type().is_symlink();
    if is_link && names_a_descriptor(target) {
        // Replacing the file behind a descriptor would drop what the
        // shell's `>>` put there before; append as the shell would.
        let append = std::fs::metadata(target).is_ok_and(|m| m.is_file());
        return Ok(Plan::Direct { append });
    }
    let meta = if is_link {
        std::fs::metadata(target).map_err(|e| {
            let points_to = std::fs::read_link(target)
                .map(|p| p.display().to_string())
                .unwrap_or_else(|_| "?".into());
            refuse(
                target,
                format!(
                    "is a symbolic link to {points_to}, which cannot be followed ({e}); \
                     rlcnn writes through a link only to a file, device or FIFO that exists"
                ),
            )
        })?
    } else {
        link
    };
    let kind = meta.file_type();
    if kind.is_dir() {
        return Err(refuse(target, "is a folder; name a file to write"));
    }
    if kind.is_file() {
        let destination = if is_link {
            std::fs::canonicalize(target).map_err(|e| Error::io(target, e))?
        } else {
            target.to_path_buf()
        };
        return Ok(Plan::Replace {
            destination,
            existing: Some(meta),
        });
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if kind.is_block_device() {
            return Err(refuse(
                target,
                "is a block device (a disk); rlcnn writes into character devices and FIFOs only",
            ));
        }
        if kind.is_socket() {
            return Err(refuse(
                target,
                "is a socket; rlcnn writes into files, character devices and FIFOs",
            ));
        }
    }
    Ok(Plan::Direct { append: false })
}

/// Whether an output at `target` is written in place (a character device, a
/// FIFO, an open descriptor) rather than through a temporary file renamed
/// over it; `false` also where [`PendingFile::create`] would refuse it.
pub fn is_written_in_place(target: &Path) -> bool {
    matches!(plan(target), Ok(Plan::Direct { .. }))
}

/// The temporary file's name prefix: `.NAME.`, the name shortened where the
/// whole would pass the 255 bytes a file name may have.
fn temp_prefix(name: &str) -> String {
    // `.` + name + `.` + 6 random characters + `.partial`.
    const ROOM: usize = 255 - 1 - 1 - 6 - 8;
    let mut end = name.len().min(ROOM);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    format!(".{}.", &name[..end])
}

impl PendingFile {
    /// Prepares the output `target`: creates its temporary file in the
    /// folder of the file it names, or opens a device or FIFO for writing
    /// (opening a FIFO waits for its reader, as a shell's `>` does).
    pub fn create(target: &Path) -> Result<Self> {
        let sink = match plan(target)? {
            Plan::Direct { append } => {
                if temporary_files_removed() {
                    return Err(stopped(target));
                }
                let file = std::fs::OpenOptions::new()
                    .write(true)
                    .append(append)
                    .open(target)
                    .map_err(|e| Error::io(target, e))?;
                let seekable = !append && (&file).stream_position().is_ok();
                Sink::Direct { file, seekable }
            }
            Plan::Replace {
                destination,
                existing,
            } => {
                let name = destination
                    .file_name()
                    .ok_or_else(|| refuse(target, "does not name a file"))?
                    .to_string_lossy()
                    .into_owned();
                let folder = match destination.parent() {
                    Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
                    _ => PathBuf::from("."),
                };
                let prefix = temp_prefix(&name);
                let mut builder = tempfile::Builder::new();
                builder.prefix(&prefix).suffix(".partial");
                // A new output gets the permissions any new file gets (0666
                // less the umask), not a temporary file's owner-only 0600.
                #[cfg(unix)]
                {
                    use std::os::unix::fs::PermissionsExt;
                    builder.permissions(std::fs::Permissions::from_mode(0o666));
                }
                let (temp, tracked) = track_temporary_file(
                    &folder,
                    || builder.tempfile_in(&folder),
                    |t| t.path().to_path_buf(),
                )?;
                if let Some(existing) = existing {
                    keep_mode_and_owner(temp.as_file(), &existing);
                }
                Sink::Replace {
                    temp,
                    destination,
                    _tracked: tracked,
                }
            }
        };
        Ok(PendingFile {
            target: target.to_path_buf(),
            sink,
        })
    }

    /// The output's path, as given.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Where the bytes go until the commit: the temporary file, or the
    /// target itself when it is written in place.
    pub fn temp_path(&self) -> &Path {
        match &self.sink {
            Sink::Replace { temp, .. } => temp.path(),
            Sink::Direct { .. } => &self.target,
        }
    }

    /// Whether the output is written in place (a character device, a FIFO,
    /// an open descriptor) rather than through a temporary file: what is
    /// written cannot be taken back on an error.
    pub fn is_in_place(&self) -> bool {
        matches!(self.sink, Sink::Direct { .. })
    }

    /// Whether the writer can seek (to patch a header at the end): a file
    /// or a device such as `/dev/null` can, a FIFO or a terminal cannot.
    pub fn is_seekable(&self) -> bool {
        match &self.sink {
            Sink::Replace { .. } => true,
            Sink::Direct { seekable, .. } => *seekable,
        }
    }

    /// A buffered writer to the temporary file or the device (a second
    /// handle to it).
    pub fn writer(&self) -> Result<BufWriter<File>> {
        let file = match &self.sink {
            Sink::Replace { temp, .. } => temp.as_file(),
            Sink::Direct { file, .. } => file,
        };
        let file = file
            .try_clone()
            .map_err(|e| Error::io(self.temp_path(), e))?;
        Ok(BufWriter::new(file))
    }

    /// Flushes to disk and renames the temporary file over the target (for
    /// an output written in place: nothing more to do). Fails, leaving the
    /// target as it was, once [`remove_temporary_files`] has run.
    pub fn commit(self) -> Result<()> {
        match self.sink {
            Sink::Direct { .. } => {
                if temporary_files_removed() {
                    return Err(stopped(&self.target));
                }
                Ok(())
            }
            Sink::Replace {
                temp,
                destination,
                _tracked,
            } => {
                temp.as_file()
                    .sync_all()
                    .map_err(|e| Error::io(temp.path(), e))?;
                // Under the list's lock: a signal either removes the
                // temporary file before this or finds it committed.
                let reg = registry();
                if reg.removed {
                    return Err(stopped(&self.target));
                }
                temp.persist(&destination)
                    .map_err(|e| Error::io(&self.target, e.error))?;
                drop(reg);
                Ok(())
            }
        }
    }

    /// Writes `bytes` and commits.
    pub fn write_all_and_commit(self, bytes: &[u8]) -> Result<()> {
        let mut w = self.writer()?;
        w.write_all(bytes)
            .and_then(|()| w.flush())
            .map_err(|e| Error::io(self.temp_path(), e))?;
        drop(w);
        self.commit()
    }
}

/// Gives the replacement the mode of the file it replaces, and its owner
/// where the process may (root writing over a user's file); neither is
/// needed for the output to be right, so failures are ignored.
fn keep_mode_and_owner(temp: &File, existing: &std::fs::Metadata) {
    let _ = temp.set_permissions(existing.permissions());
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let Ok(now) = temp.metadata() {
            if now.uid() != existing.uid() || now.gid() != existing.gid() {
                let _ = std::os::unix::fs::fchown(temp, Some(existing.uid()), Some(existing.gid()));
                // chown clears set-id bits; put the mode back.
                let _ = temp.set_permissions(existing.permissions());
            }
        }
    }
}

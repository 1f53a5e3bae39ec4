//! Input files of `score` and `segment`: folders expanded, each file once,
//! and never one of the run's own outputs.

use std::path::{Path, PathBuf};

use rlcnn::core::files::PathGuard;
use rlcnn::pipeline::recording::{has_extension, is_ros_recording, is_table_recording};
use rlcnn::Error;

use super::own_outputs::looks_like_own_output;

/// The files to read, in order, and notes for the user (inputs named twice).
pub struct Inputs {
    pub files: Vec<PathBuf>,
    pub notes: Vec<String>,
}

/// Expands folders into their recordings: `.csv`, `.npy`, `.mcap`, `.db3`, Parquet
/// and Arrow IPC files and rosbag2 folders (any case: `B.CSV`),
/// sorted by name, leaving out hidden files (a run's temporary files start
/// with a dot) and the run's own outputs, which `guard` already holds. Each
/// file is recorded in `guard` as an input (refused if it is an output); a
/// file named twice, by the same or another path, is read once.
pub fn expand(inputs: &[PathBuf], guard: &mut PathGuard) -> rlcnn::Result<Inputs> {
    let mut files = Vec::new();
    let mut notes = Vec::new();
    for input in inputs {
        // A rosbag2 folder is one recording.
        if input.is_dir() && !is_ros_recording(input) {
            let mut found: Vec<PathBuf> = std::fs::read_dir(input)
                .map_err(|e| Error::Io {
                    path: input.clone(),
                    source: e,
                })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| !is_hidden(p))
                .filter(|p| {
                    (p.is_file()
                        && (["csv", "npy", "mcap"].iter().any(|e| has_extension(p, e))
                            || is_table_recording(p)))
                        || is_ros_recording(p)
                })
                .collect();
            found.sort();
            // A file the run writes is not read back; but one that is not an
            // earlier rlcnn output would be lost, so that is refused.
            let mut kept = Vec::with_capacity(found.len());
            for p in found {
                if !guard.is_output(&p) {
                    kept.push(p);
                } else if looks_like_own_output(&p) {
                    notes.push(format!(
                        "{} is written by this run: not read as an input",
                        p.display()
                    ));
                } else {
                    return Err(Error::InvalidArgument(format!(
                        "{} is in the input folder {} and would be overwritten by this run's output, but it is not an rlcnn output: name another output file",
                        p.display(),
                        input.display()
                    )));
                }
            }
            files.extend(kept);
        } else {
            files.push(input.clone());
        }
    }
    let mut unique: Vec<PathBuf> = Vec::with_capacity(files.len());
    for file in files {
        // Reading the same file twice would score its windows twice.
        if let Some(first) = unique
            .iter()
            .find(|u| rlcnn::core::files::same_file(u, &file))
        {
            notes.push(format!(
                "{} is named twice (also as {}): read once",
                file.display(),
                first.display()
            ));
            continue;
        }
        guard.input("--input", &file)?;
        unique.push(file);
    }
    Ok(Inputs {
        files: unique,
        notes,
    })
}

fn is_hidden(path: &Path) -> bool {
    path.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with('.'))
}

//! What rosbag2's two storages share: the `sensor_msgs/msg/Imu` message in
//! CDR, the choice of topic, and a bag folder's `metadata.yaml` (which
//! storage, which files, in which order). The storages themselves are
//! `mcap_source.rs` (MCAP, rosbag2's default since Iron) and
//! `sqlite_source.rs` (sqlite3 `.db3` files, the default up to Humble).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

use super::*;

/// The ROS 2 IMU message type, as rosbag2 names its schema.
pub const IMU_TYPE: &str = "sensor_msgs/msg/Imu";

/// A rosbag2 storage: how a bag's files hold its messages.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BagStorage {
    /// MCAP files (`.mcap`; `storage_identifier: mcap`).
    Mcap,
    /// SQLite databases (`.db3`; `storage_identifier: sqlite3`).
    Sqlite3,
}

impl BagStorage {
    /// The storage's `storage_identifier` in `metadata.yaml`.
    pub fn identifier(self) -> &'static str {
        match self {
            BagStorage::Mcap => "mcap",
            BagStorage::Sqlite3 => "sqlite3",
        }
    }

    /// The extension of its files.
    pub fn extension(self) -> &'static str {
        match self {
            BagStorage::Mcap => "mcap",
            BagStorage::Sqlite3 => "db3",
        }
    }

    /// The storage of a file, by its extension.
    pub fn of_file(path: &Path) -> Option<Self> {
        [BagStorage::Mcap, BagStorage::Sqlite3]
            .into_iter()
            .find(|s| has_extension(path, s.extension()))
    }
}

/// The storage files of a recording, in order, and their storage.
#[derive(Clone, Debug, PartialEq)]
pub struct BagFiles {
    /// How the files hold the messages.
    pub storage: BagStorage,
    /// The files: the one file named, or a bag folder's `relative_file_paths`.
    pub files: Vec<PathBuf>,
}

/// The storage files of `path`: an `.mcap` or `.db3` file itself, or a
/// rosbag2 folder's files as its `metadata.yaml` lists them.
pub fn bag_files(path: &Path) -> Result<BagFiles> {
    if !path.is_dir() {
        crate::core::files::require_regular_file(path)?;
        // Any other name is read as MCAP, as before `.db3` was known.
        let storage = BagStorage::of_file(path).unwrap_or(BagStorage::Mcap);
        return Ok(BagFiles {
            storage,
            files: vec![path.to_path_buf()],
        });
    }
    let metadata = path.join("metadata.yaml");
    let text = std::fs::read_to_string(&metadata).map_err(|e| Error::io(&metadata, e))?;
    // The few keys rlcnn needs, read without a YAML parser: the storage, the
    // compression, and the items under `relative_file_paths:`, one `- name`
    // per line.
    let mut files = Vec::new();
    let mut identifier = None;
    let mut compression_mode = String::new();
    let mut compression_format = String::new();
    let mut in_list = false;
    let value = |line: &str, key: &str| {
        line.strip_prefix(key)
            .map(|v| v.trim().trim_matches(['"', '\'']).to_string())
    };
    for line in text.lines() {
        let trimmed = line.trim();
        if in_list {
            match trimmed.strip_prefix("- ") {
                Some(name) => {
                    files.push(path.join(name.trim().trim_matches(['"', '\''])));
                    continue;
                }
                None if trimmed.is_empty() => continue,
                None => in_list = false,
            }
        }
        if trimmed.starts_with("relative_file_paths:") {
            in_list = true;
        } else if let Some(v) = value(trimmed, "storage_identifier:") {
            identifier.get_or_insert(v);
        } else if let Some(v) = value(trimmed, "compression_mode:") {
            compression_mode = v;
        } else if let Some(v) = value(trimmed, "compression_format:") {
            compression_format = v;
        }
    }
    if files.is_empty() {
        return Err(Error::input(
            &metadata,
            "no relative_file_paths: a rosbag2 metadata.yaml lists its storage files there",
        ));
    }
    if !compression_mode.is_empty() && !compression_mode.eq_ignore_ascii_case("none") {
        return Err(Error::input(
            &metadata,
            format!(
                "a compressed bag (compression_mode {compression_mode}, compression_format {compression_format:?}): rlcnn reads uncompressed bags; write an uncompressed copy first (ros2 bag convert)"
            ),
        ));
    }
    let storage = match identifier.as_deref() {
        Some("mcap") => BagStorage::Mcap,
        Some("sqlite3") => BagStorage::Sqlite3,
        Some(other) => {
            return Err(Error::input(
                &metadata,
                format!(
                    "storage_identifier {other:?}: rlcnn reads rosbag2's sqlite3 and mcap storages"
                ),
            ))
        }
        // An older or hand-written metadata.yaml: the files' extension says.
        None => BagStorage::of_file(&files[0]).unwrap_or(BagStorage::Mcap),
    };
    for file in &files {
        if !has_extension(file, storage.extension()) {
            return Err(Error::input(
                &metadata,
                format!(
                    "{} is not a .{} file, as the {} storage writes",
                    file.display(),
                    storage.extension(),
                    storage.identifier()
                ),
            ));
        }
    }
    Ok(BagFiles { storage, files })
}

/// Opens a ROS 2 recording: an `.mcap` or `.db3` file, or a rosbag2 folder
/// of either storage; `max_gap_periods` as for CSV.
pub fn open_ros_recording(
    path: &Path,
    options: &McapOptions,
    max_gap_periods: f64,
) -> Result<Box<dyn SampleSource>> {
    let bag = bag_files(path)?;
    match bag.storage {
        BagStorage::Mcap => Ok(Box::new(super::mcap_source::open_mcap_files(
            path,
            bag.files,
            options,
            max_gap_periods,
        )?)),
        #[cfg(feature = "rosbag2-sqlite")]
        BagStorage::Sqlite3 => Ok(Box::new(super::sqlite_source::open_sqlite_files(
            path,
            bag.files,
            options,
            max_gap_periods,
        )?)),
        #[cfg(not(feature = "rosbag2-sqlite"))]
        BagStorage::Sqlite3 => Err(Error::input(
            path,
            "a rosbag2 bag in the sqlite3 storage, and this build of rlcnn has no sqlite3 reader (build with --features rosbag2-sqlite)",
        )),
    }
}

/// The topic to read from a recording whose topics (name → type) are
/// `topics`: `options.topic`, or the one `sensor_msgs/msg/Imu` topic. The
/// errors, naming `path`, list the topics and their types.
pub fn choose_topic(
    path: &Path,
    topics: &BTreeMap<String, String>,
    options: &McapOptions,
) -> Result<String> {
    let listing = || {
        if topics.is_empty() {
            "the recording has no topic".to_string()
        } else {
            format!(
                "its topics: {}",
                topics
                    .iter()
                    .map(|(t, s)| format!("{t} ({s})"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    };
    match &options.topic {
        Some(topic) if topics.contains_key(topic) => Ok(topic.clone()),
        Some(topic) => Err(Error::input(
            path,
            format!("no topic {topic:?}; {}", listing()),
        )),
        None => {
            let imu: Vec<&String> = topics
                .iter()
                .filter(|(_, s)| s.as_str() == IMU_TYPE)
                .map(|(t, _)| t)
                .collect();
            match imu.as_slice() {
                [one] => Ok((*one).clone()),
                [] => Err(Error::input(
                    path,
                    format!("no {IMU_TYPE} topic; {} (name one with --topic)", listing()),
                )),
                several => Err(Error::input(
                    path,
                    format!(
                        "{} {IMU_TYPE} topics: {}; name one with --topic",
                        several.len(),
                        several
                            .iter()
                            .map(|t| t.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                )),
            }
        }
    }
}

/// A decoded `sensor_msgs/msg/Imu`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuMessage {
    /// `header.stamp`, seconds.
    pub stamp_s: f64,
    /// linear_acceleration x, y, z, then angular_velocity x, y, z.
    pub sample: Sample,
}

/// Decodes a CDR-encoded `sensor_msgs/msg/Imu` (with its 4-byte
/// encapsulation header, little- or big-endian XCDR1).
pub fn decode_imu(data: &[u8]) -> std::result::Result<ImuMessage, String> {
    let need = |what: &str| format!("{} bytes end before its {what}", data.len());
    let kind = data.get(..4).ok_or_else(|| need("CDR header"))?;
    let little = match (kind[0], kind[1]) {
        (0, 1) | (0, 3) => true,
        (0, 0) | (0, 2) => false,
        _ => {
            return Err(format!(
                "CDR encapsulation {:02x}{:02x} is not XCDR1",
                kind[0], kind[1]
            ))
        }
    };
    // Alignment is relative to the payload, after the encapsulation header.
    let body = &data[4..];
    let u32_at = |at: usize| -> std::result::Result<u32, String> {
        let b: [u8; 4] = body
            .get(at..at + 4)
            .ok_or_else(|| need("header"))?
            .try_into()
            .expect("4 bytes");
        Ok(if little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    };
    let sec = u32_at(0)? as i32;
    let nanosec = u32_at(4)?;
    let frame_id_len = u32_at(8)? as usize;
    let after_frame_id = 12usize
        .checked_add(frame_id_len)
        .filter(|&e| e <= body.len())
        .ok_or_else(|| need("frame_id"))?;
    let base = after_frame_id.next_multiple_of(8);
    let f64_at = |i: usize| -> std::result::Result<f64, String> {
        let at = base + 8 * i;
        let b: [u8; 8] = body
            .get(at..at + 8)
            .ok_or_else(|| need("vectors (an Imu message has 37 float64 after its header)"))?
            .try_into()
            .expect("8 bytes");
        Ok(if little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    };
    // orientation (4), its covariance (9), angular_velocity (3) at 13, its
    // covariance (9), linear_acceleration (3) at 25, its covariance (9).
    f64_at(36)?;
    let angular: [f64; 3] = [f64_at(13)?, f64_at(14)?, f64_at(15)?];
    let linear: [f64; 3] = [f64_at(25)?, f64_at(26)?, f64_at(27)?];
    Ok(ImuMessage {
        stamp_s: sec as f64 + nanosec as f64 * 1e-9,
        sample: [
            linear[0] as f32,
            linear[1] as f32,
            linear[2] as f32,
            angular[0] as f32,
            angular[1] as f32,
            angular[2] as f32,
        ],
    })
}

/// Encodes a `sensor_msgs/msg/Imu` as little-endian CDR (for tests and
/// tools that write MCAP): `stamp_s` as `header.stamp`, the sample's
/// accelerations and rates, zero orientation and covariances.
pub fn encode_imu(stamp_s: f64, frame_id: &str, sample: &Sample) -> Vec<u8> {
    let mut out = vec![0u8, 1, 0, 0];
    let sec = stamp_s.floor();
    out.extend((sec as i32).to_le_bytes());
    out.extend((((stamp_s - sec) * 1e9).round().min(999_999_999.0) as u32).to_le_bytes());
    out.extend((frame_id.len() as u32 + 1).to_le_bytes());
    out.extend(frame_id.as_bytes());
    out.push(0);
    while !(out.len() - 4).is_multiple_of(8) {
        out.push(0);
    }
    let mut values = [0f64; 37];
    values[3] = 1.0; // orientation w
    for a in 0..3 {
        values[13 + a] = sample[3 + a] as f64;
        values[25 + a] = sample[a] as f64;
    }
    for v in values {
        out.extend(v.to_le_bytes());
    }
    out
}

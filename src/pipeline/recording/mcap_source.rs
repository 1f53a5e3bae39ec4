//! ROS 2 recordings: MCAP files (rosbag2's default storage since Iron) and
//! rosbag2 folders (`metadata.yaml` beside the `.mcap` files), whose
//! `sensor_msgs/msg/Imu` messages are the samples: linear acceleration as
//! ax, ay, az and angular velocity as gx, gy, gz, the orientation ignored.
//!
//! The `mcap` crate reads the container (chunks, zstd and lz4 compression)
//! a record at a time from the file, so memory stays at about one chunk;
//! the messages are CDR (XCDR1, either byte order), decoded here.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader};

use crate::error::{Error, Result};

use super::timed::{TimedRows, TimedSource};
use super::*;

/// The ROS 2 IMU message type, as rosbag2 names its schema.
pub const IMU_TYPE: &str = "sensor_msgs/msg/Imu";

/// An MCAP file or rosbag2 folder read as a [`SampleSource`].
pub type McapSource = TimedSource<McapRows>;

/// Opens `path` (an `.mcap` file or a rosbag2 folder) with `options`; `max_gap_periods` as for CSV.
pub fn open_mcap(path: &Path, options: &McapOptions, max_gap_periods: f64) -> Result<McapSource> {
    let files = bag_files(path)?;
    let mut topics: BTreeMap<String, String> = BTreeMap::new();
    for file in &files {
        for (topic, schema) in file_topics(file)? {
            topics.entry(topic).or_insert(schema);
        }
    }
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
    let topic = match &options.topic {
        Some(topic) if topics.contains_key(topic) => topic.clone(),
        Some(topic) => {
            return Err(Error::input(
                path,
                format!("no topic {topic:?}; {}", listing()),
            ))
        }
        None => {
            let imu: Vec<&String> = topics
                .iter()
                .filter(|(_, s)| s.as_str() == IMU_TYPE)
                .map(|(t, _)| t)
                .collect();
            match imu.as_slice() {
                [one] => (*one).clone(),
                [] => {
                    return Err(Error::input(
                        path,
                        format!("no {IMU_TYPE} topic; {} (name one with --topic)", listing()),
                    ))
                }
                several => {
                    return Err(Error::input(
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
                    ))
                }
            }
        }
    };
    let rows = McapRows {
        files: files.into_iter().collect(),
        current: None,
        channels: HashMap::new(),
        schemas: HashMap::new(),
        topic,
        time_source: options.time_source,
        messages: 0,
    };
    TimedSource::open(path, rows, max_gap_periods)
}

/// The `.mcap` files of a recording, in order: the file itself, or a
/// rosbag2 folder's `relative_file_paths` from its `metadata.yaml`.
fn bag_files(path: &Path) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        crate::core::files::require_regular_file(path)?;
        return Ok(vec![path.to_path_buf()]);
    }
    let metadata = path.join("metadata.yaml");
    let text = std::fs::read_to_string(&metadata).map_err(|e| Error::io(&metadata, e))?;
    // The one list rlcnn needs, read without a YAML parser: the items under
    // `relative_file_paths:`, one `- name` per line.
    let mut files = Vec::new();
    let mut in_list = false;
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.starts_with("relative_file_paths:") {
            in_list = true;
            continue;
        }
        if in_list {
            match trimmed.strip_prefix("- ") {
                Some(name) => files.push(path.join(name.trim().trim_matches(['"', '\'']))),
                None if trimmed.is_empty() => {}
                None => break,
            }
        }
    }
    if files.is_empty() {
        return Err(Error::input(
            &metadata,
            "no relative_file_paths: a rosbag2 metadata.yaml lists its storage files there",
        ));
    }
    for file in &files {
        if !has_extension(file, "mcap") {
            return Err(Error::input(
                &metadata,
                format!(
                    "{} is not an MCAP file (rlcnn reads rosbag2's mcap storage, not sqlite3)",
                    file.display()
                ),
            ));
        }
    }
    Ok(files)
}

/// (topic, schema name) of each channel of `file`: from its summary, or
/// where it has none (a recording cut short), from the channel records
/// found before the cut.
fn file_topics(file: &Path) -> Result<Vec<(String, String)>> {
    let mut f = File::open(file).map_err(|e| Error::io(file, e))?;
    let mut reader = SummaryReader::new();
    let summary = (|| -> std::result::Result<Option<mcap::Summary>, Box<dyn std::error::Error>> {
        while let Some(event) = reader.next_event() {
            match event? {
                SummaryReadEvent::ReadRequest(need) => {
                    let n = f.read(reader.insert(need))?;
                    reader.notify_read(n);
                }
                SummaryReadEvent::SeekRequest(to) => reader.notify_seeked(f.seek(to)?),
            }
        }
        Ok(reader.finish())
    })();
    if let Ok(Some(summary)) = summary {
        return Ok(summary
            .channels
            .values()
            .map(|c| {
                let schema = c.schema.as_ref().map_or(String::new(), |s| s.name.clone());
                (c.topic.clone(), schema)
            })
            .collect());
    }
    let mut rows = McapRows {
        files: vec![file.to_path_buf()].into(),
        current: None,
        channels: HashMap::new(),
        schemas: HashMap::new(),
        topic: String::new(),
        time_source: TimeSource::Log,
        messages: 0,
    };
    // Reads to the end (or the cut), collecting channels; no message is on topic "".
    let _ = rows.next_row();
    let schema_of = |c: &ChannelInfo| rows.schemas.get(&c.schema_id).cloned().unwrap_or_default();
    Ok(rows
        .channels
        .values()
        .map(|c| (c.topic.clone(), schema_of(c)))
        .collect())
}

struct ChannelInfo {
    topic: String,
    schema_id: u16,
    encoding: String,
}

/// The IMU messages of one topic, file after file.
pub struct McapRows {
    files: std::collections::VecDeque<PathBuf>,
    current: Option<(PathBuf, BufReader<File>, LinearReader)>,
    channels: HashMap<u16, ChannelInfo>,
    /// Schema id → name.
    schemas: HashMap<u16, String>,
    topic: String,
    time_source: TimeSource,
    /// Messages on the topic so far.
    messages: usize,
}

impl TimedRows for McapRows {
    fn next_row(&mut self) -> Result<Option<(f64, Sample)>> {
        loop {
            if self.current.is_none() {
                let Some(file) = self.files.pop_front() else {
                    return Ok(None);
                };
                let f = File::open(&file).map_err(|e| Error::io(&file, e))?;
                // Channel ids are per file.
                self.channels.clear();
                self.schemas.clear();
                self.current = Some((
                    file,
                    BufReader::with_capacity(1 << 20, f),
                    LinearReader::new(),
                ));
            }
            let (file, f, reader) = self.current.as_mut().expect("opened above");
            let bad = |what: String| Error::input(file.as_path(), what);
            let Some(event) = reader.next_event() else {
                self.current = None;
                continue;
            };
            let after = self.messages;
            let topic = &self.topic;
            match event.map_err(|e| bad(format!("after message {after} on {topic}: {e}")))? {
                LinearReadEvent::ReadRequest(need) => {
                    let n = f
                        .read(reader.insert(need))
                        .map_err(|e| Error::io(file.as_path(), e))?;
                    if n == 0 {
                        return Err(bad(format!(
                            "truncated: the file ends inside a record, after message {after} on {topic}"
                        )));
                    }
                    reader.notify_read(n);
                }
                LinearReadEvent::Record { data, opcode } => {
                    let record = mcap::parse_record(opcode, data)
                        .map_err(|e| bad(format!("after message {after} on {topic}: {e}")))?;
                    match record {
                        mcap::records::Record::Schema { header, .. } => {
                            self.schemas.insert(header.id, header.name);
                        }
                        mcap::records::Record::Channel(c) => {
                            self.channels.insert(
                                c.id,
                                ChannelInfo {
                                    topic: c.topic,
                                    schema_id: c.schema_id,
                                    encoding: c.message_encoding,
                                },
                            );
                        }
                        mcap::records::Record::Message { header, data } => {
                            let Some(channel) = self.channels.get(&header.channel_id) else {
                                return Err(bad(format!(
                                    "a message on channel {} before its channel record",
                                    header.channel_id
                                )));
                            };
                            if channel.topic != self.topic {
                                continue;
                            }
                            self.messages += 1;
                            let n = self.messages;
                            let schema = self
                                .schemas
                                .get(&channel.schema_id)
                                .map_or("", |s| s.as_str());
                            if schema != IMU_TYPE {
                                return Err(bad(format!(
                                    "message {n} on {topic} is a {:?}, not a {IMU_TYPE}",
                                    schema
                                )));
                            }
                            if channel.encoding != "cdr" {
                                return Err(bad(format!(
                                    "message {n} on {topic} is encoded as {:?}, not cdr",
                                    channel.encoding
                                )));
                            }
                            let imu = decode_imu(&data)
                                .map_err(|e| bad(format!("message {n} on {topic}: {e}")))?;
                            let time_s = match self.time_source {
                                TimeSource::Header => imu.stamp_s,
                                TimeSource::Log => header.log_time as f64 * 1e-9,
                            };
                            return Ok(Some((time_s, imu.sample)));
                        }
                        _ => {}
                    }
                }
            }
        }
    }

    fn position(&self) -> String {
        format!("message {} on {}", self.messages, self.topic)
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

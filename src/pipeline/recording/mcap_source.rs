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

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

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
    if let Some(topics) = summary_topics(file) {
        return Ok(topics);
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

// The opcodes rlcnn reads; every other record is skipped unparsed (a
// corrupt index or statistics record then costs nothing).
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;

/// The channels in `file`'s summary section (found through its footer), or
/// `None` where there is no summary or it does not hold together. Reads
/// only the summary's bytes, and parses only its schema and channel records.
fn summary_topics(file: &Path) -> Option<Vec<(String, String)>> {
    const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
    const FOOTER: u64 = 1 + 8 + 20;
    let mut f = File::open(file).ok()?;
    let len = f.metadata().ok()?.len();
    let tail_at = len.checked_sub(FOOTER + 8)?;
    let mut tail = [0u8; (FOOTER + 8) as usize];
    f.seek(std::io::SeekFrom::Start(tail_at)).ok()?;
    f.read_exact(&mut tail).ok()?;
    let u64_at =
        |b: &[u8], at: usize| u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"));
    if tail[0] != OP_FOOTER || u64_at(&tail, 1) != 20 || &tail[FOOTER as usize..] != MAGIC {
        return None;
    }
    let (summary_start, offsets_start) = (u64_at(&tail, 9), u64_at(&tail, 17));
    let end = if offsets_start != 0 {
        offsets_start
    } else {
        tail_at
    };
    if summary_start < 8 || summary_start > end || end > tail_at {
        return None;
    }
    let mut summary = vec![0u8; (end - summary_start) as usize];
    f.seek(std::io::SeekFrom::Start(summary_start)).ok()?;
    f.read_exact(&mut summary).ok()?;
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: Vec<(String, u16)> = Vec::new();
    let mut rest = summary.as_slice();
    while !rest.is_empty() {
        let opcode = *rest.first()?;
        let body_len = usize::try_from(u64_at(rest.get(..9)?, 1)).ok()?;
        let body = rest.get(9..9usize.checked_add(body_len)?)?;
        match opcode {
            OP_SCHEMA => {
                let (id, name) = parse_schema(body)?;
                schemas.insert(id, name);
            }
            OP_CHANNEL => {
                let (_, channel) = parse_channel(body)?;
                channels.push((channel.topic, channel.schema_id));
            }
            _ => {}
        }
        rest = &rest[9 + body_len..];
    }
    if channels.is_empty() {
        return None;
    }
    Some(
        channels
            .into_iter()
            .map(|(topic, schema)| (topic, schemas.get(&schema).cloned().unwrap_or_default()))
            .collect(),
    )
}

// The three records rlcnn reads, parsed by hand within the record's
// bounds: nothing is allocated from a length the record does not hold (a
// general record parser sized a channel's metadata map from a corrupt
// length, over a gigabyte).

/// A length-prefixed string at `at`; the string and where the next field starts.
fn mcap_str(body: &[u8], at: usize) -> Option<(String, usize)> {
    let len = u32::from_le_bytes(body.get(at..at + 4)?.try_into().ok()?) as usize;
    let end = (at + 4).checked_add(len)?;
    let text = std::str::from_utf8(body.get(at + 4..end)?).ok()?;
    Some((text.to_string(), end))
}

fn u16_at(body: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(body.get(at..at + 2)?.try_into().ok()?))
}

/// A Schema record's id and name.
fn parse_schema(body: &[u8]) -> Option<(u16, String)> {
    let id = u16_at(body, 0)?;
    let (name, _) = mcap_str(body, 2)?;
    Some((id, name))
}

/// A Channel record's id, topic, schema and encoding (its metadata skipped).
fn parse_channel(body: &[u8]) -> Option<(u16, ChannelInfo)> {
    let id = u16_at(body, 0)?;
    let schema_id = u16_at(body, 2)?;
    let (topic, next) = mcap_str(body, 4)?;
    let (encoding, _) = mcap_str(body, next)?;
    Some((
        id,
        ChannelInfo {
            topic,
            schema_id,
            encoding,
        },
    ))
}

struct MessageRecord<'a> {
    channel_id: u16,
    log_time: u64,
    data: &'a [u8],
}

/// A Message record: channel, sequence, log and publish times, then data.
fn parse_message(body: &[u8]) -> Option<MessageRecord<'_>> {
    Some(MessageRecord {
        channel_id: u16_at(body, 0)?,
        log_time: u64::from_le_bytes(body.get(6..14)?.try_into().ok()?),
        data: body.get(22..)?,
    })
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
                let len = f.metadata().map_err(|e| Error::io(&file, e))?.len();
                // No record is longer than the file (an IMU message is a few
                // hundred bytes): a corrupt length must not make the reader
                // allocate what it claims.
                let limit = usize::try_from(len).unwrap_or(usize::MAX).max(1 << 16);
                let reader = LinearReader::new_with_options(
                    LinearReaderOptions::default().with_record_length_limit(limit),
                );
                // Channel ids are per file.
                self.channels.clear();
                self.schemas.clear();
                self.current = Some((file, BufReader::with_capacity(1 << 16, f), reader));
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
                LinearReadEvent::Record { opcode, .. }
                    if ![OP_SCHEMA, OP_CHANNEL, OP_MESSAGE].contains(&opcode) => {}
                LinearReadEvent::Record { data, opcode } => {
                    let malformed = || {
                        bad(format!("after message {after} on {topic}: a malformed record (opcode {opcode:#04x})"))
                    };
                    match opcode {
                        OP_SCHEMA => {
                            let (id, name) = parse_schema(data).ok_or_else(malformed)?;
                            self.schemas.insert(id, name);
                        }
                        OP_CHANNEL => {
                            let channel = parse_channel(data).ok_or_else(malformed)?;
                            self.channels.insert(channel.0, channel.1);
                        }
                        _ => {
                            let message = parse_message(data).ok_or_else(malformed)?;
                            let Some(channel) = self.channels.get(&message.channel_id) else {
                                return Err(bad(format!(
                                    "a message on channel {} before its channel record",
                                    message.channel_id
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
                            let imu = decode_imu(message.data)
                                .map_err(|e| bad(format!("message {n} on {topic}: {e}")))?;
                            let time_s = match self.time_source {
                                TimeSource::Header => imu.stamp_s,
                                TimeSource::Log => message.log_time as f64 * 1e-9,
                            };
                            return Ok(Some((time_s, imu.sample)));
                        }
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

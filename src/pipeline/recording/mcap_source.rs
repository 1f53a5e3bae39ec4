//! ROS 2 recordings in MCAP files (rosbag2's default storage since Iron),
//! alone or in rosbag2 folders (`metadata.yaml` beside the `.mcap` files),
//! whose `sensor_msgs/msg/Imu` messages are the samples (decoded from CDR in
//! `ros_bag.rs`, as for the sqlite3 storage).
//!
//! The `mcap` crate reads the container (chunks, zstd and lz4 compression)
//! a record at a time from the file, so memory stays at about one chunk.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::error::{Error, Result};

use super::timed::{TimedRows, TimedSource};
use super::*;

/// An MCAP file or rosbag2 folder read as a [`SampleSource`].
pub type McapSource = TimedSource<McapRows>;

/// Opens `path` (an `.mcap` file or a rosbag2 folder in the mcap storage)
/// with `options`; `max_gap_periods` as for CSV. A folder in the sqlite3
/// storage is refused here: [`open_ros_recording`] reads either.
pub fn open_mcap(path: &Path, options: &McapOptions, max_gap_periods: f64) -> Result<McapSource> {
    let bag = bag_files(path)?;
    if bag.storage != BagStorage::Mcap {
        return Err(Error::input(
            path,
            "a rosbag2 bag in the sqlite3 storage, not MCAP (open_ros_recording reads both)",
        ));
    }
    open_mcap_files(path, bag.files, options, max_gap_periods)
}

/// [`open_mcap`] of the recording at `path` stored in `files`, in order.
pub(crate) fn open_mcap_files(
    path: &Path,
    files: Vec<PathBuf>,
    options: &McapOptions,
    max_gap_periods: f64,
) -> Result<McapSource> {
    let mut topics: BTreeMap<String, String> = BTreeMap::new();
    for file in &files {
        for (topic, schema) in file_topics(file)? {
            topics.entry(topic).or_insert(schema);
        }
    }
    let topic = choose_topic(path, &topics, options)?;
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

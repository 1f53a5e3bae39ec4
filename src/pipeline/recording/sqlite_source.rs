//! ROS 2 recordings in rosbag2's sqlite3 storage (its default up to
//! Humble): `.db3` SQLite databases, alone or in a rosbag2 folder, whose
//! `topics` table names each topic's type and whose `messages` table holds
//! one CDR message a row (`topic_id`, `timestamp` in ns, `data`).
//!
//! Each database is opened read-only and immutable: SQLite takes no lock
//! and writes nothing beside the bag (no journal, `-wal` or `-shm` file).
//! The messages of the topic are read in `timestamp` order, file by file
//! merged into one order, each file streamed by a thread of its own through
//! a bounded channel, so memory stays at a few batches a file.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};

use rusqlite::{Connection, ErrorCode, OpenFlags};

use crate::error::{Error, Result};

use super::timed::{TimedRows, TimedSource};
use super::*;

/// A rosbag2 sqlite3 bag (a `.db3` file or a bag folder) read as a [`SampleSource`].
pub type SqliteSource = TimedSource<SqliteRows>;

/// Messages a reading thread sends at once.
const BATCH_ROWS: usize = 256;
/// Batches a reading thread may have sent ahead of the merge.
const BATCHES_AHEAD: usize = 4;

/// Opens `path`, a `.db3` file or a rosbag2 folder in the sqlite3 storage,
/// with `options`; `max_gap_periods` as for CSV.
pub fn open_sqlite(
    path: &Path,
    options: &McapOptions,
    max_gap_periods: f64,
) -> Result<SqliteSource> {
    let bag = bag_files(path)?;
    if bag.storage != BagStorage::Sqlite3 {
        return Err(Error::input(
            path,
            "a rosbag2 bag in the mcap storage, not sqlite3 (open_ros_recording reads both)",
        ));
    }
    open_sqlite_files(path, bag.files, options, max_gap_periods)
}

/// One row of a bag's `topics` table.
struct TopicRow {
    id: i64,
    name: String,
    type_name: String,
    serialization_format: String,
}

/// [`open_sqlite`] of the recording at `path` stored in `files`.
pub(crate) fn open_sqlite_files(
    path: &Path,
    files: Vec<PathBuf>,
    options: &McapOptions,
    max_gap_periods: f64,
) -> Result<SqliteSource> {
    let mut opened = Vec::with_capacity(files.len());
    let mut topics: BTreeMap<String, String> = BTreeMap::new();
    for file in files {
        let connection = open_database(&file)?;
        let rows = topic_rows(&file, &connection)?;
        for row in &rows {
            topics
                .entry(row.name.clone())
                .or_insert_with(|| row.type_name.clone());
        }
        opened.push((file, connection, rows));
    }
    let topic = choose_topic(path, &topics, options)?;
    let mut streams = Vec::with_capacity(opened.len());
    for (file, connection, rows) in opened {
        let mut ids = Vec::new();
        for row in rows.iter().filter(|r| r.name == topic) {
            if row.type_name != IMU_TYPE {
                return Err(Error::input(
                    &file,
                    format!(
                        "topic {topic} is a {:?}, not a {IMU_TYPE} (topics table, id {})",
                        row.type_name, row.id
                    ),
                ));
            }
            if row.serialization_format != "cdr" {
                return Err(Error::input(
                    &file,
                    format!(
                        "topic {topic} is encoded as {:?}, not cdr (topics table, id {})",
                        row.serialization_format, row.id
                    ),
                ));
            }
            ids.push(row.id);
        }
        if !ids.is_empty() {
            streams.push(FileStream::start(file, connection, ids)?);
        }
    }
    let rows = SqliteRows {
        path: path.to_path_buf(),
        streams,
        topic,
        time_source: options.time_source,
        messages: 0,
        last: None,
    };
    TimedSource::open(path, rows, max_gap_periods)
}

/// `file` as an SQLite URI with `mode=ro&immutable=1`: every byte of the
/// path that a URI gives a meaning to (`?`, `#`, `%`, spaces, non-ASCII) is
/// percent-encoded.
fn immutable_uri(file: &Path) -> String {
    #[cfg(unix)]
    let bytes = std::os::unix::ffi::OsStrExt::as_bytes(file.as_os_str()).to_vec();
    #[cfg(not(unix))]
    let bytes = {
        // file:///C:/bags/x.db3
        let slashed = file.to_string_lossy().replace('\\', "/");
        if slashed.as_bytes().get(1) == Some(&b':') {
            format!("/{slashed}")
        } else {
            slashed
        }
        .into_bytes()
    };
    // An absolute path after an empty authority (`file:///…`), so that a
    // path starting with `//` is not read as a host.
    let mut uri = String::from(if bytes.first() == Some(&b'/') {
        "file://"
    } else {
        "file:"
    });
    for b in bytes {
        if b.is_ascii_alphanumeric() || b"-._~/".contains(&b) {
            uri.push(b as char);
        } else {
            uri += &format!("%{b:02X}");
        }
    }
    uri + "?mode=ro&immutable=1"
}

/// Opens `file` read-only and immutable, after checking that it is a
/// regular file and that no unmerged `-wal` file lies beside it (an
/// immutable database is read without its write-ahead log).
fn open_database(file: &Path) -> Result<Connection> {
    crate::core::files::require_regular_file(file)?;
    let mut wal = file.as_os_str().to_owned();
    wal.push("-wal");
    if std::fs::metadata(&wal).is_ok_and(|m| m.len() > 0) {
        return Err(Error::input(
            file,
            format!(
                "{} beside it holds writes not yet merged into the database (a recording in WAL mode that was not closed): \
                 rlcnn reads bags read-only and does not replay the log; merge it first (sqlite3 FILE 'PRAGMA wal_checkpoint;', \
                 on a copy if the bag must stay as recorded)",
                Path::new(&wal).display()
            ),
        ));
    }
    let flags = OpenFlags::SQLITE_OPEN_READ_ONLY
        | OpenFlags::SQLITE_OPEN_URI
        | OpenFlags::SQLITE_OPEN_NO_MUTEX;
    Connection::open_with_flags(immutable_uri(file), flags)
        .map_err(|e| Error::input(file, database_error(&e)))
}

/// An SQLite error in words; "not a database" says what was expected.
fn database_error(e: &rusqlite::Error) -> String {
    match e.sqlite_error_code() {
        Some(ErrorCode::NotADatabase) => {
            "not an SQLite database (a rosbag2 .db3 file is one)".to_string()
        }
        Some(ErrorCode::DatabaseCorrupt) => format!("a corrupt SQLite database ({e})"),
        _ => format!("SQLite: {e}"),
    }
}

/// The `topics` table of `file`, after checking that it and `messages`
/// are there with the columns rlcnn reads.
fn topic_rows(file: &Path, connection: &Connection) -> Result<Vec<TopicRow>> {
    let bad = |e: rusqlite::Error| Error::input(file, database_error(&e));
    let tables: Vec<String> = connection
        .prepare("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
        .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
        .map_err(bad)?;
    for (table, columns) in [
        (
            "topics",
            &["id", "name", "type", "serialization_format"][..],
        ),
        ("messages", &["id", "topic_id", "timestamp", "data"][..]),
    ] {
        if !tables.iter().any(|t| t == table) {
            return Err(Error::input(
                file,
                format!(
                    "an SQLite database but not a rosbag2 one: no {table} table ({})",
                    if tables.is_empty() {
                        "it has no table".to_string()
                    } else {
                        format!("its tables: {}", tables.join(", "))
                    }
                ),
            ));
        }
        let found: Vec<String> = connection
            .prepare(&format!("SELECT name FROM pragma_table_info('{table}')"))
            .and_then(|mut s| s.query_map([], |r| r.get(0))?.collect())
            .map_err(bad)?;
        if let Some(missing) = columns.iter().find(|c| !found.iter().any(|f| f == *c)) {
            return Err(Error::input(
                file,
                format!(
                    "not a rosbag2 database: its {table} table has no {missing} column (its columns: {})",
                    found.join(", ")
                ),
            ));
        }
    }
    let mut statement = connection
        .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
        .map_err(bad)?;
    let mut rows = statement.query([]).map_err(bad)?;
    let mut topics = Vec::new();
    while let Some(row) = rows.next().map_err(bad)? {
        let id: i64 = row.get(0).map_err(bad)?;
        let text = |i: usize, what: &str| -> Result<String> {
            row.get::<_, String>(i)
                .map_err(|e| Error::input(file, format!("topics table, id {id}: its {what}: {e}")))
        };
        topics.push(TopicRow {
            id,
            name: text(1, "name")?,
            type_name: text(2, "type")?,
            serialization_format: text(3, "serialization_format")?,
        });
    }
    Ok(topics)
}

/// A message row: its id, `timestamp` (ns) and data.
struct MessageRow {
    id: i64,
    timestamp_ns: i64,
    data: Vec<u8>,
}

/// What a reading thread sends: a batch of rows in order, or why it stopped.
type Batch = std::result::Result<Vec<MessageRow>, String>;

/// The topic's messages of one file, in `timestamp` order, read by a
/// thread of its own.
struct FileStream {
    file: PathBuf,
    batches: Receiver<Batch>,
    pending: VecDeque<MessageRow>,
    /// No more batches: the thread has sent its last.
    done: bool,
    /// Stops the thread's query when the recording is dropped unread.
    interrupt: rusqlite::InterruptHandle,
}

impl FileStream {
    fn start(file: PathBuf, connection: Connection, topic_ids: Vec<i64>) -> Result<Self> {
        let interrupt = connection.get_interrupt_handle();
        let (sender, batches) = sync_channel::<Batch>(BATCHES_AHEAD);
        std::thread::Builder::new()
            .name("rlcnn-db3".into())
            .spawn(move || {
                // An error ends the stream; a receiver gone (the recording
                // dropped) ends the thread at its next send.
                if let Err(e) = stream_rows(&connection, &topic_ids, &mut |batch| {
                    sender.send(Ok(batch)).is_ok()
                }) {
                    let _ = sender.send(Err(e));
                }
            })
            .map_err(|e| Error::io(&file, e))?;
        Ok(FileStream {
            file,
            batches,
            pending: VecDeque::new(),
            done: false,
            interrupt,
        })
    }

    /// The next row's (timestamp, id), reading a batch when none is pending;
    /// `None` once the file has no more.
    fn front(&mut self) -> Result<Option<(i64, i64)>> {
        while self.pending.is_empty() && !self.done {
            match self.batches.recv() {
                Ok(Ok(batch)) => self.pending.extend(batch),
                Ok(Err(e)) => {
                    self.done = true;
                    return Err(Error::input(&self.file, e));
                }
                Err(_) => self.done = true,
            }
        }
        Ok(self.pending.front().map(|r| (r.timestamp_ns, r.id)))
    }
}

impl Drop for FileStream {
    fn drop(&mut self) {
        self.interrupt.interrupt();
    }
}

/// Runs the topic's query on `connection`, handing `send` batches of rows
/// until it returns false; errors name the row.
fn stream_rows(
    connection: &Connection,
    topic_ids: &[i64],
    send: &mut dyn FnMut(Vec<MessageRow>) -> bool,
) -> std::result::Result<(), String> {
    let ids = topic_ids
        .iter()
        .map(i64::to_string)
        .collect::<Vec<_>>()
        .join(", ");
    // Ordered as rosbag2 plays a bag back; `timestamp_idx` (which rosbag2
    // creates) serves the order, and the row id breaks ties as written.
    let sql = format!(
        "SELECT id, timestamp, data FROM messages WHERE topic_id IN ({ids}) ORDER BY timestamp, id"
    );
    let after = |last: Option<i64>| match last {
        Some(id) => format!("after messages row id {id}"),
        None => "at the first message".to_string(),
    };
    let mut statement = connection.prepare(&sql).map_err(|e| database_error(&e))?;
    let mut rows = statement.query([]).map_err(|e| database_error(&e))?;
    let mut batch = Vec::with_capacity(BATCH_ROWS);
    let mut last = None;
    loop {
        let row = match rows.next() {
            Ok(Some(row)) => row,
            Ok(None) => break,
            Err(e) => return Err(format!("{} {}", database_error(&e), after(last))),
        };
        let id: i64 = row
            .get(0)
            .map_err(|e| format!("messages row {}: its id: {e}", after(last)))?;
        let timestamp_ns: i64 = row
            .get(1)
            .map_err(|e| format!("messages row id {id}: its timestamp: {e}"))?;
        let data = match row.get_ref(2) {
            Ok(rusqlite::types::ValueRef::Blob(b)) => b.to_vec(),
            Ok(other) => {
                return Err(format!(
                    "messages row id {id}: its data is {:?}, not a BLOB",
                    other.data_type()
                ))
            }
            Err(e) => return Err(format!("messages row id {id}: its data: {e}")),
        };
        last = Some(id);
        batch.push(MessageRow {
            id,
            timestamp_ns,
            data,
        });
        if batch.len() == BATCH_ROWS
            && !send(std::mem::replace(
                &mut batch,
                Vec::with_capacity(BATCH_ROWS),
            ))
        {
            return Ok(());
        }
    }
    if !batch.is_empty() {
        send(batch);
    }
    Ok(())
}

/// The IMU messages of one topic across a bag's files, in `timestamp` order.
pub struct SqliteRows {
    /// The bag: a `.db3` file or a folder.
    path: PathBuf,
    /// The files that hold the topic, in the bag's order.
    streams: Vec<FileStream>,
    topic: String,
    time_source: TimeSource,
    /// Messages on the topic so far.
    messages: usize,
    /// The last message's file (index into `streams`) and row id.
    last: Option<(usize, i64)>,
}

/// The first bytes of a zstd frame: a message compressed by a recorder
/// run with `--compression-mode message`.
const ZSTD_MAGIC: [u8; 4] = [0x28, 0xb5, 0x2f, 0xfd];

impl TimedRows for SqliteRows {
    fn next_row(&mut self) -> Result<Option<(f64, Sample)>> {
        // The earliest front among the files; on equal timestamps the
        // earlier file first.
        let mut next: Option<(usize, (i64, i64))> = None;
        for (i, stream) in self.streams.iter_mut().enumerate() {
            if let Some(key) = stream.front()? {
                if next.is_none_or(|(_, best)| key.0 < best.0) {
                    next = Some((i, key));
                }
            }
        }
        let Some((i, _)) = next else {
            if self.messages == 0 {
                return Err(Error::input(
                    &self.path,
                    format!(
                        "no message on {}: the topic is in the topics table, but no row of messages is on it",
                        self.topic
                    ),
                ));
            }
            return Ok(None);
        };
        let stream = &mut self.streams[i];
        let row = stream.pending.pop_front().expect("a front was found");
        self.messages += 1;
        self.last = Some((i, row.id));
        let n = self.messages;
        let topic = &self.topic;
        let imu = decode_imu(&row.data).map_err(|e| {
            let hint = if row.data.starts_with(&ZSTD_MAGIC) {
                " (the data is zstd-compressed: a bag recorded with --compression-mode message; rlcnn reads uncompressed bags)"
            } else {
                ""
            };
            Error::input(
                &stream.file,
                format!("message {n} on {topic} (messages row id {}): {e}{hint}", row.id),
            )
        })?;
        let time_s = match self.time_source {
            TimeSource::Header => imu.stamp_s,
            TimeSource::Log => row.timestamp_ns as f64 * 1e-9,
        };
        Ok(Some((time_s, imu.sample)))
    }

    fn position(&self) -> String {
        match self.last {
            Some((i, id)) => format!(
                "message {} on {} ({}, messages row id {id})",
                self.messages,
                self.topic,
                self.streams[i].file.display()
            ),
            None => format!("message {} on {}", self.messages, self.topic),
        }
    }
}

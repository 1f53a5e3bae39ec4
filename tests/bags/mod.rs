//! What `rosbag2.rs` and `bad_input_bags.rs` share: rosbag2 sqlite3
//! databases (`.db3`) written here through SQLite with ROS 2 Humble's
//! schema, bag folders with their `metadata.yaml`, and a bag's bytes and
//! folder listing, to show a run left them as they were.

// Each test file uses a part of these helpers.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rlcnn::pipeline::recording::{encode_imu, Recording};

pub const IMU: &str = "sensor_msgs/msg/Imu";
pub const STRING: &str = "std_msgs/msg/String";

/// A row of the `topics` table: id, name, type.
pub type Topic = (i64, &'static str, &'static str);

/// A row of the `messages` table: topic id, timestamp (ns), data.
pub type Message = (i64, i64, Vec<u8>);

/// ROS 2 Humble's rosbag2 sqlite3 schema (schema version 3), as its
/// recorder creates it.
pub const HUMBLE_SCHEMA: &str = "
    CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
    INSERT INTO schema VALUES (3, 'humble');
    CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
    CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
        serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
    CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,
        timestamp INTEGER NOT NULL, data BLOB NOT NULL);
";

/// Writes a `.db3` with Humble's schema, `topics` and `messages` (inserted
/// in the order given, so row ids follow it), and rosbag2's
/// `timestamp_idx` when `indexed`.
pub fn write_db3(path: &Path, topics: &[Topic], messages: &[Message], indexed: bool) {
    let mut db = rusqlite::Connection::open(path).unwrap();
    db.execute_batch(HUMBLE_SCHEMA).unwrap();
    if indexed {
        db.execute_batch("CREATE INDEX timestamp_idx ON messages (timestamp ASC);")
            .unwrap();
    }
    let tx = db.transaction().unwrap();
    for (id, name, type_name) in topics {
        tx.execute(
            "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '')",
            rusqlite::params![id, name, type_name],
        )
        .unwrap();
    }
    {
        let mut insert = tx
            .prepare("INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)")
            .unwrap();
        for (topic, timestamp, data) in messages {
            insert
                .execute(rusqlite::params![topic, timestamp, data])
                .unwrap();
        }
    }
    tx.commit().unwrap();
}

/// The IMU messages of `rec`'s samples `samples` on topic `topic`: sample
/// `i` stamped i / rate, received `lag_ns` later.
pub fn imu_messages(
    rec: &Recording,
    samples: impl IntoIterator<Item = usize>,
    topic: i64,
    lag_ns: i64,
) -> Vec<Message> {
    samples
        .into_iter()
        .map(|i| {
            let stamp = i as f64 / rec.sample_rate_hz;
            let ns = (stamp * 1e9).round() as i64 + lag_ns;
            (topic, ns, encode_imu(stamp, "imu_link", &rec.samples[i]))
        })
        .collect()
}

/// A `.db3` holding `rec` whole on /imu (topic 1), indexed.
pub fn write_imu_db3(path: &Path, rec: &Recording) {
    write_db3(
        path,
        &[(1, "/imu", IMU)],
        &imu_messages(rec, 0..rec.len(), 1, 0),
        true,
    );
}

/// A bag folder's `metadata.yaml` as ROS 2 Humble writes it (the keys rlcnn
/// reads among others), listing `files`.
pub fn write_metadata(bag: &Path, storage: &str, files: &[&str]) {
    let mut yaml = format!(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: {storage}\n  duration:\n    nanoseconds: 7000000000\n  starting_time:\n    nanoseconds_since_epoch: 0\n  message_count: 0\n  topics_with_message_count:\n    - topic_metadata:\n        name: /imu\n        type: sensor_msgs/msg/Imu\n        serialization_format: cdr\n        offered_qos_profiles: \"- history: 3\\n  depth: 0\"\n      message_count: 0\n  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n"
    );
    for f in files {
        yaml += &format!("    - {f}\n");
    }
    yaml += "  files:\n";
    for f in files {
        yaml += &format!("    - path: {f}\n      message_count: 0\n");
    }
    std::fs::write(bag.join("metadata.yaml"), yaml).unwrap();
}

/// Every file under `dir` (or `dir` itself, a file) with its bytes.
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    if dir.is_file() {
        out.insert(dir.to_path_buf(), std::fs::read(dir).unwrap());
        return out;
    }
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        out.extend(snapshot(&path));
    }
    out
}

//! Bad ROS 2 bags in rosbag2's sqlite3 storage, end to end through
//! `rlcnn score`: each is a clear error naming the file (and the table or
//! row), never a panic, a hang or a changed bag. The book's table
//! (docs/src/bad-input.md, "ROS 2 bags") lists the same cases by number.

mod bags;
mod common;

use std::path::Path;

use bags::*;
use common::bad_input::{gru_weights, score_cpu};
use common::cli::{s, stderr, stdout};

fn recording() -> rlcnn::pipeline::recording::Recording {
    common::synthetic_recording(6_000, &[800, 3_200], 5)
}

/// Scores `input` and returns (exit code, standard error, standard output).
fn run(weights: &Path, input: &Path, extra: &[&str]) -> (Option<i32>, String, String) {
    let mut args = vec!["--input", s(input)];
    args.extend_from_slice(extra);
    let o = score_cpu(weights, &args);
    (o.status.code(), stderr(&o), stdout(&o))
}

#[track_caller]
fn assert_refused(got: (Option<i32>, String, String), file: &str, needle: &str) {
    let (code, err, _) = got;
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains(file), "names {file}: {err}");
    assert!(err.contains(needle), "{needle}: {err}");
}

#[test]
fn case_r1_to_r3_a_db3_that_is_not_a_rosbag2_database_is_named_for_what_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let weights = gru_weights(d);
    // R1. Not SQLite: a CSV renamed, and an empty file.
    let text = d.join("text.db3");
    std::fs::write(&text, "t,ax,ay,az,gx,gy,gz\n0,0,0,9.81,0,0,0\n".repeat(200)).unwrap();
    assert_refused(
        run(&weights, &text, &[]),
        "text.db3",
        "not an SQLite database",
    );
    let empty = d.join("empty.db3");
    std::fs::write(&empty, "").unwrap();
    assert_refused(
        run(&weights, &empty, &[]),
        "empty.db3",
        "not a rosbag2 one: no topics table (it has no table)",
    );
    // R2. SQLite, but no messages table; a topics table without its type column.
    let no_messages = d.join("no_messages.db3");
    {
        let db = rusqlite::Connection::open(&no_messages).unwrap();
        db.execute_batch(
            "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT, type TEXT, serialization_format TEXT, offered_qos_profiles TEXT);
             CREATE TABLE schema(schema_version INTEGER, ros_distro TEXT);",
        )
        .unwrap();
    }
    assert_refused(
        run(&weights, &no_messages, &[]),
        "no_messages.db3",
        "an SQLite database but not a rosbag2 one: no messages table (its tables: schema, topics)",
    );
    let no_type = d.join("no_type.db3");
    {
        let db = rusqlite::Connection::open(&no_type).unwrap();
        db.execute_batch(
            "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT);
             CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, data BLOB);",
        )
        .unwrap();
    }
    assert_refused(
        run(&weights, &no_type, &[]),
        "no_type.db3",
        "its topics table has no type column (its columns: id, name)",
    );
    // R3. The topic named holds another type; or is not CDR.
    let rec = recording();
    let mixed = d.join("mixed.db3");
    let mut messages = imu_messages(&rec, 0..rec.len(), 1, 0);
    messages.push((2, 10, b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00".to_vec()));
    write_db3(
        &mixed,
        &[(1, "/imu", IMU), (2, "/chatter", STRING)],
        &messages,
        true,
    );
    assert_refused(
        run(&weights, &mixed, &["--topic", "/chatter"]),
        "mixed.db3",
        "topic /chatter is a \"std_msgs/msg/String\", not a sensor_msgs/msg/Imu (topics table, id 2)",
    );
    let db = rusqlite::Connection::open(&mixed).unwrap();
    db.execute(
        "UPDATE topics SET serialization_format = 'json' WHERE id = 1",
        [],
    )
    .unwrap();
    drop(db);
    assert_refused(
        run(&weights, &mixed, &[]),
        "mixed.db3",
        "topic /imu is encoded as \"json\", not cdr (topics table, id 1)",
    );
}

#[test]
fn case_r4_to_r6_corrupt_messages_an_empty_topic_and_a_cut_log_are_named_and_the_bag_is_unchanged()
{
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let weights = gru_weights(d);
    let rec = recording();
    // R4. A message cut short deep in the file: the collision before it
    // keeps its row, the file is listed as failed (exit 4), naming the row.
    let corrupt = d.join("corrupt.db3");
    let mut messages = imu_messages(&rec, 0..rec.len(), 1, 0);
    messages[2_500].2.truncate(40);
    write_db3(&corrupt, &[(1, "/imu", IMU)], &messages, true);
    let before = snapshot(d);
    let (code, err, out) = run(&weights, &corrupt, &[]);
    assert_eq!(code, Some(4), "{err}");
    assert!(
        err.contains("corrupt.db3")
            && err.contains(
                "message 2501 on /imu (messages row id 2501): 40 bytes end before its vectors"
            ),
        "{err}"
    );
    assert_eq!(
        out.lines().filter(|l| l.contains("corrupt.db3")).count(),
        1,
        "{out}"
    );
    // A message compressed by the recorder (--compression-mode message), at the start.
    let mut messages = imu_messages(&rec, 0..rec.len(), 1, 0);
    messages[1].2 = [0x28, 0xb5, 0x2f, 0xfd, 0, 0, 0, 0].repeat(40);
    let zstd = d.join("zstd.db3");
    write_db3(&zstd, &[(1, "/imu", IMU)], &messages, true);
    assert_refused(
        run(&weights, &zstd, &[]),
        "zstd.db3",
        "message 2 on /imu (messages row id 2): CDR encapsulation 28b5 is not XCDR1 (the data is zstd-compressed",
    );
    // R5. A topic with no message.
    let empty_topic = d.join("empty_topic.db3");
    write_db3(&empty_topic, &[(1, "/imu", IMU)], &[], true);
    assert_refused(
        run(&weights, &empty_topic, &[]),
        "empty_topic.db3",
        "no message on /imu: the topic is in the topics table, but no row of messages is on it",
    );
    // R6. A -wal file beside the database (a recorder that died in WAL
    // mode): refused, since reading immutably would not see what it holds.
    let wal_db = d.join("wal.db3");
    write_imu_db3(&wal_db, &rec);
    std::fs::write(d.join("wal.db3-wal"), [1u8; 64]).unwrap();
    assert_refused(
        run(&weights, &wal_db, &[]),
        "wal.db3-wal",
        "beside it holds writes not yet merged",
    );
    // No run changed a byte of a bag or left a file beside one.
    let after = snapshot(d);
    for (path, bytes) in &before {
        assert_eq!(after.get(path), Some(bytes), "{} changed", path.display());
    }
    for path in after.keys() {
        let name = path.file_name().unwrap().to_string_lossy();
        assert!(
            !name.ends_with("-shm")
                && !name.ends_with("-journal")
                && (name == "wal.db3-wal" || !name.ends_with("-wal")),
            "{name} was written beside a bag"
        );
    }
}

#[test]
fn case_r7_a_bag_folder_whose_metadata_does_not_fit_its_files_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let weights = gru_weights(d);
    let rec = recording();
    // R7. storage_identifier sqlite3 listing an .mcap file; an unknown storage;
    // a compressed bag; a listed file that is not there.
    let bag = d.join("bag");
    std::fs::create_dir(&bag).unwrap();
    write_imu_db3(&bag.join("bag_0.db3"), &rec);
    write_metadata(&bag, "sqlite3", &["bag_0.mcap"]);
    assert_refused(
        run(&weights, &bag, &[]),
        "metadata.yaml",
        "bag_0.mcap is not a .db3 file, as the sqlite3 storage writes",
    );
    write_metadata(&bag, "rosbag_v1", &["bag_0.db3"]);
    assert_refused(
        run(&weights, &bag, &[]),
        "metadata.yaml",
        "storage_identifier \"rosbag_v1\": rlcnn reads rosbag2's sqlite3 and mcap storages",
    );
    write_metadata(&bag, "sqlite3", &["bag_0.db3"]);
    let yaml = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    std::fs::write(
        bag.join("metadata.yaml"),
        yaml.replace("compression_format: \"\"", "compression_format: zstd")
            .replace("compression_mode: \"\"", "compression_mode: MESSAGE"),
    )
    .unwrap();
    assert_refused(
        run(&weights, &bag, &[]),
        "metadata.yaml",
        "a compressed bag (compression_mode MESSAGE, compression_format \"zstd\")",
    );
    write_metadata(&bag, "sqlite3", &["bag_0.db3", "bag_1.db3"]);
    assert_refused(run(&weights, &bag, &[]), "bag_1.db3", "No such file");
    // With the metadata right, the same folder reads.
    write_metadata(&bag, "sqlite3", &["bag_0.db3"]);
    let (code, err, out) = run(&weights, &bag, &[]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(out.lines().count(), 3, "{out}");
}

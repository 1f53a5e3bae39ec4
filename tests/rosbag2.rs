//! ROS 2 bags in rosbag2's sqlite3 storage (`.db3`, the default up to
//! Humble) score like the same samples in the mcap storage and in CSV: the
//! same rows, onset times and answers, with the topic found or named as for
//! MCAP, either clock, messages ordered by timestamp across split files, and
//! the bag left byte for byte as it was. The bags are written by the
//! third-party `rosbags` library (PyPI, in a cached virtual environment that
//! `tools/python-env.sh` makes) in both storages from the same samples, and
//! by this test through SQLite, so the reader is also checked without Python.

mod bags;
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use bags::*;
use common::bad_input::HEADER;
use common::cli::{answers, init_weights, rlcnn, s, score_input as score, stderr, stdout};
use rlcnn::pipeline::recording::{encode_imu, Recording};

/// The Python of the cached environment with `rosbags`. Fails, saying how
/// to get one, where it cannot be made.
fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        let out = Command::new("bash")
            .args(["tools/python-env.sh", "tools/requirements-rosbags.txt"])
            .output()
            .expect("bash runs tools/python-env.sh");
        assert!(
            out.status.success(),
            "this test needs python3 (with venv) and PyPI to install rosbags \
             into a cached environment (tools/python-env.sh; Debian: apt-get install python3-venv):\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        PathBuf::from(stdout.lines().last().expect("the script prints the python").trim())
    })
}

/// Writes the CSV `csv` as a bag folder `out` in `storage` with rosbags.
fn rosbags_write(csv: &Path, out: &Path, storage: &str, extra: &[&str]) {
    let o = Command::new(python())
        .arg("tools/rosbags_write.py")
        .args(["--csv", s(csv), "--out", s(out), "--storage", storage])
        .args(extra)
        .output()
        .expect("python runs");
    assert!(
        o.status.success(),
        "tools/rosbags_write.py {storage}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

fn recording() -> Recording {
    let onsets: Vec<usize> = (0..6).map(|k| 800 + k * 1600).collect();
    common::synthetic_recording(10_500, &onsets, 21)
}

fn onset_times(csv: &str) -> Vec<f64> {
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').nth(4).unwrap().parse().unwrap())
        .collect()
}

/// A `score` CSV's rows without their source column (field 1): what two
/// files of the same messages must share exactly.
fn rows_without_source(csv: &str) -> Vec<String> {
    csv.lines()
        .skip(1)
        .map(|l| {
            let mut f: Vec<&str> = l.split(',').collect();
            f.remove(1);
            f.join(",")
        })
        .collect()
}

fn scored(weights: &Path, input: &Path, extra: &[&str]) -> String {
    let o = score(weights, input, extra);
    assert!(o.status.success(), "{}: {}", input.display(), stderr(&o));
    stdout(&o)
}

fn assert_times_close(got: &[f64], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (a, b) in got.iter().zip(want) {
        // Printed to the µs; the stamps are whole nanoseconds, so the
        // measured rate differs from the CSV's in its last digits.
        assert!((a - b).abs() < 2.5e-6, "{what}: onset time {a} against {b}");
    }
}

#[test]
fn a_bag_rosbags_writes_in_sqlite3_scores_as_in_mcap_and_as_the_csv_and_is_left_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let csv = dir.path().join("rec.csv");
    std::fs::write(&csv, common::csv_of(&rec, HEADER)).unwrap();
    let want = scored(&weights, &csv, &[]);
    assert_eq!(answers(&want).len(), 6, "{want}");
    // Received 5 ms after each stamp by a clock running 0.1 % fast; a
    // String topic beside the Imu one is passed over.
    let lagged = ["--chatter", "--lag-s", "0.005", "--drift", "0.001"];
    let sqlite = dir.path().join("bag_sqlite");
    let mcap = dir.path().join("bag_mcap");
    rosbags_write(&csv, &sqlite, "sqlite3", &lagged);
    rosbags_write(&csv, &mcap, "mcap", &lagged);
    assert!(sqlite.join("bag_sqlite.db3").is_file());
    let before = snapshot(dir.path());

    let from_sqlite = scored(&weights, &sqlite, &[]);
    let from_mcap = scored(&weights, &mcap, &[]);
    assert_eq!(answers(&from_sqlite), answers(&want));
    assert_eq!(
        rows_without_source(&from_sqlite),
        rows_without_source(&from_mcap)
    );
    assert_times_close(&onset_times(&from_sqlite), &onset_times(&want), "sqlite3");
    // The bare .db3 is the same recording as its folder.
    let bare = scored(&weights, &sqlite.join("bag_sqlite.db3"), &[]);
    assert_eq!(
        rows_without_source(&bare),
        rows_without_source(&from_sqlite)
    );
    assert!(bare.contains("bag_sqlite.db3"), "{bare}");

    // The receive time: the same in both storages, every onset time
    // stretched by the clock's 0.1 %.
    let log = ["--time-source", "log"];
    let sqlite_log = scored(&weights, &sqlite, &log);
    assert_eq!(
        rows_without_source(&sqlite_log),
        rows_without_source(&scored(&weights, &mcap, &log))
    );
    let (header, log) = (onset_times(&from_sqlite), onset_times(&sqlite_log));
    assert_eq!(header.len(), log.len());
    for (h, l) in header.iter().zip(&log) {
        assert!((l - h * (1.0 + 1e-3)).abs() < 2e-6, "{h} {l}");
    }

    // segment (what `dataset build` reads recordings through) cuts the same
    // windows from the bag as from the CSV.
    let segment = |input: &Path, name: &str| -> Vec<u8> {
        let windows = dir.path().join(format!("{name}.npy"));
        let index = dir.path().join(format!("{name}.csv"));
        let o = rlcnn(&[
            "segment",
            s(input),
            "--output",
            s(&windows),
            "--index",
            s(&index),
            "-q",
        ]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        std::fs::read(&windows).unwrap()
    };
    let from_csv = segment(&csv, "csv-windows");
    assert_eq!(segment(&sqlite, "sqlite-windows"), from_csv);

    // Nothing in the bag folders changed, nothing was added beside the
    // databases (no -wal, -shm or -journal file).
    let after = snapshot(dir.path());
    for (path, bytes) in &before {
        assert_eq!(after.get(path), Some(bytes), "{} changed", path.display());
    }
    let added: Vec<&PathBuf> = after
        .keys()
        .filter(|p| !before.contains_key(*p) && p.starts_with(&sqlite))
        .collect();
    assert!(added.is_empty(), "{added:?}");
}

/// Writes `rec` as a two-file bag whose files overlap in time: file 0
/// holds samples up to `cut` and the odd ones of the 40 after it, file 1
/// the even ones and the rest; file 1's rows are inserted out of
/// timestamp order and only file 0 has rosbag2's timestamp index.
fn write_split_bag(bag: &Path, rec: &Recording, cut: usize) {
    std::fs::create_dir(bag).unwrap();
    let topics = [(1, "/chatter", STRING), (2, "/imu", IMU)];
    let overlap = cut..cut + 40;
    let mut first = imu_messages(
        rec,
        (0..cut).chain(overlap.clone().filter(|i| i % 2 == 1)),
        2,
        0,
    );
    first.push((
        1,
        1_000_000,
        b"\x00\x01\x00\x00\x06\x00\x00\x00hello\x00".to_vec(),
    ));
    write_db3(&bag.join("bag_0.db3"), &topics, &first, true);
    // Topic ids are per file: /imu is 1 here.
    let mut second = imu_messages(rec, cut + 40..rec.len(), 1, 0);
    second.extend(imu_messages(
        rec,
        overlap.filter(|i| i % 2 == 0).rev(),
        1,
        0,
    ));
    write_db3(&bag.join("bag_1.db3"), &[(1, "/imu", IMU)], &second, false);
    write_metadata(bag, "sqlite3", &["bag_0.db3", "bag_1.db3"]);
}

#[test]
fn a_bag_written_through_sqlite_is_read_in_timestamp_order_across_its_split_files() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let csv = dir.path().join("rec.csv");
    std::fs::write(&csv, common::csv_of(&rec, HEADER)).unwrap();
    let want = scored(&weights, &csv, &[]);
    // Split inside a collision's window: the window spans both files.
    let bag = dir.path().join("bag");
    write_split_bag(&bag, &rec, 800 + 2 * 1600 + 100);
    let before = snapshot(dir.path());
    for time_source in ["header", "log"] {
        let got = scored(&weights, &bag, &["--time-source", time_source]);
        assert_eq!(answers(&got), answers(&want), "{time_source}");
        assert_times_close(&onset_times(&got), &onset_times(&want), time_source);
    }
    // One file alone: a bare .db3, written by the same code.
    let single = dir.path().join("single.db3");
    write_imu_db3(&single, &rec);
    assert_eq!(answers(&scored(&weights, &single, &[])), answers(&want));
    // A folder of recordings takes its .db3 files and bag folders.
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    write_imu_db3(&data.join("a.db3"), &rec);
    write_split_bag(&data.join("b"), &rec, 5_000);
    let out = scored(&weights, &data, &[]);
    assert_eq!(
        out.lines().filter(|l| l.contains("a.db3")).count(),
        6,
        "{out}"
    );
    assert_eq!(
        out.lines().filter(|l| l.contains("/b,")).count(),
        6,
        "{out}"
    );
    let after = snapshot(dir.path());
    for (path, bytes) in &before {
        assert_eq!(after.get(path), Some(bytes), "{} changed", path.display());
    }
    let added: Vec<&PathBuf> = after
        .keys()
        .filter(|p| !before.contains_key(*p) && p.starts_with(&bag))
        .collect();
    assert!(added.is_empty(), "{added:?}");
}

#[test]
fn the_topic_is_found_or_named_as_for_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let two = dir.path().join("two.db3");
    let mut messages = imu_messages(&rec, 0..rec.len(), 1, 0);
    messages.extend(imu_messages(&rec, (0..rec.len()).step_by(10), 2, 0));
    write_db3(
        &two,
        &[(1, "/imu", IMU), (2, "/imu2", IMU), (3, "/chatter", STRING)],
        &messages,
        true,
    );
    let o = score(&weights, &two, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("two.db3")
            && stderr(&o)
                .contains("2 sensor_msgs/msg/Imu topics: /imu, /imu2; name one with --topic"),
        "{}",
        stderr(&o)
    );
    let got = scored(&weights, &two, &["--topic", "/imu"]);
    assert_eq!(answers(&got).len(), 6, "{got}");
    let o = score(&weights, &two, &["--topic", "/nope"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("no topic \"/nope\"; its topics: /chatter (std_msgs/msg/String), /imu (sensor_msgs/msg/Imu), /imu2 (sensor_msgs/msg/Imu)"),
        "{}",
        stderr(&o)
    );
    // No Imu topic at all: named, with the topics there.
    let none = dir.path().join("none.db3");
    write_db3(
        &none,
        &[(1, "/chatter", STRING)],
        &[(1, 5, encode_imu(0.0, "x", &[0.0; 6]))],
        true,
    );
    let o = score(&weights, &none, &[]);
    assert!(
        stderr(&o).contains("no sensor_msgs/msg/Imu topic; its topics: /chatter (std_msgs/msg/String) (name one with --topic)"),
        "{}",
        stderr(&o)
    );
}

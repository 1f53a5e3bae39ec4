//! ROS 2 recordings (MCAP files and rosbag2 folders of sensor_msgs/msg/Imu)
//! score like CSV ones: the same collisions, sample numbers and answers,
//! whatever the chunking and compression, with the topic found or named, and
//! clear errors for a second IMU topic, another type on the topic, a cut-off
//! file and a rate the model cannot use. Every file is written here with the
//! `mcap` crate's writer.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::bad_input::HEADER;
use common::cli::{answers, init_weights, rlcnn, s, score_input as score, stderr, stdout};
use rlcnn::pipeline::recording::{encode_imu, Recording};

const IMU: &str = "sensor_msgs/msg/Imu";

struct Bag {
    compression: Option<mcap::Compression>,
    chunked: bool,
    /// Extra channels: (topic, schema name), each with a message per 10 samples.
    extra: Vec<(&'static str, &'static str)>,
    /// Log time minus header stamp, seconds.
    log_lag_s: f64,
    /// The log clock's rate error: its time runs `1 + log_drift` times the stamps'.
    log_drift: f64,
}

impl Default for Bag {
    fn default() -> Self {
        Bag {
            compression: Some(mcap::Compression::Zstd),
            chunked: true,
            extra: vec![],
            log_lag_s: 0.0,
            log_drift: 0.0,
        }
    }
}

/// Writes `rec`'s samples `range` as IMU messages on /imu (stamped
/// start + i / rate) into an MCAP file.
fn write_mcap(path: &Path, rec: &Recording, range: std::ops::Range<usize>, bag: &Bag) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut writer = mcap::WriteOptions::new()
        .compression(bag.compression)
        .use_chunks(bag.chunked)
        .chunk_size(Some(64 * 1024))
        .create(file)
        .unwrap();
    let schema = writer.add_schema(IMU, "ros2msg", b"# Imu").unwrap();
    let imu = writer
        .add_channel(schema, "/imu", "cdr", &BTreeMap::new())
        .unwrap();
    let extra: Vec<u16> = bag
        .extra
        .iter()
        .map(|(topic, ty)| {
            let schema = writer.add_schema(ty, "ros2msg", b"").unwrap();
            writer
                .add_channel(schema, topic, "cdr", &BTreeMap::new())
                .unwrap()
        })
        .collect();
    for i in range {
        let stamp = i as f64 / rec.sample_rate_hz;
        let log_time = ((stamp * (1.0 + bag.log_drift) + bag.log_lag_s) * 1e9).round() as u64;
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            sequence: i as u32,
            log_time,
            publish_time: log_time,
        };
        writer
            .write_to_known_channel(
                &header(imu),
                &encode_imu(stamp, "imu_link", &rec.samples[i]),
            )
            .unwrap();
        if i % 10 == 0 {
            for &channel in &extra {
                // The IMU message of another sensor, or any bytes for other types.
                let data = encode_imu(stamp, "other", &[0.0, 0.0, 9.81, 0.0, 0.0, 0.0]);
                writer
                    .write_to_known_channel(&header(channel), &data)
                    .unwrap();
            }
        }
    }
    writer.finish().unwrap();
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

#[test]
fn mcap_recordings_score_like_the_same_samples_in_csv_however_they_are_chunked() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let csv = dir.path().join("rec.csv");
    std::fs::write(&csv, common::csv_of(&rec, HEADER)).unwrap();
    let want = score(&weights, &csv, &[]);
    assert!(want.status.success(), "{}", stderr(&want));
    let want = stdout(&want);
    assert_eq!(answers(&want).len(), 6, "{want}");
    let layouts = [
        ("zstd", Some(mcap::Compression::Zstd), true),
        ("lz4", Some(mcap::Compression::Lz4), true),
        ("chunked", None, true),
        ("flat", None, false),
    ];
    for (name, compression, chunked) in layouts {
        let path = dir.path().join(format!("{name}.mcap"));
        let bag = Bag {
            compression,
            chunked,
            // A second topic of another type is ignored.
            extra: vec![("/chatter", "std_msgs/msg/String")],
            ..Bag::default()
        };
        write_mcap(&path, &rec, 0..rec.len(), &bag);
        let got = score(&weights, &path, &[]);
        assert!(got.status.success(), "{name}: {}", stderr(&got));
        let got = stdout(&got);
        assert_eq!(answers(&got), answers(&want), "{name}");
        for (a, b) in onset_times(&got).iter().zip(onset_times(&want)) {
            // Printed to the µs; the stamps are whole nanoseconds, so the
            // measured rate differs from the CSV's in its last digits.
            assert!((a - b).abs() < 2.5e-6, "{name}: onset time {a} against {b}");
        }
    }
}

#[test]
fn a_rosbag2_folder_is_one_recording_across_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let whole = dir.path().join("whole.mcap");
    write_mcap(&whole, &rec, 0..rec.len(), &Bag::default());
    let bag = dir.path().join("bag");
    std::fs::create_dir(&bag).unwrap();
    // Split inside a collision's window: the window spans both files.
    let cut = 800 + 2 * 1600 + 100;
    write_mcap(&bag.join("bag_0.mcap"), &rec, 0..cut, &Bag::default());
    write_mcap(
        &bag.join("bag_1.mcap"),
        &rec,
        cut..rec.len(),
        &Bag::default(),
    );
    std::fs::write(
        bag.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n  relative_file_paths:\n    - bag_0.mcap\n    - bag_1.mcap\n  duration:\n    nanoseconds: 7000000000\n",
    )
    .unwrap();
    let want = stdout(&score(&weights, &whole, &[]));
    let got = score(&weights, &bag, &[]);
    assert!(got.status.success(), "{}", stderr(&got));
    assert_eq!(answers(&stdout(&got)), answers(&want));
}

#[test]
fn the_topic_is_found_or_named_and_the_log_time_can_be_used() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let two = dir.path().join("two.mcap");
    write_mcap(
        &two,
        &rec,
        0..rec.len(),
        &Bag {
            extra: vec![("/imu2", IMU)],
            ..Bag::default()
        },
    );
    let o = score(&weights, &two, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("2 sensor_msgs/msg/Imu topics: /imu, /imu2; name one with --topic"),
        "{}",
        stderr(&o)
    );
    let o = score(&weights, &two, &["--topic", "/imu"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(answers(&stdout(&o)).len(), 6);
    let o = score(&weights, &two, &["--topic", "/nope"]);
    assert!(stderr(&o).contains("no topic \"/nope\"; its topics: /imu (sensor_msgs/msg/Imu), /imu2 (sensor_msgs/msg/Imu)"), "{}", stderr(&o));
    // The log time, 5 ms behind each stamp (which onset times, counted from
    // the first stamp of the clock used, do not show) and running 0.1 %
    // fast, stretches every onset time by 0.1 %.
    let lagged = dir.path().join("lagged.mcap");
    write_mcap(
        &lagged,
        &rec,
        0..rec.len(),
        &Bag {
            log_lag_s: 0.005,
            log_drift: 1e-3,
            ..Bag::default()
        },
    );
    let header = onset_times(&stdout(&score(&weights, &lagged, &[])));
    let log = onset_times(&stdout(&score(
        &weights,
        &lagged,
        &["--time-source", "log"],
    )));
    assert_eq!(header.len(), log.len());
    for (h, l) in header.iter().zip(&log) {
        assert!((l - h * (1.0 + 1e-3)).abs() < 2e-6, "{h} {l}");
    }
}

#[test]
fn another_type_on_the_topic_a_cut_off_file_and_a_wrong_rate_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    // A String channel on /imu as well.
    let mixed = dir.path().join("mixed.mcap");
    write_mcap(
        &mixed,
        &rec,
        0..rec.len(),
        &Bag {
            extra: vec![("/imu", "std_msgs/msg/String")],
            ..Bag::default()
        },
    );
    let o = score(&weights, &mixed, &["--topic", "/imu"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("is a \"std_msgs/msg/String\", not a sensor_msgs/msg/Imu"),
        "{}",
        stderr(&o)
    );
    // Cut off mid-way (a recorder that died): the collisions before the cut
    // keep their rows, the file is listed as failed (exit 4).
    let whole = dir.path().join("whole.mcap");
    write_mcap(&whole, &rec, 0..rec.len(), &Bag::default());
    let bytes = std::fs::read(&whole).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let o = rlcnn(&[
        "score",
        "--weights",
        s(&weights),
        "--input",
        s(&cut),
        s(&whole),
        "--backend",
        "cpu",
        "-q",
    ]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    assert!(stderr(&o).contains("cut.mcap"), "{}", stderr(&o));
    assert!(stderr(&o).contains("truncated"), "{}", stderr(&o));
    let out = stdout(&o);
    let kept = out.lines().filter(|l| l.contains("cut.mcap")).count();
    assert!(kept > 0 && kept < 6, "{out}");
    assert_eq!(out.lines().filter(|l| l.contains("whole.mcap")).count(), 6);
    // Samples at 1 000 Hz for a 1 500 Hz model: refused, as for CSV.
    let slow = common::synthetic_recording_at(6_000, &[900], 3, 1000.0);
    let slow_path = dir.path().join("slow.mcap");
    write_mcap(&slow_path, &slow, 0..slow.len(), &Bag::default());
    let o = score(&weights, &slow_path, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("sampled at 1000.000 Hz"),
        "{}",
        stderr(&o)
    );
    let o = score(&weights, &slow_path, &["--resample"]);
    assert!(matches!(o.status.code(), Some(0 | 3)), "{}", stderr(&o));
}

#[test]
fn a_folder_of_recordings_takes_its_mcap_files_and_bags() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    write_mcap(&data.join("a.mcap"), &rec, 0..rec.len(), &Bag::default());
    std::fs::write(data.join("b.csv"), common::csv_of(&rec, HEADER)).unwrap();
    let o = score(&weights, &data, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    let sources: std::collections::BTreeSet<PathBuf> = out
        .lines()
        .skip(1)
        .map(|l| PathBuf::from(l.split(',').nth(1).unwrap()))
        .collect();
    assert_eq!(sources.len(), 2, "{out}");
}

#[test]
fn a_sharded_run_scores_an_mcap_file_whole_in_one_shard_and_merges_to_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let rec = recording();
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    write_mcap(&data.join("a.mcap"), &rec, 0..rec.len(), &Bag::default());
    std::fs::write(data.join("b.csv"), common::csv_of(&rec, HEADER)).unwrap();
    let single = dir.path().join("single.csv");
    let o = score(&weights, &data, &["--output", s(&single)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let parts: Vec<PathBuf> = (1..=3)
        .map(|k| {
            let part = dir.path().join(format!("part-{k}.csv"));
            let o = score(
                &weights,
                &data,
                &["--shard", &format!("{k}/3"), "--output", s(&part)],
            );
            assert!(o.status.success(), "{k}: {}", stderr(&o));
            part
        })
        .collect();
    // The MCAP file (cannot be cut) is in exactly one part, whole.
    let holding: Vec<usize> = parts
        .iter()
        .map(|p| {
            std::fs::read_to_string(p)
                .unwrap()
                .matches("a.mcap")
                .count()
        })
        .collect();
    assert_eq!(holding.iter().filter(|&&n| n > 0).count(), 1, "{holding:?}");
    assert_eq!(holding.iter().sum::<usize>(), 6, "{holding:?}");
    let merged = dir.path().join("merged.csv");
    let mut args = vec!["merge", "--output", s(&merged), "-q"];
    args.extend(parts.iter().map(|p| s(p)));
    let o = rlcnn(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(&merged).unwrap(),
        std::fs::read(&single).unwrap()
    );
}

//! Sharding by bytes with cuts inside files (`score --shard K/N`): every
//! collision of a recording is found by exactly one part, with the sample
//! number, time and window a scan of the whole file gives, wherever the cuts
//! fall (on an onset, just before or after one, inside a window, near a gap);
//! the parts tile the inputs and balance them; and `rlcnn merge` rebuilds a
//! single run's output byte for byte, refusing parts that are not one run's.

mod common;

use std::path::{Path, PathBuf};

use common::bad_input::{csv_timed, HEADER};
use common::cli::{init_weights, init_weights_with, rlcnn, s, stderr};
use rlcnn::core::layout::Layout;
use rlcnn::pipeline::collisions::{Collision, CollisionScanner};
use rlcnn::pipeline::resample::{AtModelRate, RecordingOptions};
use rlcnn::pipeline::segment::DetectorParams;
use rlcnn::pipeline::shard::{FilePart, Shard};

/// Small noise blocks, so that a short file holds many and the cuts fall
/// blocks away from the start (the resumed reads are exercised, not the
/// read-from-the-start fallback).
fn params() -> DetectorParams {
    DetectorParams {
        noise_block_samples: 2048,
        ..DetectorParams::default()
    }
}

fn options() -> RecordingOptions {
    RecordingOptions {
        csv: Default::default(),
        npy_rate_hz: common::RATE,
        resample: false,
        mcap: Default::default(),
    }
}

fn scan(path: &Path, part: Option<&FilePart>) -> Vec<Collision> {
    let mut scanner = match part {
        None => CollisionScanner::new(
            AtModelRate::open(path, &options(), common::RATE).unwrap(),
            params(),
            30,
        )
        .unwrap(),
        Some(part) => {
            match CollisionScanner::for_part(path, &options(), common::RATE, params(), 30, part)
                .unwrap()
            {
                Some(scanner) => scanner,
                None => return Vec::new(),
            }
        }
    };
    let mut all = Vec::new();
    while let Some(found) = scanner.next_collisions(777).unwrap() {
        all.extend(found);
    }
    all
}

/// (onset sample, onset time bits, window values or reason) of each collision.
fn key(c: &Collision) -> (usize, u64, String) {
    let window = match &c.window {
        Ok(w) => format!("{:?}", w.values()),
        Err(r) => r.to_string(),
    };
    (c.onset_sample, c.onset_time_s.to_bits(), window)
}

/// Cuts at these bytes; each part scanned on its own; their collisions, in order.
fn scan_cut(path: &Path, cuts: &[u64]) -> Vec<Collision> {
    let size = std::fs::metadata(path).unwrap().len();
    let mut edges = vec![0];
    edges.extend(cuts.iter().copied().filter(|&c| c > 0 && c < size));
    edges.push(size);
    let mut all = Vec::new();
    for (i, pair) in edges.windows(2).enumerate() {
        let part = FilePart {
            bytes: pair[0]..pair[1],
            file_bytes: size,
            owns_start: i == 0,
        };
        all.extend(scan(path, Some(&part)));
    }
    all
}

fn assert_same(path: &Path, cuts: &[u64], whole: &[Collision]) {
    let parts = scan_cut(path, cuts);
    let (a, b): (Vec<_>, Vec<_>) = (
        whole.iter().map(key).collect(),
        parts.iter().map(key).collect(),
    );
    assert_eq!(
        a.iter().map(|k| k.0).collect::<Vec<_>>(),
        b.iter().map(|k| k.0).collect::<Vec<_>>(),
        "{}: onsets with cuts at {cuts:?}",
        path.display()
    );
    assert_eq!(
        a,
        b,
        "{}: times and windows with cuts at {cuts:?}",
        path.display()
    );
}

/// 40 000 samples with a collision about every 1 100 samples, written as
/// CSV (with a gap in time at `gap_at` when given) and as NPY `[T, 6]`.
fn recording(dir: &Path, name: &str, gap_at: Option<usize>) -> (PathBuf, Vec<usize>) {
    let onsets: Vec<usize> = (0..35).map(|k| 700 + k * 1100 + (k * 37) % 200).collect();
    let rec = common::synthetic_recording(40_000, &onsets, 11);
    let path = dir.join(format!("{name}.csv"));
    let period = 1.0 / common::RATE;
    std::fs::write(
        &path,
        csv_timed(&rec, |i| {
            let t = i as f64 * period;
            match gap_at {
                Some(g) if i >= g => t + 0.5,
                _ => t,
            }
        }),
    )
    .unwrap();
    (path, onsets)
}

/// The byte offset of data row `sample`'s line in a CSV file.
fn row_offset(path: &Path, sample: usize) -> u64 {
    let text = std::fs::read(path).unwrap();
    let mut line = 0usize;
    for (i, &b) in text.iter().enumerate() {
        if b == b'\n' {
            line += 1;
            if line == sample + 1 {
                return i as u64 + 1;
            }
        }
    }
    panic!("no row {sample}");
}

#[test]
fn csv_cuts_anywhere_find_every_collision_once_as_a_whole_scan_does() {
    let dir = tempfile::tempdir().unwrap();
    let (path, onsets) = recording(dir.path(), "rec", None);
    let whole = scan(&path, None);
    assert!(
        whole.len() >= 30,
        "the detector finds the bursts: {}",
        whole.len()
    );
    let size = std::fs::metadata(&path).unwrap().len();
    // Even cuts for several N, as `--shard` makes them.
    for n in [2u64, 3, 5, 8, 13] {
        let cuts: Vec<u64> = (1..n).map(|k| (size * k).div_ceil(n)).collect();
        assert_same(&path, &cuts, &whole);
    }
    // Cuts on collisions: at an onset's row, one row before and after, in
    // the middle of its window and at its last sample, mid-row.
    for (k, &onset) in onsets.iter().enumerate().skip(8).step_by(5) {
        let at = |sample: usize| row_offset(&path, sample);
        let cuts = match k % 3 {
            0 => vec![at(onset), at(onset + 200)],
            1 => vec![at(onset - 1), at(onset + 1) + 3],
            _ => vec![at(onset - 30), at(onset + 369), at(onset + 370)],
        };
        assert_same(&path, &cuts, &whole);
    }
}

#[test]
fn csv_cuts_around_a_gap_in_time_keep_each_run_apart() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = recording(dir.path(), "gap", Some(21_000));
    let whole = scan(&path, None);
    assert!(whole.iter().any(|c| c.onset_sample > 21_000));
    let at = |sample: usize| row_offset(&path, sample);
    for cuts in [
        vec![at(21_000)],
        vec![at(20_999), at(21_001)],
        vec![at(21_300), at(30_000)],
        vec![at(15_000), at(21_050), at(36_000)],
    ] {
        assert_same(&path, &cuts, &whole);
    }
}

#[test]
fn npy_recording_cuts_find_every_collision_once() {
    let dir = tempfile::tempdir().unwrap();
    let onsets: Vec<usize> = (0..30).map(|k| 900 + k * 1250).collect();
    let rec = common::synthetic_recording(40_000, &onsets, 5);
    let path = dir.path().join("rec.npy");
    let values: Vec<f64> = rec.samples.iter().flatten().map(|&v| v as f64).collect();
    common::cli::write_f64_npy(&path, &[40_000, 6], &values);
    let whole = scan(&path, None);
    assert!(whole.len() >= 25);
    let size = std::fs::metadata(&path).unwrap().len();
    for n in [2u64, 4, 7, 11] {
        let cuts: Vec<u64> = (1..n).map(|k| (size * k).div_ceil(n)).collect();
        assert_same(&path, &cuts, &whole);
    }
    // On an onset's sample (the header is 128 bytes, a sample 48).
    let sample = |i: usize| 128 + 48 * i as u64;
    assert_same(&path, &[sample(onsets[10]), sample(onsets[10]) + 1], &whole);
}

#[test]
fn shards_tile_the_bytes_of_uneven_files_and_balance_them() {
    // Uneven sizes: one file larger than a shard's share, one tiny, one empty.
    let sizes: Vec<u64> = vec![
        310_000_000,
        1_200,
        0,
        48_000_000,
        97_000_000,
        5,
        220_000_000,
    ];
    let total: u64 = sizes.iter().sum();
    for n in [1u32, 2, 3, 4, 7, 16] {
        let shards: Vec<Vec<FilePart>> = (1..=n)
            .map(|k| Shard::new(k, n).unwrap().parts(&sizes))
            .collect();
        let per_shard: Vec<u64> = shards
            .iter()
            .map(|parts| parts.iter().map(|p| p.bytes.end - p.bytes.start).sum())
            .collect();
        assert_eq!(per_shard.iter().sum::<u64>(), total, "{n}: every byte once");
        let mean = total as f64 / n as f64;
        let largest = *per_shard.iter().max().unwrap() as f64;
        assert!(
            largest <= 1.1 * mean,
            "{n}: largest {largest} against mean {mean}"
        );
        for (f, &size) in sizes.iter().enumerate() {
            // The parts of each file follow one another and cover it.
            let mut at = 0;
            for parts in &shards {
                let p = &parts[f];
                if p.bytes.start < p.bytes.end {
                    assert_eq!(p.bytes.start, at, "{n}: file {f}");
                    at = p.bytes.end;
                }
            }
            assert_eq!(at, size, "{n}: file {f}");
            let owners = shards.iter().filter(|parts| parts[f].owns_start).count();
            assert_eq!(owners, 1, "{n}: file {f} has one owner of its start");
        }
    }
}

/// A data set of uneven files: three recordings of different lengths and a
/// file of pre-segmented windows.
fn data_set(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    std::fs::create_dir(&data).unwrap();
    for (i, samples) in [(0usize, 9_000usize), (1, 30_000), (2, 4_000)] {
        let onsets: Vec<usize> = (0..samples / 1500).map(|k| 800 + k * 1400).collect();
        let rec = common::synthetic_recording(samples, &onsets, 30 + i as u64);
        std::fs::write(
            data.join(format!("rec-{i}.csv")),
            common::csv_of(&rec, HEADER),
        )
        .unwrap();
    }
    rlcnn::pipeline::input::write_npy_windows(
        data.join("windows.npy"),
        &common::random_windows(7, 3),
    )
    .unwrap();
    data
}

fn score(weights: &Path, data: &Path, format: &str, shard: Option<&str>, out: &Path) {
    let mut args = vec![
        "score",
        "--weights",
        s(weights),
        "--input",
        s(data),
        "--backend",
        "cpu",
        "--noise-block-samples",
        "2048",
        "--format",
        format,
        "--output",
        s(out),
        "-q",
    ];
    if let Some(shard) = shard {
        args.extend(["--shard", shard]);
    }
    let o = rlcnn(&args);
    // 3: some collision got no window (a row with its reason); still a full output.
    assert!(
        matches!(o.status.code(), Some(0 | 3)),
        "{shard:?}: {}",
        stderr(&o)
    );
}

#[test]
fn merged_parts_equal_one_run_byte_for_byte_in_every_format() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let data = data_set(dir.path());
    merged_parts_equal_one_run(dir.path(), &weights, &data);
}

/// Weights over a port layout that is not the paper's have their own
/// columns (named groups and regions, `p_group_*` for three groups, as many
/// leaf columns as the widest group): their parts merge to one run too.
#[test]
fn merged_parts_of_other_layouts_equal_one_run_in_every_format() {
    let dir = tempfile::tempdir().unwrap();
    let data = data_set(dir.path());
    let three = dir.path().join("three.toml");
    std::fs::write(&three, Layout::from_shape(&[1, 2, 3]).to_toml_string()).unwrap();
    let lab = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/lab/layout.toml");
    for (k, layout) in [lab.as_path(), three.as_path()].into_iter().enumerate() {
        let run = dir.path().join(format!("layout-{k}"));
        std::fs::create_dir(&run).unwrap();
        let weights = init_weights_with(&run, &["--layout", s(layout)]);
        merged_parts_equal_one_run(&run, &weights, &data);
        let header = std::fs::read_to_string(run.join("single.csv")).unwrap();
        let header = header.lines().next().unwrap();
        assert_ne!(
            header,
            rlcnn::pipeline::output::CSV_COLUMNS.join(","),
            "{}",
            layout.display()
        );
    }
}

/// `data` scored whole and in 5 shards (given to merge out of order) with
/// `weights`: the merged parts are the whole run's bytes, in CSV, JSON
/// lines and NPY.
fn merged_parts_equal_one_run(dir: &Path, weights: &Path, data: &Path) {
    for format in ["csv", "jsonl", "npy"] {
        let single = dir.join(format!("single.{format}"));
        score(weights, data, format, None, &single);
        let n = 5;
        // Given out of order: merge orders them by their manifests.
        let parts: Vec<PathBuf> = (1..=n)
            .rev()
            .map(|k| {
                let part = dir.join(format!("part-{k}.{format}"));
                score(weights, data, format, Some(&format!("{k}/{n}")), &part);
                part
            })
            .collect();
        let merged = dir.join(format!("merged.{format}"));
        let mut args = vec!["merge", "--output", s(&merged), "-q"];
        args.extend(parts.iter().map(|p| s(p)));
        let o = rlcnn(&args);
        assert!(o.status.success(), "{format}: {}", stderr(&o));
        assert_eq!(
            std::fs::read(&merged).unwrap(),
            std::fs::read(&single).unwrap(),
            "{format}: merged parts differ from one run"
        );
    }
}

#[test]
fn merge_refuses_parts_that_are_not_one_runs() {
    let dir = tempfile::tempdir().unwrap();
    let weights = init_weights(dir.path());
    let data = data_set(dir.path());
    let part = |k: u32, n: u32| {
        let p = dir.path().join(format!("p{k}of{n}.csv"));
        score(&weights, &data, "csv", Some(&format!("{k}/{n}")), &p);
        p
    };
    let (p1, p2, p3) = (part(1, 3), part(2, 3), part(3, 3));
    let other_n = part(1, 2);
    let out = dir.path().join("merged.csv");
    let merge = |parts: &[&PathBuf]| {
        let mut args = vec!["merge", "--output", s(&out), "-q"];
        args.extend(parts.iter().map(|p| s(p)));
        rlcnn(&args)
    };
    let missing = merge(&[&p1, &p3]);
    assert_eq!(missing.status.code(), Some(1), "{}", stderr(&missing));
    assert!(
        stderr(&missing).contains("2/3 missing"),
        "{}",
        stderr(&missing)
    );
    let doubled = merge(&[&p1, &p2, &p2, &p3]);
    assert_eq!(doubled.status.code(), Some(1));
    assert!(
        stderr(&doubled).contains("given twice"),
        "{}",
        stderr(&doubled)
    );
    let mixed = merge(&[&p1, &p2, &other_n]);
    assert!(stderr(&mixed).contains("shard count"), "{}", stderr(&mixed));
    // A part of another input set (a file grew since).
    let shorter = common::synthetic_recording(3_000, &[900], 1);
    std::fs::write(data.join("rec-2.csv"), common::csv_of(&shorter, HEADER)).unwrap();
    let p3_changed = dir.path().join("p3-changed.csv");
    score(&weights, &data, "csv", Some("3/3"), &p3_changed);
    let changed = merge(&[&p1, &p2, &p3_changed]);
    assert!(stderr(&changed).contains("inputs"), "{}", stderr(&changed));
    // A part without its manifest.
    std::fs::remove_file(rlcnn::pipeline::merge::manifest_path(&p3)).unwrap();
    let no_manifest = merge(&[&p1, &p2, &p3]);
    assert!(
        stderr(&no_manifest).contains("manifest"),
        "{}",
        stderr(&no_manifest)
    );
    assert!(!out.exists(), "no merged file from refused parts");
}

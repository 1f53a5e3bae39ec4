//! Cuts anywhere in CSV recordings whose rows differ in width: the
//! parts' collisions, scanned through the library, are one scan's, once.

use std::collections::hash_map::DefaultHasher;
use std::hash::{Hash, Hasher};
use std::path::Path;

use rlcnn::core::rng::SplitMix64;
use rlcnn::pipeline::collisions::CollisionScanner;
use rlcnn::pipeline::resample::{AtModelRate, RecordingOptions};
use rlcnn::pipeline::segment::DetectorParams;
use rlcnn::pipeline::shard::FilePart;

use super::common;

fn options() -> RecordingOptions {
    RecordingOptions {
        csv: Default::default(),
        npy_rate_hz: common::RATE,
        resample: false,
        mcap: Default::default(),
    }
}

/// (onset sample, onset time bits, a digest of the window or its reason).
type Key = (usize, u64, u64);

fn scan(path: &Path, params: DetectorParams, part: Option<&FilePart>) -> Vec<Key> {
    let mut scanner = match part {
        None => CollisionScanner::new(
            AtModelRate::open(path, &options(), common::RATE).unwrap(),
            params,
            30,
        )
        .unwrap(),
        Some(part) => {
            match CollisionScanner::for_part(path, &options(), common::RATE, params, 30, part)
                .unwrap()
            {
                Some(scanner) => scanner,
                None => return Vec::new(),
            }
        }
    };
    let mut keys = Vec::new();
    while let Some(found) = scanner.next_collisions(1000).unwrap() {
        for c in found {
            let mut h = DefaultHasher::new();
            match &c.window {
                Ok(w) => w.values().iter().for_each(|v| v.to_bits().hash(&mut h)),
                Err(r) => r.to_string().hash(&mut h),
            }
            keys.push((c.onset_sample, c.onset_time_s.to_bits(), h.finish()));
        }
    }
    keys
}

/// The collisions of the parts between `cuts` (byte offsets), in order.
fn union_of_parts(path: &Path, params: DetectorParams, cuts: &[u64]) -> Vec<Key> {
    let size = std::fs::metadata(path).unwrap().len();
    let mut edges = vec![0];
    edges.extend(cuts.iter().copied().filter(|&c| c > 0 && c < size));
    edges.push(size);
    edges.dedup();
    let mut all = Vec::new();
    for (i, pair) in edges.windows(2).enumerate() {
        let part = FilePart {
            bytes: pair[0]..pair[1],
            file_bytes: size,
            owns_start: i == 0,
        };
        all.extend(scan(path, params, Some(&part)));
    }
    all
}

/// A recording written as a CSV whose rows differ in width, as real
/// exports do: 3 to 9 decimals per value, 7 to 9 for time, spaces before
/// some values, `newline` at the end of each row.
fn ragged_csv(path: &Path, samples: usize, onsets: &[usize], seed: u64, newline: &str) -> Vec<u64> {
    let rec = common::synthetic_recording(samples, onsets, seed);
    let mut rng = SplitMix64::new(seed ^ 0x5eed);
    let mut text = format!("t,ax,ay,az,gx,gy,gz{newline}");
    let mut row_starts = Vec::with_capacity(samples);
    for (i, v) in rec.samples.iter().enumerate() {
        row_starts.push(text.len() as u64);
        let t = i as f64 / common::RATE;
        let p = 7 + (rng.next_u64() % 3) as usize;
        text += &format!("{t:.p$}");
        for x in v {
            let p = 3 + (rng.next_u64() % 7) as usize;
            let pad = " ".repeat((rng.next_u64() % 3) as usize);
            text += &format!(",{pad}{x:.p$}");
        }
        text += newline;
    }
    std::fs::write(path, text).unwrap();
    row_starts
}

fn small_blocks() -> DetectorParams {
    DetectorParams {
        noise_block_samples: 512,
        ..DetectorParams::default()
    }
}

// 1. Case: a cut at any row (or inside one) of a file with rows of varying
//    width, the part owning the file's start included, gives every
//    collision to exactly one part (the part read from the file's start
//    used to take its end from the rows read ahead at open, 4 096 rows).
//    One test per detector setting, so the two run side by side: one
//    noise block (the part owning the start reads from it), and blocks of
//    512 samples (the later parts resume a few blocks back).
#[test]
fn every_cut_of_a_ragged_csv_gives_each_collision_to_one_part() {
    every_cut_gives_each_collision_to_one_part(DetectorParams::default(), 1);
}

#[test]
fn every_third_cut_with_small_noise_blocks_gives_each_collision_to_one_part() {
    every_cut_gives_each_collision_to_one_part(small_blocks(), 3);
}

/// Cuts at every `every`-th row start (and inside every fifth row) of a
/// ragged CSV, with `params`.
fn every_cut_gives_each_collision_to_one_part(params: DetectorParams, every: usize) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ragged.csv");
    let rows = ragged_csv(&path, 1800, &[350, 800, 1250], 7, "\n");
    let whole = scan(&path, params, None);
    assert!(whole.len() >= 3, "the bursts are found: {whole:?}");
    for (r, &start) in rows.iter().enumerate().step_by(every) {
        // A row's start, and a byte inside every fifth row.
        let mut cuts = vec![start];
        if r % 5 == 0 {
            cuts.push(start + 1 + (r as u64 % 17));
        }
        for cut in cuts {
            assert_eq!(
                union_of_parts(&path, params, &[cut]),
                whole,
                "cut at byte {cut} (row {r}), {params:?}"
            );
        }
    }
}

// 2. Case: N parts from 2 up, cuts drawn anywhere (row starts and inside
//    rows), rows ending in LF, in CRLF, or followed by a blank line: the
//    parts' collisions are one run's, once.
#[test]
fn random_cuts_into_n_parts_union_to_one_scan_without_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    for (k, newline) in ["\n", "\r\n", "\n\n"].into_iter().enumerate() {
        let path = dir.path().join(format!("ragged-{k}.csv"));
        let rows = ragged_csv(
            &path,
            3000,
            &[420, 990, 1450, 2010, 2500],
            11 + k as u64,
            newline,
        );
        let size = std::fs::metadata(&path).unwrap().len();
        let mut rng = SplitMix64::new(99 + k as u64);
        for params in [DetectorParams::default(), small_blocks()] {
            let whole = scan(&path, params, None);
            assert!(whole.len() >= 4, "{whole:?}");
            for n in 2..=7usize {
                for _ in 0..12 {
                    let mut cuts: Vec<u64> = (1..n)
                        .map(|_| match rng.next_u64() % 3 {
                            0 => rng.next_u64() % size,
                            // At a row start, or one or two bytes around it
                            // (inside a CRLF, say).
                            d => {
                                let r = rows[(rng.next_u64() % rows.len() as u64) as usize];
                                (r + d - 1).saturating_sub(1)
                            }
                        })
                        .collect();
                    cuts.sort_unstable();
                    let union = union_of_parts(&path, params, &cuts);
                    let mut onsets: Vec<usize> = union.iter().map(|k| k.0).collect();
                    onsets.dedup();
                    assert_eq!(onsets.len(), union.len(), "a duplicate with cuts {cuts:?}");
                    assert_eq!(union, whole, "cuts {cuts:?} ({newline:?}), {params:?}");
                }
            }
        }
    }
}

//! Recordings in (CSV, NPY), collision segmentation with known onsets, bad files.

mod common;

use std::io::Write;
use std::path::Path;

use rlcnn::core::model::WINDOW_SAMPLES;
use rlcnn::pipeline::recording::{check_rate, read_csv, read_npy, CsvColumns};
use rlcnn::pipeline::segment::{detect_onsets, segment, DetectorParams};
use rlcnn::{Error, Rejection};

use common::{csv_of, synthetic_recording as synthetic, RATE};

#[test]
fn every_onset_is_found_within_two_samples() {
    let onsets = [700, 2_000, 2_450, 4_100]; // 2 000 and 2 450: close together
    for seed in 0..5 {
        let rec = synthetic(5_000, &onsets, seed);
        let found = detect_onsets(&rec, &DetectorParams::default()).unwrap();
        assert_eq!(found.len(), onsets.len(), "seed {seed}: found {found:?}");
        for (f, o) in found.iter().zip(onsets) {
            assert!(
                (*f as i64 - o as i64).abs() <= 2,
                "seed {seed}: onset {o} found at {f}"
            );
        }
    }
}

#[test]
fn pure_noise_has_no_onset() {
    for seed in 0..5 {
        let rec = synthetic(30_000, &[], 100 + seed);
        assert!(
            detect_onsets(&rec, &DetectorParams::default())
                .unwrap()
                .is_empty(),
            "seed {seed}"
        );
    }
}

#[test]
fn windows_hold_30_samples_before_the_onset_and_edges_are_rejected() {
    let rec = synthetic(3_000, &[320, 1_500, 2_800], 7);
    let segs = segment(&rec, &DetectorParams::default(), 30).unwrap();
    assert_eq!(segs.len(), 3);
    let w = segs[1].window.as_ref().unwrap();
    let start = segs[1].onset_sample - 30;
    assert_eq!(w.value(0, 0), rec.samples[start][0]);
    assert_eq!(
        w.value(WINDOW_SAMPLES - 1, 5),
        rec.samples[start + WINDOW_SAMPLES - 1][5]
    );
    assert!(segs[0].window.is_ok());
    // 2 800 + 370 > 3 000: nothing lost, a row with the reason instead.
    assert!(
        matches!(segs[2].window, Err(Rejection::TooCloseToEdge { .. })),
        "{:?}",
        segs[2].window
    );
}

fn write(path: &Path, text: &str) {
    std::fs::File::create(path)
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
}

#[test]
fn csv_and_npy_recordings_read_back_and_segment_alike() {
    let dir = tempfile::tempdir().unwrap();
    let rec = synthetic(2_000, &[900], 3);
    let csv = dir.path().join("trial.csv");
    write(&csv, &csv_of(&rec, "t,ax,ay,az,gx,gy,gz"));
    let from_csv = read_csv(&csv, &CsvColumns::default()).unwrap();
    assert!((from_csv.sample_rate_hz - RATE).abs() < 1e-6 * RATE);
    assert_eq!(from_csv.samples, rec.samples);
    check_rate(&from_csv, RATE).unwrap();

    // Other column names, another order, through --columns.
    let renamed = dir.path().join("renamed.csv");
    let mut text = String::from("time,acc_x,acc_y,acc_z,gyr_x,gyr_y,gyr_z\n");
    text += csv_of(&rec, "").split_once('\n').unwrap().1;
    write(&renamed, &text);
    let cols =
        CsvColumns::with_mapping("t=time,ax=acc_x,ay=acc_y,az=acc_z,gx=gyr_x,gy=gyr_y,gz=gyr_z")
            .unwrap();
    assert_eq!(read_csv(&renamed, &cols).unwrap().samples, rec.samples);

    let npy = dir.path().join("trial.npy");
    {
        use npyz::WriterBuilder;
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[rec.len() as u64, 6])
            .writer(std::io::BufWriter::new(
                std::fs::File::create(&npy).unwrap(),
            ))
            .begin_nd()
            .unwrap();
        w.extend(rec.samples.iter().flat_map(|s| s.iter().copied()))
            .unwrap();
        w.finish().unwrap();
    }
    let from_npy = read_npy(&npy, RATE).unwrap();
    assert_eq!(from_npy.samples, rec.samples);
    let p = DetectorParams::default();
    assert_eq!(
        detect_onsets(&from_npy, &p).unwrap(),
        detect_onsets(&from_csv, &p).unwrap()
    );
}

#[test]
fn bad_recordings_name_the_file_line_and_problem() {
    let dir = tempfile::tempdir().unwrap();
    let header = "t,ax,ay,az,gx,gy,gz\n";
    let cases: Vec<(&str, String, &str)> = vec![
        ("empty.csv", String::new(), "empty file"),
        (
            "missing.csv",
            "t,ax,ay,az,gx,gy\n0,1,2,3,4,5\n".into(),
            "missing column(s) gz",
        ),
        (
            "text.csv",
            format!("{header}0,1,2,3,4,5,6\n0.001,1,2,x,4,5,6\n"),
            "line 3, column \"az\": \"x\" is not a number",
        ),
        (
            "backwards.csv",
            format!("{header}0,1,2,3,4,5,6\n0.002,1,2,3,4,5,6\n0.001,1,2,3,4,5,6\n"),
            "line 4: time 0.001 does not increase",
        ),
        (
            "truncated.csv",
            format!("{header}0,1,2,3,4,5,6\n0.001,1,2,3\n"),
            "line 3",
        ),
        (
            "one_row.csv",
            format!("{header}0,1,2,3,4,5,6\n"),
            "at least 2",
        ),
    ];
    for (name, text, needle) in cases {
        let path = dir.path().join(name);
        write(&path, &text);
        let err = read_csv(&path, &CsvColumns::default()).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, Error::InvalidInput { .. }), "{name}: {msg}");
        assert!(msg.contains(name) && msg.contains(needle), "{name}: {msg}");
    }
    // Wrong rate: 1 000 Hz against a 1 500 Hz model.
    let slow = dir.path().join("slow.csv");
    write(
        &slow,
        &format!("{header}0,1,2,3,4,5,6\n0.001,1,2,3,4,5,6\n0.002,1,2,3,4,5,6\n"),
    );
    let rec = read_csv(&slow, &CsvColumns::default()).unwrap();
    let msg = check_rate(&rec, RATE).unwrap_err().to_string();
    assert!(
        msg.contains("slow.csv") && msg.contains("1000.000 Hz"),
        "{msg}"
    );
    // NPY of the wrong shape.
    let bad = dir.path().join("bad.npy");
    rlcnn::pipeline::input::write_npy_windows(&bad, &[]).unwrap();
    assert!(read_npy(&bad, RATE)
        .unwrap_err()
        .to_string()
        .contains("expected [T, 6]"));
    assert!(CsvColumns::with_mapping("q=foo").is_err());
}

#[test]
fn a_short_noise_block_hands_windows_over_while_streaming() {
    // A streaming caller's setting (before the causal monitor, the controller
    // example's): 15-sample chunks, 800-sample noise blocks. Each shipped
    // sample's collision comes out of `push`, within one
    // block of its window being complete, and equals the offline segmentation.
    let params = DetectorParams {
        noise_block_samples: 800,
        ..DetectorParams::default()
    };
    let files = common::shipped_sample_recordings();
    for path in files {
        let recording = read_csv(&path, &CsvColumns::default()).unwrap();
        let mut segmenter = rlcnn::pipeline::segment::Segmenter::new(params, 30).unwrap();
        let mut pushed = 0;
        let mut streamed = Vec::new();
        for chunk in recording.samples.chunks(15) {
            pushed += chunk.len();
            for s in segmenter.push(chunk) {
                let window_end = s.onset_sample - 30 + WINDOW_SAMPLES;
                assert!(pushed >= window_end && pushed - window_end <= 800 + 15);
                streamed.push(s);
            }
        }
        assert!(segmenter.finish().is_empty(), "{}", path.display());
        assert_eq!(streamed.len(), 1, "{}", path.display());
        let offline = segment(&recording, &params, 30).unwrap();
        assert_eq!(streamed, offline, "{}", path.display());
        assert!(streamed[0].window.is_ok());
    }
}

//! Streaming recordings: the segmenter gives the same result however the
//! stream is chunked, across noise blocks; sources stream; `--resample`'s
//! filter keeps the band, removes what would alias, and keeps onsets.

mod common;

use std::path::PathBuf;

use rlcnn::pipeline::recording::{
    read_all, read_csv, CsvColumns, CsvSource, NpySource, Recording, Sample, SampleSource,
};
use rlcnn::pipeline::resample::Resampler;
use rlcnn::pipeline::segment::{segment, DetectorParams, Segment, Segmenter};

use common::{csv_of, synthetic_recording as synthetic, synthetic_recording_at, RATE};

fn segment_in_chunks(rec: &Recording, params: DetectorParams, chunk: usize) -> Vec<Segment> {
    let mut segmenter = Segmenter::new(params, 30).unwrap();
    let mut out = Vec::new();
    for c in rec.samples.chunks(chunk) {
        out.extend(segmenter.push(c));
    }
    out.extend(segmenter.finish());
    out
}

#[test]
fn chunking_does_not_change_the_segments_across_noise_blocks() {
    // Small noise blocks so the recording spans many; onsets right at and
    // across block boundaries (block starts at 300 + k·4 000).
    let params = DetectorParams {
        noise_block_samples: 4_000,
        ..DetectorParams::default()
    };
    let onsets = [1_000, 4_295, 8_302, 9_000, 12_298, 20_000, 27_900];
    let rec = synthetic(28_200, &onsets, 11);
    let whole = segment(&rec, &params, 30).unwrap();
    let found: Vec<usize> = whole.iter().map(|s| s.onset_sample).collect();
    assert_eq!(found.len(), onsets.len(), "found {found:?}");
    for (f, o) in found.iter().zip(onsets) {
        assert!((*f as i64 - o as i64).abs() <= 2, "onset {o} found at {f}");
    }
    // The last one has no whole window: a row with the reason, not a loss.
    assert!(whole.last().unwrap().window.is_err());
    assert!(whole[..6].iter().all(|s| s.window.is_ok()));
    for chunk in [1, 7, 399, 4_000, 5_001, 100_000] {
        assert_eq!(
            segment_in_chunks(&rec, params, chunk),
            whole,
            "chunk {chunk}"
        );
    }
}

#[test]
fn a_long_recording_is_segmented_in_bounded_memory_with_every_onset_found() {
    // 10 default noise blocks, a collision every 3 000 samples.
    let onsets: Vec<usize> = (1..219).map(|k| k * 3_000).collect();
    let rec = synthetic(657_000, &onsets, 5);
    let segs = segment_in_chunks(&rec, DetectorParams::default(), 65_536);
    let found: Vec<usize> = segs.iter().map(|s| s.onset_sample).collect();
    assert_eq!(found.len(), onsets.len());
    for (f, o) in found.iter().zip(&onsets) {
        assert!((*f as i64 - *o as i64).abs() <= 2, "onset {o} found at {f}");
    }
}

fn write_csv(rec: &Recording, dir: &tempfile::TempDir, name: &str) -> PathBuf {
    let path = dir.path().join(name);
    std::fs::write(&path, csv_of(rec, "t,ax,ay,az,gx,gy,gz")).unwrap();
    path
}

#[test]
fn sources_stream_the_same_samples_as_a_whole_read() {
    let dir = tempfile::tempdir().unwrap();
    // Longer than the rate probe, so chunks cross the read-ahead.
    let rec = synthetic(9_001, &[2_000], 3);
    let csv = write_csv(&rec, &dir, "r.csv");
    let whole = read_csv(&csv, &CsvColumns::default()).unwrap();
    assert!((whole.sample_rate_hz - RATE).abs() < 1e-6 * RATE);
    let mut source = CsvSource::open(&csv, &CsvColumns::default()).unwrap();
    let mut streamed: Vec<Sample> = Vec::new();
    while source.read_chunk(1_000, &mut streamed).unwrap() > 0 {}
    assert_eq!(streamed, whole.samples);

    let npy = dir.path().join("r.npy");
    let flat: Vec<f32> = rec.samples.iter().flatten().copied().collect();
    npyz::to_file_1d(&npy, flat).unwrap(); // wrong shape: 1-D
    let err = NpySource::open(&npy, RATE).err().unwrap().to_string();
    assert!(
        err.contains("r.npy") && err.contains("expected [T, 6]"),
        "{err}"
    );
}

#[test]
fn a_truncated_npy_recording_is_refused_before_any_sample() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cut.npy");
    {
        use npyz::WriterBuilder;
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&[100, 6])
            .writer(std::fs::File::create(&path).unwrap())
            .begin_nd()
            .unwrap();
        w.extend((0..600).map(|i| i as f32)).unwrap();
        w.finish().unwrap();
    }
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
    let err = NpySource::open(&path, RATE).err().unwrap().to_string();
    assert!(
        err.contains("cut.npy") && err.contains("truncated") && err.contains("100 samples"),
        "{err}"
    );
}

/// A source over samples in memory.
struct Memory {
    rec: Recording,
    at: usize,
}

impl SampleSource for Memory {
    fn source(&self) -> &std::path::Path {
        &self.rec.source
    }
    fn sample_rate_hz(&self) -> f64 {
        self.rec.sample_rate_hz
    }
    fn start_time_s(&self) -> f64 {
        self.rec.start_time_s
    }
    fn read_chunk(&mut self, max: usize, out: &mut Vec<Sample>) -> rlcnn::Result<usize> {
        let n = max.min(self.rec.len() - self.at);
        out.extend_from_slice(&self.rec.samples[self.at..self.at + n]);
        self.at += n;
        Ok(n)
    }
}

fn tones(rate_hz: f64, samples: usize, freqs_hz: &[(usize, f64)]) -> Recording {
    let data = (0..samples)
        .map(|i| {
            let t = i as f64 / rate_hz;
            let mut s = [0f32; 6];
            s[2] = 9.81;
            for &(axis, f) in freqs_hz {
                s[axis] += (2.0 * std::f64::consts::PI * f * t).sin() as f32;
            }
            s
        })
        .collect();
    Recording {
        source: "tones".into(),
        sample_rate_hz: rate_hz,
        start_time_s: 0.5,
        samples: data,
    }
}

fn resample(rec: Recording, to_hz: f64) -> Recording {
    read_all(Resampler::new(Memory { rec, at: 0 }, to_hz).unwrap()).unwrap()
}

#[test]
fn resampling_keeps_the_band_and_removes_what_would_alias() {
    // 3 000 Hz in: 100 Hz on ax (kept), 1 000 Hz on ay (above 750 Hz: must go),
    // gravity on az (DC gain 1).
    let rec = tones(3_000.0, 30_000, &[(0, 100.0), (1, 1_000.0)]);
    let out = resample(rec, 1_500.0);
    assert_eq!(out.sample_rate_hz, 1_500.0);
    assert_eq!(out.start_time_s, 0.5);
    assert_eq!(out.len(), 15_000);
    // Away from the ends (half the filter, ~30 input samples).
    let (mut worst_kept, mut worst_alias, mut worst_dc) = (0f64, 0f64, 0f64);
    for (n, s) in out.samples.iter().enumerate().skip(100).take(14_800) {
        let t = n as f64 / 1_500.0;
        let want = (2.0 * std::f64::consts::PI * 100.0 * t).sin();
        worst_kept = worst_kept.max((s[0] as f64 - want).abs());
        worst_alias = worst_alias.max((s[1] as f64).abs());
        worst_dc = worst_dc.max((s[2] as f64 - 9.81).abs());
    }
    assert!(worst_kept < 2e-3, "100 Hz passband error {worst_kept}");
    assert!(
        worst_alias < 1e-3,
        "1 000 Hz leaked at {worst_alias} (-60 dB is 1e-3)"
    );
    assert!(worst_dc < 1e-4, "DC error {worst_dc}");
    // The ends repeat the edge samples: no step in gravity.
    assert!(out.samples.iter().all(|s| (s[2] - 9.81).abs() < 1e-3));

    // Up-sampling 1 000 Hz → 1 500 Hz: a 200 Hz tone comes through.
    let up = resample(tones(1_000.0, 10_000, &[(3, 200.0)]), 1_500.0);
    assert_eq!(up.len(), 14_999);
    for (n, s) in up.samples.iter().enumerate().skip(100).take(14_700) {
        let want = (2.0 * std::f64::consts::PI * 200.0 * n as f64 / 1_500.0).sin();
        assert!(
            (s[3] as f64 - want).abs() < 2e-3,
            "sample {n}: {} vs {want}",
            s[3]
        );
    }
}

#[test]
fn resampled_recordings_keep_their_onsets() {
    // Recorded at 3 000 Hz: onsets at input samples 4 000, 9 000, 15 000 are
    // at 2 000, 4 500, 7 500 at the model's 1 500 Hz.
    let rec = synthetic_recording_at(20_000, &[4_000, 9_000, 15_000], 2, 3_000.0);
    let out = resample(rec, RATE);
    let segs = segment(&out, &DetectorParams::default(), 30).unwrap();
    let found: Vec<usize> = segs.iter().map(|s| s.onset_sample).collect();
    assert_eq!(found.len(), 3, "{found:?}");
    for (f, o) in found.iter().zip([2_000, 4_500, 7_500]) {
        assert!((*f as i64 - o as i64).abs() <= 2, "onset {o} found at {f}");
    }
}

//! A recording file streamed through the segmenter, run by run: what `score`
//! and `segment` do with a recording, in one place.
//!
//! Each continuous run of the recording (the whole file, or the stretches
//! between gaps in its time column) gets its own segmenter, so no baseline,
//! noise estimate or window reaches across a gap, and onsets are located in
//! the file's own sample numbers and time.

use crate::core::window::{Rejection, Window};
use crate::error::Result;
use crate::pipeline::recording::{RunStart, Sample};
use crate::pipeline::resample::{AtModelRate, OnsetClock};
use crate::pipeline::segment::{DetectorParams, Segmenter};

/// One detected collision, located in its file.
#[derive(Clone, Debug, PartialEq)]
pub struct Collision {
    /// The onset, in the input file's own sample numbers (0-based data rows).
    pub onset_sample: usize,
    /// The onset's time, seconds (on the file's time axis).
    pub onset_time_s: f64,
    /// The window, or why none could be cut.
    pub window: std::result::Result<Window, Rejection>,
}

/// A run too short to hold a collision with a whole window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShortRun {
    /// Where the run starts in the file.
    pub start: RunStart,
    /// Samples in the run (at the model's rate).
    pub samples: usize,
}

/// What was read, for the per-file notes of a run's summary.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScanReport {
    /// Continuous runs (1 + the gaps in the time column).
    pub runs: usize,
    /// Runs in which no collision could get a whole window.
    pub short_runs: Vec<ShortRun>,
    /// The fewest samples a run needs for one whole window.
    pub min_useful_samples: usize,
}

impl ScanReport {
    /// What to tell the user about a recording in which some run could hold
    /// no collision (`None` when every run could), naming `file`.
    pub fn too_short_note(&self, file: &std::path::Path) -> Option<String> {
        let first = self.short_runs.first()?;
        Some(if self.runs == 1 {
            format!(
                "{}: {} samples, fewer than the {} a collision needs for a whole window (the detector's baseline, then a window): no collision can be found in it",
                file.display(),
                first.samples,
                self.min_useful_samples
            )
        } else {
            format!(
                "{}: {} of its {} runs (split at gaps in time) are shorter than the {} samples a collision needs for a whole window, the first from sample {} ({} samples): no collision can be found in them",
                file.display(),
                self.short_runs.len(),
                self.runs,
                self.min_useful_samples,
                first.start.first_sample,
                first.samples
            )
        })
    }
}

/// Streams a recording's collisions a chunk at a time.
///
/// ```no_run
/// use rlcnn::pipeline::collisions::CollisionScanner;
/// use rlcnn::pipeline::resample::{AtModelRate, RecordingOptions};
/// use rlcnn::pipeline::segment::DetectorParams;
/// let options = RecordingOptions { csv: Default::default(), npy_rate_hz: 1500.0, resample: false };
/// let recording = AtModelRate::open("rec.csv".as_ref(), &options, 1500.0)?;
/// let mut scanner = CollisionScanner::new(recording, DetectorParams::default(), 30)?;
/// while let Some(collisions) = scanner.next_collisions(1 << 16)? {
///     for c in collisions {
///         println!("onset at sample {} ({} s)", c.onset_sample, c.onset_time_s);
///     }
/// }
/// # Ok::<(), rlcnn::Error>(())
/// ```
pub struct CollisionScanner {
    recording: AtModelRate,
    params: DetectorParams,
    pre_trigger_samples: usize,
    segmenter: Option<Segmenter>,
    clock: OnsetClock,
    run_start: RunStart,
    chunk: Vec<Sample>,
    report: ScanReport,
}

impl CollisionScanner {
    /// A scanner over `recording`, cutting windows with `pre_trigger_samples` before each onset.
    pub fn new(
        recording: AtModelRate,
        params: DetectorParams,
        pre_trigger_samples: usize,
    ) -> Result<Self> {
        let segmenter = Segmenter::new(params, pre_trigger_samples)?;
        let clock = recording.clock;
        let report = ScanReport {
            runs: 1,
            min_useful_samples: segmenter.min_useful_samples(),
            ..ScanReport::default()
        };
        Ok(CollisionScanner {
            recording,
            params,
            pre_trigger_samples,
            segmenter: Some(segmenter),
            clock,
            run_start: RunStart {
                first_sample: 0,
                time_s: clock.start_time_s,
            },
            chunk: Vec::new(),
            report,
        })
    }

    /// Reads up to `max_samples` samples and returns the collisions they
    /// completed (often none), in onset order; `None` once the recording has
    /// been read to its end and every collision returned.
    pub fn next_collisions(&mut self, max_samples: usize) -> Result<Option<Vec<Collision>>> {
        let Some(segmenter) = self.segmenter.as_mut() else {
            return Ok(None);
        };
        self.chunk.clear();
        let read = self
            .recording
            .source
            .read_chunk(max_samples.max(1), &mut self.chunk)?;
        let clock = self.clock;
        let locate = |segments: Vec<crate::pipeline::segment::Segment>| -> Vec<Collision> {
            segments
                .into_iter()
                .map(|s| {
                    let (onset_sample, onset_time_s) = clock.locate(s.onset_sample);
                    Collision {
                        onset_sample,
                        onset_time_s,
                        window: s.window,
                    }
                })
                .collect()
        };
        if read > 0 {
            let segments = segmenter.push(&self.chunk);
            return Ok(Some(locate(segments)));
        }
        // The run is over: decide what is left of it, then go on with the
        // next run, if a gap started one.
        let finished = self.segmenter.take().expect("checked above");
        let run_samples = finished.samples_pushed();
        if run_samples < finished.min_useful_samples() {
            self.report.short_runs.push(ShortRun {
                start: self.run_start,
                samples: run_samples,
            });
        }
        let collisions = locate(finished.finish());
        if let Some(run) = self.recording.source.next_run()? {
            self.report.runs += 1;
            self.run_start = run;
            self.clock = self.recording.clock.for_run(run);
            self.segmenter = Some(Segmenter::new(self.params, self.pre_trigger_samples)?);
        }
        if collisions.is_empty() && self.segmenter.is_none() {
            return Ok(None);
        }
        Ok(Some(collisions))
    }

    /// What has been read so far.
    pub fn report(&self) -> &ScanReport {
        &self.report
    }
}

//! A recording file streamed through the segmenter, run by run: what `score`
//! and `segment` do with a recording, in one place.
//!
//! Each continuous run of the recording (the whole file, or the stretches
//! between gaps in its time column) gets its own segmenter, so no baseline,
//! noise estimate or window reaches across a gap, and onsets are located in
//! the file's own sample numbers and time.

use crate::core::window::{Rejection, Window};
use crate::error::Result;
use std::path::Path;

use crate::pipeline::recording::{
    has_extension, CsvSource, NpySource, RunStart, Sample, StampTrack,
};
use crate::pipeline::resample::{AtModelRate, OnsetClock, RecordingOptions};
use crate::pipeline::segment::{DetectorParams, ResumePoint, Segmenter, MAX_BACKTRACK};
use crate::pipeline::shard::FilePart;

/// One detected collision, located in its file.
#[derive(Clone, Debug, PartialEq)]
pub struct Collision {
    /// The onset, in the input file's own sample numbers (0-based data rows).
    pub onset_sample: usize,
    /// The onset's time: the time recorded for the onset sample (interpolated
    /// between the two samples around it when resampled) less the file's
    /// first time stamp, seconds. Without a time column (NPY): the onset
    /// sample over the rate.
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
/// let options = RecordingOptions { csv: Default::default(), npy_rate_hz: 1500.0, resample: false, mcap: Default::default() };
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
    /// Only collisions with an onset in these file samples are returned
    /// (a shard's part); `None`: all.
    owned: Option<Owned>,
    recording: AtModelRate,
    params: DetectorParams,
    pre_trigger_samples: usize,
    segmenter: Option<Segmenter>,
    clock: OnsetClock,
    run_start: RunStart,
    /// The recorded times of the current run's samples an onset may still
    /// be found at, and the file's first time stamp (time 0 of every onset).
    track: StampTrack,
    file_start_s: f64,
    chunk: Vec<Sample>,
    chunk_times: Vec<f64>,
    report: ScanReport,
    /// A read failed; returned once the collisions before it are out.
    failed: Option<crate::error::Error>,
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
            owned: None,
            recording,
            params,
            pre_trigger_samples,
            segmenter: Some(segmenter),
            clock,
            run_start: RunStart {
                first_sample: 0,
                time_s: clock.start_time_s,
            },
            track: StampTrack::new(clock.start_time_s, clock.sample_rate_hz, 0),
            file_start_s: clock.start_time_s,
            chunk: Vec::new(),
            chunk_times: Vec::new(),
            report,
            failed: None,
        })
    }

    /// Reads up to `max_samples` samples and returns the collisions they
    /// completed (often none), in onset order; `None` once the recording has
    /// been read to its end and every collision returned.
    pub fn next_collisions(&mut self, max_samples: usize) -> Result<Option<Vec<Collision>>> {
        if let Some(e) = self.failed.take() {
            return Err(e);
        }
        let Some(segmenter) = self.segmenter.as_mut() else {
            return Ok(None);
        };
        self.chunk.clear();
        self.chunk_times.clear();
        let read = self.recording.source.read_chunk_timed(
            max_samples.max(1),
            &mut self.chunk,
            &mut self.chunk_times,
        );
        // Samples a failed read got before the failure count too.
        self.track.extend(self.chunk.len(), &self.chunk_times);
        let read = match read {
            Ok(read) => read,
            Err(e) => {
                // The file fails here (cut off, say): what was read before
                // is decided as if the recording ended there, so those
                // collisions keep their rows, then the error is returned.
                self.failed = Some(e);
                let mut finished = self.segmenter.take().expect("checked above");
                // The samples the failed read got before the failure count.
                let mut segments = finished.push(&self.chunk);
                segments.extend(finished.finish());
                let mut collisions = self.locate(segments);
                self.keep_owned(&mut collisions);
                return match self.failed.take() {
                    Some(e) if collisions.is_empty() => Err(e),
                    e => {
                        self.failed = e;
                        Ok(Some(collisions))
                    }
                };
            }
        };
        if read > 0 {
            let segments = segmenter.push(&self.chunk);
            let mut collisions = self.locate(segments);
            self.forget_decided_times();
            if self.keep_owned(&mut collisions) {
                // The rest of the file belongs to later parts.
                self.segmenter = None;
            }
            return Ok(Some(collisions));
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
        let mut collisions = self.locate(finished.finish());
        self.keep_owned(&mut collisions);
        let past_part = |run: &RunStart| {
            self.owned
                .and_then(|o| o.to)
                .is_some_and(|to| run.first_sample >= to)
        };
        if let Some(run) = self.recording.source.next_run()?.filter(|r| !past_part(r)) {
            self.report.runs += 1;
            self.run_start = run;
            self.clock = self.recording.clock.for_run(run);
            self.track = StampTrack::new(run.time_s, self.clock.sample_rate_hz, 0);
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

    /// A scanner over the collisions of `path` whose onset sample is in a
    /// shard's `part` of the file (see [`crate::pipeline::shard`]): the same
    /// collisions, with the same sample numbers, times and windows, that a
    /// scanner over the whole file returns for those onsets. `None` when the
    /// part owns no sample. A recording that cannot be cut (resampled, or a
    /// format without sample offsets) is scanned whole by the shard owning
    /// its first byte.
    ///
    /// The file is read from a little before the part (a few noise blocks,
    /// see [`Segmenter::resume`]) to a little after it (until every onset
    /// before the part's end is decided and its window complete).
    pub fn for_part(
        path: &Path,
        options: &RecordingOptions,
        model_rate_hz: f64,
        params: DetectorParams,
        pre_trigger_samples: usize,
        part: &FilePart,
    ) -> Result<Option<Self>> {
        let whole = |owned: Option<Owned>| -> Result<Option<Self>> {
            let mut recording = AtModelRate::open(path, options, model_rate_hz)?;
            if owned.is_some_and(|o| o.to.is_none()) && part.bytes.end < part.file_bytes {
                // A CSV part read from the file's start: its end is found
                // while reading, from the rows read ahead at open on.
                let csv = CsvSource::open_part(path, &options.csv, part.bytes.end)?;
                recording.source = Box::new(csv);
            }
            let mut scanner = Self::new(recording, params, pre_trigger_samples)?;
            scanner.owned = owned;
            Ok(Some(scanner))
        };
        if part.is_whole() {
            return whole(None);
        }
        let recording = AtModelRate::open(path, options, model_rate_hz)?;
        let cuttable = recording.clock.input_samples_per_sample == 1.0
            && (has_extension(path, "npy") || has_extension(path, "csv"));
        if !cuttable {
            return if part.owns_start {
                whole(None)
            } else {
                Ok(None)
            };
        }
        drop(recording);
        let w = params.baseline_samples;
        let b = params.noise_block_samples;
        // How far back a resumed read may start: beyond it, the file is read
        // from its start (and only the part's collisions kept).
        const MAX_BLOCKS_BACK: usize = 4;
        // The CSV rows whose positions are kept for that (40 bytes each): at
        // most 2²⁰, 40 MB; with noise blocks so long that the resume point
        // falls before them, the file is read from its start instead.
        const MAX_KEPT_ROWS: usize = 1 << 20;
        let keep = (3 * w + (MAX_BLOCKS_BACK + 1) * b).min(MAX_KEPT_ROWS);
        // What the part owns, and for CSV where the rows before it are,
        // found once for every resume point tried.
        let is_npy = has_extension(path, "npy");
        let (owned, prefix) = if is_npy {
            let npy = NpySource::open(path, options.npy_rate_hz)?;
            let (offset, row_bytes) = npy.layout();
            let samples = ((part.file_bytes.saturating_sub(offset)) / row_bytes) as usize;
            let units = part.units(offset, row_bytes, samples);
            if units.is_empty() {
                return Ok(None);
            }
            let owned = Owned {
                from: units.start,
                to: Some(units.end),
            };
            (owned, None)
        } else {
            let prefix =
                CsvSource::open_with(path, &options.csv)?.scan_prefix(part.bytes.start, keep)?;
            // The part's end is found while reading (see `whole`).
            let owned = Owned {
                from: prefix.rows,
                to: None,
            };
            (owned, Some(prefix))
        };
        for blocks_back in 1..=MAX_BLOCKS_BACK {
            let mut recording = AtModelRate::open(path, options, model_rate_hz)?;
            let (run, at) = match &prefix {
                None => {
                    let run = RunStart {
                        first_sample: 0,
                        time_s: recording.clock.start_time_s,
                    };
                    let Some(at) = ResumePoint::before(&params, owned.from, blocks_back) else {
                        return whole(Some(owned));
                    };
                    let mut npy = NpySource::open(path, options.npy_rate_hz)?;
                    npy.seek_sample(at.feed_from)?;
                    recording.source = Box::new(npy);
                    (run, at)
                }
                Some(prefix) => {
                    let run = prefix.run;
                    let rel = prefix.rows - run.first_sample;
                    let Some(at) = ResumePoint::before(&params, rel, blocks_back) else {
                        return whole(Some(owned));
                    };
                    let feed_from = run.first_sample + at.feed_from;
                    let Some(index) = prefix.tail.iter().position(|r| r.0 == feed_from) else {
                        return whole(Some(owned));
                    };
                    let position = prefix.tail[index].1.clone();
                    let previous = index
                        .checked_sub(1)
                        .map(|i| prefix.tail[i].2)
                        .filter(|_| feed_from > run.first_sample);
                    let mut csv = CsvSource::open_with(path, &options.csv)?;
                    csv.seek_sample(feed_from, position, run, previous)?;
                    if part.bytes.end < part.file_bytes {
                        csv.mark_byte(part.bytes.end);
                    }
                    recording.source = Box::new(csv);
                    (run, at)
                }
            };
            let clock = recording.clock.for_run(run);
            let segmenter = Segmenter::resume(params, pre_trigger_samples, at)?;
            let mut scanner = Self::new(recording, params, pre_trigger_samples)?;
            scanner.segmenter = Some(segmenter);
            scanner.clock = clock;
            scanner.track = StampTrack::new(run.time_s, clock.sample_rate_hz, at.feed_from);
            scanner.run_start = run;
            scanner.owned = Some(owned);
            if scanner.warm_up()? {
                return Ok(Some(scanner));
            }
        }
        // No resume point resynchronized: read from the start, keeping only
        // the part's collisions.
        whole(Some(owned))
    }

    /// Pushes samples until a resumed segmenter has decided its first block;
    /// whether the onsets after it are the run's own. The collisions it
    /// returns are all before the part (the first block ends before it), so
    /// they are dropped.
    fn warm_up(&mut self) -> Result<bool> {
        loop {
            let Some(segmenter) = self.segmenter.as_mut() else {
                return Ok(false);
            };
            if let Some(resynced) = segmenter.resynced() {
                return Ok(resynced);
            }
            // Up to the sample that decides the first block and no further, so
            // that every onset decided here is before the part (and dropped).
            let to_decision = (segmenter.decided_until() + self.params.noise_block_samples)
                .saturating_sub(segmenter.samples_pushed())
                .max(1);
            self.chunk.clear();
            self.chunk_times.clear();
            let read = self.recording.source.read_chunk_timed(
                to_decision.min(1 << 14),
                &mut self.chunk,
                &mut self.chunk_times,
            )?;
            self.track.extend(read, &self.chunk_times);
            if read == 0 {
                // The run ended within the first block: not a resume point.
                return Ok(false);
            }
            segmenter.push(&self.chunk);
            self.forget_decided_times();
        }
    }

    /// Each segment as a collision in the file's own sample numbers and time.
    fn locate(&self, segments: Vec<crate::pipeline::segment::Segment>) -> Vec<Collision> {
        segments
            .into_iter()
            .map(|s| {
                let (onset_sample, nominal_s) = self.clock.locate(s.onset_sample);
                // The track holds every sample an onset can still be found
                // at (see `forget_decided_times`); the nominal time is only
                // a guard.
                let recorded_s = self.track.time_s(s.onset_sample).unwrap_or(nominal_s);
                Collision {
                    onset_sample,
                    onset_time_s: recorded_s - self.file_start_s,
                    window: s.window,
                }
            })
            .collect()
    }

    /// Forgets the times of samples no onset can be found at any more: before
    /// the first pending onset and before the samples still to be decided
    /// (less a backtrack).
    fn forget_decided_times(&mut self) {
        if let Some(segmenter) = &self.segmenter {
            let undecided = segmenter.decided_until().saturating_sub(MAX_BACKTRACK);
            let keep_from = segmenter
                .first_pending()
                .map_or(undecided, |p| p.min(undecided));
            self.track.forget_before(keep_from);
        }
    }

    /// Keeps the collisions of the owned samples; whether every owned
    /// collision has been returned (reading can stop).
    fn keep_owned(&mut self, collisions: &mut Vec<Collision>) -> bool {
        let Some(owned) = self.owned.as_mut() else {
            return false;
        };
        if owned.to.is_none() {
            owned.to = self.recording.source.sample_at_byte();
        }
        let (from, to) = (owned.from, owned.to);
        collisions.retain(|c| c.onset_sample >= from && to.is_none_or(|to| c.onset_sample < to));
        let Some(to) = to else { return false };
        match &self.segmenter {
            // Every onset before `to` is decided once the segmenter is past
            // it by a backtrack, and returned once none is pending before it.
            Some(segmenter) => {
                let decided = self.run_start.first_sample + segmenter.decided_until();
                let pending = segmenter
                    .first_pending()
                    .map(|p| self.run_start.first_sample + p);
                decided > to + MAX_BACKTRACK && pending.is_none_or(|p| p >= to)
            }
            // A later run starting at or after `to` holds nothing owned.
            None => false,
        }
    }
}

/// The file samples whose collisions a scanner returns.
#[derive(Clone, Copy, Debug)]
struct Owned {
    from: usize,
    /// `None` until known (a CSV part's end is found while reading).
    to: Option<usize>,
}

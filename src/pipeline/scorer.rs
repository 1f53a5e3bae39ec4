//! Batch scoring, sources in and rows out: what `rlcnn score` does, as a
//! library call. Each input file is read on a thread of its own (NPY
//! windows in batches, or a recording streamed through the segmenter run by
//! run) while the caller's thread scores the previous batch, and every
//! window, or every collision found in a recording, gets exactly one row:
//! its localization or the reason it has none. A file that cannot be read
//! is listed with its error, and the rows before a failure part-way are kept.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, SyncSender};

use crate::core::window::{Rejection, Window};
use crate::error::{Error, Result};
use crate::localizer::{Localizer, Scored};
use crate::pipeline::collisions::{Collision, CollisionScanner, ScanReport};
use crate::pipeline::input::{Layout, NpyWindows};
use crate::pipeline::output::Provenance;
use crate::pipeline::recording::has_extension;
use crate::pipeline::resample::RecordingOptions;
use crate::pipeline::segment::DetectorParams;
use crate::pipeline::shard::{file_sizes, FilePart, Shard};

/// How inputs are read and batched.
#[derive(Clone, Debug)]
pub struct ScoreOptions {
    /// Windows handed to the backend at a time.
    pub batch_size: usize,
    /// Axis order of pre-segmented NPY windows.
    pub layout: Layout,
    /// The collision detector for recordings.
    pub detector: DetectorParams,
    /// How recordings are opened.
    pub recording: RecordingOptions,
}

/// Why scoring a file stopped: its input (scoring goes on with the next
/// file), or the backend or the row sink (scoring stops).
#[derive(Debug)]
pub enum FileError {
    /// The file could not be read; the next file is scored.
    Input(Error),
    /// The backend or the row sink failed; scoring stops.
    Fatal(Error),
}

/// What happened to one input file, as [`BatchScorer::score_files`] reports it.
#[derive(Debug)]
pub enum FileOutcome<'a> {
    /// Every window or collision got its row; a note when some run of the
    /// recording was too short to hold a collision.
    Scored {
        /// What to tell the user about a recording too short for a collision.
        too_short_note: Option<&'a str>,
    },
    /// The file could not be read (or failed part-way: its earlier rows stand).
    Failed(&'a Error),
}

/// What a run scored: nothing is lost, every count is here.
#[derive(Debug, Default)]
pub struct ScoreSummary {
    /// Rows written (one per window or collision).
    pub windows: usize,
    /// Rows without a localization, by [`Rejection::code`].
    pub rejected_by_reason: BTreeMap<&'static str, usize>,
    /// Input files given.
    pub inputs: usize,
    /// The files that could not be read (or failed part-way), with the error.
    pub failed: Vec<Error>,
    /// Notes on recordings too short to hold a collision.
    pub too_short_notes: Vec<String>,
}

impl ScoreSummary {
    /// Rows without a localization.
    pub fn rejected(&self) -> usize {
        self.rejected_by_reason.values().sum()
    }

    fn count(&mut self, scored: &Scored) {
        self.windows += 1;
        if let Err(r) = scored {
            *self.rejected_by_reason.entry(r.code()).or_default() += 1;
        }
    }
}

/// What the reading thread hands to the scoring thread.
enum Batch {
    /// Pre-segmented windows, in file order.
    Windows(Vec<Window>),
    /// Detected collisions, in onset order.
    Collisions(Vec<Collision>),
    /// A recording has been read to its end.
    Done(ScanReport),
}

/// What a file is read as.
enum Reading {
    Windows(NpyWindows),
    Recording(Box<CollisionScanner>),
}

/// Samples read from a recording at a time. With a batch of windows in
/// flight (two batches queued), this bounds what a file of any size keeps in
/// memory to a few MB beyond the model.
const RECORDING_CHUNK_SAMPLES: usize = 1 << 16;
const QUEUED_BATCHES: usize = 2;

/// Scores files with one [`Localizer`].
///
/// ```no_run
/// use std::sync::Arc;
/// use rlcnn::pipeline::scorer::{BatchScorer, ScoreOptions};
/// use rlcnn::pipeline::input::Layout;
/// use rlcnn::pipeline::resample::RecordingOptions;
/// use rlcnn::pipeline::segment::DetectorParams;
/// use rlcnn::{Localizer, ModelWeights};
/// let weights = Arc::new(ModelWeights::load("weights/rlcnn-case1.f16.safetensors")?);
/// let localizer = Localizer::builder(weights.clone()).build()?;
/// let options = ScoreOptions {
///     batch_size: 256,
///     layout: Layout::SamplesFirst,
///     detector: DetectorParams::default(),
///     recording: RecordingOptions {
///         csv: Default::default(),
///         npy_rate_hz: weights.metadata.sample_rate_hz,
///         resample: false,
///         mcap: Default::default(),
///     },
/// };
/// let scorer = BatchScorer::new(&localizer, options);
/// let files = vec!["weights/samples/p01-t000.csv".into()];
/// let summary = scorer.score_files(
///     &files,
///     &mut |from, scored| { println!("{} {}: {:?}", from.source, from.window, scored); Ok(()) },
///     &mut |_, _| {},
/// )?;
/// assert_eq!(summary.windows, 1);
/// # Ok::<(), rlcnn::Error>(())
/// ```
pub struct BatchScorer<'a> {
    localizer: &'a Localizer,
    options: ScoreOptions,
}

/// Where rows go: a row per window, in input order.
pub type RowSink<'s> = dyn FnMut(&Provenance, &Scored) -> Result<()> + 's;

impl<'a> BatchScorer<'a> {
    /// A scorer with `localizer` and `options`.
    pub fn new(localizer: &'a Localizer, options: ScoreOptions) -> Self {
        BatchScorer {
            localizer,
            options: ScoreOptions {
                batch_size: options.batch_size.max(1),
                ..options
            },
        }
    }

    /// Scores `files` in order, every row to `rows`; `on_file` hears how
    /// each file went, as it ends. Returns the counts, with the files that
    /// failed; an error only when scoring had to stop (the backend or
    /// `rows` failed): the rows written so far stand.
    pub fn score_files(
        &self,
        files: &[PathBuf],
        rows: &mut RowSink<'_>,
        on_file: &mut dyn FnMut(&Path, FileOutcome<'_>),
    ) -> Result<ScoreSummary> {
        self.score_shard(files, None, rows, on_file)
    }

    /// [`BatchScorer::score_files`] for one shard of the files (see
    /// [`crate::pipeline::shard`]): only the windows and collisions of its
    /// part of each file, with the file's own window numbers for NPY windows
    /// and, for recordings, collision numbers counted within the part
    /// (`rlcnn merge` renumbers them). `None`: every file whole.
    pub fn score_shard(
        &self,
        files: &[PathBuf],
        shard: Option<Shard>,
        rows: &mut RowSink<'_>,
        on_file: &mut dyn FnMut(&Path, FileOutcome<'_>),
    ) -> Result<ScoreSummary> {
        let parts: Vec<FilePart> = match shard {
            Some(shard) => shard.parts(&file_sizes(files)),
            None => file_sizes(files).into_iter().map(FilePart::whole).collect(),
        };
        let mut summary = ScoreSummary {
            inputs: files.len(),
            ..ScoreSummary::default()
        };
        for (file, part) in files.iter().zip(&parts) {
            if part.bytes.is_empty() && !part.owns_start {
                continue;
            }
            let mut counted = |from: &Provenance, scored: &Scored| -> Result<()> {
                summary.count(scored);
                rows(from, scored)
            };
            match self.score_part(file, part, &mut counted) {
                Ok(report) => {
                    let note = report.and_then(|r| r.too_short_note(file));
                    on_file(
                        file,
                        FileOutcome::Scored {
                            too_short_note: note.as_deref(),
                        },
                    );
                    summary.too_short_notes.extend(note);
                }
                Err(FileError::Fatal(e)) => return Err(e),
                Err(FileError::Input(e)) => {
                    on_file(file, FileOutcome::Failed(&e));
                    summary.failed.push(e);
                }
            }
        }
        Ok(summary)
    }

    /// Scores one input file, every row to `rows`. A file that fails
    /// part-way keeps the rows of the collisions before the failure. Returns
    /// the scan report of a recording (`None` for NPY windows).
    pub fn score_file(
        &self,
        file: &Path,
        rows: &mut RowSink<'_>,
    ) -> std::result::Result<Option<ScanReport>, FileError> {
        let bytes = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
        self.score_part(file, &FilePart::whole(bytes), rows)
    }

    /// [`BatchScorer::score_file`] for a shard's part of the file.
    pub fn score_part(
        &self,
        file: &Path,
        part: &FilePart,
        rows: &mut RowSink<'_>,
    ) -> std::result::Result<Option<ScanReport>, FileError> {
        use FileError::{Fatal, Input};
        let source = file.display().to_string();
        let meta = &self.localizer.weights().metadata;
        let is_windows = has_extension(file, "npy")
            && crate::pipeline::input::npy_shape(file)
                .map_err(Input)?
                .len()
                == 3;
        // Opened here so a bad rate is refused before reading starts.
        let (recording, first_window) = if is_windows {
            let mut windows =
                NpyWindows::open_with_layout(file, self.options.layout).map_err(Input)?;
            if !part.is_whole() {
                let (offset, window_bytes) = windows.layout();
                let units = part.units(offset, window_bytes, windows.len());
                windows.restrict(units).map_err(Input)?;
            }
            let first = windows.position();
            (Reading::Windows(windows), first)
        } else {
            let scanner = CollisionScanner::for_part(
                file,
                &self.options.recording,
                meta.sample_rate_hz,
                self.options.detector,
                meta.pre_trigger_samples,
                part,
            )
            .map_err(Input)?;
            match scanner {
                Some(scanner) => (Reading::Recording(Box::new(scanner)), 0),
                None => return Ok(None),
            }
        };
        let (tx, rx) = sync_channel(QUEUED_BATCHES);
        std::thread::scope(|scope| {
            scope.spawn(|| self.read_batches(recording, tx));
            let mut window = first_window;
            let mut report = None;
            let mut emit = |onset: Option<(usize, f64)>, scored: Scored| -> Result<()> {
                let from = Provenance {
                    source: source.clone(),
                    window,
                    onset,
                };
                window += 1;
                rows(&from, &scored)
            };
            // Leaving the loop early drops `rx`, which stops the reader.
            for batch in rx {
                match batch.map_err(Input)? {
                    Batch::Windows(windows) => {
                        for scored in self.localizer.localize(windows).map_err(Fatal)? {
                            emit(None, scored).map_err(Fatal)?;
                        }
                    }
                    Batch::Collisions(collisions) => {
                        // The windows move to the backend; each reason stays in place.
                        let mut cut: Vec<Window> = Vec::with_capacity(collisions.len());
                        let outcomes: Vec<((usize, f64), Option<Rejection>)> = collisions
                            .into_iter()
                            .map(|c| {
                                let onset = (c.onset_sample, c.onset_time_s);
                                match c.window {
                                    Ok(w) => {
                                        cut.push(w);
                                        (onset, None)
                                    }
                                    Err(reason) => (onset, Some(reason)),
                                }
                            })
                            .collect();
                        let mut scored = self.localizer.localize(cut).map_err(Fatal)?.into_iter();
                        for (onset, reason) in outcomes {
                            let answer = match reason {
                                None => scored.next().expect("one answer per cut window"),
                                Some(reason) => Err(reason),
                            };
                            emit(Some(onset), answer).map_err(Fatal)?;
                        }
                    }
                    Batch::Done(r) => report = Some(r),
                }
            }
            Ok(report)
        })
    }

    /// Reads the file into batches on its own thread while the caller scores
    /// the previous batch. Stops early if the receiver hangs up.
    fn read_batches(&self, reading: Reading, tx: SyncSender<Result<Batch>>) {
        let batch_size = self.options.batch_size;
        let result = (|| -> Result<()> {
            let mut scanner = match reading {
                Reading::Windows(mut input) => loop {
                    let chunk = input.next_chunk(batch_size)?;
                    if chunk.is_empty() || tx.send(Ok(Batch::Windows(chunk))).is_err() {
                        return Ok(());
                    }
                },
                Reading::Recording(scanner) => scanner,
            };
            let mut ready: Vec<Collision> = Vec::new();
            loop {
                let more = match scanner.next_collisions(RECORDING_CHUNK_SAMPLES) {
                    Ok(more) => more,
                    Err(e) => {
                        // The collisions decided before the failure still get their rows.
                        if !ready.is_empty() && tx.send(Ok(Batch::Collisions(ready))).is_err() {
                            return Ok(());
                        }
                        return Err(e);
                    }
                };
                let at_end = more.is_none();
                ready.extend(more.unwrap_or_default());
                while ready.len() >= batch_size || (at_end && !ready.is_empty()) {
                    let rest = ready.split_off(batch_size.min(ready.len()));
                    let batch = std::mem::replace(&mut ready, rest);
                    if tx.send(Ok(Batch::Collisions(batch))).is_err() {
                        return Ok(());
                    }
                }
                if at_end {
                    let _ = tx.send(Ok(Batch::Done(scanner.report().clone())));
                    return Ok(());
                }
            }
        })();
        if let Err(e) = result {
            let _ = tx.send(Err(e));
        }
    }
}

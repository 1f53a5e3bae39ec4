//! Samples in, events out: the real-time collision monitor a controller
//! embeds. Depends on [`crate::core`], the [`Localizer`] and
//! [`crate::worker`]; no file formats.
//!
//! [`CollisionMonitor::push`] takes IMU samples as they arrive, one at a
//! time or in chunks of any size. The [`detector::CausalDetector`] decides
//! each sample as it comes (the batch segmenter's detector, made causal);
//! once a collision's window is complete (370 samples after its onset) it is
//! localized and reported as a [`CollisionEvent`], with the time from the
//! push that brought the window's last sample to the answer. Bad samples
//! (NaN/Inf, or at the sensor's full scale) are reported as they start and
//! end, and a collision whose window holds them still gets its event, with
//! the reason instead of a localization.

pub mod detector;

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::core::model::{AXES, WINDOW_SAMPLES};
use crate::core::window::{check_values, Rejection, Sample, WINDOW_VALUES};
use crate::error::{Error, Result};
use crate::localizer::{Localizer, Scored};
use crate::worker::{LocalizerThread, Pending};
use detector::{CausalDetector, DetectorParams};

/// Where the monitor runs localization.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Execution {
    /// On a thread of the monitor's own ([`LocalizerThread`]): `push` never
    /// waits on localization (nor on a GPU); events come out of later pushes
    /// or of [`CollisionMonitor::wait`]. While a collision's window fills,
    /// the thread warms the backend up (see [`MonitorOptions::warm_up`]).
    #[default]
    Thread,
    /// In [`CollisionMonitor::push`], on the caller's thread: the event comes
    /// out of the push that completed its window, which takes as long as the
    /// localization (for offline replays and tests).
    Inline,
}

/// How the monitor detects and localizes.
#[derive(Clone, Copy, Debug)]
pub struct MonitorOptions {
    /// The detector's thresholds, baseline and refractory period (the batch
    /// segmenter's; its `noise_block_samples` is not used: the monitor's
    /// noise estimate is [`MonitorOptions::noise_window_samples`] long).
    pub detector: DetectorParams,
    /// The noise scale is the median over this many of the latest
    /// deviations (8 192: 5.5 s at 1 500 Hz).
    pub noise_window_samples: usize,
    /// Samples before the onset in each window; `None`: the weights'.
    pub pre_trigger_samples: Option<usize>,
    /// Where localization runs.
    pub execution: Execution,
    /// With [`Execution::Thread`]: localize two throwaway windows (the
    /// latest 400 samples) while a collision's window fills, at its onset
    /// and half-way, so that the backend is warm when the window completes.
    /// Measured here with 4 KiB pages: after 1.5 s idle a CPU localization
    /// took about twice its back-to-back time; a warm-up 230 ms before
    /// brought it back within 1.3×. With the CPU backend's huge pages the
    /// warm-up gains much less (1 ms at p99; BENCHMARKS.md).
    pub warm_up: bool,
}

impl Default for MonitorOptions {
    fn default() -> Self {
        MonitorOptions {
            detector: DetectorParams::default(),
            noise_window_samples: 8192,
            pre_trigger_samples: None,
            execution: Execution::Thread,
            warm_up: true,
        }
    }
}

/// The longest wait [`wait_timeout_s`] accepts: one day. A controller
/// waits milliseconds for a localization; a longer wait is a unit mistake.
pub const MAX_WAIT: Duration = Duration::from_secs(86_400);

/// A wait's timeout from a number of seconds, as the bindings take it:
/// refuses NaN, negative and infinite values and anything above
/// [`MAX_WAIT`] (where converting to a [`Duration`] would overflow or a
/// wait would never end), naming `what`.
pub fn wait_timeout_s(seconds: f64, what: &str) -> Result<Duration> {
    if seconds.is_finite() && (0.0..=MAX_WAIT.as_secs_f64()).contains(&seconds) {
        Ok(Duration::from_secs_f64(seconds))
    } else {
        Err(Error::InvalidArgument(format!(
            "{what} must be a number of seconds from 0 to {} (a day), not {seconds}",
            MAX_WAIT.as_secs()
        )))
    }
}

/// One collision, localized (or with the reason it could not be).
#[derive(Clone, Debug, PartialEq)]
pub struct CollisionEvent {
    /// The onset, counted in samples pushed since the monitor started.
    pub onset_sample: usize,
    /// The onset in seconds since the first sample, at the weights' rate
    /// (`onset_sample / sample_rate_hz`): the monitor is given samples, not
    /// their time stamps. A caller that has them takes the onset sample's
    /// own (`rlcnn monitor` reports the recorded time less the file's first
    /// time stamp, as `score` does).
    pub onset_time_s: f64,
    /// The localization, or why the window got none (a NaN or clipped
    /// value in it, or a stream that ended before the window did).
    pub answer: Scored,
    /// From the start of the `push` that brought the window's last sample
    /// to the answer being ready; `None` for a window the stream's end cut short.
    pub decision_latency: Option<Duration>,
    /// The part of the decision latency the localization itself took (the
    /// rest is the monitor: cutting the window, handing it over, and any
    /// wait behind an earlier window or warm-up).
    pub localization_time: Option<Duration>,
}

/// What the monitor reports.
#[derive(Debug)]
pub enum MonitorEvent {
    /// A collision, localized or with the reason it is not.
    Collision(CollisionEvent),
    /// The backend failed on a collision's window (a GPU timeout or lost
    /// device): the collision is reported, without a localization.
    LocalizationFailed {
        /// The collision's onset, counted in samples pushed.
        onset_sample: usize,
        /// What the backend said.
        error: Error,
    },
    /// A run of bad samples began: `reason` names the first one's sample
    /// (counted since the start) and axis, NaN/Inf or at full scale.
    BadSamplesBegan {
        /// The first bad sample and axis, and why it is bad.
        reason: Rejection,
    },
    /// The run of bad samples that began at `first_sample` ended after
    /// `samples` samples (or the stream ended).
    BadSamplesEnded {
        /// The run's first sample, counted in samples pushed.
        first_sample: usize,
        /// Bad samples in the run.
        samples: usize,
    },
}

impl MonitorEvent {
    /// The collision event, if this is one.
    pub fn collision(&self) -> Option<&CollisionEvent> {
        match self {
            MonitorEvent::Collision(c) => Some(c),
            _ => None,
        }
    }
}

/// A localization running on the monitor's thread.
struct InFlight {
    onset_sample: usize,
    pushed_at: Instant,
    pending: Pending,
}

/// IMU samples in, [`MonitorEvent`]s out.
///
/// ```
/// use std::sync::Arc;
/// use rlcnn::core::model::Architecture;
/// use rlcnn::core::weights::{InitOptions, ModelWeights};
/// use rlcnn::monitor::{CollisionMonitor, MonitorOptions};
/// use rlcnn::Localizer;
/// let weights = Arc::new(ModelWeights::random(Architecture::RlCnn, InitOptions { seed: 3, randomize_statistics: false }));
/// let localizer = Arc::new(Localizer::cpu(weights)?);
/// let mut monitor = CollisionMonitor::new(localizer, MonitorOptions::default())?;
/// let mut events = Vec::new();
/// for t in 0..3000usize {
///     let noise = ((t * 7919) % 13) as f32 * 0.01;
///     let hit = if (1500..1600).contains(&t) { 3.0 } else { 0.0 };
///     monitor.push(&[[noise + hit, 0.0, 9.81, 0.0, 0.0, 0.0]], &mut events);
/// }
/// // Localization runs on the monitor's thread: wait for what is still running.
/// monitor.wait(std::time::Duration::from_secs(10), &mut events)?;
/// let hit = events[0].collision().expect("a collision");
/// assert_eq!(hit.onset_sample, 1500);
/// assert!(hit.answer.is_ok());
/// # Ok::<(), rlcnn::Error>(())
/// ```
pub struct CollisionMonitor {
    localizer: Arc<Localizer>,
    thread: Option<LocalizerThread>,
    detector: CausalDetector,
    pre_trigger_samples: usize,
    sample_rate_hz: f64,
    full_scale: Option<[f32; AXES]>,
    /// The latest [`WINDOW_SAMPLES`] samples: sample t at `t % WINDOW_SAMPLES`.
    ring: Vec<Sample>,
    pushed: usize,
    /// Windows completed so far (localized or submitted).
    windows_cut: usize,
    /// Onsets whose window is not complete yet, oldest first.
    waiting: VecDeque<usize>,
    /// Samples at which to warm the backend up, oldest first.
    warm_ups: VecDeque<usize>,
    warm_up: bool,
    in_flight: VecDeque<InFlight>,
    /// The inline path's window, so that it allocates nothing.
    window: Vec<f32>,
    /// The current run of bad samples: its first sample and length.
    bad_run: Option<(usize, usize)>,
    /// Whether [`CollisionMonitor::end_stream`] was called.
    ended: bool,
}

impl CollisionMonitor {
    /// A monitor localizing with `localizer`; refuses detector parameters
    /// the batch segmenter refuses, a noise window outside 64 to 2²²
    /// samples, and a pre-trigger of a whole window or more.
    pub fn new(localizer: Arc<Localizer>, options: MonitorOptions) -> Result<Self> {
        let detector = CausalDetector::new(options.detector, options.noise_window_samples)?;
        let metadata = &localizer.weights().metadata;
        let pre_trigger_samples = options
            .pre_trigger_samples
            .unwrap_or(metadata.pre_trigger_samples);
        if pre_trigger_samples >= WINDOW_SAMPLES {
            return Err(Error::InvalidArgument(format!(
                "the pre-trigger length must be below the window's {WINDOW_SAMPLES} samples, not {pre_trigger_samples}"
            )));
        }
        let thread = if options.execution == Execution::Thread {
            Some(LocalizerThread::spawn(localizer.clone())?)
        } else {
            None
        };
        Ok(CollisionMonitor {
            sample_rate_hz: metadata.sample_rate_hz,
            full_scale: localizer.full_scale().copied(),
            localizer,
            thread,
            detector,
            pre_trigger_samples,
            ring: vec![[0.0; AXES]; WINDOW_SAMPLES],
            pushed: 0,
            windows_cut: 0,
            waiting: VecDeque::with_capacity(8),
            warm_ups: VecDeque::with_capacity(8),
            warm_up: options.warm_up,
            in_flight: VecDeque::with_capacity(8),
            window: vec![0.0; WINDOW_VALUES],
            bad_run: None,
            ended: false,
        })
    }

    /// Samples pushed so far.
    pub fn samples_pushed(&self) -> usize {
        self.pushed
    }

    /// Windows completed so far (localized, or submitted to the monitor's thread).
    pub fn windows_cut(&self) -> usize {
        self.windows_cut
    }

    /// Whether localization runs off the caller's thread.
    pub fn localizes_off_thread(&self) -> bool {
        self.thread.is_some()
    }

    /// Localizations still running on the monitor's thread.
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// The earliest onset whose event is still to come (its window filling,
    /// or its localization running), counted in samples pushed. A caller
    /// that keeps each sample's time stamp for the events needs them from
    /// here on, and the latest [`detector::MAX_BACKTRACK`] (the next onset
    /// may be found that far back).
    pub fn oldest_open_onset(&self) -> Option<usize> {
        let waiting = self.waiting.front().copied();
        let running = self.in_flight.front().map(|f| f.onset_sample);
        waiting.into_iter().chain(running).min()
    }

    /// The detector's current noise scale σ (m/s²), once it has one.
    pub fn noise_scale(&self) -> Option<f64> {
        self.detector.noise_scale()
    }

    /// Feeds the samples that arrived; appends the events they completed
    /// (and those finished meanwhile on the monitor's thread) to `events`.
    /// With inline execution a push that completes a window localizes it
    /// before returning; otherwise a push never waits.
    pub fn push(&mut self, samples: &[Sample], events: &mut Vec<MonitorEvent>) {
        let pushed_at = Instant::now();
        for sample in samples {
            let t = self.pushed;
            self.track_bad_samples(t, sample, events);
            self.ring[t % WINDOW_SAMPLES] = *sample;
            if let Some(onset) = self.detector.push(sample) {
                self.waiting.push_back(onset);
                if self.warm_up && self.thread.is_some() {
                    let end = (onset + WINDOW_SAMPLES).saturating_sub(self.pre_trigger_samples);
                    self.warm_ups.push_back(t + 1);
                    self.warm_ups.push_back((t + 1 + end) / 2);
                }
            }
            self.pushed += 1;
            while self.warm_ups.front().is_some_and(|&at| at <= self.pushed) {
                self.warm_ups.pop_front();
                self.warm_up_backend();
            }
            while let Some(&onset) = self.waiting.front() {
                let Some(start) = onset.checked_sub(self.pre_trigger_samples) else {
                    self.waiting.pop_front();
                    self.report_cut_short(onset, events);
                    continue;
                };
                if start + WINDOW_SAMPLES > self.pushed {
                    break;
                }
                self.waiting.pop_front();
                // Windows complete one sample at a time, so this one ends
                // at the latest sample.
                debug_assert_eq!(start + WINDOW_SAMPLES, self.pushed);
                self.localize(onset, pushed_at, events);
            }
        }
        self.collect(events, Deadline::Poll);
    }

    /// Waits up to `timeout` for the localizations still running on the
    /// monitor's thread, appending their events; [`Error::NotReady`] if some
    /// are still running then (they go on, and later calls report them).
    /// Any timeout is taken, [`Duration::MAX`] included (a wait without a
    /// limit). Collisions whose window is still filling are not reported:
    /// [`CollisionMonitor::end_stream`] does that when the stream ends.
    pub fn wait(&mut self, timeout: Duration, events: &mut Vec<MonitorEvent>) -> Result<()> {
        self.collect(events, Deadline::after(timeout));
        if self.in_flight.is_empty() {
            Ok(())
        } else {
            Err(Error::NotReady {
                what: format!("{} localization(s)", self.in_flight.len()),
                seconds: timeout.as_secs_f64(),
            })
        }
    }

    /// Ends the stream, so that every collision the detector found has its
    /// event: waits up to `timeout` for running localizations (one still
    /// running then is reported as [`MonitorEvent::LocalizationFailed`],
    /// and its answer dropped), reports each collision whose window the end
    /// cut short ([`Rejection::TooCloseToEdge`]), and closes an open run of
    /// bad samples. Calling it again reports nothing new. Samples pushed
    /// after it go on counting from where the stream stopped; a collision
    /// reported as cut short is not reported again.
    pub fn end_stream(&mut self, timeout: Duration, events: &mut Vec<MonitorEvent>) {
        self.collect(events, Deadline::after(timeout));
        for abandoned in self.in_flight.drain(..) {
            events.push(MonitorEvent::LocalizationFailed {
                onset_sample: abandoned.onset_sample,
                error: Error::Worker(format!(
                    "the localization was not done {} s after the stream ended; abandoned",
                    timeout.as_secs_f64()
                )),
            });
        }
        while let Some(onset) = self.waiting.pop_front() {
            self.report_cut_short(onset, events);
        }
        self.warm_ups.clear();
        if let Some((first_sample, samples)) = self.bad_run.take() {
            events.push(MonitorEvent::BadSamplesEnded {
                first_sample,
                samples,
            });
        }
        self.ended = true;
    }

    /// Whether [`CollisionMonitor::end_stream`] was called.
    pub fn has_ended(&self) -> bool {
        self.ended
    }

    /// [`CollisionMonitor::end_stream`] on a monitor that is done with: its
    /// events, every collision found among them. Never an error (the
    /// `Result` is kept for the callers written when a timeout was one).
    pub fn finish(mut self, timeout: Duration) -> Result<Vec<MonitorEvent>> {
        let mut events = Vec::new();
        self.end_stream(timeout, &mut events);
        Ok(events)
    }

    fn track_bad_samples(&mut self, t: usize, sample: &Sample, events: &mut Vec<MonitorEvent>) {
        match (
            check_values(sample, self.full_scale.as_ref()),
            &mut self.bad_run,
        ) {
            (Some(_), Some((_, samples))) => *samples += 1,
            (Some(reason), None) => {
                let reason = match reason {
                    Rejection::NonFinite { axis, .. } => Rejection::NonFinite { sample: t, axis },
                    Rejection::Clipped { axis, .. } => Rejection::Clipped { sample: t, axis },
                    other => other,
                };
                self.bad_run = Some((t, 1));
                events.push(MonitorEvent::BadSamplesBegan { reason });
            }
            (None, Some((first_sample, samples))) => {
                let (first_sample, samples) = (*first_sample, *samples);
                self.bad_run = None;
                events.push(MonitorEvent::BadSamplesEnded {
                    first_sample,
                    samples,
                });
            }
            (None, None) => {}
        }
    }

    /// Localizes the latest 400 samples and throws the answer away: the
    /// thread's backend is then warm for the window being filled.
    fn warm_up_backend(&self) {
        let Some(thread) = &self.thread else { return };
        if self.pushed < WINDOW_SAMPLES {
            return;
        }
        let mut values = vec![0.0; WINDOW_VALUES];
        latest_window(&self.ring, self.pushed, &mut values);
        // Dropping the handle discards the answer; a failure shows on the
        // real window's localization.
        drop(thread.submit(values));
    }

    fn report_cut_short(&self, onset: usize, events: &mut Vec<MonitorEvent>) {
        events.push(MonitorEvent::Collision(CollisionEvent {
            onset_sample: onset,
            onset_time_s: onset as f64 / self.sample_rate_hz,
            answer: Err(Rejection::TooCloseToEdge {
                onset_sample: onset,
                recording_samples: self.pushed,
            }),
            decision_latency: None,
            localization_time: None,
        }));
    }

    /// Localizes the collision at `onset`, whose window is the latest 400 samples.
    fn localize(&mut self, onset: usize, pushed_at: Instant, events: &mut Vec<MonitorEvent>) {
        self.windows_cut += 1;
        if let Some(thread) = &self.thread {
            let mut values = vec![0.0; WINDOW_VALUES];
            latest_window(&self.ring, self.pushed, &mut values);
            match thread.submit(values) {
                Ok(pending) => self.in_flight.push_back(InFlight {
                    onset_sample: onset,
                    pushed_at,
                    pending,
                }),
                Err(error) => events.push(MonitorEvent::LocalizationFailed {
                    onset_sample: onset,
                    error,
                }),
            }
            return;
        }
        latest_window(&self.ring, self.pushed, &mut self.window);
        let window: &[f32; WINDOW_VALUES] = self.window[..].try_into().expect("one window");
        let started_at = Instant::now();
        let answer = self.localizer.localize_one(window);
        let done_at = Instant::now();
        events.push(self.event(onset, answer, done_at - pushed_at, done_at - started_at));
    }

    fn event(
        &self,
        onset: usize,
        answer: Result<Scored>,
        latency: Duration,
        localization_time: Duration,
    ) -> MonitorEvent {
        match answer {
            Ok(answer) => MonitorEvent::Collision(CollisionEvent {
                onset_sample: onset,
                onset_time_s: onset as f64 / self.sample_rate_hz,
                answer,
                decision_latency: Some(latency),
                localization_time: Some(localization_time),
            }),
            Err(error) => MonitorEvent::LocalizationFailed {
                onset_sample: onset,
                error,
            },
        }
    }

    /// Appends the events of finished localizations, oldest first; with a
    /// deadline, waits for each until then.
    fn collect(&mut self, events: &mut Vec<MonitorEvent>, deadline: Deadline) {
        while let Some(front) = self.in_flight.front_mut() {
            let left = match deadline {
                Deadline::Poll => None,
                Deadline::At(deadline) => Some(deadline.saturating_duration_since(Instant::now())),
                Deadline::Never => Some(Duration::MAX),
            };
            let done = match left {
                None => match front.pending.poll() {
                    Some(done) => done,
                    None => return,
                },
                // A wait of Duration::MAX is one without a limit (std's
                // channels take it).
                Some(left) => match front.pending.wait(left) {
                    Err(Error::NotReady { .. }) => return,
                    done => done,
                },
            };
            let front = self.in_flight.pop_front().expect("non-empty");
            let event = match done {
                Ok(done) => {
                    let latency = done.finished_at - front.pushed_at;
                    let localization_time = done.finished_at - done.started_at;
                    let answer = done.answers.map(|mut a| a.remove(0));
                    self.event(front.onset_sample, answer, latency, localization_time)
                }
                Err(error) => MonitorEvent::LocalizationFailed {
                    onset_sample: front.onset_sample,
                    error,
                },
            };
            events.push(event);
        }
    }
}

/// How long [`CollisionMonitor::collect`] waits for running localizations.
#[derive(Clone, Copy)]
enum Deadline {
    /// Not at all: only those already done.
    Poll,
    /// Until then.
    At(Instant),
    /// For as long as they take (a timeout past what an [`Instant`] holds).
    Never,
}

impl Deadline {
    fn after(timeout: Duration) -> Self {
        match Instant::now().checked_add(timeout) {
            Some(at) => Deadline::At(at),
            None => Deadline::Never,
        }
    }
}

/// Copies the latest [`WINDOW_SAMPLES`] samples of `ring` (sample t at
/// `t % WINDOW_SAMPLES`, `pushed` so far), oldest first, into `out`.
fn latest_window(ring: &[Sample], pushed: usize, out: &mut [f32]) {
    let oldest = pushed % WINDOW_SAMPLES;
    let in_order = ring[oldest..].iter().chain(&ring[..oldest]);
    for (slot, sample) in out.chunks_exact_mut(AXES).zip(in_order) {
        slot.copy_from_slice(sample);
    }
}

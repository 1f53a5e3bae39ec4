//! Replays recorded samples into a [`CollisionMonitor`] as a controller
//! would feed it, in control periods of a few samples, at the recording's
//! real speed or as fast as possible, and measures what a controller cares
//! about: the decision latency of each collision, and what a `push` costs
//! when it completes no window.

use std::time::{Duration, Instant};

use crate::core::window::Sample;
use crate::diagnostics::bench::nearest_rank;
use crate::error::Result;
use crate::monitor::{CollisionMonitor, MonitorEvent};

/// How fast samples are fed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pace {
    /// One chunk per control period (chunk samples ÷ sample rate: 15
    /// samples at 1 500 Hz is 10 ms), sleeping until each period starts.
    RealTime,
    /// Chunk after chunk, without waiting.
    AsFastAsPossible,
}

/// Nearest-rank percentiles of a set of durations.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Values measured.
    pub count: usize,
    /// Median.
    pub p50: Duration,
    /// 90th percentile.
    pub p90: Duration,
    /// 99th percentile.
    pub p99: Duration,
    /// Largest.
    pub max: Duration,
}

impl Percentiles {
    /// Of `values` (sorted here); all zero for none.
    pub fn of(values: &mut [Duration]) -> Self {
        values.sort_unstable();
        let at = |q: f64| nearest_rank(values, q).unwrap_or_default();
        Percentiles {
            count: values.len(),
            p50: at(0.50),
            p90: at(0.90),
            p99: at(0.99),
            max: values.last().copied().unwrap_or_default(),
        }
    }
}

/// What a replay measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ReplayStats {
    /// Samples fed.
    pub samples: usize,
    /// Collisions reported (with a localization or a reason).
    pub collisions: usize,
    /// From the push that brought a window's last sample to its answer.
    pub decision_latency: Percentiles,
    /// Of that, the localization itself.
    pub localization_time: Percentiles,
    /// The rest, per collision: what the monitor added (cutting the window,
    /// the hand-over to its thread, any wait behind an earlier job).
    pub monitor_overhead: Percentiles,
    /// The cost of each push that completed no window.
    pub quiet_push: Percentiles,
    /// The cost of each push that completed a window (with inline
    /// localization, this holds the localization).
    pub window_push: Percentiles,
    /// Real-time pace: control periods whose push started more than one
    /// period late (the feeder fell behind).
    pub late_periods: usize,
}

/// The collisions reported so far and their decision latencies.
#[derive(Default)]
struct Tally {
    collisions: usize,
    latencies: Vec<Duration>,
    localization: Vec<Duration>,
    overhead: Vec<Duration>,
}

impl Tally {
    fn take(&mut self, events: &mut Vec<MonitorEvent>, on_event: &mut impl FnMut(&MonitorEvent)) {
        for event in events.drain(..) {
            match &event {
                MonitorEvent::Collision(c) => {
                    self.collisions += 1;
                    if let (Some(latency), Some(localization)) =
                        (c.decision_latency, c.localization_time)
                    {
                        self.latencies.push(latency);
                        self.localization.push(localization);
                        self.overhead.push(latency.saturating_sub(localization));
                    }
                }
                MonitorEvent::LocalizationFailed { .. } => self.collisions += 1,
                _ => {}
            }
            on_event(&event);
        }
    }
}

/// A monitor being fed in control periods.
pub struct Replay {
    monitor: CollisionMonitor,
    chunk_samples: usize,
    pace: Pace,
    period: Duration,
    started: Option<Instant>,
    periods: u64,
    late_periods: usize,
    samples: usize,
    events: Vec<MonitorEvent>,
    tally: Tally,
    quiet: Vec<Duration>,
    with_window: Vec<Duration>,
}

impl Replay {
    /// Feeds `monitor` `chunk_samples` (at least 1) at a time, paced at
    /// `sample_rate_hz` for [`Pace::RealTime`].
    pub fn new(
        monitor: CollisionMonitor,
        chunk_samples: usize,
        sample_rate_hz: f64,
        pace: Pace,
    ) -> Self {
        let chunk_samples = chunk_samples.max(1);
        Replay {
            monitor,
            chunk_samples,
            pace,
            period: Duration::from_secs_f64(chunk_samples as f64 / sample_rate_hz),
            started: None,
            periods: 0,
            late_periods: 0,
            samples: 0,
            events: Vec::with_capacity(16),
            tally: Tally::default(),
            quiet: Vec::new(),
            with_window: Vec::new(),
        }
    }

    /// The monitor being fed.
    pub fn monitor(&self) -> &CollisionMonitor {
        &self.monitor
    }

    /// Feeds `samples` in chunks; hands each event to `on_event` as it comes.
    pub fn feed(&mut self, samples: &[Sample], mut on_event: impl FnMut(&MonitorEvent)) {
        for chunk in samples.chunks(self.chunk_samples) {
            let started = *self.started.get_or_insert_with(Instant::now);
            if self.pace == Pace::RealTime {
                let due = started + self.period * self.periods as u32;
                let now = Instant::now();
                if now < due {
                    std::thread::sleep(due - now);
                } else if now - due > self.period {
                    self.late_periods += 1;
                }
            }
            self.periods += 1;
            let cut_before = self.monitor.windows_cut();
            let t = Instant::now();
            self.monitor.push(chunk, &mut self.events);
            let cost = t.elapsed();
            if self.monitor.windows_cut() == cut_before {
                self.quiet.push(cost);
            } else {
                self.with_window.push(cost);
            }
            self.samples += chunk.len();
            self.tally.take(&mut self.events, &mut on_event);
        }
    }

    /// Ends the stream (waiting up to `timeout` for running localizations)
    /// and returns the measurements.
    pub fn finish(
        mut self,
        timeout: Duration,
        mut on_event: impl FnMut(&MonitorEvent),
    ) -> Result<ReplayStats> {
        let mut events = self.monitor.finish(timeout)?;
        self.tally.take(&mut events, &mut on_event);
        Ok(ReplayStats {
            samples: self.samples,
            collisions: self.tally.collisions,
            decision_latency: Percentiles::of(&mut self.tally.latencies),
            localization_time: Percentiles::of(&mut self.tally.localization),
            monitor_overhead: Percentiles::of(&mut self.tally.overhead),
            quiet_push: Percentiles::of(&mut self.quiet),
            window_push: Percentiles::of(&mut self.with_window),
            late_periods: self.late_periods,
        })
    }
}

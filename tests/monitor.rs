//! The real-time monitor against the batch path: on the shipped sample
//! recordings, on synthetic trials and on a generated hour with 500
//! collisions, `CollisionMonitor` finds every collision the batch segmenter
//! finds, within ±2 samples, and none besides (none at all in an hour of
//! noise); for the same window it gives the same answer. Bad samples are
//! reported and never cost a collision; chunking changes nothing; running
//! localization on the monitor's thread changes nothing.

use std::sync::Arc;
use std::time::Duration;

mod common;

use rlcnn::backend::gpu::GpuBackend;
use rlcnn::backend::BackendChoice;
use rlcnn::core::model::AXES;
use rlcnn::core::rng::SplitMix64;
use rlcnn::core::window::{Rejection, Sample};
use rlcnn::monitor::{CollisionEvent, CollisionMonitor, Execution, MonitorEvent, MonitorOptions};
use rlcnn::pipeline::recording::{read_csv, CsvColumns, Recording};
use rlcnn::pipeline::segment::{segment, DetectorParams};
use rlcnn::research::synth::{self, SynthParams};
use rlcnn::{Localizer, ModelWeights, Scored};

const SHIPPED: &str = "weights/rlcnn-case1.f16.safetensors";
const WAIT: Duration = Duration::from_secs(60);

fn shipped_localizer() -> Arc<Localizer> {
    let weights = Arc::new(ModelWeights::load(SHIPPED).expect("shipped weights load"));
    Arc::new(
        Localizer::builder(weights)
            .backend(BackendChoice::Cpu)
            .threads(1)
            .build()
            .unwrap(),
    )
}

fn options(execution: Execution) -> MonitorOptions {
    MonitorOptions {
        execution,
        // Off for one setting below, so that both are tested.
        warm_up: !matches!(execution, Execution::Thread) || !NO_WARM_UP.with(|w| w.get()),
        ..MonitorOptions::default()
    }
}

thread_local! {
    static NO_WARM_UP: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Every event of the samples pushed `chunk` at a time, then finished.
fn monitor_events(
    localizer: &Arc<Localizer>,
    samples: &[Sample],
    chunk: usize,
    execution: Execution,
) -> Vec<MonitorEvent> {
    let mut monitor = CollisionMonitor::new(localizer.clone(), options(execution)).unwrap();
    let mut events = Vec::new();
    for part in samples.chunks(chunk) {
        monitor.push(part, &mut events);
    }
    events.extend(monitor.finish(WAIT).unwrap());
    events
}

fn collisions(events: &[MonitorEvent]) -> Vec<CollisionEvent> {
    events
        .iter()
        .filter_map(|e| e.collision().cloned())
        .collect()
}

/// The batch path: the segmenter over the whole recording, then the
/// localizer on every window cut.
fn batch_collisions(localizer: &Localizer, recording: &Recording) -> Vec<(usize, Scored)> {
    let pre = localizer.weights().metadata.pre_trigger_samples;
    let segments = segment(recording, &DetectorParams::default(), pre).unwrap();
    let onsets: Vec<usize> = segments.iter().map(|s| s.onset_sample).collect();
    let mut answers: Vec<Option<Scored>> = vec![None; segments.len()];
    let mut windows = Vec::new();
    let mut at = Vec::new();
    for (i, s) in segments.into_iter().enumerate() {
        match s.window {
            Ok(w) => {
                windows.push(w);
                at.push(i);
            }
            Err(r) => answers[i] = Some(Err(r)),
        }
    }
    for (i, a) in at.into_iter().zip(localizer.localize(windows).unwrap()) {
        answers[i] = Some(a);
    }
    onsets
        .into_iter()
        .zip(answers.into_iter().map(Option::unwrap))
        .collect()
}

/// Same collisions within ±2 samples, none missing, none extra; the same
/// answer wherever the onset (hence the window) is the same. Returns how
/// many onsets were identical.
fn assert_same_collisions(
    label: &str,
    batch: &[(usize, Scored)],
    live: &[CollisionEvent],
) -> usize {
    let b: Vec<usize> = batch.iter().map(|(o, _)| *o).collect();
    let l: Vec<usize> = live.iter().map(|c| c.onset_sample).collect();
    assert_eq!(
        b.len(),
        l.len(),
        "{label}: batch onsets {b:?}\nmonitor onsets {l:?}"
    );
    let mut identical = 0;
    for ((onset, answer), event) in batch.iter().zip(live) {
        assert!(
            onset.abs_diff(event.onset_sample) <= 2,
            "{label}: batch onset {onset}, monitor onset {}",
            event.onset_sample
        );
        if *onset == event.onset_sample {
            identical += 1;
            assert_eq!(answer, &event.answer, "{label}: onset {onset}");
        }
    }
    identical
}

#[test]
fn shipped_recordings_give_the_batch_collisions_and_answers() {
    let localizer = shipped_localizer();
    let files = common::shipped_sample_recordings();
    for file in files {
        let recording = read_csv(&file, &CsvColumns::default()).unwrap();
        let batch = batch_collisions(&localizer, &recording);
        assert_eq!(batch.len(), 1, "{}", file.display());
        let events = monitor_events(&localizer, &recording.samples, 15, Execution::Inline);
        let live = collisions(&events);
        let identical = assert_same_collisions(&file.display().to_string(), &batch, &live);
        assert_eq!(
            identical,
            1,
            "{}: the same onset as the batch path",
            file.display()
        );
        let latency = live[0].decision_latency.expect("a complete window");
        assert!(latency > Duration::ZERO);
    }
}

#[test]
fn synthetic_trials_give_the_batch_collisions() {
    let localizer = shipped_localizer();
    let params = SynthParams::default();
    let mut identical = 0;
    let points = synth::points(&params);
    for point in points.iter().step_by(2) {
        let trial = synth::trial(&params, *point, 1);
        let batch = batch_collisions(&localizer, &trial.recording);
        let events = monitor_events(&localizer, &trial.recording.samples, 15, Execution::Inline);
        let label = synth::trial_file_name(*point, 1);
        identical += assert_same_collisions(&label, &batch, &collisions(&events));
    }
    // Near-threshold onsets may move by a sample; most must not.
    assert!(
        identical * 10 >= points.len() / 2 * 9,
        "{identical} identical onsets"
    );
}

/// Gravity and sensor noise on every axis, and at each onset a damped
/// vibration of its own amplitude and frequencies; only the bursts still
/// ringing are evaluated, so an hour takes a second.
fn generated_recording(samples: usize, onsets: &[usize], seed: u64) -> Recording {
    let rate = 1500.0;
    let mut rng = SplitMix64::new(seed);
    let bursts: Vec<(f64, f64, f64)> = onsets
        .iter()
        .map(|_| {
            (
                rng.uniform_in(0.4, 3.0),
                rng.uniform_in(80.0, 160.0),
                rng.uniform_in(30.0, 70.0),
            )
        })
        .collect();
    let ring_samples = (0.5 * rate) as usize;
    let mut next = 0;
    let data = (0..samples)
        .map(|t| {
            let mut s: Sample = [0.0; AXES];
            for (a, v) in s.iter_mut().enumerate() {
                let base = if a == 2 { 9.81 } else { 0.0 };
                *v = (base + 0.02 * rng.normal()) as f32;
            }
            while next < onsets.len() && onsets[next] + ring_samples < t {
                next += 1;
            }
            for (k, &onset) in onsets.iter().enumerate().skip(next) {
                if onset > t {
                    break;
                }
                let (amplitude, f1, f2) = bursts[k];
                let dt = (t - onset) as f64 / rate;
                let env = amplitude * (-dt / 0.03).exp();
                let tau = 2.0 * std::f64::consts::PI * dt;
                s[0] += (env * (tau * f1).sin()) as f32;
                s[1] += (0.5 * env * (tau * f2).sin()) as f32;
                s[4] += (0.8 * env * (tau * 60.0).sin()) as f32;
            }
            s
        })
        .collect();
    Recording {
        source: "generated".into(),
        sample_rate_hz: rate,
        start_time_s: 0.0,
        samples: data,
    }
}

const HOUR_SAMPLES: usize = 3600 * 1500;

#[test]
fn an_hour_with_500_collisions_gives_the_batch_collisions() {
    // Gaps of 0.7 to 13.7 s (7.2 s on average), and one pair 50 ms apart:
    // the second of those falls in the first's refractory period, for the
    // batch path and the monitor alike.
    let mut rng = SplitMix64::new(41);
    let mut onsets = Vec::new();
    let mut t = 2000usize;
    while onsets.len() < 500 {
        onsets.push(t);
        if onsets.len() == 250 {
            onsets.push(t + 75);
        }
        t = *onsets.last().unwrap() + rng.uniform_in(1050.0, 20_550.0) as usize;
    }
    let end = (*onsets.last().unwrap() + 3000).max(HOUR_SAMPLES);
    let recording = generated_recording(end, &onsets, 7);
    let localizer = shipped_localizer();
    let batch = batch_collisions(&localizer, &recording);
    assert_eq!(onsets.len(), 500);
    assert_eq!(
        batch.len(),
        499,
        "the batch path sees all but the pair's second"
    );
    let events = monitor_events(&localizer, &recording.samples, 15, Execution::Inline);
    let live = collisions(&events);
    let identical = assert_same_collisions("generated hour", &batch, &live);
    eprintln!("generated hour: {identical} of 499 onsets identical to the batch path's");
    assert!(identical >= 450, "{identical} of 499 onsets identical");
    assert_eq!(onsets[250], onsets[249] + 75);
    let truths = onsets
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != 250)
        .map(|(_, o)| o);
    for (event, truth) in live.iter().zip(truths) {
        assert!(
            event.onset_sample.abs_diff(*truth) <= 3,
            "{} vs {truth}",
            event.onset_sample
        );
        assert!(event.answer.is_ok());
    }
}

#[test]
fn an_hour_of_noise_gives_no_event() {
    let recording = generated_recording(HOUR_SAMPLES, &[], 9);
    let localizer = shipped_localizer();
    let events = monitor_events(&localizer, &recording.samples, 15, Execution::Inline);
    assert!(
        events.is_empty(),
        "{} events in pure noise: {:?}",
        events.len(),
        &events[..events.len().min(3)]
    );
}

#[test]
fn chunking_and_execution_change_nothing() {
    let onsets = [3000, 6000, 6100, 9000, 12_500];
    let recording = generated_recording(15_000, &onsets, 3);
    let localizer = shipped_localizer();
    let reference = collisions(&monitor_events(
        &localizer,
        &recording.samples,
        15,
        Execution::Inline,
    ));
    assert_eq!(reference.len(), 4);
    for (chunk, execution) in [
        (1, Execution::Inline),
        (997, Execution::Inline),
        (15_000, Execution::Inline),
        (15, Execution::Thread),
        (1, Execution::Thread),
    ] {
        NO_WARM_UP.with(|w| w.set(chunk == 1));
        let got = collisions(&monitor_events(
            &localizer,
            &recording.samples,
            chunk,
            execution,
        ));
        NO_WARM_UP.with(|w| w.set(false));
        assert_eq!(got.len(), reference.len(), "chunk {chunk} {execution:?}");
        for (a, b) in got.iter().zip(&reference) {
            assert_eq!(
                a.onset_sample, b.onset_sample,
                "chunk {chunk} {execution:?}"
            );
            assert_eq!(a.answer, b.answer, "chunk {chunk} {execution:?}");
        }
    }
    // By default the monitor localizes on its own thread.
    let monitor = CollisionMonitor::new(localizer.clone(), MonitorOptions::default()).unwrap();
    assert!(monitor.localizes_off_thread());
}

#[test]
fn bad_samples_are_reported_and_cost_no_collision() {
    let onsets = [3000, 6000, 9000];
    let mut recording = generated_recording(12_000, &onsets, 5);
    // NaN inside the second collision's window, and a NaN run in quiet
    // noise before the third; one clipped sample after it.
    recording.samples[6100][3] = f32::NAN;
    for s in &mut recording.samples[7000..7050] {
        s[0] = f32::NAN;
    }
    recording.samples[10_500][5] = 50.0;
    let weights = Arc::new(ModelWeights::load(SHIPPED).unwrap());
    let localizer = Arc::new(
        Localizer::builder(weights)
            .backend(BackendChoice::Cpu)
            .threads(1)
            .full_scale([40.0; AXES])
            .build()
            .unwrap(),
    );
    let events = monitor_events(&localizer, &recording.samples, 15, Execution::Inline);
    let hits = collisions(&events);
    assert_eq!(
        hits.iter()
            .map(|c| c.onset_sample / 1000)
            .collect::<Vec<_>>(),
        vec![3, 6, 9],
        "{hits:?}"
    );
    assert!(hits[0].answer.is_ok());
    assert!(
        matches!(hits[1].answer, Err(Rejection::NonFinite { axis: 3, .. })),
        "{:?}",
        hits[1].answer
    );
    assert!(
        hits[2].answer.is_ok(),
        "the detector recovers after the NaN run"
    );
    let runs: Vec<String> = events
        .iter()
        .filter_map(|e| match e {
            MonitorEvent::BadSamplesBegan { reason } => Some(format!("began {reason}")),
            MonitorEvent::BadSamplesEnded {
                first_sample,
                samples,
            } => Some(format!("ended {first_sample}+{samples}")),
            _ => None,
        })
        .collect();
    assert_eq!(
        runs,
        vec![
            "began non-finite value (NaN or Inf) at sample 6100, axis gx".to_string(),
            "ended 6100+1".into(),
            "began non-finite value (NaN or Inf) at sample 7000, axis ax".into(),
            "ended 7000+50".into(),
            "began sensor clipped: value at or beyond full scale at sample 10500, axis gz".into(),
            "ended 10500+1".into(),
        ]
    );
}

#[test]
fn a_stream_ending_inside_a_window_reports_the_collision() {
    let recording = generated_recording(3200, &[3000], 5);
    let localizer = shipped_localizer();
    let events = monitor_events(&localizer, &recording.samples, 15, Execution::Inline);
    let hits = collisions(&events);
    assert_eq!(hits.len(), 1);
    assert!(matches!(
        hits[0].answer,
        Err(Rejection::TooCloseToEdge {
            recording_samples: 3200,
            ..
        })
    ));
    assert_eq!(hits[0].decision_latency, None);
}

#[test]
fn monitor_refuses_bad_options() {
    let localizer = shipped_localizer();
    for (options, expected) in [
        (
            MonitorOptions {
                noise_window_samples: 10,
                ..MonitorOptions::default()
            },
            "noise window must be from 64",
        ),
        (
            MonitorOptions {
                pre_trigger_samples: Some(400),
                ..MonitorOptions::default()
            },
            "pre-trigger length must be below",
        ),
        (
            MonitorOptions {
                detector: DetectorParams {
                    threshold_k: f64::NAN,
                    ..DetectorParams::default()
                },
                ..MonitorOptions::default()
            },
            "--threshold-k",
        ),
    ] {
        let err = CollisionMonitor::new(localizer.clone(), options)
            .err()
            .unwrap();
        assert!(err.to_string().contains(expected), "{err}");
    }
}

#[test]
fn on_a_gpu_backend_the_monitor_localizes_off_thread_with_the_cpu_answers() {
    let onsets = [3000, 6000, 9000];
    let recording = generated_recording(12_000, &onsets, 13);
    let cpu = shipped_localizer();
    let weights = Arc::new(ModelWeights::load(SHIPPED).unwrap());
    let backend = GpuBackend::new(common::gpu(), &weights, 4).unwrap();
    let gpu = Arc::new(Localizer::new(weights, Box::new(backend)));
    let monitor = CollisionMonitor::new(gpu.clone(), MonitorOptions::default()).unwrap();
    assert!(
        monitor.localizes_off_thread(),
        "the default: off the caller's thread"
    );
    let want = collisions(&monitor_events(
        &cpu,
        &recording.samples,
        15,
        Execution::Inline,
    ));
    let got = collisions(&monitor_events(
        &gpu,
        &recording.samples,
        15,
        Execution::Thread,
    ));
    assert_eq!(want.len(), 3);
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g.onset_sample, w.onset_sample);
        let (g, w) = (g.answer.as_ref().unwrap(), w.answer.as_ref().unwrap());
        assert_eq!(g.region, w.region);
        assert!(
            common::close(g.p_upper, w.p_upper),
            "{} vs {}",
            g.p_upper,
            w.p_upper
        );
        for (a, b) in g.p_leaf.iter().zip(&w.p_leaf) {
            assert!(common::close(*a, *b), "{a} vs {b}");
        }
    }
}

//! A synthetic collision data set with the structure of the paper's
//! (Section 3), from the physics it describes (`rlcnn synth`).
//!
//! The charger hangs on an elastic compensator whose axis lies
//! `axis_offset_mm` below the charger's centre line. A collision at point
//! (x, y) of the port face (origin at the port centre, y up) is an axial
//! impulse there. It excites the compensator's lightly damped modes:
//!
//! - axial (z): amplitude ∝ the impulse;
//! - pitch (about x): ∝ the lever arm about the compensator axis, y + offset.
//!   The offset is larger than the face, so upper and lower hits pitch the
//!   charger the same way and differ only in how much: the similarity the
//!   root stage exists to isolate;
//! - roll (about y): ∝ x;
//! - two lateral modes: the tangential (sliding) part of the contact force,
//!   along the contact point's radial direction, a fraction `friction` of it.
//!
//! The IMU on top of the charger, at (0, `imu_y_mm`, `imu_z_mm`) from the
//! pivot, sees linear acceleration plus angular acceleration × its lever arm,
//! and angular rate; plus gravity, sensor noise, a per-trial bias, and
//! 16-bit quantization at ±16 g / ±2000 °/s.
//!
//! What makes it hard, each a parameter: joint configuration (mode
//! frequencies shift by `frequency_spread`, damping by `damping_spread`),
//! approach speed (`speed_spread`), the contact point missing the ideal one
//! (`contact_deviation_mm`, `hard_region_deviation_mm` in R4–R7 as the
//! paper observes), the cable-driven arm's low-frequency vibration, and
//! onset jitter.
//!
//! Geometry: 8 regions, R1–R4 in the upper half at 157.5°, 112.5°, 67.5°,
//! 22.5° and R5–R8 in the lower half at −22.5°, −67.5°, −112.5°, −157.5°;
//! 6 points per region, `point_spacing_mm` apart along the radius from
//! `inner_radius_mm`. Each trial is a recording of `recording_samples` with
//! one collision, segmented by the shipped [`Segmenter`](crate::pipeline::segment::Segmenter); a trial the
//! detector does not cut exactly one whole window from is dropped (the
//! paper's "data cleaning") and counted.

use serde::{Deserialize, Serialize};

use crate::core::localization::Region;
use crate::core::model::AXES;
use crate::core::rng::SplitMix64;
use crate::pipeline::recording::{Recording, Sample};
use crate::pipeline::segment::{segment, DetectorParams};

/// Regions of the port face.
pub const REGIONS: usize = 8;
/// Collision points per region.
pub const POINTS_PER_REGION: usize = 6;
/// Collision points in all.
pub const POINTS: usize = REGIONS * POINTS_PER_REGION;
/// Zero-shot cases (paper Table 1): each holds out one point per region.
pub const CASES: usize = 5;

const GRAVITY: f64 = 9.81;
const ACCEL_LSB: f64 = 16.0 * GRAVITY / 32_768.0;
const GYRO_LSB: f64 = 2_000.0 * std::f64::consts::PI / 180.0 / 32_768.0;

/// One of the compensator's modes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mode {
    /// Natural frequency, Hz.
    pub frequency_hz: f64,
    /// Damping ratio.
    pub damping_ratio: f64,
}

/// Every parameter of the generator; the defaults make the shipped data set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthParams {
    /// The generator's seed.
    pub seed: u64,
    /// Trials (recordings) per collision point; 118 × 48 ≈ the paper's 5 653.
    pub trials_per_point: usize,
    /// Samples per second.
    pub sample_rate_hz: f64,
    /// Samples per trial recording.
    pub recording_samples: usize,
    /// Nominal onset within a trial recording, and its uniform jitter (±).
    pub onset_sample: usize,
    /// Largest shift of the true onset, samples.
    pub onset_jitter_samples: usize,
    /// Samples before the onset in each window.
    pub pre_trigger_samples: usize,
    /// Radius of the innermost points, mm.
    pub inner_radius_mm: f64,
    /// Spacing of the points along a radius, mm.
    pub point_spacing_mm: f64,
    /// Compensator axis below the charger's centre line.
    pub axis_offset_mm: f64,
    /// The IMU's offset from the port axis along y, mm.
    pub imu_y_mm: f64,
    /// The IMU's offset along z, mm.
    pub imu_z_mm: f64,
    /// The compensator's axial mode.
    pub axial: Mode,
    /// Its pitch mode.
    pub pitch: Mode,
    /// Its roll mode.
    pub roll: Mode,
    /// Its lateral mode along x.
    pub lateral_x: Mode,
    /// Its lateral mode along y.
    pub lateral_y: Mode,
    /// Peak axial acceleration of a nominal hit, m/s².
    pub axial_peak_m_s2: f64,
    /// Peak angular acceleration per mm of lever arm, rad/s² / mm.
    pub rotation_peak_per_mm: f64,
    /// Tangential share of the contact force.
    pub friction: f64,
    /// Relative spread (σ) of mode frequencies with the joint configuration.
    pub frequency_spread: f64,
    /// Relative spread of the damping ratios between trials.
    pub damping_spread: f64,
    /// Relative spread of the approach speed between trials.
    pub speed_spread: f64,
    /// σ of the contact point's miss, per axis, mm.
    pub contact_deviation_mm: f64,
    /// The same in R4–R7.
    pub hard_region_deviation_mm: f64,
    /// Arm vibration: amplitude (m/s², rad/s) and frequency range.
    pub arm_vibration_m_s2: f64,
    /// The arm's vibration on the gyroscope, rad/s.
    pub arm_vibration_rad_s: f64,
    /// Range of the arm's vibration frequency, Hz.
    pub arm_vibration_hz: (f64, f64),
    /// Accelerometer noise, m/s² (standard deviation).
    pub accel_noise_m_s2: f64,
    /// Gyroscope noise, rad/s (standard deviation).
    pub gyro_noise_rad_s: f64,
    /// Accelerometer bias spread, m/s².
    pub accel_bias_m_s2: f64,
    /// Gyroscope bias spread, rad/s.
    pub gyro_bias_rad_s: f64,
}

impl Default for SynthParams {
    fn default() -> Self {
        let mode = |frequency_hz, damping_ratio| Mode {
            frequency_hz,
            damping_ratio,
        };
        SynthParams {
            seed: 1,
            trials_per_point: 118,
            sample_rate_hz: crate::core::model::SAMPLE_RATE_HZ,
            recording_samples: 1_200,
            onset_sample: 600,
            onset_jitter_samples: 60,
            pre_trigger_samples: crate::core::model::PRE_TRIGGER_SAMPLES,
            inner_radius_mm: 4.0,
            point_spacing_mm: 1.0,
            axis_offset_mm: 30.0,
            imu_y_mm: 45.0,
            imu_z_mm: 60.0,
            axial: mode(210.0, 0.030),
            pitch: mode(48.0, 0.025),
            roll: mode(55.0, 0.025),
            lateral_x: mode(120.0, 0.040),
            lateral_y: mode(135.0, 0.040),
            axial_peak_m_s2: 8.0,
            rotation_peak_per_mm: 4.0,
            friction: 0.15,
            frequency_spread: 0.03,
            damping_spread: 0.15,
            speed_spread: 0.15,
            contact_deviation_mm: 0.12,
            hard_region_deviation_mm: 0.35,
            arm_vibration_m_s2: 0.2,
            arm_vibration_rad_s: 0.01,
            arm_vibration_hz: (2.0, 8.0),
            accel_noise_m_s2: 0.03,
            gyro_noise_rad_s: 0.003,
            accel_bias_m_s2: 0.05,
            gyro_bias_rad_s: 0.003,
        }
    }
}

/// A collision point of the port face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    /// 0..48: region-major, then radius.
    pub index: usize,
    /// The region it lies in.
    pub region: Region,
    /// 0..6 along the radius.
    pub radial_index: usize,
    /// Its x on the port face, mm.
    pub x_mm: f64,
    /// Its y on the port face, mm.
    pub y_mm: f64,
}

/// Angle of region `r` (0-based) on the face, degrees.
pub fn region_angle_deg(r: usize) -> f64 {
    if r < 4 {
        157.5 - 45.0 * r as f64
    } else {
        -22.5 - 45.0 * (r - 4) as f64
    }
}

/// The 48 collision points.
pub fn points(params: &SynthParams) -> Vec<Point> {
    (0..POINTS)
        .map(|index| {
            let (r, j) = (index / POINTS_PER_REGION, index % POINTS_PER_REGION);
            let angle = region_angle_deg(r).to_radians();
            let radius = params.inner_radius_mm + j as f64 * params.point_spacing_mm;
            Point {
                index,
                region: Region::from_index(r).expect("r < 8"),
                radial_index: j,
                x_mm: radius * angle.cos(),
                y_mm: radius * angle.sin(),
            }
        })
        .collect()
}

/// The zero-shot point of each region in case `case` (0-based): a seeded
/// permutation of each region's points, so the 5 cases hold out 5 different
/// points of every region.
pub fn zero_shot_points(params: &SynthParams, case: usize) -> [usize; REGIONS] {
    assert!(case < CASES, "case {case} of {CASES}");
    let rng = SplitMix64::new(params.seed).fork(0x5e7);
    std::array::from_fn(|r| {
        let mut order: Vec<usize> = (0..POINTS_PER_REGION).collect();
        let mut g = rng.fork(r as u64);
        for i in (1..order.len()).rev() {
            order.swap(i, (g.next_u64() % (i as u64 + 1)) as usize);
        }
        r * POINTS_PER_REGION + order[case]
    })
}

/// One generated trial: its recording and where the collision was.
pub struct Trial {
    /// The point hit.
    pub point: Point,
    /// The trial's number at that point.
    pub trial: usize,
    /// The trial's recording.
    pub recording: Recording,
    /// The sample the contact happened in (the truth, before detection).
    pub true_onset_sample: usize,
}

/// A damped mode's response to an impulse at t = 0: (q, q', q'') with
/// peak |q''| ≈ `peak`.
fn mode_response(mode: Mode, peak: f64, t: f64) -> (f64, f64, f64) {
    if t < 0.0 {
        return (0.0, 0.0, 0.0);
    }
    let w = 2.0 * std::f64::consts::PI * mode.frequency_hz;
    let sigma = mode.damping_ratio * w;
    let wd = w * (1.0 - mode.damping_ratio.powi(2)).sqrt();
    let a = peak / (wd * wd);
    let (e, s, c) = ((-sigma * t).exp(), (wd * t).sin(), (wd * t).cos());
    let q = a * e * s;
    let dq = a * e * (wd * c - sigma * s);
    let ddq = a * e * ((sigma * sigma - wd * wd) * s - 2.0 * sigma * wd * c);
    (q, dq, ddq)
}

/// Generates trial `trial` of point `point`, deterministic for the seed.
pub fn trial(params: &SynthParams, point: Point, trial: usize) -> Trial {
    let mut rng = SplitMix64::new(params.seed).fork(((point.index as u64) << 32) | trial as u64);
    let p = params;
    let rate = p.sample_rate_hz;
    // Joint configuration: all modes shift together a little, each a bit more.
    let common = 1.0 + p.frequency_spread * rng.normal();
    let shift = |m: Mode, rng: &mut SplitMix64| Mode {
        frequency_hz: m.frequency_hz * common * (1.0 + p.frequency_spread / 3.0 * rng.normal()),
        damping_ratio: (m.damping_ratio * (1.0 + p.damping_spread * rng.normal())).max(0.005),
    };
    let (axial, pitch, roll, lat_x, lat_y) = (
        shift(p.axial, &mut rng),
        shift(p.pitch, &mut rng),
        shift(p.roll, &mut rng),
        shift(p.lateral_x, &mut rng),
        shift(p.lateral_y, &mut rng),
    );
    let speed = (1.0 + p.speed_spread * rng.normal()).max(0.3);
    let hard = (3..7).contains(&point.region.index());
    let dev = if hard {
        p.hard_region_deviation_mm
    } else {
        p.contact_deviation_mm
    };
    let (x, y) = (
        point.x_mm + dev * rng.normal(),
        point.y_mm + dev * rng.normal(),
    );
    let radius = x.hypot(y).max(1e-9);
    let friction = p.friction * (1.0 + 0.2 * rng.normal());
    let jitter = p.onset_jitter_samples as f64;
    let onset_s = (p.onset_sample as f64 + rng.uniform_in(-jitter, jitter)) / rate;
    let arm_hz = rng.uniform_in(p.arm_vibration_hz.0, p.arm_vibration_hz.1);
    let arm_amp = rng.uniform_in(0.5, 1.5);
    // 6.283, not TAU: the shipped data set and weights were made with it.
    #[allow(clippy::approx_constant)]
    let arm_phase: [f64; AXES] = std::array::from_fn(|_| rng.uniform_in(0.0, 6.283));
    let tilt = (0.01 * rng.normal(), 0.01 * rng.normal());
    let bias: [f64; AXES] = std::array::from_fn(|a| {
        if a < 3 {
            p.accel_bias_m_s2 * rng.normal()
        } else {
            p.gyro_bias_rad_s * rng.normal()
        }
    });
    let (py, pz) = (p.imu_y_mm / 1000.0, p.imu_z_mm / 1000.0);
    let axial_peak = p.axial_peak_m_s2 * speed;
    let pitch_peak = p.rotation_peak_per_mm * speed * (y + p.axis_offset_mm);
    let roll_peak = p.rotation_peak_per_mm * speed * x;
    let lateral_peak = p.axial_peak_m_s2 * speed * friction;
    let samples: Vec<Sample> = (0..p.recording_samples)
        .map(|i| {
            let t = i as f64 / rate;
            let tc = t - onset_s;
            let (_, _, z_dd) = mode_response(axial, axial_peak, tc);
            let (_, px_d, px_dd) = mode_response(pitch, pitch_peak, tc);
            let (_, ry_d, ry_dd) = mode_response(roll, roll_peak, tc);
            let (_, _, x_dd) = mode_response(lat_x, lateral_peak * x / radius, tc);
            let (_, _, y_dd) = mode_response(lat_y, lateral_peak * y / radius, tc);
            // a = a_lin + α × p with α = (θx'', θy'', 0), p = (0, py, pz).
            let mut v = [
                x_dd + ry_dd * pz + GRAVITY * tilt.1,
                y_dd - px_dd * pz - GRAVITY * tilt.0,
                z_dd + px_dd * py + GRAVITY,
                px_d,
                ry_d,
                0.05 * (px_d - ry_d),
            ];
            let arm = (2.0 * std::f64::consts::PI * arm_hz * t).sin() * arm_amp;
            for (a, value) in v.iter_mut().enumerate() {
                let (vibration, noise, lsb) = if a < 3 {
                    (p.arm_vibration_m_s2, p.accel_noise_m_s2, ACCEL_LSB)
                } else {
                    (p.arm_vibration_rad_s, p.gyro_noise_rad_s, GYRO_LSB)
                };
                let arm_axis = vibration * arm * (1.0 + 0.3 * arm_phase[a].sin());
                let raw = *value + arm_axis + bias[a] + noise * rng.normal();
                *value = (raw / lsb).round().clamp(-32_768.0, 32_767.0) * lsb;
            }
            v.map(|x| x as f32)
        })
        .collect();
    Trial {
        point,
        trial,
        recording: Recording {
            source: trial_file_name(point, trial).into(),
            sample_rate_hz: rate,
            start_time_s: 0.0,
            samples,
        },
        true_onset_sample: (onset_s * rate).ceil() as usize,
    }
}

/// `p07-t012.csv`: point 7, trial 12.
pub fn trial_file_name(point: Point, trial: usize) -> String {
    format!("p{:02}-t{trial:03}.csv", point.index)
}

pub use crate::research::example::Example;

/// `recordings/p07-t012.csv`: where a data set holds the trial's recording,
/// and what its windows' `recording` label says.
pub fn trial_recording_path(point: Point, trial: usize) -> String {
    format!("recordings/{}", trial_file_name(point, trial))
}

/// Segments a trial with the shipped detector: its one window, or none
/// when the detector does not find exactly one whole window. Fails only on
/// parameters the segmenter refuses (a pre-trigger of a window or more).
pub fn cut(params: &SynthParams, trial: &Trial) -> crate::error::Result<Option<Example>> {
    let mut segments = segment(
        &trial.recording,
        &DetectorParams::default(),
        params.pre_trigger_samples,
    )?;
    Ok(match segments.pop() {
        Some(only) if segments.is_empty() => only.window.ok().map(|window| Example {
            window,
            point: trial.point.index,
            region: trial.point.region,
            group: trial.point.region.half().leaf_index(),
            recording: trial_recording_path(trial.point, trial.trial),
            trial: Some(trial.trial.to_string()),
            configuration: None,
            onset_sample: only.onset_sample,
            true_onset_sample: Some(trial.true_onset_sample),
            extra: Vec::new(),
        }),
        _ => None,
    })
}

/// The data set: every point's trials, segmented, in point-then-trial order.
pub struct DataSet {
    /// Every window, with its label.
    pub examples: Vec<Example>,
    /// Trials without exactly one whole window.
    pub dropped: usize,
}

/// Generates the data set, calling `each` with every trial (e.g. to write
/// its recording) before it is segmented.
pub fn generate(
    params: &SynthParams,
    mut each: impl FnMut(&Trial) -> crate::error::Result<()>,
) -> crate::error::Result<DataSet> {
    let mut examples = Vec::with_capacity(POINTS * params.trials_per_point);
    let mut dropped = 0;
    for point in points(params) {
        for t in 0..params.trials_per_point {
            let trial = trial(params, point, t);
            each(&trial)?;
            match cut(params, &trial)? {
                Some(e) => examples.push(e),
                None => dropped += 1,
            }
        }
    }
    Ok(DataSet { examples, dropped })
}

/// Which examples of a case train and which test: the zero-shot points never
/// appear in `train` or `validation`. The 8:2 split of the case's collision
/// points is deterministic for the seed.
#[derive(Clone, Debug, PartialEq)]
pub struct CaseSplit {
    /// The points held out of training, one per region.
    pub zero_shot_points: [usize; REGIONS],
    /// Indices of the training windows.
    pub train: Vec<usize>,
    /// Indices of the validation windows.
    pub validation: Vec<usize>,
    /// Indices of the test windows (the zero-shot points).
    pub test: Vec<usize>,
}

/// Splits `examples` for `case` (0-based): the zero-shot points' windows are the test set.
/// The first repeat's split; [`split_case_repeat`] gives the others.
pub fn split_case(params: &SynthParams, examples: &[Example], case: usize) -> CaseSplit {
    split_case_repeat(params, examples, case, 0)
}

/// Splits `examples` for `case` and `repeat` (both 0-based). The test set is
/// the case's zero-shot points' windows whatever the repeat; the repeats
/// differ in which of the other windows validate (each trial's windows go to
/// one side together, about 2 in 10 trials to validation). Repeat 0 draws
/// the same split as every earlier version of this function.
pub fn split_case_repeat(
    params: &SynthParams,
    examples: &[Example],
    case: usize,
    repeat: usize,
) -> CaseSplit {
    let zero_shot = zero_shot_points(params, case);
    // Repeat 0 keeps the stream the single split always used.
    let stream = 0xCA5E_0000 + case as u64 + ((repeat as u64) << 20);
    let mut rng = SplitMix64::new(params.seed).fork(stream);
    let (mut train, mut validation, mut test) = (Vec::new(), Vec::new(), Vec::new());
    // One draw per trial (point, trial number), in the order trials first
    // appear, so a trial's windows never straddle train and validation.
    let mut side = std::collections::HashMap::new();
    for (i, e) in examples.iter().enumerate() {
        if zero_shot.contains(&e.point) {
            test.push(i);
        } else if *side
            .entry((e.point, e.trial.as_deref()))
            .or_insert_with(|| rng.uniform() < 0.2)
        {
            validation.push(i);
        } else {
            train.push(i);
        }
    }
    CaseSplit {
        zero_shot_points: zero_shot,
        train,
        validation,
        test,
    }
}

/// Writes a recording as CSV (`t, ax, ay, az, gx, gy, gz`): time to 9
/// decimals (the rate reads back within 0.01 Hz), values to 6 (far below the
/// sensor's LSB).
pub fn write_recording_csv(
    path: &std::path::Path,
    recording: &Recording,
) -> crate::error::Result<()> {
    use std::io::Write;
    let io = |e| crate::error::Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    writeln!(out, "t,ax,ay,az,gx,gy,gz").map_err(io)?;
    for (i, s) in recording.samples.iter().enumerate() {
        writeln!(
            out,
            "{:.9},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
            recording.time_s(i),
            s[0],
            s[1],
            s[2],
            s[3],
            s[4],
            s[5]
        )
        .map_err(io)?;
    }
    out.flush().map_err(io)
}

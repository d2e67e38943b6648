//! Seeded accuracy campaigns of the axis identification on synthetic recordings
//! ([`crate::calibration::synth`], which shares no code with the estimator): the spread of a
//! migrating and of a fixed axis, the calibration of the axis uncertainty, the gyroscope-only
//! estimator's tails and the verdict on raw recordings, the robust range, a heading drift, and
//! magnetometers. `tests/calibration_accuracy.rs` runs a few trials of each in `cargo test`;
//! `cargo bench --bench calibration_accuracy` runs the full campaigns (50 trials per
//! orientation case, 200 per raw noise level) and prints the README table.
//!
//! Every recording: 10,000 samples at 100 Hz, a 1 s static start, 3 flexion cycles over 60 deg,
//! 20 deg of random hand motion, the truth axis Zhu et al.'s PIP (even seeds) or DIP (odd seeds)
//! axis, orientation noise `exp(n)`, `n ~ N(0, sigma^2 I)` per sensor.

use nalgebra::{Unit, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

use crate::calibration::identify::{AxisEstimate, IdentifyOptions, Quality, identify_axis, identify_axis_raw};
use crate::calibration::synth::{RawOptions, SynthOptions, orientation_recording, raw_recording};

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Zhu et al.'s identified PIP axis (seed 002).
pub fn pip_axis() -> Unit<Vector3<f64>> {
    Unit::new_normalize(Vector3::new(0.998, 0.024, 0.061))
}

/// Zhu et al.'s identified DIP axis (seed 002).
pub fn dip_axis() -> Unit<Vector3<f64>> {
    Unit::new_normalize(Vector3::new(0.955, 0.231, 0.184))
}

/// The standard recording of trial `seed` (module docs) at orientation noise `sigma_rad`.
pub fn recording_options(seed: u64, sigma_rad: f64) -> SynthOptions {
    let axis = if seed.is_multiple_of(2) { pip_axis() } else { dip_axis() };
    let mut o = SynthOptions::new(seed, axis);
    o.samples = 10_000;
    o.orientation_noise_rad = sigma_rad;
    o
}

/// A sensor mounting of 25 deg about a random direction.
pub fn mounting(seed: u64) -> UnitQuaternion<f64> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let v = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    UnitQuaternion::from_scaled_axis(v.normalize() * 25.0 * DEG)
}

/// Angle between two directions, rad.
pub fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// The `p`-quantile (nearest rank) of `v`.
pub fn quantile(v: &[f64], p: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    s[((s.len() - 1) as f64 * p).round() as usize]
}

/// The fraction of `v` for which `f` holds.
pub fn fraction<T>(v: &[T], f: impl Fn(&T) -> bool) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.iter().filter(|x| f(x)).count() as f64 / v.len() as f64
}

/// One identification against its truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    pub seed: u64,
    /// Angle between the identified and the true mean axis, rad.
    pub error_rad: f64,
    pub uncertainty_95_rad: f64,
    pub quality: Quality,
    pub spread_max_rad: f64,
    pub spread_noise_95_rad: f64,
    pub angle_min_rad: f64,
    pub angle_max_rad: f64,
    /// Raw recordings: the gyroscope-only estimate's angle to the truth, rad.
    pub gyro_error_rad: Option<f64>,
    /// Raw recordings: the gyroscope fit needed more than one start.
    pub gyro_restarted: bool,
    /// The estimators disagreed (named concern).
    pub disagree: bool,
}

fn trial(seed: u64, truth: &Unit<Vector3<f64>>, e: &AxisEstimate) -> Trial {
    use crate::calibration::identify::ConcernKind;
    Trial {
        seed,
        error_rad: angle(&e.axis, truth),
        uncertainty_95_rad: e.axis_uncertainty_95_rad,
        quality: e.quality,
        spread_max_rad: e.spread_max_rad,
        spread_noise_95_rad: e.spread_noise_95_rad,
        angle_min_rad: e.angle_min_rad,
        angle_max_rad: e.angle_max_rad,
        gyro_error_rad: e.gyro.as_ref().map(|g| angle(&g.axis, truth)),
        gyro_restarted: e.gyro.as_ref().is_some_and(|g| g.starts > 1),
        disagree: e.concerns.iter().any(|c| c.kind == ConcernKind::EstimatorsDisagree),
    }
}

/// An orientation trial with `tweak` applied to the standard recording.
pub fn orientation_trial(seed: u64, sigma_rad: f64, tweak: impl Fn(&mut SynthOptions)) -> (Trial, SynthOptions) {
    let mut o = recording_options(seed, sigma_rad);
    tweak(&mut o);
    let e = identify_axis(&orientation_recording(&o), &IdentifyOptions::default())
        .unwrap_or_else(|err| panic!("seed {seed}: {err}"));
    (trial(seed, &o.axis, &e), o)
}

/// Item: the spread of an axis migrating +-3.5 deg over the range at sigma 0.5 deg, against
/// the same computation on the noise-free recording. Returns the trials and the differences
/// |spread - noise-free spread| (rad).
pub fn migrating_spread(seeds: std::ops::Range<u64>) -> (Vec<Trial>, Vec<f64>) {
    let wobble = |o: &mut SynthOptions| o.wobble_rad = 3.5 * DEG;
    let mut trials = Vec::new();
    let mut differences = Vec::new();
    for seed in seeds {
        let (t, _) = orientation_trial(seed, 0.5 * DEG, wobble);
        let (free, _) = orientation_trial(seed, 0.0, wobble);
        differences.push((t.spread_max_rad - free.spread_max_rad).abs());
        trials.push(t);
    }
    (trials, differences)
}

/// Fixed-axis trials at `sigma_rad`.
pub fn fixed_axis(seeds: std::ops::Range<u64>, sigma_rad: f64) -> Vec<Trial> {
    seeds.map(|s| orientation_trial(s, sigma_rad, |_| {}).0).collect()
}

/// Orientation trials whose distal stream's heading drifts by `drift_rad` over the recording.
pub fn drifting(seeds: std::ops::Range<u64>, sigma_rad: f64, drift_rad: f64) -> Vec<Trial> {
    seeds
        .map(|s| orientation_trial(s, sigma_rad, |o| o.heading_drift_rad = drift_rad).0)
        .collect()
}

/// MEMS noise levels of the raw campaigns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemsLevel {
    pub name: &'static str,
    /// White gyroscope noise per axis, rad/s.
    pub gyro_noise_rad_s: f64,
    /// Gyroscope bias magnitude (random direction per sensor), rad/s.
    pub gyro_bias_rad_s: f64,
    /// White accelerometer noise per axis, m/s^2.
    pub accel_noise_m_s2: f64,
}

/// Good MEMS: 0.17 deg/s white, 0.5 deg/s bias, 0.02 m/s^2.
pub const GOOD_MEMS: MemsLevel = MemsLevel {
    name: "good (0.17 deg/s, 0.5 deg/s bias, 0.02 m/s^2)",
    gyro_noise_rad_s: 0.17 * DEG,
    gyro_bias_rad_s: 0.5 * DEG,
    accel_noise_m_s2: 0.02,
};

/// Typical MEMS: 0.57 deg/s white, 2 deg/s bias, 0.05 m/s^2.
pub const TYPICAL_MEMS: MemsLevel = MemsLevel {
    name: "typical (0.57 deg/s, 2 deg/s bias, 0.05 m/s^2)",
    gyro_noise_rad_s: 0.57 * DEG,
    gyro_bias_rad_s: 2.0 * DEG,
    accel_noise_m_s2: 0.05,
};

/// The magnetometer model of the campaigns: a field of unit length at 60 deg dip, white noise
/// 0.01 per axis, and a hard-iron offset of 0.1 (10 % of the field) in a random direction of
/// each sensor's frame.
pub fn magnetometer(level: &MemsLevel) -> RawOptions {
    RawOptions {
        magnetometer: true,
        mag_noise: 0.01,
        mag_hard_iron: 0.1,
        ..raw_options(level)
    }
}

/// The raw sensor options of a noise level (no magnetometer).
pub fn raw_options(level: &MemsLevel) -> RawOptions {
    RawOptions {
        gyro_noise_rad_s: level.gyro_noise_rad_s,
        gyro_bias_rad_s: level.gyro_bias_rad_s,
        accel_noise_m_s2: level.accel_noise_m_s2,
        ..RawOptions::default()
    }
}

/// A raw trial: the standard motion with random 25 deg mountings of both sensors.
pub fn raw_trial(seed: u64, raw: &RawOptions) -> Trial {
    let mut o = recording_options(seed, 0.0);
    o.proximal_mounting = mounting(seed);
    o.distal_mounting = mounting(seed + 1_000_003);
    let e = identify_axis_raw(&raw_recording(&o, raw), &IdentifyOptions::default())
        .unwrap_or_else(|err| panic!("seed {seed}: {err}"));
    trial(seed, &o.axis, &e)
}

/// Raw trials of one noise level.
pub fn raw_trials(seeds: std::ops::Range<u64>, raw: &RawOptions) -> Vec<Trial> {
    seeds.map(|s| raw_trial(s, raw)).collect()
}

/// Coverage of the uncertainty over `trials`: the fraction whose true error lies below the
/// bound, the median bound and the 95th percentile of the true error (rad).
pub fn coverage(trials: &[Trial]) -> (f64, f64, f64) {
    let bounds: Vec<f64> = trials.iter().map(|t| t.uncertainty_95_rad).collect();
    let errors: Vec<f64> = trials.iter().map(|t| t.error_rad).collect();
    (
        fraction(trials, |t| t.error_rad < t.uncertainty_95_rad),
        quantile(&bounds, 0.5),
        quantile(&errors, 0.95),
    )
}

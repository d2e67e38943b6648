//! Synthetic joint recordings with a known axis, for tests, benchmarks and demonstrations. Pure
//! and seeded (`StdRng::seed_from_u64`): the same options give the same recording.
//!
//! The motion ([`Motion`]): a static start of `static_s`; then the proximal segment wanders (random
//! hand motion: per world axis a sum of two sinusoids of 0.15-0.6 Hz with random phases, peak
//! `wander_rad` per axis, faded in over 0.5 s) from a random base orientation, while the distal
//! segment rotates relative to it about `axis` (proximal segment frame) by
//! `theta(t) = range (1 - cos(2 pi cycles tau / T)) / 2` (tau since the static start, T the
//! moving time: smooth from rest, `cycles` flexion-extension cycles). Optional extras: axis wobble
//! (the rotation at joint angle theta is about `axis` tilted by
//! `wobble_rad sin(2 pi wobble_periods theta / range + p)` about a fixed random direction
//! perpendicular to it, so every finite rotation's axis lies within `wobble_rad` of `axis`; the
//! phase `p` makes the theta^2-weighted mean tilt over the recording's samples zero, so that the
//! true mean axis stays `axis` and the true spread about it is `wobble_rad`), and a rotation about
//! a second axis (no hinge). The segments coincide at neutral (theta = 0).
//!
//! Sensors: `R_sensor = R_segment M` with the mounting `M` (sensor in segment frame).
//! Orientation recordings add white noise `exp(n)`, `n ~ N(0, sigma^2 I)` in each sensor's frame.
//! Raw recordings ([`raw_recording`]): gyro = the body rate from orientations 1 ms apart (central
//! difference) plus white noise and a constant bias of the given magnitude in a random direction;
//! accelerometer = `R^T (0, 0, 9.81)` plus white noise (the hand's own accelerations are
//! neglected: a few cm/s^2 against 9.81 m/s^2); optional magnetometer = `R^T m` with `m` of unit
//! length at 60 deg inclination (dip), plus an optional hard-iron offset (constant in the sensor
//! frame) and noise. Orientation recordings can carry a relative heading drift (the distal
//! stream turned about world z, linearly in time). World z is up.

use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::calibration::identify::{OrientationRecording, RawRecording, RawSamples};

/// Standard gravity, m/s^2.
pub const GRAVITY_M_S2: f64 = 9.81;

/// What to synthesise.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthOptions {
    pub seed: u64,
    /// Total number of samples, static start included.
    pub samples: usize,
    pub sample_rate_hz: f64,
    /// Length of the static start, s.
    pub static_s: f64,
    /// The true hinge axis in the proximal segment frame.
    pub axis: Unit<Vector3<f64>>,
    /// Joint angle range, rad.
    pub range_rad: f64,
    /// Flexion-extension cycles after the static start.
    pub cycles: f64,
    /// Orientation noise per axis on each sensor, rad (orientation recordings only).
    pub orientation_noise_rad: f64,
    /// True mountings (sensor in segment frame).
    pub proximal_mounting: UnitQuaternion<f64>,
    pub distal_mounting: UnitQuaternion<f64>,
    /// Axis wobble amplitude, rad, and its periods over the range.
    pub wobble_rad: f64,
    pub wobble_periods: f64,
    /// Peak of the proximal segment's random motion per world axis, rad.
    pub wander_rad: f64,
    /// A second rotation (axis in the proximal frame, amplitude rad) on top of the hinge.
    pub second_axis: Option<(Unit<Vector3<f64>>, f64)>,
    /// Orientation recordings only: the distal stream's heading drifts relative to the proximal
    /// one by this much over the moving time (linearly from the static start, about world z), as
    /// two 6-axis orientation filters do, rad.
    pub heading_drift_rad: f64,
}

impl SynthOptions {
    /// 1,000 samples at 100 Hz, 1 s static start, 60 deg range, 3 cycles, 1 deg noise, identity
    /// mountings, no wobble, 20 deg wander.
    pub fn new(seed: u64, axis: Unit<Vector3<f64>>) -> SynthOptions {
        SynthOptions {
            seed,
            samples: 1000,
            sample_rate_hz: 100.0,
            static_s: 1.0,
            axis,
            range_rad: 60f64.to_radians(),
            cycles: 3.0,
            orientation_noise_rad: 1f64.to_radians(),
            proximal_mounting: UnitQuaternion::identity(),
            distal_mounting: UnitQuaternion::identity(),
            wobble_rad: 0.0,
            wobble_periods: 1.0,
            wander_rad: 20f64.to_radians(),
            second_axis: None,
            heading_drift_rad: 0.0,
        }
    }
}

/// Sensor models of raw recordings.
#[derive(Debug, Clone, PartialEq)]
pub struct RawOptions {
    /// White gyroscope noise per axis, rad/s.
    pub gyro_noise_rad_s: f64,
    /// Constant gyroscope bias magnitude (random direction per sensor), rad/s.
    pub gyro_bias_rad_s: f64,
    /// White accelerometer noise per axis, m/s^2.
    pub accel_noise_m_s2: f64,
    /// Synthesise a magnetometer too.
    pub magnetometer: bool,
    /// White magnetometer noise per axis (field of unit length).
    pub mag_noise: f64,
    /// Hard-iron disturbance: a constant offset of this length (field of unit length) in a random
    /// direction of each sensor's frame, as nearby ferrous parts or electronics add.
    pub mag_hard_iron: f64,
    /// Madgwick gain written into the recording.
    pub madgwick_gain: f64,
}

impl Default for RawOptions {
    /// 0.01 rad/s gyro noise, 0.02 rad/s bias, 0.05 m/s^2 accelerometer noise, no magnetometer,
    /// gain 0.1.
    fn default() -> Self {
        RawOptions {
            gyro_noise_rad_s: 0.01,
            gyro_bias_rad_s: 0.02,
            accel_noise_m_s2: 0.05,
            magnetometer: false,
            mag_noise: 0.01,
            mag_hard_iron: 0.0,
            madgwick_gain: 0.1,
        }
    }
}

/// The true motion behind a synthetic recording.
#[derive(Debug, Clone)]
pub struct Motion {
    options: SynthOptions,
    base: UnitQuaternion<f64>,
    /// Per world axis, two (amplitude, frequency Hz, phase) terms.
    wander: [[(f64, f64, f64); 2]; 3],
    wobble_dir: Vector3<f64>,
    wobble_phase: f64,
}

/// A standard normal deviate (Box-Muller).
fn gauss(rng: &mut StdRng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn gauss3(rng: &mut StdRng, sigma: f64) -> Vector3<f64> {
    Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * sigma
}

/// A uniformly distributed random rotation (Shoemake 1992).
pub fn random_rotation(rng: &mut StdRng) -> UnitQuaternion<f64> {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let t = std::f64::consts::TAU;
    UnitQuaternion::new_normalize(Quaternion::new(
        b * (t * u3).cos(),
        a * (t * u2).sin(),
        a * (t * u2).cos(),
        b * (t * u3).sin(),
    ))
}

/// 0 before 0, 1 after 1, C2-smooth between.
fn smootherstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * x * (x * (6.0 * x - 15.0) + 10.0)
}

impl Motion {
    pub fn new(options: &SynthOptions) -> Motion {
        let mut rng = StdRng::seed_from_u64(options.seed);
        let base = random_rotation(&mut rng);
        let mut wander = [[(0.0, 0.0, 0.0); 2]; 3];
        for axis in &mut wander {
            for term in axis.iter_mut() {
                *term = (
                    0.5 * options.wander_rad,
                    rng.random_range(0.15..0.6),
                    rng.random_range(0.0..std::f64::consts::TAU),
                );
            }
        }
        let a = options.axis.into_inner();
        let e = if a.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let (u, v) = (a.cross(&e).normalize(), a.cross(&a.cross(&e).normalize()));
        let psi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let mut motion = Motion {
            options: options.clone(),
            base,
            wander,
            wobble_dir: u * psi.cos() + v * psi.sin(),
            wobble_phase: 0.0,
        };
        // The wobble's phase that makes its theta^2-weighted mean tilt over the recording zero:
        // sum w sin(alpha + p) = cos p S_s + sin p S_c = 0.
        if options.range_rad != 0.0 {
            let (mut ss, mut sc) = (0.0, 0.0);
            for i in 0..options.samples {
                let theta = motion.joint_angle(motion.time(i));
                let alpha = std::f64::consts::TAU * options.wobble_periods * theta / options.range_rad;
                ss += theta * theta * alpha.sin();
                sc += theta * theta * alpha.cos();
            }
            motion.wobble_phase = (-ss).atan2(sc);
        }
        motion
    }

    pub fn options(&self) -> &SynthOptions {
        &self.options
    }

    /// Timestamp of sample `i`, s.
    pub fn time(&self, i: usize) -> f64 {
        i as f64 / self.options.sample_rate_hz
    }

    fn moving_time(&self) -> f64 {
        (self.time(self.options.samples.max(2) - 1) - self.options.static_s).max(1e-9)
    }

    /// The true joint angle at `t`, rad.
    pub fn joint_angle(&self, t: f64) -> f64 {
        let tau = t - self.options.static_s;
        if tau <= 0.0 {
            return 0.0;
        }
        let o = &self.options;
        o.range_rad * 0.5 * (1.0 - (std::f64::consts::TAU * o.cycles * tau / self.moving_time()).cos())
    }

    /// The axis of the finite rotation at joint angle `theta` (proximal segment frame).
    pub fn axis_at(&self, theta: f64) -> Unit<Vector3<f64>> {
        let o = &self.options;
        if o.wobble_rad == 0.0 || o.range_rad == 0.0 {
            return o.axis;
        }
        let alpha = std::f64::consts::TAU * o.wobble_periods * theta / o.range_rad;
        let tilt = o.wobble_rad * (alpha + self.wobble_phase).sin();
        UnitQuaternion::from_scaled_axis(self.wobble_dir * tilt) * o.axis
    }

    /// The distal segment in the proximal segment's frame at `t`.
    pub fn relative(&self, t: f64) -> UnitQuaternion<f64> {
        let theta = self.joint_angle(t);
        let mut q = UnitQuaternion::from_scaled_axis(self.axis_at(theta).into_inner() * theta);
        if let Some((b, amp)) = self.options.second_axis {
            let tau = (t - self.options.static_s).max(0.0);
            let phase = std::f64::consts::TAU * self.options.cycles * 1.37 * tau / self.moving_time();
            q *= UnitQuaternion::from_scaled_axis(b.into_inner() * (amp * phase.sin()));
        }
        q
    }

    /// The proximal segment in the world at `t`.
    pub fn proximal_segment(&self, t: f64) -> UnitQuaternion<f64> {
        let tau = t - self.options.static_s;
        if tau <= 0.0 {
            return self.base;
        }
        let env = smootherstep(tau / 0.5);
        let mut w = Vector3::zeros();
        for (k, terms) in self.wander.iter().enumerate() {
            w[k] = terms
                .iter()
                .map(|&(a, f, p)| a * (std::f64::consts::TAU * f * tau + p).sin())
                .sum::<f64>()
                * env;
        }
        UnitQuaternion::from_scaled_axis(w) * self.base
    }

    /// Both sensors (sensor -> world) at `t`.
    pub fn sensors(&self, t: f64) -> (UnitQuaternion<f64>, UnitQuaternion<f64>) {
        let p = self.proximal_segment(t);
        let d = p * self.relative(t);
        (p * self.options.proximal_mounting, d * self.options.distal_mounting)
    }
}

/// An orientation recording of the motion, with noise; both mountings are filled in (set them
/// to `None` to leave them out).
pub fn orientation_recording(options: &SynthOptions) -> OrientationRecording {
    let motion = Motion::new(options);
    let mut rng = StdRng::seed_from_u64(options.seed ^ 0x6e6f_6973_655f_6f72);
    let sigma = options.orientation_noise_rad;
    let n = options.samples;
    let mut rec = OrientationRecording {
        timestamps_s: Vec::with_capacity(n),
        proximal: Vec::with_capacity(n),
        distal: Vec::with_capacity(n),
        proximal_mounting: Some(options.proximal_mounting),
        distal_mounting: Some(options.distal_mounting),
    };
    let drift_rate = options.heading_drift_rad / motion.moving_time();
    for i in 0..n {
        let t = motion.time(i);
        let (p, d) = motion.sensors(t);
        let drift = drift_rate * (t - options.static_s).max(0.0);
        let d = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), drift) * d;
        rec.timestamps_s.push(t);
        rec.proximal
            .push(p * UnitQuaternion::from_scaled_axis(gauss3(&mut rng, sigma)));
        rec.distal
            .push(d * UnitQuaternion::from_scaled_axis(gauss3(&mut rng, sigma)));
    }
    rec
}

/// The true joint angle of every sample, rad.
pub fn joint_angles(options: &SynthOptions) -> Vec<f64> {
    let motion = Motion::new(options);
    (0..options.samples)
        .map(|i| motion.joint_angle(motion.time(i)))
        .collect()
}

/// A raw recording (gyro, accelerometer, optionally magnetometer) of the same motion as
/// [`orientation_recording`] with the same options.
pub fn raw_recording(options: &SynthOptions, raw: &RawOptions) -> RawRecording {
    let motion = Motion::new(options);
    let mut rng = StdRng::seed_from_u64(options.seed ^ 0x7261_775f_696d_7573);
    let n = options.samples;
    let h = 1e-3;
    let bias_p = gauss3(&mut rng, 1.0).normalize() * raw.gyro_bias_rad_s;
    let bias_d = gauss3(&mut rng, 1.0).normalize() * raw.gyro_bias_rad_s;
    // The magnetometer's own stream: with and without it, gyroscopes and accelerometers read the
    // same noise.
    let mut mag_rng = StdRng::seed_from_u64(options.seed ^ 0x6861_7264_5f69_726f);
    let iron_p = gauss3(&mut mag_rng, 1.0).normalize() * raw.mag_hard_iron;
    let iron_d = gauss3(&mut mag_rng, 1.0).normalize() * raw.mag_hard_iron;
    let incl = 60f64.to_radians();
    let field = Vector3::new(incl.cos(), 0.0, -incl.sin());
    let up = Vector3::new(0.0, 0.0, GRAVITY_M_S2);
    let empty = |with_mag: bool| RawSamples {
        gyro_rad_s: Vec::with_capacity(n),
        accel_m_s2: Vec::with_capacity(n),
        mag: with_mag.then(|| Vec::with_capacity(n)),
    };
    let mut rec = RawRecording {
        timestamps_s: Vec::with_capacity(n),
        proximal: empty(raw.magnetometer),
        distal: empty(raw.magnetometer),
        proximal_mounting: Some(options.proximal_mounting),
        distal_mounting: Some(options.distal_mounting),
        sample_rate_hz: options.sample_rate_hz,
        madgwick_gain: raw.madgwick_gain,
    };
    for i in 0..n {
        let t = motion.time(i);
        let (p0, d0) = motion.sensors(t - 0.5 * h);
        let (p1, d1) = motion.sensors(t + 0.5 * h);
        // The orientation at t: the midpoint of the two (an O(h^2) = 1e-7 rad approximation).
        let mid = |a: UnitQuaternion<f64>, b: UnitQuaternion<f64>| a.nlerp(&b, 0.5);
        let (p, d) = (mid(p0, p1), mid(d0, d1));
        rec.timestamps_s.push(t);
        for (s, (a, b, now), bias, iron) in [
            (&mut rec.proximal, (p0, p1, p), bias_p, iron_p),
            (&mut rec.distal, (d0, d1, d), bias_d, iron_d),
        ] {
            let rate = (a.inverse() * b).scaled_axis() / h;
            s.gyro_rad_s.push(rate + bias + gauss3(&mut rng, raw.gyro_noise_rad_s));
            s.accel_m_s2
                .push(now.inverse() * up + gauss3(&mut rng, raw.accel_noise_m_s2));
            if let Some(m) = &mut s.mag {
                m.push(now.inverse() * field + iron + gauss3(&mut mag_rng, raw.mag_noise));
            }
        }
    }
    rec
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_recording_and_static_start_is_still() {
        let o = SynthOptions::new(7, Vector3::x_axis());
        let a = orientation_recording(&o);
        assert_eq!(a, orientation_recording(&o));
        let m = Motion::new(&o);
        let (p0, d0) = m.sensors(0.0);
        let (p1, d1) = m.sensors(o.static_s);
        assert!(p0.angle_to(&p1) < 1e-12 && d0.angle_to(&d1) < 1e-12);
        assert!((m.joint_angle(o.static_s + 0.5 * m.moving_time() / o.cycles) - o.range_rad).abs() < 1e-12);
    }

    #[test]
    fn raw_gyro_integrates_to_the_motion() {
        let mut o = SynthOptions::new(3, Vector3::x_axis());
        o.samples = 300;
        let raw = RawOptions {
            gyro_noise_rad_s: 0.0,
            gyro_bias_rad_s: 0.0,
            accel_noise_m_s2: 0.0,
            ..RawOptions::default()
        };
        let rec = raw_recording(&o, &raw);
        let m = Motion::new(&o);
        // Midpoint integration of the body rates reproduces the orientation.
        let (mut q, _) = m.sensors(0.0);
        let dt = 1.0 / o.sample_rate_hz;
        for i in 1..o.samples {
            let w = 0.5 * (rec.proximal.gyro_rad_s[i - 1] + rec.proximal.gyro_rad_s[i]);
            q *= UnitQuaternion::from_scaled_axis(w * dt);
        }
        let (truth, _) = m.sensors(m.time(o.samples - 1));
        assert!(q.angle_to(&truth) < 2e-3, "{}", q.angle_to(&truth));
        // The accelerometer reads gravity in the sensor frame (to the 1 ms midpoint's accuracy).
        for i in [50, 150, 250] {
            let (_, d) = m.sensors(m.time(i));
            assert!((d * rec.distal.accel_m_s2[i] - Vector3::new(0.0, 0.0, GRAVITY_M_S2)).norm() < 1e-5);
        }
    }
}

//! Joint screw axis from two segments' orientation streams (Zhu et al., seed 002, made robust as
//! DESIGN.md section 5 says). Pure: no I/O.
//!
//! Frames and conventions:
//! - Orientations are unit quaternions (w, x, y, z), sensor -> world.
//! - A mounting rotation `M` is the sensor's orientation in its segment's frame, so the segment's
//!   orientation is `R_segment = R_sensor * M^-1`. Identity when not given.
//! - The proximal segment frame at neutral: x = the joint's default flexion axis (positive rotation
//!   flexes), y = along the proximal segment, into the joint (`kinematics::segment_frame`),
//!   z = x cross y.
//! - The motion since the reference pose, in the proximal frame:
//!   `R_i = (R_prox,i^T R_dist,i)(R_prox,0^T R_dist,0)^T`, with the reference pose the mean over
//!   the static stretch at the start.
//! - The reported axis is in the proximal segment frame, with its sign chosen so that its dot
//!   product with `default_axis` is positive.
//!
//! Method (orientation path, [`identify_axis`]):
//! 1. Relative orientation of the distal segment in the proximal one per sample,
//!    `Q_i = M_p R_prox,i^-1 R_dist,i M_d^-1` (the distal mounting cancels out of `R_i`).
//! 2. Reference `Q_0` = the chordal mean (sign-aligned, normalised sum) of `Q_i` over the static
//!    stretch (`options.static_s` from the first timestamp). The stretch must hold at least
//!    [`MIN_STATIC_SAMPLES`] samples, scatter at most [`STATIC_MAX_RMS_RAD`] rms and not drift:
//!    the mean of each quarter of it may lie at most `max(STATIC_MAX_DRIFT_RAD, 3 s / sqrt(m))` from
//!    the overall mean (`s` the rms scatter, `m` the samples per quarter: a 1e-7 false alarm rate
//!    on white noise).
//! 3. `R_i = Q_i Q_0^-1` for every later sample and its rotation vector `r_i = theta_i a_i` by the
//!    quaternion log map (`2 atan2(|v|, w)`, full precision near 0 and near pi, unlike
//!    `acos((tr R - 1) / 2)` of the paper's eq. (8)). Samples with `theta_i < min_angle_rad` are
//!    dropped (their axis is noise).
//! 4. Mean axis = the dominant eigenvector of `S = sum theta_i^2 a_i a_i^T = sum r_i r_i^T` (the
//!    principal direction of the angle-weighted axis vectors; weight `theta^2` because an axis'
//!    noise falls as 1/theta). Opposite signs do not cancel; the sign is then set by
//!    `default_axis`. One pass, O(n).
//! 5. Joint angle per sample = the twist of `R_i` about the mean axis, `2 atan2(v . a, w)`.
//! 6. Checks, in this order: at least [`MIN_USED_SAMPLES`] samples kept; the joint-angle range
//!    beyond noise (1st to 99th percentile minus `4.65 sigma`, sigma = the twist scatter in the
//!    static stretch) at least [`MIN_RANGE_RAD`] ([`CalibrationError::TooLittleMotion`]); the
//!    off-axis ratio `rho = sqrt((l2 - l3) / (l1 - l3))` of the eigenvalues of `S` (rms rotation
//!    about a second axis relative to the main one, isotropic noise `l3` removed) at most
//!    [`MAX_OFF_AXIS_RATIO`] ([`CalibrationError::NotAHinge`]).
//! 7. Spread and uncertainty ([`crate::calibration::quality`]): the axis' migration over
//!    non-overlapping 10 deg windows of joint angle, each window's angle to the mean axis minus
//!    its own 95 % noise bound (floored at 0); and a 95 % bound on the mean axis' error from the
//!    residual noise (batch variance, so correlated noise counts) and the reference pose.
//! 8. Range: the 1st and 99th percentiles of the trajectory after a short centred moving mean
//!    ([`RANGE_SMOOTH_TARGET_RAD`], [`RANGE_SMOOTH_MAX_S`]), so noise does not widen it.
//! 9. Verdict from the 95 % bound ([`Quality`]); plausibility concerns
//!    ([`crate::calibration::plausibility`]).
//!
//! Orientation recordings are taken to share their world frame; a linear drift of their relative
//! heading is searched and removed first ([`shared_frame_drift`]).
//!
//! Raw path ([`identify_axis_raw`]): gyro bias = the mean rate over the static stretch (which must
//! be still for the gyroscopes too); each sensor through the Madgwick filter (the `ahrs` crate's,
//! its 6-axis step written out so that both filters run in one loop; the recording's gain and
//! rate, started from the static stretch's mean accelerometer (and magnetometer) direction). Without magnetometers the filters' headings are unrelated and drift,
//! so the relative heading and its drift are found as the ones that make the motion most
//! hinge-like (smallest off-axis energy `tr S - l1`, see
//! [`relative_heading`]). When the proximal segment hardly tilted that is unobservable: with
//! magnetometers on both sensors the filters then run with them and share north; without, it is
//! [`CalibrationError::HeadingUnobservable`]. (Magnetometers are not used otherwise: the heading
//! search is as accurate, and indoor fields are disturbed.) Then the orientation path. Gyroscope
//! readings beyond [`MAX_SUSTAINED_RATE_RAD_S`] for [`SUSTAINED_RATE_S`] are refused first
//! ([`CalibrationError::UnitsImplausible`]: deg/s). Independently, the hinge constraint
//! `|w1 x j1| = |w2 x j2|` is fitted to the raw rates (Seel et al. 2012,
//! [`crate::calibration::gyro_hinge`]), started from the orientation path's axis (more starts
//! only when it lands farther than [`GYRO_RESTART_RAD`] from it; the best cost kept); when the
//! two disagree beyond their combined 95 % bound that is the concern
//! [`ConcernKind::EstimatorsDisagree`] and the uncertainty is raised to their angle; its proximal axis is only used when the proximal rates
//! exceed [`GYRO_MIN_EXCITATION`] times the noise and its standard error is at most
//! [`MAX_GYRO_PROXIMAL_STD_RAD`], otherwise the distal axis is mapped through the filters'
//! relative orientation ([`GyroEstimate::proximal_via_orientation`]).

use ahrs::{Ahrs, Madgwick};
use nalgebra::{Matrix3, Quaternion, SymmetricEigen, Unit, UnitQuaternion, Vector3, Vector4};

use crate::calibration::gyro_hinge::{HingeGyroFit, fit_hinge_gyro_debiased};
use crate::calibration::{plausibility, quality};
use crate::domain::quaternion::{self, QuaternionError, UnitQuat};
use crate::kinematics::so3::log_quaternion;

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Quaternions and axes whose norm is within this of 1 are normalised; others are rejected
/// (the quaternion rule's own, [`UnitQuat`]).
pub const UNIT_NORM_TOLERANCE: f64 = quaternion::UNIT_NORM_TOLERANCE;
/// Fewest samples a recording may have.
pub const MIN_SAMPLES: usize = 20;
/// Shortest static stretch at the start (s).
pub const MIN_STATIC_S: f64 = 0.5;
/// Fewest samples in the static stretch.
pub const MIN_STATIC_SAMPLES: usize = 5;
/// Fewest samples above `min_angle_rad` that define an axis.
pub const MIN_USED_SAMPLES: usize = 10;
/// Smallest joint-angle range (beyond noise) that defines an axis.
pub const MIN_RANGE_RAD: f64 = 10.0 * DEG;
/// Largest off-axis ratio `rho` (rms rotation about a second axis / about the main one) of a hinge.
pub const MAX_OFF_AXIS_RATIO: f64 = 0.35;
/// Largest rms orientation scatter of the joint during the static stretch.
pub const STATIC_MAX_RMS_RAD: f64 = 12.0 * DEG;
/// Drift of a quarter of the static stretch from its mean that always counts as still.
pub const STATIC_MAX_DRIFT_RAD: f64 = 2.0 * DEG;
/// Largest rms deviation of a gyroscope from its mean during the static stretch (rad/s).
pub const STATIC_MAX_GYRO_RMS_RAD_S: f64 = 0.15;
/// Largest mean gyroscope rate (bias) during the static stretch (rad/s).
pub const STATIC_MAX_GYRO_BIAS_RAD_S: f64 = 0.2;
/// Largest standard error of the relative heading found without magnetometers.
pub const MAX_HEADING_STD_RAD: f64 = 3.0 * DEG;
/// Largest standard error of the gyroscope fit's proximal axis before it is taken from the
/// relative orientation instead (see [`GyroEstimate::proximal_via_orientation`]).
pub const MAX_GYRO_PROXIMAL_STD_RAD: f64 = 5.0 * DEG;
/// Smallest mean square proximal rate after the static stretch, in units of the gyroscope's
/// noise variance (from the static stretch), for the rates to determine the proximal axis
/// (25: an rms rate of 5 x the noise). Below it the gyroscope fit only sees noise there.
pub const GYRO_MIN_EXCITATION: f64 = 25.0;
/// Angular rate beyond which a gyroscope's reading is implausible in rad/s (about 1,150 deg/s)
/// when it is sustained for [`SUSTAINED_RATE_S`]: a hand turning that fast for that long would
/// turn by 5 rad (286 deg). A gyroscope sent in deg/s exceeds it whenever the hand moves.
pub const MAX_SUSTAINED_RATE_RAD_S: f64 = 20.0;
/// How long a rate beyond [`MAX_SUSTAINED_RATE_RAD_S`] must last to be refused, s.
pub const SUSTAINED_RATE_S: f64 = 0.25;
/// The gyroscope fit starts again from other points when its first solution (started from the
/// orientation path's axis) lies farther than this from that axis.
pub const GYRO_RESTART_RAD: f64 = 3.0 * DEG;

/// Smallest angle between the gyroscope-only and the orientation-path axes that is reported as
/// their disagreement (when it also exceeds their combined 95 % bound); smaller ones only raise
/// the uncertainty.
pub const DISAGREE_MIN_RAD: f64 = 3.0 * DEG;

/// Proto field of the timestamps of orientation samples (messages name proto fields).
pub const T_S_ORIENTATIONS: &str = "chunks[].orientations[].t_s";
/// Proto field of the timestamps of raw samples.
pub const T_S_RAW: &str = "chunks[].raw[].t_s";

/// An orientation recording of one joint: both segments' sensors, sample by sample.
#[derive(Debug, Clone, PartialEq)]
pub struct OrientationRecording {
    /// Seconds, strictly increasing.
    pub timestamps_s: Vec<f64>,
    /// Proximal sensor, sensor -> world.
    pub proximal: Vec<UnitQuaternion<f64>>,
    /// Distal sensor, sensor -> world.
    pub distal: Vec<UnitQuaternion<f64>>,
    /// Proximal sensor in its segment frame (identity when `None`).
    pub proximal_mounting: Option<UnitQuaternion<f64>>,
    /// Distal sensor in its segment frame (cancels out of `R_i`; accepted for completeness).
    pub distal_mounting: Option<UnitQuaternion<f64>>,
}

/// Raw inertial samples of one sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct RawSamples {
    /// rad/s, sensor frame.
    pub gyro_rad_s: Vec<Vector3<f64>>,
    /// m/s^2, sensor frame.
    pub accel_m_s2: Vec<Vector3<f64>>,
    /// Any unit (only its direction is used), sensor frame; optional.
    pub mag: Option<Vec<Vector3<f64>>>,
}

/// A raw recording of one joint: both sensors at one shared sample clock.
#[derive(Debug, Clone, PartialEq)]
pub struct RawRecording {
    /// Seconds, strictly increasing.
    pub timestamps_s: Vec<f64>,
    pub proximal: RawSamples,
    pub distal: RawSamples,
    pub proximal_mounting: Option<UnitQuaternion<f64>>,
    pub distal_mounting: Option<UnitQuaternion<f64>>,
    /// Madgwick filter settings.
    pub sample_rate_hz: f64,
    pub madgwick_gain: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdentifyOptions {
    /// Length of the static stretch at the start that defines the reference pose (>= 0.5 s).
    pub static_s: f64,
    /// Samples whose rotation angle is below this are dropped (too small to define an axis).
    pub min_angle_rad: f64,
    /// The joint's default axis in the proximal frame (sign reference), normally +x.
    pub default_axis: Unit<Vector3<f64>>,
    /// The reference pose's joint angle, rad, when the caller knows it (the identified angles
    /// are relative to the reference pose; the range check then adds it). `None`: neutral.
    pub reference_angle_rad: Option<f64>,
    /// The joint's anatomical limits (rad); with them the identified range is checked
    /// ([`crate::calibration::plausibility`]).
    pub anatomical_limits_rad: Option<(f64, f64)>,
}

impl Default for IdentifyOptions {
    /// 1 s static start, 5 deg minimum angle, +x default axis.
    fn default() -> Self {
        IdentifyOptions {
            static_s: 1.0,
            min_angle_rad: 5.0 * DEG,
            default_axis: Vector3::x_axis(),
            reference_angle_rad: None,
            anatomical_limits_rad: None,
        }
    }
}

pub use crate::calibration::plausibility::{Concern, ConcernKind};
pub use crate::calibration::quality::Quality;

/// The second, independent estimate from raw angular rates (hinge constraint, Seel et al. 2012).
#[derive(Debug, Clone, PartialEq)]
pub struct GyroEstimate {
    /// In the proximal segment frame, sign as the main estimate's.
    pub axis: Unit<Vector3<f64>>,
    /// RMS of the hinge-constraint residual, rad/s.
    pub residual_rms_rad_s: f64,
    /// Angle between this axis and the orientation-based one, rad.
    pub agreement_rad: f64,
    /// The proximal segment hardly turned, so the rates fix only the distal sensor's axis; the
    /// proximal one is then that axis mapped through the filters' relative orientation, and the
    /// estimate is not independent of the main one for its proximal part.
    pub proximal_via_orientation: bool,
    /// Per-component standard error of `axis` from the fit's residuals, rad.
    pub sigma_rad: f64,
    /// Starting points the fit needed: 1 when the start from the orientation path's axis
    /// converged near it, more when it did not and others were tried (the best cost kept).
    pub starts: usize,
}

/// The identified axis and what backs it.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisEstimate {
    /// Unit, proximal segment frame.
    pub axis: Unit<Vector3<f64>>,
    /// The axis' migration over the range: the largest noise-corrected angle between a window's
    /// axis and the mean, rad. Windows are 10 deg of joint angle, non-overlapping; a window's
    /// axis is the direction of its samples' sign-aligned rotation vectors summed; its angle to
    /// the mean is reduced by its own 95 % noise bound and floored at 0
    /// ([`crate::calibration::quality`]).
    pub spread_max_rad: f64,
    /// RMS of the windows' noise-corrected angles, weighted by their `sum theta^2`, rad.
    pub spread_rms_rad: f64,
    /// The largest of the windows' 95 % noise bounds, rad: migration below it is not resolved.
    pub spread_noise_95_rad: f64,
    /// 95 % bound on the mean axis' error, rad, predicted from the data (residual noise,
    /// reference pose, for raw recordings the relative heading and the estimators' disagreement).
    /// The verdict is derived from it ([`Quality`]).
    pub axis_uncertainty_95_rad: f64,
    /// Joint angle range about the mean axis, relative to the reference pose, rad: the 1st and
    /// 99th percentiles of the trajectory smoothed by a centred moving mean (long enough to bring
    /// the static stretch's twist noise down to [`RANGE_SMOOTH_TARGET_RAD`], at most
    /// [`RANGE_SMOOTH_MAX_S`]).
    pub angle_min_rad: f64,
    pub angle_max_rad: f64,
    pub samples_used: usize,
    pub samples_dropped: usize,
    /// (timestamp s, joint angle rad about the mean axis) per sample after the static stretch.
    pub trajectory: Vec<(f64, f64)>,
    pub quality: Quality,
    /// Present when identified from a raw recording.
    pub gyro: Option<GyroEstimate>,
    /// Doubts about the result (disagreeing estimators, an implausible axis or range).
    pub concerns: Vec<Concern>,
}

/// Why a recording gives no axis. The service answers `UnitsImplausible` as INVALID_ARGUMENT
/// (values in the wrong unit) and every other variant as FAILED_PRECONDITION: the recording was
/// accepted when it was stored, so an `Input` problem found now (RECORDING_UNFIT) is one of the
/// stored data, not of the request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("{field}: {reason}")]
    Input { field: &'static str, reason: String },
    #[error("too little motion: the joint moved {range_deg:.1} deg, at least {min_deg:.1} deg is needed")]
    TooLittleMotion { range_deg: f64, min_deg: f64 },
    #[error("the static stretch at the start is too short or moving: {reason}")]
    NoStaticStart { reason: String },
    #[error("not a hinge: {reason}")]
    NotAHinge { reason: String },
    /// Raw recordings without magnetometers: the two sensors' relative heading could not be found.
    #[error("the two sensors' relative heading cannot be found: {reason}")]
    HeadingUnobservable { reason: String },
    /// Malformed data whose values are implausible in the field's unit (a gyroscope in deg/s).
    #[error("{field}: {reason}")]
    UnitsImplausible { field: &'static str, reason: String },
}

fn input(field: &'static str, reason: impl Into<String>) -> CalibrationError {
    CalibrationError::Input {
        field,
        reason: reason.into(),
    }
}

/// A unit quaternion from wire components (w, x, y, z) by the rule of [`UnitQuat`]: normalised
/// when its norm is within [`UNIT_NORM_TOLERANCE`] of 1, refused when further off or not finite.
pub fn unit_quaternion(
    field: &'static str,
    w: f64,
    x: f64,
    y: f64,
    z: f64,
) -> Result<UnitQuaternion<f64>, CalibrationError> {
    UnitQuat::new(w, x, y, z).map(UnitQuat::get).map_err(|e| match e {
        QuaternionError::NotFinite { .. } => input(field, format!("quaternion ({w}, {x}, {y}, {z}) is not finite")),
        QuaternionError::NotUnit { norm } => input(
            field,
            format!("quaternion ({w}, {x}, {y}, {z}) has norm {norm:.6}, not within {UNIT_NORM_TOLERANCE} of 1"),
        ),
    })
}

/// A unit axis from wire components: normalised when its norm is within [`UNIT_NORM_TOLERANCE`]
/// of 1, refused when further off or not finite.
pub fn unit_axis(field: &'static str, x: f64, y: f64, z: f64) -> Result<Unit<Vector3<f64>>, CalibrationError> {
    if !(x.is_finite() && y.is_finite() && z.is_finite()) {
        return Err(input(field, format!("axis ({x}, {y}, {z}) is not finite")));
    }
    let v = Vector3::new(x, y, z);
    let n = v.norm();
    if (n - 1.0).abs() > UNIT_NORM_TOLERANCE {
        return Err(input(
            field,
            format!("axis ({x}, {y}, {z}) has norm {n:.6}, not within {UNIT_NORM_TOLERANCE} of 1"),
        ));
    }
    Ok(Unit::new_normalize(v))
}

// ---------------------------------------------------------------------------------------------
// Validation

fn check_options(options: &IdentifyOptions) -> Result<(), CalibrationError> {
    let s = options.static_s;
    if !(s.is_finite() && s >= MIN_STATIC_S) {
        return Err(input(
            "options.static_s",
            format!("{s} s; the static stretch must be at least {MIN_STATIC_S} s"),
        ));
    }
    let a = options.min_angle_rad;
    if !(a.is_finite() && (0.0..std::f64::consts::FRAC_PI_2).contains(&a)) {
        return Err(input("options.min_angle_rad", format!("{a} rad; must be in [0, pi/2)")));
    }
    let d = options.default_axis.into_inner();
    if !(d.iter().all(|c| c.is_finite()) && (d.norm() - 1.0).abs() <= UNIT_NORM_TOLERANCE) {
        return Err(input(
            "default_axis",
            format!("({}, {}, {}) is not a unit vector", d.x, d.y, d.z),
        ));
    }
    if let Some(r) = options.reference_angle_rad
        && !(r.is_finite() && r.abs() <= std::f64::consts::PI)
    {
        return Err(input(
            "options.reference_angle_rad",
            format!("{r} rad; must be within [-pi, pi]"),
        ));
    }
    Ok(())
}

fn check_timestamps(ts: &[f64], field: &'static str) -> Result<(), CalibrationError> {
    if ts.len() < MIN_SAMPLES {
        return Err(input(
            field,
            format!("{} samples; at least {MIN_SAMPLES} are needed", ts.len()),
        ));
    }
    for (i, &t) in ts.iter().enumerate() {
        if !t.is_finite() {
            return Err(input(field, format!("sample {i}: {t} is not finite")));
        }
        if i > 0 && t <= ts[i - 1] {
            return Err(input(
                field,
                format!(
                    "sample {i}: {t} s does not follow {} s (timestamps must be strictly increasing)",
                    ts[i - 1]
                ),
            ));
        }
    }
    Ok(())
}

fn check_quaternions(field: &'static str, qs: &[UnitQuaternion<f64>], n: usize) -> Result<(), CalibrationError> {
    if qs.len() != n {
        return Err(input(field, format!("{} orientations for {n} timestamps", qs.len())));
    }
    for (i, q) in qs.iter().enumerate() {
        match UnitQuat::check(q) {
            Ok(_) => {}
            Err(QuaternionError::NotFinite { .. }) => return Err(input(field, format!("sample {i} is not finite"))),
            Err(QuaternionError::NotUnit { norm }) => {
                return Err(input(
                    field,
                    format!("sample {i} has norm {norm:.6}, not within {UNIT_NORM_TOLERANCE} of 1"),
                ));
            }
        }
    }
    Ok(())
}

fn check_mounting(
    field: &'static str,
    m: &Option<UnitQuaternion<f64>>,
) -> Result<UnitQuaternion<f64>, CalibrationError> {
    match m {
        None => Ok(UnitQuaternion::identity()),
        Some(q) => UnitQuat::check(q)
            .map(UnitQuat::get)
            .map_err(|_| input(field, "not a finite unit quaternion")),
    }
}

fn check_vectors(field: &'static str, vs: &[Vector3<f64>], n: usize, nonzero: bool) -> Result<(), CalibrationError> {
    if vs.len() != n {
        return Err(input(field, format!("{} samples for {n} timestamps", vs.len())));
    }
    for (i, v) in vs.iter().enumerate() {
        if !v.iter().all(|c| c.is_finite()) {
            return Err(input(field, format!("sample {i} is not finite")));
        }
        if nonzero && v.norm_squared() == 0.0 {
            return Err(input(field, format!("sample {i} is zero (no direction)")));
        }
    }
    Ok(())
}

fn check_raw(fields: [&'static str; 3], s: &RawSamples, n: usize) -> Result<(), CalibrationError> {
    check_vectors(fields[0], &s.gyro_rad_s, n, false)?;
    check_vectors(fields[1], &s.accel_m_s2, n, true)?;
    if let Some(m) = &s.mag {
        check_vectors(fields[2], m, n, true)?;
    }
    Ok(())
}

/// The end (exclusive) of the static stretch: samples within `static_s` of the first timestamp.
fn static_end(ts: &[f64], static_s: f64) -> Result<usize, CalibrationError> {
    let t0 = ts[0];
    let duration = ts[ts.len() - 1] - t0;
    if duration < static_s {
        return Err(CalibrationError::NoStaticStart {
            reason: format!("the recording lasts {duration:.2} s, less than the {static_s:.2} s static stretch"),
        });
    }
    let limit = static_s * (1.0 + 1e-9) + 1e-12;
    let end = ts.partition_point(|&t| t - t0 <= limit);
    if end < MIN_STATIC_SAMPLES {
        return Err(CalibrationError::NoStaticStart {
            reason: format!(
                "only {end} samples in the first {static_s:.2} s; at least {MIN_STATIC_SAMPLES} are needed"
            ),
        });
    }
    Ok(end)
}

// ---------------------------------------------------------------------------------------------
// Orientation path

/// The mean identification and what the verdict and the checks need beyond [`AxisEstimate`].
struct Core {
    estimate: AxisEstimate,
    /// Per-component standard error of the mean axis (samples' noise and reference pose), rad.
    axis_sigma_rad: f64,
    /// Standard error of a range end, rad.
    end_sigma_rad: f64,
}

/// The mean axis of the distal segment's motion relative to the proximal one.
///
/// The two streams are taken to share their world frame; a slow drift of their relative heading
/// (6-axis orientation filters) is found and removed first ([`shared_frame_drift`]).
pub fn identify_axis(
    recording: &OrientationRecording,
    options: &IdentifyOptions,
) -> Result<AxisEstimate, CalibrationError> {
    check_options(options)?;
    let ts = &recording.timestamps_s;
    check_timestamps(ts, T_S_ORIENTATIONS)?;
    let n = ts.len();
    check_quaternions("chunks[].orientations[].proximal", &recording.proximal, n)?;
    check_quaternions("chunks[].orientations[].distal", &recording.distal, n)?;
    let mp = check_mounting("header.proximal_mounting", &recording.proximal_mounting)?;
    let md = check_mounting("header.distal_mounting", &recording.distal_mounting)?;
    let end = static_end(ts, options.static_s)?;
    let md_inv = md.inverse();
    let drift = shared_frame_drift(ts, &recording.proximal, &recording.distal, &mp, &md, end);
    let rel: Vec<UnitQuaternion<f64>> = match &drift {
        Some(h) => recording
            .proximal
            .iter()
            .zip(&recording.distal)
            .zip(h.rotations(ts))
            .map(|((p, d), z)| mp * p.inverse() * z * d * md_inv)
            .collect(),
        None => recording
            .proximal
            .iter()
            .zip(&recording.distal)
            .map(|(p, d)| mp * p.inverse() * d * md_inv)
            .collect(),
    };
    let core = identify_relative(ts, &rel, end, options)?;
    Ok(finish(core, options, 0.0, None))
}

/// The verdict and the plausibility checks of a core identification. `extra_sigma_rad`: a
/// further per-component standard error of the axis (the raw path's relative heading);
/// `disagreement`: the raw path's gyroscope estimate (angle to the axis, its own per-component
/// standard error), when independent.
fn finish(
    core: Core,
    options: &IdentifyOptions,
    extra_sigma_rad: f64,
    disagreement: Option<(f64, f64)>,
) -> AxisEstimate {
    let mut estimate = core.estimate;
    let sigma = core.axis_sigma_rad.hypot(extra_sigma_rad);
    let mut uncertainty = quality::K95 * sigma;
    let mut concerns = Vec::new();
    if let Some((angle, gyro_sigma)) = disagreement {
        let bound = quality::K95 * sigma.hypot(gyro_sigma);
        // Beyond the combined bound the truth is uncertain by at least the angle between them.
        if angle > bound {
            uncertainty = uncertainty.max(angle);
        }
        if angle > bound.max(DISAGREE_MIN_RAD) {
            concerns.push(Concern {
                kind: ConcernKind::EstimatorsDisagree,
                message: format!(
                    "the gyroscope-only estimate lies {:.1} deg from the axis, beyond their combined 95 % bound of {:.1} deg; the axis' uncertainty is raised to that angle",
                    angle / DEG,
                    bound / DEG
                ),
            });
        }
    }
    let from_default = estimate
        .axis
        .cross(&options.default_axis)
        .norm()
        .atan2(estimate.axis.dot(&options.default_axis));
    concerns.extend(plausibility::axis_concern(from_default));
    if let Some(limits) = options.anatomical_limits_rad {
        concerns.extend(plausibility::range_concern(&plausibility::RangeCheck {
            min_rad: estimate.angle_min_rad,
            max_rad: estimate.angle_max_rad,
            reference_rad: options.reference_angle_rad,
            limits_rad: limits,
            end_sigma_rad: core.end_sigma_rad,
        }));
    }
    estimate.axis_uncertainty_95_rad = uncertainty;
    estimate.quality = quality::verdict(uncertainty);
    estimate.concerns = concerns;
    estimate
}

/// Chordal mean of nearby unit quaternions: sign-aligned sum, normalised.
fn mean_quaternion(qs: &[UnitQuaternion<f64>]) -> UnitQuaternion<f64> {
    let first = qs[0].coords;
    let mut sum = Vector4::zeros();
    for q in qs {
        let c = q.coords;
        if c.dot(&first) < 0.0 {
            sum -= c;
        } else {
            sum += c;
        }
    }
    UnitQuaternion::new_normalize(Quaternion::from(sum))
}

/// Rejects a static stretch that scatters too much or drifts; returns its rms scatter (rad).
fn check_static(
    qs: &[UnitQuaternion<f64>],
    mean: &UnitQuaternion<f64>,
    static_s: f64,
) -> Result<f64, CalibrationError> {
    let inv = mean.inverse();
    let m = qs.len();
    let blocks = if m >= 8 { 4 } else { 2 };
    let mut block_sum = [Vector3::zeros(); 4];
    let mut block_n = [0usize; 4];
    let mut ss = 0.0;
    for (k, q) in qs.iter().enumerate() {
        let d = log_quaternion(&(inv * q));
        ss += d.norm_squared();
        let b = k * blocks / m;
        block_sum[b] += d;
        block_n[b] += 1;
    }
    let rms = (ss / m as f64).sqrt();
    if rms > STATIC_MAX_RMS_RAD {
        return Err(CalibrationError::NoStaticStart {
            reason: format!(
                "the joint's orientation scatters {:.1} deg rms over the first {static_s:.2} s (at most {:.1} deg)",
                rms / DEG,
                STATIC_MAX_RMS_RAD / DEG
            ),
        });
    }
    let per_block = (m / blocks).max(1) as f64;
    let limit = STATIC_MAX_DRIFT_RAD.max(3.0 * rms / per_block.sqrt());
    let drift = (0..blocks)
        .map(|b| (block_sum[b] / block_n[b].max(1) as f64).norm())
        .fold(0.0, f64::max);
    if drift > limit {
        return Err(CalibrationError::NoStaticStart {
            reason: format!(
                "the joint moved during the first {static_s:.2} s: its mean orientation shifts by {:.1} deg (at most {:.1} deg); keep the joint still at the start",
                drift / DEG,
                limit / DEG
            ),
        });
    }
    Ok(rms)
}

/// Twist angle about `axis` of the rotation with rotation vector `r`.
#[inline]
fn twist(r: &Vector3<f64>, axis: &Vector3<f64>) -> f64 {
    let th = r.norm();
    if th == 0.0 {
        return 0.0;
    }
    let (s, c) = (0.5 * th).sin_cos();
    2.0 * (s * r.dot(axis) / th).atan2(c)
}

/// Rotation vector of `q` as [`log_quaternion`], with what [`twist_from_parts`] needs: the
/// sign-aligned `w` and `|v| / angle` (0 for no rotation).
#[inline]
fn log_parts(q: &UnitQuaternion<f64>) -> (Vector3<f64>, f64, f64) {
    let (w, v) = (q.w, q.imag());
    let (w, v) = if w < 0.0 { (-w, -v) } else { (w, v) };
    let s = v.norm();
    if s < 1e-300 {
        return (Vector3::zeros(), w, 0.0);
    }
    let angle = 2.0 * s.atan2(w);
    (v * (angle / s), w, s / angle)
}

/// [`twist`] of `r` from its quaternion's parts (see [`log_parts`]): `2 atan2(v . axis, w)`, with
/// `v = r |v| / angle`; no norm and no sine needed.
#[inline]
fn twist_from_parts(r: &Vector3<f64>, w: f64, v_per_angle: f64, axis: &Vector3<f64>) -> f64 {
    2.0 * (r.dot(axis) * v_per_angle).atan2(w)
}

/// The `p`-quantile (nearest rank) of `v`, reordering it.
fn quantile(v: &mut [f64], p: f64) -> f64 {
    let k = ((v.len() - 1) as f64 * p).round() as usize;
    *v.select_nth_unstable_by(k, f64::total_cmp).1
}

/// The 1st and 99th percentiles (nearest rank) of `v`, reordering it: one selection, then the
/// second within the part above the first.
fn percentiles_1_99(v: &mut [f64]) -> (f64, f64) {
    let rank = |p: f64| ((v.len() - 1) as f64 * p).round() as usize;
    let (k_lo, k_hi) = (rank(0.01), rank(0.99));
    let (_, &mut lo, above) = v.select_nth_unstable_by(k_lo, f64::total_cmp);
    if k_hi <= k_lo {
        return (lo, lo);
    }
    let hi = *above.select_nth_unstable_by(k_hi - k_lo - 1, f64::total_cmp).1;
    (lo, hi)
}

/// The joint's motion beyond noise for the too-little-motion check: the 1st to 99th percentile
/// of the angles minus the noise allowance `4.65 sigma`.
fn motion_range(angles: &mut [f64], sigma: f64) -> f64 {
    let (lo, hi) = percentiles_1_99(angles);
    (hi - lo - 4.65 * sigma).max(0.0)
}

/// Twist noise the range's smoothing aims at (per smoothed sample).
pub const RANGE_SMOOTH_TARGET_RAD: f64 = 0.25 * DEG;
/// Longest smoothing window of the range, s (a 1 Hz flexion keeps 90 % of its amplitude).
pub const RANGE_SMOOTH_MAX_S: f64 = 0.25;

/// Robust ends of the joint-angle range: the 1st and 99th percentiles of the trajectory after a
/// centred moving mean over `w` samples, `w` the fewest that bring the per-sample twist noise
/// `sigma` down to [`RANGE_SMOOTH_TARGET_RAD`], at most [`RANGE_SMOOTH_MAX_S`] of samples. The
/// percentiles of the raw samples would add the noise's tails to the range. Returns the ends
/// and the smoothed noise `sigma / sqrt(w)`.
fn robust_ends(angles: &[f64], sigma: f64, rate_hz: f64) -> (f64, f64, f64) {
    let max_w = ((RANGE_SMOOTH_MAX_S * rate_hz).round() as usize).max(1);
    let w = ((sigma / RANGE_SMOOTH_TARGET_RAD).powi(2).ceil() as usize).clamp(1, max_w);
    let half = w / 2;
    let n = angles.len();
    let mut prefix = Vec::with_capacity(n + 1);
    prefix.push(0.0);
    for a in angles {
        prefix.push(prefix[prefix.len() - 1] + a);
    }
    let mut smoothed: Vec<f64> = (0..n)
        .map(|i| {
            let lo = i.saturating_sub(half);
            let hi = (i + half + 1).min(n);
            (prefix[hi] - prefix[lo]) / (hi - lo) as f64
        })
        .collect();
    let (lo, hi) = percentiles_1_99(&mut smoothed);
    (lo, hi, sigma / (w as f64).sqrt())
}

fn identify_relative(
    ts: &[f64],
    rel: &[UnitQuaternion<f64>],
    end: usize,
    options: &IdentifyOptions,
) -> Result<Core, CalibrationError> {
    let reference = mean_quaternion(&rel[..end]);
    let static_rms = check_static(&rel[..end], &reference, options.static_s)?;
    let ref_inv = reference.inverse();

    // Pass 1: rotation vectors and the weighted scatter.
    let moving = &rel[end..];
    let mut rotvecs: Vec<Vector3<f64>> = Vec::with_capacity(moving.len());
    // Per sample: the quaternion's sign-aligned w and |v| / angle, for the joint angle.
    let mut parts: Vec<(f64, f64)> = Vec::with_capacity(moving.len());
    let mut used_mask: Vec<bool> = Vec::with_capacity(moving.len());
    let mut s = Matrix3::zeros();
    let mut used = 0usize;
    for q in moving {
        let (r, w, k) = log_parts(&(q * ref_inv));
        let th = r.norm();
        let keep = th >= options.min_angle_rad && th > 0.0;
        if keep {
            s += r * r.transpose();
            used += 1;
        }
        rotvecs.push(r);
        parts.push((w, k));
        used_mask.push(keep);
    }
    let dropped = moving.len() - used;
    if used < MIN_USED_SAMPLES {
        // Largest angle beyond noise: the 99th percentile less that of the static scatter's
        // (3.37 sigma per component for a 3-D normal, = 1.95 x its rms).
        let mut th: Vec<f64> = rotvecs.iter().map(|r| r.norm()).collect();
        let range = if th.is_empty() {
            0.0
        } else {
            (quantile(&mut th, 0.99) - 1.95 * static_rms).max(0.0)
        };
        return Err(CalibrationError::TooLittleMotion {
            range_deg: range / DEG,
            min_deg: (MIN_RANGE_RAD.max(options.min_angle_rad)) / DEG,
        });
    }

    let eig = SymmetricEigen::new(s);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (l1, l2, l3) = (
        eig.eigenvalues[order[0]],
        eig.eigenvalues[order[1]],
        eig.eigenvalues[order[2]].max(0.0),
    );
    let mut axis = eig.eigenvectors.column(order[0]).into_owned().normalize();
    if axis.dot(&options.default_axis) < 0.0 {
        axis = -axis;
    }

    // Joint angles, and the twist noise of the static stretch.
    let angles: Vec<f64> = rotvecs
        .iter()
        .zip(&parts)
        .map(|(r, &(w, k))| twist_from_parts(r, w, k, &axis))
        .collect();
    let trajectory: Vec<(f64, f64)> = ts[end..].iter().copied().zip(angles.iter().copied()).collect();
    let static_twist = (rel[..end]
        .iter()
        .map(|q| twist(&log_quaternion(&(q * ref_inv)), &axis).powi(2))
        .sum::<f64>()
        / end as f64)
        .sqrt();
    let mut sorted = angles.clone();
    let range = motion_range(&mut sorted, static_twist);
    if range < MIN_RANGE_RAD {
        return Err(CalibrationError::TooLittleMotion {
            range_deg: range / DEG,
            min_deg: MIN_RANGE_RAD / DEG,
        });
    }
    let rate = (ts.len() - 1) as f64 / (ts[ts.len() - 1] - ts[0]).max(f64::MIN_POSITIVE);
    let (angle_min, angle_max, smoothed_noise) = robust_ends(&angles, static_twist, rate);

    let off_axis = ((l2 - l3).max(0.0) / (l1 - l3).max(f64::MIN_POSITIVE)).sqrt();
    if off_axis > MAX_OFF_AXIS_RATIO {
        let second = eig.eigenvectors.column(order[1]);
        return Err(CalibrationError::NotAHinge {
            reason: format!(
                "besides the main rotation about ({:.2}, {:.2}, {:.2}) the segment turns about a second axis ({:.2}, {:.2}, {:.2}) by {:.0} % as much (a hinge stays below {:.0} %); was the joint moved in two directions?",
                axis.x,
                axis.y,
                axis.z,
                second[0],
                second[1],
                second[2],
                off_axis * 100.0,
                MAX_OFF_AXIS_RATIO * 100.0
            ),
        });
    }

    // Reference pose error per component: the static scatter per component over sqrt(m).
    let e0 = static_rms / (3.0 * end as f64).sqrt();
    let accuracy = quality::accuracy(&quality::Samples {
        rotvecs: &rotvecs,
        angles: &angles,
        used: &used_mask,
        axis,
        reference_noise: e0,
    });
    // A range end: the smoothed trajectory's noise and the reference pose's twist error.
    let end_sigma = smoothed_noise.hypot(static_twist / (end as f64).sqrt());

    Ok(Core {
        estimate: AxisEstimate {
            axis: Unit::new_unchecked(axis),
            spread_max_rad: accuracy.spread_max_rad,
            spread_rms_rad: accuracy.spread_rms_rad,
            spread_noise_95_rad: accuracy.spread_noise_95_rad,
            axis_uncertainty_95_rad: quality::K95 * accuracy.axis_sigma_rad,
            angle_min_rad: angle_min,
            angle_max_rad: angle_max,
            samples_used: used,
            samples_dropped: dropped,
            trajectory,
            quality: Quality::Poor,
            gyro: None,
            concerns: Vec::new(),
        },
        axis_sigma_rad: accuracy.axis_sigma_rad,
        end_sigma_rad: end_sigma,
    })
}

// ---------------------------------------------------------------------------------------------
// Raw path

/// The orientation (sensor -> world, world z up, x towards magnetic north when `mag` is given)
/// whose gravity and field directions are `accel` and `mag` (sensor frame). Without `mag` the
/// heading is the one of the shortest rotation from the sensor's z to `accel`.
pub fn initial_orientation(accel: &Vector3<f64>, mag: Option<&Vector3<f64>>) -> UnitQuaternion<f64> {
    let up = accel.normalize();
    if let Some(m) = mag {
        let north = m - up * m.dot(&up);
        if north.norm() > 1e-9 * m.norm() {
            let x = north.normalize();
            let y = up.cross(&x);
            // Rows of R (sensor -> world) are the world axes in sensor coordinates.
            let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), up.transpose()]);
            return UnitQuaternion::from_matrix(&r);
        }
    }
    // R^T e_z = up: the rotation taking `up` (sensor) to world z.
    UnitQuaternion::rotation_between(&up, &Vector3::z()).unwrap_or_else(|| {
        // up = -z: half a turn about x.
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    })
}

fn run_madgwick(
    samples: &RawSamples,
    bias: &Vector3<f64>,
    sample_rate_hz: f64,
    gain: f64,
    initial: UnitQuaternion<f64>,
    use_mag: bool,
    accel_field: &'static str,
) -> Result<Vec<UnitQuaternion<f64>>, CalibrationError> {
    let mut filter = Madgwick::new_with_quat(1.0 / sample_rate_hz, gain, initial);
    let n = samples.gyro_rad_s.len();
    let mut out = Vec::with_capacity(n);
    let mag = if use_mag { samples.mag.as_deref() } else { None };
    for i in 0..n {
        let g = samples.gyro_rad_s[i] - bias;
        let a = &samples.accel_m_s2[i];
        let q = match mag {
            Some(m) => filter.update(&g, a, &m[i]),
            None => filter.update_imu(&g, a),
        }
        .map_err(|e| input(accel_field, format!("sample {i}: Madgwick filter refused it ({e:?})")))?;
        out.push(*q);
    }
    Ok(out)
}

/// One sensor's orientations, sample by sample.
type Orientations = Vec<UnitQuaternion<f64>>;

/// One sensor's filter input for [`run_madgwick_pair`].
struct FilterInput<'a> {
    samples: &'a RawSamples,
    bias: Vector3<f64>,
    initial: UnitQuaternion<f64>,
    accel_field: &'static str,
}

/// One step of the Madgwick filter without magnetometer: the formulas of
/// `ahrs::Madgwick::update_imu` written out on plain numbers (`q` as nalgebra stores it: x, y, z,
/// w), each normalisation one division, so that two filters' steps overlap in the processor.
/// `false` when the accelerometer reads zero (the filter refuses the sample).
#[inline(always)]
fn madgwick_imu_step(q: &mut [f64; 4], g: &Vector3<f64>, a: &Vector3<f64>, beta: f64, dt: f64) -> bool {
    let n = a.norm();
    if n <= 0.0 {
        return false;
    }
    let inv = 1.0 / n;
    let (ax, ay, az) = (a.x * inv, a.y * inv, a.z * inv);
    let [q0, q1, q2, q3] = *q;
    // Gravity residual and its gradient J^T F, in the order (w, x, y, z).
    let f0 = 2.0 * (q0 * q2 - q3 * q1) - ax;
    let f1 = 2.0 * (q3 * q0 + q1 * q2) - ay;
    let f2 = 2.0 * (0.5 - q0 * q0 - q1 * q1) - az;
    let s = [
        -2.0 * q1 * f0 + 2.0 * q0 * f1,
        2.0 * q2 * f0 + 2.0 * q3 * f1 - 4.0 * q0 * f2,
        -2.0 * q3 * f0 + 2.0 * q2 * f1 - 4.0 * q1 * f2,
        2.0 * q0 * f0 + 2.0 * q1 * f1,
    ];
    let sn = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3]).sqrt();
    // No gradient: the gyroscope alone, as the crate does.
    let k = if sn > 0.0 { beta / sn } else { 0.0 };
    // q * (0, g) / 2 - beta * step.
    let dw = 0.5 * -(q0 * g.x + q1 * g.y + q2 * g.z) - k * s[0];
    let dx = 0.5 * (q3 * g.x + (q1 * g.z - q2 * g.y)) - k * s[1];
    let dy = 0.5 * (q3 * g.y + (q2 * g.x - q0 * g.z)) - k * s[2];
    let dz = 0.5 * (q3 * g.z + (q0 * g.y - q1 * g.x)) - k * s[3];
    let (x, y, z, w) = (q0 + dx * dt, q1 + dy * dt, q2 + dz * dt, q3 + dw * dt);
    let inv = 1.0 / (x * x + y * y + z * z + w * w).sqrt();
    *q = [x * inv, y * inv, z * inv, w * inv];
    true
}

/// [`run_madgwick`] for two sensors in one loop: the filters are independent, so the processor
/// overlaps their dependency chains. The proximal filter's error wins, as if run first.
fn run_madgwick_pair(
    proximal: &FilterInput,
    distal: &FilterInput,
    sample_rate_hz: f64,
    gain: f64,
    use_mag: bool,
) -> Result<(Orientations, Orientations), CalibrationError> {
    let (sp, sd) = (proximal.samples, distal.samples);
    if use_mag {
        let p = run_madgwick(
            sp,
            &proximal.bias,
            sample_rate_hz,
            gain,
            proximal.initial,
            true,
            proximal.accel_field,
        )?;
        let d = run_madgwick(
            sd,
            &distal.bias,
            sample_rate_hz,
            gain,
            distal.initial,
            true,
            distal.accel_field,
        )?;
        return Ok((p, d));
    }
    let dt = 1.0 / sample_rate_hz;
    let coords = |q: &UnitQuaternion<f64>| -> [f64; 4] { q.coords.into() };
    let (mut qp, mut qd) = (coords(&proximal.initial), coords(&distal.initial));
    let quaternion = |c: &[f64; 4]| UnitQuaternion::new_unchecked(Quaternion::from(Vector4::from(*c)));
    // Both lengths were checked against the timestamps.
    let n = sp.gyro_rad_s.len().min(sd.gyro_rad_s.len());
    let (mut out_p, mut out_d) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let refused = |field: &'static str, i: usize| {
        input(
            field,
            format!("sample {i}: Madgwick filter refused it (AccelerometerNormZero)"),
        )
    };
    let mut distal_error = None;
    for i in 0..n {
        let g = sp.gyro_rad_s[i] - proximal.bias;
        if !madgwick_imu_step(&mut qp, &g, &sp.accel_m_s2[i], gain, dt) {
            return Err(refused(proximal.accel_field, i));
        }
        out_p.push(quaternion(&qp));
        if distal_error.is_some() {
            continue;
        }
        let g = sd.gyro_rad_s[i] - distal.bias;
        if madgwick_imu_step(&mut qd, &g, &sd.accel_m_s2[i], gain, dt) {
            out_d.push(quaternion(&qd));
        } else {
            distal_error = Some(refused(distal.accel_field, i));
        }
    }
    match distal_error {
        Some(e) => Err(e),
        None => Ok((out_p, out_d)),
    }
}

/// Orientations (sensor -> world) of one sensor from raw samples, by the Madgwick filter.
///
/// World z is up; with a magnetometer x points to magnetic north, without one the heading is
/// arbitrary (fixed by the start). The filter starts from the mean accelerometer (and
/// magnetometer) direction of the first 0.25 s.
pub fn madgwick_orientations(
    samples: &RawSamples,
    sample_rate_hz: f64,
    gain: f64,
) -> Result<Vec<UnitQuaternion<f64>>, CalibrationError> {
    if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
        return Err(input(
            "sample_rate_hz",
            format!("{sample_rate_hz} Hz; must be positive"),
        ));
    }
    if !(gain.is_finite() && gain >= 0.0) {
        return Err(input(
            "madgwick_gain",
            format!("{gain}; must be finite and not negative"),
        ));
    }
    let n = samples.gyro_rad_s.len();
    if n == 0 {
        return Err(input("gyro_rad_s", "no samples"));
    }
    check_raw(["gyro_rad_s", "accel_m_s2", "mag"], samples, n)?;
    let head = ((0.25 * sample_rate_hz).ceil() as usize).clamp(1, n);
    let initial = initial_from(samples, head);
    run_madgwick(
        samples,
        &Vector3::zeros(),
        sample_rate_hz,
        gain,
        initial,
        samples.mag.is_some(),
        "accel_m_s2",
    )
}

fn initial_from(samples: &RawSamples, head: usize) -> UnitQuaternion<f64> {
    let a: Vector3<f64> = samples.accel_m_s2[..head].iter().sum();
    let m: Option<Vector3<f64>> = samples.mag.as_ref().map(|m| m[..head].iter().sum());
    initial_orientation(&a, m.as_ref())
}

/// Mean gyroscope rate over the static stretch, after checking that the sensor was still.
/// Returns the mean and the rms deviation from it (the gyroscope's noise).
fn static_gyro_bias(name: &str, gyro: &[Vector3<f64>], static_s: f64) -> Result<(Vector3<f64>, f64), CalibrationError> {
    let m = gyro.len() as f64;
    let mean: Vector3<f64> = gyro.iter().sum::<Vector3<f64>>() / m;
    let rms = (gyro.iter().map(|g| (g - mean).norm_squared()).sum::<f64>() / m).sqrt();
    if rms > STATIC_MAX_GYRO_RMS_RAD_S {
        return Err(CalibrationError::NoStaticStart {
            reason: format!(
                "the {name} gyroscope varies by {rms:.3} rad/s rms over the first {static_s:.2} s (at most {STATIC_MAX_GYRO_RMS_RAD_S} rad/s): the sensor was moving"
            ),
        });
    }
    if mean.norm() > STATIC_MAX_GYRO_BIAS_RAD_S {
        return Err(CalibrationError::NoStaticStart {
            reason: format!(
                "the {name} gyroscope reads {:.3} rad/s on average over the first {static_s:.2} s (at most {STATIC_MAX_GYRO_BIAS_RAD_S} rad/s): the sensor was turning",
                mean.norm()
            ),
        });
    }
    Ok((mean, rms))
}

/// The relative heading of two Madgwick filters without magnetometers, as a function of time
/// (each filter's heading drifts with its gyroscope's residual bias): `delta(t) = delta_rad +
/// drift_rad_s (t - at_s)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativeHeading {
    pub delta_rad: f64,
    pub drift_rad_s: f64,
    pub at_s: f64,
    /// Standard error of `delta(t)`, rad.
    pub std_rad: f64,
}

impl RelativeHeading {
    /// `Z(delta(t))`, the rotation about world z (up) to put between the two filters' frames:
    /// `R_rel = P^-1 Z D`.
    pub fn rotation(&self, t: f64) -> UnitQuaternion<f64> {
        let delta = self.delta_rad + self.drift_rad_s * (t - self.at_s);
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), delta)
    }

    /// [`Self::rotation`] at each of `timestamps_s`: without drift one rotation, computed once.
    fn rotations<'a>(&'a self, timestamps_s: &'a [f64]) -> impl Iterator<Item = UnitQuaternion<f64>> + 'a {
        let fixed = self.rotation(self.at_s);
        timestamps_s.iter().map(move |&t| {
            if self.drift_rad_s == 0.0 {
                fixed
            } else {
                self.rotation(t)
            }
        })
    }
}

/// Blocks of the recording whose headings are found separately (drift and standard error).
const HEADING_BLOCKS: usize = 6;

/// One relative-orientation sample of the heading search: `Q_i = c A_i + s B_i` (`A_i`, `B_i`
/// as w, x, y, z) and its time.
type Pair = ([f64; 4], [f64; 4], f64);

/// The off-axis energy of a recording as a function of the relative heading (see
/// [`relative_heading`]): up to a given number of moving samples, evenly spaced, and the sum of
/// up to 50 static ones for the reference pose.
struct HeadingProblem {
    sa: [f64; 4],
    sb: [f64; 4],
    t_static: f64,
    samples: Vec<Pair>,
    /// From the static stretch's mean time to the last sample, s.
    duration: f64,
}

impl HeadingProblem {
    fn new(
        timestamps_s: &[f64],
        proximal: &[UnitQuaternion<f64>],
        distal: &[UnitQuaternion<f64>],
        proximal_mounting: &UnitQuaternion<f64>,
        distal_mounting: &UnitQuaternion<f64>,
        static_end: usize,
        moving_samples: usize,
    ) -> HeadingProblem {
        let n = proximal.len().min(distal.len()).min(timestamps_s.len());
        let k = Quaternion::new(0.0, 0.0, 0.0, 1.0);
        let mp = *proximal_mounting.quaternion();
        let md_inv = *distal_mounting.inverse().quaternion();
        let pair = |i: usize| -> Pair {
            let pi = proximal[i].inverse();
            let d = distal[i].quaternion() * md_inv;
            let a = mp * pi.quaternion() * d;
            let b = mp * pi.quaternion() * k * d;
            (wxyz(&a), wxyz(&b), timestamps_s[i])
        };
        let pick = |lo: usize, hi: usize, max: usize| -> Vec<Pair> {
            let step = (hi - lo).div_ceil(max).max(1);
            (lo..hi).step_by(step).map(pair).collect()
        };
        // Static pairs, sign-aligned (the same sign for A and B keeps c A + s B consistent), summed.
        let stat = pick(0, static_end, 50);
        let (mut sa, mut sb) = ([0.0; 4], [0.0; 4]);
        let mut t_static = 0.0;
        for (a, b, t) in &stat {
            let sign = if a.iter().zip(&stat[0].0).map(|(x, y)| x * y).sum::<f64>() < 0.0 {
                -1.0
            } else {
                1.0
            };
            for j in 0..4 {
                sa[j] += sign * a[j];
                sb[j] += sign * b[j];
            }
            t_static += t / stat.len() as f64;
        }
        let samples = pick(static_end, n, moving_samples);
        let duration = (timestamps_s[n - 1] - t_static).max(1e-9);
        HeadingProblem {
            sa,
            sb,
            t_static,
            samples,
            duration,
        }
    }

    fn reference_inv(&self, delta: f64) -> [f64; 4] {
        let (s, c) = (0.5 * delta).sin_cos();
        let q0: [f64; 4] = std::array::from_fn(|j| c * self.sa[j] + s * self.sb[j]);
        let norm = q0.iter().map(|v| v * v).sum::<f64>().sqrt();
        [q0[0] / norm, -q0[1] / norm, -q0[2] / norm, -q0[3] / norm]
    }

    /// `samples` with the rotation of `drift` folded in, into `out`: `c A + s B` at the heading
    /// `delta + drift (t - t_static)` is `cos(delta / 2) A' + sin(delta / 2) B'` with
    /// `A' = cos(b) A + sin(b) B`, `B' = cos(b) B - sin(b) A`, `b = drift (t - t_static) / 2`; so
    /// [`Self::cost`] of the folded samples at drift 0 needs no trigonometry per sample.
    fn fold(&self, drift: f64, samples: &[Pair], out: &mut Vec<Pair>) {
        out.clear();
        out.extend(samples.iter().map(|(a, b, t)| {
            let (s, c) = (0.5 * drift * (t - self.t_static)).sin_cos();
            (
                std::array::from_fn(|j| c * a[j] + s * b[j]),
                std::array::from_fn(|j| c * b[j] - s * a[j]),
                *t,
            )
        }));
    }

    /// Off-axis energy with the reference at heading `reference` and sample i at
    /// `delta + drift (t_i - t_static)`.
    fn cost(&self, reference: f64, delta: f64, drift: f64, samples: &[Pair]) -> f64 {
        let q0_inv = self.reference_inv(reference);
        let mut m = [0.0f64; 6];
        let fixed = (0.5 * delta).sin_cos();
        for (a, b, t) in samples {
            let (s, c) = if drift == 0.0 {
                fixed
            } else {
                (0.5 * (delta + drift * (t - self.t_static))).sin_cos()
            };
            let mut q = [0.0; 4];
            for j in 0..4 {
                q[j] = c * a[j] + s * b[j];
            }
            let r = log_wxyz(&hamilton(&q, &q0_inv));
            m[0] += r[0] * r[0];
            m[1] += r[1] * r[1];
            m[2] += r[2] * r[2];
            m[3] += r[0] * r[1];
            m[4] += r[0] * r[2];
            m[5] += r[1] * r[2];
        }
        let m = Matrix3::new(m[0], m[3], m[4], m[3], m[1], m[5], m[4], m[5], m[2]);
        let l1 = SymmetricEigen::new(m).eigenvalues.max();
        (m.trace() - l1).max(0.0)
    }
}

/// Moving samples (evenly spaced) the shared-frame drift search uses.
const SHARED_DRIFT_SAMPLES: usize = 120;

/// Largest drift of a shared frame's relative heading over a recording that
/// [`shared_frame_drift`] searches, rad.
pub const MAX_SHARED_DRIFT_RAD: f64 = 20.0 * DEG;

/// The drift of the relative heading of two orientation streams that share their world frame
/// (no offset at the reference pose; 6-axis filters drift apart slowly): the linear drift
/// `delta(t) = drift (t - t_s)` that makes the motion most hinge-like ([`HeadingProblem`]),
/// on 120 moving samples: a 5 deg grid over +-[`MAX_SHARED_DRIFT_RAD`] of total drift, then
/// golden section. Used when it is at least
/// three times its standard error (from the cost's curvature and residual) and lowers the cost
/// by at least 9 residual variances (the same test where the cost is quadratic; it also holds
/// where the cost is flat); `None` otherwise (no drift, or none that the motion reveals).
pub fn shared_frame_drift(
    timestamps_s: &[f64],
    proximal: &[UnitQuaternion<f64>],
    distal: &[UnitQuaternion<f64>],
    proximal_mounting: &UnitQuaternion<f64>,
    distal_mounting: &UnitQuaternion<f64>,
    static_end: usize,
) -> Option<RelativeHeading> {
    let problem = HeadingProblem::new(
        timestamps_s,
        proximal,
        distal,
        proximal_mounting,
        distal_mounting,
        static_end,
        SHARED_DRIFT_SAMPLES,
    );
    if problem.samples.len() < MIN_USED_SAMPLES {
        return None;
    }
    let duration = problem.duration;
    let f = |total: f64| problem.cost(0.0, 0.0, total / duration, &problem.samples);
    let step = 5.0 * DEG;
    let points = (2.0 * MAX_SHARED_DRIFT_RAD / step).round() as usize + 1;
    let total = minimise(f, -MAX_SHARED_DRIFT_RAD, points, step);
    let h = 0.5 * DEG;
    let c0 = f(total);
    let curvature = (f(total + h) + f(total - h) - 2.0 * c0) / (h * h);
    let dof = (2 * problem.samples.len()).saturating_sub(1).max(1) as f64;
    // F = sum e^2: var = 2 sigma^2 / F'' with sigma^2 = F / dof.
    let std = if curvature > 0.0 {
        (2.0 * c0 / dof / curvature).sqrt()
    } else {
        f64::INFINITY
    };
    // The correction must also lower the cost by as much (a motion without a joint rotation is
    // as hinge-like with any drift: the drift alone is a rotation about one axis).
    let gain = f(0.0) - c0;
    (total.abs() >= 3.0 * std && gain > 9.0 * c0 / dof).then_some(RelativeHeading {
        delta_rad: 0.0,
        drift_rad_s: total / duration,
        at_s: problem.t_static,
        std_rad: std,
    })
}

/// The relative heading of two filters without magnetometers: the rotation `Z` about world z (up)
/// that makes `Q_i(Z) = M_p P_i^-1 Z D_i M_d^-1` most hinge-like, i.e. minimises the off-axis
/// energy `tr S - l1` of the rotation vectors of `Q_i Q_0^-1` (`S`, `l1` as in the module docs).
/// `Q_i` is linear in Z's quaternion `(c, 0, 0, s)`: `Q_i = c A_i + s B_i`, so a candidate costs
/// one product and one log per sample.
///
/// 1. A constant heading: 36 candidates 10 deg apart, then golden section (up to 240 moving
///    samples, evenly spaced, and 50 static ones).
/// 2. A drifting one, `delta(t) = delta_s + drift (t - t_s)` (`t_s` the static stretch's mean
///    time, where the reference pose is taken): Newton steps with finite differences on
///    `(delta_s, drift x duration)` from the constant heading. The drift is kept when it is at
///    least twice its standard error.
/// 3. Standard error: the larger of the least-squares one (from the cost's curvature and residual
///    at the minimum; it assumes white residuals) and the scatter of six contiguous blocks'
///    headings about the model over `sqrt(6)` (each block's offset searched within 30 deg; it
///    catches the filters' correlated errors). It must be at most
///    [`MAX_HEADING_STD_RAD`]: the proximal segment must tilt during the motion; with a still
///    proximal segment any heading gives a hinge.
pub fn relative_heading(
    timestamps_s: &[f64],
    proximal: &[UnitQuaternion<f64>],
    distal: &[UnitQuaternion<f64>],
    proximal_mounting: &UnitQuaternion<f64>,
    distal_mounting: &UnitQuaternion<f64>,
    static_end: usize,
) -> Result<RelativeHeading, CalibrationError> {
    let problem = HeadingProblem::new(
        timestamps_s,
        proximal,
        distal,
        proximal_mounting,
        distal_mounting,
        static_end,
        240,
    );
    let cost =
        |reference: f64, delta: f64, drift: f64, samples: &[Pair]| problem.cost(reference, delta, drift, samples);
    let samples = &problem.samples;
    let duration = problem.duration;
    let dof = (2 * samples.len()).saturating_sub(2).max(1) as f64;

    // 1. Constant heading: grid over the circle, then golden section.
    let constant = |d: f64| cost(d, d, 0.0, samples);
    let delta = minimise(constant, -std::f64::consts::PI, 36, 10.0 * DEG);
    let h = 1.0 * DEG;
    let c0 = constant(delta);
    let curvature = (constant(delta + h) + constant(delta - h) - 2.0 * c0) / (2.0 * h * h);
    let fisher_constant = ((c0 / dof) / curvature).sqrt();

    // 2. Drifting heading: Newton steps (finite differences) on (heading at the static stretch,
    //    total drift over the recording), from the constant one.
    let f = |x: f64, y: f64| cost(x, x, y / duration, samples);
    let (mut x, mut y) = (delta, 0.0);
    let mut fxy = c0;
    let mut hessian = nalgebra::Matrix2::zeros();
    // The samples folded at the drifts y, y + h and y - h (buffers reused).
    let (mut at_y, mut at_yp, mut at_ym) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..12 {
        problem.fold(y / duration, samples, &mut at_y);
        problem.fold((y + h) / duration, samples, &mut at_yp);
        problem.fold((y - h) / duration, samples, &mut at_ym);
        let c = |x: f64, folded: &[Pair]| cost(x, x, 0.0, folded);
        let (fxp, fxm, fyp, fym) = (c(x + h, &at_y), c(x - h, &at_y), c(x, &at_yp), c(x, &at_ym));
        let (fpp, fpm, fmp, fmm) = (c(x + h, &at_yp), c(x + h, &at_ym), c(x - h, &at_yp), c(x - h, &at_ym));
        let g = nalgebra::Vector2::new((fxp - fxm) / (2.0 * h), (fyp - fym) / (2.0 * h));
        hessian = nalgebra::Matrix2::new(
            (fxp - 2.0 * fxy + fxm) / (h * h),
            (fpp - fpm - fmp + fmm) / (4.0 * h * h),
            (fpp - fpm - fmp + fmm) / (4.0 * h * h),
            (fyp - 2.0 * fxy + fym) / (h * h),
        );
        let step = match hessian.cholesky() {
            Some(ch) => -ch.solve(&g),
            None => -g * (h / g.norm().max(f64::MIN_POSITIVE)),
        };
        let mut scale = 1.0;
        let mut moved = false;
        for _ in 0..8 {
            let (nx, ny) = (x + scale * step[0], y + scale * step[1]);
            let fn_ = f(nx, ny);
            if fn_ < fxy {
                (x, y, fxy) = (nx, ny, fn_);
                moved = true;
                break;
            }
            scale *= 0.5;
        }
        if !moved || (scale * step.norm()) < 1e-6 {
            break;
        }
    }
    // cov = 2 sigma^2 H^-1 (F = sum e^2, so J^T J = H / 2); the heading at time fraction tau is
    // x + tau y.
    let cov = hessian.try_inverse().map(|inv| inv * (2.0 * fxy / dof));
    let drift_std = cov.map_or(f64::INFINITY, |c| c[(1, 1)].max(0.0).sqrt());
    let drifting = hessian.cholesky().is_some() && y.abs() >= 2.0 * drift_std;
    let (reference, drift, fisher) = if drifting {
        let c = cov.unwrap_or_else(nalgebra::Matrix2::zeros);
        let at = |tau: f64| {
            (c[(0, 0)] + 2.0 * tau * c[(0, 1)] + tau * tau * c[(1, 1)])
                .max(0.0)
                .sqrt()
        };
        (x, y / duration, at(0.0).max(at(1.0)))
    } else {
        (delta, 0.0, fisher_constant)
    };

    // 3. Blocks: each block's own heading offset (reference and samples shifted together, the
    //    drift kept), and their scatter about the model. (Holding the reference instead would pin
    //    every block to it when the heading is unobservable.)
    let len = samples.len().div_ceil(HEADING_BLOCKS).max(1);
    let wrap = |d: f64| (d + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
    let mut folded = Vec::new();
    problem.fold(drift, samples, &mut folded);
    let residuals: Vec<f64> = folded
        .chunks(len)
        .map(|block| {
            let d = minimise(|d| cost(d, d, 0.0, block), reference - 30.0 * DEG, 13, 5.0 * DEG);
            wrap(d - reference)
        })
        .collect();
    let b = residuals.len() as f64;
    let params = if drifting { 2.0 } else { 1.0 };
    let scatter = if b > params {
        (residuals.iter().map(|r| r * r).sum::<f64>() / (b - params)).sqrt() / b.sqrt()
    } else {
        f64::INFINITY
    };
    let std = fisher.max(scatter);
    if !(curvature > 0.0 && std <= MAX_HEADING_STD_RAD) {
        return Err(CalibrationError::HeadingUnobservable {
            reason: format!(
                "without magnetometers it comes from the proximal segment tilting during the motion, which left it uncertain by {:.1} deg (at most {:.1} deg); record with magnetometers, or tilt the whole hand while moving the joint",
                if std.is_finite() { std / DEG } else { 180.0 },
                MAX_HEADING_STD_RAD / DEG
            ),
        });
    }
    Ok(RelativeHeading {
        delta_rad: wrap(reference),
        drift_rad_s: drift,
        at_s: problem.t_static,
        std_rad: std,
    })
}

/// The minimum of `f` on the grid `start + k step`, `k < points`, refined within one step either
/// side by golden section with parabolic steps (Brent's method: where the cost is smooth, a few
/// evaluations instead of twenty), to within 1e-5.
fn minimise(f: impl Fn(f64) -> f64, start: f64, points: usize, step: f64) -> f64 {
    let (mut best, mut best_cost) = (start, f64::INFINITY);
    for k in 0..points {
        let d = start + k as f64 * step;
        let c = f(d);
        if c < best_cost {
            best = d;
            best_cost = c;
        }
    }
    let (mut lo, mut hi) = (best - step, best + step);
    // Brent (Numerical Recipes' `brent`), absolute tolerance.
    const GOLD: f64 = 0.381_966_011_250_105;
    const TOL: f64 = 2.5e-6;
    let (mut x, mut w, mut v) = (best, best, best);
    let (mut fx, mut fw, mut fv) = (best_cost, best_cost, best_cost);
    let (mut d, mut e) = (0.0f64, 0.0f64);
    for _ in 0..100 {
        let xm = 0.5 * (lo + hi);
        if (x - xm).abs() <= 2.0 * TOL - 0.5 * (hi - lo) {
            break;
        }
        let mut golden = true;
        if e.abs() > TOL {
            let r = (x - w) * (fx - fv);
            let q = (x - v) * (fx - fw);
            let mut p = (x - v) * q - (x - w) * r;
            let mut q = 2.0 * (q - r);
            if q > 0.0 {
                p = -p;
            }
            q = q.abs();
            let previous = e;
            e = d;
            if p.abs() < (0.5 * q * previous).abs() && p > q * (lo - x) && p < q * (hi - x) {
                d = p / q;
                let u = x + d;
                if u - lo < 2.0 * TOL || hi - u < 2.0 * TOL {
                    d = TOL.copysign(xm - x);
                }
                golden = false;
            }
        }
        if golden {
            e = if x >= xm { lo - x } else { hi - x };
            d = GOLD * e;
        }
        let u = if d.abs() >= TOL { x + d } else { x + TOL.copysign(d) };
        let fu = f(u);
        if fu <= fx {
            if u >= x {
                lo = x;
            } else {
                hi = x;
            }
            (v, fv, w, fw, x, fx) = (w, fw, x, fx, u, fu);
        } else {
            if u < x {
                lo = u;
            } else {
                hi = u;
            }
            if fu <= fw || w == x {
                (v, fv, w, fw) = (w, fw, u, fu);
            } else if fu <= fv || v == x || v == w {
                (v, fv) = (u, fu);
            }
        }
    }
    x
}

fn wxyz(q: &Quaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

fn hamilton(a: &[f64; 4], b: &[f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Rotation vector of a unit quaternion (w, x, y, z), as [`log_quaternion`].
fn log_wxyz(q: &[f64; 4]) -> [f64; 3] {
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    let (w, v) = (sign * q[0], [sign * q[1], sign * q[2], sign * q[3]]);
    let s = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if s < 1e-300 {
        return [0.0; 3];
    }
    let f = 2.0 * s.atan2(w) / s;
    [v[0] * f, v[1] * f, v[2] * f]
}

/// Refuses gyroscope readings that are implausible in rad/s: a rate beyond
/// [`MAX_SUSTAINED_RATE_RAD_S`] sustained for [`SUSTAINED_RATE_S`] (a gyroscope sent in deg/s).
/// `field` names the proto field in the message.
pub fn check_gyro_units(
    field: &'static str,
    timestamps_s: &[f64],
    gyro_rad_s: &[Vector3<f64>],
) -> Result<(), CalibrationError> {
    let mut since: Option<f64> = None;
    for (&t, g) in timestamps_s.iter().zip(gyro_rad_s) {
        if g.norm() > MAX_SUSTAINED_RATE_RAD_S {
            let start = *since.get_or_insert(t);
            if t - start >= SUSTAINED_RATE_S {
                return Err(CalibrationError::UnitsImplausible {
                    field,
                    reason: format!(
                        "the rate stays above {MAX_SUSTAINED_RATE_RAD_S} rad/s ({:.0} deg/s) for {SUSTAINED_RATE_S} s from t_s = {start} s, which no hand does; rates are in rad/s (was it sent in deg/s?)",
                        MAX_SUSTAINED_RATE_RAD_S.to_degrees()
                    ),
                });
            }
        } else {
            since = None;
        }
    }
    Ok(())
}

/// Madgwick orientations of both sensors, then [`identify_axis`]'s core; plus the gyro-only
/// estimate.
///
/// Magnetometers are used only when the relative heading is unobservable without them (the
/// proximal segment hardly tilted): the 6-axis heading search is as accurate whenever it is
/// observable, and magnetometers add indoor field disturbances.
pub fn identify_axis_raw(
    recording: &RawRecording,
    options: &IdentifyOptions,
) -> Result<AxisEstimate, CalibrationError> {
    check_options(options)?;
    let ts = &recording.timestamps_s;
    check_timestamps(ts, T_S_RAW)?;
    let n = ts.len();
    check_raw(
        [
            "chunks[].raw[].proximal.gyro_rad_s",
            "chunks[].raw[].proximal.accel_m_s2",
            "chunks[].raw[].proximal.mag",
        ],
        &recording.proximal,
        n,
    )?;
    check_raw(
        [
            "chunks[].raw[].distal.gyro_rad_s",
            "chunks[].raw[].distal.accel_m_s2",
            "chunks[].raw[].distal.mag",
        ],
        &recording.distal,
        n,
    )?;
    check_gyro_units("chunks[].raw[].proximal.gyro_rad_s", ts, &recording.proximal.gyro_rad_s)?;
    check_gyro_units("chunks[].raw[].distal.gyro_rad_s", ts, &recording.distal.gyro_rad_s)?;
    let rate = recording.sample_rate_hz;
    if !(rate.is_finite() && rate > 0.0) {
        return Err(input(
            "header.raw.sample_rate_hz",
            format!("{rate} Hz; must be positive"),
        ));
    }
    let mean_dt = (ts[n - 1] - ts[0]) / (n - 1) as f64;
    if (mean_dt * rate - 1.0).abs() > 0.1 {
        return Err(input(
            "header.raw.sample_rate_hz",
            format!(
                "{rate} Hz, but the samples' t_s are {mean_dt:.5} s apart on average ({:.2} Hz)",
                1.0 / mean_dt
            ),
        ));
    }
    let gain = recording.madgwick_gain;
    if !(gain.is_finite() && gain >= 0.0) {
        return Err(input(
            "header.raw.gain",
            format!("{gain}; must be finite and not negative"),
        ));
    }
    let mp = check_mounting("header.proximal_mounting", &recording.proximal_mounting)?;
    let md = check_mounting("header.distal_mounting", &recording.distal_mounting)?;
    let end = static_end(ts, options.static_s)?;

    let (prox, dist) = (&recording.proximal, &recording.distal);
    let (bias_p, noise_p) = static_gyro_bias("proximal", &prox.gyro_rad_s[..end], options.static_s)?;
    let (bias_d, _) = static_gyro_bias("distal", &dist.gyro_rad_s[..end], options.static_s)?;
    let has_mag = prox.mag.is_some() && dist.mag.is_some();
    let init = |s: &RawSamples, use_mag: bool| {
        let a: Vector3<f64> = s.accel_m_s2[..end].iter().sum();
        let m: Option<Vector3<f64>> = if use_mag {
            s.mag.as_ref().map(|m| m[..end].iter().sum())
        } else {
            None
        };
        initial_orientation(&a, m.as_ref())
    };
    let filters = |use_mag: bool| {
        run_madgwick_pair(
            &FilterInput {
                samples: prox,
                bias: bias_p,
                initial: init(prox, use_mag),
                accel_field: "chunks[].raw[].proximal.accel_m_s2",
            },
            &FilterInput {
                samples: dist,
                bias: bias_d,
                initial: init(dist, use_mag),
                accel_field: "chunks[].raw[].distal.accel_m_s2",
            },
            rate,
            gain,
            use_mag,
        )
    };
    let (mut pq, mut dq) = filters(false)?;
    let heading = match relative_heading(ts, &pq, &dq, &mp, &md, end) {
        Ok(h) => Some(h),
        Err(CalibrationError::HeadingUnobservable { .. }) if has_mag => {
            (pq, dq) = filters(true)?;
            None
        }
        Err(e) => return Err(e),
    };
    let md_inv = md.inverse();
    // Sensor-frame relative orientation (distal sensor -> proximal sensor) and the segments'.
    let sensor_rel: Vec<UnitQuaternion<f64>> = match &heading {
        Some(h) => pq
            .iter()
            .zip(&dq)
            .zip(h.rotations(ts))
            .map(|((p, d), z)| p.inverse() * z * d)
            .collect(),
        None => pq.iter().zip(&dq).map(|(p, d)| p.inverse() * d).collect(),
    };
    // Without mountings the segments' relative orientation is the sensors' (a product with the
    // identity is exact), so no second copy is made.
    let identity = UnitQuaternion::identity();
    let core = if mp == identity && md == identity {
        identify_relative(ts, &sensor_rel, end, options)?
    } else {
        let rel: Vec<UnitQuaternion<f64>> = sensor_rel.iter().map(|q| mp * q * md_inv).collect();
        identify_relative(ts, &rel, end, options)?
    };
    let axis = core.estimate.axis;

    // The independent estimate from the rates, started from the orientation path's axis.
    let (w1, w2) = (&prox.gyro_rad_s[end..], &dist.gyro_rad_s[end..]);
    // The proximal axis is only determined when the proximal sensor turned well beyond its noise.
    let energy = w1.iter().map(|g| (g - bias_p).norm_squared()).sum::<f64>() / w1.len().max(1) as f64;
    let excited = energy > 0.0 && energy >= GYRO_MIN_EXCITATION * noise_p * noise_p;
    let j1 = mp.inverse() * axis;
    let j2 = sensor_rel[end].inverse() * j1;
    let gyro = fit_hinge_gyro_debiased(
        w1,
        &bias_p,
        w2,
        &bias_d,
        Some((j1.into_inner(), j2.into_inner())),
        GYRO_RESTART_RAD,
    )
    .map(|fit| gyro_estimate(&fit, excited, &sensor_rel[end..], &mp, &axis));
    let heading_sigma = heading.map_or(0.0, |h| h.std_rad);
    let disagreement = gyro
        .as_ref()
        .filter(|g| !g.proximal_via_orientation)
        .map(|g| (g.agreement_rad, g.sigma_rad));
    let mut estimate = finish(core, options, heading_sigma, disagreement);
    estimate.gyro = gyro;
    Ok(estimate)
}

fn gyro_estimate(
    fit: &HingeGyroFit,
    excited: bool,
    sensor_rel: &[UnitQuaternion<f64>],
    mp: &UnitQuaternion<f64>,
    main: &Unit<Vector3<f64>>,
) -> GyroEstimate {
    let via_orientation = !(excited && fit.j1_std_rad <= MAX_GYRO_PROXIMAL_STD_RAD);
    let j1 = if via_orientation {
        // j1 = R_rel j2 at every sample of a hinge; average the sign-aligned images.
        let mut sum = Vector3::zeros();
        let first = sensor_rel[0] * fit.j2.into_inner();
        for q in sensor_rel {
            let v = q * fit.j2.into_inner();
            sum += if v.dot(&first) < 0.0 { -v } else { v };
        }
        sum.normalize()
    } else {
        fit.j1.into_inner()
    };
    let mut axis = mp * j1;
    if axis.dot(main) < 0.0 {
        axis = -axis;
    }
    let agreement = axis.cross(main).norm().atan2(axis.dot(main));
    GyroEstimate {
        axis: Unit::new_normalize(axis),
        residual_rms_rad_s: fit.residual_rms_rad_s,
        agreement_rad: agreement,
        proximal_via_orientation: via_orientation,
        sigma_rad: fit.j1_std_rad / std::f64::consts::SQRT_2,
        starts: fit.starts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_quaternion_normalises_within_tolerance_and_refuses_beyond() {
        let q = unit_quaternion("q", 1.0005, 0.0, 0.0, 0.0).unwrap();
        assert!((q.coords.norm() - 1.0).abs() < 1e-15);
        assert!(matches!(
            unit_quaternion("q", 1.01, 0.0, 0.0, 0.0),
            Err(CalibrationError::Input { field: "q", .. })
        ));
        assert!(matches!(
            unit_quaternion("q", f64::NAN, 0.0, 0.0, 0.0),
            Err(CalibrationError::Input { field: "q", .. })
        ));
        // The paper's own axes (norms 1.00015 and 0.99962) pass.
        assert!(unit_axis("a", 0.998, 0.024, 0.061).is_ok());
        assert!(unit_axis("a", 0.955, 0.231, 0.184).is_ok());
        assert!(unit_axis("a", 0.9, 0.0, 0.0).is_err());
    }

    #[test]
    fn initial_orientation_matches_gravity_and_north() {
        let truth = UnitQuaternion::from_euler_angles(0.3, -0.5, 1.2);
        let up = truth.inverse() * Vector3::z();
        let north = truth.inverse() * Vector3::new(0.5, 0.0, -0.8);
        let q = initial_orientation(&(up * 9.81), Some(&north));
        assert!(q.angle_to(&truth) < 1e-12, "{}", q.angle_to(&truth));
        let tilt = initial_orientation(&(up * 9.81), None);
        assert!((tilt.inverse() * Vector3::z() - up).norm() < 1e-12);
        let flipped = initial_orientation(&Vector3::new(0.0, 0.0, -1.0), None);
        assert!((flipped.inverse() * Vector3::z() - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }

    #[test]
    fn twist_is_the_signed_angle_about_the_axis() {
        let a = Vector3::new(0.6, 0.8, 0.0);
        for th in [-2.0, -0.3, 0.0, 1e-9, 0.7, 3.0] {
            assert!((twist(&(a * th), &a) - th).abs() < 1e-12);
        }
    }
}

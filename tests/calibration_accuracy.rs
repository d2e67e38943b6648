//! Accuracy of the axis identification on synthetic recordings with a known axis (truth = the
//! axes Zhu et al. identified, seed 002), its failure modes, the log map, and seed 002's figure 6.
//! Every accuracy test runs 50 seeded trials per axis and prints the median and 95th percentile
//! of the axis error (`cargo test --test calibration_accuracy -- --nocapture`).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use handmodel::calibration::accuracy::{self, Trial};
use handmodel::calibration::identify::{
    AxisEstimate, CalibrationError, ConcernKind, IdentifyOptions, MIN_RANGE_RAD, Quality, T_S_ORIENTATIONS,
    identify_axis, identify_axis_raw, madgwick_orientations, unit_quaternion,
};
use handmodel::calibration::synth::{RawOptions, SynthOptions, orientation_recording, raw_recording};
use handmodel::kinematics::chain::{Chain, Frame, MAX_CHAIN};
use handmodel::kinematics::so3::{log_quaternion, log_rotation};
use nalgebra::{Rotation3, Translation3, Unit, UnitQuaternion, Vector3};
use proptest::prelude::*;

const TRIALS: u64 = 50;

fn pip() -> Unit<Vector3<f64>> {
    Unit::new_normalize(Vector3::new(0.998, 0.024, 0.061))
}

fn dip() -> Unit<Vector3<f64>> {
    Unit::new_normalize(Vector3::new(0.955, 0.231, 0.184))
}

fn options() -> IdentifyOptions {
    IdentifyOptions::default()
}

fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

fn deg(x: f64) -> f64 {
    x.to_degrees()
}

/// Median and 95th percentile (nearest rank).
fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.95))
}

/// Axis errors (deg) of `TRIALS` trials of one truth axis; `tweak` adjusts each trial's options.
fn orientation_errors(truth: Unit<Vector3<f64>>, seed0: u64, tweak: impl Fn(&mut SynthOptions)) -> Vec<f64> {
    (0..TRIALS)
        .map(|k| {
            let mut o = SynthOptions::new(seed0 + k, truth);
            tweak(&mut o);
            let est = identify_axis(&orientation_recording(&o), &options()).expect("identifies");
            deg(angle(&est.axis, &truth))
        })
        .collect()
}

fn check(label: &str, errors: Vec<f64>, median_max: f64, p95_max: f64) {
    let (median, p95) = stats(errors);
    println!("{label}: median {median:.3} deg, p95 {p95:.3} deg (targets {median_max} / {p95_max})");
    assert!(median <= median_max, "{label}: median {median:.3} deg > {median_max}");
    assert!(p95 <= p95_max, "{label}: p95 {p95:.3} deg > {p95_max}");
}

#[test]
fn sigma_1_deg_60_deg_range_1000_samples() {
    for (name, truth, seed) in [("PIP", pip(), 1000), ("DIP", dip(), 2000)] {
        let e = orientation_errors(truth, seed, |o| o.orientation_noise_rad = 1f64.to_radians());
        check(&format!("sigma 1 deg, {name}"), e, 0.5, 1.0);
    }
}

#[test]
fn sigma_3_deg_60_deg_range_1000_samples() {
    for (name, truth, seed) in [("PIP", pip(), 3000), ("DIP", dip(), 4000)] {
        let e = orientation_errors(truth, seed, |o| o.orientation_noise_rad = 3f64.to_radians());
        check(&format!("sigma 3 deg, {name}"), e, 1.5, 3.0);
    }
}

/// A mounting of 25 deg about a random direction.
fn mounting(seed: u64) -> UnitQuaternion<f64> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let v = Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    );
    UnitQuaternion::from_scaled_axis(v.normalize() * 25f64.to_radians())
}

#[test]
fn proximal_mounting_passed_keeps_accuracy_left_out_shifts_the_axis() {
    for (name, truth, seed) in [("PIP", pip(), 5000), ("DIP", dip(), 6000)] {
        let mut passed = Vec::new();
        let mut left_out = Vec::new();
        for k in 0..TRIALS {
            let mut o = SynthOptions::new(seed + k, truth);
            o.proximal_mounting = mounting(seed + k);
            o.distal_mounting = mounting(seed + k + 99_999);
            let mut rec = orientation_recording(&o);
            let est = identify_axis(&rec, &options()).unwrap();
            passed.push(deg(angle(&est.axis, &truth)));
            // Left out, the axis comes out in the proximal sensor's frame: M^-1 a.
            rec.proximal_mounting = None;
            let wrong = identify_axis(&rec, &options()).unwrap();
            let predicted = o.proximal_mounting.inverse() * truth.into_inner();
            let error = deg(angle(&wrong.axis, &truth));
            let effect = deg(angle(&predicted, &truth));
            assert!(
                (error - effect).abs() <= 1.0,
                "{name} seed {}: error {error:.2} deg, mounting effect {effect:.2} deg",
                seed + k
            );
            assert!(deg(angle(&wrong.axis, &predicted)) <= 1.5);
            left_out.push(error);
        }
        check(&format!("proximal mounting 25 deg passed, {name}"), passed, 0.5, 1.0);
        let (median, p95) = stats(left_out.clone());
        let min = left_out.iter().copied().fold(f64::INFINITY, f64::min);
        println!(
            "proximal mounting 25 deg left out, {name}: error median {median:.2} deg, p95 {p95:.2} deg, min {min:.2} deg"
        );
        assert!(
            median >= 10.0,
            "{name}: leaving the mounting out should hurt: median {median:.2} deg"
        );
    }
}

#[test]
fn distal_mounting_cancels_out() {
    for (truth, seed) in [(pip(), 7000), (dip(), 7100)] {
        for k in 0..10 {
            let mut o = SynthOptions::new(seed + k, truth);
            o.distal_mounting = mounting(seed + k);
            let mut rec = orientation_recording(&o);
            let with = identify_axis(&rec, &options()).unwrap();
            rec.distal_mounting = None;
            let without = identify_axis(&rec, &options()).unwrap();
            assert!(angle(&with.axis, &without.axis) < 1e-9);
            assert!((with.spread_max_rad - without.spread_max_rad).abs() < 1e-9);
            assert!(deg(angle(&with.axis, &truth)) < 1.0);
        }
    }
}

fn raw_options() -> RawOptions {
    RawOptions::default()
}

#[test]
fn raw_100_hz_madgwick_path_and_gyro_only_estimator() {
    for (name, truth, seed) in [("PIP", pip(), 10_000), ("DIP", dip(), 11_000)] {
        let mut madgwick = Vec::new();
        let mut gyro = Vec::new();
        let mut agreement = Vec::new();
        for k in 0..TRIALS {
            let mut o = SynthOptions::new(seed + k, truth);
            o.proximal_mounting = mounting(seed + k);
            o.distal_mounting = mounting(seed + k + 1);
            let rec = raw_recording(&o, &raw_options());
            let est = identify_axis_raw(&rec, &options()).expect("identifies");
            let g = est.gyro.as_ref().expect("gyro estimate");
            assert!(!g.proximal_via_orientation);
            madgwick.push(deg(angle(&est.axis, &truth)));
            gyro.push(deg(angle(&g.axis, &truth)));
            agreement.push(deg(g.agreement_rad));
        }
        let (am, ap) = stats(agreement);
        println!("raw {name}: agreement median {am:.3} deg, p95 {ap:.3} deg");
        check(
            &format!("raw 100 Hz Madgwick path, {name}"),
            madgwick,
            1.5,
            f64::INFINITY,
        );
        check(
            &format!("raw 100 Hz gyro-only (Seel), {name}"),
            gyro,
            1.0,
            f64::INFINITY,
        );
    }
}

#[test]
fn raw_with_magnetometer_needs_no_heading_search() {
    let mut errors = Vec::new();
    for k in 0..10 {
        let mut o = SynthOptions::new(12_000 + k, pip());
        o.wander_rad = 0.0; // a still proximal segment: only the magnetometer fixes the heading
        let raw = RawOptions {
            magnetometer: true,
            ..raw_options()
        };
        let est = identify_axis_raw(&raw_recording(&o, &raw), &options()).unwrap();
        errors.push(deg(angle(&est.axis, &pip())));
        // The gyro fit cannot place a still proximal sensor's axis; it says so.
        assert!(est.gyro.as_ref().unwrap().proximal_via_orientation);
        // Without the magnetometer the heading is unobservable: an error, not a wrong axis.
        let no_mag = identify_axis_raw(&raw_recording(&o, &raw_options()), &options());
        assert!(
            matches!(no_mag, Err(CalibrationError::HeadingUnobservable { .. })),
            "{no_mag:?}"
        );
    }
    let (m, p) = stats(errors);
    println!("raw with magnetometer, still proximal, PIP: median {m:.3} deg, p95 {p:.3} deg");
    assert!(m <= 1.5);
}

#[test]
fn madgwick_orientations_follow_the_sensor() {
    let o = SynthOptions::new(13_000, dip());
    let raw = RawOptions {
        magnetometer: true,
        ..raw_options()
    };
    let rec = raw_recording(&o, &raw);
    let q = madgwick_orientations(&rec.distal, rec.sample_rate_hz, rec.madgwick_gain).unwrap();
    let motion = handmodel::calibration::synth::Motion::new(&o);
    let mut worst: f64 = 0.0;
    for (i, qi) in q.iter().enumerate() {
        let (_, truth) = motion.sensors(motion.time(i));
        worst = worst.max(qi.angle_to(&truth));
    }
    println!(
        "Madgwick (MARG) worst orientation error over 10 s: {:.2} deg",
        deg(worst)
    );
    assert!(deg(worst) < 5.0);
}

// ---------------------------------------------------------------------------------------------
// Failure modes

fn base(seed: u64) -> SynthOptions {
    SynthOptions::new(seed, pip())
}

#[test]
fn one_pose_is_too_little_motion() {
    let mut o = base(20_000);
    o.range_rad = 0.0;
    o.wander_rad = 0.0;
    for noise in [0.0, 1.0, 3.0] {
        o.orientation_noise_rad = f64::to_radians(noise);
        let err = identify_axis(&orientation_recording(&o), &options()).unwrap_err();
        assert!(
            matches!(err, CalibrationError::TooLittleMotion { .. }),
            "noise {noise}: {err:?}"
        );
        println!("one pose, noise {noise} deg: {err}");
    }
}

#[test]
fn three_degrees_of_motion_is_too_little() {
    let mut o = base(20_100);
    o.range_rad = 3f64.to_radians();
    let err = identify_axis(&orientation_recording(&o), &options()).unwrap_err();
    println!("3 deg of motion: {err}");
    match err {
        CalibrationError::TooLittleMotion { range_deg, min_deg } => {
            assert!(range_deg < min_deg);
            assert_eq!(min_deg, MIN_RANGE_RAD.to_degrees());
        }
        other => panic!("{other:?}"),
    }
    assert!(err.to_string().contains("too little motion"));
}

#[test]
fn rotation_about_two_axes_is_not_a_hinge() {
    let mut o = base(20_200);
    o.second_axis = Some((Vector3::z_axis(), 40f64.to_radians()));
    let err = identify_axis(&orientation_recording(&o), &options()).unwrap_err();
    println!("two axes: {err}");
    assert!(matches!(err, CalibrationError::NotAHinge { .. }), "{err:?}");
    // A small second component (conjoint rotation) is still a hinge.
    o.second_axis = Some((Vector3::z_axis(), 3f64.to_radians()));
    assert!(identify_axis(&orientation_recording(&o), &options()).is_ok());
}

#[test]
fn time_going_backwards_is_an_input_error() {
    let mut rec = orientation_recording(&base(20_300));
    rec.timestamps_s[500] = rec.timestamps_s[498];
    let err = identify_axis(&rec, &options()).unwrap_err();
    println!("time backwards: {err}");
    assert!(
        matches!(
            err,
            CalibrationError::Input {
                field: T_S_ORIENTATIONS,
                ..
            }
        ),
        "{err:?}"
    );
    rec.timestamps_s[500] = f64::NAN;
    assert!(matches!(
        identify_axis(&rec, &options()),
        Err(CalibrationError::Input {
            field: T_S_ORIENTATIONS,
            ..
        })
    ));
}

#[test]
fn mismatched_sample_counts_and_too_few_samples_are_input_errors() {
    let mut rec = orientation_recording(&base(20_400));
    rec.distal.pop();
    let err = identify_axis(&rec, &options()).unwrap_err();
    println!("mismatched counts: {err}");
    assert!(
        matches!(
            err,
            CalibrationError::Input {
                field: "chunks[].orientations[].distal",
                ..
            }
        ),
        "{err:?}"
    );
    let mut short = orientation_recording(&base(20_401));
    short.timestamps_s.truncate(10);
    short.proximal.truncate(10);
    short.distal.truncate(10);
    assert!(matches!(
        identify_axis(&short, &options()),
        Err(CalibrationError::Input {
            field: T_S_ORIENTATIONS,
            ..
        })
    ));
    let mut raw = raw_recording(&base(20_402), &raw_options());
    raw.proximal.accel_m_s2.pop();
    assert!(matches!(
        identify_axis_raw(&raw, &options()),
        Err(CalibrationError::Input {
            field: "chunks[].raw[].proximal.accel_m_s2",
            ..
        })
    ));
}

#[test]
fn non_unit_quaternion_is_refused_and_near_unit_normalised() {
    let err = unit_quaternion("proximal", 1.01, 0.0, 0.0, 0.0).unwrap_err();
    println!("non-unit quaternion: {err}");
    assert!(matches!(err, CalibrationError::Input { field: "proximal", .. }));
    let q = unit_quaternion("proximal", 0.0, 0.9995, 0.0, 0.0).unwrap();
    assert!((q.coords.norm() - 1.0).abs() < 1e-15);
    // A non-unit UnitQuaternion smuggled in unchecked is refused by identify too.
    let mut rec = orientation_recording(&base(20_500));
    rec.proximal[3] = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(1.1, 0.0, 0.0, 0.0));
    assert!(matches!(
        identify_axis(&rec, &options()),
        Err(CalibrationError::Input {
            field: "chunks[].orientations[].proximal",
            ..
        })
    ));
}

#[test]
fn moving_or_short_static_start_is_refused() {
    // The joint already moves 0.5 s into a 1 s "static" stretch.
    let mut o = base(20_600);
    o.static_s = 0.5;
    let err = identify_axis(&orientation_recording(&o), &options()).unwrap_err();
    println!("moving static start: {err}");
    assert!(matches!(err, CalibrationError::NoStaticStart { .. }), "{err:?}");
    // A recording shorter than the static stretch.
    let mut o = base(20_601);
    o.samples = 80;
    let err = identify_axis(&orientation_recording(&o), &options()).unwrap_err();
    assert!(matches!(err, CalibrationError::NoStaticStart { .. }), "{err:?}");
    // A static stretch shorter than the minimum is malformed.
    let opts = IdentifyOptions {
        static_s: 0.2,
        ..options()
    };
    assert!(matches!(
        identify_axis(&orientation_recording(&base(20_602)), &opts),
        Err(CalibrationError::Input {
            field: "options.static_s",
            ..
        })
    ));
}

#[test]
fn reported_figures_are_consistent() {
    let mut o = base(20_700);
    o.orientation_noise_rad = 0.5f64.to_radians();
    let rec = orientation_recording(&o);
    let est: AxisEstimate = identify_axis(&rec, &options()).unwrap();
    assert_eq!(est.samples_used + est.samples_dropped, est.trajectory.len());
    assert_eq!(
        est.trajectory.len(),
        rec.timestamps_s.iter().filter(|&&t| t > 1.0 + 1e-9).count()
    );
    assert_eq!(est.quality, Quality::Good);
    // The trajectory follows the true joint angle.
    let truth = handmodel::calibration::synth::joint_angles(&o);
    let offset = truth.len() - est.trajectory.len();
    let worst = est
        .trajectory
        .iter()
        .zip(&truth[offset..])
        .map(|((_, a), b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(deg(worst) < 3.0, "{}", deg(worst));
    assert!(deg(est.angle_min_rad).abs() < 2.0 && (deg(est.angle_max_rad) - 60.0).abs() < 2.0);
    assert!(est.axis.dot(&Vector3::x()) > 0.0);
}

// ---------------------------------------------------------------------------------------------
// Log map

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 512,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// exp(log(R)) = R, and the angle is accurate to 1e-9 from 1e-8 rad up to pi - 1e-8.
    #[test]
    fn log_map_inverts_exp_near_zero_and_pi(
        axis in (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0),
        angle in prop_oneof![
            1e-8f64..1e-6,
            1e-6f64..3.1,
            (std::f64::consts::PI - 1e-3)..(std::f64::consts::PI - 1e-8),
        ],
    ) {
        let a = Vector3::new(axis.0, axis.1, axis.2);
        prop_assume!(a.norm() > 1e-3);
        let w = a.normalize() * angle;
        let r = Rotation3::new(w);
        let back = log_rotation(r.matrix());
        prop_assert!((back.norm() - angle).abs() <= 1e-9, "matrix: {} vs {angle}", back.norm());
        prop_assert!((Rotation3::new(back).matrix() - r.matrix()).amax() <= 1e-12);
        let q = UnitQuaternion::from_scaled_axis(w);
        let back_q = log_quaternion(&q);
        prop_assert!((back_q.norm() - angle).abs() <= 1e-9, "quaternion: {} vs {angle}", back_q.norm());
        prop_assert!(UnitQuaternion::from_scaled_axis(back_q).angle_to(&q) <= 1e-12);
        prop_assert!((back_q - w).norm() <= 1e-9);
    }
}

#[test]
fn log_map_at_the_extremes() {
    for angle in [1e-8, std::f64::consts::PI - 1e-8] {
        let w = Vector3::new(0.3, -0.4, 0.866).normalize() * angle;
        let r = log_rotation(Rotation3::new(w).matrix());
        assert!((r.norm() - angle).abs() <= 1e-9);
        // The paper's eq. (8) loses it at small angles.
        let trace = Rotation3::new(w).matrix().trace();
        let acos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
        println!("angle {angle:e}: log map {:e}, acos((tr R - 1)/2) {acos:e}", r.norm());
    }
}

// ---------------------------------------------------------------------------------------------
// Seed 002, figure 6

/// Out-of-plane extent (m) of the fingertip workspace: PIP axis through the origin, DIP axis
/// through (0, l2, 0), tip at (0, l2 + l3, 0); PIP 0-101 deg, DIP 0-73 deg in 1 deg steps.
fn out_of_plane_extent(pip: Vector3<f64>, dip: Vector3<f64>) -> f64 {
    let (l2, l3) = (0.02316, 0.01583);
    let frame = |y: f64| Frame::from_parts(Translation3::new(0.0, y, 0.0), Rotation3::identity());
    let chain = Chain::from_neutral(
        &[frame(0.0), frame(l2)],
        &[pip.normalize(), dip.normalize()],
        frame(l2 + l3),
    );
    let mut points = Vec::new();
    for a in 0..=101 {
        for b in 0..=73 {
            let mut theta = [0.0; MAX_CHAIN];
            theta[0] = f64::from(a).to_radians();
            theta[1] = f64::from(b).to_radians();
            points.push(chain.tip_position(&theta));
        }
    }
    let centroid = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let cov = points
        .iter()
        .map(|p| (p - centroid) * (p - centroid).transpose())
        .sum::<nalgebra::Matrix3<f64>>();
    let eig = cov.symmetric_eigen();
    let normal = eig.eigenvectors.column(eig.eigenvalues.imin()).into_owned();
    let d: Vec<f64> = points.iter().map(|p| (p - centroid).dot(&normal)).collect();
    d.iter().copied().fold(f64::NEG_INFINITY, f64::max) - d.iter().copied().fold(f64::INFINITY, f64::min)
}

#[test]
fn figure_6_fingertip_workspace_leaves_the_plane() {
    let identified = out_of_plane_extent(Vector3::new(0.998, 0.024, 0.061), Vector3::new(0.955, 0.231, 0.184));
    let parallel = out_of_plane_extent(Vector3::x(), Vector3::x());
    println!(
        "figure 6: out-of-plane extent {:.4} mm with the identified axes, {parallel:e} m with parallel axes",
        identified * 1e3
    );
    assert!((identified * 1e3 - 1.05).abs() <= 0.05, "{} mm", identified * 1e3);
    assert!(parallel < 1e-9);
}

// ---------------------------------------------------------------------------------------------
// Seeded subsets of the accuracy campaigns (`handmodel::calibration::accuracy`; the full runs:
// `cargo bench --bench calibration_accuracy`). Recordings of 10,000 samples at 100 Hz, 1 s
// static start, 3 flexion cycles over 60 deg.

const SUBSET: u64 = 6;

fn spreads(trials: &[Trial]) -> Vec<f64> {
    trials.iter().map(|t| t.spread_max_rad).collect()
}

/// Spread over 10 deg windows: a migrating axis' spread matches the noise-free computation; a
/// fixed axis' spread is small at sigma 1 deg and within its own noise bound at sigma 3 deg.
#[test]
fn spread_over_windows_measures_migration_not_noise() {
    let (migrating, differences) = accuracy::migrating_spread(0..SUBSET);
    for (t, d) in migrating.iter().zip(&differences) {
        println!(
            "migrating +-3.5 deg, sigma 0.5 deg, seed {}: spread {:.2} deg, |diff to noise-free| {:.2} deg",
            t.seed,
            deg(t.spread_max_rad),
            deg(*d)
        );
        assert!(deg(*d) <= 1.0, "seed {}: {:.2} deg", t.seed, deg(*d));
        assert!(deg(t.spread_max_rad) >= 2.0, "seed {}: migration seen", t.seed);
    }
    let fixed_1 = accuracy::fixed_axis(1000..1000 + SUBSET, 1f64.to_radians());
    let (median, _) = stats(spreads(&fixed_1));
    println!("fixed axis, sigma 1 deg: spread median {:.3} deg", deg(median));
    assert!(deg(median) <= 1.0);
    let fixed_3 = accuracy::fixed_axis(2000..2000 + SUBSET, 3f64.to_radians());
    for t in &fixed_3 {
        println!(
            "fixed axis, sigma 3 deg, seed {}: spread {:.2} deg, noise bound {:.2} deg",
            t.seed,
            deg(t.spread_max_rad),
            deg(t.spread_noise_95_rad)
        );
        assert!(t.spread_max_rad <= t.spread_noise_95_rad, "seed {}", t.seed);
    }
}

/// The robust range: both ends near the true 0 and 60 deg despite the noise.
#[test]
fn robust_range_ends_are_the_true_ones() {
    for (sigma, limit, seed0) in [(1.0, 1.0, 1000), (3.0, 2.0, 2000)] {
        let trials = accuracy::fixed_axis(seed0..seed0 + SUBSET, f64::to_radians(sigma));
        let (lo, _) = stats(trials.iter().map(|t| deg(t.angle_min_rad).abs()).collect());
        let (hi, _) = stats(trials.iter().map(|t| (deg(t.angle_max_rad) - 60.0).abs()).collect());
        println!("sigma {sigma} deg: median |min| {lo:.2} deg, median |max - 60| {hi:.2} deg");
        assert!(lo <= limit && hi <= limit, "sigma {sigma}: {lo:.2} / {hi:.2}");
    }
}

/// A relative heading drift of 3 deg over the recording (6-axis filters) is found and removed.
#[test]
fn heading_drift_of_3_deg_is_removed() {
    let trials = accuracy::drifting(3000..3000 + SUBSET, 1f64.to_radians(), 3f64.to_radians());
    let (median, p95) = stats(trials.iter().map(|t| deg(t.error_rad)).collect());
    println!("heading drift 3 deg: axis error median {median:.3} deg, p95 {p95:.3} deg");
    assert!(median <= 1.0);
}

/// Raw recordings at both MEMS noise levels: the gyro-only estimate lands within 3 deg, GOOD
/// never hides an error above 3 deg, an axis within 1.5 deg is not POOR, and the bound covers.
#[test]
fn raw_gyro_only_tails_and_verdict() {
    for (level, seed0) in [(accuracy::GOOD_MEMS, 10_000u64), (accuracy::TYPICAL_MEMS, 20_000u64)] {
        let trials = accuracy::raw_trials(seed0..seed0 + 4, &accuracy::raw_options(&level));
        for t in &trials {
            let gyro = deg(t.gyro_error_rad.expect("gyro estimate"));
            println!(
                "{}, seed {}: axis error {:.2} deg, bound {:.2} deg, {:?}; gyro-only error {gyro:.2} deg",
                level.name,
                t.seed,
                deg(t.error_rad),
                deg(t.uncertainty_95_rad),
                t.quality
            );
            assert!(gyro <= 3.0, "seed {}", t.seed);
            assert!(
                !(t.quality == Quality::Good && deg(t.error_rad) > 3.0),
                "seed {}",
                t.seed
            );
            assert!(
                !(t.quality == Quality::Poor && deg(t.error_rad) <= 1.5),
                "seed {}",
                t.seed
            );
            assert!(t.error_rad < t.uncertainty_95_rad, "seed {}", t.seed);
        }
    }
}

/// The uncertainty bound over orientation trials: true error below it, and not merely large.
#[test]
fn axis_uncertainty_covers_the_true_error() {
    let n = 10;
    let mut trials = accuracy::migrating_spread(100..100 + n).0;
    trials.extend(accuracy::fixed_axis(1100..1100 + n, 1f64.to_radians()));
    trials.extend(accuracy::fixed_axis(2100..2100 + n, 3f64.to_radians()));
    for t in &trials {
        println!(
            "seed {}: error {:.3} deg, bound {:.3} deg, {:?}",
            t.seed,
            deg(t.error_rad),
            deg(t.uncertainty_95_rad),
            t.quality
        );
    }
    let (covered, median_bound, p95) = accuracy::coverage(&trials);
    println!(
        "coverage {:.0} %, median bound {:.3} deg, p95 error {:.3} deg",
        covered * 100.0,
        deg(median_bound),
        deg(p95)
    );
    assert!(covered >= 0.9, "{covered}");
    assert!(median_bound <= 2.0 * p95, "{median_bound} vs {p95}");
    for t in &trials {
        assert_eq!(
            t.quality,
            handmodel::calibration::quality::verdict(t.uncertainty_95_rad),
            "the verdict is the bound's"
        );
    }
}

/// Magnetometers (field 60 deg dip, noise 0.01, hard iron 0.1) are used only when the heading is
/// unobservable without them, so with a moving hand they change nothing.
#[test]
fn magnetometers_do_not_make_it_worse() {
    let seeds = 30_000..30_000 + 4;
    let level = accuracy::TYPICAL_MEMS;
    let without = accuracy::raw_trials(seeds.clone(), &accuracy::raw_options(&level));
    let with = accuracy::raw_trials(seeds, &accuracy::magnetometer(&level));
    for (a, b) in without.iter().zip(&with) {
        println!(
            "seed {}: {:.3} deg without, {:.3} deg with magnetometers",
            a.seed,
            deg(a.error_rad),
            deg(b.error_rad)
        );
        assert!(b.error_rad <= 1.05 * a.error_rad);
    }
}

/// A gyroscope sent in deg/s is refused as implausible units naming the field, not as an
/// unobservable heading.
#[test]
fn gyro_in_deg_per_s_is_implausible_units() {
    let o = accuracy::recording_options(40_000, 0.0);
    let mut rec = raw_recording(&o, &raw_options());
    for g in &mut rec.distal.gyro_rad_s {
        *g *= 180.0 / std::f64::consts::PI;
    }
    let err = identify_axis_raw(&rec, &options()).unwrap_err();
    println!("deg/s: {err}");
    assert!(
        matches!(
            err,
            CalibrationError::UnitsImplausible {
                field: "chunks[].raw[].distal.gyro_rad_s",
                ..
            }
        ),
        "{err:?}"
    );
}

/// An axis 60 deg from the default, and swapped sensors (the range mirrored beyond PIP's
/// -7.5 deg), are named concerns; a reference pose flexed by 70 deg makes the mirrored range
/// plausible again.
#[test]
fn implausible_axis_and_swapped_sensors_are_concerns() {
    let pip_limits = Some((-7.5f64.to_radians(), 110f64.to_radians()));
    let opts = IdentifyOptions {
        anatomical_limits_rad: pip_limits,
        ..options()
    };
    let tilted = Unit::new_normalize(Vector3::new(60f64.to_radians().cos(), 60f64.to_radians().sin(), 0.0));
    let est = identify_axis(&orientation_recording(&SynthOptions::new(41_000, tilted)), &opts).unwrap();
    println!("60 deg axis: {:?}", est.concerns);
    assert!(est.concerns.iter().any(|c| c.kind == ConcernKind::AxisFarFromDefault));
    assert!(
        identify_axis(&orientation_recording(&SynthOptions::new(41_001, pip())), &opts)
            .unwrap()
            .concerns
            .is_empty()
    );
    let mut swapped = orientation_recording(&SynthOptions::new(41_002, pip()));
    std::mem::swap(&mut swapped.proximal, &mut swapped.distal);
    let est = identify_axis(&swapped, &opts).unwrap();
    println!(
        "swapped: range {:.1}..{:.1} deg, {:?}",
        deg(est.angle_min_rad),
        deg(est.angle_max_rad),
        est.concerns
    );
    let c = est
        .concerns
        .iter()
        .find(|c| c.kind == ConcernKind::RangeBeyondLimits)
        .expect("range concern");
    assert!(c.message.contains("swapped"));
    let flexed = IdentifyOptions {
        reference_angle_rad: Some(70f64.to_radians()),
        ..opts
    };
    assert!(
        identify_axis(&swapped, &flexed)
            .unwrap()
            .concerns
            .iter()
            .all(|c| c.kind != ConcernKind::RangeBeyondLimits)
    );
}

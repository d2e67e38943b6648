//! Accuracy of the axis identification on synthetic recordings with a known axis (truth = the
//! axes Zhu et al. identified, seed 002), its failure modes, the log map, and seed 002's figure 6.
//! Every accuracy test runs 50 seeded trials per axis and prints the median and 95th percentile
//! of the axis error (`cargo test --test calibration_accuracy -- --nocapture`).

use handmodel::calibration::identify::{
    AxisEstimate, CalibrationError, IdentifyOptions, MIN_RANGE_RAD, Quality, identify_axis, identify_axis_raw,
    madgwick_orientations, unit_quaternion,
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

/// Spread max = the largest angle between the mean axis and the instantaneous axis at a joint
/// angle (the angle-weighted mean axis of the samples in each 5 deg bin). The synthetic wobble
/// tilts every finite rotation's axis by 3.5 deg sin(2 pi theta / range): its true spread about the
/// true axis is 3.5 deg.
#[test]
fn wobble_of_3_5_deg_is_reported_as_spread() {
    let wobble: f64 = 3.5;
    for (name, truth, seed) in [("PIP", pip(), 8000), ("DIP", dip(), 9000)] {
        let mut max_err = Vec::new();
        let mut axis_err = Vec::new();
        let mut rms = Vec::new();
        for k in 0..TRIALS {
            let mut o = SynthOptions::new(seed + k, truth);
            o.wobble_rad = wobble.to_radians();
            o.orientation_noise_rad = 0.5f64.to_radians();
            let est = identify_axis(&orientation_recording(&o), &options()).unwrap();
            let spread = deg(est.spread_max_rad);
            assert!(
                (spread - wobble).abs() <= 1.0,
                "{name} seed {}: spread max {spread:.2} deg for a {wobble} deg wobble",
                seed + k
            );
            assert!(est.spread_rms_rad <= est.spread_max_rad);
            max_err.push((spread - wobble).abs());
            axis_err.push(deg(angle(&est.axis, &truth)));
            rms.push(deg(est.spread_rms_rad));
            // Without the wobble the same recording's spread is small.
            o.wobble_rad = 0.0;
            let still = identify_axis(&orientation_recording(&o), &options()).unwrap();
            assert!(deg(still.spread_max_rad) < 1.5, "{}", deg(still.spread_max_rad));
        }
        let (m, p) = stats(max_err);
        let (rm, _) = stats(rms);
        let (am, ap) = stats(axis_err);
        println!(
            "wobble +/-{wobble} deg, sigma 0.5 deg, {name}: |spread max - {wobble}| median {m:.2} deg, p95 {p:.2} deg; spread rms median {rm:.2} deg; axis error median {am:.2} deg, p95 {ap:.2} deg"
        );
        // At the standard 1 deg noise it holds for 95 % of the trials.
        let at_1_deg: Vec<f64> = (0..TRIALS)
            .map(|k| {
                let mut o = SynthOptions::new(seed + 500 + k, truth);
                o.wobble_rad = wobble.to_radians();
                let est = identify_axis(&orientation_recording(&o), &options()).unwrap();
                (deg(est.spread_max_rad) - wobble).abs()
            })
            .collect();
        let (m1, p1) = stats(at_1_deg);
        println!(
            "wobble +/-{wobble} deg, sigma 1 deg, {name}: |spread max - {wobble}| median {m1:.2} deg, p95 {p1:.2} deg"
        );
        assert!(p1 <= 1.0, "{name}: sigma 1 deg, |spread max - wobble| p95 {p1:.2} deg");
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
                field: "timestamps_s",
                ..
            }
        ),
        "{err:?}"
    );
    rec.timestamps_s[500] = f64::NAN;
    assert!(matches!(
        identify_axis(&rec, &options()),
        Err(CalibrationError::Input {
            field: "timestamps_s",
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
        matches!(err, CalibrationError::Input { field: "distal", .. }),
        "{err:?}"
    );
    let mut short = orientation_recording(&base(20_401));
    short.timestamps_s.truncate(10);
    short.proximal.truncate(10);
    short.distal.truncate(10);
    assert!(matches!(
        identify_axis(&short, &options()),
        Err(CalibrationError::Input {
            field: "timestamps_s",
            ..
        })
    ));
    let mut raw = raw_recording(&base(20_402), &raw_options());
    raw.proximal.accel_m_s2.pop();
    assert!(matches!(
        identify_axis_raw(&raw, &options()),
        Err(CalibrationError::Input {
            field: "proximal.accel_m_s2",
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
        Err(CalibrationError::Input { field: "proximal", .. })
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
        Err(CalibrationError::Input { field: "static_s", .. })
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

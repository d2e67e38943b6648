//! Progress metrics (src/progress): smoothness reference vectors, TAM/Strickland, trends.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use handmodel::progress::{
    JointArc, SECONDS_PER_WEEK, SparcParams, StricklandGrade, TamGrade, dimensionless_jerk, joint_range, ldlj,
    movement_smoothness, resample_uniform, sparc, strickland, tam, tam_deg, tam_grade, weekly_trend,
};
use proptest::prelude::*;

const FS: f64 = 100.0;

fn grid() -> Vec<f64> {
    (0..200).map(|i| -1.0 + i as f64 * 0.01).collect()
}

fn single() -> Vec<f64> {
    grid().iter().map(|t| (-5.0 * t * t).exp()).collect()
}

fn double() -> Vec<f64> {
    grid()
        .iter()
        .map(|t| (-5.0 * (t - 0.4).powi(2) / 0.1).exp() + (-5.0 * (t + 0.4).powi(2) / 0.1).exp())
        .collect()
}

fn close(name: &str, got: f64, want: f64) {
    println!("{name}: got {got:.6}, reference {want}");
    assert!((got - want).abs() < 1e-4, "{name}: got {got}, want {want}");
}

#[test]
fn sparc_reference_vectors() {
    close("SPARC single", sparc(&single(), FS, SparcParams::default()), -1.41403);
    close("SPARC double", sparc(&double(), FS, SparcParams::default()), -3.4614);
}

#[test]
fn ldlj_reference_vectors() {
    close(
        "dimensionless jerk single",
        dimensionless_jerk(&single(), FS),
        -335.74684,
    );
    close("LDLJ single", ldlj(&single(), FS), -5.81636);
    close("LDLJ double", ldlj(&double(), FS), -9.9609);
}

#[test]
fn smoothness_after_resampling_a_uniform_profile_is_unchanged() {
    let t: Vec<f64> = (0..200).map(|i| i as f64 * 0.01).collect();
    let m = movement_smoothness(&t, &single()).unwrap();
    close("SPARC via movement_smoothness", m.sparc, -1.41403);
    close("LDLJ via movement_smoothness", m.ldlj, -5.81636);
}

#[test]
fn resample_interpolates_linearly() {
    let r = resample_uniform(&[0.0, 0.1, 0.3], &[0.0, 1.0, 3.0], 20.0).unwrap();
    assert_eq!(r.t.len(), 7);
    for (t, v) in r.t.iter().zip(&r.v) {
        assert!((v - 10.0 * t).abs() < 1e-12, "{t} {v}");
    }
    assert!(resample_uniform(&[0.0, 0.0], &[1.0, 2.0], 100.0).is_err());
    assert!(resample_uniform(&[0.0, 1.0], &[1.0], 100.0).is_err());
}

fn arc(flex_deg: f64, deficit_deg: f64) -> JointArc {
    JointArc {
        flexion: flex_deg.to_radians(),
        extension_deficit: deficit_deg.to_radians(),
    }
}

#[test]
fn tam_known_answers() {
    // Normal finger: 85 + 110 + 65 = 260 deg, excellent.
    let normal = tam(arc(85.0, 0.0), arc(110.0, 0.0), arc(65.0, 0.0));
    assert!((normal.tam_deg - 260.0).abs() < 1e-9);
    assert!((normal.percent_of_normal - 100.0).abs() < 1e-9);
    assert_eq!(normal.grade, TamGrade::Excellent);

    // (80 + 90 + 50) - (0 + 15 + 10) = 195 deg = 75 %: good.
    let good = tam(arc(80.0, 0.0), arc(90.0, 15.0), arc(50.0, 10.0));
    assert!((good.tam_deg - 195.0).abs() < 1e-9);
    assert!((good.percent_of_normal - 75.0).abs() < 1e-9);
    assert_eq!(good.grade, TamGrade::Good);

    // (70 + 60 + 30) - (10 + 20 + 0) = 130 deg = 50 %: fair.
    let fair = tam(arc(70.0, 10.0), arc(60.0, 20.0), arc(30.0, 0.0));
    assert!((fair.tam_deg - 130.0).abs() < 1e-9);
    assert_eq!(fair.grade, TamGrade::Fair);

    // (50 + 40 + 20) - (10 + 30 + 0) = 70 deg: poor. Hyperextension (negative deficit) not credited.
    assert!((tam_deg(arc(50.0, 10.0), arc(40.0, 30.0), arc(20.0, -15.0)) - 70.0).abs() < 1e-9);
    assert_eq!(
        tam(arc(50.0, 10.0), arc(40.0, 30.0), arc(20.0, -15.0)).grade,
        TamGrade::Poor
    );

    assert_eq!(tam_grade(99.9), TamGrade::Good);
    assert_eq!(tam_grade(74.9), TamGrade::Fair);
    assert_eq!(tam_grade(49.9), TamGrade::Poor);
}

#[test]
fn strickland_known_answers() {
    let s = strickland(arc(110.0, 0.0), arc(65.0, 0.0));
    assert!((s.percent - 100.0).abs() < 1e-9);
    assert_eq!(s.grade, StricklandGrade::Excellent);
    // (90 - 20) + (60 - 5) = 125 deg = 71.43 %: good.
    let s = strickland(arc(90.0, 20.0), arc(60.0, 5.0));
    assert!((s.active_deg - 125.0).abs() < 1e-9);
    assert!((s.percent - 100.0 * 125.0 / 175.0).abs() < 1e-9);
    assert_eq!(s.grade, StricklandGrade::Good);
    assert_eq!(strickland(arc(60.0, 0.0), arc(40.0, 0.0)).grade, StricklandGrade::Fair);
    assert_eq!(strickland(arc(50.0, 10.0), arc(30.0, 0.0)).grade, StricklandGrade::Poor);
}

#[test]
fn joint_range_of_a_sine() {
    // theta = 0.5 + 0.4 sin(2 pi t), peak speed 0.8 pi rad/s.
    let t: Vec<f64> = (0..=1000).map(|i| i as f64 * 0.001).collect();
    let theta: Vec<f64> = t
        .iter()
        .map(|t| 0.5 + 0.4 * (2.0 * std::f64::consts::PI * t).sin())
        .collect();
    let r = joint_range(&t, &theta).unwrap();
    assert!((r.min - 0.1).abs() < 1e-6 && (r.max - 0.9).abs() < 1e-6 && (r.range - 0.8).abs() < 1e-6);
    assert!(
        (r.peak_speed - 0.8 * std::f64::consts::PI).abs() < 1e-4,
        "{}",
        r.peak_speed
    );
    let a = r.arc();
    assert!((a.flexion - 0.9).abs() < 1e-6 && (a.extension_deficit - 0.1).abs() < 1e-6);
    assert!(joint_range(&[], &[]).is_err());
    assert_eq!(joint_range(&[0.0], &[0.3]).unwrap().peak_speed, 0.0);
}

#[test]
fn trend_of_a_linear_series_is_its_slope() {
    let t: Vec<f64> = (0..10).map(|i| 1.7e9 + i as f64 * 3.5 * 86400.0).collect();
    let v: Vec<f64> = t.iter().map(|t| 120.0 + 4.0 * (t - 1.7e9) / SECONDS_PER_WEEK).collect();
    let tr = weekly_trend(&t, &v).unwrap();
    assert!((tr.slope_per_week - 4.0).abs() < 1e-9, "{tr:?}");
    assert!(tr.std_error < 1e-6, "{tr:?}");
}

#[test]
fn trend_of_a_flat_noisy_series_is_zero_within_two_standard_errors() {
    // Deterministic pseudo-random noise (LCG), uniform in [-5, 5].
    let mut state: u64 = 0x2545_f491_4f6c_dd1d;
    let mut noise = || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 10.0
    };
    let t: Vec<f64> = (0..40).map(|i| i as f64 * 86400.0 * 2.0).collect();
    let v: Vec<f64> = t.iter().map(|_| 200.0 + noise()).collect();
    let tr = weekly_trend(&t, &v).unwrap();
    println!("flat noisy trend: {tr:?}");
    assert!(tr.std_error > 0.0);
    assert!(tr.slope_per_week.abs() <= 2.0 * tr.std_error, "{tr:?}");
    assert!(weekly_trend(&[0.0], &[1.0]).is_err());
    assert!(
        weekly_trend(&[0.0, SECONDS_PER_WEEK], &[1.0, 3.0])
            .unwrap()
            .std_error
            .is_nan()
    );
}

proptest! {
    #[test]
    fn sparc_is_non_positive_and_scale_invariant(
        v in prop::collection::vec(0.0f64..10.0, 8..300),
        scale in 0.01f64..100.0,
    ) {
        prop_assume!(v.iter().any(|&x| x > 1e-3));
        let s = sparc(&v, FS, SparcParams::default());
        prop_assert!(s <= 0.0, "sparc {s}");
        let scaled: Vec<f64> = v.iter().map(|x| x * scale).collect();
        let s2 = sparc(&scaled, FS, SparcParams::default());
        prop_assert!((s - s2).abs() < 1e-9 * (1.0 + s.abs()), "{s} vs {s2}");
    }
}

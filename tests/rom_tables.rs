//! The dependent ranges of motion of the paper's Tables 1-3 (seed 000), reproduced from the
//! couplings and the modality bounds; effective coordinate bounds and the limit behind each;
//! range checks, clamping; and every builder validation error that can be triggered.
//!
//! The paper's equations are authoritative where its tables round K: thumb IP in the circular
//! grasp is K = 5/4 (Table 1 prints 1.5 next to the range 0..81.25 that 5/4 gives), prismatic
//! PIP/DIP are K = 2/3 and 1/3 (printed 0.6 / 0.3 with bounds -6.6 / -3.3, i.e. -20/3 and -10/3
//! truncated).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use std::panic::{AssertUnwindSafe, catch_unwind};

use handmodel::kinematics::model::default_local_axis;
use handmodel::kinematics::{
    BoundSide, CoordinateError, Coupling, CouplingError, CouplingSet, Finger, HandModel, HandModelBuilder, JointId,
    LimitKind, LimitSource, Modality, ModelError, RomError, RomViolation,
};

use JointId::*;

const EPS_DEG: f64 = 1e-9;

fn deg(x: f64) -> f64 {
    x.to_radians()
}

/// `joint_range` of `joint` in `modality`, in degrees.
fn range_deg(model: &HandModel, modality: Modality, joint: JointId) -> (f64, f64) {
    let (lo, hi) = model.modality(modality).joint_range(joint);
    (lo.to_degrees(), hi.to_degrees())
}

#[track_caller]
fn assert_range(model: &HandModel, modality: Modality, joint: JointId, expected: (f64, f64)) {
    let got = range_deg(model, modality, joint);
    assert!(
        (got.0 - expected.0).abs() < EPS_DEG && (got.1 - expected.1).abs() < EPS_DEG,
        "{modality} {joint}: range {got:?} deg, expected {expected:?} deg"
    );
}

/// The printed value, to the number of decimals the paper (or the brief) prints.
#[track_caller]
fn assert_rounds_to(value: f64, printed: f64, decimals: i32) {
    let half_ulp = 0.5 * 10f64.powi(-decimals);
    assert!(
        (value - printed).abs() <= half_ulp + 1e-12,
        "{value} does not round to {printed}"
    );
}

fn source(kind: LimitKind, joint: JointId) -> LimitSource {
    LimitSource { kind, joint }
}

/// Builds and expects a specific error; a panic inside `build` fails the test with its own message.
#[track_caller]
fn build_err(builder: HandModelBuilder) -> ModelError {
    match catch_unwind(AssertUnwindSafe(|| builder.build())) {
        Ok(Ok(_)) => panic!("the builder accepted an invalid model"),
        Ok(Err(e)) => {
            assert!(!e.to_string().is_empty());
            e
        }
        Err(_) => panic!("HandModelBuilder::build panicked instead of returning an error"),
    }
}

#[track_caller]
fn build_ok(builder: HandModelBuilder) -> HandModel {
    match catch_unwind(AssertUnwindSafe(|| builder.build())) {
        Ok(Ok(m)) => m,
        Ok(Err(e)) => panic!("valid model rejected: {e}"),
        Err(_) => panic!("HandModelBuilder::build panicked"),
    }
}

// ---------------------------------------------------------------------------------------------
// Tables 1-3

#[test]
fn table1_circular_grasp() {
    let m = HandModel::default_median_male();
    for f in Finger::LONG {
        let [_, mcp, _, pip, dip] = f.joints() else {
            unreachable!()
        };
        assert_range(&m, Modality::Circular, *mcp, (-10.0, 90.0));
        assert_range(&m, Modality::Circular, *pip, (-7.5, 67.5));
        assert_range(&m, Modality::Circular, *dip, (-5.0, 45.0));
    }
    assert_range(&m, Modality::Circular, ThumbMCP, (0.0, 65.0));
    assert_range(&m, Modality::Circular, ThumbTMC_FE, (-45.0, 26.5));
    // K = 5/4 (eq. 2.3): 0..81.25 as Table 1 prints, not the 97.5 its printed K = 1.5 would give.
    assert_range(&m, Modality::Circular, ThumbIP, (0.0, 81.25));
}

#[test]
fn table1_prismatic_grasp() {
    let m = HandModel::default_median_male();
    for f in [Finger::Index, Finger::Middle] {
        let [_, mcp, _, pip, dip] = f.joints() else {
            unreachable!()
        };
        assert_range(&m, Modality::Prismatic, *mcp, (-10.0, 90.0));
        assert_range(&m, Modality::Prismatic, *pip, (-20.0 / 3.0, 60.0));
        assert_range(&m, Modality::Prismatic, *dip, (-10.0 / 3.0, 30.0));
        let (pip_lo, _) = range_deg(&m, Modality::Prismatic, *pip);
        let (dip_lo, _) = range_deg(&m, Modality::Prismatic, *dip);
        assert_rounds_to(pip_lo, -6.667, 3);
        assert_rounds_to(dip_lo, -3.333, 3);
        // The paper prints -6.6 and -3.3: truncations of the same values.
        assert_eq!((pip_lo * 10.0).trunc() / 10.0, -6.6);
        assert_eq!((dip_lo * 10.0).trunc() / 10.0, -3.3);
    }
    // Eqs. (2.4)-(2.5) hold for ring and little in both grasps.
    for f in [Finger::Ring, Finger::Little] {
        let [_, _, _, pip, dip] = f.joints() else {
            unreachable!()
        };
        assert_range(&m, Modality::Prismatic, *pip, (-7.5, 67.5));
        assert_range(&m, Modality::Prismatic, *dip, (-5.0, 45.0));
    }
    assert_range(&m, Modality::Prismatic, ThumbTMC_FE, (-45.0, 26.5));
    assert_range(&m, Modality::Prismatic, ThumbIP, (0.0, 65.0 * 5.0 / 6.0));
    assert_rounds_to(range_deg(&m, Modality::Prismatic, ThumbIP).1, 54.1667, 4);
}

#[test]
fn table2_abduction_and_table3_palmar_arc_in_both_grasps() {
    let m = HandModel::default_median_male();
    for modality in [Modality::Circular, Modality::Prismatic] {
        assert_range(&m, modality, IndexMCP_AA, (-15.0, 15.0));
        assert_range(&m, modality, MiddleMCP_AA, (-3.0, 3.0));
        assert_range(&m, modality, LittleMCP_AA, (-15.0, 15.0));
        assert_range(&m, modality, RingMCP_AA, (-7.5, 7.5));
        assert_range(&m, modality, LittleCMC, (0.0, 15.0));
        assert_range(&m, modality, RingCMC, (0.0, 10.0));
        assert_range(&m, modality, MiddleCMC, (0.0, 5.0));
        assert_range(&m, modality, IndexCMC, (0.0, 5.0));
    }
}

/// The tables' deficits are the gaps between the anatomical envelope and the grasp's range
/// (Table 1: MCP LBD -20, PIP UBD 25, DIP UBD 35, thumb MCP UBD 10, TMC UBD 3.5; Table 2:
/// deficits 15 / 17 / 10 / 15), and no dependent range leaves the anatomical envelope.
#[test]
fn deficits_are_the_gap_to_the_anatomical_envelope() {
    let m = HandModel::default_median_male();
    let anat = |j: JointId| {
        let (lo, hi) = m.limits().anatomical[j.index()];
        (lo.to_degrees(), hi.to_degrees())
    };
    let deficit = |j: JointId| {
        let (a, r) = (anat(j), range_deg(&m, Modality::Circular, j));
        (a.0 - r.0, a.1 - r.1)
    };
    let close = |x: (f64, f64), lo: Option<f64>, hi: Option<f64>| {
        lo.is_none_or(|v| (x.0 - v).abs() < EPS_DEG) && hi.is_none_or(|v| (x.1 - v).abs() < EPS_DEG)
    };
    assert!(close(deficit(IndexMCP_FE), Some(-20.0), Some(0.0)));
    assert!(close(deficit(IndexPIP), None, Some(25.0)));
    assert!(close(deficit(IndexDIP), None, Some(35.0)));
    assert!(close(deficit(ThumbMCP), Some(0.0), Some(10.0)));
    assert!(close(deficit(ThumbTMC_FE), Some(0.0), Some(3.5)));
    assert!(close(deficit(IndexMCP_AA), Some(-15.0), Some(15.0)));
    assert!(close(deficit(MiddleMCP_AA), Some(-17.0), Some(17.0)));
    assert!(close(deficit(LittleMCP_AA), Some(-10.0), Some(10.0)));
    assert!(close(deficit(RingMCP_AA), Some(-15.0), Some(15.0)));
    for modality in Modality::ALL {
        for j in JointId::ALL {
            let (lo, hi) = m.modality(modality).joint_range(j);
            let (alo, ahi) = m.limits().anatomical[j.index()];
            assert!(lo <= hi, "{modality} {j}");
            assert!(
                lo >= alo - 1e-12 && hi <= ahi + 1e-12,
                "{modality} {j}: [{lo}, {hi}] outside [{alo}, {ahi}]"
            );
        }
    }
}

/// The finger-by-finger exercises (eqs. 2.14-2.17): the exercised finger keeps the grasp's MCP
/// range, its neighbours follow; the index is held at 0 in the middle and ring exercises.
#[test]
fn finger_by_finger_exercise_ranges() {
    let m = HandModel::default_median_male();
    assert_range(&m, Modality::IndexExercise, IndexMCP_FE, (-10.0, 90.0));
    assert_range(&m, Modality::IndexExercise, MiddleMCP_FE, (-2.0, 18.0));
    assert_range(&m, Modality::IndexExercise, MiddlePIP, (-1.5, 13.5));
    assert_range(&m, Modality::MiddleExercise, MiddleMCP_FE, (-10.0, 90.0));
    assert_range(&m, Modality::MiddleExercise, RingMCP_FE, (-20.0 / 3.0, 60.0));
    assert_range(&m, Modality::RingExercise, RingMCP_FE, (-10.0, 90.0));
    assert_range(&m, Modality::RingExercise, MiddleMCP_FE, (-10.0 / 3.0, 30.0));
    assert_range(&m, Modality::RingExercise, LittleMCP_FE, (-40.0 / 9.0, 40.0));
    for modality in [Modality::MiddleExercise, Modality::RingExercise] {
        for j in [IndexMCP_FE, IndexMCP_AA, IndexPIP, IndexDIP, MiddleMCP_AA] {
            assert_eq!(
                m.modality(modality).joint_range(j),
                (0.0, 0.0),
                "{modality} {j} is held at 0"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Effective bounds and their sources

#[test]
fn default_bounds_name_their_limits() {
    let m = HandModel::default_median_male();
    let c = m.modality(Modality::Circular);
    let b = |j: JointId| {
        let i = c.resolved().coordinate_index(j).unwrap();
        let b = c.bounds()[i];
        assert_eq!(b.coordinate, j);
        b
    };
    let aa = b(IndexMCP_AA);
    assert!((aa.lower.value - deg(-15.0)).abs() < 1e-15 && (aa.upper.value - deg(15.0)).abs() < 1e-15);
    assert_eq!(aa.lower.source, source(LimitKind::Modality, IndexMCP_AA));
    assert_eq!(aa.upper.source, source(LimitKind::Modality, IndexMCP_AA));
    let mcp = b(ThumbMCP);
    assert_eq!(mcp.upper.source, source(LimitKind::Modality, ThumbMCP));
    assert_eq!(mcp.lower.value, 0.0);
    assert_eq!(c.coordinates().len(), 9);
    assert_eq!(c.bounds().len(), 9);
    for (k, (b, j)) in c.bounds().iter().zip(c.coordinates()).enumerate() {
        assert_eq!(b.coordinate, *j, "bound {k}");
        assert!(b.lower.value <= b.upper.value);
        assert!((b.centre() - 0.5 * (b.lower.value + b.upper.value)).abs() < 1e-15);
        assert_eq!(c.centre()[k], b.centre());
    }
}

fn patient_with_safe_pip() -> HandModel {
    build_ok(HandModel::builder().safe_limits(IndexPIP, Some((0.0, deg(45.0)))))
}

#[test]
fn safe_limits_pull_back_through_the_coupling() {
    let m = patient_with_safe_pip();
    let safe_pip = source(LimitKind::Safe, IndexPIP);

    let c = m.modality(Modality::Circular);
    let fe = c.bounds()[c.resolved().coordinate_index(IndexMCP_FE).unwrap()];
    assert_eq!(fe.coordinate, IndexMCP_FE);
    assert!(
        (fe.upper.value.to_degrees() - 60.0).abs() < EPS_DEG,
        "45 / 0.75 = 60, got {}",
        fe.upper.value.to_degrees()
    );
    assert_eq!(fe.upper.source, safe_pip);
    assert_eq!(fe.lower.value, 0.0);
    assert_eq!(fe.lower.source, safe_pip);
    assert_range(&m, Modality::Circular, IndexPIP, (0.0, 45.0));
    assert_range(&m, Modality::Circular, IndexDIP, (0.0, 30.0));
    // Other fingers keep the table ranges.
    assert_range(&m, Modality::Circular, MiddlePIP, (-7.5, 67.5));

    // Prismatic: K = 2/3, so the same safe PIP limit allows MCP up to 67.5.
    let p = m.modality(Modality::Prismatic);
    let fe = p.bounds()[p.resolved().coordinate_index(IndexMCP_FE).unwrap()];
    assert!((fe.upper.value.to_degrees() - 67.5).abs() < EPS_DEG);
    assert_eq!(fe.upper.source, safe_pip);
    assert_eq!(fe.lower.source, safe_pip);

    // The model-level joint check uses the safe limit directly.
    let mut theta = c.resolved().joint_angles(&c.centre());
    theta.set(IndexPIP, deg(50.0));
    let v = m.check_joint_angles(&theta).unwrap_err();
    assert_eq!(v.joint, IndexPIP);
    assert_eq!(v.side, BoundSide::Upper);
    assert_eq!(v.limit.source, safe_pip);
    assert_eq!(v.limit.value, deg(45.0));
    m.clamp_joint_angles(&mut theta);
    assert_eq!(theta.get(IndexPIP), deg(45.0));
    assert!(m.check_joint_angles(&theta).is_ok());
}

/// A negative slope swaps the pulled-back bounds and their sources.
#[test]
fn negative_slope_swaps_bounds_and_sources() {
    let mut couplings: Vec<Coupling> = CouplingSet::preset(Modality::Circular).couplings().to_vec();
    for c in &mut couplings {
        if c.child == IndexPIP {
            c.k = -0.5;
        }
    }
    let m = build_ok(
        HandModel::builder()
            .couplings(Modality::Circular, CouplingSet::custom(couplings))
            .safe_limits(IndexPIP, Some((deg(-5.0), deg(80.0)))),
    );
    let c = m.modality(Modality::Circular);
    let fe = c.bounds()[c.resolved().coordinate_index(IndexMCP_FE).unwrap()];
    // PIP in [-5, 80] with PIP = -0.5 MCP: MCP in [-160, 10]; the upper bound comes from the
    // PIP's lower safe limit.
    assert!((fe.upper.value.to_degrees() - 10.0).abs() < EPS_DEG);
    assert_eq!(fe.upper.source, source(LimitKind::Safe, IndexPIP));
    assert!((fe.lower.value.to_degrees() + 10.0).abs() < EPS_DEG);
    assert_range(&m, Modality::Circular, IndexPIP, (-5.0, 5.0));
}

#[test]
fn check_names_the_coordinate_value_and_binding_limit() {
    let m = patient_with_safe_pip();
    let c = m.modality(Modality::Circular);
    let k = c.resolved().coordinate_index(IndexMCP_FE).unwrap();
    let mut q = c.centre();
    assert!(c.check(&q).is_ok());
    assert!(c.joint_angles(&q).is_ok());

    q[k] = deg(70.0);
    let err = c.check(&q).unwrap_err();
    let CoordinateError::OutOfRange(v) = err.clone() else {
        panic!("expected OutOfRange, got {err:?}")
    };
    assert_eq!(v.joint, IndexMCP_FE);
    assert_eq!(v.value, deg(70.0));
    assert_eq!(v.side, BoundSide::Upper);
    assert_eq!(v.limit.source, source(LimitKind::Safe, IndexPIP));
    assert!((v.limit.value.to_degrees() - 60.0).abs() < EPS_DEG);
    let msg = err.to_string();
    for needle in ["IndexMCP_FE", "IndexPIP", "safe", "upper", "70.000", "60.000"] {
        assert!(msg.contains(needle), "message {msg:?} should mention {needle:?}");
    }
    assert_eq!(c.joint_angles(&q), Err(err));

    q[k] = deg(-5.0);
    let CoordinateError::OutOfRange(v) = c.check(&q).unwrap_err() else {
        panic!()
    };
    assert_eq!((v.joint, v.side), (IndexMCP_FE, BoundSide::Lower));
    assert_eq!(v.limit.value, 0.0);
    assert_eq!(v.limit.source, source(LimitKind::Safe, IndexPIP));
    let msg = v.to_string();
    assert!(msg.contains("below") && msg.contains("safe limit of IndexPIP"), "{msg}");

    q[k] = f64::NAN;
    let CoordinateError::OutOfRange(v) = c.check(&q).unwrap_err() else {
        panic!()
    };
    assert_eq!((v.joint, v.side), (IndexMCP_FE, BoundSide::NotFinite));
    assert!(v.to_string().contains("IndexMCP_FE"));

    // A bound set by the modality table names the modality.
    let mut q = c.centre();
    let aa = c.resolved().coordinate_index(IndexMCP_AA).unwrap();
    q[aa] = deg(20.0);
    let CoordinateError::OutOfRange(v) = c.check(&q).unwrap_err() else {
        panic!()
    };
    assert_eq!(v.limit.source, source(LimitKind::Modality, IndexMCP_AA));
    assert!(v.to_string().contains("modality limit of IndexMCP_AA"));

    assert_eq!(
        c.check(&q[..8]),
        Err(CoordinateError::WrongLength {
            modality: Modality::Circular,
            expected: 9,
            got: 8
        })
    );
    assert!(matches!(
        c.joint_angles(&[0.0; 10]),
        Err(CoordinateError::WrongLength { got: 10, .. })
    ));
}

#[test]
fn clamp_brings_q_inside() {
    let m = patient_with_safe_pip();
    for modality in Modality::ALL {
        let c = m.modality(modality);
        let n = c.bounds().len();
        let mut q: Vec<f64> = (0..n)
            .map(|i| match i % 4 {
                0 => 10.0,
                1 => -10.0,
                2 => f64::NAN,
                _ => c.bounds()[i].centre(),
            })
            .collect();
        let before = q.clone();
        assert!(c.check(&q).is_err());
        c.clamp(&mut q);
        assert!(c.check(&q).is_ok(), "{modality}: clamped q {q:?} still outside");
        for (i, b) in c.bounds().iter().enumerate() {
            let expected = match i % 4 {
                0 => b.upper.value,
                1 | 2 => b.lower.value,
                _ => before[i],
            };
            assert_eq!(q[i], expected, "{modality} coordinate {i}");
        }
    }
    let c = m.modality(Modality::Circular);
    let k = c.resolved().coordinate_index(IndexMCP_FE).unwrap();
    let mut q = c.centre();
    q[k] = deg(70.0);
    c.clamp(&mut q);
    assert!((q[k].to_degrees() - 60.0).abs() < EPS_DEG);
    let theta = c.joint_angles(&q).unwrap();
    assert!(m.check_joint_angles(&theta).is_ok());
}

// ---------------------------------------------------------------------------------------------
// Builder validation

#[test]
fn lengths_must_be_finite_and_positive() {
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -0.02] {
        let b = HandModel::builder()
            .finger_lengths(Finger::Ring, [0.06, bad, 0.025, 0.018])
            .unwrap();
        match build_err(b) {
            ModelError::BadLength { field, value } => {
                assert!(field.contains("Ring") && field.contains("L2"), "{field}");
                assert!(value == bad || (value.is_nan() && bad.is_nan()));
            }
            e => panic!("expected BadLength, got {e:?}"),
        }
        // The thumb setter checks at once.
        let e = HandModel::builder()
            .thumb_segment_lengths([0.04, 0.03, bad])
            .unwrap_err();
        assert!(
            matches!(&e, ModelError::BadLength { field, .. } if field.contains("distal")),
            "{e:?}"
        );
    }
    assert!(
        HandModel::builder()
            .thumb_segment_lengths([0.045, 0.031, 0.024])
            .is_ok()
    );
}

#[test]
fn betas_must_be_finite_and_moderate() {
    for bad in [f64::NAN, f64::INFINITY, 2.0, -1.6] {
        let b = HandModel::builder()
            .finger_betas(Finger::Index, [0.0, 0.0, bad, 0.0])
            .unwrap();
        match build_err(b) {
            ModelError::BadAngle { field, .. } => {
                assert!(field.contains("Index") && field.contains("beta3"), "{field}")
            }
            e => panic!("expected BadAngle, got {e:?}"),
        }
    }
}

#[test]
fn palm_scale_must_be_finite_and_positive() {
    for bad in [f64::NAN, 0.0, -1.0, f64::INFINITY] {
        assert!(matches!(
            build_err(HandModel::builder().palm_scale(bad)),
            ModelError::BadScale { .. }
        ));
    }
    build_ok(HandModel::builder().palm_scale(1.1));
}

#[test]
fn the_thumb_is_not_a_long_finger() {
    assert_eq!(
        HandModel::builder()
            .finger_lengths(Finger::Thumb, [0.05, 0.03, 0.02, 0.01])
            .unwrap_err(),
        ModelError::NotALongFinger(Finger::Thumb)
    );
    assert_eq!(
        HandModel::builder().finger_betas(Finger::Thumb, [0.0; 4]).unwrap_err(),
        ModelError::NotALongFinger(Finger::Thumb)
    );
}

#[test]
fn axes_must_be_finite_unit_and_along_the_default() {
    let e = build_err(HandModel::builder().axis_override(IndexPIP, [f64::NAN, 0.0, 1.0]));
    assert_eq!(e, ModelError::AxisNotFinite { joint: IndexPIP });
    let e = build_err(HandModel::builder().axis_override(IndexDIP, [0.0, f64::INFINITY, 1.0]));
    assert_eq!(e, ModelError::AxisNotFinite { joint: IndexDIP });

    for norm in [1.0011, 0.9989, 1.5, 0.0] {
        match build_err(HandModel::builder().axis_override(MiddlePIP, [0.0, 0.0, norm])) {
            ModelError::NonUnitAxis { joint, norm: got } => {
                assert_eq!(joint, MiddlePIP);
                assert!((got - norm).abs() < 1e-12);
            }
            e => panic!("expected NonUnitAxis for norm {norm}, got {e:?}"),
        }
    }
    // Within 1e-3 of unit: accepted and normalised (the paper's own axes have norms 1.00015 and
    // 0.99962).
    for norm in [1.00015, 0.99962] {
        let m = build_ok(HandModel::builder().axis_override(MiddlePIP, [0.0, 0.0, norm]));
        let a = m.axis_override(MiddlePIP).unwrap();
        assert!((a.norm() - 1.0).abs() < 1e-15);
    }

    let e = build_err(HandModel::builder().axis_override(RingDIP, [0.0, 0.0, -1.0]));
    assert!(
        matches!(e, ModelError::AxisAgainstDefault { joint: RingDIP, dot } if dot < 0.0),
        "{e:?}"
    );
    let e = build_err(HandModel::builder().axis_override(RingDIP, [1.0, 0.0, 0.0]));
    assert!(
        matches!(e, ModelError::AxisAgainstDefault { joint: RingDIP, .. }),
        "{e:?}"
    );
    // The thumb's default is the seed URDF axis, not +z.
    let d = default_local_axis(ThumbIP);
    let e = build_err(HandModel::builder().axis_override(ThumbIP, [-d.x, -d.y, -d.z]));
    assert!(
        matches!(e, ModelError::AxisAgainstDefault { joint: ThumbIP, .. }),
        "{e:?}"
    );
    build_ok(HandModel::builder().axis_override(ThumbIP, [d.x, d.y, d.z]));
    assert!(e.to_string().contains("ThumbIP"));
}

#[test]
fn limits_must_be_finite_ordered_and_within_pi() {
    let cases = [
        HandModel::builder().anatomical_limits(IndexPIP, deg(90.0), deg(10.0)),
        HandModel::builder().anatomical_limits(IndexPIP, f64::NAN, deg(10.0)),
        HandModel::builder().anatomical_limits(IndexPIP, deg(-10.0), 4.0),
        HandModel::builder().safe_limits(IndexPIP, Some((deg(50.0), deg(40.0)))),
        HandModel::builder().safe_limits(IndexPIP, Some((0.0, f64::NAN))),
        HandModel::builder().safe_limits(IndexPIP, Some((f64::NEG_INFINITY, 0.0))),
    ];
    for (i, b) in cases.into_iter().enumerate() {
        match build_err(b) {
            ModelError::BadLimits { field, joint, .. } => {
                assert_eq!(joint, IndexPIP);
                assert_eq!(
                    field,
                    if i < 3 { "anatomical limits" } else { "safe limits" },
                    "case {i}"
                );
            }
            e => panic!("case {i}: expected BadLimits, got {e:?}"),
        }
    }
    // Removing safe limits again gives the default model.
    let m = build_ok(
        HandModel::builder()
            .safe_limits(IndexPIP, Some((0.0, 0.5)))
            .safe_limits(IndexPIP, None),
    );
    assert_eq!(
        m.modality(Modality::Circular).bounds(),
        HandModel::default_median_male().modality(Modality::Circular).bounds()
    );
}

fn c(child: JointId, parent: JointId, k: f64, b: f64) -> Coupling {
    Coupling { child, parent, k, b }
}

#[track_caller]
fn coupling_err(modality: Modality, set: CouplingSet) -> CouplingError {
    match build_err(HandModel::builder().couplings(modality, set)) {
        ModelError::Coupling { modality: m, source } => {
            assert_eq!(m, modality);
            source
        }
        e => panic!("expected a coupling error, got {e:?}"),
    }
}

#[test]
fn bad_couplings_are_rejected_with_their_modality() {
    let cycle = CouplingSet::custom(vec![
        c(IndexPIP, IndexDIP, 1.0, 0.0),
        c(IndexDIP, IndexMCP_FE, 1.0, 0.0),
        c(IndexMCP_FE, IndexPIP, 1.0, 0.0),
    ]);
    assert!(matches!(
        coupling_err(Modality::Circular, cycle),
        CouplingError::Cycle(_)
    ));

    let two = CouplingSet::custom(vec![
        c(IndexPIP, IndexMCP_FE, 0.75, 0.0),
        c(IndexPIP, IndexDIP, 1.0, 0.0),
    ]);
    assert_eq!(
        coupling_err(Modality::Prismatic, two),
        CouplingError::TwoParents {
            child: IndexPIP,
            first: IndexMCP_FE,
            second: IndexDIP
        }
    );

    let own = CouplingSet::custom(vec![c(MiddleDIP, MiddleDIP, 0.5, 0.0)]);
    assert_eq!(
        coupling_err(Modality::Circular, own),
        CouplingError::SelfCoupling(MiddleDIP)
    );

    for (k, b) in [(f64::NAN, 0.0), (1.0, f64::INFINITY), (11.0, 0.0), (1.0, 4.0)] {
        let set = CouplingSet::custom(vec![c(IndexPIP, IndexMCP_FE, k, b)]);
        assert!(
            matches!(
                coupling_err(Modality::RingExercise, set),
                CouplingError::BadCoefficient { child: IndexPIP, .. }
            ),
            "k = {k}, b = {b}"
        );
    }

    let bounds = CouplingSet::preset(Modality::Circular).with_coordinate_bounds(IndexMCP_FE, Some((1.0, 0.0)));
    assert!(matches!(
        coupling_err(Modality::Circular, bounds),
        CouplingError::BadCoordinateBounds { joint: IndexMCP_FE, .. }
    ));

    assert_eq!(
        CouplingSet::from_named(&[("IndexPIP", "IndexKnuckle", 0.75, 0.0)]),
        Err(CouplingError::UnknownJoint("IndexKnuckle".into()))
    );
    let e = build_err(HandModel::builder().couplings(
        Modality::Circular,
        CouplingSet::custom(vec![c(IndexPIP, IndexPIP, 1.0, 0.0)]),
    ));
    assert!(
        e.to_string().contains("circular") && e.to_string().contains("IndexPIP"),
        "{e}"
    );
}

#[test]
fn a_frozen_joint_must_sit_inside_its_limits() {
    let set = CouplingSet::custom(vec![c(IndexPIP, IndexMCP_FE, 0.0, deg(100.0))]);
    match build_err(HandModel::builder().couplings(Modality::Circular, set)) {
        ModelError::Rom {
            modality: Modality::Circular,
            source: RomError::FrozenOutsideLimits { joint, value, lo, hi },
        } => {
            assert_eq!(joint, IndexPIP);
            assert_eq!(value, deg(100.0));
            assert_eq!((lo, hi), (deg(-7.5), deg(92.5)));
        }
        e => panic!("expected FrozenOutsideLimits, got {e:?}"),
    }
    // Frozen inside the limits is fine, and the joint's range is its value.
    let set = CouplingSet::custom(vec![c(IndexPIP, IndexMCP_FE, 0.0, deg(30.0))]);
    let m = build_ok(HandModel::builder().couplings(Modality::Circular, set));
    assert_range(&m, Modality::Circular, IndexPIP, (30.0, 30.0));
    // A safe range that excludes a frozen joint's value (a contracture: the index MCP cannot
    // reach the 0 deg at which the middle exercise holds it) does not stop the model from
    // building, since its other modalities stay usable, but marks that modality as having no
    // pose inside the effective ROM, naming the joint, its value and the binding safe limit.
    let m = build_ok(HandModel::builder().safe_limits(IndexMCP_FE, Some((deg(10.0), deg(40.0)))));
    assert_range(&m, Modality::MiddleExercise, IndexMCP_FE, (0.0, 0.0));
    let v = m
        .modality(Modality::MiddleExercise)
        .frozen_outside_safe()
        .expect("the middle exercise holds the index MCP outside its safe range");
    assert_eq!((v.joint, v.value, v.side), (IndexMCP_FE, 0.0, BoundSide::Lower));
    assert_eq!(v.limit.value, deg(10.0));
    assert_eq!(v.limit.source.kind, LimitKind::Safe);
    // In the modalities where the joint moves, the safe range binds its coordinate instead.
    assert_range(&m, Modality::Circular, IndexMCP_FE, (10.0, 40.0));
    for modality in [Modality::Circular, Modality::Prismatic, Modality::IndexExercise] {
        assert_eq!(m.modality(modality).frozen_outside_safe(), None, "{modality:?}");
    }
    // A safe range that contains the frozen value leaves the modality usable.
    let m = build_ok(HandModel::builder().safe_limits(IndexMCP_FE, Some((deg(-10.0), deg(40.0)))));
    assert_eq!(m.modality(Modality::MiddleExercise).frozen_outside_safe(), None);
}

#[test]
fn limits_that_leave_no_range_are_rejected() {
    // PIP safe in [80, 90] needs MCP in [106.7, 120] (circular), beyond MCP's own 90.
    match build_err(HandModel::builder().safe_limits(IndexPIP, Some((deg(80.0), deg(90.0))))) {
        ModelError::Rom {
            modality: Modality::Circular,
            source:
                RomError::EmptyRange {
                    coordinate,
                    lower,
                    upper,
                },
        } => {
            assert_eq!(coordinate, IndexMCP_FE);
            assert_eq!(lower.source, source(LimitKind::Safe, IndexPIP));
            assert!((lower.value.to_degrees() - 80.0 / 0.75).abs() < EPS_DEG);
            assert!((upper.value.to_degrees() - 90.0).abs() < EPS_DEG);
            assert_eq!(upper.source.joint, IndexMCP_FE);
        }
        e => panic!("expected EmptyRange, got {e:?}"),
    }
    // A coordinate's own safe limits against its modality bound.
    match build_err(HandModel::builder().safe_limits(LittleMCP_AA, Some((deg(-25.0), deg(-20.0))))) {
        ModelError::Rom {
            modality: Modality::Circular,
            source:
                RomError::EmptyRange {
                    coordinate,
                    lower,
                    upper,
                },
        } => {
            assert_eq!(coordinate, LittleMCP_AA);
            assert_eq!(lower.source, source(LimitKind::Modality, LittleMCP_AA));
            assert_eq!(upper.source, source(LimitKind::Safe, LittleMCP_AA));
            let e = RomError::EmptyRange {
                coordinate,
                lower,
                upper,
            }
            .to_string();
            assert!(
                e.contains("LittleMCP_AA") && e.contains("safe limit") && e.contains("modality limit"),
                "{e}"
            );
        }
        e => panic!("expected EmptyRange, got {e:?}"),
    }
}

/// The violation type is what the API layer maps to OUT_OF_RANGE: it must carry everything the
/// message says.
#[test]
fn violation_display_matches_its_fields() {
    let v = RomViolation {
        joint: ThumbIP,
        value: deg(90.0),
        limit: handmodel::kinematics::Bound {
            value: deg(85.0),
            source: source(LimitKind::Anatomical, ThumbIP),
        },
        side: BoundSide::Upper,
    };
    let msg = v.to_string();
    assert!(
        msg.contains("ThumbIP") && msg.contains("90.000 deg") && msg.contains("85.000 deg"),
        "{msg}"
    );
    assert!(msg.contains("anatomical limit of ThumbIP"), "{msg}");
}

/// On a tie the more specific layer is named: safe over modality over anatomical.
#[test]
fn ties_name_the_most_specific_layer() {
    use handmodel::kinematics::{HandModel, JointId, LimitKind, Modality};
    let plain = HandModel::default_median_male();
    let fe = plain.modality(Modality::Circular).bounds()[0];
    assert_eq!(fe.coordinate, JointId::IndexMCP_FE);
    // 90 deg is both the anatomical and the modality upper bound.
    assert_eq!(fe.upper.source.kind, LimitKind::Modality);
    let fifteen = 15f64.to_radians();
    let safe = HandModel::builder()
        .safe_limits(JointId::IndexMCP_AA, Some((-fifteen, fifteen)))
        .build()
        .unwrap();
    let aa = safe.modality(Modality::Circular).bounds()[1];
    assert_eq!(aa.coordinate, JointId::IndexMCP_AA);
    assert_eq!(aa.lower.source.kind, LimitKind::Safe);
    assert_eq!(aa.upper.source.kind, LimitKind::Safe);
}

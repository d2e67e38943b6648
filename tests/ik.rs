//! Inverse kinematics on the paper's validation grid (a deterministic 1-in-64 subsample; the
//! benchmark runs all 64,000), whole-hand IK and unreachable targets.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use handmodel::kinematics::grid::{PAPER_GRID_LEN, paper_grid_q};
use handmodel::kinematics::{Finger, HandModel, IkError, IkOptions, IkStatus, IkTarget, JointAngles, Modality};
use nalgebra::Vector3;

mod common;
use common::SplitMix64;

/// A tight tolerance, so that recovery is judged on converged solutions (< 1e-10 m).
fn tight() -> IkOptions {
    IkOptions {
        position_tolerance: 1e-12,
        orientation_tolerance: 1e-12,
        ..IkOptions::default()
    }
}

fn index_joint_error(a: &JointAngles, b: &JointAngles) -> f64 {
    Finger::Index
        .joints()
        .iter()
        .map(|j| (a.get(*j) - b.get(*j)).abs())
        .fold(0.0, f64::max)
}

fn subsample() -> impl Iterator<Item = usize> {
    (0..PAPER_GRID_LEN).step_by(64)
}

#[test]
fn position_ik_reaches_every_grid_target_and_misses_only_second_solutions() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let (mut total, mut recovered, mut second) = (0, 0, 0);
    for i in subsample() {
        let q = paper_grid_q(&model, i);
        let theta = m.joint_angles(&q).unwrap();
        let target = model.tip_position(Finger::Index, &theta);
        let targets = [IkTarget::position(Finger::Index, target)];
        // Default options: success means a tip residual below 1e-6 m.
        let s = model
            .inverse(Modality::Circular, &targets, None, &IkOptions::default())
            .unwrap();
        assert_eq!(s.status, IkStatus::Converged, "grid point {i}");
        assert!(s.position_residual < 1e-6, "grid point {i}: {}", s.position_residual);
        m.check(s.q()).unwrap();
        // Tight tolerance: either the joints come back, or the solver found another exact
        // solution inside the bounds.
        let s = model.inverse(Modality::Circular, &targets, None, &tight()).unwrap();
        assert!(s.position_residual < 1e-10, "grid point {i}: {}", s.position_residual);
        m.check(s.q()).unwrap();
        total += 1;
        let err = index_joint_error(&s.theta, &theta);
        if err < 0.01f64.to_radians() {
            recovered += 1;
        } else {
            // A second exact solution: same tip, different joints, within ROM.
            assert!((model.tip_position(Finger::Index, &s.theta) - target).norm() < 1e-10);
            second += 1;
        }
    }
    let rate = recovered as f64 / total as f64;
    println!(
        "grid subsample: {total} targets, {recovered} recovered ({:.2} %), {second} second exact solutions",
        100.0 * rate
    );
    assert_eq!(total, 1000);
    assert!(rate > 0.97, "recovery {rate}");
}

#[test]
fn position_ik_seeded_near_the_truth_recovers_every_grid_pose() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    for i in subsample() {
        let q = paper_grid_q(&model, i);
        let theta = m.joint_angles(&q).unwrap();
        let target = model.tip_position(Finger::Index, &theta);
        // A seed within 0.5 deg of the truth, as when tracking a trajectory sample by sample.
        let mut seed = q.clone();
        for (k, v) in seed.iter_mut().enumerate() {
            let sign = if (i / 7 + k) % 2 == 0 { 1.0 } else { -1.0 };
            *v += sign * 0.5f64.to_radians() * (((i + 3 * k) % 5) as f64 / 4.0);
        }
        m.clamp(&mut seed);
        let s = model
            .inverse(
                Modality::Circular,
                &[IkTarget::position(Finger::Index, target)],
                Some(&seed),
                &tight(),
            )
            .unwrap();
        assert!(s.position_residual < 1e-10, "grid point {i}");
        let err = index_joint_error(&s.theta, &theta);
        assert!(
            err < 0.01f64.to_radians(),
            "grid point {i}: joint error {} deg",
            err.to_degrees()
        );
    }
}

#[test]
fn full_pose_ik_recovers_every_grid_pose() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    for i in subsample() {
        let q = paper_grid_q(&model, i);
        let theta = m.joint_angles(&q).unwrap();
        let tip = model.forward(&theta).tips[Finger::Index.index()];
        let target = IkTarget::pose(Finger::Index, tip.translation.vector, tip.rotation);
        let s = model.inverse(Modality::Circular, &[target], None, &tight()).unwrap();
        assert_eq!(s.status, IkStatus::Converged, "grid point {i}");
        let err = index_joint_error(&s.theta, &theta);
        assert!(
            err < 0.01f64.to_radians(),
            "grid point {i}: joint error {} deg",
            err.to_degrees()
        );
    }
}

#[test]
fn whole_hand_ik_reaches_five_fingertips() {
    let model = HandModel::default_median_male();
    let mut rng = SplitMix64(2024);
    for modality in [Modality::Circular, Modality::Prismatic] {
        let m = model.modality(modality);
        let cases = 500;
        let mut reached = 0;
        for _ in 0..cases {
            let q: Vec<f64> = m
                .bounds()
                .iter()
                .map(|b| b.lower.value + rng.unit() * (b.upper.value - b.lower.value))
                .collect();
            let theta = m.joint_angles(&q).unwrap();
            let targets = Finger::ALL.map(|f| IkTarget::position(f, model.tip_position(f, &theta)));
            let s = model.inverse(modality, &targets, None, &IkOptions::default()).unwrap();
            m.check(s.q()).unwrap();
            if s.position_residual < 1e-6 {
                reached += 1;
            }
        }
        let rate = reached as f64 / cases as f64;
        println!(
            "whole-hand {modality}: {reached}/{cases} reached ({:.1} %)",
            100.0 * rate
        );
        assert!(rate >= 0.995, "{modality}: {rate}");
    }
}

#[test]
fn unreachable_targets_give_the_closest_pose_within_rom() {
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    for target in [
        Vector3::new(0.3, 0.0, 0.0),
        Vector3::new(0.0, -0.5, 0.0),
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(-0.02, -0.17, 0.05),
    ] {
        let s = model
            .inverse(
                Modality::Circular,
                &[IkTarget::position(Finger::Index, target)],
                None,
                &IkOptions::default(),
            )
            .unwrap();
        assert_eq!(s.status, IkStatus::BestEffort);
        m.check(s.q()).unwrap();
        assert!(s.position_residual.is_finite() && s.position_residual > 1e-3);
        let reached = model.tip_position(Finger::Index, &s.theta);
        assert!(((reached - target).norm() - s.position_residual).abs() < 1e-12);
        // No sampled pose within ROM comes closer than the answer (by more than 0.1 mm).
        let mut q = m.centre();
        let mut closest = f64::INFINITY;
        let coords = [0usize, 1, 4]; // IndexMCP_FE, IndexMCP_AA, LittleCMC
        for a in 0..=20 {
            for b in 0..=20 {
                for c in 0..=4 {
                    for (k, t) in coords.iter().zip([a as f64 / 20.0, b as f64 / 20.0, c as f64 / 4.0]) {
                        let bd = &m.bounds()[*k];
                        q[*k] = bd.lower.value + t * (bd.upper.value - bd.lower.value);
                    }
                    let p = model.tip_position(Finger::Index, &m.joint_angles(&q).unwrap());
                    closest = closest.min((p - target).norm());
                }
            }
        }
        assert!(
            s.position_residual <= closest + 1e-4,
            "{target:?}: {} vs sampled {closest}",
            s.position_residual
        );
    }
}

#[test]
fn bad_requests_are_typed_errors() {
    let model = HandModel::default_median_male();
    let o = IkOptions::default();
    let t = IkTarget::position(Finger::Index, Vector3::new(0.0, -0.15, 0.01));
    assert_eq!(
        model.inverse(Modality::Circular, &[], None, &o),
        Err(IkError::NoTargets)
    );
    assert_eq!(
        model.inverse(Modality::Circular, &[t, t], None, &o),
        Err(IkError::DuplicateFinger(Finger::Index))
    );
    let nan = IkTarget::position(Finger::Index, Vector3::new(f64::NAN, 0.0, 0.0));
    assert_eq!(
        model.inverse(Modality::Circular, &[nan], None, &o),
        Err(IkError::NonFiniteTarget(Finger::Index))
    );
    assert!(matches!(
        model.inverse(Modality::Circular, &[t], Some(&[0.0; 3]), &o),
        Err(IkError::BadSeed(_))
    ));
    assert!(matches!(
        model.inverse(Modality::Circular, &[t], Some(&[f64::NAN; 9]), &o),
        Err(IkError::BadSeed(_))
    ));
    let bad = IkOptions {
        position_tolerance: -1.0,
        ..o
    };
    assert!(matches!(
        model.inverse(Modality::Circular, &[t], None, &bad),
        Err(IkError::BadOption { .. })
    ));
}

mod never_outside_rom {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        /// Any finite target, any finger set, any seed: the answer is finite and inside the
        /// effective bounds.
        #[test]
        fn answers_stay_within_the_effective_rom(
            x in -0.3f64..0.3, y in -0.3f64..0.3, z in -0.3f64..0.3,
            fingers in 1u8..32,
            seed_t in proptest::collection::vec(-0.5f64..1.5, 9),
            modality in 0usize..5,
            with_seed in any::<bool>(),
        ) {
            let model = HandModel::default_median_male();
            let modality = Modality::ALL[modality];
            let m = model.modality(modality);
            let targets: Vec<IkTarget> = Finger::ALL
                .into_iter()
                .filter(|f| fingers & (1 << f.index()) != 0)
                .map(|f| IkTarget::position(f, Vector3::new(x, y + 0.01 * f.index() as f64, z)))
                .collect();
            let seed: Vec<f64> = m
                .bounds()
                .iter()
                .zip(&seed_t)
                .map(|(b, t)| b.lower.value + t * (b.upper.value - b.lower.value))
                .collect();
            let s = model
                .inverse(modality, &targets, with_seed.then_some(&seed[..]), &IkOptions { max_iterations: 60, ..IkOptions::default() })
                .unwrap();
            prop_assert!(s.q().iter().all(|v| v.is_finite()));
            prop_assert!(s.position_residual.is_finite());
            prop_assert!(m.check(s.q()).is_ok());
            prop_assert!(model.check_joint_angles(&s.theta).is_ok());
        }
    }
}

/// Found by the fuzzer: targets so far away, or orientation weights so large, that the cost
/// overflowed gave Ok answers with infinite residuals; both are refused now.
#[test]
fn absurd_targets_and_weights_are_refused() {
    let model = HandModel::default_median_male();
    let far = IkTarget::position(Finger::Index, Vector3::new(-0.32, -0.32, -1.9e289));
    assert_eq!(
        model.inverse(Modality::IndexExercise, &[far], None, &IkOptions::default()),
        Err(IkError::TargetTooFar(Finger::Index))
    );
    let heavy = IkOptions {
        orientation_weight: 8.8e223,
        ..IkOptions::default()
    };
    let t = IkTarget::pose(
        Finger::Middle,
        Vector3::new(0.165, -0.224, -0.224),
        nalgebra::Rotation3::identity(),
    );
    assert!(matches!(
        model.inverse(Modality::IndexExercise, &[t], None, &heavy),
        Err(IkError::BadOption {
            field: "orientation_weight",
            ..
        })
    ));
    // The largest accepted target and weight still answer finite residuals within ROM.
    let edge = IkOptions {
        orientation_weight: 1e3,
        ..IkOptions::default()
    };
    let t = IkTarget::pose(
        Finger::Middle,
        Vector3::new(1e3, -1e3, 1e3),
        nalgebra::Rotation3::identity(),
    );
    let s = model.inverse(Modality::IndexExercise, &[t], None, &edge).unwrap();
    assert_eq!(s.status, IkStatus::BestEffort);
    assert!(s.position_residual.is_finite() && s.orientation_residual.is_finite());
    model.modality(Modality::IndexExercise).check(s.q()).unwrap();
}

/// A contracture (index MCP safe in [10, 40] deg) rules out the middle exercise, which holds the
/// index MCP at 0: IK and the workspace refuse it, naming the joint and the safe limit, while the
/// modalities in which the joint moves still solve inside the safe range.
#[test]
fn a_modality_holding_a_joint_outside_its_safe_range_is_refused() {
    use handmodel::kinematics::{
        JointId, LimitKind, WorkspaceError, WorkspaceOptions, WorkspacePoint, sample_workspace,
    };
    let (lo, hi) = (10f64.to_radians(), 40f64.to_radians());
    let model = HandModel::builder()
        .safe_limits(JointId::IndexMCP_FE, Some((lo, hi)))
        .build()
        .expect("the model builds: its other modalities stay usable");
    let target = model.tip_position(Finger::Middle, &JointAngles::ZERO);
    let targets = [IkTarget::position(Finger::Middle, target)];
    match model.inverse(Modality::MiddleExercise, &targets, None, &tight()) {
        Err(IkError::FrozenOutsideSafe(v)) => {
            assert_eq!((v.joint, v.value), (JointId::IndexMCP_FE, 0.0));
            assert_eq!((v.limit.value, v.limit.source.kind), (lo, LimitKind::Safe));
        }
        other => panic!("expected FrozenOutsideSafe, got {other:?}"),
    }
    let options = WorkspaceOptions {
        step: 10f64.to_radians(),
        voxel_edge: 1e-3,
        max_samples: 1_000_000,
    };
    let ws = sample_workspace(
        &model,
        Modality::MiddleExercise,
        Finger::Middle,
        WorkspacePoint::Tip,
        &options,
    );
    assert!(
        matches!(&ws, Err(WorkspaceError::FrozenOutsideSafe(v)) if v.joint == JointId::IndexMCP_FE),
        "{:?}",
        ws.map(|w| w.sample_count())
    );
    // In the circular modality the index MCP moves, and every answer stays in its safe range.
    let index_target = model.tip_position(Finger::Index, &JointAngles::ZERO);
    let s = model
        .inverse(
            Modality::Circular,
            &[IkTarget::position(Finger::Index, index_target)],
            None,
            &tight(),
        )
        .expect("the circular modality is usable");
    let mcp = s.theta.get(JointId::IndexMCP_FE);
    assert!((lo..=hi).contains(&mcp), "index MCP {mcp} outside [{lo}, {hi}]");
    assert!(sample_workspace(&model, Modality::Circular, Finger::Index, WorkspacePoint::Tip, &options).is_ok());
}

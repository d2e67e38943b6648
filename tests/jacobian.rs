//! The analytic fingertip Jacobian with respect to the independent coordinates of a modality
//! (`HandModel::tip_jacobian_q`) against central finite differences of the tip pose.
//!
//! Linear rows: d(tip position)/dq by central differences of the FK tip position. Angular rows:
//! `log(R(q + h e_c) R(q - h e_c)^T) / (2h)`, the hand-frame angular velocity. 1,000 random poses
//! per (model, modality), q uniform inside the modality's effective bounds, every finger, right
//! and left hands, with and without identified (tilted) axes on every joint.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use handmodel::kinematics::model::default_local_axis;
use handmodel::kinematics::so3::log_rotation;
use handmodel::kinematics::{
    CoordinateJacobian, Coupling, CouplingSet, Finger, Frame, HandModel, JointAngles, JointId, MAX_COORDINATES,
    Modality, Side,
};
use nalgebra::{Matrix3, Vector3};

mod common;
use common::SplitMix64;

const POSES: usize = 1000;
const H: f64 = 1e-6;
const TOLERANCE: f64 = 1e-6;

/// A unit vector `tilt_deg` away from the unit vector `d`, in the direction `azimuth_deg` around it.
fn tilted(d: Vector3<f64>, tilt_deg: f64, azimuth_deg: f64) -> [f64; 3] {
    let helper = if d.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let e1 = d.cross(&helper).normalize();
    let e2 = d.cross(&e1);
    let (t, a) = (tilt_deg.to_radians(), azimuth_deg.to_radians());
    let v = d * t.cos() + (e1 * a.cos() + e2 * a.sin()) * t.sin();
    let v = v.normalize();
    [v.x, v.y, v.z]
}

/// The identified axes used for the override models: every joint tilted 2-6 degrees from its
/// default axis (+z in the DH joint frame for the long fingers, the seed URDF axis for the thumb).
fn override_axes(seed: u64) -> Vec<(JointId, [f64; 3])> {
    let mut rng = SplitMix64(seed);
    JointId::ALL
        .iter()
        .map(|&j| {
            let d = default_local_axis(j);
            if j.finger() != Finger::Thumb {
                assert_eq!(d, Vector3::z(), "{j}: default long-finger axis is +z");
            }
            (j, tilted(d, rng.uniform(2.0, 6.0), rng.uniform(0.0, 360.0)))
        })
        .collect()
}

fn model_with_overrides(side: Side, seed: u64) -> HandModel {
    let axes = override_axes(seed);
    let mut b = HandModel::builder().side(side);
    for &(j, axis) in &axes {
        b = b.axis_override(j, axis);
    }
    let model = b.build().expect("tilted unit axes are valid overrides");
    for &(j, axis) in &axes {
        let stored = model.axis_override(j).expect("override kept");
        assert!(
            (stored - Vector3::from(axis)).norm() < 1e-12,
            "{j}: stored override {stored:?} vs {axis:?}"
        );
        let tilt = stored.dot(&default_local_axis(j)).clamp(-1.0, 1.0).acos().to_degrees();
        assert!((1.99..=6.01).contains(&tilt), "{j}: tilt {tilt} deg");
    }
    model
}

fn random_q(model: &HandModel, modality: Modality, rng: &mut SplitMix64) -> Vec<f64> {
    model
        .modality(modality)
        .bounds()
        .iter()
        .map(|b| rng.uniform(b.lower.value, b.upper.value))
        .collect()
}

fn theta_of(model: &HandModel, modality: Modality, q: &[f64]) -> JointAngles {
    model.modality(modality).resolved().joint_angles(q)
}

/// Frobenius norm of a 6 x 24 matrix.
fn frobenius(m: &CoordinateJacobian) -> f64 {
    m.iter().map(|v| v * v).sum::<f64>().sqrt()
}

#[derive(Default)]
struct Stats {
    checked: usize,
    skipped_frozen: usize,
    worst: f64,
    worst_at: String,
    failures: Vec<String>,
}

/// Checks `tip_jacobian_q` against finite differences on `POSES` random poses of one modality.
fn check_modality(label: &str, model: &HandModel, modality: Modality, seed: u64, stats: &mut Stats) {
    let mut rng = SplitMix64(seed);
    let n = model.modality(modality).bounds().len();
    assert_eq!(n, model.modality(modality).coordinates().len());
    assert!(n <= MAX_COORDINATES);
    let masks = Finger::ALL.map(|f| model.modality(modality).coordinates_of_finger(f));
    for pose in 0..POSES {
        let q = random_q(model, modality, &mut rng);
        assert!(model.modality(modality).check(&q).is_ok(), "random q inside the bounds");
        let theta = theta_of(model, modality, &q);
        let fk = model.forward(&theta);

        // Finite differences of every tip, one coordinate at a time: position by the cheap FK
        // path (`tip_position`), orientation by the chain's frame-by-frame FK (the code behind
        // `forward`). A coordinate that moves none of a finger's joints leaves its column zero.
        let mut fd = [CoordinateJacobian::zeros(); 5];
        let mut frames = [Frame::identity(); 5];
        for c in 0..n {
            let mut qp = q.clone();
            let mut qm = q.clone();
            qp[c] += H;
            qm[c] -= H;
            let (tp, tm) = (theta_of(model, modality, &qp), theta_of(model, modality, &qm));
            for f in Finger::ALL {
                if masks[f.index()] & (1 << c) == 0 {
                    assert_eq!(
                        tp.of_finger(f),
                        tm.of_finger(f),
                        "coordinate {c} moves {f} outside its mask"
                    );
                    continue;
                }
                let dp = (model.tip_position(f, &tp) - model.tip_position(f, &tm)) / (2.0 * H);
                let rp = model.chain(f).frames(&tp.of_finger(f), &mut frames).rotation;
                let rm = model.chain(f).frames(&tm.of_finger(f), &mut frames).rotation;
                let r: Matrix3<f64> = rp.matrix() * rm.matrix().transpose();
                let dw = log_rotation(&r) / (2.0 * H);
                for k in 0..3 {
                    fd[f.index()][(k, c)] = dp[k];
                    fd[f.index()][(k + 3, c)] = dw[k];
                }
            }
        }

        for f in Finger::ALL {
            let (tip, j) = model.tip_jacobian_q(modality, f, &q);
            // The frame returned with the Jacobian is the FK tip, and the cheap position path agrees.
            let fk_tip = fk.tip(f);
            assert!(
                (tip.translation.vector - fk_tip.translation.vector).amax() < 1e-14,
                "{label} {modality} {f}: Jacobian tip frame differs from FK"
            );
            assert!((tip.rotation.matrix() - fk_tip.rotation.matrix()).amax() < 1e-14);
            assert!((model.tip_position(f, &theta) - fk_tip.translation.vector).amax() < 1e-14);
            // Columns past the modality's coordinates and columns of coordinates that do not move
            // this finger are exactly zero.
            for c in 0..MAX_COORDINATES {
                if c >= n || masks[f.index()] & (1 << c) == 0 {
                    assert!(
                        j.column(c).iter().all(|&v| v == 0.0),
                        "{label} {modality} {f}: column {c} must be exactly zero, got {:?}",
                        j.column(c)
                    );
                }
            }
            let norm = frobenius(&j);
            if norm == 0.0 {
                // A finger that no coordinate moves in this modality: exactly zero, nothing to check.
                assert_eq!(
                    masks[f.index()],
                    0,
                    "{label} {modality} {f}: zero Jacobian but coordinates move it"
                );
                assert!(j.iter().all(|&v| v == 0.0));
                // Its FK does not move either: every joint of the finger is constant.
                let moved = (0..n).any(|c| {
                    let mut qp = q.clone();
                    qp[c] += 0.1;
                    theta_of(model, modality, &qp).of_finger(f) != theta.of_finger(f)
                });
                assert!(
                    !moved,
                    "{label} {modality} {f}: zero Jacobian but a coordinate moves the finger"
                );
                stats.skipped_frozen += 1;
                continue;
            }
            assert_ne!(masks[f.index()], 0);
            let rel = frobenius(&(j - fd[f.index()])) / norm;
            stats.checked += 1;
            if rel.is_nan() || rel >= TOLERANCE {
                stats.failures.push(format!(
                    "{label} {modality} {f} pose {pose}: relative error {rel:e}, q = {q:?}"
                ));
            }
            if rel > stats.worst || rel.is_nan() {
                stats.worst = rel;
                stats.worst_at = format!("{label} {modality} {f} pose {pose}");
            }
        }
    }
}

fn check_model(label: &str, model: &HandModel, seed: u64) -> Stats {
    let mut stats = Stats::default();
    for (k, modality) in Modality::ALL.into_iter().enumerate() {
        check_modality(label, model, modality, seed.wrapping_add(k as u64 * 7919), &mut stats);
    }
    println!(
        "{label}: {} Jacobians checked, {} frozen skipped, worst relative error {:e} at {}",
        stats.checked, stats.skipped_frozen, stats.worst, stats.worst_at
    );
    assert!(
        stats.failures.is_empty(),
        "{label}: {} of {} Jacobians exceed {TOLERANCE:e}; first: {:?}",
        stats.failures.len(),
        stats.checked,
        &stats.failures[..stats.failures.len().min(5)]
    );
    // Every finger is moved by some coordinate in at least the grasps, so most were checked.
    assert!(stats.checked + stats.skipped_frozen == Modality::ALL.len() * POSES * Finger::ALL.len());
    assert!(stats.checked >= 2 * POSES * Finger::ALL.len());
    stats
}

#[test]
fn right_hand_default_axes() {
    check_model("right", &HandModel::default_median_male(), 1);
}

#[test]
fn left_hand_default_axes() {
    let left = HandModel::builder().side(Side::Left).build().unwrap();
    assert_eq!(left.side(), Side::Left);
    check_model("left", &left, 2);
}

#[test]
fn right_hand_with_identified_axes_on_every_joint() {
    check_model("right+axes", &model_with_overrides(Side::Right, 0xA11CE), 3);
}

#[test]
fn left_hand_with_identified_axes_on_every_joint() {
    check_model("left+axes", &model_with_overrides(Side::Left, 0xB0B), 4);
}

#[test]
fn single_index_pip_override_as_a_clinic_would_apply_it() {
    // One identified PIP axis (the paper's seed 002 tilt is about 3.5 deg) on a left hand.
    let axis = tilted(Vector3::z(), 3.5, 40.0);
    let model = HandModel::builder()
        .side(Side::Left)
        .axis_override(JointId::IndexPIP, axis)
        .axis_override(
            JointId::ThumbIP,
            tilted(default_local_axis(JointId::ThumbIP), 4.0, 200.0),
        )
        .build()
        .unwrap();
    check_model("left+IndexPIP+ThumbIP", &model, 5);
}

/// The overrides really change the Jacobian (so the tests above exercise tilted axes), and the
/// left hand's Jacobian is the mirror of the right's: linear rows reflected, angular rows
/// reflected and negated (a mirror is improper; flexion stays positive).
#[test]
fn overrides_matter_and_left_mirrors_right() {
    let right = HandModel::default_median_male();
    let left = HandModel::builder().side(Side::Left).build().unwrap();
    let tilted_right = model_with_overrides(Side::Right, 0xA11CE);
    let s = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
    let mut rng = SplitMix64(99);
    let mut max_change: f64 = 0.0;
    for _ in 0..200 {
        let q = random_q(&right, Modality::Circular, &mut rng);
        for f in Finger::ALL {
            let (_, jr) = right.tip_jacobian_q(Modality::Circular, f, &q);
            let (_, jl) = left.tip_jacobian_q(Modality::Circular, f, &q);
            let (_, jt) = tilted_right.tip_jacobian_q(Modality::Circular, f, &q);
            max_change = max_change.max(frobenius(&(jt - jr)) / frobenius(&jr));
            for c in 0..MAX_COORDINATES {
                let lin_r = Vector3::new(jr[(0, c)], jr[(1, c)], jr[(2, c)]);
                let ang_r = Vector3::new(jr[(3, c)], jr[(4, c)], jr[(5, c)]);
                let lin_l = Vector3::new(jl[(0, c)], jl[(1, c)], jl[(2, c)]);
                let ang_l = Vector3::new(jl[(3, c)], jl[(4, c)], jl[(5, c)]);
                assert!(
                    (lin_l - s * lin_r).amax() < 1e-12,
                    "{f} column {c}: linear rows not mirrored"
                );
                assert!(
                    (ang_l + s * ang_r).amax() < 1e-12,
                    "{f} column {c}: angular rows not mirrored"
                );
            }
        }
    }
    assert!(
        max_change > 1e-3,
        "tilted axes should change the Jacobian (max relative change {max_change})"
    );
}

/// With the preset couplings every finger moves in every modality (in the exercises the frozen
/// index still follows the palmar arc through IndexCMC <- MiddleCMC). Holding the index CMC as
/// well freezes the whole index in middle_exercise: its Jacobian must be exactly zero, and it is
/// skipped, not counted.
#[test]
fn a_fully_frozen_finger_has_an_exactly_zero_jacobian() {
    let preset = HandModel::default_median_male();
    for modality in Modality::ALL {
        for f in Finger::ALL {
            assert_ne!(preset.modality(modality).coordinates_of_finger(f), 0, "{modality} {f}");
        }
    }
    let couplings: Vec<Coupling> = CouplingSet::preset(Modality::MiddleExercise)
        .couplings()
        .iter()
        .map(|c| {
            if c.child == JointId::IndexCMC {
                Coupling { k: 0.0, b: 0.0, ..*c }
            } else {
                *c
            }
        })
        .collect();
    assert!(couplings.iter().any(|c| c.child == JointId::IndexCMC && c.k == 0.0));
    let model = HandModel::builder()
        .couplings(Modality::MiddleExercise, CouplingSet::custom(couplings))
        .build()
        .unwrap();
    assert_eq!(
        model
            .modality(Modality::MiddleExercise)
            .coordinates_of_finger(Finger::Index),
        0
    );
    let stats = check_model("right, index held", &model, 6);
    assert_eq!(
        stats.skipped_frozen, POSES,
        "exactly the index in middle_exercise is skipped"
    );
}

//! The URDF export, parsed back with `urdf-rs` and evaluated with URDF semantics (our own FK over
//! the parsed origins, axes and mimics), against `HandModel::forward`.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

mod common;

use std::collections::HashMap;

use common::SplitMix64;
use handmodel::kinematics::model::default_local_axis;
use handmodel::kinematics::urdf::export_urdf;
use handmodel::kinematics::{Dependency, Finger, Frame, HandModel, JointAngles, JointId, Modality, Side};
use nalgebra::{Rotation3, Translation3, Unit, Vector3};
use urdf_rs::JointType;

const SAMPLES: usize = 200;
const TOLERANCE_M: f64 = 1e-9;

fn tip_name(f: Finger) -> String {
    format!("{}Tip", f.name())
}

/// The parsed document, indexed for evaluation.
struct Parsed {
    robot: urdf_rs::Robot,
    by_name: HashMap<String, usize>,
}

impl Parsed {
    fn new(xml: &str) -> Parsed {
        let robot = urdf_rs::read_from_string(xml).expect("the export parses as URDF");
        let by_name = robot
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| (j.name.clone(), i))
            .collect();
        Parsed { robot, by_name }
    }

    fn joint(&self, name: &str) -> &urdf_rs::Joint {
        &self.robot.joints[*self.by_name.get(name).unwrap_or_else(|| panic!("no joint {name}"))]
    }

    /// URDF joint values from the independent values `q`: a joint without a mimic is an
    /// independent coordinate and takes its value from `q`; a mimic joint takes
    /// `multiplier * value(leader) + offset`, the leader being an independent joint.
    fn joint_values(&self, model: &HandModel, modality: Modality, q: &[f64]) -> HashMap<String, f64> {
        let resolved = model.modality(modality).resolved();
        let mut independent = HashMap::new();
        for j in &self.robot.joints {
            if j.joint_type == JointType::Revolute && j.mimic.is_none() {
                let id: JointId = j.name.strip_suffix("_joint").unwrap().parse().unwrap();
                let c = resolved
                    .coordinate_index(id)
                    .unwrap_or_else(|| panic!("{} has no mimic but is not a coordinate", j.name));
                independent.insert(j.name.clone(), q[c]);
            }
        }
        let mut values = independent.clone();
        for j in &self.robot.joints {
            if let Some(m) = &j.mimic {
                let leader = *independent
                    .get(&m.joint)
                    .unwrap_or_else(|| panic!("{} mimics {}, not an independent joint", j.name, m.joint));
                values.insert(
                    j.name.clone(),
                    m.multiplier.unwrap_or(1.0) * leader + m.offset.unwrap_or(0.0),
                );
            }
        }
        values
    }

    /// World (Wrist) pose of every link: `T_child = T_parent * origin * Rot(axis, value)`.
    fn link_poses(&self, values: &HashMap<String, f64>) -> HashMap<String, Frame> {
        let mut poses = HashMap::from([("Wrist".to_owned(), Frame::identity())]);
        // Links in the export's order form a tree; relax until every link is placed.
        let mut remaining: Vec<&urdf_rs::Joint> = self.robot.joints.iter().collect();
        while !remaining.is_empty() {
            let before = remaining.len();
            remaining.retain(|j| {
                let Some(parent) = poses.get(&j.parent.link).copied() else {
                    return true;
                };
                let motion = match j.joint_type {
                    JointType::Fixed => Frame::identity(),
                    JointType::Revolute => {
                        let axis = Unit::new_normalize(Vector3::from(j.axis.xyz.0));
                        Frame::from_parts(
                            Translation3::identity(),
                            Rotation3::from_axis_angle(&axis, values[&j.name]),
                        )
                    }
                    ref t => panic!("unexpected joint type {t:?}"),
                };
                poses.insert(j.child.link.clone(), parent * origin(&j.origin) * motion);
                false
            });
            assert!(remaining.len() < before, "links not reachable from Wrist");
        }
        poses
    }
}

/// A URDF `<origin>`: translation `xyz`, rotation `Rz(yaw) Ry(pitch) Rx(roll)` (URDF's fixed-axis
/// roll-pitch-yaw), written out here rather than trusting a library's Euler convention.
fn origin(p: &urdf_rs::Pose) -> Frame {
    let [roll, pitch, yaw] = p.rpy.0;
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
    Frame::from_parts(Translation3::from(Vector3::from(p.xyz.0)), r)
}

fn models() -> Vec<(&'static str, HandModel)> {
    let pip = {
        let (x, y) = (0.05f64, 0.02f64);
        [x, y, (1.0 - x * x - y * y).sqrt()]
    };
    let thumb_mcp = (default_local_axis(JointId::ThumbMCP) + Vector3::new(0.03, -0.02, 0.01)).normalize();
    let overrides = |b: handmodel::kinematics::HandModelBuilder| {
        b.axis_override(JointId::IndexPIP, pip)
            .axis_override(JointId::ThumbMCP, thumb_mcp.into())
    };
    vec![
        ("right", HandModel::default_median_male()),
        ("left", HandModel::builder().side(Side::Left).build().unwrap()),
        (
            "right with axis overrides",
            overrides(HandModel::builder()).build().unwrap(),
        ),
        (
            "left with axis overrides",
            overrides(HandModel::builder().side(Side::Left)).build().unwrap(),
        ),
        ("right with changed beta1 and thumb", changed_geometry(Side::Right)),
        ("left with changed beta1 and thumb", changed_geometry(Side::Left)),
    ]
}

/// Every long finger's beta1 away from its default (by +5, -4, +8, -6 deg), a scaled palm and a
/// measured thumb (metacarpal from TMC_FE to MCP), with an axis override on top.
fn changed_geometry(side: Side) -> HandModel {
    let mut b = HandModel::builder().side(side).palm_scale(1.07);
    for (f, delta) in Finger::LONG.into_iter().zip([5.0f64, -4.0, 8.0, -6.0]) {
        let mut betas = HandModel::default_median_male().finger_geometry(f).unwrap().betas;
        betas[0] += delta.to_radians();
        b = b.finger_betas(f, betas).unwrap();
    }
    b.thumb_segment_lengths([0.047, 0.033, 0.026])
        .unwrap()
        .axis_override(
            JointId::IndexPIP,
            [0.05, 0.02, (1.0f64 - 0.05 * 0.05 - 0.02 * 0.02).sqrt()],
        )
        .build()
        .unwrap()
}

/// Max position error over every joint origin and fingertip, and max rotation-matrix entry error
/// over every joint and tip frame, for `SAMPLES` random in-range q.
fn fk_errors(model: &HandModel, modality: Modality, seed: u64) -> (f64, f64) {
    let parsed = Parsed::new(&export_urdf(model, modality, "Hand"));
    let mm = model.modality(modality);
    let mut rng = SplitMix64(seed);
    let (mut pos, mut rot) = (0.0f64, 0.0f64);
    for _ in 0..SAMPLES {
        let q: Vec<f64> = mm
            .bounds()
            .iter()
            .map(|b| rng.uniform(b.lower.value, b.upper.value))
            .collect();
        let theta: JointAngles = mm.resolved().joint_angles(&q);
        let pose = model.forward(&theta);
        let values = parsed.joint_values(model, modality, &q);
        for j in JointId::ALL {
            let v = values[&format!("{}_joint", j.name())];
            assert!(
                (v - theta.get(j)).abs() < 1e-14,
                "{j}: URDF {v}, model {}",
                theta.get(j)
            );
        }
        let links = parsed.link_poses(&values);
        let mut compare = |urdf: &Frame, ours: &Frame| {
            pos = pos.max((urdf.translation.vector - ours.translation.vector).norm());
            rot = rot.max((urdf.rotation.matrix() - ours.rotation.matrix()).abs().max());
        };
        for j in JointId::ALL {
            compare(&links[j.name()], pose.joint(j));
        }
        for f in Finger::ALL {
            compare(&links[&tip_name(f)], pose.tip(f));
        }
    }
    (pos, rot)
}

#[test]
fn urdf_fk_matches_the_model_for_random_in_range_poses() {
    let mut worst = 0.0f64;
    for (k, (name, model)) in models().iter().enumerate() {
        for (m, modality) in Modality::ALL.into_iter().enumerate() {
            let (pos, rot) = fk_errors(model, modality, 0x5eed_0000 + (10 * k + m) as u64);
            eprintln!("{name}, {modality}: max position error {pos:.3e} m, max rotation error {rot:.3e}");
            assert!(pos < TOLERANCE_M, "{name}, {modality}: position error {pos:e} m");
            assert!(rot < 1e-9, "{name}, {modality}: rotation error {rot:e}");
            worst = worst.max(pos);
        }
    }
    eprintln!("worst position error over all models and modalities: {worst:.3e} m");
}

#[test]
fn urdf_structure_is_24_revolute_joints_and_5_fixed_tips() {
    for (name, model) in models() {
        let xml = export_urdf(&model, Modality::Circular, "Hand");
        assert!(xml.starts_with("<?xml version=\"1.0\""), "{name}");
        let parsed = Parsed::new(&xml);
        let robot = &parsed.robot;
        assert_eq!(robot.name, "Hand");
        let revolute = robot
            .joints
            .iter()
            .filter(|j| j.joint_type == JointType::Revolute)
            .count();
        let fixed = robot.joints.iter().filter(|j| j.joint_type == JointType::Fixed).count();
        assert_eq!((revolute, fixed, robot.joints.len()), (24, 5, 29), "{name}");
        assert_eq!(robot.links.len(), 30, "{name}");
        for f in Finger::ALL {
            let joints = f.joints();
            for (i, j) in joints.iter().enumerate() {
                let u = parsed.joint(&format!("{}_joint", j.name()));
                assert_eq!(u.joint_type, JointType::Revolute);
                assert_eq!(u.child.link, j.name());
                let parent = if i == 0 { "Wrist" } else { joints[i - 1].name() };
                assert_eq!(u.parent.link, parent);
                let axis = Vector3::from(u.axis.xyz.0);
                assert!((axis.norm() - 1.0).abs() < 1e-14);
                assert!((axis - model.chain(f).local_axis(i)).norm() < 1e-14);
            }
            let tip = parsed.joint(&format!("{}_joint", tip_name(f)));
            assert_eq!(tip.joint_type, JointType::Fixed);
            assert_eq!(tip.parent.link, joints.last().unwrap().name());
            assert_eq!(tip.child.link, tip_name(f));
        }
        // Every link but the root is the child of exactly one joint.
        let mut children: Vec<&str> = robot.joints.iter().map(|j| j.child.link.as_str()).collect();
        children.sort();
        children.dedup();
        assert_eq!(children.len(), 29);
        assert!(robot.links.iter().any(|l| l.name == "Wrist"));
        assert!(!children.contains(&"Wrist"));
    }
}

#[test]
fn urdf_limits_and_mimics_are_the_models() {
    let model = HandModel::builder()
        .safe_limits(JointId::IndexPIP, Some((0.0, 1.2)))
        .safe_limits(JointId::MiddleMCP_FE, Some((-0.05, 1.0)))
        .build()
        .unwrap();
    for modality in Modality::ALL {
        let parsed = Parsed::new(&export_urdf(&model, modality, "Hand"));
        let mm = model.modality(modality);
        let resolved = mm.resolved();
        let mut frozen = 0;
        for j in JointId::ALL {
            let u = parsed.joint(&format!("{}_joint", j.name()));
            let (lower, upper) = (u.limit.lower, u.limit.upper);
            match resolved.dependency(j) {
                Dependency::Independent { coordinate } => {
                    let b = &mm.bounds()[coordinate];
                    assert_eq!((lower, upper), (b.lower.value, b.upper.value), "{modality} {j}");
                    assert!(u.mimic.is_none(), "{modality} {j}");
                }
                Dependency::Coupled { coordinate, a, b } => {
                    let (lo, hi) = model.limits().joint_range(j);
                    assert_eq!((lower, upper), (lo.value, hi.value), "{modality} {j}");
                    let m = u.mimic.as_ref().unwrap_or_else(|| panic!("{modality} {j}: no mimic"));
                    assert_eq!(m.joint, format!("{}_joint", resolved.coordinates()[coordinate].name()));
                    assert_eq!((m.multiplier, m.offset), (Some(a), Some(b)), "{modality} {j}");
                }
                Dependency::Frozen { value } => {
                    frozen += 1;
                    let (lo, hi) = model.limits().joint_range(j);
                    assert_eq!((lower, upper), (lo.value, hi.value), "{modality} {j}");
                    let m = u.mimic.as_ref().unwrap_or_else(|| panic!("{modality} {j}: no mimic"));
                    assert_eq!((m.multiplier, m.offset), (Some(0.0), Some(value)), "{modality} {j}");
                    let leader: JointId = m.joint.strip_suffix("_joint").unwrap().parse().unwrap();
                    assert!(resolved.coordinate_index(leader).is_some(), "{modality} {j}");
                    let same_finger = resolved.coordinates().iter().any(|c| c.finger() == j.finger());
                    assert!(!same_finger || leader.finger() == j.finger(), "{modality} {j}");
                }
            }
        }
        let expected_frozen = JointId::ALL
            .iter()
            .filter(|&&j| matches!(resolved.dependency(j), Dependency::Frozen { .. }))
            .count();
        assert_eq!(frozen, expected_frozen);
        if modality == Modality::MiddleExercise {
            assert!(frozen > 0, "the middle exercise freezes the index");
        }
    }
}

#[test]
fn robot_name_is_escaped_and_the_document_is_well_formed() {
    let model = HandModel::default_median_male();
    let name = "Patient \"A\" <left> & 'co'";
    let xml = export_urdf(&model, Modality::Prismatic, name);
    let parsed = Parsed::new(&xml);
    assert_eq!(parsed.robot.name, name);
    assert!(!xml.contains("<left>"));
}

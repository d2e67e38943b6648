//! Model geometry through the public API, in the hand frame: what beta1 does (DESIGN.md
//! section 3, paper Table 5), the thumb metacarpal length, and stored versions keeping the
//! geometry rules they were made with.

use handmodel::proto::{self, model_ref::Source, pose_input::Angles};
use nalgebra::{Rotation3, Unit, UnitQuaternion, Vector3};
use serde_json::Value;
use tonic::Code;

use crate::helpers::*;

const SCALING_UNIFORM: i32 = 2;
const FINGER_THUMB: i32 = 5;
const THUMB_TMC_FE: i32 = 21;
const THUMB_MCP: i32 = 23;

/// `default_fingers.csv`: beta1..beta4 (deg) of index, middle, ring, little, and the Buchholz
/// metacarpal coefficients (segment_ratios_buchholz1992.csv).
const DEFAULT_BETAS_DEG: [[f64; 4]; 4] = [
    [2.0, 0.0, 7.0, -3.0],
    [0.0, -0.12, 4.20, 0.0],
    [0.0, -1.25, 0.48, 0.0],
    [0.0, 1.31, 1.64, 0.0],
];

fn v3(v: Option<&proto::Vector3>) -> Vector3<f64> {
    let v = v.expect("vector");
    Vector3::new(v.x, v.y, v.z)
}

fn quat(q: Option<&proto::Quaternion>) -> UnitQuaternion<f64> {
    let q = q.expect("quaternion");
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z))
}

fn centre(r: &proto::ForwardKinematicsResponse, joint: i32) -> Vector3<f64> {
    let f = r
        .joint_frames
        .iter()
        .find(|f| f.joint == joint)
        .expect("the joint's frame");
    v3(f.pose.as_ref().expect("pose").position.as_ref())
}

fn tip(r: &proto::ForwardKinematicsResponse, finger: i32) -> (Vector3<f64>, UnitQuaternion<f64>) {
    let t = r.tips.iter().find(|t| t.finger == finger).expect("the finger's tip");
    let pose = t.pose.as_ref().expect("pose");
    (v3(pose.position.as_ref()), quat(pose.orientation.as_ref()))
}

fn betas(finger: i32, deg: [f64; 4]) -> proto::FingerBetas {
    proto::FingerBetas {
        finger,
        betas_rad: deg.iter().map(|d| d.to_radians()).collect(),
    }
}

fn model_ref(source: Source) -> Option<proto::ModelRef> {
    Some(proto::ModelRef { source: Some(source) })
}

fn joints(values: Vec<proto::JointValue>) -> Option<proto::PoseInput> {
    Some(proto::PoseInput {
        angles: Some(Angles::Joints(proto::JointAngles { values })),
    })
}

fn coordinates(values: Vec<proto::JointValue>) -> Option<proto::PoseInput> {
    Some(proto::PoseInput {
        angles: Some(Angles::Q(proto::Coordinates { values })),
    })
}

async fn fk_at(app: &TestApp, model: Source, input: Option<proto::PoseInput>) -> proto::ForwardKinematicsResponse {
    app.kinematics()
        .forward_kinematics(proto::ForwardKinematicsRequest {
            model: model_ref(model),
            modality: 0,
            input,
            clamp: false,
            include_joint_frames: true,
            include_joint_angles: false,
        })
        .await
        .expect("forward kinematics")
        .into_inner()
}

async fn batch_fk(
    app: &TestApp,
    model: Source,
    inputs: Vec<proto::PoseInput>,
) -> Vec<proto::ForwardKinematicsResponse> {
    let n = inputs.len();
    let mut stream = app
        .kinematics()
        .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
            model: model_ref(model),
            modality: 0,
            inputs,
            clamp: false,
            include_joint_frames: true,
            include_joint_angles: false,
        })
        .await
        .expect("batch forward kinematics")
        .into_inner();
    let mut out = Vec::with_capacity(n);
    while let Some(chunk) = stream.message().await.expect("a chunk") {
        assert_eq!(chunk.offset as usize, out.len());
        out.extend(chunk.results);
    }
    assert_eq!(out.len(), n);
    out
}

fn linspace_deg(lo: f64, hi: f64, n: usize, i: usize) -> f64 {
    (lo + (hi - lo) * i as f64 / (n - 1) as f64).to_radians()
}

/// Reference README, figures of seed 000: the index of Table 4 (uniform scaling at 174 mm, betas
/// 2/0/7/-3 deg) against the same hand with all betas 0, same joint angles, circular grasp. The
/// MCP centre moves by 2.2130e-3 m at every point of the paper's 40 x 40 x 40 grid; at
/// MCP_FE = 90 deg, CMC = 0, AA = 0 the tip moves by 4.9641e-3 m, 10.494 % of the Table 4
/// model's tip distance from the base origin (the CMC joint centre).
#[tokio::test]
async fn the_papers_curvature_figures_hold_in_the_hand_frame() {
    let app = TestApp::spawn().await;
    let hand = |deg: [f64; 4]| {
        let mut s = spec(RIGHT, 0.174);
        s.scaling_method = SCALING_UNIFORM;
        s.betas = vec![betas(FINGER_INDEX, deg)];
        Source::InlineSpec(s)
    };
    let (curved, straight) = (hand([2.0, 0.0, 7.0, -3.0]), hand([0.0; 4]));
    // Index CMC = little CMC coordinate / 3 through the palmar-arc couplings (2/3, 1/2, 1).
    let grid: Vec<proto::PoseInput> = (0..64_000)
        .map(|i| {
            let (a, rest) = (i % 40, i / 40);
            let (f, c) = (rest % 40, rest / 40);
            coordinates(vec![
                jv(INDEX_MCP_AA, linspace_deg(-14.326, 14.936, 40, a)),
                jv(INDEX_MCP_FE, linspace_deg(-9.254, 89.824, 40, f)),
                jv(LITTLE_CMC, 3.0 * linspace_deg(0.125, 4.976, 40, c)),
            ])
            .expect("input")
        })
        .collect();
    let a = batch_fk(&app, curved.clone(), grid.clone()).await;
    let b = batch_fk(&app, straight.clone(), grid).await;
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for (x, y) in a.iter().zip(&b) {
        let d = (centre(x, INDEX_MCP_FE) - centre(y, INDEX_MCP_FE)).norm();
        lo = lo.min(d);
        hi = hi.max(d);
    }
    println!("MCP moved by {lo:.7e} .. {hi:.7e} m over 64,000 grid points");
    assert!(
        (lo - 2.2130e-3).abs() <= 1e-7 && (hi - 2.2130e-3).abs() <= 1e-7,
        "{lo} .. {hi}"
    );

    let pose = || {
        coordinates(vec![
            jv(INDEX_MCP_FE, 90f64.to_radians()),
            jv(INDEX_MCP_AA, 0.0),
            jv(LITTLE_CMC, 0.0),
        ])
    };
    let (x, y) = (fk_at(&app, curved, pose()).await, fk_at(&app, straight, pose()).await);
    let moved = (tip(&x, FINGER_INDEX).0 - tip(&y, FINGER_INDEX).0).norm();
    let base_origin = centre(&x, 1);
    let relative = moved / (tip(&x, FINGER_INDEX).0 - base_origin).norm() * 100.0;
    println!("TIP moved by {moved:.7e} m, {relative:.4} % of its distance from the base origin");
    assert!((moved - 4.9641e-3).abs() <= 1e-7, "{moved}");
    assert!((relative - 10.494).abs() <= 0.005, "{relative} %");
}

/// Every long finger: beta1 + 5 deg turns the finger about its CMC axis by -5 deg (towards
/// extension: positive CMC angles flex), so the MCP centre moves by 2 L1 sin(2.5 deg) and the
/// PIP, DIP and tip turn rigidly with it, at neutral and flexed; the other fingers stay.
#[tokio::test]
async fn raising_beta1_turns_each_long_finger_towards_extension_about_its_cmc_axis() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-BETA1").await;
    let base = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let flexed = |f: i32| {
        let b = (f - 1) * 5;
        vec![
            jv(b + 1, 0.03),
            jv(b + 2, 0.6),
            jv(b + 3, 0.1),
            jv(b + 4, 0.45),
            jv(b + 5, 0.3),
        ]
    };
    let mut worst = 0.0f64;
    for finger in 1..=4 {
        let mut s = spec(RIGHT, 0.185);
        let mut deg = DEFAULT_BETAS_DEG[finger as usize - 1];
        deg[0] += 5.0;
        s.betas = vec![betas(finger, deg)];
        let raised = app.create_model(&patient.name, s).await;
        let l1 = base
            .provenance
            .as_ref()
            .expect("provenance")
            .segments
            .iter()
            .find(|x| x.finger == finger && x.segment == 1)
            .expect("L1")
            .length_m;
        let cmc = (finger - 1) * 5 + 1;
        let version = |v: &proto::ModelVersion| Source::Version(v.name.clone());
        // The CMC axis: the line about which the tip turns when only the CMC moves.
        let at_zero = fk_at(&app, version(&base), joints(vec![])).await;
        let at_cmc = fk_at(&app, version(&base), joints(vec![jv(cmc, 0.05)])).await;
        let turn = tip(&at_cmc, finger).1 * tip(&at_zero, finger).1.inverse();
        let axis: Unit<Vector3<f64>> = turn.axis().expect("the CMC turns the tip");
        assert!(
            (turn.angle() - 0.05).abs() < 1e-12,
            "positive CMC angles turn about +axis"
        );
        let pivot = centre(&at_zero, cmc);
        let about = Rotation3::from_axis_angle(&axis, -5f64.to_radians());
        let turned = |p: Vector3<f64>| pivot + about * (p - pivot);
        for pose in [vec![], flexed(finger)] {
            let (old, new) = (
                fk_at(&app, version(&base), joints(pose.clone())).await,
                fk_at(&app, version(&raised), joints(pose.clone())).await,
            );
            if pose.is_empty() {
                let moved = (centre(&new, cmc + 1) - centre(&old, cmc + 1)).norm();
                let want = 2.0 * l1 * 2.5f64.to_radians().sin();
                assert!(
                    (moved - want).abs() < 1e-9,
                    "finger {finger}: MCP moved {moved} m, want {want} m"
                );
            }
            for joint in cmc..cmc + 5 {
                let e = (centre(&new, joint) - turned(centre(&old, joint))).norm();
                worst = worst.max(e);
                assert!(
                    e < 1e-9,
                    "finger {finger}, joint {joint}: {e} m off the turned position"
                );
            }
            let (p_old, q_old) = tip(&old, finger);
            let (p_new, q_new) = tip(&new, finger);
            assert!((p_new - turned(p_old)).norm() < 1e-9, "finger {finger} tip");
            let q_want = UnitQuaternion::from_rotation_matrix(&about) * q_old;
            assert!(q_new.angle_to(&q_want) < 1e-9, "finger {finger} tip orientation");
            for other in (1..=5).filter(|&o| o != finger) {
                assert!(
                    (tip(&new, other).0 - tip(&old, other).0).norm() < 1e-15,
                    "finger {other} moved"
                );
            }
        }
    }
    println!("beta1 + 5 deg: largest distance from the rigidly turned finger {worst:.2e} m");
}

/// DESIGN.md section 3: the thumb metacarpal length (provenance segment 1 of the thumb) is the
/// distance from the TMC_FE axis point to the MCP centre in the service's own FK, for Buchholz
/// scaling and for a measured override, either hand; uniform scaling at 174 mm keeps the URDF
/// thumb (44.59 mm); a length not longer than the scaled TMC offset is refused.
#[tokio::test]
async fn the_thumb_metacarpal_is_the_stored_length_from_tmc_fe_to_the_mcp() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-THUMB").await;
    let overridden = |side: i32, hl: f64, length_m: f64| {
        let mut s = spec(side, hl);
        s.segment_overrides = vec![proto::SegmentOverride {
            finger: FINGER_THUMB,
            segment: 1,
            length_m,
        }];
        s
    };
    let uniform = {
        let mut s = spec(RIGHT, 0.174);
        s.scaling_method = SCALING_UNIFORM;
        s
    };
    // The seed URDF's TMC_FE -> TMC_AA and TMC_AA -> MCP offsets (seed_urdf_joints.csv).
    let urdf = (Vector3::new(0.00588, -0.00192, -0.00469) + Vector3::new(0.01781, -0.03267, -0.0105)).norm();
    for (what, s, want) in [
        ("Buchholz 185 mm, right", spec(RIGHT, 0.185), Some(0.251 * 0.185)),
        ("Buchholz 200 mm, left", spec(LEFT, 0.2), Some(0.251 * 0.2)),
        ("measured 45 mm, right", overridden(RIGHT, 0.174, 0.045), Some(0.045)),
        ("measured 41 mm, left", overridden(LEFT, 0.19, 0.041), Some(0.041)),
        ("uniform 174 mm", uniform, Some(urdf)),
    ] {
        let v = app.create_model(&patient.name, s).await;
        let stored = v
            .provenance
            .as_ref()
            .expect("provenance")
            .segments
            .iter()
            .find(|x| x.finger == FINGER_THUMB && x.segment == 1)
            .expect("thumb metacarpal")
            .length_m;
        if let Some(want) = want {
            assert!((stored - want).abs() < 1e-12, "{what}: stored {stored}, want {want}");
        }
        let r = fk_at(&app, Source::Version(v.name.clone()), joints(vec![])).await;
        let got = (centre(&r, THUMB_MCP) - centre(&r, THUMB_TMC_FE)).norm();
        println!("{what}: TMC_FE -> MCP {got:.9} m, stored {stored:.9} m");
        assert!(
            (got - stored).abs() < 1e-9,
            "{what}: TMC_FE -> MCP {got} m, stored {stored} m"
        );
    }
    // The scaled TMC_FE -> TMC_AA offset at 200 mm: 7.76 mm x 200/174 = 8.92 mm.
    for length in [0.0089, 0.005] {
        let e = app
            .models()
            .create_model_version(proto::CreateModelVersionRequest {
                parent: patient.name.clone(),
                request_id: String::new(),
                spec: Some(overridden(RIGHT, 0.2, length)),
                changed_by: "test".to_owned(),
                reason: "too short".to_owned(),
            })
            .await
            .unwrap_err();
        assert_error(
            &e,
            Code::InvalidArgument,
            "spec.segment_overrides[0].length_m",
            "THUMB_METACARPAL_TOO_SHORT",
        );
    }
}

fn fixture_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pre_geometry_rules")
}

fn xyz(v: &Value) -> Vector3<f64> {
    let a = v.as_array().expect("[x, y, z]");
    Vector3::new(a[0].as_f64().unwrap(), a[1].as_f64().unwrap(), a[2].as_f64().unwrap())
}

/// Largest distance between the joint and tip positions the old server answered (`recorded`)
/// and `r`.
fn largest_difference(recorded: &Value, r: &proto::ForwardKinematicsResponse) -> f64 {
    let mut worst = 0.0f64;
    for f in recorded["frames"].as_array().expect("frames") {
        let joint = f[0].as_i64().unwrap() as i32;
        worst = worst.max((centre(r, joint) - xyz(&f[1])).norm());
    }
    for t in recorded["tips"].as_array().expect("tips") {
        let finger = t[0].as_i64().unwrap() as i32;
        worst = worst.max((tip(r, finger).0 - xyz(&t[1])).norm());
    }
    worst
}

fn recorded_pose(recorded: &Value) -> Vec<proto::JointValue> {
    recorded["joints"]
        .as_array()
        .expect("joints")
        .iter()
        .map(|j| jv(j[0].as_i64().unwrap() as i32, j[1].as_f64().unwrap()))
        .collect()
}

/// Versions stored by the server before the geometry rules were recorded (the fixture's
/// database, written by that server) are served by the first rules: their FK is what that server
/// answered, to 1e-12 m, and their provenance says rules 1. The same spec created again gets the
/// current rules (2) and the new geometry; ApplyCalibration on an old version keeps rules 1.
#[tokio::test]
async fn versions_stored_before_the_geometry_rules_keep_their_geometry() {
    let dir = fixture_dir();
    let fixture: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("fk.json")).expect("fk.json")).expect("JSON");
    let key = fixture["key"].as_str().expect("key");
    let app = TestApp::spawn_on_copy_of(&dir.join("versions.db"), key).await;
    let versions = fixture["versions"].as_array().expect("versions");
    assert_eq!(versions.len(), 3);
    let mut moved_by_rules = Vec::new();
    for v in versions {
        let name = v["name"].as_str().expect("name").to_owned();
        let stored = app
            .models()
            .get_model_version(proto::GetModelVersionRequest { name: name.clone() })
            .await
            .expect("the old version reads")
            .into_inner();
        assert_eq!(
            stored.provenance.as_ref().expect("provenance").geometry_rules,
            1,
            "{name}"
        );
        let again = app
            .create_model(fixture["patient"].as_str().unwrap(), stored.spec.clone().expect("spec"))
            .await;
        assert_eq!(again.provenance.as_ref().expect("provenance").geometry_rules, 2);
        let mut changed = 0.0f64;
        for pose in v["poses"].as_array().expect("poses") {
            let old = fk_at(&app, Source::Version(name.clone()), joints(recorded_pose(pose))).await;
            let e = largest_difference(pose, &old);
            assert!(e < 1e-12, "{name}: {e} m from what it answered when it was stored");
            let new = fk_at(&app, Source::Version(again.name.clone()), joints(recorded_pose(pose))).await;
            changed = changed.max(largest_difference(pose, &new));
        }
        moved_by_rules.push(changed);
    }
    println!("the same specs under the current rules move by up to {moved_by_rules:?} m");
    // Non-default beta1 and a Buchholz or measured thumb move; the uniform 174 mm default does not.
    assert!(
        moved_by_rules[0] > 1e-3 && moved_by_rules[1] > 1e-3,
        "{moved_by_rules:?}"
    );
    assert!(moved_by_rules[2] < 1e-12, "{moved_by_rules:?}");

    // A calibration of an old version changes its joint's axis only.
    let first = &versions[0];
    let base = first["name"].as_str().unwrap();
    let recording = app
        .upload(orientation_upload(
            fixture["patient"].as_str().unwrap(),
            INDEX_DIP,
            RIGHT,
            &hinge_recording(7),
        ))
        .await
        .expect("upload");
    let applied = app
        .calibration()
        .apply_calibration(proto::ApplyCalibrationRequest {
            recording: recording.name,
            base_version: base.to_owned(),
            options: None,
            request_id: String::new(),
            changed_by: "test".to_owned(),
            accept_poor: false,
            accept_implausible: false,
        })
        .await
        .expect("applied")
        .into_inner()
        .version
        .expect("version");
    assert_eq!(applied.provenance.as_ref().expect("provenance").geometry_rules, 1);
    let neutral = &first["poses"][0];
    assert!(recorded_pose(neutral).is_empty());
    let r = fk_at(&app, Source::Version(applied.name.clone()), joints(vec![])).await;
    let e = largest_difference(neutral, &r);
    assert!(
        e < 1e-12,
        "the calibrated old version at neutral is {e} m from its base"
    );
}

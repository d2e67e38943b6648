//! Forward kinematics against the reference tables (shared/reference, copied into the tests).

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use handmodel::kinematics::dh::{chain_from_dh, table5_links};
use handmodel::kinematics::{Finger, Frame, HandModel, JointAngles, JointId, Modality, Side};
use nalgebra::{Point3, Rotation3, Translation3, Vector3};

/// `test_vectors_index_fk.csv`: joint angles (deg) CMC, MCP_FE, MCP_AA, PIP, DIP; tip (cm).
const INDEX_FK_VECTORS: [([f64; 5], [f64; 3]); 7] = [
    ([0.0, 0.0, 0.0, 0.0, 0.0], [14.892895, -0.088355, 0.0]),
    ([0.0, 90.0, 0.0, 67.5, 45.0], [2.453050, 4.044466, 0.0]),
    ([5.0, 45.0, 10.0, 30.0, 15.0], [9.105516, 7.700579, 1.292894]),
    ([2.0, 30.0, -12.0, 22.5, 15.0], [11.726863, 5.914527, -1.620196]),
    (
        [1.0001, 46.000325, 3.0001, 34.50024375, 23.0001625],
        [8.986454, 7.126066, 0.366298],
    ),
    (
        [3.0001, 30.000325, 12.0001, 22.50024375, 15.0001625],
        [11.621786, 6.118346, 1.620207],
    ),
    ([0.0, -10.0, 15.0, 0.0, 0.0], [14.501113, -1.515689, 2.212102]),
];

const TABLE4_L_M: [f64; 4] = [0.0634, 0.0426, 0.0251, 0.0180];

fn table4_betas() -> [f64; 4] {
    [2.0f64, 0.0, 7.0, -3.0].map(f64::to_radians)
}

fn deg5(a: [f64; 5]) -> [f64; 5] {
    a.map(f64::to_radians)
}

#[test]
fn index_chain_matches_every_reference_vector_to_1e6_cm() {
    let (links, tip) = table5_links(TABLE4_L_M, table4_betas());
    let chain = chain_from_dh(&Frame::identity(), &links, &tip);
    for (angles, expected_cm) in INDEX_FK_VECTORS {
        let p = chain.tip_position(&deg5(angles)) * 100.0;
        let e = Vector3::from(expected_cm);
        assert!(
            (p - e).amax() < 1e-6,
            "angles {angles:?}: got {p:?} cm, expected {e:?} cm"
        );
        let mut frames = [Frame::identity(); 5];
        let tip_frame = chain.frames(&deg5(angles), &mut frames);
        assert!((tip_frame.translation.vector * 100.0 - e).amax() < 1e-6);
    }
    // The joint positions printed with the first rows.
    let mut frames = [Frame::identity(); 5];
    chain.frames(&[0.0; 5], &mut frames);
    let cm = |f: &Frame| f.translation.vector * 100.0;
    assert!((cm(&frames[1]) - Vector3::new(6.336138, -0.221263, 0.0)).amax() < 1e-6);
    assert!((cm(&frames[3]) - Vector3::new(10.593543, -0.369935, 0.0)).amax() < 1e-6);
    assert!((cm(&frames[4]) - Vector3::new(13.093991, -0.151174, 0.0)).amax() < 1e-6);
    chain.frames(&deg5([5.0, 45.0, 10.0, 30.0, 15.0]), &mut frames);
    assert!((cm(&frames[1]) - Vector3::new(6.331311, 0.331810, 0.0)).amax() < 1e-6);
    assert!((cm(&frames[3]) - Vector3::new(9.138502, 3.449511, 0.739741)).amax() < 1e-6);
}

/// Reference README: beta = (2, 0, 7, -3) deg against beta = 0, same angles, circular grasp.
#[test]
fn finger_curvature_effect_matches_the_paper() {
    let curved = {
        let (links, tip) = table5_links(TABLE4_L_M, table4_betas());
        chain_from_dh(&Frame::identity(), &links, &tip)
    };
    let straight = {
        let (links, tip) = table5_links(TABLE4_L_M, [0.0; 4]);
        chain_from_dh(&Frame::identity(), &links, &tip)
    };
    for step in 0..=20 {
        let fe = (-10.0 + 5.0 * step as f64).to_radians();
        for aa in [-15.0f64, 0.0, 15.0] {
            let theta = [0.0, fe, aa.to_radians(), 0.75 * fe, 0.5 * fe];
            let (mut a, mut b) = ([Frame::identity(); 5], [Frame::identity(); 5]);
            curved.frames(&theta, &mut a);
            straight.frames(&theta, &mut b);
            let mcp = (a[1].translation.vector - b[1].translation.vector).norm() * 100.0;
            assert!((mcp - 0.2213).abs() < 5e-5, "MCP distance {mcp} cm");
        }
    }
    let theta = [0.0, 90f64.to_radians(), 0.0, 67.5f64.to_radians(), 45f64.to_radians()];
    let tip = (curved.tip_position(&theta) - straight.tip_position(&theta)).norm() * 100.0;
    assert!((tip - 0.4964).abs() < 5e-5, "TIP distance {tip} cm");
    let relative = tip / (curved.tip_position(&theta).norm() * 100.0) * 100.0;
    assert!((relative - 10.49).abs() < 5e-3, "relative {relative} %");
}

struct UrdfJoint {
    xyz: [f64; 3],
    rpy: [f64; 3],
}

/// Origins of `seed_urdf_joints.csv` for the chain checks (a copy kept with the test, so the test
/// does not read the compiled table it checks).
fn urdf(name: &str) -> UrdfJoint {
    // The URDF prints truncated pi and -pi/2.
    #[allow(clippy::approx_constant)]
    const W: [f64; 3] = [3.14159, -1.57079, 3.14159];
    const Z: [f64; 3] = [0.0; 3];
    let (xyz, rpy) = match name {
        "IndexCMC" => ([0.00018, -0.01917, 0.01305], W),
        "IndexMCP_FE" => ([0.00912, -0.06174, 0.01116], Z),
        "IndexPIP" => ([0.00751, -0.04127, 0.00732], Z),
        "IndexDIP" => ([0.00333, -0.02488, 0.00122], Z),
        "MiddleCMC" => ([-0.00246, -0.01533, 0.00385], W),
        "MiddleMCP_FE" => ([0.00085, -0.06524, 0.00901], Z),
        "MiddlePIP" => ([0.00165, -0.04421, 0.00623], Z),
        "MiddleDIP" => ([0.00136, -0.02904, 0.00195], Z),
        "RingCMC" => ([-0.00157, -0.01755, -0.00636], W),
        "RingMCP_FE" => ([-0.00351, -0.06171, 0.00408], Z),
        "RingPIP" => ([-0.00352, -0.04025, 0.00134], Z),
        "RingDIP" => ([-0.00231, -0.02478, 0.00056], Z),
        "LittleCMC" => ([-0.00157, -0.01755, -0.01315], W),
        "LittleMCP_FE" => ([-0.00635, -0.05361, -0.00496], Z),
        "LittlePIP" => ([-0.00527, -0.03556, -0.00287], Z),
        "LittleDIP" => ([-0.00287, -0.02067, -0.00224], Z),
        "trapezium" => ([0.00798, -0.01962, 0.01927], W),
        "ThumbTMC_AA" => ([0.00588, -0.00192, -0.00469], Z),
        "ThumbMCP" => ([0.01781, -0.03267, -0.0105], Z),
        "ThumbIP" => ([0.014, -0.0259, -0.0101], Z),
        other => panic!("no URDF row {other}"),
    };
    UrdfJoint { xyz, rpy }
}

/// Joint centres of one chain at neutral by composing the URDF origins.
fn urdf_centres(names: &[&str]) -> Vec<Vector3<f64>> {
    let mut t = Frame::identity();
    names
        .iter()
        .map(|n| {
            let j = urdf(n);
            t *= Frame::from_parts(
                Translation3::from(Vector3::from(j.xyz)),
                Rotation3::from_euler_angles(j.rpy[0], j.rpy[1], j.rpy[2]),
            );
            t.translation.vector
        })
        .collect()
}

#[test]
fn default_model_sits_on_the_seed_urdf_at_neutral() {
    let model = HandModel::default_median_male();
    let pose = model.forward(&JointAngles::ZERO);
    for f in Finger::LONG {
        let names: Vec<String> = ["CMC", "MCP_FE", "PIP", "DIP"]
            .iter()
            .map(|s| format!("{f}{s}"))
            .collect();
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        let centres = urdf_centres(&names);
        let joints = f.joints();
        // CMC axis line passes within 0.1 mm of the URDF CMC origin.
        let (axis, point) = model.chain(f).neutral_axis(0);
        let d = centres[0] - point;
        let off_line = (d - axis * axis.dot(&d)).norm();
        assert!(off_line < 1e-4, "{f} CMC axis {off_line} m off the URDF origin");
        let mcp = (pose.joint(joints[1]).translation.vector - centres[1]).norm();
        assert!(mcp < 1e-4, "{f} MCP {mcp} m");
        let pip = (pose.joint(joints[3]).translation.vector - centres[2]).norm();
        let dip = (pose.joint(joints[4]).translation.vector - centres[3]).norm();
        assert!(pip < 1.5e-3 && dip < 1.5e-3, "{f} PIP {pip} m, DIP {dip} m");
    }
    let thumb = urdf_centres(&["trapezium", "ThumbTMC_AA", "ThumbMCP", "ThumbIP"]);
    for (j, c) in Finger::Thumb.joints().iter().zip(&thumb) {
        assert!((pose.joint(*j).translation.vector - c).norm() < 1e-9, "{j}");
    }
    let ip_dir = (thumb[3] - thumb[2]).normalize();
    let tip = pose.tip(Finger::Thumb).translation.vector;
    assert!((tip - (thumb[3] + ip_dir * 0.0251)).norm() < 1e-9);
}

#[test]
fn a_left_hand_is_the_mirror_of_the_right() {
    let right = HandModel::default_median_male();
    let left = HandModel::builder().side(Side::Left).build().unwrap();
    let mirror = nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
    let m = right.modality(Modality::Circular);
    for k in 0..50 {
        let q: Vec<f64> = m
            .bounds()
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let t = ((k * 7 + i * 3) % 11) as f64 / 10.0;
                b.lower.value + t * (b.upper.value - b.lower.value)
            })
            .collect();
        let theta = m.joint_angles(&q).unwrap();
        let (pr, pl) = (right.forward(&theta), left.forward(&theta));
        for (a, b) in pr.joints.iter().chain(&pr.tips).zip(pl.joints.iter().chain(&pl.tips)) {
            assert!((mirror * a.translation.vector - b.translation.vector).norm() < 1e-12);
            let r = mirror * a.rotation.matrix() * mirror;
            assert!((r - b.rotation.matrix()).amax() < 1e-12);
        }
    }
    // Flexion stays positive: flexing moves both index tips towards the palm alike.
    let mut theta = JointAngles::ZERO;
    theta.set(JointId::IndexMCP_FE, 1.0);
    let (tr, tl) = (
        right.tip_position(Finger::Index, &theta),
        left.tip_position(Finger::Index, &theta),
    );
    assert!((tr.x - tl.x).abs() < 1e-12 && (tr.y - tl.y).abs() < 1e-12 && (tr.z + tl.z).abs() < 1e-12);
    let _ = Point3::<f64>::origin();
}

/// The model is shared by reference (or `Arc`) across request threads.
#[test]
fn the_model_is_send_and_sync() {
    fn shared<T: Send + Sync + 'static>() {}
    shared::<HandModel>();
    let model = std::sync::Arc::new(HandModel::default_median_male());
    let handles: Vec<_> = (0..2)
        .map(|k| {
            let model = model.clone();
            std::thread::spawn(move || {
                let mut theta = JointAngles::ZERO;
                theta.set(JointId::IndexMCP_FE, 0.1 * k as f64);
                model.tip_position(Finger::Index, &theta)
            })
        })
        .collect();
    let tips: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    assert!((tips[0] - tips[1]).norm() > 1e-3);
}

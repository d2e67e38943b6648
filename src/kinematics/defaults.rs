//! The default (median male) tables, compiled into the crate from `shared/reference/`.
//! Every row keeps the provenance column of its source file.

use super::joint::{Finger, JointId};

/// One row of `default_fingers.csv`: lengths in centimetres and angles in degrees, as printed.
pub struct FingerRow {
    pub finger: Finger,
    pub l_cm: [f64; 4],
    pub beta_deg: [f64; 4],
    pub source: &'static str,
}

pub const DEFAULT_FINGERS: [FingerRow; 4] = [
    FingerRow {
        finger: Finger::Index,
        l_cm: [6.34, 4.26, 2.51, 1.80],
        beta_deg: [2.0, 0.0, 7.0, -3.0],
        source: "paper Table 4 (measured on the 50th percentile male model)",
    },
    FingerRow {
        finger: Finger::Middle,
        l_cm: [6.5865, 4.4677, 2.9137, 1.851],
        beta_deg: [0.0, -0.12, 4.20, 0.0],
        source: "L1-L3 and beta2/beta3 derived from the seed URDF joint origins; L4 = L3 x 0.108/0.170 (Buchholz 1992 distal/middle); beta1 and beta4 unknown (0)",
    },
    FingerRow {
        finger: Finger::Ring,
        l_cm: [6.1944, 4.0426, 2.4894, 1.614],
        beta_deg: [0.0, -1.25, 0.48, 0.0],
        source: "as middle; L4 = L3 x 0.107/0.165",
    },
    FingerRow {
        finger: Finger::Little,
        l_cm: [5.4212, 3.6063, 2.0988, 1.668],
        beta_deg: [0.0, 1.31, 1.64, 0.0],
        source: "as middle; L4 = L3 x 0.093/0.117",
    },
];

/// One joint of `seed_urdf_joints.csv` (metres, radians as printed in the URDF).
pub struct UrdfJointRow {
    pub name: &'static str,
    pub parent_link: &'static str,
    pub origin_xyz: [f64; 3],
    pub origin_rpy: [f64; 3],
    pub axis: [f64; 3],
}

// The URDF prints these truncated values of pi and -pi/2; the model reproduces the URDF as printed.
#[allow(clippy::approx_constant)]
const WRIST_RPY: [f64; 3] = [3.14159, -1.57079, 3.14159];
const NO_RPY: [f64; 3] = [0.0, 0.0, 0.0];

macro_rules! urdf {
    ($name:literal, $parent:literal, $xyz:expr, $rpy:expr, $axis:expr) => {
        UrdfJointRow {
            name: $name,
            parent_link: $parent,
            origin_xyz: $xyz,
            origin_rpy: $rpy,
            axis: $axis,
        }
    };
}

/// Source: the seed project's `hand9dof.urdf` (`shared/reference/seed/`), joint by joint.
pub const SEED_URDF_SOURCE: &str = "seed URDF hand9dof.urdf (shared/reference/seed_urdf_joints.csv)";

pub const SEED_URDF_JOINTS: [UrdfJointRow; 25] = [
    urdf!(
        "IndexCMC",
        "Wrist",
        [0.00018, -0.01917, 0.01305],
        WRIST_RPY,
        [0.988, 0.153, 0.008]
    ),
    urdf!(
        "IndexMCP_FE",
        "IndexCMC",
        [0.00912, -0.06174, 0.01116],
        NO_RPY,
        [0.988, 0.153, 0.008]
    ),
    urdf!(
        "IndexMCP_AA",
        "IndexMCP_FE",
        [0.0, 0.0, 0.0],
        NO_RPY,
        [-0.03, 0.14099, 0.99]
    ),
    urdf!(
        "IndexPIP",
        "IndexMCP_AA",
        [0.00751, -0.04127, 0.00732],
        NO_RPY,
        [0.988, 0.153, 0.008]
    ),
    urdf!(
        "IndexDIP",
        "IndexPIP",
        [0.00333, -0.02488, 0.00122],
        NO_RPY,
        [0.988, 0.153, 0.008]
    ),
    urdf!(
        "MiddleCMC",
        "Wrist",
        [-0.00246, -0.01533, 0.00385],
        WRIST_RPY,
        [0.98, 0.052, 0.194]
    ),
    urdf!(
        "MiddleMCP_FE",
        "MiddleCMC",
        [0.00085, -0.06524, 0.00901],
        NO_RPY,
        [0.98, 0.052, 0.194]
    ),
    urdf!(
        "MiddleMCP_AA",
        "MiddleMCP_FE",
        [0.0, 0.0, 0.0],
        NO_RPY,
        [-0.198, 0.082, 0.977]
    ),
    urdf!(
        "MiddlePIP",
        "MiddleMCP_AA",
        [0.00165, -0.04421, 0.00623],
        NO_RPY,
        [0.98, 0.052, 0.194]
    ),
    urdf!(
        "MiddleDIP",
        "MiddlePIP",
        [0.00136, -0.02904, 0.00195],
        NO_RPY,
        [0.98, 0.052, 0.194]
    ),
    urdf!(
        "RingCMC",
        "Wrist",
        [-0.00157, -0.01755, -0.00636],
        WRIST_RPY,
        [0.949, -0.07, 0.309]
    ),
    urdf!(
        "RingMCP_FE",
        "RingCMC",
        [-0.00351, -0.06171, 0.00408],
        NO_RPY,
        [0.949, -0.07, 0.309]
    ),
    urdf!(
        "RingMCP_AA",
        "RingMCP_FE",
        [0.0, 0.0, 0.0],
        NO_RPY,
        [-0.305, 0.063, 0.95]
    ),
    urdf!(
        "RingPIP",
        "RingMCP_AA",
        [-0.00352, -0.04025, 0.00134],
        NO_RPY,
        [0.949, -0.07, 0.309]
    ),
    urdf!(
        "RingDIP",
        "RingPIP",
        [-0.00231, -0.02478, 0.00056],
        NO_RPY,
        [0.949, -0.07, 0.309]
    ),
    urdf!(
        "LittleCMC",
        "Wrist",
        [-0.00157, -0.01755, -0.01315],
        WRIST_RPY,
        [0.898, -0.157, 0.412]
    ),
    urdf!(
        "LittleMCP_FE",
        "LittleCMC",
        [-0.00635, -0.05361, -0.00496],
        NO_RPY,
        [0.898, -0.157, 0.412]
    ),
    urdf!(
        "LittleMCP_AA",
        "LittleMCP_FE",
        [0.0, 0.0, 0.0],
        NO_RPY,
        [-0.422, -0.037, 0.906]
    ),
    urdf!(
        "LittlePIP",
        "LittleMCP_AA",
        [-0.00527, -0.03556, -0.00287],
        NO_RPY,
        [0.898, -0.157, 0.412]
    ),
    urdf!(
        "LittleDIP",
        "LittlePIP",
        [-0.00287, -0.02067, -0.00224],
        NO_RPY,
        [0.898, -0.157, 0.412]
    ),
    urdf!(
        "trapezium",
        "Wrist",
        [0.00798, -0.01962, 0.01927],
        WRIST_RPY,
        [0.0, 0.0, 1.0]
    ),
    urdf!(
        "ThumbTMC_FE",
        "trapezium",
        [0.0, 0.0, 0.0],
        NO_RPY,
        [0.028, 0.407, -0.913]
    ),
    urdf!(
        "ThumbTMC_AA",
        "ThumbTMC_FE",
        [0.00588, -0.00192, -0.00469],
        NO_RPY,
        [-0.496, 0.731, -0.468]
    ),
    urdf!(
        "ThumbMCP",
        "ThumbTMC_AA",
        [0.01781, -0.03267, -0.0105],
        NO_RPY,
        [0.028, 0.407, -0.913]
    ),
    urdf!(
        "ThumbIP",
        "ThumbMCP",
        [0.014, -0.0259, -0.0101],
        NO_RPY,
        [0.028, 0.407, -0.913]
    ),
];

/// The row of the trapezium's fixed joint in [`SEED_URDF_JOINTS`]: the long fingers' joints come
/// before it and the thumb's after it, each in [`JointId`] order (checked at compile time below).
const TRAPEZIUM_ROW: usize = 20;

/// The trapezium's fixed joint (wrist -> thumb base).
pub const URDF_TRAPEZIUM: &UrdfJointRow = &SEED_URDF_JOINTS[TRAPEZIUM_ROW];

const fn urdf_row(joint: JointId) -> usize {
    let i = joint.index();
    if i < TRAPEZIUM_ROW { i } else { i + 1 }
}

pub fn urdf_joint(joint: JointId) -> &'static UrdfJointRow {
    let rows: &'static [UrdfJointRow; 25] = &SEED_URDF_JOINTS;
    &rows[urdf_row(joint)]
}

const fn same_name(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    let mut i = 0;
    while i < a.len() {
        if a[i] != b[i] {
            return false;
        }
        i += 1;
    }
    true
}

// Every joint finds its own row, and the trapezium is where `URDF_TRAPEZIUM` takes it from.
const _: () = {
    let mut k = 0;
    while k < JointId::ALL.len() {
        let joint = JointId::ALL[k];
        assert!(same_name(SEED_URDF_JOINTS[urdf_row(joint)].name, joint.name()));
        k += 1;
    }
    assert!(same_name(URDF_TRAPEZIUM.name, "trapezium"));
};

/// Thumb tip beyond the IP joint along the MCP->IP direction (DESIGN.md section 3).
pub const THUMB_DISTAL_CM: f64 = 2.51;
pub const THUMB_DISTAL_SOURCE: &str =
    "Buchholz 1992 thumb distal/proximal ratio 0.158/0.196 x the seed URDF MCP->IP length";

/// One row of `joint_limits.csv` (degrees).
pub struct LimitRow {
    pub joint: JointId,
    pub anatomical_deg: (f64, f64),
    pub anatomical_source: &'static str,
    /// Bounds of the joint when it is an independent coordinate of the circular or prismatic grasp.
    pub modality_deg: Option<(f64, f64)>,
    pub modality_source: &'static str,
}

macro_rules! limit {
    ($j:ident, $lo:expr, $hi:expr, $src:literal, None, $msrc:literal) => {
        LimitRow {
            joint: JointId::$j,
            anatomical_deg: ($lo, $hi),
            anatomical_source: $src,
            modality_deg: None,
            modality_source: $msrc,
        }
    };
    ($j:ident, $lo:expr, $hi:expr, $src:literal, ($mlo:expr, $mhi:expr), $msrc:literal) => {
        LimitRow {
            joint: JointId::$j,
            anatomical_deg: ($lo, $hi),
            anatomical_source: $src,
            modality_deg: Some(($mlo, $mhi)),
            modality_source: $msrc,
        }
    };
}

/// In [`JointId`] order.
pub const JOINT_LIMITS: [LimitRow; 24] = [
    limit!(
        IndexCMC,
        0.0,
        5.0,
        "paper Table 3 (= seed URDF)",
        None,
        "dependent (Table 3)"
    ),
    limit!(
        IndexMCP_FE,
        -30.0,
        90.0,
        "paper Table 1: LB -10 plus LBD -20",
        (-10.0, 90.0),
        "paper Table 1 (independent)"
    ),
    limit!(
        IndexMCP_AA,
        -30.0,
        30.0,
        "paper Table 2: bounds -15/15 plus deficits -15/15",
        (-15.0, 15.0),
        "paper Table 2 (independent)"
    ),
    limit!(
        IndexPIP,
        -7.5,
        92.5,
        "paper Table 1: circular LB -7.5; UB 67.5 plus UBD 25",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        IndexDIP,
        -5.0,
        80.0,
        "paper Table 1: circular LB -5; UB 45 plus UBD 35",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        MiddleCMC,
        0.0,
        5.0,
        "paper Table 3 (= seed URDF)",
        None,
        "dependent (Table 3)"
    ),
    limit!(
        MiddleMCP_FE,
        -30.0,
        90.0,
        "paper Table 1: LB -10 plus LBD -20",
        (-10.0, 90.0),
        "paper Table 1 (independent)"
    ),
    limit!(
        MiddleMCP_AA,
        -20.0,
        20.0,
        "paper Table 2: bounds -3/3 plus deficits -17/17",
        None,
        "dependent (Table 2)"
    ),
    limit!(
        MiddlePIP,
        -7.5,
        92.5,
        "paper Table 1 (as index)",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        MiddleDIP,
        -5.0,
        80.0,
        "paper Table 1 (as index)",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        RingCMC,
        0.0,
        10.0,
        "paper Table 3 (= seed URDF)",
        None,
        "dependent (Table 3)"
    ),
    limit!(
        RingMCP_FE,
        -30.0,
        90.0,
        "paper Table 1: LB -10 plus LBD -20",
        (-10.0, 90.0),
        "paper Table 1 (independent)"
    ),
    limit!(
        RingMCP_AA,
        -22.5,
        22.5,
        "paper Table 2: bounds -7.5/7.5 plus deficits -15/15",
        None,
        "dependent (Table 2)"
    ),
    limit!(
        RingPIP,
        -7.5,
        92.5,
        "paper Table 1 (as index)",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        RingDIP,
        -5.0,
        80.0,
        "paper Table 1 (as index)",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        LittleCMC,
        0.0,
        15.0,
        "paper Table 3 (= seed URDF)",
        (0.0, 15.0),
        "paper Table 3 (independent)"
    ),
    limit!(
        LittleMCP_FE,
        -30.0,
        90.0,
        "paper Table 1: LB -10 plus LBD -20",
        (-10.0, 90.0),
        "paper Table 1 (independent)"
    ),
    limit!(
        LittleMCP_AA,
        -25.0,
        25.0,
        "paper Table 2: bounds -15/15 plus deficits -10/10",
        (-15.0, 15.0),
        "paper Table 2 (independent)"
    ),
    limit!(
        LittlePIP,
        -7.5,
        92.5,
        "paper Table 1 (as index)",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        LittleDIP,
        -5.0,
        80.0,
        "paper Table 1 (as index)",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        ThumbTMC_FE,
        -45.0,
        30.0,
        "paper Table 1: UB 26.5 plus UBD 3.5 (= seed URDF)",
        None,
        "dependent (Table 1)"
    ),
    limit!(
        ThumbTMC_AA,
        -25.0,
        25.0,
        "seed URDF",
        (-25.0, 25.0),
        "seed URDF (independent; the paper gives no table)"
    ),
    limit!(
        ThumbMCP,
        0.0,
        75.0,
        "paper Table 1: UB 65 plus UBD 10",
        (0.0, 65.0),
        "paper Table 1 (independent)"
    ),
    limit!(ThumbIP, -10.0, 85.0, "seed URDF", None, "dependent (Table 1)"),
];

/// One row of `couplings.csv`: `child = (k_num / k_den) * parent + b_deg`.
pub struct CouplingRow {
    pub child: JointId,
    pub parent: JointId,
    pub k_num: f64,
    pub k_den: f64,
    pub b_deg: f64,
    pub source: &'static str,
}

macro_rules! coupling {
    ($c:ident <- $p:ident, $n:literal / $d:literal, $b:literal, $src:literal) => {
        CouplingRow {
            child: JointId::$c,
            parent: JointId::$p,
            k_num: $n,
            k_den: $d,
            b_deg: $b,
            source: $src,
        }
    };
}

/// `k_exact` of `couplings.csv` is authoritative (the paper's equations, not its rounded tables).
pub const CIRCULAR: [CouplingRow; 15] = [
    coupling!(ThumbTMC_FE <- ThumbMCP, 11.0 / 10.0, -45.0, "paper eq 2.2"),
    coupling!(ThumbIP <- ThumbMCP, 5.0 / 4.0, 0.0, "paper eq 2.3"),
    coupling!(IndexPIP <- IndexMCP_FE, 3.0 / 4.0, 0.0, "paper eq 2.4"),
    coupling!(MiddlePIP <- MiddleMCP_FE, 3.0 / 4.0, 0.0, "paper eq 2.4"),
    coupling!(RingPIP <- RingMCP_FE, 3.0 / 4.0, 0.0, "paper eq 2.4"),
    coupling!(LittlePIP <- LittleMCP_FE, 3.0 / 4.0, 0.0, "paper eq 2.4"),
    coupling!(IndexDIP <- IndexMCP_FE, 1.0 / 2.0, 0.0, "paper eq 2.5"),
    coupling!(MiddleDIP <- MiddleMCP_FE, 1.0 / 2.0, 0.0, "paper eq 2.5"),
    coupling!(RingDIP <- RingMCP_FE, 1.0 / 2.0, 0.0, "paper eq 2.5"),
    coupling!(LittleDIP <- LittleMCP_FE, 1.0 / 2.0, 0.0, "paper eq 2.5"),
    coupling!(MiddleMCP_AA <- IndexMCP_AA, 1.0 / 5.0, 0.0, "paper eq 2.6"),
    coupling!(RingMCP_AA <- LittleMCP_AA, 1.0 / 2.0, 0.0, "paper eq 2.7"),
    coupling!(IndexCMC <- MiddleCMC, 1.0 / 1.0, 0.0, "paper eq 2.8"),
    coupling!(MiddleCMC <- RingCMC, 1.0 / 2.0, 0.0, "paper eq 2.9"),
    coupling!(RingCMC <- LittleCMC, 2.0 / 3.0, 0.0, "paper eq 2.10"),
];

pub const PRISMATIC: [CouplingRow; 15] = [
    coupling!(ThumbTMC_FE <- ThumbMCP, 11.0 / 10.0, -45.0, "paper eq 2.2"),
    coupling!(ThumbIP <- ThumbMCP, 5.0 / 6.0, 0.0, "paper eq 2.11"),
    coupling!(IndexPIP <- IndexMCP_FE, 2.0 / 3.0, 0.0, "paper eq 2.12"),
    coupling!(MiddlePIP <- MiddleMCP_FE, 2.0 / 3.0, 0.0, "paper eq 2.12"),
    coupling!(RingPIP <- RingMCP_FE, 3.0 / 4.0, 0.0, "paper eq 2.4 (holds for ring in both grasps)"),
    coupling!(LittlePIP <- LittleMCP_FE, 3.0 / 4.0, 0.0, "paper eq 2.4 (holds for little in both grasps)"),
    coupling!(IndexDIP <- IndexMCP_FE, 1.0 / 3.0, 0.0, "paper eq 2.13"),
    coupling!(MiddleDIP <- MiddleMCP_FE, 1.0 / 3.0, 0.0, "paper eq 2.13"),
    coupling!(RingDIP <- RingMCP_FE, 1.0 / 2.0, 0.0, "paper eq 2.5"),
    coupling!(LittleDIP <- LittleMCP_FE, 1.0 / 2.0, 0.0, "paper eq 2.5"),
    coupling!(MiddleMCP_AA <- IndexMCP_AA, 1.0 / 5.0, 0.0, "paper eq 2.6"),
    coupling!(RingMCP_AA <- LittleMCP_AA, 1.0 / 2.0, 0.0, "paper eq 2.7"),
    coupling!(IndexCMC <- MiddleCMC, 1.0 / 1.0, 0.0, "paper eq 2.8"),
    coupling!(MiddleCMC <- RingCMC, 1.0 / 2.0, 0.0, "paper eq 2.9"),
    coupling!(RingCMC <- LittleCMC, 2.0 / 3.0, 0.0, "paper eq 2.10"),
];

/// Rows added to the circular set by each finger-by-finger exercise.
pub const INDEX_EXERCISE_EXTRA: [CouplingRow; 2] = [
    coupling!(MiddleMCP_FE <- IndexMCP_FE, 1.0 / 5.0, 0.0, "paper eq 2.14"),
    coupling!(RingMCP_FE <- LittleMCP_FE, 7.0 / 12.0, 0.0, "seed repo config (hand9dof_dependent_joints_index.yaml); not in the paper"),
];

pub const MIDDLE_EXERCISE_EXTRA: [CouplingRow; 3] = [
    coupling!(IndexMCP_FE <- IndexCMC, 0.0 / 1.0, 0.0, "seed repo config: index held at 0 (frozen)"),
    coupling!(IndexMCP_AA <- IndexCMC, 0.0 / 1.0, 0.0, "seed repo config: index held at 0 (frozen)"),
    coupling!(RingMCP_FE <- MiddleMCP_FE, 2.0 / 3.0, 0.0, "paper eq 2.15"),
];

pub const RING_EXERCISE_EXTRA: [CouplingRow; 4] = [
    coupling!(IndexMCP_FE <- IndexCMC, 0.0 / 1.0, 0.0, "seed repo config: index held at 0 (frozen)"),
    coupling!(IndexMCP_AA <- IndexCMC, 0.0 / 1.0, 0.0, "seed repo config: index held at 0 (frozen)"),
    coupling!(MiddleMCP_FE <- RingMCP_FE, 1.0 / 3.0, 0.0, "paper eq 2.16"),
    coupling!(LittleMCP_FE <- RingMCP_FE, 4.0 / 9.0, 0.0, "paper eq 2.17"),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limit_rows_are_in_joint_order() {
        for (row, j) in JOINT_LIMITS.iter().zip(JointId::ALL) {
            assert_eq!(row.joint, j);
        }
    }

    #[test]
    fn every_joint_has_a_urdf_row() {
        for j in JointId::ALL {
            assert_eq!(urdf_joint(j).name, j.name());
        }
    }
}

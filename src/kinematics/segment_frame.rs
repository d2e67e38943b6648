//! The proximal segment frame of a joint, in which calibration reports an identified axis
//! (DESIGN.md section 5), and the axis override that puts such an axis into a model.
//!
//! At the neutral pose: x = the joint's default axis (positive rotation flexes), y = along the
//! proximal segment: the direction from the nearest distinct proximal joint centre to the joint's
//! own centre, made orthogonal to x; z = x cross y. For a chain's first joint (CMC, TMC_FE) the
//! proximal point is the origin of the joint's URDF parent, going up past parents whose origin
//! is the joint's centre: the CMC's parent is the Wrist; TMC_FE's is the trapezium, whose origin
//! is TMC_FE's centre, so it is the Wrist too, i.e. the hand-frame origin for both. Joints that
//! share a centre (MCP_FE and MCP_AA, TMC_FE and the trapezium) look past each other: MCP_AA's
//! y runs from the CMC centre, like MCP_FE's. With non-zero betas this is not the distal
//! segment's direction (for the index PIP, beta3 = 7 deg apart).
//!
//! Overrides are given in the joint's neutral frame of the right-hand chain (the left hand is its
//! mirror image): for a left hand, the mirrored frame is (-S x, S y, S z) for the mirror S, so a
//! left-hand axis (a1, a2, a3) is the right-hand axis (a1, -a2, -a3) of the same model.

use nalgebra::{Matrix3, Vector3};

use super::{HandModel, JointId, Side};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SegmentFrameError {
    #[error("{0}: the model is a left hand; pass the right-hand build of the same spec")]
    NotRightHanded(JointId),
    #[error("{0}: the segment direction is parallel to the joint axis")]
    Degenerate(JointId),
}

/// Joint centres closer than this (m) are the same centre.
const SAME_CENTRE_M: f64 = 1e-6;

/// Columns x, y, z of the joint's proximal segment frame, in the hand frame.
pub fn segment_frame(model: &HandModel, joint: JointId) -> Result<Matrix3<f64>, SegmentFrameError> {
    let chain = model.chain(joint.finger());
    let i = joint.position_in_chain();
    let (axis, centre) = chain.neutral_axis(i);
    // Nearest distinct proximal centre; past the chain's first joint, the Wrist origin.
    let proximal = (0..i)
        .rev()
        .map(|k| chain.neutral_axis(k).1)
        .find(|c| (centre - c).norm() > SAME_CENTRE_M)
        .unwrap_or_else(Vector3::zeros);
    let d = centre - proximal;
    let along = d - axis * axis.dot(&d);
    if along.norm() < 1e-9 * d.norm().max(1e-12) {
        return Err(SegmentFrameError::Degenerate(joint));
    }
    let x = axis.normalize();
    let y = along.normalize();
    Ok(Matrix3::from_columns(&[x, y, x.cross(&y)]))
}

/// The axis override (in the joint's neutral frame of the right-hand chain) that makes `joint`
/// turn about `axis_in_segment` (components in the proximal segment frame of the patient's
/// `side` hand). `right_model` is the right-hand build of the spec, without an override of this
/// joint (so that x is the default axis).
pub fn override_from_segment_axis(
    right_model: &HandModel,
    joint: JointId,
    side: Side,
    axis_in_segment: &Vector3<f64>,
) -> Result<Vector3<f64>, SegmentFrameError> {
    if right_model.side() != Side::Right {
        return Err(SegmentFrameError::NotRightHanded(joint));
    }
    let a = match side {
        Side::Right => *axis_in_segment,
        Side::Left => Vector3::new(axis_in_segment.x, -axis_in_segment.y, -axis_in_segment.z),
    };
    let in_hand = segment_frame(right_model, joint)? * a;
    let neutral = right_model
        .chain(joint.finger())
        .neutral_frame(joint.position_in_chain());
    Ok(neutral.rotation.inverse_transform_vector(&in_hand))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axis_in_hand(model: &HandModel, joint: JointId) -> Vector3<f64> {
        model.chain(joint.finger()).neutral_axis(joint.position_in_chain()).0
    }

    /// The paper's PIP axis applied to a right and a left hand turns each about that axis in
    /// its own segment frame; the default axis maps to no change.
    #[test]
    fn identified_axes_land_in_each_hands_segment_frame() {
        let a = Vector3::new(0.998, 0.024, 0.061).normalize();
        for joint in [
            JointId::IndexPIP,
            JointId::IndexDIP,
            JointId::MiddleCMC,
            JointId::MiddleMCP_FE,
            JointId::MiddleMCP_AA,
            JointId::ThumbTMC_FE,
            JointId::ThumbIP,
        ] {
            let right = HandModel::builder().build().expect("default right hand");
            let default_local = right.chain(joint.finger()).local_axis(joint.position_in_chain());
            let same = override_from_segment_axis(&right, joint, Side::Right, &Vector3::x()).expect("maps");
            assert!(
                (same - default_local).norm() < 1e-12,
                "{joint:?}: x must map to the default axis"
            );
            for side in [Side::Right, Side::Left] {
                let local = override_from_segment_axis(&right, joint, side, &a).expect("maps");
                let calibrated = HandModel::builder()
                    .side(side)
                    .axis_override(joint, local.into())
                    .build()
                    .expect("builds");
                let plain = HandModel::builder().side(side).build().expect("builds");
                // The frame of the plain model of that side (default axis = x).
                let frame = segment_frame(&plain, joint).expect("frame");
                let got = frame.transpose() * axis_in_hand(&calibrated, joint);
                assert!((got - a).norm() < 1e-12, "{joint:?} {side:?}: {got:?} vs {a:?}");
            }
        }
    }

    /// y follows the proximal segment (from the nearest distinct proximal centre to the joint's),
    /// not the distal one: for the index PIP (beta3 = 7 deg) the two differ by about 7 deg.
    #[test]
    fn y_runs_along_the_proximal_segment() {
        let model = HandModel::default_median_male();
        let centre = |j: JointId| model.chain(j.finger()).neutral_axis(j.position_in_chain()).1;
        let y_of = |j: JointId| segment_frame(&model, j).expect("frame").column(1).into_owned();
        let along = |x: &Vector3<f64>, d: Vector3<f64>| (d - x * x.dot(&d)).normalize();
        let cases = [
            (JointId::IndexCMC, Vector3::zeros()),
            (JointId::IndexMCP_FE, centre(JointId::IndexCMC)),
            (JointId::IndexMCP_AA, centre(JointId::IndexCMC)),
            (JointId::IndexPIP, centre(JointId::IndexMCP_FE)),
            (JointId::IndexDIP, centre(JointId::IndexPIP)),
            (JointId::ThumbTMC_FE, Vector3::zeros()),
            (JointId::ThumbTMC_AA, centre(JointId::ThumbTMC_FE)),
            (JointId::ThumbMCP, centre(JointId::ThumbTMC_AA)),
            (JointId::ThumbIP, centre(JointId::ThumbMCP)),
        ];
        for (joint, from) in cases {
            let x = axis_in_hand(&model, joint);
            let want = along(&x, centre(joint) - from);
            assert!((y_of(joint) - want).norm() < 1e-12, "{joint:?}");
        }
        let x = axis_in_hand(&model, JointId::IndexPIP);
        let distal = along(&x, centre(JointId::IndexDIP) - centre(JointId::IndexPIP));
        let apart = y_of(JointId::IndexPIP).angle(&distal).to_degrees();
        assert!(
            (apart - 7.0).abs() < 0.5,
            "PIP: proximal and distal directions {apart} deg apart"
        );
    }

    #[test]
    fn a_left_build_is_refused() {
        let left = HandModel::builder().side(Side::Left).build().expect("builds");
        assert!(matches!(
            override_from_segment_axis(&left, JointId::IndexPIP, Side::Left, &Vector3::x()),
            Err(SegmentFrameError::NotRightHanded(_))
        ));
    }
}

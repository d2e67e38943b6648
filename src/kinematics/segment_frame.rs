//! The proximal segment frame of a joint, in which calibration reports an identified axis
//! (DESIGN.md section 5), and the axis override that puts such an axis into a model.
//!
//! At the neutral pose: x = the joint's default axis (positive rotation flexes), y = along the
//! segment towards distal (the direction from the joint centre to the next distinct joint centre,
//! or the tip, made orthogonal to x), z = x cross y. Segments are aligned at neutral, so "the
//! segment" is the same direction for the proximal and the distal one.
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

/// Columns x, y, z of the joint's proximal segment frame, in the hand frame.
pub fn segment_frame(model: &HandModel, joint: JointId) -> Result<Matrix3<f64>, SegmentFrameError> {
    let chain = model.chain(joint.finger());
    let i = joint.position_in_chain();
    let (axis, centre) = chain.neutral_axis(i);
    let next = (i + 1..chain.len())
        .map(|k| chain.neutral_axis(k).1)
        .find(|c| (c - centre).norm() > 1e-6)
        .unwrap_or(chain.neutral_tip().translation.vector);
    let d = next - centre;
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

    #[test]
    fn a_left_build_is_refused() {
        let left = HandModel::builder().side(Side::Left).build().expect("builds");
        assert!(matches!(
            override_from_segment_axis(&left, JointId::IndexPIP, Side::Left, &Vector3::x()),
            Err(SegmentFrameError::NotRightHanded(_))
        ));
    }
}

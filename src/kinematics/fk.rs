//! Forward kinematics and Jacobians of a [`HandModel`], from full joint angles or from the
//! independent coordinates of a modality. Allocation-free.

use nalgebra::{SMatrix, Vector3};

use super::chain::{Frame, TipJacobian};
use super::coupling::Modality;
use super::joint::{Finger, JOINT_COUNT, JointAngles, JointId};
use super::model::HandModel;

/// Largest number of independent coordinates (a custom set with no couplings at all).
pub const MAX_COORDINATES: usize = JOINT_COUNT;

/// Every joint frame (indexed by [`JointId`]) and the five fingertip frames (by [`Finger`]), in
/// the hand frame: `hand_T_joint`, `hand_T_tip`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandPose {
    pub joints: [Frame; JOINT_COUNT],
    pub tips: [Frame; 5],
}

impl Default for HandPose {
    fn default() -> Self {
        HandPose {
            joints: [Frame::identity(); JOINT_COUNT],
            tips: [Frame::identity(); 5],
        }
    }
}

impl HandPose {
    pub fn joint(&self, j: JointId) -> &Frame {
        &self.joints[j.index()]
    }

    pub fn tip(&self, f: Finger) -> &Frame {
        &self.tips[f.index()]
    }
}

/// Jacobian of a fingertip with respect to the independent coordinates of a modality: rows are
/// linear (m/rad) then angular (rad/rad) velocity in the hand frame, columns the coordinates
/// (columns past the modality's count are zero).
pub type CoordinateJacobian = SMatrix<f64, 6, MAX_COORDINATES>;

impl HandModel {
    /// All 24 joint frames and 5 tips. No range check (see `check_joint_angles`).
    pub fn forward(&self, theta: &JointAngles) -> HandPose {
        let mut pose = HandPose::default();
        self.forward_into(theta, &mut pose);
        pose
    }

    pub fn forward_into(&self, theta: &JointAngles, pose: &mut HandPose) {
        for f in Finger::ALL {
            let first = f.joints()[0].index();
            let n = f.joint_count();
            pose.tips[f.index()] = self
                .chain(f)
                .frames(&Self::chain_angles(theta, f), &mut pose.joints[first..first + n]);
        }
    }

    /// One fingertip's frame (`hand_T_tip`), without the joint frames.
    #[inline]
    pub fn tip_frame(&self, finger: Finger, theta: &JointAngles) -> Frame {
        self.chain(finger).tip_frame(&Self::chain_angles(theta, finger))
    }

    /// The fingertip position alone: the cheapest query.
    #[inline]
    pub fn tip_position(&self, finger: Finger, theta: &JointAngles) -> Vector3<f64> {
        self.chain(finger).tip_position(&Self::chain_angles(theta, finger))
    }

    /// Tip frame and geometric Jacobian with respect to the chain's own joints.
    #[inline]
    pub fn tip_jacobian(&self, finger: Finger, theta: &JointAngles) -> TipJacobian {
        self.chain(finger).tip_jacobian(&Self::chain_angles(theta, finger))
    }

    /// Tip frame and Jacobian with respect to the modality's coordinates: `J_q = J_theta A`.
    /// `q` must hold one value per coordinate.
    pub fn tip_jacobian_q(&self, modality: Modality, finger: Finger, q: &[f64]) -> (Frame, CoordinateJacobian) {
        let resolved = self.modality(modality).resolved();
        let theta = resolved.joint_angles(q);
        let tj = self.tip_jacobian(finger, &theta);
        let mut jq = CoordinateJacobian::zeros();
        for (i, j) in finger.joints().iter().enumerate() {
            let m = resolved.map(*j);
            if let Some(c) = m.coordinate {
                let mut col = jq.column_mut(c);
                for r in 0..3 {
                    col[r] += m.a * tj.linear[i][r];
                    col[r + 3] += m.a * tj.angular[i][r];
                }
            }
        }
        (tj.tip, jq)
    }
}

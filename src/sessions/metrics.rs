//! The metrics of a closed session (DESIGN.md section 6), computed once at close and stored as
//! JSON with the session. Progress queries read only these.
//!
//! Angles are radians except the clinical scores (TAM, Strickland), which are degrees and
//! percent as clinics use them.

use serde::{Deserialize, Serialize};

use crate::kinematics::{Finger, JointId};
use crate::progress::{StricklandGrade, TamGrade};

/// Everything stored about a closed session's movement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionMetrics {
    pub sample_count: u64,
    /// Last sample time minus first, seconds.
    pub duration_s: f64,
    /// Measured (or derived from measured) joints, in JointId order.
    pub joints: Vec<JointMetrics>,
    /// Fingers whose TAM joints are all in `joints`, in Finger order.
    pub fingers: Vec<FingerMetrics>,
    pub smoothness: Smoothness,
    pub coupling: Vec<CouplingFidelity>,
    /// Samples with at least one joint outside its safe / anatomical limits.
    pub samples_outside_safe: u64,
    pub samples_outside_anatomical: u64,
    /// Fingertip sessions: the largest and RMS IK residual, metres (0 otherwise).
    pub ik_residual_max_m: f64,
    pub ik_residual_rms_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointMetrics {
    pub joint: JointId,
    pub min_rad: f64,
    pub max_rad: f64,
    pub range_rad: f64,
    pub peak_speed_rad_s: f64,
    pub outside_safe: u64,
    pub outside_anatomical: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FingerMetrics {
    pub finger: Finger,
    pub tam_deg: f64,
    /// 260 deg for a long finger, 140 deg for the thumb (MCP 60 + IP 80), or the other hand's TAM.
    pub tam_normal_deg: f64,
    pub normal_from_other_hand: bool,
    pub tam_percent_of_normal: f64,
    pub tam_grade: TamGrade,
    /// Long fingers only.
    pub strickland_percent: Option<f64>,
    pub strickland_grade: Option<StricklandGrade>,
}

/// One movement found by the segmentation rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Movement {
    pub start_s: f64,
    pub end_s: f64,
    pub sparc: f64,
    pub ldlj: f64,
    pub peak_speed_rad_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Smoothness {
    /// The rule that found the movements, in words (stored with the values).
    pub segmentation_rule: String,
    pub movements: Vec<Movement>,
    pub repetitions: u32,
    /// Medians over the movements; 0 without movements.
    pub sparc_median: f64,
    pub ldlj_median: f64,
}

/// Least squares ratio of a coupled joint to its parent against the model's coefficient.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CouplingFidelity {
    pub child: JointId,
    pub parent: JointId,
    pub fitted_ratio: f64,
    /// The model's K in the session's modality (0 when it does not couple the two).
    pub model_ratio: f64,
    pub r_squared: f64,
}

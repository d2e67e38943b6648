//! What is stored about a closed session (DESIGN.md section 6): the record `sessions::metrics`
//! computes once at close and progress queries read, stored as JSON with the session (the
//! field names are the JSON keys: renaming one breaks the sessions already stored).
//!
//! Angles are radians except the clinical scores (TAM, Strickland), which are degrees and
//! percent as clinics use them.
//!
//! The other hand as the TAM normal is not known at close: which hand is affected is a property
//! of the patient that can change after a session closed. [`graded_tam`] grades a stored finger
//! against it when the metrics are read (src/service/progress/tam_normal.rs chooses the normal).

use serde::{Deserialize, Serialize};

use crate::kinematics::{Finger, JointId};

use super::clinical::{StricklandGrade, TAM_NORMAL_DEG, TamGrade, tam_grade};
use super::input::finite_or_zero;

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
    /// 260 deg for a long finger, 140 deg for the thumb (MCP 60 + IP 80), or the other hand's TAM
    /// ([`graded_tam`]; what is stored at close is always the former).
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
    /// Flexion-extension cycles by the rule `sessions::metrics::repetition_rule` states
    /// (sessions stored before that rule hold the number of movements, and an empty
    /// `repetition_rule`).
    pub repetitions: u32,
    /// How repetitions were counted, in words (stored with the value).
    #[serde(default)]
    pub repetition_rule: String,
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

/// Normal thumb TAM, degrees: MCP 60 + IP 80 of active flexion. The thumb's TAM is MCP + IP
/// (flexion minus extension deficits); the TMC joint is not part of it.
pub const THUMB_TAM_NORMAL_DEG: f64 = 140.0;

/// 260 deg for a long finger, 140 deg for the thumb.
pub fn population_tam_normal(f: Finger) -> f64 {
    if f == Finger::Thumb {
        THUMB_TAM_NORMAL_DEG
    } else {
        TAM_NORMAL_DEG
    }
}

/// The finger with its TAM graded against `other_hand_tam_deg` (the same finger's TAM on the
/// patient's other hand) when that is finite and positive, else against the population normal:
/// sets the normal, where it came from, the percentage and the ASSH grade; the rest is kept.
pub fn graded_tam(f: &FingerMetrics, other_hand_tam_deg: Option<f64>) -> FingerMetrics {
    let (tam_normal_deg, normal_from_other_hand) = match other_hand_tam_deg {
        Some(v) if v.is_finite() && v > 0.0 => (v, true),
        _ => (population_tam_normal(f.finger), false),
    };
    let tam_percent_of_normal = finite_or_zero(100.0 * f.tam_deg / tam_normal_deg);
    FingerMetrics {
        tam_normal_deg,
        normal_from_other_hand,
        tam_percent_of_normal,
        tam_grade: tam_grade(tam_percent_of_normal),
        ..f.clone()
    }
}

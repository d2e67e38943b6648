//! What a model version is built from (`ModelSpec`) and what produced it (`Provenance`).
//! Stored as JSON with the version; validated before it is stored.

use serde::{Deserialize, Serialize};

use crate::kinematics::{Finger, JointId, Modality, Side};

use super::hand_length::HandLength;

/// How segment lengths follow from the hand length (DESIGN.md section 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScalingMethod {
    /// Buchholz, Armstrong & Goldstein 1992 coefficients x hand length.
    Buchholz1992,
    /// The reference model x hand length / 174 mm.
    Uniform,
}

impl ScalingMethod {
    pub fn name(self) -> &'static str {
        match self {
            ScalingMethod::Buchholz1992 => "buchholz_1992",
            ScalingMethod::Uniform => "uniform",
        }
    }
}

/// A measured length replacing a scaled one. Long fingers: segment 1..4 = L1..L4; thumb:
/// 1 = metacarpal, 2 = proximal, 3 = distal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegmentOverride {
    pub finger: Finger,
    pub segment: u32,
    pub length_m: f64,
}

/// Custom couplings of one modality: `child = k parent + b`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CouplingOverride {
    pub modality: Modality,
    pub couplings: Vec<(JointId, JointId, f64, f64)>,
    pub replace_preset: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisOverride {
    pub joint: JointId,
    pub axis: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    pub side: Side,
    pub hand_length_m: HandLength,
    pub hand_breadth_m: Option<f64>,
    pub scaling_method: ScalingMethod,
    pub segment_overrides: Vec<SegmentOverride>,
    /// beta1..beta4 per long finger, radians.
    pub betas: Vec<(Finger, [f64; 4])>,
    pub couplings: Vec<CouplingOverride>,
    /// Safe limits per joint, radians.
    pub safe_limits: Vec<(JointId, f64, f64)>,
    pub axis_overrides: Vec<AxisOverride>,
}

impl ModelSpec {
    /// A spec from a hand length alone, everything else default.
    pub fn from_hand_length(side: Side, hand_length: HandLength) -> ModelSpec {
        ModelSpec {
            side,
            hand_length_m: hand_length,
            hand_breadth_m: None,
            scaling_method: ScalingMethod::Buchholz1992,
            segment_overrides: Vec::new(),
            betas: Vec::new(),
            couplings: Vec::new(),
            safe_limits: Vec::new(),
            axis_overrides: Vec::new(),
        }
    }
}

/// One resolved segment length and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentLength {
    pub finger: Finger,
    pub segment: u32,
    pub length_m: f64,
    pub source: String,
}

/// What the hand length of every version measures (DESIGN.md section 4): the scaling
/// coefficients are defined on it, so it is stored with the measurement.
pub const HAND_LENGTH_DEFINITION: &str =
    "distal wrist crease to the tip of the extended middle finger (Buchholz, Armstrong & Goldstein 1992)";

fn hand_length_definition() -> String {
    HAND_LENGTH_DEFINITION.to_owned()
}

/// The geometry rules of versions stored before provenance recorded them: the first rules
/// (`GeometryRules::V1`), the only ones the service had until then.
pub const GEOMETRY_RULES_BEFORE_RECORDING: u32 = 1;

fn geometry_rules_before_recording() -> u32 {
    GEOMETRY_RULES_BEFORE_RECORDING
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub scaling_method: ScalingMethod,
    pub coefficients: String,
    pub segments: Vec<SegmentLength>,
    pub changed_by: String,
    pub reason: String,
    /// Microseconds since the Unix epoch.
    pub created_at: i64,
    /// How the spec's hand length was measured. Versions stored before the field existed were
    /// measured the same way (the service has only ever accepted this definition).
    #[serde(default = "hand_length_definition")]
    pub hand_length_definition: String,
    /// The geometry rules the version was built with (`GeometryRules::number`); the version is
    /// always rebuilt by them, so its geometry never changes. Absent in versions stored before
    /// the field existed: those were built by the first rules.
    #[serde(default = "geometry_rules_before_recording")]
    pub geometry_rules: u32,
    /// The identification behind a version made by ApplyCalibration (none for other versions,
    /// and for calibration versions stored before the field existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationRecord>,
}

/// What ApplyCalibration identified, kept with the version it made so that a retry of the call
/// (same request_id) answers the same identification even after the recording was deleted.
/// Everything of the answer but the per-sample trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    /// `patients/{patient}/recordings/{recording}`.
    pub recording: String,
    pub joint: JointId,
    /// Unit axis in the proximal segment frame.
    pub axis: [f64; 3],
    pub spread_max_rad: f64,
    pub spread_rms_rad: f64,
    pub angle_min_rad: f64,
    pub angle_max_rad: f64,
    pub samples_used: u64,
    pub samples_dropped: u64,
    pub quality: CalibrationQuality,
    /// The gyroscope estimate of a raw recording.
    pub gyro: Option<GyroRecord>,
    /// 95 % bound on the axis' error, rad (0 for versions stored before it was reported).
    #[serde(default)]
    pub axis_uncertainty_95_rad: f64,
    /// The largest 95 % noise bound of the spread's windows, rad (0 before it was reported).
    #[serde(default)]
    pub spread_noise_95_rad: f64,
    /// Doubts the identification reported.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub concerns: Vec<ConcernRecord>,
    /// Applied although POOR, because the request set accept_poor.
    #[serde(default)]
    pub accepted_poor: bool,
    /// Applied despite an implausibility concern, because the request set accept_implausible.
    #[serde(default)]
    pub accepted_implausible: bool,
}

/// One doubt an identification reported.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConcernRecord {
    pub kind: ConcernKindRecord,
    pub message: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConcernKindRecord {
    EstimatorsDisagree,
    AxisFarFromDefault,
    RangeBeyondLimits,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CalibrationQuality {
    Good,
    Acceptable,
    Poor,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GyroRecord {
    pub axis: [f64; 3],
    pub residual_rms_rad_s: f64,
    pub agreement_rad: f64,
    pub proximal_via_orientation: bool,
    /// Per-component standard error of the axis, rad (0 before it was kept).
    #[serde(default)]
    pub sigma_rad: f64,
    /// Starting points the fit needed (0 before it was kept).
    #[serde(default)]
    pub starts: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn provenance_stored_before_the_definition_field_reads_with_the_definition_used() {
        let old = r#"{"scaling_method":"buchholz1992","coefficients":"c","segments":[],"changed_by":"a","reason":"r","created_at":1}"#;
        let p: Provenance = serde_json::from_str(old).unwrap();
        assert_eq!(p.hand_length_definition, HAND_LENGTH_DEFINITION);
        let again: Provenance = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(again, p);
    }

    #[test]
    fn provenance_stored_before_geometry_rules_were_recorded_reads_as_the_first_rules() {
        let old = r#"{"scaling_method":"buchholz1992","coefficients":"c","segments":[],"changed_by":"a","reason":"r","created_at":1}"#;
        let mut p: Provenance = serde_json::from_str(old).unwrap();
        assert_eq!(p.geometry_rules, 1);
        p.geometry_rules = 2;
        let again: Provenance = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(again.geometry_rules, 2);
    }

    #[test]
    fn a_calibration_record_round_trips_and_older_provenance_has_none() {
        let old = r#"{"scaling_method":"uniform","coefficients":"c","segments":[],"changed_by":"a","reason":"r","created_at":1}"#;
        let mut p: Provenance = serde_json::from_str(old).unwrap();
        assert_eq!(p.calibration, None);
        assert!(
            !serde_json::to_string(&p).unwrap().contains("calibration"),
            "absent, not null"
        );
        p.calibration = Some(CalibrationRecord {
            recording: "patients/p/recordings/r".to_owned(),
            joint: JointId::IndexPIP,
            axis: [0.1, -0.7, 0.7],
            spread_max_rad: 0.01,
            spread_rms_rad: 0.005,
            angle_min_rad: -0.1,
            angle_max_rad: 1.4,
            samples_used: 900,
            samples_dropped: 3,
            quality: CalibrationQuality::Acceptable,
            gyro: Some(GyroRecord {
                axis: [1.0, 0.0, 0.0],
                residual_rms_rad_s: 0.02,
                agreement_rad: 0.003,
                proximal_via_orientation: true,
                sigma_rad: 0.001,
                starts: 1,
            }),
            axis_uncertainty_95_rad: 0.02,
            spread_noise_95_rad: 0.01,
            concerns: vec![ConcernRecord {
                kind: ConcernKindRecord::RangeBeyondLimits,
                message: "m".to_owned(),
            }],
            accepted_poor: false,
            accepted_implausible: true,
        });
        let again: Provenance = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(again, p);
    }
}

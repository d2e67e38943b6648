//! Proto conversions of model versions and of the identification a calibration version keeps
//! (shared by `ModelService` and `CalibrationService`).

use nalgebra::{Unit, Vector3};

use super::convert::{finger_to_proto, joint_to_proto, model_spec_to_proto, side_to_proto, timestamp, vector_to_proto};
use crate::calibration::identify::{AxisEstimate, Concern, ConcernKind, GyroEstimate, Quality};
use crate::domain::{CalibrationQuality, CalibrationRecord, ConcernKindRecord, ModelVersionName};
use crate::kinematics::JointId;
use crate::proto;
use crate::service::calibration::Accepted;
use crate::store::ModelVersionRecord;

pub fn version_to_proto(r: &ModelVersionRecord) -> proto::ModelVersion {
    let (spec, p) = (&r.spec, &r.provenance);
    let name = ModelVersionName {
        patient: r.patient_id,
        version: r.version,
    };
    proto::ModelVersion {
        name: name.name(),
        version: r.version,
        side: side_to_proto(Some(r.side)),
        spec: Some(model_spec_to_proto(spec)),
        provenance: Some(proto::Provenance {
            scaling_method: p.scaling_method.name().to_owned(),
            coefficients: p.coefficients.clone(),
            segments: p
                .segments
                .iter()
                .map(|s| proto::SegmentLength {
                    finger: finger_to_proto(s.finger),
                    segment: s.segment,
                    length_m: s.length_m,
                    source: s.source.clone(),
                })
                .collect(),
            changed_by: p.changed_by.clone(),
            reason: p.reason.clone(),
            create_time: Some(timestamp(p.created_at)),
            hand_length_definition: p.hand_length_definition.clone(),
            calibration: p.calibration.as_ref().map(kept_identification),
            geometry_rules: p.geometry_rules,
        }),
    }
}

fn quality_to_proto(q: Quality) -> i32 {
    match q {
        Quality::Good => proto::CalibrationQuality::Good as i32,
        Quality::Acceptable => proto::CalibrationQuality::Acceptable as i32,
        Quality::Poor => proto::CalibrationQuality::Poor as i32,
    }
}

pub fn identification_to_proto(
    recording: String,
    joint: JointId,
    e: &AxisEstimate,
    include_trajectory: bool,
    accepted: Accepted,
) -> proto::AxisIdentification {
    proto::AxisIdentification {
        recording,
        joint: joint_to_proto(joint),
        axis: Some(vector_to_proto(&e.axis)),
        spread_max_rad: e.spread_max_rad,
        spread_rms_rad: e.spread_rms_rad,
        angle_min_rad: e.angle_min_rad,
        angle_max_rad: e.angle_max_rad,
        samples_used: e.samples_used as u32,
        samples_dropped: e.samples_dropped as u32,
        quality: quality_to_proto(e.quality),
        gyro: e.gyro.as_ref().map(|g| proto::GyroAxisEstimate {
            axis: Some(vector_to_proto(&g.axis)),
            residual_rms_rad_s: g.residual_rms_rad_s,
            agreement_rad: g.agreement_rad,
            proximal_via_orientation: g.proximal_via_orientation,
            starts: g.starts as u32,
        }),
        trajectory: if include_trajectory {
            e.trajectory
                .iter()
                .map(|&(t_s, angle_rad)| proto::TrajectoryPoint { t_s, angle_rad })
                .collect()
        } else {
            Vec::new()
        },
        angle_to_default_rad: e.axis.x.clamp(-1.0, 1.0).acos(),
        axis_uncertainty_95_rad: e.axis_uncertainty_95_rad,
        spread_noise_95_rad: e.spread_noise_95_rad,
        concerns: e
            .concerns
            .iter()
            .map(|c| proto::CalibrationConcern {
                kind: concern_kind_to_proto(c.kind) as i32,
                message: c.message.clone(),
            })
            .collect(),
        accepted_poor: accepted.poor,
        accepted_implausible: accepted.implausible,
    }
}

fn concern_kind_to_proto(k: ConcernKind) -> proto::CalibrationConcernKind {
    match k {
        ConcernKind::EstimatorsDisagree => proto::CalibrationConcernKind::EstimatorsDisagree,
        ConcernKind::AxisFarFromDefault => proto::CalibrationConcernKind::AxisFarFromDefault,
        ConcernKind::RangeBeyondLimits => proto::CalibrationConcernKind::RangeBeyondLimits,
    }
}

/// The estimate a calibration record holds, without a trajectory.
fn estimate_of(r: &CalibrationRecord) -> AxisEstimate {
    // Stored from a unit axis: kept bit for bit, so a replay answers exactly the first answer.
    let axis = |a: [f64; 3]| Unit::new_unchecked(Vector3::from(a));
    AxisEstimate {
        axis: axis(r.axis),
        spread_max_rad: r.spread_max_rad,
        spread_rms_rad: r.spread_rms_rad,
        angle_min_rad: r.angle_min_rad,
        angle_max_rad: r.angle_max_rad,
        samples_used: r.samples_used as usize,
        samples_dropped: r.samples_dropped as usize,
        trajectory: Vec::new(),
        quality: match r.quality {
            CalibrationQuality::Good => Quality::Good,
            CalibrationQuality::Acceptable => Quality::Acceptable,
            CalibrationQuality::Poor => Quality::Poor,
        },
        gyro: r.gyro.as_ref().map(|g| GyroEstimate {
            axis: axis(g.axis),
            residual_rms_rad_s: g.residual_rms_rad_s,
            agreement_rad: g.agreement_rad,
            proximal_via_orientation: g.proximal_via_orientation,
            sigma_rad: g.sigma_rad,
            starts: g.starts as usize,
        }),
        axis_uncertainty_95_rad: r.axis_uncertainty_95_rad,
        spread_noise_95_rad: r.spread_noise_95_rad,
        concerns: r
            .concerns
            .iter()
            .map(|c| Concern {
                kind: match c.kind {
                    ConcernKindRecord::EstimatorsDisagree => ConcernKind::EstimatorsDisagree,
                    ConcernKindRecord::AxisFarFromDefault => ConcernKind::AxisFarFromDefault,
                    ConcernKindRecord::RangeBeyondLimits => ConcernKind::RangeBeyondLimits,
                },
                message: c.message.clone(),
            })
            .collect(),
    }
}

/// The identification a calibration version keeps, as IdentifyAxis answered it but without the
/// trajectory (`Provenance.calibration`, and the answer of a replayed ApplyCalibration).
pub fn kept_identification(r: &CalibrationRecord) -> proto::AxisIdentification {
    let accepted = Accepted {
        poor: r.accepted_poor,
        implausible: r.accepted_implausible,
    };
    identification_to_proto(r.recording.clone(), r.joint, &estimate_of(r), false, accepted)
}

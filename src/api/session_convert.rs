//! SessionService's proto <-> domain conversions: the request fields checked and parsed into
//! the service's values (every field named, in the order the RPCs have always checked them), and
//! sessions, metrics, samples and acks back to proto.

use super::convert::{
    bounded_text, finger, finger_to_proto, joint_to_proto, micros, modality, modality_to_proto, optional_micros,
    optional_side, side_to_proto, timestamp,
};
use super::error::{ApiError, ApiResult};
use crate::domain::{ModelVersionName, PatientId, RequestId, SessionName, UnitQuat};
use crate::kinematics::Finger;
use crate::progress::SessionMetrics;
use crate::proto;
use crate::service::clock::now_micros;
use crate::service::ingest::{Ack, Chunk};
use crate::service::models::ModelRef;
use crate::service::sessions::StartSession;
use crate::sessions::chunk::ChunkData;
use crate::sessions::imu::Segment;
use crate::sessions::samples::{SampleKind, SampleLayout, SensorSpec};
use crate::store::{SessionFilter, SessionRecord};

/// Free-text exercise labels are bounded like provenance text.
const EXERCISE_FIELD: &str = "exercise";

fn segment(field: &str, v: i32) -> ApiResult<Segment> {
    Segment::from_number(v).ok_or_else(|| ApiError::field(field, "SEGMENT_INVALID", format!("{v} is not a segment")))
}

fn sample_kind(field: &str, v: i32) -> ApiResult<SampleKind> {
    match proto::SampleKind::try_from(v) {
        Ok(proto::SampleKind::Coordinates) => Ok(SampleKind::Coordinates),
        Ok(proto::SampleKind::JointAngles) => Ok(SampleKind::JointAngles),
        Ok(proto::SampleKind::Fingertips) => Ok(SampleKind::Fingertips),
        Ok(proto::SampleKind::Imu) => Ok(SampleKind::Imu),
        Ok(proto::SampleKind::Unspecified) => {
            Err(ApiError::field(field, "FIELD_REQUIRED", "a sample kind is required"))
        }
        Err(_) => Err(ApiError::field(
            field,
            "SAMPLE_KIND_INVALID",
            format!("{v} is not a sample kind"),
        )),
    }
}

fn sample_kind_to_proto(k: SampleKind) -> i32 {
    (match k {
        SampleKind::Coordinates => proto::SampleKind::Coordinates,
        SampleKind::JointAngles => proto::SampleKind::JointAngles,
        SampleKind::Fingertips => proto::SampleKind::Fingertips,
        SampleKind::Imu => proto::SampleKind::Imu,
    }) as i32
}

fn mounting(field: &str, q: Option<&proto::Quaternion>) -> ApiResult<[f64; 4]> {
    let Some(q) = q else {
        return Ok([1.0, 0.0, 0.0, 0.0]);
    };
    Ok(UnitQuat::parse(field, q.w, q.x, q.y, q.z)?.wxyz())
}

/// A StartSession request as the service takes it. The model version is resolved by the
/// service; a request that names none needs a side.
pub fn start_session(r: proto::StartSessionRequest) -> ApiResult<StartSession> {
    let patient = PatientId::parse_name("parent", &r.parent)?;
    super::record_patient(&patient);
    let request_id = RequestId::parse_optional("request_id", &r.request_id)?;
    let side = optional_side("side", r.side)?;
    let modality = modality("modality", r.modality)?;
    let exercise = bounded_text(EXERCISE_FIELD, r.exercise)?;
    let start_time = match r.start_time.as_ref() {
        Some(t) => micros("start_time", t)?,
        None => now_micros(),
    };
    let kind = sample_kind("sample_kind", r.sample_kind)?;
    let fingertips = r
        .fingertips
        .iter()
        .enumerate()
        .map(|(i, f)| finger(&format!("fingertips[{i}]"), *f))
        .collect::<ApiResult<Vec<Finger>>>()?;
    let sensors = r
        .imu_sensors
        .iter()
        .enumerate()
        .map(|(i, s)| {
            Ok(SensorSpec {
                segment: segment(&format!("imu_sensors[{i}].segment"), s.segment)?,
                mounting: mounting(&format!("imu_sensors[{i}].mounting"), s.mounting.as_ref())?,
            })
        })
        .collect::<ApiResult<Vec<SensorSpec>>>()?;
    let layout = SampleLayout {
        kind,
        fingertips,
        sensors,
    };
    let model = if r.model_version.is_empty() {
        let side = side.ok_or_else(|| {
            ApiError::field(
                "side",
                "FIELD_REQUIRED",
                "a side is required when model_version is empty",
            )
        })?;
        ModelRef::Latest { patient, side }
    } else {
        let name = ModelVersionName::parse("model_version", &r.model_version)?;
        if name.patient != patient {
            return Err(ApiError::field(
                "model_version",
                "PATIENT_MISMATCH",
                "names a version of another patient than parent",
            ));
        }
        ModelRef::Version(name)
    };
    Ok(StartSession {
        patient,
        model,
        side,
        modality,
        exercise,
        layout,
        start_time,
        request_id,
    })
}

/// A session name of a request (and the patient in the RPC's span).
pub fn session_name(field: &str, text: &str) -> ApiResult<SessionName> {
    let name = SessionName::parse(field, text)?;
    super::record_patient(&name.patient);
    Ok(name)
}

/// The filter of a list request.
pub fn time_filter(
    after: Option<&prost_types::Timestamp>,
    before: Option<&prost_types::Timestamp>,
) -> ApiResult<SessionFilter> {
    let start_after = optional_micros("start_after", after)?;
    let start_before = optional_micros("start_before", before)?;
    if let (Some(a), Some(b)) = (start_after, start_before)
        && a >= b
    {
        return Err(ApiError::field(
            "start_before",
            "TIME_RANGE_EMPTY",
            "must be after start_after",
        ));
    }
    Ok(SessionFilter {
        start_after,
        start_before,
        ..SessionFilter::default()
    })
}

/// An ingest message's samples, moved (not copied) into the service's chunk; its session name is
/// checked by the stream.
pub fn chunk(c: proto::SessionChunk) -> Chunk {
    let proto::SessionChunk {
        session: _,
        seq,
        t_s,
        values,
    } = c;
    Chunk { seq, t_s, values }
}

pub fn ack_to_proto(a: Ack) -> proto::ChunkAck {
    let Ack {
        seq,
        replayed,
        session_sample_count,
        outside_anatomical,
        outside_safe,
        max_ik_residual_m,
    } = a;
    proto::ChunkAck {
        seq,
        replayed,
        session_sample_count,
        outside_anatomical,
        outside_safe,
        max_ik_residual_m,
    }
}

pub fn metrics_to_proto(m: &SessionMetrics) -> proto::SessionMetrics {
    use crate::progress::{StricklandGrade, TamGrade};
    let tam_grade = |g: TamGrade| {
        (match g {
            TamGrade::Excellent => proto::TamGrade::Excellent,
            TamGrade::Good => proto::TamGrade::Good,
            TamGrade::Fair => proto::TamGrade::Fair,
            TamGrade::Poor => proto::TamGrade::Poor,
        }) as i32
    };
    let strickland_grade = |g: Option<StricklandGrade>| {
        (match g {
            None => proto::StricklandGrade::Unspecified,
            Some(StricklandGrade::Excellent) => proto::StricklandGrade::Excellent,
            Some(StricklandGrade::Good) => proto::StricklandGrade::Good,
            Some(StricklandGrade::Fair) => proto::StricklandGrade::Fair,
            Some(StricklandGrade::Poor) => proto::StricklandGrade::Poor,
        }) as i32
    };
    proto::SessionMetrics {
        sample_count: m.sample_count,
        duration_s: m.duration_s,
        joints: m
            .joints
            .iter()
            .map(|j| proto::JointMetrics {
                joint: joint_to_proto(j.joint),
                min_rad: j.min_rad,
                max_rad: j.max_rad,
                range_rad: j.range_rad,
                peak_speed_rad_s: j.peak_speed_rad_s,
                outside_safe: j.outside_safe,
                outside_anatomical: j.outside_anatomical,
            })
            .collect(),
        fingers: m
            .fingers
            .iter()
            .map(|f| proto::FingerMetrics {
                finger: finger_to_proto(f.finger),
                tam_deg: f.tam_deg,
                tam_normal_deg: f.tam_normal_deg,
                normal_from_other_hand: f.normal_from_other_hand,
                tam_percent_of_normal: f.tam_percent_of_normal,
                tam_grade: tam_grade(f.tam_grade),
                strickland_percent: f.strickland_percent.unwrap_or(0.0),
                strickland_grade: strickland_grade(f.strickland_grade),
            })
            .collect(),
        smoothness: Some(proto::Smoothness {
            segmentation_rule: m.smoothness.segmentation_rule.clone(),
            movements: m
                .smoothness
                .movements
                .iter()
                .map(|v| proto::Movement {
                    start_s: v.start_s,
                    end_s: v.end_s,
                    sparc: v.sparc,
                    ldlj: v.ldlj,
                    peak_speed_rad_s: v.peak_speed_rad_s,
                })
                .collect(),
            repetitions: m.smoothness.repetitions,
            repetition_rule: m.smoothness.repetition_rule.clone(),
            sparc_median: m.smoothness.sparc_median,
            ldlj_median: m.smoothness.ldlj_median,
        }),
        coupling: m
            .coupling
            .iter()
            .map(|c| proto::CouplingFidelity {
                child: joint_to_proto(c.child),
                parent: joint_to_proto(c.parent),
                fitted_ratio: c.fitted_ratio,
                model_ratio: c.model_ratio,
                r_squared: c.r_squared,
            })
            .collect(),
        samples_outside_safe: m.samples_outside_safe,
        samples_outside_anatomical: m.samples_outside_anatomical,
        ik_residual_max_m: m.ik_residual_max_m,
        ik_residual_rms_m: m.ik_residual_rms_m,
    }
}

/// A session as the service answers it (its metrics graded already).
pub fn session_to_proto(r: &SessionRecord) -> proto::Session {
    let layout = &r.layout;
    proto::Session {
        name: SessionName {
            patient: r.patient_id,
            session: r.id,
        }
        .name(),
        model_version: ModelVersionName {
            patient: r.patient_id,
            version: r.model_version,
        }
        .name(),
        side: side_to_proto(Some(r.side)),
        modality: modality_to_proto(r.modality),
        exercise: r.exercise.clone(),
        start_time: Some(timestamp(r.start_time)),
        sample_kind: sample_kind_to_proto(layout.kind),
        fingertips: layout.fingertips.iter().map(|f| finger_to_proto(*f)).collect(),
        imu_sensors: layout
            .sensors
            .iter()
            .map(|s| proto::ImuSensor {
                segment: s.segment.number(),
                mounting: Some(proto::Quaternion {
                    w: s.mounting[0],
                    x: s.mounting[1],
                    y: s.mounting[2],
                    z: s.mounting[3],
                }),
            })
            .collect(),
        sample_width: r.sample_width,
        state: if r.closed {
            proto::SessionState::Closed
        } else {
            proto::SessionState::Open
        } as i32,
        next_seq: r.next_seq,
        sample_count: r.sample_count,
        last_t_s: r.last_t_s.unwrap_or(0.0),
        create_time: Some(timestamp(r.created_at)),
        close_time: r.closed_at.map(timestamp),
        metrics: r.metrics.as_ref().map(metrics_to_proto),
    }
}

pub fn samples_to_proto(seq: u64, d: ChunkData) -> proto::SessionSamples {
    let joint_angles = match d.joints {
        Some(j) => j,
        None => d.values.clone(),
    };
    proto::SessionSamples {
        seq,
        t_s: d.t,
        values: d.values,
        joint_angles,
        outside_anatomical: d.outside_anatomical,
        outside_safe: d.outside_safe,
        ik_residual_m: d.residuals.unwrap_or_default(),
    }
}

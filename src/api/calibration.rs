//! `CalibrationService`: recordings in, identified axes and calibrated model versions out.

use std::sync::Arc;

use nalgebra::{Unit, UnitQuaternion, Vector3};
use tonic::{Request, Response, Status, Streaming};

use super::auth::{context, key_watch};
use super::convert::{joint, joint_to_proto, side, side_to_proto, timestamp, vector_to_proto};
use super::error::{ApiError, ApiResult};
use super::models::{bounded_text, now_micros, version_to_proto};
use super::patients::{page_size, split_page};
use super::streams::StreamClock;
use super::{AppState, record_patient, rpc};
use crate::calibration::identify::{
    AxisEstimate, Concern, ConcernKind, GyroEstimate, IdentifyOptions, OrientationRecording, Quality, RawRecording,
    RawSamples, check_gyro_units, identify_axis, identify_axis_raw,
};
use crate::calibration::recording::{RecordingKind, RecordingSamples};
use crate::calibration::scaling::{build_model_with_rules, coefficients_source};
use crate::domain::{
    AxisOverride, CalibrationQuality, CalibrationRecord, ClinicId, ConcernKindRecord, ConcernRecord, GyroRecord,
    HAND_LENGTH_DEFINITION, ModelVersionName, PatientId, Provenance, RecordingId, RecordingName, RequestId, UnitQuat,
};
use crate::kinematics::model::HandModel;
use crate::kinematics::segment_frame::override_from_segment_axis;
use crate::kinematics::{JointId, Side};
use crate::proto;
use crate::proto::calibration_service_server::CalibrationService;
use crate::store::{
    Created, ModelVersionRecord, NewModelVersion, NewRecording, RecordingCursor, RecordingRecord, StoreError,
};

pub struct Calibration {
    pub state: Arc<AppState>,
}

const DEFAULT_STATIC_S: f64 = 1.0;
const DEFAULT_MIN_ANGLE_RAD: f64 = 5.0 * std::f64::consts::PI / 180.0;
const DEFAULT_MADGWICK_GAIN: f64 = 0.1;

/// A unit quaternion from the wire ([`UnitQuat`]: finite, within 1e-3 of unit norm, then
/// normalised); the field's name is only built for an error.
fn unit_quaternion(field: impl Fn() -> String, q: Option<&proto::Quaternion>) -> ApiResult<UnitQuaternion<f64>> {
    let q = q.ok_or_else(|| ApiError::field(field(), "FIELD_REQUIRED", "is required"))?;
    UnitQuat::new(q.w, q.x, q.y, q.z)
        .map(UnitQuat::get)
        .map_err(|e| e.at(field()).into())
}

fn finite_vector(field: impl Fn() -> String, v: Option<&proto::Vector3>) -> ApiResult<Vector3<f64>> {
    let v = v.ok_or_else(|| ApiError::field(field(), "FIELD_REQUIRED", "is required"))?;
    let out = Vector3::new(v.x, v.y, v.z);
    if !out.iter().all(|c| c.is_finite()) {
        return Err(ApiError::field(
            field(),
            "VALUE_NOT_FINITE",
            "has a component that is not finite",
        ));
    }
    Ok(out)
}

/// The validated header of an upload.
struct Header {
    patient: PatientId,
    request_id: Option<RequestId>,
    joint: JointId,
    side: Side,
    proximal_mounting: Option<UnitQuaternion<f64>>,
    distal_mounting: Option<UnitQuaternion<f64>>,
    /// (sample rate Hz, gain) for raw recordings.
    raw: Option<(f64, f64)>,
}

fn header(h: proto::RecordingHeader) -> ApiResult<Header> {
    let patient = PatientId::parse_name("header.parent", &h.parent)?;
    let request_id = RequestId::parse_optional("header.request_id", &h.request_id)?;
    let joint = joint("header.joint", h.joint)?;
    let side = side("header.side", h.side)?;
    let mounting = |name: &'static str, q: Option<&proto::Quaternion>| {
        q.map(|q| unit_quaternion(|| format!("header.{name}"), Some(q)))
            .transpose()
    };
    let proximal_mounting = mounting("proximal_mounting", h.proximal_mounting.as_ref())?;
    let distal_mounting = mounting("distal_mounting", h.distal_mounting.as_ref())?;
    let raw = match h.raw {
        None => None,
        Some(m) => {
            if !(m.sample_rate_hz.is_finite() && (1.0..=10_000.0).contains(&m.sample_rate_hz)) {
                return Err(ApiError::field(
                    "header.raw.sample_rate_hz",
                    "SAMPLE_RATE_INVALID",
                    format!("{} is not within 1-10,000 Hz", m.sample_rate_hz),
                ));
            }
            let gain = if m.gain == 0.0 { DEFAULT_MADGWICK_GAIN } else { m.gain };
            if !(gain.is_finite() && gain > 0.0 && gain <= 10.0) {
                return Err(ApiError::field(
                    "header.raw.gain",
                    "GAIN_INVALID",
                    format!("{} is not within (0, 10]", m.gain),
                ));
            }
            Some((m.sample_rate_hz, gain))
        }
    };
    Ok(Header {
        patient,
        request_id,
        joint,
        side,
        proximal_mounting,
        distal_mounting,
        raw,
    })
}

/// A sample time: finite and after the previous one.
fn check_time(field: impl Fn() -> String, t: f64, previous: Option<f64>) -> ApiResult<()> {
    if !t.is_finite() {
        return Err(ApiError::field(
            field(),
            "VALUE_NOT_FINITE",
            format!("{t} is not finite"),
        ));
    }
    match previous {
        Some(last) if t <= last => Err(ApiError::field(
            field(),
            "TIME_NOT_INCREASING",
            format!("{t} s does not follow the previous sample's {last} s"),
        )),
        _ => Ok(()),
    }
}

/// Samples as they arrive, checked one by one (finite, unit, time strictly increasing).
enum Collecting {
    Orientation(OrientationRecording),
    Raw(RawRecording),
}

impl Collecting {
    fn new(h: &Header) -> Collecting {
        match h.raw {
            None => Collecting::Orientation(OrientationRecording {
                timestamps_s: Vec::new(),
                proximal: Vec::new(),
                distal: Vec::new(),
                proximal_mounting: h.proximal_mounting,
                distal_mounting: h.distal_mounting,
            }),
            Some((sample_rate_hz, madgwick_gain)) => {
                let empty = || RawSamples {
                    gyro_rad_s: Vec::new(),
                    accel_m_s2: Vec::new(),
                    mag: None,
                };
                Collecting::Raw(RawRecording {
                    timestamps_s: Vec::new(),
                    proximal: empty(),
                    distal: empty(),
                    proximal_mounting: h.proximal_mounting,
                    distal_mounting: h.distal_mounting,
                    sample_rate_hz,
                    madgwick_gain,
                })
            }
        }
    }

    fn timestamps(&self) -> &[f64] {
        match self {
            Collecting::Orientation(r) => &r.timestamps_s,
            Collecting::Raw(r) => &r.timestamps_s,
        }
    }

    fn add_chunk(&mut self, c: &proto::SampleChunk, at: &str) -> ApiResult<()> {
        match self {
            Collecting::Orientation(r) => {
                if !c.raw.is_empty() {
                    return Err(ApiError::field(
                        format!("{at}.raw"),
                        "SAMPLE_KIND_MISMATCH",
                        "raw samples in a recording whose header has no raw settings",
                    ));
                }
                for (i, s) in c.orientations.iter().enumerate() {
                    let f = |part: &str| format!("{at}.orientations[{i}]{part}");
                    check_time(|| f(".t_s"), s.t_s, r.timestamps_s.last().copied())?;
                    let p = unit_quaternion(|| f(".proximal"), s.proximal.as_ref())?;
                    let d = unit_quaternion(|| f(".distal"), s.distal.as_ref())?;
                    r.timestamps_s.push(s.t_s);
                    r.proximal.push(p);
                    r.distal.push(d);
                }
            }
            Collecting::Raw(r) => {
                if !c.orientations.is_empty() {
                    return Err(ApiError::field(
                        format!("{at}.orientations"),
                        "SAMPLE_KIND_MISMATCH",
                        "orientation samples in a recording whose header has raw settings",
                    ));
                }
                for (i, s) in c.raw.iter().enumerate() {
                    let f = |part: &str| format!("{at}.raw[{i}]{part}");
                    check_time(|| f(".t_s"), s.t_s, r.timestamps_s.last().copied())?;
                    let first = r.timestamps_s.is_empty();
                    let sensor = |samples: &mut RawSamples, imu: Option<&proto::ImuSample>, name: &str| {
                        let imu = imu
                            .ok_or_else(|| ApiError::field(f(&format!(".{name}")), "FIELD_REQUIRED", "is required"))?;
                        let g = finite_vector(|| f(&format!(".{name}.gyro_rad_s")), imu.gyro_rad_s.as_ref())?;
                        let a = finite_vector(|| f(&format!(".{name}.accel_m_s2")), imu.accel_m_s2.as_ref())?;
                        let m = imu
                            .mag
                            .as_ref()
                            .map(|m| finite_vector(|| f(&format!(".{name}.mag")), Some(m)))
                            .transpose()?;
                        match (first, &mut samples.mag, m) {
                            (true, slot @ None, Some(m)) => *slot = Some(vec![m]),
                            (_, Some(ms), Some(m)) => ms.push(m),
                            (_, None, None) => {}
                            _ => {
                                return Err(ApiError::field(
                                    f(&format!(".{name}.mag")),
                                    "MAGNETOMETER_INCONSISTENT",
                                    "a sensor carries a magnetometer in all of its samples or in none",
                                ));
                            }
                        }
                        samples.gyro_rad_s.push(g);
                        samples.accel_m_s2.push(a);
                        Ok::<(), ApiError>(())
                    };
                    sensor(&mut r.proximal, s.proximal.as_ref(), "proximal")?;
                    sensor(&mut r.distal, s.distal.as_ref(), "distal")?;
                    r.timestamps_s.push(s.t_s);
                }
            }
        }
        Ok(())
    }

    fn into_samples(self) -> RecordingSamples {
        match self {
            Collecting::Orientation(r) => RecordingSamples::Orientation(r),
            Collecting::Raw(r) => RecordingSamples::Raw(r),
        }
    }
}

fn kind_to_proto(kind: RecordingKind) -> i32 {
    (match kind {
        RecordingKind::Orientation => proto::RecordingKind::Orientation,
        RecordingKind::Raw => proto::RecordingKind::Raw,
    }) as i32
}

fn quaternion_to_proto(q: [f64; 4]) -> proto::Quaternion {
    proto::Quaternion {
        w: q[0],
        x: q[1],
        y: q[2],
        z: q[3],
    }
}

fn recording_to_proto(r: &RecordingRecord) -> ApiResult<proto::Recording> {
    let h = &r.header;
    Ok(proto::Recording {
        name: RecordingName {
            patient: r.patient_id,
            recording: r.id,
        }
        .name(),
        joint: joint_to_proto(r.joint),
        side: side_to_proto(Some(r.side)),
        kind: kind_to_proto(r.kind),
        sample_count: r.sample_count,
        duration_s: r.duration_s,
        proximal_mounting: h.proximal_mounting.map(quaternion_to_proto),
        distal_mounting: h.distal_mounting.map(quaternion_to_proto),
        raw: h.madgwick.map(|m| proto::MadgwickSettings {
            sample_rate_hz: m.sample_rate_hz,
            gain: m.gain,
        }),
        create_time: Some(timestamp(r.created_at)),
    })
}

/// The joint's anatomical limits the range check uses: the default model's (rad).
fn anatomical_limits(joint: JointId) -> (f64, f64) {
    static LIMITS: std::sync::OnceLock<crate::kinematics::rom::JointLimits> = std::sync::OnceLock::new();
    LIMITS
        .get_or_init(|| HandModel::default_median_male().limits().clone())
        .anatomical[joint.index()]
}

fn identify_options(field: &str, o: Option<&proto::IdentifyOptions>) -> ApiResult<(IdentifyOptions, bool)> {
    let o = o.cloned().unwrap_or_default();
    let static_s = if o.static_s == 0.0 {
        DEFAULT_STATIC_S
    } else {
        o.static_s
    };
    if !(static_s.is_finite() && (0.5..=60.0).contains(&static_s)) {
        return Err(ApiError::field(
            format!("{field}.static_s"),
            "STATIC_S_INVALID",
            format!("{} s is not within 0.5-60 s", o.static_s),
        ));
    }
    let min_angle_rad = if o.min_angle_rad == 0.0 {
        DEFAULT_MIN_ANGLE_RAD
    } else {
        o.min_angle_rad
    };
    if !(min_angle_rad.is_finite() && min_angle_rad > 0.0 && min_angle_rad <= 0.5) {
        return Err(ApiError::field(
            format!("{field}.min_angle_rad"),
            "MIN_ANGLE_INVALID",
            format!("{} rad is not within (0, 0.5]", o.min_angle_rad),
        ));
    }
    if let Some(r) = o.reference_angle_rad
        && !(r.is_finite() && r.abs() <= std::f64::consts::PI)
    {
        return Err(ApiError::field(
            format!("{field}.reference_angle_rad"),
            "REFERENCE_ANGLE_INVALID",
            format!("{r} rad is not within [-pi, pi]"),
        ));
    }
    Ok((
        IdentifyOptions {
            static_s,
            min_angle_rad,
            default_axis: Unit::new_unchecked(Vector3::x()),
            reference_angle_rad: o.reference_angle_rad,
            // Set per joint once the recording is loaded.
            anatomical_limits_rad: None,
        },
        o.include_trajectory,
    ))
}

fn quality_to_proto(q: Quality) -> i32 {
    match q {
        Quality::Good => proto::CalibrationQuality::Good as i32,
        Quality::Acceptable => proto::CalibrationQuality::Acceptable as i32,
        Quality::Poor => proto::CalibrationQuality::Poor as i32,
    }
}

fn identification_to_proto(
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

/// What ApplyCalibration's request overrode (in a version's provenance only).
#[derive(Debug, Clone, Copy, Default)]
struct Accepted {
    poor: bool,
    implausible: bool,
}

fn concern_kind_to_proto(k: ConcernKind) -> proto::CalibrationConcernKind {
    match k {
        ConcernKind::EstimatorsDisagree => proto::CalibrationConcernKind::EstimatorsDisagree,
        ConcernKind::AxisFarFromDefault => proto::CalibrationConcernKind::AxisFarFromDefault,
        ConcernKind::RangeBeyondLimits => proto::CalibrationConcernKind::RangeBeyondLimits,
    }
}

fn axis_array(v: &Unit<Vector3<f64>>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// What a calibration version keeps of its identification (all but the trajectory).
fn calibration_record(name: &RecordingName, joint: JointId, e: &AxisEstimate, accepted: Accepted) -> CalibrationRecord {
    CalibrationRecord {
        recording: name.name(),
        joint,
        axis: axis_array(&e.axis),
        spread_max_rad: e.spread_max_rad,
        spread_rms_rad: e.spread_rms_rad,
        angle_min_rad: e.angle_min_rad,
        angle_max_rad: e.angle_max_rad,
        samples_used: e.samples_used as u64,
        samples_dropped: e.samples_dropped as u64,
        quality: match e.quality {
            Quality::Good => CalibrationQuality::Good,
            Quality::Acceptable => CalibrationQuality::Acceptable,
            Quality::Poor => CalibrationQuality::Poor,
        },
        gyro: e.gyro.as_ref().map(|g| GyroRecord {
            axis: axis_array(&g.axis),
            residual_rms_rad_s: g.residual_rms_rad_s,
            agreement_rad: g.agreement_rad,
            proximal_via_orientation: g.proximal_via_orientation,
            sigma_rad: g.sigma_rad,
            starts: g.starts as u32,
        }),
        axis_uncertainty_95_rad: e.axis_uncertainty_95_rad,
        spread_noise_95_rad: e.spread_noise_95_rad,
        concerns: e
            .concerns
            .iter()
            .map(|c| ConcernRecord {
                kind: match c.kind {
                    ConcernKind::EstimatorsDisagree => ConcernKindRecord::EstimatorsDisagree,
                    ConcernKind::AxisFarFromDefault => ConcernKindRecord::AxisFarFromDefault,
                    ConcernKind::RangeBeyondLimits => ConcernKindRecord::RangeBeyondLimits,
                },
                message: c.message.clone(),
            })
            .collect(),
        accepted_poor: accepted.poor,
        accepted_implausible: accepted.implausible,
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
pub(super) fn kept_identification(r: &CalibrationRecord) -> proto::AxisIdentification {
    let accepted = Accepted {
        poor: r.accepted_poor,
        implausible: r.accepted_implausible,
    };
    identification_to_proto(r.recording.clone(), r.joint, &estimate_of(r), false, accepted)
}

/// The answer of the ApplyCalibration that `request_id` made from `recording`, if it made one:
/// its version and the identification kept with it (no trajectory: the samples may be gone). A
/// request_id that made something else is REQUEST_ID_REUSED.
async fn replayed_calibration(
    state: &AppState,
    clinic: ClinicId,
    recording: &RecordingName,
    request_id: uuid::Uuid,
) -> ApiResult<Option<proto::ApplyCalibrationResponse>> {
    let Some(first) = state
        .models
        .model_version_of_request(clinic, recording.patient, request_id)
        .await?
    else {
        return Ok(None);
    };
    match &first.provenance.calibration {
        Some(c) if c.recording == recording.name() => Ok(Some(proto::ApplyCalibrationResponse {
            version: Some(version_to_proto(&first)?),
            identification: Some(kept_identification(c)),
        })),
        Some(_) => Err(StoreError::RequestIdReused(request_id).into()),
        // A CreateModelVersion's version, or a calibration stored before versions kept their
        // identification: nothing to answer from.
        None => Ok(None),
    }
}

/// A replayed create must be this call's: a version that keeps a calibration of another
/// recording was made by another call with the same request_id.
fn check_replay_is_of(
    recording: &RecordingName,
    request_id: uuid::Uuid,
    created: &Created<ModelVersionRecord>,
) -> ApiResult<()> {
    if !created.replayed {
        return Ok(());
    }
    match &created.record.provenance.calibration {
        Some(c) if c.recording != recording.name() => Err(StoreError::RequestIdReused(request_id).into()),
        _ => Ok(()),
    }
}

/// Whether ApplyCalibration may apply `e`: a POOR verdict needs `accept_poor`, an implausibility
/// concern `accept_implausible`. Returns which of them the application needed.
fn check_applicable(e: &AxisEstimate, accept_poor: bool, accept_implausible: bool) -> ApiResult<Accepted> {
    let poor = e.quality == Quality::Poor;
    if poor && !accept_poor {
        return Err(ApiError::Precondition {
            field: "accept_poor".to_owned(),
            code: "CALIBRATION_POOR",
            reason: format!(
                "the identification is POOR (95 % axis uncertainty {:.1} deg, more than {:.0} deg); record again, or set accept_poor to apply it anyway",
                e.axis_uncertainty_95_rad.to_degrees(),
                crate::calibration::quality::ACCEPTABLE_MAX_UNCERTAINTY_RAD.to_degrees()
            ),
        });
    }
    let implausible = e.concerns.iter().find(|c| c.kind.is_implausibility());
    if let Some(c) = implausible
        && !accept_implausible
    {
        return Err(ApiError::Precondition {
            field: "accept_implausible".to_owned(),
            code: match c.kind {
                ConcernKind::AxisFarFromDefault => "AXIS_FAR_FROM_DEFAULT",
                // Only implausibilities get here; the estimators' disagreement is not one.
                ConcernKind::RangeBeyondLimits | ConcernKind::EstimatorsDisagree => "RANGE_BEYOND_LIMITS",
            },
            reason: format!("{}; set accept_implausible to apply it anyway", c.message),
        });
    }
    Ok(Accepted {
        poor,
        implausible: implausible.is_some(),
    })
}

/// A stored recording of the clinic's patient, decoded: its record, joint and samples.
async fn load_recording(
    state: &AppState,
    clinic: ClinicId,
    name: &RecordingName,
) -> ApiResult<(RecordingRecord, JointId, RecordingSamples)> {
    let (record, samples) = state
        .recordings
        .get_recording_samples(clinic, name.patient, name.recording)
        .await?;
    let joint = record.joint;
    Ok((record, joint, samples))
}

/// Identification off the async workers (10,000 samples take milliseconds).
async fn identify(samples: RecordingSamples, options: IdentifyOptions) -> ApiResult<AxisEstimate> {
    tokio::task::spawn_blocking(move || match &samples {
        RecordingSamples::Orientation(r) => identify_axis(r, &options),
        RecordingSamples::Raw(r) => identify_axis_raw(r, &options),
    })
    .await
    .map_err(|e| ApiError::internal("identification task", e))?
    .map_err(ApiError::RecordingUnfit)
}

#[tonic::async_trait]
impl CalibrationService for Calibration {
    async fn upload_recording(
        &self,
        req: Request<Streaming<proto::UploadRecordingRequest>>,
    ) -> Result<Response<proto::Recording>, Status> {
        rpc("UploadRecording", async {
            let ctx = context(&req)?;
            let _slot = self.state.streams.acquire(ctx.caller.clinic)?;
            let limits = self.state.limits;
            // The auth layer's deadline covers this handler (it reads the whole stream); the idle
            // limit ends an upload whose client went silent well before it.
            let clock = StreamClock {
                deadline: ctx.deadline,
                idle: limits.stream_idle_timeout,
                key: Some(key_watch(&req)?),
            };
            let mut stream = req.into_inner();
            let first = clock
                .next(&mut stream)
                .await?
                .ok_or_else(|| ApiError::field("header", "FIELD_REQUIRED", "the stream ended before its header"))?
                .map_err(ApiError::Stream)?;
            let Some(proto::upload_recording_request::Part::Header(h)) = first.part else {
                return Err(ApiError::field(
                    "header",
                    "FIELD_REQUIRED",
                    "the first message must be the header",
                ));
            };
            let h = header(h)?;
            record_patient(&h.patient);
            let mut collecting = Collecting::new(&h);
            let mut sequence = 0u32;
            while let Some(message) = clock.next(&mut stream).await? {
                let message = message.map_err(ApiError::Stream)?;
                let at = format!("chunks[{sequence}]");
                let chunk = match message.part {
                    Some(proto::upload_recording_request::Part::Chunk(c)) => c,
                    Some(proto::upload_recording_request::Part::Header(_)) => {
                        return Err(ApiError::field(
                            format!("{at}.header"),
                            "HEADER_REPEATED",
                            "only the first message is a header",
                        ));
                    }
                    None => return Err(ApiError::field(at, "FIELD_REQUIRED", "an empty message")),
                };
                if chunk.sequence != sequence {
                    return Err(ApiError::field(
                        format!("{at}.sequence"),
                        "CHUNK_OUT_OF_ORDER",
                        format!("{} where {sequence} was expected", chunk.sequence),
                    ));
                }
                let n = chunk.orientations.len() + chunk.raw.len();
                if n > limits.max_samples_per_chunk {
                    return Err(ApiError::Limit {
                        field: at,
                        reason: format!("{n} samples; a chunk holds at most {}", limits.max_samples_per_chunk),
                    });
                }
                if collecting.timestamps().len() + n > limits.max_recording_samples {
                    return Err(ApiError::Limit {
                        field: at,
                        reason: format!("a recording holds at most {} samples", limits.max_recording_samples),
                    });
                }
                collecting.add_chunk(&chunk, &at)?;
                sequence += 1;
            }
            let samples = collecting.into_samples();
            if let RecordingSamples::Raw(r) = &samples {
                for (field, sensor) in [
                    ("chunks[].raw[].proximal.gyro_rad_s", &r.proximal),
                    ("chunks[].raw[].distal.gyro_rad_s", &r.distal),
                ] {
                    check_gyro_units(field, &r.timestamps_s, &sensor.gyro_rad_s).map_err(ApiError::RecordingUnfit)?;
                }
            }
            if samples.len() < 2 {
                return Err(ApiError::field(
                    "chunks",
                    "TOO_FEW_SAMPLES",
                    format!("{} samples; at least 2", samples.len()),
                ));
            }
            let new = NewRecording {
                joint: h.joint,
                side: h.side,
                samples,
            };
            let created = self
                .state
                .recordings
                .create_recording(&ctx.caller, h.patient, new, h.request_id.map(|r| r.0))
                .await?;
            recording_to_proto(&created.record)
        })
        .await
    }

    async fn get_recording(
        &self,
        req: Request<proto::GetRecordingRequest>,
    ) -> Result<Response<proto::Recording>, Status> {
        rpc("GetRecording", async {
            let ctx = context(&req)?;
            let name = RecordingName::parse("name", &req.get_ref().name)?;
            record_patient(&name.patient);
            let record = self
                .state
                .recordings
                .get_recording(ctx.caller.clinic, name.patient, name.recording)
                .await?;
            recording_to_proto(&record)
        })
        .await
    }

    async fn list_recordings(
        &self,
        req: Request<proto::ListRecordingsRequest>,
    ) -> Result<Response<proto::ListRecordingsResponse>, Status> {
        rpc("ListRecordings", async {
            let ctx = context(&req)?;
            let proto::ListRecordingsRequest {
                parent,
                page_size: size,
                page_token,
            } = req.into_inner();
            let patient = PatientId::parse_name("parent", &parent)?;
            record_patient(&patient);
            let limit = page_size("page_size", size)?;
            let scope = format!("recordings:{}:{}", ctx.caller.clinic, patient);
            let before = if page_token.is_empty() {
                None
            } else {
                let payload = self.state.tokens.decode(&scope, &page_token)?;
                let (t, id) = payload.split_once(':').ok_or(ApiError::BadPageToken)?;
                Some(RecordingCursor {
                    created_at: t.parse().map_err(|_| ApiError::BadPageToken)?,
                    id: RecordingId::from_uuid(uuid::Uuid::try_parse(id).map_err(|_| ApiError::BadPageToken)?),
                })
            };
            let rows = self
                .state
                .recordings
                .list_recordings(ctx.caller.clinic, patient, before, limit + 1)
                .await?;
            let (rows, next_page_token) = split_page(rows, limit, |last| {
                self.state
                    .tokens
                    .encode(&scope, &format!("{}:{}", last.created_at, last.id))
            });
            Ok(proto::ListRecordingsResponse {
                recordings: rows.iter().map(recording_to_proto).collect::<ApiResult<_>>()?,
                next_page_token,
            })
        })
        .await
    }

    async fn delete_recording(&self, req: Request<proto::DeleteRecordingRequest>) -> Result<Response<()>, Status> {
        rpc("DeleteRecording", async {
            let ctx = context(&req)?;
            let name = RecordingName::parse("name", &req.get_ref().name)?;
            record_patient(&name.patient);
            self.state
                .recordings
                .delete_recording(&ctx.caller, name.patient, name.recording)
                .await?;
            Ok(())
        })
        .await
    }

    async fn identify_axis(
        &self,
        req: Request<proto::IdentifyAxisRequest>,
    ) -> Result<Response<proto::AxisIdentification>, Status> {
        rpc("IdentifyAxis", async {
            let ctx = context(&req)?;
            let r = req.into_inner();
            let name = RecordingName::parse("name", &r.name)?;
            record_patient(&name.patient);
            let (options, trajectory) = identify_options("options", r.options.as_ref())?;
            let (_, joint, samples) = load_recording(&self.state, ctx.caller.clinic, &name).await?;
            let options = IdentifyOptions {
                anatomical_limits_rad: Some(anatomical_limits(joint)),
                ..options
            };
            let estimate = identify(samples, options).await?;
            Ok(identification_to_proto(
                name.name(),
                joint,
                &estimate,
                trajectory,
                Accepted::default(),
            ))
        })
        .await
    }

    async fn apply_calibration(
        &self,
        req: Request<proto::ApplyCalibrationRequest>,
    ) -> Result<Response<proto::ApplyCalibrationResponse>, Status> {
        rpc("ApplyCalibration", async {
            let ctx = context(&req)?;
            let clinic = ctx.caller.clinic;
            let r = req.into_inner();
            let name = RecordingName::parse("recording", &r.recording)?;
            record_patient(&name.patient);
            let request_id = RequestId::parse_optional("request_id", &r.request_id)?;
            let changed_by = bounded_text("changed_by", r.changed_by)?;
            let (options, trajectory) = identify_options("options", r.options.as_ref())?;
            let base_name = if r.base_version.is_empty() {
                None
            } else {
                let base = ModelVersionName::parse("base_version", &r.base_version)?;
                if base.patient != name.patient {
                    return Err(ApiError::field(
                        "base_version",
                        "PATIENT_MISMATCH",
                        "names a version of another patient than the recording's",
                    ));
                }
                Some(base)
            };
            let (record, joint, samples) = match (load_recording(&self.state, clinic, &name).await, request_id) {
                (Ok(found), _) => found,
                // A retry whose recording was deleted after the first call made its version:
                // answer what that call made (from the version's provenance).
                (Err(missing @ ApiError::Store(StoreError::RecordingNotFound { .. })), Some(id)) => {
                    return replayed_calibration(&self.state, clinic, &name, id.0)
                        .await?
                        .ok_or(missing);
                }
                (Err(e), _) => return Err(e),
            };
            let base = match base_name {
                Some(b) => {
                    self.state
                        .models
                        .get_model_version(clinic, b.patient, b.version)
                        .await?
                }
                None => {
                    self.state
                        .models
                        .latest_model_version(clinic, name.patient, record.side)
                        .await?
                }
            };
            if base.side != record.side {
                return Err(ApiError::Precondition {
                    field: "base_version".to_owned(),
                    code: "SIDE_MISMATCH",
                    reason: format!(
                        "the recording is of the {} hand, the version of the {}",
                        record.side.as_str(),
                        base.side.as_str()
                    ),
                });
            }
            let options = IdentifyOptions {
                anatomical_limits_rad: Some(anatomical_limits(joint)),
                ..options
            };
            let estimate = identify(samples, options).await?;
            let accepted = check_applicable(&estimate, r.accept_poor, r.accept_implausible)?;
            // The new version keeps the base's geometry rules: only this joint's axis changes.
            let rules = super::models::recorded_rules(&base.provenance)?;
            // The new spec: the base with this joint's axis replaced.
            let mut spec = base.spec;
            spec.axis_overrides.retain(|o| o.joint != joint);
            let mut right = spec.clone();
            right.side = Side::Right;
            let (right_model, _) =
                build_model_with_rules(&right, rules).map_err(|e| ApiError::CorruptModel(e.to_string()))?;
            let local = override_from_segment_axis(&right_model, joint, record.side, &estimate.axis)
                .map_err(|e| ApiError::CorruptModel(e.to_string()))?;
            spec.axis_overrides.push(AxisOverride {
                joint,
                axis: local.into(),
            });
            let (_, segments) = build_model_with_rules(&spec, rules).map_err(|e| ApiError::Precondition {
                field: "recording".to_owned(),
                code: "AXIS_NOT_APPLICABLE",
                reason: format!("the identified axis does not fit the model: {}", e.field),
            })?;
            let provenance = Provenance {
                scaling_method: spec.scaling_method,
                coefficients: coefficients_source(spec.scaling_method).to_owned(),
                segments,
                changed_by,
                reason: format!(
                    "calibration of {} from {} on version {} (axis {:.4}, {:.4}, {:.4} in the segment frame)",
                    joint.name(),
                    name.name(),
                    base.version,
                    estimate.axis.x,
                    estimate.axis.y,
                    estimate.axis.z
                ),
                created_at: now_micros(),
                hand_length_definition: HAND_LENGTH_DEFINITION.to_owned(),
                calibration: Some(calibration_record(&name, joint, &estimate, accepted)),
                geometry_rules: rules.number(),
            };
            let new = NewModelVersion { spec, provenance };
            let created = self
                .state
                .models
                .create_model_version(&ctx.caller, name.patient, new, request_id.map(|r| r.0))
                .await?;
            if let Some(id) = request_id {
                check_replay_is_of(&name, id.0, &created)?;
            }
            Ok(proto::ApplyCalibrationResponse {
                version: Some(version_to_proto(&created.record)?),
                identification: Some(identification_to_proto(
                    name.name(),
                    joint,
                    &estimate,
                    trajectory,
                    accepted,
                )),
            })
        })
        .await
    }
}

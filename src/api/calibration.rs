//! `CalibrationService`: recordings in, identified axes and calibrated model versions out.

use std::sync::Arc;

use nalgebra::{Unit, UnitQuaternion, Vector3};
use tonic::{Request, Response, Status, Streaming};

use super::auth::{context, key_watch};
use super::convert::{bounded_text, joint, joint_to_proto, side, side_to_proto, timestamp};
use super::error::{ApiError, ApiResult};
use super::model_convert::{identification_to_proto, kept_identification, version_to_proto};
use super::paging::{page_size, split_page};
use super::streams::StreamClock;
use super::{AppState, record_patient, rpc};
use crate::calibration::identify::{IdentifyOptions, OrientationRecording, RawRecording, RawSamples};
use crate::calibration::recording::{RecordingKind, RecordingSamples};
use crate::domain::{ModelVersionName, PatientId, RecordingId, RecordingName, RequestId, UnitQuat};
use crate::kinematics::{JointId, Side};
use crate::proto;
use crate::proto::calibration_service_server::CalibrationService;
use crate::service::calibration::{Accepted, Applied, Apply, Calibrations, Identified, Upload};
use crate::store::{RecordingCursor, RecordingRecord};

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
            // Set per joint by the service once the recording is loaded.
            anatomical_limits_rad: None,
        },
        o.include_trajectory,
    ))
}

/// The calibration use cases over the server's stores.
fn calibrations(state: &AppState) -> Calibrations<'_> {
    Calibrations::new(state.recordings.as_ref(), &state.model_service)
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
            let upload = Upload {
                patient: h.patient,
                request_id: h.request_id,
                joint: h.joint,
                side: h.side,
                samples: collecting.into_samples(),
            };
            let created = calibrations(&self.state).upload(&ctx.caller, upload).await?;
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
            let record = calibrations(&self.state).get(ctx.caller.clinic, name).await?;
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
            let rows = calibrations(&self.state)
                .list(ctx.caller.clinic, patient, before, limit + 1)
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
            calibrations(&self.state).delete(&ctx.caller, name).await?;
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
            let Identified { recording, estimate } = calibrations(&self.state)
                .identify(ctx.caller.clinic, name, options)
                .await?;
            Ok(identification_to_proto(
                name.name(),
                recording.joint,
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
            let r = req.into_inner();
            let recording = RecordingName::parse("recording", &r.recording)?;
            record_patient(&recording.patient);
            let request_id = RequestId::parse_optional("request_id", &r.request_id)?;
            let changed_by = bounded_text("changed_by", r.changed_by)?;
            let (options, trajectory) = identify_options("options", r.options.as_ref())?;
            let base = if r.base_version.is_empty() {
                None
            } else {
                Some(ModelVersionName::parse("base_version", &r.base_version)?)
            };
            let apply = Apply {
                recording,
                request_id,
                changed_by,
                options,
                base,
                accept_poor: r.accept_poor,
                accept_implausible: r.accept_implausible,
            };
            Ok(match calibrations(&self.state).apply(&ctx.caller, apply).await? {
                Applied::Identified {
                    version,
                    joint,
                    estimate,
                    accepted,
                } => proto::ApplyCalibrationResponse {
                    version: Some(version_to_proto(&version)),
                    identification: Some(identification_to_proto(
                        recording.name(),
                        joint,
                        &estimate,
                        trajectory,
                        accepted,
                    )),
                },
                Applied::Replayed { version, kept } => proto::ApplyCalibrationResponse {
                    version: Some(version_to_proto(&version)),
                    identification: Some(kept_identification(&kept)),
                },
            })
        })
        .await
    }
}

//! `SessionService`: therapy sessions recorded in acknowledged chunks, closed with their metrics,
//! and compared over time.

use std::sync::Arc;

use tonic::{Request, Response, Status, Streaming};

use super::auth::{context, key_watch};
use super::convert::{
    bounded_text, finger, finger_to_proto, joint_to_proto, micros, modality, modality_to_proto, optional_micros,
    optional_side, side_to_proto, timestamp,
};
use super::error::{ApiError, ApiResult};
use super::kinematics::ResultStream;
use super::paging::{page_size, split_page};
use super::streams::{Outbound, StreamClock, answers};
use super::{AppState, record_patient, rpc};
use crate::domain::{Caller, ClinicId, ModelVersionName, PatientId, RequestId, SessionId, SessionName, UnitQuat};
use crate::kinematics::{Finger, Modality};
use crate::progress::SessionMetrics;
use crate::proto;
use crate::proto::session_service_server::SessionService;
use crate::service::clock::now_micros;
use crate::service::model_cache::LoadedModel;
use crate::service::progress::TamNormals;
use crate::sessions::chunk::{self, ChunkData, JoinedSamples};
use crate::sessions::imu::Segment;
use crate::sessions::metrics::{MetricsContext, SessionSamples, compute_metrics};
use crate::sessions::samples::{LayoutError, SampleConverter, SampleError, SampleKind, SampleLayout, SensorSpec};
use crate::store::{AppendOutcome, NewChunk, NewSession, SessionCursor, SessionFilter, SessionRecord, StoreError};

pub struct Sessions {
    pub state: Arc<AppState>,
}

/// Free-text exercise labels are bounded like provenance text.
const EXERCISE_FIELD: &str = "exercise";

/// Chunks read per database round trip when closing or streaming a session.
const CHUNKS_PER_READ: u32 = 32;

/// Chunks of one stream written in one transaction at most (about 200 KB each at 1,000 samples
/// of 24 angles).
const MAX_CHUNKS_PER_COMMIT: usize = 16;

/// The stream's next message if it has already arrived: `Some(None)` at its end, `None` when
/// nothing is waiting.
async fn arrived<T>(inbound: &mut Streaming<T>) -> Option<Option<Result<T, Status>>> {
    use tokio_stream::Stream;
    std::future::poll_fn(|cx| {
        std::task::Poll::Ready(match std::pin::Pin::new(&mut *inbound).poll_next(cx) {
            std::task::Poll::Ready(message) => Some(message),
            std::task::Poll::Pending => None,
        })
    })
    .await
}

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

fn layout_error(e: LayoutError) -> ApiError {
    match &e {
        LayoutError::NoFingertips => ApiError::field("fingertips", "FIELD_REQUIRED", e.to_string()),
        LayoutError::DuplicateFingertip(i, _) => {
            ApiError::field(format!("fingertips[{i}]"), "FINGER_REPEATED", e.to_string())
        }
        LayoutError::UnexpectedFingertips => ApiError::field("fingertips", "FIELD_UNEXPECTED", e.to_string()),
        LayoutError::UnexpectedSensors => ApiError::field("imu_sensors", "FIELD_UNEXPECTED", e.to_string()),
        LayoutError::Imu(_) => ApiError::field("imu_sensors", "IMU_LAYOUT_INVALID", e.to_string()),
        LayoutError::Model(_) => ApiError::CorruptModel(e.to_string()),
    }
}

/// The field of a refused sample: the value at fault (a far fingertip: its x, in the order of the
/// session's `fingertips`).
fn sample_error(e: SampleError, layout: &SampleLayout, width: usize) -> ApiError {
    let (field, code) = match &e {
        SampleError::NotFinite { sample, column, .. } => {
            (format!("values[{}]", sample * width + column), "VALUE_NOT_FINITE")
        }
        SampleError::AngleOutOfDomain { sample, column, .. }
        | SampleError::DerivedAngleOutOfDomain { sample, column, .. } => {
            (format!("values[{}]", sample * width + column), "ANGLE_OUT_OF_DOMAIN")
        }
        SampleError::TargetTooFar { sample, finger, .. } => {
            let k = layout.fingertips.iter().position(|f| f == finger).unwrap_or(0);
            (format!("values[{}]", sample * width + 3 * k), "TARGET_TOO_FAR")
        }
        SampleError::NotUnit { sample, sensor, .. } => (
            format!("values[{}]", sample * width + 4 * sensor),
            "QUATERNION_NOT_UNIT",
        ),
        SampleError::Ik { sample, .. } => (format!("values[{}]", sample * width), "IK_FAILED"),
        SampleError::Imu { sample, .. } => (format!("values[{}]", sample * width), "IMU_SAMPLE_INVALID"),
    };
    ApiError::field(field, code, e.to_string())
}

fn session_name(r: &SessionRecord) -> SessionName {
    SessionName {
        patient: r.patient_id,
        session: r.id,
    }
}

fn metrics_to_proto(m: &SessionMetrics) -> proto::SessionMetrics {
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

/// The session with its metrics graded against `normals`.
fn session_to_proto(r: &SessionRecord, normals: &TamNormals) -> ApiResult<proto::Session> {
    let layout = &r.layout;
    let metrics = r.metrics.as_ref().map(|m| {
        normals
            .regraded(r.side, r.modality, &r.exercise, m)
            .unwrap_or_else(|| m.clone())
    });
    Ok(proto::Session {
        name: session_name(r).name(),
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
        metrics: metrics.as_ref().map(metrics_to_proto),
    })
}

/// The stored session a request names, with its model.
struct OpenSession {
    name: SessionName,
    record: SessionRecord,
    loaded: Arc<LoadedModel>,
    modality: Modality,
    layout: SampleLayout,
}

async fn open_session(state: &AppState, clinic: ClinicId, field: &str, text: &str) -> ApiResult<OpenSession> {
    let name = SessionName::parse(field, text)?;
    record_patient(&name.patient);
    let record = state.sessions.get_session(clinic, name.patient, name.session).await?;
    let loaded = state
        .model_service
        .load(
            clinic,
            ModelVersionName {
                patient: name.patient,
                version: record.model_version,
            },
        )
        .await?;
    let modality = record.modality;
    let layout = record.layout.clone();
    Ok(OpenSession {
        name,
        record,
        loaded,
        modality,
        layout,
    })
}

/// One chunk of the ingest stream, checked before anything is converted.
fn check_chunk_shape(c: &proto::SessionChunk, width: usize, max_samples: usize) -> ApiResult<()> {
    let n = c.t_s.len();
    if n == 0 {
        return Err(ApiError::field(
            "t_s",
            "EMPTY_CHUNK",
            "a chunk holds at least one sample",
        ));
    }
    if n > max_samples {
        return Err(ApiError::Limit {
            field: "t_s".to_owned(),
            reason: format!("{n} samples; a chunk holds at most {max_samples}"),
        });
    }
    if c.values.len() != n * width {
        return Err(ApiError::field(
            "values",
            "SAMPLE_WIDTH_MISMATCH",
            format!(
                "{} values for {n} samples; this session's samples are {width} values wide",
                c.values.len()
            ),
        ));
    }
    for (i, t) in c.t_s.iter().enumerate() {
        if !t.is_finite() {
            return Err(ApiError::field(
                format!("t_s[{i}]"),
                "VALUE_NOT_FINITE",
                format!("{t} is not finite"),
            ));
        }
        if i > 0 && *t <= c.t_s[i - 1] {
            return Err(ApiError::field(
                format!("t_s[{i}]"),
                "TIME_NOT_INCREASING",
                format!("{t} s does not follow the previous sample's {} s", c.t_s[i - 1]),
            ));
        }
    }
    Ok(())
}

fn ack(seq: u64, replayed: bool, session_sample_count: u64, data: Option<&ChunkData>) -> proto::ChunkAck {
    let (mut anatomical, mut safe, mut residual) = (0, 0, 0.0f64);
    if let Some(d) = data {
        anatomical = d.outside_anatomical.iter().filter(|m| **m != 0).count() as u32;
        safe = d.outside_safe.iter().filter(|m| **m != 0).count() as u32;
        residual = d.residuals.iter().flatten().copied().fold(0.0, f64::max);
    }
    proto::ChunkAck {
        seq,
        replayed,
        session_sample_count,
        outside_anatomical: anatomical,
        outside_safe: safe,
        max_ik_residual_m: residual,
    }
}

/// The state of one ingest stream: the session it writes and what it knows of its end.
struct Ingest {
    state: Arc<AppState>,
    caller: Caller,
    /// The converter is shared with the blocking thread that runs IK / IMU conversions.
    session: Option<(OpenSession, Arc<std::sync::Mutex<SampleConverter>>)>,
    /// The chunk whose last sample the converter follows (its IK seed), once it has one.
    converter_follows: Option<u64>,
}

/// A new chunk, converted and encoded, waiting for its transaction.
struct Prepared {
    seq: u64,
    last_t_s: f64,
    data: ChunkData,
    new: NewChunk,
}

/// What a chunk needs after its checks.
enum Step {
    /// Answered without a write (a resent chunk).
    Ready(proto::ChunkAck),
    Append(Prepared),
}

impl Ingest {
    /// Reads, commits and acknowledges chunks until the client ends its stream or goes away, a
    /// chunk fails, or the clock runs out. The clock cuts off only waits (for the next chunk, for
    /// room to send an ack): a batch that is being committed is committed, so a sent ack is true,
    /// and the session stays open to be resumed from its `next_seq`.
    async fn run(
        &mut self,
        inbound: &mut Streaming<proto::SessionChunk>,
        clock: &StreamClock,
        out: &Outbound<proto::ChunkAck>,
    ) -> ApiResult<()> {
        loop {
            let Some(first) = clock.next(inbound).await? else {
                return Ok(());
            };
            // Group commit: the chunks that arrived while the last commit ran go into one
            // transaction; each ack still follows the commit that holds its chunk.
            let mut batch = vec![first];
            let mut ended = false;
            while batch.len() < MAX_CHUNKS_PER_COMMIT {
                match arrived(inbound).await {
                    Some(Some(message)) => batch.push(message),
                    Some(None) => {
                        ended = true;
                        break;
                    }
                    None => break,
                }
            }
            for result in self.chunks(batch).await {
                if !out.send(result?).await? {
                    return Ok(()); // the client went away
                }
            }
            if ended {
                return Ok(());
            }
        }
    }

    /// The chunks that had arrived together, in order: their acks, up to and including the first
    /// error (after which the stream ends). Consecutive new chunks are written in one
    /// transaction; a chunk that is not the next one of what is pending (a resend, a gap, an
    /// error) first has the pending ones committed and acknowledged.
    async fn chunks(&mut self, batch: Vec<Result<proto::SessionChunk, Status>>) -> Vec<ApiResult<proto::ChunkAck>> {
        let mut out = Vec::with_capacity(batch.len());
        let mut pending: Vec<Prepared> = Vec::new();
        for message in batch {
            let c = match message {
                Ok(c) => c,
                Err(s) => {
                    self.flush(&mut pending, &mut out).await;
                    out.push(Err(ApiError::Stream(s)));
                    return out;
                }
            };
            // The chunks pending are counted in the record's next_seq / last_t_s already.
            let follows = self.session.as_ref().is_some_and(|(o, _)| c.seq == o.record.next_seq);
            if !follows && !self.flush(&mut pending, &mut out).await {
                return out;
            }
            match self.prepare(c).await {
                Ok(Step::Ready(ack)) => {
                    if !self.flush(&mut pending, &mut out).await {
                        return out;
                    }
                    out.push(Ok(ack));
                }
                Ok(Step::Append(p)) => {
                    if let Some((open, _)) = self.session.as_mut() {
                        open.record.next_seq = p.seq + 1;
                        open.record.last_t_s = Some(p.last_t_s);
                    }
                    pending.push(p);
                }
                Err(e) => {
                    self.flush(&mut pending, &mut out).await;
                    out.push(Err(e));
                    return out;
                }
            }
        }
        self.flush(&mut pending, &mut out).await;
        out
    }

    /// Commits the pending chunks in one transaction and adds their acks to `out`; false when
    /// that failed (the error is in `out`, the stream ends).
    async fn flush(&mut self, pending: &mut Vec<Prepared>, out: &mut Vec<ApiResult<proto::ChunkAck>>) -> bool {
        if pending.is_empty() {
            return true;
        }
        let batch = std::mem::take(pending);
        let Some((open, _)) = self.session.as_mut() else {
            out.push(Err(ApiError::field("session", "FIELD_REQUIRED", "no session")));
            return false;
        };
        let (patient, session) = (open.name.patient, open.name.session);
        if batch.len() > 1 {
            let chunks: Vec<NewChunk> = batch.iter().map(|p| p.new.clone()).collect();
            match self
                .state
                .sessions
                .append_chunks(&self.caller, patient, session, chunks)
                .await
            {
                Ok(AppendOutcome::Stored { session_sample_count }) => {
                    let total: u64 = batch.iter().map(|p| u64::from(p.new.sample_count)).sum();
                    let mut count = session_sample_count.saturating_sub(total);
                    for p in &batch {
                        count += u64::from(p.new.sample_count);
                        out.push(Ok(ack(p.seq, false, count, Some(&p.data))));
                    }
                    open.record.sample_count = session_sample_count;
                    return true;
                }
                // Another stream of the session stored the first one: chunk by chunk, as below.
                Ok(AppendOutcome::Exists { .. }) => {}
                Err(e) => {
                    out.push(Err(e.into()));
                    return false;
                }
            }
        }
        for p in batch {
            let result = self.store_one(p).await;
            let failed = result.is_err();
            out.push(result);
            if failed {
                return false;
            }
        }
        true
    }

    /// The checks of a chunk against what the stream knows of the session, then its conversion.
    async fn prepare(&mut self, c: proto::SessionChunk) -> ApiResult<Step> {
        if self.session.is_none() {
            let open = open_session(&self.state, self.caller.clinic, "session", &c.session).await?;
            let converter =
                SampleConverter::new(&open.loaded.model, open.modality, &open.layout).map_err(layout_error)?;
            self.session = Some((open, Arc::new(std::sync::Mutex::new(converter))));
        }
        let Some((open, converter)) = self.session.as_mut() else {
            return Err(ApiError::field("session", "FIELD_REQUIRED", "no session"));
        };
        if c.session != open.name.name() {
            let same = SessionName::parse("session", &c.session).is_ok_and(|n| n == open.name);
            if !same {
                return Err(ApiError::field(
                    "session",
                    "SESSION_CHANGED_IN_STREAM",
                    "every chunk of a stream must name the session of its first chunk",
                ));
            }
        }
        let width = open.record.sample_width as usize;
        check_chunk_shape(&c, width, self.state.limits.max_samples_per_chunk)?;
        let (patient, session) = (open.name.patient, open.name.session);
        if c.seq > open.record.next_seq {
            // Another stream of the session (the client's previous connection, still finishing)
            // may have stored chunks since this one read the session.
            open.record = self
                .state
                .sessions
                .get_session(self.caller.clinic, patient, session)
                .await?;
        }
        if c.seq < open.record.next_seq {
            let stored = self
                .state
                .sessions
                .get_chunk(self.caller.clinic, patient, session, c.seq)
                .await?
                .ok_or_else(|| StoreError::Corrupt(format!("session {session} lacks chunk {}", c.seq)))?;
            return replay(&stored, &c, open.record.sample_count).map(Step::Ready);
        }
        if open.record.closed {
            return Err(StoreError::SessionClosed(session).into());
        }
        if c.seq > open.record.next_seq {
            return Err(StoreError::SeqGap {
                expected: open.record.next_seq,
                got: c.seq,
            }
            .into());
        }
        if let Some(last) = open.record.last_t_s
            && c.t_s[0] <= last
        {
            return Err(ApiError::field(
                "t_s[0]",
                "TIME_NOT_INCREASING",
                format!("{} s does not follow the session's last sample at {last} s", c.t_s[0]),
            ));
        }
        if open.layout.kind == SampleKind::Fingertips
            && let Some(previous) = c.seq.checked_sub(1)
            && self.converter_follows != Some(previous)
        {
            // A resumed session (or one another stream wrote to since): the IK goes on from the
            // last stored sample rather than from scratch.
            let stored = self
                .state
                .sessions
                .get_chunk(self.caller.clinic, patient, session, previous)
                .await?
                .ok_or_else(|| StoreError::Corrupt(format!("session {session} lacks chunk {previous}")))?;
            let data = chunk::decode(&stored).map_err(|e| StoreError::Corrupt(format!("chunk {previous}: {e}")))?;
            lock(converter).resume_after(&data);
        }
        let (first_t_s, last_t_s) = (c.t_s[0], c.t_s[c.t_s.len() - 1]);
        let data = match open.layout.kind {
            // Cheap conversions stay on this task; IK and IMU decomposition go to a blocking thread.
            SampleKind::Coordinates | SampleKind::JointAngles => lock(converter)
                .convert(&open.loaded.model, c.t_s, c.values)
                .map_err(|e| sample_error(e, &open.layout, width))?,
            SampleKind::Fingertips | SampleKind::Imu => {
                let loaded = open.loaded.clone();
                let shared = converter.clone();
                let (t_s, values) = (c.t_s, c.values);
                tokio::task::spawn_blocking(move || lock(&shared).convert(&loaded.model, t_s, values))
                    .await
                    .map_err(|e| ApiError::internal("sample conversion task", e))?
                    .map_err(|e| sample_error(e, &open.layout, width))?
            }
        };
        self.converter_follows = Some(c.seq);
        let blob = chunk::encode(&data);
        let new = NewChunk {
            seq: c.seq,
            sample_count: data.len() as u32,
            first_t_s,
            last_t_s,
            data: blob,
        };
        Ok(Step::Append(Prepared {
            seq: c.seq,
            last_t_s,
            data,
            new,
        }))
    }

    /// Writes one prepared chunk in its own transaction.
    async fn store_one(&mut self, p: Prepared) -> ApiResult<proto::ChunkAck> {
        let Some((open, _)) = self.session.as_mut() else {
            return Err(ApiError::field("session", "FIELD_REQUIRED", "no session"));
        };
        let (patient, session) = (open.name.patient, open.name.session);
        let Prepared {
            seq,
            last_t_s,
            data,
            new,
        } = p;
        match self
            .state
            .sessions
            .append_chunk(&self.caller, patient, session, new)
            .await?
        {
            AppendOutcome::Stored { session_sample_count } => {
                open.record.next_seq = seq + 1;
                open.record.sample_count = session_sample_count;
                open.record.last_t_s = Some(last_t_s);
                Ok(ack(seq, false, session_sample_count, Some(&data)))
            }
            // Another stream stored this seq first: what this one knows of the session is old.
            AppendOutcome::Exists {
                data: stored,
                session_sample_count,
            } => {
                open.record = self
                    .state
                    .sessions
                    .get_session(self.caller.clinic, patient, session)
                    .await?;
                if chunk::same_upload(&stored, &data.t, &data.values) {
                    Ok(ack(
                        seq,
                        true,
                        session_sample_count,
                        chunk::decode(&stored).ok().as_ref(),
                    ))
                } else {
                    Err(chunk_conflict(seq))
                }
            }
        }
    }
}

/// The stream's converter (a poisoned lock is still a valid converter: conversions do not panic).
fn lock(m: &std::sync::Mutex<SampleConverter>) -> std::sync::MutexGuard<'_, SampleConverter> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn chunk_conflict(seq: u64) -> ApiError {
    ApiError::Conflict {
        field: "seq".to_owned(),
        code: "CHUNK_CONFLICT",
        reason: format!("chunk {seq} was stored before with different samples"),
    }
}

/// A resent chunk: acknowledged again when it is bit for bit the stored one, else ABORTED.
fn replay(stored: &[u8], c: &proto::SessionChunk, session_sample_count: u64) -> ApiResult<proto::ChunkAck> {
    if chunk::same_upload(stored, &c.t_s, &c.values) {
        Ok(ack(
            c.seq,
            true,
            session_sample_count,
            chunk::decode(stored).ok().as_ref(),
        ))
    } else {
        Err(chunk_conflict(c.seq))
    }
}

/// Reads every chunk of a session and joins them into one series (decoded straight into it).
async fn read_all(state: &AppState, clinic: ClinicId, open: &OpenSession) -> ApiResult<JoinedSamples> {
    let (patient, session) = (open.name.patient, open.name.session);
    let capacity = usize::try_from(open.record.sample_count).unwrap_or(0);
    let mut joined = JoinedSamples::with_capacity(capacity, open.layout.kind == SampleKind::Fingertips);
    let mut from = 0;
    loop {
        let page = state
            .sessions
            .read_chunks(clinic, patient, session, from, CHUNKS_PER_READ)
            .await?;
        let done = page.len() < CHUNKS_PER_READ as usize;
        for (seq, blob) in page {
            chunk::decode_append(&blob, &mut joined).map_err(|e| StoreError::Corrupt(format!("chunk {seq}: {e}")))?;
            from = seq + 1;
        }
        if done {
            return Ok(joined);
        }
    }
}

/// One session as the API answers it: a closed session's TAM graded against the normal that
/// applies now (src/service/progress/tam_normal.rs).
async fn graded_session(state: &AppState, clinic: ClinicId, r: &SessionRecord) -> ApiResult<proto::Session> {
    let patient = r.patient_id;
    let normals = TamNormals::load(state.metrics_reader(), clinic, patient, |s| r.closed && s == r.side).await?;
    session_to_proto(r, &normals)
}

/// Computes a session's metrics from its stored chunks, TAM graded against 260 / 140 deg (the
/// other hand's TAM, when it is the normal, is applied when the metrics are read).
fn session_metrics(
    model: &crate::kinematics::HandModel,
    modality: Modality,
    measured: u32,
    joined: &JoinedSamples,
) -> ApiResult<SessionMetrics> {
    let ctx = MetricsContext {
        model,
        modality,
        measured,
    };
    let samples = SessionSamples {
        t: &joined.t,
        joints: &joined.joints,
        outside_anatomical: &joined.outside_anatomical,
        outside_safe: &joined.outside_safe,
        ik_residual: joined.residuals.as_deref(),
    };
    compute_metrics(&ctx, &samples).map_err(|e| ApiError::internal("session metrics", e))
}

/// The filter and page-token scope of a list or progress request.
fn time_filter(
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

#[tonic::async_trait]
impl SessionService for Sessions {
    async fn start_session(
        &self,
        req: Request<proto::StartSessionRequest>,
    ) -> Result<Response<proto::Session>, Status> {
        rpc("StartSession", async {
            let ctx = context(&req)?;
            let r = req.into_inner();
            let patient = PatientId::parse_name("parent", &r.parent)?;
            record_patient(&patient);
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
            let version = if r.model_version.is_empty() {
                let side = side.ok_or_else(|| {
                    ApiError::field(
                        "side",
                        "FIELD_REQUIRED",
                        "a side is required when model_version is empty",
                    )
                })?;
                self.state
                    .model_service
                    .latest(ctx.caller.clinic, patient, side)
                    .await?
                    .version
            } else {
                let name = ModelVersionName::parse("model_version", &r.model_version)?;
                if name.patient != patient {
                    return Err(ApiError::field(
                        "model_version",
                        "PATIENT_MISMATCH",
                        "names a version of another patient than parent",
                    ));
                }
                name.version
            };
            let loaded = self
                .state
                .model_service
                .load(ctx.caller.clinic, ModelVersionName { patient, version })
                .await?;
            let model_side = loaded.model.side();
            if side.is_some_and(|s| s != model_side) {
                return Err(ApiError::Precondition {
                    field: "side".to_owned(),
                    code: "SIDE_MISMATCH",
                    reason: format!("the model version is of the {model_side:?} hand"),
                });
            }
            let converter = SampleConverter::new(&loaded.model, modality, &layout).map_err(layout_error)?;
            let new = NewSession {
                model_version: version,
                side: model_side,
                modality,
                exercise,
                layout,
                sample_width: converter.width() as u32,
                start_time,
            };
            let created = self
                .state
                .sessions
                .start_session(&ctx.caller, patient, new, request_id.map(|r| r.0))
                .await?;
            // A replayed start may return a session closed since.
            graded_session(&self.state, ctx.caller.clinic, &created.record).await
        })
        .await
    }

    type RecordSamplesStream = ResultStream<proto::ChunkAck>;

    async fn record_samples(
        &self,
        req: Request<Streaming<proto::SessionChunk>>,
    ) -> Result<Response<Self::RecordSamplesStream>, Status> {
        rpc("RecordSamples", async {
            let ctx = context(&req)?;
            let slot = self.state.streams.acquire(ctx.caller.clinic)?;
            let mut ingest = Ingest {
                state: self.state.clone(),
                caller: ctx.caller,
                session: None,
                converter_follows: None,
            };
            let clock = StreamClock {
                deadline: ctx.client_deadline,
                idle: self.state.limits.stream_idle_timeout,
                key: Some(key_watch(&req)?),
            };
            let mut inbound = req.into_inner();
            // Acks go back through a small channel: a client that stops reading them stops the
            // ingest after a few chunks instead of letting acknowledged work pile up.
            let (out, answers) = answers(slot, clock.clone(), 8);
            tokio::spawn(async move {
                let result = ingest.run(&mut inbound, &clock, &out).await;
                out.finish("RecordSamples", result);
            });
            let stream: Self::RecordSamplesStream = Box::pin(answers);
            Ok(stream)
        })
        .await
    }

    async fn close_session(
        &self,
        req: Request<proto::CloseSessionRequest>,
    ) -> Result<Response<proto::Session>, Status> {
        rpc("CloseSession", async {
            let ctx = context(&req)?;
            let r = req.into_inner();
            // Chunks that land while the metrics are computed make the close retry.
            for _ in 0..3 {
                let open = open_session(&self.state, ctx.caller.clinic, "name", &r.name).await?;
                if open.record.closed {
                    return graded_session(&self.state, ctx.caller.clinic, &open.record).await;
                }
                let measured = SampleConverter::new(&open.loaded.model, open.modality, &open.layout)
                    .map_err(layout_error)?
                    .measured();
                let chunks = read_all(&self.state, ctx.caller.clinic, &open).await?;
                let loaded = open.loaded.clone();
                let modality = open.modality;
                let metrics =
                    tokio::task::spawn_blocking(move || session_metrics(&loaded.model, modality, measured, &chunks))
                        .await
                        .map_err(|e| ApiError::internal("session metrics task", e))??;
                match self
                    .state
                    .sessions
                    .close_session(
                        &ctx.caller,
                        open.name.patient,
                        open.name.session,
                        open.record.next_seq,
                        &metrics,
                    )
                    .await
                {
                    Ok(record) => return graded_session(&self.state, ctx.caller.clinic, &record).await,
                    Err(StoreError::SessionChanged { .. }) => continue,
                    Err(e) => return Err(e.into()),
                }
            }
            // Every attempt lost the race: the name parsed in each of them.
            let session = SessionName::parse("name", &r.name)?.session;
            Err(ApiError::Store(StoreError::SessionChanged { session }))
        })
        .await
    }

    async fn get_session(&self, req: Request<proto::GetSessionRequest>) -> Result<Response<proto::Session>, Status> {
        rpc("GetSession", async {
            let ctx = context(&req)?;
            let name = SessionName::parse("name", &req.get_ref().name)?;
            record_patient(&name.patient);
            let record = self
                .state
                .sessions
                .get_session(ctx.caller.clinic, name.patient, name.session)
                .await?;
            graded_session(&self.state, ctx.caller.clinic, &record).await
        })
        .await
    }

    async fn list_sessions(
        &self,
        req: Request<proto::ListSessionsRequest>,
    ) -> Result<Response<proto::ListSessionsResponse>, Status> {
        rpc("ListSessions", async {
            let ctx = context(&req)?;
            let r = req.into_inner();
            let patient = PatientId::parse_name("parent", &r.parent)?;
            record_patient(&patient);
            let limit = page_size("page_size", r.page_size)?;
            let filter = time_filter(r.start_after.as_ref(), r.start_before.as_ref())?;
            let scope = format!(
                "sessions:{}:{}:{}:{}",
                ctx.caller.clinic,
                patient,
                filter.start_after.map_or(String::new(), |t| t.to_string()),
                filter.start_before.map_or(String::new(), |t| t.to_string())
            );
            let before = if r.page_token.is_empty() {
                None
            } else {
                let payload = self.state.tokens.decode(&scope, &r.page_token)?;
                let (t, id) = payload.split_once(',').ok_or(ApiError::BadPageToken)?;
                Some(SessionCursor {
                    start_time: t.parse().map_err(|_| ApiError::BadPageToken)?,
                    id: SessionId::from_uuid(uuid::Uuid::try_parse(id).map_err(|_| ApiError::BadPageToken)?),
                })
            };
            let rows = self
                .state
                .sessions
                .list_sessions(ctx.caller.clinic, patient, &filter, before, limit + 1)
                .await?;
            let (rows, next_page_token) = split_page(rows, limit, |last| {
                self.state
                    .tokens
                    .encode(&scope, &format!("{},{}", last.start_time, last.id))
            });
            let graded = |side| rows.iter().any(|r| r.closed && r.side == side);
            let normals = TamNormals::load(self.state.metrics_reader(), ctx.caller.clinic, patient, graded).await?;
            Ok(proto::ListSessionsResponse {
                sessions: rows
                    .iter()
                    .map(|r| session_to_proto(r, &normals))
                    .collect::<ApiResult<_>>()?,
                next_page_token,
            })
        })
        .await
    }

    type StreamSessionSamplesStream = ResultStream<proto::SessionSamples>;

    async fn stream_session_samples(
        &self,
        req: Request<proto::StreamSessionSamplesRequest>,
    ) -> Result<Response<Self::StreamSessionSamplesStream>, Status> {
        rpc("StreamSessionSamples", async {
            let ctx = context(&req)?;
            let key = key_watch(&req)?;
            let slot = self.state.streams.acquire(ctx.caller.clinic)?;
            let r = req.into_inner();
            let name = SessionName::parse("name", &r.name)?;
            record_patient(&name.patient);
            let clinic = ctx.caller.clinic;
            // Checks the session exists before the stream starts (NOT_FOUND as the call's status).
            self.state
                .sessions
                .get_session(clinic, name.patient, name.session)
                .await?;
            let state = self.state.clone();
            let clock = StreamClock {
                deadline: ctx.deadline,
                idle: self.state.limits.stream_idle_timeout,
                key: Some(key),
            };
            let (out, answers) = answers(slot, clock, 4);
            tokio::spawn(async move {
                let result = send_samples(&state, clinic, name, r.from_seq, &out).await;
                out.finish("StreamSessionSamples", result);
            });
            let stream: Self::StreamSessionSamplesStream = Box::pin(answers);
            Ok(stream)
        })
        .await
    }

    async fn get_progress(&self, req: Request<proto::GetProgressRequest>) -> Result<Response<proto::Progress>, Status> {
        rpc("GetProgress", async {
            let ctx = context(&req)?;
            let answer =
                super::progress::progress(self.state.metrics_reader(), ctx.caller.clinic, req.get_ref()).await?;
            super::check_answer_size("metrics", &answer, self.state.limits.max_message_bytes)?;
            Ok(answer)
        })
        .await
    }

    async fn render_progress_chart(
        &self,
        req: Request<proto::RenderProgressChartRequest>,
    ) -> Result<Response<proto::ProgressChart>, Status> {
        rpc("RenderProgressChart", async {
            let ctx = context(&req)?;
            let answer = super::progress::chart(self.state.metrics_reader(), ctx.caller.clinic, req.get_ref()).await?;
            super::check_answer_size("query.metrics", &answer, self.state.limits.max_message_bytes)?;
            Ok(answer)
        })
        .await
    }

    async fn render_progress_report(
        &self,
        req: Request<proto::RenderProgressReportRequest>,
    ) -> Result<Response<proto::ProgressReport>, Status> {
        rpc("RenderProgressReport", async {
            let ctx = context(&req)?;
            let answer = super::progress::report(self.state.metrics_reader(), ctx.caller.clinic, req.get_ref()).await?;
            super::check_answer_size("query.metrics", &answer, self.state.limits.max_message_bytes)?;
            Ok(answer)
        })
        .await
    }

    async fn delete_session(&self, req: Request<proto::DeleteSessionRequest>) -> Result<Response<()>, Status> {
        rpc("DeleteSession", async {
            let ctx = context(&req)?;
            let name = SessionName::parse("name", &req.get_ref().name)?;
            record_patient(&name.patient);
            self.state
                .sessions
                .delete_session(&ctx.caller, name.patient, name.session)
                .await?;
            self.state.metrics.forget_session(name.patient, name.session);
            Ok(())
        })
        .await
    }
}

/// Streams a session's stored chunks from `from` on, a page of reads at a time, until the last
/// one, the client going away, or the request's deadline.
async fn send_samples(
    state: &AppState,
    clinic: ClinicId,
    name: SessionName,
    mut from: u64,
    out: &Outbound<proto::SessionSamples>,
) -> ApiResult<()> {
    loop {
        out.check_deadline()?;
        let page = state
            .sessions
            .read_chunks(clinic, name.patient, name.session, from, CHUNKS_PER_READ)
            .await?;
        let done = page.len() < CHUNKS_PER_READ as usize;
        for (seq, blob) in page {
            let data = chunk::decode(&blob).map_err(|e| StoreError::Corrupt(format!("chunk {seq}: {e}")))?;
            if !out.send(samples_to_proto(seq, data)).await? {
                return Ok(()); // the client went away
            }
            from = seq + 1;
        }
        if done {
            return Ok(());
        }
    }
}

fn samples_to_proto(seq: u64, d: ChunkData) -> proto::SessionSamples {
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

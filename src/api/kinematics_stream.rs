//! `KinematicsService.StreamKinematics`: live kinematics, one bidirectional stream per hand.
//! Wire only: the start and the frames are converted and checked here and in
//! [`crate::service::live`], which solves them.
//!
//! Two tasks per stream. The reader takes the client's messages (idle limit, deadline and key
//! checks through [`StreamClock`]), checks each frame and puts it in a bounded queue, latest
//! wins: at the limit the oldest waiting frame is dropped and counted. The worker takes what is
//! queued (up to [`MAX_ANSWERS_PER_MESSAGE`] frames at a time), solves it and sends the answers as
//! one message through a bounded [`Outbound`] (a client that does not read stops the worker, not
//! the reader, so frames then drop at the queue instead of piling up). Cheap frames (joint
//! angles, IMU: well under a microsecond each) are solved on the worker itself; fingertip IK and
//! skeleton fits, microseconds to tens of microseconds each, are solved a batch at a time on the
//! blocking pool, so a burst never holds an async worker thread for long and a single frame does
//! not pay a thread hand-off per frame.

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use nalgebra::UnitQuaternion;
use tokio::sync::{Notify, mpsc};
use tokio_stream::Stream;
use tonic::{Request, Status, Streaming};

use super::auth::{context, key_watch};
use super::convert::{finger, joint_to_proto, modality, model_spec, side};
use super::error::{ApiError, ApiResult};
use super::kinematics_options::ik_options;
use super::session_convert::session_name;
use super::streams::{Outbound, StreamClock, answers};
use super::{AppState, record_patient};
use crate::domain::{Caller, ClinicId, ModelVersionName, PatientId, Role, SessionName, UnitQuat};
use crate::kinematics::landmarks::LandmarkLayout;
use crate::kinematics::{Finger, Frame};
use crate::proto;
use crate::proto::stream_kinematics_request::Message;
use crate::service::live::{
    DEFAULT_MAX_QUEUED_FRAMES, FrameData, LiveAnswer, LiveInput, LiveModel, LiveOutputs, LiveSolver, LiveSpec,
    MAX_QUEUED_FRAMES, RawFrame, TEE_CHUNK_AGE, Tee, TeeAck, TeeSample, TeeStream, default_fingertip_ik_options,
};
use crate::service::model_cache::LoadedModel;
use crate::service::models::{ModelRef, inline_model};
use crate::sessions::imu::Segment;

/// Answer messages the server holds for a client that reads slowly: past them the worker waits
/// (and frames drop at the queue).
const OUTBOUND_MESSAGES: usize = 4;
/// Most frame answers in one message (a burst of queued frames is answered in a few messages).
pub const MAX_ANSWERS_PER_MESSAGE: usize = 256;
/// With a tee: frames held beyond `max_queued_frames` (their answers dropped, still to be
/// recorded) before the reader stops reading.
const TEE_EXTRA_FRAMES: usize = 256;
/// With a tee: worker batches waiting for the recorder before the worker waits.
const TEE_MESSAGES: usize = 4;

/// A streamed answer (the kinematics services' streaming return type).
pub type ResultStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

pub type StreamKinematicsStream = ResultStream<proto::StreamKinematicsResponse>;

/// A frame waiting for the worker.
struct Queued {
    seq: u64,
    device_time: f64,
    received: Instant,
    data: FrameData,
    /// Still to be answered (with a tee a frame whose answer is dropped stays, to be recorded).
    answer: bool,
}

/// What the reader hands the worker, in the client's order. Frames, the common case, sit in
/// place in the preallocated queue (no allocation per frame).
#[allow(
    clippy::large_enum_variant,
    reason = "frames are stored in place in a preallocated queue"
)]
enum Item {
    Frame(Queued),
    /// A reload: the model resolved again.
    Reload(Arc<LoadedModel>, Option<ModelVersionName>),
    /// The request stream ended: cleanly (`Ok`) or with the error to end the answer with.
    End(ApiResult<()>),
}

#[derive(Default)]
struct QueueState {
    items: VecDeque<Item>,
    /// Frames among `items`.
    frames: usize,
    /// Frames among `items` still to be answered (all of them without a tee).
    answerable: usize,
    /// Frames dropped since the worker last took frames.
    dropped: u32,
    /// The worker has ended: the reader stops.
    closed: bool,
}

/// The bounded frame queue between the reader and the worker.
struct Queue {
    state: Mutex<QueueState>,
    ready: Notify,
    /// Room for the reader again (with a tee).
    room: Notify,
    /// Frames still to be answered at most.
    limit: usize,
    /// With a tee: frames held at most (answered or not); the reader waits for room past it.
    tee_capacity: Option<usize>,
}

impl Queue {
    fn lock(&self) -> std::sync::MutexGuard<'_, QueueState> {
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// With a tee, waits until the queue has room for a frame (flow control: the reader stops
    /// reading while recording lags). Returns at once without a tee or once the worker has ended.
    async fn room(&self) {
        let Some(capacity) = self.tee_capacity else {
            return;
        };
        loop {
            let notified = self.room.notified();
            {
                let s = self.lock();
                if s.closed || s.frames < capacity {
                    return;
                }
            }
            notified.await;
        }
    }

    /// Queues a frame, dropping the oldest waiting frame at the limit (with a tee, only its
    /// answer: the frame stays to be recorded). `false` once the worker has ended.
    fn push_frame(&self, seq: u64, device_time: f64, received: Instant, data: FrameData) -> bool {
        let mut s = self.lock();
        if s.closed {
            return false;
        }
        if s.answerable >= self.limit {
            if self.tee_capacity.is_some() {
                if let Some(Item::Frame(f)) = s
                    .items
                    .iter_mut()
                    .find(|i| matches!(i, Item::Frame(Queued { answer: true, .. })))
                {
                    f.answer = false;
                    s.answerable -= 1;
                    s.dropped = s.dropped.saturating_add(1);
                }
            } else if let Some(i) = s.items.iter().position(|i| matches!(i, Item::Frame(_)))
                && s.items.remove(i).is_some()
            {
                s.frames -= 1;
                s.answerable -= 1;
                s.dropped = s.dropped.saturating_add(1);
            }
        }
        s.items.push_back(Item::Frame(Queued {
            seq,
            device_time,
            received,
            data,
            answer: true,
        }));
        s.frames += 1;
        s.answerable += 1;
        drop(s);
        self.ready.notify_one();
        true
    }

    fn push(&self, item: Item) {
        let mut s = self.lock();
        if let Item::End(Err(ApiError::DeadlineExceeded | ApiError::Unauthenticated(_))) = &item {
            // Past the deadline or with a revoked key nothing more is computed.
            s.items.clear();
            s.frames = 0;
            s.answerable = 0;
        }
        s.items.push_back(item);
        drop(s);
        self.ready.notify_one();
        self.room.notify_one();
    }

    fn close(&self) {
        self.lock().closed = true;
        self.room.notify_one();
    }
}

/// The start of a stream, converted.
struct Start {
    model: LiveModel,
    spec: LiveSpec,
    limit: usize,
    tee: Option<SessionName>,
}

fn live_model(clinic: ClinicId, r: Option<&proto::ModelRef>) -> ApiResult<LiveModel> {
    use proto::model_ref::Source;
    let source = r.and_then(|r| r.source.as_ref()).ok_or_else(|| {
        ApiError::field(
            "start.model",
            "FIELD_REQUIRED",
            "a version, latest or inline_spec is required",
        )
    })?;
    Ok(match source {
        Source::Version(text) => {
            let name = ModelVersionName::parse("start.model.version", text)?;
            record_patient(&name.patient);
            LiveModel::Stored(ModelRef::Version(name))
        }
        Source::Latest(latest) => {
            let patient = PatientId::parse_name("start.model.latest.patient", &latest.patient)?;
            record_patient(&patient);
            let side = side("start.model.latest.side", latest.side)?;
            LiveModel::Stored(ModelRef::Latest { patient, side })
        }
        Source::InlineSpec(spec) => {
            let spec = model_spec("start.model.inline_spec", Some(spec))?;
            LiveModel::Inline(inline_model(clinic, spec).map_err(|e| e.within("start.model.inline_spec."))?)
        }
    })
}

fn segment(field: &str, v: i32) -> ApiResult<Segment> {
    Segment::from_number(v).ok_or_else(|| ApiError::field(field, "SEGMENT_INVALID", format!("{v} is not a segment")))
}

fn start(clinic: ClinicId, s: &proto::StreamKinematicsStart) -> ApiResult<Start> {
    let tee = if s.tee_session.is_empty() {
        None
    } else {
        Some(session_name("start.tee_session", &s.tee_session)?)
    };
    let modality = modality("start.modality", s.modality)?;
    let kind = match proto::StreamInput::try_from(s.input) {
        Ok(proto::StreamInput::Unspecified) => {
            return Err(ApiError::field(
                "start.input",
                "FIELD_REQUIRED",
                "the frames' input kind is required",
            ));
        }
        Ok(k) => k,
        Err(_) => {
            return Err(ApiError::field(
                "start.input",
                "STREAM_INPUT_INVALID",
                format!("{} is not a stream input", s.input),
            ));
        }
    };
    let fingertips_expected = kind == proto::StreamInput::Fingertips;
    let sensors_expected = kind == proto::StreamInput::Imu;
    if !fingertips_expected && !s.fingertips.is_empty() {
        return Err(ApiError::field(
            "start.fingertips",
            "FIELD_UNEXPECTED",
            "only for FINGERTIPS input",
        ));
    }
    if !sensors_expected && !s.imu_sensors.is_empty() {
        return Err(ApiError::field(
            "start.imu_sensors",
            "FIELD_UNEXPECTED",
            "only for IMU input",
        ));
    }
    let input = match kind {
        proto::StreamInput::JointAngles => LiveInput::JointAngles,
        proto::StreamInput::Fingertips => {
            if s.fingertips.is_empty() {
                return Err(ApiError::field(
                    "start.fingertips",
                    "FIELD_REQUIRED",
                    "at least one finger is required",
                ));
            }
            let mut fingers: Vec<Finger> = Vec::with_capacity(s.fingertips.len());
            for (i, f) in s.fingertips.iter().enumerate() {
                let f = finger(&format!("start.fingertips[{i}]"), *f)?;
                if fingers.contains(&f) {
                    return Err(ApiError::field(
                        format!("start.fingertips[{i}]"),
                        "FINGER_REPEATED",
                        format!("{f} is listed twice"),
                    ));
                }
                fingers.push(f);
            }
            LiveInput::Fingertips(fingers)
        }
        proto::StreamInput::Imu => {
            if s.imu_sensors.len() < 2 {
                return Err(ApiError::field(
                    "start.imu_sensors",
                    "FIELD_REQUIRED",
                    format!("{} sensor(s): at least two are needed", s.imu_sensors.len()),
                ));
            }
            let mut sensors = Vec::with_capacity(s.imu_sensors.len());
            for (i, sensor) in s.imu_sensors.iter().enumerate() {
                let seg = segment(&format!("start.imu_sensors[{i}].segment"), sensor.segment)?;
                let mounting = match &sensor.mounting {
                    None => UnitQuaternion::identity(),
                    Some(q) => UnitQuat::parse(&format!("start.imu_sensors[{i}].mounting"), q.w, q.x, q.y, q.z)?.get(),
                };
                sensors.push((seg, mounting));
            }
            LiveInput::Imu(sensors)
        }
        proto::StreamInput::MediapipeHands => LiveInput::Skeleton(LandmarkLayout::MediaPipeHands),
        proto::StreamInput::OpenxrHand => LiveInput::Skeleton(LandmarkLayout::OpenXr),
        proto::StreamInput::Unspecified => {
            return Err(ApiError::field(
                "start.input",
                "FIELD_REQUIRED",
                "the frames' input kind is required",
            ));
        }
    };
    let limit = match s.max_queued_frames {
        0 => DEFAULT_MAX_QUEUED_FRAMES,
        n if (n as usize) <= MAX_QUEUED_FRAMES => n as usize,
        n => {
            return Err(ApiError::field(
                "start.max_queued_frames",
                "OPTION_INVALID",
                format!("{n} is over the limit of {MAX_QUEUED_FRAMES}"),
            ));
        }
    };
    let ik = match &s.ik_options {
        None => default_fingertip_ik_options(),
        // The options' errors name "options.*": here they are "start.ik_options.*".
        Some(o) => ik_options(Some(o)).map_err(|e| {
            if let ApiError::Field(f) = e {
                let field = f.field.strip_prefix("options.").unwrap_or(&f.field).to_owned();
                ApiError::Field(crate::domain::FieldError { field, ..f }.within("start.ik_options."))
            } else {
                e
            }
        })?,
    };
    Ok(Start {
        model: live_model(clinic, s.model.as_ref())?,
        spec: LiveSpec {
            modality,
            input,
            outputs: LiveOutputs {
                coordinates: s.include_coordinates,
                joint_angles: s.include_joint_angles,
                tips: s.include_tips,
                joint_frames: s.include_joint_frames,
            },
            ik,
        },
        limit,
        tee,
    })
}

fn ready(solver: &LiveSolver, limit: usize, reloaded: bool) -> proto::StreamKinematicsResponse {
    proto::StreamKinematicsResponse {
        ready: Some(proto::StreamReady {
            model_version: solver.version().map(|v| v.name()).unwrap_or_default(),
            coordinates: solver.coordinates().iter().map(|j| joint_to_proto(*j)).collect(),
            max_queued_frames: limit as u32,
            reloaded,
        }),
        answers: Vec::new(),
        recorded: Vec::new(),
    }
}

/// Opens the stream: the worker runs after the handler has returned.
pub async fn open(
    state: Arc<AppState>,
    req: Request<Streaming<proto::StreamKinematicsRequest>>,
) -> ApiResult<StreamKinematicsStream> {
    let ctx = context(&req)?;
    let slot = state.streams.acquire(ctx.caller.clinic)?;
    // As a session's sample stream, a live stream lasts as long as the client streams: the
    // server's request timeout (meant for one call's work) does not cut it, a client deadline does.
    let clock = StreamClock {
        deadline: ctx.client_deadline,
        idle: state.limits.stream_idle_timeout,
        key: Some(key_watch(&req)?),
    };
    let inbound = req.into_inner();
    let (out, answers) = answers(slot, clock.clone(), OUTBOUND_MESSAGES);
    let caller = ctx.caller;
    tokio::spawn(async move {
        let result = run(state, caller, inbound, clock, &out).await;
        out.finish("StreamKinematics", result);
    });
    Ok(Box::pin(answers))
}

async fn run(
    state: Arc<AppState>,
    caller: Caller,
    mut inbound: Streaming<proto::StreamKinematicsRequest>,
    clock: StreamClock,
    out: &Outbound<proto::StreamKinematicsResponse>,
) -> ApiResult<()> {
    let first = match clock.next(&mut inbound).await? {
        None => return Ok(()),
        Some(m) => m.map_err(ApiError::Stream)?,
    };
    let Some(Message::Start(s)) = first.message else {
        return Err(ApiError::field(
            "start",
            "FIELD_REQUIRED",
            "the first message of the stream must be a start",
        ));
    };
    let clinic = caller.clinic;
    let started = Instant::now();
    let Start {
        model,
        spec,
        limit,
        tee,
    } = start(clinic, &s)?;
    let (loaded, version) = model.resolve(&state.model_service, clinic).await?;
    let tee = match tee {
        None => None,
        // The stream is a read; recording through it is a write.
        Some(_) if caller.role == Role::ReadOnly => {
            return Err(ApiError::PermissionDenied {
                method: "StreamKinematics with start.tee_session",
            });
        }
        Some(name) => Some(
            Tee::open(
                state.sessions.clone(),
                &state.model_service,
                caller,
                name,
                state.limits.max_samples_per_chunk,
                TeeStream {
                    model: &loaded,
                    version: version.as_ref(),
                    input: &spec.input,
                },
            )
            .await?,
        ),
    };
    let solver = LiveSolver::new(loaded, version, spec.clone())?;
    if !out.send(ready(&solver, limit, false)).await? {
        return Ok(());
    }
    let tee_capacity = tee.as_ref().map(|_| limit + TEE_EXTRA_FRAMES);
    let queue = Arc::new(Queue {
        state: Mutex::new(QueueState {
            items: VecDeque::with_capacity(tee_capacity.unwrap_or(limit) + 4),
            ..QueueState::default()
        }),
        ready: Notify::new(),
        room: Notify::new(),
        limit,
        tee_capacity,
    });
    let reader = tokio::spawn(read(state, clinic, inbound, clock, queue.clone(), model, spec));
    let result = match tee {
        None => work(solver, &queue, out, started, limit, None).await,
        Some(tee) => {
            let (tx, rx) = mpsc::channel(TEE_MESSAGES);
            let worker = work(solver, &queue, out, started, limit, Some(tx));
            let recorder = record(tee, rx, out);
            tokio::pin!(worker, recorder);
            let mut worked: Option<ApiResult<()>> = None;
            loop {
                tokio::select! {
                    w = &mut worker, if worked.is_none() => {
                        if let Err(e @ (ApiError::DeadlineExceeded | ApiError::Unauthenticated(_))) = w {
                            // Nothing more is written past the deadline or with a revoked key.
                            break Err(e);
                        }
                        worked = Some(w);
                    }
                    r = &mut recorder => {
                        // The recorder ends after the worker (its channel closed) or on an error.
                        break r.and(worked.unwrap_or(Ok(())));
                    }
                }
            }
        }
    };
    queue.close();
    reader.abort();
    result
}

/// Records the worker's solved frames into the tee's session: chunks of up to
/// [`crate::service::live::TEE_FRAMES_PER_CHUNK`] frames, committed when full, when the oldest
/// pending frame is [`TEE_CHUNK_AGE`] old or when the worker ends; each commit acknowledged in the
/// answer stream. A full channel stops the worker (flow control, nothing is dropped).
async fn record(
    mut tee: Tee,
    mut rx: mpsc::Receiver<Vec<TeeSample>>,
    out: &Outbound<proto::StreamKinematicsResponse>,
) -> ApiResult<()> {
    let mut acks = Vec::new();
    let mut oldest: Option<tokio::time::Instant> = None;
    loop {
        let next = match oldest {
            None => rx.recv().await,
            Some(at) => match tokio::time::timeout_at(at + TEE_CHUNK_AGE, rx.recv()).await {
                Ok(next) => next,
                Err(_) => {
                    tee.flush(&mut acks).await?;
                    oldest = None;
                    send_acks(out, &mut acks).await?;
                    continue;
                }
            },
        };
        let Some(samples) = next else {
            tee.flush(&mut acks).await?;
            send_acks(out, &mut acks).await?;
            return Ok(());
        };
        for sample in samples {
            tee.push(sample, &mut acks).await?;
        }
        if tee.pending() == 0 {
            oldest = None;
        } else if oldest.is_none() {
            oldest = Some(tokio::time::Instant::now());
        }
        send_acks(out, &mut acks).await?;
    }
}

async fn send_acks(out: &Outbound<proto::StreamKinematicsResponse>, acks: &mut Vec<TeeAck>) -> ApiResult<()> {
    if acks.is_empty() {
        return Ok(());
    }
    let recorded = acks
        .drain(..)
        .map(|a| proto::StreamTeeAck {
            chunk_seq: a.chunk_seq,
            first_frame_seq: a.first_frame_seq,
            last_frame_seq: a.last_frame_seq,
            frames: a.frames,
            replayed: a.replayed,
            session_sample_count: a.session_sample_count,
            outside_anatomical: a.outside_anatomical,
            outside_safe: a.outside_safe,
        })
        .collect();
    out.send(proto::StreamKinematicsResponse {
        ready: None,
        answers: Vec::new(),
        recorded,
    })
    .await?;
    Ok(())
}

/// Converts and queues the client's messages until its stream ends or fails.
async fn read(
    state: Arc<AppState>,
    clinic: ClinicId,
    mut inbound: Streaming<proto::StreamKinematicsRequest>,
    clock: StreamClock,
    queue: Arc<Queue>,
    model: LiveModel,
    spec: LiveSpec,
) {
    let tee = queue.tee_capacity.is_some();
    let mut last_seq: Option<u64> = None;
    let mut last_time: Option<f64> = None;
    let end = loop {
        // With a tee, nothing more is read while the queue is full (recording lags).
        queue.room().await;
        let message = match clock.next(&mut inbound).await {
            Ok(None) => break Ok(()),
            Ok(Some(Ok(m))) => m,
            Ok(Some(Err(status))) => break Err(ApiError::Stream(status)),
            Err(e) => break Err(e),
        };
        match message.message {
            Some(Message::Frame(f)) => {
                let received = Instant::now();
                match frame(&spec, &f, last_seq, tee.then_some(last_time).flatten()) {
                    Ok(data) => {
                        last_seq = Some(f.seq);
                        last_time = Some(f.device_time_s);
                        if !queue.push_frame(f.seq, f.device_time_s, received, data) {
                            return;
                        }
                    }
                    Err(e) => break Err(e),
                }
            }
            Some(Message::Reload(_)) => match model.resolve(&state.model_service, clinic).await {
                Ok((loaded, version)) => queue.push(Item::Reload(loaded, version)),
                Err(e) => break Err(e.into()),
            },
            Some(Message::Start(_)) => {
                break Err(ApiError::field(
                    "start",
                    "START_REPEATED",
                    "a stream has one start, its first message",
                ));
            }
            None => {
                break Err(ApiError::field(
                    "message",
                    "FIELD_REQUIRED",
                    "a frame or a reload is required",
                ));
            }
        }
    };
    queue.push(Item::End(end));
}

/// One frame, checked; `last_time` (with a tee) is the previous frame's device time, which this
/// one's must follow.
fn frame(
    spec: &LiveSpec,
    f: &proto::StreamFrame,
    last_seq: Option<u64>,
    last_time: Option<f64>,
) -> ApiResult<FrameData> {
    use proto::stream_frame::Input;
    if let Some(last) = last_seq
        && f.seq <= last
    {
        return Err(ApiError::field(
            "frame.seq",
            "SEQ_NOT_INCREASING",
            format!("{} is not above the previous frame's {last}", f.seq),
        ));
    }
    if !f.device_time_s.is_finite() {
        return Err(ApiError::field(
            "frame.device_time_s",
            "VALUE_NOT_FINITE",
            format!("{} is not finite", f.device_time_s),
        ));
    }
    if let Some(last) = last_time
        && f.device_time_s <= last
    {
        return Err(ApiError::field(
            "frame.device_time_s",
            "TIME_NOT_INCREASING",
            format!(
                "{} s is not after the previous frame's {last} s (a tee records it as a sample time)",
                f.device_time_s
            ),
        ));
    }
    let raw = match &f.input {
        None => {
            return Err(ApiError::field(
                "frame.input",
                "FIELD_REQUIRED",
                format!("the frame's {} are required", spec.input_name()),
            ));
        }
        Some(Input::JointAngles(a)) => RawFrame::JointAngles(&a.values_rad),
        Some(Input::Fingertips(t)) => RawFrame::Fingertips(&t.positions_m),
        Some(Input::Imu(i)) => RawFrame::Imu(&i.orientations),
        Some(Input::Skeleton(s)) => RawFrame::Skeleton {
            points: &s.points,
            weights: &s.weights,
        },
    };
    Ok(spec.frame(raw)?)
}

/// One frame taken by the worker, with its answer.
struct Solved {
    seq: u64,
    device_time: f64,
    received: Instant,
    started: Instant,
    compute: f64,
    dropped: u32,
    /// Answered (else only recorded: its answer was dropped).
    wanted: bool,
    answer: LiveAnswer,
}

/// The worker's reusable buffers, moved to the blocking pool and back with the solver.
struct Batch {
    solver: LiveSolver,
    frames: Vec<Queued>,
    /// The answers of the first `count` frames (entries are reused, never cleared).
    solved: Vec<Solved>,
    count: usize,
}

/// Solves the batch's frames in order until the first error or the deadline (checked before
/// each frame, so the answer leaves within one frame's compute of it).
fn solve_batch(batch: &mut Batch, first_dropped: u32, deadline: Option<Instant>) -> ApiResult<()> {
    let Batch {
        solver,
        frames,
        solved,
        count,
    } = batch;
    *count = 0;
    if solved.len() < frames.len() {
        // Grows once to the largest batch the stream has seen.
        let now = Instant::now();
        solved.resize_with(frames.len(), || Solved {
            seq: 0,
            device_time: 0.0,
            received: now,
            started: now,
            compute: 0.0,
            dropped: 0,
            wanted: true,
            answer: LiveAnswer::default(),
        });
    }
    for (k, (f, s)) in frames.iter().zip(solved.iter_mut()).enumerate() {
        let started = Instant::now();
        if deadline.is_some_and(|at| started >= at) {
            return Err(ApiError::DeadlineExceeded);
        }
        solver.solve(&f.data, &mut s.answer)?;
        s.seq = f.seq;
        s.device_time = f.device_time;
        s.received = f.received;
        s.started = started;
        s.compute = started.elapsed().as_secs_f64();
        s.dropped = if k == 0 { first_dropped } else { 0 };
        s.wanted = f.answer;
        *count = k + 1;
    }
    Ok(())
}

/// Takes queued frames, solves them and sends their answers, until the reader's end.
async fn work(
    solver: LiveSolver,
    queue: &Queue,
    out: &Outbound<proto::StreamKinematicsResponse>,
    started: Instant,
    limit: usize,
    tee: Option<mpsc::Sender<Vec<TeeSample>>>,
) -> ApiResult<()> {
    let inline = matches!(solver.spec().input, LiveInput::JointAngles | LiveInput::Imu(_));
    let outputs = solver.spec().outputs;
    let mut batch = Some(Batch {
        solver,
        frames: Vec::with_capacity(MAX_ANSWERS_PER_MESSAGE),
        solved: Vec::new(),
        count: 0,
    });
    let mut dropped_total: u64 = 0;
    // Answers dropped and not yet reported (with a tee, a batch may answer none of its frames).
    let mut carried: u32 = 0;
    loop {
        // Take the frames at the head of the queue, or the item after them.
        let (dropped, next) = loop {
            let notified = queue.ready.notified();
            {
                let mut s = queue.lock();
                let Some(b) = batch.as_mut() else {
                    return Err(ApiError::internal("live stream worker", "the batch was lost"));
                };
                while b.frames.len() < MAX_ANSWERS_PER_MESSAGE && matches!(s.items.front(), Some(Item::Frame(_))) {
                    if let Some(Item::Frame(f)) = s.items.pop_front() {
                        s.frames -= 1;
                        if f.answer {
                            s.answerable -= 1;
                        }
                        b.frames.push(f);
                    }
                }
                if !b.frames.is_empty() {
                    queue.room.notify_one();
                }
                let next = if b.frames.is_empty() { s.items.pop_front() } else { None };
                if !b.frames.is_empty() || next.is_some() {
                    let dropped = if b.frames.is_empty() {
                        0
                    } else {
                        std::mem::take(&mut s.dropped)
                    };
                    break (dropped, next);
                }
            }
            notified.await;
        };
        match next {
            Some(Item::Frame(_)) | None => {}
            Some(Item::Reload(loaded, version)) => {
                let Some(b) = batch.as_mut() else {
                    return Err(ApiError::internal("live stream worker", "the batch was lost"));
                };
                b.solver.reload(loaded, version)?;
                if !out.send(ready(&b.solver, limit, true)).await? {
                    return Ok(());
                }
                continue;
            }
            Some(Item::End(result)) => return result,
        }
        out.check_deadline()?;
        let deadline = out.deadline();
        let Some(mut b) = batch.take() else {
            return Err(ApiError::internal("live stream worker", "the batch was lost"));
        };
        let result = if inline {
            let r = solve_batch(&mut b, dropped, deadline);
            batch = Some(b);
            r
        } else {
            let (back, r) = tokio::task::spawn_blocking(move || {
                let r = solve_batch(&mut b, dropped, deadline);
                (b, r)
            })
            .await
            .map_err(|e| ApiError::internal("live stream task", e))?;
            batch = Some(back);
            r
        };
        let Some(b) = batch.as_mut() else {
            return Err(ApiError::internal("live stream worker", "the batch was lost"));
        };
        // Every frame solved is recorded (answered or not), before its answer waits for the client.
        if let Some(tx) = &tee
            && b.count > 0
        {
            let samples = b.solved[..b.count]
                .iter()
                .map(|s| TeeSample {
                    seq: s.seq,
                    t_s: s.device_time,
                    theta: s.answer.theta,
                })
                .collect();
            if tx.send(samples).await.is_err() {
                // The recorder has ended (with its error).
                return Ok(());
            }
        }
        // The answers of the frames solved before an error go out first.
        let mut answers = Vec::with_capacity(b.count);
        for s in &mut b.solved[..b.count] {
            dropped_total += u64::from(s.dropped);
            carried = carried.saturating_add(s.dropped);
            if s.wanted {
                s.dropped = std::mem::take(&mut carried);
                answers.push(answer_to_proto(s, outputs, started, dropped_total));
            }
        }
        b.frames.clear();
        if !answers.is_empty()
            && !out
                .send(proto::StreamKinematicsResponse {
                    ready: None,
                    answers,
                    recorded: Vec::new(),
                })
                .await?
        {
            return Ok(());
        }
        result?;
    }
}

fn push_frame(out: &mut Vec<f64>, f: &Frame) {
    let q = UnitQuaternion::from_rotation_matrix(&f.rotation);
    let t = &f.translation.vector;
    out.extend_from_slice(&[t.x, t.y, t.z, q.w, q.i, q.j, q.k]);
}

fn answer_to_proto(s: &Solved, outputs: LiveOutputs, started: Instant, dropped_total: u64) -> proto::StreamFrameAnswer {
    let a = &s.answer;
    let tip_poses = if outputs.tips {
        let mut v = Vec::with_capacity(35);
        for f in &a.tips {
            push_frame(&mut v, f);
        }
        v
    } else {
        Vec::new()
    };
    let joint_poses = if outputs.joint_frames {
        let mut v = Vec::with_capacity(24 * 7);
        for f in &a.pose.joints {
            push_frame(&mut v, f);
        }
        v
    } else {
        Vec::new()
    };
    proto::StreamFrameAnswer {
        seq: s.seq,
        device_time_s: s.device_time,
        coordinates_rad: if outputs.coordinates {
            a.q().to_vec()
        } else {
            Vec::new()
        },
        joint_angles_rad: if outputs.joint_angles {
            a.theta.0.to_vec()
        } else {
            Vec::new()
        },
        tip_poses,
        joint_poses,
        residual: a.residual,
        converged: a.converged,
        iterations: a.iterations,
        outside_anatomical: a.outside_anatomical,
        outside_safe: a.outside_safe,
        server_received_s: s.received.saturating_duration_since(started).as_secs_f64(),
        server_queued_s: s.started.saturating_duration_since(s.received).as_secs_f64(),
        server_compute_s: s.compute,
        dropped_frames: s.dropped,
        dropped_total,
        skeleton_fit: a.skeleton.as_ref().map(|k| {
            let q = UnitQuaternion::from_rotation_matrix(&k.tracker_hand.rotation);
            let t = &k.tracker_hand.translation.vector;
            proto::SkeletonFit {
                tracker_pose: Some(proto::Pose {
                    position: Some(proto::Vector3 { x: t.x, y: t.y, z: t.z }),
                    orientation: Some(proto::Quaternion {
                        w: q.w,
                        x: q.i,
                        y: q.j,
                        z: q.k,
                    }),
                }),
                scale: k.scale,
                point_residuals: k.residuals[..k.count].to_vec(),
                cold_start: k.cold_start,
            }
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::JointAngles;

    fn queue(limit: usize, tee_capacity: Option<usize>) -> Queue {
        Queue {
            state: Mutex::new(QueueState::default()),
            ready: Notify::new(),
            room: Notify::new(),
            limit,
            tee_capacity,
        }
    }

    fn push(q: &Queue, seq: u64) -> bool {
        q.push_frame(
            seq,
            seq as f64,
            Instant::now(),
            FrameData::JointAngles(JointAngles::ZERO),
        )
    }

    #[tokio::test]
    async fn with_a_tee_the_queue_drops_answers_not_frames_and_the_reader_waits_for_room() {
        let q = queue(1, Some(3));
        for seq in 0..3 {
            assert!(push(&q, seq));
            // Room until the capacity is reached.
            let roomy = tokio::time::timeout(std::time::Duration::from_millis(20), q.room())
                .await
                .is_ok();
            assert_eq!(roomy, seq < 2, "frame {seq}");
        }
        {
            let s = q.lock();
            assert_eq!((s.frames, s.answerable, s.dropped), (3, 1, 2));
            let answered: Vec<bool> = s
                .items
                .iter()
                .filter_map(|i| match i {
                    Item::Frame(f) => Some(f.answer),
                    Item::Reload(..) | Item::End(_) => None,
                })
                .collect();
            assert_eq!(
                answered,
                [false, false, true],
                "only the newest frame is still answered"
            );
        }
        // The worker takes a frame: the reader may read again.
        let waiting = q.room();
        {
            let mut s = q.lock();
            s.items.pop_front();
            s.frames -= 1;
        }
        q.room.notify_one();
        tokio::time::timeout(std::time::Duration::from_secs(5), waiting)
            .await
            .expect("room again");
    }

    #[test]
    fn without_a_tee_the_oldest_frame_is_dropped() {
        let q = queue(2, None);
        for seq in 0..5 {
            assert!(push(&q, seq));
        }
        let s = q.lock();
        assert_eq!((s.frames, s.answerable, s.dropped), (2, 2, 3));
    }
}

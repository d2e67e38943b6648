//! `KinematicsService`: FK, IK, their batch forms (answers streamed in chunks) and workspace.

use std::sync::Arc;
use std::time::Instant;

use tonic::{Request, Response, Status};

use super::auth::{KeyWatch, RequestContext, context, key_watch};
use super::convert::{
    finger, finger_to_proto, joint, joint_to_proto, modality, model_spec, pose_to_proto, quaternion, side, vector,
    vector_to_proto,
};
use super::error::{ApiError, ApiResult};
use super::streams::{Outbound, StreamClock, StreamSlot, answers};
use super::{AppState, record_patient, rpc};
use crate::domain::{ClinicId, ModelVersionName, PatientId};
use crate::kinematics::workspace::{WorkspaceError, WorkspaceOptions, WorkspacePoint, sample_workspace};
use crate::kinematics::{
    Finger, HandModel, IkOptions, IkSolution, IkStatus, IkTarget, JOINT_COUNT, JointAngles, JointId, Modality,
    ModalityModel,
};
use crate::proto;
use crate::proto::kinematics_service_server::KinematicsService;
use crate::service::model_cache::LoadedModel;
use crate::service::models::{ModelRef, inline_model};

/// IK targets farther than this from the hand origin are malformed, not merely unreachable.
pub const MAX_TARGET_DISTANCE_M: f64 = 1.0;
pub use super::kinematics_options::MAX_IK_ITERATIONS;
use super::kinematics_options::ik_options;

pub struct Kinematics {
    pub state: Arc<AppState>,
}

pub(super) use super::kinematics_stream::ResultStream;

/// The model a kinematics request names, and the version name to report ("" when inline).
/// The request field is always `model`. The version name is reported for `latest` only (the
/// caller named it otherwise).
async fn resolve_model(
    state: &AppState,
    clinic: ClinicId,
    r: Option<&proto::ModelRef>,
) -> ApiResult<(Arc<LoadedModel>, String)> {
    use proto::model_ref::Source;
    let source = r.and_then(|r| r.source.as_ref()).ok_or_else(|| {
        ApiError::field(
            "model",
            "FIELD_REQUIRED",
            "a version, latest or inline_spec is required",
        )
    })?;
    match source {
        Source::Version(text) => {
            let name = ModelVersionName::parse("model.version", text)?;
            record_patient(&name.patient);
            // The caller named the version: no need to send it back.
            let (loaded, _) = state.model_service.resolve(clinic, ModelRef::Version(name)).await?;
            Ok((loaded, String::new()))
        }
        Source::Latest(latest) => {
            let patient = PatientId::parse_name("model.latest.patient", &latest.patient)?;
            record_patient(&patient);
            let side = side("model.latest.side", latest.side)?;
            let (loaded, name) = state
                .model_service
                .resolve(clinic, ModelRef::Latest { patient, side })
                .await?;
            Ok((loaded, name.name()))
        }
        Source::InlineSpec(spec) => {
            let spec = model_spec("model.inline_spec", Some(spec))?;
            let loaded = inline_model(clinic, spec).map_err(|e| e.within("model.inline_spec."))?;
            Ok((loaded, String::new()))
        }
    }
}

/// A validated FK input: full joint angles plus what to echo back.
struct FkInput {
    q: Option<Vec<f64>>,
    theta: JointAngles,
    clamped: Vec<proto::Clamped>,
}

/// `field` names the list; it is formatted only on the error paths (this runs for every FK call).
fn joint_values(field: impl Fn() -> String, values: &[proto::JointValue]) -> ApiResult<Vec<(JointId, f64)>> {
    let mut seen = [false; JOINT_COUNT];
    values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let j = joint("", v.joint).map_err(|_| {
                ApiError::field(
                    format!("{}[{i}].joint", field()),
                    "JOINT_INVALID",
                    format!("{} is not a joint (1-24)", v.joint),
                )
            })?;
            if std::mem::replace(&mut seen[j.index()], true) {
                return Err(ApiError::field(
                    format!("{}[{i}]", field()),
                    "JOINT_DUPLICATE",
                    format!("{j} is given twice"),
                ));
            }
            if !v.value_rad.is_finite() {
                return Err(ApiError::field(
                    format!("{}[{i}].value_rad", field()),
                    "VALUE_NOT_FINITE",
                    format!("{j} = {} is not a finite angle", v.value_rad),
                ));
            }
            Ok((j, v.value_rad))
        })
        .collect()
}

/// Coordinates by joint; unlisted ones at the centre of their effective range.
fn coordinates(m: &ModalityModel, field: impl Fn() -> String, values: &[proto::JointValue]) -> ApiResult<Vec<f64>> {
    let mut q = m.centre();
    for (i, (j, v)) in joint_values(&field, values)?.into_iter().enumerate() {
        let k = m.resolved().coordinate_index(j).ok_or_else(|| {
            let names: Vec<&str> = m.coordinates().iter().map(|c| c.name()).collect();
            ApiError::field(
                format!("{}[{i}].joint", field()),
                "NOT_A_COORDINATE",
                format!(
                    "{j} is not an independent coordinate of {} (they are: {})",
                    m.modality(),
                    names.join(", ")
                ),
            )
        })?;
        q[k] = v;
    }
    Ok(q)
}

fn fk_input(
    model: &HandModel,
    m: &ModalityModel,
    field: &str,
    input: Option<&proto::PoseInput>,
    clamp: bool,
) -> ApiResult<FkInput> {
    use proto::pose_input::Angles;
    let angles = input
        .and_then(|i| i.angles.as_ref())
        .ok_or_else(|| ApiError::field(field, "FIELD_REQUIRED", "q or joints is required"))?;
    match angles {
        Angles::Q(c) => {
            // Joint angles given in full are checked joint by joint; coordinates imply the
            // modality's frozen joints, which may lie outside the safe range whatever q is.
            within_safe_rom(m)?;
            // Field paths are formatted only on the error paths: this runs for every FK call.
            let field_of = || format!("{field}.q.values");
            let mut q = coordinates(m, field_of, &c.values)?;
            let mut clamped = Vec::new();
            if let Err(violation) = crate::kinematics::rom::check_coordinates(m.bounds(), &q) {
                if !clamp {
                    return Err(ApiError::OutOfRom {
                        field: field_of(),
                        violation,
                    });
                }
                let before = q.clone();
                m.clamp(&mut q);
                for ((c, a), b) in m.coordinates().iter().zip(&before).zip(&q) {
                    if a != b {
                        clamped.push(proto::Clamped {
                            joint: joint_to_proto(*c),
                            requested_rad: *a,
                            used_rad: *b,
                        });
                    }
                }
            }
            let theta = m.resolved().joint_angles(&q);
            Ok(FkInput {
                q: Some(q),
                theta,
                clamped,
            })
        }
        Angles::Joints(a) => {
            let field_of = || format!("{field}.joints.values");
            let mut theta = JointAngles::ZERO;
            for (j, v) in joint_values(field_of, &a.values)? {
                theta.set(j, v);
            }
            let mut clamped = Vec::new();
            if let Err(violation) = model.check_joint_angles(&theta) {
                if !clamp {
                    return Err(ApiError::OutOfRom {
                        field: field_of(),
                        violation,
                    });
                }
                let before = theta;
                model.clamp_joint_angles(&mut theta);
                for j in JointId::ALL {
                    if before.get(j) != theta.get(j) {
                        clamped.push(proto::Clamped {
                            joint: joint_to_proto(j),
                            requested_rad: before.get(j),
                            used_rad: theta.get(j),
                        });
                    }
                }
            }
            Ok(FkInput {
                q: None,
                theta,
                clamped,
            })
        }
    }
}

fn values(joints: impl IntoIterator<Item = (JointId, f64)>) -> Vec<proto::JointValue> {
    joints
        .into_iter()
        .map(|(j, v)| proto::JointValue {
            joint: joint_to_proto(j),
            value_rad: v,
        })
        .collect()
}

fn fk_answer(
    model: &HandModel,
    m: &ModalityModel,
    version: &str,
    input: FkInput,
    frames: bool,
    angles: bool,
) -> proto::ForwardKinematicsResponse {
    let tip = |f: &Finger, frame: &crate::kinematics::Frame| proto::Fingertip {
        finger: finger_to_proto(*f),
        pose: Some(pose_to_proto(frame)),
    };
    let (joint_frames, tips) = if frames {
        let pose = model.forward(&input.theta);
        (
            JointId::ALL
                .iter()
                .map(|j| proto::JointFrame {
                    joint: joint_to_proto(*j),
                    pose: Some(pose_to_proto(pose.joint(*j))),
                })
                .collect(),
            Finger::ALL.iter().map(|f| tip(f, pose.tip(*f))).collect(),
        )
    } else {
        // Tips only: a fifth of the work of all 24 frames.
        let tips = Finger::ALL
            .iter()
            .map(|f| tip(f, &model.tip_frame(*f, &input.theta)))
            .collect();
        (Vec::new(), tips)
    };
    proto::ForwardKinematicsResponse {
        model_version: version.to_owned(),
        // What was used is sent back only on request: the answer of a plain call is the tips.
        q: match input.q {
            Some(q) if angles => values(m.coordinates().iter().copied().zip(q)),
            _ => Vec::new(),
        },
        joint_angles: if angles {
            values(JointId::ALL.iter().map(|j| (*j, input.theta.get(*j))))
        } else {
            Vec::new()
        },
        joint_frames,
        tips,
        clamped: input.clamped,
    }
}

/// A validated IK problem.
struct IkInput {
    targets: Vec<IkTarget>,
    seed: Option<Vec<f64>>,
}

fn ik_input(m: &ModalityModel, field: &str, p: Option<&proto::IkProblem>) -> ApiResult<IkInput> {
    let p = p.ok_or_else(|| ApiError::field(field, "FIELD_REQUIRED", "is required"))?;
    if p.targets.is_empty() {
        return Err(ApiError::field(
            format!("{field}.targets"),
            "FIELD_REQUIRED",
            "at least one target is required",
        ));
    }
    let mut seen = [false; 5];
    let mut targets = Vec::with_capacity(p.targets.len());
    for (i, t) in p.targets.iter().enumerate() {
        let f = format!("{field}.targets[{i}]");
        let finger = finger(&format!("{f}.finger"), t.finger)?;
        if std::mem::replace(&mut seen[finger.index()], true) {
            return Err(ApiError::field(
                &f,
                "FINGER_DUPLICATE",
                format!("{finger} is targeted twice"),
            ));
        }
        let position = vector(&format!("{f}.position"), t.position.as_ref())?;
        if position.norm() > MAX_TARGET_DISTANCE_M {
            return Err(ApiError::field(
                format!("{f}.position"),
                "TARGET_TOO_FAR",
                format!(
                    "{:.3} m from the hand origin; targets must lie within {MAX_TARGET_DISTANCE_M} m",
                    position.norm()
                ),
            ));
        }
        let orientation = t
            .orientation
            .as_ref()
            .map(|q| quaternion(&format!("{f}.orientation"), q))
            .transpose()?;
        targets.push(IkTarget {
            finger,
            position,
            orientation,
        });
    }
    let seed = if p.seed.is_empty() {
        None
    } else {
        // A seed is a hint: values outside the range are pulled inside.
        let mut q = coordinates(m, || format!("{field}.seed"), &p.seed)?;
        m.clamp(&mut q);
        Some(q)
    };
    Ok(IkInput { targets, seed })
}

fn ik_answer(
    model: &HandModel,
    m: &ModalityModel,
    version: &str,
    targets: &[IkTarget],
    s: &IkSolution,
) -> proto::InverseKinematicsResponse {
    let coords = m.coordinates();
    let bits = |mask: u32| {
        coords
            .iter()
            .enumerate()
            .filter(|(k, _)| mask & (1 << k) != 0)
            .map(|(_, j)| joint_to_proto(*j))
            .collect()
    };
    let pose = model.forward(&s.theta);
    proto::InverseKinematicsResponse {
        model_version: version.to_owned(),
        status: match s.status {
            IkStatus::Converged => proto::IkStatus::Converged as i32,
            IkStatus::BestEffort => proto::IkStatus::BestEffort as i32,
        },
        q: values(coords.iter().copied().zip(s.q().iter().copied())),
        joint_angles: values(JointId::ALL.iter().map(|j| (*j, s.theta.get(*j)))),
        position_residual_m: s.position_residual,
        orientation_residual_rad: s.orientation_residual,
        iterations: s.iterations,
        at_lower_bound: bits(s.at_lower),
        at_upper_bound: bits(s.at_upper),
        tips: targets
            .iter()
            .map(|t| proto::Fingertip {
                finger: finger_to_proto(t.finger),
                pose: Some(pose_to_proto(pose.tip(t.finger))),
            })
            .collect(),
    }
}

/// Refuses a modality that holds a joint frozen outside the patient's safe limits: every pose of
/// it is outside the effective ROM, so there is nothing to compute or command in it.
fn within_safe_rom(m: &ModalityModel) -> ApiResult<()> {
    match m.frozen_outside_safe() {
        None => Ok(()),
        Some(violation) => Err(ApiError::FrozenOutsideSafe {
            modality: m.modality(),
            violation: *violation,
        }),
    }
}

fn solve(model: &HandModel, modality: Modality, input: &IkInput, options: &IkOptions) -> ApiResult<IkSolution> {
    // The inputs are validated above, so the core can only refuse what we let through by mistake.
    model
        .inverse(modality, &input.targets, input.seed.as_deref(), options)
        .map_err(|e| ApiError::field("problem", "IK_INVALID", e.to_string()))
}

fn check_batch(state: &AppState, field: &str, n: usize) -> ApiResult<()> {
    if n == 0 {
        return Err(ApiError::field(field, "FIELD_REQUIRED", "the batch is empty"));
    }
    if n > state.limits.max_batch {
        return Err(ApiError::Limit {
            field: field.to_owned(),
            reason: format!("{n} items; a batch holds at most {}", state.limits.max_batch),
        });
    }
    Ok(())
}

/// What a streaming answer holds while it runs: its method (for the log), the clinic's stream slot
/// and the deadline.
struct StreamTicket {
    method: &'static str,
    slot: StreamSlot,
    clock: StreamClock,
}

impl StreamTicket {
    fn new(state: &AppState, ctx: &RequestContext, key: KeyWatch, method: &'static str) -> ApiResult<StreamTicket> {
        Ok(StreamTicket {
            method,
            slot: state.streams.acquire(ctx.caller.clinic)?,
            clock: StreamClock {
                deadline: ctx.deadline,
                idle: state.limits.stream_idle_timeout,
                key: Some(key),
            },
        })
    }
}

/// Streams `results` in chunks of `chunk`, each computed on the blocking pool so the async
/// workers stay free; the channel bounds how far computation runs ahead of the client. Past the
/// deadline the stream ends with DEADLINE_EXCEEDED and no more is computed; a client that stops
/// reading holds the worker (and its slot) no later than the deadline either.
fn stream_chunks<T, R, F>(
    ticket: StreamTicket,
    n: usize,
    chunk: usize,
    compute: F,
    wrap: fn(u32, Vec<R>) -> T,
) -> ResultStream<T>
where
    T: Send + 'static,
    R: Send + 'static,
    F: FnMut(usize) -> R + Send + 'static,
{
    let StreamTicket { method, slot, clock } = ticket;
    let (out, answers) = answers(slot, clock, 4);
    tokio::spawn(async move {
        let result = send_chunks(&out, n, chunk, compute, wrap).await;
        out.finish(method, result);
    });
    Box::pin(answers)
}

/// The loop of [`stream_chunks`]: `Ok` when every chunk is sent or the client went away.
async fn send_chunks<T, R, F>(
    out: &Outbound<T>,
    n: usize,
    chunk: usize,
    mut compute: F,
    wrap: fn(u32, Vec<R>) -> T,
) -> ApiResult<()>
where
    R: Send + 'static,
    F: FnMut(usize) -> R + Send + 'static,
{
    let deadline = out.deadline();
    let mut offset = 0;
    while offset < n {
        out.check_deadline()?;
        let end = (offset + chunk).min(n);
        // The deadline is checked before every item, not only between chunks: a chunk of slow
        // solves would otherwise answer its whole compute time late, after the caller's own
        // timer had fired.
        let (back, results) = tokio::task::spawn_blocking(move || {
            let mut results = Vec::with_capacity(end - offset);
            for i in offset..end {
                if deadline.is_some_and(|at| Instant::now() >= at) {
                    return (compute, Err(ApiError::DeadlineExceeded));
                }
                results.push(compute(i));
            }
            (compute, Ok(results))
        })
        .await
        .map_err(|e| ApiError::internal("batch task", e))?;
        compute = back;
        let results = results?;
        if !out.send(wrap(offset as u32, results)).await? {
            return Ok(()); // the client went away
        }
        offset = end;
    }
    Ok(())
}

#[tonic::async_trait]
impl KinematicsService for Kinematics {
    async fn forward_kinematics(
        &self,
        req: Request<proto::ForwardKinematicsRequest>,
    ) -> Result<Response<proto::ForwardKinematicsResponse>, Status> {
        rpc("ForwardKinematics", async {
            let ctx = context(&req)?;
            let r = req.into_inner();
            let modality = modality("modality", r.modality)?;
            let (loaded, version) = resolve_model(&self.state, ctx.caller.clinic, r.model.as_ref()).await?;
            let LoadedModel { model, .. } = &*loaded;
            let m = model.modality(modality);
            let input = fk_input(model, m, "input", r.input.as_ref(), r.clamp)?;
            Ok(fk_answer(
                model,
                m,
                &version,
                input,
                r.include_joint_frames,
                r.include_joint_angles,
            ))
        })
        .await
    }

    async fn inverse_kinematics(
        &self,
        req: Request<proto::InverseKinematicsRequest>,
    ) -> Result<Response<proto::InverseKinematicsResponse>, Status> {
        rpc("InverseKinematics", async {
            let ctx = context(&req)?;
            let r = req.into_inner();
            let modality = modality("modality", r.modality)?;
            let (loaded, version) = resolve_model(&self.state, ctx.caller.clinic, r.model.as_ref()).await?;
            let model = &loaded.model;
            let m = model.modality(modality);
            within_safe_rom(m)?;
            let input = ik_input(m, "problem", r.problem.as_ref())?;
            let options = ik_options(r.options.as_ref())?;
            let s = solve(model, modality, &input, &options)?;
            Ok(ik_answer(model, m, &version, &input.targets, &s))
        })
        .await
    }

    type BatchForwardKinematicsStream = ResultStream<proto::BatchForwardKinematicsResponse>;

    async fn batch_forward_kinematics(
        &self,
        req: Request<proto::BatchForwardKinematicsRequest>,
    ) -> Result<Response<Self::BatchForwardKinematicsStream>, Status> {
        rpc("BatchForwardKinematics", async {
            let ctx = context(&req)?;
            let key = key_watch(&req)?;
            let r = req.into_inner();
            check_batch(&self.state, "inputs", r.inputs.len())?;
            let modality = modality("modality", r.modality)?;
            let (loaded, version) = resolve_model(&self.state, ctx.caller.clinic, r.model.as_ref()).await?;
            let model = &loaded.model;
            let m = model.modality(modality);
            // Validate everything before answering anything.
            let mut inputs: Vec<Option<FkInput>> = r
                .inputs
                .iter()
                .enumerate()
                .map(|(i, p)| fk_input(model, m, &format!("inputs[{i}]"), Some(p), r.clamp).map(Some))
                .collect::<ApiResult<_>>()?;
            let (frames, angles) = (r.include_joint_frames, r.include_joint_angles);
            let n = inputs.len();
            let stream = stream_chunks(
                StreamTicket::new(&self.state, &ctx, key, "BatchForwardKinematics")?,
                n,
                self.state.limits.stream_chunk,
                move |i| {
                    let model = &loaded.model;
                    let input = inputs[i].take().unwrap_or(FkInput {
                        q: None,
                        theta: JointAngles::ZERO,
                        clamped: Vec::new(),
                    });
                    fk_answer(model, model.modality(modality), &version, input, frames, angles)
                },
                |offset, results| proto::BatchForwardKinematicsResponse { offset, results },
            );
            Ok(stream)
        })
        .await
    }

    type BatchInverseKinematicsStream = ResultStream<proto::BatchInverseKinematicsResponse>;

    async fn batch_inverse_kinematics(
        &self,
        req: Request<proto::BatchInverseKinematicsRequest>,
    ) -> Result<Response<Self::BatchInverseKinematicsStream>, Status> {
        rpc("BatchInverseKinematics", async {
            let ctx = context(&req)?;
            let key = key_watch(&req)?;
            let r = req.into_inner();
            check_batch(&self.state, "problems", r.problems.len())?;
            let modality = modality("modality", r.modality)?;
            let (loaded, version) = resolve_model(&self.state, ctx.caller.clinic, r.model.as_ref()).await?;
            let model = &loaded.model;
            let m = model.modality(modality);
            within_safe_rom(m)?;
            let problems: Vec<IkInput> = r
                .problems
                .iter()
                .enumerate()
                .map(|(i, p)| ik_input(m, &format!("problems[{i}]"), Some(p)))
                .collect::<ApiResult<_>>()?;
            let options = ik_options(r.options.as_ref())?;
            let n = problems.len();
            let stream = stream_chunks(
                StreamTicket::new(&self.state, &ctx, key, "BatchInverseKinematics")?,
                n,
                self.state.limits.stream_chunk,
                move |i| {
                    let model = &loaded.model;
                    let m = model.modality(modality);
                    let p = &problems[i];
                    match model.inverse(modality, &p.targets, p.seed.as_deref(), &options) {
                        Ok(s) => ik_answer(model, m, &version, &p.targets, &s),
                        // Unreachable after validation; answer an empty result rather than panic.
                        Err(_) => proto::InverseKinematicsResponse::default(),
                    }
                },
                |offset, results| proto::BatchInverseKinematicsResponse { offset, results },
            );
            Ok(stream)
        })
        .await
    }

    type StreamKinematicsStream = super::kinematics_stream::ResultStream<proto::StreamKinematicsResponse>;

    async fn stream_kinematics(
        &self,
        req: Request<tonic::Streaming<proto::StreamKinematicsRequest>>,
    ) -> Result<Response<Self::StreamKinematicsStream>, Status> {
        rpc(
            "StreamKinematics",
            super::kinematics_stream::open(self.state.clone(), req),
        )
        .await
    }

    type WorkspaceStream = ResultStream<proto::WorkspaceResponse>;

    async fn workspace(
        &self,
        req: Request<proto::WorkspaceRequest>,
    ) -> Result<Response<Self::WorkspaceStream>, Status> {
        rpc("Workspace", async {
            let ctx = context(&req)?;
            let key = key_watch(&req)?;
            let r = req.into_inner();
            let modality = modality("modality", r.modality)?;
            let finger = finger("finger", r.finger)?;
            let point = match r.joint {
                0 => WorkspacePoint::Tip,
                j => WorkspacePoint::Joint(joint("joint", j)?),
            };
            let (loaded, _) = resolve_model(&self.state, ctx.caller.clinic, r.model.as_ref()).await?;
            within_safe_rom(loaded.model.modality(modality))?;
            // Taken before sampling: the sampling is the expensive part.
            let ticket = StreamTicket::new(&self.state, &ctx, key, "Workspace")?;
            let options = WorkspaceOptions {
                step: if r.step_rad == 0.0 {
                    1f64.to_radians()
                } else {
                    r.step_rad
                },
                voxel_edge: if r.voxel_edge_m == 0.0 { 1e-3 } else { r.voxel_edge_m },
                max_samples: self.state.limits.max_workspace_samples,
            };
            let max_samples = options.max_samples;
            let ws =
                tokio::task::spawn_blocking(move || sample_workspace(&loaded.model, modality, finger, point, &options))
                    .await
                    .map_err(|e| ApiError::internal("workspace task", e))?
                    .map_err(|e| match e {
                        WorkspaceError::BadStep { .. } => ApiError::field("step_rad", "STEP_INVALID", e.to_string()),
                        WorkspaceError::BadVoxelEdge { .. } | WorkspaceError::VoxelGridTooFine { .. } => {
                            ApiError::field("voxel_edge_m", "VOXEL_EDGE_INVALID", e.to_string())
                        }
                        WorkspaceError::JointNotInFinger { .. } => {
                            ApiError::field("joint", "JOINT_NOT_IN_FINGER", e.to_string())
                        }
                        WorkspaceError::TooManySamples { .. } => ApiError::Limit {
                            field: "step_rad".to_owned(),
                            reason: format!("{e} (limit {max_samples})"),
                        },
                        WorkspaceError::FrozenOutsideSafe(violation) => {
                            ApiError::FrozenOutsideSafe { modality, violation }
                        }
                    })?;
            let summary = proto::WorkspaceSummary {
                sample_count: ws.sample_count() as u64,
                min: Some(vector_to_proto(&ws.bounding_box.min)),
                max: Some(vector_to_proto(&ws.bounding_box.max)),
                volume_m3: ws.volume,
                occupied_voxels: ws.occupied_voxels as u64,
                voxel_edge_m: ws.voxel_edge,
            };
            let points = Arc::new(ws.points);
            let chunk = self.state.limits.stream_chunk * 10;
            let n = points.len().div_ceil(chunk).max(1);
            let mut summary = Some(summary);
            let stream = stream_chunks(
                ticket,
                n,
                1,
                move |c| {
                    let end = ((c + 1) * chunk).min(points.len());
                    (
                        summary.take(),
                        points[c * chunk..end].iter().map(vector_to_proto).collect::<Vec<_>>(),
                    )
                },
                |_, mut parts| {
                    let (summary, points) = parts.pop().unwrap_or((None, Vec::new()));
                    proto::WorkspaceResponse { summary, points }
                },
            );
            Ok(stream)
        })
        .await
    }
}

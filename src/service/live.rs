//! Live kinematics, transport-free: one stream's solver (the `StreamKinematics` use case). A
//! stream resolves its model once ([`LiveModel::resolve`]), builds one [`LiveSolver`] with it and
//! then turns every frame into one answer ([`LiveSolver::solve`]), allocation-free: the solver
//! owns its workspace (the IMU layout, the anatomical-envelope model for fingertip IK, the
//! landmark fitter and their scratch) and the previous frame's solution, from which fingertip IK
//! and skeleton fits start. Only an explicit reload ([`LiveSolver::reload`]) changes the model.
//!
//! Measurements are never clipped, as in sessions (DESIGN.md section 6): joint angles and IMU
//! angles are answered as measured; fingertip IK and skeleton fits solve inside the anatomical
//! envelope only (the patient's safe limits and the modality's coordinate bounds do not clip a
//! measurement; the couplings stay); every answer flags the joints outside the anatomical and the
//! safe limits ([`limit_flags`]).

use std::f64::consts::PI;
use std::sync::Arc;
use std::time::Duration;

use nalgebra::{UnitQuaternion, Vector3};

use super::error::{ServiceError, ServiceResult};
use super::ingest::{Chunk, IngestSession};
use super::model_cache::LoadedModel;
use super::models::{ModelRef, ModelService};
use crate::domain::{Caller, ClinicId, ModelVersionName, QuaternionError, SessionName, UnitQuat};
use crate::kinematics::fk::HandPose;
use crate::kinematics::landmarks::{FitStart, LandmarkError, LandmarkFitter, LandmarkLayout, MAX_LANDMARKS};
use crate::kinematics::{
    Finger, Frame, HandModel, IkOptions, IkStatus, IkTarget, JOINT_COUNT, JointAngles, JointId, MAX_COORDINATES,
    Modality,
};
use crate::sessions::chunk::{self, ChunkData};
use crate::sessions::imu::{ImuLayout, MAX_SENSORS, Segment};
use crate::sessions::samples::{SampleKind, derivation_order, limit_flags};
use crate::store::{SessionRepository, StoreError};

/// Unprocessed frames a stream holds unless its start asks otherwise.
pub const DEFAULT_MAX_QUEUED_FRAMES: usize = 64;
/// Most unprocessed frames a stream may ask to hold.
pub const MAX_QUEUED_FRAMES: usize = 4096;
/// Fingertip targets farther than this from the hand origin are malformed (as in sessions).
pub const MAX_TARGET_DISTANCE_M: f64 = 1.0;

/// Where a stream's model comes from.
#[derive(Debug, Clone)]
pub enum LiveModel {
    /// A stored version or the latest of a side (resolved again on a reload).
    Stored(ModelRef),
    /// A model built from the start's inline spec (a reload keeps it).
    Inline(Arc<LoadedModel>),
}

impl LiveModel {
    /// The model now, and the version it is (`None` for an inline model).
    pub async fn resolve(
        &self,
        models: &ModelService,
        clinic: ClinicId,
    ) -> ServiceResult<(Arc<LoadedModel>, Option<ModelVersionName>)> {
        match self {
            LiveModel::Stored(r) => {
                let (loaded, name) = models.resolve(clinic, *r).await?;
                Ok((loaded, Some(name)))
            }
            LiveModel::Inline(loaded) => Ok((loaded.clone(), None)),
        }
    }
}

/// What every frame of a stream carries.
#[derive(Debug, Clone, PartialEq)]
pub enum LiveInput {
    /// All 24 joint angles (radians, `JointId` order).
    JointAngles,
    /// The positions of these fingers' tips (metres, hand frame), solved by whole-hand IK.
    Fingertips(Vec<Finger>),
    /// The orientations of these sensors (segment and mounting, sensor -> segment).
    Imu(Vec<(Segment, UnitQuaternion<f64>)>),
    /// A tracked hand skeleton of this layout.
    Skeleton(LandmarkLayout),
}

/// What every answer holds besides the scalars.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LiveOutputs {
    pub coordinates: bool,
    pub joint_angles: bool,
    pub tips: bool,
    pub joint_frames: bool,
}

/// What a stream solves, fixed at its start.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveSpec {
    pub modality: Modality,
    pub input: LiveInput,
    pub outputs: LiveOutputs,
    /// Fingertip IK settings.
    pub ik: IkOptions,
}

/// IK settings of fingertip frames unless the start sets them: as fingertip session samples
/// (a tenth of a millimetre is what fingertip tracking is good to).
pub fn default_fingertip_ik_options() -> IkOptions {
    IkOptions {
        position_tolerance: 1e-5,
        max_iterations: 100,
        ..IkOptions::default()
    }
}

/// One frame's input, checked. Fixed-size: queueing it allocates nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameData {
    JointAngles(JointAngles),
    /// The tips of the spec's fingers, in its order (first `len` slots).
    Fingertips([Vector3<f64>; 5]),
    /// Sensor -> world, in the spec's sensor order (first `len` slots).
    Imu([UnitQuaternion<f64>; MAX_SENSORS]),
    /// The points in the layout's order; `weights` when the frame gave them.
    Skeleton {
        points: [Vector3<f64>; MAX_LANDMARKS],
        weights: Option<[f64; MAX_LANDMARKS]>,
    },
}

/// A frame's values as they came (the api's view of the wire message), to be checked against the
/// spec by [`LiveSpec::frame`]. Field names are the wire's, under `frame.`.
#[derive(Debug, Clone, Copy)]
pub enum RawFrame<'a> {
    JointAngles(&'a [f64]),
    Fingertips(&'a [f64]),
    Imu(&'a [f64]),
    Skeleton { points: &'a [f64], weights: &'a [f64] },
}

impl RawFrame<'_> {
    fn name(&self) -> &'static str {
        match self {
            RawFrame::JointAngles(_) => "joint_angles",
            RawFrame::Fingertips(_) => "fingertips",
            RawFrame::Imu(_) => "imu",
            RawFrame::Skeleton { .. } => "skeleton",
        }
    }
}

fn width_error(field: &str, expected: usize, got: usize, what: &str) -> ServiceError {
    ServiceError::field(
        field,
        "SAMPLE_WIDTH_MISMATCH",
        format!("{got} values; the stream's frames hold {expected} ({what})"),
    )
}

fn finite(field: &str, values: &[f64]) -> ServiceResult<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(ServiceError::field(
            format!("{field}[{i}]"),
            "VALUE_NOT_FINITE",
            format!("{} is not finite", values[i]),
        )),
    }
}

impl LiveSpec {
    /// The input kind's name on the wire (`frame.<name>`).
    pub fn input_name(&self) -> &'static str {
        match self.input {
            LiveInput::JointAngles => "joint_angles",
            LiveInput::Fingertips(_) => "fingertips",
            LiveInput::Imu(_) => "imu",
            LiveInput::Skeleton(_) => "skeleton",
        }
    }

    /// Checks one frame's values against the spec: kind, count, finite, in domain. Allocates
    /// nothing on success (field names are formatted on the error paths only).
    pub fn frame(&self, raw: RawFrame<'_>) -> ServiceResult<FrameData> {
        match (&self.input, raw) {
            (LiveInput::JointAngles, RawFrame::JointAngles(v)) => {
                let field = "frame.joint_angles.values_rad";
                if v.len() != JOINT_COUNT {
                    return Err(width_error(field, JOINT_COUNT, v.len(), "the 24 joint angles"));
                }
                finite(field, v)?;
                if let Some(i) = v.iter().position(|a| a.abs() > PI) {
                    return Err(ServiceError::field(
                        format!("{field}[{i}]"),
                        "ANGLE_OUT_OF_DOMAIN",
                        format!("{} = {} rad is outside [-pi, pi]", JointId::ALL[i], v[i]),
                    ));
                }
                let mut theta = JointAngles::ZERO;
                theta.0.copy_from_slice(v);
                Ok(FrameData::JointAngles(theta))
            }
            (LiveInput::Fingertips(fingers), RawFrame::Fingertips(v)) => {
                let field = "frame.fingertips.positions_m";
                if v.len() != 3 * fingers.len() {
                    return Err(width_error(field, 3 * fingers.len(), v.len(), "x, y, z per fingertip"));
                }
                finite(field, v)?;
                let mut tips = [Vector3::zeros(); 5];
                for (k, (tip, f)) in tips.iter_mut().zip(fingers).enumerate() {
                    *tip = Vector3::new(v[3 * k], v[3 * k + 1], v[3 * k + 2]);
                    let d = tip.norm();
                    if d > MAX_TARGET_DISTANCE_M {
                        return Err(ServiceError::field(
                            format!("{field}[{}]", 3 * k),
                            "TARGET_TOO_FAR",
                            format!("the {f} fingertip is {d:.3} m from the hand origin, more than 1 m"),
                        ));
                    }
                }
                Ok(FrameData::Fingertips(tips))
            }
            (LiveInput::Imu(sensors), RawFrame::Imu(v)) => {
                let field = "frame.imu.orientations";
                if v.len() != 4 * sensors.len() {
                    return Err(width_error(field, 4 * sensors.len(), v.len(), "w, x, y, z per sensor"));
                }
                finite(field, v)?;
                let mut q = [UnitQuaternion::identity(); MAX_SENSORS];
                for (k, (slot, c)) in q.iter_mut().zip(v.chunks_exact(4)).enumerate() {
                    *slot = match UnitQuat::new(c[0], c[1], c[2], c[3]) {
                        Ok(u) => u.get(),
                        Err(QuaternionError::NotUnit { norm }) => {
                            return Err(ServiceError::field(
                                format!("{field}[{}]", 4 * k),
                                "QUATERNION_NOT_UNIT",
                                format!("sensor {k}: norm {norm} is not within 1e-3 of 1"),
                            ));
                        }
                        Err(QuaternionError::NotFinite { component, value }) => {
                            return Err(ServiceError::field(
                                format!("{field}[{}]", 4 * k + component.index()),
                                "VALUE_NOT_FINITE",
                                format!("{value} is not finite"),
                            ));
                        }
                    };
                }
                Ok(FrameData::Imu(q))
            }
            (LiveInput::Skeleton(layout), RawFrame::Skeleton { points, weights }) => {
                let field = "frame.skeleton.points";
                let n = layout.count();
                if points.len() != 3 * n {
                    return Err(width_error(field, 3 * n, points.len(), layout.name()));
                }
                finite(field, points)?;
                let mut p = [Vector3::zeros(); MAX_LANDMARKS];
                for (slot, c) in p.iter_mut().zip(points.chunks_exact(3)) {
                    *slot = Vector3::new(c[0], c[1], c[2]);
                }
                let w = if weights.is_empty() {
                    None
                } else {
                    let wfield = "frame.skeleton.weights";
                    if weights.len() != n {
                        return Err(width_error(wfield, n, weights.len(), "one weight per point"));
                    }
                    let mut w = [0.0; MAX_LANDMARKS];
                    w[..n].copy_from_slice(weights);
                    Some(w)
                };
                Ok(FrameData::Skeleton { points: p, weights: w })
            }
            (_, raw) => Err(ServiceError::field(
                format!("frame.{}", raw.name()),
                "FRAME_KIND_MISMATCH",
                format!(
                    "a {} frame in a stream of {} frames (start.input)",
                    raw.name(),
                    self.input_name()
                ),
            )),
        }
    }
}

/// How a fitted skeleton sits in the tracker's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SkeletonAnswer {
    /// `tracker_T_hand` (translation in tracker units).
    pub tracker_hand: Frame,
    pub scale: f64,
    /// Per point (first `count` slots).
    pub residuals: [f64; MAX_LANDMARKS],
    pub count: usize,
    pub cold_start: bool,
}

/// The answer to one frame. Fixed-size; the solver fills what the spec's outputs ask for (the
/// rest keeps its last values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveAnswer {
    /// The modality's coordinates (first `len` slots).
    pub q: [f64; MAX_COORDINATES],
    pub len: usize,
    pub theta: JointAngles,
    /// With `outputs.tips` (`Finger` order).
    pub tips: [Frame; 5],
    /// With `outputs.joint_frames` (`JointId` order; the tips too).
    pub pose: HandPose,
    /// IK: the largest tip error (m); skeletons: the RMS residual (tracker units); else 0.
    pub residual: f64,
    pub converged: bool,
    pub iterations: u32,
    pub outside_anatomical: u32,
    pub outside_safe: u32,
    /// Skeleton inputs.
    pub skeleton: Option<SkeletonAnswer>,
}

impl Default for LiveAnswer {
    fn default() -> Self {
        LiveAnswer {
            q: [0.0; MAX_COORDINATES],
            len: 0,
            theta: JointAngles::ZERO,
            tips: [Frame::identity(); 5],
            pose: HandPose::default(),
            residual: 0.0,
            converged: true,
            iterations: 0,
            outside_anatomical: 0,
            outside_safe: 0,
            skeleton: None,
        }
    }
}

impl LiveAnswer {
    pub fn q(&self) -> &[f64] {
        &self.q[..self.len]
    }
}

/// The per-kind state of a solver, built once per model.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant, reason = "one per stream, built once")]
enum Prepared {
    JointAngles,
    Fingertips {
        /// The model with the anatomical envelope only (no safe limits, no coordinate bounds).
        anatomical: Box<HandModel>,
        targets: [IkTarget; 5],
        count: usize,
        /// The previous frame's solution (the next IK's seed).
        seed: Option<[f64; MAX_COORDINATES]>,
    },
    Imu {
        layout: Box<ImuLayout>,
        count: usize,
        derived: Vec<(JointId, JointId, f64, f64)>,
    },
    Skeleton {
        fitter: Box<LandmarkFitter>,
        /// The previous frame's fit (the next fit's start).
        start: Option<FitStart>,
        /// The fitter holds non-unit weights from an earlier frame.
        weighted: bool,
    },
}

/// One stream's solver: the model (resolved once), the spec, the workspace and the previous
/// solution. `Send`, no lifetimes: it lives in the stream's worker.
#[derive(Debug, Clone)]
pub struct LiveSolver {
    loaded: Arc<LoadedModel>,
    version: Option<ModelVersionName>,
    spec: LiveSpec,
    prepared: Prepared,
    /// Joints measured or derived from measured ones (bit `JointId::index()`): what is flagged.
    measured: u32,
}

fn mask(joints: impl IntoIterator<Item = JointId>) -> u32 {
    joints.into_iter().fold(0, |m, j| m | (1 << j.index()))
}

/// `model` with the anatomical envelope only: the safe limits and the modality's coordinate
/// bounds removed, the couplings kept (as fingertip session samples are solved).
fn anatomical_variant(model: &HandModel, modality: Modality) -> ServiceResult<HandModel> {
    let mut set = model.modality(modality).couplings().clone();
    let mut builder = model.to_builder();
    for j in JointId::ALL {
        builder = builder.safe_limits(j, None);
        set = set.with_coordinate_bounds(j, None);
    }
    builder
        .couplings(modality, set)
        .build()
        .map_err(|e| ServiceError::internal("anatomical variant of the model", e.to_string()))
}

impl LiveSolver {
    /// A solver of `spec` with the model `loaded` (version `version`, `None` when inline).
    /// Errors name the start's fields (`start.imu_sensors`, ...).
    pub fn new(loaded: Arc<LoadedModel>, version: Option<ModelVersionName>, spec: LiveSpec) -> ServiceResult<Self> {
        let (prepared, measured) = Self::prepare(&loaded.model, &spec, None)?;
        Ok(LiveSolver {
            loaded,
            version,
            spec,
            prepared,
            measured,
        })
    }

    fn prepare(model: &HandModel, spec: &LiveSpec, previous: Option<&Prepared>) -> ServiceResult<(Prepared, u32)> {
        let m = model.modality(spec.modality);
        let coupled = |j: JointId| m.resolved().map(j).coordinate.is_some();
        Ok(match &spec.input {
            LiveInput::JointAngles => (Prepared::JointAngles, mask(JointId::ALL)),
            LiveInput::Fingertips(fingers) => {
                let anatomical = anatomical_variant(model, spec.modality)?;
                let mut targets = [IkTarget::position(Finger::Index, Vector3::zeros()); 5];
                for (t, f) in targets.iter_mut().zip(fingers) {
                    t.finger = *f;
                }
                let seed = match previous {
                    Some(Prepared::Fingertips { seed, .. }) => *seed,
                    _ => None,
                };
                let measured = mask(
                    fingers
                        .iter()
                        .flat_map(|f| f.joints().iter().copied())
                        .filter(|j| coupled(*j)),
                );
                (
                    Prepared::Fingertips {
                        anatomical: Box::new(anatomical),
                        targets,
                        count: fingers.len(),
                        seed,
                    },
                    measured,
                )
            }
            LiveInput::Imu(sensors) => {
                let layout = ImuLayout::new(model, sensors)
                    .map_err(|e| ServiceError::field("start.imu_sensors", "IMU_LAYOUT_INVALID", e.to_string()))?;
                let sensed = layout.measured_mask();
                let derived = derivation_order(m.couplings().couplings(), sensed);
                let measured = sensed | mask(derived.iter().map(|d| d.0));
                (
                    Prepared::Imu {
                        layout: Box::new(layout),
                        count: sensors.len(),
                        derived,
                    },
                    measured,
                )
            }
            LiveInput::Skeleton(layout) => {
                let anatomical = anatomical_variant(model, spec.modality)?;
                let fitter = LandmarkFitter::new(&anatomical, spec.modality, *layout)
                    .map_err(|e| ServiceError::field("start.modality", "FROZEN_OUTSIDE_SAFE_ROM", e.to_string()))?;
                let start = match previous {
                    Some(Prepared::Skeleton { start, .. }) => *start,
                    _ => None,
                };
                (
                    Prepared::Skeleton {
                        fitter: Box::new(fitter),
                        start,
                        weighted: false,
                    },
                    mask(JointId::ALL.into_iter().filter(|j| coupled(*j))),
                )
            }
        })
    }

    /// The model in use.
    pub fn model(&self) -> &Arc<LoadedModel> {
        &self.loaded
    }

    /// The version in use (`None` for an inline model).
    pub fn version(&self) -> Option<ModelVersionName> {
        self.version
    }

    pub fn spec(&self) -> &LiveSpec {
        &self.spec
    }

    /// The modality's independent coordinates, in answer order.
    pub fn coordinates(&self) -> &[JointId] {
        self.loaded.model.modality(self.spec.modality).coordinates()
    }

    /// Switches to another model (a reload): the workspace is rebuilt for it; the previous
    /// solution stays the next frame's start (clamped into the new bounds).
    pub fn reload(&mut self, loaded: Arc<LoadedModel>, version: Option<ModelVersionName>) -> ServiceResult<()> {
        let (prepared, measured) = Self::prepare(&loaded.model, &self.spec, Some(&self.prepared))?;
        self.loaded = loaded;
        self.version = version;
        self.prepared = prepared;
        self.measured = measured;
        Ok(())
    }

    /// Turns one frame into its answer, in place. Allocates nothing (errors aside). An error
    /// names the frame's field (e.g. an IMU frame whose derived angle leaves [-pi, pi]).
    pub fn solve(&mut self, frame: &FrameData, out: &mut LiveAnswer) -> ServiceResult<()> {
        let model = &self.loaded.model;
        let modality = self.spec.modality;
        let m = model.modality(modality);
        let coords = m.coordinates();
        out.skeleton = None;
        out.residual = 0.0;
        out.converged = true;
        out.iterations = 0;
        match (&mut self.prepared, frame) {
            (Prepared::JointAngles, FrameData::JointAngles(theta)) => {
                out.theta = *theta;
                out.len = coords.len();
                for (slot, j) in out.q.iter_mut().zip(coords) {
                    *slot = theta.get(*j);
                }
            }
            (
                Prepared::Fingertips {
                    anatomical,
                    targets,
                    count,
                    seed,
                },
                FrameData::Fingertips(tips),
            ) => {
                for (t, p) in targets.iter_mut().zip(tips).take(*count) {
                    t.position = *p;
                }
                let n = coords.len();
                let s = anatomical
                    .inverse(
                        modality,
                        &targets[..*count],
                        seed.as_ref().map(|s| &s[..n]),
                        &self.spec.ik,
                    )
                    .map_err(|e| ServiceError::field("frame.fingertips", "IK_FAILED", e.to_string()))?;
                *seed = Some(s.q);
                out.q = s.q;
                out.len = s.len;
                out.theta = s.theta;
                out.residual = s.position_residual;
                out.converged = s.status == IkStatus::Converged;
                out.iterations = s.iterations;
            }
            (Prepared::Imu { layout, count, derived }, FrameData::Imu(q)) => {
                let mut theta = [0.0; JOINT_COUNT];
                layout
                    .joint_angles(&q[..*count], &mut theta)
                    .map_err(|e| ServiceError::field("frame.imu.orientations", "IMU_SAMPLE_INVALID", e.to_string()))?;
                for (child, parent, k, b) in derived.iter() {
                    theta[child.index()] = k * theta[parent.index()] + b;
                }
                if let Some(j) = JointId::ALL.into_iter().find(|j| theta[j.index()].abs() > PI) {
                    return Err(ServiceError::field(
                        "frame.imu.orientations",
                        "ANGLE_OUT_OF_DOMAIN",
                        format!(
                            "{j} = {} rad, derived through the modality's couplings, is outside [-pi, pi]",
                            theta[j.index()]
                        ),
                    ));
                }
                out.theta = JointAngles(theta);
                out.len = coords.len();
                for (slot, j) in out.q.iter_mut().zip(coords) {
                    *slot = theta[j.index()];
                }
            }
            (
                Prepared::Skeleton {
                    fitter,
                    start,
                    weighted,
                },
                FrameData::Skeleton { points, weights },
            ) => {
                let n = fitter.layout().count();
                match weights {
                    Some(w) => {
                        fitter.set_weights(&w[..n]).map_err(skeleton_error)?;
                        *weighted = true;
                    }
                    None if *weighted => {
                        fitter.set_weights(&[1.0; MAX_LANDMARKS][..n]).map_err(skeleton_error)?;
                        *weighted = false;
                    }
                    None => {}
                }
                let fit = fitter.fit(&points[..n], start.as_ref()).map_err(skeleton_error)?;
                *start = Some(fit.start());
                out.q = fit.q;
                out.len = fit.len;
                out.theta = fit.theta;
                out.residual = fit.rms_residual;
                out.converged = fit.converged;
                out.iterations = fit.iterations;
                out.skeleton = Some(SkeletonAnswer {
                    tracker_hand: Frame::from_parts(fit.translation.into(), fit.rotation),
                    scale: fit.scale,
                    residuals: fit.residuals,
                    count: fit.count,
                    cold_start: fit.cold_start,
                });
            }
            (
                Prepared::JointAngles | Prepared::Fingertips { .. } | Prepared::Imu { .. } | Prepared::Skeleton { .. },
                _,
            ) => {
                // `LiveSpec::frame` made the frame for this spec: a mismatch is a bug here.
                return Err(ServiceError::internal(
                    "live frame",
                    "a frame of another kind than the stream's reached the solver",
                ));
            }
        }
        let (anatomical, safe) = limit_flags(model.limits(), &out.theta.0, self.measured);
        out.outside_anatomical = anatomical;
        out.outside_safe = safe;
        let outputs = self.spec.outputs;
        if outputs.joint_frames {
            model.forward_into(&out.theta, &mut out.pose);
            out.tips = out.pose.tips;
        } else if outputs.tips {
            for f in Finger::ALL {
                out.tips[f.index()] = model.tip_frame(f, &out.theta);
            }
        }
        Ok(())
    }
}

fn skeleton_error(e: LandmarkError) -> ServiceError {
    let (field, code) = match &e {
        LandmarkError::WrongCount { .. } => ("frame.skeleton.points".to_owned(), "SAMPLE_WIDTH_MISMATCH"),
        LandmarkError::NonFinite { index, .. } => (format!("frame.skeleton.points[{}]", 3 * index), "VALUE_NOT_FINITE"),
        LandmarkError::TooFar { index, .. } => (format!("frame.skeleton.points[{}]", 3 * index), "LANDMARK_TOO_FAR"),
        LandmarkError::WrongWeightCount { .. } => ("frame.skeleton.weights".to_owned(), "SAMPLE_WIDTH_MISMATCH"),
        LandmarkError::BadWeight { index, .. } => (format!("frame.skeleton.weights[{index}]"), "WEIGHT_INVALID"),
        LandmarkError::TooFewWeighted { .. } => ("frame.skeleton.weights".to_owned(), "WEIGHT_INVALID"),
        LandmarkError::StartLength { .. }
        | LandmarkError::BadStart { .. }
        | LandmarkError::BadOption { .. }
        | LandmarkError::FrozenOutsideSafe(_) => {
            return ServiceError::internal("skeleton fit", e.to_string());
        }
    };
    ServiceError::field(field, code, e.to_string())
}

/// A duration as seconds (for the answers' timings).
pub fn seconds(d: Duration) -> f64 {
    d.as_secs_f64()
}

/// Frames in one tee chunk at most.
pub const TEE_FRAMES_PER_CHUNK: usize = 64;
/// A tee chunk is written at the latest this long after its first frame arrived.
pub const TEE_CHUNK_AGE: Duration = Duration::from_millis(100);

/// What a tee records from: the stream's model (and its stored version) and its input kind.
#[derive(Clone, Copy)]
pub struct TeeStream<'a> {
    pub model: &'a LoadedModel,
    pub version: Option<&'a ModelVersionName>,
    pub input: &'a LiveInput,
}

/// One frame to record: its seq, its device time (the sample's time) and its joint angles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeeSample {
    pub seq: u64,
    pub t_s: f64,
    pub theta: JointAngles,
}

/// A committed (or replayed) run of frames: which session chunk holds them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeeAck {
    pub chunk_seq: u64,
    pub first_frame_seq: u64,
    pub last_frame_seq: u64,
    pub frames: u32,
    pub replayed: bool,
    pub session_sample_count: u64,
    pub outside_anatomical: u32,
    pub outside_safe: u32,
}

/// Resent frames matched against one stored chunk, not yet acknowledged.
struct ReplayRun {
    chunk_seq: u64,
    data: ChunkData,
    /// (first, last, frames, outside_anatomical, outside_safe) of the run, once it has a frame.
    run: Option<(u64, u64, u32, u32, u32)>,
}

/// The tee of a live stream into an open session of the same patient and side: frames grouped
/// into chunks of at most [`TEE_FRAMES_PER_CHUNK`] and recorded through [`IngestSession`] (the
/// same checks, group commit and commit-before-ack as RecordSamples).
///
/// The seq -> chunk mapping: the frames recorded by this stream go, in order, into the
/// session's next chunk seqs; a chunk holds consecutive frames and closes when full, when the
/// caller flushes it (its age, the stream's end). A frame at or before the session's last sample
/// stored when the tee opened is a resend after a reconnect: it is matched by its time against
/// the stored chunk that holds it and acknowledged as replayed with that chunk's seq, so any
/// resend of acknowledged frames is an idempotent replay whatever chunks the first recording
/// made.
pub struct Tee {
    ingest: IngestSession,
    sessions: Arc<dyn SessionRepository>,
    clinic: ClinicId,
    /// Resent frames must be bit for bit the stored samples (measured joint angles); derived
    /// angles (IK, IMU, fits) keep their first recording.
    exact: bool,
    max_frames: usize,
    /// The session's last stored sample time when the tee opened: frames up to it are resends.
    stored_until: Option<f64>,
    replay: Option<ReplayRun>,
    pending: Vec<TeeSample>,
}

impl Tee {
    /// Opens the clinic's session `name` as the tee of `stream`. Refused (field "start.tee_session") unless the session is open, of the model's
    /// patient and side, and records joint angles.
    pub async fn open(
        sessions: Arc<dyn SessionRepository>,
        models: &ModelService,
        caller: Caller,
        name: SessionName,
        max_samples_per_chunk: usize,
        stream: TeeStream<'_>,
    ) -> ServiceResult<Tee> {
        let TeeStream {
            model: stream_model,
            version: stream_version,
            input,
        } = stream;
        const FIELD: &str = "start.tee_session";
        let precondition = |code: &'static str, reason: String| ServiceError::Precondition {
            field: FIELD.to_owned(),
            code,
            reason,
        };
        let Some(version) = stream_version else {
            return Err(precondition(
                "PATIENT_MISMATCH",
                "an inline model has no patient: tee with a stored model version".to_owned(),
            ));
        };
        let ingest = IngestSession::open(sessions.clone(), models, caller, name, max_samples_per_chunk).await?;
        let record = ingest.record();
        if record.closed {
            return Err(precondition(
                "SESSION_CLOSED",
                format!("session {} is closed", record.id),
            ));
        }
        if name.patient != version.patient {
            return Err(precondition(
                "PATIENT_MISMATCH",
                format!(
                    "the session is patient {}'s, the stream's model patient {}'s",
                    name.patient, version.patient
                ),
            ));
        }
        let side = stream_model.model.side();
        if record.side != side {
            return Err(precondition(
                "SIDE_MISMATCH",
                format!(
                    "the session records the {} hand, the stream's model is the {side} hand",
                    record.side
                ),
            ));
        }
        if record.layout.kind != SampleKind::JointAngles {
            return Err(precondition(
                "SAMPLE_LAYOUT_MISMATCH",
                format!(
                    "the session records {:?} samples; a stream records joint angles (start a JOINT_ANGLES session)",
                    record.layout.kind
                ),
            ));
        }
        let stored_until = record.last_t_s;
        Ok(Tee {
            ingest,
            sessions,
            clinic: caller.clinic,
            exact: matches!(input, LiveInput::JointAngles),
            max_frames: TEE_FRAMES_PER_CHUNK.min(max_samples_per_chunk).max(1),
            stored_until,
            replay: None,
            pending: Vec::with_capacity(TEE_FRAMES_PER_CHUNK),
        })
    }

    /// Frames waiting for their chunk's commit.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Records one frame: the acks of what this committed or replayed (a full chunk, a finished
    /// replay run), in order, added to `acks`.
    pub async fn push(&mut self, sample: TeeSample, acks: &mut Vec<TeeAck>) -> ServiceResult<()> {
        if self.stored_until.is_some_and(|until| sample.t_s <= until) {
            return self.replayed(sample, acks).await;
        }
        self.end_replay(acks);
        self.pending.push(sample);
        if self.pending.len() >= self.max_frames {
            self.flush(acks).await?;
        }
        Ok(())
    }

    /// Commits the pending frames as one chunk (and acknowledges a replay run).
    pub async fn flush(&mut self, acks: &mut Vec<TeeAck>) -> ServiceResult<()> {
        self.end_replay(acks);
        let (Some(first), Some(last)) = (self.pending.first().copied(), self.pending.last().copied()) else {
            return Ok(());
        };
        let n = self.pending.len();
        let mut t_s = Vec::with_capacity(n);
        let mut values = Vec::with_capacity(n * JOINT_COUNT);
        for s in self.pending.drain(..) {
            t_s.push(s.t_s);
            values.extend_from_slice(&s.theta.0);
        }
        let chunk = Chunk {
            seq: self.ingest.record().next_seq,
            t_s,
            values,
        };
        let ack = self.ingest.append_one(chunk).await?;
        acks.push(TeeAck {
            chunk_seq: ack.seq,
            first_frame_seq: first.seq,
            last_frame_seq: last.seq,
            frames: n as u32,
            replayed: ack.replayed,
            session_sample_count: ack.session_sample_count,
            outside_anatomical: ack.outside_anatomical,
            outside_safe: ack.outside_safe,
        });
        Ok(())
    }

    fn end_replay(&mut self, acks: &mut Vec<TeeAck>) {
        if let Some(r) = self.replay.as_mut()
            && let Some((first, last, frames, anatomical, safe)) = r.run.take()
        {
            acks.push(TeeAck {
                chunk_seq: r.chunk_seq,
                first_frame_seq: first,
                last_frame_seq: last,
                frames,
                replayed: true,
                session_sample_count: self.ingest.record().sample_count,
                outside_anatomical: anatomical,
                outside_safe: safe,
            });
        }
    }

    /// A resent frame: found in the stored chunk that holds its time, never stored again.
    async fn replayed(&mut self, sample: TeeSample, acks: &mut Vec<TeeAck>) -> ServiceResult<()> {
        let conflict = |reason: String| ServiceError::Conflict {
            field: "frame".to_owned(),
            code: "CHUNK_CONFLICT",
            reason,
        };
        let holds = |d: &ChunkData| {
            d.t.first().is_some_and(|t0| *t0 <= sample.t_s) && d.t.last().is_some_and(|t1| sample.t_s <= *t1)
        };
        if !self.replay.as_ref().is_some_and(|r| holds(&r.data)) {
            self.end_replay(acks);
            // Resends start near the end: search the stored chunks backwards.
            let name = self.ingest.name();
            let mut seq = self.ingest.record().next_seq;
            let mut found = None;
            while let Some(s) = seq.checked_sub(1) {
                seq = s;
                let stored = self
                    .sessions
                    .get_chunk(self.clinic, name.patient, name.session, s)
                    .await?
                    .ok_or_else(|| StoreError::Corrupt(format!("session {} lacks chunk {s}", name.session)))?;
                let data = chunk::decode(&stored).map_err(|e| StoreError::Corrupt(format!("chunk {s}: {e}")))?;
                if data.t.first().is_some_and(|t0| *t0 <= sample.t_s) {
                    found = Some(ReplayRun {
                        chunk_seq: s,
                        data,
                        run: None,
                    });
                    break;
                }
            }
            self.replay = found;
        }
        let Some(r) = self.replay.as_mut() else {
            return Err(conflict(format!(
                "frame {} at {} s is before every stored sample of the session",
                sample.seq, sample.t_s
            )));
        };
        let Some(i) = r.data.t.iter().position(|t| t.to_bits() == sample.t_s.to_bits()) else {
            return Err(conflict(format!(
                "frame {} at {} s is at or before the session's last stored sample but matches none",
                sample.seq, sample.t_s
            )));
        };
        if self.exact {
            let stored = r.data.values.get(i * JOINT_COUNT..(i + 1) * JOINT_COUNT);
            let same = stored.is_some_and(|v| {
                v.iter()
                    .zip(sample.theta.0.iter())
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            });
            if !same {
                return Err(conflict(format!(
                    "frame {} at {} s was stored before with other joint angles (chunk {})",
                    sample.seq, sample.t_s, r.chunk_seq
                )));
            }
        }
        let anatomical = u32::from(r.data.outside_anatomical.get(i).is_some_and(|m| *m != 0));
        let safe = u32::from(r.data.outside_safe.get(i).is_some_and(|m| *m != 0));
        r.run = Some(match r.run {
            None => (sample.seq, sample.seq, 1, anatomical, safe),
            Some((first, _, n, a, s)) => (first, sample.seq, n + 1, a + anatomical, s + safe),
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{HandLength, ModelSpec};
    use crate::kinematics::Side;
    use crate::kinematics::landmarks::LandmarkLayout;

    fn loaded() -> Arc<LoadedModel> {
        let spec = ModelSpec::from_hand_length(Side::Right, HandLength::parse("h", 0.18).expect("a hand length"));
        super::super::models::inline_model(ClinicId::new_random(), spec).expect("the model builds")
    }

    fn spec(input: LiveInput) -> LiveSpec {
        LiveSpec {
            modality: Modality::Circular,
            input,
            outputs: LiveOutputs {
                coordinates: true,
                joint_angles: true,
                tips: true,
                joint_frames: false,
            },
            ik: default_fingertip_ik_options(),
        }
    }

    #[test]
    fn joint_angles_answer_the_unary_fk_tips() {
        let l = loaded();
        let mut s = LiveSolver::new(l.clone(), None, spec(LiveInput::JointAngles)).expect("solver");
        let mut v = [0.0; JOINT_COUNT];
        v[JointId::IndexPIP.index()] = 0.7;
        let frame = s.spec().frame(RawFrame::JointAngles(&v)).expect("a frame");
        let mut a = LiveAnswer::default();
        s.solve(&frame, &mut a).expect("solved");
        let theta = JointAngles(v);
        for f in Finger::ALL {
            assert_eq!(a.tips[f.index()], l.model.tip_frame(f, &theta));
        }
    }

    #[test]
    fn fingertips_solve_from_the_previous_frame_and_skeletons_fit() {
        let l = loaded();
        let m = &l.model;
        let circular = m.modality(Modality::Circular);
        let mut q = circular.centre();
        q[0] += 0.1;
        let theta = circular.joint_angles(&q).expect("inside");
        let fingers = Finger::ALL.to_vec();
        let mut s = LiveSolver::new(l.clone(), None, spec(LiveInput::Fingertips(fingers))).expect("solver");
        let mut v = Vec::new();
        for f in Finger::ALL {
            v.extend_from_slice(m.tip_position(f, &theta).as_slice());
        }
        let frame = s.spec().frame(RawFrame::Fingertips(&v)).expect("frame");
        let mut a = LiveAnswer::default();
        s.solve(&frame, &mut a).expect("solved");
        assert!(a.residual < 1e-5, "{}", a.residual);
        let first = a.iterations;
        s.solve(&frame, &mut a).expect("solved again");
        assert!(a.iterations <= first, "a warm start: {} then {}", first, a.iterations);

        let layout = LandmarkLayout::MediaPipeHands;
        let mut k = LiveSolver::new(l.clone(), None, spec(LiveInput::Skeleton(layout))).expect("solver");
        let pose = m.forward(&theta);
        let points: Vec<f64> = layout.points(&pose)[..layout.count()]
            .iter()
            .flat_map(|p| [p.x, p.y, p.z])
            .collect();
        let frame = k
            .spec()
            .frame(RawFrame::Skeleton {
                points: &points,
                weights: &[],
            })
            .expect("frame");
        k.solve(&frame, &mut a).expect("fitted");
        assert!(a.residual < 1e-9, "{}", a.residual);
        for (x, y) in a.q().iter().zip(&q) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
    }

    #[test]
    fn frames_are_checked_against_the_spec() {
        let s = spec(LiveInput::JointAngles);
        let e = s.frame(RawFrame::Imu(&[1.0, 0.0, 0.0, 0.0])).expect_err("kind");
        assert!(matches!(e, ServiceError::Field(f) if f.code == "FRAME_KIND_MISMATCH" && f.field == "frame.imu"));
        let e = s.frame(RawFrame::JointAngles(&[0.0; 3])).expect_err("width");
        assert!(matches!(e, ServiceError::Field(f) if f.code == "SAMPLE_WIDTH_MISMATCH"));
        let mut v = [0.0; JOINT_COUNT];
        v[5] = 4.0;
        let e = s.frame(RawFrame::JointAngles(&v)).expect_err("domain");
        assert!(
            matches!(e, ServiceError::Field(f) if f.code == "ANGLE_OUT_OF_DOMAIN" && f.field == "frame.joint_angles.values_rad[5]")
        );
    }
}

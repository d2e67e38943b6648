//! Fitting a tracked hand skeleton to a patient's model: MediaPipe Hands' 21 world landmarks or
//! OpenXR's 26 hand joints become the modality's coordinates `q`, the wrist pose and one scale.
//!
//! # The joint mapping
//!
//! Every landmark is a point of the model's forward kinematics ([`ModelPoint`]), in the hand
//! (Wrist) frame:
//!
//! | MediaPipe Hands | OpenXR (`XR_HAND_JOINT_..._EXT`) | model point |
//! |---|---|---|
//! | 0 `WRIST` | 1 `WRIST` | the hand-frame origin (the seed model's Wrist frame) |
//! | - | 0 `PALM` | midpoint of the `MiddleCMC` and `MiddleMCP_FE` centres (the centre of the middle metacarpal, where OpenXR puts the palm) |
//! | 1 `THUMB_CMC` | 2 `THUMB_METACARPAL` | `ThumbTMC_FE` centre (where the thumb metacarpal length starts) |
//! | 2 `THUMB_MCP` | 3 `THUMB_PROXIMAL` | `ThumbMCP` centre |
//! | 3 `THUMB_IP` | 4 `THUMB_DISTAL` | `ThumbIP` centre |
//! | 4 `THUMB_TIP` | 5 `THUMB_TIP` | thumb tip frame origin |
//! | - | 6, 11, 16, 21 `<F>_METACARPAL` | `<F>CMC` centre (the DH base origin of the finger, on the CMC axis) |
//! | 5, 9, 13, 17 `<F>_MCP` | 7, 12, 17, 22 `<F>_PROXIMAL` | `<F>MCP_FE` centre (`MCP_AA` shares it) |
//! | 6, 10, 14, 18 `<F>_PIP` | 8, 13, 18, 23 `<F>_INTERMEDIATE` | `<F>PIP` centre |
//! | 7, 11, 15, 19 `<F>_DIP` | 9, 14, 19, 24 `<F>_DISTAL` | `<F>DIP` centre |
//! | 8, 12, 16, 20 `<F>_TIP` | 10, 15, 20, 25 `<F>_TIP` | the finger's tip frame origin |
//!
//! with `<F>` index, middle, ring and little (MediaPipe's `INDEX_FINGER`, `MIDDLE_FINGER`,
//! `RING_FINGER`, `PINKY`). A joint centre is the origin of its frame in [`HandPose`]; it lies on
//! the joint's own axis, so only the joints before it in its chain move it. Every OpenXR joint has
//! a model point, so all weights default to 1.
//!
//! # The fit
//!
//! Unknowns: the coordinates `q` of the modality (kept within their effective bounds, as the IK
//! keeps them), the hand frame's pose in the tracker's frame (`tracker_R_hand`,
//! `tracker_t_hand`) and one uniform scale `s > 0` (the tracker's units per model metre: 1 for a
//! metric tracker and a model of the right size). The fit minimises
//! `sum_i w_i |s R p_i(q) + t - y_i|^2` by bounded Levenberg-Marquardt with analytic Jacobians
//! (joint screw axes through the couplings `theta = A q + b`; the rotation by a right so(3)
//! increment, the scale through `log s`). It starts from the previous frame's answer when given
//! one ([`FitStart`]); otherwise (and when a warm start ends above [`FitOptions::restart_rms`])
//! from the Umeyama similarity of the palm landmarks (the wrist, the CMC and MCP points) at the
//! extended pose `q = 0` clamped into the bounds.
//!
//! # The residual
//!
//! Landmark `i`'s residual is `|s R p_i + t - y_i|` in the tracker's units; the RMS residual is
//! `sqrt(sum_i w_i r_i^2 / sum_i w_i)`. On landmarks made by the model itself it is zero to
//! rounding; on a tracker's output it also holds the difference between the tracker's skeleton and
//! the model's (where each puts a joint centre or a fingertip, bone lengths the model does not
//! share, motion the modality's couplings do not allow), so a few millimetres are normal.
//!
//! Trackers that mirror the image (a selfie camera) report a right hand as a left one: fit a model
//! of the side the landmarks show, or un-mirror them first (`R` is always a proper rotation).
//!
//! Pure and allocation-free per frame: a [`LandmarkFitter`] is built once (it copies what it needs
//! from the model) and reuses its scratch buffers for every frame.

// Dense linear algebra over fixed-size arrays reads best with index loops.
#![allow(clippy::needless_range_loop)]

use std::fmt;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use super::chain::MAX_CHAIN;
use super::coupling::Modality;
use super::fk::{HandPose, MAX_COORDINATES};
use super::ik::cholesky_solve;
use super::joint::{Finger, JOINT_COUNT, JointAngles, JointId};
use super::model::HandModel;
use super::rom::RomViolation;

const N: usize = MAX_COORDINATES;
/// Pose unknowns: rotation increment (3), translation (3), log scale (1).
const POSE: usize = 7;
/// Largest number of unknowns.
const NV: usize = N + POSE;

/// Largest layout (OpenXR's 26 joints).
pub const MAX_LANDMARKS: usize = 26;

/// Iterations and relative cost tolerance of a cold start's fingers-only stage.
const COLD_FINGER_ITERATIONS: u32 = 10;
const COLD_FINGER_TOLERANCE: f64 = 1e-3;

/// Largest landmark coordinate accepted (tracker units): squared distances cannot overflow.
pub const MAX_LANDMARK_COORDINATE: f64 = 1e3;

/// A point of the model's forward kinematics, in the hand frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ModelPoint {
    /// The origin of the hand (Wrist) frame.
    HandOrigin,
    /// A joint centre: the origin of the joint's frame in [`HandPose`].
    Joint(JointId),
    /// A fingertip: the origin of the tip frame in [`HandPose`].
    Tip(Finger),
    /// The midpoint of two joint centres.
    Midpoint(JointId, JointId),
}

impl ModelPoint {
    /// This point in the hand frame for a pose from [`HandModel::forward_into`].
    pub fn position(self, pose: &HandPose) -> Vector3<f64> {
        match self {
            ModelPoint::HandOrigin => Vector3::zeros(),
            ModelPoint::Joint(j) => pose.joint(j).translation.vector,
            ModelPoint::Tip(f) => pose.tip(f).translation.vector,
            ModelPoint::Midpoint(a, b) => (pose.joint(a).translation.vector + pose.joint(b).translation.vector) * 0.5,
        }
    }
}

/// One landmark of a layout: the tracker's name for it and the model point it is fitted to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Landmark {
    pub name: &'static str,
    pub point: ModelPoint,
}

/// The landmark sets of the trackers supported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LandmarkLayout {
    /// MediaPipe Hands' 21 (world) landmarks, in MediaPipe's order.
    MediaPipeHands,
    /// OpenXR's 26 hand joints (`XR_EXT_hand_tracking`), in `XrHandJointEXT` order.
    OpenXr,
}

impl LandmarkLayout {
    pub const ALL: [LandmarkLayout; 2] = [LandmarkLayout::MediaPipeHands, LandmarkLayout::OpenXr];

    pub const fn name(self) -> &'static str {
        match self {
            LandmarkLayout::MediaPipeHands => "mediapipe_hands",
            LandmarkLayout::OpenXr => "openxr",
        }
    }

    /// The landmarks, in the tracker's order.
    pub const fn landmarks(self) -> &'static [Landmark] {
        match self {
            LandmarkLayout::MediaPipeHands => &MEDIAPIPE_HANDS,
            LandmarkLayout::OpenXr => &OPENXR,
        }
    }

    pub const fn count(self) -> usize {
        self.landmarks().len()
    }

    /// The model's points of this layout in the hand frame (slots past [`Self::count`] zero).
    pub fn points(self, pose: &HandPose) -> [Vector3<f64>; MAX_LANDMARKS] {
        let mut out = [Vector3::zeros(); MAX_LANDMARKS];
        for (slot, l) in out.iter_mut().zip(self.landmarks()) {
            *slot = l.point.position(pose);
        }
        out
    }
}

impl fmt::Display for LandmarkLayout {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

const fn lm(name: &'static str, point: ModelPoint) -> Landmark {
    Landmark { name, point }
}

use JointId as J;
use ModelPoint::{HandOrigin, Joint, Midpoint, Tip};

/// MediaPipe Hands: 0 wrist; 1-4 thumb CMC, MCP, IP, tip; 5-8 index MCP, PIP, DIP, tip; 9-12
/// middle; 13-16 ring; 17-20 pinky.
pub const MEDIAPIPE_HANDS: [Landmark; 21] = [
    lm("WRIST", HandOrigin),
    lm("THUMB_CMC", Joint(J::ThumbTMC_FE)),
    lm("THUMB_MCP", Joint(J::ThumbMCP)),
    lm("THUMB_IP", Joint(J::ThumbIP)),
    lm("THUMB_TIP", Tip(Finger::Thumb)),
    lm("INDEX_FINGER_MCP", Joint(J::IndexMCP_FE)),
    lm("INDEX_FINGER_PIP", Joint(J::IndexPIP)),
    lm("INDEX_FINGER_DIP", Joint(J::IndexDIP)),
    lm("INDEX_FINGER_TIP", Tip(Finger::Index)),
    lm("MIDDLE_FINGER_MCP", Joint(J::MiddleMCP_FE)),
    lm("MIDDLE_FINGER_PIP", Joint(J::MiddlePIP)),
    lm("MIDDLE_FINGER_DIP", Joint(J::MiddleDIP)),
    lm("MIDDLE_FINGER_TIP", Tip(Finger::Middle)),
    lm("RING_FINGER_MCP", Joint(J::RingMCP_FE)),
    lm("RING_FINGER_PIP", Joint(J::RingPIP)),
    lm("RING_FINGER_DIP", Joint(J::RingDIP)),
    lm("RING_FINGER_TIP", Tip(Finger::Ring)),
    lm("PINKY_MCP", Joint(J::LittleMCP_FE)),
    lm("PINKY_PIP", Joint(J::LittlePIP)),
    lm("PINKY_DIP", Joint(J::LittleDIP)),
    lm("PINKY_TIP", Tip(Finger::Little)),
];

/// OpenXR `XrHandJointEXT`: 0 palm, 1 wrist, 2-5 thumb metacarpal, proximal, distal, tip; 6-10
/// index metacarpal, proximal, intermediate, distal, tip; 11-15 middle; 16-20 ring; 21-25 little.
pub const OPENXR: [Landmark; 26] = [
    lm("PALM", Midpoint(J::MiddleCMC, J::MiddleMCP_FE)),
    lm("WRIST", HandOrigin),
    lm("THUMB_METACARPAL", Joint(J::ThumbTMC_FE)),
    lm("THUMB_PROXIMAL", Joint(J::ThumbMCP)),
    lm("THUMB_DISTAL", Joint(J::ThumbIP)),
    lm("THUMB_TIP", Tip(Finger::Thumb)),
    lm("INDEX_METACARPAL", Joint(J::IndexCMC)),
    lm("INDEX_PROXIMAL", Joint(J::IndexMCP_FE)),
    lm("INDEX_INTERMEDIATE", Joint(J::IndexPIP)),
    lm("INDEX_DISTAL", Joint(J::IndexDIP)),
    lm("INDEX_TIP", Tip(Finger::Index)),
    lm("MIDDLE_METACARPAL", Joint(J::MiddleCMC)),
    lm("MIDDLE_PROXIMAL", Joint(J::MiddleMCP_FE)),
    lm("MIDDLE_INTERMEDIATE", Joint(J::MiddlePIP)),
    lm("MIDDLE_DISTAL", Joint(J::MiddleDIP)),
    lm("MIDDLE_TIP", Tip(Finger::Middle)),
    lm("RING_METACARPAL", Joint(J::RingCMC)),
    lm("RING_PROXIMAL", Joint(J::RingMCP_FE)),
    lm("RING_INTERMEDIATE", Joint(J::RingPIP)),
    lm("RING_DISTAL", Joint(J::RingDIP)),
    lm("RING_TIP", Tip(Finger::Ring)),
    lm("LITTLE_METACARPAL", Joint(J::LittleCMC)),
    lm("LITTLE_PROXIMAL", Joint(J::LittleMCP_FE)),
    lm("LITTLE_INTERMEDIATE", Joint(J::LittlePIP)),
    lm("LITTLE_DISTAL", Joint(J::LittleDIP)),
    lm("LITTLE_TIP", Tip(Finger::Little)),
];

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    /// Levenberg-Marquardt iterations per start (a warm start that is retried cold gets twice).
    pub max_iterations: u32,
    /// Converged when the RMS residual is below this (tracker units).
    pub residual_tolerance: f64,
    /// Converged when a step lowers the cost by less than this fraction of it (a minimum with a
    /// residual, as every real tracker's has).
    pub cost_tolerance: f64,
    /// Converged when no unknown moves more than this in a step (rad for angles and the rotation,
    /// relative for the scale, relative to the hand's size for the translation).
    pub step_tolerance: f64,
    /// A warm-started fit whose RMS residual ends above this (tracker units) is fitted again from
    /// a cold start, and the better answer kept (the tracker lost the hand, or it jumped).
    /// `f64::INFINITY` never retries.
    pub restart_rms: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            max_iterations: 100,
            residual_tolerance: 1e-12,
            cost_tolerance: 1e-10,
            step_tolerance: 1e-10,
            restart_rms: 0.02,
        }
    }
}

/// Where a fit starts: usually the previous frame's answer ([`LandmarkFit::start`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitStart {
    /// One value per coordinate of the modality (first `len` slots); clamped into the bounds.
    pub q: [f64; N],
    pub len: usize,
    /// `tracker_R_hand`.
    pub rotation: Rotation3<f64>,
    /// `tracker_t_hand` (tracker units).
    pub translation: Vector3<f64>,
    pub scale: f64,
}

/// The answer for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkFit {
    /// The modality's coordinates (first `len` slots), within their effective bounds.
    pub q: [f64; N],
    pub len: usize,
    /// All 24 joint angles, `theta = A q + b`.
    pub theta: JointAngles,
    /// `tracker_R_hand`: the hand frame's orientation in the tracker's frame.
    pub rotation: Rotation3<f64>,
    /// `tracker_t_hand`: the hand-frame origin in the tracker's frame (tracker units).
    pub translation: Vector3<f64>,
    /// Tracker units per model metre.
    pub scale: f64,
    /// `sqrt(sum_i w_i r_i^2 / sum_i w_i)` (tracker units).
    pub rms_residual: f64,
    /// `r_i = |s R p_i + t - y_i|` per landmark (first `count` slots; weight-0 landmarks too).
    pub residuals: [f64; MAX_LANDMARKS],
    pub count: usize,
    /// Levenberg-Marquardt iterations, over both starts when a warm start was retried.
    pub iterations: u32,
    /// The solver reached a minimum (by the residual, cost or step tolerance) rather than running
    /// out of iterations.
    pub converged: bool,
    /// The answer comes from a cold start (none given, or the warm one was retried and lost).
    pub cold_start: bool,
    /// Bit `k` set when coordinate `k` ends on its lower bound.
    pub at_lower: u32,
    /// Bit `k` set when coordinate `k` ends on its upper bound.
    pub at_upper: u32,
}

impl LandmarkFit {
    pub fn q(&self) -> &[f64] {
        &self.q[..self.len]
    }

    pub fn residuals(&self) -> &[f64] {
        &self.residuals[..self.count]
    }

    /// This answer as the next frame's start.
    pub fn start(&self) -> FitStart {
        FitStart {
            q: self.q,
            len: self.len,
            rotation: self.rotation,
            translation: self.translation,
            scale: self.scale,
        }
    }
}

impl From<&LandmarkFit> for FitStart {
    fn from(fit: &LandmarkFit) -> FitStart {
        fit.start()
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LandmarkError {
    #[error("landmarks: {layout} has {expected} landmarks, got {got}")]
    WrongCount {
        layout: LandmarkLayout,
        expected: usize,
        got: usize,
    },
    #[error("landmark {index} ({name}): not finite")]
    NonFinite { index: usize, name: &'static str },
    #[error("landmark {index} ({name}): a coordinate is beyond 1000 tracker units")]
    TooFar { index: usize, name: &'static str },
    #[error("weights: {layout} has {expected} landmarks, got {got} weights")]
    WrongWeightCount {
        layout: LandmarkLayout,
        expected: usize,
        got: usize,
    },
    #[error("weight of landmark {index} ({name}) = {value}: must be finite and >= 0")]
    BadWeight {
        index: usize,
        name: &'static str,
        value: f64,
    },
    #[error("weights: {got} landmarks have a positive weight; the fit needs at least 3")]
    TooFewWeighted { got: usize },
    #[error("start: q has {got} values; modality {modality} has {expected} independent coordinates")]
    StartLength {
        modality: Modality,
        expected: usize,
        got: usize,
    },
    #[error("start: {field} must be finite (a rotation orthonormal, a scale positive, a translation within 1000)")]
    BadStart { field: &'static str },
    #[error("options: {field} = {value} must be finite and positive (a restart threshold may be infinite)")]
    BadOption { field: &'static str, value: f64 },
    /// The modality holds a joint frozen outside the patient's safe limits: every answer would.
    #[error("modality: no pose is inside the safe range: {0}")]
    FrozenOutsideSafe(RomViolation),
}

/// One chain point a landmark is made of: `coef` times the centre of joint `depth` of `finger`
/// (the tip when `depth` is the chain's length).
#[derive(Debug, Clone, Copy)]
struct Term {
    finger: Finger,
    depth: usize,
    coef: f64,
}

/// How one chain joint moves one landmark: joint `joint` (position in the term's chain) turns
/// term `term`, through coordinate slot `slot` with slope `factor` (coupling slope x coef).
#[derive(Debug, Clone, Copy)]
struct Link {
    term: u8,
    joint: u8,
    slot: u8,
    factor: f64,
}

const MAX_LINKS: usize = 2 * MAX_CHAIN;

/// A landmark prepared for the solver.
#[derive(Debug, Clone, Copy)]
struct Prepared {
    terms: [Term; 2],
    nterms: usize,
    /// The distinct coordinates that move the point.
    cols: [usize; MAX_LINKS],
    ncols: usize,
    links: [Link; MAX_LINKS],
    nlinks: usize,
    /// Moved by at most a long finger's CMC: used for the cold start's similarity.
    palm: bool,
}

impl Prepared {
    fn new(point: ModelPoint, model: &HandModel, modality: Modality) -> Prepared {
        let term = |j: JointId, coef| Term {
            finger: j.finger(),
            depth: j.position_in_chain(),
            coef,
        };
        let blank = Term {
            finger: Finger::Index,
            depth: 0,
            coef: 0.0,
        };
        let (terms, nterms) = match point {
            ModelPoint::HandOrigin => ([blank; 2], 0),
            ModelPoint::Joint(j) => ([term(j, 1.0), blank], 1),
            ModelPoint::Tip(f) => (
                [
                    Term {
                        finger: f,
                        depth: f.joint_count(),
                        coef: 1.0,
                    },
                    blank,
                ],
                1,
            ),
            ModelPoint::Midpoint(a, b) => ([term(a, 0.5), term(b, 0.5)], 2),
        };
        let resolved = model.modality(modality).resolved();
        let mut p = Prepared {
            terms,
            nterms,
            cols: [0; MAX_LINKS],
            ncols: 0,
            links: [Link {
                term: 0,
                joint: 0,
                slot: 0,
                factor: 0.0,
            }; MAX_LINKS],
            nlinks: 0,
            palm: true,
        };
        for (ti, t) in terms[..nterms].iter().enumerate() {
            if t.depth > 1 || (t.depth == 1 && t.finger == Finger::Thumb) {
                p.palm = false;
            }
            for (ji, j) in t.finger.joints()[..t.depth].iter().enumerate() {
                let map = resolved.map(*j);
                let Some(c) = map.coordinate else { continue };
                let slot = match p.cols[..p.ncols].iter().position(|&v| v == c) {
                    Some(s) => s,
                    None => {
                        p.cols[p.ncols] = c;
                        p.ncols += 1;
                        p.ncols - 1
                    }
                };
                p.links[p.nlinks] = Link {
                    term: ti as u8,
                    joint: ji as u8,
                    slot: slot as u8,
                    factor: map.a * t.coef,
                };
                p.nlinks += 1;
            }
        }
        p
    }
}

/// The unknowns at one point.
#[derive(Debug, Clone, Copy)]
struct State {
    q: [f64; N],
    rotation: UnitQuaternion<f64>,
    translation: Vector3<f64>,
    log_scale: f64,
}

/// Cost, residuals and (when asked) gradient and Gauss-Newton matrix at one state. The residual
/// of landmark `i` is kept in the hand-aligned frame, `e_i = R^T (s R p_i + t - y_i)`, where the
/// Jacobian is `[s dp_i/dq | -s [p_i]x | I | s p_i]` (right increment of R, `t += R dt`,
/// `log s += d`).
#[derive(Debug, Clone)]
struct Eval {
    cost: f64,
    /// `sum_i w_i |p_i|^2 / sum_i w_i`: the hand's squared size, for the translation tolerance.
    size2: f64,
    residuals: [Vector3<f64>; MAX_LANDMARKS],
    g: [f64; NV],
    h: [[f64; NV]; NV],
}

impl Eval {
    fn new() -> Eval {
        Eval {
            cost: f64::INFINITY,
            size2: 0.0,
            residuals: [Vector3::zeros(); MAX_LANDMARKS],
            g: [0.0; NV],
            h: [[0.0; NV]; NV],
        }
    }
}

/// Per-frame buffers of one evaluation.
#[derive(Debug, Clone)]
struct Work {
    targets: [Vector3<f64>; MAX_LANDMARKS],
    pose: HandPose,
    axes: [Vector3<f64>; JOINT_COUNT],
    points: [Vector3<f64>; MAX_LANDMARKS],
}

/// Per-frame buffers: the evaluation work, the current and trial evaluations (swapped by
/// reference, never copied) and the damped system.
#[derive(Debug, Clone)]
struct Scratch {
    work: Work,
    evals: [Eval; 2],
    a: [[f64; NV]; NV],
    b: [f64; NV],
}

/// What stays fixed across frames: the model, the modality's resolution and bounds, the layout.
#[derive(Debug, Clone)]
struct Problem {
    model: HandModel,
    modality: Modality,
    layout: LandmarkLayout,
    n: usize,
    lower: [f64; N],
    upper: [f64; N],
    /// Each chain joint's axis in its own frame (the world axis is the joint frame's rotation of it).
    local_axes: [[Vector3<f64>; MAX_CHAIN]; 5],
    prepared: [Prepared; MAX_LANDMARKS],
    count: usize,
    weights: [f64; MAX_LANDMARKS],
    total_weight: f64,
}

/// Fits landmarks frame after frame to one model and modality. Build it once per stream: it
/// copies the model and owns its scratch buffers, so [`LandmarkFitter::fit`] allocates nothing.
#[derive(Debug, Clone)]
pub struct LandmarkFitter {
    problem: Problem,
    options: FitOptions,
    scratch: Box<Scratch>,
}

impl LandmarkFitter {
    /// A fitter with unit weights and default options.
    pub fn new(model: &HandModel, modality: Modality, layout: LandmarkLayout) -> Result<LandmarkFitter, LandmarkError> {
        let m = model.modality(modality);
        if let Some(v) = m.frozen_outside_safe() {
            return Err(LandmarkError::FrozenOutsideSafe(*v));
        }
        let n = m.bounds().len();
        let mut lower = [0.0; N];
        let mut upper = [0.0; N];
        for (k, b) in m.bounds().iter().enumerate() {
            lower[k] = b.lower.value;
            upper[k] = b.upper.value;
        }
        let mut local_axes = [[Vector3::zeros(); MAX_CHAIN]; 5];
        for f in Finger::ALL {
            let chain = model.chain(f);
            for i in 0..chain.len() {
                local_axes[f.index()][i] = chain.local_axis(i);
            }
        }
        let blank = Prepared::new(ModelPoint::HandOrigin, model, modality);
        let mut prepared = [blank; MAX_LANDMARKS];
        for (p, l) in prepared.iter_mut().zip(layout.landmarks()) {
            *p = Prepared::new(l.point, model, modality);
        }
        let count = layout.count();
        let mut weights = [0.0; MAX_LANDMARKS];
        weights[..count].fill(1.0);
        Ok(LandmarkFitter {
            problem: Problem {
                model: model.clone(),
                modality,
                layout,
                n,
                lower,
                upper,
                local_axes,
                prepared,
                count,
                weights,
                total_weight: count as f64,
            },
            options: FitOptions::default(),
            scratch: Box::new(Scratch {
                work: Work {
                    targets: [Vector3::zeros(); MAX_LANDMARKS],
                    pose: HandPose::default(),
                    axes: [Vector3::zeros(); JOINT_COUNT],
                    points: [Vector3::zeros(); MAX_LANDMARKS],
                },
                evals: [Eval::new(), Eval::new()],
                a: [[0.0; NV]; NV],
                b: [0.0; NV],
            }),
        })
    }

    pub fn layout(&self) -> LandmarkLayout {
        self.problem.layout
    }

    pub fn modality(&self) -> Modality {
        self.problem.modality
    }

    pub fn model(&self) -> &HandModel {
        &self.problem.model
    }

    pub fn options(&self) -> &FitOptions {
        &self.options
    }

    pub fn weights(&self) -> &[f64] {
        &self.problem.weights[..self.problem.count]
    }

    /// Replaces the options (checked).
    pub fn set_options(&mut self, options: FitOptions) -> Result<(), LandmarkError> {
        for (field, value) in [
            ("residual_tolerance", options.residual_tolerance),
            ("cost_tolerance", options.cost_tolerance),
            ("step_tolerance", options.step_tolerance),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(LandmarkError::BadOption { field, value });
            }
        }
        if options.restart_rms.is_nan() || options.restart_rms <= 0.0 {
            return Err(LandmarkError::BadOption {
                field: "restart_rms",
                value: options.restart_rms,
            });
        }
        if options.max_iterations == 0 {
            return Err(LandmarkError::BadOption {
                field: "max_iterations",
                value: 0.0,
            });
        }
        self.options = options;
        Ok(())
    }

    /// Per-landmark weights, one per landmark of the layout: finite and >= 0, at least three
    /// positive. A weight-0 landmark is left out of the fit (its residual is still reported, and
    /// its position must still be finite: give a missing landmark any finite value). Callable
    /// between frames; does not allocate.
    pub fn set_weights(&mut self, weights: &[f64]) -> Result<(), LandmarkError> {
        let p = &mut self.problem;
        if weights.len() != p.count {
            return Err(LandmarkError::WrongWeightCount {
                layout: p.layout,
                expected: p.count,
                got: weights.len(),
            });
        }
        for (index, (&value, l)) in weights.iter().zip(p.layout.landmarks()).enumerate() {
            if !(value.is_finite() && value >= 0.0) {
                return Err(LandmarkError::BadWeight {
                    index,
                    name: l.name,
                    value,
                });
            }
        }
        let positive = weights.iter().filter(|&&w| w > 0.0).count();
        if positive < 3 {
            return Err(LandmarkError::TooFewWeighted { got: positive });
        }
        p.weights[..p.count].copy_from_slice(weights);
        p.total_weight = weights.iter().sum();
        Ok(())
    }

    /// Fits one frame of landmarks (tracker frame, in the layout's order), from `start` when
    /// given (the previous frame's answer), else cold.
    pub fn fit(&mut self, landmarks: &[Vector3<f64>], start: Option<&FitStart>) -> Result<LandmarkFit, LandmarkError> {
        let p = &self.problem;
        if landmarks.len() != p.count {
            return Err(LandmarkError::WrongCount {
                layout: p.layout,
                expected: p.count,
                got: landmarks.len(),
            });
        }
        for (index, (y, l)) in landmarks.iter().zip(p.layout.landmarks()).enumerate() {
            if !y.iter().all(|v| v.is_finite()) {
                return Err(LandmarkError::NonFinite { index, name: l.name });
            }
            if y.amax() > MAX_LANDMARK_COORDINATE {
                return Err(LandmarkError::TooFar { index, name: l.name });
            }
        }
        let warm = match start {
            Some(s) => Some(p.check_start(s)?),
            None => None,
        };
        self.scratch.work.targets[..p.count].copy_from_slice(landmarks);
        let o = self.options;
        let mut iterations = 0;
        let mut retried = None;
        if let Some(mut x) = warm {
            let (used, converged, cost) = p.descend(&mut x, &o, true, &mut self.scratch);
            iterations += used;
            let rms = p.rms(cost);
            if rms.is_finite() && rms <= o.restart_rms {
                return Ok(p.answer(&x, &mut self.scratch, iterations, converged, false));
            }
            retried = Some((x, converged, cost));
        }
        // Cold: the palm's similarity first, then the fingers alone with the wrist pose held (a
        // hand far from the extended start would otherwise drag the wrist pose and the scale into
        // a wrong minimum), then everything.
        let mut x = p.cold_start(&mut self.scratch.work);
        let stage = FitOptions {
            max_iterations: COLD_FINGER_ITERATIONS.min(o.max_iterations),
            cost_tolerance: o.cost_tolerance.max(COLD_FINGER_TOLERANCE),
            ..o
        };
        let (used, _, _) = p.descend(&mut x, &stage, false, &mut self.scratch);
        iterations += used;
        let (used, converged, cost) = p.descend(&mut x, &o, true, &mut self.scratch);
        iterations += used;
        if let Some((warm_x, warm_converged, warm_cost)) = retried
            && warm_cost <= cost
        {
            return Ok(p.answer(&warm_x, &mut self.scratch, iterations, warm_converged, false));
        }
        Ok(p.answer(&x, &mut self.scratch, iterations, converged, true))
    }

    /// The model's landmarks at a fitted pose, in the tracker's frame: `s R p_i(q) + t` (slots
    /// past the layout's count zero). Does not allocate.
    pub fn fitted_landmarks(&mut self, fit: &LandmarkFit) -> [Vector3<f64>; MAX_LANDMARKS] {
        let p = &self.problem;
        p.model.forward_into(&fit.theta, &mut self.scratch.work.pose);
        let mut out = p.layout.points(&self.scratch.work.pose);
        for y in &mut out[..p.count] {
            *y = fit.rotation * (*y * fit.scale) + fit.translation;
        }
        out
    }
}

impl Problem {
    fn check_start(&self, s: &FitStart) -> Result<State, LandmarkError> {
        if s.len != self.n {
            return Err(LandmarkError::StartLength {
                modality: self.modality,
                expected: self.n,
                got: s.len,
            });
        }
        if !s.q[..self.n].iter().all(|v| v.is_finite()) {
            return Err(LandmarkError::BadStart { field: "q" });
        }
        let r = s.rotation.matrix();
        let orthonormal = (r.transpose() * r - Matrix3::identity()).amax() < 1e-6 && r.determinant() > 0.0;
        if !r.iter().all(|v| v.is_finite()) || !orthonormal {
            return Err(LandmarkError::BadStart { field: "rotation" });
        }
        if !s.translation.iter().all(|v| v.is_finite()) || s.translation.amax() > MAX_LANDMARK_COORDINATE {
            return Err(LandmarkError::BadStart { field: "translation" });
        }
        if !(s.scale.is_finite() && s.scale > 0.0) {
            return Err(LandmarkError::BadStart { field: "scale" });
        }
        let mut q = [0.0; N];
        for k in 0..self.n {
            q[k] = s.q[k].clamp(self.lower[k], self.upper[k]);
        }
        Ok(State {
            q,
            rotation: UnitQuaternion::from_rotation_matrix(&s.rotation),
            translation: s.translation,
            log_scale: s.scale.ln(),
        })
    }

    fn rms(&self, cost: f64) -> f64 {
        (2.0 * cost / self.total_weight).sqrt()
    }

    /// The model points at `q` into `scratch.points` (and the joint axes when asked).
    fn points(&self, q: &[f64; N], scratch: &mut Work, with_axes: bool) {
        let theta = self.model.modality(self.modality).resolved().joint_angles(&q[..self.n]);
        self.model.forward_into(&theta, &mut scratch.pose);
        let pose = &scratch.pose;
        if with_axes {
            for f in Finger::ALL {
                let first = f.joints()[0].index();
                for i in 0..f.joint_count() {
                    scratch.axes[first + i] = pose.joints[first + i].rotation * self.local_axes[f.index()][i];
                }
            }
        }
        for (out, prep) in scratch.points[..self.count].iter_mut().zip(&self.prepared) {
            let mut p = Vector3::zeros();
            for t in &prep.terms[..prep.nterms] {
                p += term_point(pose, t) * t.coef;
            }
            *out = p;
        }
    }

    /// Cost, residuals and (when asked) gradient and Gauss-Newton matrix at `x`.
    fn evaluate(&self, x: &State, with_derivatives: bool, scratch: &mut Work, e: &mut Eval) {
        self.points(&x.q, scratch, with_derivatives);
        let n = self.n;
        let nv = n + POSE;
        let s = x.log_scale.exp();
        let rt = x.rotation.to_rotation_matrix().matrix().transpose();
        if with_derivatives {
            for v in 0..nv {
                e.g[v] = 0.0;
                e.h[v][..nv].fill(0.0);
            }
        }
        let mut cost = 0.0;
        // Sums for the pose block: sum w, sum w p, sum w |p|^2, sum w p p^T, and the gradient's
        // sum w e, sum w p x e, sum w p.e.
        let (mut sw, mut sp, mut sp2, mut spp) = (0.0, Vector3::zeros(), 0.0, Matrix3::zeros());
        let (mut se, mut spxe, mut spe) = (Vector3::zeros(), Vector3::zeros(), 0.0);
        for i in 0..self.count {
            let p = scratch.points[i];
            let r = p * s - rt * (scratch.targets[i] - x.translation);
            e.residuals[i] = r;
            let w = self.weights[i];
            if w == 0.0 {
                continue;
            }
            cost += w * r.norm_squared();
            sw += w;
            sp += p * w;
            sp2 += w * p.norm_squared();
            if !with_derivatives {
                continue;
            }
            spp += p * p.transpose() * w;
            se += r * w;
            spxe += p.cross(&r) * w;
            spe += w * p.dot(&r);
            // dp/dq columns of the coordinates that move this point, times s.
            let prep = &self.prepared[i];
            let mut u = [Vector3::zeros(); MAX_LINKS];
            for l in &prep.links[..prep.nlinks] {
                let t = &prep.terms[l.term as usize];
                let first = t.finger.joints()[0].index();
                let j = first + l.joint as usize;
                let centre = scratch.pose.joints[j].translation.vector;
                let at = term_point(&scratch.pose, t);
                u[l.slot as usize] += scratch.axes[j].cross(&(at - centre)) * (l.factor * s);
            }
            for a in 0..prep.ncols {
                let ca = prep.cols[a];
                let ua = u[a];
                e.g[ca] += w * ua.dot(&r);
                for b in 0..prep.ncols {
                    e.h[ca][prep.cols[b]] += w * ua.dot(&u[b]);
                }
                // Against the pose: -s (U x p) for the rotation, U for the translation, s U.p
                // for the log scale.
                let rot = ua.cross(&p) * (-s * w);
                for k in 0..3 {
                    e.h[ca][n + k] += rot[k];
                    e.h[ca][n + 3 + k] += w * ua[k];
                }
                e.h[ca][n + 6] += w * s * ua.dot(&p);
            }
        }
        e.cost = 0.5 * cost;
        e.size2 = if sw > 0.0 { sp2 / sw } else { 0.0 };
        if !with_derivatives {
            return;
        }
        // Pose block: rotation s^2 (|p|^2 I - p p^T), rotation-translation s [P]x, translation
        // W I, translation-scale s P, scale s^2 |p|^2 (rotation-scale is zero).
        let rr = (Matrix3::identity() * sp2 - spp) * (s * s);
        let cross = skew(&sp) * s;
        for a in 0..3 {
            for b in 0..3 {
                e.h[n + a][n + b] = rr[(a, b)];
                e.h[n + a][n + 3 + b] = cross[(a, b)];
                e.h[n + 3 + b][n + a] = cross[(a, b)];
            }
            e.h[n + 3 + a][n + 3 + a] = sw;
            e.h[n + 3 + a][n + 6] = s * sp[a];
            e.h[n + 6][n + 3 + a] = s * sp[a];
            e.g[n + a] = s * spxe[a];
            e.g[n + 3 + a] = se[a];
        }
        e.h[n + 6][n + 6] = s * s * sp2;
        e.g[n + 6] = s * spe;
        // Mirror the coordinate-pose blocks.
        for c in 0..n {
            for k in n..nv {
                e.h[k][c] = e.h[c][k];
            }
        }
    }

    /// The Umeyama similarity of the palm landmarks at the extended pose (`q = 0` clamped into
    /// the bounds); all weighted landmarks when fewer than three palm ones have weight.
    fn cold_start(&self, scratch: &mut Work) -> State {
        let mut q = [0.0; N];
        for k in 0..self.n {
            q[k] = 0.0f64.clamp(self.lower[k], self.upper[k]);
        }
        self.points(&q, scratch, false);
        let palm_count = (0..self.count)
            .filter(|&i| self.prepared[i].palm && self.weights[i] > 0.0)
            .count();
        let use_all = palm_count < 3;
        let pick = |i: usize| self.weights[i] > 0.0 && (use_all || self.prepared[i].palm);
        let (r, t, s) = umeyama(
            &scratch.points[..self.count],
            &scratch.targets[..self.count],
            &self.weights[..self.count],
            pick,
        );
        State {
            q,
            rotation: UnitQuaternion::from_rotation_matrix(&r),
            translation: t,
            log_scale: s.ln(),
        }
    }

    /// Bounded Levenberg-Marquardt from `x` until converged or out of iterations (the pose held
    /// fixed unless `pose_free`); leaves the final point in `x`. Returns the iterations used, whether it converged and the final cost.
    fn descend(&self, x: &mut State, o: &FitOptions, pose_free: bool, scratch: &mut Scratch) -> (u32, bool, f64) {
        let n = self.n;
        let nv = n + POSE;
        let Scratch { work, evals, a, b } = scratch;
        let (first, second) = evals.split_at_mut(1);
        let (mut cur, mut trial) = (&mut first[0], &mut second[0]);
        self.evaluate(x, true, work, cur);
        let mut mu = 1e-4;
        let mut nu = 2.0;
        let mut used = 0;
        let mut converged = false;
        while used < o.max_iterations {
            if !cur.cost.is_finite() {
                break;
            }
            if self.rms(cur.cost) < o.residual_tolerance {
                converged = true;
                break;
            }
            used += 1;
            // Coordinates on a bound whose gradient pushes outwards stay fixed this step.
            let mut active = [0usize; NV];
            let mut na = 0;
            for v in 0..nv {
                let fixed = if v < n {
                    (x.q[v] <= self.lower[v] && cur.g[v] > 0.0) || (x.q[v] >= self.upper[v] && cur.g[v] < 0.0)
                } else {
                    !pose_free
                };
                if !fixed {
                    active[na] = v;
                    na += 1;
                }
            }
            let scale = (0..na).map(|i| cur.h[active[i]][active[i]]).fold(0.0f64, f64::max);
            let floor = 1e-12 * scale.max(1e-30);
            for i in 0..na {
                let vi = active[i];
                for k in 0..na {
                    a[i][k] = cur.h[vi][active[k]];
                }
                // Marquardt's scaling: damping in proportion to each unknown's own curvature.
                a[i][i] += mu * cur.h[vi][vi].max(floor) + floor;
                b[i] = -cur.g[vi];
            }
            if !cholesky_solve(a, b, na) {
                mu *= 10.0;
                if mu > 1e12 {
                    break;
                }
                continue;
            }
            let mut step = [0.0; NV];
            let mut xn = *x;
            for i in 0..na {
                step[active[i]] = b[i];
            }
            for v in 0..n {
                xn.q[v] = (x.q[v] + step[v]).clamp(self.lower[v], self.upper[v]);
                step[v] = xn.q[v] - x.q[v];
            }
            let dw = Vector3::new(step[n], step[n + 1], step[n + 2]);
            let dt = Vector3::new(step[n + 3], step[n + 4], step[n + 5]);
            xn.rotation =
                UnitQuaternion::new_normalize((x.rotation * UnitQuaternion::from_scaled_axis(dw)).into_inner());
            xn.translation = x.translation + x.rotation * dt;
            xn.log_scale = x.log_scale + step[n + 6];
            // Gain ratio of the step actually taken (after clamping) against the Gauss-Newton model.
            let mut predicted = 0.0;
            for i in 0..nv {
                let hs: f64 = (0..nv).map(|k| cur.h[i][k] * step[k]).sum();
                predicted -= cur.g[i] * step[i] + 0.5 * step[i] * hs;
            }
            let size = (cur.size2.sqrt() * x.log_scale.exp()).max(1e-300);
            let small = (0..n).map(|v| step[v].abs()).fold(0.0f64, f64::max) < o.step_tolerance
                && dw.amax() < o.step_tolerance
                && dt.amax() < o.step_tolerance * size
                && step[n + 6].abs() < o.step_tolerance;
            self.evaluate(&xn, true, work, trial);
            let actual = cur.cost - trial.cost;
            if actual > 0.0 {
                let rho = if predicted > 0.0 { actual / predicted } else { 0.0 };
                let relative = actual / cur.cost;
                *x = xn;
                std::mem::swap(&mut cur, &mut trial);
                mu *= if rho > 0.75 {
                    1.0 / 3.0
                } else {
                    (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0)
                };
                mu = mu.max(1e-12);
                nu = 2.0;
                if relative < o.cost_tolerance || small {
                    converged = true;
                    break;
                }
            } else {
                // No decrease: a minimum to rounding when the model promised next to nothing (a
                // clamped step can promise less than nothing: then only more damping helps).
                if small || (0.0..=o.cost_tolerance * cur.cost).contains(&predicted) {
                    converged = true;
                    break;
                }
                mu *= nu;
                nu *= 2.0;
                if mu > 1e12 {
                    converged = true;
                    break;
                }
            }
        }
        (used, converged, cur.cost)
    }

    fn answer(&self, x: &State, scratch: &mut Scratch, iterations: u32, converged: bool, cold: bool) -> LandmarkFit {
        let e = &mut scratch.evals[0];
        self.evaluate(x, false, &mut scratch.work, e);
        let mut residuals = [0.0; MAX_LANDMARKS];
        for (out, r) in residuals[..self.count].iter_mut().zip(&e.residuals) {
            *out = r.norm();
        }
        let rms = self.rms(e.cost);
        let (mut at_lower, mut at_upper) = (0u32, 0u32);
        for k in 0..self.n {
            if x.q[k] <= self.lower[k] {
                at_lower |= 1 << k;
            }
            if x.q[k] >= self.upper[k] {
                at_upper |= 1 << k;
            }
        }
        LandmarkFit {
            q: x.q,
            len: self.n,
            theta: self
                .model
                .modality(self.modality)
                .resolved()
                .joint_angles(&x.q[..self.n]),
            rotation: x.rotation.to_rotation_matrix(),
            translation: x.translation,
            scale: x.log_scale.exp(),
            rms_residual: rms,
            residuals,
            count: self.count,
            iterations,
            converged,
            cold_start: cold,
            at_lower,
            at_upper,
        }
    }
}

#[inline]
fn term_point(pose: &HandPose, t: &Term) -> Vector3<f64> {
    if t.depth >= t.finger.joint_count() {
        pose.tips[t.finger.index()].translation.vector
    } else {
        pose.joints[t.finger.joints()[0].index() + t.depth].translation.vector
    }
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The weighted similarity `y = s R p + t` closest to the picked pairs (Umeyama 1991); the
/// identity rotation, unit scale and the centroid offset when the points are degenerate.
fn umeyama(
    p: &[Vector3<f64>],
    y: &[Vector3<f64>],
    w: &[f64],
    pick: impl Fn(usize) -> bool,
) -> (Rotation3<f64>, Vector3<f64>, f64) {
    let (mut sw, mut mp, mut my) = (0.0, Vector3::zeros(), Vector3::zeros());
    for i in 0..p.len() {
        if pick(i) {
            sw += w[i];
            mp += p[i] * w[i];
            my += y[i] * w[i];
        }
    }
    if sw <= 0.0 {
        return (Rotation3::identity(), Vector3::zeros(), 1.0);
    }
    mp /= sw;
    my /= sw;
    let (mut cov, mut var) = (Matrix3::zeros(), 0.0);
    for i in 0..p.len() {
        if pick(i) {
            let (dp, dy) = (p[i] - mp, y[i] - my);
            cov += dy * dp.transpose() * w[i];
            var += w[i] * dp.norm_squared();
        }
    }
    cov /= sw;
    var /= sw;
    let fallback = (Rotation3::identity(), my - mp, 1.0);
    let svd = cov.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return fallback;
    };
    let d = svd.singular_values;
    // Flip the axis of the smallest singular value when U V^T would be a reflection.
    let mut sign = Vector3::new(1.0, 1.0, 1.0);
    if (u * v_t).determinant() < 0.0 {
        let k = d.imin();
        sign[k] = -1.0;
    }
    let r = u * Matrix3::from_diagonal(&sign) * v_t;
    let s = d.dot(&sign) / var;
    if !(var > 1e-300 && s.is_finite() && s > 0.0 && r.iter().all(|v| v.is_finite())) {
        return fallback;
    }
    let r = Rotation3::from_matrix_unchecked(r);
    (r, my - r * mp * s, s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::model::Side;
    use proptest::prelude::*;

    /// splitmix64 with Box-Muller normals.
    struct Rng(u64);

    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        fn unit(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
        }

        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.unit()
        }

        fn normal(&mut self) -> f64 {
            let u = self.unit().max(1e-300);
            let v = self.unit();
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }

        fn normal3(&mut self) -> Vector3<f64> {
            Vector3::new(self.normal(), self.normal(), self.normal())
        }

        fn rotation(&mut self) -> Rotation3<f64> {
            let q = nalgebra::Quaternion::new(self.normal(), self.normal(), self.normal(), self.normal());
            UnitQuaternion::from_quaternion(q).to_rotation_matrix()
        }
    }

    /// A known answer: coordinates, wrist pose and scale.
    #[derive(Debug, Clone, Copy)]
    struct Truth {
        q: [f64; N],
        rotation: Rotation3<f64>,
        translation: Vector3<f64>,
        scale: f64,
    }

    impl Truth {
        /// Coordinates uniform over the middle `span` of each effective range, any rotation,
        /// translation within 0.5 m, scale 0.8-1.25.
        fn random(model: &HandModel, modality: Modality, span: f64, rng: &mut Rng) -> Truth {
            let mut q = [0.0; N];
            for (v, b) in q.iter_mut().zip(model.modality(modality).bounds()) {
                let (lo, hi) = (b.lower.value, b.upper.value);
                let margin = 0.5 * (1.0 - span) * (hi - lo);
                *v = rng.uniform(lo + margin, hi - margin);
            }
            Truth {
                q,
                rotation: rng.rotation(),
                translation: Vector3::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)),
                scale: rng.uniform(0.8, 1.25),
            }
        }

        fn theta(&self, model: &HandModel, modality: Modality) -> JointAngles {
            let m = model.modality(modality);
            m.resolved().joint_angles(&self.q[..m.bounds().len()])
        }

        fn landmarks(&self, model: &HandModel, modality: Modality, layout: LandmarkLayout) -> Vec<Vector3<f64>> {
            let pose = model.forward(&self.theta(model, modality));
            layout.points(&pose)[..layout.count()]
                .iter()
                .map(|p| self.rotation * (p * self.scale) + self.translation)
                .collect()
        }

        /// This truth moved by about `size` (rad, and `size` x 0.1 m, and relative scale).
        fn start_near(&self, model: &HandModel, modality: Modality, size: f64, rng: &mut Rng) -> FitStart {
            let n = model.modality(modality).bounds().len();
            let mut q = self.q;
            for v in &mut q[..n] {
                *v += rng.uniform(-size, size);
            }
            FitStart {
                q,
                len: n,
                rotation: self.rotation * Rotation3::new(rng.normal3().normalize() * size),
                translation: self.translation + rng.normal3().normalize() * (0.1 * size),
                scale: self.scale * (1.0 + rng.uniform(-size, size)),
            }
        }

        fn q_error(&self, fit: &LandmarkFit) -> f64 {
            fit.q()
                .iter()
                .zip(&self.q)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        }
    }

    fn left_model() -> HandModel {
        HandModel::builder().side(Side::Left).build().unwrap()
    }

    #[test]
    fn layouts_follow_the_trackers_order() {
        assert_eq!(LandmarkLayout::MediaPipeHands.count(), 21);
        assert_eq!(LandmarkLayout::OpenXr.count(), 26);
        let mp = LandmarkLayout::MediaPipeHands.landmarks();
        assert_eq!(mp[0].point, ModelPoint::HandOrigin);
        // 1-4 thumb, then four per long finger: MCP, PIP, DIP, tip.
        let fingers = [
            Finger::Thumb,
            Finger::Index,
            Finger::Middle,
            Finger::Ring,
            Finger::Little,
        ];
        for (k, f) in fingers.iter().enumerate() {
            let base = 1 + 4 * k;
            assert_eq!(mp[base + 3].point, ModelPoint::Tip(*f), "{}", mp[base + 3].name);
            for i in 0..3 {
                let ModelPoint::Joint(j) = mp[base + i].point else {
                    panic!("{} is not a joint", mp[base + i].name)
                };
                assert_eq!(j.finger(), *f);
            }
        }
        assert_eq!(mp[5].point, ModelPoint::Joint(JointId::IndexMCP_FE));
        assert_eq!(mp[17].name, "PINKY_MCP");
        let xr = LandmarkLayout::OpenXr.landmarks();
        assert_eq!(xr[0].name, "PALM");
        assert_eq!(xr[1].point, ModelPoint::HandOrigin);
        assert_eq!(xr[2].point, ModelPoint::Joint(JointId::ThumbTMC_FE));
        assert_eq!(xr[5].point, ModelPoint::Tip(Finger::Thumb));
        for (k, f) in Finger::LONG.iter().enumerate() {
            let base = 6 + 5 * k;
            let joints = f.joints();
            assert_eq!(xr[base].point, ModelPoint::Joint(joints[0]), "{}", xr[base].name);
            assert_eq!(xr[base + 1].point, ModelPoint::Joint(joints[1]));
            assert_eq!(xr[base + 2].point, ModelPoint::Joint(joints[3]));
            assert_eq!(xr[base + 3].point, ModelPoint::Joint(joints[4]));
            assert_eq!(xr[base + 4].point, ModelPoint::Tip(*f));
        }
        assert_eq!(xr[25].name, "LITTLE_TIP");
    }

    /// The palm landmarks used by the cold start are the points only a CMC moves.
    #[test]
    fn palm_landmarks_are_the_wrist_cmc_and_mcp_points() {
        let model = HandModel::default_median_male();
        let f = LandmarkFitter::new(&model, Modality::Circular, LandmarkLayout::MediaPipeHands).unwrap();
        let palm: Vec<usize> = (0..21).filter(|&i| f.problem.prepared[i].palm).collect();
        assert_eq!(palm, [0, 1, 5, 9, 13, 17]);
        let f = LandmarkFitter::new(&model, Modality::Circular, LandmarkLayout::OpenXr).unwrap();
        let palm: Vec<usize> = (0..26).filter(|&i| f.problem.prepared[i].palm).collect();
        assert_eq!(palm, [0, 1, 2, 6, 7, 11, 12, 16, 17, 21, 22]);
    }

    #[test]
    fn solver_points_are_the_forward_kinematics() {
        let mut rng = Rng(1);
        for model in [HandModel::default_median_male(), left_model()] {
            for layout in LandmarkLayout::ALL {
                let mut f = LandmarkFitter::new(&model, Modality::Circular, layout).unwrap();
                for _ in 0..20 {
                    let t = Truth::random(&model, Modality::Circular, 1.0, &mut rng);
                    let expected = layout.points(&model.forward(&t.theta(&model, Modality::Circular)));
                    f.problem.points(&t.q, &mut f.scratch.work, false);
                    for i in 0..layout.count() {
                        assert!((f.scratch.work.points[i] - expected[i]).norm() < 1e-15);
                    }
                }
            }
        }
    }

    fn perturbed(x: &State, n: usize, v: usize, h: f64) -> State {
        let mut y = *x;
        if v < n {
            y.q[v] += h;
        } else if v < n + 3 {
            let mut d = Vector3::zeros();
            d[v - n] = h;
            y.rotation = x.rotation * UnitQuaternion::from_scaled_axis(d);
        } else if v < n + 6 {
            let mut d = Vector3::zeros();
            d[v - n - 3] = h;
            y.translation = x.translation + x.rotation * d;
        } else {
            y.log_scale += h;
        }
        y
    }

    /// The gradient against central differences of the cost (away from a solution), and the
    /// Gauss-Newton matrix against differences of the gradient at a solution (where it is the
    /// exact Hessian).
    #[test]
    fn derivatives_match_finite_differences() {
        let mut rng = Rng(2);
        for (model, modality, layout) in [
            (
                HandModel::default_median_male(),
                Modality::Circular,
                LandmarkLayout::MediaPipeHands,
            ),
            (left_model(), Modality::Prismatic, LandmarkLayout::OpenXr),
            (
                HandModel::default_median_male(),
                Modality::IndexExercise,
                LandmarkLayout::OpenXr,
            ),
        ] {
            let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
            let weights: Vec<f64> = (0..layout.count()).map(|i| 0.5 + (i % 3) as f64 * 0.5).collect();
            f.set_weights(&weights).unwrap();
            let n = f.problem.n;
            for case in 0..6 {
                let t = Truth::random(&model, modality, 0.8, &mut rng);
                let y = t.landmarks(&model, modality, layout);
                f.scratch.work.targets[..y.len()].copy_from_slice(&y);
                let mut x = State {
                    q: t.q,
                    rotation: UnitQuaternion::from_rotation_matrix(&t.rotation),
                    translation: t.translation,
                    log_scale: t.scale.ln(),
                };
                let exact = case % 2 == 1;
                if !exact {
                    for v in &mut x.q[..n] {
                        *v += rng.uniform(-0.1, 0.1);
                    }
                    x.translation += rng.normal3() * 0.01;
                }
                let p = &f.problem;
                let mut e = Eval::new();
                p.evaluate(&x, true, &mut f.scratch.work, &mut e);
                let mut other = Eval::new();
                for v in 0..n + POSE {
                    let h = 1e-6;
                    if !exact {
                        p.evaluate(&perturbed(&x, n, v, h), false, &mut f.scratch.work, &mut other);
                        let plus = other.cost;
                        p.evaluate(&perturbed(&x, n, v, -h), false, &mut f.scratch.work, &mut other);
                        let fd = (plus - other.cost) / (2.0 * h);
                        let tol = 1e-6 * (e.g[v].abs() + 1e-4);
                        assert!((fd - e.g[v]).abs() < tol, "{layout} gradient {v}: {} vs {fd}", e.g[v]);
                    } else {
                        let mut gp = [0.0; NV];
                        p.evaluate(&perturbed(&x, n, v, h), true, &mut f.scratch.work, &mut other);
                        gp[..n + POSE].copy_from_slice(&other.g[..n + POSE]);
                        p.evaluate(&perturbed(&x, n, v, -h), true, &mut f.scratch.work, &mut other);
                        for k in 0..n + POSE {
                            let fd = (gp[k] - other.g[k]) / (2.0 * h);
                            let tol = 1e-6 * (e.h[k][k].abs().sqrt() * e.h[v][v].abs().sqrt() + 1e-6);
                            assert!(
                                (fd - e.h[k][v]).abs() < tol,
                                "{layout} H[{k}][{v}]: {} vs {fd}",
                                e.h[k][v]
                            );
                        }
                    }
                }
            }
        }
    }

    /// Every model/modality/layout combination tested for recovery.
    fn cases() -> Vec<(HandModel, Modality, LandmarkLayout)> {
        let mut out = Vec::new();
        for model in [HandModel::default_median_male(), left_model()] {
            for modality in [Modality::Circular, Modality::Prismatic, Modality::IndexExercise] {
                for layout in LandmarkLayout::ALL {
                    out.push((model.clone(), modality, layout));
                }
            }
        }
        out
    }

    fn assert_recovered(fit: &LandmarkFit, t: &Truth, what: &str) {
        assert!(fit.converged, "{what}: not converged: {fit:?}");
        assert!(fit.rms_residual < 1e-9, "{what}: RMS {:.3e} m", fit.rms_residual);
        assert!(t.q_error(fit) < 1e-6, "{what}: q off by {:.3e} rad", t.q_error(fit));
        assert!(
            (fit.scale - t.scale).abs() < 1e-8 * t.scale,
            "{what}: scale {}",
            fit.scale
        );
        let angle = crate::kinematics::so3::log_rotation((fit.rotation.inverse() * t.rotation).matrix()).norm();
        assert!(angle < 1e-7, "{what}: rotation off by {angle:.3e} rad");
        assert!((fit.translation - t.translation).norm() < 1e-8, "{what}: translation");
        assert!(
            fit.residuals().iter().all(|r| *r < 1e-8),
            "{what}: {:?}",
            fit.residuals()
        );
    }

    #[test]
    fn warm_start_near_the_truth_recovers_it() {
        let mut rng = Rng(4);
        for (model, modality, layout) in cases() {
            let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
            for k in 0..12 {
                let t = Truth::random(&model, modality, 1.0, &mut rng);
                let y = t.landmarks(&model, modality, layout);
                let start = t.start_near(&model, modality, 0.05, &mut rng);
                let fit = f.fit(&y, Some(&start)).unwrap();
                let what = format!("{:?} {modality} {layout} case {k}", model.side());
                assert_recovered(&fit, &t, &what);
                assert!(!fit.cold_start, "{what}");
                let theta = t.theta(&model, modality);
                let worst = (0..JOINT_COUNT)
                    .map(|j| (fit.theta.0[j] - theta.0[j]).abs())
                    .fold(0.0, f64::max);
                assert!(worst < 1e-5, "{what}: a joint angle off by {worst}");
            }
        }
    }

    #[test]
    fn cold_start_recovers_typical_poses() {
        let mut rng = Rng(5);
        for (model, modality, layout) in cases() {
            let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
            for k in 0..8 {
                let t = Truth::random(&model, modality, 0.8, &mut rng);
                let y = t.landmarks(&model, modality, layout);
                let fit = f.fit(&y, None).unwrap();
                let what = format!("{:?} {modality} {layout} case {k}", model.side());
                assert_recovered(&fit, &t, &what);
                assert!(fit.cold_start, "{what}");
            }
        }
    }

    /// Frame by frame along a smooth 90 Hz motion, each warm-started from the previous answer.
    #[test]
    fn tracking_a_smooth_motion_stays_exact_and_cheap() {
        let model = HandModel::default_median_male();
        let (modality, layout) = (Modality::Circular, LandmarkLayout::MediaPipeHands);
        let bounds = model.modality(modality).bounds().to_vec();
        let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
        let mut prev: Option<FitStart> = None;
        for k in 0..90 {
            let time = k as f64 / 90.0;
            let mut q = [0.0; N];
            for (i, b) in bounds.iter().enumerate() {
                let w = std::f64::consts::TAU * (0.3 + 0.1 * i as f64);
                q[i] = b.centre() + 0.4 * (b.upper.value - b.lower.value) * (w * time + i as f64).sin();
            }
            let t = Truth {
                q,
                rotation: Rotation3::new(Vector3::new(0.3 * time, 1.0 - 0.5 * time, 0.2)),
                translation: Vector3::new(0.05 * time, 0.3, -0.4 + 0.02 * time),
                scale: 1.0,
            };
            let fit = f.fit(&t.landmarks(&model, modality, layout), prev.as_ref()).unwrap();
            let what = format!("frame {k}");
            assert_recovered(&fit, &t, &what);
            if k > 0 {
                assert!(
                    !fit.cold_start && fit.iterations <= 6,
                    "{what}: {} iterations",
                    fit.iterations
                );
            }
            prev = Some(fit.start());
        }
    }

    /// Gaussian noise of 2 mm (RMS length) per landmark: the fit's RMS residual is the part of
    /// the noise the model cannot absorb (about sqrt(1 - unknowns / equations) of it), never
    /// above the residual at the truth.
    #[test]
    fn noise_of_two_millimetres_leaves_a_residual_at_the_noise_level() {
        let mut rng = Rng(6);
        let noise = 0.002;
        for (modality, layout) in [
            (Modality::Circular, LandmarkLayout::MediaPipeHands),
            (Modality::Prismatic, LandmarkLayout::OpenXr),
        ] {
            let model = HandModel::default_median_male();
            let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
            let (mut sum, mut sum_truth, mut worst_q) = (0.0, 0.0, 0.0f64);
            let frames = 30;
            for k in 0..frames {
                let t = Truth::random(&model, modality, 0.8, &mut rng);
                let mut y = t.landmarks(&model, modality, layout);
                for v in &mut y {
                    *v += rng.normal3() * (noise / 3f64.sqrt());
                }
                let start = t.start_near(&model, modality, 0.02, &mut rng);
                let warm = f.fit(&y, Some(&start)).unwrap();
                let cold = f.fit(&y, None).unwrap();
                // The residual at the truth itself.
                let exact = t.landmarks(&model, modality, layout);
                let at_truth =
                    (y.iter().zip(&exact).map(|(a, b)| (a - b).norm_squared()).sum::<f64>() / y.len() as f64).sqrt();
                for fit in [&warm, &cold] {
                    assert!(fit.converged, "{layout} frame {k}");
                    assert!(
                        fit.rms_residual <= at_truth + 1e-12,
                        "{layout} frame {k}: {} > {at_truth}",
                        fit.rms_residual
                    );
                }
                assert!(
                    (warm.rms_residual - cold.rms_residual).abs() < 1e-9,
                    "{layout} frame {k}: two minima"
                );
                sum += warm.rms_residual;
                sum_truth += at_truth;
                worst_q = worst_q.max(t.q_error(&warm));
            }
            let (mean, mean_truth) = (sum / frames as f64, sum_truth / frames as f64);
            let unknowns = (model.modality(modality).bounds().len() + POSE) as f64;
            let expected = noise * (1.0 - unknowns / (3 * layout.count()) as f64).sqrt();
            assert!(
                (mean - expected).abs() < 0.15 * expected,
                "{layout}: mean RMS {mean:.5} m against about {expected:.5} m (at the truth {mean_truth:.5} m)"
            );
            assert!(worst_q < 0.25, "{layout}: a coordinate off by {worst_q} rad");
        }
    }

    /// A left hand is the right one mirrored: landmarks reflected through the tracker's x-y plane
    /// fit the left model at the same coordinates, and the wrong side leaves centimetres.
    #[test]
    fn a_mirrored_left_hand_fits_the_left_model() {
        let mut rng = Rng(7);
        let right = HandModel::default_median_male();
        let left = left_model();
        for layout in LandmarkLayout::ALL {
            let modality = Modality::Circular;
            let mut fl = LandmarkFitter::new(&left, modality, layout).unwrap();
            let mut fr = LandmarkFitter::new(&right, modality, layout).unwrap();
            for k in 0..6 {
                let t = Truth::random(&right, modality, 0.8, &mut rng);
                let mirror = Vector3::new(1.0, 1.0, -1.0);
                let y: Vec<Vector3<f64>> = t
                    .landmarks(&right, modality, layout)
                    .iter()
                    .map(|v| v.component_mul(&mirror))
                    .collect();
                let fit = fl.fit(&y, None).unwrap();
                assert!(fit.rms_residual < 1e-9, "{layout} case {k}: {}", fit.rms_residual);
                assert!(t.q_error(&fit) < 1e-6, "{layout} case {k}");
                assert!((fit.scale - t.scale).abs() < 1e-8);
                let wrong = fr.fit(&y, None).unwrap();
                assert!(
                    wrong.rms_residual > 2e-3,
                    "{layout} case {k}: the right model fits a left hand"
                );
            }
        }
    }

    #[test]
    fn invalid_input_names_the_landmark() {
        let model = HandModel::default_median_male();
        let mut rng = Rng(8);
        let mut f = LandmarkFitter::new(&model, Modality::Circular, LandmarkLayout::MediaPipeHands).unwrap();
        let t = Truth::random(&model, Modality::Circular, 0.8, &mut rng);
        let y = t.landmarks(&model, Modality::Circular, LandmarkLayout::MediaPipeHands);
        assert_eq!(
            f.fit(&y[..20], None),
            Err(LandmarkError::WrongCount {
                layout: LandmarkLayout::MediaPipeHands,
                expected: 21,
                got: 20
            })
        );
        let mut bad = y.clone();
        bad[7].y = f64::NAN;
        let err = f.fit(&bad, None).unwrap_err();
        assert_eq!(
            err,
            LandmarkError::NonFinite {
                index: 7,
                name: "INDEX_FINGER_DIP"
            }
        );
        assert_eq!(err.to_string(), "landmark 7 (INDEX_FINGER_DIP): not finite");
        bad[7] = y[7];
        bad[20].z = f64::NEG_INFINITY;
        assert_eq!(
            f.fit(&bad, None),
            Err(LandmarkError::NonFinite {
                index: 20,
                name: "PINKY_TIP"
            })
        );
        bad[20] = Vector3::new(0.0, 2e3, 0.0);
        assert_eq!(
            f.fit(&bad, None),
            Err(LandmarkError::TooFar {
                index: 20,
                name: "PINKY_TIP"
            })
        );
        // Starts.
        let good = f.fit(&y, None).unwrap().start();
        let mut s = good;
        s.len = 8;
        assert!(matches!(
            f.fit(&y, Some(&s)),
            Err(LandmarkError::StartLength {
                expected: 9,
                got: 8,
                ..
            })
        ));
        let mut s = good;
        s.q[3] = f64::NAN;
        assert_eq!(f.fit(&y, Some(&s)), Err(LandmarkError::BadStart { field: "q" }));
        let mut s = good;
        s.scale = 0.0;
        assert_eq!(f.fit(&y, Some(&s)), Err(LandmarkError::BadStart { field: "scale" }));
        let mut s = good;
        s.rotation = Rotation3::from_matrix_unchecked(Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)));
        assert_eq!(f.fit(&y, Some(&s)), Err(LandmarkError::BadStart { field: "rotation" }));
        let mut s = good;
        s.translation.x = f64::INFINITY;
        assert_eq!(
            f.fit(&y, Some(&s)),
            Err(LandmarkError::BadStart { field: "translation" })
        );
        // Weights and options.
        assert!(matches!(
            f.set_weights(&[1.0; 26]),
            Err(LandmarkError::WrongWeightCount {
                expected: 21,
                got: 26,
                ..
            })
        ));
        let mut w = [1.0; 21];
        w[4] = -1.0;
        assert_eq!(
            f.set_weights(&w),
            Err(LandmarkError::BadWeight {
                index: 4,
                name: "THUMB_TIP",
                value: -1.0
            })
        );
        let mut w = [0.0; 21];
        w[0] = 1.0;
        w[5] = 1.0;
        assert_eq!(f.set_weights(&w), Err(LandmarkError::TooFewWeighted { got: 2 }));
        assert!(matches!(
            f.set_options(FitOptions {
                cost_tolerance: f64::NAN,
                ..FitOptions::default()
            }),
            Err(LandmarkError::BadOption {
                field: "cost_tolerance",
                ..
            })
        ));
        assert!(matches!(
            f.set_options(FitOptions {
                max_iterations: 0,
                ..FitOptions::default()
            }),
            Err(LandmarkError::BadOption {
                field: "max_iterations",
                ..
            })
        ));
        // A failed call changes nothing.
        assert_eq!(f.weights(), &[1.0; 21]);
        assert_eq!(f.options(), &FitOptions::default());
        // A modality frozen outside the patient's safe range has no pose to fit.
        let contracted = HandModel::builder()
            .safe_limits(JointId::IndexMCP_FE, Some((0.5, 1.0)))
            .build()
            .unwrap();
        assert!(matches!(
            LandmarkFitter::new(&contracted, Modality::MiddleExercise, LandmarkLayout::OpenXr),
            Err(LandmarkError::FrozenOutsideSafe(_))
        ));
    }

    /// A weight-0 landmark does not pull the fit; its residual is still reported.
    #[test]
    fn a_weightless_landmark_is_left_out() {
        let model = HandModel::default_median_male();
        let mut rng = Rng(9);
        let layout = LandmarkLayout::OpenXr;
        let mut f = LandmarkFitter::new(&model, Modality::Circular, layout).unwrap();
        let mut w = [1.0; 26];
        w[10] = 0.0;
        f.set_weights(&w).unwrap();
        let t = Truth::random(&model, Modality::Circular, 0.8, &mut rng);
        let mut y = t.landmarks(&model, Modality::Circular, layout);
        y[10] += Vector3::new(0.0, 0.05, 0.0);
        let fit = f.fit(&y, None).unwrap();
        assert!(fit.rms_residual < 1e-9, "{}", fit.rms_residual);
        assert!((fit.residuals[10] - 0.05).abs() < 1e-9, "{}", fit.residuals[10]);
        assert!(t.q_error(&fit) < 1e-6);
    }

    /// A warm start from a lost track (another hand pose entirely) can end in a wrong minimum;
    /// above `restart_rms` the fit retries cold and keeps the better answer.
    #[test]
    fn a_lost_track_is_retried_cold() {
        let model = HandModel::default_median_male();
        let mut rng = Rng(10);
        let (modality, layout) = (Modality::Circular, LandmarkLayout::MediaPipeHands);
        let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
        let no_retry = FitOptions {
            restart_rms: f64::INFINITY,
            ..FitOptions::default()
        };
        let mut lost = 0;
        for _ in 0..40 {
            let t = Truth::random(&model, modality, 1.0, &mut rng);
            let y = t.landmarks(&model, modality, layout);
            let elsewhere = Truth::random(&model, modality, 1.0, &mut rng).start_near(&model, modality, 0.0, &mut rng);
            f.set_options(no_retry).unwrap();
            let stuck = f.fit(&y, Some(&elsewhere)).unwrap();
            assert!(!stuck.cold_start);
            if stuck.rms_residual <= FitOptions::default().restart_rms {
                continue;
            }
            lost += 1;
            f.set_options(FitOptions::default()).unwrap();
            let fit = f.fit(&y, Some(&elsewhere)).unwrap();
            assert!(fit.cold_start);
            assert!(fit.iterations > stuck.iterations);
            assert_recovered(&fit, &t, "retried");
        }
        assert!(lost > 0, "no start was bad enough to test the retry");
    }

    #[test]
    fn bounds_hold_and_are_reported() {
        let model = HandModel::default_median_male();
        let mut rng = Rng(11);
        let (modality, layout) = (Modality::Circular, LandmarkLayout::MediaPipeHands);
        let m = model.modality(modality);
        let thumb_mcp = m.resolved().coordinate_index(JointId::ThumbMCP).unwrap();
        let little_cmc = m.resolved().coordinate_index(JointId::LittleCMC).unwrap();
        let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
        let mut t = Truth::random(&model, modality, 0.8, &mut rng);
        t.q[thumb_mcp] = m.bounds()[thumb_mcp].lower.value;
        t.q[little_cmc] = m.bounds()[little_cmc].upper.value;
        let fit = f.fit(&t.landmarks(&model, modality, layout), None).unwrap();
        assert_recovered(&fit, &t, "on bounds");
        assert_eq!(fit.at_lower, 1 << thumb_mcp);
        assert_eq!(fit.at_upper, 1 << little_cmc);
        // Landmarks of a pose beyond the bounds: the answer stays inside them.
        let mut beyond = t;
        beyond.q[thumb_mcp] -= 0.3;
        let theta = m.resolved().joint_angles(&beyond.q[..m.bounds().len()]);
        let pose = model.forward(&theta);
        let y: Vec<Vector3<f64>> = layout.points(&pose)[..21]
            .iter()
            .map(|p| beyond.rotation * (p * beyond.scale) + beyond.translation)
            .collect();
        let fit = f.fit(&y, None).unwrap();
        assert!(m.check(fit.q()).is_ok());
        assert!(fit.rms_residual > 1e-4);
    }

    #[test]
    fn fitted_landmarks_reproduce_the_input() {
        let model = left_model();
        let mut rng = Rng(12);
        for layout in LandmarkLayout::ALL {
            let mut f = LandmarkFitter::new(&model, Modality::Prismatic, layout).unwrap();
            let t = Truth::random(&model, Modality::Prismatic, 0.8, &mut rng);
            let y = t.landmarks(&model, Modality::Prismatic, layout);
            let fit = f.fit(&y, None).unwrap();
            let back = f.fitted_landmarks(&fit);
            for (i, (a, b)) in back.iter().zip(&y).enumerate() {
                assert!((a - b).norm() < 1e-9, "{layout} landmark {i}");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        /// Landmarks made by the model at any coordinates, wrist pose and scale come back from a
        /// cold start.
        #[test]
        fn round_trip_from_a_cold_start(
            fractions in proptest::collection::vec(0.1f64..0.9, 9),
            axis in (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0),
            angle in 0.0f64..std::f64::consts::PI,
            translation in (-0.5f64..0.5, -0.5f64..0.5, -0.5f64..0.5),
            scale in 0.8f64..1.25,
            left in proptest::bool::ANY,
            openxr in proptest::bool::ANY,
        ) {
            let a = Vector3::new(axis.0, axis.1, axis.2);
            prop_assume!(a.norm() > 1e-3);
            let model = if left { left_model() } else { HandModel::default_median_male() };
            let layout = if openxr { LandmarkLayout::OpenXr } else { LandmarkLayout::MediaPipeHands };
            let modality = Modality::Circular;
            let mut q = [0.0; N];
            for ((v, b), t) in q.iter_mut().zip(model.modality(modality).bounds()).zip(&fractions) {
                *v = b.lower.value + t * (b.upper.value - b.lower.value);
            }
            let truth = Truth {
                q,
                rotation: Rotation3::new(a.normalize() * angle),
                translation: Vector3::new(translation.0, translation.1, translation.2),
                scale,
            };
            let mut f = LandmarkFitter::new(&model, modality, layout).unwrap();
            let fit = f.fit(&truth.landmarks(&model, modality, layout), None).unwrap();
            prop_assert!(fit.rms_residual < 1e-9, "RMS {}", fit.rms_residual);
            prop_assert!(truth.q_error(&fit) < 1e-6, "q off by {}", truth.q_error(&fit));
            prop_assert!((fit.scale - scale).abs() < 1e-8);
        }
    }
}

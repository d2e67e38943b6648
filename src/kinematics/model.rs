//! The personalised hand model: geometry of five chains in the hand (Wrist) frame, limits and
//! the resolved couplings of every modality. Immutable once built; share it by reference or `Arc`.

use std::fmt;
use std::str::FromStr;

use nalgebra::{Rotation3, Translation3, Vector3};

use super::chain::{Chain, Frame, MAX_CHAIN};
use super::coupling::{CouplingError, CouplingSet, Modality, ResolvedCoupling};
use super::defaults;
use super::dh::{chain_from_dh, table5_links};
use super::joint::{Finger, JOINT_COUNT, JointAngles, JointId, UnknownName};
use super::rom::{
    CoordinateBounds, JointLimits, RomError, RomViolation, check_coordinates, effective_bounds, frozen_outside_safe,
};

/// Which hand. The seed model is a right hand; a left hand is its mirror image through the hand
/// frame's sagittal plane (normal = the radio-ulnar z axis of the Wrist frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    Right,
    Left,
}

impl Side {
    pub const ALL: [Side; 2] = [Side::Right, Side::Left];

    /// `"right"` or `"left"`: the name in stored JSON, the store's columns, URDF and reports.
    pub const fn as_str(self) -> &'static str {
        match self {
            Side::Right => "right",
            Side::Left => "left",
        }
    }
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The inverse of [`Side::as_str`], exactly (`"right"` or `"left"`, nothing else).
impl FromStr for Side {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Side, UnknownName> {
        Side::ALL
            .into_iter()
            .find(|side| side.as_str() == s)
            .ok_or_else(|| UnknownName(s.to_owned()))
    }
}

/// Normal of the mirror plane between a right and a left hand, in the hand frame.
pub const SAGITTAL_NORMAL: Vector3<f64> = Vector3::new(0.0, 0.0, 1.0);

/// A long finger's Table 4 parameters: joint-to-joint lengths L1..L4 (m), inclinations
/// beta1..beta4 (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerGeometry {
    pub lengths: [f64; 4],
    pub betas: [f64; 4],
}

/// Thumb geometry in the seed URDF's trapezium frame: offsets TMC_FE->TMC_AA, TMC_AA->MCP and
/// MCP->IP (m), and the distal segment IP->tip (m) along the MCP->IP direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThumbGeometry {
    pub offsets: [Vector3<f64>; 3],
    pub distal: f64,
}

impl ThumbGeometry {
    /// Metacarpal, proximal (MCP->IP) and distal (IP->tip) lengths, the metacarpal measured as
    /// `rules` define it: TMC_FE->MCP ([`GeometryRules::V2`]) or TMC_AA->MCP ([`GeometryRules::V1`]).
    pub fn segment_lengths(&self, rules: GeometryRules) -> [f64; 3] {
        let metacarpal = match rules {
            GeometryRules::V1 => self.offsets[1].norm(),
            GeometryRules::V2 => (self.offsets[0] + self.offsets[1]).norm(),
        };
        [metacarpal, self.offsets[2].norm(), self.distal]
    }
}

/// The rules by which a model's parameters become geometry. A stored model version keeps the
/// rules it was made with, so that its forward kinematics never changes; new models use
/// [`GeometryRules::CURRENT`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GeometryRules {
    /// The first rules: a long finger's base frame was turned by the model's own beta1, which
    /// cancelled the metacarpal's -beta1 (beta1 moved nothing); the thumb metacarpal length ran
    /// from TMC_AA to the MCP, and the TMC_FE -> TMC_AA offset scaled with it.
    V1,
    /// DESIGN.md section 3: the base frame's orientation is the default model's (built with the
    /// default beta1), so a model's beta1 turns the metacarpal about the base z axis by
    /// (default beta1 - beta1); the thumb metacarpal length runs from the TMC_FE axis point to
    /// the MCP centre, the TMC_FE -> TMC_AA offset is the URDF's x palm scale, and the
    /// TMC_AA -> MCP leg keeps the URDF direction with its length solved to match.
    V2,
}

impl GeometryRules {
    /// What new models are built with.
    pub const CURRENT: GeometryRules = GeometryRules::V2;

    /// The number recorded with a stored version (1, 2, ...).
    pub fn number(self) -> u32 {
        match self {
            GeometryRules::V1 => 1,
            GeometryRules::V2 => 2,
        }
    }

    /// The rules of a recorded number; `None` for a number this build does not know.
    pub fn from_number(n: u32) -> Option<GeometryRules> {
        match n {
            1 => Some(GeometryRules::V1),
            2 => Some(GeometryRules::V2),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("{field} = {value} m: a length must be finite and positive")]
    BadLength { field: String, value: f64 },
    #[error("{field} = {value} rad: an inclination must be finite and within +/- pi/2")]
    BadAngle { field: String, value: f64 },
    #[error("{field} = {value}: a scale must be finite and positive")]
    BadScale { field: String, value: f64 },
    #[error("axis of {joint}: components must be finite")]
    AxisNotFinite { joint: JointId },
    #[error("axis of {joint}: norm {norm} is not within 1e-3 of 1")]
    NonUnitAxis { joint: JointId, norm: f64 },
    #[error(
        "axis of {joint} points against the joint's default axis (dot product {dot}); flexion must stay positive, flip its sign"
    )]
    AxisAgainstDefault { joint: JointId, dot: f64 },
    #[error("{field} of {joint}: [{lo}, {hi}] rad must be finite, ordered and within +/- pi")]
    BadLimits {
        field: &'static str,
        joint: JointId,
        lo: f64,
        hi: f64,
    },
    #[error(
        "thumb metacarpal {length} m: it runs from the TMC_FE axis point to the MCP centre and must be longer than the TMC_FE -> TMC_AA offset of this hand ({offset} m)"
    )]
    ThumbMetacarpalTooShort { length: f64, offset: f64 },
    #[error("{0} is the thumb: use the thumb geometry, not the long-finger parameters")]
    NotALongFinger(Finger),
    #[error("{modality} couplings: {source}")]
    Coupling { modality: Modality, source: CouplingError },
    #[error("{modality} range of motion: {source}")]
    Rom { modality: Modality, source: RomError },
}

/// A modality of one model: its couplings, resolution and effective coordinate bounds.
#[derive(Debug, Clone, PartialEq)]
pub struct ModalityModel {
    modality: Modality,
    set: CouplingSet,
    resolved: ResolvedCoupling,
    bounds: Vec<CoordinateBounds>,
    frozen_outside_safe: Option<RomViolation>,
}

/// `q` of the wrong length, or not finite.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CoordinateError {
    #[error("q has {got} values; modality {modality} has {expected} independent coordinates")]
    WrongLength {
        modality: Modality,
        expected: usize,
        got: usize,
    },
    #[error(transparent)]
    OutOfRange(#[from] RomViolation),
}

impl ModalityModel {
    pub fn modality(&self) -> Modality {
        self.modality
    }

    pub fn couplings(&self) -> &CouplingSet {
        &self.set
    }

    pub fn resolved(&self) -> &ResolvedCoupling {
        &self.resolved
    }

    pub fn coordinates(&self) -> &[JointId] {
        self.resolved.coordinates()
    }

    pub fn bounds(&self) -> &[CoordinateBounds] {
        &self.bounds
    }

    /// A joint this modality holds frozen outside the patient's safe limits (a contracture that
    /// keeps the joint from reaching the value the exercise holds it at). When there is one, no
    /// pose of the modality is inside the effective ROM, so IK and the workspace refuse it.
    pub fn frozen_outside_safe(&self) -> Option<&RomViolation> {
        self.frozen_outside_safe.as_ref()
    }

    /// Every joint's range implied by the coordinate bounds (a frozen joint: its value).
    pub fn joint_range(&self, joint: JointId) -> (f64, f64) {
        let m = self.resolved.map(joint);
        match m.coordinate {
            None => (m.b, m.b),
            Some(c) => {
                let (x, y) = (
                    m.a * self.bounds[c].lower.value + m.b,
                    m.a * self.bounds[c].upper.value + m.b,
                );
                (x.min(y), x.max(y))
            }
        }
    }

    /// The centre of the effective range of every coordinate.
    pub fn centre(&self) -> Vec<f64> {
        self.bounds.iter().map(CoordinateBounds::centre).collect()
    }

    /// Checks length, finiteness and the effective bounds of `q`.
    pub fn check(&self, q: &[f64]) -> Result<(), CoordinateError> {
        if q.len() != self.bounds.len() {
            return Err(CoordinateError::WrongLength {
                modality: self.modality,
                expected: self.bounds.len(),
                got: q.len(),
            });
        }
        check_coordinates(&self.bounds, q)?;
        Ok(())
    }

    /// Clamps every coordinate into its effective bounds (NaN goes to the lower bound).
    pub fn clamp(&self, q: &mut [f64]) {
        for (v, b) in q.iter_mut().zip(&self.bounds) {
            *v = if v.is_nan() {
                b.lower.value
            } else {
                v.clamp(b.lower.value, b.upper.value)
            };
        }
    }

    /// `theta = A q + b` after checking `q`.
    pub fn joint_angles(&self, q: &[f64]) -> Result<JointAngles, CoordinateError> {
        self.check(q)?;
        Ok(self.resolved.joint_angles(q))
    }

    /// Bit `k` set when coordinate `k` moves a joint of `finger`.
    pub fn coordinates_of_finger(&self, finger: Finger) -> u32 {
        finger
            .joints()
            .iter()
            .filter_map(|j| self.resolved.map(*j).coordinate)
            .fold(0, |mask, c| mask | (1 << c))
    }
}

/// The hand model. Build it with [`HandModelBuilder`]; it never changes afterwards.
#[derive(Debug, Clone, PartialEq)]
pub struct HandModel {
    rules: GeometryRules,
    side: Side,
    fingers: [FingerGeometry; 4],
    thumb: ThumbGeometry,
    palm_scale: f64,
    axis_overrides: [Option<Vector3<f64>>; JOINT_COUNT],
    limits: JointLimits,
    chains: [Chain; 5],
    modalities: [ModalityModel; 5],
}

impl HandModel {
    /// The seed's median male right hand with the paper's presets.
    #[expect(
        clippy::expect_used,
        reason = "the default tables are compiled in, and the tests build the model from them"
    )]
    pub fn default_median_male() -> HandModel {
        HandModelBuilder::median_male()
            .build()
            .expect("the compiled default tables form a valid model")
    }

    pub fn builder() -> HandModelBuilder {
        HandModelBuilder::median_male()
    }

    /// A builder holding this model's parameters, to derive a new version from it.
    pub fn to_builder(&self) -> HandModelBuilder {
        HandModelBuilder {
            rules: self.rules,
            side: self.side,
            fingers: self.fingers,
            thumb: self.thumb,
            thumb_lengths: None,
            palm_scale: self.palm_scale,
            axis_overrides: self.axis_overrides,
            anatomical: self.limits.anatomical,
            safe: self.limits.safe,
            couplings: self.modalities.clone().map(|m| m.set),
        }
    }

    pub fn side(&self) -> Side {
        self.side
    }

    /// The rules this model was built with.
    pub fn geometry_rules(&self) -> GeometryRules {
        self.rules
    }

    /// Thumb metacarpal, proximal and distal lengths as this model's rules measure them.
    pub fn thumb_segment_lengths(&self) -> [f64; 3] {
        self.thumb.segment_lengths(self.rules)
    }

    pub fn finger_geometry(&self, finger: Finger) -> Option<&FingerGeometry> {
        self.fingers.get(finger.index()).filter(|_| finger != Finger::Thumb)
    }

    pub fn thumb_geometry(&self) -> &ThumbGeometry {
        &self.thumb
    }

    pub fn palm_scale(&self) -> f64 {
        self.palm_scale
    }

    /// The identified axis of a joint, in the joint's neutral frame, when one replaced the default.
    pub fn axis_override(&self, joint: JointId) -> Option<Vector3<f64>> {
        self.axis_overrides[joint.index()]
    }

    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }

    pub fn chain(&self, finger: Finger) -> &Chain {
        &self.chains[finger.index()]
    }

    pub fn modality(&self, modality: Modality) -> &ModalityModel {
        &self.modalities[modality.index()]
    }

    /// Checks full joint angles against the anatomical and safe limits.
    pub fn check_joint_angles(&self, theta: &JointAngles) -> Result<(), RomViolation> {
        self.limits.check(theta)
    }

    /// Clamps full joint angles into the anatomical and safe limits.
    pub fn clamp_joint_angles(&self, theta: &mut JointAngles) {
        for j in JointId::ALL {
            let (lo, hi) = self.limits.joint_range(j);
            let v = theta.get(j);
            theta.set(
                j,
                if v.is_nan() {
                    lo.value
                } else {
                    v.clamp(lo.value, hi.value)
                },
            );
        }
    }

    /// One chain's slice of the full joint angles.
    #[inline]
    pub(crate) fn chain_angles(theta: &JointAngles, finger: Finger) -> [f64; MAX_CHAIN] {
        theta.of_finger(finger)
    }
}

/// Validating builder for [`HandModel`]: every setter stores, `build` checks everything.
#[derive(Debug, Clone)]
pub struct HandModelBuilder {
    rules: GeometryRules,
    side: Side,
    fingers: [FingerGeometry; 4],
    thumb: ThumbGeometry,
    /// Requested thumb lengths, resolved by `build` (they depend on the rules and palm scale).
    thumb_lengths: Option<[f64; 3]>,
    palm_scale: f64,
    axis_overrides: [Option<Vector3<f64>>; JOINT_COUNT],
    anatomical: [(f64, f64); JOINT_COUNT],
    safe: [Option<(f64, f64)>; JOINT_COUNT],
    couplings: [CouplingSet; 5],
}

impl HandModelBuilder {
    /// The default tables: `default_fingers.csv`, `seed_urdf_joints.csv`, `joint_limits.csv`,
    /// `couplings.csv`.
    pub fn median_male() -> HandModelBuilder {
        let fingers = defaults::DEFAULT_FINGERS.map(|row| FingerGeometry {
            lengths: row.l_cm.map(|l| l / 100.0),
            betas: row.beta_deg.map(f64::to_radians),
        });
        let offset = |joint| Vector3::from(defaults::urdf_joint(joint).origin_xyz);
        let thumb = ThumbGeometry {
            offsets: [
                offset(JointId::ThumbTMC_AA),
                offset(JointId::ThumbMCP),
                offset(JointId::ThumbIP),
            ],
            distal: defaults::THUMB_DISTAL_CM / 100.0,
        };
        let anatomical =
            defaults::JOINT_LIMITS.map(|row| (row.anatomical_deg.0.to_radians(), row.anatomical_deg.1.to_radians()));
        HandModelBuilder {
            rules: GeometryRules::CURRENT,
            side: Side::Right,
            fingers,
            thumb,
            thumb_lengths: None,
            palm_scale: 1.0,
            axis_overrides: [None; JOINT_COUNT],
            anatomical,
            safe: [None; JOINT_COUNT],
            couplings: Modality::ALL.map(CouplingSet::preset),
        }
    }

    pub fn side(mut self, side: Side) -> Self {
        self.side = side;
        self
    }

    /// The rules to build by (default [`GeometryRules::CURRENT`]; a stored version's own rules
    /// when rebuilding it).
    pub fn geometry_rules(mut self, rules: GeometryRules) -> Self {
        self.rules = rules;
        self
    }

    /// L1..L4 of a long finger, metres.
    pub fn finger_lengths(mut self, finger: Finger, lengths: [f64; 4]) -> Result<Self, ModelError> {
        self.long_finger(finger)?.lengths = lengths;
        Ok(self)
    }

    /// beta1..beta4 of a long finger, radians.
    pub fn finger_betas(mut self, finger: Finger, betas: [f64; 4]) -> Result<Self, ModelError> {
        self.long_finger(finger)?.betas = betas;
        Ok(self)
    }

    fn long_finger(&mut self, finger: Finger) -> Result<&mut FingerGeometry, ModelError> {
        match finger {
            Finger::Thumb => Err(ModelError::NotALongFinger(finger)),
            f @ (Finger::Index | Finger::Middle | Finger::Ring | Finger::Little) => Ok(&mut self.fingers[f.index()]),
        }
    }

    /// Thumb metacarpal, proximal (MCP->IP) and distal (IP->tip) lengths, metres. How the
    /// metacarpal length places the joints depends on the rules ([`GeometryRules`]); `build`
    /// resolves it with the palm scale, and refuses a metacarpal not longer than the scaled
    /// TMC_FE -> TMC_AA offset ([`ModelError::ThumbMetacarpalTooShort`]). The proximal segment
    /// keeps the URDF direction.
    pub fn thumb_segment_lengths(mut self, lengths: [f64; 3]) -> Result<Self, ModelError> {
        for (name, v) in ["thumb metacarpal", "thumb proximal", "thumb distal"]
            .iter()
            .zip(lengths)
        {
            check_length(name, v)?;
        }
        self.thumb_lengths = Some(lengths);
        Ok(self)
    }

    /// Scales where the chains sit in the palm (CMC and trapezium origins), for scaled hands.
    pub fn palm_scale(mut self, scale: f64) -> Self {
        self.palm_scale = scale;
        self
    }

    /// Replaces a joint's axis with an identified one, given in the joint's neutral frame (the
    /// default axis of a long-finger joint is +z there). Validated by `build`.
    pub fn axis_override(mut self, joint: JointId, axis: [f64; 3]) -> Self {
        self.axis_overrides[joint.index()] = Some(Vector3::from(axis));
        self
    }

    pub fn clear_axis_override(mut self, joint: JointId) -> Self {
        self.axis_overrides[joint.index()] = None;
        self
    }

    pub fn anatomical_limits(mut self, joint: JointId, lo: f64, hi: f64) -> Self {
        self.anatomical[joint.index()] = (lo, hi);
        self
    }

    /// Patient safe limits set by the clinician (radians); `None` removes them.
    pub fn safe_limits(mut self, joint: JointId, limits: Option<(f64, f64)>) -> Self {
        self.safe[joint.index()] = limits;
        self
    }

    pub fn couplings(mut self, modality: Modality, set: CouplingSet) -> Self {
        self.couplings[modality.index()] = set;
        self
    }

    pub fn build(self) -> Result<HandModel, ModelError> {
        for (f, g) in Finger::LONG.iter().zip(&self.fingers) {
            for (i, &l) in g.lengths.iter().enumerate() {
                check_length(&format!("{f} L{}", i + 1), l)?;
            }
            for (i, &b) in g.betas.iter().enumerate() {
                if !(b.is_finite() && b.abs() <= std::f64::consts::FRAC_PI_2) {
                    return Err(ModelError::BadAngle {
                        field: format!("{f} beta{}", i + 1),
                        value: b,
                    });
                }
            }
        }
        if !(self.palm_scale.is_finite() && self.palm_scale > 0.0) {
            return Err(ModelError::BadScale {
                field: "palm_scale".into(),
                value: self.palm_scale,
            });
        }
        let thumb = match self.thumb_lengths {
            None => self.thumb,
            Some(lengths) => resolve_thumb(&self.thumb, lengths, self.rules, self.palm_scale)?,
        };
        for (i, o) in thumb.offsets.iter().enumerate() {
            check_length(&format!("thumb offset {}", i + 1), o.norm())?;
        }
        check_length("thumb distal", thumb.distal)?;
        for j in JointId::ALL {
            let (lo, hi) = self.anatomical[j.index()];
            check_limits("anatomical limits", j, lo, hi)?;
            if let Some((lo, hi)) = self.safe[j.index()] {
                check_limits("safe limits", j, lo, hi)?;
            }
        }

        let mut chains = Finger::ALL.map(|f| default_chain(f, &self.fingers, &thumb, self.palm_scale, self.rules));
        let mut axis_overrides = [None; JOINT_COUNT];
        for j in JointId::ALL {
            let Some(axis) = self.axis_overrides[j.index()] else {
                continue;
            };
            let unit = validate_axis(j, axis, default_local_axis(j))?;
            let chain = &mut chains[j.finger().index()];
            *chain = chain.with_local_axis(j.position_in_chain(), unit);
            axis_overrides[j.index()] = Some(unit);
        }
        if self.side == Side::Left {
            chains = chains.map(|c| c.mirrored(&SAGITTAL_NORMAL));
        }

        let limits = JointLimits {
            anatomical: self.anatomical,
            safe: self.safe,
        };
        let modality_model = |modality: Modality, set: CouplingSet| -> Result<ModalityModel, ModelError> {
            let resolved = set
                .resolve()
                .map_err(|source| ModelError::Coupling { modality, source })?;
            let bounds =
                effective_bounds(&resolved, &set, &limits).map_err(|source| ModelError::Rom { modality, source })?;
            let frozen_outside_safe = frozen_outside_safe(&resolved, &limits);
            Ok(ModalityModel {
                modality,
                set,
                resolved,
                bounds,
                frozen_outside_safe,
            })
        };
        // One per modality, in `Modality::ALL` order; the first error stops the build.
        let [m0, m1, m2, m3, m4] = Modality::ALL;
        let [s0, s1, s2, s3, s4] = self.couplings;
        let modalities = [
            modality_model(m0, s0)?,
            modality_model(m1, s1)?,
            modality_model(m2, s2)?,
            modality_model(m3, s3)?,
            modality_model(m4, s4)?,
        ];
        Ok(HandModel {
            rules: self.rules,
            side: self.side,
            fingers: self.fingers,
            thumb,
            palm_scale: self.palm_scale,
            axis_overrides,
            limits,
            chains,
            modalities,
        })
    }
}

/// The thumb offsets for requested lengths (see [`GeometryRules`]).
fn resolve_thumb(
    thumb: &ThumbGeometry,
    [metacarpal, proximal, distal]: [f64; 3],
    rules: GeometryRules,
    palm_scale: f64,
) -> Result<ThumbGeometry, ModelError> {
    let mut out = *thumb;
    match rules {
        GeometryRules::V1 => {
            // The inter-axis offset scaled with the TMC_AA -> MCP leg.
            let s = metacarpal / thumb.offsets[1].norm();
            out.offsets[0] *= s;
            out.offsets[1] *= s;
        }
        GeometryRules::V2 => {
            // |o + t u| = metacarpal for the scaled offset o and the leg's URDF direction u:
            // t = -(o.u) + sqrt((o.u)^2 - |o|^2 + metacarpal^2), positive iff metacarpal > |o|.
            let o = Vector3::from(defaults::urdf_joint(JointId::ThumbTMC_AA).origin_xyz) * palm_scale;
            // The setter checked that `metacarpal` is finite and positive.
            if metacarpal <= o.norm() {
                return Err(ModelError::ThumbMetacarpalTooShort {
                    length: metacarpal,
                    offset: o.norm(),
                });
            }
            let u = thumb.offsets[1].normalize();
            let ou = o.dot(&u);
            let t = -ou + (ou * ou - o.norm_squared() + metacarpal * metacarpal).sqrt();
            out.offsets[0] = o;
            out.offsets[1] = u * t;
        }
    }
    out.offsets[2] = thumb.offsets[2] * (proximal / thumb.offsets[2].norm());
    out.distal = distal;
    Ok(out)
}

fn check_length(field: &str, value: f64) -> Result<(), ModelError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ModelError::BadLength {
            field: field.to_owned(),
            value,
        })
    }
}

fn check_limits(field: &'static str, joint: JointId, lo: f64, hi: f64) -> Result<(), ModelError> {
    let pi = std::f64::consts::PI;
    if lo.is_finite() && hi.is_finite() && lo <= hi && lo >= -pi && hi <= pi {
        Ok(())
    } else {
        Err(ModelError::BadLimits { field, joint, lo, hi })
    }
}

fn validate_axis(joint: JointId, axis: Vector3<f64>, default: Vector3<f64>) -> Result<Vector3<f64>, ModelError> {
    if !axis.iter().all(|v| v.is_finite()) {
        return Err(ModelError::AxisNotFinite { joint });
    }
    let norm = axis.norm();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(ModelError::NonUnitAxis { joint, norm });
    }
    let unit = axis / norm;
    let dot = unit.dot(&default);
    if dot <= 0.0 {
        return Err(ModelError::AxisAgainstDefault { joint, dot });
    }
    Ok(unit)
}

/// The default axis of a joint in its neutral frame: +z for the DH chains, the URDF axis for the
/// thumb (whose joint frames keep the trapezium orientation).
pub fn default_local_axis(joint: JointId) -> Vector3<f64> {
    match joint.finger() {
        Finger::Thumb => Vector3::from(defaults::urdf_joint(joint).axis).normalize(),
        Finger::Index | Finger::Middle | Finger::Ring | Finger::Little => Vector3::z(),
    }
}

fn urdf_origin(row: &defaults::UrdfJointRow, palm_scale: f64) -> Frame {
    let [r, p, y] = row.origin_rpy;
    Frame::from_parts(
        Translation3::from(Vector3::from(row.origin_xyz) * palm_scale),
        Rotation3::from_euler_angles(r, p, y),
    )
}

/// The DH base of a long finger in the hand frame (DESIGN.md section 3): z along the URDF FE axis,
/// origin the point of the CMC axis line nearest the URDF MCP centre (both scaled by
/// `palm_scale`), x towards that centre rotated by `base_beta1` about z. The metacarpal leaves the
/// base at -beta1 (Table 5), so with `base_beta1` = the default beta1 a model's own beta1 turns
/// it by (default beta1 - beta1) from the URDF's MCP direction ([`GeometryRules::V2`]).
pub fn finger_base(finger: Finger, base_beta1: f64, palm_scale: f64) -> Frame {
    let cmc_row = defaults::urdf_joint(finger.joints()[0]);
    let mcp_row = defaults::urdf_joint(finger.joints()[1]);
    let cmc = urdf_origin(cmc_row, palm_scale);
    let axis = cmc.rotation * Vector3::from(cmc_row.axis).normalize();
    let mcp_centre = cmc * nalgebra::Point3::from(Vector3::from(mcp_row.origin_xyz) * palm_scale);
    let p_cmc = cmc.translation.vector;
    let origin = p_cmc + axis * axis.dot(&(mcp_centre.coords - p_cmc));
    let x0 = (mcp_centre.coords - origin).normalize();
    let y0 = axis.cross(&x0);
    let r0 = Rotation3::from_basis_unchecked(&[x0, y0, axis]);
    Frame::from_parts(
        Translation3::from(origin),
        r0 * Rotation3::from_axis_angle(&Vector3::z_axis(), base_beta1),
    )
}

/// The default model's beta1 of a long finger (`default_fingers.csv`), radians.
pub fn default_beta1(finger: Finger) -> f64 {
    defaults::DEFAULT_FINGERS[finger.index()].beta_deg[0].to_radians()
}

fn default_chain(
    finger: Finger,
    fingers: &[FingerGeometry; 4],
    thumb: &ThumbGeometry,
    palm_scale: f64,
    rules: GeometryRules,
) -> Chain {
    match finger {
        Finger::Thumb => thumb_chain(thumb, palm_scale),
        f @ (Finger::Index | Finger::Middle | Finger::Ring | Finger::Little) => {
            let g = &fingers[f.index()];
            let (links, tip) = table5_links(g.lengths, g.betas);
            let base_beta1 = match rules {
                GeometryRules::V1 => g.betas[0],
                GeometryRules::V2 => default_beta1(f),
            };
            chain_from_dh(&finger_base(f, base_beta1, palm_scale), &links, &tip)
        }
    }
}

/// The thumb from the seed URDF: trapezium frame, joint origins along the offsets, tip beyond IP.
fn thumb_chain(thumb: &ThumbGeometry, palm_scale: f64) -> Chain {
    let trapezium = urdf_origin(defaults::URDF_TRAPEZIUM, palm_scale);
    let rot = trapezium.rotation;
    let mut neutral = [trapezium; 4];
    let mut at = trapezium.translation.vector;
    for (i, o) in thumb.offsets.iter().enumerate() {
        at += rot * o;
        neutral[i + 1] = Frame::from_parts(Translation3::from(at), rot);
    }
    let tip = at + rot * thumb.offsets[2].normalize() * thumb.distal;
    let axes = Finger::Thumb.joints().iter().map(|j| default_local_axis(*j));
    let mut local = [Vector3::z(); 4];
    for (slot, a) in local.iter_mut().zip(axes) {
        *slot = a;
    }
    Chain::from_neutral(&neutral, &local, Frame::from_parts(Translation3::from(tip), rot))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn side_names_round_trip_and_are_the_serde_names() {
        for side in Side::ALL {
            assert_eq!(side.as_str().parse::<Side>(), Ok(side));
            assert_eq!(side.to_string(), side.as_str());
            assert_eq!(serde_json::to_string(&side).unwrap(), format!("\"{}\"", side.as_str()));
        }
        assert_eq!(Side::Right.as_str(), "right");
        assert_eq!(Side::Left.as_str(), "left");
        for bad in ["", "Right", "LEFT", "both", " left"] {
            assert_eq!(bad.parse::<Side>(), Err(UnknownName(bad.to_owned())));
        }
    }
}

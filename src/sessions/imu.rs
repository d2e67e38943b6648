//! IMU orientations to joint angles through a hand model's (possibly calibrated) joint axes
//! (DESIGN.md sections 2, 3 and 6; proto messages `Segment` and `ImuSensor`). Pure code.
//!
//! # Frames
//! A sensor sits on a [`Segment`]: the hand (metacarpus, the hand frame) or the segment distal of
//! a joint group. A segment's frame is the hand frame at the neutral pose (all joint angles 0),
//! carried along as the segment moves, so in the hand frame segment `B` (distal of chain joints
//! `1..=k`) is turned by `R_B = exp([w_1] theta_1) ... exp([w_k] theta_k)`, the rotation part of
//! the chain's product of exponentials with the neutral axes `w_i` of [`Chain::neutral_axis`]
//! (calibrated overrides and left-hand mirroring included). A sensor's `mounting` is its
//! orientation in its segment frame (sensor -> segment); a sample gives each sensor's orientation
//! sensor -> world (Hamilton). Hence segment -> world is `q_sensor * mounting^-1`, and the motion
//! of a distal segment `B` relative to a proximal segment `A` is
//! `P = R_A^T R_B = prod_{joints i between A and B, proximal first} exp([w_i] theta_i)`:
//! the world frame and the hand's own orientation cancel.
//!
//! # Which joints are measured
//! For each sensed segment, the nearest sensed segment proximal to it on the same finger (or the
//! hand) is its reference. When exactly one joint group lies between them (the reference is the
//! segment's parent, [`Segment::parent`]), the group's joints are measured:
//! * a hinge (CMC, PIP, DIP, thumb MCP and IP): the twist of `P` about `w`, i.e.
//!   `2 atan2(v . w, s)` for `P = (s, v)`. It is exact for a pure rotation about `w` and otherwise
//!   the angle whose rotation `exp([w] theta)` is closest to `P` (it maximises
//!   `trace(exp(-[w] theta) P)`, i.e. minimises the residual rotation angle: a least-squares fit);
//! * a two-axis joint (MCP_FE then MCP_AA, thumb TMC_FE then TMC_AA), decomposed in its kinematic
//!   order `P = exp([w1] t1) exp([w2] t2)` on the model's axes, which need not be orthogonal:
//!   `P w2 = exp([w1] t1) w2`, so `t1` is the rotation about `w1` taking `w2` onto `P w2`
//!   (Paden-Kahan subproblem 1, in the plane normal to `w1`); then `t2` is the twist of
//!   `exp(-[w1] t1) P` about `w2`. Unique as long as `w1` and `w2` are not parallel (a layout
//!   whose model has them within [`MIN_AXIS_SEPARATION_RAD`] is refused).
//!
//! When more than one group lies between a segment and its reference (for example sensors on the
//! proximal and distal phalanges but not the middle one, or on the hand and the proximal phalanx
//! without the metacarpal), the joints in between are **not measured**: one relative rotation
//! cannot be split over three or more axes. Neither are the joints proximal of a finger's most
//! proximal sensor when the hand is not sensed. Unmeasured joints are left to the caller (the
//! modality's couplings, or 0 and out of the metrics); [`ImuLayout::measured_mask`] tells which.
//!
//! All angles are radians in (-pi, pi]. [`ImuLayout::joint_angles`] allocates nothing.
//!
//! [`Chain::neutral_axis`]: crate::kinematics::Chain::neutral_axis

use std::fmt;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use crate::domain::{QuaternionError, UNIT_NORM_TOLERANCE, UnitQuat};
use crate::kinematics::{Finger, HandModel, JOINT_COUNT, JointId};

/// Most sensors a layout can have: one per segment.
pub const MAX_SENSORS: usize = 20;

/// A two-axis joint whose axes are closer than this (0.5 deg) cannot be decomposed reliably.
pub const MIN_AXIS_SEPARATION_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// How far a mounting quaternion's norm may be from 1 (DESIGN.md section 2); within it, it is
/// normalised (the quaternion rule's own, [`UnitQuat`]).
pub const MOUNTING_NORM_TOLERANCE: f64 = UNIT_NORM_TOLERANCE;

/// The segment a sensor sits on, numbered as the proto enum `Segment` (`SEGMENT_UNSPECIFIED = 0`
/// has no counterpart here).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub enum Segment {
    /// The metacarpus: the hand (Wrist) frame itself.
    Hand = 1,
    IndexMetacarpal = 2,
    IndexProximal = 3,
    IndexMiddle = 4,
    IndexDistal = 5,
    MiddleMetacarpal = 6,
    MiddleProximal = 7,
    MiddleMiddle = 8,
    MiddleDistal = 9,
    RingMetacarpal = 10,
    RingProximal = 11,
    RingMiddle = 12,
    RingDistal = 13,
    LittleMetacarpal = 14,
    LittleProximal = 15,
    LittleMiddle = 16,
    LittleDistal = 17,
    ThumbMetacarpal = 18,
    ThumbProximal = 19,
    ThumbDistal = 20,
}

impl Segment {
    /// Every segment, in proto order.
    pub const ALL: [Segment; 20] = [
        Segment::Hand,
        Segment::IndexMetacarpal,
        Segment::IndexProximal,
        Segment::IndexMiddle,
        Segment::IndexDistal,
        Segment::MiddleMetacarpal,
        Segment::MiddleProximal,
        Segment::MiddleMiddle,
        Segment::MiddleDistal,
        Segment::RingMetacarpal,
        Segment::RingProximal,
        Segment::RingMiddle,
        Segment::RingDistal,
        Segment::LittleMetacarpal,
        Segment::LittleProximal,
        Segment::LittleMiddle,
        Segment::LittleDistal,
        Segment::ThumbMetacarpal,
        Segment::ThumbProximal,
        Segment::ThumbDistal,
    ];

    /// The proto enum number (1..=20).
    pub const fn number(self) -> i32 {
        self as i32
    }

    /// The segment of a proto enum number; `None` for 0 (unspecified) and unknown numbers.
    pub fn from_number(n: i32) -> Option<Segment> {
        // checked: `n - 1` overflows for i32::MIN (a panic in debug builds).
        usize::try_from(n)
            .ok()
            .and_then(|n| n.checked_sub(1))
            .and_then(|i| Segment::ALL.get(i).copied())
    }

    pub const fn name(self) -> &'static str {
        match self {
            Segment::Hand => "Hand",
            Segment::IndexMetacarpal => "IndexMetacarpal",
            Segment::IndexProximal => "IndexProximal",
            Segment::IndexMiddle => "IndexMiddle",
            Segment::IndexDistal => "IndexDistal",
            Segment::MiddleMetacarpal => "MiddleMetacarpal",
            Segment::MiddleProximal => "MiddleProximal",
            Segment::MiddleMiddle => "MiddleMiddle",
            Segment::MiddleDistal => "MiddleDistal",
            Segment::RingMetacarpal => "RingMetacarpal",
            Segment::RingProximal => "RingProximal",
            Segment::RingMiddle => "RingMiddle",
            Segment::RingDistal => "RingDistal",
            Segment::LittleMetacarpal => "LittleMetacarpal",
            Segment::LittleProximal => "LittleProximal",
            Segment::LittleMiddle => "LittleMiddle",
            Segment::LittleDistal => "LittleDistal",
            Segment::ThumbMetacarpal => "ThumbMetacarpal",
            Segment::ThumbProximal => "ThumbProximal",
            Segment::ThumbDistal => "ThumbDistal",
        }
    }

    /// The finger whose chain moves this segment; `None` for the hand.
    pub const fn finger(self) -> Option<Finger> {
        match self.number() {
            1 => None,
            2..=5 => Some(Finger::Index),
            6..=9 => Some(Finger::Middle),
            10..=13 => Some(Finger::Ring),
            14..=17 => Some(Finger::Little),
            _ => Some(Finger::Thumb),
        }
    }

    /// Position along its finger: 0 for the hand, 1 for a metacarpal, then 2, 3 (, 4) distally.
    const fn level(self) -> usize {
        match self.number() {
            1 => 0,
            n @ 2..=17 => ((n - 2) % 4 + 1) as usize,
            n => (n - 17) as usize,
        }
    }

    /// How many joints of its finger's chain lie proximal of this segment: its orientation in
    /// the hand frame is `exp([w_1] theta_1) ... exp([w_k] theta_k)` with this `k`.
    pub const fn chain_joints_proximal(self) -> usize {
        let long = [0, 1, 3, 4, 5];
        let thumb = [0, 2, 3, 4];
        match self.finger() {
            Some(Finger::Thumb) => thumb[self.level()],
            _ => long[self.level()],
        }
    }

    /// The next segment towards the hand; `None` for the hand itself.
    pub fn parent(self) -> Option<Segment> {
        // Only the hand has no finger.
        self.finger()?;
        if self.level() == 1 {
            Some(Segment::Hand)
        } else {
            Segment::from_number(self.number() - 1)
        }
    }

    /// The joints between this segment and its parent, proximal first (empty for the hand):
    /// one hinge, or a two-axis joint (MCP_FE, MCP_AA or TMC_FE, TMC_AA).
    pub fn joints(self) -> &'static [JointId] {
        // Only the hand has neither.
        let (Some(finger), Some(parent)) = (self.finger(), self.parent()) else {
            return &[];
        };
        &finger.joints()[parent.chain_joints_proximal()..self.chain_joints_proximal()]
    }
}

impl fmt::Display for Segment {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a sensor layout or a sample cannot be used. Indices are positions in the sensor list
/// (the session's `imu_sensors`), 0-based.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImuError {
    #[error("{got} IMU sensor(s): at least two are needed, one on each side of a joint")]
    TooFewSensors { got: usize },
    #[error("sensor {index}: segment {segment} is already sensed by sensor {first}")]
    DuplicateSegment {
        index: usize,
        first: usize,
        segment: Segment,
    },
    #[error("sensor {index}: mounting quaternion norm {norm} is not within 1e-3 of 1")]
    BadMounting { index: usize, norm: f64 },
    #[error(
        "sensor {index} ({segment}): the model's axes of {first} and {second} are only {angle_rad} rad apart; the relative rotation cannot be split between them"
    )]
    ParallelAxes {
        index: usize,
        segment: Segment,
        first: JointId,
        second: JointId,
        angle_rad: f64,
    },
    #[error("sample has {got} orientations; the layout has {expected} sensors")]
    WrongOrientationCount { expected: usize, got: usize },
}

/// How one measured joint group turns a relative rotation into angles. Axes are the chain's
/// neutral axes in the hand frame (unit vectors).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Decomposition {
    Hinge {
        joint: usize,
        axis: Vector3<f64>,
    },
    TwoAxis {
        first: usize,
        second: usize,
        w1: Vector3<f64>,
        w2: Vector3<f64>,
        /// `w2` without its component along `w1`, and `w1 x u`: `t1 = atan2(a . P w2, u . P w2)`.
        u: Vector3<f64>,
        a: Vector3<f64>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Group {
    proximal: usize,
    distal: usize,
    decomposition: Decomposition,
}

/// The sensors of an IMU session and the joint groups they measure, for one hand model. Built
/// once per session; [`ImuLayout::joint_angles`] then runs for every sample.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuLayout {
    segments: Vec<Segment>,
    /// Segment -> sensor rotations (the inverse mountings), normalised.
    mounting_inv: Vec<UnitQuaternion<f64>>,
    groups: Vec<Group>,
    mask: u32,
}

impl ImuLayout {
    /// A layout from the sensors in sample order, each with its segment and its mounting
    /// (sensor -> segment; pass the identity when the proto leaves it absent). The axes are the
    /// model's chain axes, calibrated and mirrored as the model is.
    pub fn new(model: &HandModel, sensors: &[(Segment, UnitQuaternion<f64>)]) -> Result<ImuLayout, ImuError> {
        if sensors.len() < 2 {
            return Err(ImuError::TooFewSensors { got: sensors.len() });
        }
        // Segment number -> sensor index.
        let mut sensor_of = [None::<usize>; MAX_SENSORS + 1];
        let mut mounting_inv = Vec::with_capacity(sensors.len());
        for (index, (segment, mounting)) in sensors.iter().enumerate() {
            let slot = &mut sensor_of[segment.number() as usize];
            if let Some(first) = *slot {
                return Err(ImuError::DuplicateSegment {
                    index,
                    first,
                    segment: *segment,
                });
            }
            *slot = Some(index);
            let unit = UnitQuat::check(mounting).map_err(|e| ImuError::BadMounting {
                index,
                norm: match e {
                    QuaternionError::NotUnit { norm } => norm,
                    QuaternionError::NotFinite { .. } => mounting.quaternion().norm(),
                },
            })?;
            mounting_inv.push(unit.get().inverse());
        }

        let mut groups = Vec::new();
        let mut mask = 0u32;
        for (distal, (segment, _)) in sensors.iter().enumerate() {
            // Only the parent can be the nearest sensed proximal segment with a single group in
            // between; a farther one spans two or more groups, which stay unmeasured.
            let Some(proximal) = segment.parent().and_then(|p| sensor_of[p.number() as usize]) else {
                continue;
            };
            let joints = segment.joints();
            let chain = model.chain(joints[0].finger());
            let axis = |j: JointId| chain.neutral_axis(j.position_in_chain()).0.normalize();
            let decomposition = match *joints {
                [joint] => Decomposition::Hinge {
                    joint: joint.index(),
                    axis: axis(joint),
                },
                [j1, j2] => {
                    let (w1, w2) = (axis(j1), axis(j2));
                    let angle = w1.cross(&w2).norm().atan2(w1.dot(&w2));
                    if !(MIN_AXIS_SEPARATION_RAD..=std::f64::consts::PI - MIN_AXIS_SEPARATION_RAD).contains(&angle) {
                        return Err(ImuError::ParallelAxes {
                            index: distal,
                            segment: *segment,
                            first: j1,
                            second: j2,
                            angle_rad: angle,
                        });
                    }
                    let u = w2 - w1 * w1.dot(&w2);
                    Decomposition::TwoAxis {
                        first: j1.index(),
                        second: j2.index(),
                        w1,
                        w2,
                        u,
                        a: w1.cross(&u),
                    }
                }
                _ => unreachable!("a segment's group has one or two joints"),
            };
            for j in joints {
                mask |= 1 << j.index();
            }
            groups.push(Group {
                proximal,
                distal,
                decomposition,
            });
        }
        Ok(ImuLayout {
            segments: sensors.iter().map(|(s, _)| *s).collect(),
            mounting_inv,
            groups,
            mask,
        })
    }

    /// Number of sensors, i.e. of orientations per sample.
    pub fn sensor_count(&self) -> usize {
        self.segments.len()
    }

    /// The sensors' segments, in sample order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// The measured joints: bit `JointId::index()` set.
    pub fn measured_mask(&self) -> u32 {
        self.mask
    }

    /// The measured joints in `JointId` order.
    pub fn measured_joints(&self) -> impl Iterator<Item = JointId> + '_ {
        JointId::ALL.into_iter().filter(|j| self.mask & (1 << j.index()) != 0)
    }

    /// Writes the measured joints' angles (radians, in (-pi, pi]) of one sample into `out`;
    /// the other entries are left as they are. `orientations` are the sensors' sensor -> world
    /// orientations in layout order. Allocates nothing. A non-finite orientation gives NaN
    /// angles for the joints it measures (the sample check rejects those), never a panic.
    #[inline]
    pub fn joint_angles(
        &self,
        orientations: &[UnitQuaternion<f64>],
        out: &mut [f64; JOINT_COUNT],
    ) -> Result<(), ImuError> {
        if orientations.len() != self.segments.len() {
            return Err(ImuError::WrongOrientationCount {
                expected: self.segments.len(),
                got: orientations.len(),
            });
        }
        // Segment -> world of every sensor.
        let mut world = [UnitQuaternion::identity(); MAX_SENSORS];
        for ((w, q), m) in world.iter_mut().zip(orientations).zip(&self.mounting_inv) {
            *w = q * m;
        }
        for g in &self.groups {
            // Distal relative to proximal segment.
            let p = world[g.proximal].inverse() * world[g.distal];
            match g.decomposition {
                Decomposition::Hinge { joint, axis } => out[joint] = twist(p.quaternion(), &axis),
                Decomposition::TwoAxis {
                    first,
                    second,
                    w1,
                    w2,
                    u,
                    a,
                } => {
                    let pw2 = p * w2;
                    let t1 = wrap(a.dot(&pw2).atan2(u.dot(&pw2)));
                    let (s, c) = (0.5 * t1).sin_cos();
                    let undo_first = Quaternion::new(c, -s * w1.x, -s * w1.y, -s * w1.z);
                    out[first] = t1;
                    out[second] = twist(&(undo_first * p.quaternion()), &w2);
                }
            }
        }
        Ok(())
    }
}

/// The signed angle of `q`'s rotation about the unit axis `w` (swing-twist decomposition), in
/// (-pi, pi]. Either sign of `q` gives the same answer.
#[inline(always)]
fn twist(q: &Quaternion<f64>, w: &Vector3<f64>) -> f64 {
    let (mut s, mut c) = (q.imag().dot(w), q.w);
    if c < 0.0 {
        s = -s;
        c = -c;
    }
    wrap(2.0 * s.atan2(c))
}

/// Maps an angle in [-2 pi, 2 pi] into (-pi, pi].
#[inline(always)]
fn wrap(angle: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if angle > PI {
        angle - TAU
    } else if angle <= -PI {
        angle + TAU
    } else {
        angle
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::PI;

    use nalgebra::{Matrix3, Rotation3, Unit};
    use proptest::prelude::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    use super::*;
    use crate::kinematics::chain::{Frame, MAX_CHAIN};
    use crate::kinematics::{JointAngles, Side};

    const TOL: f64 = 1e-9;
    const ALL_JOINTS: u32 = (1 << JOINT_COUNT) - 1;
    /// Marks entries `joint_angles` must not touch.
    const UNTOUCHED: f64 = 42.0;

    fn random_rotation(rng: &mut StdRng) -> UnitQuaternion<f64> {
        loop {
            let v = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            if v.norm() > 1e-3 && v.norm() <= 1.0 {
                return UnitQuaternion::from_axis_angle(&Unit::new_normalize(v), rng.random_range(-PI..PI));
            }
        }
    }

    fn random_angles(model: &HandModel, rng: &mut StdRng) -> JointAngles {
        let mut theta = JointAngles::ZERO;
        for j in JointId::ALL {
            let (lo, hi) = model.limits().anatomical[j.index()];
            theta.set(j, lo + (hi - lo) * rng.random::<f64>());
        }
        theta
    }

    /// Segment -> hand rotation from the model's own FK (`Chain::frames`).
    fn segment_in_hand(model: &HandModel, segment: Segment, theta: &JointAngles) -> UnitQuaternion<f64> {
        let Some(finger) = segment.finger() else {
            return UnitQuaternion::identity();
        };
        let k = segment.chain_joints_proximal();
        let chain = model.chain(finger);
        let mut frames = [Frame::identity(); MAX_CHAIN];
        chain.frames(&theta.of_finger(finger), &mut frames);
        let r = frames[k - 1].rotation * chain.neutral_frame(k - 1).rotation.inverse();
        UnitQuaternion::from_rotation_matrix(&r)
    }

    /// Sensor -> world orientations of a posed hand.
    fn orientations(
        model: &HandModel,
        sensors: &[(Segment, UnitQuaternion<f64>)],
        theta: &JointAngles,
        hand_in_world: &UnitQuaternion<f64>,
    ) -> Vec<UnitQuaternion<f64>> {
        sensors
            .iter()
            .map(|(s, m)| hand_in_world * segment_in_hand(model, *s, theta) * m)
            .collect()
    }

    fn with_random_mountings(segments: &[Segment], rng: &mut StdRng) -> Vec<(Segment, UnitQuaternion<f64>)> {
        segments.iter().map(|s| (*s, random_rotation(rng))).collect()
    }

    /// The mask the layout must report: a group is measured iff its segment and its parent are
    /// both sensed.
    fn expected_mask(segments: &[Segment]) -> u32 {
        segments
            .iter()
            .filter(|s| s.parent().is_some_and(|p| segments.contains(&p)))
            .flat_map(|s| s.joints())
            .fold(0, |m, j| m | (1 << j.index()))
    }

    /// Poses the model `trials` times with random angles, world orientation and mountings and
    /// returns the largest error over the measured joints; checks the others stay untouched.
    fn max_round_trip_error(model: &HandModel, segments: &[Segment], trials: usize, seed: u64) -> f64 {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut worst = 0.0f64;
        for _ in 0..trials {
            let sensors = with_random_mountings(segments, &mut rng);
            let layout = ImuLayout::new(model, &sensors).expect("valid layout");
            assert_eq!(layout.measured_mask(), expected_mask(segments));
            let theta = random_angles(model, &mut rng);
            let q = orientations(model, &sensors, &theta, &random_rotation(&mut rng));
            let mut out = [UNTOUCHED; JOINT_COUNT];
            layout.joint_angles(&q, &mut out).expect("right width");
            for j in JointId::ALL {
                if layout.measured_mask() & (1 << j.index()) != 0 {
                    assert!(out[j.index()] > -PI && out[j.index()] <= PI);
                    worst = worst.max((out[j.index()] - theta.get(j)).abs());
                } else {
                    assert_eq!(out[j.index()], UNTOUCHED, "{j} is not measured and must stay untouched");
                }
            }
        }
        worst
    }

    /// The model with both axes of every two-axis joint tilted ~12 deg towards each other, so
    /// that no pair is orthogonal (the thumb's TMC pair is not orthogonal even by default).
    fn calibrated(side: Side) -> HandModel {
        let plain = HandModel::builder().build().expect("default");
        let mut b = HandModel::builder().side(side);
        for f in Finger::ALL {
            let (j1, j2) = match f {
                Finger::Thumb => (JointId::ThumbTMC_FE, JointId::ThumbTMC_AA),
                Finger::Index | Finger::Middle | Finger::Ring | Finger::Little => (f.joints()[1], f.joints()[2]),
            };
            let chain = plain.chain(f);
            let (i1, i2) = (j1.position_in_chain(), j2.position_in_chain());
            let (w1, w2) = (chain.neutral_axis(i1).0, chain.neutral_axis(i2).0);
            let t1 = (w1 + 0.2 * w2).normalize();
            let t2 = (w2 + 0.2 * w1 + 0.05 * w1.cross(&w2)).normalize();
            b = b
                .axis_override(j1, (chain.neutral_frame(i1).rotation.inverse() * t1).into())
                .axis_override(j2, (chain.neutral_frame(i2).rotation.inverse() * t2).into());
        }
        b.build().expect("tilted axes are valid overrides")
    }

    fn axis_angle_between(model: &HandModel, j1: JointId, j2: JointId) -> f64 {
        let chain = model.chain(j1.finger());
        let w1 = chain.neutral_axis(j1.position_in_chain()).0;
        let w2 = chain.neutral_axis(j2.position_in_chain()).0;
        w1.cross(&w2).norm().atan2(w1.dot(&w2))
    }

    #[test]
    fn segments_match_the_proto_and_their_groups() {
        for (i, s) in Segment::ALL.iter().enumerate() {
            assert_eq!(s.number(), i as i32 + 1);
            assert_eq!(Segment::from_number(s.number()), Some(*s));
        }
        assert_eq!(Segment::from_number(0), None);
        assert_eq!(Segment::from_number(21), None);
        for n in [-1, i32::MIN, i32::MAX] {
            assert_eq!(Segment::from_number(n), None, "{n}");
        }
        use JointId::*;
        assert_eq!(Segment::Hand.joints(), &[] as &[JointId]);
        assert_eq!(Segment::IndexMetacarpal.joints(), &[IndexCMC]);
        assert_eq!(Segment::IndexProximal.joints(), &[IndexMCP_FE, IndexMCP_AA]);
        assert_eq!(Segment::LittleMiddle.joints(), &[LittlePIP]);
        assert_eq!(Segment::RingDistal.joints(), &[RingDIP]);
        assert_eq!(Segment::ThumbMetacarpal.joints(), &[ThumbTMC_FE, ThumbTMC_AA]);
        assert_eq!(Segment::ThumbProximal.joints(), &[ThumbMCP]);
        assert_eq!(Segment::ThumbDistal.joints(), &[ThumbIP]);
        assert_eq!(Segment::ThumbMetacarpal.parent(), Some(Segment::Hand));
        assert_eq!(Segment::MiddleDistal.parent(), Some(Segment::MiddleMiddle));
        // Every joint in exactly one group, and the groups follow the chain.
        for j in JointId::ALL {
            // The segment distal of the joint's group (the one the joint moves).
            let s = Segment::ALL.into_iter().find(|s| s.joints().contains(&j)).unwrap();
            assert_eq!(s.finger(), Some(j.finger()));
            assert_eq!(Segment::ALL.iter().filter(|s| s.joints().contains(&j)).count(), 1);
        }
        let total: usize = Segment::ALL.iter().map(|s| s.joints().len()).sum();
        assert_eq!(total, JOINT_COUNT);
    }

    /// The relative rotation of two segments is the product of the exponentials of the joints
    /// between them about their neutral axes, as `Chain::frames` computes it.
    #[test]
    fn relative_rotation_is_the_product_of_exponentials_between() {
        let mut rng = StdRng::seed_from_u64(1);
        for model in [
            HandModel::default_median_male(),
            calibrated(Side::Right),
            calibrated(Side::Left),
        ] {
            for _ in 0..20 {
                let theta = random_angles(&model, &mut rng);
                for a in Segment::ALL {
                    for b in Segment::ALL {
                        let (Some(fb), fa) = (b.finger(), a.finger()) else {
                            continue;
                        };
                        if fa.is_some_and(|f| f != fb) || a.chain_joints_proximal() > b.chain_joints_proximal() {
                            continue;
                        }
                        let chain = model.chain(fb);
                        let mut poe = Matrix3::identity();
                        for j in &fb.joints()[a.chain_joints_proximal()..b.chain_joints_proximal()] {
                            let w = chain.neutral_axis(j.position_in_chain()).0;
                            poe *= Rotation3::from_axis_angle(&Unit::new_normalize(w), theta.get(*j)).matrix();
                        }
                        let fk = segment_in_hand(&model, a, &theta).inverse() * segment_in_hand(&model, b, &theta);
                        let err = (fk.to_rotation_matrix().matrix() - poe).amax();
                        assert!(err < 1e-12, "{a} -> {b}: {err}");
                    }
                }
            }
        }
    }

    #[test]
    fn all_segments_sensed_recover_all_24_joints() {
        let model = HandModel::default_median_male();
        let layout = ImuLayout::new(
            &model,
            &with_random_mountings(&Segment::ALL, &mut StdRng::seed_from_u64(0)),
        )
        .expect("valid");
        assert_eq!(layout.measured_mask(), ALL_JOINTS);
        assert_eq!(layout.measured_joints().count(), JOINT_COUNT);
        let err = max_round_trip_error(&model, &Segment::ALL, 300, 2);
        println!("max error {err:e} rad");
        assert!(err < TOL, "max error {err:e} rad");
    }

    #[test]
    fn calibrated_non_orthogonal_two_axis_joints() {
        let model = calibrated(Side::Right);
        println!(
            "calibrated axis angles: IndexMCP {:.1} deg, ThumbTMC {:.1} deg",
            axis_angle_between(&model, JointId::IndexMCP_FE, JointId::IndexMCP_AA).to_degrees(),
            axis_angle_between(&model, JointId::ThumbTMC_FE, JointId::ThumbTMC_AA).to_degrees()
        );
        for (j1, j2) in [
            (JointId::IndexMCP_FE, JointId::IndexMCP_AA),
            (JointId::LittleMCP_FE, JointId::LittleMCP_AA),
            (JointId::ThumbTMC_FE, JointId::ThumbTMC_AA),
        ] {
            assert!(model.axis_override(j1).is_some() && model.axis_override(j2).is_some());
            let deviation = (axis_angle_between(&model, j1, j2) - PI / 2.0).abs();
            assert!(deviation > 0.3, "{j1}/{j2}: {deviation} rad from orthogonal");
        }
        let err = max_round_trip_error(&model, &Segment::ALL, 300, 3);
        println!("max error {err:e} rad");
        assert!(err < TOL, "max error {err:e} rad");
    }

    #[test]
    fn left_hands_plain_and_calibrated() {
        let plain = HandModel::builder().side(Side::Left).build().expect("left");
        for model in [plain, calibrated(Side::Left)] {
            assert_eq!(model.side(), Side::Left);
            let err = max_round_trip_error(&model, &Segment::ALL, 300, 4);
            println!("max error {err:e} rad");
            assert!(err < TOL, "max error {err:e} rad");
        }
    }

    /// A right-hand layout applied to a left hand's data would be wrong: the mirrored axes matter.
    #[test]
    fn the_models_side_matters() {
        let right = HandModel::default_median_male();
        let left = HandModel::builder().side(Side::Left).build().expect("left");
        let mut rng = StdRng::seed_from_u64(5);
        let sensors = with_random_mountings(
            &[Segment::Hand, Segment::IndexMetacarpal, Segment::IndexProximal],
            &mut rng,
        );
        let mut theta = JointAngles::ZERO;
        theta.set(JointId::IndexMCP_FE, 0.8);
        theta.set(JointId::IndexMCP_AA, 0.3);
        let q = orientations(&left, &sensors, &theta, &random_rotation(&mut rng));
        let (mut from_left, mut from_right) = ([0.0; JOINT_COUNT], [0.0; JOINT_COUNT]);
        ImuLayout::new(&left, &sensors)
            .unwrap()
            .joint_angles(&q, &mut from_left)
            .unwrap();
        ImuLayout::new(&right, &sensors)
            .unwrap()
            .joint_angles(&q, &mut from_right)
            .unwrap();
        assert!((from_left[JointId::IndexMCP_AA.index()] - 0.3).abs() < TOL);
        assert!((from_right[JointId::IndexMCP_AA.index()] - 0.3).abs() > 0.1);
    }

    #[test]
    fn a_missing_middle_sensor_leaves_pip_and_dip_unmeasured() {
        use JointId::*;
        let model = HandModel::default_median_male();
        let segments = [
            Segment::Hand,
            Segment::IndexMetacarpal,
            Segment::IndexProximal,
            Segment::IndexDistal,
        ];
        let layout =
            ImuLayout::new(&model, &with_random_mountings(&segments, &mut StdRng::seed_from_u64(6))).expect("valid");
        let want = [IndexCMC, IndexMCP_FE, IndexMCP_AA];
        assert_eq!(layout.measured_joints().collect::<Vec<_>>(), want);
        assert_eq!(
            layout.measured_mask() & (1 << IndexPIP.index() | 1 << IndexDIP.index()),
            0
        );
        // max_round_trip_error also checks that PIP and DIP stay untouched.
        let err = max_round_trip_error(&model, &segments, 200, 7);
        println!("max error {err:e} rad");
        assert!(err < TOL, "max error {err:e} rad");

        // Hand and proximal phalanx without the metacarpal: CMC and MCP are not measured, but
        // the phalanges below are.
        let segments = [Segment::Hand, Segment::MiddleProximal, Segment::MiddleMiddle];
        let layout =
            ImuLayout::new(&model, &with_random_mountings(&segments, &mut StdRng::seed_from_u64(8))).expect("valid");
        assert_eq!(layout.measured_joints().collect::<Vec<_>>(), [MiddlePIP]);
        // No hand sensor: only joints between finger sensors; none across fingers.
        let segments = [
            Segment::IndexMetacarpal,
            Segment::MiddleMetacarpal,
            Segment::ThumbProximal,
            Segment::ThumbDistal,
        ];
        let layout =
            ImuLayout::new(&model, &with_random_mountings(&segments, &mut StdRng::seed_from_u64(9))).expect("valid");
        assert_eq!(layout.measured_joints().collect::<Vec<_>>(), [ThumbIP]);
        let err = max_round_trip_error(&model, &segments, 100, 10);
        println!("max error {err:e} rad");
        assert!(err < TOL, "max error {err:e} rad");
    }

    #[test]
    fn bad_layouts_are_refused_naming_the_sensor() {
        let model = HandModel::default_median_male();
        let id = UnitQuaternion::identity();
        assert_eq!(
            ImuLayout::new(&model, &[]).unwrap_err(),
            ImuError::TooFewSensors { got: 0 }
        );
        assert_eq!(
            ImuLayout::new(&model, &[(Segment::Hand, id)]).unwrap_err(),
            ImuError::TooFewSensors { got: 1 }
        );
        let dup = [
            (Segment::IndexProximal, id),
            (Segment::Hand, id),
            (Segment::IndexProximal, id),
        ];
        let e = ImuLayout::new(&model, &dup).unwrap_err();
        assert_eq!(
            e,
            ImuError::DuplicateSegment {
                index: 2,
                first: 0,
                segment: Segment::IndexProximal
            }
        );
        assert!(e.to_string().contains("sensor 2"), "{e}");
        for bad in [
            Quaternion::new(1.01, 0.0, 0.0, 0.0),
            Quaternion::new(0.0, 0.0, 0.0, 0.0),
            Quaternion::new(f64::NAN, 0.0, 0.0, 0.0),
        ] {
            let sensors = [
                (Segment::Hand, id),
                (Segment::ThumbMetacarpal, Unit::new_unchecked(bad)),
            ];
            assert!(matches!(
                ImuLayout::new(&model, &sensors),
                Err(ImuError::BadMounting { index: 1, .. })
            ));
        }
        // Within 1e-3 of unit: normalised and accepted.
        let slightly = Unit::new_unchecked(Quaternion::new(1.0005, 0.0, 0.0, 0.0));
        assert!(ImuLayout::new(&model, &[(Segment::Hand, id), (Segment::IndexMetacarpal, slightly)]).is_ok());

        // A calibrated MCP_AA axis almost along MCP_FE cannot be separated from it.
        let plain = HandModel::default_median_male();
        let chain = plain.chain(Finger::Ring);
        let (w_fe, w_aa) = (chain.neutral_axis(1).0, chain.neutral_axis(2).0);
        let near_fe = (w_fe + 0.002 * w_aa).normalize();
        let local = chain.neutral_frame(2).rotation.inverse() * near_fe;
        let model = HandModel::builder()
            .axis_override(JointId::RingMCP_AA, local.into())
            .build()
            .expect("a positive dot product with the default is a valid override");
        let sensors = [
            (Segment::RingMiddle, id),
            (Segment::RingMetacarpal, id),
            (Segment::RingProximal, id),
        ];
        match ImuLayout::new(&model, &sensors) {
            Err(ImuError::ParallelAxes {
                index: 2,
                segment: Segment::RingProximal,
                first: JointId::RingMCP_FE,
                second: JointId::RingMCP_AA,
                angle_rad,
            }) => assert!(angle_rad < MIN_AXIS_SEPARATION_RAD),
            other => panic!("{other:?}"),
        }

        let layout = ImuLayout::new(&plain, &[(Segment::Hand, id), (Segment::IndexMetacarpal, id)]).unwrap();
        let mut out = [0.0; JOINT_COUNT];
        assert_eq!(
            layout.joint_angles(&[id], &mut out),
            Err(ImuError::WrongOrientationCount { expected: 2, got: 1 })
        );
    }

    /// Real sensors are not on a hinge: off-axis motion, drift and garbage must not panic, give
    /// angles in (-pi, pi], and small noise must give small errors.
    #[test]
    fn non_hinge_noise_is_projected_without_panic() {
        let model = calibrated(Side::Right);
        let mut rng = StdRng::seed_from_u64(11);
        let sensors = with_random_mountings(&Segment::ALL, &mut rng);
        let layout = ImuLayout::new(&model, &sensors).unwrap();
        for noise in [1e-4, 1e-2, 0.3, 1.0, PI] {
            let mut worst = 0.0f64;
            for _ in 0..200 {
                let theta = random_angles(&model, &mut rng);
                let mut q = orientations(&model, &sensors, &theta, &random_rotation(&mut rng));
                for qi in &mut q {
                    let v = Vector3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    ) * noise;
                    *qi = UnitQuaternion::new(v) * *qi;
                }
                let mut out = [UNTOUCHED; JOINT_COUNT];
                layout.joint_angles(&q, &mut out).unwrap();
                for (j, v) in out.iter().enumerate() {
                    assert!(v.is_finite() && *v > -PI && *v <= PI, "noise {noise}: joint {j} = {v}");
                    worst = worst.max((v - theta.0[j]).abs());
                }
            }
            println!("rotation noise up to {noise} rad per axis: max joint error {worst:.3e} rad");
            if noise <= 1e-2 {
                // Each sensor's error is at most sqrt(3) noise; a joint sees two sensors, and a
                // two-axis joint's conditioning adds a modest factor.
                assert!(worst < 20.0 * noise, "noise {noise}: error {worst}");
            }
        }
        // Garbage: opposite-sign, NaN and infinite quaternions.
        let mut q = orientations(&model, &sensors, &JointAngles::ZERO, &UnitQuaternion::identity());
        q[3] = Unit::new_unchecked(-q[3].into_inner());
        let mut out = [0.0; JOINT_COUNT];
        layout.joint_angles(&q, &mut out).unwrap();
        assert!(
            out.iter().all(|v| v.abs() < TOL),
            "q and -q are the same rotation: {out:?}"
        );
        q[5] = Unit::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        q[7] = Unit::new_unchecked(Quaternion::new(f64::INFINITY, 1.0, 0.0, 0.0));
        q[9] = Unit::new_unchecked(Quaternion::new(0.0, 0.0, 0.0, 0.0));
        layout.joint_angles(&q, &mut out).unwrap();
    }

    #[test]
    fn angles_stay_in_minus_pi_to_pi() {
        let x = Vector3::x();
        for (q, want) in [
            (Quaternion::new(0.0, -1.0, 0.0, 0.0), PI),
            (Quaternion::new(0.0, 1.0, 0.0, 0.0), PI),
            (Quaternion::new(-0.0, -1.0, 0.0, 0.0), PI),
            (Quaternion::new(-1.0, 0.0, 0.0, 0.0), 0.0),
            (Quaternion::new(-1.0, -0.0, 0.0, 0.0), 0.0),
        ] {
            assert_eq!(twist(&q, &x), want, "{q:?}");
        }
        for a in [-PI, -3.0, -1e-300, 0.0, 2.0, PI, 4.0, -4.0, 2.0 * PI, -2.0 * PI] {
            let w = wrap(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            let turns = (w - a) / (2.0 * PI);
            assert!((turns - turns.round()).abs() < 1e-12, "{a} -> {w}");
        }
        // A hinge turned by +-(pi - tiny) and by exactly pi.
        for angle in [PI - 1e-9, -PI + 1e-9, 3.0, -3.0] {
            let q = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), angle);
            assert!((twist(q.quaternion(), &x) - angle).abs() < 1e-12);
            assert!((twist(&-q.into_inner(), &x) - angle).abs() < 1e-12);
        }
    }

    /// The twist is the least-squares angle: no other angle brings `exp([w] theta)` closer to `P`.
    #[test]
    fn the_twist_is_the_closest_hinge_rotation() {
        let mut rng = StdRng::seed_from_u64(12);
        for _ in 0..200 {
            let p = random_rotation(&mut rng);
            let w = Unit::new_normalize(random_rotation(&mut rng) * Vector3::x());
            let t = twist(p.quaternion(), &w);
            let residual = |a: f64| UnitQuaternion::from_axis_angle(&w, a).angle_to(&p);
            let best = residual(t);
            for k in 0..720 {
                let a = -PI + k as f64 * PI / 360.0;
                assert!(best <= residual(a) + 1e-12);
            }
            for d in [1e-6, -1e-6] {
                assert!(best <= residual(t + d) + 1e-15);
            }
        }
    }

    fn layout_from_bits(bits: u32) -> Vec<Segment> {
        Segment::ALL
            .into_iter()
            .enumerate()
            .filter(|(i, _)| bits & (1 << i) != 0)
            .map(|(_, s)| s)
            .collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        /// Any layout of at least two sensors, either side, calibrated or not: the mask is the
        /// segments-with-sensed-parent rule and the measured joints come back to 1e-9 rad.
        #[test]
        fn round_trip(
            bits in 0u32..(1 << 20),
            left in any::<bool>(),
            tilted in any::<bool>(),
            seed in any::<u64>(),
        ) {
            let segments = layout_from_bits(bits);
            prop_assume!(segments.len() >= 2);
            let side = if left { Side::Left } else { Side::Right };
            let model = if tilted {
                calibrated(side)
            } else {
                HandModel::builder().side(side).build().unwrap()
            };
            let err = max_round_trip_error(&model, &segments, 4, seed);
            prop_assert!(err < TOL, "max error {:e}", err);
        }

        /// The order of the sensors in the list does not matter.
        #[test]
        fn sensor_order_is_free(seed in any::<u64>()) {
            let mut rng = StdRng::seed_from_u64(seed);
            let model = HandModel::default_median_male();
            let mut segments = Segment::ALL.to_vec();
            for i in (1..segments.len()).rev() {
                segments.swap(i, rng.random_range(0..=i));
            }
            let err = max_round_trip_error(&model, &segments, 4, seed ^ 1);
            prop_assert!(err < TOL, "max error {:e}", err);
        }
    }
}

//! What a session's samples hold and how each becomes the 24 joint angles: the sample kinds, their
//! width, the per-sample checks, and the limit flags (kept, never clipped).

use std::f64::consts::PI;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::chunk::ChunkData;
use super::imu::{ImuError, ImuLayout, Segment};
use crate::domain::{QuaternionError, UnitQuat};
use crate::kinematics::{Coupling, Finger, HandModel, IkOptions, IkTarget, JOINT_COUNT, JointId, Modality};

/// What one sample holds (proto `SampleKind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SampleKind {
    Coordinates,
    JointAngles,
    Fingertips,
    Imu,
}

impl SampleKind {
    pub const fn name(self) -> &'static str {
        match self {
            SampleKind::Coordinates => "coordinates",
            SampleKind::JointAngles => "joint_angles",
            SampleKind::Fingertips => "fingertips",
            SampleKind::Imu => "imu",
        }
    }

    pub fn from_name(name: &str) -> Option<SampleKind> {
        [
            SampleKind::Coordinates,
            SampleKind::JointAngles,
            SampleKind::Fingertips,
            SampleKind::Imu,
        ]
        .into_iter()
        .find(|k| k.name() == name)
    }
}

/// A sensor of an IMU session: its segment and its orientation in the segment frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorSpec {
    pub segment: Segment,
    /// Sensor -> segment (w, x, y, z); identity when absent on the wire.
    pub mounting: [f64; 4],
}

impl SensorSpec {
    pub fn mounting_quaternion(&self) -> UnitQuaternion<f64> {
        let [w, x, y, z] = self.mounting;
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
    }
}

/// How a session's samples are laid out (stored with the session as JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleLayout {
    pub kind: SampleKind,
    /// Fingertip sessions: the fingers whose tips each sample gives, in order.
    #[serde(default)]
    pub fingertips: Vec<Finger>,
    /// IMU sessions: the sensors, in order.
    #[serde(default)]
    pub sensors: Vec<SensorSpec>,
}

impl SampleLayout {
    /// Doubles per sample in `modality`.
    pub fn width(&self, model: &HandModel, modality: Modality) -> usize {
        match self.kind {
            SampleKind::Coordinates => model.modality(modality).coordinates().len(),
            SampleKind::JointAngles => JOINT_COUNT,
            SampleKind::Fingertips => 3 * self.fingertips.len(),
            SampleKind::Imu => 4 * self.sensors.len(),
        }
    }
}

/// Why a sample was refused (nothing of its chunk is stored).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SampleError {
    #[error("sample {sample} value {column}: {value} is not finite")]
    NotFinite { sample: usize, column: usize, value: f64 },
    #[error("sample {sample} value {column}: {value} rad is outside [-pi, pi]")]
    AngleOutOfDomain { sample: usize, column: usize, value: f64 },
    /// A joint angle derived through the modality's couplings (e.g. thumb IP = 5/4 thumb MCP)
    /// beyond pi: `column` is the sent value it follows (the first of the sample for IMU rows).
    #[error(
        "sample {sample} value {column}: {joint} = {value} rad, derived through the modality's couplings, is outside [-pi, pi]"
    )]
    DerivedAngleOutOfDomain {
        sample: usize,
        column: usize,
        joint: JointId,
        value: f64,
    },
    #[error("sample {sample}: the {finger} fingertip is {distance} m from the hand origin, more than 1 m")]
    TargetTooFar {
        sample: usize,
        finger: Finger,
        distance: f64,
    },
    #[error("sample {sample} sensor {sensor}: quaternion norm {norm} is not within 1e-3 of 1")]
    NotUnit { sample: usize, sensor: usize, norm: f64 },
    #[error("sample {sample}: the IMU orientations do not fit the layout: {reason}")]
    Imu { sample: usize, reason: String },
    #[error("sample {sample}: the fingertip IK failed: {reason}")]
    Ik { sample: usize, reason: String },
}

/// Why a layout cannot be used with a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LayoutError {
    #[error("fingertips: at least one finger is required")]
    NoFingertips,
    #[error("fingertips[{0}]: {1} is listed twice")]
    DuplicateFingertip(usize, Finger),
    #[error("fingertips: only for fingertip samples")]
    UnexpectedFingertips,
    #[error("imu_sensors: only for IMU samples")]
    UnexpectedSensors,
    #[error(transparent)]
    Imu(#[from] ImuError),
    #[error("the model has no anatomical-only variant: {0}")]
    Model(String),
}

/// IK settings of fingertip samples: a clinic's fingertip tracking is good to a tenth of a
/// millimetre, so solving further only burns time; the seed is the previous sample's solution.
fn fingertip_ik_options() -> IkOptions {
    IkOptions {
        position_tolerance: 1e-5,
        max_iterations: 100,
        max_restarts: 2,
        ..IkOptions::default()
    }
}

enum Conversion {
    Coordinates,
    JointAngles,
    Fingertips {
        /// The model with its safe limits and the modality's coordinate bounds removed: fingertip
        /// IK solves inside the anatomical envelope, so a patient beyond a safe limit is seen
        /// (flagged), not hidden.
        anatomical: Box<HandModel>,
        fingers: Vec<Finger>,
        seed: Option<Vec<f64>>,
        targets: Vec<IkTarget>,
    },
    Imu {
        layout: Box<ImuLayout>,
        orientations: Vec<UnitQuaternion<f64>>,
        /// Joints not measured but coupled to a measured one: (joint, parent, K, B).
        derived: Vec<(JointId, JointId, f64, f64)>,
    },
}

/// Turns a session's samples into joint angles and flags, sample after sample (stateful: the
/// fingertip IK is seeded by the previous sample).
pub struct SampleConverter {
    modality: Modality,
    width: usize,
    measured: u32,
    conversion: Conversion,
}

impl SampleConverter {
    pub fn new(model: &HandModel, modality: Modality, layout: &SampleLayout) -> Result<Self, LayoutError> {
        let width = layout.width(model, modality);
        let m = model.modality(modality);
        let coupled = |j: JointId| m.resolved().map(j).coordinate.is_some();
        if layout.kind != SampleKind::Fingertips && !layout.fingertips.is_empty() {
            return Err(LayoutError::UnexpectedFingertips);
        }
        if layout.kind != SampleKind::Imu && !layout.sensors.is_empty() {
            return Err(LayoutError::UnexpectedSensors);
        }
        let (measured, conversion) = match layout.kind {
            SampleKind::Coordinates => (
                mask(JointId::ALL.into_iter().filter(|j| coupled(*j))),
                Conversion::Coordinates,
            ),
            SampleKind::JointAngles => (mask(JointId::ALL), Conversion::JointAngles),
            SampleKind::Fingertips => {
                if layout.fingertips.is_empty() {
                    return Err(LayoutError::NoFingertips);
                }
                for (i, f) in layout.fingertips.iter().enumerate() {
                    if layout.fingertips[..i].contains(f) {
                        return Err(LayoutError::DuplicateFingertip(i, *f));
                    }
                }
                // DESIGN 6: fingertip IK solves inside the anatomical envelope, so neither the
                // patient's safe limits nor the modality's own coordinate bounds (paper Tables
                // 1-3, e.g. index MCP abduction +/-15 deg against +/-30 anatomical) clip a
                // measurement; the couplings stay.
                let mut set = m.couplings().clone();
                let mut builder = model.to_builder();
                for j in JointId::ALL {
                    builder = builder.safe_limits(j, None);
                    set = set.with_coordinate_bounds(j, None);
                }
                builder = builder.couplings(modality, set);
                let anatomical = builder.build().map_err(|e| LayoutError::Model(e.to_string()))?;
                let measured = mask(
                    layout
                        .fingertips
                        .iter()
                        .flat_map(|f| f.joints().iter().copied())
                        .filter(|j| coupled(*j)),
                );
                let targets = layout
                    .fingertips
                    .iter()
                    .map(|f| IkTarget::position(*f, Vector3::zeros()))
                    .collect();
                (
                    measured,
                    Conversion::Fingertips {
                        anatomical: Box::new(anatomical),
                        fingers: layout.fingertips.clone(),
                        seed: None,
                        targets,
                    },
                )
            }
            SampleKind::Imu => {
                let sensors: Vec<(Segment, UnitQuaternion<f64>)> = layout
                    .sensors
                    .iter()
                    .map(|s| (s.segment, s.mounting_quaternion()))
                    .collect();
                let imu = ImuLayout::new(model, &sensors)?;
                let sensed = imu.measured_mask();
                let derived = derivation_order(m.couplings().couplings(), sensed);
                let measured = sensed | mask(derived.iter().map(|d| d.0));
                (
                    measured,
                    Conversion::Imu {
                        layout: Box::new(imu),
                        orientations: vec![UnitQuaternion::identity(); layout.sensors.len()],
                        derived,
                    },
                )
            }
        };
        Ok(SampleConverter {
            modality,
            width,
            measured,
            conversion,
        })
    }

    /// Continues after `previous`, the last chunk stored before this converter's first: a
    /// fingertip stream seeds its next IK from that chunk's last sample, as the stream that
    /// stored it would have done, so a session resumed on a new stream converts exactly as an
    /// uninterrupted one. Other kinds keep no state between samples.
    pub fn resume_after(&mut self, previous: &ChunkData) {
        if let Conversion::Fingertips { anatomical, seed, .. } = &mut self.conversion
            && let Some(theta) = previous.joint_angles().chunks_exact(JOINT_COUNT).next_back()
        {
            let coordinates = anatomical.modality(self.modality).coordinates();
            *seed = Some(coordinates.iter().map(|j| theta[j.index()]).collect());
        }
    }

    /// Doubles per sample.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Joints measured or derived from measured ones (bit `JointId::index()`).
    pub fn measured(&self) -> u32 {
        self.measured
    }

    /// Checks and converts one chunk's samples (`values.len() == t.len() * width`, checked by the
    /// caller) into a [`ChunkData`] ready to store. The first bad sample refuses the chunk.
    /// `model` is the one the converter was built for.
    pub fn convert(&mut self, model: &HandModel, t: Vec<f64>, values: Vec<f64>) -> Result<ChunkData, SampleError> {
        let n = t.len();
        let width = self.width;
        for (i, v) in values.iter().enumerate() {
            if !v.is_finite() {
                return Err(SampleError::NotFinite {
                    sample: i / width.max(1),
                    column: i % width.max(1),
                    value: *v,
                });
            }
        }
        let mut joints = match self.conversion {
            Conversion::JointAngles => None,
            Conversion::Coordinates | Conversion::Fingertips { .. } | Conversion::Imu { .. } => {
                Some(Vec::with_capacity(n * JOINT_COUNT))
            }
        };
        let mut residuals = matches!(self.conversion, Conversion::Fingertips { .. }).then(|| Vec::with_capacity(n));
        let mut outside_anatomical = Vec::with_capacity(n);
        let mut outside_safe = Vec::with_capacity(n);
        let resolved = model.modality(self.modality).resolved();
        let limits = model.limits();
        let mut theta = [0.0; JOINT_COUNT];
        // The IK seed of the next sample; the stream's seed moves on only with an accepted chunk,
        // so a refused chunk leaves no trace in the angles of the next one.
        let mut chunk_seed: Option<Vec<f64>> = None;
        for (sample, row) in values.chunks_exact(width.max(1)).take(n).enumerate() {
            match &mut self.conversion {
                Conversion::JointAngles | Conversion::Coordinates => {
                    if let Some(column) = row.iter().position(|v| v.abs() > PI) {
                        return Err(SampleError::AngleOutOfDomain {
                            sample,
                            column,
                            value: row[column],
                        });
                    }
                    if let Some(j) = joints.as_mut() {
                        theta = resolved.joint_angles(row).0;
                        if let Some((joint, value)) = beyond_pi(&theta) {
                            let column = resolved.map(joint).coordinate.unwrap_or(0);
                            return Err(SampleError::DerivedAngleOutOfDomain {
                                sample,
                                column,
                                joint,
                                value,
                            });
                        }
                        j.extend_from_slice(&theta);
                    } else {
                        theta.copy_from_slice(row);
                    }
                }
                Conversion::Fingertips {
                    anatomical,
                    fingers,
                    seed,
                    targets,
                } => {
                    for (k, (finger, target)) in fingers.iter().zip(targets.iter_mut()).enumerate() {
                        let p = Vector3::new(row[3 * k], row[3 * k + 1], row[3 * k + 2]);
                        let distance = p.norm();
                        if distance > 1.0 {
                            return Err(SampleError::TargetTooFar {
                                sample,
                                finger: *finger,
                                distance,
                            });
                        }
                        target.position = p;
                    }
                    let solution = anatomical
                        .inverse(
                            self.modality,
                            targets,
                            chunk_seed.as_deref().or(seed.as_deref()),
                            &fingertip_ik_options(),
                        )
                        .map_err(|e| SampleError::Ik {
                            sample,
                            reason: e.to_string(),
                        })?;
                    chunk_seed = Some(solution.q().to_vec());
                    theta = solution.theta.0;
                    if let Some(j) = joints.as_mut() {
                        j.extend_from_slice(&theta);
                    }
                    if let Some(r) = residuals.as_mut() {
                        r.push(solution.position_residual);
                    }
                }
                Conversion::Imu {
                    layout,
                    orientations,
                    derived,
                } => {
                    for (sensor, (q, slot)) in row.chunks_exact(4).zip(orientations.iter_mut()).enumerate() {
                        *slot = match UnitQuat::new(q[0], q[1], q[2], q[3]) {
                            Ok(u) => u.get(),
                            Err(QuaternionError::NotUnit { norm }) => {
                                return Err(SampleError::NotUnit { sample, sensor, norm });
                            }
                            // The values were all checked finite above; named as that check does.
                            Err(QuaternionError::NotFinite { component, value }) => {
                                return Err(SampleError::NotFinite {
                                    sample,
                                    column: 4 * sensor + component.index(),
                                    value,
                                });
                            }
                        };
                    }
                    theta = [0.0; JOINT_COUNT];
                    layout
                        .joint_angles(orientations, &mut theta)
                        .map_err(|e| SampleError::Imu {
                            sample,
                            reason: e.to_string(),
                        })?;
                    for (child, parent, k, b) in derived.iter() {
                        theta[child.index()] = k * theta[parent.index()] + b;
                    }
                    if let Some((joint, value)) = beyond_pi(&theta) {
                        return Err(SampleError::DerivedAngleOutOfDomain {
                            sample,
                            column: 0,
                            joint,
                            value,
                        });
                    }
                    if let Some(j) = joints.as_mut() {
                        j.extend_from_slice(&theta);
                    }
                }
            }
            let (anatomical, safe) = limit_flags(limits, &theta, self.measured);
            outside_anatomical.push(anatomical);
            outside_safe.push(safe);
        }
        if let (Conversion::Fingertips { seed, .. }, Some(last)) = (&mut self.conversion, chunk_seed) {
            *seed = Some(last);
        }
        Ok(ChunkData {
            t,
            values,
            width,
            joints,
            outside_anatomical,
            outside_safe,
            residuals,
        })
    }
}

/// The couplings `child = K parent + B` that give unsensed joints from sensed ones, in an order
/// in which every parent is known before its child: a chain (index MCP -> middle MCP -> middle
/// PIP -> middle DIP in the index exercise) is followed to its end, not one level deep.
pub fn derivation_order(couplings: &[Coupling], sensed: u32) -> Vec<(JointId, JointId, f64, f64)> {
    let mut known = sensed;
    let mut order = Vec::new();
    loop {
        let before = order.len();
        for c in couplings {
            let (child, parent) = (1 << c.child.index(), 1 << c.parent.index());
            if known & child == 0 && known & parent != 0 {
                known |= child;
                order.push((c.child, c.parent, c.k, c.b));
            }
        }
        if order.len() == before {
            return order;
        }
    }
}

/// The first joint angle outside [-pi, pi].
fn beyond_pi(theta: &[f64; JOINT_COUNT]) -> Option<(JointId, f64)> {
    JointId::ALL
        .into_iter()
        .map(|j| (j, theta[j.index()]))
        .find(|(_, v)| v.abs() > PI)
}

fn mask(joints: impl IntoIterator<Item = JointId>) -> u32 {
    joints.into_iter().fold(0, |m, j| m | (1 << j.index()))
}

/// Bit masks of the measured joints outside their anatomical limits, and outside the patient's
/// safe range (the safe limits where set, else the anatomical ones: a joint without safe limits
/// is safe as far as it is anatomical).
pub fn limit_flags(limits: &crate::kinematics::JointLimits, theta: &[f64; JOINT_COUNT], measured: u32) -> (u32, u32) {
    let mut anatomical = 0;
    let mut safe = 0;
    for (i, v) in theta.iter().enumerate() {
        if measured & (1 << i) == 0 {
            continue;
        }
        let (lo, hi) = limits.anatomical[i];
        let out_anatomical = *v < lo || *v > hi;
        let out_safe = match limits.safe[i] {
            Some((lo, hi)) => *v < lo || *v > hi,
            None => out_anatomical,
        };
        anatomical |= u32::from(out_anatomical) << i;
        safe |= u32::from(out_safe) << i;
    }
    (anatomical, safe)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn index_fingertip() -> SampleLayout {
        SampleLayout {
            fingertips: vec![Finger::Index],
            ..layout(SampleKind::Fingertips)
        }
    }

    fn layout(kind: SampleKind) -> SampleLayout {
        SampleLayout {
            kind,
            fingertips: Vec::new(),
            sensors: Vec::new(),
        }
    }

    #[test]
    fn coordinates_become_the_coupled_joint_angles_and_are_stored_as_sent() {
        let model = HandModel::default_median_male();
        let mut c = SampleConverter::new(&model, Modality::Circular, &layout(SampleKind::Coordinates)).unwrap();
        assert_eq!(c.width(), 9);
        let q: Vec<f64> = model.modality(Modality::Circular).centre();
        let chunk = c
            .convert(&model, vec![0.0, 0.01], [q.clone(), q.clone()].concat())
            .unwrap();
        let expected = model.modality(Modality::Circular).joint_angles(&q).unwrap();
        assert_eq!(&chunk.joint_angles()[..JOINT_COUNT], &expected.0);
        assert_eq!(chunk.values, [q.clone(), q].concat());
        assert_eq!(chunk.outside_anatomical, vec![0, 0]);
    }

    #[test]
    fn out_of_limit_angles_are_kept_and_flagged_not_clipped() {
        let model = HandModel::builder()
            .safe_limits(JointId::IndexPIP, Some((0.0, 0.5)))
            .build()
            .unwrap();
        let mut c = SampleConverter::new(&model, Modality::Circular, &layout(SampleKind::JointAngles)).unwrap();
        let mut row = [0.0; JOINT_COUNT];
        row[JointId::IndexPIP.index()] = 1.0; // beyond safe, within anatomical
        row[JointId::IndexDIP.index()] = 3.0; // beyond anatomical
        let chunk = c.convert(&model, vec![0.0], row.to_vec()).unwrap();
        assert_eq!(chunk.values, row.to_vec());
        assert!(chunk.joints.is_none());
        let pip = 1 << JointId::IndexPIP.index();
        let dip = 1 << JointId::IndexDIP.index();
        assert_eq!(chunk.outside_anatomical[0], dip);
        assert_eq!(chunk.outside_safe[0], pip | dip);
    }

    #[test]
    fn bad_samples_name_the_sample_and_column() {
        let model = HandModel::default_median_male();
        let mut c = SampleConverter::new(&model, Modality::Circular, &layout(SampleKind::JointAngles)).unwrap();
        let mut values = vec![0.0; 2 * JOINT_COUNT];
        values[JOINT_COUNT + 5] = f64::NAN;
        assert!(matches!(
            c.convert(&model, vec![0.0, 1.0], values.clone()),
            Err(SampleError::NotFinite {
                sample: 1,
                column: 5,
                ..
            })
        ));
        values[JOINT_COUNT + 5] = 3.2;
        assert!(matches!(
            c.convert(&model, vec![0.0, 1.0], values),
            Err(SampleError::AngleOutOfDomain {
                sample: 1,
                column: 5,
                ..
            })
        ));
    }

    #[test]
    fn fingertip_samples_are_solved_by_ik_with_their_residual() {
        let model = HandModel::default_median_male();
        let m = model.modality(Modality::Circular);
        let mut q = m.centre();
        q[0] += 0.1;
        let theta = m.joint_angles(&q).unwrap();
        let tip = model.forward(&theta).tip(Finger::Index).translation.vector;
        let l = index_fingertip();
        let mut c = SampleConverter::new(&model, Modality::Circular, &l).unwrap();
        assert_eq!(c.width(), 3);
        let chunk = c.convert(&model, vec![0.0], vec![tip.x, tip.y, tip.z]).unwrap();
        let residual = chunk.residuals.as_ref().unwrap()[0];
        assert!(residual < 1e-5, "residual {residual}");
        let far = c.convert(&model, vec![0.0], vec![2.0, 0.0, 0.0]);
        assert!(matches!(far, Err(SampleError::TargetTooFar { sample: 0, .. })));
    }

    #[test]
    fn a_resumed_fingertip_converter_goes_on_from_the_previous_chunk() {
        let model = HandModel::default_median_male();
        let m = model.modality(Modality::Circular);
        let tip_at = |step: f64| {
            let q: Vec<f64> = m.centre().iter().map(|c| c + step).collect();
            let theta = m.joint_angles(&q).unwrap();
            let p = model.forward(&theta).tip(Finger::Index).translation.vector;
            vec![p.x, p.y, p.z]
        };
        let l = index_fingertip();
        let first = [tip_at(0.0), tip_at(0.01)].concat();
        let second = [tip_at(0.02), tip_at(0.03)].concat();
        let mut one = SampleConverter::new(&model, Modality::Circular, &l).unwrap();
        let stored = one.convert(&model, vec![0.0, 0.01], first).unwrap();
        let expected = one.convert(&model, vec![0.02, 0.03], second.clone()).unwrap();
        let mut fresh = SampleConverter::new(&model, Modality::Circular, &l).unwrap();
        let unseeded = fresh.convert(&model, vec![0.02, 0.03], second.clone()).unwrap();
        // Without the previous chunk the IK starts elsewhere and stops at other (tolerable) angles.
        assert_ne!(unseeded.joints, expected.joints);
        let mut resumed = SampleConverter::new(&model, Modality::Circular, &l).unwrap();
        resumed.resume_after(&stored);
        let got = resumed.convert(&model, vec![0.02, 0.03], second).unwrap();
        assert_eq!(got, expected);
    }

    #[test]
    fn a_derived_angle_beyond_pi_refuses_the_chunk_naming_the_coordinate_it_follows() {
        let model = HandModel::default_median_male();
        let m = model.modality(Modality::Circular);
        let mut c = SampleConverter::new(&model, Modality::Circular, &layout(SampleKind::Coordinates)).unwrap();
        // Thumb IP = 5/4 thumb MCP: a thumb MCP of 3.0 rad (within [-pi, pi]) gives 3.75 rad.
        let column = m
            .resolved()
            .map(JointId::ThumbIP)
            .coordinate
            .expect("thumb IP follows a coordinate");
        let mut q = m.centre();
        q[column] = 3.0;
        match c.convert(&model, vec![0.0], q) {
            Err(SampleError::DerivedAngleOutOfDomain {
                sample: 0,
                column: got,
                joint: JointId::ThumbIP,
                value,
            }) => {
                assert_eq!(got, column);
                assert!(value > PI, "{value}");
            }
            other => panic!("expected DerivedAngleOutOfDomain, got {other:?}"),
        }
    }

    #[test]
    fn imu_derivation_follows_a_coupling_chain_to_its_end() {
        // Index exercise: middle MCP follows the index MCP, and the middle PIP and DIP follow
        // the middle MCP; with only the index MCP sensed all three are derived, parents first.
        let set = crate::kinematics::CouplingSet::preset(Modality::IndexExercise);
        let sensed = mask([JointId::IndexMCP_FE]);
        let order = derivation_order(set.couplings(), sensed);
        let derived: Vec<JointId> = order.iter().map(|d| d.0).collect();
        for j in [JointId::MiddleMCP_FE, JointId::MiddlePIP, JointId::MiddleDIP] {
            assert!(derived.contains(&j), "{j} not derived: {derived:?}");
        }
        let mut known = sensed;
        for (child, parent, ..) in &order {
            assert!(
                known & (1 << parent.index()) != 0,
                "{child} derived before its parent {parent}"
            );
            known |= 1 << child.index();
        }
        // Every coupling whose parent is known is used; no sensed joint is overwritten.
        for c in set.couplings() {
            if known & (1 << c.parent.index()) != 0 {
                assert!(known & (1 << c.child.index()) != 0, "{} not derived", c.child);
            }
            assert!(!(derived.contains(&c.child) && sensed & (1 << c.child.index()) != 0));
        }
        let values: Vec<(JointId, f64)> = {
            let mut theta = [0.0; JOINT_COUNT];
            theta[JointId::IndexMCP_FE.index()] = 1.0;
            for (child, parent, k, b) in &order {
                theta[child.index()] = k * theta[parent.index()] + b;
            }
            [JointId::MiddleMCP_FE, JointId::MiddlePIP]
                .iter()
                .map(|j| (*j, theta[j.index()]))
                .collect()
        };
        let resolved = set.resolve().unwrap();
        for (j, v) in values {
            let m = resolved.map(j);
            let k = resolved.map(JointId::IndexMCP_FE);
            assert_eq!(m.coordinate, k.coordinate);
            assert!((v - (m.a / k.a + m.b)).abs() < 1e-12, "{j}: {v} vs A q + b");
        }
    }

    #[test]
    fn fingertip_ik_solves_beyond_the_modality_bounds_inside_the_anatomical_envelope() {
        // Index MCP abduction of 20 deg: outside the circular modality's +/-15 deg (Table 1),
        // inside the anatomical +/-30 deg. The stored angle is the measured one, not 15 deg.
        let model = HandModel::default_median_male();
        let m = model.modality(Modality::Circular);
        let aa = m
            .coordinates()
            .iter()
            .position(|j| *j == JointId::IndexMCP_AA)
            .expect("index MCP abduction is a circular coordinate");
        assert!(m.bounds()[aa].upper.value < 20f64.to_radians());
        let mut q = m.centre();
        q[aa] = 20f64.to_radians();
        let theta = m.resolved().joint_angles(&q);
        let tip = model.forward(&theta).tip(Finger::Index).translation.vector;
        let l = index_fingertip();
        let mut c = SampleConverter::new(&model, Modality::Circular, &l).unwrap();
        let chunk = c.convert(&model, vec![0.0], vec![tip.x, tip.y, tip.z]).unwrap();
        let residual = chunk.residuals.as_ref().unwrap()[0];
        assert!(residual < 1e-5, "residual {residual}");
        let got = chunk.joint_angles()[JointId::IndexMCP_AA.index()];
        assert!(
            (got - 20f64.to_radians()).abs() < 1e-3,
            "index MCP AA {} deg",
            got.to_degrees()
        );
    }
}

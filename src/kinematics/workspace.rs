//! Sampled reachable workspace of one point of one finger in one modality (seed paper 000,
//! figure 6: the index fingertip in the circular grasp at a 1 degree step). Pure, no I/O.
//!
//! The independent coordinates that move the finger
//! ([`ModalityModel::coordinates_of_finger`]) are sampled on a full grid over their effective
//! bounds ([`ModalityModel::bounds`]); every other coordinate is held at the centre of its range.
//! Each coordinate gets `ceil(range / step) + 1` samples, `lower + i * step` and the last one
//! exactly on the upper bound, so both endpoints are always included. Every sample lies inside
//! the effective range of motion.

use nalgebra::Vector3;

use super::coupling::Modality;
use super::fk::HandPose;
use super::joint::{Finger, JointId};
use super::model::HandModel;
use super::rom::RomViolation;

/// Which point of the finger to trace.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WorkspacePoint {
    /// The origin of one joint's frame (its joint centre); the joint must belong to the finger.
    Joint(JointId),
    /// The fingertip.
    Tip,
}

/// Sampling settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkspaceOptions {
    /// Angular step of the grid (rad), in (0, pi].
    pub step: f64,
    /// Edge of the cubic voxels used to estimate the volume (m), > 0.
    pub voxel_edge: f64,
    /// Largest number of samples accepted; a larger grid is refused before any work is done.
    pub max_samples: usize,
}

/// Default limit on the number of samples (about 24 MB of points).
pub const DEFAULT_MAX_SAMPLES: usize = 1_000_000;

impl Default for WorkspaceOptions {
    /// 1 degree, 1 mm voxels, [`DEFAULT_MAX_SAMPLES`].
    fn default() -> Self {
        WorkspaceOptions {
            step: 1f64.to_radians(),
            voxel_edge: 1e-3,
            max_samples: DEFAULT_MAX_SAMPLES,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorkspaceError {
    #[error("step = {step} rad: the angular step must be finite, positive and at most pi")]
    BadStep { step: f64 },
    #[error("voxel_edge = {edge} m: the voxel edge must be finite and positive")]
    BadVoxelEdge { edge: f64 },
    #[error("point: {joint} is not a joint of the {finger} finger")]
    JointNotInFinger { joint: JointId, finger: Finger },
    #[error("the workspace grid has {count} samples, more than the limit of {limit}; use a larger step")]
    TooManySamples {
        /// Saturates at `u128::MAX` for absurdly small steps.
        count: u128,
        limit: usize,
    },
    #[error("voxel_edge = {edge} m is too small for a workspace extending {extent} m from the hand origin")]
    VoxelGridTooFine { edge: f64, extent: f64 },
    /// The modality holds a joint frozen outside the patient's safe limits: no sample would be
    /// inside the effective ROM.
    #[error("modality: no pose is inside the safe range: {0}")]
    FrozenOutsideSafe(RomViolation),
}

/// One sampled coordinate of the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridAxis {
    /// Index of the coordinate in `q`.
    pub coordinate: usize,
    /// The coordinate's joint.
    pub joint: JointId,
    /// Effective bounds (rad); the samples are `lower + i * step` and, last, `upper`.
    pub lower: f64,
    pub upper: f64,
    pub step: f64,
    /// Number of samples, `ceil((upper - lower) / step) + 1` (1 when the range is empty).
    pub count: usize,
}

impl GridAxis {
    /// The value of sample `i` (`i < count`).
    pub fn value(&self, i: usize) -> f64 {
        if i + 1 >= self.count {
            self.upper
        } else {
            self.lower + i as f64 * self.step
        }
    }
}

/// Axis-aligned bounding box in the hand frame (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundingBox {
    pub min: Vector3<f64>,
    pub max: Vector3<f64>,
}

impl BoundingBox {
    pub fn extent(&self) -> Vector3<f64> {
        self.max - self.min
    }
}

/// A sampled reachable workspace.
///
/// `volume` is estimated by VOXEL COUNT: the number of cubic voxels of edge `voxel_edge` (a grid
/// anchored at the hand-frame origin) that hold at least one sample, times `voxel_edge^3`. A
/// convex hull would overstate this curved, shell-like set (it fills the concave side of the
/// flexion arc, where the fingertip never goes). The estimate depends on both parameters: when
/// the sample spacing (about segment length x step) exceeds the voxel edge, voxels between
/// samples stay empty and the volume is underestimated; very large voxels overstate it.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledWorkspace {
    pub modality: Modality,
    pub finger: Finger,
    pub point: WorkspacePoint,
    /// The sampled coordinates, slowest-varying first: sample `k` has index
    /// `k = ((i0 * n1 + i1) * n2 + i2) ...` (the last axis varies fastest).
    pub axes: Vec<GridAxis>,
    /// The full coordinate vector the grid starts from (every coordinate at its centre).
    pub centre: Vec<f64>,
    /// The traced point of every sample, hand frame (m), in grid order.
    pub points: Vec<Vector3<f64>>,
    pub bounding_box: BoundingBox,
    pub voxel_edge: f64,
    pub occupied_voxels: usize,
    /// `occupied_voxels * voxel_edge^3` (m^3).
    pub volume: f64,
}

impl SampledWorkspace {
    /// Number of samples (= `points.len()`).
    pub fn sample_count(&self) -> usize {
        self.points.len()
    }

    /// The coordinates `q` of sample `k` (`k < sample_count()`).
    pub fn sample_q(&self, k: usize) -> Vec<f64> {
        let mut q = self.centre.clone();
        let mut rest = k;
        for axis in self.axes.iter().rev() {
            q[axis.coordinate] = axis.value(rest % axis.count);
            rest /= axis.count;
        }
        q
    }
}

/// Number of grid samples over `[lower, upper]` at `step`: `ceil(range / step) + 1`, with a
/// relative tolerance so that a range that is a whole number of steps (up to rounding of the
/// degree-to-radian conversion) does not get an extra sample. Saturates.
fn axis_count(lower: f64, upper: f64, step: f64) -> u128 {
    let range = upper - lower;
    if range <= 0.0 {
        return 1;
    }
    let r = range / step;
    let k = (r - 1e-9 * r.max(1.0)).ceil().max(0.0);
    // `as` saturates (infinity -> u128::MAX).
    (k as u128).saturating_add(1)
}

/// Samples the reachable workspace of `point` of `finger` in `modality` (see the module docs).
///
/// A finger that no coordinate of the modality moves gives a single sample. Errors, before any
/// sampling: a step that is not finite or not in (0, pi], a voxel edge that is not finite and
/// positive, a joint of another finger, more than `options.max_samples` samples, or a voxel edge
/// so small that voxel indices would overflow.
pub fn sample_workspace(
    model: &HandModel,
    modality: Modality,
    finger: Finger,
    point: WorkspacePoint,
    options: &WorkspaceOptions,
) -> Result<SampledWorkspace, WorkspaceError> {
    let step = options.step;
    if !(step.is_finite() && step > 0.0 && step <= std::f64::consts::PI) {
        return Err(WorkspaceError::BadStep { step });
    }
    let edge = options.voxel_edge;
    if !(edge.is_finite() && edge > 0.0) {
        return Err(WorkspaceError::BadVoxelEdge { edge });
    }
    if let WorkspacePoint::Joint(joint) = point
        && joint.finger() != finger
    {
        return Err(WorkspaceError::JointNotInFinger { joint, finger });
    }

    let m = model.modality(modality);
    if let Some(v) = m.frozen_outside_safe() {
        return Err(WorkspaceError::FrozenOutsideSafe(*v));
    }
    let mask = m.coordinates_of_finger(finger);
    let mut total: u128 = 1;
    let mut axes = Vec::new();
    for (k, b) in m.bounds().iter().enumerate() {
        if mask & (1 << k) == 0 {
            continue;
        }
        let n = axis_count(b.lower.value, b.upper.value, step);
        total = total.saturating_mul(n);
        axes.push((k, b, n));
    }
    if total > options.max_samples as u128 {
        return Err(WorkspaceError::TooManySamples {
            count: total,
            limit: options.max_samples,
        });
    }
    // Every per-axis count is at most `total <= max_samples`, so these conversions are exact.
    let axes: Vec<GridAxis> = axes
        .into_iter()
        .map(|(coordinate, b, n)| GridAxis {
            coordinate,
            joint: b.coordinate,
            lower: b.lower.value,
            upper: b.upper.value,
            step,
            count: n as usize,
        })
        .collect();
    let total = total as usize;

    let centre = m.centre();
    let resolved = m.resolved();
    let mut q = centre.clone();
    let mut idx = vec![0usize; axes.len()];
    let mut pose = HandPose::default();
    let mut points = Vec::with_capacity(total);
    for _ in 0..total {
        for (axis, &i) in axes.iter().zip(&idx) {
            q[axis.coordinate] = axis.value(i);
        }
        let theta = resolved.joint_angles(&q);
        let p = match point {
            WorkspacePoint::Tip => model.tip_position(finger, &theta),
            WorkspacePoint::Joint(j) => {
                model.forward_into(&theta, &mut pose);
                pose.joint(j).translation.vector
            }
        };
        points.push(p);
        // Odometer increment, last axis fastest.
        for (axis, i) in axes.iter().zip(idx.iter_mut()).rev() {
            *i += 1;
            if *i < axis.count {
                break;
            }
            *i = 0;
        }
    }

    let mut min = Vector3::repeat(f64::INFINITY);
    let mut max = Vector3::repeat(f64::NEG_INFINITY);
    for p in &points {
        min = min.inf(p);
        max = max.sup(p);
    }
    let reach = min.abs().max().max(max.abs().max());
    // Keep voxel indices far from i64 saturation (and from float precision loss).
    // (Points are finite, so `reach` is too; the NaN test only guards against surprises.)
    if reach.is_nan() || reach / edge > 2f64.powi(40) {
        return Err(WorkspaceError::VoxelGridTooFine { edge, extent: reach });
    }
    let mut voxels: Vec<[i64; 3]> = points
        .iter()
        .map(|p| [0, 1, 2].map(|k| (p[k] / edge).floor() as i64))
        .collect();
    voxels.sort_unstable();
    voxels.dedup();
    let occupied_voxels = voxels.len();

    Ok(SampledWorkspace {
        modality,
        finger,
        point,
        axes,
        centre,
        points,
        bounding_box: BoundingBox { min, max },
        voxel_edge: edge,
        occupied_voxels,
        volume: occupied_voxels as f64 * edge.powi(3),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::coupling::{Coupling, CouplingSet};
    use JointId::*;

    fn index_tip(model: &HandModel, step_deg: f64, voxel_mm: f64) -> SampledWorkspace {
        let options = WorkspaceOptions {
            step: step_deg.to_radians(),
            voxel_edge: voxel_mm * 1e-3,
            max_samples: 1_000_000,
        };
        sample_workspace(model, Modality::Circular, Finger::Index, WorkspacePoint::Tip, &options).unwrap()
    }

    #[test]
    fn index_tip_in_circular_at_one_degree_is_the_papers_grid() {
        let model = HandModel::default_median_male();
        let ws = index_tip(&model, 1.0, 1.0);
        assert_eq!(ws.sample_count(), 16 * 101 * 31);
        assert_eq!(ws.sample_count(), 50_096);
        let axes: Vec<(JointId, usize)> = ws.axes.iter().map(|a| (a.joint, a.count)).collect();
        assert_eq!(axes, vec![(IndexMCP_FE, 101), (IndexMCP_AA, 31), (LittleCMC, 16)]);
        // Endpoints included, exactly.
        let m = model.modality(Modality::Circular);
        for a in &ws.axes {
            let b = &m.bounds()[a.coordinate];
            assert_eq!(a.value(0), b.lower.value);
            assert_eq!(a.value(a.count - 1), b.upper.value);
        }
        for (k, p) in ws.points.iter().enumerate() {
            let q = ws.sample_q(k);
            let theta = m.joint_angles(&q).expect("every sample lies inside the effective ROM");
            assert_eq!(model.tip_position(Finger::Index, &theta), *p, "sample {k}");
            // The full FK (a different evaluation, equal up to rounding) on a subset, which
            // also stays inside the anatomical limits.
            if k % 31 == 0 {
                let fk = model.forward(&theta).tip(Finger::Index).translation.vector;
                assert!((fk - p).amax() < 1e-15, "sample {k}: {p:?} vs FK {fk:?}");
                model.check_joint_angles(&theta).unwrap();
            }
            let bb = &ws.bounding_box;
            assert!(bb.min <= *p && *p <= bb.max, "sample {k}: {p:?} outside {bb:?}");
        }
        // The other coordinates sit at the centre.
        let centre = m.centre();
        let q = ws.sample_q(12_345);
        for (k, v) in q.iter().enumerate() {
            if ws.axes.iter().all(|a| a.coordinate != k) {
                assert_eq!(*v, centre[k]);
            }
        }
    }

    #[test]
    fn points_stay_within_the_finger_length_of_its_base() {
        let model = HandModel::default_median_male();
        let ws = index_tip(&model, 1.0, 1.0);
        let lengths = model.finger_geometry(Finger::Index).unwrap().lengths;
        let reach: f64 = lengths.iter().sum();
        let (_, base) = model.chain(Finger::Index).neutral_axis(0);
        let far = ws.points.iter().map(|p| (p - base).norm()).fold(0.0, f64::max);
        assert!(far <= reach + 1e-3, "farthest {far} m, reach {reach} m");
        // The straight finger is (nearly) the farthest pose.
        assert!(far > reach - 5e-3, "farthest {far} m, reach {reach} m");
    }

    #[test]
    fn voxel_volume_is_positive_and_follows_the_sampling() {
        let model = HandModel::default_median_male();
        let fine = index_tip(&model, 1.0, 1.0);
        let mid = index_tip(&model, 2.0, 1.0);
        let coarse = index_tip(&model, 4.0, 1.0);
        assert_eq!(mid.sample_count(), 9 * 51 * 16);
        assert_eq!(coarse.sample_count(), 5 * 26 * 9);
        assert!(coarse.volume > 0.0);
        // The 4 deg grid is a subset of the 2 deg grid, itself a subset of the 1 deg grid, and
        // the voxel grid is fixed in the hand frame: the occupied sets nest, and a finer step
        // fills more of the (under-sampled at 1 mm) shell.
        assert!(coarse.occupied_voxels < mid.occupied_voxels);
        assert!(mid.occupied_voxels < fine.occupied_voxels);
        assert_eq!(fine.volume, fine.occupied_voxels as f64 * 1e-9);
        // With voxels larger than the sample spacing the estimate settles: halving the step
        // changes it by little.
        let big_fine = index_tip(&model, 1.0, 5.0);
        let big_mid = index_tip(&model, 2.0, 5.0);
        assert!(big_fine.volume > fine.volume);
        let change = (big_fine.volume - big_mid.volume) / big_fine.volume;
        assert!((0.0..0.1).contains(&change), "relative change {change}");
        // The bounding box does not depend on the voxels and barely on the step.
        assert_eq!(big_fine.bounding_box, fine.bounding_box);
        assert!((coarse.bounding_box.extent() - fine.bounding_box.extent()).amax() < 2e-3);
    }

    #[test]
    fn joint_points_follow_the_joint_frames() {
        let model = HandModel::default_median_male();
        let options = WorkspaceOptions {
            step: 5f64.to_radians(),
            ..WorkspaceOptions::default()
        };
        let ws = sample_workspace(
            &model,
            Modality::Circular,
            Finger::Index,
            WorkspacePoint::Joint(IndexPIP),
            &options,
        )
        .unwrap();
        assert_eq!(ws.sample_count(), 4 * 21 * 7);
        for (k, p) in ws.points.iter().enumerate() {
            let theta = model
                .modality(Modality::Circular)
                .joint_angles(&ws.sample_q(k))
                .unwrap();
            assert_eq!(*p, model.forward(&theta).joint(IndexPIP).translation.vector);
        }
        // The CMC joint centre moves only with the CMC arc: its origin never moves.
        let cmc = sample_workspace(
            &model,
            Modality::Circular,
            Finger::Index,
            WorkspacePoint::Joint(IndexCMC),
            &options,
        )
        .unwrap();
        assert!(cmc.bounding_box.extent().amax() < 1e-12);
        assert_eq!(cmc.occupied_voxels, 1);
    }

    #[test]
    fn a_finger_without_free_coordinates_gives_one_point() {
        let frozen: Vec<Coupling> = Finger::Index
            .joints()
            .iter()
            .map(|&child| Coupling {
                child,
                parent: ThumbMCP,
                k: 0.0,
                b: 0.0,
            })
            .collect();
        let model = HandModel::builder()
            .couplings(Modality::Circular, CouplingSet::custom(frozen))
            .build()
            .unwrap();
        assert_eq!(
            model.modality(Modality::Circular).coordinates_of_finger(Finger::Index),
            0
        );
        let ws = sample_workspace(
            &model,
            Modality::Circular,
            Finger::Index,
            WorkspacePoint::Tip,
            &WorkspaceOptions::default(),
        )
        .unwrap();
        assert_eq!(ws.sample_count(), 1);
        assert!(ws.axes.is_empty());
        assert_eq!(ws.occupied_voxels, 1);
        let neutral = model
            .forward(&crate::kinematics::JointAngles::ZERO)
            .tip(Finger::Index)
            .translation
            .vector;
        assert!((ws.points[0] - neutral).norm() < 1e-15);
    }

    #[test]
    fn a_step_larger_than_a_range_keeps_both_endpoints() {
        assert_eq!(axis_count(0.0, 0.1, 1.0), 2);
        assert_eq!(axis_count(0.0, 0.0, 1.0), 1);
        assert_eq!(axis_count(0.0, 1.0, 0.25), 5);
        assert_eq!(axis_count(0.0, 1.0, 0.3), 5);
        assert_eq!(axis_count(0.0, 1.0, 1e-300), u128::MAX);
        let model = HandModel::default_median_male();
        let ws = index_tip(&model, 180.0, 1.0);
        assert_eq!(ws.sample_count(), 8);
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let model = HandModel::default_median_male();
        let run = |step: f64, voxel_edge: f64, max_samples: usize, point: WorkspacePoint| {
            let options = WorkspaceOptions {
                step,
                voxel_edge,
                max_samples,
            };
            sample_workspace(&model, Modality::Circular, Finger::Index, point, &options)
        };
        let tip = WorkspacePoint::Tip;
        for step in [0.0, -0.01, f64::NAN, f64::INFINITY, 3.2] {
            assert!(
                matches!(run(step, 1e-3, 1_000_000, tip), Err(WorkspaceError::BadStep { .. })),
                "{step}"
            );
        }
        assert!(run(std::f64::consts::PI, 1e-3, 1_000_000, tip).is_ok());
        for edge in [0.0, -1e-3, f64::NAN, f64::INFINITY] {
            assert!(
                matches!(run(0.1, edge, 1_000_000, tip), Err(WorkspaceError::BadVoxelEdge { .. })),
                "{edge}"
            );
        }
        assert!(matches!(
            run(0.1, 1e-300, 1_000_000, tip),
            Err(WorkspaceError::VoxelGridTooFine { .. })
        ));
        assert_eq!(
            run(1f64.to_radians(), 1e-3, 50_000, tip),
            Err(WorkspaceError::TooManySamples {
                count: 50_096,
                limit: 50_000
            })
        );
        assert!(run(1f64.to_radians(), 1e-3, 50_096, tip).is_ok());
        let err = run(1e-9, 1e-3, 1_000_000, tip).unwrap_err();
        assert!(matches!(err, WorkspaceError::TooManySamples { .. }));
        assert!(err.to_string().contains("samples"));
        assert_eq!(
            run(0.1, 1e-3, 1_000_000, WorkspacePoint::Joint(MiddlePIP)),
            Err(WorkspaceError::JointNotInFinger {
                joint: MiddlePIP,
                finger: Finger::Index
            })
        );
    }
}

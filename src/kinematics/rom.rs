//! Range of motion: anatomical limits, modality bounds, patient safe limits, and the effective
//! bounds of the independent coordinates with the constraint behind each (DESIGN.md section 3).

use std::fmt;

use super::coupling::{CouplingSet, Dependency, ResolvedCoupling};
use super::joint::{JOINT_COUNT, JointAngles, JointId};

/// Which layer of the range of motion a limit belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LimitKind {
    Anatomical,
    Modality,
    Safe,
}

impl LimitKind {
    pub const fn name(self) -> &'static str {
        match self {
            LimitKind::Anatomical => "anatomical",
            LimitKind::Modality => "modality",
            LimitKind::Safe => "safe",
        }
    }
}

/// The constraint that produces a bound: a limit of one layer on one joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct LimitSource {
    pub kind: LimitKind,
    pub joint: JointId,
}

impl fmt::Display for LimitSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} limit of {}", self.kind.name(), self.joint)
    }
}

/// A bound value (radians) and its origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bound {
    pub value: f64,
    pub source: LimitSource,
}

/// The effective interval of one independent coordinate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoordinateBounds {
    pub coordinate: JointId,
    pub lower: Bound,
    pub upper: Bound,
}

impl CoordinateBounds {
    pub fn contains(&self, v: f64) -> bool {
        self.lower.value <= v && v <= self.upper.value
    }

    pub fn centre(&self) -> f64 {
        0.5 * (self.lower.value + self.upper.value)
    }
}

/// Per-joint limits of a model: the anatomical envelope and optional patient safe limits.
#[derive(Debug, Clone, PartialEq)]
pub struct JointLimits {
    pub anatomical: [(f64, f64); JOINT_COUNT],
    pub safe: [Option<(f64, f64)>; JOINT_COUNT],
}

impl JointLimits {
    /// The anatomical envelope of one joint.
    pub fn anatomical_range(&self, j: JointId) -> (Bound, Bound) {
        let (lo, hi) = self.anatomical[j.index()];
        let source = LimitSource {
            kind: LimitKind::Anatomical,
            joint: j,
        };
        (Bound { value: lo, source }, Bound { value: hi, source })
    }

    /// Narrows `range` by the joint's safe limits, when it has any.
    fn apply_safe(&self, j: JointId, range: &mut (Bound, Bound)) {
        if let Some((lo, hi)) = self.safe[j.index()] {
            let source = LimitSource {
                kind: LimitKind::Safe,
                joint: j,
            };
            tighten(range, lo, hi, source);
        }
    }

    /// The tightest interval of one joint over the anatomical and safe layers.
    pub fn joint_range(&self, j: JointId) -> (Bound, Bound) {
        let mut range = self.anatomical_range(j);
        self.apply_safe(j, &mut range);
        range
    }

    /// The first joint whose angle lies outside its anatomical or safe range.
    pub fn check(&self, theta: &JointAngles) -> Result<(), RomViolation> {
        for j in JointId::ALL {
            let (lo, hi) = self.joint_range(j);
            check_one(j, theta.get(j), &lo, &hi)?;
        }
        Ok(())
    }
}

/// Intersects a joint's own layers, applied anatomical, then modality, then safe: on a tie the
/// later, more specific layer is named (a clinician learns more from "modality limit" than from
/// the anatomical envelope it coincides with).
fn tighten(range: &mut (Bound, Bound), lo: f64, hi: f64, source: LimitSource) {
    if lo >= range.0.value {
        range.0 = Bound { value: lo, source };
    }
    if hi <= range.1.value {
        range.1 = Bound { value: hi, source };
    }
}

fn check_one(joint: JointId, value: f64, lo: &Bound, hi: &Bound) -> Result<(), RomViolation> {
    if !value.is_finite() {
        return Err(RomViolation {
            joint,
            value,
            limit: *lo,
            side: BoundSide::NotFinite,
        });
    }
    if value < lo.value {
        return Err(RomViolation {
            joint,
            value,
            limit: *lo,
            side: BoundSide::Lower,
        });
    }
    if value > hi.value {
        return Err(RomViolation {
            joint,
            value,
            limit: *hi,
            side: BoundSide::Upper,
        });
    }
    Ok(())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoundSide {
    Lower,
    Upper,
    NotFinite,
}

/// A value outside the range of motion: which joint or coordinate, its value, the binding limit.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub struct RomViolation {
    pub joint: JointId,
    pub value: f64,
    pub limit: Bound,
    pub side: BoundSide,
}

impl fmt::Display for RomViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (relation, bound) = match self.side {
            BoundSide::NotFinite => return write!(f, "{} = {} is not a finite angle", self.joint, self.value),
            BoundSide::Lower => ("below", "lower"),
            BoundSide::Upper => ("above", "upper"),
        };
        write!(
            f,
            "{} = {:.6} rad ({:.3} deg) is {relation} its {bound} bound {:.6} rad ({:.3} deg), set by the {}",
            self.joint,
            self.value,
            self.value.to_degrees(),
            self.limit.value,
            self.limit.value.to_degrees(),
            self.limit.source
        )
    }
}

/// Inconsistent limits found while computing effective bounds.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum RomError {
    #[error("{joint} is frozen at {value} rad, outside its range [{lo}, {hi}] rad")]
    FrozenOutsideLimits {
        joint: JointId,
        value: f64,
        lo: f64,
        hi: f64,
    },
    #[error("the limits leave no range for {coordinate}: lower bound {} ({}) exceeds upper bound {} ({})", lower.value, lower.source, upper.value, upper.source)]
    EmptyRange {
        coordinate: JointId,
        lower: Bound,
        upper: Bound,
    },
}

/// Effective bounds of every independent coordinate: its own anatomical, modality and safe
/// limits intersected with each dependent joint's limits pulled back through
/// `theta_j = a_j q + b_j`.
pub fn effective_bounds(
    resolved: &ResolvedCoupling,
    set: &CouplingSet,
    limits: &JointLimits,
) -> Result<Vec<CoordinateBounds>, RomError> {
    let mut ranges: Vec<(Bound, Bound)> = resolved
        .coordinates()
        .iter()
        .map(|&j| {
            // Layers in order anatomical, modality, safe, so that a tie names the later one.
            let mut range = limits.anatomical_range(j);
            if let Some((lo, hi)) = set.coordinate_bounds(j) {
                let source = LimitSource {
                    kind: LimitKind::Modality,
                    joint: j,
                };
                tighten(&mut range, lo, hi, source);
            }
            limits.apply_safe(j, &mut range);
            range
        })
        .collect();
    for j in JointId::ALL {
        let (lo, hi) = limits.joint_range(j);
        match resolved.dependency(j) {
            Dependency::Independent { .. } => {}
            Dependency::Frozen { value } => {
                // A frozen joint is held, not commanded: it must lie inside the anatomical
                // envelope, but a patient's safe limits (a contracture that keeps a joint from
                // reaching 0, say) must not make the whole model unbuildable.
                let (lo, hi) = limits.anatomical_range(j);
                if value < lo.value || value > hi.value {
                    return Err(RomError::FrozenOutsideLimits {
                        joint: j,
                        value,
                        lo: lo.value,
                        hi: hi.value,
                    });
                }
            }
            Dependency::Coupled { coordinate, a, b } => {
                let (mut plo, mut phi) = ((lo.value - b) / a, (hi.value - b) / a);
                let (mut slo, mut shi) = (lo.source, hi.source);
                if a < 0.0 {
                    std::mem::swap(&mut plo, &mut phi);
                    std::mem::swap(&mut slo, &mut shi);
                }
                let range = &mut ranges[coordinate];
                if plo > range.0.value {
                    range.0 = Bound {
                        value: plo,
                        source: slo,
                    };
                }
                if phi < range.1.value {
                    range.1 = Bound {
                        value: phi,
                        source: shi,
                    };
                }
            }
        }
    }
    resolved
        .coordinates()
        .iter()
        .zip(ranges)
        .map(|(&coordinate, (lower, upper))| {
            if lower.value > upper.value {
                Err(RomError::EmptyRange {
                    coordinate,
                    lower,
                    upper,
                })
            } else {
                Ok(CoordinateBounds {
                    coordinate,
                    lower,
                    upper,
                })
            }
        })
        .collect()
}

/// The first joint that `resolved` freezes at a value outside the patient's safe limits (the
/// anatomical envelope is checked by [`effective_bounds`]). Such a modality still builds, since
/// the model's other modalities stay usable, but no pose of it lies inside the effective ROM
/// (DESIGN.md section 3: a frozen joint requires lo <= b_j <= hi of the model itself), so nothing
/// may be commanded in it.
pub fn frozen_outside_safe(resolved: &ResolvedCoupling, limits: &JointLimits) -> Option<RomViolation> {
    JointId::ALL.into_iter().find_map(|j| match resolved.dependency(j) {
        Dependency::Frozen { value } => {
            let (lo, hi) = limits.joint_range(j);
            check_one(j, value, &lo, &hi).err()
        }
        Dependency::Independent { .. } | Dependency::Coupled { .. } => None,
    })
}

/// Checks `q` against the effective bounds.
pub fn check_coordinates(bounds: &[CoordinateBounds], q: &[f64]) -> Result<(), RomViolation> {
    for (b, &v) in bounds.iter().zip(q) {
        check_one(b.coordinate, v, &b.lower, &b.upper)?;
    }
    Ok(())
}

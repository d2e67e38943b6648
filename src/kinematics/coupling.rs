//! Joint couplings `theta_child = K theta_parent + B` (paper eq. 2.1) and their resolution into
//! `theta = A q + b` over the independent coordinates `q` of a modality.

use std::fmt;
use std::str::FromStr;

use super::defaults::{self, CouplingRow};
use super::joint::{JOINT_COUNT, JointAngles, JointId, UnknownName};

/// The rehabilitation modalities of the paper, each a preset coupling set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Modality {
    Circular,
    Prismatic,
    IndexExercise,
    MiddleExercise,
    RingExercise,
}

impl Modality {
    pub const ALL: [Modality; 5] = [
        Modality::Circular,
        Modality::Prismatic,
        Modality::IndexExercise,
        Modality::MiddleExercise,
        Modality::RingExercise,
    ];

    pub const fn index(self) -> usize {
        self as usize
    }

    /// The preset's name in `couplings.csv`.
    pub const fn name(self) -> &'static str {
        match self {
            Modality::Circular => "circular",
            Modality::Prismatic => "prismatic",
            Modality::IndexExercise => "index_exercise",
            Modality::MiddleExercise => "middle_exercise",
            Modality::RingExercise => "ring_exercise",
        }
    }
}

impl fmt::Display for Modality {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Modality {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Modality::ALL
            .into_iter()
            .find(|m| m.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownName(s.to_owned()))
    }
}

/// `theta_child = k * theta_parent + b` (b in radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coupling {
    pub child: JointId,
    pub parent: JointId,
    pub k: f64,
    pub b: f64,
}

impl Coupling {
    fn from_row(row: &CouplingRow) -> Coupling {
        Coupling {
            child: row.child,
            parent: row.parent,
            k: row.k_num / row.k_den,
            b: row.b_deg.to_radians(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CouplingError {
    #[error("coupling names an unknown joint {0:?}")]
    UnknownJoint(String),
    #[error("coupling of {0} to itself")]
    SelfCoupling(JointId),
    #[error("{child} has two parents ({first} and {second}); a joint follows at most one")]
    TwoParents {
        child: JointId,
        first: JointId,
        second: JointId,
    },
    #[error("couplings form a cycle through {0}")]
    Cycle(JointId),
    #[error("coupling of {child}: K = {k} and B = {b} must be finite, |K| <= 10 and |B| <= pi")]
    BadCoefficient { child: JointId, k: f64, b: f64 },
    #[error("coordinate bounds of {joint}: [{lo}, {hi}] rad must be finite, ordered and within +/- pi")]
    BadCoordinateBounds { joint: JointId, lo: f64, hi: f64 },
}

/// A named or custom set of couplings plus the bounds the modality puts on its independent
/// coordinates (paper Tables 1-3).
#[derive(Debug, Clone, PartialEq)]
pub struct CouplingSet {
    couplings: Vec<Coupling>,
    coordinate_bounds: [Option<(f64, f64)>; JOINT_COUNT],
}

impl CouplingSet {
    /// A preset of `couplings.csv`; independent coordinates get the circular/prismatic bounds of
    /// `joint_limits.csv` (the exercise modalities share them).
    pub fn preset(modality: Modality) -> CouplingSet {
        let extra: &[CouplingRow] = match modality {
            Modality::Circular | Modality::Prismatic => &[],
            Modality::IndexExercise => &defaults::INDEX_EXERCISE_EXTRA,
            Modality::MiddleExercise => &defaults::MIDDLE_EXERCISE_EXTRA,
            Modality::RingExercise => &defaults::RING_EXERCISE_EXTRA,
        };
        let base: &[CouplingRow] = match modality {
            Modality::Prismatic => &defaults::PRISMATIC,
            Modality::Circular | Modality::IndexExercise | Modality::MiddleExercise | Modality::RingExercise => {
                &defaults::CIRCULAR
            }
        };
        // An exercise row replaces a circular row of the same child.
        let mut couplings: Vec<Coupling> = base
            .iter()
            .filter(|row| extra.iter().all(|e| e.child != row.child))
            .map(Coupling::from_row)
            .collect();
        couplings.extend(extra.iter().map(Coupling::from_row));
        CouplingSet::custom(couplings)
    }

    /// Any couplings; coordinate bounds default to the table's circular/prismatic bounds.
    pub fn custom(couplings: Vec<Coupling>) -> CouplingSet {
        let mut coordinate_bounds = [None; JOINT_COUNT];
        for row in &defaults::JOINT_LIMITS {
            coordinate_bounds[row.joint.index()] = row.modality_deg.map(|(lo, hi)| (lo.to_radians(), hi.to_radians()));
        }
        CouplingSet {
            couplings,
            coordinate_bounds,
        }
    }

    /// Couplings given by joint names, `(child, parent, k, b_rad)`.
    pub fn from_named(rows: &[(&str, &str, f64, f64)]) -> Result<CouplingSet, CouplingError> {
        let parse = |name: &str| {
            name.parse::<JointId>()
                .map_err(|_| CouplingError::UnknownJoint(name.to_owned()))
        };
        let couplings = rows
            .iter()
            .map(|&(child, parent, k, b)| {
                Ok(Coupling {
                    child: parse(child)?,
                    parent: parse(parent)?,
                    k,
                    b,
                })
            })
            .collect::<Result<Vec<_>, CouplingError>>()?;
        Ok(CouplingSet::custom(couplings))
    }

    /// Sets (or with `None` removes) the modality bound on a joint when it is independent.
    pub fn with_coordinate_bounds(mut self, joint: JointId, bounds: Option<(f64, f64)>) -> Self {
        self.coordinate_bounds[joint.index()] = bounds;
        self
    }

    pub fn couplings(&self) -> &[Coupling] {
        &self.couplings
    }

    pub fn coordinate_bounds(&self, joint: JointId) -> Option<(f64, f64)> {
        self.coordinate_bounds[joint.index()]
    }

    /// Resolves the couplings to `theta = A q + b`; rejects cycles, two parents, self-couplings
    /// and non-finite coefficients.
    pub fn resolve(&self) -> Result<ResolvedCoupling, CouplingError> {
        for (j, bounds) in JointId::ALL.iter().zip(&self.coordinate_bounds) {
            if let Some((lo, hi)) = *bounds
                && !(lo.is_finite()
                    && hi.is_finite()
                    && lo <= hi
                    && lo >= -std::f64::consts::PI
                    && hi <= std::f64::consts::PI)
            {
                return Err(CouplingError::BadCoordinateBounds { joint: *j, lo, hi });
            }
        }
        let mut parent: [Option<Coupling>; JOINT_COUNT] = [None; JOINT_COUNT];
        for c in &self.couplings {
            if c.child == c.parent {
                return Err(CouplingError::SelfCoupling(c.child));
            }
            if !(c.k.is_finite() && c.b.is_finite() && c.k.abs() <= 10.0 && c.b.abs() <= std::f64::consts::PI) {
                return Err(CouplingError::BadCoefficient {
                    child: c.child,
                    k: c.k,
                    b: c.b,
                });
            }
            if let Some(first) = parent[c.child.index()] {
                return Err(CouplingError::TwoParents {
                    child: c.child,
                    first: first.parent,
                    second: c.parent,
                });
            }
            parent[c.child.index()] = Some(*c);
        }
        let coordinates: Vec<JointId> = JointId::ALL
            .into_iter()
            .filter(|j| parent[j.index()].is_none())
            .collect();
        let mut coordinate_of = [None; JOINT_COUNT];
        for (k, j) in coordinates.iter().enumerate() {
            coordinate_of[j.index()] = Some(k);
        }
        let mut maps = [JointMap {
            coordinate: None,
            a: 0.0,
            b: 0.0,
        }; JOINT_COUNT];
        for j in JointId::ALL {
            // Walk up to the root composing theta = a * theta_root + b; more steps than joints
            // means a cycle.
            let (mut a, mut b, mut at) = (1.0, 0.0, j);
            let mut steps = 0;
            while let Some(c) = parent[at.index()] {
                b += a * c.b;
                a *= c.k;
                at = c.parent;
                steps += 1;
                if steps > JOINT_COUNT {
                    return Err(CouplingError::Cycle(j));
                }
            }
            maps[j.index()] = if a == 0.0 {
                JointMap {
                    coordinate: None,
                    a: 0.0,
                    b,
                }
            } else {
                JointMap {
                    coordinate: coordinate_of[at.index()],
                    a,
                    b,
                }
            };
        }
        Ok(ResolvedCoupling {
            maps,
            coordinates,
            coordinate_of,
        })
    }
}

/// `theta_j = a * q[coordinate] + b`, or the constant `b` when `coordinate` is `None` (frozen).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointMap {
    pub coordinate: Option<usize>,
    pub a: f64,
    pub b: f64,
}

/// How a joint moves in a modality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Dependency {
    Independent { coordinate: usize },
    Coupled { coordinate: usize, a: f64, b: f64 },
    Frozen { value: f64 },
}

/// The resolved form `theta = A q + b`: every joint depends on at most one coordinate.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedCoupling {
    maps: [JointMap; JOINT_COUNT],
    coordinates: Vec<JointId>,
    coordinate_of: [Option<usize>; JOINT_COUNT],
}

impl ResolvedCoupling {
    /// The independent coordinates, in joint order.
    pub fn coordinates(&self) -> &[JointId] {
        &self.coordinates
    }

    /// Index of `joint` in `q` when it is an independent coordinate.
    pub fn coordinate_index(&self, joint: JointId) -> Option<usize> {
        self.coordinate_of[joint.index()]
    }

    pub fn map(&self, joint: JointId) -> JointMap {
        self.maps[joint.index()]
    }

    pub fn dependency(&self, joint: JointId) -> Dependency {
        let m = self.maps[joint.index()];
        match m.coordinate {
            None => Dependency::Frozen { value: m.b },
            Some(c) if self.coordinates[c] == joint => Dependency::Independent { coordinate: c },
            Some(c) => Dependency::Coupled {
                coordinate: c,
                a: m.a,
                b: m.b,
            },
        }
    }

    /// `theta = A q + b`. `q` should hold one value per coordinate (`ModalityModel::joint_angles`
    /// checks); a missing value gives NaN for the joints it drives rather than a panic.
    #[inline]
    pub fn joint_angles(&self, q: &[f64]) -> JointAngles {
        let mut theta = [0.0; JOINT_COUNT];
        for (t, m) in theta.iter_mut().zip(&self.maps) {
            *t = match m.coordinate {
                Some(c) => m.a * q.get(c).copied().unwrap_or(f64::NAN) + m.b,
                None => m.b,
            };
        }
        JointAngles(theta)
    }

    /// The dense `(A, b)` (24 x n and 24), for export and inspection.
    pub fn matrix(&self) -> (Vec<Vec<f64>>, Vec<f64>) {
        let n = self.coordinates.len();
        let mut a = vec![vec![0.0; n]; JOINT_COUNT];
        let mut b = vec![0.0; JOINT_COUNT];
        for (j, m) in self.maps.iter().enumerate() {
            if let Some(c) = m.coordinate {
                a[j][c] = m.a;
            }
            b[j] = m.b;
        }
        (a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use JointId::*;

    #[test]
    fn presets_have_the_papers_coordinates() {
        let circular = CouplingSet::preset(Modality::Circular).resolve().unwrap();
        assert_eq!(
            circular.coordinates(),
            &[
                IndexMCP_FE,
                IndexMCP_AA,
                MiddleMCP_FE,
                RingMCP_FE,
                LittleCMC,
                LittleMCP_FE,
                LittleMCP_AA,
                ThumbTMC_AA,
                ThumbMCP
            ]
        );
        let index = CouplingSet::preset(Modality::IndexExercise).resolve().unwrap();
        assert_eq!(index.coordinates().len(), 7);
        let middle = CouplingSet::preset(Modality::MiddleExercise).resolve().unwrap();
        assert_eq!(
            middle.coordinates(),
            &[
                MiddleMCP_FE,
                LittleCMC,
                LittleMCP_FE,
                LittleMCP_AA,
                ThumbTMC_AA,
                ThumbMCP
            ]
        );
        assert_eq!(middle.dependency(IndexMCP_FE), Dependency::Frozen { value: 0.0 });
        // Middle AA follows the frozen index AA, so it is frozen too.
        assert_eq!(middle.dependency(MiddleMCP_AA), Dependency::Frozen { value: 0.0 });
        let ring = CouplingSet::preset(Modality::RingExercise).resolve().unwrap();
        assert_eq!(ring.coordinates().len(), 5);
    }

    #[test]
    fn chains_compose_slopes_and_offsets() {
        let circular = CouplingSet::preset(Modality::Circular).resolve().unwrap();
        let m = circular.map(IndexCMC);
        assert_eq!(m.coordinate, circular.coordinate_index(LittleCMC));
        assert!((m.a - 1.0 / 3.0).abs() < 1e-15);
        let t = circular.map(ThumbTMC_FE);
        assert!((t.a - 1.1).abs() < 1e-15 && (t.b + 45f64.to_radians()).abs() < 1e-15);
        let q: Vec<f64> = (0..9).map(|i| 0.1 * i as f64).collect();
        let theta = circular.joint_angles(&q);
        let (a, b) = circular.matrix();
        for j in 0..JOINT_COUNT {
            let dense: f64 = a[j].iter().zip(&q).map(|(x, y)| x * y).sum::<f64>() + b[j];
            assert!((dense - theta.0[j]).abs() < 1e-15);
        }
    }

    #[test]
    fn bad_sets_are_rejected() {
        let c = |child, parent, k| Coupling {
            child,
            parent,
            k,
            b: 0.0,
        };
        assert_eq!(
            CouplingSet::custom(vec![c(IndexPIP, IndexPIP, 1.0)]).resolve(),
            Err(CouplingError::SelfCoupling(IndexPIP))
        );
        assert!(matches!(
            CouplingSet::custom(vec![c(IndexPIP, IndexMCP_FE, 1.0), c(IndexPIP, IndexDIP, 1.0)]).resolve(),
            Err(CouplingError::TwoParents { child: IndexPIP, .. })
        ));
        assert!(matches!(
            CouplingSet::custom(vec![
                c(IndexPIP, IndexDIP, 1.0),
                c(IndexDIP, IndexMCP_FE, 1.0),
                c(IndexMCP_FE, IndexPIP, 1.0)
            ])
            .resolve(),
            Err(CouplingError::Cycle(_))
        ));
        assert!(matches!(
            CouplingSet::custom(vec![c(IndexPIP, IndexDIP, f64::NAN)]).resolve(),
            Err(CouplingError::BadCoefficient { .. })
        ));
        assert_eq!(
            CouplingSet::from_named(&[("IndexPIP", "IndexKnuckle", 0.5, 0.0)]),
            Err(CouplingError::UnknownJoint("IndexKnuckle".into()))
        );
        let custom = CouplingSet::from_named(&[("IndexPIP", "IndexMCP_FE", 0.9, 0.1)]).unwrap();
        let r = custom.resolve().unwrap();
        assert_eq!(r.coordinates().len(), 23);
        assert_eq!(r.map(IndexPIP).a, 0.9);
    }
}

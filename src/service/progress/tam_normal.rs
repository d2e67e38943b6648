//! The TAM normal a session is graded against (DESIGN.md section 6: "260 deg, or the unaffected
//! hand when sessions of it exist"), chosen when metrics are read, not when a session closes.
//!
//! Rule: a session of hand H is graded against the other hand's TAM only when the patient's
//! `affected_hands` says exactly H is affected and the other hand has a closed session of the
//! same modality and exercise; the TAM of each finger then comes from the other hand's latest
//! such session (by start time). Every other session, the unaffected hand's own included, is
//! graded against 260 deg (thumb 140 deg).
//!
//! Why at read time: `affected_hands` can change after sessions closed, and the other hand's
//! sessions can come after the affected hand's. Grading stored TAMs on every read keeps all
//! sessions of one hand, modality and exercise on the same normal (a progress series does not
//! mix 260 deg with the other hand's value) and makes a correction of `affected_hands` apply to
//! closed sessions as well. What is stored at close is graded against 260 / 140 deg. The cost: one
//! patient read, and for a patient with one affected hand one listing of the other hand's closed
//! sessions (their metrics come from the metrics cache).

use std::collections::HashMap;

use super::metrics_cache::MetricsCache;
use crate::domain::{AffectedHands, ClinicId, PatientId};
use crate::kinematics::{JOINT_COUNT, Modality, Side};
use crate::progress::{SessionMetrics, graded_tam};
use crate::service::ServiceResult;
use crate::store::{ClosedSessionKey, PatientRepository, SessionFilter, SessionRepository, StoreError};

/// Where stored metrics and what grades them are read from (the server's store, or a database
/// file's for the CLI).
#[derive(Clone, Copy)]
pub struct MetricsReader<'a> {
    pub patients: &'a dyn PatientRepository,
    pub sessions: &'a dyn SessionRepository,
    pub cache: &'a MetricsCache,
    /// Closed sessions one query may cover; a query over more is refused.
    pub max_sessions: u32,
}

/// TAM (deg) per finger (`Finger::index()`) of one closed session.
type FingerTams = [Option<f64>; 5];

/// (min, max) per joint (`JointId::index()`), rad, of one closed session.
pub type JointRanges = [Option<(f64, f64)>; JOINT_COUNT];

/// What one closed session of the unaffected hand gives as a normal.
#[derive(Debug, Clone)]
struct OtherHand {
    tams: FingerTams,
    ranges: JointRanges,
}

/// The latest session of one hand per (modality, exercise).
type TamsByExercise = HashMap<(Modality, String), OtherHand>;

/// The normals of one patient's sessions.
#[derive(Debug, Default)]
pub struct TamNormals {
    /// The one affected hand, and the other hand's latest TAMs per (modality, exercise).
    other_hand: Option<(Side, TamsByExercise)>,
}

impl TamNormals {
    /// Every session against 260 / 140 deg (for answers that carry no metrics).
    pub fn population() -> TamNormals {
        TamNormals::default()
    }

    /// The normals of `patient`'s sessions of the sides for which `graded` is true (the other
    /// sides get the population normal; nothing is read when no side is graded).
    pub async fn load(
        reader: MetricsReader<'_>,
        clinic: ClinicId,
        patient: PatientId,
        graded: impl Fn(Side) -> bool,
    ) -> ServiceResult<TamNormals> {
        if !graded(Side::Right) && !graded(Side::Left) {
            return Ok(TamNormals::population());
        }
        let affected = reader.patients.get_patient(clinic, patient).await?.affected_hands;
        let found = [Side::Right, Side::Left]
            .into_iter()
            .filter(|&s| graded(s))
            .find_map(|s| AffectedHands::tam_reference_for(affected, s).map(|other| (s, other)));
        let Some((side, other)) = found else {
            return Ok(TamNormals::population());
        };
        let tams = latest_tams(reader, clinic, patient, other).await?;
        Ok(TamNormals {
            other_hand: Some((side, tams)),
        })
    }

    /// `m` graded for a session of `side`, `modality` and `exercise`, or
    /// `None` when the stored grading is the right one already.
    pub fn regraded(
        &self,
        side: Side,
        modality: Modality,
        exercise: &str,
        m: &SessionMetrics,
    ) -> Option<SessionMetrics> {
        let tams = self.other_hand_tams(side, modality, exercise);
        let fingers: Vec<_> = m
            .fingers
            .iter()
            .map(|f| graded_tam(f, tams.and_then(|t| t[f.finger.index()])))
            .collect();
        (fingers != m.fingers).then(|| {
            let mut out = m.clone();
            out.fingers = fingers;
            out
        })
    }

    fn other_hand_tams(&self, side: Side, modality: Modality, exercise: &str) -> Option<&FingerTams> {
        let (graded, tams) = self.other_hand.as_ref()?;
        if *graded != side {
            return None;
        }
        tams.get(&(modality, exercise.to_owned())).map(|o| &o.tams)
    }

    /// The unaffected hand's joint ranges for sessions of `side`, `modality` and `exercise`
    /// (its latest closed session of them), when `side` is graded against the other hand.
    pub fn other_hand_ranges(&self, side: Side, modality: Modality, exercise: &str) -> Option<&JointRanges> {
        let (graded, tams) = self.other_hand.as_ref()?;
        if *graded != side {
            return None;
        }
        tams.get(&(modality, exercise.to_owned())).map(|o| &o.ranges)
    }
}

/// The TAMs of the latest closed session of `side` for each (modality, exercise).
async fn latest_tams(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    patient: PatientId,
    side: Side,
) -> ServiceResult<TamsByExercise> {
    let filter = SessionFilter {
        side: Some(side),
        ..SessionFilter::default()
    };
    let keys = reader
        .sessions
        .closed_session_keys(clinic, patient, &filter, u32::MAX)
        .await?;
    // In start order: a later session of the same exercise replaces an earlier one.
    let mut latest = HashMap::new();
    for key in keys {
        latest.insert((key.modality, key.exercise.clone()), key);
    }
    let mut out = HashMap::with_capacity(latest.len());
    for (exercise, key) in latest {
        let m = closed_metrics(reader, clinic, patient, &key).await?;
        let mut tams = [None; 5];
        for f in &m.fingers {
            tams[f.finger.index()] = Some(f.tam_deg);
        }
        let mut ranges = [None; JOINT_COUNT];
        for j in &m.joints {
            if j.min_rad.is_finite() && j.max_rad.is_finite() && j.max_rad > j.min_rad {
                ranges[j.joint.index()] = Some((j.min_rad, j.max_rad));
            }
        }
        out.insert(exercise, OtherHand { tams, ranges });
    }
    Ok(out)
}

/// A closed session's stored metrics, from the cache or read (and cached).
async fn closed_metrics(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    patient: PatientId,
    key: &ClosedSessionKey,
) -> ServiceResult<std::sync::Arc<SessionMetrics>> {
    let cache_key = key.closed_at.map(|at| (patient, key.id, at));
    if let Some(found) = cache_key
        .and_then(|k| reader.cache.get_all([k]))
        .and_then(|v| v.into_iter().next())
    {
        return Ok(found);
    }
    let read_at = reader.cache.generation();
    let record = reader.sessions.get_session(clinic, patient, key.id).await?;
    let m = std::sync::Arc::new(
        record
            .metrics
            .ok_or_else(|| StoreError::Corrupt(format!("closed session {} has no metrics", key.id)))?,
    );
    if let Some(k) = cache_key {
        reader.cache.insert(read_at, k, m.clone());
    }
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::Finger;
    use crate::progress::{FingerMetrics, Smoothness, TamGrade};

    fn finger(finger: Finger, tam_deg: f64) -> FingerMetrics {
        graded_tam(
            &FingerMetrics {
                finger,
                tam_deg,
                tam_normal_deg: 0.0,
                normal_from_other_hand: false,
                tam_percent_of_normal: 0.0,
                tam_grade: TamGrade::Poor,
                strickland_percent: None,
                strickland_grade: None,
            },
            None,
        )
    }

    fn metrics(fingers: Vec<FingerMetrics>) -> SessionMetrics {
        SessionMetrics {
            sample_count: 0,
            duration_s: 0.0,
            joints: Vec::new(),
            fingers,
            smoothness: Smoothness {
                segmentation_rule: String::new(),
                movements: Vec::new(),
                repetitions: 0,
                repetition_rule: String::new(),
                sparc_median: 0.0,
                ldlj_median: 0.0,
            },
            coupling: Vec::new(),
            samples_outside_safe: 0,
            samples_outside_anatomical: 0,
            ik_residual_max_m: 0.0,
            ik_residual_rms_m: 0.0,
        }
    }

    /// Right hand affected; the left hand's circular "fist" TAMs: index 200 deg, middle 0 deg.
    fn right_affected() -> TamNormals {
        let mut tams = HashMap::new();
        tams.insert(
            (Modality::Circular, "fist".to_owned()),
            OtherHand {
                tams: [Some(200.0), Some(0.0), None, None, None],
                ranges: [None; JOINT_COUNT],
            },
        );
        TamNormals {
            other_hand: Some((Side::Right, tams)),
        }
    }

    #[test]
    fn the_affected_hand_is_graded_per_finger_against_the_other_hands_tam() {
        let stored = metrics(vec![
            finger(Finger::Index, 150.0),
            finger(Finger::Middle, 130.0),
            finger(Finger::Ring, 130.0),
        ]);
        let m = right_affected()
            .regraded(Side::Right, Modality::Circular, "fist", &stored)
            .expect("graded against the left hand");
        let index = &m.fingers[0];
        assert!(index.normal_from_other_hand);
        assert_eq!((index.tam_normal_deg, index.tam_percent_of_normal), (200.0, 75.0));
        assert_eq!(index.tam_grade, TamGrade::Good);
        // A zero TAM of the other hand and a finger it lacks: the population normal.
        assert_eq!(m.fingers[1..], stored.fingers[1..]);
        assert_eq!(
            m,
            SessionMetrics {
                fingers: m.fingers.clone(),
                ..stored.clone()
            }
        );
    }

    #[test]
    fn other_sides_other_exercises_and_population_grading_keep_the_stored_grades() {
        let stored = metrics(vec![finger(Finger::Index, 150.0)]);
        let normals = right_affected();
        assert_eq!(normals.regraded(Side::Left, Modality::Circular, "fist", &stored), None);
        assert_eq!(
            normals.regraded(Side::Right, Modality::Circular, "pinch", &stored),
            None
        );
        assert_eq!(
            normals.regraded(Side::Right, Modality::Prismatic, "fist", &stored),
            None
        );
        assert_eq!(
            TamNormals::population().regraded(Side::Right, Modality::Circular, "fist", &stored),
            None
        );
    }

    #[test]
    fn a_session_stored_with_the_other_hand_as_normal_is_graded_against_260_again() {
        let stored = metrics(vec![graded_tam(&finger(Finger::Index, 150.0), Some(200.0))]);
        let m = TamNormals::population()
            .regraded(Side::Right, Modality::Circular, "fist", &stored)
            .expect("regraded");
        assert!(!m.fingers[0].normal_from_other_hand);
        assert_eq!(m.fingers[0].tam_normal_deg, 260.0);
    }
}

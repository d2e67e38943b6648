//! Progress series: one metric followed over a patient's closed sessions (DESIGN.md section 6).
//!
//! Pure: the input is the stored [`SessionMetrics`] of the sessions that matched a progress query,
//! with their resource names and start times; the output mirrors the proto messages
//! `handmodel.v1.MetricSeries` / `WeeklyTrend`. No sample is read.
//!
//! * Each [`MetricSeries`] holds the sessions that have the metric, in start time order; a session
//!   lacking it (joint not measured, finger not complete, no movement found) adds no point.
//! * `baseline` is the first point's value, `change_from_baseline` last minus first (0 with one
//!   point or none).
//! * The trend is the least squares slope per week of `(start_time - first start, value)`
//!   ([`weekly_trend`]), with its standard error. With fewer than 2 points the slope is 0; with
//!   fewer than 3 points the standard error is reported as 0 (it is undefined, and the proto
//!   documents 0). Sessions starting at the same instant are allowed (a tie-tolerant fit is used).
//! * Nothing in the output is NaN or infinite: non-finite stored values add no point.
//!
//! Normal bands ([`normal_band`]) are chosen as follows, in the metric's unit:
//!
//! | metric | band | why |
//! | --- | --- | --- |
//! | TAM % of normal | [75, 100] % | ASSH "good or better" (good >= 75 %, excellent = normal) |
//! | TAM, degrees | [0.75 n, n], n = the latest session's normal (260 long finger, 140 thumb, or the other hand) | same band in degrees |
//! | Strickland % | [70, 100] % | Strickland "good or better" (good >= 70 %, excellent >= 85 %) |
//! | joint range | [0.75 a, a] rad, a = the AAOS normal active arc of the joint clipped to the anatomical envelope (`reference`) | the TAM rule ("good or better" from 75 % of normal) applied to one joint |
//! | joint min / max, and joint range of joints without an AAOS row | none | an extreme angle has no normal band of its own (the default chart shows min-max bars against the arc); the anatomical envelope is where a joint can go, not what is normal |
//! | peak speed, SPARC, LDLJ, repetitions, samples outside safe, coupling ratio | none | no defensible population band for finger exercises |
//!
//! The TAM and Strickland bands use the same "good or better" rule so the two scores read alike;
//! the open-ended ASSH "excellent" band (>= 100 %) cannot be drawn as a finite band. The joint
//! arcs are clipped to the envelope of `HandModel::default_median_male()`, not to the patient's
//! personalised model.

use crate::kinematics::{Finger, JOINT_COUNT, JointId};

use super::input::MetricsError;
use super::reference::aaos_arc_deg;
use super::session_metrics::{CouplingFidelity, FingerMetrics, JointMetrics, SessionMetrics, population_tam_normal};
use super::trend::{SECONDS_PER_WEEK, weekly_trend};

/// TAM "good or better" lower bound, percent of normal (ASSH good >= 75 %).
pub const TAM_GOOD_PERCENT: f64 = 75.0;
/// Strickland "good or better" lower bound, percent of 175 deg (Strickland good >= 70 %).
pub const STRICKLAND_GOOD_PERCENT: f64 = 70.0;

/// Which metric of a session a series follows (proto `handmodel.v1.MetricKind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum MetricKind {
    /// Active range (max - min) of a joint, rad.
    JointRange,
    /// Smallest angle of a joint, rad.
    JointMin,
    /// Largest angle of a joint, rad.
    JointMax,
    /// Peak angular speed of a joint, rad/s.
    JointPeakSpeed,
    /// TAM of a finger, degrees.
    Tam,
    /// TAM as a percentage of the finger's normal.
    TamPercent,
    /// Strickland PIP + DIP score of a long finger, percent of 175 deg.
    StricklandPercent,
    /// Median SPARC over the session's movements (dimensionless).
    Sparc,
    /// Median LDLJ over the session's movements (dimensionless).
    Ldlj,
    /// Repetitions counted in the session.
    Repetitions,
    /// Samples with at least one joint outside its safe limits.
    SamplesOutsideSafe,
    /// Fitted ratio of a coupled joint (the selector's joint, the child) to its parent.
    CouplingRatio,
}

/// What a [`MetricKind`] is measured on, hence what its selector must name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MetricScope {
    /// Needs a joint (joint metrics; the child joint of a coupling ratio).
    Joint,
    /// Needs a finger (TAM, TAM %, Strickland).
    Finger,
    /// One value per session; names neither.
    Session,
}

impl MetricKind {
    pub const ALL: [MetricKind; 12] = [
        MetricKind::JointRange,
        MetricKind::JointMin,
        MetricKind::JointMax,
        MetricKind::JointPeakSpeed,
        MetricKind::Tam,
        MetricKind::TamPercent,
        MetricKind::StricklandPercent,
        MetricKind::Sparc,
        MetricKind::Ldlj,
        MetricKind::Repetitions,
        MetricKind::SamplesOutsideSafe,
        MetricKind::CouplingRatio,
    ];

    /// The per joint kinds, in the order series are listed.
    const JOINT_KINDS: [MetricKind; 4] = [
        MetricKind::JointRange,
        MetricKind::JointMin,
        MetricKind::JointMax,
        MetricKind::JointPeakSpeed,
    ];

    /// The per finger kinds, in the order series are listed.
    const FINGER_KINDS: [MetricKind; 3] = [MetricKind::Tam, MetricKind::TamPercent, MetricKind::StricklandPercent];

    /// The session-wide kinds, in the order series are listed.
    const SESSION_KINDS: [MetricKind; 4] = [
        MetricKind::Sparc,
        MetricKind::Ldlj,
        MetricKind::Repetitions,
        MetricKind::SamplesOutsideSafe,
    ];

    pub const fn scope(self) -> MetricScope {
        match self {
            MetricKind::JointRange
            | MetricKind::JointMin
            | MetricKind::JointMax
            | MetricKind::JointPeakSpeed
            | MetricKind::CouplingRatio => MetricScope::Joint,
            MetricKind::Tam | MetricKind::TamPercent | MetricKind::StricklandPercent => MetricScope::Finger,
            MetricKind::Sparc | MetricKind::Ldlj | MetricKind::Repetitions | MetricKind::SamplesOutsideSafe => {
                MetricScope::Session
            }
        }
    }

    /// Unit of the values: "rad", "rad/s", "deg", "%", "1" (dimensionless) or "samples".
    pub const fn unit(self) -> &'static str {
        match self {
            MetricKind::JointRange | MetricKind::JointMin | MetricKind::JointMax => "rad",
            MetricKind::JointPeakSpeed => "rad/s",
            MetricKind::Tam => "deg",
            MetricKind::TamPercent | MetricKind::StricklandPercent => "%",
            MetricKind::Sparc | MetricKind::Ldlj | MetricKind::Repetitions | MetricKind::CouplingRatio => "1",
            MetricKind::SamplesOutsideSafe => "samples",
        }
    }

    /// Human name of the kind, as used in labels.
    pub const fn name(self) -> &'static str {
        match self {
            MetricKind::JointRange => "range",
            MetricKind::JointMin => "min",
            MetricKind::JointMax => "max",
            MetricKind::JointPeakSpeed => "peak speed",
            MetricKind::Tam => "TAM",
            MetricKind::TamPercent => "TAM % of normal",
            MetricKind::StricklandPercent => "Strickland",
            MetricKind::Sparc => "SPARC",
            MetricKind::Ldlj => "LDLJ",
            MetricKind::Repetitions => "repetitions",
            MetricKind::SamplesOutsideSafe => "samples outside safe ROM",
            MetricKind::CouplingRatio => "coupling ratio",
        }
    }
}

/// One metric to follow (proto `handmodel.v1.MetricSelector`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MetricSelector {
    pub kind: MetricKind,
    /// Joint kinds and [`MetricKind::CouplingRatio`] (the child joint).
    pub joint: Option<JointId>,
    /// Finger kinds.
    pub finger: Option<Finger>,
}

/// Why a [`MetricSelector`] does not name one metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SelectorError {
    /// A joint kind (or a coupling ratio) without its joint.
    #[error("metric {} needs a joint", .kind.name())]
    MissingJoint { kind: MetricKind },
    /// A finger kind without its finger.
    #[error("metric {} needs a finger", .kind.name())]
    MissingFinger { kind: MetricKind },
    /// A finger or session-wide kind that names a joint.
    #[error("metric {} takes no joint, got {joint}", .kind.name())]
    UnexpectedJoint { kind: MetricKind, joint: JointId },
    /// A session-wide kind that names a finger.
    #[error("metric {} takes no finger, got {finger}", .kind.name())]
    UnexpectedFinger { kind: MetricKind, finger: Finger },
    /// A joint kind whose finger is not the joint's finger.
    #[error("joint {joint} is not on finger {finger}")]
    FingerMismatch { joint: JointId, finger: Finger },
    /// Strickland is defined for the four long fingers only.
    #[error("metric {} is not defined for the thumb", .kind.name())]
    NotDefinedForThumb { kind: MetricKind },
}

impl MetricSelector {
    pub const fn joint(kind: MetricKind, joint: JointId) -> Self {
        Self {
            kind,
            joint: Some(joint),
            finger: None,
        }
    }

    pub const fn finger(kind: MetricKind, finger: Finger) -> Self {
        Self {
            kind,
            joint: None,
            finger: Some(finger),
        }
    }

    pub const fn session(kind: MetricKind) -> Self {
        Self {
            kind,
            joint: None,
            finger: None,
        }
    }

    /// Checks the selector names what its kind needs and nothing contradictory. A joint kind may
    /// also name the joint's own finger (redundant, accepted).
    pub fn validate(&self) -> Result<(), SelectorError> {
        let kind = self.kind;
        match kind.scope() {
            MetricScope::Joint => {
                let joint = self.joint.ok_or(SelectorError::MissingJoint { kind })?;
                match self.finger {
                    Some(finger) if finger != joint.finger() => Err(SelectorError::FingerMismatch { joint, finger }),
                    _ => Ok(()),
                }
            }
            MetricScope::Finger => {
                if let Some(joint) = self.joint {
                    return Err(SelectorError::UnexpectedJoint { kind, joint });
                }
                let finger = self.finger.ok_or(SelectorError::MissingFinger { kind })?;
                if kind == MetricKind::StricklandPercent && finger == Finger::Thumb {
                    return Err(SelectorError::NotDefinedForThumb { kind });
                }
                Ok(())
            }
            MetricScope::Session => match (self.joint, self.finger) {
                (Some(joint), _) => Err(SelectorError::UnexpectedJoint { kind, joint }),
                (None, Some(finger)) => Err(SelectorError::UnexpectedFinger { kind, finger }),
                (None, None) => Ok(()),
            },
        }
    }

    /// The validated selector in canonical form: only the field its kind needs is set.
    pub fn normalized(&self) -> Result<Self, SelectorError> {
        self.validate()?;
        Ok(match self.kind.scope() {
            MetricScope::Joint => Self { finger: None, ..*self },
            MetricScope::Finger | MetricScope::Session => *self,
        })
    }

    /// Unit of the metric's values.
    pub const fn unit(&self) -> &'static str {
        self.kind.unit()
    }

    /// A short label, e.g. "IndexPIP range", "Index TAM", "SPARC".
    pub fn label(&self) -> String {
        match (self.joint, self.finger) {
            (Some(j), _) => format!("{j} {}", self.kind.name()),
            (None, Some(f)) => format!("{f} {}", self.kind.name()),
            (None, None) => self.kind.name().to_owned(),
        }
    }
}

impl std::fmt::Display for MetricSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.label())
    }
}

/// One closed session as a progress query sees it.
#[derive(Debug, Clone, Copy)]
pub struct SessionPoint<'a> {
    /// Resource name, "patients/{p}/sessions/{s}".
    pub session: &'a str,
    /// Start time, unix seconds.
    pub start_time_s: f64,
    pub metrics: &'a SessionMetrics,
}

/// One session's value of a metric.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesPoint {
    pub session: String,
    /// Unix seconds.
    pub start_time_s: f64,
    pub value: f64,
}

/// Least squares trend per week (proto `handmodel.v1.WeeklyTrend`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeeklyTrend {
    /// Metric units per week; 0 with fewer than 2 points.
    pub slope_per_week: f64,
    /// Standard error of the slope; 0 with fewer than 3 points.
    pub slope_stderr: f64,
    /// Number of points fitted.
    pub points: u32,
}

impl WeeklyTrend {
    const NONE: WeeklyTrend = WeeklyTrend {
        slope_per_week: 0.0,
        slope_stderr: 0.0,
        points: 0,
    };
}

/// One metric over sessions (proto `handmodel.v1.MetricSeries`).
#[derive(Debug, Clone, PartialEq)]
pub struct MetricSeries {
    /// The metric, in canonical form ([`MetricSelector::normalized`]).
    pub metric: MetricSelector,
    pub unit: &'static str,
    /// Sessions that have the metric, in start time order.
    pub points: Vec<SeriesPoint>,
    /// First point's value (0 without points).
    pub baseline: f64,
    /// Last minus first (0 with fewer than 2 points).
    pub change_from_baseline: f64,
    pub trend: WeeklyTrend,
    /// `(low, high)` in `unit`, when the metric has one (see the module table).
    pub normal_band: Option<(f64, f64)>,
}

impl MetricSeries {
    /// The metric's label with its unit, e.g. "Index TAM [deg]".
    pub fn label_with_unit(&self) -> String {
        format!("{} [{}]", self.metric.label(), self.unit)
    }
}

/// A session's metrics indexed by joint and finger, so each lookup is O(1).
struct Indexed<'a> {
    point: &'a SessionPoint<'a>,
    joints: [Option<&'a JointMetrics>; JOINT_COUNT],
    fingers: [Option<&'a FingerMetrics>; 5],
    coupling: [Option<&'a CouplingFidelity>; JOINT_COUNT],
}

impl<'a> Indexed<'a> {
    fn new(point: &'a SessionPoint<'a>) -> Self {
        let m = point.metrics;
        let mut joints = [None; JOINT_COUNT];
        for j in &m.joints {
            joints[j.joint.index()].get_or_insert(j);
        }
        let mut fingers = [None; 5];
        for f in &m.fingers {
            fingers[f.finger.index()].get_or_insert(f);
        }
        let mut coupling = [None; JOINT_COUNT];
        for c in &m.coupling {
            coupling[c.child.index()].get_or_insert(c);
        }
        Self {
            point,
            joints,
            fingers,
            coupling,
        }
    }

    /// The session's value of a (canonical) metric, if it has a finite one.
    fn value(&self, sel: &MetricSelector) -> Option<f64> {
        let m = self.point.metrics;
        let joint = || sel.joint.and_then(|j| self.joints[j.index()]);
        let finger = || sel.finger.and_then(|f| self.fingers[f.index()]);
        let has_movements = !m.smoothness.movements.is_empty();
        let v = match sel.kind {
            MetricKind::JointRange => joint()?.range_rad,
            MetricKind::JointMin => joint()?.min_rad,
            MetricKind::JointMax => joint()?.max_rad,
            MetricKind::JointPeakSpeed => joint()?.peak_speed_rad_s,
            MetricKind::Tam => finger()?.tam_deg,
            MetricKind::TamPercent => finger()?.tam_percent_of_normal,
            MetricKind::StricklandPercent => finger()?.strickland_percent?,
            // The stored medians are 0 without movements, which is not a smoothness value.
            MetricKind::Sparc => has_movements.then_some(m.smoothness.sparc_median)?,
            MetricKind::Ldlj => has_movements.then_some(m.smoothness.ldlj_median)?,
            MetricKind::Repetitions => f64::from(m.smoothness.repetitions),
            MetricKind::SamplesOutsideSafe => m.samples_outside_safe as f64,
            MetricKind::CouplingRatio => sel.joint.and_then(|j| self.coupling[j.index()])?.fitted_ratio,
        };
        v.is_finite().then_some(v)
    }
}

/// Builds the progress series of `selectors` over `sessions`.
///
/// `sessions` are sorted by start time here (stable: equal times keep the input order); sessions
/// with a non-finite start time are left out.
///
/// With `selectors` empty, every metric that at least one session has is followed, in this order:
/// per finger (Finger order) TAM, TAM %, Strickland; per joint (JointId order) range, min, max,
/// peak speed; coupling ratios per child joint; then SPARC, LDLJ, repetitions and samples outside
/// safe. `finger` and `joint` then restrict that list: a finger filter keeps the finger metrics
/// of that finger and the joint metrics and coupling ratios of its joints; a joint filter keeps
/// the joint metrics of that joint and the coupling ratio whose child it is; both keep what both
/// keep; either drops the session-wide metrics.
///
/// With `selectors` given, `finger` and `joint` are ignored and one series is returned per
/// distinct selector in canonical form, in the given order, even one without points; selectors
/// that fail [`MetricSelector::validate`] are skipped (the API rejects them first).
pub fn build_series(
    sessions: &[SessionPoint],
    selectors: &[MetricSelector],
    finger: Option<Finger>,
    joint: Option<JointId>,
) -> Vec<MetricSeries> {
    let mut ordered: Vec<&SessionPoint> = sessions.iter().filter(|s| s.start_time_s.is_finite()).collect();
    ordered.sort_by(|a, b| a.start_time_s.total_cmp(&b.start_time_s));
    let indexed: Vec<Indexed> = ordered.into_iter().map(Indexed::new).collect();

    let chosen = if selectors.is_empty() {
        available(&indexed, finger, joint)
    } else {
        let mut chosen: Vec<MetricSelector> = Vec::with_capacity(selectors.len());
        for sel in selectors.iter().filter_map(|s| s.normalized().ok()) {
            if !chosen.contains(&sel) {
                chosen.push(sel);
            }
        }
        chosen
    };
    chosen.iter().map(|sel| series_of(&indexed, *sel)).collect()
}

/// Every metric some session has, filtered (see [`build_series`]).
fn available(sessions: &[Indexed], finger: Option<Finger>, joint: Option<JointId>) -> Vec<MetricSelector> {
    let mut out = Vec::new();
    if sessions.is_empty() {
        return out;
    }
    let keep_joint = |j: JointId| joint.is_none_or(|want| want == j) && finger.is_none_or(|f| f == j.finger());

    if joint.is_none() {
        for f in Finger::ALL.into_iter().filter(|&f| finger.is_none_or(|want| want == f)) {
            for kind in MetricKind::FINGER_KINDS {
                let sel = MetricSelector::finger(kind, f);
                if sessions.iter().any(|s| s.value(&sel).is_some()) {
                    out.push(sel);
                }
            }
        }
    }
    for j in JointId::ALL.into_iter().filter(|&j| keep_joint(j)) {
        if sessions.iter().any(|s| s.joints[j.index()].is_some()) {
            for kind in MetricKind::JOINT_KINDS {
                let sel = MetricSelector::joint(kind, j);
                if sessions.iter().any(|s| s.value(&sel).is_some()) {
                    out.push(sel);
                }
            }
        }
    }
    for j in JointId::ALL.into_iter().filter(|&j| keep_joint(j)) {
        let sel = MetricSelector::joint(MetricKind::CouplingRatio, j);
        if sessions.iter().any(|s| s.value(&sel).is_some()) {
            out.push(sel);
        }
    }
    if finger.is_none() && joint.is_none() {
        for kind in MetricKind::SESSION_KINDS {
            let sel = MetricSelector::session(kind);
            if sessions.iter().any(|s| s.value(&sel).is_some()) {
                out.push(sel);
            }
        }
    }
    out
}

fn series_of(sessions: &[Indexed], metric: MetricSelector) -> MetricSeries {
    let mut points = Vec::with_capacity(sessions.len());
    let mut last_tam_normal = None;
    for s in sessions {
        if let Some(value) = s.value(&metric) {
            points.push(SeriesPoint {
                session: s.point.session.to_owned(),
                start_time_s: s.point.start_time_s,
                value,
            });
            if metric.kind == MetricKind::Tam {
                last_tam_normal = metric
                    .finger
                    .and_then(|f| s.fingers[f.index()])
                    .map(|f| f.tam_normal_deg);
            }
        }
    }
    let (baseline, change_from_baseline) = match (points.first(), points.last()) {
        (Some(first), Some(last)) => (first.value, last.value - first.value),
        _ => (0.0, 0.0),
    };
    let trend = trend_of(&points);
    let normal_band = match metric.kind {
        MetricKind::Tam => last_tam_normal
            .filter(|n| n.is_finite() && *n > 0.0)
            .map(|n| (n * TAM_GOOD_PERCENT / 100.0, n)),
        MetricKind::JointRange
        | MetricKind::JointMin
        | MetricKind::JointMax
        | MetricKind::JointPeakSpeed
        | MetricKind::TamPercent
        | MetricKind::StricklandPercent
        | MetricKind::Sparc
        | MetricKind::Ldlj
        | MetricKind::Repetitions
        | MetricKind::SamplesOutsideSafe
        | MetricKind::CouplingRatio => normal_band(&metric),
    };
    MetricSeries {
        metric,
        unit: metric.kind.unit(),
        points,
        baseline,
        change_from_baseline,
        trend,
        normal_band,
    }
}

/// The normal band of a metric that does not depend on the sessions (see the module table). TAM in
/// degrees depends on the finger's normal, which the sessions store; this returns the band for
/// the default normal (260 deg long finger, 140 deg thumb).
pub fn normal_band(metric: &MetricSelector) -> Option<(f64, f64)> {
    match metric.kind {
        MetricKind::TamPercent => Some((TAM_GOOD_PERCENT, 100.0)),
        MetricKind::StricklandPercent => Some((STRICKLAND_GOOD_PERCENT, 100.0)),
        MetricKind::Tam => {
            let normal = population_tam_normal(metric.finger?);
            Some((normal * TAM_GOOD_PERCENT / 100.0, normal))
        }
        MetricKind::JointRange => {
            let (lo, hi) = aaos_arc_deg(metric.joint?)?;
            let arc = (hi - lo).to_radians();
            Some((arc * JOINT_GOOD_FRACTION, arc))
        }
        MetricKind::JointMin
        | MetricKind::JointMax
        | MetricKind::JointPeakSpeed
        | MetricKind::Sparc
        | MetricKind::Ldlj
        | MetricKind::Repetitions
        | MetricKind::SamplesOutsideSafe
        | MetricKind::CouplingRatio => None,
    }
}

/// A joint range band's lower bound as a fraction of the normal arc (the TAM rule).
pub const JOINT_GOOD_FRACTION: f64 = 0.75;

/// The weekly trend of a series, with the conventions of the module doc.
fn trend_of(points: &[SeriesPoint]) -> WeeklyTrend {
    let n = points.len();
    if n < 2 {
        return WeeklyTrend {
            points: n as u32,
            ..WeeklyTrend::NONE
        };
    }
    let t0 = points[0].start_time_s;
    let t: Vec<f64> = points.iter().map(|p| p.start_time_s - t0).collect();
    let v: Vec<f64> = points.iter().map(|p| p.value).collect();
    let (slope, stderr) = match weekly_trend(&t, &v) {
        Ok(trend) => (trend.slope_per_week, trend.std_error),
        // Sessions starting at the same instant: weekly_trend wants strictly increasing times.
        Err(MetricsError::TimesNotIncreasing { .. } | MetricsError::InvalidParameter(_)) => ols_allowing_ties(&t, &v),
        Err(_) => (0.0, 0.0),
    };
    let finite_or_zero = |x: f64| if x.is_finite() { x } else { 0.0 };
    WeeklyTrend {
        slope_per_week: finite_or_zero(slope),
        // NaN with exactly 2 points: reported as 0.
        slope_stderr: if n < 3 { 0.0 } else { finite_or_zero(stderr) },
        points: n as u32,
    }
}

/// The same fit as [`weekly_trend`] for non-decreasing times with ties; (0, 0) when every time
/// is the same.
fn ols_allowing_ties(t: &[f64], v: &[f64]) -> (f64, f64) {
    let n = t.len() as f64;
    let weeks: Vec<f64> = t.iter().map(|x| x / SECONDS_PER_WEEK).collect();
    let mean_x = weeks.iter().sum::<f64>() / n;
    let mean_y = v.iter().sum::<f64>() / n;
    let sxx: f64 = weeks.iter().map(|x| (x - mean_x).powi(2)).sum();
    if sxx <= 0.0 {
        return (0.0, 0.0);
    }
    let sxy: f64 = weeks.iter().zip(v).map(|(x, y)| (x - mean_x) * (y - mean_y)).sum();
    let slope = sxy / sxx;
    let intercept = mean_y - slope * mean_x;
    if t.len() < 3 {
        return (slope, 0.0);
    }
    let ssr: f64 = weeks
        .iter()
        .zip(v)
        .map(|(x, y)| (y - intercept - slope * x).powi(2))
        .sum();
    (slope, (ssr / (n - 2.0) / sxx).sqrt())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::progress::clinical::{StricklandGrade, TamGrade};
    use crate::progress::session_metrics::{Movement, Smoothness};

    const T0: f64 = 1_735_689_600.0; // 2025-01-01T00:00:00Z

    /// Long finger joints that make up TAM / Strickland.
    fn tam_joints(f: Finger) -> [JointId; 3] {
        match f {
            Finger::Index => [JointId::IndexMCP_FE, JointId::IndexPIP, JointId::IndexDIP],
            Finger::Middle => [JointId::MiddleMCP_FE, JointId::MiddlePIP, JointId::MiddleDIP],
            Finger::Ring => [JointId::RingMCP_FE, JointId::RingPIP, JointId::RingDIP],
            Finger::Little => [JointId::LittleMCP_FE, JointId::LittlePIP, JointId::LittleDIP],
            Finger::Thumb => [JointId::ThumbMCP, JointId::ThumbIP, JointId::ThumbIP],
        }
    }

    /// A session measuring `fingers`, with TAM `tam_deg` on each, split over MCP/PIP/DIP.
    pub(crate) fn session_metrics(fingers: &[Finger], tam_deg: f64, movements: usize) -> SessionMetrics {
        let mut joints = Vec::new();
        let mut finger_metrics = Vec::new();
        let mut coupling = Vec::new();
        for &f in fingers {
            let share = [85.0 / 260.0, 110.0 / 260.0, 65.0 / 260.0];
            for (j, s) in f.joints().iter().zip([0.0, share[0], 0.1, share[1], share[2]]) {
                let max = (tam_deg * s).to_radians();
                joints.push(JointMetrics {
                    joint: *j,
                    min_rad: 0.0,
                    max_rad: max,
                    range_rad: max,
                    peak_speed_rad_s: 2.0 + max,
                    outside_safe: 0,
                    outside_anatomical: 0,
                });
            }
            let normal = if f == Finger::Thumb { 140.0 } else { 260.0 };
            let long = f != Finger::Thumb;
            finger_metrics.push(FingerMetrics {
                finger: f,
                tam_deg,
                tam_normal_deg: normal,
                normal_from_other_hand: false,
                tam_percent_of_normal: 100.0 * tam_deg / normal,
                tam_grade: TamGrade::Good,
                strickland_percent: long.then_some(100.0 * tam_deg * (175.0 / 260.0) / 175.0),
                strickland_grade: long.then_some(StricklandGrade::Good),
            });
            let [parent, pip, dip] = tam_joints(f);
            for child in [pip, dip] {
                coupling.push(CouplingFidelity {
                    child,
                    parent,
                    fitted_ratio: 0.8,
                    model_ratio: 0.75,
                    r_squared: 0.95,
                });
            }
        }
        joints.sort_by_key(|j| j.joint);
        let movements: Vec<Movement> = (0..movements)
            .map(|k| Movement {
                start_s: k as f64,
                end_s: k as f64 + 0.8,
                sparc: -1.6,
                ldlj: -7.0,
                peak_speed_rad_s: 3.0,
            })
            .collect();
        SessionMetrics {
            sample_count: 1000,
            duration_s: 10.0,
            joints,
            fingers: finger_metrics,
            smoothness: Smoothness {
                segmentation_rule: "test".into(),
                repetitions: movements.len() as u32,
                repetition_rule: "test".into(),
                sparc_median: if movements.is_empty() { 0.0 } else { -1.6 },
                ldlj_median: if movements.is_empty() { 0.0 } else { -7.0 },
                movements,
            },
            coupling,
            samples_outside_safe: 3,
            samples_outside_anatomical: 0,
            ik_residual_max_m: 0.0,
            ik_residual_rms_m: 0.0,
        }
    }

    fn names(n: usize) -> Vec<String> {
        (0..n).map(|k| format!("patients/p1/sessions/s{k}")).collect()
    }

    fn points<'a>(names: &'a [String], times: &[f64], metrics: &'a [SessionMetrics]) -> Vec<SessionPoint<'a>> {
        names
            .iter()
            .zip(times)
            .zip(metrics)
            .map(|((n, t), m)| SessionPoint {
                session: n,
                start_time_s: *t,
                metrics: m,
            })
            .collect()
    }

    fn all_finite(series: &[MetricSeries]) -> bool {
        series.iter().all(|s| {
            let band_ok = s
                .normal_band
                .is_none_or(|(lo, hi)| lo.is_finite() && hi.is_finite() && lo <= hi);
            band_ok
                && s.baseline.is_finite()
                && s.change_from_baseline.is_finite()
                && s.trend.slope_per_week.is_finite()
                && s.trend.slope_stderr.is_finite()
                && s.points
                    .iter()
                    .all(|p| p.value.is_finite() && p.start_time_s.is_finite())
        })
    }

    /// Small symmetric deterministic noise in [-a, a].
    fn noise(k: usize, a: f64) -> f64 {
        let x = ((k as u64).wrapping_mul(2_654_435_761) % 1000) as f64 / 999.0;
        a * (2.0 * x - 1.0)
    }

    #[test]
    fn growing_tam_gives_the_constructed_weekly_slope() {
        let n = 10;
        let names = names(n);
        // Weekly sessions with a few hours of jitter; TAM grows 6 deg per week plus +-0.5 deg.
        let times: Vec<f64> = (0..n)
            .map(|k| T0 + k as f64 * SECONDS_PER_WEEK + noise(k + 3, 4.0 * 3600.0))
            .collect();
        let metrics: Vec<SessionMetrics> = (0..n)
            .map(|k| {
                let weeks = (times[k] - times[0]) / SECONDS_PER_WEEK;
                session_metrics(&[Finger::Index], 150.0 + 6.0 * weeks + noise(k, 0.5), 3)
            })
            .collect();
        let pts = points(&names, &times, &metrics);
        let tam = MetricSelector::finger(MetricKind::Tam, Finger::Index);
        let out = build_series(&pts, &[tam], None, None);
        assert_eq!(out.len(), 1);
        let s = &out[0];
        assert_eq!(s.unit, "deg");
        assert_eq!(s.points.len(), n);
        assert_eq!(s.trend.points, n as u32);
        assert!((s.trend.slope_per_week - 6.0).abs() < 0.1, "{:?}", s.trend);
        assert!(
            s.trend.slope_stderr > 0.0 && s.trend.slope_stderr < 0.1,
            "{:?}",
            s.trend
        );
        assert!((s.trend.slope_per_week - 6.0).abs() < 3.0 * s.trend.slope_stderr);
        assert_eq!(s.baseline, metrics[0].fingers[0].tam_deg);
        assert!(
            (s.change_from_baseline - (metrics[9].fingers[0].tam_deg - metrics[0].fingers[0].tam_deg)).abs() < 1e-12
        );
        assert_eq!(s.normal_band, Some((195.0, 260.0)));

        // Exact growth: the slope is the construction and the standard error vanishes.
        let times: Vec<f64> = (0..n).map(|k| T0 + k as f64 * SECONDS_PER_WEEK).collect();
        let metrics: Vec<SessionMetrics> = (0..n)
            .map(|k| session_metrics(&[Finger::Index], 150.0 + 6.0 * k as f64, 3))
            .collect();
        let pts = points(&names, &times, &metrics);
        let s = &build_series(&pts, &[tam], None, None)[0];
        assert!((s.trend.slope_per_week - 6.0).abs() < 1e-9);
        assert!(s.trend.slope_stderr < 1e-9);
        assert!((s.change_from_baseline - 54.0).abs() < 1e-9);
    }

    #[test]
    fn flat_patient_has_zero_slope_within_two_standard_errors() {
        let n = 10;
        let names = names(n);
        let times: Vec<f64> = (0..n).map(|k| T0 + k as f64 * SECONDS_PER_WEEK).collect();
        for (amp, pattern) in [(1.0, 0usize), (2.0, 1)] {
            let metrics: Vec<SessionMetrics> = (0..n)
                .map(|k| {
                    let e = if pattern == 0 {
                        if k % 2 == 0 { amp } else { -amp }
                    } else {
                        noise(k + 11, amp)
                    };
                    session_metrics(&[Finger::Middle], 200.0 + e, 2)
                })
                .collect();
            let pts = points(&names, &times, &metrics);
            let s = &build_series(
                &pts,
                &[MetricSelector::finger(MetricKind::Tam, Finger::Middle)],
                None,
                None,
            )[0];
            assert!(s.trend.slope_stderr > 0.0);
            assert!(
                s.trend.slope_per_week.abs() <= 2.0 * s.trend.slope_stderr,
                "{:?} with amplitude {amp}",
                s.trend
            );
        }
    }

    #[test]
    fn baseline_change_and_short_series() {
        let names = names(3);
        let times = [T0, T0 + 86_400.0, T0 + 3.0 * 86_400.0];
        let metrics: Vec<SessionMetrics> = [100.0, 120.0, 130.0]
            .iter()
            .map(|&t| session_metrics(&[Finger::Index], t, 1))
            .collect();
        let tam = MetricSelector::finger(MetricKind::Tam, Finger::Index);

        let one = build_series(&points(&names[..1], &times[..1], &metrics[..1]), &[tam], None, None);
        assert_eq!(one[0].baseline, 100.0);
        assert_eq!(one[0].change_from_baseline, 0.0);
        assert_eq!(
            one[0].trend,
            WeeklyTrend {
                slope_per_week: 0.0,
                slope_stderr: 0.0,
                points: 1
            }
        );

        // Two points: slope defined, standard error NaN in weekly_trend, reported 0.
        let two = build_series(&points(&names[..2], &times[..2], &metrics[..2]), &[tam], None, None);
        assert!((two[0].trend.slope_per_week - 20.0 * 7.0).abs() < 1e-9);
        assert_eq!(two[0].trend.slope_stderr, 0.0);
        assert_eq!(two[0].change_from_baseline, 20.0);

        let three = build_series(&points(&names, &times, &metrics), &[tam], None, None);
        assert_eq!(three[0].baseline, 100.0);
        assert_eq!(three[0].change_from_baseline, 30.0);
        assert!(three[0].trend.slope_stderr > 0.0);
        assert_eq!(three[0].points[2].session, "patients/p1/sessions/s2");

        // No sessions at all.
        let none = build_series(&[], &[tam], None, None);
        assert_eq!(none.len(), 1);
        assert!(none[0].points.is_empty());
        assert_eq!((none[0].baseline, none[0].trend.points), (0.0, 0));
        assert!(build_series(&[], &[], None, None).is_empty());
    }

    #[test]
    fn sessions_are_sorted_stably_and_ties_are_fitted() {
        let names = names(4);
        let times = [
            T0 + 2.0 * SECONDS_PER_WEEK,
            T0,
            T0 + SECONDS_PER_WEEK,
            T0 + SECONDS_PER_WEEK,
        ];
        let metrics: Vec<SessionMetrics> = [120.0, 100.0, 110.0, 111.0]
            .iter()
            .map(|&t| session_metrics(&[Finger::Index], t, 1))
            .collect();
        let pts = points(&names, &times, &metrics);
        let s = &build_series(
            &pts,
            &[MetricSelector::finger(MetricKind::Tam, Finger::Index)],
            None,
            None,
        )[0];
        let order: Vec<&str> = s.points.iter().map(|p| p.session.as_str()).collect();
        assert_eq!(
            order,
            [
                "patients/p1/sessions/s1",
                "patients/p1/sessions/s2",
                "patients/p1/sessions/s3",
                "patients/p1/sessions/s0"
            ]
        );
        assert_eq!(s.baseline, 100.0);
        assert_eq!(s.change_from_baseline, 20.0);
        // OLS with the tie: x = 0, 1, 1, 2 weeks, y = 100, 110, 111, 120 -> slope 20 / 2 = 10.
        assert!((s.trend.slope_per_week - 10.0).abs() < 1e-9, "{:?}", s.trend);
        assert!(s.trend.slope_stderr > 0.0 && s.trend.slope_stderr.is_finite());

        // All at one instant: no interval, slope 0.
        let same = [T0; 4];
        let pts = points(&names, &same, &metrics);
        let s = &build_series(
            &pts,
            &[MetricSelector::finger(MetricKind::Tam, Finger::Index)],
            None,
            None,
        )[0];
        assert_eq!(
            (s.trend.slope_per_week, s.trend.slope_stderr, s.trend.points),
            (0.0, 0.0, 4)
        );
    }

    #[test]
    fn the_tie_tolerant_fit_matches_weekly_trend() {
        let t: Vec<f64> = (0..7).map(|k| k as f64 * 86_400.0 * 3.0).collect();
        let v: Vec<f64> = (0..7).map(|k| 1.0 + 0.3 * k as f64 + noise(k, 0.2)).collect();
        let reference = weekly_trend(&t, &v).unwrap();
        let (slope, se) = ols_allowing_ties(&t, &v);
        assert!((slope - reference.slope_per_week).abs() < 1e-12);
        assert!((se - reference.std_error).abs() < 1e-12);
    }

    #[test]
    fn missing_metrics_add_no_point() {
        let names = names(3);
        let times = [T0, T0 + SECONDS_PER_WEEK, T0 + 2.0 * SECONDS_PER_WEEK];
        // The second session measured only the middle finger and found no movement.
        let metrics = vec![
            session_metrics(&[Finger::Index, Finger::Middle], 150.0, 2),
            session_metrics(&[Finger::Middle], 160.0, 0),
            session_metrics(&[Finger::Index], 170.0, 4),
        ];
        let pts = points(&names, &times, &metrics);
        let sels = [
            MetricSelector::joint(MetricKind::JointRange, JointId::IndexPIP),
            MetricSelector::finger(MetricKind::Tam, Finger::Index),
            MetricSelector::session(MetricKind::Sparc),
            MetricSelector::session(MetricKind::Repetitions),
            MetricSelector::joint(MetricKind::CouplingRatio, JointId::MiddleDIP),
            MetricSelector::finger(MetricKind::Tam, Finger::Ring),
        ];
        let out = build_series(&pts, &sels, None, None);
        let count: Vec<usize> = out.iter().map(|s| s.points.len()).collect();
        assert_eq!(count, [2, 2, 2, 3, 2, 0]);
        assert_eq!(out[1].points[1].session, "patients/p1/sessions/s2");
        assert_eq!(out[1].change_from_baseline, 20.0);
        assert_eq!(out[3].points[1].value, 0.0);
        assert_eq!(out[2].unit, "1");
        assert!(all_finite(&out));

        // A non-finite stored value is no point either.
        let mut bad = metrics.clone();
        bad[0].fingers[0].tam_deg = f64::NAN;
        bad[2].fingers[0].tam_deg = f64::INFINITY;
        let pts = points(&names, &times, &bad);
        let out = build_series(&pts, &sels[1..2], None, None);
        assert!(out[0].points.is_empty());
        assert!(all_finite(&out));
    }

    #[test]
    fn empty_selectors_list_what_the_sessions_have_and_filters_restrict_it() {
        let names = names(2);
        let times = [T0, T0 + SECONDS_PER_WEEK];
        let metrics = vec![
            session_metrics(&[Finger::Index], 150.0, 2),
            session_metrics(&[Finger::Index, Finger::Thumb], 160.0, 2),
        ];
        let pts = points(&names, &times, &metrics);

        let all = build_series(&pts, &[], None, None);
        let sels: Vec<MetricSelector> = all.iter().map(|s| s.metric).collect();
        // Index: TAM, TAM %, Strickland; thumb: TAM, TAM % (no Strickland); 5 + 4 joints x 4;
        // couplings IndexPIP, IndexDIP, ThumbIP; 4 session-wide.
        assert_eq!(all.len(), 3 + 2 + 9 * 4 + 3 + 4, "{sels:?}");
        assert_eq!(sels[0], MetricSelector::finger(MetricKind::Tam, Finger::Index));
        assert!(!sels.contains(&MetricSelector::finger(MetricKind::StricklandPercent, Finger::Thumb)));
        assert!(sels.contains(&MetricSelector::session(MetricKind::Ldlj)));
        assert_eq!(
            *sels.last().unwrap(),
            MetricSelector::session(MetricKind::SamplesOutsideSafe)
        );
        assert!(sels.iter().all(|s| s.validate().is_ok()));
        assert!(all_finite(&all));
        let thumb_tam = all
            .iter()
            .find(|s| s.metric == MetricSelector::finger(MetricKind::Tam, Finger::Thumb))
            .unwrap();
        assert_eq!(thumb_tam.points.len(), 1);
        assert_eq!(thumb_tam.normal_band, Some((105.0, 140.0)));

        let index = build_series(&pts, &[], Some(Finger::Index), None);
        assert_eq!(index.len(), 3 + 5 * 4 + 2);
        assert!(index.iter().all(|s| match (s.metric.joint, s.metric.finger) {
            (Some(j), None) => j.finger() == Finger::Index,
            (None, Some(f)) => f == Finger::Index,
            _ => false,
        }));

        let pip = build_series(&pts, &[], None, Some(JointId::IndexPIP));
        let kinds: Vec<MetricKind> = pip.iter().map(|s| s.metric.kind).collect();
        assert_eq!(
            kinds,
            [
                MetricKind::JointRange,
                MetricKind::JointMin,
                MetricKind::JointMax,
                MetricKind::JointPeakSpeed,
                MetricKind::CouplingRatio
            ]
        );
        assert!(pip.iter().all(|s| s.metric.joint == Some(JointId::IndexPIP)));

        assert_eq!(
            build_series(&pts, &[], Some(Finger::Index), Some(JointId::IndexPIP)).len(),
            5
        );
        assert!(build_series(&pts, &[], Some(Finger::Ring), Some(JointId::IndexPIP)).is_empty());
        assert!(build_series(&pts, &[], Some(Finger::Ring), None).is_empty());
    }

    #[test]
    fn explicit_selectors_are_canonical_deduplicated_and_invalid_ones_skipped() {
        let names = names(1);
        let metrics = vec![session_metrics(&[Finger::Index], 150.0, 1)];
        let pts = points(&names, &[T0], &metrics);
        let range = MetricSelector::joint(MetricKind::JointRange, JointId::IndexPIP);
        let redundant = MetricSelector {
            finger: Some(Finger::Index),
            ..range
        };
        let missing = MetricSelector::session(MetricKind::Tam);
        let out = build_series(
            &pts,
            &[redundant, missing, range, MetricSelector::session(MetricKind::Sparc)],
            Some(Finger::Ring),
            None,
        );
        let sels: Vec<MetricSelector> = out.iter().map(|s| s.metric).collect();
        assert_eq!(sels, [range, MetricSelector::session(MetricKind::Sparc)]);
        assert_eq!(out[0].unit, "rad");
    }

    #[test]
    fn selector_validation_names_what_is_missing() {
        use SelectorError::*;
        let ok = [
            MetricSelector::joint(MetricKind::JointMin, JointId::ThumbIP),
            MetricSelector::joint(MetricKind::CouplingRatio, JointId::IndexDIP),
            MetricSelector::finger(MetricKind::TamPercent, Finger::Thumb),
            MetricSelector::finger(MetricKind::StricklandPercent, Finger::Little),
            MetricSelector::session(MetricKind::Repetitions),
            MetricSelector {
                finger: Some(Finger::Ring),
                ..MetricSelector::joint(MetricKind::JointMax, JointId::RingPIP)
            },
        ];
        for s in ok {
            assert_eq!(s.validate(), Ok(()), "{s:?}");
        }
        let kind = MetricKind::JointPeakSpeed;
        assert_eq!(MetricSelector::session(kind).validate(), Err(MissingJoint { kind }));
        let kind = MetricKind::CouplingRatio;
        assert_eq!(
            MetricSelector::finger(kind, Finger::Index).validate(),
            Err(MissingJoint { kind })
        );
        let kind = MetricKind::Tam;
        assert_eq!(MetricSelector::session(kind).validate(), Err(MissingFinger { kind }));
        assert_eq!(
            MetricSelector::joint(kind, JointId::IndexPIP).validate(),
            Err(UnexpectedJoint {
                kind,
                joint: JointId::IndexPIP
            })
        );
        let kind = MetricKind::Sparc;
        assert_eq!(
            MetricSelector::finger(kind, Finger::Thumb).validate(),
            Err(UnexpectedFinger {
                kind,
                finger: Finger::Thumb
            })
        );
        assert_eq!(
            MetricSelector {
                finger: Some(Finger::Middle),
                ..MetricSelector::joint(MetricKind::JointRange, JointId::IndexPIP)
            }
            .validate(),
            Err(FingerMismatch {
                joint: JointId::IndexPIP,
                finger: Finger::Middle
            })
        );
        let kind = MetricKind::StricklandPercent;
        assert_eq!(
            MetricSelector::finger(kind, Finger::Thumb).validate(),
            Err(NotDefinedForThumb { kind })
        );
        assert_eq!(
            MetricSelector::session(MetricKind::Tam)
                .validate()
                .unwrap_err()
                .to_string(),
            "metric TAM needs a finger"
        );
        assert_eq!(
            MetricSelector::session(MetricKind::JointRange)
                .validate()
                .unwrap_err()
                .to_string(),
            "metric range needs a joint"
        );
    }

    #[test]
    fn units_labels_and_bands() {
        let pip = JointId::IndexPIP;
        assert_eq!(normal_band(&MetricSelector::joint(MetricKind::JointMin, pip)), None);
        assert_eq!(normal_band(&MetricSelector::joint(MetricKind::JointMax, pip)), None);
        // AAOS PIP flexion 100 deg clipped to the envelope's 92.5 deg, from 0 (no extension).
        let (lo, hi) = normal_band(&MetricSelector::joint(MetricKind::JointRange, pip)).unwrap();
        assert!((hi - 92.5_f64.to_radians()).abs() < 1e-12 && (lo - 0.75 * hi).abs() < 1e-12);
        // MCP: 45 deg hyperextension clipped to 30, flexion 90: a 120 deg arc.
        let (_, hi) = normal_band(&MetricSelector::joint(MetricKind::JointRange, JointId::RingMCP_FE)).unwrap();
        assert!((hi - 120.0_f64.to_radians()).abs() < 1e-12);
        // No AAOS row: no band, rather than the anatomical envelope.
        assert_eq!(
            normal_band(&MetricSelector::joint(MetricKind::JointRange, JointId::IndexCMC)),
            None
        );
        assert_eq!(
            normal_band(&MetricSelector::joint(MetricKind::JointPeakSpeed, pip)),
            None
        );
        assert_eq!(
            normal_band(&MetricSelector::finger(MetricKind::TamPercent, Finger::Ring)),
            Some((75.0, 100.0))
        );
        assert_eq!(
            normal_band(&MetricSelector::finger(MetricKind::StricklandPercent, Finger::Ring)),
            Some((70.0, 100.0))
        );
        assert_eq!(
            normal_band(&MetricSelector::finger(MetricKind::Tam, Finger::Ring)),
            Some((195.0, 260.0))
        );
        for kind in [
            MetricKind::Sparc,
            MetricKind::Ldlj,
            MetricKind::Repetitions,
            MetricKind::SamplesOutsideSafe,
        ] {
            assert_eq!(normal_band(&MetricSelector::session(kind)), None);
        }
        for kind in MetricKind::ALL {
            assert!(["rad", "rad/s", "deg", "%", "1", "samples"].contains(&kind.unit()));
        }
        assert_eq!(
            MetricSelector::finger(MetricKind::Tam, Finger::Index).label(),
            "Index TAM"
        );
        assert_eq!(
            MetricSelector::joint(MetricKind::JointRange, JointId::IndexPIP).to_string(),
            "IndexPIP range"
        );
        assert_eq!(MetricSelector::session(MetricKind::Sparc).label(), "SPARC");
    }

    /// 100 sessions of all five fingers, for the timing test and the chart tests.
    pub(crate) fn hundred_sessions() -> (Vec<String>, Vec<f64>, Vec<SessionMetrics>) {
        let n = 100;
        let names = names(n);
        let times: Vec<f64> = (0..n).map(|k| T0 + k as f64 * 3.5 * 86_400.0).collect();
        let metrics = (0..n)
            .map(|k| session_metrics(&Finger::ALL, 120.0 + k as f64 + noise(k, 3.0), 5))
            .collect();
        (names, times, metrics)
    }

    #[test]
    fn a_hundred_sessions_give_the_full_metric_set() {
        let (names, times, metrics) = hundred_sessions();
        let pts = points(&names, &times, &metrics);
        let out = build_series(&pts, &[], None, None);
        // 4 long fingers x 3 + thumb x 2; 24 joints x 4; 9 couplings (PIP, DIP of each long finger; thumb IP); 4.
        assert_eq!(out.len(), 14 + 96 + 9 + 4);
        assert!(out.iter().all(|s| s.points.len() == 100));
        assert!(all_finite(&out));
    }
}

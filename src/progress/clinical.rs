//! Clinical range of motion scores: per joint active range, TAM with the ASSH grade, Strickland.

use super::input::{MetricsError, check_series};

/// Normal total active motion of a finger (MCP 85 + PIP 110 + DIP 65 degrees), the ASSH reference.
pub const TAM_NORMAL_DEG: f64 = 260.0;

/// Normal PIP + DIP active motion (110 + 65 degrees) of the Strickland score.
pub const STRICKLAND_NORMAL_DEG: f64 = 175.0;

/// Tolerance (percentage points) on the grade boundaries, so a score exactly on a boundary in
/// degrees is not demoted by the radian to degree round trip.
const GRADE_EPS: f64 = 1e-9;

/// Active motion of one joint: how far it flexes and how far it falls short of full extension.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointArc {
    /// Maximum active flexion, radians (positive = flexion).
    pub flexion: f64,
    /// Extension deficit (lag), radians: how far from 0 the joint stays at its most extended.
    /// Hyperextension is recorded as 0 (ASSH convention), so negative values count as 0.
    pub extension_deficit: f64,
}

impl JointArc {
    /// From the extreme angles of a recording (flexion positive): flexion = `max`, extension
    /// deficit = `min` if the joint never reaches 0, else 0 (hyperextension not credited).
    pub fn from_range(min: f64, max: f64) -> Self {
        Self {
            flexion: max,
            extension_deficit: min.max(0.0),
        }
    }

    /// `flexion - max(extension_deficit, 0)`, radians.
    pub fn active_motion(&self) -> f64 {
        self.flexion - self.extension_deficit.max(0.0)
    }
}

/// TAM in degrees: `(MCP + PIP + DIP flexion) - (MCP + PIP + DIP extension deficits)`.
pub fn tam_deg(mcp: JointArc, pip: JointArc, dip: JointArc) -> f64 {
    (mcp.active_motion() + pip.active_motion() + dip.active_motion()).to_degrees()
}

/// ASSH grade of a TAM, as a percentage of normal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
pub enum TamGrade {
    /// Below 50 % of normal.
    Poor,
    /// 50 % to below 75 %.
    Fair,
    /// 75 % to below 100 %.
    Good,
    /// Normal: 100 % or more.
    Excellent,
}

/// The ASSH (Kleinert and Verdan) TAM grading, boundaries inclusive upwards:
/// excellent = normal (`>= 100 %`), good `>= 75 %`, fair `>= 50 %`, poor `< 50 %`
/// (boundaries with a 1e-9 percentage point tolerance).
pub fn tam_grade(percent_of_normal: f64) -> TamGrade {
    let percent_of_normal = percent_of_normal + GRADE_EPS;
    if percent_of_normal >= 100.0 {
        TamGrade::Excellent
    } else if percent_of_normal >= 75.0 {
        TamGrade::Good
    } else if percent_of_normal >= 50.0 {
        TamGrade::Fair
    } else {
        TamGrade::Poor
    }
}

/// TAM of one finger.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TamScore {
    /// Total active motion, degrees.
    pub tam_deg: f64,
    /// `100 * tam_deg / 260`.
    pub percent_of_normal: f64,
    /// ASSH grade of `percent_of_normal`.
    pub grade: TamGrade,
}

/// TAM, its percentage of the normal 260 degrees and the ASSH grade.
pub fn tam(mcp: JointArc, pip: JointArc, dip: JointArc) -> TamScore {
    let tam_deg = tam_deg(mcp, pip, dip);
    let percent_of_normal = 100.0 * tam_deg / TAM_NORMAL_DEG;
    TamScore {
        tam_deg,
        percent_of_normal,
        grade: tam_grade(percent_of_normal),
    }
}

/// Strickland grade (original Strickland and Glogovac 1980 bands).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
pub enum StricklandGrade {
    /// Below 50 %.
    Poor,
    /// 50 % to below 70 %.
    Fair,
    /// 70 % to below 85 %.
    Good,
    /// 85 % or more.
    Excellent,
}

/// Strickland score of one finger.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StricklandScore {
    /// PIP + DIP active motion, degrees.
    pub active_deg: f64,
    /// `100 * active_deg / 175`.
    pub percent: f64,
    /// Excellent `>= 85 %`, good `>= 70 %`, fair `>= 50 %`, poor `< 50 %`.
    pub grade: StricklandGrade,
}

/// Strickland: `(PIP + DIP flexion - extension deficits) / 175 deg * 100`, with its grade.
pub fn strickland(pip: JointArc, dip: JointArc) -> StricklandScore {
    let active_deg = (pip.active_motion() + dip.active_motion()).to_degrees();
    let percent = 100.0 * active_deg / STRICKLAND_NORMAL_DEG;
    let graded = percent + GRADE_EPS;
    let grade = if graded >= 85.0 {
        StricklandGrade::Excellent
    } else if graded >= 70.0 {
        StricklandGrade::Good
    } else if graded >= 50.0 {
        StricklandGrade::Fair
    } else {
        StricklandGrade::Poor
    };
    StricklandScore {
        active_deg,
        percent,
        grade,
    }
}

/// Active range of one joint over a session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointRange {
    /// Smallest angle, radians.
    pub min: f64,
    /// Largest angle, radians.
    pub max: f64,
    /// `max - min`, radians.
    pub range: f64,
    /// Largest |d theta / dt|, rad/s, by central differences `(theta[i+1] - theta[i-1]) /
    /// (t[i+1] - t[i-1])` inside and one-sided differences at the ends; 0 for one sample.
    pub peak_speed: f64,
}

impl JointRange {
    /// The joint's arc for TAM/Strickland (flexion positive).
    pub fn arc(&self) -> JointArc {
        JointArc::from_range(self.min, self.max)
    }
}

/// Min, max, range and peak angular speed of one joint's angles `theta` (rad) at times `t` (s).
///
/// `t` must be finite and strictly increasing, `theta` finite, both of the same non-zero length.
pub fn joint_range(t: &[f64], theta: &[f64]) -> Result<JointRange, MetricsError> {
    check_series(t, theta, 1)?;
    let n = theta.len();
    let min = theta.iter().copied().fold(f64::INFINITY, f64::min);
    let max = theta.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let peak_speed = (0..n)
        .filter(|_| n >= 2)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            ((theta[b] - theta[a]) / (t[b] - t[a])).abs()
        })
        .fold(0.0, f64::max);
    Ok(JointRange {
        min,
        max,
        range: max - min,
        peak_speed,
    })
}

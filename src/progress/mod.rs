//! Pure progress metrics for sessions (DESIGN.md section 6).
//!
//! Everything here is plain math on slices of `f64`: no I/O, no async, no gRPC or database
//! types, so the future `SessionService` can compute a closed session's metrics once and store
//! them. Angles are radians on input; clinical scores (TAM, Strickland) are reported in degrees
//! and percent as clinics use them.
//!
//! * [`smoothness`]: SPARC and LDLJ of a speed profile, and resampling to a uniform rate.
//! * [`clinical`]: per joint active range and peak angular speed, per finger TAM with the ASSH
//!   grade, and the Strickland PIP+DIP score.
//! * [`repetitions`]: flexion-extension cycles of a flexion signal (turning points with hysteresis).
//! * [`trend`]: the least squares trend per week of a metric series, with its standard error.
//! * [`series`]: progress series of stored session metrics (baseline, change, weekly trend, band).
//! * [`chart`]: the SVG chart layout (panels, bands, legends outside the plots), in memory.
//! * [`figures`]: the default chart and any series as chart panels, in clinical units.
//! * [`report`]: the progress report, one self-contained HTML page for A4.
//! * [`reference`]: the AAOS normal active arcs per joint.
//! * [`svg`]: the SVG writer and the font metrics the layout uses.

pub mod chart;
pub mod clinical;
pub mod figures;
pub mod reference;
pub mod repetitions;
pub mod report;
pub mod series;
pub mod smoothness;
pub mod svg;
pub mod trend;

pub use chart::{ChartError, render};
pub use clinical::{
    JointArc, JointRange, STRICKLAND_NORMAL_DEG, StricklandGrade, StricklandScore, TAM_NORMAL_DEG, TamGrade, TamScore,
    joint_range, strickland, tam, tam_deg, tam_grade,
};
pub use repetitions::rising_swings;
pub use series::{
    MetricKind, MetricScope, MetricSelector, MetricSeries, SelectorError, SeriesPoint, SessionPoint, WeeklyTrend,
    build_series,
};
pub use smoothness::{
    LDLJ_RESAMPLE_HZ, MovementSmoothness, Resampled, SparcParams, dimensionless_jerk, dimensionless_jerk_over, ldlj,
    movement_ldlj, movement_smoothness, resample_uniform, sparc,
};
pub use trend::{SECONDS_PER_WEEK, Trend, weekly_trend};

/// Why a metric could not be computed from its input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// Fewer samples than the metric needs.
    #[error("need at least {needed} samples, got {got}")]
    TooShort {
        /// Minimum number of samples.
        needed: usize,
        /// Number of samples given.
        got: usize,
    },
    /// Time and value slices differ in length.
    #[error("{times} times but {values} values")]
    LengthMismatch {
        /// Length of the time slice.
        times: usize,
        /// Length of the value slice.
        values: usize,
    },
    /// A time or value is NaN or infinite.
    #[error("sample {index} is not finite")]
    NonFinite {
        /// Index of the offending sample.
        index: usize,
    },
    /// Times must be strictly increasing.
    #[error("time {index} does not increase")]
    TimesNotIncreasing {
        /// Index of the first time that is not greater than its predecessor.
        index: usize,
    },
    /// A parameter (rate, threshold, ...) is out of its domain.
    #[error("invalid parameter: {0}")]
    InvalidParameter(&'static str),
}

/// Checks that `t` and `v` have equal length >= `needed`, are finite, and `t` strictly increases.
pub(crate) fn check_series(t: &[f64], v: &[f64], needed: usize) -> Result<(), MetricsError> {
    if t.len() != v.len() {
        return Err(MetricsError::LengthMismatch {
            times: t.len(),
            values: v.len(),
        });
    }
    if t.len() < needed {
        return Err(MetricsError::TooShort { needed, got: t.len() });
    }
    for (index, (a, b)) in t.iter().zip(v).enumerate() {
        if !a.is_finite() || !b.is_finite() {
            return Err(MetricsError::NonFinite { index });
        }
    }
    if let Some(index) = (1..t.len()).find(|&i| t[i] <= t[i - 1]) {
        return Err(MetricsError::TimesNotIncreasing { index });
    }
    Ok(())
}

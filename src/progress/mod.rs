//! Pure progress metrics (DESIGN.md section 6): the measures of one session, the record stored
//! for a closed session, and what progress over many sessions shows.
//!
//! Everything here is plain math on slices of `f64` and on stored records: no I/O, no async, no
//! gRPC or database types. Angles are radians on input; clinical scores (TAM, Strickland) are
//! reported in degrees and percent as clinics use them.
//!
//! Layering: this module imports only `kinematics`; `sessions` computes a closed session's
//! [`SessionMetrics`] with the measures below (`sessions::metrics`), and the files here read
//! top to bottom, each importing only the ones listed before it:
//!
//! * [`input`]: [`MetricsError`] and the input check every measure shares.
//! * [`smoothness`]: SPARC and LDLJ of a speed profile, and resampling to a uniform rate.
//! * [`clinical`]: per joint active range and peak angular speed, per finger TAM with the ASSH
//!   grade, and the Strickland PIP+DIP score.
//! * [`repetitions`]: flexion-extension cycles of a flexion signal (turning points with hysteresis).
//! * [`trend`]: the least squares trend per week of a metric series, with its standard error.
//! * [`reference`]: the AAOS normal active arcs per joint.
//! * [`session_metrics`]: the stored metrics of a closed session, and their TAM grading against
//!   the other hand when read.
//! * [`series`]: progress series of stored session metrics (baseline, change, weekly trend, band).
//! * [`svg`]: the SVG writer and the font metrics the layout uses.
//! * [`chart`]: the SVG chart layout (panels, bands, legends outside the plots), in memory.
//! * [`figures`]: the default chart and any series as chart panels, in clinical units.
//! * [`report`]: the progress report, one self-contained HTML page for A4.

pub mod chart;
pub mod clinical;
pub mod figures;
pub mod input;
pub mod reference;
pub mod repetitions;
pub mod report;
pub mod series;
pub mod session_metrics;
pub mod smoothness;
pub mod svg;
pub mod trend;

pub use chart::{ChartError, render};
pub use clinical::{
    JointArc, JointRange, STRICKLAND_NORMAL_DEG, StricklandGrade, StricklandScore, TAM_NORMAL_DEG, TamGrade, TamScore,
    joint_range, strickland, tam, tam_deg, tam_grade,
};
pub use input::MetricsError;
pub use repetitions::rising_swings;
pub use series::{
    MetricKind, MetricScope, MetricSelector, MetricSeries, SelectorError, SeriesPoint, SessionPoint, WeeklyTrend,
    build_series,
};
pub use session_metrics::{
    CouplingFidelity, FingerMetrics, JointMetrics, Movement, SessionMetrics, Smoothness, THUMB_TAM_NORMAL_DEG,
    graded_tam,
};
pub use smoothness::{
    LDLJ_RESAMPLE_HZ, MovementSmoothness, Resampled, SparcParams, dimensionless_jerk, dimensionless_jerk_over, ldlj,
    movement_ldlj, movement_smoothness, resample_uniform, sparc,
};
pub use trend::{SECONDS_PER_WEEK, Trend, weekly_trend};

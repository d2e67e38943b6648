//! The input rules every measure shares: [`MetricsError`], the check of a time series
//! ([`check_series`]), and [`finite_or_zero`] for the outputs.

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

/// `x` when finite, else 0: the stored metrics hold no NaN or infinity.
pub(crate) fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() { x } else { 0.0 }
}

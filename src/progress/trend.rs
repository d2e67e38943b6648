//! Trend of a metric over time.

use super::input::{MetricsError, check_series};

/// Seconds in a week, the unit of [`Trend::slope_per_week`].
pub const SECONDS_PER_WEEK: f64 = 7.0 * 24.0 * 3600.0;

/// Least squares line through a metric series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trend {
    /// Change of the metric per week (metric units / week).
    pub slope_per_week: f64,
    /// Standard error of the slope, `sqrt(SSR / (n - 2) / Sxx)`; NaN with only two points.
    pub std_error: f64,
}

/// Ordinary least squares fit `value = a + b * week` with `week = time_s / 604800`, returning
/// `b` and its standard error. Times need not be uniform but must strictly increase (at least 2).
pub fn weekly_trend(times_s: &[f64], values: &[f64]) -> Result<Trend, MetricsError> {
    check_series(times_s, values, 2)?;
    let n = times_s.len() as f64;
    let weeks: Vec<f64> = times_s.iter().map(|t| t / SECONDS_PER_WEEK).collect();
    let mean_x = weeks.iter().sum::<f64>() / n;
    let mean_y = values.iter().sum::<f64>() / n;
    let sxx: f64 = weeks.iter().map(|x| (x - mean_x).powi(2)).sum();
    if sxx <= 0.0 {
        return Err(MetricsError::InvalidParameter("times span no interval"));
    }
    let sxy: f64 = weeks.iter().zip(values).map(|(x, y)| (x - mean_x) * (y - mean_y)).sum();
    let slope = sxy / sxx;
    let intercept = mean_y - slope * mean_x;
    let std_error = if times_s.len() > 2 {
        let ssr: f64 = weeks
            .iter()
            .zip(values)
            .map(|(x, y)| (y - intercept - slope * x).powi(2))
            .sum();
        (ssr / (n - 2.0) / sxx).sqrt()
    } else {
        f64::NAN
    };
    Ok(Trend {
        slope_per_week: slope,
        std_error,
    })
}

//! The IK options of the kinematics requests (`IkOptions`), checked field by field: shared by
//! the unary and batch IK (`api::kinematics`) and the live stream (`api::kinematics_stream`).

use super::error::{ApiError, ApiResult};
use crate::kinematics::IkOptions;
use crate::kinematics::ik::MAX_ORIENTATION_WEIGHT;
use crate::proto;

/// Largest IK iteration budget a request may ask for.
pub const MAX_IK_ITERATIONS: u32 = 10_000;

/// The options, the defaults for absent or 0 fields; an invalid one names `options.<field>`.
pub(super) fn ik_options(o: Option<&proto::IkOptions>) -> ApiResult<IkOptions> {
    let mut out = IkOptions::default();
    let Some(o) = o else { return Ok(out) };
    let positive = |field: &str, v: f64, default: f64| -> ApiResult<f64> {
        if v == 0.0 {
            Ok(default)
        } else if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(ApiError::field(
                field,
                "OPTION_INVALID",
                format!("{v} must be finite and positive (0 for the default)"),
            ))
        }
    };
    out.position_tolerance = positive(
        "options.position_tolerance_m",
        o.position_tolerance_m,
        out.position_tolerance,
    )?;
    out.orientation_tolerance = positive(
        "options.orientation_tolerance_rad",
        o.orientation_tolerance_rad,
        out.orientation_tolerance,
    )?;
    out.orientation_weight = positive(
        "options.orientation_weight_m_per_rad",
        o.orientation_weight_m_per_rad,
        out.orientation_weight,
    )?;
    if out.orientation_weight > MAX_ORIENTATION_WEIGHT {
        return Err(ApiError::field(
            "options.orientation_weight_m_per_rad",
            "OPTION_INVALID",
            format!(
                "{} is over the limit of {MAX_ORIENTATION_WEIGHT} m/rad",
                out.orientation_weight
            ),
        ));
    }
    match o.max_iterations {
        0 => {}
        n if n <= MAX_IK_ITERATIONS => out.max_iterations = n,
        n => {
            return Err(ApiError::field(
                "options.max_iterations",
                "OPTION_INVALID",
                format!("{n} is over the limit of {MAX_IK_ITERATIONS}"),
            ));
        }
    }
    Ok(out)
}

//! Checks that an identified axis and range are anatomically plausible, and the doubts an
//! identification reports ([`Concern`]). Pure: no I/O.
//!
//! - [`ConcernKind::AxisFarFromDefault`]: the axis lies more than [`MAX_AXIS_FROM_DEFAULT_RAD`]
//!   (35 deg) from the joint's default flexion axis. Identified finger axes lie within about
//!   20 deg of it (Zhu et al. report 3.9 deg for PIP and 17.3 deg for DIP, seed 002); an axis much
//!   farther off comes from a sensor mounted or declared wrongly (a mounting left out, a sensor on
//!   another segment), not from anatomy.
//! - [`ConcernKind::RangeBeyondLimits`]: the identified joint-angle range, shifted by the
//!   reference pose's joint angle when the request states it (0, neutral, otherwise), leaves the
//!   joint's anatomical limits by more than the noise allows: `max(2 deg, 3 sigma)`, `sigma` the
//!   standard error of a range end (see [`RangeCheck`]). The message hints that the proximal and
//!   distal sensors may be swapped (that mirrors the range: 0..60 deg becomes -60..0 deg).
//! - [`ConcernKind::EstimatorsDisagree`] (raw recordings): the gyroscope-only estimate and the
//!   orientation-path axis differ by more than their combined 95 % bound and more than 3 deg (set
//!   by the raw path).

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Largest angle between an identified axis and the joint's default axis that is plausible.
pub const MAX_AXIS_FROM_DEFAULT_RAD: f64 = 35.0 * DEG;
/// Smallest allowance for noise beyond the anatomical limits.
pub const MIN_RANGE_ALLOWANCE_RAD: f64 = 2.0 * DEG;
/// Standard errors of a range end the allowance spans.
pub const RANGE_ALLOWANCE_SIGMAS: f64 = 3.0;

/// What made an identification doubtful.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConcernKind {
    /// The gyroscope-only and the orientation-path axes disagree beyond their uncertainties.
    EstimatorsDisagree,
    /// The axis is implausibly far from the joint's default axis.
    AxisFarFromDefault,
    /// The joint-angle range leaves the joint's anatomical limits.
    RangeBeyondLimits,
}

impl ConcernKind {
    /// Whether ApplyCalibration refuses it unless overridden (the estimators' disagreement enters
    /// the uncertainty, and so the verdict, instead).
    pub fn is_implausibility(self) -> bool {
        matches!(self, ConcernKind::AxisFarFromDefault | ConcernKind::RangeBeyondLimits)
    }
}

/// One doubt, with a message for the user.
#[derive(Debug, Clone, PartialEq)]
pub struct Concern {
    pub kind: ConcernKind,
    pub message: String,
}

/// The axis-from-default check: `angle` between the identified and the default axis, rad.
pub fn axis_concern(angle: f64) -> Option<Concern> {
    (angle > MAX_AXIS_FROM_DEFAULT_RAD).then(|| Concern {
        kind: ConcernKind::AxisFarFromDefault,
        message: format!(
            "the axis lies {:.1} deg from the joint's default flexion axis, farther than the {:.0} deg an anatomical axis lies from it; check the proximal sensor's mounting (header.proximal_mounting) and that the sensors are on the joint's two segments",
            angle / DEG,
            MAX_AXIS_FROM_DEFAULT_RAD / DEG
        ),
    })
}

/// The inputs of the range check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeCheck {
    /// Identified range ends relative to the reference pose, rad.
    pub min_rad: f64,
    pub max_rad: f64,
    /// The reference pose's joint angle when the request stated it.
    pub reference_rad: Option<f64>,
    /// The joint's anatomical limits, rad.
    pub limits_rad: (f64, f64),
    /// Standard error of a range end, rad.
    pub end_sigma_rad: f64,
}

/// The range check (module docs).
pub fn range_concern(c: &RangeCheck) -> Option<Concern> {
    let reference = c.reference_rad.unwrap_or(0.0);
    let (lo, hi) = (c.min_rad + reference, c.max_rad + reference);
    let allowance = MIN_RANGE_ALLOWANCE_RAD.max(RANGE_ALLOWANCE_SIGMAS * c.end_sigma_rad);
    let (llo, lhi) = c.limits_rad;
    if lo >= llo - allowance && hi <= lhi + allowance {
        return None;
    }
    let pose = match c.reference_rad {
        Some(r) => format!(
            "with the reference pose at {:.1} deg (options.reference_angle_rad)",
            r / DEG
        ),
        None => "relative to a neutral reference pose (state options.reference_angle_rad otherwise)".to_owned(),
    };
    Some(Concern {
        kind: ConcernKind::RangeBeyondLimits,
        message: format!(
            "the joint moved from {:.1} to {:.1} deg {pose}, beyond its anatomical limits {:.1} to {:.1} deg by more than the {:.1} deg noise allows; the proximal and distal sensors may be swapped (that mirrors the range)",
            lo / DEG,
            hi / DEG,
            llo / DEG,
            lhi / DEG,
            allowance / DEG
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_threshold() {
        assert!(axis_concern(34.9 * DEG).is_none());
        let c = axis_concern(60.0 * DEG).expect("concern");
        assert_eq!(c.kind, ConcernKind::AxisFarFromDefault);
        assert!(c.message.contains("60.0 deg"), "{}", c.message);
    }

    #[test]
    fn range_beyond_limits_by_more_than_the_noise() {
        let pip = (-7.5 * DEG, 110.0 * DEG);
        let check = |min: f64, max: f64, reference: Option<f64>, sigma: f64| {
            range_concern(&RangeCheck {
                min_rad: min * DEG,
                max_rad: max * DEG,
                reference_rad: reference.map(|r| r * DEG),
                limits_rad: pip,
                end_sigma_rad: sigma * DEG,
            })
        };
        assert!(check(0.0, 60.0, None, 0.5).is_none());
        assert!(check(-9.0, 60.0, None, 0.5).is_none(), "within the 2 deg floor");
        let swapped = check(-61.0, 2.0, None, 0.5).expect("swapped sensors");
        assert_eq!(swapped.kind, ConcernKind::RangeBeyondLimits);
        assert!(swapped.message.contains("swapped"), "{}", swapped.message);
        // Relative to a reference pose flexed 70 deg, -61..2 is 9..72 deg: plausible.
        assert!(check(-61.0, 2.0, Some(70.0), 0.5).is_none());
        // 10 deg beyond with 4 deg end noise is within 3 sigma.
        assert!(check(-17.0, 60.0, None, 4.0).is_none());
        assert!(check(-21.0, 60.0, None, 4.0).is_some());
    }
}

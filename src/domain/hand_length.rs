//! A plausible hand length (DESIGN.md section 4): distal wrist crease to the tip of the extended
//! middle finger, metres, finite and within [`HAND_LENGTH_RANGE_M`]. Parsed once where a spec
//! comes in; the scaling then takes it as given.

use serde::{Deserialize, Serialize};

use super::error::FieldError;

/// Hand lengths outside this range (m) are rejected as implausible.
pub const HAND_LENGTH_RANGE_M: (f64, f64) = (0.100, 0.300);

/// A hand length in metres within [`HAND_LENGTH_RANGE_M`]. In JSON it is the plain number
/// (stored specs read unchanged); reading an implausible one is an error.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Serialize, Deserialize)]
#[serde(try_from = "f64", into = "f64")]
pub struct HandLength(f64);

impl HandLength {
    /// `HAND_LENGTH_IMPLAUSIBLE` "{metres} m is outside the plausible range 0.1-0.3 m" unless
    /// finite and within the range (bounds included).
    pub fn parse(field: &str, metres: f64) -> Result<HandLength, FieldError> {
        HandLength::new(metres).map_err(|e| FieldError::new(field, "HAND_LENGTH_IMPLAUSIBLE", e.to_string()))
    }

    fn new(metres: f64) -> Result<HandLength, Implausible> {
        let (lo, hi) = HAND_LENGTH_RANGE_M;
        if metres.is_finite() && metres >= lo && metres <= hi {
            Ok(HandLength(metres))
        } else {
            Err(Implausible(metres))
        }
    }

    pub fn metres(self) -> f64 {
        self.0
    }
}

/// The reason of a refused hand length, also the error of reading one from JSON.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("{0} m is outside the plausible range {lo}-{hi} m", lo = HAND_LENGTH_RANGE_M.0, hi = HAND_LENGTH_RANGE_M.1)]
pub struct Implausible(f64);

impl TryFrom<f64> for HandLength {
    type Error = Implausible;
    fn try_from(metres: f64) -> Result<HandLength, Implausible> {
        HandLength::new(metres)
    }
}

impl From<HandLength> for f64 {
    fn from(h: HandLength) -> f64 {
        h.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plausible_lengths_are_kept_as_given() {
        for m in [0.1, 0.174, 0.185, 0.3] {
            assert_eq!(HandLength::parse("hand_length_m", m).unwrap().metres(), m);
        }
    }

    #[test]
    fn implausible_lengths_are_refused_naming_the_field() {
        for (m, shown) in [
            (f64::NAN, "NaN"),
            (f64::INFINITY, "inf"),
            (f64::NEG_INFINITY, "-inf"),
            (0.05, "0.05"),
            (0.0999, "0.0999"),
            (0.35, "0.35"),
            (-0.18, "-0.18"),
        ] {
            let e = HandLength::parse("spec.hand_length_m", m).unwrap_err();
            assert_eq!(
                e,
                FieldError::new(
                    "spec.hand_length_m",
                    "HAND_LENGTH_IMPLAUSIBLE",
                    format!("{shown} m is outside the plausible range 0.1-0.3 m")
                )
            );
        }
    }

    #[test]
    fn json_is_the_plain_number_and_reading_checks_it() {
        let h = HandLength::parse("hand_length_m", 0.185).unwrap();
        assert_eq!(serde_json::to_string(&h).unwrap(), "0.185");
        assert_eq!(serde_json::from_str::<HandLength>("0.185").unwrap(), h);
        let e = serde_json::from_str::<HandLength>("0.5").unwrap_err();
        assert!(
            e.to_string().contains("0.5 m is outside the plausible range 0.1-0.3 m"),
            "{e}"
        );
    }
}

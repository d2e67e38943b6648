//! A unit quaternion from the wire (DESIGN.md section 2): Hamilton, `(w, x, y, z)`, every
//! component finite and the norm within [`UNIT_NORM_TOLERANCE`] of 1, then normalised; anything
//! else is refused. This is the one place that rule is written: the API (poses, IMU mountings,
//! calibration uploads), calibration and the session ingest all parse through [`UnitQuat`].
//!
//! [`UnitQuat::new`] is the rule itself, for hot paths: no allocation, its error
//! ([`QuaternionError`]) says what is wrong so each caller words it in its own message.
//! [`UnitQuat::parse`] is the rule with the wire error of a request field.

use nalgebra::{Quaternion, UnitQuaternion};

use super::error::FieldError;

/// How far a quaternion's norm may be from 1 (DESIGN.md section 2); within it, it is normalised.
pub const UNIT_NORM_TOLERANCE: f64 = 1e-3;

/// One of the four components, in wire order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Component {
    W,
    X,
    Y,
    Z,
}

impl Component {
    pub const ALL: [Component; 4] = [Component::W, Component::X, Component::Y, Component::Z];

    /// The wire name: `w`, `x`, `y` or `z`.
    pub const fn as_str(self) -> &'static str {
        match self {
            Component::W => "w",
            Component::X => "x",
            Component::Y => "y",
            Component::Z => "z",
        }
    }

    /// Position in `(w, x, y, z)`: 0 for `w`.
    pub const fn index(self) -> usize {
        self as usize
    }
}

/// Why four numbers are not a unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum QuaternionError {
    /// A component is NaN or infinite: the first such in `(w, x, y, z)` order.
    #[error("component {} = {value} is not finite", component.as_str())]
    NotFinite { component: Component, value: f64 },
    /// Finite, but the norm is further than [`UNIT_NORM_TOLERANCE`] from 1 (it may overflow to
    /// infinity for huge components).
    #[error("norm {norm} is not within 1e-3 of 1")]
    NotUnit { norm: f64 },
}

impl QuaternionError {
    /// The wire error of a quaternion field: `VALUE_NOT_FINITE` "has a component that is not
    /// finite", or `QUATERNION_NOT_UNIT` "norm {norm} is not within 1e-3 of 1".
    pub fn at(self, field: impl Into<String>) -> FieldError {
        match self {
            QuaternionError::NotFinite { .. } => {
                FieldError::new(field, "VALUE_NOT_FINITE", "has a component that is not finite")
            }
            QuaternionError::NotUnit { norm } => FieldError::new(
                field,
                "QUATERNION_NOT_UNIT",
                format!("norm {norm} is not within 1e-3 of 1"),
            ),
        }
    }
}

/// A quaternion that passed the rule, normalised: a rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitQuat(UnitQuaternion<f64>);

impl UnitQuat {
    /// The rule: finite, norm within [`UNIT_NORM_TOLERANCE`] of 1, normalised (each component
    /// divided by the norm, exactly as `UnitQuaternion::from_quaternion` does).
    #[inline]
    pub fn new(w: f64, x: f64, y: f64, z: f64) -> Result<UnitQuat, QuaternionError> {
        let raw = Quaternion::new(w, x, y, z);
        let norm = raw.norm();
        // A NaN or infinite component makes the norm NaN or infinite: never within.
        if (norm - 1.0).abs() <= UNIT_NORM_TOLERANCE {
            return Ok(UnitQuat(UnitQuaternion::new_unchecked(raw / norm)));
        }
        Err(Self::refusal(w, x, y, z, norm))
    }

    /// [`UnitQuat::new`] with the wire error of `field` ([`QuaternionError::at`]).
    #[inline]
    pub fn parse(field: &str, w: f64, x: f64, y: f64, z: f64) -> Result<UnitQuat, FieldError> {
        UnitQuat::new(w, x, y, z).map_err(|e| e.at(field))
    }

    /// Checks a quaternion already held as a `UnitQuaternion` (one built unchecked can be off):
    /// the same rule on its components.
    #[inline]
    pub fn check(q: &UnitQuaternion<f64>) -> Result<UnitQuat, QuaternionError> {
        UnitQuat::new(q.w, q.i, q.j, q.k)
    }

    #[cold]
    fn refusal(w: f64, x: f64, y: f64, z: f64, norm: f64) -> QuaternionError {
        match Component::ALL
            .into_iter()
            .zip([w, x, y, z])
            .find(|(_, v)| !v.is_finite())
        {
            Some((component, value)) => QuaternionError::NotFinite { component, value },
            None => QuaternionError::NotUnit { norm },
        }
    }

    /// The rotation.
    #[inline]
    pub fn get(self) -> UnitQuaternion<f64> {
        self.0
    }

    /// The components `(w, x, y, z)`.
    #[inline]
    pub fn wxyz(self) -> [f64; 4] {
        [self.0.w, self.0.i, self.0.j, self.0.k]
    }
}

impl From<UnitQuat> for UnitQuaternion<f64> {
    fn from(q: UnitQuat) -> UnitQuaternion<f64> {
        q.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_unit_quaternion_is_accepted_unchanged() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert_eq!(UnitQuat::new(1.0, 0.0, 0.0, 0.0).unwrap().wxyz(), [1.0, 0.0, 0.0, 0.0]);
        let q = UnitQuat::new(s, 0.0, s, 0.0).unwrap();
        assert!((q.get().angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn within_the_tolerance_it_is_normalised_as_nalgebra_normalises() {
        for (w, x, y, z) in [
            (1.0005, 0.0, 0.0, 0.0),
            (0.0, 0.9995, 0.0, 0.0),
            (0.5, 0.5, 0.5, 0.5004),
        ] {
            let q = UnitQuat::new(w, x, y, z).unwrap();
            assert!((q.get().coords.norm() - 1.0).abs() < 1e-15);
            // Bit for bit what the copies of the rule this replaces produced.
            let expected = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
            assert_eq!(q.get(), expected);
            assert_eq!(q.wxyz(), [expected.w, expected.i, expected.j, expected.k]);
        }
        // Either side of the tolerance.
        for (norm, ok) in [(1.0009, true), (0.9991, true), (1.0011, false), (0.9989, false)] {
            assert_eq!(UnitQuat::new(0.0, 0.0, 0.0, norm).is_ok(), ok, "{norm}");
        }
    }

    #[test]
    fn beyond_the_tolerance_it_is_refused_with_its_norm() {
        assert_eq!(
            UnitQuat::new(1.01, 0.0, 0.0, 0.0),
            Err(QuaternionError::NotUnit { norm: 1.01 })
        );
        assert_eq!(
            UnitQuat::new(0.0, 0.0, 0.0, 0.0),
            Err(QuaternionError::NotUnit { norm: 0.0 })
        );
        // Finite components whose norm overflows.
        assert_eq!(
            UnitQuat::new(1e300, 1e300, 0.0, 0.0),
            Err(QuaternionError::NotUnit { norm: f64::INFINITY })
        );
        let e = UnitQuat::parse("pose.orientation", 0.0, 0.0, 2.0, 0.0).unwrap_err();
        assert_eq!(
            e,
            FieldError::new(
                "pose.orientation",
                "QUATERNION_NOT_UNIT",
                "norm 2 is not within 1e-3 of 1"
            )
        );
    }

    #[test]
    fn a_non_finite_component_is_refused_naming_the_first() {
        match UnitQuat::new(1.0, f64::NAN, f64::INFINITY, 0.0) {
            Err(QuaternionError::NotFinite { component, value }) => {
                assert_eq!(component, Component::X);
                assert!(value.is_nan());
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            UnitQuat::new(0.0, 0.0, 0.0, f64::NEG_INFINITY),
            Err(QuaternionError::NotFinite {
                component: Component::Z,
                value: f64::NEG_INFINITY
            })
        );
        assert_eq!(
            UnitQuat::new(f64::INFINITY, 0.0, 0.0, 0.0).unwrap_err().to_string(),
            "component w = inf is not finite"
        );
        let e = UnitQuat::parse("mounting", f64::NAN, 0.0, 0.0, 1.0).unwrap_err();
        assert_eq!(
            e,
            FieldError::new("mounting", "VALUE_NOT_FINITE", "has a component that is not finite")
        );
    }

    #[test]
    fn check_applies_the_rule_to_a_quaternion_built_unchecked() {
        let off = UnitQuaternion::new_unchecked(Quaternion::new(1.1, 0.0, 0.0, 0.0));
        assert!(matches!(UnitQuat::check(&off), Err(QuaternionError::NotUnit { .. })));
        let q = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        assert_eq!(UnitQuat::check(&q).map(UnitQuat::get), Ok(q));
    }

    fn unit_quaternion() -> impl Strategy<Value = UnitQuaternion<f64>> {
        (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64)
            .prop_filter("not near zero", |(w, x, y, z)| w * w + x * x + y * y + z * z > 1e-6)
            .prop_map(|(w, x, y, z)| UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)))
    }

    proptest! {
        /// A unit quaternion scaled by less than the tolerance parses to the normalised one.
        #[test]
        fn scaled_within_the_tolerance_parses_to_the_unit_quaternion(
            q in unit_quaternion(),
            scale in (1.0 - 0.999e-3)..(1.0 + 0.999e-3),
        ) {
            let c: Quaternion<f64> = q.into_inner() * scale;
            let parsed = UnitQuat::new(c.w, c.i, c.j, c.k).unwrap();
            prop_assert!((parsed.get().coords - q.coords).norm() < 1e-15, "{parsed:?} vs {q:?}");
            prop_assert!((parsed.get().coords.norm() - 1.0).abs() < 1e-15);
        }

        /// Scaled by more than the tolerance, it is refused with the scaled norm.
        #[test]
        fn scaled_beyond_the_tolerance_is_refused(
            q in unit_quaternion(),
            excess in 1.001e-3..0.5f64,
            down in any::<bool>(),
        ) {
            let scale = if down { 1.0 - excess } else { 1.0 + excess };
            let c: Quaternion<f64> = q.into_inner() * scale;
            match UnitQuat::new(c.w, c.i, c.j, c.k) {
                Err(QuaternionError::NotUnit { norm }) => prop_assert!((norm - scale).abs() < 1e-12),
                other => prop_assert!(false, "{other:?}"),
            }
        }
    }
}

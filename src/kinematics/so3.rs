//! Rotation helpers that stay accurate near 0 and 180 degrees.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// The rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix. Goes through the
/// quaternion (Shepperd's method in nalgebra) and `atan2`, which keeps full precision at small
/// angles where `acos((trace - 1) / 2)` loses half the digits.
pub fn log_rotation(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    log_quaternion(&q)
}

/// The rotation vector of a unit quaternion (either sign of `q`).
pub fn log_quaternion(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (w, v) = (q.w, q.imag());
    let (w, v) = if w < 0.0 { (-w, -v) } else { (w, v) };
    let s = v.norm();
    if s < 1e-300 {
        return Vector3::zeros();
    }
    let angle = 2.0 * s.atan2(w);
    v * (angle / s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// exp and log are inverse over the whole range, tiny angles and near-pi included.
        #[test]
        fn log_inverts_exp(
            axis in (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0),
            angle in prop_oneof![0.0f64..1e-7, 0.0f64..std::f64::consts::PI, (std::f64::consts::PI - 1e-7)..std::f64::consts::PI],
        ) {
            let a = Vector3::new(axis.0, axis.1, axis.2);
            prop_assume!(a.norm() > 1e-3);
            let w = a.normalize() * angle;
            let r = Rotation3::new(w);
            let back = log_rotation(r.matrix());
            if angle < std::f64::consts::PI - 1e-6 {
                prop_assert!((back - w).norm() <= 1e-12 * (1.0 + angle), "{back:?} vs {w:?}");
            } else {
                // At pi the axis sign is ambiguous; the rotation must still match.
                prop_assert!((Rotation3::new(back).matrix() - r.matrix()).amax() < 1e-9);
            }
        }
    }

    #[test]
    fn small_angles_keep_precision() {
        let w = Vector3::new(3e-9, -1e-9, 2e-9);
        let back = log_rotation(Rotation3::new(w).matrix());
        assert!((back - w).norm() < 1e-20);
    }
}

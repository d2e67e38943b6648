//! URDF export of a [`HandModel`] for one modality (pure: builds a string, no I/O).
//!
//! Layout: the root link `Wrist`; per joint a link named after the joint (`IndexCMC`, ...,
//! `ThumbIP`) reached by a revolute joint `<JointName>_joint`; per finger a fingertip link
//! (`IndexTip`, ..., `ThumbTip`) hung from the last joint's link by the fixed joint
//! `<Finger>Tip_joint`.
//!
//! The first joint of a chain sits at its neutral frame `M_0` in the hand (Wrist) frame, joint
//! `i > 0` at `M_{i-1}^-1 M_i` in its parent's frame, the tip at `M_last^-1 M_tip`; `<axis>` is
//! the joint's axis in its own neutral frame. URDF then evaluates
//! `T_i = T_{i-1} (M_{i-1}^-1 M_i) Rot(u_i, theta_i)`, which is exactly the model's product of
//! exponentials `exp([S_1] theta_1) ... exp([S_i] theta_i) M_i` (the screw of joint `i` passes
//! through the origin of `M_i` along `M_i u_i`). A left hand needs no special case: its neutral
//! frames are already proper rotations (the mirror is applied as `S R S`).
//!
//! Couplings become `<mimic>`: a coupled joint `theta_j = a q_c + b` mimics the joint of its
//! independent coordinate `c` with `multiplier = a`, `offset = b` (always the independent joint
//! itself, never another mimic joint, as most URDF consumers do not chain mimics).

use std::fmt::Write;

use nalgebra::{Matrix3, Vector3};

use super::chain::Frame;
use super::coupling::{Dependency, Modality};
use super::joint::{Finger, JointId};
use super::model::HandModel;

/// The URDF of `model` with the couplings and ranges of `modality`, as a complete document.
///
/// Limits: an independent coordinate of the modality gets its effective bounds
/// (`ModalityModel::bounds`); a coupled or frozen joint gets its anatomical-and-safe range
/// (`JointLimits::joint_range`) — its motion is set by its mimic.
///
/// A frozen joint (`theta_j = b` whatever `q`) is written as a mimic with `multiplier = 0` and
/// `offset = b`, since URDF has no "constant revolute joint" and turning it into a fixed joint
/// would change the link tree between modalities. Its mimic names an independent coordinate of
/// the same finger (the most proximal one), else the modality's first coordinate: the multiplier
/// is 0, so which joint it names never changes the pose, and a same-finger choice keeps the
/// finger's joints together for tools that group mimics by their leader.
pub fn export_urdf(model: &HandModel, modality: Modality, robot_name: &str) -> String {
    let mm = model.modality(modality);
    let resolved = mm.resolved();
    let coordinates = resolved.coordinates();
    let mut out = String::with_capacity(16 * 1024);

    out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    let side = model.side().as_str();
    // Neither the side nor the modality name can contain "--", so the comment is well-formed.
    let _ = writeln!(
        out,
        "<!-- handmodel export: {side} hand, modality {modality}, {} independent coordinates; \
         lengths in metres, angles in radians -->",
        coordinates.len()
    );
    let _ = writeln!(out, "<robot name=\"{}\">", xml_escape(robot_name));

    out.push_str("  <link name=\"Wrist\"/>\n");
    for finger in Finger::ALL {
        for j in finger.joints() {
            let _ = writeln!(out, "  <link name=\"{}\"/>", j.name());
        }
        let _ = writeln!(out, "  <link name=\"{}\"/>", tip_link(finger));
    }

    for finger in Finger::ALL {
        let chain = model.chain(finger);
        let joints = finger.joints();
        debug_assert_eq!(chain.len(), joints.len());
        let mut parent = "Wrist";
        let mut previous: Option<Frame> = None;
        for (i, &j) in joints.iter().enumerate() {
            let neutral = chain.neutral_frame(i);
            let origin = match previous {
                None => neutral,
                Some(p) => p.inverse() * neutral,
            };
            let axis = chain.local_axis(i).normalize();
            let (lower, upper) = match resolved.dependency(j) {
                Dependency::Independent { coordinate } => {
                    let b = &mm.bounds()[coordinate];
                    (b.lower.value, b.upper.value)
                }
                Dependency::Coupled { .. } | Dependency::Frozen { .. } => {
                    let (lo, hi) = model.limits().joint_range(j);
                    (lo.value, hi.value)
                }
            };
            let _ = writeln!(out, "  <joint name=\"{}_joint\" type=\"revolute\">", j.name());
            let _ = writeln!(out, "    <parent link=\"{parent}\"/>");
            let _ = writeln!(out, "    <child link=\"{}\"/>", j.name());
            write_origin(&mut out, &origin);
            let _ = writeln!(out, "    <axis xyz=\"{}\"/>", vec3(&axis));
            let _ = writeln!(
                out,
                "    <limit lower=\"{}\" upper=\"{}\" effort=\"0\" velocity=\"0\"/>",
                num(lower),
                num(upper)
            );
            match resolved.dependency(j) {
                Dependency::Independent { .. } => {}
                Dependency::Coupled { coordinate, a, b } => {
                    let _ = writeln!(
                        out,
                        "    <mimic joint=\"{}_joint\" multiplier=\"{}\" offset=\"{}\"/>",
                        coordinates[coordinate].name(),
                        num(a),
                        num(b)
                    );
                }
                Dependency::Frozen { value } => {
                    // See the function's documentation: multiplier 0 pins the joint at `value`.
                    let leader = joints
                        .iter()
                        .copied()
                        .find(|&k| resolved.coordinate_index(k).is_some())
                        .or_else(|| coordinates.first().copied());
                    let _ = writeln!(out, "    <!-- frozen in this modality at {} rad -->", num(value));
                    if let Some(leader) = leader {
                        let _ = writeln!(
                            out,
                            "    <mimic joint=\"{}_joint\" multiplier=\"0\" offset=\"{}\"/>",
                            leader.name(),
                            num(value)
                        );
                    }
                }
            }
            out.push_str("  </joint>\n");
            parent = j.name();
            previous = Some(neutral);
        }
        // Relative to the last joint, as every origin above (to the wrist for a chain without one).
        let tip = match previous {
            None => chain.neutral_tip(),
            Some(last) => last.inverse() * chain.neutral_tip(),
        };
        let _ = writeln!(out, "  <joint name=\"{}_joint\" type=\"fixed\">", tip_link(finger));
        let _ = writeln!(out, "    <parent link=\"{parent}\"/>");
        let _ = writeln!(out, "    <child link=\"{}\"/>", tip_link(finger));
        write_origin(&mut out, &tip);
        out.push_str("  </joint>\n");
    }
    out.push_str("</robot>\n");
    out
}

/// Name of a finger's fingertip link (`IndexTip`, ..., `ThumbTip`).
pub fn tip_link(finger: Finger) -> String {
    format!("{}Tip", finger.name())
}

/// Name of a joint's URDF joint element (`IndexPIP_joint`).
pub fn joint_element_name(joint: JointId) -> String {
    format!("{}_joint", joint.name())
}

fn write_origin(out: &mut String, frame: &Frame) {
    let (roll, pitch, yaw) = rpy(frame.rotation.matrix());
    let _ = writeln!(
        out,
        "    <origin xyz=\"{}\" rpy=\"{} {} {}\"/>",
        vec3(&frame.translation.vector),
        geom(roll),
        geom(pitch),
        geom(yaw)
    );
}

/// URDF roll, pitch, yaw of `r = Rz(yaw) Ry(pitch) Rx(roll)` (the convention of nalgebra's
/// `Rotation3::from_euler_angles` / `euler_angles`).
///
/// `Rotation3::euler_angles` takes the pitch as `asin(-r20)` and divides by `cos(pitch)`, which
/// loses digits near pitch = +/- pi/2, exactly where the seed's trapezium and CMC frames sit
/// (pitch -1.57079, 2.7e-6 rad from the pole, about 1e-11 rad of error). Here the pitch comes
/// from `atan2`, roll and yaw first from the first column / last row (entries of size
/// `cos(pitch)`), then the combination the large 2x2 block determines well is corrected from
/// that block: `roll + yaw` when `sin(pitch) < 0`, `roll - yaw` otherwise. The part left to the
/// small entries only reaches the matrix scaled by `cos(pitch)`, so the reconstructed rotation
/// is right to a few ulps everywhere, poles included.
fn rpy(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let c = r[(0, 0)].hypot(r[(1, 0)]); // cos(pitch) >= 0
    let pitch = (-r[(2, 0)]).atan2(c);
    // atan2(0, 0) = 0 exactly at a pole, where only the combination below matters.
    let roll0 = r[(2, 1)].atan2(r[(2, 2)]);
    let yaw0 = r[(1, 0)].atan2(r[(0, 0)]);
    let (roll, yaw) = if pitch < 0.0 {
        // r01 + r12 = (s - 1) sin(roll + yaw), r02 - r11 = (s - 1) cos(roll + yaw), s - 1 <= -1.
        let sum = (-(r[(0, 1)] + r[(1, 2)])).atan2(r[(1, 1)] - r[(0, 2)]);
        let d = wrap(sum - (roll0 + yaw0));
        (roll0 + 0.5 * d, yaw0 + 0.5 * d)
    } else {
        // r01 - r12 = (1 + s) sin(roll - yaw), r02 + r11 = (1 + s) cos(roll - yaw), 1 + s >= 1.
        let diff = (r[(0, 1)] - r[(1, 2)]).atan2(r[(0, 2)] + r[(1, 1)]);
        let d = wrap(diff - (roll0 - yaw0));
        (roll0 + 0.5 * d, yaw0 - 0.5 * d)
    };
    (wrap(roll), pitch, wrap(yaw))
}

/// Into (-pi, pi], untouched when already there.
fn wrap(mut a: f64) -> f64 {
    let (pi, tau) = (std::f64::consts::PI, std::f64::consts::TAU);
    while a > pi {
        a -= tau;
    }
    while a <= -pi {
        a += tau;
    }
    a
}

fn vec3(v: &Vector3<f64>) -> String {
    format!("{} {} {}", geom(v.x), geom(v.y), geom(v.z))
}

/// Below this magnitude a geometric value (an origin or axis component, metres or radians) is
/// rounding noise of the frame products (a DH chain gives 1e-17-sized residues) and is written
/// as 0; the pose then moves by at most ~1e-15, far below the 1e-12 the export promises.
const GEOMETRY_NOISE: f64 = 1e-15;

/// A geometric value: [`num`] after flushing rounding noise to 0. Limits and mimic coefficients
/// go through [`num`] unchanged, so they parse back bit for bit.
fn geom(v: f64) -> String {
    num(if v.abs() < GEOMETRY_NOISE { 0.0 } else { v })
}

/// Shortest round-trip decimal of `v` (parsing it gives back the same f64): plain notation for
/// moderate magnitudes, exponent notation for tiny or huge ones; `0` for both signed zeros.
fn num(v: f64) -> String {
    if v == 0.0 {
        "0".to_owned()
    } else if (1e-4..1e6).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// Escapes the five XML special characters for use in an attribute value or text.
fn xml_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn rot_err(a: &Rotation3<f64>, m: &Matrix3<f64>) -> f64 {
        (a.matrix() - m).abs().max()
    }

    // 1.57079 and 3.14159 are the seed URDF's rounded angles, deliberately near the pole.
    #[allow(clippy::approx_constant)]
    #[test]
    fn urdf_rpy_round_trips_everywhere_including_near_the_poles() {
        let mut angles = vec![];
        for &p in &[
            0.0,
            0.3,
            -1.2,
            1.57079,
            -1.57079,
            std::f64::consts::FRAC_PI_2,
            -std::f64::consts::FRAC_PI_2,
            std::f64::consts::FRAC_PI_2 - 1e-9,
            -std::f64::consts::FRAC_PI_2 + 1e-12,
            std::f64::consts::FRAC_PI_2 - 5e-4,
            -std::f64::consts::FRAC_PI_2 + 2e-3,
        ] {
            for &r in &[0.0, 3.14159, -3.14159, 1.0, -2.5, std::f64::consts::PI] {
                for &y in &[0.0, 3.14159, -0.7, 2.9, -std::f64::consts::PI] {
                    angles.push((r, p, y));
                }
            }
        }
        for (r, p, y) in angles {
            let m = *Rotation3::from_euler_angles(r, p, y).matrix();
            let (r2, p2, y2) = rpy(&m);
            let back = Rotation3::from_euler_angles(r2, p2, y2);
            assert!(rot_err(&back, &m) < 1e-15, "({r}, {p}, {y}) -> ({r2}, {p2}, {y2})");
        }
    }

    #[test]
    fn numbers_round_trip_and_names_are_escaped() {
        for v in [
            0.0,
            -0.0,
            1.0,
            -0.017453292519943295,
            1.234e-17,
            3.0e-5,
            0.0001,
            123456.789,
            1e7,
        ] {
            let s = num(v);
            assert_eq!(s.parse::<f64>().unwrap(), v, "{s}");
            assert!(!s.contains(' '));
        }
        assert_eq!(num(-0.0), "0");
        assert_eq!(
            xml_escape("a<b & \"c\" 'd'>"),
            "a&lt;b &amp; &quot;c&quot; &apos;d&apos;&gt;"
        );
    }

    #[test]
    fn default_export_has_every_joint_and_tip() {
        let model = HandModel::default_median_male();
        let s = export_urdf(&model, Modality::Circular, "Hand & <co>");
        assert!(s.starts_with("<?xml version=\"1.0\""));
        assert!(s.contains("<robot name=\"Hand &amp; &lt;co&gt;\">"));
        assert_eq!(s.matches("type=\"revolute\"").count(), 24);
        assert_eq!(s.matches("type=\"fixed\"").count(), 5);
        assert_eq!(s.matches("<link ").count(), 1 + 24 + 5);
        for j in JointId::ALL {
            assert!(s.contains(&format!("<joint name=\"{}\"", joint_element_name(j))));
        }
        // Circular: 9 coordinates, the other 15 joints follow one.
        assert_eq!(s.matches("<mimic ").count(), 15);
        assert!(s.ends_with("</robot>\n"));
    }
}

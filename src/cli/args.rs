//! Value parsers and small argument types shared by the commands. A parser's `Err` is the text
//! clap prints (with exit code 2).

use clap::ValueEnum;
use clap::builder::PossibleValue;
use nalgebra::Vector3;

use crate::kinematics::{Finger, JointId, Modality, Side, WorkspacePoint};

/// The side `text` names (`left` or `right`, any case).
pub fn parse_side(text: &str) -> Option<Side> {
    Side::ALL.into_iter().find(|s| s.as_str().eq_ignore_ascii_case(text))
}

/// `--side left|right`.
impl ValueEnum for Side {
    fn value_variants<'a>() -> &'a [Self] {
        &[Side::Left, Side::Right]
    }

    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(PossibleValue::new(self.as_str()))
    }
}

/// `--modality circular|prismatic|index_exercise|...` (the presets' names).
impl ValueEnum for Modality {
    fn value_variants<'a>() -> &'a [Self] {
        &Modality::ALL
    }

    fn to_possible_value(&self) -> Option<PossibleValue> {
        Some(PossibleValue::new(self.name()))
    }
}

/// `IndexPIP, IndexDIP, ...`.
pub fn joint_list(joints: &[JointId]) -> String {
    joints.iter().map(|j| j.name()).collect::<Vec<_>>().join(", ")
}

pub fn parse_joint(name: &str) -> Result<JointId, String> {
    name.trim()
        .parse::<JointId>()
        .map_err(|_| format!("unknown joint {name:?}; joints are {}", joint_list(&JointId::ALL)))
}

/// A finite number.
pub fn parse_number(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("{s:?} is not a number"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{s:?} is not a finite number"))
    }
}

/// `JOINT=VALUE`.
pub fn parse_assignment(s: &str) -> Result<(JointId, f64), String> {
    let (name, value) = s.split_once('=').ok_or_else(|| format!("{s:?} is not JOINT=VALUE"))?;
    Ok((parse_joint(name)?, parse_number(value)?))
}

pub fn parse_finger(s: &str) -> Result<Finger, String> {
    s.trim()
        .parse::<Finger>()
        .map_err(|_| format!("unknown finger {s:?}; fingers are index, middle, ring, little, thumb"))
}

/// `tip` or a joint.
pub fn parse_point(s: &str) -> Result<WorkspacePoint, String> {
    if s.trim().eq_ignore_ascii_case("tip") {
        Ok(WorkspacePoint::Tip)
    } else {
        parse_joint(s)
            .map(WorkspacePoint::Joint)
            .map_err(|e| format!("{e}, or tip"))
    }
}

/// `X,Y,Z`.
pub fn parse_vec3(s: &str) -> Result<Vector3<f64>, String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 3 {
        return Err(format!("{s:?} is not X,Y,Z (three comma-separated numbers)"));
    }
    let mut v = Vector3::zeros();
    for (slot, p) in v.iter_mut().zip(parts) {
        *slot = parse_number(p)?;
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sides_parse_from_their_one_name() {
        for side in [Side::Left, Side::Right] {
            assert_eq!(parse_side(side.as_str()), Some(side));
            assert_eq!(parse_side(&side.as_str().to_ascii_uppercase()), Some(side));
            assert_eq!(Side::from_str(side.as_str(), false), Ok(side));
        }
        assert_eq!(parse_side("both"), None);
    }

    #[test]
    fn modalities_on_the_command_line_are_their_preset_names() {
        for m in Modality::ALL {
            assert_eq!(Modality::from_str(m.name(), false), Ok(m));
        }
    }

    #[test]
    fn values_are_parsed_or_named_in_the_error() {
        assert_eq!(parse_assignment("IndexPIP=-12.5"), Ok((JointId::IndexPIP, -12.5)));
        assert!(parse_assignment("IndexPIP").is_err());
        assert!(parse_number("inf").is_err());
        assert!(parse_joint("IndexKnuckle").is_err_and(|e| e.contains("IndexKnuckle")));
        assert_eq!(parse_point("TIP"), Ok(WorkspacePoint::Tip));
        assert_eq!(parse_vec3("1, 2,3"), Ok(Vector3::new(1.0, 2.0, 3.0)));
        assert!(parse_vec3("1,2").is_err());
        assert_eq!(parse_finger(" ring "), Ok(Finger::Ring));
    }
}

//! Conversions between proto messages and domain/core types. Each conversion names every
//! field it reads, so a new proto field shows up here as something to handle.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use super::error::{ApiError, ApiResult};
use crate::domain::{
    AffectedHands, AxisOverride, CouplingOverride, FieldError, HandLength, ModelSpec, QuaternionError, ScalingMethod,
    SegmentOverride, UnitQuat,
};
use crate::kinematics::{Finger, Frame, JointId, Modality, Side};
use crate::proto;

/// Proto enum numbers: JointId 1..24 and Finger 1..5 follow the core's order.
pub fn joint(field: &str, v: i32) -> ApiResult<JointId> {
    usize::try_from(v)
        .ok()
        .and_then(|v| v.checked_sub(1))
        .and_then(JointId::from_index)
        .ok_or_else(|| ApiError::field(field, "JOINT_INVALID", format!("{v} is not a joint (1-24)")))
}

pub fn joint_to_proto(j: JointId) -> i32 {
    j.index() as i32 + 1
}

pub fn finger(field: &str, v: i32) -> ApiResult<Finger> {
    usize::try_from(v)
        .ok()
        .and_then(|v| v.checked_sub(1))
        .and_then(|i| Finger::ALL.get(i).copied())
        .ok_or_else(|| ApiError::field(field, "FINGER_INVALID", format!("{v} is not a finger (1-5)")))
}

pub fn finger_to_proto(f: Finger) -> i32 {
    f.index() as i32 + 1
}

/// UNSPECIFIED (0) means circular.
pub fn modality(field: &str, v: i32) -> ApiResult<Modality> {
    match v {
        0 => Ok(Modality::Circular),
        // checked: `v - 1` overflows for i32::MIN (a panic in debug builds).
        v => usize::try_from(v)
            .ok()
            .and_then(|v| v.checked_sub(1))
            .and_then(|i| Modality::ALL.get(i).copied())
            .ok_or_else(|| ApiError::field(field, "MODALITY_INVALID", format!("{v} is not a modality (0-5)"))),
    }
}

pub fn modality_to_proto(m: Modality) -> i32 {
    m.index() as i32 + 1
}

/// A required side.
pub fn side(field: &str, v: i32) -> ApiResult<Side> {
    optional_side(field, v)?
        .ok_or_else(|| ApiError::field(field, "SIDE_REQUIRED", "the side (RIGHT or LEFT) is required"))
}

pub fn optional_side(field: &str, v: i32) -> ApiResult<Option<Side>> {
    match v {
        0 => Ok(None),
        1 => Ok(Some(Side::Right)),
        2 => Ok(Some(Side::Left)),
        v => Err(ApiError::field(
            field,
            "SIDE_INVALID",
            format!("{v} is not a side (1 right, 2 left)"),
        )),
    }
}

pub fn side_to_proto(s: Option<Side>) -> i32 {
    match s {
        None => 0,
        Some(Side::Right) => 1,
        Some(Side::Left) => 2,
    }
}

/// UNSPECIFIED (0) is "not recorded".
pub fn optional_affected_hands(field: &str, v: i32) -> ApiResult<Option<AffectedHands>> {
    match proto::AffectedHands::try_from(v) {
        Ok(proto::AffectedHands::Unspecified) => Ok(None),
        Ok(proto::AffectedHands::Right) => Ok(Some(AffectedHands::Right)),
        Ok(proto::AffectedHands::Left) => Ok(Some(AffectedHands::Left)),
        Ok(proto::AffectedHands::Both) => Ok(Some(AffectedHands::Both)),
        Err(_) => Err(ApiError::field(
            field,
            "AFFECTED_HANDS_INVALID",
            format!("{v} is not an AffectedHands value (0 unspecified, 1 right, 2 left, 3 both)"),
        )),
    }
}

pub fn affected_hands_to_proto(a: Option<AffectedHands>) -> i32 {
    (match a {
        None => proto::AffectedHands::Unspecified,
        Some(AffectedHands::Right) => proto::AffectedHands::Right,
        Some(AffectedHands::Left) => proto::AffectedHands::Left,
        Some(AffectedHands::Both) => proto::AffectedHands::Both,
    }) as i32
}

pub fn finite(field: &str, v: f64) -> ApiResult<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(not_finite(field, v))
    }
}

fn not_finite(field: &str, v: f64) -> ApiError {
    ApiError::field(field, "VALUE_NOT_FINITE", format!("{v} is not a finite number"))
}

pub fn vector(field: &str, v: Option<&proto::Vector3>) -> ApiResult<Vector3<f64>> {
    let v = v.ok_or_else(|| ApiError::field(field, "FIELD_REQUIRED", "is required"))?;
    Ok(Vector3::new(
        finite(&format!("{field}.x"), v.x)?,
        finite(&format!("{field}.y"), v.y)?,
        finite(&format!("{field}.z"), v.z)?,
    ))
}

pub fn vector_to_proto(v: &Vector3<f64>) -> proto::Vector3 {
    proto::Vector3 { x: v.x, y: v.y, z: v.z }
}

/// A quaternion within 1e-3 of unit norm, normalised (DESIGN.md section 2): [`UnitQuat`], a
/// non-finite component named by its own field (`{field}.w` ...).
pub fn quaternion(field: &str, q: &proto::Quaternion) -> ApiResult<Rotation3<f64>> {
    let proto::Quaternion { w, x, y, z } = *q;
    match UnitQuat::new(w, x, y, z) {
        Ok(u) => Ok(u.get().to_rotation_matrix()),
        Err(QuaternionError::NotFinite { component, value }) => {
            Err(not_finite(&format!("{field}.{}", component.as_str()), value))
        }
        Err(e @ QuaternionError::NotUnit { .. }) => Err(e.at(field).into()),
    }
}

pub fn pose_to_proto(f: &Frame) -> proto::Pose {
    let q = UnitQuaternion::from_rotation_matrix(&f.rotation);
    proto::Pose {
        position: Some(vector_to_proto(&f.translation.vector)),
        orientation: Some(proto::Quaternion {
            w: q.w,
            x: q.i,
            y: q.j,
            z: q.k,
        }),
    }
}

/// The proto model spec, validated field by field (the scaling module checks plausibility).
pub fn model_spec(field: &str, s: Option<&proto::ModelSpec>) -> ApiResult<ModelSpec> {
    let s = s.ok_or_else(|| ApiError::field(field, "FIELD_REQUIRED", "is required"))?;
    let f = |name: &str| format!("{field}.{name}");
    let proto::ModelSpec {
        side: side_value,
        hand_length_m,
        hand_breadth_m,
        scaling_method,
        segment_overrides,
        betas,
        couplings,
        safe_limits,
        axis_overrides,
    } = s;
    let scaling_method = match *scaling_method {
        0 | 1 => ScalingMethod::Buchholz1992,
        2 => ScalingMethod::Uniform,
        v => {
            return Err(ApiError::field(
                f("scaling_method"),
                "SCALING_METHOD_INVALID",
                format!("{v} is not a scaling method"),
            ));
        }
    };
    let segment_overrides = segment_overrides
        .iter()
        .enumerate()
        .map(|(i, o)| {
            Ok(SegmentOverride {
                finger: finger(&f(&format!("segment_overrides[{i}].finger")), o.finger)?,
                segment: o.segment,
                length_m: o.length_m,
            })
        })
        .collect::<ApiResult<Vec<_>>>()?;
    let betas = betas
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let name = f(&format!("betas[{i}]"));
            let finger = finger(&format!("{name}.finger"), b.finger)?;
            let values: [f64; 4] = b.betas_rad.as_slice().try_into().map_err(|_| {
                ApiError::field(
                    format!("{name}.betas_rad"),
                    "BETA_INVALID",
                    format!("needs 4 values, got {}", b.betas_rad.len()),
                )
            })?;
            Ok((finger, values))
        })
        .collect::<ApiResult<Vec<_>>>()?;
    let couplings = couplings
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let name = f(&format!("couplings[{i}]"));
            let rows = c
                .couplings
                .iter()
                .enumerate()
                .map(|(k, r)| {
                    let rn = format!("{name}.couplings[{k}]");
                    Ok((
                        joint(&format!("{rn}.child"), r.child)?,
                        joint(&format!("{rn}.parent"), r.parent)?,
                        finite(&format!("{rn}.k"), r.k)?,
                        finite(&format!("{rn}.b_rad"), r.b_rad)?,
                    ))
                })
                .collect::<ApiResult<Vec<_>>>()?;
            Ok(CouplingOverride {
                modality: modality(&format!("{name}.modality"), c.modality)?,
                couplings: rows,
                replace_preset: c.replace_preset,
            })
        })
        .collect::<ApiResult<Vec<_>>>()?;
    let safe_limits = safe_limits
        .iter()
        .enumerate()
        .map(|(i, l)| {
            let name = f(&format!("safe_limits[{i}]"));
            Ok((
                joint(&format!("{name}.joint"), l.joint)?,
                finite(&format!("{name}.lower_rad"), l.lower_rad)?,
                finite(&format!("{name}.upper_rad"), l.upper_rad)?,
            ))
        })
        .collect::<ApiResult<Vec<_>>>()?;
    let axis_overrides = axis_overrides
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let name = f(&format!("axis_overrides[{i}]"));
            let v = vector(&format!("{name}.axis"), a.axis.as_ref())?;
            Ok(AxisOverride {
                joint: joint(&format!("{name}.joint"), a.joint)?,
                axis: [v.x, v.y, v.z],
            })
        })
        .collect::<ApiResult<Vec<_>>>()?;
    Ok(ModelSpec {
        side: side(&f("side"), *side_value)?,
        // Checked last, as the scaling did before the type did it.
        hand_length_m: HandLength::parse(&f("hand_length_m"), *hand_length_m)?,
        hand_breadth_m: *hand_breadth_m,
        scaling_method,
        segment_overrides,
        betas,
        couplings,
        safe_limits,
        axis_overrides,
    })
}

pub fn model_spec_to_proto(s: &ModelSpec) -> proto::ModelSpec {
    proto::ModelSpec {
        side: side_to_proto(Some(s.side)),
        hand_length_m: s.hand_length_m.metres(),
        hand_breadth_m: s.hand_breadth_m,
        scaling_method: match s.scaling_method {
            ScalingMethod::Buchholz1992 => 1,
            ScalingMethod::Uniform => 2,
        },
        segment_overrides: s
            .segment_overrides
            .iter()
            .map(|o| proto::SegmentOverride {
                finger: finger_to_proto(o.finger),
                segment: o.segment,
                length_m: o.length_m,
            })
            .collect(),
        betas: s
            .betas
            .iter()
            .map(|(f, b)| proto::FingerBetas {
                finger: finger_to_proto(*f),
                betas_rad: b.to_vec(),
            })
            .collect(),
        couplings: s
            .couplings
            .iter()
            .map(|c| proto::CouplingOverride {
                modality: modality_to_proto(c.modality),
                couplings: c
                    .couplings
                    .iter()
                    .map(|&(child, parent, k, b)| proto::CouplingCoefficient {
                        child: joint_to_proto(child),
                        parent: joint_to_proto(parent),
                        k,
                        b_rad: b,
                    })
                    .collect(),
                replace_preset: c.replace_preset,
            })
            .collect(),
        safe_limits: s
            .safe_limits
            .iter()
            .map(|&(j, lo, hi)| proto::JointLimit {
                joint: joint_to_proto(j),
                lower_rad: lo,
                upper_rad: hi,
            })
            .collect(),
        axis_overrides: s
            .axis_overrides
            .iter()
            .map(|a| proto::AxisOverride {
                joint: joint_to_proto(a.joint),
                axis: Some(proto::Vector3 {
                    x: a.axis[0],
                    y: a.axis[1],
                    z: a.axis[2],
                }),
            })
            .collect(),
    }
}

pub fn timestamp(micros: i64) -> prost_types::Timestamp {
    prost_types::Timestamp {
        seconds: micros.div_euclid(1_000_000),
        nanos: (micros.rem_euclid(1_000_000) * 1000) as i32,
    }
}

/// Free-text fields (provenance, exercise names) are bounded: they are for "who/what changed
/// it", not notes.
const MAX_FREE_TEXT: usize = 200;

/// A free-text wire string, refused when longer than [`MAX_FREE_TEXT`] bytes.
pub fn bounded_text(field: &str, s: String) -> ApiResult<String> {
    if s.len() > MAX_FREE_TEXT {
        return Err(ApiError::field(
            field,
            "TEXT_TOO_LONG",
            format!("{} bytes; at most {MAX_FREE_TEXT}", s.len()),
        ));
    }
    Ok(s)
}

impl From<FieldError> for tonic::Status {
    fn from(e: FieldError) -> tonic::Status {
        ApiError::Field(e).into()
    }
}

/// A wire timestamp as microseconds since the epoch (years 1900 to 3000).
pub fn micros(field: &str, t: &prost_types::Timestamp) -> ApiResult<i64> {
    const MIN_S: i64 = -2_208_988_800; // 1900-01-01
    const MAX_S: i64 = 32_503_680_000; // 3000-01-01
    if !(MIN_S..MAX_S).contains(&t.seconds) || !(0..1_000_000_000).contains(&t.nanos) {
        return Err(ApiError::field(
            field,
            "TIMESTAMP_INVALID",
            format!("{}s {}ns is not a time between 1900 and 3000", t.seconds, t.nanos),
        ));
    }
    Ok(t.seconds * 1_000_000 + i64::from(t.nanos) / 1000)
}

pub fn optional_micros(field: &str, t: Option<&prost_types::Timestamp>) -> ApiResult<Option<i64>> {
    t.map(|t| micros(field, t)).transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enum_numbers_outside_their_range_are_field_errors_not_panics() {
        for v in [-1, 6, i32::MIN, i32::MAX] {
            assert!(modality("modality", v).is_err(), "{v}");
            assert!(finger("finger", v).is_err(), "{v}");
        }
        assert_eq!(modality("modality", 0).ok(), Some(Modality::Circular));
        assert_eq!(modality("modality", 1).ok(), Some(Modality::ALL[0]));
    }

    #[test]
    fn affected_hands_round_trip_and_unknown_numbers_name_the_field() {
        for v in 0..=3 {
            let parsed = optional_affected_hands("patient.affected_hands", v).expect("a known value");
            assert_eq!(affected_hands_to_proto(parsed), v);
        }
        assert_eq!(optional_affected_hands("f", 0).ok(), Some(None));
        for v in [-1, 4, i32::MIN, i32::MAX] {
            let Err(ApiError::Field(e)) = optional_affected_hands("patient.affected_hands", v) else {
                panic!("{v} accepted");
            };
            assert_eq!(
                (e.field.as_str(), e.code),
                ("patient.affected_hands", "AFFECTED_HANDS_INVALID")
            );
        }
    }
}

//! From a `ModelSpec` to a `HandModel`: segment lengths from the hand length (Buchholz 1992 or
//! uniform), measured overrides, betas, couplings, safe limits and axes, with the provenance of
//! every length. Implausible input is a `FieldError` naming the field.

use crate::domain::{FieldError, ModelSpec, ScalingMethod, SegmentLength};
use crate::kinematics::{CouplingSet, Finger, HandModel, HandModelBuilder, JOINT_COUNT, JointId, Modality, ModelError};

/// Hand lengths outside this range (m) are rejected as implausible.
pub const HAND_LENGTH_RANGE_M: (f64, f64) = (0.100, 0.300);
/// Hand breadths outside this range (m) are rejected as implausible.
pub const HAND_BREADTH_RANGE_M: (f64, f64) = (0.050, 0.150);
/// The hand length of the reference model for uniform scaling (DESIGN.md section 4).
pub const REFERENCE_HAND_LENGTH_M: f64 = 0.174;
/// Longest segment a measured override may have (m).
pub const MAX_SEGMENT_M: f64 = 0.15;

/// `segment_ratios_buchholz1992.csv`: joint-centre segment lengths / hand length.
/// Long fingers: metacarpal, proximal, middle, distal. Thumb: metacarpal, proximal, distal.
const BUCHHOLZ_LONG: [(Finger, [f64; 4]); 4] = [
    (Finger::Index, [0.374, 0.245, 0.143, 0.097]),
    (Finger::Middle, [0.373, 0.266, 0.170, 0.108]),
    (Finger::Ring, [0.336, 0.244, 0.165, 0.107]),
    (Finger::Little, [0.295, 0.204, 0.117, 0.093]),
];
const BUCHHOLZ_THUMB: [f64; 3] = [0.251, 0.196, 0.158];
pub const BUCHHOLZ_SOURCE: &str =
    "Buchholz, Armstrong & Goldstein 1992, Ergonomics 35:261 (segment_ratios_buchholz1992.csv)";
const UNIFORM_SOURCE: &str = "seed median male model (default_fingers.csv, seed URDF thumb) x hand_length / 174 mm";

/// Builds the model of a spec and lists where each segment length came from.
pub fn build_model(spec: &ModelSpec) -> Result<(HandModel, Vec<SegmentLength>), FieldError> {
    let hl = spec.hand_length_m;
    if !(hl.is_finite() && hl >= HAND_LENGTH_RANGE_M.0 && hl <= HAND_LENGTH_RANGE_M.1) {
        return Err(FieldError::new(
            "hand_length_m",
            "HAND_LENGTH_IMPLAUSIBLE",
            format!(
                "{hl} m is outside the plausible range {}-{} m",
                HAND_LENGTH_RANGE_M.0, HAND_LENGTH_RANGE_M.1
            ),
        ));
    }
    if let Some(hb) = spec.hand_breadth_m
        && !(hb.is_finite() && hb >= HAND_BREADTH_RANGE_M.0 && hb <= HAND_BREADTH_RANGE_M.1)
    {
        return Err(FieldError::new(
            "hand_breadth_m",
            "HAND_BREADTH_IMPLAUSIBLE",
            format!(
                "{hb} m is outside the plausible range {}-{} m",
                HAND_BREADTH_RANGE_M.0, HAND_BREADTH_RANGE_M.1
            ),
        ));
    }
    let reference = HandModel::default_median_male();
    let scale = hl / REFERENCE_HAND_LENGTH_M;
    // Scaled lengths: [finger][segment - 1], thumb in row 4 (three segments).
    let mut lengths = [[0.0f64; 4]; 5];
    let mut sources: [[String; 4]; 5] = Default::default();
    for f in Finger::ALL {
        let n = segment_count(f);
        for s in 0..n {
            let (value, source) = match spec.scaling_method {
                ScalingMethod::Buchholz1992 => {
                    let ratio = match f {
                        Finger::Thumb => BUCHHOLZ_THUMB[s],
                        _ => BUCHHOLZ_LONG[f.index()].1[s],
                    };
                    (ratio * hl, format!("buchholz_1992: {ratio} x hand length"))
                }
                ScalingMethod::Uniform => {
                    let base = match f {
                        Finger::Thumb => reference.thumb_geometry().segment_lengths()[s],
                        _ => reference.finger_geometry(f).map(|g| g.lengths[s]).unwrap_or(0.0),
                    };
                    (base * scale, format!("uniform: {:.5} m x {hl} m / 0.174 m", base))
                }
            };
            lengths[f.index()][s] = value;
            sources[f.index()][s] = source;
        }
    }
    let mut seen = [[false; 4]; 5];
    for (i, o) in spec.segment_overrides.iter().enumerate() {
        let field = format!("segment_overrides[{i}]");
        let n = segment_count(o.finger) as u32;
        if o.segment < 1 || o.segment > n {
            return Err(FieldError::new(
                format!("{field}.segment"),
                "SEGMENT_INVALID",
                format!("{} has segments 1..{n}, got {}", o.finger, o.segment),
            ));
        }
        if !(o.length_m.is_finite() && o.length_m > 0.0 && o.length_m <= MAX_SEGMENT_M) {
            return Err(FieldError::new(
                format!("{field}.length_m"),
                "SEGMENT_LENGTH_INVALID",
                format!(
                    "{} m must be finite, positive and at most {MAX_SEGMENT_M} m",
                    o.length_m
                ),
            ));
        }
        let s = (o.segment - 1) as usize;
        if std::mem::replace(&mut seen[o.finger.index()][s], true) {
            return Err(FieldError::new(
                field,
                "SEGMENT_DUPLICATE",
                format!("{} segment {} is overridden twice", o.finger, o.segment),
            ));
        }
        lengths[o.finger.index()][s] = o.length_m;
        sources[o.finger.index()][s] = "measured".to_owned();
    }

    let mut b = HandModelBuilder::median_male().side(spec.side).palm_scale(scale);
    for f in Finger::LONG {
        b = b
            .finger_lengths(f, lengths[f.index()])
            .map_err(|e| model_error("segment_overrides", e))?;
    }
    let t = lengths[Finger::Thumb.index()];
    b = b
        .thumb_segment_lengths([t[0], t[1], t[2]])
        .map_err(|e| model_error("segment_overrides", e))?;
    for (i, (finger, betas)) in spec.betas.iter().enumerate() {
        b = b
            .finger_betas(*finger, *betas)
            .map_err(|e| model_error(&format!("betas[{i}]"), e))?;
    }
    for (i, o) in spec.couplings.iter().enumerate() {
        b = b.couplings(o.modality, coupling_set(o.modality, &o.couplings, o.replace_preset));
        let _ = i;
    }
    let mut safe_seen = [false; JOINT_COUNT];
    for (i, &(joint, lo, hi)) in spec.safe_limits.iter().enumerate() {
        if std::mem::replace(&mut safe_seen[joint.index()], true) {
            return Err(FieldError::new(
                format!("safe_limits[{i}]"),
                "SAFE_LIMIT_DUPLICATE",
                format!("{joint} has two safe limits"),
            ));
        }
        b = b.safe_limits(joint, Some((lo, hi)));
    }
    let mut axis_seen = [false; JOINT_COUNT];
    for (i, a) in spec.axis_overrides.iter().enumerate() {
        if std::mem::replace(&mut axis_seen[a.joint.index()], true) {
            return Err(FieldError::new(
                format!("axis_overrides[{i}]"),
                "AXIS_DUPLICATE",
                format!("{} has two axes", a.joint),
            ));
        }
        b = b.axis_override(a.joint, a.axis);
    }
    let model = b.build().map_err(|e| model_error("", e))?;

    let mut segments = Vec::new();
    for f in Finger::ALL {
        for s in 0..segment_count(f) {
            segments.push(SegmentLength {
                finger: f,
                segment: s as u32 + 1,
                length_m: lengths[f.index()][s],
                source: std::mem::take(&mut sources[f.index()][s]),
            });
        }
    }
    Ok((model, segments))
}

/// The coefficient table a method uses, for the provenance.
pub fn coefficients_source(method: ScalingMethod) -> &'static str {
    match method {
        ScalingMethod::Buchholz1992 => BUCHHOLZ_SOURCE,
        ScalingMethod::Uniform => UNIFORM_SOURCE,
    }
}

fn segment_count(f: Finger) -> usize {
    if f == Finger::Thumb { 3 } else { 4 }
}

/// Custom rows on top of (or instead of) the modality's preset.
fn coupling_set(modality: Modality, rows: &[(JointId, JointId, f64, f64)], replace: bool) -> CouplingSet {
    use crate::kinematics::Coupling;
    let custom: Vec<Coupling> = rows
        .iter()
        .map(|&(child, parent, k, b)| Coupling { child, parent, k, b })
        .collect();
    if replace {
        return CouplingSet::custom(custom);
    }
    let preset = CouplingSet::preset(modality);
    let mut couplings: Vec<Coupling> = preset
        .couplings()
        .iter()
        .filter(|c| custom.iter().all(|n| n.child != c.child))
        .copied()
        .collect();
    couplings.extend(custom);
    CouplingSet::custom(couplings)
}

/// Maps a builder error to the spec field it concerns.
fn model_error(context: &str, e: ModelError) -> FieldError {
    let (field, code) = match &e {
        ModelError::BadLength { .. } => ("segment_overrides", "SEGMENT_LENGTH_INVALID"),
        ModelError::BadAngle { .. } => ("betas", "BETA_INVALID"),
        ModelError::BadScale { .. } => ("hand_length_m", "HAND_LENGTH_IMPLAUSIBLE"),
        ModelError::AxisNotFinite { .. } | ModelError::NonUnitAxis { .. } | ModelError::AxisAgainstDefault { .. } => {
            ("axis_overrides", "AXIS_INVALID")
        }
        ModelError::BadLimits { .. } => ("safe_limits", "LIMITS_INVALID"),
        ModelError::NotALongFinger(_) => ("betas", "FINGER_INVALID"),
        ModelError::Coupling { .. } => ("couplings", "COUPLING_INVALID"),
        ModelError::Rom { .. } => ("safe_limits", "ROM_EMPTY"),
    };
    let field = if context.is_empty() || matches!(e, ModelError::Coupling { .. } | ModelError::Rom { .. }) {
        field.to_owned()
    } else {
        context.to_owned()
    };
    FieldError::new(field, code, e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::SegmentOverride;
    use crate::kinematics::Side;

    #[test]
    fn buchholz_reproduces_the_worked_example() {
        // Reference README: hand length 185 mm -> index 69.2 / 45.3 / 26.5 / 17.9 mm.
        let (model, segments) = build_model(&ModelSpec::from_hand_length(Side::Right, 0.185)).unwrap();
        let l = model.finger_geometry(Finger::Index).unwrap().lengths;
        for (got, mm) in l.iter().zip([69.2, 45.3, 26.5, 17.9]) {
            assert!((got * 1000.0 - mm).abs() < 0.05, "{got} vs {mm} mm");
        }
        assert_eq!(segments.len(), 19);
        assert!(segments[0].source.starts_with("buchholz_1992"));
    }

    #[test]
    fn uniform_scaling_at_174_mm_is_the_reference() {
        let mut spec = ModelSpec::from_hand_length(Side::Right, 0.174);
        spec.scaling_method = ScalingMethod::Uniform;
        let (model, _) = build_model(&spec).unwrap();
        let reference = HandModel::default_median_male();
        for f in Finger::LONG {
            let (a, b) = (model.finger_geometry(f).unwrap(), reference.finger_geometry(f).unwrap());
            for (x, y) in a.lengths.iter().zip(&b.lengths) {
                assert!((x - y).abs() < 1e-15);
            }
        }
        let th = crate::kinematics::JointAngles::ZERO;
        for f in Finger::ALL {
            assert!((model.tip_position(f, &th) - reference.tip_position(f, &th)).norm() < 1e-12);
        }
    }

    #[test]
    fn implausible_input_names_the_field() {
        for hl in [f64::NAN, f64::INFINITY, 0.05, 0.35, -0.18] {
            let e = build_model(&ModelSpec::from_hand_length(Side::Left, hl)).unwrap_err();
            assert_eq!(e.field, "hand_length_m");
        }
        let mut spec = ModelSpec::from_hand_length(Side::Right, 0.18);
        spec.segment_overrides.push(SegmentOverride {
            finger: Finger::Index,
            segment: 2,
            length_m: 0.0,
        });
        assert_eq!(build_model(&spec).unwrap_err().field, "segment_overrides[0].length_m");
        spec.segment_overrides[0] = SegmentOverride {
            finger: Finger::Thumb,
            segment: 4,
            length_m: 0.03,
        };
        assert_eq!(build_model(&spec).unwrap_err().field, "segment_overrides[0].segment");
    }

    #[test]
    fn measured_overrides_win_and_are_recorded() {
        let mut spec = ModelSpec::from_hand_length(Side::Right, 0.18);
        spec.segment_overrides.push(SegmentOverride {
            finger: Finger::Middle,
            segment: 3,
            length_m: 0.031,
        });
        let (model, segments) = build_model(&spec).unwrap();
        assert_eq!(model.finger_geometry(Finger::Middle).unwrap().lengths[2], 0.031);
        let s = segments
            .iter()
            .find(|s| s.finger == Finger::Middle && s.segment == 3)
            .unwrap();
        assert_eq!(s.source, "measured");
    }
}

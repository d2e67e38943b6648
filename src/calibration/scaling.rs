//! From a `ModelSpec` to a `HandModel`: segment lengths from the hand length (Buchholz 1992 or
//! uniform), measured overrides, betas, couplings, safe limits and axes, with the provenance of
//! every length. Implausible input is a `FieldError` naming the field.

use crate::domain::{FieldError, ModelSpec, ScalingMethod, SegmentLength};
use crate::kinematics::{
    CouplingSet, Finger, GeometryRules, HandModel, HandModelBuilder, JOINT_COUNT, JointId, Modality, ModelError,
};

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

/// Builds the model of a spec under the current geometry rules and lists where each segment
/// length came from.
pub fn build_model(spec: &ModelSpec) -> Result<(HandModel, Vec<SegmentLength>), FieldError> {
    build_model_with_rules(spec, GeometryRules::CURRENT)
}

/// As [`build_model`], under given geometry rules (a stored version's own).
pub fn build_model_with_rules(
    spec: &ModelSpec,
    rules: GeometryRules,
) -> Result<(HandModel, Vec<SegmentLength>), FieldError> {
    // Plausible by its type (`HandLength`).
    let hl = spec.hand_length_m.metres();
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
    let reference = HandModelBuilder::median_male()
        .geometry_rules(rules)
        .build()
        .map_err(|e| model_error("", e))?;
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
                        Finger::Index | Finger::Middle | Finger::Ring | Finger::Little => BUCHHOLZ_LONG[f.index()].1[s],
                    };
                    (ratio * hl, format!("buchholz_1992: {ratio} x hand length"))
                }
                ScalingMethod::Uniform => {
                    let base = match f {
                        Finger::Thumb => reference.thumb_segment_lengths()[s],
                        Finger::Index | Finger::Middle | Finger::Ring | Finger::Little => {
                            reference.finger_geometry(f).map(|g| g.lengths[s]).unwrap_or(0.0)
                        }
                    };
                    (base * scale, format!("uniform: {:.5} m x {hl} m / 0.174 m", base))
                }
            };
            lengths[f.index()][s] = value;
            sources[f.index()][s] = source;
        }
    }
    let mut seen = [[false; 4]; 5];
    // The field a thumb metacarpal too short for the hand is refused under.
    let mut thumb_metacarpal_field = "hand_length_m".to_owned();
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
        if o.finger == Finger::Thumb && o.segment == 1 {
            thumb_metacarpal_field = format!("{field}.length_m");
        }
    }

    let mut b = HandModelBuilder::median_male()
        .geometry_rules(rules)
        .side(spec.side)
        .palm_scale(scale);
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
    let model = b.build().map_err(|e| match e {
        ModelError::ThumbMetacarpalTooShort { .. } => model_error(&thumb_metacarpal_field, e),
        e @ (ModelError::BadLength { .. }
        | ModelError::BadAngle { .. }
        | ModelError::BadScale { .. }
        | ModelError::AxisNotFinite { .. }
        | ModelError::NonUnitAxis { .. }
        | ModelError::AxisAgainstDefault { .. }
        | ModelError::BadLimits { .. }
        | ModelError::NotALongFinger(_)
        | ModelError::Coupling { .. }
        | ModelError::Rom { .. }) => model_error("", e),
    })?;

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
        ModelError::ThumbMetacarpalTooShort { .. } => ("segment_overrides", "THUMB_METACARPAL_TOO_SHORT"),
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
    use crate::domain::HandLength;
    use crate::domain::SegmentOverride;
    use crate::kinematics::Side;

    fn spec_of(side: Side, hand_length_m: f64) -> ModelSpec {
        ModelSpec::from_hand_length(side, HandLength::parse("hand_length_m", hand_length_m).unwrap())
    }

    #[test]
    fn buchholz_reproduces_the_worked_example() {
        // Reference README: hand length 185 mm -> index 69.2 / 45.3 / 26.5 / 17.9 mm.
        let (model, segments) = build_model(&spec_of(Side::Right, 0.185)).unwrap();
        let l = model.finger_geometry(Finger::Index).unwrap().lengths;
        for (got, mm) in l.iter().zip([69.2, 45.3, 26.5, 17.9]) {
            assert!((got * 1000.0 - mm).abs() < 0.05, "{got} vs {mm} mm");
        }
        assert_eq!(segments.len(), 19);
        assert!(segments[0].source.starts_with("buchholz_1992"));
    }

    #[test]
    fn uniform_scaling_at_174_mm_is_the_reference() {
        let mut spec = spec_of(Side::Right, 0.174);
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
        // Implausible hand lengths cannot reach the scaling: `HandLength` refuses them.
        let mut spec = spec_of(Side::Right, 0.18);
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
        let mut spec = spec_of(Side::Right, 0.18);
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

    /// TMC_FE axis point, TMC_AA and MCP centres of a model at neutral.
    fn thumb_centres(model: &HandModel) -> [nalgebra::Vector3<f64>; 3] {
        let chain = model.chain(Finger::Thumb);
        [0, 1, 2].map(|i| chain.neutral_axis(i).1)
    }

    fn urdf_offset(name: &str) -> nalgebra::Vector3<f64> {
        let joint: crate::kinematics::JointId = name.parse().unwrap();
        nalgebra::Vector3::from(crate::kinematics::defaults::urdf_joint(joint).origin_xyz)
    }

    /// DESIGN.md section 3: the thumb metacarpal length runs from TMC_FE to the MCP, the
    /// TMC_FE -> TMC_AA offset scales with the hand, the TMC_AA -> MCP leg keeps its direction.
    #[test]
    fn the_thumb_metacarpal_runs_from_tmc_fe_to_the_mcp() {
        let mut spec = spec_of(Side::Right, 0.185);
        let measured = 0.045;
        for overridden in [false, true] {
            if overridden {
                spec.segment_overrides.push(SegmentOverride {
                    finger: Finger::Thumb,
                    segment: 1,
                    length_m: measured,
                });
            }
            let (model, segments) = build_model(&spec).unwrap();
            let stored = segments
                .iter()
                .find(|s| s.finger == Finger::Thumb && s.segment == 1)
                .unwrap()
                .length_m;
            assert_eq!(stored, if overridden { measured } else { 0.251 * 0.185 });
            let [fe, aa, mcp] = thumb_centres(&model);
            assert!(((mcp - fe).norm() - stored).abs() < 1e-12, "{}", (mcp - fe).norm());
            let offset = urdf_offset("ThumbTMC_AA") * (0.185 / 0.174);
            assert!(((aa - fe) - model.chain(Finger::Thumb).neutral_frame(0).rotation * offset).norm() < 1e-15);
            let leg = urdf_offset("ThumbMCP").normalize();
            let got = model.thumb_geometry().offsets[1].normalize();
            assert!((got - leg).norm() < 1e-15);
            assert!((model.thumb_segment_lengths()[0] - stored).abs() < 1e-15);
        }
    }

    #[test]
    fn uniform_scaling_at_174_mm_keeps_the_urdf_thumb() {
        let mut spec = spec_of(Side::Right, 0.174);
        spec.scaling_method = ScalingMethod::Uniform;
        let (model, segments) = build_model(&spec).unwrap();
        let stored = segments
            .iter()
            .find(|s| s.finger == Finger::Thumb && s.segment == 1)
            .unwrap()
            .length_m;
        assert!((stored - 0.04459).abs() < 5e-6, "{stored}");
        let urdf = [
            urdf_offset("ThumbTMC_AA"),
            urdf_offset("ThumbMCP"),
            urdf_offset("ThumbIP"),
        ];
        for (got, want) in model.thumb_geometry().offsets.iter().zip(&urdf) {
            assert!((got - want).norm() < 1e-15, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn a_thumb_metacarpal_not_longer_than_the_tmc_offset_is_refused() {
        let offset = urdf_offset("ThumbTMC_AA").norm() * (0.2 / 0.174);
        for length in [offset, offset * 0.5] {
            let mut spec = spec_of(Side::Left, 0.2);
            spec.segment_overrides.push(SegmentOverride {
                finger: Finger::Index,
                segment: 1,
                length_m: 0.07,
            });
            spec.segment_overrides.push(SegmentOverride {
                finger: Finger::Thumb,
                segment: 1,
                length_m: length,
            });
            let e = build_model(&spec).unwrap_err();
            assert_eq!(e.field, "segment_overrides[1].length_m");
            assert_eq!(e.code, "THUMB_METACARPAL_TOO_SHORT");
            assert!(e.reason.contains("TMC_FE"), "{}", e.reason);
        }
        let mut spec = spec_of(Side::Left, 0.2);
        spec.segment_overrides.push(SegmentOverride {
            finger: Finger::Thumb,
            segment: 1,
            length_m: offset * 1.01,
        });
        let (model, _) = build_model(&spec).unwrap();
        let [fe, _, mcp] = thumb_centres(&model);
        assert!(((mcp - fe).norm() - offset * 1.01).abs() < 1e-12);
    }

    /// The first rules, kept for versions stored under them: the metacarpal length ran from
    /// TMC_AA, the offset scaled with it, and beta1 moved nothing.
    #[test]
    fn the_first_rules_rebuild_what_they_built() {
        let mut spec = spec_of(Side::Right, 0.185);
        let (model, _) = build_model_with_rules(&spec, GeometryRules::V1).unwrap();
        let [fe, aa, mcp] = thumb_centres(&model);
        let stored = 0.251 * 0.185;
        assert!(((mcp - aa).norm() - stored).abs() < 1e-12);
        let s = stored / urdf_offset("ThumbMCP").norm();
        assert!(((aa - fe).norm() - urdf_offset("ThumbTMC_AA").norm() * s).abs() < 1e-12);
        assert_eq!(model.geometry_rules(), GeometryRules::V1);
        let th = crate::kinematics::JointAngles::ZERO;
        spec.betas.push((Finger::Index, [0.2, 0.0, 0.0, 0.0]));
        let (turned, _) = build_model_with_rules(&spec, GeometryRules::V1).unwrap();
        let mcp = |m: &HandModel| m.chain(Finger::Index).neutral_axis(1).1;
        assert!((mcp(&turned) - mcp(&model)).norm() < 1e-15);
        assert!((turned.tip_position(Finger::Middle, &th) - model.tip_position(Finger::Middle, &th)).norm() < 1e-15);
        let (now, _) = build_model(&spec).unwrap();
        assert!((mcp(&now) - mcp(&model)).norm() > 1e-3, "the current rules move it");
    }
}

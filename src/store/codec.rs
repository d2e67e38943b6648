//! The store's codec: the one place where the JSON columns and the blobs of the store are
//! encoded and decoded (a model version's spec and provenance, a session's sample layout and
//! metrics, a recording's header and sample blob), and the text columns of the domain's enums
//! (modality, joint, recording kind). Every backend writes and reads these bytes, so they stay
//! exactly what the first version of the store wrote.
//!
//! Decoding a value read from the database that does not fit is [`StoreError::Corrupt`], naming
//! the column; encoding a value that cannot be written is [`StoreError::Encode`].
//!
//! Recording blob layout, per sample, little-endian f64 values:
//! - orientation: t, proximal (w, x, y, z), distal (w, x, y, z): 9 values;
//! - raw: t, proximal gyro (3), proximal accel (3), distal gyro (3), distal accel (3), then the
//!   proximal magnetometer (3) and the distal one (3) when the header says they are there.
//!
//! Session chunk blobs are not here: their format belongs to `sessions::chunk`, and the store
//! keeps them as the bytes it is given.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::StoreError;
use crate::calibration::identify::{OrientationRecording, RawRecording, RawSamples};
use crate::calibration::recording::{MadgwickSettings, RecordingHeader, RecordingKind, RecordingSamples};
use crate::domain::{ModelSpec, Provenance};
use crate::kinematics::{JointId, Modality};
use crate::progress::SessionMetrics;
use crate::sessions::samples::SampleLayout;

pub const SPEC_COLUMN: &str = "model_versions.spec_json";
pub const PROVENANCE_COLUMN: &str = "model_versions.provenance_json";
pub const LAYOUT_COLUMN: &str = "sessions.layout_json";
pub const METRICS_COLUMN: &str = "sessions.metrics_json";
pub const MODALITY_COLUMN: &str = "sessions.modality";
pub const JOINT_COLUMN: &str = "recordings.joint";
pub const KIND_COLUMN: &str = "recordings.kind";
pub const HEADER_COLUMN: &str = "recordings.header_json";
pub const SAMPLES_COLUMN: &str = "recordings.samples";

fn corrupt(column: &str, reason: impl std::fmt::Display) -> StoreError {
    StoreError::Corrupt(format!("{column}: {reason}"))
}

fn to_json<T: Serialize>(column: &'static str, value: &T) -> Result<String, StoreError> {
    serde_json::to_string(value).map_err(|e| StoreError::Encode {
        column,
        reason: e.to_string(),
    })
}

fn from_json<'a, T: Deserialize<'a>>(column: &str, text: &'a str) -> Result<T, StoreError> {
    serde_json::from_str(text).map_err(|e| corrupt(column, e))
}

pub fn encode_spec(spec: &ModelSpec) -> Result<String, StoreError> {
    to_json(SPEC_COLUMN, spec)
}

pub fn decode_spec(text: &str) -> Result<ModelSpec, StoreError> {
    from_json(SPEC_COLUMN, text)
}

pub fn encode_provenance(provenance: &Provenance) -> Result<String, StoreError> {
    to_json(PROVENANCE_COLUMN, provenance)
}

pub fn decode_provenance(text: &str) -> Result<Provenance, StoreError> {
    from_json(PROVENANCE_COLUMN, text)
}

pub fn encode_layout(layout: &SampleLayout) -> Result<String, StoreError> {
    to_json(LAYOUT_COLUMN, layout)
}

pub fn decode_layout(text: &str) -> Result<SampleLayout, StoreError> {
    from_json(LAYOUT_COLUMN, text)
}

pub fn encode_metrics(metrics: &SessionMetrics) -> Result<String, StoreError> {
    to_json(METRICS_COLUMN, metrics)
}

pub fn decode_metrics(text: &str) -> Result<SessionMetrics, StoreError> {
    from_json(METRICS_COLUMN, text)
}

/// `Modality::name()`.
pub fn modality_text(modality: Modality) -> &'static str {
    modality.name()
}

pub fn decode_modality(text: &str) -> Result<Modality, StoreError> {
    text.parse().map_err(|_| corrupt(MODALITY_COLUMN, format!("{text:?}")))
}

/// `JointId::name()`.
pub fn joint_text(joint: JointId) -> &'static str {
    joint.name()
}

pub fn decode_joint(text: &str) -> Result<JointId, StoreError> {
    JointId::ALL
        .into_iter()
        .find(|j| j.name() == text)
        .ok_or_else(|| corrupt(JOINT_COLUMN, format!("{text:?}")))
}

pub fn kind_text(kind: RecordingKind) -> &'static str {
    kind.name()
}

pub fn decode_kind(text: &str) -> Result<RecordingKind, StoreError> {
    RecordingKind::parse(text).ok_or_else(|| corrupt(KIND_COLUMN, format!("{text:?} is not 'orientation' or 'raw'")))
}

/// The JSON header stored beside the blob (its field names and order are the stored format).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StoredHeader {
    /// (w, x, y, z).
    proximal_mounting: Option<[f64; 4]>,
    distal_mounting: Option<[f64; 4]>,
    sample_rate_hz: Option<f64>,
    madgwick_gain: Option<f64>,
    #[serde(default)]
    proximal_mag: bool,
    #[serde(default)]
    distal_mag: bool,
}

pub fn encode_header(header: &RecordingHeader) -> Result<String, StoreError> {
    let stored = StoredHeader {
        proximal_mounting: header.proximal_mounting,
        distal_mounting: header.distal_mounting,
        sample_rate_hz: header.madgwick.map(|m| m.sample_rate_hz),
        madgwick_gain: header.madgwick.map(|m| m.gain),
        proximal_mag: header.proximal_mag,
        distal_mag: header.distal_mag,
    };
    to_json(HEADER_COLUMN, &stored)
}

pub fn decode_header(text: &str) -> Result<RecordingHeader, StoreError> {
    let h: StoredHeader = from_json(HEADER_COLUMN, text)?;
    Ok(RecordingHeader {
        proximal_mounting: h.proximal_mounting,
        distal_mounting: h.distal_mounting,
        madgwick: match (h.sample_rate_hz, h.madgwick_gain) {
            (Some(sample_rate_hz), Some(gain)) => Some(MadgwickSettings { sample_rate_hz, gain }),
            _ => None,
        },
        proximal_mag: h.proximal_mag,
        distal_mag: h.distal_mag,
    })
}

fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

fn unit(q: [f64; 4]) -> UnitQuaternion<f64> {
    // Stored values were unit when written: kept bit for bit, renormalised only if altered.
    let q = Quaternion::new(q[0], q[1], q[2], q[3]);
    if (q.norm() - 1.0).abs() < 1e-12 {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::from_quaternion(q)
    }
}

/// The sample blob of a recording (its header is [`RecordingSamples::header`]).
pub fn encode_samples(samples: &RecordingSamples) -> Vec<u8> {
    let mut values: Vec<f64> = Vec::new();
    match samples {
        RecordingSamples::Orientation(r) => {
            values.reserve(r.timestamps_s.len() * 9);
            for ((t, p), d) in r.timestamps_s.iter().zip(&r.proximal).zip(&r.distal) {
                values.push(*t);
                values.extend(wxyz(p));
                values.extend(wxyz(d));
            }
        }
        RecordingSamples::Raw(r) => {
            let (p, d) = (&r.proximal, &r.distal);
            for i in 0..r.timestamps_s.len() {
                values.push(r.timestamps_s[i]);
                values.extend(p.gyro_rad_s[i].iter());
                values.extend(p.accel_m_s2[i].iter());
                values.extend(d.gyro_rad_s[i].iter());
                values.extend(d.accel_m_s2[i].iter());
                if let Some(m) = &p.mag {
                    values.extend(m[i].iter());
                }
                if let Some(m) = &d.mag {
                    values.extend(m[i].iter());
                }
            }
        }
    }
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The samples of a stored recording; `Corrupt` (naming `recordings.samples`) when the blob does
/// not fit the kind and header.
pub fn decode_samples(
    kind: RecordingKind,
    header: &RecordingHeader,
    blob: &[u8],
) -> Result<RecordingSamples, StoreError> {
    decode_samples_inner(kind, header, blob).map_err(|e| corrupt(SAMPLES_COLUMN, e))
}

fn decode_samples_inner(
    kind: RecordingKind,
    header: &RecordingHeader,
    blob: &[u8],
) -> Result<RecordingSamples, String> {
    if !blob.len().is_multiple_of(8) {
        return Err(format!(
            "blob of {} bytes is not a whole number of f64 values",
            blob.len()
        ));
    }
    let values: Vec<f64> = blob
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect();
    let proximal_mounting = header.proximal_mounting.map(unit);
    let distal_mounting = header.distal_mounting.map(unit);
    match kind {
        RecordingKind::Orientation => {
            if !values.len().is_multiple_of(9) {
                return Err(format!("{} values do not make orientation samples of 9", values.len()));
            }
            let n = values.len() / 9;
            let mut r = OrientationRecording {
                timestamps_s: Vec::with_capacity(n),
                proximal: Vec::with_capacity(n),
                distal: Vec::with_capacity(n),
                proximal_mounting,
                distal_mounting,
            };
            for s in values.chunks_exact(9) {
                r.timestamps_s.push(s[0]);
                r.proximal.push(unit([s[1], s[2], s[3], s[4]]));
                r.distal.push(unit([s[5], s[6], s[7], s[8]]));
            }
            Ok(RecordingSamples::Orientation(r))
        }
        RecordingKind::Raw => {
            let width = 13 + 3 * (usize::from(header.proximal_mag) + usize::from(header.distal_mag));
            if !values.len().is_multiple_of(width) {
                return Err(format!("{} values do not make raw samples of {width}", values.len()));
            }
            let Some(madgwick) = header.madgwick else {
                return Err("raw recording without Madgwick settings".to_owned());
            };
            let n = values.len() / width;
            let empty = |mag: bool| RawSamples {
                gyro_rad_s: Vec::with_capacity(n),
                accel_m_s2: Vec::with_capacity(n),
                mag: mag.then(|| Vec::with_capacity(n)),
            };
            let mut r = RawRecording {
                timestamps_s: Vec::with_capacity(n),
                proximal: empty(header.proximal_mag),
                distal: empty(header.distal_mag),
                proximal_mounting,
                distal_mounting,
                sample_rate_hz: madgwick.sample_rate_hz,
                madgwick_gain: madgwick.gain,
            };
            let v3 = |s: &[f64]| Vector3::new(s[0], s[1], s[2]);
            for s in values.chunks_exact(width) {
                r.timestamps_s.push(s[0]);
                r.proximal.gyro_rad_s.push(v3(&s[1..4]));
                r.proximal.accel_m_s2.push(v3(&s[4..7]));
                r.distal.gyro_rad_s.push(v3(&s[7..10]));
                r.distal.accel_m_s2.push(v3(&s[10..13]));
                let mut at = 13;
                if let Some(m) = &mut r.proximal.mag {
                    m.push(v3(&s[at..at + 3]));
                    at += 3;
                }
                if let Some(m) = &mut r.distal.mag {
                    m.push(v3(&s[at..at + 3]));
                }
            }
            Ok(RecordingSamples::Raw(r))
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::domain::ScalingMethod;
    use crate::kinematics::{Finger, Side};
    use crate::progress::TamGrade;
    use crate::progress::session_metrics::{CouplingFidelity, FingerMetrics, JointMetrics, Movement, Smoothness};
    use crate::sessions::imu::Segment;
    use crate::sessions::samples::{SampleKind, SensorSpec};

    /// Metrics with every kind of field filled in.
    pub(crate) fn metrics() -> SessionMetrics {
        SessionMetrics {
            sample_count: 120,
            duration_s: 1.19,
            joints: vec![JointMetrics {
                joint: JointId::IndexPIP,
                min_rad: 0.1,
                max_rad: 1.2,
                range_rad: 1.1,
                peak_speed_rad_s: 3.5,
                outside_safe: 2,
                outside_anatomical: 0,
            }],
            fingers: vec![FingerMetrics {
                finger: Finger::Index,
                tam_deg: 210.5,
                tam_normal_deg: 260.0,
                normal_from_other_hand: false,
                tam_percent_of_normal: 80.96,
                tam_grade: TamGrade::Good,
                strickland_percent: Some(77.0),
                strickland_grade: None,
            }],
            smoothness: Smoothness {
                segmentation_rule: "speed above 10 % of peak".to_owned(),
                movements: vec![Movement {
                    start_s: 0.1,
                    end_s: 0.9,
                    sparc: -1.7,
                    ldlj: -6.2,
                    peak_speed_rad_s: 3.5,
                }],
                repetitions: 1,
                repetition_rule: "flexion-extension cycles".to_owned(),
                sparc_median: -1.7,
                ldlj_median: -6.2,
            },
            coupling: vec![CouplingFidelity {
                child: JointId::IndexDIP,
                parent: JointId::IndexPIP,
                fitted_ratio: 0.66,
                model_ratio: 0.67,
                r_squared: 0.98,
            }],
            samples_outside_safe: 2,
            samples_outside_anatomical: 0,
            ik_residual_max_m: 0.0,
            ik_residual_rms_m: 0.0,
        }
    }

    fn q(a: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(a, 0.5 * a, -a)
    }

    pub(crate) fn orientation() -> RecordingSamples {
        RecordingSamples::Orientation(OrientationRecording {
            timestamps_s: vec![0.0, 0.01, 0.02],
            proximal: vec![q(0.1), q(0.2), q(0.3)],
            distal: vec![q(-0.1), q(-0.2), q(-0.3)],
            proximal_mounting: Some(q(0.7)),
            distal_mounting: None,
        })
    }

    fn raw() -> RecordingSamples {
        let v = |a: f64| Vector3::new(a, 2.0 * a, -a);
        RecordingSamples::Raw(RawRecording {
            timestamps_s: vec![0.0, 0.01],
            proximal: RawSamples {
                gyro_rad_s: vec![v(1.0), v(2.0)],
                accel_m_s2: vec![v(3.0), v(4.0)],
                mag: Some(vec![v(5.0), v(6.0)]),
            },
            distal: RawSamples {
                gyro_rad_s: vec![v(7.0), v(8.0)],
                accel_m_s2: vec![v(9.0), v(10.0)],
                mag: None,
            },
            proximal_mounting: None,
            distal_mounting: Some(q(0.2)),
            sample_rate_hz: 100.0,
            madgwick_gain: 0.1,
        })
    }

    /// `Corrupt` whose message starts with the column.
    fn assert_corrupt<T: std::fmt::Debug>(result: Result<T, StoreError>, column: &str) {
        match result {
            Err(StoreError::Corrupt(m)) => assert!(m.starts_with(&format!("{column}: ")), "{m}"),
            other => panic!("{column}: expected Corrupt, got {other:?}"),
        }
    }

    #[test]
    fn specs_and_provenance_round_trip() {
        let mut spec = ModelSpec::from_hand_length(
            Side::Left,
            crate::domain::HandLength::parse("hand_length_m", 0.183).unwrap(),
        );
        spec.scaling_method = ScalingMethod::Uniform;
        assert_eq!(decode_spec(&encode_spec(&spec).unwrap()).unwrap(), spec);
        let provenance = Provenance {
            scaling_method: ScalingMethod::Buchholz1992,
            coefficients: "Buchholz 1992".to_owned(),
            segments: Vec::new(),
            changed_by: "dr. x".to_owned(),
            reason: "first".to_owned(),
            created_at: 1_700_000_000_000_000,
            hand_length_definition: crate::domain::HAND_LENGTH_DEFINITION.to_owned(),
            calibration: None,
            geometry_rules: 2,
        };
        assert_eq!(
            decode_provenance(&encode_provenance(&provenance).unwrap()).unwrap(),
            provenance
        );
    }

    #[test]
    fn layouts_metrics_and_enum_columns_round_trip() {
        let layout = SampleLayout {
            kind: SampleKind::Imu,
            fingertips: vec![Finger::Index, Finger::Thumb],
            sensors: vec![SensorSpec {
                segment: Segment::Hand,
                mounting: [1.0, 0.0, 0.0, 0.0],
            }],
        };
        assert_eq!(decode_layout(&encode_layout(&layout).unwrap()).unwrap(), layout);
        let m = metrics();
        assert_eq!(decode_metrics(&encode_metrics(&m).unwrap()).unwrap(), m);
        for modality in Modality::ALL {
            assert_eq!(decode_modality(modality_text(modality)).unwrap(), modality);
        }
        for joint in JointId::ALL {
            assert_eq!(decode_joint(joint_text(joint)).unwrap(), joint);
        }
        for kind in [RecordingKind::Orientation, RecordingKind::Raw] {
            assert_eq!(decode_kind(kind_text(kind)).unwrap(), kind);
        }
    }

    #[test]
    fn orientation_and_raw_recordings_round_trip() {
        for samples in [orientation(), raw()] {
            let header = decode_header(&encode_header(&samples.header()).unwrap()).unwrap();
            assert_eq!(header, samples.header());
            let back = decode_samples(samples.kind(), &header, &encode_samples(&samples)).unwrap();
            match (&samples, &back) {
                (RecordingSamples::Orientation(a), RecordingSamples::Orientation(b)) => {
                    assert_eq!(a.timestamps_s, b.timestamps_s);
                    for (x, y) in a
                        .proximal
                        .iter()
                        .chain(&a.distal)
                        .zip(b.proximal.iter().chain(&b.distal))
                    {
                        assert!(x.angle_to(y) < 1e-12);
                    }
                }
                (RecordingSamples::Raw(a), RecordingSamples::Raw(b)) => assert_eq!(a, b),
                (RecordingSamples::Orientation(_), RecordingSamples::Raw(_))
                | (RecordingSamples::Raw(_), RecordingSamples::Orientation(_)) => panic!("kind changed"),
            }
        }
    }

    /// The stored bytes stay those the first store wrote (existing databases read as before).
    #[test]
    fn the_header_and_blob_formats_are_unchanged() {
        let header = RecordingHeader {
            proximal_mounting: Some([1.0, 0.0, 0.0, 0.0]),
            distal_mounting: None,
            madgwick: Some(MadgwickSettings {
                sample_rate_hz: 100.0,
                gain: 0.1,
            }),
            proximal_mag: true,
            distal_mag: false,
        };
        assert_eq!(
            encode_header(&header).unwrap(),
            r#"{"proximal_mounting":[1.0,0.0,0.0,0.0],"distal_mounting":null,"sample_rate_hz":100.0,"madgwick_gain":0.1,"proximal_mag":true,"distal_mag":false}"#
        );
        // Headers written before the magnetometer flags existed.
        let old = decode_header(
            r#"{"proximal_mounting":null,"distal_mounting":null,"sample_rate_hz":null,"madgwick_gain":null}"#,
        )
        .unwrap();
        assert_eq!((old.madgwick, old.proximal_mag, old.distal_mag), (None, false, false));
        let blob = encode_samples(&orientation());
        assert_eq!(blob.len(), 3 * 9 * 8);
        assert_eq!(blob[8 * 9..8 * 10], 0.01f64.to_le_bytes());
    }

    #[test]
    fn corrupt_values_are_corrupt_naming_the_column() {
        assert_corrupt(decode_spec("{"), SPEC_COLUMN);
        assert_corrupt(decode_provenance("{}"), PROVENANCE_COLUMN);
        assert_corrupt(decode_layout("[]"), LAYOUT_COLUMN);
        assert_corrupt(decode_metrics("null"), METRICS_COLUMN);
        assert_corrupt(decode_modality("swimming"), MODALITY_COLUMN);
        assert_corrupt(decode_joint("IndexTIP"), JOINT_COLUMN);
        assert_corrupt(decode_kind("video"), KIND_COLUMN);
        assert_corrupt(decode_header("{\"proximal_mounting\":[1]}"), HEADER_COLUMN);
        let orientation_header = orientation().header();
        let raw_header = raw().header();
        for (kind, header, blob) in [
            (RecordingKind::Orientation, &orientation_header, vec![0u8; 8 * 9 + 3]),
            (RecordingKind::Orientation, &orientation_header, vec![0u8; 8 * 10]),
            (RecordingKind::Raw, &raw_header, vec![0u8; 8 * 13]),
            (RecordingKind::Raw, &orientation_header, vec![0u8; 8 * 13]),
        ] {
            assert_corrupt(decode_samples(kind, header, &blob), SAMPLES_COLUMN);
        }
    }
}

//! A calibration recording's samples and their compact stored form: one blob of little-endian
//! f64 values per recording, plus a small JSON header (mountings, Madgwick settings, which
//! sensors carry a magnetometer).
//!
//! Blob layout, per sample:
//! - orientation: t, proximal (w, x, y, z), distal (w, x, y, z): 9 values;
//! - raw: t, proximal gyro (3), proximal accel (3), distal gyro (3), distal accel (3), then the
//!   proximal magnetometer (3) and the distal one (3) when the header says they are there.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::calibration::identify::{OrientationRecording, RawRecording, RawSamples};

/// A recording's samples, validated.
#[derive(Debug, Clone, PartialEq)]
pub enum RecordingSamples {
    Orientation(OrientationRecording),
    Raw(RawRecording),
}

impl RecordingSamples {
    pub fn kind(&self) -> &'static str {
        match self {
            RecordingSamples::Orientation(_) => "orientation",
            RecordingSamples::Raw(_) => "raw",
        }
    }

    pub fn timestamps(&self) -> &[f64] {
        match self {
            RecordingSamples::Orientation(r) => &r.timestamps_s,
            RecordingSamples::Raw(r) => &r.timestamps_s,
        }
    }

    pub fn len(&self) -> usize {
        self.timestamps().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Seconds from the first to the last sample.
    pub fn duration_s(&self) -> f64 {
        match (self.timestamps().first(), self.timestamps().last()) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        }
    }

    pub fn mountings(&self) -> (Option<UnitQuaternion<f64>>, Option<UnitQuaternion<f64>>) {
        match self {
            RecordingSamples::Orientation(r) => (r.proximal_mounting, r.distal_mounting),
            RecordingSamples::Raw(r) => (r.proximal_mounting, r.distal_mounting),
        }
    }
}

/// The JSON header stored beside the blob.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredHeader {
    /// (w, x, y, z).
    pub proximal_mounting: Option<[f64; 4]>,
    pub distal_mounting: Option<[f64; 4]>,
    pub sample_rate_hz: Option<f64>,
    pub madgwick_gain: Option<f64>,
    #[serde(default)]
    pub proximal_mag: bool,
    #[serde(default)]
    pub distal_mag: bool,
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

/// The header and blob to store.
pub fn encode(samples: &RecordingSamples) -> (StoredHeader, Vec<u8>) {
    let (pm, dm) = samples.mountings();
    let mut values: Vec<f64> = Vec::new();
    let header = match samples {
        RecordingSamples::Orientation(r) => {
            values.reserve(r.timestamps_s.len() * 9);
            for ((t, p), d) in r.timestamps_s.iter().zip(&r.proximal).zip(&r.distal) {
                values.push(*t);
                values.extend(wxyz(p));
                values.extend(wxyz(d));
            }
            StoredHeader {
                proximal_mounting: pm.as_ref().map(wxyz),
                distal_mounting: dm.as_ref().map(wxyz),
                sample_rate_hz: None,
                madgwick_gain: None,
                proximal_mag: false,
                distal_mag: false,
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
            StoredHeader {
                proximal_mounting: pm.as_ref().map(wxyz),
                distal_mounting: dm.as_ref().map(wxyz),
                sample_rate_hz: Some(r.sample_rate_hz),
                madgwick_gain: Some(r.madgwick_gain),
                proximal_mag: p.mag.is_some(),
                distal_mag: d.mag.is_some(),
            }
        }
    };
    let blob = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    (header, blob)
}

/// The samples of a stored recording; `Err` names what does not fit (stored data is corrupt).
pub fn decode(kind: &str, header: &StoredHeader, blob: &[u8]) -> Result<RecordingSamples, String> {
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
        "orientation" => {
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
        "raw" => {
            let width = 13 + 3 * (usize::from(header.proximal_mag) + usize::from(header.distal_mag));
            if !values.len().is_multiple_of(width) {
                return Err(format!("{} values do not make raw samples of {width}", values.len()));
            }
            let (Some(sample_rate_hz), Some(madgwick_gain)) = (header.sample_rate_hz, header.madgwick_gain) else {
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
                sample_rate_hz,
                madgwick_gain,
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
        other => Err(format!("unknown recording kind {other:?}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orientation_and_raw_recordings_round_trip() {
        let q = |a: f64| UnitQuaternion::from_euler_angles(a, 0.5 * a, -a);
        let orientation = RecordingSamples::Orientation(OrientationRecording {
            timestamps_s: vec![0.0, 0.01, 0.02],
            proximal: vec![q(0.1), q(0.2), q(0.3)],
            distal: vec![q(-0.1), q(-0.2), q(-0.3)],
            proximal_mounting: Some(q(0.7)),
            distal_mounting: None,
        });
        let v = |a: f64| Vector3::new(a, 2.0 * a, -a);
        let raw = RecordingSamples::Raw(RawRecording {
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
        });
        for samples in [orientation, raw] {
            let (header, blob) = encode(&samples);
            let json = serde_json::to_string(&header).expect("json");
            let header: StoredHeader = serde_json::from_str(&json).expect("parses");
            let back = decode(samples.kind(), &header, &blob).expect("decodes");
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
                _ => panic!("kind changed"),
            }
        }
    }

    #[test]
    fn truncated_blobs_are_errors() {
        let header = StoredHeader {
            proximal_mounting: None,
            distal_mounting: None,
            sample_rate_hz: None,
            madgwick_gain: None,
            proximal_mag: false,
            distal_mag: false,
        };
        assert!(decode("orientation", &header, &[0u8; 8 * 9 + 3]).is_err());
        assert!(decode("orientation", &header, &[0u8; 8 * 10]).is_err());
        assert!(decode("raw", &header, &[0u8; 8 * 13]).is_err(), "no Madgwick settings");
        assert!(decode("video", &header, &[]).is_err());
    }
}

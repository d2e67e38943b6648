//! A calibration recording's samples, validated, as the identification takes them (the stored
//! form, one blob of f64 values and a small header, is the store codec's business).

use nalgebra::UnitQuaternion;

use super::identify::{OrientationRecording, RawRecording};

/// A recording's samples, validated.
#[derive(Debug, Clone, PartialEq)]
pub enum RecordingSamples {
    Orientation(OrientationRecording),
    Raw(RawRecording),
}

/// Which samples a recording holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RecordingKind {
    /// Orientations of the two segments.
    Orientation,
    /// Gyro and accelerometer (and maybe magnetometer) samples, fused with a Madgwick filter.
    Raw,
}

impl RecordingKind {
    /// The stored spelling: `orientation` or `raw`.
    pub fn name(self) -> &'static str {
        match self {
            RecordingKind::Orientation => "orientation",
            RecordingKind::Raw => "raw",
        }
    }

    pub fn parse(text: &str) -> Option<RecordingKind> {
        match text {
            "orientation" => Some(RecordingKind::Orientation),
            "raw" => Some(RecordingKind::Raw),
            _ => None,
        }
    }
}

/// The Madgwick filter settings of a raw recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MadgwickSettings {
    pub sample_rate_hz: f64,
    pub gain: f64,
}

/// What describes a recording's samples besides the samples themselves: the sensor mountings,
/// the Madgwick settings of a raw recording, and which sensors carry a magnetometer.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingHeader {
    /// (w, x, y, z), as the recording was made with.
    pub proximal_mounting: Option<[f64; 4]>,
    pub distal_mounting: Option<[f64; 4]>,
    /// Raw recordings only.
    pub madgwick: Option<MadgwickSettings>,
    pub proximal_mag: bool,
    pub distal_mag: bool,
}

fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

impl RecordingSamples {
    pub fn kind(&self) -> RecordingKind {
        match self {
            RecordingSamples::Orientation(_) => RecordingKind::Orientation,
            RecordingSamples::Raw(_) => RecordingKind::Raw,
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

    /// The header of these samples.
    pub fn header(&self) -> RecordingHeader {
        let (pm, dm) = self.mountings();
        let (madgwick, proximal_mag, distal_mag) = match self {
            RecordingSamples::Orientation(_) => (None, false, false),
            RecordingSamples::Raw(r) => (
                Some(MadgwickSettings {
                    sample_rate_hz: r.sample_rate_hz,
                    gain: r.madgwick_gain,
                }),
                r.proximal.mag.is_some(),
                r.distal.mag.is_some(),
            ),
        };
        RecordingHeader {
            proximal_mounting: pm.as_ref().map(wxyz),
            distal_mounting: dm.as_ref().map(wxyz),
            madgwick,
            proximal_mag,
            distal_mag,
        }
    }
}

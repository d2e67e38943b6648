//! Arbitrary stored recordings and sample streams -> `store::codec::decode_samples` and the axis
//! identification: never panic; a decoded blob re-encodes to the same bytes; identification
//! answers an axis of unit length or an error.
#![no_main]

use arbitrary::Arbitrary;
use handmodel::calibration::identify::{IdentifyOptions, OrientationRecording, identify_axis};
use handmodel::calibration::recording::{MadgwickSettings, RecordingHeader, RecordingKind};
use handmodel::store::codec::{decode_samples, encode_samples};
use libfuzzer_sys::fuzz_target;
use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};

#[derive(Debug, Arbitrary)]
struct Input<'a> {
    raw: bool,
    proximal_mag: bool,
    distal_mag: bool,
    rate: f64,
    gain: f64,
    blob: &'a [u8],
    /// (dt, proximal wxyz, distal wxyz) for identification.
    samples: Vec<(u8, [i8; 4], [i8; 4])>,
    static_s: u8,
}

fn q(v: [i8; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(
        f64::from(v[0]) + 0.5,
        f64::from(v[1]),
        f64::from(v[2]),
        f64::from(v[3]),
    ))
}

fuzz_target!(|input: Input| {
    let header = RecordingHeader {
        proximal_mounting: None,
        distal_mounting: None,
        madgwick: input.raw.then_some(MadgwickSettings {
            sample_rate_hz: input.rate,
            gain: input.gain,
        }),
        proximal_mag: input.proximal_mag,
        distal_mag: input.distal_mag,
    };
    let kind = if input.raw { RecordingKind::Raw } else { RecordingKind::Orientation };
    if let Ok(samples) = decode_samples(kind, &header, input.blob)
        && input.raw
    {
        // Raw values are stored as given: the blob round-trips bit for bit.
        assert_eq!(encode_samples(&samples), input.blob);
    }

    let mut t = 0.0;
    let mut recording = OrientationRecording {
        timestamps_s: Vec::new(),
        proximal: Vec::new(),
        distal: Vec::new(),
        proximal_mounting: None,
        distal_mounting: None,
    };
    for (dt, p, d) in input.samples.iter().take(2000) {
        t += f64::from(*dt) / 100.0 + 0.001;
        recording.timestamps_s.push(t);
        recording.proximal.push(q(*p));
        recording.distal.push(q(*d));
    }
    let options = IdentifyOptions {
        static_s: 0.5 + f64::from(input.static_s) / 100.0,
        min_angle_rad: 0.05,
        default_axis: Unit::new_unchecked(Vector3::x()),
    };
    if let Ok(estimate) = identify_axis(&recording, &options) {
        assert!((estimate.axis.norm() - 1.0).abs() < 1e-9);
        assert!(estimate.axis.x >= 0.0, "the sign follows the default axis");
    }
});

//! `synth-recording`: a synthetic calibration recording (a known hinge axis, noisy sensors) as
//! the proto3 JSON messages of CalibrationService/UploadRecording, one per line (grpcurl reads one
//! message after another).

use std::fmt::Write as _;

use nalgebra::{Unit, UnitQuaternion, Vector3};
use serde::Serialize;

use super::args::{parse_joint, parse_number};
use super::error::CliError;
use crate::calibration::synth::{SynthOptions, orientation_recording};
use crate::kinematics::{JointId, Side};

#[derive(Debug, clap::Args)]
pub struct SynthRecordingArgs {
    /// Include the header message for this patient ("patients/{id}"); without it only the
    /// sample chunks are printed (to follow a header of your own).
    #[arg(long)]
    pub parent: Option<String>,
    /// The joint (for the header).
    #[arg(long, value_parser = parse_joint, default_value = "IndexPIP")]
    pub joint: JointId,
    /// The hand (for the header).
    #[arg(long, value_enum, default_value = "right")]
    pub side: Side,
    /// The true axis in the proximal segment frame (normalised); default the paper's PIP axis.
    #[arg(long, num_args = 3, value_parser = parse_number, default_values = ["0.998", "0.024", "0.061"])]
    pub axis: Vec<f64>,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Samples at 100 Hz (1 s static start, then 3 flexion cycles).
    #[arg(long, default_value_t = 1000)]
    pub samples: usize,
    /// Joint angle range, degrees.
    #[arg(long, value_parser = parse_number, default_value = "60")]
    pub range_deg: f64,
    /// Orientation noise per axis on each sensor, degrees.
    #[arg(long, value_parser = parse_number, default_value = "1")]
    pub noise_deg: f64,
    /// Samples per chunk message.
    #[arg(long, default_value_t = 250)]
    pub chunk: usize,
}

// The messages in proto3 JSON (lowerCamelCase names, enums by name). Fields are declared in
// alphabetical order, the order this command has always printed them in.

#[derive(Serialize)]
struct HeaderMessage<'a> {
    header: Header<'a>,
}

#[derive(Serialize)]
struct Header<'a> {
    joint: String,
    parent: &'a str,
    side: String,
}

#[derive(Serialize)]
struct ChunkMessage<'a> {
    chunk: Chunk<'a>,
}

#[derive(Serialize)]
struct Chunk<'a> {
    orientations: &'a [Sample],
    sequence: usize,
}

#[derive(Serialize)]
struct Sample {
    distal: Quaternion,
    proximal: Quaternion,
    #[serde(rename = "tS")]
    t_s: f64,
}

#[derive(Serialize)]
struct Quaternion {
    w: f64,
    x: f64,
    y: f64,
    z: f64,
}

impl Quaternion {
    fn new(q: &UnitQuaternion<f64>) -> Quaternion {
        Quaternion {
            w: q.w,
            x: q.i,
            y: q.j,
            z: q.k,
        }
    }
}

fn line(out: &mut String, message: &impl Serialize) -> Result<(), CliError> {
    let json = serde_json::to_string(message).map_err(|e| CliError::Failure(format!("cannot write the JSON: {e}")))?;
    let _ = writeln!(out, "{json}");
    Ok(())
}

pub fn run(a: &SynthRecordingArgs) -> Result<String, CliError> {
    let [x, y, z] = a.axis[..] else {
        // clap takes exactly three values.
        return Err(CliError::input("--axis: three numbers"));
    };
    let axis = Vector3::new(x, y, z);
    if axis.norm() <= 1e-6 || !axis.norm().is_finite() {
        return Err(CliError::input("--axis: a zero axis"));
    }
    if a.samples < 200 || a.samples > 200_000 || a.chunk == 0 || a.chunk > 10_000 {
        return Err(CliError::input("--samples must be 200-200,000 and --chunk 1-10,000"));
    }
    let mut options = SynthOptions::new(a.seed, Unit::new_normalize(axis));
    options.samples = a.samples;
    options.range_rad = a.range_deg.to_radians();
    options.orientation_noise_rad = a.noise_deg.to_radians();
    let recording = orientation_recording(&options);
    let mut out = String::new();
    if let Some(parent) = &a.parent {
        let header = Header {
            joint: format!("JOINT_ID_{}", to_screaming_snake(a.joint.name())),
            parent,
            side: format!("SIDE_{}", a.side.as_str().to_ascii_uppercase()),
        };
        line(&mut out, &HeaderMessage { header })?;
    }
    let samples: Vec<Sample> = recording
        .timestamps_s
        .iter()
        .zip(recording.proximal.iter().zip(&recording.distal))
        .map(|(t_s, (proximal, distal))| Sample {
            distal: Quaternion::new(distal),
            proximal: Quaternion::new(proximal),
            t_s: *t_s,
        })
        .collect();
    for (sequence, orientations) in samples.chunks(a.chunk).enumerate() {
        line(
            &mut out,
            &ChunkMessage {
                chunk: Chunk { orientations, sequence },
            },
        )?;
    }
    Ok(out)
}

/// `IndexMCP_FE` -> `INDEX_MCP_FE` (the proto enum's spelling).
fn to_screaming_snake(name: &str) -> String {
    let mut out = String::new();
    let mut previous_lower = false;
    for c in name.chars() {
        if c.is_ascii_uppercase() && previous_lower {
            out.push('_');
        }
        previous_lower = c.is_ascii_lowercase();
        out.push(c.to_ascii_uppercase());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The header names the joint and the side as the proto enums spell them.
    #[test]
    fn header_enums_use_the_proto_names() {
        for j in JointId::ALL {
            let number = crate::api::convert::joint_to_proto(j);
            let proto = crate::proto::JointId::try_from(number).map(|p| p.as_str_name());
            assert_eq!(proto, Ok(format!("JOINT_ID_{}", to_screaming_snake(j.name())).as_str()));
        }
        for side in [Side::Left, Side::Right] {
            let number = crate::api::convert::side_to_proto(Some(side));
            let proto = crate::proto::Side::try_from(number).map(|p| p.as_str_name());
            assert_eq!(
                proto,
                Ok(format!("SIDE_{}", side.as_str().to_ascii_uppercase()).as_str())
            );
        }
    }
}

//! The errors of a session's layout and samples, named by the field of the request at fault
//! (the same fields and codes the RPCs have always answered).

use crate::service::ServiceError;
use crate::sessions::samples::{LayoutError, SampleError, SampleLayout};

/// A layout the model cannot take (StartSession's fields), or a stored one that no longer builds.
pub fn layout_error(e: LayoutError) -> ServiceError {
    match &e {
        LayoutError::NoFingertips => ServiceError::field("fingertips", "FIELD_REQUIRED", e.to_string()),
        LayoutError::DuplicateFingertip(i, _) => {
            ServiceError::field(format!("fingertips[{i}]"), "FINGER_REPEATED", e.to_string())
        }
        LayoutError::UnexpectedFingertips => ServiceError::field("fingertips", "FIELD_UNEXPECTED", e.to_string()),
        LayoutError::UnexpectedSensors => ServiceError::field("imu_sensors", "FIELD_UNEXPECTED", e.to_string()),
        LayoutError::Imu(_) => ServiceError::field("imu_sensors", "IMU_LAYOUT_INVALID", e.to_string()),
        LayoutError::Model(_) => ServiceError::CorruptModel(e.to_string()),
    }
}

/// The field of a refused sample: the value at fault (a far fingertip: its x, in the order of the
/// session's `fingertips`).
pub fn sample_error(e: SampleError, layout: &SampleLayout, width: usize) -> ServiceError {
    let (field, code) = match &e {
        SampleError::NotFinite { sample, column, .. } => {
            (format!("values[{}]", sample * width + column), "VALUE_NOT_FINITE")
        }
        SampleError::AngleOutOfDomain { sample, column, .. }
        | SampleError::DerivedAngleOutOfDomain { sample, column, .. } => {
            (format!("values[{}]", sample * width + column), "ANGLE_OUT_OF_DOMAIN")
        }
        SampleError::TargetTooFar { sample, finger, .. } => {
            let k = layout.fingertips.iter().position(|f| f == finger).unwrap_or(0);
            (format!("values[{}]", sample * width + 3 * k), "TARGET_TOO_FAR")
        }
        SampleError::NotUnit { sample, sensor, .. } => (
            format!("values[{}]", sample * width + 4 * sensor),
            "QUATERNION_NOT_UNIT",
        ),
        SampleError::Ik { sample, .. } => (format!("values[{}]", sample * width), "IK_FAILED"),
        SampleError::Imu { sample, .. } => (format!("values[{}]", sample * width), "IMU_SAMPLE_INVALID"),
    };
    ServiceError::field(field, code, e.to_string())
}

/// A resent chunk whose samples differ from the stored ones.
pub fn chunk_conflict(seq: u64) -> ServiceError {
    ServiceError::Conflict {
        field: "seq".to_owned(),
        code: "CHUNK_CONFLICT",
        reason: format!("chunk {seq} was stored before with different samples"),
    }
}

//! What a use case can answer instead of its result. Transport-free: the api layer maps each
//! variant to a gRPC status in its one table (`api::error`), the CLI prints it.

use crate::calibration::identify::CalibrationError;
use crate::domain::FieldError;
use crate::kinematics::{Modality, RomViolation};
use crate::store::StoreError;

/// Errors of the service layer.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A malformed field.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// A joint value outside the range of motion.
    #[error("{field}: {violation}")]
    OutOfRom { field: String, violation: RomViolation },
    /// The modality holds a joint frozen outside the patient's safe limits (DESIGN.md section 3).
    #[error(
        "modality: {modality} holds {} frozen outside the patient's safe range, so no pose of it is inside the effective range of motion: {violation}",
        violation.joint
    )]
    FrozenOutsideSafe {
        modality: Modality,
        violation: RomViolation,
    },
    /// A limit of the server (batch size, sample count, ...).
    #[error("{field}: {reason}")]
    Limit { field: String, reason: String },
    /// The store refused or failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A stored recording that cannot give an axis.
    #[error("recording unfit for calibration: {0}")]
    RecordingUnfit(CalibrationError),
    /// Well-formed, but it does not fit the stored data (e.g. a model of the other hand).
    #[error("{field}: {reason}")]
    Precondition {
        field: String,
        code: &'static str,
        reason: String,
    },
    /// It contradicts what was stored before (e.g. a resent chunk with other samples).
    #[error("{field}: {reason}")]
    Conflict {
        field: String,
        code: &'static str,
        reason: String,
    },
    /// A stored model that no longer builds (a bug or corruption, never the caller's fault).
    #[error("stored model cannot be built: {0}")]
    CorruptModel(String),
    /// A failure of the service itself, neither the caller's nor the store's: a worker task that
    /// panicked, a value that does not encode, a computation or render that failed.
    #[error("internal error: {what}: {source}")]
    Internal {
        what: &'static str,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

impl ServiceError {
    pub fn field(field: impl Into<String>, code: &'static str, reason: impl Into<String>) -> ServiceError {
        ServiceError::Field(FieldError::new(field, code, reason))
    }

    pub fn internal(what: &'static str, source: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> ServiceError {
        ServiceError::Internal {
            what,
            source: source.into(),
        }
    }
}

pub type ServiceResult<T> = Result<T, ServiceError>;

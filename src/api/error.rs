//! The one place where domain, core and store errors become gRPC statuses. Every status
//! carries a `google.rpc.ErrorInfo` with a machine-readable reason (DESIGN.md section 7), and
//! field errors a `BadRequest` violation naming the field.

use std::collections::HashMap;

use tonic::{Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

use crate::calibration::identify::CalibrationError;
use crate::domain::FieldError;
use crate::kinematics::{BoundSide, Modality, RomViolation};
use crate::service::ServiceError;
use crate::store::StoreError;

/// `ErrorInfo.domain` of every error this service produces.
pub const ERROR_DOMAIN: &str = "handmodel.v1";

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// A malformed field.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// A joint value outside the range of motion.
    #[error("{field}: {violation}")]
    OutOfRom { field: String, violation: RomViolation },
    /// The modality holds a joint frozen outside the patient's safe limits (DESIGN.md section 3):
    /// no pose of it is inside the effective ROM, so nothing is computed in it.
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
    #[error("page_token: not a token this server issued for this list")]
    BadPageToken,
    #[error(transparent)]
    Store(#[from] StoreError),
    /// No, unknown, revoked or malformed credentials.
    #[error("unauthenticated: {0}")]
    Unauthenticated(&'static str),
    /// The key may not call this method (a read-only key and a write).
    #[error("permission denied: {method} needs a read-write API key")]
    PermissionDenied { method: &'static str },
    /// The key's request rate is over its limit.
    #[error("rate limit of this API key exceeded; retry in {} ms", retry_after.as_millis().max(1))]
    RateLimited { retry_after: std::time::Duration },
    /// The clinic has the most streaming calls open already.
    #[error("the clinic has {max} streaming calls open, the most allowed; retry when one ends")]
    TooManyStreams { max: usize },
    /// The request's deadline passed before its answer was complete.
    #[error("deadline exceeded before the answer was complete")]
    DeadlineExceeded,
    /// A stored recording that cannot give an axis (too little motion, no static start, no
    /// hinge, or too few usable samples).
    #[error("recording unfit for calibration: {0}")]
    RecordingUnfit(CalibrationError),
    /// The request is well-formed but does not fit the stored data (e.g. a model of the other
    /// hand).
    #[error("{field}: {reason}")]
    Precondition {
        field: String,
        code: &'static str,
        reason: String,
    },
    /// The request contradicts what was stored before (e.g. a resent chunk with other samples).
    #[error("{field}: {reason}")]
    Conflict {
        field: String,
        code: &'static str,
        reason: String,
    },
    /// A stream's client was idle for the server's idle limit: it sent nothing on its request
    /// stream, or read nothing of the streamed answer (a client that vanished without closing its
    /// connection, such as a glove whose Wi-Fi died).
    #[error(
        "{} for {} s; the call is closed (what was acknowledged is kept)",
        match side {
            IdleSide::Request => "the client's request stream sent no message",
            IdleSide::Answer => "the client read none of the streamed answer",
        },
        idle_timeout.as_secs_f64()
    )]
    StreamIdle {
        idle_timeout: std::time::Duration,
        side: IdleSide,
    },
    /// A client stream failed to deliver a message (transport error, oversized message).
    #[error("request stream: {}", .0.message())]
    Stream(Status),
    /// A stored model that no longer builds (a bug or corruption, never the caller's fault).
    #[error("stored model cannot be built: {0}")]
    CorruptModel(String),
    /// A failure of the service itself, neither the caller's nor the store's.
    #[error("internal error: {what}: {detail}")]
    Internal { what: &'static str, detail: String },
}

/// Every use-case error by its own variant, so the status table below stays the one table.
impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> ApiError {
        match e {
            ServiceError::Field(f) => ApiError::Field(f),
            ServiceError::OutOfRom { field, violation } => ApiError::OutOfRom { field, violation },
            ServiceError::FrozenOutsideSafe { modality, violation } => {
                ApiError::FrozenOutsideSafe { modality, violation }
            }
            ServiceError::Limit { field, reason } => ApiError::Limit { field, reason },
            ServiceError::Store(s) => ApiError::Store(s),
            ServiceError::RecordingUnfit(c) => ApiError::RecordingUnfit(c),
            ServiceError::Precondition { field, code, reason } => ApiError::Precondition { field, code, reason },
            ServiceError::Conflict { field, code, reason } => ApiError::Conflict { field, code, reason },
            ServiceError::CorruptModel(m) => ApiError::CorruptModel(m),
            ServiceError::Internal { what, source } => ApiError::Internal {
                what,
                detail: source.to_string(),
            },
        }
    }
}

/// Which side of a stream was idle when the idle limit ended it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IdleSide {
    /// The client sent no message on its request stream.
    Request,
    /// The client read nothing of the streamed answer.
    Answer,
}

/// tonic's answer to a request over the message-size limit (OUT_OF_RANGE, which the oversize
/// layer and this table turn into RESOURCE_EXHAUSTED).
pub fn is_oversize(s: &Status) -> bool {
    s.code() == Code::OutOfRange && s.message().contains("message length too large")
}

impl ApiError {
    /// A failure of the service itself (a worker task, a computation), never the store's.
    pub fn internal(what: &'static str, source: impl std::fmt::Display) -> ApiError {
        ApiError::Internal {
            what,
            detail: source.to_string(),
        }
    }

    pub fn field(field: impl Into<String>, code: &'static str, reason: impl Into<String>) -> ApiError {
        ApiError::Field(FieldError::new(field, code, reason))
    }
}

fn status(code: Code, reason: &str, message: String, metadata: HashMap<String, String>, field: Option<&str>) -> Status {
    let mut details = ErrorDetails::with_error_info(reason, ERROR_DOMAIN, metadata);
    if let Some(f) = field {
        details.add_bad_request_violation(f, message.clone());
    }
    Status::with_error_details(code, message, details)
}

/// ErrorInfo metadata of a value outside the range of motion: the joint, its value and the
/// binding limit (value, layer and the joint it belongs to).
fn rom_metadata(field: &str, violation: &RomViolation) -> HashMap<String, String> {
    HashMap::from([
        ("field".to_owned(), field.to_owned()),
        ("joint".to_owned(), violation.joint.name().to_owned()),
        ("value_rad".to_owned(), violation.value.to_string()),
        ("limit_rad".to_owned(), violation.limit.value.to_string()),
        ("limit_kind".to_owned(), violation.limit.source.kind.name().to_owned()),
        ("limit_joint".to_owned(), violation.limit.source.joint.name().to_owned()),
    ])
}

impl From<ApiError> for Status {
    fn from(e: ApiError) -> Status {
        let message = e.to_string();
        let none = HashMap::new;
        match e {
            ApiError::Field(f) => {
                let meta = HashMap::from([("field".to_owned(), f.field.clone())]);
                status(Code::InvalidArgument, f.code, message, meta, Some(&f.field))
            }
            ApiError::OutOfRom { field, violation } => {
                let meta = rom_metadata(&field, &violation);
                match violation.side {
                    // NaN or infinity is malformed input, not a position outside the ROM.
                    BoundSide::NotFinite => {
                        status(Code::InvalidArgument, "VALUE_NOT_FINITE", message, meta, Some(&field))
                    }
                    BoundSide::Lower | BoundSide::Upper => {
                        status(Code::OutOfRange, "JOINT_OUT_OF_ROM", message, meta, Some(&field))
                    }
                }
            }
            ApiError::FrozenOutsideSafe { violation, .. } => {
                let meta = rom_metadata("modality", &violation);
                status(
                    Code::FailedPrecondition,
                    "FROZEN_OUTSIDE_SAFE_ROM",
                    message,
                    meta,
                    Some("modality"),
                )
            }
            ApiError::Limit { field, .. } => {
                let meta = HashMap::from([("field".to_owned(), field.clone())]);
                status(Code::ResourceExhausted, "LIMIT_EXCEEDED", message, meta, Some(&field))
            }
            ApiError::Unauthenticated(_) => status(Code::Unauthenticated, "UNAUTHENTICATED", message, none(), None),
            ApiError::PermissionDenied { method } => {
                let meta = HashMap::from([("method".to_owned(), method.to_owned())]);
                status(Code::PermissionDenied, "READ_ONLY_KEY", message, meta, None)
            }
            ApiError::RateLimited { retry_after } => {
                let meta = HashMap::from([("retry_after_ms".to_owned(), retry_after.as_millis().to_string())]);
                let mut details = ErrorDetails::with_error_info("RATE_LIMITED", ERROR_DOMAIN, meta);
                details.set_retry_info(Some(retry_after));
                Status::with_error_details(Code::ResourceExhausted, message, details)
            }
            ApiError::TooManyStreams { max } => {
                let meta = HashMap::from([("max_streams".to_owned(), max.to_string())]);
                status(Code::ResourceExhausted, "TOO_MANY_STREAMS", message, meta, None)
            }
            ApiError::DeadlineExceeded => status(Code::DeadlineExceeded, "DEADLINE_EXCEEDED", message, none(), None),
            // DEADLINE_EXCEEDED rather than CANCELLED: CANCELLED tells a client that it cancelled
            // the call, which it did not; time ran out, only a different clock than the call's
            // deadline, and the reason tells the two apart. Clients retry both by resuming.
            ApiError::StreamIdle { idle_timeout, side } => {
                let side = match side {
                    IdleSide::Request => "request",
                    IdleSide::Answer => "answer",
                };
                let meta = HashMap::from([
                    ("idle_timeout_ms".to_owned(), idle_timeout.as_millis().to_string()),
                    ("idle_side".to_owned(), side.to_owned()),
                ]);
                status(Code::DeadlineExceeded, "STREAM_IDLE_TIMEOUT", message, meta, None)
            }
            ApiError::RecordingUnfit(CalibrationError::UnitsImplausible { field, .. }) => {
                let meta = HashMap::from([("field".to_owned(), field.to_owned())]);
                status(Code::InvalidArgument, "UNITS_IMPLAUSIBLE", message, meta, Some(field))
            }
            ApiError::RecordingUnfit(e) => {
                let reason = match &e {
                    CalibrationError::TooLittleMotion { .. } => "TOO_LITTLE_MOTION",
                    CalibrationError::NoStaticStart { .. } => "NO_STATIC_START",
                    CalibrationError::NotAHinge { .. } => "NOT_A_HINGE",
                    CalibrationError::HeadingUnobservable { .. } => "HEADING_UNOBSERVABLE",
                    CalibrationError::Input { .. } => "RECORDING_UNFIT",
                    CalibrationError::UnitsImplausible { .. } => "UNITS_IMPLAUSIBLE",
                };
                status(Code::FailedPrecondition, reason, message, none(), None)
            }
            ApiError::Precondition { field, code, .. } => {
                let meta = HashMap::from([("field".to_owned(), field.clone())]);
                status(Code::FailedPrecondition, code, message, meta, Some(&field))
            }
            ApiError::Conflict { field, code, .. } => {
                let meta = HashMap::from([("field".to_owned(), field.clone())]);
                status(Code::Aborted, code, message, meta, Some(&field))
            }
            ApiError::Stream(s) => {
                let (code, reason) = if is_oversize(&s) {
                    (Code::ResourceExhausted, "MESSAGE_TOO_LARGE")
                } else {
                    (s.code(), "STREAM_ERROR")
                };
                status(code, reason, message, none(), None)
            }
            ApiError::BadPageToken => status(
                Code::InvalidArgument,
                "PAGE_TOKEN_INVALID",
                message,
                none(),
                Some("page_token"),
            ),
            ApiError::Store(s) => match s {
                StoreError::PatientNotFound(_) => status(Code::NotFound, "PATIENT_NOT_FOUND", message, none(), None),
                StoreError::ModelVersionNotFound { .. } => {
                    status(Code::NotFound, "MODEL_VERSION_NOT_FOUND", message, none(), None)
                }
                StoreError::NoModelForSide { .. } => status(Code::NotFound, "NO_MODEL_FOR_SIDE", message, none(), None),
                StoreError::RecordingNotFound { .. } => {
                    status(Code::NotFound, "RECORDING_NOT_FOUND", message, none(), None)
                }
                StoreError::SessionNotFound { .. } => {
                    status(Code::NotFound, "SESSION_NOT_FOUND", message, none(), None)
                }
                StoreError::SessionClosed(_) => {
                    status(Code::FailedPrecondition, "SESSION_CLOSED", message, none(), None)
                }
                StoreError::SeqGap { expected, .. } => {
                    let meta = HashMap::from([("next_seq".to_owned(), expected.to_string())]);
                    status(Code::FailedPrecondition, "SEQ_GAP", message, meta, Some("seq"))
                }
                StoreError::SampleTimeNotIncreasing { .. } => status(
                    Code::InvalidArgument,
                    "TIME_NOT_INCREASING",
                    message,
                    HashMap::from([("field".to_owned(), "t_s[0]".to_owned())]),
                    Some("t_s[0]"),
                ),
                // Chunks arrived while the metrics were computed (the API retries first).
                StoreError::SessionChanged { .. } => status(Code::Aborted, "SESSION_CHANGED", message, none(), None),
                // Not reachable through the RPCs (keys and clinics are managed by the admin CLI).
                StoreError::ClinicNotFound(_) => status(Code::NotFound, "CLINIC_NOT_FOUND", message, none(), None),
                StoreError::ApiKeyNotFound(_) => status(Code::NotFound, "API_KEY_NOT_FOUND", message, none(), None),
                StoreError::EtagMismatch { current } => {
                    let meta = HashMap::from([("current_etag".to_owned(), current)]);
                    status(Code::Aborted, "ETAG_MISMATCH", message, meta, Some("etag"))
                }
                StoreError::RequestIdReused(_) => status(
                    Code::AlreadyExists,
                    "REQUEST_ID_REUSED",
                    message,
                    none(),
                    Some("request_id"),
                ),
                // Internal failures: log the detail, tell the caller only that it failed.
                StoreError::Corrupt(_)
                | StoreError::Encode { .. }
                | StoreError::Database(_)
                | StoreError::Migration(_) => {
                    tracing::error!(error = %message, "store failure");
                    status(
                        Code::Internal,
                        "STORE_FAILURE",
                        "internal storage error".to_owned(),
                        none(),
                        None,
                    )
                }
            },
            ApiError::CorruptModel(_) => {
                tracing::error!(error = %message, "stored model does not build");
                status(
                    Code::Internal,
                    "MODEL_CORRUPT",
                    "internal error: stored model".to_owned(),
                    none(),
                    None,
                )
            }
            // The detail goes to the log; the caller learns what failed, not how.
            ApiError::Internal { what, .. } => {
                tracing::error!(error = %message, "internal failure");
                let meta = HashMap::from([("what".to_owned(), what.to_owned())]);
                status(
                    Code::Internal,
                    "INTERNAL_ERROR",
                    format!("internal error: {what}"),
                    meta,
                    None,
                )
            }
        }
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

#[cfg(test)]
mod tests {
    use super::*;

    fn reason(s: &Status) -> String {
        s.get_details_error_info().map(|i| i.reason).unwrap_or_default()
    }

    #[test]
    fn a_service_failure_is_internal_error_with_what_failed_and_no_detail() {
        let e = ServiceError::internal("session metrics task", "task 7 panicked at secret.rs:1");
        let s = Status::from(ApiError::from(e));
        assert_eq!(s.code(), Code::Internal);
        assert_eq!(reason(&s), "INTERNAL_ERROR");
        assert_eq!(s.message(), "internal error: session metrics task");
        let info = s.get_details_error_info().unwrap();
        assert_eq!(
            info.metadata.get("what").map(String::as_str),
            Some("session metrics task")
        );
    }

    #[test]
    fn a_store_failure_stays_store_failure() {
        let s = Status::from(ApiError::from(ServiceError::Store(StoreError::Corrupt(
            "sessions.metrics_json: eof".to_owned(),
        ))));
        assert_eq!((s.code(), reason(&s).as_str()), (Code::Internal, "STORE_FAILURE"));
        assert_eq!(s.message(), "internal storage error");
    }
}

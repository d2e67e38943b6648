//! The `idempotency_keys` table: what an earlier create with the same request id made.

use sqlx::Row;
use sqlx::sqlite::SqliteExecutor;
use uuid::Uuid;

use super::{parse_uuid, uuid_text, version_from_db};
use crate::domain::{ClinicId, PatientId, RecordingId, SessionId};
use crate::store::{Micros, StoreError};

pub(in crate::store) const KIND_CREATE_PATIENT: &str = "create_patient";
pub(in crate::store) const KIND_CREATE_MODEL_VERSION: &str = "create_model_version";
pub(in crate::store) const KIND_CREATE_RECORDING: &str = "create_recording";
pub(in crate::store) const KIND_START_SESSION: &str = "start_session";

/// What an `idempotency_keys` row points at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(in crate::store) enum IdempotentResult {
    Patient(PatientId),
    ModelVersion { patient: PatientId, version: u32 },
    Recording { patient: PatientId, recording: RecordingId },
    Session { patient: PatientId, session: SessionId },
}

pub(in crate::store) fn idempotent_result_from_row<R: Row>(row: &R) -> Result<IdempotentResult, StoreError>
where
    for<'c> &'c str: sqlx::ColumnIndex<R>,
    for<'r> String: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    for<'r> Option<String>: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
    for<'r> Option<i64>: sqlx::Decode<'r, R::Database> + sqlx::Type<R::Database>,
{
    let kind: String = row.try_get("kind")?;
    let patient_id: String = row.try_get("patient_id")?;
    let patient = PatientId::from_uuid(parse_uuid(&patient_id, "idempotency_keys.patient_id")?);
    let version: Option<i64> = row.try_get("version")?;
    let recording: Option<String> = row.try_get("recording_id")?;
    let session: Option<String> = row.try_get("session_id")?;
    match (kind.as_str(), version, recording, session) {
        (KIND_CREATE_PATIENT, None, None, None) => Ok(IdempotentResult::Patient(patient)),
        (KIND_CREATE_MODEL_VERSION, Some(version), None, None) => Ok(IdempotentResult::ModelVersion {
            patient,
            version: version_from_db(version, "idempotency_keys.version")?,
        }),
        (KIND_CREATE_RECORDING, None, Some(recording), None) => Ok(IdempotentResult::Recording {
            patient,
            recording: RecordingId::from_uuid(parse_uuid(&recording, "idempotency_keys.recording_id")?),
        }),
        (KIND_START_SESSION, None, None, Some(session)) => Ok(IdempotentResult::Session {
            patient,
            session: SessionId::from_uuid(parse_uuid(&session, "idempotency_keys.session_id")?),
        }),
        (kind, version, recording, session) => Err(StoreError::Corrupt(format!(
            "idempotency_keys: kind {kind:?} with version {version:?}, recording {recording:?}, session {session:?}"
        ))),
    }
}

/// Request ids are per clinic: another clinic's id never matches.
pub(super) async fn fetch_idempotency_key<'e>(
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    request_id: Uuid,
) -> Result<Option<IdempotentResult>, StoreError> {
    let row = sqlx::query(
        "SELECT kind, patient_id, version, recording_id, session_id FROM idempotency_keys \
         WHERE clinic_id = ? AND request_id = ?",
    )
    .bind(uuid_text(clinic))
    .bind(uuid_text(request_id))
    .fetch_optional(executor)
    .await?;
    row.as_ref().map(idempotent_result_from_row).transpose()
}

pub(super) async fn insert_idempotency_key<'e>(
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    request_id: Uuid,
    result: IdempotentResult,
    now: Micros,
) -> Result<(), StoreError> {
    let (kind, patient, version, recording, session) = match result {
        IdempotentResult::Patient(patient) => (KIND_CREATE_PATIENT, patient, None, None, None),
        IdempotentResult::ModelVersion { patient, version } => {
            (KIND_CREATE_MODEL_VERSION, patient, Some(i64::from(version)), None, None)
        }
        IdempotentResult::Recording { patient, recording } => {
            (KIND_CREATE_RECORDING, patient, None, Some(uuid_text(recording)), None)
        }
        IdempotentResult::Session { patient, session } => {
            (KIND_START_SESSION, patient, None, None, Some(uuid_text(session)))
        }
    };
    sqlx::query(
        "INSERT INTO idempotency_keys (clinic_id, request_id, kind, patient_id, version, recording_id, session_id, \
         created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(uuid_text(clinic))
    .bind(uuid_text(request_id))
    .bind(kind)
    .bind(uuid_text(patient))
    .bind(version)
    .bind(recording)
    .bind(session)
    .bind(now)
    .execute(executor)
    .await?;
    Ok(())
}

//! SQLite implementation of [`PatientRepository`].

use std::sync::atomic::Ordering;

use async_trait::async_trait;
use sqlx::sqlite::SqliteExecutor;

use super::{
    BEGIN_IMMEDIATE, IdempotentResult, SqliteStore, fetch_idempotency_key, insert_audit, insert_idempotency_key,
    now_micros, parse_side, parse_uuid, side_text, uuid_text,
};
use crate::domain::RequestId;
use crate::domain::{AffectedHands, Caller, ClinicId, PatientId};
use crate::store::{Created, NewPatient, PatientCursor, PatientPatch, PatientRecord, PatientRepository, StoreError};

pub(in crate::store) fn affected_hands_text(a: AffectedHands) -> &'static str {
    match a {
        AffectedHands::Right => "right",
        AffectedHands::Left => "left",
        AffectedHands::Both => "both",
    }
}

pub(in crate::store) fn parse_affected_hands(text: &str) -> Result<AffectedHands, StoreError> {
    match text {
        "right" => Ok(AffectedHands::Right),
        "left" => Ok(AffectedHands::Left),
        "both" => Ok(AffectedHands::Both),
        other => Err(StoreError::Corrupt(format!(
            "patients.affected_hands: {other:?} is not 'right', 'left' or 'both'"
        ))),
    }
}

pub(in crate::store) fn revision_from_db(value: i64) -> Result<u64, StoreError> {
    u64::try_from(value).map_err(|_| StoreError::Corrupt(format!("patients.revision: {value} is negative")))
}

pub(in crate::store) fn revision_to_db(revision: u64) -> Result<i64, StoreError> {
    i64::try_from(revision).map_err(|_| StoreError::Encode {
        column: "patients.revision",
        reason: format!("{revision} overflows"),
    })
}

/// The columns of `select_patients!`, as stored.
#[derive(sqlx::FromRow)]
pub(in crate::store) struct PatientRow {
    id: String,
    clinic_reference: String,
    dominant_side: Option<String>,
    affected_hands: Option<String>,
    created_at: i64,
    updated_at: i64,
    revision: i64,
}

/// A query of patients (one static string: no formatting per call).
macro_rules! select_patients {
    ($rest:literal) => {
        concat!(
            "SELECT id, clinic_reference, dominant_side, affected_hands, created_at, updated_at, revision FROM patients ",
            $rest
        )
    };
}

impl TryFrom<PatientRow> for PatientRecord {
    type Error = StoreError;

    fn try_from(row: PatientRow) -> Result<PatientRecord, StoreError> {
        Ok(PatientRecord {
            id: PatientId::from_uuid(parse_uuid(&row.id, "patients.id")?),
            clinic_reference: row.clinic_reference,
            dominant_side: row
                .dominant_side
                .as_deref()
                .map(|side| parse_side(side, "patients.dominant_side"))
                .transpose()?,
            affected_hands: row.affected_hands.as_deref().map(parse_affected_hands).transpose()?,
            created_at: row.created_at,
            updated_at: row.updated_at,
            revision: revision_from_db(row.revision)?,
        })
    }
}

async fn fetch_patient<'e>(
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    id: PatientId,
) -> Result<Option<PatientRecord>, StoreError> {
    let row: Option<PatientRow> = sqlx::query_as(select_patients!("WHERE id = ? AND clinic_id = ?"))
        .bind(uuid_text(id))
        .bind(uuid_text(clinic))
        .fetch_optional(executor)
        .await?;
    row.map(PatientRecord::try_from).transpose()
}

// ---------------------------------------------------------------------------------------------

#[async_trait]
impl PatientRepository for SqliteStore {
    async fn create_patient(
        &self,
        caller: &Caller,
        new: NewPatient,
        request_id: Option<RequestId>,
    ) -> Result<Created<PatientRecord>, StoreError> {
        let request_id = request_id.map(RequestId::as_uuid);
        let clinic = caller.clinic;
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        if let Some(request_id) = request_id
            && let Some(first) = fetch_idempotency_key(&mut *tx, clinic, request_id).await?
        {
            let IdempotentResult::Patient(id) = first else {
                return Err(StoreError::RequestIdReused(request_id));
            };
            let record = fetch_patient(&mut *tx, clinic, id).await?.ok_or_else(|| {
                StoreError::Corrupt(format!("idempotency key {request_id} points at missing patient {id}"))
            })?;
            tx.commit().await?;
            return Ok(Created { record, replayed: true });
        }

        let now = now_micros();
        let record = PatientRecord {
            id: PatientId::new_random(),
            clinic_reference: new.clinic_reference,
            dominant_side: new.dominant_side,
            affected_hands: new.affected_hands,
            created_at: now,
            updated_at: now,
            revision: 0,
        };
        sqlx::query(
            "INSERT INTO patients (id, clinic_id, clinic_reference, dominant_side, affected_hands, created_at, \
             updated_at, revision) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(uuid_text(record.id))
        .bind(uuid_text(clinic))
        .bind(record.clinic_reference.as_str())
        .bind(record.dominant_side.map(side_text))
        .bind(record.affected_hands.map(affected_hands_text))
        .bind(record.created_at)
        .bind(record.updated_at)
        .bind(revision_to_db(record.revision)?)
        .execute(&mut *tx)
        .await?;
        if let Some(request_id) = request_id {
            insert_idempotency_key(&mut *tx, clinic, request_id, IdempotentResult::Patient(record.id), now).await?;
        }
        insert_audit(&mut *tx, caller, &record.id.name(), request_id, now).await?;
        tx.commit().await?;
        Ok(Created {
            record,
            replayed: false,
        })
    }

    async fn get_patient(&self, clinic: ClinicId, id: PatientId) -> Result<PatientRecord, StoreError> {
        fetch_patient(&self.pool, clinic, id)
            .await?
            .ok_or(StoreError::PatientNotFound(id))
    }

    async fn list_patients(
        &self,
        clinic: ClinicId,
        after: Option<PatientCursor>,
        limit: u32,
    ) -> Result<Vec<PatientRecord>, StoreError> {
        let rows: Vec<PatientRow> = match after {
            None => {
                sqlx::query_as(select_patients!("WHERE clinic_id = ? ORDER BY created_at, id LIMIT ?"))
                    .bind(uuid_text(clinic))
                    .bind(i64::from(limit))
                    .fetch_all(&self.pool)
                    .await?
            }
            Some(cursor) => {
                // (created_at, id) > cursor. The leading `created_at >= ?` is implied by the rest;
                // it lets the planner seek in the (clinic_id, created_at, id) index instead of
                // scanning the clinic's part of it from the start.
                sqlx::query_as(select_patients!(
                    "WHERE clinic_id = ? AND created_at >= ? AND (created_at > ? OR (created_at = ? AND id > ?)) \
                     ORDER BY created_at, id LIMIT ?"
                ))
                .bind(uuid_text(clinic))
                .bind(cursor.created_at)
                .bind(cursor.created_at)
                .bind(cursor.created_at)
                .bind(uuid_text(cursor.id))
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
        };
        rows.into_iter().map(PatientRecord::try_from).collect()
    }

    async fn update_patient(
        &self,
        caller: &Caller,
        id: PatientId,
        expected_revision: u64,
        patch: PatientPatch,
    ) -> Result<PatientRecord, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let current = fetch_patient(&mut *tx, caller.clinic, id)
            .await?
            .ok_or(StoreError::PatientNotFound(id))?;
        if current.revision != expected_revision {
            return Err(StoreError::EtagMismatch {
                current: current.revision.to_string(),
            });
        }
        let revision = current
            .revision
            .checked_add(1)
            .ok_or_else(|| StoreError::Corrupt(format!("patients.revision of {id} overflows")))?;
        let reference_changed = patch
            .clinic_reference
            .as_ref()
            .is_some_and(|r| *r != current.clinic_reference);
        let updated = PatientRecord {
            clinic_reference: patch.clinic_reference.unwrap_or(current.clinic_reference),
            dominant_side: patch.dominant_side.unwrap_or(current.dominant_side),
            affected_hands: patch.affected_hands.unwrap_or(current.affected_hands),
            // Never before the previous update, even if the clock stepped back.
            updated_at: now_micros().max(current.updated_at),
            revision,
            ..current
        };
        let result = sqlx::query(
            "UPDATE patients SET clinic_reference = ?, dominant_side = ?, affected_hands = ?, updated_at = ?, \
             revision = ? WHERE id = ? AND clinic_id = ? AND revision = ?",
        )
        .bind(updated.clinic_reference.as_str())
        .bind(updated.dominant_side.map(side_text))
        .bind(updated.affected_hands.map(affected_hands_text))
        .bind(updated.updated_at)
        .bind(revision_to_db(updated.revision)?)
        .bind(uuid_text(id))
        .bind(uuid_text(caller.clinic))
        .bind(revision_to_db(expected_revision)?)
        .execute(&mut *tx)
        .await?;
        if result.rows_affected() != 1 {
            // Cannot happen while the transaction holds the write lock.
            return Err(StoreError::Corrupt(format!("patient {id} changed during its update")));
        }
        insert_audit(&mut *tx, caller, &id.name(), None, updated.updated_at).await?;
        tx.commit().await?;
        if reference_changed {
            // A corrected reference (one typed wrongly) leaves no older copy in the WAL either;
            // within a tick or two rather than at once, so that frequent updates share one purge.
            self.purge_wanted.store(true, Ordering::Release);
        }
        Ok(updated)
    }

    async fn delete_patient(
        &self,
        caller: &Caller,
        id: PatientId,
        expected_revision: Option<u64>,
    ) -> Result<(), StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let revision: Option<i64> = sqlx::query_scalar("SELECT revision FROM patients WHERE id = ? AND clinic_id = ?")
            .bind(uuid_text(id))
            .bind(uuid_text(caller.clinic))
            .fetch_optional(&mut *tx)
            .await?;
        let current = revision_from_db(revision.ok_or(StoreError::PatientNotFound(id))?)?;
        if let Some(expected) = expected_revision
            && expected != current
        {
            return Err(StoreError::EtagMismatch {
                current: current.to_string(),
            });
        }
        // The foreign keys cascade too; the explicit deletes keep this correct on a connection
        // that has foreign keys off (an admin tool, another database engine's defaults).
        let id_text = uuid_text(id);
        sqlx::query("DELETE FROM idempotency_keys WHERE patient_id = ?")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM session_chunks WHERE session_id IN (SELECT id FROM sessions WHERE patient_id = ?)")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM sessions WHERE patient_id = ?")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM recordings WHERE patient_id = ?")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM model_versions WHERE patient_id = ?")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM patients WHERE id = ?")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        insert_audit(&mut *tx, caller, &id.name(), None, now_micros()).await?;
        tx.commit().await?;
        self.purge_wal().await;
        Ok(())
    }
}

//! PostgreSQL implementation of [`PatientRepository`].

use async_trait::async_trait;
use sqlx::postgres::PgExecutor;

use super::{
    Deletion, IdempotentResult, Lock, PgStore, deletions, fetch_idempotency_key, insert_audit, insert_idempotency_key,
    lock_request_id,
};
use crate::domain::RequestId;
use crate::domain::{Caller, ClinicId, PatientId};
use crate::store::sqlite::patients::{PatientRow, affected_hands_text, revision_from_db, revision_to_db};
use crate::store::sqlite::{now_micros, side_text, uuid_text};
use crate::store::{Created, NewPatient, PatientCursor, PatientPatch, PatientRecord, PatientRepository, StoreError};

/// A query of patients (one static string: no formatting per call).
macro_rules! select_patients {
    ($rest:literal) => {
        concat!(
            "SELECT id, clinic_reference, dominant_side, affected_hands, created_at, updated_at, revision FROM patients ",
            $rest
        )
    };
}

async fn fetch_patient<'e>(
    executor: impl PgExecutor<'e>,
    clinic: ClinicId,
    id: PatientId,
    lock: Lock,
) -> Result<Option<PatientRecord>, StoreError> {
    let sql = match lock {
        Lock::None => select_patients!("WHERE id = $1 AND clinic_id = $2"),
        Lock::NoKeyUpdate => select_patients!("WHERE id = $1 AND clinic_id = $2 FOR NO KEY UPDATE"),
        Lock::Update => select_patients!("WHERE id = $1 AND clinic_id = $2 FOR UPDATE"),
    };
    let row: Option<PatientRow> = sqlx::query_as(sql)
        .bind(uuid_text(id))
        .bind(uuid_text(clinic))
        .fetch_optional(executor)
        .await?;
    row.map(PatientRecord::try_from).transpose()
}

// ---------------------------------------------------------------------------------------------

#[async_trait]
impl PatientRepository for PgStore {
    async fn create_patient(
        &self,
        caller: &Caller,
        new: NewPatient,
        request_id: Option<RequestId>,
    ) -> Result<Created<PatientRecord>, StoreError> {
        let request_id = request_id.map(RequestId::as_uuid);
        let clinic = caller.clinic;
        let mut tx = self.begin_clinic(clinic).await?;
        if let Some(request_id) = request_id {
            lock_request_id(&mut tx, clinic, request_id).await?;
        }
        if let Some(request_id) = request_id
            && let Some(first) = fetch_idempotency_key(&mut *tx, clinic, request_id).await?
        {
            let IdempotentResult::Patient(id) = first else {
                return Err(StoreError::RequestIdReused(request_id));
            };
            let record = fetch_patient(&mut *tx, clinic, id, Lock::None).await?.ok_or_else(|| {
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
             updated_at, revision) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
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
        let mut tx = self.begin_clinic(clinic).await?;
        let found = fetch_patient(&mut *tx, clinic, id, Lock::None).await?;
        tx.commit().await?;
        found.ok_or(StoreError::PatientNotFound(id))
    }

    async fn list_patients(
        &self,
        clinic: ClinicId,
        after: Option<PatientCursor>,
        limit: u32,
    ) -> Result<Vec<PatientRecord>, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        let rows: Vec<PatientRow> = match after {
            None => {
                sqlx::query_as(select_patients!(
                    "WHERE clinic_id = $1 ORDER BY created_at, id LIMIT $2"
                ))
                .bind(uuid_text(clinic))
                .bind(i64::from(limit))
                .fetch_all(&mut *tx)
                .await?
            }
            Some(cursor) => {
                // (created_at, id) > cursor. The leading `created_at >= ?` is implied by the rest;
                // it lets the planner seek in the (clinic_id, created_at, id) index instead of
                // scanning the clinic's part of it from the start.
                sqlx::query_as(select_patients!(
                    "WHERE clinic_id = $1 AND created_at >= $2 AND (created_at > $3 OR (created_at = $4 AND id > $5)) \
                     ORDER BY created_at, id LIMIT $6"
                ))
                .bind(uuid_text(clinic))
                .bind(cursor.created_at)
                .bind(cursor.created_at)
                .bind(cursor.created_at)
                .bind(uuid_text(cursor.id))
                .bind(i64::from(limit))
                .fetch_all(&mut *tx)
                .await?
            }
        };
        tx.commit().await?;
        rows.into_iter().map(PatientRecord::try_from).collect()
    }

    async fn update_patient(
        &self,
        caller: &Caller,
        id: PatientId,
        expected_revision: u64,
        patch: PatientPatch,
    ) -> Result<PatientRecord, StoreError> {
        let mut tx = self.begin_clinic(caller.clinic).await?;
        let current = fetch_patient(&mut *tx, caller.clinic, id, Lock::NoKeyUpdate)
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
            "UPDATE patients SET clinic_reference = $1, dominant_side = $2, affected_hands = $3, updated_at = $4, \
             revision = $5 WHERE id = $6 AND clinic_id = $7 AND revision = $8",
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
            // Cannot happen while the transaction holds the row lock.
            return Err(StoreError::Corrupt(format!("patient {id} changed during its update")));
        }
        insert_audit(&mut *tx, caller, &id.name(), None, updated.updated_at).await?;
        tx.commit().await?;
        // The replaced reference stays in the dead row version until VACUUM reclaims it
        // (docs/postgres.md, deletion).
        let _ = reference_changed;
        Ok(updated)
    }

    async fn delete_patient(
        &self,
        caller: &Caller,
        id: PatientId,
        expected_revision: Option<u64>,
    ) -> Result<(), StoreError> {
        let mut tx = self.begin_clinic(caller.clinic).await?;
        let revision: Option<i64> =
            sqlx::query_scalar("SELECT revision FROM patients WHERE id = $1 AND clinic_id = $2 FOR UPDATE")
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
        sqlx::query("DELETE FROM idempotency_keys WHERE patient_id = $1")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM session_chunks WHERE session_id IN (SELECT id FROM sessions WHERE patient_id = $1)")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM sessions WHERE patient_id = $1")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM recordings WHERE patient_id = $1")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM model_versions WHERE patient_id = $1")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM patients WHERE id = $1")
            .bind(id_text.as_str())
            .execute(&mut *tx)
            .await?;
        insert_audit(&mut *tx, caller, &id.name(), None, now_micros()).await?;
        deletions::notify(&mut *tx, Deletion::Patient(id)).await?;
        tx.commit().await?;
        Ok(())
    }
}

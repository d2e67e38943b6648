//! SQLite implementation of [`RecordingRepository`].

use async_trait::async_trait;
use sqlx::Row;
use sqlx::sqlite::SqliteRow;
use uuid::Uuid;

use super::{
    BEGIN_IMMEDIATE, IdempotentResult, SqliteStore, begin_create_under_patient, insert_audit, insert_idempotency_key,
    now_micros, parse_side, parse_uuid, patient_exists, side_text, uuid_text,
};
use crate::domain::{Caller, ClinicId, PatientId};
use crate::store::{Created, NewRecording, RecordingCursor, RecordingRecord, RecordingRepository, StoreError};

/// Recordings read through their patient (`p`), so that the clinic filter applies. A macro so
/// the text stays one static string.
macro_rules! select_recordings {
    ($columns:literal, $rest:literal) => {
        concat!(
            "SELECT r.id AS id, r.patient_id AS patient_id, r.joint AS joint, r.side AS side, r.kind AS kind, \
             r.sample_count AS sample_count, r.duration_s AS duration_s, r.header_json AS header_json, \
             r.created_at AS created_at",
            $columns,
            " FROM recordings r JOIN patients p ON p.id = r.patient_id ",
            $rest
        )
    };
}

fn recording_from_row(row: &SqliteRow) -> Result<RecordingRecord, StoreError> {
    let id: String = row.try_get("id")?;
    let patient: String = row.try_get("patient_id")?;
    let side: String = row.try_get("side")?;
    let count: i64 = row.try_get("sample_count")?;
    Ok(RecordingRecord {
        id: parse_uuid(&id, "recordings.id")?,
        patient_id: parse_uuid(&patient, "recordings.patient_id")?,
        joint: row.try_get("joint")?,
        side: parse_side(&side, "recordings.side")?,
        kind: row.try_get("kind")?,
        sample_count: u32::try_from(count)
            .map_err(|_| StoreError::Corrupt(format!("recordings.sample_count: {count}")))?,
        duration_s: row.try_get("duration_s")?,
        header_json: row.try_get("header_json")?,
        created_at: row.try_get("created_at")?,
    })
}

async fn fetch_recording<'e>(
    executor: impl sqlx::SqliteExecutor<'e>,
    clinic: ClinicId,
    patient: Uuid,
    id: Uuid,
) -> Result<Option<(RecordingRecord, Vec<u8>)>, StoreError> {
    let row = sqlx::query(select_recordings!(
        ", r.samples AS samples",
        "WHERE r.id = ? AND r.patient_id = ? AND p.clinic_id = ?"
    ))
    .bind(uuid_text(id))
    .bind(uuid_text(patient))
    .bind(uuid_text(clinic.0))
    .fetch_optional(executor)
    .await?;
    match row {
        None => Ok(None),
        Some(row) => {
            let samples: Vec<u8> = row.try_get("samples")?;
            Ok(Some((recording_from_row(&row)?, samples)))
        }
    }
}

/// `patients/{p}/recordings/{r}` (the audit trail's resource name).
pub fn recording_resource(patient: Uuid, id: Uuid) -> String {
    format!("{}/recordings/{id}", PatientId(patient).name())
}

#[async_trait]
impl RecordingRepository for SqliteStore {
    async fn create_recording(
        &self,
        caller: &Caller,
        patient: Uuid,
        new: NewRecording,
        request_id: Option<Uuid>,
    ) -> Result<Created<RecordingRecord>, StoreError> {
        let clinic = caller.clinic;
        let (mut tx, replay) = begin_create_under_patient(self, clinic, patient, request_id, |first| match first {
            IdempotentResult::Recording { patient, recording } => Some((patient, recording)),
            IdempotentResult::Patient(_) | IdempotentResult::ModelVersion { .. } | IdempotentResult::Session { .. } => {
                None
            }
        })
        .await?;
        if let Some(recording) = replay {
            let (record, _) = fetch_recording(&mut *tx, clinic, patient, recording)
                .await?
                .ok_or_else(|| {
                    StoreError::Corrupt(format!("an idempotency key names missing recording {recording}"))
                })?;
            tx.commit().await?;
            return Ok(Created { record, replayed: true });
        }
        let now = now_micros();
        let record = RecordingRecord {
            id: Uuid::new_v4(),
            patient_id: patient,
            joint: new.joint,
            side: new.side,
            kind: new.kind,
            sample_count: new.sample_count,
            duration_s: new.duration_s,
            header_json: new.header_json,
            created_at: now,
        };
        sqlx::query(
            "INSERT INTO recordings (id, patient_id, joint, side, kind, sample_count, duration_s, header_json, \
             samples, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(uuid_text(record.id))
        .bind(uuid_text(patient))
        .bind(record.joint.as_str())
        .bind(side_text(record.side))
        .bind(record.kind.as_str())
        .bind(i64::from(record.sample_count))
        .bind(record.duration_s)
        .bind(record.header_json.as_str())
        .bind(new.samples.as_slice())
        .bind(now)
        .execute(&mut *tx)
        .await?;
        if let Some(request_id) = request_id {
            let result = IdempotentResult::Recording {
                patient,
                recording: record.id,
            };
            insert_idempotency_key(&mut *tx, clinic, request_id, result, now).await?;
        }
        insert_audit(
            &mut *tx,
            caller,
            &recording_resource(patient, record.id),
            request_id,
            now,
        )
        .await?;
        tx.commit().await?;
        Ok(Created {
            record,
            replayed: false,
        })
    }

    async fn get_recording(
        &self,
        clinic: ClinicId,
        patient: Uuid,
        id: Uuid,
    ) -> Result<(RecordingRecord, Vec<u8>), StoreError> {
        if let Some(found) = fetch_recording(&self.pool, clinic, patient, id).await? {
            return Ok(found);
        }
        if patient_exists(&self.pool, clinic, patient).await? {
            Err(StoreError::RecordingNotFound { patient, recording: id })
        } else {
            Err(StoreError::PatientNotFound(patient))
        }
    }

    async fn list_recordings(
        &self,
        clinic: ClinicId,
        patient: Uuid,
        before: Option<RecordingCursor>,
        limit: u32,
    ) -> Result<Vec<RecordingRecord>, StoreError> {
        let rows = match before {
            None => {
                sqlx::query(select_recordings!(
                    "",
                    "WHERE r.patient_id = ? AND p.clinic_id = ? ORDER BY r.created_at DESC, r.id DESC LIMIT ?"
                ))
                .bind(uuid_text(patient))
                .bind(uuid_text(clinic.0))
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
            Some(cursor) => {
                sqlx::query(select_recordings!(
                    "",
                    "WHERE r.patient_id = ? AND p.clinic_id = ? AND r.created_at <= ? \
                     AND (r.created_at < ? OR (r.created_at = ? AND r.id < ?)) \
                     ORDER BY r.created_at DESC, r.id DESC LIMIT ?"
                ))
                .bind(uuid_text(patient))
                .bind(uuid_text(clinic.0))
                .bind(cursor.created_at)
                .bind(cursor.created_at)
                .bind(cursor.created_at)
                .bind(uuid_text(cursor.id))
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
        };
        if rows.is_empty() && !patient_exists(&self.pool, clinic, patient).await? {
            return Err(StoreError::PatientNotFound(patient));
        }
        rows.iter().map(recording_from_row).collect()
    }

    async fn delete_recording(&self, caller: &Caller, patient: Uuid, id: Uuid) -> Result<(), StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        if !patient_exists(&mut *tx, caller.clinic, patient).await? {
            return Err(StoreError::PatientNotFound(patient));
        }
        let deleted = sqlx::query("DELETE FROM recordings WHERE id = ? AND patient_id = ?")
            .bind(uuid_text(id))
            .bind(uuid_text(patient))
            .execute(&mut *tx)
            .await?;
        if deleted.rows_affected() == 0 {
            return Err(StoreError::RecordingNotFound { patient, recording: id });
        }
        insert_audit(&mut *tx, caller, &recording_resource(patient, id), None, now_micros()).await?;
        tx.commit().await?;
        self.purge_wal().await;
        Ok(())
    }
}

//! PostgreSQL implementation of [`RecordingRepository`].

use async_trait::async_trait;

use super::{
    IdempotentResult, Lock, PgStore, begin_create_under_patient, insert_audit, insert_idempotency_key, patient_exists,
};
use crate::calibration::recording::RecordingSamples;
use crate::domain::RequestId;
use crate::domain::{Caller, ClinicId, PatientId, RecordingId};
use crate::store::codec;
use crate::store::sqlite::recordings::{RecordingRow, RecordingWithSamplesRow, recording_resource};
use crate::store::sqlite::{now_micros, side_text, uuid_text};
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

async fn fetch_recording<'e>(
    executor: impl sqlx::PgExecutor<'e>,
    clinic: ClinicId,
    patient: PatientId,
    id: RecordingId,
) -> Result<Option<RecordingRecord>, StoreError> {
    let row: Option<RecordingRow> = sqlx::query_as(select_recordings!(
        "",
        "WHERE r.id = $1 AND r.patient_id = $2 AND p.clinic_id = $3"
    ))
    .bind(uuid_text(id))
    .bind(uuid_text(patient))
    .bind(uuid_text(clinic))
    .fetch_optional(executor)
    .await?;
    row.map(RecordingRecord::try_from).transpose()
}

async fn fetch_recording_samples<'e>(
    executor: impl sqlx::PgExecutor<'e>,
    clinic: ClinicId,
    patient: PatientId,
    id: RecordingId,
) -> Result<Option<(RecordingRecord, RecordingSamples)>, StoreError> {
    let row: Option<RecordingWithSamplesRow> = sqlx::query_as(select_recordings!(
        ", r.samples AS samples",
        "WHERE r.id = $1 AND r.patient_id = $2 AND p.clinic_id = $3"
    ))
    .bind(uuid_text(id))
    .bind(uuid_text(patient))
    .bind(uuid_text(clinic))
    .fetch_optional(executor)
    .await?;
    let Some(row) = row else {
        return Ok(None);
    };
    let record = RecordingRecord::try_from(row.record)?;
    let samples = codec::decode_samples(record.kind, &record.header, &row.samples)?;
    Ok(Some((record, samples)))
}

/// `RecordingNotFound`, or `PatientNotFound` when the clinic has no such patient.
async fn missing_recording(
    tx: &mut sqlx::Transaction<'static, sqlx::Postgres>,
    clinic: ClinicId,
    patient: PatientId,
    recording: RecordingId,
) -> StoreError {
    match patient_exists(&mut **tx, clinic, patient, Lock::None).await {
        Ok(true) => StoreError::RecordingNotFound { patient, recording },
        Ok(false) => StoreError::PatientNotFound(patient),
        Err(e) => e,
    }
}

#[async_trait]
impl RecordingRepository for PgStore {
    async fn create_recording(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewRecording,
        request_id: Option<RequestId>,
    ) -> Result<Created<RecordingRecord>, StoreError> {
        let request_id = request_id.map(RequestId::as_uuid);
        let clinic = caller.clinic;
        let (mut tx, replay) = begin_create_under_patient(self, clinic, patient, request_id, |first| match first {
            IdempotentResult::Recording { patient, recording } => Some((patient, recording)),
            IdempotentResult::Patient(_) | IdempotentResult::ModelVersion { .. } | IdempotentResult::Session { .. } => {
                None
            }
        })
        .await?;
        if let Some(recording) = replay {
            let record = fetch_recording(&mut *tx, clinic, patient, recording)
                .await?
                .ok_or_else(|| {
                    StoreError::Corrupt(format!("an idempotency key names missing recording {recording}"))
                })?;
            tx.commit().await?;
            return Ok(Created { record, replayed: true });
        }
        let now = now_micros();
        let samples = &new.samples;
        let header = samples.header();
        let header_json = codec::encode_header(&header)?;
        let blob = codec::encode_samples(samples);
        let record = RecordingRecord {
            id: RecordingId::new_random(),
            patient_id: patient,
            joint: new.joint,
            side: new.side,
            kind: samples.kind(),
            sample_count: u32::try_from(samples.len()).map_err(|_| StoreError::Encode {
                column: "recordings.sample_count",
                reason: format!("{} samples", samples.len()),
            })?,
            duration_s: samples.duration_s(),
            header,
            created_at: now,
        };
        sqlx::query(
            "INSERT INTO recordings (id, patient_id, joint, side, kind, sample_count, duration_s, header_json, \
             samples, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)",
        )
        .bind(uuid_text(record.id))
        .bind(uuid_text(patient))
        .bind(codec::joint_text(record.joint))
        .bind(side_text(record.side))
        .bind(codec::kind_text(record.kind))
        .bind(i64::from(record.sample_count))
        .bind(record.duration_s)
        .bind(header_json.as_str())
        .bind(blob.as_slice())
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
        patient: PatientId,
        id: RecordingId,
    ) -> Result<RecordingRecord, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        match fetch_recording(&mut *tx, clinic, patient, id).await? {
            Some(found) => {
                tx.commit().await?;
                Ok(found)
            }
            None => Err(missing_recording(&mut tx, clinic, patient, id).await),
        }
    }

    async fn get_recording_samples(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        id: RecordingId,
    ) -> Result<(RecordingRecord, RecordingSamples), StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        match fetch_recording_samples(&mut *tx, clinic, patient, id).await? {
            Some(found) => {
                tx.commit().await?;
                Ok(found)
            }
            None => Err(missing_recording(&mut tx, clinic, patient, id).await),
        }
    }

    async fn list_recordings(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        before: Option<RecordingCursor>,
        limit: u32,
    ) -> Result<Vec<RecordingRecord>, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        let rows: Vec<RecordingRow> = match before {
            None => {
                sqlx::query_as(select_recordings!(
                    "",
                    "WHERE r.patient_id = $1 AND p.clinic_id = $2 ORDER BY r.created_at DESC, r.id DESC LIMIT $3"
                ))
                .bind(uuid_text(patient))
                .bind(uuid_text(clinic))
                .bind(i64::from(limit))
                .fetch_all(&mut *tx)
                .await?
            }
            Some(cursor) => {
                sqlx::query_as(select_recordings!(
                    "",
                    "WHERE r.patient_id = $1 AND p.clinic_id = $2 AND r.created_at <= $3 \
                     AND (r.created_at < $4 OR (r.created_at = $5 AND r.id < $6)) \
                     ORDER BY r.created_at DESC, r.id DESC LIMIT $7"
                ))
                .bind(uuid_text(patient))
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
        if rows.is_empty() && !patient_exists(&mut *tx, clinic, patient, Lock::None).await? {
            return Err(StoreError::PatientNotFound(patient));
        }
        tx.commit().await?;
        rows.into_iter().map(RecordingRecord::try_from).collect()
    }

    async fn delete_recording(&self, caller: &Caller, patient: PatientId, id: RecordingId) -> Result<(), StoreError> {
        let mut tx = self.begin_clinic(caller.clinic).await?;
        if !patient_exists(&mut *tx, caller.clinic, patient, Lock::NoKeyUpdate).await? {
            return Err(StoreError::PatientNotFound(patient));
        }
        let deleted = sqlx::query("DELETE FROM recordings WHERE id = $1 AND patient_id = $2")
            .bind(uuid_text(id))
            .bind(uuid_text(patient))
            .execute(&mut *tx)
            .await?;
        if deleted.rows_affected() == 0 {
            return Err(StoreError::RecordingNotFound { patient, recording: id });
        }
        insert_audit(&mut *tx, caller, &recording_resource(patient, id), None, now_micros()).await?;
        tx.commit().await?;
        Ok(())
    }
}

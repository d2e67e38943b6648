//! PostgreSQL implementation of [`ModelRepository`].

use async_trait::async_trait;
use sqlx::postgres::PgExecutor;

use super::{
    IdempotentResult, Lock, PgStore, begin_create_under_patient, fetch_idempotency_key, insert_audit,
    insert_idempotency_key, patient_exists,
};
use crate::domain::RequestId;
use crate::domain::{Caller, ClinicId, ModelVersionName, PatientId};
use crate::kinematics::Side;
use crate::store::codec;
use crate::store::sqlite::models::ModelVersionRow;
use crate::store::sqlite::{now_micros, side_text, uuid_text, version_from_db};
use crate::store::{Created, ModelRepository, ModelVersionRecord, NewModelVersion, StoreError};

/// A query of model versions, read through their patient (`p`) so that the clinic filter
/// applies. A macro so that the text stays one static string (no formatting per call).
macro_rules! select_model_versions {
    ($rest:literal) => {
        concat!(
            "SELECT m.patient_id AS patient_id, m.version AS version, m.side AS side, m.spec_json AS spec_json, \
             m.provenance_json AS provenance_json, m.created_at AS created_at \
             FROM model_versions m JOIN patients p ON p.id = m.patient_id ",
            $rest
        )
    };
}

async fn fetch_model_version<'e>(
    executor: impl PgExecutor<'e>,
    clinic: ClinicId,
    patient: PatientId,
    version: u32,
) -> Result<Option<ModelVersionRecord>, StoreError> {
    let row: Option<ModelVersionRow> = sqlx::query_as(select_model_versions!(
        "WHERE m.patient_id = $1 AND m.version = $2 AND p.clinic_id = $3"
    ))
    .bind(uuid_text(patient))
    .bind(i64::from(version))
    .bind(uuid_text(clinic))
    .fetch_optional(executor)
    .await?;
    row.map(ModelVersionRecord::try_from).transpose()
}

/// `NoModelForSide`, or `PatientNotFound` when the clinic has no such patient.
async fn no_model_for_side(
    tx: &mut sqlx::Transaction<'static, sqlx::Postgres>,
    clinic: ClinicId,
    patient: PatientId,
    side: Side,
) -> StoreError {
    match patient_exists(&mut **tx, clinic, patient, Lock::None).await {
        Ok(true) => StoreError::NoModelForSide { patient, side },
        Ok(false) => StoreError::PatientNotFound(patient),
        Err(e) => e,
    }
}

#[async_trait]
impl ModelRepository for PgStore {
    async fn create_model_version(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewModelVersion,
        request_id: Option<RequestId>,
    ) -> Result<Created<ModelVersionRecord>, StoreError> {
        let request_id = request_id.map(RequestId::as_uuid);
        let clinic = caller.clinic;
        let (mut tx, replay) = begin_create_under_patient(self, clinic, patient, request_id, |first| match first {
            IdempotentResult::ModelVersion { patient, version } => Some((patient, version)),
            IdempotentResult::Patient(_) | IdempotentResult::Recording { .. } | IdempotentResult::Session { .. } => {
                None
            }
        })
        .await?;
        if let Some(version) = replay {
            let record = fetch_model_version(&mut *tx, clinic, patient, version)
                .await?
                .ok_or_else(|| {
                    StoreError::Corrupt(format!(
                        "an idempotency key names missing model version {version} of patient {patient}"
                    ))
                })?;
            tx.commit().await?;
            return Ok(Created { record, replayed: true });
        }

        let max: Option<i64> = sqlx::query_scalar("SELECT MAX(version) FROM model_versions WHERE patient_id = $1")
            .bind(uuid_text(patient))
            .fetch_one(&mut *tx)
            .await?;
        let max = match max {
            Some(max) => version_from_db(max, "model_versions.version")?,
            None => 0,
        };
        let version = max
            .checked_add(1)
            .ok_or_else(|| StoreError::Corrupt(format!("model versions of patient {patient} overflow")))?;
        let now = now_micros();
        let (spec_json, provenance_json) = (
            codec::encode_spec(&new.spec)?,
            codec::encode_provenance(&new.provenance)?,
        );
        let record = ModelVersionRecord {
            patient_id: patient,
            version,
            side: new.spec.side,
            spec: new.spec,
            provenance: new.provenance,
            created_at: now,
        };
        sqlx::query(
            "INSERT INTO model_versions (patient_id, version, side, spec_json, provenance_json, created_at) \
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(uuid_text(patient))
        .bind(i64::from(version))
        .bind(side_text(record.side))
        .bind(spec_json.as_str())
        .bind(provenance_json.as_str())
        .bind(record.created_at)
        .execute(&mut *tx)
        .await?;
        if let Some(request_id) = request_id {
            insert_idempotency_key(
                &mut *tx,
                clinic,
                request_id,
                IdempotentResult::ModelVersion { patient, version },
                now,
            )
            .await?;
        }
        let name = ModelVersionName { patient, version };
        insert_audit(&mut *tx, caller, &name.name(), request_id, now).await?;
        tx.commit().await?;
        Ok(Created {
            record,
            replayed: false,
        })
    }

    async fn model_version_of_request(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        request_id: RequestId,
    ) -> Result<Option<ModelVersionRecord>, StoreError> {
        let request_id = request_id.as_uuid();
        let mut tx = self.begin_clinic(clinic).await?;
        let version = match fetch_idempotency_key(&mut *tx, clinic, request_id).await? {
            None => return Ok(None),
            Some(IdempotentResult::ModelVersion {
                patient: first,
                version,
            }) if first == patient => version,
            Some(_) => return Err(StoreError::RequestIdReused(request_id)),
        };
        let found = fetch_model_version(&mut *tx, clinic, patient, version).await?;
        tx.commit().await?;
        found
            .ok_or_else(|| {
                StoreError::Corrupt(format!(
                    "an idempotency key names missing model version {version} of patient {patient}"
                ))
            })
            .map(Some)
    }

    async fn get_model_version(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        version: u32,
    ) -> Result<ModelVersionRecord, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        if let Some(record) = fetch_model_version(&mut *tx, clinic, patient, version).await? {
            tx.commit().await?;
            return Ok(record);
        }
        if patient_exists(&mut *tx, clinic, patient, Lock::None).await? {
            Err(StoreError::ModelVersionNotFound { patient, version })
        } else {
            Err(StoreError::PatientNotFound(patient))
        }
    }

    /// Versions are deleted only with their patient (and a cached version was read once), so
    /// the patient's row answers: one indexed lookup instead of the version's JSON.
    async fn check_model_version(&self, clinic: ClinicId, patient: PatientId, _version: u32) -> Result<(), StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        let exists = patient_exists(&mut *tx, clinic, patient, Lock::None).await?;
        tx.commit().await?;
        if exists {
            Ok(())
        } else {
            Err(StoreError::PatientNotFound(patient))
        }
    }

    async fn latest_model_version(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        side: Side,
    ) -> Result<ModelVersionRecord, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        let row: Option<ModelVersionRow> = sqlx::query_as(select_model_versions!(
            "WHERE m.patient_id = $1 AND m.side = $2 AND p.clinic_id = $3 \
             ORDER BY m.version DESC LIMIT 1"
        ))
        .bind(uuid_text(patient))
        .bind(side_text(side))
        .bind(uuid_text(clinic))
        .fetch_optional(&mut *tx)
        .await?;
        match row {
            Some(row) => {
                tx.commit().await?;
                ModelVersionRecord::try_from(row)
            }
            None => Err(no_model_for_side(&mut tx, clinic, patient, side).await),
        }
    }

    async fn latest_model_version_number(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        side: Side,
    ) -> Result<u32, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        let version: Option<i64> = sqlx::query_scalar(
            "SELECT m.version FROM model_versions m JOIN patients p ON p.id = m.patient_id \
             WHERE m.patient_id = $1 AND m.side = $2 AND p.clinic_id = $3 ORDER BY m.version DESC LIMIT 1",
        )
        .bind(uuid_text(patient))
        .bind(side_text(side))
        .bind(uuid_text(clinic))
        .fetch_optional(&mut *tx)
        .await?;
        match version {
            Some(version) => {
                tx.commit().await?;
                version_from_db(version, "model_versions.version")
            }
            None => Err(no_model_for_side(&mut tx, clinic, patient, side).await),
        }
    }

    async fn list_model_versions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        side: Option<Side>,
        before: Option<u32>,
        limit: u32,
    ) -> Result<Vec<ModelVersionRecord>, StoreError> {
        // Versions are u32, so i64::MAX is above all of them.
        let before = before.map_or(i64::MAX, i64::from);
        let mut tx = self.begin_clinic(clinic).await?;
        let rows: Vec<ModelVersionRow> = match side {
            None => {
                sqlx::query_as(select_model_versions!(
                    "WHERE m.patient_id = $1 AND p.clinic_id = $2 AND m.version < $3 \
                     ORDER BY m.version DESC LIMIT $4"
                ))
                .bind(uuid_text(patient))
                .bind(uuid_text(clinic))
                .bind(before)
                .bind(i64::from(limit))
                .fetch_all(&mut *tx)
                .await?
            }
            Some(side) => {
                sqlx::query_as(select_model_versions!(
                    "WHERE m.patient_id = $1 AND p.clinic_id = $2 AND m.side = $3 \
                     AND m.version < $4 ORDER BY m.version DESC LIMIT $5"
                ))
                .bind(uuid_text(patient))
                .bind(uuid_text(clinic))
                .bind(side_text(side))
                .bind(before)
                .bind(i64::from(limit))
                .fetch_all(&mut *tx)
                .await?
            }
        };
        // Versions found means the patient existed when they were read; an empty page needs the
        // existence check to tell "no (more) versions" from "no such patient".
        if rows.is_empty() && !patient_exists(&mut *tx, clinic, patient, Lock::None).await? {
            return Err(StoreError::PatientNotFound(patient));
        }
        tx.commit().await?;
        rows.into_iter().map(ModelVersionRecord::try_from).collect()
    }
}

//! PostgreSQL implementation of [`TenancyRepository`]: clinics, API keys, the audit trail.

use async_trait::async_trait;
use sqlx::Row;
use sqlx::postgres::PgRow;

use super::{BOOTSTRAP_LOCK, PgStore, clinic_begin};
use crate::domain::{ApiKeyId, ClinicId, Role, SecretDigest};
use crate::store::sqlite::{now_micros, parse_uuid, uuid_text};
use crate::store::{ApiKeyRecord, AuditRecord, ClinicRecord, NewApiKey, StoreError, TenancyRepository};

const KEY_COLUMNS: &str = "SELECT id, clinic_id, digest, role, label, created_at, revoked_at FROM api_keys";

fn clinic_from_row(row: &PgRow) -> Result<ClinicRecord, StoreError> {
    let id: String = row.try_get("id")?;
    Ok(ClinicRecord {
        id: ClinicId::from_uuid(parse_uuid(&id, "clinics.id")?),
        name: row.try_get("name")?,
        created_at: row.try_get("created_at")?,
    })
}

fn key_from_row(row: &PgRow) -> Result<ApiKeyRecord, StoreError> {
    let id: String = row.try_get("id")?;
    let clinic: String = row.try_get("clinic_id")?;
    let digest: Vec<u8> = row.try_get("digest")?;
    let digest: SecretDigest = digest
        .try_into()
        .map_err(|d: Vec<u8>| StoreError::Corrupt(format!("api_keys.digest: {} bytes, not 32", d.len())))?;
    let role: String = row.try_get("role")?;
    Ok(ApiKeyRecord {
        id: ApiKeyId::from_uuid(parse_uuid(&id, "api_keys.id")?),
        clinic: ClinicId::from_uuid(parse_uuid(&clinic, "api_keys.clinic_id")?),
        digest,
        role: Role::parse(&role).ok_or_else(|| StoreError::Corrupt(format!("api_keys.role: {role:?}")))?,
        label: row.try_get("label")?,
        created_at: row.try_get("created_at")?,
        revoked_at: row.try_get("revoked_at")?,
    })
}

fn audit_from_row(row: &PgRow) -> Result<AuditRecord, StoreError> {
    let clinic: String = row.try_get("clinic_id")?;
    let key: String = row.try_get("key_id")?;
    let request_id: Option<String> = row.try_get("request_id")?;
    Ok(AuditRecord {
        seq: row.try_get("seq")?,
        at: row.try_get("at")?,
        clinic: ClinicId::from_uuid(parse_uuid(&clinic, "audit_log.clinic_id")?),
        key: ApiKeyId::from_uuid(parse_uuid(&key, "audit_log.key_id")?),
        method: row.try_get("method")?,
        resource: row.try_get("resource")?,
        request_id: request_id.map(|r| parse_uuid(&r, "audit_log.request_id")).transpose()?,
    })
}

async fn insert_key<'e>(
    executor: impl sqlx::PgExecutor<'e>,
    clinic: ClinicId,
    key: NewApiKey,
) -> Result<ApiKeyRecord, StoreError> {
    let record = ApiKeyRecord {
        id: key.id,
        clinic,
        digest: key.digest,
        role: key.role,
        label: key.label,
        created_at: now_micros(),
        revoked_at: None,
    };
    sqlx::query(
        "INSERT INTO api_keys (id, clinic_id, digest, role, label, created_at, revoked_at) \
         VALUES ($1, $2, $3, $4, $5, $6, NULL)",
    )
    .bind(uuid_text(record.id))
    .bind(uuid_text(clinic))
    .bind(record.digest.as_slice())
    .bind(record.role.name())
    .bind(record.label.as_str())
    .bind(record.created_at)
    .execute(executor)
    .await?;
    Ok(record)
}

async fn insert_clinic<'e>(executor: impl sqlx::PgExecutor<'e>, name: &str) -> Result<ClinicRecord, StoreError> {
    let record = ClinicRecord {
        id: ClinicId::new_random(),
        name: name.to_owned(),
        created_at: now_micros(),
    };
    sqlx::query("INSERT INTO clinics (id, name, created_at) VALUES ($1, $2, $3)")
        .bind(uuid_text(record.id))
        .bind(name)
        .bind(record.created_at)
        .execute(executor)
        .await?;
    Ok(record)
}

#[async_trait]
impl TenancyRepository for PgStore {
    async fn create_clinic(&self, name: &str) -> Result<ClinicRecord, StoreError> {
        insert_clinic(&self.owner, name).await
    }

    async fn list_clinics(&self) -> Result<Vec<ClinicRecord>, StoreError> {
        let rows = sqlx::query("SELECT id, name, created_at FROM clinics ORDER BY created_at, id")
            .fetch_all(&self.owner)
            .await?;
        rows.iter().map(clinic_from_row).collect()
    }

    async fn create_api_key(&self, clinic: ClinicId, key: NewApiKey) -> Result<ApiKeyRecord, StoreError> {
        let mut tx = self.owner.begin().await?;
        let exists: Option<bool> = sqlx::query_scalar("SELECT TRUE FROM clinics WHERE id = $1 FOR KEY SHARE")
            .bind(uuid_text(clinic))
            .fetch_optional(&mut *tx)
            .await?;
        if exists.is_none() {
            return Err(StoreError::ClinicNotFound(clinic));
        }
        let record = insert_key(&mut *tx, clinic, key).await?;
        tx.commit().await?;
        Ok(record)
    }

    async fn find_api_key(&self, id: ApiKeyId) -> Result<Option<ApiKeyRecord>, StoreError> {
        let row = sqlx::query(sqlx::AssertSqlSafe(format!("{KEY_COLUMNS} WHERE id = $1")))
            .bind(uuid_text(id))
            .fetch_optional(&self.owner)
            .await?;
        row.as_ref().map(key_from_row).transpose()
    }

    async fn list_api_keys(&self, clinic: Option<ClinicId>) -> Result<Vec<ApiKeyRecord>, StoreError> {
        let rows = match clinic {
            Some(clinic) => {
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{KEY_COLUMNS} WHERE clinic_id = $1 ORDER BY created_at, id"
                )))
                .bind(uuid_text(clinic))
                .fetch_all(&self.owner)
                .await?
            }
            None => {
                sqlx::query(sqlx::AssertSqlSafe(format!("{KEY_COLUMNS} ORDER BY created_at, id")))
                    .fetch_all(&self.owner)
                    .await?
            }
        };
        rows.iter().map(key_from_row).collect()
    }

    async fn revoke_api_key(&self, id: ApiKeyId) -> Result<ApiKeyRecord, StoreError> {
        let mut tx = self.owner.begin().await?;
        sqlx::query("UPDATE api_keys SET revoked_at = $1 WHERE id = $2 AND revoked_at IS NULL")
            .bind(now_micros())
            .bind(uuid_text(id))
            .execute(&mut *tx)
            .await?;
        let row = sqlx::query(sqlx::AssertSqlSafe(format!("{KEY_COLUMNS} WHERE id = $1")))
            .bind(uuid_text(id))
            .fetch_optional(&mut *tx)
            .await?;
        let record = row
            .as_ref()
            .map(key_from_row)
            .transpose()?
            .ok_or(StoreError::ApiKeyNotFound(id))?;
        tx.commit().await?;
        Ok(record)
    }

    async fn bootstrap(&self, clinic_name: &str, key: NewApiKey) -> Result<Option<ClinicRecord>, StoreError> {
        self.bootstrap_then(clinic_name, key, || Ok(())).await
    }

    async fn list_audit(
        &self,
        clinic: Option<ClinicId>,
        after_seq: i64,
        limit: u32,
    ) -> Result<Vec<AuditRecord>, StoreError> {
        const COLUMNS: &str = "SELECT seq, at, clinic_id, key_id, method, resource, request_id FROM audit_log";
        let rows = match clinic {
            Some(clinic) => {
                // With the clinic set, so that the rows show for an owner role without BYPASSRLS.
                let mut tx = self.owner.begin_with(clinic_begin(clinic)).await?;
                let rows = sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{COLUMNS} WHERE clinic_id = $1 AND seq > $2 ORDER BY seq LIMIT $3"
                )))
                .bind(uuid_text(clinic))
                .bind(after_seq)
                .bind(i64::from(limit))
                .fetch_all(&mut *tx)
                .await?;
                tx.commit().await?;
                rows
            }
            None => {
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{COLUMNS} WHERE seq > $1 ORDER BY seq LIMIT $2"
                )))
                .bind(after_seq)
                .bind(i64::from(limit))
                .fetch_all(&self.owner)
                .await?
            }
        };
        rows.iter().map(audit_from_row).collect()
    }
}

impl PgStore {
    /// [`TenancyRepository::bootstrap`] under a transaction-scoped advisory lock, so that of
    /// replicas starting at once exactly one creates the first clinic; `before_commit` runs
    /// while the lock is held and the key is not yet committed (the caller writes the key file
    /// there: an error rolls the bootstrap back, and no other replica has written a key).
    pub async fn bootstrap_then(
        &self,
        clinic_name: &str,
        key: NewApiKey,
        before_commit: impl FnOnce() -> Result<(), StoreError> + Send,
    ) -> Result<Option<ClinicRecord>, StoreError> {
        let mut tx = self.owner.begin().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(BOOTSTRAP_LOCK)
            .execute(&mut *tx)
            .await?;
        let keys: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM api_keys")
            .fetch_one(&mut *tx)
            .await?;
        if keys > 0 {
            return Ok(None);
        }
        let rows = sqlx::query("SELECT id, name, created_at FROM clinics ORDER BY created_at, id LIMIT 2")
            .fetch_all(&mut *tx)
            .await?;
        let clinic = match rows.as_slice() {
            [only] => clinic_from_row(only)?,
            _ => insert_clinic(&mut *tx, clinic_name).await?,
        };
        insert_key(&mut *tx, clinic.id, key).await?;
        before_commit()?;
        tx.commit().await?;
        Ok(Some(clinic))
    }
}

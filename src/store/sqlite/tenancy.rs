//! SQLite implementation of [`TenancyRepository`]: clinics, API keys, the audit trail.

use async_trait::async_trait;
use sqlx::Row;
use sqlx::sqlite::SqliteRow;

use super::{BEGIN_IMMEDIATE, SqliteStore, now_micros, parse_uuid, uuid_text};
use crate::domain::{ApiKeyId, ClinicId, Role, SecretDigest};
use crate::store::{ApiKeyRecord, AuditRecord, ClinicRecord, NewApiKey, StoreError, TenancyRepository};

const KEY_COLUMNS: &str = "SELECT id, clinic_id, digest, role, label, created_at, revoked_at FROM api_keys";

fn clinic_from_row(row: &SqliteRow) -> Result<ClinicRecord, StoreError> {
    let id: String = row.try_get("id")?;
    Ok(ClinicRecord {
        id: ClinicId::from_uuid(parse_uuid(&id, "clinics.id")?),
        name: row.try_get("name")?,
        created_at: row.try_get("created_at")?,
    })
}

fn key_from_row(row: &SqliteRow) -> Result<ApiKeyRecord, StoreError> {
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

fn audit_from_row(row: &SqliteRow) -> Result<AuditRecord, StoreError> {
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
    executor: impl sqlx::SqliteExecutor<'e>,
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
         VALUES (?, ?, ?, ?, ?, ?, NULL)",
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

async fn insert_clinic<'e>(executor: impl sqlx::SqliteExecutor<'e>, name: &str) -> Result<ClinicRecord, StoreError> {
    let record = ClinicRecord {
        id: ClinicId::new_random(),
        name: name.to_owned(),
        created_at: now_micros(),
    };
    sqlx::query("INSERT INTO clinics (id, name, created_at) VALUES (?, ?, ?)")
        .bind(uuid_text(record.id))
        .bind(name)
        .bind(record.created_at)
        .execute(executor)
        .await?;
    Ok(record)
}

#[async_trait]
impl TenancyRepository for SqliteStore {
    async fn create_clinic(&self, name: &str) -> Result<ClinicRecord, StoreError> {
        insert_clinic(&self.writer, name).await
    }

    async fn list_clinics(&self) -> Result<Vec<ClinicRecord>, StoreError> {
        let rows = sqlx::query("SELECT id, name, created_at FROM clinics ORDER BY created_at, id")
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(clinic_from_row).collect()
    }

    async fn create_api_key(&self, clinic: ClinicId, key: NewApiKey) -> Result<ApiKeyRecord, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let exists: Option<i64> = sqlx::query_scalar("SELECT 1 FROM clinics WHERE id = ?")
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
        let row = sqlx::query(sqlx::AssertSqlSafe(format!("{KEY_COLUMNS} WHERE id = ?")))
            .bind(uuid_text(id))
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(key_from_row).transpose()
    }

    async fn list_api_keys(&self, clinic: Option<ClinicId>) -> Result<Vec<ApiKeyRecord>, StoreError> {
        let rows = match clinic {
            Some(clinic) => {
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{KEY_COLUMNS} WHERE clinic_id = ? ORDER BY created_at, id"
                )))
                .bind(uuid_text(clinic))
                .fetch_all(&self.pool)
                .await?
            }
            None => {
                sqlx::query(sqlx::AssertSqlSafe(format!("{KEY_COLUMNS} ORDER BY created_at, id")))
                    .fetch_all(&self.pool)
                    .await?
            }
        };
        rows.iter().map(key_from_row).collect()
    }

    async fn revoke_api_key(&self, id: ApiKeyId) -> Result<ApiKeyRecord, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        sqlx::query("UPDATE api_keys SET revoked_at = ? WHERE id = ? AND revoked_at IS NULL")
            .bind(now_micros())
            .bind(uuid_text(id))
            .execute(&mut *tx)
            .await?;
        let row = sqlx::query(sqlx::AssertSqlSafe(format!("{KEY_COLUMNS} WHERE id = ?")))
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
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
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
        tx.commit().await?;
        Ok(Some(clinic))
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
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{COLUMNS} WHERE clinic_id = ? AND seq > ? ORDER BY seq LIMIT ?"
                )))
                .bind(uuid_text(clinic))
                .bind(after_seq)
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
            None => {
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "{COLUMNS} WHERE seq > ? ORDER BY seq LIMIT ?"
                )))
                .bind(after_seq)
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
        };
        rows.iter().map(audit_from_row).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::ApiKeyToken;

    async fn fresh() -> (tempfile::TempDir, SqliteStore) {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = SqliteStore::open(&dir.path().join("t.db")).await.expect("opens");
        (dir, store)
    }

    fn new_key(role: Role) -> (ApiKeyToken, NewApiKey) {
        let token = ApiKeyToken::generate();
        let key = NewApiKey {
            id: token.id,
            digest: token.digest(),
            role,
            label: "test".to_owned(),
        };
        (token, key)
    }

    #[tokio::test]
    async fn keys_are_stored_as_digests_and_revoked_once() {
        let (_dir, store) = fresh().await;
        let clinic = store.create_clinic("North").await.expect("clinic");
        let (token, key) = new_key(Role::ReadOnly);
        let created = store.create_api_key(clinic.id, key).await.expect("key");
        let found = store.find_api_key(token.id).await.expect("reads").expect("found");
        assert_eq!(found, created);
        assert!(token.matches(&found.digest));
        assert_eq!(found.role, Role::ReadOnly);
        // The secret is nowhere in the table.
        let secret = token.reveal();
        let secret = secret.rsplit_once('.').expect("parts").1;
        let dump: Vec<String> = sqlx::query_scalar("SELECT id || label || hex(digest) FROM api_keys")
            .fetch_all(store.pool())
            .await
            .expect("dump");
        assert!(dump.iter().all(|row| !row.contains(secret)));

        let revoked = store.revoke_api_key(token.id).await.expect("revokes");
        let at = revoked.revoked_at.expect("revoked");
        let again = store.revoke_api_key(token.id).await.expect("idempotent");
        assert_eq!(again.revoked_at, Some(at));
        assert!(matches!(
            store.revoke_api_key(ApiKeyId::new_random()).await,
            Err(StoreError::ApiKeyNotFound(_))
        ));
        assert!(matches!(
            store
                .create_api_key(ClinicId::new_random(), new_key(Role::ReadWrite).1)
                .await,
            Err(StoreError::ClinicNotFound(_))
        ));
        assert_eq!(store.list_api_keys(Some(clinic.id)).await.expect("list").len(), 1);
    }

    #[tokio::test]
    async fn bootstrap_happens_once() {
        let (_dir, store) = fresh().await;
        let first = store
            .bootstrap("default", new_key(Role::ReadWrite).1)
            .await
            .expect("runs");
        let clinic = first.expect("bootstrapped on an empty database");
        assert_eq!(clinic.name, "default");
        let second = store
            .bootstrap("default", new_key(Role::ReadWrite).1)
            .await
            .expect("runs");
        assert!(second.is_none());
        assert_eq!(store.list_clinics().await.expect("list").len(), 1);
        assert_eq!(store.list_api_keys(None).await.expect("list").len(), 1);
    }
}

//! SQLite implementation of [`SecretRepository`].

use async_trait::async_trait;

use super::{BEGIN_IMMEDIATE, SqliteStore};
use crate::store::{SecretRepository, StoreError};

#[async_trait]
impl SecretRepository for SqliteStore {
    async fn secret(&self, name: &str) -> Result<[u8; 32], StoreError> {
        fn from_db(name: &str, value: Vec<u8>) -> Result<[u8; 32], StoreError> {
            let length = value.len();
            <[u8; 32]>::try_from(value).map_err(|_| {
                StoreError::Corrupt(format!("server_secrets.value of {name:?} has {length} bytes, not 32"))
            })
        }
        const SELECT: &str = "SELECT value FROM server_secrets WHERE name = ?";

        // Fast path: the secret exists (every call after the first).
        let stored: Option<Vec<u8>> = sqlx::query_scalar(SELECT).bind(name).fetch_optional(&self.pool).await?;
        if let Some(value) = stored {
            return from_db(name, value);
        }
        // Insert-if-absent under the write lock, so concurrent first calls agree on one value.
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let stored: Option<Vec<u8>> = sqlx::query_scalar(SELECT).bind(name).fetch_optional(&mut *tx).await?;
        let value = match stored {
            Some(value) => from_db(name, value)?,
            None => {
                let value: [u8; 32] = rand::random();
                sqlx::query("INSERT INTO server_secrets (name, value) VALUES (?, ?)")
                    .bind(name)
                    .bind(value.as_slice())
                    .execute(&mut *tx)
                    .await?;
                value
            }
        };
        tx.commit().await?;
        Ok(value)
    }
}

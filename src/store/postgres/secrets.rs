//! PostgreSQL implementation of [`SecretRepository`].

use async_trait::async_trait;

use super::PgStore;
use crate::store::{SecretRepository, StoreError};

#[async_trait]
impl SecretRepository for PgStore {
    async fn secret(&self, name: &str) -> Result<[u8; 32], StoreError> {
        fn from_db(name: &str, value: Vec<u8>) -> Result<[u8; 32], StoreError> {
            let length = value.len();
            <[u8; 32]>::try_from(value).map_err(|_| {
                StoreError::Corrupt(format!("server_secrets.value of {name:?} has {length} bytes, not 32"))
            })
        }
        const SELECT: &str = "SELECT value FROM server_secrets WHERE name = $1";

        // Fast path: the secret exists (every call after the first).
        let stored: Option<Vec<u8>> = sqlx::query_scalar(SELECT)
            .bind(name)
            .fetch_optional(&self.owner)
            .await?;
        if let Some(value) = stored {
            return from_db(name, value);
        }
        // Insert-if-absent: of concurrent first calls (on any replica) one row wins, and every
        // caller reads that one.
        let value: [u8; 32] = rand::random();
        sqlx::query("INSERT INTO server_secrets (name, value) VALUES ($1, $2) ON CONFLICT (name) DO NOTHING")
            .bind(name)
            .bind(value.as_slice())
            .execute(&self.owner)
            .await?;
        let stored: Vec<u8> = sqlx::query_scalar(SELECT).bind(name).fetch_one(&self.owner).await?;
        from_db(name, stored)
    }
}

//! SQLite implementation of the repository traits (one database file, a pool of connections).
//!
//! Concurrency: the database runs in WAL mode, so readers never block the writer and vice versa.
//! Every read-then-write transaction (next version = MAX + 1, idempotency check then insert,
//! update/delete with a revision check, secret insert-if-absent) starts with `BEGIN IMMEDIATE`,
//! which takes the database's write lock up front. A deferred transaction would take it only at
//! its first write, and SQLite cannot wait for a lock *upgrade* (it answers SQLITE_BUSY at once
//! to avoid a deadlock); `BEGIN IMMEDIATE` instead waits in the busy handler (the busy timeout)
//! until the current writer commits. Writers are thereby serialised and every check inside the
//! transaction stays true until its commit. Pure reads run outside explicit transactions; the
//! reads that need a second query (existence of the patient when nothing was found) are ordered
//! so that every answer matches some moment of the database.
//!
//! The SQL is portable: plain SELECT/INSERT/UPDATE/DELETE with `?` parameters (`$n` for
//! PostgreSQL), `MAX` and `LIMIT`; no `ON CONFLICT`, `RETURNING`, `INSERT OR ...` or row values.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::migrate::Migrator;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteExecutor, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use uuid::Uuid;

use super::{Micros, StoreError};
use crate::domain::{ApiKeyId, Caller, ClinicId, PatientId, RecordingId, SessionId};
use crate::kinematics::Side;

pub(in crate::store) mod idempotency;
pub(in crate::store) mod models;
pub(in crate::store) mod patients;
pub(in crate::store) mod recordings;
mod secrets;
pub(in crate::store) mod sessions;
pub(in crate::store) mod tenancy;
#[cfg(test)]
mod tests;

use idempotency::{IdempotentResult, fetch_idempotency_key, insert_idempotency_key};

/// The migrations in `migrations/sqlite/`, embedded at build time (build.rs reruns when they
/// change).
static MIGRATOR: Migrator = sqlx::migrate!("./migrations/sqlite");

/// How long a connection waits for another connection's write lock before failing with
/// SQLITE_BUSY.
pub const BUSY_TIMEOUT: Duration = Duration::from_secs(5);

/// Takes the write lock at the start of the transaction (see the module documentation).
const BEGIN_IMMEDIATE: &str = "BEGIN IMMEDIATE";

/// The WAL size (pages) at which a commit on the writer checkpoints by itself. SQLite's default
/// (1000 pages, about 4 MB) made every twentieth chunk commit wait for a checkpoint of the
/// previous ones (writes and an fsync of the database file) before its ack.
const WRITER_AUTOCHECKPOINT_PAGES: u32 = 8192;

/// How often the checkpointer copies committed WAL frames into the database file.
const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(200);

/// Copies the WAL into the database file with PASSIVE checkpoints on a reader connection (they
/// never block the writer or readers, and a committed frame is durable in the WAL whether or not
/// it was copied yet), so that the writer's own checkpoints have little left to do. When a purge
/// is wanted (a replaced clinic reference), the tick runs a TRUNCATE checkpoint instead, which
/// also empties the WAL, and tries again on the next tick if it could not. Ends when the pool is
/// closed.
async fn checkpointer(pool: SqlitePool, purge_wanted: Arc<AtomicBool>) {
    let mut tick = tokio::time::interval(CHECKPOINT_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    while !pool.is_closed() {
        tick.tick().await;
        if pool.is_closed() {
            return;
        }
        if purge_wanted.swap(false, Ordering::AcqRel) {
            if !matches!(truncate_wal(&pool).await, Ok(true)) {
                purge_wanted.store(true, Ordering::Release);
            }
            continue;
        }
        if let Err(e) = sqlx::query("PRAGMA wal_checkpoint(PASSIVE)").execute(&pool).await {
            tracing::debug!(error = %e, "background WAL checkpoint failed");
        }
    }
}

/// A TRUNCATE checkpoint: the WAL copied into the file and emptied. `false` when it could not
/// finish (another checkpoint running, or readers on an older snapshot past the busy timeout).
async fn truncate_wal(pool: &SqlitePool) -> Result<bool, sqlx::Error> {
    let (busy, _, _): (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(TRUNCATE)")
        .fetch_one(pool)
        .await?;
    Ok(busy == 0)
}

/// Wait between attempts of the WAL purge after a delete (a background checkpoint takes ~ms).
const PURGE_RETRY: Duration = Duration::from_millis(20);

/// Options of [`SqliteStore::open_with`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StoreOptions {
    /// `synchronous = FULL`: an acknowledged write survives a power loss or OS crash (an fsync
    /// per commit). The default, `NORMAL`, survives a crash of the process (in WAL mode the
    /// database stays consistent either way; NORMAL may lose the last commits on power loss).
    pub synchronous_full: bool,
    /// Connections in the pool (at least 1). WAL lets them read in parallel; writes are serialised.
    pub max_connections: u32,
}

impl Default for StoreOptions {
    fn default() -> Self {
        Self {
            synchronous_full: false,
            max_connections: 8,
        }
    }
}

/// The SQLite store: a cheap-to-clone handle on two connection pools on one file.
///
/// Writes go through a pool of one connection: SQLite runs one writer at a time anyway, and
/// queueing writers in the pool (first come, first served) keeps them out of SQLite's busy
/// handler, which sleeps in growing steps and, with every connection of a shared pool waiting
/// in it, left no connection for reads (the soak test saw reads wait 16-18 ms behind writers).
/// Reads use the other pool and never wait for a writer (WAL).
#[derive(Debug, Clone)]
pub struct SqliteStore {
    pool: SqlitePool,
    writer: SqlitePool,
    /// Asks the checkpointer for a TRUNCATE checkpoint at its next tick.
    purge_wanted: Arc<AtomicBool>,
    /// Stops the checkpointer when the last handle goes.
    _checkpointer: Arc<TaskGuard>,
}

/// Aborts its task when dropped.
#[derive(Debug)]
struct TaskGuard(tokio::task::JoinHandle<()>);

impl Drop for TaskGuard {
    fn drop(&mut self) {
        self.0.abort();
    }
}

impl SqliteStore {
    /// Opens (creating it if missing) the database file at `path` with the default options
    /// (`synchronous = NORMAL`: survives a process crash; see [`StoreOptions`]) and applies the
    /// pending migrations.
    pub async fn open(path: &Path) -> Result<SqliteStore, StoreError> {
        Self::open_with(path, StoreOptions::default()).await
    }

    /// Opens (creating it if missing) the database file at `path`: WAL journal, foreign keys on,
    /// busy timeout [`BUSY_TIMEOUT`], `synchronous` per `options`, `secure_delete` on; then
    /// applies the pending migrations (already applied ones are skipped, so reopening is
    /// harmless).
    pub async fn open_with(path: &Path, options: StoreOptions) -> Result<SqliteStore, StoreError> {
        let synchronous = if options.synchronous_full {
            SqliteSynchronous::Full
        } else {
            SqliteSynchronous::Normal
        };
        let connect = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .foreign_keys(true)
            .busy_timeout(BUSY_TIMEOUT)
            .synchronous(synchronous)
            // Deleted rows are zeroed, not left in free pages: a deleted patient's health data
            // must not be recoverable from the file (costs a write of each freed page).
            .pragma("secure_delete", "ON");
        // The writer checkpoints only as a backstop (a WAL of WRITER_AUTOCHECKPOINT_PAGES); the
        // checkpointer task copies the WAL into the file off the commit path (see below).
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(
                connect
                    .clone()
                    .pragma("wal_autocheckpoint", WRITER_AUTOCHECKPOINT_PAGES.to_string()),
            )
            .await?;
        MIGRATOR.run(&writer).await?;
        let pool = SqlitePoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .connect_with(connect)
            .await?;
        let purge_wanted = Arc::new(AtomicBool::new(false));
        let checkpointer = Arc::new(TaskGuard(tokio::spawn(checkpointer(
            pool.clone(),
            purge_wanted.clone(),
        ))));
        Ok(SqliteStore {
            pool,
            writer,
            purge_wanted,
            _checkpointer: checkpointer,
        })
    }

    /// The read pool, for tests and admin tools that read tables directly.
    pub fn pool(&self) -> &SqlitePool {
        &self.pool
    }

    /// The clinic of a patient, for tools that work on the database file as its operator (e.g.
    /// `handmodel chart --database`); the API never asks this (its caller names the clinic).
    pub async fn clinic_of_patient(&self, id: PatientId) -> Result<Option<ClinicId>, StoreError> {
        let clinic: Option<String> = sqlx::query_scalar("SELECT clinic_id FROM patients WHERE id = ?")
            .bind(uuid_text(id))
            .fetch_optional(&self.pool)
            .await?;
        clinic
            .map(|c| parse_uuid(&c, "patients.clinic_id").map(ClinicId::from_uuid))
            .transpose()
    }

    /// Copies the WAL into the file and truncates it (a TRUNCATE checkpoint on the writer): with
    /// `secure_delete`, the pages a delete zeroed then replace the old ones in the file, and no
    /// older copy stays behind in the WAL. A checkpoint already running (the background one)
    /// makes it return busy at once, so it is tried a few times; readers still on an older
    /// snapshot make it give up after the busy timeout. Then the background checkpoints copy the
    /// pages later, and the WAL's old frames are overwritten as it is reused. The delete stands
    /// either way.
    async fn purge_wal(&self) {
        const ATTEMPTS: u32 = 5;
        for attempt in 1..=ATTEMPTS {
            match truncate_wal(&self.writer).await {
                Ok(true) => return,
                Ok(false) if attempt < ATTEMPTS => tokio::time::sleep(PURGE_RETRY).await,
                Ok(false) => tracing::warn!("WAL not truncated after a delete: checkpoint or readers busy"),
                Err(e) => {
                    tracing::warn!(error = %e, "WAL not truncated after a delete");
                    return;
                }
            }
        }
    }

    /// Closes both pools; the last connection to close checkpoints the WAL into the file.
    pub async fn close(&self) {
        self.pool.close().await;
        self.writer.close().await;
    }
}

// ---------------------------------------------------------------------------------------------
// Conversions between rows and records. Nothing read from the database is unwrapped: a value
// that does not parse is `StoreError::Corrupt`.

pub(in crate::store) fn now_micros() -> Micros {
    match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(since) => i64::try_from(since.as_micros()).unwrap_or(i64::MAX),
        Err(before) => i64::try_from(before.duration().as_micros()).map_or(i64::MIN, |micros| -micros),
    }
}

/// A UUID or a typed id, as the store keeps it.
pub(in crate::store) trait StoredId: Copy {
    fn uuid(self) -> Uuid;
}

impl StoredId for Uuid {
    fn uuid(self) -> Uuid {
        self
    }
}

macro_rules! stored_ids {
    ($($id:ty),*) => {
        $(impl StoredId for $id {
            fn uuid(self) -> Uuid {
                self.as_uuid()
            }
        })*
    };
}

stored_ids!(PatientId, RecordingId, SessionId, ClinicId, ApiKeyId);

/// The stored form of an id: lowercase hyphenated, so that text order is the UUID byte order.
pub(in crate::store) fn uuid_text(id: impl StoredId) -> String {
    id.uuid().hyphenated().to_string()
}

pub(in crate::store) fn parse_uuid(text: &str, column: &str) -> Result<Uuid, StoreError> {
    Uuid::parse_str(text).map_err(|error| StoreError::Corrupt(format!("{column}: {text:?} is not a UUID ({error})")))
}

pub(in crate::store) fn side_text(side: Side) -> &'static str {
    match side {
        Side::Right => "right",
        Side::Left => "left",
    }
}

pub(in crate::store) fn parse_side(text: &str, column: &str) -> Result<Side, StoreError> {
    match text {
        "right" => Ok(Side::Right),
        "left" => Ok(Side::Left),
        other => Err(StoreError::Corrupt(format!(
            "{column}: {other:?} is not a side ('right' or 'left')"
        ))),
    }
}

pub(in crate::store) fn version_from_db(value: i64, column: &str) -> Result<u32, StoreError> {
    u32::try_from(value).map_err(|_| StoreError::Corrupt(format!("{column}: {value} is not a model version")))
}

/// Whether the patient exists *and belongs to the clinic* (another clinic's patient does not
/// exist for this one).
async fn patient_exists<'e>(
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    id: PatientId,
) -> Result<bool, StoreError> {
    let found: Option<i64> = sqlx::query_scalar("SELECT 1 FROM patients WHERE id = ? AND clinic_id = ?")
        .bind(uuid_text(id))
        .bind(uuid_text(clinic))
        .fetch_optional(executor)
        .await?;
    Ok(found.is_some())
}

/// The write transaction of a create under a patient, and what an earlier create with the same
/// `request_id` made (to replay). The patient must exist for the clinic; an earlier result must
/// be of the kind `pick` reads (it gives the result's patient and id) and under the same patient,
/// or the request id is a reuse.
async fn begin_create_under_patient<T>(
    store: &SqliteStore,
    clinic: ClinicId,
    patient: PatientId,
    request_id: Option<Uuid>,
    pick: impl FnOnce(IdempotentResult) -> Option<(PatientId, T)>,
) -> Result<(sqlx::Transaction<'static, sqlx::Sqlite>, Option<T>), StoreError> {
    let mut tx = store.writer.begin_with(BEGIN_IMMEDIATE).await?;
    if !patient_exists(&mut *tx, clinic, patient).await? {
        return Err(StoreError::PatientNotFound(patient));
    }
    let Some(request_id) = request_id else {
        return Ok((tx, None));
    };
    match fetch_idempotency_key(&mut *tx, clinic, request_id).await?.map(pick) {
        None => Ok((tx, None)),
        Some(Some((first_patient, first))) if first_patient == patient => Ok((tx, Some(first))),
        Some(_) => Err(StoreError::RequestIdReused(request_id)),
    }
}

/// The audit row of a write, inside the write's own transaction (so the trail has exactly the
/// writes that committed).
async fn insert_audit<'e>(
    executor: impl SqliteExecutor<'e>,
    caller: &Caller,
    resource: &str,
    request_id: Option<Uuid>,
    now: Micros,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO audit_log (at, clinic_id, key_id, method, resource, request_id) VALUES (?, ?, ?, ?, ?, ?)",
    )
    .bind(now)
    .bind(uuid_text(caller.clinic))
    .bind(uuid_text(caller.key))
    .bind(caller.method)
    .bind(resource)
    .bind(request_id.map(uuid_text))
    .execute(executor)
    .await?;
    Ok(())
}

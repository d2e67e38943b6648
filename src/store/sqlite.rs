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

use async_trait::async_trait;
use sqlx::Row;
use sqlx::migrate::Migrator;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteExecutor, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};
use uuid::Uuid;

use super::{
    Created, Micros, ModelRepository, ModelVersionRecord, NewModelVersion, NewPatient, PatientCursor, PatientPatch,
    PatientRecord, PatientRepository, SecretRepository, StoreError,
};
use crate::domain::{AffectedHands, Caller, ClinicId, ModelVersionName, PatientId};
use crate::kinematics::Side;

mod recordings;
mod sessions;
mod tenancy;

/// The migrations in `migrations/`, embedded at build time (build.rs reruns when they change).
static MIGRATOR: Migrator = sqlx::migrate!("./migrations");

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

const KIND_CREATE_PATIENT: &str = "create_patient";
const KIND_CREATE_MODEL_VERSION: &str = "create_model_version";
const KIND_CREATE_RECORDING: &str = "create_recording";
const KIND_START_SESSION: &str = "start_session";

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
    pub async fn clinic_of_patient(&self, id: Uuid) -> Result<Option<ClinicId>, StoreError> {
        let clinic: Option<String> = sqlx::query_scalar("SELECT clinic_id FROM patients WHERE id = ?")
            .bind(uuid_text(id))
            .fetch_optional(&self.pool)
            .await?;
        clinic
            .map(|c| parse_uuid(&c, "patients.clinic_id").map(ClinicId))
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

fn now_micros() -> Micros {
    match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(since) => i64::try_from(since.as_micros()).unwrap_or(i64::MAX),
        Err(before) => i64::try_from(before.duration().as_micros()).map_or(i64::MIN, |micros| -micros),
    }
}

/// The stored form of an id: lowercase hyphenated, so that text order is the UUID byte order.
fn uuid_text(id: Uuid) -> String {
    id.hyphenated().to_string()
}

fn parse_uuid(text: &str, column: &str) -> Result<Uuid, StoreError> {
    Uuid::parse_str(text).map_err(|error| StoreError::Corrupt(format!("{column}: {text:?} is not a UUID ({error})")))
}

fn side_text(side: Side) -> &'static str {
    match side {
        Side::Right => "right",
        Side::Left => "left",
    }
}

fn parse_side(text: &str, column: &str) -> Result<Side, StoreError> {
    match text {
        "right" => Ok(Side::Right),
        "left" => Ok(Side::Left),
        other => Err(StoreError::Corrupt(format!(
            "{column}: {other:?} is not a side ('right' or 'left')"
        ))),
    }
}

fn affected_hands_text(a: AffectedHands) -> &'static str {
    match a {
        AffectedHands::Right => "right",
        AffectedHands::Left => "left",
        AffectedHands::Both => "both",
    }
}

fn parse_affected_hands(text: &str) -> Result<AffectedHands, StoreError> {
    match text {
        "right" => Ok(AffectedHands::Right),
        "left" => Ok(AffectedHands::Left),
        "both" => Ok(AffectedHands::Both),
        other => Err(StoreError::Corrupt(format!(
            "patients.affected_hands: {other:?} is not 'right', 'left' or 'both'"
        ))),
    }
}

fn version_from_db(value: i64, column: &str) -> Result<u32, StoreError> {
    u32::try_from(value).map_err(|_| StoreError::Corrupt(format!("{column}: {value} is not a model version")))
}

fn revision_from_db(value: i64) -> Result<u64, StoreError> {
    u64::try_from(value).map_err(|_| StoreError::Corrupt(format!("patients.revision: {value} is negative")))
}

fn revision_to_db(revision: u64) -> Result<i64, StoreError> {
    i64::try_from(revision).map_err(|_| StoreError::Corrupt(format!("patients.revision: {revision} overflows")))
}

fn patient_from_row(row: &SqliteRow) -> Result<PatientRecord, StoreError> {
    let id: String = row.try_get("id")?;
    let dominant_side: Option<String> = row.try_get("dominant_side")?;
    let affected_hands: Option<String> = row.try_get("affected_hands")?;
    Ok(PatientRecord {
        id: parse_uuid(&id, "patients.id")?,
        clinic_reference: row.try_get("clinic_reference")?,
        dominant_side: dominant_side
            .as_deref()
            .map(|side| parse_side(side, "patients.dominant_side"))
            .transpose()?,
        affected_hands: affected_hands.as_deref().map(parse_affected_hands).transpose()?,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
        revision: revision_from_db(row.try_get("revision")?)?,
    })
}

fn model_version_from_row(row: &SqliteRow) -> Result<ModelVersionRecord, StoreError> {
    let patient_id: String = row.try_get("patient_id")?;
    let side: String = row.try_get("side")?;
    Ok(ModelVersionRecord {
        patient_id: parse_uuid(&patient_id, "model_versions.patient_id")?,
        version: version_from_db(row.try_get("version")?, "model_versions.version")?,
        side: parse_side(&side, "model_versions.side")?,
        spec_json: row.try_get("spec_json")?,
        provenance_json: row.try_get("provenance_json")?,
        created_at: row.try_get("created_at")?,
    })
}

/// What an `idempotency_keys` row points at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum IdempotentResult {
    Patient(Uuid),
    ModelVersion { patient: Uuid, version: u32 },
    Recording { patient: Uuid, recording: Uuid },
    Session { patient: Uuid, session: Uuid },
}

fn idempotent_result_from_row(row: &SqliteRow) -> Result<IdempotentResult, StoreError> {
    let kind: String = row.try_get("kind")?;
    let patient_id: String = row.try_get("patient_id")?;
    let patient = parse_uuid(&patient_id, "idempotency_keys.patient_id")?;
    let version: Option<i64> = row.try_get("version")?;
    let recording: Option<String> = row.try_get("recording_id")?;
    let session: Option<String> = row.try_get("session_id")?;
    match (kind.as_str(), version, recording, session) {
        (KIND_CREATE_PATIENT, None, None, None) => Ok(IdempotentResult::Patient(patient)),
        (KIND_CREATE_MODEL_VERSION, Some(version), None, None) => Ok(IdempotentResult::ModelVersion {
            patient,
            version: version_from_db(version, "idempotency_keys.version")?,
        }),
        (KIND_CREATE_RECORDING, None, Some(recording), None) => Ok(IdempotentResult::Recording {
            patient,
            recording: parse_uuid(&recording, "idempotency_keys.recording_id")?,
        }),
        (KIND_START_SESSION, None, None, Some(session)) => Ok(IdempotentResult::Session {
            patient,
            session: parse_uuid(&session, "idempotency_keys.session_id")?,
        }),
        (kind, version, recording, session) => Err(StoreError::Corrupt(format!(
            "idempotency_keys: kind {kind:?} with version {version:?}, recording {recording:?}, session {session:?}"
        ))),
    }
}

// ---------------------------------------------------------------------------------------------
// Queries shared by several operations; `executor` is the pool or a transaction's connection.

async fn fetch_patient<'e>(
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    id: Uuid,
) -> Result<Option<PatientRecord>, StoreError> {
    let row = sqlx::query(
        "SELECT id, clinic_reference, dominant_side, affected_hands, created_at, updated_at, revision FROM patients \
         WHERE id = ? AND clinic_id = ?",
    )
    .bind(uuid_text(id))
    .bind(uuid_text(clinic.0))
    .fetch_optional(executor)
    .await?;
    row.as_ref().map(patient_from_row).transpose()
}

/// Whether the patient exists *and belongs to the clinic* (another clinic's patient does not
/// exist for this one).
async fn patient_exists<'e>(executor: impl SqliteExecutor<'e>, clinic: ClinicId, id: Uuid) -> Result<bool, StoreError> {
    let found: Option<i64> = sqlx::query_scalar("SELECT 1 FROM patients WHERE id = ? AND clinic_id = ?")
        .bind(uuid_text(id))
        .bind(uuid_text(clinic.0))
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
    patient: Uuid,
    request_id: Option<Uuid>,
    pick: impl FnOnce(IdempotentResult) -> Option<(Uuid, T)>,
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
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    patient: Uuid,
    version: u32,
) -> Result<Option<ModelVersionRecord>, StoreError> {
    let row = sqlx::query(select_model_versions!(
        "WHERE m.patient_id = ? AND m.version = ? AND p.clinic_id = ?"
    ))
    .bind(uuid_text(patient))
    .bind(i64::from(version))
    .bind(uuid_text(clinic.0))
    .fetch_optional(executor)
    .await?;
    row.as_ref().map(model_version_from_row).transpose()
}

/// Request ids are per clinic: another clinic's id never matches.
async fn fetch_idempotency_key<'e>(
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    request_id: Uuid,
) -> Result<Option<IdempotentResult>, StoreError> {
    let row = sqlx::query(
        "SELECT kind, patient_id, version, recording_id, session_id FROM idempotency_keys \
         WHERE clinic_id = ? AND request_id = ?",
    )
    .bind(uuid_text(clinic.0))
    .bind(uuid_text(request_id))
    .fetch_optional(executor)
    .await?;
    row.as_ref().map(idempotent_result_from_row).transpose()
}

async fn insert_idempotency_key<'e>(
    executor: impl SqliteExecutor<'e>,
    clinic: ClinicId,
    request_id: Uuid,
    result: IdempotentResult,
    now: Micros,
) -> Result<(), StoreError> {
    let (kind, patient, version, recording, session) = match result {
        IdempotentResult::Patient(patient) => (KIND_CREATE_PATIENT, patient, None, None, None),
        IdempotentResult::ModelVersion { patient, version } => {
            (KIND_CREATE_MODEL_VERSION, patient, Some(i64::from(version)), None, None)
        }
        IdempotentResult::Recording { patient, recording } => {
            (KIND_CREATE_RECORDING, patient, None, Some(uuid_text(recording)), None)
        }
        IdempotentResult::Session { patient, session } => {
            (KIND_START_SESSION, patient, None, None, Some(uuid_text(session)))
        }
    };
    sqlx::query(
        "INSERT INTO idempotency_keys (clinic_id, request_id, kind, patient_id, version, recording_id, session_id, \
         created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(uuid_text(clinic.0))
    .bind(uuid_text(request_id))
    .bind(kind)
    .bind(uuid_text(patient))
    .bind(version)
    .bind(recording)
    .bind(session)
    .bind(now)
    .execute(executor)
    .await?;
    Ok(())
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
    .bind(uuid_text(caller.clinic.0))
    .bind(uuid_text(caller.key.0))
    .bind(caller.method)
    .bind(resource)
    .bind(request_id.map(uuid_text))
    .execute(executor)
    .await?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------

#[async_trait]
impl PatientRepository for SqliteStore {
    async fn create_patient(
        &self,
        caller: &Caller,
        new: NewPatient,
        request_id: Option<Uuid>,
    ) -> Result<Created<PatientRecord>, StoreError> {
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
            id: Uuid::new_v4(),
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
        .bind(uuid_text(clinic.0))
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
        insert_audit(&mut *tx, caller, &PatientId(record.id).name(), request_id, now).await?;
        tx.commit().await?;
        Ok(Created {
            record,
            replayed: false,
        })
    }

    async fn get_patient(&self, clinic: ClinicId, id: Uuid) -> Result<PatientRecord, StoreError> {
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
        let rows = match after {
            None => {
                sqlx::query(
                    "SELECT id, clinic_reference, dominant_side, affected_hands, created_at, updated_at, revision FROM patients \
                     WHERE clinic_id = ? ORDER BY created_at, id LIMIT ?",
                )
                .bind(uuid_text(clinic.0))
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
            Some(cursor) => {
                // (created_at, id) > cursor. The leading `created_at >= ?` is implied by the rest;
                // it lets the planner seek in the (clinic_id, created_at, id) index instead of
                // scanning the clinic's part of it from the start.
                sqlx::query(
                    "SELECT id, clinic_reference, dominant_side, affected_hands, created_at, updated_at, revision FROM patients \
                     WHERE clinic_id = ? AND created_at >= ? AND (created_at > ? OR (created_at = ? AND id > ?)) \
                     ORDER BY created_at, id LIMIT ?",
                )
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
        rows.iter().map(patient_from_row).collect()
    }

    async fn update_patient(
        &self,
        caller: &Caller,
        id: Uuid,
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
        .bind(uuid_text(caller.clinic.0))
        .bind(revision_to_db(expected_revision)?)
        .execute(&mut *tx)
        .await?;
        if result.rows_affected() != 1 {
            // Cannot happen while the transaction holds the write lock.
            return Err(StoreError::Corrupt(format!("patient {id} changed during its update")));
        }
        insert_audit(&mut *tx, caller, &PatientId(id).name(), None, updated.updated_at).await?;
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
        id: Uuid,
        expected_revision: Option<u64>,
    ) -> Result<(), StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let revision: Option<i64> = sqlx::query_scalar("SELECT revision FROM patients WHERE id = ? AND clinic_id = ?")
            .bind(uuid_text(id))
            .bind(uuid_text(caller.clinic.0))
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
        insert_audit(&mut *tx, caller, &PatientId(id).name(), None, now_micros()).await?;
        tx.commit().await?;
        self.purge_wal().await;
        Ok(())
    }
}

#[async_trait]
impl ModelRepository for SqliteStore {
    async fn create_model_version(
        &self,
        caller: &Caller,
        patient: Uuid,
        new: NewModelVersion,
        request_id: Option<Uuid>,
    ) -> Result<Created<ModelVersionRecord>, StoreError> {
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

        let max: Option<i64> = sqlx::query_scalar("SELECT MAX(version) FROM model_versions WHERE patient_id = ?")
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
        let record = ModelVersionRecord {
            patient_id: patient,
            version,
            side: new.side,
            spec_json: new.spec_json,
            provenance_json: new.provenance_json,
            created_at: now,
        };
        sqlx::query(
            "INSERT INTO model_versions (patient_id, version, side, spec_json, provenance_json, created_at) \
             VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(uuid_text(patient))
        .bind(i64::from(version))
        .bind(side_text(record.side))
        .bind(record.spec_json.as_str())
        .bind(record.provenance_json.as_str())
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
        let name = ModelVersionName {
            patient: PatientId(patient),
            version,
        };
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
        patient: Uuid,
        request_id: Uuid,
    ) -> Result<Option<ModelVersionRecord>, StoreError> {
        let version = match fetch_idempotency_key(&self.pool, clinic, request_id).await? {
            None => return Ok(None),
            Some(IdempotentResult::ModelVersion {
                patient: first,
                version,
            }) if first == patient => version,
            Some(_) => return Err(StoreError::RequestIdReused(request_id)),
        };
        fetch_model_version(&self.pool, clinic, patient, version)
            .await?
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
        patient: Uuid,
        version: u32,
    ) -> Result<ModelVersionRecord, StoreError> {
        if let Some(record) = fetch_model_version(&self.pool, clinic, patient, version).await? {
            return Ok(record);
        }
        if patient_exists(&self.pool, clinic, patient).await? {
            Err(StoreError::ModelVersionNotFound { patient, version })
        } else {
            Err(StoreError::PatientNotFound(patient))
        }
    }

    async fn latest_model_version(
        &self,
        clinic: ClinicId,
        patient: Uuid,
        side: Side,
    ) -> Result<ModelVersionRecord, StoreError> {
        let row = sqlx::query(select_model_versions!(
            "WHERE m.patient_id = ? AND m.side = ? AND p.clinic_id = ? \
             ORDER BY m.version DESC LIMIT 1"
        ))
        .bind(uuid_text(patient))
        .bind(side_text(side))
        .bind(uuid_text(clinic.0))
        .fetch_optional(&self.pool)
        .await?;
        if let Some(row) = row {
            return model_version_from_row(&row);
        }
        if patient_exists(&self.pool, clinic, patient).await? {
            Err(StoreError::NoModelForSide { patient, side })
        } else {
            Err(StoreError::PatientNotFound(patient))
        }
    }

    async fn list_model_versions(
        &self,
        clinic: ClinicId,
        patient: Uuid,
        side: Option<Side>,
        before: Option<u32>,
        limit: u32,
    ) -> Result<Vec<ModelVersionRecord>, StoreError> {
        // Versions are u32, so i64::MAX is above all of them.
        let before = before.map_or(i64::MAX, i64::from);
        let rows = match side {
            None => {
                sqlx::query(select_model_versions!(
                    "WHERE m.patient_id = ? AND p.clinic_id = ? AND m.version < ? \
                     ORDER BY m.version DESC LIMIT ?"
                ))
                .bind(uuid_text(patient))
                .bind(uuid_text(clinic.0))
                .bind(before)
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
            Some(side) => {
                sqlx::query(select_model_versions!(
                    "WHERE m.patient_id = ? AND p.clinic_id = ? AND m.side = ? \
                     AND m.version < ? ORDER BY m.version DESC LIMIT ?"
                ))
                .bind(uuid_text(patient))
                .bind(uuid_text(clinic.0))
                .bind(side_text(side))
                .bind(before)
                .bind(i64::from(limit))
                .fetch_all(&self.pool)
                .await?
            }
        };
        // Versions found means the patient existed when they were read; an empty page needs the
        // existence check to tell "no (more) versions" from "no such patient".
        if rows.is_empty() && !patient_exists(&self.pool, clinic, patient).await? {
            return Err(StoreError::PatientNotFound(patient));
        }
        rows.iter().map(model_version_from_row).collect()
    }
}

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

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use tempfile::TempDir;

    use super::*;

    fn assert_send_sync_clone<T: Send + Sync + Clone + 'static>() {}

    #[test]
    fn store_is_send_sync_clone() {
        assert_send_sync_clone::<SqliteStore>();
    }

    /// The clinic (and key) the tests act as; `fresh` creates it.
    const CLINIC: Uuid = Uuid::from_u128(0x0c11_41c0_0000_4000_8000_0000_0000_0001);

    fn me() -> Caller {
        Caller {
            clinic: ClinicId(CLINIC),
            key: crate::domain::ApiKeyId(Uuid::from_u128(7)),
            role: crate::domain::Role::ReadWrite,
            method: "Test",
        }
    }

    async fn fresh() -> (TempDir, SqliteStore) {
        let dir = TempDir::new().expect("temp dir");
        let store = SqliteStore::open(&dir.path().join("store.db"))
            .await
            .expect("open store");
        sqlx::query("INSERT INTO clinics (id, name, created_at) VALUES (?, 'test', 0)")
            .bind(uuid_text(CLINIC))
            .execute(store.pool())
            .await
            .expect("clinic");
        (dir, store)
    }

    /// A new patient of the test clinic.
    async fn add_patient(store: &SqliteStore, reference: &str) -> Uuid {
        store
            .create_patient(&me(), new_patient(reference), None)
            .await
            .expect("patient")
            .record
            .id
    }

    /// A new patient with one right-hand model version (`label` tells versions apart).
    async fn add_patient_with_right_model(store: &SqliteStore, reference: &str, label: &str) -> Uuid {
        let patient = add_patient(store, reference).await;
        store
            .create_model_version(&me(), patient, new_model(Side::Right, label), None)
            .await
            .expect("model version");
        patient
    }

    fn new_patient(reference: &str) -> NewPatient {
        NewPatient {
            clinic_reference: reference.to_owned(),
            dominant_side: Some(Side::Right),
            affected_hands: Some(AffectedHands::Left),
        }
    }

    fn new_model(side: Side, tag: &str) -> NewModelVersion {
        NewModelVersion {
            side,
            spec_json: format!("{{\"tag\":\"{tag}\"}}"),
            provenance_json: "{\"source\":\"test\"}".to_owned(),
        }
    }

    async fn count(store: &SqliteStore, sql: &'static str, patient: Uuid) -> i64 {
        sqlx::query_scalar(sql)
            .bind(uuid_text(patient))
            .fetch_one(store.pool())
            .await
            .expect("count")
    }

    async fn counts(store: &SqliteStore, patient: Uuid) -> [i64; 3] {
        [
            count(store, "SELECT COUNT(*) FROM patients WHERE id = ?", patient).await,
            count(
                store,
                "SELECT COUNT(*) FROM model_versions WHERE patient_id = ?",
                patient,
            )
            .await,
            count(
                store,
                "SELECT COUNT(*) FROM idempotency_keys WHERE patient_id = ?",
                patient,
            )
            .await,
        ]
    }

    #[tokio::test]
    async fn pragmas_are_set() {
        let (_dir, store) = fresh().await;
        let journal: String = sqlx::query_scalar("PRAGMA journal_mode")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(journal, "wal");
        let foreign_keys: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(foreign_keys, 1);
        let synchronous: i64 = sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(synchronous, 1, "NORMAL");
        let busy: i64 = sqlx::query_scalar("PRAGMA busy_timeout")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(busy, 5000);
        let secure_delete: i64 = sqlx::query_scalar("PRAGMA secure_delete")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(secure_delete, 1);

        let dir = TempDir::new().unwrap();
        let full = SqliteStore::open_with(
            &dir.path().join("full.db"),
            StoreOptions {
                synchronous_full: true,
                max_connections: 2,
            },
        )
        .await
        .unwrap();
        let synchronous: i64 = sqlx::query_scalar("PRAGMA synchronous")
            .fetch_one(full.pool())
            .await
            .unwrap();
        assert_eq!(synchronous, 2, "FULL");
    }

    #[tokio::test]
    async fn create_get_and_list_in_pages() {
        let (_dir, store) = fresh().await;
        let created = store.create_patient(&me(), new_patient("P-1"), None).await.unwrap();
        assert!(!created.replayed);
        assert_eq!(created.record.revision, 0);
        assert_eq!(created.record.created_at, created.record.updated_at);
        assert_eq!(
            store.get_patient(me().clinic, created.record.id).await.unwrap(),
            created.record
        );
        let missing = Uuid::new_v4();
        assert!(
            matches!(store.get_patient(me().clinic, missing).await, Err(StoreError::PatientNotFound(id)) if id == missing)
        );

        for i in 2..=7 {
            let side = if i % 2 == 0 { None } else { Some(Side::Left) };
            store
                .create_patient(
                    &me(),
                    NewPatient {
                        clinic_reference: format!("P-{i}"),
                        dominant_side: side,
                        affected_hands: [None, Some(AffectedHands::Right), Some(AffectedHands::Both)][i % 3],
                    },
                    None,
                )
                .await
                .unwrap();
        }
        // Two patients with the same created_at: ordered by id.
        for id in [
            "ffffffff-0000-4000-8000-000000000000",
            "00000000-0000-4000-8000-000000000000",
        ] {
            sqlx::query(
                "INSERT INTO patients (id, clinic_id, clinic_reference, dominant_side, created_at, updated_at, revision) \
                 VALUES (?, ?, 'tie', NULL, 1, 1, 0)",
            )
            .bind(id)
            .bind(uuid_text(CLINIC))
            .execute(store.pool())
            .await
            .unwrap();
        }

        let all = store.list_patients(me().clinic, None, 100).await.unwrap();
        assert_eq!(all.len(), 9);
        let mut expected = all.clone();
        expected.sort_by_key(|p| (p.created_at, uuid_text(p.id)));
        assert_eq!(all, expected);
        assert_eq!(all[0].id.to_string(), "00000000-0000-4000-8000-000000000000");
        assert_eq!(all[1].id.to_string(), "ffffffff-0000-4000-8000-000000000000");

        let mut paged = Vec::new();
        let mut cursor = None;
        loop {
            let page = store.list_patients(me().clinic, cursor, 2).await.unwrap();
            assert!(page.len() <= 2);
            let Some(last) = page.last() else { break };
            cursor = Some(PatientCursor {
                created_at: last.created_at,
                id: last.id,
            });
            paged.extend(page);
        }
        assert_eq!(paged, all);
        assert!(store.list_patients(me().clinic, None, 0).await.unwrap().is_empty());
    }

    #[tokio::test]
    async fn keyset_query_seeks_in_the_index() {
        let (_dir, store) = fresh().await;
        let plan: Vec<String> = sqlx::query(
            "EXPLAIN QUERY PLAN SELECT id FROM patients \
             WHERE created_at >= 1 AND (created_at > 1 OR (created_at = 1 AND id > 'a')) \
             ORDER BY created_at, id LIMIT 10",
        )
        .fetch_all(store.pool())
        .await
        .unwrap()
        .iter()
        .map(|row| row.try_get::<String, _>("detail").unwrap())
        .collect();
        let plan = plan.join("; ");
        assert!(
            plan.contains("patients_created_at_id") && plan.contains("created_at>?"),
            "{plan}"
        );
        assert!(!plan.contains("TEMP B-TREE"), "{plan}");
    }

    #[tokio::test]
    async fn idempotent_create_patient() {
        let (_dir, store) = fresh().await;
        let request = Uuid::new_v4();
        let first = store
            .create_patient(&me(), new_patient("P-1"), Some(request))
            .await
            .unwrap();
        assert!(!first.replayed);
        // A retry, even with another payload, returns the first patient.
        let retry = store
            .create_patient(&me(), new_patient("P-other"), Some(request))
            .await
            .unwrap();
        assert!(retry.replayed);
        assert_eq!(retry.record, first.record);
        let rows: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM patients")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(rows, 1);
        // Another request id creates another patient.
        let other = store
            .create_patient(&me(), new_patient("P-1"), Some(Uuid::new_v4()))
            .await
            .unwrap();
        assert_ne!(other.record.id, first.record.id);
    }

    #[tokio::test]
    async fn idempotent_create_model_version_and_reused_request_ids() {
        let (_dir, store) = fresh().await;
        let patient_request = Uuid::new_v4();
        let patient = store
            .create_patient(&me(), new_patient("P-1"), Some(patient_request))
            .await
            .unwrap()
            .record
            .id;
        let other = add_patient(&store, "P-2").await;

        let model_request = Uuid::new_v4();
        let first = store
            .create_model_version(&me(), patient, new_model(Side::Right, "a"), Some(model_request))
            .await
            .unwrap();
        assert!(!first.replayed);
        assert_eq!(first.record.version, 1);
        let retry = store
            .create_model_version(&me(), patient, new_model(Side::Left, "b"), Some(model_request))
            .await
            .unwrap();
        assert!(retry.replayed);
        assert_eq!(retry.record, first.record);
        assert_eq!(counts(&store, patient).await, [1, 1, 2]);

        // A create_patient request id used for a model version, and vice versa.
        let reused = store
            .create_model_version(&me(), patient, new_model(Side::Right, "c"), Some(patient_request))
            .await;
        assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == patient_request));
        let reused = store
            .create_patient(&me(), new_patient("P-3"), Some(model_request))
            .await;
        assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == model_request));
        // A model version request id of another patient.
        let reused = store
            .create_model_version(&me(), other, new_model(Side::Right, "d"), Some(model_request))
            .await;
        assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == model_request));

        // Nothing was written by the refused requests.
        assert_eq!(counts(&store, patient).await, [1, 1, 2]);
        assert_eq!(counts(&store, other).await, [1, 0, 0]);
        let patients: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM patients")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(patients, 2);
    }

    #[tokio::test]
    async fn update_with_right_and_stale_revision() {
        let (_dir, store) = fresh().await;
        let created = store
            .create_patient(&me(), new_patient("P-1"), None)
            .await
            .unwrap()
            .record;

        let patch = PatientPatch {
            clinic_reference: Some("P-1b".to_owned()),
            dominant_side: None,
            affected_hands: None,
        };
        let updated = store.update_patient(&me(), created.id, 0, patch).await.unwrap();
        assert_eq!(updated.revision, 1);
        assert_eq!(updated.clinic_reference, "P-1b");
        assert_eq!(updated.dominant_side, Some(Side::Right));
        assert_eq!(updated.affected_hands, Some(AffectedHands::Left));
        assert_eq!(updated.created_at, created.created_at);
        assert!(updated.updated_at >= created.updated_at);
        assert_eq!(store.get_patient(me().clinic, created.id).await.unwrap(), updated);

        let clear = PatientPatch {
            clinic_reference: None,
            dominant_side: Some(None),
            affected_hands: Some(Some(AffectedHands::Both)),
        };
        let stale = store.update_patient(&me(), created.id, 0, clear.clone()).await;
        assert!(
            matches!(stale, Err(StoreError::EtagMismatch { ref current }) if current == "1"),
            "{stale:?}"
        );
        assert_eq!(store.get_patient(me().clinic, created.id).await.unwrap(), updated);

        let cleared = store.update_patient(&me(), created.id, 1, clear).await.unwrap();
        assert_eq!(cleared.revision, 2);
        assert_eq!(cleared.dominant_side, None);
        assert_eq!(cleared.affected_hands, Some(AffectedHands::Both));
        assert_eq!(cleared.clinic_reference, "P-1b");
        assert_eq!(store.get_patient(me().clinic, created.id).await.unwrap(), cleared);
        let unrecorded = PatientPatch {
            affected_hands: Some(None),
            ..PatientPatch::default()
        };
        let unrecorded = store.update_patient(&me(), created.id, 2, unrecorded).await.unwrap();
        assert_eq!((unrecorded.affected_hands, unrecorded.revision), (None, 3));

        let missing = Uuid::new_v4();
        let result = store.update_patient(&me(), missing, 0, PatientPatch::default()).await;
        assert!(matches!(result, Err(StoreError::PatientNotFound(id)) if id == missing));
        // A revision beyond i64 cannot match; it is a mismatch, not an error of another kind.
        let result = store
            .update_patient(&me(), created.id, u64::MAX, PatientPatch::default())
            .await;
        assert!(matches!(result, Err(StoreError::EtagMismatch { ref current }) if current == "3"));
    }

    #[tokio::test]
    async fn delete_cascades_and_leaves_others_alone() {
        let (_dir, store) = fresh().await;
        let doomed = store
            .create_patient(&me(), new_patient("P-1"), Some(Uuid::new_v4()))
            .await
            .unwrap()
            .record
            .id;
        let kept = store
            .create_patient(&me(), new_patient("P-2"), Some(Uuid::new_v4()))
            .await
            .unwrap()
            .record
            .id;
        for (patient, side) in [(doomed, Side::Right), (doomed, Side::Left), (kept, Side::Left)] {
            store
                .create_model_version(&me(), patient, new_model(side, "x"), Some(Uuid::new_v4()))
                .await
                .unwrap();
            store
                .create_model_version(&me(), patient, new_model(side, "y"), None)
                .await
                .unwrap();
        }
        assert_eq!(counts(&store, doomed).await, [1, 4, 3]);
        assert_eq!(counts(&store, kept).await, [1, 2, 2]);

        let stale = store.delete_patient(&me(), doomed, Some(7)).await;
        assert!(matches!(stale, Err(StoreError::EtagMismatch { ref current }) if current == "0"));
        assert_eq!(counts(&store, doomed).await, [1, 4, 3]);

        store.delete_patient(&me(), doomed, Some(0)).await.unwrap();
        assert_eq!(counts(&store, doomed).await, [0, 0, 0]);
        assert_eq!(counts(&store, kept).await, [1, 2, 2]);
        assert!(matches!(
            store.get_patient(me().clinic, doomed).await,
            Err(StoreError::PatientNotFound(_))
        ));
        assert!(matches!(
            store.delete_patient(&me(), doomed, None).await,
            Err(StoreError::PatientNotFound(_))
        ));

        // Without an expected revision.
        store.delete_patient(&me(), kept, None).await.unwrap();
        assert_eq!(counts(&store, kept).await, [0, 0, 0]);
    }

    #[tokio::test]
    async fn versions_count_across_sides_and_latest_is_per_side() {
        let (_dir, store) = fresh().await;
        let patient = add_patient(&store, "P-1").await;
        let v1 = store
            .create_model_version(&me(), patient, new_model(Side::Right, "r1"), None)
            .await
            .unwrap()
            .record;
        let v2 = store
            .create_model_version(&me(), patient, new_model(Side::Left, "l1"), None)
            .await
            .unwrap()
            .record;
        let v3 = store
            .create_model_version(&me(), patient, new_model(Side::Right, "r2"), None)
            .await
            .unwrap()
            .record;
        assert_eq!([v1.version, v2.version, v3.version], [1, 2, 3]);
        assert_eq!(v2.side, Side::Left);

        assert_eq!(
            store
                .latest_model_version(me().clinic, patient, Side::Right)
                .await
                .unwrap(),
            v3
        );
        assert_eq!(
            store
                .latest_model_version(me().clinic, patient, Side::Left)
                .await
                .unwrap(),
            v2
        );
        assert_eq!(store.get_model_version(me().clinic, patient, 1).await.unwrap(), v1);
        let missing = store.get_model_version(me().clinic, patient, 4).await;
        assert!(matches!(
            missing,
            Err(StoreError::ModelVersionNotFound { version: 4, .. })
        ));

        let all = store
            .list_model_versions(me().clinic, patient, None, None, 10)
            .await
            .unwrap();
        assert_eq!(all, vec![v3.clone(), v2.clone(), v1.clone()]);
        let right = store
            .list_model_versions(me().clinic, patient, Some(Side::Right), None, 10)
            .await
            .unwrap();
        assert_eq!(right, vec![v3.clone(), v1.clone()]);
        let page = store
            .list_model_versions(me().clinic, patient, None, Some(3), 1)
            .await
            .unwrap();
        assert_eq!(page, vec![v2.clone()]);
        let page = store
            .list_model_versions(me().clinic, patient, Some(Side::Right), Some(3), 10)
            .await
            .unwrap();
        assert_eq!(page, vec![v1.clone()]);
        assert!(
            store
                .list_model_versions(me().clinic, patient, None, Some(1), 10)
                .await
                .unwrap()
                .is_empty()
        );
        assert!(
            store
                .list_model_versions(me().clinic, patient, Some(Side::Left), Some(2), 10)
                .await
                .unwrap()
                .is_empty()
        );
    }

    #[tokio::test]
    async fn no_model_for_side_versus_patient_not_found() {
        let (_dir, store) = fresh().await;
        let patient = add_patient_with_right_model(&store, "P-1", "r1").await;
        let left = store.latest_model_version(me().clinic, patient, Side::Left).await;
        assert!(
            matches!(left, Err(StoreError::NoModelForSide { patient: p, side: Side::Left }) if p == patient),
            "{left:?}"
        );

        let ghost = Uuid::new_v4();
        assert!(
            matches!(store.latest_model_version(me().clinic, ghost, Side::Left).await, Err(StoreError::PatientNotFound(id)) if id == ghost)
        );
        assert!(matches!(
            store.get_model_version(me().clinic, ghost, 1).await,
            Err(StoreError::PatientNotFound(_))
        ));
        assert!(matches!(
            store.list_model_versions(me().clinic, ghost, None, None, 10).await,
            Err(StoreError::PatientNotFound(_))
        ));
        let create = store
            .create_model_version(&me(), ghost, new_model(Side::Right, "x"), Some(Uuid::new_v4()))
            .await;
        assert!(matches!(create, Err(StoreError::PatientNotFound(id)) if id == ghost));
        let keys: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM idempotency_keys")
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(keys, 0);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
    async fn concurrent_model_versions_are_consecutive() {
        let (_dir, store) = fresh().await;
        let patient = add_patient(&store, "P-1").await;
        let tasks: Vec<_> = (0..8)
            .map(|i| {
                let store = store.clone();
                tokio::spawn(async move {
                    let side = if i % 2 == 0 { Side::Right } else { Side::Left };
                    let mut versions = Vec::new();
                    for j in 0..5 {
                        let request = (j % 2 == 0).then(Uuid::new_v4);
                        let created = store
                            .create_model_version(&me(), patient, new_model(side, &format!("{i}-{j}")), request)
                            .await
                            .expect("no SQLITE_BUSY under concurrent writers");
                        versions.push(created.record.version);
                    }
                    versions
                })
            })
            .collect();
        let mut all = BTreeSet::new();
        for task in tasks {
            for version in task.await.unwrap() {
                assert!(all.insert(version), "version {version} handed out twice");
            }
        }
        assert_eq!(all, (1..=40).collect::<BTreeSet<u32>>());
        assert_eq!(counts(&store, patient).await, [1, 40, 24]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
    async fn concurrent_idempotent_creates_make_one_patient() {
        let (_dir, store) = fresh().await;
        let request = Uuid::new_v4();
        let tasks: Vec<_> = (0..8)
            .map(|i| {
                let store = store.clone();
                tokio::spawn(async move {
                    store
                        .create_patient(&me(), new_patient(&format!("P-{i}")), Some(request))
                        .await
                })
            })
            .collect();
        let mut ids = BTreeSet::new();
        let mut first = 0;
        for task in tasks {
            let created = task.await.unwrap().unwrap();
            ids.insert(created.record.id);
            first += usize::from(!created.replayed);
        }
        assert_eq!(ids.len(), 1);
        assert_eq!(first, 1);
    }

    #[tokio::test]
    async fn secret_is_stable_across_calls_and_reopen() {
        let dir = TempDir::new().unwrap();
        let path = dir.path().join("store.db");
        let store = SqliteStore::open(&path).await.unwrap();
        let tasks: Vec<_> = (0..8)
            .map(|_| {
                let store = store.clone();
                tokio::spawn(async move { store.secret("page-token").await })
            })
            .collect();
        let mut values = BTreeSet::new();
        for task in tasks {
            values.insert(task.await.unwrap().unwrap());
        }
        assert_eq!(values.len(), 1);
        let secret = store.secret("page-token").await.unwrap();
        assert!(values.contains(&secret));
        assert_ne!(secret, [0; 32]);
        let other = store.secret("other").await.unwrap();
        assert_ne!(other, secret);
        store.close().await;

        let reopened = SqliteStore::open(&path).await.unwrap();
        assert_eq!(reopened.secret("page-token").await.unwrap(), secret);
        assert_eq!(reopened.secret("other").await.unwrap(), other);
    }

    #[tokio::test]
    async fn reopen_runs_migrations_idempotently() {
        let dir = TempDir::new().unwrap();
        let path = dir.path().join("nested.db");
        assert!(!path.exists());
        let store = SqliteStore::open(&path).await.unwrap();
        assert!(path.exists());
        sqlx::query("INSERT INTO clinics (id, name, created_at) VALUES (?, 'test', 0)")
            .bind(uuid_text(CLINIC))
            .execute(store.pool())
            .await
            .unwrap();
        let patient = store
            .create_patient(&me(), new_patient("P-1"), None)
            .await
            .unwrap()
            .record;
        store.close().await;

        for _ in 0..2 {
            let reopened = SqliteStore::open(&path).await.unwrap();
            assert_eq!(reopened.get_patient(me().clinic, patient.id).await.unwrap(), patient);
            let applied: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
                .fetch_one(reopened.pool())
                .await
                .unwrap();
            assert_eq!(applied, i64::try_from(MIGRATOR.iter().count()).unwrap());
            reopened.close().await;
        }
    }

    /// A database of the first schema (no clinics) upgrades: its patients, versions and request
    /// ids belong to the 'legacy' clinic, and the first key goes to that clinic.
    #[tokio::test]
    async fn upgrade_from_the_first_schema_keeps_the_data() {
        use crate::store::{NewApiKey, TenancyRepository};
        let dir = TempDir::new().unwrap();
        let path = dir.path().join("old.db");
        {
            let pool = SqlitePool::connect_with(SqliteConnectOptions::new().filename(&path).create_if_missing(true))
                .await
                .unwrap();
            let first_only = Migrator {
                migrations: std::borrow::Cow::Owned(MIGRATOR.iter().take(1).cloned().collect()),
                ..Migrator::DEFAULT
            };
            first_only.run(&pool).await.unwrap();
            for sql in [
                "INSERT INTO patients VALUES ('11111111-1111-4111-8111-111111111111', 'P-old', 'left', 5, 5, 2)",
                "INSERT INTO model_versions VALUES ('11111111-1111-4111-8111-111111111111', 1, 'left', '{}', '{}', 6)",
                "INSERT INTO idempotency_keys VALUES ('22222222-2222-4222-8222-222222222222', 'create_model_version', \
                 '11111111-1111-4111-8111-111111111111', 1, 6)",
            ] {
                sqlx::query(sql).execute(&pool).await.unwrap();
            }
            pool.close().await;
        }
        let store = SqliteStore::open(&path).await.unwrap();
        let legacy = ClinicId(Uuid::nil());
        let patient = Uuid::parse_str("11111111-1111-4111-8111-111111111111").unwrap();
        let record = store.get_patient(legacy, patient).await.unwrap();
        assert_eq!((record.clinic_reference.as_str(), record.revision), ("P-old", 2));
        // Patients from before the affected_hands column have it unrecorded.
        assert_eq!((record.dominant_side, record.affected_hands), (Some(Side::Left), None));
        assert_eq!(store.get_model_version(legacy, patient, 1).await.unwrap().created_at, 6);
        let keys: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM idempotency_keys WHERE clinic_id = ?")
            .bind(uuid_text(legacy.0))
            .fetch_one(store.pool())
            .await
            .unwrap();
        assert_eq!(keys, 1);
        let token = crate::domain::ApiKeyToken::generate();
        let key = NewApiKey {
            id: token.id,
            digest: token.digest(),
            role: crate::domain::Role::ReadWrite,
            label: "first".to_owned(),
        };
        let clinic = store.bootstrap("default", key).await.unwrap().unwrap();
        assert_eq!(clinic.id, legacy);
    }

    #[tokio::test]
    async fn corrupt_rows_are_errors_not_panics() {
        let (_dir, store) = fresh().await;
        let patient = add_patient_with_right_model(&store, "P-1", "r1").await;
        store.secret("short").await.unwrap();

        // Bypass the CHECK constraints the way a broken admin tool could.
        let mut conn = store.pool().acquire().await.unwrap();
        sqlx::query("PRAGMA ignore_check_constraints = ON")
            .execute(&mut *conn)
            .await
            .unwrap();
        sqlx::query("UPDATE model_versions SET side = 'middle'")
            .execute(&mut *conn)
            .await
            .unwrap();
        sqlx::query("INSERT INTO patients VALUES ('not-a-uuid', 'x', 'up', 0, 0, 0, ?, NULL)")
            .bind(uuid_text(CLINIC))
            .execute(&mut *conn)
            .await
            .unwrap();
        sqlx::query("UPDATE patients SET affected_hands = 'elbow' WHERE id = ?")
            .bind(uuid_text(patient))
            .execute(&mut *conn)
            .await
            .unwrap();
        sqlx::query("UPDATE server_secrets SET value = x'0102' WHERE name = 'short'")
            .execute(&mut *conn)
            .await
            .unwrap();
        sqlx::query("PRAGMA ignore_check_constraints = OFF")
            .execute(&mut *conn)
            .await
            .unwrap();
        drop(conn);

        assert!(matches!(
            store.get_model_version(me().clinic, patient, 1).await,
            Err(StoreError::Corrupt(_))
        ));
        assert!(matches!(
            store.list_model_versions(me().clinic, patient, None, None, 10).await,
            Err(StoreError::Corrupt(_))
        ));
        assert!(matches!(
            store.list_patients(me().clinic, None, 10).await,
            Err(StoreError::Corrupt(_))
        ));
        assert!(matches!(
            store.get_patient(me().clinic, patient).await,
            Err(StoreError::Corrupt(ref m)) if m.contains("affected_hands")
        ));
        assert!(matches!(store.secret("short").await, Err(StoreError::Corrupt(_))));
    }

    fn chunk_at(seq: u64, first_t_s: f64) -> crate::store::NewChunk {
        crate::store::NewChunk {
            seq,
            sample_count: 10,
            first_t_s,
            last_t_s: first_t_s + 0.09,
            data: vec![u8::try_from(seq).unwrap_or(0); 16],
        }
    }

    #[tokio::test]
    async fn append_chunks_commits_a_run_whole_or_not_at_all() {
        use crate::store::{AppendOutcome, NewSession, SessionFilter, SessionRepository};
        let (_dir, store) = fresh().await;
        let patient = add_patient_with_right_model(&store, "P-1", "a").await;
        let new = NewSession {
            model_version: 1,
            side: Side::Right,
            modality: "circular".to_owned(),
            exercise: "fist".to_owned(),
            layout_json: "{}".to_owned(),
            sample_width: 24,
            start_time: 0,
        };
        let session = store.start_session(&me(), patient, new, None).await.unwrap().record.id;
        let audit = || async {
            sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM audit_log")
                .fetch_one(store.pool())
                .await
                .unwrap()
        };
        let before = audit().await;
        let run = vec![chunk_at(0, 0.0), chunk_at(1, 0.1), chunk_at(2, 0.2)];
        assert_eq!(
            store.append_chunks(&me(), patient, session, run).await.unwrap(),
            AppendOutcome::Stored {
                session_sample_count: 30
            }
        );
        assert_eq!(audit().await, before + 3, "one audit row per chunk");

        // A gap or a time going back inside a run: nothing of it is stored.
        let gap = vec![chunk_at(3, 0.3), chunk_at(5, 0.5)];
        assert!(matches!(
            store.append_chunks(&me(), patient, session, gap).await,
            Err(StoreError::SeqGap { expected: 4, got: 5 })
        ));
        let back = vec![chunk_at(3, 0.3), chunk_at(4, 0.3)];
        assert!(matches!(
            store.append_chunks(&me(), patient, session, back).await,
            Err(StoreError::SampleTimeNotIncreasing { .. })
        ));
        let record = store.get_session(me().clinic, patient, session).await.unwrap();
        assert_eq!(
            (record.next_seq, record.sample_count, record.last_t_s),
            (3, 30, Some(0.2 + 0.09))
        );
        assert_eq!(audit().await, before + 3);

        // A run starting at a stored seq writes nothing and returns that chunk.
        let old = vec![chunk_at(1, 0.1), chunk_at(2, 0.2), chunk_at(3, 0.3)];
        assert_eq!(
            store.append_chunks(&me(), patient, session, old).await.unwrap(),
            AppendOutcome::Exists {
                data: vec![1; 16],
                session_sample_count: 30
            }
        );
        assert_eq!(
            store
                .read_chunks(me().clinic, patient, session, 0, 10)
                .await
                .unwrap()
                .len(),
            3
        );

        // The keys of closed sessions are those closed_sessions lists.
        store
            .close_session(&me(), patient, session, 3, "{}".to_owned())
            .await
            .unwrap();
        let filter = SessionFilter::default();
        let keys = store
            .closed_session_keys(me().clinic, patient, &filter, 10)
            .await
            .unwrap();
        let full = store.closed_sessions(me().clinic, patient, &filter, 10).await.unwrap();
        assert_eq!(keys.len(), 1);
        assert_eq!(
            (
                keys[0].id,
                keys[0].start_time,
                keys[0].closed_at,
                &keys[0].modality,
                &keys[0].exercise
            ),
            (
                full[0].id,
                full[0].start_time,
                full[0].closed_at,
                &full[0].modality,
                &full[0].exercise
            )
        );
        assert!(matches!(
            store
                .closed_session_keys(me().clinic, Uuid::new_v4(), &filter, 10)
                .await,
            Err(StoreError::PatientNotFound(_))
        ));
    }
}

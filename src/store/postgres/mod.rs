//! PostgreSQL implementation of the repository traits: several `handmodel serve` replicas on
//! one database server (docs/postgres.md).
//!
//! Two connection pools, two roles:
//! - the **service role** (`--database`): every query of a clinic's data runs in a transaction
//!   that first sets the caller's clinic (`set_config('app.clinic_id', ..., true)`, transaction
//!   local), and row-level security (`migrations/postgres/0002_row_level_security.sql`, FORCE on
//!   every tenant table) shows that transaction nothing of another clinic, whatever its WHERE
//!   clause says. The role must be neither superuser nor BYPASSRLS; it is granted DML on the
//!   tenant tables only.
//! - the **owner role** (`--database-owner`, default: the same URL): owns the schema and runs
//!   the migrations at start (sqlx takes its advisory migration lock, so replicas starting at
//!   once apply each migration once), creates the first clinic under an advisory lock, and
//!   serves the tenancy and authentication tables (clinics, API keys, server secrets) and the
//!   admin CLI's reads across clinics (which need BYPASSRLS on this role).
//!
//! Concurrency: where SQLite serialises every writer with `BEGIN IMMEDIATE`, PostgreSQL runs
//! writers in parallel at READ COMMITTED, so each read-then-write transaction locks what its
//! check reads: the patient row (`FOR NO KEY UPDATE`) for creates under a patient and patient
//! updates, the session row for appends and closes, a transaction-scoped advisory lock on
//! (clinic, request_id) for idempotent creates, and one on a fixed key for the bootstrap. Each
//! check then stays true until the commit, as on SQLite, across replicas too.
//!
//! Rows decode into the same row types as the SQLite store's (`sqlx::FromRow` is generic over
//! the database) and the JSON columns and blobs go through the same `store::codec`.

use std::str::FromStr;
use std::time::Duration;

use sqlx::migrate::Migrator;
use sqlx::postgres::{PgConnectOptions, PgExecutor, PgPool, PgPoolOptions};
use sqlx::{AssertSqlSafe, Postgres, Transaction};
use uuid::Uuid;

use super::sqlite::idempotency::{
    IdempotentResult, KIND_CREATE_MODEL_VERSION, KIND_CREATE_PATIENT, KIND_CREATE_RECORDING, KIND_START_SESSION,
    idempotent_result_from_row,
};
use super::sqlite::uuid_text;
use super::{Micros, StoreError};
use crate::domain::{Caller, ClinicId, PatientId};

pub use deletions::{DELETIONS_CHANNEL, Deletion, DeletionListener};

mod deletions;
mod models;
mod patients;
mod recordings;
mod secrets;
mod sessions;
mod tenancy;

/// The migrations in `migrations/postgres/`, embedded at build time.
static MIGRATOR: Migrator = sqlx::migrate!("./migrations/postgres");

/// The tables row-level security applies to, which the service role is granted DML on.
pub const TENANT_TABLES: [&str; 7] = [
    "patients",
    "model_versions",
    "idempotency_keys",
    "recordings",
    "sessions",
    "session_chunks",
    "audit_log",
];

/// The key of the advisory lock the bootstrap (first clinic and key) holds.
const BOOTSTRAP_LOCK: i64 = 0x686d_626f_6f74; // "hmboot"

/// The key of the advisory lock the grants to the service role are made under.
const GRANT_LOCK: i64 = 0x686d_6772_6e74; // "hmgrnt"

/// Options of [`PgStore::connect_with`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PgStoreOptions {
    /// Connections of the service role's pool.
    pub max_connections: u32,
    /// Connections of the owner role's pool (authentication, secrets, admin).
    pub max_owner_connections: u32,
    /// How long a call waits for a free connection.
    pub acquire_timeout: Duration,
}

impl Default for PgStoreOptions {
    fn default() -> Self {
        Self {
            max_connections: 16,
            max_owner_connections: 4,
            acquire_timeout: Duration::from_secs(10),
        }
    }
}

/// The PostgreSQL store: a cheap-to-clone handle on the two pools.
#[derive(Debug, Clone)]
pub struct PgStore {
    /// The service role: tenant queries, each in a transaction with the clinic set.
    app: PgPool,
    /// The owner role: tenancy, authentication, secrets, admin.
    owner: PgPool,
}

fn parse_options(url: &str) -> Result<PgConnectOptions, StoreError> {
    PgConnectOptions::from_str(url).map_err(StoreError::Database)
}

/// `"name"` with embedded quotes doubled: an SQL identifier.
fn quote_identifier(name: &str) -> String {
    format!("\"{}\"", name.replace('"', "\"\""))
}

impl PgStore {
    /// Connects to `app_url` (the service role) and `owner_url` (the owner role; `None`: the
    /// same URL), applies the pending migrations as the owner and grants the service role what
    /// it needs.
    pub async fn connect(app_url: &str, owner_url: Option<&str>) -> Result<PgStore, StoreError> {
        let app = parse_options(app_url)?;
        let owner = owner_url.map(parse_options).transpose()?;
        Self::connect_with(app, owner, PgStoreOptions::default()).await
    }

    /// [`PgStore::connect`] with parsed options.
    pub async fn connect_with(
        app: PgConnectOptions,
        owner: Option<PgConnectOptions>,
        options: PgStoreOptions,
    ) -> Result<PgStore, StoreError> {
        let app_user = app.get_username().to_owned();
        let owner = owner.unwrap_or_else(|| app.clone());
        let owner_user = owner.get_username().to_owned();
        let owner_pool = PgPoolOptions::new()
            .max_connections(options.max_owner_connections.max(1))
            .acquire_timeout(options.acquire_timeout)
            .connect_with(owner)
            .await?;
        // sqlx holds pg_advisory_lock while it migrates: replicas starting at once wait for the
        // first, then find nothing left to apply. Migrations a newer release applied are not an
        // error here (unlike SQLite's single server): the PostgreSQL migrations are additive, so a
        // replica one release behind keeps serving during a rolling upgrade.
        let mut migrator = Migrator::with_migrations(MIGRATOR.iter().cloned().collect());
        migrator.set_ignore_missing(true);
        migrator.run(&owner_pool).await?;
        if app_user != owner_user {
            grant_service_role(&owner_pool, &app_user).await?;
        }
        let app_pool = PgPoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .acquire_timeout(options.acquire_timeout)
            .connect_with(app)
            .await?;
        Ok(PgStore {
            app: app_pool,
            owner: owner_pool,
        })
    }

    /// The service role's pool (tests and tools; its queries see nothing without a clinic set).
    pub fn app_pool(&self) -> &PgPool {
        &self.app
    }

    /// The owner role's pool (tests and tools).
    pub fn owner_pool(&self) -> &PgPool {
        &self.owner
    }

    /// A transaction of the service role with `clinic` set for row-level security: the BEGIN and
    /// the `set_config` go in one round trip (the id is a typed UUID's hyphenated text, nothing
    /// from input).
    async fn begin_clinic(&self, clinic: ClinicId) -> Result<Transaction<'static, Postgres>, StoreError> {
        Ok(self.app.begin_with(clinic_begin(clinic)).await?)
    }

    /// The clinic of a patient, for tools that work on the database as its operator (the owner
    /// role; needs BYPASSRLS); the API never asks this.
    pub async fn clinic_of_patient(&self, id: PatientId) -> Result<Option<ClinicId>, StoreError> {
        let clinic: Option<String> = sqlx::query_scalar("SELECT clinic_id FROM patients WHERE id = $1")
            .bind(uuid_text(id))
            .fetch_optional(&self.owner)
            .await?;
        clinic
            .map(|c| super::sqlite::parse_uuid(&c, "patients.clinic_id").map(ClinicId::from_uuid))
            .transpose()
    }

    /// Closes both pools.
    pub async fn close(&self) {
        self.app.close().await;
        self.owner.close().await;
    }
}

/// `BEGIN; SELECT set_config('app.clinic_id', '<clinic>', true)`.
fn clinic_begin(clinic: ClinicId) -> AssertSqlSafe<String> {
    AssertSqlSafe(format!(
        "BEGIN; SELECT set_config('app.clinic_id', '{}', true)",
        uuid_text(clinic)
    ))
}

/// Grants the service role DML on the tenant tables (and the audit sequence), and nothing on
/// the tenancy tables; run by the owner at every start, so tables added by later migrations are
/// granted too. Refuses a service role that would see past row-level security.
async fn grant_service_role(owner: &PgPool, app_user: &str) -> Result<(), StoreError> {
    let bypass: Option<(bool, bool)> = sqlx::query_as("SELECT rolsuper, rolbypassrls FROM pg_roles WHERE rolname = $1")
        .bind(app_user)
        .fetch_optional(owner)
        .await?;
    match bypass {
        Some((false, false)) => {}
        Some(_) => {
            return Err(StoreError::Corrupt(format!(
                "the service role {app_user:?} is a superuser or has BYPASSRLS: row-level security would not \
                 apply to it"
            )));
        }
        None => {
            return Err(StoreError::Corrupt(format!(
                "the service role {app_user:?} does not exist"
            )));
        }
    }
    let role = quote_identifier(app_user);
    let mut tx = owner.begin().await?;
    // Replicas starting at once would update the same ACLs concurrently, which PostgreSQL answers
    // with "tuple concurrently updated": one at a time.
    sqlx::query("SELECT pg_advisory_xact_lock($1)")
        .bind(GRANT_LOCK)
        .execute(&mut *tx)
        .await?;
    sqlx::query(AssertSqlSafe(format!("GRANT USAGE ON SCHEMA public TO {role}")))
        .execute(&mut *tx)
        .await?;
    for table in TENANT_TABLES {
        sqlx::query(AssertSqlSafe(format!(
            "GRANT SELECT, INSERT, UPDATE, DELETE ON {table} TO {role}"
        )))
        .execute(&mut *tx)
        .await?;
    }
    sqlx::query(AssertSqlSafe(format!(
        "GRANT USAGE ON SEQUENCE audit_log_seq_seq TO {role}"
    )))
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(())
}

/// Whether the patient exists *and belongs to the clinic*; with `lock`, the row is locked
/// against concurrent writers until the transaction ends.
async fn patient_exists<'e>(
    executor: impl PgExecutor<'e>,
    clinic: ClinicId,
    id: PatientId,
    lock: Lock,
) -> Result<bool, StoreError> {
    let sql = match lock {
        Lock::None => "SELECT TRUE FROM patients WHERE id = $1 AND clinic_id = $2",
        Lock::NoKeyUpdate => "SELECT TRUE FROM patients WHERE id = $1 AND clinic_id = $2 FOR NO KEY UPDATE",
        Lock::Update => "SELECT TRUE FROM patients WHERE id = $1 AND clinic_id = $2 FOR UPDATE",
    };
    let found: Option<bool> = sqlx::query_scalar(sql)
        .bind(uuid_text(id))
        .bind(uuid_text(clinic))
        .fetch_optional(executor)
        .await?;
    Ok(found.is_some())
}

/// The row lock a check takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Lock {
    None,
    /// Writers of the row's children and updates of the row wait; foreign-key checks do not.
    NoKeyUpdate,
    /// Everything that touches the row waits (a delete).
    Update,
}

/// Serialises creates with the same (clinic, request_id) until the transaction ends, across
/// replicas: the second sees the first's idempotency row.
async fn lock_request_id(
    tx: &mut Transaction<'static, Postgres>,
    clinic: ClinicId,
    request_id: Uuid,
) -> Result<(), StoreError> {
    sqlx::query("SELECT pg_advisory_xact_lock(hashtextextended($1, 0))")
        .bind(format!("{}/{}", uuid_text(clinic), uuid_text(request_id)))
        .execute(&mut **tx)
        .await?;
    Ok(())
}

/// Request ids are per clinic: another clinic's id never matches.
async fn fetch_idempotency_key<'e>(
    executor: impl PgExecutor<'e>,
    clinic: ClinicId,
    request_id: Uuid,
) -> Result<Option<IdempotentResult>, StoreError> {
    let row = sqlx::query(
        "SELECT kind, patient_id, version, recording_id, session_id FROM idempotency_keys \
         WHERE clinic_id = $1 AND request_id = $2",
    )
    .bind(uuid_text(clinic))
    .bind(uuid_text(request_id))
    .fetch_optional(executor)
    .await?;
    row.as_ref().map(idempotent_result_from_row).transpose()
}

async fn insert_idempotency_key<'e>(
    executor: impl PgExecutor<'e>,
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
         created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
    )
    .bind(uuid_text(clinic))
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

/// The write transaction of a create under a patient (the patient row locked), and what an
/// earlier create with the same `request_id` made (to replay); as the SQLite store's.
async fn begin_create_under_patient<T>(
    store: &PgStore,
    clinic: ClinicId,
    patient: PatientId,
    request_id: Option<Uuid>,
    pick: impl FnOnce(IdempotentResult) -> Option<(PatientId, T)>,
) -> Result<(Transaction<'static, Postgres>, Option<T>), StoreError> {
    let mut tx = store.begin_clinic(clinic).await?;
    if let Some(request_id) = request_id {
        lock_request_id(&mut tx, clinic, request_id).await?;
    }
    if !patient_exists(&mut *tx, clinic, patient, Lock::NoKeyUpdate).await? {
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

/// The audit row of a write, inside the write's own transaction.
async fn insert_audit<'e>(
    executor: impl PgExecutor<'e>,
    caller: &Caller,
    resource: &str,
    request_id: Option<Uuid>,
    now: Micros,
) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO audit_log (at, clinic_id, key_id, method, resource, request_id) VALUES ($1, $2, $3, $4, $5, $6)",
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

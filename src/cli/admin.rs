//! `handmodel admin ...`: clinics, API keys, the audit trail and backups, run against the
//! database (a SQLite file or a PostgreSQL URL of the owner role; safe while the server runs:
//! every change is one short transaction).

use std::path::{Path, PathBuf};

use clap::{Subcommand, ValueEnum};
use uuid::Uuid;

use super::error::CliError;
use crate::config::Database;
use crate::domain::{ApiKeyId, ApiKeyToken, ClinicId, Role};
use crate::store::postgres::PgStore;
use crate::store::sqlite::SqliteStore;
use crate::store::{ApiKeyRecord, NewApiKey, Store, StoreError, TenancyRepository};

#[derive(Debug, clap::Args)]
pub struct AdminArgs {
    /// The server's database (the server may be running): a SQLite file (a path or a `sqlite:`
    /// URL) or a PostgreSQL URL, of the owner role (docs/postgres.md).
    #[arg(long, env = "HANDMODEL_DATABASE", default_value = "./handmodel.db")]
    pub database: Database,
    #[command(subcommand)]
    pub command: AdminCommand,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KeyRole {
    /// Every RPC on the clinic's own data.
    ReadWrite,
    /// Reads and computations; writes answer PERMISSION_DENIED.
    ReadOnly,
}

#[derive(Debug, Subcommand)]
pub enum AdminCommand {
    /// Create a clinic; prints its id.
    CreateClinic {
        /// A label for operators (not shown to clinics).
        name: String,
    },
    /// List the clinics.
    ListClinics,
    /// Create an API key for a clinic. The key is shown once (or written to --out, mode 0600);
    /// only its SHA-256 digest is stored.
    CreateKey {
        /// The clinic's id.
        #[arg(long)]
        clinic: String,
        #[arg(long, value_enum, default_value = "read-write")]
        role: KeyRole,
        /// What the key is for (e.g. the client installation).
        #[arg(long, default_value = "")]
        label: String,
        /// Write the key to this new file (owner-only) instead of printing it.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// List API keys (never their secrets), of one clinic or all.
    ListKeys {
        #[arg(long)]
        clinic: Option<String>,
    },
    /// Revoke an API key (calls with it fail within the server's key cache time).
    RevokeKey {
        /// The key id (as list-keys shows it, or the middle part of the key).
        key_id: String,
    },
    /// Print the audit trail of writes, oldest first.
    Audit {
        #[arg(long)]
        clinic: Option<String>,
        /// Only entries after this sequence number.
        #[arg(long, default_value_t = 0)]
        after: i64,
        #[arg(long, default_value_t = 1000)]
        limit: u32,
    },
    /// Write a consistent copy of the SQLite database to OUT_PATH (VACUUM INTO; safe while the
    /// server runs). OUT_PATH must not exist and must not contain a single quote. PostgreSQL:
    /// use pg_dump (docs/postgres.md).
    Backup {
        /// The new backup file.
        out_path: PathBuf,
    },
}

/// The store's errors: an unknown clinic or key is the operator's input, the rest a failure.
impl From<StoreError> for CliError {
    fn from(e: StoreError) -> CliError {
        match e {
            StoreError::ClinicNotFound { .. } | StoreError::ApiKeyNotFound { .. } => CliError::Input(e.to_string()),
            StoreError::PatientNotFound { .. }
            | StoreError::ModelVersionNotFound { .. }
            | StoreError::NoModelForSide { .. }
            | StoreError::EtagMismatch { .. }
            | StoreError::RequestIdReused { .. }
            | StoreError::RecordingNotFound { .. }
            | StoreError::SessionNotFound { .. }
            | StoreError::SessionClosed { .. }
            | StoreError::SeqGap { .. }
            | StoreError::SampleTimeNotIncreasing { .. }
            | StoreError::SessionChanged { .. }
            | StoreError::Corrupt { .. }
            | StoreError::Encode { .. }
            | StoreError::Database { .. }
            | StoreError::Migration { .. } => CliError::Failure(e.to_string()),
        }
    }
}

fn parse_id(what: &str, text: &str) -> Result<Uuid, CliError> {
    Uuid::try_parse(text).map_err(|_| CliError::Input(format!("{what}: {text:?} is not a UUID")))
}

fn time(micros: i64) -> String {
    crate::api::convert::timestamp(micros).to_string()
}

fn key_line(k: &ApiKeyRecord) -> String {
    let revoked = k
        .revoked_at
        .map_or_else(|| "active".to_owned(), |t| format!("revoked {}", time(t)));
    format!(
        "{}  clinic {}  {}  created {}  {}  {:?}\n",
        k.id,
        k.clinic,
        k.role.name(),
        time(k.created_at),
        revoked,
        k.label
    )
}

/// Writes `text` to a new file that only its owner can read.
fn write_new_secret_file(path: &Path, text: &str) -> std::io::Result<()> {
    use std::io::Write;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    let mut file = options.open(path)?;
    file.write_all(text.as_bytes())?;
    file.sync_all()
}

/// Runs one admin command; the text to print on success.
pub async fn run(args: &AdminArgs) -> Result<String, CliError> {
    if let AdminCommand::Backup { out_path } = &args.command {
        return match &args.database {
            Database::Sqlite(path) => backup(path, out_path).await,
            Database::Postgres(_) => Err(CliError::Input(
                "backup: on PostgreSQL use pg_dump -Fc (docs/postgres.md, backup and restore)".to_owned(),
            )),
        };
    }
    let store = match &args.database {
        Database::Sqlite(path) => SqliteStore::open(path).await.map(Store::Sqlite),
        Database::Postgres(url) => PgStore::connect(url.expose(), None).await.map(Store::Postgres),
    }
    .map_err(|e| CliError::Failure(format!("cannot open {}: {e}", args.database)))?;
    let out = run_on(&*store.repositories(), &args.command).await;
    store.close().await;
    out
}

async fn run_on(store: &dyn TenancyRepository, command: &AdminCommand) -> Result<String, CliError> {
    match command {
        AdminCommand::CreateClinic { name } => {
            if name.trim().is_empty() || name.len() > 200 {
                return Err(CliError::Input("name: 1-200 bytes, not blank".to_owned()));
            }
            let clinic = store.create_clinic(name).await?;
            Ok(format!("{}\n", clinic.id))
        }
        AdminCommand::ListClinics => {
            let clinics = store.list_clinics().await?;
            Ok(clinics
                .iter()
                .map(|c| format!("{}  created {}  {:?}\n", c.id, time(c.created_at), c.name))
                .collect())
        }
        AdminCommand::CreateKey {
            clinic,
            role,
            label,
            out,
        } => {
            let clinic = ClinicId::from_uuid(parse_id("--clinic", clinic)?);
            let token = ApiKeyToken::generate();
            let role = match role {
                KeyRole::ReadWrite => Role::ReadWrite,
                KeyRole::ReadOnly => Role::ReadOnly,
            };
            let key = NewApiKey {
                id: token.id,
                digest: token.digest(),
                role,
                label: label.clone(),
            };
            // The file first (when asked for), so a stored key is never one nobody has.
            if let Some(path) = out {
                write_new_secret_file(path, &format!("{}\n", token.reveal()))
                    .map_err(|e| CliError::Input(format!("--out {}: {e}", path.display())))?;
            }
            let stored = store.create_api_key(clinic, key).await;
            if stored.is_err()
                && let Some(path) = out
            {
                let _ = std::fs::remove_file(path);
            }
            let record = stored?;
            Ok(match out {
                Some(path) => format!("key {} ({}) written to {}\n", record.id, role.name(), path.display()),
                None => format!(
                    "key {} ({}); shown once, store it now:\n{}\n",
                    record.id,
                    role.name(),
                    token.reveal()
                ),
            })
        }
        AdminCommand::ListKeys { clinic } => {
            let clinic = clinic
                .as_deref()
                .map(|c| parse_id("--clinic", c).map(ClinicId::from_uuid))
                .transpose()?;
            Ok(store.list_api_keys(clinic).await?.iter().map(key_line).collect())
        }
        AdminCommand::RevokeKey { key_id } => {
            let id = ApiKeyId::from_uuid(parse_id("key_id", key_id)?);
            Ok(key_line(&store.revoke_api_key(id).await?))
        }
        AdminCommand::Audit { clinic, after, limit } => {
            let clinic = clinic
                .as_deref()
                .map(|c| parse_id("--clinic", c).map(ClinicId::from_uuid))
                .transpose()?;
            let rows = store.list_audit(clinic, *after, *limit).await?;
            Ok(rows
                .iter()
                .map(|a| {
                    format!(
                        "{}  {}  clinic {}  key {}  {}  {}  request_id {}\n",
                        a.seq,
                        time(a.at),
                        a.clinic,
                        a.key,
                        a.method,
                        a.resource,
                        a.request_id.map_or_else(|| "-".to_owned(), |r| r.to_string())
                    )
                })
                .collect())
        }
        AdminCommand::Backup { .. } => Err(CliError::Failure("backup is run by `run`".to_owned())),
    }
}

async fn backup(database: &Path, out_path: &Path) -> Result<String, CliError> {
    let report = crate::store::backup::backup_file(database, out_path)
        .await
        .map_err(|e| match e {
            // The backup's refusal of OUT_PATH is the operator's input; anything else a failure.
            StoreError::Database(sqlx::Error::InvalidArgument(msg)) => CliError::Input(msg),
            other @ (StoreError::PatientNotFound { .. }
            | StoreError::ModelVersionNotFound { .. }
            | StoreError::NoModelForSide { .. }
            | StoreError::EtagMismatch { .. }
            | StoreError::RequestIdReused { .. }
            | StoreError::RecordingNotFound { .. }
            | StoreError::SessionNotFound { .. }
            | StoreError::SessionClosed { .. }
            | StoreError::SeqGap { .. }
            | StoreError::SampleTimeNotIncreasing { .. }
            | StoreError::SessionChanged { .. }
            | StoreError::ClinicNotFound { .. }
            | StoreError::ApiKeyNotFound { .. }
            | StoreError::Corrupt { .. }
            | StoreError::Encode { .. }
            | StoreError::Database { .. }
            | StoreError::Migration { .. }) => {
                CliError::Failure(format!("backup of {} failed: {other}", database.display()))
            }
        })?;
    Ok(format!(
        "backup of {} written to {}: {} bytes in {:.3} s\n",
        database.display(),
        report.path.display(),
        report.bytes,
        report.duration.as_secs_f64()
    ))
}

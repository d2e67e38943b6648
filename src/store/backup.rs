//! Online backup of the SQLite database with `VACUUM INTO`.
//!
//! `VACUUM INTO` reads the whole database inside one read transaction, so the copy is a
//! consistent snapshot of the moment that transaction started: every write committed before it
//! is in the copy, none committed later is. In WAL mode the server's writers keep going while it
//! runs (readers never block the writer). The copy is compacted (free pages dropped) and is a
//! self-contained database file: no `-wal` or `-shm` files belong to it.
//!
//! Safety rules, checked before SQLite sees the path:
//! - the output must not exist (SQLite itself would also overwrite an *empty* file; we refuse
//!   any existing file, and SQLite refuses a non-empty one even if it appears in between);
//! - the path must be UTF-8 and contain no single quote and no NUL. Such paths are rejected
//!   rather than escaped, so that no quoting rule has to be right; the path is in addition
//!   bound as a parameter, never spliced into the SQL;
//! - the path is made absolute (canonical parent directory + file name), so a name starting
//!   with `file:` cannot be read as an SQLite URI filename.
//!
//! SQLite does not fsync the file it writes; [`backup`] does (file, then directory), so a
//! reported backup is on stable storage.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use sqlx::sqlite::{SqliteConnectOptions, SqlitePool, SqlitePoolOptions};

use super::StoreError;
use super::sqlite::BUSY_TIMEOUT;

/// What a finished backup wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BackupReport {
    /// The backup file (absolute).
    pub path: PathBuf,
    /// Size of the backup file.
    pub bytes: u64,
    /// Wall time of the copy, including the fsync.
    pub duration: Duration,
}

fn refused(msg: String) -> StoreError {
    StoreError::Database(sqlx::Error::InvalidArgument(format!("backup refused: {msg}")))
}

fn io(context: String, error: std::io::Error) -> StoreError {
    StoreError::Database(sqlx::Error::Io(std::io::Error::new(
        error.kind(),
        format!("{context}: {error}"),
    )))
}

/// Checks `out` (see the module documentation) and returns it as an absolute UTF-8 string.
fn output_path(out: &Path) -> Result<String, StoreError> {
    let shown = out.display();
    let Some(text) = out.to_str() else {
        return Err(refused(format!("output path {shown} is not valid UTF-8")));
    };
    if text.contains('\'') || text.contains('\0') {
        return Err(refused(format!(
            "output path {text:?} contains a single quote or NUL; such paths are rejected, not escaped"
        )));
    }
    // `symlink_metadata`: a dangling symlink also counts as existing.
    match std::fs::symlink_metadata(out) {
        Ok(_) => {
            return Err(refused(format!(
                "output file {text} already exists; remove it or choose another path"
            )));
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(format!("cannot check output path {text}"), e)),
    }
    let Some(name) = out.file_name() else {
        return Err(refused(format!("output path {text:?} does not name a file")));
    };
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let parent = std::fs::canonicalize(parent)
        .map_err(|e| io(format!("output directory {} is not usable", parent.display()), e))?;
    let absolute = parent.join(name);
    let Some(absolute) = absolute.to_str() else {
        return Err(refused(format!(
            "output path {} is not valid UTF-8",
            absolute.display()
        )));
    };
    if absolute.contains('\'') || absolute.contains('\0') {
        return Err(refused(format!(
            "output path {absolute:?} contains a single quote or NUL; such paths are rejected, not escaped"
        )));
    }
    Ok(absolute.to_owned())
}

/// Writes a consistent snapshot of the database behind `pool` to the new file `out` with
/// `VACUUM INTO`, while other connections keep reading and writing. Refuses an existing `out`
/// and paths with a single quote or NUL (`StoreError::Database(InvalidArgument)`).
pub async fn backup(pool: &SqlitePool, out: &Path) -> Result<BackupReport, StoreError> {
    let target = output_path(out)?;
    let started = Instant::now();
    // The path is bound (VACUUM INTO takes any string expression); it has been checked anyway.
    sqlx::query("VACUUM INTO ?1").bind(&target).execute(pool).await?;
    let path = PathBuf::from(&target);
    let sync_path = path.clone();
    let bytes = tokio::task::spawn_blocking(move || -> Result<u64, StoreError> {
        let file = std::fs::File::open(&sync_path).map_err(|e| io(format!("cannot open backup {target}"), e))?;
        file.sync_all()
            .map_err(|e| io(format!("cannot fsync backup {target}"), e))?;
        let bytes = file
            .metadata()
            .map_err(|e| io(format!("cannot stat backup {target}"), e))?
            .len();
        // The directory entry too (best effort: not every platform can open a directory).
        if let Some(dir) = sync_path.parent()
            && let Ok(dir) = std::fs::File::open(dir)
        {
            let _ = dir.sync_all();
        }
        Ok(bytes)
    })
    .await
    .map_err(|e| {
        io(
            "backup fsync task failed".to_owned(),
            std::io::Error::other(e.to_string()),
        )
    })??;
    Ok(BackupReport {
        path,
        bytes,
        duration: started.elapsed(),
    })
}

/// [`backup`] of the database file `db` through its own read-only connection (for the CLI, next
/// to a running server). Fails when `db` does not exist; never creates or migrates it.
pub async fn backup_file(db: &Path, out: &Path) -> Result<BackupReport, StoreError> {
    // Check the output before touching the database, so a refusal is cheap and clear.
    output_path(out)?;
    if !db.is_file() {
        return Err(refused(format!(
            "database {} does not exist or is not a file",
            db.display()
        )));
    }
    let connect = SqliteConnectOptions::new()
        .filename(db)
        .read_only(true)
        .busy_timeout(BUSY_TIMEOUT);
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(connect)
        .await?;
    let report = backup(&pool, out).await;
    pool.close().await;
    report
}

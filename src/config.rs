//! Server configuration: command-line flags of `serve`, each also settable by environment.

use std::fmt;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::str::FromStr;
use std::time::Duration;

use clap::{Args, ValueEnum};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// Address to listen on (port 0 picks a free port).
    #[arg(long, env = "HANDMODEL_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// The database: a SQLite file (a path or a `sqlite:` URL; created and migrated on first
    /// start) or a PostgreSQL server (`postgres://user:password@host/db`; migrated at start under
    /// the migration lock, so several replicas may start at once; needs --key-file).
    #[arg(long, env = "HANDMODEL_DATABASE", default_value = "./handmodel.db")]
    pub database: Database,
    /// PostgreSQL only: the URL of the role that owns the schema (runs the migrations, creates the
    /// first clinic, looks up API keys and server secrets). Default: --database. The service's
    /// own queries always use --database, whose role row-level security applies to
    /// (docs/postgres.md).
    #[arg(long, env = "HANDMODEL_DATABASE_OWNER")]
    pub database_owner: Option<PostgresUrl>,
    /// Log format.
    #[arg(long, env = "HANDMODEL_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// Log level or filter (tracing EnvFilter syntax, e.g. "info" or "handmodel=debug").
    #[arg(long, env = "HANDMODEL_LOG", default_value = "info")]
    pub log_level: String,
    /// Largest request message accepted, bytes (larger ones get RESOURCE_EXHAUSTED).
    #[arg(long, env = "HANDMODEL_MAX_MESSAGE_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// Most items in one batch request.
    #[arg(long, env = "HANDMODEL_MAX_BATCH", default_value_t = 100_000)]
    pub max_batch: usize,
    /// Most samples in one workspace request.
    #[arg(long, env = "HANDMODEL_MAX_WORKSPACE_SAMPLES", default_value_t = 2_000_000)]
    pub max_workspace_samples: usize,
    /// Most samples in one chunk of a calibration upload or a session.
    #[arg(long, env = "HANDMODEL_MAX_SAMPLES_PER_CHUNK", default_value_t = 10_000)]
    pub max_samples_per_chunk: usize,
    /// Most samples in one calibration recording.
    #[arg(long, env = "HANDMODEL_MAX_RECORDING_SAMPLES", default_value_t = 200_000)]
    pub max_recording_samples: usize,
    /// Most closed sessions one progress query or chart may cover; a query over more is refused
    /// (RESOURCE_EXHAUSTED), never cut silently.
    #[arg(
        long,
        env = "HANDMODEL_MAX_PROGRESS_SESSIONS",
        default_value_t = 10_000,
        value_parser = clap::value_parser!(u32).range(1..)
    )]
    pub max_progress_sessions: u32,
    /// Loaded models kept in memory.
    #[arg(long, env = "HANDMODEL_MODEL_CACHE", default_value_t = 10_000)]
    pub model_cache: usize,
    /// Seconds in-flight calls get to finish after SIGINT/SIGTERM.
    #[arg(long, env = "HANDMODEL_SHUTDOWN_GRACE_S", default_value_t = 10)]
    pub shutdown_grace_s: u64,
    /// File the first start writes the first clinic's API key to (owner-only, 0600).
    /// Default: the database path with `.key` appended; required with PostgreSQL.
    #[arg(long, env = "HANDMODEL_KEY_FILE")]
    pub key_file: Option<PathBuf>,
    /// Milliseconds a looked-up API key is trusted before it is read again; a revocation takes
    /// effect within this time.
    #[arg(long, env = "HANDMODEL_KEY_CACHE_TTL_MS", default_value_t = 2_000)]
    pub key_cache_ttl_ms: u64,
    /// Sustained requests per second per API key (0: no limit).
    #[arg(long, env = "HANDMODEL_RATE_LIMIT", default_value_t = 1_000)]
    pub rate_limit_per_key: u32,
    /// Requests an API key may make in a burst above the sustained rate.
    #[arg(long, env = "HANDMODEL_RATE_BURST", default_value_t = 2_000)]
    pub rate_limit_burst: u32,
    /// Longest time a call may take, seconds, whatever the client's deadline (0: the client's only).
    #[arg(long, env = "HANDMODEL_REQUEST_TIMEOUT_S", default_value_t = 300)]
    pub request_timeout_s: u64,
    /// Streaming calls one clinic may have open at once.
    #[arg(long, env = "HANDMODEL_MAX_STREAMS_PER_CLINIC", default_value_t = 8)]
    pub max_streams_per_clinic: usize,
    /// Seconds a client stream (session ingest, recording upload) may go without a message, and a
    /// streaming answer (batch results, acks, session samples) may wait for the client to read,
    /// before the call ends with DEADLINE_EXCEEDED and frees its stream slot (0: no limit).
    #[arg(long, env = "HANDMODEL_STREAM_IDLE_TIMEOUT_S", default_value_t = 60)]
    pub stream_idle_timeout_s: u64,
    /// Seconds between HTTP/2 keepalive pings on each connection (0: no pings). Off by default:
    /// with pings every 30 s the unary FK throughput ratio of scripts/fkratio.sh was about 0.05
    /// lower (README, streams), and the idle limit, the deadlines and TCP keepalive already end a
    /// vanished client's calls.
    #[arg(long, env = "HANDMODEL_HTTP2_KEEPALIVE_INTERVAL_S", default_value_t = 0)]
    pub http2_keepalive_interval_s: u64,
    /// Seconds a keepalive ping may go unanswered before the connection and its calls are closed.
    #[arg(
        long,
        env = "HANDMODEL_HTTP2_KEEPALIVE_TIMEOUT_S",
        default_value_t = 20,
        value_parser = clap::value_parser!(u64).range(1..)
    )]
    pub http2_keepalive_timeout_s: u64,
    /// Seconds an accepted TCP connection may be silent before the OS starts keepalive probes
    /// (0: no TCP keepalive).
    #[arg(long, env = "HANDMODEL_TCP_KEEPALIVE_S", default_value_t = 60)]
    pub tcp_keepalive_s: u64,
    /// `synchronous = FULL`: every acknowledged write is fsynced, so it survives a power loss or an
    /// OS crash too (the default, NORMAL, survives a crash of the server process).
    #[arg(long, env = "HANDMODEL_SYNCHRONOUS_FULL")]
    pub synchronous_full: bool,
    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, env = "HANDMODEL_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "HANDMODEL_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate(s): require client certificates signed by it (mutual TLS).
    #[arg(long, env = "HANDMODEL_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
}

/// A setting in seconds where 0 means "no limit".
pub fn optional_seconds(seconds: u64) -> Option<Duration> {
    (seconds > 0).then(|| Duration::from_secs(seconds))
}

impl ServeConfig {
    /// Defaults for tests: port 0 on loopback and the given database.
    pub fn for_tests(database: PathBuf) -> ServeConfig {
        ServeConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            database: Database::Sqlite(database),
            database_owner: None,
            log_format: LogFormat::Text,
            log_level: "warn".to_owned(),
            max_message_bytes: 16 * 1024 * 1024,
            max_batch: 100_000,
            max_workspace_samples: 2_000_000,
            max_samples_per_chunk: 10_000,
            max_recording_samples: 200_000,
            max_progress_sessions: 10_000,
            model_cache: 10_000,
            shutdown_grace_s: 10,
            key_file: None,
            // Tests revoke keys and expect the next call to fail.
            key_cache_ttl_ms: 0,
            rate_limit_per_key: 0,
            rate_limit_burst: 2_000,
            request_timeout_s: 300,
            max_streams_per_clinic: 8,
            stream_idle_timeout_s: 60,
            http2_keepalive_interval_s: 0,
            http2_keepalive_timeout_s: 20,
            tcp_keepalive_s: 60,
            synchronous_full: false,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
        }
    }

    /// Where the first start writes the first API key: --key-file, or beside a SQLite file (the
    /// database path with `.key` appended). PostgreSQL needs --key-file ([`Self::requires_key_file`]);
    /// without it this is an empty path, which the start refuses before using it.
    pub fn key_file_path(&self) -> PathBuf {
        match (&self.key_file, &self.database) {
            (Some(path), Database::Sqlite(_) | Database::Postgres(_)) => path.clone(),
            (None, Database::Sqlite(database)) => {
                let mut path = database.clone().into_os_string();
                path.push(".key");
                PathBuf::from(path)
            }
            (None, Database::Postgres(_)) => PathBuf::new(),
        }
    }

    /// True when the start must refuse: a PostgreSQL database without --key-file (replicas have
    /// no database file to put the key beside).
    pub fn requires_key_file(&self) -> bool {
        matches!(self.database, Database::Postgres(_)) && self.key_file.is_none()
    }
}

/// Where the data lives, parsed once from `--database`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Database {
    /// A SQLite file (a plain path, or `sqlite:PATH` / `sqlite://PATH`).
    Sqlite(PathBuf),
    /// A PostgreSQL server.
    Postgres(PostgresUrl),
}

/// A `postgres://` or `postgresql://` URL. Its password never appears in `Debug` or `Display`.
#[derive(Clone, PartialEq, Eq)]
pub struct PostgresUrl(String);

impl PostgresUrl {
    /// The URL as given (with its password), for the connection only.
    pub fn expose(&self) -> &str {
        &self.0
    }

    /// The URL with its password replaced by `***`.
    pub fn redacted(&self) -> String {
        let Some((scheme, rest)) = self.0.split_once("://") else {
            return self.0.clone();
        };
        // userinfo ends at the last '@' before the first '/' of the path.
        let authority_end = rest.find('/').unwrap_or(rest.len());
        let (authority, path) = rest.split_at(authority_end);
        match authority.rsplit_once('@') {
            Some((userinfo, host)) => match userinfo.split_once(':') {
                Some((user, _password)) => format!("{scheme}://{user}:***@{host}{path}"),
                None => format!("{scheme}://{userinfo}@{host}{path}"),
            },
            None => self.0.clone(),
        }
    }
}

impl fmt::Debug for PostgresUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("PostgresUrl").field(&self.redacted()).finish()
    }
}

impl fmt::Display for PostgresUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.redacted())
    }
}

/// A `--database` value that is not a usable path or URL.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DatabaseParseError {
    #[error("--database: empty")]
    Empty,
    #[error("--database: {0:?} has no path after 'sqlite:'")]
    EmptySqlitePath(String),
    #[error("--database: {0:?}: query parameters of a sqlite: URL are not supported (the server sets its own)")]
    SqliteParameters(String),
    #[error("--database: {url} is not a PostgreSQL URL: {reason}")]
    Postgres { url: String, reason: String },
}

impl FromStr for PostgresUrl {
    type Err = DatabaseParseError;

    fn from_str(text: &str) -> Result<PostgresUrl, DatabaseParseError> {
        let url = PostgresUrl(text.to_owned());
        if !(text.starts_with("postgres://") || text.starts_with("postgresql://")) {
            return Err(DatabaseParseError::Postgres {
                url: url.redacted(),
                reason: "it does not start with postgres:// or postgresql://".to_owned(),
            });
        }
        // Checked once here, so that a typo fails at the command line, not at the first query.
        sqlx::postgres::PgConnectOptions::from_str(text).map_err(|e| DatabaseParseError::Postgres {
            url: url.redacted(),
            reason: e.to_string(),
        })?;
        Ok(url)
    }
}

impl FromStr for Database {
    type Err = DatabaseParseError;

    fn from_str(text: &str) -> Result<Database, DatabaseParseError> {
        if text.is_empty() {
            return Err(DatabaseParseError::Empty);
        }
        if text.starts_with("postgres://") || text.starts_with("postgresql://") {
            return text.parse().map(Database::Postgres);
        }
        if let Some(rest) = text.strip_prefix("sqlite:") {
            let path = rest.strip_prefix("//").unwrap_or(rest);
            if path.is_empty() {
                return Err(DatabaseParseError::EmptySqlitePath(text.to_owned()));
            }
            if path.contains('?') {
                return Err(DatabaseParseError::SqliteParameters(text.to_owned()));
            }
            return Ok(Database::Sqlite(PathBuf::from(path)));
        }
        Ok(Database::Sqlite(PathBuf::from(text)))
    }
}

impl fmt::Display for Database {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Database::Sqlite(path) => write!(f, "{}", path.display()),
            Database::Postgres(url) => write!(f, "{url}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeConfig,
    }

    fn parse(args: &[&str]) -> Result<ServeConfig, clap::Error> {
        use clap::Parser;
        Cli::try_parse_from(std::iter::once("handmodel").chain(args.iter().copied())).map(|c| c.serve)
    }

    #[test]
    fn stream_and_keepalive_limits_have_safe_defaults_and_a_ping_timeout_is_never_zero() {
        let c = parse(&[]).expect("defaults parse");
        assert_eq!(
            (
                c.stream_idle_timeout_s,
                c.http2_keepalive_interval_s,
                c.http2_keepalive_timeout_s,
                c.tcp_keepalive_s
            ),
            (60, 0, 20, 60)
        );
        let c = parse(&["--stream-idle-timeout-s", "0", "--http2-keepalive-interval-s", "0"]).expect("0 is off");
        assert_eq!((c.stream_idle_timeout_s, c.http2_keepalive_interval_s), (0, 0));
        // A zero ping timeout would drop every connection at its first ping.
        assert!(parse(&["--http2-keepalive-timeout-s", "0"]).is_err());
        assert_eq!(
            parse(&["--http2-keepalive-timeout-s", "5"])
                .map(|c| c.http2_keepalive_timeout_s)
                .ok(),
            Some(5)
        );
    }

    #[test]
    fn a_progress_query_covers_ten_thousand_sessions_by_default_and_never_none() {
        assert_eq!(parse(&[]).map(|c| c.max_progress_sessions).ok(), Some(10_000));
        assert_eq!(
            parse(&["--max-progress-sessions", "50"])
                .map(|c| c.max_progress_sessions)
                .ok(),
            Some(50)
        );
        // A limit of 0 would refuse every progress query.
        assert!(parse(&["--max-progress-sessions", "0"]).is_err());
    }

    #[test]
    fn database_is_a_path_a_sqlite_url_or_a_postgres_url() {
        let db = |args: &[&str]| parse(args).map(|c| c.database);
        assert_eq!(db(&[]).ok(), Some(Database::Sqlite(PathBuf::from("./handmodel.db"))));
        assert_eq!(
            db(&["--database", "/data/h.db"]).ok(),
            Some(Database::Sqlite(PathBuf::from("/data/h.db")))
        );
        assert_eq!(
            db(&["--database", "sqlite:rel/h.db"]).ok(),
            Some(Database::Sqlite(PathBuf::from("rel/h.db")))
        );
        assert_eq!(
            db(&["--database", "sqlite:///abs/h.db"]).ok(),
            Some(Database::Sqlite(PathBuf::from("/abs/h.db")))
        );
        assert!(db(&["--database", "sqlite:"]).is_err());
        assert!(db(&["--database", "sqlite:h.db?mode=ro"]).is_err());
        let pg = db(&["--database", "postgres://app:s3cret@db.example:5432/handmodel"]).expect("parses");
        let Database::Postgres(url) = &pg else {
            panic!("not postgres: {pg:?}");
        };
        assert_eq!(url.expose(), "postgres://app:s3cret@db.example:5432/handmodel");
        // The password is never printed.
        assert_eq!(pg.to_string(), "postgres://app:***@db.example:5432/handmodel");
        assert!(!format!("{pg:?}").contains("s3cret"));
        assert!(db(&["--database", "postgresql://h/db"]).is_ok());
        assert!(db(&["--database", "postgres://h:notaport/db"]).is_err());
        assert!(db(&["--database", ""]).is_err());
    }

    #[test]
    fn the_key_file_is_beside_a_sqlite_file_and_must_be_given_for_postgres() {
        let c = parse(&["--database", "/d/h.db"]).expect("parses");
        assert_eq!(
            (c.key_file_path(), c.requires_key_file()),
            (PathBuf::from("/d/h.db.key"), false)
        );
        let c = parse(&["--database", "postgres://h/db"]).expect("parses");
        assert!(c.requires_key_file());
        let c = parse(&["--database", "postgres://h/db", "--key-file", "/k"]).expect("parses");
        assert_eq!((c.key_file_path(), c.requires_key_file()), (PathBuf::from("/k"), false));
    }

    #[test]
    fn zero_seconds_is_no_limit() {
        assert_eq!(optional_seconds(0), None);
        assert_eq!(optional_seconds(1), Some(Duration::from_secs(1)));
        assert_eq!(optional_seconds(60), Some(Duration::from_secs(60)));
    }
}

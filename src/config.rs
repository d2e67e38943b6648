//! Server configuration: command-line flags of `serve`, each also settable by environment.

use std::net::SocketAddr;
use std::path::PathBuf;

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
    /// SQLite database file; created and migrated on first start.
    #[arg(long, env = "HANDMODEL_DATABASE", default_value = "./handmodel.db")]
    pub database: PathBuf,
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
    /// Loaded models kept in memory.
    #[arg(long, env = "HANDMODEL_MODEL_CACHE", default_value_t = 10_000)]
    pub model_cache: usize,
    /// Seconds in-flight calls get to finish after SIGINT/SIGTERM.
    #[arg(long, env = "HANDMODEL_SHUTDOWN_GRACE_S", default_value_t = 10)]
    pub shutdown_grace_s: u64,
}

impl ServeConfig {
    /// Defaults for tests: port 0 on loopback and the given database.
    pub fn for_tests(database: PathBuf) -> ServeConfig {
        ServeConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            database,
            log_format: LogFormat::Text,
            log_level: "warn".to_owned(),
            max_message_bytes: 16 * 1024 * 1024,
            max_batch: 100_000,
            max_workspace_samples: 2_000_000,
            model_cache: 10_000,
            shutdown_grace_s: 10,
        }
    }
}

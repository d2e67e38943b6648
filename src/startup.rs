//! Wiring: open the store, build the services, bind, serve until shutdown.

use std::future::Future;
use std::net::SocketAddr;
use std::num::NonZeroU32;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::{Certificate, Identity, Server, ServerTlsConfig};

use crate::api::auth::{AuthLayer, AuthSettings, Authenticator};
use crate::api::calibration::Calibration;
use crate::api::clinic::Clinics;
use crate::api::kinematics::Kinematics;
use crate::api::models::Models;
use crate::api::page_token::PageTokens;
use crate::api::patients::Patients;
use crate::api::sessions::Sessions;
use crate::api::streams::StreamSlots;
use crate::api::{AppState, Limits};
use crate::config::{Database, ServeConfig, optional_seconds};
use crate::domain::{ApiKeyToken, Role};
use crate::proto;
use crate::proto::calibration_service_server::CalibrationServiceServer;
use crate::proto::clinic_service_server::ClinicServiceServer;
use crate::proto::kinematics_service_server::KinematicsServiceServer;
use crate::proto::model_service_server::ModelServiceServer;
use crate::proto::patient_service_server::PatientServiceServer;
use crate::proto::session_service_server::SessionServiceServer;
use crate::service::models::ModelService;
use crate::service::progress::MetricsCache;
use crate::store::postgres::PgStore;
use crate::store::sqlite::SqliteStore;
use crate::store::{NewApiKey, Store, StoreError, TenancyRepository};

#[derive(Debug, thiserror::Error)]
pub enum StartupError {
    #[error("store: {0}")]
    Store(#[from] StoreError),
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("server: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("cannot read {path}: {source}")]
    ReadFile { path: PathBuf, source: std::io::Error },
    #[error("cannot write the first API key to {path}: {source}")]
    KeyFile { path: PathBuf, source: std::io::Error },
    #[error("--key-file is required with a PostgreSQL --database (where the first start writes the first API key)")]
    KeyFileRequired,
    #[error("--database-owner is for a PostgreSQL --database only")]
    OwnerWithoutPostgres,
}

/// Writes the key to a file only its owner can read or write (mode 0600, also when the file
/// existed before with another mode).
fn write_key_file(path: &Path, key: &str) -> std::io::Result<()> {
    use std::io::Write;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        options.mode(0o600);
        let file = options.open(path)?;
        file.set_permissions(std::fs::Permissions::from_mode(0o600))?;
        drop(file);
    }
    let mut file = options.open(path)?;
    file.write_all(format!("{key}\n").as_bytes())?;
    file.sync_all()
}

/// The first clinic's read-write key, as stored.
fn first_key(token: &ApiKeyToken) -> NewApiKey {
    NewApiKey {
        id: token.id,
        digest: token.digest(),
        role: Role::ReadWrite,
        label: "first start".to_owned(),
    }
}

/// On a PostgreSQL database without API keys, creates the first clinic and its key under the
/// bootstrap lock and writes the key file while holding it: of replicas starting at once only
/// the one that creates the clinic writes a key file, and a key file that cannot be written
/// rolls the bootstrap back. Returns the file's path when it did.
async fn bootstrap_first_key_postgres(store: &PgStore, key_file: &Path) -> Result<Option<PathBuf>, StartupError> {
    if !store.list_api_keys(None).await?.is_empty() {
        return Ok(None);
    }
    let token = ApiKeyToken::generate();
    let written = std::sync::Mutex::new(None);
    let result = store
        .bootstrap_then("default", first_key(&token), || {
            let outcome = write_key_file(key_file, &token.reveal());
            let failed = outcome.is_err();
            if let Ok(mut slot) = written.lock() {
                *slot = Some(outcome);
            }
            if failed {
                Err(StoreError::Corrupt("the key file could not be written".to_owned()))
            } else {
                Ok(())
            }
        })
        .await;
    let file_outcome = written.into_inner().ok().flatten();
    match (result, file_outcome) {
        (Ok(Some(clinic)), _) => {
            tracing::info!(clinic = %clinic.id, key = %token.id, path = %key_file.display(),
                "first start: created the first clinic; its API key is in the key file");
            Ok(Some(key_file.to_owned()))
        }
        (Ok(None), _) => Ok(None), // another replica bootstrapped first; it wrote its key file
        (Err(_), Some(Err(source))) => Err(StartupError::KeyFile {
            path: key_file.to_owned(),
            source,
        }),
        (Err(e), written) => {
            // The commit failed after the file was written: its key is not stored.
            if matches!(written, Some(Ok(()))) {
                let _ = std::fs::remove_file(key_file);
            }
            Err(e.into())
        }
    }
}

/// On a database without API keys (the first start), creates the first clinic and its
/// read-write key, and writes the key to `key_file`. Returns the file's path when it did.
async fn bootstrap_first_key(store: &SqliteStore, key_file: &Path) -> Result<Option<PathBuf>, StartupError> {
    if !store.list_api_keys(None).await?.is_empty() {
        return Ok(None);
    }
    let token = ApiKeyToken::generate();
    // The file first: a key that reached the database but not the file would be lost.
    write_key_file(key_file, &token.reveal()).map_err(|source| StartupError::KeyFile {
        path: key_file.to_owned(),
        source,
    })?;
    match store.bootstrap("default", first_key(&token)).await? {
        Some(clinic) => {
            tracing::info!(clinic = %clinic.id, key = %token.id, path = %key_file.display(),
                "first start: created the first clinic; its API key is in the key file");
            Ok(Some(key_file.to_owned()))
        }
        None => Ok(None), // another process bootstrapped first; its key is the one stored
    }
}

fn read(path: &Path) -> Result<Vec<u8>, StartupError> {
    std::fs::read(path).map_err(|source| StartupError::ReadFile {
        path: path.to_owned(),
        source,
    })
}

/// The TLS settings of the configuration (`None`: plaintext).
fn tls_config(config: &ServeConfig) -> Result<Option<ServerTlsConfig>, StartupError> {
    let (Some(cert), Some(key)) = (&config.tls_cert, &config.tls_key) else {
        return Ok(None);
    };
    let mut tls = ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?));
    if let Some(ca) = &config.tls_client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read(ca)?));
    }
    Ok(Some(tls))
}

/// A bound, ready server: its address, and the future that serves until `shutdown` resolves.
pub struct Application {
    pub addr: SocketAddr,
    pub store: Store,
    /// Where this start wrote the first API key (first start only).
    pub first_key_file: Option<PathBuf>,
    listener: TcpListener,
    state: Arc<AppState>,
    auth: Arc<Authenticator>,
    tls: Option<ServerTlsConfig>,
    config: ServeConfig,
    /// With PostgreSQL: evicts what other replicas deleted (ends with the application).
    deletions: Option<DeletionTask>,
}

/// The task of [`evict_deletions`], aborted when dropped.
struct DeletionTask(Option<tokio::task::JoinHandle<()>>);

impl DeletionTask {
    /// Aborts the task and waits until it is gone (and its connection back in the pool).
    async fn stop(mut self) {
        if let Some(handle) = self.0.take() {
            handle.abort();
            let _ = handle.await;
        }
    }
}

impl Drop for DeletionTask {
    fn drop(&mut self) {
        if let Some(handle) = &self.0 {
            handle.abort();
        }
    }
}

/// Drops from this replica's caches what any replica deleted (docs/postgres.md, "Caches"). A
/// cached model is also checked against the store on every hit and progress lists its sessions
/// from the store, so this bounds memory, not correctness: a deletion whose notification was
/// lost (the listening connection dropped) empties both caches instead.
async fn evict_deletions(mut listener: crate::store::postgres::DeletionListener, state: Arc<AppState>) {
    use crate::store::postgres::Deletion;
    loop {
        match listener.next().await {
            Ok(Deletion::Patient(patient)) => {
                state.model_service.forget_patient(patient);
                state.metrics.forget_patient(patient);
            }
            Ok(Deletion::Session { patient, session }) => state.metrics.forget_session(patient, session),
            Ok(Deletion::Unknown) => {
                tracing::warn!("deletion notifications may have been missed: emptying the model and metrics caches");
                state.model_service.forget_all();
                state.metrics.forget_all();
            }
            Err(e) => {
                tracing::warn!(error = %e, "listening for deletions failed: emptying the caches, retrying in 1 s");
                state.model_service.forget_all();
                state.metrics.forget_all();
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

impl Application {
    /// Opens (creating and migrating) the database and binds the listener.
    pub async fn build(config: ServeConfig) -> Result<Application, StartupError> {
        let tls = tls_config(&config)?;
        if config.requires_key_file() {
            return Err(StartupError::KeyFileRequired);
        }
        let key_file = config.key_file_path();
        let (store, first_key_file) = match &config.database {
            Database::Sqlite(path) => {
                if config.database_owner.is_some() {
                    return Err(StartupError::OwnerWithoutPostgres);
                }
                let options = crate::store::sqlite::StoreOptions {
                    synchronous_full: config.synchronous_full,
                    ..Default::default()
                };
                let store = SqliteStore::open_with(path, options).await?;
                let first = bootstrap_first_key(&store, &key_file).await?;
                (Store::Sqlite(store), first)
            }
            Database::Postgres(url) => {
                let owner = config.database_owner.as_ref().map(|o| o.expose());
                let store = PgStore::connect(url.expose(), owner).await?;
                let first = bootstrap_first_key_postgres(&store, &key_file).await?;
                (Store::Postgres(store), first)
            }
        };
        let store_arc = store.repositories();
        let key = store_arc.secret("page_tokens").await?;
        let auth = Arc::new(Authenticator::new(
            store_arc.clone() as Arc<dyn TenancyRepository>,
            AuthSettings {
                key_cache_ttl: Duration::from_millis(config.key_cache_ttl_ms),
                rate_per_key: NonZeroU32::new(config.rate_limit_per_key),
                rate_burst: NonZeroU32::new(config.rate_limit_burst).unwrap_or(NonZeroU32::MIN),
                request_timeout: optional_seconds(config.request_timeout_s),
            },
        ));
        let state = Arc::new(AppState {
            patients: store_arc.clone(),
            recordings: store_arc.clone(),
            sessions: store_arc.clone(),
            model_service: match &store {
                Store::Sqlite(_) => ModelService::new(store_arc, config.model_cache),
                // Other replicas write this store: a cached model is checked before it is served.
                Store::Postgres(_) => ModelService::new(store_arc, config.model_cache).checking_cache_hits(),
            },
            metrics: MetricsCache::default(),
            tokens: PageTokens::new(key),
            limits: Limits {
                max_batch: config.max_batch,
                max_workspace_samples: config.max_workspace_samples,
                max_samples_per_chunk: config.max_samples_per_chunk,
                max_recording_samples: config.max_recording_samples,
                stream_idle_timeout: optional_seconds(config.stream_idle_timeout_s),
                max_message_bytes: config.max_message_bytes,
                max_progress_sessions: config.max_progress_sessions,
                ..Limits::default()
            },
            streams: StreamSlots::new(config.max_streams_per_clinic),
        });
        let deletions = match &store {
            Store::Sqlite(_) => None,
            Store::Postgres(pg) => Some(DeletionTask(Some(tokio::spawn(evict_deletions(
                pg.listen_deletions().await?,
                state.clone(),
            ))))),
        };
        let listener = TcpListener::bind(config.listen)
            .await
            .map_err(|source| StartupError::Bind {
                addr: config.listen,
                source,
            })?;
        let addr = listener.local_addr().map_err(|source| StartupError::Bind {
            addr: config.listen,
            source,
        })?;
        Ok(Application {
            addr,
            store,
            first_key_file,
            listener,
            state,
            auth,
            tls,
            config,
            deletions,
        })
    }

    /// Serves until `shutdown` resolves, then stops accepting and lets in-flight calls and the
    /// workers of streaming calls finish (up to the configured grace period), then closes the
    /// store.
    pub async fn run_until(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<(), StartupError> {
        let max = self.config.max_message_bytes;
        let (health_reporter, health_service) = tonic_health::server::health_reporter();
        health_reporter.set_serving::<PatientServiceServer<Patients>>().await;
        health_reporter.set_serving::<ModelServiceServer<Models>>().await;
        health_reporter
            .set_serving::<KinematicsServiceServer<Kinematics>>()
            .await;
        health_reporter
            .set_serving::<CalibrationServiceServer<Calibration>>()
            .await;
        health_reporter.set_serving::<SessionServiceServer<Sessions>>().await;
        health_reporter.set_serving::<ClinicServiceServer<Clinics>>().await;
        let reflection_v1 = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()?;
        let reflection_v1alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1alpha()?;
        let state = self.state;
        let streams = state.streams.clone();
        let store = self.store;
        let deletions = self.deletions;
        let patients = PatientServiceServer::new(Patients { state: state.clone() }).max_decoding_message_size(max);
        let models = ModelServiceServer::new(Models { state: state.clone() }).max_decoding_message_size(max);
        let calibration =
            CalibrationServiceServer::new(Calibration { state: state.clone() }).max_decoding_message_size(max);
        let sessions = SessionServiceServer::new(Sessions { state: state.clone() })
            .max_decoding_message_size(max)
            .max_encoding_message_size(max);
        let clinics = ClinicServiceServer::new(Clinics {
            limits: server_limits(&self.config),
        });
        let kinematics = KinematicsServiceServer::new(Kinematics { state })
            .max_decoding_message_size(max)
            .max_encoding_message_size(max);
        let grace = Duration::from_secs(self.config.shutdown_grace_s);
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        // Keepalive pings find connections whose peer vanished without a FIN or RST (a glove whose
        // Wi-Fi died): an unanswered ping closes the connection, which ends its calls and frees
        // their stream slots.
        let mut builder = Server::builder()
            .http2_keepalive_interval(optional_seconds(self.config.http2_keepalive_interval_s))
            .http2_keepalive_timeout(Some(Duration::from_secs(self.config.http2_keepalive_timeout_s)));
        if let Some(tls) = self.tls {
            builder = builder.tls_config(tls)?;
        }
        let server = builder
            .layer(crate::api::oversize::OversizeLayer)
            .layer(AuthLayer::new(self.auth))
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(patients)
            .add_service(models)
            .add_service(kinematics)
            .add_service(calibration)
            .add_service(sessions)
            .add_service(clinics)
            .serve_with_incoming_shutdown(
                crate::net::incoming(self.listener, optional_seconds(self.config.tcp_keepalive_s)),
                async move {
                    shutdown.await;
                    tracing::info!("shutting down: finishing in-flight calls");
                    let _ = stop_tx.send(());
                },
            );
        // In-flight calls, then the workers of streaming calls whose client has gone (an ingest
        // may still be committing chunks it received): only then is the store closed.
        let drained = async {
            server.await?;
            streams.all_closed().await;
            Ok::<(), StartupError>(())
        };
        tokio::select! {
            r = drained => r?,
            _ = async {
                let _ = stop_rx.await;
                tokio::time::sleep(grace).await;
            } => tracing::warn!("grace period over; stopping with calls in flight"),
        }
        // The listener holds a connection of the store's pool: it goes first (closing a pool
        // waits for its connections to come back).
        if let Some(task) = deletions {
            task.stop().await;
        }
        // Closing the pool checkpoints the WAL into the database file, so a stopped server
        // leaves one self-contained file behind.
        store.close().await;
        Ok(())
    }
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// The limits `ClinicService.GetCaller` reports, as configured (a count too large for the wire's
/// u32 is reported as u32::MAX).
fn server_limits(config: &ServeConfig) -> crate::proto::ServerLimits {
    let count = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
    let seconds = |s: u64| u32::try_from(s).unwrap_or(u32::MAX);
    let rate = config.rate_limit_per_key;
    crate::proto::ServerLimits {
        rate_limit_per_s: rate,
        // The burst applies only with a rate limit.
        rate_limit_burst: if rate == 0 { 0 } else { config.rate_limit_burst.max(1) },
        max_streams_per_clinic: count(config.max_streams_per_clinic),
        max_message_bytes: config.max_message_bytes as u64,
        max_batch: count(config.max_batch),
        max_samples_per_chunk: count(config.max_samples_per_chunk),
        max_recording_samples: count(config.max_recording_samples),
        max_progress_sessions: config.max_progress_sessions,
        request_timeout_s: seconds(config.request_timeout_s),
        stream_idle_timeout_s: seconds(config.stream_idle_timeout_s),
    }
}

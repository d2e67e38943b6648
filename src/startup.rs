//! Wiring: open the store, build the services, bind, serve until shutdown.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::Server;

use crate::api::cache::ModelCache;
use crate::api::kinematics::Kinematics;
use crate::api::models::Models;
use crate::api::page_token::PageTokens;
use crate::api::patients::Patients;
use crate::api::{AppState, Limits};
use crate::config::ServeConfig;
use crate::proto;
use crate::proto::kinematics_service_server::KinematicsServiceServer;
use crate::proto::model_service_server::ModelServiceServer;
use crate::proto::patient_service_server::PatientServiceServer;
use crate::store::sqlite::SqliteStore;
use crate::store::{SecretRepository, StoreError};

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
}

/// A bound, ready server: its address, and the future that serves until `shutdown` resolves.
pub struct Application {
    pub addr: SocketAddr,
    pub store: SqliteStore,
    listener: TcpListener,
    state: Arc<AppState>,
    config: ServeConfig,
}

impl Application {
    /// Opens (creating and migrating) the database and binds the listener.
    pub async fn build(config: ServeConfig) -> Result<Application, StartupError> {
        let store = SqliteStore::open(&config.database).await?;
        let key = store.secret("page_tokens").await?;
        let store_arc = Arc::new(store.clone());
        let state = Arc::new(AppState {
            patients: store_arc.clone(),
            models: store_arc,
            cache: ModelCache::new(config.model_cache),
            tokens: PageTokens::new(key),
            limits: Limits {
                max_batch: config.max_batch,
                max_workspace_samples: config.max_workspace_samples,
                ..Limits::default()
            },
        });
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
            listener,
            state,
            config,
        })
    }

    /// Serves until `shutdown` resolves, then stops accepting and lets in-flight calls finish
    /// (up to the configured grace period).
    pub async fn run_until(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<(), StartupError> {
        let max = self.config.max_message_bytes;
        let (health_reporter, health_service) = tonic_health::server::health_reporter();
        health_reporter.set_serving::<PatientServiceServer<Patients>>().await;
        health_reporter.set_serving::<ModelServiceServer<Models>>().await;
        health_reporter
            .set_serving::<KinematicsServiceServer<Kinematics>>()
            .await;
        let reflection_v1 = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()?;
        let reflection_v1alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1alpha()?;
        let state = self.state;
        let store = self.store;
        let patients = PatientServiceServer::new(Patients { state: state.clone() }).max_decoding_message_size(max);
        let models = ModelServiceServer::new(Models { state: state.clone() }).max_decoding_message_size(max);
        let kinematics = KinematicsServiceServer::new(Kinematics { state })
            .max_decoding_message_size(max)
            .max_encoding_message_size(max);
        let grace = Duration::from_secs(self.config.shutdown_grace_s);
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = Server::builder()
            .layer(crate::api::oversize::OversizeLayer)
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(patients)
            .add_service(models)
            .add_service(kinematics)
            .serve_with_incoming_shutdown(crate::net::incoming(self.listener), async move {
                shutdown.await;
                tracing::info!("shutting down: finishing in-flight calls");
                let _ = stop_tx.send(());
            });
        tokio::pin!(server);
        tokio::select! {
            r = &mut server => r?,
            _ = async {
                let _ = stop_rx.await;
                tokio::time::sleep(grace).await;
            } => tracing::warn!("grace period over; stopping with calls in flight"),
        }
        // Closing the pool checkpoints the WAL into the database file, so a stopped server
        // leaves one self-contained file behind.
        store.pool().close().await;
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

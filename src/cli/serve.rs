//! `serve` runs the gRPC service; `health` asks a running one (for container health checks).

use std::path::PathBuf;
use std::process::ExitCode;

use tonic::transport::{Certificate, ClientTlsConfig, Identity};
use tonic_health::pb::health_check_response::ServingStatus;

use crate::config::ServeConfig;
use crate::startup::{Application, shutdown_signal};

#[derive(Debug, clap::Args)]
pub struct HealthArgs {
    /// Server address.
    #[arg(long, env = "HANDMODEL_LISTEN", default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// Service to ask about (empty: the server as a whole).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Seconds to wait for an answer.
    #[arg(long, default_value_t = 3)]
    pub timeout_s: u64,
    /// PEM CA certificate: ask over TLS, trusting this CA (for a server run with --tls-cert).
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// Server name to check in its certificate.
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_DOMAIN", default_value = "localhost")]
    pub tls_domain: String,
    /// PEM client certificate and key (for a server that requires client certificates).
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_CLIENT_CERT", requires = "tls_client_key")]
    pub tls_client_cert: Option<PathBuf>,
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_CLIENT_KEY", requires = "tls_client_cert")]
    pub tls_client_key: Option<PathBuf>,
}

/// Runs the service until SIGINT/SIGTERM.
pub fn serve(config: ServeConfig) -> ExitCode {
    crate::telemetry::init(config.log_format, &config.log_level);
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return ExitCode::from(1);
        }
    };
    let result = runtime.block_on(async {
        let app = Application::build(config.clone()).await?;
        if let Some(path) = &app.first_key_file {
            // The path only, never the key.
            println!("first start: the first clinic's API key is in {}", path.display());
        }
        tracing::info!(addr = %app.addr, database = %config.database, "serving handmodel.v1");
        app.run_until(shutdown_signal()).await
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

/// The TLS settings of `health`, if it asks over TLS.
fn health_tls(args: &HealthArgs) -> Result<Option<ClientTlsConfig>, String> {
    let Some(ca) = &args.tls_ca else {
        return Ok(None);
    };
    let read = |p: &PathBuf| std::fs::read(p).map_err(|e| format!("cannot read {}: {e}", p.display()));
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(read(ca)?))
        .domain_name(args.tls_domain.clone());
    if let (Some(cert), Some(key)) = (&args.tls_client_cert, &args.tls_client_key) {
        tls = tls.identity(Identity::from_pem(read(cert)?, read(key)?));
    }
    Ok(Some(tls))
}

/// One grpc.health.v1 Check: exit 0 and `SERVING`, or exit 1.
pub fn health(args: &HealthArgs) -> ExitCode {
    let runtime = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return ExitCode::from(1);
        }
    };
    // A listen address of 0.0.0.0 is asked on loopback.
    let addr = args.addr.replace("0.0.0.0", "127.0.0.1");
    let timeout = std::time::Duration::from_secs(args.timeout_s);
    let result = runtime.block_on(async {
        let tls = health_tls(args)?;
        let scheme = if tls.is_some() { "https" } else { "http" };
        let mut endpoint =
            tonic::transport::Endpoint::from_shared(format!("{scheme}://{addr}")).map_err(|e| e.to_string())?;
        if let Some(tls) = tls {
            endpoint = endpoint.tls_config(tls).map_err(|e| e.to_string())?;
        }
        let channel = endpoint
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .map_err(|e| e.to_string())?;
        let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
        let r = client
            .check(tonic_health::pb::HealthCheckRequest {
                service: args.service.clone(),
            })
            .await
            .map_err(|e| e.to_string())?;
        Ok::<i32, String>(r.into_inner().status)
    });
    match result {
        Ok(s) if s == ServingStatus::Serving as i32 => {
            println!("SERVING");
            ExitCode::SUCCESS
        }
        Ok(s) => {
            println!("NOT SERVING (status {s})");
            ExitCode::from(1)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

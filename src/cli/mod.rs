//! The `handmodel` command line: command-line access to the kinematics core (forward and inverse
//! kinematics, sampled workspaces) of the default hand model; `serve` runs the gRPC service,
//! `admin` manages clinics, API keys, the audit trail and backups, `chart` and `report` render a
//! patient's progress.
//!
//! Exit codes: 0 success, 1 an internal or I/O failure, 2 bad input (including clap's own usage
//! errors).

pub mod admin;
pub mod args;
pub mod chart;
pub mod error;
pub mod kinematics;
pub mod serve;
pub mod synth;

use std::io::Write as _;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub use error::CliError;

#[derive(Debug, Parser)]
#[command(
    name = "handmodel",
    version,
    about = "Personalised kinematic hand models (Bazina et al. 9-DOF model)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Forward kinematics: fingertip (and joint) positions in the hand frame.
    Fk(kinematics::FkArgs),
    /// Inverse kinematics: the coordinates that put one fingertip on a target.
    Ik(kinematics::IkArgs),
    /// Sampled reachable workspace of one finger point (seed paper, figure 6).
    Workspace(kinematics::WorkspaceArgs),
    /// Print a synthetic calibration recording (a known hinge axis, noisy sensors) as the JSON
    /// messages of CalibrationService/UploadRecording, one per line, for grpcurl `-d @`.
    SynthRecording(synth::SynthRecordingArgs),
    /// Run the gRPC service (creates and migrates the database on first start).
    Serve(crate::config::ServeConfig),
    /// Ask a running server's grpc.health.v1 service; exit 0 when it is SERVING (for container
    /// health checks).
    Health(serve::HealthArgs),
    /// Administration against the database file: clinics, API keys, audit trail, backup.
    Admin(admin::AdminArgs),
    /// A patient's progress chart (SVG) from a running server or a database file.
    Chart(chart::ChartArgs),
    /// A patient's progress report (one self-contained HTML page for A4: chart, weekly trends,
    /// session table) from a running server or a database file.
    Report(chart::ReportArgs),
}

/// The single-threaded runtime of the commands that talk to a database or a server.
fn runtime() -> Result<tokio::runtime::Runtime, CliError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Failure(format!("cannot start the runtime: {e}")))
}

fn block_on<T>(work: impl Future<Output = Result<T, CliError>>) -> Result<T, CliError> {
    runtime()?.block_on(work)
}

/// Runs one command: its text on standard output, or `error: ...` on standard error; the exit
/// code.
pub fn run(cli: Cli) -> ExitCode {
    let result = match cli.command {
        Command::Fk(a) => kinematics::run_fk(&a),
        Command::Ik(a) => kinematics::run_ik(&a),
        Command::Workspace(a) => kinematics::run_workspace(&a),
        Command::SynthRecording(a) => synth::run(&a),
        Command::Serve(config) => return serve::serve(config),
        Command::Health(a) => return serve::health(&a),
        Command::Admin(a) => block_on(admin::run(&a)),
        Command::Chart(a) => block_on(chart::run(&a)),
        Command::Report(a) => block_on(chart::run_report(&a)),
    };
    match result {
        Ok(out) => {
            // A closed pipe (e.g. `| head`) is not an error worth reporting.
            let _ = std::io::stdout().lock().write_all(out.as_bytes());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            e.exit_code()
        }
    }
}

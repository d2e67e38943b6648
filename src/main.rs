//! `handmodel`: command-line access to the kinematics core (forward and inverse kinematics,
//! sampled workspaces) of the default hand model; `serve` runs the gRPC service, `admin` manages
//! clinics, API keys, the audit trail and backups.
//!
//! Exit codes: 0 success, 1 an internal or I/O failure, 2 bad input (including clap's own
//! usage errors).

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use handmodel::kinematics::{
    Dependency, Finger, HandModel, IkOptions, IkStatus, IkTarget, JointAngles, JointId, Modality, ModalityModel,
    SampledWorkspace, Side, WorkspaceOptions, WorkspacePoint, sample_workspace,
};
use nalgebra::Vector3;

#[derive(Debug, Parser)]
#[command(
    name = "handmodel",
    version,
    about = "Personalised kinematic hand models (Bazina et al. 9-DOF model)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Forward kinematics: fingertip (and joint) positions in the hand frame.
    Fk(FkArgs),
    /// Inverse kinematics: the coordinates that put one fingertip on a target.
    Ik(IkArgs),
    /// Sampled reachable workspace of one finger point (seed paper, figure 6).
    Workspace(WorkspaceArgs),
    /// Print a synthetic calibration recording (a known hinge axis, noisy sensors) as the JSON
    /// messages of CalibrationService/UploadRecording, one per line, for grpcurl `-d @`.
    SynthRecording(SynthRecordingArgs),
    /// Run the gRPC service (creates and migrates the database on first start).
    Serve(handmodel::config::ServeConfig),
    /// Ask a running server's grpc.health.v1 service; exit 0 when it is SERVING (for container
    /// health checks).
    Health(HealthArgs),
    /// Administration against the database file: clinics, API keys, audit trail, backup.
    Admin(handmodel::admin::AdminArgs),
    /// A patient's progress chart (SVG) from a running server or a database file.
    Chart(handmodel::chart_command::ChartArgs),
    /// A patient's progress report (one self-contained HTML page for A4: chart, weekly trends,
    /// session table) from a running server or a database file.
    Report(handmodel::chart_command::ReportArgs),
}

#[derive(Debug, clap::Args)]
struct SynthRecordingArgs {
    /// Include the header message for this patient ("patients/{id}"); without it only the
    /// sample chunks are printed (to follow a header of your own).
    #[arg(long)]
    parent: Option<String>,
    /// The joint (for the header).
    #[arg(long, value_parser = parse_joint, default_value = "IndexPIP")]
    joint: JointId,
    /// The hand (for the header).
    #[arg(long, value_enum, default_value = "right")]
    side: SideArg,
    /// The true axis in the proximal segment frame (normalised); default the paper's PIP axis.
    #[arg(long, num_args = 3, value_parser = parse_number, default_values = ["0.998", "0.024", "0.061"])]
    axis: Vec<f64>,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Samples at 100 Hz (1 s static start, then 3 flexion cycles).
    #[arg(long, default_value_t = 1000)]
    samples: usize,
    /// Joint angle range, degrees.
    #[arg(long, value_parser = parse_number, default_value = "60")]
    range_deg: f64,
    /// Orientation noise per axis on each sensor, degrees.
    #[arg(long, value_parser = parse_number, default_value = "1")]
    noise_deg: f64,
    /// Samples per chunk message.
    #[arg(long, default_value_t = 250)]
    chunk: usize,
}

#[derive(Debug, clap::Args)]
struct HealthArgs {
    /// Server address.
    #[arg(long, env = "HANDMODEL_LISTEN", default_value = "127.0.0.1:50051")]
    addr: String,
    /// Service to ask about (empty: the server as a whole).
    #[arg(long, default_value = "")]
    service: String,
    /// Seconds to wait for an answer.
    #[arg(long, default_value_t = 3)]
    timeout_s: u64,
    /// PEM CA certificate: ask over TLS, trusting this CA (for a server run with --tls-cert).
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Server name to check in its certificate.
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_DOMAIN", default_value = "localhost")]
    tls_domain: String,
    /// PEM client certificate and key (for a server that requires client certificates).
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_CLIENT_CERT", requires = "tls_client_key")]
    tls_client_cert: Option<PathBuf>,
    #[arg(long, env = "HANDMODEL_HEALTH_TLS_CLIENT_KEY", requires = "tls_client_cert")]
    tls_client_key: Option<PathBuf>,
}

/// The TLS settings of `health`, if it asks over TLS.
fn health_tls(args: &HealthArgs) -> Result<Option<tonic::transport::ClientTlsConfig>, String> {
    use tonic::transport::{Certificate, ClientTlsConfig, Identity};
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

#[derive(Debug, Clone, Copy, ValueEnum)]
enum SideArg {
    Left,
    Right,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
#[value(rename_all = "snake_case")]
enum ModalityArg {
    Circular,
    Prismatic,
    IndexExercise,
    MiddleExercise,
    RingExercise,
}

impl From<ModalityArg> for Modality {
    fn from(m: ModalityArg) -> Modality {
        match m {
            ModalityArg::Circular => Modality::Circular,
            ModalityArg::Prismatic => Modality::Prismatic,
            ModalityArg::IndexExercise => Modality::IndexExercise,
            ModalityArg::MiddleExercise => Modality::MiddleExercise,
            ModalityArg::RingExercise => Modality::RingExercise,
        }
    }
}

#[derive(Debug, Args)]
struct HandArgs {
    /// Which hand (the default model is the seed's median male hand).
    #[arg(long, value_enum, default_value = "right")]
    side: SideArg,
}

#[derive(Debug, Args)]
struct FkArgs {
    #[command(flatten)]
    hand: HandArgs,
    /// Modality whose independent coordinates `--q` sets (default circular when `--q` is given).
    /// Unspecified coordinates sit at the centre of their range.
    #[arg(long, value_enum, conflicts_with = "joint")]
    modality: Option<ModalityArg>,
    /// Independent coordinate values, JOINT=VALUE (repeat, or separate with commas).
    #[arg(long = "q", value_name = "JOINT=VALUE", value_delimiter = ',', value_parser = parse_assignment, allow_hyphen_values = true)]
    q: Vec<(JointId, f64)>,
    /// Full joint angles, JOINT=VALUE (repeat, or separate with commas); other joints are 0.
    #[arg(long, value_name = "JOINT=VALUE", value_delimiter = ',', value_parser = parse_assignment, allow_hyphen_values = true, conflicts_with = "q")]
    joint: Vec<(JointId, f64)>,
    /// Values are radians (default: degrees).
    #[arg(long)]
    radians: bool,
    /// Clamp out-of-range values into the range of motion instead of rejecting them.
    #[arg(long)]
    clamp: bool,
    /// Also print the positions of all 24 joints.
    #[arg(long)]
    frames: bool,
    /// Print one JSON object (SI units, plus millimetres) instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct IkArgs {
    #[command(flatten)]
    hand: HandArgs,
    /// The fingertip to place (index, middle, ring, little, thumb).
    #[arg(long, value_parser = parse_finger)]
    finger: Finger,
    /// Target position X,Y,Z in the hand frame (millimetres unless `--metres`).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_vec3, allow_hyphen_values = true)]
    target: Vector3<f64>,
    /// The target is in metres.
    #[arg(long, alias = "meters")]
    metres: bool,
    #[arg(long, value_enum, default_value = "circular")]
    modality: ModalityArg,
    /// Position tolerance (m) for convergence (default: the library's, 1e-9 m).
    #[arg(long, value_name = "M", allow_hyphen_values = true)]
    tolerance: Option<f64>,
}

#[derive(Debug, Args)]
struct WorkspaceArgs {
    #[command(flatten)]
    hand: HandArgs,
    /// The finger (index, middle, ring, little, thumb).
    #[arg(long, value_parser = parse_finger)]
    finger: Finger,
    /// The traced point: `tip` or a joint of the finger (e.g. IndexPIP).
    #[arg(long, default_value = "tip", value_parser = parse_point)]
    point: WorkspacePoint,
    #[arg(long, value_enum, default_value = "circular")]
    modality: ModalityArg,
    /// Angular step of the sampling grid (degrees).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
    step_deg: f64,
    /// Voxel edge for the volume estimate (millimetres).
    #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
    voxel_mm: f64,
    /// Refuse grids with more samples than this.
    #[arg(long, default_value_t = 5_000_000)]
    max_samples: usize,
    /// Write the points (metres, hand frame) and their sampled coordinates (radians) as CSV.
    #[arg(long, value_name = "PATH")]
    csv: Option<PathBuf>,
}

/// A failure with its exit code.
#[derive(Debug)]
enum CliError {
    /// Bad input: exit code 2.
    Input(String),
    /// Internal or I/O failure: exit code 1.
    Failure(String),
}

fn input(msg: impl ToString) -> CliError {
    CliError::Input(msg.to_string())
}

/// One grpc.health.v1 Check.
fn health(args: &HealthArgs) -> ExitCode {
    use tonic_health::pb::health_check_response::ServingStatus;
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

/// `admin ...`: see `handmodel::admin`.
fn admin(args: &handmodel::admin::AdminArgs) -> Result<String, CliError> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Failure(format!("cannot start the runtime: {e}")))?;
    runtime.block_on(handmodel::admin::run(args)).map_err(|e| match e {
        handmodel::admin::AdminError::Input(msg) => CliError::Input(msg),
        handmodel::admin::AdminError::Failure(msg) => CliError::Failure(msg),
    })
}

/// `chart ...` / `report ...`: see `handmodel::chart_command`.
fn chart(args: &handmodel::chart_command::ChartArgs) -> Result<String, CliError> {
    chart_or_report(handmodel::chart_command::run(args))
}

fn report(args: &handmodel::chart_command::ReportArgs) -> Result<String, CliError> {
    chart_or_report(handmodel::chart_command::run_report(args))
}

fn chart_or_report(
    work: impl std::future::Future<Output = Result<String, handmodel::chart_command::ChartCommandError>>,
) -> Result<String, CliError> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Failure(format!("cannot start the runtime: {e}")))?;
    runtime.block_on(work).map_err(|e| match e {
        handmodel::chart_command::ChartCommandError::Input(msg) => CliError::Input(msg),
        handmodel::chart_command::ChartCommandError::Failure(msg) => CliError::Failure(msg),
    })
}

/// Runs the service until SIGINT/SIGTERM.
fn serve(config: handmodel::config::ServeConfig) -> ExitCode {
    handmodel::telemetry::init(config.log_format, &config.log_level);
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return ExitCode::from(1);
        }
    };
    let result = runtime.block_on(async {
        let app = handmodel::startup::Application::build(config.clone()).await?;
        if let Some(path) = &app.first_key_file {
            // The path only, never the key.
            println!("first start: the first clinic's API key is in {}", path.display());
        }
        tracing::info!(addr = %app.addr, database = %config.database.display(), "serving handmodel.v1");
        app.run_until(handmodel::startup::shutdown_signal()).await
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Fk(a) => run_fk(&a),
        Command::Ik(a) => run_ik(&a),
        Command::Workspace(a) => run_workspace(&a),
        Command::SynthRecording(a) => run_synth_recording(&a),
        Command::Serve(config) => return serve(config),
        Command::Health(args) => return health(&args),
        Command::Admin(args) => admin(&args),
        Command::Chart(args) => chart(&args),
        Command::Report(args) => report(&args),
    };
    match result {
        Ok(out) => {
            let mut stdout = std::io::stdout().lock();
            // A closed pipe (e.g. `| head`) is not an error worth reporting.
            let _ = stdout.write_all(out.as_bytes());
            ExitCode::SUCCESS
        }
        Err(CliError::Input(msg)) => {
            eprintln!("error: {msg}");
            ExitCode::from(2)
        }
        Err(CliError::Failure(msg)) => {
            eprintln!("error: {msg}");
            ExitCode::from(1)
        }
    }
}

/// `synth-recording`: the proto3 JSON of an upload (grpcurl reads one message after another).
fn run_synth_recording(a: &SynthRecordingArgs) -> Result<String, CliError> {
    use handmodel::calibration::synth::{SynthOptions, orientation_recording};
    use serde_json::json;
    let axis = Vector3::new(a.axis[0], a.axis[1], a.axis[2]);
    if axis.norm() <= 1e-6 || !axis.norm().is_finite() {
        return Err(CliError::Input("--axis: a zero axis".to_owned()));
    }
    if a.samples < 200 || a.samples > 200_000 || a.chunk == 0 || a.chunk > 10_000 {
        return Err(CliError::Input(
            "--samples must be 200-200,000 and --chunk 1-10,000".to_owned(),
        ));
    }
    let mut options = SynthOptions::new(a.seed, nalgebra::Unit::new_normalize(axis));
    options.samples = a.samples;
    options.range_rad = a.range_deg.to_radians();
    options.orientation_noise_rad = a.noise_deg.to_radians();
    let recording = orientation_recording(&options);
    let q = |q: &nalgebra::UnitQuaternion<f64>| json!({"w": q.w, "x": q.i, "y": q.j, "z": q.k});
    let mut out = String::new();
    if let Some(parent) = &a.parent {
        let side = match a.side {
            SideArg::Right => "SIDE_RIGHT",
            SideArg::Left => "SIDE_LEFT",
        };
        let joint = format!("JOINT_ID_{}", to_screaming_snake(a.joint.name()));
        let header = json!({"header": {"parent": parent, "joint": joint, "side": side}});
        let _ = writeln!(out, "{header}");
    }
    let samples: Vec<_> = (0..recording.timestamps_s.len())
        .map(|i| {
            json!({
                "tS": recording.timestamps_s[i],
                "proximal": q(&recording.proximal[i]),
                "distal": q(&recording.distal[i]),
            })
        })
        .collect();
    for (sequence, chunk) in samples.chunks(a.chunk).enumerate() {
        let message = json!({"chunk": {"sequence": sequence, "orientations": chunk}});
        let _ = writeln!(out, "{message}");
    }
    Ok(out)
}

/// `IndexMCP_FE` -> `INDEX_MCP_FE` (the proto enum's spelling).
fn to_screaming_snake(name: &str) -> String {
    let mut out = String::new();
    let mut previous_lower = false;
    for c in name.chars() {
        if c.is_ascii_uppercase() && previous_lower {
            out.push('_');
        }
        previous_lower = c.is_ascii_lowercase();
        out.push(c.to_ascii_uppercase());
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Argument parsers (clap reports their errors with exit code 2).

fn parse_joint(name: &str) -> Result<JointId, String> {
    name.trim()
        .parse::<JointId>()
        .map_err(|_| format!("unknown joint {name:?}; joints are {}", joint_list(&JointId::ALL)))
}

fn parse_number(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("{s:?} is not a number"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{s:?} is not a finite number"))
    }
}

fn parse_assignment(s: &str) -> Result<(JointId, f64), String> {
    let (name, value) = s.split_once('=').ok_or_else(|| format!("{s:?} is not JOINT=VALUE"))?;
    Ok((parse_joint(name)?, parse_number(value)?))
}

fn parse_finger(s: &str) -> Result<Finger, String> {
    s.trim()
        .parse::<Finger>()
        .map_err(|_| format!("unknown finger {s:?}; fingers are index, middle, ring, little, thumb"))
}

fn parse_point(s: &str) -> Result<WorkspacePoint, String> {
    if s.trim().eq_ignore_ascii_case("tip") {
        Ok(WorkspacePoint::Tip)
    } else {
        parse_joint(s)
            .map(WorkspacePoint::Joint)
            .map_err(|e| format!("{e}, or tip"))
    }
}

fn parse_vec3(s: &str) -> Result<Vector3<f64>, String> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() != 3 {
        return Err(format!("{s:?} is not X,Y,Z (three comma-separated numbers)"));
    }
    let mut v = Vector3::zeros();
    for (slot, p) in v.iter_mut().zip(parts) {
        *slot = parse_number(p)?;
    }
    Ok(v)
}

fn joint_list(joints: &[JointId]) -> String {
    joints.iter().map(|j| j.name()).collect::<Vec<_>>().join(", ")
}

fn build_model(hand: &HandArgs) -> Result<HandModel, CliError> {
    match hand.side {
        SideArg::Right => Ok(HandModel::default_median_male()),
        SideArg::Left => HandModel::builder()
            .side(Side::Left)
            .build()
            .map_err(|e| CliError::Failure(format!("building the left hand: {e}"))),
    }
}

fn side_name(side: Side) -> &'static str {
    match side {
        Side::Left => "left",
        Side::Right => "right",
    }
}

fn deg(v: f64) -> f64 {
    v.to_degrees()
}

// ---------------------------------------------------------------------------------------------
// fk

/// The pose that `fk` evaluates and how it was given.
struct FkInput {
    modality: Option<Modality>,
    /// The modality's coordinates (rad) when given through a modality.
    q: Vec<f64>,
    theta: JointAngles,
    /// Values moved into range by `--clamp`: (joint, given, used), radians.
    clamped: Vec<(JointId, f64, f64)>,
}

fn reject_duplicates(pairs: &[(JointId, f64)], flag: &str) -> Result<(), CliError> {
    for (i, (j, _)) in pairs.iter().enumerate() {
        if pairs[..i].iter().any(|(k, _)| k == j) {
            return Err(input(format!("{flag}: {j} is given twice")));
        }
    }
    Ok(())
}

fn not_a_coordinate(m: &ModalityModel, j: JointId) -> CliError {
    let how = match m.resolved().dependency(j) {
        Dependency::Independent { .. } => unreachable!("only called for dependent joints"),
        Dependency::Coupled { coordinate, a, b } => format!(
            "it follows {}: theta = {a:.6} * q {} {:.6} rad",
            m.coordinates()[coordinate],
            if b < 0.0 { '-' } else { '+' },
            b.abs()
        ),
        Dependency::Frozen { value } => format!("it is frozen at {value:.6} rad ({:.3} deg)", deg(value)),
    };
    input(format!(
        "--q: {j} is not an independent coordinate of {} ({how}); its coordinates are {}",
        m.modality(),
        joint_list(m.coordinates())
    ))
}

fn fk_input(model: &HandModel, a: &FkArgs) -> Result<FkInput, CliError> {
    let unit = |v: f64| if a.radians { v } else { v.to_radians() };
    if a.modality.is_some() || !a.q.is_empty() {
        reject_duplicates(&a.q, "--q")?;
        let modality: Modality = a.modality.unwrap_or(ModalityArg::Circular).into();
        let m = model.modality(modality);
        let mut q = m.centre();
        for &(j, v) in &a.q {
            let k = m.resolved().coordinate_index(j).ok_or_else(|| not_a_coordinate(m, j))?;
            q[k] = unit(v);
        }
        let mut clamped = Vec::new();
        if a.clamp {
            let given = q.clone();
            m.clamp(&mut q);
            for ((j, g), u) in m.coordinates().iter().zip(given).zip(&q) {
                if g != *u {
                    clamped.push((*j, g, *u));
                }
            }
        }
        let theta = m.joint_angles(&q).map_err(input)?;
        Ok(FkInput {
            modality: Some(modality),
            q,
            theta,
            clamped,
        })
    } else {
        reject_duplicates(&a.joint, "--joint")?;
        let mut theta = JointAngles::ZERO;
        for &(j, v) in &a.joint {
            theta.set(j, unit(v));
        }
        let mut clamped = Vec::new();
        if a.clamp {
            let given = theta;
            model.clamp_joint_angles(&mut theta);
            for j in JointId::ALL {
                if given.get(j) != theta.get(j) {
                    clamped.push((j, given.get(j), theta.get(j)));
                }
            }
        }
        model.check_joint_angles(&theta).map_err(input)?;
        Ok(FkInput {
            modality: None,
            q: Vec::new(),
            theta,
            clamped,
        })
    }
}

fn run_fk(a: &FkArgs) -> Result<String, CliError> {
    let model = build_model(&a.hand)?;
    let fk = fk_input(&model, a)?;
    let pose = model.forward(&fk.theta);
    if !fk.clamped.is_empty() && !a.json {
        for (j, g, u) in &fk.clamped {
            eprintln!("note: --clamp moved {j} from {:.3} deg to {:.3} deg", deg(*g), deg(*u));
        }
    }
    let mut out = String::new();
    if a.json {
        fk_json(&mut out, &model, &fk, &pose, a.frames);
        return Ok(out);
    }
    let _ = writeln!(
        out,
        "hand: {}; {}",
        side_name(model.side()),
        match fk.modality {
            Some(m) => format!("modality {m}"),
            None => "full joint angles".to_owned(),
        }
    );
    if let Some(m) = fk.modality {
        let q: Vec<String> = model
            .modality(m)
            .coordinates()
            .iter()
            .zip(&fk.q)
            .map(|(j, v)| format!("{j}={:.3}", deg(*v)))
            .collect();
        let _ = writeln!(out, "q (deg): {}", q.join(" "));
    }
    let _ = writeln!(out, "fingertips (hand frame):");
    for f in Finger::ALL {
        let _ = writeln!(out, "  {:<8} {}", f.name(), position(&pose.tip(f).translation.vector));
    }
    if a.frames {
        let _ = writeln!(out, "joints (hand frame; angle in deg):");
        for j in JointId::ALL {
            let _ = writeln!(
                out,
                "  {:<13} {:>8.3}  {}",
                j.name(),
                deg(fk.theta.get(j)),
                position(&pose.joint(j).translation.vector)
            );
        }
    }
    Ok(out)
}

fn position(p: &Vector3<f64>) -> String {
    format!(
        "[{:9.3}, {:9.3}, {:9.3}] mm   [{:.6}, {:.6}, {:.6}] m",
        p.x * 1e3,
        p.y * 1e3,
        p.z * 1e3,
        p.x,
        p.y,
        p.z
    )
}

/// A JSON number (shortest round-trip form; `null` if not finite, which validated input never
/// produces).
fn json_num(v: f64) -> String {
    if v.is_finite() {
        format!("{v}")
    } else {
        "null".to_owned()
    }
}

fn json_vec(v: &Vector3<f64>, scale: f64) -> String {
    format!(
        "[{},{},{}]",
        json_num(v.x * scale),
        json_num(v.y * scale),
        json_num(v.z * scale)
    )
}

/// Names in the output are joint, finger and modality identifiers: no escaping is needed.
fn fk_json(out: &mut String, model: &HandModel, fk: &FkInput, pose: &handmodel::kinematics::HandPose, frames: bool) {
    let _ = write!(out, "{{\"side\":\"{}\"", side_name(model.side()));
    match fk.modality {
        Some(m) => {
            let _ = write!(out, ",\"modality\":\"{m}\",\"q_rad\":{{");
            let coords = model.modality(m).coordinates();
            let items: Vec<String> = coords
                .iter()
                .zip(&fk.q)
                .map(|(j, v)| format!("\"{j}\":{}", json_num(*v)))
                .collect();
            let _ = write!(out, "{}}}", items.join(","));
        }
        None => out.push_str(",\"modality\":null"),
    }
    let clamped: Vec<String> = fk
        .clamped
        .iter()
        .map(|(j, g, u)| {
            format!(
                "{{\"joint\":\"{j}\",\"given_rad\":{},\"used_rad\":{}}}",
                json_num(*g),
                json_num(*u)
            )
        })
        .collect();
    let _ = write!(out, ",\"clamped\":[{}]", clamped.join(","));
    let theta: Vec<String> = JointId::ALL
        .iter()
        .map(|j| format!("\"{j}\":{}", json_num(fk.theta.get(*j))))
        .collect();
    let _ = write!(out, ",\"theta_rad\":{{{}}}", theta.join(","));
    let point = |p: &Vector3<f64>| {
        format!(
            "{{\"position_m\":{},\"position_mm\":{}}}",
            json_vec(p, 1.0),
            json_vec(p, 1e3)
        )
    };
    let tips: Vec<String> = Finger::ALL
        .iter()
        .map(|f| format!("\"{f}\":{}", point(&pose.tip(*f).translation.vector)))
        .collect();
    let _ = write!(out, ",\"tips\":{{{}}}", tips.join(","));
    if frames {
        let joints: Vec<String> = JointId::ALL
            .iter()
            .map(|j| format!("\"{j}\":{}", point(&pose.joint(*j).translation.vector)))
            .collect();
        let _ = write!(out, ",\"joints\":{{{}}}", joints.join(","));
    }
    out.push_str("}\n");
}

// ---------------------------------------------------------------------------------------------
// ik

fn run_ik(a: &IkArgs) -> Result<String, CliError> {
    let model = build_model(&a.hand)?;
    let modality: Modality = a.modality.into();
    let target = if a.metres { a.target } else { a.target * 1e-3 };
    let mut options = IkOptions::default();
    if let Some(t) = a.tolerance {
        options.position_tolerance = t;
    }
    let solution = model
        .inverse(modality, &[IkTarget::position(a.finger, target)], None, &options)
        .map_err(input)?;
    let m = model.modality(modality);
    let mask = m.coordinates_of_finger(a.finger);
    let reached = model.tip_position(a.finger, &solution.theta);

    let mut out = String::new();
    let status = match solution.status {
        IkStatus::Converged => "Converged",
        IkStatus::BestEffort => "BestEffort",
    };
    let _ = writeln!(out, "status: {status}");
    let _ = writeln!(
        out,
        "hand: {}; modality {modality}; {} tip target {}",
        side_name(model.side()),
        a.finger,
        position(&target)
    );
    let _ = writeln!(out, "reached:   {}", position(&reached));
    let _ = writeln!(
        out,
        "residual: {:.3e} m ({:.6} mm); tolerance {:.1e} m",
        solution.position_residual,
        solution.position_residual * 1e3,
        options.position_tolerance
    );
    let _ = writeln!(
        out,
        "iterations: {} ({} start(s))",
        solution.iterations, solution.starts
    );
    let _ = writeln!(out, "q (deg):");
    for (k, (j, v)) in m.coordinates().iter().zip(solution.q()).enumerate() {
        let b = &m.bounds()[k];
        let mut notes = Vec::new();
        if mask & (1 << k) == 0 {
            notes.push("does not move this finger; centre".to_owned());
        }
        if solution.at_lower & (1 << k) != 0 {
            notes.push(format!("at lower bound ({})", b.lower.source));
        }
        if solution.at_upper & (1 << k) != 0 {
            notes.push(format!("at upper bound ({})", b.upper.source));
        }
        let notes = if notes.is_empty() {
            String::new()
        } else {
            format!("  [{}]", notes.join("; "))
        };
        let _ = writeln!(
            out,
            "  {:<13} {:>8.3}   range [{:.3}, {:.3}]{notes}",
            j.name(),
            deg(*v),
            deg(b.lower.value),
            deg(b.upper.value)
        );
    }
    let _ = writeln!(out, "{} joint angles (deg):", a.finger);
    for j in a.finger.joints() {
        let _ = writeln!(out, "  {:<13} {:>8.3}", j.name(), deg(solution.theta.get(*j)));
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// workspace

fn run_workspace(a: &WorkspaceArgs) -> Result<String, CliError> {
    let model = build_model(&a.hand)?;
    let modality: Modality = a.modality.into();
    let options = WorkspaceOptions {
        step: a.step_deg.to_radians(),
        voxel_edge: a.voxel_mm * 1e-3,
        max_samples: a.max_samples,
    };
    let ws = sample_workspace(&model, modality, a.finger, a.point, &options).map_err(input)?;
    if let Some(path) = &a.csv {
        write_csv(path, &ws)?;
    }
    let point = match ws.point {
        WorkspacePoint::Tip => format!("{} tip", ws.finger),
        WorkspacePoint::Joint(j) => format!("{j} origin"),
    };
    let mut out = String::new();
    let _ = writeln!(
        out,
        "workspace of the {point}; {} hand; modality {modality}; step {} deg",
        side_name(model.side()),
        a.step_deg
    );
    let _ = writeln!(out, "samples: {}", ws.sample_count());
    for axis in &ws.axes {
        let _ = writeln!(
            out,
            "  {:<13} {:>5} samples over [{:.3}, {:.3}] deg",
            axis.joint.name(),
            axis.count,
            deg(axis.lower),
            deg(axis.upper)
        );
    }
    if ws.axes.is_empty() {
        let _ = writeln!(out, "  (no coordinate of {modality} moves the {} finger)", ws.finger);
    }
    let bb = &ws.bounding_box;
    let _ = writeln!(out, "bounding box (hand frame, mm):");
    let _ = writeln!(
        out,
        "  min    [{:9.3}, {:9.3}, {:9.3}]",
        bb.min.x * 1e3,
        bb.min.y * 1e3,
        bb.min.z * 1e3
    );
    let _ = writeln!(
        out,
        "  max    [{:9.3}, {:9.3}, {:9.3}]",
        bb.max.x * 1e3,
        bb.max.y * 1e3,
        bb.max.z * 1e3
    );
    let e = bb.extent();
    let _ = writeln!(
        out,
        "  extent [{:9.3}, {:9.3}, {:9.3}]",
        e.x * 1e3,
        e.y * 1e3,
        e.z * 1e3
    );
    let _ = writeln!(
        out,
        "volume (voxel count): {:.3} cm^3 ({} occupied voxels of {} mm)",
        ws.volume * 1e6,
        ws.occupied_voxels,
        a.voxel_mm
    );
    if let Some(path) = &a.csv {
        let _ = writeln!(out, "points written to {}", path.display());
    }
    Ok(out)
}

fn write_csv(path: &PathBuf, ws: &SampledWorkspace) -> Result<(), CliError> {
    let fail = |e: std::io::Error| CliError::Failure(format!("cannot write {}: {e}", path.display()));
    let file = std::fs::File::create(path).map_err(fail)?;
    let mut w = std::io::BufWriter::new(file);
    let mut header = String::from("x_m,y_m,z_m");
    for axis in &ws.axes {
        let _ = write!(header, ",{}_rad", axis.joint);
    }
    writeln!(w, "{header}").map_err(fail)?;
    for (k, p) in ws.points.iter().enumerate() {
        let q = ws.sample_q(k);
        let mut line = format!("{},{},{}", p.x, p.y, p.z);
        for axis in &ws.axes {
            let _ = write!(line, ",{}", q[axis.coordinate]);
        }
        writeln!(w, "{line}").map_err(fail)?;
    }
    w.flush().map_err(fail)
}

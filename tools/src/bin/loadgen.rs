//! `loadgen`: load generator for the gRPC service.
//!
//! ```text
//! cargo run --release -p handmodel-tools --bin loadgen -- [--addr HOST:PORT --key-file PATH] [--seconds N] [--concurrency 64] [--channels 1]
//! ```
//!
//! Without `--addr` it starts the real server in this process (port 0, a fresh SQLite file in
//! the temp directory, no rate limit, the key cache time of `handmodel serve`) and uses the key
//! its first start writes; with `--addr` it targets a running server with the API key of
//! `--key-file` (e.g. the `<database>.key` the server's first start wrote) or `--api-key` /
//! `HANDMODEL_API_KEY`. Every handmodel.v1 call carries it as `authorization: Bearer ...`;
//! Health/Check goes without (the service needs none).
//!
//! Measurement 1, unary throughput: `--concurrency` calls kept in flight over `--channels`
//! HTTP/2 connections, a warm-up and then `--seconds` per phase, in the order
//! Health/Check (baseline), ForwardKinematics (q input from the paper grid, a stored version so
//! the model cache is used), Health/Check again, and optionally GetPatient (`--phases` sets
//! another order, and `caller` adds ClinicService/GetCaller, a trivial RPC that passes the auth
//! layer as FK does). It reports completed calls/s, latency p50/p99 and errors, FK /
//! mean(Health) and, with `caller` phases, FK / mean(GetCaller).
//!
//! Measurement 2: one BatchInverseKinematics call with the 64,000 index targets of the paper
//! grid on an inline uniform 174 mm model (which is the default model the targets come from):
//! wall time from sending to the last streamed message, statuses and the largest residual.
//!
//! Measurement 3, live streams (KinematicsService.StreamKinematics, on an inline uniform 174 mm
//! model): one stream at a time replays a smooth 90 Hz trajectory as fast as it is answered,
//! keeping up to `--stream-window` frames unanswered, for `--stream-seconds` per input (joint
//! angles -> tips, fingertip targets -> whole-hand IK, random targets, MediaPipe landmarks ->
//! fit), and reports answers/s and the frames dropped (expected 0). Then `--streams` streams send
//! `--stream-hz` frames a second each (joint angles) for `--stream-seconds`: p50/p99 of the
//! server's compute per frame and of the end-to-end time (client send to answer received), and
//! the drops. The in-process server allows that many streams per clinic; an external one needs
//! `--max-streams-per-clinic`.
//!
//! A summary is printed, then one JSON line (the last line of stdout).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use clap::Parser;
use handmodel::api::convert::{finger_to_proto, joint_to_proto};
use handmodel::client::{AuthChannel, BearerAuth};
use handmodel::config::{LogFormat, ServeConfig};
use handmodel::kinematics::grid::{PAPER_GRID_LEN, paper_grid_q};
use handmodel::kinematics::{Finger, HandModel, JointId, Modality};
use handmodel::proto;
use handmodel::proto::clinic_service_client::ClinicServiceClient;
use handmodel::proto::kinematics_service_client::KinematicsServiceClient;
use handmodel::proto::model_service_client::ModelServiceClient;
use handmodel::proto::patient_service_client::PatientServiceClient;
use handmodel::startup::Application;
use handmodel_tools::run_load_tool;
use serde_json::json;
use tokio_stream::StreamExt as _;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

/// Largest message either way (the batch request is about 2.5 MB).
const MAX_MESSAGE: usize = 64 << 20;

#[derive(Debug, Parser)]
#[command(name = "loadgen", about = "Load generator for the handmodel gRPC service")]
struct Args {
    /// Target a running server (HOST:PORT); without it the server runs in this process.
    #[arg(long)]
    addr: Option<String>,
    /// With --addr: file holding the API key (e.g. the `<database>.key` the server's first start
    /// wrote).
    #[arg(long, conflicts_with = "api_key")]
    key_file: Option<PathBuf>,
    /// With --addr: the API key itself (prefer --key-file: a command line is visible to others).
    #[arg(long, env = "HANDMODEL_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Measured seconds per unary phase.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Warm-up seconds before each unary phase (not measured).
    #[arg(long, default_value_t = 1.0)]
    warmup: f64,
    /// Calls kept in flight.
    #[arg(long, default_value_t = 64)]
    concurrency: usize,
    /// HTTP/2 connections the calls are spread over.
    #[arg(long, default_value_t = 1)]
    channels: usize,
    /// Also measure PatientService/GetPatient (a store read) at the end.
    #[arg(long)]
    get_patient: bool,
    /// The unary phases in order (health, fk, get_patient, caller); FK / mean(health) and FK /
    /// mean(caller) are reported when both are present.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "health,fk,health")]
    phases: Vec<Kind>,
    /// Ask for all 24 joint frames in the FK answers.
    #[arg(long)]
    joint_frames: bool,
    /// Skip the unary phases.
    #[arg(long)]
    skip_unary: bool,
    /// Skip the batch IK measurement.
    #[arg(long)]
    skip_batch: bool,
    /// Skip the live-stream measurements.
    #[arg(long)]
    skip_stream: bool,
    /// Seconds per live-stream measurement.
    #[arg(long, default_value_t = 5.0)]
    stream_seconds: f64,
    /// Frames a throughput stream keeps unanswered.
    #[arg(long, default_value_t = 64)]
    stream_window: u64,
    /// Concurrent streams of the fixed-rate measurement.
    #[arg(long, default_value_t = 64)]
    streams: usize,
    /// Frames per second of each fixed-rate stream.
    #[arg(long, default_value_t = 120.0)]
    stream_hz: f64,
    /// In-process server only: tracing filter for the process ("off" for no subscriber). The
    /// default matches `handmodel serve`.
    #[arg(long, default_value = "info")]
    server_log: String,
    /// Tokio worker threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

fn main() -> ExitCode {
    let args = Args::parse();
    if args.concurrency == 0
        || args.channels == 0
        || !args.seconds.is_finite()
        || args.seconds <= 0.0
        || !args.warmup.is_finite()
        || args.warmup < 0.0
        || !(args.stream_seconds.is_finite() && args.stream_seconds > 0.0)
        || !(args.stream_hz.is_finite() && args.stream_hz > 0.0)
        || args.streams == 0
        || args.stream_window == 0
    {
        eprintln!(
            "loadgen: --concurrency, --channels, --streams and --stream-window must be >= 1, --seconds, --stream-seconds and --stream-hz > 0, --warmup >= 0"
        );
        return ExitCode::from(2);
    }
    let threads = args.threads;
    run_load_tool("loadgen", threads, run(args))
}

/// Removes the temporary database (its WAL files, and the key file of its first start) when
/// dropped.
struct TempDb(PathBuf);

impl Drop for TempDb {
    fn drop(&mut self) {
        for suffix in ["", "-wal", "-shm", "-journal", ".key"] {
            let mut p = self.0.clone().into_os_string();
            p.push(suffix);
            let _ = std::fs::remove_file(PathBuf::from(p));
        }
    }
}

/// The API key of `--key-file` or `--api-key` (whitespace around it ignored).
fn read_key(path: &std::path::Path) -> Result<String, BoxError> {
    let key = std::fs::read_to_string(path).map_err(|e| format!("--key-file {}: {e}", path.display()))?;
    Ok(key.trim().to_owned())
}

async fn run(args: Args) -> Result<bool, BoxError> {
    let mut _db = None;
    let (addr, in_process, api_key, key_source) = match &args.addr {
        Some(a) => {
            let (key, source) = match (&args.key_file, &args.api_key) {
                (Some(path), _) => (read_key(path)?, path.display().to_string()),
                (None, Some(key)) => (key.trim().to_owned(), "--api-key / HANDMODEL_API_KEY".to_owned()),
                (None, None) => {
                    let hint = "--key-file PATH (e.g. the server's <database>.key) or --api-key / HANDMODEL_API_KEY";
                    return Err(format!("--addr needs an API key: {hint}").into());
                }
            };
            (a.clone(), false, key, source)
        }
        None => {
            if args.key_file.is_some() || args.api_key.is_some() {
                return Err("--key-file / --api-key need --addr (the in-process server makes its own key)".into());
            }
            if args.server_log != "off" {
                handmodel::telemetry::init(LogFormat::Text, &args.server_log);
            }
            let nanos = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0);
            let path = std::env::temp_dir().join(format!("handmodel-loadgen-{}-{nanos}.db", std::process::id()));
            _db = Some(TempDb(path.clone()));
            let mut config = ServeConfig::for_tests(path);
            // As `handmodel serve` (the tests' 0 reads the key from the database on every call);
            // the rate limit stays off, as in `for_tests`.
            config.key_cache_ttl_ms = 2_000;
            // The fixed-rate stream measurement opens `--streams` streams of one clinic.
            config.max_streams_per_clinic = config.max_streams_per_clinic.max(args.streams);
            let key_file = config.key_file_path();
            let app = Application::build(config).await?;
            if app.first_key_file.is_none() {
                return Err(format!("the in-process server wrote no key file {}", key_file.display()).into());
            }
            let key = read_key(&key_file)?;
            let addr = app.addr.to_string();
            tokio::spawn(async move {
                if let Err(e) = app.run_until(std::future::pending()).await {
                    eprintln!("loadgen: server stopped: {e}");
                }
            });
            (addr, true, key, "the in-process server's first start".to_owned())
        }
    };
    let auth = BearerAuth::new(&api_key)
        .ok_or_else(|| format!("the API key from {key_source} is not a valid header value"))?;
    let uri = if addr.contains("://") {
        addr.clone()
    } else {
        format!("http://{addr}")
    };
    let endpoint = Endpoint::from_shared(uri)?;
    let mut channels = Vec::with_capacity(args.channels);
    for _ in 0..args.channels {
        channels.push(endpoint.connect().await?);
    }
    println!(
        "loadgen: server {addr} ({}), API key from {key_source}, {} cores; concurrency {}, channels {}, \
         warm-up {} s + {} s per phase",
        if in_process { "in-process" } else { "external" },
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        args.concurrency,
        args.channels,
        args.warmup,
        args.seconds
    );

    let mut report = serde_json::Map::new();
    report.insert("addr".into(), json!(addr));
    report.insert("in_process".into(), json!(in_process));
    report.insert("concurrency".into(), json!(args.concurrency));
    report.insert("channels".into(), json!(args.channels));
    report.insert("seconds".into(), json!(args.seconds));
    let mut ok = true;

    if !args.skip_unary {
        let ctx = Arc::new(setup(&channels[0], &auth, args.joint_frames).await?);
        println!(
            "setup: {} ({}), FK on {}; FK request {} B, answer {} B",
            ctx.patient, ctx.clinic_reference, ctx.version, ctx.fk_request_bytes, ctx.fk_response_bytes
        );
        report.insert("fk_request_bytes".into(), json!(ctx.fk_request_bytes));
        report.insert("fk_response_bytes".into(), json!(ctx.fk_response_bytes));
        let mut phases = args.phases.clone();
        if args.get_patient {
            phases.push(Kind::GetPatient);
        }
        let mut results = Vec::new();
        for kind in phases {
            let stats = phase(kind, &ctx, &channels, &args).await;
            println!("  {}", stats.line());
            results.push(stats);
        }
        let mean = |kind: Kind| {
            let v: Vec<f64> = results.iter().filter(|s| s.kind == kind).map(|s| s.rps).collect();
            (!v.is_empty()).then(|| (v.iter().sum::<f64>() / v.len() as f64, v))
        };
        let errors: u64 = results.iter().map(|s| s.errors).sum();
        ok &= errors == 0;
        if let (Some((base, each)), Some((fk, _))) = (mean(Kind::Health), mean(Kind::Fk)) {
            let ratio = fk / base;
            let each: Vec<String> = each.iter().map(|r| format!("{r:.0}")).collect();
            println!(
                "unary: FK {fk:.0}/s vs Health {base:.0}/s (mean of {}): ratio {ratio:.3} (target >= 0.9) {}; errors {errors}",
                each.join(", "),
                if ratio >= 0.9 { "PASS" } else { "BELOW TARGET" }
            );
            report.insert("baseline_rps".into(), json!(base));
            report.insert("fk_rps".into(), json!(fk));
            report.insert("fk_ratio".into(), json!(ratio));
            report.insert("fk_ratio_ok".into(), json!(ratio >= 0.9));
        } else {
            println!("unary: errors {errors}");
        }
        // The same FK phases against an authenticated trivial call (both pay for the key check).
        if let (Some((base, each)), Some((fk, _))) = (mean(Kind::Caller), mean(Kind::Fk)) {
            let ratio = fk / base;
            let each: Vec<String> = each.iter().map(|r| format!("{r:.0}")).collect();
            println!(
                "unary: FK {fk:.0}/s vs GetCaller {base:.0}/s (mean of {}): ratio {ratio:.3}",
                each.join(", ")
            );
            report.insert("caller_rps".into(), json!(base));
            report.insert("fk_caller_ratio".into(), json!(ratio));
        }
        report.insert(
            "phases".into(),
            json!(results.iter().map(Stats::json).collect::<Vec<_>>()),
        );
        report.insert("unary_errors".into(), json!(errors));
    }

    if !args.skip_batch {
        // Its own connection, so nothing queues behind the unary channels.
        let channel = endpoint.connect().await?;
        let b = batch_ik(channel, auth.clone()).await?;
        println!("  {}", b.line());
        ok &= b.errors == 0 && b.results == PAPER_GRID_LEN as u64;
        report.insert("batch_ik".into(), b.json());
        report.insert("batch_wall_ok".into(), json!(b.wall_ms <= 1500.0));
    }

    if !args.skip_stream {
        let channel = endpoint.connect().await?;
        let mut phases = Vec::new();
        for input in [
            LiveKind::JointAngles,
            LiveKind::Fingertips,
            LiveKind::RandomFingertips,
            LiveKind::Landmarks,
        ] {
            let t = stream_throughput(&channel, &auth, input, args.stream_seconds, args.stream_window).await?;
            println!("  {}", t.line());
            ok &= t.error.is_none();
            phases.push(t.json());
        }
        report.insert("stream_throughput".into(), json!(phases));
        let r = fixed_rate(&endpoint, &auth, args.streams, args.stream_hz, args.stream_seconds).await?;
        println!("  {}", r.line());
        ok &= r.errors == 0;
        report.insert("stream_fixed_rate".into(), r.json());
    }

    // "ok": every call answered without error (the targets are reported separately).
    report.insert("ok".into(), json!(ok));
    println!("{}", serde_json::Value::Object(report));
    Ok(ok)
}

// ---------------------------------------------------------------------------------------------
// setup

struct Ctx {
    patient: String,
    clinic_reference: String,
    version: String,
    /// FK requests over the paper grid (cycled through).
    fk: Vec<proto::ForwardKinematicsRequest>,
    /// Encoded sizes of one FK request and its answer, bytes.
    fk_request_bytes: usize,
    fk_response_bytes: usize,
    /// The API key, for the handmodel.v1 calls.
    auth: BearerAuth,
}

/// `channel` with the API key on every call.
fn authed(channel: &Channel, auth: &BearerAuth) -> AuthChannel {
    InterceptedService::new(channel.clone(), auth.clone())
}

async fn setup(channel: &Channel, auth: &BearerAuth, joint_frames: bool) -> Result<Ctx, BoxError> {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let clinic_reference = format!("loadgen-{}-{nanos}", std::process::id());
    let patient = PatientServiceClient::new(authed(channel, auth))
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: clinic_reference.clone(),
                dominant_side: proto::Side::Right as i32,
                ..Default::default()
            }),
        })
        .await?
        .into_inner();
    let version = ModelServiceClient::new(authed(channel, auth))
        .create_model_version(proto::CreateModelVersionRequest {
            parent: patient.name.clone(),
            request_id: String::new(),
            spec: Some(proto::ModelSpec {
                side: proto::Side::Right as i32,
                hand_length_m: 0.185,
                ..Default::default()
            }),
            changed_by: "loadgen".to_owned(),
            reason: "load test".to_owned(),
        })
        .await?
        .into_inner();

    // q of the three grid joints (index AA, MCP FE and CMC through its coordinate); the others
    // stay at the centre of their range.
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let mut keys: Vec<(usize, JointId)> = Vec::new();
    for j in [JointId::IndexMCP_AA, JointId::IndexMCP_FE, JointId::IndexCMC] {
        if let Some(k) = m.resolved().map(j).coordinate {
            keys.push((k, m.coordinates()[k]));
        }
    }
    // Every 7th grid point: 9,143 distinct poses, spread over the whole grid.
    let fk = (0..PAPER_GRID_LEN)
        .step_by(7)
        .map(|i| {
            let q = paper_grid_q(&model, i);
            proto::ForwardKinematicsRequest {
                model: Some(proto::ModelRef {
                    source: Some(proto::model_ref::Source::Version(version.name.clone())),
                }),
                modality: proto::Modality::Circular as i32,
                input: Some(proto::PoseInput {
                    angles: Some(proto::pose_input::Angles::Q(proto::Coordinates {
                        values: keys
                            .iter()
                            .map(|&(k, j)| proto::JointValue {
                                joint: joint_to_proto(j),
                                value_rad: q[k],
                            })
                            .collect(),
                    })),
                }),
                clamp: false,
                include_joint_frames: joint_frames,
                include_joint_angles: false,
            }
        })
        .collect::<Vec<_>>();
    // One checked call: the grid poses are within the range of motion of this model too.
    let first = KinematicsServiceClient::new(authed(channel, auth))
        .forward_kinematics(fk[0].clone())
        .await?
        .into_inner();
    if !first.model_version.is_empty() || first.tips.len() != 5 {
        return Err(format!("unexpected FK answer: {first:?}").into());
    }
    Ok(Ctx {
        patient: patient.name,
        clinic_reference,
        version: version.name,
        fk_request_bytes: prost::Message::encoded_len(&fk[0]),
        fk_response_bytes: prost::Message::encoded_len(&first),
        fk,
        auth: auth.clone(),
    })
}

// ---------------------------------------------------------------------------------------------
// unary phases

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
#[value(rename_all = "snake_case")]
enum Kind {
    Health,
    Fk,
    GetPatient,
    /// ClinicService/GetCaller: a trivial RPC that, unlike Health, passes the auth layer.
    Caller,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Health => "Health/Check",
            Kind::Fk => "ForwardKinematics",
            Kind::GetPatient => "GetPatient",
            Kind::Caller => "GetCaller",
        }
    }
}

#[derive(Default)]
struct WorkerStats {
    /// Latencies (ns) of the calls that completed inside the measured window.
    latencies: Vec<u64>,
    errors: u64,
    first_error: Option<String>,
}

struct Stats {
    kind: Kind,
    completed: u64,
    rps: f64,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
    errors: u64,
    first_error: Option<String>,
}

impl Stats {
    fn line(&self) -> String {
        let mut s = format!(
            "{:<18} {:>9.0} req/s  ({} calls)  p50 {:>8.1} us  p99 {:>8.1} us  max {:>9.1} us  errors {}",
            self.kind.name(),
            self.rps,
            self.completed,
            self.p50_us,
            self.p99_us,
            self.max_us,
            self.errors
        );
        if let Some(e) = &self.first_error {
            s.push_str(&format!(" (first: {e})"));
        }
        s
    }

    fn json(&self) -> serde_json::Value {
        json!({
            "rpc": self.kind.name(),
            "completed": self.completed,
            "rps": self.rps,
            "p50_us": self.p50_us,
            "p99_us": self.p99_us,
            "max_us": self.max_us,
            "errors": self.errors,
        })
    }
}

/// The `p`-quantile (nearest rank) of sorted values.
fn quantile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = (p * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

async fn phase(kind: Kind, ctx: &Arc<Ctx>, channels: &[Channel], args: &Args) -> Stats {
    let start = Instant::now();
    let measure_from = start + Duration::from_secs_f64(args.warmup);
    let until = measure_from + Duration::from_secs_f64(args.seconds);
    let mut tasks = Vec::with_capacity(args.concurrency);
    for w in 0..args.concurrency {
        let channel = channels[w % channels.len()].clone();
        let ctx = ctx.clone();
        let stride = args.concurrency;
        tasks.push(tokio::spawn(worker(kind, ctx, channel, w, stride, measure_from, until)));
    }
    let mut all = WorkerStats::default();
    for t in tasks {
        match t.await {
            Ok(s) => {
                all.latencies.extend(s.latencies);
                all.errors += s.errors;
                all.first_error = all.first_error.or(s.first_error);
            }
            Err(e) => {
                all.errors += 1;
                all.first_error.get_or_insert_with(|| format!("worker failed: {e}"));
            }
        }
    }
    let mut lat = all.latencies;
    lat.sort_unstable();
    let us = |ns: u64| ns as f64 / 1e3;
    Stats {
        kind,
        completed: lat.len() as u64,
        rps: lat.len() as f64 / args.seconds,
        p50_us: us(quantile(&lat, 0.50)),
        p99_us: us(quantile(&lat, 0.99)),
        max_us: us(lat.last().copied().unwrap_or(0)),
        errors: all.errors,
        first_error: all.first_error,
    }
}

/// One in-flight slot: calls back to back until `until`; records the calls that complete in
/// `[measure_from, until]`. The handmodel.v1 calls carry the API key; Health/Check does not.
async fn worker(
    kind: Kind,
    ctx: Arc<Ctx>,
    channel: Channel,
    id: usize,
    stride: usize,
    measure_from: Instant,
    until: Instant,
) -> WorkerStats {
    let mut health = HealthClient::new(channel.clone());
    let mut kinematics = KinematicsServiceClient::new(authed(&channel, &ctx.auth));
    let mut patients = PatientServiceClient::new(authed(&channel, &ctx.auth));
    let mut clinics = ClinicServiceClient::new(authed(&channel, &ctx.auth));
    let mut stats = WorkerStats::default();
    let mut next = id;
    loop {
        let t0 = Instant::now();
        if t0 >= until {
            break;
        }
        let outcome: Result<(), String> = match kind {
            Kind::Health => match health.check(HealthCheckRequest { service: String::new() }).await {
                Ok(r) if r.get_ref().status == ServingStatus::Serving as i32 => Ok(()),
                Ok(r) => Err(format!("status {}", r.get_ref().status)),
                Err(s) => Err(format!("{:?}: {}", s.code(), s.message())),
            },
            Kind::Fk => {
                let req = ctx.fk[next % ctx.fk.len()].clone();
                next += stride;
                match kinematics.forward_kinematics(req).await {
                    Ok(r) if r.get_ref().tips.len() == 5 => Ok(()),
                    Ok(r) => Err(format!("{} tips", r.get_ref().tips.len())),
                    Err(s) => Err(format!("{:?}: {}", s.code(), s.message())),
                }
            }
            Kind::GetPatient => match patients
                .get_patient(proto::GetPatientRequest {
                    name: ctx.patient.clone(),
                })
                .await
            {
                Ok(r) if r.get_ref().clinic_reference == ctx.clinic_reference => Ok(()),
                Ok(_) => Err("wrong patient".to_owned()),
                Err(s) => Err(format!("{:?}: {}", s.code(), s.message())),
            },
            Kind::Caller => match clinics.get_caller(proto::GetCallerRequest {}).await {
                Ok(r) if r.get_ref().role != proto::KeyRole::Unspecified as i32 => Ok(()),
                Ok(_) => Err("no role".to_owned()),
                Err(s) => Err(format!("{:?}: {}", s.code(), s.message())),
            },
        };
        let t1 = Instant::now();
        if t1 >= measure_from && t1 <= until {
            match outcome {
                Ok(()) => stats.latencies.push((t1 - t0).as_nanos() as u64),
                Err(e) => {
                    stats.errors += 1;
                    stats.first_error.get_or_insert(e);
                }
            }
        } else if let Err(e) = outcome {
            // Errors count wherever they happen (warm-up included).
            stats.errors += 1;
            stats.first_error.get_or_insert(e);
        }
    }
    stats
}

// ---------------------------------------------------------------------------------------------
// batch IK

struct BatchStats {
    request_bytes: usize,
    build_ms: f64,
    first_message_ms: f64,
    wall_ms: f64,
    messages: u64,
    results: u64,
    converged: u64,
    best_effort: u64,
    other_status: u64,
    max_residual_m: f64,
    first_residuals_m: Vec<f64>,
    out_of_order: u64,
    errors: u64,
    first_error: Option<String>,
}

impl BatchStats {
    fn line(&self) -> String {
        let mut s = format!(
            "BatchInverseKinematics: {} targets ({:.2} MB request), wall {:.1} ms send->last message \
             (target <= 1500 ms) {}; first message after {:.1} ms; {} messages; converged {}, best effort {}, \
             other {}; max residual {:.3e} m; first residuals {:?}; out of order {}; errors {}",
            self.results,
            self.request_bytes as f64 / 1e6,
            self.wall_ms,
            if self.wall_ms <= 1500.0 { "PASS" } else { "ABOVE TARGET" },
            self.first_message_ms,
            self.messages,
            self.converged,
            self.best_effort,
            self.other_status,
            self.max_residual_m,
            self.first_residuals_m
                .iter()
                .map(|r| format!("{r:.1e}"))
                .collect::<Vec<_>>(),
            self.out_of_order,
            self.errors
        );
        if let Some(e) = &self.first_error {
            s.push_str(&format!(" (first: {e})"));
        }
        s
    }

    fn json(&self) -> serde_json::Value {
        json!({
            "targets": self.results,
            "request_bytes": self.request_bytes,
            "build_ms": self.build_ms,
            "first_message_ms": self.first_message_ms,
            "wall_ms": self.wall_ms,
            "messages": self.messages,
            "converged": self.converged,
            "best_effort": self.best_effort,
            "other_status": self.other_status,
            "max_residual_m": self.max_residual_m,
            "out_of_order": self.out_of_order,
            "errors": self.errors,
        })
    }
}

async fn batch_ik(channel: Channel, auth: BearerAuth) -> Result<BatchStats, BoxError> {
    use prost::Message as _;
    let t_build = Instant::now();
    let model = HandModel::default_median_male();
    let m = model.modality(Modality::Circular);
    let problems: Vec<proto::IkProblem> = (0..PAPER_GRID_LEN)
        .map(|i| {
            let theta = m
                .joint_angles(&paper_grid_q(&model, i))
                .map_err(|e| format!("paper grid point {i} is outside the range of motion: {e}"))?;
            let p = model.tip_position(Finger::Index, &theta);
            Ok(proto::IkProblem {
                targets: vec![proto::IkTarget {
                    finger: finger_to_proto(Finger::Index),
                    position: Some(proto::Vector3 { x: p.x, y: p.y, z: p.z }),
                    orientation: None,
                }],
                seed: Vec::new(),
            })
        })
        .collect::<Result<_, String>>()?;
    let request = proto::BatchInverseKinematicsRequest {
        model: Some(proto::ModelRef {
            source: Some(proto::model_ref::Source::InlineSpec(proto::ModelSpec {
                side: proto::Side::Right as i32,
                hand_length_m: 0.174,
                scaling_method: proto::ScalingMethod::Uniform as i32,
                ..Default::default()
            })),
        }),
        modality: proto::Modality::Circular as i32,
        problems,
        options: None,
    };
    let request_bytes = request.encoded_len();
    let build_ms = t_build.elapsed().as_secs_f64() * 1e3;
    let mut client = KinematicsServiceClient::with_interceptor(channel, auth)
        .max_encoding_message_size(MAX_MESSAGE)
        .max_decoding_message_size(MAX_MESSAGE);

    let mut s = BatchStats {
        request_bytes,
        build_ms,
        first_message_ms: 0.0,
        wall_ms: 0.0,
        messages: 0,
        results: 0,
        converged: 0,
        best_effort: 0,
        other_status: 0,
        max_residual_m: 0.0,
        first_residuals_m: Vec::new(),
        out_of_order: 0,
        errors: 0,
        first_error: None,
    };
    let t0 = Instant::now();
    let mut stream = match client.batch_inverse_kinematics(request).await {
        Ok(r) => r.into_inner(),
        Err(e) => {
            s.errors += 1;
            s.first_error = Some(format!("{:?}: {}", e.code(), e.message()));
            s.wall_ms = t0.elapsed().as_secs_f64() * 1e3;
            return Ok(s);
        }
    };
    while let Some(msg) = stream.next().await {
        match msg {
            Ok(msg) => {
                if s.messages == 0 {
                    s.first_message_ms = t0.elapsed().as_secs_f64() * 1e3;
                }
                s.messages += 1;
                if u64::from(msg.offset) != s.results {
                    s.out_of_order += 1;
                }
                for r in &msg.results {
                    match proto::IkStatus::try_from(r.status) {
                        Ok(proto::IkStatus::Converged) => s.converged += 1,
                        Ok(proto::IkStatus::BestEffort) => s.best_effort += 1,
                        _ => s.other_status += 1,
                    }
                    s.max_residual_m = s.max_residual_m.max(r.position_residual_m);
                    if s.first_residuals_m.len() < 5 {
                        s.first_residuals_m.push(r.position_residual_m);
                    }
                }
                s.results += msg.results.len() as u64;
            }
            Err(e) => {
                s.errors += 1;
                s.first_error
                    .get_or_insert_with(|| format!("{:?}: {}", e.code(), e.message()));
                break;
            }
        }
    }
    s.wall_ms = t0.elapsed().as_secs_f64() * 1e3;
    Ok(s)
}

// ---------------------------------------------------------------------------------------------
// live streams

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LiveKind {
    JointAngles,
    Fingertips,
    RandomFingertips,
    Landmarks,
}

impl LiveKind {
    fn name(self) -> &'static str {
        match self {
            LiveKind::JointAngles => "stream joint angles -> tips",
            LiveKind::Fingertips => "stream fingertips -> IK (smooth)",
            LiveKind::RandomFingertips => "stream fingertips -> IK (random)",
            LiveKind::Landmarks => "stream MediaPipe 21 -> fit",
        }
    }
}

/// The default model (what an inline uniform 174 mm spec builds).
fn live_model_ref() -> Option<proto::ModelRef> {
    Some(proto::ModelRef {
        source: Some(proto::model_ref::Source::InlineSpec(proto::ModelSpec {
            side: proto::Side::Right as i32,
            hand_length_m: 0.174,
            scaling_method: proto::ScalingMethod::Uniform as i32,
            ..Default::default()
        })),
    })
}

/// Frame `k` of a smooth 90 Hz trajectory (1 Hz movements over the middle 60 % of each range), or
/// of random poses.
fn live_pose(
    model: &HandModel,
    k: usize,
    random: Option<&mut rand::rngs::StdRng>,
) -> handmodel::kinematics::JointAngles {
    use rand::Rng as _;
    let m = model.modality(Modality::Circular);
    let t = k as f64 / 90.0;
    let mut rng = random;
    let q: Vec<f64> = m
        .bounds()
        .iter()
        .enumerate()
        .map(|(c, b)| {
            let (lo, hi) = (b.lower.value, b.upper.value);
            let u = match rng.as_deref_mut() {
                Some(r) => r.random_range(0.05..0.95),
                None => 0.5 + 0.3 * (std::f64::consts::TAU * t + 0.7 * c as f64).sin(),
            };
            lo + (hi - lo) * u
        })
        .collect();
    m.resolved().joint_angles(&q)
}

/// The start and `n` frames of one input kind.
fn live_frames(kind: LiveKind, n: usize) -> (proto::StreamKinematicsStart, Vec<proto::stream_frame::Input>) {
    use handmodel::kinematics::landmarks::LandmarkLayout;
    use proto::stream_frame::Input;
    use rand::SeedableRng as _;
    let model = HandModel::default_median_male();
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let input = match kind {
        LiveKind::JointAngles => proto::StreamInput::JointAngles,
        LiveKind::Fingertips | LiveKind::RandomFingertips => proto::StreamInput::Fingertips,
        LiveKind::Landmarks => proto::StreamInput::MediapipeHands,
    };
    let start = proto::StreamKinematicsStart {
        model: live_model_ref(),
        input: input as i32,
        fingertips: match kind {
            LiveKind::Fingertips | LiveKind::RandomFingertips => {
                Finger::ALL.iter().map(|f| finger_to_proto(*f)).collect()
            }
            LiveKind::JointAngles | LiveKind::Landmarks => Vec::new(),
        },
        include_tips: kind == LiveKind::JointAngles,
        include_coordinates: kind != LiveKind::JointAngles,
        ..Default::default()
    };
    let frames = (0..n)
        .map(|k| {
            let theta = live_pose(&model, k, (kind == LiveKind::RandomFingertips).then_some(&mut rng));
            match kind {
                LiveKind::JointAngles => Input::JointAngles(proto::JointAngleFrame {
                    values_rad: theta.0.to_vec(),
                }),
                LiveKind::Fingertips | LiveKind::RandomFingertips => Input::Fingertips(proto::FingertipFrame {
                    positions_m: Finger::ALL
                        .iter()
                        .flat_map(|f| {
                            let p = model.tip_position(*f, &theta);
                            [p.x, p.y, p.z]
                        })
                        .collect(),
                }),
                LiveKind::Landmarks => {
                    let layout = LandmarkLayout::MediaPipeHands;
                    let pose = model.forward(&theta);
                    Input::Skeleton(proto::SkeletonFrame {
                        points: layout.points(&pose)[..layout.count()]
                            .iter()
                            .flat_map(|p| [p.x, p.y + 0.1, p.z + 0.4])
                            .collect(),
                        weights: Vec::new(),
                    })
                }
            }
        })
        .collect();
    (start, frames)
}

fn live_request(seq: u64, input: proto::stream_frame::Input) -> proto::StreamKinematicsRequest {
    proto::StreamKinematicsRequest {
        message: Some(proto::stream_kinematics_request::Message::Frame(proto::StreamFrame {
            seq,
            device_time_s: seq as f64 / 90.0,
            input: Some(input),
        })),
    }
}

/// Opens a stream with `start`; its sender and answers, after the ready message.
async fn open_live(
    channel: &Channel,
    auth: &BearerAuth,
    start: proto::StreamKinematicsStart,
    buffer: usize,
) -> Result<
    (
        tokio::sync::mpsc::Sender<proto::StreamKinematicsRequest>,
        tonic::Streaming<proto::StreamKinematicsResponse>,
    ),
    BoxError,
> {
    let (tx, rx) = tokio::sync::mpsc::channel(buffer);
    tx.send(proto::StreamKinematicsRequest {
        message: Some(proto::stream_kinematics_request::Message::Start(start)),
    })
    .await?;
    let mut answers = KinematicsServiceClient::new(authed(channel, auth))
        .stream_kinematics(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    match answers.message().await? {
        Some(m) if m.ready.is_some() => Ok((tx, answers)),
        other => Err(format!("expected the stream's ready message, got {other:?}").into()),
    }
}

struct Throughput {
    kind: LiveKind,
    answers: u64,
    fps: f64,
    dropped: u64,
    max_residual: f64,
    error: Option<String>,
}

impl Throughput {
    fn line(&self) -> String {
        let mut s = format!(
            "{:<34} {:>9.0} frames/s  ({} answers)  dropped {}  max residual {:.2e}",
            self.kind.name(),
            self.fps,
            self.answers,
            self.dropped,
            self.max_residual
        );
        if let Some(e) = &self.error {
            s.push_str(&format!(" (error: {e})"));
        }
        s
    }

    fn json(&self) -> serde_json::Value {
        json!({
            "input": self.kind.name(),
            "answers": self.answers,
            "frames_per_s": self.fps,
            "dropped": self.dropped,
            "max_residual": self.max_residual,
            "error": self.error,
        })
    }
}

/// One stream replaying `kind`'s frames as fast as they are answered, `window` unanswered.
async fn stream_throughput(
    channel: &Channel,
    auth: &BearerAuth,
    kind: LiveKind,
    seconds: f64,
    window: u64,
) -> Result<Throughput, BoxError> {
    use std::sync::atomic::{AtomicU64, Ordering};
    let (start, frames) = live_frames(kind, 900);
    let (tx, mut answers) = open_live(channel, auth, start, window as usize + 1).await?;
    // Frames answered or dropped: the sender keeps sent - done <= window.
    let done = Arc::new(AtomicU64::new(0));
    let wake = Arc::new(tokio::sync::Notify::new());
    let stop = Instant::now() + Duration::from_secs_f64(seconds);
    let sender = {
        let (done, wake) = (done.clone(), wake.clone());
        tokio::spawn(async move {
            let mut seq = 0u64;
            while Instant::now() < stop {
                while seq - done.load(Ordering::Acquire) >= window {
                    let notified = wake.notified();
                    if seq - done.load(Ordering::Acquire) < window {
                        break;
                    }
                    notified.await;
                }
                let input = frames[seq as usize % frames.len()].clone();
                if tx.send(live_request(seq, input)).await.is_err() {
                    break;
                }
                seq += 1;
            }
            // Dropping the sender half-closes the stream: the server answers what is queued.
        })
    };
    let t0 = Instant::now();
    let mut t = Throughput {
        kind,
        answers: 0,
        fps: 0.0,
        dropped: 0,
        max_residual: 0.0,
        error: None,
    };
    loop {
        match answers.message().await {
            Ok(Some(m)) => {
                let mut n = 0;
                for a in &m.answers {
                    n += 1 + u64::from(a.dropped_frames);
                    t.dropped += u64::from(a.dropped_frames);
                    t.max_residual = t.max_residual.max(a.residual);
                }
                t.answers += m.answers.len() as u64;
                done.fetch_add(n, Ordering::AcqRel);
                wake.notify_one();
            }
            Ok(None) => break,
            Err(e) => {
                t.error = Some(format!("{:?}: {}", e.code(), e.message()));
                break;
            }
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    t.fps = t.answers as f64 / wall;
    let _ = sender.await;
    Ok(t)
}

struct FixedRate {
    streams: usize,
    hz: f64,
    answers: u64,
    dropped: u64,
    errors: u64,
    first_error: Option<String>,
    compute_p50_us: f64,
    compute_p99_us: f64,
    e2e_p50_us: f64,
    e2e_p99_us: f64,
    e2e_max_us: f64,
}

impl FixedRate {
    fn line(&self) -> String {
        let mut s = format!(
            "{} streams x {:.0} Hz joint angles: {} answers, dropped {}, server compute p50 {:.1} us p99 {:.1} us (target <= 1000), end to end p50 {:.0} us p99 {:.0} us (target <= 5000) max {:.0} us, errors {}",
            self.streams,
            self.hz,
            self.answers,
            self.dropped,
            self.compute_p50_us,
            self.compute_p99_us,
            self.e2e_p50_us,
            self.e2e_p99_us,
            self.e2e_max_us,
            self.errors
        );
        if let Some(e) = &self.first_error {
            s.push_str(&format!(" (first: {e})"));
        }
        s
    }

    fn json(&self) -> serde_json::Value {
        json!({
            "streams": self.streams,
            "hz": self.hz,
            "answers": self.answers,
            "dropped": self.dropped,
            "errors": self.errors,
            "compute_p50_us": self.compute_p50_us,
            "compute_p99_us": self.compute_p99_us,
            "e2e_p50_us": self.e2e_p50_us,
            "e2e_p99_us": self.e2e_p99_us,
            "e2e_max_us": self.e2e_max_us,
            "compute_p99_ok": self.compute_p99_us <= 1000.0,
            "e2e_p99_ok": self.e2e_p99_us <= 5000.0,
        })
    }
}

/// `streams` streams (two hands of streams / 2 patients) sending joint angles at `hz` each.
async fn fixed_rate(
    endpoint: &Endpoint,
    auth: &BearerAuth,
    streams: usize,
    hz: f64,
    seconds: f64,
) -> Result<FixedRate, BoxError> {
    let channel = endpoint.connect().await?;
    let (mut start, frames) = live_frames(LiveKind::JointAngles, 900);
    start.include_tips = true;
    let frames = Arc::new(frames);
    let mut tasks = Vec::with_capacity(streams);
    for s in 0..streams {
        let (tx, mut answers) = open_live(&channel, auth, start.clone(), 64).await?;
        let frames = frames.clone();
        tasks.push(tokio::spawn(async move {
            let n = (seconds * hz) as usize;
            // Send instants by seq, filled by the sender before the frame leaves.
            let sent: Arc<Vec<std::sync::OnceLock<Instant>>> =
                Arc::new((0..n).map(|_| std::sync::OnceLock::new()).collect());
            let sender = {
                let sent = sent.clone();
                tokio::spawn(async move {
                    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
                    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                    // Spread the streams over the period.
                    tokio::time::sleep(Duration::from_secs_f64(s as f64 / hz / streams as f64)).await;
                    for k in 0..n {
                        tick.tick().await;
                        let _ = sent[k].set(Instant::now());
                        if tx
                            .send(live_request(k as u64, frames[k % frames.len()].clone()))
                            .await
                            .is_err()
                        {
                            break;
                        }
                    }
                })
            };
            let mut compute = Vec::with_capacity(n);
            let mut e2e = Vec::with_capacity(n);
            let mut dropped = 0u64;
            let mut error = None;
            loop {
                match answers.message().await {
                    Ok(Some(m)) => {
                        let now = Instant::now();
                        for a in &m.answers {
                            dropped += u64::from(a.dropped_frames);
                            compute.push((a.server_compute_s * 1e9) as u64);
                            if let Some(t) = sent.get(a.seq as usize).and_then(|c| c.get()) {
                                e2e.push(now.duration_since(*t).as_nanos() as u64);
                            }
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        error = Some(format!("{:?}: {}", e.code(), e.message()));
                        break;
                    }
                }
            }
            let _ = sender.await;
            (compute, e2e, dropped, error)
        }));
    }
    let mut compute = Vec::new();
    let mut e2e = Vec::new();
    let mut r = FixedRate {
        streams,
        hz,
        answers: 0,
        dropped: 0,
        errors: 0,
        first_error: None,
        compute_p50_us: 0.0,
        compute_p99_us: 0.0,
        e2e_p50_us: 0.0,
        e2e_p99_us: 0.0,
        e2e_max_us: 0.0,
    };
    for t in tasks {
        match t.await {
            Ok((c, e, d, err)) => {
                compute.extend(c);
                e2e.extend(e);
                r.dropped += d;
                if let Some(err) = err {
                    r.errors += 1;
                    r.first_error.get_or_insert(err);
                }
            }
            Err(e) => {
                r.errors += 1;
                r.first_error.get_or_insert_with(|| format!("stream task failed: {e}"));
            }
        }
    }
    compute.sort_unstable();
    e2e.sort_unstable();
    let us = |ns: u64| ns as f64 / 1e3;
    r.answers = e2e.len() as u64;
    r.compute_p50_us = us(quantile(&compute, 0.50));
    r.compute_p99_us = us(quantile(&compute, 0.99));
    r.e2e_p50_us = us(quantile(&e2e, 0.50));
    r.e2e_p99_us = us(quantile(&e2e, 0.99));
    r.e2e_max_us = us(e2e.last().copied().unwrap_or(0));
    Ok(r)
}

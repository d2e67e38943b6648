//! `sessionload`: load generator for `SessionService`: session ingest, CloseSession and GetProgress.
//!
//! ```text
//! cargo run --release -p handmodel-tools --bin sessionload -- --addr HOST:PORT --key-file FILE \
//!     [--phases ingest,ingest16,close,progress] [--samples 600000]
//! ```
//!
//! Targets a running server (`scripts/sessionload.sh` starts one with `--synchronous-full`, no
//! effective rate limit and `--max-streams-per-clinic 32`) with the API key of `--key-file` (e.g.
//! the `<database>.key` the server's first start wrote) or `--api-key` / `HANDMODEL_API_KEY`.
//! It creates its own patients and a right-hand model version (hand length 18.5 cm), then runs
//! the phases in the order given:
//!
//! - `ingest`: one RecordSamples stream of a JOINT_ANGLES session (24 angles per sample at
//!   100 Hz) carrying `--samples` samples in chunks of `--chunk`, with `--window` chunks sent
//!   ahead of the acks; samples/s from the first send to the last ack (each ack comes after the
//!   server's commit). `--repeats` runs (a fresh session each), median.
//! - `ingest16`: the same total split over `--streams` concurrent streams (one session each) on
//!   `--channels` HTTP/2 connections; samples/s over the wall time of the slowest stream.
//! - `close`: `--close-sessions` sessions of `--close-samples` samples (30 min at 100 Hz)
//!   ingested as above, then CloseSession timed; median and max.
//! - `progress`: `--progress-sessions` closed sessions of one patient (`--progress-samples`
//!   each, start times one day apart, range of motion growing), then GetProgress of that patient
//!   (every metric) `--progress-calls` times in sequence; median and p95 latency. An error
//!   answer is reported as "not available" and the phase moves on.
//!
//! The samples are smooth and inside the anatomical limits: every 10 s a flexion-extension
//! repetition (raised cosine, 5 s) from near full extension, then 5 s of rest; abduction joints
//! move a little about their centre; the amplitude varies from one repetition to the next.
//!
//! Checked on the way: every ack's seq in order, not replayed, its running sample count, no
//! sample flagged outside the anatomical limits; after each stream GetSession's sample_count and
//! next_seq equal what was sent; a closed session is CLOSED with metrics over all its samples.
//! A table of the figures against the targets is printed, then one JSON line (the last line of
//! stdout). Exit code 1 when a check failed or a call errored (a missed target is reported, not
//! an error; so is a GetProgress that is not available).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use clap::Parser;
use handmodel::client::{AuthChannel, BearerAuth};
use handmodel::kinematics::{HandModel, JOINT_COUNT, JointId};
use handmodel::proto;
use handmodel::proto::model_service_client::ModelServiceClient;
use handmodel::proto::patient_service_client::PatientServiceClient;
use handmodel::proto::session_service_client::SessionServiceClient;
use handmodel_tools::run_load_tool;
use prost::Message as _;
use serde_json::json;
use tokio::sync::{Semaphore, mpsc};
use tokio_stream::StreamExt as _;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};

/// Largest message either way (a GetProgress answer over 100 sessions of every metric is large).
const MAX_MESSAGE: usize = 64 << 20;
/// Sampling rate of the generated sessions.
const RATE_HZ: f64 = 100.0;
/// One repetition every this many seconds: a movement of `MOVE_S`, then rest.
const CYCLE_S: f64 = 10.0;
const MOVE_S: f64 = 5.0;
const DAY_MICROS: i64 = 86_400 * 1_000_000;

const INGEST_TARGET: f64 = 200_000.0;
const CLOSE_TARGET_MS: f64 = 300.0;
const PROGRESS_TARGET_MS: f64 = 10.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Phase {
    Ingest,
    Ingest16,
    Close,
    Progress,
}

#[derive(Debug, Parser)]
#[command(name = "sessionload", about = "Load generator for handmodel's SessionService")]
struct Args {
    /// The server (HOST:PORT or a URI).
    #[arg(long)]
    addr: String,
    /// File holding the API key (e.g. the `<database>.key` the server's first start wrote).
    #[arg(long, conflicts_with = "api_key")]
    key_file: Option<PathBuf>,
    /// The API key itself (prefer --key-file: a command line is visible to others).
    #[arg(long, env = "HANDMODEL_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Phases, in order.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "ingest,ingest16,close,progress"
    )]
    phases: Vec<Phase>,
    /// Samples per ingest run (ingest: one stream; ingest16: split over the streams).
    #[arg(long, default_value_t = 600_000)]
    samples: u64,
    /// Samples per chunk.
    #[arg(long, default_value_t = 1_000)]
    chunk: usize,
    /// Chunks a stream sends ahead of its acks.
    #[arg(long, default_value_t = 8)]
    window: usize,
    /// Runs of ingest and of ingest16 (the median is reported).
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Concurrent streams of ingest16.
    #[arg(long, default_value_t = 16)]
    streams: usize,
    /// HTTP/2 connections the ingest16 streams are spread over.
    #[arg(long, default_value_t = 1)]
    channels: usize,
    /// Sessions closed in the close phase.
    #[arg(long, default_value_t = 5)]
    close_sessions: usize,
    /// Samples of each of them (30 min at 100 Hz).
    #[arg(long, default_value_t = 180_000)]
    close_samples: u64,
    /// Closed sessions behind the progress query.
    #[arg(long, default_value_t = 100)]
    progress_sessions: usize,
    /// Samples of each of them.
    #[arg(long, default_value_t = 2_000)]
    progress_samples: u64,
    /// Sequential GetProgress calls measured (after one warm-up call).
    #[arg(long, default_value_t = 200)]
    progress_calls: usize,
    /// Tokio worker threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

fn main() -> ExitCode {
    let args = Args::parse();
    if args.chunk == 0
        || args.window == 0
        || args.repeats == 0
        || args.streams == 0
        || args.channels == 0
        || args.samples == 0
        || args.close_sessions == 0
        || args.close_samples == 0
        || args.progress_sessions == 0
        || args.progress_samples == 0
        || args.progress_calls == 0
    {
        eprintln!("sessionload: every count must be >= 1");
        return ExitCode::from(2);
    }
    let threads = args.threads;
    run_load_tool("sessionload", threads, run(args))
}

fn read_key(args: &Args) -> Result<(String, String), BoxError> {
    match (&args.key_file, &args.api_key) {
        (Some(path), _) => {
            let key = std::fs::read_to_string(path).map_err(|e| format!("--key-file {}: {e}", path.display()))?;
            Ok((key.trim().to_owned(), path.display().to_string()))
        }
        (None, Some(key)) => Ok((key.trim().to_owned(), "--api-key / HANDMODEL_API_KEY".to_owned())),
        (None, None) => Err(
            "an API key is needed: --key-file PATH (e.g. the server's <database>.key) \
                             or --api-key / HANDMODEL_API_KEY"
                .into(),
        ),
    }
}

/// The 1-, 5- and 15-minute load averages (`/proc/loadavg`), for the record.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "n/a".to_owned())
}

fn status_text(s: &tonic::Status) -> String {
    format!("{:?}: {}", s.code(), s.message())
}

fn median(v: &[f64]) -> f64 {
    percentile(v, 0.5)
}

/// Nearest-rank percentile (`q` in [0, 1]); 0 for an empty slice.
fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = (q * s.len() as f64).ceil() as usize;
    s[rank.clamp(1, s.len()) - 1]
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

// ---------------------------------------------------------------------------------------------
// samples

/// Generates the joint angles of a session: per joint, the rest angle and the excursion of a
/// full repetition (amplitude 1).
struct Motion {
    rest: [f64; JOINT_COUNT],
    excursion: [f64; JOINT_COUNT],
}

impl Motion {
    fn new() -> Motion {
        let model = HandModel::default_median_male();
        let limits = model.limits();
        let mut rest = [0.0; JOINT_COUNT];
        let mut excursion = [0.0; JOINT_COUNT];
        for j in JointId::ALL {
            let (lo, hi) = limits.anatomical[j.index()];
            let range = hi - lo;
            let abduction = matches!(
                j,
                JointId::IndexMCP_AA
                    | JointId::MiddleMCP_AA
                    | JointId::RingMCP_AA
                    | JointId::LittleMCP_AA
                    | JointId::ThumbTMC_AA
            );
            if abduction {
                // A little about the centre.
                rest[j.index()] = lo + 0.5 * range - 0.05 * range;
                excursion[j.index()] = 0.1 * range;
            } else {
                // From near full extension to most of the flexion range.
                rest[j.index()] = lo + 0.1 * range;
                excursion[j.index()] = 0.8 * range;
            }
        }
        Motion { rest, excursion }
    }

    /// Amplitude of repetition `rep` (in (0, 1]): `base` with a small variation between
    /// repetitions.
    fn amplitude(base: f64, rep: u64) -> f64 {
        (base * (0.95 + 0.05 * (rep as f64 * 0.7).sin())).clamp(0.05, 1.0)
    }

    /// Samples `from..from + n` (sample k at t = k / 100 s) as a chunk of `session`.
    fn chunk(&self, session: &str, seq: u64, from: u64, n: usize, base_amplitude: f64) -> proto::SessionChunk {
        let mut t_s = Vec::with_capacity(n);
        let mut values = Vec::with_capacity(n * JOINT_COUNT);
        for k in from..from + n as u64 {
            let t = k as f64 / RATE_HZ;
            let rep = (t / CYCLE_S).floor();
            let tau = t - rep * CYCLE_S;
            // Raised cosine: 0 -> 1 -> 0 over MOVE_S (smooth flexion and extension), then rest.
            let s = if tau < MOVE_S {
                0.5 * (1.0 - (2.0 * std::f64::consts::PI * tau / MOVE_S).cos())
            } else {
                0.0
            };
            let a = s * Motion::amplitude(base_amplitude, rep as u64);
            t_s.push(t);
            for j in 0..JOINT_COUNT {
                values.push(self.rest[j] + a * self.excursion[j]);
            }
        }
        proto::SessionChunk {
            session: session.to_owned(),
            seq,
            t_s,
            values,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// setup

type Sessions = SessionServiceClient<AuthChannel>;

fn sessions_client(channel: &Channel, auth: &BearerAuth) -> Sessions {
    SessionServiceClient::with_interceptor(channel.clone(), auth.clone())
        .max_decoding_message_size(MAX_MESSAGE)
        .max_encoding_message_size(MAX_MESSAGE)
}

/// A patient with a right-hand model version.
async fn new_patient(channel: &Channel, auth: &BearerAuth, label: &str) -> Result<String, BoxError> {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let patient = PatientServiceClient::with_interceptor(channel.clone(), auth.clone())
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: format!("sessionload-{label}-{}-{nanos}", std::process::id()),
                dominant_side: proto::Side::Right as i32,
                ..Default::default()
            }),
        })
        .await
        .map_err(|s| format!("CreatePatient: {}", status_text(&s)))?
        .into_inner();
    ModelServiceClient::with_interceptor(channel.clone(), auth.clone())
        .create_model_version(proto::CreateModelVersionRequest {
            parent: patient.name.clone(),
            request_id: String::new(),
            spec: Some(proto::ModelSpec {
                side: proto::Side::Right as i32,
                hand_length_m: 0.185,
                ..Default::default()
            }),
            changed_by: "sessionload".to_owned(),
            reason: "session load test".to_owned(),
        })
        .await
        .map_err(|s| format!("CreateModelVersion: {}", status_text(&s)))?;
    Ok(patient.name)
}

/// Starts a JOINT_ANGLES session of the circular grasp on the patient's latest right-hand model.
async fn start_session(client: &mut Sessions, patient: &str, start_micros: Option<i64>) -> Result<String, BoxError> {
    let start_time = start_micros.map(|us| prost_types::Timestamp {
        seconds: us.div_euclid(1_000_000),
        nanos: (us.rem_euclid(1_000_000) * 1000) as i32,
    });
    let s = client
        .start_session(proto::StartSessionRequest {
            parent: patient.to_owned(),
            request_id: String::new(),
            model_version: String::new(),
            side: proto::Side::Right as i32,
            modality: proto::Modality::Circular as i32,
            exercise: "fist-open".to_owned(),
            start_time,
            sample_kind: proto::SampleKind::JointAngles as i32,
            fingertips: Vec::new(),
            imu_sensors: Vec::new(),
        })
        .await
        .map_err(|s| format!("StartSession: {}", status_text(&s)))?
        .into_inner();
    if s.sample_width != JOINT_COUNT as u32 {
        return Err(format!("StartSession: sample_width {} (expected {JOINT_COUNT})", s.sample_width).into());
    }
    Ok(s.name)
}

// ---------------------------------------------------------------------------------------------
// one ingest stream

/// What one RecordSamples stream did.
#[derive(Debug, Default)]
struct StreamRun {
    samples: u64,
    chunks: u64,
    /// From just before the first chunk was built to the last ack.
    wall: Duration,
    /// When the last ack arrived.
    last_ack: Option<Instant>,
    /// Times between consecutive acks (the server's cost per chunk once the pipe is full), ms.
    ack_gaps_ms: Vec<f64>,
    /// Failed checks (empty: all passed).
    problems: Vec<String>,
}

/// Streams `total` samples into `session` with `window` chunks in flight and checks every ack
/// and, at the end, the session's counters.
async fn ingest_stream(
    mut client: Sessions,
    motion: Arc<Motion>,
    session: String,
    total: u64,
    chunk: usize,
    window: usize,
    amplitude: f64,
) -> StreamRun {
    let chunks = total.div_ceil(chunk as u64);
    let mut run = StreamRun {
        samples: total,
        chunks,
        ..StreamRun::default()
    };
    // The window: a permit per chunk in flight, given back by its ack.
    let permits = Arc::new(Semaphore::new(window));
    let (tx, rx) = mpsc::channel::<proto::SessionChunk>(window);
    let t0 = Instant::now();
    let sender = {
        let permits = permits.clone();
        let session = session.clone();
        tokio::spawn(async move {
            for seq in 0..chunks {
                let Ok(permit) = permits.acquire().await else {
                    return;
                };
                permit.forget();
                let from = seq * chunk as u64;
                let n = (total - from).min(chunk as u64) as usize;
                if tx.send(motion.chunk(&session, seq, from, n, amplitude)).await.is_err() {
                    return;
                }
            }
        })
    };
    let mut acks = match client.record_samples(ReceiverStream::new(rx)).await {
        Ok(r) => r.into_inner(),
        Err(s) => {
            sender.abort();
            run.problems.push(format!("RecordSamples: {}", status_text(&s)));
            return run;
        }
    };
    let mut expected = 0u64;
    let mut last_ack: Option<Instant> = None;
    let mut outside = 0u64;
    while let Some(message) = acks.next().await {
        let ack = match message {
            Ok(a) => a,
            Err(s) => {
                run.problems
                    .push(format!("RecordSamples after {expected} acks: {}", status_text(&s)));
                break;
            }
        };
        let now = Instant::now();
        if let Some(prev) = last_ack {
            run.ack_gaps_ms.push((now - prev).as_secs_f64() * 1e3);
        }
        last_ack = Some(now);
        let count = ((expected + 1) * chunk as u64).min(total);
        if ack.seq != expected && run.problems.len() < 5 {
            run.problems
                .push(format!("ack {expected}: seq {} (out of order)", ack.seq));
        }
        if ack.replayed && run.problems.len() < 5 {
            run.problems.push(format!("ack {}: replayed on a first send", ack.seq));
        }
        if ack.session_sample_count != count && run.problems.len() < 5 {
            run.problems.push(format!(
                "ack {}: session_sample_count {} (expected {count})",
                ack.seq, ack.session_sample_count
            ));
        }
        outside += u64::from(ack.outside_anatomical);
        expected += 1;
        permits.add_permits(1);
        if expected == chunks {
            run.wall = now - t0;
            run.last_ack = Some(now);
            break;
        }
    }
    if expected < chunks {
        run.wall = t0.elapsed();
        run.problems.push(format!("{expected} acks for {chunks} chunks"));
    }
    // No more chunks (this also frees a sender still waiting for the window after a failure);
    // the end of the request stream ends the call: wait for the server's end of it.
    permits.close();
    if expected < chunks {
        // After a failed call the sender may wait on a full channel nobody reads.
        sender.abort();
    }
    let _ = sender.await;
    while let Some(message) = acks.next().await {
        match message {
            Ok(a) => run
                .problems
                .push(format!("an ack after the last chunk (seq {})", a.seq)),
            Err(s) => run.problems.push(format!("RecordSamples end: {}", status_text(&s))),
        }
    }
    if outside > 0 {
        run.problems.push(format!(
            "{outside} samples flagged outside the anatomical limits (none expected)"
        ));
    }
    match client
        .get_session(proto::GetSessionRequest { name: session.clone() })
        .await
    {
        Ok(s) => {
            let s = s.into_inner();
            if s.sample_count != total || s.next_seq != chunks {
                run.problems.push(format!(
                    "GetSession {session}: sample_count {} next_seq {} (sent {total} samples in {chunks} chunks)",
                    s.sample_count, s.next_seq
                ));
            }
        }
        Err(s) => run.problems.push(format!("GetSession: {}", status_text(&s))),
    }
    run
}

// ---------------------------------------------------------------------------------------------
// phases

/// One row of the final table.
struct Row {
    phase: String,
    figure: String,
    target: String,
    verdict: String,
}

struct Ctx {
    channels: Vec<Channel>,
    auth: BearerAuth,
    motion: Arc<Motion>,
    /// Patient of the ingest and close sessions.
    patient: String,
}

impl Ctx {
    fn client(&self, i: usize) -> Sessions {
        sessions_client(&self.channels[i % self.channels.len()], &self.auth)
    }
}

/// The ack gaps of a stream: their median and tail, and the stalls (gaps above 5 x the median,
/// e.g. a commit that ran a WAL checkpoint) with their share of the wall time.
fn gap_summary(run: &StreamRun) -> String {
    let g = &run.ack_gaps_ms;
    let p50 = median(g);
    let stalls: Vec<f64> = g.iter().copied().filter(|x| *x > 5.0 * p50).collect();
    let wall_ms = run.wall.as_secs_f64() * 1e3;
    format!(
        "ack gap mean {:.2} ms, p50 {p50:.2} ms, p95 {:.2} ms, max {:.2} ms; {} stalls > 5 x p50 ({:.0} % of the wall)",
        wall_ms / run.chunks.max(1) as f64,
        percentile(g, 0.95),
        max(g),
        stalls.len(),
        100.0 * stalls.iter().sum::<f64>() / wall_ms.max(1e-9)
    )
}

fn verdict(pass: bool) -> String {
    if pass { "PASS" } else { "BELOW TARGET" }.to_owned()
}

async fn phase_ingest(
    ctx: &Ctx,
    args: &Args,
    problems: &mut Vec<String>,
) -> Result<(Row, serde_json::Value), BoxError> {
    let mut rates = Vec::new();
    let mut gaps = Vec::new();
    for r in 0..args.repeats {
        let mut client = ctx.client(0);
        let session = start_session(&mut client, &ctx.patient, None).await?;
        let run = ingest_stream(
            client,
            ctx.motion.clone(),
            session,
            args.samples,
            args.chunk,
            args.window,
            0.9,
        )
        .await;
        let rate = run.samples as f64 / run.wall.as_secs_f64();
        println!(
            "  ingest run {}: {} samples in {} chunks, {:.3} s: {rate:.0} samples/s; {}; checks {}",
            r + 1,
            run.samples,
            run.chunks,
            run.wall.as_secs_f64(),
            gap_summary(&run),
            if run.problems.is_empty() { "ok" } else { "FAILED" }
        );
        for p in &run.problems {
            println!("    problem: {p}");
        }
        problems.extend(run.problems.iter().map(|p| format!("ingest: {p}")));
        rates.push(rate);
        gaps.push(median(&run.ack_gaps_ms));
    }
    let m = median(&rates);
    let each: Vec<String> = rates.iter().map(|r| format!("{r:.0}")).collect();
    Ok((
        Row {
            phase: "ingest (1 stream)".to_owned(),
            figure: format!("{m:.0} samples/s (median of {})", each.join(", ")),
            target: ">= 200,000 samples/s".to_owned(),
            verdict: verdict(m >= INGEST_TARGET),
        },
        json!({"samples": args.samples, "rates": rates, "median": m, "ack_gap_median_ms": gaps}),
    ))
}

async fn phase_ingest16(
    ctx: &Ctx,
    args: &Args,
    problems: &mut Vec<String>,
) -> Result<(Row, serde_json::Value), BoxError> {
    let streams = args.streams;
    let mut rates = Vec::new();
    for r in 0..args.repeats {
        // Sessions first, so that only the streams are timed.
        let mut names = Vec::with_capacity(streams);
        for i in 0..streams {
            names.push(start_session(&mut ctx.client(i), &ctx.patient, None).await?);
        }
        // The total split as evenly as whole samples allow.
        let base = args.samples / streams as u64;
        let extra = args.samples % streams as u64;
        let t0 = Instant::now();
        let mut tasks = Vec::with_capacity(streams);
        for (i, name) in names.into_iter().enumerate() {
            let total = base + u64::from((i as u64) < extra);
            tasks.push(tokio::spawn(ingest_stream(
                ctx.client(i),
                ctx.motion.clone(),
                name,
                total,
                args.chunk,
                args.window,
                0.9,
            )));
        }
        let mut runs = Vec::with_capacity(streams);
        for t in tasks {
            runs.push(t.await?);
        }
        // From the start of the first stream to the last ack of the slowest.
        let wall = runs
            .iter()
            .map(|x| x.last_ack.map_or(x.wall, |at| at - t0))
            .max()
            .unwrap_or_default();
        let samples: u64 = runs.iter().map(|x| x.samples).sum();
        let rate = samples as f64 / wall.as_secs_f64();
        let walls: Vec<f64> = runs.iter().map(|x| x.wall.as_secs_f64()).collect();
        let failed: Vec<&String> = runs.iter().flat_map(|x| x.problems.iter()).collect();
        println!(
            "  ingest16 run {}: {samples} samples over {streams} streams ({} connection(s)), {:.3} s: {rate:.0} \
             samples/s; per-stream wall {:.3}-{:.3} s; checks {}",
            r + 1,
            ctx.channels.len(),
            wall.as_secs_f64(),
            walls.iter().copied().fold(f64::INFINITY, f64::min),
            max(&walls),
            if failed.is_empty() { "ok" } else { "FAILED" }
        );
        for p in failed.iter().take(10) {
            println!("    problem: {p}");
        }
        problems.extend(failed.iter().map(|p| format!("ingest16: {p}")));
        rates.push(rate);
    }
    let m = median(&rates);
    let each: Vec<String> = rates.iter().map(|r| format!("{r:.0}")).collect();
    Ok((
        Row {
            phase: format!("ingest ({streams} streams)"),
            figure: format!("{m:.0} samples/s (median of {})", each.join(", ")),
            target: ">= 200,000 samples/s".to_owned(),
            verdict: verdict(m >= INGEST_TARGET),
        },
        json!({"samples": args.samples, "streams": streams, "channels": ctx.channels.len(), "rates": rates, "median": m}),
    ))
}

async fn phase_close(ctx: &Ctx, args: &Args, problems: &mut Vec<String>) -> Result<(Row, serde_json::Value), BoxError> {
    let mut times = Vec::new();
    for r in 0..args.close_sessions {
        let mut client = ctx.client(0);
        let session = start_session(&mut client, &ctx.patient, None).await?;
        let run = ingest_stream(
            client.clone(),
            ctx.motion.clone(),
            session.clone(),
            args.close_samples,
            args.chunk,
            args.window,
            0.8,
        )
        .await;
        let mut local = run.problems.clone();
        let t0 = Instant::now();
        let closed = client
            .close_session(proto::CloseSessionRequest { name: session.clone() })
            .await;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        match closed {
            Ok(s) => {
                let s = s.into_inner();
                let metrics_samples = s.metrics.as_ref().map(|m| m.sample_count);
                if s.state != proto::SessionState::Closed as i32
                    || s.sample_count != args.close_samples
                    || metrics_samples != Some(args.close_samples)
                {
                    local.push(format!(
                        "CloseSession {session}: state {} sample_count {} metrics over {metrics_samples:?} samples \
                         (expected CLOSED, {})",
                        s.state, s.sample_count, args.close_samples
                    ));
                }
                times.push(ms);
            }
            Err(s) => local.push(format!("CloseSession: {}", status_text(&s))),
        }
        println!(
            "  close {}: {} samples ingested in {:.3} s ({:.0} samples/s), CloseSession {ms:.1} ms; checks {}",
            r + 1,
            run.samples,
            run.wall.as_secs_f64(),
            run.samples as f64 / run.wall.as_secs_f64(),
            if local.is_empty() { "ok" } else { "FAILED" }
        );
        for p in &local {
            println!("    problem: {p}");
        }
        problems.extend(local.into_iter().map(|p| format!("close: {p}")));
    }
    let (m, mx) = (median(&times), max(&times));
    let each: Vec<String> = times.iter().map(|t| format!("{t:.0}")).collect();
    Ok((
        Row {
            phase: format!("close ({} samples)", args.close_samples),
            figure: if times.is_empty() {
                "no session closed".to_owned()
            } else {
                format!("median {m:.1} ms, max {mx:.1} ms ({} ms)", each.join(", "))
            },
            target: "<= 300 ms incl. metrics".to_owned(),
            // Judged on the median; a max above the target is said.
            verdict: if times.is_empty() {
                "FAILED".to_owned()
            } else if m <= CLOSE_TARGET_MS && mx > CLOSE_TARGET_MS {
                "PASS (median; max above)".to_owned()
            } else {
                verdict(m <= CLOSE_TARGET_MS)
            },
        },
        json!({"samples": args.close_samples, "close_ms": times, "median_ms": m, "max_ms": if times.is_empty() { 0.0 } else { mx }}),
    ))
}

async fn phase_progress(
    ctx: &Ctx,
    args: &Args,
    problems: &mut Vec<String>,
) -> Result<(Row, serde_json::Value), BoxError> {
    let patient = new_patient(&ctx.channels[0], &ctx.auth, "progress").await?;
    let n = args.progress_sessions;
    // One session a day, the last one yesterday; the range of motion grows from 60 % to 90 %.
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as i64)
        .unwrap_or(0);
    let first_day = now - (n as i64 + 1) * DAY_MICROS;
    let t_setup = Instant::now();
    let mut client = ctx.client(0);
    let mut local = Vec::new();
    for d in 0..n {
        let amplitude = 0.6 + 0.3 * d as f64 / (n.max(2) - 1) as f64;
        let session = start_session(&mut client, &patient, Some(first_day + d as i64 * DAY_MICROS)).await?;
        let run = ingest_stream(
            client.clone(),
            ctx.motion.clone(),
            session.clone(),
            args.progress_samples,
            args.chunk,
            args.window,
            amplitude,
        )
        .await;
        local.extend(run.problems);
        match client
            .close_session(proto::CloseSessionRequest { name: session.clone() })
            .await
        {
            Ok(s) if s.get_ref().state == proto::SessionState::Closed as i32 => {}
            Ok(s) => local.push(format!("CloseSession {session}: state {}", s.get_ref().state)),
            Err(s) => local.push(format!("CloseSession: {}", status_text(&s))),
        }
    }
    println!(
        "  progress setup: {n} closed sessions of {} samples, one a day, in {:.1} s; checks {}",
        args.progress_samples,
        t_setup.elapsed().as_secs_f64(),
        if local.is_empty() { "ok" } else { "FAILED" }
    );
    for p in local.iter().take(10) {
        println!("    problem: {p}");
    }
    problems.extend(local.into_iter().map(|p| format!("progress: {p}")));

    let request = proto::GetProgressRequest {
        parent: patient.clone(),
        side: proto::Side::Right as i32,
        ..Default::default()
    };
    // Warm-up call; an error answer means the RPC is not available (yet).
    let first = match client.get_progress(request.clone()).await {
        Ok(r) => r.into_inner(),
        Err(s) => {
            let text = status_text(&s);
            println!("  progress: GetProgress NOT AVAILABLE ({text}); latency not measured");
            return Ok((
                Row {
                    phase: format!("progress ({n} sessions)"),
                    figure: format!("not available: {text}"),
                    target: "<= 10 ms median".to_owned(),
                    verdict: "NOT MEASURED".to_owned(),
                },
                json!({"available": false, "error": text, "sessions": n}),
            ));
        }
    };
    let answer_bytes = first.encoded_len();
    let points: usize = first.series.iter().map(|s| s.points.len()).sum();
    if first.session_count != n as u32 {
        problems.push(format!(
            "progress: GetProgress session_count {} (expected {n})",
            first.session_count
        ));
    }
    let mut latencies = Vec::with_capacity(args.progress_calls);
    let mut errors = 0u64;
    for _ in 0..args.progress_calls {
        let t0 = Instant::now();
        match client.get_progress(request.clone()).await {
            Ok(_) => latencies.push(t0.elapsed().as_secs_f64() * 1e3),
            Err(s) => {
                if errors == 0 {
                    problems.push(format!("progress: GetProgress: {}", status_text(&s)));
                }
                errors += 1;
            }
        }
    }
    let (p50, p95) = (median(&latencies), percentile(&latencies, 0.95));
    println!(
        "  progress: {} calls: p50 {p50:.2} ms, p95 {p95:.2} ms, max {:.2} ms; answer {} series, {points} points, \
         {answer_bytes} B, session_count {}; errors {errors}",
        latencies.len(),
        max(&latencies),
        first.series.len(),
        first.session_count
    );
    Ok((
        Row {
            phase: format!("progress ({n} sessions)"),
            figure: format!("median {p50:.2} ms, p95 {p95:.2} ms ({} series)", first.series.len()),
            target: "<= 10 ms median".to_owned(),
            verdict: verdict(!latencies.is_empty() && p50 <= PROGRESS_TARGET_MS),
        },
        json!({"available": true, "sessions": n, "calls": latencies.len(), "p50_ms": p50, "p95_ms": p95,
               "series": first.series.len(), "points": points, "answer_bytes": answer_bytes, "errors": errors}),
    ))
}

async fn run(args: Args) -> Result<bool, BoxError> {
    let (api_key, key_source) = read_key(&args)?;
    let auth = BearerAuth::new(&api_key)
        .ok_or_else(|| format!("the API key from {key_source} is not a valid header value"))?;
    let uri = if args.addr.contains("://") {
        args.addr.clone()
    } else {
        format!("http://{}", args.addr)
    };
    let endpoint = Endpoint::from_shared(uri)?;
    let mut channels = Vec::with_capacity(args.channels);
    for _ in 0..args.channels {
        channels.push(endpoint.connect().await?);
    }
    let patient = new_patient(&channels[0], &auth, "ingest").await?;
    let ctx = Ctx {
        channels,
        auth,
        motion: Arc::new(Motion::new()),
        patient,
    };
    println!(
        "sessionload: server {}, API key from {key_source}, {} cores, load average {}; chunks of {} samples x {} \
         angles, window {}, {} samples per ingest run, {} run(s)",
        args.addr,
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        load_average(),
        args.chunk,
        JOINT_COUNT,
        args.window,
        args.samples,
        args.repeats
    );

    let mut rows = Vec::new();
    let mut report = serde_json::Map::new();
    report.insert("addr".into(), json!(args.addr));
    report.insert("chunk".into(), json!(args.chunk));
    report.insert("window".into(), json!(args.window));
    report.insert("load_average_start".into(), json!(load_average()));
    let mut problems = Vec::new();
    for phase in &args.phases {
        println!("phase {phase:?} (load average {}):", load_average());
        let t0 = Instant::now();
        let (row, value) = match phase {
            Phase::Ingest => phase_ingest(&ctx, &args, &mut problems).await?,
            Phase::Ingest16 => phase_ingest16(&ctx, &args, &mut problems).await?,
            Phase::Close => phase_close(&ctx, &args, &mut problems).await?,
            Phase::Progress => phase_progress(&ctx, &args, &mut problems).await?,
        };
        println!("  ({:.1} s)", t0.elapsed().as_secs_f64());
        report.insert(format!("{phase:?}").to_lowercase(), value);
        rows.push(row);
    }
    let end_load = load_average();
    report.insert("load_average_end".into(), json!(end_load));

    println!();
    println!("summary (load average at the end {end_load}):");
    let widths = [
        rows.iter().map(|r| r.phase.len()).max().unwrap_or(0).max(5),
        rows.iter().map(|r| r.figure.len()).max().unwrap_or(0).max(8),
        rows.iter().map(|r| r.target.len()).max().unwrap_or(0).max(6),
    ];
    println!(
        "  {:<w0$}  {:<w1$}  {:<w2$}  result",
        "phase",
        "measured",
        "target",
        w0 = widths[0],
        w1 = widths[1],
        w2 = widths[2]
    );
    for r in &rows {
        println!(
            "  {:<w0$}  {:<w1$}  {:<w2$}  {}",
            r.phase,
            r.figure,
            r.target,
            r.verdict,
            w0 = widths[0],
            w1 = widths[1],
            w2 = widths[2]
        );
    }
    let ok = problems.is_empty();
    println!(
        "  correctness checks (ack order and counts, stored sample counts, closed sessions): {}",
        if ok {
            "all passed".to_owned()
        } else {
            format!("{} FAILED", problems.len())
        }
    );
    for p in problems.iter().take(20) {
        println!("    {p}");
    }
    report.insert("problems".into(), json!(problems));
    report.insert("ok".into(), json!(ok));
    println!("{}", serde_json::Value::Object(report));
    Ok(ok)
}

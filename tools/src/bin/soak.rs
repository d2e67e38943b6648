//! `soak`: soak test of a running server with several clinics' API keys.
//!
//! ```text
//! soak --addr 127.0.0.1:PORT --keys-dir DIR [--clients 64] [--seconds 60]
//! soak --addr 127.0.0.1:PORT --key-file A.key --key-file B.key ... [--clients 64] [--seconds 60]
//! ```
//!
//! Each key is one clinic (keys of distinct clinics with read-write role; `scripts/soak.sh` sets
//! up a fresh server and four clinics). `--clients` tokio tasks, spread evenly over the clinics
//! and sharing `--channels-per-clinic` HTTP/2 connections per clinic, run a mix of operations for
//! `--seconds`:
//!
//! * writes on the task's own patients: CreatePatient (unique clinic_reference, a request_id
//!   UUID; sometimes sent again with the same request_id, which must answer the same patient),
//!   UpdatePatient with the etag (sometimes first with a stale etag, which must answer ABORTED
//!   ETAG_MISMATCH), CreateModelVersion from a hand length (versions must number 1, 2, 3, ...;
//!   sometimes retried with the same request_id), occasionally DeletePatient (then GetPatient
//!   must answer NOT_FOUND);
//! * creates that reuse a request_id another clinic used: they must create a new resource of
//!   this clinic, never answer the other clinic's;
//! * reads: GetPatient / GetModelVersion of its own resources (every field as last written),
//!   ListPatients pages (each listed patient must be one this clinic created, and the task's own
//!   ones must show their latest state), ForwardKinematics on its own versions, by name and as
//!   the latest of a side (fingertips compared with the model computed locally);
//! * leak probes with another clinic's ids: GetPatient, GetModelVersion, GetLatestModelVersion,
//!   ListModelVersions, ForwardKinematics, UpdatePatient, DeletePatient, CreateModelVersion must
//!   all answer NOT_FOUND with reason PATIENT_NOT_FOUND (the answer for an id that never
//!   existed; ABORTED, ALREADY_EXISTS or another NOT_FOUND reason would tell it exists).
//!
//! With `--fanout N`, one task per clinic also sends N GetPatient calls at once every
//! `--fanout-every-s` seconds (more than the server's burst, so the rate limit is hit even when
//! the steady load stays under it, e.g. on a debug build).
//!
//! RESOURCE_EXHAUSTED with ErrorInfo reason RATE_LIMITED is counted; the task sleeps for the
//! RetryInfo delay (plus a random extra that grows with each refusal of the same call, so the
//! clinic's tasks do not all come back at once) and sends the same request again (a create with
//! the same request_id). Any other unexpected answer is an error.
//!
//! Afterwards, per clinic: all patients are listed (every page) and every acknowledged write
//! must be there in its latest acknowledged state (deleted patients absent), with exactly the
//! acknowledged model versions, and nothing of another clinic.
//!
//! A summary is printed, then one JSON line (the last line of stdout). Exit code 0 when there
//! were no errors, leaks or missing writes, 1 otherwise, 2 for bad arguments.

use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use clap::Parser;
use handmodel::api::convert::{finger_to_proto, model_spec};
use handmodel::calibration::scaling::build_model;
use handmodel::client::{BearerAuth, Clients};
use handmodel::kinematics::{Finger, Modality};
use handmodel::proto;
use handmodel_tools::run_load_tool;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde_json::json;
use tonic::transport::Endpoint;
use tonic::{Code, Status};
use tonic_types::StatusExt;

/// Locking the shared bookkeeping. A poisoned lock only says that another task panicked while it
/// held it; the lists and counters inside are still the run's record, so they are used as they are.
trait Locked<T> {
    fn locked(&self) -> MutexGuard<'_, T>;
}

impl<T> Locked<T> for Mutex<T> {
    fn locked(&self) -> MutexGuard<'_, T> {
        self.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "soak",
    about = "Soak test of a running handmodel server with several clinics' keys"
)]
struct Args {
    /// Server address (HOST:PORT or a URI).
    #[arg(long)]
    addr: String,
    /// File holding one clinic's API key (repeat for each clinic).
    #[arg(long = "key-file")]
    key_files: Vec<PathBuf>,
    /// Directory whose `*.key` files are the clinics' API keys (one clinic per file).
    #[arg(long)]
    keys_dir: Option<PathBuf>,
    /// Concurrent client tasks, spread evenly over the clinics.
    #[arg(long, default_value_t = 64)]
    clients: usize,
    /// Seconds of mixed load (the final check comes after).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// HTTP/2 connections per clinic (the clinic's tasks share them).
    #[arg(long, default_value_t = 4)]
    channels_per_clinic: usize,
    /// Deadline of each call, seconds.
    #[arg(long, default_value_t = 10.0)]
    rpc_timeout_s: f64,
    /// Random seed (default: from the clock); printed so a run can be repeated.
    #[arg(long)]
    seed: Option<u64>,
    /// Fail unless at least one call was rate limited (proves the counting path ran).
    #[arg(long)]
    require_rate_limited: bool,
    /// Calls of one fan-out: one task per clinic sends this many GetPatient calls at once every
    /// --fanout-every-s seconds (first after min(5 s, half the run)); more than the server's
    /// rate-limit burst makes sure the rate-limit path is exercised. 0: no fan-outs.
    #[arg(long, default_value_t = 0)]
    fanout: usize,
    #[arg(long, default_value_t = 10.0)]
    fanout_every_s: f64,
    /// Stop early once this many errors were seen.
    #[arg(long, default_value_t = 500)]
    max_errors: u64,
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// The most problems printed in full.
const SHOWN_PROBLEMS: usize = 20;
/// Hand lengths of the created versions, millimetres.
const HAND_LENGTHS_MM: std::ops::RangeInclusive<u32> = 150..=220;
/// Fingertip positions may differ from the local computation by this much, metres.
const TIP_TOLERANCE_M: f64 = 1e-9;
/// A stored hand length may differ from the one sent by this much (JSON round trip), metres.
const LENGTH_TOLERANCE_M: f64 = 1e-12;
/// Largest message either way.
const MAX_MESSAGE: usize = 4 << 20;

fn main() -> ExitCode {
    let args = Args::parse();
    if args.clients == 0
        || args.channels_per_clinic == 0
        || !args.seconds.is_finite()
        || args.seconds <= 0.0
        || !args.rpc_timeout_s.is_finite()
        || args.rpc_timeout_s <= 0.0
        || !args.fanout_every_s.is_finite()
        || args.fanout_every_s <= 0.0
    {
        eprintln!(
            "soak: --clients and --channels-per-clinic must be >= 1, --seconds, --rpc-timeout-s and --fanout-every-s > 0"
        );
        return ExitCode::from(2);
    }
    let keys = match load_keys(&args) {
        Ok(k) => k,
        Err(e) => {
            eprintln!("soak: {e}");
            return ExitCode::from(2);
        }
    };
    run_load_tool("soak", None, run(args, keys))
}

/// (label, key) per clinic.
fn load_keys(args: &Args) -> Result<Vec<(String, String)>, String> {
    let mut files = args.key_files.clone();
    if let Some(dir) = &args.keys_dir {
        let entries = std::fs::read_dir(dir).map_err(|e| format!("--keys-dir {}: {e}", dir.display()))?;
        let mut found: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "key"))
            .collect();
        found.sort();
        if found.is_empty() {
            return Err(format!("--keys-dir {}: no *.key files", dir.display()));
        }
        files.extend(found);
    }
    if files.len() < 2 {
        return Err("at least two clinics' keys are needed (--key-file ... or --keys-dir)".to_owned());
    }
    let mut keys = Vec::new();
    for path in files {
        let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let key = text.trim().to_owned();
        if key.is_empty() || BearerAuth::new(&key).is_none() {
            return Err(format!("{}: not an API key", path.display()));
        }
        let label = path
            .file_name()
            .map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into_owned());
        keys.push((label, key));
    }
    let distinct: HashSet<&str> = keys.iter().map(|(_, k)| k.as_str()).collect();
    if distinct.len() != keys.len() {
        return Err("the same key is given twice".to_owned());
    }
    Ok(keys)
}

// ---------------------------------------------------------------------------------------------
// Operations and their statistics

macro_rules! ops {
    ($($name:ident),* $(,)?) => {
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        enum Op { $($name),* }
        impl Op {
            const ALL: &[Op] = &[$(Op::$name),*];
            fn name(self) -> &'static str {
                match self { $(Op::$name => stringify!($name)),* }
            }
        }
    };
}

ops!(
    CreatePatient,
    CreatePatientReplay,
    CreatePatientForeignRequestId,
    UpdatePatient,
    UpdatePatientStaleEtag,
    DeletePatient,
    GetDeletedPatient,
    GetPatient,
    FanOutGetPatient,
    ListPatients,
    CreateModelVersion,
    CreateModelVersionReplay,
    CreateModelVersionForeignRequestId,
    GetModelVersion,
    ForwardKinematics,
    ForwardKinematicsLatest,
    CrossGetPatient,
    CrossGetModelVersion,
    CrossGetLatestModelVersion,
    CrossListModelVersions,
    CrossForwardKinematics,
    CrossUpdatePatient,
    CrossDeletePatient,
    CrossCreateModelVersion,
    FinalListPatients,
    FinalListModelVersions,
    FinalGetDeleted,
);

/// Operations the load phase picks from, with weights.
const MIX: &[(Op, u32)] = &[
    (Op::CreatePatient, 16),
    (Op::CreatePatientForeignRequestId, 2),
    (Op::UpdatePatient, 16),
    (Op::DeletePatient, 3),
    (Op::GetPatient, 24),
    (Op::ListPatients, 12),
    (Op::CreateModelVersion, 14),
    (Op::CreateModelVersionForeignRequestId, 2),
    (Op::GetModelVersion, 14),
    (Op::ForwardKinematics, 14),
    (Op::ForwardKinematicsLatest, 10),
    (Op::CrossGetPatient, 12),
    (Op::CrossGetModelVersion, 8),
    (Op::CrossGetLatestModelVersion, 3),
    (Op::CrossListModelVersions, 3),
    (Op::CrossForwardKinematics, 6),
    (Op::CrossUpdatePatient, 3),
    (Op::CrossDeletePatient, 3),
    (Op::CrossCreateModelVersion, 3),
];

#[derive(Default, Clone)]
struct OpStats {
    /// Calls answered (anything but a rate-limit refusal).
    answers: u64,
    /// Calls refused by the rate limit (and sent again).
    rate_limited: u64,
    /// Latency of each answered call, microseconds.
    latencies_us: Vec<u32>,
}

#[derive(Clone)]
struct Stats(Vec<OpStats>);

impl Stats {
    fn new() -> Stats {
        Stats(vec![OpStats::default(); Op::ALL.len()])
    }

    fn get(&mut self, op: Op) -> &mut OpStats {
        &mut self.0[op as usize]
    }

    fn merge(&mut self, other: Stats) {
        for (a, b) in self.0.iter_mut().zip(other.0) {
            a.answers += b.answers;
            a.rate_limited += b.rate_limited;
            a.latencies_us.extend(b.latencies_us);
        }
    }
}

fn percentile_ms(sorted_us: &[u32], p: f64) -> f64 {
    if sorted_us.is_empty() {
        return 0.0;
    }
    let i = ((sorted_us.len() - 1) as f64 * p).round() as usize;
    f64::from(sorted_us[i]) / 1e3
}

// ---------------------------------------------------------------------------------------------
// Shared state

#[derive(Default)]
struct ClinicShared {
    /// Every patient this clinic created and was told about (deleted ones stay), and those it
    /// had before the soak.
    known: HashSet<String>,
    /// The created ones in order (the leak probes of the other clinics pick from them).
    patients: Vec<String>,
    /// Every model version acknowledged to this clinic.
    versions: Vec<String>,
    /// request_ids of acknowledged creates (patients, model versions).
    patient_request_ids: Vec<String>,
    version_request_ids: Vec<String>,
    /// Per other clinic: how many of this clinic's request_ids it has reused (each once).
    patient_ids_taken: Vec<usize>,
    version_ids_taken: Vec<usize>,
}

#[derive(Default)]
struct Problems {
    shown: Vec<String>,
}

struct Shared {
    clinics: Vec<Mutex<ClinicShared>>,
    /// The run's unique prefix of clinic references.
    run: String,
    answers: AtomicU64,
    rate_limited: AtomicU64,
    errors: AtomicU64,
    leaks: AtomicU64,
    missing: AtomicU64,
    problems: Mutex<Problems>,
    /// Listed names no task had registered yet (clinic, name): checked at the end.
    pending: Mutex<Vec<(usize, String)>>,
    stop: AtomicBool,
    max_errors: u64,
    /// Fingertip positions by (hand length mm, side): computed locally.
    tips: Tips,
}

/// Fingertip positions (finger as in the proto, metres) by (hand length mm, side).
type Tips = HashMap<(u32, i32), Vec<(i32, [f64; 3])>>;

#[derive(Clone, Copy)]
enum Kind {
    Error,
    Leak,
    Missing,
}

impl Shared {
    fn problem(&self, kind: Kind, clinic: usize, msg: String) {
        let (counter, label) = match kind {
            Kind::Error => (&self.errors, "ERROR"),
            Kind::Leak => (&self.leaks, "LEAK"),
            Kind::Missing => (&self.missing, "MISSING"),
        };
        let n = counter.fetch_add(1, Ordering::Relaxed) + 1;
        if matches!(kind, Kind::Error) && n >= self.max_errors {
            self.stop.store(true, Ordering::Relaxed);
        }
        let mut p = self.problems.locked();
        if p.shown.len() < SHOWN_PROBLEMS {
            let line = format!("{label} (clinic {clinic}): {msg}");
            eprintln!("soak: {line}");
            p.shown.push(line);
        }
    }

    /// Which clinic created this patient, if any did.
    fn owner_of(&self, name: &str) -> Option<usize> {
        self.clinics.iter().position(|c| c.locked().known.contains(name))
    }

    fn reference_prefix(&self, clinic: usize) -> String {
        format!("{}-c{clinic}-", self.run)
    }
}

fn describe(s: &Status) -> String {
    let reason = s
        .get_details_error_info()
        .map_or_else(|| "no ErrorInfo".to_owned(), |i| i.reason);
    format!("{:?} {reason}: {}", s.code(), s.message())
}

/// `Some(delay)` for a rate-limit refusal (`Some(None)`: without RetryInfo).
fn rate_limit(s: &Status) -> Option<Option<Duration>> {
    if s.code() != Code::ResourceExhausted {
        return None;
    }
    let info = s.get_details_error_info()?;
    if info.reason != "RATE_LIMITED" {
        return None;
    }
    Some(s.get_details_retry_info().and_then(|r| r.retry_delay))
}

// ---------------------------------------------------------------------------------------------
// Calls

/// One clinic's clients and the rate-limit handling around each call.
struct Caller {
    clinic: usize,
    clients: Clients,
    shared: Arc<Shared>,
    stats: Stats,
    rng: StdRng,
    /// Rate-limited calls are sent again until this instant.
    retry_until: Instant,
}

impl Caller {
    /// Another caller on the same channel, for concurrent calls (its stats are merged back).
    fn fork(&mut self) -> Caller {
        Caller {
            clinic: self.clinic,
            clients: self.clients.clone(),
            shared: self.shared.clone(),
            stats: Stats::new(),
            rng: StdRng::seed_from_u64(self.rng.random()),
            retry_until: self.retry_until,
        }
    }

    /// Sends the request `f` makes until it is not refused by the rate limit; its answer.
    async fn call<T, Fut>(&mut self, op: Op, mut f: impl FnMut(Clients) -> Fut) -> Result<T, Status>
    where
        Fut: Future<Output = Result<tonic::Response<T>, Status>>,
    {
        let mut refusals = 0u32;
        loop {
            let t0 = Instant::now();
            let result = f(self.clients.clone()).await;
            let elapsed = t0.elapsed();
            let status = match result {
                Ok(r) => {
                    self.answered(op, elapsed);
                    return Ok(r.into_inner());
                }
                Err(s) => s,
            };
            let Some(delay) = rate_limit(&status) else {
                self.answered(op, elapsed);
                return Err(status);
            };
            self.stats.get(op).rate_limited += 1;
            self.shared.rate_limited.fetch_add(1, Ordering::Relaxed);
            let delay = match delay {
                Some(d) => d,
                None => {
                    self.error(format!(
                        "{}: RATE_LIMITED without RetryInfo: {}",
                        op.name(),
                        describe(&status)
                    ));
                    Duration::from_millis(10)
                }
            };
            if Instant::now() + delay > self.retry_until {
                self.error(format!(
                    "{}: still rate limited at the end of the retry window: {}",
                    op.name(),
                    describe(&status)
                ));
                return Err(status);
            }
            // At least the advised delay; the clinic's other tasks got the same advice, so a
            // random extra that grows with each refusal of this call spreads them out.
            refusals = (refusals + 1).min(4);
            let extra = delay.mul_f64(self.rng.random_range(0.0..f64::from(1u32 << refusals)));
            tokio::time::sleep(delay + extra).await;
        }
    }

    fn answered(&mut self, op: Op, elapsed: Duration) {
        let s = self.stats.get(op);
        s.answers += 1;
        s.latencies_us
            .push(elapsed.as_micros().min(u128::from(u32::MAX)) as u32);
        self.shared.answers.fetch_add(1, Ordering::Relaxed);
    }

    fn error(&self, msg: String) {
        self.shared.problem(Kind::Error, self.clinic, msg);
    }

    fn leak(&self, msg: String) {
        self.shared.problem(Kind::Leak, self.clinic, msg);
    }

    fn missing(&self, msg: String) {
        self.shared.problem(Kind::Missing, self.clinic, msg);
    }

    fn failed(&self, op: Op, what: &str, s: &Status) {
        self.error(format!("{}: {what}: {}", op.name(), describe(s)));
    }

    /// The answer to a request about another clinic's patient (`what`) must be NOT_FOUND with
    /// reason PATIENT_NOT_FOUND, as for a patient that never existed.
    fn expect_not_found<T>(&self, op: Op, what: &str, r: Result<T, Status>) {
        match r {
            Ok(_) => self.leak(format!("{}: {what}: answered OK", op.name())),
            Err(s) if s.code() == Code::NotFound => {
                let reason = s.get_details_error_info().map(|i| i.reason).unwrap_or_default();
                if reason != "PATIENT_NOT_FOUND" {
                    self.leak(format!(
                        "{}: {what}: NOT_FOUND with reason {reason:?}, not PATIENT_NOT_FOUND (tells the patient exists): {}",
                        op.name(),
                        s.message()
                    ));
                }
            }
            Err(s) if s.code() == Code::Aborted || s.code() == Code::AlreadyExists => self.leak(format!(
                "{}: {what}: {} (the other clinic's resource was found)",
                op.name(),
                describe(&s)
            )),
            Err(s) => self.failed(op, what, &s),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The load phase

#[derive(Clone)]
struct OwnVersion {
    name: String,
    version: u32,
    side: i32,
    hand_length_mm: u32,
}

#[derive(Clone)]
struct OwnPatient {
    name: String,
    /// The reference it was created with (updates append to it).
    base_reference: String,
    reference: String,
    side: i32,
    etag: String,
    previous_etag: Option<String>,
    create_time: Option<prost_types::Timestamp>,
    updates: u32,
    versions: Vec<OwnVersion>,
    deleted: bool,
}

impl OwnPatient {
    /// How `p` differs from the latest acknowledged state, if it does.
    fn diff(&self, p: &proto::Patient) -> Option<String> {
        let mut d = Vec::new();
        if p.name != self.name {
            d.push(format!("name {:?} != {:?}", p.name, self.name));
        }
        if p.clinic_reference != self.reference {
            d.push(format!(
                "clinic_reference {:?} != {:?}",
                p.clinic_reference, self.reference
            ));
        }
        if p.dominant_side != self.side {
            d.push(format!("dominant_side {} != {}", p.dominant_side, self.side));
        }
        if p.etag != self.etag {
            d.push(format!("etag {:?} != {:?}", p.etag, self.etag));
        }
        if p.create_time != self.create_time {
            d.push(format!("create_time {:?} != {:?}", p.create_time, self.create_time));
        }
        (!d.is_empty()).then(|| format!("{}: {}", self.name, d.join(", ")))
    }
}

struct Worker {
    caller: Caller,
    task: usize,
    clinics: usize,
    patients: Vec<OwnPatient>,
    by_name: HashMap<String, usize>,
    /// Indices of the patients not deleted.
    live: Vec<usize>,
    /// Where this task's walk through ListPatients is.
    list_token: String,
    seq: u64,
    /// Fan-outs: how many calls, when the next is due, how often.
    fanout: usize,
    next_fanout: Option<Instant>,
    fanout_every: Duration,
}

fn version_spec(side: i32, hand_length_mm: u32) -> proto::ModelSpec {
    proto::ModelSpec {
        side,
        hand_length_m: f64::from(hand_length_mm) / 1000.0,
        ..Default::default()
    }
}

fn fk_request(model: proto::model_ref::Source) -> proto::ForwardKinematicsRequest {
    proto::ForwardKinematicsRequest {
        model: Some(proto::ModelRef { source: Some(model) }),
        modality: proto::Modality::Circular as i32,
        // Every coordinate at the centre of its range.
        input: Some(proto::PoseInput {
            angles: Some(proto::pose_input::Angles::Q(proto::Coordinates { values: Vec::new() })),
        }),
        clamp: false,
        include_joint_frames: false,
        include_joint_angles: false,
    }
}

impl Worker {
    fn shared(&self) -> &Shared {
        &self.caller.shared
    }

    fn random_side(&mut self) -> i32 {
        [proto::Side::Unspecified, proto::Side::Right, proto::Side::Left][self.caller.rng.random_range(0..3)] as i32
    }

    fn random_hand_side(&mut self) -> i32 {
        if self.caller.rng.random_bool(0.5) {
            proto::Side::Right as i32
        } else {
            proto::Side::Left as i32
        }
    }

    fn random_live(&mut self) -> Option<usize> {
        (!self.live.is_empty()).then(|| self.live[self.caller.rng.random_range(0..self.live.len())])
    }

    /// A live patient of this task with at least one version.
    fn random_with_versions(&mut self) -> Option<usize> {
        for _ in 0..4 {
            let i = self.random_live()?;
            if !self.patients[i].versions.is_empty() {
                return Some(i);
            }
        }
        self.live
            .iter()
            .copied()
            .find(|&i| !self.patients[i].versions.is_empty())
    }

    /// Another clinic and one of its patients (or versions, `versions`).
    fn other_clinic_item(&mut self, versions: bool) -> Option<(usize, String)> {
        let clinic = self.caller.clinic;
        let shared = self.caller.shared.clone();
        let start = self.caller.rng.random_range(0..self.clinics);
        for k in 0..self.clinics {
            let other = (start + k) % self.clinics;
            if other == clinic {
                continue;
            }
            let c = shared.clinics[other].locked();
            let list = if versions { &c.versions } else { &c.patients };
            if list.is_empty() {
                continue;
            }
            let name = list[self.caller.rng.random_range(0..list.len())].clone();
            return Some((other, name));
        }
        None
    }

    /// A request_id another clinic used that this clinic has not used yet.
    fn foreign_request_id(&mut self, versions: bool) -> Option<(usize, String)> {
        let clinic = self.caller.clinic;
        let start = self.caller.rng.random_range(0..self.clinics);
        for k in 0..self.clinics {
            let other = (start + k) % self.clinics;
            if other == clinic {
                continue;
            }
            let mut c = self.shared().clinics[other].locked();
            let c = &mut *c;
            let (ids, taken) = if versions {
                (&c.version_request_ids, &mut c.version_ids_taken)
            } else {
                (&c.patient_request_ids, &mut c.patient_ids_taken)
            };
            if taken[clinic] < ids.len() {
                let id = ids[taken[clinic]].clone();
                taken[clinic] += 1;
                return Some((other, id));
            }
        }
        None
    }

    fn next_reference(&mut self) -> String {
        self.seq += 1;
        format!(
            "{}t{}-{}",
            self.shared().reference_prefix(self.caller.clinic),
            self.task,
            self.seq
        )
    }

    async fn run(mut self, end: Instant) -> (Stats, Vec<OwnPatient>) {
        let total: u32 = MIX.iter().map(|(_, w)| w).sum();
        while Instant::now() < end && !self.shared().stop.load(Ordering::Relaxed) {
            let mut pick = self.caller.rng.random_range(0..total);
            let mut op = MIX[0].0;
            for &(o, w) in MIX {
                if pick < w {
                    op = o;
                    break;
                }
                pick -= w;
            }
            if let Some(at) = self.next_fanout
                && Instant::now() >= at
            {
                self.next_fanout = Some(at + self.fanout_every);
                self.fan_out().await;
                continue;
            }
            self.step(op).await;
        }
        (self.caller.stats, self.patients)
    }

    async fn step(&mut self, op: Op) {
        match op {
            Op::CreatePatient => self.create_patient(None).await,
            Op::CreatePatientForeignRequestId => match self.foreign_request_id(false) {
                Some(foreign) => self.create_patient(Some(foreign)).await,
                None => self.create_patient(None).await,
            },
            Op::UpdatePatient => self.update_patient().await,
            Op::DeletePatient => self.delete_patient().await,
            Op::GetPatient => self.get_patient().await,
            Op::ListPatients => self.list_patients().await,
            Op::CreateModelVersion => self.create_model_version(None).await,
            Op::CreateModelVersionForeignRequestId => {
                let foreign = self.foreign_request_id(true);
                self.create_model_version(foreign).await
            }
            Op::GetModelVersion => self.get_model_version().await,
            Op::ForwardKinematics => self.forward_kinematics(false).await,
            Op::ForwardKinematicsLatest => self.forward_kinematics(true).await,
            Op::CrossGetPatient
            | Op::CrossGetModelVersion
            | Op::CrossGetLatestModelVersion
            | Op::CrossListModelVersions
            | Op::CrossForwardKinematics
            | Op::CrossUpdatePatient
            | Op::CrossDeletePatient
            | Op::CrossCreateModelVersion => self.cross(op).await,
            // Not in MIX: the calls the steps above make as their second or final part.
            Op::CreatePatientReplay
            | Op::UpdatePatientStaleEtag
            | Op::GetDeletedPatient
            | Op::FanOutGetPatient
            | Op::CreateModelVersionReplay
            | Op::FinalListPatients
            | Op::FinalListModelVersions
            | Op::FinalGetDeleted => {}
        }
    }

    async fn create_patient(&mut self, foreign: Option<(usize, String)>) {
        let op = if foreign.is_some() {
            Op::CreatePatientForeignRequestId
        } else {
            Op::CreatePatient
        };
        let reference = self.next_reference();
        let side = self.random_side();
        let request_id = foreign
            .as_ref()
            .map_or_else(|| uuid::Uuid::new_v4().to_string(), |(_, id)| id.clone());
        let req = proto::CreatePatientRequest {
            request_id: request_id.clone(),
            patient: Some(proto::Patient {
                clinic_reference: reference.clone(),
                dominant_side: side,
                ..Default::default()
            }),
        };
        let send = |mut c: Clients| {
            let r = req.clone();
            async move { c.patients.create_patient(r).await }
        };
        let p = match self.caller.call(op, send).await {
            Ok(p) => p,
            Err(s) => return self.caller.failed(op, &format!("create {reference}"), &s),
        };
        if let Some((other, _)) = &foreign
            && let Some(owner) = self.shared().owner_of(&p.name)
            && owner != self.caller.clinic
        {
            return self.caller.leak(format!(
                "{}: request_id {request_id} of clinic {other} answered clinic {owner}'s patient {}",
                op.name(),
                p.name
            ));
        }
        let own = OwnPatient {
            name: p.name.clone(),
            base_reference: reference.clone(),
            reference: reference.clone(),
            side,
            etag: p.etag.clone(),
            previous_etag: None,
            create_time: p.create_time,
            updates: 0,
            versions: Vec::new(),
            deleted: false,
        };
        let well_formed = p
            .name
            .strip_prefix("patients/")
            .is_some_and(|id| uuid::Uuid::try_parse(id).is_ok());
        if !well_formed || p.clinic_reference != reference || p.dominant_side != side || p.etag.is_empty() {
            self.caller.error(format!(
                "{}: answer {p:?} does not match the request ({reference}, side {side})",
                op.name()
            ));
        }
        if self.by_name.contains_key(&p.name) || self.shared().owner_of(&p.name).is_some() {
            return self
                .caller
                .error(format!("{}: a new patient has a known name {}", op.name(), p.name));
        }
        {
            let mut c = self.shared().clinics[self.caller.clinic].locked();
            c.known.insert(p.name.clone());
            c.patients.push(p.name.clone());
            if foreign.is_none() {
                c.patient_request_ids.push(request_id.clone());
            }
        }
        let index = self.patients.len();
        self.by_name.insert(p.name.clone(), index);
        self.patients.push(own);
        self.live.push(index);

        // Same request_id again: the same patient.
        if foreign.is_none() && self.caller.rng.random_bool(0.25) {
            let op = Op::CreatePatientReplay;
            match self.caller.call(op, send).await {
                Ok(again) => {
                    if let Some(d) = self.patients[index].diff(&again) {
                        self.caller
                            .error(format!("{}: request_id {request_id}: {d}", op.name()));
                    }
                }
                Err(s) => self.caller.failed(op, &format!("replay of {request_id}"), &s),
            }
        }
    }

    async fn update_patient(&mut self) {
        let Some(i) = self.random_live() else {
            return self.create_patient(None).await;
        };
        let own = self.patients[i].clone();

        // A stale etag first, sometimes: ABORTED ETAG_MISMATCH naming the current etag.
        if let Some(stale) = own.previous_etag.clone()
            && self.caller.rng.random_bool(0.15)
        {
            let op = Op::UpdatePatientStaleEtag;
            let req = proto::UpdatePatientRequest {
                patient: Some(proto::Patient {
                    name: own.name.clone(),
                    clinic_reference: format!("{}-stale", own.base_reference),
                    etag: stale.clone(),
                    ..Default::default()
                }),
                update_mask: Some(prost_types::FieldMask {
                    paths: vec!["clinic_reference".to_owned()],
                }),
            };
            let r = self
                .caller
                .call(op, |mut c| {
                    let r = req.clone();
                    async move { c.patients.update_patient(r).await }
                })
                .await;
            match r {
                Ok(p) => self.caller.error(format!(
                    "{}: etag {stale} of {} was accepted: {p:?}",
                    op.name(),
                    own.name
                )),
                Err(s) if s.code() == Code::Aborted => {
                    let info = s.get_details_error_info();
                    let reason = info.as_ref().map(|i| i.reason.as_str()).unwrap_or_default();
                    let current = info.as_ref().and_then(|i| i.metadata.get("current_etag"));
                    if reason != "ETAG_MISMATCH" || current != Some(&own.etag) {
                        self.caller.error(format!(
                            "{}: {}: expected ETAG_MISMATCH with current_etag {:?}, got {}",
                            op.name(),
                            own.name,
                            own.etag,
                            describe(&s)
                        ));
                    }
                }
                Err(s) => self.caller.failed(op, &own.name, &s),
            }
        }

        let op = Op::UpdatePatient;
        let (set_reference, set_side) = match self.caller.rng.random_range(0..3) {
            0 => (true, false),
            1 => (false, true),
            _ => (true, true),
        };
        let reference = if set_reference {
            format!("{}-u{}", own.base_reference, own.updates + 1)
        } else {
            own.reference.clone()
        };
        let side = if set_side { self.random_side() } else { own.side };
        let mut paths = Vec::new();
        if set_reference {
            paths.push("clinic_reference".to_owned());
        }
        if set_side {
            paths.push("dominant_side".to_owned());
        }
        let req = proto::UpdatePatientRequest {
            patient: Some(proto::Patient {
                name: own.name.clone(),
                // Fields not in the mask carry junk: they must be ignored.
                clinic_reference: if set_reference {
                    reference.clone()
                } else {
                    "ignored".to_owned()
                },
                dominant_side: if set_side {
                    side
                } else {
                    proto::Side::Left as i32 + proto::Side::Right as i32 - own.side.max(1)
                },
                etag: own.etag.clone(),
                ..Default::default()
            }),
            update_mask: Some(prost_types::FieldMask { paths }),
        };
        let p = match self
            .caller
            .call(op, |mut c| {
                let r = req.clone();
                async move { c.patients.update_patient(r).await }
            })
            .await
        {
            Ok(p) => p,
            Err(s) => return self.caller.failed(op, &own.name, &s),
        };
        let new_etag = p.etag.clone();
        let p_state = &mut self.patients[i];
        p_state.previous_etag = Some(p_state.etag.clone());
        p_state.etag = new_etag.clone();
        p_state.reference = reference;
        p_state.side = side;
        p_state.updates += 1;
        if new_etag == own.etag {
            self.caller.error(format!(
                "{}: {}: the etag did not change ({new_etag})",
                op.name(),
                own.name
            ));
        }
        if let Some(d) = self.patients[i].diff(&p) {
            self.caller.error(format!("{}: answer: {d}", op.name()));
        }
        if time_key(p.update_time.as_ref()) < time_key(own.create_time.as_ref()) {
            self.caller
                .error(format!("{}: {}: update_time before create_time", op.name(), own.name));
        }
    }

    async fn delete_patient(&mut self) {
        let Some(i) = self.random_live() else {
            return self.create_patient(None).await;
        };
        let own = self.patients[i].clone();
        let op = Op::DeletePatient;
        let req = proto::DeletePatientRequest {
            name: own.name.clone(),
            etag: own.etag.clone(),
        };
        if let Err(s) = self
            .caller
            .call(op, |mut c| {
                let r = req.clone();
                async move { c.patients.delete_patient(r).await }
            })
            .await
        {
            return self.caller.failed(op, &own.name, &s);
        }
        self.patients[i].deleted = true;
        self.live.retain(|&j| j != i);

        let op = Op::GetDeletedPatient;
        let name = own.name.clone();
        let r = self
            .caller
            .call(op, |mut c| {
                let r = proto::GetPatientRequest { name: name.clone() };
                async move { c.patients.get_patient(r).await }
            })
            .await;
        self.expect_gone(op, &format!("deleted {name}"), r);
        if let Some(v) = own.versions.last() {
            let vname = v.name.clone();
            let r = self
                .caller
                .call(op, |mut c| {
                    let r = proto::GetModelVersionRequest { name: vname.clone() };
                    async move { c.models.get_model_version(r).await }
                })
                .await;
            self.expect_gone(op, &format!("version {vname} of a deleted patient"), r);
        }
    }

    /// A deleted resource of this clinic: NOT_FOUND PATIENT_NOT_FOUND.
    fn expect_gone<T: std::fmt::Debug>(&self, op: Op, what: &str, r: Result<T, Status>) {
        match r {
            Ok(v) => self
                .caller
                .error(format!("{}: {what}: still answered: {v:?}", op.name())),
            Err(s) if s.code() == Code::NotFound => {}
            Err(s) => self.caller.failed(op, what, &s),
        }
    }

    async fn get_patient(&mut self) {
        let Some(i) = self.random_live() else {
            return self.create_patient(None).await;
        };
        let op = Op::GetPatient;
        let name = self.patients[i].name.clone();
        match self
            .caller
            .call(op, |mut c| {
                let r = proto::GetPatientRequest { name: name.clone() };
                async move { c.patients.get_patient(r).await }
            })
            .await
        {
            Ok(p) => {
                if let Some(d) = self.patients[i].diff(&p) {
                    self.caller
                        .error(format!("{}: not the latest acknowledged state: {d}", op.name()));
                }
            }
            Err(s) => self.caller.failed(op, &name, &s),
        }
    }

    /// `fanout` GetPatient calls of its own patients at once, each checked.
    async fn fan_out(&mut self) {
        if self.live.is_empty() {
            return self.create_patient(None).await;
        }
        let op = Op::FanOutGetPatient;
        let mut set = tokio::task::JoinSet::new();
        for _ in 0..self.fanout {
            let Some(i) = self.random_live() else { break };
            let own = self.patients[i].clone();
            let mut caller = self.caller.fork();
            set.spawn(async move {
                let name = own.name.clone();
                match caller
                    .call(op, |mut c| {
                        let r = proto::GetPatientRequest { name: name.clone() };
                        async move { c.patients.get_patient(r).await }
                    })
                    .await
                {
                    Ok(p) => {
                        if let Some(d) = own.diff(&p) {
                            caller.error(format!("{}: not the latest acknowledged state: {d}", op.name()));
                        }
                    }
                    Err(s) => caller.failed(op, &name, &s),
                }
                caller.stats
            });
        }
        while let Some(r) = set.join_next().await {
            match r {
                Ok(stats) => self.caller.stats.merge(stats),
                Err(e) => self.caller.error(format!("{}: task failed: {e}", op.name())),
            }
        }
    }

    async fn list_patients(&mut self) {
        let op = Op::ListPatients;
        let page_size = self.caller.rng.random_range(1..=100);
        let token = self.list_token.clone();
        let page = match self
            .caller
            .call(op, |mut c| {
                let r = proto::ListPatientsRequest {
                    page_size,
                    page_token: token.clone(),
                };
                async move { c.patients.list_patients(r).await }
            })
            .await
        {
            Ok(p) => p,
            Err(s) => {
                self.list_token.clear();
                return self.caller.failed(op, "page", &s);
            }
        };
        if page.patients.len() > page_size as usize {
            self.caller.error(format!(
                "{}: {} patients on a page of {page_size}",
                op.name(),
                page.patients.len()
            ));
        }
        let clinic = self.caller.clinic;
        let prefix = self.shared().reference_prefix(clinic);
        for p in &page.patients {
            if let Some(&i) = self.by_name.get(&p.name) {
                let own = &self.patients[i];
                if own.deleted {
                    self.caller
                        .error(format!("{}: deleted patient {} is listed", op.name(), p.name));
                } else if let Some(d) = own.diff(p) {
                    self.caller
                        .error(format!("{}: not the latest acknowledged state: {d}", op.name()));
                }
                continue;
            }
            match self.shared().owner_of(&p.name) {
                Some(owner) if owner == clinic => {}
                Some(owner) => self.caller.leak(format!(
                    "{}: listed clinic {owner}'s patient {} ({})",
                    op.name(),
                    p.name,
                    p.clinic_reference
                )),
                None => {
                    // Created by another task of this clinic whose answer is still on its way,
                    // or a leak: the reference tells now, the final check for sure.
                    if !p.clinic_reference.starts_with(&prefix) {
                        self.caller.leak(format!(
                            "{}: listed unknown patient {} with another clinic's reference {:?}",
                            op.name(),
                            p.name,
                            p.clinic_reference
                        ));
                    } else {
                        self.shared().pending.locked().push((clinic, p.name.clone()));
                    }
                }
            }
        }
        self.list_token = page.next_page_token;
    }

    async fn create_model_version(&mut self, foreign: Option<(usize, String)>) {
        let Some(i) = self.random_live() else {
            return self.create_patient(None).await;
        };
        let op = if foreign.is_some() {
            Op::CreateModelVersionForeignRequestId
        } else {
            Op::CreateModelVersion
        };
        let parent = self.patients[i].name.clone();
        let side = self.random_hand_side();
        let mm = self.caller.rng.random_range(HAND_LENGTHS_MM);
        let request_id = foreign
            .as_ref()
            .map_or_else(|| uuid::Uuid::new_v4().to_string(), |(_, id)| id.clone());
        let req = proto::CreateModelVersionRequest {
            parent: parent.clone(),
            request_id: request_id.clone(),
            spec: Some(version_spec(side, mm)),
            changed_by: "soak".to_owned(),
            reason: format!("soak task {}", self.task),
        };
        let send = |mut c: Clients| {
            let r = req.clone();
            async move { c.models.create_model_version(r).await }
        };
        let v = match self.caller.call(op, send).await {
            Ok(v) => v,
            Err(s) => return self.caller.failed(op, &format!("version of {parent}"), &s),
        };
        let expected = self.patients[i].versions.last().map_or(1, |v| v.version + 1);
        let name = format!("{parent}/models/{expected}");
        let own = OwnVersion {
            name: v.name.clone(),
            version: v.version,
            side,
            hand_length_mm: mm,
        };
        if let Some(d) = version_diff(&own, &v) {
            self.caller.error(format!("{}: answer: {d}", op.name()));
        }
        if v.name != name || v.version != expected {
            if let Some((other, _)) = &foreign {
                self.caller.leak(format!(
                    "{}: request_id {request_id} of clinic {other}: answered {} instead of {name}",
                    op.name(),
                    v.name
                ));
            } else {
                self.caller.error(format!(
                    "{}: answered {} (v{}), expected {name}",
                    op.name(),
                    v.name,
                    v.version
                ));
            }
            return;
        }
        self.patients[i].versions.push(own.clone());
        {
            let mut c = self.shared().clinics[self.caller.clinic].locked();
            c.versions.push(v.name.clone());
            if foreign.is_none() {
                c.version_request_ids.push(request_id.clone());
            }
        }

        if foreign.is_none() && self.caller.rng.random_bool(0.2) {
            let op = Op::CreateModelVersionReplay;
            match self.caller.call(op, send).await {
                Ok(again) => {
                    if again.name != own.name {
                        self.caller.error(format!(
                            "{}: request_id {request_id}: {} instead of {}",
                            op.name(),
                            again.name,
                            own.name
                        ));
                    } else if let Some(d) = version_diff(&own, &again) {
                        self.caller.error(format!("{}: {d}", op.name()));
                    }
                }
                Err(s) => self.caller.failed(op, &format!("replay of {request_id}"), &s),
            }
        }
    }

    async fn get_model_version(&mut self) {
        let Some(i) = self.random_with_versions() else {
            return self.create_model_version(None).await;
        };
        let op = Op::GetModelVersion;
        let n = self.caller.rng.random_range(0..self.patients[i].versions.len());
        let own = self.patients[i].versions[n].clone();
        match self
            .caller
            .call(op, |mut c| {
                let r = proto::GetModelVersionRequest { name: own.name.clone() };
                async move { c.models.get_model_version(r).await }
            })
            .await
        {
            Ok(v) => {
                if let Some(d) = version_diff(&own, &v) {
                    self.caller.error(format!("{}: {d}", op.name()));
                }
            }
            Err(s) => self.caller.failed(op, &own.name, &s),
        }
    }

    async fn forward_kinematics(&mut self, latest: bool) {
        let Some(i) = self.random_with_versions() else {
            return self.create_model_version(None).await;
        };
        let patient = self.patients[i].clone();
        let (op, version, source) = if latest {
            let n = self.caller.rng.random_range(0..patient.versions.len());
            let drawn = &patient.versions[n];
            let side = drawn.side;
            // The drawn version is of this side, so the search finds it or a newer one.
            let newest = patient
                .versions
                .iter()
                .rev()
                .find(|v| v.side == side)
                .unwrap_or(drawn)
                .clone();
            (
                Op::ForwardKinematicsLatest,
                newest,
                proto::model_ref::Source::Latest(proto::LatestModel {
                    patient: patient.name.clone(),
                    side,
                }),
            )
        } else {
            let n = self.caller.rng.random_range(0..patient.versions.len());
            let v = patient.versions[n].clone();
            let source = proto::model_ref::Source::Version(v.name.clone());
            (Op::ForwardKinematics, v, source)
        };
        let req = fk_request(source);
        let answer = match self
            .caller
            .call(op, |mut c| {
                let r = req.clone();
                async move { c.kinematics.forward_kinematics(r).await }
            })
            .await
        {
            Ok(a) => a,
            Err(s) => return self.caller.failed(op, &version.name, &s),
        };
        let expected_name = if latest { version.name.as_str() } else { "" };
        if answer.model_version != expected_name {
            self.caller.error(format!(
                "{}: model_version {:?}, expected {expected_name:?}",
                op.name(),
                answer.model_version
            ));
        }
        let expected = &self.shared().tips[&(version.hand_length_mm, version.side)];
        if let Some(d) = tips_diff(expected, &answer.tips) {
            self.caller.error(format!(
                "{}: {} ({} mm, side {}): {d}",
                op.name(),
                version.name,
                version.hand_length_mm,
                version.side
            ));
        }
    }

    async fn cross(&mut self, op: Op) {
        let versions = matches!(op, Op::CrossGetModelVersion | Op::CrossForwardKinematics);
        let Some((other, name)) = self.other_clinic_item(versions) else {
            return self.create_patient(None).await;
        };
        let what = format!("clinic {other}'s {name}");
        let patient = name.split("/models/").next().unwrap_or_default().to_owned();
        match op {
            Op::CrossGetPatient => {
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = proto::GetPatientRequest { name: name.clone() };
                        async move { c.patients.get_patient(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            Op::CrossGetModelVersion => {
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = proto::GetModelVersionRequest { name: name.clone() };
                        async move { c.models.get_model_version(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            Op::CrossGetLatestModelVersion => {
                let side = self.random_hand_side();
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = proto::GetLatestModelVersionRequest {
                            parent: patient.clone(),
                            side,
                        };
                        async move { c.models.get_latest_model_version(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            Op::CrossListModelVersions => {
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = proto::ListModelVersionsRequest {
                            parent: patient.clone(),
                            side: 0,
                            page_size: 0,
                            page_token: String::new(),
                        };
                        async move { c.models.list_model_versions(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            Op::CrossForwardKinematics => {
                let source = if self.caller.rng.random_bool(0.5) {
                    proto::model_ref::Source::Version(name.clone())
                } else {
                    proto::model_ref::Source::Latest(proto::LatestModel {
                        patient: patient.clone(),
                        side: self.random_hand_side(),
                    })
                };
                let req = fk_request(source);
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = req.clone();
                        async move { c.kinematics.forward_kinematics(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            Op::CrossUpdatePatient => {
                // A real-looking etag (the first one every patient gets), so that a leak would
                // write or answer ABORTED, never INVALID_ARGUMENT.
                let etag = ["0", "1", "2"][self.caller.rng.random_range(0..3)].to_owned();
                let req = proto::UpdatePatientRequest {
                    patient: Some(proto::Patient {
                        name: name.clone(),
                        clinic_reference: format!("{}intruder", self.shared().reference_prefix(self.caller.clinic)),
                        etag,
                        ..Default::default()
                    }),
                    update_mask: Some(prost_types::FieldMask {
                        paths: vec!["clinic_reference".to_owned()],
                    }),
                };
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = req.clone();
                        async move { c.patients.update_patient(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            Op::CrossDeletePatient => {
                // An etag no patient has: a leak answers ABORTED instead of deleting.
                let req = proto::DeletePatientRequest {
                    name: name.clone(),
                    etag: "987654321".to_owned(),
                };
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = req.clone();
                        async move { c.patients.delete_patient(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            Op::CrossCreateModelVersion => {
                let req = proto::CreateModelVersionRequest {
                    parent: patient.clone(),
                    request_id: uuid::Uuid::new_v4().to_string(),
                    spec: Some(version_spec(proto::Side::Right as i32, 180)),
                    changed_by: "soak intruder".to_owned(),
                    reason: String::new(),
                };
                let r = self
                    .caller
                    .call(op, |mut c| {
                        let r = req.clone();
                        async move { c.models.create_model_version(r).await }
                    })
                    .await;
                self.caller.expect_not_found(op, &what, r);
            }
            // Only the cross-clinic operations come here.
            Op::CreatePatient
            | Op::CreatePatientReplay
            | Op::CreatePatientForeignRequestId
            | Op::UpdatePatient
            | Op::UpdatePatientStaleEtag
            | Op::DeletePatient
            | Op::GetDeletedPatient
            | Op::GetPatient
            | Op::FanOutGetPatient
            | Op::ListPatients
            | Op::CreateModelVersion
            | Op::CreateModelVersionReplay
            | Op::CreateModelVersionForeignRequestId
            | Op::GetModelVersion
            | Op::ForwardKinematics
            | Op::ForwardKinematicsLatest
            | Op::FinalListPatients
            | Op::FinalListModelVersions
            | Op::FinalGetDeleted => {}
        }
    }
}

/// A timestamp as a comparable key (missing: the earliest).
fn time_key(t: Option<&prost_types::Timestamp>) -> (i64, i32) {
    t.map_or((i64::MIN, 0), |t| (t.seconds, t.nanos))
}

fn version_diff(own: &OwnVersion, v: &proto::ModelVersion) -> Option<String> {
    let mut d = Vec::new();
    if v.name != own.name {
        d.push(format!("name {:?} != {:?}", v.name, own.name));
    }
    if v.version != own.version {
        d.push(format!("version {} != {}", v.version, own.version));
    }
    if v.side != own.side {
        d.push(format!("side {} != {}", v.side, own.side));
    }
    match &v.spec {
        None => d.push("no spec".to_owned()),
        Some(spec) => {
            let want = f64::from(own.hand_length_mm) / 1000.0;
            if (spec.hand_length_m - want).abs() > LENGTH_TOLERANCE_M || spec.side != own.side {
                d.push(format!(
                    "spec hand_length_m {} side {} != {want} side {}",
                    spec.hand_length_m, spec.side, own.side
                ));
            }
        }
    }
    if v.provenance.as_ref().map(|p| p.changed_by.as_str()) != Some("soak") {
        d.push(format!(
            "provenance.changed_by {:?}",
            v.provenance.as_ref().map(|p| &p.changed_by)
        ));
    }
    (!d.is_empty()).then(|| format!("{}: {}", own.name, d.join(", ")))
}

fn tips_diff(expected: &[(i32, [f64; 3])], tips: &[proto::Fingertip]) -> Option<String> {
    if tips.len() != expected.len() {
        return Some(format!("{} tips, expected {}", tips.len(), expected.len()));
    }
    for (finger, want) in expected {
        let Some(tip) = tips.iter().find(|t| t.finger == *finger) else {
            return Some(format!("no tip of finger {finger}"));
        };
        let Some(p) = tip.pose.as_ref().and_then(|p| p.position.as_ref()) else {
            return Some(format!("tip of finger {finger} has no position"));
        };
        let err = (p.x - want[0])
            .abs()
            .max((p.y - want[1]).abs())
            .max((p.z - want[2]).abs());
        if err > TIP_TOLERANCE_M || err.is_nan() {
            return Some(format!(
                "tip of finger {finger} at ({}, {}, {}), expected ({}, {}, {})",
                p.x, p.y, p.z, want[0], want[1], want[2]
            ));
        }
    }
    None
}

/// Fingertips at the centre of the circular modality's coordinates, computed with the library
/// for every hand length and side the soak creates.
fn expected_tips() -> Result<Tips, BoxError> {
    let mut out = HashMap::new();
    for mm in HAND_LENGTHS_MM {
        for side in [proto::Side::Right as i32, proto::Side::Left as i32] {
            let spec = model_spec("spec", Some(&version_spec(side, mm))).map_err(|e| e.to_string())?;
            let (model, _) = build_model(&spec).map_err(|e| e.to_string())?;
            let m = model.modality(Modality::Circular);
            let theta = m.joint_angles(&m.centre()).map_err(|e| e.to_string())?;
            let tips = Finger::ALL
                .iter()
                .map(|&f| {
                    let p = model.tip_position(f, &theta);
                    (finger_to_proto(f), [p.x, p.y, p.z])
                })
                .collect();
            out.insert((mm, side), tips);
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Final check

#[derive(Default)]
struct FinalReport {
    listed: usize,
    live: usize,
    deleted: usize,
    preexisting: usize,
    versions_checked: usize,
}

/// Every page of the clinic's patients.
async fn list_all_patients(caller: &mut Caller, op: Op) -> Result<Vec<proto::Patient>, Status> {
    let mut out = Vec::new();
    let mut token = String::new();
    loop {
        let t = token.clone();
        let page = caller
            .call(op, |mut c| {
                let r = proto::ListPatientsRequest {
                    page_size: 1000,
                    page_token: t.clone(),
                };
                async move { c.patients.list_patients(r).await }
            })
            .await?;
        out.extend(page.patients);
        if page.next_page_token.is_empty() {
            return Ok(out);
        }
        token = page.next_page_token;
    }
}

async fn final_check(
    caller: &mut Caller,
    own: Vec<OwnPatient>,
    preexisting: &HashSet<String>,
    pending: Vec<String>,
) -> FinalReport {
    let clinic = caller.clinic;
    let shared = caller.shared.clone();
    let mut report = FinalReport::default();
    let listed = match list_all_patients(caller, Op::FinalListPatients).await {
        Ok(l) => l,
        Err(s) => {
            caller.failed(Op::FinalListPatients, "listing", &s);
            return report;
        }
    };
    report.listed = listed.len();
    let mut by_name: HashMap<&str, &proto::Patient> = HashMap::new();
    let mut previous: Option<&prost_types::Timestamp> = None;
    for p in &listed {
        if by_name.insert(p.name.as_str(), p).is_some() {
            caller.error(format!("final list: {} is listed twice", p.name));
        }
        if previous.is_some() && time_key(p.create_time.as_ref()) < time_key(previous) {
            caller.error(format!("final list: {} is out of creation order", p.name));
        }
        previous = p.create_time.as_ref();
        match shared.owner_of(&p.name) {
            Some(owner) if owner == clinic => {}
            Some(owner) => caller.leak(format!(
                "final list: clinic {owner}'s patient {} ({})",
                p.name, p.clinic_reference
            )),
            None if preexisting.contains(&p.name) => report.preexisting += 1,
            None => caller.leak(format!(
                "final list: patient {} ({}) that no clinic was told it created",
                p.name, p.clinic_reference
            )),
        }
    }
    for name in pending {
        if !own.iter().any(|o| o.name == name) {
            caller.leak(format!(
                "a ListPatients page showed {name}, which this clinic never created"
            ));
        }
    }
    for o in &own {
        match (o.deleted, by_name.get(o.name.as_str())) {
            (true, None) => report.deleted += 1,
            (true, Some(_)) => caller.missing(format!("deleted patient {} is still listed", o.name)),
            (false, None) => caller.missing(format!("patient {} ({}) is not listed", o.name, o.reference)),
            (false, Some(p)) => {
                report.live += 1;
                if let Some(d) = o.diff(p) {
                    caller.missing(format!("the latest acknowledged update is not stored: {d}"));
                }
            }
        }
    }
    // Model versions: exactly the acknowledged ones, of the live patients.
    for o in own.iter().filter(|o| !o.deleted && !o.versions.is_empty()) {
        let mut versions = Vec::new();
        let mut token = String::new();
        let ok = loop {
            let t = token.clone();
            let parent = o.name.clone();
            match caller
                .call(Op::FinalListModelVersions, |mut c| {
                    let r = proto::ListModelVersionsRequest {
                        parent: parent.clone(),
                        side: 0,
                        page_size: 1000,
                        page_token: t.clone(),
                    };
                    async move { c.models.list_model_versions(r).await }
                })
                .await
            {
                Ok(page) => {
                    versions.extend(page.versions);
                    if page.next_page_token.is_empty() {
                        break true;
                    }
                    token = page.next_page_token;
                }
                Err(s) => {
                    caller.failed(Op::FinalListModelVersions, &o.name, &s);
                    break false;
                }
            }
        };
        if !ok {
            continue;
        }
        for want in &o.versions {
            match versions.iter().find(|v| v.version == want.version) {
                None => caller.missing(format!("version {} is not listed", want.name)),
                Some(v) => {
                    report.versions_checked += 1;
                    if let Some(d) = version_diff(want, v) {
                        caller.missing(format!("version stored differently: {d}"));
                    }
                }
            }
        }
        for v in &versions {
            if !o.versions.iter().any(|w| w.version == v.version) {
                let by = v.provenance.as_ref().map(|p| p.changed_by.as_str()).unwrap_or_default();
                if by == "soak intruder" {
                    caller.leak(format!("{} was created by another clinic's key", v.name));
                } else {
                    caller.error(format!("{} was never acknowledged (changed_by {by:?})", v.name));
                }
            }
        }
    }
    // A sample of the deleted ones: gone, with their versions.
    for o in own.iter().filter(|o| o.deleted).take(50) {
        let name = o.name.clone();
        let r = caller
            .call(Op::FinalGetDeleted, |mut c| {
                let r = proto::GetPatientRequest { name: name.clone() };
                async move { c.patients.get_patient(r).await }
            })
            .await;
        match r {
            Ok(_) => caller.missing(format!("deleted patient {name} still answers GetPatient")),
            Err(s) if s.code() == Code::NotFound => {}
            Err(s) => caller.failed(Op::FinalGetDeleted, &name, &s),
        }
        if let Some(v) = o.versions.first() {
            let vname = v.name.clone();
            let r = caller
                .call(Op::FinalGetDeleted, |mut c| {
                    let r = proto::GetModelVersionRequest { name: vname.clone() };
                    async move { c.models.get_model_version(r).await }
                })
                .await;
            match r {
                Ok(_) => caller.missing(format!("{vname} of a deleted patient still answers")),
                Err(s) if s.code() == Code::NotFound => {}
                Err(s) => caller.failed(Op::FinalGetDeleted, &vname, &s),
            }
        }
    }
    report
}

// ---------------------------------------------------------------------------------------------

async fn run(args: Args, keys: Vec<(String, String)>) -> Result<bool, BoxError> {
    let started = Instant::now();
    let seed = args.seed.unwrap_or_else(|| {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
    });
    let uri = if args.addr.contains("://") {
        args.addr.clone()
    } else {
        format!("http://{}", args.addr)
    };
    let timeout = Duration::from_secs_f64(args.rpc_timeout_s);
    let endpoint = Endpoint::from_shared(uri)?
        .connect_timeout(Duration::from_secs(5))
        .timeout(timeout)
        .tcp_nodelay(true);
    let n_clinics = keys.len();
    let mut clinic_clients: Vec<Vec<Clients>> = Vec::new();
    for (_, key) in &keys {
        let auth = BearerAuth::new(key).ok_or("not an API key")?;
        let mut v = Vec::new();
        for _ in 0..args.channels_per_clinic {
            let channel = endpoint
                .connect()
                .await
                .map_err(|e| format!("cannot connect to {}: {e}", args.addr))?;
            v.push(Clients::new(channel, auth.clone(), MAX_MESSAGE));
        }
        clinic_clients.push(v);
    }

    let run_id = format!("soak{:06x}", seed & 0xff_ffff);
    let mut seed_rng = StdRng::seed_from_u64(seed);
    let shared = Arc::new(Shared {
        clinics: (0..n_clinics)
            .map(|_| {
                Mutex::new(ClinicShared {
                    patient_ids_taken: vec![0; n_clinics],
                    version_ids_taken: vec![0; n_clinics],
                    ..Default::default()
                })
            })
            .collect(),
        run: run_id.clone(),
        answers: AtomicU64::new(0),
        rate_limited: AtomicU64::new(0),
        errors: AtomicU64::new(0),
        leaks: AtomicU64::new(0),
        missing: AtomicU64::new(0),
        problems: Mutex::new(Problems::default()),
        pending: Mutex::new(Vec::new()),
        stop: AtomicBool::new(false),
        max_errors: args.max_errors.max(1),
        tips: expected_tips()?,
    });
    let caller_for = |clinic: usize, channel: usize, rng: StdRng, retry_until: Instant| Caller {
        clinic,
        clients: clinic_clients[clinic][channel % args.channels_per_clinic].clone(),
        shared: shared.clone(),
        stats: Stats::new(),
        rng,
        retry_until,
    };

    // What the clinics have already (a database used before): theirs, never checked further.
    let mut preexisting: Vec<HashSet<String>> = Vec::new();
    for (clinic, (label, _)) in keys.iter().enumerate() {
        let mut caller = caller_for(
            clinic,
            0,
            StdRng::seed_from_u64(seed_rng.random()),
            Instant::now() + Duration::from_secs(30),
        );
        let listed = list_all_patients(&mut caller, Op::FinalListPatients)
            .await
            .map_err(|s| format!("clinic {clinic} ({label}): first ListPatients: {}", describe(&s)))?;
        let names: HashSet<String> = listed.into_iter().map(|p| p.name).collect();
        for other in &preexisting {
            if let Some(n) = names.intersection(other).next() {
                return Err(format!("two clinics list the same patient {n} (are two keys of one clinic?)").into());
            }
        }
        shared.clinics[clinic].locked().known.extend(names.iter().cloned());
        preexisting.push(names);
    }
    // The setup listing is not part of the measured mix.
    shared.answers.store(0, Ordering::Relaxed);
    shared.rate_limited.store(0, Ordering::Relaxed);

    println!(
        "soak: server {}, {} clinics ({}), {} clients, {} connections per clinic, {} s, seed {seed}, run {run_id}",
        args.addr,
        n_clinics,
        keys.iter().map(|(l, _)| l.as_str()).collect::<Vec<_>>().join(", "),
        args.clients,
        args.channels_per_clinic,
        args.seconds
    );

    let t0 = Instant::now();
    let end = t0 + Duration::from_secs_f64(args.seconds);
    let retry_until = end + Duration::from_secs(30);
    let mut handles = Vec::new();
    for task in 0..args.clients {
        let clinic = task % n_clinics;
        let worker = Worker {
            caller: caller_for(
                clinic,
                task / n_clinics,
                StdRng::seed_from_u64(seed_rng.random()),
                retry_until,
            ),
            task,
            clinics: n_clinics,
            patients: Vec::new(),
            by_name: HashMap::new(),
            live: Vec::new(),
            list_token: String::new(),
            seq: 0,
            fanout: args.fanout,
            // One task per clinic fans out.
            next_fanout: (args.fanout > 0 && task < n_clinics)
                .then(|| t0 + Duration::from_secs_f64(args.seconds / 2.0).min(Duration::from_secs(5))),
            fanout_every: Duration::from_secs_f64(args.fanout_every_s),
        };
        handles.push((clinic, tokio::spawn(worker.run(end))));
    }
    // Progress every 10 s.
    let progress = {
        let shared = shared.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval_at((t0 + Duration::from_secs(10)).into(), Duration::from_secs(10));
            loop {
                tick.tick().await;
                println!(
                    "  t={:>3.0} s: {} answers, {} rate limited, {} errors, {} leaks",
                    t0.elapsed().as_secs_f64(),
                    shared.answers.load(Ordering::Relaxed),
                    shared.rate_limited.load(Ordering::Relaxed),
                    shared.errors.load(Ordering::Relaxed),
                    shared.leaks.load(Ordering::Relaxed)
                );
            }
        })
    };
    let mut stats = Stats::new();
    let mut own: Vec<Vec<OwnPatient>> = vec![Vec::new(); n_clinics];
    for (clinic, h) in handles {
        match h.await {
            Ok((s, patients)) => {
                stats.merge(s);
                own[clinic].extend(patients);
            }
            Err(e) => shared.problem(Kind::Error, clinic, format!("client task failed: {e}")),
        }
    }
    progress.abort();
    let load_s = t0.elapsed().as_secs_f64();
    let load_answers = shared.answers.load(Ordering::Relaxed);
    let load_limited = shared.rate_limited.load(Ordering::Relaxed);

    // Final check, the clinics in parallel.
    let t_final = Instant::now();
    let mut pending_by_clinic: Vec<Vec<String>> = vec![Vec::new(); n_clinics];
    for (clinic, name) in std::mem::take(&mut *shared.pending.locked()) {
        pending_by_clinic[clinic].push(name);
    }
    let mut checks = Vec::new();
    for (clinic, (patients, pending)) in own.into_iter().zip(pending_by_clinic).enumerate() {
        let mut caller = caller_for(
            clinic,
            0,
            StdRng::seed_from_u64(seed_rng.random()),
            Instant::now() + Duration::from_secs(120),
        );
        let pre = preexisting[clinic].clone();
        checks.push(tokio::spawn(async move {
            let report = final_check(&mut caller, patients, &pre, pending).await;
            (report, caller.stats)
        }));
    }
    let mut reports = Vec::new();
    for (clinic, h) in checks.into_iter().enumerate() {
        match h.await {
            Ok((r, s)) => {
                stats.merge(s);
                reports.push(r);
            }
            Err(e) => {
                shared.problem(Kind::Error, clinic, format!("final check failed: {e}"));
                reports.push(FinalReport::default());
            }
        }
    }
    let final_s = t_final.elapsed().as_secs_f64();

    // Summary.
    println!(
        "{:<36} {:>9} {:>13} {:>8} {:>8}",
        "operation", "answers", "rate-limited", "p50 ms", "p99 ms"
    );
    let mut per_op = serde_json::Map::new();
    for &op in Op::ALL {
        let s = stats.get(op);
        if s.answers == 0 && s.rate_limited == 0 {
            continue;
        }
        s.latencies_us.sort_unstable();
        let (p50, p99) = (
            percentile_ms(&s.latencies_us, 0.5),
            percentile_ms(&s.latencies_us, 0.99),
        );
        println!(
            "{:<36} {:>9} {:>13} {:>8.2} {:>8.2}",
            op.name(),
            s.answers,
            s.rate_limited,
            p50,
            p99
        );
        per_op.insert(
            op.name().to_owned(),
            json!({"answers": s.answers, "rate_limited": s.rate_limited, "p50_ms": p50, "p99_ms": p99}),
        );
    }
    let writes: u64 = [
        Op::CreatePatient,
        Op::CreatePatientReplay,
        Op::CreatePatientForeignRequestId,
        Op::UpdatePatient,
        Op::DeletePatient,
        Op::CreateModelVersion,
        Op::CreateModelVersionReplay,
        Op::CreateModelVersionForeignRequestId,
    ]
    .iter()
    .map(|&op| stats.0[op as usize].answers)
    .sum();
    let total_answers: u64 = stats.0.iter().map(|s| s.answers).sum();
    let total_limited: u64 = stats.0.iter().map(|s| s.rate_limited).sum();
    println!(
        "load: {load_answers} calls answered in {load_s:.1} s = {:.0}/s ({writes} writes); {load_limited} refused RESOURCE_EXHAUSTED RATE_LIMITED ({:.1} % of attempts), each retried after its RetryInfo delay",
        load_answers as f64 / load_s,
        100.0 * load_limited as f64 / (load_answers + load_limited).max(1) as f64
    );
    let mut clinics_json = Vec::new();
    for (clinic, r) in reports.iter().enumerate() {
        println!(
            "final check, clinic {clinic}: {} listed = {} acknowledged live + {} from before; {} deleted absent; {} model versions as acknowledged",
            r.listed, r.live, r.preexisting, r.deleted, r.versions_checked
        );
        clinics_json.push(json!({
            "listed": r.listed, "live": r.live, "preexisting": r.preexisting,
            "deleted": r.deleted, "versions_checked": r.versions_checked,
        }));
    }
    let errors = shared.errors.load(Ordering::Relaxed);
    let leaks = shared.leaks.load(Ordering::Relaxed);
    let missing = shared.missing.load(Ordering::Relaxed);
    let limited_ok = !args.require_rate_limited || load_limited > 0;
    let ok = errors == 0 && leaks == 0 && missing == 0 && limited_ok;
    println!(
        "final check {final_s:.1} s; total {total_answers} answers, {total_limited} rate limited; errors {errors}, leaks {leaks}, missing {missing}{}",
        if limited_ok {
            ""
        } else {
            "; no call was rate limited (--require-rate-limited)"
        }
    );
    let shown = shared.problems.locked().shown.clone();
    if !shown.is_empty() {
        println!("first problems:");
        for p in &shown {
            println!("  {p}");
        }
    }
    println!("soak: {}", if ok { "PASS" } else { "FAIL" });
    let report = json!({
        "ok": ok,
        "seed": seed,
        "clinics": n_clinics,
        "clients": args.clients,
        "seconds": args.seconds,
        "load_seconds": load_s,
        "load_answers": load_answers,
        "load_rate_limited": load_limited,
        "throughput_per_s": load_answers as f64 / load_s,
        "writes": writes,
        "final_check_seconds": final_s,
        "errors": errors,
        "leaks": leaks,
        "missing": missing,
        "ops": per_op,
        "final": clinics_json,
        "wall_seconds": started.elapsed().as_secs_f64(),
    });
    println!("{report}");
    Ok(ok)
}

//! `handmodel chart` and `handmodel report`: a patient's progress chart (SVG) or report (one
//! HTML page for A4) from a running server or, for the operator, straight from a database file.
//! Both paths answer the same query: --addr sends it as a RenderProgressChart /
//! RenderProgressReport request, --database calls `service::progress` with it.

use std::path::PathBuf;
use std::str::FromStr;

use super::args::parse_side;
use super::error::CliError;
use crate::api::convert::{finger_to_proto, joint_to_proto, modality_to_proto, side_to_proto, timestamp};
use crate::api::progress::metric_kind_to_proto;
use crate::client::{BearerAuth, Clients};
use crate::domain::PatientId;
use crate::kinematics::{Finger, JointId, Modality};
use crate::progress::{MetricKind, MetricSelector};
use crate::proto;
use crate::service::progress::{MetricsCache, MetricsReader, ProgressQuery};
use crate::store::sqlite::SqliteStore;

/// Which sessions and metrics (shared by `chart` and `report`).
#[derive(Debug, clap::Args)]
pub struct QueryArgs {
    /// The patient: "patients/{id}".
    #[arg(long)]
    pub patient: String,
    /// Which hand's sessions: right or left.
    #[arg(long, default_value = "right")]
    pub side: String,
    /// A metric to draw, `KIND[:JOINT|FINGER]`, e.g. `tam_percent:index`, `joint_range:IndexPIP`,
    /// `sparc`; repeat for more. Kinds: joint_range, joint_min, joint_max, joint_peak_speed, tam,
    /// tam_percent, strickland_percent, sparc, ldlj, repetitions, samples_outside_safe,
    /// coupling_ratio. None (and no --finger / --joint): the default chart (TAM % with the ASSH
    /// grades, joint ranges in degrees per finger, SPARC); with --finger / --joint: every metric
    /// of that finger / joint.
    #[arg(long = "metric")]
    pub metrics: Vec<String>,
    #[arg(long)]
    pub finger: Option<String>,
    #[arg(long)]
    pub joint: Option<String>,
    /// Only sessions of this modality (circular, prismatic, index_exercise, ...).
    #[arg(long)]
    pub modality: Option<String>,
    /// Only sessions with this exercise label.
    #[arg(long)]
    pub exercise: Option<String>,
    /// Sessions starting on or after this day (YYYY-MM-DD, UTC).
    #[arg(long)]
    pub after: Option<String>,
    /// Sessions starting before this day (YYYY-MM-DD, UTC).
    #[arg(long)]
    pub before: Option<String>,
}

/// Where the answer comes from and goes to (shared by `chart` and `report`).
#[derive(Debug, clap::Args)]
pub struct SourceArgs {
    /// Write the SVG / HTML here (default: standard output).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Ask this server (with --key-file).
    #[arg(long, conflicts_with = "database", required_unless_present = "database")]
    pub addr: Option<String>,
    /// File holding the API key for --addr.
    #[arg(long, requires = "addr")]
    pub key_file: Option<PathBuf>,
    /// Read this database file instead of asking a server (as its operator).
    #[arg(long)]
    pub database: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct ChartArgs {
    #[command(flatten)]
    pub query: QueryArgs,
    /// Pixels (200 to 4000); designed for 480 and wider.
    #[arg(long, default_value_t = 800)]
    pub width: u32,
    /// Pixels (200 to 4000), or 0: as tall as the panels need.
    #[arg(long, default_value_t = 0)]
    pub height: u32,
    #[command(flatten)]
    pub source: SourceArgs,
}

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    #[command(flatten)]
    pub query: QueryArgs,
    #[command(flatten)]
    pub source: SourceArgs,
}

fn input(msg: impl ToString) -> CliError {
    CliError::input(msg)
}

const KINDS: [(&str, MetricKind); 12] = [
    ("joint_range", MetricKind::JointRange),
    ("joint_min", MetricKind::JointMin),
    ("joint_max", MetricKind::JointMax),
    ("joint_peak_speed", MetricKind::JointPeakSpeed),
    ("tam", MetricKind::Tam),
    ("tam_percent", MetricKind::TamPercent),
    ("strickland_percent", MetricKind::StricklandPercent),
    ("sparc", MetricKind::Sparc),
    ("ldlj", MetricKind::Ldlj),
    ("repetitions", MetricKind::Repetitions),
    ("samples_outside_safe", MetricKind::SamplesOutsideSafe),
    ("coupling_ratio", MetricKind::CouplingRatio),
];

fn joint_of(name: &str) -> Result<JointId, CliError> {
    JointId::from_str(name).map_err(|_| input(format!("{name:?} is not a joint (e.g. IndexPIP)")))
}

fn finger_of(name: &str) -> Result<Finger, CliError> {
    Finger::from_str(name).map_err(|_| input(format!("{name:?} is not a finger (index, middle, ring, little, thumb)")))
}

/// A `KIND[:JOINT|FINGER]` spec (checked against its kind's needs by the service).
fn metric(spec: &str) -> Result<MetricSelector, CliError> {
    let (kind, target) = match spec.split_once(':') {
        Some((k, t)) => (k, Some(t)),
        None => (spec, None),
    };
    let kind = KINDS
        .iter()
        .find(|(name, _)| name.eq_ignore_ascii_case(kind))
        .map(|(_, k)| *k)
        .ok_or_else(|| input(format!("--metric {spec:?}: unknown kind {kind:?}")))?;
    let mut selector = MetricSelector {
        kind,
        joint: None,
        finger: None,
    };
    if let Some(t) = target {
        match joint_of(t) {
            Ok(j) => selector.joint = Some(j),
            Err(_) => selector.finger = Some(finger_of(t)?),
        }
    }
    Ok(selector)
}

/// Days since 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's algorithm).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The start of a day (UTC), microseconds since the epoch.
fn day(flag: &str, text: &str) -> Result<i64, CliError> {
    let bad = || input(format!("{flag} {text:?}: expected YYYY-MM-DD"));
    let mut parts = text.splitn(3, '-');
    let mut next = |lo: i64, hi: i64| -> Result<i64, CliError> {
        let v: i64 = parts.next().ok_or_else(bad)?.parse().map_err(|_| bad())?;
        if (lo..=hi).contains(&v) { Ok(v) } else { Err(bad()) }
    };
    let (y, m, d) = (next(1900, 2999)?, next(1, 12)?, next(1, 31)?);
    Ok(days_from_civil(y, m, d) * 86_400 * 1_000_000)
}

/// The progress query the arguments describe (field names in its errors as in a chart or report
/// request).
pub fn query(a: &QueryArgs) -> Result<ProgressQuery, CliError> {
    let patient = PatientId::parse_name("--patient", &a.patient).map_err(|e| input(e.to_string()))?;
    let side =
        parse_side(&a.side).ok_or_else(|| input(format!("--side {:?}: right or left", a.side.to_ascii_lowercase())))?;
    let modality = match &a.modality {
        None => None,
        Some(m) => Some(Modality::from_str(m).map_err(|_| input(format!("--modality {m:?} is not a modality")))?),
    };
    Ok(ProgressQuery {
        field_prefix: "query.",
        patient,
        side,
        start_after: a.after.as_deref().map(|t| day("--after", t)).transpose()?,
        start_before: a.before.as_deref().map(|t| day("--before", t)).transpose()?,
        modality,
        exercise: a.exercise.clone().filter(|e| !e.is_empty()),
        metrics: a.metrics.iter().map(|m| metric(m)).collect::<Result<_, _>>()?,
        finger: a.finger.as_deref().map(finger_of).transpose()?,
        joint: a.joint.as_deref().map(joint_of).transpose()?,
    })
}

/// The GetProgressRequest of a query (for --addr).
pub fn query_to_proto(q: &ProgressQuery) -> proto::GetProgressRequest {
    proto::GetProgressRequest {
        parent: q.patient.name(),
        side: side_to_proto(Some(q.side)),
        start_after: q.start_after.map(timestamp),
        start_before: q.start_before.map(timestamp),
        modality: q.modality.map_or(0, modality_to_proto),
        exercise: q.exercise.clone().unwrap_or_default(),
        metrics: q
            .metrics
            .iter()
            .map(|s| proto::MetricSelector {
                kind: metric_kind_to_proto(s.kind),
                joint: s.joint.map_or(0, joint_to_proto),
                finger: s.finger.map_or(0, finger_to_proto),
            })
            .collect(),
        finger: q.finger.map_or(0, finger_to_proto),
        joint: q.joint.map_or(0, joint_to_proto),
    }
}

/// What is asked for.
#[derive(Debug, Clone)]
enum Ask {
    Chart {
        query: ProgressQuery,
        width: u32,
        height: u32,
    },
    Report(ProgressQuery),
}

impl Ask {
    fn query(&self) -> &ProgressQuery {
        match self {
            Ask::Chart { query, .. } | Ask::Report(query) => query,
        }
    }
}

async fn from_server(addr: &str, key: &str, r: Ask) -> Result<String, CliError> {
    let auth = BearerAuth::new(key).ok_or_else(|| input("the API key holds characters a header cannot carry"))?;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .map_err(|e| input(format!("--addr: {e}")))?
        .connect()
        .await
        .map_err(|e| CliError::Failure(format!("cannot connect to {addr}: {e}")))?;
    let mut clients = Clients::new(channel, auth, 64 * 1024 * 1024);
    let failure = |s: tonic::Status| CliError::Failure(format!("{:?}: {}", s.code(), s.message()));
    Ok(match r {
        Ask::Chart { query, width, height } => {
            let r = proto::RenderProgressChartRequest {
                query: Some(query_to_proto(&query)),
                width,
                height,
            };
            clients
                .sessions
                .render_progress_chart(r)
                .await
                .map_err(failure)?
                .into_inner()
                .svg
        }
        Ask::Report(query) => {
            let r = proto::RenderProgressReportRequest {
                query: Some(query_to_proto(&query)),
            };
            clients
                .sessions
                .render_progress_report(r)
                .await
                .map_err(failure)?
                .into_inner()
                .html
        }
    })
}

async fn from_database(path: &std::path::Path, r: Ask) -> Result<String, CliError> {
    if !path.exists() {
        return Err(input(format!("--database {}: no such file", path.display())));
    }
    let store = SqliteStore::open(path)
        .await
        .map_err(|e| CliError::Failure(format!("cannot open {}: {e}", path.display())))?;
    let patient = r.query().patient;
    let result = async {
        let clinic = store
            .clinic_of_patient(patient)
            .await
            .map_err(|e| CliError::Failure(e.to_string()))?
            .ok_or_else(|| input(format!("no patient {patient} in this database")))?;
        let reader = MetricsReader {
            patients: &store,
            sessions: &store,
            cache: &MetricsCache::default(),
            max_sessions: crate::api::DEFAULT_MAX_PROGRESS_SESSIONS,
        };
        match &r {
            Ask::Chart { query, width, height } => {
                crate::service::progress::chart(reader, clinic, query, *width, *height)
                    .await
                    .map(|c| c.rendered.svg)
            }
            Ask::Report(query) => crate::service::progress::report(reader, clinic, query)
                .await
                .map(|c| c.html),
        }
        .map_err(|e| input(e.to_string()))
    }
    .await;
    store.close().await;
    result
}

/// Runs `chart` and returns the SVG (or writes it to --out and returns a line saying so).
pub async fn run(a: &ChartArgs) -> Result<String, CliError> {
    let ask = Ask::Chart {
        query: query(&a.query)?,
        width: a.width,
        height: a.height,
    };
    fetch(&a.source, ask).await
}

/// Runs `report` and returns the HTML (or writes it to --out and returns a line saying so).
pub async fn run_report(a: &ReportArgs) -> Result<String, CliError> {
    fetch(&a.source, Ask::Report(query(&a.query)?)).await
}

async fn fetch(a: &SourceArgs, r: Ask) -> Result<String, CliError> {
    let svg = match (&a.database, &a.addr) {
        (Some(db), _) => from_database(db, r).await?,
        (None, Some(addr)) => {
            let key_file = a.key_file.as_ref().ok_or_else(|| input("--addr needs --key-file"))?;
            let key = std::fs::read_to_string(key_file)
                .map_err(|e| input(format!("--key-file {}: {e}", key_file.display())))?;
            from_server(addr, key.trim(), r).await?
        }
        (None, None) => return Err(input("give --addr (with --key-file) or --database")),
    };
    match &a.out {
        None => Ok(svg),
        Some(path) => {
            std::fs::write(path, &svg)
                .map_err(|e| CliError::Failure(format!("cannot write {}: {e}", path.display())))?;
            Ok(format!("wrote {} ({} bytes)\n", path.display(), svg.len()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_days_match_known_dates() {
        assert_eq!(days_from_civil(1970, 1, 1), 0);
        assert_eq!(days_from_civil(2000, 3, 1), 11_017);
        assert_eq!(days_from_civil(2026, 12, 17), 20_804);
    }

    #[test]
    fn metric_specs_name_kind_and_target() {
        let s = metric("tam_percent:index").unwrap();
        assert_eq!(
            (s.kind, s.finger, s.joint),
            (MetricKind::TamPercent, Some(Finger::Index), None)
        );
        let s = metric("joint_range:IndexPIP").unwrap();
        assert_eq!(s.joint, Some(JointId::IndexPIP));
        // The request sent to a server carries the same selectors.
        let mut q = ProgressQuery {
            field_prefix: "query.",
            patient: PatientId::new_random(),
            side: crate::kinematics::Side::Right,
            start_after: Some(day("--after", "2026-12-17").unwrap()),
            start_before: None,
            modality: None,
            exercise: None,
            metrics: vec![metric("tam_percent:index").unwrap()],
            finger: None,
            joint: None,
        };
        let r = query_to_proto(&q);
        let p = &r.metrics[0];
        assert_eq!(
            (p.kind, p.finger, p.joint),
            (proto::MetricKind::TamPercent as i32, 1, 0)
        );
        assert_eq!(r.start_after.map(|t| t.seconds), Some(20_804 * 86_400));
        q.metrics = vec![s];
        assert_eq!(query_to_proto(&q).metrics[0].joint, proto::JointId::IndexPip as i32);
        assert!(metric("speed").is_err());
        assert!(metric("tam:wrist").is_err());
        assert!(day("--after", "2026-13-01").is_err());
    }
}

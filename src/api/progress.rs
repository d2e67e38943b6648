//! `SessionService.GetProgress` and `RenderProgressChart`: series of the stored metrics of closed
//! sessions (no sample is read). Also used by `handmodel chart` against a database file.

use std::sync::Arc;

use super::convert::{finger, finger_to_proto, joint, joint_to_proto, modality, side, timestamp};
use super::error::{ApiError, ApiResult};
use super::models::bounded_text;
use super::sessions::time_filter;
use super::tam_normal::{MetricsReader, TamNormals};
use crate::domain::{ClinicId, PatientId, SessionId, SessionName};
use crate::kinematics::{Modality, Side};
use crate::progress::SessionMetrics;
use crate::progress::chart::{DEFAULT_WIDTH, Rendered, check_size};
use crate::progress::figures::{self, DefaultContext, TamNormalInUse, default_chart, default_selectors, series_chart};
use crate::progress::report::{
    FingerTam, REPORT_CHART_WIDTH, ReportInput, ReportSession, ReportTrend, report_html, table_row_count,
};
use crate::progress::{ChartError, MetricKind, MetricSelector, MetricSeries, SessionPoint, build_series, render};
use crate::proto;
use crate::store::{Micros, StoreError};

/// Selectors one query may name.
const MAX_SELECTORS: usize = 64;

fn metric_kind(field: &str, v: i32) -> ApiResult<MetricKind> {
    use proto::MetricKind as P;
    Ok(match P::try_from(v) {
        Ok(P::JointRange) => MetricKind::JointRange,
        Ok(P::JointMin) => MetricKind::JointMin,
        Ok(P::JointMax) => MetricKind::JointMax,
        Ok(P::JointPeakSpeed) => MetricKind::JointPeakSpeed,
        Ok(P::Tam) => MetricKind::Tam,
        Ok(P::TamPercent) => MetricKind::TamPercent,
        Ok(P::StricklandPercent) => MetricKind::StricklandPercent,
        Ok(P::Sparc) => MetricKind::Sparc,
        Ok(P::Ldlj) => MetricKind::Ldlj,
        Ok(P::Repetitions) => MetricKind::Repetitions,
        Ok(P::SamplesOutsideSafe) => MetricKind::SamplesOutsideSafe,
        Ok(P::CouplingRatio) => MetricKind::CouplingRatio,
        Ok(P::Unspecified) => return Err(ApiError::field(field, "FIELD_REQUIRED", "a metric kind is required")),
        Err(_) => {
            return Err(ApiError::field(
                field,
                "METRIC_KIND_INVALID",
                format!("{v} is not a metric kind"),
            ));
        }
    })
}

fn metric_kind_to_proto(k: MetricKind) -> i32 {
    use proto::MetricKind as P;
    (match k {
        MetricKind::JointRange => P::JointRange,
        MetricKind::JointMin => P::JointMin,
        MetricKind::JointMax => P::JointMax,
        MetricKind::JointPeakSpeed => P::JointPeakSpeed,
        MetricKind::Tam => P::Tam,
        MetricKind::TamPercent => P::TamPercent,
        MetricKind::StricklandPercent => P::StricklandPercent,
        MetricKind::Sparc => P::Sparc,
        MetricKind::Ldlj => P::Ldlj,
        MetricKind::Repetitions => P::Repetitions,
        MetricKind::SamplesOutsideSafe => P::SamplesOutsideSafe,
        MetricKind::CouplingRatio => P::CouplingRatio,
    }) as i32
}

/// 0 (unspecified) is no joint / finger.
fn optional_joint(field: &str, v: i32) -> ApiResult<Option<crate::kinematics::JointId>> {
    (v != 0).then(|| joint(field, v)).transpose()
}

fn optional_finger(field: &str, v: i32) -> ApiResult<Option<crate::kinematics::Finger>> {
    (v != 0).then(|| finger(field, v)).transpose()
}

fn selector(field: &str, s: &proto::MetricSelector) -> ApiResult<MetricSelector> {
    let selector = MetricSelector {
        kind: metric_kind(&format!("{field}.kind"), s.kind)?,
        joint: optional_joint(&format!("{field}.joint"), s.joint)?,
        finger: optional_finger(&format!("{field}.finger"), s.finger)?,
    };
    selector
        .validate()
        .map_err(|e| ApiError::field(field, "METRIC_SELECTOR_INVALID", e.to_string()))?;
    Ok(selector)
}

/// The validated query of a progress request.
struct Query {
    /// Where the query sits in the request ("" or "query."), for field names in errors.
    prefix: &'static str,
    patient: PatientId,
    side: Side,
    filter: crate::store::SessionFilter,
    selectors: Vec<MetricSelector>,
    finger: Option<crate::kinematics::Finger>,
    joint: Option<crate::kinematics::JointId>,
}

fn query(prefix: &'static str, r: &proto::GetProgressRequest) -> ApiResult<Query> {
    let f = |name: &str| format!("{prefix}{name}");
    let patient = PatientId::parse_name(&f("parent"), &r.parent)?;
    let side = side(&f("side"), r.side)?;
    let mut filter = time_filter(r.start_after.as_ref(), r.start_before.as_ref()).map_err(|e| match e {
        ApiError::Field(fe) => ApiError::Field(fe.within(prefix)),
        other @ (ApiError::OutOfRom { .. }
        | ApiError::FrozenOutsideSafe { .. }
        | ApiError::Limit { .. }
        | ApiError::BadPageToken
        | ApiError::Store(_)
        | ApiError::Unauthenticated(_)
        | ApiError::PermissionDenied { .. }
        | ApiError::RateLimited { .. }
        | ApiError::TooManyStreams { .. }
        | ApiError::DeadlineExceeded
        | ApiError::RecordingUnfit(_)
        | ApiError::Precondition { .. }
        | ApiError::Conflict { .. }
        | ApiError::StreamIdle { .. }
        | ApiError::Stream(_)
        | ApiError::CorruptModel(_)
        | ApiError::Internal { .. }) => other,
    })?;
    filter.side = Some(side);
    if r.modality != 0 {
        filter.modality = Some(modality(&f("modality"), r.modality)?);
    }
    if !r.exercise.is_empty() {
        filter.exercise = Some(bounded_text(&f("exercise"), r.exercise.clone())?);
    }
    if r.metrics.len() > MAX_SELECTORS {
        return Err(ApiError::Limit {
            field: f("metrics"),
            reason: format!("{} metrics; at most {MAX_SELECTORS}", r.metrics.len()),
        });
    }
    let selectors = r
        .metrics
        .iter()
        .enumerate()
        .map(|(i, s)| selector(&f(&format!("metrics[{i}]")), s))
        .collect::<ApiResult<Vec<_>>>()?;
    Ok(Query {
        prefix,
        patient,
        side,
        filter,
        selectors,
        finger: optional_finger(&f("finger"), r.finger)?,
        joint: optional_joint(&f("joint"), r.joint)?,
    })
}

/// One closed session of a query with its stored metrics.
struct Found {
    id: SessionId,
    start_time: Micros,
    modality: Modality,
    exercise: String,
    metrics: Arc<SessionMetrics>,
}

/// The sessions of a query with their metrics, in start order: from the cache when it has every
/// one of them, else read and parsed (and cached).
async fn session_metrics(reader: MetricsReader<'_>, clinic: ClinicId, q: &Query) -> ApiResult<Vec<Found>> {
    // One more than the limit: a query over more sessions is refused, not cut silently (a cut
    // would lose the newest sessions or the baseline).
    let max = reader.max_sessions;
    let within_limit = |found: usize| {
        if found > max as usize {
            return Err(ApiError::Limit {
                field: format!("{}start_after", q.prefix),
                reason: format!("more than {max} closed sessions match; narrow the time range"),
            });
        }
        Ok(())
    };
    let keys = reader
        .sessions
        .closed_session_keys(clinic, q.patient, &q.filter, max.saturating_add(1))
        .await?;
    within_limit(keys.len())?;
    // A closed session always has a close time; one without is read from the store.
    let cache_keys: Option<Vec<_>> = keys.iter().map(|k| Some((q.patient, k.id, k.closed_at?))).collect();
    if let Some(found) = cache_keys.and_then(|ks| reader.cache.get_all(ks)) {
        return Ok(keys
            .into_iter()
            .zip(found)
            .map(|(k, metrics)| Found {
                id: k.id,
                start_time: k.start_time,
                modality: k.modality,
                exercise: k.exercise,
                metrics,
            })
            .collect());
    }
    let read_at = reader.cache.generation();
    let records = reader
        .sessions
        .closed_sessions(clinic, q.patient, &q.filter, max.saturating_add(1))
        .await?;
    // Checked again: a session may have closed since the keys were read.
    within_limit(records.len())?;
    let mut out = Vec::with_capacity(records.len());
    for r in records {
        let metrics = Arc::new(
            r.metrics
                .ok_or_else(|| StoreError::Corrupt(format!("closed session {} has no metrics", r.id)))?,
        );
        if let Some(at) = r.closed_at {
            reader.cache.insert(read_at, (q.patient, r.id, at), metrics.clone());
        }
        out.push(Found {
            id: r.id,
            start_time: r.start_time,
            modality: r.modality,
            exercise: r.exercise,
            metrics,
        });
    }
    Ok(out)
}

/// The sessions of a query, graded against the normal chosen now (src/api/tam_normal.rs), not
/// necessarily the one stored, with the normals that graded them.
struct Loaded {
    found: Vec<Found>,
    normals: TamNormals,
}

async fn load(reader: MetricsReader<'_>, clinic: ClinicId, q: &Query) -> ApiResult<Loaded> {
    let (normals, mut found) = tokio::try_join!(
        TamNormals::load(reader, clinic, q.patient, |s| s == q.side),
        session_metrics(reader, clinic, q)
    )?;
    for f in &mut found {
        if let Some(m) = normals.regraded(q.side, f.modality, &f.exercise, &f.metrics) {
            f.metrics = Arc::new(m);
        }
    }
    Ok(Loaded { found, normals })
}

/// The series of `selectors` (or of the query's) over loaded sessions.
fn series_of(q: &Query, found: &[Found], selectors: Option<&[MetricSelector]>) -> Vec<MetricSeries> {
    let names: Vec<String> = found
        .iter()
        .map(|f| {
            SessionName {
                patient: q.patient,
                session: f.id,
            }
            .name()
        })
        .collect();
    let points: Vec<SessionPoint> = names
        .iter()
        .zip(found)
        .map(|(name, f)| SessionPoint {
            session: name,
            start_time_s: f.start_time as f64 / 1e6,
            metrics: f.metrics.as_ref(),
        })
        .collect();
    match selectors {
        Some(sel) => build_series(&points, sel, None, None),
        None => build_series(&points, &q.selectors, q.finger, q.joint),
    }
}

/// The series of a query and the number of sessions behind them.
async fn series(reader: MetricsReader<'_>, clinic: ClinicId, q: &Query) -> ApiResult<(Vec<MetricSeries>, u32)> {
    let loaded = load(reader, clinic, q).await?;
    Ok((series_of(q, &loaded.found, None), loaded.found.len() as u32))
}

fn micros_of(t_s: f64) -> i64 {
    (t_s * 1e6).round() as i64
}

/// Consumes the series so that each point's session name moves into the answer (one string per
/// point is most of the cost of a large progress answer).
fn series_to_proto(s: MetricSeries) -> proto::MetricSeries {
    proto::MetricSeries {
        metric: Some(proto::MetricSelector {
            kind: metric_kind_to_proto(s.metric.kind),
            joint: s.metric.joint.map_or(0, joint_to_proto),
            finger: s.metric.finger.map_or(0, finger_to_proto),
        }),
        unit: s.unit.to_owned(),
        points: s
            .points
            .into_iter()
            .map(|p| proto::ProgressPoint {
                session: p.session,
                start_time: Some(timestamp(micros_of(p.start_time_s))),
                value: p.value,
            })
            .collect(),
        baseline: s.baseline,
        change_from_baseline: s.change_from_baseline,
        trend: Some(proto::WeeklyTrend {
            slope_per_week: s.trend.slope_per_week,
            slope_stderr: s.trend.slope_stderr,
            points: s.trend.points,
        }),
        normal_low: s.normal_band.map(|b| b.0),
        normal_high: s.normal_band.map(|b| b.1),
    }
}

/// GetProgress against any store (the server's, or a database file's for the CLI).
pub async fn progress(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    r: &proto::GetProgressRequest,
) -> ApiResult<proto::Progress> {
    let q = query("", r)?;
    super::record_patient(&q.patient);
    let (series, session_count) = series(reader, clinic, &q).await?;
    Ok(proto::Progress {
        series: series.into_iter().map(series_to_proto).collect(),
        session_count,
    })
}

/// A requested chart size: width 0 means 800, height 0 what the panels need.
fn size(width: u32, height: u32) -> ApiResult<(u32, u32)> {
    let width = if width == 0 { DEFAULT_WIDTH } else { width };
    check_size(width, height).map_err(|e| match e {
        ChartError::BadSize { dimension, .. } => ApiError::field(dimension, "CHART_SIZE_INVALID", e.to_string()),
    })?;
    Ok((width, height))
}

/// The chart of a query: the default chart when it names no metric, finger or joint, else the
/// series it names (or lists) laid out by the same rules; with the rendered session count.
async fn chart_of(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    q: &Query,
    width: u32,
    height: u32,
) -> ApiResult<(Rendered, usize, Loaded, String)> {
    let (patient, loaded) = tokio::try_join!(
        async {
            reader
                .patients
                .get_patient(clinic, q.patient)
                .await
                .map_err(ApiError::from)
        },
        load(reader, clinic, q)
    )?;
    let side = q.side.as_str();
    let default = q.selectors.is_empty() && q.finger.is_none() && q.joint.is_none();
    let (chart, count) = if default {
        let series = series_of(q, &loaded.found, Some(&default_selectors()));
        let title = figures::title(&patient.clinic_reference, side, figures::time_span(&series));
        let ctx = DefaultContext {
            other_hand: loaded
                .found
                .last()
                .and_then(|f| loaded.normals.other_hand_ranges(q.side, f.modality, &f.exercise))
                .copied(),
            tam_normal: tam_normal_in_use(&loaded.found),
        };
        let chart = default_chart(title, &series, &ctx);
        (chart, series.len())
    } else {
        let series = series_of(q, &loaded.found, None);
        let title = figures::title(&patient.clinic_reference, side, figures::time_span(&series));
        (series_chart(title, &series), series.len())
    };
    let rendered = render(&chart, width, height).map_err(|e| match e {
        ChartError::BadSize { dimension, .. } => ApiError::field(dimension, "CHART_SIZE_INVALID", e.to_string()),
    })?;
    Ok((rendered, count, loaded, chart.title))
}

/// Which normal graded the fingers of the sessions (None without fingers).
fn tam_normal_in_use(found: &[Found]) -> Option<TamNormalInUse> {
    let flags: Vec<bool> = found
        .iter()
        .flat_map(|f| f.metrics.fingers.iter().map(|x| x.normal_from_other_hand))
        .collect();
    match (flags.iter().any(|x| *x), flags.iter().all(|x| *x)) {
        _ if flags.is_empty() => None,
        (true, true) => Some(TamNormalInUse::OtherHand),
        (true, false) => Some(TamNormalInUse::Mixed),
        (false, _) => Some(TamNormalInUse::Population),
    }
}

/// RenderProgressChart against any store.
pub async fn chart(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    r: &proto::RenderProgressChartRequest,
) -> ApiResult<proto::ProgressChart> {
    let (width, height) = size(r.width, r.height)?;
    let request = r
        .query
        .as_ref()
        .ok_or_else(|| ApiError::field("query", "FIELD_REQUIRED", "the progress query is required"))?;
    let q = query("query.", request)?;
    super::record_patient(&q.patient);
    let (rendered, series_count, _, _) = chart_of(reader, clinic, &q, width, height).await?;
    Ok(proto::ProgressChart {
        svg: rendered.svg,
        series_count: series_count as u32,
        height: rendered.height.ceil() as u32,
        panel_count: rendered.panels.len() as u32,
    })
}

/// RenderProgressReport against any store.
pub async fn report(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    r: &proto::RenderProgressReportRequest,
) -> ApiResult<proto::ProgressReport> {
    let request = r
        .query
        .as_ref()
        .ok_or_else(|| ApiError::field("query", "FIELD_REQUIRED", "the progress query is required"))?;
    let q = query("query.", request)?;
    super::record_patient(&q.patient);
    let (rendered, _, loaded, title) = chart_of(reader, clinic, &q, REPORT_CHART_WIDTH, 0).await?;
    let sessions: Vec<ReportSession> = loaded
        .found
        .iter()
        .map(|f| ReportSession {
            start_time_s: f.start_time as f64 / 1e6,
            exercise: f.exercise.clone(),
            duration_s: f.metrics.duration_s,
            fingers: f
                .metrics
                .fingers
                .iter()
                .map(|x| FingerTam {
                    finger: x.finger,
                    tam_deg: x.tam_deg,
                    percent_of_normal: x.tam_percent_of_normal,
                    grade: x.tam_grade,
                })
                .collect(),
        })
        .collect();
    let mut trend_selectors: Vec<MetricSelector> = crate::kinematics::Finger::ALL
        .iter()
        .map(|&f| MetricSelector::finger(MetricKind::TamPercent, f))
        .collect();
    trend_selectors.extend([
        MetricSelector::session(MetricKind::Sparc),
        MetricSelector::session(MetricKind::Repetitions),
    ]);
    let trends = series_of(&q, &loaded.found, Some(&trend_selectors))
        .into_iter()
        .filter(|s| !s.points.is_empty())
        .map(|s| ReportTrend {
            label: s.metric.label(),
            unit: match s.unit {
                "1" => String::new(),
                u => u.to_owned(),
            },
            points: s.trend.points,
            change_from_baseline: s.change_from_baseline,
            slope_per_week: s.trend.slope_per_week,
            slope_stderr: s.trend.slope_stderr,
            better: match s.metric.kind {
                MetricKind::Sparc => "closer to 0 (smoother)",
                MetricKind::Repetitions => "as prescribed",
                MetricKind::JointRange
                | MetricKind::JointMin
                | MetricKind::JointMax
                | MetricKind::JointPeakSpeed
                | MetricKind::Tam
                | MetricKind::TamPercent
                | MetricKind::StricklandPercent
                | MetricKind::Ldlj
                | MetricKind::SamplesOutsideSafe
                | MetricKind::CouplingRatio => "higher",
            },
        })
        .collect();
    let normal_note = match tam_normal_in_use(&loaded.found) {
        Some(TamNormalInUse::OtherHand) => "TAM normal: the unaffected hand",
        Some(TamNormalInUse::Mixed) => "TAM normal: the unaffected hand where it has one, else 260° (thumb 140°)",
        _ => "TAM normal: 260° (thumb 140°)",
    };
    let input = ReportInput {
        title,
        chart_svg: rendered.svg,
        normal_note: normal_note.to_owned(),
        sessions,
        trends,
    };
    let table_rows = table_row_count(&input.sessions) as u32;
    let session_count = input.sessions.len() as u32;
    Ok(proto::ProgressReport {
        html: report_html(&input),
        session_count,
        table_rows,
    })
}

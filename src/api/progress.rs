//! `SessionService.GetProgress` and `RenderProgressChart`: series of the stored metrics of closed
//! sessions (no sample is read). Also used by `handmodel chart` against a database file.

use std::sync::Arc;

use uuid::Uuid;

use super::convert::{finger, finger_to_proto, joint, joint_to_proto, modality, side, timestamp};
use super::error::{ApiError, ApiResult};
use super::models::bounded_text;
use super::sessions::{stored_metrics, time_filter};
use super::tam_normal::{MetricsReader, TamNormals};
use crate::domain::{ClinicId, PatientId, SessionName};
use crate::kinematics::Side;
use crate::progress::chart::{DEFAULT_HEIGHT, DEFAULT_WIDTH};
use crate::progress::{ChartError, MetricKind, MetricSelector, MetricSeries, SessionPoint, build_series, render_svg};
use crate::proto;
use crate::sessions::SessionMetrics;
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
        other => other,
    })?;
    filter.side = Some(side);
    if r.modality != 0 {
        filter.modality = Some(modality(&f("modality"), r.modality)?.name().to_owned());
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
    id: Uuid,
    start_time: Micros,
    modality: String,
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
        .closed_session_keys(clinic, q.patient.0, &q.filter, max.saturating_add(1))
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
        .closed_sessions(clinic, q.patient.0, &q.filter, max.saturating_add(1))
        .await?;
    // Checked again: a session may have closed since the keys were read.
    within_limit(records.len())?;
    let mut out = Vec::with_capacity(records.len());
    for r in records {
        let metrics = Arc::new(
            stored_metrics(&r)?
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

/// The series of a query and the number of sessions behind them. TAM % and grades are those of
/// the normal chosen now (src/api/tam_normal.rs), not necessarily those stored.
async fn series(reader: MetricsReader<'_>, clinic: ClinicId, q: &Query) -> ApiResult<(Vec<MetricSeries>, u32)> {
    let (normals, mut found) = tokio::try_join!(
        TamNormals::load(reader, clinic, q.patient, |s| s == q.side),
        session_metrics(reader, clinic, q)
    )?;
    for f in &mut found {
        if let Some(m) = normals.regraded(q.side, &f.modality, &f.exercise, &f.metrics) {
            f.metrics = Arc::new(m);
        }
    }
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
        .zip(&found)
        .map(|(name, f)| SessionPoint {
            session: name,
            start_time_s: f.start_time as f64 / 1e6,
            metrics: f.metrics.as_ref(),
        })
        .collect();
    Ok((
        build_series(&points, &q.selectors, q.finger, q.joint),
        found.len() as u32,
    ))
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

fn size(field: &str, v: u32, default: u32) -> ApiResult<u32> {
    let v = if v == 0 { default } else { v };
    if !(crate::progress::chart::MIN_SIZE..=crate::progress::chart::MAX_SIZE).contains(&v) {
        return Err(ApiError::field(
            field,
            "CHART_SIZE_INVALID",
            format!(
                "{v} px is outside {}..={}",
                crate::progress::chart::MIN_SIZE,
                crate::progress::chart::MAX_SIZE
            ),
        ));
    }
    Ok(v)
}

/// RenderProgressChart against any store.
pub async fn chart(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    r: &proto::RenderProgressChartRequest,
) -> ApiResult<proto::ProgressChart> {
    let width = size("width", r.width, DEFAULT_WIDTH)?;
    let height = size("height", r.height, DEFAULT_HEIGHT)?;
    let request = r
        .query
        .as_ref()
        .ok_or_else(|| ApiError::field("query", "FIELD_REQUIRED", "the progress query is required"))?;
    let q = query("query.", request)?;
    super::record_patient(&q.patient);
    let (series, _) = series(reader, clinic, &q).await?;
    let side = if request.side == proto::Side::Left as i32 {
        "left"
    } else {
        "right"
    };
    let title = format!("Progress, {side} hand");
    let svg = render_svg(&series, width, height, &title).map_err(|e| match e {
        ChartError::BadSize { dimension, .. } => ApiError::field(dimension, "CHART_SIZE_INVALID", e.to_string()),
        ChartError::Render(_) => ApiError::Store(StoreError::Corrupt(e.to_string())),
    })?;
    Ok(proto::ProgressChart {
        svg,
        series_count: series.len() as u32,
    })
}

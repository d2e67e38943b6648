//! `SessionService.GetProgress`, `RenderProgressChart` and `RenderProgressReport`: the request
//! converted to a [`ProgressQuery`], one call of `service::progress`, the answer converted back.

use super::convert::bounded_text;
use super::convert::{finger, finger_to_proto, joint, joint_to_proto, modality, optional_micros, side, timestamp};
use super::error::{ApiError, ApiResult};
use crate::domain::{ClinicId, PatientId};
use crate::progress::{MetricKind, MetricSelector, MetricSeries};
use crate::proto;
use crate::service::progress::{self as service, MetricsReader, ProgressQuery};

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

/// Also used by `handmodel chart --addr` to build its request.
pub fn metric_kind_to_proto(k: MetricKind) -> i32 {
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
    service::check_selector(field, &selector)?;
    Ok(selector)
}

/// The query of a progress request, its fields checked in the order they are read.
fn query(prefix: &'static str, r: &proto::GetProgressRequest) -> ApiResult<ProgressQuery> {
    let f = |name: &str| format!("{prefix}{name}");
    let patient = PatientId::parse_name(&f("parent"), &r.parent)?;
    let side = side(&f("side"), r.side)?;
    let start_after = optional_micros(&f("start_after"), r.start_after.as_ref())?;
    let start_before = optional_micros(&f("start_before"), r.start_before.as_ref())?;
    service::check_time_range(f("start_before"), start_after, start_before)?;
    let modality = (r.modality != 0)
        .then(|| modality(&f("modality"), r.modality))
        .transpose()?;
    let exercise = (!r.exercise.is_empty())
        .then(|| bounded_text(&f("exercise"), r.exercise.clone()))
        .transpose()?;
    service::check_selector_count(f("metrics"), r.metrics.len())?;
    let metrics = r
        .metrics
        .iter()
        .enumerate()
        .map(|(i, s)| selector(&f(&format!("metrics[{i}]")), s))
        .collect::<ApiResult<Vec<_>>>()?;
    Ok(ProgressQuery {
        field_prefix: prefix,
        patient,
        side,
        start_after,
        start_before,
        modality,
        exercise,
        metrics,
        finger: optional_finger(&f("finger"), r.finger)?,
        joint: optional_joint(&f("joint"), r.joint)?,
    })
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

/// GetProgress.
pub async fn progress(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    r: &proto::GetProgressRequest,
) -> ApiResult<proto::Progress> {
    let q = query("", r)?;
    super::record_patient(&q.patient);
    let answer = service::progress(reader, clinic, &q).await?;
    Ok(proto::Progress {
        series: answer.series.into_iter().map(series_to_proto).collect(),
        session_count: answer.session_count,
    })
}

fn progress_query(query: Option<&proto::GetProgressRequest>) -> ApiResult<ProgressQuery> {
    let request = query.ok_or_else(|| ApiError::field("query", "FIELD_REQUIRED", "the progress query is required"))?;
    self::query("query.", request)
}

/// RenderProgressChart.
pub async fn chart(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    r: &proto::RenderProgressChartRequest,
) -> ApiResult<proto::ProgressChart> {
    let (width, height) = service::chart_size(r.width, r.height)?;
    let q = progress_query(r.query.as_ref())?;
    super::record_patient(&q.patient);
    let answer = service::chart(reader, clinic, &q, width, height).await?;
    Ok(proto::ProgressChart {
        series_count: answer.series_count as u32,
        height: answer.rendered.height.ceil() as u32,
        panel_count: answer.rendered.panels.len() as u32,
        svg: answer.rendered.svg,
    })
}

/// RenderProgressReport.
pub async fn report(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    r: &proto::RenderProgressReportRequest,
) -> ApiResult<proto::ProgressReport> {
    let q = progress_query(r.query.as_ref())?;
    super::record_patient(&q.patient);
    let answer = service::report(reader, clinic, &q).await?;
    Ok(proto::ProgressReport {
        html: answer.html,
        session_count: answer.session_count,
        table_rows: answer.table_rows,
    })
}

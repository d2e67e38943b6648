//! The progress use cases (GetProgress, RenderProgressChart, RenderProgressReport, and
//! `handmodel chart` / `handmodel report` against a database file): series of the stored metrics
//! of closed sessions (no sample is read), graded against the TAM normal chosen at read time
//! (`tam_normal`), parsed once per closed session (`metrics_cache`).

pub mod metrics_cache;
pub mod tam_normal;

use std::sync::Arc;

pub use metrics_cache::{DEFAULT_METRICS_CACHE_SESSIONS, MetricsCache, MetricsKey};
pub use tam_normal::{JointRanges, MetricsReader, TamNormals};

use crate::domain::{ClinicId, PatientId, SessionId, SessionName};
use crate::kinematics::{Finger, JointId, Modality, Side};
use crate::progress::SessionMetrics;
use crate::progress::chart::{DEFAULT_WIDTH, Rendered, check_size};
use crate::progress::figures::{self, DefaultContext, TamNormalInUse, default_chart, default_selectors, series_chart};
use crate::progress::report::{
    FingerTam, REPORT_CHART_WIDTH, ReportInput, ReportSession, ReportTrend, report_html, table_row_count,
};
use crate::progress::{ChartError, MetricKind, MetricSelector, MetricSeries, SessionPoint, build_series, render};
use crate::service::{ServiceError, ServiceResult};
use crate::store::{Micros, SessionFilter, StoreError};

/// Selectors one query may name.
pub const MAX_SELECTORS: usize = 64;

/// Which closed sessions of a patient's hand, and which of their metrics.
#[derive(Debug, Clone)]
pub struct ProgressQuery {
    /// Where the query sits in the caller's request ("" or "query."), for field names in errors.
    pub field_prefix: &'static str,
    pub patient: PatientId,
    pub side: Side,
    /// Sessions starting at or after this time.
    pub start_after: Option<Micros>,
    /// Sessions starting before this time.
    pub start_before: Option<Micros>,
    pub modality: Option<Modality>,
    pub exercise: Option<String>,
    /// The metrics asked for; none (and no finger or joint): the default chart's.
    pub metrics: Vec<MetricSelector>,
    /// Every metric of this finger.
    pub finger: Option<Finger>,
    /// Every metric of this joint.
    pub joint: Option<JointId>,
}

/// A time range that holds no time is refused (`field` names its end).
pub fn check_time_range(field: impl Into<String>, after: Option<Micros>, before: Option<Micros>) -> ServiceResult<()> {
    match (after, before) {
        (Some(a), Some(b)) if a >= b => Err(ServiceError::field(
            field,
            "TIME_RANGE_EMPTY",
            "must be after start_after",
        )),
        _ => Ok(()),
    }
}

/// At most [`MAX_SELECTORS`] selectors (`field` names the list).
pub fn check_selector_count(field: impl Into<String>, count: usize) -> ServiceResult<()> {
    if count > MAX_SELECTORS {
        return Err(ServiceError::Limit {
            field: field.into(),
            reason: format!("{count} metrics; at most {MAX_SELECTORS}"),
        });
    }
    Ok(())
}

/// A selector that names what its kind needs (`field` names it).
pub fn check_selector(field: impl Into<String>, s: &MetricSelector) -> ServiceResult<()> {
    s.validate()
        .map_err(|e| ServiceError::field(field, "METRIC_SELECTOR_INVALID", e.to_string()))
}

/// A requested chart size: width 0 means 800, height 0 what the panels need.
pub fn chart_size(width: u32, height: u32) -> ServiceResult<(u32, u32)> {
    let width = if width == 0 { DEFAULT_WIDTH } else { width };
    check_size(width, height).map_err(size_error)?;
    Ok((width, height))
}

fn size_error(e: ChartError) -> ServiceError {
    match e {
        ChartError::BadSize { dimension, .. } => ServiceError::field(dimension, "CHART_SIZE_INVALID", e.to_string()),
    }
}

impl ProgressQuery {
    /// The checks of [`check_time_range`], [`check_selector_count`] and [`check_selector`], in
    /// the order a request's fields are read.
    pub fn check(&self) -> ServiceResult<()> {
        let f = |name: &str| format!("{}{name}", self.field_prefix);
        check_time_range(f("start_before"), self.start_after, self.start_before)?;
        check_selector_count(f("metrics"), self.metrics.len())?;
        for (i, s) in self.metrics.iter().enumerate() {
            check_selector(f(&format!("metrics[{i}]")), s)?;
        }
        Ok(())
    }

    fn filter(&self) -> SessionFilter {
        SessionFilter {
            start_after: self.start_after,
            start_before: self.start_before,
            side: Some(self.side),
            modality: self.modality,
            exercise: self.exercise.clone(),
            ..SessionFilter::default()
        }
    }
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
async fn session_metrics(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    q: &ProgressQuery,
    filter: &SessionFilter,
) -> ServiceResult<Vec<Found>> {
    // One more than the limit: a query over more sessions is refused, not cut silently (a cut
    // would lose the newest sessions or the baseline).
    let max = reader.max_sessions;
    let within_limit = |found: usize| {
        if found > max as usize {
            return Err(ServiceError::Limit {
                field: format!("{}start_after", q.field_prefix),
                reason: format!("more than {max} closed sessions match; narrow the time range"),
            });
        }
        Ok(())
    };
    let keys = reader
        .sessions
        .closed_session_keys(clinic, q.patient, filter, max.saturating_add(1))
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
        .closed_sessions(clinic, q.patient, filter, max.saturating_add(1))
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

/// The sessions of a query, graded against the normal chosen now (`tam_normal`), not
/// necessarily the one stored, with the normals that graded them.
struct Loaded {
    found: Vec<Found>,
    normals: TamNormals,
}

async fn load(reader: MetricsReader<'_>, clinic: ClinicId, q: &ProgressQuery) -> ServiceResult<Loaded> {
    let filter = q.filter();
    let (normals, mut found) = tokio::try_join!(
        TamNormals::load(reader, clinic, q.patient, |s| s == q.side),
        session_metrics(reader, clinic, q, &filter)
    )?;
    for f in &mut found {
        if let Some(m) = normals.regraded(q.side, f.modality, &f.exercise, &f.metrics) {
            f.metrics = Arc::new(m);
        }
    }
    Ok(Loaded { found, normals })
}

/// The series of `selectors` (or of the query's) over loaded sessions.
fn series_of(q: &ProgressQuery, found: &[Found], selectors: Option<&[MetricSelector]>) -> Vec<MetricSeries> {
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
        None => build_series(&points, &q.metrics, q.finger, q.joint),
    }
}

/// The answer of a progress query.
#[derive(Debug, Clone)]
pub struct Progress {
    pub series: Vec<MetricSeries>,
    /// The closed sessions behind the series.
    pub session_count: u32,
}

/// GetProgress: the series a query names over the patient's closed sessions.
pub async fn progress(reader: MetricsReader<'_>, clinic: ClinicId, q: &ProgressQuery) -> ServiceResult<Progress> {
    q.check()?;
    let loaded = load(reader, clinic, q).await?;
    Ok(Progress {
        series: series_of(q, &loaded.found, None),
        session_count: loaded.found.len() as u32,
    })
}

/// A rendered chart and the number of series drawn.
#[derive(Debug, Clone)]
pub struct ProgressChart {
    pub rendered: Rendered,
    pub series_count: usize,
}

/// The chart of a query: the default chart when it names no metric, finger or joint, else the
/// series it names (or lists) laid out by the same rules; with the rendered session count.
async fn chart_of(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    q: &ProgressQuery,
    width: u32,
    height: u32,
) -> ServiceResult<(Rendered, usize, Loaded, String)> {
    let (patient, loaded) = tokio::try_join!(
        async {
            reader
                .patients
                .get_patient(clinic, q.patient)
                .await
                .map_err(ServiceError::from)
        },
        load(reader, clinic, q)
    )?;
    let side = q.side.as_str();
    let default = q.metrics.is_empty() && q.finger.is_none() && q.joint.is_none();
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
    // The size was checked before anything was read: a render failure is the service's own.
    let rendered = render(&chart, width, height).map_err(|e| ServiceError::internal("render progress chart", e))?;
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

/// RenderProgressChart: the chart of a query, `width` x `height` as [`chart_size`] reads them.
pub async fn chart(
    reader: MetricsReader<'_>,
    clinic: ClinicId,
    q: &ProgressQuery,
    width: u32,
    height: u32,
) -> ServiceResult<ProgressChart> {
    let (width, height) = chart_size(width, height)?;
    q.check()?;
    let (rendered, series_count, _, _) = chart_of(reader, clinic, q, width, height).await?;
    Ok(ProgressChart { rendered, series_count })
}

/// A rendered report.
#[derive(Debug, Clone)]
pub struct ProgressReport {
    /// One HTML page for A4.
    pub html: String,
    pub session_count: u32,
    /// Rows of the session table.
    pub table_rows: u32,
}

/// RenderProgressReport: the chart of a query, its sessions and trends as one HTML page.
pub async fn report(reader: MetricsReader<'_>, clinic: ClinicId, q: &ProgressQuery) -> ServiceResult<ProgressReport> {
    q.check()?;
    let (rendered, _, loaded, title) = chart_of(reader, clinic, q, REPORT_CHART_WIDTH, 0).await?;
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
    let mut trend_selectors: Vec<MetricSelector> = Finger::ALL
        .iter()
        .map(|&f| MetricSelector::finger(MetricKind::TamPercent, f))
        .collect();
    trend_selectors.extend([
        MetricSelector::session(MetricKind::Sparc),
        MetricSelector::session(MetricKind::Repetitions),
    ]);
    let trends = series_of(q, &loaded.found, Some(&trend_selectors))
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
        Some(TamNormalInUse::Population) | None => "TAM normal: 260° (thumb 140°)",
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
    Ok(ProgressReport {
        html: report_html(&input),
        session_count,
        table_rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{ApiKeyId, Caller, Role};
    use crate::store::sqlite::SqliteStore;
    use crate::store::{NewPatient, PatientRepository, TenancyRepository};

    async fn fresh() -> (tempfile::TempDir, SqliteStore, ClinicId, PatientId) {
        let dir = tempfile::tempdir().expect("temp dir");
        let store = SqliteStore::open(&dir.path().join("t.db")).await.expect("opens");
        let clinic = store.create_clinic("North").await.expect("clinic").id;
        let caller = Caller {
            clinic,
            key: ApiKeyId::new_random(),
            role: Role::ReadWrite,
            method: "test",
        };
        let new = NewPatient {
            clinic_reference: "P-1".to_owned(),
            dominant_side: None,
            affected_hands: None,
        };
        let patient = store
            .create_patient(&caller, new, None)
            .await
            .expect("patient")
            .record
            .id;
        (dir, store, clinic, patient)
    }

    fn reader<'a>(store: &'a SqliteStore, cache: &'a MetricsCache) -> MetricsReader<'a> {
        MetricsReader {
            patients: store,
            sessions: store,
            cache,
            max_sessions: 10,
        }
    }

    fn query(patient: PatientId) -> ProgressQuery {
        ProgressQuery {
            field_prefix: "query.",
            patient,
            side: Side::Right,
            start_after: None,
            start_before: None,
            modality: None,
            exercise: None,
            metrics: Vec::new(),
            finger: None,
            joint: None,
        }
    }

    fn field_code(e: ServiceError) -> (String, &'static str) {
        let ServiceError::Field(f) = e else {
            panic!("not a field error: {e}");
        };
        (f.field, f.code)
    }

    #[tokio::test]
    async fn a_patient_without_sessions_has_empty_series_a_chart_and_a_report() {
        let (_dir, store, clinic, patient) = fresh().await;
        let cache = MetricsCache::default();
        let reader = reader(&store, &cache);
        let mut q = query(patient);
        q.metrics = vec![MetricSelector::session(MetricKind::Sparc)];
        let p = progress(reader, clinic, &q).await.expect("progress");
        assert_eq!(p.session_count, 0);
        assert!(p.series.iter().all(|s| s.points.is_empty()));
        let c = chart(reader, clinic, &query(patient), 0, 0).await.expect("chart");
        assert!(c.rendered.svg.starts_with("<svg"), "{}", c.rendered.svg);
        let r = report(reader, clinic, &query(patient)).await.expect("report");
        assert_eq!((r.session_count, r.table_rows), (0, 0));
        assert!(r.html.contains("P-1"));
        // Another clinic does not see the patient.
        let other = chart(reader, ClinicId::new_random(), &query(patient), 0, 0).await;
        assert!(matches!(other, Err(ServiceError::Store(_))), "{other:?}");
        store.close().await;
    }

    #[tokio::test]
    async fn queries_and_sizes_are_checked_before_the_store_is_read() {
        let (_dir, store, clinic, patient) = fresh().await;
        let cache = MetricsCache::default();
        let reader = reader(&store, &cache);
        let mut q = query(patient);
        q.start_after = Some(2);
        q.start_before = Some(1);
        let e = progress(reader, clinic, &q).await.expect_err("empty range");
        assert_eq!(field_code(e), ("query.start_before".to_owned(), "TIME_RANGE_EMPTY"));
        let mut q = query(patient);
        q.metrics = vec![MetricSelector::session(MetricKind::JointRange)];
        let e = report(reader, clinic, &q)
            .await
            .expect_err("joint kind without a joint");
        assert_eq!(
            field_code(e),
            ("query.metrics[0]".to_owned(), "METRIC_SELECTOR_INVALID")
        );
        q.metrics = vec![MetricSelector::session(MetricKind::Sparc); MAX_SELECTORS + 1];
        let e = progress(reader, clinic, &q).await.expect_err("too many");
        assert!(
            matches!(e, ServiceError::Limit { ref field, .. } if field == "query.metrics"),
            "{e}"
        );
        let e = chart(reader, clinic, &query(patient), 100, 0)
            .await
            .expect_err("too narrow");
        assert_eq!(field_code(e), ("width".to_owned(), "CHART_SIZE_INVALID"));
        assert!(cache.is_empty());
        store.close().await;
    }
}

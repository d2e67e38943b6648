//! The tonic services: validate -> convert -> call core/store -> convert back. Proto types
//! stay in this layer.

pub mod auth;
pub mod calibration;
pub mod clinic;
pub mod convert;
pub mod error;
pub mod kinematics;
pub mod kinematics_options;
pub mod kinematics_stream;
pub mod methods;
pub mod model_convert;
pub mod models;
pub mod oversize;
pub mod page_token;
pub mod paging;
pub mod patients;
pub mod progress;
pub mod session_convert;
pub mod sessions;
pub mod streams;

/// `metrics_cache` names it here until the progress use cases move into the service.
use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tonic::{Response, Status};
use tracing::Instrument;

use crate::domain::PatientId;
use crate::service::models::ModelService;
use crate::service::progress::{MetricsCache, MetricsReader};
use crate::store::{PatientRepository, RecordingRepository, SessionRepository};
use error::{ApiError, ApiResult};
use page_token::PageTokens;
use streams::StreamSlots;

/// Server limits (configuration; defaults in `config`).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Items in one batch request.
    pub max_batch: usize,
    /// Samples of one workspace request.
    pub max_workspace_samples: usize,
    /// Results per streamed batch message.
    pub stream_chunk: usize,
    /// Samples in one uploaded chunk.
    pub max_samples_per_chunk: usize,
    /// Samples in one calibration recording.
    pub max_recording_samples: usize,
    /// Longest a client stream may go without a message (`None`: no limit).
    pub stream_idle_timeout: Option<Duration>,
    /// Largest message either way (`--max-message-bytes`): a unary answer that would be larger is
    /// refused with LIMIT_EXCEEDED before tonic fails it without an ErrorInfo.
    pub max_message_bytes: usize,
    /// Closed sessions one progress query may cover.
    pub max_progress_sessions: u32,
}

/// Closed sessions a progress query may cover unless configured otherwise (years of daily
/// sessions).
pub const DEFAULT_MAX_PROGRESS_SESSIONS: u32 = 10_000;

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_batch: 100_000,
            max_workspace_samples: 2_000_000,
            stream_chunk: 1_000,
            max_samples_per_chunk: 10_000,
            max_recording_samples: 200_000,
            stream_idle_timeout: Some(Duration::from_secs(60)),
            max_message_bytes: 16 << 20,
            max_progress_sessions: DEFAULT_MAX_PROGRESS_SESSIONS,
        }
    }
}

/// Refuses a unary answer that would exceed `max` bytes on the wire, naming `field` (what the
/// caller can narrow): tonic would end such a call with a bare OUT_OF_RANGE in the trailers,
/// which the oversize layer cannot see.
pub(crate) fn check_answer_size(field: &str, answer: &impl prost::Message, max: usize) -> ApiResult<()> {
    let len = answer.encoded_len();
    if len > max {
        return Err(ApiError::Limit {
            field: field.to_owned(),
            reason: format!(
                "the answer would be {len} bytes, more than the server's limit of {max} (--max-message-bytes); ask for fewer metrics or a shorter time range"
            ),
        });
    }
    Ok(())
}

/// What every service shares.
pub struct AppState {
    pub patients: Arc<dyn PatientRepository>,
    pub recordings: Arc<dyn RecordingRepository>,
    pub sessions: Arc<dyn SessionRepository>,
    /// The model use cases and the cache of built versions.
    pub model_service: ModelService,
    /// Parsed metrics of closed sessions (GetProgress, RenderProgressChart).
    pub metrics: MetricsCache,
    pub tokens: PageTokens,
    pub limits: Limits,
    pub streams: Arc<StreamSlots>,
}

impl AppState {
    /// What session metrics are read and graded from.
    pub fn metrics_reader(&self) -> MetricsReader<'_> {
        MetricsReader {
            patients: self.patients.as_ref(),
            sessions: self.sessions.as_ref(),
            cache: &self.metrics,
            max_sessions: self.limits.max_progress_sessions,
        }
    }
}

/// Runs one RPC inside a span with its method and (once known) the opaque patient id, and
/// records the status and latency when it ends. The span and the per-call event are at debug
/// level: at info, span bookkeeping alone cost 12 % of unary FK throughput. Failures are logged
/// at info with the method, status and latency (and the patient when the debug span is on).
pub async fn rpc<T, Fut>(method: &'static str, body: Fut) -> Result<Response<T>, Status>
where
    Fut: Future<Output = ApiResult<T>>,
{
    let span = tracing::debug_span!("rpc", method, patient = tracing::field::Empty);
    let start = Instant::now();
    let result = body.instrument(span.clone()).await.map_err(Status::from);
    let latency_us = start.elapsed().as_micros() as u64;
    let _entered = span.enter();
    match &result {
        Ok(_) => tracing::debug!(status = "OK", latency_us, "rpc"),
        Err(s) => tracing::info!(method, status = ?s.code(), latency_us, "rpc failed"),
    }
    result.map(Response::new)
}

/// Adds the opaque patient id to the current RPC span (never a clinic reference).
pub fn record_patient(patient: &PatientId) {
    tracing::Span::current().record("patient", tracing::field::display(patient));
}

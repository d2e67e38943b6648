//! The session use cases: start (idempotent by request_id), read and list (a closed session's
//! TAM graded against the normal that applies now), close (the metrics computed from every
//! stored chunk and stored with the close), the stored samples read back, delete; and the
//! [`IngestSession`] that records chunks into an open session.

use std::sync::Arc;

use super::ingest::IngestSession;
use super::ingest::errors::layout_error;
use super::ingest::open::OpenSession;
use super::models::{ModelRef, ModelService};
use super::progress::{MetricsReader, TamNormals};
use super::{ServiceError, ServiceResult};
use crate::domain::{Caller, ClinicId, ModelVersionName, PatientId, RequestId, SessionName};
use crate::kinematics::{HandModel, Modality, Side};
use crate::progress::SessionMetrics;
use crate::sessions::chunk::{self, ChunkData, JoinedSamples};
use crate::sessions::metrics::{MetricsContext, SessionSamples, compute_metrics};
use crate::sessions::samples::{SampleConverter, SampleKind, SampleLayout};
use crate::store::{Micros, NewSession, SessionCursor, SessionFilter, SessionRecord, SessionRepository, StoreError};

/// Chunks read per database round trip when closing or reading a session.
pub const CHUNKS_PER_READ: u32 = 32;

/// Attempts of a close whose session took new chunks while its metrics were computed.
const CLOSE_ATTEMPTS: usize = 3;

/// What a new session records (every value checked by the caller's conversion).
#[derive(Debug, Clone, PartialEq)]
pub struct StartSession {
    pub patient: PatientId,
    /// The model version the session records with (`Latest`: the patient's newest of a side).
    pub model: ModelRef,
    /// The side the caller expects the model to be of, if it said.
    pub side: Option<Side>,
    pub modality: Modality,
    pub exercise: String,
    pub layout: SampleLayout,
    pub start_time: Micros,
    pub request_id: Option<RequestId>,
}

/// One page of a patient's sessions, newest start first.
#[derive(Debug, Clone)]
pub struct SessionPage {
    pub sessions: Vec<SessionRecord>,
    /// Where the next page starts, when more follow.
    pub next: Option<SessionCursor>,
}

/// Stored chunks of a session in seq order, decoded one at a time as they are taken.
pub struct SamplePage {
    blobs: Vec<(u64, Vec<u8>)>,
    /// No chunk follows this page's last.
    pub done: bool,
}

impl IntoIterator for SamplePage {
    type Item = ServiceResult<(u64, ChunkData)>;
    type IntoIter = std::iter::Map<std::vec::IntoIter<(u64, Vec<u8>)>, fn((u64, Vec<u8>)) -> Self::Item>;

    fn into_iter(self) -> Self::IntoIter {
        fn decoded((seq, blob): (u64, Vec<u8>)) -> ServiceResult<(u64, ChunkData)> {
            let data = chunk::decode(&blob).map_err(|e| StoreError::Corrupt(format!("chunk {seq}: {e}")))?;
            Ok((seq, data))
        }
        self.blobs.into_iter().map(decoded as fn(_) -> _)
    }
}

/// The session use cases over the server's (or a database file's) repositories.
#[derive(Clone, Copy)]
pub struct SessionService<'a> {
    pub sessions: &'a Arc<dyn SessionRepository>,
    pub models: &'a ModelService,
    /// What closed sessions are graded from.
    pub metrics: MetricsReader<'a>,
    /// Samples in one chunk at most.
    pub max_samples_per_chunk: usize,
}

impl SessionService<'_> {
    /// Starts a session with the model it names; a retry with the same `request_id` answers the
    /// session the first call started (as it is now: it may have been closed since).
    pub async fn start(&self, caller: &Caller, s: StartSession) -> ServiceResult<SessionRecord> {
        let clinic = caller.clinic;
        let patient = s.patient;
        let version = match s.model {
            ModelRef::Version(name) => name.version,
            ModelRef::Latest { patient, side } => self.models.latest(clinic, patient, side).await?.version,
        };
        let loaded = self.models.load(clinic, ModelVersionName { patient, version }).await?;
        let model_side = loaded.model.side();
        if s.side.is_some_and(|side| side != model_side) {
            return Err(ServiceError::Precondition {
                field: "side".to_owned(),
                code: "SIDE_MISMATCH",
                reason: format!("the model version is of the {model_side:?} hand"),
            });
        }
        let converter = SampleConverter::new(&loaded.model, s.modality, &s.layout).map_err(layout_error)?;
        let new = NewSession {
            model_version: version,
            side: model_side,
            modality: s.modality,
            exercise: s.exercise,
            layout: s.layout,
            sample_width: converter.width() as u32,
            start_time: s.start_time,
        };
        let created = self.sessions.start_session(caller, patient, new, s.request_id).await?;
        self.graded(clinic, created.record).await
    }

    /// One session of the clinic's patient, graded.
    pub async fn get(&self, clinic: ClinicId, name: SessionName) -> ServiceResult<SessionRecord> {
        let record = self.sessions.get_session(clinic, name.patient, name.session).await?;
        self.graded(clinic, record).await
    }

    /// Checks that the clinic's session exists (NOT_FOUND otherwise).
    pub async fn exists(&self, clinic: ClinicId, name: SessionName) -> ServiceResult<()> {
        self.sessions.get_session(clinic, name.patient, name.session).await?;
        Ok(())
    }

    /// The patient's sessions matching `filter` that start before `before`, newest first, at
    /// most `limit`, graded.
    pub async fn list(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        before: Option<SessionCursor>,
        limit: u32,
    ) -> ServiceResult<SessionPage> {
        let mut rows = self
            .sessions
            .list_sessions(clinic, patient, filter, before, limit.saturating_add(1))
            .await?;
        let more = rows.len() > limit as usize;
        rows.truncate(limit as usize);
        let next = match (more, rows.last()) {
            (true, Some(last)) => Some(SessionCursor {
                start_time: last.start_time,
                id: last.id,
            }),
            _ => None,
        };
        let graded = |side| rows.iter().any(|r| r.closed && r.side == side);
        let normals = TamNormals::load(self.metrics, clinic, patient, graded).await?;
        let sessions = rows.into_iter().map(|r| regraded(r, &normals)).collect();
        Ok(SessionPage { sessions, next })
    }

    /// Closes a session with the metrics of all its samples (graded). Chunks that land while the
    /// metrics are computed make the close start over, a few times at most, then it answers
    /// `SessionChanged`. Closing a closed session answers it as it is.
    pub async fn close(&self, caller: &Caller, name: SessionName) -> ServiceResult<SessionRecord> {
        let clinic = caller.clinic;
        for _ in 0..CLOSE_ATTEMPTS {
            let open = OpenSession::read(self.sessions.as_ref(), self.models, clinic, name).await?;
            if open.record.closed {
                return self.graded(clinic, open.record).await;
            }
            let measured = SampleConverter::new(&open.loaded.model, open.modality, &open.layout)
                .map_err(layout_error)?
                .measured();
            let chunks = self.read_all(clinic, &open).await?;
            let loaded = open.loaded.clone();
            let modality = open.modality;
            let metrics =
                tokio::task::spawn_blocking(move || session_metrics(&loaded.model, modality, measured, &chunks))
                    .await
                    .map_err(|e| ServiceError::internal("session metrics task", e))??;
            match self
                .sessions
                .close_session(caller, name.patient, name.session, open.record.next_seq, &metrics)
                .await
            {
                Ok(record) => return self.graded(clinic, record).await,
                Err(StoreError::SessionChanged { .. }) => continue,
                Err(e) => return Err(e.into()),
            }
        }
        Err(StoreError::SessionChanged { session: name.session }.into())
    }

    /// Opens the session for recording chunks into it.
    pub async fn ingest(&self, caller: Caller, name: SessionName) -> ServiceResult<IngestSession> {
        IngestSession::open(
            self.sessions.clone(),
            self.models,
            caller,
            name,
            self.max_samples_per_chunk,
        )
        .await
    }

    /// Stored chunks from seq `from` on, [`CHUNKS_PER_READ`] at most.
    pub async fn samples(&self, clinic: ClinicId, name: SessionName, from: u64) -> ServiceResult<SamplePage> {
        let blobs = self
            .sessions
            .read_chunks(clinic, name.patient, name.session, from, CHUNKS_PER_READ)
            .await?;
        let done = blobs.len() < CHUNKS_PER_READ as usize;
        Ok(SamplePage { blobs, done })
    }

    /// Deletes a session with its chunks (and forgets its cached metrics).
    pub async fn delete(&self, caller: &Caller, name: SessionName) -> ServiceResult<()> {
        self.sessions.delete_session(caller, name.patient, name.session).await?;
        self.metrics.cache.forget_session(name.patient, name.session);
        Ok(())
    }

    /// A closed session's TAM graded against the normal that applies now
    /// (src/service/progress/tam_normal.rs).
    async fn graded(&self, clinic: ClinicId, r: SessionRecord) -> ServiceResult<SessionRecord> {
        let normals = TamNormals::load(self.metrics, clinic, r.patient_id, |s| r.closed && s == r.side).await?;
        Ok(regraded(r, &normals))
    }

    /// Reads every chunk of a session and joins them into one series (decoded straight into it).
    async fn read_all(&self, clinic: ClinicId, open: &OpenSession) -> ServiceResult<JoinedSamples> {
        let (patient, session) = (open.name.patient, open.name.session);
        let capacity = usize::try_from(open.record.sample_count).unwrap_or(0);
        let mut joined = JoinedSamples::with_capacity(capacity, open.layout.kind == SampleKind::Fingertips);
        let mut from = 0;
        loop {
            let page = self
                .sessions
                .read_chunks(clinic, patient, session, from, CHUNKS_PER_READ)
                .await?;
            let done = page.len() < CHUNKS_PER_READ as usize;
            for (seq, blob) in page {
                chunk::decode_append(&blob, &mut joined)
                    .map_err(|e| StoreError::Corrupt(format!("chunk {seq}: {e}")))?;
                from = seq + 1;
            }
            if done {
                return Ok(joined);
            }
        }
    }
}

/// The record with its metrics graded against `normals`.
fn regraded(mut r: SessionRecord, normals: &TamNormals) -> SessionRecord {
    if let Some(m) = r.metrics.as_ref()
        && let Some(graded) = normals.regraded(r.side, r.modality, &r.exercise, m)
    {
        r.metrics = Some(graded);
    }
    r
}

/// Computes a session's metrics from its stored chunks, TAM graded against 260 / 140 deg (the
/// other hand's TAM, when it is the normal, is applied when the metrics are read).
fn session_metrics(
    model: &HandModel,
    modality: Modality,
    measured: u32,
    joined: &JoinedSamples,
) -> ServiceResult<SessionMetrics> {
    let ctx = MetricsContext {
        model,
        modality,
        measured,
    };
    let samples = SessionSamples {
        t: &joined.t,
        joints: &joined.joints,
        outside_anatomical: &joined.outside_anatomical,
        outside_safe: &joined.outside_safe,
        ik_residual: joined.residuals.as_deref(),
    };
    compute_metrics(&ctx, &samples).map_err(|e| ServiceError::internal("session metrics", e))
}

#[cfg(test)]
pub(crate) mod tests;

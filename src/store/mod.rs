//! Persistence behind repository traits, with two implementations: SQLite (embedded, bundled;
//! the default, one server process per file) and PostgreSQL (`store::postgres`: several replicas
//! on one database server, row-level security per clinic). Both decode into the same row types
//! and records and share `store::codec`; [`Store`] is the backend-neutral handle the server
//! holds.

pub mod append;
pub mod backup;
pub mod codec;
#[cfg(test)]
mod contract;
pub mod postgres;
pub mod sqlite;

use std::sync::Arc;

use async_trait::async_trait;
use uuid::Uuid;

use crate::calibration::recording::{RecordingHeader, RecordingKind, RecordingSamples};
use crate::domain::RequestId;
use crate::domain::{
    AffectedHands, ApiKeyId, Caller, ClinicId, ModelSpec, PatientId, Provenance, RecordingId, Role, SecretDigest,
    SessionId,
};
use crate::kinematics::{JointId, Modality, Side};
use crate::progress::SessionMetrics;
use crate::sessions::samples::SampleLayout;

/// Errors of the store. The API layer maps each variant to a gRPC status in one table.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("patient {0} not found")]
    PatientNotFound(PatientId),
    #[error("model version {version} of patient {patient} not found")]
    ModelVersionNotFound { patient: PatientId, version: u32 },
    #[error("patient {patient} has no {side:?} hand model")]
    NoModelForSide { patient: PatientId, side: Side },
    #[error("etag mismatch: the resource is at etag {current}")]
    EtagMismatch { current: String },
    #[error("request_id {0} was already used for a different kind of request")]
    RequestIdReused(Uuid),
    #[error("recording {recording} of patient {patient} not found")]
    RecordingNotFound { patient: PatientId, recording: RecordingId },
    #[error("session {session} of patient {patient} not found")]
    SessionNotFound { patient: PatientId, session: SessionId },
    #[error("session {0} is closed")]
    SessionClosed(SessionId),
    #[error("seq {got} does not follow the last stored chunk: the next seq is {expected}")]
    SeqGap { expected: u64, got: u64 },
    #[error("t_s[0]: the chunk's first time {first_t_s} s does not follow the session's last sample at {last_t_s} s")]
    SampleTimeNotIncreasing { last_t_s: f64, first_t_s: f64 },
    #[error("session {session} changed while it was being closed")]
    SessionChanged { session: SessionId },
    #[error("clinic {0} not found")]
    ClinicNotFound(ClinicId),
    #[error("API key {0} not found")]
    ApiKeyNotFound(ApiKeyId),
    /// Data read from the database that does not decode (the message names the column).
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    /// A value the store could not encode for its column (nothing was written).
    #[error("{column}: the value cannot be encoded: {reason}")]
    Encode { column: &'static str, reason: String },
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    #[error("migration error: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
}

/// Every repository of one store (for a caller that needs all of them, e.g. the contract
/// tests); an `Arc<dyn Repositories>` converts to the `Arc<dyn ...Repository>` of each trait.
pub trait Repositories:
    PatientRepository + ModelRepository + SecretRepository + TenancyRepository + RecordingRepository + SessionRepository
{
}

impl<T> Repositories for T where
    T: PatientRepository
        + ModelRepository
        + SecretRepository
        + TenancyRepository
        + RecordingRepository
        + SessionRepository
{
}

/// The backend-neutral store handle: an enum over the two implementations (cheap to clone).
/// The service holds `Arc<dyn ...Repository>` of the concrete store ([`Store::repositories`]),
/// so a call on the hot paths (session append, model load) is one dynamic dispatch, as it was
/// with SQLite alone, with no match per call.
#[derive(Debug, Clone)]
pub enum Store {
    Sqlite(sqlite::SqliteStore),
    Postgres(postgres::PgStore),
}

impl Store {
    /// All repositories of the concrete store, behind one `Arc`.
    pub fn repositories(&self) -> Arc<dyn Repositories> {
        match self {
            Store::Sqlite(s) => Arc::new(s.clone()),
            Store::Postgres(s) => Arc::new(s.clone()),
        }
    }

    /// Closes the connection pools.
    pub async fn close(&self) {
        match self {
            Store::Sqlite(s) => s.close().await,
            Store::Postgres(s) => s.close().await,
        }
    }
}

/// Microseconds since the Unix epoch (UTC).
pub type Micros = i64;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PatientRecord {
    pub id: PatientId,
    pub clinic_reference: String,
    pub dominant_side: Option<Side>,
    /// `None`: not recorded.
    pub affected_hands: Option<AffectedHands>,
    pub created_at: Micros,
    pub updated_at: Micros,
    /// Incremented on every update; the API's etag.
    pub revision: u64,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewPatient {
    pub clinic_reference: String,
    pub dominant_side: Option<Side>,
    pub affected_hands: Option<AffectedHands>,
}

/// Fields to change; `None` leaves a field as it is.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PatientPatch {
    pub clinic_reference: Option<String>,
    pub dominant_side: Option<Option<Side>>,
    pub affected_hands: Option<Option<AffectedHands>>,
}

/// Keyset cursor of the patient list: creation time, then id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatientCursor {
    pub created_at: Micros,
    pub id: PatientId,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ModelVersionRecord {
    pub patient_id: PatientId,
    pub version: u32,
    /// `spec.side`.
    pub side: Side,
    pub spec: ModelSpec,
    pub provenance: Provenance,
    pub created_at: Micros,
}

/// A version to store; its side is `spec.side`.
#[derive(Debug, Clone, PartialEq)]
pub struct NewModelVersion {
    pub spec: ModelSpec,
    pub provenance: Provenance,
}

/// A create that may have been answered before (idempotent retry with the same request_id).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Created<T> {
    pub record: T,
    /// True when the request_id had been seen and the first result is returned.
    pub replayed: bool,
}

/// Every patient and model operation is scoped by the calling clinic: another clinic's patient
/// is `PatientNotFound`, exactly like one that does not exist. Writes take the whole `Caller` and
/// add their audit row in the same transaction as the change.
#[async_trait]
pub trait PatientRepository: Send + Sync {
    /// Creates a patient; with a request_id seen before, returns the patient created then.
    async fn create_patient(
        &self,
        caller: &Caller,
        new: NewPatient,
        request_id: Option<RequestId>,
    ) -> Result<Created<PatientRecord>, StoreError>;
    async fn get_patient(&self, clinic: ClinicId, id: PatientId) -> Result<PatientRecord, StoreError>;
    /// The clinic's patients after `after` in (created_at, id) order, at most `limit`.
    async fn list_patients(
        &self,
        clinic: ClinicId,
        after: Option<PatientCursor>,
        limit: u32,
    ) -> Result<Vec<PatientRecord>, StoreError>;
    /// Applies `patch` when `expected_revision` is the current revision (else `EtagMismatch`).
    async fn update_patient(
        &self,
        caller: &Caller,
        id: PatientId,
        expected_revision: u64,
        patch: PatientPatch,
    ) -> Result<PatientRecord, StoreError>;
    /// Deletes the patient and everything that belongs to them (model versions, idempotency
    /// records); with `expected_revision`, only when it matches.
    async fn delete_patient(
        &self,
        caller: &Caller,
        id: PatientId,
        expected_revision: Option<u64>,
    ) -> Result<(), StoreError>;
}

#[async_trait]
pub trait ModelRepository: Send + Sync {
    /// Stores the next version (max + 1 for the patient, atomically); idempotent by request_id.
    async fn create_model_version(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewModelVersion,
        request_id: Option<RequestId>,
    ) -> Result<Created<ModelVersionRecord>, StoreError>;
    /// The version that a create with `request_id` stored for `patient`, if one did: a retry looks
    /// before it redoes work whose inputs may be gone since. `RequestIdReused` when the id made
    /// something else (another kind, another patient).
    async fn model_version_of_request(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        request_id: RequestId,
    ) -> Result<Option<ModelVersionRecord>, StoreError>;
    async fn get_model_version(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        version: u32,
    ) -> Result<ModelVersionRecord, StoreError>;
    /// `Ok` when a version read earlier is still stored for the clinic, else the error
    /// [`get_model_version`](Self::get_model_version) would answer. A replica on a shared store
    /// asks this before it serves a cached build (another replica may have deleted the patient).
    /// The default reads the version; a backend may answer more cheaply.
    async fn check_model_version(&self, clinic: ClinicId, patient: PatientId, version: u32) -> Result<(), StoreError> {
        self.get_model_version(clinic, patient, version).await.map(|_| ())
    }
    /// The highest version of one side (`NoModelForSide` when there is none; `PatientNotFound`
    /// when the patient does not exist).
    async fn latest_model_version(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        side: Side,
    ) -> Result<ModelVersionRecord, StoreError>;
    /// The number of [`ModelRepository::latest_model_version`], without reading the version
    /// (for a caller that has the immutable versions cached).
    async fn latest_model_version_number(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        side: Side,
    ) -> Result<u32, StoreError>;
    /// Versions below `before` (newest first), optionally of one side, at most `limit`.
    async fn list_model_versions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        side: Option<Side>,
        before: Option<u32>,
        limit: u32,
    ) -> Result<Vec<ModelVersionRecord>, StoreError>;
}

/// Server-wide secrets kept in the database (e.g. the page-token signing key).
#[async_trait]
pub trait SecretRepository: Send + Sync {
    /// The 32-byte secret of this name, created at random on first use.
    async fn secret(&self, name: &str) -> Result<[u8; 32], StoreError>;
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClinicRecord {
    pub id: ClinicId,
    pub name: String,
    pub created_at: Micros,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiKeyRecord {
    pub id: ApiKeyId,
    pub clinic: ClinicId,
    pub digest: SecretDigest,
    pub role: Role,
    pub label: String,
    pub created_at: Micros,
    pub revoked_at: Option<Micros>,
}

/// A key to store: its public id and the digest of its secret.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewApiKey {
    pub id: ApiKeyId,
    pub digest: SecretDigest,
    pub role: Role,
    pub label: String,
}

/// One write the service performed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AuditRecord {
    /// Position in the trail (increasing).
    pub seq: i64,
    pub at: Micros,
    pub clinic: ClinicId,
    pub key: ApiKeyId,
    pub method: String,
    /// Resource name, e.g. `patients/{id}/models/3` (opaque ids only).
    pub resource: String,
    pub request_id: Option<Uuid>,
}

/// Clinics, their API keys and the audit trail (the admin CLI and the authentication layer).
#[async_trait]
pub trait TenancyRepository: Send + Sync {
    async fn create_clinic(&self, name: &str) -> Result<ClinicRecord, StoreError>;
    async fn list_clinics(&self) -> Result<Vec<ClinicRecord>, StoreError>;
    /// Stores a key of an existing clinic (`ClinicNotFound` otherwise).
    async fn create_api_key(&self, clinic: ClinicId, key: NewApiKey) -> Result<ApiKeyRecord, StoreError>;
    async fn find_api_key(&self, id: ApiKeyId) -> Result<Option<ApiKeyRecord>, StoreError>;
    /// Keys of one clinic, or of all, oldest first.
    async fn list_api_keys(&self, clinic: Option<ClinicId>) -> Result<Vec<ApiKeyRecord>, StoreError>;
    /// Marks the key revoked (idempotent: a revoked key keeps its first revocation time).
    async fn revoke_api_key(&self, id: ApiKeyId) -> Result<ApiKeyRecord, StoreError>;
    /// On a database without any API key: stores `key` for the only clinic there is (the
    /// 'legacy' clinic of an upgraded database), or for a new clinic named `clinic_name`.
    /// Returns the clinic, or `None` when keys exist already (nothing changes then).
    async fn bootstrap(&self, clinic_name: &str, key: NewApiKey) -> Result<Option<ClinicRecord>, StoreError>;
    /// Audit rows after `after_seq` in order, of one clinic or all, at most `limit`.
    async fn list_audit(
        &self,
        clinic: Option<ClinicId>,
        after_seq: i64,
        limit: u32,
    ) -> Result<Vec<AuditRecord>, StoreError>;
}

/// A stored recording's metadata (its samples are read with
/// [`RecordingRepository::get_recording_samples`]).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingRecord {
    pub id: RecordingId,
    pub patient_id: PatientId,
    pub joint: JointId,
    pub side: Side,
    pub kind: RecordingKind,
    pub sample_count: u32,
    pub duration_s: f64,
    pub header: RecordingHeader,
    pub created_at: Micros,
}

/// A recording to store: the store derives its kind, header, count and duration from the samples
/// and encodes them (`codec`).
#[derive(Debug, Clone, PartialEq)]
pub struct NewRecording {
    pub joint: JointId,
    pub side: Side,
    pub samples: RecordingSamples,
}

/// Keyset cursor of a patient's recordings, newest first: creation time, then id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordingCursor {
    pub created_at: Micros,
    pub id: RecordingId,
}

/// Calibration recordings of a clinic's patients (scoped like the patients themselves).
#[async_trait]
pub trait RecordingRepository: Send + Sync {
    /// Stores a recording of the patient; with a request_id seen before, returns that one.
    async fn create_recording(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewRecording,
        request_id: Option<RequestId>,
    ) -> Result<Created<RecordingRecord>, StoreError>;
    /// The recording's metadata (its samples are not read).
    async fn get_recording(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        id: RecordingId,
    ) -> Result<RecordingRecord, StoreError>;
    /// The recording's metadata and its samples, decoded.
    async fn get_recording_samples(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        id: RecordingId,
    ) -> Result<(RecordingRecord, RecordingSamples), StoreError>;
    /// Metadata of the patient's recordings before `before`, newest first, at most `limit`.
    async fn list_recordings(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        before: Option<RecordingCursor>,
        limit: u32,
    ) -> Result<Vec<RecordingRecord>, StoreError>;
    async fn delete_recording(&self, caller: &Caller, patient: PatientId, id: RecordingId) -> Result<(), StoreError>;
}

#[derive(Debug, Clone, PartialEq)]
pub struct SessionRecord {
    pub id: SessionId,
    pub patient_id: PatientId,
    pub model_version: u32,
    pub side: Side,
    pub modality: Modality,
    pub exercise: String,
    pub layout: SampleLayout,
    pub sample_width: u32,
    pub start_time: Micros,
    pub closed: bool,
    pub next_seq: u64,
    pub sample_count: u64,
    pub last_t_s: Option<f64>,
    pub created_at: Micros,
    pub closed_at: Option<Micros>,
    /// Once closed.
    pub metrics: Option<SessionMetrics>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct NewSession {
    pub model_version: u32,
    pub side: Side,
    pub modality: Modality,
    pub exercise: String,
    pub layout: SampleLayout,
    pub sample_width: u32,
    pub start_time: Micros,
}

/// One acknowledged chunk to store.
#[derive(Debug, Clone, PartialEq)]
pub struct NewChunk {
    pub seq: u64,
    pub sample_count: u32,
    pub first_t_s: f64,
    pub last_t_s: f64,
    /// `sessions::chunk::encode`.
    pub data: Vec<u8>,
}

/// What appending a chunk did.
#[derive(Debug, Clone, PartialEq)]
pub enum AppendOutcome {
    /// Stored and committed; the session now has this many samples.
    Stored { session_sample_count: u64 },
    /// A chunk with this seq was stored before: its blob, for the caller to compare.
    Exists { data: Vec<u8>, session_sample_count: u64 },
}

/// A closed session as [`SessionRepository::closed_session_keys`] lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClosedSessionKey {
    pub id: SessionId,
    pub start_time: Micros,
    pub closed_at: Option<Micros>,
    pub modality: Modality,
    pub exercise: String,
}

/// Keyset cursor of a patient's sessions, newest start first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionCursor {
    pub start_time: Micros,
    pub id: SessionId,
}

/// Which sessions a list or progress query covers.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionFilter {
    /// `start_time >= start_after`.
    pub start_after: Option<Micros>,
    /// `start_time < start_before`.
    pub start_before: Option<Micros>,
    pub side: Option<Side>,
    pub modality: Option<Modality>,
    pub exercise: Option<String>,
    pub closed_only: bool,
}

/// Therapy sessions of a clinic's patients and their chunks (scoped like the patients).
#[async_trait]
pub trait SessionRepository: Send + Sync {
    /// Starts a session; with a request_id seen before, returns the one started then.
    async fn start_session(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewSession,
        request_id: Option<RequestId>,
    ) -> Result<Created<SessionRecord>, StoreError>;
    async fn get_session(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        id: SessionId,
    ) -> Result<SessionRecord, StoreError>;
    /// Sessions matching `filter` before `before`, newest start first, at most `limit`.
    async fn list_sessions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        before: Option<SessionCursor>,
        limit: u32,
    ) -> Result<Vec<SessionRecord>, StoreError>;
    /// Closed sessions matching `filter` in start order, with their metrics (no chunk is read).
    async fn closed_sessions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        limit: u32,
    ) -> Result<Vec<SessionRecord>, StoreError>;
    /// What [`SessionRepository::closed_sessions`] lists, without the session's layout and
    /// metrics: for a caller that has the (immutable) metrics of closed sessions already.
    async fn closed_session_keys(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        limit: u32,
    ) -> Result<Vec<ClosedSessionKey>, StoreError>;
    /// Appends the chunk `next_seq` of an open session in one transaction (with its audit row);
    /// an older seq returns the stored chunk, a later one is `SeqGap`.
    async fn append_chunk(
        &self,
        caller: &Caller,
        patient: PatientId,
        session: SessionId,
        chunk: NewChunk,
    ) -> Result<AppendOutcome, StoreError> {
        self.append_chunks(caller, patient, session, vec![chunk]).await
    }
    /// Appends consecutive chunks (seqs `next_seq`, `next_seq + 1`, ...; times increasing) in
    /// one transaction, each with its audit row: all are committed or none. `Stored` counts the
    /// samples after the last. When the first seq is older than `next_seq`, nothing is written
    /// and `Exists` carries that first chunk's stored blob; a gap or a time that does not
    /// increase anywhere in the run is the error `append_chunk` gives for it.
    async fn append_chunks(
        &self,
        caller: &Caller,
        patient: PatientId,
        session: SessionId,
        chunks: Vec<NewChunk>,
    ) -> Result<AppendOutcome, StoreError>;
    /// The stored chunk `seq`, if any.
    async fn get_chunk(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        session: SessionId,
        seq: u64,
    ) -> Result<Option<Vec<u8>>, StoreError>;
    /// Chunks from `from_seq` in order, at most `limit`: (seq, blob).
    async fn read_chunks(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        session: SessionId,
        from_seq: u64,
        limit: u32,
    ) -> Result<Vec<(u64, Vec<u8>)>, StoreError>;
    /// Closes an open session with its metrics, if it still has `expected_next_seq` (else
    /// `SessionChanged`); a closed session is returned as it is.
    async fn close_session(
        &self,
        caller: &Caller,
        patient: PatientId,
        session: SessionId,
        expected_next_seq: u64,
        metrics: &SessionMetrics,
    ) -> Result<SessionRecord, StoreError>;
    /// Deletes a session (open or closed) with its chunks and metrics, and audits it; the freed
    /// pages are overwritten before it returns (as for a recording).
    async fn delete_session(&self, caller: &Caller, patient: PatientId, session: SessionId) -> Result<(), StoreError>;
}

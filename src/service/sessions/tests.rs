//! The session use cases in process, over a fresh SQLite store in a temp dir. The fixture is
//! shared with `service::ingest`'s tests.

use std::sync::{Arc, Mutex};

use async_trait::async_trait;

use super::*;
use crate::domain::{AffectedHands, SessionId};
use crate::kinematics::JOINT_COUNT;
use crate::service::ServiceError;
use crate::service::ingest::Chunk;
use crate::service::models::Change;
use crate::service::progress::MetricsCache;
use crate::service::test_support::{fresh_store, new_clinic, new_patient, spec_185};
use crate::store::sqlite::SqliteStore;
use crate::store::{AppendOutcome, ClosedSessionKey, Created, NewChunk};

/// Closes that lose their race against a chunk: each close first has the next of these chunks
/// appended (as if another stream stored it while the metrics were computed).
#[derive(Default)]
pub(crate) struct Racer {
    chunks: Mutex<Vec<NewChunk>>,
}

/// The SQLite store, with chunks that land just before a close (see [`Racer`]).
pub(crate) struct RacingStore {
    pub inner: Arc<SqliteStore>,
    pub racer: Racer,
}

#[async_trait]
impl SessionRepository for RacingStore {
    async fn start_session(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewSession,
        request_id: Option<RequestId>,
    ) -> Result<Created<SessionRecord>, StoreError> {
        self.inner.start_session(caller, patient, new, request_id).await
    }
    async fn get_session(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        id: SessionId,
    ) -> Result<SessionRecord, StoreError> {
        self.inner.get_session(clinic, patient, id).await
    }
    async fn list_sessions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        before: Option<SessionCursor>,
        limit: u32,
    ) -> Result<Vec<SessionRecord>, StoreError> {
        self.inner.list_sessions(clinic, patient, filter, before, limit).await
    }
    async fn closed_sessions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        limit: u32,
    ) -> Result<Vec<SessionRecord>, StoreError> {
        self.inner.closed_sessions(clinic, patient, filter, limit).await
    }
    async fn closed_session_keys(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        limit: u32,
    ) -> Result<Vec<ClosedSessionKey>, StoreError> {
        self.inner.closed_session_keys(clinic, patient, filter, limit).await
    }
    async fn append_chunks(
        &self,
        caller: &Caller,
        patient: PatientId,
        session: SessionId,
        chunks: Vec<NewChunk>,
    ) -> Result<AppendOutcome, StoreError> {
        self.inner.append_chunks(caller, patient, session, chunks).await
    }
    async fn get_chunk(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        session: SessionId,
        seq: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        self.inner.get_chunk(clinic, patient, session, seq).await
    }
    async fn read_chunks(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        session: SessionId,
        from_seq: u64,
        limit: u32,
    ) -> Result<Vec<(u64, Vec<u8>)>, StoreError> {
        self.inner.read_chunks(clinic, patient, session, from_seq, limit).await
    }
    async fn close_session(
        &self,
        caller: &Caller,
        patient: PatientId,
        session: SessionId,
        expected_next_seq: u64,
        metrics: &SessionMetrics,
    ) -> Result<SessionRecord, StoreError> {
        let racing = self.racer.chunks.lock().expect("racer lock").pop();
        if let Some(chunk) = racing {
            self.inner.append_chunk(caller, patient, session, chunk).await?;
        }
        self.inner
            .close_session(caller, patient, session, expected_next_seq, metrics)
            .await
    }
    async fn delete_session(&self, caller: &Caller, patient: PatientId, session: SessionId) -> Result<(), StoreError> {
        self.inner.delete_session(caller, patient, session).await
    }
}

pub(crate) struct Fixture {
    _dir: tempfile::TempDir,
    pub store: Arc<SqliteStore>,
    pub racing: Arc<RacingStore>,
    pub sessions: Arc<dyn SessionRepository>,
    pub models: ModelService,
    pub cache: MetricsCache,
    pub caller: Caller,
    /// A caller of another clinic.
    pub stranger: Caller,
    /// Right-handed, the left hand affected; a model of each hand.
    pub patient: PatientId,
}

impl Fixture {
    pub fn service(&self) -> SessionService<'_> {
        SessionService {
            sessions: &self.sessions,
            models: &self.models,
            metrics: MetricsReader {
                patients: self.store.as_ref(),
                sessions: self.sessions.as_ref(),
                cache: &self.cache,
                max_sessions: 1000,
            },
            max_samples_per_chunk: 1000,
        }
    }

    /// A JOINT_ANGLES session of `side` (CIRCULAR, exercise "fist").
    pub async fn start(&self, side: Side, request_id: Option<RequestId>) -> SessionRecord {
        self.service()
            .start(&self.caller, self.start_request(side, request_id))
            .await
            .expect("session started")
    }

    pub fn start_request(&self, side: Side, request_id: Option<RequestId>) -> StartSession {
        StartSession {
            patient: self.patient,
            model: ModelRef::Latest {
                patient: self.patient,
                side,
            },
            side: Some(side),
            modality: Modality::Circular,
            exercise: "fist".to_owned(),
            layout: SampleLayout {
                kind: SampleKind::JointAngles,
                fingertips: Vec::new(),
                sensors: Vec::new(),
            },
            start_time: 1_772_442_000_000_000,
            request_id,
        }
    }

    /// The session's name.
    pub fn name(&self, r: &SessionRecord) -> SessionName {
        SessionName {
            patient: r.patient_id,
            session: r.id,
        }
    }

    /// The chunk as the store takes it, converted by the session's model.
    pub async fn new_chunk(&self, r: &SessionRecord, c: &Chunk) -> NewChunk {
        let loaded = self
            .models
            .load(
                self.caller.clinic,
                ModelVersionName {
                    patient: r.patient_id,
                    version: r.model_version,
                },
            )
            .await
            .expect("model");
        let mut converter = SampleConverter::new(&loaded.model, r.modality, &r.layout).expect("converter");
        let data = converter
            .convert(&loaded.model, c.t_s.clone(), c.values.clone())
            .expect("converts");
        NewChunk {
            seq: c.seq,
            sample_count: data.len() as u32,
            first_t_s: c.t_s[0],
            last_t_s: c.t_s[c.t_s.len() - 1],
            data: chunk::encode(&data),
        }
    }
}

/// A service over a fresh SQLite store: one clinic with a patient (right hand dominant, left
/// affected) with a model of each hand, and a second clinic.
pub(crate) async fn fixture() -> Fixture {
    let (dir, store) = fresh_store().await;
    let caller = new_clinic(&store, "North").await;
    let stranger = new_clinic(&store, "South").await;
    let patient = new_patient(&store, &caller, Some(Side::Right), Some(AffectedHands::Left)).await;
    let models = ModelService::new(store.clone(), 16);
    for side in [Side::Right, Side::Left] {
        models
            .create(&caller, patient, spec_185(side), Change::default(), None)
            .await
            .expect("model");
    }
    let racing = Arc::new(RacingStore {
        inner: store.clone(),
        racer: Racer::default(),
    });
    Fixture {
        _dir: dir,
        store,
        sessions: racing.clone(),
        racing,
        models,
        cache: MetricsCache::default(),
        caller,
        stranger,
        patient,
    }
}

/// `n` samples at 100 Hz from `t0` s: every joint flexing through `amplitude` rad and back.
pub(crate) fn chunk_at(seq: u64, t0: f64, n: usize, amplitude: f64) -> Chunk {
    let t_s: Vec<f64> = (0..n).map(|i| t0 + i as f64 * 0.01).collect();
    let values = t_s
        .iter()
        .flat_map(|t| {
            let a = amplitude * (0.5 - 0.5 * (std::f64::consts::TAU * t / 2.0).cos());
            std::iter::repeat_n(a, JOINT_COUNT)
        })
        .collect();
    Chunk { seq, t_s, values }
}

/// Records `chunks` chunks of 100 samples (1 s each) into a session.
pub(crate) async fn record(f: &Fixture, r: &SessionRecord, chunks: u64, amplitude: f64) {
    let mut ingest = f.service().ingest(f.caller, f.name(r)).await.expect("opens");
    let batch: Vec<Result<Chunk, ServiceError>> = (0..chunks)
        .map(|seq| Ok(chunk_at(seq, seq as f64, 100, amplitude)))
        .collect();
    for ack in ingest.append(batch).await {
        ack.expect("acknowledged");
    }
}

fn store_error(e: ServiceError) -> StoreError {
    let ServiceError::Store(s) = e else {
        panic!("not a store error: {e:?}");
    };
    s
}

#[tokio::test]
async fn a_start_replayed_with_its_request_id_answers_the_first_session() {
    let f = fixture().await;
    let request_id = Some(RequestId::from_uuid(uuid::Uuid::from_u128(42)));
    let first = f.start(Side::Right, request_id).await;
    assert!(!first.closed);
    assert_eq!(
        (first.next_seq, first.sample_count, first.sample_width),
        (0, 0, JOINT_COUNT as u32)
    );
    let again = f.start(Side::Right, request_id).await;
    assert_eq!(again.id, first.id);
    let other = f.start(Side::Right, None).await;
    assert_ne!(other.id, first.id);
    // Replayed after the close: the session as it is now.
    record(&f, &first, 2, 0.5).await;
    f.service().close(&f.caller, f.name(&first)).await.expect("closed");
    let replayed = f.start(Side::Right, request_id).await;
    assert_eq!(replayed.id, first.id);
    assert!(replayed.closed);
    assert!(replayed.metrics.is_some());
}

#[tokio::test]
async fn a_start_with_a_model_of_the_other_side_is_refused() {
    let f = fixture().await;
    let mut s = f.start_request(Side::Right, None);
    s.model = ModelRef::Version(ModelVersionName {
        patient: f.patient,
        version: 2, // the left hand's
    });
    match f.service().start(&f.caller, s).await {
        Err(ServiceError::Precondition { field, code, .. }) => {
            assert_eq!((field.as_str(), code), ("side", "SIDE_MISMATCH"))
        }
        other => panic!("not refused: {other:?}"),
    }
}

#[tokio::test]
async fn close_computes_the_metrics_of_every_stored_sample() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    record(&f, &r, 3, 0.8).await;
    let closed = f.service().close(&f.caller, f.name(&r)).await.expect("closed");
    assert!(closed.closed && closed.closed_at.is_some());
    assert_eq!((closed.next_seq, closed.sample_count), (3, 300));
    let m = closed.metrics.as_ref().expect("metrics");
    assert_eq!(m.sample_count, 300);
    assert!(m.fingers.iter().all(|finger| finger.tam_deg > 0.0), "{:?}", m.fingers);
    // Closing again answers the closed session; reading it too.
    let again = f.service().close(&f.caller, f.name(&r)).await.expect("closed");
    assert_eq!(again.metrics, closed.metrics);
    assert_eq!(
        f.service()
            .get(f.caller.clinic, f.name(&r))
            .await
            .expect("read")
            .metrics,
        closed.metrics
    );
}

#[tokio::test]
async fn a_close_that_loses_its_race_starts_over_with_the_new_chunk() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    record(&f, &r, 2, 0.8).await;
    let late = f.new_chunk(&r, &chunk_at(2, 2.0, 100, 0.8)).await;
    f.racing.racer.chunks.lock().expect("racer lock").push(late);
    let closed = f.service().close(&f.caller, f.name(&r)).await.expect("closed");
    assert_eq!((closed.next_seq, closed.sample_count), (3, 300));
    assert_eq!(closed.metrics.as_ref().map(|m| m.sample_count), Some(300));
}

#[tokio::test]
async fn a_close_that_loses_every_race_is_session_changed() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    record(&f, &r, 1, 0.8).await;
    let mut late = Vec::new();
    for seq in 1..=3 {
        late.push(f.new_chunk(&r, &chunk_at(seq, seq as f64, 100, 0.8)).await);
    }
    late.reverse(); // popped from the end: seq 1 first
    *f.racing.racer.chunks.lock().expect("racer lock") = late;
    let e = f
        .service()
        .close(&f.caller, f.name(&r))
        .await
        .expect_err("lost every race");
    assert!(
        matches!(store_error(e), StoreError::SessionChanged { session } if session == r.id),
        "SessionChanged"
    );
    let now = f.service().get(f.caller.clinic, f.name(&r)).await.expect("read");
    assert!(!now.closed);
    assert_eq!(now.next_seq, 4);
}

#[tokio::test]
async fn list_grades_the_affected_hand_against_the_other_hands_tam() {
    let f = fixture().await;
    let right = f.start(Side::Right, None).await;
    record(&f, &right, 2, 1.0).await;
    f.service().close(&f.caller, f.name(&right)).await.expect("closed");
    let left = f.start(Side::Left, None).await;
    record(&f, &left, 2, 0.5).await;
    let stored_left = f.service().close(&f.caller, f.name(&left)).await.expect("closed");
    let open = f.start(Side::Left, None).await;

    let page = f
        .service()
        .list(f.caller.clinic, f.patient, &SessionFilter::default(), None, 10)
        .await
        .expect("listed");
    assert!(page.next.is_none());
    let ids: Vec<SessionId> = page.sessions.iter().map(|s| s.id).collect();
    assert_eq!(ids.len(), 3);
    for id in [right.id, left.id, open.id] {
        assert!(ids.contains(&id));
    }
    let by_id = |id| page.sessions.iter().find(|s| s.id == id).expect("listed");
    let left_fingers = &by_id(left.id).metrics.as_ref().expect("metrics").fingers;
    let right_fingers = &by_id(right.id).metrics.as_ref().expect("metrics").fingers;
    assert!(
        left_fingers.iter().all(|x| x.normal_from_other_hand),
        "{left_fingers:?}"
    );
    assert!(
        right_fingers.iter().all(|x| !x.normal_from_other_hand),
        "{right_fingers:?}"
    );
    for (l, r) in left_fingers.iter().zip(right_fingers) {
        assert_eq!(l.tam_normal_deg, r.tam_deg);
    }
    assert!(by_id(open.id).metrics.is_none());
    // GetSession grades the same way; what close answered is graded as well.
    let read = f.service().get(f.caller.clinic, f.name(&left)).await.expect("read");
    assert_eq!(read.metrics, by_id(left.id).metrics);
    assert_eq!(stored_left.metrics, read.metrics);

    // Pages of one: the cursor of the last row carries on.
    let first = f
        .service()
        .list(f.caller.clinic, f.patient, &SessionFilter::default(), None, 1)
        .await
        .expect("listed");
    let next = first.next.expect("more follow");
    assert_eq!(next.id, first.sessions[0].id);
    let second = f
        .service()
        .list(f.caller.clinic, f.patient, &SessionFilter::default(), Some(next), 1)
        .await
        .expect("listed");
    assert_eq!(second.sessions.len(), 1);
    assert_ne!(second.sessions[0].id, first.sessions[0].id);
}

#[tokio::test]
async fn another_clinic_never_sees_the_session() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    record(&f, &r, 1, 0.5).await;
    let name = f.name(&r);
    let s = f.service();
    let clinic = f.stranger.clinic;
    // NOT_FOUND, as if the session did not exist (the patient is not the clinic's either).
    let not_found = |e: ServiceError| {
        matches!(
            store_error(e),
            StoreError::SessionNotFound { .. } | StoreError::PatientNotFound(_)
        )
    };
    assert!(not_found(s.get(clinic, name).await.expect_err("hidden")));
    assert!(not_found(s.exists(clinic, name).await.expect_err("hidden")));
    assert!(not_found(s.close(&f.stranger, name).await.expect_err("hidden")));
    assert!(not_found(s.ingest(f.stranger, name).await.err().expect("hidden")));
    assert!(not_found(s.delete(&f.stranger, name).await.expect_err("hidden")));
    let listed = s
        .list(clinic, f.patient, &SessionFilter::default(), None, 10)
        .await
        .map(|p| p.sessions.len());
    assert!(!matches!(listed, Ok(n) if n > 0), "{listed:?}");
    // Still there, open, for its own clinic.
    let own = s.get(f.caller.clinic, name).await.expect("read");
    assert!(!own.closed);
    assert_eq!(own.sample_count, 100);
}

#[tokio::test]
async fn samples_read_back_what_was_recorded_and_delete_removes_it() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    record(&f, &r, 2, 0.5).await;
    let page = f.service().samples(f.caller.clinic, f.name(&r), 1).await.expect("read");
    assert!(page.done);
    let chunks: Vec<(u64, ChunkData)> = page.into_iter().collect::<ServiceResult<_>>().expect("decoded");
    assert_eq!(chunks.len(), 1);
    let expected = chunk_at(1, 1.0, 100, 0.5);
    assert_eq!(
        (chunks[0].0, &chunks[0].1.t, &chunks[0].1.values),
        (1, &expected.t_s, &expected.values)
    );
    f.service().delete(&f.caller, f.name(&r)).await.expect("deleted");
    let e = f.service().get(f.caller.clinic, f.name(&r)).await.expect_err("gone");
    assert!(matches!(store_error(e), StoreError::SessionNotFound { .. }));
}

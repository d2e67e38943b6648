//! The store contract: one suite of tests, run against both backends from the same code
//! (`sqlite::*` and `postgres::*` at the end instantiate each test for each). It covers every
//! repository method, its errors, idempotent replays, etags, and the tenancy filters.
//!
//! PostgreSQL: `HANDMODEL_TEST_POSTGRES_URL` names a role that may create databases (each test
//! gets a fresh one) and owns what it creates; `HANDMODEL_TEST_POSTGRES_APP_URL`, when set, the
//! service role (neither superuser nor BYPASSRLS) that the store's tenant queries then use.
//! Without the first, the PostgreSQL tests print a line and pass, except under `CI=true`, where
//! a missing server fails them (`scripts/ci/postgres.sh` provides one).

use std::collections::BTreeSet;
use std::str::FromStr;
use std::sync::Arc;

use sqlx::postgres::PgConnectOptions;
use tempfile::TempDir;
use uuid::Uuid;

use super::postgres::{PgStore, PgStoreOptions};
use super::sqlite::{SqliteStore, uuid_text};
use super::*;
use crate::domain::{
    AffectedHands, ApiKeyId, ApiKeyToken, Caller, ClinicId, PatientId, RecordingId, RequestId, Role, SessionId,
};
use crate::kinematics::{JointId, Modality, Side};
use crate::store::codec;

/// The clinic (and key) the tests act as; `fresh` creates it.
const CLINIC: Uuid = Uuid::from_u128(0x0c11_41c0_0000_4000_8000_0000_0000_0001);

fn new_request() -> RequestId {
    RequestId::from_uuid(Uuid::new_v4())
}

fn me() -> Caller {
    Caller {
        clinic: ClinicId::from_uuid(CLINIC),
        key: ApiKeyId::from_uuid(Uuid::from_u128(7)),
        role: Role::ReadWrite,
        method: "Test",
    }
}

/// Which store a test runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Backend {
    Sqlite,
    Postgres,
}

/// The URLs of the PostgreSQL tests: (owner, service role); `None` when there is no server to
/// test against (outside CI only).
pub(crate) fn postgres_test_urls() -> Option<(String, Option<String>)> {
    let owner = std::env::var("HANDMODEL_TEST_POSTGRES_URL")
        .ok()
        .filter(|u| !u.is_empty());
    let Some(owner) = owner else {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI=true but HANDMODEL_TEST_POSTGRES_URL is not set: the PostgreSQL tests must run in CI \
             (scripts/ci/postgres.sh starts a server)"
        );
        println!("skipped: HANDMODEL_TEST_POSTGRES_URL is not set (the PostgreSQL store tests need a server)");
        return None;
    };
    let app = std::env::var("HANDMODEL_TEST_POSTGRES_APP_URL")
        .ok()
        .filter(|u| !u.is_empty());
    Some((owner, app))
}

/// A fresh, empty PostgreSQL database of the test server: the owner's and the service role's
/// connection options on it (`None`: no server, see [`postgres_test_urls`]).
pub(crate) async fn fresh_postgres_database() -> Option<(PgConnectOptions, Option<PgConnectOptions>)> {
    let (owner_url, app_url) = postgres_test_urls()?;
    let owner = PgConnectOptions::from_str(&owner_url).expect("HANDMODEL_TEST_POSTGRES_URL parses");
    let name = format!("hm_test_{}", Uuid::new_v4().simple());
    let admin = sqlx::PgPool::connect_with(owner.clone())
        .await
        .expect("test server reachable");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&admin)
        .await
        .expect("CREATE DATABASE");
    admin.close().await;
    let app = app_url.map(|u| {
        PgConnectOptions::from_str(&u)
            .expect("HANDMODEL_TEST_POSTGRES_APP_URL parses")
            .database(&name)
    });
    Some((owner.database(&name), app))
}

/// A store under test and a direct line to its tables (as the owner, past row-level security).
pub(crate) struct Fixture {
    pub store: Arc<dyn Repositories>,
    raw: Raw,
    _dir: Option<TempDir>,
}

enum Raw {
    Sqlite(SqliteStore),
    Postgres(PgStore),
}

impl Backend {
    /// A fresh store with the test clinic; `None` when the backend is not available here.
    pub(crate) async fn fresh(self) -> Option<Fixture> {
        let f = self.empty().await?;
        f.execute(
            "INSERT INTO clinics (id, name, created_at) VALUES (?, 'test', 0)",
            &[&uuid_text(CLINIC)],
        )
        .await;
        Some(f)
    }

    /// A fresh store without any clinic.
    pub(crate) async fn empty(self) -> Option<Fixture> {
        match self {
            Backend::Sqlite => {
                let dir = TempDir::new().expect("temp dir");
                let store = SqliteStore::open(&dir.path().join("store.db"))
                    .await
                    .expect("open store");
                Some(Fixture {
                    store: Arc::new(store.clone()),
                    raw: Raw::Sqlite(store),
                    _dir: Some(dir),
                })
            }
            Backend::Postgres => {
                let (owner, app) = fresh_postgres_database().await?;
                let (app, owner) = match app {
                    Some(app) => (app, Some(owner)),
                    None => (owner, None),
                };
                let store = PgStore::connect_with(app, owner, PgStoreOptions::default())
                    .await
                    .expect("connect store");
                Some(Fixture {
                    store: Arc::new(store.clone()),
                    raw: Raw::Postgres(store),
                    _dir: None,
                })
            }
        }
    }
}

/// `?` placeholders numbered `$1, $2, ...` (the test queries hold no other `?`).
fn numbered(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len() + 8);
    let mut n = 0;
    for c in sql.chars() {
        if c == '?' {
            n += 1;
            out.push_str(&format!("${n}"));
        } else {
            out.push(c);
        }
    }
    out
}

impl Fixture {
    /// Runs a statement on the tables directly (`?` placeholders, text values).
    pub(crate) async fn execute(&self, sql: &str, binds: &[&str]) {
        match &self.raw {
            Raw::Sqlite(store) => {
                let mut q = sqlx::query(sqlx::AssertSqlSafe(sql.to_owned()));
                for b in binds {
                    q = q.bind(b.to_string());
                }
                q.execute(store.pool()).await.expect("statement");
            }
            Raw::Postgres(store) => {
                let mut q = sqlx::query(sqlx::AssertSqlSafe(numbered(sql)));
                for b in binds {
                    q = q.bind(b.to_string());
                }
                q.execute(store.owner_pool()).await.expect("statement");
            }
        }
    }

    /// A `SELECT COUNT(*) ...` on the tables directly.
    pub(crate) async fn count(&self, sql: &str, binds: &[&str]) -> i64 {
        match &self.raw {
            Raw::Sqlite(store) => {
                let mut q = sqlx::query_scalar(sqlx::AssertSqlSafe(sql.to_owned()));
                for b in binds {
                    q = q.bind(b.to_string());
                }
                q.fetch_one(store.pool()).await.expect("count")
            }
            Raw::Postgres(store) => {
                let mut q = sqlx::query_scalar(sqlx::AssertSqlSafe(numbered(sql)));
                for b in binds {
                    q = q.bind(b.to_string());
                }
                q.fetch_one(store.owner_pool()).await.expect("count")
            }
        }
    }

    /// Rows of the patient in patients, model_versions and idempotency_keys.
    async fn counts(&self, patient: PatientId) -> [i64; 3] {
        let p = uuid_text(patient);
        [
            self.count("SELECT COUNT(*) FROM patients WHERE id = ?", &[&p]).await,
            self.count("SELECT COUNT(*) FROM model_versions WHERE patient_id = ?", &[&p])
                .await,
            self.count("SELECT COUNT(*) FROM idempotency_keys WHERE patient_id = ?", &[&p])
                .await,
        ]
    }
}

/// A new patient of the test clinic.
async fn add_patient(store: &dyn Repositories, reference: &str) -> PatientId {
    store
        .create_patient(&me(), new_patient(reference), None)
        .await
        .expect("patient")
        .record
        .id
}

/// A new patient with one right-hand model version (`label` tells versions apart).
async fn add_patient_with_right_model(store: &dyn Repositories, reference: &str, label: &str) -> PatientId {
    let patient = add_patient(store, reference).await;
    store
        .create_model_version(&me(), patient, new_model(Side::Right, label), None)
        .await
        .expect("model version");
    patient
}

fn new_patient(reference: &str) -> NewPatient {
    NewPatient {
        clinic_reference: reference.to_owned(),
        dominant_side: Some(Side::Right),
        affected_hands: Some(AffectedHands::Left),
    }
}

/// A model version of `side` (`tag` is its provenance's reason).
fn new_model(side: Side, tag: &str) -> NewModelVersion {
    NewModelVersion {
        spec: crate::domain::ModelSpec::from_hand_length(
            side,
            crate::domain::HandLength::parse("hand_length_m", 0.18).unwrap(),
        ),
        provenance: provenance(tag),
    }
}

fn provenance(reason: &str) -> crate::domain::Provenance {
    crate::domain::Provenance {
        scaling_method: crate::domain::ScalingMethod::Buchholz1992,
        coefficients: "test".to_owned(),
        segments: Vec::new(),
        changed_by: "test".to_owned(),
        reason: reason.to_owned(),
        created_at: 0,
        hand_length_definition: crate::domain::HAND_LENGTH_DEFINITION.to_owned(),
        calibration: None,
        geometry_rules: crate::kinematics::GeometryRules::CURRENT.number(),
    }
}

fn new_session(start_time: Micros) -> NewSession {
    NewSession {
        model_version: 1,
        side: Side::Right,
        modality: Modality::Circular,
        exercise: "fist".to_owned(),
        layout: crate::sessions::samples::SampleLayout {
            kind: crate::sessions::samples::SampleKind::JointAngles,
            fingertips: Vec::new(),
            sensors: Vec::new(),
        },
        sample_width: 24,
        start_time,
    }
}

fn chunk_at(seq: u64, first_t_s: f64) -> crate::store::NewChunk {
    crate::store::NewChunk {
        seq,
        sample_count: 10,
        first_t_s,
        last_t_s: first_t_s + 0.09,
        data: vec![u8::try_from(seq).unwrap_or(0); 16],
    }
}

pub(crate) async fn create_get_and_list_in_pages(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let created = store.create_patient(&me(), new_patient("P-1"), None).await.unwrap();
    assert!(!created.replayed);
    assert_eq!(created.record.revision, 0);
    assert_eq!(created.record.created_at, created.record.updated_at);
    assert_eq!(
        store.get_patient(me().clinic, created.record.id).await.unwrap(),
        created.record
    );
    let missing = PatientId::new_random();
    assert!(
        matches!(store.get_patient(me().clinic, missing).await, Err(StoreError::PatientNotFound(id)) if id == missing)
    );

    for i in 2..=7 {
        let side = if i % 2 == 0 { None } else { Some(Side::Left) };
        store
            .create_patient(
                &me(),
                NewPatient {
                    clinic_reference: format!("P-{i}"),
                    dominant_side: side,
                    affected_hands: [None, Some(AffectedHands::Right), Some(AffectedHands::Both)][i % 3],
                },
                None,
            )
            .await
            .unwrap();
    }
    // Two patients with the same created_at: ordered by id.
    for id in [
        "ffffffff-0000-4000-8000-000000000000",
        "00000000-0000-4000-8000-000000000000",
    ] {
        f.execute(
            "INSERT INTO patients (id, clinic_id, clinic_reference, dominant_side, created_at, updated_at, revision) \
             VALUES (?, ?, 'tie', NULL, 1, 1, 0)",
            &[id, &uuid_text(CLINIC)],
        )
        .await;
    }

    let all = store.list_patients(me().clinic, None, 100).await.unwrap();
    assert_eq!(all.len(), 9);
    let mut expected = all.clone();
    expected.sort_by_key(|p| (p.created_at, uuid_text(p.id)));
    assert_eq!(all, expected);
    assert_eq!(all[0].id.to_string(), "00000000-0000-4000-8000-000000000000");
    assert_eq!(all[1].id.to_string(), "ffffffff-0000-4000-8000-000000000000");

    let mut paged = Vec::new();
    let mut cursor = None;
    loop {
        let page = store.list_patients(me().clinic, cursor, 2).await.unwrap();
        assert!(page.len() <= 2);
        let Some(last) = page.last() else { break };
        cursor = Some(PatientCursor {
            created_at: last.created_at,
            id: last.id,
        });
        paged.extend(page);
    }
    assert_eq!(paged, all);
    assert!(store.list_patients(me().clinic, None, 0).await.unwrap().is_empty());
}

pub(crate) async fn idempotent_create_patient(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let request = new_request();
    let first = store
        .create_patient(&me(), new_patient("P-1"), Some(request))
        .await
        .unwrap();
    assert!(!first.replayed);
    // A retry, even with another payload, returns the first patient.
    let retry = store
        .create_patient(&me(), new_patient("P-other"), Some(request))
        .await
        .unwrap();
    assert!(retry.replayed);
    assert_eq!(retry.record, first.record);
    let rows: i64 = f.count("SELECT COUNT(*) FROM patients", &[]).await;
    assert_eq!(rows, 1);
    // Another request id creates another patient.
    let other = store
        .create_patient(&me(), new_patient("P-1"), Some(new_request()))
        .await
        .unwrap();
    assert_ne!(other.record.id, first.record.id);
}

pub(crate) async fn idempotent_create_model_version_and_reused_request_ids(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let patient_request = new_request();
    let patient = store
        .create_patient(&me(), new_patient("P-1"), Some(patient_request))
        .await
        .unwrap()
        .record
        .id;
    let other = add_patient(&*store, "P-2").await;

    let model_request = new_request();
    let first = store
        .create_model_version(&me(), patient, new_model(Side::Right, "a"), Some(model_request))
        .await
        .unwrap();
    assert!(!first.replayed);
    assert_eq!(first.record.version, 1);
    let retry = store
        .create_model_version(&me(), patient, new_model(Side::Left, "b"), Some(model_request))
        .await
        .unwrap();
    assert!(retry.replayed);
    assert_eq!(retry.record, first.record);
    assert_eq!(f.counts(patient).await, [1, 1, 2]);

    // A create_patient request id used for a model version, and vice versa.
    let reused = store
        .create_model_version(&me(), patient, new_model(Side::Right, "c"), Some(patient_request))
        .await;
    assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == patient_request.as_uuid()));
    let reused = store
        .create_patient(&me(), new_patient("P-3"), Some(model_request))
        .await;
    assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == model_request.as_uuid()));
    // A model version request id of another patient.
    let reused = store
        .create_model_version(&me(), other, new_model(Side::Right, "d"), Some(model_request))
        .await;
    assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == model_request.as_uuid()));

    // Nothing was written by the refused requests.
    assert_eq!(f.counts(patient).await, [1, 1, 2]);
    assert_eq!(f.counts(other).await, [1, 0, 0]);
    let patients: i64 = f.count("SELECT COUNT(*) FROM patients", &[]).await;
    assert_eq!(patients, 2);
}

pub(crate) async fn update_with_right_and_stale_revision(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let created = store
        .create_patient(&me(), new_patient("P-1"), None)
        .await
        .unwrap()
        .record;

    let patch = PatientPatch {
        clinic_reference: Some("P-1b".to_owned()),
        dominant_side: None,
        affected_hands: None,
    };
    let updated = store.update_patient(&me(), created.id, 0, patch).await.unwrap();
    assert_eq!(updated.revision, 1);
    assert_eq!(updated.clinic_reference, "P-1b");
    assert_eq!(updated.dominant_side, Some(Side::Right));
    assert_eq!(updated.affected_hands, Some(AffectedHands::Left));
    assert_eq!(updated.created_at, created.created_at);
    assert!(updated.updated_at >= created.updated_at);
    assert_eq!(store.get_patient(me().clinic, created.id).await.unwrap(), updated);

    let clear = PatientPatch {
        clinic_reference: None,
        dominant_side: Some(None),
        affected_hands: Some(Some(AffectedHands::Both)),
    };
    let stale = store.update_patient(&me(), created.id, 0, clear.clone()).await;
    assert!(
        matches!(stale, Err(StoreError::EtagMismatch { ref current }) if current == "1"),
        "{stale:?}"
    );
    assert_eq!(store.get_patient(me().clinic, created.id).await.unwrap(), updated);

    let cleared = store.update_patient(&me(), created.id, 1, clear).await.unwrap();
    assert_eq!(cleared.revision, 2);
    assert_eq!(cleared.dominant_side, None);
    assert_eq!(cleared.affected_hands, Some(AffectedHands::Both));
    assert_eq!(cleared.clinic_reference, "P-1b");
    assert_eq!(store.get_patient(me().clinic, created.id).await.unwrap(), cleared);
    let unrecorded = PatientPatch {
        affected_hands: Some(None),
        ..PatientPatch::default()
    };
    let unrecorded = store.update_patient(&me(), created.id, 2, unrecorded).await.unwrap();
    assert_eq!((unrecorded.affected_hands, unrecorded.revision), (None, 3));

    let missing = PatientId::new_random();
    let result = store.update_patient(&me(), missing, 0, PatientPatch::default()).await;
    assert!(matches!(result, Err(StoreError::PatientNotFound(id)) if id == missing));
    // A revision beyond i64 cannot match; it is a mismatch, not an error of another kind.
    let result = store
        .update_patient(&me(), created.id, u64::MAX, PatientPatch::default())
        .await;
    assert!(matches!(result, Err(StoreError::EtagMismatch { ref current }) if current == "3"));
}

pub(crate) async fn delete_cascades_and_leaves_others_alone(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let doomed = store
        .create_patient(&me(), new_patient("P-1"), Some(new_request()))
        .await
        .unwrap()
        .record
        .id;
    let kept = store
        .create_patient(&me(), new_patient("P-2"), Some(new_request()))
        .await
        .unwrap()
        .record
        .id;
    for (patient, side) in [(doomed, Side::Right), (doomed, Side::Left), (kept, Side::Left)] {
        store
            .create_model_version(&me(), patient, new_model(side, "x"), Some(new_request()))
            .await
            .unwrap();
        store
            .create_model_version(&me(), patient, new_model(side, "y"), None)
            .await
            .unwrap();
    }
    assert_eq!(f.counts(doomed).await, [1, 4, 3]);
    assert_eq!(f.counts(kept).await, [1, 2, 2]);

    let stale = store.delete_patient(&me(), doomed, Some(7)).await;
    assert!(matches!(stale, Err(StoreError::EtagMismatch { ref current }) if current == "0"));
    assert_eq!(f.counts(doomed).await, [1, 4, 3]);

    store.delete_patient(&me(), doomed, Some(0)).await.unwrap();
    assert_eq!(f.counts(doomed).await, [0, 0, 0]);
    assert_eq!(f.counts(kept).await, [1, 2, 2]);
    assert!(matches!(
        store.get_patient(me().clinic, doomed).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store.delete_patient(&me(), doomed, None).await,
        Err(StoreError::PatientNotFound(_))
    ));

    // Without an expected revision.
    store.delete_patient(&me(), kept, None).await.unwrap();
    assert_eq!(f.counts(kept).await, [0, 0, 0]);
}

pub(crate) async fn versions_count_across_sides_and_latest_is_per_side(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let patient = add_patient(&*store, "P-1").await;
    let v1 = store
        .create_model_version(&me(), patient, new_model(Side::Right, "r1"), None)
        .await
        .unwrap()
        .record;
    let v2 = store
        .create_model_version(&me(), patient, new_model(Side::Left, "l1"), None)
        .await
        .unwrap()
        .record;
    let v3 = store
        .create_model_version(&me(), patient, new_model(Side::Right, "r2"), None)
        .await
        .unwrap()
        .record;
    assert_eq!([v1.version, v2.version, v3.version], [1, 2, 3]);
    assert_eq!(v2.side, Side::Left);

    assert_eq!(
        store
            .latest_model_version(me().clinic, patient, Side::Right)
            .await
            .unwrap(),
        v3
    );
    assert_eq!(
        store
            .latest_model_version(me().clinic, patient, Side::Left)
            .await
            .unwrap(),
        v2
    );
    assert_eq!(store.get_model_version(me().clinic, patient, 1).await.unwrap(), v1);
    let missing = store.get_model_version(me().clinic, patient, 4).await;
    assert!(matches!(
        missing,
        Err(StoreError::ModelVersionNotFound { version: 4, .. })
    ));

    let all = store
        .list_model_versions(me().clinic, patient, None, None, 10)
        .await
        .unwrap();
    assert_eq!(all, vec![v3.clone(), v2.clone(), v1.clone()]);
    let right = store
        .list_model_versions(me().clinic, patient, Some(Side::Right), None, 10)
        .await
        .unwrap();
    assert_eq!(right, vec![v3.clone(), v1.clone()]);
    let page = store
        .list_model_versions(me().clinic, patient, None, Some(3), 1)
        .await
        .unwrap();
    assert_eq!(page, vec![v2.clone()]);
    let page = store
        .list_model_versions(me().clinic, patient, Some(Side::Right), Some(3), 10)
        .await
        .unwrap();
    assert_eq!(page, vec![v1.clone()]);
    assert!(
        store
            .list_model_versions(me().clinic, patient, None, Some(1), 10)
            .await
            .unwrap()
            .is_empty()
    );
    assert!(
        store
            .list_model_versions(me().clinic, patient, Some(Side::Left), Some(2), 10)
            .await
            .unwrap()
            .is_empty()
    );
}

pub(crate) async fn no_model_for_side_versus_patient_not_found(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let patient = add_patient_with_right_model(&*store, "P-1", "r1").await;
    let left = store.latest_model_version(me().clinic, patient, Side::Left).await;
    assert!(
        matches!(left, Err(StoreError::NoModelForSide { patient: p, side: Side::Left }) if p == patient),
        "{left:?}"
    );

    let ghost = PatientId::new_random();
    assert!(
        matches!(store.latest_model_version(me().clinic, ghost, Side::Left).await, Err(StoreError::PatientNotFound(id)) if id == ghost)
    );
    assert!(matches!(
        store.get_model_version(me().clinic, ghost, 1).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store.list_model_versions(me().clinic, ghost, None, None, 10).await,
        Err(StoreError::PatientNotFound(_))
    ));
    let create = store
        .create_model_version(&me(), ghost, new_model(Side::Right, "x"), Some(new_request()))
        .await;
    assert!(matches!(create, Err(StoreError::PatientNotFound(id)) if id == ghost));
    let keys: i64 = f.count("SELECT COUNT(*) FROM idempotency_keys", &[]).await;
    assert_eq!(keys, 0);
}

pub(crate) async fn concurrent_model_versions_are_consecutive(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let patient = add_patient(&*store, "P-1").await;
    let tasks: Vec<_> = (0..8)
        .map(|i| {
            let store = store.clone();
            tokio::spawn(async move {
                let side = if i % 2 == 0 { Side::Right } else { Side::Left };
                let mut versions = Vec::new();
                for j in 0..5 {
                    let request = (j % 2 == 0).then(new_request);
                    let created = store
                        .create_model_version(&me(), patient, new_model(side, &format!("{i}-{j}")), request)
                        .await
                        .expect("no SQLITE_BUSY under concurrent writers");
                    versions.push(created.record.version);
                }
                versions
            })
        })
        .collect();
    let mut all = BTreeSet::new();
    for task in tasks {
        for version in task.await.unwrap() {
            assert!(all.insert(version), "version {version} handed out twice");
        }
    }
    assert_eq!(all, (1..=40).collect::<BTreeSet<u32>>());
    assert_eq!(f.counts(patient).await, [1, 40, 24]);
}

pub(crate) async fn concurrent_idempotent_creates_make_one_patient(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let request = new_request();
    let tasks: Vec<_> = (0..8)
        .map(|i| {
            let store = store.clone();
            tokio::spawn(async move {
                store
                    .create_patient(&me(), new_patient(&format!("P-{i}")), Some(request))
                    .await
            })
        })
        .collect();
    let mut ids = BTreeSet::new();
    let mut first = 0;
    for task in tasks {
        let created = task.await.unwrap().unwrap();
        ids.insert(created.record.id);
        first += usize::from(!created.replayed);
    }
    assert_eq!(ids.len(), 1);
    assert_eq!(first, 1);
}

pub(crate) async fn append_chunks_commits_a_run_whole_or_not_at_all(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let patient = add_patient_with_right_model(&*store, "P-1", "a").await;
    let new = NewSession {
        model_version: 1,
        side: Side::Right,
        modality: crate::kinematics::Modality::Circular,
        exercise: "fist".to_owned(),
        layout: crate::sessions::samples::SampleLayout {
            kind: crate::sessions::samples::SampleKind::JointAngles,
            fingertips: Vec::new(),
            sensors: Vec::new(),
        },
        sample_width: 24,
        start_time: 0,
    };
    let session = store.start_session(&me(), patient, new, None).await.unwrap().record.id;
    let audit = || async { f.count("SELECT COUNT(*) FROM audit_log", &[]).await };
    let before = audit().await;
    let run = vec![chunk_at(0, 0.0), chunk_at(1, 0.1), chunk_at(2, 0.2)];
    assert_eq!(
        store.append_chunks(&me(), patient, session, run).await.unwrap(),
        AppendOutcome::Stored {
            session_sample_count: 30
        }
    );
    assert_eq!(audit().await, before + 3, "one audit row per chunk");

    // A gap or a time going back inside a run: nothing of it is stored.
    let gap = vec![chunk_at(3, 0.3), chunk_at(5, 0.5)];
    assert!(matches!(
        store.append_chunks(&me(), patient, session, gap).await,
        Err(StoreError::SeqGap { expected: 4, got: 5 })
    ));
    let back = vec![chunk_at(3, 0.3), chunk_at(4, 0.3)];
    assert!(matches!(
        store.append_chunks(&me(), patient, session, back).await,
        Err(StoreError::SampleTimeNotIncreasing { .. })
    ));
    let record = store.get_session(me().clinic, patient, session).await.unwrap();
    assert_eq!(
        (record.next_seq, record.sample_count, record.last_t_s),
        (3, 30, Some(0.2 + 0.09))
    );
    assert_eq!(audit().await, before + 3);

    // A run starting at a stored seq writes nothing and returns that chunk.
    let old = vec![chunk_at(1, 0.1), chunk_at(2, 0.2), chunk_at(3, 0.3)];
    assert_eq!(
        store.append_chunks(&me(), patient, session, old).await.unwrap(),
        AppendOutcome::Exists {
            data: vec![1; 16],
            session_sample_count: 30
        }
    );
    assert_eq!(
        store
            .read_chunks(me().clinic, patient, session, 0, 10)
            .await
            .unwrap()
            .len(),
        3
    );

    // The keys of closed sessions are those closed_sessions lists.
    store
        .close_session(&me(), patient, session, 3, &codec::tests::metrics())
        .await
        .unwrap();
    let filter = SessionFilter::default();
    let keys = store
        .closed_session_keys(me().clinic, patient, &filter, 10)
        .await
        .unwrap();
    let full = store.closed_sessions(me().clinic, patient, &filter, 10).await.unwrap();
    assert_eq!(keys.len(), 1);
    assert_eq!(
        (
            keys[0].id,
            keys[0].start_time,
            keys[0].closed_at,
            &keys[0].modality,
            &keys[0].exercise
        ),
        (
            full[0].id,
            full[0].start_time,
            full[0].closed_at,
            &full[0].modality,
            &full[0].exercise
        )
    );
    assert!(matches!(
        store
            .closed_session_keys(me().clinic, PatientId::new_random(), &filter, 10)
            .await,
        Err(StoreError::PatientNotFound(_))
    ));
}

// current
pub(crate) async fn tenancy_clinics_keys_bootstrap_and_audit(backend: Backend) {
    let Some(f) = backend.empty().await else { return };
    let store = f.store.clone();
    let key = |role: Role| {
        let token = ApiKeyToken::generate();
        (
            token.id,
            NewApiKey {
                id: token.id,
                digest: token.digest(),
                role,
                label: "test".to_owned(),
            },
        )
    };
    // The first bootstrap creates a clinic and its key; the next changes nothing.
    let (first_id, first) = key(Role::ReadWrite);
    let clinic = store.bootstrap("default", first).await.unwrap().expect("bootstrapped");
    assert_eq!(clinic.name, "default");
    assert!(
        store
            .bootstrap("default", key(Role::ReadWrite).1)
            .await
            .unwrap()
            .is_none()
    );
    assert_eq!(store.list_clinics().await.unwrap(), vec![clinic.clone()]);

    let north = store.create_clinic("North").await.unwrap();
    assert_eq!(store.list_clinics().await.unwrap().len(), 2);
    let (ro_id, ro) = key(Role::ReadOnly);
    let created = store.create_api_key(north.id, ro).await.unwrap();
    assert_eq!(store.find_api_key(ro_id).await.unwrap(), Some(created.clone()));
    assert_eq!(store.find_api_key(ApiKeyId::new_random()).await.unwrap(), None);
    assert!(matches!(
        store
            .create_api_key(ClinicId::new_random(), key(Role::ReadWrite).1)
            .await,
        Err(StoreError::ClinicNotFound(_))
    ));
    assert_eq!(store.list_api_keys(Some(north.id)).await.unwrap(), vec![created]);
    let all = store.list_api_keys(None).await.unwrap();
    assert_eq!(
        all.iter().map(|k| k.id).collect::<Vec<_>>(),
        vec![first_id, ro_id],
        "oldest first"
    );
    let revoked = store.revoke_api_key(ro_id).await.unwrap();
    let at = revoked.revoked_at.expect("revoked");
    assert_eq!(store.revoke_api_key(ro_id).await.unwrap().revoked_at, Some(at));
    assert!(matches!(
        store.revoke_api_key(ApiKeyId::new_random()).await,
        Err(StoreError::ApiKeyNotFound(_))
    ));

    // The audit trail: the writes of each clinic, in order, filtered by clinic.
    let caller = |clinic: ClinicId| Caller {
        clinic,
        key: first_id,
        role: Role::ReadWrite,
        method: "Audit",
    };
    let a = store
        .create_patient(&caller(clinic.id), new_patient("A"), Some(new_request()))
        .await
        .unwrap()
        .record;
    store
        .create_patient(&caller(north.id), new_patient("N"), None)
        .await
        .unwrap();
    store
        .update_patient(&caller(clinic.id), a.id, 0, PatientPatch::default())
        .await
        .unwrap();
    let mine = store.list_audit(Some(clinic.id), 0, 100).await.unwrap();
    assert_eq!(mine.len(), 2);
    assert!(mine.iter().all(|r| r.clinic == clinic.id && r.resource == a.id.name()));
    assert!(mine[0].seq < mine[1].seq);
    assert!(mine[0].request_id.is_some() && mine[1].request_id.is_none());
    assert_eq!(
        store.list_audit(Some(clinic.id), mine[0].seq, 100).await.unwrap(),
        vec![mine[1].clone()]
    );
    assert_eq!(store.list_audit(Some(north.id), 0, 100).await.unwrap().len(), 1);
    assert_eq!(store.list_audit(None, 0, 100).await.unwrap().len(), 3);
    assert_eq!(store.list_audit(None, 0, 1).await.unwrap().len(), 1);
}

// multi
pub(crate) async fn secrets_are_random_stable_and_agreed_by_concurrent_first_calls(backend: Backend) {
    let Some(f) = backend.empty().await else { return };
    let tasks: Vec<_> = (0..8)
        .map(|_| {
            let store = f.store.clone();
            tokio::spawn(async move { store.secret("page-token").await })
        })
        .collect();
    let mut values = BTreeSet::new();
    for task in tasks {
        values.insert(task.await.unwrap().unwrap());
    }
    assert_eq!(values.len(), 1);
    let secret = f.store.secret("page-token").await.unwrap();
    assert!(values.contains(&secret));
    assert_ne!(secret, [0; 32]);
    assert_ne!(f.store.secret("other").await.unwrap(), secret);
}

// current
pub(crate) async fn recordings_round_trip_page_replay_and_delete(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let patient = add_patient(&*store, "P-1").await;
    let new = || NewRecording {
        joint: JointId::IndexPIP,
        side: Side::Right,
        samples: codec::tests::orientation(),
    };
    let request = new_request();
    let first = store
        .create_recording(&me(), patient, new(), Some(request))
        .await
        .unwrap();
    assert!(!first.replayed);
    assert_eq!(first.record.sample_count, 3);
    let replay = store
        .create_recording(&me(), patient, new(), Some(request))
        .await
        .unwrap();
    assert!(replay.replayed);
    assert_eq!(replay.record, first.record);
    let id = first.record.id;
    assert_eq!(
        store.get_recording(me().clinic, patient, id).await.unwrap(),
        first.record
    );
    let (record, samples) = store.get_recording_samples(me().clinic, patient, id).await.unwrap();
    assert_eq!(record, first.record);
    assert_eq!(samples, codec::tests::orientation());
    // The same request id for another kind of create is a reuse.
    assert!(matches!(
        store.create_model_version(&me(), patient, new_model(Side::Right, "x"), Some(request)).await,
        Err(StoreError::RequestIdReused(r)) if r == request.as_uuid()
    ));

    let mut ids = vec![id];
    for _ in 0..4 {
        ids.push(
            store
                .create_recording(&me(), patient, new(), None)
                .await
                .unwrap()
                .record
                .id,
        );
    }
    let all = store.list_recordings(me().clinic, patient, None, 100).await.unwrap();
    assert_eq!(all.len(), 5);
    let mut expected = all.clone();
    expected.sort_by_key(|r| std::cmp::Reverse((r.created_at, uuid_text(r.id))));
    assert_eq!(all, expected, "newest first");
    let mut paged = Vec::new();
    let mut cursor = None;
    loop {
        let page = store.list_recordings(me().clinic, patient, cursor, 2).await.unwrap();
        let Some(last) = page.last() else { break };
        cursor = Some(RecordingCursor {
            created_at: last.created_at,
            id: last.id,
        });
        paged.extend(page);
    }
    assert_eq!(paged, all);

    let ghost = PatientId::new_random();
    let missing = RecordingId::new_random();
    assert!(matches!(
        store.get_recording(me().clinic, patient, missing).await,
        Err(StoreError::RecordingNotFound { recording, .. }) if recording == missing
    ));
    assert!(matches!(
        store.get_recording(me().clinic, ghost, id).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store.get_recording_samples(me().clinic, patient, missing).await,
        Err(StoreError::RecordingNotFound { .. })
    ));
    assert!(matches!(
        store.list_recordings(me().clinic, ghost, None, 10).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store.create_recording(&me(), ghost, new(), None).await,
        Err(StoreError::PatientNotFound(_))
    ));
    store.delete_recording(&me(), patient, id).await.unwrap();
    assert!(matches!(
        store.get_recording(me().clinic, patient, id).await,
        Err(StoreError::RecordingNotFound { .. })
    ));
    assert!(matches!(
        store.delete_recording(&me(), patient, id).await,
        Err(StoreError::RecordingNotFound { .. })
    ));
    assert!(matches!(
        store.delete_recording(&me(), ghost, id).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert_eq!(
        store
            .list_recordings(me().clinic, patient, None, 100)
            .await
            .unwrap()
            .len(),
        4
    );
}

// current
pub(crate) async fn sessions_start_list_filter_close_and_delete(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let patient = add_patient_with_right_model(&*store, "P-1", "a").await;
    let request = new_request();
    let first = store
        .start_session(&me(), patient, new_session(100), Some(request))
        .await
        .unwrap();
    assert!(!first.replayed);
    let replay = store
        .start_session(&me(), patient, new_session(999), Some(request))
        .await
        .unwrap();
    assert!(replay.replayed);
    assert_eq!(replay.record, first.record);
    let s1 = first.record.id;
    let mut other = new_session(200);
    other.exercise = "pinch".to_owned();
    other.modality = Modality::Prismatic;
    let s2 = store
        .start_session(&me(), patient, other, None)
        .await
        .unwrap()
        .record
        .id;
    let s3 = store
        .start_session(&me(), patient, new_session(300), None)
        .await
        .unwrap()
        .record
        .id;
    let got = store.get_session(me().clinic, patient, s1).await.unwrap();
    assert_eq!(got, first.record);
    assert!(!got.closed && got.next_seq == 0 && got.sample_count == 0 && got.metrics.is_none());

    let none = SessionFilter::default();
    let ids = |v: Vec<SessionRecord>| v.into_iter().map(|s| s.id).collect::<Vec<_>>();
    assert_eq!(
        ids(store
            .list_sessions(me().clinic, patient, &none, None, 10)
            .await
            .unwrap()),
        vec![s3, s2, s1]
    );
    let page = store.list_sessions(me().clinic, patient, &none, None, 2).await.unwrap();
    let cursor = SessionCursor {
        start_time: page[1].start_time,
        id: page[1].id,
    };
    assert_eq!(
        ids(store
            .list_sessions(me().clinic, patient, &none, Some(cursor), 2)
            .await
            .unwrap()),
        vec![s1]
    );
    let pinch = SessionFilter {
        exercise: Some("pinch".to_owned()),
        ..SessionFilter::default()
    };
    assert_eq!(
        ids(store
            .list_sessions(me().clinic, patient, &pinch, None, 10)
            .await
            .unwrap()),
        vec![s2]
    );
    let window = SessionFilter {
        start_after: Some(150),
        start_before: Some(300),
        side: Some(Side::Right),
        modality: Some(Modality::Prismatic),
        ..SessionFilter::default()
    };
    assert_eq!(
        ids(store
            .list_sessions(me().clinic, patient, &window, None, 10)
            .await
            .unwrap()),
        vec![s2]
    );
    assert!(
        store
            .list_sessions(me().clinic, patient, &window, Some(cursor), 10)
            .await
            .unwrap()
            .is_empty()
    );

    // Chunks: append, replay, read, get.
    assert_eq!(
        store.append_chunk(&me(), patient, s1, chunk_at(0, 0.0)).await.unwrap(),
        AppendOutcome::Stored {
            session_sample_count: 10
        }
    );
    assert_eq!(
        store.append_chunk(&me(), patient, s1, chunk_at(0, 0.0)).await.unwrap(),
        AppendOutcome::Exists {
            data: vec![0; 16],
            session_sample_count: 10
        }
    );
    assert!(matches!(
        store.append_chunk(&me(), patient, s1, chunk_at(2, 0.2)).await,
        Err(StoreError::SeqGap { expected: 1, got: 2 })
    ));
    store.append_chunk(&me(), patient, s1, chunk_at(1, 0.1)).await.unwrap();
    assert_eq!(
        store.get_chunk(me().clinic, patient, s1, 1).await.unwrap(),
        Some(vec![1; 16])
    );
    assert_eq!(store.get_chunk(me().clinic, patient, s1, 2).await.unwrap(), None);
    assert_eq!(
        store.read_chunks(me().clinic, patient, s1, 1, 10).await.unwrap(),
        vec![(1, vec![1; 16])]
    );
    assert!(
        store
            .read_chunks(me().clinic, patient, s1, u64::MAX, 10)
            .await
            .unwrap()
            .is_empty()
    );
    assert!(
        store
            .read_chunks(me().clinic, patient, s2, 0, 10)
            .await
            .unwrap()
            .is_empty()
    );

    // Close: only at the expected next seq; a closed session is returned as it is.
    assert!(matches!(
        store.close_session(&me(), patient, s1, 1, &codec::tests::metrics()).await,
        Err(StoreError::SessionChanged { session }) if session == s1
    ));
    let closed = store
        .close_session(&me(), patient, s1, 2, &codec::tests::metrics())
        .await
        .unwrap();
    assert!(closed.closed && closed.closed_at.is_some());
    assert_eq!(closed.metrics, Some(codec::tests::metrics()));
    assert_eq!(store.get_session(me().clinic, patient, s1).await.unwrap(), closed);
    let again = store
        .close_session(&me(), patient, s1, 7, &codec::tests::metrics())
        .await
        .unwrap();
    assert_eq!(again, closed);
    assert!(matches!(
        store.append_chunk(&me(), patient, s1, chunk_at(2, 0.2)).await,
        Err(StoreError::SessionClosed(s)) if s == s1
    ));
    let closed_only = SessionFilter {
        closed_only: true,
        ..SessionFilter::default()
    };
    assert_eq!(
        ids(store
            .list_sessions(me().clinic, patient, &closed_only, None, 10)
            .await
            .unwrap()),
        vec![s1]
    );
    assert_eq!(
        ids(store.closed_sessions(me().clinic, patient, &none, 10).await.unwrap()),
        vec![s1]
    );
    assert!(
        store
            .closed_sessions(me().clinic, patient, &pinch, 10)
            .await
            .unwrap()
            .is_empty()
    );

    // Errors: unknown session, unknown patient.
    let ghost = PatientId::new_random();
    let missing = SessionId::new_random();
    assert!(matches!(
        store.get_session(me().clinic, patient, missing).await,
        Err(StoreError::SessionNotFound { session, .. }) if session == missing
    ));
    assert!(matches!(
        store.get_session(me().clinic, ghost, s1).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store.append_chunk(&me(), patient, missing, chunk_at(0, 0.0)).await,
        Err(StoreError::SessionNotFound { .. })
    ));
    assert!(matches!(
        store.read_chunks(me().clinic, patient, missing, 0, 10).await,
        Err(StoreError::SessionNotFound { .. })
    ));
    assert!(matches!(
        store.list_sessions(me().clinic, ghost, &none, None, 10).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store.closed_sessions(me().clinic, ghost, &none, 10).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store.start_session(&me(), ghost, new_session(1), None).await,
        Err(StoreError::PatientNotFound(_))
    ));
    assert!(matches!(
        store
            .close_session(&me(), patient, missing, 0, &codec::tests::metrics())
            .await,
        Err(StoreError::SessionNotFound { .. })
    ));

    // Delete: the session and its chunks go; the others stay.
    store.delete_session(&me(), patient, s1).await.unwrap();
    assert!(matches!(
        store.get_session(me().clinic, patient, s1).await,
        Err(StoreError::SessionNotFound { .. })
    ));
    assert_eq!(f.count("SELECT COUNT(*) FROM session_chunks", &[]).await, 0);
    assert!(matches!(
        store.delete_session(&me(), patient, s1).await,
        Err(StoreError::SessionNotFound { .. })
    ));
    assert_eq!(
        ids(store
            .list_sessions(me().clinic, patient, &none, None, 10)
            .await
            .unwrap()),
        vec![s3, s2]
    );
}

// current
pub(crate) async fn another_clinic_sees_nothing_and_changes_nothing(backend: Backend) {
    let Some(f) = backend.fresh().await else { return };
    let store = f.store.clone();
    let theirs = store.create_clinic("theirs").await.unwrap().id;
    let them = Caller { clinic: theirs, ..me() };
    let patient = add_patient_with_right_model(&*store, "P-1", "a").await;
    let session = store
        .start_session(&me(), patient, new_session(1), None)
        .await
        .unwrap()
        .record
        .id;
    store
        .append_chunk(&me(), patient, session, chunk_at(0, 0.0))
        .await
        .unwrap();
    let recording = store
        .create_recording(
            &me(),
            patient,
            NewRecording {
                joint: JointId::IndexPIP,
                side: Side::Right,
                samples: codec::tests::orientation(),
            },
            None,
        )
        .await
        .unwrap()
        .record
        .id;
    let request = new_request();
    let mine = store
        .create_patient(&me(), new_patient("P-2"), Some(request))
        .await
        .unwrap()
        .record;

    let not_found = |r: Result<(), StoreError>| matches!(r, Err(StoreError::PatientNotFound(p)) if p == patient);
    assert!(not_found(store.get_patient(theirs, patient).await.map(drop)));
    assert!(store.list_patients(theirs, None, 100).await.unwrap().is_empty());
    assert!(not_found(store.get_model_version(theirs, patient, 1).await.map(drop)));
    assert!(not_found(
        store.latest_model_version(theirs, patient, Side::Right).await.map(drop)
    ));
    assert!(not_found(
        store
            .latest_model_version_number(theirs, patient, Side::Right)
            .await
            .map(drop)
    ));
    assert!(not_found(
        store
            .list_model_versions(theirs, patient, None, None, 10)
            .await
            .map(drop)
    ));
    assert!(not_found(
        store.get_recording(theirs, patient, recording).await.map(drop)
    ));
    assert!(not_found(
        store.list_recordings(theirs, patient, None, 10).await.map(drop)
    ));
    assert!(not_found(store.get_session(theirs, patient, session).await.map(drop)));
    assert!(not_found(
        store.read_chunks(theirs, patient, session, 0, 10).await.map(drop)
    ));
    assert!(not_found(store.get_chunk(theirs, patient, session, 0).await.map(drop)));
    assert!(not_found(
        store
            .list_sessions(theirs, patient, &SessionFilter::default(), None, 10)
            .await
            .map(drop)
    ));
    assert!(not_found(
        store
            .update_patient(&them, patient, 0, PatientPatch::default())
            .await
            .map(drop)
    ));
    assert!(not_found(store.delete_patient(&them, patient, None).await));
    assert!(not_found(
        store
            .create_model_version(&them, patient, new_model(Side::Left, "x"), None)
            .await
            .map(drop)
    ));
    assert!(not_found(
        store
            .start_session(&them, patient, new_session(2), None)
            .await
            .map(drop)
    ));
    assert!(not_found(
        store
            .append_chunk(&them, patient, session, chunk_at(1, 0.1))
            .await
            .map(drop)
    ));
    assert!(not_found(
        store
            .close_session(&them, patient, session, 1, &codec::tests::metrics())
            .await
            .map(drop)
    ));
    assert!(not_found(store.delete_session(&them, patient, session).await));
    assert!(not_found(store.delete_recording(&them, patient, recording).await));
    // Request ids are per clinic: the same id from another clinic is another request.
    let theirs_created = store
        .create_patient(&them, new_patient("T-1"), Some(request))
        .await
        .unwrap();
    assert!(!theirs_created.replayed);
    assert_ne!(theirs_created.record.id, mine.id);
    assert!(matches!(
        store.model_version_of_request(theirs, patient, request).await,
        Err(StoreError::RequestIdReused(_)) | Ok(None)
    ));
    // Everything of ours is still there.
    assert_eq!(store.list_patients(me().clinic, None, 100).await.unwrap().len(), 2);
    assert_eq!(
        store.get_session(me().clinic, patient, session).await.unwrap().next_seq,
        1
    );
    assert_eq!(store.list_audit(Some(theirs), 0, 100).await.unwrap().len(), 1);
}

/// Instantiates each contract test for one backend.
macro_rules! contract_tests {
    ($backend:expr; current: $($name:ident),*; multi: $($multi:ident),*) => {
        $(
            #[tokio::test]
            async fn $name() {
                super::$name($backend).await;
            }
        )*
        $(
            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn $multi() {
                super::$multi($backend).await;
            }
        )*
    };
}

macro_rules! all_contract_tests {
    ($backend:expr) => {
        contract_tests!($backend;
            current: create_get_and_list_in_pages, idempotent_create_patient,
                idempotent_create_model_version_and_reused_request_ids, update_with_right_and_stale_revision,
                delete_cascades_and_leaves_others_alone, versions_count_across_sides_and_latest_is_per_side,
                no_model_for_side_versus_patient_not_found, append_chunks_commits_a_run_whole_or_not_at_all,
                tenancy_clinics_keys_bootstrap_and_audit, recordings_round_trip_page_replay_and_delete,
                sessions_start_list_filter_close_and_delete, another_clinic_sees_nothing_and_changes_nothing;
            multi: concurrent_model_versions_are_consecutive, concurrent_idempotent_creates_make_one_patient,
                secrets_are_random_stable_and_agreed_by_concurrent_first_calls);
    };
}

mod sqlite {
    all_contract_tests!(super::Backend::Sqlite);
}

mod postgres {
    all_contract_tests!(super::Backend::Postgres);
}

/// Row-level security, as the service role sees it: without a clinic set nothing is visible, and
/// with one set a query without any clinic filter returns that clinic's rows only.
#[tokio::test]
async fn postgres_row_level_security_hides_other_clinics_from_the_service_role() {
    let Some(f) = Backend::Postgres.fresh().await else {
        return;
    };
    let Raw::Postgres(pg) = &f.raw else {
        panic!("a PostgreSQL fixture");
    };
    let app = pg.app_pool();
    let (superuser, bypass): (bool, bool) =
        sqlx::query_as("SELECT rolsuper, rolbypassrls FROM pg_roles WHERE rolname = current_user")
            .fetch_one(app)
            .await
            .unwrap();
    if superuser || bypass {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI=true: HANDMODEL_TEST_POSTGRES_APP_URL must name a role without SUPERUSER and BYPASSRLS"
        );
        println!("skipped: the service role bypasses row-level security (set HANDMODEL_TEST_POSTGRES_APP_URL)");
        return;
    }
    let store = f.store.clone();
    let theirs = store.create_clinic("theirs").await.unwrap().id;
    let them = Caller { clinic: theirs, ..me() };
    for caller in [me(), them] {
        let patient = store
            .create_patient(&caller, new_patient("P"), Some(new_request()))
            .await
            .unwrap()
            .record
            .id;
        store
            .create_model_version(&caller, patient, new_model(Side::Right, "a"), None)
            .await
            .unwrap();
        let session = store
            .start_session(&caller, patient, new_session(1), None)
            .await
            .unwrap()
            .record
            .id;
        store
            .append_chunk(&caller, patient, session, chunk_at(0, 0.0))
            .await
            .unwrap();
        store
            .create_recording(
                &caller,
                patient,
                NewRecording {
                    joint: JointId::IndexPIP,
                    side: Side::Right,
                    samples: codec::tests::orientation(),
                },
                None,
            )
            .await
            .unwrap();
    }
    // Past row-level security (the owner): both clinics' rows are there.
    for table in super::postgres::TENANT_TABLES {
        let all = f.count(&format!("SELECT COUNT(*) FROM {table}"), &[]).await;
        assert!(all >= 2, "{table}: {all} rows");
    }
    let count = |sql: String, clinic: Option<ClinicId>| async move {
        let mut tx = app.begin().await.unwrap();
        if let Some(clinic) = clinic {
            sqlx::query("SELECT set_config('app.clinic_id', $1, true)")
                .bind(uuid_text(clinic))
                .execute(&mut *tx)
                .await
                .unwrap();
        }
        let n: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .fetch_one(&mut *tx)
            .await
            .unwrap();
        tx.rollback().await.unwrap();
        n
    };
    for table in super::postgres::TENANT_TABLES {
        // No clinic set: nothing at all.
        assert_eq!(count(format!("SELECT COUNT(*) FROM {table}"), None).await, 0, "{table}");
        // A clinic set and no filter in the query: that clinic's rows only.
        let ours = count(format!("SELECT COUNT(*) FROM {table}"), Some(me().clinic)).await;
        let owner_ours = match table {
            "patients" | "idempotency_keys" | "audit_log" => {
                f.count(
                    &format!("SELECT COUNT(*) FROM {table} WHERE clinic_id = ?"),
                    &[&uuid_text(CLINIC)],
                )
                .await
            }
            "session_chunks" => {
                f.count(
                    "SELECT COUNT(*) FROM session_chunks c JOIN sessions s ON s.id = c.session_id \
                     JOIN patients p ON p.id = s.patient_id WHERE p.clinic_id = ?",
                    &[&uuid_text(CLINIC)],
                )
                .await
            }
            other => {
                f.count(
                    &format!(
                        "SELECT COUNT(*) FROM {other} t JOIN patients p ON p.id = t.patient_id WHERE p.clinic_id = ?"
                    ),
                    &[&uuid_text(CLINIC)],
                )
                .await
            }
        };
        assert!(ours >= 1, "{table}");
        assert_eq!(
            ours, owner_ours,
            "{table}: the service role sees exactly the clinic's rows"
        );
        let other_clinic = count(format!("SELECT COUNT(*) FROM {table}"), Some(ClinicId::new_random())).await;
        assert_eq!(other_clinic, 0, "{table}");
    }
    // A row of another clinic cannot be written under ours.
    let mut tx = app.begin().await.unwrap();
    sqlx::query("SELECT set_config('app.clinic_id', $1, true)")
        .bind(uuid_text(CLINIC))
        .execute(&mut *tx)
        .await
        .unwrap();
    let written = sqlx::query(
        "INSERT INTO patients (id, clinic_id, clinic_reference, created_at, updated_at, revision) \
         VALUES ($1, $2, 'x', 0, 0, 0)",
    )
    .bind(uuid_text(PatientId::new_random()))
    .bind(uuid_text(theirs))
    .execute(&mut *tx)
    .await;
    assert!(written.is_err(), "row-level security refuses the insert");
    drop(tx);
    // The tenancy tables are not the service role's at all.
    for table in ["api_keys", "clinics", "server_secrets"] {
        let read = sqlx::query(sqlx::AssertSqlSafe(format!("SELECT * FROM {table}")))
            .fetch_all(app)
            .await;
        assert!(read.is_err(), "{table} readable by the service role");
    }
}

/// Two replicas (two stores on one database) receive the same seq of one session at once: one
/// stores it, the other is answered `Exists` with the stored chunk, so the service replies with
/// the replay ack when its content is identical and CHUNK_CONFLICT (ABORTED) when it differs;
/// nothing is stored twice or interleaved.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn postgres_the_same_seq_from_two_replicas_at_once_is_stored_once() {
    let Some((owner, app)) = fresh_postgres_database().await else {
        return;
    };
    let (app, owner) = match app {
        Some(app) => (app, Some(owner)),
        None => (owner, None),
    };
    let a = PgStore::connect_with(app.clone(), owner.clone(), PgStoreOptions::default())
        .await
        .unwrap();
    let b = PgStore::connect_with(app, owner, PgStoreOptions::default())
        .await
        .unwrap();
    sqlx::query("INSERT INTO clinics (id, name, created_at) VALUES ($1, 'test', 0)")
        .bind(uuid_text(CLINIC))
        .execute(a.owner_pool())
        .await
        .unwrap();
    let patient = add_patient_with_right_model(&a, "P-1", "a").await;
    let caller = me();
    for round in 0..10 {
        let s = a
            .start_session(&me(), patient, new_session(round * 1000), None)
            .await
            .unwrap()
            .record
            .id;
        // Identical content on both.
        let (ra, rb) = tokio::join!(
            a.append_chunk(&caller, patient, s, chunk_at(0, 0.0)),
            b.append_chunk(&caller, patient, s, chunk_at(0, 0.0))
        );
        let mut outcomes = [ra.unwrap(), rb.unwrap()];
        outcomes.sort_by_key(|o| matches!(o, AppendOutcome::Exists { .. }));
        assert_eq!(
            outcomes,
            [
                AppendOutcome::Stored {
                    session_sample_count: 10
                },
                AppendOutcome::Exists {
                    data: chunk_at(0, 0.0).data,
                    session_sample_count: 10
                }
            ],
            "round {round}"
        );
        // Different content for the next seq.
        let mut different = chunk_at(1, 0.1);
        different.data = vec![9; 16];
        let (ra, rb) = tokio::join!(
            a.append_chunk(&caller, patient, s, chunk_at(1, 0.1)),
            b.append_chunk(&caller, patient, s, different.clone())
        );
        let (ra, rb) = (ra.unwrap(), rb.unwrap());
        let stored = match (&ra, &rb) {
            (
                AppendOutcome::Stored {
                    session_sample_count: 20,
                },
                AppendOutcome::Exists { data, .. },
            ) => {
                assert_eq!(data, &chunk_at(1, 0.1).data, "B is shown A's chunk: a conflict");
                chunk_at(1, 0.1).data
            }
            (
                AppendOutcome::Exists { data, .. },
                AppendOutcome::Stored {
                    session_sample_count: 20,
                },
            ) => {
                assert_eq!(data, &different.data, "A is shown B's chunk: a conflict");
                different.data.clone()
            }
            other => panic!("round {round}: one store and one Exists expected, got {other:?}"),
        };
        let chunks = a.read_chunks(me().clinic, patient, s, 0, 10).await.unwrap();
        assert_eq!(chunks, vec![(0, chunk_at(0, 0.0).data), (1, stored)], "round {round}");
        let record = b.get_session(me().clinic, patient, s).await.unwrap();
        assert_eq!(record.sample_count, 20, "round {round}");
    }
    a.close().await;
    b.close().await;
}

//! Tests of the SQLite store.

use std::collections::BTreeSet;

use tempfile::TempDir;

use super::*;
use crate::domain::{AffectedHands, Caller, ClinicId, PatientId};
use crate::kinematics::Side;
use crate::store::codec;
use crate::store::*;
use sqlx::Row;

fn assert_send_sync_clone<T: Send + Sync + Clone + 'static>() {}

#[test]
fn store_is_send_sync_clone() {
    assert_send_sync_clone::<SqliteStore>();
}

/// The clinic (and key) the tests act as; `fresh` creates it.
const CLINIC: Uuid = Uuid::from_u128(0x0c11_41c0_0000_4000_8000_0000_0000_0001);

fn me() -> Caller {
    Caller {
        clinic: ClinicId::from_uuid(CLINIC),
        key: crate::domain::ApiKeyId::from_uuid(Uuid::from_u128(7)),
        role: crate::domain::Role::ReadWrite,
        method: "Test",
    }
}

async fn fresh() -> (TempDir, SqliteStore) {
    let dir = TempDir::new().expect("temp dir");
    let store = SqliteStore::open(&dir.path().join("store.db"))
        .await
        .expect("open store");
    sqlx::query("INSERT INTO clinics (id, name, created_at) VALUES (?, 'test', 0)")
        .bind(uuid_text(CLINIC))
        .execute(store.pool())
        .await
        .expect("clinic");
    (dir, store)
}

/// A new patient of the test clinic.
async fn add_patient(store: &SqliteStore, reference: &str) -> PatientId {
    store
        .create_patient(&me(), new_patient(reference), None)
        .await
        .expect("patient")
        .record
        .id
}

/// A new patient with one right-hand model version (`label` tells versions apart).
async fn add_patient_with_right_model(store: &SqliteStore, reference: &str, label: &str) -> PatientId {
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

async fn count(store: &SqliteStore, sql: &'static str, patient: PatientId) -> i64 {
    sqlx::query_scalar(sql)
        .bind(uuid_text(patient))
        .fetch_one(store.pool())
        .await
        .expect("count")
}

async fn counts(store: &SqliteStore, patient: PatientId) -> [i64; 3] {
    [
        count(store, "SELECT COUNT(*) FROM patients WHERE id = ?", patient).await,
        count(
            store,
            "SELECT COUNT(*) FROM model_versions WHERE patient_id = ?",
            patient,
        )
        .await,
        count(
            store,
            "SELECT COUNT(*) FROM idempotency_keys WHERE patient_id = ?",
            patient,
        )
        .await,
    ]
}

#[tokio::test]
async fn pragmas_are_set() {
    let (_dir, store) = fresh().await;
    let journal: String = sqlx::query_scalar("PRAGMA journal_mode")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(journal, "wal");
    let foreign_keys: i64 = sqlx::query_scalar("PRAGMA foreign_keys")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(foreign_keys, 1);
    let synchronous: i64 = sqlx::query_scalar("PRAGMA synchronous")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(synchronous, 1, "NORMAL");
    let busy: i64 = sqlx::query_scalar("PRAGMA busy_timeout")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(busy, 5000);
    let secure_delete: i64 = sqlx::query_scalar("PRAGMA secure_delete")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(secure_delete, 1);

    let dir = TempDir::new().unwrap();
    let full = SqliteStore::open_with(
        &dir.path().join("full.db"),
        StoreOptions {
            synchronous_full: true,
            max_connections: 2,
        },
    )
    .await
    .unwrap();
    let synchronous: i64 = sqlx::query_scalar("PRAGMA synchronous")
        .fetch_one(full.pool())
        .await
        .unwrap();
    assert_eq!(synchronous, 2, "FULL");
}

#[tokio::test]
async fn create_get_and_list_in_pages() {
    let (_dir, store) = fresh().await;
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
        sqlx::query(
            "INSERT INTO patients (id, clinic_id, clinic_reference, dominant_side, created_at, updated_at, revision) \
             VALUES (?, ?, 'tie', NULL, 1, 1, 0)",
        )
        .bind(id)
        .bind(uuid_text(CLINIC))
        .execute(store.pool())
        .await
        .unwrap();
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

#[tokio::test]
async fn keyset_query_seeks_in_the_index() {
    let (_dir, store) = fresh().await;
    let plan: Vec<String> = sqlx::query(
        "EXPLAIN QUERY PLAN SELECT id FROM patients \
         WHERE created_at >= 1 AND (created_at > 1 OR (created_at = 1 AND id > 'a')) \
         ORDER BY created_at, id LIMIT 10",
    )
    .fetch_all(store.pool())
    .await
    .unwrap()
    .iter()
    .map(|row| row.try_get::<String, _>("detail").unwrap())
    .collect();
    let plan = plan.join("; ");
    assert!(
        plan.contains("patients_created_at_id") && plan.contains("created_at>?"),
        "{plan}"
    );
    assert!(!plan.contains("TEMP B-TREE"), "{plan}");
}

#[tokio::test]
async fn idempotent_create_patient() {
    let (_dir, store) = fresh().await;
    let request = Uuid::new_v4();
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
    let rows: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM patients")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(rows, 1);
    // Another request id creates another patient.
    let other = store
        .create_patient(&me(), new_patient("P-1"), Some(Uuid::new_v4()))
        .await
        .unwrap();
    assert_ne!(other.record.id, first.record.id);
}

#[tokio::test]
async fn idempotent_create_model_version_and_reused_request_ids() {
    let (_dir, store) = fresh().await;
    let patient_request = Uuid::new_v4();
    let patient = store
        .create_patient(&me(), new_patient("P-1"), Some(patient_request))
        .await
        .unwrap()
        .record
        .id;
    let other = add_patient(&store, "P-2").await;

    let model_request = Uuid::new_v4();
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
    assert_eq!(counts(&store, patient).await, [1, 1, 2]);

    // A create_patient request id used for a model version, and vice versa.
    let reused = store
        .create_model_version(&me(), patient, new_model(Side::Right, "c"), Some(patient_request))
        .await;
    assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == patient_request));
    let reused = store
        .create_patient(&me(), new_patient("P-3"), Some(model_request))
        .await;
    assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == model_request));
    // A model version request id of another patient.
    let reused = store
        .create_model_version(&me(), other, new_model(Side::Right, "d"), Some(model_request))
        .await;
    assert!(matches!(reused, Err(StoreError::RequestIdReused(id)) if id == model_request));

    // Nothing was written by the refused requests.
    assert_eq!(counts(&store, patient).await, [1, 1, 2]);
    assert_eq!(counts(&store, other).await, [1, 0, 0]);
    let patients: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM patients")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(patients, 2);
}

#[tokio::test]
async fn update_with_right_and_stale_revision() {
    let (_dir, store) = fresh().await;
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

#[tokio::test]
async fn delete_cascades_and_leaves_others_alone() {
    let (_dir, store) = fresh().await;
    let doomed = store
        .create_patient(&me(), new_patient("P-1"), Some(Uuid::new_v4()))
        .await
        .unwrap()
        .record
        .id;
    let kept = store
        .create_patient(&me(), new_patient("P-2"), Some(Uuid::new_v4()))
        .await
        .unwrap()
        .record
        .id;
    for (patient, side) in [(doomed, Side::Right), (doomed, Side::Left), (kept, Side::Left)] {
        store
            .create_model_version(&me(), patient, new_model(side, "x"), Some(Uuid::new_v4()))
            .await
            .unwrap();
        store
            .create_model_version(&me(), patient, new_model(side, "y"), None)
            .await
            .unwrap();
    }
    assert_eq!(counts(&store, doomed).await, [1, 4, 3]);
    assert_eq!(counts(&store, kept).await, [1, 2, 2]);

    let stale = store.delete_patient(&me(), doomed, Some(7)).await;
    assert!(matches!(stale, Err(StoreError::EtagMismatch { ref current }) if current == "0"));
    assert_eq!(counts(&store, doomed).await, [1, 4, 3]);

    store.delete_patient(&me(), doomed, Some(0)).await.unwrap();
    assert_eq!(counts(&store, doomed).await, [0, 0, 0]);
    assert_eq!(counts(&store, kept).await, [1, 2, 2]);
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
    assert_eq!(counts(&store, kept).await, [0, 0, 0]);
}

#[tokio::test]
async fn versions_count_across_sides_and_latest_is_per_side() {
    let (_dir, store) = fresh().await;
    let patient = add_patient(&store, "P-1").await;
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

#[tokio::test]
async fn no_model_for_side_versus_patient_not_found() {
    let (_dir, store) = fresh().await;
    let patient = add_patient_with_right_model(&store, "P-1", "r1").await;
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
        .create_model_version(&me(), ghost, new_model(Side::Right, "x"), Some(Uuid::new_v4()))
        .await;
    assert!(matches!(create, Err(StoreError::PatientNotFound(id)) if id == ghost));
    let keys: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM idempotency_keys")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(keys, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_model_versions_are_consecutive() {
    let (_dir, store) = fresh().await;
    let patient = add_patient(&store, "P-1").await;
    let tasks: Vec<_> = (0..8)
        .map(|i| {
            let store = store.clone();
            tokio::spawn(async move {
                let side = if i % 2 == 0 { Side::Right } else { Side::Left };
                let mut versions = Vec::new();
                for j in 0..5 {
                    let request = (j % 2 == 0).then(Uuid::new_v4);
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
    assert_eq!(counts(&store, patient).await, [1, 40, 24]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_idempotent_creates_make_one_patient() {
    let (_dir, store) = fresh().await;
    let request = Uuid::new_v4();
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

#[tokio::test]
async fn secret_is_stable_across_calls_and_reopen() {
    let dir = TempDir::new().unwrap();
    let path = dir.path().join("store.db");
    let store = SqliteStore::open(&path).await.unwrap();
    let tasks: Vec<_> = (0..8)
        .map(|_| {
            let store = store.clone();
            tokio::spawn(async move { store.secret("page-token").await })
        })
        .collect();
    let mut values = BTreeSet::new();
    for task in tasks {
        values.insert(task.await.unwrap().unwrap());
    }
    assert_eq!(values.len(), 1);
    let secret = store.secret("page-token").await.unwrap();
    assert!(values.contains(&secret));
    assert_ne!(secret, [0; 32]);
    let other = store.secret("other").await.unwrap();
    assert_ne!(other, secret);
    store.close().await;

    let reopened = SqliteStore::open(&path).await.unwrap();
    assert_eq!(reopened.secret("page-token").await.unwrap(), secret);
    assert_eq!(reopened.secret("other").await.unwrap(), other);
}

#[tokio::test]
async fn reopen_runs_migrations_idempotently() {
    let dir = TempDir::new().unwrap();
    let path = dir.path().join("nested.db");
    assert!(!path.exists());
    let store = SqliteStore::open(&path).await.unwrap();
    assert!(path.exists());
    sqlx::query("INSERT INTO clinics (id, name, created_at) VALUES (?, 'test', 0)")
        .bind(uuid_text(CLINIC))
        .execute(store.pool())
        .await
        .unwrap();
    let patient = store
        .create_patient(&me(), new_patient("P-1"), None)
        .await
        .unwrap()
        .record;
    store.close().await;

    for _ in 0..2 {
        let reopened = SqliteStore::open(&path).await.unwrap();
        assert_eq!(reopened.get_patient(me().clinic, patient.id).await.unwrap(), patient);
        let applied: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
            .fetch_one(reopened.pool())
            .await
            .unwrap();
        assert_eq!(applied, i64::try_from(MIGRATOR.iter().count()).unwrap());
        reopened.close().await;
    }
}

/// A database of the first schema (no clinics) upgrades: its patients, versions and request
/// ids belong to the 'legacy' clinic, and the first key goes to that clinic.
#[tokio::test]
async fn upgrade_from_the_first_schema_keeps_the_data() {
    use crate::store::{NewApiKey, TenancyRepository};
    let dir = TempDir::new().unwrap();
    let path = dir.path().join("old.db");
    {
        let pool = SqlitePool::connect_with(SqliteConnectOptions::new().filename(&path).create_if_missing(true))
            .await
            .unwrap();
        let first_only = Migrator {
            migrations: std::borrow::Cow::Owned(MIGRATOR.iter().take(1).cloned().collect()),
            ..Migrator::DEFAULT
        };
        first_only.run(&pool).await.unwrap();
        sqlx::query("INSERT INTO patients VALUES ('11111111-1111-4111-8111-111111111111', 'P-old', 'left', 5, 5, 2)")
            .execute(&pool)
            .await
            .unwrap();
        let spec = crate::domain::ModelSpec::from_hand_length(
            Side::Left,
            crate::domain::HandLength::parse("hand_length_m", 0.18).unwrap(),
        );
        sqlx::query("INSERT INTO model_versions VALUES ('11111111-1111-4111-8111-111111111111', 1, 'left', ?, ?, 6)")
            .bind(codec::encode_spec(&spec).unwrap())
            .bind(codec::encode_provenance(&provenance("old")).unwrap())
            .execute(&pool)
            .await
            .unwrap();
        sqlx::query(
            "INSERT INTO idempotency_keys VALUES ('22222222-2222-4222-8222-222222222222', 'create_model_version', \
             '11111111-1111-4111-8111-111111111111', 1, 6)",
        )
        .execute(&pool)
        .await
        .unwrap();
        pool.close().await;
    }
    let store = SqliteStore::open(&path).await.unwrap();
    let legacy = ClinicId::from_uuid(Uuid::nil());
    let patient = PatientId::from_uuid(Uuid::parse_str("11111111-1111-4111-8111-111111111111").unwrap());
    let record = store.get_patient(legacy, patient).await.unwrap();
    assert_eq!((record.clinic_reference.as_str(), record.revision), ("P-old", 2));
    // Patients from before the affected_hands column have it unrecorded.
    assert_eq!((record.dominant_side, record.affected_hands), (Some(Side::Left), None));
    assert_eq!(store.get_model_version(legacy, patient, 1).await.unwrap().created_at, 6);
    let keys: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM idempotency_keys WHERE clinic_id = ?")
        .bind(uuid_text(legacy))
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(keys, 1);
    let token = crate::domain::ApiKeyToken::generate();
    let key = NewApiKey {
        id: token.id,
        digest: token.digest(),
        role: crate::domain::Role::ReadWrite,
        label: "first".to_owned(),
    };
    let clinic = store.bootstrap("default", key).await.unwrap().unwrap();
    assert_eq!(clinic.id, legacy);
}

#[tokio::test]
async fn corrupt_rows_are_errors_not_panics() {
    let (_dir, store) = fresh().await;
    let patient = add_patient_with_right_model(&store, "P-1", "r1").await;
    store.secret("short").await.unwrap();

    // Bypass the CHECK constraints the way a broken admin tool could.
    let mut conn = store.pool().acquire().await.unwrap();
    sqlx::query("PRAGMA ignore_check_constraints = ON")
        .execute(&mut *conn)
        .await
        .unwrap();
    sqlx::query("UPDATE model_versions SET side = 'middle'")
        .execute(&mut *conn)
        .await
        .unwrap();
    sqlx::query("INSERT INTO patients VALUES ('not-a-uuid', 'x', 'up', 0, 0, 0, ?, NULL)")
        .bind(uuid_text(CLINIC))
        .execute(&mut *conn)
        .await
        .unwrap();
    sqlx::query("UPDATE patients SET affected_hands = 'elbow' WHERE id = ?")
        .bind(uuid_text(patient))
        .execute(&mut *conn)
        .await
        .unwrap();
    sqlx::query("UPDATE server_secrets SET value = x'0102' WHERE name = 'short'")
        .execute(&mut *conn)
        .await
        .unwrap();
    sqlx::query("PRAGMA ignore_check_constraints = OFF")
        .execute(&mut *conn)
        .await
        .unwrap();
    drop(conn);

    assert!(matches!(
        store.get_model_version(me().clinic, patient, 1).await,
        Err(StoreError::Corrupt(_))
    ));
    assert!(matches!(
        store.list_model_versions(me().clinic, patient, None, None, 10).await,
        Err(StoreError::Corrupt(_))
    ));
    assert!(matches!(
        store.list_patients(me().clinic, None, 10).await,
        Err(StoreError::Corrupt(_))
    ));
    assert!(matches!(
        store.get_patient(me().clinic, patient).await,
        Err(StoreError::Corrupt(ref m)) if m.contains("affected_hands")
    ));
    assert!(matches!(store.secret("short").await, Err(StoreError::Corrupt(_))));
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

#[tokio::test]
async fn append_chunks_commits_a_run_whole_or_not_at_all() {
    use crate::store::{AppendOutcome, NewSession, SessionFilter, SessionRepository};
    let (_dir, store) = fresh().await;
    let patient = add_patient_with_right_model(&store, "P-1", "a").await;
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
    let audit = || async {
        sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM audit_log")
            .fetch_one(store.pool())
            .await
            .unwrap()
    };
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

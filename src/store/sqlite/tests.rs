//! Tests of the SQLite store that only SQLite has (pragmas, query plans, its upgrades); the
//! behaviour both backends share is tested in `store::contract`.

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

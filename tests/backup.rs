//! Online backup (`store::backup`) of a database the real server keeps writing to.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use handmodel::client::{AuthChannel, BearerAuth};
use handmodel::config::ServeConfig;
use handmodel::proto::patient_service_client::PatientServiceClient;
use handmodel::proto::{self};
use handmodel::startup::Application;
use handmodel::store::StoreError;
use handmodel::store::backup::{backup, backup_file};
use handmodel::store::sqlite::SqliteStore;
use tokio::sync::Mutex;
use tonic::transport::Channel;

/// Concurrent writer tasks.
const WRITERS: usize = 4;
/// Acknowledged writes before the backup starts.
const WRITES_BEFORE: usize = 200;
/// Acknowledged writes after the backup has finished, before the writers stop.
const WRITES_AFTER: usize = 40;

/// Every acknowledged create: (clinic reference, when the answer arrived).
type Acks = Arc<Mutex<Vec<(String, Instant)>>>;

/// A server on `db`, and its channel with the API key `key` (default: the first start's key).
async fn spawn_server(db: &Path, key: Option<String>) -> (AuthChannel, String, tokio::sync::oneshot::Sender<()>) {
    let config = ServeConfig::for_tests(db.to_owned());
    let key_file = config.key_file_path();
    let app = Application::build(config).await.expect("server builds");
    let key = key.unwrap_or_else(|| std::fs::read_to_string(key_file).expect("first key").trim().to_owned());
    let addr = app.addr;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(app.run_until(async {
        let _ = stopped.await;
    }));
    let channel = Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connects");
    let auth = BearerAuth::new(&key).expect("header-safe key");
    (
        tonic::service::interceptor::InterceptedService::new(channel, auth),
        key,
        stop,
    )
}

async fn writer(mut client: PatientServiceClient<AuthChannel>, id: usize, acks: Acks, stop: Arc<AtomicBool>) {
    let mut n = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let reference = format!("w{id}-{n}");
        n += 1;
        client
            .create_patient(proto::CreatePatientRequest {
                request_id: String::new(),
                patient: Some(proto::Patient {
                    clinic_reference: reference.clone(),
                    ..Default::default()
                }),
            })
            .await
            .expect("patient created");
        // The instant is taken after the answer: the write was committed before it.
        acks.lock().await.push((reference, Instant::now()));
    }
}

async fn wait_for_acks(acks: &Acks, at_least: usize) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while acks.lock().await.len() < at_least {
        assert!(Instant::now() < deadline, "writers too slow");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn backup_under_load_holds_every_write_acknowledged_before_it() {
    let dir = tempfile::tempdir().expect("temp dir");
    let db = dir.path().join("live.db");
    let out = dir.path().join("backup.db");
    let (channel, key, stop_server) = spawn_server(&db, None).await;

    let acks: Acks = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let writers: Vec<_> = (0..WRITERS)
        .map(|id| {
            tokio::spawn(writer(
                PatientServiceClient::new(channel.clone()),
                id,
                acks.clone(),
                stop.clone(),
            ))
        })
        .collect();
    wait_for_acks(&acks, WRITES_BEFORE).await;

    // A separate pool on the same file, as the CLI uses.
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("second pool");
    let backup_started = Instant::now();
    let report = backup(&pool, &out).await.expect("backup");
    let backup_finished = Instant::now();
    let acked_at_finish = acks.lock().await.len();
    wait_for_acks(&acks, acked_at_finish + WRITES_AFTER).await;
    stop.store(true, Ordering::Relaxed);
    for w in writers {
        w.await.expect("writer");
    }
    pool.close().await;
    let _ = stop_server.send(());

    assert!(report.bytes > 0, "{report:?}");
    assert_eq!(report.bytes, std::fs::metadata(&out).expect("backup exists").len());

    // The backup is a database the store opens and migrates (fresh path: a copy of the backup).
    let restored_path = dir.path().join("restored.db");
    std::fs::copy(&out, &restored_path).expect("copy");
    let restored = SqliteStore::open(&restored_path)
        .await
        .expect("backup opens and migrates");
    let in_backup: std::collections::HashSet<String> =
        sqlx::query_scalar::<_, String>("SELECT clinic_reference FROM patients")
            .fetch_all(restored.pool())
            .await
            .expect("patients")
            .into_iter()
            .collect();
    let integrity: String = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(restored.pool())
        .await
        .expect("integrity check");
    assert_eq!(integrity, "ok");

    let acks = acks.lock().await;
    let before: Vec<&String> = acks
        .iter()
        .filter(|(_, t)| *t < backup_started)
        .map(|(r, _)| r)
        .collect();
    let during = acks
        .iter()
        .filter(|(_, t)| *t >= backup_started && *t <= backup_finished)
        .count();
    let after = acks.iter().filter(|(_, t)| *t > backup_finished).count();
    eprintln!(
        "acknowledged: {} before the backup, {during} during it ({:?}), {after} after; {} patients in the backup of {} bytes",
        before.len(),
        report.duration,
        in_backup.len(),
        report.bytes
    );
    assert!(before.len() >= WRITES_BEFORE);
    for reference in &before {
        assert!(
            in_backup.contains(*reference),
            "{reference} acknowledged before the backup is missing"
        );
    }
    assert!(during + after >= WRITES_AFTER, "the backup was not taken under load");
    // The snapshot never holds more than was committed by the end of the backup.
    assert!(in_backup.len() <= before.len() + during + WRITERS);
    restored.pool().close().await;

    // The documented restore: serve the restored file; the clinic's key still works (the keys
    // are in the backup) and lists what the backup holds.
    let (channel, _, stop_restored) = spawn_server(&restored_path, Some(key)).await;
    let mut client = PatientServiceClient::new(channel);
    let mut listed = 0;
    let mut page_token = String::new();
    loop {
        let page = client
            .list_patients(proto::ListPatientsRequest {
                page_size: 1000,
                page_token,
            })
            .await
            .expect("restored server lists")
            .into_inner();
        listed += page.patients.len();
        if page.next_page_token.is_empty() {
            break;
        }
        page_token = page.next_page_token;
    }
    assert_eq!(listed, in_backup.len());
    let _ = stop_restored.send(());
}

fn assert_refused(result: Result<handmodel::store::backup::BackupReport, StoreError>, needle: &str) {
    match result {
        Err(StoreError::Database(sqlx::Error::InvalidArgument(msg))) => {
            assert!(msg.contains(needle), "{msg:?} should mention {needle:?}");
        }
        other => panic!("expected a refusal mentioning {needle:?}, got {other:?}"),
    }
}

#[tokio::test]
async fn backup_refuses_an_existing_file_and_a_quote_in_the_path() {
    let dir = tempfile::tempdir().expect("temp dir");
    let db = dir.path().join("live.db");
    let store = SqliteStore::open(&db).await.expect("store");

    let existing = dir.path().join("existing.db");
    std::fs::write(&existing, b"keep me").expect("write");
    assert_refused(backup(store.pool(), &existing).await, "already exists");
    assert_eq!(std::fs::read(&existing).expect("read"), b"keep me");
    // An existing empty file (which SQLite itself would overwrite) is refused too.
    let empty = dir.path().join("empty.db");
    std::fs::write(&empty, b"").expect("write");
    assert_refused(backup(store.pool(), &empty).await, "already exists");

    let quoted = dir.path().join("it's.db");
    assert_refused(backup(store.pool(), &quoted).await, "single quote");
    assert!(!quoted.exists());
    let injection = dir.path().join("x.db'; DROP TABLE patients; --");
    assert_refused(backup(store.pool(), &injection).await, "single quote");

    // The file variant checks the same before opening the database, and needs an existing one.
    assert_refused(backup_file(&db, &existing).await, "already exists");
    let missing = dir.path().join("missing.db");
    assert_refused(backup_file(&missing, &dir.path().join("b.db")).await, "does not exist");
    assert!(!missing.exists());

    // A good path works through the file variant and leaves the source intact.
    let good = dir.path().join("good.db");
    let report = backup_file(&db, &good).await.expect("backup");
    assert!(report.bytes > 0);
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM patients")
        .fetch_one(store.pool())
        .await
        .expect("source still readable");
    assert_eq!(n, 0);
}

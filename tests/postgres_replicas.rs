//! Two `handmodel serve` replicas on one PostgreSQL database (docs/postgres.md): they start at
//! once (the migrations run once, under sqlx's migration lock, and exactly one replica creates
//! the first clinic and writes its key file), and they answer as one service: a create's
//! request_id replayed on the other replica returns the first result, an etag conflict
//! across replicas is refused as on one, a patient deleted on one replica is refused at once by
//! the other's model cache (even when its notification is lost), and a revoked key is refused by
//! both within `--key-cache-ttl-ms`. A `pg_dump` of a served database restored with `pg_restore` into
//! another serves the same data to the same key (docs/postgres.md).
//!
//! Needs `HANDMODEL_TEST_POSTGRES_URL` (and, for the service role, `HANDMODEL_TEST_POSTGRES_APP_URL`;
//! `scripts/ci/postgres.sh` sets both); without it the test prints a line and passes, except
//! under `CI=true`, where it fails.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]

use handmodel::client::{AuthChannel, BearerAuth};
use handmodel::config::{Database, ServeConfig};
use handmodel::proto;
use handmodel::proto::kinematics_service_client::KinematicsServiceClient;
use handmodel::proto::model_service_client::ModelServiceClient;
use handmodel::proto::patient_service_client::PatientServiceClient;
use handmodel::startup::Application;
use tonic::Code;
use tonic::transport::Channel;

/// `url` with its database name replaced by `database` (the test URLs carry no parameters).
fn with_database(url: &str, database: &str) -> String {
    match url.rsplit_once('/') {
        Some((server, _)) => format!("{server}/{database}"),
        None => url.to_owned(),
    }
}

/// (owner URL, service role URL) of a fresh database; `None` without a test server.
async fn fresh_database() -> Option<(String, String)> {
    let Ok(owner) = std::env::var("HANDMODEL_TEST_POSTGRES_URL") else {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI=true but HANDMODEL_TEST_POSTGRES_URL is not set (scripts/ci/postgres.sh starts a server)"
        );
        println!("skipped: HANDMODEL_TEST_POSTGRES_URL is not set (the replica tests need a PostgreSQL server)");
        return None;
    };
    let app = std::env::var("HANDMODEL_TEST_POSTGRES_APP_URL").unwrap_or_else(|_| owner.clone());
    let name = format!("hm_replicas_{}", uuid::Uuid::new_v4().simple());
    let admin = sqlx::PgPool::connect(&owner).await.expect("test server reachable");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
        .execute(&admin)
        .await
        .expect("CREATE DATABASE");
    admin.close().await;
    Some((with_database(&owner, &name), with_database(&app, &name)))
}

struct Replica {
    channel: Channel,
    first_key_file: Option<std::path::PathBuf>,
    stop: tokio::sync::oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), handmodel::startup::StartupError>>,
}

impl Replica {
    fn patients(&self, key: &str) -> PatientServiceClient<AuthChannel> {
        PatientServiceClient::with_interceptor(self.channel.clone(), BearerAuth::new(key).expect("header-safe"))
    }

    fn models(&self, key: &str) -> ModelServiceClient<AuthChannel> {
        ModelServiceClient::with_interceptor(self.channel.clone(), BearerAuth::new(key).expect("header-safe"))
    }

    fn kinematics(&self, key: &str) -> KinematicsServiceClient<AuthChannel> {
        KinematicsServiceClient::with_interceptor(self.channel.clone(), BearerAuth::new(key).expect("header-safe"))
    }

    async fn stop(self) {
        let _ = self.stop.send(());
        self.server.await.expect("joins").expect("replica stops cleanly");
    }
}

/// `--key-cache-ttl-ms` of every replica here.
const KEY_CACHE_TTL_MS: u64 = 300;

async fn start(owner: &str, app: &str, key_file: std::path::PathBuf) -> Replica {
    let mut config = ServeConfig::for_tests(std::path::PathBuf::new());
    config.database = app.parse::<Database>().expect("service URL");
    config.database_owner = Some(owner.parse().expect("owner URL"));
    config.key_file = Some(key_file);
    config.key_cache_ttl_ms = KEY_CACHE_TTL_MS;
    let built = Application::build(config).await.expect("replica builds");
    let addr = built.addr;
    let first_key_file = built.first_key_file.clone();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(built.run_until(async {
        let _ = stopped.await;
    }));
    let channel = Channel::from_shared(format!("http://{addr}"))
        .expect("uri")
        .connect()
        .await
        .expect("connects");
    Replica {
        channel,
        first_key_file,
        stop,
        server,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_replicas_start_at_once_and_answer_as_one_service() {
    let Some((owner, app)) = fresh_database().await else {
        return;
    };
    let dir = tempfile::tempdir().expect("temp dir");
    let (key_a, key_b) = (dir.path().join("a.key"), dir.path().join("b.key"));
    // Both start at once on the empty database.
    let (a, b) = tokio::join!(start(&owner, &app, key_a.clone()), start(&owner, &app, key_b.clone()));
    let written: Vec<_> = [&a, &b].iter().filter_map(|r| r.first_key_file.clone()).collect();
    assert_eq!(
        written.len(),
        1,
        "exactly one replica created the first clinic: {written:?}"
    );
    assert_eq!(
        [key_a.exists(), key_b.exists()].iter().filter(|e| **e).count(),
        1,
        "one key file"
    );
    let key = std::fs::read_to_string(&written[0])
        .expect("key file")
        .trim()
        .to_owned();

    // A create on A, replayed on B with the same request_id: the first result.
    let request_id = uuid::Uuid::new_v4().to_string();
    let create = |reference: &str| proto::CreatePatientRequest {
        request_id: request_id.clone(),
        patient: Some(proto::Patient {
            clinic_reference: reference.to_owned(),
            ..Default::default()
        }),
    };
    let first = a
        .patients(&key)
        .create_patient(create("P-1"))
        .await
        .expect("creates")
        .into_inner();
    let replay = b
        .patients(&key)
        .create_patient(create("P-other"))
        .await
        .expect("replays")
        .into_inner();
    assert_eq!(replay, first);

    // An update on A with the etag; the same (now stale) etag on B is ABORTED.
    let update = |etag: &str, reference: &str| proto::UpdatePatientRequest {
        patient: Some(proto::Patient {
            name: first.name.clone(),
            clinic_reference: reference.to_owned(),
            etag: etag.to_owned(),
            ..Default::default()
        }),
        update_mask: Some(prost_types::FieldMask {
            paths: vec!["clinic_reference".to_owned()],
        }),
    };
    let updated = a
        .patients(&key)
        .update_patient(update(&first.etag, "P-1b"))
        .await
        .expect("updates")
        .into_inner();
    let stale = b
        .patients(&key)
        .update_patient(update(&first.etag, "P-1c"))
        .await
        .expect_err("stale etag");
    assert_eq!(stale.code(), Code::Aborted, "{stale:?}");
    // B reads what A wrote.
    let read = b
        .patients(&key)
        .get_patient(proto::GetPatientRequest {
            name: first.name.clone(),
        })
        .await
        .expect("reads")
        .into_inner();
    assert_eq!(read, updated);

    for replica in [a, b] {
        let _ = replica.stop.send(());
        replica.server.await.expect("joins").expect("replica stops cleanly");
    }
}

/// Two replicas started on a fresh database, the first clinic's key and the owner URL.
async fn two_replicas(dir: &std::path::Path) -> Option<(Replica, Replica, String, String)> {
    let (owner, app) = fresh_database().await?;
    let (a, b) = tokio::join!(
        start(&owner, &app, dir.join("a.key")),
        start(&owner, &app, dir.join("b.key"))
    );
    let written = a
        .first_key_file
        .clone()
        .or_else(|| b.first_key_file.clone())
        .expect("a key file");
    let key = std::fs::read_to_string(written).expect("key file").trim().to_owned();
    Some((a, b, key, owner))
}

fn fk_request(version: &str) -> proto::ForwardKinematicsRequest {
    proto::ForwardKinematicsRequest {
        model: Some(proto::ModelRef {
            source: Some(proto::model_ref::Source::Version(version.to_owned())),
        }),
        modality: 0,
        input: Some(proto::PoseInput {
            angles: Some(proto::pose_input::Angles::Q(proto::Coordinates { values: vec![] })),
        }),
        clamp: false,
        include_joint_frames: false,
        include_joint_angles: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_patient_deleted_on_one_replica_is_not_served_from_the_others_model_cache() {
    let dir = tempfile::tempdir().expect("temp dir");
    let Some((a, b, key, owner)) = two_replicas(dir.path()).await else {
        return;
    };
    let operator = sqlx::PgPool::connect(&owner).await.expect("owner connects");
    // Rounds 0-2 delete through A (which notifies B); round 3 deletes the row behind both
    // replicas' backs, as if B had missed the notification: B must still refuse, because it
    // checks a cached model against the table before serving it.
    for round in 0..4 {
        let patient = a
            .patients(&key)
            .create_patient(proto::CreatePatientRequest {
                request_id: String::new(),
                patient: Some(proto::Patient {
                    clinic_reference: format!("P-cache-{round}"),
                    ..Default::default()
                }),
            })
            .await
            .expect("creates")
            .into_inner();
        let version = a
            .models(&key)
            .create_model_version(proto::CreateModelVersionRequest {
                parent: patient.name.clone(),
                request_id: String::new(),
                spec: Some(proto::ModelSpec {
                    side: 1,
                    hand_length_m: 0.185,
                    ..Default::default()
                }),
                changed_by: "replica test".to_owned(),
                reason: "replica test".to_owned(),
            })
            .await
            .expect("creates a version")
            .into_inner();
        // B builds and caches the model (twice: the second is a cache hit).
        for _ in 0..2 {
            b.kinematics(&key)
                .forward_kinematics(fk_request(&version.name))
                .await
                .expect("B serves the model");
        }
        if round < 3 {
            a.patients(&key)
                .delete_patient(proto::DeletePatientRequest {
                    name: patient.name.clone(),
                    etag: String::new(),
                })
                .await
                .expect("deletes on A");
        } else {
            let id = patient.name.trim_start_matches("patients/");
            let deleted = sqlx::query("DELETE FROM patients WHERE id = $1")
                .bind(id)
                .execute(&operator)
                .await
                .expect("deletes without a notification");
            assert_eq!(deleted.rows_affected(), 1);
        }
        // At once, before any notification can be counted on: B refuses.
        let gone = b
            .kinematics(&key)
            .forward_kinematics(fk_request(&version.name))
            .await
            .expect_err("B must not serve a deleted patient's cached model");
        assert_eq!(gone.code(), Code::NotFound, "{gone:?}");
    }
    operator.close().await;
    a.stop().await;
    b.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_key_revoked_on_one_replica_is_refused_by_the_other_within_the_key_cache_ttl() {
    use handmodel::store::TenancyRepository;
    let dir = tempfile::tempdir().expect("temp dir");
    let Some((a, b, key, owner)) = two_replicas(dir.path()).await else {
        return;
    };
    let list = || proto::ListPatientsRequest {
        page_size: 10,
        page_token: String::new(),
    };
    // Both replicas have the key cached.
    for replica in [&a, &b] {
        replica.patients(&key).list_patients(list()).await.expect("key works");
    }
    // The operator revokes it (what `handmodel admin revoke-key` does) against the shared store.
    let store = handmodel::store::postgres::PgStore::connect(&owner, None)
        .await
        .expect("operator store");
    let keys = store.list_api_keys(None).await.expect("keys");
    assert_eq!(keys.len(), 1);
    store.revoke_api_key(keys[0].id).await.expect("revokes");
    store.close().await;
    tokio::time::sleep(std::time::Duration::from_millis(KEY_CACHE_TTL_MS + 200)).await;
    for replica in [&a, &b] {
        let refused = replica
            .patients(&key)
            .list_patients(list())
            .await
            .expect_err("a revoked key is refused after the key cache TTL");
        assert_eq!(refused.code(), Code::Unauthenticated, "{refused:?}");
    }
    a.stop().await;
    b.stop().await;
}

/// Runs a PostgreSQL client tool (on PATH wherever the server's tools are) and fails the test
/// with its output when it fails.
fn run_tool(tool: &str, args: &[&str]) {
    let out = std::process::Command::new(tool)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{tool} runs: {e}"));
    assert!(
        out.status.success(),
        "{tool} {args:?}: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_pg_dump_restored_with_pg_restore_serves_the_same_data_to_the_same_key() {
    let Some((owner, app)) = fresh_database().await else {
        return;
    };
    let dir = tempfile::tempdir().expect("temp dir");
    let source = start(&owner, &app, dir.path().join("first.key")).await;
    let key = std::fs::read_to_string(source.first_key_file.clone().expect("the first start writes a key"))
        .expect("key file")
        .trim()
        .to_owned();
    let patient = source
        .patients(&key)
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: "P-backup".to_owned(),
                ..Default::default()
            }),
        })
        .await
        .expect("creates")
        .into_inner();
    let version = source
        .models(&key)
        .create_model_version(proto::CreateModelVersionRequest {
            parent: patient.name.clone(),
            request_id: String::new(),
            spec: Some(proto::ModelSpec {
                side: 1,
                hand_length_m: 0.185,
                ..Default::default()
            }),
            changed_by: "backup test".to_owned(),
            reason: "backup test".to_owned(),
        })
        .await
        .expect("creates a version")
        .into_inner();
    let tips = source
        .kinematics(&key)
        .forward_kinematics(fk_request(&version.name))
        .await
        .expect("FK")
        .into_inner();
    source.stop().await;

    // The commands of docs/postgres.md: a custom-format dump, a new database, a restore.
    let dump = dir.path().join("handmodel.dump");
    let dump_path = dump.to_str().expect("a UTF-8 temp path");
    run_tool("pg_dump", &["-Fc", "-d", &owner, "-f", dump_path]);
    let restored_name = format!("hm_restored_{}", uuid::Uuid::new_v4().simple());
    let admin = sqlx::PgPool::connect(&owner).await.expect("owner connects");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {restored_name}")))
        .execute(&admin)
        .await
        .expect("CREATE DATABASE");
    admin.close().await;
    let (restored_owner, restored_app) = (
        with_database(&owner, &restored_name),
        with_database(&app, &restored_name),
    );
    run_tool("pg_restore", &["--no-owner", "-d", &restored_owner, dump_path]);

    let restored = start(&restored_owner, &restored_app, dir.path().join("second.key")).await;
    assert!(
        restored.first_key_file.is_none(),
        "the restored database has its clinic: no new first clinic"
    );
    let got = restored
        .patients(&key)
        .get_patient(proto::GetPatientRequest {
            name: patient.name.clone(),
        })
        .await
        .expect("the original key reads the restored patient")
        .into_inner();
    assert_eq!(got, patient);
    let restored_tips = restored
        .kinematics(&key)
        .forward_kinematics(fk_request(&version.name))
        .await
        .expect("FK on the restored version")
        .into_inner();
    assert_eq!(restored_tips, tips);
    restored.stop().await;
}

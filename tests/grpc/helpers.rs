//! Spawns the real server on port 0 with a fresh SQLite file and hands out generated clients.

use std::net::SocketAddr;
use std::path::PathBuf;

use handmodel::calibration::identify::{OrientationRecording, RawRecording, RawSamples};
use handmodel::client::{AuthChannel, BearerAuth};
use handmodel::config::ServeConfig;
use handmodel::domain::{ApiKeyId, ApiKeyToken, ClinicId, Role};
use handmodel::proto::calibration_service_client::CalibrationServiceClient;
use handmodel::proto::clinic_service_client::ClinicServiceClient;
use handmodel::proto::kinematics_service_client::KinematicsServiceClient;
use handmodel::proto::model_service_client::ModelServiceClient;
use handmodel::proto::patient_service_client::PatientServiceClient;
use handmodel::proto::session_service_client::SessionServiceClient;
use handmodel::proto::{self};
use handmodel::startup::Application;
use handmodel::store::sqlite::SqliteStore;
use handmodel::store::{NewApiKey, TenancyRepository};
use nalgebra::{UnitQuaternion, Vector3};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic_types::StatusExt;

pub struct TestApp {
    pub db_path: PathBuf,
    /// Where the server listens.
    pub addr: SocketAddr,
    pub channel: Channel,
    /// The first clinic's key, as the first start wrote it to the key file.
    pub key: String,
    _dir: tempfile::TempDir,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    pub server: Option<tokio::task::JoinHandle<Result<(), handmodel::startup::StartupError>>>,
}

impl TestApp {
    pub async fn spawn() -> TestApp {
        Self::spawn_with(|_| {}).await
    }

    pub async fn spawn_with(configure: impl FnOnce(&mut ServeConfig)) -> TestApp {
        let dir = tempfile::tempdir().expect("temp dir");
        let db_path = dir.path().join("test.db");
        let mut config = ServeConfig::for_tests(db_path.clone());
        configure(&mut config);
        let key_file = config.key_file_path();
        let app = Application::build(config).await.expect("server builds");
        assert_eq!(app.first_key_file.as_deref(), Some(key_file.as_path()));
        let key = std::fs::read_to_string(&key_file).expect("key file").trim().to_owned();
        Self::serve(app, dir, db_path, key).await
    }

    /// The server on a copy of an existing database file (e.g. a fixture written by an older
    /// build), called with `key`, one of its clinics' keys.
    pub async fn spawn_on_copy_of(database: &std::path::Path, key: &str) -> TestApp {
        let dir = tempfile::tempdir().expect("temp dir");
        let db_path = dir.path().join("test.db");
        std::fs::copy(database, &db_path).expect("database copied");
        let app = Application::build(ServeConfig::for_tests(db_path.clone()))
            .await
            .expect("server builds on the existing database");
        assert_eq!(app.first_key_file, None, "the database already has its clinic and key");
        Self::serve(app, dir, db_path, key.to_owned()).await
    }

    /// Runs a built server until the app is shut down, and connects to it.
    async fn serve(app: Application, dir: tempfile::TempDir, db_path: PathBuf, key: String) -> TestApp {
        let addr = app.addr;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(app.run_until(async {
            let _ = stopped.await;
        }));
        let channel = Channel::from_shared(format!("http://{addr}"))
            .expect("uri")
            .connect()
            .await
            .expect("connects");
        TestApp {
            db_path,
            addr,
            channel,
            key,
            _dir: dir,
            stop: Some(stop),
            server: Some(server),
        }
    }

    /// Starts a graceful shutdown (as SIGTERM does).
    pub fn begin_shutdown(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }

    /// After [`begin_shutdown`](Self::begin_shutdown): waits up to 30 s for the server task and
    /// checks that it exited cleanly.
    pub async fn wait_for_clean_exit(&mut self) {
        let server = self.server.take().expect("server task");
        tokio::time::timeout(std::time::Duration::from_secs(30), server)
            .await
            .expect("server stops")
            .expect("task joins")
            .expect("server exits cleanly");
    }

    pub fn patients(&self) -> PatientServiceClient<AuthChannel> {
        self.as_key(&self.key).patients()
    }

    pub fn models(&self) -> ModelServiceClient<AuthChannel> {
        self.as_key(&self.key).models()
    }

    pub fn kinematics(&self) -> KinematicsServiceClient<AuthChannel> {
        self.as_key(&self.key).kinematics()
    }

    pub fn calibration(&self) -> CalibrationServiceClient<AuthChannel> {
        self.as_key(&self.key).calibration()
    }

    pub fn sessions(&self) -> SessionServiceClient<AuthChannel> {
        self.as_key(&self.key).sessions()
    }

    /// Uploads a recording (the messages of [`orientation_upload`] / [`raw_upload`], or any).
    pub async fn upload(
        &self,
        messages: Vec<proto::UploadRecordingRequest>,
    ) -> Result<proto::Recording, tonic::Status> {
        self.calibration()
            .upload_recording(tokio_stream::iter(messages))
            .await
            .map(tonic::Response::into_inner)
    }

    /// The same server as another caller: a copy of this app's handle with `key`.
    pub fn as_key(&self, key: &str) -> Caller {
        Caller {
            channel: self.channel.clone(),
            auth: BearerAuth::new(key).expect("key is header-safe"),
        }
    }

    /// The store of the running server's file (as the admin CLI opens it).
    pub async fn store(&self) -> SqliteStore {
        SqliteStore::open(&self.db_path).await.expect("store opens")
    }

    /// A new clinic with one key of `role`: (clinic, key text).
    pub async fn new_clinic(&self, name: &str, role: Role) -> (ClinicId, String) {
        let store = self.store().await;
        let clinic = store.create_clinic(name).await.expect("clinic");
        let key = self.new_key(&store, clinic.id, role).await;
        store.close().await;
        (clinic.id, key)
    }

    /// A new key of an existing clinic.
    pub async fn new_key(&self, store: &SqliteStore, clinic: ClinicId, role: Role) -> String {
        let token = ApiKeyToken::generate();
        store
            .create_api_key(
                clinic,
                NewApiKey {
                    id: token.id,
                    digest: token.digest(),
                    role,
                    label: "test".to_owned(),
                },
            )
            .await
            .expect("key");
        token.reveal()
    }

    /// A second, independent connection to the database file (to read tables directly).
    pub async fn db(&self) -> sqlx::SqlitePool {
        sqlx::SqlitePool::connect(&format!("sqlite://{}", self.db_path.display()))
            .await
            .expect("db opens")
    }

    pub async fn count(&self, table: &str) -> i64 {
        let pool = self.db().await;
        let n: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}")))
            .fetch_one(&pool)
            .await
            .expect("count");
        pool.close().await;
        n
    }

    /// Deletes a patient (no etag) with the first clinic's key; panics if that fails.
    pub async fn delete_patient(&self, name: &str) {
        self.patients()
            .delete_patient(proto::DeletePatientRequest {
                name: name.to_owned(),
                etag: String::new(),
            })
            .await
            .expect("patient deleted");
    }

    pub async fn create_patient(&self, reference: &str) -> proto::Patient {
        self.patients()
            .create_patient(proto::CreatePatientRequest {
                request_id: String::new(),
                patient: Some(proto::Patient {
                    clinic_reference: reference.to_owned(),
                    ..Default::default()
                }),
            })
            .await
            .expect("patient created")
            .into_inner()
    }

    pub async fn create_model(&self, patient: &str, spec: proto::ModelSpec) -> proto::ModelVersion {
        self.models()
            .create_model_version(proto::CreateModelVersionRequest {
                parent: patient.to_owned(),
                request_id: String::new(),
                spec: Some(spec),
                changed_by: "test".to_owned(),
                reason: "integration test".to_owned(),
            })
            .await
            .expect("model created")
            .into_inner()
    }
}

pub fn spec(side: i32, hand_length_m: f64) -> proto::ModelSpec {
    proto::ModelSpec {
        side,
        hand_length_m,
        ..Default::default()
    }
}

pub const RIGHT: i32 = 1;
pub const LEFT: i32 = 2;

/// Asserts the code, that the message names `field`, and the ErrorInfo reason.
#[track_caller]
pub fn assert_error(status: &tonic::Status, code: tonic::Code, field: &str, reason: &str) {
    assert_eq!(status.code(), code, "{status:?}");
    assert!(
        status.message().contains(field),
        "message {:?} should name {field}",
        status.message()
    );
    let details = status.get_error_details();
    let info = details
        .error_info()
        .unwrap_or_else(|| panic!("no ErrorInfo in {status:?}"));
    assert_eq!(info.reason, reason, "{status:?}");
    assert_eq!(info.domain, "handmodel.v1");
}

pub fn jv(joint: i32, value_rad: f64) -> proto::JointValue {
    proto::JointValue { joint, value_rad }
}

/// Proto JointId numbers used in the tests.
pub const INDEX_MCP_FE: i32 = 2;
pub const INDEX_MCP_AA: i32 = 3;
pub const INDEX_PIP: i32 = 4;
pub const INDEX_DIP: i32 = 5;
pub const LITTLE_CMC: i32 = 16;
pub const FINGER_INDEX: i32 = 1;

/// The four service clients of one server, each request passing `auth` (an interceptor that
/// sets the `authorization` metadata).
#[derive(Clone)]
pub struct Clients<I> {
    pub channel: Channel,
    pub auth: I,
}

impl<I: Interceptor + Clone> Clients<I> {
    pub fn patients(&self) -> PatientServiceClient<InterceptedService<Channel, I>> {
        PatientServiceClient::with_interceptor(self.channel.clone(), self.auth.clone())
    }

    pub fn calibration(&self) -> CalibrationServiceClient<InterceptedService<Channel, I>> {
        CalibrationServiceClient::with_interceptor(self.channel.clone(), self.auth.clone())
    }

    pub fn models(&self) -> ModelServiceClient<InterceptedService<Channel, I>> {
        ModelServiceClient::with_interceptor(self.channel.clone(), self.auth.clone())
    }

    pub fn kinematics(&self) -> KinematicsServiceClient<InterceptedService<Channel, I>> {
        KinematicsServiceClient::with_interceptor(self.channel.clone(), self.auth.clone())
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    }

    pub fn clinics(&self) -> ClinicServiceClient<InterceptedService<Channel, I>> {
        ClinicServiceClient::with_interceptor(self.channel.clone(), self.auth.clone())
    }

    pub fn sessions(&self) -> SessionServiceClient<InterceptedService<Channel, I>> {
        SessionServiceClient::with_interceptor(self.channel.clone(), self.auth.clone())
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    }
}

/// Clients of one server under another key.
pub type Caller = Clients<BearerAuth>;

// ---------------------------------------------------------------------------------------------
// Authentication tests: arbitrary `authorization` metadata, keys and clinics.

/// Sets `authorization` to exactly this value on every request (or leaves it out).
#[derive(Clone)]
pub struct Authorization(Option<MetadataValue<Ascii>>);

impl Authorization {
    /// No `authorization` metadata at all.
    pub fn none() -> Authorization {
        Authorization(None)
    }

    /// The metadata value as given (any scheme, any token).
    pub fn raw(value: &str) -> Authorization {
        Authorization(Some(value.parse().expect("header-safe value")))
    }

    /// `Bearer <key>`, as the service expects.
    pub fn bearer(key: &str) -> Authorization {
        Authorization::raw(&format!("Bearer {key}"))
    }
}

impl Interceptor for Authorization {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            req.metadata_mut().insert("authorization", value.clone());
        }
        Ok(req)
    }
}

/// Clients of one server with any `authorization` metadata.
pub type Client = Clients<Authorization>;

/// The key id of a key text (`hm1.<id>.<secret>`).
pub fn key_id(key: &str) -> ApiKeyId {
    ApiKeyToken::parse(key).expect("a key of this service").id
}

/// The secret part of a key text (what must never be shown again).
pub fn key_secret(key: &str) -> &str {
    key.rsplit_once('.').expect("three parts").1
}

impl TestApp {
    /// Clients on this app's connection with exactly this authorization.
    pub fn client(&self, auth: Authorization) -> Client {
        Client {
            channel: self.channel.clone(),
            auth,
        }
    }

    /// Clients on this app's connection under `key`.
    pub fn client_as(&self, key: &str) -> Client {
        self.client(Authorization::bearer(key))
    }

    /// A new HTTP/2 connection to the server (streams held open on it do not share the flow
    /// control window of the app's own connection).
    pub async fn connect(&self) -> Channel {
        Channel::from_shared(format!("http://{}", self.addr))
            .expect("uri")
            .connect()
            .await
            .expect("connects")
    }

    /// The method and resource of the first clinic's latest audit row.
    pub async fn last_audit(&self) -> (String, String) {
        let clinic = self.clinic_of(&self.key).await;
        let store = self.store().await;
        let rows = store.list_audit(Some(clinic), 0, 10_000).await.expect("audit trail");
        store.close().await;
        let last = rows.last().expect("an audit row");
        (last.method.clone(), last.resource.clone())
    }

    /// The clinic a key belongs to.
    pub async fn clinic_of(&self, key: &str) -> ClinicId {
        let store = self.store().await;
        let record = store
            .find_api_key(key_id(key))
            .await
            .expect("lookup")
            .expect("the key exists");
        store.close().await;
        record.clinic
    }

    /// Rows of the tables a write can touch: patients, model_versions, idempotency_keys,
    /// audit_log, recordings, sessions, session_chunks.
    pub async fn counts(&self) -> [i64; 7] {
        [
            self.count("patients").await,
            self.count("model_versions").await,
            self.count("idempotency_keys").await,
            self.count("audit_log").await,
            self.count("recordings").await,
            self.count("sessions").await,
            self.count("session_chunks").await,
        ]
    }

    /// Runs `handmodel admin --database <this app's file> <args>` (while the server runs).
    pub async fn admin(&self, args: &[&str]) -> std::process::Output {
        let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_handmodel"));
        command
            .arg("admin")
            .arg("--database")
            .arg(&self.db_path)
            .args(args)
            .env_remove("HANDMODEL_DATABASE");
        tokio::task::spawn_blocking(move || command.output().expect("the binary runs"))
            .await
            .expect("joins")
    }
}

/// Asserts the code and the ErrorInfo reason (for errors that name no field).
#[track_caller]
pub fn assert_reason(status: &tonic::Status, code: tonic::Code, reason: &str) {
    assert_eq!(status.code(), code, "{status:?}");
    let details = status.get_error_details();
    let info = details
        .error_info()
        .unwrap_or_else(|| panic!("no ErrorInfo in {status:?}"));
    assert_eq!(info.reason, reason, "{status:?}");
    assert_eq!(info.domain, "handmodel.v1");
}

/// The ErrorInfo reason of a status ("" without one).
pub fn reason_of(status: &tonic::Status) -> String {
    status
        .get_error_details()
        .error_info()
        .map(|i| i.reason.clone())
        .unwrap_or_default()
}

// ---------------------------------------------------------------------------------------------
// Calibration recordings: synthetic recordings (`handmodel::calibration::synth`) as uploads.

/// Samples per chunk of [`orientation_upload`] and [`raw_upload`].
pub const CHUNK_SAMPLES: usize = 500;

pub fn quaternion_to_proto(q: &UnitQuaternion<f64>) -> proto::Quaternion {
    proto::Quaternion {
        w: q.w,
        x: q.i,
        y: q.j,
        z: q.k,
    }
}

pub fn vector_to_proto(v: &Vector3<f64>) -> proto::Vector3 {
    proto::Vector3 { x: v.x, y: v.y, z: v.z }
}

/// The header of a recording of `joint` of the `side` hand of `parent` ("patients/{id}"), without
/// mountings or Madgwick settings.
pub fn recording_header(parent: &str, joint: i32, side: i32) -> proto::RecordingHeader {
    proto::RecordingHeader {
        parent: parent.to_owned(),
        request_id: String::new(),
        joint,
        side,
        proximal_mounting: None,
        distal_mounting: None,
        raw: None,
    }
}

/// The samples of an orientation recording in chunks of `chunk` samples (sequence 0, 1, ...).
pub fn orientation_chunks(rec: &OrientationRecording, chunk: usize) -> Vec<proto::SampleChunk> {
    let samples: Vec<proto::OrientationSample> = rec
        .timestamps_s
        .iter()
        .zip(&rec.proximal)
        .zip(&rec.distal)
        .map(|((&t_s, p), d)| proto::OrientationSample {
            t_s,
            proximal: Some(quaternion_to_proto(p)),
            distal: Some(quaternion_to_proto(d)),
        })
        .collect();
    samples
        .chunks(chunk)
        .enumerate()
        .map(|(i, c)| proto::SampleChunk {
            sequence: i as u32,
            orientations: c.to_vec(),
            raw: Vec::new(),
        })
        .collect()
}

fn imu_sample(s: &RawSamples, i: usize) -> proto::ImuSample {
    proto::ImuSample {
        gyro_rad_s: Some(vector_to_proto(&s.gyro_rad_s[i])),
        accel_m_s2: Some(vector_to_proto(&s.accel_m_s2[i])),
        mag: s.mag.as_ref().map(|m| vector_to_proto(&m[i])),
    }
}

/// The samples of a raw recording in chunks of `chunk` samples (sequence 0, 1, ...).
pub fn raw_chunks(rec: &RawRecording, chunk: usize) -> Vec<proto::SampleChunk> {
    let samples: Vec<proto::RawSample> = (0..rec.timestamps_s.len())
        .map(|i| proto::RawSample {
            t_s: rec.timestamps_s[i],
            proximal: Some(imu_sample(&rec.proximal, i)),
            distal: Some(imu_sample(&rec.distal, i)),
        })
        .collect();
    samples
        .chunks(chunk)
        .enumerate()
        .map(|(i, c)| proto::SampleChunk {
            sequence: i as u32,
            orientations: Vec::new(),
            raw: c.to_vec(),
        })
        .collect()
}

/// The upload stream's messages: the header, then the chunks.
pub fn upload_messages(
    header: proto::RecordingHeader,
    chunks: Vec<proto::SampleChunk>,
) -> Vec<proto::UploadRecordingRequest> {
    use proto::upload_recording_request::Part;
    std::iter::once(Part::Header(header))
        .chain(chunks.into_iter().map(Part::Chunk))
        .map(|part| proto::UploadRecordingRequest { part: Some(part) })
        .collect()
}

/// An orientation recording as an upload (header with the recording's mountings, chunks of
/// [`CHUNK_SAMPLES`]).
pub fn orientation_upload(
    parent: &str,
    joint: i32,
    side: i32,
    rec: &OrientationRecording,
) -> Vec<proto::UploadRecordingRequest> {
    let mut header = recording_header(parent, joint, side);
    header.proximal_mounting = rec.proximal_mounting.as_ref().map(quaternion_to_proto);
    header.distal_mounting = rec.distal_mounting.as_ref().map(quaternion_to_proto);
    upload_messages(header, orientation_chunks(rec, CHUNK_SAMPLES))
}

/// A raw recording as an upload (header with the mountings and Madgwick settings, chunks of
/// [`CHUNK_SAMPLES`]).
pub fn raw_upload(parent: &str, joint: i32, side: i32, rec: &RawRecording) -> Vec<proto::UploadRecordingRequest> {
    let mut header = recording_header(parent, joint, side);
    header.proximal_mounting = rec.proximal_mounting.as_ref().map(quaternion_to_proto);
    header.distal_mounting = rec.distal_mounting.as_ref().map(quaternion_to_proto);
    header.raw = Some(proto::MadgwickSettings {
        sample_rate_hz: rec.sample_rate_hz,
        gain: rec.madgwick_gain,
    });
    upload_messages(header, raw_chunks(rec, CHUNK_SAMPLES))
}

/// The PIP axis Zhu et al. identified (seed 002), (0.998, 0.024, 0.061) normalised, proximal
/// segment frame.
pub fn pip_axis() -> nalgebra::Unit<Vector3<f64>> {
    nalgebra::Unit::new_normalize(Vector3::new(0.998, 0.024, 0.061))
}

/// A synthetic orientation recording of a clear hinge motion about [`pip_axis`]: 1,000 samples at
/// 100 Hz, 1 s static start, 60 deg range, 1 deg noise (synth's defaults).
pub fn hinge_recording(seed: u64) -> OrientationRecording {
    handmodel::calibration::synth::orientation_recording(&handmodel::calibration::synth::SynthOptions::new(
        seed,
        pip_axis(),
    ))
}

// ---------------------------------------------------------------------------------------------
// The database on disk

/// The file's bytes and its WAL's (when there is one).
pub fn database_bytes(db: &std::path::Path) -> Vec<u8> {
    let mut bytes = std::fs::read(db).expect("database file");
    let mut wal = db.as_os_str().to_owned();
    wal.push("-wal");
    if let Ok(more) = std::fs::read(wal) {
        bytes.extend(more);
    }
    bytes
}

pub fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

// ---------------------------------------------------------------------------------------------
// Therapy sessions

/// Proto `SampleKind` numbers.
pub const KIND_COORDINATES: i32 = 1;
pub const KIND_JOINT_ANGLES: i32 = 2;
pub const KIND_FINGERTIPS: i32 = 3;
/// Proto `SessionState` numbers.
pub const STATE_OPEN: i32 = 1;
pub const STATE_CLOSED: i32 = 2;
/// Joint angles per sample.
pub const JOINTS: usize = 24;

/// A StartSession request of `kind` on the latest right-hand version of `parent` (CIRCULAR,
/// started now, no request id).
pub fn start_request(parent: &str, kind: i32) -> proto::StartSessionRequest {
    proto::StartSessionRequest {
        parent: parent.to_owned(),
        side: RIGHT,
        exercise: "fist-open".to_owned(),
        sample_kind: kind,
        ..Default::default()
    }
}

pub fn session_chunk(session: &str, seq: u64, t_s: Vec<f64>, values: Vec<f64>) -> proto::SessionChunk {
    proto::SessionChunk {
        session: session.to_owned(),
        seq,
        t_s,
        values,
    }
}

/// `n` samples of all 24 joint angles from `t0` on, about 100 Hz (with a little jitter so that the
/// times use every bit), each joint moving slowly between 20 % and 80 % of its anatomical range.
pub fn joint_angle_samples(t0: f64, n: usize) -> (Vec<f64>, Vec<f64>) {
    let model = handmodel::kinematics::HandModel::default_median_male();
    let anatomical = model.limits().anatomical;
    let mut t = Vec::with_capacity(n);
    let mut values = Vec::with_capacity(n * JOINTS);
    for i in 0..n {
        let ti = t0 + 0.01 * i as f64 + 1e-7 * ((i * 7919) % 13) as f64;
        t.push(ti);
        for (j, (lo, hi)) in anatomical.iter().enumerate() {
            let phase = (0.7 * ti + 0.3 * j as f64).sin();
            values.push(lo + (hi - lo) * (0.5 + 0.3 * phase));
        }
    }
    (t, values)
}

/// Chunks `seq_from..` of `session`, each `per_chunk` joint-angle samples of
/// [`joint_angle_samples`] continuing the times (chunk k starts at `k * per_chunk * 0.01` s).
pub fn joint_angle_chunks(session: &str, seqs: std::ops::Range<u64>, per_chunk: usize) -> Vec<proto::SessionChunk> {
    seqs.map(|seq| {
        let (t, values) = joint_angle_samples(seq as f64 * per_chunk as f64 * 0.01, per_chunk);
        session_chunk(session, seq, t, values)
    })
    .collect()
}

/// Sends `chunks` on one RecordSamples stream (all of them at once, ahead of the acks) and reads
/// the acks to the stream's end: the acks, and the status that ended the stream if not OK (also
/// when the call itself was refused).
pub async fn record_as<I: Interceptor + Clone>(
    c: &Clients<I>,
    chunks: Vec<proto::SessionChunk>,
) -> (Vec<proto::ChunkAck>, Option<tonic::Status>) {
    let mut stream = match c.sessions().record_samples(tokio_stream::iter(chunks)).await {
        Ok(r) => r.into_inner(),
        Err(status) => return (Vec::new(), Some(status)),
    };
    let mut acks = Vec::new();
    loop {
        match stream.message().await {
            Ok(Some(ack)) => acks.push(ack),
            Ok(None) => return (acks, None),
            Err(status) => return (acks, Some(status)),
        }
    }
}

/// Reads a session's stored chunks from `from_seq` on.
pub async fn samples_as<I: Interceptor + Clone>(
    c: &Clients<I>,
    name: &str,
    from_seq: u64,
) -> Result<Vec<proto::SessionSamples>, tonic::Status> {
    let mut stream = c
        .sessions()
        .stream_session_samples(proto::StreamSessionSamplesRequest {
            name: name.to_owned(),
            from_seq,
        })
        .await?
        .into_inner();
    let mut out = Vec::new();
    while let Some(m) = stream.message().await? {
        out.push(m);
    }
    Ok(out)
}

/// The bits of each value (NaN payloads and -0.0 included), to compare bit for bit.
pub fn bits(values: &[f64]) -> Vec<u64> {
    values.iter().map(|v| v.to_bits()).collect()
}

impl TestApp {
    pub async fn start_session(&self, request: proto::StartSessionRequest) -> proto::Session {
        self.sessions()
            .start_session(request)
            .await
            .expect("session started")
            .into_inner()
    }

    pub async fn get_session(&self, name: &str) -> proto::Session {
        self.sessions()
            .get_session(proto::GetSessionRequest { name: name.to_owned() })
            .await
            .expect("session read")
            .into_inner()
    }

    /// [`record_as`] with the first clinic's key.
    pub async fn record(&self, chunks: Vec<proto::SessionChunk>) -> (Vec<proto::ChunkAck>, Option<tonic::Status>) {
        record_as(&self.as_key(&self.key), chunks).await
    }

    /// [`samples_as`] with the first clinic's key.
    pub async fn samples(&self, name: &str, from_seq: u64) -> Result<Vec<proto::SessionSamples>, tonic::Status> {
        samples_as(&self.as_key(&self.key), name, from_seq).await
    }
}

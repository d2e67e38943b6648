//! Clinics, API keys and the rules of the authentication layer, end to end: tenancy (another
//! clinic's ids are NOT_FOUND exactly like missing ones), credentials, read-only keys, open
//! health and reflection, per-clinic request ids and page tokens, the audit trail and the admin
//! CLI, the per-key rate limit, the per-clinic stream cap and deadlines.

use std::collections::BTreeSet;
use std::sync::LazyLock;
use std::time::Duration;

use handmodel::api::methods::{Access, METHODS};
use handmodel::calibration::identify::OrientationRecording;
use handmodel::domain::{ApiKeyToken, ClinicId, Role};
use handmodel::proto::{self, model_ref::Source, pose_input::Angles};
use handmodel::store::TenancyRepository;
use tonic::Code;
use tonic_types::StatusExt;
use uuid::Uuid;

use super::helpers::*;

// ---------------------------------------------------------------------------------------------
// Requests

/// What a call names: a patient, one of its (right-hand) model versions, the patient's etag, one
/// of its recordings and one of its (joint-angle) sessions.
#[derive(Debug, Clone)]
struct Names {
    patient: String,
    version: String,
    etag: String,
    recording: String,
    session: String,
}

impl Names {
    /// The recording and the session are names under the patient that name nothing until
    /// [`Names::with_recording`] and [`Names::with_session`].
    fn of(patient: &proto::Patient, version: &proto::ModelVersion) -> Names {
        Names {
            patient: patient.name.clone(),
            version: version.name.clone(),
            etag: patient.etag.clone(),
            recording: format!("{}/recordings/{}", patient.name, Uuid::new_v4()),
            session: format!("{}/sessions/{}", patient.name, Uuid::new_v4()),
        }
    }

    fn with_recording(self, recording: &proto::Recording) -> Names {
        Names {
            recording: recording.name.clone(),
            ..self
        }
    }

    fn with_session(self, session: &proto::Session) -> Names {
        Names {
            session: session.name.clone(),
            ..self
        }
    }

    /// Ids nobody has.
    fn nonexistent() -> Names {
        let patient = format!("patients/{}", Uuid::new_v4());
        Names {
            version: format!("{patient}/models/1"),
            recording: format!("{patient}/recordings/{}", Uuid::new_v4()),
            session: format!("{patient}/sessions/{}", Uuid::new_v4()),
            patient,
            etag: "0".to_owned(),
        }
    }

    fn patient_id(&self) -> &str {
        self.patient.trim_start_matches("patients/")
    }
}

/// How a kinematics call names its model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ModelBy {
    Version,
    Latest,
}

fn version_ref(name: &str) -> Option<proto::ModelRef> {
    Some(proto::ModelRef {
        source: Some(Source::Version(name.to_owned())),
    })
}

fn model_ref(names: &Names, by: ModelBy) -> Option<proto::ModelRef> {
    match by {
        ModelBy::Version => version_ref(&names.version),
        ModelBy::Latest => Some(proto::ModelRef {
            source: Some(Source::Latest(proto::LatestModel {
                patient: names.patient.clone(),
                side: RIGHT,
            })),
        }),
    }
}

fn centre_pose() -> proto::PoseInput {
    proto::PoseInput {
        angles: Some(Angles::Q(proto::Coordinates { values: vec![] })),
    }
}

fn ik_problem(x: f64, y: f64, z: f64) -> proto::IkProblem {
    proto::IkProblem {
        targets: vec![proto::IkTarget {
            finger: FINGER_INDEX,
            position: Some(proto::Vector3 { x, y, z }),
            orientation: None,
        }],
        seed: vec![],
    }
}

fn create_patient_request(reference: &str, request_id: &str) -> proto::CreatePatientRequest {
    proto::CreatePatientRequest {
        request_id: request_id.to_owned(),
        patient: Some(proto::Patient {
            clinic_reference: reference.to_owned(),
            ..Default::default()
        }),
    }
}

fn create_model_request(parent: &str, request_id: &str) -> proto::CreateModelVersionRequest {
    proto::CreateModelVersionRequest {
        parent: parent.to_owned(),
        request_id: request_id.to_owned(),
        spec: Some(spec(RIGHT, 0.185)),
        changed_by: "auth test".to_owned(),
        reason: "auth test".to_owned(),
    }
}

fn list_patients_request(page_size: i32, page_token: &str) -> proto::ListPatientsRequest {
    proto::ListPatientsRequest {
        page_size,
        page_token: page_token.to_owned(),
    }
}

/// A clear hinge motion of the right index PIP (synthetic, made once for all tests).
static HINGE: LazyLock<OrientationRecording> = LazyLock::new(|| hinge_recording(2));

/// The upload of [`HINGE`] as the right index PIP of `parent`, with `request_id`.
fn hinge_upload(parent: &str, request_id: &str) -> Vec<proto::UploadRecordingRequest> {
    let mut header = recording_header(parent, INDEX_PIP, RIGHT);
    header.request_id = request_id.to_owned();
    upload_messages(header, orientation_chunks(&HINGE, CHUNK_SAMPLES))
}

/// A StartSession request for a joint-angle session of `parent`, on its named version or on
/// its latest right-hand one.
fn start_session_request(names: &Names, by: ModelBy, request_id: &str) -> proto::StartSessionRequest {
    proto::StartSessionRequest {
        request_id: request_id.to_owned(),
        model_version: match by {
            ModelBy::Version => names.version.clone(),
            ModelBy::Latest => String::new(),
        },
        ..start_request(&names.patient, KIND_JOINT_ANGLES)
    }
}

/// The first chunk of a joint-angle session: always the same, so that calling it again is a
/// resend.
fn first_chunk(session: &str) -> proto::SessionChunk {
    joint_angle_chunks(session, 0..1, 10).remove(0)
}

/// A progress query of the patient's right hand.
fn progress_request(names: &Names) -> proto::GetProgressRequest {
    proto::GetProgressRequest {
        parent: names.patient.clone(),
        side: RIGHT,
        ..Default::default()
    }
}

async fn start_session_as(c: &Client, names: &Names) -> proto::Session {
    c.sessions()
        .start_session(start_session_request(names, ModelBy::Latest, ""))
        .await
        .expect("session started")
        .into_inner()
}

async fn upload_hinge_as(c: &Client, parent: &str) -> proto::Recording {
    c.calibration()
        .upload_recording(tokio_stream::iter(hinge_upload(parent, "")))
        .await
        .expect("recording uploaded")
        .into_inner()
}

/// Reads a server stream to its end; the first error is the call's.
async fn drain<T>(mut stream: tonic::Streaming<T>) -> Result<usize, tonic::Status> {
    let mut messages = 0;
    while stream.message().await?.is_some() {
        messages += 1;
    }
    Ok(messages)
}

/// Calls the RPC `method` (its name in `METHODS`) with a valid request about `names`; streams are
/// read to their end. Every method of the table has a request here, so a new RPC fails the tests
/// that walk the table until it gets one.
async fn invoke(c: &Client, method: &str, names: &Names, by: ModelBy) -> Result<(), tonic::Status> {
    let model = model_ref(names, by);
    match method {
        "CreatePatient" => c
            .patients()
            .create_patient(create_patient_request("AUTH-0001", &Uuid::new_v4().to_string()))
            .await
            .map(drop),
        "GetPatient" => c
            .patients()
            .get_patient(proto::GetPatientRequest {
                name: names.patient.clone(),
            })
            .await
            .map(drop),
        "ListPatients" => c
            .patients()
            .list_patients(list_patients_request(10, ""))
            .await
            .map(drop),
        "UpdatePatient" => c
            .patients()
            .update_patient(proto::UpdatePatientRequest {
                patient: Some(proto::Patient {
                    name: names.patient.clone(),
                    clinic_reference: "AUTH-0002".to_owned(),
                    etag: names.etag.clone(),
                    ..Default::default()
                }),
                update_mask: Some(prost_types::FieldMask {
                    paths: vec!["clinic_reference".to_owned()],
                }),
            })
            .await
            .map(drop),
        "DeletePatient" => c
            .patients()
            .delete_patient(proto::DeletePatientRequest {
                name: names.patient.clone(),
                etag: String::new(),
            })
            .await
            .map(drop),
        "CreateModelVersion" => c
            .models()
            .create_model_version(create_model_request(&names.patient, &Uuid::new_v4().to_string()))
            .await
            .map(drop),
        "GetModelVersion" => c
            .models()
            .get_model_version(proto::GetModelVersionRequest {
                name: names.version.clone(),
            })
            .await
            .map(drop),
        "GetLatestModelVersion" => c
            .models()
            .get_latest_model_version(proto::GetLatestModelVersionRequest {
                parent: names.patient.clone(),
                side: RIGHT,
            })
            .await
            .map(drop),
        "ListModelVersions" => c
            .models()
            .list_model_versions(proto::ListModelVersionsRequest {
                parent: names.patient.clone(),
                side: 0,
                page_size: 10,
                page_token: String::new(),
            })
            .await
            .map(drop),
        "ExportUrdf" => c
            .models()
            .export_urdf(proto::ExportUrdfRequest {
                name: names.version.clone(),
                modality: 0,
            })
            .await
            .map(drop),
        "ForwardKinematics" => c
            .kinematics()
            .forward_kinematics(proto::ForwardKinematicsRequest {
                model,
                modality: 0,
                input: Some(centre_pose()),
                clamp: false,
                include_joint_frames: false,
                include_joint_angles: false,
            })
            .await
            .map(drop),
        "InverseKinematics" => c
            .kinematics()
            .inverse_kinematics(proto::InverseKinematicsRequest {
                model,
                modality: 0,
                problem: Some(ik_problem(0.06, -0.12, 0.02)),
                options: None,
            })
            .await
            .map(drop),
        "BatchForwardKinematics" => {
            let stream = c
                .kinematics()
                .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
                    model,
                    modality: 0,
                    inputs: vec![centre_pose(); 3],
                    clamp: false,
                    include_joint_frames: false,
                    include_joint_angles: false,
                })
                .await?
                .into_inner();
            drain(stream).await.map(drop)
        }
        "BatchInverseKinematics" => {
            let stream = c
                .kinematics()
                .batch_inverse_kinematics(proto::BatchInverseKinematicsRequest {
                    model,
                    modality: 0,
                    problems: vec![ik_problem(0.06, -0.12, 0.02); 2],
                    options: None,
                })
                .await?
                .into_inner();
            drain(stream).await.map(drop)
        }
        "Workspace" => {
            let stream = c
                .kinematics()
                .workspace(proto::WorkspaceRequest {
                    model,
                    modality: 0,
                    finger: FINGER_INDEX,
                    joint: 0,
                    // 5 deg: a few hundred samples.
                    step_rad: 5f64.to_radians(),
                    voxel_edge_m: 0.0,
                })
                .await?
                .into_inner();
            drain(stream).await.map(drop)
        }
        "StreamKinematics" => {
            use proto::stream_kinematics_request::Message;
            let messages = vec![
                proto::StreamKinematicsRequest {
                    message: Some(Message::Start(proto::StreamKinematicsStart {
                        model,
                        input: proto::StreamInput::JointAngles as i32,
                        include_tips: true,
                        ..Default::default()
                    })),
                },
                proto::StreamKinematicsRequest {
                    message: Some(Message::Frame(proto::StreamFrame {
                        seq: 0,
                        device_time_s: 0.0,
                        input: Some(proto::stream_frame::Input::JointAngles(proto::JointAngleFrame {
                            values_rad: vec![0.0; 24],
                        })),
                    })),
                },
            ];
            let stream = c
                .kinematics()
                .stream_kinematics(tokio_stream::iter(messages))
                .await?
                .into_inner();
            drain(stream).await.map(drop)
        }
        "UploadRecording" => c
            .calibration()
            .upload_recording(tokio_stream::iter(hinge_upload(
                &names.patient,
                &Uuid::new_v4().to_string(),
            )))
            .await
            .map(drop),
        "GetRecording" => c
            .calibration()
            .get_recording(proto::GetRecordingRequest {
                name: names.recording.clone(),
            })
            .await
            .map(drop),
        "ListRecordings" => c
            .calibration()
            .list_recordings(proto::ListRecordingsRequest {
                parent: names.patient.clone(),
                page_size: 10,
                page_token: String::new(),
            })
            .await
            .map(drop),
        "DeleteRecording" => c
            .calibration()
            .delete_recording(proto::DeleteRecordingRequest {
                name: names.recording.clone(),
            })
            .await
            .map(drop),
        "IdentifyAxis" => c
            .calibration()
            .identify_axis(proto::IdentifyAxisRequest {
                name: names.recording.clone(),
                options: None,
            })
            .await
            .map(drop),
        // On the latest right-hand version.
        "ApplyCalibration" => c
            .calibration()
            .apply_calibration(proto::ApplyCalibrationRequest {
                recording: names.recording.clone(),
                base_version: String::new(),
                options: None,
                request_id: Uuid::new_v4().to_string(),
                changed_by: "auth test".to_owned(),
                accept_poor: false,
                accept_implausible: false,
            })
            .await
            .map(drop),
        "StartSession" => c
            .sessions()
            .start_session(start_session_request(names, by, &Uuid::new_v4().to_string()))
            .await
            .map(drop),
        "RecordSamples" => {
            let (_, end) = record_as(c, vec![first_chunk(&names.session)]).await;
            end.map_or(Ok(()), Err)
        }
        "CloseSession" => c
            .sessions()
            .close_session(proto::CloseSessionRequest {
                name: names.session.clone(),
            })
            .await
            .map(drop),
        "GetCaller" => c.clinics().get_caller(proto::GetCallerRequest {}).await.map(drop),
        "DeleteSession" => c
            .sessions()
            .delete_session(proto::DeleteSessionRequest {
                name: names.session.clone(),
            })
            .await
            .map(drop),
        "GetSession" => c
            .sessions()
            .get_session(proto::GetSessionRequest {
                name: names.session.clone(),
            })
            .await
            .map(drop),
        "ListSessions" => c
            .sessions()
            .list_sessions(proto::ListSessionsRequest {
                parent: names.patient.clone(),
                page_size: 10,
                ..Default::default()
            })
            .await
            .map(drop),
        "StreamSessionSamples" => samples_as(c, &names.session, 0).await.map(drop),
        "GetProgress" => c.sessions().get_progress(progress_request(names)).await.map(drop),
        "RenderProgressChart" => c
            .sessions()
            .render_progress_chart(proto::RenderProgressChartRequest {
                query: Some(progress_request(names)),
                width: 0,
                height: 0,
            })
            .await
            .map(drop),
        "RenderProgressReport" => c
            .sessions()
            .render_progress_report(proto::RenderProgressReportRequest {
                query: Some(progress_request(names)),
            })
            .await
            .map(drop),
        other => panic!("no request for {other}: add one to `invoke`"),
    }
}

fn is_kinematics(method: &handmodel::api::methods::Method) -> bool {
    method.path.starts_with("/handmodel.v1.KinematicsService/")
}

/// The ways a method can name its model (kinematics and StartSession: by version and by latest).
fn ways(method: &handmodel::api::methods::Method) -> &'static [ModelBy] {
    if is_kinematics(method) || method.name == "StartSession" {
        &[ModelBy::Version, ModelBy::Latest]
    } else {
        &[ModelBy::Version]
    }
}

async fn create_patient_as(c: &Client, reference: &str) -> proto::Patient {
    c.patients()
        .create_patient(create_patient_request(reference, ""))
        .await
        .expect("patient created")
        .into_inner()
}

async fn create_model_as(c: &Client, patient: &str) -> proto::ModelVersion {
    c.models()
        .create_model_version(create_model_request(patient, ""))
        .await
        .expect("model created")
        .into_inner()
}

async fn get_patient_as(c: &Client, name: &str) -> Result<proto::Patient, tonic::Status> {
    c.patients()
        .get_patient(proto::GetPatientRequest { name: name.to_owned() })
        .await
        .map(tonic::Response::into_inner)
}

// ---------------------------------------------------------------------------------------------
// Tenancy

/// `bytes` with every `from` replaced by `to` (same length).
fn replace_bytes(bytes: &[u8], from: &str, to: &str) -> Vec<u8> {
    assert_eq!(from.len(), to.len());
    let (from, to) = (from.as_bytes(), to.as_bytes());
    let mut out = bytes.to_vec();
    let mut i = 0;
    while i + from.len() <= out.len() {
        if &out[i..i + from.len()] == from {
            out[i..i + from.len()].copy_from_slice(to);
            i += from.len();
        } else {
            i += 1;
        }
    }
    out
}

/// Every RPC that names a patient or a model version, called by `other` with `owned`'s ids,
/// answers exactly what it answers for ids nobody has: NOT_FOUND, the same reason, the same
/// details, the same message but for the id.
async fn walk_as_another_clinic(other: &Client, owned: &Names) {
    let mut walked = BTreeSet::new();
    for method in METHODS {
        // These name no patient (ListPatients is checked on its own, GetCaller answers only what
        // the caller's own key is).
        if matches!(method.name, "CreatePatient" | "ListPatients" | "GetCaller") {
            continue;
        }
        for &by in ways(method) {
            let theirs = invoke(other, method.name, owned, by)
                .await
                .expect_err(&format!("{} ({by:?}) of another clinic's patient", method.name));
            let missing = Names::nonexistent();
            let nobodys = invoke(other, method.name, &missing, by)
                .await
                .expect_err(&format!("{} ({by:?}) of a nonexistent patient", method.name));
            let what = format!("{} ({by:?}): {theirs:?} vs {nobodys:?}", method.name);
            assert_eq!(theirs.code(), Code::NotFound, "{what}");
            assert_eq!(nobodys.code(), Code::NotFound, "{what}");
            assert_eq!(reason_of(&theirs), "PATIENT_NOT_FOUND", "{what}");
            assert_eq!(reason_of(&theirs), reason_of(&nobodys), "{what}");
            assert_eq!(
                replace_bytes(theirs.details(), owned.patient_id(), missing.patient_id()),
                nobodys.details(),
                "{what}: the details differ only by the id"
            );
            assert_eq!(
                theirs.message().replace(owned.patient_id(), missing.patient_id()),
                nobodys.message(),
                "{what}"
            );
            walked.insert(method.name);
        }
    }
    for expected in [
        "GetPatient",
        "UpdatePatient",
        "DeletePatient",
        "CreateModelVersion",
        "GetModelVersion",
        "GetLatestModelVersion",
        "ListModelVersions",
        "ExportUrdf",
        "ForwardKinematics",
        "InverseKinematics",
        "BatchForwardKinematics",
        "BatchInverseKinematics",
        "Workspace",
        "StreamKinematics",
        "UploadRecording",
        "GetRecording",
        "ListRecordings",
        "DeleteRecording",
        "IdentifyAxis",
        "ApplyCalibration",
        "StartSession",
        "RecordSamples",
        "CloseSession",
        "GetSession",
        "ListSessions",
        "StreamSessionSamples",
        "GetProgress",
        "RenderProgressChart",
        "RenderProgressReport",
        "DeleteSession",
    ] {
        assert!(walked.contains(expected), "{expected} was not walked");
    }
}

#[tokio::test]
async fn another_clinics_ids_are_not_found_exactly_like_missing_ones() {
    let app = TestApp::spawn().await;
    let a = app.client_as(&app.key);
    let patient = app.create_patient("A-0001").await;
    let version = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let recording = upload_hinge_as(&a, &patient.name).await;
    let owned = Names::of(&patient, &version).with_recording(&recording);
    let session = start_session_as(&a, &owned).await;
    let owned = owned.with_session(&session);
    invoke(&a, "RecordSamples", &owned, ModelBy::Version)
        .await
        .expect("A's own first chunk");
    let (_, b_key) = app.new_clinic("Clinic B", Role::ReadWrite).await;
    let b = app.client_as(&b_key);
    let before = app.counts().await;

    // Cold: A's model is in no cache.
    walk_as_another_clinic(&b, &owned).await;
    assert_eq!(app.counts().await, before, "B's refused writes left no trace");
    // Warm: A has just used its model and its recording every way, so the model cache holds it.
    for by in [ModelBy::Version, ModelBy::Latest] {
        invoke(&a, "ForwardKinematics", &owned, by).await.expect("A's own FK");
        invoke(&a, "BatchInverseKinematics", &owned, by)
            .await
            .expect("A's own batch IK");
    }
    invoke(&a, "ExportUrdf", &owned, ModelBy::Version)
        .await
        .expect("A's own URDF");
    for method in [
        "GetRecording",
        "ListRecordings",
        "IdentifyAxis",
        "ApplyCalibration",
        "GetSession",
        "ListSessions",
        "StreamSessionSamples",
        "RecordSamples",
        "CloseSession",
        "GetProgress",
        "RenderProgressChart",
        "RenderProgressReport",
    ] {
        invoke(&a, method, &owned, ModelBy::Version)
            .await
            .unwrap_or_else(|e| panic!("A's own {method}: {e:?}"));
    }
    for by in [ModelBy::Version, ModelBy::Latest] {
        invoke(&a, "StartSession", &owned, by).await.expect("A's own session");
    }
    // A's calibration made version 2 (and its audit row and request id), A closed its session
    // and started two more.
    let before = app.counts().await;
    walk_as_another_clinic(&b, &owned).await;

    // The same through the plain Bearer clients (`as_key`).
    let b_plain = app.as_key(&b_key);
    let e = b_plain
        .patients()
        .get_patient(proto::GetPatientRequest {
            name: patient.name.clone(),
        })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
    let e = b_plain
        .models()
        .get_model_version(proto::GetModelVersionRequest {
            name: version.name.clone(),
        })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
    let e = b_plain
        .kinematics()
        .forward_kinematics(proto::ForwardKinematicsRequest {
            model: version_ref(&version.name),
            modality: 0,
            input: Some(centre_pose()),
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: false,
        })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");

    let b_list = b
        .patients()
        .list_patients(list_patients_request(1000, ""))
        .await
        .unwrap()
        .into_inner();
    assert!(b_list.patients.is_empty(), "{:?}", b_list.patients);
    assert!(b_list.next_page_token.is_empty());

    // Nothing of A's changed, and B's refused writes left no trace.
    assert_eq!(app.counts().await, before);
    assert_eq!(get_patient_as(&a, &patient.name).await.unwrap(), patient);
    let v = a
        .models()
        .get_model_version(proto::GetModelVersionRequest {
            name: version.name.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(v, version);
    let a_list = a
        .patients()
        .list_patients(list_patients_request(1000, ""))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a_list.patients, vec![patient]);
}

// ---------------------------------------------------------------------------------------------
// Credentials

#[tokio::test]
async fn bad_or_revoked_credentials_are_unauthenticated_and_store_nothing() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("A-0001").await;
    let version = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let names = Names::of(&patient, &version);
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let revoked = app.new_key(&store, clinic, Role::ReadWrite).await;
    // The key works until it is revoked.
    get_patient_as(&app.client_as(&revoked), &patient.name)
        .await
        .expect("a fresh key works");
    store.revoke_api_key(key_id(&revoked)).await.expect("revoked");
    store.close().await;

    let key = app.key.clone();
    let (head, _) = key.rsplit_once('.').unwrap();
    let other_secret = ApiKeyToken::generate().reveal();
    let cases = [
        ("no authorization metadata", Authorization::none()),
        ("Basic scheme", Authorization::raw("Basic dXNlcjpwYXNzd29yZA==")),
        (
            "Token scheme with a valid key",
            Authorization::raw(&format!("Token {key}")),
        ),
        ("a valid key without a scheme", Authorization::raw(&key)),
        ("Bearer without a token", Authorization::raw("Bearer ")),
        ("not a key", Authorization::bearer("not-a-key")),
        (
            "a key of another format",
            Authorization::bearer(&key.replacen("hm1", "hm2", 1)),
        ),
        ("a truncated secret", Authorization::bearer(&key[..key.len() - 1])),
        ("an extra part", Authorization::bearer(&format!("{key}.x"))),
        (
            "an unknown key id",
            Authorization::bearer(&ApiKeyToken::generate().reveal()),
        ),
        (
            "the right key id with a wrong secret",
            Authorization::bearer(&format!("{head}.{}", key_secret(&other_secret))),
        ),
        ("a revoked key", Authorization::bearer(&revoked)),
    ];
    let before = app.counts().await;
    for (case, auth) in cases {
        let c = app.client(auth);
        for method in [
            "GetPatient",
            "ListPatients",
            "Workspace",
            "CreatePatient",
            "UpdatePatient",
            "DeletePatient",
            "UploadRecording",
            "IdentifyAxis",
            "StartSession",
            "RecordSamples",
            "StreamSessionSamples",
        ] {
            let e = invoke(&c, method, &names, ModelBy::Version)
                .await
                .expect_err(&format!("{case}: {method} must be refused"));
            assert_eq!(e.code(), Code::Unauthenticated, "{case}: {method}: {e:?}");
            assert_reason(&e, Code::Unauthenticated, "UNAUTHENTICATED");
        }
    }
    assert_eq!(app.counts().await, before, "refused calls store nothing");
    assert_eq!(
        get_patient_as(&app.client_as(&app.key), &patient.name).await.unwrap(),
        patient
    );
    // The clinic's other key is untouched by the revocation.
    let listed = app
        .client_as(&app.key)
        .patients()
        .list_patients(list_patients_request(10, ""))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.patients.len(), 1);
}

/// GetCaller tells a key's own clinic, id and role and the server's configured limits; it needs a
/// valid key like every handmodel call, and stores nothing.
#[tokio::test]
async fn get_caller_answers_the_keys_clinic_id_role_and_the_servers_limits() {
    let app = TestApp::spawn_with(|c| {
        c.rate_limit_per_key = 50;
        c.rate_limit_burst = 70;
        c.max_batch = 1234;
        c.max_streams_per_clinic = 3;
        c.max_progress_sessions = 99;
        c.request_timeout_s = 42;
    })
    .await;
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let read_only = app.new_key(&store, clinic, Role::ReadOnly).await;
    store.close().await;
    let (other_clinic, other_key) = app.new_clinic("Clinic South", Role::ReadWrite).await;
    let before = app.counts().await;
    let ask = |key: &str| {
        let mut c = app.client_as(key).clinics();
        async move {
            c.get_caller(proto::GetCallerRequest {})
                .await
                .map(tonic::Response::into_inner)
        }
    };

    let me = ask(&app.key).await.expect("read-write key");
    assert_eq!(me.clinic_id, clinic.to_string());
    assert_eq!(me.key_id, key_id(&app.key).to_string());
    assert_eq!(me.role, proto::KeyRole::ReadWrite as i32);
    let limits = me.limits.expect("limits");
    assert_eq!(
        (limits.rate_limit_per_s, limits.rate_limit_burst, limits.max_batch),
        (50, 70, 1234)
    );
    assert_eq!(
        (
            limits.max_streams_per_clinic,
            limits.max_progress_sessions,
            limits.request_timeout_s
        ),
        (3, 99, 42)
    );
    assert_eq!(limits.max_message_bytes, 16 << 20);
    assert_eq!(
        (
            limits.max_samples_per_chunk,
            limits.max_recording_samples,
            limits.stream_idle_timeout_s
        ),
        (10_000, 200_000, 60)
    );

    let ro = ask(&read_only).await.expect("read-only keys may ask");
    assert_eq!(
        (ro.clinic_id.as_str(), ro.role),
        (me.clinic_id.as_str(), proto::KeyRole::ReadOnly as i32)
    );
    assert_eq!(ro.key_id, key_id(&read_only).to_string());
    let other = ask(&other_key).await.expect("another clinic's key");
    assert_eq!(other.clinic_id, other_clinic.to_string());
    assert_ne!(other.clinic_id, me.clinic_id);

    for auth in [Authorization::none(), Authorization::bearer(&format!("{}x", app.key))] {
        let e = app
            .client(auth)
            .clinics()
            .get_caller(proto::GetCallerRequest {})
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    }
    assert_eq!(app.counts().await, before, "GetCaller stores nothing");
}

#[tokio::test]
async fn a_read_only_key_may_call_every_read_and_no_write() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("A-0001").await;
    let version = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let names = Names::of(&patient, &version);
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let read_only = app.new_key(&store, clinic, Role::ReadOnly).await;
    store.close().await;
    let rw = app.client_as(&app.key);
    let recording = upload_hinge_as(&rw, &patient.name).await;
    let names = names.with_recording(&recording);
    let session = start_session_as(&rw, &names).await;
    let names = names.with_session(&session);
    let c = app.client_as(&read_only);
    let before = app.counts().await;

    let (mut writes, mut reads) = (BTreeSet::new(), BTreeSet::new());
    for method in METHODS {
        for &by in ways(method) {
            let result = invoke(&c, method.name, &names, by).await;
            match method.access {
                Access::Write => {
                    let e = result.expect_err(&format!("{} with a read-only key", method.name));
                    assert_reason(&e, Code::PermissionDenied, "READ_ONLY_KEY");
                    let details = e.get_error_details();
                    let info = details.error_info().unwrap();
                    assert_eq!(
                        info.metadata.get("method").map(String::as_str),
                        Some(method.name),
                        "{e:?}"
                    );
                    writes.insert(method.name);
                }
                Access::Read => {
                    result.unwrap_or_else(|e| panic!("{} ({by:?}) with a read-only key: {e:?}", method.name));
                    reads.insert(method.name);
                }
            }
        }
    }
    let expected_writes = BTreeSet::from([
        "CreatePatient",
        "UpdatePatient",
        "DeletePatient",
        "CreateModelVersion",
        "UploadRecording",
        "DeleteRecording",
        "ApplyCalibration",
        "StartSession",
        "RecordSamples",
        "CloseSession",
        "DeleteSession",
    ]);
    assert_eq!(writes, expected_writes);
    assert_eq!(reads.len() + writes.len(), METHODS.len());
    assert_eq!(app.counts().await, before, "refused writes store nothing");
    assert_eq!(get_patient_as(&c, &patient.name).await.unwrap(), patient);

    // The same requests with the clinic's read-write key are fine: only the role stopped them.
    let mut names = names;
    for method in [
        "CreatePatient",
        "UpdatePatient",
        "CreateModelVersion",
        "UploadRecording",
        "ApplyCalibration",
        "DeleteRecording",
        "StartSession",
        "RecordSamples",
        "CloseSession",
        "DeleteSession",
        "DeletePatient",
    ] {
        invoke(&rw, method, &names, ModelBy::Version)
            .await
            .unwrap_or_else(|e| panic!("{method} with the read-write key: {e:?}"));
        if method == "UpdatePatient" {
            names.etag = get_patient_as(&rw, &names.patient).await.unwrap().etag;
        }
    }
    let [patients, versions, _, audit, recordings, sessions, chunks] = app.counts().await;
    assert_eq!(
        (patients, versions, audit, recordings, sessions, chunks),
        (
            before[0],
            before[1] + 2 - 3,
            before[3] + 11,
            before[4] - 1,
            before[5] - 1,
            before[6]
        ),
        "one patient created, the other deleted with its 3 versions (one calibrated), its \
         recordings (one uploaded, one deleted before) and its 2 sessions (one started; the \
         other, with one chunk recorded and closed, deleted before)"
    );
}

// ---------------------------------------------------------------------------------------------
// Health and reflection

#[tokio::test]
async fn health_and_reflection_need_no_key() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    let app = TestApp::spawn().await;
    // A plain channel: no authorization metadata at all.
    let mut health = HealthClient::new(app.channel.clone());
    for service in ["", "handmodel.v1.PatientService", "handmodel.v1.KinematicsService"] {
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.to_owned(),
            })
            .await
            .unwrap_or_else(|e| panic!("health of {service:?} without a key: {e:?}"))
            .into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "{service}");
    }
    // Even a bad key does not matter there.
    let bad =
        tonic::service::interceptor::InterceptedService::new(app.channel.clone(), Authorization::bearer("not-a-key"));
    let r = HealthClient::new(bad)
        .check(tonic_health::pb::HealthCheckRequest { service: String::new() })
        .await
        .expect("health with a bad key")
        .into_inner();
    assert_eq!(r.status, ServingStatus::Serving as i32);

    // Reflection v1 and v1alpha list the services without a key.
    {
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let req = tonic_reflection::pb::v1::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut stream = ServerReflectionClient::new(app.channel.clone())
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .expect("reflection v1 without a key")
            .into_inner();
        let response = stream.message().await.unwrap().expect("an answer");
        let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
            panic!("unexpected reflection answer {response:?}");
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for s in [
            "handmodel.v1.PatientService",
            "handmodel.v1.ModelService",
            "handmodel.v1.KinematicsService",
            "grpc.health.v1.Health",
        ] {
            assert!(names.iter().any(|n| n == s), "{s} not in {names:?}");
        }
    }
    {
        use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
        let req = tonic_reflection::pb::v1alpha::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut stream = ServerReflectionClient::new(app.channel.clone())
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .expect("reflection v1alpha without a key")
            .into_inner();
        let response = stream.message().await.unwrap().expect("an answer");
        let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
            panic!("unexpected reflection answer {response:?}");
        };
        assert!(
            list.service.iter().any(|s| s.name == "handmodel.v1.PatientService"),
            "{list:?}"
        );
    }
    // The handmodel services on the same keyless channel are closed.
    let e = app
        .client(Authorization::none())
        .patients()
        .list_patients(list_patients_request(10, ""))
        .await
        .unwrap_err();
    assert_reason(&e, Code::Unauthenticated, "UNAUTHENTICATED");
}

// ---------------------------------------------------------------------------------------------
// Request ids and page tokens

#[tokio::test]
async fn request_ids_are_per_clinic() {
    let app = TestApp::spawn().await;
    let a = app.client_as(&app.key);
    let (_, b_key) = app.new_clinic("Clinic B", Role::ReadWrite).await;
    let b = app.client_as(&b_key);
    let request_id = Uuid::new_v4().to_string();
    let create = |c: &Client, reference: &'static str| {
        let c = c.clone();
        let request_id = request_id.clone();
        async move {
            c.patients()
                .create_patient(create_patient_request(reference, &request_id))
                .await
                .expect("created")
                .into_inner()
        }
    };
    let a_first = create(&a, "A-0001").await;
    let b_first = create(&b, "B-0001").await;
    assert_ne!(
        a_first.name, b_first.name,
        "the same request id of two clinics is two requests"
    );
    assert_eq!(b_first.clinic_reference, "B-0001");
    let a_retry = create(&a, "A-0001").await;
    assert_eq!(a_retry, a_first, "A's retry returns A's first patient");
    let b_retry = create(&b, "B-0001").await;
    assert_eq!(b_retry, b_first);
    assert_eq!(app.count("patients").await, 2);
    // Each sees only its own.
    let e = get_patient_as(&b, &a_first.name).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
    assert_eq!(get_patient_as(&a, &a_first.name).await.unwrap(), a_first);

    // Model versions too: one request id, a version of each clinic's own patient.
    let model_request_id = Uuid::new_v4().to_string();
    let a_version = a
        .models()
        .create_model_version(create_model_request(&a_first.name, &model_request_id))
        .await
        .unwrap()
        .into_inner();
    let b_version = b
        .models()
        .create_model_version(create_model_request(&b_first.name, &model_request_id))
        .await
        .expect("B's version with the request id A used")
        .into_inner();
    assert_eq!(a_version.name, format!("{}/models/1", a_first.name));
    assert_eq!(b_version.name, format!("{}/models/1", b_first.name));
    let a_again = a
        .models()
        .create_model_version(create_model_request(&a_first.name, &model_request_id))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(a_again, a_version);
    assert_eq!(app.count("model_versions").await, 2);
}

#[tokio::test]
async fn page_tokens_are_bound_to_the_clinic() {
    let app = TestApp::spawn().await;
    let a = app.client_as(&app.key);
    let (_, b_key) = app.new_clinic("Clinic B", Role::ReadWrite).await;
    let b = app.client_as(&b_key);
    let mut a_patients = Vec::new();
    for i in 0..3 {
        a_patients.push(create_patient_as(&a, &format!("A-{i}")).await);
    }
    create_patient_as(&b, "B-0").await;
    let page = a
        .patients()
        .list_patients(list_patients_request(2, ""))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(page.patients.len(), 2);
    assert!(!page.next_page_token.is_empty());
    let e = b
        .patients()
        .list_patients(list_patients_request(2, &page.next_page_token))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    // A's token still works for A.
    let rest = a
        .patients()
        .list_patients(list_patients_request(2, &page.next_page_token))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rest.patients, vec![a_patients[2].clone()]);

    // Model version lists too.
    let p = &a_patients[0];
    for _ in 0..2 {
        create_model_as(&a, &p.name).await;
    }
    let list = |c: &Client, parent: &str, token: &str| {
        let c = c.clone();
        let req = proto::ListModelVersionsRequest {
            parent: parent.to_owned(),
            side: 0,
            page_size: 1,
            page_token: token.to_owned(),
        };
        async move {
            c.models()
                .list_model_versions(req)
                .await
                .map(tonic::Response::into_inner)
        }
    };
    let first = list(&a, &p.name, "").await.unwrap();
    assert!(!first.next_page_token.is_empty());
    let e = list(&b, &p.name, &first.next_page_token).await.unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    let b_patient = create_patient_as(&b, "B-1").await;
    let e = list(&b, &b_patient.name, &first.next_page_token).await.unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    let second = list(&a, &p.name, &first.next_page_token).await.unwrap();
    assert_eq!(second.versions.len(), 1);
    assert_eq!(second.versions[0].version, 1);
}

// ---------------------------------------------------------------------------------------------
// Audit trail and the admin CLI

fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[track_caller]
fn assert_success(o: &std::process::Output) {
    assert!(
        o.status.success(),
        "status {:?}\nstdout {}\nstderr {}",
        o.status,
        stdout(o),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_write_leaves_exactly_one_audit_row() {
    let app = TestApp::spawn().await;
    let a = app.client_as(&app.key);
    let clinic = app.clinic_of(&app.key).await;
    let (b_clinic, b_key) = app.new_clinic("Clinic B", Role::ReadWrite).await;
    let b = app.client_as(&b_key);
    let store = app.store().await;
    let read_only = app.new_key(&store, clinic, Role::ReadOnly).await;

    let create_id = Uuid::new_v4();
    let patient = a
        .patients()
        .create_patient(create_patient_request("A-0001", &create_id.to_string()))
        .await
        .unwrap()
        .into_inner();
    let resource = patient.name.clone();
    // Reads and refused writes leave no row.
    get_patient_as(&a, &patient.name).await.unwrap();
    let e = a
        .patients()
        .create_patient(create_patient_request("John Smith", ""))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = app
        .client_as(&read_only)
        .patients()
        .create_patient(create_patient_request("A-0002", ""))
        .await
        .unwrap_err();
    assert_reason(&e, Code::PermissionDenied, "READ_ONLY_KEY");
    let e = app
        .client(Authorization::none())
        .patients()
        .create_patient(create_patient_request("A-0003", ""))
        .await
        .unwrap_err();
    assert_reason(&e, Code::Unauthenticated, "UNAUTHENTICATED");
    let e = b
        .patients()
        .delete_patient(proto::DeletePatientRequest {
            name: patient.name.clone(),
            etag: String::new(),
        })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");

    let update = |etag: &str| proto::UpdatePatientRequest {
        patient: Some(proto::Patient {
            name: patient.name.clone(),
            clinic_reference: "A-0001b".to_owned(),
            etag: etag.to_owned(),
            ..Default::default()
        }),
        update_mask: Some(prost_types::FieldMask {
            paths: vec!["clinic_reference".to_owned()],
        }),
    };
    let e = a.patients().update_patient(update("41")).await.unwrap_err();
    assert_reason(&e, Code::Aborted, "ETAG_MISMATCH");
    a.patients().update_patient(update(&patient.etag)).await.unwrap();

    let model_id = Uuid::new_v4();
    let version = a
        .models()
        .create_model_version(create_model_request(&patient.name, &model_id.to_string()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(version.name, format!("{resource}/models/1"));
    a.patients()
        .delete_patient(proto::DeletePatientRequest {
            name: patient.name.clone(),
            etag: String::new(),
        })
        .await
        .unwrap();

    let rows = store.list_audit(Some(clinic), 0, 100).await.unwrap();
    let key = key_id(&app.key);
    let got: Vec<(&str, &str, Option<Uuid>)> = rows
        .iter()
        .map(|r| (r.method.as_str(), r.resource.as_str(), r.request_id))
        .collect();
    let version_resource = format!("{resource}/models/1");
    assert_eq!(
        got,
        vec![
            ("CreatePatient", resource.as_str(), Some(create_id)),
            ("UpdatePatient", resource.as_str(), None),
            ("CreateModelVersion", version_resource.as_str(), Some(model_id)),
            ("DeletePatient", resource.as_str(), None),
        ]
    );
    for r in &rows {
        assert_eq!((r.clinic, r.key), (clinic, key), "{r:?}");
        assert!(r.at > 0, "{r:?}");
    }
    assert!(rows.windows(2).all(|w| w[0].seq < w[1].seq && w[0].at <= w[1].at));
    assert!(store.list_audit(Some(b_clinic), 0, 100).await.unwrap().is_empty());
    assert_eq!(store.list_audit(None, 0, 100).await.unwrap(), rows);
    assert_eq!(
        store.list_audit(Some(clinic), rows[1].seq, 100).await.unwrap(),
        rows[2..]
    );
    store.close().await;

    // The CLI prints the same trail (while the server runs).
    let out = app.admin(&["audit"]).await;
    assert_success(&out);
    let text = stdout(&out);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    for (line, (method, resource, request_id)) in lines.iter().zip(&got) {
        assert!(line.contains(method), "{line}");
        assert!(line.contains(resource), "{line}");
        assert!(line.contains(&key.to_string()), "{line}");
        assert!(line.contains(&clinic.to_string()), "{line}");
        if let Some(id) = request_id {
            assert!(line.contains(&id.to_string()), "{line}");
        }
    }
    let out = app.admin(&["audit", "--clinic", &b_clinic.to_string()]).await;
    assert_success(&out);
    assert_eq!(stdout(&out), "", "clinic B wrote nothing");
    let out = app.admin(&["audit", "--after", &rows[2].seq.to_string()]).await;
    assert_success(&out);
    assert_eq!(stdout(&out).lines().count(), 1);
    assert!(stdout(&out).contains("DeletePatient"));
}

/// The key an `admin create-key` printed (its last line).
fn printed_key(out: &std::process::Output) -> String {
    let text = stdout(out);
    let key = text.lines().last().expect("output").trim().to_owned();
    assert!(key.starts_with("hm1."), "{text}");
    key
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_cli_manages_clinics_and_keys_of_a_running_server() {
    let app = TestApp::spawn().await;

    let out = app.admin(&["create-clinic", "Clinic North"]).await;
    assert_success(&out);
    let clinic = ClinicId::from_uuid(Uuid::try_parse(stdout(&out).trim()).expect("prints the clinic id"));
    let out = app.admin(&["list-clinics"]).await;
    assert_success(&out);
    assert!(stdout(&out).contains(&clinic.to_string()), "{}", stdout(&out));
    assert!(stdout(&out).contains("Clinic North"));

    let clinic_arg = clinic.to_string();
    let out = app
        .admin(&["create-key", "--clinic", &clinic_arg, "--role", "read-only"])
        .await;
    assert_success(&out);
    assert!(stdout(&out).contains("read_only"), "{}", stdout(&out));
    let read_only = printed_key(&out);
    let out = app.admin(&["create-key", "--clinic", &clinic_arg]).await;
    assert_success(&out);
    assert!(stdout(&out).contains("read_write"), "{}", stdout(&out));
    let read_write = printed_key(&out);
    assert_eq!(app.clinic_of(&read_only).await, clinic);

    // The printed keys work against the running server, with their roles.
    let ro = app.client_as(&read_only);
    let rw = app.client_as(&read_write);
    let listed = ro
        .patients()
        .list_patients(list_patients_request(10, ""))
        .await
        .expect("the new read-only key reads")
        .into_inner();
    assert!(listed.patients.is_empty(), "a new clinic has no patients");
    let e = ro
        .patients()
        .create_patient(create_patient_request("N-0001", ""))
        .await
        .unwrap_err();
    assert_reason(&e, Code::PermissionDenied, "READ_ONLY_KEY");
    let patient = create_patient_as(&rw, "N-0001").await;
    assert_eq!(get_patient_as(&ro, &patient.name).await.unwrap(), patient);
    let e = get_patient_as(&app.client_as(&app.key), &patient.name)
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");

    // list-keys names every key and never shows a secret.
    let out = app.admin(&["list-keys"]).await;
    assert_success(&out);
    let text = stdout(&out);
    assert_eq!(text.lines().count(), 3, "{text}");
    for key in [&app.key, &read_only, &read_write] {
        assert!(text.contains(&key_id(key).to_string()), "{text}");
        assert!(!text.contains(key_secret(key)), "list-keys shows a secret: {text}");
        assert!(!text.contains(key.as_str()));
    }
    let out = app.admin(&["list-keys", "--clinic", &clinic_arg]).await;
    assert_success(&out);
    let text = stdout(&out);
    assert_eq!(text.lines().count(), 2, "{text}");
    assert!(!text.contains(&key_id(&app.key).to_string()));
    assert_eq!(text.matches("active").count(), 2, "{text}");

    // revoke-key takes the key id as the key shows it (simple form); the key stops working.
    let simple_id = read_only.split('.').nth(1).unwrap().to_owned();
    let out = app.admin(&["revoke-key", &simple_id]).await;
    assert_success(&out);
    assert!(stdout(&out).contains("revoked"), "{}", stdout(&out));
    assert!(!stdout(&out).contains(key_secret(&read_only)));
    let e = ro
        .patients()
        .list_patients(list_patients_request(10, ""))
        .await
        .unwrap_err();
    assert_reason(&e, Code::Unauthenticated, "UNAUTHENTICATED");
    get_patient_as(&rw, &patient.name)
        .await
        .expect("the clinic's other key still works");
    let out = app.admin(&["list-keys", "--clinic", &clinic_arg]).await;
    assert_success(&out);
    let text = stdout(&out);
    let line = text
        .lines()
        .find(|l| l.contains(&key_id(&read_only).to_string()))
        .expect("the revoked key is listed");
    assert!(line.contains("revoked"), "{line}");

    // Operator mistakes fail without changing anything.
    let keys_before = app.count("api_keys").await;
    let out = app
        .admin(&["create-key", "--clinic", &Uuid::new_v4().to_string()])
        .await;
    assert!(!out.status.success(), "a key of a nonexistent clinic");
    let out = app.admin(&["create-key", "--clinic", "north"]).await;
    assert!(!out.status.success(), "a clinic id that is no UUID");
    let out = app.admin(&["revoke-key", &Uuid::new_v4().to_string()]).await;
    assert!(!out.status.success(), "revoking a nonexistent key");
    assert_eq!(app.count("api_keys").await, keys_before);
}

// ---------------------------------------------------------------------------------------------
// Rate limit

fn rate_limited_delay(e: &tonic::Status) -> Duration {
    assert_reason(e, Code::ResourceExhausted, "RATE_LIMITED");
    let details = e.get_error_details();
    let retry = details.retry_info().unwrap_or_else(|| panic!("no RetryInfo in {e:?}"));
    let delay = retry.retry_delay.expect("RetryInfo has a delay");
    assert!(delay > Duration::ZERO, "{e:?}");
    delay
}

#[tokio::test]
async fn the_rate_limit_is_per_key() {
    // 1/s refills slowly enough that a loaded machine (slow calls, slow key setup) still sees
    // the first key over its rate; the burst of 5 is what the calls below use up.
    let app = TestApp::spawn_with(|c| {
        c.rate_limit_per_key = 1;
        c.rate_limit_burst = 5;
    })
    .await;
    let a = app.client_as(&app.key);
    let (mut ok, mut limited, mut delay) = (0, 0, Duration::ZERO);
    for _ in 0..20 {
        match a.patients().list_patients(list_patients_request(10, "")).await {
            Ok(_) => ok += 1,
            Err(e) => {
                delay = delay.max(rate_limited_delay(&e));
                limited += 1;
            }
        }
    }
    assert!(ok >= 5, "the burst passes: {ok} ok, {limited} limited");
    assert!(limited >= 1, "20 quick calls exceed 1/s with a burst of 5: {ok} ok");
    assert_eq!(ok + limited, 20);
    assert!(delay <= Duration::from_secs(1), "one call's worth at 1/s: {delay:?}");

    // Another key of the same clinic has its own full burst.
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let second = app.new_key(&store, clinic, Role::ReadWrite).await;
    store.close().await;
    let c = app.client_as(&second);
    for i in 0..5 {
        c.patients()
            .list_patients(list_patients_request(10, ""))
            .await
            .unwrap_or_else(|e| panic!("call {i} of the second key: {e:?}"));
    }
    // The first key is still over its rate, with a RetryInfo delay to wait (a token it regained
    // while the second key was set up is used up first: at most one per second went by).
    let mut refused = None;
    for _ in 0..5 {
        if let Err(e) = a.patients().list_patients(list_patients_request(10, "")).await {
            refused = Some(e);
            break;
        }
    }
    let e = refused.expect("the first key over its rate again after at most a few calls");
    let wait = rate_limited_delay(&e);
    // After the advertised delay the first key may call again.
    tokio::time::sleep(wait + Duration::from_millis(50)).await;
    a.patients()
        .list_patients(list_patients_request(10, ""))
        .await
        .expect("a call after RetryInfo's delay");
}

// ---------------------------------------------------------------------------------------------
// Streams per clinic

/// IK problems whose targets the index tip reaches from the model's centre pose (cheap to solve).
async fn reachable_problems(c: &Client, version: &str, n: usize) -> Vec<proto::IkProblem> {
    let fk = c
        .kinematics()
        .forward_kinematics(proto::ForwardKinematicsRequest {
            model: version_ref(version),
            modality: 0,
            input: Some(centre_pose()),
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: false,
        })
        .await
        .unwrap()
        .into_inner();
    let tip = fk.tips[0].pose.as_ref().unwrap().position.unwrap();
    vec![ik_problem(tip.x, tip.y, tip.z); n]
}

async fn batch_ik(
    c: &Client,
    version: &str,
    problems: Vec<proto::IkProblem>,
) -> Result<tonic::Streaming<proto::BatchInverseKinematicsResponse>, tonic::Status> {
    c.kinematics()
        .batch_inverse_kinematics(proto::BatchInverseKinematicsRequest {
            model: version_ref(version),
            modality: 0,
            problems,
            options: None,
        })
        .await
        .map(tonic::Response::into_inner)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_are_capped_per_clinic() {
    let app = TestApp::spawn_with(|c| c.max_streams_per_clinic = 1).await;
    let a = app.client_as(&app.key);
    let patient = app.create_patient("A-0001").await;
    let version = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let names = Names::of(&patient, &version);
    let (_, b_key) = app.new_clinic("Clinic B", Role::ReadWrite).await;
    let b = app.client_as(&b_key);
    let b_patient = create_patient_as(&b, "B-0001").await;
    let b_version = create_model_as(&b, &b_patient.name).await;
    let b_names = Names::of(&b_patient, &b_version);
    let small = reachable_problems(&a, &version.name, 10).await;

    // A big batch on its own connection, read one message and then held: its producer blocks
    // on the full channel and keeps the clinic's only slot.
    let holder = Client {
        channel: app.connect().await,
        auth: Authorization::bearer(&app.key),
    };
    let problems = reachable_problems(&a, &version.name, 50_000).await;
    let mut held = batch_ik(&holder, &version.name, problems)
        .await
        .expect("the first stream");
    let first = held.message().await.unwrap().expect("a first chunk");
    assert_eq!(first.offset, 0);

    for method in [
        "BatchForwardKinematics",
        "BatchInverseKinematics",
        "Workspace",
        "StreamKinematics",
        "UploadRecording",
    ] {
        let e = invoke(&a, method, &names, ModelBy::Version)
            .await
            .expect_err(&format!("a second stream ({method}) of the clinic"));
        assert_reason(&e, Code::ResourceExhausted, "TOO_MANY_STREAMS");
    }
    // Unary calls of the clinic are not streams; another clinic streams as usual.
    invoke(&a, "ForwardKinematics", &names, ModelBy::Version)
        .await
        .expect("a unary call while the stream is held");
    for method in [
        "BatchForwardKinematics",
        "BatchInverseKinematics",
        "Workspace",
        "StreamKinematics",
        "UploadRecording",
    ] {
        invoke(&b, method, &b_names, ModelBy::Version)
            .await
            .unwrap_or_else(|e| panic!("clinic B's {method}: {e:?}"));
    }

    // Dropping the held stream frees the slot once the server's producer notices.
    drop(held);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    let answers = loop {
        match batch_ik(&a, &version.name, small.clone()).await {
            Ok(stream) => break drain(stream).await.expect("the new stream completes"),
            Err(e) if reason_of(&e) == "TOO_MANY_STREAMS" => {
                assert!(tokio::time::Instant::now() < deadline, "the slot was never freed");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(e) => panic!("unexpected {e:?}"),
        }
    };
    assert_eq!(answers, 1, "10 problems are one chunk");
}

// ---------------------------------------------------------------------------------------------
// Deadlines

/// Problems just out of the index tip's reach: each one runs the solver's whole iteration budget
/// (about a millisecond in a debug build, so a 1000-answer chunk takes about a second).
fn slow_problems(n: usize) -> Vec<proto::IkProblem> {
    (0..n)
        .map(|i| ik_problem(0.06, -0.12 - 0.00001 * (i % 1000) as f64, 0.02))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_stream_ends_with_deadline_exceeded_at_the_clients_deadline() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("A-0001").await;
    let version = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let n = 10_000;
    let mut req = tonic::Request::new(proto::BatchInverseKinematicsRequest {
        model: version_ref(&version.name),
        modality: 0,
        problems: slow_problems(n),
        options: None,
    });
    // The deadline as metadata: validation (tens of ms) ends well before it, the answers (seconds
    // per thousand in a debug build) long after.
    req.metadata_mut().insert("grpc-timeout", "1S".parse().unwrap());
    let mut stream = app
        .client_as(&app.key)
        .kinematics()
        .batch_inverse_kinematics(req)
        .await
        .expect("the stream starts before the deadline")
        .into_inner();
    let mut answers = 0;
    let error = loop {
        match stream.message().await {
            Ok(Some(chunk)) => {
                assert_eq!(chunk.offset as usize, answers);
                answers += chunk.results.len();
            }
            Ok(None) => panic!("the stream completed all {answers} answers despite the deadline"),
            Err(e) => break e,
        }
    };
    assert_reason(&error, Code::DeadlineExceeded, "DEADLINE_EXCEEDED");
    assert!(answers < n, "the stream ended early: {answers} of {n}");
    assert_eq!(answers % 1000, 0, "it ends between chunks: {answers}");

    // The same clinic's next stream starts: the ended one gave its slot back.
    invoke(
        &app.client_as(&app.key),
        "BatchInverseKinematics",
        &Names::of(&patient, &version),
        ModelBy::Version,
    )
    .await
    .expect("a stream after the one that ran out of time");
}

/// Workspace sampling at 0.01 rad (about 270,000 samples) is the expensive unary part of the
/// call: the stream starts only after it.
fn slow_workspace(version: &str) -> proto::WorkspaceRequest {
    proto::WorkspaceRequest {
        model: version_ref(version),
        modality: 0,
        finger: FINGER_INDEX,
        joint: 0,
        step_rad: 0.01,
        voxel_edge_m: 0.0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_servers_request_timeout_bounds_a_call_whatever_the_client_allows() {
    let app = TestApp::spawn_with(|c| c.request_timeout_s = 1).await;
    let patient = app.create_patient("A-0001").await;
    let version = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let kinematics = app.client_as(&app.key).kinematics();
    // No client deadline: the server's own limit ends the call.
    let e = kinematics
        .clone()
        .workspace(slow_workspace(&version.name))
        .await
        .expect_err("sampling takes longer than the server's 1 s");
    assert_reason(&e, Code::DeadlineExceeded, "DEADLINE_EXCEEDED");
    // A client deadline far away does not extend it (the sooner deadline wins).
    let mut req = tonic::Request::new(slow_workspace(&version.name));
    req.metadata_mut().insert("grpc-timeout", "1H".parse().unwrap());
    let e = kinematics
        .clone()
        .workspace(req)
        .await
        .expect_err("the server's 1 s is sooner than the client's hour");
    assert_reason(&e, Code::DeadlineExceeded, "DEADLINE_EXCEEDED");
    // Quick calls are unaffected.
    invoke(
        &app.client_as(&app.key),
        "GetPatient",
        &Names::of(&patient, &version),
        ModelBy::Version,
    )
    .await
    .expect("a quick call under the server's limit");
}

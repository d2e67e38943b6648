//! CalibrationService end to end: recordings uploaded from synthetic motions with a known axis
//! (`handmodel::calibration::synth`), listed, identified and applied to model versions whose
//! kinematics, URDF and provenance then carry the identified axis; refused uploads and unfit
//! recordings, each with its code and reason, storing nothing they should not.

use handmodel::calibration::identify::OrientationRecording;
use handmodel::calibration::synth::{RawOptions, SynthOptions, joint_angles, orientation_recording, raw_recording};
use handmodel::proto::{self, model_ref::Source, pose_input::Angles, upload_recording_request::Part};
use handmodel::store::TenancyRepository;
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use tonic::Code;
use uuid::Uuid;

use super::helpers::*;

const ORIENTATION: i32 = proto::RecordingKind::Orientation as i32;
const RAW: i32 = proto::RecordingKind::Raw as i32;
const FINGER_MIDDLE: i32 = 2;

// ---------------------------------------------------------------------------------------------
// Helpers

fn v3(v: Option<&proto::Vector3>) -> Vector3<f64> {
    let v = v.expect("a vector");
    Vector3::new(v.x, v.y, v.z)
}

fn quat(q: Option<&proto::Quaternion>) -> UnitQuaternion<f64> {
    let q = q.expect("a quaternion");
    UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z))
}

/// Angle between two directions, radians.
fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

fn options(static_s: f64, min_angle_rad: f64, include_trajectory: bool) -> Option<proto::IdentifyOptions> {
    Some(proto::IdentifyOptions {
        static_s,
        min_angle_rad,
        include_trajectory,
        reference_angle_rad: None,
    })
}

async fn identify(
    app: &TestApp,
    name: &str,
    options: Option<proto::IdentifyOptions>,
) -> Result<proto::AxisIdentification, tonic::Status> {
    app.calibration()
        .identify_axis(proto::IdentifyAxisRequest {
            name: name.to_owned(),
            options,
        })
        .await
        .map(tonic::Response::into_inner)
}

fn apply_request(recording: &str, base_version: &str) -> proto::ApplyCalibrationRequest {
    proto::ApplyCalibrationRequest {
        recording: recording.to_owned(),
        base_version: base_version.to_owned(),
        options: None,
        request_id: String::new(),
        changed_by: "calibration test".to_owned(),
        accept_poor: false,
        accept_implausible: false,
    }
}

async fn apply(
    app: &TestApp,
    req: proto::ApplyCalibrationRequest,
) -> Result<proto::ApplyCalibrationResponse, tonic::Status> {
    app.calibration()
        .apply_calibration(req)
        .await
        .map(tonic::Response::into_inner)
}

async fn get_recording(app: &TestApp, name: &str) -> Result<proto::Recording, tonic::Status> {
    app.calibration()
        .get_recording(proto::GetRecordingRequest { name: name.to_owned() })
        .await
        .map(tonic::Response::into_inner)
}

async fn list_recordings(
    app: &TestApp,
    parent: &str,
    page_size: i32,
    page_token: &str,
) -> Result<proto::ListRecordingsResponse, tonic::Status> {
    app.calibration()
        .list_recordings(proto::ListRecordingsRequest {
            parent: parent.to_owned(),
            page_size,
            page_token: page_token.to_owned(),
        })
        .await
        .map(tonic::Response::into_inner)
}

async fn get_version(app: &TestApp, name: &str) -> proto::ModelVersion {
    app.models()
        .get_model_version(proto::GetModelVersionRequest { name: name.to_owned() })
        .await
        .expect("version")
        .into_inner()
}

/// Samples of the static stretch: those within `static_s` of the first timestamp.
fn static_samples(timestamps: &[f64], static_s: f64) -> usize {
    timestamps
        .iter()
        .filter(|&&t| t - timestamps[0] <= static_s + 1e-9)
        .count()
}

/// Forward kinematics of a stored version at full joint angles (others 0), with joint frames.
async fn fk(app: &TestApp, version: &str, values: Vec<proto::JointValue>) -> proto::ForwardKinematicsResponse {
    app.kinematics()
        .forward_kinematics(proto::ForwardKinematicsRequest {
            model: Some(proto::ModelRef {
                source: Some(Source::Version(version.to_owned())),
            }),
            modality: 0,
            input: Some(proto::PoseInput {
                angles: Some(Angles::Joints(proto::JointAngles { values })),
            }),
            clamp: false,
            include_joint_frames: true,
            include_joint_angles: false,
        })
        .await
        .expect("forward kinematics")
        .into_inner()
}

fn tip(r: &proto::ForwardKinematicsResponse, finger: i32) -> (Vector3<f64>, UnitQuaternion<f64>) {
    let t = r.tips.iter().find(|t| t.finger == finger).expect("the finger's tip");
    let pose = t.pose.as_ref().expect("pose");
    (v3(pose.position.as_ref()), quat(pose.orientation.as_ref()))
}

fn joint_centre(r: &proto::ForwardKinematicsResponse, joint: i32) -> Vector3<f64> {
    let f = r
        .joint_frames
        .iter()
        .find(|f| f.joint == joint)
        .expect("the joint's frame");
    v3(f.pose.as_ref().expect("pose").position.as_ref())
}

/// The hand-frame axis about which the index tip turns when only the PIP flexes by `theta`
/// (from the tip orientations of FK at 0 and at `theta`), and the angle turned.
async fn pip_axis_in_hand(app: &TestApp, version: &str, theta: f64) -> (Vector3<f64>, f64) {
    let (_, q0) = tip(&fk(app, version, vec![]).await, FINGER_INDEX);
    let (_, q1) = tip(&fk(app, version, vec![jv(INDEX_PIP, theta)]).await, FINGER_INDEX);
    let turn = q1 * q0.inverse();
    (turn.axis().expect("the tip turns").into_inner(), turn.angle())
}

/// Columns x, y, z of the index PIP's proximal segment frame in the hand frame of `version`
/// (which has no override of the PIP): x = the default axis (from FK), y = along the proximal
/// phalanx, from the MCP's centre to the PIP's, made orthogonal to x; z = x cross y.
async fn pip_segment_frame(app: &TestApp, version: &str) -> Matrix3<f64> {
    let (x, _) = pip_axis_in_hand(app, version, 0.5).await;
    let neutral = fk(app, version, vec![]).await;
    let d = joint_centre(&neutral, INDEX_PIP) - joint_centre(&neutral, INDEX_MCP_FE);
    let y = (d - x * x.dot(&d)).normalize();
    Matrix3::from_columns(&[x, y, x.cross(&y)])
}

/// The `<axis>` of a joint in a URDF export.
fn urdf_axis(robot: &urdf_rs::Robot, joint: &str) -> Vector3<f64> {
    let j = robot
        .joints
        .iter()
        .find(|j| j.name == joint)
        .unwrap_or_else(|| panic!("{joint} in the URDF"));
    Vector3::from(j.axis.xyz.0)
}

async fn export_urdf(app: &TestApp, version: &str) -> urdf_rs::Robot {
    let urdf = app
        .models()
        .export_urdf(proto::ExportUrdfRequest {
            name: version.to_owned(),
            modality: 0,
        })
        .await
        .expect("URDF")
        .into_inner()
        .urdf;
    urdf_rs::read_from_string(&urdf).expect("the export parses")
}

fn synth(seed: u64) -> SynthOptions {
    SynthOptions::new(seed, pip_axis())
}

// ---------------------------------------------------------------------------------------------
// Upload, get, list

#[tokio::test]
async fn uploads_are_stored_listed_newest_first_and_audited() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let other = app.create_patient("P-2").await;
    let clinic = app.clinic_of(&app.key).await;

    let o = synth(11);
    let rec = orientation_recording(&o);
    let request_id = Uuid::new_v4();
    let mut messages = orientation_upload(&patient.name, INDEX_PIP, RIGHT, &rec);
    let Some(Part::Header(h)) = &mut messages[0].part else {
        panic!("the first message is the header")
    };
    h.request_id = request_id.to_string();
    let orientation = app.upload(messages).await.expect("orientation upload");
    let id = orientation
        .name
        .strip_prefix(&format!("{}/recordings/", patient.name))
        .unwrap_or_else(|| panic!("{} names a recording of the patient", orientation.name));
    Uuid::try_parse(id).expect("a recording id is a UUID");
    assert_eq!(orientation.joint, INDEX_PIP);
    assert_eq!(orientation.side, RIGHT);
    assert_eq!(orientation.kind, ORIENTATION);
    assert_eq!(orientation.sample_count, 1000);
    assert!(
        (orientation.duration_s - 9.99).abs() < 1e-9,
        "{}",
        orientation.duration_s
    );
    let identity = quaternion_to_proto(&UnitQuaternion::identity());
    assert_eq!(orientation.proximal_mounting, Some(identity));
    assert_eq!(orientation.distal_mounting, Some(identity));
    assert_eq!(orientation.raw, None);
    assert!(orientation.create_time.is_some());

    let mut mounted = synth(12);
    mounted.proximal_mounting = UnitQuaternion::from_euler_angles(0.3, -0.2, 0.1);
    mounted.samples = 1500;
    let raw_rec = raw_recording(&mounted, &RawOptions::default());
    let raw = app
        .upload(raw_upload(&patient.name, INDEX_DIP, RIGHT, &raw_rec))
        .await
        .expect("raw upload");
    assert_eq!(raw.kind, RAW);
    assert_eq!(raw.joint, INDEX_DIP);
    assert_eq!(raw.sample_count, 1500);
    assert_eq!(
        raw.raw,
        Some(proto::MadgwickSettings {
            sample_rate_hz: 100.0,
            gain: 0.1
        })
    );
    assert!(
        quat(raw.proximal_mounting.as_ref()).angle_to(&mounted.proximal_mounting) < 1e-12,
        "the mounting is kept"
    );
    let left_header = recording_header(&patient.name, INDEX_PIP, LEFT);
    let left = app
        .upload(upload_messages(left_header, orientation_chunks(&rec, 300)))
        .await
        .expect("left upload, chunks of 300, no mountings");
    assert_eq!((left.side, left.proximal_mounting), (LEFT, None));
    assert_eq!(app.count("recordings").await, 3);

    // Get returns what the upload returned.
    for r in [&orientation, &raw, &left] {
        assert_eq!(&get_recording(&app, &r.name).await.unwrap(), r);
    }

    // Newest first, one per page, then the end.
    let all = list_recordings(&app, &patient.name, 0, "").await.unwrap();
    assert_eq!(all.recordings, vec![left.clone(), raw.clone(), orientation.clone()]);
    assert!(all.next_page_token.is_empty());
    let mut token = String::new();
    let mut paged = Vec::new();
    for page in 0..3 {
        let r = list_recordings(&app, &patient.name, 1, &token).await.unwrap();
        assert_eq!(r.recordings.len(), 1, "page {page}");
        paged.extend(r.recordings);
        token = r.next_page_token;
        assert_eq!(token.is_empty(), page == 2, "page {page}");
    }
    assert_eq!(paged, all.recordings);
    let empty = list_recordings(&app, &other.name, 1, "").await.unwrap();
    assert!(empty.recordings.is_empty() && empty.next_page_token.is_empty());

    // Tokens are bound to their list: another patient, another clinic, forged ones are refused.
    let first = list_recordings(&app, &patient.name, 1, "").await.unwrap();
    let e = list_recordings(&app, &other.name, 1, &first.next_page_token)
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    let e = list_recordings(&app, &patient.name, 1, "bm90IGEgdG9rZW4")
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    let (_, b_key) = app.new_clinic("Clinic B", handmodel::domain::Role::ReadWrite).await;
    let b = app.as_key(&b_key);
    let b_patient = b
        .patients()
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: "B-1".to_owned(),
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    let e = b
        .calibration()
        .list_recordings(proto::ListRecordingsRequest {
            parent: b_patient.name.clone(),
            page_size: 1,
            page_token: first.next_page_token.clone(),
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    let e = b
        .calibration()
        .get_recording(proto::GetRecordingRequest {
            name: orientation.name.clone(),
        })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
    let e = list_recordings(&app, &patient.name, 1001, "").await.unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_size", "PAGE_SIZE_INVALID");

    // Bad and missing names.
    let e = get_recording(&app, &format!("{}/recordings/{}", patient.name, Uuid::new_v4()))
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    let e = get_recording(&app, &format!("{}/recordings/{id}", other.name))
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    let e = get_recording(&app, &format!("{}/recordings/1", patient.name))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "name", "INVALID_ID");
    let e = get_recording(&app, &format!("{}/models/1", patient.name))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "name", "INVALID_NAME");

    // One audit row per upload, naming the recording (and the request id when given); the reads
    // and refused calls above left none.
    let store = app.store().await;
    let rows = store.list_audit(Some(clinic), 0, 100).await.unwrap();
    store.close().await;
    let uploads: Vec<(&str, &str, Option<Uuid>)> = rows
        .iter()
        .filter(|r| r.method != "CreatePatient")
        .map(|r| (r.method.as_str(), r.resource.as_str(), r.request_id))
        .collect();
    assert_eq!(
        uploads,
        vec![
            ("UploadRecording", orientation.name.as_str(), Some(request_id)),
            ("UploadRecording", raw.name.as_str(), None),
            ("UploadRecording", left.name.as_str(), None),
        ]
    );
    assert_eq!(rows.len(), 5, "2 patients and 3 uploads: {rows:?}");
}

#[tokio::test]
async fn an_upload_retried_with_its_request_id_returns_the_first_recording() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let other = app.create_patient("P-2").await;
    let request_id = Uuid::new_v4().to_string();
    let upload = |parent: &str, seed: u64| {
        let mut header = recording_header(parent, INDEX_PIP, RIGHT);
        header.request_id = request_id.clone();
        upload_messages(header, orientation_chunks(&hinge_recording(seed), CHUNK_SAMPLES))
    };
    let first = app.upload(upload(&patient.name, 1)).await.unwrap();
    let before = app.counts().await;
    let retry = app.upload(upload(&patient.name, 1)).await.unwrap();
    assert_eq!(retry, first);
    // A retry is the first request again, whatever it now carries.
    let changed = app.upload(upload(&patient.name, 2)).await.unwrap();
    assert_eq!(changed, first);
    assert_eq!(app.counts().await, before, "retries store nothing, audit nothing");
    assert_eq!(app.count("recordings").await, 1);
    // The same request id for another patient is another request: refused.
    let e = app.upload(upload(&other.name, 1)).await.unwrap_err();
    assert_error(&e, Code::AlreadyExists, "request_id", "REQUEST_ID_REUSED");
    // ...and so is a request id of another kind of request.
    let e = app
        .patients()
        .create_patient(proto::CreatePatientRequest {
            request_id: request_id.clone(),
            patient: Some(proto::Patient {
                clinic_reference: "P-3".to_owned(),
                ..Default::default()
            }),
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::AlreadyExists, "request_id", "REQUEST_ID_REUSED");
    assert_eq!(app.counts().await, before);
    let mut header = recording_header(&patient.name, INDEX_PIP, RIGHT);
    header.request_id = "retry-1".to_owned();
    let e = app
        .upload(upload_messages(header, orientation_chunks(&hinge_recording(1), 500)))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "header.request_id", "INVALID_REQUEST_ID");
}

#[tokio::test]
async fn a_deleted_recordings_samples_are_overwritten_on_disk() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let (gone, kept) = (hinge_recording(3), hinge_recording(4));
    let a = app
        .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &gone))
        .await
        .unwrap();
    let b = app
        .upload(orientation_upload(&patient.name, INDEX_DIP, RIGHT, &kept))
        .await
        .unwrap();
    // 64 bytes from the middle of each stored sample blob (different recordings: different bytes).
    let pool = app.db().await;
    let mut markers = Vec::new();
    for name in [&a.name, &b.name] {
        let id = name.rsplit('/').next().unwrap_or_default().to_owned();
        let blob: Vec<u8> = sqlx::query_scalar("SELECT samples FROM recordings WHERE id = ?")
            .bind(id)
            .fetch_one(&pool)
            .await
            .expect("stored samples");
        markers.push(blob[blob.len() / 2..blob.len() / 2 + 64].to_vec());
    }
    pool.close().await;
    let (gone_bytes, kept_bytes) = (&markers[0], &markers[1]);
    assert_ne!(gone_bytes, kept_bytes);
    assert!(
        contains(&database_bytes(&app.db_path), gone_bytes),
        "the scan finds stored samples"
    );
    app.calibration()
        .delete_recording(proto::DeleteRecordingRequest { name: a.name.clone() })
        .await
        .expect("deleted");
    let bytes = database_bytes(&app.db_path);
    assert!(contains(&bytes, kept_bytes), "the other recording is on disk");
    assert!(!contains(&bytes, gone_bytes), "the deleted recording is still on disk");
}

#[tokio::test]
async fn deleted_recordings_are_gone_and_a_deleted_patient_takes_its_recordings() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let other = app.create_patient("P-2").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let rec = hinge_recording(3);
    let a = app
        .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &rec))
        .await
        .unwrap();
    let b = app
        .upload(orientation_upload(&patient.name, INDEX_DIP, RIGHT, &rec))
        .await
        .unwrap();
    let kept = app
        .upload(orientation_upload(&other.name, INDEX_PIP, RIGHT, &rec))
        .await
        .unwrap();
    let audit = app.count("audit_log").await;

    app.calibration()
        .delete_recording(proto::DeleteRecordingRequest { name: a.name.clone() })
        .await
        .expect("deleted");
    assert_eq!(app.count("audit_log").await, audit + 1, "a delete is audited");
    let e = get_recording(&app, &a.name).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    let e = app
        .calibration()
        .delete_recording(proto::DeleteRecordingRequest { name: a.name.clone() })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    let e = identify(&app, &a.name, None).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    let e = apply(&app, apply_request(&a.name, "")).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    let listed = list_recordings(&app, &patient.name, 0, "").await.unwrap();
    assert_eq!(listed.recordings, vec![b.clone()]);
    assert_eq!(
        app.count("audit_log").await,
        audit + 1,
        "refused deletes are not audited"
    );

    // The patient's deletion removes its recordings, not another patient's.
    assert_eq!(app.last_audit().await, ("DeleteRecording".to_owned(), a.name.clone()));
    app.delete_patient(&patient.name).await;
    let pool = app.db().await;
    let of = |p: &proto::Patient| p.name.trim_start_matches("patients/").to_owned();
    let left: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM recordings WHERE patient_id = ?")
        .bind(of(&patient))
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(left, 0, "the deleted patient's recordings are gone");
    pool.close().await;
    assert_eq!(app.count("recordings").await, 1);
    let e = get_recording(&app, &b.name).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
    assert_eq!(get_recording(&app, &kept.name).await.unwrap(), kept);
}

// ---------------------------------------------------------------------------------------------
// Identification

#[tokio::test]
async fn identify_axis_finds_the_synthesised_axis() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let truth = pip_axis();

    // Orientation recordings of three seeds, sigma 1 deg.
    for seed in [21, 22, 23] {
        let o = synth(seed);
        let rec = orientation_recording(&o);
        let stored = app
            .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &rec))
            .await
            .unwrap();
        let before = app.counts().await;
        let id = identify(&app, &stored.name, options(0.0, 0.0, true)).await.unwrap();
        let axis = v3(id.axis.as_ref());
        let error = angle(&axis, &truth).to_degrees();
        println!(
            "orientation seed {seed}: axis ({:.4}, {:.4}, {:.4}), error {error:.3} deg, spread max {:.2} deg, \
             range {:.1}..{:.1} deg, used {}, dropped {}, quality {}",
            axis.x,
            axis.y,
            axis.z,
            id.spread_max_rad.to_degrees(),
            id.angle_min_rad.to_degrees(),
            id.angle_max_rad.to_degrees(),
            id.samples_used,
            id.samples_dropped,
            id.quality
        );
        assert!(error < 2.0, "seed {seed}: axis error {error:.3} deg");
        assert!((axis.norm() - 1.0).abs() < 1e-9);
        assert_eq!(id.recording, stored.name);
        assert_eq!(id.joint, INDEX_PIP);
        assert_eq!(id.gyro, None, "no gyroscope estimate for orientation samples");
        assert!((id.angle_to_default_rad - axis.x.acos()).abs() < 1e-9);
        assert!(
            (id.angle_to_default_rad - truth.x.acos()).abs() < 2f64.to_radians(),
            "{}",
            id.angle_to_default_rad
        );
        assert!(id.spread_rms_rad <= id.spread_max_rad && id.spread_max_rad < 3f64.to_radians());
        assert!(
            (id.angle_max_rad - o.range_rad).abs() < 6f64.to_radians(),
            "{}",
            id.angle_max_rad
        );
        assert!(id.angle_min_rad.abs() < 6f64.to_radians(), "{}", id.angle_min_rad);
        assert_eq!(id.quality, proto::CalibrationQuality::Good as i32);

        // The trajectory: one point per sample after the static stretch (those used and those
        // dropped below min_angle), at the recording's timestamps, following the true angle.
        let n_static = static_samples(&rec.timestamps_s, 1.0);
        assert_eq!(n_static, 101);
        assert_eq!(id.trajectory.len(), (id.samples_used + id.samples_dropped) as usize);
        assert_eq!(id.trajectory.len(), stored.sample_count as usize - n_static);
        let truth_angles = joint_angles(&o);
        let mut ss = 0.0;
        for (k, p) in id.trajectory.iter().enumerate() {
            assert_eq!(p.t_s, rec.timestamps_s[n_static + k]);
            ss += (p.angle_rad - truth_angles[n_static + k]).powi(2);
        }
        let rms = (ss / id.trajectory.len() as f64).sqrt().to_degrees();
        assert!(rms < 2.0, "trajectory rms error {rms:.2} deg");
        // Used samples: those that turned at least min_angle (5 deg).
        assert!(id.samples_dropped > 0 && id.samples_used > 600, "{id:?}");

        // Without include_trajectory: the same answer, no trajectory; nothing stored.
        let plain = identify(&app, &stored.name, None).await.unwrap();
        assert!(plain.trajectory.is_empty());
        assert_eq!(
            proto::AxisIdentification {
                trajectory: vec![],
                ..id.clone()
            },
            plain
        );
        // A larger min_angle uses fewer samples.
        let strict = identify(&app, &stored.name, options(1.0, 0.3, false)).await.unwrap();
        assert!(strict.samples_used < id.samples_used);
        assert_eq!(
            strict.samples_used + strict.samples_dropped,
            id.samples_used + id.samples_dropped
        );
        assert_eq!(app.counts().await, before, "identification stores nothing");
    }

    // A raw recording (gyro + accelerometer through the Madgwick filter, no magnetometer) with
    // a mounted proximal sensor.
    let mut o = synth(24);
    o.samples = 1500;
    o.proximal_mounting = UnitQuaternion::from_euler_angles(0.2, 0.3, -0.4);
    o.distal_mounting = UnitQuaternion::from_euler_angles(-0.1, 0.5, 0.2);
    let rec = raw_recording(&o, &RawOptions::default());
    let stored = app
        .upload(raw_upload(&patient.name, INDEX_PIP, RIGHT, &rec))
        .await
        .unwrap();
    let id = identify(&app, &stored.name, options(0.0, 0.0, true)).await.unwrap();
    let axis = v3(id.axis.as_ref());
    let error = angle(&axis, &truth).to_degrees();
    let gyro = id.gyro.as_ref().expect("a raw recording has a gyroscope estimate");
    let gyro_axis = v3(gyro.axis.as_ref());
    let gyro_error = angle(&gyro_axis, &truth).to_degrees();
    println!(
        "raw: axis ({:.4}, {:.4}, {:.4}), error {error:.3} deg; gyro error {gyro_error:.3} deg, agreement {:.3} deg, \
         residual {:.4} rad/s; quality {}",
        axis.x,
        axis.y,
        axis.z,
        gyro.agreement_rad.to_degrees(),
        gyro.residual_rms_rad_s,
        id.quality
    );
    assert!(error < 2.0, "raw axis error {error:.3} deg");
    assert!(gyro_error < 3.0, "gyro axis error {gyro_error:.3} deg");
    assert!((gyro.agreement_rad - angle(&axis, &gyro_axis)).abs() < 1e-6);
    assert_eq!(
        id.trajectory.len(),
        stored.sample_count as usize - static_samples(&rec.timestamps_s, 1.0)
    );
    // Applied, the version keeps the gyroscope estimate with the rest of the identification.
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let applied = apply(&app, apply_request(&stored.name, "")).await.expect("applied");
    let kept = applied
        .version
        .and_then(|v| v.provenance)
        .and_then(|p| p.calibration)
        .expect("the identification is kept");
    assert_eq!(
        kept,
        proto::AxisIdentification {
            trajectory: Vec::new(),
            ..id.clone()
        },
        "the identification but its trajectory, gyroscope estimate included"
    );
    assert!(kept.gyro.is_some());

    // Leaving the proximal mounting out of the header shifts the axis by the mounting.
    let mut header = recording_header(&patient.name, INDEX_PIP, RIGHT);
    header.raw = Some(proto::MadgwickSettings {
        sample_rate_hz: 100.0,
        gain: 0.0,
    });
    let unmounted = app
        .upload(upload_messages(header, raw_chunks(&rec, CHUNK_SAMPLES)))
        .await
        .unwrap();
    assert_eq!(unmounted.raw.as_ref().map(|r| r.gain), Some(0.1), "gain 0 means 0.1");
    let wrong = identify(&app, &unmounted.name, None).await.unwrap();
    let predicted = o.proximal_mounting.inverse() * truth.into_inner();
    let shift = angle(&v3(wrong.axis.as_ref()), &predicted).to_degrees();
    assert!(
        shift < 3.0,
        "without the mounting the axis is M^-1 a: {shift:.2} deg off"
    );
}

#[tokio::test]
async fn unfit_recordings_are_stored_but_identify_nothing() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;

    let still = {
        let mut rec = hinge_recording(31);
        let (p, d) = (rec.proximal[0], rec.distal[0]);
        rec.proximal.iter_mut().for_each(|q| *q = p);
        rec.distal.iter_mut().for_each(|q| *q = d);
        rec
    };
    let mut small = synth(32);
    small.range_rad = 3f64.to_radians();
    let mut two_axes = synth(33);
    two_axes.second_axis = Some((Vector3::z_axis(), 30f64.to_radians()));
    let mut moving = synth(34);
    moving.static_s = 0.0;
    let mut short = synth(35);
    short.samples = 80;
    let cases: [(&str, OrientationRecording, &str); 5] = [
        ("all samples at one pose", still, "TOO_LITTLE_MOTION"),
        ("3 deg of motion", orientation_recording(&small), "TOO_LITTLE_MOTION"),
        (
            "rotation about two axes",
            orientation_recording(&two_axes),
            "NOT_A_HINGE",
        ),
        ("no static start", orientation_recording(&moving), "NO_STATIC_START"),
        (
            "shorter than the static stretch",
            orientation_recording(&short),
            "NO_STATIC_START",
        ),
    ];
    for (case, rec, reason) in cases {
        // The upload is well-formed: stored (the recording's fitness shows at identification).
        let recordings = app.count("recordings").await;
        let stored = app
            .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &rec))
            .await
            .unwrap_or_else(|e| panic!("{case}: upload {e:?}"));
        assert_eq!(app.count("recordings").await, recordings + 1, "{case}");
        let before = app.counts().await;
        let e = identify(&app, &stored.name, None)
            .await
            .expect_err(&format!("{case}: identified"));
        println!("{case}: {}", e.message());
        assert_reason(&e, Code::FailedPrecondition, reason);
        let mut req = apply_request(&stored.name, "");
        req.request_id = Uuid::new_v4().to_string();
        let e = apply(&app, req).await.expect_err(&format!("{case}: applied"));
        assert_reason(&e, Code::FailedPrecondition, reason);
        assert_eq!(app.counts().await, before, "{case}: nothing stored");
    }
    assert_eq!(app.count("model_versions").await, 1);

    // Raw samples of a hand held still while the joint moves, without magnetometers: the two
    // sensors' relative heading is unobservable. With magnetometers the same motion identifies.
    let mut still_hand = synth(36);
    still_hand.wander_rad = 0.0;
    let stored = app
        .upload(raw_upload(
            &patient.name,
            INDEX_PIP,
            RIGHT,
            &raw_recording(&still_hand, &RawOptions::default()),
        ))
        .await
        .unwrap();
    let before = app.counts().await;
    let e = identify(&app, &stored.name, None).await.unwrap_err();
    println!("a still hand, raw: {}", e.message());
    assert_reason(&e, Code::FailedPrecondition, "HEADING_UNOBSERVABLE");
    let e = apply(&app, apply_request(&stored.name, "")).await.unwrap_err();
    assert_reason(&e, Code::FailedPrecondition, "HEADING_UNOBSERVABLE");
    assert_eq!(app.counts().await, before, "nothing stored");
    let with_mag = RawOptions {
        magnetometer: true,
        ..RawOptions::default()
    };
    let stored = app
        .upload(raw_upload(
            &patient.name,
            INDEX_PIP,
            RIGHT,
            &raw_recording(&still_hand, &with_mag),
        ))
        .await
        .unwrap();
    let id = identify(&app, &stored.name, None)
        .await
        .expect("identified with magnetometers");
    let error = angle(&v3(id.axis.as_ref()), &pip_axis()).to_degrees();
    println!("a still hand, raw with magnetometers: axis error {error:.3} deg");
    assert!(error < 2.0, "{error}");
}

#[tokio::test]
async fn identify_options_are_checked() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let stored = app
        .upload(orientation_upload(
            &patient.name,
            INDEX_PIP,
            RIGHT,
            &hinge_recording(41),
        ))
        .await
        .unwrap();
    let before = app.counts().await;
    for (static_s, min_angle, field, reason) in [
        (0.2, 0.0, "options.static_s", "STATIC_S_INVALID"),
        (-1.0, 0.0, "options.static_s", "STATIC_S_INVALID"),
        (f64::NAN, 0.0, "options.static_s", "STATIC_S_INVALID"),
        (61.0, 0.0, "options.static_s", "STATIC_S_INVALID"),
        (1.0, 0.6, "options.min_angle_rad", "MIN_ANGLE_INVALID"),
        (1.0, -0.1, "options.min_angle_rad", "MIN_ANGLE_INVALID"),
    ] {
        let e = identify(&app, &stored.name, options(static_s, min_angle, false))
            .await
            .unwrap_err();
        assert_error(&e, Code::InvalidArgument, field, reason);
        let mut req = apply_request(&stored.name, "");
        req.options = options(static_s, min_angle, false);
        let e = apply(&app, req).await.unwrap_err();
        assert_error(&e, Code::InvalidArgument, field, reason);
    }
    // A valid static stretch longer than the recording's (the joint moves after 1 s).
    let e = identify(&app, &stored.name, options(2.0, 0.0, false))
        .await
        .unwrap_err();
    assert_reason(&e, Code::FailedPrecondition, "NO_STATIC_START");
    // Bad names.
    let e = identify(&app, "recordings/1", None).await.unwrap_err();
    assert_error(&e, Code::InvalidArgument, "name", "INVALID_NAME");
    let e = apply(&app, apply_request("patients/x/recordings/y", ""))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "recording", "INVALID_ID");
    let e = apply(&app, apply_request(&stored.name, "patients/1/models/1"))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "base_version", "INVALID_ID");
    let mut req = apply_request(&stored.name, "");
    req.changed_by = "x".repeat(201);
    let e = apply(&app, req).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("changed_by"), "{e:?}");
    assert_eq!(app.counts().await, before, "nothing stored");
}

// ---------------------------------------------------------------------------------------------
// Applying a calibration

#[tokio::test]
async fn apply_calibration_makes_a_version_that_turns_about_the_identified_axis() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let clinic = app.clinic_of(&app.key).await;
    let base = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let stored = app
        .upload(orientation_upload(
            &patient.name,
            INDEX_PIP,
            RIGHT,
            &hinge_recording(51),
        ))
        .await
        .unwrap();
    let identified = identify(&app, &stored.name, None).await.unwrap();
    let axis = v3(identified.axis.as_ref());

    let request_id = Uuid::new_v4();
    let mut req = apply_request(&stored.name, "");
    req.request_id = request_id.to_string();
    let applied = apply(&app, req.clone()).await.expect("applied");
    let version = applied.version.clone().expect("the new version");
    assert_eq!(version.name, format!("{}/models/2", patient.name));
    assert_eq!((version.version, version.side), (2, RIGHT));
    assert_eq!(
        applied.identification.as_ref(),
        Some(&identified),
        "the same identification"
    );
    // Its spec: the base's, plus an override of the PIP's axis.
    let spec_ = version.spec.clone().expect("spec");
    assert_eq!(spec_.axis_overrides.len(), 1, "{:?}", spec_.axis_overrides);
    let over = &spec_.axis_overrides[0];
    assert_eq!(over.joint, INDEX_PIP);
    let local = v3(over.axis.as_ref());
    assert!((local.norm() - 1.0).abs() < 1e-9, "{local:?}");
    let base_spec = base.spec.clone().expect("base spec");
    assert_eq!(
        proto::ModelSpec {
            axis_overrides: vec![],
            ..spec_.clone()
        },
        base_spec,
        "only the axis changed"
    );
    let provenance = version.provenance.as_ref().expect("provenance");
    assert_eq!(provenance.changed_by, "calibration test");
    assert!(provenance.reason.contains(&stored.name), "{}", provenance.reason);
    assert!(provenance.reason.contains("IndexPIP"), "{}", provenance.reason);
    // The identification it was made from, kept with the version (as IdentifyAxis answered it;
    // no trajectory was asked for).
    assert_eq!(provenance.calibration.as_ref(), Some(&identified));
    assert_eq!(base.provenance.as_ref().and_then(|p| p.calibration.as_ref()), None);
    // A retry returns the same version; the base is unchanged and no longer the latest.
    let again = apply(&app, req).await.unwrap();
    assert_eq!(again.version.as_ref(), Some(&version));
    assert_eq!(app.count("model_versions").await, 2);
    assert_eq!(
        get_version(&app, &base.name).await,
        base,
        "the base version is unchanged"
    );
    let latest = app
        .models()
        .get_latest_model_version(proto::GetLatestModelVersionRequest {
            parent: patient.name.clone(),
            side: RIGHT,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(latest, version);

    // Kinematics: at neutral nothing moved (the joint centre is kept)...
    let (n0, n1) = (
        fk(&app, &base.name, vec![]).await,
        fk(&app, &version.name, vec![]).await,
    );
    assert_eq!(n0.tips.len(), 5);
    for (a, b) in n0.tips.iter().zip(&n1.tips) {
        let (pa, qa) = (
            v3(a.pose.as_ref().unwrap().position.as_ref()),
            quat(a.pose.as_ref().unwrap().orientation.as_ref()),
        );
        let (pb, qb) = (
            v3(b.pose.as_ref().unwrap().position.as_ref()),
            quat(b.pose.as_ref().unwrap().orientation.as_ref()),
        );
        assert!((pa - pb).norm() < 1e-12 && qa.angle_to(&qb) < 1e-12, "tip {}", a.finger);
    }
    for (a, b) in n0.joint_frames.iter().zip(&n1.joint_frames) {
        assert_eq!(a.joint, b.joint);
        let (ca, cb) = (
            v3(a.pose.as_ref().unwrap().position.as_ref()),
            v3(b.pose.as_ref().unwrap().position.as_ref()),
        );
        assert!((ca - cb).norm() < 1e-12, "joint {} centre moved", a.joint);
    }
    // ...flexed, the index tip leaves the base's flexion plane; the other fingers do not move.
    let theta = 1.0;
    let flexed = vec![jv(INDEX_PIP, theta)];
    let (f0, f1) = (
        fk(&app, &base.name, flexed.clone()).await,
        fk(&app, &version.name, flexed).await,
    );
    let (p_neutral, _) = tip(&n0, FINGER_INDEX);
    let (p_base, _) = tip(&f0, FINGER_INDEX);
    let (p_new, _) = tip(&f1, FINGER_INDEX);
    let (default_axis, turned) = pip_axis_in_hand(&app, &base.name, theta).await;
    assert!(
        (turned - theta).abs() < 1e-9,
        "the base tip turns by the PIP angle: {turned}"
    );
    let off_base = (p_base - p_neutral).dot(&default_axis);
    let off_new = (p_new - p_neutral).dot(&default_axis);
    println!(
        "index tip at PIP {theta} rad: moved {:.3} mm by the calibration; out of the flexion plane: base {:.2e} mm, \
         calibrated {:.3} mm",
        (p_new - p_base).norm() * 1e3,
        off_base * 1e3,
        off_new * 1e3
    );
    assert!(
        off_base.abs() < 1e-9,
        "the base tip stays in its flexion plane: {off_base}"
    );
    assert!(off_new.abs() > 5e-4, "the calibrated tip leaves it: {off_new} m");
    assert!((p_new - p_base).norm() > 1e-3);
    assert!(((p_new - p_neutral).norm() - (p_base - p_neutral).norm()).abs() < 2e-3);
    let (middle_0, _) = tip(&f0, FINGER_MIDDLE);
    let (middle_1, _) = tip(&f1, FINGER_MIDDLE);
    assert!((middle_0 - middle_1).norm() < 1e-12);

    // The calibrated PIP turns about the identified axis of the proximal segment frame.
    let frame = pip_segment_frame(&app, &base.name).await;
    let (new_axis, turned) = pip_axis_in_hand(&app, &version.name, theta).await;
    assert!((turned - theta).abs() < 1e-9);
    let in_segment = frame.transpose() * new_axis;
    let mismatch = angle(&in_segment, &axis).to_degrees();
    println!(
        "calibrated PIP axis in the segment frame ({:.4}, {:.4}, {:.4}): {mismatch:.2e} deg from the identified, {:.3} deg \
         from the truth",
        in_segment.x,
        in_segment.y,
        in_segment.z,
        angle(&in_segment, &pip_axis()).to_degrees()
    );
    assert!(mismatch < 1e-6, "{in_segment:?} vs identified {axis:?}");

    // The URDF of the new version carries the new axis; every other joint's is the base's.
    let (u0, u1) = (
        export_urdf(&app, &base.name).await,
        export_urdf(&app, &version.name).await,
    );
    let (old, new) = (urdf_axis(&u0, "IndexPIP_joint"), urdf_axis(&u1, "IndexPIP_joint"));
    assert!(
        (new - local.normalize()).norm() < 1e-9,
        "URDF axis {new:?} vs override {local:?}"
    );
    assert!(
        (angle(&old, &new) - angle(&axis, &Vector3::x())).abs() < 1e-6,
        "the URDF axis turned by the identified axis' angle to the default"
    );
    for j in &u0.joints {
        if j.name != "IndexPIP_joint" {
            assert!(
                (urdf_axis(&u0, &j.name) - urdf_axis(&u1, &j.name)).norm() < 1e-12,
                "{}",
                j.name
            );
        }
    }

    // Calibrating the calibrated version replaces its override (one per joint).
    let stored2 = app
        .upload(orientation_upload(
            &patient.name,
            INDEX_PIP,
            RIGHT,
            &hinge_recording(52),
        ))
        .await
        .unwrap();
    let third = apply(&app, apply_request(&stored2.name, &version.name)).await.unwrap();
    let third_spec = third.version.unwrap().spec.unwrap();
    assert_eq!(third_spec.axis_overrides.len(), 1);
    assert_eq!(third_spec.axis_overrides[0].joint, INDEX_PIP);

    // The audit trail names the new versions.
    let store = app.store().await;
    let rows = store.list_audit(Some(clinic), 0, 100).await.unwrap();
    store.close().await;
    let applies: Vec<(&str, Option<Uuid>)> = rows
        .iter()
        .filter(|r| r.method == "ApplyCalibration")
        .map(|r| (r.resource.as_str(), r.request_id))
        .collect();
    let v3_name = format!("{}/models/3", patient.name);
    assert_eq!(
        applies,
        vec![(version.name.as_str(), Some(request_id)), (v3_name.as_str(), None)]
    );
}

/// A retried ApplyCalibration (same request_id) answers what the first call made even when the
/// recording was deleted in between (the identification is kept with the version, all but the
/// trajectory); a request_id that made a calibration from another recording is REQUEST_ID_REUSED,
/// and without a request_id a deleted recording is NOT_FOUND.
#[tokio::test]
async fn a_retried_calibration_answers_the_first_call_after_its_recording_was_deleted() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let upload =
        |joint: i32, seed: u64| app.upload(orientation_upload(&patient.name, joint, RIGHT, &hinge_recording(seed)));
    let pip = upload(INDEX_PIP, 51).await.unwrap();
    let dip = upload(INDEX_DIP, 52).await.unwrap();
    let mut req = apply_request(&pip.name, "");
    req.request_id = Uuid::new_v4().to_string();
    req.options = Some(proto::IdentifyOptions {
        include_trajectory: true,
        ..Default::default()
    });
    let first = apply(&app, req.clone()).await.expect("applied");
    let identification = first.identification.clone().expect("identification");
    assert!(!identification.trajectory.is_empty(), "asked for the trajectory");

    app.calibration()
        .delete_recording(proto::DeleteRecordingRequest { name: pip.name.clone() })
        .await
        .expect("deleted");
    let (versions, audit) = (app.count("model_versions").await, app.count("audit_log").await);
    let again = apply(&app, req.clone()).await.expect("the retry answers");
    assert_eq!(again.version, first.version, "the same version");
    assert_eq!(
        again.identification,
        Some(proto::AxisIdentification {
            trajectory: Vec::new(),
            ..identification
        }),
        "the same identification, but the samples' trajectory"
    );
    assert_eq!(
        (app.count("model_versions").await, app.count("audit_log").await),
        (versions, audit),
        "a replay stores nothing"
    );

    // The same request_id with another recording: another call's id.
    let other = proto::ApplyCalibrationRequest {
        recording: dip.name.clone(),
        ..req.clone()
    };
    let e = apply(&app, other).await.unwrap_err();
    assert_error(&e, Code::AlreadyExists, "request_id", "REQUEST_ID_REUSED");
    // Without a request_id nothing is replayed: the recording is gone.
    let e = apply(&app, apply_request(&pip.name, "")).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    // A fresh request_id on the deleted recording: nothing made, NOT_FOUND.
    let mut fresh = req.clone();
    fresh.request_id = Uuid::new_v4().to_string();
    let e = apply(&app, fresh).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "RECORDING_NOT_FOUND");
    assert_eq!(app.count("model_versions").await, versions, "refusals store nothing");
}

#[tokio::test]
async fn a_left_hand_calibrates_from_a_left_recording_and_sides_must_match() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let right = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let left = app.create_model(&patient.name, spec(LEFT, 0.19)).await;
    let rec = hinge_recording(61);
    let left_rec = app
        .upload(orientation_upload(&patient.name, INDEX_PIP, LEFT, &rec))
        .await
        .unwrap();
    let right_rec = app
        .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &rec))
        .await
        .unwrap();

    // A right-hand recording on a left base version, and the reverse: refused, nothing stored.
    let before = app.counts().await;
    let e = apply(&app, apply_request(&right_rec.name, &left.name))
        .await
        .unwrap_err();
    assert_error(&e, Code::FailedPrecondition, "base_version", "SIDE_MISMATCH");
    let e = apply(&app, apply_request(&left_rec.name, &right.name))
        .await
        .unwrap_err();
    assert_error(&e, Code::FailedPrecondition, "base_version", "SIDE_MISMATCH");
    assert_eq!(app.counts().await, before, "nothing stored");
    // A base version of another patient, or one that does not exist.
    let other = app.create_patient("P-2").await;
    let other_version = app.create_model(&other.name, spec(LEFT, 0.19)).await;
    let lone = app.create_patient("P-3").await;
    app.create_model(&lone.name, spec(RIGHT, 0.185)).await;
    let lone_rec = app
        .upload(orientation_upload(&lone.name, INDEX_PIP, LEFT, &rec))
        .await
        .unwrap();
    let before = app.counts().await;
    let e = apply(&app, apply_request(&left_rec.name, &other_version.name))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "base_version", "PATIENT_MISMATCH");
    let e = apply(
        &app,
        apply_request(&left_rec.name, &format!("{}/models/9", patient.name)),
    )
    .await
    .unwrap_err();
    assert_reason(&e, Code::NotFound, "MODEL_VERSION_NOT_FOUND");
    // A patient without a model of the recording's side.
    let e = apply(&app, apply_request(&lone_rec.name, "")).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "NO_MODEL_FOR_SIDE");
    assert_eq!(app.counts().await, before, "nothing stored");

    // The left recording on the latest left version (empty base).
    let applied = apply(&app, apply_request(&left_rec.name, ""))
        .await
        .expect("left applied");
    let version = applied.version.unwrap();
    assert_eq!((version.version, version.side), (3, LEFT));
    let id = applied.identification.unwrap();
    let axis = v3(id.axis.as_ref());
    let error = angle(&axis, &pip_axis()).to_degrees();
    println!("left: identified axis error {error:.3} deg");
    assert!(error < 2.0, "{error}");
    assert_eq!(
        proto::ModelSpec {
            axis_overrides: vec![],
            ..version.spec.clone().unwrap()
        },
        left.spec.clone().unwrap()
    );
    assert_eq!(get_version(&app, &left.name).await, left);
    // It turns about the identified axis in the left hand's own segment frame.
    let frame = pip_segment_frame(&app, &left.name).await;
    let (new_axis, _) = pip_axis_in_hand(&app, &version.name, 1.0).await;
    let in_segment = frame.transpose() * new_axis;
    assert!(
        angle(&in_segment, &axis) < 1e-8,
        "left: {in_segment:?} vs identified {axis:?}"
    );
    // ...and the right hand, calibrated from the same motion, mirrors it.
    let right_applied = apply(&app, apply_request(&right_rec.name, "")).await.unwrap();
    let right_version = right_applied.version.unwrap();
    assert_eq!((right_version.version, right_version.side), (4, RIGHT));
    let right_axis = v3(right_applied.identification.unwrap().axis.as_ref());
    assert!(angle(&right_axis, &axis) < 1e-12, "the same samples give the same axis");
    let frame = pip_segment_frame(&app, &right.name).await;
    let (new_axis, _) = pip_axis_in_hand(&app, &right_version.name, 1.0).await;
    assert!(angle(&(frame.transpose() * new_axis), &axis) < 1e-8);
    let left_local = v3(version.spec.unwrap().axis_overrides[0].axis.as_ref());
    let right_local = v3(right_version.spec.unwrap().axis_overrides[0].axis.as_ref());
    println!("override: left {left_local:?}, right {right_local:?}");
}

// ---------------------------------------------------------------------------------------------
// Refused uploads

/// The messages of a hinge recording (right index PIP of `parent`, chunks of 500) for editing.
fn hinge_messages(parent: &str) -> Vec<proto::UploadRecordingRequest> {
    upload_messages(
        recording_header(parent, INDEX_PIP, RIGHT),
        orientation_chunks(&hinge_recording(71), CHUNK_SAMPLES),
    )
}

fn chunk_mut(messages: &mut [proto::UploadRecordingRequest], i: usize) -> &mut proto::SampleChunk {
    match &mut messages[i].part {
        Some(Part::Chunk(c)) => c,
        _ => panic!("message {i} is no chunk"),
    }
}

fn header_mut(messages: &mut [proto::UploadRecordingRequest]) -> &mut proto::RecordingHeader {
    match &mut messages[0].part {
        Some(Part::Header(h)) => h,
        _ => panic!("message 0 is no header"),
    }
}

fn raw_messages(parent: &str, samples: usize, mag: bool) -> Vec<proto::UploadRecordingRequest> {
    let mut o = synth(72);
    o.samples = samples;
    let raw = RawOptions {
        magnetometer: mag,
        ..RawOptions::default()
    };
    raw_upload(parent, INDEX_PIP, RIGHT, &raw_recording(&o, &raw))
}

#[tokio::test]
async fn malformed_uploads_are_refused_and_store_nothing() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let parent = patient.name.clone();
    let before = app.counts().await;
    type Edit = Box<dyn Fn(&mut Vec<proto::UploadRecordingRequest>)>;
    let orientation = |edit: Edit| {
        let mut m = hinge_messages(&parent);
        edit(&mut m);
        m
    };
    let raw = |mag: bool, edit: Edit| {
        let mut m = raw_messages(&parent, 1000, mag);
        edit(&mut m);
        m
    };
    let cases: Vec<(&str, Vec<proto::UploadRecordingRequest>, Code, &str, &str)> = vec![
        (
            "a non-unit quaternion",
            orientation(Box::new(|m| {
                let q = chunk_mut(m, 2).orientations[3].proximal.as_mut().unwrap();
                q.w *= 1.01;
                q.x *= 1.01;
                q.y *= 1.01;
                q.z *= 1.01;
            })),
            Code::InvalidArgument,
            "chunks[1].orientations[3].proximal",
            "QUATERNION_NOT_UNIT",
        ),
        (
            "a zero distal quaternion",
            orientation(Box::new(|m| {
                chunk_mut(m, 1).orientations[7].distal = Some(proto::Quaternion::default());
            })),
            Code::InvalidArgument,
            "chunks[0].orientations[7].distal",
            "QUATERNION_NOT_UNIT",
        ),
        (
            "a missing proximal quaternion",
            orientation(Box::new(|m| chunk_mut(m, 1).orientations[2].proximal = None)),
            Code::InvalidArgument,
            "chunks[0].orientations[2].proximal",
            "FIELD_REQUIRED",
        ),
        (
            "a NaN quaternion",
            orientation(Box::new(|m| {
                chunk_mut(m, 1).orientations[4].proximal.as_mut().unwrap().y = f64::NAN
            })),
            Code::InvalidArgument,
            "chunks[0].orientations[4].proximal",
            "VALUE_NOT_FINITE",
        ),
        (
            "time going backwards across chunks",
            orientation(Box::new(|m| chunk_mut(m, 2).orientations[0].t_s = 4.0)),
            Code::InvalidArgument,
            "chunks[1].orientations[0].t_s",
            "TIME_NOT_INCREASING",
        ),
        (
            "a repeated time",
            orientation(Box::new(|m| {
                let c = chunk_mut(m, 1);
                c.orientations[9].t_s = c.orientations[8].t_s;
            })),
            Code::InvalidArgument,
            "chunks[0].orientations[9].t_s",
            "TIME_NOT_INCREASING",
        ),
        (
            "an infinite time",
            orientation(Box::new(|m| chunk_mut(m, 1).orientations[0].t_s = f64::INFINITY)),
            Code::InvalidArgument,
            "chunks[0].orientations[0].t_s",
            "VALUE_NOT_FINITE",
        ),
        (
            "a skipped chunk sequence",
            orientation(Box::new(|m| chunk_mut(m, 2).sequence = 2)),
            Code::InvalidArgument,
            "chunks[1].sequence",
            "CHUNK_OUT_OF_ORDER",
        ),
        (
            "chunks swapped",
            orientation(Box::new(|m| m.swap(1, 2))),
            Code::InvalidArgument,
            "chunks[0].sequence",
            "CHUNK_OUT_OF_ORDER",
        ),
        (
            "raw samples in an orientation recording",
            orientation(Box::new(|m| {
                let raw = raw_messages("patients/x", 10, false);
                let Some(Part::Chunk(c)) = &raw[1].part else {
                    unreachable!()
                };
                chunk_mut(m, 1).raw = c.raw.clone();
            })),
            Code::InvalidArgument,
            "chunks[0].raw",
            "SAMPLE_KIND_MISMATCH",
        ),
        (
            "orientation samples in a raw recording",
            raw(
                false,
                Box::new(|m| {
                    let o = hinge_messages("patients/x");
                    let Some(Part::Chunk(c)) = &o[1].part else {
                        unreachable!()
                    };
                    chunk_mut(m, 1).orientations = c.orientations[..3].to_vec();
                }),
            ),
            Code::InvalidArgument,
            "chunks[0].orientations",
            "SAMPLE_KIND_MISMATCH",
        ),
        (
            "a raw sample without its distal sensor",
            raw(false, Box::new(|m| chunk_mut(m, 2).raw[1].distal = None)),
            Code::InvalidArgument,
            "chunks[1].raw[1].distal",
            "FIELD_REQUIRED",
        ),
        (
            "a raw sample without its gyroscope",
            raw(
                false,
                Box::new(|m| chunk_mut(m, 1).raw[5].proximal.as_mut().unwrap().gyro_rad_s = None),
            ),
            Code::InvalidArgument,
            "chunks[0].raw[5].proximal.gyro_rad_s",
            "FIELD_REQUIRED",
        ),
        (
            "a magnetometer in some samples only",
            raw(
                true,
                Box::new(|m| chunk_mut(m, 1).raw[4].proximal.as_mut().unwrap().mag = None),
            ),
            Code::InvalidArgument,
            "chunks[0].raw[4].proximal.mag",
            "MAGNETOMETER_INCONSISTENT",
        ),
        (
            "a magnetometer appearing late",
            raw(
                false,
                Box::new(|m| {
                    chunk_mut(m, 2).raw[0].distal.as_mut().unwrap().mag =
                        Some(proto::Vector3 { x: 1.0, y: 0.0, z: 0.0 })
                }),
            ),
            Code::InvalidArgument,
            "chunks[1].raw[0].distal.mag",
            "MAGNETOMETER_INCONSISTENT",
        ),
        (
            "a Madgwick rate of 0",
            raw(
                false,
                Box::new(|m| header_mut(m).raw.as_mut().unwrap().sample_rate_hz = 0.0),
            ),
            Code::InvalidArgument,
            "header.raw.sample_rate_hz",
            "SAMPLE_RATE_INVALID",
        ),
        (
            "a Madgwick gain of 11",
            raw(false, Box::new(|m| header_mut(m).raw.as_mut().unwrap().gain = 11.0)),
            Code::InvalidArgument,
            "header.raw.gain",
            "GAIN_INVALID",
        ),
        (
            "no header",
            orientation(Box::new(|m| {
                m.remove(0);
            })),
            Code::InvalidArgument,
            "header",
            "FIELD_REQUIRED",
        ),
        (
            "an empty stream",
            vec![],
            Code::InvalidArgument,
            "header",
            "FIELD_REQUIRED",
        ),
        (
            "the header after a chunk",
            orientation(Box::new(|m| m.swap(0, 1))),
            Code::InvalidArgument,
            "header",
            "FIELD_REQUIRED",
        ),
        (
            "a second header",
            orientation(Box::new(|m| {
                let h = m[0].clone();
                m.insert(2, h);
            })),
            Code::InvalidArgument,
            "chunks[1].header",
            "HEADER_REPEATED",
        ),
        (
            "an empty message",
            orientation(Box::new(|m| m.insert(1, proto::UploadRecordingRequest { part: None }))),
            Code::InvalidArgument,
            "chunks[0]",
            "FIELD_REQUIRED",
        ),
        (
            "one sample",
            orientation(Box::new(|m| {
                m.truncate(2);
                chunk_mut(m, 1).orientations.truncate(1);
            })),
            Code::InvalidArgument,
            "chunks",
            "TOO_FEW_SAMPLES",
        ),
        (
            "a header alone",
            orientation(Box::new(|m| m.truncate(1))),
            Code::InvalidArgument,
            "chunks",
            "TOO_FEW_SAMPLES",
        ),
        (
            "no joint",
            orientation(Box::new(|m| header_mut(m).joint = 0)),
            Code::InvalidArgument,
            "header.joint",
            "JOINT_INVALID",
        ),
        (
            "no side",
            orientation(Box::new(|m| header_mut(m).side = 0)),
            Code::InvalidArgument,
            "header.side",
            "SIDE_REQUIRED",
        ),
        (
            "a non-unit mounting",
            orientation(Box::new(|m| {
                header_mut(m).proximal_mounting = Some(proto::Quaternion {
                    w: 0.5,
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                })
            })),
            Code::InvalidArgument,
            "header.proximal_mounting",
            "QUATERNION_NOT_UNIT",
        ),
        (
            "a parent that is no patient name",
            orientation(Box::new(|m| header_mut(m).parent = "clinics/1".to_owned())),
            Code::InvalidArgument,
            "header.parent",
            "INVALID_NAME",
        ),
    ];
    for (case, messages, code, field, reason) in cases {
        let e = app
            .upload(messages)
            .await
            .expect_err(&format!("{case}: the upload must be refused"));
        println!("{case}: {}", e.message());
        assert_error(&e, code, field, reason);
        assert_eq!(app.counts().await, before, "{case}: nothing stored");
    }
    // A patient nobody has.
    let missing = format!("patients/{}", Uuid::new_v4());
    let e = app.upload(hinge_messages(&missing)).await.unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
    assert_eq!(app.counts().await, before);
    // The unedited messages are fine.
    app.upload(hinge_messages(&parent)).await.expect("the valid upload");
    app.upload(raw_messages(&parent, 1000, true))
        .await
        .expect("the valid raw upload with magnetometers");
    assert_eq!(app.count("recordings").await, before[4] + 2);
}

#[tokio::test]
async fn chunks_and_recordings_are_limited_by_the_server() {
    let app = TestApp::spawn_with(|c| {
        c.max_samples_per_chunk = 100;
        c.max_recording_samples = 1500;
    })
    .await;
    let patient = app.create_patient("P-1").await;
    let before = app.counts().await;
    let rec = hinge_recording(81);
    let header = || recording_header(&patient.name, INDEX_PIP, RIGHT);
    let e = app
        .upload(upload_messages(header(), orientation_chunks(&rec, 500)))
        .await
        .unwrap_err();
    println!("{}", e.message());
    assert_error(&e, Code::ResourceExhausted, "chunks[0]", "LIMIT_EXCEEDED");
    let e = app
        .upload(upload_messages(header(), orientation_chunks(&rec, 101)))
        .await
        .unwrap_err();
    assert_error(&e, Code::ResourceExhausted, "chunks[0]", "LIMIT_EXCEEDED");
    let mut long = synth(82);
    long.samples = 2000;
    let e = app
        .upload(upload_messages(
            header(),
            orientation_chunks(&orientation_recording(&long), 100),
        ))
        .await
        .unwrap_err();
    println!("{}", e.message());
    assert_error(&e, Code::ResourceExhausted, "chunks[15]", "LIMIT_EXCEEDED");
    assert_eq!(app.counts().await, before, "nothing stored");
    // Chunks of at most 100 samples, 1,000 samples in all: stored and identified.
    let stored = app
        .upload(upload_messages(header(), orientation_chunks(&rec, 100)))
        .await
        .expect("chunks within the limit");
    assert_eq!(stored.sample_count, 1000);
    let id = identify(&app, &stored.name, None).await.unwrap();
    assert!(angle(&v3(id.axis.as_ref()), &pip_axis()) < 2f64.to_radians());
    let mut exact = synth(83);
    exact.samples = 1500;
    app.upload(upload_messages(
        header(),
        orientation_chunks(&orientation_recording(&exact), 100),
    ))
    .await
    .expect("exactly the most samples of a recording");
    assert_eq!(app.count("recordings").await, before[4] + 2);
}

/// Every joint of both hands: the calibrated joint turns about the identified axis of its own
/// proximal segment frame (x = the base's axis of the joint, y = from the nearest distinct
/// proximal joint centre, or the hand-frame origin for a chain's first joint, to the joint's
/// centre, from the base's joint frames at neutral and its URDF axes), and no other joint's axis
/// changes.
#[tokio::test]
async fn every_joint_of_both_hands_takes_the_identified_axis_of_its_segment_frame() {
    use handmodel::kinematics::JointId;
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    let right = app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let left = app.create_model(&patient.name, spec(LEFT, 0.2)).await;
    let rec = hinge_recording(91);
    let mut worst = 0.0f64;
    for (side, base) in [(RIGHT, &right), (LEFT, &left)] {
        let base_urdf = export_urdf(&app, &base.name).await;
        let neutral = fk(&app, &base.name, vec![]).await;
        let frame_of = |j: JointId| {
            let f = neutral
                .joint_frames
                .iter()
                .find(|f| f.joint == j.index() as i32 + 1)
                .expect("the joint's frame");
            let pose = f.pose.as_ref().expect("pose");
            (quat(pose.orientation.as_ref()), v3(pose.position.as_ref()))
        };
        for joint in JointId::ALL {
            let stored = app
                .upload(orientation_upload(&patient.name, joint.index() as i32 + 1, side, &rec))
                .await
                .unwrap();
            // One 60 deg recording for every joint: beyond the CMC joints' anatomical limits.
            let mut req = apply_request(&stored.name, &base.name);
            req.accept_implausible = true;
            let applied = apply(&app, req)
                .await
                .unwrap_or_else(|e| panic!("{joint} of side {side}: {e:?}"));
            let axis = v3(applied.identification.unwrap().axis.as_ref());
            let version = applied.version.unwrap();
            let urdf = export_urdf(&app, &version.name).await;
            let name = format!("{}_joint", joint.name());
            let (rotation, centre) = frame_of(joint);
            let x = rotation * urdf_axis(&base_urdf, &name).normalize();
            let finger = joint.finger();
            // The Wrist link's origin: the parent of CMC and (past the trapezium, whose origin
            // is TMC_FE's centre) of TMC_FE.
            let proximal = finger.joints()[..joint.position_in_chain()]
                .iter()
                .rev()
                .map(|&k| frame_of(k).1)
                .find(|c| (c - centre).norm() > 1e-6)
                .unwrap_or_else(Vector3::zeros);
            let d = centre - proximal;
            let y = (d - x * x.dot(&d)).normalize();
            let segment = Matrix3::from_columns(&[x, y, x.cross(&y)]);
            let turned = segment.transpose() * (rotation * urdf_axis(&urdf, &name).normalize());
            let mismatch = angle(&turned, &axis);
            worst = worst.max(mismatch);
            assert!(
                mismatch < 1e-9,
                "{joint} of side {side}: turns about {turned:?} in its segment frame, identified {axis:?}"
            );
            for j in &base_urdf.joints {
                if j.name != name {
                    let (a, b) = (urdf_axis(&base_urdf, &j.name), urdf_axis(&urdf, &j.name));
                    assert!((a - b).norm() < 1e-12, "{joint} of side {side} changed {}", j.name);
                }
            }
        }
    }
    println!("48 calibrated joints: largest angle to the identified axis {worst:.2e} rad");
}

#[tokio::test]
async fn an_upload_whose_client_goes_silent_ends_at_the_idle_limit_and_frees_its_slot() {
    let app = TestApp::spawn_with(|c| {
        c.max_streams_per_clinic = 1;
        c.stream_idle_timeout_s = 1;
    })
    .await;
    let patient = app.create_patient("P-1").await;
    let before = app.counts().await;
    let mut messages = hinge_messages(&patient.name);
    // The header and the first chunk, then nothing while the client holds the stream open.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    for m in messages.drain(..2) {
        tx.send(m).await.unwrap();
    }
    let mut calibration = app.calibration();
    let upload = calibration.upload_recording(tokio_stream::wrappers::ReceiverStream::new(rx));
    let e = tokio::time::timeout(std::time::Duration::from_secs(30), upload)
        .await
        .expect("the server ends the silent upload")
        .expect_err("a silent upload is not stored");
    assert_reason(&e, Code::DeadlineExceeded, "STREAM_IDLE_TIMEOUT");
    assert_eq!(app.counts().await, before, "nothing stored");
    // The slot is free: the whole upload goes through at once.
    let stored = app
        .upload(hinge_messages(&patient.name))
        .await
        .expect("the clinic's only stream slot was released");
    assert!(stored.sample_count > 0);
    drop(tx);
}

// ---------------------------------------------------------------------------------------------
// Verdicts, plausibility and units

/// A recording that determines the axis poorly: little motion under much noise.
fn poor_recording() -> OrientationRecording {
    let mut o = synth(81);
    o.samples = 400;
    o.range_rad = 20f64.to_radians();
    o.orientation_noise_rad = 4f64.to_radians();
    orientation_recording(&o)
}

#[tokio::test]
async fn a_poor_identification_is_applied_only_with_accept_poor_which_the_provenance_records() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let stored = app
        .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &poor_recording()))
        .await
        .unwrap();
    let id = identify(&app, &stored.name, None).await.unwrap();
    println!(
        "poor recording: quality {}, uncertainty {:.2} deg",
        id.quality,
        id.axis_uncertainty_95_rad.to_degrees()
    );
    assert_eq!(id.quality, proto::CalibrationQuality::Poor as i32);
    assert!(id.axis_uncertainty_95_rad > 5f64.to_radians());
    let before = app.counts().await;
    let e = apply(&app, apply_request(&stored.name, "")).await.unwrap_err();
    println!("{}", e.message());
    assert_error(&e, Code::FailedPrecondition, "accept_poor", "CALIBRATION_POOR");
    assert_eq!(app.counts().await, before, "nothing stored");
    let mut req = apply_request(&stored.name, "");
    req.accept_poor = true;
    let applied = apply(&app, req).await.expect("applied with accept_poor");
    let version = get_version(&app, &applied.version.expect("version").name).await;
    let kept = version
        .provenance
        .and_then(|p| p.calibration)
        .expect("identification kept");
    assert!(kept.accepted_poor && !kept.accepted_implausible, "{kept:?}");
    assert_eq!(kept.quality, proto::CalibrationQuality::Poor as i32);
    assert_eq!(kept.axis_uncertainty_95_rad, id.axis_uncertainty_95_rad);
    // A GOOD one needs no override and records none.
    let good = app
        .upload(orientation_upload(
            &patient.name,
            INDEX_PIP,
            RIGHT,
            &hinge_recording(82),
        ))
        .await
        .unwrap();
    let applied = apply(&app, apply_request(&good.name, "")).await.expect("applied");
    let id = applied.identification.expect("identification");
    assert_eq!(id.quality, proto::CalibrationQuality::Good as i32);
    assert!(!id.accepted_poor && id.concerns.is_empty(), "{id:?}");
}

#[tokio::test]
async fn implausible_axes_and_ranges_are_applied_only_with_accept_implausible() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let tilted = nalgebra::Unit::new_normalize(Vector3::new(60f64.to_radians().cos(), 60f64.to_radians().sin(), 0.0));
    let far = app
        .upload(orientation_upload(
            &patient.name,
            INDEX_PIP,
            RIGHT,
            &orientation_recording(&SynthOptions::new(83, tilted)),
        ))
        .await
        .unwrap();
    let mut swapped = hinge_recording(84);
    std::mem::swap(&mut swapped.proximal, &mut swapped.distal);
    let swapped = app
        .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &swapped))
        .await
        .unwrap();
    let far_kind = proto::CalibrationConcernKind::AxisFarFromDefault as i32;
    let range_kind = proto::CalibrationConcernKind::RangeBeyondLimits as i32;
    for (recording, kind, reason) in [
        (&far, far_kind, "AXIS_FAR_FROM_DEFAULT"),
        (&swapped, range_kind, "RANGE_BEYOND_LIMITS"),
    ] {
        let id = identify(&app, &recording.name, None).await.unwrap();
        let concern = id.concerns.iter().find(|c| c.kind == kind).expect("concern");
        println!("{reason}: quality {}, {}", id.quality, concern.message);
        let before = app.counts().await;
        let e = apply(&app, apply_request(&recording.name, "")).await.unwrap_err();
        assert_error(&e, Code::FailedPrecondition, "accept_implausible", reason);
        assert_eq!(app.counts().await, before, "nothing stored");
        let mut req = apply_request(&recording.name, "");
        req.accept_implausible = true;
        let applied = apply(&app, req).await.expect("applied with accept_implausible");
        let version = get_version(&app, &applied.version.expect("version").name).await;
        let kept = version.provenance.and_then(|p| p.calibration).expect("kept");
        assert!(kept.accepted_implausible, "{kept:?}");
        assert!(kept.concerns.iter().any(|c| c.kind == kind));
    }
    let e = identify(&app, &swapped.name, None).await.unwrap();
    let concern = e.concerns.iter().find(|c| c.kind == range_kind).unwrap();
    assert!(concern.message.contains("swapped"), "{}", concern.message);
    // Relative to a reference pose flexed by 70 deg the mirrored range is plausible.
    let mut flexed = options(1.0, 0.0, false);
    if let Some(o) = flexed.as_mut() {
        o.reference_angle_rad = Some(70f64.to_radians());
    }
    let id = identify(&app, &swapped.name, flexed).await.unwrap();
    assert!(id.concerns.iter().all(|c| c.kind != range_kind), "{:?}", id.concerns);
    let mut bad = options(1.0, 0.0, false);
    if let Some(o) = bad.as_mut() {
        o.reference_angle_rad = Some(4.0);
    }
    let e = identify(&app, &swapped.name, bad).await.unwrap_err();
    assert_error(
        &e,
        Code::InvalidArgument,
        "options.reference_angle_rad",
        "REFERENCE_ANGLE_INVALID",
    );
}

#[tokio::test]
async fn a_gyro_in_deg_per_s_is_implausible_units_and_messages_name_proto_fields() {
    let app = TestApp::spawn().await;
    let patient = app.create_patient("P-1").await;
    app.create_model(&patient.name, spec(RIGHT, 0.185)).await;
    let mut rec = raw_recording(&synth(85), &RawOptions::default());
    for g in &mut rec.proximal.gyro_rad_s {
        *g = g.map(f64::to_degrees);
    }
    let before = app.counts().await;
    let e = app
        .upload(raw_upload(&patient.name, INDEX_PIP, RIGHT, &rec))
        .await
        .unwrap_err();
    println!("deg/s: {}", e.message());
    assert_error(
        &e,
        Code::InvalidArgument,
        "chunks[].raw[].proximal.gyro_rad_s",
        "UNITS_IMPLAUSIBLE",
    );
    assert_eq!(app.counts().await, before, "nothing stored");

    // An unfit recording's message names the proto field (t_s), not an internal name.
    let mut short = hinge_recording(86);
    short.timestamps_s.truncate(12);
    short.proximal.truncate(12);
    short.distal.truncate(12);
    let stored = app
        .upload(orientation_upload(&patient.name, INDEX_PIP, RIGHT, &short))
        .await
        .unwrap();
    let e = identify(&app, &stored.name, None).await.unwrap_err();
    println!("short: {}", e.message());
    assert_reason(&e, Code::FailedPrecondition, "RECORDING_UNFIT");
    assert!(e.message().contains("chunks[].orientations[].t_s"), "{}", e.message());
    assert!(!e.message().contains("timestamps_s"), "{}", e.message());
}

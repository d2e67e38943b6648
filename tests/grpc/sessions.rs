//! SessionService end to end: starting sessions, chunked ingest with acks (send-ahead, resend,
//! conflicts, gaps, a dropped connection), the samples streamed back bit for bit with their
//! joint angles and flags, closing, listing, and every refused input storing nothing.
//!
//! Metric values, IMU sessions and the progress RPCs are tested elsewhere.

use std::time::Duration;

use handmodel::domain::Role;
use handmodel::proto::{self, pose_input::Angles};
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use tonic_types::StatusExt;

use super::helpers::*;

const FINGER_THUMB: i32 = 5;
const MODALITY_CIRCULAR: i32 = 1;
const MODALITY_INDEX_EXERCISE: i32 = 3;

/// 2026-03-02T09:00:00Z, seconds since the epoch.
const T0_S: i64 = 1_772_442_000;

fn at(seconds: i64) -> Option<prost_types::Timestamp> {
    Some(prost_types::Timestamp { seconds, nanos: 0 })
}

/// Asserts the code, the ErrorInfo reason and that the `BadRequest` violation names exactly
/// `field`.
#[track_caller]
fn assert_field(status: &tonic::Status, code: Code, field: &str, reason: &str) {
    assert_reason(status, code, reason);
    let details = status.get_error_details();
    let violations: Vec<&str> = details
        .bad_request()
        .map(|b| b.field_violations.iter().map(|v| v.field.as_str()).collect())
        .unwrap_or_default();
    assert_eq!(violations, vec![field], "{status:?}");
}

/// The ErrorInfo metadata value `key` of a status.
fn metadata(status: &tonic::Status, key: &str) -> Option<String> {
    status
        .get_error_details()
        .error_info()
        .and_then(|i| i.metadata.get(key).cloned())
}

/// A patient with a right-hand model (version 1).
async fn patient_with_model(app: &TestApp, reference: &str) -> (proto::Patient, proto::ModelVersion) {
    let p = app.create_patient(reference).await;
    let v = app.create_model(&p.name, spec(RIGHT, 0.185)).await;
    (p, v)
}

/// The session's stored samples, all chunks joined: (seqs, t_s, values).
async fn stored(app: &TestApp, name: &str) -> (Vec<u64>, Vec<f64>, Vec<f64>) {
    let chunks = app.samples(name, 0).await.expect("samples stream");
    let seqs = chunks.iter().map(|c| c.seq).collect();
    let t = chunks.iter().flat_map(|c| c.t_s.iter().copied()).collect();
    let values = chunks.iter().flat_map(|c| c.values.iter().copied()).collect();
    (seqs, t, values)
}

fn joined(chunks: &[proto::SessionChunk]) -> (Vec<f64>, Vec<f64>) {
    let t = chunks.iter().flat_map(|c| c.t_s.iter().copied()).collect();
    let values = chunks.iter().flat_map(|c| c.values.iter().copied()).collect();
    (t, values)
}

/// The coordinates of `modality` (their joints in order) and their centre, as the model of
/// `version` has them (FK with no q given uses the centre and reports it).
async fn coordinates(app: &TestApp, version: &str, modality: i32) -> (Vec<i32>, Vec<f64>) {
    let r = app
        .kinematics()
        .forward_kinematics(proto::ForwardKinematicsRequest {
            model: Some(proto::ModelRef {
                source: Some(proto::model_ref::Source::Version(version.to_owned())),
            }),
            modality,
            input: Some(proto::PoseInput {
                angles: Some(Angles::Q(proto::Coordinates { values: vec![] })),
            }),
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: true,
        })
        .await
        .expect("FK at the centre")
        .into_inner();
    (
        r.q.iter().map(|v| v.joint).collect(),
        r.q.iter().map(|v| v.value_rad).collect(),
    )
}

/// FK of `version` at coordinates `q` (CIRCULAR): the 24 joint angles in JointId order and the
/// tips by finger number.
async fn fk_q(app: &TestApp, version: &str, joints: &[i32], q: &[f64]) -> proto::ForwardKinematicsResponse {
    app.kinematics()
        .forward_kinematics(proto::ForwardKinematicsRequest {
            model: Some(proto::ModelRef {
                source: Some(proto::model_ref::Source::Version(version.to_owned())),
            }),
            modality: MODALITY_CIRCULAR,
            input: Some(proto::PoseInput {
                angles: Some(Angles::Q(proto::Coordinates {
                    values: joints.iter().zip(q).map(|(j, v)| jv(*j, *v)).collect(),
                })),
            }),
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: true,
        })
        .await
        .expect("FK")
        .into_inner()
}

fn angles_in_joint_order(r: &proto::ForwardKinematicsResponse) -> Vec<f64> {
    let mut theta = vec![f64::NAN; JOINTS];
    for v in &r.joint_angles {
        theta[(v.joint - 1) as usize] = v.value_rad;
    }
    theta
}

fn tip(r: &proto::ForwardKinematicsResponse, finger: i32) -> [f64; 3] {
    let p = r
        .tips
        .iter()
        .find(|t| t.finger == finger)
        .and_then(|t| t.pose.as_ref())
        .and_then(|p| p.position.as_ref())
        .expect("tip");
    [p.x, p.y, p.z]
}

// ---------------------------------------------------------------------------------------------
// Starting sessions

#[tokio::test]
async fn a_session_starts_on_the_latest_version_of_its_side_or_a_named_one() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("S-0001").await;
    let v1 = app.create_model(&p.name, spec(RIGHT, 0.185)).await;
    let v2 = app.create_model(&p.name, spec(LEFT, 0.18)).await;
    let v3 = app.create_model(&p.name, spec(RIGHT, 0.19)).await;

    let mut req = start_request(&p.name, KIND_JOINT_ANGLES);
    req.start_time = at(T0_S);
    let s = app.start_session(req).await;
    let id = s
        .name
        .strip_prefix(&format!("{}/sessions/", p.name))
        .expect("a session name");
    uuid::Uuid::try_parse(id).expect("a UUID");
    assert_eq!(s.model_version, v3.name, "the latest right-hand version");
    assert_eq!(
        (s.side, s.modality, s.sample_kind),
        (RIGHT, MODALITY_CIRCULAR, KIND_JOINT_ANGLES)
    );
    assert_eq!(s.exercise, "fist-open");
    assert_eq!(s.start_time, at(T0_S));
    assert_eq!(s.sample_width, 24);
    assert_eq!(s.state, STATE_OPEN);
    assert_eq!((s.next_seq, s.sample_count, s.last_t_s), (0, 0, 0.0));
    assert!(s.create_time.is_some());
    assert_eq!((&s.close_time, &s.metrics), (&None, &None));
    assert!(s.fingertips.is_empty() && s.imu_sensors.is_empty());
    assert_eq!(app.get_session(&s.name).await, s);

    // The left hand's latest, and a named version (side left out, or given and matching).
    let mut req = start_request(&p.name, KIND_JOINT_ANGLES);
    req.side = LEFT;
    let left = app.start_session(req).await;
    assert_eq!((left.model_version.as_str(), left.side), (v2.name.as_str(), LEFT));
    for side in [0, RIGHT] {
        let mut req = start_request(&p.name, KIND_JOINT_ANGLES);
        req.model_version = v1.name.clone();
        req.side = side;
        let named = app.start_session(req).await;
        assert_eq!((named.model_version.as_str(), named.side), (v1.name.as_str(), RIGHT));
    }

    // Absent start time: now.
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs() as i64;
    let s = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let started = s.start_time.unwrap().seconds;
    assert!((now - 5..=now + 5).contains(&started), "{started} vs {now}");

    // The width follows the kind and the modality.
    let (circular, _) = coordinates(&app, &v3.name, MODALITY_CIRCULAR).await;
    let (index, _) = coordinates(&app, &v3.name, MODALITY_INDEX_EXERCISE).await;
    assert_eq!(circular.len(), 9);
    assert_ne!(index.len(), circular.len());
    for (modality, expected) in [(0, circular.len()), (MODALITY_INDEX_EXERCISE, index.len())] {
        let mut req = start_request(&p.name, KIND_COORDINATES);
        req.modality = modality;
        let s = app.start_session(req).await;
        assert_eq!(s.sample_width as usize, expected, "modality {modality}");
        assert_eq!(s.modality, modality.max(MODALITY_CIRCULAR));
    }
    let mut req = start_request(&p.name, KIND_FINGERTIPS);
    req.fingertips = vec![FINGER_THUMB, FINGER_INDEX];
    let s = app.start_session(req).await;
    assert_eq!(
        (s.sample_width, s.fingertips.clone()),
        (6, vec![FINGER_THUMB, FINGER_INDEX])
    );
    assert_eq!(app.get_session(&s.name).await, s);
    assert_eq!(app.count("sessions").await, 8);
}

#[tokio::test]
async fn a_retried_start_with_the_same_request_id_returns_the_same_session() {
    let app = TestApp::spawn().await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    let request_id = uuid::Uuid::new_v4().to_string();
    let mut req = start_request(&p.name, KIND_JOINT_ANGLES);
    req.request_id = request_id.clone();
    let first = app.start_session(req.clone()).await;
    let audit = app.count("audit_log").await;
    let retry = app.start_session(req.clone()).await;
    assert_eq!(retry, first);
    // Even with other parameters: the id names the first call.
    req.exercise = "pinch".to_owned();
    req.start_time = at(T0_S);
    let retry = app.start_session(req.clone()).await;
    assert_eq!(retry, first);
    assert_eq!(app.count("sessions").await, 1);
    assert_eq!(app.count("audit_log").await, audit, "a retry is not a second write");

    // The same id for another patient of the clinic, or used before for another kind of
    // request, is refused.
    let (other, _) = patient_with_model(&app, "S-0002").await;
    req.parent = other.name.clone();
    let e = app.sessions().start_session(req.clone()).await.unwrap_err();
    assert_field(&e, Code::AlreadyExists, "request_id", "REQUEST_ID_REUSED");
    let patient_id = uuid::Uuid::new_v4().to_string();
    app.patients()
        .create_patient(proto::CreatePatientRequest {
            request_id: patient_id.clone(),
            patient: Some(proto::Patient {
                clinic_reference: "S-0003".to_owned(),
                ..Default::default()
            }),
        })
        .await
        .unwrap();
    req.request_id = patient_id;
    let e = app.sessions().start_session(req).await.unwrap_err();
    assert_field(&e, Code::AlreadyExists, "request_id", "REQUEST_ID_REUSED");
    assert_eq!(app.count("sessions").await, 1);
}

// ---------------------------------------------------------------------------------------------
// Ingest

#[tokio::test]
async fn chunks_sent_ahead_are_acknowledged_in_order_and_streamed_back_bit_for_bit() {
    let app = TestApp::spawn().await;
    let (_, s, mut chunks) = joint_angle_session(&app, 0..6, 50).await;
    // Values whose bits a lossy path would change: -0.0, a subnormal, the largest double below
    // the index MCP's upper limit, an odd fraction.
    let mcp = (INDEX_MCP_FE - 1) as usize;
    chunks[2].values[mcp] = -0.0;
    chunks[2].values[JOINTS + mcp] = 5e-324;
    chunks[2].values[2 * JOINTS + mcp] = f64::from_bits(90f64.to_radians().to_bits() - 1);
    chunks[2].values[3 * JOINTS + mcp] = 1.0 / 3.0;
    let (acks, end) = app.record(chunks.clone()).await;
    assert!(end.is_none(), "{end:?}");
    let expected: Vec<(u64, bool, u64, u32, u32, f64)> = (0..6).map(|k| (k, false, 50 * (k + 1), 0, 0, 0.0)).collect();
    let got: Vec<_> = acks
        .iter()
        .map(|a| {
            (
                a.seq,
                a.replayed,
                a.session_sample_count,
                a.outside_anatomical,
                a.outside_safe,
                a.max_ik_residual_m,
            )
        })
        .collect();
    assert_eq!(got, expected);

    let session = app.get_session(&s.name).await;
    assert_eq!((session.next_seq, session.sample_count), (6, 300));
    assert_eq!(session.last_t_s.to_bits(), chunks[5].t_s[49].to_bits());
    assert_eq!(session.state, STATE_OPEN);

    let back = app.samples(&s.name, 0).await.unwrap();
    assert_eq!(
        back.iter().map(|c| c.seq).collect::<Vec<_>>(),
        (0..6).collect::<Vec<_>>()
    );
    for (sent, got) in chunks.iter().zip(&back) {
        assert_eq!(bits(&got.t_s), bits(&sent.t_s), "chunk {}", sent.seq);
        assert_eq!(bits(&got.values), bits(&sent.values), "chunk {}", sent.seq);
        assert_eq!(
            bits(&got.joint_angles),
            bits(&sent.values),
            "joint angles are the values"
        );
        assert_eq!(got.outside_anatomical, vec![0; 50]);
        assert_eq!(got.outside_safe, vec![0; 50]);
        assert!(got.ik_residual_m.is_empty());
    }
    // From a later seq; past the end, nothing.
    let tail = app.samples(&s.name, 4).await.unwrap();
    assert_eq!(tail, back[4..].to_vec());
    assert!(app.samples(&s.name, 6).await.unwrap().is_empty());
    assert_eq!(
        app.count("session_chunks").await,
        6,
        "one blob per chunk, not a row per sample"
    );

    // More than one read page of chunks (the server reads 32 at a time).
    let more = joint_angle_chunks(&s.name, 6..70, 3);
    let more: Vec<_> = more
        .into_iter()
        .map(|mut c| {
            c.t_s.iter_mut().for_each(|t| *t += 10.0);
            c
        })
        .collect();
    let (acks, end) = app.record(more.clone()).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(acks.len(), 64);
    let (seqs, t, values) = stored(&app, &s.name).await;
    assert_eq!(seqs, (0..70).collect::<Vec<_>>());
    let all: Vec<_> = chunks.into_iter().chain(more).collect();
    let (sent_t, sent_values) = joined(&all);
    assert_eq!((bits(&t), bits(&values)), (bits(&sent_t), bits(&sent_values)));
    assert_eq!(app.get_session(&s.name).await.sample_count, 300 + 64 * 3);
}

#[tokio::test]
async fn samples_outside_the_limits_are_kept_and_flagged_not_clipped() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("S-0001").await;
    let mut with_safe = spec(RIGHT, 0.185);
    with_safe.safe_limits = vec![proto::JointLimit {
        joint: INDEX_PIP,
        lower_rad: 0.0,
        upper_rad: 0.5,
    }];
    app.create_model(&p.name, with_safe).await;
    let s = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let (pip, dip) = ((INDEX_PIP - 1) as usize, (INDEX_DIP - 1) as usize);
    let (t, mut values) = joint_angle_samples(0.0, 5);
    for i in 0..5 {
        values[i * JOINTS + pip] = 0.25;
    }
    // 1: PIP beyond its safe limit (within its anatomical one, 92.5 deg); 2: DIP beyond its
    // anatomical limit (80 deg; no safe limit, so beyond the safe range too); 3: PIP at -pi; 4:
    // both.
    values[JOINTS + pip] = 1.0;
    values[2 * JOINTS + dip] = 3.0;
    values[3 * JOINTS + pip] = -std::f64::consts::PI;
    values[4 * JOINTS + pip] = 1.0;
    values[4 * JOINTS + dip] = std::f64::consts::PI;
    let (acks, end) = app
        .record(vec![session_chunk(&s.name, 0, t.clone(), values.clone())])
        .await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!((acks[0].outside_anatomical, acks[0].outside_safe), (3, 4));

    let back = app.samples(&s.name, 0).await.unwrap();
    assert_eq!(bits(&back[0].values), bits(&values), "kept as sent, not clipped");
    assert_eq!(bits(&back[0].joint_angles), bits(&values));
    let (p_bit, d_bit) = (1u32 << pip, 1u32 << dip);
    assert_eq!(back[0].outside_anatomical, vec![0, 0, d_bit, p_bit, d_bit]);
    assert_eq!(back[0].outside_safe, vec![0, p_bit, d_bit, p_bit, p_bit | d_bit]);

    // A resend is acknowledged with the stored chunk's flags.
    let (acks, end) = app.record(vec![session_chunk(&s.name, 0, t, values)]).await;
    assert!(end.is_none(), "{end:?}");
    assert!(acks[0].replayed);
    assert_eq!((acks[0].outside_anatomical, acks[0].outside_safe), (3, 4));
    assert_eq!(app.get_session(&s.name).await.sample_count, 5);
}

#[tokio::test]
async fn coordinates_become_the_joint_angles_of_the_models_couplings() {
    let app = TestApp::spawn().await;
    let (p, v) = patient_with_model(&app, "S-0001").await;
    let s = app.start_session(start_request(&p.name, KIND_COORDINATES)).await;
    let (joints, centre) = coordinates(&app, &v.name, MODALITY_CIRCULAR).await;
    assert_eq!(s.sample_width as usize, joints.len());
    let n = 4;
    let chunks: Vec<_> = (0..2u64)
        .map(|seq| {
            let t: Vec<f64> = (0..n).map(|i| (seq as usize * n + i) as f64 * 0.01).collect();
            let values = t
                .iter()
                .flat_map(|ti| {
                    centre
                        .iter()
                        .enumerate()
                        .map(move |(k, c)| c + 0.02 * (3.0 * ti + k as f64).sin())
                })
                .collect();
            session_chunk(&s.name, seq, t, values)
        })
        .collect();
    let (acks, end) = app.record(chunks.clone()).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(acks.len(), 2);
    let back = app.samples(&s.name, 0).await.unwrap();
    for (sent, got) in chunks.iter().zip(&back) {
        assert_eq!(bits(&got.values), bits(&sent.values));
        assert_eq!(got.joint_angles.len(), n * JOINTS);
        for (i, q) in sent.values.chunks(joints.len()).enumerate() {
            let fk = fk_q(&app, &v.name, &joints, q).await;
            assert_eq!(
                bits(&got.joint_angles[i * JOINTS..(i + 1) * JOINTS]),
                bits(&angles_in_joint_order(&fk)),
                "chunk {} sample {i}: the coupling's joint angles",
                sent.seq
            );
        }
        assert_eq!(got.outside_anatomical, vec![0; n]);
    }
}

#[tokio::test]
async fn fingertip_samples_are_solved_by_ik_with_their_residual() {
    let app = TestApp::spawn().await;
    let (p, v) = patient_with_model(&app, "S-0001").await;
    let mut req = start_request(&p.name, KIND_FINGERTIPS);
    req.fingertips = vec![FINGER_INDEX];
    let s = app.start_session(req).await;
    let (joints, centre) = coordinates(&app, &v.name, MODALITY_CIRCULAR).await;
    let mut t = Vec::new();
    let mut values = Vec::new();
    for i in 0..4 {
        let q: Vec<f64> = centre.iter().map(|c| c + 0.03 * i as f64).collect();
        let fk = fk_q(&app, &v.name, &joints, &q).await;
        t.push(0.02 * i as f64);
        values.extend(tip(&fk, FINGER_INDEX));
    }
    let (acks, end) = app
        .record(vec![session_chunk(&s.name, 0, t.clone(), values.clone())])
        .await;
    assert!(end.is_none(), "{end:?}");
    let back = app.samples(&s.name, 0).await.unwrap();
    assert_eq!(bits(&back[0].values), bits(&values));
    assert_eq!(bits(&back[0].t_s), bits(&t));
    let residuals = &back[0].ik_residual_m;
    assert_eq!(residuals.len(), 4);
    // Reachable targets: solved to the fingertip IK's tolerance (0.01 mm).
    assert!(residuals.iter().all(|r| (0.0..1e-5).contains(r)), "{residuals:?}");
    let max = residuals.iter().copied().fold(0.0, f64::max);
    assert_eq!(acks[0].max_ik_residual_m.to_bits(), max.to_bits());
    assert_eq!(back[0].joint_angles.len(), 4 * JOINTS);
    // The stored joint angles put the tip where it was asked.
    for (i, target) in values.chunks(3).enumerate() {
        let theta = &back[0].joint_angles[i * JOINTS..(i + 1) * JOINTS];
        let fk = app
            .kinematics()
            .forward_kinematics(proto::ForwardKinematicsRequest {
                model: Some(proto::ModelRef {
                    source: Some(proto::model_ref::Source::Version(v.name.clone())),
                }),
                modality: MODALITY_CIRCULAR,
                input: Some(proto::PoseInput {
                    angles: Some(Angles::Joints(proto::JointAngles {
                        values: theta.iter().enumerate().map(|(j, a)| jv(j as i32 + 1, *a)).collect(),
                    })),
                }),
                clamp: false,
                include_joint_frames: false,
                include_joint_angles: false,
            })
            .await
            .expect("FK of the stored angles")
            .into_inner();
        let reached = tip(&fk, FINGER_INDEX);
        let d = (0..3).map(|k| (reached[k] - target[k]).powi(2)).sum::<f64>().sqrt();
        assert!(d < 1e-5, "sample {i}: {d} m from the target");
    }
}

#[tokio::test]
async fn a_fingertip_session_resumed_on_a_new_stream_is_solved_as_in_one_stream() {
    let app = TestApp::spawn().await;
    let (p, v) = patient_with_model(&app, "S-0001").await;
    let (joints, centre) = coordinates(&app, &v.name, MODALITY_CIRCULAR).await;
    // A slow flexion of the index finger, 4 chunks of 5 samples.
    let mut t = Vec::new();
    let mut values = Vec::new();
    for i in 0..20 {
        let q: Vec<f64> = centre.iter().map(|c| c - 0.1 + 0.01 * i as f64).collect();
        let fk = fk_q(&app, &v.name, &joints, &q).await;
        t.push(0.02 * i as f64);
        values.extend(tip(&fk, FINGER_INDEX));
    }
    let chunks = |session: &str| -> Vec<proto::SessionChunk> {
        (0..4)
            .map(|k| {
                session_chunk(
                    session,
                    k as u64,
                    t[5 * k..5 * (k + 1)].to_vec(),
                    values[15 * k..15 * (k + 1)].to_vec(),
                )
            })
            .collect()
    };
    let start = || {
        let mut req = start_request(&p.name, KIND_FINGERTIPS);
        req.fingertips = vec![FINGER_INDEX];
        req
    };
    let whole = app.start_session(start()).await;
    let (acks, end) = app.record(chunks(&whole.name)).await;
    assert!(end.is_none() && acks.len() == 4, "{acks:?} {end:?}");
    // The same samples, the stream cut after chunk 1 and the rest sent on a new one.
    let resumed = app.start_session(start()).await;
    let mut parts = chunks(&resumed.name);
    let rest = parts.split_off(2);
    for part in [parts, rest] {
        let (acks, end) = app.record(part).await;
        assert!(end.is_none() && acks.len() == 2, "{acks:?} {end:?}");
    }
    let angles = |chunks: Vec<proto::SessionSamples>| -> Vec<u64> {
        chunks.iter().flat_map(|c| bits(&c.joint_angles)).collect()
    };
    let one = angles(app.samples(&whole.name, 0).await.unwrap());
    let two = angles(app.samples(&resumed.name, 0).await.unwrap());
    assert_eq!(one.len(), 20 * JOINTS);
    // The IK of chunk 2 starts from the last stored sample in both: the same angles, bit for bit.
    let first_difference = one.iter().zip(&two).position(|(a, b)| a != b);
    assert_eq!(
        first_difference.map(|i| i / JOINTS),
        None,
        "first sample whose angles differ"
    );
}

#[tokio::test]
async fn a_resent_chunk_is_acknowledged_again_and_not_stored_twice() {
    let app = TestApp::spawn().await;
    let (_, s, chunks) = joint_angle_session(&app, 0..4, 20).await;
    let (acks, end) = app.record(chunks[..3].to_vec()).await;
    assert!(end.is_none() && acks.len() == 3, "{end:?}");
    let audit = app.count("audit_log").await;

    // A new stream resends 1 and 2 (their acks were lost, say), then 3 is new; and 3 is resent
    // on the same stream.
    let resend = vec![
        chunks[1].clone(),
        chunks[2].clone(),
        chunks[3].clone(),
        chunks[3].clone(),
    ];
    let (acks, end) = app.record(resend).await;
    assert!(end.is_none(), "{end:?}");
    let got: Vec<(u64, bool, u64)> = acks
        .iter()
        .map(|a| (a.seq, a.replayed, a.session_sample_count))
        .collect();
    assert_eq!(got, vec![(1, true, 60), (2, true, 60), (3, false, 80), (3, true, 80)]);
    assert_eq!(app.count("session_chunks").await, 4);
    assert_eq!(app.count("audit_log").await, audit + 1, "only chunk 3 was written");
    let session = app.get_session(&s.name).await;
    assert_eq!((session.next_seq, session.sample_count), (4, 80));
    let (seqs, t, values) = stored(&app, &s.name).await;
    assert_eq!(seqs, vec![0, 1, 2, 3], "one copy of each chunk");
    let (sent_t, sent_values) = joined(&chunks);
    assert_eq!((bits(&t), bits(&values)), (bits(&sent_t), bits(&sent_values)));

    // The same seq with other content: ABORTED, and the stored chunk stays as it was. One value
    // differing only in its sign bit (0.0 vs -0.0) is other content.
    let before = app.counts().await;
    let mut zero = chunks[1].clone();
    zero.values[0] = 0.0;
    let mut minus_zero = zero.clone();
    minus_zero.values[0] = -0.0;
    let mut later = chunks[2].clone();
    later.t_s[19] += 1e-9;
    let mut shorter = chunks[2].clone();
    shorter.t_s.pop();
    shorter.values.truncate(19 * JOINTS);
    for (case, sent) in [
        ("-0.0", minus_zero),
        ("a later time", later),
        ("fewer samples", shorter),
    ] {
        let (acks, end) = app.record(vec![chunks[0].clone(), sent]).await;
        assert_eq!(acks.len(), 1, "{case}: chunk 0 is a plain resend");
        assert!(acks[0].replayed, "{case}");
        let e = end.unwrap_or_else(|| panic!("{case}: accepted"));
        assert_field(&e, Code::Aborted, "seq", "CHUNK_CONFLICT");
        assert_eq!(app.counts().await, before, "{case}: nothing stored");
    }
    let (_, t2, values2) = stored(&app, &s.name).await;
    assert_eq!((bits(&t2), bits(&values2)), (bits(&sent_t), bits(&sent_values)));
}

#[tokio::test]
async fn a_stream_resending_what_another_stream_stored_goes_on_after_it() {
    // The client's old connection may still be storing chunks when it resumes on a new one.
    let app = TestApp::spawn().await;
    let (_, s, chunks) = joint_angle_session(&app, 0..5, 10).await;
    let (acks, end) = app.record(chunks[..1].to_vec()).await;
    assert!(end.is_none() && acks.len() == 1, "{end:?}");
    let (tx, mut b) = try_record_stream(&app, 8).await.unwrap();
    tx.send(chunks[0].clone()).await.unwrap();
    let ack = b.message().await.unwrap().expect("an ack");
    assert_eq!((ack.seq, ack.replayed), (0, true));
    // Another stream stores 1 and 2 while this one is open.
    let (acks, end) = app.record(chunks[1..3].to_vec()).await;
    assert!(end.is_none() && acks.len() == 2, "{end:?}");
    for c in &chunks[1..] {
        tx.send(c.clone()).await.unwrap();
    }
    drop(tx);
    let mut got = Vec::new();
    loop {
        match b.message().await {
            Ok(Some(a)) => got.push((a.seq, a.replayed, a.session_sample_count)),
            Ok(None) => break,
            Err(e) => panic!("after {got:?}: {e:?}"),
        }
    }
    assert_eq!(got, vec![(1, true, 30), (2, true, 30), (3, false, 40), (4, false, 50)]);
    let (seqs, t, values) = stored(&app, &s.name).await;
    assert_eq!(seqs, vec![0, 1, 2, 3, 4]);
    let (sent_t, sent_values) = joined(&chunks);
    assert_eq!((bits(&t), bits(&values)), (bits(&sent_t), bits(&sent_values)));
}

#[tokio::test]
async fn a_seq_gap_is_failed_precondition_naming_the_next_seq() {
    let app = TestApp::spawn().await;
    let (_, s, chunks) = joint_angle_session(&app, 0..6, 10).await;
    let before = app.counts().await;
    let (acks, end) = app.record(vec![chunks[1].clone()]).await;
    assert!(acks.is_empty());
    let e = end.expect("a gap before the first chunk");
    assert_field(&e, Code::FailedPrecondition, "seq", "SEQ_GAP");
    assert_eq!(metadata(&e, "next_seq").as_deref(), Some("0"));
    assert_eq!(app.counts().await, before);

    // 0 and 1, then 3: the stream ends at 3 with next_seq 2, and 4 (sent ahead) is not read.
    let (acks, end) = app
        .record(vec![
            chunks[0].clone(),
            chunks[1].clone(),
            chunks[3].clone(),
            chunks[4].clone(),
        ])
        .await;
    assert_eq!(acks.iter().map(|a| a.seq).collect::<Vec<_>>(), vec![0, 1]);
    let e = end.expect("a gap");
    assert_field(&e, Code::FailedPrecondition, "seq", "SEQ_GAP");
    assert!(e.message().contains("seq 3"), "{e:?}");
    assert_eq!(metadata(&e, "next_seq").as_deref(), Some("2"));
    let session = app.get_session(&s.name).await;
    assert_eq!((session.next_seq, session.sample_count), (2, 20));
    assert_eq!(app.count("session_chunks").await, 2);
}

#[tokio::test]
async fn a_dropped_connection_resumes_at_next_seq_in_a_new_stream() {
    // One stream per clinic: a new stream opens only once the server has let go of the old one.
    let app = TestApp::spawn_with(|c| c.max_streams_per_clinic = 1).await;
    let (_, s, chunks) = joint_angle_session(&app, 0..8, 25).await;

    let channel = app.connect().await;
    let auth = handmodel::client::BearerAuth::new(&app.key).unwrap();
    let mut client = proto::session_service_client::SessionServiceClient::with_interceptor(channel, auth);
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let mut acks = client
        .record_samples(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    for c in &chunks[..3] {
        tx.send(c.clone()).await.unwrap();
    }
    for seq in 0..3 {
        assert_eq!(acks.message().await.unwrap().unwrap().seq, seq);
    }
    // Two more go out, then the connection drops before their acks are read.
    for c in &chunks[3..5] {
        tx.send(c.clone()).await.unwrap();
    }
    drop((tx, acks, client));

    let (tx, mut acks) = open_record_stream(&app).await;
    let session = app.get_session(&s.name).await;
    let next = session.next_seq;
    assert!(
        (3..=5).contains(&next),
        "acknowledged chunks are stored, unsent ones are not: {next}"
    );
    assert_eq!(session.sample_count, 25 * next);
    assert_eq!(session.last_t_s.to_bits(), chunks[next as usize - 1].t_s[24].to_bits());
    for c in &chunks[next as usize..] {
        tx.send(c.clone()).await.unwrap();
    }
    drop(tx);
    let mut got = Vec::new();
    while let Some(a) = acks.message().await.unwrap() {
        got.push((a.seq, a.replayed, a.session_sample_count));
    }
    let expected: Vec<_> = (next..8).map(|k| (k, false, 25 * (k + 1))).collect();
    assert_eq!(got, expected);
    drop(acks);

    // The ingest stream's slot is released just after its last ack.
    let mut back = app.samples(&s.name, 0).await;
    for _ in 0..500 {
        match &back {
            Err(e) if reason_of(e) == "TOO_MANY_STREAMS" => tokio::time::sleep(Duration::from_millis(20)).await,
            _ => break,
        }
        back = app.samples(&s.name, 0).await;
    }
    let back = back.unwrap();
    assert_eq!(
        back.iter().map(|c| c.seq).collect::<Vec<_>>(),
        (0..8).collect::<Vec<_>>()
    );
    let (sent_t, sent_values) = joined(&chunks);
    let t: Vec<f64> = back.iter().flat_map(|c| c.t_s.clone()).collect();
    let values: Vec<f64> = back.iter().flat_map(|c| c.values.clone()).collect();
    assert_eq!((bits(&t), bits(&values)), (bits(&sent_t), bits(&sent_values)));
    assert_eq!(app.count("session_chunks").await, 8);
}

/// The events at WARN or above seen on the thread it is the default subscriber of: a
/// `#[tokio::test]` runs the server's tasks on its one thread.
#[derive(Clone, Default)]
struct Warnings(std::sync::Arc<std::sync::Mutex<Vec<String>>>);

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for Warnings {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        if *event.metadata().level() <= tracing::Level::WARN {
            let mut fields = String::new();
            event.record(&mut |field: &tracing::field::Field, value: &dyn std::fmt::Debug| {
                fields.push_str(&format!("{}={value:?} ", field.name()));
            });
            if let Ok(mut seen) = self.0.lock() {
                seen.push(format!(
                    "{} {}: {fields}",
                    event.metadata().level(),
                    event.metadata().target()
                ));
            }
        }
    }
}

#[tokio::test]
async fn a_shutdown_during_an_ingest_keeps_every_acknowledged_chunk_and_a_consistent_session() {
    use tracing_subscriber::layer::SubscriberExt;
    let warnings = Warnings::default();
    let _log = tracing::subscriber::set_default(tracing_subscriber::registry().with(warnings.clone()));
    let mut app = TestApp::spawn().await;
    let (_, _, chunks) = joint_angle_session(&app, 0..40, 200).await;
    // Room for every chunk: the sends below never wait for the server (which stops reading once
    // its unread acks pile up).
    let (tx, mut acks) = try_record_stream(&app, 64).await.unwrap();
    for c in &chunks[..10] {
        tx.send(c.clone()).await.unwrap();
    }
    let mut acked = Vec::new();
    for _ in 0..3 {
        acked.push(acks.message().await.unwrap().unwrap().seq);
    }
    app.begin_shutdown();
    // The call in flight goes on: more chunks, then the client goes away without reading on
    // (its worker may still be committing when the connection drops).
    for c in &chunks[10..] {
        tx.send(c.clone()).await.unwrap();
    }
    drop((tx, acks));
    app.wait_for_clean_exit().await;

    let pool = app.db().await;
    let integrity: String = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(integrity, "ok");
    let seqs: Vec<i64> = sqlx::query_scalar("SELECT seq FROM session_chunks ORDER BY seq")
        .fetch_all(&pool)
        .await
        .unwrap();
    let (next_seq, sample_count): (i64, i64) = sqlx::query_as("SELECT next_seq, sample_count FROM sessions")
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    // Stored chunks are 0..next_seq without a gap, the count matches them, and every
    // acknowledged chunk is among them.
    assert_eq!(seqs, (0..next_seq).collect::<Vec<_>>());
    assert_eq!(sample_count, 200 * next_seq);
    assert_eq!(acked, (0..acked.len() as u64).collect::<Vec<_>>(), "acks in order");
    assert!(
        acked.len() as i64 <= next_seq,
        "acked {} chunks, stored {next_seq}",
        acked.len()
    );
    // And nothing went wrong on the way: no store failure, no grace period running out.
    let seen = warnings.0.lock().map(|w| w.clone()).unwrap_or_default();
    assert!(seen.is_empty(), "the server warned: {seen:#?}");
}

type ChunkSender = tokio::sync::mpsc::Sender<proto::SessionChunk>;

/// A RecordSamples stream whose chunks are sent through a channel of `capacity`, and its acks.
async fn try_record_stream(
    app: &TestApp,
    capacity: usize,
) -> Result<(ChunkSender, tonic::Streaming<proto::ChunkAck>), tonic::Status> {
    let (tx, rx) = tokio::sync::mpsc::channel(capacity);
    let acks = app.sessions().record_samples(ReceiverStream::new(rx)).await?;
    Ok((tx, acks.into_inner()))
}

/// A new RecordSamples stream on the app's connection, retried while the clinic's one stream
/// slot is still taken (up to 10 s): its sender and its acks.
async fn open_record_stream(app: &TestApp) -> (ChunkSender, tonic::Streaming<proto::ChunkAck>) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    loop {
        match try_record_stream(app, 16).await {
            Ok(opened) => return opened,
            Err(e) => {
                assert_reason(&e, Code::ResourceExhausted, "TOO_MANY_STREAMS");
                assert!(
                    tokio::time::Instant::now() < deadline,
                    "the dropped stream was never released"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Clients that go silent: idle limit, deadline, keepalive

/// The status that ends `acks` once it has nothing more to say (a guard of 30 s against a stream
/// that never ends, far beyond the limits under test).
async fn end_of(acks: &mut tonic::Streaming<proto::ChunkAck>) -> tonic::Status {
    let end = tokio::time::timeout(Duration::from_secs(30), acks.message())
        .await
        .expect("the server ends the silent stream");
    match end {
        Ok(message) => panic!("expected the stream to fail, got {message:?}"),
        Err(status) => status,
    }
}

/// A patient "S-0001" with a model, a JOINT_ANGLES session of it, and that session's chunks
/// `seqs` of `per_chunk` samples each (not sent).
async fn joint_angle_session(
    app: &TestApp,
    seqs: std::ops::Range<u64>,
    per_chunk: usize,
) -> (proto::Patient, proto::Session, Vec<proto::SessionChunk>) {
    let (p, _) = patient_with_model(app, "S-0001").await;
    let s = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let chunks = joint_angle_chunks(&s.name, seqs, per_chunk);
    (p, s, chunks)
}

/// Records one more chunk on a new stream of the same clinic, opened at the first try (the ended
/// stream's slot is free by the time its end is seen), and returns its ack.
async fn resume_with(app: &TestApp, chunk: proto::SessionChunk) -> proto::ChunkAck {
    let (tx, mut acks) = try_record_stream(app, 16)
        .await
        .expect("the clinic's only stream slot was released");
    tx.send(chunk).await.unwrap();
    drop(tx);
    let ack = acks.message().await.unwrap().expect("an ack");
    assert!(acks.message().await.unwrap().is_none(), "the stream ends OK");
    ack
}

#[tokio::test]
async fn a_silent_ingest_stream_ends_at_the_idle_limit_frees_its_slot_and_keeps_its_acked_chunks() {
    let app = TestApp::spawn_with(|c| {
        c.max_streams_per_clinic = 1;
        c.stream_idle_timeout_s = 1;
    })
    .await;
    let (_, s, chunks) = joint_angle_session(&app, 0..2, 25).await;

    let (tx, mut acks) = try_record_stream(&app, 16).await.unwrap();
    tx.send(chunks[0].clone()).await.unwrap();
    let ack = acks.message().await.unwrap().expect("the first ack");
    assert_eq!((ack.seq, ack.session_sample_count), (0, 25));
    // The client keeps its stream open and sends nothing more (its sender `tx` stays alive).
    let end = end_of(&mut acks).await;
    assert_reason(&end, Code::DeadlineExceeded, "STREAM_IDLE_TIMEOUT");
    assert_eq!(metadata(&end, "idle_timeout_ms").as_deref(), Some("1000"));
    assert_eq!(metadata(&end, "idle_side").as_deref(), Some("request"));
    assert!(
        end.message().contains("request stream sent no message"),
        "{}",
        end.message()
    );

    // The session stays open with the acknowledged chunk, and a new stream goes on after it.
    let session = app.get_session(&s.name).await;
    assert_eq!(
        (session.state, session.next_seq, session.sample_count),
        (STATE_OPEN, 1, 25)
    );
    let ack = resume_with(&app, chunks[1].clone()).await;
    assert_eq!((ack.seq, ack.replayed, ack.session_sample_count), (1, false, 50));
    let (seqs, t, values) = stored(&app, &s.name).await;
    assert_eq!(seqs, vec![0, 1]);
    let (sent_t, sent_values) = joined(&chunks);
    assert_eq!((bits(&t), bits(&values)), (bits(&sent_t), bits(&sent_values)));
    drop(tx);
}

/// A revoked key ends the ingest stream it opened within the key cache TTL, long before the idle
/// limit: the stream stops accepting chunks, and what it acknowledged stays stored.
#[tokio::test]
async fn a_revoked_key_ends_its_open_ingest_stream() {
    let app = TestApp::spawn_with(|c| c.key_cache_ttl_ms = 300).await;
    let (_, s, chunks) = joint_angle_session(&app, 0..2, 25).await;
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let key = app.new_key(&store, clinic, Role::ReadWrite).await;
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let mut acks = app
        .client_as(&key)
        .sessions()
        .record_samples(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(chunks[0].clone()).await.unwrap();
    assert_eq!(acks.message().await.unwrap().expect("the first ack").seq, 0);
    handmodel::store::TenancyRepository::revoke_api_key(&store, key_id(&key))
        .await
        .expect("revoked");
    let revoked = std::time::Instant::now();
    // The client keeps its stream open and silent: the server ends it (the idle limit is 60 s).
    let end = end_of(&mut acks).await;
    assert_reason(&end, Code::Unauthenticated, "UNAUTHENTICATED");
    assert!(end.message().contains("revoked"), "{}", end.message());
    assert!(
        revoked.elapsed() < Duration::from_secs(30),
        "ended by the revocation, not a timer"
    );
    let _ = tx.send(chunks[1].clone()).await;
    drop(tx);
    assert_eq!(stored(&app, &s.name).await.0, vec![0], "nothing after the revocation");
    store.close().await;
}

#[tokio::test]
async fn a_client_deadline_that_passes_while_a_stream_is_idle_ends_it_and_frees_its_slot() {
    // The idle limit (60 s by default) is far off: the client's 1 s deadline ends the stream.
    let app = TestApp::spawn_with(|c| c.max_streams_per_clinic = 1).await;
    let (_, s, chunks) = joint_angle_session(&app, 0..2, 25).await;

    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let mut req = tonic::Request::new(ReceiverStream::new(rx));
    req.metadata_mut().insert("grpc-timeout", "1S".parse().unwrap());
    let mut acks = app.sessions().record_samples(req).await.unwrap().into_inner();
    tx.send(chunks[0].clone()).await.unwrap();
    assert_eq!(acks.message().await.unwrap().expect("the first ack").seq, 0);
    let end = end_of(&mut acks).await;
    assert_reason(&end, Code::DeadlineExceeded, "DEADLINE_EXCEEDED");

    let ack = resume_with(&app, chunks[1].clone()).await;
    assert_eq!((ack.seq, ack.session_sample_count), (1, 50));
    assert_eq!(stored(&app, &s.name).await.0, vec![0, 1]);
    drop(tx);
}

/// A session streams for as long as it records: the server's request timeout bounds one call's
/// work, not an ingest stream that keeps delivering chunks (the idle limit and keepalive end a
/// vanished client's stream instead).
#[tokio::test]
async fn an_ingest_stream_outlives_the_servers_request_timeout_while_chunks_keep_coming() {
    let app = TestApp::spawn_with(|c| {
        c.request_timeout_s = 1;
        c.stream_idle_timeout_s = 2;
    })
    .await;
    let (_, s, chunks) = joint_angle_session(&app, 0..4, 25).await;
    let (tx, mut acks) = try_record_stream(&app, 16).await.unwrap();
    for (i, chunk) in chunks.iter().enumerate() {
        if i > 0 {
            // 0.8 s apart: each gap is under the idle limit, all of them over the request timeout.
            tokio::time::sleep(std::time::Duration::from_millis(800)).await;
        }
        tx.send(chunk.clone()).await.unwrap();
        let ack = acks.message().await.unwrap().expect("an ack");
        assert_eq!((ack.seq, ack.session_sample_count), (i as u64, 25 * (i as u64 + 1)));
    }
    drop(tx);
    assert!(acks.message().await.unwrap().is_none(), "the stream ends OK");
    assert_eq!(stored(&app, &s.name).await.0, vec![0, 1, 2, 3]);
}

/// A TCP relay to the server that can go silent without closing anything, as a client whose
/// network vanished does (no FIN, no RST): the frozen relay neither reads nor writes again.
async fn silent_relay(server: std::net::SocketAddr) -> (std::net::SocketAddr, tokio::sync::watch::Sender<bool>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (freeze, frozen) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        while let Ok((client, _)) = listener.accept().await {
            let Ok(upstream) = tokio::net::TcpStream::connect(server).await else {
                return;
            };
            let (client_read, client_write) = client.into_split();
            let (upstream_read, upstream_write) = upstream.into_split();
            tokio::spawn(pump(client_read, upstream_write, frozen.clone()));
            tokio::spawn(pump(upstream_read, client_write, frozen.clone()));
        }
    });
    (addr, freeze)
}

/// Copies `from` to `to` until either closes; once frozen, holds both open and idle for good.
async fn pump(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    mut frozen: tokio::sync::watch::Receiver<bool>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut buf = vec![0u8; 16 * 1024];
    loop {
        let read = tokio::select! {
            _ = frozen.wait_for(|f| *f) => None,
            read = from.read(&mut buf) => Some(read),
        };
        match read {
            None => std::future::pending::<()>().await,
            Some(read) => match read {
                Ok(0) | Err(_) => return,
                Ok(n) => {
                    if to.write_all(&buf[..n]).await.is_err() {
                        return;
                    }
                }
            },
        }
    }
}

#[tokio::test]
async fn a_client_that_vanishes_is_dropped_by_keepalive_and_its_slot_freed() {
    // No idle limit: only the HTTP/2 keepalive pings can find out that the client is gone.
    let app = TestApp::spawn_with(|c| {
        c.max_streams_per_clinic = 1;
        c.stream_idle_timeout_s = 0;
        c.http2_keepalive_interval_s = 1;
        c.http2_keepalive_timeout_s = 1;
    })
    .await;
    let (_, s, chunks) = joint_angle_session(&app, 0..2, 25).await;

    let (relay, freeze) = silent_relay(app.addr).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{relay}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let auth = handmodel::client::BearerAuth::new(&app.key).unwrap();
    let mut client = proto::session_service_client::SessionServiceClient::with_interceptor(channel, auth);
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    let mut acks = client
        .record_samples(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    tx.send(chunks[0].clone()).await.unwrap();
    assert_eq!(acks.message().await.unwrap().expect("the first ack").seq, 0);
    freeze.send(true).unwrap();

    // The server's unanswered ping closes the connection; the clinic's next stream opens.
    let (tx2, mut acks2) = open_record_stream(&app).await;
    tx2.send(chunks[1].clone()).await.unwrap();
    drop(tx2);
    let ack = acks2.message().await.unwrap().expect("an ack");
    assert_eq!((ack.seq, ack.session_sample_count), (1, 50));
    assert_eq!(stored(&app, &s.name).await.0, vec![0, 1]);
    drop((tx, acks, client));
}

// ---------------------------------------------------------------------------------------------
// Closing, reading, listing

#[tokio::test]
async fn close_is_idempotent_and_a_closed_session_takes_no_new_chunk() {
    let app = TestApp::spawn().await;
    let (p, s, chunks) = joint_angle_session(&app, 0..3, 30).await;
    let (acks, end) = app.record(chunks[..2].to_vec()).await;
    assert!(end.is_none() && acks.len() == 2, "{end:?}");
    let close = |name: &str| {
        let mut c = app.sessions();
        let name = name.to_owned();
        async move {
            c.close_session(proto::CloseSessionRequest { name })
                .await
                .map(tonic::Response::into_inner)
        }
    };
    let open = app.get_session(&s.name).await;
    let closed = close(&s.name).await.unwrap();
    assert_eq!(closed.state, STATE_CLOSED);
    assert!(closed.close_time.is_some() && closed.metrics.is_some(), "{closed:?}");
    assert_eq!((closed.next_seq, closed.sample_count), (2, 60));
    assert_eq!(closed.last_t_s.to_bits(), chunks[1].t_s[29].to_bits());
    assert_eq!(
        proto::Session {
            state: STATE_OPEN,
            close_time: None,
            metrics: None,
            ..closed.clone()
        },
        open,
        "closing changes the state, the close time and the metrics only"
    );
    assert_eq!(app.get_session(&s.name).await, closed);
    let audit = app.count("audit_log").await;
    assert_eq!(
        close(&s.name).await.unwrap(),
        closed,
        "closing again returns it unchanged"
    );
    assert_eq!(app.count("audit_log").await, audit);

    // A new chunk is refused; a resend of a stored one is still acknowledged.
    let before = app.counts().await;
    let (acks, end) = app.record(vec![chunks[2].clone()]).await;
    assert!(acks.is_empty());
    let e = end.expect("a closed session");
    assert_reason(&e, Code::FailedPrecondition, "SESSION_CLOSED");
    assert!(e.message().contains(s.name.rsplit('/').next().unwrap()), "{e:?}");
    let (acks, end) = app.record(vec![chunks[1].clone()]).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(
        (acks[0].seq, acks[0].replayed, acks[0].session_sample_count),
        (1, true, 60)
    );
    assert_eq!(app.counts().await, before);
    let (seqs, _, _) = stored(&app, &s.name).await;
    assert_eq!(seqs, vec![0, 1]);

    // A stream open while the session closes takes no new chunk after the close.
    let other = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let chunks = joint_angle_chunks(&other.name, 0..2, 10);
    let (tx, mut open_stream) = try_record_stream(&app, 8).await.unwrap();
    tx.send(chunks[0].clone()).await.unwrap();
    assert_eq!(open_stream.message().await.unwrap().expect("an ack").seq, 0);
    let closed_other = close(&other.name).await.unwrap();
    assert_eq!((closed_other.state, closed_other.sample_count), (STATE_CLOSED, 10));
    tx.send(chunks[1].clone()).await.unwrap();
    let e = open_stream.message().await.expect_err("a chunk after the close");
    assert_reason(&e, Code::FailedPrecondition, "SESSION_CLOSED");
    assert_eq!(app.get_session(&other.name).await, closed_other);

    // An empty session closes too.
    let empty = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let closed = close(&empty.name).await.unwrap();
    assert_eq!(
        (closed.state, closed.sample_count, closed.next_seq),
        (STATE_CLOSED, 0, 0)
    );
}

#[tokio::test]
async fn sessions_list_newest_first_in_pages_within_a_time_range() {
    let app = TestApp::spawn().await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    let (other, _) = patient_with_model(&app, "S-0002").await;
    app.start_session(start_request(&other.name, KIND_JOINT_ANGLES)).await;
    // Hours 0..5, hour 2 twice (a tie, ordered by id).
    let mut started = Vec::new();
    for hour in [3, 0, 2, 4, 1, 2] {
        let mut req = start_request(&p.name, KIND_JOINT_ANGLES);
        req.start_time = at(T0_S + 3600 * hour);
        started.push((hour, app.start_session(req).await));
    }
    let mut newest_first = started.clone();
    newest_first.sort_by(|(ha, a), (hb, b)| hb.cmp(ha).then_with(|| b.name.cmp(&a.name)));

    let list = |after: Option<i64>, before: Option<i64>, page_size: i32, token: &str| {
        let mut c = app.sessions();
        let req = proto::ListSessionsRequest {
            parent: p.name.clone(),
            page_size,
            page_token: token.to_owned(),
            start_after: after.and_then(at),
            start_before: before.and_then(at),
        };
        async move { c.list_sessions(req).await.map(tonic::Response::into_inner) }
    };
    let all_pages = |after: Option<i64>, before: Option<i64>| async move {
        let mut names = Vec::new();
        let mut token = String::new();
        let mut pages = 0;
        loop {
            let page = list(after, before, 2, &token).await.unwrap();
            assert!(page.sessions.len() <= 2);
            pages += 1;
            names.extend(page.sessions.into_iter().map(|s| s.name));
            if page.next_page_token.is_empty() {
                return (names, pages);
            }
            token = page.next_page_token;
        }
    };
    let (names, pages) = all_pages(None, None).await;
    let expected: Vec<String> = newest_first.iter().map(|(_, s)| s.name.clone()).collect();
    assert_eq!(names, expected);
    assert_eq!(pages, 3);
    let whole = list(None, None, 0, "").await.unwrap();
    assert_eq!(
        whole.sessions,
        newest_first.iter().map(|(_, s)| s.clone()).collect::<Vec<_>>()
    );
    assert!(whole.next_page_token.is_empty());

    // [hour 1, hour 3): hours 2, 2, 1.
    let (names, _) = all_pages(Some(T0_S + 3600), Some(T0_S + 3 * 3600)).await;
    let expected: Vec<String> = newest_first
        .iter()
        .filter(|(h, _)| (1..3).contains(h))
        .map(|(_, s)| s.name.clone())
        .collect();
    assert_eq!(expected.len(), 3);
    assert_eq!(names, expected);
    let (names, _) = all_pages(Some(T0_S + 4 * 3600), None).await;
    assert_eq!(names, vec![newest_first[0].1.name.clone()]);
    let (names, _) = all_pages(None, Some(T0_S)).await;
    assert!(names.is_empty());

    // A token belongs to its list: not to another range.
    let first = list(None, None, 2, "").await.unwrap();
    let e = list(Some(T0_S), None, 2, &first.next_page_token).await.unwrap_err();
    assert_field(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    let e = list(Some(T0_S), Some(T0_S), 2, "").await.unwrap_err();
    assert_field(&e, Code::InvalidArgument, "start_before", "TIME_RANGE_EMPTY");
    for bad in [-1, 1001] {
        let e = list(None, None, bad, "").await.unwrap_err();
        assert_field(&e, Code::InvalidArgument, "page_size", "PAGE_SIZE_INVALID");
    }
    let e = app
        .sessions()
        .list_sessions(proto::ListSessionsRequest {
            parent: format!("patients/{}", uuid::Uuid::new_v4()),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
}

#[tokio::test]
async fn a_session_is_found_only_under_its_own_patient() {
    let app = TestApp::spawn().await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    let (other, _) = patient_with_model(&app, "S-0002").await;
    let s = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let id = s.name.rsplit('/').next().unwrap().to_owned();
    let before = app.counts().await;
    for name in [
        format!("{}/sessions/{id}", other.name),
        format!("{}/sessions/{}", p.name, uuid::Uuid::new_v4()),
    ] {
        let e = app
            .sessions()
            .get_session(proto::GetSessionRequest { name: name.clone() })
            .await
            .unwrap_err();
        assert_reason(&e, Code::NotFound, "SESSION_NOT_FOUND");
        let e = app
            .sessions()
            .close_session(proto::CloseSessionRequest { name: name.clone() })
            .await
            .unwrap_err();
        assert_reason(&e, Code::NotFound, "SESSION_NOT_FOUND");
        let e = app.samples(&name, 0).await.unwrap_err();
        assert_reason(&e, Code::NotFound, "SESSION_NOT_FOUND");
        let (acks, end) = app.record(joint_angle_chunks(&name, 0..1, 5)).await;
        assert!(acks.is_empty());
        assert_reason(&end.expect("refused"), Code::NotFound, "SESSION_NOT_FOUND");
    }
    for (name, field) in [
        (format!("{}/session/{id}", p.name), "name"),
        (format!("{}/sessions/not-a-uuid", p.name), "name"),
        ("sessions/x".to_owned(), "name"),
    ] {
        let e = app
            .sessions()
            .get_session(proto::GetSessionRequest { name })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains(field), "{e:?}");
    }
    assert_eq!(app.counts().await, before);
    assert_eq!(app.get_session(&s.name).await, s);
}

#[tokio::test]
async fn deleting_the_patient_deletes_its_sessions_and_their_chunks() {
    let app = TestApp::spawn().await;
    let (keep, _) = patient_with_model(&app, "S-KEEP").await;
    let kept = app.start_session(start_request(&keep.name, KIND_JOINT_ANGLES)).await;
    app.record(joint_angle_chunks(&kept.name, 0..2, 5)).await;
    let (p, _) = patient_with_model(&app, "S-GONE").await;
    let s = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let (acks, _) = app.record(joint_angle_chunks(&s.name, 0..3, 5)).await;
    assert_eq!(acks.len(), 3);
    assert_eq!((app.count("sessions").await, app.count("session_chunks").await), (2, 5));
    app.delete_patient(&p.name).await;
    assert_eq!((app.count("sessions").await, app.count("session_chunks").await), (1, 2));
    let e = app
        .sessions()
        .get_session(proto::GetSessionRequest { name: s.name.clone() })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "PATIENT_NOT_FOUND");
    assert_eq!(app.get_session(&kept.name).await.sample_count, 10);
}

#[tokio::test]
async fn a_deleted_patients_data_is_overwritten_on_disk_not_only_unlinked() {
    let mut app = TestApp::spawn().await;
    let (keep, _) = patient_with_model(&app, "S-KEEP-2b7d").await;
    let kept = app.start_session(start_request(&keep.name, KIND_JOINT_ANGLES)).await;
    let kept_chunks = joint_angle_chunks(&kept.name, 0..3, 50);
    let kept_samples: Vec<u8> = kept_chunks[0].values[..3]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    app.record(kept_chunks).await;
    let (gone, _) = patient_with_model(&app, "S-GONE-5c1e").await;
    let s = app.start_session(start_request(&gone.name, KIND_JOINT_ANGLES)).await;
    // Other angles than the kept patient's (the sample generator is deterministic).
    let mut chunks = joint_angle_chunks(&s.name, 0..3, 50);
    for c in &mut chunks {
        c.values.iter_mut().for_each(|v| *v *= 0.97);
    }
    let gone_samples: Vec<u8> = chunks[0].values[..3].iter().flat_map(|v| v.to_le_bytes()).collect();
    let (acks, end) = app.record(chunks).await;
    assert!(end.is_none() && acks.len() == 3, "{acks:?} {end:?}");
    app.delete_patient(&gone.name).await;
    let db = app.db_path.clone();
    let check = |when: &str| {
        let bytes = database_bytes(&db);
        // The scan finds what is still there ...
        assert!(contains(&bytes, b"S-KEEP-2b7d"), "{when}");
        assert!(contains(&bytes, &kept_samples), "{when}");
        // ... and nothing of the deleted patient: their rows were zeroed, not left in free
        // space, and no older copy of their pages is left in the WAL.
        assert!(
            !contains(&bytes, b"S-GONE-5c1e"),
            "{when}: the clinic reference is still on disk"
        );
        assert!(
            !contains(&bytes, &gone_samples),
            "{when}: the samples are still on disk"
        );
    };
    check("server running");
    app.begin_shutdown();
    app.wait_for_clean_exit().await;
    check("server stopped");
}

// ---------------------------------------------------------------------------------------------
// Deleting one session

async fn close_session(app: &TestApp, name: &str) -> Result<proto::Session, tonic::Status> {
    app.sessions()
        .close_session(proto::CloseSessionRequest { name: name.to_owned() })
        .await
        .map(tonic::Response::into_inner)
}

async fn delete_session(app: &TestApp, name: &str) -> Result<(), tonic::Status> {
    app.sessions()
        .delete_session(proto::DeleteSessionRequest { name: name.to_owned() })
        .await
        .map(drop)
}

async fn progress(app: &TestApp, parent: &str) -> proto::Progress {
    app.sessions()
        .get_progress(proto::GetProgressRequest {
            parent: parent.to_owned(),
            side: RIGHT,
            ..Default::default()
        })
        .await
        .expect("progress")
        .into_inner()
}

/// A closed JOINT_ANGLES session of `parent` with two chunks of `per_chunk` samples.
async fn closed_session(app: &TestApp, parent: &str, per_chunk: usize) -> proto::Session {
    let s = app.start_session(start_request(parent, KIND_JOINT_ANGLES)).await;
    let (acks, end) = app.record(joint_angle_chunks(&s.name, 0..2, per_chunk)).await;
    assert!(end.is_none() && acks.len() == 2, "{acks:?} {end:?}");
    close_session(app, &s.name).await.expect("closed")
}

/// A progress answer over the server's message limit is refused with RESOURCE_EXHAUSTED and an
/// ErrorInfo naming what to narrow, not tonic's bare OUT_OF_RANGE; a narrower query answers.
#[tokio::test]
async fn a_progress_answer_over_the_message_limit_is_limit_exceeded_and_a_narrower_one_answers() {
    const LIMIT: usize = 12 * 1024;
    let app = TestApp::spawn_with(|c| c.max_message_bytes = LIMIT).await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    for _ in 0..3 {
        closed_session(&app, &p.name, 10).await;
    }
    let all = proto::GetProgressRequest {
        parent: p.name.clone(),
        side: RIGHT,
        ..Default::default()
    };
    let e = app.sessions().get_progress(all.clone()).await.unwrap_err();
    assert_error(&e, Code::ResourceExhausted, "metrics", "LIMIT_EXCEEDED");
    assert!(e.message().contains(&LIMIT.to_string()), "{}", e.message());
    let chart = proto::RenderProgressChartRequest {
        query: Some(all),
        ..Default::default()
    };
    let e = app.sessions().render_progress_chart(chart).await.unwrap_err();
    assert_error(&e, Code::ResourceExhausted, "query.metrics", "LIMIT_EXCEEDED");
    let one = proto::GetProgressRequest {
        parent: p.name.clone(),
        side: RIGHT,
        metrics: vec![proto::MetricSelector {
            kind: proto::MetricKind::Tam as i32,
            joint: 0,
            finger: FINGER_INDEX,
        }],
        ..Default::default()
    };
    let answer = app
        .sessions()
        .get_progress(one)
        .await
        .expect("one series fits")
        .into_inner();
    assert_eq!(answer.session_count, 3);
    assert_eq!(answer.series.len(), 1);
}

/// A progress query over more closed sessions than `--max-progress-sessions` is refused naming the
/// time range to narrow (not cut to the first ones silently); at the limit, or narrowed, it answers.
#[tokio::test]
async fn a_progress_query_over_the_session_limit_is_refused_and_a_narrower_range_answers() {
    let app = TestApp::spawn_with(|c| c.max_progress_sessions = 2).await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    let query = |after: Option<i64>| proto::GetProgressRequest {
        parent: p.name.clone(),
        side: RIGHT,
        start_after: after.and_then(at),
        ..Default::default()
    };
    for hour in 0..3 {
        let mut req = start_request(&p.name, KIND_JOINT_ANGLES);
        req.start_time = at(T0_S + 3600 * hour);
        let s = app.start_session(req).await;
        let (acks, end) = app.record(joint_angle_chunks(&s.name, 0..1, 10)).await;
        assert!(end.is_none() && acks.len() == 1, "{acks:?} {end:?}");
        close_session(&app, &s.name).await.expect("closed");
        if hour == 1 {
            // Exactly at the limit: every session is in the answer.
            let answer = app.sessions().get_progress(query(None)).await.expect("2 sessions");
            assert_eq!(answer.into_inner().session_count, 2);
        }
    }
    let e = app.sessions().get_progress(query(None)).await.unwrap_err();
    assert_error(&e, Code::ResourceExhausted, "start_after", "LIMIT_EXCEEDED");
    assert!(e.message().contains("more than 2 closed sessions"), "{}", e.message());
    let chart = proto::RenderProgressChartRequest {
        query: Some(query(None)),
        ..Default::default()
    };
    let e = app.sessions().render_progress_chart(chart).await.unwrap_err();
    assert_error(&e, Code::ResourceExhausted, "query.start_after", "LIMIT_EXCEEDED");
    // From hour 1 on: the two newest sessions.
    let narrower = app
        .sessions()
        .get_progress(query(Some(T0_S + 1800)))
        .await
        .expect("a narrower range answers")
        .into_inner();
    assert_eq!(narrower.session_count, 2);
    let tam = narrower
        .series
        .iter()
        .find(|s| {
            s.metric
                .as_ref()
                .is_some_and(|m| m.kind == proto::MetricKind::Tam as i32)
        })
        .expect("a TAM series");
    let starts: Vec<i64> = tam
        .points
        .iter()
        .map(|pt| pt.start_time.as_ref().map_or(0, |t| t.seconds))
        .collect();
    assert_eq!(starts, [T0_S + 3600, T0_S + 7200]);
}

#[tokio::test]
async fn a_deleted_session_is_gone_with_its_chunks_and_progress_no_longer_counts_it() {
    let app = TestApp::spawn().await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    let (other, _) = patient_with_model(&app, "S-0002").await;
    let gone = closed_session(&app, &p.name, 30).await;
    let kept = closed_session(&app, &p.name, 20).await;
    let other_kept = closed_session(&app, &other.name, 10).await;
    // Progress counts both (and has their metrics cached from now on).
    let before_progress = progress(&app, &p.name).await;
    assert_eq!(before_progress.session_count, 2);
    let named = |pr: &proto::Progress, session: &str| {
        pr.series
            .iter()
            .flat_map(|s| &s.points)
            .any(|point| point.session == session)
    };
    assert!(named(&before_progress, &gone.name));

    let [patients, versions, keys, audit, recordings, sessions, chunks] = app.counts().await;
    delete_session(&app, &gone.name).await.expect("deleted");
    assert_eq!(
        app.counts().await,
        [
            patients,
            versions,
            keys,
            audit + 1,
            recordings,
            sessions - 1,
            chunks - 2
        ],
        "the session and its two chunks go, the delete is audited"
    );
    assert_eq!(app.last_audit().await, ("DeleteSession".to_owned(), gone.name.clone()));

    // Every way to reach it answers NOT_FOUND, and a second delete changes nothing.
    let after = app.counts().await;
    let e = app
        .sessions()
        .get_session(proto::GetSessionRequest {
            name: gone.name.clone(),
        })
        .await
        .unwrap_err();
    assert_reason(&e, Code::NotFound, "SESSION_NOT_FOUND");
    assert_reason(
        &app.samples(&gone.name, 0).await.unwrap_err(),
        Code::NotFound,
        "SESSION_NOT_FOUND",
    );
    assert_reason(
        &close_session(&app, &gone.name).await.unwrap_err(),
        Code::NotFound,
        "SESSION_NOT_FOUND",
    );
    assert_reason(
        &delete_session(&app, &gone.name).await.unwrap_err(),
        Code::NotFound,
        "SESSION_NOT_FOUND",
    );
    let (acks, end) = app.record(joint_angle_chunks(&gone.name, 2..3, 5)).await;
    assert!(acks.is_empty());
    assert_reason(&end.expect("refused"), Code::NotFound, "SESSION_NOT_FOUND");
    assert_eq!(app.counts().await, after, "refused calls store and audit nothing");

    // The patient's other session and the other patient's stay; progress forgets it.
    let listed = app
        .sessions()
        .list_sessions(proto::ListSessionsRequest {
            parent: p.name.clone(),
            page_size: 10,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.sessions, vec![kept.clone()]);
    assert_eq!(app.get_session(&other_kept.name).await, other_kept);
    let after_progress = progress(&app, &p.name).await;
    assert_eq!(after_progress.session_count, 1);
    assert!(!named(&after_progress, &gone.name));
    assert!(named(&after_progress, &kept.name));
}

#[tokio::test]
async fn deleting_a_session_while_a_stream_records_it_ends_that_stream_with_not_found() {
    let app = TestApp::spawn().await;
    let (_, s, chunks) = joint_angle_session(&app, 0..2, 10).await;
    let (tx, mut acks) = try_record_stream(&app, 8).await.unwrap();
    tx.send(chunks[0].clone()).await.unwrap();
    assert_eq!(acks.message().await.unwrap().expect("an ack").seq, 0);
    delete_session(&app, &s.name).await.expect("deleted while open");
    tx.send(chunks[1].clone()).await.unwrap();
    let e = acks.message().await.expect_err("a chunk after the delete");
    assert_reason(&e, Code::NotFound, "SESSION_NOT_FOUND");
    assert_eq!((app.count("sessions").await, app.count("session_chunks").await), (0, 0));
}

#[tokio::test]
async fn a_deleted_sessions_samples_are_overwritten_on_disk() {
    let app = TestApp::spawn().await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    let session_samples = |chunks: &[proto::SessionChunk]| -> Vec<u8> {
        chunks[1].values[..3].iter().flat_map(|v| v.to_le_bytes()).collect()
    };
    let kept = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let kept_chunks = joint_angle_chunks(&kept.name, 0..2, 50);
    let kept_bytes = session_samples(&kept_chunks);
    app.record(kept_chunks).await;
    let gone = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    // Other angles than the kept session's (the sample generator is deterministic).
    let mut chunks = joint_angle_chunks(&gone.name, 0..2, 50);
    for c in &mut chunks {
        c.values.iter_mut().for_each(|v| *v *= 0.97);
    }
    let gone_bytes = session_samples(&chunks);
    let (acks, end) = app.record(chunks).await;
    assert!(end.is_none() && acks.len() == 2, "{acks:?} {end:?}");
    assert!(
        contains(&database_bytes(&app.db_path), &gone_bytes),
        "the scan finds stored samples"
    );
    delete_session(&app, &gone.name).await.expect("deleted");
    let bytes = database_bytes(&app.db_path);
    assert!(contains(&bytes, &kept_bytes), "the other session is on disk");
    assert!(
        !contains(&bytes, &gone_bytes),
        "the deleted session's samples are still on disk"
    );
}

// ---------------------------------------------------------------------------------------------
// Refused input stores nothing

#[tokio::test]
async fn bad_chunks_are_refused_naming_the_field_and_store_nothing() {
    let app = TestApp::spawn_with(|c| c.max_samples_per_chunk = 100).await;
    let (p, _) = patient_with_model(&app, "S-0001").await;
    let s = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let first = joint_angle_chunks(&s.name, 0..1, 10).remove(0);
    let (acks, end) = app.record(vec![first.clone()]).await;
    assert!(end.is_none() && acks.len() == 1, "{end:?}");
    let last_t = first.t_s[9];
    let good = || joint_angle_chunks(&s.name, 1..2, 10).remove(0);
    let with_value = |index: usize, v: f64| {
        let mut c = good();
        c.values[index] = v;
        c
    };
    let with_time = |index: usize, t: f64| {
        let mut c = good();
        c.t_s[index] = t;
        c
    };
    let mut repeated = good();
    repeated.t_s[5] = repeated.t_s[4];
    let mut empty = good();
    empty.t_s.clear();
    empty.values.clear();
    let mut short = good();
    short.values.pop();
    let mut long = good();
    long.values.extend([0.0; JOINTS]);
    let mut no_values = good();
    no_values.values.clear();
    let oversized = {
        let (t, values) = joint_angle_samples(1.0, 101);
        session_chunk(&s.name, 1, t, values)
    };
    let elsewhere = |name: String| {
        let mut c = good();
        c.session = name;
        c
    };
    let gap = joint_angle_chunks(&s.name, 2..3, 10).remove(0);
    let cases: Vec<(&str, proto::SessionChunk, Code, &str, &str)> = vec![
        (
            "NaN value",
            with_value(2 * JOINTS + 5, f64::NAN),
            Code::InvalidArgument,
            "values[53]",
            "VALUE_NOT_FINITE",
        ),
        (
            "infinite value",
            with_value(7, f64::NEG_INFINITY),
            Code::InvalidArgument,
            "values[7]",
            "VALUE_NOT_FINITE",
        ),
        (
            "NaN time",
            with_time(3, f64::NAN),
            Code::InvalidArgument,
            "t_s[3]",
            "VALUE_NOT_FINITE",
        ),
        (
            "angle above pi",
            with_value(JOINTS, f64::from_bits(std::f64::consts::PI.to_bits() + 1)),
            Code::InvalidArgument,
            "values[24]",
            "ANGLE_OUT_OF_DOMAIN",
        ),
        (
            "angle below -pi",
            with_value(9 * JOINTS + 23, -3.2),
            Code::InvalidArgument,
            "values[239]",
            "ANGLE_OUT_OF_DOMAIN",
        ),
        (
            "time repeated within the chunk",
            repeated,
            Code::InvalidArgument,
            "t_s[5]",
            "TIME_NOT_INCREASING",
        ),
        (
            "time backwards within the chunk",
            with_time(6, 0.0),
            Code::InvalidArgument,
            "t_s[6]",
            "TIME_NOT_INCREASING",
        ),
        (
            "time equal to the last stored one",
            with_time(0, last_t),
            Code::InvalidArgument,
            "t_s[0]",
            "TIME_NOT_INCREASING",
        ),
        (
            "time before the last stored one",
            with_time(0, last_t - 0.05),
            Code::InvalidArgument,
            "t_s[0]",
            "TIME_NOT_INCREASING",
        ),
        (
            "a value missing",
            short,
            Code::InvalidArgument,
            "values",
            "SAMPLE_WIDTH_MISMATCH",
        ),
        (
            "a row too many",
            long,
            Code::InvalidArgument,
            "values",
            "SAMPLE_WIDTH_MISMATCH",
        ),
        (
            "times without values",
            no_values,
            Code::InvalidArgument,
            "values",
            "SAMPLE_WIDTH_MISMATCH",
        ),
        ("empty chunk", empty, Code::InvalidArgument, "t_s", "EMPTY_CHUNK"),
        (
            "101 samples",
            oversized,
            Code::ResourceExhausted,
            "t_s",
            "LIMIT_EXCEEDED",
        ),
        ("a seq gap", gap, Code::FailedPrecondition, "seq", "SEQ_GAP"),
        (
            "a malformed session name",
            elsewhere("sessions/1".to_owned()),
            Code::InvalidArgument,
            "session",
            "INVALID_NAME",
        ),
    ];
    let before = app.counts().await;
    let session = app.get_session(&s.name).await;
    for (case, chunk, code, field, reason) in cases {
        let (acks, end) = app.record(vec![chunk]).await;
        assert!(acks.is_empty(), "{case}: {acks:?}");
        let e = end.unwrap_or_else(|| panic!("{case}: accepted"));
        assert_field(&e, code, field, reason);
        assert!(e.message().contains(field), "{case}: the message names {field}: {e:?}");
        assert_eq!(app.counts().await, before, "{case}: nothing stored");
        assert_eq!(app.get_session(&s.name).await, session, "{case}");
    }
    for (case, name, reason) in [
        (
            "an unknown session",
            format!("{}/sessions/{}", p.name, uuid::Uuid::new_v4()),
            "SESSION_NOT_FOUND",
        ),
        (
            "an unknown patient",
            format!("patients/{}/sessions/{}", uuid::Uuid::new_v4(), uuid::Uuid::new_v4()),
            "PATIENT_NOT_FOUND",
        ),
    ] {
        let (acks, end) = app.record(vec![elsewhere(name)]).await;
        assert!(acks.is_empty(), "{case}");
        assert_reason(
            &end.unwrap_or_else(|| panic!("{case}: accepted")),
            Code::NotFound,
            reason,
        );
        assert_eq!(app.counts().await, before, "{case}: nothing stored");
    }

    // A bad chunk after good ones: the good ones stay, the stream ends at the bad one.
    let other = app.start_session(start_request(&p.name, KIND_JOINT_ANGLES)).await;
    let mut bad = joint_angle_chunks(&s.name, 2..3, 10).remove(0);
    bad.values[0] = f64::NAN;
    let (acks, end) = app
        .record(vec![good(), bad, joint_angle_chunks(&s.name, 3..4, 10).remove(0)])
        .await;
    assert_eq!(acks.iter().map(|a| a.seq).collect::<Vec<_>>(), vec![1]);
    assert_field(
        &end.expect("refused"),
        Code::InvalidArgument,
        "values[0]",
        "VALUE_NOT_FINITE",
    );
    // Another session's chunk mid-stream.
    let (acks, end) = app
        .record(vec![
            joint_angle_chunks(&s.name, 2..3, 10).remove(0),
            joint_angle_chunks(&other.name, 0..1, 10).remove(0),
        ])
        .await;
    assert_eq!(acks.iter().map(|a| a.seq).collect::<Vec<_>>(), vec![2]);
    let e = end.expect("refused");
    assert_field(&e, Code::InvalidArgument, "session", "SESSION_CHANGED_IN_STREAM");
    assert_eq!(
        app.get_session(&other.name).await.next_seq,
        0,
        "nothing of the other session"
    );
    let session = app.get_session(&s.name).await;
    assert_eq!((session.next_seq, session.sample_count), (3, 30));
    // The limit is inclusive.
    let (t, values) = joint_angle_samples(10.0, 100);
    let (acks, end) = app.record(vec![session_chunk(&s.name, 3, t, values)]).await;
    assert!(end.is_none(), "{end:?}");
    assert_eq!(acks[0].session_sample_count, 130);

    // Widths of the other kinds.
    let coords = app.start_session(start_request(&p.name, KIND_COORDINATES)).await;
    let (t, values) = joint_angle_samples(0.0, 2);
    let (_, end) = app
        .record(vec![session_chunk(&coords.name, 0, t.clone(), values)])
        .await;
    assert_field(
        &end.expect("refused"),
        Code::InvalidArgument,
        "values",
        "SAMPLE_WIDTH_MISMATCH",
    );
    let mut req = start_request(&p.name, KIND_FINGERTIPS);
    req.fingertips = vec![FINGER_INDEX, FINGER_THUMB];
    let tips = app.start_session(req).await;
    let (_, end) = app
        .record(vec![session_chunk(&tips.name, 0, t.clone(), vec![0.05; 3 * 2])])
        .await;
    assert_field(
        &end.expect("refused"),
        Code::InvalidArgument,
        "values",
        "SAMPLE_WIDTH_MISMATCH",
    );
    let mut far = vec![0.05; 12];
    far[9] = 1.5;
    let (_, end) = app.record(vec![session_chunk(&tips.name, 0, t, far)]).await;
    assert_field(
        &end.expect("refused"),
        Code::InvalidArgument,
        "values[9]",
        "TARGET_TOO_FAR",
    );
    assert_eq!(app.count("session_chunks").await, 4);
}

#[tokio::test]
async fn bad_start_requests_are_refused_naming_the_field_and_store_nothing() {
    let app = TestApp::spawn().await;
    let (p, v) = patient_with_model(&app, "S-0001").await;
    let left_only = app.create_patient("S-0002").await;
    let left = app.create_model(&left_only.name, spec(LEFT, 0.18)).await;
    let base = || start_request(&p.name, KIND_JOINT_ANGLES);
    let with = |f: &dyn Fn(&mut proto::StartSessionRequest)| {
        let mut r = base();
        f(&mut r);
        r
    };
    let cases: Vec<(&str, proto::StartSessionRequest, Code, &str, &str)> = vec![
        (
            "malformed parent",
            with(&|r| r.parent = "patient/1".to_owned()),
            Code::InvalidArgument,
            "parent",
            "INVALID_NAME",
        ),
        (
            "bad request id",
            with(&|r| r.request_id = "retry-1".to_owned()),
            Code::InvalidArgument,
            "request_id",
            "INVALID_REQUEST_ID",
        ),
        (
            "no side and no version",
            with(&|r| r.side = 0),
            Code::InvalidArgument,
            "side",
            "FIELD_REQUIRED",
        ),
        (
            "bad side",
            with(&|r| r.side = 3),
            Code::InvalidArgument,
            "side",
            "SIDE_INVALID",
        ),
        (
            "bad modality",
            with(&|r| r.modality = 6),
            Code::InvalidArgument,
            "modality",
            "MODALITY_INVALID",
        ),
        (
            "no sample kind",
            with(&|r| r.sample_kind = 0),
            Code::InvalidArgument,
            "sample_kind",
            "FIELD_REQUIRED",
        ),
        (
            "bad sample kind",
            with(&|r| r.sample_kind = 5),
            Code::InvalidArgument,
            "sample_kind",
            "SAMPLE_KIND_INVALID",
        ),
        (
            "a version of another patient",
            with(&|r| r.model_version = left.name.clone()),
            Code::InvalidArgument,
            "model_version",
            "PATIENT_MISMATCH",
        ),
        (
            "a version of the other side",
            with(&|r| {
                r.parent = left_only.name.clone();
                r.model_version = left.name.clone();
            }),
            Code::FailedPrecondition,
            "side",
            "SIDE_MISMATCH",
        ),
        (
            "malformed version",
            with(&|r| r.model_version = format!("{}/models/x", p.name)),
            Code::InvalidArgument,
            "model_version",
            "INVALID_NAME",
        ),
        (
            "fingertips without fingertips",
            with(&|r| r.sample_kind = KIND_FINGERTIPS),
            Code::InvalidArgument,
            "fingertips",
            "FIELD_REQUIRED",
        ),
        (
            "a fingertip twice",
            with(&|r| {
                r.sample_kind = KIND_FINGERTIPS;
                r.fingertips = vec![FINGER_THUMB, FINGER_INDEX, FINGER_THUMB];
            }),
            Code::InvalidArgument,
            "fingertips[2]",
            "FINGER_REPEATED",
        ),
        (
            "a bad finger",
            with(&|r| {
                r.sample_kind = KIND_FINGERTIPS;
                r.fingertips = vec![FINGER_INDEX, 6];
            }),
            Code::InvalidArgument,
            "fingertips[1]",
            "FINGER_INVALID",
        ),
        (
            "fingertips for joint angles",
            with(&|r| r.fingertips = vec![FINGER_INDEX]),
            Code::InvalidArgument,
            "fingertips",
            "FIELD_UNEXPECTED",
        ),
        (
            "sensors for joint angles",
            with(&|r| {
                r.imu_sensors = vec![proto::ImuSensor {
                    segment: 1,
                    mounting: None,
                }]
            }),
            Code::InvalidArgument,
            "imu_sensors",
            "FIELD_UNEXPECTED",
        ),
        (
            "exercise of 201 bytes",
            with(&|r| r.exercise = "é".repeat(100) + "x"),
            Code::InvalidArgument,
            "exercise",
            "TEXT_TOO_LONG",
        ),
        (
            "nanos out of range",
            with(&|r| {
                r.start_time = Some(prost_types::Timestamp {
                    seconds: T0_S,
                    nanos: 1_000_000_000,
                })
            }),
            Code::InvalidArgument,
            "start_time",
            "TIMESTAMP_INVALID",
        ),
        (
            "negative nanos",
            with(&|r| {
                r.start_time = Some(prost_types::Timestamp {
                    seconds: T0_S,
                    nanos: -1,
                })
            }),
            Code::InvalidArgument,
            "start_time",
            "TIMESTAMP_INVALID",
        ),
        (
            "year 3000",
            with(&|r| r.start_time = at(32_503_680_000)),
            Code::InvalidArgument,
            "start_time",
            "TIMESTAMP_INVALID",
        ),
        (
            "i64::MIN seconds",
            with(&|r| r.start_time = at(i64::MIN)),
            Code::InvalidArgument,
            "start_time",
            "TIMESTAMP_INVALID",
        ),
    ];
    let before = app.counts().await;
    for (case, req, code, field, reason) in cases {
        let e = app
            .sessions()
            .start_session(req)
            .await
            .expect_err(&format!("{case}: accepted"));
        assert_field(&e, code, field, reason);
        assert!(e.message().contains(field), "{case}: the message names {field}: {e:?}");
        assert_eq!(app.counts().await, before, "{case}: nothing stored");
    }
    for (case, req, reason) in [
        (
            "an unknown patient",
            with(&|r| r.parent = format!("patients/{}", uuid::Uuid::new_v4())),
            "PATIENT_NOT_FOUND",
        ),
        (
            "an unknown version",
            with(&|r| r.model_version = format!("{}/models/9", p.name)),
            "MODEL_VERSION_NOT_FOUND",
        ),
        ("no model of the side", with(&|r| r.side = LEFT), "NO_MODEL_FOR_SIDE"),
    ] {
        let e = app
            .sessions()
            .start_session(req)
            .await
            .expect_err(&format!("{case}: accepted"));
        assert_reason(&e, Code::NotFound, reason);
        assert_eq!(app.counts().await, before, "{case}: nothing stored");
    }
    // The limits are inclusive: 200 bytes of exercise, the last microsecond before year 3000.
    let s = app
        .start_session(with(&|r| {
            r.exercise = "é".repeat(100);
            r.model_version = v.name.clone();
            r.start_time = Some(prost_types::Timestamp {
                seconds: 32_503_679_999,
                nanos: 999_999_000,
            });
        }))
        .await;
    assert_eq!(s.exercise.len(), 200);
    assert_eq!(
        s.start_time,
        Some(prost_types::Timestamp {
            seconds: 32_503_679_999,
            nanos: 999_999_000
        })
    );
}

#[tokio::test]
async fn a_read_only_key_reads_sessions_but_cannot_start_record_or_close() {
    let app = TestApp::spawn().await;
    let (p, s, chunks) = joint_angle_session(&app, 0..2, 10).await;
    app.record(chunks[..1].to_vec()).await;
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let read_only = app.new_key(&store, clinic, Role::ReadOnly).await;
    store.close().await;
    let c = app.as_key(&read_only);
    let before = app.counts().await;

    let e = c
        .sessions()
        .start_session(start_request(&p.name, KIND_JOINT_ANGLES))
        .await
        .unwrap_err();
    assert_reason(&e, Code::PermissionDenied, "READ_ONLY_KEY");
    let (acks, end) = record_as(&c, chunks[1..].to_vec()).await;
    assert!(acks.is_empty());
    assert_reason(&end.expect("refused"), Code::PermissionDenied, "READ_ONLY_KEY");
    // Not even a resend of a stored chunk.
    let (acks, end) = record_as(&c, chunks[..1].to_vec()).await;
    assert!(acks.is_empty());
    assert_reason(&end.expect("refused"), Code::PermissionDenied, "READ_ONLY_KEY");
    let e = c
        .sessions()
        .close_session(proto::CloseSessionRequest { name: s.name.clone() })
        .await
        .unwrap_err();
    assert_reason(&e, Code::PermissionDenied, "READ_ONLY_KEY");
    assert_eq!(app.counts().await, before, "nothing stored");

    let got = c
        .sessions()
        .get_session(proto::GetSessionRequest { name: s.name.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((got.state, got.next_seq), (STATE_OPEN, 1));
    let listed = c
        .sessions()
        .list_sessions(proto::ListSessionsRequest {
            parent: p.name.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.sessions, vec![got]);
    let back = samples_as(&c, &s.name, 0).await.unwrap();
    assert_eq!(bits(&back[0].values), bits(&chunks[0].values));
    assert_eq!(app.counts().await, before);
}

//! KinematicsService.StreamKinematics: live kinematics over one bidirectional stream.

use std::time::Duration;

use handmodel::domain::Role;
use handmodel::kinematics::landmarks::LandmarkLayout;
use handmodel::kinematics::{Finger, HandModel, JointAngles, JointId, Modality};
use handmodel::proto::{self, stream_frame::Input, stream_kinematics_request::Message};
use handmodel::sessions::imu::Segment;
use nalgebra::{Unit, UnitQuaternion, Vector3};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

use super::helpers::*;

type Answers = tonic::Streaming<proto::StreamKinematicsResponse>;

fn latest(patient: &str) -> Option<proto::ModelRef> {
    Some(proto::ModelRef {
        source: Some(proto::model_ref::Source::Latest(proto::LatestModel {
            patient: patient.to_owned(),
            side: RIGHT,
        })),
    })
}

fn start(model: Option<proto::ModelRef>, input: proto::StreamInput) -> proto::StreamKinematicsStart {
    proto::StreamKinematicsStart {
        model,
        input: input as i32,
        include_coordinates: true,
        include_joint_angles: true,
        include_tips: true,
        ..Default::default()
    }
}

fn frame(seq: u64, input: Input) -> proto::StreamKinematicsRequest {
    proto::StreamKinematicsRequest {
        message: Some(Message::Frame(proto::StreamFrame {
            seq,
            device_time_s: seq as f64 / 90.0,
            input: Some(input),
        })),
    }
}

fn angles(theta: &JointAngles) -> Input {
    Input::JointAngles(proto::JointAngleFrame {
        values_rad: theta.0.to_vec(),
    })
}

/// Opens a stream as `client` and sends `first`; the answers and the sender.
async fn open_as(
    client: &Client,
    first: proto::StreamKinematicsStart,
) -> (mpsc::Sender<proto::StreamKinematicsRequest>, Answers) {
    let (tx, rx) = mpsc::channel(4096);
    tx.send(proto::StreamKinematicsRequest {
        message: Some(Message::Start(first)),
    })
    .await
    .unwrap();
    let answers = client
        .kinematics()
        .stream_kinematics(ReceiverStream::new(rx))
        .await
        .expect("the stream opens")
        .into_inner();
    (tx, answers)
}

async fn open(
    app: &TestApp,
    first: proto::StreamKinematicsStart,
) -> (mpsc::Sender<proto::StreamKinematicsRequest>, Answers) {
    open_as(&app.client_as(&app.key), first).await
}

async fn next(answers: &mut Answers) -> proto::StreamKinematicsResponse {
    tokio::time::timeout(Duration::from_secs(30), answers.message())
        .await
        .expect("an answer in time")
        .expect("not an error")
        .expect("not the end")
}

async fn ready(answers: &mut Answers) -> proto::StreamReady {
    next(answers).await.ready.expect("a ready message")
}

/// The next `n` frame answers (possibly over several messages).
async fn frame_answers(answers: &mut Answers, n: usize) -> Vec<proto::StreamFrameAnswer> {
    let mut out = Vec::new();
    while out.len() < n {
        let m = next(answers).await;
        assert!(m.ready.is_none(), "a frame answer, not {m:?}");
        assert!(!m.answers.is_empty());
        out.extend(m.answers);
    }
    out
}

async fn end_of(answers: &mut Answers) -> tonic::Status {
    loop {
        match tokio::time::timeout(Duration::from_secs(30), answers.message())
            .await
            .expect("the stream ends in time")
        {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the stream ended OK"),
            Err(status) => return status,
        }
    }
}

/// A patient with a right-hand model: (patient name, version name, the model built locally).
async fn patient_with_model(app: &TestApp, reference: &str, hand_length_m: f64) -> (String, String, HandModel) {
    let patient = app.create_patient(reference).await;
    let version = app.create_model(&patient.name, spec(RIGHT, hand_length_m)).await;
    let model = local_model(&version);
    (patient.name, version.name, model)
}

fn local_model(version: &proto::ModelVersion) -> HandModel {
    let spec = handmodel::api::convert::model_spec("spec", version.spec.as_ref()).expect("its spec");
    handmodel::calibration::scaling::build_model(&spec)
        .expect("its model")
        .0
}

/// A pose inside the circular modality's bounds, moving with `phase`.
fn pose(model: &HandModel, phase: f64) -> (Vec<f64>, JointAngles) {
    let m = model.modality(Modality::Circular);
    let q: Vec<f64> = m
        .bounds()
        .iter()
        .enumerate()
        .map(|(c, b)| {
            let (lo, hi) = (b.lower.value, b.upper.value);
            lo + (hi - lo) * (0.5 + 0.3 * (phase + 0.71 * c as f64).sin())
        })
        .collect();
    let theta = m.joint_angles(&q).expect("inside the bounds");
    (q, theta)
}

#[track_caller]
fn close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}

#[tokio::test]
async fn joint_angle_frames_answer_the_tips_of_unary_fk_in_seq_order() {
    let app = TestApp::spawn().await;
    let (_, version, model) = patient_with_model(&app, "L-0001", 0.18).await;
    let first = start(
        Some(proto::ModelRef {
            source: Some(proto::model_ref::Source::Version(version.clone())),
        }),
        proto::StreamInput::JointAngles,
    );
    let (tx, mut answers) = open(&app, first).await;
    let r = ready(&mut answers).await;
    assert_eq!(r.model_version, version);
    assert_eq!(r.max_queued_frames, 64, "the default queue");
    assert!(!r.reloaded);
    assert_eq!(r.coordinates.len(), 9);
    let mut sent = Vec::new();
    for k in 0..20u64 {
        let (_, theta) = pose(&model, k as f64 * 0.1);
        tx.send(frame(3 * k + 1, angles(&theta))).await.unwrap();
        sent.push(theta);
    }
    let got = frame_answers(&mut answers, 20).await;
    let mut fk = app.kinematics();
    for (k, (a, theta)) in got.iter().zip(&sent).enumerate() {
        assert_eq!(a.seq, 3 * k as u64 + 1, "answers in seq order, seq echoed");
        assert_eq!(a.device_time_s, a.seq as f64 / 90.0);
        assert_eq!(a.joint_angles_rad, theta.0.to_vec(), "joint angles as measured");
        assert_eq!((a.dropped_frames, a.dropped_total), (0, 0));
        assert_eq!(a.residual, 0.0);
        assert!(a.server_compute_s >= 0.0 && a.server_received_s >= 0.0);
        let unary = fk
            .forward_kinematics(proto::ForwardKinematicsRequest {
                model: Some(proto::ModelRef {
                    source: Some(proto::model_ref::Source::Version(version.clone())),
                }),
                input: Some(proto::PoseInput {
                    angles: Some(proto::pose_input::Angles::Joints(proto::JointAngles {
                        values: JointId::ALL
                            .iter()
                            .map(|j| jv(j.index() as i32 + 1, theta.get(*j)))
                            .collect(),
                    })),
                }),
                clamp: true,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(a.tip_poses.len(), 35);
        for (f, tip) in unary.tips.iter().enumerate() {
            let p = tip.pose.as_ref().unwrap();
            let (t, q) = (p.position.as_ref().unwrap(), p.orientation.as_ref().unwrap());
            let want = [t.x, t.y, t.z];
            close(&a.tip_poses[7 * f..7 * f + 3], &want, 0.0, "tip position");
            let dot = [q.w, q.x, q.y, q.z]
                .iter()
                .zip(&a.tip_poses[7 * f + 3..7 * f + 7])
                .map(|(x, y)| x * y)
                .sum::<f64>();
            assert!(dot.abs() > 1.0 - 1e-12, "tip orientation");
        }
    }
    // The modality's coordinates are the measured angles of its coordinate joints.
    let m = model.modality(Modality::Circular);
    let want: Vec<f64> = m.coordinates().iter().map(|j| sent[0].get(*j)).collect();
    assert_eq!(got[0].coordinates_rad, want);
    drop(tx);
    assert!(
        answers.message().await.unwrap().is_none(),
        "a half-close ends the stream OK"
    );
}

#[tokio::test]
async fn fingertip_targets_are_solved_by_whole_hand_ik_from_the_previous_frame() {
    let app = TestApp::spawn().await;
    let (patient, _, model) = patient_with_model(&app, "L-0002", 0.19).await;
    let mut first = start(latest(&patient), proto::StreamInput::Fingertips);
    first.fingertips = (1..=5).collect();
    let (tx, mut answers) = open(&app, first).await;
    ready(&mut answers).await;
    let n = 30;
    let mut truth = Vec::new();
    for k in 0..n {
        let (q, theta) = pose(&model, 0.02 * k as f64);
        let positions: Vec<f64> = Finger::ALL
            .iter()
            .flat_map(|f| {
                let p = model.tip_position(*f, &theta);
                [p.x, p.y, p.z]
            })
            .collect();
        tx.send(frame(
            k,
            Input::Fingertips(proto::FingertipFrame { positions_m: positions }),
        ))
        .await
        .unwrap();
        truth.push(q);
    }
    let got = frame_answers(&mut answers, n as usize).await;
    for (a, q) in got.iter().zip(&truth) {
        assert!(a.converged, "seq {}", a.seq);
        assert!(a.residual < 1e-5, "seq {}: residual {} m", a.seq, a.residual);
        close(&a.coordinates_rad, q, 1e-3, "the solved coordinates");
    }
    // A smooth trajectory: after the first frame, each solve starts next to its answer.
    let later = got[1..].iter().map(|a| a.iterations).max().unwrap();
    assert!(
        later <= got[0].iterations.max(10),
        "warm starts: {later} vs {}",
        got[0].iterations
    );
}

/// The model's skeleton points of a pose, in a layout's order (the module's mapping table).
fn skeleton(
    model: &HandModel,
    layout: LandmarkLayout,
    theta: &JointAngles,
    tracker: &nalgebra::Isometry3<f64>,
    scale: f64,
) -> Vec<f64> {
    let pose = model.forward(theta);
    layout.points(&pose)[..layout.count()]
        .iter()
        .flat_map(|p| {
            let y = tracker * nalgebra::Point3::from(p * scale);
            [y.x, y.y, y.z]
        })
        .collect()
}

#[tokio::test]
async fn landmarks_of_a_known_pose_fit_its_coordinates_wrist_pose_and_scale() {
    let app = TestApp::spawn().await;
    let (patient, _, model) = patient_with_model(&app, "L-0003", 0.18).await;
    let tracker = nalgebra::Isometry3::new(Vector3::new(0.1, -0.2, 0.5), Vector3::new(0.3, -0.5, 0.2));
    for (input, layout) in [
        (proto::StreamInput::MediapipeHands, LandmarkLayout::MediaPipeHands),
        (proto::StreamInput::OpenxrHand, LandmarkLayout::OpenXr),
    ] {
        let (tx, mut answers) = open(&app, start(latest(&patient), input)).await;
        ready(&mut answers).await;
        let mut truth = Vec::new();
        for k in 0..10u64 {
            let (q, theta) = pose(&model, 0.03 * k as f64);
            let points = skeleton(&model, layout, &theta, &tracker, 1.02);
            tx.send(frame(
                k,
                Input::Skeleton(proto::SkeletonFrame {
                    points,
                    weights: Vec::new(),
                }),
            ))
            .await
            .unwrap();
            truth.push(q);
        }
        let got = frame_answers(&mut answers, 10).await;
        for (a, q) in got.iter().zip(&truth) {
            assert!(a.residual < 1e-8, "{layout}: RMS residual {}", a.residual);
            close(&a.coordinates_rad, q, 1e-5, "fitted coordinates");
            let fit = a.skeleton_fit.as_ref().expect("the fit");
            assert!((fit.scale - 1.02).abs() < 1e-6, "scale {}", fit.scale);
            assert_eq!(fit.point_residuals.len(), layout.count());
            let t = fit.tracker_pose.as_ref().unwrap().position.as_ref().unwrap();
            close(&[t.x, t.y, t.z], &[0.1, -0.2, 0.5], 1e-6, "the wrist position");
        }
        assert!(
            got[0].skeleton_fit.as_ref().unwrap().cold_start,
            "the first frame starts cold"
        );
        assert!(!got[1].skeleton_fit.as_ref().unwrap().cold_start, "the next ones warm");
    }
}

#[tokio::test]
async fn imu_frames_give_the_angles_through_the_models_axes() {
    let app = TestApp::spawn().await;
    let (patient, _, model) = patient_with_model(&app, "L-0004", 0.18).await;
    let mut first = start(latest(&patient), proto::StreamInput::Imu);
    let segments = [
        Segment::Hand,
        Segment::IndexMetacarpal,
        Segment::IndexProximal,
        Segment::IndexMiddle,
    ];
    first.imu_sensors = segments
        .iter()
        .map(|s| proto::ImuSensor {
            segment: s.number(),
            mounting: None,
        })
        .collect();
    let (tx, mut answers) = open(&app, first).await;
    ready(&mut answers).await;
    let world = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
    let chain = model.chain(Finger::Index);
    let mut sent = Vec::new();
    for k in 0..8u64 {
        let (_, theta) = pose(&model, 0.2 * k as f64);
        let orientations: Vec<f64> = segments
            .iter()
            .flat_map(|s| {
                let r = Finger::Index.joints()[..s.chain_joints_proximal()]
                    .iter()
                    .enumerate()
                    .fold(UnitQuaternion::identity(), |r, (i, j)| {
                        r * UnitQuaternion::from_axis_angle(
                            &Unit::new_normalize(chain.neutral_axis(i).0),
                            theta.get(*j),
                        )
                    });
                let q = world * r;
                [q.w, q.i, q.j, q.k]
            })
            .collect();
        tx.send(frame(k, Input::Imu(proto::ImuFrame { orientations })))
            .await
            .unwrap();
        sent.push(theta);
    }
    let got = frame_answers(&mut answers, 8).await;
    for (a, theta) in got.iter().zip(&sent) {
        for j in [
            JointId::IndexCMC,
            JointId::IndexMCP_FE,
            JointId::IndexMCP_AA,
            JointId::IndexPIP,
        ] {
            let v = a.joint_angles_rad[j.index()];
            assert!((v - theta.get(j)).abs() < 1e-9, "{j}: {v} vs {}", theta.get(j));
        }
        // DIP is not sensed: it follows PIP through the circular couplings.
        assert!(a.joint_angles_rad[JointId::IndexDIP.index()] != 0.0);
        // The ring finger is neither sensed nor derived from a sensed joint.
        assert_eq!(a.joint_angles_rad[JointId::RingPIP.index()], 0.0);
    }
}

/// A client that floods a tiny queue: frames drop (oldest first), every drop is counted, answers
/// stay in seq order, and the last frame sent is always answered (latest wins).
#[tokio::test]
async fn a_flood_into_a_tiny_queue_drops_the_oldest_frames_and_counts_them() {
    let app = TestApp::spawn().await;
    let (patient, _, model) = patient_with_model(&app, "L-0005", 0.18).await;
    let mut first = start(latest(&patient), proto::StreamInput::MediapipeHands);
    first.max_queued_frames = 2;
    let (tx, mut answers) = open(&app, first).await;
    assert_eq!(ready(&mut answers).await.max_queued_frames, 2);
    let tracker = nalgebra::Isometry3::identity();
    let n = 3000u64;
    let frames: Vec<_> = (0..n)
        .map(|k| {
            let (_, theta) = pose(&model, 0.7 * k as f64);
            frame(
                k,
                Input::Skeleton(proto::SkeletonFrame {
                    points: skeleton(&model, LandmarkLayout::MediaPipeHands, &theta, &tracker, 1.0),
                    weights: Vec::new(),
                }),
            )
        })
        .collect();
    for f in frames {
        tx.send(f).await.unwrap();
    }
    drop(tx);
    let mut seqs = Vec::new();
    let mut dropped = 0u64;
    while let Some(m) = tokio::time::timeout(Duration::from_secs(60), answers.message())
        .await
        .expect("in time")
        .expect("no error")
    {
        for a in m.answers {
            dropped += u64::from(a.dropped_frames);
            assert_eq!(a.dropped_total, dropped);
            seqs.push(a.seq);
        }
    }
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "seq order");
    assert_eq!(seqs.len() as u64 + dropped, n, "every frame answered or counted");
    assert!(dropped > 0, "a flood of slow fits into a queue of 2 drops frames");
    assert_eq!(seqs.last(), Some(&(n - 1)), "the newest frame is answered");
}

#[tokio::test]
async fn a_new_version_is_used_only_after_a_reload() {
    let app = TestApp::spawn().await;
    let (patient, v1, small) = patient_with_model(&app, "L-0006", 0.16).await;
    let (tx, mut answers) = open(&app, start(latest(&patient), proto::StreamInput::JointAngles)).await;
    assert_eq!(ready(&mut answers).await.model_version, v1);
    let (_, theta) = pose(&small, 0.4);
    let tip = |m: &HandModel| {
        let p = m.tip_position(Finger::Index, &theta);
        vec![p.x, p.y, p.z]
    };
    tx.send(frame(0, angles(&theta))).await.unwrap();
    let a = frame_answers(&mut answers, 1).await.remove(0);
    close(&a.tip_poses[..3], &tip(&small), 1e-12, "v1 tip");
    let v2 = app.create_model(&patient, spec(RIGHT, 0.21)).await;
    let large = local_model(&v2);
    tx.send(frame(1, angles(&theta))).await.unwrap();
    let a = frame_answers(&mut answers, 1).await.remove(0);
    close(&a.tip_poses[..3], &tip(&small), 1e-12, "still v1 without a reload");
    tx.send(proto::StreamKinematicsRequest {
        message: Some(Message::Reload(proto::StreamReload {})),
    })
    .await
    .unwrap();
    tx.send(frame(2, angles(&theta))).await.unwrap();
    let r = ready(&mut answers).await;
    assert!(r.reloaded);
    assert_eq!(r.model_version, v2.name);
    let a = frame_answers(&mut answers, 1).await.remove(0);
    assert_eq!(a.seq, 2);
    close(&a.tip_poses[..3], &tip(&large), 1e-12, "v2 after the reload");
}

#[tokio::test]
async fn bad_starts_and_bad_frames_end_the_stream_with_the_field_and_reason() {
    let app = TestApp::spawn().await;
    let (patient, _, _) = patient_with_model(&app, "L-0007", 0.18).await;
    let client = app.client_as(&app.key);
    let base = || start(latest(&patient), proto::StreamInput::JointAngles);
    let cases: Vec<(proto::StreamKinematicsStart, Code, &str, &str)> = vec![
        (
            proto::StreamKinematicsStart { input: 0, ..base() },
            Code::InvalidArgument,
            "start.input",
            "FIELD_REQUIRED",
        ),
        (
            proto::StreamKinematicsStart { input: 99, ..base() },
            Code::InvalidArgument,
            "start.input",
            "STREAM_INPUT_INVALID",
        ),
        (
            proto::StreamKinematicsStart { model: None, ..base() },
            Code::InvalidArgument,
            "start.model",
            "FIELD_REQUIRED",
        ),
        (
            proto::StreamKinematicsStart {
                fingertips: vec![1],
                ..base()
            },
            Code::InvalidArgument,
            "start.fingertips",
            "FIELD_UNEXPECTED",
        ),
        (
            proto::StreamKinematicsStart {
                max_queued_frames: 5000,
                ..base()
            },
            Code::InvalidArgument,
            "start.max_queued_frames",
            "OPTION_INVALID",
        ),
        (
            proto::StreamKinematicsStart {
                tee_session: format!("{patient}/sessions/00000000-0000-4000-8000-000000000000"),
                ..base()
            },
            Code::NotFound,
            "00000000-0000-4000-8000-000000000000",
            "SESSION_NOT_FOUND",
        ),
        (
            proto::StreamKinematicsStart {
                input: proto::StreamInput::Fingertips as i32,
                fingertips: vec![2, 2],
                ..base()
            },
            Code::InvalidArgument,
            "start.fingertips[1]",
            "FINGER_REPEATED",
        ),
        (
            proto::StreamKinematicsStart {
                input: proto::StreamInput::Imu as i32,
                imu_sensors: vec![proto::ImuSensor {
                    segment: 1,
                    mounting: None,
                }],
                ..base()
            },
            Code::InvalidArgument,
            "start.imu_sensors",
            "FIELD_REQUIRED",
        ),
        (
            proto::StreamKinematicsStart {
                model: Some(proto::ModelRef {
                    source: Some(proto::model_ref::Source::Version(format!("{patient}/models/9"))),
                }),
                ..base()
            },
            Code::NotFound,
            "",
            "MODEL_VERSION_NOT_FOUND",
        ),
    ];
    for (first, code, field, reason) in cases {
        let (_tx, mut answers) = open_as(&client, first).await;
        let end = end_of(&mut answers).await;
        assert_error(&end, code, field, reason);
    }

    // The first message must be a start.
    let (tx, rx) = mpsc::channel(4);
    tx.send(frame(0, angles(&JointAngles::ZERO))).await.unwrap();
    let mut answers = client
        .kinematics()
        .stream_kinematics(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    assert_error(
        &end_of(&mut answers).await,
        Code::InvalidArgument,
        "start",
        "FIELD_REQUIRED",
    );

    // Bad frames: the answers of the good ones, then the error naming the field.
    let mut beyond = JointAngles::ZERO;
    beyond.0[3] = 4.0;
    let bad: Vec<(proto::StreamKinematicsRequest, &str, &str)> = vec![
        (frame(1, angles(&JointAngles::ZERO)), "frame.seq", "SEQ_NOT_INCREASING"),
        (
            frame(
                5,
                Input::Imu(proto::ImuFrame {
                    orientations: vec![1.0, 0.0, 0.0, 0.0],
                }),
            ),
            "frame.imu",
            "FRAME_KIND_MISMATCH",
        ),
        (
            frame(
                5,
                Input::JointAngles(proto::JointAngleFrame {
                    values_rad: vec![0.0; 3],
                }),
            ),
            "frame.joint_angles.values_rad",
            "SAMPLE_WIDTH_MISMATCH",
        ),
        (
            frame(5, angles(&beyond)),
            "frame.joint_angles.values_rad[3]",
            "ANGLE_OUT_OF_DOMAIN",
        ),
        (
            proto::StreamKinematicsRequest {
                message: Some(Message::Start(base())),
            },
            "start",
            "START_REPEATED",
        ),
    ];
    for (bad, field, reason) in bad {
        let (tx, mut answers) = open_as(&client, base()).await;
        ready(&mut answers).await;
        tx.send(frame(1, angles(&JointAngles::ZERO))).await.unwrap();
        tx.send(bad).await.unwrap();
        let good = frame_answers(&mut answers, 1).await;
        assert_eq!(good[0].seq, 1);
        assert_error(&end_of(&mut answers).await, Code::InvalidArgument, field, reason);
    }
}

/// A revoked key ends its open live stream within the key cache TTL, long before the idle limit.
#[tokio::test]
async fn a_revoked_key_ends_its_live_stream() {
    let app = TestApp::spawn_with(|c| c.key_cache_ttl_ms = 300).await;
    let (patient, _, _) = patient_with_model(&app, "L-0008", 0.18).await;
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let key = app.new_key(&store, clinic, Role::ReadOnly).await;
    let (tx, mut answers) = open_as(
        &app.client_as(&key),
        start(latest(&patient), proto::StreamInput::JointAngles),
    )
    .await;
    ready(&mut answers).await;
    tx.send(frame(0, angles(&JointAngles::ZERO))).await.unwrap();
    frame_answers(&mut answers, 1).await;
    handmodel::store::TenancyRepository::revoke_api_key(&store, key_id(&key))
        .await
        .expect("revoked");
    let revoked = std::time::Instant::now();
    let end = end_of(&mut answers).await;
    assert_reason(&end, Code::Unauthenticated, "UNAUTHENTICATED");
    assert!(end.message().contains("revoked"), "{}", end.message());
    assert!(revoked.elapsed() < Duration::from_secs(10), "ended by the revocation");
    drop(tx);
    store.close().await;
}

/// Everything a stream answers until it ends OK: the frame answers and the tee's acks.
async fn drain(answers: &mut Answers) -> (Vec<proto::StreamFrameAnswer>, Vec<proto::StreamTeeAck>) {
    let (mut frames, mut acks) = (Vec::new(), Vec::new());
    while let Some(m) = tokio::time::timeout(Duration::from_secs(60), answers.message())
        .await
        .expect("in time")
        .expect("no error")
    {
        assert!(m.ready.is_none(), "no ready after the start: {m:?}");
        assert!(m.answers.is_empty() != m.recorded.is_empty(), "answers or acks: {m:?}");
        frames.extend(m.answers);
        acks.extend(m.recorded);
    }
    (frames, acks)
}

/// A JOINT_ANGLES session of `patient`'s right hand.
async fn joint_session(app: &TestApp, patient: &str) -> String {
    app.start_session(start_request(patient, KIND_JOINT_ANGLES)).await.name
}

/// The session's stored samples: (t_s, the 24 joint angles of each sample as stored).
async fn stored(app: &TestApp, session: &str) -> (Vec<f64>, Vec<f64>) {
    let mut chunks = app
        .sessions()
        .stream_session_samples(proto::StreamSessionSamplesRequest {
            name: session.to_owned(),
            from_seq: 0,
        })
        .await
        .expect("the samples")
        .into_inner();
    let (mut t, mut values) = (Vec::new(), Vec::new());
    let mut seq = 0;
    while let Some(c) = chunks.message().await.expect("a chunk") {
        assert_eq!(c.seq, seq, "chunks in seq order");
        seq += 1;
        assert!(c.t_s.len() <= 64, "a tee chunk holds 64 frames at most");
        t.extend(c.t_s);
        values.extend(c.values);
    }
    (t, values)
}

/// The acks cover the frames `seqs` in order, new chunks at consecutive chunk seqs from `first_chunk`.
#[track_caller]
fn acks_cover(acks: &[proto::StreamTeeAck], seqs: &[u64], first_chunk: u64) {
    let mut covered = Vec::new();
    for (chunk, a) in (first_chunk..).zip(acks.iter().filter(|a| !a.replayed)) {
        assert_eq!(a.chunk_seq, chunk, "{a:?}");
        let run: Vec<u64> = seqs
            .iter()
            .copied()
            .filter(|s| (a.first_frame_seq..=a.last_frame_seq).contains(s))
            .collect();
        assert_eq!(run.len(), a.frames as usize, "{a:?}");
        covered.extend(run);
    }
    assert_eq!(covered, seqs, "every frame acknowledged once, in order");
}

#[tokio::test]
async fn teed_landmark_frames_are_recorded_as_the_fitted_joint_angles() {
    let app = TestApp::spawn().await;
    let (patient, _, model) = patient_with_model(&app, "L-0021", 0.18).await;
    let session = joint_session(&app, &patient).await;
    let mut first = start(latest(&patient), proto::StreamInput::MediapipeHands);
    first.tee_session = session.clone();
    first.max_queued_frames = 4096;
    let (tx, mut answers) = open(&app, first).await;
    ready(&mut answers).await;
    let tracker = nalgebra::Isometry3::identity();
    let n = 150u64;
    for k in 0..n {
        let (_, theta) = pose(&model, 0.05 * k as f64);
        let points = skeleton(&model, LandmarkLayout::MediaPipeHands, &theta, &tracker, 1.0);
        tx.send(frame(
            k,
            Input::Skeleton(proto::SkeletonFrame {
                points,
                weights: Vec::new(),
            }),
        ))
        .await
        .unwrap();
    }
    drop(tx);
    let (frames, acks) = drain(&mut answers).await;
    assert_eq!(frames.len() as u64, n, "nothing dropped with a queue of 4,096");
    let seqs: Vec<u64> = (0..n).collect();
    acks_cover(&acks, &seqs, 0);
    assert_eq!(acks.last().map(|a| a.session_sample_count), Some(n));

    let (t, values) = stored(&app, &session).await;
    let expected_t: Vec<f64> = (0..n).map(|k| k as f64 / 90.0).collect();
    assert_eq!(t, expected_t, "the device times are the sample times");
    let expected: Vec<f64> = frames.iter().flat_map(|a| a.joint_angles_rad.clone()).collect();
    assert_eq!(values.len(), n as usize * JOINTS);
    assert!(
        values.iter().zip(&expected).all(|(a, b)| a.to_bits() == b.to_bits()),
        "the session holds the stream's fitted angles bit for bit"
    );
    let s = app.get_session(&session).await;
    assert_eq!(s.sample_count, n);
}

#[tokio::test]
async fn a_teed_flood_into_a_tiny_queue_drops_answers_but_records_every_frame() {
    let app = TestApp::spawn().await;
    let (patient, _, model) = patient_with_model(&app, "L-0022", 0.18).await;
    let session = joint_session(&app, &patient).await;
    let mut first = start(latest(&patient), proto::StreamInput::MediapipeHands);
    first.tee_session = session.clone();
    first.max_queued_frames = 2;
    let (tx, mut answers) = open(&app, first).await;
    ready(&mut answers).await;
    let tracker = nalgebra::Isometry3::identity();
    let n = 1500u64;
    let frames: Vec<_> = (0..n)
        .map(|k| {
            let (_, theta) = pose(&model, 0.7 * k as f64);
            let points = skeleton(&model, LandmarkLayout::MediaPipeHands, &theta, &tracker, 1.0);
            frame(
                k,
                Input::Skeleton(proto::SkeletonFrame {
                    points,
                    weights: Vec::new(),
                }),
            )
        })
        .collect();
    let sender = tokio::spawn(async move {
        for f in frames {
            tx.send(f).await.unwrap();
        }
    });
    let (answered, acks) = drain(&mut answers).await;
    sender.await.unwrap();
    let mut dropped = 0u64;
    for a in &answered {
        dropped += u64::from(a.dropped_frames);
        assert_eq!(a.dropped_total, dropped);
    }
    assert!(answered.windows(2).all(|w| w[0].seq < w[1].seq), "seq order");
    assert_eq!(answered.len() as u64 + dropped, n, "every frame answered or counted");
    assert!(dropped > 0, "a flood of slow fits into a queue of 2 drops answers");
    let seqs: Vec<u64> = (0..n).collect();
    acks_cover(&acks, &seqs, 0);

    let (t, values) = stored(&app, &session).await;
    assert_eq!(t.len() as u64, n, "every frame recorded, answered or not");
    assert_eq!(t, (0..n).map(|k| k as f64 / 90.0).collect::<Vec<_>>());
    for a in &answered {
        let k = a.seq as usize;
        assert!(
            values[k * JOINTS..(k + 1) * JOINTS]
                .iter()
                .zip(&a.joint_angles_rad)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "frame {k}: the stored angles are the answer's"
        );
    }
}

#[tokio::test]
async fn a_reconnect_that_resends_acknowledged_frames_stores_them_once() {
    let app = TestApp::spawn().await;
    let (patient, _, model) = patient_with_model(&app, "L-0023", 0.18).await;
    let session = joint_session(&app, &patient).await;
    let theta = |k: u64| pose(&model, 0.1 * k as f64).1;
    let teed = |s: &str| {
        let mut first = start(latest(&patient), proto::StreamInput::JointAngles);
        first.tee_session = s.to_owned();
        first.max_queued_frames = 4096;
        first
    };

    // The first connection records frames 0..100 and ends.
    let (tx, mut answers) = open(&app, teed(&session)).await;
    ready(&mut answers).await;
    for k in 0..100 {
        tx.send(frame(k, angles(&theta(k)))).await.unwrap();
    }
    drop(tx);
    let (_, acks) = drain(&mut answers).await;
    acks_cover(&acks, &(0..100).collect::<Vec<_>>(), 0);
    let chunks = acks.len() as u64;
    let last_ack = acks.last().copied().expect("acks");
    assert_eq!(last_ack.last_frame_seq, 99);

    // The second resends from the start of an acknowledged chunk well before its last ack, then goes on.
    let from = acks[1].first_frame_seq;
    let (tx, mut answers) = open(&app, teed(&session)).await;
    ready(&mut answers).await;
    for k in from..160 {
        tx.send(frame(k, angles(&theta(k)))).await.unwrap();
    }
    drop(tx);
    let (answered, acks) = drain(&mut answers).await;
    assert_eq!(answered.len() as u64, 160 - from, "resent frames are answered too");
    let replayed: Vec<_> = acks.iter().filter(|a| a.replayed).collect();
    assert_eq!(replayed.first().map(|a| a.first_frame_seq), Some(from));
    assert_eq!(replayed.last().map(|a| a.last_frame_seq), Some(99));
    assert_eq!(
        replayed.iter().map(|a| u64::from(a.frames)).sum::<u64>(),
        100 - from,
        "every resent frame acknowledged as replayed"
    );
    assert!(
        replayed.iter().all(|a| a.chunk_seq >= 1 && a.chunk_seq < chunks),
        "{replayed:?}"
    );
    acks_cover(&acks, &(100..160).collect::<Vec<_>>(), chunks);

    let (t, values) = stored(&app, &session).await;
    assert_eq!(
        t,
        (0..160).map(|k| k as f64 / 90.0).collect::<Vec<_>>(),
        "each sample stored once"
    );
    let expected: Vec<f64> = (0..160).flat_map(|k| theta(k).0).collect();
    assert_eq!(values, expected);

    // A resend with other angles than the stored ones is a conflict; nothing is stored.
    let (tx, mut answers) = open(&app, teed(&session)).await;
    ready(&mut answers).await;
    tx.send(frame(150, angles(&theta(3)))).await.unwrap();
    assert_error(&end_of(&mut answers).await, Code::Aborted, "frame", "CHUNK_CONFLICT");
    assert_eq!(app.get_session(&session).await.sample_count, 160);
}

#[tokio::test]
async fn a_tee_into_a_session_that_does_not_fit_is_refused() {
    let app = TestApp::spawn().await;
    let (patient, _, _) = patient_with_model(&app, "L-0024", 0.18).await;
    let (other, _, _) = patient_with_model(&app, "L-0025", 0.18).await;
    app.create_model(&patient, spec(LEFT, 0.18)).await;
    let others = joint_session(&app, &other).await;
    let closed = joint_session(&app, &patient).await;
    app.sessions()
        .close_session(proto::CloseSessionRequest { name: closed.clone() })
        .await
        .expect("closed");
    let left = app
        .start_session(proto::StartSessionRequest {
            side: LEFT,
            ..start_request(&patient, KIND_JOINT_ANGLES)
        })
        .await
        .name;
    let tips = app
        .start_session(proto::StartSessionRequest {
            fingertips: vec![2],
            ..start_request(&patient, KIND_FINGERTIPS)
        })
        .await
        .name;
    let cases = [
        (others, "PATIENT_MISMATCH"),
        (closed, "SESSION_CLOSED"),
        (left, "SIDE_MISMATCH"),
        (tips, "SAMPLE_LAYOUT_MISMATCH"),
    ];
    for (session, reason) in cases {
        let mut first = start(latest(&patient), proto::StreamInput::JointAngles);
        first.tee_session = session;
        let (_tx, mut answers) = open(&app, first).await;
        assert_error(
            &end_of(&mut answers).await,
            Code::FailedPrecondition,
            "start.tee_session",
            reason,
        );
    }

    // A tee is a write: a read-only key may stream but not record.
    let mine = joint_session(&app, &patient).await;
    let store = app.store().await;
    let read_only = app.new_key(&store, app.clinic_of(&app.key).await, Role::ReadOnly).await;
    store.close().await;
    let mut first = start(latest(&patient), proto::StreamInput::JointAngles);
    first.tee_session = mine.clone();
    let (_tx, mut answers) = open_as(&app.client_as(&read_only), first).await;
    let status = end_of(&mut answers).await;
    assert_eq!(status.code(), Code::PermissionDenied, "{status:?}");
    assert_eq!(app.get_session(&mine).await.sample_count, 0);

    // Another clinic's session is not found, as a missing one.
    let (_, key) = app.new_clinic("Clinic Tee", Role::ReadWrite).await;
    let theirs = app.client_as(&key);
    let their_patient = theirs
        .patients()
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: "T-0001".to_owned(),
                ..Default::default()
            }),
        })
        .await
        .expect("their patient")
        .into_inner()
        .name;
    theirs
        .models()
        .create_model_version(proto::CreateModelVersionRequest {
            parent: their_patient.clone(),
            request_id: String::new(),
            spec: Some(spec(RIGHT, 0.18)),
            changed_by: "test".to_owned(),
            reason: "integration test".to_owned(),
        })
        .await
        .expect("their model");
    let mut first = start(latest(&their_patient), proto::StreamInput::JointAngles);
    first.tee_session = mine;
    let (_tx, mut answers) = open_as(&theirs, first).await;
    let status = end_of(&mut answers).await;
    assert_eq!(status.code(), Code::NotFound, "{status:?}");
    assert!(
        status.message().contains("patient") || status.message().contains("session"),
        "{status:?}"
    );
}

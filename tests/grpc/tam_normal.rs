//! The TAM normal end to end: which hand's sessions are graded against the other hand's TAM
//! (only the one affected hand, when the patient says exactly one is affected), in every answer
//! that carries metrics: CloseSession, GetSession, ListSessions and GetProgress.

use handmodel::proto;

use super::helpers::*;

/// 2026-03-02T09:00:00Z, seconds since the epoch.
const T0_S: i64 = 1_772_442_000;
const HOUR_S: i64 = 3600;

const AFFECTED_UNSPECIFIED: i32 = proto::AffectedHands::Unspecified as i32;
const AFFECTED_RIGHT: i32 = proto::AffectedHands::Right as i32;
const AFFECTED_BOTH: i32 = proto::AffectedHands::Both as i32;

/// A patient with `affected_hands` and a model of each hand.
pub(super) async fn patient(app: &TestApp, reference: &str, affected_hands: i32) -> proto::Patient {
    let p = app
        .patients()
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: reference.to_owned(),
                affected_hands,
                ..Default::default()
            }),
        })
        .await
        .expect("patient created")
        .into_inner();
    assert_eq!(p.affected_hands, affected_hands);
    app.create_model(&p.name, spec(RIGHT, 0.185)).await;
    app.create_model(&p.name, spec(LEFT, 0.185)).await;
    p
}

/// A closed JOINT_ANGLES session of `side` starting `hour` hours after T0: one second at 100 Hz
/// in which the index MCP, PIP and DIP flex from 0 to `index_deg` (so the index TAM is their sum)
/// and every other joint stays at 0 (TAM 0).
pub(super) async fn closed(
    app: &TestApp,
    parent: &str,
    side: i32,
    exercise: &str,
    hour: i64,
    index_deg: [f64; 3],
) -> proto::Session {
    let mut req = start_request(parent, KIND_JOINT_ANGLES);
    req.side = side;
    req.exercise = exercise.to_owned();
    req.start_time = Some(prost_types::Timestamp {
        seconds: T0_S + hour * HOUR_S,
        nanos: 0,
    });
    let s = app.start_session(req).await;
    let n = 101;
    let t: Vec<f64> = (0..n).map(|i| i as f64 / 100.0).collect();
    let mut values = vec![0.0; n * JOINTS];
    for (i, ti) in t.iter().enumerate() {
        for (joint, deg) in [INDEX_MCP_FE, INDEX_PIP, INDEX_DIP].into_iter().zip(index_deg) {
            values[i * JOINTS + (joint - 1) as usize] = (deg * ti).to_radians();
        }
    }
    let (acks, end) = app.record(vec![session_chunk(&s.name, 0, t, values)]).await;
    assert!(end.is_none() && acks.len() == 1, "{acks:?} {end:?}");
    app.sessions()
        .close_session(proto::CloseSessionRequest { name: s.name })
        .await
        .expect("closed")
        .into_inner()
}

fn index(s: &proto::Session) -> proto::FingerMetrics {
    s.metrics
        .as_ref()
        .and_then(|m| m.fingers.iter().find(|f| f.finger == FINGER_INDEX))
        .cloned()
        .unwrap_or_else(|| panic!("no index TAM in {s:?}"))
}

/// Asserts the index finger's TAM, its normal, where the normal came from and the percentage.
#[track_caller]
fn assert_index(s: &proto::Session, tam: f64, normal: f64, from_other_hand: bool) {
    let f = index(s);
    // The degrees went through radians and back.
    assert!((f.tam_deg - tam).abs() < 1e-9, "TAM {} != {tam}", f.tam_deg);
    assert!((f.tam_normal_deg - normal).abs() < 1e-9, "normal {f:?}");
    assert_eq!(f.normal_from_other_hand, from_other_hand, "{f:?}");
    let percent = 100.0 * tam / normal;
    assert!(
        (f.tam_percent_of_normal - percent).abs() < 1e-9,
        "{} % != {percent} %",
        f.tam_percent_of_normal
    );
    let grade = match percent {
        p if p >= 100.0 => proto::TamGrade::Excellent,
        p if p >= 75.0 => proto::TamGrade::Good,
        p if p >= 50.0 => proto::TamGrade::Fair,
        _ => proto::TamGrade::Poor,
    };
    assert_eq!(f.tam_grade, grade as i32, "{f:?}");
}

/// Asserts the index TAM % series of one hand: the sessions and their values, in order.
#[track_caller]
fn assert_series(got: &[(String, f64)], expected: &[(&proto::Session, f64)]) {
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    let want: Vec<&str> = expected.iter().map(|(s, _)| s.name.as_str()).collect();
    assert_eq!(names, want);
    for ((_, value), (_, percent)) in got.iter().zip(expected) {
        assert!((value - percent).abs() < 1e-9, "{got:?}: {value} != {percent}");
    }
}

/// The index TAM % series of one hand: (session name, value) per point.
async fn tam_percent_series(app: &TestApp, parent: &str, side: i32) -> Vec<(String, f64)> {
    let progress = app
        .sessions()
        .get_progress(proto::GetProgressRequest {
            parent: parent.to_owned(),
            side,
            metrics: vec![proto::MetricSelector {
                kind: proto::MetricKind::TamPercent as i32,
                joint: 0,
                finger: FINGER_INDEX,
            }],
            ..Default::default()
        })
        .await
        .expect("progress")
        .into_inner();
    assert_eq!(progress.series.len(), 1);
    progress.series[0]
        .points
        .iter()
        .map(|p| (p.session.clone(), p.value))
        .collect()
}

async fn listed(app: &TestApp, parent: &str) -> Vec<proto::Session> {
    app.sessions()
        .list_sessions(proto::ListSessionsRequest {
            parent: parent.to_owned(),
            page_size: 100,
            ..Default::default()
        })
        .await
        .expect("list")
        .into_inner()
        .sessions
}

async fn set_affected_hands(app: &TestApp, p: &proto::Patient, affected_hands: i32) -> proto::Patient {
    let current = app
        .patients()
        .get_patient(proto::GetPatientRequest { name: p.name.clone() })
        .await
        .expect("patient")
        .into_inner();
    app.patients()
        .update_patient(proto::UpdatePatientRequest {
            patient: Some(proto::Patient {
                affected_hands,
                ..current
            }),
            update_mask: Some(prost_types::FieldMask {
                paths: vec!["affected_hands".to_owned()],
            }),
        })
        .await
        .expect("updated")
        .into_inner()
}

#[tokio::test]
async fn one_affected_hand_is_graded_against_the_unaffected_hands_latest_session() {
    let app = TestApp::spawn().await;
    let p = patient(&app, "T-0001", AFFECTED_RIGHT).await;
    // The unaffected left hand: index TAM 190, then (later start) 200; another exercise 100.
    let left_early = closed(&app, &p.name, LEFT, "fist", 0, [70.0, 80.0, 40.0]).await;
    let left = closed(&app, &p.name, LEFT, "fist", 1, [80.0, 80.0, 40.0]).await;
    let left_pinch = closed(&app, &p.name, LEFT, "pinch", 2, [40.0, 40.0, 20.0]).await;
    // The affected right hand, index TAM 150: 75 % of the left hand's latest 200 deg.
    let right = closed(&app, &p.name, RIGHT, "fist", 3, [60.0, 60.0, 30.0]).await;
    assert_index(&right, 150.0, 200.0, true);
    assert_eq!(app.get_session(&right.name).await, right);

    // The unaffected hand's own sessions are graded against 260 deg.
    assert_index(&left_early, 190.0, 260.0, false);
    assert_index(&left, 200.0, 260.0, false);
    assert_eq!(app.get_session(&left.name).await, left);
    // The other fingers (TAM 0 on both hands) have no usable other-hand normal either.
    let middle = right
        .metrics
        .as_ref()
        .and_then(|m| m.fingers.iter().find(|f| f.finger == FINGER_INDEX + 1))
        .expect("middle finger");
    assert_eq!((middle.tam_normal_deg, middle.normal_from_other_hand), (260.0, false));

    // An exercise the left hand has not done yet is graded against 260 deg.
    let right_grip = closed(&app, &p.name, RIGHT, "grip", 4, [60.0, 60.0, 30.0]).await;
    assert_index(&right_grip, 150.0, 260.0, false);
    // The left hand's session closed after the right hand's is still graded against 260 deg,
    // and becomes the normal of the right hand's.
    let left_grip = closed(&app, &p.name, LEFT, "grip", 5, [70.0, 70.0, 40.0]).await;
    assert_index(&left_grip, 180.0, 260.0, false);
    assert_index(&app.get_session(&right_grip.name).await, 150.0, 180.0, true);

    // ListSessions and GetProgress grade as GetSession does.
    let sessions = listed(&app, &p.name).await;
    assert_eq!(sessions.len(), 6);
    for s in &sessions {
        assert_eq!(s, &app.get_session(&s.name).await);
    }
    assert_series(
        &tam_percent_series(&app, &p.name, RIGHT).await,
        &[(&right, 75.0), (&right_grip, 100.0 * 150.0 / 180.0)],
    );
    assert_series(
        &tam_percent_series(&app, &p.name, LEFT).await,
        &[
            (&left_early, 100.0 * 190.0 / 260.0),
            (&left, 100.0 * 200.0 / 260.0),
            (&left_pinch, 100.0 * 100.0 / 260.0),
            (&left_grip, 100.0 * 180.0 / 260.0),
        ],
    );
}

#[tokio::test]
async fn sessions_closed_before_the_unaffected_hand_was_measured_share_its_normal() {
    let app = TestApp::spawn().await;
    let p = patient(&app, "T-0002", AFFECTED_RIGHT).await;
    // Closed while the left hand had no session: 260 deg then.
    let first = closed(&app, &p.name, RIGHT, "fist", 0, [40.0, 40.0, 20.0]).await;
    assert_index(&first, 100.0, 260.0, false);
    closed(&app, &p.name, LEFT, "fist", 1, [80.0, 80.0, 40.0]).await;
    let second = closed(&app, &p.name, RIGHT, "fist", 2, [60.0, 60.0, 30.0]).await;
    assert_index(&second, 150.0, 200.0, true);
    // Now both are graded against the left hand: one normal for the whole series.
    assert_index(&app.get_session(&first.name).await, 100.0, 200.0, true);
    assert_series(
        &tam_percent_series(&app, &p.name, RIGHT).await,
        &[(&first, 50.0), (&second, 75.0)],
    );

    // A correction of affected_hands regrades the closed sessions too.
    set_affected_hands(&app, &p, AFFECTED_BOTH).await;
    assert_index(&app.get_session(&first.name).await, 100.0, 260.0, false);
    assert_index(&app.get_session(&second.name).await, 150.0, 260.0, false);
    assert_series(
        &tam_percent_series(&app, &p.name, RIGHT).await,
        &[(&first, 100.0 * 100.0 / 260.0), (&second, 100.0 * 150.0 / 260.0)],
    );
    set_affected_hands(&app, &p, AFFECTED_RIGHT).await;
    assert_index(&app.get_session(&second.name).await, 150.0, 200.0, true);
}

#[tokio::test]
async fn with_both_hands_affected_or_unrecorded_every_session_is_graded_against_260() {
    let app = TestApp::spawn().await;
    for (reference, affected) in [("T-0003", AFFECTED_BOTH), ("T-0004", AFFECTED_UNSPECIFIED)] {
        let p = patient(&app, reference, affected).await;
        let left = closed(&app, &p.name, LEFT, "fist", 0, [80.0, 80.0, 40.0]).await;
        let right = closed(&app, &p.name, RIGHT, "fist", 1, [60.0, 60.0, 30.0]).await;
        let left_again = closed(&app, &p.name, LEFT, "fist", 2, [80.0, 80.0, 40.0]).await;
        assert_index(&left, 200.0, 260.0, false);
        assert_index(&right, 150.0, 260.0, false);
        assert_index(&left_again, 200.0, 260.0, false);
        for s in [&left, &right, &left_again] {
            assert_eq!(&app.get_session(&s.name).await, s, "{reference}");
        }
        assert_series(
            &tam_percent_series(&app, &p.name, RIGHT).await,
            &[(&right, 100.0 * 150.0 / 260.0)],
        );
    }
}

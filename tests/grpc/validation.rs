//! Property tests of request validation: arbitrary values for every RPC, against the real server
//! (port 0, fresh SQLite file, one server per property).
//!
//! Invariants checked for every case:
//! - the call answers `Ok` or a status whose code is not Unknown / Internal / Unavailable (no
//!   panic, no dropped connection), and every error carries a `google.rpc.ErrorInfo` with domain
//!   "handmodel.v1";
//! - a rejected write stores nothing (row counts of `patients`, `model_versions`,
//!   `idempotency_keys`, `recordings`, `sessions` and `session_chunks` unchanged), and read-only
//!   RPCs never store anything;
//! - a RecordSamples stream may store chunks and then refuse one (a partial success): there every
//!   acknowledged chunk is stored as sent, no unacknowledged chunk is stored, and the acks come
//!   one per chunk, in order, counting the session's samples;
//! - the server task is still running afterwards.
//!
//! The properties of the recording reads, DeleteRecording and SessionService count the cases each
//! RPC accepted and rejected, and fail unless both happened (`Tally`).

use std::f64::consts::PI;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use super::helpers::*;
use handmodel::kinematics::{Finger, HandModel, JointAngles, Modality};
use handmodel::proto::{self, model_ref::Source, pose_input::Angles};
use handmodel::sessions::imu::Segment;
use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};
use tonic::Code;
use tonic_types::StatusExt;

type CaseResult = Result<(), TestCaseError>;

const CALL_TIMEOUT: Duration = Duration::from_secs(30);

// ---------------------------------------------------------------------------------------------
// Harness

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

fn runner(cases: u32) -> TestRunner {
    TestRunner::new(Config {
        cases,
        // Only this file may be created: no regression files next to it.
        failure_persistence: None,
        max_shrink_iters: 256,
        ..Config::default()
    })
}

/// Runs the property and panics with proptest's report (which includes the minimal input).
fn run<S: Strategy>(cases: u32, strategy: S, test: impl Fn(S::Value) -> CaseResult)
where
    S::Value: std::fmt::Debug,
{
    if let Err(e) = runner(cases).run(&strategy, test) {
        panic!("{e}");
    }
}

/// The invariant of every error status.
fn check_status(context: &str, status: &tonic::Status) -> CaseResult {
    prop_assert!(
        !matches!(status.code(), Code::Unknown | Code::Internal | Code::Unavailable),
        "{context}: server failed instead of validating: {status:?}"
    );
    let details = status.get_error_details();
    let info = details.error_info();
    prop_assert!(info.is_some(), "{context}: no ErrorInfo in {status:?}");
    let info = info.unwrap();
    prop_assert_eq!(&info.domain, "handmodel.v1", "{}: {:?}", context, status);
    prop_assert!(!info.reason.is_empty(), "{context}: empty reason in {status:?}");
    Ok(())
}

/// Awaits a unary call with a timeout; `Ok(true)` if it succeeded, `Ok(false)` if it was
/// rejected (with a valid status).
async fn unary<T>(
    context: &str,
    call: impl Future<Output = Result<tonic::Response<T>, tonic::Status>>,
) -> Result<bool, TestCaseError> {
    match tokio::time::timeout(CALL_TIMEOUT, call).await {
        Err(_) => Err(TestCaseError::fail(format!(
            "{context}: no answer within {CALL_TIMEOUT:?}"
        ))),
        Ok(Ok(_)) => Ok(true),
        Ok(Err(status)) => {
            check_status(context, &status)?;
            Ok(false)
        }
    }
}

/// Awaits a server-streaming call and drains the stream; `Ok(true)` if it ended cleanly.
async fn streaming<T>(
    context: &str,
    call: impl Future<Output = Result<tonic::Response<tonic::Streaming<T>>, tonic::Status>>,
) -> Result<bool, TestCaseError> {
    let drain = async {
        let mut stream = match call.await {
            Ok(r) => r.into_inner(),
            Err(status) => return Err(status),
        };
        loop {
            match stream.message().await {
                Ok(Some(_)) => {}
                Ok(None) => return Ok(()),
                Err(status) => return Err(status),
            }
        }
    };
    match tokio::time::timeout(CALL_TIMEOUT, drain).await {
        Err(_) => Err(TestCaseError::fail(format!(
            "{context}: stream not done within {CALL_TIMEOUT:?}"
        ))),
        Ok(Ok(())) => Ok(true),
        Ok(Err(status)) => {
            check_status(context, &status)?;
            Ok(false)
        }
    }
}

/// A server with a persistent second connection to its database.
struct Fixture {
    app: TestApp,
    db: sqlx::SqlitePool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Counts {
    patients: i64,
    model_versions: i64,
    idempotency_keys: i64,
    recordings: i64,
    sessions: i64,
    session_chunks: i64,
}

impl Fixture {
    async fn spawn_with(configure: impl FnOnce(&mut handmodel::config::ServeConfig)) -> Fixture {
        let app = TestApp::spawn_with(configure).await;
        let db = app.db().await;
        Fixture { app, db }
    }

    async fn counts(&self) -> Counts {
        let mut n = [0i64; 6];
        for (i, table) in [
            "patients",
            "model_versions",
            "idempotency_keys",
            "recordings",
            "sessions",
            "session_chunks",
        ]
        .iter()
        .enumerate()
        {
            n[i] = sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}")))
                .fetch_one(&self.db)
                .await
                .expect("count");
        }
        Counts {
            patients: n[0],
            model_versions: n[1],
            idempotency_keys: n[2],
            recordings: n[3],
            sessions: n[4],
            session_chunks: n[5],
        }
    }

    fn alive(&self) -> CaseResult {
        let finished = self.app.server.as_ref().is_some_and(|s| s.is_finished());
        prop_assert!(!finished, "the server task ended");
        Ok(())
    }

    /// A rejected write stores nothing.
    async fn check_write(&self, context: &str, before: Counts, ok: bool) -> CaseResult {
        self.alive()?;
        if !ok {
            let after = self.counts().await;
            prop_assert_eq!(before, after, "{}: a rejected write changed the tables", context);
        }
        Ok(())
    }

    /// A read-only RPC stores nothing, accepted or not.
    async fn check_read(&self, context: &str, before: Counts) -> CaseResult {
        self.alive()?;
        let after = self.counts().await;
        prop_assert_eq!(before, after, "{}: a read-only call changed the tables", context);
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Strategies

/// Any f64: NaN, +-inf, subnormals, huge, tiny, plus the special values and a plausible range.
fn any_f64(plausible: std::ops::Range<f64>) -> BoxedStrategy<f64> {
    prop_oneof![
        12 => plausible,
        1 => proptest::num::f64::ANY,
        1 => prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(0.0),
            Just(-0.0),
            Just(f64::MAX),
            Just(f64::MIN),
            Just(f64::MIN_POSITIVE),
            Just(5e-324),
            Just(1e300),
            Just(-1e-300),
        ],
    ]
    .boxed()
}

/// A repeated field: often empty, else 1..len elements.
fn sparse<T: std::fmt::Debug + Clone + 'static>(
    element: impl Strategy<Value = T> + 'static,
    len: std::ops::Range<usize>,
) -> BoxedStrategy<Vec<T>> {
    prop_oneof![1 => Just(Vec::new()), 1 => vec(element, len)].boxed()
}

fn angle() -> BoxedStrategy<f64> {
    any_f64(-3.5..3.5)
}

/// An enum value: in range, 0, just out of range, negative, the extremes of i32, anything.
fn enum_i32(max: i32) -> BoxedStrategy<i32> {
    prop_oneof![
        30 => 1..=max,
        2 => Just(0),
        1 => Just(max + 1),
        1 => -3..0,
        // The extremes: a `v - 1` on i32::MIN overflowed in two enum conversions.
        1 => Just(i32::MIN),
        1 => Just(i32::MAX),
        1 => any::<i32>(),
    ]
    .boxed()
}

fn side() -> BoxedStrategy<i32> {
    enum_i32(2)
}
/// AffectedHands: 0 (unspecified) is valid too.
fn affected_hands() -> BoxedStrategy<i32> {
    enum_i32(3)
}
fn finger() -> BoxedStrategy<i32> {
    enum_i32(5)
}
fn joint() -> BoxedStrategy<i32> {
    enum_i32(24)
}
fn modality() -> BoxedStrategy<i32> {
    enum_i32(5)
}

const UUID: &str = "[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}";

/// Arbitrary text, including control characters and non-ASCII.
fn text() -> BoxedStrategy<String> {
    prop_oneof![
        Just(String::new()),
        any::<String>(),
        "\\PC{0,80}",
        ".{0,300}",
        "[ -~]{0,40}",
    ]
    .boxed()
}

fn request_id() -> BoxedStrategy<String> {
    prop_oneof![
        3 => Just(String::new()),
        3 => UUID,
        1 => Just("0b6c0a8e-2f4a-4c39-9a51-0d0f6f3a1c2e".to_owned()),
        1 => Just("00000000-0000-0000-0000-000000000000".to_owned()),
        1 => "[0-9A-F]{8}-[0-9A-F]{4}-[0-9A-F]{4}-[0-9A-F]{4}-[0-9A-F]{12}",
        2 => text(),
    ]
    .boxed()
}

fn clinic_reference() -> BoxedStrategy<String> {
    prop_oneof![
        12 => "[A-Za-z0-9._:-]{1,64}",
        1 => "[A-Za-z0-9._:-]{65,80}",
        1 => Just(String::new()),
        2 => text(),
    ]
    .boxed()
}

/// Patient resource names: the given existing ones, valid-looking ones and garbage.
fn patient_name(existing: Vec<String>) -> BoxedStrategy<String> {
    prop_oneof![
        12 => proptest::sample::select(existing),
        2 => UUID.prop_map(|u| format!("patients/{u}")),
        1 => "patients/\\PC{0,40}",
        1 => "patients/[0-9a-f-]{0,40}/models/[0-9]{1,3}",
        1 => Just("patients/".to_owned()),
        2 => text(),
    ]
    .boxed()
}

/// Model version names: the given existing ones, valid-looking ones and garbage.
fn version_name(existing: Vec<String>, patients: Vec<String>) -> BoxedStrategy<String> {
    prop_oneof![
        12 => proptest::sample::select(existing),
        2 => (proptest::sample::select(patients), "-?[0-9]{1,12}")
            .prop_map(|(p, n)| format!("{p}/models/{n}")),
        1 => (UUID, 0u32..5).prop_map(|(u, n)| format!("patients/{u}/models/{n}")),
        1 => "patients/[0-9a-f-]{0,40}/models/\\PC{0,20}",
        2 => text(),
    ]
    .boxed()
}

fn page_size() -> BoxedStrategy<i32> {
    prop_oneof![6 => 0..5, 1 => 995..1005, 1 => any::<i32>()].boxed()
}

/// Page tokens: genuine ones, genuine ones with a character changed, and garbage.
fn page_token(genuine: Vec<String>) -> BoxedStrategy<String> {
    let mutated = genuine.clone();
    prop_oneof![
        6 => proptest::sample::select(genuine),
        2 => (proptest::sample::select(mutated), any::<prop::sample::Index>(), any::<char>())
            .prop_map(|(t, i, c)| {
                let mut chars: Vec<char> = t.chars().collect();
                if !chars.is_empty() {
                    let at = i.index(chars.len());
                    chars[at] = c;
                }
                chars.into_iter().collect()
            }),
        1 => Just(String::new()),
        1 => "[A-Za-z0-9_-]{0,80}",
        2 => text(),
    ]
    .boxed()
}

fn vector3() -> BoxedStrategy<proto::Vector3> {
    (any_f64(-0.3..0.3), any_f64(-0.3..0.3), any_f64(-0.3..0.3))
        .prop_map(|(x, y, z)| proto::Vector3 { x, y, z })
        .boxed()
}

fn quaternion() -> BoxedStrategy<proto::Quaternion> {
    prop_oneof![
        2 => (any_f64(-1.0..1.0), any_f64(-1.0..1.0), any_f64(-1.0..1.0), any_f64(-1.0..1.0))
            .prop_map(|(w, x, y, z)| proto::Quaternion { w, x, y, z }),
        // Close to unit norm.
        1 => (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0, -2e-3f64..2e-3).prop_map(
            |(w, x, y, z, e)| {
                let n = (w * w + x * x + y * y + z * z).sqrt().max(1e-9);
                proto::Quaternion { w: w / n + e, x: x / n, y: y / n, z: z / n }
            }
        ),
        1 => Just(proto::Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
    ]
    .boxed()
}

fn joint_values() -> BoxedStrategy<Vec<proto::JointValue>> {
    let value = (joint(), angle()).prop_map(|(joint, value_rad)| proto::JointValue { joint, value_rad });
    sparse(value, 0..8)
}

fn model_spec() -> BoxedStrategy<proto::ModelSpec> {
    let segment = (
        finger(),
        prop_oneof![4 => 0u32..6, 1 => any::<u32>()],
        any_f64(0.005..0.08),
    )
        .prop_map(|(finger, segment, length_m)| proto::SegmentOverride {
            finger,
            segment,
            length_m,
        });
    let betas = (
        finger(),
        prop_oneof![3 => vec(any_f64(-0.5..0.5), 4..=4), 1 => vec(any_f64(-0.5..0.5), 0..8)],
    )
        .prop_map(|(finger, betas_rad)| proto::FingerBetas { finger, betas_rad });
    let coefficient =
        (joint(), joint(), any_f64(-11.0..11.0), any_f64(-3.5..3.5)).prop_map(|(child, parent, k, b_rad)| {
            proto::CouplingCoefficient {
                child,
                parent,
                k,
                b_rad,
            }
        });
    let coupling =
        (modality(), sparse(coefficient, 0..8), any::<bool>()).prop_map(|(modality, couplings, replace_preset)| {
            proto::CouplingOverride {
                modality,
                couplings,
                replace_preset,
            }
        });
    let limit = (joint(), angle(), angle()).prop_map(|(joint, lower_rad, upper_rad)| proto::JointLimit {
        joint,
        lower_rad,
        upper_rad,
    });
    let axis = (joint(), proptest::option::weighted(0.9, vector3()))
        .prop_map(|(joint, axis)| proto::AxisOverride { joint, axis });
    let random = (
        side(),
        any_f64(0.09..0.31),
        proptest::option::of(any_f64(0.04..0.16)),
        enum_i32(2),
        sparse(segment, 0..8),
        sparse(betas, 0..8),
        sparse(coupling, 0..4),
        sparse(limit, 0..8),
        sparse(axis, 0..8),
    )
        .prop_map(
            |(
                side,
                hand_length_m,
                hand_breadth_m,
                scaling_method,
                segment_overrides,
                betas,
                couplings,
                safe_limits,
                axis_overrides,
            )| proto::ModelSpec {
                side,
                hand_length_m,
                hand_breadth_m,
                scaling_method,
                segment_overrides,
                betas,
                couplings,
                safe_limits,
                axis_overrides,
            },
        );
    // Plain specs that mostly validate, so the accepting paths run too.
    let plain =
        (side(), any_f64(0.09..0.31), enum_i32(2)).prop_map(|(side, hand_length_m, scaling_method)| proto::ModelSpec {
            side,
            hand_length_m,
            scaling_method,
            ..Default::default()
        });
    prop_oneof![1 => random, 1 => plain].boxed()
}

fn model_ref(version: String, patient: String) -> BoxedStrategy<Option<proto::ModelRef>> {
    let source = prop_oneof![
        6 => Just(Source::Version(version.clone())),
        1 => version_name(vec![version], vec![patient.clone()]).prop_map(Source::Version),
        2 => (patient_name(vec![patient]), side())
            .prop_map(|(patient, side)| Source::Latest(proto::LatestModel { patient, side })),
        1 => Just(Source::InlineSpec(spec(RIGHT, 0.18))),
        2 => model_spec().prop_map(Source::InlineSpec),
    ];
    prop_oneof![
        1 => Just(None),
        1 => Just(Some(proto::ModelRef { source: None })),
        30 => source.prop_map(|s| Some(proto::ModelRef { source: Some(s) })),
    ]
    .boxed()
}

fn pose_input() -> BoxedStrategy<Option<proto::PoseInput>> {
    prop_oneof![
        1 => Just(None),
        1 => Just(Some(proto::PoseInput { angles: None })),
        12 => joint_values().prop_map(|values| Some(proto::PoseInput {
            angles: Some(Angles::Q(proto::Coordinates { values })),
        })),
        12 => joint_values().prop_map(|values| Some(proto::PoseInput {
            angles: Some(Angles::Joints(proto::JointAngles { values })),
        })),
    ]
    .boxed()
}

fn ik_problem() -> BoxedStrategy<proto::IkProblem> {
    let target = (
        finger(),
        proptest::option::weighted(0.95, vector3()),
        proptest::option::of(quaternion()),
    )
        .prop_map(|(finger, position, orientation)| proto::IkTarget {
            finger,
            position,
            orientation,
        });
    (
        prop_oneof![1 => vec(target.clone(), 0..7), 4 => vec(target, 1..3)],
        joint_values(),
    )
        .prop_map(|(targets, seed)| proto::IkProblem { targets, seed })
        .boxed()
}

fn ik_options() -> BoxedStrategy<Option<proto::IkOptions>> {
    let options = (
        any_f64(1e-6..1e-2),
        any_f64(1e-6..1e-1),
        any_f64(0.0..0.2),
        prop_oneof![3 => 0u32..100, 1 => 9_990u32..10_010, 1 => any::<u32>()],
    )
        .prop_map(
            |(position_tolerance_m, orientation_tolerance_rad, orientation_weight_m_per_rad, max_iterations)| {
                proto::IkOptions {
                    position_tolerance_m,
                    orientation_tolerance_rad,
                    orientation_weight_m_per_rad,
                    // The iteration budget is bounded so debug runs stay quick; larger budgets
                    // are kept only when they are over the limit (rejected without work).
                    max_iterations: if (1_000..=10_000).contains(&max_iterations) {
                        max_iterations % 200
                    } else {
                        max_iterations
                    },
                }
            },
        );
    prop_oneof![1 => Just(None), 2 => options.prop_map(Some)].boxed()
}

// ---------------------------------------------------------------------------------------------
// Fixtures

struct Stored {
    fx: Fixture,
    patients: Vec<String>,
    versions: Vec<String>,
    patient_tokens: Vec<String>,
    version_tokens: Vec<String>,
}

/// A server with three patients, two versions of the first and genuine page tokens.
async fn stored(configure: impl FnOnce(&mut handmodel::config::ServeConfig)) -> Stored {
    let fx = Fixture::spawn_with(configure).await;
    let mut patients = Vec::new();
    for i in 0..3 {
        patients.push(fx.app.create_patient(&format!("P-{i}")).await.name);
    }
    let versions = vec![
        fx.app.create_model(&patients[0], spec(RIGHT, 0.18)).await.name,
        fx.app.create_model(&patients[0], spec(LEFT, 0.19)).await.name,
    ];
    let patient_tokens = vec![
        fx.app
            .patients()
            .list_patients(proto::ListPatientsRequest {
                page_size: 1,
                page_token: String::new(),
            })
            .await
            .unwrap()
            .into_inner()
            .next_page_token,
    ];
    let version_tokens = vec![
        fx.app
            .models()
            .list_model_versions(proto::ListModelVersionsRequest {
                parent: patients[0].clone(),
                side: 0,
                page_size: 1,
                page_token: String::new(),
            })
            .await
            .unwrap()
            .into_inner()
            .next_page_token,
    ];
    Stored {
        fx,
        patients,
        versions,
        patient_tokens,
        version_tokens,
    }
}

// ---------------------------------------------------------------------------------------------
// PatientService

#[test]
fn create_patient_validates_and_stores_nothing_on_rejection() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let strategy = (
        request_id(),
        proptest::option::weighted(0.9, (clinic_reference(), side(), affected_hands(), text(), text())),
    );
    run(128, strategy, |(request_id, patient)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let patient = patient.map(
                |(clinic_reference, dominant_side, affected_hands, name, etag)| proto::Patient {
                    name,
                    clinic_reference,
                    dominant_side,
                    create_time: None,
                    update_time: None,
                    etag,
                    affected_hands,
                },
            );
            let ok = unary(
                "CreatePatient",
                s.fx.app
                    .patients()
                    .create_patient(proto::CreatePatientRequest { request_id, patient }),
            )
            .await?;
            s.fx.check_write("CreatePatient", before, ok).await
        })
    });
}

#[test]
fn get_and_list_patients_validate() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let get = patient_name(s.patients.clone()).prop_map(|name| (name, 0, String::new(), true));
    let list = (page_size(), page_token(s.patient_tokens.clone()))
        .prop_map(|(size, token)| (String::new(), size, token, false));
    run(192, prop_oneof![get, list], |(name, page_size, page_token, is_get)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            if is_get {
                unary(
                    "GetPatient",
                    s.fx.app.patients().get_patient(proto::GetPatientRequest { name }),
                )
                .await?;
            } else {
                unary(
                    "ListPatients",
                    s.fx.app
                        .patients()
                        .list_patients(proto::ListPatientsRequest { page_size, page_token }),
                )
                .await?;
            }
            s.fx.check_read("Get/ListPatients", before).await
        })
    });
}

fn mask_path() -> BoxedStrategy<String> {
    prop_oneof![
        3 => Just("clinic_reference".to_owned()),
        3 => Just("dominant_side".to_owned()),
        3 => Just("affected_hands".to_owned()),
        1 => Just("name".to_owned()),
        1 => Just("etag".to_owned()),
        1 => Just("create_time".to_owned()),
        1 => Just("*".to_owned()),
        1 => Just("patient.clinic_reference".to_owned()),
        1 => text(),
    ]
    .boxed()
}

#[test]
fn update_patient_validates_and_changes_nothing_on_rejection() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let target = s.patients[1].clone();
    // etag: Some(None) = the current etag, Some(Some(x)) = x, None = empty.
    let etag = prop_oneof![
        3 => Just(Some(None)),
        1 => Just(None),
        1 => text().prop_map(|e| Some(Some(e))),
    ];
    let patient = proptest::option::weighted(
        0.9,
        (
            patient_name(vec![target.clone()]),
            clinic_reference(),
            side(),
            affected_hands(),
            etag,
        ),
    );
    let mask = proptest::option::weighted(0.9, vec(mask_path(), 0..5));
    run(128, (patient, mask), |(patient, mask)| {
        rt.block_on(async {
            let get = || async {
                s.fx.app
                    .patients()
                    .get_patient(proto::GetPatientRequest { name: target.clone() })
                    .await
                    .expect("target patient exists")
                    .into_inner()
            };
            let current = get().await;
            let before = s.fx.counts().await;
            let patient = patient.map(
                |(name, clinic_reference, dominant_side, affected_hands, etag)| proto::Patient {
                    name,
                    clinic_reference,
                    dominant_side,
                    create_time: None,
                    update_time: None,
                    etag: match etag {
                        Some(None) => current.etag.clone(),
                        Some(Some(e)) => e,
                        None => String::new(),
                    },
                    affected_hands,
                },
            );
            let update_mask = mask.map(|paths| prost_types::FieldMask { paths });
            let ok = unary(
                "UpdatePatient",
                s.fx.app
                    .patients()
                    .update_patient(proto::UpdatePatientRequest { patient, update_mask }),
            )
            .await?;
            s.fx.check_write("UpdatePatient", before, ok).await?;
            if !ok {
                let after = get().await;
                prop_assert_eq!(&current, &after, "a rejected UpdatePatient changed the patient");
            }
            Ok(())
        })
    });
}

#[test]
fn delete_patient_validates_and_deletes_nothing_on_rejection() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    // (use a fresh patient?, give it a model?, name otherwise, etag choice)
    let etag = prop_oneof![
        2 => Just(None),
        2 => Just(Some(None)),
        1 => text().prop_map(|e| Some(Some(e))),
    ];
    let strategy = (any::<bool>(), any::<bool>(), patient_name(s.patients.clone()), etag);
    run(128, strategy, |(fresh, with_model, name, etag)| {
        rt.block_on(async {
            let (name, current_etag) = if fresh {
                let p =
                    s.fx.app
                        .create_patient(&format!("D-{}", uuid::Uuid::new_v4().simple()))
                        .await;
                if with_model {
                    s.fx.app.create_model(&p.name, spec(LEFT, 0.2)).await;
                }
                (p.name, p.etag)
            } else {
                let etag =
                    s.fx.app
                        .patients()
                        .get_patient(proto::GetPatientRequest { name: name.clone() })
                        .await
                        .map(|p| p.into_inner().etag)
                        .unwrap_or_default();
                (name, etag)
            };
            let before = s.fx.counts().await;
            let etag = match etag {
                None => String::new(),
                Some(None) => current_etag,
                Some(Some(e)) => e,
            };
            let ok = unary(
                "DeletePatient",
                s.fx.app
                    .patients()
                    .delete_patient(proto::DeletePatientRequest { name, etag }),
            )
            .await?;
            s.fx.check_write("DeletePatient", before, ok).await
        })
    });
}

// ---------------------------------------------------------------------------------------------
// ModelService

#[test]
fn create_model_version_validates_and_stores_nothing_on_rejection() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let strategy = (
        patient_name(s.patients.clone()),
        request_id(),
        proptest::option::weighted(0.9, model_spec()),
        prop_oneof![4 => "[ -~]{0,20}", 1 => text()],
        prop_oneof![4 => "[ -~]{0,20}", 1 => text()],
    );
    run(128, strategy, |(parent, request_id, spec, changed_by, reason)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let ok = unary(
                "CreateModelVersion",
                s.fx.app
                    .models()
                    .create_model_version(proto::CreateModelVersionRequest {
                        parent,
                        request_id,
                        spec,
                        changed_by,
                        reason,
                    }),
            )
            .await?;
            s.fx.check_write("CreateModelVersion", before, ok).await
        })
    });
}

#[derive(Debug, Clone)]
enum ModelRead {
    Get(String),
    Latest(String, i32),
    List(String, i32, i32, String),
    Urdf(String, i32),
}

#[test]
fn model_reads_validate() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let versions = || version_name(s.versions.clone(), s.patients.clone());
    let patients = || patient_name(s.patients.clone());
    let strategy = prop_oneof![
        versions().prop_map(ModelRead::Get),
        (patients(), side()).prop_map(|(p, side)| ModelRead::Latest(p, side)),
        (patients(), side(), page_size(), page_token(s.version_tokens.clone()))
            .prop_map(|(p, side, size, token)| ModelRead::List(p, side, size, token)),
        (versions(), modality()).prop_map(|(v, m)| ModelRead::Urdf(v, m)),
    ];
    run(256, strategy, |read| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let models = s.fx.app.models();
            let mut m = models.clone();
            let context = format!("{read:?}");
            match read {
                ModelRead::Get(name) => {
                    unary(&context, m.get_model_version(proto::GetModelVersionRequest { name })).await?
                }
                ModelRead::Latest(parent, side) => {
                    unary(
                        &context,
                        m.get_latest_model_version(proto::GetLatestModelVersionRequest { parent, side }),
                    )
                    .await?
                }
                ModelRead::List(parent, side, page_size, page_token) => {
                    unary(
                        &context,
                        m.list_model_versions(proto::ListModelVersionsRequest {
                            parent,
                            side,
                            page_size,
                            page_token,
                        }),
                    )
                    .await?
                }
                ModelRead::Urdf(name, modality) => {
                    unary(&context, m.export_urdf(proto::ExportUrdfRequest { name, modality })).await?
                }
            };
            s.fx.check_read(&context, before).await
        })
    });
}

// ---------------------------------------------------------------------------------------------
// KinematicsService

#[test]
fn forward_kinematics_validates() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let strategy = (
        model_ref(s.versions[0].clone(), s.patients[0].clone()),
        modality(),
        pose_input(),
        any::<bool>(),
        any::<bool>(),
        any::<bool>(),
    );
    run(128, strategy, |(model, modality, input, clamp, frames, angles)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            unary(
                "ForwardKinematics",
                s.fx.app
                    .kinematics()
                    .forward_kinematics(proto::ForwardKinematicsRequest {
                        model,
                        modality,
                        input,
                        clamp,
                        include_joint_frames: frames,
                        include_joint_angles: angles,
                    }),
            )
            .await?;
            s.fx.check_read("ForwardKinematics", before).await
        })
    });
}

#[test]
fn inverse_kinematics_validates() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let strategy = (
        model_ref(s.versions[0].clone(), s.patients[0].clone()),
        modality(),
        proptest::option::weighted(0.9, ik_problem()),
        ik_options(),
    );
    run(128, strategy, |(model, modality, problem, options)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            unary(
                "InverseKinematics",
                s.fx.app
                    .kinematics()
                    .inverse_kinematics(proto::InverseKinematicsRequest {
                        model,
                        modality,
                        problem,
                        options,
                    }),
            )
            .await?;
            s.fx.check_read("InverseKinematics", before).await
        })
    });
}

#[test]
fn batch_forward_kinematics_validates() {
    let rt = runtime();
    let s = rt.block_on(stored(|c| c.max_batch = 5));
    let strategy = (
        model_ref(s.versions[0].clone(), s.patients[0].clone()),
        modality(),
        vec(pose_input(), 0..8),
        any::<bool>(),
        any::<bool>(),
        any::<bool>(),
    );
    run(128, strategy, |(model, modality, inputs, clamp, frames, angles)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let inputs = inputs
                .into_iter()
                .map(|i| i.unwrap_or(proto::PoseInput { angles: None }))
                .collect();
            streaming(
                "BatchForwardKinematics",
                s.fx.app
                    .kinematics()
                    .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
                        model,
                        modality,
                        inputs,
                        clamp,
                        include_joint_frames: frames,
                        include_joint_angles: angles,
                    }),
            )
            .await?;
            s.fx.check_read("BatchForwardKinematics", before).await
        })
    });
}

#[test]
fn batch_inverse_kinematics_validates() {
    let rt = runtime();
    let s = rt.block_on(stored(|c| c.max_batch = 3));
    let strategy = (
        model_ref(s.versions[0].clone(), s.patients[0].clone()),
        modality(),
        vec(ik_problem(), 0..5),
        ik_options(),
    );
    run(64, strategy, |(model, modality, problems, options)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            streaming(
                "BatchInverseKinematics",
                s.fx.app
                    .kinematics()
                    .batch_inverse_kinematics(proto::BatchInverseKinematicsRequest {
                        model,
                        modality,
                        problems,
                        options,
                    }),
            )
            .await?;
            s.fx.check_read("BatchInverseKinematics", before).await
        })
    });
}

#[test]
fn workspace_validates() {
    let rt = runtime();
    // A small sample limit keeps accepted grids cheap in a debug build; bigger grids must be
    // refused with RESOURCE_EXHAUSTED (checked like every other error).
    let s = rt.block_on(stored(|c| c.max_workspace_samples = 20_000));
    let step = prop_oneof![
        4 => 0.05f64..1.5,
        1 => 0.02f64..0.05,
        1 => 1e-12f64..0.02,
        2 => any_f64(-1.0..1.0),
    ];
    let voxel = prop_oneof![3 => 1e-3f64..0.05, 2 => any_f64(-0.1..0.1)];
    let strategy = (
        model_ref(s.versions[0].clone(), s.patients[0].clone()),
        modality(),
        finger(),
        prop_oneof![2 => Just(0), 1 => joint()],
        step,
        voxel,
    );
    run(
        128,
        strategy,
        |(model, modality, finger, joint, step_rad, voxel_edge_m)| {
            rt.block_on(async {
                let before = s.fx.counts().await;
                streaming(
                    "Workspace",
                    s.fx.app.kinematics().workspace(proto::WorkspaceRequest {
                        model,
                        modality,
                        finger,
                        joint,
                        step_rad,
                        voxel_edge_m,
                    }),
                )
                .await?;
                s.fx.check_read("Workspace", before).await
            })
        },
    );
}

// ---------------------------------------------------------------------------------------------
// CalibrationService

fn orientation_sample() -> BoxedStrategy<proto::OrientationSample> {
    (
        any_f64(0.0..20.0),
        proptest::option::weighted(0.95, quaternion()),
        proptest::option::weighted(0.95, quaternion()),
    )
        .prop_map(|(t_s, proximal, distal)| proto::OrientationSample { t_s, proximal, distal })
        .boxed()
}

fn imu_sample() -> BoxedStrategy<proto::ImuSample> {
    (
        proptest::option::weighted(0.95, vector3()),
        proptest::option::weighted(0.95, vector3()),
        proptest::option::weighted(0.3, vector3()),
    )
        .prop_map(|(gyro_rad_s, accel_m_s2, mag)| proto::ImuSample {
            gyro_rad_s,
            accel_m_s2,
            mag,
        })
        .boxed()
}

fn raw_sample() -> BoxedStrategy<proto::RawSample> {
    (
        any_f64(0.0..20.0),
        proptest::option::weighted(0.95, imu_sample()),
        proptest::option::weighted(0.95, imu_sample()),
    )
        .prop_map(|(t_s, proximal, distal)| proto::RawSample { t_s, proximal, distal })
        .boxed()
}

fn upload_messages(patients: Vec<String>) -> BoxedStrategy<Vec<proto::UploadRecordingRequest>> {
    use proto::upload_recording_request::Part;
    let header = (
        patient_name(patients),
        request_id(),
        joint(),
        side(),
        proptest::option::weighted(0.3, quaternion()),
        proptest::option::weighted(0.3, quaternion()),
        proptest::option::weighted(
            0.4,
            (any_f64(1.0..500.0), any_f64(0.0..1.0))
                .prop_map(|(sample_rate_hz, gain)| proto::MadgwickSettings { sample_rate_hz, gain }),
        ),
    )
        .prop_map(
            |(parent, request_id, joint, side, proximal_mounting, distal_mounting, raw)| proto::RecordingHeader {
                parent,
                request_id,
                joint,
                side,
                proximal_mounting,
                distal_mounting,
                raw,
            },
        );
    let chunk = (0u32..4, vec(orientation_sample(), 0..12), vec(raw_sample(), 0..6)).prop_map(
        |(sequence, orientations, raw)| proto::SampleChunk {
            sequence,
            orientations,
            raw,
        },
    );
    let part = prop_oneof![
        1 => header.clone().prop_map(|h| Some(Part::Header(h))),
        6 => chunk.prop_map(|c| Some(Part::Chunk(c))),
        1 => Just(None),
    ];
    (proptest::option::weighted(0.9, header), vec(part, 0..5))
        .prop_map(|(first, rest)| {
            first
                .map(|h| Some(Part::Header(h)))
                .into_iter()
                .chain(rest)
                .map(|part| proto::UploadRecordingRequest { part })
                .collect()
        })
        .boxed()
}

fn recording_name(existing: Vec<String>, patients: Vec<String>) -> BoxedStrategy<String> {
    prop_oneof![
        2 => proptest::sample::select(existing),
        1 => (proptest::sample::select(patients), UUID).prop_map(|(p, r)| format!("{p}/recordings/{r}")),
        1 => text(),
    ]
    .boxed()
}

fn identify_options() -> BoxedStrategy<Option<proto::IdentifyOptions>> {
    proptest::option::weighted(
        0.8,
        (any_f64(0.0..3.0), any_f64(0.0..0.6), any::<bool>()).prop_map(
            |(static_s, min_angle_rad, include_trajectory)| proto::IdentifyOptions {
                static_s,
                min_angle_rad,
                include_trajectory,
                reference_angle_rad: None,
            },
        ),
    )
    .boxed()
}

#[test]
fn upload_recording_validates_and_stores_nothing_on_rejection() {
    let rt = runtime();
    let s = rt.block_on(stored(|c| c.max_samples_per_chunk = 8));
    run(160, upload_messages(s.patients.clone()), |messages| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let ok = unary(
                "UploadRecording",
                s.fx.app.calibration().upload_recording(tokio_stream::iter(messages)),
            )
            .await?;
            s.fx.check_write("UploadRecording", before, ok).await
        })
    });
}

#[test]
fn identify_and_apply_calibration_validate() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    // One genuine recording of the first patient's right hand (it has a right-hand version).
    let recording = rt.block_on(async {
        let axis = nalgebra::Unit::new_normalize(nalgebra::Vector3::new(0.998, 0.024, 0.061));
        let mut options = handmodel::calibration::synth::SynthOptions::new(3, axis);
        options.samples = 400;
        let samples = handmodel::calibration::synth::orientation_recording(&options);
        s.fx.app
            .upload(orientation_upload(&s.patients[0], INDEX_PIP, RIGHT, &samples))
            .await
            .expect("genuine upload")
            .name
    });
    let names = recording_name(vec![recording], s.patients.clone());
    let strategy = (
        names,
        identify_options(),
        any::<bool>(),
        prop_oneof![
            Just(String::new()),
            version_name(s.versions.clone(), s.patients.clone())
        ],
        request_id(),
        text(),
    );
    run(
        96,
        strategy,
        |(name, options, apply, base_version, request_id, changed_by)| {
            rt.block_on(async {
                let before = s.fx.counts().await;
                if apply {
                    let ok = unary(
                        "ApplyCalibration",
                        s.fx.app
                            .calibration()
                            .apply_calibration(proto::ApplyCalibrationRequest {
                                recording: name,
                                base_version,
                                options,
                                request_id,
                                changed_by,
                                accept_poor: false,
                                accept_implausible: false,
                            }),
                    )
                    .await?;
                    s.fx.check_write("ApplyCalibration", before, ok).await
                } else {
                    unary(
                        "IdentifyAxis",
                        s.fx.app
                            .calibration()
                            .identify_axis(proto::IdentifyAxisRequest { name, options }),
                    )
                    .await?;
                    s.fx.check_read("IdentifyAxis", before).await
                }
            })
        },
    );
}

// ---------------------------------------------------------------------------------------------
// Accepted / rejected tallies, and more strategies (for the recording reads and SessionService)

/// How often each RPC of a property was accepted, rejected, and (streams that stored some chunks
/// before a refusal) partly accepted. A property asserts at its end that every RPC it calls was
/// both accepted and rejected, so it cannot silently test one branch only.
#[derive(Default)]
struct Tally(std::sync::Mutex<std::collections::BTreeMap<&'static str, [u32; 3]>>);

impl Tally {
    fn bump(&self, rpc: &'static str, slot: usize) {
        let mut t = self.0.lock().unwrap_or_else(|p| p.into_inner());
        t.entry(rpc).or_default()[slot] += 1;
    }

    fn note(&self, rpc: &'static str, ok: bool) {
        self.bump(rpc, if ok { 0 } else { 1 });
    }

    fn note_partial(&self, rpc: &'static str) {
        self.bump(rpc, 2);
    }

    /// Prints the tally (shown with `--nocapture`) and asserts both branches ran for each RPC.
    fn check(&self, property: &str, rpcs: &[&'static str]) {
        let t = self.0.lock().unwrap_or_else(|p| p.into_inner());
        for (rpc, [accepted, rejected, partial]) in t.iter() {
            eprintln!("{property}: {rpc}: accepted {accepted}, rejected {rejected} (of which partial {partial})");
        }
        for rpc in rpcs {
            let [accepted, rejected, _] = t.get(rpc).copied().unwrap_or_default();
            assert!(
                accepted > 0 && rejected > 0,
                "{property}: {rpc} was accepted {accepted} and rejected {rejected} times: both branches must run"
            );
        }
    }
}

/// Awaits a unary call like [`unary`], returning the answer when it succeeded.
async fn answer<T>(
    context: &str,
    call: impl Future<Output = Result<tonic::Response<T>, tonic::Status>>,
) -> Result<Option<T>, TestCaseError> {
    match tokio::time::timeout(CALL_TIMEOUT, call).await {
        Err(_) => Err(TestCaseError::fail(format!(
            "{context}: no answer within {CALL_TIMEOUT:?}"
        ))),
        Ok(Ok(r)) => Ok(Some(r.into_inner())),
        Ok(Err(status)) => {
            check_status(context, &status)?;
            Ok(None)
        }
    }
}

/// `name` ("patients/{p}/{collection}/{id}") with its ids spelled otherwise: upper case, without
/// hyphens, braced, as a URN, with a trailing slash or a leading space.
fn respell(name: &str, how: u8) -> String {
    let Some((prefix, id)) = name.rsplit_once('/') else {
        return name.to_owned();
    };
    match how % 7 {
        0 => format!("{prefix}/{}", id.to_uppercase()),
        1 => format!("{prefix}/{}", id.replace('-', "")),
        2 => format!("{prefix}/{{{id}}}"),
        3 => format!("{prefix}/urn:uuid:{id}"),
        4 => format!("{name}/"),
        5 => format!(" {name}"),
        _ => {
            // The patient's id in upper case.
            let mut parts: Vec<String> = name.split('/').map(str::to_owned).collect();
            if parts.len() > 1 {
                parts[1] = parts[1].to_uppercase();
            }
            parts.join("/")
        }
    }
}

/// Names of resources under patients ("patients/{p}/{collection}/{id}"): the existing ones
/// (mostly), their ids spelled otherwise or under another patient, unknown ids, other
/// collections, malformed names and garbage.
fn child_name(existing: Vec<String>, patients: Vec<String>, collection: &'static str) -> BoxedStrategy<String> {
    let ids: Vec<String> = existing
        .iter()
        .map(|n| n.rsplit('/').next().unwrap_or_default().to_owned())
        .collect();
    prop_oneof![
        12 => proptest::sample::select(existing.clone()),
        2 => (proptest::sample::select(existing.clone()), any::<u8>()).prop_map(|(n, how)| respell(&n, how)),
        2 => (proptest::sample::select(patients.clone()), proptest::sample::select(ids.clone()))
            .prop_map(move |(p, id)| format!("{p}/{collection}/{id}")),
        1 => (proptest::sample::select(patients.clone()), UUID).prop_map(move |(p, id)| format!("{p}/{collection}/{id}")),
        1 => (UUID, proptest::sample::select(ids.clone())).prop_map(move |(p, id)| format!("patients/{p}/{collection}/{id}")),
        1 => (proptest::sample::select(patients.clone()), proptest::sample::select(ids))
            .prop_map(|(p, id)| format!("{p}/models/{id}")),
        1 => (proptest::sample::select(patients), "\\PC{0,40}").prop_map(move |(p, id)| format!("{p}/{collection}/{id}")),
        1 => proptest::sample::select(existing).prop_map(|n| n.rsplit_once('/').map(|(p, _)| p.to_owned()).unwrap_or(n)),
        2 => text(),
    ]
    .boxed()
}

/// 2026-03-02T09:00:00Z: the session fixtures start their sessions on the hours after it.
const T0_S: i64 = 1_772_442_000;
/// The times of the session fixtures' filtered page tokens.
const FILTER_TIMES: [i64; 3] = [T0_S, T0_S + 3600, T0_S + 4 * 3600];

fn at(seconds: i64) -> Option<prost_types::Timestamp> {
    Some(prost_types::Timestamp { seconds, nanos: 0 })
}

/// An optional google.protobuf.Timestamp: absent, around the fixtures' sessions, the times of
/// their page tokens, the ends of the range (years 1900 to 3000), and any seconds and nanos.
fn timestamp() -> BoxedStrategy<Option<prost_types::Timestamp>> {
    let ts = |seconds, nanos| Some(prost_types::Timestamp { seconds, nanos });
    prop_oneof![
        6 => Just(None),
        4 => (T0_S - 7200..T0_S + 6 * 3600, prop_oneof![3 => Just(0), 1 => 0..1_000_000_000])
            .prop_map(move |(s, n)| ts(s, n)),
        2 => proptest::sample::select(FILTER_TIMES.to_vec()).prop_map(move |s| ts(s, 0)),
        1 => prop_oneof![
            Just(-2_208_988_800i64),
            Just(-2_208_988_801),
            Just(32_503_679_999),
            Just(32_503_680_000),
            Just(i64::MIN),
            Just(i64::MAX),
            Just(0),
        ]
        .prop_map(move |s| ts(s, 0)),
        1 => (T0_S..T0_S + 3600, prop_oneof![
            Just(-1),
            Just(1_000_000_000),
            Just(999_999_999),
            Just(i32::MIN),
            Just(i32::MAX),
        ])
        .prop_map(move |(s, n)| ts(s, n)),
        1 => (any::<i64>(), any::<i32>()).prop_map(move |(s, n)| ts(s, n)),
    ]
    .boxed()
}

/// Page tokens of a list: mostly empty or genuine (of various scopes), else forged.
fn list_token(genuine: Vec<String>) -> BoxedStrategy<String> {
    prop_oneof![2 => Just(String::new()), 3 => page_token(genuine)].boxed()
}

fn exercise() -> BoxedStrategy<String> {
    prop_oneof![
        6 => Just("fist-open".to_owned()),
        3 => Just(String::new()),
        2 => "[ -~]{0,20}",
        1 => Just("é".repeat(100)),
        1 => Just("é".repeat(100) + "x"),
        1 => "[a-z]{195,210}",
        1 => text(),
    ]
    .boxed()
}

// ---------------------------------------------------------------------------------------------
// CalibrationService: the recording reads and DeleteRecording

/// A tiny genuine recording of the right index PIP of `parent` (three still samples).
async fn fresh_recording(app: &TestApp, parent: &str) -> String {
    let still = proto::Quaternion {
        w: 1.0,
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };
    let chunk = proto::SampleChunk {
        sequence: 0,
        orientations: (0..3)
            .map(|i| proto::OrientationSample {
                t_s: 0.01 * f64::from(i),
                proximal: Some(still),
                distal: Some(still),
            })
            .collect(),
        raw: Vec::new(),
    };
    app.upload(super::helpers::upload_messages(
        recording_header(parent, INDEX_PIP, RIGHT),
        vec![chunk],
    ))
    .await
    .expect("genuine upload")
    .name
}

#[derive(Debug, Clone)]
enum RecordingRead {
    Get(String),
    List(String, i32, String),
}

#[test]
fn recording_reads_validate() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let (recordings, tokens) = rt.block_on(async {
        let mut recordings = Vec::new();
        for p in [0, 0, 0, 1] {
            recordings.push(fresh_recording(&s.fx.app, &s.patients[p]).await);
        }
        let mut tokens = Vec::new();
        for page_size in [1, 2] {
            let page =
                s.fx.app
                    .calibration()
                    .list_recordings(proto::ListRecordingsRequest {
                        parent: s.patients[0].clone(),
                        page_size,
                        page_token: String::new(),
                    })
                    .await
                    .expect("genuine list")
                    .into_inner();
            assert!(!page.next_page_token.is_empty());
            tokens.push(page.next_page_token);
        }
        (recordings, tokens)
    });
    let strategy = prop_oneof![
        child_name(recordings, s.patients.clone(), "recordings").prop_map(RecordingRead::Get),
        (patient_name(s.patients.clone()), page_size(), list_token(tokens))
            .prop_map(|(parent, size, token)| RecordingRead::List(parent, size, token)),
    ];
    let tally = Tally::default();
    run(128, strategy, |read| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let mut c = s.fx.app.calibration();
            let context = format!("{read:?}");
            match read {
                RecordingRead::Get(name) => {
                    let ok = unary(&context, c.get_recording(proto::GetRecordingRequest { name })).await?;
                    tally.note("GetRecording", ok);
                }
                RecordingRead::List(parent, page_size, page_token) => {
                    let ok = unary(
                        &context,
                        c.list_recordings(proto::ListRecordingsRequest {
                            parent,
                            page_size,
                            page_token,
                        }),
                    )
                    .await?;
                    tally.note("ListRecordings", ok);
                }
            }
            s.fx.check_read(&context, before).await
        })
    });
    tally.check("recording_reads_validate", &["GetRecording", "ListRecordings"]);
}

/// Which recording a DeleteRecording names.
#[derive(Debug, Clone)]
enum DeleteTarget {
    /// A recording uploaded for this case (of patient 0 or 1), named as `how` says: 0 exactly,
    /// 1 respelled, 2 under another patient, 3 under its patient with an unknown id.
    Fresh { patient: usize, how: u8, respelling: u8 },
    /// Any name (the fixture's recordings may have been deleted by an earlier case).
    Name(String),
}

#[test]
fn delete_recording_validates_and_deletes_exactly_one_on_success() {
    let rt = runtime();
    let s = rt.block_on(stored(|_| {}));
    let existing = rt.block_on(async {
        let mut names = Vec::new();
        for p in [0, 1, 2] {
            names.push(fresh_recording(&s.fx.app, &s.patients[p]).await);
        }
        names
    });
    let how = prop_oneof![6 => Just(0u8), 1 => Just(1), 1 => Just(2), 1 => Just(3)];
    let strategy = prop_oneof![
        2 => (0usize..2, how, any::<u8>())
            .prop_map(|(patient, how, respelling)| DeleteTarget::Fresh { patient, how, respelling }),
        1 => child_name(existing, s.patients.clone(), "recordings").prop_map(DeleteTarget::Name),
    ];
    let tally = Tally::default();
    run(64, strategy, |target| {
        rt.block_on(async {
            let name = match &target {
                DeleteTarget::Fresh {
                    patient,
                    how,
                    respelling,
                } => {
                    let name = fresh_recording(&s.fx.app, &s.patients[*patient]).await;
                    let id = name.rsplit('/').next().unwrap_or_default();
                    match how {
                        0 => name,
                        1 => respell(&name, *respelling),
                        2 => format!("{}/recordings/{id}", s.patients[(patient + 1) % 3]),
                        _ => format!("{}/recordings/{}", s.patients[*patient], uuid::Uuid::new_v4()),
                    }
                }
                DeleteTarget::Name(name) => name.clone(),
            };
            let context = format!("DeleteRecording {name:?} ({target:?})");
            let before = s.fx.counts().await;
            let ok = unary(
                &context,
                s.fx.app
                    .calibration()
                    .delete_recording(proto::DeleteRecordingRequest { name: name.clone() }),
            )
            .await?;
            tally.note("DeleteRecording", ok);
            s.fx.check_write(&context, before, ok).await?;
            if ok {
                let after = s.fx.counts().await;
                let expected = Counts {
                    recordings: before.recordings - 1,
                    ..before
                };
                prop_assert_eq!(after, expected, "{}: a delete removes exactly one recording", context);
                let gone = unary(
                    &context,
                    s.fx.app
                        .calibration()
                        .get_recording(proto::GetRecordingRequest { name }),
                )
                .await?;
                prop_assert!(!gone, "{}: the deleted recording can still be read", context);
            }
            Ok(())
        })
    });
    tally.check(
        "delete_recording_validates_and_deletes_exactly_one_on_success",
        &["DeleteRecording"],
    );
}

// ---------------------------------------------------------------------------------------------
// SessionService fixtures

struct SessionsStored {
    s: Stored,
    /// The first patient's sessions: open with two chunks (hour 0), closed right-hand ones (hours
    /// 1 and 2), a closed left-hand one (hour 3), an empty open coordinates session (hour 4).
    sessions: Vec<String>,
    /// The chunks stored in `sessions[1]` (closed), as sent.
    closed_chunks: Vec<proto::SessionChunk>,
    /// An open session of the second patient (which has a right-hand model too).
    other: String,
    /// Genuine ListSessions tokens of the first patient: no range, from hour 1, before hour 4.
    tokens: Vec<String>,
}

fn session_start(patient: &str, hour: i64, side: i32, kind: i32) -> proto::StartSessionRequest {
    proto::StartSessionRequest {
        side,
        start_time: at(T0_S + 3600 * hour),
        ..start_request(patient, kind)
    }
}

async fn close(app: &TestApp, name: &str) -> proto::Session {
    app.sessions()
        .close_session(proto::CloseSessionRequest { name: name.to_owned() })
        .await
        .expect("session closed")
        .into_inner()
}

async fn with_sessions(configure: impl FnOnce(&mut handmodel::config::ServeConfig)) -> SessionsStored {
    let mut s = stored(configure).await;
    let app = &s.fx.app;
    let p0 = s.patients[0].clone();
    let other_version = app.create_model(&s.patients[1], spec(RIGHT, 0.2)).await.name;
    s.versions.push(other_version);
    let app = &s.fx.app;
    let mut sessions = Vec::new();
    let mut closed_chunks = Vec::new();
    for (hour, side, kind, chunks, closed) in [
        (0, RIGHT, KIND_JOINT_ANGLES, 2, false),
        (1, RIGHT, KIND_JOINT_ANGLES, 3, true),
        (2, RIGHT, KIND_JOINT_ANGLES, 3, true),
        (3, LEFT, KIND_JOINT_ANGLES, 2, true),
        (4, RIGHT, KIND_COORDINATES, 0, false),
    ] {
        let session = app.start_session(session_start(&p0, hour, side, kind)).await.name;
        let sent = joint_angle_chunks(&session, 0..chunks, 5);
        let (acks, end) = app.record(sent.clone()).await;
        assert!(end.is_none() && acks.len() == sent.len(), "{end:?}");
        if closed {
            close(app, &session).await;
        }
        if hour == 1 {
            closed_chunks = sent;
        }
        sessions.push(session);
    }
    let other = app
        .start_session(session_start(&s.patients[1], 0, RIGHT, KIND_JOINT_ANGLES))
        .await
        .name;
    let mut tokens = Vec::new();
    for (page_size, after, before) in [
        (1, None, None),
        (1, at(FILTER_TIMES[1]), None),
        (1, None, at(FILTER_TIMES[2])),
    ] {
        let page = app
            .sessions()
            .list_sessions(proto::ListSessionsRequest {
                parent: p0.clone(),
                page_size,
                page_token: String::new(),
                start_after: after,
                start_before: before,
            })
            .await
            .expect("genuine list")
            .into_inner();
        assert!(!page.next_page_token.is_empty());
        tokens.push(page.next_page_token);
    }
    SessionsStored {
        s,
        sessions,
        closed_chunks,
        other,
        tokens,
    }
}

impl SessionsStored {
    /// Every genuine session name (the first patient's and the other one).
    fn all_sessions(&self) -> Vec<String> {
        let mut all = self.sessions.clone();
        all.push(self.other.clone());
        all
    }
}

// ---------------------------------------------------------------------------------------------
// SessionService reads

#[derive(Debug, Clone)]
enum SessionRead {
    Get(String),
    List(
        String,
        i32,
        String,
        Option<prost_types::Timestamp>,
        Option<prost_types::Timestamp>,
    ),
}

#[test]
fn get_and_list_sessions_validate() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    // Plain lists: the first patient's, each genuine token with the range it belongs to.
    let scoped = vec![
        (String::new(), None, None),
        (ss.tokens[0].clone(), None, None),
        (ss.tokens[1].clone(), at(FILTER_TIMES[1]), None),
        (ss.tokens[2].clone(), None, at(FILTER_TIMES[2])),
    ];
    let plain = (proptest::sample::select(scoped), 0..4i32).prop_map({
        let parent = s.patients[0].clone();
        move |((token, after, before), size)| SessionRead::List(parent.clone(), size, token, after, before)
    });
    let arbitrary = (
        patient_name(s.patients.clone()),
        page_size(),
        list_token(ss.tokens.clone()),
        timestamp(),
        timestamp(),
    )
        .prop_map(|(parent, size, token, after, before)| SessionRead::List(parent, size, token, after, before));
    let strategy = prop_oneof![
        3 => child_name(ss.all_sessions(), s.patients.clone(), "sessions").prop_map(SessionRead::Get),
        1 => plain,
        2 => arbitrary,
    ];
    let tally = Tally::default();
    run(128, strategy, |read| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let mut c = s.fx.app.sessions();
            let context = format!("{read:?}");
            match read {
                SessionRead::Get(name) => {
                    let ok = unary(&context, c.get_session(proto::GetSessionRequest { name })).await?;
                    tally.note("GetSession", ok);
                }
                SessionRead::List(parent, page_size, page_token, start_after, start_before) => {
                    let ok = unary(
                        &context,
                        c.list_sessions(proto::ListSessionsRequest {
                            parent,
                            page_size,
                            page_token,
                            start_after,
                            start_before,
                        }),
                    )
                    .await?;
                    tally.note("ListSessions", ok);
                }
            }
            s.fx.check_read(&context, before).await
        })
    });
    tally.check("get_and_list_sessions_validate", &["GetSession", "ListSessions"]);
}

#[test]
fn stream_session_samples_validates() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    let from_seq = prop_oneof![
        8 => 0u64..5,
        1 => 5u64..1000,
        1 => Just(i64::MAX as u64),
        1 => Just(1u64 << 63),
        1 => Just(u64::MAX),
        1 => any::<u64>(),
    ];
    let strategy = (child_name(ss.all_sessions(), s.patients.clone(), "sessions"), from_seq);
    let tally = Tally::default();
    run(96, strategy, |(name, from_seq)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let context = format!("StreamSessionSamples {name:?} from {from_seq}");
            let ok = streaming(
                &context,
                s.fx.app
                    .sessions()
                    .stream_session_samples(proto::StreamSessionSamplesRequest { name, from_seq }),
            )
            .await?;
            tally.note("StreamSessionSamples", ok);
            s.fx.check_read(&context, before).await
        })
    });
    tally.check("stream_session_samples_validates", &["StreamSessionSamples"]);
}

/// Metric selectors: mostly with what their kind needs (a joint, a finger or neither), else any
/// kind, joint and finger.
fn metric_selector() -> BoxedStrategy<proto::MetricSelector> {
    let fitting = (1..=12i32, 1..=24i32, 1..=5i32).prop_map(|(kind, joint, finger)| match kind {
        1..=4 | 12 => (kind, joint, 0),
        5..=7 => (kind, 0, finger),
        _ => (kind, 0, 0),
    });
    let any_selector = (
        enum_i32(12),
        prop_oneof![2 => Just(0), 3 => enum_i32(24)],
        prop_oneof![3 => Just(0), 2 => enum_i32(5)],
    );
    prop_oneof![3 => fitting, 1 => any_selector]
        .prop_map(|(kind, joint, finger)| proto::MetricSelector { kind, joint, finger })
        .boxed()
}

/// The modality of plain requests: mostly unspecified or valid, sometimes the extremes of i32
/// (so that an overflow on them is found in every run, not only now and then).
fn plain_modality() -> BoxedStrategy<i32> {
    prop_oneof![6 => Just(0), 3 => 1..=5i32, 2 => Just(i32::MIN), 1 => Just(i32::MAX)].boxed()
}

/// GetProgress queries: plain ones of a patient with sessions (mostly accepted), and arbitrary
/// ones.
fn progress_query(patients: Vec<String>) -> BoxedStrategy<proto::GetProgressRequest> {
    let plain = (
        prop_oneof![Just(RIGHT), Just(LEFT)],
        plain_modality(),
        prop_oneof![Just(String::new()), Just("fist-open".to_owned())],
        vec(metric_selector(), 0..4),
    )
        .prop_map({
            let parent = patients[0].clone();
            move |(side, modality, exercise, metrics)| proto::GetProgressRequest {
                parent: parent.clone(),
                side,
                modality,
                exercise,
                metrics,
                ..Default::default()
            }
        });
    let metrics = prop_oneof![
        4 => sparse(metric_selector(), 0..6),
        1 => vec(metric_selector(), 60..70),
    ];
    let arbitrary = (
        patient_name(patients),
        enum_i32(2),
        timestamp(),
        timestamp(),
        prop_oneof![2 => Just(0), 3 => enum_i32(5)],
        exercise(),
        metrics,
        prop_oneof![3 => Just(0), 1 => enum_i32(5)],
        prop_oneof![3 => Just(0), 1 => enum_i32(24)],
    )
        .prop_map(
            |(parent, side, start_after, start_before, modality, exercise, metrics, finger, joint)| {
                proto::GetProgressRequest {
                    parent,
                    side,
                    start_after,
                    start_before,
                    modality,
                    exercise,
                    metrics,
                    finger,
                    joint,
                }
            },
        );
    prop_oneof![1 => plain, 2 => arbitrary].boxed()
}

#[test]
fn get_progress_validates() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    let tally = Tally::default();
    run(128, progress_query(s.patients.clone()), |query| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let context = format!("GetProgress {query:?}");
            let ok = unary(&context, s.fx.app.sessions().get_progress(query)).await?;
            tally.note("GetProgress", ok);
            s.fx.check_read(&context, before).await
        })
    });
    tally.check("get_progress_validates", &["GetProgress"]);
}

#[test]
fn render_progress_chart_validates() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    let size = || {
        prop_oneof![
            6 => Just(0u32),
            10 => 200u32..=1200,
            1 => Just(200u32),
            1 => Just(4000u32),
            1 => 1u32..200,
            1 => prop_oneof![Just(199u32), Just(4001)],
            1 => 4001u32..100_000,
            1 => any::<u32>(),
        ]
    };
    let strategy = (
        proptest::option::weighted(0.95, progress_query(s.patients.clone())),
        size(),
        size(),
    );
    let tally = Tally::default();
    run(96, strategy, |(query, width, height)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let context = format!("RenderProgressChart {width} x {height} {query:?}");
            let ok = unary(
                &context,
                s.fx.app
                    .sessions()
                    .render_progress_chart(proto::RenderProgressChartRequest { query, width, height }),
            )
            .await?;
            tally.note("RenderProgressChart", ok);
            s.fx.check_read(&context, before).await
        })
    });
    tally.check("render_progress_chart_validates", &["RenderProgressChart"]);
}

#[test]
fn render_progress_report_validates() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    let strategy = proptest::option::weighted(0.95, progress_query(s.patients.clone()));
    let tally = Tally::default();
    run(48, strategy, |query| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let context = format!("RenderProgressReport {query:?}");
            let ok = unary(
                &context,
                s.fx.app
                    .sessions()
                    .render_progress_report(proto::RenderProgressReportRequest { query }),
            )
            .await?;
            tally.note("RenderProgressReport", ok);
            s.fx.check_read(&context, before).await
        })
    });
    tally.check("render_progress_report_validates", &["RenderProgressReport"]);
}

// ---------------------------------------------------------------------------------------------
// SessionService writes

const KIND_IMU: i32 = 4;

/// StartSession requests: plain ones (mostly accepted) and arbitrary ones, whose fingertips and
/// sensors mostly fit their kind.
fn start_session_request(patients: Vec<String>, versions: Vec<String>) -> BoxedStrategy<proto::StartSessionRequest> {
    let tips = prop_oneof![
        3 => proptest::sample::subsequence(vec![1, 2, 3, 4, 5], 1..=3),
        1 => vec(enum_i32(5), 0..4),
    ];
    let sensor = (
        enum_i32(20),
        prop_oneof![2 => Just(None), 1 => quaternion().prop_map(Some)],
    )
        .prop_map(|(segment, mounting)| proto::ImuSensor { segment, mounting });
    let sensors = prop_oneof![
        3 => (proptest::sample::subsequence((1..=20).collect::<Vec<i32>>(), 2..=3), any::<bool>()).prop_map(
            |(segments, mounted)| segments
                .into_iter()
                .map(|segment| proto::ImuSensor {
                    segment,
                    mounting: mounted.then_some(proto::Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
                })
                .collect::<Vec<_>>()
        ),
        1 => vec(sensor, 0..4),
    ];
    // IMU sensors of plain requests: two or three segments, sometimes an extreme one.
    let segment = prop_oneof![8 => 1..=20i32, 1 => Just(i32::MIN), 1 => Just(i32::MAX), 1 => any::<i32>()];
    let plain_sensors = vec(
        segment.prop_map(|segment| proto::ImuSensor {
            segment,
            mounting: None,
        }),
        2..=3,
    );
    let plain = (
        proptest::sample::select(patients[..2].to_vec()),
        prop_oneof![
            2 => Just((KIND_JOINT_ANGLES, Vec::new())),
            1 => Just((KIND_COORDINATES, Vec::new())),
            1 => plain_sensors.prop_map(|sensors| (KIND_IMU, sensors)),
        ],
        plain_modality(),
        prop_oneof![3 => Just(String::new()), 1 => request_id()],
    )
        .prop_map(
            |(parent, (sample_kind, imu_sensors), modality, request_id)| proto::StartSessionRequest {
                request_id,
                modality,
                imu_sensors,
                ..start_request(&parent, sample_kind)
            },
        );
    let arbitrary = (
        patient_name(patients.clone()),
        request_id(),
        prop_oneof![4 => Just(String::new()), 3 => version_name(versions, patients)],
        enum_i32(2),
        enum_i32(5),
        exercise(),
        timestamp(),
        enum_i32(4),
        tips,
        sensors,
        prop_oneof![3 => Just(true), 1 => Just(false)],
    )
        .prop_map(
            |(
                parent,
                request_id,
                model_version,
                side,
                modality,
                exercise,
                start_time,
                sample_kind,
                tips,
                sensors,
                fitting,
            )| {
                let (fingertips, imu_sensors) = if fitting {
                    (
                        if sample_kind == KIND_FINGERTIPS {
                            tips
                        } else {
                            Vec::new()
                        },
                        if sample_kind == KIND_IMU { sensors } else { Vec::new() },
                    )
                } else {
                    (tips, sensors)
                };
                proto::StartSessionRequest {
                    parent,
                    request_id,
                    model_version,
                    side,
                    modality,
                    exercise,
                    start_time,
                    sample_kind,
                    fingertips,
                    imu_sensors,
                }
            },
        );
    prop_oneof![1 => plain, 2 => arbitrary].boxed()
}

#[test]
fn start_session_validates_and_stores_nothing_on_rejection() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    let tally = Tally::default();
    run(
        96,
        start_session_request(s.patients.clone(), s.versions.clone()),
        |request| {
            rt.block_on(async {
                let before = s.fx.counts().await;
                let context = format!("StartSession {request:?}");
                let ok = unary(&context, s.fx.app.sessions().start_session(request)).await?;
                tally.note("StartSession", ok);
                s.fx.check_write(&context, before, ok).await?;
                if ok {
                    // At most one session (none for a retry) and its request id, nothing else.
                    let after = s.fx.counts().await;
                    let unchanged = Counts {
                        sessions: before.sessions,
                        idempotency_keys: before.idempotency_keys,
                        ..after
                    };
                    prop_assert_eq!(unchanged, before, "{}: a start stored more than a session", context);
                    prop_assert!(
                        (0..=1).contains(&(after.sessions - before.sessions))
                            && (0..=1).contains(&(after.idempotency_keys - before.idempotency_keys)),
                        "{}: {:?} -> {:?}",
                        context,
                        before,
                        after
                    );
                }
                Ok(())
            })
        },
    );
    tally.check(
        "start_session_validates_and_stores_nothing_on_rejection",
        &["StartSession"],
    );
}

/// Which session a CloseSession names.
#[derive(Debug, Clone)]
enum CloseTarget {
    /// A right-hand session of the first patient started for this case, with these chunks
    /// recorded (per sample: the time after the previous one and the size of the pose), named as
    /// `how` says: 0 exactly, 1 respelled, 2 under another patient.
    Fresh {
        kind: i32,
        chunks: Vec<Vec<(f64, f64)>>,
        how: u8,
        respelling: u8,
    },
    /// Any name (genuine ones among them, open or closed).
    Name(String),
}

/// Valid samples with arbitrary content: (time since the previous sample, pose size).
fn close_chunks() -> BoxedStrategy<Vec<Vec<(f64, f64)>>> {
    let gap = prop_oneof![
        1 => 1e-9f64..1e-6,
        6 => 1e-3f64..0.05,
        1 => 1.0f64..50.0,
    ];
    let pose = prop_oneof![
        6 => -std::f64::consts::PI..=std::f64::consts::PI,
        1 => Just(std::f64::consts::PI),
        1 => Just(-std::f64::consts::PI),
        1 => Just(0.0),
        1 => Just(5e-324),
    ];
    vec(vec((gap, pose), 1..=8), 0..3).boxed()
}

/// The chunks of [`close_chunks`] as SessionChunks of `session` (samples `width` wide).
fn pose_chunks(session: &str, width: usize, chunks: &[Vec<(f64, f64)>]) -> Vec<proto::SessionChunk> {
    let mut t = 0.0;
    chunks
        .iter()
        .enumerate()
        .map(|(seq, samples)| {
            let mut t_s = Vec::new();
            let mut values = Vec::new();
            for (gap, size) in samples {
                t += gap;
                t_s.push(t);
                values.extend((0..width).map(|j| size * (0.9 * j as f64).cos()));
            }
            session_chunk(session, seq as u64, t_s, values)
        })
        .collect()
}

#[test]
fn close_session_validates_and_changes_nothing_on_rejection() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    let fresh = (
        prop_oneof![3 => Just(KIND_JOINT_ANGLES), 1 => Just(KIND_COORDINATES)],
        close_chunks(),
        prop_oneof![6 => Just(0u8), 1 => Just(1), 1 => Just(2)],
        any::<u8>(),
    )
        .prop_map(|(kind, chunks, how, respelling)| CloseTarget::Fresh {
            kind,
            chunks,
            how,
            respelling,
        });
    let strategy = prop_oneof![
        2 => fresh,
        1 => child_name(ss.all_sessions(), s.patients.clone(), "sessions").prop_map(CloseTarget::Name),
    ];
    let tally = Tally::default();
    run(64, strategy, |target| {
        rt.block_on(async {
            let app = &s.fx.app;
            let (name, fresh) = match &target {
                CloseTarget::Fresh {
                    kind,
                    chunks,
                    how,
                    respelling,
                } => {
                    let session = app.start_session(start_request(&s.patients[0], *kind)).await;
                    let sent = pose_chunks(&session.name, session.sample_width as usize, chunks);
                    let (acks, end) = app.record(sent.clone()).await;
                    prop_assert!(
                        end.is_none() && acks.len() == sent.len(),
                        "valid chunks refused: {:?} {:?}",
                        end,
                        sent
                    );
                    let id = session.name.rsplit('/').next().unwrap_or_default();
                    let name = match how {
                        0 => session.name.clone(),
                        1 => respell(&session.name, *respelling),
                        _ => format!("{}/sessions/{id}", s.patients[1]),
                    };
                    (name, Some(session.name))
                }
                CloseTarget::Name(name) => (name.clone(), None),
            };
            let context = format!("CloseSession {name:?} ({target:?})");
            let fresh_before = match &fresh {
                Some(f) => Some(app.get_session(f).await),
                None => None,
            };
            let before = s.fx.counts().await;
            let closed = answer(
                &context,
                app.sessions()
                    .close_session(proto::CloseSessionRequest { name: name.clone() }),
            )
            .await?;
            let ok = closed.is_some();
            tally.note("CloseSession", ok);
            s.fx.check_write(&context, before, ok).await?;
            if let (Some(f), Some(was)) = (&fresh, &fresh_before) {
                let now = app.get_session(f).await;
                if ok {
                    prop_assert_eq!(now.state, STATE_CLOSED, "{}", context);
                } else {
                    prop_assert_eq!(&now, was, "{}: a refused close changed the session", context);
                }
            }
            if let Some(closed) = closed {
                prop_assert_eq!(closed.state, STATE_CLOSED, "{}", context);
                // What the close stored reads back, alone and in the patient's progress.
                let read = unary(
                    &format!("GetSession after {context}"),
                    app.sessions().get_session(proto::GetSessionRequest {
                        name: closed.name.clone(),
                    }),
                )
                .await?;
                prop_assert!(read, "{}: the closed session does not read back", context);
                let parent = closed.name.rsplit_once("/sessions/").map(|(p, _)| p.to_owned());
                let progress = unary(
                    &format!("GetProgress after {context}"),
                    app.sessions().get_progress(proto::GetProgressRequest {
                        parent: parent.unwrap_or_default(),
                        side: closed.side,
                        ..Default::default()
                    }),
                )
                .await?;
                prop_assert!(progress, "{}: the patient's progress does not read", context);
            }
            Ok(())
        })
    });
    tally.check(
        "close_session_validates_and_changes_nothing_on_rejection",
        &["CloseSession"],
    );
}

/// The session a DeleteSession case names.
#[derive(Debug, Clone)]
enum DeleteSessionTarget {
    /// A session of the first patient started for this case with `chunks` chunks (closed or
    /// not), named as `how` says: 0 exactly, 1 respelled, 2 under another patient, 3 under its
    /// patient with an unknown id.
    Fresh {
        chunks: u64,
        closed: bool,
        how: u8,
        respelling: u8,
    },
    /// Any name (the fixture's sessions may have been deleted by an earlier case).
    Name(String),
}

#[test]
fn delete_session_validates_and_deletes_exactly_one_on_success() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|_| {}));
    let s = &ss.s;
    let how = prop_oneof![6 => Just(0u8), 1 => Just(1), 1 => Just(2), 1 => Just(3)];
    let strategy = prop_oneof![
        2 => (0u64..3, any::<bool>(), how, any::<u8>()).prop_map(|(chunks, closed, how, respelling)| {
            DeleteSessionTarget::Fresh {
                chunks,
                closed,
                how,
                respelling,
            }
        }),
        1 => child_name(ss.all_sessions(), s.patients.clone(), "sessions").prop_map(DeleteSessionTarget::Name),
    ];
    let tally = Tally::default();
    run(64, strategy, |target| {
        rt.block_on(async {
            let app = &s.fx.app;
            let name = match &target {
                DeleteSessionTarget::Fresh {
                    chunks,
                    closed,
                    how,
                    respelling,
                } => {
                    let session = app
                        .start_session(start_request(&s.patients[0], KIND_JOINT_ANGLES))
                        .await;
                    let (acks, end) = app.record(joint_angle_chunks(&session.name, 0..*chunks, 5)).await;
                    prop_assert!(end.is_none() && acks.len() as u64 == *chunks, "{:?}", end);
                    if *closed {
                        close(app, &session.name).await;
                    }
                    let id = session.name.rsplit('/').next().unwrap_or_default();
                    match how {
                        0 => session.name.clone(),
                        1 => respell(&session.name, *respelling),
                        2 => format!("{}/sessions/{id}", s.patients[1]),
                        _ => format!("{}/sessions/{}", s.patients[0], uuid::Uuid::new_v4()),
                    }
                }
                DeleteSessionTarget::Name(name) => name.clone(),
            };
            let context = format!("DeleteSession {name:?} ({target:?})");
            let before = s.fx.counts().await;
            let chunks_of_it = match &target {
                DeleteSessionTarget::Fresh { chunks, .. } => Some(*chunks as i64),
                DeleteSessionTarget::Name(_) => None,
            };
            let ok = unary(
                &context,
                app.sessions()
                    .delete_session(proto::DeleteSessionRequest { name: name.clone() }),
            )
            .await?;
            tally.note("DeleteSession", ok);
            s.fx.check_write(&context, before, ok).await?;
            if ok {
                let after = s.fx.counts().await;
                prop_assert_eq!(after.sessions, before.sessions - 1, "{}: one session fewer", context);
                if let Some(chunks) = chunks_of_it {
                    prop_assert_eq!(
                        after.session_chunks,
                        before.session_chunks - chunks,
                        "{}: its chunks go with it",
                        context
                    );
                }
                let expected = Counts {
                    sessions: after.sessions,
                    session_chunks: after.session_chunks,
                    ..before
                };
                prop_assert_eq!(after, expected, "{}: nothing else changes", context);
                let gone = unary(&context, app.sessions().get_session(proto::GetSessionRequest { name })).await?;
                prop_assert!(!gone, "{}: the deleted session can still be read", context);
            }
            Ok(())
        })
    });
    tally.check(
        "delete_session_validates_and_deletes_exactly_one_on_success",
        &["DeleteSession"],
    );
}

// ---------------------------------------------------------------------------------------------
// RecordSamples

/// The session a RecordSamples stream writes.
#[derive(Debug, Clone)]
enum RecordTarget {
    /// A session of the first patient started for this case, `recorded` valid chunks stored
    /// before the stream; `fingertips` (FINGERTIPS) and `sensors` (IMU) as StartSession takes them.
    Fresh {
        kind: i32,
        recorded: u64,
        fingertips: Vec<i32>,
        sensors: Vec<proto::ImuSensor>,
    },
    /// The fixture's closed session (two chunks stored).
    Closed,
    /// A name that is no session.
    Bogus(String),
}

#[derive(Debug, Clone)]
enum SeqPlan {
    /// The next seq (assuming every earlier chunk was stored).
    Next,
    /// An exact copy of an earlier chunk (stored before the stream or sent on it).
    Resend(prop::sample::Index),
    /// An earlier chunk with one bit changed.
    Altered(prop::sample::Index),
    /// The next seq plus this.
    Ahead(u64),
    Any(u64),
}

#[derive(Debug, Clone)]
enum Defect {
    None,
    Value(prop::sample::Index, f64),
    /// One group of values ([`Sampler::group`]: an angle, a fingertip, a sensor's quaternion)
    /// times this factor.
    Scaled(prop::sample::Index, f64),
    /// One group turned by `angle` about `axis`: an angle plus `angle`, a fingertip about the
    /// hand origin, a sensor's orientation in the world.
    Rotated(prop::sample::Index, [f64; 3], f64),
    Time(prop::sample::Index, f64),
    TimeRepeated(prop::sample::Index),
    ValueMissing,
    ValueExtra,
}

#[derive(Debug, Clone)]
enum ChunkSession {
    Same,
    Respelled(u8),
    /// Another genuine open session (not on the first chunk).
    Other,
    /// A name that is no session (not on the first chunk).
    Bogus(String),
}

#[derive(Debug, Clone)]
struct ChunkPlan {
    seq: SeqPlan,
    samples: usize,
    /// Time of the first sample after the previous chunk's last one, and between samples.
    gap_s: f64,
    step_s: f64,
    phase: f64,
    defect: Defect,
    session: ChunkSession,
}

/// Plans of valid chunks (next seq or a resend).
fn clean_chunk() -> BoxedStrategy<ChunkPlan> {
    (
        prop_oneof![9 => Just(SeqPlan::Next), 1 => any::<prop::sample::Index>().prop_map(SeqPlan::Resend)],
        1usize..=8,
        1e-4f64..0.5,
        1e-3f64..0.05,
        -3.0f64..3.0,
    )
        .prop_map(|(seq, samples, gap_s, step_s, phase)| ChunkPlan {
            seq,
            samples,
            gap_s,
            step_s,
            phase,
            defect: Defect::None,
            session: ChunkSession::Same,
        })
        .boxed()
}

/// Defects of the values alone: one value anything (or not finite), one group scaled (about unit
/// norm, -1, far) or turned (often by about half a turn, which takes a thumb MCP measured by IMUs
/// and the joints coupled to it beyond pi).
fn value_defect() -> BoxedStrategy<Defect> {
    let index = || any::<prop::sample::Index>();
    prop_oneof![
        2 => (index(), any_f64(-3.5..3.5)).prop_map(|(i, v)| Defect::Value(i, v)),
        1 => (index(), prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)])
            .prop_map(|(i, v)| Defect::Value(i, v)),
        1 => (
            index(),
            prop_oneof![
                2 => (1.0 - 2e-3)..(1.0 + 2e-3),
                1 => Just(-1.0),
                2 => -20.0f64..20.0,
                1 => any_f64(0.0..2.0),
            ]
        )
            .prop_map(|(i, f)| Defect::Scaled(i, f)),
        2 => (
            index(),
            [-1.0f64..1.0, -1.0..1.0, -1.0..1.0],
            prop_oneof![-PI..PI, (PI - 0.4)..PI, -PI..(0.4 - PI)]
        )
            .prop_map(|(i, axis, angle)| Defect::Rotated(i, axis, angle)),
    ]
    .boxed()
}

/// Plans of valid chunks but for one [`value_defect`]: the per-sample checks of each kind.
fn value_defective_chunk() -> BoxedStrategy<ChunkPlan> {
    (clean_chunk(), value_defect())
        .prop_map(|(plan, defect)| ChunkPlan { defect, ..plan })
        .boxed()
}

/// Plans of any chunk: gaps, resends with other content, empty and over-limit chunks, bad
/// widths, non-finite values, angles beyond pi, fingertips beyond 1 m or out of reach,
/// quaternions off unit norm (and just within it) or turned, times that do not increase, other
/// sessions.
fn any_chunk(bogus: BoxedStrategy<String>) -> BoxedStrategy<ChunkPlan> {
    let index = || any::<prop::sample::Index>();
    let seq = prop_oneof![
        8 => Just(SeqPlan::Next),
        1 => index().prop_map(SeqPlan::Resend),
        1 => index().prop_map(SeqPlan::Altered),
        1 => (1u64..3).prop_map(SeqPlan::Ahead),
        1 => prop_oneof![any::<u64>(), Just(u64::MAX), Just(1u64 << 63)].prop_map(SeqPlan::Any),
    ];
    let samples = prop_oneof![8 => 1usize..=8, 1 => Just(0usize), 1 => 9usize..=12];
    let gap = prop_oneof![8 => 1e-4f64..0.5, 1 => Just(0.0), 1 => -1.0f64..0.0];
    let step = prop_oneof![8 => 1e-3f64..0.05, 1 => Just(0.0), 1 => 1e-12f64..1e-9];
    let defect = prop_oneof![
        10 => Just(Defect::None),
        4 => value_defect(),
        1 => (index(), any_f64(-1.0..10.0)).prop_map(|(i, v)| Defect::Time(i, v)),
        1 => index().prop_map(Defect::TimeRepeated),
        1 => Just(Defect::ValueMissing),
        1 => Just(Defect::ValueExtra),
    ];
    let session = prop_oneof![
        14 => Just(ChunkSession::Same),
        1 => any::<u8>().prop_map(ChunkSession::Respelled),
        1 => Just(ChunkSession::Other),
        1 => bogus.prop_map(ChunkSession::Bogus),
    ];
    (seq, samples, gap, step, -3.0f64..3.0, defect, session)
        .prop_map(|(seq, samples, gap_s, step_s, phase, defect, session)| ChunkPlan {
            seq,
            samples,
            gap_s,
            step_s,
            phase,
            defect,
            session,
        })
        .boxed()
}

/// How a [`ChunkBuilder`] makes the valid values of a sample: from a pose of the session's model
/// (the first patient's latest right-hand version) in its modality (CIRCULAR).
enum Sampler {
    /// JOINT_ANGLES and COORDINATES sessions (and names of no session): every value an angle of
    /// at most 0.4 rad.
    Angles,
    /// The tips of `fingers` (x, y, z in metres, hand frame) by FK of the pose: reachable targets.
    Fingertips {
        model: Arc<HandModel>,
        fingers: Vec<Finger>,
    },
    /// The sensors' sensor -> world orientations (w, x, y, z) of the posed hand, itself turned in
    /// the world: each segment's rotation times the sensor's mounting.
    Imu {
        model: Arc<HandModel>,
        sensors: Vec<(Segment, UnitQuaternion<f64>)>,
    },
}

impl Sampler {
    fn new(model: &Arc<HandModel>, target: &RecordTarget) -> Sampler {
        match target {
            RecordTarget::Fresh {
                kind: KIND_FINGERTIPS,
                fingertips,
                ..
            } => Sampler::Fingertips {
                model: model.clone(),
                fingers: fingertips.iter().map(|f| Finger::ALL[(*f - 1) as usize]).collect(),
            },
            RecordTarget::Fresh {
                kind: KIND_IMU,
                sensors,
                ..
            } => Sampler::Imu {
                model: model.clone(),
                sensors: sensors
                    .iter()
                    .map(|s| {
                        let segment = Segment::from_number(s.segment).expect("a segment");
                        let m = s.mounting.unwrap_or(proto::Quaternion {
                            w: 1.0,
                            x: 0.0,
                            y: 0.0,
                            z: 0.0,
                        });
                        (
                            segment,
                            UnitQuaternion::from_quaternion(Quaternion::new(m.w, m.x, m.y, m.z)),
                        )
                    })
                    .collect(),
            },
            _ => Sampler::Angles,
        }
    }

    /// Values per sample, when the sampler knows (a layout of fingertips or sensors).
    fn width(&self) -> Option<usize> {
        match self {
            Sampler::Angles => None,
            Sampler::Fingertips { fingers, .. } => Some(3 * fingers.len()),
            Sampler::Imu { sensors, .. } => Some(4 * sensors.len()),
        }
    }

    /// Values that belong together: an angle, a fingertip's position, a sensor's quaternion.
    fn group(&self) -> usize {
        match self {
            Sampler::Angles => 1,
            Sampler::Fingertips { .. } => 3,
            Sampler::Imu { .. } => 4,
        }
    }

    /// Appends the `width` values of sample `k` of a chunk planned with `phase`.
    fn sample(&self, width: usize, phase: f64, k: usize, out: &mut Vec<f64>) {
        match self {
            Sampler::Angles => out.extend((0..width).map(|j| 0.4 * (phase + 0.37 * k as f64 + 0.71 * j as f64).sin())),
            Sampler::Fingertips { model, fingers } => {
                let theta = pose(model, phase, k);
                for f in fingers {
                    let p = model.tip_position(*f, &theta);
                    out.extend([p.x, p.y, p.z]);
                }
            }
            Sampler::Imu { model, sensors } => {
                let theta = pose(model, phase, k);
                let hand = UnitQuaternion::from_euler_angles(phase, 0.5 - 0.3 * phase + 0.05 * k as f64, 1.0 - phase);
                for (segment, mounting) in sensors {
                    let q = hand * segment_in_hand(model, *segment, &theta) * mounting;
                    out.extend([q.w, q.i, q.j, q.k]);
                }
            }
        }
    }
}

/// Sample `k` of a chunk planned with `phase`: a pose of the CIRCULAR modality, each coordinate
/// between 20 % and 80 % of its bounds.
fn pose(model: &HandModel, phase: f64, k: usize) -> JointAngles {
    let m = model.modality(Modality::Circular);
    let q: Vec<f64> = m
        .bounds()
        .iter()
        .enumerate()
        .map(|(c, b)| {
            let (lo, hi) = (b.lower.value, b.upper.value);
            lo + (hi - lo) * (0.5 + 0.3 * (phase + 0.37 * k as f64 + 0.71 * c as f64).sin())
        })
        .collect();
    m.joint_angles(&q).expect("a pose inside the modality's bounds")
}

/// Segment -> hand rotation of the posed model: the product of the exponentials of the chain's
/// neutral axes proximal of the segment (src/sessions/imu.rs, "Frames").
fn segment_in_hand(model: &HandModel, segment: Segment, theta: &JointAngles) -> UnitQuaternion<f64> {
    let Some(finger) = segment.finger() else {
        return UnitQuaternion::identity();
    };
    let chain = model.chain(finger);
    finger.joints()[..segment.chain_joints_proximal()]
        .iter()
        .enumerate()
        .fold(UnitQuaternion::identity(), |r, (i, j)| {
            r * UnitQuaternion::from_axis_angle(&Unit::new_normalize(chain.neutral_axis(i).0), theta.get(*j))
        })
}

/// Builds the chunks of a stream from their plans, assuming every earlier chunk was stored.
struct ChunkBuilder {
    name: String,
    other: String,
    width: usize,
    sampler: Sampler,
    next_seq: u64,
    last_t: f64,
    /// The chunks stored before the stream and those built so far.
    earlier: Vec<proto::SessionChunk>,
}

impl ChunkBuilder {
    fn build(&mut self, first: bool, plan: &ChunkPlan) -> proto::SessionChunk {
        let earlier = |i: &prop::sample::Index| {
            (!self.earlier.is_empty()).then(|| self.earlier[i.index(self.earlier.len())].clone())
        };
        let copied = match &plan.seq {
            SeqPlan::Resend(i) => earlier(i),
            SeqPlan::Altered(i) => earlier(i).map(|mut c| {
                match c.values.first_mut() {
                    Some(v) => *v = f64::from_bits(v.to_bits() ^ 1),
                    None => c.t_s.push(1e9),
                }
                c
            }),
            _ => None,
        };
        if let Some(c) = copied {
            self.earlier.push(c.clone());
            return c;
        }
        let seq = match plan.seq {
            SeqPlan::Ahead(k) => self.next_seq + k,
            SeqPlan::Any(v) => v,
            _ => self.next_seq,
        };
        let n = plan.samples;
        let t0 = self.last_t + plan.gap_s;
        let mut t_s: Vec<f64> = (0..n).map(|i| t0 + plan.step_s * i as f64).collect();
        let mut values: Vec<f64> = Vec::with_capacity(n * self.width);
        for k in 0..n {
            self.sampler.sample(self.width, plan.phase, k, &mut values);
        }
        let g = self.sampler.group();
        let groups = values.len() / g;
        match &plan.defect {
            Defect::None => {}
            Defect::Value(i, v) => {
                if !values.is_empty() {
                    let at = i.index(values.len());
                    values[at] = *v;
                }
            }
            Defect::Scaled(i, f) => {
                if groups > 0 {
                    let at = g * i.index(groups);
                    values[at..at + g].iter_mut().for_each(|v| *v *= f);
                }
            }
            Defect::Rotated(i, axis, angle) => {
                if groups > 0 {
                    let at = g * i.index(groups);
                    let axis = Vector3::from(*axis);
                    let axis = Unit::try_new(axis, 1e-3).unwrap_or_else(Vector3::z_axis);
                    let r = UnitQuaternion::from_axis_angle(&axis, *angle);
                    let group = &mut values[at..at + g];
                    match g {
                        3 => {
                            let p = r * Vector3::new(group[0], group[1], group[2]);
                            group.copy_from_slice(p.as_slice());
                        }
                        4 => {
                            let q = r.into_inner() * Quaternion::new(group[0], group[1], group[2], group[3]);
                            group.copy_from_slice(&[q.w, q.i, q.j, q.k]);
                        }
                        _ => group.iter_mut().for_each(|v| *v += angle),
                    }
                }
            }
            Defect::Time(i, v) => {
                if !t_s.is_empty() {
                    let at = i.index(t_s.len());
                    t_s[at] = *v;
                }
            }
            Defect::TimeRepeated(i) => {
                if n >= 2 {
                    let at = 1 + i.index(n - 1);
                    t_s[at] = t_s[at - 1];
                }
            }
            Defect::ValueMissing => {
                values.pop();
            }
            Defect::ValueExtra => values.push(0.1),
        }
        let session = match (&plan.session, first) {
            (ChunkSession::Respelled(how), _) => respell(&self.name, *how),
            (ChunkSession::Other, false) => self.other.clone(),
            (ChunkSession::Bogus(name), false) => name.clone(),
            _ => self.name.clone(),
        };
        if matches!(plan.seq, SeqPlan::Next | SeqPlan::Resend(_) | SeqPlan::Altered(_)) {
            self.next_seq += 1;
            if let Some(last) = t_s.last() {
                self.last_t = *last;
            }
        }
        let c = session_chunk(&session, seq, t_s, values);
        self.earlier.push(c.clone());
        c
    }
}

/// The stored chunks of a session by seq: (t_s bits, values bits).
async fn stored_chunks(app: &TestApp, name: &str) -> Result<Vec<(u64, Vec<u64>, Vec<u64>)>, TestCaseError> {
    let chunks = app
        .samples(name, 0)
        .await
        .map_err(|e| TestCaseError::fail(format!("the samples of {name} do not read: {e:?}")))?;
    Ok(chunks.iter().map(|c| (c.seq, bits(&c.t_s), bits(&c.values))).collect())
}

/// The tally entry of streams to fresh sessions of a kind.
fn record_kind(kind: i32) -> &'static str {
    match kind {
        KIND_JOINT_ANGLES => "RecordSamples to JOINT_ANGLES",
        KIND_COORDINATES => "RecordSamples to COORDINATES",
        KIND_FINGERTIPS => "RecordSamples to FINGERTIPS",
        KIND_IMU => "RecordSamples to IMU",
        _ => "RecordSamples to another kind",
    }
}

#[test]
fn record_samples_stores_exactly_the_acknowledged_chunks() {
    let rt = runtime();
    let ss = rt.block_on(with_sessions(|c| c.max_samples_per_chunk = 8));
    let s = &ss.s;
    let p0 = s.patients[0].clone();
    // Open sessions of the first patient receive the mid-stream switches.
    let switch_to = ss.sessions[0].clone();
    let closed = ss.sessions[1].clone();
    let closed_id = closed.rsplit('/').next().unwrap_or_default().to_owned();
    let bogus = prop_oneof![
        2 => UUID.prop_map({
            let p0 = p0.clone();
            move |u| format!("{p0}/sessions/{u}")
        }),
        1 => proptest::sample::select(s.patients[1..].to_vec()).prop_map(move |p| format!("{p}/sessions/{closed_id}")),
        1 => Just("sessions/1".to_owned()),
        1 => Just(format!("{p0}/session/x")),
        1 => text(),
    ]
    .boxed();
    // FINGERTIPS sessions: one to three fingers, in any order.
    let fingertips = proptest::sample::subsequence(vec![1, 2, 3, 4, 5], 1..=3).prop_shuffle();
    // IMU sessions: two to five sensors in any order, mostly on neighbouring segments (so that
    // joints are measured, and on the thumb others derived from its MCP through the couplings),
    // some mounted.
    let segments = prop_oneof![
        3 => prop_oneof![
            1 => Just(vec![1, 2, 3]),
            1 => Just(vec![1, 6, 7, 8, 9]),
            1 => Just(vec![3, 4, 5]),
            1 => Just(vec![1, 14, 15]),
            2 => Just(vec![18, 19]),
            2 => Just(vec![1, 18, 19]),
        ],
        1 => proptest::sample::subsequence((1..=20).collect::<Vec<i32>>(), 2..=4),
    ]
    .prop_shuffle();
    let mounting = prop_oneof![
        2 => Just(None),
        1 => ([-1.0f64..1.0, -1.0..1.0, -1.0..1.0], -PI..PI).prop_map(|(axis, angle)| {
            let axis = Unit::try_new(Vector3::from(axis), 1e-3).unwrap_or_else(Vector3::x_axis);
            let q = UnitQuaternion::from_axis_angle(&axis, angle);
            Some(proto::Quaternion { w: q.w, x: q.i, y: q.j, z: q.k })
        }),
    ];
    let sensors = segments.prop_flat_map(move |segments| {
        let n = segments.len();
        (Just(segments), vec(mounting.clone(), n))
    });
    let sensors = sensors.prop_map(|(segments, mountings)| {
        segments
            .into_iter()
            .zip(mountings)
            .map(|(segment, mounting)| proto::ImuSensor { segment, mounting })
            .collect::<Vec<_>>()
    });
    let layout = prop_oneof![
        3 => Just((KIND_JOINT_ANGLES, Vec::new(), Vec::new())),
        2 => Just((KIND_COORDINATES, Vec::new(), Vec::new())),
        2 => fingertips.prop_map(|f| (KIND_FINGERTIPS, f, Vec::new())),
        2 => sensors.prop_map(|s| (KIND_IMU, Vec::new(), s)),
    ];
    let target = prop_oneof![
        8 => (layout, 0u64..=2).prop_map(|((kind, fingertips, sensors), recorded)| RecordTarget::Fresh {
            kind,
            recorded,
            fingertips,
            sensors,
        }),
        1 => Just(RecordTarget::Closed),
        1 => bogus.clone().prop_map(RecordTarget::Bogus),
    ];
    // The model of the fresh sessions (start_request: the latest right-hand version), from which
    // the builder computes valid fingertips and IMU orientations.
    let version = rt
        .block_on(
            s.fx.app
                .models()
                .get_latest_model_version(proto::GetLatestModelVersionRequest {
                    parent: p0.clone(),
                    side: RIGHT,
                }),
        )
        .expect("the latest right-hand version")
        .into_inner();
    let model_spec = handmodel::api::convert::model_spec("spec", version.spec.as_ref()).expect("its spec");
    let model = Arc::new(
        handmodel::calibration::scaling::build_model(&model_spec)
            .expect("its model")
            .0,
    );
    let plans = prop_oneof![
        1 => vec(clean_chunk(), 0..4),
        2 => (vec(clean_chunk(), 0..3), vec(any_chunk(bogus), 1..3)).prop_map(|(mut a, b)| {
            a.extend(b);
            a
        }),
        1 => (vec(clean_chunk(), 0..3), vec(value_defective_chunk(), 1..3)).prop_map(|(mut a, b)| {
            a.extend(b);
            a
        }),
    ];
    let tally = Tally::default();
    run(160, (target, plans), |(target, plans)| {
        rt.block_on(async {
            let app = &s.fx.app;
            // The session and what it holds before the stream.
            let (name, genuine) = match &target {
                RecordTarget::Fresh {
                    kind,
                    fingertips,
                    sensors,
                    ..
                } => {
                    let request = proto::StartSessionRequest {
                        fingertips: fingertips.clone(),
                        imu_sensors: sensors.clone(),
                        ..start_request(&p0, *kind)
                    };
                    (app.start_session(request).await.name, true)
                }
                RecordTarget::Closed => (closed.clone(), true),
                RecordTarget::Bogus(name) => (name.clone(), false),
            };
            let session = if genuine {
                Some(app.get_session(&name).await)
            } else {
                None
            };
            let sampler = Sampler::new(&model, &target);
            let width = session.as_ref().map_or(JOINTS, |s| s.sample_width as usize);
            if let Some(expected) = sampler.width() {
                prop_assert_eq!(width, expected, "the sample width of {:?}", target);
            }
            let mut builder = ChunkBuilder {
                name: name.clone(),
                other: switch_to.clone(),
                width,
                sampler,
                next_seq: 0,
                last_t: 0.0,
                earlier: Vec::new(),
            };
            match &target {
                RecordTarget::Fresh { recorded, .. } => {
                    let plan = ChunkPlan {
                        seq: SeqPlan::Next,
                        samples: 4,
                        gap_s: 0.01,
                        step_s: 0.01,
                        phase: 0.5,
                        defect: Defect::None,
                        session: ChunkSession::Same,
                    };
                    let first: Vec<_> = (0..*recorded).map(|k| builder.build(k == 0, &plan)).collect();
                    let (acks, end) = app.record(first.clone()).await;
                    prop_assert!(end.is_none() && acks.len() == first.len(), "{:?}", end);
                }
                RecordTarget::Closed => {
                    builder.earlier = ss.closed_chunks.clone();
                    builder.next_seq = ss.closed_chunks.len() as u64;
                    builder.last_t = ss
                        .closed_chunks
                        .last()
                        .and_then(|c| c.t_s.last().copied())
                        .unwrap_or(0.0);
                }
                RecordTarget::Bogus(_) => {}
            }
            let session = if genuine {
                Some(app.get_session(&name).await)
            } else {
                None
            };
            let chunks: Vec<_> = plans
                .iter()
                .enumerate()
                .map(|(i, plan)| builder.build(i == 0, plan))
                .collect();
            let context = format!("RecordSamples to {name:?} ({target:?}): {chunks:?}");
            let before = s.fx.counts().await;
            let stored_before = if genuine {
                stored_chunks(app, &name).await?
            } else {
                Vec::new()
            };
            let other_before = app.get_session(&switch_to).await;

            let (acks, end) = tokio::time::timeout(CALL_TIMEOUT, app.record(chunks.clone()))
                .await
                .map_err(|_| TestCaseError::fail(format!("{context}: no end within {CALL_TIMEOUT:?}")))?;
            if let Some(status) = &end {
                check_status(&context, status)?;
            }
            s.fx.alive()?;
            let new: Vec<&proto::ChunkAck> = acks.iter().filter(|a| !a.replayed).collect();
            tally.note("RecordSamples", end.is_none());
            if end.is_some() && !new.is_empty() {
                tally.note_partial("RecordSamples");
            }
            if let RecordTarget::Fresh { kind, .. } = &target {
                tally.note(record_kind(*kind), end.is_none());
                if end.is_some() && !new.is_empty() {
                    tally.note_partial(record_kind(*kind));
                }
            }

            // One ack per chunk, in order, up to the refused one (which has none).
            prop_assert!(
                acks.len() <= chunks.len(),
                "{}: more acks than chunks: {:?}",
                context,
                acks
            );
            if end.is_none() {
                prop_assert_eq!(acks.len(), chunks.len(), "{}: a chunk without an ack", context);
            } else {
                prop_assert!(
                    acks.len() < chunks.len(),
                    "{}: refused after acknowledging every chunk",
                    context
                );
            }
            for (ack, chunk) in acks.iter().zip(&chunks) {
                prop_assert_eq!(ack.seq, chunk.seq, "{}: acks out of order: {:?}", context, acks);
            }

            // Nothing but the acknowledged new chunks was stored.
            let after = s.fx.counts().await;
            let expected = Counts {
                session_chunks: before.session_chunks + new.len() as i64,
                ..before
            };
            prop_assert_eq!(
                after,
                expected,
                "{}: stored other than the acknowledged chunks",
                context
            );
            prop_assert_eq!(
                &app.get_session(&switch_to).await,
                &other_before,
                "{}: the other session changed",
                context
            );
            let Some(session) = session else {
                prop_assert!(acks.is_empty(), "{}: acks for no session: {:?}", context, acks);
                return Ok(());
            };
            if matches!(target, RecordTarget::Closed) {
                prop_assert!(new.is_empty(), "{}: a closed session took new chunks", context);
            }
            let now = app.get_session(&name).await;
            let stored_after = stored_chunks(app, &name).await?;
            prop_assert_eq!(
                now.next_seq,
                session.next_seq + new.len() as u64,
                "{}: next_seq vs acks {:?}",
                context,
                acks
            );
            prop_assert_eq!(
                stored_after.len() as u64,
                now.next_seq,
                "{}: stored chunks vs next_seq",
                context
            );
            prop_assert_eq!(
                &stored_after[..stored_before.len()],
                &stored_before[..],
                "{}: the chunks stored before changed",
                context
            );
            for (i, (seq, _, _)) in stored_after.iter().enumerate() {
                prop_assert_eq!(*seq, i as u64, "{}: stored seqs have a gap", context);
            }
            // Every acknowledged chunk is stored as sent, and the acks count the samples.
            let mut count = session.sample_count;
            for (ack, chunk) in acks.iter().zip(&chunks) {
                if !ack.replayed {
                    count += chunk.t_s.len() as u64;
                }
                let stored = stored_after.iter().find(|(seq, _, _)| *seq == ack.seq);
                prop_assert!(
                    stored.is_some(),
                    "{}: acknowledged chunk {} not stored",
                    context,
                    ack.seq
                );
                let (_, t_s, values) = stored.unwrap();
                prop_assert!(
                    *t_s == bits(&chunk.t_s) && *values == bits(&chunk.values),
                    "{}: acknowledged chunk {} stored otherwise than sent",
                    context,
                    ack.seq
                );
                prop_assert_eq!(ack.session_sample_count, count, "{}: ack {:?}", context, ack);
            }
            prop_assert_eq!(now.sample_count, count, "{}: the session's sample count", context);
            Ok(())
        })
    });
    tally.check(
        "record_samples_stores_exactly_the_acknowledged_chunks",
        &[
            "RecordSamples",
            record_kind(KIND_JOINT_ANGLES),
            record_kind(KIND_COORDINATES),
            record_kind(KIND_FINGERTIPS),
            record_kind(KIND_IMU),
        ],
    );
    let t = tally.0.lock().unwrap_or_else(|p| p.into_inner());
    let partial = t.get("RecordSamples").map_or(0, |c| c[2]);
    assert!(partial > 0, "no stream stored some chunks and then refused one");
}

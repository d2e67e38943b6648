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
//! - the server task is still running afterwards.

#[path = "grpc/helpers.rs"]
#[allow(dead_code)]
mod helpers;

use std::future::Future;
use std::time::Duration;

use handmodel::proto::{self, model_ref::Source, pose_input::Angles};
use helpers::*;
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

/// An enum value: in range, 0, just out of range, negative, anything.
fn enum_i32(max: i32) -> BoxedStrategy<i32> {
    prop_oneof![
        30 => 1..=max,
        2 => Just(0),
        1 => Just(max + 1),
        1 => -3..0,
        1 => any::<i32>(),
    ]
    .boxed()
}

fn side() -> BoxedStrategy<i32> {
    enum_i32(2)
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
        proptest::option::weighted(0.9, (clinic_reference(), side(), text(), text())),
    );
    run(128, strategy, |(request_id, patient)| {
        rt.block_on(async {
            let before = s.fx.counts().await;
            let patient = patient.map(|(clinic_reference, dominant_side, name, etag)| proto::Patient {
                name,
                clinic_reference,
                dominant_side,
                create_time: None,
                update_time: None,
                etag,
            });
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
        (patient_name(vec![target.clone()]), clinic_reference(), side(), etag),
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
            let patient = patient.map(|(name, clinic_reference, dominant_side, etag)| proto::Patient {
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
            });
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

//! Integration tests: the real server on port 0 with a fresh SQLite file, called through the
//! generated client.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

mod auth;
mod calibration;
mod geometry;
mod helpers;
mod report;
mod sessions;
mod stream;
mod tam_normal;
mod validation;

use handmodel::proto::{self, model_ref::Source, pose_input::Angles};
use helpers::*;
use tonic::Code;

fn q_input(values: Vec<proto::JointValue>) -> Option<proto::PoseInput> {
    Some(proto::PoseInput {
        angles: Some(Angles::Q(proto::Coordinates { values })),
    })
}

fn version_ref(name: &str) -> Option<proto::ModelRef> {
    Some(proto::ModelRef {
        source: Some(Source::Version(name.to_owned())),
    })
}

fn fk_request(model: &str, values: Vec<proto::JointValue>) -> proto::ForwardKinematicsRequest {
    proto::ForwardKinematicsRequest {
        model: version_ref(model),
        modality: 0,
        input: q_input(values),
        clamp: false,
        include_joint_frames: false,
        include_joint_angles: true,
    }
}

// ---------------------------------------------------------------------------------------------
// Patients

#[tokio::test]
async fn create_is_idempotent_by_request_id_and_rejects_bad_ids() {
    let app = TestApp::spawn().await;
    let id = uuid::Uuid::new_v4().to_string();
    let req = |reference: &str, request_id: &str| proto::CreatePatientRequest {
        request_id: request_id.to_owned(),
        patient: Some(proto::Patient {
            clinic_reference: reference.to_owned(),
            ..Default::default()
        }),
    };
    let first = app
        .patients()
        .create_patient(req("P-1", &id))
        .await
        .unwrap()
        .into_inner();
    let retry = app
        .patients()
        .create_patient(req("P-1", &id))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(first.name, retry.name);
    assert_eq!(app.count("patients").await, 1);

    let e = app.patients().create_patient(req("P-2", "retry-1")).await.unwrap_err();
    assert_error(&e, Code::InvalidArgument, "request_id", "INVALID_REQUEST_ID");
    let e = app.patients().create_patient(req("John Smith", "")).await.unwrap_err();
    assert_error(
        &e,
        Code::InvalidArgument,
        "patient.clinic_reference",
        "INVALID_CLINIC_REFERENCE",
    );
    assert_eq!(app.count("patients").await, 1, "nothing stored on rejection");
}

#[tokio::test]
async fn list_pages_in_a_stable_order_and_refuses_forged_tokens() {
    let app = TestApp::spawn().await;
    let mut names = Vec::new();
    for i in 0..5 {
        names.push(app.create_patient(&format!("P-{i}")).await.name);
    }
    let mut seen = Vec::new();
    let mut token = String::new();
    loop {
        let page = app
            .patients()
            .list_patients(proto::ListPatientsRequest {
                page_size: 2,
                page_token: token.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        seen.extend(page.patients.into_iter().map(|p| p.name));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(seen, names);
    for forged in ["abc", "eyJ4IjoxfQ.AAAA", &format!("{}x", &token)] {
        let e = app
            .patients()
            .list_patients(proto::ListPatientsRequest {
                page_size: 2,
                page_token: forged.to_owned(),
            })
            .await
            .unwrap_err();
        assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    }
    let e = app
        .patients()
        .list_patients(proto::ListPatientsRequest {
            page_size: 5000,
            page_token: String::new(),
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_size", "PAGE_SIZE_INVALID");
}

#[tokio::test]
async fn update_needs_the_current_etag_and_a_valid_mask() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("P-1").await;
    let update = |etag: &str, paths: Vec<&str>, reference: &str| proto::UpdatePatientRequest {
        patient: Some(proto::Patient {
            name: p.name.clone(),
            clinic_reference: reference.to_owned(),
            dominant_side: LEFT,
            etag: etag.to_owned(),
            ..Default::default()
        }),
        update_mask: Some(prost_types::FieldMask {
            paths: paths.into_iter().map(str::to_owned).collect(),
        }),
    };
    let updated = app
        .patients()
        .update_patient(update(&p.etag, vec!["clinic_reference", "dominant_side"], "P-1b"))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (updated.clinic_reference.as_str(), updated.dominant_side),
        ("P-1b", LEFT)
    );
    assert_ne!(updated.etag, p.etag);
    let e = app
        .patients()
        .update_patient(update(&p.etag, vec!["clinic_reference"], "P-1c"))
        .await
        .unwrap_err();
    assert_error(&e, Code::Aborted, "etag", "ETAG_MISMATCH");
    let e = app
        .patients()
        .update_patient(update(&updated.etag, vec!["name"], "P-1c"))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "update_mask.paths[0]", "FIELD_MASK_INVALID");
    let e = app
        .patients()
        .update_patient(update(&updated.etag, vec!["clinic_reference"], "bad ref"))
        .await
        .unwrap_err();
    assert_error(
        &e,
        Code::InvalidArgument,
        "patient.clinic_reference",
        "INVALID_CLINIC_REFERENCE",
    );
    let now = app
        .patients()
        .get_patient(proto::GetPatientRequest { name: p.name.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(now.clinic_reference, "P-1b", "rejected updates change nothing");
}

#[tokio::test]
async fn affected_hands_round_trip_and_a_rejected_update_changes_nothing() {
    use proto::AffectedHands;
    let app = TestApp::spawn().await;
    let create = |affected_hands: i32| proto::CreatePatientRequest {
        request_id: String::new(),
        patient: Some(proto::Patient {
            clinic_reference: "P-AH".to_owned(),
            affected_hands,
            ..Default::default()
        }),
    };
    let created = app
        .patients()
        .create_patient(create(AffectedHands::Left as i32))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(created.affected_hands, AffectedHands::Left as i32);
    let get = || async {
        app.patients()
            .get_patient(proto::GetPatientRequest {
                name: created.name.clone(),
            })
            .await
            .unwrap()
            .into_inner()
    };
    assert_eq!(get().await, created);
    let listed = app
        .patients()
        .list_patients(proto::ListPatientsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.patients, vec![created.clone()]);
    // Not given: not recorded.
    assert_eq!(
        app.create_patient("P-AH2").await.affected_hands,
        AffectedHands::Unspecified as i32
    );

    for bad in [4, -1, i32::MAX] {
        let e = app.patients().create_patient(create(bad)).await.unwrap_err();
        assert_error(
            &e,
            Code::InvalidArgument,
            "patient.affected_hands",
            "AFFECTED_HANDS_INVALID",
        );
    }
    assert_eq!(app.count("patients").await, 2, "nothing stored on rejection");

    let update = |etag: &str, affected_hands: i32, paths: &[&str]| proto::UpdatePatientRequest {
        patient: Some(proto::Patient {
            name: created.name.clone(),
            clinic_reference: "P-AH-new".to_owned(),
            affected_hands,
            etag: etag.to_owned(),
            ..Default::default()
        }),
        update_mask: Some(prost_types::FieldMask {
            paths: paths.iter().map(|p| (*p).to_owned()).collect(),
        }),
    };
    let updated = app
        .patients()
        .update_patient(update(&created.etag, AffectedHands::Both as i32, &["affected_hands"]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(updated.affected_hands, AffectedHands::Both as i32);
    assert_eq!(updated.clinic_reference, "P-AH", "only the masked field changes");
    assert_ne!(updated.etag, created.etag);
    assert_eq!(get().await, updated);

    // A stale etag, an unknown value (alone or with a valid field): ABORTED / INVALID_ARGUMENT,
    // and the patient, its etag included, stays as it was.
    let e = app
        .patients()
        .update_patient(update(&created.etag, AffectedHands::Right as i32, &["affected_hands"]))
        .await
        .unwrap_err();
    assert_error(&e, Code::Aborted, "etag", "ETAG_MISMATCH");
    for paths in [&["affected_hands"][..], &["clinic_reference", "affected_hands"]] {
        let e = app
            .patients()
            .update_patient(update(&updated.etag, 9, paths))
            .await
            .unwrap_err();
        assert_error(
            &e,
            Code::InvalidArgument,
            "patient.affected_hands",
            "AFFECTED_HANDS_INVALID",
        );
    }
    assert_eq!(get().await, updated, "rejected updates change nothing");

    // Back to "not recorded"; a mask without the field leaves it.
    let cleared = app
        .patients()
        .update_patient(update(
            &updated.etag,
            AffectedHands::Unspecified as i32,
            &["affected_hands"],
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cleared.affected_hands, AffectedHands::Unspecified as i32);
    let renamed = app
        .patients()
        .update_patient(update(
            &cleared.etag,
            AffectedHands::Right as i32,
            &["clinic_reference"],
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (renamed.clinic_reference.as_str(), renamed.affected_hands),
        ("P-AH-new", AffectedHands::Unspecified as i32)
    );
}

#[tokio::test]
async fn a_changed_clinic_reference_leaves_no_copy_of_the_old_one_on_disk() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("S-WRONG-91ab").await;
    assert!(contains(&database_bytes(&app.db_path), b"S-WRONG-91ab"));
    app.patients()
        .update_patient(proto::UpdatePatientRequest {
            patient: Some(proto::Patient {
                name: p.name.clone(),
                clinic_reference: "S-FIXED-91ab".to_owned(),
                etag: p.etag.clone(),
                ..Default::default()
            }),
            update_mask: Some(prost_types::FieldMask {
                paths: vec!["clinic_reference".to_owned()],
            }),
        })
        .await
        .expect("updated");
    // The purge runs with the next background checkpoint (every 200 ms).
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        let bytes = database_bytes(&app.db_path);
        assert!(contains(&bytes, b"S-FIXED-91ab"));
        if !contains(&bytes, b"S-WRONG-91ab") {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the old reference is still on disk after 10 s"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn delete_is_a_hard_delete_of_everything_of_the_patient() {
    let app = TestApp::spawn().await;
    let keep = app.create_patient("KEEP").await;
    app.create_model(&keep.name, spec(RIGHT, 0.18)).await;
    let p = app.create_patient("GONE").await;
    let v = app.create_model(&p.name, spec(RIGHT, 0.18)).await;
    app.create_model(&p.name, spec(LEFT, 0.18)).await;
    // An idempotent create leaves a key that must go too.
    app.models()
        .create_model_version(proto::CreateModelVersionRequest {
            parent: p.name.clone(),
            request_id: uuid::Uuid::new_v4().to_string(),
            spec: Some(spec(RIGHT, 0.19)),
            changed_by: String::new(),
            reason: String::new(),
        })
        .await
        .unwrap();
    // Warm the model cache, then delete.
    app.kinematics()
        .forward_kinematics(fk_request(&v.name, vec![]))
        .await
        .unwrap();
    app.delete_patient(&p.name).await;
    let id = p.name.trim_start_matches("patients/").to_owned();
    let pool = app.db().await;
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' AND name NOT LIKE '_sqlx%'",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    assert!(tables.len() >= 3, "{tables:?}");
    // The audit trail is the exception, on purpose: it records that writes happened (opaque id,
    // method, time, key) and must not be rewritten; it holds nothing of the patient beyond the
    // random id, whose link to a person (the clinic reference) is gone with the patient row.
    let audited: Vec<(String, String)> =
        sqlx::query_as("SELECT method, resource FROM audit_log WHERE resource LIKE '%' || ? || '%' ORDER BY seq")
            .bind(&id)
            .fetch_all(&pool)
            .await
            .unwrap();
    let methods: Vec<&str> = audited.iter().map(|(m, _)| m.as_str()).collect();
    assert_eq!(methods.first(), Some(&"CreatePatient"));
    assert_eq!(methods.last(), Some(&"DeletePatient"));
    for table in tables.iter().filter(|t| *t != "audit_log") {
        // Every column of every table, as text: the patient id appears nowhere.
        let columns: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT name FROM pragma_table_info('{table}')"
        )))
        .fetch_all(&pool)
        .await
        .unwrap();
        for column in columns {
            let n: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "SELECT COUNT(*) FROM {table} WHERE CAST({column} AS TEXT) LIKE '%' || ? || '%'"
            )))
            .bind(&id)
            .fetch_one(&pool)
            .await
            .unwrap();
            assert_eq!(n, 0, "{table}.{column} still mentions the deleted patient");
        }
    }
    assert_eq!(app.count("patients").await, 1);
    assert_eq!(app.count("model_versions").await, 1);
    let e = app
        .kinematics()
        .forward_kinematics(fk_request(&v.name, vec![]))
        .await
        .unwrap_err();
    assert_error(&e, Code::NotFound, "not found", "PATIENT_NOT_FOUND");
    let e = app
        .patients()
        .get_patient(proto::GetPatientRequest { name: p.name.clone() })
        .await
        .unwrap_err();
    assert_error(&e, Code::NotFound, "not found", "PATIENT_NOT_FOUND");
}

// ---------------------------------------------------------------------------------------------
// Models

#[tokio::test]
async fn versions_are_numbered_per_patient_with_provenance() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("P-1").await;
    let v1 = app.create_model(&p.name, spec(RIGHT, 0.185)).await;
    let mut uniform = spec(LEFT, 0.174);
    uniform.scaling_method = 2;
    let v2 = app.create_model(&p.name, uniform).await;
    let v3 = app.create_model(&p.name, spec(RIGHT, 0.19)).await;
    assert_eq!((v1.version, v2.version, v3.version), (1, 2, 3));
    assert_eq!(v1.name, format!("{}/models/1", p.name));
    let prov = v1.provenance.as_ref().unwrap();
    assert_eq!(prov.scaling_method, "buchholz_1992");
    let index_l1 = prov
        .segments
        .iter()
        .find(|s| s.finger == FINGER_INDEX && s.segment == 1)
        .unwrap();
    assert!((index_l1.length_m - 0.374 * 0.185).abs() < 1e-12);
    assert_eq!(prov.changed_by, "test");
    // The definition of the hand length is stored with the measurement and read back.
    assert!(
        prov.hand_length_definition
            .starts_with("distal wrist crease to the tip of the extended middle finger"),
        "{prov:?}"
    );
    let stored = app
        .models()
        .get_model_version(proto::GetModelVersionRequest { name: v1.name.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        stored.provenance.as_ref().map(|p| p.hand_length_definition.as_str()),
        Some(prov.hand_length_definition.as_str())
    );
    let latest = |side| {
        let mut c = app.models();
        let parent = p.name.clone();
        async move {
            c.get_latest_model_version(proto::GetLatestModelVersionRequest { parent, side })
                .await
                .map(|r| r.into_inner().version)
        }
    };
    assert_eq!(latest(RIGHT).await.unwrap(), 3);
    assert_eq!(latest(LEFT).await.unwrap(), 2);
    let list = app
        .models()
        .list_model_versions(proto::ListModelVersionsRequest {
            parent: p.name.clone(),
            side: 0,
            page_size: 2,
            page_token: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.versions.iter().map(|v| v.version).collect::<Vec<_>>(), vec![3, 2]);
    let rest = app
        .models()
        .list_model_versions(proto::ListModelVersionsRequest {
            parent: p.name.clone(),
            side: 0,
            page_size: 2,
            page_token: list.next_page_token.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(rest.versions.iter().map(|v| v.version).collect::<Vec<_>>(), vec![1]);
    // A token of one list does not decode for another (side filter).
    let e = app
        .models()
        .list_model_versions(proto::ListModelVersionsRequest {
            parent: p.name.clone(),
            side: RIGHT,
            page_size: 2,
            page_token: list.next_page_token,
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "page_token", "PAGE_TOKEN_INVALID");
    let got = app
        .models()
        .get_model_version(proto::GetModelVersionRequest { name: v2.name.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got, v2);
}

#[tokio::test]
async fn bad_model_specs_are_rejected_and_nothing_is_stored() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("P-1").await;
    let coupling = |rows: Vec<(i32, i32)>| proto::CouplingOverride {
        modality: 1,
        couplings: rows
            .into_iter()
            .map(|(child, parent)| proto::CouplingCoefficient {
                child,
                parent,
                k: 0.5,
                b_rad: 0.0,
            })
            .collect(),
        replace_preset: false,
    };
    let axis = |x: f64, y: f64, z: f64| proto::AxisOverride {
        joint: INDEX_PIP,
        axis: Some(proto::Vector3 { x, y, z }),
    };
    let cases: Vec<(proto::ModelSpec, &str, &str)> = vec![
        (spec(RIGHT, f64::NAN), "hand_length_m", "HAND_LENGTH_IMPLAUSIBLE"),
        (spec(RIGHT, f64::INFINITY), "hand_length_m", "HAND_LENGTH_IMPLAUSIBLE"),
        (spec(RIGHT, 0.05), "hand_length_m", "HAND_LENGTH_IMPLAUSIBLE"),
        (spec(0, 0.18), "spec.side", "SIDE_REQUIRED"),
        (
            proto::ModelSpec {
                segment_overrides: vec![proto::SegmentOverride {
                    finger: FINGER_INDEX,
                    segment: 2,
                    length_m: -0.01,
                }],
                ..spec(RIGHT, 0.18)
            },
            "segment_overrides[0].length_m",
            "SEGMENT_LENGTH_INVALID",
        ),
        (
            proto::ModelSpec {
                segment_overrides: vec![proto::SegmentOverride {
                    finger: FINGER_INDEX,
                    segment: 2,
                    length_m: 0.0,
                }],
                ..spec(RIGHT, 0.18)
            },
            "segment_overrides[0].length_m",
            "SEGMENT_LENGTH_INVALID",
        ),
        (
            proto::ModelSpec {
                axis_overrides: vec![axis(0.0, 0.0, 2.0)],
                ..spec(RIGHT, 0.18)
            },
            "axis_overrides",
            "AXIS_INVALID",
        ),
        (
            proto::ModelSpec {
                axis_overrides: vec![axis(0.0, 0.0, 0.0)],
                ..spec(RIGHT, 0.18)
            },
            "axis_overrides",
            "AXIS_INVALID",
        ),
        (
            proto::ModelSpec {
                couplings: vec![coupling(vec![(4, 5), (5, 4)])],
                ..spec(RIGHT, 0.18)
            },
            "couplings",
            "COUPLING_INVALID",
        ),
        (
            proto::ModelSpec {
                couplings: vec![coupling(vec![(4, 2), (4, 5)])],
                ..spec(RIGHT, 0.18)
            },
            "couplings",
            "COUPLING_INVALID",
        ),
        (
            proto::ModelSpec {
                couplings: vec![coupling(vec![(99, 2)])],
                ..spec(RIGHT, 0.18)
            },
            "spec.couplings[0].couplings[0].child",
            "JOINT_INVALID",
        ),
    ];
    for (s, field, reason) in cases {
        let e = app
            .models()
            .create_model_version(proto::CreateModelVersionRequest {
                parent: p.name.clone(),
                request_id: String::new(),
                spec: Some(s),
                changed_by: String::new(),
                reason: String::new(),
            })
            .await
            .unwrap_err();
        assert_error(&e, Code::InvalidArgument, field, reason);
    }
    assert_eq!(app.count("model_versions").await, 0, "nothing stored on rejection");
    // Unknown patient and version.
    let missing = format!("patients/{}", uuid::Uuid::new_v4());
    let e = app
        .models()
        .create_model_version(proto::CreateModelVersionRequest {
            parent: missing.clone(),
            request_id: String::new(),
            spec: Some(spec(RIGHT, 0.18)),
            changed_by: String::new(),
            reason: String::new(),
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::NotFound, "not found", "PATIENT_NOT_FOUND");
    let e = app
        .models()
        .get_model_version(proto::GetModelVersionRequest {
            name: format!("{}/models/7", p.name),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = app
        .models()
        .get_model_version(proto::GetModelVersionRequest {
            name: "patients/x/models/1".to_owned(),
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "name", "INVALID_ID");
}

#[tokio::test]
async fn urdf_export_names_every_joint_and_mimics_couplings() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("P-1").await;
    let v = app.create_model(&p.name, spec(LEFT, 0.2)).await;
    let urdf = app
        .models()
        .export_urdf(proto::ExportUrdfRequest {
            name: v.name.clone(),
            modality: 0,
        })
        .await
        .unwrap()
        .into_inner()
        .urdf;
    assert_eq!(urdf.matches("type=\"revolute\"").count(), 24);
    assert!(urdf.contains("<mimic joint=\"IndexMCP_FE_joint\" multiplier=\"0.75\""));
    assert!(urdf.contains("IndexTip"));
}

// ---------------------------------------------------------------------------------------------
// Kinematics

async fn app_with_model() -> (TestApp, String) {
    let app = TestApp::spawn().await;
    let p = app.create_patient("P-1").await;
    let v = app.create_model(&p.name, spec(RIGHT, 0.185)).await;
    (app, v.name)
}

#[tokio::test]
async fn forward_kinematics_by_version_latest_and_inline_agree() {
    let (app, version) = app_with_model().await;
    let q = vec![jv(INDEX_MCP_FE, 0.7)];
    let by_version = app
        .kinematics()
        .forward_kinematics(fk_request(&version, q.clone()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(by_version.model_version, "", "a named version is not echoed");
    assert_eq!(by_version.tips.len(), 5);
    assert_eq!(by_version.q.len(), 9);
    assert_eq!(by_version.joint_angles.len(), 24);
    let patient = version.split("/models/").next().unwrap().to_owned();
    let mut req = fk_request(&version, q.clone());
    req.model = Some(proto::ModelRef {
        source: Some(Source::Latest(proto::LatestModel { patient, side: RIGHT })),
    });
    req.include_joint_frames = true;
    let by_latest = app.kinematics().forward_kinematics(req).await.unwrap().into_inner();
    assert_eq!(by_latest.model_version, version, "latest reports the version it used");
    assert_eq!(by_latest.tips, by_version.tips);
    assert_eq!(by_latest.joint_frames.len(), 24);
    let mut req = fk_request(&version, q.clone());
    req.model = Some(proto::ModelRef {
        source: Some(Source::InlineSpec(spec(RIGHT, 0.185))),
    });
    let inline = app.kinematics().forward_kinematics(req).await.unwrap().into_inner();
    assert_eq!(inline.tips, by_version.tips);
    assert_eq!(inline.model_version, "");
    // A plain call answers the tips only; what was used comes with include_joint_angles.
    let mut req = fk_request(&version, q);
    req.include_joint_angles = false;
    let plain = app.kinematics().forward_kinematics(req).await.unwrap().into_inner();
    assert_eq!(plain.tips, by_version.tips);
    assert!(plain.q.is_empty() && plain.joint_angles.is_empty(), "{plain:?}");
}

#[tokio::test]
async fn out_of_rom_input_is_out_of_range_unless_clamped() {
    let (app, version) = app_with_model().await;
    let e = app
        .kinematics()
        .forward_kinematics(fk_request(&version, vec![jv(INDEX_MCP_FE, 2.0)]))
        .await
        .unwrap_err();
    assert_error(&e, Code::OutOfRange, "IndexMCP_FE", "JOINT_OUT_OF_ROM");
    assert!(
        e.message().contains("2.0") && e.message().contains("upper bound"),
        "{}",
        e.message()
    );
    let mut req = fk_request(&version, vec![jv(INDEX_MCP_FE, 2.0)]);
    req.clamp = true;
    let r = app.kinematics().forward_kinematics(req).await.unwrap().into_inner();
    assert_eq!(r.clamped.len(), 1);
    assert!((r.clamped[0].used_rad - 90f64.to_radians()).abs() < 1e-12);
    // Full joint angles: the dependent PIP beyond its anatomical limit.
    let req = proto::ForwardKinematicsRequest {
        model: version_ref(&version),
        modality: 0,
        input: Some(proto::PoseInput {
            angles: Some(Angles::Joints(proto::JointAngles {
                values: vec![jv(INDEX_PIP, 1.7)],
            })),
        }),
        clamp: false,
        include_joint_frames: false,
        include_joint_angles: false,
    };
    let e = app.kinematics().forward_kinematics(req).await.unwrap_err();
    assert_error(&e, Code::OutOfRange, "IndexPIP", "JOINT_OUT_OF_ROM");
    for bad in [f64::NAN, f64::INFINITY] {
        let e = app
            .kinematics()
            .forward_kinematics(fk_request(&version, vec![jv(INDEX_MCP_FE, bad)]))
            .await
            .unwrap_err();
        assert_error(
            &e,
            Code::InvalidArgument,
            "input.q.values[0].value_rad",
            "VALUE_NOT_FINITE",
        );
    }
    let e = app
        .kinematics()
        .forward_kinematics(fk_request(&version, vec![jv(INDEX_PIP, 0.1)]))
        .await
        .unwrap_err();
    assert_error(&e, Code::InvalidArgument, "input.q.values[0].joint", "NOT_A_COORDINATE");
    let e = app
        .kinematics()
        .forward_kinematics(fk_request(
            &format!("{}/models/9", version.split("/models/").next().unwrap()),
            vec![],
        ))
        .await
        .unwrap_err();
    assert_error(&e, Code::NotFound, "not found", "MODEL_VERSION_NOT_FOUND");
}

fn ik_request(version: &str, x: f64, y: f64, z: f64) -> proto::InverseKinematicsRequest {
    proto::InverseKinematicsRequest {
        model: version_ref(version),
        modality: 0,
        problem: Some(proto::IkProblem {
            targets: vec![proto::IkTarget {
                finger: FINGER_INDEX,
                position: Some(proto::Vector3 { x, y, z }),
                orientation: None,
            }],
            seed: vec![],
        }),
        options: None,
    }
}

#[tokio::test]
async fn inverse_kinematics_converges_or_reports_best_effort() {
    let (app, version) = app_with_model().await;
    let fk = app
        .kinematics()
        .forward_kinematics(fk_request(
            &version,
            vec![jv(INDEX_MCP_FE, 0.9), jv(INDEX_MCP_AA, 0.1), jv(LITTLE_CMC, 0.1)],
        ))
        .await
        .unwrap()
        .into_inner();
    let tip = fk.tips[0].pose.as_ref().unwrap().position.unwrap();
    let r = app
        .kinematics()
        .inverse_kinematics(ik_request(&version, tip.x, tip.y, tip.z))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.status, proto::IkStatus::Converged as i32);
    assert!(r.position_residual_m < 1e-6);
    let reached = r.tips[0].pose.as_ref().unwrap().position.unwrap();
    assert!((reached.x - tip.x).abs() < 1e-6 && (reached.y - tip.y).abs() < 1e-6);
    let r = app
        .kinematics()
        .inverse_kinematics(ik_request(&version, 0.5, 0.0, 0.0))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.status, proto::IkStatus::BestEffort as i32);
    assert!(r.position_residual_m > 0.1);
    let e = app
        .kinematics()
        .inverse_kinematics(ik_request(&version, 1.5, 0.0, 0.0))
        .await
        .unwrap_err();
    assert_error(
        &e,
        Code::InvalidArgument,
        "problem.targets[0].position",
        "TARGET_TOO_FAR",
    );
    let e = app
        .kinematics()
        .inverse_kinematics(ik_request(&version, f64::NAN, 0.0, 0.0))
        .await
        .unwrap_err();
    assert_error(
        &e,
        Code::InvalidArgument,
        "problem.targets[0].position.x",
        "VALUE_NOT_FINITE",
    );
}

#[tokio::test]
async fn batches_stream_every_answer_and_respect_the_limit() {
    let (app, version) = app_with_model().await;
    let n = 2_500;
    let inputs: Vec<proto::PoseInput> = (0..n)
        .map(|i| q_input(vec![jv(INDEX_MCP_FE, (i % 90) as f64 * 0.01)]).unwrap())
        .collect();
    let mut stream = app
        .kinematics()
        .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
            model: version_ref(&version),
            modality: 0,
            inputs,
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: false,
        })
        .await
        .unwrap()
        .into_inner();
    let mut got = 0;
    let mut messages = 0;
    while let Some(chunk) = stream.message().await.unwrap() {
        assert_eq!(chunk.offset as usize, got);
        got += chunk.results.len();
        messages += 1;
    }
    assert_eq!((got, messages), (n, 3));

    let problems: Vec<proto::IkProblem> = (0..200)
        .map(|i| proto::IkProblem {
            targets: vec![proto::IkTarget {
                finger: FINGER_INDEX,
                position: Some(proto::Vector3 {
                    x: 0.06,
                    y: -0.12 - 0.0001 * i as f64,
                    z: 0.02,
                }),
                orientation: None,
            }],
            seed: vec![],
        })
        .collect();
    let mut stream = app
        .kinematics()
        .batch_inverse_kinematics(proto::BatchInverseKinematicsRequest {
            model: version_ref(&version),
            modality: 0,
            problems,
            options: None,
        })
        .await
        .unwrap()
        .into_inner();
    let mut answers = 0;
    while let Some(chunk) = stream.message().await.unwrap() {
        for r in &chunk.results {
            assert_ne!(r.status, proto::IkStatus::Unspecified as i32);
        }
        answers += chunk.results.len();
    }
    assert_eq!(answers, 200);

    let small = TestApp::spawn_with(|c| c.max_batch = 10).await;
    let p = small.create_patient("P").await;
    let v = small.create_model(&p.name, spec(RIGHT, 0.18)).await;
    let inputs: Vec<proto::PoseInput> = (0..11).map(|_| q_input(vec![]).unwrap()).collect();
    let e = small
        .kinematics()
        .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
            model: version_ref(&v.name),
            modality: 0,
            inputs,
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: false,
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::ResourceExhausted, "inputs", "LIMIT_EXCEEDED");
    // One bad item rejects the batch, naming it.
    let mut inputs: Vec<proto::PoseInput> = (0..5).map(|_| q_input(vec![]).unwrap()).collect();
    inputs[3] = q_input(vec![jv(INDEX_MCP_FE, 3.0)]).unwrap();
    let e = small
        .kinematics()
        .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
            model: version_ref(&v.name),
            modality: 0,
            inputs,
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: false,
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::OutOfRange, "inputs[3]", "JOINT_OUT_OF_ROM");
}

/// A client that opens a batch answer and then stops reading holds its stream slot only until the
/// idle limit, not the request deadline: the worker, waiting for room, ends the answer with
/// DEADLINE_EXCEEDED (STREAM_IDLE_TIMEOUT) and frees the slot.
#[tokio::test]
async fn a_batch_answer_nobody_reads_ends_at_the_idle_limit_and_frees_its_slot() {
    let app = TestApp::spawn_with(|c| {
        c.max_streams_per_clinic = 1;
        c.stream_idle_timeout_s = 1;
    })
    .await;
    let p = app.create_patient("P").await;
    let v = app.create_model(&p.name, spec(RIGHT, 0.18)).await;
    let request = |n: usize| proto::BatchForwardKinematicsRequest {
        model: version_ref(&v.name),
        modality: 0,
        inputs: (0..n)
            .map(|i| q_input(vec![jv(INDEX_MCP_FE, (i % 90) as f64 * 0.01)]).unwrap())
            .collect(),
        clamp: false,
        include_joint_frames: true,
        include_joint_angles: false,
    };
    // 20 messages of 1,000 answers with all joint frames (megabytes each): far beyond HTTP/2's
    // flow-control window and the worker's buffer of 4 messages.
    let n = 20_000;
    let mut unread = app
        .kinematics()
        .batch_forward_kinematics(request(n))
        .await
        .expect("the answer starts")
        .into_inner();
    let started = std::time::Instant::now();
    let e = app.kinematics().batch_forward_kinematics(request(1)).await.unwrap_err();
    assert_reason(&e, Code::ResourceExhausted, "TOO_MANY_STREAMS");
    let freed_after = loop {
        match app.kinematics().batch_forward_kinematics(request(1)).await {
            Ok(answer) => {
                let mut answer = answer.into_inner();
                let first = answer.message().await.expect("answers").expect("one message");
                assert_eq!(first.results.len(), 1);
                break started.elapsed();
            }
            Err(e) => {
                assert_reason(&e, Code::ResourceExhausted, "TOO_MANY_STREAMS");
                assert!(
                    started.elapsed() < std::time::Duration::from_secs(30),
                    "the slot was never freed"
                );
                tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            }
        }
    };
    assert!(
        freed_after >= std::time::Duration::from_millis(900),
        "freed after {freed_after:?}"
    );
    // The stalled client, reading now: what was queued, then the idle limit's error.
    let mut got = 0;
    let end = loop {
        match unread.message().await {
            Ok(Some(m)) => got += m.results.len(),
            Ok(None) => panic!("the answer ended OK after {got} results"),
            Err(e) => break e,
        }
    };
    assert_reason(&end, Code::DeadlineExceeded, "STREAM_IDLE_TIMEOUT");
    let side = tonic_types::StatusExt::get_error_details(&end)
        .error_info()
        .and_then(|i| i.metadata.get("idle_side").cloned());
    assert_eq!(side.as_deref(), Some("answer"), "the answer side was idle");
    assert!(
        end.message().contains("read none of the streamed answer"),
        "{}",
        end.message()
    );
    assert!(got < n, "{got} results");
}

/// A revoked key ends the streams it opened, not only its new calls: a batch answer whose client
/// reads nothing (its worker waiting for room) ends with UNAUTHENTICATED and frees its slot
/// within the key cache TTL, long before the idle limit.
#[tokio::test]
async fn a_revoked_key_ends_a_batch_answer_it_opened_and_frees_its_slot() {
    let app = TestApp::spawn_with(|c| {
        c.max_streams_per_clinic = 1;
        c.key_cache_ttl_ms = 300;
    })
    .await;
    let p = app.create_patient("P").await;
    let v = app.create_model(&p.name, spec(RIGHT, 0.18)).await;
    let store = app.store().await;
    let clinic = app.clinic_of(&app.key).await;
    let key = app.new_key(&store, clinic, handmodel::domain::Role::ReadWrite).await;
    let request = |n: usize| proto::BatchForwardKinematicsRequest {
        model: version_ref(&v.name),
        modality: 0,
        inputs: (0..n)
            .map(|i| q_input(vec![jv(INDEX_MCP_FE, (i % 90) as f64 * 0.01)]).unwrap())
            .collect(),
        clamp: false,
        include_joint_frames: true,
        include_joint_angles: false,
    };
    let n = 20_000;
    let mut unread = app
        .client_as(&key)
        .kinematics()
        .batch_forward_kinematics(request(n))
        .await
        .expect("the answer starts")
        .into_inner();
    handmodel::store::TenancyRepository::revoke_api_key(&store, key_id(&key))
        .await
        .expect("revoked");
    let revoked = std::time::Instant::now();
    // The idle limit (60 s) is far off: only the revocation can free the slot soon.
    loop {
        match app.kinematics().batch_forward_kinematics(request(1)).await {
            Ok(answer) => {
                let first = answer
                    .into_inner()
                    .message()
                    .await
                    .expect("answers")
                    .expect("one message");
                assert_eq!(first.results.len(), 1);
                break;
            }
            Err(e) => {
                assert_reason(&e, Code::ResourceExhausted, "TOO_MANY_STREAMS");
                assert!(
                    revoked.elapsed() < std::time::Duration::from_secs(30),
                    "the revoked key's stream kept its slot"
                );
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            }
        }
    }
    let mut got = 0;
    let end = loop {
        match unread.message().await {
            Ok(Some(m)) => got += m.results.len(),
            Ok(None) => panic!("the answer ended OK after {got} results"),
            Err(e) => break e,
        }
    };
    assert_reason(&end, Code::Unauthenticated, "UNAUTHENTICATED");
    assert!(end.message().contains("revoked"), "{}", end.message());
    assert!(got < n, "{got} results");
    store.close().await;
}

/// A batch checks its deadline inside a chunk's work, not only between chunks of 1,000: with
/// slow solves (targets out of reach, every restart tried) the service's DEADLINE_EXCEEDED, with
/// its ErrorInfo, arrives near the deadline instead of a whole chunk's compute later.
#[tokio::test]
async fn a_batch_of_slow_solves_answers_deadline_exceeded_near_its_deadline() {
    let app = TestApp::spawn().await;
    let p = app.create_patient("P").await;
    let v = app.create_model(&p.name, spec(RIGHT, 0.18)).await;
    let problems: Vec<proto::IkProblem> = (0..1_000)
        .map(|i| proto::IkProblem {
            targets: vec![proto::IkTarget {
                finger: FINGER_INDEX,
                // 0.5 m from the hand: out of reach, so every solve runs all its restarts.
                position: Some(proto::Vector3 {
                    x: 0.5,
                    y: -0.1 - 0.0001 * i as f64,
                    z: 0.1,
                }),
                orientation: None,
            }],
            seed: vec![],
        })
        .collect();
    let deadline = std::time::Duration::from_millis(300);
    let mut req = tonic::Request::new(proto::BatchInverseKinematicsRequest {
        model: version_ref(&v.name),
        modality: 0,
        problems,
        options: None,
    });
    req.set_timeout(deadline);
    let started = std::time::Instant::now();
    let end = match app.kinematics().batch_inverse_kinematics(req).await {
        Err(e) => e,
        Ok(answer) => match answer.into_inner().message().await {
            Ok(Some(m)) => panic!("a chunk of {} slow solves within 300 ms", m.results.len()),
            Ok(None) => panic!("the batch ended OK"),
            Err(e) => e,
        },
    };
    let took = started.elapsed();
    assert_reason(&end, Code::DeadlineExceeded, "DEADLINE_EXCEEDED");
    // A whole chunk of these solves takes many seconds in a debug build; one solve a few ms.
    assert!(
        took < deadline + std::time::Duration::from_secs(1),
        "the answer came {took:?} after the call, for a {deadline:?} deadline"
    );
}

#[tokio::test]
async fn oversized_messages_are_resource_exhausted() {
    let app = TestApp::spawn_with(|c| c.max_message_bytes = 64 * 1024).await;
    let p = app.create_patient("P").await;
    let v = app.create_model(&p.name, spec(RIGHT, 0.18)).await;
    let inputs: Vec<proto::PoseInput> = (0..10_000)
        .map(|_| q_input(vec![jv(INDEX_MCP_FE, 0.5)]).unwrap())
        .collect();
    let e = app
        .kinematics()
        .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
            model: version_ref(&v.name),
            modality: 0,
            inputs,
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: false,
        })
        .await
        .unwrap_err();
    assert_error(
        &e,
        Code::ResourceExhausted,
        "message length too large",
        "MESSAGE_TOO_LARGE",
    );
}

/// A contracture (index MCP safe in [10, 40] deg) against the middle exercise, which holds the
/// index MCP at 0: nothing is computed in that modality (FAILED_PRECONDITION naming the joint and
/// the safe limit), while the circular modality, where the joint moves, still answers.
#[tokio::test]
async fn a_modality_holding_a_joint_outside_its_safe_range_is_refused() {
    const MIDDLE_EXERCISE: i32 = 4;
    const MIDDLE_MCP_FE: i32 = 7;
    const FINGER_MIDDLE: i32 = 2;
    let app = TestApp::spawn().await;
    let p = app.create_patient("P-contracture").await;
    let mut with_safe = spec(RIGHT, 0.185);
    with_safe.safe_limits = vec![proto::JointLimit {
        joint: INDEX_MCP_FE,
        lower_rad: 10f64.to_radians(),
        upper_rad: 40f64.to_radians(),
    }];
    let version = app.create_model(&p.name, with_safe).await.name;
    let refused = |e: &tonic::Status| {
        assert_error(e, Code::FailedPrecondition, "IndexMCP_FE", "FROZEN_OUTSIDE_SAFE_ROM");
        let details = tonic_types::StatusExt::get_error_details(e);
        let meta = &details.error_info().expect("ErrorInfo").metadata;
        assert_eq!(meta.get("field").map(String::as_str), Some("modality"), "{meta:?}");
        assert_eq!(meta.get("joint").map(String::as_str), Some("IndexMCP_FE"), "{meta:?}");
        assert_eq!(meta.get("limit_kind").map(String::as_str), Some("safe"), "{meta:?}");
        assert_eq!(meta.get("value_rad").map(String::as_str), Some("0"), "{meta:?}");
    };
    for clamp in [false, true] {
        let mut req = fk_request(&version, vec![jv(MIDDLE_MCP_FE, 0.5)]);
        req.modality = MIDDLE_EXERCISE;
        req.clamp = clamp;
        refused(&app.kinematics().forward_kinematics(req).await.unwrap_err());
    }
    let mut ik = ik_request(&version, 0.0, 0.1, 0.0);
    ik.modality = MIDDLE_EXERCISE;
    if let Some(problem) = ik.problem.as_mut() {
        problem.targets[0].finger = FINGER_MIDDLE;
    }
    refused(&app.kinematics().inverse_kinematics(ik.clone()).await.unwrap_err());
    let batch = proto::BatchInverseKinematicsRequest {
        model: ik.model.clone(),
        modality: MIDDLE_EXERCISE,
        problems: vec![ik.problem.clone().unwrap_or_default()],
        options: None,
    };
    refused(&app.kinematics().batch_inverse_kinematics(batch).await.unwrap_err());
    let ws = proto::WorkspaceRequest {
        model: version_ref(&version),
        modality: MIDDLE_EXERCISE,
        finger: FINGER_MIDDLE,
        joint: 0,
        step_rad: 0.1,
        voxel_edge_m: 0.0,
    };
    refused(&app.kinematics().workspace(ws).await.unwrap_err());
    // Full joint angles are checked joint by joint, whatever the modality.
    let mut req = fk_request(&version, vec![]);
    req.modality = MIDDLE_EXERCISE;
    req.input = Some(proto::PoseInput {
        angles: Some(Angles::Joints(proto::JointAngles {
            values: vec![jv(INDEX_MCP_FE, 0.3)],
        })),
    });
    app.kinematics().forward_kinematics(req).await.unwrap();
    // The circular modality moves the index MCP: its answers stay inside the safe range.
    app.kinematics()
        .forward_kinematics(fk_request(&version, vec![jv(INDEX_MCP_FE, 0.3)]))
        .await
        .unwrap();
    let r = app
        .kinematics()
        .inverse_kinematics(ik_request(&version, 0.0, 0.1, 0.0))
        .await
        .unwrap()
        .into_inner();
    let mcp =
        r.q.iter()
            .find(|v| v.joint == INDEX_MCP_FE)
            .expect("index MCP in q")
            .value_rad;
    assert!((10f64.to_radians()..=40f64.to_radians()).contains(&mcp), "{mcp}");
}

#[tokio::test]
async fn workspace_streams_the_papers_index_grid() {
    let (app, version) = app_with_model().await;
    let mut stream = app
        .kinematics()
        .workspace(proto::WorkspaceRequest {
            model: version_ref(&version),
            modality: 0,
            finger: FINGER_INDEX,
            joint: 0,
            step_rad: 0.0,
            voxel_edge_m: 0.0,
        })
        .await
        .unwrap()
        .into_inner();
    let first = stream.message().await.unwrap().unwrap();
    let summary = first.summary.unwrap();
    assert_eq!(summary.sample_count, 16 * 101 * 31);
    let mut points = first.points.len();
    while let Some(m) = stream.message().await.unwrap() {
        assert!(m.summary.is_none());
        points += m.points.len();
    }
    assert_eq!(points as u64, summary.sample_count);
    assert!(summary.volume_m3 > 0.0);
    let e = app
        .kinematics()
        .workspace(proto::WorkspaceRequest {
            model: version_ref(&version),
            modality: 0,
            finger: FINGER_INDEX,
            joint: 0,
            step_rad: 1e-5,
            voxel_edge_m: 0.0,
        })
        .await
        .unwrap_err();
    assert_error(&e, Code::ResourceExhausted, "step_rad", "LIMIT_EXCEEDED");
}

#[tokio::test]
async fn health_and_reflection_are_served() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    let app = TestApp::spawn().await;
    let mut health = HealthClient::new(app.channel.clone());
    for service in [
        "",
        "handmodel.v1.PatientService",
        "handmodel.v1.ModelService",
        "handmodel.v1.KinematicsService",
    ] {
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.to_owned(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "{service}");
    }
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut client = ServerReflectionClient::new(app.channel.clone());
    let req = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = client
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let response = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!("unexpected reflection answer");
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

#[tokio::test]
async fn graceful_shutdown_finishes_in_flight_calls() {
    let (mut app, version) = app_with_model().await;
    // Reachable targets (FK of in-range poses), several chunks' worth.
    let n = 3_000;
    let inputs: Vec<proto::PoseInput> = (0..n)
        .map(|i| q_input(vec![jv(INDEX_MCP_FE, 0.2 + (i % 100) as f64 * 0.01)]).unwrap())
        .collect();
    let mut fk = app
        .kinematics()
        .batch_forward_kinematics(proto::BatchForwardKinematicsRequest {
            model: version_ref(&version),
            modality: 0,
            inputs,
            clamp: false,
            include_joint_frames: false,
            include_joint_angles: false,
        })
        .await
        .unwrap()
        .into_inner();
    let mut problems = Vec::new();
    while let Some(chunk) = fk.message().await.unwrap() {
        for r in chunk.results {
            problems.push(proto::IkProblem {
                targets: vec![proto::IkTarget {
                    finger: FINGER_INDEX,
                    position: r.tips[0].pose.and_then(|p| p.position),
                    orientation: None,
                }],
                seed: vec![],
            });
        }
    }
    let mut stream = app
        .kinematics()
        .batch_inverse_kinematics(proto::BatchInverseKinematicsRequest {
            model: version_ref(&version),
            modality: 0,
            problems,
            options: None,
        })
        .await
        .unwrap()
        .into_inner();
    let first = stream.message().await.unwrap().unwrap();
    app.begin_shutdown();
    let mut answers = first.results.len();
    while let Some(chunk) = stream.message().await.unwrap() {
        answers += chunk.results.len();
    }
    assert_eq!(answers, n, "the in-flight stream completes after shutdown began");
    app.wait_for_clean_exit().await;
}

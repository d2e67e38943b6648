//! `PatientService`.

use std::sync::Arc;

use prost_types::FieldMask;
use tonic::{Request, Response, Status};

use super::auth::context;
use super::convert::{affected_hands_to_proto, optional_affected_hands, optional_side, side_to_proto, timestamp};
use super::error::{ApiError, ApiResult};
use super::paging::{page_size, split_page};
use super::{AppState, record_patient, rpc};
use crate::domain::{ClinicReference, PatientId, RequestId};
use crate::proto;
use crate::proto::patient_service_server::PatientService;
use crate::service::patients::Patients as PatientUseCases;
use crate::store::{NewPatient, PatientCursor, PatientPatch, PatientRecord};

pub struct Patients {
    pub state: Arc<AppState>,
}

fn use_cases(state: &AppState) -> PatientUseCases<'_> {
    PatientUseCases::new(state.patients.as_ref(), &state.model_service, &state.metrics)
}

pub fn patient_to_proto(r: &PatientRecord) -> proto::Patient {
    proto::Patient {
        name: r.id.name(),
        clinic_reference: r.clinic_reference.clone(),
        dominant_side: side_to_proto(r.dominant_side),
        affected_hands: affected_hands_to_proto(r.affected_hands),
        create_time: Some(timestamp(r.created_at)),
        update_time: Some(timestamp(r.updated_at)),
        etag: r.revision.to_string(),
    }
}

fn parse_etag(field: &str, etag: &str) -> ApiResult<u64> {
    etag.parse().map_err(|_| {
        ApiError::field(
            field,
            "ETAG_INVALID",
            format!("{etag:?} is not an etag this service issued"),
        )
    })
}

const PATIENTS_SCOPE: &str = "patients";

#[tonic::async_trait]
impl PatientService for Patients {
    async fn create_patient(
        &self,
        req: Request<proto::CreatePatientRequest>,
    ) -> Result<Response<proto::Patient>, Status> {
        rpc("CreatePatient", async {
            let ctx = context(&req)?;
            let proto::CreatePatientRequest { request_id, patient } = req.into_inner();
            let request_id = RequestId::parse_optional("request_id", &request_id)?;
            let patient = patient.ok_or_else(|| ApiError::field("patient", "FIELD_REQUIRED", "is required"))?;
            let clinic_reference = ClinicReference::parse("patient.clinic_reference", &patient.clinic_reference)?;
            let dominant_side = optional_side("patient.dominant_side", patient.dominant_side)?;
            let affected_hands = optional_affected_hands("patient.affected_hands", patient.affected_hands)?;
            let created = use_cases(&self.state)
                .create(
                    &ctx.caller,
                    NewPatient {
                        clinic_reference: clinic_reference.as_str().to_owned(),
                        dominant_side,
                        affected_hands,
                    },
                    request_id,
                )
                .await?;
            record_patient(&created.record.id);
            Ok(patient_to_proto(&created.record))
        })
        .await
    }

    async fn get_patient(&self, req: Request<proto::GetPatientRequest>) -> Result<Response<proto::Patient>, Status> {
        rpc("GetPatient", async {
            let ctx = context(&req)?;
            let id = PatientId::parse_name("name", &req.get_ref().name)?;
            record_patient(&id);
            Ok(patient_to_proto(
                &use_cases(&self.state).get(ctx.caller.clinic, id).await?,
            ))
        })
        .await
    }

    async fn list_patients(
        &self,
        req: Request<proto::ListPatientsRequest>,
    ) -> Result<Response<proto::ListPatientsResponse>, Status> {
        rpc("ListPatients", async {
            let ctx = context(&req)?;
            let proto::ListPatientsRequest {
                page_size: size,
                page_token,
            } = req.into_inner();
            let limit = page_size("page_size", size)?;
            // The token is bound to the clinic's list: another clinic's token does not decode.
            let scope = format!("{PATIENTS_SCOPE}:{}", ctx.caller.clinic);
            let after = if page_token.is_empty() {
                None
            } else {
                let payload = self.state.tokens.decode(&scope, &page_token)?;
                let (t, id) = payload.split_once(':').ok_or(ApiError::BadPageToken)?;
                Some(PatientCursor {
                    created_at: t.parse().map_err(|_| ApiError::BadPageToken)?,
                    id: PatientId::from_uuid(uuid::Uuid::try_parse(id).map_err(|_| ApiError::BadPageToken)?),
                })
            };
            // One extra row tells whether another page follows.
            let rows = use_cases(&self.state).list(ctx.caller.clinic, after, limit + 1).await?;
            let (rows, next_page_token) = split_page(rows, limit, |last| {
                let cursor = format!("{}:{}", last.created_at, last.id);
                self.state.tokens.encode(&scope, &cursor)
            });
            Ok(proto::ListPatientsResponse {
                patients: rows.iter().map(patient_to_proto).collect(),
                next_page_token,
            })
        })
        .await
    }

    async fn update_patient(
        &self,
        req: Request<proto::UpdatePatientRequest>,
    ) -> Result<Response<proto::Patient>, Status> {
        rpc("UpdatePatient", async {
            let ctx = context(&req)?;
            let proto::UpdatePatientRequest { patient, update_mask } = req.into_inner();
            let patient = patient.ok_or_else(|| ApiError::field("patient", "FIELD_REQUIRED", "is required"))?;
            let id = PatientId::parse_name("patient.name", &patient.name)?;
            record_patient(&id);
            let revision = parse_etag("patient.etag", &patient.etag)?;
            let FieldMask { paths } =
                update_mask.ok_or_else(|| ApiError::field("update_mask", "FIELD_REQUIRED", "is required"))?;
            if paths.is_empty() {
                return Err(ApiError::field("update_mask", "FIELD_REQUIRED", "names no field"));
            }
            let mut patch = PatientPatch::default();
            for (i, path) in paths.iter().enumerate() {
                match path.as_str() {
                    "clinic_reference" => {
                        let r = ClinicReference::parse("patient.clinic_reference", &patient.clinic_reference)?;
                        patch.clinic_reference = Some(r.as_str().to_owned());
                    }
                    "dominant_side" => {
                        patch.dominant_side = Some(optional_side("patient.dominant_side", patient.dominant_side)?);
                    }
                    "affected_hands" => {
                        patch.affected_hands = Some(optional_affected_hands(
                            "patient.affected_hands",
                            patient.affected_hands,
                        )?);
                    }
                    other => {
                        return Err(ApiError::field(
                            format!("update_mask.paths[{i}]"),
                            "FIELD_MASK_INVALID",
                            format!(
                                "{other:?} is not an updatable field (clinic_reference, dominant_side, affected_hands)"
                            ),
                        ));
                    }
                }
            }
            Ok(patient_to_proto(
                &use_cases(&self.state).update(&ctx.caller, id, revision, patch).await?,
            ))
        })
        .await
    }

    async fn delete_patient(&self, req: Request<proto::DeletePatientRequest>) -> Result<Response<()>, Status> {
        rpc("DeletePatient", async {
            let ctx = context(&req)?;
            let proto::DeletePatientRequest { name, etag } = req.into_inner();
            let id = PatientId::parse_name("name", &name)?;
            record_patient(&id);
            let expected = if etag.is_empty() {
                None
            } else {
                Some(parse_etag("etag", &etag)?)
            };
            use_cases(&self.state).delete(&ctx.caller, id, expected).await?;
            Ok(())
        })
        .await
    }
}

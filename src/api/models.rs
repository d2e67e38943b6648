//! `ModelService`: convert -> one call of the model service -> convert.

use std::sync::Arc;

use tonic::{Request, Response, Status};

use super::auth::context;
use super::convert::{modality, model_spec, optional_side, side, side_to_proto};
use super::error::ApiError;
use super::model_convert::version_to_proto;
use super::paging::{page_size, split_page};
use super::{AppState, record_patient, rpc};
use crate::domain::{ModelVersionName, PatientId, RequestId};
use crate::proto;
use crate::proto::model_service_server::ModelService;
use crate::service::models::Change;

pub struct Models {
    pub state: Arc<AppState>,
}

/// For `api::progress` until it moves into the service: the wire text check lives in `convert`.
use super::convert::bounded_text;

#[tonic::async_trait]
impl ModelService for Models {
    async fn create_model_version(
        &self,
        req: Request<proto::CreateModelVersionRequest>,
    ) -> Result<Response<proto::ModelVersion>, Status> {
        rpc("CreateModelVersion", async {
            let ctx = context(&req)?;
            let proto::CreateModelVersionRequest {
                parent,
                request_id,
                spec,
                changed_by,
                reason,
            } = req.into_inner();
            let patient = PatientId::parse_name("parent", &parent)?;
            record_patient(&patient);
            let request_id = RequestId::parse_optional("request_id", &request_id)?;
            let spec = model_spec("spec", spec.as_ref())?;
            let changed_by = bounded_text("changed_by", changed_by)?;
            let reason = bounded_text("reason", reason)?;
            let change = Change { changed_by, reason };
            let created = self
                .state
                .model_service
                .create(&ctx.caller, patient, spec, change, request_id)
                .await?;
            Ok(version_to_proto(&created))
        })
        .await
    }

    async fn get_model_version(
        &self,
        req: Request<proto::GetModelVersionRequest>,
    ) -> Result<Response<proto::ModelVersion>, Status> {
        rpc("GetModelVersion", async {
            let ctx = context(&req)?;
            let name = ModelVersionName::parse("name", &req.get_ref().name)?;
            record_patient(&name.patient);
            Ok(version_to_proto(
                &self.state.model_service.get(ctx.caller.clinic, name).await?,
            ))
        })
        .await
    }

    async fn get_latest_model_version(
        &self,
        req: Request<proto::GetLatestModelVersionRequest>,
    ) -> Result<Response<proto::ModelVersion>, Status> {
        rpc("GetLatestModelVersion", async {
            let ctx = context(&req)?;
            let patient = PatientId::parse_name("parent", &req.get_ref().parent)?;
            record_patient(&patient);
            let side = side("side", req.get_ref().side)?;
            Ok(version_to_proto(
                &self
                    .state
                    .model_service
                    .latest(ctx.caller.clinic, patient, side)
                    .await?,
            ))
        })
        .await
    }

    async fn list_model_versions(
        &self,
        req: Request<proto::ListModelVersionsRequest>,
    ) -> Result<Response<proto::ListModelVersionsResponse>, Status> {
        rpc("ListModelVersions", async {
            let ctx = context(&req)?;
            let proto::ListModelVersionsRequest {
                parent,
                side,
                page_size: size,
                page_token,
            } = req.into_inner();
            let patient = PatientId::parse_name("parent", &parent)?;
            record_patient(&patient);
            let side = optional_side("side", side)?;
            let limit = page_size("page_size", size)?;
            // The token is bound to the clinic, this patient and the side filter.
            let scope = format!("models:{}:{}:{}", ctx.caller.clinic, patient, side_to_proto(side));
            let before = if page_token.is_empty() {
                None
            } else {
                let payload = self.state.tokens.decode(&scope, &page_token)?;
                Some(payload.parse::<u32>().map_err(|_| ApiError::BadPageToken)?)
            };
            let rows = self
                .state
                .model_service
                .list(ctx.caller.clinic, patient, side, before, limit + 1)
                .await?;
            let (rows, next_page_token) = split_page(rows, limit, |last| {
                self.state.tokens.encode(&scope, &last.version.to_string())
            });
            Ok(proto::ListModelVersionsResponse {
                versions: rows.iter().map(version_to_proto).collect(),
                next_page_token,
            })
        })
        .await
    }

    async fn export_urdf(
        &self,
        req: Request<proto::ExportUrdfRequest>,
    ) -> Result<Response<proto::ExportUrdfResponse>, Status> {
        rpc("ExportUrdf", async {
            let ctx = context(&req)?;
            let proto::ExportUrdfRequest { name, modality: m } = req.into_inner();
            let version = ModelVersionName::parse("name", &name)?;
            record_patient(&version.patient);
            let modality = modality("modality", m)?;
            let loaded = self.state.model_service.load(ctx.caller.clinic, version).await?;
            let robot = format!("handmodel_{}_v{}", version.patient, version.version);
            Ok(proto::ExportUrdfResponse {
                urdf: crate::kinematics::urdf::export_urdf(&loaded.model, modality, &robot),
            })
        })
        .await
    }
}

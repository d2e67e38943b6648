//! `ModelService`, and loading a model for the kinematics calls (cache first).

use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use tonic::{Request, Response, Status};

use super::auth::context;
use super::cache::LoadedModel;
use super::convert::{modality, model_spec, model_spec_to_proto, optional_side, side, side_to_proto, timestamp};
use super::error::{ApiError, ApiResult};
use super::patients::{page_size, split_page};
use super::{AppState, record_patient, rpc};
use crate::calibration::scaling::{build_model, build_model_with_rules, coefficients_source};
use crate::domain::{ClinicId, HAND_LENGTH_DEFINITION, ModelVersionName, PatientId, Provenance, RequestId};
use crate::kinematics::GeometryRules;
use crate::proto;
use crate::proto::model_service_server::ModelService;
use crate::store::{ModelVersionRecord, NewModelVersion};

pub struct Models {
    pub state: Arc<AppState>,
}

/// Free-text provenance fields are bounded (they are for "who/what changed it", not notes).
const MAX_PROVENANCE_TEXT: usize = 200;

pub(super) fn version_to_proto(r: &ModelVersionRecord) -> ApiResult<proto::ModelVersion> {
    let (spec, p) = (&r.spec, &r.provenance);
    let name = ModelVersionName {
        patient: r.patient_id,
        version: r.version,
    };
    Ok(proto::ModelVersion {
        name: name.name(),
        version: r.version,
        side: side_to_proto(Some(r.side)),
        spec: Some(model_spec_to_proto(spec)),
        provenance: Some(proto::Provenance {
            scaling_method: p.scaling_method.name().to_owned(),
            coefficients: p.coefficients.clone(),
            segments: p
                .segments
                .iter()
                .map(|s| proto::SegmentLength {
                    finger: super::convert::finger_to_proto(s.finger),
                    segment: s.segment,
                    length_m: s.length_m,
                    source: s.source.clone(),
                })
                .collect(),
            changed_by: p.changed_by.clone(),
            reason: p.reason.clone(),
            create_time: Some(timestamp(p.created_at)),
            hand_length_definition: p.hand_length_definition.clone(),
            calibration: p.calibration.as_ref().map(super::calibration::kept_identification),
            geometry_rules: p.geometry_rules,
        }),
    })
}

/// The geometry rules a stored version was built with (its provenance records them).
pub(super) fn recorded_rules(p: &Provenance) -> ApiResult<GeometryRules> {
    GeometryRules::from_number(p.geometry_rules).ok_or_else(|| {
        ApiError::CorruptModel(format!(
            "geometry rules {} are unknown to this server (a newer one stored the version)",
            p.geometry_rules
        ))
    })
}

/// Builds a stored version by the geometry rules it was made with (versions are immutable, so
/// their geometry never changes and a cached build stays right).
fn load_record(clinic: ClinicId, r: ModelVersionRecord) -> ApiResult<Arc<LoadedModel>> {
    let ModelVersionRecord {
        patient_id,
        version,
        spec,
        provenance,
        ..
    } = r;
    let (model, _) = build_model_with_rules(&spec, recorded_rules(&provenance)?)
        .map_err(|e| ApiError::CorruptModel(e.to_string()))?;
    Ok(Arc::new(LoadedModel {
        clinic,
        patient: patient_id,
        version,
        spec,
        model,
    }))
}

/// A stored version's model of the clinic's patient: from the cache, else from the store (then
/// cached). Another clinic's cached model is not served: the store then answers NOT_FOUND.
pub async fn load_version(state: &AppState, clinic: ClinicId, name: ModelVersionName) -> ApiResult<Arc<LoadedModel>> {
    if let Some(m) = state.cache.get(name.patient, name.version)
        && m.clinic == clinic
    {
        return Ok(m);
    }
    let read_at = state.cache.generation();
    let record = state
        .models
        .get_model_version(clinic, name.patient, name.version)
        .await?;
    let loaded = load_record(clinic, record)?;
    state.cache.insert(read_at, loaded.clone());
    Ok(loaded)
}

/// The model a kinematics request names, and the version name to report ("" when inline).
/// The request field is always `model`. The version name is reported for `latest` only (the
/// caller named it otherwise).
pub async fn resolve_model(
    state: &AppState,
    clinic: ClinicId,
    r: Option<&proto::ModelRef>,
) -> ApiResult<(Arc<LoadedModel>, String)> {
    use proto::model_ref::Source;
    let source = r.and_then(|r| r.source.as_ref()).ok_or_else(|| {
        ApiError::field(
            "model",
            "FIELD_REQUIRED",
            "a version, latest or inline_spec is required",
        )
    })?;
    match source {
        Source::Version(text) => {
            let name = ModelVersionName::parse("model.version", text)?;
            record_patient(&name.patient);
            // The caller named the version: no need to send it back.
            Ok((load_version(state, clinic, name).await?, String::new()))
        }
        Source::Latest(latest) => {
            let patient = PatientId::parse_name("model.latest.patient", &latest.patient)?;
            record_patient(&patient);
            let side = side("model.latest.side", latest.side)?;
            let version = state.models.latest_model_version_number(clinic, patient, side).await?;
            let name = ModelVersionName { patient, version };
            // The store answered for this clinic, so the cached build of that version is its own;
            // a cache miss reads and builds the version once (versions are immutable).
            let loaded = match state.cache.get(patient, version) {
                Some(m) => m,
                None => load_version(state, clinic, name).await?,
            };
            Ok((loaded, name.name()))
        }
        Source::InlineSpec(spec) => {
            let spec = model_spec("model.inline_spec", Some(spec))?;
            let (model, _) = build_model(&spec).map_err(|e| e.within("model.inline_spec."))?;
            Ok((
                Arc::new(LoadedModel {
                    clinic,
                    patient: PatientId::from_uuid(uuid::Uuid::nil()),
                    version: 0,
                    spec,
                    model,
                }),
                String::new(),
            ))
        }
    }
}

pub(super) fn bounded_text(field: &str, s: String) -> ApiResult<String> {
    if s.len() > MAX_PROVENANCE_TEXT {
        return Err(ApiError::field(
            field,
            "TEXT_TOO_LONG",
            format!("{} bytes; at most {MAX_PROVENANCE_TEXT}", s.len()),
        ));
    }
    Ok(s)
}

pub(super) fn now_micros() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as i64)
        .unwrap_or(0)
}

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
            let (_, segments) = build_model(&spec).map_err(|e| e.within("spec."))?;
            let provenance = Provenance {
                scaling_method: spec.scaling_method,
                coefficients: coefficients_source(spec.scaling_method).to_owned(),
                segments,
                changed_by,
                reason,
                created_at: now_micros(),
                hand_length_definition: HAND_LENGTH_DEFINITION.to_owned(),
                calibration: None,
                geometry_rules: GeometryRules::CURRENT.number(),
            };
            let new = NewModelVersion { spec, provenance };
            let created = self
                .state
                .models
                .create_model_version(&ctx.caller, patient, new, request_id.map(|r| r.0))
                .await?;
            version_to_proto(&created.record)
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
            version_to_proto(
                &self
                    .state
                    .models
                    .get_model_version(ctx.caller.clinic, name.patient, name.version)
                    .await?,
            )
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
            version_to_proto(
                &self
                    .state
                    .models
                    .latest_model_version(ctx.caller.clinic, patient, side)
                    .await?,
            )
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
                .models
                .list_model_versions(ctx.caller.clinic, patient, side, before, limit + 1)
                .await?;
            let (rows, next_page_token) = split_page(rows, limit, |last| {
                self.state.tokens.encode(&scope, &last.version.to_string())
            });
            Ok(proto::ListModelVersionsResponse {
                versions: rows.iter().map(version_to_proto).collect::<ApiResult<_>>()?,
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
            let loaded = load_version(&self.state, ctx.caller.clinic, version).await?;
            let robot = format!("handmodel_{}_v{}", version.patient, version.version);
            Ok(proto::ExportUrdfResponse {
                urdf: crate::kinematics::urdf::export_urdf(&loaded.model, modality, &robot),
            })
        })
        .await
    }
}

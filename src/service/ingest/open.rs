//! A stored session as a use case opens it: its record and the model version it records with.

use std::sync::Arc;

use crate::domain::{ClinicId, ModelVersionName, SessionName};
use crate::kinematics::Modality;
use crate::service::ServiceResult;
use crate::service::model_cache::LoadedModel;
use crate::service::models::ModelService;
use crate::sessions::samples::SampleLayout;
use crate::store::{SessionRecord, SessionRepository};

/// The stored session a request names, with its model.
pub struct OpenSession {
    pub name: SessionName,
    pub record: SessionRecord,
    pub loaded: Arc<LoadedModel>,
    pub modality: Modality,
    pub layout: SampleLayout,
}

impl OpenSession {
    /// Reads the clinic's session and loads its model version (through the model cache).
    pub async fn read(
        sessions: &dyn SessionRepository,
        models: &ModelService,
        clinic: ClinicId,
        name: SessionName,
    ) -> ServiceResult<OpenSession> {
        let record = sessions.get_session(clinic, name.patient, name.session).await?;
        let loaded = models
            .load(
                clinic,
                ModelVersionName {
                    patient: name.patient,
                    version: record.model_version,
                },
            )
            .await?;
        let modality = record.modality;
        let layout = record.layout.clone();
        Ok(OpenSession {
            name,
            record,
            loaded,
            modality,
            layout,
        })
    }
}

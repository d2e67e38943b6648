//! The patient use cases: create (idempotent by request id), get, list, update under an etag,
//! delete. A delete also drops the patient's built models and session metrics from this
//! process's caches, so nothing of the patient is served after the delete returns.

use super::error::ServiceResult;
use super::models::ModelService;
use super::progress::MetricsCache;
use crate::domain::{Caller, ClinicId, PatientId, RequestId};
use crate::store::{Created, NewPatient, PatientCursor, PatientPatch, PatientRecord, PatientRepository};

/// The patient use cases over the patient store and the caches a delete must empty.
pub struct Patients<'a> {
    store: &'a dyn PatientRepository,
    models: &'a ModelService,
    metrics: &'a MetricsCache,
}

impl<'a> Patients<'a> {
    pub fn new(store: &'a dyn PatientRepository, models: &'a ModelService, metrics: &'a MetricsCache) -> Self {
        Patients { store, models, metrics }
    }

    /// CreatePatient; a repeated `request_id` answers the first call's patient.
    pub async fn create(
        &self,
        caller: &Caller,
        new: NewPatient,
        request_id: Option<RequestId>,
    ) -> ServiceResult<Created<PatientRecord>> {
        Ok(self.store.create_patient(caller, new, request_id).await?)
    }

    pub async fn get(&self, clinic: ClinicId, id: PatientId) -> ServiceResult<PatientRecord> {
        Ok(self.store.get_patient(clinic, id).await?)
    }

    /// The clinic's patients after `after` in creation order, at most `limit`.
    pub async fn list(
        &self,
        clinic: ClinicId,
        after: Option<PatientCursor>,
        limit: u32,
    ) -> ServiceResult<Vec<PatientRecord>> {
        Ok(self.store.list_patients(clinic, after, limit).await?)
    }

    /// UpdatePatient: applies `patch` when `expected_revision` is the current one.
    pub async fn update(
        &self,
        caller: &Caller,
        id: PatientId,
        expected_revision: u64,
        patch: PatientPatch,
    ) -> ServiceResult<PatientRecord> {
        Ok(self.store.update_patient(caller, id, expected_revision, patch).await?)
    }

    /// DeletePatient: the patient and everything of theirs, then this process's cached builds
    /// and metrics of the patient.
    pub async fn delete(&self, caller: &Caller, id: PatientId, expected_revision: Option<u64>) -> ServiceResult<()> {
        self.store.delete_patient(caller, id, expected_revision).await?;
        self.models.forget_patient(id);
        self.metrics.forget_patient(id);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::ModelVersionName;
    use crate::kinematics::Side;
    use crate::service::ServiceError;
    use crate::service::models::Change;
    use crate::service::test_support::{fresh_store, new_clinic, spec_185};
    use crate::store::StoreError;

    fn new_patient(reference: &str) -> NewPatient {
        NewPatient {
            clinic_reference: reference.to_owned(),
            dominant_side: Some(Side::Right),
            affected_hands: None,
        }
    }

    #[tokio::test]
    async fn create_replays_update_checks_the_etag_and_another_clinic_sees_nothing() {
        let (_dir, store) = fresh_store().await;
        let (models, metrics) = (ModelService::new(store.clone(), 16), MetricsCache::default());
        let patients = Patients::new(store.as_ref(), &models, &metrics);
        let caller = new_clinic(&store, "North").await;
        let stranger = new_clinic(&store, "South").await;
        let request = Some(RequestId::from_uuid(uuid::Uuid::from_u128(5)));
        let first = patients
            .create(&caller, new_patient("P-1"), request)
            .await
            .expect("created");
        let again = patients
            .create(&caller, new_patient("P-1"), request)
            .await
            .expect("replayed");
        assert!(again.replayed);
        assert_eq!(first.record.id, again.record.id);
        let id = first.record.id;
        let listed = patients.list(caller.clinic, None, 10).await.expect("listed");
        assert_eq!(listed.len(), 1);
        let patch = PatientPatch {
            clinic_reference: Some("P-2".to_owned()),
            ..PatientPatch::default()
        };
        let updated = patients
            .update(&caller, id, first.record.revision, patch.clone())
            .await
            .expect("updated");
        assert_eq!(updated.clinic_reference, "P-2");
        let stale = patients.update(&caller, id, first.record.revision, patch).await;
        assert!(
            matches!(stale, Err(ServiceError::Store(StoreError::EtagMismatch { .. }))),
            "{stale:?}"
        );
        let hidden = patients.get(stranger.clinic, id).await;
        assert!(
            matches!(hidden, Err(ServiceError::Store(StoreError::PatientNotFound(p))) if p == id),
            "{hidden:?}"
        );
        assert!(
            patients
                .list(stranger.clinic, None, 10)
                .await
                .expect("listed")
                .is_empty()
        );
        let refused = patients.delete(&stranger, id, None).await;
        assert!(
            matches!(refused, Err(ServiceError::Store(StoreError::PatientNotFound(_)))),
            "{refused:?}"
        );
        assert_eq!(patients.get(caller.clinic, id).await.expect("still there").id, id);
    }

    #[tokio::test]
    async fn a_delete_empties_the_caches_of_the_patient() {
        let (_dir, store) = fresh_store().await;
        let (models, metrics) = (ModelService::new(store.clone(), 16), MetricsCache::default());
        let patients = Patients::new(store.as_ref(), &models, &metrics);
        let caller = new_clinic(&store, "North").await;
        let id = patients
            .create(&caller, new_patient("P-1"), None)
            .await
            .expect("created")
            .record
            .id;
        let version = models
            .create(&caller, id, spec_185(Side::Right), Change::default(), None)
            .await
            .expect("model")
            .version;
        let name = ModelVersionName { patient: id, version };
        models.load(caller.clinic, name).await.expect("cached");
        assert_eq!(models.cache().len(), 1);
        patients.delete(&caller, id, None).await.expect("deleted");
        assert!(models.cache().is_empty());
        let gone = models.load(caller.clinic, name).await;
        assert!(
            matches!(gone, Err(ServiceError::Store(StoreError::PatientNotFound(_)))),
            "{gone:?}"
        );
    }
}

//! The model use cases: create a version (idempotent by request_id), read and list versions,
//! load a version through the model cache (the `HandModel` is built once per cache miss) and
//! resolve a model reference (a version, or the latest of a side).

use std::sync::Arc;

use super::clock::now_micros;
use super::error::{ServiceError, ServiceResult};
use super::model_cache::{LoadedModel, ModelCache};
use crate::calibration::scaling::{build_model, build_model_with_rules, coefficients_source};
use crate::domain::{
    CalibrationRecord, Caller, ClinicId, HAND_LENGTH_DEFINITION, ModelSpec, ModelVersionName, PatientId, Provenance,
    RequestId, SegmentLength,
};
use crate::kinematics::{GeometryRules, Side};
use crate::store::{Created, ModelRepository, ModelVersionRecord, NewModelVersion};

/// A stored model a request names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelRef {
    /// One version of a patient.
    Version(ModelVersionName),
    /// The patient's newest version of one side.
    Latest { patient: PatientId, side: Side },
}

/// What a new version records of who made it and why (free text, bounded by the caller).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Change {
    pub changed_by: String,
    pub reason: String,
}

/// The model use cases over the model repository and the cache of built versions.
pub struct ModelService {
    repo: Arc<dyn ModelRepository>,
    cache: ModelCache,
    /// Whether a cache hit is checked against the store before it is served: on a store shared
    /// by replicas, another replica may have deleted the patient (its notification evicts the
    /// entry here too, but only some time after the delete returned).
    check_hits: bool,
}

/// The field of a create request that holds the spec: a spec that does not build is refused
/// with the failing field named within it.
const SPEC_FIELD: &str = "spec.";

impl ModelService {
    /// `cache_capacity` built versions are kept (`--model-cache`).
    pub fn new(repo: Arc<dyn ModelRepository>, cache_capacity: usize) -> ModelService {
        ModelService {
            repo,
            cache: ModelCache::new(cache_capacity),
            check_hits: false,
        }
    }

    /// Checks every cache hit against the store ([`ModelRepository::check_model_version`])
    /// before serving it: for a store that other replicas write.
    pub fn checking_cache_hits(mut self) -> ModelService {
        self.check_hits = true;
        self
    }

    /// The cache of built versions.
    pub fn cache(&self) -> &ModelCache {
        &self.cache
    }

    /// Drops a deleted patient's built versions (after the deletion committed).
    pub fn forget_patient(&self, patient: PatientId) {
        self.cache.forget_patient(patient);
    }

    /// Drops every built version (deletions may have gone unheard).
    pub fn forget_all(&self) {
        self.cache.forget_all();
    }

    /// Stores the patient's next version of a validated spec, built by the current geometry
    /// rules, with its provenance. A retry with the same `request_id` answers the first call's
    /// version.
    pub async fn create(
        &self,
        caller: &Caller,
        patient: PatientId,
        spec: ModelSpec,
        change: Change,
        request_id: Option<RequestId>,
    ) -> ServiceResult<ModelVersionRecord> {
        let (_, segments) = build_model(&spec).map_err(|e| e.within(SPEC_FIELD))?;
        let provenance = provenance(&spec, segments, GeometryRules::CURRENT, change, None);
        let new = NewModelVersion { spec, provenance };
        Ok(self.create_version(caller, patient, new, request_id).await?.record)
    }

    /// Stores a version made elsewhere (a calibration), idempotent by `request_id`: `replayed`
    /// tells a retry's answer from a new version.
    pub async fn create_version(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewModelVersion,
        request_id: Option<RequestId>,
    ) -> ServiceResult<Created<ModelVersionRecord>> {
        Ok(self.repo.create_model_version(caller, patient, new, request_id).await?)
    }

    /// The version a create with `request_id` stored for the patient, if one did.
    pub async fn version_of_request(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        request_id: RequestId,
    ) -> ServiceResult<Option<ModelVersionRecord>> {
        Ok(self.repo.model_version_of_request(clinic, patient, request_id).await?)
    }

    pub async fn get(&self, clinic: ClinicId, name: ModelVersionName) -> ServiceResult<ModelVersionRecord> {
        Ok(self.repo.get_model_version(clinic, name.patient, name.version).await?)
    }

    /// The patient's newest version of `side`.
    pub async fn latest(&self, clinic: ClinicId, patient: PatientId, side: Side) -> ServiceResult<ModelVersionRecord> {
        Ok(self.repo.latest_model_version(clinic, patient, side).await?)
    }

    /// The number of the patient's newest version of `side`, without reading it.
    pub async fn latest_number(&self, clinic: ClinicId, patient: PatientId, side: Side) -> ServiceResult<u32> {
        Ok(self.repo.latest_model_version_number(clinic, patient, side).await?)
    }

    /// Versions below `before` (newest first), optionally of one side, at most `limit`.
    pub async fn list(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        side: Option<Side>,
        before: Option<u32>,
        limit: u32,
    ) -> ServiceResult<Vec<ModelVersionRecord>> {
        Ok(self
            .repo
            .list_model_versions(clinic, patient, side, before, limit)
            .await?)
    }

    /// A stored version's model of the clinic's patient: from the cache, else from the store
    /// (then cached). Another clinic's cached model is not served: the store then answers
    /// NOT_FOUND.
    pub async fn load(&self, clinic: ClinicId, name: ModelVersionName) -> ServiceResult<Arc<LoadedModel>> {
        if let Some(m) = self.cache.get(name.patient, name.version)
            && m.clinic == clinic
        {
            self.check_hit(clinic, name).await?;
            return Ok(m);
        }
        let read_at = self.cache.generation();
        let record = self.repo.get_model_version(clinic, name.patient, name.version).await?;
        let loaded = load_record(clinic, record)?;
        self.cache.insert(read_at, loaded.clone());
        Ok(loaded)
    }

    /// The model a reference names, and the version it resolved to (for `Latest`: the caller
    /// did not name it).
    pub async fn resolve(&self, clinic: ClinicId, r: ModelRef) -> ServiceResult<(Arc<LoadedModel>, ModelVersionName)> {
        match r {
            ModelRef::Version(name) => Ok((self.load(clinic, name).await?, name)),
            ModelRef::Latest { patient, side } => {
                let version = self.repo.latest_model_version_number(clinic, patient, side).await?;
                let name = ModelVersionName { patient, version };
                // The store answered for this clinic, so the cached build of that version is its
                // own; a cache miss reads and builds the version once (versions are immutable).
                // (That answer also checked the patient still exists: no `check_hit` here.)
                let loaded = match self.cache.get(patient, version) {
                    Some(m) => m,
                    None => self.load(clinic, name).await?,
                };
                Ok((loaded, name))
            }
        }
    }
}

impl ModelService {
    /// With [`checking_cache_hits`](Self::checking_cache_hits): the store's answer that the
    /// cached version is still there; a deleted patient's entries go and the error is returned.
    async fn check_hit(&self, clinic: ClinicId, name: ModelVersionName) -> ServiceResult<()> {
        if !self.check_hits {
            return Ok(());
        }
        match self.repo.check_model_version(clinic, name.patient, name.version).await {
            Ok(()) => Ok(()),
            Err(e) => {
                if matches!(e, crate::store::StoreError::PatientNotFound(_)) {
                    self.cache.forget_patient(name.patient);
                }
                Err(e.into())
            }
        }
    }
}

/// A model built from a spec sent with the request (not stored, not cached). A spec that does
/// not build is a field error named within the spec (the caller prefixes its field).
pub fn inline_model(clinic: ClinicId, spec: ModelSpec) -> Result<Arc<LoadedModel>, crate::domain::FieldError> {
    let (model, _) = build_model(&spec)?;
    Ok(Arc::new(LoadedModel {
        clinic,
        patient: PatientId::from_uuid(uuid::Uuid::nil()),
        version: 0,
        spec,
        model,
    }))
}

/// The provenance of a new version of `spec`, made now: built by `rules` into `segments`, and
/// for a calibration the identification behind it.
pub fn provenance(
    spec: &ModelSpec,
    segments: Vec<SegmentLength>,
    rules: GeometryRules,
    change: Change,
    calibration: Option<CalibrationRecord>,
) -> Provenance {
    Provenance {
        scaling_method: spec.scaling_method,
        coefficients: coefficients_source(spec.scaling_method).to_owned(),
        segments,
        changed_by: change.changed_by,
        reason: change.reason,
        created_at: now_micros(),
        hand_length_definition: HAND_LENGTH_DEFINITION.to_owned(),
        calibration,
        geometry_rules: rules.number(),
    }
}

/// The geometry rules a stored version was built with (its provenance records them).
pub fn recorded_rules(p: &Provenance) -> ServiceResult<GeometryRules> {
    GeometryRules::from_number(p.geometry_rules).ok_or_else(|| {
        ServiceError::CorruptModel(format!(
            "geometry rules {} are unknown to this server (a newer one stored the version)",
            p.geometry_rules
        ))
    })
}

/// Builds a stored version by the geometry rules it was made with (versions are immutable, so
/// their geometry never changes and a cached build stays right).
fn load_record(clinic: ClinicId, r: ModelVersionRecord) -> ServiceResult<Arc<LoadedModel>> {
    let ModelVersionRecord {
        patient_id,
        version,
        spec,
        provenance,
        ..
    } = r;
    let (model, _) = build_model_with_rules(&spec, recorded_rules(&provenance)?)
        .map_err(|e| ServiceError::CorruptModel(e.to_string()))?;
    Ok(Arc::new(LoadedModel {
        clinic,
        patient: patient_id,
        version,
        spec,
        model,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{AffectedHands, HandLength};
    use crate::service::test_support::{fresh_store, new_clinic, new_patient};
    use crate::store::StoreError;

    struct Fixture {
        _dir: tempfile::TempDir,
        service: ModelService,
        caller: Caller,
        patient: PatientId,
    }

    /// A service over a fresh SQLite store in a temp dir, with one clinic and one patient.
    async fn fixture() -> Fixture {
        let (dir, store) = fresh_store().await;
        let caller = new_clinic(&store, "North").await;
        let patient = new_patient(&store, &caller, Some(Side::Right), Some(AffectedHands::Left)).await;
        Fixture {
            _dir: dir,
            service: ModelService::new(store, 16),
            caller,
            patient,
        }
    }

    /// Creates a right-hand version of the fixture's patient and names it.
    async fn created_right_version(f: &Fixture) -> ModelVersionName {
        let created = f
            .service
            .create(&f.caller, f.patient, spec(Side::Right, 0.18), change("v"), None)
            .await
            .expect("created");
        ModelVersionName {
            patient: f.patient,
            version: created.version,
        }
    }

    fn spec(side: Side, hand_length_m: f64) -> ModelSpec {
        ModelSpec::from_hand_length(
            side,
            HandLength::parse("hand_length_m", hand_length_m).expect("a valid hand length"),
        )
    }

    fn change(reason: &str) -> Change {
        Change {
            changed_by: "therapist".to_owned(),
            reason: reason.to_owned(),
        }
    }

    #[tokio::test]
    async fn create_numbers_versions_and_records_provenance() {
        let f = fixture().await;
        let first = f
            .service
            .create(&f.caller, f.patient, spec(Side::Right, 0.18), change("first"), None)
            .await
            .expect("created");
        let second = f
            .service
            .create(&f.caller, f.patient, spec(Side::Right, 0.19), change("second"), None)
            .await
            .expect("created");
        assert_eq!((first.version, second.version), (1, 2));
        assert_eq!(second.side, Side::Right);
        assert_eq!(second.provenance.reason, "second");
        assert_eq!(second.provenance.changed_by, "therapist");
        assert_eq!(second.provenance.geometry_rules, GeometryRules::CURRENT.number());
        assert!(!second.provenance.segments.is_empty());
        let name = ModelVersionName {
            patient: f.patient,
            version: 1,
        };
        let read = f.service.get(f.caller.clinic, name).await.expect("read");
        assert_eq!(read.provenance.reason, "first");
        let listed = f
            .service
            .list(f.caller.clinic, f.patient, Some(Side::Right), None, 10)
            .await
            .expect("listed");
        assert_eq!(listed.iter().map(|r| r.version).collect::<Vec<_>>(), vec![2, 1]);
    }

    #[tokio::test]
    async fn a_replay_with_the_same_request_id_answers_the_first_version() {
        let f = fixture().await;
        let id = Some(RequestId::from_uuid(uuid::Uuid::from_u128(42)));
        let first = f
            .service
            .create(&f.caller, f.patient, spec(Side::Left, 0.18), change("once"), id)
            .await
            .expect("created");
        let again = f
            .service
            .create(&f.caller, f.patient, spec(Side::Left, 0.18), change("once"), id)
            .await
            .expect("replayed");
        assert_eq!(again, first);
        let all = f
            .service
            .list(f.caller.clinic, f.patient, None, None, 10)
            .await
            .expect("listed");
        assert_eq!(all.len(), 1);
        let found = f
            .service
            .version_of_request(
                f.caller.clinic,
                f.patient,
                RequestId::from_uuid(uuid::Uuid::from_u128(42)),
            )
            .await
            .expect("looked up");
        assert_eq!(found, Some(first));
    }

    #[tokio::test]
    async fn resolve_latest_takes_the_newest_version_of_the_side() {
        let f = fixture().await;
        for (side, length) in [(Side::Right, 0.18), (Side::Left, 0.17), (Side::Right, 0.2)] {
            f.service
                .create(&f.caller, f.patient, spec(side, length), change("v"), None)
                .await
                .expect("created");
        }
        let clinic = f.caller.clinic;
        let latest = |side| ModelRef::Latest {
            patient: f.patient,
            side,
        };
        let (right, name) = f.service.resolve(clinic, latest(Side::Right)).await.expect("right");
        assert_eq!(name.version, 3);
        assert_eq!((right.version, right.model.side()), (3, Side::Right));
        let (left, name) = f.service.resolve(clinic, latest(Side::Left)).await.expect("left");
        assert_eq!((name.version, left.version, left.model.side()), (2, 2, Side::Left));
        assert_eq!(
            f.service
                .latest_number(clinic, f.patient, Side::Right)
                .await
                .expect("n"),
            3
        );
    }

    #[tokio::test]
    async fn a_cache_hit_serves_the_model_built_on_the_miss() {
        let f = fixture().await;
        let name = created_right_version(&f).await;
        let clinic = f.caller.clinic;
        assert!(f.service.cache().is_empty());
        let first = f.service.load(clinic, name).await.expect("built on the miss");
        assert_eq!(f.service.cache().len(), 1);
        // Every later load of the version, by name or as the latest, is that one build.
        let again = f.service.load(clinic, name).await.expect("a hit");
        let (resolved, _) = f
            .service
            .resolve(
                clinic,
                ModelRef::Latest {
                    patient: f.patient,
                    side: Side::Right,
                },
            )
            .await
            .expect("a hit");
        assert!(Arc::ptr_eq(&first, &again));
        assert!(Arc::ptr_eq(&first, &resolved));
        assert_eq!(f.service.cache().len(), 1);
        // A deleted patient's builds go.
        f.service.forget_patient(f.patient);
        assert!(f.service.cache().is_empty());
    }

    #[tokio::test]
    async fn another_clinics_cached_model_is_not_served() {
        let f = fixture().await;
        let name = created_right_version(&f).await;
        f.service.load(f.caller.clinic, name).await.expect("cached");
        let other = ClinicId::from_uuid(uuid::Uuid::from_u128(99));
        let e = f.service.load(other, name).await.expect_err("not this clinic's");
        assert!(
            matches!(e, ServiceError::Store(StoreError::PatientNotFound(p)) if p == f.patient),
            "{e:?}"
        );
    }
}

//! Loaded models of stored versions. Versions are immutable, so an entry never goes stale; it
//! only goes when its patient is deleted (and a load that raced the deletion is not cached:
//! `bounded_cache`). Readers take a shared lock for a map lookup and then work on the `Arc`
//! without any lock.

use std::sync::Arc;

use crate::domain::{ClinicId, ModelSpec, PatientId};
use crate::kinematics::HandModel;
use crate::service::bounded_cache::{BoundedCache, ReadAt};

/// A stored version, built.
#[derive(Debug)]
pub struct LoadedModel {
    /// The clinic that owns the patient: a cached model is served to that clinic only.
    pub clinic: ClinicId,
    pub patient: PatientId,
    pub version: u32,
    pub spec: ModelSpec,
    pub model: HandModel,
}

pub struct ModelCache {
    entries: BoundedCache<(PatientId, u32), Arc<LoadedModel>>,
}

impl ModelCache {
    pub fn new(capacity: usize) -> ModelCache {
        ModelCache {
            entries: BoundedCache::new(capacity),
        }
    }

    pub fn get(&self, patient: PatientId, version: u32) -> Option<Arc<LoadedModel>> {
        self.entries.get(&(patient, version))
    }

    /// Taken before the store read whose model goes to [`insert`](Self::insert).
    pub fn generation(&self) -> ReadAt {
        self.entries.generation()
    }

    /// Caches a model read at `read_at`, unless a patient was deleted since (it may be this
    /// model's: a deleted patient's model must not go on answering kinematics).
    pub fn insert(&self, read_at: ReadAt, loaded: Arc<LoadedModel>) {
        self.entries.insert(read_at, (loaded.patient, loaded.version), loaded);
    }

    pub fn forget_patient(&self, patient: PatientId) {
        self.entries.forget(|(p, _)| *p == patient);
    }

    /// Drops everything (after deletions may have gone unheard: see `startup`'s listener).
    pub fn forget_all(&self) {
        self.entries.forget(|_| true);
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

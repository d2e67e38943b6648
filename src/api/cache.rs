//! Loaded models of stored versions. Versions are immutable, so an entry never goes stale; it
//! only goes when its patient is deleted. Readers take a shared lock for a map lookup and then
//! work on the `Arc` without any lock.

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use crate::domain::{ClinicId, ModelSpec, PatientId};
use crate::kinematics::HandModel;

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
    entries: RwLock<HashMap<(PatientId, u32), Arc<LoadedModel>>>,
    capacity: usize,
}

impl ModelCache {
    pub fn new(capacity: usize) -> ModelCache {
        ModelCache {
            entries: RwLock::new(HashMap::new()),
            capacity: capacity.max(1),
        }
    }

    pub fn get(&self, patient: PatientId, version: u32) -> Option<Arc<LoadedModel>> {
        self.entries.read().ok()?.get(&(patient, version)).cloned()
    }

    pub fn insert(&self, loaded: Arc<LoadedModel>) {
        if let Ok(mut map) = self.entries.write() {
            // A full cache starts over: simple, bounded, and refilled from the store on demand.
            if map.len() >= self.capacity {
                map.clear();
            }
            map.insert((loaded.patient, loaded.version), loaded);
        }
    }

    pub fn forget_patient(&self, patient: PatientId) {
        if let Ok(mut map) = self.entries.write() {
            map.retain(|(p, _), _| *p != patient);
        }
    }

    pub fn len(&self) -> usize {
        self.entries.read().map(|m| m.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

//! Parsed metrics of closed sessions. A closed session's metrics never change, so each stored
//! JSON is parsed once rather than on every progress query. The store still lists the sessions
//! (and applies the clinic and patient scope) on every query, so the cache is only ever asked for
//! sessions the caller may see. Deleting a patient or a session drops its entries here too:
//! nothing of a deleted patient or session stays in memory.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};

use uuid::Uuid;

use crate::domain::PatientId;
use crate::sessions::SessionMetrics;
use crate::store::Micros;

/// A closed session: its patient, id and close time.
pub type MetricsKey = (PatientId, Uuid, Micros);

/// `M` is the parsed metrics (generic only so that the tests need no real session).
pub struct MetricsCache<M = SessionMetrics> {
    entries: Mutex<HashMap<MetricsKey, Arc<M>>>,
    capacity: usize,
}

impl<M> MetricsCache<M> {
    /// Keeps at most `capacity` sessions (a few KB each); a full cache starts over.
    pub fn new(capacity: usize) -> MetricsCache<M> {
        MetricsCache {
            entries: Mutex::new(HashMap::new()),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<MetricsKey, Arc<M>>> {
        // The map holds no invariant a panic elsewhere could break.
        self.entries.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// The metrics of every session asked for, in order, or `None` when one is missing.
    pub fn get_all(&self, keys: impl IntoIterator<Item = MetricsKey>) -> Option<Vec<Arc<M>>> {
        let map = self.lock();
        keys.into_iter().map(|k| map.get(&k).cloned()).collect()
    }

    pub fn insert(&self, key: MetricsKey, metrics: Arc<M>) {
        let mut map = self.lock();
        if map.len() >= self.capacity {
            map.clear();
        }
        map.insert(key, metrics);
    }

    pub fn forget_patient(&self, patient: PatientId) {
        self.lock().retain(|(p, _, _), _| *p != patient);
    }

    pub fn forget_session(&self, patient: PatientId, session: Uuid) {
        self.lock().retain(|(p, s, _), _| (*p, *s) != (patient, session));
    }

    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Sessions kept by default.
pub const DEFAULT_METRICS_CACHE_SESSIONS: usize = 4096;

impl Default for MetricsCache {
    fn default() -> MetricsCache {
        MetricsCache::new(DEFAULT_METRICS_CACHE_SESSIONS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics() -> Arc<u32> {
        Arc::new(7)
    }

    #[test]
    fn a_query_is_served_only_when_every_session_is_cached() {
        let cache = MetricsCache::<u32>::new(10);
        let p = PatientId(Uuid::new_v4());
        let (a, b) = (Uuid::new_v4(), Uuid::new_v4());
        cache.insert((p, a, 1), metrics());
        assert_eq!(cache.get_all([(p, a, 1)]).map(|v| v.len()), Some(1));
        assert!(cache.get_all([(p, a, 1), (p, b, 2)]).is_none());
        // A different close time is a different session state.
        assert!(cache.get_all([(p, a, 2)]).is_none());
    }

    #[test]
    fn deleting_a_patient_drops_only_their_sessions() {
        let cache = MetricsCache::<u32>::new(10);
        let (p, other) = (PatientId(Uuid::new_v4()), PatientId(Uuid::new_v4()));
        let (s1, s2, s3) = (Uuid::new_v4(), Uuid::new_v4(), Uuid::new_v4());
        cache.insert((p, s1, 1), metrics());
        cache.insert((p, s2, 1), metrics());
        cache.insert((other, s3, 1), metrics());
        cache.forget_patient(p);
        assert_eq!(cache.len(), 1);
        assert!(cache.get_all([(p, s1, 1)]).is_none());
        assert!(cache.get_all([(other, s3, 1)]).is_some());
    }

    #[test]
    fn deleting_a_session_drops_only_that_session() {
        let cache = MetricsCache::<u32>::new(10);
        let p = PatientId(Uuid::new_v4());
        let (s1, s2) = (Uuid::new_v4(), Uuid::new_v4());
        cache.insert((p, s1, 1), metrics());
        cache.insert((p, s2, 1), metrics());
        cache.forget_session(p, s1);
        assert_eq!(cache.len(), 1);
        assert!(cache.get_all([(p, s1, 1)]).is_none());
        assert!(cache.get_all([(p, s2, 1)]).is_some());
    }

    #[test]
    fn a_full_cache_starts_over() {
        let cache = MetricsCache::<u32>::new(2);
        let p = PatientId(Uuid::new_v4());
        for i in 0..3 {
            cache.insert((p, Uuid::new_v4(), i), metrics());
        }
        assert_eq!(cache.len(), 1);
    }
}

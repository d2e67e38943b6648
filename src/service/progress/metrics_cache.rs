//! Parsed metrics of closed sessions. A closed session's metrics never change, so each stored
//! JSON is parsed once rather than on every progress query. The store still lists the sessions
//! (and applies the clinic and patient scope) on every query, so the cache is only ever asked for
//! sessions the caller may see. Deleting a patient or a session drops its entries here too:
//! nothing of a deleted patient or session stays in memory.

use std::sync::Arc;

use crate::domain::{PatientId, SessionId};
use crate::progress::SessionMetrics;
use crate::service::bounded_cache::{BoundedCache, ReadAt};
use crate::store::Micros;

/// A closed session: its patient, id and close time.
pub type MetricsKey = (PatientId, SessionId, Micros);

/// `M` is the parsed metrics (generic only so that the tests need no real session).
pub struct MetricsCache<M = SessionMetrics> {
    entries: BoundedCache<MetricsKey, Arc<M>>,
}

impl<M> MetricsCache<M> {
    /// Keeps at most `capacity` sessions (a few KB each); a full cache starts over.
    pub fn new(capacity: usize) -> MetricsCache<M> {
        MetricsCache {
            entries: BoundedCache::new(capacity),
        }
    }

    /// The metrics of every session asked for, in order, or `None` when one is missing.
    pub fn get_all(&self, keys: impl IntoIterator<Item = MetricsKey>) -> Option<Vec<Arc<M>>> {
        self.entries.get_all(keys)
    }

    /// Taken before the store is read for metrics to [`insert`](Self::insert).
    pub fn generation(&self) -> ReadAt {
        self.entries.generation()
    }

    /// Caches metrics read at `read_at`, unless a patient or session was forgotten since.
    pub fn insert(&self, read_at: ReadAt, key: MetricsKey, metrics: Arc<M>) {
        self.entries.insert(read_at, key, metrics);
    }

    pub fn forget_patient(&self, patient: PatientId) {
        self.entries.forget(|(p, _, _)| *p == patient);
    }

    pub fn forget_session(&self, patient: PatientId, session: SessionId) {
        self.entries.forget(|(p, s, _)| (*p, *s) == (patient, session));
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
        let p = PatientId::new_random();
        let (a, b) = (SessionId::new_random(), SessionId::new_random());
        cache.insert(cache.generation(), (p, a, 1), metrics());
        assert_eq!(cache.get_all([(p, a, 1)]).map(|v| v.len()), Some(1));
        assert!(cache.get_all([(p, a, 1), (p, b, 2)]).is_none());
        // A different close time is a different session state.
        assert!(cache.get_all([(p, a, 2)]).is_none());
    }

    #[test]
    fn deleting_a_patient_drops_only_their_sessions() {
        let cache = MetricsCache::<u32>::new(10);
        let (p, other) = (PatientId::new_random(), PatientId::new_random());
        let (s1, s2, s3) = (
            SessionId::new_random(),
            SessionId::new_random(),
            SessionId::new_random(),
        );
        cache.insert(cache.generation(), (p, s1, 1), metrics());
        cache.insert(cache.generation(), (p, s2, 1), metrics());
        cache.insert(cache.generation(), (other, s3, 1), metrics());
        cache.forget_patient(p);
        assert_eq!(cache.len(), 1);
        assert!(cache.get_all([(p, s1, 1)]).is_none());
        assert!(cache.get_all([(other, s3, 1)]).is_some());
    }

    #[test]
    fn deleting_a_session_drops_only_that_session() {
        let cache = MetricsCache::<u32>::new(10);
        let p = PatientId::new_random();
        let (s1, s2) = (SessionId::new_random(), SessionId::new_random());
        cache.insert(cache.generation(), (p, s1, 1), metrics());
        cache.insert(cache.generation(), (p, s2, 1), metrics());
        cache.forget_session(p, s1);
        assert_eq!(cache.len(), 1);
        assert!(cache.get_all([(p, s1, 1)]).is_none());
        assert!(cache.get_all([(p, s2, 1)]).is_some());
    }
}

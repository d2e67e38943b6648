//! The map behind the server's caches of immutable things read from the store (built models,
//! parsed session metrics): bounded, and safe against a deletion racing a fill.
//!
//! The race: a call misses, reads the entry from the store, and a deletion then commits and
//! forgets the patient's entries before the call inserts what it read. That entry would outlive
//! the deletion (and a cached model would even go on answering kinematics). So every forget
//! counts a generation, a filler takes the generation before its store read, and an insert whose
//! read is older than the last forget is dropped (the next miss reads again).

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};

pub struct BoundedCache<K, V> {
    inner: RwLock<Inner<K, V>>,
    capacity: usize,
}

struct Inner<K, V> {
    map: HashMap<K, V>,
    /// Forgets so far.
    generation: u64,
}

/// When a filler read the store: from [`BoundedCache::generation`], for [`BoundedCache::insert`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadAt(u64);

impl<K: Eq + Hash, V: Clone> BoundedCache<K, V> {
    /// At most `capacity` entries; a full cache starts over (simple, bounded, and refilled from
    /// the store on demand).
    pub fn new(capacity: usize) -> BoundedCache<K, V> {
        BoundedCache {
            inner: RwLock::new(Inner {
                map: HashMap::new(),
                generation: 0,
            }),
            capacity: capacity.max(1),
        }
    }

    // The map holds no invariant that a panic elsewhere could break: a poisoned lock is used.
    fn read(&self) -> RwLockReadGuard<'_, Inner<K, V>> {
        self.inner.read().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn write(&self) -> RwLockWriteGuard<'_, Inner<K, V>> {
        self.inner.write().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    pub fn get(&self, key: &K) -> Option<V> {
        self.read().map.get(key).cloned()
    }

    /// Every entry asked for, in order, or `None` when one is missing.
    pub fn get_all(&self, keys: impl IntoIterator<Item = K>) -> Option<Vec<V>> {
        let inner = self.read();
        keys.into_iter().map(|k| inner.map.get(&k).cloned()).collect()
    }

    /// Taken before the store read whose result goes to [`insert`](Self::insert).
    pub fn generation(&self) -> ReadAt {
        ReadAt(self.read().generation)
    }

    /// Caches what was read from the store at `read_at`, unless something was forgotten since
    /// (it may be what was read).
    pub fn insert(&self, read_at: ReadAt, key: K, value: V) {
        let mut inner = self.write();
        if inner.generation != read_at.0 {
            return;
        }
        if inner.map.len() >= self.capacity {
            inner.map.clear();
        }
        inner.map.insert(key, value);
    }

    /// Drops the entries whose key is `gone`, and any fill that read before this.
    pub fn forget(&self, gone: impl Fn(&K) -> bool) {
        let mut inner = self.write();
        inner.generation += 1;
        inner.map.retain(|k, _| !gone(k));
    }

    pub fn len(&self) -> usize {
        self.read().map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fill_that_read_before_a_forget_is_dropped() {
        let cache = BoundedCache::<u32, &str>::new(10);
        // A call reads entry 1 from the store; entry 1 is then deleted and forgotten.
        let read_at = cache.generation();
        cache.forget(|k| *k == 1);
        cache.insert(read_at, 1, "deleted meanwhile");
        assert_eq!(cache.get(&1), None);
        assert!(cache.is_empty());
        // A call that reads after the forget fills as usual.
        cache.insert(cache.generation(), 2, "kept");
        assert_eq!(cache.get(&2), Some("kept"));
    }

    #[test]
    fn forget_drops_only_what_it_names() {
        let cache = BoundedCache::<u32, u32>::new(10);
        for k in 0..4 {
            cache.insert(cache.generation(), k, k * 10);
        }
        cache.forget(|k| k % 2 == 0);
        assert_eq!(cache.get_all([1, 3]), Some(vec![10, 30]));
        assert_eq!(cache.get_all([1, 2]), None);
        assert_eq!(cache.len(), 2);
    }

    #[test]
    fn a_full_cache_starts_over() {
        let cache = BoundedCache::<u32, u32>::new(2);
        for k in 0..3 {
            cache.insert(cache.generation(), k, k);
        }
        assert_eq!(cache.len(), 1);
        assert_eq!(cache.get(&2), Some(2));
    }
}

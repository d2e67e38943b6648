//! Concurrent streaming calls per clinic: a stream holds a slot from its start until its last
//! message is sent (or the client goes away), so one clinic cannot tie up the server's threads.
//! A stream's worker task holds its slot, so a shutdown can wait for the workers too: one
//! whose client has gone may still be committing what it received.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::error::{ApiError, ApiResult};
use crate::domain::ClinicId;

pub struct StreamSlots {
    max_per_clinic: usize,
    open: Mutex<HashMap<ClinicId, usize>>,
    /// Slots held over all clinics (what [`StreamSlots::all_closed`] waits on).
    total: tokio::sync::watch::Sender<usize>,
}

/// An open stream of a clinic; dropping it frees the slot.
pub struct StreamSlot {
    slots: Arc<StreamSlots>,
    clinic: ClinicId,
}

impl StreamSlots {
    pub fn new(max_per_clinic: usize) -> Arc<StreamSlots> {
        Arc::new(StreamSlots {
            max_per_clinic,
            open: Mutex::new(HashMap::new()),
            total: tokio::sync::watch::Sender::new(0),
        })
    }

    /// A slot for one more stream of `clinic`, or RESOURCE_EXHAUSTED when it has the most open.
    pub fn acquire(self: &Arc<Self>, clinic: ClinicId) -> ApiResult<StreamSlot> {
        let mut open = self.open.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let count = open.entry(clinic).or_insert(0);
        if *count >= self.max_per_clinic {
            return Err(ApiError::TooManyStreams {
                max: self.max_per_clinic,
            });
        }
        *count += 1;
        self.total.send_modify(|n| *n += 1);
        Ok(StreamSlot {
            slots: self.clone(),
            clinic,
        })
    }

    /// Streams of `clinic` open now.
    pub fn open(&self, clinic: ClinicId) -> usize {
        let open = self.open.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        open.get(&clinic).copied().unwrap_or(0)
    }

    /// Resolves once no clinic holds a slot.
    pub async fn all_closed(&self) {
        let mut total = self.total.subscribe();
        // The sender lives in `self`, so the channel cannot close while this waits.
        let _ = total.wait_for(|n| *n == 0).await;
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        let mut open = self.slots.open.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(count) = open.get_mut(&self.clinic) {
            *count = count.saturating_sub(1);
            if *count == 0 {
                open.remove(&self.clinic);
            }
            self.slots.total.send_modify(|n| *n = n.saturating_sub(1));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_per_clinic_and_freed_on_drop() {
        let slots = StreamSlots::new(2);
        let (a, b) = (ClinicId(uuid::Uuid::new_v4()), ClinicId(uuid::Uuid::new_v4()));
        let first = slots.acquire(a).expect("1 of 2");
        let _second = slots.acquire(a).expect("2 of 2");
        assert!(matches!(slots.acquire(a), Err(ApiError::TooManyStreams { max: 2 })));
        let _other = slots.acquire(b).expect("another clinic has its own slots");
        drop(first);
        assert_eq!(slots.open(a), 1);
        let _third = slots.acquire(a).expect("a freed slot is reusable");
    }

    #[tokio::test]
    async fn all_closed_waits_for_the_last_slot() {
        use std::time::Duration;
        let slots = StreamSlots::new(4);
        slots.all_closed().await;
        let (a, b) = (ClinicId(uuid::Uuid::new_v4()), ClinicId(uuid::Uuid::new_v4()));
        let first = slots.acquire(a).expect("a");
        let second = slots.acquire(b).expect("b");
        let pending = Duration::from_millis(50);
        assert!(
            tokio::time::timeout(pending, slots.all_closed()).await.is_err(),
            "two slots held"
        );
        drop(first);
        assert!(
            tokio::time::timeout(pending, slots.all_closed()).await.is_err(),
            "one slot held"
        );
        drop(second);
        tokio::time::timeout(Duration::from_secs(5), slots.all_closed())
            .await
            .expect("all_closed resolves once the last slot is dropped");
    }
}

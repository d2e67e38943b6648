//! Concurrent streaming calls per clinic: a stream holds a slot from its start until its last
//! message is sent (or the client goes away), so one clinic cannot tie up the server's threads.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::error::{ApiError, ApiResult};
use crate::domain::ClinicId;

pub struct StreamSlots {
    max_per_clinic: usize,
    open: Mutex<HashMap<ClinicId, usize>>,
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
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        let mut open = self.slots.open.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(count) = open.get_mut(&self.clinic) {
            *count = count.saturating_sub(1);
            if *count == 0 {
                open.remove(&self.clinic);
            }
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
}

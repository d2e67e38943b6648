//! The rule both backends apply to a run of chunks appended to an open session: consecutive
//! seqs from the session's next one, each chunk's first sample after the session's last. Pure,
//! so the SQLite and PostgreSQL stores check a run the same way before they write it.

use super::{NewChunk, StoreError};

/// A session's counters: the next seq, the samples stored, the last sample's time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionCounters {
    pub next_seq: u64,
    pub sample_count: u64,
    pub last_t_s: Option<f64>,
}

/// The counters after `chunks`, or the first chunk that breaks the rule (`SeqGap`,
/// `SampleTimeNotIncreasing`).
pub fn counters_after(start: SessionCounters, chunks: &[NewChunk]) -> Result<SessionCounters, StoreError> {
    let mut c = start;
    for chunk in chunks {
        if chunk.seq != c.next_seq {
            return Err(StoreError::SeqGap {
                expected: c.next_seq,
                got: chunk.seq,
            });
        }
        if let Some(last) = c.last_t_s
            && chunk.first_t_s <= last
        {
            return Err(StoreError::SampleTimeNotIncreasing {
                last_t_s: last,
                first_t_s: chunk.first_t_s,
            });
        }
        c.next_seq += 1;
        c.sample_count += u64::from(chunk.sample_count);
        c.last_t_s = Some(chunk.last_t_s);
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(seq: u64, first_t_s: f64, last_t_s: f64) -> NewChunk {
        NewChunk {
            seq,
            sample_count: 10,
            first_t_s,
            last_t_s,
            data: Vec::new(),
        }
    }

    const START: SessionCounters = SessionCounters {
        next_seq: 2,
        sample_count: 20,
        last_t_s: Some(1.0),
    };

    #[test]
    fn a_consecutive_run_advances_the_counters() {
        let after = counters_after(START, &[chunk(2, 1.1, 1.5), chunk(3, 1.6, 2.0)]).expect("a valid run");
        assert_eq!(
            after,
            SessionCounters {
                next_seq: 4,
                sample_count: 40,
                last_t_s: Some(2.0)
            }
        );
    }

    #[test]
    fn the_first_chunk_that_breaks_the_rule_is_named() {
        let gap = counters_after(START, &[chunk(2, 1.1, 1.5), chunk(4, 1.6, 2.0)]);
        assert!(
            matches!(gap, Err(StoreError::SeqGap { expected: 3, got: 4 })),
            "{gap:?}"
        );
        let time = counters_after(START, &[chunk(2, 1.0, 1.5)]);
        assert!(
            matches!(time, Err(StoreError::SampleTimeNotIncreasing { last_t_s, first_t_s }) if last_t_s == 1.0 && first_t_s == 1.0),
            "{time:?}"
        );
    }
}

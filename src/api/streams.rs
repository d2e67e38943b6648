//! Concurrent streaming calls per clinic: a stream holds a slot from its start until its last
//! message is sent (or the client goes away), so one clinic cannot tie up the server's threads.
//! A stream's worker task holds its slot, so a shutdown can wait for the workers too: one
//! whose client has gone may still be committing what it received.
//!
//! A worker runs after its handler has returned, out of reach of the auth layer's deadline, so it
//! keeps time itself ([`StreamClock`], [`Outbound`]): a client that vanishes without closing its
//! connection (no FIN, no RST) must not hold a slot for ever.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tokio_stream::{Stream, StreamExt};
use tonic::Status;

use super::auth::KeyWatch;
use super::error::{ApiError, ApiResult, IdleSide};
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

/// The limits of a stream's worker: the request's deadline, the idle limit while it waits for
/// the client, and the caller's key, checked again while the stream runs.
#[derive(Debug, Clone)]
pub struct StreamClock {
    /// When the answer is due: the request's deadline, or for a session's sample ingest the
    /// client's own `grpc-timeout` alone (see `RequestContext::client_deadline`).
    pub deadline: Option<Instant>,
    /// Longest wait for the client's next message (`None`: no limit).
    pub idle: Option<Duration>,
    /// The caller's key: checked before each wait and every [`KeyWatch::period`] during one,
    /// so a revoked key ends the stream within the key cache TTL (`None`: not checked).
    pub key: Option<KeyWatch>,
}

/// Where a wait gives up, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cutoff {
    Deadline(Instant),
    Idle {
        at: Instant,
        after: Duration,
        side: IdleSide,
    },
}

impl Cutoff {
    pub fn at(self) -> Instant {
        match self {
            Cutoff::Deadline(at) | Cutoff::Idle { at, .. } => at,
        }
    }

    pub fn error(self) -> ApiError {
        match self {
            Cutoff::Deadline(_) => ApiError::DeadlineExceeded,
            Cutoff::Idle { after, side, .. } => ApiError::StreamIdle {
                idle_timeout: after,
                side,
            },
        }
    }
}

impl StreamClock {
    /// Where a wait on the client that starts at `now` (on `side`: for its next message, or for
    /// room in the answer) gives up: the idle limit from `now` or the deadline, the sooner (the
    /// deadline on a tie, since it is the client's own).
    pub fn read_cutoff(&self, now: Instant, side: IdleSide) -> Option<Cutoff> {
        // An idle limit too long to add to the clock is no limit.
        let idle = self
            .idle
            .and_then(|after| now.checked_add(after).map(|at| Cutoff::Idle { at, after, side }));
        match (self.deadline, idle) {
            (Some(deadline), Some(idle)) if idle.at() < deadline => Some(idle),
            (Some(deadline), _) => Some(Cutoff::Deadline(deadline)),
            (None, idle) => idle,
        }
    }

    /// DEADLINE_EXCEEDED once the deadline has passed.
    pub fn check(&self, now: Instant) -> ApiResult<()> {
        match self.deadline {
            Some(deadline) if now >= deadline => Err(ApiError::DeadlineExceeded),
            _ => Ok(()),
        }
    }

    /// The client's next message (`None` at the end of its stream), or the cutoff's error when
    /// none comes in time, or UNAUTHENTICATED once the caller's key is revoked. Past the
    /// deadline it fails even with a message waiting: a client that always has one ready must
    /// still stop there.
    pub async fn next<S: Stream + Unpin>(&self, inbound: &mut S) -> ApiResult<Option<S::Item>> {
        let now = Instant::now();
        self.check(now)?;
        let cutoff = self.read_cutoff(now, IdleSide::Request);
        self.wait(cutoff, inbound.next()).await
    }

    /// Runs `attempt` to completion, giving up at `cutoff` (its error) and checking the caller's
    /// key before and every [`KeyWatch::period`] during the wait (the attempt is kept across
    /// checks, never restarted).
    async fn wait<Fut: Future>(&self, cutoff: Option<Cutoff>, attempt: Fut) -> ApiResult<Fut::Output> {
        let mut attempt = std::pin::pin!(attempt);
        loop {
            let recheck = match &self.key {
                Some(watch) => {
                    watch.check().await?;
                    Instant::now().checked_add(watch.period())
                }
                None => None,
            };
            let wake = match (cutoff.map(Cutoff::at), recheck) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            let Some(wake) = wake else {
                return Ok(attempt.await);
            };
            match tokio::time::timeout_at(wake.into(), attempt.as_mut()).await {
                Ok(output) => return Ok(output),
                Err(_) => {
                    if let Some(cutoff) = cutoff
                        && Instant::now() >= cutoff.at()
                    {
                        return Err(cutoff.error());
                    }
                }
            }
        }
    }
}

/// The sending side of a streaming answer, owned by the call's worker with the call's slot.
pub struct Outbound<T> {
    // Declared first so that it is dropped first: the slot is free before the client can see the
    // end of the answer (and open its next stream).
    slot: StreamSlot,
    /// The deadline, and the idle limit on waiting for the client to take the next message.
    clock: StreamClock,
    messages: mpsc::Sender<Result<T, Status>>,
    ending: oneshot::Sender<Status>,
}

/// The answer stream of a streaming call: the worker's messages, then the error it ended with,
/// if any.
pub struct Answers<T> {
    messages: mpsc::Receiver<Result<T, Status>>,
    ending: Option<oneshot::Receiver<Status>>,
}

/// An answer whose worker holds `slot`, buffers up to `capacity` messages (how far the worker
/// runs ahead of a client that reads slowly) and stops waiting for room at the clock's deadline,
/// or once the client has taken nothing for its idle limit (a client that is connected but no
/// longer reads must not hold the slot until the deadline).
pub fn answers<T>(slot: StreamSlot, clock: StreamClock, capacity: usize) -> (Outbound<T>, Answers<T>) {
    let (tx, rx) = mpsc::channel(capacity);
    let (end_tx, end_rx) = oneshot::channel();
    let out = Outbound {
        slot,
        clock,
        messages: tx,
        ending: end_tx,
    };
    let answers = Answers {
        messages: rx,
        ending: Some(end_rx),
    };
    (out, answers)
}

impl<T> Outbound<T> {
    /// DEADLINE_EXCEEDED once the request's deadline has passed.
    pub fn check_deadline(&self) -> ApiResult<()> {
        self.clock.check(Instant::now())
    }

    /// The request's deadline, for work that checks it while it computes.
    pub fn deadline(&self) -> Option<Instant> {
        self.clock.deadline
    }

    /// Queues `message`, waiting for room no later than the deadline or the idle limit from now
    /// (a message for which there is room goes out even then): `Ok(false)` when the client has
    /// gone. UNAUTHENTICATED once the caller's key is revoked.
    pub async fn send(&self, message: T) -> ApiResult<bool> {
        let cutoff = self.clock.read_cutoff(Instant::now(), IdleSide::Answer);
        let sent = self.clock.wait(cutoff, self.messages.send(Ok(message))).await?;
        Ok(sent.is_ok())
    }

    /// Ends the answer: the client reads the messages queued, then `result`'s error as the call's
    /// status (OK for `Ok`). Never waits, so the worker ends and frees its slot at once even when
    /// nobody reads any more.
    pub fn finish(self, method: &'static str, result: ApiResult<()>) {
        let Outbound {
            slot, messages, ending, ..
        } = self;
        drop(slot);
        if let Err(e) = result {
            let status = Status::from(e);
            tracing::info!(method, status = ?status.code(), error = %status.message(), "stream ended");
            let _ = ending.send(status);
        }
        drop(messages);
    }
}

impl<T> Stream for Answers<T> {
    type Item = Result<T, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        match this.messages.poll_recv(cx) {
            Poll::Ready(None) => {}
            other @ (Poll::Ready(Some(_)) | Poll::Pending) => return other,
        }
        // Every message is out and the worker has finished: its error, if it sent one, is last.
        let Some(ending) = this.ending.as_mut() else {
            return Poll::Ready(None);
        };
        match Pin::new(ending).poll(cx) {
            Poll::Pending => Poll::Pending,
            Poll::Ready(end) => {
                this.ending = None;
                Poll::Ready(end.ok().map(Err))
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
        let (a, b) = (ClinicId::new_random(), ClinicId::new_random());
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
        let (a, b) = (ClinicId::new_random(), ClinicId::new_random());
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

    #[test]
    fn a_wait_gives_up_at_the_sooner_of_idle_limit_and_deadline() {
        let now = Instant::now();
        let s = Duration::from_secs;
        let clock = |deadline: Option<Instant>, idle: Option<Duration>| StreamClock {
            deadline,
            idle,
            key: None,
        };
        assert_eq!(clock(None, None).read_cutoff(now, IdleSide::Request), None);
        assert_eq!(
            clock(None, Some(s(60))).read_cutoff(now, IdleSide::Request),
            Some(Cutoff::Idle {
                at: now + s(60),
                after: s(60),
                side: IdleSide::Request
            })
        );
        assert_eq!(
            clock(Some(now + s(5)), None).read_cutoff(now, IdleSide::Request),
            Some(Cutoff::Deadline(now + s(5)))
        );
        // The deadline is sooner, or the same instant: the deadline's error.
        assert_eq!(
            clock(Some(now + s(5)), Some(s(60))).read_cutoff(now, IdleSide::Request),
            Some(Cutoff::Deadline(now + s(5)))
        );
        assert_eq!(
            clock(Some(now + s(60)), Some(s(60))).read_cutoff(now, IdleSide::Request),
            Some(Cutoff::Deadline(now + s(60)))
        );
        assert_eq!(
            clock(Some(now + s(300)), Some(s(60))).read_cutoff(now, IdleSide::Request),
            Some(Cutoff::Idle {
                at: now + s(60),
                after: s(60),
                side: IdleSide::Request
            })
        );
        // An idle limit beyond what the clock can hold is no limit (and no panic).
        assert_eq!(
            clock(None, Some(Duration::MAX)).read_cutoff(now, IdleSide::Request),
            None
        );
        assert_eq!(
            clock(Some(now + s(1)), Some(Duration::MAX)).read_cutoff(now, IdleSide::Request),
            Some(Cutoff::Deadline(now + s(1)))
        );
    }

    #[test]
    fn cutoffs_are_their_errors() {
        let now = Instant::now();
        assert!(matches!(Cutoff::Deadline(now).error(), ApiError::DeadlineExceeded));
        let idle = Cutoff::Idle {
            at: now,
            after: Duration::from_secs(7),
            side: IdleSide::Request,
        };
        assert!(
            matches!(idle.error(), ApiError::StreamIdle { idle_timeout, .. } if idle_timeout == Duration::from_secs(7))
        );
        let past = StreamClock {
            deadline: Some(now),
            idle: None,
            key: None,
        };
        assert!(matches!(past.check(now), Err(ApiError::DeadlineExceeded)));
        let future = StreamClock {
            deadline: Some(now + Duration::from_secs(1)),
            idle: None,
            key: None,
        };
        assert!(future.check(now).is_ok());
    }

    #[tokio::test]
    async fn a_silent_client_stream_ends_at_the_idle_limit_and_a_late_one_at_the_deadline() {
        let idle = Duration::from_millis(50);
        let clock = StreamClock {
            deadline: None,
            idle: Some(idle),
            key: None,
        };
        let (tx, rx) = mpsc::channel::<u32>(4);
        let mut inbound = tokio_stream::wrappers::ReceiverStream::new(rx);
        tx.send(1).await.expect("room");
        assert_eq!(clock.next(&mut inbound).await.expect("a message"), Some(1));
        assert!(matches!(
            clock.next(&mut inbound).await,
            Err(ApiError::StreamIdle { idle_timeout, .. }) if idle_timeout == idle
        ));
        // Past the deadline a waiting message is not taken.
        tx.send(2).await.expect("room");
        let late = StreamClock {
            deadline: Some(Instant::now()),
            idle: Some(idle),
            key: None,
        };
        assert!(matches!(late.next(&mut inbound).await, Err(ApiError::DeadlineExceeded)));
        drop(tx);
        assert_eq!(clock.next(&mut inbound).await.expect("the waiting one"), Some(2));
        assert_eq!(clock.next(&mut inbound).await.expect("the end"), None);
    }

    /// The worker's error comes after every queued message, and finishing frees the slot at once
    /// even when nobody reads (a full channel).
    #[tokio::test]
    async fn an_answer_ends_with_the_workers_error_after_its_messages() {
        let slots = StreamSlots::new(1);
        let clinic = ClinicId::new_random();
        let unlimited = StreamClock {
            deadline: None,
            idle: None,
            key: None,
        };
        let (out, mut reader) = answers::<u32>(slots.acquire(clinic).expect("slot"), unlimited.clone(), 1);
        assert!(out.send(1).await.expect("room"));
        let soon = StreamClock {
            deadline: Some(Instant::now() + Duration::from_millis(50)),
            idle: None,
            key: None,
        };
        let (blocked, _unread) = answers::<u32>(StreamSlots::new(1).acquire(clinic).expect("slot"), soon, 1);
        assert!(blocked.send(1).await.expect("room for one"));
        assert!(
            matches!(blocked.send(2).await, Err(ApiError::DeadlineExceeded)),
            "no room until the deadline"
        );
        // A client that takes nothing for the idle limit ends the answer, long before a far deadline.
        let idle = StreamClock {
            deadline: Some(Instant::now() + Duration::from_secs(300)),
            idle: Some(Duration::from_millis(50)),
            key: None,
        };
        let (stalled, _unread) = answers::<u32>(StreamSlots::new(1).acquire(clinic).expect("slot"), idle, 1);
        assert!(stalled.send(1).await.expect("room for one"));
        // StreamIdle, not DeadlineExceeded: the idle limit ended the wait.
        assert!(
            matches!(stalled.send(2).await, Err(ApiError::StreamIdle { idle_timeout, .. }) if idle_timeout == Duration::from_millis(50)),
            "no room within the idle limit"
        );
        out.finish(
            "Test",
            Err(ApiError::StreamIdle {
                idle_timeout: Duration::from_secs(1),
                side: IdleSide::Answer,
            }),
        );
        assert_eq!(slots.open(clinic), 0, "the slot is free before the answer is read");
        assert_eq!(reader.next().await.map(|m| m.ok()), Some(Some(1)));
        let end = reader.next().await.expect("the error").expect_err("an error");
        assert_eq!(end.code(), tonic::Code::DeadlineExceeded);
        let reason = tonic_types::StatusExt::get_error_details(&end)
            .error_info()
            .map(|i| i.reason.clone());
        assert_eq!(reason.as_deref(), Some("STREAM_IDLE_TIMEOUT"));
        assert!(reader.next().await.is_none());

        let (out, mut reader) = answers::<u32>(slots.acquire(clinic).expect("slot"), unlimited.clone(), 1);
        out.finish("Test", Ok(()));
        assert!(reader.next().await.is_none(), "OK: the stream just ends");
        let (out, reader_gone) = answers::<u32>(slots.acquire(clinic).expect("slot"), unlimited.clone(), 1);
        drop(reader_gone);
        assert!(!out.send(1).await.expect("not a timeout"), "the client has gone");
    }
}

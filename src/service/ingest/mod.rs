//! The ingest use case: the chunks of one open session, checked, converted to joint angles and
//! committed, each answered with an [`Ack`] only after the transaction that holds it committed.
//!
//! * Group commit: consecutive new chunks that arrived together are written in one transaction
//!   ([`IngestSession::append`]); a chunk that does not follow them (a resend, a gap, an error)
//!   first has them committed and acknowledged.
//! * Idempotent replay: a resent seq is acknowledged again (`replayed`) when its samples are bit
//!   for bit the stored ones, else refused as a chunk conflict.
//! * IK resume: a fingertip session's converter goes on from the last stored sample (its warm
//!   start) when it did not convert the previous chunk itself (a resumed session, or one another
//!   stream wrote to since).
//!
//! Transport-free: the api's RecordSamples stream converts each message into a [`Chunk`] and each
//! [`Ack`] back; anything else that records a live stream into a session (a tee of a kinematics
//! stream) opens an [`IngestSession`] the same way.

pub mod errors;
pub mod open;

use std::sync::{Arc, Mutex, MutexGuard};

use crate::domain::{Caller, SessionName};
use crate::service::model_cache::LoadedModel;
use crate::service::models::ModelService;
use crate::service::{ServiceError, ServiceResult};
use crate::sessions::chunk::{self, ChunkData};
use crate::sessions::samples::{SampleConverter, SampleKind};
use crate::store::{AppendOutcome, NewChunk, SessionRecord, SessionRepository, StoreError};
use errors::{chunk_conflict, layout_error, sample_error};
use open::OpenSession;

/// Chunks of one stream written in one transaction at most (about 200 KB each at 1,000 samples
/// of 24 angles).
pub const MAX_CHUNKS_PER_COMMIT: usize = 16;

/// One chunk of a session's samples as the client sent it: `t_s` (s, increasing) and `values`
/// (`t_s.len()` samples of the session's sample width, row-major). Checked here against the
/// session (shape, times, seq); the vectors are moved into the conversion, never copied.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    pub seq: u64,
    pub t_s: Vec<f64>,
    pub values: Vec<f64>,
}

/// The answer to one committed (or replayed) chunk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ack {
    pub seq: u64,
    /// A resent chunk, acknowledged again without a write.
    pub replayed: bool,
    /// The session's samples up to and including this chunk.
    pub session_sample_count: u64,
    /// Samples of the chunk outside the anatomical range of motion.
    pub outside_anatomical: u32,
    /// Samples of the chunk outside the patient's safe range.
    pub outside_safe: u32,
    /// The chunk's largest fingertip IK residual (m; 0 for other kinds).
    pub max_ik_residual_m: f64,
}

impl Ack {
    fn new(seq: u64, replayed: bool, session_sample_count: u64, data: Option<&ChunkData>) -> Ack {
        let (mut outside_anatomical, mut outside_safe, mut max_ik_residual_m) = (0, 0, 0.0f64);
        if let Some(d) = data {
            outside_anatomical = d.outside_anatomical.iter().filter(|m| **m != 0).count() as u32;
            outside_safe = d.outside_safe.iter().filter(|m| **m != 0).count() as u32;
            max_ik_residual_m = d.residuals.iter().flatten().copied().fold(0.0, f64::max);
        }
        Ack {
            seq,
            replayed,
            session_sample_count,
            outside_anatomical,
            outside_safe,
            max_ik_residual_m,
        }
    }
}

/// A new chunk, converted and encoded, waiting for its transaction.
struct Prepared {
    seq: u64,
    last_t_s: f64,
    data: ChunkData,
    new: NewChunk,
}

/// What a chunk needs after its checks.
enum Step {
    /// Answered without a write (a resent chunk).
    Ready(Ack),
    Append(Prepared),
}

/// One open session being recorded into, and what it knows of the session's end. Owns what it
/// needs (the repository, the model): it can live in a task of its own.
pub struct IngestSession {
    sessions: Arc<dyn SessionRepository>,
    caller: Caller,
    max_samples_per_chunk: usize,
    open: OpenSession,
    /// Shared with the blocking thread that runs IK / IMU conversions.
    converter: Arc<Mutex<SampleConverter>>,
    /// The chunk whose last sample the converter follows (its IK seed), once it has one.
    converter_follows: Option<u64>,
}

impl IngestSession {
    /// Opens the caller's clinic's session `name` for recording: reads it, loads its model and
    /// builds its sample converter. A closed session opens too (its resent chunks are still
    /// acknowledged; a new one is refused).
    pub async fn open(
        sessions: Arc<dyn SessionRepository>,
        models: &ModelService,
        caller: Caller,
        name: SessionName,
        max_samples_per_chunk: usize,
    ) -> ServiceResult<IngestSession> {
        let open = OpenSession::read(sessions.as_ref(), models, caller.clinic, name).await?;
        let converter = SampleConverter::new(&open.loaded.model, open.modality, &open.layout).map_err(layout_error)?;
        Ok(IngestSession {
            sessions,
            caller,
            max_samples_per_chunk,
            open,
            converter: Arc::new(Mutex::new(converter)),
            converter_follows: None,
        })
    }

    /// The session recorded into.
    pub fn name(&self) -> SessionName {
        self.open.name
    }

    /// Values per sample of this session.
    pub fn sample_width(&self) -> u32 {
        self.open.record.sample_width
    }

    /// What this handle knows of the stored session (its seq and sample count follow its own
    /// commits).
    pub fn record(&self) -> &SessionRecord {
        &self.open.record
    }

    /// The model the session records with.
    pub fn loaded(&self) -> &Arc<LoadedModel> {
        &self.open.loaded
    }

    /// One chunk in its own transaction (or replayed).
    pub async fn append_one(&mut self, chunk: Chunk) -> ServiceResult<Ack> {
        let mut acks = self.append(vec![Ok::<Chunk, ServiceError>(chunk)]).await;
        acks.pop()
            .unwrap_or_else(|| Err(ServiceError::field("seq", "FIELD_REQUIRED", "no chunk")))
    }

    /// The chunks that had arrived together, in order (an `Err` is a message the caller could
    /// not turn into a chunk): their acks, up to and including the first error (after which the
    /// caller ends the stream). Consecutive new chunks are written in one transaction; a chunk
    /// that is not the next one of what is pending (a resend, a gap, an error) first has the
    /// pending ones committed and acknowledged. No ack comes before its commit.
    pub async fn append<E: From<ServiceError>>(&mut self, batch: Vec<Result<Chunk, E>>) -> Vec<Result<Ack, E>> {
        let mut out = Vec::with_capacity(batch.len());
        let mut pending: Vec<Prepared> = Vec::new();
        for item in batch {
            let c = match item {
                Ok(c) => c,
                Err(e) => {
                    self.flush(&mut pending, &mut out).await;
                    out.push(Err(e));
                    return out;
                }
            };
            // The chunks pending are counted in the record's next_seq / last_t_s already.
            let follows = c.seq == self.open.record.next_seq;
            if !follows && !self.flush(&mut pending, &mut out).await {
                return out;
            }
            match self.prepare(c).await {
                Ok(Step::Ready(ack)) => {
                    if !self.flush(&mut pending, &mut out).await {
                        return out;
                    }
                    out.push(Ok(ack));
                }
                Ok(Step::Append(p)) => {
                    self.open.record.next_seq = p.seq + 1;
                    self.open.record.last_t_s = Some(p.last_t_s);
                    pending.push(p);
                }
                Err(e) => {
                    self.flush(&mut pending, &mut out).await;
                    out.push(Err(e.into()));
                    return out;
                }
            }
        }
        self.flush(&mut pending, &mut out).await;
        out
    }

    /// Commits the pending chunks in one transaction and adds their acks to `out`; false when
    /// that failed (the error is in `out`).
    async fn flush<E: From<ServiceError>>(
        &mut self,
        pending: &mut Vec<Prepared>,
        out: &mut Vec<Result<Ack, E>>,
    ) -> bool {
        if pending.is_empty() {
            return true;
        }
        let batch = std::mem::take(pending);
        let (patient, session) = (self.open.name.patient, self.open.name.session);
        if batch.len() > 1 {
            let chunks: Vec<NewChunk> = batch.iter().map(|p| p.new.clone()).collect();
            match self
                .sessions
                .append_chunks(&self.caller, patient, session, chunks)
                .await
            {
                Ok(AppendOutcome::Stored { session_sample_count }) => {
                    let total: u64 = batch.iter().map(|p| u64::from(p.new.sample_count)).sum();
                    let mut count = session_sample_count.saturating_sub(total);
                    for p in &batch {
                        count += u64::from(p.new.sample_count);
                        out.push(Ok(Ack::new(p.seq, false, count, Some(&p.data))));
                    }
                    self.open.record.sample_count = session_sample_count;
                    return true;
                }
                // Another stream of the session stored the first one: chunk by chunk, as below.
                Ok(AppendOutcome::Exists { .. }) => {}
                Err(e) => {
                    out.push(Err(ServiceError::from(e).into()));
                    return false;
                }
            }
        }
        for p in batch {
            let result = self.store_one(p).await;
            let failed = result.is_err();
            out.push(result.map_err(E::from));
            if failed {
                return false;
            }
        }
        true
    }

    /// The checks of a chunk against what is known of the session, then its conversion.
    async fn prepare(&mut self, c: Chunk) -> ServiceResult<Step> {
        let open = &mut self.open;
        let width = open.record.sample_width as usize;
        check_chunk_shape(&c, width, self.max_samples_per_chunk)?;
        let (patient, session) = (open.name.patient, open.name.session);
        if c.seq > open.record.next_seq {
            // Another stream of the session (the client's previous connection, still finishing)
            // may have stored chunks since this one read the session.
            open.record = self.sessions.get_session(self.caller.clinic, patient, session).await?;
        }
        if c.seq < open.record.next_seq {
            let stored = self
                .sessions
                .get_chunk(self.caller.clinic, patient, session, c.seq)
                .await?
                .ok_or_else(|| StoreError::Corrupt(format!("session {session} lacks chunk {}", c.seq)))?;
            return replay(&stored, &c, open.record.sample_count).map(Step::Ready);
        }
        if open.record.closed {
            return Err(StoreError::SessionClosed(session).into());
        }
        if c.seq > open.record.next_seq {
            return Err(StoreError::SeqGap {
                expected: open.record.next_seq,
                got: c.seq,
            }
            .into());
        }
        if let Some(last) = open.record.last_t_s
            && c.t_s[0] <= last
        {
            return Err(ServiceError::field(
                "t_s[0]",
                "TIME_NOT_INCREASING",
                format!("{} s does not follow the session's last sample at {last} s", c.t_s[0]),
            ));
        }
        if open.layout.kind == SampleKind::Fingertips
            && let Some(previous) = c.seq.checked_sub(1)
            && self.converter_follows != Some(previous)
        {
            // A resumed session (or one another stream wrote to since): the IK goes on from the
            // last stored sample rather than from scratch.
            let stored = self
                .sessions
                .get_chunk(self.caller.clinic, patient, session, previous)
                .await?
                .ok_or_else(|| StoreError::Corrupt(format!("session {session} lacks chunk {previous}")))?;
            let data = chunk::decode(&stored).map_err(|e| StoreError::Corrupt(format!("chunk {previous}: {e}")))?;
            lock(&self.converter).resume_after(&data);
        }
        let Chunk { seq, t_s, values } = c;
        let (first_t_s, last_t_s) = (t_s[0], t_s[t_s.len() - 1]);
        let data = match open.layout.kind {
            // Cheap conversions stay on this task; IK and IMU decomposition go to a blocking thread.
            SampleKind::Coordinates | SampleKind::JointAngles => lock(&self.converter)
                .convert(&open.loaded.model, t_s, values)
                .map_err(|e| sample_error(e, &open.layout, width))?,
            SampleKind::Fingertips | SampleKind::Imu => {
                let loaded = open.loaded.clone();
                let shared = self.converter.clone();
                tokio::task::spawn_blocking(move || lock(&shared).convert(&loaded.model, t_s, values))
                    .await
                    .map_err(|e| ServiceError::internal("sample conversion task", e))?
                    .map_err(|e| sample_error(e, &open.layout, width))?
            }
        };
        self.converter_follows = Some(seq);
        let blob = chunk::encode(&data);
        let new = NewChunk {
            seq,
            sample_count: data.len() as u32,
            first_t_s,
            last_t_s,
            data: blob,
        };
        Ok(Step::Append(Prepared {
            seq,
            last_t_s,
            data,
            new,
        }))
    }

    /// Writes one prepared chunk in its own transaction.
    async fn store_one(&mut self, p: Prepared) -> ServiceResult<Ack> {
        let open = &mut self.open;
        let (patient, session) = (open.name.patient, open.name.session);
        let Prepared {
            seq,
            last_t_s,
            data,
            new,
        } = p;
        match self.sessions.append_chunk(&self.caller, patient, session, new).await? {
            AppendOutcome::Stored { session_sample_count } => {
                open.record.next_seq = seq + 1;
                open.record.sample_count = session_sample_count;
                open.record.last_t_s = Some(last_t_s);
                Ok(Ack::new(seq, false, session_sample_count, Some(&data)))
            }
            // Another stream stored this seq first: what this one knows of the session is old.
            AppendOutcome::Exists {
                data: stored,
                session_sample_count,
            } => {
                open.record = self.sessions.get_session(self.caller.clinic, patient, session).await?;
                if chunk::same_upload(&stored, &data.t, &data.values) {
                    Ok(Ack::new(
                        seq,
                        true,
                        session_sample_count,
                        chunk::decode(&stored).ok().as_ref(),
                    ))
                } else {
                    Err(chunk_conflict(seq))
                }
            }
        }
    }
}

/// One chunk's shape, checked before anything is converted.
fn check_chunk_shape(c: &Chunk, width: usize, max_samples: usize) -> ServiceResult<()> {
    let n = c.t_s.len();
    if n == 0 {
        return Err(ServiceError::field(
            "t_s",
            "EMPTY_CHUNK",
            "a chunk holds at least one sample",
        ));
    }
    if n > max_samples {
        return Err(ServiceError::Limit {
            field: "t_s".to_owned(),
            reason: format!("{n} samples; a chunk holds at most {max_samples}"),
        });
    }
    if c.values.len() != n * width {
        return Err(ServiceError::field(
            "values",
            "SAMPLE_WIDTH_MISMATCH",
            format!(
                "{} values for {n} samples; this session's samples are {width} values wide",
                c.values.len()
            ),
        ));
    }
    for (i, t) in c.t_s.iter().enumerate() {
        if !t.is_finite() {
            return Err(ServiceError::field(
                format!("t_s[{i}]"),
                "VALUE_NOT_FINITE",
                format!("{t} is not finite"),
            ));
        }
        if i > 0 && *t <= c.t_s[i - 1] {
            return Err(ServiceError::field(
                format!("t_s[{i}]"),
                "TIME_NOT_INCREASING",
                format!("{t} s does not follow the previous sample's {} s", c.t_s[i - 1]),
            ));
        }
    }
    Ok(())
}

/// The session's converter (a poisoned lock is still a valid converter: conversions do not panic).
fn lock(m: &Mutex<SampleConverter>) -> MutexGuard<'_, SampleConverter> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A resent chunk: acknowledged again when it is bit for bit the stored one, else a conflict.
fn replay(stored: &[u8], c: &Chunk, session_sample_count: u64) -> ServiceResult<Ack> {
    if chunk::same_upload(stored, &c.t_s, &c.values) {
        Ok(Ack::new(
            c.seq,
            true,
            session_sample_count,
            chunk::decode(stored).ok().as_ref(),
        ))
    } else {
        Err(chunk_conflict(c.seq))
    }
}

#[cfg(test)]
mod tests;

//! `SessionService`: therapy sessions recorded in acknowledged chunks, closed with their metrics,
//! and compared over time. The handlers convert -> call one use case of `service::sessions`
//! (`service::ingest` for the chunk stream) -> convert; the stream plumbing (reading the
//! request stream, group-commit batches, acks back, clocks, slots) is here.

use std::sync::Arc;

use tonic::{Request, Response, Status, Streaming};

use super::auth::{context, key_watch};
use super::error::{ApiError, ApiResult};
use super::kinematics::ResultStream;
use super::paging::page_size;
use super::session_convert::{
    ack_to_proto, chunk, samples_to_proto, session_name, session_to_proto, start_session, time_filter,
};
use super::streams::{Outbound, StreamClock, answers};
use super::{AppState, record_patient, rpc};
use crate::domain::{Caller, ClinicId, PatientId, SessionId, SessionName};
use crate::proto;
use crate::proto::session_service_server::SessionService;
use crate::service::ingest::{Ack, Chunk, IngestSession, MAX_CHUNKS_PER_COMMIT};
use crate::service::sessions::SessionService as Service;
use crate::store::SessionCursor;

pub struct Sessions {
    pub state: Arc<AppState>,
}

/// The session use cases over the server's store.
fn service(state: &AppState) -> Service<'_> {
    Service {
        sessions: &state.sessions,
        models: &state.model_service,
        metrics: state.metrics_reader(),
        max_samples_per_chunk: state.limits.max_samples_per_chunk,
    }
}

/// The stream's next message if it has already arrived: `Some(None)` at its end, `None` when
/// nothing is waiting.
async fn arrived<T>(inbound: &mut Streaming<T>) -> Option<Option<Result<T, Status>>> {
    use tokio_stream::Stream;
    std::future::poll_fn(|cx| {
        std::task::Poll::Ready(match std::pin::Pin::new(&mut *inbound).poll_next(cx) {
            std::task::Poll::Ready(message) => Some(message),
            std::task::Poll::Pending => None,
        })
    })
    .await
}

/// The state of one ingest stream: the session its first chunk named, once open.
struct Ingest {
    state: Arc<AppState>,
    caller: Caller,
    session: Option<Recording>,
}

/// The session a stream records into, and its name as the stream's chunks should spell it.
struct Recording {
    ingest: IngestSession,
    name: String,
}

impl Recording {
    /// Every chunk of a stream names the session of its first chunk.
    fn check_session(&self, text: &str) -> ApiResult<()> {
        if text != self.name {
            let same = SessionName::parse("session", text).is_ok_and(|n| n == self.ingest.name());
            if !same {
                return Err(ApiError::field(
                    "session",
                    "SESSION_CHANGED_IN_STREAM",
                    "every chunk of a stream must name the session of its first chunk",
                ));
            }
        }
        Ok(())
    }
}

impl Ingest {
    /// Reads, commits and acknowledges chunks until the client ends its stream or goes away, a
    /// chunk fails, or the clock runs out. The clock cuts off only waits (for the next chunk, for
    /// room to send an ack): a batch that is being committed is committed, so a sent ack is true,
    /// and the session stays open to be resumed from its `next_seq`.
    async fn run(
        &mut self,
        inbound: &mut Streaming<proto::SessionChunk>,
        clock: &StreamClock,
        out: &Outbound<proto::ChunkAck>,
    ) -> ApiResult<()> {
        loop {
            let Some(first) = clock.next(inbound).await? else {
                return Ok(());
            };
            // Group commit: the chunks that arrived while the last commit ran go into one
            // transaction; each ack still follows the commit that holds its chunk.
            let mut batch = vec![first];
            let mut ended = false;
            while batch.len() < MAX_CHUNKS_PER_COMMIT {
                match arrived(inbound).await {
                    Some(Some(message)) => batch.push(message),
                    Some(None) => {
                        ended = true;
                        break;
                    }
                    None => break,
                }
            }
            for result in self.chunks(batch).await {
                if !out.send(ack_to_proto(result?)).await? {
                    return Ok(()); // the client went away
                }
            }
            if ended {
                return Ok(());
            }
        }
    }

    /// The messages that had arrived together, as the ingest use case answers them: their acks,
    /// up to and including the first error (after which the stream ends). The first chunk of
    /// the stream opens its session.
    async fn chunks(&mut self, batch: Vec<Result<proto::SessionChunk, Status>>) -> Vec<ApiResult<Ack>> {
        if self.session.is_none()
            && let Some(Ok(first)) = batch.first()
        {
            match self.open(&first.session).await {
                Ok(recording) => self.session = Some(recording),
                Err(e) => return vec![Err(e)],
            }
        }
        let Some(recording) = self.session.as_mut() else {
            // The stream failed before its first chunk.
            return batch
                .into_iter()
                .take(1)
                .filter_map(Result::err)
                .map(|s| Err(ApiError::Stream(s)))
                .collect();
        };
        let chunks: Vec<ApiResult<Chunk>> = batch
            .into_iter()
            .map(|message| {
                let c = message.map_err(ApiError::Stream)?;
                recording.check_session(&c.session)?;
                Ok(chunk(c))
            })
            .collect();
        recording.ingest.append(chunks).await
    }

    async fn open(&self, text: &str) -> ApiResult<Recording> {
        let name = session_name("session", text)?;
        let ingest = service(&self.state).ingest(self.caller, name).await?;
        Ok(Recording {
            ingest,
            name: name.name(),
        })
    }
}

#[tonic::async_trait]
impl SessionService for Sessions {
    async fn start_session(
        &self,
        req: Request<proto::StartSessionRequest>,
    ) -> Result<Response<proto::Session>, Status> {
        rpc("StartSession", async {
            let ctx = context(&req)?;
            let start = start_session(req.into_inner())?;
            let record = service(&self.state).start(&ctx.caller, start).await?;
            Ok(session_to_proto(&record))
        })
        .await
    }

    type RecordSamplesStream = ResultStream<proto::ChunkAck>;

    async fn record_samples(
        &self,
        req: Request<Streaming<proto::SessionChunk>>,
    ) -> Result<Response<Self::RecordSamplesStream>, Status> {
        rpc("RecordSamples", async {
            let ctx = context(&req)?;
            let slot = self.state.streams.acquire(ctx.caller.clinic)?;
            let mut ingest = Ingest {
                state: self.state.clone(),
                caller: ctx.caller,
                session: None,
            };
            let clock = StreamClock {
                deadline: ctx.client_deadline,
                idle: self.state.limits.stream_idle_timeout,
                key: Some(key_watch(&req)?),
            };
            let mut inbound = req.into_inner();
            // Acks go back through a small channel: a client that stops reading them stops the
            // ingest after a few chunks instead of letting acknowledged work pile up.
            let (out, answers) = answers(slot, clock.clone(), 8);
            tokio::spawn(async move {
                let result = ingest.run(&mut inbound, &clock, &out).await;
                out.finish("RecordSamples", result);
            });
            let stream: Self::RecordSamplesStream = Box::pin(answers);
            Ok(stream)
        })
        .await
    }

    async fn close_session(
        &self,
        req: Request<proto::CloseSessionRequest>,
    ) -> Result<Response<proto::Session>, Status> {
        rpc("CloseSession", async {
            let ctx = context(&req)?;
            let name = session_name("name", &req.get_ref().name)?;
            let record = service(&self.state).close(&ctx.caller, name).await?;
            Ok(session_to_proto(&record))
        })
        .await
    }

    async fn get_session(&self, req: Request<proto::GetSessionRequest>) -> Result<Response<proto::Session>, Status> {
        rpc("GetSession", async {
            let ctx = context(&req)?;
            let name = session_name("name", &req.get_ref().name)?;
            let record = service(&self.state).get(ctx.caller.clinic, name).await?;
            Ok(session_to_proto(&record))
        })
        .await
    }

    async fn list_sessions(
        &self,
        req: Request<proto::ListSessionsRequest>,
    ) -> Result<Response<proto::ListSessionsResponse>, Status> {
        rpc("ListSessions", async {
            let ctx = context(&req)?;
            let r = req.into_inner();
            let patient = PatientId::parse_name("parent", &r.parent)?;
            record_patient(&patient);
            let limit = page_size("page_size", r.page_size)?;
            let filter = time_filter(r.start_after.as_ref(), r.start_before.as_ref())?;
            let scope = format!(
                "sessions:{}:{}:{}:{}",
                ctx.caller.clinic,
                patient,
                filter.start_after.map_or(String::new(), |t| t.to_string()),
                filter.start_before.map_or(String::new(), |t| t.to_string())
            );
            let before = if r.page_token.is_empty() {
                None
            } else {
                let payload = self.state.tokens.decode(&scope, &r.page_token)?;
                let (t, id) = payload.split_once(',').ok_or(ApiError::BadPageToken)?;
                Some(SessionCursor {
                    start_time: t.parse().map_err(|_| ApiError::BadPageToken)?,
                    id: SessionId::from_uuid(uuid::Uuid::try_parse(id).map_err(|_| ApiError::BadPageToken)?),
                })
            };
            let page = service(&self.state)
                .list(ctx.caller.clinic, patient, &filter, before, limit)
                .await?;
            let next_page_token = page.next.map_or(String::new(), |next| {
                self.state
                    .tokens
                    .encode(&scope, &format!("{},{}", next.start_time, next.id))
            });
            Ok(proto::ListSessionsResponse {
                sessions: page.sessions.iter().map(session_to_proto).collect(),
                next_page_token,
            })
        })
        .await
    }

    type StreamSessionSamplesStream = ResultStream<proto::SessionSamples>;

    async fn stream_session_samples(
        &self,
        req: Request<proto::StreamSessionSamplesRequest>,
    ) -> Result<Response<Self::StreamSessionSamplesStream>, Status> {
        rpc("StreamSessionSamples", async {
            let ctx = context(&req)?;
            let key = key_watch(&req)?;
            let slot = self.state.streams.acquire(ctx.caller.clinic)?;
            let r = req.into_inner();
            let name = session_name("name", &r.name)?;
            let clinic = ctx.caller.clinic;
            // Checks the session exists before the stream starts (NOT_FOUND as the call's status).
            service(&self.state).exists(clinic, name).await?;
            let state = self.state.clone();
            let clock = StreamClock {
                deadline: ctx.deadline,
                idle: self.state.limits.stream_idle_timeout,
                key: Some(key),
            };
            let (out, answers) = answers(slot, clock, 4);
            tokio::spawn(async move {
                let result = send_samples(&state, clinic, name, r.from_seq, &out).await;
                out.finish("StreamSessionSamples", result);
            });
            let stream: Self::StreamSessionSamplesStream = Box::pin(answers);
            Ok(stream)
        })
        .await
    }

    async fn get_progress(&self, req: Request<proto::GetProgressRequest>) -> Result<Response<proto::Progress>, Status> {
        rpc("GetProgress", async {
            let ctx = context(&req)?;
            let answer =
                super::progress::progress(self.state.metrics_reader(), ctx.caller.clinic, req.get_ref()).await?;
            super::check_answer_size("metrics", &answer, self.state.limits.max_message_bytes)?;
            Ok(answer)
        })
        .await
    }

    async fn render_progress_chart(
        &self,
        req: Request<proto::RenderProgressChartRequest>,
    ) -> Result<Response<proto::ProgressChart>, Status> {
        rpc("RenderProgressChart", async {
            let ctx = context(&req)?;
            let answer = super::progress::chart(self.state.metrics_reader(), ctx.caller.clinic, req.get_ref()).await?;
            super::check_answer_size("query.metrics", &answer, self.state.limits.max_message_bytes)?;
            Ok(answer)
        })
        .await
    }

    async fn render_progress_report(
        &self,
        req: Request<proto::RenderProgressReportRequest>,
    ) -> Result<Response<proto::ProgressReport>, Status> {
        rpc("RenderProgressReport", async {
            let ctx = context(&req)?;
            let answer = super::progress::report(self.state.metrics_reader(), ctx.caller.clinic, req.get_ref()).await?;
            super::check_answer_size("query.metrics", &answer, self.state.limits.max_message_bytes)?;
            Ok(answer)
        })
        .await
    }

    async fn delete_session(&self, req: Request<proto::DeleteSessionRequest>) -> Result<Response<()>, Status> {
        rpc("DeleteSession", async {
            let ctx = context(&req)?;
            let name = session_name("name", &req.get_ref().name)?;
            service(&self.state).delete(&ctx.caller, name).await?;
            Ok(())
        })
        .await
    }
}

/// Streams a session's stored chunks from `from` on, a page of reads at a time, until the last
/// one, the client going away, or the request's deadline.
async fn send_samples(
    state: &AppState,
    clinic: ClinicId,
    name: SessionName,
    mut from: u64,
    out: &Outbound<proto::SessionSamples>,
) -> ApiResult<()> {
    loop {
        out.check_deadline()?;
        let page = service(state).samples(clinic, name, from).await?;
        let done = page.done;
        for item in page {
            let (seq, data) = item?;
            if !out.send(samples_to_proto(seq, data)).await? {
                return Ok(()); // the client went away
            }
            from = seq + 1;
        }
        if done {
            return Ok(());
        }
    }
}

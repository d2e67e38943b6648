//! PostgreSQL implementation of [`SessionRepository`]: sessions and their chunk blobs.

use async_trait::async_trait;
use sqlx::Row;
use sqlx::postgres::PgRow;

use super::{
    Deletion, IdempotentResult, Lock, PgStore, begin_create_under_patient, deletions, insert_audit,
    insert_idempotency_key, patient_exists,
};
use crate::domain::RequestId;
use crate::domain::{Caller, ClinicId, PatientId, SessionId};
use crate::progress::SessionMetrics;
use crate::store::append::{SessionCounters, counters_after};
use crate::store::codec;
use crate::store::sqlite::sessions::{
    ClosedSessionKeyRow, SessionProgressRow, SessionRow, non_negative, parse_state, session_id, session_resource, to_db,
};
use crate::store::sqlite::{now_micros, side_text, uuid_text};
use crate::store::{
    AppendOutcome, ClosedSessionKey, Created, NewChunk, NewSession, SessionCursor, SessionFilter, SessionRecord,
    SessionRepository, StoreError,
};

/// Sessions read through their patient (`p`), so that the clinic filter applies.
macro_rules! select_sessions {
    ($rest:literal) => {
        concat!(
            "SELECT s.id AS id, s.patient_id AS patient_id, s.model_version AS model_version, s.side AS side, \
             s.modality AS modality, s.exercise AS exercise, s.layout_json AS layout_json, \
             s.sample_width AS sample_width, s.start_time AS start_time, s.state AS state, s.next_seq AS next_seq, \
             s.sample_count AS sample_count, s.last_t_s AS last_t_s, s.created_at AS created_at, \
             s.closed_at AS closed_at, s.metrics_json AS metrics_json \
             FROM sessions s JOIN patients p ON p.id = s.patient_id ",
            $rest
        )
    };
}

async fn fetch_session<'e>(
    executor: impl sqlx::PgExecutor<'e>,
    clinic: ClinicId,
    patient: PatientId,
    id: SessionId,
    lock: Lock,
) -> Result<Option<SessionRecord>, StoreError> {
    let sql = match lock {
        Lock::None => select_sessions!("WHERE s.id = $1 AND s.patient_id = $2 AND p.clinic_id = $3"),
        Lock::NoKeyUpdate => {
            select_sessions!("WHERE s.id = $1 AND s.patient_id = $2 AND p.clinic_id = $3 FOR NO KEY UPDATE OF s")
        }
        Lock::Update => select_sessions!("WHERE s.id = $1 AND s.patient_id = $2 AND p.clinic_id = $3 FOR UPDATE OF s"),
    };
    let row: Option<SessionRow> = sqlx::query_as(sql)
        .bind(uuid_text(id))
        .bind(uuid_text(patient))
        .bind(uuid_text(clinic))
        .fetch_optional(executor)
        .await?;
    row.map(SessionRecord::try_from).transpose()
}

struct SessionProgress {
    closed: bool,
    next_seq: u64,
    sample_count: u64,
    last_t_s: Option<f64>,
}

async fn fetch_progress<'e>(
    executor: impl sqlx::PgExecutor<'e>,
    clinic: ClinicId,
    patient: PatientId,
    id: SessionId,
    lock: Lock,
) -> Result<Option<SessionProgress>, StoreError> {
    macro_rules! select_progress {
        ($rest:literal) => {
            concat!(
                "SELECT s.state AS state, s.next_seq AS next_seq, s.sample_count AS sample_count, \
                 s.last_t_s AS last_t_s FROM sessions s JOIN patients p ON p.id = s.patient_id \
                 WHERE s.id = $1 AND s.patient_id = $2 AND p.clinic_id = $3",
                $rest
            )
        };
    }
    let sql = match lock {
        Lock::None => select_progress!(""),
        Lock::NoKeyUpdate => select_progress!(" FOR NO KEY UPDATE OF s"),
        Lock::Update => select_progress!(" FOR UPDATE OF s"),
    };
    let row: Option<SessionProgressRow> = sqlx::query_as(sql)
        .bind(uuid_text(id))
        .bind(uuid_text(patient))
        .bind(uuid_text(clinic))
        .fetch_optional(executor)
        .await?;
    row.map(|row| {
        Ok(SessionProgress {
            closed: parse_state(&row.state)?,
            next_seq: non_negative(row.next_seq, "sessions.next_seq")?,
            sample_count: non_negative(row.sample_count, "sessions.sample_count")?,
            last_t_s: row.last_t_s,
        })
    })
    .transpose()
}

/// `SessionNotFound` or, when the patient is not the clinic's either, `PatientNotFound`.
async fn missing_session(
    tx: &mut sqlx::Transaction<'static, sqlx::Postgres>,
    clinic: ClinicId,
    patient: PatientId,
    session: SessionId,
) -> StoreError {
    match patient_exists(&mut **tx, clinic, patient, Lock::None).await {
        Ok(true) => StoreError::SessionNotFound { patient, session },
        Ok(false) => StoreError::PatientNotFound(patient),
        Err(e) => e,
    }
}

/// The dynamic part of a session query: filter conditions appended to a static prefix, with
/// numbered parameters from `$3` on (`$1` the patient, `$2` the clinic), each value bound in
/// order. Only fixed SQL fragments and numbers are concatenated, never input.
struct FilterSql {
    conditions: String,
    /// The number of the next parameter.
    next: usize,
}

impl FilterSql {
    fn new(filter: &SessionFilter) -> FilterSql {
        let mut sql = FilterSql {
            conditions: String::new(),
            next: 3,
        };
        if filter.start_after.is_some() {
            sql.push(" AND s.start_time >= ");
        }
        if filter.start_before.is_some() {
            sql.push(" AND s.start_time < ");
        }
        if filter.side.is_some() {
            sql.push(" AND s.side = ");
        }
        if filter.modality.is_some() {
            sql.push(" AND s.modality = ");
        }
        if filter.exercise.is_some() {
            sql.push(" AND s.exercise = ");
        }
        if filter.closed_only {
            sql.conditions.push_str(" AND s.state = 'closed'");
        }
        sql
    }

    /// `fragment` followed by the next parameter.
    fn push(&mut self, fragment: &str) {
        let param = self.param();
        self.conditions.push_str(fragment);
        self.conditions.push_str(&param);
    }

    /// The next parameter, `$n`.
    fn param(&mut self) -> String {
        let param = format!("${}", self.next);
        self.next += 1;
        param
    }
}

/// A patient's closed sessions matching a filter, in start order: what `closed_sessions` and
/// `closed_session_keys` read, each with its own columns.
struct ClosedSessionsQuery<'a> {
    clinic: ClinicId,
    patient: PatientId,
    filter: &'a SessionFilter,
    limit: u32,
}

impl ClosedSessionsQuery<'_> {
    /// The rows of `select` (a `SELECT ... FROM sessions s JOIN patients p ...` head);
    /// `PatientNotFound` when there are none because the clinic has no such patient.
    async fn rows<R>(&self, store: &PgStore, select: &str) -> Result<Vec<R>, StoreError>
    where
        R: for<'r> sqlx::FromRow<'r, PgRow> + Send + Unpin,
    {
        let filter = SessionFilter {
            closed_only: true,
            ..self.filter.clone()
        };
        let mut sql = FilterSql::new(&filter);
        let limit = sql.param();
        let conditions = sql.conditions;
        let sql = format!(
            "{select}WHERE s.patient_id = $1 AND p.clinic_id = $2{conditions} ORDER BY s.start_time, s.id LIMIT {limit}"
        );
        let mut tx = store.begin_clinic(self.clinic).await?;
        let query = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(uuid_text(self.patient))
            .bind(uuid_text(self.clinic));
        let rows: Vec<R> = bind_filter(query, &filter)
            .bind(i64::from(self.limit))
            .fetch_all(&mut *tx)
            .await?;
        if rows.is_empty() && !patient_exists(&mut *tx, self.clinic, self.patient, Lock::None).await? {
            return Err(StoreError::PatientNotFound(self.patient));
        }
        tx.commit().await?;
        Ok(rows)
    }
}

/// Binds the values of the conditions [`FilterSql`] wrote, in order (to a `query` or a
/// `query_as`).
fn bind_filter<'q, Q: BindFilter<'q>>(mut query: Q, filter: &'q SessionFilter) -> Q {
    if let Some(t) = filter.start_after {
        query = query.bind_i64(t);
    }
    if let Some(t) = filter.start_before {
        query = query.bind_i64(t);
    }
    if let Some(side) = filter.side {
        query = query.bind_str(side_text(side));
    }
    if let Some(m) = filter.modality {
        query = query.bind_str(codec::modality_text(m));
    }
    if let Some(e) = &filter.exercise {
        query = query.bind_str(e.as_str());
    }
    query
}

/// The two kinds of query a filter is bound to.
trait BindFilter<'q>: Sized {
    fn bind_i64(self, value: i64) -> Self;
    fn bind_str(self, value: &'q str) -> Self;
}

impl<'q> BindFilter<'q> for sqlx::query::Query<'q, sqlx::Postgres, sqlx::postgres::PgArguments> {
    fn bind_i64(self, value: i64) -> Self {
        self.bind(value)
    }

    fn bind_str(self, value: &'q str) -> Self {
        self.bind(value)
    }
}

impl<'q, R> BindFilter<'q> for sqlx::query::QueryAs<'q, sqlx::Postgres, R, sqlx::postgres::PgArguments> {
    fn bind_i64(self, value: i64) -> Self {
        self.bind(value)
    }

    fn bind_str(self, value: &'q str) -> Self {
        self.bind(value)
    }
}

#[async_trait]
impl SessionRepository for PgStore {
    async fn start_session(
        &self,
        caller: &Caller,
        patient: PatientId,
        new: NewSession,
        request_id: Option<RequestId>,
    ) -> Result<Created<SessionRecord>, StoreError> {
        let request_id = request_id.map(RequestId::as_uuid);
        let clinic = caller.clinic;
        let (mut tx, replay) = begin_create_under_patient(self, clinic, patient, request_id, |first| match first {
            IdempotentResult::Session { patient, session } => Some((patient, session)),
            IdempotentResult::Patient(_)
            | IdempotentResult::ModelVersion { .. }
            | IdempotentResult::Recording { .. } => None,
        })
        .await?;
        if let Some(session) = replay {
            let record = fetch_session(&mut *tx, clinic, patient, session, Lock::None)
                .await?
                .ok_or_else(|| StoreError::Corrupt(format!("an idempotency key names missing session {session}")))?;
            tx.commit().await?;
            return Ok(Created { record, replayed: true });
        }
        let now = now_micros();
        let layout_json = codec::encode_layout(&new.layout)?;
        let record = SessionRecord {
            id: SessionId::new_random(),
            patient_id: patient,
            model_version: new.model_version,
            side: new.side,
            modality: new.modality,
            exercise: new.exercise,
            layout: new.layout,
            sample_width: new.sample_width,
            start_time: new.start_time,
            closed: false,
            next_seq: 0,
            sample_count: 0,
            last_t_s: None,
            created_at: now,
            closed_at: None,
            metrics: None,
        };
        sqlx::query(
            "INSERT INTO sessions (id, patient_id, model_version, side, modality, exercise, layout_json, \
             sample_width, start_time, state, next_seq, sample_count, last_t_s, created_at, closed_at, metrics_json) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, 'open', 0, 0, NULL, $10, NULL, NULL)",
        )
        .bind(uuid_text(record.id))
        .bind(uuid_text(patient))
        .bind(i64::from(record.model_version))
        .bind(side_text(record.side))
        .bind(codec::modality_text(record.modality))
        .bind(record.exercise.as_str())
        .bind(layout_json.as_str())
        .bind(i64::from(record.sample_width))
        .bind(record.start_time)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        if let Some(request_id) = request_id {
            let result = IdempotentResult::Session {
                patient,
                session: record.id,
            };
            insert_idempotency_key(&mut *tx, clinic, request_id, result, now).await?;
        }
        insert_audit(&mut *tx, caller, &session_resource(patient, record.id), request_id, now).await?;
        tx.commit().await?;
        Ok(Created {
            record,
            replayed: false,
        })
    }

    async fn get_session(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        id: SessionId,
    ) -> Result<SessionRecord, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        match fetch_session(&mut *tx, clinic, patient, id, Lock::None).await? {
            Some(found) => {
                tx.commit().await?;
                Ok(found)
            }
            None => Err(missing_session(&mut tx, clinic, patient, id).await),
        }
    }

    async fn list_sessions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        before: Option<SessionCursor>,
        limit: u32,
    ) -> Result<Vec<SessionRecord>, StoreError> {
        let mut sql = FilterSql::new(filter);
        let cursor = if before.is_some() {
            let (a, b, c, d) = (sql.param(), sql.param(), sql.param(), sql.param());
            format!(" AND s.start_time <= {a} AND (s.start_time < {b} OR (s.start_time = {c} AND s.id < {d}))")
        } else {
            String::new()
        };
        let limit_param = sql.param();
        let conditions = sql.conditions;
        let sql = format!(
            "{}WHERE s.patient_id = $1 AND p.clinic_id = $2{conditions}{cursor} \
             ORDER BY s.start_time DESC, s.id DESC LIMIT {limit_param}",
            select_sessions!("")
        );
        let mut tx = self.begin_clinic(clinic).await?;
        let mut query = sqlx::query_as(sqlx::AssertSqlSafe(sql))
            .bind(uuid_text(patient))
            .bind(uuid_text(clinic));
        query = bind_filter(query, filter);
        if let Some(c) = before {
            query = query
                .bind(c.start_time)
                .bind(c.start_time)
                .bind(c.start_time)
                .bind(uuid_text(c.id));
        }
        let rows: Vec<SessionRow> = query.bind(i64::from(limit)).fetch_all(&mut *tx).await?;
        if rows.is_empty() && !patient_exists(&mut *tx, clinic, patient, Lock::None).await? {
            return Err(StoreError::PatientNotFound(patient));
        }
        tx.commit().await?;
        rows.into_iter().map(SessionRecord::try_from).collect()
    }

    async fn closed_sessions(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        limit: u32,
    ) -> Result<Vec<SessionRecord>, StoreError> {
        let query = ClosedSessionsQuery {
            clinic,
            patient,
            filter,
            limit,
        };
        let rows: Vec<SessionRow> = query.rows(self, select_sessions!("")).await?;
        rows.into_iter().map(SessionRecord::try_from).collect()
    }

    async fn closed_session_keys(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        filter: &SessionFilter,
        limit: u32,
    ) -> Result<Vec<ClosedSessionKey>, StoreError> {
        let query = ClosedSessionsQuery {
            clinic,
            patient,
            filter,
            limit,
        };
        let select = "SELECT s.id AS id, s.start_time AS start_time, s.closed_at AS closed_at, \
                      s.modality AS modality, s.exercise AS exercise \
                      FROM sessions s JOIN patients p ON p.id = s.patient_id ";
        let rows: Vec<ClosedSessionKeyRow> = query.rows(self, select).await?;
        rows.into_iter()
            .map(|row| {
                Ok(ClosedSessionKey {
                    id: session_id(&row.id, "sessions.id")?,
                    start_time: row.start_time,
                    closed_at: row.closed_at,
                    modality: codec::decode_modality(&row.modality)?,
                    exercise: row.exercise,
                })
            })
            .collect()
    }

    async fn append_chunks(
        &self,
        caller: &Caller,
        patient: PatientId,
        session: SessionId,
        chunks: Vec<NewChunk>,
    ) -> Result<AppendOutcome, StoreError> {
        let mut tx = self.begin_clinic(caller.clinic).await?;
        // The session row stays locked until the commit: appends to one session from two
        // replicas run one after the other, the second seeing the first's next_seq.
        let Some(current) = fetch_progress(&mut *tx, caller.clinic, patient, session, Lock::NoKeyUpdate).await? else {
            return Err(missing_session(&mut tx, caller.clinic, patient, session).await);
        };
        let Some(first) = chunks.first() else {
            return Ok(AppendOutcome::Stored {
                session_sample_count: current.sample_count,
            });
        };
        if first.seq < current.next_seq {
            let data: Vec<u8> =
                sqlx::query_scalar("SELECT data FROM session_chunks WHERE session_id = $1 AND seq = $2")
                    .bind(uuid_text(session))
                    .bind(to_db(first.seq, "session_chunks.seq")?)
                    .fetch_optional(&mut *tx)
                    .await?
                    .ok_or_else(|| StoreError::Corrupt(format!("session {session} lacks chunk {}", first.seq)))?;
            return Ok(AppendOutcome::Exists {
                data,
                session_sample_count: current.sample_count,
            });
        }
        if current.closed {
            return Err(StoreError::SessionClosed(session));
        }
        let (session_id, resource) = (uuid_text(session), session_resource(patient, session));
        let after = counters_after(
            SessionCounters {
                next_seq: current.next_seq,
                sample_count: current.sample_count,
                last_t_s: current.last_t_s,
            },
            &chunks,
        )?;
        let now = now_micros();
        for chunk in &chunks {
            sqlx::query("INSERT INTO session_chunks (session_id, seq, sample_count, data) VALUES ($1, $2, $3, $4)")
                .bind(session_id.as_str())
                .bind(to_db(chunk.seq, "session_chunks.seq")?)
                .bind(i64::from(chunk.sample_count))
                .bind(chunk.data.as_slice())
                .execute(&mut *tx)
                .await?;
            // One audit row per chunk, as when each chunk had its own transaction.
            insert_audit(&mut *tx, caller, &resource, None, now).await?;
        }
        sqlx::query("UPDATE sessions SET next_seq = $1, sample_count = $2, last_t_s = $3 WHERE id = $4")
            .bind(to_db(after.next_seq, "sessions.next_seq")?)
            .bind(to_db(after.sample_count, "sessions.sample_count")?)
            .bind(after.last_t_s)
            .bind(session_id.as_str())
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(AppendOutcome::Stored {
            session_sample_count: after.sample_count,
        })
    }

    async fn get_chunk(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        session: SessionId,
        seq: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        let mut chunks = self.read_chunks(clinic, patient, session, seq, 1).await?;
        Ok(match chunks.pop() {
            Some((found, data)) if found == seq => Some(data),
            _ => None,
        })
    }

    async fn read_chunks(
        &self,
        clinic: ClinicId,
        patient: PatientId,
        session: SessionId,
        from_seq: u64,
        limit: u32,
    ) -> Result<Vec<(u64, Vec<u8>)>, StoreError> {
        let mut tx = self.begin_clinic(clinic).await?;
        let rows = sqlx::query(
            "SELECT c.seq AS seq, c.data AS data FROM session_chunks c JOIN sessions s ON s.id = c.session_id \
             JOIN patients p ON p.id = s.patient_id \
             WHERE c.session_id = $1 AND s.patient_id = $2 AND p.clinic_id = $3 AND c.seq >= $4 ORDER BY c.seq LIMIT $5",
        )
        .bind(uuid_text(session))
        .bind(uuid_text(patient))
        .bind(uuid_text(clinic))
        // A start past i64 (the stored seqs' range) is past every chunk, as i64::MAX is: no seq
        // gets there (appending refuses one that does not fit). Not a store error.
        .bind(i64::try_from(from_seq).unwrap_or(i64::MAX))
        .bind(i64::from(limit))
        .fetch_all(&mut *tx)
        .await?;
        if rows.is_empty()
            && fetch_progress(&mut *tx, clinic, patient, session, Lock::None)
                .await?
                .is_none()
        {
            return Err(missing_session(&mut tx, clinic, patient, session).await);
        }
        tx.commit().await?;
        rows.iter()
            .map(|row| {
                Ok((
                    non_negative(row.try_get("seq")?, "session_chunks.seq")?,
                    row.try_get("data")?,
                ))
            })
            .collect()
    }

    async fn close_session(
        &self,
        caller: &Caller,
        patient: PatientId,
        session: SessionId,
        expected_next_seq: u64,
        metrics: &SessionMetrics,
    ) -> Result<SessionRecord, StoreError> {
        let mut tx = self.begin_clinic(caller.clinic).await?;
        let Some(mut current) = fetch_session(&mut *tx, caller.clinic, patient, session, Lock::NoKeyUpdate).await?
        else {
            return Err(missing_session(&mut tx, caller.clinic, patient, session).await);
        };
        if current.closed {
            return Ok(current);
        }
        if current.next_seq != expected_next_seq {
            return Err(StoreError::SessionChanged { session });
        }
        let metrics_json = codec::encode_metrics(metrics)?;
        let now = now_micros();
        sqlx::query("UPDATE sessions SET state = 'closed', closed_at = $1, metrics_json = $2 WHERE id = $3")
            .bind(now)
            .bind(metrics_json.as_str())
            .bind(uuid_text(session))
            .execute(&mut *tx)
            .await?;
        insert_audit(&mut *tx, caller, &session_resource(patient, session), None, now).await?;
        tx.commit().await?;
        current.closed = true;
        current.closed_at = Some(now);
        current.metrics = Some(metrics.clone());
        Ok(current)
    }

    async fn delete_session(&self, caller: &Caller, patient: PatientId, session: SessionId) -> Result<(), StoreError> {
        let mut tx = self.begin_clinic(caller.clinic).await?;
        if fetch_progress(&mut *tx, caller.clinic, patient, session, Lock::Update)
            .await?
            .is_none()
        {
            return Err(missing_session(&mut tx, caller.clinic, patient, session).await);
        }
        // The chunks and the session's idempotency key go with it (ON DELETE CASCADE).
        sqlx::query("DELETE FROM sessions WHERE id = $1 AND patient_id = $2")
            .bind(uuid_text(session))
            .bind(uuid_text(patient))
            .execute(&mut *tx)
            .await?;
        insert_audit(
            &mut *tx,
            caller,
            &session_resource(patient, session),
            None,
            now_micros(),
        )
        .await?;
        deletions::notify(&mut *tx, Deletion::Session { patient, session }).await?;
        tx.commit().await?;
        Ok(())
    }
}

//! Deletions told to every replica: a patient or session delete sends
//! `pg_notify('handmodel_deletions', ...)` in its own transaction (so the notification goes out
//! at its commit, and only then), and each replica listens and drops what it cached of the
//! deleted rows. The notification is only the wake-up: a cached model is checked against the
//! table before it is served (`ModelRepository::check_model_version`), and a progress query
//! lists its sessions from the table before it asks the metrics cache, so neither serves a
//! deleted row even before the notification arrives. The listener keeps the caches from holding
//! deleted data in memory; a lost connection (notifications sent meanwhile are lost) is reported
//! as [`Deletion::Unknown`], on which the caller drops everything it cached.

use sqlx::postgres::{PgExecutor, PgListener};

use super::PgStore;
use crate::domain::{PatientId, SessionId};
use crate::store::StoreError;
use crate::store::sqlite::{parse_uuid, uuid_text};

/// The channel of the deletion notifications.
pub const DELETIONS_CHANNEL: &str = "handmodel_deletions";

/// What another replica (or this one) deleted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deletion {
    Patient(PatientId),
    Session {
        patient: PatientId,
        session: SessionId,
    },
    /// The connection was lost (and re-made): some deletions may not have been heard.
    Unknown,
}

/// Sends the notification of a deletion in the deleting transaction (delivered at its commit).
pub(super) async fn notify<'e>(executor: impl PgExecutor<'e>, deletion: Deletion) -> Result<(), StoreError> {
    let payload = match deletion {
        Deletion::Patient(patient) => format!("patient {}", uuid_text(patient)),
        Deletion::Session { patient, session } => {
            format!("session {} {}", uuid_text(patient), uuid_text(session))
        }
        Deletion::Unknown => return Ok(()),
    };
    sqlx::query("SELECT pg_notify($1, $2)")
        .bind(DELETIONS_CHANNEL)
        .bind(payload)
        .execute(executor)
        .await?;
    Ok(())
}

fn parse(payload: &str) -> Option<Deletion> {
    let mut words = payload.split(' ');
    let kind = words.next()?;
    let patient = PatientId::from_uuid(parse_uuid(words.next()?, "notification").ok()?);
    let deletion = match kind {
        "patient" => Deletion::Patient(patient),
        "session" => Deletion::Session {
            patient,
            session: SessionId::from_uuid(parse_uuid(words.next()?, "notification").ok()?),
        },
        _ => return None,
    };
    words.next().is_none().then_some(deletion)
}

/// A replica's subscription to [`DELETIONS_CHANNEL`] (its own connection of the service role).
pub struct DeletionListener {
    listener: PgListener,
}

impl DeletionListener {
    /// The next deletion. After a lost connection it answers [`Deletion::Unknown`] once and
    /// listens again on a new connection; an unreadable payload is `Unknown` too.
    pub async fn next(&mut self) -> Result<Deletion, StoreError> {
        match self.listener.try_recv().await? {
            None => Ok(Deletion::Unknown),
            Some(n) => Ok(parse(n.payload()).unwrap_or(Deletion::Unknown)),
        }
    }
}

impl PgStore {
    /// Listens for deletions from now on (the subscription is made before this returns).
    pub async fn listen_deletions(&self) -> Result<DeletionListener, StoreError> {
        let mut listener = PgListener::connect_with(self.app_pool()).await?;
        listener.listen(DELETIONS_CHANNEL).await?;
        Ok(DeletionListener { listener })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_round_trip_and_garbage_is_unknown() {
        let (p, s) = (PatientId::new_random(), SessionId::new_random());
        assert_eq!(parse(&format!("patient {}", uuid_text(p))), Some(Deletion::Patient(p)));
        assert_eq!(
            parse(&format!("session {} {}", uuid_text(p), uuid_text(s))),
            Some(Deletion::Session { patient: p, session: s })
        );
        assert_eq!(parse("patient nope"), None);
        assert_eq!(parse(&format!("patient {} extra", uuid_text(p))), None);
        assert_eq!(parse("recording"), None);
    }
}

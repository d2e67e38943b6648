//! The chunk state machine in process, over a fresh SQLite store (the fixture of
//! `service::sessions`' tests).

use super::*;
use crate::kinematics::Side;
use crate::service::sessions::tests::{chunk_at, fixture};

/// The field and code of a field error.
fn field_of(e: &ServiceError) -> (&str, &str) {
    if let ServiceError::Conflict { field, code, .. } = e {
        return (field.as_str(), code);
    }
    let ServiceError::Field(f) = e else {
        panic!("not a field error: {e:?}");
    };
    (f.field.as_str(), f.code)
}

#[tokio::test]
async fn a_resent_chunk_is_replayed_when_identical_and_a_conflict_when_not() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    let mut ingest = f.service().ingest(f.caller, f.name(&r)).await.expect("opens");
    assert_eq!(ingest.name(), f.name(&r));
    assert_eq!(ingest.sample_width(), r.sample_width);

    let first = ingest.append_one(chunk_at(0, 0.0, 100, 0.5)).await.expect("stored");
    assert_eq!((first.seq, first.replayed, first.session_sample_count), (0, false, 100));
    let second = ingest.append_one(chunk_at(1, 1.0, 50, 0.5)).await.expect("stored");
    assert_eq!(
        (second.seq, second.replayed, second.session_sample_count),
        (1, false, 150)
    );

    // The same chunk again: acknowledged again, nothing written (the count is the session's).
    let again = ingest.append_one(chunk_at(0, 0.0, 100, 0.5)).await.expect("replayed");
    assert_eq!((again.seq, again.replayed, again.session_sample_count), (0, true, 150));
    assert_eq!(
        (again.outside_anatomical, again.outside_safe),
        (first.outside_anatomical, first.outside_safe)
    );

    // The same seq with other samples.
    let e = ingest
        .append_one(chunk_at(0, 0.0, 100, 0.4))
        .await
        .expect_err("conflict");
    assert_eq!(field_of(&e), ("seq", "CHUNK_CONFLICT"));

    // A new stream (a resumed upload) replays the same way.
    let mut resumed = f.service().ingest(f.caller, f.name(&r)).await.expect("opens");
    let again = resumed.append_one(chunk_at(1, 1.0, 50, 0.5)).await.expect("replayed");
    assert!(again.replayed);
    let e = resumed
        .append_one(chunk_at(1, 1.0, 50, 0.1))
        .await
        .expect_err("conflict");
    assert_eq!(field_of(&e), ("seq", "CHUNK_CONFLICT"));
    let next = resumed.append_one(chunk_at(2, 2.0, 10, 0.5)).await.expect("stored");
    assert_eq!((next.replayed, next.session_sample_count), (false, 160));

    let stored = f.service().get(f.caller.clinic, f.name(&r)).await.expect("read");
    assert_eq!((stored.next_seq, stored.sample_count), (3, 160));
}

#[tokio::test]
async fn chunks_that_arrived_together_are_committed_before_an_error_ends_them() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    let mut ingest = f.service().ingest(f.caller, f.name(&r)).await.expect("opens");
    // Two new chunks, a replay of the first (which commits them first), one more, then a
    // message the caller could not read: everything before it is committed and acknowledged.
    let batch = vec![
        Ok(chunk_at(0, 0.0, 100, 0.5)),
        Ok(chunk_at(1, 1.0, 100, 0.5)),
        Ok(chunk_at(0, 0.0, 100, 0.5)),
        Ok(chunk_at(2, 2.0, 100, 0.5)),
        Err(ServiceError::field("stream", "BROKEN", "the transport failed")),
        Ok(chunk_at(3, 3.0, 100, 0.5)),
    ];
    let acks = ingest.append(batch).await;
    assert_eq!(acks.len(), 5, "nothing after the error");
    let answered: Vec<(u64, bool, u64)> = acks[..4]
        .iter()
        .map(|a| {
            let a = a.as_ref().expect("acknowledged");
            (a.seq, a.replayed, a.session_sample_count)
        })
        .collect();
    assert_eq!(
        answered,
        vec![(0, false, 100), (1, false, 200), (0, true, 200), (2, false, 300)]
    );
    assert_eq!(field_of(acks[4].as_ref().expect_err("the error")), ("stream", "BROKEN"));
    let stored = f.service().get(f.caller.clinic, f.name(&r)).await.expect("read");
    assert_eq!((stored.next_seq, stored.sample_count), (3, 300));
}

#[tokio::test]
async fn a_gap_a_bad_shape_or_time_going_back_is_refused_after_the_pending_commit() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    let mut ingest = f.service().ingest(f.caller, f.name(&r)).await.expect("opens");
    let acks = ingest
        .append(vec![
            Ok::<_, ServiceError>(chunk_at(0, 0.0, 10, 0.5)),
            Ok(chunk_at(2, 2.0, 10, 0.5)),
        ])
        .await;
    assert!(acks[0].is_ok());
    assert!(matches!(
        acks[1],
        Err(ServiceError::Store(StoreError::SeqGap { expected: 1, got: 2 }))
    ));

    let mut narrow = chunk_at(1, 1.0, 10, 0.5);
    narrow.values.pop();
    let e = ingest.append_one(narrow).await.expect_err("refused");
    assert_eq!(field_of(&e), ("values", "SAMPLE_WIDTH_MISMATCH"));
    let e = ingest
        .append_one(chunk_at(1, 0.05, 10, 0.5))
        .await
        .expect_err("refused");
    assert_eq!(field_of(&e), ("t_s[0]", "TIME_NOT_INCREASING"));
    let e = ingest.append_one(chunk_at(1, 1.0, 0, 0.5)).await.expect_err("refused");
    assert_eq!(field_of(&e), ("t_s", "EMPTY_CHUNK"));
    let e = ingest
        .append_one(chunk_at(1, 1.0, 1001, 0.5))
        .await
        .expect_err("refused");
    assert!(
        matches!(e, ServiceError::Limit { ref field, .. } if field == "t_s"),
        "{e:?}"
    );
    let mut bad = chunk_at(1, 1.0, 10, 0.5);
    bad.values[30] = 4.0;
    let e = ingest.append_one(bad).await.expect_err("refused");
    assert_eq!(field_of(&e), ("values[30]", "ANGLE_OUT_OF_DOMAIN"));

    // None of them stored anything.
    let stored = f.service().get(f.caller.clinic, f.name(&r)).await.expect("read");
    assert_eq!((stored.next_seq, stored.sample_count), (1, 10));
}

#[tokio::test]
async fn a_closed_session_replays_its_chunks_and_refuses_new_ones() {
    let f = fixture().await;
    let r = f.start(Side::Right, None).await;
    let mut ingest = f.service().ingest(f.caller, f.name(&r)).await.expect("opens");
    ingest.append_one(chunk_at(0, 0.0, 100, 0.5)).await.expect("stored");
    f.service().close(&f.caller, f.name(&r)).await.expect("closed");
    let mut late = f.service().ingest(f.caller, f.name(&r)).await.expect("opens");
    assert!(
        late.append_one(chunk_at(0, 0.0, 100, 0.5))
            .await
            .expect("replayed")
            .replayed
    );
    let e = late.append_one(chunk_at(1, 1.0, 100, 0.5)).await.expect_err("closed");
    assert!(
        matches!(e, ServiceError::Store(StoreError::SessionClosed(id)) if id == r.id),
        "{e:?}"
    );
}

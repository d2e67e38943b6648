//! Durability of acknowledged chunks: the server binary (the one cargo builds for the tests) runs
//! as a child process; a session streams in, the server is killed with SIGKILL at several points
//! (right after an ack, in the middle of a run of acks, right after a chunk went out and before
//! its ack, with chunks sent ahead), restarted on the same database, and the client resumes from
//! `GetSession.next_seq`. At the end the stored samples are exactly the sent ones, with no
//! duplicate and no gap, and `PRAGMA integrity_check` is ok after every kill.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "test code: a panic is the failed test with its message"
)]
#![allow(
    clippy::wildcard_enum_match_arm,
    reason = "test code: a match that expects one variant fails the test on any other"
)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use handmodel::client::BearerAuth;
use handmodel::proto;
use handmodel::proto::model_service_client::ModelServiceClient;
use handmodel::proto::patient_service_client::PatientServiceClient;
use handmodel::proto::session_service_client::SessionServiceClient;
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

const CHUNKS: u64 = 40;
const PER_CHUNK: usize = 250;
const JOINTS: usize = 24;

type Sessions = SessionServiceClient<InterceptedService<Channel, BearerAuth>>;

/// The server as a child process.
struct Server {
    child: Child,
    addr: String,
}

impl Server {
    /// Starts `handmodel serve` on a free port with `database`, and waits for its "serving" log
    /// line (JSON logs on stderr), which names the address.
    fn start(database: &Path) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_handmodel"));
        command
            .args([
                "serve",
                "--listen",
                "127.0.0.1:0",
                "--log-format",
                "json",
                "--log-level",
                "info",
            ])
            .arg("--database")
            .arg(database)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        for (name, _) in std::env::vars_os() {
            if name.to_string_lossy().starts_with("HANDMODEL_") {
                command.env_remove(name);
            }
        }
        let mut child = command.spawn().expect("the server binary starts");
        let stderr = child.stderr.take().expect("stderr");
        let (tx, rx) = std::sync::mpsc::channel();
        // Reads the log to its end (so that the server never blocks on a full pipe) and passes
        // on the address.
        std::thread::spawn(move || {
            let mut log = Vec::new();
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                if line.contains("serving handmodel.v1")
                    && let Some(rest) = line.split("\"addr\":\"").nth(1)
                    && let Some(addr) = rest.split('"').next()
                {
                    let _ = tx.send(Ok(addr.to_owned()));
                    log.clear();
                } else {
                    log.push(line);
                }
            }
            // Ended before serving (after it, nobody listens any more).
            let _ = tx.send(Err(log.join("\n")));
        });
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(Ok(addr)) => Server { child, addr },
            Ok(Err(log)) => panic!("the server exited before serving:\n{log}"),
            Err(e) => {
                let _ = child.kill();
                panic!("no serving line within 30 s: {e}");
            }
        }
    }

    async fn channel(&self) -> Channel {
        Channel::from_shared(format!("http://{}", self.addr))
            .expect("uri")
            .connect()
            .await
            .expect("connects")
    }

    /// SIGKILL, and reaps the process.
    fn kill(mut self) {
        self.child.kill().expect("SIGKILL");
        let status = self.child.wait().expect("reaped");
        assert!(!status.success(), "killed, not exited: {status:?}");
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn key_of(database: &Path) -> String {
    let mut path = database.as_os_str().to_owned();
    path.push(".key");
    std::fs::read_to_string(PathBuf::from(path))
        .expect("the first start wrote the key file")
        .trim()
        .to_owned()
}

fn bits(values: &[f64]) -> Vec<u64> {
    values.iter().map(|v| v.to_bits()).collect()
}

/// Chunk `seq`: 250 samples at 100 Hz of all 24 joints within +-1 rad (values of every bit
/// pattern, not round numbers).
fn chunk(session: &str, seq: u64) -> proto::SessionChunk {
    let mut t_s = Vec::with_capacity(PER_CHUNK);
    let mut values = Vec::with_capacity(PER_CHUNK * JOINTS);
    for i in 0..PER_CHUNK {
        let n = seq as usize * PER_CHUNK + i;
        let t = n as f64 * 0.01 + 1e-6 * (n % 7) as f64;
        t_s.push(t);
        values.extend((0..JOINTS).map(|j| (0.9 * t + 0.37 * j as f64).sin() * (0.2 + 0.03 * j as f64)));
    }
    proto::SessionChunk {
        session: session.to_owned(),
        seq,
        t_s,
        values,
    }
}

/// After a kill: the database file is consistent (the server is down).
async fn integrity_check(database: &Path) {
    use sqlx::ConnectOptions;
    let mut conn = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(database)
        .connect()
        .await
        .expect("the database opens");
    let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_all(&mut conn)
        .await
        .expect("integrity_check");
    assert_eq!(rows, vec!["ok".to_owned()]);
    let broken: Vec<String> = sqlx::query_scalar("SELECT \"table\" FROM pragma_foreign_key_check")
        .fetch_all(&mut conn)
        .await
        .expect("foreign_key_check");
    assert!(broken.is_empty(), "{broken:?}");
    // Chunks 0..n-1 and the session's counters agree.
    let seqs: Vec<i64> = sqlx::query_scalar("SELECT seq FROM session_chunks ORDER BY seq")
        .fetch_all(&mut conn)
        .await
        .expect("chunks");
    let (next_seq, sample_count): (i64, i64) = sqlx::query_as("SELECT next_seq, sample_count FROM sessions")
        .fetch_one(&mut conn)
        .await
        .expect("the session");
    assert_eq!(seqs, (0..next_seq).collect::<Vec<_>>(), "no gap, no duplicate");
    assert_eq!(sample_count, next_seq * PER_CHUNK as i64);
    use sqlx::Connection;
    conn.close().await.expect("closes");
}

/// How one run of the stream ends.
#[derive(Debug, Clone, Copy)]
enum Kill {
    /// After this many acks.
    AfterAcks(u64),
    /// Sends one chunk after `acks` acks and kills before its ack can arrive.
    AfterSending { acks: u64 },
    /// Sends `ahead` chunks at once and kills after the first ack.
    SentAhead { ahead: u64 },
    /// No kill: the stream runs to the end.
    Never,
}

/// One connection's stream from `from`: sends chunks (keeping up to 4 ahead of the acks, or as
/// `kill` says) and kills the server as `kill` says. Returns the acks received, the end of the
/// seqs sent, and the server if it still runs.
async fn run(
    server: Server,
    sessions: &mut Sessions,
    name: &str,
    from: u64,
    kill: Kill,
) -> (Vec<proto::ChunkAck>, u64, Option<Server>) {
    let (sender, rx) = tokio::sync::mpsc::channel(64);
    let mut tx = Some(sender);
    let mut acks_stream = sessions
        .record_samples(ReceiverStream::new(rx))
        .await
        .expect("stream opens")
        .into_inner();
    let mut acks = Vec::new();
    let mut next = from;
    let window = match kill {
        Kill::SentAhead { ahead } => ahead,
        _ => 4,
    };
    let stop_after = match kill {
        Kill::AfterAcks(n) => Some(n),
        Kill::AfterSending { acks } => Some(acks),
        Kill::SentAhead { .. } => Some(1),
        Kill::Never => None,
    };
    loop {
        while next < CHUNKS && next < from + acks.len() as u64 + window {
            tx.as_ref().expect("open").send(chunk(name, next)).await.expect("sent");
            next += 1;
        }
        if next == CHUNKS && stop_after.is_none() {
            tx = None;
            while let Some(ack) = acks_stream.message().await.expect("acks") {
                acks.push(ack);
            }
            break;
        }
        if Some(acks.len() as u64) == stop_after {
            break;
        }
        let ack = acks_stream
            .message()
            .await
            .expect("an ack")
            .expect("the stream goes on");
        acks.push(ack);
    }
    let server = match kill {
        Kill::AfterSending { .. } => {
            // The acks of the chunks sent ahead are not read: this one is the next after them.
            let seq = next.min(CHUNKS - 1);
            tx.as_ref().expect("open").send(chunk(name, seq)).await.expect("sent");
            next = next.max(seq + 1);
            tokio::task::yield_now().await;
            server.kill();
            None
        }
        Kill::AfterAcks(_) | Kill::SentAhead { .. } => {
            server.kill();
            None
        }
        Kill::Never => Some(server),
    };
    drop(tx);
    (acks, next, server)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_chunks_survive_kill_9_and_the_stream_resumes_exactly() {
    let dir = tempfile::tempdir().expect("temp dir");
    let database = dir.path().join("crash.db");
    let server = Server::start(&database);
    let auth = BearerAuth::new(&key_of(&database)).expect("header-safe key");
    let channel = server.channel().await;
    let patient = PatientServiceClient::with_interceptor(channel.clone(), auth.clone())
        .create_patient(proto::CreatePatientRequest {
            request_id: String::new(),
            patient: Some(proto::Patient {
                clinic_reference: "CRASH-1".to_owned(),
                ..Default::default()
            }),
        })
        .await
        .expect("patient")
        .into_inner();
    ModelServiceClient::with_interceptor(channel.clone(), auth.clone())
        .create_model_version(proto::CreateModelVersionRequest {
            parent: patient.name.clone(),
            request_id: String::new(),
            spec: Some(proto::ModelSpec {
                side: 1,
                hand_length_m: 0.185,
                ..Default::default()
            }),
            changed_by: "crash test".to_owned(),
            reason: "crash test".to_owned(),
        })
        .await
        .expect("model");
    let mut sessions = SessionServiceClient::with_interceptor(channel, auth.clone());
    let session = sessions
        .start_session(proto::StartSessionRequest {
            parent: patient.name.clone(),
            side: 1,
            sample_kind: 2,
            exercise: "crash".to_owned(),
            ..Default::default()
        })
        .await
        .expect("session")
        .into_inner();
    let name = session.name.clone();

    let plan = [
        Kill::AfterAcks(1),
        Kill::AfterAcks(10),
        Kill::AfterSending { acks: 3 },
        Kill::SentAhead { ahead: 12 },
        Kill::AfterSending { acks: 0 },
        Kill::Never,
    ];
    let mut server = Some(server);
    let mut from = 0;
    // The highest seq the client knows is stored (acknowledged).
    let mut acknowledged: Option<u64> = None;
    // The session's samples when the round started.
    let mut stored_at_resume = 0;
    for (round, kill) in plan.into_iter().enumerate() {
        let running = server.take().expect("a running server");
        let (acks, sent, still_running) = run(running, &mut sessions, &name, from, kill).await;
        let what = format!("round {round} ({kill:?}) from {from}");
        // Acks come in order, each after the one before; a resend of a stored chunk is replayed.
        for (k, ack) in acks.iter().enumerate() {
            let seq = from + k as u64;
            assert_eq!(ack.seq, seq, "{what}");
            // A replayed ack counts the session's samples when it was resent (what was stored
            // before the kill, which may be more than one chunk past the last ack read), a new one
            // the samples through it.
            let count = if ack.replayed {
                stored_at_resume
            } else {
                (seq + 1) * PER_CHUNK as u64
            };
            assert_eq!(ack.session_sample_count, count, "{what}: seq {seq}");
            assert_eq!(
                ack.replayed,
                acknowledged.is_some_and(|a| seq <= a),
                "{what}: seq {seq}"
            );
        }
        if let Some(last) = acks.last() {
            acknowledged = Some(acknowledged.map_or(last.seq, |a| a.max(last.seq)));
        }
        if let Some(running) = still_running {
            assert_eq!(sent, CHUNKS);
            server = Some(running);
            break;
        }
        integrity_check(&database).await;
        let restarted = Server::start(&database);
        let channel = restarted.channel().await;
        sessions = SessionServiceClient::with_interceptor(channel, auth.clone());
        let now = sessions
            .get_session(proto::GetSessionRequest { name: name.clone() })
            .await
            .expect("GetSession after the restart")
            .into_inner();
        let next = now.next_seq;
        let lower = acknowledged.map_or(0, |a| a + 1);
        assert!(
            (lower..=sent).contains(&next),
            "{what}: next_seq {next}: every acknowledged chunk ({lower}) survives, nothing unsent ({sent}) is there"
        );
        assert_eq!(now.sample_count, next * PER_CHUNK as u64, "{what}");
        if next > 0 {
            assert_eq!(
                now.last_t_s.to_bits(),
                chunk(&name, next - 1).t_s[PER_CHUNK - 1].to_bits(),
                "{what}"
            );
        }
        // Resume: from what the server says, except after a kill between send and ack, where the
        // client resends from its last ack (the unacknowledged chunk may be stored already; then
        // it is acknowledged again as replayed).
        from = match kill {
            Kill::AfterSending { .. } => lower,
            _ => next,
        };
        acknowledged = (next > 0).then(|| next - 1);
        stored_at_resume = now.sample_count;
        server = Some(restarted);
    }

    // Close, then read everything back.
    let closed = sessions
        .close_session(proto::CloseSessionRequest { name: name.clone() })
        .await
        .expect("close")
        .into_inner();
    assert_eq!((closed.state, closed.next_seq), (2, CHUNKS));
    assert_eq!(closed.sample_count, CHUNKS * PER_CHUNK as u64);
    let mut stream = sessions
        .stream_session_samples(proto::StreamSessionSamplesRequest {
            name: name.clone(),
            from_seq: 0,
        })
        .await
        .expect("samples")
        .into_inner();
    let mut seqs = Vec::new();
    while let Some(got) = stream.message().await.expect("a chunk") {
        let sent = chunk(&name, got.seq);
        assert_eq!(bits(&got.t_s), bits(&sent.t_s), "chunk {}", got.seq);
        assert_eq!(bits(&got.values), bits(&sent.values), "chunk {}", got.seq);
        seqs.push(got.seq);
    }
    assert_eq!(seqs, (0..CHUNKS).collect::<Vec<_>>(), "every chunk once, in order");
    drop(sessions);
    server.expect("the last server").kill();
    integrity_check(&database).await;
}

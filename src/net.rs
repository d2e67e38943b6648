//! The accepted TCP connections, tuned for many small unary answers.
//!
//! - `TCP_NODELAY`: `serve_with_incoming` does not apply tonic's nodelay setting, and with
//!   Nagle's algorithm on, an ~800-byte FK answer waits ~40 ms for the client's delayed ACK.
//! - Non-vectored writes: on a socket that reports vectored writes, h2 writes every DATA frame of
//!   256 bytes or more in its own `writev`; reporting none makes it coalesce frames up to 1 KiB
//!   into its buffer first, one system call for several answers (measured +20 % FK calls/s).
//! - TCP keepalive (optional): probes a connection that has gone quiet, so one whose peer
//!   vanished is closed by the OS even where HTTP/2 pings are off or have not started (a stalled
//!   TLS handshake). `serve_with_incoming` ignores tonic's own TCP keepalive setting too.

use std::io::IoSlice;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio_stream::Stream;
use tonic::transport::server::{Connected, TcpConnectInfo, TcpIncoming};

/// An accepted connection that makes h2 buffer small frames (see the module comment).
pub struct Connection(TcpStream);

impl AsyncRead for Connection {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.0).poll_read(cx, buf)
    }
}

impl AsyncWrite for Connection {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.0).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.0).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        false
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.0).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.0).poll_shutdown(cx)
    }
}

impl Connected for Connection {
    type ConnectInfo = TcpConnectInfo;
    fn connect_info(&self) -> TcpConnectInfo {
        self.0.connect_info()
    }
}

/// Seconds between TCP keepalive probes once they start, and how many go unanswered before the
/// OS drops the connection: a dead peer is noticed about 30 s after the probes begin.
const KEEPALIVE_PROBE_INTERVAL: Duration = Duration::from_secs(10);
const KEEPALIVE_PROBES: u32 = 3;

/// The listener's connections with `TCP_NODELAY` set and, with `keepalive`, TCP keepalive probes
/// after that much silence, wrapped in [`Connection`]. A socket that refuses an option still
/// serves (tonic logs a warning).
pub fn incoming(listener: TcpListener, keepalive: Option<Duration>) -> impl Stream<Item = std::io::Result<Connection>> {
    let accepted = TcpIncoming::from(listener)
        .with_nodelay(Some(true))
        .with_keepalive(keepalive)
        // Without a keepalive time these would switch keepalive on with the OS's default time.
        .with_keepalive_interval(keepalive.map(|_| KEEPALIVE_PROBE_INTERVAL))
        .with_keepalive_retries(keepalive.map(|_| KEEPALIVE_PROBES));
    tokio_stream::StreamExt::map(accepted, |accepted| accepted.map(Connection))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether the accepted socket of a fresh connection has SO_KEEPALIVE and TCP_NODELAY set.
    async fn accepted_options(keepalive: Option<Duration>) -> (bool, bool) {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("binds");
        let addr = listener.local_addr().expect("address");
        let mut connections = Box::pin(incoming(listener, keepalive));
        let _client = TcpStream::connect(addr).await.expect("connects");
        let accepted = tokio_stream::StreamExt::next(&mut connections)
            .await
            .expect("a connection")
            .expect("accepted");
        let nodelay = accepted.0.nodelay().expect("nodelay readable");
        let std = accepted.0.into_std().expect("a std socket");
        let keepalive = tokio::net::TcpSocket::from_std_stream(std)
            .keepalive()
            .expect("keepalive readable");
        (keepalive, nodelay)
    }

    #[tokio::test]
    async fn accepted_sockets_get_nodelay_and_the_configured_keepalive() {
        assert_eq!(accepted_options(Some(Duration::from_secs(60))).await, (true, true));
        assert_eq!(accepted_options(None).await, (false, true));
    }
}

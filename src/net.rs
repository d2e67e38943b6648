//! The accepted TCP connections, tuned for many small unary answers.
//!
//! - `TCP_NODELAY`: `serve_with_incoming` does not apply tonic's nodelay setting, and with
//!   Nagle's algorithm on, an ~800-byte FK answer waits ~40 ms for the client's delayed ACK.
//! - Non-vectored writes: on a socket that reports vectored writes, h2 writes every DATA frame of
//!   256 bytes or more in its own `writev`; reporting none makes it coalesce frames up to 1 KiB
//!   into its buffer first, one system call for several answers (measured +20 % FK calls/s).

use std::io::IoSlice;
use std::pin::Pin;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio_stream::Stream;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::server::{Connected, TcpConnectInfo};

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

/// The listener's connections with `TCP_NODELAY` set, wrapped in [`Connection`].
pub fn incoming(listener: TcpListener) -> impl Stream<Item = std::io::Result<Connection>> {
    tokio_stream::StreamExt::map(TcpListenerStream::new(listener), |accepted| {
        accepted.map(|stream| {
            // Best effort: a socket that refuses the option still serves, only slower.
            let _ = stream.set_nodelay(true);
            Connection(stream)
        })
    })
}

//! The server's connections, bounded: at most [`Limits::max_connections`] at once (one more is
//! closed as soon as it is accepted), a TLS handshake within its timeout, request headers within
//! theirs (a slowloris sending a byte a second is cut), and a connection that sends nothing for
//! the idle timeout closed — WebSockets included: the server pings them, and browsers answer
//! pings by themselves, so only a client that is gone falls silent.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpListener;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tokio_rustls::TlsAcceptor;
use tokio_rustls::rustls::ServerConfig;

/// The connection limits, each with its default and its flag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Connections open at once (`--max-connections`).
    pub max_connections: usize,
    /// Time a request's headers may take to arrive (`--header-timeout`).
    pub header_timeout: Duration,
    /// Time a connection may send nothing (`--idle-timeout`).
    pub idle_timeout: Duration,
    /// Time a TLS handshake may take (`--handshake-timeout`).
    pub handshake_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            // Each connection costs a socket and a little memory: 256 keeps the server within
            // a default `ulimit -n` of 1024 with room for the simulation's own files.
            max_connections: 256,
            header_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(60),
            handshake_timeout: Duration::from_secs(10),
        }
    }
}

impl Limits {
    /// How often the server pings a WebSocket, so a live client always has something to answer
    /// within the idle timeout.
    pub fn ping_interval(&self) -> Duration {
        self.idle_timeout / 3
    }

    /// Refuses a limit that would make the server unusable.
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.max_connections == 0 {
            anyhow::bail!("--max-connections must be at least 1");
        }
        for (flag, d) in [
            ("--header-timeout", self.header_timeout),
            ("--idle-timeout", self.idle_timeout),
            ("--handshake-timeout", self.handshake_timeout),
        ] {
            if d < Duration::from_millis(100) || d > Duration::from_secs(86_400) {
                anyhow::bail!("{flag} must be between 0.1 s and one day, not {d:?}");
            }
        }
        Ok(())
    }
}

/// A connection's stream with its place among the open connections (given back when it
/// closes, upgraded to a WebSocket or not) and the idle timeout on its reads.
pub struct Guarded<T> {
    inner: T,
    idle: Duration,
    deadline: Pin<Box<Sleep>>,
    _permit: OwnedSemaphorePermit,
}

impl<T> Guarded<T> {
    fn new(inner: T, idle: Duration, permit: OwnedSemaphorePermit) -> Self {
        Self {
            inner,
            idle,
            deadline: Box::pin(tokio::time::sleep(idle)),
            _permit: permit,
        }
    }
}

impl<T: AsyncRead + Unpin> AsyncRead for Guarded<T> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if buf.filled().len() > before {
                    let next = Instant::now() + this.idle;
                    this.deadline.as_mut().reset(next);
                }
                Poll::Ready(r)
            }
            Poll::Pending => match this.deadline.as_mut().poll(cx) {
                Poll::Ready(()) => Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "the client sent nothing for the idle timeout",
                ))),
                Poll::Pending => Poll::Pending,
            },
        }
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Guarded<T> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

/// Serves `router` on `listener` (over TLS with `tls`) within `limits`, until the process ends.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    tls: Option<ServerConfig>,
    limits: Limits,
) -> io::Result<()> {
    let open = Arc::new(Semaphore::new(limits.max_connections));
    let tls = tls.map(|c| TlsAcceptor::from(Arc::new(c)));
    loop {
        let Ok((tcp, _)) = listener.accept().await else {
            // Out of file descriptors and the like: wait, then go on.
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        // Over the cap: closed at once, before it costs a task or a buffer.
        let Ok(permit) = open.clone().try_acquire_owned() else {
            drop(tcp);
            continue;
        };
        crate::socket::limit_send_buffer(&tcp);
        let (router, tls) = (router.clone(), tls.clone());
        tokio::spawn(async move {
            match tls {
                Some(acceptor) => {
                    let Ok(Ok(stream)) =
                        tokio::time::timeout(limits.handshake_timeout, acceptor.accept(tcp)).await
                    else {
                        return;
                    };
                    connection(
                        Guarded::new(stream, limits.idle_timeout, permit),
                        router,
                        limits,
                    )
                    .await;
                }
                None => {
                    connection(
                        Guarded::new(tcp, limits.idle_timeout, permit),
                        router,
                        limits,
                    )
                    .await;
                }
            }
        });
    }
}

/// One HTTP/1.1 connection (and the WebSocket it may become).
async fn connection<T>(io: Guarded<T>, router: Router, limits: Limits)
where
    T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout);
    let _ = http
        .serve_connection(TokioIo::new(io), TowerToHyperService::new(router))
        .with_upgrades()
        .await;
}

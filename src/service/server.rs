//! The HTTP/1.1 server loop: accepts connections up to a bound and closes the slow and the idle.
//!
//! `axum::serve` has no timeouts at all: a client sending its headers a byte at a time, or an
//! idle keep-alive connection, holds a connection (and its task and buffers) for as long as it
//! likes, and enough of them lock everyone out. [`serve`] runs the same router on hyper's
//! HTTP/1 connections with three bounds ([`ServerConfig`]):
//!
//! - **header read timeout**: a request's head (request line and headers) must arrive within
//!   this time of its first byte, and a new connection must send its first head within this
//!   time of being accepted; otherwise the connection is closed without an answer (as nginx's
//!   `client_header_timeout` does).
//! - **idle timeout**: a keep-alive connection with no request in flight and nothing sent for
//!   this long after its last response is closed.
//! - **connection limit**: at most this many connections are served at once; beyond it the
//!   server stops accepting (new clients wait in the kernel's backlog) until one closes.
//!
//! A request is in flight from the moment its head is parsed until its response body has been
//! written (or the request is dropped); neither timeout applies then: the request timeout
//! (`--request-timeout`) bounds the handler, and streamed responses (job events, samples) may
//! last longer than the idle timeout.
//!
//! A request head hyper cannot take (not HTTP/1.1: 400; a URI over 65 534 bytes: 414; more
//! than [`MAX_HEADERS`] headers or a head over hyper's read buffer, about 400 KiB: 431) is
//! answered by hyper itself before the router sees it, with an empty body. Those answers are the
//! only bytes written while no request is in flight, so the connection's writer replaces each
//! with the same status and an RFC 9457 problem-details body (`automatic_answer`); hyper
//! closes the connection after it.
//!
//! On shutdown the server stops accepting, lets every connection finish its request in flight
//! (idle ones close at once) and returns when all are closed.

use std::convert::Infallible;
use std::io;
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::body::Bytes;
use axum::extract::Request;
use http_body::{Frame, SizeHint};
use hyper::body::Incoming;
use hyper_util::rt::TokioIo;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore, watch};
use tokio::time::Instant;
use tower::ServiceExt;

/// The connection bounds of [`serve`]; see the module documentation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServerConfig {
    /// Longest a request head may take to arrive (from its first byte, or from the accept for
    /// a connection's first request).
    pub header_read_timeout: Duration,
    /// Longest a keep-alive connection may wait for its next request.
    pub idle_timeout: Duration,
    /// Connections served at once (at least 1).
    pub max_connections: usize,
}

/// The default header read timeout.
pub const DEFAULT_HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);
/// The default idle keep-alive timeout.
pub const DEFAULT_IDLE_TIMEOUT: Duration = Duration::from_secs(60);
/// The default bound on concurrent connections.
pub const DEFAULT_MAX_CONNECTIONS: usize = 1024;
/// The most header fields a request may have (hyper's default; more is 431).
pub const MAX_HEADERS: usize = 100;

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            header_read_timeout: DEFAULT_HEADER_READ_TIMEOUT,
            idle_timeout: DEFAULT_IDLE_TIMEOUT,
            max_connections: DEFAULT_MAX_CONNECTIONS,
        }
    }
}

/// Serves `app` on `listener` within `config`'s bounds until `shutdown` resolves; requests in
/// flight then finish, and it returns once every connection is closed.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> io::Result<()> {
    let max = config.max_connections.clamp(1, Semaphore::MAX_PERMITS);
    let permits = Arc::new(Semaphore::new(max));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let permit = tokio::select! {
            permit = permits.clone().acquire_owned() => match permit {
                Ok(permit) => permit,
                Err(_) => break,
            },
            () = &mut shutdown => break,
        };
        let accepted = tokio::select! {
            accepted = listener.accept() => accepted,
            () = &mut shutdown => break,
        };
        match accepted {
            Ok((stream, remote)) => {
                tracing::trace!(%remote, "connection accepted");
                tokio::spawn(serve_connection(
                    stream,
                    app.clone(),
                    config,
                    stop_rx.clone(),
                    permit,
                ));
            }
            Err(e) if is_connection_error(&e) => {}
            Err(e) => {
                // Out of file descriptors and the like: wait instead of spinning (as axum does).
                tracing::error!(error = %e, "cannot accept a connection");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
    drop(listener);
    let _ = stop_tx.send(true);
    // Every connection holds a permit until it is closed.
    let all = u32::try_from(max).unwrap_or(u32::MAX);
    let _ = permits.acquire_many(all).await;
    Ok(())
}

fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    )
}

/// What the deadline of a connection depends on.
#[derive(Debug)]
struct Activity {
    /// Requests whose response has not been written yet.
    in_flight: usize,
    /// Whether a request has been received on this connection.
    served: bool,
    /// When the connection was accepted or its last response was written.
    waiting_since: Instant,
    /// When the first byte after `waiting_since` arrived (a request head on its way).
    first_byte: Option<Instant>,
}

/// One connection's [`Activity`], shared by its reader, its requests and its watchdog.
struct Watch {
    activity: Mutex<Activity>,
    changed: Notify,
}

impl Watch {
    fn new() -> Self {
        Self {
            activity: Mutex::new(Activity {
                in_flight: 0,
                served: false,
                waiting_since: Instant::now(),
                first_byte: None,
            }),
            changed: Notify::new(),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Activity> {
        // The fields stay consistent whatever panicked while the lock was held.
        self.activity.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// When the connection is to be closed, if nothing changes; `None` while a request is in
    /// flight.
    fn deadline(&self, config: &ServerConfig) -> Option<Instant> {
        let a = self.lock();
        if a.in_flight > 0 {
            return None;
        }
        Some(match a.first_byte {
            Some(first) => first + config.header_read_timeout,
            None if !a.served => a.waiting_since + config.header_read_timeout,
            None => a.waiting_since + config.idle_timeout,
        })
    }

    fn bytes_read(&self) {
        let mut a = self.lock();
        if a.in_flight == 0 && a.first_byte.is_none() {
            a.first_byte = Some(Instant::now());
            drop(a);
            self.changed.notify_one();
        }
    }

    fn request_started(self: &Arc<Self>) -> InFlight {
        let mut a = self.lock();
        a.in_flight += 1;
        a.served = true;
        a.first_byte = None;
        drop(a);
        self.changed.notify_one();
        InFlight(self.clone())
    }
}

/// A request in flight; dropped when its response body has been written or it is abandoned.
struct InFlight(Arc<Watch>);

impl Drop for InFlight {
    fn drop(&mut self) {
        let mut a = self.0.lock();
        a.in_flight = a.in_flight.saturating_sub(1);
        if a.in_flight == 0 {
            a.waiting_since = Instant::now();
            a.first_byte = None;
        }
        drop(a);
        self.0.changed.notify_one();
    }
}

async fn serve_connection(
    stream: TcpStream,
    app: Router,
    config: ServerConfig,
    mut stop: watch::Receiver<bool>,
    _permit: OwnedSemaphorePermit,
) {
    let watch = Arc::new(Watch::new());
    let io = TokioIo::new(Watched {
        inner: stream,
        watch: watch.clone(),
        replacing: None,
    });
    let requests = watch.clone();
    let service = hyper::service::service_fn(move |request: Request<Incoming>| {
        let guard = requests.request_started();
        let app = app.clone();
        async move {
            let response = app.oneshot(request.map(Body::new)).await?;
            Ok::<_, Infallible>(response.map(|body| {
                Body::new(Guarded {
                    inner: body,
                    _guard: guard,
                })
            }))
        }
    });
    let conn = hyper::server::conn::http1::Builder::new()
        .max_headers(MAX_HEADERS)
        .serve_connection(io, service);
    let mut conn = std::pin::pin!(conn);
    let mut stopping = *stop.borrow();
    if stopping {
        conn.as_mut().graceful_shutdown();
    }
    loop {
        let deadline = watch.deadline(&config);
        let expired = async {
            match deadline {
                Some(at) => tokio::time::sleep_until(at).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            result = conn.as_mut() => {
                if let Err(e) = result {
                    tracing::debug!(error = %e, "connection ended with an error");
                }
                return;
            }
            () = watch.changed.notified() => {}
            () = expired => {
                // Something may have changed at the last moment: only a deadline still passed
                // closes the connection (dropping it closes the socket).
                if watch.deadline(&config).is_some_and(|at| at <= Instant::now()) {
                    tracing::debug!("closing a slow or idle connection");
                    return;
                }
            }
            changed = stop.changed(), if !stopping => {
                stopping = true;
                if changed.is_ok() {
                    conn.as_mut().graceful_shutdown();
                }
            }
        }
    }
}

/// The connection's socket, reporting what it reads to its [`Watch`], and replacing hyper's
/// automatic error answers by problem details (see the module documentation).
struct Watched {
    inner: TcpStream,
    watch: Arc<Watch>,
    replacing: Option<Replacement>,
}

/// A problem-details answer being written in place of hyper's empty one.
struct Replacement {
    bytes: Vec<u8>,
    written: usize,
}

/// The problem-details answer replacing `head` when it is one of hyper's automatic error
/// answers: a 4xx status line with no `Content-Type` (every answer of the router has one), sent
/// while no request is in flight.
fn automatic_answer(head: &[u8]) -> Option<Vec<u8>> {
    let rest = head.strip_prefix(b"HTTP/1.1 4")?;
    let end = head.windows(4).position(|w| w == b"\r\n\r\n")?;
    let text = std::str::from_utf8(&head[..end]).ok()?;
    if text
        .lines()
        .any(|l| l.to_ascii_lowercase().starts_with("content-type:"))
    {
        return None;
    }
    let code: u16 = std::str::from_utf8(rest.get(..2)?)
        .ok()
        .and_then(|d| format!("4{d}").parse().ok())?;
    let status = axum::http::StatusCode::from_u16(code).ok()?;
    let detail = match code {
        414 => "the request's URI is longer than this server takes (65534 bytes)".to_owned(),
        431 => format!(
            "the request's headers are larger than this server takes (at most {MAX_HEADERS} \
             header fields, and about 400 KiB for the request line and headers together)"
        ),
        _ => "the request's head is not valid HTTP/1.1".to_owned(),
    };
    let body = serde_json::to_vec(&super::ApiError::Http(status, detail).problem()).ok()?;
    let mut bytes = format!(
        "HTTP/1.1 {code} {}\r\ncontent-type: {}\r\ncontent-length: {}\r\n\
         connection: close\r\n\r\n",
        status.canonical_reason().unwrap_or("Client Error"),
        super::PROBLEM_JSON,
        body.len()
    )
    .into_bytes();
    bytes.extend_from_slice(&body);
    Some(bytes)
}

impl Watched {
    /// Starts replacing `buf` if it is an automatic error answer.
    fn check_automatic(&mut self, buf: &[u8]) {
        if self.replacing.is_none()
            && self.watch.lock().in_flight == 0
            && let Some(bytes) = automatic_answer(buf)
        {
            self.replacing = Some(Replacement { bytes, written: 0 });
        }
    }

    /// Writes what is left of the replacement; `Ready(Ok(()))` once it is all written (every
    /// later write is then discarded: hyper closes the connection after such an answer).
    fn poll_replacement(&mut self, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let Some(r) = self.replacing.as_mut() else {
            return Poll::Ready(Ok(()));
        };
        while r.written < r.bytes.len() {
            match Pin::new(&mut self.inner).poll_write(cx, &r.bytes[r.written..]) {
                Poll::Ready(Ok(0)) => return Poll::Ready(Err(io::ErrorKind::WriteZero.into())),
                Poll::Ready(Ok(n)) => r.written += n,
                Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
                Poll::Pending => return Poll::Pending,
            }
        }
        Poll::Ready(Ok(()))
    }
}

impl AsyncRead for Watched {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let polled = Pin::new(&mut this.inner).poll_read(cx, buf);
        if matches!(polled, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            this.watch.bytes_read();
        }
        polled
    }
}

impl AsyncWrite for Watched {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        this.check_automatic(buf);
        if this.replacing.is_some() {
            return this.poll_replacement(cx).map_ok(|()| buf.len());
        }
        Pin::new(&mut this.inner).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if let Some(first) = bufs.iter().find(|b| !b.is_empty()) {
            this.check_automatic(first);
        }
        if this.replacing.is_some() {
            let all = bufs.iter().map(|b| b.len()).sum();
            return this.poll_replacement(cx).map_ok(|()| all);
        }
        Pin::new(&mut this.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

/// A response body that keeps its request in flight until it is written or dropped.
struct Guarded {
    inner: Body,
    _guard: InFlight,
}

impl http_body::Body for Guarded {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.get_mut().inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

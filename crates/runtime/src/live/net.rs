//! The live servers' connections: read and write deadlines, a limit on their number, the
//! request guard ([`super::guard`]) as a middleware, and a shutdown that waits a bounded
//! time.
//!
//! - **Read deadline** ([`READ_DEADLINE`]): a request must arrive whole (head and body)
//!   within this time of its first byte, and an idle keep-alive connection is closed after
//!   it (a half-sent request, a body that never comes, bytes trickling in). A WebSocket, once upgraded, is exempt: a viewer
//!   sends nothing.
//! - **Write deadline** ([`WRITE_DEADLINE`]): a connection whose writes make no progress
//!   for this long is closed, and a WebSocket frame not taken whole within it ends its
//!   viewer (a viewer that never reads: its frames stop at its socket's buffers, and
//!   after the deadline it is disconnected and its memory freed).
//! - At most [`MAX_CONNECTIONS`] connections at once per server; more are closed at once.
//! - **Shutdown**: the server stops accepting, asks every connection to close, and after
//!   [`SHUTDOWN_GRACE`] drops the ones still open.

use super::guard::Guard;
use axum::{
    extract::{connect_info::Connected, Request, State},
    http::{header, Method, StatusCode},
    middleware::Next,
    response::{IntoResponse, Response},
    serve::{IncomingStream, Listener},
    Json, Router,
};
use serde_json::json;
use std::{
    future::Future,
    net::SocketAddr,
    pin::Pin,
    sync::{
        atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering},
        Arc,
    },
    task::{Context, Poll},
    time::Duration,
};
use tokio::{
    io::{AsyncRead, AsyncWrite, ReadBuf},
    net::TcpStream,
    time::Sleep,
};
use tokio_util::sync::CancellationToken;

/// An HTTP connection waiting this long for a request (or the rest of one) is closed.
pub const READ_DEADLINE: Duration = Duration::from_secs(10);
/// A connection whose writes make no progress for this long is closed.
pub const WRITE_DEADLINE: Duration = Duration::from_secs(10);
/// Connections at once, per server.
pub const MAX_CONNECTIONS: usize = 128;
/// After shutdown, connections still open this long are dropped.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(1);
/// Refusals printed on stderr per server (the rest are only counted).
pub const REFUSALS_SHOWN: u64 = 3;

/// A TCP listener whose connections have deadlines.
pub struct DeadlineListener {
    inner: tokio::net::TcpListener,
    open: Arc<AtomicUsize>,
}

impl DeadlineListener {
    /// Wraps `inner`.
    pub fn new(inner: tokio::net::TcpListener) -> Self {
        DeadlineListener {
            inner,
            open: Arc::new(AtomicUsize::new(0)),
        }
    }
}

impl Listener for DeadlineListener {
    type Io = DeadlineIo;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (DeadlineIo, SocketAddr) {
        loop {
            match self.inner.accept().await {
                Ok((stream, addr)) => {
                    let taken = self
                        .open
                        .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                            (n < MAX_CONNECTIONS).then_some(n + 1)
                        })
                        .is_ok();
                    if !taken {
                        // Closed at once (dropped).
                        continue;
                    }
                    let _ = stream.set_nodelay(true);
                    return (DeadlineIo::new(stream, self.open.clone()), addr);
                }
                // Out of file descriptors or similar: wait a moment rather than spin.
                Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.inner.local_addr()
    }
}

/// A connection with a read and a write deadline.
pub struct DeadlineIo<S = TcpStream> {
    inner: S,
    read_timer: Option<Pin<Box<Sleep>>>,
    write_timer: Option<Pin<Box<Sleep>>>,
    /// Bytes of a request came since the last answer.
    in_request: bool,
    long_lived: Arc<AtomicBool>,
    open: Arc<AtomicUsize>,
}

impl<S> DeadlineIo<S> {
    /// Wraps `inner`; `open` counts the connections (one less when this is dropped).
    pub fn new(inner: S, open: Arc<AtomicUsize>) -> Self {
        DeadlineIo {
            inner,
            read_timer: None,
            write_timer: None,
            in_request: false,
            long_lived: Arc::new(AtomicBool::new(false)),
            open,
        }
    }
}

impl<S> Drop for DeadlineIo<S> {
    fn drop(&mut self) {
        self.open.fetch_sub(1, Ordering::AcqRel);
    }
}

fn timed_out(what: &str) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::TimedOut, what.to_string())
}

/// Polls `timer` (armed with `after` when empty): true when it has run out.
fn expired(timer: &mut Option<Pin<Box<Sleep>>>, after: Duration, cx: &mut Context<'_>) -> bool {
    timer
        .get_or_insert_with(|| Box::pin(tokio::time::sleep(after)))
        .as_mut()
        .poll(cx)
        .is_ready()
}

impl<S: AsyncRead + Unpin> AsyncRead for DeadlineIo<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let this = &mut *self;
        let before = buf.filled().len();
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if !this.in_request && buf.filled().len() > before {
                    // A request begins: it has READ_DEADLINE to arrive whole.
                    this.in_request = true;
                    this.read_timer = None;
                }
                Poll::Ready(r)
            }
            Poll::Pending => {
                if this.long_lived.load(Ordering::Acquire) {
                    this.read_timer = None;
                    return Poll::Pending;
                }
                // Not reset by the bytes of a request trickling in: only an answer, or
                // the first byte of the next request, resets it.
                if expired(&mut this.read_timer, READ_DEADLINE, cx) {
                    return Poll::Ready(Err(timed_out("read deadline")));
                }
                Poll::Pending
            }
        }
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for DeadlineIo<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_write(cx, data) {
            Poll::Ready(r) => {
                this.write_timer = None;
                if matches!(r, Ok(n) if n > 0) {
                    // The server answered: the next request gets a fresh read deadline.
                    this.read_timer = None;
                    this.in_request = false;
                }
                Poll::Ready(r)
            }
            Poll::Pending => {
                if expired(&mut this.write_timer, WRITE_DEADLINE, cx) {
                    return Poll::Ready(Err(timed_out("write deadline")));
                }
                Poll::Pending
            }
        }
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_flush(cx) {
            Poll::Ready(r) => {
                this.write_timer = None;
                Poll::Ready(r)
            }
            Poll::Pending => {
                if expired(&mut this.write_timer, WRITE_DEADLINE, cx) {
                    return Poll::Ready(Err(timed_out("write deadline")));
                }
                Poll::Pending
            }
        }
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_shutdown(cx) {
            Poll::Ready(r) => Poll::Ready(r),
            Poll::Pending => {
                if expired(&mut this.write_timer, WRITE_DEADLINE, cx) {
                    return Poll::Ready(Err(timed_out("write deadline")));
                }
                Poll::Pending
            }
        }
    }
}

/// A handler's handle on its connection: marks it a WebSocket (no read deadline).
#[derive(Debug, Clone)]
pub struct Conn(Arc<AtomicBool>);

impl Conn {
    /// The connection becomes a WebSocket: its reads may wait for ever.
    pub fn upgrading(&self) {
        self.0.store(true, Ordering::Release);
    }
}

impl Connected<IncomingStream<'_, DeadlineListener>> for Conn {
    fn connect_info(stream: IncomingStream<'_, DeadlineListener>) -> Self {
        Conn(stream.io().long_lived.clone())
    }
}

/// Reserves one of `max` places on `counter` (false: all taken). Atomic: a burst of
/// upgrades cannot overshoot.
pub fn reserve(counter: &AtomicU64, max: u64) -> bool {
    counter
        .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
            (n < max).then_some(n + 1)
        })
        .is_ok()
}

/// What the guard middleware needs.
#[derive(Debug)]
pub struct GuardState {
    /// The rules.
    pub guard: Guard,
    /// Counts refusals (the server's `refused`).
    pub refused: Arc<AtomicU64>,
    /// The server's name on stderr (`live view`, `foxglove websocket`).
    pub name: &'static str,
}

fn refuse(gs: &GuardState, code: StatusCode, why: String) -> Response {
    let n = gs.refused.fetch_add(1, Ordering::Relaxed);
    if n < REFUSALS_SHOWN {
        eprintln!("warning: {}: refused a request: {why}", gs.name);
    } else if n == REFUSALS_SHOWN {
        eprintln!(
            "warning: {}: further refusals are counted, not shown",
            gs.name
        );
    }
    (code, Json(json!({"ok": false, "error": why}))).into_response()
}

/// The guard on every request: Host and Origin ([`Guard`]); a POST must be JSON (a page
/// on another origin cannot send that without the browser asking first, and nothing here
/// answers that question).
pub async fn guard_layer(State(gs): State<Arc<GuardState>>, req: Request, next: Next) -> Response {
    let h = req.headers();
    let one = |name: header::HeaderName| {
        let mut all = h.get_all(name).iter();
        match (all.next(), all.next()) {
            (Some(v), None) => Ok(Some(v.as_bytes())),
            (None, _) => Ok(None),
            (Some(_), Some(_)) => Err(()),
        }
    };
    let (Ok(host), Ok(origin)) = (one(header::HOST), one(header::ORIGIN)) else {
        return refuse(
            &gs,
            StatusCode::BAD_REQUEST,
            "one Host and at most one Origin header".into(),
        );
    };
    if let Err(e) = gs.guard.check(host, origin) {
        return refuse(&gs, StatusCode::FORBIDDEN, e.to_string());
    }
    if req.method() == Method::POST {
        let json = h
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split(';').next())
            .is_some_and(|v| v.trim().eq_ignore_ascii_case("application/json"));
        if !json {
            return refuse(
                &gs,
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "a request here is JSON: Content-Type: application/json".into(),
            );
        }
    }
    next.run(req).await
}

/// `app` behind the guard.
pub fn guarded(app: Router, gs: Arc<GuardState>) -> Router {
    app.layer(axum::middleware::from_fn_with_state(gs, guard_layer))
}

/// Serves `app` on `listener` until `shutdown`, then waits at most [`SHUTDOWN_GRACE`]
/// for the connections to close.
pub(crate) async fn serve(
    listener: std::net::TcpListener,
    app: Router,
    shutdown: CancellationToken,
) {
    let l = match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => DeadlineListener::new(l),
        Err(e) => {
            tracing::warn!(target: "pumpbench", "live server: {e}");
            return;
        }
    };
    let server = axum::serve(l, app.into_make_service_with_connect_info::<Conn>())
        .with_graceful_shutdown(shutdown.clone().cancelled_owned());
    let grace = async {
        shutdown.cancelled().await;
        tokio::time::sleep(SHUTDOWN_GRACE).await;
    };
    tokio::select! {
        r = async { server.await } => {
            if let Err(e) = r {
                tracing::warn!(target: "pumpbench", "live server: {e}");
            }
        }
        () = grace => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    fn pipe() -> (
        DeadlineIo<tokio::io::DuplexStream>,
        tokio::io::DuplexStream,
        Arc<AtomicUsize>,
    ) {
        let open = Arc::new(AtomicUsize::new(1));
        let (a, b) = tokio::io::duplex(1024);
        (DeadlineIo::new(a, open.clone()), b, open)
    }

    #[tokio::test(start_paused = true)]
    async fn a_half_sent_request_is_cut_at_the_read_deadline() {
        let (mut io, mut client, open) = pipe();
        client
            .write_all(b"GET / HTTP/1.1\r\nHost: 127.")
            .await
            .unwrap();
        let mut buf = [0u8; 64];
        let n = io.read(&mut buf).await.unwrap();
        assert_eq!(n, 26);
        // The rest trickles in, a byte every 3 s: the deadline counts from the first byte.
        let t0 = tokio::time::Instant::now();
        let trickle = tokio::spawn(async move {
            for _ in 0..10 {
                tokio::time::sleep(Duration::from_secs(3)).await;
                if client.write_all(b"0").await.is_err() {
                    break;
                }
            }
            client
        });
        let err = loop {
            match io.read(&mut buf).await {
                Ok(0) => panic!("EOF instead of the deadline"),
                Ok(_) => continue,
                Err(e) => break e,
            }
        };
        assert_eq!(err.kind(), std::io::ErrorKind::TimedOut);
        assert_eq!(
            t0.elapsed(),
            READ_DEADLINE,
            "paused clock: exactly the deadline"
        );
        drop(trickle);
        drop(io);
        assert_eq!(open.load(Ordering::Relaxed), 0, "the place is given back");
    }

    #[tokio::test(start_paused = true)]
    async fn an_answer_resets_the_read_deadline_and_a_websocket_has_none() {
        let (mut io, mut client, _open) = pipe();
        let mut buf = [0u8; 64];
        client.write_all(b"x").await.unwrap();
        assert_eq!(io.read(&mut buf).await.unwrap(), 1);
        tokio::time::sleep(READ_DEADLINE / 2).await;
        io.write_all(b"answer").await.unwrap();
        client.read_exact(&mut [0u8; 6]).await.unwrap();
        // Idle after the answer: a full deadline from now, not from the request's start.
        let t0 = tokio::time::Instant::now();
        let e = io.read(&mut buf).await.unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::TimedOut);
        assert_eq!(t0.elapsed(), READ_DEADLINE);
        // Upgraded: reads wait as long as the peer likes.
        let (mut io, mut client, _open) = pipe();
        Conn(io.long_lived.clone()).upgrading();
        let r = tokio::time::timeout(10 * READ_DEADLINE, io.read(&mut buf)).await;
        assert!(r.is_err(), "still waiting after ten deadlines: {r:?}");
        client.write_all(b"y").await.unwrap();
        assert_eq!(io.read(&mut buf).await.unwrap(), 1);
    }

    #[tokio::test(start_paused = true)]
    async fn a_peer_that_never_reads_is_cut_at_the_write_deadline() {
        let (mut io, client, _open) = pipe();
        Conn(io.long_lived.clone()).upgrading();
        let t0 = tokio::time::Instant::now();
        let chunk = vec![7u8; 4096];
        let err = loop {
            if let Err(e) = io.write_all(&chunk).await {
                break e;
            }
        };
        assert_eq!(err.kind(), std::io::ErrorKind::TimedOut);
        assert_eq!(t0.elapsed(), WRITE_DEADLINE);
        drop(client);
    }

    #[test]
    fn reserving_is_exact_under_contention() {
        let c = Arc::new(AtomicU64::new(0));
        let got = Arc::new(AtomicU64::new(0));
        let threads: Vec<_> = (0..8)
            .map(|_| {
                let (c, got) = (c.clone(), got.clone());
                std::thread::spawn(move || {
                    for _ in 0..1000 {
                        if reserve(&c, 32) {
                            got.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!(got.load(Ordering::Relaxed), 32);
        assert_eq!(c.load(Ordering::Relaxed), 32);
    }
}

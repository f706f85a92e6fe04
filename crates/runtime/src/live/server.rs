//! The live view's HTTP and WebSocket server (axum), on a thread of its own.
//!
//! Routes: `GET /` the page, `GET /assets/…` the vendored uPlot and its licence,
//! `GET /ws` the live WebSocket (JSON text frames: a `snapshot`, then `points`, `status`,
//! `phase`, `link`, `log`, `cycle`, `summary`), `GET /api/state` the snapshot as JSON,
//! `POST /api/control` (Stop, Vent, note; only with `--live-control` and the token),
//! `POST /api/replay` (pause, play, speed, seek; only in `replay --live`).

use crate::live::state::LiveState;
use crate::live::state::ViewSettings;
use crate::live::token_matches;
use crate::live::LiveSubscriber;
use crate::live::NoteInbox;
use crate::live::FEED_QUEUE;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use pumpbench_host_core::events::RunEvent;
use serde::Deserialize;
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

const PAGE: &str = include_str!("page.html");
const UPLOT_JS: &str = include_str!("assets/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("assets/uPlot.min.css");
const UPLOT_LICENSE: &str = include_str!("assets/uPlot.LICENSE");

/// Frames a viewer may fall behind before it is resynced with a snapshot.
pub const BROADCAST_FRAMES: usize = 64;
/// Viewers at once (more are refused with 503).
pub const MAX_VIEWERS: u64 = 32;
/// A `points` frame every this often.
pub const FRAME_PERIOD: Duration = Duration::from_millis(100);
/// Longest note, characters.
pub const MAX_NOTE_CHARS: usize = 2000;

/// The server's counters.
#[derive(Debug, Default)]
pub struct LiveStats {
    /// Events the run's bus could not queue for the live view (a full queue).
    pub events_dropped: Arc<AtomicU64>,
    /// Viewers connected now.
    pub viewers: AtomicU64,
    /// Viewers that ever connected.
    pub viewers_total: AtomicU64,
    /// Frames broadcast.
    pub frames: AtomicU64,
    /// Frames viewers missed by falling behind (each was resynced).
    pub frames_lost: AtomicU64,
    /// Control requests refused (no control, a wrong or missing token, bad input).
    pub refused: AtomicU64,
}

/// A replay's commands from the page.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ReplayCmd {
    /// Hold.
    Pause,
    /// Go on.
    Play,
    /// Play at this many times real time.
    Speed(f64),
    /// Jump to this run time, s.
    Seek(f64),
}

/// Playback speeds the page may ask for.
pub const SPEED_RANGE: (f64, f64) = (0.05, 100.0);

/// What the run does on a control request.
#[derive(Debug, Clone)]
pub struct Control {
    /// The token every request must carry (header `x-pumpbench-token`).
    pub token: String,
    /// Stops the run (Stop → Vent → finish the file).
    pub cancel: CancellationToken,
    /// Notes for the recording's `/log`.
    pub notes: NoteInbox,
}

/// How to start the server.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    /// Where to listen.
    pub addr: SocketAddr,
    /// What the page shows.
    pub view: ViewSettings,
    /// Control (with `--live-control`).
    pub control: Option<Control>,
}

pub(crate) struct Shared {
    pub(crate) state: Mutex<LiveState>,
    pub(crate) tx: broadcast::Sender<Arc<str>>,
    pub(crate) stats: Arc<LiveStats>,
    control: Option<Control>,
    pub(crate) replay: Option<tokio::sync::mpsc::Sender<ReplayCmd>>,
    pub(crate) extra: Mutex<Value>,
    shutdown: CancellationToken,
}

impl Shared {
    pub(crate) fn lock(&self) -> std::sync::MutexGuard<'_, LiveState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Broadcasts `frames` (call with the state locked, so that a joining viewer's
    /// snapshot and its first frame are consecutive).
    pub(crate) fn send(&self, frames: impl IntoIterator<Item = Value>) {
        for f in frames {
            self.stats.frames.fetch_add(1, Ordering::Relaxed);
            // No receivers is fine: nobody is watching.
            let _ = self.tx.send(Arc::from(f.to_string()));
        }
    }

    pub(crate) fn on_event(&self, ev: &RunEvent, arrived_ms: f64) {
        let mut st = self.lock();
        let frames = st.on_event(ev, arrived_ms);
        self.send(frames);
    }

    pub(crate) fn flush(&self) {
        let mut st = self.lock();
        if let Some(f) = st.take_frame() {
            self.send([f]);
        }
    }

    fn snapshot(&self, st: &LiveState) -> Value {
        let mut extra = self.extra.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if let Value::Object(m) = &mut extra {
            m.insert(
                "server".into(),
                json!({
                    "events_dropped": self.stats.events_dropped.load(Ordering::Relaxed),
                    "viewers": self.stats.viewers.load(Ordering::Relaxed),
                    "frames_lost": self.stats.frames_lost.load(Ordering::Relaxed),
                }),
            );
        }
        st.snapshot(extra)
    }
}

/// A running live server.
pub struct LiveServer {
    url: String,
    addr: SocketAddr,
    pub(crate) shared: Arc<Shared>,
    handle: tokio::runtime::Handle,
    feed_done: Option<std::sync::mpsc::Receiver<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StartError {
    /// The address could not be bound.
    #[error("cannot listen on {addr}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The OS's reason.
        source: std::io::Error,
    },
    /// The runtime or the thread could not be made.
    #[error("starting the live server: {0}")]
    Runtime(std::io::Error),
}

/// Binds `addr` now (so that a taken port is an error before the run starts).
pub(crate) fn bind(addr: SocketAddr) -> Result<(std::net::TcpListener, SocketAddr), StartError> {
    let err = |source| StartError::Bind { addr, source };
    let l = std::net::TcpListener::bind(addr).map_err(err)?;
    l.set_nonblocking(true).map_err(err)?;
    let local = l.local_addr().map_err(err)?;
    Ok((l, local))
}

/// Serves `app` on `listener` until `shutdown`, on the current runtime.
pub(crate) async fn serve(
    listener: std::net::TcpListener,
    app: Router,
    shutdown: CancellationToken,
) {
    match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => {
            if let Err(e) = axum::serve(l, app)
                .with_graceful_shutdown(shutdown.cancelled_owned())
                .await
            {
                tracing::warn!(target: "pumpbench", "live server: {e}");
            }
        }
        Err(e) => tracing::warn!(target: "pumpbench", "live server: {e}"),
    }
}

impl LiveServer {
    /// Binds `opts.addr` and serves the page on a thread of its own; returns the server
    /// and the subscriber to put on the run's bus.
    pub fn start(opts: LiveOptions) -> Result<(LiveServer, LiveSubscriber), StartError> {
        let (tx, rx) = tokio::sync::mpsc::channel(FEED_QUEUE);
        let stats = Arc::new(LiveStats::default());
        let notes = opts
            .control
            .as_ref()
            .map(|c| c.notes.clone())
            .unwrap_or_default();
        let sub = LiveSubscriber {
            tx,
            dropped: stats.events_dropped.clone(),
            notes,
        };
        let mut server = Self::start_with(opts, stats, None)?;
        let (done_tx, done_rx) = std::sync::mpsc::sync_channel(1);
        server.spawn(feed_task(server.shared.clone(), rx, done_tx));
        server.feed_done = Some(done_rx);
        Ok((server, sub))
    }

    /// Binds and serves; the caller feeds the state itself (the replay's player).
    pub(crate) fn start_with(
        opts: LiveOptions,
        stats: Arc<LiveStats>,
        replay: Option<tokio::sync::mpsc::Sender<ReplayCmd>>,
    ) -> Result<LiveServer, StartError> {
        let (listener, addr) = bind(opts.addr)?;
        let (btx, _) = broadcast::channel(BROADCAST_FRAMES);
        let shutdown = CancellationToken::new();
        let shared = Arc::new(Shared {
            state: Mutex::new(LiveState::new(opts.view.clone())),
            tx: btx,
            stats,
            control: opts.control.clone(),
            replay,
            extra: Mutex::new(json!({})),
            shutdown: shutdown.clone(),
        });
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(StartError::Runtime)?;
        let handle = rt.handle().clone();
        let app = router(shared.clone());
        let thread = std::thread::Builder::new()
            .name("pumpbench-live".into())
            .spawn(move || {
                rt.block_on(serve(listener, app, shutdown));
                rt.shutdown_timeout(Duration::from_millis(500));
            })
            .map_err(StartError::Runtime)?;
        Ok(LiveServer {
            url: format!("http://{addr}/"),
            addr,
            shared,
            handle,
            feed_done: None,
            thread: Some(thread),
        })
    }

    /// Runs `fut` on the server's runtime until the server ends.
    pub(crate) fn spawn(&self, fut: impl std::future::Future<Output = ()> + Send + 'static) {
        let shutdown = self.shared.shutdown.clone();
        self.handle.spawn(async move {
            tokio::select! {
                biased;
                () = shutdown.cancelled() => {}
                () = fut => {}
            }
        });
    }

    /// The server's runtime (for a second listener: `--foxglove`).
    pub fn handle(&self) -> tokio::runtime::Handle {
        self.handle.clone()
    }

    /// Cancelled when the server ends.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shared.shutdown.clone()
    }

    /// The page's address.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The counters.
    pub fn stats(&self) -> Arc<LiveStats> {
        self.shared.stats.clone()
    }

    /// Ends the server: waits (up to 1 s) for the feed to pass on the run's last events
    /// and the viewers to get them, then closes.
    pub fn finish(mut self) {
        if let Some(done) = self.feed_done.take() {
            let _ = done.recv_timeout(Duration::from_secs(1));
            std::thread::sleep(Duration::from_millis(300));
        }
        self.shared.shutdown.cancel();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.shared.shutdown.cancel();
    }
}

/// Moves the run's events into the state; a `points` frame every [`FRAME_PERIOD`].
async fn feed_task(
    shared: Arc<Shared>,
    mut rx: tokio::sync::mpsc::Receiver<(RunEvent, f64)>,
    done: std::sync::mpsc::SyncSender<()>,
) {
    let mut tick = tokio::time::interval(FRAME_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            ev = rx.recv() => match ev {
                Some((ev, arrived_ms)) => shared.on_event(&ev, arrived_ms),
                None => break,
            },
            _ = tick.tick() => shared.flush(),
        }
    }
    shared.flush();
    let _ = done.send(());
}

fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/assets/uPlot.iife.min.js", get(uplot_js))
        .route("/assets/uPlot.min.css", get(uplot_css))
        .route("/assets/uPlot.LICENSE.txt", get(uplot_license))
        .route("/ws", get(ws))
        .route("/api/state", get(api_state))
        .route("/api/control", post(api_control))
        .route("/api/replay", post(api_replay))
        .layer(DefaultBodyLimit::max(16 * 1024))
        .with_state(shared)
}

fn text(ctype: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, ctype),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

async fn page() -> Response {
    text("text/html; charset=utf-8", PAGE)
}
async fn uplot_js() -> Response {
    text("text/javascript; charset=utf-8", UPLOT_JS)
}
async fn uplot_css() -> Response {
    text("text/css; charset=utf-8", UPLOT_CSS)
}
async fn uplot_license() -> Response {
    text("text/plain; charset=utf-8", UPLOT_LICENSE)
}

async fn api_state(State(sh): State<Arc<Shared>>) -> Response {
    let snap = {
        let st = sh.lock();
        sh.snapshot(&st)
    };
    Json(snap).into_response()
}

fn refuse(sh: &Shared, code: StatusCode, why: &str) -> Response {
    sh.stats.refused.fetch_add(1, Ordering::Relaxed);
    (code, Json(json!({ "ok": false, "error": why }))).into_response()
}

/// A control request.
#[derive(Debug, Deserialize)]
struct ControlReq {
    action: String,
    #[serde(default)]
    text: Option<String>,
}

async fn api_control(
    State(sh): State<Arc<Shared>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    let Some(c) = &sh.control else {
        return refuse(
            &sh,
            StatusCode::FORBIDDEN,
            "control is off: start the run with --live-control",
        );
    };
    let given = headers
        .get("x-pumpbench-token")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !token_matches(given, &c.token) {
        return refuse(
            &sh,
            StatusCode::UNAUTHORIZED,
            "a control request needs the token printed at start (header x-pumpbench-token)",
        );
    }
    let Ok(req) = serde_json::from_slice::<ControlReq>(&body) else {
        return refuse(
            &sh,
            StatusCode::BAD_REQUEST,
            "expected JSON {\"action\": \"stop\"|\"vent\"|\"note\", \"text\": …}",
        );
    };
    match req.action.as_str() {
        "stop" | "vent" => {
            c.notes.push(format!(
                "{} requested from the live page: Stop → Vent → finish the file",
                req.action
            ));
            c.cancel.cancel();
            Json(json!({"ok": true, "action": req.action})).into_response()
        }
        "note" => {
            let t = req.text.unwrap_or_default();
            let t = t.trim();
            if t.is_empty() || t.chars().count() > MAX_NOTE_CHARS {
                return refuse(
                    &sh,
                    StatusCode::BAD_REQUEST,
                    &format!("a note has 1 to {MAX_NOTE_CHARS} characters"),
                );
            }
            if !c.notes.push(t.to_string()) {
                return refuse(
                    &sh,
                    StatusCode::TOO_MANY_REQUESTS,
                    "too many notes waiting for the recording",
                );
            }
            Json(json!({"ok": true, "action": "note"})).into_response()
        }
        other => refuse(
            &sh,
            StatusCode::BAD_REQUEST,
            &format!(
                "unknown action `{}`; allowed: stop, vent, note",
                other.chars().take(40).collect::<String>()
            ),
        ),
    }
}

/// A replay request.
#[derive(Debug, Deserialize)]
struct ReplayReq {
    action: String,
    #[serde(default)]
    value: Option<f64>,
}

async fn api_replay(State(sh): State<Arc<Shared>>, body: axum::body::Bytes) -> Response {
    let Some(tx) = &sh.replay else {
        return refuse(
            &sh,
            StatusCode::FORBIDDEN,
            "not a replay: pause, speed and seek are for `pumpbench replay FILE --live`",
        );
    };
    let Ok(req) = serde_json::from_slice::<ReplayReq>(&body) else {
        return refuse(
            &sh,
            StatusCode::BAD_REQUEST,
            "expected JSON {\"action\": \"pause\"|\"play\"|\"speed\"|\"seek\", \"value\": number}",
        );
    };
    let v = req.value.filter(|v| v.is_finite());
    let cmd = match (req.action.as_str(), v) {
        ("pause", _) => ReplayCmd::Pause,
        ("play", _) => ReplayCmd::Play,
        ("speed", Some(s)) if (SPEED_RANGE.0..=SPEED_RANGE.1).contains(&s) => ReplayCmd::Speed(s),
        ("speed", _) => {
            return refuse(
                &sh,
                StatusCode::BAD_REQUEST,
                &format!(
                    "speed: a number in [{}, {}] (times real time)",
                    SPEED_RANGE.0, SPEED_RANGE.1
                ),
            )
        }
        ("seek", Some(t)) => ReplayCmd::Seek(t),
        ("seek", None) => return refuse(&sh, StatusCode::BAD_REQUEST, "seek: a run time in s"),
        _ => {
            return refuse(
                &sh,
                StatusCode::BAD_REQUEST,
                "unknown action; allowed: pause, play, speed, seek",
            )
        }
    };
    if tx.try_send(cmd).is_err() {
        return refuse(&sh, StatusCode::TOO_MANY_REQUESTS, "the player is busy");
    }
    Json(json!({"ok": true})).into_response()
}

async fn ws(State(sh): State<Arc<Shared>>, up: WebSocketUpgrade) -> Response {
    if sh.stats.viewers.load(Ordering::Relaxed) >= MAX_VIEWERS {
        return refuse(
            &sh,
            StatusCode::SERVICE_UNAVAILABLE,
            &format!("at most {MAX_VIEWERS} viewers at once"),
        );
    }
    up.max_message_size(64 * 1024)
        .on_upgrade(move |socket| viewer(sh, socket))
}

/// Subscribes and takes a snapshot under the state's lock: no frame is lost between.
fn join(sh: &Shared) -> (broadcast::Receiver<Arc<str>>, String) {
    let st = sh.lock();
    let rx = sh.tx.subscribe();
    (rx, sh.snapshot(&st).to_string())
}

async fn viewer(sh: Arc<Shared>, mut socket: WebSocket) {
    sh.stats.viewers.fetch_add(1, Ordering::Relaxed);
    sh.stats.viewers_total.fetch_add(1, Ordering::Relaxed);
    let (mut rx, snap) = join(&sh);
    let mut out = Some(snap);
    loop {
        if let Some(text) = out.take() {
            if socket.send(Message::Text(text.into())).await.is_err() {
                break;
            }
        }
        tokio::select! {
            biased;
            () = sh.shutdown.cancelled() => {
                let _ = socket.send(Message::Close(None)).await;
                break;
            }
            msg = rx.recv() => match msg {
                Ok(frame) => out = Some(frame.to_string()),
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    sh.stats.frames_lost.fetch_add(n, Ordering::Relaxed);
                    let (rx2, snap) = join(&sh);
                    rx = rx2;
                    out = Some(snap);
                }
                Err(broadcast::error::RecvError::Closed) => break,
            },
            incoming = socket.recv() => match incoming {
                // The page sends nothing but pings and closes; anything else is ignored.
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
        }
    }
    sh.stats.viewers.fetch_sub(1, Ordering::Relaxed);
}

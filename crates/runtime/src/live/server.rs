//! The live view's HTTP and WebSocket server (axum), on a thread of its own.
//!
//! Routes: `GET /` the page, `GET /assets/…` the vendored uPlot and its licence,
//! `GET /ws` the live WebSocket (JSON text frames: a `snapshot`, then `points`, `status`,
//! `phase`, `link`, `log`, `cycle`, `summary`), `GET /api/state` the snapshot as JSON,
//! `POST /api/control` (Stop, Vent, note; only with `--live-control` and the token),
//! `POST /api/replay` (pause, play, speed, seek; only in `replay --live`, with the token).
//! Every request passes the guard first ([`super::guard`], [`super::net`]): Host and
//! Origin allow-lists, JSON for a POST, read and write deadlines.

use super::{
    escape_text,
    guard::Guard,
    net::{guarded, reserve, Conn, GuardState},
    state::{LiveState, SnapshotCursor, ViewSettings, SNAPSHOT_PART_ROWS},
    token_matches, LiveSubscriber, NoteInbox, FEED_QUEUE,
};
use axum::{
    extract::{
        ws::{Message, WebSocket, WebSocketUpgrade},
        ConnectInfo, DefaultBodyLimit, State,
    },
    http::{header, HeaderMap, StatusCode},
    response::{IntoResponse, Response},
    routing::{get, post},
    Json, Router,
};
use pumpbench_host_core::events::RunEvent;
use serde::Deserialize;
use serde_json::{json, Value};
use std::{
    net::SocketAddr,
    sync::{
        atomic::{AtomicU64, Ordering},
        Arc, Mutex,
    },
    time::Duration,
};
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
    /// Requests refused (by the guard: Host, Origin, not JSON; by control: no control, a
    /// wrong or missing token, bad input).
    pub refused: Arc<AtomicU64>,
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

/// Sent to the viewers instead of a frame: join again (a replay's seek cleared the view).
pub(crate) const RESYNC: &str = "{\"type\":\"resync\"}";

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

impl Control {
    /// Carries out a parsed request (`from` names the client in the run's `/log`: "the
    /// live page", "Foxglove"): Stop and Vent cancel the run (a note says who asked), a
    /// note is queued for the recording's `/log`. The action's name, or why it was not
    /// carried out.
    pub fn apply(&self, action: ControlAction, from: &str) -> Result<&'static str, &'static str> {
        match action {
            ControlAction::Stop | ControlAction::Vent => {
                let name = if action == ControlAction::Stop {
                    "stop"
                } else {
                    "vent"
                };
                self.notes.push(format!(
                    "{name} requested from {from}: Stop → Vent → finish the file"
                ));
                self.cancel.cancel();
                Ok(name)
            }
            ControlAction::Note(text) => {
                if self.notes.push(text) {
                    Ok("note")
                } else {
                    Err("too many notes waiting for the recording")
                }
            }
        }
    }
}

/// How to start the server.
#[derive(Debug, Clone)]
pub struct LiveOptions {
    /// Where to listen.
    pub addr: SocketAddr,
    /// What the page shows.
    pub view: ViewSettings,
    /// Control (with `--live-control`; a replay's controls need its token too).
    pub control: Option<Control>,
    /// Who may connect.
    pub guard: Guard,
}

pub(crate) struct Shared {
    pub(crate) state: Mutex<LiveState>,
    pub(crate) tx: broadcast::Sender<Arc<str>>,
    pub(crate) stats: Arc<LiveStats>,
    control: Option<Control>,
    /// The replay's token (`replay --live`).
    pub(crate) replay_token: Option<String>,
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

    /// Tells every viewer to join again (a replay's seek cleared the view).
    pub(crate) fn resync(&self) {
        let _ = self.tx.send(Arc::from(RESYNC));
    }

    pub(crate) fn flush(&self) {
        let mut st = self.lock();
        if let Some(f) = st.take_frame() {
            self.send([f]);
        }
    }

    fn snapshot(&self, st: &LiveState) -> Value {
        st.snapshot(self.snapshot_extra())
    }

    fn snapshot_extra(&self) -> Value {
        let mut extra = self.extra.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if let Value::Object(m) = &mut extra {
            m.insert(
                "server".into(),
                json!({
                    "events_dropped": self.stats.events_dropped.load(Ordering::Relaxed),
                    "viewers": self.stats.viewers.load(Ordering::Relaxed),
                    "frames_lost": self.stats.frames_lost.load(Ordering::Relaxed),
                    "refused": self.stats.refused.load(Ordering::Relaxed),
                }),
            );
        }
        extra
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

pub(crate) use super::net::serve;

/// After the server's last connection is dropped, its runtime's tasks get this long.
pub const RUNTIME_GRACE: Duration = Duration::from_millis(500);
/// The longest a live server's `finish` takes: the feed's last events (1 s), the viewers'
/// last frames (0.3 s), [`super::net::SHUTDOWN_GRACE`] and [`RUNTIME_GRACE`].
pub const FINISH_BOUND: Duration = Duration::from_millis(2800);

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
        replay: Option<(tokio::sync::mpsc::Sender<ReplayCmd>, String)>,
    ) -> Result<LiveServer, StartError> {
        let (replay, replay_token) = match replay {
            Some((tx, token)) => (Some(tx), Some(token)),
            None => (None, None),
        };
        let (listener, addr) = bind(opts.addr)?;
        let (btx, _) = broadcast::channel(BROADCAST_FRAMES);
        let shutdown = CancellationToken::new();
        let shared = Arc::new(Shared {
            state: Mutex::new(LiveState::new(opts.view.clone())),
            tx: btx,
            stats,
            control: opts.control.clone(),
            replay_token,
            replay,
            extra: Mutex::new(json!({})),
            shutdown: shutdown.clone(),
        });
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(StartError::Runtime)?;
        let handle = rt.handle().clone();
        let app = guarded(
            router(shared.clone()),
            Arc::new(GuardState {
                guard: opts.guard.clone(),
                refused: shared.stats.refused.clone(),
                name: "live view",
            }),
        );
        let thread = std::thread::Builder::new()
            .name("pumpbench-live".into())
            .spawn(move || {
                rt.block_on(serve(listener, app, shutdown));
                rt.shutdown_timeout(RUNTIME_GRACE);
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

    /// The replay's token (`replay --live`), for the controls.
    pub fn replay_token(&self) -> Option<&str> {
        self.shared.replay_token.as_deref()
    }

    /// The counters.
    pub fn stats(&self) -> Arc<LiveStats> {
        self.shared.stats.clone()
    }

    /// Ends the server: waits (up to 1 s) for the feed to pass on the run's last events
    /// and the viewers to get them, then closes; at most [`FINISH_BOUND`] in all, whatever
    /// the viewers do. With `hurry` cancelled (a signal) it does not wait for the feed.
    pub fn finish(mut self, hurry: &CancellationToken) {
        if let Some(done) = self.feed_done.take() {
            if !hurry.is_cancelled() {
                let _ = done.recv_timeout(Duration::from_secs(1));
            }
            if !hurry.is_cancelled() {
                std::thread::sleep(Duration::from_millis(300));
            }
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

/// What a control request asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ControlAction {
    /// Stop the run.
    Stop,
    /// Vent (ends the run as Stop does).
    Vent,
    /// A note for the recording's `/log`, already escaped ([`escape_text`]).
    Note(String),
}

/// Parses a control request's body (any bytes: from the network): the action, or the
/// message for a 400.
pub fn parse_control(body: &[u8]) -> Result<ControlAction, String> {
    let Ok(req) = serde_json::from_slice::<ControlReq>(body) else {
        return Err("expected JSON {\"action\": \"stop\"|\"vent\"|\"note\", \"text\": …}".into());
    };
    match req.action.as_str() {
        "stop" => Ok(ControlAction::Stop),
        "vent" => Ok(ControlAction::Vent),
        "note" => {
            let t = req.text.unwrap_or_default();
            let t = t.trim();
            if t.is_empty() || t.chars().count() > MAX_NOTE_CHARS {
                return Err(format!("a note has 1 to {MAX_NOTE_CHARS} characters"));
            }
            // Escaped: the note goes to the operator's terminal and the recording's /log.
            Ok(ControlAction::Note(escape_text(t, MAX_NOTE_CHARS)))
        }
        other => Err(format!(
            "unknown action `{}`; allowed: stop, vent, note",
            escape_text(other, 40)
        )),
    }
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
    match parse_control(&body) {
        Err(why) => refuse(&sh, StatusCode::BAD_REQUEST, &why),
        Ok(a) => match c.apply(a, "the live page") {
            Ok(name) => Json(json!({"ok": true, "action": name})).into_response(),
            Err(why) => refuse(&sh, StatusCode::TOO_MANY_REQUESTS, why),
        },
    }
}

/// A replay request.
#[derive(Debug, Deserialize)]
struct ReplayReq {
    action: String,
    #[serde(default)]
    value: Option<f64>,
}

/// Parses a replay request's body (any bytes): the command, or the message for a 400.
pub fn parse_replay(body: &[u8]) -> Result<ReplayCmd, String> {
    let Ok(req) = serde_json::from_slice::<ReplayReq>(body) else {
        return Err(
            "expected JSON {\"action\": \"pause\"|\"play\"|\"speed\"|\"seek\", \"value\": number}"
                .into(),
        );
    };
    let v = req.value.filter(|v| v.is_finite());
    match (req.action.as_str(), v) {
        ("pause", _) => Ok(ReplayCmd::Pause),
        ("play", _) => Ok(ReplayCmd::Play),
        ("speed", Some(s)) if (SPEED_RANGE.0..=SPEED_RANGE.1).contains(&s) => {
            Ok(ReplayCmd::Speed(s))
        }
        ("speed", _) => Err(format!(
            "speed: a number in [{}, {}] (times real time)",
            SPEED_RANGE.0, SPEED_RANGE.1
        )),
        ("seek", Some(t)) => Ok(ReplayCmd::Seek(t)),
        ("seek", None) => Err("seek: a run time in s".into()),
        _ => Err("unknown action; allowed: pause, play, speed, seek".into()),
    }
}

async fn api_replay(
    State(sh): State<Arc<Shared>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    let (Some(tx), Some(token)) = (&sh.replay, &sh.replay_token) else {
        return refuse(
            &sh,
            StatusCode::FORBIDDEN,
            "not a replay: pause, speed and seek are for `pumpbench replay FILE --live`",
        );
    };
    let given = headers
        .get("x-pumpbench-token")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if !token_matches(given, token) {
        return refuse(
            &sh,
            StatusCode::UNAUTHORIZED,
            "a replay request needs the token printed at start (header x-pumpbench-token)",
        );
    }
    let cmd = match parse_replay(&body) {
        Ok(c) => c,
        Err(why) => return refuse(&sh, StatusCode::BAD_REQUEST, &why),
    };
    if tx.try_send(cmd).is_err() {
        return refuse(&sh, StatusCode::TOO_MANY_REQUESTS, "the player is busy");
    }
    Json(json!({"ok": true})).into_response()
}

/// One viewer's place among the [`MAX_VIEWERS`]: taken before the upgrade, given back
/// when dropped (the viewer left, or the upgrade failed).
struct ViewerSlot(Arc<LiveStats>);

impl ViewerSlot {
    fn take(stats: &Arc<LiveStats>) -> Option<ViewerSlot> {
        reserve(&stats.viewers, MAX_VIEWERS).then(|| {
            stats.viewers_total.fetch_add(1, Ordering::Relaxed);
            ViewerSlot(stats.clone())
        })
    }
}

impl Drop for ViewerSlot {
    fn drop(&mut self) {
        self.0.viewers.fetch_sub(1, Ordering::AcqRel);
    }
}

async fn ws(
    State(sh): State<Arc<Shared>>,
    ConnectInfo(conn): ConnectInfo<Conn>,
    up: WebSocketUpgrade,
) -> Response {
    let Some(slot) = ViewerSlot::take(&sh.stats) else {
        return refuse(
            &sh,
            StatusCode::SERVICE_UNAVAILABLE,
            &format!("at most {MAX_VIEWERS} viewers at once"),
        );
    };
    conn.upgrading();
    up.max_message_size(64 * 1024)
        .on_upgrade(move |socket| viewer(sh, socket, slot))
}

/// Subscribes and takes the snapshot's first part under the state's lock: no frame is
/// lost between.
fn join(
    sh: &Shared,
) -> (
    broadcast::Receiver<Arc<str>>,
    String,
    Option<SnapshotCursor>,
) {
    let st = sh.lock();
    let rx = sh.tx.subscribe();
    let extra = sh.snapshot_extra();
    let (first, cur) = st.snapshot_first(extra, SNAPSHOT_PART_ROWS);
    (rx, first.to_string(), cur)
}

/// How long a viewer's Close may take at shutdown.
const CLOSE_WAIT: Duration = Duration::from_millis(200);

async fn viewer(sh: Arc<Shared>, mut socket: WebSocket, _slot: ViewerSlot) {
    let (mut rx, snap, mut cursor) = join(&sh);
    let mut out = Some(snap);
    loop {
        // A send that makes no progress ends at the connection's write deadline
        // (super::net::WRITE_DEADLINE): a viewer that never reads is disconnected.
        if let Some(text) = out.take() {
            // And one frame must be taken whole within the deadline: a viewer whose
            // socket takes it in drips is cut off too.
            let sent = tokio::time::timeout(
                super::net::WRITE_DEADLINE,
                socket.send(Message::Text(text.into())),
            )
            .await;
            if !matches!(sent, Ok(Ok(()))) {
                break;
            }
        }
        if sh.shutdown.is_cancelled() {
            let _ = tokio::time::timeout(CLOSE_WAIT, socket.send(Message::Close(None))).await;
            break;
        }
        // The rest of the snapshot, part by part, before the frames that came since.
        if let Some(cur) = &mut cursor {
            let part = sh
                .lock()
                .snapshot_next(cur, SNAPSHOT_PART_ROWS)
                .map(|v| v.to_string());
            match part {
                Some(p) => {
                    out = Some(p);
                    continue;
                }
                None => cursor = None,
            }
        }
        tokio::select! {
            biased;
            () = sh.shutdown.cancelled() => {
                let _ = tokio::time::timeout(CLOSE_WAIT, socket.send(Message::Close(None))).await;
                break;
            }
            msg = rx.recv() => match msg {
                Ok(frame) if &*frame == RESYNC => {
                    let (rx2, snap, cur) = join(&sh);
                    rx = rx2;
                    out = Some(snap);
                    cursor = cur;
                }
                Ok(frame) => out = Some(frame.to_string()),
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    sh.stats.frames_lost.fetch_add(n, Ordering::Relaxed);
                    let (rx2, snap, cur) = join(&sh);
                    rx = rx2;
                    out = Some(snap);
                    cursor = cur;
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn control_and_replay_requests_parse_or_say_what_is_allowed() {
        assert_eq!(
            parse_control(br#"{"action":"stop"}"#),
            Ok(ControlAction::Stop)
        );
        assert_eq!(
            parse_control(br#"{"action":"vent","text":null}"#),
            Ok(ControlAction::Vent)
        );
        assert_eq!(
            parse_control(b"{\"action\":\"note\",\"text\":\" a\\u001b[31mb \"}"),
            Ok(ControlAction::Note("a\\u{1b}[31mb".into()))
        );
        for bad in [
            &b""[..],
            b"{",
            b"[]",
            br#"{"action":1}"#,
            br#"{"action":"note","text":"   "}"#,
        ] {
            assert!(
                parse_control(bad).is_err(),
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
        let e = parse_control(b"{\"action\":\"\\u001b]0;x\"}").unwrap_err();
        assert!(!e.contains('\u{1b}'), "{e:?}");
        assert_eq!(
            parse_replay(br#"{"action":"seek","value":3.5}"#),
            Ok(ReplayCmd::Seek(3.5))
        );
        assert!(parse_replay(br#"{"action":"speed","value":1000}"#).is_err());
        assert!(parse_replay(br#"{"action":"seek","value":"NaN"}"#).is_err());
        assert!(parse_replay(br#"{"action":"seek","value":1e400}"#).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(crate::live::fuzz_cases()))]

        /// Any body: no panic; a note is escaped and bounded; a command is in range.
        #[test]
        fn any_body_is_parsed_or_refused_safely(body in proptest::collection::vec(any::<u8>(), 0..200),
                                               text in "\\PC{0,40}|[\\x00-\\x1f\\x7f-\\u{9f}]{0,10}") {
            if let Ok(ControlAction::Note(n)) = parse_control(&body) {
                prop_assert!(!n.chars().any(char::is_control));
            }
            let req = serde_json::json!({"action": "note", "text": text}).to_string();
            match parse_control(req.as_bytes()) {
                Ok(ControlAction::Note(n)) => {
                    prop_assert!(!n.chars().any(char::is_control), "{n:?}");
                    prop_assert!(n.chars().count() <= 10 * MAX_NOTE_CHARS);
                }
                Ok(other) => prop_assert!(false, "{other:?}"),
                Err(e) => prop_assert!(text.trim().is_empty(), "{e}"),
            }
            if let Ok(cmd) = parse_replay(&body) {
                match cmd {
                    ReplayCmd::Speed(s) => prop_assert!((SPEED_RANGE.0..=SPEED_RANGE.1).contains(&s)),
                    ReplayCmd::Seek(t) => prop_assert!(t.is_finite()),
                    ReplayCmd::Pause | ReplayCmd::Play => {}
                }
            }
        }
    }
}

//! `--foxglove [ADDR]`: the run's topics on a Foxglove WebSocket (the `foxglove.websocket.v1`
//! protocol, which the `foxglove` SDK names `foxglove.sdk.v1`), so that Foxglove and
//! Lichtblick connect to a live run.
//!
//! The protocol is implemented on the same axum server as the page, behind the same
//! guard (Host and Origin, [`super::guard`]), rather than with the `foxglove` SDK crate:
//! the SDK binds its own listener and completes the WebSocket handshake itself, with no
//! hook where a request's `Host` and `Origin` could be checked (docs/LIVE.md has the
//! evaluation and its figures). What it speaks:
//!
//! - the subprotocol `foxglove.websocket.v1` or `foxglove.sdk.v1` (refused without one);
//! - on connect `serverInfo` (capabilities `time`, `parameters` and, with control,
//!   `services`; the run's settings as its `metadata`), one `advertise` with every
//!   recorded topic (JSON messages with their JSON Schemas, as in the recordings) and,
//!   with control, `advertiseServices` (Stop, Vent, a note);
//! - the client's `subscribe` and `unsubscribe`; each message as a binary frame: opcode
//!   0x01, the subscription id (u32 LE), the log time (u64 LE, ns since 1970), the JSON
//!   payload. A client that subscribes to `/log` first gets the last [`RECENT_LOGS`] lines
//!   (a late joiner sees how the run started);
//! - `time` (opcode 0x02, u64 LE): the run's clock on the messages' time base (the log
//!   time the run has reached), every [`TIME_PERIOD`] while it moves and once at the end;
//! - `getParameters` → `parameterValues`: the run's settings, read-only (`setParameters`
//!   answers with the values unchanged and a warning `status`);
//! - with control, service calls (opcode 0x02: service id, call id, encoding, payload) in
//!   JSON, `{"token": …}` (and `"text"` for a note): the token printed at start, as the
//!   page's control needs; answered with a service call response (opcode 0x03) or a
//!   `serviceCallFailure`.

use super::{
    guard::Guard,
    net::{guarded, reserve, Conn, GuardState},
    server::{bind, parse_control, serve, Control, StartError, BROADCAST_FRAMES, RUNTIME_GRACE},
    token_matches, NoteInbox,
};
use axum::{
    extract::{
        ws::{Message, WebSocket, WebSocketUpgrade},
        ConnectInfo, State,
    },
    http::StatusCode,
    response::{IntoResponse, Response},
    routing::get,
    Router,
};
use pumpbench_host_core::{
    events::{LogLevel, LogLine, RunEvent, Subscriber},
    topics::{Topic, MESSAGE_ENCODING, SCHEMA_ENCODING},
    Nanos,
};
use serde_json::{json, Value};
use std::{
    collections::{BTreeMap, HashMap, VecDeque},
    net::SocketAddr,
    sync::{
        atomic::{AtomicU64, Ordering},
        Arc, Mutex,
    },
    time::Duration,
};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

/// The WebSocket subprotocol (the protocol's own name).
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// The same protocol under the name Foxglove's SDK and its current app use.
pub const SUBPROTOCOL_SDK: &str = "foxglove.sdk.v1";
/// Opcode of a message data frame (server → client).
pub const OP_MESSAGE_DATA: u8 = 0x01;
/// Opcode of a time frame (server → client).
pub const OP_TIME: u8 = 0x02;
/// Opcode of a service call response (server → client).
pub const OP_SERVICE_CALL_RESPONSE: u8 = 0x03;
/// Opcode of a service call request (client → server).
pub const OP_SERVICE_CALL_REQUEST: u8 = 0x02;
/// Events queued between the run and the encoder.
pub const QUEUE: usize = 8192;
/// Subscriptions one client may hold.
pub const MAX_SUBSCRIPTIONS: usize = 256;
/// Clients at once.
pub const MAX_CLIENTS: u64 = 16;
/// `/log` lines kept for clients that subscribe later.
pub const RECENT_LOGS: usize = 200;
/// A `time` frame at most this often.
pub const TIME_PERIOD: Duration = Duration::from_millis(100);
/// The only encoding of service requests and responses.
pub const SERVICE_ENCODING: &str = "json";

/// The services (with control): id, name, the control action.
pub const SERVICES: [(u32, &str, &str); 3] = [
    (1, "/pumpbench/stop", "stop"),
    (2, "/pumpbench/vent", "vent"),
    (3, "/pumpbench/note", "note"),
];

/// The channel id of a topic.
pub fn channel_id(t: Topic) -> u32 {
    t.index() as u32 + 1
}

/// The `advertise` message: every topic, with its schema.
pub fn advertise() -> Value {
    let channels: Vec<Value> = Topic::ALL
        .iter()
        .map(|t| {
            json!({
                "id": channel_id(*t),
                "topic": t.name(),
                "encoding": MESSAGE_ENCODING,
                "schemaName": t.schema_name(),
                "schema": t.json_schema().to_string(),
                "schemaEncoding": SCHEMA_ENCODING,
            })
        })
        .collect();
    json!({"op": "advertise", "channels": channels})
}

/// The `advertiseServices` message: Stop, Vent and a note, with their JSON Schemas.
pub fn advertise_services() -> Value {
    let token = json!({"type": "string", "description": "The live control token printed at start (`live control token: …`)."});
    let response = json!({
        "type": "object",
        "properties": {
            "ok": {"type": "boolean", "description": "The request was carried out."},
            "action": {"type": "string", "description": "What was done: stop, vent or note."},
        },
        "required": ["ok", "action"],
    });
    let services: Vec<Value> = SERVICES
        .iter()
        .map(|(id, name, action)| {
            let request = if *action == "note" {
                json!({
                    "type": "object",
                    "description": "A note for the recording's /log, at the run time it is taken.",
                    "properties": {
                        "token": token,
                        "text": {"type": "string", "minLength": 1, "maxLength": super::server::MAX_NOTE_CHARS},
                    },
                    "required": ["token", "text"],
                })
            } else {
                json!({
                    "type": "object",
                    "description": "Ends the run as Ctrl-C does: Stop, Vent, finish the file (exit code 130).",
                    "properties": {"token": token},
                    "required": ["token"],
                })
            };
            let ty = format!("pumpbench.{}", capitalised(action));
            let part = |schema: &Value, which: &str| {
                json!({
                    "encoding": SERVICE_ENCODING,
                    "schemaName": format!("{ty}{which}"),
                    "schemaEncoding": SCHEMA_ENCODING,
                    "schema": schema.to_string(),
                })
            };
            json!({
                "id": id,
                "name": name,
                "type": ty,
                "request": part(&request, "Request"),
                "response": part(&response, "Response"),
                "requestSchema": request.to_string(),
                "responseSchema": response.to_string(),
            })
        })
        .collect();
    json!({"op": "advertiseServices", "services": services})
}

fn capitalised(s: &str) -> String {
    let mut c = s.chars();
    c.next()
        .map(|f| f.to_ascii_uppercase().to_string() + c.as_str())
        .unwrap_or_default()
}

/// The `serverInfo` message: capabilities, and the run's settings as metadata.
pub fn server_info(settings: &BTreeMap<String, String>, services: bool) -> Value {
    let mut caps = vec!["time", "parameters"];
    let mut encodings: Vec<&str> = Vec::new();
    if services {
        caps.push("services");
        encodings.push(SERVICE_ENCODING);
    }
    let mut metadata: BTreeMap<String, String> = settings.clone();
    metadata.insert("pumpbench".into(), env!("CARGO_PKG_VERSION").into());
    json!({
        "op": "serverInfo",
        "name": "pumpbench",
        "capabilities": caps,
        "supportedEncodings": encodings,
        "metadata": metadata,
        "sessionId": Nanos::now_unix().0.to_string(),
    })
}

/// A setting as a parameter value: a number or a boolean where the text is one, else the
/// text.
pub fn parameter_value(text: &str) -> Value {
    let t = text.trim();
    if let Ok(b) = t.parse::<bool>() {
        return Value::Bool(b);
    }
    match t.parse::<f64>() {
        Ok(x) if x.is_finite() => json!(x),
        _ => Value::String(text.to_string()),
    }
}

/// The run's settings as parameters (`{"name", "value"}`), sorted by name.
pub fn parameters(settings: &BTreeMap<String, String>) -> Vec<Value> {
    settings
        .iter()
        .map(|(k, v)| json!({"name": k, "value": parameter_value(v)}))
        .collect()
}

/// An event's topic and JSON payload, as the recording holds it (None: not recorded).
pub fn encode(log_time: Nanos, ev: &RunEvent) -> Option<(Topic, Vec<u8>)> {
    ev.encode_json(log_time)
}

/// A message data frame.
pub fn data_frame(subscription: u32, log_time: Nanos, payload: &[u8]) -> Vec<u8> {
    let mut f = Vec::with_capacity(13 + payload.len());
    f.push(OP_MESSAGE_DATA);
    f.extend_from_slice(&subscription.to_le_bytes());
    f.extend_from_slice(&log_time.0.to_le_bytes());
    f.extend_from_slice(payload);
    f
}

/// A time frame.
pub fn time_frame(t: Nanos) -> Vec<u8> {
    let mut f = Vec::with_capacity(9);
    f.push(OP_TIME);
    f.extend_from_slice(&t.0.to_le_bytes());
    f
}

/// A service call request from a client.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceCall<'a> {
    /// The service's id.
    pub service: u32,
    /// The client's id of the call (echoed back).
    pub call: u32,
    /// The payload's encoding.
    pub encoding: &'a str,
    /// The request.
    pub payload: &'a [u8],
}

/// Why a frame is not a service call.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CallError {
    /// Too short for the ids: nothing to answer.
    Unanswerable,
    /// The ids, but a bad encoding field: a failure to answer.
    Malformed {
        /// The service's id.
        service: u32,
        /// The call's id.
        call: u32,
    },
}

/// Parses a client's binary frame as a service call request (opcode 0x02, service id,
/// call id, encoding length, encoding, payload; integers u32 LE).
pub fn parse_service_call(frame: &[u8]) -> Result<ServiceCall<'_>, CallError> {
    let u32_at = |i: usize| -> Option<u32> {
        frame
            .get(i..i + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    };
    if frame.first() != Some(&OP_SERVICE_CALL_REQUEST) {
        return Err(CallError::Unanswerable);
    }
    let (Some(service), Some(call)) = (u32_at(1), u32_at(5)) else {
        return Err(CallError::Unanswerable);
    };
    let bad = CallError::Malformed { service, call };
    let len = u32_at(9).ok_or(bad.clone())? as usize;
    let enc_end = 13usize.checked_add(len).ok_or(bad.clone())?;
    let encoding = frame
        .get(13..enc_end)
        .and_then(|b| std::str::from_utf8(b).ok())
        .ok_or(bad)?;
    Ok(ServiceCall {
        service,
        call,
        encoding,
        payload: &frame[enc_end..],
    })
}

/// A service call response frame.
pub fn service_response_frame(service: u32, call: u32, payload: &[u8]) -> Vec<u8> {
    let mut f = Vec::with_capacity(13 + SERVICE_ENCODING.len() + payload.len());
    f.push(OP_SERVICE_CALL_RESPONSE);
    f.extend_from_slice(&service.to_le_bytes());
    f.extend_from_slice(&call.to_le_bytes());
    f.extend_from_slice(&(SERVICE_ENCODING.len() as u32).to_le_bytes());
    f.extend_from_slice(SERVICE_ENCODING.as_bytes());
    f.extend_from_slice(payload);
    f
}

/// A `serviceCallFailure` message.
pub fn service_failure(service: u32, call: u32, why: &str) -> Value {
    json!({"op": "serviceCallFailure", "serviceId": service, "callId": call, "message": why})
}

/// A service call's request body.
#[derive(Debug, serde::Deserialize)]
struct CallBody {
    #[serde(default)]
    token: Option<String>,
    #[serde(default)]
    text: Option<String>,
}

/// Carries out a service call with the page's rules (the token, the note's length and
/// escaping): the response's JSON, or why it was refused.
pub fn answer_call(control: Option<&Control>, call: &ServiceCall<'_>) -> Result<Value, String> {
    let Some(c) = control else {
        return Err("control is off: start the run with --live-control".into());
    };
    let Some((_, _, action)) = SERVICES.iter().find(|(id, _, _)| *id == call.service) else {
        return Err(format!(
            "no service {}; the services are 1 stop, 2 vent, 3 note",
            call.service
        ));
    };
    if call.encoding != SERVICE_ENCODING {
        return Err(format!(
            "encoding {:?}: the services take json",
            super::escape_text(call.encoding, 40)
        ));
    }
    let Ok(body) = serde_json::from_slice::<CallBody>(call.payload) else {
        return Err("expected JSON {\"token\": …} (and \"text\" for a note)".into());
    };
    if !token_matches(body.token.as_deref().unwrap_or(""), &c.token) {
        return Err(
            "a control call needs the token printed at start (field \"token\" of the request)"
                .into(),
        );
    }
    let req = json!({"action": action, "text": body.text}).to_string();
    let parsed = parse_control(req.as_bytes())?;
    let name = c.apply(parsed, "Foxglove")?;
    Ok(json!({"ok": true, "action": name}))
}

/// One encoded message for the clients; `seq` numbers them in the order encoded.
#[derive(Debug, Clone)]
struct Encoded {
    seq: u64,
    channel: u32,
    log_time: Nanos,
    payload: Arc<[u8]>,
}

/// What the encoder hands the clients.
#[derive(Debug, Clone)]
enum Out {
    Message(Encoded),
    Time(Nanos),
}

/// The run's subscriber for the Foxglove server: queues events (drops counted), and,
/// with control, hands the notes of service calls back to the bus.
pub struct FoxgloveSubscriber {
    tx: tokio::sync::mpsc::Sender<(Nanos, RunEvent)>,
    dropped: Arc<AtomicU64>,
    notes: Option<NoteInbox>,
}

impl Subscriber for FoxgloveSubscriber {
    fn on_event(&mut self, log_time: Nanos, ev: &RunEvent) {
        if ev.topic().is_some() && self.tx.try_send((log_time, ev.clone())).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn poll_injected(&mut self) -> Option<RunEvent> {
        let text = self.notes.as_ref()?.pop()?;
        Some(RunEvent::Log(LogLine {
            t_s: f64::NAN,
            level: LogLevel::Info,
            message: format!("note: {text}"),
            name: "pumpbench.live".into(),
        }))
    }
}

struct FoxShared {
    tx: broadcast::Sender<Out>,
    clients: AtomicU64,
    lost: AtomicU64,
    shutdown: CancellationToken,
    info: String,
    parameters: Vec<Value>,
    control: Option<Control>,
    /// The last [`RECENT_LOGS`] `/log` messages (pushed before they are broadcast).
    recent_logs: Mutex<VecDeque<Encoded>>,
    /// The last time sent (0: none yet).
    time: AtomicU64,
    refused: Arc<AtomicU64>,
}

/// How to start the Foxglove server.
#[derive(Debug, Clone)]
pub struct FoxgloveOptions {
    /// Where to listen.
    pub addr: SocketAddr,
    /// Who may connect (a Foxglove web app's origin must be on it).
    pub guard: Guard,
    /// The run's settings (`run_config`): `serverInfo`'s metadata and the parameters.
    pub settings: BTreeMap<String, String>,
    /// With `--live-control`: the services (the page's token and the run's cancel).
    pub control: Option<Control>,
}

/// A running Foxglove WebSocket server.
pub struct FoxgloveServer {
    addr: SocketAddr,
    shutdown: CancellationToken,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Events the run could not queue.
    pub dropped: Arc<AtomicU64>,
    /// Requests the guard refused, and refused service calls.
    pub refused: Arc<AtomicU64>,
}

impl FoxgloveServer {
    /// Binds and serves on a thread of its own.
    pub fn start(
        opts: FoxgloveOptions,
    ) -> Result<(FoxgloveServer, FoxgloveSubscriber), StartError> {
        let (listener, local) = bind(opts.addr)?;
        let (etx, erx) = tokio::sync::mpsc::channel::<(Nanos, RunEvent)>(QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        let (btx, _) = broadcast::channel(BROADCAST_FRAMES * 16);
        let shutdown = CancellationToken::new();
        let refused = Arc::new(AtomicU64::new(0));
        let notes = opts.control.as_ref().map(|c| c.notes.clone());
        let shared = Arc::new(FoxShared {
            tx: btx,
            clients: AtomicU64::new(0),
            lost: AtomicU64::new(0),
            shutdown: shutdown.clone(),
            info: server_info(&opts.settings, opts.control.is_some()).to_string(),
            parameters: parameters(&opts.settings),
            control: opts.control,
            recent_logs: Mutex::new(VecDeque::with_capacity(RECENT_LOGS)),
            time: AtomicU64::new(0),
            refused: refused.clone(),
        });
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(StartError::Runtime)?;
        let app = guarded(
            Router::new()
                .route("/", get(upgrade))
                .with_state(shared.clone()),
            Arc::new(GuardState {
                guard: opts.guard,
                refused: refused.clone(),
                name: "foxglove websocket",
            }),
        );
        let stop = shutdown.clone();
        let thread = std::thread::Builder::new()
            .name("pumpbench-foxglove".into())
            .spawn(move || {
                rt.block_on(async move {
                    let encoder = async {
                        encode_events(&shared, erx).await;
                        // The run is over: let the clients take the last messages.
                        tokio::time::sleep(Duration::from_millis(300)).await;
                        stop.cancel();
                    };
                    tokio::join!(serve(listener, app, stop.clone()), encoder);
                });
                rt.shutdown_timeout(RUNTIME_GRACE);
            })
            .map_err(StartError::Runtime)?;
        Ok((
            FoxgloveServer {
                addr: local,
                shutdown,
                thread: Some(thread),
                dropped: dropped.clone(),
                refused,
            },
            FoxgloveSubscriber {
                tx: etx,
                dropped,
                notes,
            },
        ))
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Waits (up to 2 s of wall-clock time, after the run) for the last messages to go
    /// out, then closes (at most [`FINISH_BOUND`] in all, whatever the clients do); with
    /// `hurry` cancelled (a signal) it does not wait for them.
    #[allow(clippy::disallowed_methods)] // a bounded wall-clock wait at shutdown
    pub fn finish(mut self, hurry: &CancellationToken) {
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while !self.shutdown.is_cancelled()
            && !hurry.is_cancelled()
            && std::time::Instant::now() < deadline
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        self.shutdown.cancel();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for FoxgloveServer {
    fn drop(&mut self) {
        self.shutdown.cancel();
    }
}

/// Encodes the run's events for the clients until the run ends: each message (a `/log`
/// line kept for late joiners first), and the time the run's messages have reached, at
/// most every [`TIME_PERIOD`] and once at the end.
async fn encode_events(sh: &FoxShared, mut erx: tokio::sync::mpsc::Receiver<(Nanos, RunEvent)>) {
    let mut seq = 0u64;
    let mut latest = 0u64;
    let mut tick = tokio::time::interval(TIME_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let send_time = |latest: u64| {
        if latest != 0 && sh.time.swap(latest, Ordering::AcqRel) != latest {
            let _ = sh.tx.send(Out::Time(Nanos(latest)));
        }
    };
    loop {
        tokio::select! {
            ev = erx.recv() => {
                let Some((t, ev)) = ev else { break };
                let Some((topic, p)) = encode(t, &ev) else { continue };
                seq += 1;
                let e = Encoded {
                    seq,
                    channel: channel_id(topic),
                    log_time: t,
                    payload: p.into(),
                };
                if topic == Topic::Log {
                    let mut q = sh.recent_logs.lock().unwrap_or_else(|p| p.into_inner());
                    if q.len() == RECENT_LOGS {
                        q.pop_front();
                    }
                    q.push_back(e.clone());
                }
                latest = latest.max(t.0);
                let _ = sh.tx.send(Out::Message(e));
            }
            _ = tick.tick() => send_time(latest),
        }
    }
    send_time(latest);
}

/// The longest a Foxglove server's `finish` takes: the clients' last messages (2 s),
/// [`super::net::SHUTDOWN_GRACE`] and the runtime's grace.
pub const FINISH_BOUND: Duration = Duration::from_millis(3500);

/// One client's place among the [`MAX_CLIENTS`], taken before the upgrade.
struct ClientSlot(Arc<FoxShared>);

impl Drop for ClientSlot {
    fn drop(&mut self) {
        self.0.clients.fetch_sub(1, Ordering::AcqRel);
    }
}

async fn upgrade(
    State(sh): State<Arc<FoxShared>>,
    ConnectInfo(conn): ConnectInfo<Conn>,
    up: WebSocketUpgrade,
) -> Response {
    let up = up.protocols([SUBPROTOCOL, SUBPROTOCOL_SDK]);
    if up.selected_protocol().is_none() {
        return (
            StatusCode::BAD_REQUEST,
            format!(
                "this is a Foxglove WebSocket: offer the subprotocol {SUBPROTOCOL} or {SUBPROTOCOL_SDK}"
            ),
        )
            .into_response();
    }
    if !reserve(&sh.clients, MAX_CLIENTS) {
        return (StatusCode::SERVICE_UNAVAILABLE, "too many clients").into_response();
    }
    let slot = ClientSlot(sh.clone());
    conn.upgrading();
    up.max_message_size(256 * 1024)
        .on_upgrade(move |s| client(sh, s, slot))
}

/// One client's subscriptions: subscription id → channel, and for a `/log` subscription
/// the last message it already got from the kept lines.
#[derive(Debug, Default)]
pub struct ClientSubs {
    subs: HashMap<u32, u32>,
    seen_upto: HashMap<u32, u64>,
}

impl ClientSubs {
    /// The channel of a subscription.
    pub fn channel(&self, subscription: u32) -> Option<u32> {
        self.subs.get(&subscription).copied()
    }
    /// No subscriptions.
    pub fn is_empty(&self) -> bool {
        self.subs.is_empty()
    }
    /// How many subscriptions.
    pub fn len(&self) -> usize {
        self.subs.len()
    }
}

/// What a client's text message asks the server to send.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// A JSON text message.
    Text(Value),
    /// The kept `/log` lines, on this subscription.
    RecentLogs(u32),
}

/// The `parameterValues` for `names` (all when empty), echoing the request's `id`.
fn parameter_values(params: &[Value], names: &[&str], id: Option<&Value>) -> Value {
    let chosen: Vec<&Value> = params
        .iter()
        .filter(|p| names.is_empty() || names.iter().any(|n| p["name"] == *n))
        .collect();
    let mut v = json!({"op": "parameterValues", "parameters": chosen});
    if let Some(id) = id.filter(|i| i.is_string()) {
        v["id"] = id.clone();
    }
    v
}

/// Applies one client text message (any text: from the network) to its subscriptions;
/// what to send back.
pub fn on_client_text(text: &str, st: &mut ClientSubs, params: &[Value]) -> Vec<Reply> {
    let Ok(v) = serde_json::from_str::<Value>(text) else {
        return Vec::new();
    };
    let list = |key: &str| -> Vec<Value> {
        v.get(key)
            .and_then(Value::as_array)
            .cloned()
            .unwrap_or_default()
    };
    let mut out = Vec::new();
    match v.get("op").and_then(Value::as_str) {
        Some("subscribe") => {
            for s in list("subscriptions") {
                let id = s.get("id").and_then(Value::as_u64);
                let ch = s.get("channelId").and_then(Value::as_u64);
                let (Some(Ok(id)), Some(Ok(ch))) = (id.map(u32::try_from), ch.map(u32::try_from))
                else {
                    continue;
                };
                let valid = Topic::ALL.iter().any(|t| channel_id(*t) == ch);
                if valid && (st.subs.len() < MAX_SUBSCRIPTIONS || st.subs.contains_key(&id)) {
                    st.subs.insert(id, ch);
                    st.seen_upto.remove(&id);
                    if ch == channel_id(Topic::Log) {
                        out.push(Reply::RecentLogs(id));
                    }
                }
            }
        }
        Some("unsubscribe") => {
            for id in list("subscriptionIds").iter().filter_map(Value::as_u64) {
                if let Ok(id) = u32::try_from(id) {
                    st.subs.remove(&id);
                    st.seen_upto.remove(&id);
                }
            }
        }
        Some("getParameters") => {
            let names = list("parameterNames");
            let names: Vec<&str> = names.iter().filter_map(Value::as_str).collect();
            out.push(Reply::Text(parameter_values(params, &names, v.get("id"))));
        }
        Some("setParameters") => {
            let asked = list("parameters");
            let names: Vec<&str> = asked
                .iter()
                .filter_map(|p| p.get("name").and_then(Value::as_str))
                .collect();
            if !names.is_empty() {
                out.push(Reply::Text(parameter_values(params, &names, v.get("id"))));
            }
            out.push(Reply::Text(json!({
                "op": "status",
                "level": 1,
                "message": "the parameters are the run's settings and are read-only",
            })));
        }
        _ => {}
    }
    out
}

/// Sends one message within the write deadline; false: the client is gone or stalled.
async fn send(socket: &mut WebSocket, m: Message) -> bool {
    matches!(
        tokio::time::timeout(super::net::WRITE_DEADLINE, socket.send(m)).await,
        Ok(Ok(()))
    )
}

async fn client(sh: Arc<FoxShared>, mut socket: WebSocket, _slot: ClientSlot) {
    let mut rx = sh.tx.subscribe();
    let mut hello = vec![sh.info.clone(), advertise().to_string()];
    if sh.control.is_some() {
        hello.push(advertise_services().to_string());
    }
    for h in hello {
        if !send(&mut socket, Message::Text(h.into())).await {
            return;
        }
    }
    let now = sh.time.load(Ordering::Acquire);
    if now != 0 && !send(&mut socket, Message::Binary(time_frame(Nanos(now)).into())).await {
        return;
    }
    let mut st = ClientSubs::default();
    loop {
        tokio::select! {
            biased;
            () = sh.shutdown.cancelled() => {
                let _ = tokio::time::timeout(
                    Duration::from_millis(200),
                    socket.send(Message::Close(None)),
                )
                .await;
                break;
            }
            m = rx.recv() => match m {
                Ok(Out::Message(e)) => {
                    let mut frames = Vec::new();
                    for (sub, ch) in &st.subs {
                        let seen = st.seen_upto.get(sub).copied().unwrap_or(0);
                        if *ch == e.channel && e.seq > seen {
                            frames.push(data_frame(*sub, e.log_time, &e.payload));
                        }
                    }
                    for f in frames {
                        if !send(&mut socket, Message::Binary(f.into())).await {
                            return;
                        }
                    }
                }
                Ok(Out::Time(t)) => {
                    if !send(&mut socket, Message::Binary(time_frame(t).into())).await {
                        return;
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    sh.lost.fetch_add(n, Ordering::Relaxed);
                }
                Err(broadcast::error::RecvError::Closed) => break,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Text(t))) => {
                    for r in on_client_text(t.as_str(), &mut st, &sh.parameters) {
                        let ok = match r {
                            Reply::Text(v) => send(&mut socket, Message::Text(v.to_string().into())).await,
                            Reply::RecentLogs(sub) => send_recent_logs(&sh, &mut socket, &mut st, sub).await,
                        };
                        if !ok {
                            return;
                        }
                    }
                }
                Some(Ok(Message::Binary(b))) => {
                    if let Some(m) = on_service_call(&sh, &b) {
                        if !send(&mut socket, m).await {
                            return;
                        }
                    }
                }
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
        }
    }
}

/// The kept `/log` lines on a new subscription; later copies of them from the broadcast
/// are skipped.
async fn send_recent_logs(
    sh: &FoxShared,
    socket: &mut WebSocket,
    st: &mut ClientSubs,
    sub: u32,
) -> bool {
    let kept: Vec<Encoded> = sh
        .recent_logs
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .iter()
        .cloned()
        .collect();
    if let Some(last) = kept.last() {
        st.seen_upto.insert(sub, last.seq);
    }
    for e in kept {
        if !send(
            socket,
            Message::Binary(data_frame(sub, e.log_time, &e.payload).into()),
        )
        .await
        {
            return false;
        }
    }
    true
}

/// A client's binary frame: a service call's answer (None: nothing to answer).
fn on_service_call(sh: &FoxShared, frame: &[u8]) -> Option<Message> {
    let refused = |service, call, why: &str| {
        sh.refused.fetch_add(1, Ordering::Relaxed);
        Some(Message::Text(
            service_failure(service, call, why).to_string().into(),
        ))
    };
    match parse_service_call(frame) {
        Err(CallError::Unanswerable) => None,
        Err(CallError::Malformed { service, call }) => refused(
            service,
            call,
            "malformed service call (encoding length and encoding)",
        ),
        Ok(c) => match answer_call(sh.control.as_ref(), &c) {
            Ok(v) => Some(Message::Binary(
                service_response_frame(c.service, c.call, v.to_string().as_bytes()).into(),
            )),
            Err(why) => refused(c.service, c.call, &why),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn every_topic_is_advertised_with_a_schema() {
        let a = advertise();
        let ch = a["channels"].as_array().unwrap();
        assert_eq!(ch.len(), Topic::COUNT);
        for c in ch {
            let schema: Value = serde_json::from_str(c["schema"].as_str().unwrap()).unwrap();
            assert!(schema.is_object(), "{c}");
            assert_eq!(c["encoding"], "json");
        }
    }

    #[test]
    fn subscriptions_follow_the_client_and_ignore_garbage() {
        let mut st = ClientSubs::default();
        let log = channel_id(Topic::Log);
        let r = on_client_text(
            &format!(
                r#"{{"op":"subscribe","subscriptions":[{{"id":7,"channelId":4}},{{"id":8,"channelId":999}},{{"id":9,"channelId":{log}}}]}}"#
            ),
            &mut st,
            &[],
        );
        assert_eq!(st.channel(7), Some(4));
        assert_eq!(st.channel(8), None, "no such channel");
        assert_eq!(
            r,
            vec![Reply::RecentLogs(9)],
            "a /log subscriber gets the kept lines"
        );
        for junk in [
            "",
            "{",
            "[]",
            r#"{"op":"subscribe","subscriptions":"x"}"#,
            r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":4}]}"#,
            r#"{"op":"getParameters","parameterNames":7}"#,
            "\u{0}",
        ] {
            let _ = on_client_text(junk, &mut st, &[]);
        }
        let _ = on_client_text(
            r#"{"op":"unsubscribe","subscriptionIds":[7, 9]}"#,
            &mut st,
            &[],
        );
        assert!(st.is_empty());
    }

    #[test]
    fn frames_are_opcode_then_little_endian_fields() {
        let f = data_frame(0x0102_0304, Nanos(5), b"{}");
        assert_eq!(f[0], 1);
        assert_eq!(&f[1..5], &[4, 3, 2, 1]);
        assert_eq!(&f[5..13], &5u64.to_le_bytes());
        assert_eq!(&f[13..], b"{}");
        let t = time_frame(Nanos(0x0102_0304_0506_0708));
        assert_eq!(t.len(), 9);
        assert_eq!(t[0], 2);
        assert_eq!(&t[1..], &0x0102_0304_0506_0708u64.to_le_bytes());
        let r = service_response_frame(3, 9, b"{\"ok\":true}");
        assert_eq!(r[0], 3);
        assert_eq!(&r[1..5], &3u32.to_le_bytes());
        assert_eq!(&r[5..9], &9u32.to_le_bytes());
        assert_eq!(&r[9..13], &4u32.to_le_bytes());
        assert_eq!(&r[13..17], b"json");
        assert_eq!(&r[17..], b"{\"ok\":true}");
    }

    fn settings() -> BTreeMap<String, String> {
        [
            ("freq_hz", "5"),
            ("p0_kpa", "50"),
            ("clock", "virtual"),
            ("sequence", "[5,1,3,2,6,4]"),
            ("lossless", "true"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
    }

    #[test]
    fn the_settings_are_read_only_parameters_and_the_metadata() {
        let params = parameters(&settings());
        let mut st = ClientSubs::default();
        let all = on_client_text(
            r#"{"op":"getParameters","parameterNames":[],"id":"a"}"#,
            &mut st,
            &params,
        );
        let Reply::Text(v) = &all[0] else {
            panic!("{all:?}")
        };
        assert_eq!(v["op"], "parameterValues");
        assert_eq!(v["id"], "a");
        let got: BTreeMap<String, Value> = v["parameters"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p["name"].as_str().unwrap().to_string(), p["value"].clone()))
            .collect();
        assert_eq!(got.len(), 5);
        assert_eq!(got["freq_hz"], json!(5.0));
        assert_eq!(got["clock"], json!("virtual"));
        assert_eq!(got["lossless"], json!(true));
        assert_eq!(got["sequence"], json!("[5,1,3,2,6,4]"));
        let some = on_client_text(
            r#"{"op":"getParameters","parameterNames":["p0_kpa","nope"]}"#,
            &mut st,
            &params,
        );
        let Reply::Text(v) = &some[0] else {
            panic!("{some:?}")
        };
        assert_eq!(v["parameters"], json!([{"name": "p0_kpa", "value": 50.0}]));
        assert!(v.get("id").is_none());
        let set = on_client_text(
            r#"{"op":"setParameters","parameters":[{"name":"p0_kpa","value":80}],"id":"s"}"#,
            &mut st,
            &params,
        );
        assert_eq!(set.len(), 2, "{set:?}");
        let (Reply::Text(vals), Reply::Text(status)) = (&set[0], &set[1]) else {
            panic!("{set:?}")
        };
        assert_eq!(
            vals["parameters"],
            json!([{"name": "p0_kpa", "value": 50.0}]),
            "unchanged"
        );
        assert_eq!(status["op"], "status");
        assert_eq!(status["level"], 1);

        let info = server_info(&settings(), false);
        assert_eq!(info["capabilities"], json!(["time", "parameters"]));
        assert_eq!(info["metadata"]["freq_hz"], "5");
        assert_eq!(info["metadata"]["pumpbench"], env!("CARGO_PKG_VERSION"));
        let info = server_info(&settings(), true);
        assert_eq!(
            info["capabilities"],
            json!(["time", "parameters", "services"])
        );
        assert_eq!(info["supportedEncodings"], json!(["json"]));
    }

    fn call_frame(service: u32, call: u32, encoding: &str, payload: &[u8]) -> Vec<u8> {
        let mut f = vec![OP_SERVICE_CALL_REQUEST];
        f.extend_from_slice(&service.to_le_bytes());
        f.extend_from_slice(&call.to_le_bytes());
        f.extend_from_slice(&(encoding.len() as u32).to_le_bytes());
        f.extend_from_slice(encoding.as_bytes());
        f.extend_from_slice(payload);
        f
    }

    fn control() -> Control {
        Control {
            token: "0123456789abcdef0123456789abcdef".into(),
            cancel: CancellationToken::new(),
            notes: NoteInbox::default(),
        }
    }

    #[test]
    fn service_calls_need_control_the_token_and_json() {
        let c = control();
        let tok = format!(r#"{{"token":"{}"}}"#, c.token);
        let call = |frame: &[u8], ctl: Option<&Control>| {
            answer_call(ctl, &parse_service_call(frame).unwrap())
        };
        let stop = call_frame(1, 5, "json", tok.as_bytes());
        assert!(call(&stop, None).unwrap_err().contains("--live-control"));
        for bad in [
            call_frame(1, 5, "json", b"{}"),
            call_frame(
                1,
                5,
                "json",
                br#"{"token":"0123456789abcdef0123456789abcdee"}"#,
            ),
            call_frame(1, 5, "json", b"not json"),
            call_frame(1, 5, "cbor", tok.as_bytes()),
            call_frame(9, 5, "json", tok.as_bytes()),
            call_frame(3, 5, "json", tok.as_bytes()),
        ] {
            assert!(call(&bad, Some(&c)).is_err(), "{bad:?}");
        }
        assert!(!c.cancel.is_cancelled(), "nothing refused stops the run");
        assert_eq!(c.notes.pop(), None);

        let note = call_frame(
            3,
            6,
            "json",
            format!(r#"{{"token":"{}","text":"valve \u001b[2J C"}}"#, c.token).as_bytes(),
        );
        assert_eq!(
            call(&note, Some(&c)).unwrap(),
            json!({"ok": true, "action": "note"})
        );
        assert_eq!(c.notes.pop().as_deref(), Some("valve \\u{1b}[2J C"));
        assert!(!c.cancel.is_cancelled());
        assert_eq!(
            call(&stop, Some(&c)).unwrap(),
            json!({"ok": true, "action": "stop"})
        );
        assert!(c.cancel.is_cancelled());
        assert!(c
            .notes
            .pop()
            .unwrap()
            .contains("stop requested from Foxglove"));
        let c = control();
        let vent = call_frame(
            2,
            7,
            "json",
            format!(r#"{{"token":"{}"}}"#, c.token).as_bytes(),
        );
        assert_eq!(
            call(&vent, Some(&c)).unwrap(),
            json!({"ok": true, "action": "vent"})
        );
        assert!(c.cancel.is_cancelled());
    }

    #[test]
    fn short_or_malformed_calls_are_told_apart() {
        assert_eq!(parse_service_call(&[]), Err(CallError::Unanswerable));
        assert_eq!(
            parse_service_call(&[2, 1, 0, 0]),
            Err(CallError::Unanswerable)
        );
        assert_eq!(parse_service_call(&[1; 20]), Err(CallError::Unanswerable));
        let mut f = call_frame(4, 8, "json", b"{}");
        f[9..13].copy_from_slice(&u32::MAX.to_le_bytes());
        assert_eq!(
            parse_service_call(&f),
            Err(CallError::Malformed {
                service: 4,
                call: 8
            })
        );
        let ok = call_frame(4, 8, "json", b"{}");
        assert_eq!(
            parse_service_call(&ok),
            Ok(ServiceCall {
                service: 4,
                call: 8,
                encoding: "json",
                payload: b"{}"
            })
        );
    }

    #[test]
    fn the_services_are_advertised_with_their_schemas() {
        let a = advertise_services();
        let s = a["services"].as_array().unwrap();
        assert_eq!(s.len(), 3);
        for (svc, (id, name, _)) in s.iter().zip(SERVICES) {
            assert_eq!(svc["id"], id);
            assert_eq!(svc["name"], name);
            let req: Value = serde_json::from_str(svc["requestSchema"].as_str().unwrap()).unwrap();
            assert!(req["properties"]["token"].is_object(), "{svc}");
            assert_eq!(svc["request"]["encoding"], "json");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(super::super::fuzz_cases()))]
        #[test]
        fn any_client_bytes_are_answered_or_ignored_safely(
            body in proptest::collection::vec(any::<u8>(), 0..120),
            text in ".{0,120}",
        ) {
            let c = control();
            let mut frame = vec![OP_SERVICE_CALL_REQUEST];
            frame.extend_from_slice(&body);
            if let Ok(call) = parse_service_call(&frame) {
                let r = answer_call(Some(&c), &call);
                prop_assert!(r.is_err(), "no token, no call");
            }
            prop_assert!(!c.cancel.is_cancelled());
            let mut st = ClientSubs::default();
            let _ = on_client_text(&text, &mut st, &parameters(&settings()));
        }
    }
}

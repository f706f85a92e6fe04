//! `--foxglove [ADDR]`: the run's topics on a Foxglove WebSocket (the `foxglove.websocket.v1`
//! protocol), so that Foxglove and Lichtblick connect to a live run.
//!
//! The protocol is implemented on the same axum server as the page rather than with the
//! `foxglove` SDK crate (a second WebSocket stack and a large dependency tree for five
//! messages). What it speaks: the subprotocol `foxglove.websocket.v1` (refused without
//! it); on connect `serverInfo` and one `advertise` with every recorded topic (JSON
//! messages with their JSON Schemas, as in the recordings); the client's `subscribe` and
//! `unsubscribe`; each message as a binary frame: opcode 0x01, the subscription id (u32
//! LE), the log time (u64 LE, ns since 1970), the JSON payload.

use super::{
    guard::Guard,
    net::{guarded, reserve, Conn, GuardState},
    server::{bind, serve, StartError, BROADCAST_FRAMES, RUNTIME_GRACE},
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
    events::{RunEvent, Subscriber},
    topics::{Topic, MESSAGE_ENCODING, SCHEMA_ENCODING},
    Nanos,
};
use serde_json::{json, Value};
use std::{
    collections::HashMap,
    net::SocketAddr,
    sync::{
        atomic::{AtomicU64, Ordering},
        Arc,
    },
    time::Duration,
};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

/// The WebSocket subprotocol.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Opcode of a message data frame.
pub const OP_MESSAGE_DATA: u8 = 0x01;
/// Events queued between the run and the encoder.
pub const QUEUE: usize = 8192;
/// Subscriptions one client may hold.
pub const MAX_SUBSCRIPTIONS: usize = 256;
/// Clients at once.
pub const MAX_CLIENTS: u64 = 16;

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

/// One encoded message for the clients.
#[derive(Debug, Clone)]
struct Encoded {
    channel: u32,
    log_time: Nanos,
    payload: Arc<[u8]>,
}

/// The run's subscriber for the Foxglove server: queues events (drops counted).
pub struct FoxgloveSubscriber {
    tx: tokio::sync::mpsc::Sender<(Nanos, RunEvent)>,
    dropped: Arc<AtomicU64>,
}

impl Subscriber for FoxgloveSubscriber {
    fn on_event(&mut self, log_time: Nanos, ev: &RunEvent) {
        if ev.topic().is_some() && self.tx.try_send((log_time, ev.clone())).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

struct FoxShared {
    tx: broadcast::Sender<Encoded>,
    clients: AtomicU64,
    lost: AtomicU64,
    shutdown: CancellationToken,
}

/// A running Foxglove WebSocket server.
pub struct FoxgloveServer {
    addr: SocketAddr,
    shutdown: CancellationToken,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Events the run could not queue.
    pub dropped: Arc<AtomicU64>,
    /// Requests the guard refused.
    pub refused: Arc<AtomicU64>,
}

impl FoxgloveServer {
    /// Binds `addr` and serves on a thread of its own; `guard` says who may connect
    /// (a Foxglove web app's origin must be on it).
    pub fn start(
        addr: SocketAddr,
        guard: Guard,
    ) -> Result<(FoxgloveServer, FoxgloveSubscriber), StartError> {
        let (listener, local) = bind(addr)?;
        let (etx, mut erx) = tokio::sync::mpsc::channel::<(Nanos, RunEvent)>(QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        let (btx, _) = broadcast::channel(BROADCAST_FRAMES * 16);
        let shutdown = CancellationToken::new();
        let shared = Arc::new(FoxShared {
            tx: btx,
            clients: AtomicU64::new(0),
            lost: AtomicU64::new(0),
            shutdown: shutdown.clone(),
        });
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(StartError::Runtime)?;
        let refused = Arc::new(AtomicU64::new(0));
        let app = guarded(
            Router::new()
                .route("/", get(upgrade))
                .with_state(shared.clone()),
            Arc::new(GuardState {
                guard,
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
                        while let Some((t, ev)) = erx.recv().await {
                            if let Some((topic, p)) = encode(t, &ev) {
                                let _ = shared.tx.send(Encoded {
                                    channel: channel_id(topic),
                                    log_time: t,
                                    payload: p.into(),
                                });
                            }
                        }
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
            FoxgloveSubscriber { tx: etx, dropped },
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
    let up = up.protocols([SUBPROTOCOL]);
    if up.selected_protocol().is_none() {
        return (
            StatusCode::BAD_REQUEST,
            format!("this is a Foxglove WebSocket: offer the subprotocol {SUBPROTOCOL}"),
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

/// Applies one client text message to its subscriptions (subscription id → channel).
fn on_client_text(text: &str, subs: &mut HashMap<u32, u32>) {
    let Ok(v) = serde_json::from_str::<Value>(text) else {
        return;
    };
    match v.get("op").and_then(Value::as_str) {
        Some("subscribe") => {
            for s in v
                .get("subscriptions")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
            {
                let id = s.get("id").and_then(Value::as_u64);
                let ch = s.get("channelId").and_then(Value::as_u64);
                if let (Some(id), Some(ch)) = (id, ch) {
                    let valid = Topic::ALL.iter().any(|t| u64::from(channel_id(*t)) == ch);
                    if valid && subs.len() < MAX_SUBSCRIPTIONS {
                        if let (Ok(id), Ok(ch)) = (u32::try_from(id), u32::try_from(ch)) {
                            subs.insert(id, ch);
                        }
                    }
                }
            }
        }
        Some("unsubscribe") => {
            for id in v
                .get("subscriptionIds")
                .and_then(Value::as_array)
                .into_iter()
                .flatten()
                .filter_map(Value::as_u64)
            {
                if let Ok(id) = u32::try_from(id) {
                    subs.remove(&id);
                }
            }
        }
        _ => {}
    }
}

async fn client(sh: Arc<FoxShared>, mut socket: WebSocket, _slot: ClientSlot) {
    let mut rx = sh.tx.subscribe();
    let info = json!({
        "op": "serverInfo",
        "name": "pumpbench",
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {"pumpbench": env!("CARGO_PKG_VERSION")},
        "sessionId": Nanos::now_unix().0.to_string(),
    });
    let mut subs: HashMap<u32, u32> = HashMap::new();
    let hello = [info.to_string(), advertise().to_string()];
    for h in hello {
        if socket.send(Message::Text(h.into())).await.is_err() {
            return;
        }
    }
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
                Ok(e) => {
                    let mut ok = true;
                    for (sub, ch) in &subs {
                        if *ch == e.channel {
                            let f = data_frame(*sub, e.log_time, &e.payload);
                            let sent = tokio::time::timeout(
                                super::net::WRITE_DEADLINE,
                                socket.send(Message::Binary(f.into())),
                            )
                            .await;
                            if !matches!(sent, Ok(Ok(()))) {
                                ok = false;
                                break;
                            }
                        }
                    }
                    if !ok {
                        break;
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    sh.lost.fetch_add(n, Ordering::Relaxed);
                }
                Err(broadcast::error::RecvError::Closed) => break,
            },
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Text(t))) => on_client_text(t.as_str(), &mut subs),
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let mut subs = HashMap::new();
        on_client_text(
            r#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":4},{"id":8,"channelId":999}]}"#,
            &mut subs,
        );
        assert_eq!(subs.get(&7), Some(&4));
        assert!(!subs.contains_key(&8), "no such channel");
        for junk in [
            "",
            "{",
            "[]",
            r#"{"op":"subscribe","subscriptions":"x"}"#,
            "\u{0}",
        ] {
            on_client_text(junk, &mut subs);
        }
        on_client_text(r#"{"op":"unsubscribe","subscriptionIds":[7]}"#, &mut subs);
        assert!(subs.is_empty());
    }

    #[test]
    fn a_data_frame_is_opcode_id_time_payload() {
        let f = data_frame(0x0102_0304, Nanos(5), b"{}");
        assert_eq!(f[0], 1);
        assert_eq!(&f[1..5], &[4, 3, 2, 1]);
        assert_eq!(&f[5..13], &5u64.to_le_bytes());
        assert_eq!(&f[13..], b"{}");
    }
}

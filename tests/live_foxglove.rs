//! `run --foxglove`: the Foxglove WebSocket protocol (`foxglove.websocket.v1`) against
//! real `--sim` runs, with tokio-tungstenite clients — subprotocol negotiation (refused
//! without it; the SDK's name `foxglove.sdk.v1` too), `serverInfo`, the channel
//! advertisement with every recorded topic and its JSON Schema, subscriptions, and
//! messages arriving for every advertised topic that the run's recording holds, as binary
//! frames (opcode 1, subscription id, log time, the JSON payload); `time` frames on the
//! messages' clock; the run's settings as metadata and read-only parameters; a client
//! that joins late gets the metadata and the `/log` lines it missed; with `--live-control`
//! the Stop, Vent and note services (refused without the token, with a wrong one, without
//! `--live-control`, and from a page on another origin).

use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::{
    collections::{BTreeMap, BTreeSet},
    io::{BufRead, BufReader},
    process::{Command, Stdio},
    time::Duration,
};
use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message};

#[path = "support/live_proc.rs"]
mod live_proc;
use live_proc::Proc;

const PATIENCE: Duration = Duration::from_secs(60);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_clients_negotiate_get_the_channels_and_messages_on_every_topic() {
    let dir = std::env::temp_dir().join(format!("pumpbench-foxglove-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec = dir.join("fox.mcap");
    let mut child = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
        .args([
            "run",
            "--sim",
            "--quiet",
            "--duration",
            "8",
            "--overwrite",
            "--output",
        ])
        .arg(&rec)
        .args(["--foxglove", "127.0.0.1:0"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut addr = String::new();
    let mut line = String::new();
    while err.read_line(&mut line).unwrap() > 0 {
        if let Some(a) = line.trim().strip_prefix("foxglove websocket: ws://") {
            addr = a.to_string();
            break;
        }
        line.clear();
    }
    assert!(!addr.is_empty(), "no address printed");
    std::thread::spawn(move || for _ in err.lines() {});

    // Without the subprotocol: refused.
    let plain = tokio_tungstenite::connect_async(format!("ws://{addr}/")).await;
    assert!(
        plain.is_err(),
        "a client without {} must be refused",
        "foxglove.websocket.v1"
    );

    let mut req = format!("ws://{addr}/").into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    let (mut ws, resp) = tokio::time::timeout(PATIENCE, tokio_tungstenite::connect_async(req))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        resp.headers().get("sec-websocket-protocol").unwrap(),
        "foxglove.websocket.v1"
    );
    let mut text = Vec::new();
    while text.len() < 2 {
        match tokio::time::timeout(PATIENCE, ws.next()).await.unwrap() {
            Some(Ok(Message::Text(t))) => {
                text.push(serde_json::from_str::<Value>(t.as_str()).unwrap())
            }
            other => panic!("expected serverInfo and advertise, got {other:?}"),
        }
    }
    assert_eq!(text[0]["op"], "serverInfo");
    assert_eq!(text[0]["name"], "pumpbench");
    assert_eq!(text[1]["op"], "advertise");
    let channels = text[1]["channels"].as_array().unwrap();
    let mut by_sub: BTreeMap<u64, String> = BTreeMap::new();
    let mut subs = Vec::new();
    for (i, c) in channels.iter().enumerate() {
        assert_eq!(c["encoding"], "json");
        assert_eq!(c["schemaEncoding"], "jsonschema");
        let schema: Value = serde_json::from_str(c["schema"].as_str().unwrap()).unwrap();
        assert!(schema["properties"].is_object(), "{}", c["topic"]);
        let sub = 100 + i as u64;
        by_sub.insert(sub, c["topic"].as_str().unwrap().to_string());
        subs.push(json!({"id": sub, "channelId": c["id"]}));
    }
    let topics: BTreeSet<&str> = by_sub.values().map(String::as_str).collect();
    for t in [
        "/signal/q_measured",
        "/model/q",
        "/signal/delta_p",
        "/lines/pressure",
        "/log",
    ] {
        assert!(topics.contains(t), "{t} advertised");
    }
    ws.send(Message::Text(
        json!({"op": "subscribe", "subscriptions": subs})
            .to_string()
            .into(),
    ))
    .await
    .unwrap();
    // Garbage from a client is ignored, not fatal.
    ws.send(Message::Text(
        "{\"op\":\"subscribe\",\"subscriptions\":7}".into(),
    ))
    .await
    .unwrap();

    let mut got: BTreeMap<String, u64> = BTreeMap::new();
    while let Ok(Some(m)) = tokio::time::timeout(PATIENCE, ws.next()).await {
        match m {
            Ok(Message::Binary(b)) if b[0] == 2 => {} // time
            Ok(Message::Binary(b)) => {
                assert_eq!(b[0], 1, "message data opcode");
                let sub = u64::from(u32::from_le_bytes(b[1..5].try_into().unwrap()));
                let log_time = u64::from_le_bytes(b[5..13].try_into().unwrap());
                assert!(log_time > 1_000_000_000_000_000_000, "ns since 1970");
                let payload: Value = serde_json::from_slice(&b[13..]).expect("JSON payload");
                assert!(payload.is_object());
                let topic = by_sub.get(&sub).expect("a subscription of ours").clone();
                *got.entry(topic).or_default() += 1;
            }
            Ok(Message::Close(_)) | Err(_) => break,
            Ok(_) => {}
        }
    }
    assert!(child.wait().unwrap().success());

    // Every topic the recording holds arrived over the WebSocket too.
    let r = pumpbench_record::Recording::open(&rec).unwrap();
    let mut recorded = BTreeSet::new();
    for m in r.messages().unwrap() {
        recorded.insert(m.topic);
    }
    assert!(recorded.len() >= 10, "{recorded:?}");
    for t in &recorded {
        assert!(
            got.get(t).copied().unwrap_or(0) > 0,
            "{t}: none arrived; got {got:?}"
        );
    }
}

#[test]
fn the_layout_file_plots_fields_that_the_topics_have() {
    use pumpbench_host_core::topics::Topic;
    let text = std::fs::read_to_string("docs/foxglove-layout.json").unwrap();
    let layout: Value = serde_json::from_str(&text).unwrap();
    let panels = layout["configById"].as_object().unwrap();
    assert!(
        panels.keys().any(|k| k.starts_with("RosOut!")),
        "a log panel"
    );
    let mut plotted = BTreeSet::new();
    for (id, cfg) in panels {
        for p in cfg["paths"].as_array().into_iter().flatten() {
            let path = p["value"].as_str().unwrap();
            let (topic, field) = path.split_once('.').unwrap();
            let field = field.split('[').next().unwrap();
            let t = Topic::from_name(topic).unwrap_or_else(|| panic!("{id}: no topic {topic}"));
            assert!(
                t.json_schema()["properties"].get(field).is_some(),
                "{id}: {topic} has no field {field}"
            );
            plotted.insert(topic.to_string());
        }
    }
    for t in [
        "/signal/q_measured",
        "/model/q",
        "/signal/delta_p",
        "/lines/pressure",
        "/cycle/qav",
        "/unit/step",
    ] {
        assert!(plotted.contains(t), "{t} is plotted");
    }
    // The step markers: a state-transition panel of the step index on the Q plot's
    // (synced) time axis, beside Q measured vs model.
    let steps = panels
        .iter()
        .find(|(k, _)| k.starts_with("StateTransitions!"))
        .map(|(_, v)| v)
        .expect("a step-marker panel");
    assert_eq!(steps["paths"][0]["value"], "/unit/step.step_index");
    assert_eq!(steps["isSynced"], true);
    let q = panels
        .values()
        .find(|v| {
            v["paths"].as_array().is_some_and(|p| {
                p.iter().any(|x| x["value"] == "/signal/q_measured.q_ul_s")
                    && p.iter().any(|x| x["value"] == "/model/q.q_out_ul_s")
            })
        })
        .expect("Q measured and model on one plot");
    assert_eq!(q["isSynced"], true);
    // Every panel of the layout is placed in it.
    fn placed(node: &Value, out: &mut BTreeSet<String>) {
        match node {
            Value::String(s) => {
                out.insert(s.clone());
            }
            Value::Object(o) => {
                for k in ["first", "second"] {
                    if let Some(n) = o.get(k) {
                        placed(n, out);
                    }
                }
            }
            _ => {}
        }
    }
    let mut shown = BTreeSet::new();
    placed(&layout["layout"], &mut shown);
    let ids: BTreeSet<String> = panels.keys().cloned().collect();
    assert_eq!(shown, ids, "panels placed in the layout");
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A Foxglove client offering `proto` (and an `Origin`, if given); the HTTP status on refusal.
async fn fox_connect(addr: &str, proto: &str, origin: Option<&str>) -> Result<Ws, u16> {
    let mut req = format!("ws://{addr}/").into_client_request().unwrap();
    req.headers_mut()
        .insert("Sec-WebSocket-Protocol", proto.parse().unwrap());
    if let Some(o) = origin {
        req.headers_mut().insert("Origin", o.parse().unwrap());
    }
    match tokio::time::timeout(PATIENCE, tokio_tungstenite::connect_async(req))
        .await
        .expect("an answer in time")
    {
        Ok((ws, resp)) => {
            assert_eq!(resp.headers().get("sec-websocket-protocol").unwrap(), proto);
            Ok(ws)
        }
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("upgrade to {addr}: {e}"),
    }
}

/// One frame from the server: text as JSON, binary as bytes; None at the end.
enum Frame {
    Text(Value),
    Binary(Vec<u8>),
}

async fn next_frame(ws: &mut Ws) -> Option<Frame> {
    loop {
        match tokio::time::timeout(PATIENCE, ws.next()).await.ok()?? {
            Ok(Message::Text(t)) => {
                return Some(Frame::Text(serde_json::from_str(t.as_str()).expect("JSON")))
            }
            Ok(Message::Binary(b)) => return Some(Frame::Binary(b.to_vec())),
            Ok(Message::Close(_)) | Err(_) => return None,
            Ok(_) => {}
        }
    }
}

/// The next text message whose `op` is `op`.
async fn next_op(ws: &mut Ws, op: &str) -> Value {
    loop {
        match next_frame(ws).await {
            Some(Frame::Text(v)) if v["op"] == op => return v,
            Some(_) => {}
            None => panic!("the connection ended before a {op} message"),
        }
    }
}

/// The channel id of `topic` in an `advertise` message.
fn channel_of(advertise: &Value, topic: &str) -> u64 {
    advertise["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == topic)
        .unwrap_or_else(|| panic!("{topic} advertised"))["id"]
        .as_u64()
        .unwrap()
}

fn u64_at(b: &[u8], i: usize) -> u64 {
    u64::from_le_bytes(b[i..i + 8].try_into().unwrap())
}

fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(b[i..i + 4].try_into().unwrap())
}

fn sim_run(name: &str, duration_s: &str, extra: &[&str]) -> (Proc, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("pumpbench-foxglove-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rec = dir.join(name);
    let rec_s = rec.display().to_string();
    let mut args = vec![
        "run",
        "--sim",
        "--quiet",
        "--freq-hz",
        "5",
        "--p0-kpa",
        "50",
        "--duration",
        duration_s,
        "--output",
        &rec_s,
        "--overwrite",
        "--foxglove",
        "127.0.0.1:0",
    ];
    args.extend_from_slice(extra);
    (Proc::spawn(&args), rec)
}

fn recorded_log(rec: &std::path::Path) -> Vec<String> {
    pumpbench_record::Recording::open(rec)
        .unwrap()
        .decode_topic::<pumpbench_host_core::topics::FoxgloveLog>()
        .unwrap()
        .into_iter()
        .map(|(_, l)| l.message)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_gets_time_parameters_and_a_late_joiner_the_metadata_and_the_log() {
    let (mut p, _rec) = sim_run("fox-time.mcap", "8", &[]);
    let addr = p
        .wait_for("foxglove websocket:")
        .trim_start_matches("ws://")
        .to_string();
    // Foxglove's current app and SDK name the protocol foxglove.sdk.v1.
    let mut ws = fox_connect(&addr, "foxglove.sdk.v1", None)
        .await
        .expect("the SDK's subprotocol");
    let info = next_op(&mut ws, "serverInfo").await;
    let caps: BTreeSet<&str> = info["capabilities"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(caps, BTreeSet::from(["time", "parameters"]), "{info}");
    assert_eq!(info["metadata"]["freq_hz"], "5", "{info}");
    assert_eq!(info["metadata"]["p0_kpa"], "50", "{info}");
    assert!(info["metadata"]["cli_args"]
        .as_str()
        .unwrap()
        .contains("--foxglove"));
    let adv = next_op(&mut ws, "advertise").await;
    let all: Vec<Value> = adv["channels"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, c)| json!({"id": 100 + i, "channelId": c["id"]}))
        .collect();
    let log_ch = channel_of(&adv, "/log");
    let summary_ch = channel_of(&adv, "/run/summary");
    let sub_of = |ch: u64| {
        all.iter().find(|s| s["channelId"] == ch).unwrap()["id"]
            .as_u64()
            .unwrap()
    };
    let (log_sub, summary_sub) = (sub_of(log_ch), sub_of(summary_ch));
    ws.send(Message::Text(
        json!({"op": "subscribe", "subscriptions": all})
            .to_string()
            .into(),
    ))
    .await
    .unwrap();

    // Parameters: the run's settings, all or by name, read-only.
    ws.send(Message::Text(
        json!({"op": "getParameters", "parameterNames": [], "id": "all"})
            .to_string()
            .into(),
    ))
    .await
    .unwrap();
    ws.send(Message::Text(
        json!({"op": "setParameters", "parameters": [{"name": "freq_hz", "value": 50}], "id": "set"})
            .to_string()
            .into(),
    ))
    .await
    .unwrap();
    // Without --live-control there are no services: a call is refused.
    let mut call = vec![2u8];
    call.extend_from_slice(&1u32.to_le_bytes());
    call.extend_from_slice(&77u32.to_le_bytes());
    call.extend_from_slice(&4u32.to_le_bytes());
    call.extend_from_slice(b"json{\"token\":\"0123456789abcdef0123456789abcdef\"}");
    ws.send(Message::Binary(call.into())).await.unwrap();

    let mut params: BTreeMap<String, Value> = BTreeMap::new();
    let mut set_answer = None;
    let mut status = None;
    let mut failure = None;
    let mut times: Vec<u64> = Vec::new();
    let mut max_log_time = 0u64;
    let mut summary_time = None;
    let mut logs_before_late: Vec<Vec<u8>> = Vec::new();
    let mut all_logs: Vec<Vec<u8>> = Vec::new();
    let mut late = None;
    while let Some(f) = next_frame(&mut ws).await {
        match f {
            Frame::Text(v) if v["op"] == "parameterValues" && v["id"] == "all" => {
                for p in v["parameters"].as_array().unwrap() {
                    params.insert(p["name"].as_str().unwrap().into(), p["value"].clone());
                }
            }
            Frame::Text(v) if v["op"] == "parameterValues" && v["id"] == "set" => {
                set_answer = Some(v)
            }
            Frame::Text(v) if v["op"] == "status" => status = Some(v),
            Frame::Text(v) if v["op"] == "serviceCallFailure" => failure = Some(v),
            Frame::Text(_) => {}
            Frame::Binary(b) if b[0] == 2 => {
                assert_eq!(b.len(), 9, "time: opcode and u64");
                times.push(u64_at(&b, 1));
                let t = *times.last().unwrap();
                assert!(
                    t <= max_log_time,
                    "time {t} ahead of the messages sent before it ({max_log_time})"
                );
            }
            Frame::Binary(b) => {
                assert_eq!(b[0], 1);
                let sub = u64::from(u32_at(&b, 1));
                let log_time = u64_at(&b, 5);
                max_log_time = max_log_time.max(log_time);
                if sub == summary_sub {
                    summary_time = Some(log_time);
                }
                if sub == log_sub {
                    all_logs.push(b[13..].to_vec());
                }
                if sub == log_sub && late.is_none() {
                    logs_before_late.push(b[13..].to_vec());
                    // A second client joins after the first log line.
                    let ws = fox_connect(&addr, "foxglove.websocket.v1", None)
                        .await
                        .unwrap();
                    late = Some(tokio::spawn(late_joiner(ws)));
                }
            }
        }
    }
    let (code, _, err) = p.wait();
    assert_eq!(code, Some(0), "{err:?}");

    assert_eq!(params["freq_hz"], json!(5.0), "{params:?}");
    assert_eq!(params["p0_kpa"], json!(50.0));
    assert_eq!(params["clock"], json!("real"));
    assert!(params.contains_key("core_config"));
    let set_answer = set_answer.expect("setParameters answered");
    assert_eq!(
        set_answer["parameters"],
        json!([{"name": "freq_hz", "value": 5.0}]),
        "read-only"
    );
    assert_eq!(status.expect("a status for setParameters")["level"], 1);
    let failure = failure.expect("a service call without --live-control is refused");
    assert_eq!(failure["callId"], 77);
    assert!(failure["message"]
        .as_str()
        .unwrap()
        .contains("--live-control"));

    // Time: the messages' clock, never going back, to the end of the run.
    assert!(times.len() >= 10, "{} time frames", times.len());
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "time goes back");
    let summary_time = summary_time.expect("the summary arrived");
    assert!(
        *times.last().unwrap() >= summary_time,
        "the last time frame is at or after the summary"
    );

    // The late joiner: the metadata, and the log lines sent before it joined.
    let (info, late_logs) = late.expect("a late client").await.unwrap();
    assert_eq!(info["metadata"]["freq_hz"], "5");
    assert!(!logs_before_late.is_empty());
    assert_eq!(
        late_logs.first(),
        logs_before_late.first(),
        "the late joiner starts with the first line"
    );
    // Every line once: those it missed from the kept lines, the rest as they came.
    assert!(
        all_logs.len() > logs_before_late.len(),
        "lines after the join"
    );
    for l in &all_logs {
        assert_eq!(
            late_logs.iter().filter(|x| *x == l).count(),
            1,
            "{} once",
            String::from_utf8_lossy(l)
        );
    }
}

/// A client that joins late: subscribes to `/log` only; its `serverInfo` and the lines.
async fn late_joiner(mut late: Ws) -> (Value, Vec<Vec<u8>>) {
    let info = next_op(&mut late, "serverInfo").await;
    let adv = next_op(&mut late, "advertise").await;
    late.send(Message::Text(
        json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel_of(&adv, "/log")}]})
            .to_string()
            .into(),
    ))
    .await
    .unwrap();
    let mut logs: Vec<Vec<u8>> = Vec::new();
    while let Some(f) = next_frame(&mut late).await {
        if let Frame::Binary(b) = f {
            if b[0] == 1 {
                assert_eq!(u32_at(&b, 1), 1);
                logs.push(b[13..].to_vec());
            }
        }
    }
    (info, logs)
}

/// A service call frame.
fn service_call(service: u32, call: u32, body: &Value) -> Message {
    let mut f = vec![2u8];
    f.extend_from_slice(&service.to_le_bytes());
    f.extend_from_slice(&call.to_le_bytes());
    f.extend_from_slice(&4u32.to_le_bytes());
    f.extend_from_slice(b"json");
    f.extend_from_slice(body.to_string().as_bytes());
    Message::Binary(f.into())
}

/// The answer to call `call`: Ok(the response's JSON) or Err(the failure's message).
async fn answer(ws: &mut Ws, call: u32) -> Result<Value, String> {
    loop {
        match next_frame(ws).await.expect("an answer") {
            Frame::Text(v) if v["op"] == "serviceCallFailure" && v["callId"] == call => {
                return Err(v["message"].as_str().unwrap().to_string())
            }
            Frame::Binary(b) if b[0] == 3 && u32_at(&b, 5) == call => {
                let n = u32_at(&b, 9) as usize;
                assert_eq!(&b[13..13 + n], b"json");
                return Ok(serde_json::from_slice(&b[13 + n..]).unwrap());
            }
            _ => {}
        }
    }
}

/// A `--live-control` run: the services' ids by name, the token, a connected client.
async fn controlled_run(
    name: &str,
) -> (Proc, std::path::PathBuf, String, Ws, BTreeMap<String, u32>) {
    let (mut p, rec) = sim_run(name, "60", &["--live-control"]);
    let addr = p
        .wait_for("foxglove websocket:")
        .trim_start_matches("ws://")
        .to_string();
    let token = p.wait_for("live control token:");
    // A page on another origin cannot reach the services (nor anything else).
    assert_eq!(
        fox_connect(&addr, "foxglove.websocket.v1", Some("http://evil.example"))
            .await
            .err(),
        Some(403)
    );
    let mut ws = fox_connect(&addr, "foxglove.websocket.v1", None)
        .await
        .unwrap();
    let info = next_op(&mut ws, "serverInfo").await;
    assert!(
        info["capabilities"]
            .as_array()
            .unwrap()
            .contains(&json!("services")),
        "{info}"
    );
    assert_eq!(info["supportedEncodings"], json!(["json"]));
    let svc = next_op(&mut ws, "advertiseServices").await;
    let ids: BTreeMap<String, u32> = svc["services"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["name"].as_str().unwrap().to_string(),
                s["id"].as_u64().unwrap() as u32,
            )
        })
        .collect();
    assert_eq!(
        ids.keys().map(String::as_str).collect::<Vec<_>>(),
        ["/pumpbench/note", "/pumpbench/stop", "/pumpbench/vent"]
    );
    (p, rec, token, ws, ids)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_services_note_and_stop_need_the_token() {
    let (p, rec, token, mut ws, ids) = controlled_run("fox-stop.mcap").await;
    let (stop, note) = (ids["/pumpbench/stop"], ids["/pumpbench/note"]);
    let wrong = "0123456789abcdef0123456789abcdef";
    assert_ne!(token, wrong);
    for (call, body) in [
        (1, json!({})),
        (2, json!({"token": wrong})),
        (3, json!({"token": ""})),
    ] {
        ws.send(service_call(stop, call, &body)).await.unwrap();
        let why = answer(&mut ws, call).await.unwrap_err();
        assert!(why.contains("token"), "{why}");
    }
    ws.send(service_call(note, 4, &json!({"token": wrong, "text": "x"})))
        .await
        .unwrap();
    assert!(answer(&mut ws, 4).await.is_err());
    ws.send(service_call(note, 5, &json!({"token": token, "text": ""})))
        .await
        .unwrap();
    assert!(answer(&mut ws, 5).await.unwrap_err().contains("characters"));
    ws.send(service_call(
        note,
        6,
        &json!({"token": token, "text": "tubing reseated"}),
    ))
    .await
    .unwrap();
    assert_eq!(
        answer(&mut ws, 6).await.unwrap(),
        json!({"ok": true, "action": "note"})
    );
    ws.send(service_call(stop, 7, &json!({"token": token})))
        .await
        .unwrap();
    assert_eq!(
        answer(&mut ws, 7).await.unwrap(),
        json!({"ok": true, "action": "stop"})
    );
    while next_frame(&mut ws).await.is_some() {}
    let (code, _, err) = p.wait();
    // Stopped from Foxglove: an interruption, as from the page or by Ctrl-C.
    assert_eq!(code, Some(130), "{err:?}");
    let log = recorded_log(&rec);
    assert!(log.iter().any(|m| m == "note: tubing reseated"), "{log:?}");
    assert!(
        log.iter()
            .any(|m| m.contains("stop requested from Foxglove")),
        "{log:?}"
    );
    assert!(!log.iter().any(|m| m == "note: x"), "refused note recorded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_service_vent_needs_the_token_and_ends_the_run() {
    let (p, rec, token, mut ws, ids) = controlled_run("fox-vent.mcap").await;
    let vent = ids["/pumpbench/vent"];
    ws.send(service_call(vent, 1, &json!({"token": "nope"})))
        .await
        .unwrap();
    assert!(answer(&mut ws, 1).await.unwrap_err().contains("token"));
    ws.send(service_call(vent, 2, &json!({"token": token})))
        .await
        .unwrap();
    assert_eq!(
        answer(&mut ws, 2).await.unwrap(),
        json!({"ok": true, "action": "vent"})
    );
    while next_frame(&mut ws).await.is_some() {}
    let (code, _, err) = p.wait();
    assert_eq!(code, Some(130), "{err:?}");
    assert!(recorded_log(&rec)
        .iter()
        .any(|m| m.contains("vent requested from Foxglove")));
}

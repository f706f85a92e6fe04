//! `run --foxglove`: the Foxglove WebSocket protocol (`foxglove.websocket.v1`) against a
//! real `--sim` run — subprotocol negotiation (refused without it), `serverInfo`, the
//! channel advertisement with every recorded topic and its JSON Schema, subscriptions, and
//! messages arriving for every advertised topic that the run's recording holds, as binary
//! frames (opcode 1, subscription id, log time, the JSON payload).

use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::{
    collections::{BTreeMap, BTreeSet},
    io::{BufRead, BufReader},
    process::{Command, Stdio},
    time::Duration,
};
use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message};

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
    ] {
        assert!(plotted.contains(t), "{t} is plotted");
    }
}

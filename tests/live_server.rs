//! The live view's server protocol against real `pumpbench` processes: the page and its
//! assets, the WebSocket stream of a `--sim` run (snapshot, points, figures that change,
//! log lines), a viewer that connects late, control refused without the token and
//! accepted with it (a note reaches the recording's `/log`, Stop ends the run), the
//! flags' errors, and `replay --live` with pause, speed and seek.

use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use std::{
    io::{Read, Write},
    net::TcpStream,
    path::PathBuf,
    process::Command,
};
use tokio_tungstenite::tungstenite::Message;

#[path = "support/live_proc.rs"]
mod live_proc;
use live_proc::{host_of, Proc, PATIENCE};

/// One HTTP/1.1 request by hand; returns the status and the body.
fn http(
    host: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String) {
    let mut s = TcpStream::connect(host).expect("connect");
    s.set_read_timeout(Some(PATIENCE)).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    // A POST here is JSON (the server refuses others: a page on another origin could send
    // them without asking the browser first).
    if method == "POST"
        && !headers
            .iter()
            .any(|(k, _)| k.eq_ignore_ascii_case("content-type"))
    {
        req.push_str("Content-Type: application/json\r\n");
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes()).unwrap();
    let mut resp = Vec::new();
    s.read_to_end(&mut resp).unwrap();
    let text = String::from_utf8_lossy(&resp).to_string();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map_or("", |x| x.1).to_string();
    (code, body)
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn ws_connect(host: &str) -> Ws {
    let (ws, _) = tokio::time::timeout(
        PATIENCE,
        tokio_tungstenite::connect_async(format!("ws://{host}/ws")),
    )
    .await
    .expect("connect in time")
    .expect("websocket");
    ws
}

/// The next JSON text frame (None: the server closed).
async fn next_json(ws: &mut Ws) -> Option<Value> {
    loop {
        let m = tokio::time::timeout(PATIENCE, ws.next())
            .await
            .expect("a frame in time")?;
        match m {
            Ok(Message::Text(t)) => return Some(serde_json::from_str(t.as_str()).expect("JSON")),
            Ok(Message::Close(_)) | Err(_) => return None,
            Ok(_) => {}
        }
    }
}

fn out_path(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-live-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn len(v: &Value) -> usize {
    v.as_array().map_or(0, Vec::len)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sim_run_streams_to_viewers_and_obeys_control_only_with_the_token() {
    let rec = out_path("control.mcap");
    let rec_s = rec.display().to_string();
    let mut p = Proc::spawn(&[
        "run",
        "--sim",
        "--quiet",
        "--duration",
        "60",
        "--output",
        &rec_s,
        "--overwrite",
        "--live",
        "127.0.0.1:0",
        "--live-control",
    ]);
    let url = p.wait_for("live view:");
    let token = p.wait_for("live control token:");
    let host = host_of(&url);

    // The page and the vendored plotting library, from the binary.
    let (code, page) = http(&host, "GET", "/", &[], "");
    assert_eq!(code, 200);
    assert!(page.contains("uPlot") && page.contains("Q µL/s") && page.contains("ΔP Pa"));
    let (code, js) = http(&host, "GET", "/assets/uPlot.iife.min.js", &[], "");
    assert_eq!(code, 200);
    assert!(js.len() > 10_000);
    assert_eq!(
        http(&host, "GET", "/assets/uPlot.LICENSE.txt", &[], "").0,
        200
    );

    // A viewer: a snapshot first, then points and figures that change.
    let mut ws = ws_connect(&host).await;
    let snap = next_json(&mut ws).await.expect("snapshot");
    assert_eq!(snap["type"], "snapshot");
    assert_eq!(snap["mode"], "run");
    assert_eq!(snap["control"], true);
    assert_eq!(snap["steps"], 6);
    let (mut rows, mut samples, mut cycles) = (0usize, Vec::new(), 0usize);
    while rows < 40 || samples.len() < 3 || cycles == 0 {
        let f = next_json(&mut ws).await.expect("the run goes on");
        match f["type"].as_str().unwrap() {
            "points" => {
                let n = len(&f["t"]);
                assert_eq!(len(&f["qo"]), n);
                assert_eq!(len(&f["pmod"][2]), n);
                rows += n;
            }
            "status" => samples.push(f["samples"].as_u64().unwrap()),
            "cycle" => {
                cycles += 1;
                assert_eq!(len(&f["qm_mean"]), len(&f["phase_s"]));
            }
            _ => {}
        }
    }
    assert!(
        samples.windows(2).any(|w| w[1] > w[0]),
        "samples grow: {samples:?}"
    );

    // A viewer that connects late gets the last window, the figures and the log.
    let mut late = ws_connect(&host).await;
    let snap = next_json(&mut late).await.expect("late snapshot");
    assert!(len(&snap["points"]["t"]) > 10, "{}", snap["points"]);
    assert!(snap["status"]["samples"].as_u64().unwrap() > 0);
    assert!(len(&snap["logs"]) >= 1);
    assert!(snap["cycle"].is_object(), "the overlay is in the snapshot");
    let (code, state) = http(&host, "GET", "/api/state", &[], "");
    assert_eq!(code, 200);
    assert!(state.contains("\"snapshot\""));

    // Control: refused without the token, with a wrong one, with garbage.
    let note = r#"{"action":"note","text":"fresh PDMS, second fill"}"#;
    assert_eq!(http(&host, "POST", "/api/control", &[], note).0, 401);
    let wrong = [("x-pumpbench-token", "0123456789abcdef0123456789abcdef")];
    assert_eq!(http(&host, "POST", "/api/control", &wrong, note).0, 401);
    let good = [("x-pumpbench-token", token.as_str())];
    assert_eq!(
        http(&host, "POST", "/api/control", &good, "{not json").0,
        400
    );
    assert_eq!(
        http(
            &host,
            "POST",
            "/api/control",
            &good,
            r#"{"action":"explode"}"#
        )
        .0,
        400
    );
    assert_eq!(
        http(&host, "POST", "/api/replay", &good, r#"{"action":"pause"}"#).0,
        403
    );
    // With the token: a note, which comes back on the stream as a log line.
    let (code, body) = http(&host, "POST", "/api/control", &good, note);
    assert_eq!(code, 200, "{body}");
    loop {
        let f = next_json(&mut ws).await.expect("the note comes back");
        if f["type"] == "log" && f["message"].as_str().unwrap().contains("second fill") {
            break;
        }
    }
    // Stop ends the run long before its 60 s: Stop → Vent → finish the file.
    assert_eq!(
        http(&host, "POST", "/api/control", &good, r#"{"action":"stop"}"#).0,
        200
    );
    let mut outcome = None;
    while let Some(f) = next_json(&mut ws).await {
        if f["type"] == "summary" {
            outcome = f["outcome"].as_str().map(str::to_string);
        }
    }
    assert_eq!(outcome.as_deref(), Some("Cancelled"));
    drop(late);
    let (code, _, err) = p.wait();
    // A run stopped from the page is an interruption, as by Ctrl-C.
    assert_eq!(code, Some(130), "{err:?}");

    // The note and the stop are in the recording's /log.
    let r = pumpbench_record::Recording::open(&rec).unwrap();
    let log: Vec<String> = r
        .decode_topic::<pumpbench_host_core::topics::FoxgloveLog>()
        .unwrap()
        .into_iter()
        .map(|(_, l)| l.message)
        .collect();
    assert!(
        log.iter().any(|m| m == "note: fresh PDMS, second fill"),
        "{log:?}"
    );
    assert!(log
        .iter()
        .any(|m| m.contains("stop requested from the live page")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_live_control_the_page_is_read_only() {
    let rec = out_path("readonly.mcap");
    let mut p = Proc::spawn(&[
        "run",
        "--sim",
        "--quiet",
        "--freq-hz",
        "10",
        "--duration",
        "3",
        "--output",
        &rec.display().to_string(),
        "--overwrite",
        "--live",
        "127.0.0.1:0",
    ]);
    let host = host_of(&p.wait_for("live view:"));
    let mut ws = ws_connect(&host).await;
    let snap = next_json(&mut ws).await.unwrap();
    assert_eq!(snap["control"], false);
    let stop = r#"{"action":"stop"}"#;
    let any = [("x-pumpbench-token", "0123456789abcdef0123456789abcdef")];
    assert_eq!(http(&host, "POST", "/api/control", &any, stop).0, 403);
    assert_eq!(http(&host, "POST", "/api/control", &[], stop).0, 403);
    // The run goes on to its end (nothing stopped it).
    let mut outcome = None;
    while let Some(f) = next_json(&mut ws).await {
        if f["type"] == "summary" {
            outcome = f["outcome"].as_str().map(str::to_string);
        }
    }
    assert_eq!(outcome.as_deref(), Some("Completed"));
    assert!(p.wait().0 == Some(0));
}

#[test]
fn bad_live_flags_are_refused_with_the_flag_and_the_range() {
    let cases: [(&[&str], &str); 5] = [
        (
            &["--live", "--live-rate-hz", "0"],
            "--live-rate-hz = 0 is out of range; allowed [1, 100]",
        ),
        (&["--live", "--live-window-s", "1e9"], "--live-window-s"),
        (
            &["--live", "localhost"],
            "--live localhost: expected IP:PORT",
        ),
        (&["--live-control"], "--live-control goes with --live"),
        (
            &["--foxglove", "1.2.3"],
            "--foxglove 1.2.3: expected IP:PORT",
        ),
    ];
    for (extra, want) in cases {
        let mut args = vec!["run", "--sim", "--duration", "6", "--quiet"];
        args.extend_from_slice(extra);
        let out = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
            .args(&args)
            .arg("--output")
            .arg(out_path("refused.mcap"))
            .arg("--overwrite")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
        .args([
            "replay",
            "recordings/pump3-50kpa-5hz.mcap",
            "--live",
            "--live-control",
        ])
        .output()
        .unwrap();
    // replay does not take it (nor lists it in its help): clap refuses it.
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unexpected argument '--live-control'"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_live_plays_a_committed_recording_with_pause_speed_and_seek() {
    let mut p = Proc::spawn(&[
        "replay",
        "recordings/pump3-50kpa-5hz.mcap",
        "--live",
        "127.0.0.1:0",
    ]);
    let host = host_of(&p.wait_for("live view:"));
    let token = p.wait_for("live control token:");
    let mut ws = ws_connect(&host).await;
    let snap = next_json(&mut ws).await.unwrap();
    assert_eq!(snap["mode"], "replay");
    assert_eq!(snap["control"], false);
    assert_eq!(snap["freq_hz"], 5.0);
    let end = loop {
        let f = next_json(&mut ws).await.unwrap();
        if f["type"] == "replay" {
            break f["replay"]["end_s"].as_f64().unwrap();
        }
    };
    assert!(end > 10.0, "{end}");
    // The controls need the token, as a run's do.
    assert_eq!(
        http(&host, "POST", "/api/replay", &[], r#"{"action":"pause"}"#).0,
        401
    );
    let post = |body: &str| {
        http(
            &host,
            "POST",
            "/api/replay",
            &[("x-pumpbench-token", token.as_str())],
            body,
        )
        .0
    };
    assert_eq!(post(r#"{"action":"speed","value":1000}"#), 400);
    assert_eq!(post(r#"{"action":"speed","value":"fast"}"#), 400);
    assert_eq!(post(r#"{"action":"seek"}"#), 400);
    assert_eq!(post(r#"{"action":"speed","value":4}"#), 200);
    // Seek: a fresh snapshot whose window ends at the new time.
    let target = (end * 0.5).floor();
    assert_eq!(
        post(&format!(r#"{{"action":"seek","value":{target}}}"#)),
        200
    );
    let snap = loop {
        let f = next_json(&mut ws).await.unwrap();
        if f["type"] == "snapshot" {
            break f;
        }
    };
    let t: Vec<f64> = snap["points"]["t"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert!(!t.is_empty());
    let last = t.iter().copied().fold(f64::MIN, f64::max);
    assert!(
        last <= target + 1e-9 && last > target - 1.0,
        "{last} vs {target}"
    );
    // It plays on from there, then pauses.
    let mut moved = false;
    while !moved {
        let f = next_json(&mut ws).await.unwrap();
        moved = f["type"] == "points" && f["t"][0].as_f64().unwrap() > target;
    }
    assert_eq!(post(r#"{"action":"pause"}"#), 200);
    loop {
        let f = next_json(&mut ws).await.unwrap();
        if f["type"] == "replay" && f["replay"]["paused"] == true {
            break;
        }
    }
    ws.send(Message::Close(None)).await.ok();
}

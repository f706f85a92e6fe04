//! The live servers against other clients than the lab's own page, with real clients
//! against real `pumpbench` processes: a DNS-rebinding `Host`, a foreign `Origin` on a
//! WebSocket upgrade and on control and replay requests, a plain-text POST, the names
//! and origins a lab adds on purpose (`--live-allow-host`, `--live-allow-origin`); a
//! burst of 200 upgrades against the limit of 32; half-sent requests and viewers that
//! never read, which must not keep a run (or `replay --live` after Ctrl-C) from ending
//! with its summary and its normal exit code; a note with escape sequences; and `plot` of
//! a recording cut at 40 %.

use futures_util::StreamExt;
use serde_json::Value;
use std::{
    io::{Read, Write},
    net::TcpStream,
    path::PathBuf,
    process::Command,
    time::Duration,
};
use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message};

#[path = "support/live_proc.rs"]
mod live_proc;
use live_proc::{host_of, Proc, PATIENCE};

/// One HTTP/1.1 request written by hand (the `Host` and every header as given).
fn http_raw(addr: &str, head: &str, body: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(PATIENCE)).unwrap();
    let req = format!(
        "{head}Connection: close\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).unwrap();
    let mut resp = Vec::new();
    let _ = s.read_to_end(&mut resp);
    let text = String::from_utf8_lossy(&resp).to_string();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map_or("", |x| x.1).to_string();
    (code, body)
}

/// `METHOD PATH` to `addr` with `Host: host` and `headers`.
fn http(
    addr: &str,
    host: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String) {
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: {host}\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    http_raw(addr, &head, body)
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A WebSocket upgrade with these extra headers; the HTTP status on refusal.
async fn ws_with(url: &str, headers: &[(&str, &str)]) -> Result<Ws, u16> {
    let mut req = url.into_client_request().unwrap();
    for (k, v) in headers {
        req.headers_mut()
            .insert(axum_header(k), v.parse().expect("header value"));
    }
    match tokio::time::timeout(PATIENCE, tokio_tungstenite::connect_async(req))
        .await
        .expect("an answer in time")
    {
        Ok((ws, _)) => Ok(ws),
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("upgrade to {url}: {e}"),
    }
}

fn axum_header(k: &str) -> tokio_tungstenite::tungstenite::http::HeaderName {
    tokio_tungstenite::tungstenite::http::HeaderName::from_bytes(k.as_bytes()).unwrap()
}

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

fn out_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-hostile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn sim_run(name: &str, duration_s: &str, extra: &[&str]) -> Proc {
    let rec = out_dir().join(name).display().to_string();
    let mut args = vec![
        "run",
        "--sim",
        "--quiet",
        "--duration",
        duration_s,
        "--output",
        &rec,
        "--overwrite",
    ];
    args.extend_from_slice(extra);
    Proc::spawn(&args)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_on_another_origin_can_neither_read_nor_steer_a_run() {
    let mut p = sim_run(
        "guard.mcap",
        "60",
        &[
            "--live",
            "127.0.0.1:0",
            "--live-control",
            "--live-allow-host",
            "lab-pc.local",
        ],
    );
    let url = p.wait_for("live view:");
    let token = p.wait_for("live control token:");
    let addr = host_of(&url);
    let port = addr.rsplit(':').next().unwrap().to_string();
    let own = format!("http://{addr}");

    // Host: the bound address, localhost and the added name pass; a rebinding name does not.
    for ok in [
        addr.clone(),
        format!("localhost:{port}"),
        format!("lab-pc.local:{port}"),
    ] {
        assert_eq!(
            http(&addr, &ok, "GET", "/api/state", &[], "").0,
            200,
            "Host {ok}"
        );
    }
    for bad in [
        "evil.example",
        &format!("evil.example:{port}"),
        &format!("127.0.0.1.nip.io:{port}"),
    ] {
        for path in ["/", "/api/state", "/ws", "/assets/uPlot.iife.min.js"] {
            let (code, body) = http(&addr, bad, "GET", path, &[], "");
            assert_eq!(code, 403, "Host {bad} {path}: {body}");
            assert!(!body.contains("snapshot"), "{body}");
        }
    }
    let (code, body) = http_raw(&addr, "GET /api/state HTTP/1.1\r\n", "");
    assert!(code == 400 || code == 403, "no Host at all: {code} {body}");

    // WebSocket: a foreign Origin is refused, the page's own and none (not a browser) pass.
    let ws_url = format!("ws://{addr}/ws");
    for bad in [
        "http://evil.example",
        "null",
        &format!("http://{addr}.evil.example"),
        "http://127.0.0.1",
    ] {
        assert_eq!(
            ws_with(&ws_url, &[("origin", bad)]).await.err(),
            Some(403),
            "Origin {bad}"
        );
    }
    let mut ws = ws_with(&ws_url, &[("origin", &own)])
        .await
        .expect("own origin");
    assert_eq!(next_json(&mut ws).await.unwrap()["type"], "snapshot");
    let mut ws2 = ws_with(&ws_url, &[]).await.expect("no Origin");
    assert_eq!(next_json(&mut ws2).await.unwrap()["type"], "snapshot");

    // Control: with the token but from another origin, or as a plain-text POST (what a
    // form or a no-cors fetch sends), it is refused and the run goes on.
    let tok = ("x-pumpbench-token", token.as_str());
    let json = ("content-type", "application/json");
    let stop = r#"{"action":"stop"}"#;
    assert_eq!(
        http(
            &addr,
            &addr,
            "POST",
            "/api/control",
            &[tok, json, ("origin", "http://evil.example")],
            stop
        )
        .0,
        403
    );
    assert_eq!(
        http(
            &addr,
            &addr,
            "POST",
            "/api/control",
            &[tok, ("content-type", "text/plain")],
            stop
        )
        .0,
        415
    );
    assert_eq!(
        http(&addr, &addr, "POST", "/api/control", &[tok], stop).0,
        415
    );
    assert_eq!(
        http(
            &addr,
            "evil.example",
            "POST",
            "/api/control",
            &[tok, json],
            stop
        )
        .0,
        403
    );
    // Still running: frames keep coming.
    let mut points = 0;
    while points < 3 {
        let f = next_json(&mut ws)
            .await
            .expect("the run goes on after the refusals");
        points += usize::from(f["type"] == "points");
    }
    // The page's own origin with the token is obeyed.
    let (code, body) = http(
        &addr,
        &addr,
        "POST",
        "/api/control",
        &[tok, json, ("origin", &own)],
        stop,
    );
    assert_eq!(code, 200, "{body}");
    let (code, out, err) = p.wait();
    // A Stop from the page is an interruption, as Ctrl-C is (README, exit codes).
    assert_eq!(code, Some(130), "stopped from the page: {err:?}");
    assert!(out.contains("recording "), "the summary: {out}");
    assert!(
        err.iter().any(|l| l.contains("refused a request")),
        "refusals are reported: {err:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replays_controls_are_behind_the_same_guard() {
    let mut p = Proc::spawn(&[
        "replay",
        "recordings/pump3-50kpa-5hz.mcap",
        "--live",
        "127.0.0.1:0",
    ]);
    let addr = host_of(&p.wait_for("live view:"));
    let token = p.wait_for("live control token:");
    let own = format!("http://{addr}");
    let tok = ("x-pumpbench-token", token.as_str());
    let json = ("content-type", "application/json");
    let pause = r#"{"action":"pause"}"#;
    // What a foreign page can send: text/plain without a token, or JSON with a foreign Origin.
    assert_eq!(
        http(
            &addr,
            &addr,
            "POST",
            "/api/replay",
            &[
                ("content-type", "text/plain"),
                ("origin", "http://evil.example")
            ],
            pause
        )
        .0,
        403
    );
    assert_eq!(
        http(
            &addr,
            &addr,
            "POST",
            "/api/replay",
            &[("content-type", "text/plain")],
            pause
        )
        .0,
        415
    );
    assert_eq!(
        http(&addr, &addr, "POST", "/api/replay", &[json], pause).0,
        401,
        "no token"
    );
    assert_eq!(
        http(
            &addr,
            &addr,
            "POST",
            "/api/replay",
            &[json, ("x-pumpbench-token", "0123")],
            pause
        )
        .0,
        401
    );
    assert_eq!(
        http(
            &addr,
            &addr,
            "POST",
            "/api/replay",
            &[tok, json, ("origin", "https://evil.example")],
            pause
        )
        .0,
        403
    );
    assert_eq!(
        http(&addr, "evil.example", "GET", "/api/state", &[], "").0,
        403
    );
    let ws_url = format!("ws://{addr}/ws");
    assert_eq!(
        ws_with(&ws_url, &[("origin", "http://evil.example")])
            .await
            .err(),
        Some(403)
    );
    // The lab's page: its own origin and the token.
    let mut ws = ws_with(&ws_url, &[("origin", &own)])
        .await
        .expect("own origin");
    assert_eq!(next_json(&mut ws).await.unwrap()["mode"], "replay");
    assert_eq!(
        http(
            &addr,
            &addr,
            "POST",
            "/api/replay",
            &[tok, json, ("origin", &own)],
            pause
        )
        .0,
        200
    );
    loop {
        let f = next_json(&mut ws).await.expect("frames");
        if f["type"] == "replay" && f["replay"]["paused"] == true {
            break;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_foxglove_server_checks_host_and_origin_and_takes_added_origins() {
    let mut p = sim_run(
        "fox-guard.mcap",
        "60",
        &[
            "--foxglove",
            "127.0.0.1:0",
            "--live-allow-origin",
            "https://app.foxglove.dev",
        ],
    );
    let addr = p
        .wait_for("foxglove websocket:")
        .trim_start_matches("ws://")
        .to_string();
    let url = format!("ws://{addr}/");
    let proto = ("sec-websocket-protocol", "foxglove.websocket.v1");
    assert_eq!(
        ws_with(&url, &[proto, ("origin", "http://evil.example")])
            .await
            .err(),
        Some(403)
    );
    assert_eq!(
        ws_with(&url, &[proto, ("host", "evil.example")])
            .await
            .err(),
        Some(403)
    );
    let mut ws = ws_with(&url, &[proto, ("origin", "https://app.foxglove.dev")])
        .await
        .expect("the added origin");
    assert_eq!(next_json(&mut ws).await.unwrap()["op"], "serverInfo");
    let mut desktop = ws_with(&url, &[proto])
        .await
        .expect("no Origin: the desktop app");
    assert_eq!(next_json(&mut desktop).await.unwrap()["op"], "serverInfo");
    drop(p);
}

#[test]
fn bad_allow_flags_are_refused_by_name() {
    for (flag, value, want) in [
        ("--live-allow-host", "evil example", "--live-allow-host"),
        ("--live-allow-host", "lab:8080", "--live-allow-host"),
        (
            "--live-allow-origin",
            "app.foxglove.dev",
            "--live-allow-origin",
        ),
        ("--live-allow-origin", "https://a/b", "--live-allow-origin"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
            .args([
                "run",
                "--sim",
                "--duration",
                "10",
                "--live",
                "127.0.0.1:0",
                flag,
                value,
            ])
            .output()
            .unwrap();
        assert_ne!(out.status.code(), Some(0), "{value}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{value}: {err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
        .args([
            "run",
            "--sim",
            "--duration",
            "10",
            "--live-allow-host",
            "lab",
        ])
        .output()
        .unwrap();
    assert_ne!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stderr).contains("go with --live"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_limit_holds_under_a_burst_of_200_upgrades() {
    let mut p = sim_run("burst.mcap", "60", &["--live", "127.0.0.1:0"]);
    let addr = host_of(&p.wait_for("live view:"));
    let url = format!("ws://{addr}/ws");
    let gate = std::sync::Arc::new(tokio::sync::Barrier::new(200));
    let tasks: Vec<_> = (0..200)
        .map(|_| {
            let (url, gate) = (url.clone(), gate.clone());
            tokio::spawn(async move {
                gate.wait().await;
                let req = url.as_str().into_client_request().unwrap();
                match tokio::time::timeout(PATIENCE, tokio_tungstenite::connect_async(req)).await {
                    Ok(Ok((ws, _))) => Some(ws),
                    _ => None,
                }
            })
        })
        .collect();
    let mut open = Vec::new();
    for t in tasks {
        if let Some(ws) = t.await.unwrap() {
            open.push(ws);
        }
    }
    assert_eq!(open.len(), 32, "viewers let in of 200 at once");
    // (The refused upgrades' connections may still be closing: ask until answered.)
    let mut v = Value::Null;
    for _ in 0..100 {
        let (code, state) = http(&addr, &addr, "GET", "/api/state", &[], "");
        if code == 200 {
            v = serde_json::from_str(&state).unwrap();
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(v["server"]["viewers"], 32);
    // A place comes free when a viewer leaves.
    drop(open.pop());
    let mut again = None;
    for _ in 0..100 {
        if let Ok(ws) = ws_with(&url, &[]).await {
            again = Some(ws);
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(again.is_some(), "a freed place is taken again");
    drop(p);
}

/// Clients that hold half-sent requests, viewers that never read, on both servers: the
/// run still ends by itself, prints its summary and exits 0 (its samples all kept).
#[test]
fn a_run_ends_with_its_summary_whatever_the_viewers_do() {
    let mut p = sim_run(
        "stalled.mcap",
        "6",
        &[
            "--live",
            "127.0.0.1:0",
            "--foxglove",
            "127.0.0.1:0",
            "--live-window-s",
            "600",
            "--live-rate-hz",
            "100",
        ],
    );
    let live = host_of(&p.wait_for("live view:"));
    let fox = p
        .wait_for("foxglove websocket:")
        .trim_start_matches("ws://")
        .to_string();
    let mut held = Vec::new();
    for addr in [&live, &fox] {
        for _ in 0..2 {
            // A request cut off in the middle of its head.
            let mut s = TcpStream::connect(addr.as_str()).unwrap();
            s.write_all(format!("GET / HTTP/1.1\r\nHost: {addr}\r\nX-Half: ").as_bytes())
                .unwrap();
            held.push(s);
            // A body promised and never sent.
            let mut s = TcpStream::connect(addr.as_str()).unwrap();
            s.write_all(format!("POST /api/control HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{{").as_bytes()).unwrap();
            held.push(s);
        }
    }
    // Viewers that upgrade and then never read a byte.
    for _ in 0..8 {
        let mut s = TcpStream::connect(live.as_str()).unwrap();
        s.write_all(format!("GET /ws HTTP/1.1\r\nHost: {live}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n").as_bytes()).unwrap();
        held.push(s);
        let mut s = TcpStream::connect(fox.as_str()).unwrap();
        s.write_all(format!("GET / HTTP/1.1\r\nHost: {fox}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n{{\"op\":\"subscribe\"").as_bytes()).unwrap();
        held.push(s);
    }
    let (code, out, err) = p.wait();
    assert_eq!(code, Some(0), "a completed run: exit 0; stderr {err:?}");
    assert!(
        out.contains("recording ") && out.contains(" 0 dropped"),
        "the summary: {out}"
    );
    drop(held);
}

/// Ctrl-C during `replay --live` ends it, whatever its clients hold.
#[test]
fn ctrl_c_ends_replay_live_with_stalled_clients() {
    let mut p = Proc::spawn(&[
        "replay",
        "recordings/pump3-50kpa-5hz.mcap",
        "--live",
        "127.0.0.1:0",
    ]);
    let addr = host_of(&p.wait_for("live view:"));
    let mut held = Vec::new();
    for _ in 0..3 {
        let mut s = TcpStream::connect(addr.as_str()).unwrap();
        s.write_all(format!("GET /api/state HTTP/1.1\r\nHost: {addr}\r\nX-Half: ").as_bytes())
            .unwrap();
        held.push(s);
        let mut s = TcpStream::connect(addr.as_str()).unwrap();
        s.write_all(format!("GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n").as_bytes()).unwrap();
        held.push(s);
    }
    std::thread::sleep(Duration::from_millis(500));
    let kill = Command::new("kill")
        .args(["-INT", &p.pid()])
        .status()
        .unwrap();
    assert!(kill.success());
    let (code, _, err) = p.wait();
    assert_eq!(code, Some(0), "one Ctrl-C ends the replay: {err:?}");
    assert!(!err.iter().any(|l| l.contains("second signal")), "{err:?}");
    drop(held);
}

/// A half-sent request is cut off by the server (the read deadline), not held for ever.
#[test]
fn the_server_closes_a_half_sent_request() {
    let mut p = Proc::spawn(&[
        "replay",
        "recordings/pump3-50kpa-5hz.mcap",
        "--live",
        "127.0.0.1:0",
    ]);
    let addr = host_of(&p.wait_for("live view:"));
    let mut s = TcpStream::connect(addr.as_str()).unwrap();
    s.set_read_timeout(Some(PATIENCE)).unwrap();
    s.write_all(format!("GET / HTTP/1.1\r\nHost: {addr}\r\n").as_bytes())
        .unwrap();
    let mut buf = [0u8; 256];
    // The server ends it: EOF (or a reset), not our own read timeout.
    match s.read(&mut buf) {
        Ok(n) => assert!(
            n == 0 || buf.starts_with(b"HTTP/1.1 408"),
            "{:?}",
            String::from_utf8_lossy(&buf[..n])
        ),
        Err(e) => assert!(
            !matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ),
            "the server held the connection for {PATIENCE:?}: {e}"
        ),
    }
    drop(p);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_notes_escape_sequences_never_reach_the_terminal() {
    let rec = out_dir().join("note.mcap").display().to_string();
    // Not --quiet: the log goes to the operator's terminal (stderr).
    let mut p = Proc::spawn(&[
        "run",
        "--sim",
        "--duration",
        "60",
        "--output",
        &rec,
        "--overwrite",
        "--live",
        "127.0.0.1:0",
        "--live-control",
    ]);
    let addr = host_of(&p.wait_for("live view:"));
    let token = p.wait_for("live control token:");
    let note = r#"{"action":"note","text":"ok\u001b[2J\u001b]0;pwned\u0007\r\nfake: line\u009b31m\u202e"}"#;
    let (code, body) = http(
        &addr,
        &addr,
        "POST",
        "/api/control",
        &[
            ("x-pumpbench-token", &token),
            ("content-type", "application/json"),
        ],
        note,
    );
    assert_eq!(code, 200, "{body}");
    // The note as the run logs it (the page's log, the recording's /log, the terminal).
    let mut line = None;
    for _ in 0..200 {
        let (_, state) = http(&addr, &addr, "GET", "/api/state", &[], "");
        let v: Value = serde_json::from_str(&state).unwrap();
        line = v["logs"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|l| l["message"].as_str())
            .find(|m| m.starts_with("note: ok"))
            .map(String::from);
        if line.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let line = line.expect("the note in the run's log");
    assert!(
        !line.chars().any(|c| c.is_control() || c == '\u{202e}'),
        "escaped: {line:?}"
    );
    assert!(
        line.contains("\\u{1b}[2J") && line.contains("\\r\\nfake: line"),
        "{line:?}"
    );
    let (code, _) = http(
        &addr,
        &addr,
        "POST",
        "/api/control",
        &[
            ("x-pumpbench-token", &token),
            ("content-type", "application/json"),
        ],
        r#"{"action":"stop"}"#,
    );
    assert_eq!(code, 200);
    let (_, _, err) = p.wait();
    for l in &err {
        assert!(!l.contains('\u{1b}'), "no escape byte on stderr: {l:?}");
    }
}

#[test]
fn plot_of_a_cut_recording_says_that_part_of_the_run_is_missing() {
    let src = std::fs::read("recordings/pump3-50kpa-5hz.mcap").unwrap();
    let cut = out_dir().join("cut40.mcap");
    std::fs::write(&cut, &src[..src.len() * 4 / 10]).unwrap();
    let png = out_dir().join("cut40.png");
    let out = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
        .args([
            "plot",
            cut.to_str().unwrap(),
            "--output",
            png.to_str().unwrap(),
            "--overwrite",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(
        err.contains("warning:") && err.contains("only what was intact"),
        "{err}"
    );
    assert!(
        err.contains("lost") || err.contains("unfinished"),
        "says what is missing: {err}"
    );
    // The whole recording plots without a warning.
    let out = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
        .args([
            "plot",
            "recordings/pump3-50kpa-5hz.mcap",
            "--output",
            png.to_str().unwrap(),
            "--overwrite",
        ])
        .output()
        .unwrap();
    assert!(!String::from_utf8_lossy(&out.stderr).contains("warning:"));
}

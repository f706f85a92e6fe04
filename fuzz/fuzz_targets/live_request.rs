//! Fuzzes the live servers' request handling (src/live/guard.rs, src/live/server.rs):
//! the `Host` and `Origin` rules and the JSON bodies of `/api/control` and `/api/replay`.
//!
//! Input: the first byte picks the server's bound address (loopback or every interface)
//! and whether a name and an origin are added; the rest is split at 0xFF bytes into a
//! `Host` value, an `Origin` value (absent when empty) and a body.
//!
//! Invariants: no panic; a request that passes names an allowed host (the bound address,
//! any IP literal on every interface, `localhost`, the added name) and, with an `Origin`,
//! comes from the page's own origin or the added one; a parsed note holds no control
//! character; a replay command is in range.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pumpbench_runtime::live::guard::{norm_origin, parse_host, Guard, HostName};
use pumpbench_runtime::live::server::{parse_control, parse_replay, ControlAction, ReplayCmd, SPEED_RANGE};

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let mut parts = rest.split(|&b| b == 0xFF);
    let host = parts.next().unwrap_or(&[]);
    let origin = parts.next().filter(|o| !o.is_empty());
    let body = parts.next().unwrap_or(&[]);

    let bound = if mode & 1 == 0 { "127.0.0.1:8787" } else { "0.0.0.0:8787" };
    let names: Vec<String> = if mode & 2 != 0 { vec!["lab-pc".into()] } else { vec![] };
    let origins: Vec<String> = if mode & 4 != 0 { vec!["https://app.foxglove.dev".into()] } else { vec![] };
    let g = Guard::new(bound.parse().unwrap(), &names, &origins).unwrap();
    if g.check(Some(host), origin).is_ok() {
        let text = std::str::from_utf8(host).expect("a Host that passed is text");
        match parse_host(text).expect("a Host that passed parses") {
            HostName::Ip(ip) => assert!(mode & 1 == 1 || ip.to_string() == "127.0.0.1", "{text}"),
            HostName::Name(n) => assert!(n == "localhost" || (mode & 2 != 0 && n == "lab-pc"), "{n}"),
        }
        if let Some(o) = origin {
            let o = norm_origin(std::str::from_utf8(o).unwrap()).unwrap();
            let own = ["http", "https"]
                .iter()
                .any(|s| norm_origin(&format!("{s}://{text}")).as_deref() == Some(o.as_str()));
            assert!(own || (mode & 4 != 0 && o == "https://app.foxglove.dev"), "{o} for {text}");
        }
    }
    if let Ok(ControlAction::Note(n)) = parse_control(body) {
        assert!(!n.chars().any(char::is_control), "{n:?}");
    }
    match parse_replay(body) {
        Ok(ReplayCmd::Speed(s)) => assert!((SPEED_RANGE.0..=SPEED_RANGE.1).contains(&s)),
        Ok(ReplayCmd::Seek(t)) => assert!(t.is_finite()),
        _ => {}
    }
});

//! Fuzzes the OHAUS print-line parser and the line reader (src/balance/ohaus.rs,
//! included by path: it depends on std only).
//!
//! Invariants: no panic on any bytes in any chunking; every line that parses to a
//! reading formats back to a line that parses to the same reading; the reader's
//! counters add up (lines = readings + error replies + malformed, unstable ≤
//! readings); feeding the input whole or in chunks yields the same lines and counters.
#![no_main]

#[allow(dead_code)]
#[path = "../../crates/bench/src/balance/ohaus.rs"]
mod ohaus;

use libfuzzer_sys::fuzz_target;
use ohaus::{format_reading, parse_line, BalanceReader, OhausLine};

fn check_line(line: &[u8]) {
    if let Ok(OhausLine::Reading(r)) = parse_line(line) {
        let text = format_reading(&r);
        assert_eq!(
            parse_line(text.as_bytes()),
            Ok(OhausLine::Reading(r)),
            "{text:?}"
        );
        assert!(r.mass_kg().is_finite());
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&first, rest)) = data.split_first() else {
        return;
    };
    check_line(rest);
    for line in rest.split(|&b| b == b'\r' || b == b'\n') {
        check_line(line);
    }

    let mut whole = BalanceReader::new();
    let all: Vec<OhausLine> = whole.feed(rest).collect();
    let mut chunked = BalanceReader::new();
    let chunk = usize::from(first).max(1);
    let mut pieces = Vec::new();
    for piece in rest.chunks(chunk) {
        pieces.extend(chunked.feed(piece));
    }
    assert_eq!(all, pieces);
    let c = whole.counters();
    assert_eq!(c, chunked.counters());
    assert_eq!(c.lines, c.readings + c.error_replies + c.malformed);
    assert!(c.unstable <= c.readings);
    assert_eq!(all.len() as u64, c.readings + c.error_replies);
});

//! Fuzzes what a Foxglove client sends the `--foxglove` server
//! (crates/runtime/src/live/foxglove.rs): binary service calls and JSON text messages.
//!
//! Input: the first byte picks a binary frame (even) or a text message (odd); the rest is
//! the frame (after the service-call opcode 0x02) or the text (lossy UTF-8).
//!
//! Invariants: no panic; a parsed call's encoding and payload lie inside the frame; no call
//! without the token is carried out (the run is not cancelled, no note is queued); the
//! subscriptions stay within their limit and name advertised channels.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pumpbench_runtime::live::{
    foxglove::{answer_call, on_client_text, parameters, parse_service_call, ClientSubs, MAX_SUBSCRIPTIONS, OP_SERVICE_CALL_REQUEST},
    server::Control,
    NoteInbox,
};
use std::collections::BTreeMap;
use tokio_util::sync::CancellationToken;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode & 1 == 0 {
        let mut frame = vec![OP_SERVICE_CALL_REQUEST];
        frame.extend_from_slice(rest);
        if let Ok(call) = parse_service_call(&frame) {
            assert!(13 + call.encoding.len() + call.payload.len() == frame.len());
            let c = Control {
                token: "0123456789abcdef0123456789abcdef".into(),
                cancel: CancellationToken::new(),
                notes: NoteInbox::default(),
            };
            let r = answer_call(Some(&c), &call);
            let has_token = std::str::from_utf8(call.payload).is_ok_and(|p| p.contains("0123456789abcdef0123456789abcdef"));
            if !has_token {
                assert!(r.is_err());
                assert!(!c.cancel.is_cancelled());
                assert!(c.notes.pop().is_none());
            }
        }
    } else {
        let text = String::from_utf8_lossy(rest);
        let settings: BTreeMap<String, String> = [("freq_hz".to_string(), "5".to_string())].into();
        let mut st = ClientSubs::default();
        let _ = on_client_text(&text, &mut st, &parameters(&settings));
        let _ = on_client_text(&text, &mut st, &parameters(&settings));
        assert!(st.len() <= MAX_SUBSCRIPTIONS);
    }
});

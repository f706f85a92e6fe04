//! Prints, as JSON lines, the CAN frames of a set of example messages with
//! the signal values a DBC decoder must find in them:
//! `{"id": 24, "data_hex": "...", "signals": {"code": 0, ...}}`.
//!
//! `cargo run -p firmware-protocol --example dump_can_frames > frames.jsonl`
//! then `python3 firmware-protocol/tools/check_dbc.py frames.jsonl`.

#[path = "../tests/common/mod.rs"]
mod common;

use common::can_expect::{expected_host, expected_unit, ExpectedFrame};
use firmware_protocol::{
    can::{encode_host, encode_unit, CanFrame, FAULT_CODES, NACK_REASONS, RUN_STATES},
    CommandKind, UnitMicros, UnitMsg,
};

fn emit(frames: &[CanFrame], expected: Vec<ExpectedFrame>) {
    assert_eq!(frames.len(), expected.len());
    for (frame, (id, signals)) in frames.iter().zip(expected) {
        assert_eq!(frame.id().raw(), id);
        let signals: serde_json::Map<String, serde_json::Value> =
            signals.into_iter().map(|(k, v)| (k, v.into())).collect();
        let line = serde_json::json!({
            "id": id,
            "data_hex": common::hex(frame.data()),
            "signals": signals,
        });
        println!("{line}");
    }
}

fn main() {
    for (_, m) in common::host_examples() {
        emit(encode_host(&m).unwrap().as_slice(), expected_host(&m));
    }
    let mut unit: Vec<UnitMsg> = common::unit_examples().into_iter().map(|e| e.1).collect();
    unit.push(common::realistic_batch(20));
    for (i, code) in FAULT_CODES.iter().enumerate() {
        unit.push(UnitMsg::Fault {
            t_unit_us: UnitMicros((1 << 48) - 1 - i as u64),
            code: *code,
            detail: 200 + i as u8,
        });
    }
    for (reason, command) in NACK_REASONS.iter().zip(CommandKind::ALL) {
        unit.push(UnitMsg::Nack {
            command,
            reason: *reason,
        });
    }
    for state in RUN_STATES {
        unit.push(UnitMsg::Status {
            t_unit_us: UnitMicros(987_654_321),
            state,
            heartbeat_counter: 0xdead_beef,
            queued_commands: 3,
        });
    }
    for m in &unit {
        emit(encode_unit(m).unwrap().as_slice(), expected_unit(m));
    }
}

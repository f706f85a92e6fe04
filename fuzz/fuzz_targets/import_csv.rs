//! Fuzzes `pumpbench import`'s readers (src/analysis/import.rs): the text decoding (byte-order
//! marks, UTF-16, Latin-1, CR/LF), the capture parser (Tektronix MSO/DPO, TDS1000/TDS2000 per
//! channel, plain CSV) and the balance-log parser (OHAUS lines with or without times, CSV of
//! time and mass).
//!
//! Invariants: no panic on any bytes; a parsed capture has as many values per column as
//! times, at most `MAX_COLUMNS` columns, strictly increasing finite times; a parsed balance
//! log's readings are in time order with finite masses.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pumpbench_analysis::import::{decode_text, parse_balance_log, parse_capture, MAX_COLUMNS};

fuzz_target!(|data: &[u8]| {
    let text = decode_text(data);
    if let Ok(cap) = parse_capture(&text) {
        assert!(cap.columns.len() <= MAX_COLUMNS);
        assert_eq!(cap.columns.len(), cap.values.len());
        for v in &cap.values {
            assert_eq!(v.len(), cap.t_s.len());
        }
        assert!(cap.t_s.iter().all(|t| t.is_finite()));
        assert!(cap.t_s.windows(2).all(|w| w[0] < w[1]));
    }
    for interval in [None, Some(1.0)] {
        if let Ok(log) = parse_balance_log(&text, 0.0, interval) {
            assert!(log.readings.windows(2).all(|w| w[0].0 <= w[1].0));
            assert!(log.readings.iter().all(|r| r.1.is_finite() && r.0.is_finite()));
        }
    }
});

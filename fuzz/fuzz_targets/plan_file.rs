//! Fuzzes the experiment plan's parser (`run --plan PLAN.toml`).
//!
//! Input: any bytes, as the file's text when they are UTF-8.
//! Invariants: no panic; a plan that parses has at least one and at most
//! `MAX_SEGMENTS` segments, each within the file's own ranges.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pumpbench_runtime::experiment::{parse, SegmentDrive, SegmentLength, MAX_SEGMENTS};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(plan) = parse(text) else { return };
    assert!(!plan.segments.is_empty() && plan.segments.len() <= MAX_SEGMENTS);
    for s in &plan.segments {
        if let Some(p) = s.p0_pa {
            assert!(p > 0.0 && p <= 1e6);
        }
        match s.drive {
            Some(SegmentDrive::Freq { freq_hz }) => assert!(freq_hz > 0.0 && freq_hz <= 1000.0),
            Some(SegmentDrive::TargetQ { q_av_m3_s }) => assert!(q_av_m3_s > 0.0),
            None => {}
        }
        match s.length {
            SegmentLength::Cycles(n) => assert!(n >= 1),
            SegmentLength::Duration(d) => assert!(d > 0.0 && d.is_finite()),
        }
    }
});

//! Recordings from outside: arbitrary bytes, and valid MCAP containers with hostile
//! contents (fuzzer-chosen metadata values, message payloads and timestamps, then
//! optionally cut or with bytes flipped), through the salvaging reader, the input decoder
//! and the host core. No input may panic, abort, allocate beyond the budget or hang.

#![no_main]

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use mcap::records::{MessageHeader, Metadata};
use mcap::{WriteOptions, Writer};
use pumpbench_analysis::fit::simulated::sim_core_config;
use pumpbench_model::pump::Drive;
use pumpbench_model::pump::Preset;
use pumpbench_model::pump::Pump;
use pumpbench_model::sequence::Sequence;
use pumpbench_record::salvage::salvage_bytes;
use pumpbench_record::salvage::ReadLimits;
use pumpbench_host_core::core::HostCore;
use pumpbench_host_core::core::ModelBudget;
use pumpbench_host_core::events::Discard;
use pumpbench_record::inputs::feed;
use pumpbench_record::inputs::load_inputs_from_bytes;

/// A small budget, so that a hostile size is caught quickly.
const LIMITS: ReadLimits = ReadLimits {
    max_file_bytes: 1 << 20,
    max_record_bytes: 1 << 20,
    max_decompressed_bytes: 16 << 20,
    max_message_bytes: 4 << 20,
    max_messages: 20_000,
};

const TOPICS: [&str; 8] = [
    "/unit/raw_batch",
    "/unit/step",
    "/link/gap",
    "/balance/reading",
    "/link/stats",
    "/log",
    "/unit/status",
    "/signal/q_measured",
];

/// The core configuration of a simulated run, as JSON (a valid base to perturb).
fn base_config() -> &'static serde_json::Value {
    static CFG: OnceLock<serde_json::Value> = OnceLock::new();
    CFG.get_or_init(|| {
        let drive = Drive {
            p0_pa: 30e3,
            freq_hz: 5.0,
            sequence: Sequence::default(),
        };
        serde_json::to_value(sim_core_config(&Pump::preset(Preset::III), &drive)).unwrap()
    })
}

struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn u8(&mut self) -> u8 {
        match self.0.split_first() {
            Some((&b, rest)) => {
                self.0 = rest;
                b
            }
            None => 0,
        }
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }
    fn u64(&mut self) -> u64 {
        u64::from(self.u32()) | (u64::from(self.u32()) << 32)
    }
    fn f64(&mut self) -> f64 {
        f64::from_bits(self.u64())
    }
    fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// A recording built from the fuzzer's choices.
fn build(input: &[u8]) -> Vec<u8> {
    let mut b = Bytes(input);
    let mut cfg = base_config().clone();
    // One hostile metadata value.
    match b.u8() % 8 {
        1 => cfg["calibrator"]["history_len"] = b.u64().into(),
        2 => cfg["model_step_s"] = serde_json::json!(b.f64()),
        3 => cfg["decimate"] = b.u32().into(),
        4 => cfg["drive"]["freq_hz"] = serde_json::json!(b.f64()),
        5 => cfg["channel_mask"] = b.u8().into(),
        6 => cfg["calibrator"]["max_sample_gap_s"] = serde_json::json!(b.f64()),
        7 => cfg["options"]["modes"] = b.u64().into(),
        _ => {}
    }
    let chunk = 64 + u64::from(b.u8()) * 16;
    let compression = match b.u8() % 3 {
        0 => None,
        1 => Some(mcap::Compression::Zstd),
        _ => Some(mcap::Compression::Lz4),
    };
    let mut w = Writer::with_options(
        Cursor::new(Vec::new()),
        WriteOptions::new()
            .chunk_size(Some(chunk))
            .compression(compression),
    )
    .unwrap();
    let start_ns: u64 = 1_700_000_000_000_000_000;
    let mut rc = BTreeMap::new();
    rc.insert("core_config".to_string(), cfg.to_string());
    rc.insert("start_time_unix_ns".to_string(), start_ns.to_string());
    w.write_metadata(&Metadata {
        name: "run_config".into(),
        metadata: rc,
    })
    .unwrap();
    let ids: Vec<u16> = TOPICS
        .iter()
        .map(|t| w.add_channel(0, t, "json", &BTreeMap::new()).unwrap())
        .collect();
    // A unit clock that mostly runs on in batch steps and sometimes jumps.
    let mut clock: u64 = 1_000_000;
    let mut seq: u32 = 0;
    let mut n = 0u32;
    while !b.is_empty() && n < 2000 {
        n += 1;
        let op = b.u8();
        let jump = b.u8();
        let dt: u32 = match jump % 4 {
            0 => 1000,
            1 => 1 + u32::from(b.u8()) * 50,
            2 => b.u32(),
            _ => 1000,
        };
        let samples = u64::from(b.u8() % 50);
        clock = match jump {
            0..=219 => clock.wrapping_add(samples * u64::from(dt)),
            220..=239 => clock.wrapping_add(u64::from(b.u32())),
            240..=249 => clock.wrapping_sub(u64::from(b.u32())),
            _ => b.u64(),
        };
        let (topic, payload) = match op % 8 {
            0..=2 => {
                seq = if b.u8() < 250 {
                    seq.wrapping_add(1)
                } else {
                    b.u32()
                };
                let cc = if b.u8() < 240 { 3 } else { b.u8() % 8 };
                let counts: Vec<u16> = (0..samples * u64::from(cc))
                    .map(|i| 2000 + (i as u16 % 7) * 40)
                    .collect();
                (
                    0,
                    serde_json::json!({"t_s": 0.0, "t0_us": clock, "dt_us": dt, "sequence": seq,
                        "channel_count": cc, "counts": counts}),
                )
            }
            3 => {
                let step = b.u8() % 8;
                let cycle = if b.u8() < 240 {
                    u32::from(b.u8() % 8)
                } else {
                    b.u32()
                };
                let code = |x: u8| x % 3;
                (
                    1,
                    serde_json::json!({"t_s": 0.0, "t_unit_us": clock, "step_index": step,
                        "cycle_index": cycle, "lines": {"v1_state": code(b.u8()),
                        "c_state": code(b.u8()), "v2_state": code(b.u8())}}),
                )
            }
            4 => {
                let lost = b.u8() % 2 == 0;
                (
                    2,
                    serde_json::json!({"t_s": 0.0, "event": if lost {"lost"} else {"resumed"},
                        "reason": "x", "t_lost_s": 0.0, "gap_s": 0.0, "wall_gap_s": b.f64().abs().min(1e300),
                        "attempts": b.u8(), "unit_clock_reset": false}),
                )
            }
            5 => (
                3,
                serde_json::json!({"t_s": (clock as f64) * 1e-6, "mass_g": f64::from(b.u8()) * 0.01,
                    "stable": true, "raw_line": ""}),
            ),
            _ => {
                // Whatever bytes, on any topic.
                let len = usize::from(b.u8());
                let t = usize::from(b.u8()) % TOPICS.len();
                let raw: Vec<u8> = (0..len).map(|_| b.u8()).collect();
                let h = MessageHeader {
                    channel_id: ids[t],
                    sequence: n,
                    log_time: start_ns.wrapping_add(clock.wrapping_mul(1000)),
                    publish_time: 0,
                };
                w.write_to_known_channel(&h, &raw).unwrap();
                continue;
            }
        };
        let h = MessageHeader {
            channel_id: ids[topic],
            sequence: n,
            log_time: start_ns.wrapping_add(clock.wrapping_mul(1000)),
            publish_time: 0,
        };
        w.write_to_known_channel(&h, payload.to_string().as_bytes())
            .unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

fn run(bytes: &[u8]) {
    let _ = salvage_bytes(bytes, &LIMITS);
    let Ok(data) = load_inputs_from_bytes(bytes, Path::new("fuzz.mcap"), &LIMITS) else {
        return;
    };
    let Ok(mut core) = HostCore::new(data.cfg.clone()) else {
        return;
    };
    // A small work budget, as for the reader: a hostile time span meets it quickly.
    core.set_model_budget(ModelBudget {
        base_steps: 2e5,
        steps_per_sample: 64.0,
    });
    let _ = feed(&mut core, &data.inputs, &mut Discard);
    let _ = core.summary();
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode & 1 == 0 {
        run(rest);
        return;
    }
    // Split: the recording's choices, then the damage.
    let cut = rest.len() * usize::from(mode >> 4) / 16;
    let (choices, damage) = rest.split_at(cut.max(rest.len() / 2));
    let mut bytes = build(choices);
    if mode & 2 != 0 && !bytes.is_empty() {
        // Flip bytes where the damage says.
        for pair in damage.chunks(3) {
            if let [a, b, x] = pair {
                let at = (usize::from(*a) << 8 | usize::from(*b)) % bytes.len();
                bytes[at] ^= x;
            }
        }
    }
    if mode & 4 != 0 && !damage.is_empty() {
        let keep = bytes.len() * usize::from(damage[0]) / 256;
        bytes.truncate(keep);
    }
    run(&bytes);
});

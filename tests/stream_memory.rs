//! A recording of more than twice the payload the reader used to accept (2 GiB of message
//! payloads per file) replays in bounded memory.
//!
//! Generating such a recording with `run` takes about 3.5 h of bench time at 10 kHz: too
//! slow for CI. The equivalent used here: a synthetic recording written directly, 4.5 GiB
//! of payloads in 1 MiB messages on `/signal/volts` (a topic `replay` reads and skips: it
//! recomputes it), in 4 MiB zstd chunks, so the file on disk stays a few MB while every
//! byte of payload is read, decompressed, CRC-checked and merged by the stream exactly as
//! a real recording's are. The core's own memory over a long run is measured by the soak
//! (`tools/soak.sh`); this test measures the reading side, which is what held whole
//! recordings in memory. Its own process (an integration test binary) makes the peak
//! resident memory (VmHWM) its own.

use std::{collections::BTreeMap, io::BufWriter, path::PathBuf};

use mcap::{
    records::{MessageHeader, Metadata},
    WriteOptions, Writer,
};
use pumpbench_analysis::fit::simulated::sim_core_config;
use pumpbench_model::{
    pump::{Drive, Preset, Pump},
    sequence::Sequence,
};
use pumpbench_record::{salvage::ReadLimits, stream::RunStream};

/// The reader's former per-file budget of message payloads, bytes.
const OLD_PAYLOAD_BUDGET: u64 = 2 << 30;
const MESSAGE_BYTES: usize = 1 << 20;
/// Peak resident memory allowed for the whole test, bytes: far below the payload (measured:
/// 19.8 MB, and 32 s of wall time on the shared 2-core machine at opt-level 2).
const MEMORY_BOUND: u64 = 64 << 20;

fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn write_recording(path: &PathBuf, messages: u64) {
    let file = BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = Writer::with_options(
        file,
        WriteOptions::new()
            .chunk_size(Some(4 << 20))
            .compression(Some(mcap::Compression::Zstd)),
    )
    .unwrap();
    let drive = Drive {
        p0_pa: 30e3,
        freq_hz: 5.0,
        sequence: Sequence::default(),
    };
    let cfg = sim_core_config(&Pump::preset(Preset::III), &drive);
    let start_ns: u64 = 1_700_000_000_000_000_000;
    let mut rc = BTreeMap::new();
    rc.insert(
        "core_config".to_string(),
        serde_json::to_string(&cfg).unwrap(),
    );
    rc.insert("start_time_unix_ns".to_string(), start_ns.to_string());
    w.write_metadata(&Metadata {
        name: "run_config".into(),
        metadata: rc,
    })
    .unwrap();
    let ch = w
        .add_channel(0, "/signal/volts", "json", &BTreeMap::new())
        .unwrap();
    // One payload, reused: a JSON-looking message that compresses to almost nothing.
    let mut payload = b"{\"t_s\":0.0,\"volts\":[".to_vec();
    while payload.len() < MESSAGE_BYTES - 2 {
        payload.extend_from_slice(b"1.25,");
    }
    payload.truncate(MESSAGE_BYTES - 2);
    payload.extend_from_slice(b"]}");
    for i in 0..messages {
        let h = MessageHeader {
            channel_id: ch,
            sequence: i as u32,
            log_time: start_ns + i * 1_000_000,
            publish_time: start_ns + i * 1_000_000,
        };
        w.write_to_known_channel(&h, &payload).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn a_recording_of_twice_the_old_payload_budget_replays_in_bounded_memory() {
    if peak_rss_bytes().is_none() {
        eprintln!("skipped: no /proc/self/status (VmHWM) on this system");
        return;
    }
    let dir = std::env::temp_dir().join(format!("pumpbench-stream-memory-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("big.mcap");
    let messages = (2 * OLD_PAYLOAD_BUDGET + (512 << 20)) / MESSAGE_BYTES as u64;
    write_recording(&path, messages);
    let on_disk = std::fs::metadata(&path).unwrap().len();

    // The stream gives every message, in order.
    let mut stream = RunStream::open(std::slice::from_ref(&path), &ReadLimits::default()).unwrap();
    let (mut n, mut bytes, mut last) = (0u64, 0u64, 0u64);
    while let Some(m) = stream.next_message().unwrap() {
        assert!(m.log_time.0 >= last);
        last = m.log_time.0;
        n += 1;
        bytes += m.data.len() as u64;
    }
    assert!(stream.damage().is_intact());
    assert_eq!(n, messages);
    assert!(bytes > 2 * OLD_PAYLOAD_BUDGET, "{bytes} bytes of payload");

    // And `replay` reads it through (nothing to recompute: no raw samples).
    let report =
        pumpbench_analysis::replay::replay_stream(std::slice::from_ref(&path), None, None, None)
            .expect("replays");
    assert_eq!(report.damage, None);
    let peak = peak_rss_bytes().unwrap();
    eprintln!(
        "{messages} messages, {:.2} GiB of payload, {:.1} MB on disk: peak resident {:.1} MB",
        bytes as f64 / f64::from(1u32 << 30),
        on_disk as f64 / 1e6,
        peak as f64 / 1e6
    );
    assert!(
        peak < MEMORY_BOUND,
        "peak resident memory {} MB exceeds {} MB",
        peak >> 20,
        MEMORY_BOUND >> 20
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

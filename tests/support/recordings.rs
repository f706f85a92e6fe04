//! Building damaged and hostile recordings in a test: the chunks of a file, and a copy
//! of a recording with its metadata and messages edited.

use pumpbench_record::Recording;
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

/// A committed recording.
pub fn committed(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("recordings")
        .join(name)
}

/// A scratch file for this test process.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-damage-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// The top-level records of a well-formed MCAP file: (offset, opcode, record length
/// including its 9-byte header).
pub fn records(bytes: &[u8]) -> Vec<(usize, u8, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() - 8 {
        let op = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        out.push((pos, op, 9 + len));
        if op == 0x02 {
            break;
        }
        pos += 9 + len;
    }
    out
}

/// The chunk records: (offset, record length).
pub fn chunks(bytes: &[u8]) -> Vec<(usize, usize)> {
    records(bytes)
        .into_iter()
        .filter(|r| r.1 == 0x06)
        .map(|r| (r.0, r.2))
        .collect()
}

/// The chunk's message times from its header: (start, end), ns.
pub fn chunk_times(bytes: &[u8], offset: usize) -> (u64, u64) {
    let h = &bytes[offset + 9..];
    (
        u64::from_le_bytes(h[0..8].try_into().unwrap()),
        u64::from_le_bytes(h[8..16].try_into().unwrap()),
    )
}

/// The run's start on the wall clock (`run_config.start_time_unix_ns`).
pub fn start_unix_ns(path: &Path) -> u64 {
    Recording::open(path).unwrap().metadata().unwrap()["run_config"]["start_time_unix_ns"]
        .parse()
        .unwrap()
}

/// Writes a copy of `src` to `dst` with `meta` applied to its metadata and `edit` to
/// every message's JSON (topic, payload).
pub fn rewrite(
    src: &Path,
    dst: &Path,
    meta: impl Fn(&mut BTreeMap<String, BTreeMap<String, String>>),
    mut edit: impl FnMut(&str, &mut serde_json::Value),
) {
    let rec = Recording::open(src).unwrap();
    let mut metadata = rec.metadata().unwrap();
    meta(&mut metadata);
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(dst).unwrap())).unwrap();
    let mut ids = BTreeMap::new();
    for c in rec.channels().unwrap() {
        let schema = w
            .add_schema(&c.schema_name, &c.schema_encoding, &c.schema_data)
            .unwrap();
        let id = w
            .add_channel(schema, &c.topic, &c.message_encoding, &BTreeMap::new())
            .unwrap();
        ids.insert(c.topic.clone(), id);
    }
    for (name, m) in metadata {
        w.write_metadata(&mcap::records::Metadata { name, metadata: m })
            .unwrap();
    }
    for m in rec.messages().unwrap() {
        let mut v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        edit(&m.topic, &mut v);
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ids[&m.topic],
                sequence: m.sequence,
                log_time: m.log_time.0,
                publish_time: m.publish_time.0,
            },
            &serde_json::to_vec(&v).unwrap(),
        )
        .unwrap();
    }
    w.finish().unwrap();
}

//! Recorder throughput for raw batches against the bare `mcap` writer.
//!
//! `cargo test --release --test record_throughput -- --ignored --nocapture`
//! (to be moved into `benches/` by the lead).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use pumpbench::record::*;

/// Batches per run: 5 channels × 48 samples = 240 counts each.
const BATCHES: u32 = 40_000;
const COUNTS_PER_BATCH: usize = 240;
const RUNS: usize = 5;

/// Sensor-like counts: a slow pressure wave plus a few counts of noise.
fn batches() -> Vec<RawBatch> {
    let mut noise = 0x2545_f491_u32;
    (0..BATCHES)
        .map(|i| {
            let counts = (0..COUNTS_PER_BATCH)
                .map(|k| {
                    noise ^= noise << 13;
                    noise ^= noise >> 17;
                    noise ^= noise << 5;
                    let n = (i as usize * 48 + k / 5) as f64;
                    let base = 2048.0 + 800.0 * (n * 2.0 * std::f64::consts::PI / 6000.0).sin();
                    (base as i32 + (noise % 9) as i32 - 4) as u16
                })
                .collect();
            RawBatch {
                t0_us: u64::from(i) * 48_000,
                dt_us: 1000,
                sequence: i,
                channel_count: 5,
                counts,
            }
        })
        .collect()
}

fn fresh(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    let _ = std::fs::remove_file(&p);
    p
}

/// The bare mcap writer, same options, serializing in the loop.
fn bare_mcap(path: &Path, batches: &[RawBatch], pre_encoded: Option<&[Vec<u8>]>) -> Duration {
    let options = RecorderOptions::default();
    let start = Instant::now();
    let file = File::create(path).unwrap();
    let mut w = options
        .mcap_write_options()
        .create(BufWriter::with_capacity(64 * 1024, file))
        .unwrap();
    let schema = serde_json::to_vec(&Topic::UnitRawBatch.json_schema()).unwrap();
    let sid = w
        .add_schema(Topic::UnitRawBatch.schema_name(), "jsonschema", &schema)
        .unwrap();
    let cid = w
        .add_channel(sid, Topic::UnitRawBatch.name(), "json", &BTreeMap::new())
        .unwrap();
    for (i, b) in batches.iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: cid,
            sequence: i as u32,
            log_time: b.t0_us * 1000,
            publish_time: b.t0_us * 1000,
        };
        match pre_encoded {
            Some(enc) => w.write_to_known_channel(&header, &enc[i]).unwrap(),
            None => {
                let data = serde_json::to_vec(b).unwrap();
                w.write_to_known_channel(&header, &data).unwrap();
            }
        }
    }
    w.finish().unwrap();
    drop(w);
    start.elapsed()
}

fn recorder(path: &Path, batches: &[RawBatch]) -> Duration {
    let start = Instant::now();
    let rec = Recorder::create(path, &RunMetadata::default()).unwrap();
    for b in batches {
        rec.record_blocking(Nanos::from_us(b.t0_us), b).unwrap();
    }
    let summary = rec.close().unwrap();
    assert_eq!(summary.stats.total_dropped(), 0);
    start.elapsed()
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

#[test]
#[ignore = "benchmark; run with --release -- --ignored --nocapture"]
fn recorder_throughput_vs_bare_mcap() {
    let dir = std::env::temp_dir().join(format!("pumpbench-record-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let data = batches();
    let encoded: Vec<Vec<u8>> = data
        .iter()
        .map(|b| serde_json::to_vec(b).unwrap())
        .collect();
    let json_bytes: usize = encoded.iter().map(Vec::len).sum();
    let counts = BATCHES as f64 * COUNTS_PER_BATCH as f64;

    let (mut t_bare, mut t_bare_pre, mut t_rec) = (vec![], vec![], vec![]);
    let (mut size_bare, mut size_rec) = (0, 0);
    for _ in 0..RUNS {
        let p = fresh(&dir, "bare.mcap");
        t_bare.push(bare_mcap(&p, &data, None));
        size_bare = std::fs::metadata(&p).unwrap().len();
        let p = fresh(&dir, "bare_pre.mcap");
        t_bare_pre.push(bare_mcap(&p, &data, Some(&encoded)));
        let p = fresh(&dir, "rec.mcap");
        t_rec.push(recorder(&p, &data));
        size_rec = std::fs::metadata(&p).unwrap().len();
        assert_eq!(
            Recording::open(&p).unwrap().counts().unwrap()["/unit/raw_batch"],
            u64::from(BATCHES)
        );
    }
    let report = |name: &str, t: Duration, size: u64| {
        let s = t.as_secs_f64();
        eprintln!(
            "{name:<34} median {:>7.1} ms  {:>6.2} M counts/s  {:>6.2} M samples/s (5 ch)  \
             {:>6.1} MB/s JSON in  {:>5.1} MB/s file out",
            s * 1e3,
            counts / s / 1e6,
            counts / 5.0 / s / 1e6,
            json_bytes as f64 / s / 1e6,
            size as f64 / s / 1e6
        );
    };
    let (mb, mbp, mr) = (median(t_bare), median(t_bare_pre), median(t_rec));
    eprintln!(
        "{BATCHES} raw batches × {COUNTS_PER_BATCH} counts, {:.1} MB JSON, {RUNS} runs, \
         files {size_bare} B (bare) / {size_rec} B (recorder)",
        json_bytes as f64 / 1e6
    );
    report("bare mcap (serialize in loop)", mb, size_bare);
    report("bare mcap (pre-encoded JSON)", mbp, size_bare);
    report("Recorder (record_blocking+close)", mr, size_rec);
    let ratio = mb.as_secs_f64() / mr.as_secs_f64();
    let ratio_pre = mbp.as_secs_f64() / mr.as_secs_f64();
    eprintln!(
        "throughput ratio recorder / bare = {ratio:.2} (vs pre-encoded bare: {ratio_pre:.2})"
    );
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        ratio >= 0.8,
        "recorder reaches only {ratio:.2} of the bare writer"
    );
}

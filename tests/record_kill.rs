//! A recording killed with SIGKILL keeps everything flushed before the kill.
//!
//! The parent test runs this test executable again as a child, filtered to the
//! ignored `record_kill_child` test, which records until it is killed.
#![allow(clippy::disallowed_methods)] // waits on and measures the wall clock; unbounded test pipes

use std::{
    path::PathBuf,
    process::{Command, Stdio},
    time::{Duration, Instant},
};

use pumpbench_record::*;

const PATH_ENV: &str = "PUMPBENCH_RECORD_KILL_PATH";
/// Batch period of the child, µs (48 samples at 1 kHz).
const BATCH_US: u64 = 48_000;
/// The child sends a batch every this many wall-clock ms (≈ 5× real time).
const SEND_EVERY_MS: u64 = 10;

fn batch(i: u32) -> RawBatch {
    RawBatch {
        t_s: (u64::from(i) * BATCH_US) as f64 * 1e-6,
        t0_us: u64::from(i) * BATCH_US,
        dt_us: 1000,
        sequence: i,
        channel_count: 5,
        counts: (0..240).map(|k| ((i + k) % 4096) as u16).collect(),
    }
}

/// Child side: records until killed (at most 60 s, so an orphan ends by itself).
/// Does nothing without the environment variable.
#[test]
#[ignore = "child process of recording_survives_sigkill"]
fn record_kill_child() {
    let Some(path) = std::env::var_os(PATH_ENV) else {
        return;
    };
    let rec = Recorder::create(PathBuf::from(path), &RunMetadata::default()).unwrap();
    let start = Instant::now();
    let mut i = 0u32;
    while start.elapsed() < Duration::from_secs(60) {
        let now = Nanos::from_duration(start.elapsed());
        rec.record_blocking(now, &batch(i)).unwrap();
        rec.record_blocking(
            now,
            &DeltaP {
                t_s: now.as_secs_f64(),
                p_a_pa: f64::from(i),
                p_b_pa: 0.0,
                delta_p_pa: f64::from(i),
            },
        )
        .unwrap();
        i += 1;
        std::thread::sleep(Duration::from_millis(SEND_EVERY_MS));
    }
}

#[test]
fn recording_survives_sigkill() {
    let dir = std::env::temp_dir().join(format!("pumpbench-record-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("killed.mcap");

    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "record_kill_child", "--nocapture"])
        .env(PATH_ENV, &path)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // Start the clock once the file exists (the child has started recording).
    let deadline = Instant::now() + Duration::from_secs(20);
    while !path.exists() {
        assert!(Instant::now() < deadline, "child never created {path:?}");
        if let Some(status) = child.try_wait().unwrap() {
            panic!("child exited early: {status}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let started = Instant::now();
    std::thread::sleep(Duration::from_millis(2500));
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    let ran = started.elapsed();
    assert!(!status.success(), "the child should have been killed");

    // A strict reader rejects the file (no summary, no footer)...
    assert!(Recording::open(&path).unwrap().summary().is_err());
    // ...the streaming reader reads it up to the last flushed chunk.
    let read = read_tolerant(&path).unwrap();
    assert!(!read.end.is_complete(), "a killed file cannot be complete");
    assert!(read.metadata.contains_key("versions"));
    assert_eq!(read.channels.len(), Topic::COUNT);
    let batches = decode_all::<RawBatch>(&read.messages, &path).unwrap();
    let deltas = decode_all::<DeltaP>(&read.messages, &path).unwrap();
    assert!(!batches.is_empty());
    // Batches are complete and in order, without gaps, from the first one.
    for (k, (_, b)) in batches.iter().enumerate() {
        assert_eq!(*b, batch(k as u32));
    }
    for (k, (_, d)) in deltas.iter().enumerate() {
        assert_eq!(d.p_a_pa, k as f64);
    }
    // Log times are monotone.
    let times: Vec<Nanos> = read.messages.iter().map(|m| m.log_time).collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]));
    // At least ~1 s of the ~2.5 s before the kill is there (flush every 0.5 s).
    let span_s = batches.last().unwrap().0.as_secs_f64() - batches[0].0.as_secs_f64();
    eprintln!(
        "killed after {:.2} s: {} batches, {} ΔP messages, {:.2} s of data, {} bytes, end {:?}",
        ran.as_secs_f64(),
        batches.len(),
        deltas.len(),
        span_s,
        std::fs::metadata(&path).unwrap().len(),
        read.end
    );
    assert!(span_s >= 1.0, "only {span_s:.2} s survived");
    assert!(batches.len() as u64 >= 1000 / (SEND_EVERY_MS + 5));
    if std::env::var_os("PUMPBENCH_KEEP_KILLED").is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    } else {
        eprintln!("kept {}", path.display());
    }
}

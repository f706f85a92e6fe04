//! Unit tests that need crate-private hooks (a failing sink in place of a file).

use std::{
    io::{self, Cursor, Seek, SeekFrom, Write},
    sync::{Arc, Mutex},
};

use super::*;

/// An in-memory sink that fails with `StorageFull` once `limit` bytes are written,
/// like a disk filling up.
#[derive(Clone)]
pub(crate) struct FillingDisk {
    data: Arc<Mutex<Cursor<Vec<u8>>>>,
    limit: Arc<Mutex<usize>>,
}

impl FillingDisk {
    pub(crate) fn new(limit: usize) -> Self {
        FillingDisk {
            data: Arc::default(),
            limit: Arc::new(Mutex::new(limit)),
        }
    }
    pub(crate) fn bytes(&self) -> Vec<u8> {
        self.data.lock().unwrap().get_ref().clone()
    }
    fn len(&self) -> usize {
        self.data.lock().unwrap().get_ref().len()
    }
    fn set_limit(&self, limit: usize) {
        *self.limit.lock().unwrap() = limit;
    }
}

impl Write for FillingDisk {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let limit = *self.limit.lock().unwrap();
        let mut data = self.data.lock().unwrap();
        let room = limit.saturating_sub(data.get_ref().len());
        if room == 0 {
            return Err(io::Error::new(io::ErrorKind::StorageFull, "disk full"));
        }
        let n = buf.len().min(room);
        data.write(&buf[..n])
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl Seek for FillingDisk {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        self.data.lock().unwrap().seek(pos)
    }
}

fn batch(i: u32) -> RawBatch {
    RawBatch {
        t_s: 0.0,
        t0_us: u64::from(i) * 48_000,
        dt_us: 1000,
        sequence: i,
        channel_count: 5,
        // Poorly compressible, so the disk fills quickly.
        counts: (0..240u32)
            .map(|k| ((i.wrapping_mul(2_654_435_761) ^ k.wrapping_mul(40_503)) % 4096) as u16)
            .collect(),
    }
}

#[test]
fn full_disk_stops_cleanly_with_a_typed_error_and_keeps_flushed_data() {
    let disk = FillingDisk::new(usize::MAX);
    let rec = Recorder::start(
        "/virtual/full.mcap".into(),
        disk.clone(),
        &RunMetadata::default(),
        &RecorderOptions::default(),
    )
    .unwrap();
    for i in 0..50 {
        rec.record_blocking(Nanos::from_us(u64::from(i) * 48_000), &batch(i))
            .unwrap();
    }
    rec.flush().unwrap();
    let flushed_len = disk.len();
    // The disk fills 4 KiB later; keep recording until the writer notices.
    disk.set_limit(flushed_len + 4096);
    let mut stopped_at = None;
    for i in 50..100_000 {
        match rec.record_blocking(Nanos::from_us(u64::from(i) * 48_000), &batch(i)) {
            Ok(()) => {
                if i % 20 == 0 {
                    let _ = rec.flush();
                }
            }
            Err(RecordError::Stopped { path, topic }) => {
                assert_eq!(path, std::path::Path::new("/virtual/full.mcap"));
                assert_eq!(topic, Topic::UnitRawBatch);
                stopped_at = Some(i);
                break;
            }
            Err(other) => panic!("unexpected {other}"),
        }
    }
    assert!(
        stopped_at.is_some(),
        "the writer never reported the full disk"
    );
    let stats = rec.stats();
    assert!(stats.first_error.is_some());
    assert!(stats.dropped(Topic::UnitRawBatch) >= 1);
    let err = rec.close().unwrap_err();
    assert_eq!(err.io_kind(), Some(io::ErrorKind::StorageFull), "{err:?}");
    assert!(
        err.to_string().contains("/virtual/full.mcap"),
        "error names the file: {err}"
    );

    // Everything flushed before the disk filled is still readable.
    let bytes = disk.bytes();
    let reader = StreamingReader::new(Cursor::new(bytes));
    let mut reader = reader;
    let batches: Vec<RawBatch> = reader
        .by_ref()
        .filter(|m| m.topic() == Some(Topic::UnitRawBatch))
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    assert!(
        batches.len() >= 50,
        "only {} batches survived",
        batches.len()
    );
    for (i, b) in batches.iter().enumerate() {
        assert_eq!(*b, batch(i as u32));
    }
    assert!(!reader.end().unwrap().is_complete());
    assert!(reader.metadata().contains_key(METADATA_VERSIONS));
}

#[test]
fn a_sink_that_fails_at_once_fails_create() {
    let disk = FillingDisk::new(0);
    let err = Recorder::start(
        "/virtual/none.mcap".into(),
        disk,
        &RunMetadata::default(),
        &RecorderOptions::default(),
    )
    .unwrap_err();
    assert!(matches!(err, RecordError::Write { .. }), "{err:?}");
    assert_eq!(err.io_kind(), Some(io::ErrorKind::StorageFull));
}

#[test]
fn invalid_options_are_refused() {
    for options in [
        RecorderOptions {
            queue_capacity_messages: 0,
            ..Default::default()
        },
        RecorderOptions {
            flush_interval: std::time::Duration::from_secs(5),
            ..Default::default()
        },
        RecorderOptions {
            chunk_size_bytes: 10,
            ..Default::default()
        },
    ] {
        let err = Recorder::start(
            "/virtual/x.mcap".into(),
            FillingDisk::new(usize::MAX),
            &RunMetadata::default(),
            &options,
        )
        .unwrap_err();
        assert!(matches!(err, RecordError::InvalidOption { .. }), "{err:?}");
    }
}

#[test]
fn nanos_conversions_saturate() {
    assert_eq!(Nanos::from_secs_f64(1.5), Nanos(1_500_000_000));
    assert_eq!(Nanos::from_secs_f64(-1.0), Nanos(0));
    assert_eq!(Nanos::from_secs_f64(f64::NAN), Nanos(0));
    assert_eq!(Nanos::from_us(u64::MAX), Nanos(u64::MAX));
    assert_eq!(Nanos::from_us(3), Nanos(3000));
    assert!((Nanos(2_500_000_000).as_secs_f64() - 2.5).abs() < 1e-12);
}

#[test]
fn core_inputs_are_logged_on_a_clock_that_never_goes_back() {
    use crate::writer::log_time_after;
    // In order: the time itself; at or before the last: 1 ns after it.
    assert_eq!(log_time_after(None, 5), 5);
    assert_eq!(log_time_after(Some(5), 9), 9);
    assert_eq!(log_time_after(Some(9), 9), 10);
    assert_eq!(log_time_after(Some(10), 3), 11);
    assert_eq!(log_time_after(Some(u64::MAX), 3), u64::MAX);
}

#[test]
fn only_older_pumpbench_recordings_feed_the_core_in_file_order() {
    use crate::inputs::{feeds_in_file_order, Metadata};
    let versions = |format: Option<&str>, pumpbench: bool| {
        let mut v = std::collections::BTreeMap::new();
        if pumpbench {
            v.insert("pumpbench".to_string(), "0.1.0".to_string());
        }
        if let Some(f) = format {
            v.insert("recording_format".to_string(), f.to_string());
        }
        let mut m = Metadata::new();
        m.insert(METADATA_VERSIONS.to_string(), v);
        m
    };
    assert!(feeds_in_file_order(&versions(Some("2"), true)));
    assert!(feeds_in_file_order(&versions(Some("1"), true)));
    assert!(!feeds_in_file_order(&versions(
        Some(&RECORDING_FORMAT.to_string()),
        true
    )));
    // Another program's file (no versions, or not pumpbench's): by log time.
    assert!(!feeds_in_file_order(&Metadata::new()));
    assert!(!feeds_in_file_order(&versions(Some("2"), false)));
    assert!(!feeds_in_file_order(&versions(None, true)));
}

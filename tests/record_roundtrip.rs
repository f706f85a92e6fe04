//! Public behaviour of the recorder: round trip on every topic, schemas and
//! metadata, Drop finishes the file, counted drops, up-front path checks,
//! time-based flushing.

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
    time::Duration,
};

use firmware_protocol::{FaultCode, LineState, LineStates, RunState};
use pumpbench_record::*;

fn scratch(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("pumpbench-record-{}-{}", std::process::id(), name));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn metadata() -> RunMetadata {
    RunMetadata {
        run_config: BTreeMap::from([
            (
                "config_toml".into(),
                "[run]\np0_kpa = 20\nf_hz = 1\n".into(),
            ),
            ("cli_args".into(), "pumpbench run --sim".into()),
        ]),
        calibration: BTreeMap::from([("sensor_a_offset_v".into(), "0.5012".into())]),
    }
}

const N: u32 = 25;

/// One message of each of the experiment plan's and the setpoint's topics.
fn write_plan_topics(rec: &Recorder, i: u32, at: Nanos, t_s: f64, x: f64) {
    rec.record_blocking(
        at,
        &PlanSegment {
            t_s,
            index: i,
            count: 99,
            p0_kpa: 30.0,
            f_hz: 1.0 + x,
            steps: 6,
            settle_cycles: 2,
            cycles: 8,
            target_q_ul_s: (i % 2 == 0).then_some(0.5),
            t_start_s: t_s,
            t_end_s: t_s + 10.0,
        },
    )
    .unwrap();
    rec.record_blocking(
        at,
        &PlanResult {
            t_s,
            index: i,
            p0_kpa: 30.0,
            f_hz: 1.0 + x,
            t_start_s: t_s - 10.0,
            t_end_s: t_s,
            steady_from_s: t_s - 8.0,
            cycles: 8,
            cycles_planned: 8,
            completed: i % 2 == 0,
            status: if i % 2 == 0 {
                pumpbench_record::SegmentStatus::Completed
            } else {
                pumpbench_record::SegmentStatus::Interrupted
            },
            q_av_balance_ul_s: (i % 2 == 0).then_some(0.3),
            q_av_balance_stderr_ul_s: (i % 2 == 0).then_some(0.003),
            q_av_measured_ul_s: Some(0.3),
            q_av_model_ul_s: Some(0.29),
            q_rms_diff_ul_s: None,
        },
    )
    .unwrap();
    rec.record_blocking(
        at,
        &SetpointState {
            t_s,
            index: i,
            target_q_ul_s: 0.5,
            f_hz: 5.0 + x,
            f_ff_hz: 5.0,
            q_av_ul_s: (i % 2 == 0).then_some(0.49),
            q_av_stderr_ul_s: (i % 2 == 0).then_some(0.002),
            error_ul_s: (i % 2 == 0).then_some(0.01),
            error_fraction: (i % 2 == 0).then_some(0.02),
            next_f_hz: 5.1 + x,
            limited: i % 3 == 0,
            settled: i % 2 == 0,
        },
    )
    .unwrap();
}

/// Writes `N` distinct messages on every topic through `rec`.
fn write_all_topics(rec: &Recorder) {
    for i in 0..N {
        let t_s = f64::from(i) * 0.01;
        let at = Nanos::from_secs_f64(t_s);
        let x = f64::from(i);
        rec.record_blocking(at, &raw(i)).unwrap();
        rec.record_blocking(
            at,
            &SignalVolts {
                t_s,
                volts: vec![0.5 + x, 4.5 - x, 1.0],
            },
        )
        .unwrap();
        rec.record_blocking(at, &delta_p(i)).unwrap();
        rec.record_blocking(
            at,
            &QMeasured {
                t_s,
                q_ul_s: (i % 2 == 0).then_some(0.1 * x),
                calibrated: i % 2 == 0,
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &ModelQ {
                t_s,
                q_out_ul_s: x,
                q_in_ul_s: -x,
                q_v1_ul_s: 0.1 * x,
                q_c_ul_s: 0.2 * x,
                q_v2_ul_s: 0.3 * x,
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &LinePressures {
                t_s,
                measured_kpa: (i % 3 != 1).then_some([x, 0.5 * x, -x]),
                model_kpa: [x, 0.0, -x],
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &UnitStep {
                t_s,
                t_unit_us: u64::from(i) * 1000,
                step_index: (i % 6) as u8,
                cycle_index: i / 6,
                lines: LineCodes::from(LineStates {
                    v1: LineState::Low,
                    c: LineState::High,
                    v2: LineState::Vented,
                }),
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &BalanceReading {
                t_s,
                mass_g: 10.0 + 0.001 * x,
                stable: true,
                raw_line: format!("  {:.3} g", 10.0 + 0.001 * x),
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &UnitStatus::new(t_s, u64::from(i), RunState::Running, i, 2),
        )
        .unwrap();
        rec.record_blocking(
            at,
            &UnitFault::new(t_s, u64::from(i), FaultCode::AdcOverrun, 1),
        )
        .unwrap();
        rec.record_blocking(
            at,
            &LinkStats {
                t_s,
                messages: u64::from(i) * 10,
                crc_errors: 1,
                decode_errors: 2,
                dropped: 3,
                framing_errors: 1,
                garbage_units: 9,
                rx_units: u64::from(i) * 1000,
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &RunSummary {
                t_s,
                duration_s: 60.0,
                cycles_completed: u64::from(i),
                outcome: "completed".into(),
                q_av_measured_ul_s: Some(0.25),
                q_av_model_ul_s: None,
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &LinkGap {
                t_s,
                event: if i % 2 == 0 {
                    LinkGap::LOST
                } else {
                    LinkGap::RESUMED
                }
                .into(),
                reason: if i % 2 == 0 {
                    "hang-up".into()
                } else {
                    String::new()
                },
                t_lost_s: t_s,
                gap_s: 0.5 * x,
                wall_gap_s: 0.4 * x,
                attempts: i,
                unit_clock_reset: i % 3 == 0,
            },
        )
        .unwrap();
        rec.record_blocking(
            at,
            &CycleQav {
                t_s,
                cycle_index: i,
                t_start_s: t_s - 1.2,
                t_end_s: t_s,
                samples: 1200,
                q_av_measured_ul_s: (i % 2 == 0).then_some(0.3 + 0.001 * x),
                q_av_balance_ul_s: Some(0.3),
                q_av_model_ul_s: 0.29,
                residual_ul_s: (i % 2 == 0).then_some(0.01 + 0.001 * x),
            },
        )
        .unwrap();
        write_plan_topics(rec, i, at, t_s, x);
        rec.record_blocking(
            at,
            &FoxgloveLog {
                timestamp: FoxgloveTime::from_unix_ns(at.0),
                level: 2,
                message: format!("line {i}"),
                name: "pumpbench.test".into(),
                file: String::new(),
                line: 0,
            },
        )
        .unwrap();
    }
}

fn raw(i: u32) -> RawBatch {
    RawBatch {
        t_s: f64::from(i) * 0.048 - 0.5,
        t0_us: u64::from(i) * 48_000,
        dt_us: 1000,
        sequence: i,
        channel_count: 5,
        counts: (0..240).map(|k| ((i * 7 + k) % 4096) as u16).collect(),
    }
}

fn delta_p(i: u32) -> DeltaP {
    let x = f64::from(i);
    DeltaP {
        t_s: x * 0.01,
        p_a_pa: 100.0 + x,
        p_b_pa: 50.0 - x,
        delta_p_pa: 50.0 + 2.0 * x,
    }
}

#[test]
fn every_topic_round_trips_with_schemas_and_metadata() {
    let path = scratch("roundtrip").join("run.mcap");
    let rec = Recorder::create(&path, &metadata()).unwrap();
    write_all_topics(&rec);
    let summary = rec.close().unwrap();
    assert_eq!(
        summary.stats.total_messages(),
        u64::from(N) * Topic::COUNT as u64
    );
    assert_eq!(summary.stats.total_dropped(), 0);
    assert_eq!(summary.stats.first_error, None);
    let file_len = std::fs::metadata(&path).unwrap().len();
    assert_eq!(summary.stats.bytes_written, file_len);

    let recording = Recording::open(&path).unwrap();
    let counts = recording.counts().unwrap();
    for topic in Topic::ALL {
        assert_eq!(counts.get(topic.name()), Some(&u64::from(N)), "{topic}");
    }
    let stats = recording.summary().unwrap().stats.unwrap();
    assert_eq!(stats.message_count, u64::from(N) * Topic::COUNT as u64);
    assert_eq!(stats.channel_count as usize, Topic::COUNT);

    // Values.
    let raws = recording.decode_topic::<RawBatch>().unwrap();
    assert_eq!(raws.len(), N as usize);
    for (i, (t, b)) in raws.iter().enumerate() {
        assert_eq!(*b, raw(i as u32));
        assert_eq!(*t, Nanos::from_secs_f64(i as f64 * 0.01));
    }
    let dps = recording.decode_topic::<DeltaP>().unwrap();
    assert_eq!(
        dps.iter().map(|(_, d)| *d).collect::<Vec<_>>(),
        (0..N).map(delta_p).collect::<Vec<_>>()
    );
    let lines = recording.decode_topic::<LinePressures>().unwrap();
    assert!(lines
        .iter()
        .enumerate()
        .all(|(i, (_, l))| l.measured_kpa.is_some() == (i % 3 != 1)));
    assert_eq!(lines[3].1.measured_kpa.map(|m| m[0]), Some(3.0));
    let qs = recording.decode_topic::<QMeasured>().unwrap();
    assert!(qs.iter().all(|(_, q)| q.q_ul_s.is_some() == q.calibrated));
    let summaries = recording.decode_topic::<RunSummary>().unwrap();
    assert_eq!(summaries[7].1.cycles_completed, 7);
    assert_eq!(summaries[7].1.q_av_model_ul_s, None);
    let steps = recording.decode_topic::<UnitStep>().unwrap();
    assert_eq!(steps[8].1.step_index, 2);
    assert_eq!(steps[8].1.lines.c_state, 1);
    let gaps = recording.decode_topic::<LinkGap>().unwrap();
    assert_eq!(gaps[5].1.attempts, 5);
    assert_eq!(gaps[4].1.event, LinkGap::LOST);
    let faults = recording.decode_topic::<UnitFault>().unwrap();
    assert_eq!(faults[0].1.code, "AdcOverrun");
    // Every message of every topic decodes as its own type.
    let messages = recording.messages().unwrap();
    for m in &messages {
        let ok = match m.topic().unwrap() {
            Topic::UnitRawBatch => m.decode::<RawBatch>(&path).is_ok(),
            Topic::SignalVolts => m.decode::<SignalVolts>(&path).is_ok(),
            Topic::SignalDeltaP => m.decode::<DeltaP>(&path).is_ok(),
            Topic::SignalQMeasured => m.decode::<QMeasured>(&path).is_ok(),
            Topic::ModelQ => m.decode::<ModelQ>(&path).is_ok(),
            Topic::LinesPressure => m.decode::<LinePressures>(&path).is_ok(),
            Topic::UnitStep => m.decode::<UnitStep>(&path).is_ok(),
            Topic::BalanceReading => m.decode::<BalanceReading>(&path).is_ok(),
            Topic::UnitStatus => m.decode::<UnitStatus>(&path).is_ok(),
            Topic::UnitFault => m.decode::<UnitFault>(&path).is_ok(),
            Topic::LinkStats => m.decode::<LinkStats>(&path).is_ok(),
            Topic::RunSummary => m.decode::<RunSummary>(&path).is_ok(),
            Topic::LinkGap => m.decode::<LinkGap>(&path).is_ok(),
            Topic::Log => m.decode::<FoxgloveLog>(&path).is_ok(),
            Topic::CycleQav => m.decode::<CycleQav>(&path).is_ok(),
            Topic::PlanSegment => m.decode::<PlanSegment>(&path).is_ok(),
            Topic::PlanResult => m.decode::<PlanResult>(&path).is_ok(),
            Topic::Setpoint => m.decode::<SetpointState>(&path).is_ok(),
        };
        assert!(ok, "{} #{} does not decode", m.topic, m.sequence);
    }
    // Per-channel sequences count up from 0.
    for topic in Topic::ALL {
        let seqs: Vec<u32> = messages
            .iter()
            .filter(|m| m.topic == topic.name())
            .map(|m| m.sequence)
            .collect();
        assert_eq!(seqs, (0..N).collect::<Vec<_>>(), "{topic}");
    }

    // Schemas.
    let channels = recording.channels().unwrap();
    assert_eq!(channels.len(), Topic::COUNT);
    for c in &channels {
        let topic = Topic::from_name(&c.topic).unwrap();
        assert_eq!(c.message_encoding, "json");
        assert_eq!(c.schema_encoding, "jsonschema");
        assert_eq!(c.schema_name, topic.schema_name());
        let schema: serde_json::Value = serde_json::from_slice(&c.schema_data).unwrap();
        assert_eq!(schema, topic.json_schema());
        assert_eq!(schema["type"], "object");
    }

    // Metadata.
    let meta = recording.metadata().unwrap();
    assert_eq!(meta["run_config"], metadata().run_config);
    assert_eq!(meta["calibration"], metadata().calibration);
    assert_eq!(meta["versions"]["pumpbench"], env!("CARGO_PKG_VERSION"));
    assert_eq!(
        meta["versions"]["protocol_version"],
        firmware_protocol::PROTOCOL_VERSION.to_string()
    );
    assert_eq!(meta["recorder"]["dropped_total"], "0");
    assert_eq!(meta["recorder"]["messages/unit/raw_batch"], N.to_string());

    // The streaming reader sees the same on a complete file.
    let streamed = read_tolerant(&path).unwrap();
    assert!(streamed.end.is_complete(), "{:?}", streamed.end);
    assert_eq!(streamed.messages, messages);
    assert_eq!(streamed.metadata, meta);
    assert_eq!(streamed.channels, channels);
}

#[test]
fn metadata_added_during_the_run_is_stored() {
    let path = scratch("late-meta").join("run.mcap");
    let rec = Recorder::create(&path, &RunMetadata::default()).unwrap();
    rec.record_metadata(
        "calibration",
        BTreeMap::from([("q_av_ul_s".to_string(), "0.312".to_string())]),
    )
    .unwrap();
    rec.close().unwrap();
    let meta = Recording::open(&path).unwrap().metadata().unwrap();
    assert_eq!(meta["calibration"]["q_av_ul_s"], "0.312");
}

#[test]
fn drop_without_close_finishes_the_file() {
    let path = scratch("drop").join("run.mcap");
    {
        let rec = Recorder::create(&path, &metadata()).unwrap();
        let sender = rec.sender();
        for i in 0..100 {
            sender
                .record_blocking(Nanos::from_us(u64::from(i)), &raw(i))
                .unwrap();
        }
        // `rec` dropped here, `sender` after it.
    }
    let recording = Recording::open(&path).unwrap();
    let summary = recording.summary().expect("a finished file has a summary");
    assert_eq!(summary.stats.unwrap().message_count, 100);
    assert_eq!(recording.decode_topic::<RawBatch>().unwrap().len(), 100);
    assert!(read_tolerant(&path).unwrap().end.is_complete());
}

#[test]
fn record_blocking_waits_for_queue_space_and_drops_nothing() {
    // Far more messages than a small queue holds, as fast as the caller can: the caller
    // waits for the writer thread instead of dropping.
    let path = scratch("blocking").join("run.mcap");
    let options = RecorderOptions {
        queue_capacity_messages: 4,
        ..Default::default()
    };
    let rec = Recorder::create_with(&path, &RunMetadata::default(), &options).unwrap();
    let n = 5_000u32;
    for i in 0..n {
        rec.record_blocking(Nanos::from_us(u64::from(i) * 48_000), &raw(i))
            .unwrap();
    }
    let summary = rec.close().unwrap();
    assert_eq!(summary.stats.total_dropped(), 0);
    assert_eq!(summary.stats.messages(Topic::UnitRawBatch), u64::from(n));
    let batches = Recording::open(&path)
        .unwrap()
        .decode_topic::<RawBatch>()
        .unwrap();
    assert_eq!(batches.len(), n as usize);
    assert!(batches
        .iter()
        .enumerate()
        .all(|(i, (_, b))| *b == raw(i as u32)));
}

#[test]
fn an_overflowing_queue_counts_every_drop() {
    let path = scratch("overflow").join("run.mcap");
    let options = RecorderOptions {
        queue_capacity_messages: 1,
        ..Default::default()
    };
    let rec = Recorder::create_with(&path, &RunMetadata::default(), &options).unwrap();
    // Pre-encoded, poorly compressible payloads: queueing is far cheaper than writing.
    let payloads: Vec<Vec<u8>> = (0..64u32)
        .map(|i| {
            let mut b = raw(i);
            b.counts = (0..240u32)
                .map(|k| ((i.wrapping_mul(2_654_435_761) ^ k.wrapping_mul(40_503)) % 4096) as u16)
                .collect();
            serde_json::to_vec(&b).unwrap()
        })
        .collect();
    let sent = 50_000u64;
    let mut full_errors = 0u64;
    let mut last_dropped_on_topic = 0;
    for i in 0..sent {
        match rec.sender().try_record_json(
            Topic::UnitRawBatch,
            Nanos(i),
            payloads[(i % 64) as usize].clone(),
        ) {
            Ok(()) => {}
            Err(RecordError::QueueFull {
                topic,
                dropped_on_topic,
            }) => {
                assert_eq!(topic, Topic::UnitRawBatch);
                assert_eq!(dropped_on_topic, last_dropped_on_topic + 1);
                last_dropped_on_topic = dropped_on_topic;
                full_errors += 1;
            }
            Err(other) => panic!("unexpected {other}"),
        }
    }
    let stats = rec.close().unwrap().stats;
    assert!(full_errors > 0, "a 1-slot queue never overflowed");
    assert_eq!(stats.dropped(Topic::UnitRawBatch), full_errors);
    assert_eq!(stats.messages(Topic::UnitRawBatch) + full_errors, sent);
    let recording = Recording::open(&path).unwrap();
    assert_eq!(
        recording.counts().unwrap()["/unit/raw_batch"],
        sent - full_errors
    );
    assert_eq!(
        recording.metadata().unwrap()["recorder"]["dropped/unit/raw_batch"],
        full_errors.to_string()
    );
}

#[test]
fn a_closed_recorder_refuses_and_counts_late_messages() {
    let path = scratch("late").join("run.mcap");
    let rec = Recorder::create(&path, &RunMetadata::default()).unwrap();
    let sender = rec.sender();
    rec.close().unwrap();
    let err = sender.try_record(Nanos(0), &raw(0)).unwrap_err();
    assert!(matches!(err, RecordError::Stopped { .. }), "{err:?}");
    let err = sender.record_blocking(Nanos(0), &raw(0)).unwrap_err();
    assert!(matches!(err, RecordError::Stopped { .. }), "{err:?}");
    let err = sender
        .record_timeout(Nanos(0), &raw(0), Duration::from_millis(10))
        .unwrap_err();
    assert!(matches!(err, RecordError::Stopped { .. }), "{err:?}");
    assert_eq!(sender.stats().dropped(Topic::UnitRawBatch), 3);
}

fn assert_names(err: &RecordError, path: &Path) {
    let text = err.to_string();
    assert!(
        text.contains(&path.display().to_string()),
        "`{text}` does not name {}",
        path.display()
    );
}

#[test]
fn create_refuses_a_missing_directory_unless_asked() {
    let dir = scratch("missing").join("no/such/dir");
    let path = dir.join("run.mcap");
    let err = Recorder::create(&path, &RunMetadata::default()).unwrap_err();
    assert!(
        matches!(err, RecordError::MissingDirectory { .. }),
        "{err:?}"
    );
    assert_names(&err, &dir);
    assert!(!dir.exists());

    let options = RecorderOptions {
        create_dirs: true,
        ..Default::default()
    };
    Recorder::create_with(&path, &RunMetadata::default(), &options)
        .unwrap()
        .close()
        .unwrap();
    assert!(Recording::open(&path).unwrap().summary().is_ok());
}

#[test]
fn create_refuses_an_existing_file_unless_asked() {
    let path = scratch("exists").join("run.mcap");
    std::fs::write(&path, b"precious").unwrap();
    let err = Recorder::create(&path, &RunMetadata::default()).unwrap_err();
    assert!(matches!(err, RecordError::AlreadyExists { .. }), "{err:?}");
    assert_names(&err, &path);
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");

    let options = RecorderOptions {
        overwrite: true,
        ..Default::default()
    };
    Recorder::create_with(&path, &RunMetadata::default(), &options)
        .unwrap()
        .close()
        .unwrap();
    assert!(Recording::open(&path).unwrap().summary().is_ok());

    // A directory is never overwritten.
    let dir = scratch("exists-dir");
    let err = Recorder::create_with(&dir, &RunMetadata::default(), &options).unwrap_err();
    assert!(matches!(err, RecordError::AlreadyExists { .. }), "{err:?}");
}

#[test]
fn create_refuses_an_unwritable_directory() {
    use std::os::unix::fs::PermissionsExt;
    let dir = scratch("readonly");
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o555)).unwrap();
    if std::fs::write(dir.join("probe"), b"").is_ok() {
        eprintln!("skipped: running with permission to write a 0o555 directory (root?)");
        return;
    }
    let path = dir.join("run.mcap");
    let err = Recorder::create(&path, &RunMetadata::default()).unwrap_err();
    assert!(matches!(err, RecordError::Open { .. }), "{err:?}");
    assert_eq!(err.io_kind(), Some(std::io::ErrorKind::PermissionDenied));
    assert_names(&err, &path);
}

#[test]
fn data_reaches_the_file_within_the_flush_interval() {
    let path = scratch("flush").join("run.mcap");
    let options = RecorderOptions {
        flush_interval: Duration::from_millis(200),
        ..Default::default()
    };
    let rec = Recorder::create_with(&path, &RunMetadata::default(), &options).unwrap();
    for i in 0..3 {
        rec.try_record(Nanos::from_us(u64::from(i)), &raw(i))
            .unwrap();
    }
    std::thread::sleep(Duration::from_millis(700));
    // The recorder is still open: the file has no summary yet, but the messages are there.
    let read = read_tolerant(&path).unwrap();
    assert!(!read.end.is_complete());
    assert_eq!(read.messages.len(), 3);
    assert!(read.metadata.contains_key("versions"));
    assert!(rec.stats().flushes >= 1);
    rec.close().unwrap();
}

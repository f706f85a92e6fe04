//! Recordings from outside (issue 9, item 6): a damaged file gives every intact chunk and
//! says what was lost; a timestamp jump is a gap, never a spin; a hostile size in the
//! metadata is refused with its name and limit. The files are built here from a committed
//! recording.

mod support {
    pub mod harness;
    pub mod recordings;
}

use proptest::prelude::*;
use pumpbench_analysis::replay::replay_file;
use pumpbench_record::{
    salvage::{salvage_bytes, salvage_file, ReadLimits},
    Recording,
};
use std::collections::BTreeSet;
use support::{
    harness::bin,
    recordings::{chunk_times, chunks, committed, records, rewrite, scratch, start_unix_ns},
};

const SOURCE: &str = "pump1-30kpa-3hz.mcap";

/// A copy of the source with the middle chunk's compressed data damaged; (file, the
/// chunk's offset).
fn with_corrupt_middle_chunk(name: &str) -> (std::path::PathBuf, usize) {
    let mut bytes = std::fs::read(committed(SOURCE)).unwrap();
    let cs = chunks(&bytes);
    assert!(cs.len() >= 5, "{} chunks", cs.len());
    let (at, len) = cs[cs.len() / 2];
    for k in 0..8 {
        bytes[at + len / 2 + k] ^= 0xA5;
    }
    let path = scratch(name);
    std::fs::write(&path, &bytes).unwrap();
    (path, at)
}

#[test]
fn a_corrupt_middle_chunk_is_skipped_and_the_rest_replayed() {
    let (path, at) = with_corrupt_middle_chunk("middle.mcap");
    let bytes = std::fs::read(&path).unwrap();
    let (whole, _, _) = replay_file(&committed(SOURCE), None).unwrap();
    let (got, _, _) = replay_file(&path, None).unwrap();
    let damage = got.damage.as_ref().expect("the damage is reported");
    assert_eq!(damage.chunks_skipped, 1, "{damage:?}");
    assert!(damage.unfinished.is_none(), "{damage:?}");
    // The recorder writes no message index records, so the lost chunk's messages are not
    // counted (a file with them counts them, `messages_skipped`); its span is said.
    assert!(
        damage.messages_skipped > 0 || damage.lost.first().is_some_and(|l| l.chunks == 1),
        "{damage:?}"
    );
    // The lost range is the chunk's, from the chunk index, in run time.
    let start = start_unix_ns(&path);
    let (a, b) = chunk_times(&bytes, at);
    let s = |ns: u64| (ns as f64 - start as f64) * 1e-9;
    assert_eq!(damage.lost.len(), 1, "{damage:?}");
    assert!(
        (damage.lost[0].from_s.unwrap() - s(a)).abs() < 1e-6,
        "{damage:?}"
    );
    assert!(
        (damage.lost[0].to_s.unwrap() - s(b)).abs() < 1e-6,
        "{damage:?}"
    );
    // Everything but that chunk: the samples after it too.
    let lost_samples = ((s(b) - s(a)) * 1000.0).ceil() as u64 + 200;
    assert!(
        got.summary.samples + lost_samples >= whole.summary.samples,
        "{} of {} samples",
        got.summary.samples,
        whole.summary.samples
    );
    assert!(got.summary.samples < whole.summary.samples);
    assert!((got.summary.duration_s - whole.summary.duration_s).abs() < 0.1);
}

#[test]
fn replay_warns_and_reports_the_lost_range_in_its_json() {
    let (path, _) = with_corrupt_middle_chunk("middle-cli.mcap");
    let o = bin()
        .args(["replay", "--json"])
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("is damaged"), "{stderr}");
    assert!(stderr.contains("run time lost: "), "{stderr}");
    assert!(!stderr.contains("unfinished"), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["damage"]["chunks_skipped"], 1, "{v}");
    let lost = &v["damage"]["lost"][0];
    assert!(lost["to_s"].as_f64().unwrap() > lost["from_s"].as_f64().unwrap());
    // The existing fields are still there.
    for k in ["samples", "duration_s", "gaps", "recomputed_max_abs_diff"] {
        assert!(v.get(k).is_some(), "{k} missing: {v}");
    }
    // export and fit say it too.
    let o = bin()
        .args(["export", "--topic", "/unit/step", "--output", "-"])
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&o.stderr).contains("run time lost: "));
}

#[test]
fn without_the_footer_a_damaged_chunk_length_is_resynchronised() {
    let mut bytes = std::fs::read(committed(SOURCE)).unwrap();
    let n = bytes.len();
    let cs = chunks(&bytes);
    let (at, _) = cs[cs.len() / 2];
    // The chunk's length field points far away, and the end magic is gone: no index.
    bytes[at + 1..at + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
    bytes[n - 1] ^= 0xFF;
    let whole = salvage_file(committed(SOURCE), &ReadLimits::default()).unwrap();
    let got = salvage_bytes(&bytes, &ReadLimits::default()).unwrap();
    assert!(!got.damage.used_index);
    assert!(
        got.damage.lost.iter().any(|l| l.to.is_some()),
        "{:?}",
        got.damage
    );
    // Every chunk after the damaged one is read.
    let after = whole
        .messages
        .iter()
        .filter(|m| m.log_time.0 > chunk_times(&bytes, cs[cs.len() / 2 + 1].0).0)
        .count();
    let got_after = got
        .messages
        .iter()
        .filter(|m| m.log_time.0 > chunk_times(&bytes, cs[cs.len() / 2 + 1].0).0)
        .count();
    assert_eq!(got_after, after);
    assert!(got.messages.len() < whole.messages.len());
    assert!(got.metadata.contains_key("run_config"));
}

#[test]
fn with_the_footer_the_index_finds_the_chunk_after_a_damaged_length() {
    let mut bytes = std::fs::read(committed(SOURCE)).unwrap();
    let cs = chunks(&bytes);
    let (at, _) = cs[cs.len() / 2];
    bytes[at + 1..at + 9].copy_from_slice(&7u64.to_le_bytes());
    let got = salvage_bytes(&bytes, &ReadLimits::default()).unwrap();
    assert!(got.damage.used_index);
    assert_eq!(got.damage.chunks_skipped, 1, "{:?}", got.damage);
    let (a, b) = chunk_times(&bytes, at);
    assert_eq!(got.damage.lost.len(), 1);
    assert_eq!(got.damage.lost[0].from.unwrap().0, a);
    assert_eq!(got.damage.lost[0].to.unwrap().0, b);
}

/// Adds `jump_us` to every unit time from the `at`-th raw batch on.
fn with_clock_jump(name: &str, jump_us: i64) -> std::path::PathBuf {
    let path = scratch(name);
    let mut batches = 0;
    let at = 150;
    rewrite(
        &committed(SOURCE),
        &path,
        |_| {},
        |topic, v| {
            let key = match topic {
                "/unit/raw_batch" => {
                    batches += 1;
                    "t0_us"
                }
                "/unit/step" | "/unit/status" | "/unit/fault" => "t_unit_us",
                _ => return,
            };
            if batches > at {
                let t = v[key].as_u64().unwrap() as i64 + jump_us;
                v[key] = serde_json::json!(t as u64);
            }
        },
    );
    path
}

#[test]
fn a_timestamp_jump_ahead_is_a_gap_and_the_replay_finishes() {
    // 1000 s ahead: on a core without the bound the model is stepped over 10⁶ extra steps
    // (bounded work, so a regression fails the assertions below instead of hanging).
    let path = with_clock_jump("jump.mcap", 1_000_000_000);
    let (whole, _, _) = replay_file(&committed(SOURCE), None).unwrap();
    let (got, _, _) = replay_file(&path, None).unwrap();
    assert_eq!(got.time_jumps, 1);
    assert_eq!(got.summary.gaps, whole.summary.gaps + 1);
    assert!(got.summary.gap_s < 0.1, "{}", got.summary.gap_s);
    assert_eq!(got.summary.samples, whole.summary.samples);
    assert!(
        (got.summary.duration_s - whole.summary.duration_s).abs() < 0.1,
        "{} s against {} s",
        got.summary.duration_s,
        whole.summary.duration_s
    );
    // The gap is on /link/gap of the replay's output, with the reason.
    let out = scratch("jump-out.mcap");
    replay_file(&path, Some(&out)).unwrap();
    let gaps: Vec<pumpbench_record::LinkGap> = Recording::open(&out)
        .unwrap()
        .decode_topic()
        .unwrap()
        .into_iter()
        .map(|(_, g)| g)
        .collect();
    assert_eq!(gaps.len(), 2, "{gaps:?}");
    assert!(gaps[0].reason.starts_with("timestamp jump"), "{gaps:?}");
    assert!(gaps[1].unit_clock_reset);
}

#[test]
fn a_timestamp_running_backwards_is_a_gap_too() {
    let path = with_clock_jump("back.mcap", -5_000_000);
    let (whole, _, _) = replay_file(&committed(SOURCE), None).unwrap();
    let (got, _, _) = replay_file(&path, None).unwrap();
    assert_eq!(got.time_jumps, 1);
    assert_eq!(got.summary.samples, whole.summary.samples);
    assert!((got.summary.duration_s - whole.summary.duration_s).abs() < 0.1);
}

fn with_core_config(name: &str, edit: impl Fn(&mut serde_json::Value)) -> std::path::PathBuf {
    let path = scratch(name);
    rewrite(
        &committed(SOURCE),
        &path,
        |m| {
            let rc = m.get_mut("run_config").unwrap();
            let mut cfg: serde_json::Value = serde_json::from_str(&rc["core_config"]).unwrap();
            edit(&mut cfg);
            rc.insert("core_config".into(), cfg.to_string());
        },
        |_, _| {},
    );
    path
}

/// An edit of the core configuration.
type Edit = fn(&mut serde_json::Value);

#[test]
fn a_hostile_size_in_the_metadata_is_refused_with_its_name_and_limit() {
    let cases: [(&str, Edit, &str, &str); 3] = [
        (
            "history.mcap",
            |c| c["calibrator"]["history_len"] = serde_json::json!(1u64 << 50),
            "core_config.calibrator.history_len",
            "1048576",
        ),
        (
            "step.mcap",
            |c| c["model_step_s"] = serde_json::json!(1e-9),
            "core_config.model_step_s",
            "1e-6",
        ),
        (
            "freq.mcap",
            |c| c["drive"]["freq_hz"] = serde_json::json!(1e-6),
            "core_config.drive.freq_hz",
            "2000000",
        ),
    ];
    for (name, edit, field, limit) in cases {
        let path = with_core_config(name, edit);
        for cmd in ["replay", "fit"] {
            let o = bin().arg(cmd).arg(&path).output().unwrap();
            let stderr = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(1), "{cmd} {name}: {stderr}");
            assert!(stderr.contains(field), "{cmd} {name}: {stderr}");
            assert!(stderr.contains(limit), "{cmd} {name}: {stderr}");
        }
    }
}

#[test]
fn a_hostile_batch_is_left_out_and_named() {
    let path = scratch("batch.mcap");
    let mut n = 0;
    rewrite(
        &committed(SOURCE),
        &path,
        |_| {},
        |topic, v| {
            if topic == "/unit/raw_batch" {
                n += 1;
                if n == 100 {
                    v["dt_us"] = serde_json::json!(u32::MAX);
                }
            }
        },
    );
    let (got, _, _) = replay_file(&path, None).unwrap();
    let d = got.damage.expect("reported");
    assert_eq!(d.messages_refused, 1, "{d:?}");
    assert!(
        d.problems
            .iter()
            .any(|p| p.contains("dt_us") && p.contains("1000000")),
        "{d:?}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// Whatever bytes are flipped or cut, the salvaging read never panics and never
    /// invents a message: everything it returns is in the original.
    #[test]
    fn salvage_returns_only_original_messages(
        flips in proptest::collection::vec((0usize..1 << 20, 1u8..=255), 0..12),
        cut in proptest::option::of(0usize..1 << 20),
    ) {
        let original = std::fs::read(committed(SOURCE)).unwrap();
        let whole = salvage_bytes(&original, &ReadLimits::default()).unwrap();
        let known: BTreeSet<(String, u32, u64, Vec<u8>)> = whole
            .messages
            .iter()
            .map(|m| (m.topic.clone(), m.sequence, m.log_time.0, m.data.clone()))
            .collect();
        let mut bytes = original.clone();
        for (at, x) in flips {
            let at = at % bytes.len();
            bytes[at] ^= x;
        }
        if let Some(c) = cut {
            bytes.truncate(c % bytes.len());
        }
        let got = salvage_bytes(&bytes, &ReadLimits::default()).unwrap();
        for m in &got.messages {
            prop_assert!(known.contains(&(m.topic.clone(), m.sequence, m.log_time.0, m.data.clone())));
        }
        prop_assert!(got.messages.len() <= whole.messages.len());
        let _ = records(&original);
    }
}

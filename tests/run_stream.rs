//! The run's one event stream, end to end through the binary on the virtual clock: the
//! recording's time base, reproducible payloads, `replay --output` reproducing every
//! topic, lab metadata; and the layout rule that clap lives only in the CLI.

#[path = "support/harness.rs"]
mod harness;

use harness::bin;
use pumpbench_host_core::topics::FoxgloveLog;
use pumpbench_record::{RecordedMessage, Recording, RECORDING_FORMAT};
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

fn temp(name: &str) -> PathBuf {
    harness::temp_in("stream", name)
}

const START: &str = "2026-12-15T09:30:00Z";
const START_NS: u64 = 1_797_327_000_000_000_000;

/// A 4 s virtual-clock run at 5 Hz with lab metadata; returns the file.
fn virtual_run(name: &str, seed: &str, extra: &[&str]) -> PathBuf {
    let out = temp(name);
    let o = bin()
        .args([
            "run",
            "--sim",
            "--sim-clock",
            "virtual",
            "--start-time",
            START,
            "--seed",
            seed,
            "--pump",
            "III",
            "--p0-kpa",
            "50",
            "--freq-hz",
            "5",
            "--duration",
            "4",
            "--quiet",
            "--json",
            "--overwrite",
            "--meta",
            "operator=ada",
            "--meta",
            "chip=B7",
            "--note",
            "membrane batch 3",
            "--output",
        ])
        .arg(&out)
        .args(extra)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

fn messages(path: &Path) -> Vec<RecordedMessage> {
    Recording::open(path).unwrap().messages().unwrap()
}

fn by_topic(msgs: &[RecordedMessage]) -> BTreeMap<String, Vec<(u64, Vec<u8>)>> {
    let mut m: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    for x in msgs {
        m.entry(x.topic.clone())
            .or_default()
            .push((x.publish_time.0, x.data.clone()));
    }
    for v in m.values_mut() {
        v.sort();
    }
    m
}

/// The data topics: what the unit, the balance and the core produce (not the run's own
/// log lines, whose texts name the output file, nor the link counters).
const DATA_TOPICS: [&str; 9] = [
    "/unit/raw_batch",
    "/signal/volts",
    "/signal/delta_p",
    "/signal/q_measured",
    "/model/q",
    "/lines/pressure",
    "/unit/step",
    "/balance/reading",
    "/unit/status",
];

#[test]
fn two_virtual_runs_with_one_seed_give_identical_data() {
    let a = by_topic(&messages(&virtual_run("a.mcap", "7", &[])));
    let b = by_topic(&messages(&virtual_run("b.mcap", "7", &[])));
    let c = by_topic(&messages(&virtual_run("c.mcap", "8", &[])));
    for t in DATA_TOPICS {
        assert!(!a[t].is_empty(), "{t} is empty");
        assert_eq!(a[t], b[t], "{t} differs between two runs with seed 7");
    }
    // The seed matters: the sensor noise differs.
    assert_ne!(a["/signal/volts"], c["/signal/volts"]);
}

#[test]
fn every_message_is_on_one_time_base() {
    let path = virtual_run("time.mcap", "1", &[]);
    let rec = Recording::open(&path).unwrap();
    let meta = rec.metadata().unwrap();
    let rc = &meta["run_config"];
    assert_eq!(rc["start_time_utc"], START);
    assert_eq!(rc["start_time_unix_ns"], START_NS.to_string());
    assert_eq!(rc["note"], "membrane batch 3");
    let lab: BTreeMap<String, String> = serde_json::from_str(&rc["meta"]).unwrap();
    assert_eq!(lab["operator"], "ada");
    assert_eq!(lab["chip"], "B7");
    assert_eq!(
        meta["versions"]["recording_format"],
        RECORDING_FORMAT.to_string()
    );
    let msgs = rec.messages().unwrap();
    // The core's inputs are logged on the recording's clock: strictly increasing in file
    // order, never before the time a message is about (its publish time), and shortly after
    // it (a balance reading recorded after a later batch, a batch after a step event later
    // than its first sample); every other topic at the time it is about.
    let inputs: Vec<&RecordedMessage> = msgs
        .iter()
        .filter(|m| {
            [
                "/unit/step",
                "/unit/raw_batch",
                "/balance/reading",
                "/link/gap",
            ]
            .contains(&m.topic.as_str())
        })
        .collect();
    for w in inputs.windows(2) {
        assert!(
            w[0].log_time < w[1].log_time,
            "{} logged at {} after {} at {}",
            w[1].topic,
            w[1].log_time.0,
            w[0].topic,
            w[0].log_time.0
        );
    }
    for m in &msgs {
        if !inputs.iter().any(|i| std::ptr::eq(*i, m)) {
            assert_eq!(m.log_time, m.publish_time, "{}", m.topic);
        }
        assert!(m.log_time >= m.publish_time, "{}", m.topic);
    }
    let late = inputs
        .iter()
        .filter(|m| m.log_time.0 > m.publish_time.0 + 1000)
        .count();
    let worst = inputs
        .iter()
        .max_by_key(|m| m.log_time.0 - m.publish_time.0)
        .unwrap();
    assert!(
        worst.log_time.0 - worst.publish_time.0 < 100_000_000,
        "{} logged {} ns after its publish time",
        worst.topic,
        worst.log_time.0 - worst.publish_time.0
    );
    eprintln!(
        "{late} of {} inputs logged more than 1 µs after their publish time; the latest {} by {} ns",
        inputs.len(),
        worst.topic,
        worst.log_time.0 - worst.publish_time.0
    );
    let (mut first_batch, mut last_batch) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut unit_times = Vec::new();
    let mut logs = 0;
    for m in &msgs {
        assert!(
            m.log_time.0 > 1_577_836_800_000_000_000,
            "{} logged before 2020",
            m.topic
        );
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        if m.topic == "/log" {
            let l: FoxgloveLog = serde_json::from_slice(&m.data).unwrap();
            assert_eq!(l.timestamp.unix_ns(), m.publish_time.0, "{}", l.message);
            logs += 1;
            continue;
        }
        let t_s = v["t_s"]
            .as_f64()
            .unwrap_or_else(|| panic!("{}: no t_s in {v}", m.topic));
        let expect = START_NS as f64 + t_s * 1e9;
        assert!(
            (m.publish_time.0 as f64 - expect).abs() < 1e6,
            "{}: publish time {} vs start + t_s {expect}",
            m.topic,
            m.publish_time.0
        );
        match m.topic.as_str() {
            "/unit/raw_batch" => {
                first_batch = first_batch.min(t_s);
                last_batch = last_batch.max(t_s);
            }
            "/unit/status" | "/unit/fault" => unit_times.push(t_s),
            _ => {}
        }
    }
    assert!(logs >= 4, "start, zero reading, running, the end: {logs}");
    assert!(
        (-0.6..-0.4).contains(&first_batch),
        "the zero reading keeps its true, negative time: {first_batch}"
    );
    assert!(!unit_times.is_empty());
    for t in unit_times {
        assert!(
            t >= first_batch - 1.0 && t <= last_batch + 1.0,
            "status at {t} s outside [{first_batch}, {last_batch}]"
        );
    }
}

#[test]
fn replay_output_reproduces_every_topic() {
    let path = virtual_run("orig.mcap", "3", &[]);
    let copy = temp("replayed.mcap");
    let o = bin()
        .args(["replay", "--json", "--output"])
        .arg(&copy)
        .arg(&path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let a = by_topic(&messages(&path));
    let b = by_topic(&messages(&copy));
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "the same topics"
    );
    for (topic, msgs) in &a {
        assert_eq!(msgs.len(), b[topic].len(), "{topic}: message count");
    }
    // The recomputed core topics and the passed-through ones are the same messages.
    for t in DATA_TOPICS.iter().chain(&["/log", "/link/stats"]) {
        assert_eq!(a[*t], b[*t], "{t}");
    }
    let meta = Recording::open(&copy).unwrap().metadata().unwrap();
    assert_eq!(meta["run_config"]["start_time_utc"], START);
}

#[test]
fn start_time_and_clock_flags_are_checked() {
    let cases: [(&[&str], &str); 4] = [
        (
            &["run", "--sim", "--start-time", START, "--duration", "1"],
            "--sim-clock virtual",
        ),
        (
            &[
                "run",
                "--sim",
                "--sim-clock",
                "virtual",
                "--start-time",
                "yesterday",
                "--duration",
                "1",
            ],
            "RFC 3339",
        ),
        (
            &[
                "run",
                "--serial",
                "/dev/null",
                "--q-av-ul-s",
                "0.2",
                "--sim-clock",
                "virtual",
            ],
            "--sim-clock goes with --sim",
        ),
        (
            &["run", "--sim", "--meta", "operator", "--duration", "1"],
            "KEY=VALUE",
        ),
    ];
    for (args, says) in cases {
        let o = bin().args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: a refused flag: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// clap and anyhow belong to the binary's edge: `src/cli` and `src/main.rs`.
#[test]
fn clap_and_anyhow_only_in_the_cli() {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    walk(&src, &mut files);
    let mut offenders = Vec::new();
    for f in files {
        let rel = f.strip_prefix(&src).unwrap();
        if rel.starts_with("cli") || rel == Path::new("main.rs") {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap();
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            if code.contains("clap::") || code.contains("anyhow") {
                offenders.push(format!("{}:{}: {}", rel.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(offenders.is_empty(), "{offenders:#?}");
}

//! The link unplugged mid-run: `run --serial` against `sim-unit --pty --link PATH`, the
//! unit killed (its pseudo-terminal closes) and started again on the same path. The host
//! says so, keeps the file valid, reopens the port with back-off, marks the gap on
//! `/link/gap` and carries on; `replay` reproduces the run across the gap.
#![allow(clippy::disallowed_methods)] // waits on and measures the wall clock; unbounded test pipes

use pumpbench_host_core::topics::LinkGap;
use pumpbench_record::Recording;
use std::{
    io::{BufRead, BufReader, Read},
    path::{Path, PathBuf},
    process::{Child, Command, Stdio},
    sync::{Arc, Mutex},
    time::{Duration, Instant},
};

/// The two tests run one after the other: a pseudo-terminal number freed by one test's
/// unit may be reused by the other's, and a stale link would then reach the wrong unit.
static SERIAL: Mutex<()> = Mutex::new(());

use crate::harness::bin;

fn temp_dir(name: &str) -> PathBuf {
    crate::harness::scratch_dir("reconnect", name)
}

/// A child process killed when the test ends, also when it fails.
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `sim-unit --pty --link link`, once it has printed its device path.
fn start_unit(link: &Path) -> Guard {
    let mut unit = bin()
        .args(["sim-unit", "--pty", "--pump", "I", "--link"])
        .arg(link)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(unit.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    let unit = Guard(unit);
    assert!(
        first.trim().starts_with("/dev/"),
        "sim-unit printed {first:?}"
    );
    assert_eq!(
        std::fs::read_link(link).unwrap(),
        Path::new(first.trim()),
        "--link points at the device"
    );
    unit
}

/// The child's stderr, collected by a thread.
fn collect_stderr(child: &mut Child) -> Arc<Mutex<String>> {
    let text = Arc::new(Mutex::new(String::new()));
    let mut err = child.stderr.take().unwrap();
    let sink = text.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = err.read(&mut buf) {
            if n == 0 {
                break;
            }
            sink.lock()
                .unwrap()
                .push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    });
    text
}

/// Waits (up to 120 s, so a loaded machine only slows the test) until `pred` holds.
fn wait_for(what: &str, text: &Mutex<String>, pred: impl Fn(&str) -> bool) {
    let t0 = Instant::now();
    while !pred(&text.lock().unwrap()) {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "timed out waiting for {what}; stderr so far:\n{}",
            text.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The largest `cyc N` the status line has shown.
fn cycles_shown(text: &str) -> u64 {
    text.split("cyc ")
        .skip(1)
        .filter_map(|rest| rest.split('|').next()?.trim().parse().ok())
        .max()
        .unwrap_or(0)
}

fn run_args(link: &Path, out: &Path, duration_s: &str) -> Command {
    let mut c = bin();
    c.args(["run", "--serial"])
        .arg(link)
        .args([
            "--pump",
            "I",
            "--freq-hz",
            "5",
            "--duration",
            duration_s,
            "--q-av-ul-s",
            "0.2",
            "--mean-factor",
            "1",
            "--json",
            "--overwrite",
            "--output",
        ])
        .arg(out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

#[test]
fn unplugged_unit_is_reconnected_and_the_gap_is_marked() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = temp_dir("resume");
    let link = dir.join("unit");
    let out = dir.join("run.mcap");
    let mut unit_a = start_unit(&link);
    let mut run = Guard(run_args(&link, &out, "16").spawn().unwrap());
    let stderr = collect_stderr(&mut run.0);
    wait_for("three cycles", &stderr, |t| cycles_shown(t) >= 3);
    // Unplug: the unit goes away with its pseudo-terminal, the device path with it (as a
    // USB adapter's node does).
    unit_a.0.kill().unwrap();
    unit_a.0.wait().unwrap();
    let _ = std::fs::remove_file(&link);
    wait_for("the loss to be reported", &stderr, |t| {
        t.contains("link lost")
    });
    std::thread::sleep(Duration::from_millis(1500));
    let unit_b = start_unit(&link);
    wait_for("the reconnection", &stderr, |t| t.contains("link reopened"));
    let mut stdout = String::new();
    run.0
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    let status = run.0.wait().unwrap();
    drop(unit_b);
    let err = stderr.lock().unwrap().clone();
    assert_eq!(
        status.code(),
        Some(3),
        "a resumed gap is lost data: exit code 3\n{err}"
    );
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["gaps"], 1, "{v}");
    let gap_s = v["gap_s"].as_f64().unwrap();
    assert!(gap_s > 1.5 && gap_s < 30.0, "gap {gap_s} s: {v}");
    assert_eq!(v["dropped"], 0, "{v}");
    // Calibrated with the given Q_av over the whole steady cycles on both sides of the gap.
    assert!(
        (v["q_av_measured_ul_s"].as_f64().unwrap() - 0.2).abs() < 2e-4,
        "{v}"
    );
    // Pump I at 30 kPa, 5 Hz; steady cycles on both sides of the gap.
    let q_model = v["q_av_model_ul_s"].as_f64().unwrap();
    assert!(q_model > 0.1 && q_model < 0.5, "{v}");
    assert!(v["cycles"].as_u64().unwrap() >= 6, "{v}");

    // The file: both events on /link/gap, samples after the gap on the run's time axis.
    let rec = Recording::open(&out).unwrap();
    let gaps: Vec<(_, LinkGap)> = rec.decode_topic().unwrap();
    assert_eq!(gaps.len(), 2, "{gaps:?}");
    let (lost, resumed) = (&gaps[0].1, &gaps[1].1);
    assert_eq!(lost.event, LinkGap::LOST);
    assert!(!lost.reason.is_empty());
    assert_eq!(resumed.event, LinkGap::RESUMED);
    assert!(
        resumed.unit_clock_reset,
        "a restarted unit's clock starts again"
    );
    assert!(resumed.attempts >= 1);
    assert_eq!(resumed.t_lost_s, lost.t_s);
    assert!((resumed.gap_s - gap_s).abs() < 1e-9);
    assert!(
        resumed.gap_s >= resumed.wall_gap_s - 1e-9,
        "the run-time gap is at least the host's wall-clock gap: {resumed:?}"
    );
    let steps: Vec<(_, pumpbench_host_core::topics::UnitStep)> = rec.decode_topic().unwrap();
    assert!(
        steps
            .iter()
            .any(|(t, _)| t.as_secs_f64() > resumed.t_s + 1.0),
        "edges after the gap"
    );
    let q: Vec<(_, pumpbench_host_core::topics::QMeasured)> = rec.decode_topic().unwrap();
    let after = q.iter().filter(|(_, m)| m.t_s > resumed.t_s).count();
    assert!(after > 100, "{after} calibrated samples after the gap");
    assert!(
        q.windows(2).all(|w| w[1].1.t_s > w[0].1.t_s),
        "the run's time axis increases across the gap"
    );

    // Replay reproduces the run across the gap.
    let o = bin()
        .arg("replay")
        .arg(&out)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in [
        "gaps",
        "gap_s",
        "samples",
        "cycles",
        "q_av_measured_ul_s",
        "q_av_model_ul_s",
    ] {
        assert_eq!(r[k], v[k], "{k}: replay {r} vs run {v}");
    }
}

#[test]
fn a_unit_that_stays_away_ends_the_run_with_a_valid_file() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = temp_dir("give-up");
    let link = dir.join("unit");
    let out = dir.join("run.mcap");
    let mut unit = start_unit(&link);
    let mut run = Guard(
        run_args(&link, &out, "60")
            .args(["--reconnect-timeout-s", "2"])
            .spawn()
            .unwrap(),
    );
    let stderr = collect_stderr(&mut run.0);
    wait_for("two cycles", &stderr, |t| cycles_shown(t) >= 2);
    unit.0.kill().unwrap();
    unit.0.wait().unwrap();
    let _ = std::fs::remove_file(&link);
    let status = run.0.wait().unwrap();
    let err = stderr.lock().unwrap().clone();
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(err.contains("not back within 2 s"), "{err}");
    assert!(err.contains("is valid up to here"), "{err}");
    let rec = Recording::open(&out).unwrap();
    let gaps: Vec<(_, LinkGap)> = rec.decode_topic().unwrap();
    assert_eq!(gaps.len(), 1, "{gaps:?}");
    assert_eq!(gaps[0].1.event, LinkGap::LOST);
    let batches: Vec<(_, pumpbench_host_core::topics::RawBatch)> = rec.decode_topic().unwrap();
    assert!(batches.len() > 20, "the samples before the loss are kept");
}

//! `pumpbench run --sim` and `pumpbench replay` end to end through the real binary.
#![allow(clippy::disallowed_methods)] // waits on the wall clock for a real-time run

use pumpbench_record::Recording;
use std::path::PathBuf;

use crate::harness::{bin, SimRun};
use std::process::Command;

fn temp(name: &str) -> PathBuf {
    crate::harness::temp_in("cli-run", name)
}

#[test]
fn sim_run_records_every_topic_and_replay_agrees() {
    let out = temp("run.mcap");
    let o = SimRun::new()
        .pump("I")
        .p0_kpa(30)
        .freq_hz(5)
        .duration(6)
        .quiet()
        .json()
        .output(&out)
        .run();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in [
        "output",
        "duration_s",
        "cycles",
        "samples",
        "dropped",
        "crc_errors",
        "q_av_balance_ul_s",
        "q_av_balance_stderr_ul_s",
        "q_av_measured_ul_s",
        "q_av_model_ul_s",
    ] {
        assert!(v.get(key).is_some(), "{key} missing: {v}");
    }
    assert_eq!(v["dropped"], 0);
    let samples = v["samples"].as_u64().unwrap();
    let duration = v["duration_s"].as_f64().unwrap();
    // 1 kHz: one sample per ms over the sampled span (both ends).
    assert!(
        (samples as f64 - (duration * 1000.0 + 1.0)).abs() <= 1.0,
        "{samples} samples over {duration} s"
    );
    let counts = Recording::open(&out).unwrap().counts().unwrap();
    for topic in [
        "/unit/raw_batch",
        "/signal/volts",
        "/signal/delta_p",
        "/signal/q_measured",
        "/model/q",
        "/lines/pressure",
        "/unit/step",
        "/balance/reading",
        "/link/stats",
    ] {
        assert!(
            counts.get(topic).copied().unwrap_or(0) > 0,
            "{topic}: {counts:?}"
        );
    }
    // Batches of the zero reading (lines vented, before the run) have negative run times.
    let batches: Vec<(
        pumpbench_host_core::Nanos,
        pumpbench_host_core::topics::RawBatch,
    )> = Recording::open(&out).unwrap().decode_topic().unwrap();
    let run_batches = batches.iter().filter(|(_, b)| b.t_s >= 0.0).count() as u64;
    assert_eq!(
        run_batches,
        samples.div_ceil(40),
        "40 samples per batch, the last one partial"
    );
    let zero_samples: usize = batches
        .iter()
        .filter(|(_, b)| b.t_s < 0.0)
        .map(|(_, b)| b.counts.len() / 5)
        .sum();
    assert!(
        (450..=560).contains(&zero_samples),
        "0.5 s zero reading at 1 kHz: {zero_samples}"
    );
    // Replay gives the same figures.
    let r = bin().args(["replay", "--json"]).arg(&out).output().unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let w: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(w["samples"], v["samples"]);
    assert_eq!(w["cycles"], v["cycles"]);
    let rel = |a: &serde_json::Value, b: &serde_json::Value| {
        (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() / b.as_f64().unwrap().abs()
    };
    assert!(rel(&w["q_av_balance_ul_s"], &v["q_av_balance_ul_s"]) < 1e-9);
    assert!(rel(&w["q_av_model_ul_s"], &v["q_av_model_ul_s"]) < 1e-12);
    for (k, d) in w["recomputed_max_abs_diff"].as_object().unwrap() {
        assert!(d.as_f64().unwrap() < 1e-9, "{k}: {d}");
    }
}

#[test]
fn injected_faults_are_counted_and_exit_code_is_3() {
    let out = temp("faults.mcap");
    let o = SimRun::new()
        .duration(6)
        .quiet()
        .json()
        .args(["--sim-drop-every", "20"])
        .output(&out)
        .run();
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["dropped"].as_u64().unwrap() > 0);
}

#[test]
fn bad_output_is_refused_before_the_run() {
    // A parent that is a file cannot be created (even as root): a clear error, no run.
    let o = SimRun::real_clock()
        .duration(6)
        .output("/dev/null/x/y.mcap")
        .run();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("y.mcap"), "{err}");
    let existing = temp("exists.mcap");
    std::fs::write(&existing, b"x").unwrap();
    let o = SimRun::real_clock().duration(6).output(&existing).run();
    assert_eq!(
        o.status.code(),
        Some(2),
        "an existing file is not overwritten without --overwrite"
    );
    let o = bin().args(["run", "--duration", "2"]).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(2),
        "one of --sim/--serial/--can is required"
    );
    let o = SimRun::real_clock().duration(0).run();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn a_full_disk_stops_the_run_and_keeps_what_was_flushed() {
    // A file-size limit (RLIMIT_FSIZE, `ulimit -f` in 512-byte blocks) plays the full
    // disk: writes past 100 KiB fail with EFBIG (SIGXFSZ ignored, as a full disk raises
    // none). The run must stop early with a clear error and leave a readable file.
    let out = temp("full.mcap");
    let _ = std::fs::remove_file(&out);
    let script = format!(
        "trap '' XFSZ; ulimit -f 200; exec \"$0\" run --sim --sim-clock virtual --duration 60 --quiet --json --output '{}'",
        out.display()
    );
    let o = Command::new("sh")
        .args(["-c", &script, env!("CARGO_BIN_EXE_pumpbench")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("full.mcap failed after"), "{err}");
    assert!(err.contains("File too large"), "the OS's reason: {err}");
    assert!(err.contains("the run was stopped"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let run_s = v["duration_s"].as_f64().unwrap();
    assert!(
        run_s > 0.5 && run_s < 50.0,
        "stopped at the failure, not after the 60 s: {v}"
    );
    assert_eq!(std::fs::metadata(&out).unwrap().len(), 200 * 512);
    // Everything flushed is there: the streaming reader gets the samples up to the last
    // whole chunk, and replay works on it.
    let t = pumpbench_record::reader::read_tolerant(&out).unwrap();
    assert!(!t.end.is_complete());
    assert!(t.metadata.contains_key("run_config"));
    let batches = t
        .messages
        .iter()
        .filter(|m| m.topic == "/unit/raw_batch")
        .count();
    assert!(batches > 20, "{batches} raw batches kept");
    let o = bin().args(["replay", "--json"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (kept, seen) = (
        r["samples"].as_u64().unwrap(),
        v["samples"].as_u64().unwrap(),
    );
    assert!(
        kept > 0 && kept <= seen,
        "{kept} samples in the file of {seen} acquired"
    );
}

#[test]
fn run_over_a_pseudo_terminal_against_sim_unit() {
    use std::io::{BufRead, BufReader};
    let mut unit = bin()
        .args(["sim-unit", "--pty", "--pump", "I"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(unit.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    let path = first.trim().to_string();
    assert!(path.starts_with("/dev/"), "sim-unit printed {first:?}");
    let out = temp("serial.mcap");
    let o = bin()
        .args([
            "run",
            "--serial",
            &path,
            "--pump",
            "I",
            "--freq-hz",
            "5",
            "--duration",
            "6",
            "--q-av-ul-s",
            "0.2",
            "--mean-factor",
            "1",
            "--quiet",
            "--json",
            "--output",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let _ = unit.kill();
    let _ = unit.wait();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["samples"].as_u64().unwrap() > 2000, "{v}");
    assert_eq!(v["dropped"], 0);
    assert_eq!(v["q_av_balance_ul_s"], 0.2);
    // Calibrated with the given Q_av: the measured average equals it (sample mean vs the
    // calibrator's trapezoid windows: 1e-3 relative).
    assert!(
        (v["q_av_measured_ul_s"].as_f64().unwrap() - 0.2).abs() < 2e-4,
        "{v}"
    );
}

#[test]
fn a_configuration_the_link_cannot_carry_is_refused() {
    let o = bin()
        .args([
            "run",
            "--serial",
            "/dev/null@9600",
            "--sample-rate-hz",
            "10000",
            "--q-av-ul-s",
            "0.5",
            "--mean-factor",
            "2",
            "--duration",
            "6",
            "--output",
        ])
        .arg(temp("never.mcap"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("B/s") && err.contains("9600 baud"), "{err}");
    assert!(
        !temp("never.mcap").exists(),
        "refused before the recording is created"
    );
    let o = bin()
        .args(["run", "--serial", "/dev/null", "--duration", "6"])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--q-av-ul-s"),
        "a real unit needs a Q_av source"
    );
}

#[test]
fn replay_refuses_bad_files_without_panicking() {
    let garbage = temp("garbage.mcap");
    std::fs::write(&garbage, b"\x89MCAP0\r\nnot really").unwrap();
    let o = bin().args(["replay"]).arg(&garbage).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("garbage.mcap"));
    // A recording cut in the middle (as after a crash) is replayed up to its last whole
    // chunk, with a warning.
    let src =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/pump1-30kpa-3hz.mcap");
    let bytes = std::fs::read(&src).unwrap();
    let cut = temp("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = bin().args(["replay", "--json"]).arg(&cut).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("is unfinished"));
    let half: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = bin().args(["replay", "--json"]).arg(&src).output().unwrap();
    let whole: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (h, w) = (
        half["samples"].as_u64().unwrap(),
        whole["samples"].as_u64().unwrap(),
    );
    assert!(h > w / 4 && h < w, "{h} samples of {w}");
    // Cut inside the header (no metadata yet): refused.
    std::fs::write(&cut, &bytes[..40]).unwrap();
    let o = bin().args(["replay"]).arg(&cut).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let o = bin()
        .args(["replay", "/nonexistent.mcap"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("no such file"));
}

/// SIGTERM and SIGINT stop a run the same way: Stop → Vent → the file finished (the strict
/// reader opens it, `/run/summary` says Cancelled) → the summary; exit 143 and 130.
#[test]
fn signals_stop_the_run_and_finish_the_file() {
    for (signal, code) in [("TERM", 143), ("INT", 130), ("HUP", 143)] {
        let out = temp(&format!("signal-{signal}.mcap"));
        let _ = std::fs::remove_file(&out);
        let child = SimRun::real_clock()
            .duration(60)
            .quiet()
            .json()
            .output(&out)
            .command()
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Wait until the run has reached its origin (run_config is written then).
        let t0 = std::time::Instant::now();
        loop {
            let started = pumpbench_record::read_tolerant(&out)
                .map(|r| r.metadata.contains_key("run_config"))
                .unwrap_or(false);
            if started {
                break;
            }
            assert!(t0.elapsed().as_secs() < 60, "the run did not start");
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        // Past the warm-up period (one cycle, 2 s at the default 3 Hz): samples arrive.
        std::thread::sleep(std::time::Duration::from_millis(2500));
        let killed = Command::new("kill")
            .args([format!("-{signal}"), child.id().to_string()])
            .status()
            .unwrap();
        assert!(killed.success());
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "SIG{signal}: {err}");
        assert!(err.contains("interrupted"), "{err}");
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert!(v["samples"].as_u64().unwrap() > 0, "{v}");
        let rec = Recording::open(&out).expect("a finished file");
        let summaries: Vec<(
            pumpbench_host_core::Nanos,
            pumpbench_host_core::topics::RunSummary,
        )> = rec.decode_topic().unwrap();
        assert_eq!(summaries.len(), 1);
        assert_eq!(summaries[0].1.outcome, "Cancelled");
    }
}

/// An output that is an input, or another output, is refused before anything is written.
#[test]
fn outputs_that_would_destroy_data_are_refused() {
    let src =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/pump1-30kpa-3hz.mcap");
    let copy = temp("keep.mcap");
    std::fs::copy(&src, &copy).unwrap();
    let before = std::fs::read(&copy).unwrap();
    for flag in ["--output", "--csv"] {
        let o = bin()
            .args(["replay"])
            .arg(&copy)
            .arg(flag)
            .arg(&copy)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{flag}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(flag) && err.contains("same file"), "{err}");
    }
    assert_eq!(
        std::fs::read(&copy).unwrap(),
        before,
        "the recording is intact"
    );
    let o = SimRun::real_clock()
        .duration(6)
        .output(&copy)
        .overwrite()
        .arg("--plot")
        .arg(&copy)
        .run();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--plot"));
    assert_eq!(std::fs::read(&copy).unwrap(), before, "not truncated");
}

/// The zero reading's outcome is said when it is applied (at the run's first edge), before
/// `running` and `stopping`, on stderr and in the recording's `/log`.
#[test]
fn the_zero_reading_is_said_when_it_is_applied() {
    let out = temp("zero-order.mcap");
    let o = SimRun::new().duration(8).overwrite().output(&out).run();
    assert_eq!(o.status.code(), Some(0));
    let err = String::from_utf8_lossy(&o.stderr);
    let at = |what: &str| {
        err.find(what)
            .unwrap_or_else(|| panic!("{what:?} not in {err}"))
    };
    assert!(at("zero reading: applied") < at("stopping"), "{err}");
    let o = bin()
        .arg("export")
        .arg(&out)
        .args(["--topic", "/log", "--output", "-"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    let csv = String::from_utf8_lossy(&o.stdout);
    let line = |what: &str| {
        csv.lines()
            .position(|l| l.contains(what))
            .unwrap_or_else(|| panic!("{what:?} not in {csv}"))
    };
    assert!(line("warm-up") < line("zero reading: applied"), "{csv}");
    assert!(line("zero reading: applied") < line(",running,"), "{csv}");
    assert!(line(",running,") < line("stopping"), "{csv}");
    let _ = std::fs::remove_file(&out);
}

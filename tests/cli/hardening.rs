//! Bad input answered as a user meets it (issue "every bad input, signal and silent device
//! answered"): each case gives its exit code and a message naming the flag, before
//! anything is opened or written; results written to a full standard output are an
//! error, not a panic; outputs never destroy data.

use std::{
    path::{Path, PathBuf},
    process::{Command, Stdio},
};

use crate::harness::bin;

fn temp_dir(name: &str) -> PathBuf {
    crate::harness::scratch_dir("hardening", name)
}

fn recording() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/pump1-30kpa-3hz.mcap")
}

/// Runs `args` in `dir`; returns (exit code, stderr).
fn run_in(dir: &Path, args: &[&str]) -> (Option<i32>, String) {
    let o = bin()
        .args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn conflicting_inapplicable_and_out_of_range_flags_are_refused_naming_them() {
    let dir = temp_dir("flags");
    std::fs::write(
        dir.join("truth-drive.toml"),
        "p0_kpa = 30\n[material]\nyoungs_modulus_kpa = 800\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("truth.toml"),
        "[material]\nyoungs_modulus_kpa = 800\n",
    )
    .unwrap();
    let real = [
        "run",
        "--serial",
        "/dev/null",
        "--q-av-ul-s",
        "0.1",
        "--mean-factor",
        "2",
    ];
    let with_real = |extra: &[&'static str]| -> Vec<&'static str> {
        real.iter().chain(extra).copied().collect()
    };
    // (arguments, exit code, what stderr must say)
    let cases: Vec<(Vec<&str>, i32, &[&str])> = vec![
        (
            vec!["run", "--sim", "--zero-s=-1"],
            2,
            &["--zero-s", "[0, 60]"],
        ),
        (vec!["run", "--sim", "--zero-s", "-1"], 2, &["--zero-s"]),
        (
            vec!["run", "--sim", "--q-av-ul-s", "0"],
            2,
            &["--q-av-ul-s", "(0, 1000]"],
        ),
        (
            vec!["run", "--sim", "--q-av-ul-s", "-1"],
            2,
            &["--q-av-ul-s", "(0, 1000]"],
        ),
        (
            vec!["run", "--sim", "--duration", "2"],
            2,
            &["--duration", "warm-up", "6 s"],
        ),
        (
            vec![
                "run",
                "--sim",
                "--freq-hz",
                "1000",
                "--sample-rate-hz",
                "1000",
            ],
            2,
            &["samples per step", "--sample-rate-hz"],
        ),
        (
            vec!["run", "--sim", "--sample-rate-hz", "0"],
            2,
            &["--sample-rate-hz", "[1, 100000]"],
        ),
        (vec!["run", "--sim", "--noise-v", "-1"], 2, &["--noise-v"]),
        (
            vec!["run", "--sim", "--balance", "/dev/null"],
            2,
            &["--balance", "--sim"],
        ),
        (
            vec!["run", "--sim", "--truth", "truth-drive.toml"],
            2,
            &["--truth", "p0_kpa", "does not describe the pump"],
        ),
        (
            vec!["run", "--serial", "/dev/null", "--q-av-ul-s", "0.1"],
            2,
            &["--mean-factor", "open connection"],
        ),
        (
            vec!["run", "--serial", "/dev/null"],
            2,
            &["--q-av-ul-s", "--balance"],
        ),
        (
            with_real(&["--truth", "truth.toml"]),
            2,
            &["--truth goes with --sim, not with --serial"],
        ),
        (
            with_real(&["--e-kpa", "800"]),
            2,
            &["--e-kpa goes with --sim"],
        ),
        (
            with_real(&["--noise-v", "0.01"]),
            2,
            &["--noise-v goes with --sim"],
        ),
        (
            with_real(&["--sim-drop-every", "3"]),
            2,
            &["--sim-drop-every goes with --sim"],
        ),
        (with_real(&["--seed", "3"]), 2, &["--seed goes with --sim"]),
        (
            with_real(&["--balance", "/dev/null"]),
            2,
            &["--balance and --q-av-ul-s"],
        ),
        (
            vec![
                "run",
                "--serial",
                "/dev/null@abc",
                "--q-av-ul-s",
                "0.1",
                "--mean-factor",
                "2",
            ],
            2,
            &["--serial", "bad baud rate"],
        ),
        (
            vec!["model", "--cycles", "1000000"],
            2,
            &["cycles = 1000000", "[1, 100000]"],
        ),
        (
            vec!["model", "--freq-hz", "1e-9"],
            2,
            &["model steps", "--freq-hz"],
        ),
        (
            vec!["model", "--dt-ms", "1e-6"],
            2,
            &["dt_ms", "[0.001, 100]"],
        ),
        (
            vec!["model", "--settle-cycles", "4000000000"],
            2,
            &["settle_cycles", "[0, 100000]"],
        ),
        (
            vec!["model", "--sweep", "p0-kpa=10:20:5", "--p0-kpa", "30"],
            2,
            &["--sweep p0-kpa", "--p0-kpa", "keep one"],
        ),
        (
            vec!["model", "--sweep", "p0-kpa=10:20:5", "--plot", "x.png"],
            2,
            &["--plot", "--sweep"],
        ),
    ];
    for (args, code, says) in &cases {
        let (got, err) = run_in(&dir, args);
        assert_eq!(got, Some(*code), "{args:?}: {err}");
        for s in *says {
            assert!(err.contains(s), "{args:?}: {err:?} lacks {s:?}");
        }
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    // Nothing was written by any of them.
    let mut left: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["truth-drive.toml", "truth.toml"]);
}

#[test]
fn replay_outputs_follow_the_overwrite_rule_and_are_written_whole() {
    let dir = temp_dir("replay-out");
    let existing = dir.join("existing.mcap");
    std::fs::write(&existing, b"keep me").unwrap();
    let rec = recording();
    for flag in ["--output", "--csv"] {
        let (code, err) = run_in(
            &dir,
            &["replay", rec.to_str().unwrap(), flag, "existing.mcap"],
        );
        assert_eq!(code, Some(2), "{err}");
        assert!(err.contains(flag) && err.contains("--overwrite"), "{err}");
        assert_eq!(std::fs::read(&existing).unwrap(), b"keep me");
    }
    let (code, err) = run_in(
        &dir,
        &[
            "replay",
            rec.to_str().unwrap(),
            "--output",
            "existing.mcap",
            "--csv",
            "q.csv",
            "--overwrite",
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    let replaced = std::fs::read(&existing).unwrap();
    assert!(replaced.starts_with(b"\x89MCAP0\r\n"), "a whole MCAP file");
    assert!(std::fs::read_to_string(dir.join("q.csv"))
        .unwrap()
        .starts_with("t_s,q_measured_ul_s"));
    // No temporary file is left beside them.
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
}

#[test]
fn a_run_the_unit_refuses_leaves_an_existing_recording_as_it_was() {
    let dir = temp_dir("refused");
    let keep = dir.join("keep.mcap");
    std::fs::write(&keep, b"an earlier recording").unwrap();
    // The simulated unit's hardware limit is 100 kPa: it refuses 120 kPa.
    let (code, err) = run_in(
        &dir,
        &[
            "run",
            "--sim",
            "--quiet",
            "--p0-kpa",
            "120",
            "--pressure-limit-kpa",
            "150",
            "--output",
            "keep.mcap",
            "--overwrite",
        ],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("refused"), "{err}");
    assert_eq!(std::fs::read(&keep).unwrap(), b"an earlier recording");
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["keep.mcap"], "no temporary file is left");
}

/// Every subcommand that prints results, with standard output on `/dev/full`: exit code
/// 1 and a message, never a panic (exit code 101).
#[test]
fn results_to_a_full_stdout_are_an_error_not_a_panic() {
    if !Path::new("/dev/full").exists() {
        eprintln!("SKIPPED: no /dev/full on this system");
        return;
    }
    let dir = temp_dir("full");
    std::fs::write(
        dir.join("young.csv"),
        "p_kpa,w0_um\n5,40\n10,80\n15,118\n20,155\n",
    )
    .unwrap();
    let rec = recording();
    let rec = rec.to_str().unwrap();
    let cases: [&[&str]; 8] = [
        &[
            "run",
            "--sim",
            "--sim-clock",
            "virtual",
            "--duration",
            "6",
            "--quiet",
            "--output",
            "run.mcap",
        ],
        &["replay", rec],
        &["replay", rec, "--json"],
        &["fit", rec, "--params", "e_kpa", "--max-evaluations", "10"],
        &[
            "young",
            "--table",
            "young.csv",
            "--radius-mm",
            "1.25",
            "--thickness-um",
            "530",
        ],
        &["ports"],
        &["model", "--json"],
        &[
            "export",
            rec,
            "--topic",
            "/signal/delta_p",
            "--format",
            "csv",
            "--output",
            "-",
        ],
    ];
    for args in cases {
        let full = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap();
        let o = bin()
            .args(args)
            .current_dir(&dir)
            .stdout(full)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(err.contains("No space left on device"), "{args:?}: {err}");
    }
}

/// The pseudo-terminal tests run one at a time (a freed pty number may be reused).
static PTY: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A child process killed when the test ends, also when it fails.
struct Guard(std::process::Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `sim-unit --pty` with `extra` flags, once it has printed its device path.
fn start_unit(extra: &[&str]) -> (Guard, String) {
    use std::io::{BufRead, BufReader};
    let mut unit = bin()
        .args(["sim-unit", "--pty", "--pump", "I"])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(unit.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    let path = first.trim().to_string();
    assert!(path.starts_with("/dev/"), "sim-unit printed {first:?}");
    (Guard(unit), path)
}

/// Starts `args` in `dir` with stdout and stderr piped.
fn spawn_in(dir: &Path, args: &[&str]) -> std::process::Child {
    bin()
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for `child` to end, at most `limit` (a hang fails the test instead of holding
/// the suite); returns (exit code, stdout, stderr).
fn finish(
    mut child: std::process::Child,
    limit: std::time::Duration,
) -> (Option<i32>, String, String) {
    use std::io::Read;
    let mut waited = std::time::Duration::ZERO;
    let step = std::time::Duration::from_millis(100);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if waited >= limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the run did not end within {limit:?}");
        }
        std::thread::sleep(step);
        waited += step;
    };
    let (mut out, mut err) = (String::new(), String::new());
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    (status.code(), out, err)
}

/// A unit that goes silent with its port still open: the host's watchdog calls the link
/// lost, the run ends with exit code 1 and a valid file instead of "link ok" to the end.
#[test]
fn a_silent_unit_is_a_lost_link() {
    let _one = PTY.lock().unwrap_or_else(|p| p.into_inner());
    let dir = temp_dir("silent-unit");
    let (_unit, path) = start_unit(&["--unplug-after-s", "3"]);
    let child = spawn_in(
        &dir,
        &[
            "run",
            "--serial",
            &path,
            "--q-av-ul-s",
            "0.15",
            "--mean-factor",
            "1",
            "--freq-hz",
            "5",
            "--duration",
            "15",
            "--reconnect-timeout-s",
            "0",
            "--json",
            "--output",
            "silent.mcap",
        ],
    );
    let (code, out, err) = finish(child, std::time::Duration::from_secs(60));
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("no frame from the unit"), "{err}");
    assert!(err.contains("link lost"), "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("the summary");
    let d = v["duration_s"].as_f64().unwrap();
    assert!(d > 0.5 && d < 4.0, "data until the unit fell silent: {v}");
    // The file is complete (its summary section readable).
    pumpbench_record::Recording::open(dir.join("silent.mcap")).expect("a finished file");
}

/// A balance that never prints: reported while the run goes on, the run ends on time,
/// uncalibrated, and says why (exit code 3).
#[test]
fn a_silent_balance_is_reported_and_the_run_ends_uncalibrated() {
    let _one = PTY.lock().unwrap_or_else(|p| p.into_inner());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let _enter = rt.enter();
    // The balance's side of a pty pair, held open and silent.
    let (_balance, slave) = tokio_serial::SerialStream::pair().expect("pty pair");
    let balance_path = tokio_serial::SerialPort::name(&slave).expect("slave path");
    let dir = temp_dir("silent-balance");
    let (_unit, path) = start_unit(&[]);
    let child = spawn_in(
        &dir,
        &[
            "run",
            "--serial",
            &path,
            "--balance",
            &balance_path,
            "--mean-factor",
            "1",
            "--freq-hz",
            "5",
            "--duration",
            "7",
            "--json",
            "--output",
            "b.mcap",
        ],
    );
    let (code, out, err) = finish(child, std::time::Duration::from_secs(60));
    assert_eq!(code, Some(3), "{err}");
    assert!(
        err.contains("no reading from the balance") && err.contains("for 5 s"),
        "{err}"
    );
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("the summary");
    assert!(v["q_av_balance_ul_s"].is_null(), "{v}");
    let note = v["q_av_note"].as_str().unwrap_or_default();
    assert!(note.contains("no reading from the balance"), "{v}");
    assert!(
        v["samples"].as_u64().unwrap() > 5000,
        "the run went on: {v}"
    );
}

/// Every subcommand that writes files follows one rule: an output on an input is refused
/// naming both, an existing output needs --overwrite, and nothing is touched before.
#[test]
fn every_writer_refuses_to_destroy_an_input_or_an_existing_file() {
    let dir = temp_dir("writers");
    std::fs::copy(recording(), dir.join("rec.mcap")).unwrap();
    std::fs::write(dir.join("old.csv"), b"keep").unwrap();
    std::fs::write(dir.join("cap.csv"), b"TIME,CH1,CH2\n0,1,1\n").unwrap();
    let before = std::fs::read(dir.join("rec.mcap")).unwrap();
    let cases: [(&[&str], &[&str]); 9] = [
        (
            &[
                "export",
                "rec.mcap",
                "--topic",
                "/signal/delta_p",
                "--output",
                "rec.mcap",
            ],
            &["--output", "FILE", "same file"],
        ),
        (
            &[
                "export",
                "rec.mcap",
                "--topic",
                "/signal/delta_p",
                "--output",
                "old.csv",
            ],
            &["old.csv", "--overwrite"],
        ),
        (
            &["plot", "rec.mcap", "--output", "rec.mcap"],
            &["--output", "same file"],
        ),
        (
            &["fit", "rec.mcap", "--each", "--table", "rec.mcap"],
            &["--table", "same file"],
        ),
        (
            &["fit", "rec.mcap", "--output", "old.csv"],
            &["old.csv", "--overwrite"],
        ),
        (
            &[
                "import",
                "cap.csv",
                "--pump",
                "I",
                "--p0-kpa",
                "30",
                "--freq-hz",
                "3",
                "--q-av-ul-s",
                "0.15",
                "--output",
                "cap.csv",
            ],
            &["--output", "same file"],
        ),
        (
            &["model", "--csv", "old.csv"],
            &["--csv", "old.csv", "--overwrite"],
        ),
        (
            &["model", "--csv", "w.csv", "--plot", "w.csv"],
            &["--plot", "--csv", "same file"],
        ),
        (
            &[
                "run",
                "--sim",
                "--duration",
                "6",
                "--output",
                "new.mcap",
                "--plot",
                "old.csv",
            ],
            &["--plot", "--overwrite"],
        ),
    ];
    for (args, says) in cases {
        let (code, err) = run_in(&dir, args);
        assert_eq!(code, Some(2), "{args:?}: {err}");
        for s in says {
            assert!(err.contains(s), "{args:?}: {err:?} lacks {s:?}");
        }
    }
    assert_eq!(std::fs::read(dir.join("rec.mcap")).unwrap(), before);
    assert_eq!(std::fs::read(dir.join("old.csv")).unwrap(), b"keep");
    assert_eq!(
        std::fs::read(dir.join("cap.csv")).unwrap(),
        b"TIME,CH1,CH2\n0,1,1\n"
    );
    assert!(!dir.join("new.mcap").exists() && !dir.join("w.csv").exists());
}

/// Ctrl-C during the zero reading: the run stops cleanly (exit 130, not "link lost"),
/// and the recording it names exists and is finished.
#[test]
fn an_interrupt_during_the_zero_reading_stops_cleanly() {
    use std::io::{BufRead, BufReader};
    let dir = temp_dir("zero-int");
    let mut child = spawn_in(
        &dir,
        &[
            "run",
            "--sim",
            "--zero-s",
            "30",
            "--duration",
            "10",
            "--json",
            "--output",
            "z.mcap",
        ],
    );
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    loop {
        let mut line = String::new();
        if err.read_line(&mut line).unwrap() == 0 {
            panic!("the run ended before its zero reading: {seen}");
        }
        seen.push_str(&line);
        if line.starts_with("zero reading") {
            break;
        }
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap()
        .success());
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut err, &mut rest).unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130), "{seen}{rest}");
    assert!(!rest.contains("link lost"), "{rest}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the summary");
    assert_eq!(v["cycles"], 0);
    pumpbench_record::Recording::open(dir.join("z.mcap")).expect("a finished file");
}

/// The host believes the unit: a unit reporting another ADC resolution is refused before
/// anything is measured, and a unit that vents itself mid-run ends the run like a lost
/// link instead of "Completed".
#[test]
fn a_unit_the_host_cannot_read_or_that_vents_itself_is_not_believed_to_pump() {
    let _one = PTY.lock().unwrap_or_else(|p| p.into_inner());
    let dir = temp_dir("unit-says");
    let run = |path: &str, out: &str| {
        spawn_in(
            &dir,
            &[
                "run",
                "--serial",
                path,
                "--q-av-ul-s",
                "0.15",
                "--mean-factor",
                "1",
                "--freq-hz",
                "5",
                "--duration",
                "12",
                "--reconnect-timeout-s",
                "0",
                "--json",
                "--output",
                out,
            ],
        )
    };
    {
        let (_unit, path) = start_unit(&["--adc-bits", "16"]);
        let (code, _, err) = finish(run(&path, "a16.mcap"), std::time::Duration::from_secs(60));
        assert_eq!(code, Some(1), "{err}");
        assert!(
            err.contains("16-bit ADC counts") && err.contains("12-bit"),
            "{err}"
        );
        assert!(!dir.join("a16.mcap").exists(), "nothing recorded from it");
    }
    let (_unit, path) = start_unit(&["--self-vent-after-s", "4"]);
    let (code, out, err) = finish(run(&path, "vent.mcap"), std::time::Duration::from_secs(60));
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("vented its lines by itself"), "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("the summary");
    assert!(v["duration_s"].as_f64().unwrap() < 6.0, "{v}");
    let rec = pumpbench_record::Recording::open(dir.join("vent.mcap")).expect("a finished file");
    drop(_unit);
    // With reconnection allowed (the default), the run marks a gap, restarts the sequence
    // on the same link and completes: exit code 3.
    let (_unit2, path) = start_unit(&["--self-vent-after-s", "3"]);
    let child = spawn_in(
        &dir,
        &[
            "run",
            "--serial",
            &path,
            "--q-av-ul-s",
            "0.15",
            "--mean-factor",
            "1",
            "--freq-hz",
            "5",
            "--duration",
            "8",
            "--json",
            "--output",
            "restart.mcap",
        ],
    );
    let (code, out, err) = finish(child, std::time::Duration::from_secs(60));
    assert_eq!(code, Some(3), "{err}");
    assert!(
        err.contains("restarting the sequence on the same link"),
        "{err}"
    );
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("the summary");
    assert_eq!(v["gaps"], 1, "{v}");
    assert!(v["cycles"].as_u64().unwrap() >= 3, "it pumped again: {v}");
    let meta = rec.metadata().unwrap();
    assert!(
        !meta["run_config"].contains_key("pump_truth"),
        "a real unit's pump has no known truth"
    );
    assert!(meta["run_config"].contains_key("pump_nominal"));
    // A serial run's /link/stats count every message and byte, periodically.
    let stats = rec
        .decode_topic::<pumpbench_host_core::topics::LinkStats>()
        .unwrap();
    assert!(stats.len() >= 3, "{} /link/stats records", stats.len());
    let last = stats.last().unwrap().1;
    assert!(
        last.messages > 100 && last.rx_units > 20 * last.messages,
        "{last:?}"
    );
    assert!(stats.windows(2).all(|w| w[1].1.messages >= w[0].1.messages));
}

/// The ADC's resolution and full scale are the host's settings (`--adc-bits`,
/// `--adc-vref-v`): with the simulated unit given the same, the counts are read right
/// (the calibrated flow agrees with the model's), and both are recorded with the run.
#[test]
fn the_adc_resolution_and_full_scale_are_set_and_recorded() {
    let dir = temp_dir("adc");
    let out = bin()
        .args([
            "run",
            "--sim",
            "--sim-clock",
            "virtual",
            "--adc-bits",
            "16",
            "--adc-vref-v",
            "3.3",
            "--duration",
            "8",
            "--json",
            "--output",
            "adc16.mcap",
        ])
        .current_dir(&dir)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the summary");
    let (m, q) = (
        v["q_av_measured_ul_s"].as_f64().unwrap(),
        v["q_av_model_ul_s"].as_f64().unwrap(),
    );
    assert!(
        (m / q - 1.0).abs() < 0.1,
        "measured {m} vs model {q} µL/s: {v}"
    );
    let rec = pumpbench_record::Recording::open(dir.join("adc16.mcap")).unwrap();
    let meta = rec.metadata().unwrap();
    let chain: serde_json::Value =
        serde_json::from_str(&meta["calibration"]["sensor_chain"]).unwrap();
    assert_eq!(chain["adc"]["bits"], 16, "{chain}");
    assert_eq!(chain["adc"]["vref_v"], 3.3, "{chain}");
    let core: serde_json::Value = serde_json::from_str(&meta["run_config"]["core_config"]).unwrap();
    assert_eq!(core["chain"]["adc"], chain["adc"]);
    for bad in [["--adc-bits", "17"], ["--adc-vref-v", "0"]] {
        let (code, err) = run_in(&dir, &["run", "--sim", "--duration", "6", bad[0], bad[1]]);
        assert_eq!(code, Some(2), "{err}");
        assert!(err.contains(bad[0]) && err.contains("allowed"), "{err}");
    }
}

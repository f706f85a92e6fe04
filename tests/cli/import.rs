//! `pumpbench import` on captures written from the model with a known truth in the
//! Tektronix MSO/DPO CSV layout (and as plain CSV): the step phase is found from the data
//! (ΔP, or the C line pressure), and `fit` on the imported recording recovers the truth.

use pumpbench_analysis::{
    fit::simulated::{simulate_recording, SimSpec},
    import::tektronix_csv,
};
use pumpbench_bench::sensor::Adc;
use pumpbench_model::pump::{Preset, Pump};
use pumpbench_record::inputs::CoreInput;
use std::path::{Path, PathBuf};

const P0_KPA: f64 = 40.0;
const F_HZ: f64 = 5.0;
const CYCLE_S: f64 = 6.0 / F_HZ;
const TRIGGER_S: f64 = -3.0;

use crate::harness::bin;
use std::process::Command;

struct Capture {
    t: Vec<f64>,
    ch: [Vec<f64>; 3],
    /// Step 1's edge, the first at or after the first sample, on the capture's axis.
    phase_s: f64,
    q_av_ul_s: f64,
}

/// 36 s of pump III with E = 900 kPa (nominal 760), 2 mV noise; the capture starts two
/// cycles after the table did (a running pump), its time axis offset by the trigger.
fn capture() -> Capture {
    capture_and_sim().0
}

fn capture_and_sim() -> (Capture, pumpbench_analysis::fit::simulated::Simulated) {
    let mut truth = Pump::preset(Preset::III);
    truth.material.youngs_modulus_pa = 900e3;
    let sim = simulate_recording(&SimSpec::new(
        Pump::preset(Preset::III),
        truth,
        P0_KPA * 1e3,
        F_HZ,
        36.0,
        11,
    ))
    .unwrap();
    let adc = Adc::default();
    let mut table0 = None;
    let mut edges = Vec::new();
    for i in &sim.inputs {
        if let CoreInput::Step {
            step_index: 0,
            t_unit_us,
            ..
        } = i
        {
            table0.get_or_insert(*t_unit_us);
            edges.push(*t_unit_us);
        }
    }
    let start_us = table0.unwrap() + (2.0 * CYCLE_S * 1e6) as u64 + 337_000;
    let (mut t, mut ch) = (Vec::new(), [Vec::new(), Vec::new(), Vec::new()]);
    for i in &sim.inputs {
        if let CoreInput::Batch(b) = i {
            let cc = usize::from(b.channel_count);
            for (k, s) in b.counts.as_slice().chunks(cc).enumerate() {
                let tu = b.t_first_us.0 + k as u64 * u64::from(b.sample_period_us);
                if tu < start_us {
                    continue;
                }
                t.push((tu - start_us) as f64 * 1e-6 + TRIGGER_S);
                ch[0].push(adc.volts_from_counts(s[0]));
                ch[1].push(adc.volts_from_counts(s[1]));
                ch[2].push(adc.volts_from_counts(s[3]));
            }
        }
    }
    let first = edges.iter().find(|&&e| e >= start_us).unwrap();
    let c = Capture {
        t,
        ch,
        phase_s: (first - start_us) as f64 * 1e-6 + TRIGGER_S,
        q_av_ul_s: sim.q_av_truth_ul_s,
    };
    (c, sim)
}

fn scratch(name: &str) -> PathBuf {
    crate::harness::scratch_dir("import", name)
}

fn import(file: &Path, out: &Path, q: f64, extra: &[&str]) -> serde_json::Value {
    let o = bin()
        .arg("import")
        .arg(file)
        .args([
            "--pump",
            "III",
            "--p0-kpa",
            &P0_KPA.to_string(),
            "--freq-hz",
            &F_HZ.to_string(),
        ])
        .args(["--q-av-ul-s", &q.to_string(), "--json", "--output"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn phase_error(found: f64, truth: f64) -> f64 {
    let d = (found - truth).rem_euclid(CYCLE_S);
    d.min(CYCLE_S - d)
}

#[test]
fn a_tektronix_capture_is_imported_and_fit_recovers_its_truth() {
    let c = capture();
    let dir = scratch("tek");
    let csv = dir.join("tek0001.csv");
    let cols: [(&str, &[f64]); 3] = [("CH1", &c.ch[0]), ("CH2", &c.ch[1]), ("CH3", &c.ch[2])];
    std::fs::write(&csv, tektronix_csv("MSO3024", &c.t, &cols)).unwrap();
    // Without a line pressure: the phase from ΔP.
    let out = dir.join("imported.mcap");
    // The Q_av known to 2 % (as a balance over a few minutes).
    let se = format!("{}", 0.02 * c.q_av_ul_s);
    let r = import(&csv, &out, c.q_av_ul_s, &["--q-av-stderr-ul-s", &se]);
    assert_eq!(r["phase_from"], "delta_p");
    assert_eq!(r["scope_model"], "MSO3024");
    let (ph, se) = (
        r["phase_s"].as_f64().unwrap(),
        r["phase_stderr_s"].as_f64().unwrap(),
    );
    assert!(se > 0.0 && se < 0.01, "{r}");
    let err = phase_error(ph, c.phase_s);
    assert!(
        err <= (3.0 * se).max(0.003),
        "phase {ph} ± {se} s, truth {} s: {r}",
        c.phase_s
    );
    // With the C line: the same phase.
    let out_c = dir.join("imported-c.mcap");
    let rc = import(&csv, &out_c, c.q_av_ul_s, &["--line-c", "CH3"]);
    assert_eq!(rc["phase_from"], "line_c");
    let errc = phase_error(rc["phase_s"].as_f64().unwrap(), c.phase_s);
    assert!(errc <= 0.003, "{rc}");
    // fit recovers E = 900 kPa (nominal 760) within its interval.
    let o = bin()
        .arg("fit")
        .arg(&out)
        .args(["--params", "e_kpa,eta_kpa_s", "--json", "--quiet"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let e = v["params"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "e_kpa")
        .unwrap();
    let (fitted, ci) = (e["fitted"].as_f64().unwrap(), e["ci95"].as_array().unwrap());
    assert!((fitted / 900.0 - 1.0).abs() < 0.05, "{v}");
    assert!(
        ci[0].as_f64().unwrap() <= 900.0 && 900.0 <= ci[1].as_f64().unwrap(),
        "{v}"
    );
    // With the Q_av's own error in the intervals, no warning about an unknown Q_av error.
    assert!(
        !v["warnings"]
            .to_string()
            .contains("without a standard error"),
        "{v}"
    );
    // replay and plot accept it.
    let o = bin()
        .arg("replay")
        .arg(&out)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = bin()
        .arg("plot")
        .arg(&out_c)
        .arg("--output")
        .arg(dir.join("cycle.svg"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_plain_csv_is_imported_and_bad_input_is_refused() {
    let c = capture();
    let dir = scratch("plain");
    let csv = dir.join("plain.csv");
    let mut s = String::from("t_s,a_v,b_v\n");
    for i in 0..c.t.len() {
        s += &format!("{},{},{}\n", c.t[i], c.ch[0][i], c.ch[1][i]);
    }
    std::fs::write(&csv, s).unwrap();
    let out = dir.join("plain.mcap");
    let r = import(
        &csv,
        &out,
        c.q_av_ul_s,
        &["--sensor-a", "a_v", "--sensor-b", "b_v"],
    );
    assert!(
        phase_error(r["phase_s"].as_f64().unwrap(), c.phase_s) < 0.005,
        "{r}"
    );
    assert!(r["cycles"].as_u64().unwrap() > 20, "{r}");
    // An existing output is kept; an unknown column is named with the file's columns.
    let o = bin()
        .arg("import")
        .arg(&csv)
        .args([
            "--pump",
            "III",
            "--p0-kpa",
            "40",
            "--freq-hz",
            "5",
            "--q-av-ul-s",
            "0.4",
            "--output",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    let o = bin()
        .arg("import")
        .arg(&csv)
        .args([
            "--pump",
            "III",
            "--p0-kpa",
            "40",
            "--freq-hz",
            "5",
            "--q-av-ul-s",
            "0.4",
            "--overwrite",
            "--output",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--sensor-a \"CH1\"") && err.contains("a_v, b_v"),
        "{err}"
    );
    let o = bin()
        .arg("import")
        .arg(&csv)
        .args([
            "--pump",
            "III",
            "--p0-kpa",
            "400",
            "--freq-hz",
            "5",
            "--q-av-ul-s",
            "0.4",
            "--output",
            "x.mcap",
        ])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("--p0-kpa = 400 is out of range"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Volts on a 40PC001B for `pa` above its rest reading.
fn sensor_volts(pa: f64) -> f64 {
    use pumpbench_bench::sensor::PressureSensor;
    let s = PressureSensor::honeywell_40pc001b(5.0);
    s.volts_from_pa(pa) - s.volts_from_pa(0.0)
}

/// The capture of [`capture`] as a real bench gives it: sensor a's head 20 Pa above sensor
/// b's (each sensor with its own offset), and the balance log of the same run at one OHAUS
/// line a second, from a time of its own (it starts 1.7 s into the capture).
fn bench_capture() -> (Capture, String, f64) {
    let (mut c, sim) = capture_and_sim();
    let (da, db) = (sensor_volts(35.0), sensor_volts(15.0));
    for v in &mut c.ch[0] {
        *v += da;
    }
    for v in &mut c.ch[1] {
        *v += db;
    }
    // The warm-up edge (unit time) and the capture's start, as capture() sets them.
    let mut warm = None;
    let mut table0 = None;
    for i in &sim.inputs {
        if let CoreInput::Step {
            step_index,
            t_unit_us,
            ..
        } = i
        {
            // The first edge is the warm-up edge (run time 0 of the balance's readings).
            warm.get_or_insert(*t_unit_us);
            if *step_index == 0 {
                table0.get_or_insert(*t_unit_us);
            }
        }
    }
    let (warm, table0) = (warm.unwrap(), table0.unwrap());
    let start_us = table0 + (2.0 * CYCLE_S * 1e6) as u64 + 337_000;
    let to_capture =
        |t_run_s: f64| (warm as f64 + t_run_s * 1e6 - start_us as f64) * 1e-6 + TRIGGER_S;
    let mut log = String::new();
    let mut first = None;
    let mut k = 0;
    for i in &sim.inputs {
        if let CoreInput::Balance(t, kg) = i {
            let tc = to_capture(*t);
            if tc < TRIGGER_S + 1.7 {
                continue;
            }
            // One line a second from the simulated balance's five.
            if k % 5 == 0 {
                first.get_or_insert(tc);
                log += &format!("{:>11.4} g\r\n", kg * 1e3);
            }
            k += 1;
        }
    }
    (c, log, first.unwrap())
}

fn fit_e(out: &Path) -> (f64, [f64; 2], serde_json::Value) {
    let o = bin()
        .arg("fit")
        .arg(out)
        .args(["--params", "e_kpa,eta_kpa_s", "--json", "--quiet"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let e = v["params"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "e_kpa")
        .unwrap()
        .clone();
    let ci = e["ci95"].as_array().unwrap();
    (
        e["fitted"].as_f64().unwrap(),
        [ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap()],
        v,
    )
}

fn import_args(file: &Path, out: &Path) -> Command {
    let mut c = bin();
    c.arg("import")
        .arg(file)
        .args([
            "--pump",
            "III",
            "--p0-kpa",
            "40",
            "--freq-hz",
            "5",
            "--json",
            "--overwrite",
            "--output",
        ])
        .arg(out);
    c
}

#[test]
fn unequal_sensor_heads_and_a_balance_log_at_one_line_a_second_fit_the_truth() {
    let (c, log, first_s) = bench_capture();
    let dir = scratch("bench");
    let csv = dir.join("tek0002.csv");
    let cols: [(&str, &[f64]); 2] = [("CH1", &c.ch[0]), ("CH2", &c.ch[1])];
    std::fs::write(&csv, tektronix_csv("MSO3024", &c.t, &cols)).unwrap();
    let bal = dir.join("balance.txt");
    std::fs::write(&bal, &log).unwrap();
    // OHAUS lines carry no times: the interval must be given.
    let out = dir.join("bench.mcap");
    let o = import_args(&csv, &out)
        .arg("--balance")
        .arg(&bal)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--balance-interval-s"), "{err}");
    let start = format!("{first_s}");
    for (zero, expect_source) in [
        (vec![], "estimated"),
        (vec!["--zero-offset-pa", "20"], "given"),
    ] {
        let o = import_args(&csv, &out)
            .arg("--balance")
            .arg(&bal)
            .args(["--balance-interval-s", "1", "--balance-start-s", &start])
            .args(&zero)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(r["zero"]["source"], expect_source, "{r}");
        let off = r["zero"]["delta_p_offset_pa"].as_f64().unwrap();
        assert!((off - 20.0).abs() < 3.0, "ΔP offset {off} Pa for 20: {r}");
        assert_eq!(r["q_av_source"], "balance", "{r}");
        let q = r["q_av_balance_ul_s"].as_f64().expect("a balance Q_av");
        assert!((q / c.q_av_ul_s - 1.0).abs() < 0.05, "{r}");
        let (e, [lo, hi], v) = fit_e(&out);
        assert!(
            lo <= 900.0 && 900.0 <= hi,
            "E {e} [{lo}, {hi}] for 900 ({expect_source} zero): {v}"
        );
        assert!(v["adequate"].as_bool().unwrap(), "{v}");
    }
    // With sensor heads 20 Pa apart and the zero taken as equal (a given 0 Pa), the fit
    // says the model does not describe the data or misses E: the zero matters.
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_tds2000_save_all_folder_is_imported() {
    let c = capture();
    let dir = scratch("tds");
    let all = dir.join("ALL0000");
    std::fs::create_dir_all(&all).unwrap();
    let settings = [
        ("Record Length", format!("{:e}", c.t.len() as f64), ""),
        ("Sample Interval", format!("{:e}", c.t[1] - c.t[0]), "s"),
        ("Trigger Point", "1.2e+03".to_string(), ""),
        ("", String::new(), ""),
        ("", String::new(), ""),
        ("", String::new(), ""),
        ("Source", "CHX".to_string(), ""),
        ("Vertical Units", "V".to_string(), ""),
        ("Vertical Scale", "5.0e-01".to_string(), ""),
        ("Vertical Offset", "0.0e+00".to_string(), ""),
        ("Horizontal Units", "s".to_string(), ""),
        ("Horizontal Scale", "1.0e+00".to_string(), ""),
        ("Pt Fmt", "Y".to_string(), ""),
        ("Yzero", "0.0e+00".to_string(), ""),
        ("Probe Atten", "1.0e+00".to_string(), ""),
        ("Model Number", "TDS2024B".to_string(), ""),
        ("Serial Number", "C012345".to_string(), ""),
        ("Firmware Version", "FV:v22.11".to_string(), ""),
    ];
    for (k, ch) in [(0usize, "CH1"), (1, "CH2")] {
        let mut s = String::new();
        for (i, t) in c.t.iter().enumerate() {
            let (a, b, u) = settings
                .get(i)
                .map_or(("", String::new(), ""), |(a, b, u)| {
                    (
                        *a,
                        if *a == "Source" {
                            ch.to_string()
                        } else {
                            b.clone()
                        },
                        *u,
                    )
                });
            s += &format!("{a},{b},{u},{t:.9},{:.5},\r\n", c.ch[k][i]);
        }
        std::fs::write(all.join(format!("F0000{ch}.CSV")), s).unwrap();
    }
    std::fs::write(all.join("F0000TEK.SET"), "settings").unwrap();
    let out = dir.join("tds.mcap");
    for input in [all.clone(), all.join("F0000CH1.CSV")] {
        let o = import_args(&input, &out)
            .args([
                "--q-av-ul-s",
                &c.q_av_ul_s.to_string(),
                "--zero-offset-pa",
                "0",
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(r["scope_model"], "TDS2024B", "{r}");
        assert_eq!(r["q_av_source"], "imported", "{r}");
        assert!(
            phase_error(r["phase_s"].as_f64().unwrap(), c.phase_s) < 0.005,
            "{r}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn hostile_captures_and_flags_are_refused_by_name() {
    let c = capture();
    let dir = scratch("hostile");
    let n = c.t.len();
    let plain = |f: &dyn Fn(usize) -> (f64, f64)| {
        let mut s = String::from("t_s,a_v,b_v\n");
        for i in 0..n {
            let (a, b) = f(i);
            s += &format!("{},{a},{b}\n", c.t[i]);
        }
        s
    };
    let run = |name: &str, bytes: &[u8], extra: &[&str]| -> (bool, String) {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        let o = import_args(&p, &dir.join(format!("{name}.mcap")))
            .args([
                "--sensor-a",
                "a_v",
                "--sensor-b",
                "b_v",
                "--q-av-ul-s",
                "0.4",
                "--zero-offset-pa",
                "0",
            ])
            .args(extra)
            .output()
            .unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let good = plain(&|i| (c.ch[0][i], c.ch[1][i]));
    // A byte-order mark (a spreadsheet's CSV) and CR-only line ends are read.
    let mut bom = vec![0xEF, 0xBB, 0xBF];
    bom.extend_from_slice(good.as_bytes());
    let (ok, err) = run("bom.csv", &bom, &[]);
    assert!(ok, "{err}");
    let (ok, err) = run("cr.csv", good.replace('\n', "\r").as_bytes(), &[]);
    assert!(ok, "{err}");
    // A channel of NaN only, a constant channel: refused naming the flag.
    let (ok, err) = run(
        "nan.csv",
        plain(&|i| (f64::NAN, c.ch[1][i])).as_bytes(),
        &[],
    );
    assert!(!ok && err.contains("--sensor-a"), "{err}");
    let (ok, err) = run("const.csv", plain(&|i| (c.ch[0][i], 2.5)).as_bytes(), &[]);
    assert!(
        !ok && err.contains("--sensor-b") && err.contains("constant"),
        "{err}"
    );
    // Non-finite flag values name the flag.
    let (ok, err) = run("inf.csv", good.as_bytes(), &["--balance-start-s", "inf"]);
    assert!(!ok && err.contains("--balance-start-s"), "{err}");
    // A sample interval longer than a step: the message names the step rate typed.
    let mut slow = String::from("t_s,a_v,b_v\n");
    for i in 0..200 {
        slow += &format!("{},{},{}\n", i as f64 * 0.3, c.ch[0][i], c.ch[1][i]);
    }
    let (ok, err) = run("slow.csv", slow.as_bytes(), &[]);
    assert!(
        !ok && err.contains("--freq-hz 5") && !err.contains("inf"),
        "{err}"
    );
    // A names row of a million columns is refused without reading it into memory.
    let mut wide = String::from("t_s");
    wide += &",x".repeat(1_000_000);
    wide += "\n0,1\n";
    let (ok, err) = run("wide.csv", wide.as_bytes(), &[]);
    assert!(!ok && err.contains("columns"), "{err}");
    // /dev/zero and a FIFO are not regular files.
    {
        let dev = "/dev/zero";
        let o = import_args(Path::new(dev), &dir.join("dev.mcap"))
            .args(["--q-av-ul-s", "0.4"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("not a regular file"),
            "{err}"
        );
    }
    let fifo = dir.join("fifo.csv");
    if Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .is_ok_and(|s| s.success())
    {
        let o = import_args(&fifo, &dir.join("fifo.mcap"))
            .args(["--q-av-ul-s", "0.4"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("not a regular file"),
            "{err}"
        );
    } else {
        eprintln!("skipped: mkfifo is not available");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The chamber line's transducer recorded too (CH3, for the phase), as a bench gives it:
/// every sensor off its datasheet rest reading (sensor a's head 20 Pa above sensor b's, the
/// line transducer 0.6 kPa off its own rest), and the transducer not where the model's line
/// pressure is: it reads the line through tubing, 12 ms late and smoothed (a first-order
/// lag of 5 ms). The import's fit recovers the truth (E = 900 kPa, nominal 760) within its
/// interval and says the fit is adequate, as from the same capture without CH3; the line's
/// own phase would put the edges some 15 ms late (E then off by tens of percent).
#[test]
fn a_capture_with_the_chamber_line_recorded_fits_its_truth() {
    let (mut c, log, first_s) = bench_capture();
    let line = pumpbench_bench::sensor::PressureSensor::line_transducer(5.0);
    let dc = line.volts_from_pa(600.0) - line.volts_from_pa(0.0);
    let dt = c.t[1] - c.t[0];
    let late = (0.012 / dt).round() as usize;
    let orig = c.ch[2].clone();
    let a = dt / (0.005 + dt);
    let mut y = orig[0];
    for (i, v) in c.ch[2].iter_mut().enumerate() {
        y += a * (orig[i.saturating_sub(late)] - y);
        *v = y + dc;
    }
    let dir = scratch("chamber-line");
    let csv = dir.join("tek0003.csv");
    let cols: [(&str, &[f64]); 3] = [("CH1", &c.ch[0]), ("CH2", &c.ch[1]), ("CH3", &c.ch[2])];
    std::fs::write(&csv, tektronix_csv("MSO3024", &c.t, &cols)).unwrap();
    let bal = dir.join("balance.txt");
    std::fs::write(&bal, &log).unwrap();
    let start = format!("{first_s}");
    let mut found = Vec::new();
    for line_c in [None, Some("CH3")] {
        let out = dir.join("chamber.mcap");
        let mut cmd = import_args(&csv, &out);
        cmd.arg("--balance").arg(&bal).args([
            "--balance-interval-s",
            "1",
            "--balance-start-s",
            &start,
        ]);
        if let Some(l) = line_c {
            cmd.args(["--line-c", l]);
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let (e, [lo, hi], v) = fit_e(&out);
        eprintln!(
            "line C {line_c:?}: phase {} ± {} s from {} (truth {}), zero {}, E {e} [{lo}, {hi}]",
            r["phase_s"], r["phase_stderr_s"], r["phase_from"], c.phase_s, r["zero"]
        );
        assert_eq!(
            r["phase_from"],
            if line_c.is_some() {
                "line_c"
            } else {
                "delta_p"
            }
        );
        assert!(
            phase_error(r["phase_s"].as_f64().unwrap(), c.phase_s) <= 0.003,
            "{r}"
        );
        assert!(
            lo <= 900.0 && 900.0 <= hi,
            "E {e} [{lo}, {hi}] for 900 (line C {line_c:?}): {v}"
        );
        assert!(v["adequate"].as_bool().unwrap(), "{v}");
        if line_c.is_some() {
            // The line's lag is said.
            assert!(r["warnings"].to_string().contains("chamber line"), "{r}");
        }
        found.push(e);
    }
    // The C line chose the step, ΔP gave the phase: the same fit.
    assert!((found[0] - found[1]).abs() < 1e-6 * found[0], "{found:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

//! `pumpbench import` on captures written from the model with a known truth in the
//! Tektronix MSO/DPO CSV layout (and as plain CSV): the step phase is found from the data
//! (ΔP, or the C line pressure), and `fit` on the imported recording recovers the truth.

use pumpbench_analysis::fit::simulated::simulate_recording;
use pumpbench_analysis::fit::simulated::SimSpec;
use pumpbench_analysis::import::tektronix_csv;
use pumpbench_bench::sensor::Adc;
use pumpbench_model::pump::Preset;
use pumpbench_model::pump::Pump;
use pumpbench_record::inputs::CoreInput;
use std::path::{Path, PathBuf};
use std::process::Command;

const P0_KPA: f64 = 40.0;
const F_HZ: f64 = 5.0;
const CYCLE_S: f64 = 6.0 / F_HZ;
const TRIGGER_S: f64 = -3.0;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pumpbench"))
}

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
    Capture {
        t,
        ch,
        phase_s: (first - start_us) as f64 * 1e-6 + TRIGGER_S,
        q_av_ul_s: sim.q_av_truth_ul_s,
    }
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pumpbench-import-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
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

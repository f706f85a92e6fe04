//! `pumpbench fit` on the recordings: the E = 900 kPa truth recording (the live model had
//! the nominal 760 kPa) must give back its true E, the nominal recordings their nominal E,
//! and bad input a clear error.

use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pumpbench"))
}

fn recording(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("recordings")
        .join(name)
}

fn fit(name: &str, extra: &[&str]) -> serde_json::Value {
    let o = bin()
        .arg("fit")
        .arg(recording(name))
        .args(["--json", "--quiet"])
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn param<'a>(v: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    v["params"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == name)
        .unwrap()
}

#[test]
fn the_true_youngs_modulus_comes_back_from_a_recording() {
    // 12 s of a simulated pump with E = 900 kPa, recorded by a live model with 760 kPa.
    // The balance's Q_av has a 3.2 % standard error here, so E is known to a few %.
    let v = fit("pump2-40kpa-4hz-truth-e900.mcap", &[]);
    let e = param(&v, "e_kpa");
    assert_eq!(e["nominal"], 760.0);
    assert_eq!(e["truth"], 900.0);
    let fitted = e["fitted"].as_f64().unwrap();
    assert!(
        (fitted / 900.0 - 1.0).abs() < 0.05,
        "E fitted {fitted} kPa for a true 900: {v}"
    );
    let eta = param(&v, "eta_kpa_s")["fitted"].as_f64().unwrap();
    assert!((eta / 32.0 - 1.0).abs() < 0.1, "η {eta} kPa·s: {v}");
    let (before, after) = (
        v["rms_nominal_ul_s"].as_f64().unwrap(),
        v["rms_fitted_ul_s"].as_f64().unwrap(),
    );
    assert!(after < 0.6 * before, "RMS {before} → {after}");
    assert_eq!(v["converged"], true);
    // The model's Q_av moves to the balance's.
    let qb = v["q_av_balance_ul_s"].as_f64().unwrap();
    let (q0, q1) = (
        v["q_av_model_nominal_ul_s"].as_f64().unwrap(),
        v["q_av_model_fitted_ul_s"].as_f64().unwrap(),
    );
    assert!(
        (q1 - qb).abs() < 0.25 * (q0 - qb).abs(),
        "{q0} → {q1} vs {qb}"
    );
}

#[test]
fn a_recording_of_the_nominal_pump_stays_nominal() {
    for name in ["pump3-50kpa-5hz.mcap", "pump3-30kpa-5hz-faults.mcap"] {
        let v = fit(name, &["--params", "e-kpa"]);
        let e = param(&v, "e_kpa")["fitted"].as_f64().unwrap();
        assert!((e / 760.0 - 1.0).abs() < 0.05, "{name}: E {e}: {v}");
        assert_eq!(v["params"].as_array().unwrap().len(), 1);
    }
}

#[test]
fn bad_arguments_are_refused_with_the_allowed_values() {
    let o = bin()
        .arg("fit")
        .arg(recording("pump3-50kpa-5hz.mcap"))
        .args(["--params", "young"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("\"young\"") && err.contains("e_kpa, eta_kpa_s"),
        "{err}"
    );
    let o = bin()
        .arg("fit")
        .arg(recording("pump3-50kpa-5hz.mcap"))
        .args(["--params", "e_kpa,e_kpa"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("twice"));
    let o = bin().args(["fit", "/nonexistent.mcap"]).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("no such file"));
    let o = bin()
        .arg("fit")
        .arg(recording("pump3-50kpa-5hz.mcap"))
        .args(["--q-av-weight=-1"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("--q-av-weight"));
}

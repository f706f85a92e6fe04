//! `pumpbench fit` on the recordings: the E = 900 kPa truth recording (the live model had
//! the nominal 760 kPa) must give back its true E, the nominal recordings their nominal E,
//! and bad input a clear error.

use std::path::PathBuf;

use crate::harness::bin;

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
    assert_eq!(o.status.code(), Some(2));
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

fn run_ok(args: &[&std::ffi::OsStr]) -> std::process::Output {
    let o = bin().args(args).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn scratch(name: &str) -> PathBuf {
    crate::harness::scratch_dir("cli-fit", name)
}

#[test]
fn every_parameter_has_a_standard_error_an_interval_and_correlations() {
    let v = fit("pump2-40kpa-4hz-truth-e900.mcap", &[]);
    let params = v["params"].as_array().unwrap();
    assert_eq!(params.len(), 2);
    for p in params {
        let (f, se) = (p["fitted"].as_f64().unwrap(), p["stderr"].as_f64().unwrap());
        let ci = p["ci95"].as_array().unwrap();
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        assert!(se > 0.0 && lo < f && f < hi, "{p}");
        // The interval is about ± t·se (t between 1.96 and 13): not a constant.
        assert!(
            hi - lo > 2.0 * 1.9 * se * 0.8 && hi - lo < 2.0 * 13.0 * se * 1.2,
            "{p}"
        );
        let truth = p["truth"].as_f64().unwrap();
        assert!(
            lo <= truth && truth <= hi,
            "truth {truth} outside [{lo}, {hi}]: {p}"
        );
    }
    let c = v["correlation"].as_array().unwrap();
    assert_eq!(c.len(), 2);
    assert_eq!(c[0][0], 1.0);
    assert_eq!(c[0][1], c[1][0]);
    assert!(c[0][1].as_f64().unwrap().abs() < 1.0);
    assert!(v["cycles"].as_u64().unwrap() >= 3, "{v}");
    assert_eq!(v["recordings"].as_array().unwrap().len(), 1);
    assert!(v["replays"].as_u64().unwrap() > v["evaluations"].as_u64().unwrap());
    assert!(v["uncertainty_method"].as_str().unwrap().contains("cycle"));
    assert_eq!(
        v["identifiable"],
        v["warnings"].as_array().unwrap().is_empty()
    );
}

#[test]
fn a_fit_of_too_little_data_warns_that_the_parameters_are_not_determined() {
    let full = fit("pump3-50kpa-5hz.mcap", &[]);
    let part = fit("pump3-50kpa-5hz.mcap", &["--first-fraction", "0.5"]);
    assert_eq!(part["identifiable"], false, "{part}");
    let w = part["warnings"].as_array().unwrap();
    assert!(
        w.iter()
            .any(|w| w.as_str().unwrap().contains("not determined")),
        "{part}"
    );
    let width = |v: &serde_json::Value| {
        let ci = param(v, "e_kpa")["ci95"].as_array().unwrap().clone();
        ci[1].as_f64().unwrap() - ci[0].as_f64().unwrap()
    };
    assert!(width(&part) > 2.0 * width(&full), "{part} vs {full}");
    assert!(part["cycles"].as_u64() < full["cycles"].as_u64());
    let o = bin()
        .arg("fit")
        .arg(recording("pump3-50kpa-5hz.mcap"))
        .args(["--first-fraction", "0"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("--first-fraction = 0 is out of range; allowed (0, 1]"));
}

#[test]
fn recordings_are_fitted_jointly_with_one_value_per_parameter() {
    let a = recording("pump3-50kpa-5hz.mcap");
    let b = recording("pump1-30kpa-3hz.mcap");
    let o = run_ok(&[
        "fit".as_ref(),
        a.as_os_str(),
        b.as_os_str(),
        "--json".as_ref(),
        "--quiet".as_ref(),
    ]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let recs = v["recordings"].as_array().unwrap();
    assert_eq!(recs.len(), 2);
    assert_eq!(recs[0]["p0_kpa"], 50.0);
    assert_eq!(recs[1]["freq_hz"], 3.0);
    let cycles: u64 = recs.iter().map(|r| r["cycles"].as_u64().unwrap()).sum();
    assert_eq!(v["cycles"].as_u64().unwrap(), cycles);
    // Both simulate the nominal pump: the joint E is the nominal one within its interval,
    // and the interval is narrower than that of the shorter recording alone.
    let e = param(&v, "e_kpa");
    assert_eq!(e["truth"], 760.0);
    let ci = e["ci95"].as_array().unwrap();
    assert!(
        ci[0].as_f64().unwrap() <= 760.0 && 760.0 <= ci[1].as_f64().unwrap(),
        "{v}"
    );
    let single = fit("pump1-30kpa-3hz.mcap", &[]);
    assert!(
        e["stderr"].as_f64().unwrap() < param(&single, "e_kpa")["stderr"].as_f64().unwrap(),
        "{v} vs {single}"
    );
    // One value for all: the single-recording Q_av fields are null.
    assert!(v["q_av_model_fitted_ul_s"].is_null());
}

#[test]
fn each_recording_of_a_folder_gets_a_row_and_the_fitted_pump_is_a_config() {
    let dir = scratch("each");
    let table = dir.join("fits.csv");
    let folder = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("recordings");
    run_ok(&[
        "fit".as_ref(),
        folder.as_os_str(),
        "--each".as_ref(),
        "--quiet".as_ref(),
        "--params".as_ref(),
        "e_kpa".as_ref(),
        "--table".as_ref(),
        table.as_os_str(),
    ]);
    let csv = std::fs::read_to_string(&table).unwrap();
    let mut lines = csv.lines();
    // The documented columns first, in their place; the error budget and goodness after.
    assert_eq!(
        lines.next().unwrap(),
        "file,p0_kpa,freq_hz,cycles,e_kpa,e_kpa_stderr,e_kpa_ci95_low,e_kpa_ci95_high,e_kpa_truth,rms_nominal_ul_s,rms_fitted_ul_s,q_av_balance_ul_s,q_av_balance_stderr_ul_s,q_av_model_fitted_ul_s,identifiable,e_kpa_stderr_total,adequate,noise_floor_ul_s,systematic_ul_s,q_av_source,error"
    );
    let rows: Vec<&str> = lines.collect();
    let n = std::fs::read_dir(&folder)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "mcap")
        })
        .count();
    assert_eq!(rows.len(), n);
    let e900 = rows.iter().find(|r| r.contains("truth-e900")).unwrap();
    let cells: Vec<&str> = e900.split(',').collect();
    assert_eq!(cells[8], "900");
    let md = std::fs::read_to_string(table.with_extension("md")).unwrap();
    assert!(
        md.starts_with("| recording |") && md.lines().count() == n + 2,
        "{md}"
    );
    // The table is not overwritten without --overwrite.
    let o = bin()
        .arg("fit")
        .arg(&folder)
        .args(["--each", "--quiet", "--table"])
        .arg(&table)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));

    // --output: the fitted pump as TOML; a fit started from it reports it as nominal.
    let toml_path = dir.join("fitted.toml");
    let rec = recording("pump2-40kpa-4hz-truth-e900.mcap");
    let o = run_ok(&[
        "fit".as_ref(),
        rec.as_os_str(),
        "--json".as_ref(),
        "--quiet".as_ref(),
        "--output".as_ref(),
        toml_path.as_os_str(),
    ]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let e_fit = param(&v, "e_kpa")["fitted"].as_f64().unwrap();
    let text = std::fs::read_to_string(&toml_path).unwrap();
    assert!(text.contains("youngs_modulus_kpa"), "{text}");
    let o = run_ok(&[
        "fit".as_ref(),
        rec.as_os_str(),
        "--json".as_ref(),
        "--quiet".as_ref(),
        "--config".as_ref(),
        toml_path.as_os_str(),
    ]);
    let v2: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let nominal = param(&v2, "e_kpa")["nominal"].as_f64().unwrap();
    assert!((nominal / e_fit - 1.0).abs() < 1e-9, "{nominal} vs {e_fit}");
    // `model` accepts it too.
    let o = run_ok(&[
        "model".as_ref(),
        "--config".as_ref(),
        toml_path.as_os_str(),
        "--p0-kpa".as_ref(),
        "40".as_ref(),
        "--freq-hz".as_ref(),
        "4".as_ref(),
        "--json".as_ref(),
    ]);
    assert!(!o.stdout.is_empty());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The objective of a report: RMS² + w·(Q_av model − Q_av balance)², w = 10 (the default).
fn objective_of(v: &serde_json::Value) -> f64 {
    let rms = v["rms_fitted_ul_s"].as_f64().unwrap();
    let dq =
        v["q_av_model_fitted_ul_s"].as_f64().unwrap() - v["q_av_balance_ul_s"].as_f64().unwrap();
    rms * rms + 10.0 * dq * dq
}

#[test]
fn levenberg_marquardt_finds_the_simplexs_minimum_in_fewer_evaluations() {
    // The default solver against `--method nelder-mead` (the method before): the same
    // minimum, within the simplex's own tolerance (its vertices within 1e-4 in ln(value),
    // its values within 1e-6 relative) and well within a standard error, in fewer
    // evaluations.
    for name in [
        "pump2-40kpa-4hz-truth-e900.mcap",
        "pump3-30kpa-5hz-faults.mcap",
    ] {
        let lm = fit(name, &[]);
        let nm = fit(name, &["--method", "nelder-mead"]);
        assert_eq!(lm["method"], "levenberg-marquardt", "{lm}");
        assert_eq!(nm["method"], "nelder-mead", "{nm}");
        assert_eq!(lm["converged"], true, "{lm}");
        assert_eq!(nm["converged"], true, "{nm}");
        let (f_lm, f_nm) = (objective_of(&lm), objective_of(&nm));
        assert!(
            f_lm <= f_nm * (1.0 + 1e-6),
            "{name}: objective {f_lm} by Levenberg–Marquardt, {f_nm} by the simplex"
        );
        for (a, b) in lm["params"]
            .as_array()
            .unwrap()
            .iter()
            .zip(nm["params"].as_array().unwrap())
        {
            let (x, y) = (a["fitted"].as_f64().unwrap(), b["fitted"].as_f64().unwrap());
            let se = a["stderr"].as_f64().unwrap();
            assert!(
                (x / y).ln().abs() <= 2e-3 && (x - y).abs() <= 0.1 * se,
                "{name} {}: {x} by Levenberg–Marquardt, {y} by the simplex (se {se})",
                a["name"]
            );
            // The same point gives the same standard error (the same Jacobian code).
            let se_nm = b["stderr"].as_f64().unwrap();
            assert!(
                (se / se_nm - 1.0).abs() < 0.02,
                "{name}: se {se} vs {se_nm}"
            );
        }
        let (e_lm, e_nm) = (
            lm["evaluations"].as_u64().unwrap(),
            nm["evaluations"].as_u64().unwrap(),
        );
        assert!(e_lm < e_nm, "{name}: {e_lm} evaluations vs {e_nm}");
    }
    let o = bin()
        .arg("fit")
        .arg(recording("pump3-50kpa-5hz.mcap"))
        .args(["--method", "newton"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("levenberg-marquardt") && err.contains("nelder-mead"),
        "{err}"
    );
}

#[test]
fn each_fits_every_file_it_can_and_lists_the_failures() {
    let dir = scratch("each-fail");
    let good = recording("pump3-50kpa-5hz.mcap");
    std::fs::copy(&good, dir.join("a-good.mcap")).unwrap();
    std::fs::write(dir.join("b-broken.mcap"), b"not a recording at all").unwrap();
    std::fs::copy(&good, dir.join("c-good.mcap")).unwrap();
    let table = dir.join("t.csv");
    let o = bin()
        .arg("fit")
        .arg(&dir)
        .args(["--each", "--quiet", "--table"])
        .arg(&table)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("a-good.mcap") && out.contains("c-good.mcap"),
        "{out}"
    );
    let broken = out.lines().find(|l| l.contains("b-broken.mcap")).unwrap();
    assert!(broken.contains("failed:"), "{broken}");
    let csv = std::fs::read_to_string(&table).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 3, "{csv}");
    for r in &rows {
        assert_eq!(r.split(',').count(), header.len(), "{r}");
    }
    let b = rows.iter().find(|r| r.contains("b-broken")).unwrap();
    assert!(!b.ends_with(','), "the error is in the last column: {b}");
    // --json: an array with the failure as {file, error}.
    let o = bin()
        .arg("fit")
        .arg(&dir)
        .args(["--each", "--quiet", "--json"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(3));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let arr = v.as_array().unwrap();
    assert_eq!(arr.len(), 3);
    assert!(arr.iter().any(|x| x["error"].is_string()), "{v}");
    assert!(
        arr.iter().filter(|x| x["adequate"].is_boolean()).count() == 2,
        "{v}"
    );
}

/// The README's example with a Q_av given by hand: the one it gives fits (adequate, its
/// provenance `given`); four times the pump's Q_av (the example's old 0.6 µL/s for pump I) does
/// not, and the fit says so.
#[test]
fn a_hand_given_q_av_is_called_given_and_a_wrong_one_is_not_adequate() {
    let dir = scratch("given");
    let mut results = Vec::new();
    for q in ["0.15", "0.6"] {
        let rec = dir.join(format!("q{q}.mcap"));
        let o = bin()
            .args([
                "run",
                "--sim",
                "--q-av-ul-s",
                q,
                "--duration",
                "2min",
                "--sim-clock",
                "virtual",
                "--seed",
                "3",
                "--output",
            ])
            .arg(&rec)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let summary = String::from_utf8_lossy(&o.stdout);
        assert!(
            summary.contains("Q_av given") && !summary.contains("Q_av balance"),
            "{summary}"
        );
        let o = bin()
            .arg("fit")
            .arg(&rec)
            .args(["--quiet"])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let text = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(text.contains("(given "), "{text}");
        let v = {
            let o = bin()
                .arg("fit")
                .arg(&rec)
                .args(["--quiet", "--json"])
                .output()
                .unwrap();
            serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
        };
        assert_eq!(v["recordings"][0]["q_av_source"], "given");
        results.push((text, v));
    }
    let (ok_text, ok) = &results[0];
    assert_eq!(ok["adequate"], true, "{ok_text}");
    let (bad_text, bad) = &results[1];
    assert_eq!(bad["adequate"], false, "{bad_text}");
    assert!(
        bad_text.contains("does not describe")
            || bad_text.contains("more than the intervals allow"),
        "{bad_text}"
    );
    assert!(bad["goodness"]["noise_floor_ul_s"].as_f64().unwrap() > 0.0);
}

//! End-to-end tests of `pumpbench young` through the real binary.

use crate::harness::bin;
use std::{path::PathBuf, process::Output};

/// A fresh directory under the system temp dir, unique to this test and process.
fn temp_dir(tag: &str) -> PathBuf {
    crate::harness::scratch_dir("cli-young", tag)
}

fn young(args: &[&str]) -> Output {
    bin()
        .arg("young")
        .args(args)
        .output()
        .expect("run pumpbench")
}

/// w0 in µm for p in kPa for a membrane of modulus `e_kpa`, R = 1.25 mm, h = 440 µm, ν = 0.499.
fn w0_um(p_kpa: f64, e_kpa: f64) -> f64 {
    let (r, h, nu) = (1.25e-3_f64, 440e-6_f64, 0.499_f64);
    let k_m_per_pa = 3.0 / 16.0 * r.powi(4) / h.powi(3) * (1.0 - nu * nu) / (e_kpa * 1e3);
    k_m_per_pa * 1e9 * p_kpa
}

#[test]
fn json_output_recovers_the_modulus() {
    let dir = temp_dir("json");
    let table = dir.join("deflection.csv");
    let noise = [0.004, -0.006, 0.002, 0.005, -0.003, -0.002];
    let mut csv = String::from("# bulge test, pump III chamber\np_kpa,w0_um\n\n");
    for (i, n) in noise.iter().enumerate() {
        let p = 2.0 * (i as f64 + 1.0);
        csv.push_str(&format!("{p},{}\n", w0_um(p, 760.0) * (1.0 + n)));
    }
    std::fs::write(&table, csv).expect("write table");

    let out = young(&[
        "--table",
        table.to_str().expect("utf-8 path"),
        "--radius-mm",
        "1.25",
        "--thickness-um",
        "440",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("stdout is JSON");
    let e = v["youngs_modulus_kpa"].as_f64().expect("E");
    let se = v["youngs_modulus_stderr_kpa"].as_f64().expect("stderr");
    assert!(se > 0.0 && se < 10.0, "stderr {se}");
    assert!((e - 760.0).abs() < 3.0 * se, "E = {e} ± {se}");
    assert_eq!(v["points"].as_u64(), Some(6));
    assert!(v["r_squared"].as_f64().expect("R²") > 0.999);
    let k = v["slope_um_per_kpa"].as_f64().expect("slope");
    assert!((k / w0_um(1.0, 760.0) - 1.0).abs() < 0.01, "slope {k}");
    assert!(v["slope_stderr_um_per_kpa"].as_f64().expect("slope se") > 0.0);
    assert!(v["intercept_um"].as_f64().expect("intercept").abs() < 1.0);
    assert_eq!(v["radius_mm"].as_f64(), Some(1.25));
    assert_eq!(v["thickness_um"].as_f64(), Some(440.0));
    assert_eq!(v["poisson_ratio"].as_f64(), Some(0.499));

    // The readable summary says the same.
    let out = young(&[
        "--table",
        table.to_str().expect("utf-8 path"),
        "--radius-mm",
        "1.25",
        "--thickness-um",
        "440",
    ]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("kPa") && text.contains("points: 6"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn other_units_give_the_same_modulus() {
    let dir = temp_dir("units");
    let table = dir.join("si.csv");
    let mut csv = String::from("w0_m,p_pa\n");
    for p in [5.0, 10.0, 15.0] {
        csv.push_str(&format!("{},{}\n", w0_um(p, 500.0) * 1e-6, p * 1e3));
    }
    std::fs::write(&table, csv).expect("write table");
    let out = young(&[
        "--table",
        table.to_str().expect("utf-8 path"),
        "--radius-mm",
        "1.25",
        "--thickness-um",
        "440",
        "--json",
    ]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("stdout is JSON");
    let e = v["youngs_modulus_kpa"].as_f64().expect("E");
    assert!((e / 500.0 - 1.0).abs() < 1e-9, "E = {e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_cell_fails_naming_the_line() {
    let dir = temp_dir("bad");
    let table = dir.join("bad.csv");
    std::fs::write(&table, "p_kpa,w0_um\n2,10.6\n# note\n4,oops\n").expect("write table");
    let out = young(&[
        "--table",
        table.to_str().expect("utf-8 path"),
        "--radius-mm",
        "1.25",
        "--thickness-um",
        "440",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 4"), "{err}");
    assert!(err.contains("w0_um") && err.contains("oops"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn refusals_name_what_is_wrong() {
    let dir = temp_dir("refuse");
    let good = dir.join("good.csv");
    std::fs::write(&good, "p_kpa,w0_um\n2,10\n4,20\n").expect("write table");
    let good = good.to_str().expect("utf-8 path").to_string();
    let header = dir.join("header.csv");
    std::fs::write(&header, "pressure,deflection\n2,10\n").expect("write table");
    let one = dir.join("one.csv");
    std::fs::write(&one, "p_kpa,w0_um\n2,10\n").expect("write table");
    let zero = dir.join("zero.csv");
    std::fs::write(&zero, "p_kpa,w0_um\n0,10\n0,20\n").expect("write table");
    let missing = dir.join("missing.csv");

    // A table that is not there is a refusal of the command line (exit code 2); one whose
    // content is wrong is found while working (1).
    let cases: Vec<(Vec<String>, &str, i32)> = vec![
        (vec![missing.display().to_string()], "no such file", 2),
        (vec![header.display().to_string()], "p_kpa", 1),
        (vec![one.display().to_string()], "at least 2", 1),
        (vec![zero.display().to_string()], "all pressures are 0", 1),
    ];
    for (table, needle, code) in cases {
        let out = young(&[
            "--table",
            &table[0],
            "--radius-mm",
            "1.25",
            "--thickness-um",
            "440",
        ]);
        assert_eq!(out.status.code(), Some(code), "{needle}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "expected {needle:?} in {err}");
    }
    for (args, needle) in [
        (["--radius-mm", "0", "--thickness-um", "440"], "--radius-mm"),
        (["--radius-mm", "101", "--thickness-um", "440"], "(0, 100]"),
        (
            ["--radius-mm", "1.25", "--thickness-um", "2000"],
            "--thickness-um",
        ),
        (
            ["--radius-mm", "1.25", "--thickness-um", "0"],
            "--thickness-um",
        ),
    ] {
        let mut a = vec!["--table", &good];
        a.extend(args);
        let out = young(&a);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "expected {needle:?} in {err}");
    }
    let out = young(&[
        "--table",
        &good,
        "--radius-mm",
        "1.25",
        "--thickness-um",
        "440",
        "--poisson",
        "0.5",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--poisson"));
    let _ = std::fs::remove_dir_all(&dir);
}

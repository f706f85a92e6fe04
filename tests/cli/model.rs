//! `pumpbench model` end to end through the real binary.

use std::path::PathBuf;

use crate::harness::bin;

fn temp(name: &str) -> PathBuf {
    crate::harness::temp_in("cli-model", name)
}

#[test]
fn json_has_the_public_fields() {
    let out = bin()
        .args([
            "model",
            "--pump",
            "III",
            "--p0-kpa",
            "50",
            "--freq-hz",
            "5",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "q_av_ul_s",
        "q_out_peak_ul_s",
        "q_out_min_ul_s",
        "stroke_nl",
        "a_per_s",
        "edge_up_ms",
        "edge_dn_ms",
    ] {
        assert!(
            v[key].as_f64().is_some_and(f64::is_finite),
            "{key}: {}",
            v[key]
        );
    }
    assert_eq!(v["lambdas"].as_array().unwrap().len(), 4);
    assert_eq!(v["settings"]["pump"], "III");
    assert_eq!(v["settings"]["p0_kpa"], 50.0);
    assert!(v["q_out_peak_ul_s"].as_f64().unwrap() > v["q_av_ul_s"].as_f64().unwrap());
    assert!(
        v["q_out_min_ul_s"].as_f64().unwrap() < 0.0,
        "backflow at the outlet"
    );
    // The edges follow from A alone: Δt_up(ζ0 = ½) = (7/A) F(u0).
    let a = v["a_per_s"].as_f64().unwrap();
    let u0 = (1.0 - 0.5f64.powf(2.0 / 7.0)).sqrt();
    let f = u0 - 2.0 / 3.0 * u0.powi(3) + 0.2 * u0.powi(5);
    assert!((v["edge_up_ms"].as_f64().unwrap() - 7.0 / a * f * 1e3).abs() < 1e-9);
}

#[test]
fn options_change_the_result_as_documented() {
    let q = |extra: &[&str]| {
        let mut args = vec![
            "model",
            "--pump",
            "III",
            "--p0-kpa",
            "50",
            "--freq-hz",
            "5",
            "--cycles",
            "2",
            "--json",
        ];
        args.extend_from_slice(extra);
        let out = bin().args(&args).output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["q_av_ul_s"].as_f64().unwrap()
    };
    let base = q(&[]);
    assert!(q(&["--ln", "paper"]) > 1.05 * base);
    assert!(q(&["--flow-area", "surface"]) > base);
    assert!(q(&["--viscous-poisson"]) < base);
    assert!(q(&["--eta-kpa-s", "0"]) != base);
}

#[test]
fn csv_and_plot_are_written() {
    let csv = temp("wave.csv");
    let svg = temp("wave.svg");
    let out = bin()
        .args([
            "model",
            "--pump",
            "I",
            "--cycles",
            "1",
            "--csv",
            csv.to_str().unwrap(),
            "--plot",
            svg.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next().unwrap(), "t_s,p_v1_pa,p_c_pa,p_v2_pa,q_v1_ul_s,q_c_ul_s,q_v2_ul_s,q_in_ul_s,q_out_ul_s,q_trapped_ul_s");
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    // One cycle at 3 Hz = 2 s at 1 ms, both ends included.
    assert_eq!(rows.len(), 2001);
    assert!(
        rows.iter()
            .all(|r| r.len() == 10 && r[1] <= 0.0 && r[3] <= 0.0),
        "valves see only p ≤ 0"
    );
    assert!(std::fs::metadata(&svg).unwrap().len() > 1000);
    let summary = String::from_utf8_lossy(&out.stdout);
    assert!(summary.contains("Q_av"), "{summary}");
}

#[test]
fn sweep_prints_a_table_and_writes_csv() {
    let csv = temp("sweep.csv");
    let out = bin()
        .args([
            "model",
            "--sweep",
            "freq-hz=1:3:1",
            "--p0-kpa",
            "10,20",
            "--cycles",
            "1",
            "--csv",
            csv.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<&str> = text.lines().collect();
    assert_eq!(
        rows[0],
        "p0_kpa,freq_hz,q_av_ul_s,q_out_peak_ul_s,q_out_min_ul_s,stroke_nl"
    );
    assert_eq!(rows.len(), 7);
    let q: Vec<f64> = rows[1..]
        .iter()
        .map(|r| r.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    // Below contact Q_av ∝ p0: the 20 kPa rows are twice the 10 kPa rows.
    for i in 0..3 {
        assert!((q[i + 3] / q[i] - 2.0).abs() < 1e-6, "{q:?}");
    }
}

#[test]
fn bad_values_are_refused_naming_the_field() {
    let out = bin().args(["model", "--freq-hz", "0"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("freq_hz = 0 is out of range"), "{err}");
    let out = bin().args(["model", "--nu", "0.5"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr)
        .contains("material.poisson_ratio = 0.5 is out of range; allowed [0, 0.5)"));
    let cfg = temp("bad.toml");
    std::fs::write(&cfg, "[chamber]\nradius_mm = -2\n").unwrap();
    let out = bin()
        .args(["model", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("chamber.radius_mm = -2 is out of range"));
    let out = bin()
        .args([
            "model",
            "--plot",
            temp("x.pdf").to_str().unwrap(),
            "--cycles",
            "1",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn config_file_sets_geometry_and_sequence() {
    let cfg = temp("custom.toml");
    std::fs::write(&cfg, "pump = \"II\"\np0_kpa = 20\nfreq_hz = 2\n[chamber]\nthickness_um = 440\n[model]\nmodes = 6\n").unwrap();
    let out = bin()
        .args([
            "model",
            "--config",
            cfg.to_str().unwrap(),
            "--json",
            "--cycles",
            "1",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["settings"]["p0_kpa"], 20.0);
    assert!((v["settings"]["radius_mm"][0].as_f64().unwrap() - 1.0).abs() < 1e-12);
    assert!((v["settings"]["thickness_um"][1].as_f64().unwrap() - 440.0).abs() < 1e-9);
    assert_eq!(v["lambdas"].as_array().unwrap().len(), 6);
}

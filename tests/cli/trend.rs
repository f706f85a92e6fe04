//! Drift over hours (issue 13, item 4): the per-cycle topic `/cycle/qav` of a simulated
//! virtual-clock run agrees with the run's summary, `replay` recomputes it, `plot --trend`
//! draws it (PNG and SVG), and a sensor drift shows as a slope of the residual.

use pumpbench_analysis::{
    fit::simulated::{simulate_recording, SimSpec},
    trend::{replay_cycles, residual_slope_ul_s_per_s},
};
use pumpbench_model::pump::{Preset, Pump};
use pumpbench_record::{CycleQav, Recording};
use std::path::{Path, PathBuf};

use crate::harness::{bin, SimRun};

fn temp(name: &str) -> PathBuf {
    crate::harness::temp_in("cli-trend", name)
}

fn ok(o: &std::process::Output) {
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn cycles_of(path: &Path) -> Vec<CycleQav> {
    Recording::open(path)
        .unwrap()
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| m.topic == "/cycle/qav")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect()
}

#[test]
fn the_per_cycle_topic_agrees_with_the_summary_and_is_plotted() {
    let rec = temp("run.mcap");
    let o = SimRun::new()
        .pump("III")
        .p0_kpa(40)
        .freq_hz(5)
        .seed(5)
        .duration("0.02h")
        .quiet()
        .json()
        .overwrite()
        .output(&rec)
        .run();
    ok(&o);
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // 0.02 h = 72 s of run time after the warm-up edge (so the time axis is in s).
    assert!(summary["duration_s"].as_f64().unwrap() > 70.0, "{summary}");
    let cycles = cycles_of(&rec);
    let completed = summary["cycles"].as_u64().unwrap();
    // Every completed cycle but the first (not steady, first_steady_cycle = 1) is written.
    assert_eq!(cycles.len() as u64, completed - 1, "{summary}");
    for w in cycles.windows(2) {
        assert_eq!(w[1].cycle_index, w[0].cycle_index + 1);
        assert!((w[1].t_start_s - w[0].t_end_s).abs() < 1e-9, "contiguous");
    }
    for c in &cycles {
        assert!((c.t_end_s - c.t_start_s - 1.2).abs() < 1e-3, "{c:?}");
        assert_eq!(c.t_s, c.t_end_s);
        assert!(c.samples >= 1190 && c.samples <= 1210, "{c:?}");
        match (c.q_av_measured_ul_s, c.residual_ul_s) {
            (Some(m), Some(r)) => assert!((m - c.q_av_model_ul_s - r).abs() < 1e-12),
            (None, None) => {}
            other => panic!("measured and residual go together: {other:?}"),
        }
    }
    let measured: Vec<f64> = cycles.iter().filter_map(|c| c.q_av_measured_ul_s).collect();
    assert!(
        measured.len() + 5 >= cycles.len(),
        "calibrated within the first seconds: {} of {}",
        measured.len(),
        cycles.len()
    );
    // The mean of the per-cycle measured Q_av against the summary's (which calibrates every
    // cycle with the final Q_av): within 1 % (the early cycles are calibrated with the
    // balance's first estimates, a few % off; seed 5 gives 0.18 %).
    let mean = measured.iter().sum::<f64>() / measured.len() as f64;
    let q_measured = summary["q_av_measured_ul_s"].as_f64().unwrap();
    assert!(
        (mean - q_measured).abs() < 0.01 * q_measured,
        "per-cycle mean {mean} vs summary {q_measured}"
    );
    // The model's: the same volumes over the same whole cycles (equal durations).
    let model = cycles.iter().map(|c| c.q_av_model_ul_s).sum::<f64>() / cycles.len() as f64;
    let q_model = summary["q_av_model_ul_s"].as_f64().unwrap();
    assert!(
        (model - q_model).abs() < 1e-4 * q_model,
        "per-cycle model {model} vs summary {q_model}"
    );
    // The balance's Q_av so far, at the last cycle: near the final one (the readings of the
    // last, unfinished cycle still move the fit a little).
    let last = cycles.last().unwrap().q_av_balance_ul_s.unwrap();
    let q_balance = summary["q_av_balance_ul_s"].as_f64().unwrap();
    assert!(
        (last - q_balance).abs() < 0.01 * q_balance,
        "{last} vs {q_balance}"
    );

    // replay recomputes the topic from the inputs.
    let replayed = temp("replayed.mcap");
    let o = bin()
        .arg("replay")
        .arg(&rec)
        .args(["--overwrite", "--output"])
        .arg(&replayed)
        .output()
        .unwrap();
    ok(&o);
    let again = cycles_of(&replayed);
    assert_eq!(again.len(), cycles.len());
    for (a, b) in again.iter().zip(&cycles) {
        assert_eq!(a.cycle_index, b.cycle_index);
        let close = |x: Option<f64>, y: Option<f64>| match (x, y) {
            (Some(x), Some(y)) => (x - y).abs() <= 1e-9 * y.abs().max(1.0),
            (None, None) => true,
            _ => false,
        };
        assert!(
            close(a.q_av_measured_ul_s, b.q_av_measured_ul_s),
            "{a:?} {b:?}"
        );
        assert!(close(Some(a.q_av_model_ul_s), Some(b.q_av_model_ul_s)));
        assert!(close(a.q_av_balance_ul_s, b.q_av_balance_ul_s));
    }

    // plot --trend, PNG and SVG, with units on the axes.
    for (name, window) in [("trend.png", "60"), ("trend.svg", "20")] {
        let out = temp(name);
        let o = bin()
            .args(["plot", "--trend"])
            .arg(&rec)
            .args(["--window-s", window, "--overwrite", "--output"])
            .arg(&out)
            .output()
            .unwrap();
        ok(&o);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(&format!("{} cycles", cycles.len())), "{err}");
        // 72 s of cycles support no trend per hour: none is printed or drawn.
        assert!(
            err.contains("residual trend not given") && !err.contains("per h"),
            "{err}"
        );
        let bytes = std::fs::read(&out).unwrap();
        assert!(bytes.len() > 10_000, "{name}: {} bytes", bytes.len());
        if name.ends_with(".svg") {
            let text = String::from_utf8_lossy(&bytes);
            for label in [
                "run time (s)",
                "Q_av (µL/s)",
                "residual (µL/s)",
                "balance slope, last 20 s",
            ] {
                assert!(text.contains(label), "{label} in the SVG");
            }
            assert!(!text.contains("per h"), "a trend drawn from 72 s");
            assert!(
                !text.contains(">-0<") && !text.contains(">-0.0<"),
                "a -0 tick"
            );
            // The title names the file, not its path.
            assert!(text.contains("run.mcap: Q_av per cycle"));
            assert!(
                !text.contains(&*rec.to_string_lossy()),
                "the whole path in the SVG"
            );
        } else {
            assert_eq!(&bytes[..4], b"\x89PNG");
        }
    }
    // Flags out of range, and an existing output without --overwrite, are refused.
    let o = bin()
        .args(["plot", "--trend"])
        .arg(&rec)
        .args(["--window-s", "0.5", "--overwrite", "--output"])
        .arg(temp("bad.png"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--window-s"));
    let o = bin()
        .args(["plot", "--trend"])
        .arg(&rec)
        .arg("--output")
        .arg(temp("trend.png"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    for f in ["run.mcap", "replayed.mcap", "trend.png", "trend.svg"] {
        let _ = std::fs::remove_file(temp(f));
    }
}

/// `src` without its `/cycle/qav` messages (as a recording made before the topic existed),
/// rewritten by the `mcap` crate's writer, into `dst`.
fn without_cycle_topic(src: &Path, dst: &Path) {
    let bytes = std::fs::read(src).unwrap();
    let meta = Recording::open(src).unwrap().metadata().unwrap();
    let mut w = mcap::WriteOptions::new()
        .create(std::io::Cursor::new(Vec::new()))
        .unwrap();
    for (name, m) in &meta {
        w.write_metadata(&mcap::records::Metadata {
            name: name.clone(),
            metadata: m.clone(),
        })
        .unwrap();
    }
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic != "/cycle/qav" {
            w.write(&m).unwrap();
        }
    }
    w.finish().unwrap();
    std::fs::write(dst, w.into_inner().into_inner()).unwrap();
}

#[test]
fn a_recording_without_the_topic_is_replayed_for_the_trend() {
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/pump3-50kpa-5hz.mcap");
    let rec = temp("without-cycle-topic.mcap");
    without_cycle_topic(&committed, &rec);
    assert!(!cycles_of(&committed).is_empty());
    assert!(cycles_of(&rec).is_empty(), "the copy has no /cycle/qav");
    let out = temp("old.svg");
    let o = bin()
        .args(["plot", "--trend"])
        .arg(&rec)
        .args(["--overwrite", "--output"])
        .arg(&out)
        .output()
        .unwrap();
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("(recomputed"), "{err}");
    // As many cycles as a replay writes.
    let replayed = temp("old-replayed.mcap");
    ok(&bin()
        .arg("replay")
        .arg(&rec)
        .args(["--overwrite", "--output"])
        .arg(&replayed)
        .output()
        .unwrap());
    let n = cycles_of(&replayed).len();
    assert!(n >= 5, "{n}");
    assert!(err.contains(&format!("{n} cycles")), "{err}");
    for f in [out, replayed, rec] {
        let _ = std::fs::remove_file(f);
    }
}

/// The residual's least-squares slope (µL/s per s) of a simulated recording with a drift
/// of `drift_v_per_s` on sensor A (ADC channel 0).
fn residual_slope(drift_v_per_s: f64) -> f64 {
    let pump = Pump::preset(Preset::III);
    let mut spec = SimSpec::new(pump.clone(), pump, 40e3, 5.0, 40.0, 11);
    spec.drift_v_per_s[0] = drift_v_per_s;
    let sim = simulate_recording(&spec).unwrap();
    let cycles = replay_cycles(&sim.cfg, &sim.inputs).unwrap();
    assert!(cycles.len() >= 25, "{}", cycles.len());
    residual_slope_ul_s_per_s(&cycles).unwrap()
}

#[test]
fn a_sensor_drift_shows_as_a_slope_of_the_residual() {
    // 1 mV/s on sensor A: about 70 Pa of ΔP offset after 40 s (0.58 mV/Pa).
    let none = residual_slope(0.0);
    let up = residual_slope(1e-3);
    let down = residual_slope(-1e-3);
    // The drift's own slope: the difference from the run without it (the same noise; the
    // drift-free run has a small slope of its own while the balance's Q_av settles). Not
    // linear in the drift: the calibration divides by the mean ΔP, which the drift moves.
    let (du, dd) = (up - none, down - none);
    let all = format!("slopes µL/s per s: none {none:e}, up {up:e}, down {down:e}");
    assert!(
        du > 0.0 && dd < 0.0,
        "a rising ΔP offset raises the measured Q_av against the model: {all}"
    );
    assert!(
        du.abs().min(dd.abs()) > 5.0 * none.abs(),
        "the drift's slope stands out of the drift-free run's: {all}"
    );
}

//! Experiment plans (issue 21): `run --plan PLAN.toml` on the simulated unit and the
//! virtual clock. The issue's grid (3 p0 × 5 f) as written runs into one recording with a
//! `/plan/segment` and a `/plan/result` per segment, the summary's `segments` table says
//! every segment completed, `replay` recomputes every segment's result, and a plan that
//! cannot run is refused before anything is opened (exit 2, naming the segment).

use pumpbench_record::{PlanResult, PlanSegment, Recording};
use std::path::{Path, PathBuf};

use crate::harness::bin;

fn temp(name: &str) -> PathBuf {
    crate::harness::temp_in("cli-plan", name)
}

/// The issue's example, exactly as written.
const GRID: &str = r#"pump = "III"
[grid]                # every p0 with every f, p0 outermost
p0_kpa = [20, 30, 40]
f_hz = [1, 2, 3, 5, 8]
cycles = 8            # per segment, after its settle cycles
settle_cycles = 2     # left out of the segment's averages
"#;

fn topic<T: serde::de::DeserializeOwned>(path: &Path, name: &str) -> Vec<T> {
    Recording::open(path)
        .unwrap()
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| m.topic == name)
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect()
}

fn json_of(o: &std::process::Output) -> serde_json::Value {
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
    let out = String::from_utf8_lossy(&o.stdout);
    serde_json::from_str(out.lines().last().unwrap_or("")).unwrap()
}

fn rows(summary: &serde_json::Value) -> Vec<PlanResult> {
    serde_json::from_value(summary["segments"].clone()).unwrap()
}

#[test]
fn the_issue_s_grid_runs_into_one_recording_and_replay_recomputes_every_segment() {
    let plan = temp("grid.toml");
    std::fs::write(&plan, GRID).unwrap();
    let rec = temp("grid.mcap");
    let run = bin()
        .args(["run", "--sim", "--sim-clock", "virtual", "--seed", "3"])
        .arg("--plan")
        .arg(&plan)
        .arg("--output")
        .arg(&rec)
        .args(["--overwrite", "--quiet", "--json"])
        .output()
        .unwrap();
    let summary = json_of(&run);
    assert_eq!(summary["segments_planned"], 15);
    let results = rows(&summary);
    assert_eq!(results.len(), 15);
    // p0 outermost, then f, each segment complete, back to back on one time axis.
    let fs = [1.0, 2.0, 3.0, 5.0, 8.0];
    for (k, r) in results.iter().enumerate() {
        assert_eq!(r.index as usize, k);
        assert_eq!(r.p0_kpa, [20.0, 30.0, 40.0][k / 5], "{r:?}");
        assert_eq!(r.f_hz, fs[k % 5], "{r:?}");
        assert!(
            r.completed && r.cycles == 8 && r.cycles_planned == 8,
            "{r:?}"
        );
        let cycle_s = 6.0 / r.f_hz;
        assert!(
            (r.steady_from_s - (r.t_start_s + 3.0 * cycle_s)).abs() < 1e-9,
            "{r:?}"
        );
        assert!(r.t_end_s >= r.steady_from_s + 8.0 * cycle_s - 0.05, "{r:?}");
        if k > 0 {
            assert!(results[k - 1].t_end_s <= r.t_start_s, "{r:?}");
        }
    }
    // The balance's Q_av over each segment's steady part, against the live model (the
    // simulated truth is the nominal pump): its standard error covers the difference
    // (at 2 standard errors, for nearly every segment), and Q_av rises with f at each p0
    // as in the paper.
    let covered = results
        .iter()
        .filter(|r| {
            let (b, e, m) = (
                r.q_av_balance_ul_s.unwrap(),
                r.q_av_balance_stderr_ul_s.unwrap(),
                r.q_av_model_ul_s.unwrap(),
            );
            (b - m).abs() <= 2.0 * e + 0.01 * m
        })
        .count();
    assert!(
        covered >= 13,
        "{covered} of 15 within 2 standard errors: {results:#?}"
    );
    for p in 0..3 {
        let q: Vec<f64> = results[5 * p..5 * p + 5]
            .iter()
            .map(|r| r.q_av_balance_ul_s.unwrap())
            .collect();
        assert!(q.windows(2).all(|w| w[1] > w[0]), "p0 #{p}: {q:?}");
    }
    // One recording: a /plan/segment and a /plan/result per segment, one zero reading.
    let segs: Vec<PlanSegment> = topic(&rec, "/plan/segment");
    let recorded: Vec<PlanResult> = topic(&rec, "/plan/result");
    assert_eq!(segs.len(), 15);
    assert_eq!(recorded, results);
    for (s, r) in segs.iter().zip(&results) {
        assert_eq!(
            (s.index, s.count, s.cycles, s.settle_cycles),
            (r.index, 15, 8, 2)
        );
        assert_eq!(s.t_start_s, r.t_start_s);
        assert!(s.t_end_s >= r.t_end_s - 0.01, "{s:?} {r:?}");
    }
    let logs: Vec<serde_json::Value> = topic(&rec, "/log");
    let zero = logs
        .iter()
        .filter(|l| {
            l["message"]
                .as_str()
                .is_some_and(|m| m.starts_with("zero reading:"))
        })
        .count();
    assert_eq!(zero, 1, "one zero reading for the whole plan");
    // replay recomputes every segment's result from the recorded inputs.
    let replay = bin()
        .arg("replay")
        .arg(&rec)
        .args(["--json"])
        .output()
        .unwrap();
    let again = rows(&json_of(&replay));
    assert_eq!(again.len(), 15);
    for (a, b) in again.iter().zip(&results) {
        assert_eq!(a.cycles, b.cycles);
        for (x, y) in [
            (a.q_av_balance_ul_s, b.q_av_balance_ul_s),
            (a.q_av_measured_ul_s, b.q_av_measured_ul_s),
            (a.q_av_model_ul_s, b.q_av_model_ul_s),
            (a.q_rms_diff_ul_s, b.q_rms_diff_ul_s),
        ] {
            let (x, y) = (x.unwrap(), y.unwrap());
            assert!((x - y).abs() <= 1e-9 * y.abs().max(1.0), "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn shuffled_segments_with_lists_run_in_the_seed_s_order() {
    let plan = temp("shuffled.toml");
    std::fs::write(
        &plan,
        "order = \"shuffled\"\nseed = 4\n[[segment]]\np0_kpa = 30\nf_hz = [2, 4, 6]\ncycles = 3\n[[segment]]\np0_kpa = 25\nf_hz = 5\nduration_s = 10\nsteps = [[1, 1, 0], [0, 1, 1], [1, 0, 1], [1, 1, 1]]\n",
    )
    .unwrap();
    let rec = temp("shuffled.mcap");
    let o = bin()
        .args(["run", "--sim", "--sim-clock", "virtual", "--plan"])
        .arg(&plan)
        .arg("--output")
        .arg(&rec)
        .args(["--overwrite", "--quiet", "--json"])
        .output()
        .unwrap();
    let results = rows(&json_of(&o));
    assert_eq!(results.len(), 4);
    let mut seen: Vec<(u64, u64)> = results
        .iter()
        .map(|r| (r.p0_kpa as u64, r.f_hz as u64))
        .collect();
    assert_ne!(
        seen,
        vec![(30, 2), (30, 4), (30, 6), (25, 5)],
        "not shuffled"
    );
    seen.sort_unstable();
    assert_eq!(seen, vec![(25, 5), (30, 2), (30, 4), (30, 6)]);
    let segs: Vec<PlanSegment> = topic(&rec, "/plan/segment");
    let own = segs.iter().find(|s| s.p0_kpa == 25.0).unwrap();
    assert_eq!(own.steps, 4);
    // 10 s at a 0.8 s cycle: 12 whole cycles, less the warm-up period and one settle cycle.
    assert_eq!(own.cycles, 10);
    assert!(results.iter().all(|r| r.completed), "{results:#?}");
}

#[test]
fn a_plan_that_cannot_run_is_refused_before_anything_is_opened() {
    let cases: [(&str, &[&str], &[&str]); 6] = [
        (
            "[grid]\np0_kpa = [20, 90]\nf_hz = 2\n",
            &[],
            &["segment 1", "p0 = 90 kPa", "--pressure-limit-kpa 80"],
        ),
        (
            "[grid]\np0_kpa = 30\nf_hz = [2, 400]\n",
            &[],
            &["segment 1", "f = 400 Hz", "samples per step"],
        ),
        (
            "[grid]\np0_kpa = 30\nf_hz = 2\nspeed = 3\n",
            &[],
            &["unknown field `speed`"],
        ),
        (
            "[[segment]]\nf_hz = 2\n[[segment]]\nf_hz = 2\ncycles = 0\n",
            &[],
            &["segment[1].cycles", "[1, "],
        ),
        (
            "[grid]\nf_hz = 2\n",
            &["--duration", "30"],
            &["--duration does not go with --plan"],
        ),
        (
            "[grid]\nf_hz = 2\nduration_s = 3\n",
            &[],
            &["duration_s leaves no whole cycle"],
        ),
    ];
    for (i, (text, extra, wanted)) in cases.iter().enumerate() {
        let plan = temp(&format!("bad-{i}.toml"));
        std::fs::write(&plan, text).unwrap();
        let rec = temp(&format!("bad-{i}.mcap"));
        let _ = std::fs::remove_file(&rec);
        let o = bin()
            .args([
                "run",
                "--sim",
                "--sim-clock",
                "virtual",
                "--quiet",
                "--plan",
            ])
            .arg(&plan)
            .arg("--output")
            .arg(&rec)
            .args(*extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "case {i}: {err}");
        for w in *wanted {
            assert!(err.contains(w), "case {i}: `{w}` not in: {err}");
        }
        assert!(!rec.exists(), "case {i}: {} was created", rec.display());
    }
}

/// The setpoint's bound (issue 21, item 4): 0.5 µL/s at p0 = 30 kPa on the simulated unit
/// whose true pump is 20 % stiffer than the nominal model (E = 912 kPa for 760). The
/// feed-forward f from the model gives too little (by 13 %); the first trim brings the
/// balance's Q_av within a few per cent (the pump's slope is smaller than the model's), the
/// second within ±2 % (at most 80 whole cycles from the start), and it stays there, with f
/// within 5 samples per step, each step within ±25 %, and p0 never above the pressure
/// limit.
#[test]
fn the_setpoint_holds_two_percent_with_a_stiffer_pump_than_the_model() {
    let rec = temp("setpoint.mcap");
    let o = bin()
        .args([
            "run",
            "--sim",
            "--sim-clock",
            "virtual",
            "--pump",
            "III",
            "--p0-kpa",
            "30",
            "--target-q-ul-s",
            "0.5",
            "--duration",
            "150",
            "--e-kpa",
            "912",
            "--seed",
            "9",
        ])
        .arg("--output")
        .arg(&rec)
        .args(["--overwrite", "--quiet", "--json"])
        .output()
        .unwrap();
    let summary = json_of(&o);
    let states: Vec<pumpbench_record::SetpointState> = topic(&rec, "/setpoint");
    assert!(states.len() >= 4, "{states:#?}");
    let frac: Vec<f64> = states.iter().map(|s| s.error_fraction.unwrap()).collect();
    // The model alone misses by more than the bound: the trim is what holds it.
    assert!(frac[0] > 0.05, "{frac:?}");
    assert!(frac[1].abs() <= 0.05, "{frac:?}");
    assert!(frac[2..].iter().all(|e| e.abs() <= 0.02), "{frac:?}");
    let cycles = summary["setpoint_settled_cycles"].as_u64().unwrap();
    assert!(cycles <= 80, "{cycles}");
    assert!(summary["setpoint_error_fraction"].as_f64().unwrap().abs() <= 0.02);
    for s in &states {
        assert!(
            s.next_f_hz > 0.5 - 1e-9 && s.next_f_hz <= 1000.0 / 5.0,
            "{s:?}"
        );
        assert!(
            (s.next_f_hz - s.f_hz).abs() <= 0.25 * s.f_hz + 1e-9,
            "{s:?}"
        );
        // The balance's own error bar is well inside the bound.
        assert!(
            s.q_av_stderr_ul_s.unwrap() < 0.01 * s.target_q_ul_s,
            "{s:?}"
        );
    }
    let faults: Vec<serde_json::Value> = topic(&rec, "/unit/fault");
    assert!(faults.is_empty(), "{faults:?}");
    let segs: Vec<PlanSegment> = topic(&rec, "/plan/segment");
    assert!(segs
        .iter()
        .all(|s| s.p0_kpa <= 80.0 && s.target_q_ul_s == Some(0.5)));
    // A setpoint the pump cannot give is refused, saying what it can.
    let o = bin()
        .args([
            "run",
            "--sim",
            "--sim-clock",
            "virtual",
            "--pump",
            "III",
            "--p0-kpa",
            "30",
            "--target-q-ul-s",
            "5",
            "--duration",
            "60",
            "--quiet",
        ])
        .arg("--output")
        .arg(temp("unreachable.mcap"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("cannot be reached") && err.contains("up to"),
        "{err}"
    );
}

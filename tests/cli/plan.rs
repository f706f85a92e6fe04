//! Experiment plans (issue 21): `run --plan PLAN.toml` on the simulated unit and the
//! virtual clock. The issue's grid (3 p0 × 5 f) as written runs into one recording with a
//! `/plan/segment` and a `/plan/result` per segment, the summary's `segments` table says
//! every segment completed, `replay` recomputes every segment's result, and a plan that
//! cannot run is refused before anything is opened (exit 2, naming the segment).

use pumpbench_record::{PlanResult, PlanSegment, Recording};
use std::path::{Path, PathBuf};

use crate::harness::{bin, SimRun};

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

/// A plan's run on the simulated unit, into `rec`, with the summary as JSON.
fn plan_run(plan: &Path, rec: &Path) -> SimRun {
    SimRun::new()
        .plan(plan)
        .output(rec)
        .overwrite()
        .quiet()
        .json()
}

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
    let run = plan_run(&plan, &rec).seed(3).run();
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
            r.completed && r.cycles == 8 && r.cycles_planned == 8 && r.status.name() == "completed",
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
    let o = plan_run(&plan, &rec).run();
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
        let o = SimRun::new()
            .quiet()
            .plan(&plan)
            .output(&rec)
            .args(*extra)
            .run();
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
    let o = SimRun::new()
        .pump("III")
        .p0_kpa(30)
        .target_q_ul_s(0.5)
        .duration(150)
        .e_kpa(912)
        .seed(9)
        .output(&rec)
        .overwrite()
        .quiet()
        .json()
        .run();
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
    let o = SimRun::new()
        .pump("III")
        .p0_kpa(30)
        .target_q_ul_s(5)
        .duration(60)
        .quiet()
        .output(temp("unreachable.mcap"))
        .run();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("cannot be reached") && err.contains("up to"),
        "{err}"
    );
}

/// Statuses of the summary's rows, in order.
fn statuses(rows: &[PlanResult]) -> Vec<&'static str> {
    rows.iter().map(|r| r.status.name()).collect()
}

/// What an interrupted plan must leave: the recording finished and readable, the
/// `/plan/result` of every segment that started (the last one interrupted, with fewer
/// cycles than planned), the summary's table with a row for every segment, and `replay`
/// recomputing the same rows from the recorded inputs.
fn check_interrupted_plan(rec: &Path, summary: &serde_json::Value, interrupted: usize) {
    let results = rows(summary);
    assert_eq!(summary["segments_planned"], 3);
    assert_eq!(results.len(), 3, "{results:#?}");
    let mut wanted = vec!["completed"; interrupted];
    wanted.push("interrupted");
    wanted.resize(3, "not_started");
    assert_eq!(statuses(&results), wanted, "{results:#?}");
    let cut = &results[interrupted];
    assert!(
        !cut.completed && cut.cycles < u64::from(cut.cycles_planned),
        "{cut:?}"
    );
    for r in &results[interrupted + 1..] {
        assert!(
            r.t_start_s.is_nan() && r.cycles == 0 && r.q_av_balance_ul_s.is_none(),
            "{r:?}"
        );
    }
    // The file is finished (its summary section is there) and holds what started.
    let recording = Recording::open(rec).expect("a readable recording");
    assert!(recording.summary().is_ok(), "the recording is finished");
    let segs: Vec<PlanSegment> = topic(rec, "/plan/segment");
    let recorded: Vec<PlanResult> = topic(rec, "/plan/result");
    assert_eq!(segs.len(), interrupted + 1, "{segs:#?}");
    assert_eq!(recorded, results[..=interrupted], "{recorded:#?}");
    // replay: the same rows, the same statuses.
    let replay = bin().arg("replay").arg(rec).arg("--json").output().unwrap();
    let again = rows(&json_of(&replay));
    assert_eq!(statuses(&again), statuses(&results), "{again:#?}");
    for (a, b) in again.iter().zip(&results) {
        assert_eq!((a.cycles, a.completed), (b.cycles, b.completed), "{a:?}");
        for (x, y) in [
            (a.q_av_balance_ul_s, b.q_av_balance_ul_s),
            (a.q_av_measured_ul_s, b.q_av_measured_ul_s),
            (a.q_av_model_ul_s, b.q_av_model_ul_s),
        ] {
            match (x, y) {
                (Some(x), Some(y)) => {
                    assert!((x - y).abs() <= 1e-9 * y.abs().max(1.0), "{a:?} vs {b:?}")
                }
                (x, y) => assert_eq!(x, y, "{a:?} vs {b:?}"),
            }
        }
    }
}

/// A plan interrupted by SIGINT in the middle of its second segment (a long one, on the
/// virtual clock) ends as a run does: exit 130, the file finished, and the summary says
/// which segments completed.
#[test]
fn a_plan_interrupted_by_sigint_says_which_segments_completed() {
    use std::io::{BufRead, BufReader};
    let plan = temp("sigint.toml");
    std::fs::write(
        &plan,
        "[[segment]]\np0_kpa = 30\nf_hz = 3\ncycles = 4\n[[segment]]\np0_kpa = 30\nf_hz = 2\nduration_s = 3000\n[[segment]]\np0_kpa = 40\nf_hz = 3\ncycles = 4\n",
    )
    .unwrap();
    let rec = temp("sigint.mcap");
    let mut child = SimRun::new()
        .plan(&plan)
        .output(&rec)
        .overwrite()
        .json()
        .command()
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    // Until the second segment runs (its warm-up edge taken): the signal then falls in
    // its 3000 s of virtual time, whatever the machine's speed.
    let mut seen = String::new();
    let mut second = false;
    loop {
        let mut line = String::new();
        if err.read_line(&mut line).unwrap() == 0 {
            let _ = child.kill();
            panic!("the run ended before its second segment ran: {seen}");
        }
        seen.push_str(&line);
        if line.starts_with("plan segment 2 of 3") {
            second = true;
        } else if second && line.trim() == "running" {
            break;
        }
    }
    assert!(std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap()
        .success());
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut err, &mut rest).unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130), "{seen}{rest}");
    let text = String::from_utf8_lossy(&out.stdout);
    let summary: serde_json::Value =
        serde_json::from_str(text.lines().last().unwrap_or("")).expect("the summary");
    check_interrupted_plan(&rec, &summary, 1);
    // The readable summary says it too.
    let o = bin().arg("replay").arg(&rec).output().unwrap();
    let readable = String::from_utf8_lossy(&o.stdout);
    assert!(
        readable.contains("1 of 3 completed (2 started")
            && readable.contains("interrupted")
            && readable.contains("not_started"),
        "{readable}"
    );
}

/// A plan whose simulated unit falls silent in its second segment (the unit's link
/// unplugged, `--sim-unplug-after-s`): the run ends as a run on a lost link does (exit 1,
/// the file finished), with the segments' statuses.
#[test]
fn a_plan_whose_link_dies_says_which_segments_completed() {
    let plan = temp("unplug.toml");
    // 18.25 s, then 30 s from about 19 s: the unit's clock at 25 s is in the second.
    std::fs::write(
        &plan,
        "[[segment]]\np0_kpa = 30\nf_hz = 2\ncycles = 4\n[[segment]]\np0_kpa = 30\nf_hz = 3\nduration_s = 30\n[[segment]]\np0_kpa = 40\nf_hz = 3\ncycles = 4\n",
    )
    .unwrap();
    let rec = temp("unplug.mcap");
    let o = plan_run(&plan, &rec)
        .args(["--sim-unplug-after-s", "25"])
        .run();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("link lost") && err.contains("valid up to here"),
        "{err}"
    );
    let text = String::from_utf8_lossy(&o.stdout);
    let summary: serde_json::Value =
        serde_json::from_str(text.lines().last().unwrap_or("")).expect("the summary");
    check_interrupted_plan(&rec, &summary, 1);
}

/// A setpoint run's trim segments after the first are added as it runs (they are not in
/// the recorded configuration): `fit` still takes every one as a dataset of the joint fit,
/// and `plot --qav` draws a point for each, at its own f.
#[test]
fn fit_and_plot_see_every_trim_segment_of_a_setpoint_run() {
    let rec = temp("setpoint-fit.mcap");
    let o = SimRun::new()
        .pump("III")
        .p0_kpa(30)
        .target_q_ul_s(0.5)
        .duration(100)
        .e_kpa(912)
        .output(&rec)
        .overwrite()
        .quiet()
        .json()
        .run();
    let summary = json_of(&o);
    let segs: Vec<PlanSegment> = topic(&rec, "/plan/segment");
    assert!(segs.len() >= 3, "{segs:#?}");
    assert_eq!(rows(&summary).len(), segs.len());
    let fs: Vec<f64> = segs.iter().map(|s| s.f_hz).collect();
    assert!(fs.windows(2).any(|w| w[0] != w[1]), "trimmed: {fs:?}");
    let fit = bin()
        .arg("fit")
        .arg(&rec)
        .args(["--params", "e_kpa", "--json"])
        .output()
        .unwrap();
    let report = json_of(&fit);
    let files: Vec<String> = report["recordings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["file"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(files.len(), segs.len(), "{files:?}");
    for (k, f) in files.iter().enumerate() {
        assert!(f.ends_with(&format!("segment {k}")), "{files:?}");
    }
    // One E for every segment: the stiffer truth (912 kPa for the nominal 760).
    let e = report["params"][0]["fitted"].as_f64().unwrap();
    assert!((e / 912.0 - 1.0).abs() < 0.1, "E = {e} kPa");
    let svg = temp("setpoint-qav.svg");
    let plot = bin()
        .args(["plot", "--qav"])
        .arg(&rec)
        .arg("--output")
        .arg(&svg)
        .arg("--overwrite")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&plot.stderr);
    assert!(plot.status.success(), "{err}");
    assert!(
        err.contains(&format!("{} points →", segs.len())) && !err.contains("left out"),
        "{err}"
    );
}

/// `rezero = true`: a zero reading before every segment after the first, said on `/log`
/// with its samples (`--zero-s` of them after the settle time), the segments as without
/// it, and `replay --output` recomputing the same zero readings.
#[test]
fn rezero_takes_a_zero_reading_before_each_later_segment_and_replays_it() {
    let plan = temp("rezero.toml");
    std::fs::write(
        &plan,
        "rezero = true\n[[segment]]\np0_kpa = 30\nf_hz = [3, 5]\ncycles = 4\n[[segment]]\np0_kpa = 40\nf_hz = 5\ncycles = 4\nrezero = false\n",
    )
    .unwrap();
    let rec = temp("rezero.mcap");
    let o = plan_run(&plan, &rec).args(["--zero-s", "0.4"]).run();
    let results = rows(&json_of(&o));
    assert_eq!(statuses(&results), ["completed"; 3], "{results:#?}");
    let zero_lines = |path: &Path| -> Vec<String> {
        topic::<serde_json::Value>(path, "/log")
            .iter()
            .filter_map(|l| l["message"].as_str().map(str::to_string))
            .filter(|m| m.starts_with("zero reading:") || m.starts_with("zero reading before"))
            .collect()
    };
    let lines = zero_lines(&rec);
    // The run's own, then segment 1's; segment 2's table says rezero = false.
    assert_eq!(lines.len(), 2, "{lines:?}");
    assert!(lines[0].starts_with("zero reading: applied"), "{lines:?}");
    assert!(
        lines[1].starts_with("zero reading before plan segment 1: applied from"),
        "{lines:?}"
    );
    let n: u64 = lines[1]
        .split_whitespace()
        .find_map(|w| w.parse().ok())
        .unwrap();
    assert!((360..=440).contains(&n), "{lines:?}");
    let out = temp("rezero-replayed.mcap");
    let r = bin()
        .arg("replay")
        .arg(&rec)
        .arg("--output")
        .arg(&out)
        .args(["--overwrite", "--json"])
        .output()
        .unwrap();
    let again = rows(&json_of(&r));
    assert_eq!(statuses(&again), statuses(&results));
    assert_eq!(zero_lines(&out), lines);
    for (a, b) in again.iter().zip(&results) {
        let (x, y) = (a.q_av_measured_ul_s.unwrap(), b.q_av_measured_ul_s.unwrap());
        assert!((x - y).abs() <= 1e-9 * y.abs().max(1.0), "{a:?} vs {b:?}");
    }
    // `fit` takes a dataset per segment (each with the offsets its segment ran with).
    let fit = bin()
        .arg("fit")
        .arg(&rec)
        .args(["--params", "e_kpa", "--json"])
        .output()
        .unwrap();
    let report = json_of(&fit);
    assert_eq!(report["recordings"].as_array().map(Vec::len), Some(3));
    // Without --zero-s there is no zero reading to take: refused before anything runs.
    let o = SimRun::new()
        .plan(&plan)
        .args(["--zero-s", "0"])
        .quiet()
        .output(temp("rezero-refused.mcap"))
        .run();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("rezero") && err.contains("--zero-s"), "{err}");
}

/// A plan's setpoint segment (`target_q_ul_s`) is trimmed as `run --target-q-ul-s` is,
/// within its own planned length: its trim segments follow it, before the plan's next
/// segment, each on `/plan/segment` and `/setpoint`; with the pump 20 % stiffer than the
/// model the trims bring the balance's Q_av within ±2 %, and `replay` recomputes them.
#[test]
fn a_setpoint_segment_in_a_plan_is_trimmed_within_its_length() {
    let plan = temp("plan-setpoint.toml");
    std::fs::write(
        &plan,
        "pump = \"III\"\n[[segment]]\np0_kpa = 30\ntarget_q_ul_s = 0.5\nduration_s = 100\n[[segment]]\np0_kpa = 40\nf_hz = 3\ncycles = 4\n",
    )
    .unwrap();
    let rec = temp("plan-setpoint.mcap");
    let o = plan_run(&plan, &rec).e_kpa(912).run();
    let summary = json_of(&o);
    let results = rows(&summary);
    let segs: Vec<PlanSegment> = topic(&rec, "/plan/segment");
    let states: Vec<pumpbench_record::SetpointState> = topic(&rec, "/setpoint");
    assert!(segs.len() >= 4, "{segs:#?}");
    assert_eq!(results.len(), segs.len());
    assert_eq!(
        summary["segments_planned"].as_u64(),
        Some(segs.len() as u64)
    );
    assert!(
        results.iter().all(|r| r.status.name() == "completed"),
        "{results:#?}"
    );
    // The trims first, at p0 = 30 kPa, within the segment's 100 s; the plan's next segment
    // last, as written.
    let (trims, last) = segs.split_at(segs.len() - 1);
    assert!(trims
        .iter()
        .all(|s| s.p0_kpa == 30.0 && s.target_q_ul_s == Some(0.5)));
    let end = results[trims.len() - 1].t_end_s;
    assert!(end - trims[0].t_start_s <= 100.0, "{end} {trims:#?}");
    assert_eq!(
        (last[0].p0_kpa, last[0].f_hz, last[0].target_q_ul_s),
        (40.0, 3.0, None)
    );
    assert_eq!(states.len(), trims.len(), "{states:#?}");
    let frac: Vec<f64> = states.iter().map(|s| s.error_fraction.unwrap()).collect();
    assert!(frac[0] > 0.05, "the model alone misses: {frac:?}");
    assert!(frac.last().unwrap().abs() <= 0.02, "{frac:?}");
    for s in &states {
        assert!(
            (s.next_f_hz - s.f_hz).abs() <= 0.25 * s.f_hz + 1e-9,
            "{s:?}"
        );
    }
    for (s, st) in trims.iter().skip(1).zip(&states) {
        assert!((s.f_hz - st.next_f_hz).abs() < 1e-9, "{s:?} {st:?}");
    }
    let replay = bin()
        .arg("replay")
        .arg(&rec)
        .arg("--json")
        .output()
        .unwrap();
    let again = rows(&json_of(&replay));
    assert_eq!(again.len(), results.len());
    for (a, b) in again.iter().zip(&results) {
        assert_eq!((a.f_hz, a.cycles), (b.f_hz, b.cycles), "{a:?} vs {b:?}");
        let (x, y) = (a.q_av_balance_ul_s.unwrap(), b.q_av_balance_ul_s.unwrap());
        assert!((x - y).abs() <= 1e-9 * y.abs().max(1.0), "{a:?} vs {b:?}");
    }
}

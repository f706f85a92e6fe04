//! Fit speed: a 4-parameter fit with uncertainties (E, η, R_hyd chamber, throttle area) of a
//! simulated 10-minute recording, and a joint fit (E, η) of 8 simulated 2-minute recordings
//! (pump III, p0 30 … 50 kPa, f 3 … 6 Hz). The recordings are made sans-IO with a known
//! truth (±10 % from nominal) before the clock starts.
//!
//! Run with `cargo bench --bench fit` (`-- --quick`: 1 minute and 4 × 30 s; `-- --threads N`:
//! N threads instead of the machine's cores; `-- --only long` or `-- --only joint`: one of
//! the two fits; `-- --method lm`, `nelder-mead` or `both`, the default: the solver, both
//! alternating in the same session; `-- --runs N`: N runs of each, default 3). Prints, per
//! run, wall time, the process's CPU time over the fit (user + system, from /proc/self/stat:
//! the figure that depends least on what else the machine runs), objective evaluations and
//! passes over the recordings (one replay of the host core per recording, then one model run
//! over its trace per evaluation and Jacobian column), passes per second and real-time
//! factor; then the medians per method and the ratio Nelder–Mead ÷ Levenberg–Marquardt of
//! the medians.
#![allow(clippy::disallowed_methods)] // measures wall time

use pumpbench_analysis::fit::{
    default_threads, fit_joint, series,
    simulated::{simulate_recording, SimSpec},
    Dataset, FitParam, Method, Settings,
};
use pumpbench_model::pump::{Preset, Pump};
use std::time::Instant;

fn truth() -> Pump {
    let mut p = Pump::preset(Preset::III);
    p.material.youngs_modulus_pa *= 1.1;
    p.material.viscosity_pa_s *= 0.9;
    p.membranes[1].r_hyd_pa_s_per_m3 *= 1.1;
    p
}

/// CPU time of this process so far (user + system), s; NaN where /proc is not there.
fn cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name (which is in parentheses): utime and stime are the
    // 14th and 15th fields, in clock ticks (100 per second on Linux).
    let Some(rest) = stat.rsplit(')').next() else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (ticks(11) + ticks(12)) / 100.0
}

/// One run's figures: wall s, CPU s, evaluations, passes.
type Figures = (f64, f64, usize, usize);

fn report(
    name: &str,
    recorded_s: f64,
    f: impl FnOnce() -> pumpbench_analysis::fit::FitReport,
) -> Figures {
    let (t0, c0) = (Instant::now(), cpu_s());
    let r = f();
    let wall = t0.elapsed().as_secs_f64();
    let cpu = cpu_s() - c0;
    println!(
        "{name} [{}]: {wall:.2} s wall, {cpu:.2} s CPU, {} evaluations, {} passes ({} replays of the core, {} model runs; {:.1} passes/s, {:.0}× real time over all passes), converged {}, {} cycles",
        r.method,
        r.evaluations,
        r.replays,
        r.recordings.len(),
        r.replays - r.recordings.len(),
        r.replays as f64 / wall,
        r.replays as f64 * recorded_s / wall,
        r.converged,
        r.cycles
    );
    for p in &r.params {
        println!(
            "  {:<28} fitted {:>10.4} ± {:<8.4} 95 % [{:.4}, {:.4}] truth {:?}",
            p.name,
            p.fitted,
            p.stderr.unwrap_or(f64::NAN),
            p.ci95.map_or(f64::NAN, |c| c[0]),
            p.ci95.map_or(f64::NAN, |c| c[1]),
            p.truth
        );
    }
    for w in &r.warnings {
        println!("  warning: {w}");
    }
    (wall, cpu, r.evaluations, r.replays)
}

/// The 1-minute load average (NaN where /proc is not there).
fn load_average() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Runs `fit(method)` `runs` times for each method, alternating, then prints the medians
/// and the ratio of the medians (Nelder–Mead ÷ Levenberg–Marquardt).
fn compare(what: &str, methods: &[Method], runs: usize, mut fit: impl FnMut(Method) -> Figures) {
    let mut got: Vec<Vec<Figures>> = vec![Vec::new(); methods.len()];
    for run in 0..runs {
        for (i, m) in methods.iter().enumerate() {
            println!(
                "run {} of {runs}, load average {:.1}",
                run + 1,
                load_average()
            );
            got[i].push(fit(*m));
        }
    }
    let med: Vec<(f64, f64, f64, f64)> = got
        .iter()
        .map(|g| {
            (
                median(g.iter().map(|f| f.0).collect()),
                median(g.iter().map(|f| f.1).collect()),
                median(g.iter().map(|f| f.2 as f64).collect()),
                median(g.iter().map(|f| f.3 as f64).collect()),
            )
        })
        .collect();
    for (m, (w, c, e, p)) in methods.iter().zip(&med) {
        let range = |k: usize| {
            let v: Vec<f64> = got[methods.iter().position(|x| x == m).unwrap_or(0)]
                .iter()
                .map(|f| if k == 0 { f.0 } else { f.1 })
                .collect();
            (
                v.iter().copied().fold(f64::INFINITY, f64::min),
                v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            )
        };
        let (w0, w1) = range(0);
        let (c0, c1) = range(1);
        println!(
            "{what} [{}], median of {runs}: {w:.2} s wall [{w0:.2}–{w1:.2}], {c:.2} s CPU [{c0:.2}–{c1:.2}], {e:.0} evaluations, {p:.0} passes",
            m.name()
        );
    }
    if let (Some(lm), Some(nm)) = (
        methods
            .iter()
            .position(|m| *m == Method::LevenbergMarquardt),
        methods.iter().position(|m| *m == Method::NelderMead),
    ) {
        println!(
            "{what}: nelder-mead ÷ levenberg-marquardt, ratio of the medians: {:.1}× wall, {:.1}× CPU, {:.1}× evaluations, {:.1}× passes",
            med[nm].0 / med[lm].0,
            med[nm].1 / med[lm].1,
            med[nm].2 / med[lm].2,
            med[nm].3 / med[lm].3
        );
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let threads = value("--threads")
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(default_threads);
    let only = value("--only");
    let run = |which: &str| only.as_deref().is_none_or(|o| o == which);
    let methods: Vec<Method> = match value("--method").as_deref() {
        Some("lm" | "levenberg-marquardt") => vec![Method::LevenbergMarquardt],
        Some("nelder-mead" | "nm") => vec![Method::NelderMead],
        _ => vec![Method::LevenbergMarquardt, Method::NelderMead],
    };
    let runs = value("--runs")
        .and_then(|v| v.parse().ok())
        .unwrap_or(3usize)
        .max(1);
    println!("threads: {threads}, runs: {runs}");

    if run("long") {
        long_fit(quick, threads, &methods, runs);
    }
    if run("joint") {
        joint_fit(quick, threads, &methods, runs);
    }
}

/// The bench's settings for `method`: 600 evaluations at most.
fn settings(method: Method) -> Settings {
    Settings::new(method, 600)
}

fn long_fit(quick: bool, threads: usize, methods: &[Method], runs: usize) {
    let long_s = if quick { 60.0 } else { 600.0 };
    let nominal = Pump::preset(Preset::III);
    let sim = simulate_recording(&SimSpec::new(
        nominal.clone(),
        truth(),
        40e3,
        5.0,
        long_s,
        1,
    ))
    .expect("simulated recording");
    let t = truth();
    let d = Dataset {
        label: format!("{long_s} s, pump III, 40 kPa, 5 Hz"),
        cfg: &sim.cfg,
        inputs: &sim.inputs,
        truth: Some(t.clone()),
        q_av_stderr_ul_s: None,
        imported: false,
    };
    let params4 = [
        FitParam::YoungsModulus,
        FitParam::Viscosity,
        FitParam::RHydChamber,
        FitParam::ThrottleArea,
    ];
    let what = format!("4-parameter fit of {long_s} s");
    compare(&what, methods, runs, |m| {
        report(&what, long_s, || {
            fit_joint(
                std::slice::from_ref(&d),
                &params4,
                10.0,
                &settings(m),
                threads,
                |_, _| {},
            )
            .expect("fit")
        })
    });
    evaluation_cost(&sim.cfg, &sim.inputs, threads);
}

/// One objective evaluation of the 10-minute recording at the truth, by the full replay of
/// the host core (the path before the trace) and by the trace: median wall time and mean CPU
/// time of 5, the same-session baseline of the fit's speed-up.
fn evaluation_cost(
    cfg: &pumpbench_host_core::core::CoreConfig,
    inputs: &[pumpbench_record::inputs::CoreInput],
    threads: usize,
) {
    let pump = truth();
    let median = |f: &dyn Fn()| {
        let c0 = cpu_s();
        let mut v: Vec<f64> = (0..5)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64()
            })
            .collect();
        v.sort_by(f64::total_cmp);
        (v[2], (cpu_s() - c0) / 5.0)
    };
    let (rw, rc) = median(&|| {
        series::replay_summary(cfg, &pump, inputs).expect("replay");
    });
    let t0 = Instant::now();
    let prepared = series::prepare(cfg, inputs).expect("prepare");
    let pw = t0.elapsed().as_secs_f64();
    let (tw1, tc1) = median(&|| {
        prepared.summary(&pump, 1).expect("trace");
    });
    let (twn, tcn) = median(&|| {
        prepared.summary(&pump, threads).expect("trace");
    });
    println!(
        "  one evaluation: full replay {:.0} ms wall ({:.0} ms CPU); trace, 1 thread {:.0} ms ({:.0} ms CPU), {threads} threads {:.0} ms ({:.0} ms CPU): {:.1}× per evaluation (1 thread, wall); recording the trace {:.0} ms, {} operations",
        rw * 1e3,
        rc * 1e3,
        tw1 * 1e3,
        tc1 * 1e3,
        twn * 1e3,
        tcn * 1e3,
        rw / tw1,
        pw * 1e3,
        prepared.trace_len()
    );
}

fn joint_fit(quick: bool, threads: usize, methods: &[Method], runs: usize) {
    let nominal = Pump::preset(Preset::III);
    let t = truth();
    let (n, each_s) = if quick { (4, 30.0) } else { (8, 120.0) };
    let drives = [
        (30e3, 3.0),
        (40e3, 3.0),
        (50e3, 3.0),
        (30e3, 5.0),
        (40e3, 5.0),
        (50e3, 5.0),
        (40e3, 4.0),
        (40e3, 6.0),
    ];
    let sims: Vec<_> = drives[..n]
        .iter()
        .enumerate()
        .map(|(i, (p0, f))| {
            simulate_recording(&SimSpec::new(
                nominal.clone(),
                truth(),
                *p0,
                *f,
                each_s,
                10 + i as u64,
            ))
            .expect("simulated recording")
        })
        .collect();
    let data: Vec<Dataset<'_>> = sims
        .iter()
        .zip(&drives)
        .map(|(s, (p0, f))| Dataset {
            label: format!("{} kPa {f} Hz", p0 / 1e3),
            cfg: &s.cfg,
            inputs: &s.inputs,
            truth: Some(t.clone()),
            q_av_stderr_ul_s: None,
            imported: false,
        })
        .collect();
    let what = format!("joint 2-parameter fit of {n} recordings of {each_s} s");
    compare(&what, methods, runs, |m| {
        report(&what, each_s, || {
            fit_joint(
                &data,
                &[FitParam::YoungsModulus, FitParam::Viscosity],
                10.0,
                &settings(m),
                threads,
                |_, _| {},
            )
            .expect("joint fit")
        })
    });
}

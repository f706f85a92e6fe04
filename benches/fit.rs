//! Fit speed: a 4-parameter fit with uncertainties (E, η, R_hyd chamber, throttle area) of a
//! simulated 10-minute recording, and a joint fit (E, η) of 8 simulated 2-minute recordings
//! (pump III, p0 30 … 50 kPa, f 3 … 6 Hz). The recordings are made sans-IO with a known
//! truth (±10 % from nominal) before the clock starts.
//!
//! Run with `cargo bench --bench fit` (`-- --quick`: 1 minute and 4 × 30 s; `-- --threads N`:
//! N threads instead of the machine's cores; `-- --only long` or `-- --only joint`: one of
//! the two fits). Prints wall time, the process's CPU time over the fit (user + system,
//! from /proc/self/stat: the figure that does not depend on what else the machine runs),
//! objective evaluations and passes over the recordings (one replay of the host core per
//! recording, then one model run over its trace per evaluation and Jacobian column), passes
//! per second and real-time factor.
#![allow(clippy::disallowed_methods)] // measures wall time

use pumpbench::fit::simulated::{simulate_recording, SimSpec};
use pumpbench::fit::{default_threads, fit_joint, nelder_mead, series, Dataset, FitParam};
use pumpbench::model::pump::{Preset, Pump};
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

fn report(name: &str, recorded_s: f64, f: impl FnOnce() -> pumpbench::fit::FitReport) {
    let (t0, c0) = (Instant::now(), cpu_s());
    let r = f();
    let wall = t0.elapsed().as_secs_f64();
    let cpu = cpu_s() - c0;
    println!(
        "{name}: {wall:.2} s wall, {cpu:.2} s CPU, {} evaluations, {} passes ({} replays of the core, {} model runs; {:.1} passes/s, {:.0}× real time over all passes), converged {}, {} cycles",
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
    let settings = nelder_mead::Settings {
        max_evaluations: 600,
        ..nelder_mead::Settings::default()
    };
    println!("threads: {threads}");

    if run("long") {
        long_fit(quick, threads, &settings);
    }
    if run("joint") {
        joint_fit(quick, threads, &settings);
    }
}

fn long_fit(quick: bool, threads: usize, settings: &nelder_mead::Settings) {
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
    };
    let params4 = [
        FitParam::YoungsModulus,
        FitParam::Viscosity,
        FitParam::RHydChamber,
        FitParam::ThrottleArea,
    ];
    report(&format!("4-parameter fit of {long_s} s"), long_s, || {
        fit_joint(
            std::slice::from_ref(&d),
            &params4,
            10.0,
            settings,
            threads,
            |_, _| {},
        )
        .expect("fit")
    });
    evaluation_cost(&sim.cfg, &sim.inputs, threads);
}

/// One objective evaluation of the 10-minute recording at the truth, by the full replay of
/// the host core (the path before the trace) and by the trace: median wall time and mean CPU
/// time of 5, the same-session baseline of the fit's speed-up.
fn evaluation_cost(
    cfg: &pumpbench::service::core::CoreConfig,
    inputs: &[pumpbench::service::inputs::CoreInput],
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

fn joint_fit(quick: bool, threads: usize, settings: &nelder_mead::Settings) {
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
        })
        .collect();
    report(
        &format!("joint 2-parameter fit of {n} recordings of {each_s} s"),
        each_s,
        || {
            fit_joint(
                &data,
                &[FitParam::YoungsModulus, FitParam::Viscosity],
                10.0,
                settings,
                threads,
                |_, _| {},
            )
            .expect("joint fit")
        },
    );
}

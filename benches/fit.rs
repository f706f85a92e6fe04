//! Fit speed: a 4-parameter fit with uncertainties (E, η, R_hyd chamber, throttle area) of a
//! simulated 10-minute recording, and a joint fit (E, η) of 8 simulated 2-minute recordings
//! (pump III, p0 30 … 50 kPa, f 3 … 6 Hz). The recordings are made sans-IO with a known
//! truth (±10 % from nominal) before the clock starts.
//!
//! Run with `cargo bench --bench fit` (`-- --quick`: 1 minute and 4 × 30 s). Prints wall
//! time, objective evaluations and replays (each replay a run of the host core over a
//! whole recording), replays per second and real-time factor.
#![allow(clippy::disallowed_methods)] // measures wall time

use pumpbench::fit::simulated::{simulate_recording, SimSpec};
use pumpbench::fit::{default_threads, fit_joint, nelder_mead, Dataset, FitParam};
use pumpbench::model::pump::{Preset, Pump};
use std::time::Instant;

fn truth() -> Pump {
    let mut p = Pump::preset(Preset::III);
    p.material.youngs_modulus_pa *= 1.1;
    p.material.viscosity_pa_s *= 0.9;
    p.membranes[1].r_hyd_pa_s_per_m3 *= 1.1;
    p
}

fn report(name: &str, recorded_s: f64, f: impl FnOnce() -> pumpbench::fit::FitReport) {
    let t0 = Instant::now();
    let r = f();
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{name}: {wall:.2} s wall, {} evaluations, {} replays ({:.1} replays/s, {:.0}× real time over all replays), converged {}, {} cycles",
        r.evaluations,
        r.replays,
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
    let quick = std::env::args().any(|a| a == "--quick");
    let threads = default_threads();
    let settings = nelder_mead::Settings {
        max_evaluations: 600,
        ..nelder_mead::Settings::default()
    };
    println!("threads: {threads}");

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
            &settings,
            threads,
            |_, _| {},
        )
        .expect("fit")
    });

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
                &settings,
                threads,
                |_, _| {},
            )
            .expect("joint fit")
        },
    );
}

//! Recovery of known parameters: recordings simulated sans-IO (the simulated unit with the
//! true pump and sensor noise, a simulated balance) with E, η and the chamber's R_hyd set
//! ±25 % from the nominal values; the fit from the nominal pump must recover each within
//! 3 % or 2 standard errors, whichever is larger, and the 95 % intervals must cover the
//! truth in at least 90 % of the cases over 20 seeds (the slow test, run in CI by
//! tools/ci_analysis.sh with --ignored).

use pumpbench::fit::simulated::{simulate_recording, SimSpec};
use pumpbench::fit::{fit, nelder_mead, FitParam, FitReport};
use pumpbench::model::pump::{Preset, Pump};
use rand::{Rng, SeedableRng};

const PARAMS: [FitParam; 3] = [
    FitParam::YoungsModulus,
    FitParam::Viscosity,
    FitParam::RHydChamber,
];

/// The truth for `seed`: each parameter × (1 ± 25 %), the sign drawn from the seed.
fn truth(seed: u64) -> Pump {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0xfeed);
    let mut p = Pump::preset(Preset::III);
    for q in PARAMS {
        let f = if rng.gen_bool(0.5) { 1.25 } else { 0.75 };
        let v = q.get(&p) * f;
        q.set(&mut p, v);
    }
    p
}

fn fit_seed(seed: u64, duration_s: f64) -> FitReport {
    let nominal = Pump::preset(Preset::III);
    let sim = simulate_recording(&SimSpec::new(
        nominal,
        truth(seed),
        40e3,
        5.0,
        duration_s,
        seed,
    ))
    .unwrap();
    let t = truth(seed);
    fit(
        &sim.cfg,
        &sim.inputs,
        &PARAMS,
        Some(&t),
        10.0,
        &nelder_mead::Settings {
            max_evaluations: 600,
            ..nelder_mead::Settings::default()
        },
        |_, _| {},
    )
    .unwrap()
}

/// (recovered within max(3 %, 2 se), interval covers the truth) per parameter.
fn check(r: &FitReport) -> Vec<(bool, bool)> {
    r.params
        .iter()
        .map(|p| {
            let truth = p.truth.unwrap();
            let se = p.stderr.unwrap_or(f64::INFINITY);
            let tol = (0.03 * truth).max(2.0 * se);
            let [lo, hi] = p.ci95.unwrap_or([f64::NAN; 2]);
            ((p.fitted - truth).abs() <= tol, lo <= truth && truth <= hi)
        })
        .collect()
}

#[test]
fn perturbed_parameters_are_recovered_within_their_errors() {
    for seed in [1, 2] {
        let r = fit_seed(seed, 30.0);
        let c = check(&r);
        for (p, (ok, _)) in r.params.iter().zip(&c) {
            assert!(
                ok,
                "seed {seed}: {} fitted {} ± {:?} for a truth {:?}",
                p.name, p.fitted, p.stderr, p.truth
            );
        }
        // Nominal ±25 %: the fit moved every parameter off its nominal value.
        for p in &r.params {
            assert!((p.fitted / p.nominal - 1.0).abs() > 0.1, "{p:?}");
        }
        assert!(r.converged, "{r:?}");
    }
}

#[test]
#[ignore = "slow (20 simulated recordings and fits): run in CI by tools/ci_analysis.sh"]
fn the_95_percent_intervals_cover_the_truth_in_at_least_90_percent_of_20_seeds() {
    let seeds: u64 = std::env::var("PUMPBENCH_COVERAGE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let (mut covered, mut recovered, mut n) = (0, 0, 0);
    for seed in 100..100 + seeds {
        let r = fit_seed(seed, 30.0);
        for (p, (ok, cov)) in r.params.iter().zip(check(&r)) {
            n += 1;
            covered += usize::from(cov);
            recovered += usize::from(ok);
            println!(
                "seed {seed} {}: truth {:.4} fitted {:.4} se {:.4} ci {:?} {}",
                p.name,
                p.truth.unwrap(),
                p.fitted,
                p.stderr.unwrap_or(f64::NAN),
                p.ci95,
                if cov { "covered" } else { "NOT covered" }
            );
        }
    }
    println!(
        "coverage: {covered} of {n} intervals ({:.1} %), recovered {recovered} of {n}",
        100.0 * covered as f64 / n as f64
    );
    assert!(
        covered as f64 >= 0.9 * n as f64,
        "{covered} of {n} intervals cover the truth"
    );
    assert!(
        recovered as f64 >= 0.9 * n as f64,
        "{recovered} of {n} recovered"
    );
}

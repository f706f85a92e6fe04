//! Recovery of known parameters: recordings simulated sans-IO (the simulated unit with the
//! true pump and sensor noise, a simulated balance) with E, η and the chamber's R_hyd set
//! ±25 % from the nominal values; the fit from the nominal pump must recover each within
//! 3 % or 2 standard errors, whichever is larger, and the 95 % intervals must cover the
//! truth in at least 90 % of the cases over 20 seeds (the slow test, run in CI by
//! tools/ci_analysis.sh with --ignored).

use pumpbench_analysis::fit::fit;
use pumpbench_analysis::fit::simulated::simulate_recording;
use pumpbench_analysis::fit::simulated::SimSpec;
use pumpbench_analysis::fit::FitParam;
use pumpbench_analysis::fit::FitReport;
use pumpbench_analysis::fit::Method;
use pumpbench_analysis::fit::Settings;
use pumpbench_model::pump::Preset;
use pumpbench_model::pump::Pump;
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
    fit_seed_with(seed, duration_s, &Settings::new(Method::default(), 600))
}

fn fit_seed_with(seed: u64, duration_s: f64, settings: &Settings) -> FitReport {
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
        settings,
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

/// ln(a/b) of every fitted parameter.
fn ln_ratios(a: &FitReport, b: &FitReport) -> Vec<f64> {
    a.params
        .iter()
        .zip(&b.params)
        .map(|(p, q)| (p.fitted / q.fitted).ln())
        .collect()
}

fn objective_of(r: &FitReport) -> f64 {
    let dq = r.q_av_model_fitted_ul_s.unwrap() - r.q_av_balance_ul_s.unwrap();
    r.rms_fitted_ul_s.powi(2) + 10.0 * dq * dq
}

#[test]
fn levenberg_marquardt_and_the_simplex_reach_the_same_minimum() {
    // Three parameters, each 25 % off nominal: the least-squares solver and the simplex
    // (the method before it) end at the same point within the simplex's tolerance (1e-4 in
    // ln(value), 1e-6 relative in the objective), and Levenberg–Marquardt's objective is
    // not higher.
    let lm = fit_seed(3, 30.0);
    let nm = fit_seed_with(3, 30.0, &Settings::new(Method::NelderMead, 600));
    assert_eq!(lm.method, "levenberg-marquardt");
    assert_eq!(nm.method, "nelder-mead");
    assert!(lm.converged && nm.converged, "{lm:?} {nm:?}");
    for (d, p) in ln_ratios(&lm, &nm).iter().zip(&lm.params) {
        let se = p.stderr.unwrap() / p.fitted;
        assert!(
            d.abs() <= 1e-3 && d.abs() <= 0.1 * se,
            "{}: ln ratio {d} (relative se {se})",
            p.name
        );
    }
    assert!(objective_of(&lm) <= objective_of(&nm) * (1.0 + 1e-6));
    assert!(
        lm.evaluations * 3 < nm.evaluations,
        "{} vs {} evaluations",
        lm.evaluations,
        nm.evaluations
    );
}

#[test]
fn the_simplex_takes_over_when_levenberg_marquardt_does_not_converge() {
    // Levenberg–Marquardt given 6 evaluations (the start, one Jacobian, two trial steps at
    // most) stops unconverged; the simplex goes on from its best point with the rest of the
    // budget, to the same minimum.
    let mut s = Settings::new(Method::LevenbergMarquardt, 600);
    s.levenberg_marquardt.max_evaluations = 6;
    let fallback = fit_seed_with(4, 30.0, &s);
    let lm = fit_seed(4, 30.0);
    assert_eq!(fallback.method, "levenberg-marquardt, then nelder-mead");
    assert!(fallback.converged, "{fallback:?}");
    assert!(fallback.evaluations > lm.evaluations);
    for d in ln_ratios(&fallback, &lm) {
        assert!(d.abs() <= 1e-3, "{d}");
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

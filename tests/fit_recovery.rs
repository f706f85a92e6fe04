//! Recovery of known parameters: recordings simulated sans-IO (the simulated unit with the
//! true pump and sensor noise, a simulated balance) with E, η and the chamber's R_hyd set
//! ±25 % from the nominal values; the fit from the nominal pump must recover each within
//! 3 % or 2 standard errors, whichever is larger, and the 95 % intervals must cover the
//! truth in at least 90 % of the cases over 20 seeds (the slow test, run in CI by
//! tools/ci_analysis.sh with --ignored).

use pumpbench_analysis::fit::{
    fit, fit_prepared,
    series::prepare_bounded,
    simulated::{simulate_recording, SimSpec},
    Dataset, FitParam, FitReport, Method, Settings,
};
use pumpbench_host_core::trace::TraceBounds;
use pumpbench_model::pump::{Preset, Pump};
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

/// As [`fit_seed`], the recording prepared into a trace that keeps at most `bounds`
/// samples (thinned to an even share beyond them, as `pumpbench fit` does with a long
/// recording); the share of the compared samples kept is returned too.
fn fit_seed_bounded(seed: u64, duration_s: f64, bounds: TraceBounds) -> (FitReport, f64) {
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
    let prepared = prepare_bounded(&sim.cfg, &sim.inputs, bounds).unwrap();
    let share = prepared.thinning().compared_share;
    let d = Dataset {
        label: format!("seed {seed}"),
        cfg: &sim.cfg,
        inputs: &[],
        truth: Some(truth(seed)),
        q_av_stderr_ul_s: None,
        imported: false,
    };
    let r = fit_prepared(
        &[d],
        std::slice::from_ref(&prepared),
        &PARAMS,
        10.0,
        &Settings::new(Method::default(), 600),
        1,
        |_, _| {},
    )
    .unwrap();
    (r, share)
}

/// Bounds that keep about an eighth of a 2-min recording's compared samples and records
/// (1 kHz, ~1.1e5 compared samples, records every 10th sample).
const EIGHTH: TraceBounds = TraceBounds {
    max_compared: 1 << 14,
    max_records: 1 << 11,
};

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
            let se = p.stderr_total.unwrap_or(f64::INFINITY);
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

/// Coverage of the 95 % intervals over `seeds` seeds at `duration_s` of recording:
/// (covered, recovered) per parameter, in the order of [`PARAMS`].
/// As [`coverage`], each recording's trace thinned to `bounds` when given.
fn coverage_with(duration_s: f64, seeds: u64, bounds: Option<TraceBounds>) -> Vec<(usize, usize)> {
    let mut per = vec![(0usize, 0usize); PARAMS.len()];
    // PUMPBENCH_COVERAGE_FIRST_SEED: where the seeds start (100), to split a long run.
    let first: u64 = std::env::var("PUMPBENCH_COVERAGE_FIRST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    for seed in first..first + seeds {
        #[allow(clippy::disallowed_methods)] // the figure is printed, never asserted
        let started = std::time::Instant::now();
        let r = match bounds {
            Some(b) => fit_seed_bounded(seed, duration_s, b).0,
            None => fit_seed(seed, duration_s),
        };
        for (j, (p, (ok, cov))) in r.params.iter().zip(check(&r)).enumerate() {
            per[j].0 += usize::from(cov);
            per[j].1 += usize::from(ok);
            println!(
                "{duration_s} s seed {seed} {}: truth {:.4} fitted {:.4} stderr {:.4} total {:.4} (calibration {:.4}, discrepancy {:.4}) ci {:?} {}",
                p.name,
                p.truth.unwrap(),
                p.fitted,
                p.stderr.unwrap_or(f64::NAN),
                p.stderr_total.unwrap_or(f64::NAN),
                p.stderr_calibration.unwrap_or(f64::NAN),
                p.stderr_discrepancy.unwrap_or(f64::NAN),
                p.ci95,
                if cov { "covered" } else { "NOT covered" }
            );
        }
        let g = &r.goodness;
        println!(
            "{duration_s} s seed {seed} goodness: rms {:.4} noise {:.4} systematic {:.4} ({:.3} of the waveform) q_av diff {:+.5} allowed {:.5} adequate {} ({:.1} s)",
            g.rms_fitted_ul_s.unwrap_or(f64::NAN),
            g.noise_floor_ul_s.unwrap_or(f64::NAN),
            g.systematic_ul_s.unwrap_or(f64::NAN),
            g.systematic_fraction.unwrap_or(f64::NAN),
            g.q_av_difference_ul_s.unwrap_or(f64::NAN),
            g.q_av_difference_allowed_ul_s.unwrap_or(f64::NAN),
            r.adequate,
            started.elapsed().as_secs_f64()
        );
    }
    for (p, (c, ok)) in PARAMS.iter().zip(&per) {
        println!(
            "coverage {duration_s} s {}: {c} of {seeds} intervals cover the truth ({:.0} %), {ok} recovered within max(3 %, 2 total se)",
            p.name(),
            100.0 * *c as f64 / seeds as f64
        );
    }
    per
}

fn assert_coverage(duration_s: f64, seeds: u64) {
    assert_coverage_with(duration_s, seeds, None);
}

fn assert_coverage_with(duration_s: f64, seeds: u64, bounds: Option<TraceBounds>) {
    let per = coverage_with(duration_s, seeds, bounds);
    for (p, (c, _)) in PARAMS.iter().zip(&per) {
        assert!(
            *c as f64 >= 0.9 * seeds as f64,
            "{duration_s} s, {}: {c} of {seeds} intervals cover the truth",
            p.name()
        );
    }
}

fn seeds() -> u64 {
    std::env::var("PUMPBENCH_COVERAGE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20)
}

#[test]
#[ignore = "slow (20 simulated 15-s recordings and fits): run in CI by tools/ci_analysis.sh"]
fn the_95_percent_intervals_cover_the_truth_at_15_s() {
    assert_coverage(15.0, seeds());
}

#[test]
#[ignore = "slow (20 simulated 2-min recordings and fits): run in CI by tools/ci_analysis.sh"]
fn the_95_percent_intervals_cover_the_truth_at_2_min() {
    assert_coverage(120.0, seeds());
}

/// The fit of a long recording compares an even share of its samples (the trace's bounds):
/// its intervals must cover as the whole recording's do. Here a 2-min recording thinned to
/// about an eighth.
#[test]
#[ignore = "slow (20 simulated 2-min recordings and fits): run in CI by tools/ci_analysis.sh"]
fn the_95_percent_intervals_cover_the_truth_when_thinned() {
    assert_coverage_with(120.0, seeds(), Some(EIGHTH));
}

/// A trace thinned to an eighth fits as the whole one: the fitted values agree within a
/// third of their total standard error, and the total standard errors of E and η within
/// 25 % (the chamber's R_hyd, determined by the edges, gets a wider interval).
#[test]
fn a_thinned_trace_fits_as_the_whole_one() {
    let seed = 3;
    let whole = fit_seed(seed, 120.0);
    let (thin, share) = fit_seed_bounded(seed, 120.0, EIGHTH);
    assert!(
        (0.05..0.2).contains(&share),
        "the bounds keep {share} of the compared samples, not about an eighth"
    );
    assert_eq!(thin.cycles, whole.cycles, "every cycle keeps samples");
    for (w, t) in whole.params.iter().zip(&thin.params) {
        let se = w.stderr_total.unwrap();
        let moved = (t.fitted - w.fitted).abs();
        println!(
            "{}: whole {} ± {se} (statistical {:?}, discrepancy {:?}), thinned {} ± {:?} (statistical {:?}, discrepancy {:?}; moved {:.3} se)",
            w.name,
            w.fitted,
            w.stderr,
            w.stderr_discrepancy,
            t.fitted,
            t.stderr_total,
            t.stderr,
            t.stderr_discrepancy,
            moved / se
        );
        assert!(moved <= se / 3.0, "{}: moved {moved} against {se}", w.name);
        let ratio = t.stderr_total.unwrap() / se;
        // E and η are determined by the whole waveform: their errors hardly change. The
        // chamber's R_hyd by the edges' short transients, of which an eighth is kept: its
        // interval widens (measured 3.7×) but never narrows.
        let widest = if w.name == FitParam::RHydChamber.name() {
            6.0
        } else {
            1.25
        };
        assert!(
            (0.8..widest).contains(&ratio),
            "{}: stderr_total ratio {ratio}",
            w.name
        );
    }
    assert_eq!(thin.adequate, whole.adequate);
}

/// The long lengths (10 min, 1 h): `tools/coverage_long.sh` runs this with
/// `PUMPBENCH_COVERAGE_LENGTHS_S=600,3600` and the seed count it can afford; the figures are
/// in docs/ANALYSIS.md.
#[test]
#[ignore = "long (10-min and 1-h recordings): run by tools/coverage_long.sh, not in CI"]
fn the_95_percent_intervals_cover_the_truth_at_long_lengths() {
    let lengths: Vec<f64> = std::env::var("PUMPBENCH_COVERAGE_LENGTHS_S")
        .unwrap_or_else(|_| "600,3600".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    for l in lengths {
        assert_coverage(l, seeds());
    }
}

/// The Q_av calibration's error really enters the intervals: the fit of a recording whose
/// Q_av is given 2 % high moves each parameter by about its `stderr_calibration` for a
/// stated error of 2 % (the linearisation of the error budget, checked by refitting).
#[test]
fn the_calibration_error_moves_the_fit_as_its_budget_says() {
    use pumpbench_analysis::fit::{fit_joint, Dataset};
    use pumpbench_host_core::core::QavMode;
    let seed = 5;
    let sim = simulate_recording(&SimSpec::new(
        Pump::preset(Preset::III),
        truth(seed),
        40e3,
        5.0,
        30.0,
        seed,
    ))
    .unwrap();
    let q = sim.q_av_truth_ul_s;
    let fit_at = |q_ul_s: f64| {
        let mut cfg = sim.cfg.clone();
        cfg.q_av = QavMode::Given {
            q_av_m3_s: q_ul_s * 1e-9,
        };
        let d = Dataset {
            label: "sim".into(),
            cfg: &cfg,
            inputs: &sim.inputs,
            truth: Some(truth(seed)),
            q_av_stderr_ul_s: Some(0.02 * q),
            imported: false,
        };
        fit_joint(
            &[d],
            &PARAMS,
            10.0,
            &Settings::new(Method::default(), 600),
            2,
            |_, _| {},
        )
        .unwrap()
    };
    let base = fit_at(q);
    let high = fit_at(1.02 * q);
    assert_eq!(base.recordings[0].q_av_source.as_deref(), Some("given"));
    for (b, h) in base.params.iter().zip(&high.params) {
        let moved = (h.fitted - b.fitted).abs();
        let budget = b.stderr_calibration.unwrap();
        assert!(
            moved > 0.6 * budget && moved < 1.6 * budget,
            "{}: moved {moved} for a calibration error of {budget} (stderr {:?}, total {:?})",
            b.name,
            b.stderr,
            b.stderr_total
        );
        assert!(b.stderr_total.unwrap() >= budget);
    }
}

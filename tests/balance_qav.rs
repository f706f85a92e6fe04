//! Q_av from mass vs time: slope and standard error against theory, exact data, the
//! unstable-reading setting, and the simulated balance end to end (sans-IO).

use pumpbench_bench::balance::{
    BalanceError, BalanceReader, OhausLine, SimBalanceSettings, SimulatedBalance,
    WATER_DENSITY_20C_KG_M3,
};
use pumpbench_host_core::qav::{QavEstimator, QavSettings};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

/// 0.6 µL/s of water, in kg/s.
const SLOPE_KG_S: f64 = 0.6e-9 * WATER_DENSITY_20C_KG_M3;

fn times(n: usize, dt_s: f64, t0_s: f64) -> Vec<f64> {
    (0..n).map(|i| t0_s + i as f64 * dt_s).collect()
}

fn sxx(t: &[f64]) -> f64 {
    let mean = t.iter().sum::<f64>() / t.len() as f64;
    t.iter().map(|x| (x - mean) * (x - mean)).sum()
}

#[test]
fn slope_and_stderr_match_theory() {
    let sigma_kg = 2e-7;
    let t = times(600, 0.5, 100.0);
    let theory_se = sigma_kg / sxx(&t).sqrt();
    for seed in 0..8u64 {
        let mut rng = Pcg64::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma_kg).unwrap();
        let mut est = QavEstimator::new(QavSettings::default()).unwrap();
        for &ti in &t {
            let m = 0.0123 + SLOPE_KG_S * ti + noise.sample(&mut rng);
            assert!(est.push(ti, m, true).unwrap());
        }
        let e = est.estimate().unwrap();
        assert_eq!(e.points, 600);
        assert!(
            (e.slope_kg_s - SLOPE_KG_S).abs() <= 3.0 * theory_se,
            "seed {seed}: slope {} vs {} (σ {theory_se})",
            e.slope_kg_s,
            SLOPE_KG_S
        );
        let ratio = e.slope_stderr_kg_s / theory_se;
        assert!(
            (0.8..1.2).contains(&ratio),
            "seed {seed}: stderr ratio {ratio}"
        );
        assert!((e.q_av_m3_s - e.slope_kg_s / WATER_DENSITY_20C_KG_M3).abs() < 1e-30);
        assert!((e.q_av_stderr_m3_s - e.slope_stderr_kg_s / WATER_DENSITY_20C_KG_M3).abs() < 1e-30);
        assert!((e.residual_sd_kg / sigma_kg - 1.0).abs() < 0.2);
    }
}

#[test]
fn exact_data_give_zero_stderr() {
    let mut est = QavEstimator::new(QavSettings::default()).unwrap();
    for t in times(50, 0.1, 3600.0) {
        est.push(t, 0.2 + SLOPE_KG_S * t, true).unwrap();
    }
    let e = est.estimate().unwrap();
    assert!(((e.slope_kg_s - SLOPE_KG_S) / SLOPE_KG_S).abs() < 1e-6);
    assert!(e.slope_stderr_kg_s <= 1e-6 * SLOPE_KG_S, "{e:?}");
    assert!(((e.q_av_m3_s - 0.6e-9) / 0.6e-9).abs() < 1e-6);
    assert!((e.span_s - 4.9).abs() < 1e-9);
}

#[test]
fn steady_start_and_unstable_setting() {
    let data = |est: &mut QavEstimator| {
        for (i, t) in times(40, 1.0, 0.0).into_iter().enumerate() {
            // Every 4th reading is unstable and 1 mg off.
            let unstable = i % 4 == 0;
            let m = SLOPE_KG_S * t + if unstable { 1e-6 } else { 0.0 };
            est.push(t, m, !unstable).unwrap();
        }
    };
    let settings = QavSettings {
        steady_from_s: 10.0,
        ..QavSettings::default()
    };
    let mut excl = QavEstimator::new(settings).unwrap();
    data(&mut excl);
    assert_eq!(excl.points(), 23); // t = 10..39 without 12, 16, …, 36
    assert_eq!(excl.skipped(), (10, 7));
    let e = excl.estimate().unwrap();
    assert!(((e.slope_kg_s - SLOPE_KG_S) / SLOPE_KG_S).abs() < 1e-6);

    let mut incl = QavEstimator::new(QavSettings {
        include_unstable: true,
        ..settings
    })
    .unwrap();
    data(&mut incl);
    assert_eq!(incl.points(), 30);
    let e = incl.estimate().unwrap();
    assert!(e.residual_sd_kg > 1e-7);

    let mut few = QavEstimator::new(QavSettings::default()).unwrap();
    few.push(0.0, 0.0, true).unwrap();
    few.push(1.0, 0.0, false).unwrap();
    few.push(2.0, 0.0, true).unwrap();
    assert!(matches!(
        few.estimate(),
        Err(BalanceError::TooFewPoints { points: 2, min: 3 })
    ));
    assert!(matches!(
        few.push(f64::NAN, 0.0, true),
        Err(BalanceError::NonFinite { .. })
    ));
}

/// The simulated balance fed with a constant flow, printing continuously, read back
/// through the line reader: Q_av recovered within 3 standard errors.
#[test]
fn simulated_balance_end_to_end() {
    let q_m3_s = 0.6019e-9;
    let settings = SimBalanceSettings {
        noise_sd_kg: 1e-7,
        print_interval_s: 0.1,
        initial_mass_kg: 0.080,
        ..SimBalanceSettings::default()
    };
    let mut balance = SimulatedBalance::new(settings).unwrap();
    let mut reader = BalanceReader::new();
    let mut est = QavEstimator::new(QavSettings {
        steady_from_s: 5.0,
        ..QavSettings::default()
    })
    .unwrap();
    let mut out = Vec::new();
    balance.on_bytes(b"T\r\nCP\r\n", &mut out);
    assert!(out.is_empty());
    let dt_s = 0.01;
    for step in 1..=12_000 {
        // 120 s in 10 ms steps: the caller integrates Q_out dt.
        balance.add_volume_m3(q_m3_s * dt_s);
        balance.advance(dt_s, &mut out);
        let t_s = step as f64 * dt_s;
        for line in reader.feed(&out) {
            let OhausLine::Reading(r) = line else {
                panic!("ES")
            };
            est.push(t_s, r.mass_kg(), r.stable).unwrap();
        }
        out.clear();
    }
    let c = reader.counters();
    assert_eq!((c.malformed, c.error_replies), (0, 0));
    assert!((1195..=1201).contains(&c.readings), "{c:?}");
    let e = est.estimate().unwrap();
    assert!(
        (e.q_av_m3_s - q_m3_s).abs() <= 3.0 * e.q_av_stderr_m3_s,
        "{} ± {} vs {q_m3_s}",
        e.q_av_m3_s,
        e.q_av_stderr_m3_s
    );
    // Noise 0.1 mg plus 0.1 mg rounding (σ = 0.1/√12 mg): residual sd ≈ 0.104 mg.
    let expected_sd = (1e-7f64.powi(2) + 1e-7f64.powi(2) / 12.0).sqrt();
    assert!(
        (e.residual_sd_kg / expected_sd - 1.0).abs() < 0.2,
        "{}",
        e.residual_sd_kg
    );
}

//! The streaming calibrator: exact means over whole cycles, the uncalibrated phase,
//! late cycle starts, gaps, and the integration order.

use pumpbench_host_core::signal::{
    Calibrator, CalibratorSettings, CycleStats, SignalError, Uncalibrated,
};
use std::f64::consts::PI;

/// Relative tolerance of the "exact" checks (rounding only).
const EXACT_REL: f64 = 1e-12;

/// Sequence of the tests: 6 steps of 0.2 s (5 Hz), T = 1.2 s, sampled at 1 kHz.
const STEPS: usize = 6;
const STEP_S: f64 = 0.2;
const DT_S: f64 = 1e-3;
const SAMPLES_PER_CYCLE: usize = 1200;
/// Cycle 0 starts off the sample grid (0.3 ms after sample 0).
const T0_S: f64 = 3e-4;

const MEAN_PA: f64 = 37.5;
const PULSE_HEIGHT_PA: f64 = 900.0;
/// Triangle pulse from sample 100 to 300 of every cycle (kinks on samples).
const PULSE_START: usize = 100;
const PULSE_HALF_WIDTH: usize = 100;

/// Mean of the waveform over one cycle: the constant, plus the triangle's area / T (the
/// sinusoids sum to zero over whole periods of uniform samples).
fn known_mean_pa() -> f64 {
    MEAN_PA + PULSE_HEIGHT_PA * (PULSE_HALF_WIDTH as f64 * DT_S) / (SAMPLES_PER_CYCLE as f64 * DT_S)
}

/// A pump-like ΔP: a constant, a triangular pulse, a negative sinusoidal back-flow
/// lobe and a 6th harmonic, periodic over `SAMPLES_PER_CYCLE` samples. Cycle 0 (settling)
/// carries an extra +80 Pa that must not enter the calibration.
fn dp_pa(i: usize) -> f64 {
    let k = i % SAMPLES_PER_CYCLE;
    let phase = 2.0 * PI * k as f64 / SAMPLES_PER_CYCLE as f64;
    let d = k.abs_diff(PULSE_START + PULSE_HALF_WIDTH);
    let pulse = if d < PULSE_HALF_WIDTH {
        PULSE_HEIGHT_PA * (1.0 - d as f64 / PULSE_HALF_WIDTH as f64)
    } else {
        0.0
    };
    let settle = if i < SAMPLES_PER_CYCLE { 80.0 } else { 0.0 };
    MEAN_PA + pulse - 120.0 * phase.sin() + 35.0 * (6.0 * phase).cos() + settle
}

fn t_s(i: usize) -> f64 {
    i as f64 * DT_S
}

fn settings() -> CalibratorSettings {
    CalibratorSettings::from_sequence(STEPS, STEP_S)
}

/// ∫ of the piecewise-linear interpolant of (t_i, y_i) over [a, b], computed directly
/// (independent of the calibrator's window code).
fn integral(t: &[f64], y: &[f64], a: f64, b: f64) -> f64 {
    let mut sum = 0.0;
    for i in 1..t.len() {
        let (lo, hi) = (t[i - 1].max(a), t[i].min(b));
        if hi > lo {
            let f = |x: f64| y[i - 1] + (y[i] - y[i - 1]) * (x - t[i - 1]) / (t[i] - t[i - 1]);
            sum += 0.5 * (hi - lo) * (f(lo) + f(hi));
        }
    }
    sum
}

#[test]
fn calibrated_mean_over_whole_cycles_is_exact() {
    let s = settings();
    let q_av_m3_s = 0.6019e-9; // 0.6019 µL/s
    let mut cal = Calibrator::new(s).unwrap();
    cal.set_q_av_m3_s(q_av_m3_s).unwrap();
    let cycles = 6;
    let n = cycles * SAMPLES_PER_CYCLE + 2;
    let (mut ts, mut dps) = (Vec::new(), Vec::new());
    let mut stats: Vec<CycleStats> = Vec::new();
    let mut next_cycle = 0u32;
    for i in 0..n {
        let t = t_s(i);
        // Step events arrive before the samples they precede.
        let start = T0_S + f64::from(next_cycle) * s.cycle_period_s;
        if (next_cycle as usize) < cycles && start <= t {
            cal.cycle_start(next_cycle, start).unwrap();
            next_cycle += 1;
        }
        cal.push(t, dp_pa(i)).unwrap();
        ts.push(t);
        dps.push(dp_pa(i));
        stats.extend(std::iter::from_fn(|| cal.pop_cycle()));
    }
    // The last window ends at T0 + 6T = 7.2003 s; the samples reach 7.201 s.
    assert_eq!(stats.len(), cycles, "{stats:?}");
    assert!(!stats[0].steady && stats[1..].iter().all(|c| c.steady));
    assert!(
        (stats[0].mean_dp_pa - known_mean_pa()).abs() > 50.0,
        "{:?}",
        stats[0]
    );
    for c in &stats[1..] {
        assert!(
            (c.mean_dp_pa - known_mean_pa()).abs() <= EXACT_REL * known_mean_pa(),
            "cycle {}: {} vs {}",
            c.cycle_index,
            c.mean_dp_pa,
            known_mean_pa()
        );
        assert!((c.t_end_s - c.t_start_s - s.cycle_period_s).abs() < 1e-15);
    }
    assert_eq!(cal.steady_cycles(), (cycles - 1) as u64);
    let mean = cal.mean_dp_pa().unwrap();
    assert!((mean - known_mean_pa()).abs() <= EXACT_REL * known_mean_pa());

    // Calibrated Q of every sample with the final calibration, integrated independently
    // over the steady cycles: its mean is mean_factor · Q_av.
    let qs: Vec<f64> = dps
        .iter()
        .map(|&dp| cal.q_m3_s_from_dp(dp).unwrap())
        .collect();
    let (a, b) = (
        T0_S + s.cycle_period_s,
        T0_S + cycles as f64 * s.cycle_period_s,
    );
    let mean_q = integral(&ts, &qs, a, b) / (b - a);
    let expected = s.mean_factor * q_av_m3_s;
    assert!(
        ((mean_q - expected) / expected).abs() <= EXACT_REL,
        "mean Q {mean_q:e} vs {expected:e}"
    );
    // The scale is k·Q_av/mean ΔP (the paper's Q_av / ((1/(2T))∫ΔP dt)).
    let scale = cal.scale_m3_s_per_pa().unwrap();
    let paper =
        q_av_m3_s / (integral(&ts, &dps, a, b) / (cycles - 1) as f64 / (2.0 * s.cycle_period_s));
    assert!(((scale - paper) / paper).abs() <= EXACT_REL);
}

#[test]
fn mean_factor_one_gives_q_av_itself() {
    let mut s = settings();
    s.mean_factor = 1.0;
    s.first_steady_cycle = 0;
    let mut cal = Calibrator::new(s).unwrap();
    cal.set_q_av_m3_s(1e-9).unwrap();
    cal.cycle_start(0, 0.0).unwrap();
    let dp = |i: usize| 10.0 + (i % 7) as f64;
    // One sample past T closes the window (T = 6 · 0.2 s is not exactly 1200 · 1 ms).
    for i in 0..=SAMPLES_PER_CYCLE + 1 {
        cal.push(t_s(i), dp(i)).unwrap();
    }
    assert!(cal.pop_cycle().unwrap().steady);
    // Trapezoid of the calibrated Q over [0, T] (window ends on samples).
    let mut sum_q = 0.0;
    for i in 0..=SAMPLES_PER_CYCLE {
        let w = if i == 0 || i == SAMPLES_PER_CYCLE {
            0.5
        } else {
            1.0
        };
        sum_q += w * DT_S * cal.q_m3_s_from_dp(dp(i)).unwrap();
    }
    let mean_q = sum_q / s.cycle_period_s;
    assert!(((mean_q - 1e-9) / 1e-9).abs() <= EXACT_REL, "{mean_q:e}");
}

#[test]
fn uncalibrated_until_q_av_and_a_whole_steady_cycle() {
    let s = settings();
    let mut cal = Calibrator::new(s).unwrap();
    assert_eq!(cal.uncalibrated_reason(), Some(Uncalibrated::NoQav));
    cal.set_q_av_m3_s(0.5e-9).unwrap();
    assert_eq!(cal.uncalibrated_reason(), Some(Uncalibrated::NoWholeCycle));
    let end_of_first_steady = T0_S + 2.0 * s.cycle_period_s;
    let mut first_calibrated = None;
    let mut next_cycle = 0u32;
    for i in 0..3 * SAMPLES_PER_CYCLE {
        let t = t_s(i);
        let start = T0_S + f64::from(next_cycle) * s.cycle_period_s;
        if start <= t {
            cal.cycle_start(next_cycle, start).unwrap();
            next_cycle += 1;
        }
        let out = cal.push(t, dp_pa(i)).unwrap();
        if t < end_of_first_steady {
            assert_eq!(out.q_m3_s, None, "calibrated too early at {t}");
        } else if first_calibrated.is_none() {
            assert!(out.q_m3_s.is_some());
            first_calibrated = Some(t);
        }
    }
    // The first sample at or after T0 + 2T closes cycle 1 and is the first calibrated.
    let first = first_calibrated.unwrap();
    assert!(first >= end_of_first_steady && first - DT_S < end_of_first_steady);
    assert_eq!(cal.uncalibrated_reason(), None);

    // A zero mean ΔP gives no scale.
    let mut flat = Calibrator::new(CalibratorSettings {
        first_steady_cycle: 0,
        ..s
    })
    .unwrap();
    flat.set_q_av_m3_s(1e-9).unwrap();
    flat.cycle_start(0, 0.0).unwrap();
    for i in 0..=SAMPLES_PER_CYCLE + 1 {
        flat.push(t_s(i), 0.0).unwrap();
    }
    assert_eq!(flat.steady_cycles(), 1);
    assert_eq!(
        flat.uncalibrated_reason(),
        Some(Uncalibrated::MeanDpTooSmall)
    );
}

#[test]
fn late_cycle_start_is_back_filled() {
    let s = settings();
    let run = |late: bool| -> Vec<CycleStats> {
        let mut cal = Calibrator::new(s).unwrap();
        let mut out = Vec::new();
        let mut next_cycle = 0u32;
        for i in 0..3 * SAMPLES_PER_CYCLE {
            let t = t_s(i);
            let start = T0_S + f64::from(next_cycle) * s.cycle_period_s;
            // Late: the event comes 137 samples after its time.
            let due = if late {
                start + 137.0 * DT_S <= t
            } else {
                start <= t
            };
            if due && next_cycle < 2 {
                cal.cycle_start(next_cycle, start).unwrap();
                next_cycle += 1;
            }
            cal.push(t, dp_pa(i)).unwrap();
            out.extend(std::iter::from_fn(|| cal.pop_cycle()));
        }
        out
    };
    let (on_time, late) = (run(false), run(true));
    assert_eq!(on_time.len(), 2);
    assert_eq!(late.len(), 2);
    for (a, b) in on_time.iter().zip(&late) {
        assert_eq!(a.cycle_index, b.cycle_index);
        assert!(
            (a.dp_integral_pa_s - b.dp_integral_pa_s).abs() <= EXACT_REL * a.dp_integral_pa_s.abs()
        );
    }

    // Older than the kept history: refused.
    let mut cal = Calibrator::new(CalibratorSettings {
        history_len: 10,
        ..s
    })
    .unwrap();
    for i in 0..100 {
        cal.push(t_s(i), 1.0).unwrap();
    }
    assert!(matches!(
        cal.cycle_start(0, 0.0),
        Err(SignalError::CycleStartTooLate { .. })
    ));
}

#[test]
fn ordering_and_gaps() {
    let s = CalibratorSettings {
        max_sample_gap_s: 0.01,
        first_steady_cycle: 0,
        ..settings()
    };
    let mut cal = Calibrator::new(s).unwrap();
    cal.cycle_start(0, 0.0).unwrap();
    assert!(matches!(
        cal.cycle_start(0, 1.0),
        Err(SignalError::CycleStartOutOfOrder { .. })
    ));
    cal.push(0.0, 1.0).unwrap();
    assert!(matches!(
        cal.push(0.0, 1.0),
        Err(SignalError::TimeNotIncreasing { .. })
    ));
    assert!(matches!(
        cal.push(0.5, f64::NAN),
        Err(SignalError::NonFinite { .. })
    ));
    // A 50 ms hole (lost batches) inside the window abandons the cycle.
    cal.push(0.05, 1.0).unwrap();
    for i in 1..=1300 {
        cal.push(0.05 + t_s(i), 1.0).unwrap();
    }
    assert_eq!(cal.pop_cycle(), None);
    assert_eq!(cal.counters().cycles_abandoned, 1);
    assert_eq!(cal.steady_cycles(), 0);
}

/// The trapezoid rule is second order: halving the sample spacing divides the error of a
/// non-periodic window integral by ≈ 4 (window ends between samples).
#[test]
fn trapezoid_is_second_order() {
    let err = |dt: f64| {
        let s = CalibratorSettings {
            first_steady_cycle: 0,
            ..CalibratorSettings::new(1.0)
        };
        let mut cal = Calibrator::new(s).unwrap();
        let t0 = 0.123_456;
        cal.cycle_start(0, t0).unwrap();
        let mut i = 0;
        loop {
            let t = i as f64 * dt;
            cal.push(t, (2.0 * t).exp()).unwrap();
            if let Some(c) = cal.pop_cycle() {
                let exact = 0.5 * ((2.0 * (t0 + 1.0)).exp() - (2.0 * t0).exp());
                return (c.dp_integral_pa_s - exact).abs();
            }
            i += 1;
        }
    };
    let (e1, e2, e3) = (err(1e-2), err(5e-3), err(2.5e-3));
    let (r1, r2) = (e1 / e2, e2 / e3);
    assert!(
        (3.6..4.4).contains(&r1) && (3.6..4.4).contains(&r2),
        "ratios {r1} {r2}"
    );
}

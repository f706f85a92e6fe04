//! The flow-rate setpoint (`run --target-q-ul-s Q`, a plan's `target_q_ul_s`): f chosen at
//! p0 from the model's Q_av(f, p0), then trimmed from the measured Q_av.
//!
//! **Feed-forward** ([`choose_freq`]): the nominal model's Q_av on a grid of f (log-spaced
//! over the allowed range), the rising branch (from the lowest f up to the first maximum),
//! and a bisection on it. A Q_av above the branch's maximum, or below what its lowest f
//! gives, is unreachable (the error says the reachable range).
//!
//! **Trim** ([`Controller`]): the run is a series of trim segments at the same p0, each of
//! `settle_cycles` and `trim_cycles` whole cycles after its warm-up period; at the close of
//! a segment's last cycle the balance's Q_av over its steady part Q_j (its own fit, as
//! every plan segment's) gives the error e_j = Q* − Q_j, and the next f is a PI step in
//! velocity form on f, scaled by the model's local slope g = dQ_av/df at f_j:
//!
//! f_{j+1} = f_j + (K_p·(e_j − e_{j−1}) + K_i·e_j) / g,
//!
//! with the step bounded to ±`max_step_fraction`·f_j per segment and f clamped to the
//! allowed range (anti-windup: in velocity form a clamped f stays where the clamp holds it,
//! nothing accumulates beyond it). With K_i = 1 and the model's slope right, one step
//! removes the error; a pump stiffer than the model has a smaller slope, so the step
//! undershoots and the next one finishes.

use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, ModelOptions, Pump},
    sim::{simulate, SimSettings},
};
use serde::{Deserialize, Serialize};

/// A setpoint that cannot be reached or computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SetpointError {
    /// Q_av beyond what the model gives on its rising branch within the allowed f.
    #[error("Q_av = {q_ul_s} µL/s cannot be reached at p0 = {p0_kpa} kPa: the model gives {min_ul_s:.4} µL/s at f = {f_min_hz} Hz up to {max_ul_s:.4} µL/s at f = {f_max_hz:.3} Hz (the rising branch within the allowed f)")]
    Unreachable {
        /// The setpoint, µL/s.
        q_ul_s: f64,
        /// p0, kPa.
        p0_kpa: f64,
        /// Q_av at the lowest f, µL/s.
        min_ul_s: f64,
        /// The lowest f, Hz.
        f_min_hz: f64,
        /// The branch's maximum, µL/s.
        max_ul_s: f64,
        /// Where it is, Hz.
        f_max_hz: f64,
    },
    /// The model could not be run.
    #[error("the model: {0}")]
    Model(String),
}

/// The model's Q_av at `drive`, m³/s (2 settle and 3 evaluated cycles).
pub fn model_q_av_m3_s(
    pump: &Pump,
    options: &ModelOptions,
    drive: &Drive,
) -> Result<f64, SetpointError> {
    let s = SimSettings {
        cycles: 3,
        settle_cycles: 2,
        dt_s: 1e-3,
    };
    simulate(pump, drive, options, &s)
        .map(|r| r.q_av_m3_s)
        .map_err(|e| SetpointError::Model(e.to_string()))
}

/// The feed-forward choice: f, Hz, with the model's Q_av there, m³/s, and its slope
/// dQ_av/df, m³/s per Hz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    /// f, Hz.
    pub freq_hz: f64,
    /// The model's Q_av at f, m³/s.
    pub q_model_m3_s: f64,
    /// The model's dQ_av/df at f, m³/s per Hz.
    pub slope_m3_s_per_hz: f64,
}

/// Grid points of the feed-forward search.
const GRID: usize = 20;

/// f for Q_av = `q_m3_s` at `drive.p0_pa` (with `drive`'s table) from the model, on the
/// rising branch within [`f_min_hz`, `f_max_hz`].
pub fn choose_freq(
    pump: &Pump,
    options: &ModelOptions,
    drive: &Drive,
    q_m3_s: f64,
    f_min_hz: f64,
    f_max_hz: f64,
) -> Result<Choice, SetpointError> {
    let at = |f: f64| {
        let d = Drive {
            freq_hz: f,
            ..drive.clone()
        };
        model_q_av_m3_s(pump, options, &d)
    };
    let ratio = (f_max_hz / f_min_hz).max(1.0);
    let fs: Vec<f64> = (0..GRID)
        .map(|k| f_min_hz * ratio.powf(k as f64 / (GRID - 1) as f64))
        .collect();
    let mut qs = Vec::with_capacity(GRID);
    for &f in &fs {
        let q = at(f)?;
        // The rising branch ends at the first maximum.
        if qs.last().is_some_and(|last: &f64| q <= *last) {
            break;
        }
        qs.push(q);
    }
    let top = qs.len() - 1;
    if !(q_m3_s >= qs[0] && q_m3_s <= qs[top]) {
        return Err(SetpointError::Unreachable {
            q_ul_s: q_m3_s / M3_PER_UL,
            p0_kpa: drive.p0_pa / 1e3,
            min_ul_s: qs[0] / M3_PER_UL,
            f_min_hz: fs[0],
            max_ul_s: qs[top] / M3_PER_UL,
            f_max_hz: fs[top],
        });
    }
    let i = (0..top).find(|&i| q_m3_s <= qs[i + 1]).unwrap_or(0);
    let j = (i + 1).min(top);
    let (mut lo, mut hi, mut q_lo, mut q_hi) = (fs[i], fs[j], qs[i], qs[j]);
    for _ in 0..12 {
        if hi - lo < 1e-4 * hi {
            break;
        }
        let mid = 0.5 * (lo + hi);
        let q = at(mid)?;
        if q < q_m3_s {
            (lo, q_lo) = (mid, q);
        } else {
            (hi, q_hi) = (mid, q);
        }
    }
    let w = if q_hi > q_lo {
        (q_m3_s - q_lo) / (q_hi - q_lo)
    } else {
        0.5
    };
    let freq_hz = lo + w * (hi - lo);
    let h = (0.02 * freq_hz).max(1e-3);
    let slope = (at(freq_hz + h)? - at((freq_hz - h).max(f_min_hz * 0.5))?)
        / (freq_hz + h - (freq_hz - h).max(f_min_hz * 0.5));
    Ok(Choice {
        freq_hz,
        q_model_m3_s: at(freq_hz)?,
        slope_m3_s_per_hz: slope.max(1e-18),
    })
}

/// The trim controller's settings (recorded in the core's configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetpointConfig {
    /// The wanted Q_av, m³/s.
    pub target_q_m3_s: f64,
    /// The feed-forward f, Hz.
    pub f_ff_hz: f64,
    /// The model's dQ_av/df there, m³/s per Hz (the controller's gain scale).
    pub slope_m3_s_per_hz: f64,
    /// Lowest and highest f the trim may set, Hz.
    pub f_min_hz: f64,
    /// Highest f.
    pub f_max_hz: f64,
    /// Proportional gain K_p (on the change of the error).
    pub kp: f64,
    /// Integral gain K_i.
    pub ki: f64,
    /// Largest change of f per trim segment, as a fraction of f.
    pub max_step_fraction: f64,
    /// Settled when |error| ≤ this fraction of the target.
    pub tolerance_fraction: f64,
    /// The run's end from its origin, s (no trim segment starts that cannot end by then).
    pub total_s: f64,
}

/// Seconds a trim segment averages over at least (the balance's slope over a shorter
/// stretch is too noisy for a ±2 % setpoint).
pub const TRIM_WINDOW_S: f64 = 20.0;

/// Whole cycles a trim segment averages over at a cycle of `cycle_s`: [`TRIM_WINDOW_S`]
/// or more, 4 to 500.
pub fn trim_cycles(cycle_s: f64) -> u32 {
    (TRIM_WINDOW_S / cycle_s).ceil().clamp(4.0, 500.0) as u32
}

impl SetpointConfig {
    /// The documented defaults: K_i = 1 (a step of the model's slope removes the whole
    /// error), K_p = 0.05 (a little damping of the change), ±25 % of f per trim segment,
    /// settled within ±2 %.
    pub fn new(
        target_q_m3_s: f64,
        choice: &Choice,
        f_min_hz: f64,
        f_max_hz: f64,
        total_s: f64,
    ) -> Self {
        SetpointConfig {
            target_q_m3_s,
            f_ff_hz: choice.freq_hz,
            slope_m3_s_per_hz: choice.slope_m3_s_per_hz,
            f_min_hz,
            f_max_hz,
            kp: 0.05,
            ki: 1.0,
            max_step_fraction: 0.25,
            tolerance_fraction: 0.02,
            total_s,
        }
    }
}

/// The controller's state between trim segments.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Controller {
    /// The previous segment's error, m³/s.
    last_error_m3_s: Option<f64>,
}

/// One trim step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The error Q* − Q_j, m³/s.
    pub error_m3_s: f64,
    /// The next f, Hz.
    pub next_f_hz: f64,
    /// The step was bounded or f clamped.
    pub limited: bool,
}

impl Controller {
    /// The next f after a segment at `f_hz` measured `q_m3_s`.
    pub fn step(&mut self, cfg: &SetpointConfig, f_hz: f64, q_m3_s: f64) -> Step {
        let e = cfg.target_q_m3_s - q_m3_s;
        let de = self.last_error_m3_s.map_or(0.0, |l| e - l);
        self.last_error_m3_s = Some(e);
        let raw = (cfg.kp * de + cfg.ki * e) / cfg.slope_m3_s_per_hz;
        let max = cfg.max_step_fraction * f_hz;
        let bounded = raw.clamp(-max, max);
        let next = (f_hz + bounded).clamp(cfg.f_min_hz, cfg.f_max_hz);
        Step {
            error_m3_s: e,
            next_f_hz: next,
            limited: (bounded - raw).abs() > 0.0 || (next - (f_hz + bounded)).abs() > 0.0,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The documented defaults for 0.5 µL/s from 5 Hz (0.1 µL/s per Hz), f in [0.5, 20] Hz.
    pub(crate) fn test_config(f_ff_hz: f64, total_s: f64) -> SetpointConfig {
        let choice = Choice {
            freq_hz: f_ff_hz,
            q_model_m3_s: 0.5e-9,
            slope_m3_s_per_hz: 0.1e-9,
        };
        SetpointConfig::new(0.5e-9, &choice, 0.5, 20.0, total_s)
    }

    fn cfg() -> SetpointConfig {
        test_config(5.0, 100.0)
    }

    #[test]
    fn a_plant_with_a_smaller_slope_converges_within_the_step_bounds() {
        // The true pump gives 0.85 of the model's slope, from an offset.
        let plant = |f: f64| 0.085e-9 * f;
        let c = cfg();
        let mut ctl = Controller::default();
        let mut f = c.f_ff_hz;
        let mut errors = Vec::new();
        for _ in 0..8 {
            let s = ctl.step(&c, f, plant(f));
            assert!((s.next_f_hz - f).abs() <= 0.25 * f + 1e-12);
            errors.push(s.error_m3_s / c.target_q_m3_s);
            f = s.next_f_hz;
        }
        assert!(errors[0].abs() > 0.1, "{errors:?}");
        assert!(errors[4].abs() < 0.02, "{errors:?}");
        assert!(errors[7].abs() < 0.002, "{errors:?}");
    }

    #[test]
    fn an_unreachable_target_holds_f_at_the_clamp_without_winding_up() {
        let c = cfg();
        let mut ctl = Controller::default();
        let mut f = 19.0;
        for _ in 0..5 {
            let s = ctl.step(&c, f, 0.1e-9);
            assert!(s.next_f_hz <= c.f_max_hz);
            f = s.next_f_hz;
        }
        assert_eq!(f, c.f_max_hz);
        // The target comes within reach: the next step leaves the clamp at once.
        let s = ctl.step(&c, f, 0.6e-9);
        assert!(s.next_f_hz < c.f_max_hz, "{s:?}");
    }

    #[test]
    fn the_feed_forward_lands_on_the_model_and_says_what_is_unreachable() {
        let pump = Pump::preset(pumpbench_model::pump::Preset::III);
        let opt = ModelOptions::default();
        let drive = Drive {
            p0_pa: 30e3,
            freq_hz: 3.0,
            sequence: Default::default(),
        };
        let c = choose_freq(&pump, &opt, &drive, 0.4e-9, 0.5, 20.0).unwrap();
        assert!((c.q_model_m3_s / 0.4e-9 - 1.0).abs() < 0.005, "{c:?}");
        assert!(c.slope_m3_s_per_hz > 0.0);
        let e = choose_freq(&pump, &opt, &drive, 50e-9, 0.5, 20.0).unwrap_err();
        assert!(e.to_string().contains("cannot be reached"), "{e}");
    }
}

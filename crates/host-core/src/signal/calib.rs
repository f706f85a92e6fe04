//! Streaming flow calibration (paper §"Experimental setup", docs/MODEL.md §"Sensors and
//! calibration"):
//!
//! ```text
//!   Q(t) = ΔP(t) · Q_av / ( (1/(k·T)) ∫_{t0}^{t0+T} ΔP dt ),   k = mean_factor (paper: 2)
//! ```
//!
//! with T one pump cycle (steps × step period, given by the caller) and the
//! denominator averaged over all whole steady cycles seen so far:
//! `(1/(k·T)) ∫ΔP dt → mean_dp / k` with `mean_dp` the mean of the per-cycle means.
//! Hence the scale is `Q/ΔP = k · Q_av / mean_dp`, and the calibrated Q has the mean
//! `k · Q_av` over the averaged cycles (with `k = 1` it is exactly Q_av). The paper's
//! `k = 2` stems from its open (unclosed) connection scheme.
//!
//! # Integration
//! ∫ΔP dt is the trapezoid rule over the samples (second order, error O(h²·ΔP″) per unit
//! time for smooth ΔP; exact for ΔP linear between samples). Cycle boundaries that fall
//! between samples are placed by linear interpolation, so each window integrates the
//! piecewise-linear interpolant of the samples *exactly* from `t0` to `t0 + T`, and
//! adjacent windows tile the time axis without gap or overlap.
//!
//! # Streaming
//! The caller reports cycle starts (`cycle_start(k, t)`, from the unit's step events)
//! and pushes (t, ΔP) samples in time order. A cycle start may come late (after samples
//! past `t`) by up to `history_len` samples: it is back-filled from a fixed ring of recent
//! samples. All buffers are allocated in [`Calibrator::new`]; `push` does not allocate.

use crate::signal::error::SignalError;
use std::collections::VecDeque;

/// Default `mean_factor`: the paper's division by 2 (open connection scheme).
pub const DEFAULT_MEAN_FACTOR: f64 = 2.0;
/// Default number of recent samples kept to back-fill late cycle starts.
pub const DEFAULT_HISTORY_LEN: usize = 4096;
/// Most cycle windows open at once (normally one or two).
pub const MAX_OPEN_CYCLES: usize = 4;
/// Completed-cycle statistics kept until [`Calibrator::pop_cycle`] takes them.
pub const MAX_PENDING_CYCLE_STATS: usize = 16;
/// Default smallest |mean ΔP| over the averaged cycles that gives a calibration, Pa.
pub const DEFAULT_MIN_ABS_MEAN_DP_PA: f64 = 1e-6;

/// Calibrator settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CalibratorSettings {
    /// One pump cycle T = steps × step period, s.
    pub cycle_period_s: f64,
    /// k in the denominator (1/(k·T))∫ΔP dt; the paper's 2.
    pub mean_factor: f64,
    /// Cycles with a smaller index are integrated and reported but not averaged
    /// (settling). 0 averages every cycle.
    pub first_steady_cycle: u32,
    /// A sample gap longer than this abandons the cycles it falls in, s.
    pub max_sample_gap_s: f64,
    /// Smallest |mean ΔP| that calibrates, Pa.
    pub min_abs_mean_dp_pa: f64,
    /// Recent samples kept to back-fill late cycle starts.
    pub history_len: usize,
}

impl CalibratorSettings {
    /// Defaults for a cycle of `cycle_period_s`: k = 2, cycle 0 settles, no gap limit.
    pub fn new(cycle_period_s: f64) -> Self {
        CalibratorSettings {
            cycle_period_s,
            mean_factor: DEFAULT_MEAN_FACTOR,
            first_steady_cycle: 1,
            max_sample_gap_s: f64::INFINITY,
            min_abs_mean_dp_pa: DEFAULT_MIN_ABS_MEAN_DP_PA,
            history_len: DEFAULT_HISTORY_LEN,
        }
    }

    /// Defaults for a sequence of `steps` steps of `step_period_s` each (T = steps ·
    /// step period; docs/MODEL.md §"Sequence": a cycle is 6/f for the default sequence).
    pub fn from_sequence(steps: usize, step_period_s: f64) -> Self {
        Self::new(steps as f64 * step_period_s)
    }

    fn validate(&self) -> Result<(), SignalError> {
        let check = |ok: bool, name, value, allowed| {
            if ok {
                Ok(())
            } else {
                Err(SignalError::InvalidSetting {
                    name,
                    value,
                    allowed,
                })
            }
        };
        let t = self.cycle_period_s;
        check(t.is_finite() && t > 0.0, "cycle_period_s", t, "finite, > 0")?;
        let k = self.mean_factor;
        check(k.is_finite() && k > 0.0, "mean_factor", k, "finite, > 0")?;
        let g = self.max_sample_gap_s;
        check(g > 0.0, "max_sample_gap_s", g, "> 0 (may be infinite)")?;
        let m = self.min_abs_mean_dp_pa;
        check(
            m.is_finite() && m >= 0.0,
            "min_abs_mean_dp_pa",
            m,
            "finite, >= 0",
        )?;
        let h = self.history_len;
        check(h >= 2, "history_len", h as f64, ">= 2")
    }
}

/// Why the output is not calibrated yet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Uncalibrated {
    /// Q_av is not known yet (balance still measuring, no `--q-av`).
    NoQav,
    /// No whole steady cycle has been integrated yet.
    NoWholeCycle,
    /// The mean ΔP over the averaged cycles is (nearly) zero: no scale.
    MeanDpTooSmall,
}

/// One output sample.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CalibratedSample {
    /// Time, s.
    pub t_s: f64,
    /// ΔP, Pa.
    pub dp_pa: f64,
    /// Calibrated flow, m³/s; `None` while uncalibrated.
    pub q_m3_s: Option<f64>,
}

/// Statistics of one completed cycle window [t0, t0 + T].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CycleStats {
    /// Cycle number (from the step events).
    pub cycle_index: u32,
    /// Window start t0, s.
    pub t_start_s: f64,
    /// Window end t0 + T, s.
    pub t_end_s: f64,
    /// ∫ΔP dt over the window, Pa·s.
    pub dp_integral_pa_s: f64,
    /// Mean ΔP over the window, (1/T)∫ΔP dt, Pa.
    pub mean_dp_pa: f64,
    /// Whether the cycle entered the calibration average.
    pub steady: bool,
}

/// Event counters (never silent about dropped data).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CalibratorCounters {
    /// Samples accepted.
    pub samples: u64,
    /// Cycle windows completed.
    pub cycles_completed: u64,
    /// Cycle windows abandoned over a sample gap.
    pub cycles_abandoned: u64,
    /// Completed-cycle statistics dropped because nobody popped them.
    pub cycle_stats_dropped: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Window {
    cycle_index: u32,
    t_start_s: f64,
    t_end_s: f64,
    integral_pa_s: f64,
}

impl Window {
    /// Adds the exact integral of the linear interpolant of (ta, ya)–(tb, yb) over its
    /// overlap with the window.
    fn add_segment(&mut self, ta: f64, ya: f64, tb: f64, yb: f64) {
        let lo = ta.max(self.t_start_s);
        let hi = tb.min(self.t_end_s);
        if hi <= lo {
            return;
        }
        let at = |t: f64| {
            if t == ta {
                ya
            } else if t == tb {
                yb
            } else {
                ya + (yb - ya) * ((t - ta) / (tb - ta))
            }
        };
        self.integral_pa_s += 0.5 * (hi - lo) * (at(lo) + at(hi));
    }
}

/// The streaming calibrator.
#[derive(Debug, Clone)]
pub struct Calibrator {
    settings: CalibratorSettings,
    q_av_m3_s: Option<f64>,
    open: [Option<Window>; MAX_OPEN_CYCLES],
    last_cycle: Option<(u32, f64)>,
    history: VecDeque<(f64, f64)>,
    steady_cycles: u64,
    steady_mean_dp_sum_pa: f64,
    pending: VecDeque<CycleStats>,
    counters: CalibratorCounters,
    /// Cycles with a lower index are not steady (raised after a link gap).
    steady_from_cycle: u32,
}

impl Calibrator {
    /// A calibrator; validates the settings and allocates its buffers.
    pub fn new(settings: CalibratorSettings) -> Result<Self, SignalError> {
        settings.validate()?;
        Ok(Calibrator {
            settings,
            q_av_m3_s: None,
            open: [None; MAX_OPEN_CYCLES],
            last_cycle: None,
            history: VecDeque::with_capacity(settings.history_len),
            steady_cycles: 0,
            steady_mean_dp_sum_pa: 0.0,
            pending: VecDeque::with_capacity(MAX_PENDING_CYCLE_STATS),
            counters: CalibratorCounters::default(),
            steady_from_cycle: settings.first_steady_cycle,
        })
    }

    /// Cycles before `cycle_index` do not count as steady (after a link gap the pump
    /// restarts from rest, so its first cycle is a transient like the run's first).
    /// Never lowers the bound.
    pub fn set_steady_from_cycle(&mut self, cycle_index: u32) {
        self.steady_from_cycle = self.steady_from_cycle.max(cycle_index);
    }

    /// Abandons every open cycle window (the link was lost: those cycles are incomplete).
    pub fn abandon_open(&mut self) {
        for w in &mut self.open {
            if w.take().is_some() {
                self.counters.cycles_abandoned += 1;
            }
        }
    }

    /// The settings.
    pub fn settings(&self) -> &CalibratorSettings {
        &self.settings
    }

    /// Sets Q_av (from the balance's [`crate::qav::QavEstimator`] or `--q-av`), m³/s.
    pub fn set_q_av_m3_s(&mut self, q_av_m3_s: f64) -> Result<(), SignalError> {
        if !q_av_m3_s.is_finite() {
            return Err(SignalError::NonFinite {
                what: "q_av_m3_s",
                value: q_av_m3_s,
            });
        }
        self.q_av_m3_s = Some(q_av_m3_s);
        Ok(())
    }

    /// Q_av in use, m³/s.
    pub fn q_av_m3_s(&self) -> Option<f64> {
        self.q_av_m3_s
    }

    /// Cycle `cycle_index` starts at `t_s` (unit time, s). Indices and times must
    /// increase. The window is [t_s, t_s + T].
    pub fn cycle_start(&mut self, cycle_index: u32, t_s: f64) -> Result<(), SignalError> {
        if !t_s.is_finite() {
            return Err(SignalError::NonFinite {
                what: "cycle start t_s",
                value: t_s,
            });
        }
        if let Some((last_cycle_index, last_t_s)) = self.last_cycle {
            if cycle_index <= last_cycle_index || t_s <= last_t_s {
                return Err(SignalError::CycleStartOutOfOrder {
                    cycle_index,
                    t_s,
                    last_cycle_index,
                    last_t_s,
                });
            }
        }
        let Some(slot) = self.open.iter().position(Option::is_none) else {
            return Err(SignalError::TooManyOpenCycles {
                cycle_index,
                max: MAX_OPEN_CYCLES,
            });
        };
        if let Some(&(oldest_t_s, _)) = self.history.front() {
            if t_s < oldest_t_s {
                return Err(SignalError::CycleStartTooLate {
                    cycle_index,
                    t_s,
                    oldest_t_s,
                });
            }
        }
        let mut window = Window {
            cycle_index,
            t_start_s: t_s,
            t_end_s: t_s + self.settings.cycle_period_s,
            integral_pa_s: 0.0,
        };
        // Back-fill from the history (only when the start is late).
        let mut abandoned = false;
        let mut prev: Option<(f64, f64)> = None;
        let late = self.history.back().is_some_and(|&(t, _)| t > t_s);
        for &(t, y) in self.history.iter().filter(|_| late) {
            if let Some((tp, yp)) = prev {
                if t > window.t_start_s {
                    if t - tp > self.settings.max_sample_gap_s && tp < window.t_end_s {
                        abandoned = true;
                    }
                    window.add_segment(tp, yp, t, y);
                }
            }
            prev = Some((t, y));
        }
        self.last_cycle = Some((cycle_index, t_s));
        if abandoned {
            self.counters.cycles_abandoned += 1;
            return Ok(());
        }
        let newest = self.history.back().map(|&(t, _)| t);
        if newest.is_some_and(|t| t >= window.t_end_s) {
            self.complete(window);
        } else {
            self.open[slot] = Some(window);
        }
        Ok(())
    }

    /// Pushes one sample at `t_s` (strictly after the previous) and returns it with its
    /// calibrated flow. Cycle windows that this sample closes are completed first, so
    /// the returned Q uses the newest calibration.
    pub fn push(&mut self, t_s: f64, dp_pa: f64) -> Result<CalibratedSample, SignalError> {
        if !t_s.is_finite() {
            return Err(SignalError::NonFinite {
                what: "sample t_s",
                value: t_s,
            });
        }
        if !dp_pa.is_finite() {
            return Err(SignalError::NonFinite {
                what: "sample dp_pa",
                value: dp_pa,
            });
        }
        if let Some(&(last_t_s, last_dp)) = self.history.back() {
            if t_s <= last_t_s {
                return Err(SignalError::TimeNotIncreasing { t_s, last_t_s });
            }
            let gap = t_s - last_t_s > self.settings.max_sample_gap_s;
            for i in 0..MAX_OPEN_CYCLES {
                let Some(mut w) = self.open[i] else { continue };
                if gap && last_t_s < w.t_end_s && t_s > w.t_start_s {
                    self.open[i] = None;
                    self.counters.cycles_abandoned += 1;
                    continue;
                }
                w.add_segment(last_t_s, last_dp, t_s, dp_pa);
                if t_s >= w.t_end_s {
                    self.open[i] = None;
                    self.complete(w);
                } else {
                    self.open[i] = Some(w);
                }
            }
        }
        if self.history.len() == self.settings.history_len {
            self.history.pop_front();
        }
        self.history.push_back((t_s, dp_pa));
        self.counters.samples += 1;
        Ok(CalibratedSample {
            t_s,
            dp_pa,
            q_m3_s: self.q_m3_s_from_dp(dp_pa),
        })
    }

    fn complete(&mut self, w: Window) {
        let mean_dp_pa = w.integral_pa_s / self.settings.cycle_period_s;
        let steady = w.cycle_index >= self.steady_from_cycle;
        if steady {
            self.steady_cycles += 1;
            self.steady_mean_dp_sum_pa += mean_dp_pa;
        }
        self.counters.cycles_completed += 1;
        if self.pending.len() == MAX_PENDING_CYCLE_STATS {
            self.pending.pop_front();
            self.counters.cycle_stats_dropped += 1;
        }
        self.pending.push_back(CycleStats {
            cycle_index: w.cycle_index,
            t_start_s: w.t_start_s,
            t_end_s: w.t_end_s,
            dp_integral_pa_s: w.integral_pa_s,
            mean_dp_pa,
            steady,
        });
    }

    /// Takes the oldest completed cycle's statistics (in completion order).
    pub fn pop_cycle(&mut self) -> Option<CycleStats> {
        self.pending.pop_front()
    }

    /// Whole steady cycles averaged so far.
    pub fn steady_cycles(&self) -> u64 {
        self.steady_cycles
    }

    /// Mean ΔP over the averaged cycles (mean of the per-cycle means), Pa.
    pub fn mean_dp_pa(&self) -> Option<f64> {
        (self.steady_cycles > 0).then(|| self.steady_mean_dp_sum_pa / self.steady_cycles as f64)
    }

    /// Why the output is uncalibrated, or `None` when it is calibrated.
    pub fn uncalibrated_reason(&self) -> Option<Uncalibrated> {
        self.scale().err()
    }

    fn scale(&self) -> Result<f64, Uncalibrated> {
        let q_av = self.q_av_m3_s.ok_or(Uncalibrated::NoQav)?;
        let mean_dp = self.mean_dp_pa().ok_or(Uncalibrated::NoWholeCycle)?;
        if mean_dp.is_nan() || mean_dp.abs() <= self.settings.min_abs_mean_dp_pa {
            return Err(Uncalibrated::MeanDpTooSmall);
        }
        Ok(self.settings.mean_factor * q_av / mean_dp)
    }

    /// The scale Q/ΔP = k · Q_av / mean ΔP, m³/(s·Pa), once calibrated.
    pub fn scale_m3_s_per_pa(&self) -> Option<f64> {
        self.scale().ok()
    }

    /// Q for a ΔP with the current calibration, m³/s (also for re-scaling earlier
    /// samples once the calibration exists).
    pub fn q_m3_s_from_dp(&self, dp_pa: f64) -> Option<f64> {
        self.scale().ok().map(|s| s * dp_pa)
    }

    /// Counters so far.
    pub fn counters(&self) -> CalibratorCounters {
        self.counters
    }
}

/// RMS of `measured − model` over one cycle of aligned samples (same time grid, uniform
/// spacing): √(Σ(m_i − q_i)²/n). For the live comparison of measured and model Q(t).
pub fn rms_per_cycle(measured: &[f64], model: &[f64]) -> Result<f64, SignalError> {
    if measured.len() != model.len() {
        return Err(SignalError::LengthMismatch {
            measured: measured.len(),
            model: model.len(),
        });
    }
    let mut acc = RmsDiff::default();
    for (&m, &q) in measured.iter().zip(model) {
        acc.push(m, q);
    }
    acc.rms().ok_or(SignalError::Empty)
}

/// Streaming form of [`rms_per_cycle`]: push aligned pairs, read the RMS at a cycle
/// boundary, reset.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RmsDiff {
    sum_sq: f64,
    n: u64,
}

impl RmsDiff {
    /// Adds one aligned pair.
    pub fn push(&mut self, measured: f64, model: f64) {
        let d = measured - model;
        self.sum_sq += d * d;
        self.n += 1;
    }

    /// Pairs so far.
    pub fn len(&self) -> u64 {
        self.n
    }

    /// True before the first pair.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// √(mean squared difference), `None` when empty.
    pub fn rms(&self) -> Option<f64> {
        (self.n > 0).then(|| (self.sum_sq / self.n as f64).sqrt())
    }

    /// Returns the RMS and starts over (at a cycle boundary).
    pub fn take(&mut self) -> Option<f64> {
        let r = self.rms();
        *self = RmsDiff::default();
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_are_validated() {
        let mut s = CalibratorSettings::new(1.0);
        s.mean_factor = 0.0;
        assert!(matches!(
            Calibrator::new(s),
            Err(SignalError::InvalidSetting {
                name: "mean_factor",
                ..
            })
        ));
        assert!(Calibrator::new(CalibratorSettings::new(f64::NAN)).is_err());
        assert_eq!(
            CalibratorSettings::from_sequence(6, 0.2).cycle_period_s,
            6.0 * 0.2
        );
    }

    #[test]
    fn segment_clipping_is_exact_for_linear_data() {
        let mut w = Window {
            cycle_index: 0,
            t_start_s: 0.25,
            t_end_s: 0.75,
            integral_pa_s: 0.0,
        };
        // y = 4t on [0, 1]: ∫_{0.25}^{0.75} 4t dt = 2(0.5625 − 0.0625) = 1.
        w.add_segment(0.0, 0.0, 1.0, 4.0);
        assert!((w.integral_pa_s - 1.0).abs() < 1e-15);
    }

    #[test]
    fn rms_helper() {
        assert_eq!(
            rms_per_cycle(&[1.0, 3.0], &[0.0, 0.0]).unwrap(),
            5f64.sqrt()
        );
        assert_eq!(
            rms_per_cycle(&[1.0], &[]),
            Err(SignalError::LengthMismatch {
                measured: 1,
                model: 0
            })
        );
        assert_eq!(rms_per_cycle(&[], &[]), Err(SignalError::Empty));
        let mut r = RmsDiff::default();
        r.push(2.0, 0.0);
        assert_eq!(r.take(), Some(2.0));
        assert!(r.is_empty());
    }
}

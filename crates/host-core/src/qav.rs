//! Q_av from the balance (docs/MODEL.md §"Sensors and calibration"): the least-squares slope of
//! mass vs time over the steady part of the run, divided by the water density.
//!
//! ```text
//!   slope = Σ(t−t̄)(m−m̄) / Σ(t−t̄)²,   s² = Σ r² / (n−2),   se(slope) = s / √Σ(t−t̄)²
//!   Q_av = slope / ρ,                 se(Q_av) = se(slope) / ρ
//! ```
//!
//! Running sums, in constant memory however long the run (a day of 5 Hz readings is
//! 432,000 points): Welford's updates of the means and of the centred sums Σ(t−t̄)²,
//! Σ(t−t̄)(m−m̄), Σ(m−m̄)² (no cancellation from large t or m offsets), and
//! Σ r² = Σ(m−m̄)² − slope·Σ(t−t̄)(m−m̄), clamped at 0, so exact data give se ≈ 0.

use pumpbench_bench::balance::error::BalanceError;

pub use pumpbench_bench::balance::WATER_DENSITY_20C_KG_M3;
/// Fewest points a fit accepts (n − 2 ≥ 1 degrees of freedom).
pub const MIN_FIT_POINTS: usize = 3;

/// Estimator settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct QavSettings {
    /// Density of the pumped water, kg/m³.
    pub water_density_kg_m3: f64,
    /// Readings before this time (the caller's clock, s) are not fitted (not steady yet).
    pub steady_from_s: f64,
    /// Whether readings carrying the unstable mark `?` are fitted.
    pub include_unstable: bool,
}

impl Default for QavSettings {
    fn default() -> Self {
        QavSettings {
            water_density_kg_m3: WATER_DENSITY_20C_KG_M3,
            steady_from_s: 0.0,
            include_unstable: false,
        }
    }
}

/// The fit result.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct QavEstimate {
    /// Average volume flow into the balance's reservoir, m³/s.
    pub q_av_m3_s: f64,
    /// Its standard error, m³/s.
    pub q_av_stderr_m3_s: f64,
    /// dm/dt, kg/s.
    pub slope_kg_s: f64,
    /// Standard error of the slope, kg/s.
    pub slope_stderr_kg_s: f64,
    /// Fitted mass at t = 0, kg.
    pub intercept_kg: f64,
    /// Residual standard deviation s, kg.
    pub residual_sd_kg: f64,
    /// Points fitted.
    pub points: usize,
    /// Time spanned by the fitted points, s.
    pub span_s: f64,
}

/// Welford's running means and centred sums of (t, m).
#[derive(Debug, Clone, Copy, Default)]
struct RunningSums {
    n: usize,
    t_mean: f64,
    m_mean: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    t_min: f64,
    t_max: f64,
}

impl RunningSums {
    fn push(&mut self, t: f64, m: f64) {
        if self.n == 0 {
            self.t_min = t;
            self.t_max = t;
        }
        self.n += 1;
        let nf = self.n as f64;
        let dt = t - self.t_mean;
        let dm = m - self.m_mean;
        self.t_mean += dt / nf;
        self.m_mean += dm / nf;
        self.sxx += dt * (t - self.t_mean);
        self.sxy += dt * (m - self.m_mean);
        self.syy += dm * (m - self.m_mean);
        self.t_min = self.t_min.min(t);
        self.t_max = self.t_max.max(t);
    }
}

/// The centred sums of closed segments, pooled (one slope, an intercept per segment).
#[derive(Debug, Clone, Copy, Default)]
struct Pooled {
    n: usize,
    segments: usize,
    sxx: f64,
    sxy: f64,
    syy: f64,
    t_min: f64,
    t_max: f64,
    /// Means of the latest closed segment (its intercept).
    last_t_mean: f64,
    last_m_mean: f64,
}

/// Collects (t, m) readings into running sums and fits the slope on demand.
///
/// The readings may fall into segments ([`QavEstimator::new_segment`], at every gap in the
/// run: the mass may step while no data arrive, and the pump stood still for an unknown
/// part of the gap). The fit is then the pooled within-segment regression: one slope,
/// an intercept per segment,
///
/// ```text
///   slope = Σ_k Sxy_k / Σ_k Sxx_k,   s² = (Σ_k Syy_k − slope·Σ_k Sxy_k) / (n − K − 1)
/// ```
///
/// which is the ordinary fit above when there is one segment (K = 1).
#[derive(Debug, Clone, Default)]
pub struct QavEstimator {
    settings: QavSettings,
    sums: RunningSums,
    closed: Pooled,
    skipped_unsteady: u64,
    skipped_unstable: u64,
}

impl QavEstimator {
    /// An estimator; the density must be finite and positive.
    pub fn new(settings: QavSettings) -> Result<Self, BalanceError> {
        let rho = settings.water_density_kg_m3;
        if !(rho.is_finite() && rho > 0.0) {
            return Err(BalanceError::InvalidSetting {
                name: "water_density_kg_m3",
                value: rho,
                allowed: "finite, > 0",
            });
        }
        if settings.steady_from_s.is_nan() {
            return Err(BalanceError::InvalidSetting {
                name: "steady_from_s",
                value: settings.steady_from_s,
                allowed: "not NaN",
            });
        }
        Ok(QavEstimator {
            settings,
            ..Default::default()
        })
    }

    /// The settings.
    pub fn settings(&self) -> &QavSettings {
        &self.settings
    }

    /// Offers a reading at `t_s` of `mass_kg`; returns whether it was kept for the fit.
    /// Non-finite values are refused.
    pub fn push(&mut self, t_s: f64, mass_kg: f64, stable: bool) -> Result<bool, BalanceError> {
        if !t_s.is_finite() {
            return Err(BalanceError::NonFinite {
                what: "t_s",
                value: t_s,
            });
        }
        if !mass_kg.is_finite() {
            return Err(BalanceError::NonFinite {
                what: "mass_kg",
                value: mass_kg,
            });
        }
        if t_s < self.settings.steady_from_s {
            self.skipped_unsteady += 1;
            return Ok(false);
        }
        if !stable && !self.settings.include_unstable {
            self.skipped_unstable += 1;
            return Ok(false);
        }
        self.sums.push(t_s, mass_kg);
        Ok(true)
    }

    /// Points kept so far.
    pub fn points(&self) -> usize {
        self.sums.n + self.closed.n
    }

    /// Closes the current segment: the readings from now on get their own intercept (a gap
    /// in the run). Does nothing while the current segment is empty.
    pub fn new_segment(&mut self) {
        let c = self.sums;
        if c.n == 0 {
            return;
        }
        let p = &mut self.closed;
        if p.n == 0 {
            p.t_min = c.t_min;
            p.t_max = c.t_max;
        }
        p.n += c.n;
        p.segments += 1;
        p.sxx += c.sxx;
        p.sxy += c.sxy;
        p.syy += c.syy;
        p.t_min = p.t_min.min(c.t_min);
        p.t_max = p.t_max.max(c.t_max);
        p.last_t_mean = c.t_mean;
        p.last_m_mean = c.m_mean;
        self.sums = RunningSums::default();
    }

    /// Segments with at least one point.
    pub fn segments(&self) -> usize {
        self.closed.segments + usize::from(self.sums.n > 0)
    }

    /// Readings dropped as before `steady_from_s`, and as unstable.
    pub fn skipped(&self) -> (u64, u64) {
        (self.skipped_unsteady, self.skipped_unstable)
    }

    /// Forgets every point.
    pub fn clear(&mut self) {
        self.sums = RunningSums::default();
        self.closed = Pooled::default();
        self.skipped_unsteady = 0;
        self.skipped_unstable = 0;
    }

    /// The least-squares fit; refuses fewer than [`MIN_FIT_POINTS`] points or points all
    /// at one time.
    pub fn estimate(&self) -> Result<QavEstimate, BalanceError> {
        let c = self.sums;
        let p = self.closed;
        let segments = self.segments();
        let n = c.n + p.n;
        let (sxx, sxy, syy) = (c.sxx + p.sxx, c.sxy + p.sxy, c.syy + p.syy);
        let (t_min, t_max) = match (c.n, p.n) {
            (0, _) => (p.t_min, p.t_max),
            (_, 0) => (c.t_min, c.t_max),
            _ => (c.t_min.min(p.t_min), c.t_max.max(p.t_max)),
        };
        // The intercept of the latest segment.
        let (t_mean, m_mean) = if c.n > 0 {
            (c.t_mean, c.m_mean)
        } else {
            (p.last_t_mean, p.last_m_mean)
        };
        let min = MIN_FIT_POINTS + segments.saturating_sub(1);
        if n < min {
            return Err(BalanceError::TooFewPoints { points: n, min });
        }
        let nf = n as f64;
        if sxx.is_nan() || sxx <= 0.0 || t_max <= t_min {
            return Err(BalanceError::DegenerateTimes { points: n });
        }
        let slope = sxy / sxx;
        let ssr = (syy - slope * sxy).max(0.0);
        let s = (ssr / (nf - segments.max(1) as f64 - 1.0)).sqrt();
        let se = s / sxx.sqrt();
        let rho = self.settings.water_density_kg_m3;
        Ok(QavEstimate {
            q_av_m3_s: slope / rho,
            q_av_stderr_m3_s: se / rho,
            slope_kg_s: slope,
            slope_stderr_kg_s: se,
            intercept_kg: m_mean - slope * t_mean,
            residual_sd_kg: s,
            points: n,
            span_s: t_max - t_min,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The running sums against the two-pass formulas over a day of 5 Hz readings with
    /// large offsets in t and m (a long run's balance: 24 h, 300 g in the beaker).
    #[test]
    fn running_sums_match_two_pass_over_a_day() {
        let mut e = QavEstimator::new(QavSettings::default()).unwrap();
        let mut pts = Vec::new();
        let mut x = 12345u64;
        for i in 0..432_000u64 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let noise = ((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2e-7;
            let t = 1e5 + i as f64 * 0.2;
            let m = 0.3 + 6e-10 * t + noise;
            e.push(t, m, true).unwrap();
            pts.push((t, m));
        }
        let n = pts.len() as f64;
        let tm = pts.iter().map(|p| p.0).sum::<f64>() / n;
        let mm = pts.iter().map(|p| p.1).sum::<f64>() / n;
        let sxx: f64 = pts.iter().map(|p| (p.0 - tm).powi(2)).sum();
        let sxy: f64 = pts.iter().map(|p| (p.0 - tm) * (p.1 - mm)).sum();
        let slope = sxy / sxx;
        let ssr: f64 = pts
            .iter()
            .map(|p| ((p.1 - mm) - slope * (p.0 - tm)).powi(2))
            .sum();
        let se = (ssr / (n - 2.0)).sqrt() / sxx.sqrt();
        let got = e.estimate().unwrap();
        assert_eq!(got.points, 432_000);
        assert!(
            (got.slope_kg_s / slope - 1.0).abs() < 1e-9,
            "{got:?} vs {slope}"
        );
        assert!(
            (got.slope_stderr_kg_s / se - 1.0).abs() < 1e-6,
            "{got:?} vs {se}"
        );
        assert!((got.span_s - 86_399.8).abs() < 1e-6);
    }

    #[test]
    fn refuses_too_few_and_degenerate() {
        let mut e = QavEstimator::new(QavSettings::default()).unwrap();
        e.push(0.0, 1.0, true).unwrap();
        e.push(1.0, 2.0, true).unwrap();
        assert!(matches!(
            e.estimate(),
            Err(BalanceError::TooFewPoints { points: 2, min: 3 })
        ));
        let mut e = QavEstimator::new(QavSettings::default()).unwrap();
        for _ in 0..3 {
            e.push(1.0, 2.0, true).unwrap();
        }
        assert!(matches!(
            e.estimate(),
            Err(BalanceError::DegenerateTimes { points: 3 })
        ));
        assert!(QavEstimator::new(QavSettings {
            water_density_kg_m3: 0.0,
            ..Default::default()
        })
        .is_err());
    }

    /// Segments: one slope with an intercept each, against the normal equations solved
    /// directly (two passes over the points), and unbiased by a step of the mass between
    /// segments (a plain fit over all points is biased by it).
    #[test]
    fn segments_share_the_slope_and_each_have_an_intercept() {
        let slope = 2.5e-10; // kg/s: 0.25 µL/s
        let mut e = QavEstimator::new(QavSettings::default()).unwrap();
        let mut plain = QavEstimator::new(QavSettings::default()).unwrap();
        let mut pts: Vec<(usize, f64, f64)> = Vec::new();
        let mut x = 99u64;
        // Three segments; the mass steps up by 0.4 mg at each gap, the time jumps by 3 s.
        for (k, (t0, n)) in [(0.0, 40), (11.0, 25), (20.0, 60)].into_iter().enumerate() {
            if k > 0 {
                e.new_segment();
                e.new_segment(); // a second call with nothing in between changes nothing
            }
            for i in 0..n {
                x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let noise = ((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2e-7;
                let t = t0 + i as f64 * 0.2;
                let m = 0.02 + 0.4e-6 * k as f64 + slope * t + noise;
                e.push(t, m, true).unwrap();
                plain.push(t, m, true).unwrap();
                pts.push((k, t, m));
            }
        }
        assert_eq!(e.segments(), 3);
        assert_eq!(e.points(), 125);
        // Two passes: per-segment means, then the pooled sums.
        let mean = |k: usize, f: fn(&(usize, f64, f64)) -> f64| {
            let v: Vec<f64> = pts.iter().filter(|p| p.0 == k).map(f).collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        let (mut sxx, mut sxy) = (0.0, 0.0);
        for p in &pts {
            let (tm, mm) = (mean(p.0, |p| p.1), mean(p.0, |p| p.2));
            sxx += (p.1 - tm).powi(2);
            sxy += (p.1 - tm) * (p.2 - mm);
        }
        let direct = sxy / sxx;
        let ssr: f64 = pts
            .iter()
            .map(|p| {
                let (tm, mm) = (mean(p.0, |p| p.1), mean(p.0, |p| p.2));
                ((p.2 - mm) - direct * (p.1 - tm)).powi(2)
            })
            .sum();
        let se = (ssr / (125.0 - 3.0 - 1.0)).sqrt() / sxx.sqrt();
        let got = e.estimate().unwrap();
        assert!(
            (got.slope_kg_s / direct - 1.0).abs() < 1e-9,
            "{got:?} vs {direct}"
        );
        assert!(
            (got.slope_stderr_kg_s / se - 1.0).abs() < 1e-6,
            "{got:?} vs {se}"
        );
        assert!((got.slope_kg_s - slope).abs() < 4.0 * se, "{got:?}");
        // The intercept is the last segment's.
        assert!((got.intercept_kg - (0.02 + 0.8e-6)).abs() < 1e-7, "{got:?}");
        let biased = plain.estimate().unwrap();
        assert!(
            (biased.slope_kg_s - slope).abs() > 10.0 * se,
            "the steps bias a single fit: {biased:?}"
        );
        // A segment needs its own intercept: 2 segments of 2 points are too few.
        let mut e = QavEstimator::new(QavSettings::default()).unwrap();
        e.push(0.0, 1.0, true).unwrap();
        e.push(1.0, 2.0, true).unwrap();
        e.new_segment();
        e.push(5.0, 1.0, true).unwrap();
        assert!(matches!(
            e.estimate(),
            Err(BalanceError::TooFewPoints { points: 3, min: 4 })
        ));
    }
}

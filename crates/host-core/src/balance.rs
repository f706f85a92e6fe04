//! The core's balance part: the Q_av fit over the balance's readings ([`QavEstimator`]),
//! the readings offered and left out, and why Q_av is still unknown when it is.

use crate::qav::{QavEstimate, QavEstimator, QavSettings, MIN_FIT_POINTS};

/// The balance fit with its bookkeeping.
#[derive(Debug, Clone, Default)]
pub struct BalanceFit {
    /// The fit (None when it could not be set up, e.g. a bad density).
    est: Option<QavEstimator>,
    /// Readings needed before the first estimate (at least [`MIN_FIT_POINTS`]), plus one
    /// per gap (each segment of the fit has its own intercept).
    min_readings: usize,
    /// Readings offered, in all.
    readings: u64,
    /// Readings left out of the fit as taken in a gap or a restart's warm-up.
    in_gaps: u64,
    /// The first problem a balance task reported (silence, garbage, a lost port).
    problem: Option<String>,
}

impl BalanceFit {
    /// A fit with `settings` that gives its first estimate after `min_readings` readings
    /// (at least [`MIN_FIT_POINTS`]).
    pub fn new(settings: QavSettings, min_readings: usize) -> Self {
        BalanceFit {
            est: QavEstimator::new(settings).ok(),
            min_readings: min_readings.max(MIN_FIT_POINTS),
            ..Default::default()
        }
    }

    /// A fresh fit with `settings` (a plan's next segment), the counts of readings and the
    /// first problem kept.
    pub fn restart(&mut self, settings: QavSettings) {
        self.est = QavEstimator::new(settings).ok();
    }

    /// A gap: the fit starts a new segment (one slope, an intercept per segment).
    pub fn new_segment(&mut self) {
        if let Some(est) = self.est.as_mut() {
            est.new_segment();
        }
    }

    /// Readings needed before an estimate: the minimum plus one per segment after the first.
    fn needed(&self) -> usize {
        let segments = self.est.as_ref().map_or(1, QavEstimator::segments);
        self.min_readings + segments.saturating_sub(1)
    }

    /// A reading of `mass_kg` (`stable` as the balance marked it) at `pumping_t_s`, the
    /// run time with the gaps taken out; `None` when the pump did not run its table (a gap
    /// or a restart's warm-up: the reading is counted, not fitted). Returns the new
    /// estimate when the fit has enough points and gives a positive Q_av.
    pub fn offer(
        &mut self,
        pumping_t_s: Option<f64>,
        mass_kg: f64,
        stable: bool,
    ) -> Option<QavEstimate> {
        self.readings += 1;
        let Some(t_s) = pumping_t_s else {
            self.in_gaps += 1;
            return None;
        };
        let needed = self.needed();
        let est = self.est.as_mut()?;
        if !(est.push(t_s, mass_kg, stable).unwrap_or(false) && est.points() >= needed) {
            return None;
        }
        est.estimate().ok().filter(|e| e.q_av_m3_s > 0.0)
    }

    /// A balance task reported a problem: the first one is kept for [`Self::unknown_note`].
    pub fn note_problem(&mut self, text: &str) {
        if self.problem.is_none() {
            self.problem = Some(text.to_string());
        }
    }

    /// Readings offered, in all.
    pub fn readings(&self) -> u64 {
        self.readings
    }

    /// Why Q_av is unknown from this fit, for the summary's `q_av_note` (`steady_from_s`:
    /// the pumping time from which readings count, as configured).
    pub fn unknown_note(&self, steady_from_s: f64) -> String {
        let why = match (&self.est, self.readings) {
            (_, 0) => "no reading from the balance".to_string(),
            (Some(est), n) => {
                let (unsteady, unstable) = est.skipped();
                let mut why = format!(
                    "{n} balance readings, {} in the steady part (from {steady_from_s:.1} s of pumping); at least {} are needed",
                    est.points(),
                    self.needed(),
                );
                for (count, what) in [
                    (unsteady, "before it"),
                    (unstable, "marked unstable"),
                    (self.in_gaps, "in link gaps or restart warm-ups"),
                ] {
                    if count > 0 {
                        why += &format!(", {count} {what}");
                    }
                }
                why
            }
            (None, n) => format!("{n} balance readings, no fit"),
        };
        match &self.problem {
            Some(p) => format!("Q(t) is not calibrated: {why}; {p}"),
            None => format!("Q(t) is not calibrated: {why}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fit(min_readings: usize) -> BalanceFit {
        BalanceFit::new(
            QavSettings {
                water_density_kg_m3: 1000.0,
                steady_from_s: 2.0,
                include_unstable: false,
            },
            min_readings,
        )
    }

    /// Mass of water pumped at 0.5 µL/s (5e-10 m³/s, 5e-7 kg/s) from `m0_kg`.
    fn mass(m0_kg: f64, t_s: f64) -> f64 {
        m0_kg + 5e-7 * t_s
    }

    #[test]
    fn estimates_once_enough_steady_readings_are_in() {
        let mut f = fit(4);
        let mut first = None;
        for i in 0..20 {
            let t = f64::from(i) * 0.5;
            if let Some(e) = f.offer(Some(t), mass(0.1, t), true) {
                first.get_or_insert((t, e.q_av_m3_s));
            }
        }
        // Readings from 2.0 s count: 2.0, 2.5, 3.0, 3.5 are the first four.
        let (t, q) = first.expect("an estimate");
        assert_eq!(t, 3.5);
        assert!((q - 5e-10).abs() < 1e-15, "{q}");
        assert_eq!(f.readings(), 20);
    }

    #[test]
    fn readings_in_gaps_are_counted_not_fitted_and_each_gap_needs_one_more() {
        let mut f = fit(3);
        for t in [3.0, 4.0] {
            assert!(f.offer(Some(t), mass(0.1, t), true).is_none());
        }
        f.new_segment();
        assert!(f.offer(None, 5.0, true).is_none(), "in a gap: not fitted");
        // The mass stepped during the gap; the new segment has its own intercept and the fit
        // needs 3 + 1 points: two more.
        assert!(f.offer(Some(6.0), mass(0.2, 6.0), true).is_none());
        let e = f
            .offer(Some(7.0), mass(0.2, 7.0), true)
            .expect("4 points in 2 segments");
        assert!((e.q_av_m3_s - 5e-10).abs() < 1e-15, "{}", e.q_av_m3_s);
        let note = f.unknown_note(2.0);
        assert!(note.contains("5 balance readings"), "{note}");
        assert!(
            note.contains("1 in link gaps or restart warm-ups"),
            "{note}"
        );
    }

    #[test]
    fn the_note_says_why_and_keeps_the_first_problem() {
        let mut f = fit(5);
        assert_eq!(
            f.unknown_note(2.0),
            "Q(t) is not calibrated: no reading from the balance"
        );
        f.note_problem("the balance went silent");
        f.note_problem("a second problem");
        f.offer(Some(1.0), 0.1, true);
        f.offer(Some(3.0), 0.1, false);
        let note = f.unknown_note(2.0);
        assert!(note.starts_with("Q(t) is not calibrated: 2 balance readings, 0 in the steady part (from 2.0 s of pumping); at least 5 are needed"), "{note}");
        assert!(
            note.contains("1 before it") && note.contains("1 marked unstable"),
            "{note}"
        );
        assert!(note.ends_with("; the balance went silent"), "{note}");
    }

    #[test]
    fn a_falling_mass_gives_no_estimate() {
        let mut f = fit(3);
        let got: Vec<_> = (0..10)
            .filter_map(|i| {
                let t = 2.0 + f64::from(i);
                f.offer(Some(t), 0.1 - 1e-7 * t, true)
            })
            .collect();
        assert!(got.is_empty(), "{got:?}");
    }

    #[test]
    fn restart_starts_a_new_fit_and_keeps_the_counts() {
        let mut f = fit(3);
        for t in [3.0, 4.0, 5.0] {
            f.offer(Some(t), mass(0.1, t), true);
        }
        f.restart(QavSettings {
            water_density_kg_m3: 1000.0,
            steady_from_s: 10.0,
            include_unstable: false,
        });
        // The old points are gone: three new steady ones are needed (readings before 10 s
        // do not count), at a new rate.
        assert!(f.offer(Some(9.0), 0.3, true).is_none());
        assert!(f.offer(Some(10.0), 0.3 + 1e-6 * 10.0, true).is_none());
        assert!(f.offer(Some(11.0), 0.3 + 1e-6 * 11.0, true).is_none());
        let e = f
            .offer(Some(12.0), 0.3 + 1e-6 * 12.0, true)
            .expect("3 new points");
        assert!((e.q_av_m3_s - 1e-9).abs() < 1e-15, "{}", e.q_av_m3_s);
        assert_eq!(f.readings(), 7);
    }
}

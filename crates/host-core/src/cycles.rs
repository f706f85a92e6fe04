//! The cycle accumulators of the host core: the open cycle's sums and the totals of the
//! committed cycles, one type for both ([`CycleSums`]). Only whole steady cycles are
//! committed: a cycle is opened at its first edge, collects the samples in it, and at its
//! close is either added to the totals (it lost no sample) or dropped; a gap or a timestamp
//! jump discards the open cycle without closing it.

/// Sums over one cycle, or over all committed cycles.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CycleSums {
    /// Sum of the calibrated flow over the samples that had one, m³/s.
    pub q_sum_m3_s: f64,
    /// Samples with a calibrated flow.
    pub q_count: u64,
    /// Sum of ΔP over the samples, Pa.
    pub dp_sum_pa: f64,
    /// Samples.
    pub dp_count: u64,
    /// The model's net volume to the outlet, m³.
    pub model_volume_m3: f64,
    /// Duration, s (the committed totals only; the open cycle's is `t − start`).
    pub duration_s: f64,
}

impl CycleSums {
    /// Mean calibrated flow over the samples that had one, m³/s (`None` without any).
    pub fn mean_q_m3_s(&self) -> Option<f64> {
        (self.q_count > 0).then(|| self.q_sum_m3_s / self.q_count as f64)
    }

    /// Mean ΔP, Pa (`None` without samples).
    pub fn mean_dp_pa(&self) -> Option<f64> {
        (self.dp_count > 0).then(|| self.dp_sum_pa / self.dp_count as f64)
    }

    /// The model's mean outlet flow over `duration_s`, m³/s (`None` for no duration).
    pub fn model_q_m3_s(&self) -> Option<f64> {
        (self.duration_s > 0.0).then(|| self.model_volume_m3 / self.duration_s)
    }

    fn add(&mut self, other: &CycleSums, duration_s: f64) {
        self.q_sum_m3_s += other.q_sum_m3_s;
        self.q_count += other.q_count;
        self.dp_sum_pa += other.dp_sum_pa;
        self.dp_count += other.dp_count;
        self.model_volume_m3 += other.model_volume_m3;
        self.duration_s += duration_s;
    }
}

/// The open cycle and the committed totals.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CycleAccumulator {
    open: CycleSums,
    committed: CycleSums,
    /// Run time at which the open cycle began, s.
    open_t_s: f64,
    /// Samples lost before the open cycle began (a cycle that lost samples is not averaged).
    lost_at_open: u64,
}

impl CycleAccumulator {
    /// The open cycle's sums so far.
    pub fn open(&self) -> &CycleSums {
        &self.open
    }

    /// The committed cycles' totals.
    pub fn committed(&self) -> &CycleSums {
        &self.committed
    }

    /// Run time at which the open cycle began, s.
    pub fn open_t_s(&self) -> f64 {
        self.open_t_s
    }

    /// Drops the open cycle's sums (a gap; the next cycle starts afresh).
    pub fn discard_open(&mut self) {
        self.open = CycleSums::default();
    }

    /// Starts a new open cycle at run time `t_s`, with `lost_samples` lost so far; the
    /// previous open sums are dropped (commit them first if they count).
    pub fn start(&mut self, t_s: f64, lost_samples: u64) {
        self.discard_open();
        self.open_t_s = t_s;
        self.lost_at_open = lost_samples;
    }

    /// Whether the open cycle is whole: it has samples and lost none (`lost_samples` is the
    /// count now).
    pub fn is_whole(&self, lost_samples: u64) -> bool {
        self.open.dp_count > 0 && lost_samples == self.lost_at_open
    }

    /// Adds the open cycle, ending at run time `t_end_s`, to the committed totals.
    pub fn commit(&mut self, t_end_s: f64) {
        let open = self.open;
        self.committed.add(&open, t_end_s - self.open_t_s);
    }

    /// One sample's ΔP, Pa.
    pub fn add_dp(&mut self, dp_pa: f64) {
        self.open.dp_sum_pa += dp_pa;
        self.open.dp_count += 1;
    }

    /// One sample's calibrated flow, m³/s.
    pub fn add_q(&mut self, q_m3_s: f64) {
        self.open.q_sum_m3_s += q_m3_s;
        self.open.q_count += 1;
    }

    /// The model's volume to the outlet since the last call, m³.
    pub fn add_model_volume(&mut self, volume_m3: f64) {
        self.open.model_volume_m3 += volume_m3;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cycle(acc: &mut CycleAccumulator, t0: f64, n: u64, dp: f64, q: Option<f64>) {
        acc.start(t0, 0);
        for _ in 0..n {
            acc.add_dp(dp);
            if let Some(q) = q {
                acc.add_q(q);
            }
        }
        acc.add_model_volume(2e-9);
    }

    #[test]
    fn whole_cycles_commit_their_sums_and_duration() {
        let mut acc = CycleAccumulator::default();
        cycle(&mut acc, 1.0, 4, 10.0, Some(1e-9));
        assert!(acc.is_whole(0));
        acc.commit(3.0);
        cycle(&mut acc, 3.0, 2, 40.0, Some(3e-9));
        acc.commit(4.0);
        let c = acc.committed();
        assert_eq!((c.dp_count, c.q_count), (6, 6));
        assert_eq!(c.duration_s, 3.0);
        assert_eq!(c.mean_dp_pa(), Some((4.0 * 10.0 + 2.0 * 40.0) / 6.0));
        assert!((c.mean_q_m3_s().unwrap() - (4e-9 + 6e-9) / 6.0).abs() < 1e-24);
        assert!((c.model_q_m3_s().unwrap() - 4e-9 / 3.0).abs() < 1e-24);
    }

    #[test]
    fn a_cycle_that_lost_samples_or_has_none_is_not_whole() {
        let mut acc = CycleAccumulator::default();
        acc.start(0.0, 5);
        assert!(!acc.is_whole(5), "no samples yet");
        acc.add_dp(1.0);
        assert!(acc.is_whole(5));
        assert!(!acc.is_whole(6), "a sample was lost since the cycle opened");
    }

    #[test]
    fn starting_or_discarding_drops_the_open_sums_only() {
        let mut acc = CycleAccumulator::default();
        cycle(&mut acc, 0.0, 3, 1.0, None);
        acc.commit(1.0);
        cycle(&mut acc, 1.0, 3, 1.0, None);
        acc.discard_open();
        assert_eq!(*acc.open(), CycleSums::default());
        acc.start(2.0, 0);
        assert_eq!(acc.open_t_s(), 2.0);
        assert_eq!(acc.committed().dp_count, 3);
        assert_eq!(acc.committed().mean_q_m3_s(), None, "no calibrated sample");
        assert_eq!(CycleSums::default().model_q_m3_s(), None);
    }
}

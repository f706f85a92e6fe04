//! The run's gaps: the link lost and back, and timestamp jumps bridged on the run-time
//! axis. Each gap is a span of run time in which the pump's state is unknown; the balance
//! fit takes its time with the gaps taken out ([`Gaps::pumping_time_s`]) and leaves out
//! the readings of a gap and of the warm-up period after a restart ([`Gaps::pumping_at`]).

/// The state while the link is down.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LinkDown {
    /// Run time of the last sample before the loss, s.
    pub t_lost_s: f64,
    /// Set when the link is back: host wall time of the gap, s, and connection attempts.
    pub restored: Option<(f64, u32)>,
}

/// The gaps so far and whether the link is down now.
#[derive(Debug, Clone, PartialEq)]
pub struct Gaps {
    /// (run time of the last sample before, run time of the restart), s.
    spans: Vec<(f64, f64)>,
    /// The link is down (or back but not restarted yet).
    down: Option<LinkDown>,
    /// Run time from which the pump runs its table again after the latest restart, s
    /// (the end of the restart's warm-up period; −∞ before any gap).
    pumping_from_s: f64,
    /// Timestamp jumps bridged as gaps.
    time_jumps: u64,
}

impl Default for Gaps {
    fn default() -> Self {
        Gaps {
            spans: Vec::new(),
            down: None,
            pumping_from_s: f64::NEG_INFINITY,
            time_jumps: 0,
        }
    }
}

impl Gaps {
    /// Whether the link is down (lost, and not restarted yet).
    pub fn link_down(&self) -> bool {
        self.down.is_some()
    }

    /// The link was lost after the sample at run time `t_lost_s`; false (nothing changes)
    /// when it is down already.
    pub fn lose(&mut self, t_lost_s: f64) -> bool {
        if self.down.is_some() {
            return false;
        }
        self.down = Some(LinkDown {
            t_lost_s,
            restored: None,
        });
        true
    }

    /// The link is back after `wall_gap_s` of host time (negative counts as 0) and
    /// `attempts` connection attempts; the gap ends at the restart edge.
    pub fn restore(&mut self, wall_gap_s: f64, attempts: u32) {
        if let Some(d) = self.down.as_mut() {
            d.restored = Some((wall_gap_s.max(0.0), attempts));
        }
    }

    /// The restart edge: the link is up again. Returns the state it was down in (the
    /// default, lost at 0 s and never restored, if it was not down).
    pub fn take_down(&mut self) -> LinkDown {
        self.down.take().unwrap_or_default()
    }

    /// The gap from `t_lost_s` ended with the restart edge at run time `t_s`; the pump
    /// runs its table again from `pumping_from_s` (after the warm-up period).
    pub fn resumed(&mut self, t_lost_s: f64, t_s: f64, pumping_from_s: f64) {
        self.spans.push((t_lost_s, t_s));
        self.pumping_from_s = pumping_from_s;
    }

    /// The pump runs its table again from run time `t_s` (a plan's next segment: its
    /// warm-up period pumps nothing).
    pub fn pumping_from(&mut self, t_s: f64) {
        self.pumping_from_s = t_s;
    }

    /// A timestamp jump bridged as a gap from `t_lost_s` to `t_new_s`.
    pub fn jumped(&mut self, t_lost_s: f64, t_new_s: f64) {
        self.time_jumps += 1;
        self.spans.push((t_lost_s, t_new_s));
    }

    /// Whether the pump runs its table at run time `t_s`: the link is up and `t_s` is past
    /// the latest restart's warm-up period.
    pub fn pumping_at(&self, t_s: f64) -> bool {
        self.down.is_none() && t_s >= self.pumping_from_s
    }

    /// Run time `t_s` with the gaps before it taken out (the pump stands still in a gap,
    /// so the balance's mass is linear in this time).
    pub fn pumping_time_s(&self, t_s: f64) -> f64 {
        let mut out = t_s;
        for &(lost, resumed) in &self.spans {
            if t_s >= resumed {
                out -= resumed - lost;
            } else if t_s > lost {
                out -= t_s - lost;
            }
        }
        out
    }

    /// Gaps so far (link gaps and timestamp jumps).
    pub fn count(&self) -> u64 {
        self.spans.len() as u64
    }

    /// Run time spent in gaps, s.
    pub fn total_s(&self) -> f64 {
        self.spans.iter().fold(0.0, |sum, (a, b)| sum + (b - a))
    }

    /// Timestamp jumps bridged as gaps.
    pub fn time_jumps(&self) -> u64 {
        self.time_jumps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_link_gap_is_lost_restored_and_resumed_once() {
        let mut g = Gaps::default();
        assert!(g.pumping_at(-1e9), "before any gap the pump always runs");
        assert!(g.lose(10.0));
        assert!(!g.lose(11.0), "a second loss while down changes nothing");
        assert!(g.link_down());
        assert!(!g.pumping_at(10.5));
        g.restore(-3.0, 2);
        let down = g.take_down();
        assert_eq!(down.t_lost_s, 10.0);
        assert_eq!(
            down.restored,
            Some((0.0, 2)),
            "a negative wall gap counts as 0"
        );
        g.resumed(down.t_lost_s, 14.0, 15.2);
        assert!(!g.link_down());
        assert!(
            !g.pumping_at(15.0),
            "the warm-up period after the restart pumps nothing"
        );
        assert!(g.pumping_at(15.2));
        assert_eq!(g.count(), 1);
        assert!((g.total_s() - 4.0).abs() < 1e-12);
        assert_eq!(g.time_jumps(), 0);
    }

    #[test]
    fn pumping_time_takes_every_gap_out() {
        let mut g = Gaps::default();
        g.resumed(10.0, 14.0, 14.0);
        g.jumped(20.0, 21.5);
        assert_eq!(g.time_jumps(), 1);
        // Before, inside and after each gap; compared with the time pumped, summed by hand.
        for (t, pumped) in [
            (5.0, 5.0),
            (12.0, 10.0),
            (14.0, 10.0),
            (18.0, 14.0),
            (21.0, 16.0),
            (30.0, 24.5),
        ] {
            assert!((g.pumping_time_s(t) - pumped).abs() < 1e-12, "t = {t}");
        }
        // Monotone: the balance's time never runs backwards.
        let mut last = f64::NEG_INFINITY;
        for i in 0..400 {
            let t = f64::from(i) * 0.1;
            let p = g.pumping_time_s(t);
            assert!(p >= last, "t = {t}");
            last = p;
        }
    }

    #[test]
    fn take_down_when_up_gives_the_default() {
        let mut g = Gaps::default();
        assert_eq!(g.take_down(), LinkDown::default());
    }

    #[test]
    fn pumping_from_moves_the_warm_up_bound_only() {
        let mut g = Gaps::default();
        g.pumping_from(5.0);
        assert!(!g.pumping_at(4.9) && g.pumping_at(5.0));
        assert_eq!((g.count(), g.pumping_time_s(7.0)), (0, 7.0));
    }
}

//! The table's schedule on the host: edge k of the run's table falls at run time
//! t₀ + k·step (t₀ re-anchored by every step event that arrives), the next edge to apply,
//! and the numbering of edges and cycles across link gaps. The host core applies the edges
//! whose events were lost from it, at their own times.

/// Where the table's edges fall and which comes next.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Schedule {
    /// Run time of table edge 0, s (`None` until the warm-up edge).
    t0_s: Option<f64>,
    /// Index of the next table edge to apply (cycle × steps + step).
    next_edge: u64,
    /// Edges and cycles of this segment of the run are counted from here (0 until the
    /// first link gap).
    edge_base: u64,
    cycle_base: u32,
    /// Edges applied from the schedule because their step event was lost.
    inferred_edges: u64,
}

impl Schedule {
    /// Run time of table edge 0, s, once known.
    pub fn t0_s(&self) -> Option<f64> {
        self.t0_s
    }

    /// Index of the next table edge to apply.
    pub fn next_edge(&self) -> u64 {
        self.next_edge
    }

    /// The first cycle number of this segment (0 until the first link gap).
    pub fn cycle_base(&self) -> u32 {
        self.cycle_base
    }

    /// Edges applied from the schedule because their step event was lost.
    pub fn inferred_edges(&self) -> u64 {
        self.inferred_edges
    }

    /// The warm-up edge at run time `t_s`: the table starts one period (`steps` × `step_s`)
    /// later, unless a step event has anchored it already.
    pub fn warm_up(&mut self, t_s: f64, steps: u64, step_s: f64) {
        if self.t0_s.is_none() {
            self.t0_s = Some(t_s + steps as f64 * step_s);
        }
    }

    /// The edge index of the unit's step `step_index` of its cycle `cycle_index` (counted
    /// in this segment).
    pub fn edge_index(&self, cycle_index: u32, step_index: u8, steps: u64) -> u64 {
        self.edge_base + u64::from(cycle_index) * steps + u64::from(step_index)
    }

    /// A step event says edge `k` fell at run time `t_s`: the schedule is re-anchored there.
    pub fn anchor(&mut self, k: u64, t_s: f64, step_s: f64) {
        self.t0_s = Some(t_s - k as f64 * step_s);
    }

    /// Run time of edge `k` on the schedule, s.
    pub fn edge_time_s(&self, k: u64, step_s: f64) -> Option<f64> {
        self.t0_s.map(|t0| t0 + k as f64 * step_s)
    }

    /// The edges before which are overdue at run time `t_s`: those more than two sample
    /// periods `dt_s` past their time. `Some(k)` (edges `next_edge..k`) when there are any.
    pub fn overdue_until(&self, t_s: f64, dt_s: f64, step_s: f64) -> Option<u64> {
        let t0 = self.t0_s?;
        let overdue = (t_s - 2.0 * dt_s - t0) / step_s;
        // Edges j with t0 + j·step < t − 2·dt, i.e. j < overdue.
        (overdue > self.next_edge as f64).then(|| overdue.ceil().min(u64::MAX as f64) as u64)
    }

    /// Edge `k` was applied (from its event, or from the schedule when `inferred`).
    pub fn applied(&mut self, k: u64, inferred: bool) {
        self.next_edge = k + 1;
        if inferred {
            self.inferred_edges += 1;
        }
    }

    /// The numbering jumps to edge `k` (a cycle counter that jumped further than its time
    /// allows).
    pub fn jump_to(&mut self, k: u64) {
        self.next_edge = k;
    }

    /// The link came back with the restart edge at run time `t_s`: edges and cycles are
    /// numbered past every cycle started before, and the table starts one period later.
    /// Returns the segment's first cycle number.
    pub fn restart(&mut self, t_s: f64, steps: u64, step_s: f64) -> u32 {
        self.cycle_base = u32::try_from(self.next_edge / steps + 1).unwrap_or(u32::MAX);
        self.edge_base = u64::from(self.cycle_base) * steps;
        self.next_edge = self.edge_base;
        self.t0_s = Some(t_s + steps as f64 * step_s - self.edge_base as f64 * step_s);
        self.cycle_base
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STEP_S: f64 = 0.2;

    #[test]
    fn the_table_starts_one_period_after_the_warm_up_and_follows_the_events() {
        let mut s = Schedule::default();
        assert_eq!(s.edge_time_s(0, STEP_S), None);
        s.warm_up(1.0, 6, STEP_S);
        s.warm_up(5.0, 6, STEP_S);
        assert!(
            (s.t0_s().unwrap() - 2.2).abs() < 1e-12,
            "the first warm-up anchors"
        );
        // Edge 7 (cycle 1, step 1) arrives 3 ms late: the schedule moves with it.
        let k = s.edge_index(1, 1, 6);
        assert_eq!(k, 7);
        s.anchor(k, 2.2 + 7.0 * STEP_S + 0.003, STEP_S);
        assert!((s.edge_time_s(8, STEP_S).unwrap() - (2.2 + 8.0 * STEP_S + 0.003)).abs() < 1e-12);
    }

    #[test]
    fn overdue_edges_are_those_two_periods_past_their_time() {
        let mut s = Schedule::default();
        s.warm_up(0.0, 6, STEP_S); // t0 = 1.2
        assert_eq!(
            s.overdue_until(1.2, 1e-3, STEP_S),
            None,
            "edge 0 is not late yet"
        );
        assert_eq!(s.overdue_until(1.2 + 0.0021, 1e-3, STEP_S), Some(1));
        assert_eq!(s.overdue_until(1.2 + 0.6021, 1e-3, STEP_S), Some(4));
        s.applied(0, true);
        s.applied(1, true);
        s.applied(2, false);
        assert_eq!(s.next_edge(), 3);
        assert_eq!(s.inferred_edges(), 2);
        assert_eq!(
            s.overdue_until(1.2 + 0.4, 1e-3, STEP_S),
            None,
            "edges 0–2 are applied"
        );
    }

    #[test]
    fn a_restart_numbers_past_every_cycle_started_before() {
        let mut s = Schedule::default();
        s.warm_up(0.0, 6, STEP_S);
        for k in 0..9 {
            s.applied(k, false);
        }
        // Edge 9 is in cycle 1; the restart numbers from cycle 2.
        let base = s.restart(10.0, 6, STEP_S);
        assert_eq!(base, 2);
        assert_eq!(s.next_edge(), 12);
        assert_eq!(
            s.edge_index(0, 0, 6),
            12,
            "the unit counts its cycles from 0 again"
        );
        assert!((s.edge_time_s(12, STEP_S).unwrap() - (10.0 + 6.0 * STEP_S)).abs() < 1e-9);
        s.jump_to(40);
        assert_eq!(s.next_edge(), 40);
    }
}

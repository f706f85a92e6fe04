//! The host core's time base: unit time → run time ([`TimeBase`]), and the track of the
//! batches received, from which a timestamp jump is told apart from lost batches
//! ([`BatchTrack`]).

/// Unit time → run time: t = (u − origin)·10⁻⁶ + shift, s. The origin is the unit time of
/// the warm-up edge; the shift moves when the unit's clock restarts across a link gap or
/// jumps, so that run time goes on.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TimeBase {
    origin_us: Option<u64>,
    shift_s: f64,
}

impl TimeBase {
    /// Sets the origin (the unit time of the first commanded edge), µs; later calls keep the
    /// first.
    pub fn set_origin(&mut self, t_unit_us: u64) {
        if self.origin_us.is_none() {
            self.origin_us = Some(t_unit_us);
        }
    }

    /// The origin, once known.
    pub fn origin_us(&self) -> Option<u64> {
        self.origin_us
    }

    /// Run time of unit time `t_unit_us`, s (relative to unit time 0 before the origin).
    pub fn run_time_s(&self, t_unit_us: u64) -> f64 {
        let o = self.origin_us.unwrap_or(0);
        (t_unit_us as f64 - o as f64) * 1e-6 + self.shift_s
    }

    /// Moves run time by `by_s` for every later unit time, s.
    pub fn shift(&mut self, by_s: f64) {
        self.shift_s += by_s;
    }
}

/// The last batch of the run proper, for the next one's expected start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchTrack {
    /// Unit time of its last sample, µs (`None` at the start of a segment).
    last_unit_us: Option<u64>,
    /// Its sample period, µs.
    last_dt_us: u64,
    /// Its length, µs (samples × period).
    last_batch_len_us: u64,
}

/// How a batch's first sample time compares with what its predecessor implies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchTiming {
    /// Run time the predecessor and the sequence counter imply between the last sample and
    /// this batch's first, s.
    pub implied_s: f64,
    /// The batch starts at or before the last sample, or more than `max_jump_batches`
    /// batch lengths after the implied time.
    pub jumped: bool,
}

impl BatchTrack {
    /// Unit time of the last sample, µs (`None` at the start of a segment).
    pub fn last_unit_us(&self) -> Option<u64> {
        self.last_unit_us
    }

    /// The last batch's length, µs.
    pub fn last_batch_len_us(&self) -> u64 {
        self.last_batch_len_us
    }

    /// A batch of `samples` samples every `dt_us`, first at `t_first_us`, was taken.
    pub fn record(&mut self, t_first_us: u64, samples: u64, dt_us: u64) {
        if samples > 0 {
            self.last_unit_us = Some(t_first_us + (samples - 1) * dt_us);
            self.last_dt_us = dt_us;
            self.last_batch_len_us = samples * dt_us;
        }
    }

    /// A new segment begins (the link came back): the next batch has no predecessor.
    pub fn forget_last(&mut self) {
        self.last_unit_us = None;
    }

    /// How a batch of `samples` every `dt_us` first at `t_first_us`, after `lost_batches`
    /// batches the sequence counter says were lost, compares with the last one; `None`
    /// without a last one. Tolerance: `max_jump_batches` batch lengths (the longer of this
    /// batch's and the last one's, at least one period).
    pub fn timing(
        &self,
        t_first_us: u64,
        samples: u64,
        dt_us: u64,
        lost_batches: u64,
        max_jump_batches: u64,
    ) -> Option<BatchTiming> {
        let last = self.last_unit_us?;
        let expected = last
            .saturating_add(self.last_dt_us)
            .saturating_add(lost_batches.saturating_mul(self.last_batch_len_us));
        let tolerance = max_jump_batches.saturating_mul(
            self.last_batch_len_us
                .max(samples * dt_us)
                .max(dt_us)
                .max(1),
        );
        let backwards = t_first_us <= last;
        let ahead = t_first_us > expected.saturating_add(tolerance);
        Some(BatchTiming {
            implied_s: (expected - last) as f64 * 1e-6,
            jumped: backwards || ahead,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_time_counts_from_the_origin_and_follows_the_shift() {
        let mut tb = TimeBase::default();
        assert_eq!(
            tb.run_time_s(2_000_000),
            2.0,
            "before the origin: unit time"
        );
        tb.set_origin(1_500_000);
        tb.set_origin(9_000_000);
        assert_eq!(tb.origin_us(), Some(1_500_000), "the first origin stays");
        assert_eq!(tb.run_time_s(1_000_000), -0.5);
        tb.shift(10.0);
        assert_eq!(tb.run_time_s(2_500_000), 11.0);
    }

    fn track() -> BatchTrack {
        let mut t = BatchTrack::default();
        // 40 samples every 1000 µs from 0: the last at 39 000 µs, 40 ms long.
        t.record(0, 40, 1000);
        t
    }

    #[test]
    fn contiguous_batches_and_lost_ones_do_not_jump() {
        let t = track();
        let next = t.timing(40_000, 40, 1000, 0, 4).unwrap();
        assert!(!next.jumped);
        assert!((next.implied_s - 1e-3).abs() < 1e-12);
        // Three batches lost: the next arrives 120 ms later, as the counter says.
        let after_loss = t.timing(160_000, 40, 1000, 3, 4).unwrap();
        assert!(!after_loss.jumped);
        assert!((after_loss.implied_s - 0.121).abs() < 1e-12);
    }

    #[test]
    fn batches_backwards_or_far_ahead_jump() {
        let t = track();
        assert!(
            t.timing(39_000, 40, 1000, 0, 4).unwrap().jumped,
            "at the last sample"
        );
        assert!(
            t.timing(10_000, 40, 1000, 0, 4).unwrap().jumped,
            "backwards"
        );
        // Tolerance 4 batch lengths (160 ms) past the expected 40 ms.
        assert!(!t.timing(200_000, 40, 1000, 0, 4).unwrap().jumped);
        assert!(t.timing(200_001, 40, 1000, 0, 4).unwrap().jumped);
    }

    #[test]
    fn a_new_segment_has_no_predecessor() {
        let mut t = track();
        t.forget_last();
        assert_eq!(t.timing(1, 40, 1000, 0, 4), None);
        assert_eq!(
            t.last_batch_len_us(),
            40_000,
            "the length is kept for the bounds"
        );
        t.record(5, 0, 1000);
        assert_eq!(t.last_unit_us(), None, "an empty batch records nothing");
    }
}

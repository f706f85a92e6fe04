//! An experiment plan's segments as the host core runs them (`run --plan`, and the trim
//! segments of a flow-rate setpoint): the segments as they stand, which one runs, the
//! results of those that ended, a zero reading between segments (`rezero`) and the
//! setpoint's trims ([`crate::setpoint`]).
//!
//! [`Segments`] decides and keeps what belongs to the plan; the core does what a segment's
//! start asks of the signal chain, the calibration and the live model. At a commanded edge
//! ([`Segments::at_commanded_edge`]) the first segment opens, or the open one closes and
//! the next opens; at the close of a steady cycle ([`Segments::count_cycle`], then
//! [`Segments::trim`]) a setpoint's segment that has run its cycles gives the next f and,
//! if it can end in time, a trim segment inserted right after it.

use crate::{
    setpoint::{trim_cycles, Controller, SetpointConfig, Step},
    signal::{chain::ZeroReading, error::SignalError},
    topics::{PlanResult, PlanSegment, SegmentStatus, SetpointState},
};
use pumpbench_model::{constants::M3_PER_UL, pump::Drive};
use serde::{Deserialize, Serialize};

/// A zero reading between a plan's segments (`rezero`) leaves out the samples of its first
/// this many seconds after the lines are vented (the lines and the liquid coming to rest
/// after pumping), s; the sequencer vents for this long plus `--zero-s`.
pub const REZERO_SETTLE_S: f64 = 0.25;

/// One segment of an experiment plan, as the core runs it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentConfig {
    /// p0, f and the table.
    pub drive: Drive,
    /// Whole cycles after the warm-up period left out of the segment's averages.
    pub settle_cycles: u32,
    /// Whole cycles averaged over after them.
    pub cycles: u32,
    /// A flow-rate setpoint, m³/s (None: at the drive's f).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_q_m3_s: Option<f64>,
    /// A plan's setpoint segment (`target_q_ul_s`): its controller's settings, with
    /// `total_s` the plan segment's planned length from its warm-up edge. The core trims it
    /// as `run --target-q-ul-s` is trimmed, its trim segments inserted after it while they
    /// end within that length (they carry the same `target_q_m3_s` and no `setpoint`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint: Option<SetpointConfig>,
    /// A new zero reading (lines vented) before it (the plan's `rezero`). The core takes
    /// one wherever the recording has it (edges of the all-vented table during the run),
    /// so this records what the plan asked for.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub rezero: bool,
}

impl SegmentConfig {
    /// One cycle, s.
    pub fn cycle_s(&self) -> f64 {
        self.drive.sequence.len() as f64 / self.drive.freq_hz
    }

    /// The segment's length from its warm-up edge, s: the warm-up period, the settle
    /// cycles, the averaged cycles and half a step, so that the last averaged cycle is
    /// closed by the next one's first edge before the unit is stopped.
    pub fn duration_s(&self) -> f64 {
        let whole = 1.0 + f64::from(self.settle_cycles) + f64::from(self.cycles);
        whole * self.cycle_s() + 0.5 / self.drive.freq_hz
    }

    /// Run time from which the segment is steady, for a warm-up edge at `t_start_s`, s.
    pub fn steady_from_s(&self, t_start_s: f64) -> f64 {
        t_start_s + (1.0 + f64::from(self.settle_cycles)) * self.cycle_s()
    }
}

/// The segment that runs.
#[derive(Debug, Clone, Copy, PartialEq)]
struct OpenSegment {
    index: usize,
    t_start_s: f64,
    /// Steady whole cycles committed in it.
    cycles: u64,
}

/// What a commanded edge (a warm-up edge of the run proper) does to the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentEdge {
    /// The first segment starts.
    First,
    /// The open segment ran to its end (the sequencer moved on): segment `.0` starts.
    Next(usize),
}

/// A zero reading between segments: the run time of its first vented edge and its window.
#[derive(Debug, Clone, PartialEq)]
pub struct Rezero {
    t_vented_s: f64,
    zero: ZeroReading,
}

impl Rezero {
    /// Run time from which its samples count (the vented edge + [`REZERO_SETTLE_S`]), s.
    pub fn from_s(&self) -> f64 {
        self.t_vented_s + REZERO_SETTLE_S
    }

    /// A sample at run time `t_s`: taken into the window if it is past the settle time
    /// (returns whether it was).
    pub fn push(&mut self, t_s: f64, counts: &[u16]) -> Result<bool, SignalError> {
        if t_s >= self.from_s() {
            self.zero.push(counts)?;
            Ok(true)
        } else {
            Ok(false)
        }
    }

    /// The window so far.
    pub fn zero(&self) -> &ZeroReading {
        &self.zero
    }
}

/// The Q_av figures of a segment's result (the core's summary over the open segment).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SegmentFigures {
    /// Q_av from the balance (or given), µL/s.
    pub q_av_balance_ul_s: Option<f64>,
    /// Its standard error, µL/s.
    pub q_av_balance_stderr_ul_s: Option<f64>,
    /// Mean of the calibrated Q(t) over the steady whole cycles ÷ the mean factor, µL/s.
    pub q_av_measured_ul_s: Option<f64>,
    /// The live model's average outlet flow over the same cycles, µL/s.
    pub q_av_model_ul_s: Option<f64>,
    /// RMS of measured − model Q over the steady cycles, µL/s.
    pub q_rms_diff_ul_s: Option<f64>,
}

/// The plan's segments and their state (empty for a single run).
#[derive(Debug, Clone, PartialEq)]
pub struct Segments {
    /// The segments as they stand: the configured ones and the trim segments added so far.
    segments: Vec<SegmentConfig>,
    /// `run --target-q-ul-s`: the last segment is trimmed.
    setpoint: Option<SetpointConfig>,
    /// The segment that runs (None: a single run, or before the first).
    open: Option<OpenSegment>,
    /// The results of the segments that ended.
    results: Vec<PlanResult>,
    /// Committed steady time of the segments before the open one, s.
    committed_before_s: f64,
    /// A zero reading between segments, applied at the next segment's warm-up edge.
    rezero: Option<Rezero>,
    /// The setpoint's controller.
    controller: Controller,
    /// When a trim segment's Q_av first came within the tolerance: (run time, whole cycles).
    settled: Option<(f64, u64)>,
    /// The last trim segment's error ÷ the setpoint.
    error_fraction: Option<f64>,
    /// A trim segment the sequencer has not been given yet.
    new_segment: Option<SegmentConfig>,
    /// A plan's setpoint segment being trimmed: its settings, `total_s` as run time.
    trim_series: Option<SetpointConfig>,
}

impl Segments {
    /// The plan `segments` (empty: a single run), with `run --target-q-ul-s`'s `setpoint`.
    pub fn new(segments: Vec<SegmentConfig>, setpoint: Option<SetpointConfig>) -> Self {
        Segments {
            segments,
            setpoint,
            open: None,
            results: Vec::new(),
            committed_before_s: 0.0,
            rezero: None,
            controller: Controller::default(),
            settled: None,
            error_fraction: None,
            new_segment: None,
            trim_series: None,
        }
    }

    /// The segments as they stand: the configured ones and a setpoint's trim segments
    /// added so far.
    pub fn segments(&self) -> &[SegmentConfig] {
        &self.segments
    }

    /// Whether the run is a plan.
    pub fn is_plan(&self) -> bool {
        !self.segments.is_empty()
    }

    /// Segments in the plan now (None: a single run).
    pub fn planned(&self) -> Option<u32> {
        self.is_plan()
            .then(|| u32::try_from(self.segments.len()).unwrap_or(u32::MAX))
    }

    /// The segment that runs, as (index, segments in the plan).
    pub fn running(&self) -> Option<(usize, usize)> {
        self.open.map(|s| (s.index, self.segments.len()))
    }

    /// Whether a segment runs.
    pub fn is_open(&self) -> bool {
        self.open.is_some()
    }

    /// What a commanded edge does: `resumed`, it restarts the run after a gap (the same
    /// segment goes on); `vented`, every line vented (the vent at the end).
    pub fn at_commanded_edge(&self, resumed: bool, vented: bool) -> Option<SegmentEdge> {
        if !self.is_plan() || vented {
            return None;
        }
        match self.open {
            None => Some(SegmentEdge::First),
            Some(s) if !resumed && s.index + 1 < self.segments.len() => {
                Some(SegmentEdge::Next(s.index + 1))
            }
            _ => None,
        }
    }

    /// Segment `index` (None: beyond the plan).
    pub fn get(&self, index: usize) -> Option<&SegmentConfig> {
        self.segments.get(index)
    }

    /// Segment `index` starts at its warm-up edge at run time `t_s`, after segments whose
    /// committed steady time was `committed_s` (added to the plan's). A plan's setpoint
    /// segment starts its trim series; its trim segments continue it; any other segment
    /// ends it. Returns its `/plan/segment` (None: no such segment, nothing changes).
    pub fn open(&mut self, index: usize, t_s: f64, committed_s: f64) -> Option<PlanSegment> {
        let seg = self.segments.get(index)?;
        let event = PlanSegment {
            t_s,
            index: u32::try_from(index).unwrap_or(u32::MAX),
            count: u32::try_from(self.segments.len()).unwrap_or(u32::MAX),
            p0_kpa: seg.drive.p0_pa / 1e3,
            f_hz: seg.drive.freq_hz,
            steps: u32::try_from(seg.drive.sequence.len()).unwrap_or(u32::MAX),
            settle_cycles: seg.settle_cycles,
            cycles: seg.cycles,
            target_q_ul_s: seg.target_q_m3_s.map(|q| q / M3_PER_UL),
            t_start_s: t_s,
            t_end_s: t_s + seg.duration_s(),
        };
        match (seg.setpoint, seg.target_q_m3_s) {
            (Some(mut sp), _) => {
                sp.total_s += t_s;
                self.trim_series = Some(sp);
                self.controller = Controller::default();
            }
            (None, Some(_)) => {}
            (None, None) => self.trim_series = None,
        }
        self.committed_before_s += committed_s;
        self.open = Some(OpenSegment {
            index,
            t_start_s: t_s,
            cycles: 0,
        });
        Some(event)
    }

    /// Committed steady time of the segments before the open one, s.
    pub fn committed_before_s(&self) -> f64 {
        self.committed_before_s
    }

    /// A steady whole cycle of the open segment was committed.
    pub fn count_cycle(&mut self) {
        if let Some(s) = self.open.as_mut() {
            s.cycles += 1;
        }
    }

    /// The open segment's status if it ended with its last sample at run time
    /// `last_sample_s`: every planned cycle, `completed`; ended by the next segment's start
    /// (`at_run_end` false) or at or after its planned end, `incomplete`; else
    /// `interrupted`. It follows from the inputs alone, so `replay` gives the same.
    pub fn status_at_close(&self, at_run_end: bool, last_sample_s: f64) -> Option<SegmentStatus> {
        let open = self.open?;
        let seg = self.segments.get(open.index)?;
        let ran_length = !at_run_end
            || last_sample_s
                >= seg.steady_from_s(open.t_start_s) + f64::from(seg.cycles) * seg.cycle_s() - 1e-9;
        Some(if open.cycles >= u64::from(seg.cycles) {
            SegmentStatus::Completed
        } else if ran_length {
            SegmentStatus::Incomplete
        } else {
            SegmentStatus::Interrupted
        })
    }

    /// The open segment's results, ended at the last sample `last_sample_s`, with `status`
    /// (None: running) and its Q_av `figures`.
    pub fn result(
        &self,
        status: Option<SegmentStatus>,
        last_sample_s: f64,
        figures: &SegmentFigures,
    ) -> Option<PlanResult> {
        let open = self.open?;
        let seg = self.segments.get(open.index)?;
        let t_end = last_sample_s.max(open.t_start_s);
        Some(PlanResult {
            t_s: t_end,
            index: u32::try_from(open.index).unwrap_or(u32::MAX),
            p0_kpa: seg.drive.p0_pa / 1e3,
            f_hz: seg.drive.freq_hz,
            t_start_s: open.t_start_s,
            t_end_s: t_end,
            steady_from_s: seg.steady_from_s(open.t_start_s),
            cycles: open.cycles,
            cycles_planned: seg.cycles,
            completed: open.cycles >= u64::from(seg.cycles),
            status: status.unwrap_or(SegmentStatus::Running),
            q_av_balance_ul_s: figures.q_av_balance_ul_s,
            q_av_balance_stderr_ul_s: figures.q_av_balance_stderr_ul_s,
            q_av_measured_ul_s: figures.q_av_measured_ul_s,
            q_av_model_ul_s: figures.q_av_model_ul_s,
            q_rms_diff_ul_s: figures.q_rms_diff_ul_s,
        })
    }

    /// The open segment ends at the last sample `last_sample_s` (`at_run_end`: the run
    /// ends with it): its `/plan/result` ([`Segments::status_at_close`], its `figures`), kept for [`Segments::results`].
    pub fn close(
        &mut self,
        at_run_end: bool,
        last_sample_s: f64,
        figures: &SegmentFigures,
    ) -> Option<PlanResult> {
        let status = self.status_at_close(at_run_end, last_sample_s);
        let r = self.result(status, last_sample_s, figures);
        self.open = None;
        let r = r?;
        self.results.push(r.clone());
        Some(r)
    }

    /// The results of the segments that ended.
    pub fn results(&self) -> &[PlanResult] {
        &self.results
    }

    /// Adds to `rows` a `not_started` row for every segment after its last row (no times,
    /// no Q_av).
    pub fn add_not_started(&self, rows: &mut Vec<PlanResult>) {
        let next = rows.last().map_or(0, |r| r.index as usize + 1);
        for (i, seg) in self.segments.iter().enumerate().skip(next) {
            rows.push(PlanResult {
                t_s: f64::NAN,
                index: u32::try_from(i).unwrap_or(u32::MAX),
                p0_kpa: seg.drive.p0_pa / 1e3,
                f_hz: seg.drive.freq_hz,
                t_start_s: f64::NAN,
                t_end_s: f64::NAN,
                steady_from_s: f64::NAN,
                cycles: 0,
                cycles_planned: seg.cycles,
                completed: false,
                status: SegmentStatus::NotStarted,
                q_av_balance_ul_s: None,
                q_av_balance_stderr_ul_s: None,
                q_av_measured_ul_s: None,
                q_av_model_ul_s: None,
                q_rms_diff_ul_s: None,
            });
        }
    }

    /// Whether a zero reading between segments is being taken (the lines vented).
    pub fn rezeroing(&self) -> bool {
        self.rezero.is_some()
    }

    /// A zero reading between segments starts with the vented edge at run time
    /// `t_vented_s`, into the empty window `zero` (nothing changes if one is being taken).
    pub fn start_rezero(&mut self, t_vented_s: f64, zero: ZeroReading) {
        if self.rezero.is_none() {
            self.rezero = Some(Rezero { t_vented_s, zero });
        }
    }

    /// The zero reading being taken, for its samples.
    pub fn rezero_mut(&mut self) -> Option<&mut Rezero> {
        self.rezero.as_mut()
    }

    /// The zero reading taken, to be applied at the next segment's warm-up edge (once).
    pub fn take_rezero(&mut self) -> Option<Rezero> {
        self.rezero.take()
    }

    /// The link was lost: a zero reading the loss cut is not applied.
    pub fn cancel_rezero(&mut self) {
        self.rezero = None;
    }

    /// The setpoint's trim at run time `t_s`, after the steady cycle that brought the open
    /// segment to its planned cycles (else None): the next f from the balance's Q_av over
    /// its steady part `q_av_m3_s` (None: unknown, f kept) with its standard error, and a
    /// trim segment at that f inserted right after the open one if it can end by the
    /// series' end (for the sequencer: [`Segments::take_new_segment`]). `cycles`: the
    /// run's whole cycles so far (for the settling). Returns the `/setpoint` state.
    pub fn trim(
        &mut self,
        t_s: f64,
        q_av_m3_s: Option<f64>,
        q_av_stderr_m3_s: Option<f64>,
        cycles: u64,
    ) -> Option<SetpointState> {
        let open = self.open?;
        let seg = self.segments.get(open.index)?.clone();
        // `run --target-q-ul-s`: the last segment; a plan's setpoint segment: the latest of
        // its series.
        let sp = match (self.setpoint, self.trim_series) {
            (Some(sp), _) if open.index + 1 == self.segments.len() => sp,
            (None, Some(sp)) if seg.target_q_m3_s.is_some() => sp,
            _ => return None,
        };
        if open.cycles != u64::from(seg.cycles) {
            return None;
        }
        let f = seg.drive.freq_hz;
        let (step, err) = match q_av_m3_s {
            Some(q) => {
                let s = self.controller.step(&sp, f, q);
                (s, Some(s.error_m3_s))
            }
            None => (
                Step {
                    error_m3_s: f64::NAN,
                    next_f_hz: f,
                    limited: false,
                },
                None,
            ),
        };
        let frac = err.map(|e| e / sp.target_q_m3_s);
        let settled = frac.is_some_and(|x| x.abs() <= sp.tolerance_fraction);
        self.error_fraction = frac.or(self.error_fraction);
        if settled && self.settled.is_none() {
            self.settled = Some((t_s, cycles));
        }
        let state = SetpointState {
            t_s,
            index: u32::try_from(open.index).unwrap_or(u32::MAX),
            target_q_ul_s: sp.target_q_m3_s / M3_PER_UL,
            f_hz: f,
            f_ff_hz: sp.f_ff_hz,
            q_av_ul_s: q_av_m3_s.map(|v| v / M3_PER_UL),
            q_av_stderr_ul_s: q_av_stderr_m3_s.map(|v| v / M3_PER_UL),
            error_ul_s: err.map(|e| e / M3_PER_UL),
            error_fraction: frac,
            next_f_hz: step.next_f_hz,
            limited: step.limited,
            settled,
        };
        let mut next = seg;
        next.drive.freq_hz = step.next_f_hz;
        next.cycles = trim_cycles(next.cycle_s());
        next.setpoint = None;
        next.rezero = false;
        // The next segment starts about now (half a step, then the restart), right after
        // this one (before a plan's later segments).
        if t_s + next.duration_s() <= sp.total_s {
            self.segments.insert(open.index + 1, next.clone());
            self.new_segment = Some(next);
        }
        Some(state)
    }

    /// A trim segment added, for the sequencer (once).
    pub fn take_new_segment(&mut self) -> Option<SegmentConfig> {
        self.new_segment.take()
    }

    /// When a trim segment's Q_av first came within the tolerance: (run time, s; whole
    /// cycles by then).
    pub fn settled(&self) -> Option<(f64, u64)> {
        self.settled
    }

    /// The last trim segment's error ÷ the setpoint (None: none measured).
    pub fn error_fraction(&self) -> Option<f64> {
        self.error_fraction
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signal::chain::ChannelLayout;
    use pumpbench_bench::sensor::Adc;
    use pumpbench_model::sequence::Sequence;

    const F_HZ: f64 = 5.0;

    /// A segment at p0 of `p0_kpa`, 6 steps at 5 Hz (a cycle of 1.2 s), 1 settle cycle.
    fn segment(p0_kpa: f64, cycles: u32) -> SegmentConfig {
        SegmentConfig {
            drive: Drive {
                p0_pa: p0_kpa * 1e3,
                freq_hz: F_HZ,
                sequence: Sequence::default(),
            },
            settle_cycles: 1,
            cycles,
            target_q_m3_s: None,
            setpoint: None,
            rezero: false,
        }
    }

    fn setpoint(total_s: f64) -> SetpointConfig {
        crate::setpoint::tests::test_config(F_HZ, total_s)
    }

    fn zero() -> ZeroReading {
        ZeroReading::new(
            ChannelLayout::from_mask_bits(0b1_1111).unwrap(),
            &Adc::default(),
        )
    }

    fn figures(q_ul_s: f64) -> SegmentFigures {
        SegmentFigures {
            q_av_balance_ul_s: Some(q_ul_s),
            q_av_balance_stderr_ul_s: Some(0.01),
            q_av_measured_ul_s: Some(q_ul_s * 1.01),
            q_av_model_ul_s: Some(q_ul_s * 0.9),
            q_rms_diff_ul_s: Some(0.05),
        }
    }

    /// Commits `n` steady cycles of the open segment.
    fn run_cycles(s: &mut Segments, n: u32) {
        for _ in 0..n {
            s.count_cycle();
        }
    }

    #[test]
    fn a_single_run_has_no_segment_edges() {
        let s = Segments::new(Vec::new(), None);
        assert!(!s.is_plan());
        assert_eq!(s.planned(), None);
        assert_eq!(s.at_commanded_edge(false, false), None);
        assert_eq!(s.running(), None);
    }

    #[test]
    fn segments_advance_at_warm_up_edges_but_not_at_a_restart_or_the_vent() {
        let mut s = Segments::new(
            vec![segment(20.0, 4), segment(30.0, 4), segment(40.0, 4)],
            None,
        );
        assert_eq!(s.planned(), Some(3));
        // Before the first: the vent never starts one; a warm-up edge (even a restart) does.
        assert_eq!(s.at_commanded_edge(false, true), None);
        assert_eq!(s.at_commanded_edge(true, false), Some(SegmentEdge::First));
        assert_eq!(s.at_commanded_edge(false, false), Some(SegmentEdge::First));
        let ev = s.open(0, 0.5, 0.0).unwrap();
        assert_eq!((ev.index, ev.count), (0, 3));
        assert_eq!(ev.p0_kpa, 20.0);
        assert_eq!(ev.steps, 6);
        assert!(
            (ev.t_end_s - (0.5 + 6.0 * 1.2 + 0.1)).abs() < 1e-12,
            "{ev:?}"
        );
        assert_eq!(s.running(), Some((0, 3)));
        // A restart after a gap goes on in the same segment; the vent ends none.
        assert_eq!(s.at_commanded_edge(true, false), None);
        assert_eq!(s.at_commanded_edge(false, true), None);
        assert_eq!(
            s.at_commanded_edge(false, false),
            Some(SegmentEdge::Next(1))
        );
        s.close(false, 7.8, &figures(0.3)).unwrap();
        s.open(1, 8.0, 4.8).unwrap();
        assert_eq!(
            s.at_commanded_edge(false, false),
            Some(SegmentEdge::Next(2))
        );
        s.close(false, 15.0, &figures(0.4)).unwrap();
        s.open(2, 15.2, 2.4).unwrap();
        assert_eq!(s.running(), Some((2, 3)));
        // The last one: no further edge opens anything, and no segment past the plan.
        assert_eq!(s.at_commanded_edge(false, false), None);
        assert_eq!(s.open(3, 20.0, 1.0), None);
        assert_eq!(s.running(), Some((2, 3)));
        assert!((s.committed_before_s() - 7.2).abs() < 1e-12);
        assert_eq!(s.results().len(), 2);
        assert_eq!(s.results()[1].index, 1);
        assert_eq!(s.results()[1].p0_kpa, 30.0);
    }

    #[test]
    fn a_segment_closes_completed_incomplete_or_interrupted_from_its_inputs() {
        // Steady from 0 + 2 × 1.2 = 2.4 s; its 4 cycles end at 7.2 s.
        let plan = vec![segment(20.0, 4), segment(30.0, 4)];
        let status = |cycles: u32, at_run_end: bool, last_s: f64| {
            let mut s = Segments::new(plan.clone(), None);
            s.open(0, 0.0, 0.0).unwrap();
            run_cycles(&mut s, cycles);
            s.status_at_close(at_run_end, last_s).unwrap()
        };
        assert_eq!(status(4, true, 3.0), SegmentStatus::Completed);
        assert_eq!(status(2, false, 3.0), SegmentStatus::Incomplete);
        assert_eq!(status(3, true, 7.2), SegmentStatus::Incomplete);
        assert_eq!(status(3, true, 7.1), SegmentStatus::Interrupted);

        let mut s = Segments::new(plan, None);
        assert_eq!(s.close(true, 1.0, &figures(0.3)), None, "none open");
        s.open(0, 0.0, 0.0).unwrap();
        run_cycles(&mut s, 2);
        let running = s.result(None, 5.0, &figures(0.3)).unwrap();
        assert_eq!(running.status, SegmentStatus::Running);
        assert_eq!((running.cycles, running.cycles_planned), (2, 4));
        assert!(!running.completed);
        let r = s.close(true, 5.0, &figures(0.3)).unwrap();
        assert_eq!(r.status, SegmentStatus::Interrupted);
        assert_eq!((r.t_start_s, r.t_end_s, r.t_s), (0.0, 5.0, 5.0));
        assert!((r.steady_from_s - 2.4).abs() < 1e-12);
        assert_eq!(r.q_av_balance_ul_s, Some(0.3));
        assert_eq!(r.q_av_model_ul_s, Some(0.3 * 0.9));
        assert!(!s.is_open());
        assert_eq!(s.results(), std::slice::from_ref(&r));
        // The summary's rows: the one that ran and the one that did not start.
        let mut rows = s.results().to_vec();
        s.add_not_started(&mut rows);
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1].index, 1);
        assert_eq!(rows[1].status, SegmentStatus::NotStarted);
        assert_eq!((rows[1].p0_kpa, rows[1].cycles_planned), (30.0, 4));
        assert!(rows[1].t_start_s.is_nan() && rows[1].q_av_balance_ul_s.is_none());
    }

    #[test]
    fn a_rezero_window_leaves_out_its_settle_time_and_is_applied_once() {
        let mut s = Segments::new(vec![segment(20.0, 4), segment(30.0, 4)], None);
        assert!(!s.rezeroing());
        s.start_rezero(10.0, zero());
        assert!(s.rezeroing());
        let w = s.rezero_mut().unwrap();
        assert_eq!(w.from_s(), 10.0 + REZERO_SETTLE_S);
        let counts = [1000, 1010, 2048, 2048, 2048];
        let taken: Vec<bool> = [10.0, 10.2, 10.25, 10.3, 11.0]
            .iter()
            .map(|&t| w.push(t, &counts).unwrap())
            .collect();
        assert_eq!(taken, [false, false, true, true, true]);
        // A second vented edge of the same reading does not restart the window.
        s.start_rezero(10.6, zero());
        assert_eq!(s.rezero_mut().unwrap().zero().samples(), 3);
        let r = s.take_rezero().unwrap();
        assert_eq!(r.zero().samples(), 3);
        assert!(s.take_rezero().is_none() && !s.rezeroing());
        // A window the link loss cut is dropped.
        s.start_rezero(20.0, zero());
        s.rezero_mut().unwrap().push(21.0, &counts).unwrap();
        s.cancel_rezero();
        assert!(s.take_rezero().is_none());
        // A sample of the wrong width is an error, not a panic.
        s.start_rezero(30.0, zero());
        assert!(s.rezero_mut().unwrap().push(31.0, &[1, 2]).is_err());
    }

    #[test]
    fn a_target_trims_the_last_segment_at_its_planned_cycles_and_settles() {
        let mut first = segment(30.0, 4);
        first.target_q_m3_s = Some(0.5e-9);
        let mut s = Segments::new(vec![first.clone()], Some(setpoint(100.0)));
        s.open(0, 0.0, 0.0).unwrap();
        run_cycles(&mut s, 3);
        assert_eq!(
            s.trim(6.0, Some(0.4e-9), Some(1e-12), 3),
            None,
            "not at its cycles"
        );
        s.count_cycle();
        // 0.1 nL/s short at a slope of 0.1 nL/s per Hz: 1 Hz up (within ±25 %).
        let st = s.trim(7.2, Some(0.4e-9), Some(1e-12), 4).unwrap();
        assert_eq!(st.index, 0);
        assert!((st.next_f_hz - 6.0).abs() < 1e-9, "{st:?}");
        assert!(!st.limited && !st.settled);
        assert!((st.error_fraction.unwrap() - 0.2).abs() < 1e-9);
        assert!((st.target_q_ul_s - 0.5).abs() < 1e-12);
        assert_eq!(s.error_fraction(), st.error_fraction);
        // The trim segment: right after it, at the new f, its averaging window, no rezero.
        assert_eq!(s.segments().len(), 2);
        let next = s.take_new_segment().unwrap();
        assert_eq!(s.take_new_segment(), None, "given to the sequencer once");
        assert_eq!(s.segments()[1], next);
        assert_eq!(next.drive.freq_hz, st.next_f_hz);
        assert_eq!(next.cycles, trim_cycles(6.0 / st.next_f_hz));
        assert_eq!(next.target_q_m3_s, first.target_q_m3_s);
        assert!(next.setpoint.is_none() && !next.rezero);
        // Segment 0 is no longer the last: no second trim of it.
        s.count_cycle();
        assert_eq!(s.trim(8.4, Some(0.4e-9), Some(1e-12), 5), None);

        // The trim segment within ±2 %: settled there, at that time and cycle count.
        assert_eq!(
            s.at_commanded_edge(false, false),
            Some(SegmentEdge::Next(1))
        );
        s.close(false, 7.8, &figures(0.4)).unwrap();
        s.open(1, 7.8, 4.8).unwrap();
        run_cycles(&mut s, next.cycles);
        let st = s.trim(30.0, Some(0.495e-9), Some(1e-12), 25).unwrap();
        assert!(st.settled, "{st:?}");
        assert_eq!(s.settled(), Some((30.0, 25)));
        // Its successor ends by the run's 100 s: inserted.
        assert_eq!(s.segments().len(), 3);
        s.take_new_segment().unwrap();
        s.close(false, 53.0, &figures(0.5)).unwrap();
        s.open(2, 53.0, 20.0).unwrap();
        let n = s.get(2).unwrap().cycles;
        run_cycles(&mut s, n);
        // Q_av unknown: f kept, no error, the settling and the last error stay.
        let st = s.trim(80.0, None, None, 45).unwrap();
        assert_eq!(st.next_f_hz, st.f_hz);
        assert!(st.error_fraction.is_none() && !st.settled);
        assert_eq!(s.settled(), Some((30.0, 25)));
        assert!((s.error_fraction().unwrap() - 0.01).abs() < 1e-9);
        assert_eq!(s.segments().len(), 3, "80 s + a trim segment > 100 s");
        assert_eq!(s.take_new_segment(), None);
    }

    #[test]
    fn a_plans_setpoint_segment_inserts_its_trims_before_the_later_segments() {
        // Segment A trims towards 0.5 nL/s within 30 s of its warm-up edge; B follows.
        let mut a = segment(30.0, 4);
        a.target_q_m3_s = Some(0.5e-9);
        a.setpoint = Some(setpoint(30.0));
        let b = segment(40.0, 4);
        let mut s = Segments::new(vec![a, b.clone()], None);
        s.open(0, 5.0, 0.0).unwrap();
        run_cycles(&mut s, 4);
        // At 11 s: a trim segment of 1 + 1 + 20 cycles of 1 s (22.1 s) ends by 35 s: inserted.
        let st = s.trim(11.0, Some(0.4e-9), Some(1e-12), 4).unwrap();
        assert_eq!(s.segments().len(), 3);
        assert_eq!(s.segments()[1].drive.freq_hz, st.next_f_hz);
        assert_eq!(s.segments()[1].target_q_m3_s, Some(0.5e-9));
        assert_eq!(
            s.segments()[2],
            b,
            "the plan's later segment after the trims"
        );
        s.take_new_segment().unwrap();
        // The trim segment continues the series (its end still 35 s): one ending later is
        // not inserted.
        s.close(false, 11.1, &figures(0.4)).unwrap();
        s.open(1, 11.1, 4.8).unwrap();
        let n = s.get(1).unwrap().cycles;
        run_cycles(&mut s, n);
        assert!(s.trim(33.0, Some(0.45e-9), Some(1e-12), 25).is_some());
        assert_eq!(s.segments().len(), 3);
        assert_eq!(s.take_new_segment(), None);
        // B ends the series: it is not trimmed.
        assert_eq!(
            s.at_commanded_edge(false, false),
            Some(SegmentEdge::Next(2))
        );
        s.close(false, 34.0, &figures(0.45)).unwrap();
        s.open(2, 34.0, 20.0).unwrap();
        run_cycles(&mut s, 4);
        assert_eq!(s.trim(41.0, Some(0.4e-9), Some(1e-12), 35), None);
        assert_eq!(s.segments().len(), 3);
    }

    #[test]
    fn a_target_on_the_run_does_not_trim_a_segment_before_the_last() {
        let mut s = Segments::new(
            vec![segment(20.0, 4), segment(30.0, 4)],
            Some(setpoint(100.0)),
        );
        s.open(0, 0.0, 0.0).unwrap();
        run_cycles(&mut s, 4);
        assert_eq!(s.trim(7.2, Some(0.4e-9), Some(1e-12), 4), None);
        assert_eq!(s.segments().len(), 2);
    }
}

//! The live model's part of a replay, recorded once and re-run with other parameters: the
//! fit's fast path.
//!
//! In a replay only the live model depends on the pump's parameters: the signal chain, the
//! calibration, the step edges (events or the schedule), the gaps and restarts, which
//! samples fall in steady whole cycles and which are calibrated all follow from the
//! recording alone. [`HostCore::record_model_trace`](crate::core::HostCore::record_model_trace)
//! makes the core write down, in order, everything it does with its model — each
//! `advance_to`, each command, each outlet-volume accounting with the routes that count,
//! each cycle committed or discarded, and each sample whose model Q is compared (with the
//! measured Q) or recorded — and [`ModelTrace::run`] does the same with a fresh model of
//! another pump. The measured side, the edges, the gaps and the warm-up are therefore
//! handled exactly as the core handles them, because the core made every decision.
//!
//! What it saves: the signal chain and the calibration at every sample, the model's full
//! state (all three membranes' flow, volume and deflection) at every sample, and every
//! membrane that is never routed to the outlet (V1 in the default sequence). Only the
//! model's outlet flow is evaluated, and only at the compared and recorded samples. The
//! three membranes are independent (each on its own line), so they run one per thread and
//! are combined afterwards in the core's order: the result does not depend on the thread
//! count.
//!
//! What differs from the core: the core solves every membrane's contact radius at every
//! sample, the trace only where a flow or volume is needed. The contact Newton iteration
//! starts from the last radii it solved for, so it converges from other starting points:
//! the results agree to the iteration's tolerance (relative 1e-12 in the radius), not to
//! the last bit (`tests/fit_fast_path.rs` checks 1e-9 relative on the objective).

use crate::{signal::calib::RmsDiff, topics::QMeasured};
use pumpbench_model::{
    constants::M3_PER_UL,
    membrane::MembraneModel,
    pump::{ModelOptions, ParamError, Pump},
    sim::PumpModel,
};

/// One thing the core did with its live model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ModelOp {
    /// `advance_to(t)`, run time in s.
    Advance(f64),
    /// All three lines commanded (true = +p0).
    Command([bool; 3]),
    /// The displaced volumes read; the change since the last read of the membranes set
    /// here (routed to the outlet in a steady cycle) added to the open cycle's volume.
    Account([bool; 3]),
    /// The open cycle's volume committed to the total (a whole steady cycle ended).
    Commit,
    /// The open cycle's volume dropped.
    Discard,
    /// A plan's next segment: a fresh model at supply pressure `p0_pa`, at rest from run
    /// time `t_s` (its volumes read as the reference of the next accounting).
    Restart {
        /// p0, Pa.
        p0_pa: f64,
        /// Run time, s.
        t_s: f64,
    },
    /// The model's outlet Q now (the sum of the flows of the membranes set in `outlet`):
    /// if `compared`, compared with `measured_ul_s` in the RMS, and, if `record`, kept as
    /// the next record.
    Sample {
        /// The membranes routed to the outlet.
        outlet: [bool; 3],
        /// Whether the sample is a record (every `decimate`-th sample).
        record: bool,
        /// Whether the sample is in the RMS.
        compared: bool,
        /// The measured Q it is compared with, µL/s.
        measured_ul_s: f64,
        /// The sample's thinning key ([`thinning_key`]): kept at level L while
        /// `key < 2^16 >> L`.
        key: u16,
    },
}

/// The thinning key of the `i`-th sample: the top 16 bits of frac(i·φ) (Fibonacci
/// hashing). The samples kept at level L (key below 2^16 >> L) are about a 2^-L share of
/// every stretch of samples, spread evenly over the cycle's phase whatever the cycle's
/// length in samples (no stride that could alias with the period), and the set kept at
/// level L + 1 is a subset of the set at level L.
pub fn thinning_key(i: u64) -> u16 {
    (i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 48) as u16
}

/// Whether a sample with `key` is kept at thinning `level`.
fn kept(key: u16, level: u32) -> bool {
    u32::from(key) < (1u32 << 16) >> level.min(16)
}

/// How many samples a trace keeps at most ([`ModelTrace::with_bounds`]): beyond them it
/// thins itself (halving the share kept, [`thinning_key`]), so its memory is bounded
/// whatever the recording's length.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TraceBounds {
    /// Compared samples (the RMS's and the least-squares residuals' samples) kept at most.
    pub max_compared: usize,
    /// Records (the standard errors' samples) kept at most.
    pub max_records: usize,
}

impl Default for TraceBounds {
    /// 2^21 compared samples and 2^20 records: about 3.5 min and 17 min at 10 kHz (records
    /// every 10th sample) before any thinning; a trace then holds about 100 MB.
    fn default() -> Self {
        TraceBounds {
            max_compared: 1 << 21,
            max_records: 1 << 20,
        }
    }
}

impl TraceBounds {
    /// No thinning at all (memory grows with the recording).
    pub const UNBOUNDED: TraceBounds = TraceBounds {
        max_compared: usize::MAX,
        max_records: usize::MAX,
    };
}

/// The core's model operations over a replay, with what the evaluation needs to rebuild
/// the model and the summary's model fields.
#[derive(Debug, Clone)]
pub struct ModelTrace {
    pub(crate) ops: Vec<ModelOp>,
    /// The measured side of each record (in the order of the `record` samples).
    pub(crate) records: Vec<QMeasured>,
    /// Duration of the committed steady cycles, s (the divisor of the model's Q_av).
    pub(crate) committed_s: f64,
    pub(crate) options: ModelOptions,
    pub(crate) p0_pa: f64,
    pub(crate) max_step_s: f64,
    /// Per membrane, without and with the records: the flows it gives (None: it is not
    /// needed at all), counted by [`ModelTrace::finish`].
    flows: [[Option<usize>; 3]; 2],
    /// Volume reads.
    accounts: usize,
    /// Compared samples (the length of [`TraceRun::residual_ul_s`]).
    compared: usize,
    bounds: TraceBounds,
    /// Thinning levels of the compared samples and of the records (0: all kept).
    level_compared: u32,
    level_records: u32,
    /// Samples offered so far (the next sample's index for [`thinning_key`]).
    offered: u64,
    /// Compared samples and records offered, and compared samples kept now.
    offered_compared: u64,
    offered_records: u64,
    kept_compared: usize,
    /// Run time of the last record offered and the spacing of the first two, s (the end of
    /// the samples, whatever was thinned).
    last_record_s: Option<f64>,
    record_spacing_s: Option<f64>,
}

/// What a run of the trace gives: the model's side of the core's summary.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceRun {
    /// RMS of measured − model Q over the compared samples, µL/s (as
    /// [`Summary::q_rms_diff_ul_s`](crate::core::Summary::q_rms_diff_ul_s)).
    pub q_rms_diff_ul_s: Option<f64>,
    /// The model's average outlet flow over the committed steady cycles, µL/s (as
    /// [`Summary::q_av_model_ul_s`](crate::core::Summary::q_av_model_ul_s)).
    pub q_av_model_ul_s: Option<f64>,
    /// The model's outlet Q at each record, µL/s (empty unless asked for).
    pub record_q_ul_s: Vec<f64>,
    /// Measured − model Q at each compared sample, in the core's order, µL/s (empty unless
    /// asked for): the residual vector whose mean square is `q_rms_diff_ul_s`², for the
    /// fit's least-squares solver (`fit::levenberg_marquardt`).
    pub residual_ul_s: Vec<f64>,
}

/// One membrane's outputs: its flow at each sample it is routed to the outlet at, and its
/// displaced volume at each accounting.
#[derive(Debug, Default)]
struct MembraneOut {
    flows_m3_s: Vec<f64>,
    volumes_m3: Vec<f64>,
}

impl ModelTrace {
    /// An empty trace for a model with `options` at supply pressure `p0_pa`, stepped at most
    /// `max_step_s` at once.
    pub fn new(options: ModelOptions, p0_pa: f64, max_step_s: f64) -> Self {
        ModelTrace {
            ops: Vec::new(),
            records: Vec::new(),
            committed_s: 0.0,
            options,
            p0_pa,
            max_step_s,
            flows: [[None; 3]; 2],
            accounts: 0,
            compared: 0,
            bounds: TraceBounds::UNBOUNDED,
            level_compared: 0,
            level_records: 0,
            offered: 0,
            offered_compared: 0,
            offered_records: 0,
            kept_compared: 0,
            last_record_s: None,
            record_spacing_s: None,
        }
    }

    /// As [`ModelTrace::new`], keeping at most `bounds` samples (thinned beyond them).
    pub fn with_bounds(
        options: ModelOptions,
        p0_pa: f64,
        max_step_s: f64,
        bounds: TraceBounds,
    ) -> Self {
        ModelTrace {
            bounds,
            ..ModelTrace::new(options, p0_pa, max_step_s)
        }
    }

    /// The model advanced to `t_s`. Once the trace thins, two advances with nothing
    /// between are one: the model steps its nominal steps either way, and the results
    /// agree to the rounding of t when the samples lie on the model's step grid (a step of
    /// 1/rate, as `run` records); a trace that never thinned is the core's, op for op.
    pub(crate) fn push_advance(&mut self, t_s: f64) {
        if self.level_compared + self.level_records > 0 {
            if let Some(ModelOp::Advance(last)) = self.ops.last_mut() {
                *last = t_s;
                return;
            }
        }
        self.ops.push(ModelOp::Advance(t_s));
    }

    /// Any other operation.
    pub(crate) fn push(&mut self, op: ModelOp) {
        self.ops.push(op);
    }

    /// A sample the core compared (`compared`: its measured Q) and/or recorded (`record`:
    /// its measured side), kept or thinned away by the trace's bounds.
    pub(crate) fn push_sample(
        &mut self,
        outlet: [bool; 3],
        compared: Option<f64>,
        record: Option<QMeasured>,
    ) {
        let key = thinning_key(self.offered);
        self.offered += 1;
        if let Some(r) = &record {
            self.offered_records += 1;
            if let (Some(last), None) = (self.last_record_s, self.record_spacing_s) {
                self.record_spacing_s = Some((r.t_s - last).max(0.0));
            }
            self.last_record_s = Some(r.t_s);
        }
        self.offered_compared += u64::from(compared.is_some());
        let keep_c = compared.is_some() && kept(key, self.level_compared);
        let keep_r = record.is_some() && kept(key, self.level_records);
        if !keep_c && !keep_r {
            return;
        }
        self.ops.push(ModelOp::Sample {
            outlet,
            record: keep_r,
            compared: keep_c,
            measured_ul_s: if keep_c { compared.unwrap_or(0.0) } else { 0.0 },
            key,
        });
        if keep_r {
            if let Some(r) = record {
                self.records.push(r);
            }
        }
        self.kept_compared += usize::from(keep_c);
        let over_c = self.kept_compared > self.bounds.max_compared && self.level_compared < 16;
        let over_r = self.records.len() > self.bounds.max_records && self.level_records < 16;
        if over_c || over_r {
            self.level_compared += u32::from(over_c);
            self.level_records += u32::from(over_r);
            self.thin();
        }
    }

    /// Drops the samples no longer kept at the current levels, and joins the advances
    /// they separated.
    fn thin(&mut self) {
        let (lc, lr) = (self.level_compared, self.level_records);
        let mut w = 0usize;
        let (mut rec_read, mut rec_write) = (0usize, 0usize);
        let mut kept_compared = 0usize;
        for r in 0..self.ops.len() {
            let mut op = self.ops[r];
            if let ModelOp::Sample {
                record,
                compared,
                key,
                ..
            } = &mut op
            {
                *compared &= kept(*key, lc);
                kept_compared += usize::from(*compared);
                if *record {
                    *record = kept(*key, lr);
                    if *record {
                        self.records[rec_write] = self.records[rec_read];
                        rec_write += 1;
                    }
                    rec_read += 1;
                }
                if !*compared && !*record {
                    continue;
                }
            }
            if let ModelOp::Advance(_) = op {
                if w > 0 && matches!(self.ops[w - 1], ModelOp::Advance(_)) {
                    self.ops[w - 1] = op;
                    continue;
                }
            }
            self.ops[w] = op;
            w += 1;
        }
        self.ops.truncate(w);
        self.records.truncate(rec_write);
        self.kept_compared = kept_compared;
    }

    /// The share of the compared samples and of the records kept (1: none thinned away).
    pub fn kept_shares(&self) -> (f64, f64) {
        let share = |kept: usize, offered: u64| {
            if offered == 0 {
                1.0
            } else {
                kept as f64 / offered as f64
            }
        };
        (
            share(self.kept_compared, self.offered_compared),
            share(self.records.len(), self.offered_records),
        )
    }

    /// Compared samples and records the core offered (before any thinning).
    pub fn offered(&self) -> (u64, u64) {
        (self.offered_compared, self.offered_records)
    }

    /// The run time of the last record the core made, plus the spacing of its first two
    /// records, s (None: fewer than two): where the samples end, thinned or not.
    pub fn records_end_s(&self) -> Option<f64> {
        Some(self.last_record_s? + self.record_spacing_s?)
    }

    /// Counts, once, what each run needs: which membranes and how many of their flows.
    pub(crate) fn finish(&mut self) {
        let mut flows = [[0usize; 3]; 2];
        let mut needed = [[false; 3]; 2];
        self.accounts = 0;
        self.compared = 0;
        for op in &self.ops {
            match *op {
                ModelOp::Restart { .. } => self.accounts += 1,
                ModelOp::Account(mask) => {
                    self.accounts += 1;
                    for need in &mut needed {
                        for (n, counted) in need.iter_mut().zip(mask) {
                            *n |= counted;
                        }
                    }
                }
                ModelOp::Sample {
                    outlet,
                    record,
                    compared,
                    ..
                } => {
                    self.compared += usize::from(compared);
                    for r in 0..2 {
                        if compared || (record && r == 1) {
                            for m in 0..3 {
                                if outlet[m] {
                                    flows[r][m] += 1;
                                    needed[r][m] = true;
                                }
                            }
                        }
                    }
                }
                _ => {}
            }
        }
        for r in 0..2 {
            for m in 0..3 {
                self.flows[r][m] = needed[r][m].then_some(flows[r][m]);
            }
        }
    }

    /// The records' measured side (`/signal/q_measured` at the recorded rate).
    pub fn records(&self) -> &[QMeasured] {
        &self.records
    }

    /// Operations recorded.
    pub fn len(&self) -> usize {
        self.ops.len()
    }

    /// True when the core never touched its model.
    pub fn is_empty(&self) -> bool {
        self.ops.is_empty()
    }

    /// Runs membrane `m` of a fresh model through the trace.
    fn run_membrane(
        &self,
        pump: &Pump,
        mut mb: MembraneModel,
        m: usize,
        records: bool,
    ) -> MembraneOut {
        let flows = self.flows[usize::from(records)][m].unwrap_or(0);
        let mut out = MembraneOut {
            flows_m3_s: Vec::with_capacity(flows),
            volumes_m3: Vec::with_capacity(self.accounts),
        };
        // The hot loop: no allocation (both vectors have their final capacity).
        for op in &self.ops {
            match *op {
                ModelOp::Advance(t) => mb.advance_to(t),
                ModelOp::Command(c) => mb.command(c[m]),
                ModelOp::Account(_) => out.volumes_m3.push(mb.volume_m3()),
                ModelOp::Sample {
                    outlet,
                    record,
                    compared,
                    ..
                } => {
                    if outlet[m] && (compared || (record && records)) {
                        out.flows_m3_s.push(mb.flow_m3_s());
                    }
                }
                ModelOp::Restart { p0_pa, t_s } => {
                    // The pump was validated when the first model was built.
                    if let Ok(mut fresh) =
                        PumpModel::new(pump, &self.options, p0_pa, self.max_step_s)
                    {
                        fresh.start_at(t_s);
                        mb = fresh.into_membranes()[m].clone();
                    }
                    out.volumes_m3.push(mb.volume_m3());
                }
                ModelOp::Commit | ModelOp::Discard => {}
            }
        }
        out
    }

    /// Runs the trace with the model of `pump`: the membranes on up to `threads` threads,
    /// then the core's accounting in the core's order. With `records`, also the model's Q
    /// at every record.
    pub fn run(&self, pump: &Pump, records: bool, threads: usize) -> Result<TraceRun, ParamError> {
        self.run_with(pump, records, false, threads)
    }

    /// As [`ModelTrace::run`], and with `residuals` also measured − model Q at every
    /// compared sample ([`TraceRun::residual_ul_s`]). The residuals cost no model work: the
    /// compared samples' flows are evaluated for the RMS anyway.
    pub fn run_with(
        &self,
        pump: &Pump,
        records: bool,
        residuals: bool,
        threads: usize,
    ) -> Result<TraceRun, ParamError> {
        let model = PumpModel::new(pump, &self.options, self.p0_pa, self.max_step_s)?;
        let membranes = model.into_membranes();
        let needed: Vec<usize> = (0..3)
            .filter(|&m| self.flows[usize::from(records)][m].is_some())
            .collect();
        let mut outs: [MembraneOut; 3] = Default::default();
        let threads = threads.clamp(1, needed.len().max(1));
        if threads == 1 {
            for &m in &needed {
                outs[m] = self.run_membrane(pump, membranes[m].clone(), m, records);
            }
        } else {
            let done: Vec<(usize, MembraneOut)> = std::thread::scope(|s| {
                let handles: Vec<_> = needed
                    .iter()
                    .map(|&m| {
                        let mb = membranes[m].clone();
                        s.spawn(move || (m, self.run_membrane(pump, mb, m, records)))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                    .collect()
            });
            for (m, o) in done {
                outs[m] = o;
            }
        }
        Ok(self.combine(&outs, records, residuals))
    }

    /// The core's accounting over the membranes' outputs (`HostCore::account_model_volume`,
    /// the cycle commits and the RMS in `on_batch`, in the same order of operations).
    fn combine(&self, outs: &[MembraneOut; 3], records: bool, residuals: bool) -> TraceRun {
        let mut flow_at = [0usize; 3];
        let mut volume_at = 0usize;
        let mut last = [0.0f64; 3];
        let (mut open_m3, mut total_m3) = (0.0f64, 0.0f64);
        let mut rms = RmsDiff::default();
        let mut record_q = Vec::with_capacity(if records { self.records.len() } else { 0 });
        let mut residual = Vec::with_capacity(if residuals { self.compared } else { 0 });
        for op in &self.ops {
            match *op {
                ModelOp::Account(mask) => {
                    let mut v = [0.0f64; 3];
                    for (m, vm) in v.iter_mut().enumerate() {
                        if let Some(x) = outs[m].volumes_m3.get(volume_at) {
                            *vm = *x;
                        }
                    }
                    volume_at += 1;
                    for m in 0..3 {
                        if mask[m] {
                            open_m3 += v[m] - last[m];
                        }
                    }
                    last = v;
                }
                ModelOp::Restart { .. } => {
                    for (m, lm) in last.iter_mut().enumerate() {
                        *lm = outs[m].volumes_m3.get(volume_at).copied().unwrap_or(0.0);
                    }
                    volume_at += 1;
                }
                ModelOp::Commit => total_m3 += open_m3,
                ModelOp::Discard => open_m3 = 0.0,
                ModelOp::Sample {
                    outlet,
                    record,
                    compared,
                    measured_ul_s,
                    ..
                } => {
                    if !(compared || (record && records)) {
                        continue;
                    }
                    let mut q = 0.0f64;
                    for m in 0..3 {
                        if outlet[m] {
                            q += outs[m]
                                .flows_m3_s
                                .get(flow_at[m])
                                .copied()
                                .unwrap_or(f64::NAN);
                            flow_at[m] += 1;
                        }
                    }
                    if compared {
                        rms.push(measured_ul_s, q / M3_PER_UL);
                        if residuals {
                            residual.push(measured_ul_s - q / M3_PER_UL);
                        }
                    }
                    if record && records {
                        record_q.push(q / M3_PER_UL);
                    }
                }
                ModelOp::Advance(_) | ModelOp::Command(_) => {}
            }
        }
        TraceRun {
            q_rms_diff_ul_s: rms.rms(),
            q_av_model_ul_s: Some(self.committed_s)
                .filter(|d| *d > 0.0)
                .map(|d| total_m3 / d / M3_PER_UL),
            record_q_ul_s: record_q,
            residual_ul_s: residual,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(bounds: TraceBounds) -> ModelTrace {
        ModelTrace::with_bounds(ModelOptions::default(), 30e3, 1e-3, bounds)
    }

    /// Offers `n` samples at 1 kHz, each compared, every 10th a record; returns the trace.
    fn offer(mut t: ModelTrace, n: u64) -> ModelTrace {
        for i in 0..n {
            let t_s = i as f64 * 1e-3;
            t.push_advance(t_s);
            t.push_sample(
                [false, true, false],
                Some(i as f64),
                (i % 10 == 0).then_some(QMeasured {
                    t_s,
                    q_ul_s: Some(i as f64),
                    calibrated: true,
                }),
            );
        }
        t
    }

    #[test]
    fn the_kept_sets_are_nested_and_an_even_share() {
        for level in 0..8 {
            let n = 1 << 16;
            let kept_now = (0..n).filter(|&i| kept(thinning_key(i), level)).count();
            let share = kept_now as f64 / n as f64;
            assert!(
                (share * f64::from(1u32 << level) - 1.0).abs() < 0.01,
                "{level}: {share}"
            );
            // Every key kept at level + 1 is kept at level.
            assert!(
                (0..n).all(|i| !kept(thinning_key(i), level + 1) || kept(thinning_key(i), level))
            );
        }
        // An even share of every phase of a cycle of 1000 samples (no aliasing).
        let mut per_phase = [0usize; 10];
        for i in 0..200_000u64 {
            if kept(thinning_key(i), 6) {
                per_phase[(i % 1000 / 100) as usize] += 1;
            }
        }
        let mean = per_phase.iter().sum::<usize>() as f64 / 10.0;
        assert!(
            per_phase
                .iter()
                .all(|&c| (c as f64 / mean - 1.0).abs() < 0.1),
            "{per_phase:?}"
        );
    }

    #[test]
    fn a_bounded_trace_stays_within_its_bounds_and_keeps_its_records_in_step() {
        let bounds = TraceBounds {
            max_compared: 1000,
            max_records: 200,
        };
        let t = offer(trace(bounds), 100_000);
        let (c, r) = t.kept_shares();
        assert!(
            t.kept_compared <= 1000 && t.kept_compared > 500,
            "{}",
            t.kept_compared
        );
        assert!(
            t.records.len() <= 200 && t.records.len() > 100,
            "{}",
            t.records.len()
        );
        assert_eq!(t.offered(), (100_000, 10_000));
        assert!((c - t.kept_compared as f64 / 1e5).abs() < 1e-12 && r < 0.02);
        // Each kept record sample carries the measured side of the same sample, and each
        // kept compared sample its measured Q (here the sample's index).
        let mut rec = t.records.iter();
        let mut last_advance = f64::NEG_INFINITY;
        let mut ops = 0usize;
        for op in &t.ops {
            ops += 1;
            match *op {
                ModelOp::Advance(a) => last_advance = a,
                ModelOp::Sample {
                    record,
                    compared,
                    measured_ul_s,
                    ..
                } => {
                    let i = (last_advance * 1e3).round();
                    if compared {
                        assert_eq!(measured_ul_s, i);
                    }
                    if record {
                        assert_eq!(rec.next().map(|q| q.t_s), Some(last_advance));
                    }
                }
                _ => {}
            }
        }
        assert!(rec.next().is_none());
        // Thinned: an advance before each kept sample, no more.
        assert!(ops <= 2 * (1000 + 200), "{ops} operations");
        let end = t.records_end_s().unwrap_or(f64::NAN);
        assert!((end - 100.0).abs() < 1e-9, "{end}");
        // Unbounded: every sample.
        let all = offer(trace(TraceBounds::UNBOUNDED), 10_000);
        assert_eq!((all.kept_compared, all.records.len()), (10_000, 1000));
        assert_eq!(all.ops.len(), 20_000);
    }
}

//! The samples a fit compares: measured and model Q(t) at every calibrated sample of the
//! steady whole cycles, grouped by cycle (the bootstrap's and the sandwich's blocks).
//!
//! This module holds the fit's only [`EventSink`]: with `collect` off it drops everything (the
//! objective replays need only the core's summary), with it on it keeps `/signal/q_measured`
//! and `/model/q` by their `t_s` fields (never by the log time).
//!
//! Two ways to the same numbers: [`replay_summary`] and [`replay_series`] replay the whole
//! host core with the trial pump; [`Prepared`] replays it once, recording what the core does
//! with its model ([`ModelTrace`]), and then runs only the model for each trial pump (the
//! fit's path; `tests/fit_fast_path.rs` checks that both agree).

use pumpbench_host_core::{
    core::{CoreConfig, CoreError, HostCore, Summary},
    events::{At, EventSink, RunEvent},
    topics::{LinePressures, ModelQ, QMeasured},
    trace::{ModelTrace, TraceBounds},
};
use pumpbench_model::pump::Pump;
use pumpbench_record::inputs::{
    describe, feed, feed_one, CoreInput, InputStream, LoadError, StreamItem,
};

/// The fit's sink: drops every event, or keeps the measured and model Q samples.
#[derive(Default)]
pub(crate) struct Collector {
    collect: bool,
    lines_too: bool,
    pub(crate) measured: Vec<QMeasured>,
    pub(crate) model: Vec<ModelQ>,
    pub(crate) lines: Vec<LinePressures>,
}

impl Collector {
    /// A collecting sink (with the line pressures when `lines` is true).
    pub(crate) fn collecting(lines: bool) -> Self {
        Collector {
            collect: true,
            lines_too: lines,
            ..Collector::default()
        }
    }
}

impl EventSink for Collector {
    fn emit(&mut self, _at: At, ev: RunEvent) {
        match ev {
            RunEvent::QMeasured(q) if self.collect => self.measured.push(q),
            RunEvent::ModelQ(m) if self.collect => self.model.push(m),
            RunEvent::Lines(l) if self.lines_too => self.lines.push(l),
            _ => {}
        }
    }
}

/// Measured and model Q over the steady whole cycles of one replay.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// Run time of each compared sample, s.
    pub t_s: Vec<f64>,
    /// Measured (calibrated) Q, µL/s.
    pub q_measured_ul_s: Vec<f64>,
    /// Model outlet Q, µL/s.
    pub q_model_ul_s: Vec<f64>,
    /// Cycle index of each sample (0 = first steady cycle), ascending.
    pub cycle: Vec<usize>,
    /// Number of cycles.
    pub cycles: usize,
}

/// The objective replay: the core's summary only (no per-sample records are built).
pub fn replay_summary(
    cfg: &CoreConfig,
    pump: &Pump,
    inputs: &[CoreInput],
) -> Result<Summary, CoreError> {
    let mut c = cfg.clone();
    c.pump = pump.clone();
    // No per-sample topic is wanted: the core builds them every `decimate` samples.
    c.decimate = u32::MAX;
    let mut core = HostCore::new(c)?;
    feed(&mut core, inputs, &mut Collector::default())?;
    Ok(core.summary())
}

/// As [`replay_summary`] with the recording's own pump, over a recording's stream: each
/// input is fed as it is read, nothing is kept.
pub fn replay_summary_stream(
    stream: &mut pumpbench_record::inputs::InputStream,
) -> Result<Summary, pumpbench_record::inputs::LoadError> {
    let mut c = stream.cfg.clone();
    c.decimate = u32::MAX;
    let mut core = HostCore::new(c)?;
    stream.feed_all(&mut core, &mut Collector::default(), |_| {})?;
    Ok(core.summary())
}

/// A replay that also returns the compared samples (at the recorded per-sample rate, at
/// most every 10th sample).
pub fn replay_series(
    cfg: &CoreConfig,
    pump: &Pump,
    inputs: &[CoreInput],
) -> Result<(Summary, Series), CoreError> {
    let mut c = cfg.clone();
    c.pump = pump.clone();
    // The recorded rate (every `decimate`-th sample, 100 Hz for `run`): the samples of a
    // cycle are correlated over many periods, so the Jacobian and the cycle scores lose
    // nothing by it, and the records the core builds cost 10× less than at full rate.
    c.decimate = c.decimate.clamp(1, 10);
    let period_s = cycle_period_s(&c);
    let first = f64::from(c.calibrator.first_steady_cycle);
    let mut core = HostCore::new(c)?;
    let mut sink = Collector::collecting(false);
    feed(&mut core, inputs, &mut sink)?;
    let summary = core.summary();
    let model: Vec<f64> = sink.model.iter().map(|m| m.q_out_ul_s).collect();
    Ok((
        summary,
        select(&sink.measured, &model, period_s, first, None),
    ))
}

/// A recording prepared for the fit: the host core replayed once with the nominal pump,
/// recording its model's part; each evaluation then runs only the model of the trial pump
/// over the trace (no signal chain, no calibration, the outlet flow only where it is
/// compared or recorded).
#[derive(Debug, Clone)]
pub struct Prepared {
    trace: ModelTrace,
    /// The nominal replay's summary: everything in it but the model's fields is the same
    /// for every pump.
    summary: Summary,
    period_s: f64,
    first_steady: f64,
}

/// Replays `inputs` once through a core built from `cfg` (its nominal pump), recording the
/// model trace, at the records' rate of [`replay_series`]; every sample is kept.
pub fn prepare(cfg: &CoreConfig, inputs: &[CoreInput]) -> Result<Prepared, CoreError> {
    prepare_bounded(cfg, inputs, TraceBounds::UNBOUNDED)
}

/// As [`prepare`], keeping at most `bounds` samples in the trace ([`TraceBounds`]).
pub fn prepare_bounded(
    cfg: &CoreConfig,
    inputs: &[CoreInput],
    bounds: TraceBounds,
) -> Result<Prepared, CoreError> {
    let mut p = Preparing::new(cfg, bounds)?;
    feed(&mut p.core, inputs, &mut Collector::default())?;
    Ok(p.finish())
}

/// As [`prepare_bounded`] over a recording's stream (one file or a split set): each input
/// is fed as it is read, so memory is the trace's (bounded by `bounds`), not the
/// recording's. `cfg` is the core configuration to replay with (the stream's, or with
/// another nominal pump); `limit`: feed only the first this many inputs. `progress` is
/// called every 4096 inputs with the count fed so far.
pub fn prepare_stream(
    stream: &mut InputStream,
    cfg: &CoreConfig,
    limit: Option<u64>,
    bounds: TraceBounds,
    mut progress: impl FnMut(u64, (usize, usize)),
) -> Result<Prepared, LoadError> {
    let mut p = Preparing::new(cfg, bounds)?;
    let mut sink = Collector::default();
    let mut i = 0u64;
    let limit = limit.unwrap_or(u64::MAX);
    while i < limit {
        let Some(item) = stream.next_item()? else {
            break;
        };
        let StreamItem::Input(input) = item else {
            continue;
        };
        feed_one(&mut p.core, &input, &mut sink).map_err(|e| CoreError::At {
            input: describe(i as usize, &input),
            source: Box::new(e),
        })?;
        i += 1;
        if i % 4096 == 0 {
            progress(i, stream.parts_read());
        }
    }
    progress(i, stream.parts_read());
    Ok(p.finish())
}

/// A core replaying with its model trace on.
struct Preparing {
    core: HostCore,
    period_s: f64,
    first_steady: f64,
    options: pumpbench_model::pump::ModelOptions,
    p0_pa: f64,
}

impl Preparing {
    fn new(cfg: &CoreConfig, bounds: TraceBounds) -> Result<Self, CoreError> {
        let mut c = cfg.clone();
        c.decimate = c.decimate.clamp(1, 10);
        let period_s = cycle_period_s(&c);
        let first_steady = f64::from(c.calibrator.first_steady_cycle);
        let (options, p0_pa) = (c.options, c.drive.p0_pa);
        let mut core = HostCore::new(c)?;
        core.record_model_trace_bounded(bounds);
        Ok(Preparing {
            core,
            period_s,
            first_steady,
            options,
            p0_pa,
        })
    }

    fn finish(mut self) -> Prepared {
        let summary = self.core.summary();
        let trace = self
            .core
            .take_model_trace()
            .unwrap_or_else(|| ModelTrace::new(self.options, self.p0_pa, 1e-3));
        Prepared {
            trace,
            summary,
            period_s: self.period_s,
            first_steady: self.first_steady,
        }
    }
}

impl Prepared {
    /// As [`replay_summary`] with `pump`, from the trace (its membranes on up to
    /// `threads` threads).
    pub fn summary(&self, pump: &Pump, threads: usize) -> Result<Summary, CoreError> {
        let r = self.trace.run(pump, false, threads)?;
        let mut s = self.summary.clone();
        s.q_rms_diff_ul_s = r.q_rms_diff_ul_s;
        s.q_av_model_ul_s = r.q_av_model_ul_s;
        Ok(s)
    }

    /// As [`Prepared::summary`], and measured − model Q at every compared sample, µL/s, in
    /// the core's order (the samples of the summary's `q_rms_diff_ul_s`, at the full rate):
    /// the residual vector of the least-squares fit. It costs what the summary costs.
    pub fn residuals(&self, pump: &Pump, threads: usize) -> Result<(Summary, Vec<f64>), CoreError> {
        let r = self.trace.run_with(pump, false, true, threads)?;
        let mut s = self.summary.clone();
        s.q_rms_diff_ul_s = r.q_rms_diff_ul_s;
        s.q_av_model_ul_s = r.q_av_model_ul_s;
        Ok((s, r.residual_ul_s))
    }

    /// As [`replay_series`] with `pump`, from the trace.
    pub fn series(&self, pump: &Pump, threads: usize) -> Result<(Summary, Series), CoreError> {
        let r = self.trace.run(pump, true, threads)?;
        let mut s = self.summary.clone();
        s.q_rms_diff_ul_s = r.q_rms_diff_ul_s;
        s.q_av_model_ul_s = r.q_av_model_ul_s;
        let series = select(
            self.trace.records(),
            &r.record_q_ul_s,
            self.period_s,
            self.first_steady,
            self.trace.records_end_s(),
        );
        Ok((s, series))
    }

    /// The trace's share of the compared samples and of the records kept, and the counts
    /// the core offered before thinning ([`TraceBounds`]).
    pub fn thinning(&self) -> Thinning {
        let (compared_share, records_share) = self.trace.kept_shares();
        let (compared, records) = self.trace.offered();
        Thinning {
            compared,
            records,
            compared_share,
            records_share,
        }
    }

    /// The model operations each evaluation runs (about two per sample).
    pub fn trace_len(&self) -> usize {
        self.trace.len()
    }
}

/// How much of a recording a prepared trace keeps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Thinning {
    /// Compared samples of the whole replay.
    pub compared: u64,
    /// Records of the whole replay.
    pub records: u64,
    /// The share of the compared samples the objective uses, (0, 1].
    pub compared_share: f64,
    /// The share of the records the standard errors use, (0, 1].
    pub records_share: f64,
}

impl Thinning {
    /// Whether every sample is used.
    pub fn is_whole(&self) -> bool {
        self.compared_share >= 1.0 && self.records_share >= 1.0
    }
}

/// One cycle, s: the sequence's steps at the step rate.
pub fn cycle_period_s(cfg: &CoreConfig) -> f64 {
    cfg.drive.sequence.len() as f64 / cfg.drive.freq_hz
}

/// The calibrated samples of the whole cycles from table cycle `first_steady` on. Run time 0
/// is the warm-up edge; table cycle c spans [(c + 1)·T, (c + 2)·T). `end_s`: where the
/// samples end (None: the last record plus the spacing of the first two).
fn select(
    q: &[QMeasured],
    m: &[f64],
    period_s: f64,
    first_steady: f64,
    end_s: Option<f64>,
) -> Series {
    let mut s = Series::default();
    if period_s.is_nan() || period_s <= 0.0 {
        return s;
    }
    // The last record may lie up to one record spacing before the last sample.
    let spacing = match q {
        [a, b, ..] => (b.t_s - a.t_s).max(0.0),
        _ => 0.0,
    };
    let last_t = end_s
        .unwrap_or_else(|| q.iter().map(|x| x.t_s).fold(f64::NEG_INFINITY, f64::max) + spacing);
    let mut index: Option<(i64, usize)> = None;
    for (a, b) in q.iter().zip(m) {
        let Some(q_ul_s) = a.q_ul_s.filter(|v| v.is_finite()) else {
            continue;
        };
        if !a.calibrated || !b.is_finite() {
            continue;
        }
        let c = (a.t_s / period_s).floor() - 1.0;
        if c < first_steady || (c + 2.0) * period_s > last_t {
            continue;
        }
        let c = c as i64;
        let k = match index {
            Some((prev, k)) if prev == c => k,
            Some((_, k)) => k + 1,
            None => 0,
        };
        index = Some((c, k));
        s.t_s.push(a.t_s);
        s.q_measured_ul_s.push(q_ul_s);
        s.q_model_ul_s.push(*b);
        s.cycle.push(k);
    }
    s.cycles = index.map_or(0, |(_, k)| k + 1);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_calibrated_samples_of_whole_steady_cycles_are_kept() {
        let period = 1.0;
        let mut q = Vec::new();
        let mut m = Vec::new();
        for i in 0..55 {
            let t = i as f64 * 0.1;
            q.push(QMeasured {
                t_s: t,
                q_ul_s: Some(t),
                calibrated: i != 31,
            });
            m.push(ModelQ {
                t_s: t,
                q_out_ul_s: 2.0 * t,
                q_in_ul_s: 0.0,
                q_v1_ul_s: 0.0,
                q_c_ul_s: 0.0,
                q_v2_ul_s: 0.0,
            });
        }
        // Run time 0..5.4 s: table cycle 0 is [1, 2), steady from cycle 1: [2, 3), [3, 4);
        // [4, 5) ends at 5 ≤ 5.4 so it is whole; [5, 6) is not.
        let m: Vec<f64> = m.iter().map(|x| x.q_out_ul_s).collect();
        let s = select(&q, &m, period, 1.0, None);
        assert_eq!(s.cycles, 3);
        assert_eq!(s.t_s.len(), 29, "sample 31 (t = 3.1) is uncalibrated");
        assert!(s.t_s.iter().all(|t| (1.99..4.99).contains(t)));
        assert_eq!(s.cycle.first(), Some(&0));
        assert_eq!(s.cycle.last(), Some(&2));
        assert_eq!(s.q_model_ul_s[0], 2.0 * s.q_measured_ul_s[0]);
    }
}

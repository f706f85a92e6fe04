//! The host's processing core, sans-IO: unit messages (and balance readings) in, records
//! out. The live service and `replay` drive the same core, so a replay recomputes exactly
//! what the run recorded.
//!
//! Time axis: `t_s` is unit time since the run's origin (the unit time of the first
//! commanded edge, where the model's lines start at 0 Pa), in seconds.

use crate::{
    balance::BalanceFit,
    cycles::CycleAccumulator,
    events::{At, EventSink, RunEvent},
    gaps::Gaps,
    qav::QavSettings,
    schedule::Schedule,
    segments::{SegmentEdge, SegmentFigures, Segments},
    signal::{
        calib::{Calibrator, CalibratorSettings, RmsDiff},
        chain::{ChannelLayout, SensorChain, SensorChainSettings, ZeroReading, ZeroSettings},
        error::SignalError,
    },
    timebase::{BatchTrack, TimeBase},
    topics::{
        DeltaP, LinePressures, LinkGap, ModelQ, QMeasured, RawBatch, SignalVolts, UnitFault,
        UnitStatus, UnitStep,
    },
    trace::{ModelOp, ModelTrace},
};
use firmware_protocol::{LineState, LineStates, SampleBatch, UnitMsg};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, ModelOptions, Pump},
    sequence::routes,
    sim::PumpModel,
};
use serde::{Deserialize, Serialize};

/// Everything the core needs to know about the run (stored in the recording's metadata
/// as `run_config.core_config`, so `replay` rebuilds the same core).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[non_exhaustive]
pub struct CoreConfig {
    /// The host's nominal pump (the live model's parameters).
    pub pump: Pump,
    /// Model options.
    pub options: ModelOptions,
    /// p0, f and the sequence.
    pub drive: Drive,
    /// Sensor transfer functions.
    pub chain: SensorChainSettings,
    /// Sampled channels, as a channel mask (bit c = ADC channel c).
    pub channel_mask: u8,
    /// Calibration settings.
    pub calibrator: CalibratorSettings,
    /// Record every n-th sample on the per-sample topics (the raw batches are full rate).
    pub decimate: u32,
    /// Where Q_av comes from.
    pub q_av: QavMode,
    /// Internal step of the live model, s (the sample period, at most 1 ms).
    #[serde(default = "default_model_step_s")]
    pub model_step_s: f64,
    /// An experiment plan's segments, in the order they run (`run --plan`; empty for a
    /// single run). The first one's drive is `drive`; every warm-up edge of the run proper
    /// that is not a restart after a gap starts the next one.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<SegmentConfig>,
    /// A flow-rate setpoint (`run --target-q-ul-s`): at the close of the last segment's
    /// last cycle the core's controller adds the next trim segment to `segments`
    /// ([`crate::setpoint`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint: Option<crate::setpoint::SetpointConfig>,
}

pub use crate::segments::{SegmentConfig, REZERO_SETTLE_S};

impl CoreConfig {
    /// The configuration `run` gives the core for `pump` driven by `drive` at
    /// `sample_rate_hz`, Q_av from `q_av`: the model's default options, the nominal sensor
    /// chain, every channel, the calibrator over whole cycles from the first after the
    /// warm-up (mean factor 1; a gap of 50 sample periods abandons the cycles it falls in),
    /// every (rate/100)-th sample on the decimated topics (100 Hz), and the live model's
    /// step the sample period, at most 1 ms. Change a field after it where a caller differs
    /// (an import's sample period, a real link's mean factor).
    pub fn new(pump: Pump, drive: Drive, sample_rate_hz: u32, q_av: QavMode) -> Self {
        let rate = sample_rate_hz.max(1);
        let steps = drive.sequence.len();
        let mut calibrator = CalibratorSettings::from_sequence(steps, 1.0 / drive.freq_hz);
        calibrator.first_steady_cycle = 1;
        calibrator.max_sample_gap_s = 50.0 / f64::from(rate);
        calibrator.mean_factor = 1.0;
        CoreConfig {
            pump,
            options: ModelOptions::default(),
            drive,
            chain: SensorChainSettings::default(),
            channel_mask: firmware_protocol::ChannelMask::ALL.0,
            calibrator,
            decimate: (rate / 100).max(1),
            q_av,
            model_step_s: (1.0 / f64::from(rate)).min(1e-3),
            segments: Vec::new(),
            setpoint: None,
        }
    }
}

impl QavMode {
    /// Q_av from the balance: readings from `steady_from_s` of run time on, at least 5 before
    /// the first estimate, water at 20 °C.
    pub fn balance(steady_from_s: f64) -> Self {
        QavMode::Balance {
            water_density_kg_m3: pumpbench_bench::balance::WATER_DENSITY_20C_KG_M3,
            steady_from_s,
            min_readings: 5,
        }
    }
}

fn default_model_step_s() -> f64 {
    1e-3
}

/// Where Q_av comes from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum QavMode {
    /// Given by hand, m³/s.
    Given {
        /// Q_av, m³/s.
        q_av_m3_s: f64,
    },
    /// Least-squares slope of the balance's mass over the steady part ÷ water density.
    Balance {
        /// Water density, kg/m³.
        water_density_kg_m3: f64,
        /// Readings before this run time are not used, s.
        steady_from_s: f64,
        /// Readings needed before the first estimate.
        min_readings: usize,
    },
}

/// The run summary (the `--json` object of `run` and `replay`; names are a public interface).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// The MCAP file written (or replayed).
    pub output: String,
    /// Unit time from the first sample to the last, s.
    pub duration_s: f64,
    /// Whole cycles completed (after the warm-up).
    pub cycles: u64,
    /// Samples received (per channel).
    pub samples: u64,
    /// Samples lost (gaps in the batch sequence counter × batch size) plus records the
    /// recorder had to drop.
    pub dropped: u64,
    /// Frames rejected for a bad CRC.
    pub crc_errors: u64,
    /// Q_av from the balance (or given), µL/s; null when unknown.
    pub q_av_balance_ul_s: Option<f64>,
    /// Its standard error, µL/s.
    pub q_av_balance_stderr_ul_s: Option<f64>,
    /// Mean of Q(t) over the steady whole cycles, calibrated with the final Q_av, ÷ the
    /// calibration's mean factor, µL/s: equals the balance's Q_av when the calibration is
    /// consistent (same whole cycles in both).
    pub q_av_measured_ul_s: Option<f64>,
    /// The live model's average outlet flow over the same whole cycles, µL/s.
    pub q_av_model_ul_s: Option<f64>,
    /// RMS of measured − model Q over the steady cycles, µL/s.
    pub q_rms_diff_ul_s: Option<f64>,
    /// Link losses the run resumed from (each one a gap in the data, marked on `/link/gap`).
    #[serde(default)]
    pub gaps: u64,
    /// Run time lost to those gaps, s.
    #[serde(default)]
    pub gap_s: f64,
    /// Why Q_av (and so the calibrated Q(t)) is unknown; absent when it is known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_note: Option<String>,
    /// Where `q_av_balance_ul_s` comes from: `balance` (the balance's readings), `given` (by
    /// hand to `run`) or `imported` (given to `import`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_av_source: Option<String>,
    /// An experiment plan's segments that started, one row each as on `/plan/result`
    /// (absent for a single run; the Q_av figures above are then the last segment's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<crate::topics::PlanResult>,
    /// Segments in the plan (absent for a single run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segments_planned: Option<u32>,
    /// With `--target-q-ul-s`: run time at which a trim segment's Q_av first came within
    /// the tolerance (±2 %) of the setpoint, s (absent: not settled).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint_settled_s: Option<f64>,
    /// … and the whole cycles run by then (warm-up periods not counted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint_settled_cycles: Option<u64>,
    /// The last trim segment's error ÷ the setpoint (absent: none measured).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint_error_fraction: Option<f64>,
}

/// The processing core.
pub struct HostCore {
    cfg: CoreConfig,
    chain: SensorChain,
    calib: Calibrator,
    model: PumpModel,
    time: TimeBase,
    first_sample_s: Option<f64>,
    last_sample_s: f64,
    samples: u64,
    lost_samples: u64,
    next_sequence: Option<u32>,
    decimate_phase: u32,
    /// Steady-cycle sums of measured Q, ΔP and the model's outlet volume: the open cycle's
    /// and the committed ones' (only whole cycles count).
    cycles_acc: CycleAccumulator,
    rms: RmsDiff,
    model_volume_t1_s: f64,
    last_model_volumes: [f64; 3],
    current_states: [bool; 3],
    cycles: u64,
    cycle_open: Option<u32>,
    q_av_stderr_m3_s: Option<f64>,
    late_step_events: u64,
    /// The balance fit (QavMode::Balance; None when Q_av is given).
    balance: Option<BalanceFit>,
    /// Where the table's edges fall (re-anchored by every step event), which comes next,
    /// and their numbering across gaps.
    schedule: Schedule,
    /// Samples before the warm-up edge (lines vented): the zero reading.
    zero: ZeroReading,
    /// Whether the run proper (the warm-up edge) has begun.
    running: bool,
    /// What the zero reading did, for the summary and metadata.
    zero_outcome: Option<String>,
    /// The first cycle that counts as steady (raised after every gap).
    steady_from_cycle: u32,
    /// The gaps so far and whether the link is down now (samples are then recorded raw
    /// only).
    gaps: Gaps,
    /// What the core does with its model, when asked for (the fit's fast path).
    trace: Option<ModelTrace>,
    /// The last batch taken in the run proper (the reference for timestamp jumps).
    batches: BatchTrack,
    /// Batches and step events refused (out of range, or beyond what the model may step).
    refused_inputs: u64,
    /// Run time of the last commanded edge (warm-up or restart), s.
    anchor_s: f64,
    /// Model steps taken, and the budget.
    model_steps: f64,
    budget: ModelBudget,
    /// The plan's segments (empty for a single run), the one that runs, their results, a
    /// zero reading between them and the setpoint's trims.
    plan: Segments,
}

/// The `name` of the log lines the core itself emits (`/log`): a replay recomputes them, so
/// the recorded ones are not passed through again.
pub const CORE_LOG_NAME: &str = "pumpbench.core";

/// How much later than the host's wall-clock gap the restart edge may come on a unit
/// clock that ran on (the reconnection handshake and the warm-up command), s.
const RESUME_SLACK_S: f64 = 5.0;

/// A batch whose first sample lies more than this many batch lengths beyond the time its
/// predecessor and the sequence counter imply (or at or before the previous sample) is a
/// timestamp jump: a gap on `/link/gap` (`unit_clock_reset`), bridged on the run-time axis.
pub const MAX_JUMP_BATCHES: u64 = 4;
/// Longest sample period taken, µs (the unit's slowest rate, 1 Hz); a batch with a longer
/// or a zero period is refused (counted as lost samples, logged).
pub const MAX_SAMPLE_PERIOD_US: u32 = 1_000_000;
/// Most live-model steps one sample period may take (`run` and `import` give at most 1000).
pub const MAX_MODEL_STEPS_PER_SAMPLE: f64 = 1024.0;
/// Most live-model steps one input may advance the model by; an input that would take
/// more (a timestamp far ahead, a gap on a clock that ran on) is bridged as a gap instead.
pub const MAX_MODEL_ADVANCE_STEPS: f64 = 2e6;
/// The live model's work budget: the core never steps the model more than
/// `base_steps + steps_per_sample × samples` times in all (an error names the limit).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelBudget {
    /// Steps allowed whatever the samples (gaps, the first period), default 2·10⁷.
    pub base_steps: f64,
    /// Steps allowed per sample taken, default [`MAX_MODEL_STEPS_PER_SAMPLE`].
    pub steps_per_sample: f64,
}

impl Default for ModelBudget {
    fn default() -> Self {
        ModelBudget {
            base_steps: 2e7,
            steps_per_sample: MAX_MODEL_STEPS_PER_SAMPLE,
        }
    }
}

/// How a `/link/gap` that marks a timestamp jump starts its `reason` (`replay` recomputes
/// these gaps rather than replaying them as link losses).
pub const TIME_JUMP_REASON: &str = "timestamp jump";
/// Largest `calibrator.history_len` taken from a configuration (16 MiB of history).
pub const MAX_HISTORY_LEN: usize = 1 << 20;
/// What [`HostCore::new`] checks a configuration from a file against (a limit error names
/// the field and the limit).
fn check_limits(cfg: &CoreConfig) -> Result<(), CoreError> {
    let limit = |field: &'static str, value: String, allowed: String| {
        Err(CoreError::Limit {
            field,
            value,
            allowed,
        })
    };
    let h = cfg.calibrator.history_len;
    if !(2..=MAX_HISTORY_LEN).contains(&h) {
        return limit(
            "core_config.calibrator.history_len",
            h.to_string(),
            format!("2 ..= {MAX_HISTORY_LEN}"),
        );
    }
    let m = cfg.model_step_s;
    if !(m.is_finite() && (1e-6..=1e-3).contains(&m)) {
        return limit(
            "core_config.model_step_s",
            m.to_string(),
            "1e-6 ..= 1e-3 s".into(),
        );
    }
    for drive in std::iter::once(&cfg.drive).chain(cfg.segments.iter().map(|s| &s.drive)) {
        let period_s = drive.sequence.len() as f64 / drive.freq_hz;
        if period_s / m > MAX_MODEL_ADVANCE_STEPS {
            return limit(
                "core_config.drive.freq_hz",
                drive.freq_hz.to_string(),
                format!(
                    "a cycle of at most {MAX_MODEL_ADVANCE_STEPS} model steps (>= {} Hz at this model step)",
                    drive.sequence.len() as f64 / (MAX_MODEL_ADVANCE_STEPS * m)
                ),
            );
        }
    }
    for (i, seg) in cfg.segments.iter().enumerate() {
        seg.drive.validate()?;
        if seg.drive.sequence.is_empty() || seg.drive.sequence.len() > usize::from(u8::MAX) {
            return limit(
                "core_config.segments[].drive.sequence",
                format!("segment {i}: {} steps", seg.drive.sequence.len()),
                "1 ..= 255 steps".into(),
            );
        }
    }
    Ok(())
}

fn high(s: LineState) -> Option<bool> {
    match s {
        LineState::High => Some(true),
        LineState::Low => Some(false),
        LineState::Vented => None,
    }
}

impl HostCore {
    /// A core for `cfg`.
    pub fn new(mut cfg: CoreConfig) -> Result<Self, CoreError> {
        // The configuration may come from a file (replay): validate what the core relies on.
        cfg.drive.validate()?;
        check_limits(&cfg)?;
        let bits: Vec<[i64; 3]> = cfg
            .drive
            .sequence
            .steps
            .iter()
            .map(|s| s.map(i64::from))
            .collect();
        pumpbench_model::sequence::Sequence::from_bits(&bits)
            .map_err(pumpbench_model::pump::ParamError::from)?;
        let chain = SensorChain::new(cfg.chain, ChannelLayout::from_mask_bits(cfg.channel_mask)?)?;
        let calib = Calibrator::new(cfg.calibrator)?;
        let model = PumpModel::new(&cfg.pump, &cfg.options, cfg.drive.p0_pa, cfg.model_step_s)?;
        Ok(HostCore {
            chain,
            calib,
            model,
            time: TimeBase::default(),
            first_sample_s: None,
            last_sample_s: 0.0,
            samples: 0,
            lost_samples: 0,
            next_sequence: None,
            decimate_phase: 0,
            cycles_acc: CycleAccumulator::default(),
            rms: RmsDiff::default(),
            model_volume_t1_s: 0.0,
            last_model_volumes: [0.0; 3],
            current_states: [false; 3],
            cycles: 0,
            cycle_open: None,
            q_av_stderr_m3_s: None,
            late_step_events: 0,
            balance: match cfg.q_av {
                QavMode::Balance {
                    water_density_kg_m3,
                    steady_from_s,
                    min_readings,
                } => Some(BalanceFit::new(
                    QavSettings {
                        water_density_kg_m3,
                        steady_from_s,
                        include_unstable: false,
                    },
                    min_readings,
                )),
                QavMode::Given { .. } => None,
            },
            schedule: Schedule::default(),
            zero: ZeroReading::new(
                ChannelLayout::from_mask_bits(cfg.channel_mask)?,
                &cfg.chain.adc,
            ),
            running: false,
            zero_outcome: None,
            steady_from_cycle: cfg.calibrator.first_steady_cycle,
            gaps: Gaps::default(),
            trace: None,
            batches: BatchTrack::default(),
            refused_inputs: 0,
            anchor_s: 0.0,
            model_steps: 0.0,
            budget: ModelBudget::default(),
            // The segments live in the plan from here (a setpoint's trim segments join them).
            plan: Segments::new(std::mem::take(&mut cfg.segments), cfg.setpoint),
            cfg,
        })
        .and_then(|mut c: HostCore| {
            if let QavMode::Given { q_av_m3_s } = c.cfg.q_av {
                c.set_q_av(q_av_m3_s, None)?;
            }
            Ok(c)
        })
    }

    /// From now on, records everything the core does with its live model, for
    /// [`HostCore::take_model_trace`] (call it before the first input). The core's own
    /// results are unchanged.
    pub fn record_model_trace(&mut self) {
        self.record_model_trace_bounded(crate::trace::TraceBounds::UNBOUNDED);
    }

    /// As [`HostCore::record_model_trace`], keeping at most `bounds` samples in the trace
    /// (it thins itself beyond them: [`crate::trace::thinning_key`]).
    pub fn record_model_trace_bounded(&mut self, bounds: crate::trace::TraceBounds) {
        self.trace = Some(ModelTrace::with_bounds(
            self.cfg.options,
            self.cfg.drive.p0_pa,
            self.cfg.model_step_s.clamp(1e-6, 1e-3),
            bounds,
        ));
    }

    /// The model trace recorded since [`HostCore::record_model_trace`] (None: not asked
    /// for), to be re-run with other parameters ([`ModelTrace::run`]).
    pub fn take_model_trace(&mut self) -> Option<ModelTrace> {
        let mut t = self.trace.take()?;
        t.committed_s = self.cycles_acc.committed().duration_s + self.plan.committed_before_s();
        t.finish();
        Some(t)
    }

    fn trace(&mut self, op: ModelOp) {
        if let Some(t) = self.trace.as_mut() {
            match op {
                ModelOp::Advance(t_s) => t.push_advance(t_s),
                op => t.push(op),
            }
        }
    }

    /// The live model advanced to run time `t_s` (recorded in the trace).
    /// Sets the run's origin (unit time of the first commanded edge), µs.
    pub fn set_origin(&mut self, t_unit_us: u64) {
        self.time.set_origin(t_unit_us);
    }

    fn t_s(&self, t_unit_us: u64) -> f64 {
        self.time.run_time_s(t_unit_us)
    }

    /// Run time of the latest sample, s (the time axis the balance readings use).
    pub fn run_time_s(&self) -> f64 {
        self.last_sample_s
    }

    /// The link was lost. The open cycle is abandoned; samples are recorded raw only until
    /// the run restarts with a warm-up edge after [`HostCore::on_link_restored`]. Recorded
    /// on `/link/gap` (event "lost"); `replay` calls this again from that record.
    pub fn on_link_lost(
        &mut self,
        reason: &str,
        sink: &mut impl EventSink,
    ) -> Result<(), CoreError> {
        let t = self.last_sample_s;
        if !self.gaps.lose(t) {
            return Ok(());
        }
        // A zero reading between segments that the loss cut is not applied.
        self.plan.cancel_rezero();
        if let Some(b) = self.balance.as_mut() {
            b.new_segment();
        }
        sink.emit(
            At::Run(t),
            RunEvent::LinkGap(LinkGap {
                t_s: t,
                event: LinkGap::LOST.into(),
                reason: reason.to_string(),
                t_lost_s: t,
                gap_s: 0.0,
                wall_gap_s: 0.0,
                attempts: 0,
                unit_clock_reset: false,
            }),
        );
        if !self.running {
            return Ok(());
        }
        self.calib.abandon_open();
        self.cycle_open = None;
        self.discard_open_cycle();
        if t >= self.model_volume_t1_s {
            self.advance_model(t)?;
        }
        // The model keeps its lines as they were: whether the unit kept running its table or
        // vented on its watchdog is unknown until the link is back; the warm-up period after
        // the restart brings the model and the pump to the same state.
        self.account_model_volume();
        Ok(())
    }

    /// The link is back after `wall_gap_s` of host time and `attempts` connection
    /// attempts; the next warm-up edge restarts the run.
    pub fn on_link_restored(&mut self, wall_gap_s: f64, attempts: u32) {
        self.gaps.restore(wall_gap_s, attempts);
    }

    /// The restart edge after a gap at unit time `t_edge_us`: the run-time axis (shifted if
    /// the unit's clock restarted), the edge and cycle numbering and the steady bound.
    fn resume(&mut self, t_edge_us: u64, sink: &mut impl EventSink) -> f64 {
        let down = self.gaps.take_down();
        let (wall_gap_s, attempts) = down.restored.unwrap_or((0.0, 0));
        let t_cont = self.t_s(t_edge_us);
        // The unit's clock ran on if the restart edge lies after the loss by no more than
        // the host's wall-clock gap plus the handshake; otherwise it restarted (or jumped)
        // and the host's wall clock bridges the gap.
        let elapsed = t_cont - down.t_lost_s;
        // A gap longer than the model may be stepped over at once is bridged too.
        let max_s = self.max_advance_s();
        let reset = elapsed > max_s
            || match down.restored {
                Some((wall, _)) => !(elapsed > 0.0 && elapsed <= wall + RESUME_SLACK_S),
                None => elapsed.is_nan() || elapsed <= 0.0,
            };
        if reset {
            self.time
                .shift(down.t_lost_s + wall_gap_s.clamp(1e-3, max_s) - t_cont);
        }
        self.batches.forget_last();
        let t = self.t_s(t_edge_us);
        let n = self.cfg.drive.sequence.len() as u64;
        let step_s = 1.0 / self.cfg.drive.freq_hz;
        // Numbering: past every cycle started before the gap.
        // The table restarts one period after the warm-up edge.
        let cycle_base = self.schedule.restart(t, n, step_s);
        self.steady_from_cycle = cycle_base.saturating_add(self.cfg.calibrator.first_steady_cycle);
        self.calib.set_steady_from_cycle(self.steady_from_cycle);
        self.next_sequence = None;
        // The warm-up period after the restart edge pumps nothing (the balance's time).
        self.gaps.resumed(down.t_lost_s, t, t + n as f64 * step_s);
        sink.emit(
            At::Run(t),
            RunEvent::LinkGap(LinkGap {
                t_s: t,
                event: LinkGap::RESUMED.into(),
                reason: String::new(),
                t_lost_s: down.t_lost_s,
                gap_s: t - down.t_lost_s,
                wall_gap_s,
                attempts,
                unit_clock_reset: reset,
            }),
        );
        t
    }

    /// Sets the live model's work budget (the default suits any real recording).
    pub fn set_model_budget(&mut self, budget: ModelBudget) {
        self.budget = budget;
    }

    /// Model steps taken so far.
    pub fn model_steps(&self) -> f64 {
        self.model_steps
    }

    /// Steps the live model to run time `t`, within the budget.
    fn advance_model(&mut self, t: f64) -> Result<(), CoreError> {
        let from = self.model.membranes()[0].time_s();
        if t > from {
            self.model_steps += (t - from) / self.cfg.model_step_s;
            let limit = self.budget.base_steps + self.budget.steps_per_sample * self.samples as f64;
            if self.model_steps > limit {
                return Err(CoreError::Limit {
                    field: "live model steps",
                    value: format!("{:.0}", self.model_steps),
                    allowed: format!(
                        "at most {:.0} (base {:.0} + {:.0} per sample; the recording's times imply more model time than its samples cover)",
                        limit, self.budget.base_steps, self.budget.steps_per_sample
                    ),
                });
            }
            self.model.advance_to(t);
        }
        self.trace(ModelOp::Advance(t));
        Ok(())
    }

    /// The longest stretch of run time the live model is stepped over at once, s.
    fn max_advance_s(&self) -> f64 {
        MAX_MODEL_ADVANCE_STEPS * self.cfg.model_step_s
    }

    /// Why batch `b` cannot be taken (its numbers are out of range), if so.
    fn refuse_batch(&self, b: &SampleBatch) -> Option<String> {
        let n = b.samples_per_channel() as u64;
        let dt = b.sample_period_us;
        if dt == 0 && n > 1 {
            return Some("sample_period_us is 0".into());
        }
        if dt > MAX_SAMPLE_PERIOD_US {
            return Some(format!(
                "sample_period_us = {dt} exceeds the limit of {MAX_SAMPLE_PERIOD_US}"
            ));
        }
        let steps = f64::from(dt) * 1e-6 / self.cfg.model_step_s;
        if steps > MAX_MODEL_STEPS_PER_SAMPLE {
            return Some(format!(
                "sample_period_us = {dt} is {steps:.0} model steps, more than {MAX_MODEL_STEPS_PER_SAMPLE}"
            ));
        }
        if b.t_first_us
            .0
            .checked_add(n.saturating_sub(1) * u64::from(dt))
            .is_none()
        {
            return Some(format!(
                "t_first_us = {} overflows over the batch",
                b.t_first_us.0
            ));
        }
        None
    }

    /// An input refused: counted and said on `/log`.
    fn refuse(&mut self, what: String, sink: &mut impl EventSink) {
        self.refused_inputs += 1;
        let t = self.last_sample_s;
        sink.emit(
            At::Run(t),
            RunEvent::Log(crate::events::LogLine {
                t_s: t,
                level: crate::events::LogLevel::Warning,
                message: what,
                name: CORE_LOG_NAME.into(),
            }),
        );
    }

    /// Whether batch `b` (of the run proper, link up) jumps in time: `Some(bridge_s)`, the
    /// run time to put between the last sample and its first.
    fn jump_of(&self, b: &SampleBatch) -> Option<f64> {
        let t_first = b.t_first_us.0;
        let n = b.samples_per_channel() as u64;
        let dt = u64::from(b.sample_period_us);
        let advance_s = self.t_s(t_first) - self.model_volume_t1_s;
        let too_far = advance_s > self.max_advance_s();
        let lost_batches = match self.next_sequence {
            Some(next) => {
                let gap = b.sequence.wrapping_sub(next);
                if gap < u32::MAX / 2 {
                    u64::from(gap)
                } else {
                    0
                }
            }
            None => 0,
        };
        let Some(timing) = self
            .batches
            .timing(t_first, n, dt, lost_batches, MAX_JUMP_BATCHES)
        else {
            // The first batch of a segment: only what the model may be stepped over.
            return too_far.then_some(dt as f64 * 1e-6);
        };
        (timing.jumped || too_far).then_some(timing.implied_s.min(self.max_advance_s()))
    }

    /// A timestamp jump before batch `b`: marked as a gap on `/link/gap` (lost at the last
    /// sample, resumed `bridge_s` later with `unit_clock_reset`), the run-time axis bridged
    /// so that the model is stepped over `bridge_s` only; the open cycle is abandoned.
    fn time_jump(&mut self, b: &SampleBatch, bridge_s: f64, sink: &mut impl EventSink) {
        let t_lost = self.last_sample_s;
        let t_new = t_lost + bridge_s.max(1e-6);
        self.time.shift(t_new - self.t_s(b.t_first_us.0));
        let reason = match self.batches.last_unit_us() {
            Some(last) => format!(
                "{TIME_JUMP_REASON}: /unit/raw_batch sequence {} starts at unit time {} µs after a sample at {} µs",
                b.sequence, b.t_first_us.0, last
            ),
            None => format!(
                "{TIME_JUMP_REASON}: /unit/raw_batch sequence {} starts at unit time {} µs, {:.3} s past the model",
                b.sequence,
                b.t_first_us.0,
                t_lost - self.model_volume_t1_s
            ),
        };
        self.gaps.jumped(t_lost, t_new);
        if let Some(b) = self.balance.as_mut() {
            b.new_segment();
        }
        let gap = |event: &str, t_s: f64, reason: String| LinkGap {
            t_s,
            event: event.into(),
            reason,
            t_lost_s: t_lost,
            gap_s: if event == LinkGap::LOST {
                0.0
            } else {
                t_new - t_lost
            },
            wall_gap_s: 0.0,
            attempts: 0,
            unit_clock_reset: event != LinkGap::LOST,
        };
        sink.emit(
            At::Run(t_lost),
            RunEvent::LinkGap(gap(LinkGap::LOST, t_lost, reason.clone())),
        );
        sink.emit(
            At::Run(t_new),
            RunEvent::LinkGap(gap(LinkGap::RESUMED, t_new, reason.clone())),
        );
        sink.emit(
            At::Run(t_lost),
            RunEvent::Log(crate::events::LogLine {
                t_s: t_lost,
                level: crate::events::LogLevel::Warning,
                message: format!("{reason}; marked as a gap of {:.6} s", t_new - t_lost),
                name: CORE_LOG_NAME.into(),
            }),
        );
        self.calib.abandon_open();
        self.cycle_open = None;
        self.discard_open_cycle();
    }

    /// Timestamp jumps bridged as gaps.
    pub fn time_jumps(&self) -> u64 {
        self.gaps.time_jumps()
    }

    /// Batches and step events refused (out of range).
    pub fn refused_inputs(&self) -> u64 {
        self.refused_inputs
    }

    fn discard_open_cycle(&mut self) {
        self.trace(ModelOp::Discard);
        self.cycles_acc.discard_open();
    }

    /// Q_av known (from the balance or given), m³/s, with its standard error.
    pub fn set_q_av(&mut self, q_av_m3_s: f64, stderr_m3_s: Option<f64>) -> Result<(), CoreError> {
        self.calib.set_q_av_m3_s(q_av_m3_s)?;
        self.q_av_stderr_m3_s = stderr_m3_s;
        Ok(())
    }

    /// A balance reading at run time `t_s` (mass in kg, `stable` as the balance marked it):
    /// refits Q_av over the steady part.
    ///
    /// Left out of the fit (the reading stays in the recording): readings the balance
    /// marked unstable, and readings taken while the pump does not run its table — while
    /// the link is down, and in the warm-up period after a restart. Each gap starts a new
    /// segment of the fit ([`QavEstimator::new_segment`]: one slope, an intercept per
    /// segment), since the pump may run on for part of a gap (until the unit's watchdog
    /// vents) and the mass steps by an unknown amount.
    pub fn on_balance(&mut self, t_s: f64, mass_kg: f64, stable: bool) -> Result<(), CoreError> {
        // Not while the lines are vented for a zero reading between segments.
        let pumping_t_s = (self.gaps.pumping_at(t_s) && !self.plan.rezeroing())
            .then(|| self.gaps.pumping_time_s(t_s));
        let Some(b) = self.balance.as_mut() else {
            return Ok(());
        };
        if let Some(e) = b.offer(pumping_t_s, mass_kg, stable) {
            self.set_q_av(e.q_av_m3_s, Some(e.q_av_stderr_m3_s))?;
        }
        Ok(())
    }

    /// The resolution the signal chain reads counts with, bits.
    pub fn adc_bits(&self) -> u32 {
        self.cfg.chain.adc.bits
    }

    /// A balance task reported a problem: kept (the first one) for the summary's
    /// `q_av_note` if Q_av stays unknown.
    pub fn note_balance_problem(&mut self, text: &str) {
        if let Some(b) = self.balance.as_mut() {
            b.note_problem(text);
        }
    }

    /// Why Q_av is unknown (None when it is known or given).
    fn q_av_note(&self) -> Option<String> {
        if self.calib.q_av_m3_s().is_some() || self.samples == 0 {
            return None;
        }
        let QavMode::Balance { steady_from_s, .. } = self.cfg.q_av else {
            return None;
        };
        self.balance.as_ref().map(|b| b.unknown_note(steady_from_s))
    }

    /// Handles one message from the unit.
    pub fn on_unit_msg(
        &mut self,
        msg: &UnitMsg,
        sink: &mut impl EventSink,
    ) -> Result<(), CoreError> {
        match msg {
            UnitMsg::StepEvent {
                step_index,
                cycle_index,
                t_edge_us,
                lines,
            } => self.on_step(*step_index, *cycle_index, t_edge_us.0, *lines, sink),
            UnitMsg::SampleBatch(b) => self.on_batch(b, sink),
            UnitMsg::Status {
                t_unit_us,
                state,
                heartbeat_counter,
                queued_commands,
            } => {
                let at = self.at_unit(t_unit_us.0);
                let status = UnitStatus::new(
                    f64::NAN,
                    t_unit_us.0,
                    *state,
                    *heartbeat_counter,
                    *queued_commands,
                );
                sink.emit(at, RunEvent::Status(status));
                Ok(())
            }
            UnitMsg::Fault {
                t_unit_us,
                code,
                detail,
            } => {
                let at = self.at_unit(t_unit_us.0);
                let fault = UnitFault::new(f64::NAN, t_unit_us.0, *code, *detail);
                sink.emit(at, RunEvent::Fault(fault));
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// The run time of unit time `t_unit_us` where the core knows it: before the origin the
    /// unit time itself (the event bus maps it once the origin is known), while the link
    /// is down the last sample's time (the unit's clock may have restarted).
    pub fn at_unit(&self, t_unit_us: u64) -> At {
        if self.time.origin_us().is_none() {
            At::Unit(t_unit_us)
        } else if self.gaps.link_down() {
            At::Run(self.last_sample_s)
        } else {
            At::Run(self.t_s(t_unit_us))
        }
    }

    /// Whether the run's origin is known.
    pub fn has_origin(&self) -> bool {
        self.time.origin_us().is_some()
    }

    /// A step event from the unit: the edge's unit time `t_edge_us`. Step events re-anchor
    /// the schedule (edge k of the table at t0 + k/f); an edge whose event was lost is
    /// applied from the schedule once it is two sample periods overdue (counted).
    pub fn on_step(
        &mut self,
        step_index: u8,
        cycle_index: u32,
        t_edge_us: u64,
        lines: LineStates,
        sink: &mut impl EventSink,
    ) -> Result<(), CoreError> {
        let n_steps = self.cfg.drive.sequence.len();
        let vented = [lines.v1, lines.c, lines.v2]
            .iter()
            .all(|l| *l == LineState::Vented);
        if !self.running {
            if usize::from(step_index) < n_steps && vented {
                // An edge of the zero phase (vented table before the run): recorded only.
                sink.emit(
                    At::Unit(t_edge_us),
                    RunEvent::Step(UnitStep {
                        t_s: f64::NAN,
                        t_unit_us: t_edge_us,
                        step_index,
                        cycle_index,
                        lines: lines.into(),
                    }),
                );
                return Ok(());
            }
            self.running = true;
            self.finish_zero(sink);
        }
        let n_table = self.cfg.drive.sequence.len();
        let mut resumed = false;
        if self.gaps.link_down() {
            if usize::from(step_index) < n_table {
                // A table edge before the restart edge: recorded only.
                let t = self.last_sample_s;
                sink.emit(
                    At::Run(t),
                    RunEvent::Step(UnitStep {
                        t_s: t,
                        t_unit_us: t_edge_us,
                        step_index,
                        cycle_index,
                        lines: lines.into(),
                    }),
                );
                return Ok(());
            }
            self.resume(t_edge_us, sink);
            resumed = true;
        }
        if self.time.origin_us().is_none() {
            self.set_origin(t_edge_us);
            sink.origin(t_edge_us);
        }
        let t = self.t_s(t_edge_us);
        if vented && usize::from(step_index) < n_table && !resumed {
            // An edge of the all-vented table during the run (a table's own rows are never
            // all vented): a zero reading between a plan's segments. Recorded; its samples
            // go to a zero window, applied at the next segment's warm-up edge.
            sink.emit(
                At::Run(t),
                RunEvent::Step(UnitStep {
                    t_s: t,
                    t_unit_us: t_edge_us,
                    step_index,
                    cycle_index,
                    lines: lines.into(),
                }),
            );
            if !self.plan.rezeroing() {
                self.discard_open_cycle();
                self.cycle_open = None;
                self.plan.start_rezero(
                    t,
                    ZeroReading::new(
                        ChannelLayout::from_mask_bits(self.cfg.channel_mask)?,
                        &self.cfg.chain.adc,
                    ),
                );
            }
            return Ok(());
        }
        let ahead_s = t - self.model_volume_t1_s;
        // A table edge may lead the data (the last sample, or the warm-up / restart edge)
        // by one period and a few batches, no more: the model never runs ahead of the data.
        let n_f = self.cfg.drive.sequence.len() as f64 / self.cfg.drive.freq_hz;
        let lead_s = t - self.last_sample_s.max(self.anchor_s);
        let max_lead_s = n_f
            + 1.0 / self.cfg.drive.freq_hz
            + (MAX_JUMP_BATCHES * self.batches.last_batch_len_us()) as f64 * 1e-6;
        if usize::from(step_index) < self.cfg.drive.sequence.len() && lead_s > max_lead_s {
            self.refuse(
                format!(
                    "/unit/step cycle {cycle_index} step {step_index} at unit time {t_edge_us} µs refused: {lead_s:.3} s ahead of the data, more than {max_lead_s:.3} s"
                ),
                sink,
            );
            return Ok(());
        }
        if ahead_s.is_nan() || ahead_s > self.max_advance_s() {
            self.refuse(
                format!(
                    "/unit/step cycle {cycle_index} step {step_index} at unit time {t_edge_us} µs refused: {ahead_s:.3} s past the model, more than {MAX_MODEL_ADVANCE_STEPS} model steps"
                ),
                sink,
            );
            return Ok(());
        }
        sink.emit(
            At::Run(t),
            RunEvent::Step(UnitStep {
                t_s: t,
                t_unit_us: t_edge_us,
                step_index,
                cycle_index,
                lines: lines.into(),
            }),
        );
        if usize::from(step_index) >= self.cfg.drive.sequence.len() {
            // A commanded edge of a plan: the first segment's start, or (not a restart
            // after a gap) the next segment's.
            // (Not the vent at the end: every line vented.)
            match self.plan.at_commanded_edge(resumed, vented) {
                Some(SegmentEdge::First) => self.open_segment(0, t, sink)?,
                Some(SegmentEdge::Next(index)) => {
                    // It ran to its end: the sequencer moved on.
                    self.close_segment(false, sink);
                    self.finish_rezero(index, t, sink);
                    self.open_segment(index, t, sink)?;
                }
                None => {}
            }
        }
        let n = self.cfg.drive.sequence.len() as u64;
        let step_s = 1.0 / self.cfg.drive.freq_hz;
        if usize::from(step_index) >= self.cfg.drive.sequence.len() {
            self.anchor_s = self.anchor_s.max(t);
            // A commanded edge (the warm-up): the table starts one period later.
            self.schedule.warm_up(t, n, step_s);
            self.apply_edge(t, [lines.v1, lines.c, lines.v2], None, sink)?;
            return Ok(());
        }
        let k = self.schedule.edge_index(cycle_index, step_index, n);
        self.schedule.anchor(k, t, step_s);
        if k < self.schedule.next_edge() {
            return Ok(()); // already applied from the schedule
        }
        // Edges to fill: at most those its time allows (f per second since the model's
        // time) and two cycles; a cycle counter that jumps further restarts the numbering.
        let max_fill = (ahead_s.max(0.0) * self.cfg.drive.freq_hz).ceil() as u64 + 2 * n;
        let next = self.schedule.next_edge();
        if k - next > max_fill {
            self.refuse(
                format!(
                    "/unit/step cycle {cycle_index} step {step_index} at unit time {t_edge_us} µs: {} edges after the last one, more than its time allows ({max_fill}); the open cycle is abandoned and the numbering taken from it",
                    k - next
                ),
                sink,
            );
            self.calib.abandon_open();
            self.cycle_open = None;
            self.discard_open_cycle();
            self.schedule.jump_to(k);
        }
        self.fill_lost_edges(k, sink)?;
        self.apply_edge(
            t,
            [lines.v1, lines.c, lines.v2],
            Some((
                step_index,
                self.schedule.cycle_base().saturating_add(cycle_index),
            )),
            sink,
        )?;
        self.schedule.applied(k, false);
        Ok(())
    }

    /// Applies the scheduled edges before edge `k` whose events never came.
    fn fill_lost_edges(&mut self, k: u64, sink: &mut impl EventSink) -> Result<(), CoreError> {
        let n = self.cfg.drive.sequence.len() as u64;
        let step_s = 1.0 / self.cfg.drive.freq_hz;
        while self.schedule.next_edge() < k {
            let j = self.schedule.next_edge();
            let Some(t) = self.schedule.edge_time_s(j, step_s) else {
                return Ok(());
            };
            let st = self.cfg.drive.sequence.states(j as usize);
            let ls = |b: bool| if b { LineState::High } else { LineState::Low };
            self.apply_edge(
                t,
                [ls(st[0]), ls(st[1]), ls(st[2])],
                Some(((j % n) as u8, (j / n) as u32)),
                sink,
            )?;
            self.schedule.applied(j, true);
        }
        Ok(())
    }

    /// Commands the model's lines at run time `t` and, at a table step 0, starts a cycle.
    fn apply_edge(
        &mut self,
        t: f64,
        states: [LineState; 3],
        table: Option<(u8, u32)>,
        sink: &mut impl EventSink,
    ) -> Result<(), CoreError> {
        if t < self.model_volume_t1_s - 1e-9 {
            self.late_step_events += 1;
        }
        let t = t.max(self.model_volume_t1_s);
        self.advance_model(t)?;
        self.account_model_volume();
        let mut cmd = self.model.commanded();
        for (c, s) in cmd.iter_mut().zip(states) {
            if let Some(h) = high(s) {
                *c = h;
            }
        }
        self.model.command(cmd);
        self.trace(ModelOp::Command(cmd));
        self.current_states = cmd;
        if let Some((0, cycle_index)) = table {
            if let Some(open) = self.cycle_open {
                self.cycles += 1;
                // A cycle with lost samples (a whole cycle of lost output has none) is left
                // out of every average, as the calibration leaves it out of the scale.
                if open >= self.steady_from_cycle && self.cycles_acc.is_whole(self.lost_samples) {
                    self.cycles_acc.commit(t);
                    self.plan.count_cycle();
                    self.trim(t, sink);
                    self.trace(ModelOp::Commit);
                    self.emit_cycle_qav(open, t, sink);
                }
            }
            self.discard_open_cycle();
            self.cycles_acc.start(t, self.lost_samples);
            self.cycle_open = Some(cycle_index);
            self.calib.cycle_start(cycle_index, t)?;
        }
        Ok(())
    }

    /// `/cycle/qav` for the steady cycle `cycle_index` that ends at run time `t_end_s`
    /// (called at its close, before its sums are cleared): Q_av measured over the cycle
    /// (the calibrated Q(t)'s mean ÷ the mean factor, as the summary's; omitted unless
    /// every sample of the cycle is calibrated), the balance's so far, the model's and the
    /// residual. A cycle without samples is not written; a cycle cut by a gap never closes.
    fn emit_cycle_qav(&self, cycle_index: u32, t_end_s: f64, sink: &mut impl EventSink) {
        let open = self.cycles_acc.open();
        let n = open.dp_count;
        let duration_s = t_end_s - self.cycles_acc.open_t_s();
        if n == 0 || duration_s.is_nan() || duration_s <= 0.0 {
            return;
        }
        let k = self.cfg.calibrator.mean_factor;
        let measured = (open.q_count == n)
            .then(|| open.q_sum_m3_s / n as f64 / k / M3_PER_UL)
            .filter(|q| q.is_finite());
        let model = open.model_volume_m3 / duration_s / M3_PER_UL;
        sink.emit(
            At::Run(t_end_s),
            RunEvent::CycleQav(crate::topics::CycleQav {
                t_s: t_end_s,
                cycle_index,
                t_start_s: self.cycles_acc.open_t_s(),
                t_end_s,
                samples: n,
                q_av_measured_ul_s: measured,
                q_av_balance_ul_s: self.calib.q_av_m3_s().map(|q| q / M3_PER_UL),
                q_av_model_ul_s: model,
                residual_ul_s: measured.map(|m| m - model),
            }),
        );
    }

    /// Applies the zero reading taken before the run, if there is one, and says so on
    /// `/log` at once (run time 0, the run's first edge): before the run's own lines.
    fn finish_zero(&mut self, sink: &mut impl EventSink) {
        if self.zero.samples() == 0 {
            return;
        }
        let outcome = apply_zero(
            &mut self.chain,
            &self.zero,
            "zero reading",
            "datasheet offsets kept",
            0.0,
            sink,
        );
        self.zero_outcome = Some(outcome);
    }

    /// Applies the zero reading taken between segments (if one was) before segment
    /// `index` starts at run time `t_s`, and says so on `/log`.
    fn finish_rezero(&mut self, index: usize, t_s: f64, sink: &mut impl EventSink) {
        let Some(rezero) = self.plan.take_rezero() else {
            return;
        };
        apply_zero(
            &mut self.chain,
            rezero.zero(),
            &format!("zero reading before plan segment {index}"),
            "the offsets before it kept",
            t_s,
            sink,
        );
    }

    /// What the zero reading did (None: no zero phase).
    pub fn zero_outcome(&self) -> Option<&str> {
        self.zero_outcome.as_deref()
    }

    /// Adds the model's routed outlet volume since the last call (routing constant in between).
    fn account_model_volume(&mut self) {
        let v = self.model.volumes_m3();
        let steady = self.cycle_open.is_some_and(|c| c >= self.steady_from_cycle);
        let mut counted = [false; 3];
        if steady {
            let r = routes(self.current_states);
            for m in 0..3 {
                if r[m] == pumpbench_model::sequence::Route::Outlet {
                    counted[m] = true;
                    self.cycles_acc
                        .add_model_volume(v[m] - self.last_model_volumes[m]);
                }
            }
        }
        self.trace(ModelOp::Account(counted));
        self.model_volume_t1_s = self.model.membranes()[0].time_s();
        self.last_model_volumes = v;
    }

    /// A batch of samples.
    pub fn on_batch(
        &mut self,
        b: &SampleBatch,
        sink: &mut impl EventSink,
    ) -> Result<(), CoreError> {
        let mut raw = RawBatch::from(b);
        if self.gaps.link_down() {
            // Between a loss and the restart edge: the unit's clock may have restarted.
            raw.t_s = self.last_sample_s;
            sink.emit(At::Run(self.last_sample_s), RunEvent::RawBatch(raw));
            return Ok(());
        }
        if !self.running {
            // The zero phase: lines vented, pump at rest.
            sink.emit(At::Unit(b.t_first_us.0), RunEvent::RawBatch(raw));
            for counts in b.samples() {
                self.zero.push(counts)?;
            }
            return Ok(());
        }
        let n_samples = b.samples_per_channel() as u64;
        if let Some(why) = self.refuse_batch(b) {
            raw.t_s = self.last_sample_s;
            sink.emit(At::Run(self.last_sample_s), RunEvent::RawBatch(raw));
            self.lost_samples = self.lost_samples.saturating_add(n_samples);
            self.refuse(
                format!(
                    "/unit/raw_batch sequence {} at unit time {} µs refused: {why}",
                    b.sequence, b.t_first_us.0
                ),
                sink,
            );
            return Ok(());
        }
        if let Some(rezero) = self.plan.rezero_mut() {
            // A zero reading between segments: its samples after the settle time.
            let t_first = self.time.run_time_s(b.t_first_us.0);
            raw.t_s = t_first;
            sink.emit(At::Run(t_first), RunEvent::RawBatch(raw));
            for (i, counts) in b.samples().enumerate() {
                let t_unit = b.t_first_us.0 + i as u64 * u64::from(b.sample_period_us);
                rezero.push(self.time.run_time_s(t_unit), counts)?;
            }
            return Ok(());
        }
        if n_samples > 0 {
            if let Some(bridge_s) = self.jump_of(b) {
                self.time_jump(b, bridge_s, sink);
            }
        }
        if let Some(next) = self.next_sequence {
            let gap = b.sequence.wrapping_sub(next);
            if gap != 0 && gap < u32::MAX / 2 {
                let per = (b.counts.as_slice().len() / usize::from(b.channel_count.max(1))) as u64;
                self.lost_samples = self
                    .lost_samples
                    .saturating_add(u64::from(gap).saturating_mul(per));
            }
        }
        self.batches
            .record(b.t_first_us.0, n_samples, u64::from(b.sample_period_us));
        self.next_sequence = Some(b.sequence.wrapping_add(1));
        let t_first = self.t_s(b.t_first_us.0);
        raw.t_s = t_first;
        sink.emit(At::Run(t_first), RunEvent::RawBatch(raw));
        let adc = self.cfg.chain.adc;
        let cc = usize::from(b.channel_count);
        let steady_from = self.steady_from_cycle;
        let chain = self.chain.clone(); // no heap: lets the loop update the core
        for (i, item) in chain.convert_batch(b).enumerate() {
            let (t_unit, p) = item?;
            let t = self.t_s(t_unit.0);
            // Edges whose event is two sample periods overdue come from the schedule: every
            // one of them, at its own time, before the model is stepped to this sample (a
            // stretch of lost output must not leave the model in one state throughout).
            let dt = f64::from(b.sample_period_us) * 1e-6;
            let step_s = 1.0 / self.cfg.drive.freq_hz;
            if let Some(k) = self.schedule.overdue_until(t, dt, step_s) {
                self.fill_lost_edges(k, sink)?;
            }
            self.samples += 1;
            self.first_sample_s.get_or_insert(t);
            self.last_sample_s = t;
            let c = self.calib.push(t, p.dp_pa)?;
            if t >= self.model_volume_t1_s {
                self.advance_model(t)?;
            }
            let ms = self.model.sample();
            let steady = self.cycle_open.is_some_and(|c| c >= steady_from);
            if steady {
                self.cycles_acc.add_dp(p.dp_pa);
            }
            let mut compared = None;
            if let (Some(q), true) = (c.q_m3_s, steady) {
                self.cycles_acc.add_q(q);
                let q_ul_s = q / M3_PER_UL;
                compared = Some(q_ul_s);
                self.rms.push(q_ul_s, ms.q_out_m3_s / M3_PER_UL);
            }
            self.decimate_phase += 1;
            let record = self.decimate_phase >= self.cfg.decimate.max(1);
            if let Some(tr) = self.trace.as_mut() {
                if record || compared.is_some() {
                    let r = routes(self.model.commanded());
                    tr.push_sample(
                        r.map(|x| x == pumpbench_model::sequence::Route::Outlet),
                        compared,
                        record.then(|| QMeasured {
                            t_s: t,
                            q_ul_s: c.q_m3_s.map(|q| q / M3_PER_UL),
                            calibrated: c.q_m3_s.is_some(),
                        }),
                    );
                }
            }
            if record {
                self.decimate_phase = 0;
                let n = At::Run(t);
                let counts = &b.counts.as_slice()[i * cc..(i + 1) * cc];
                sink.emit(
                    n,
                    RunEvent::Volts(SignalVolts {
                        t_s: t,
                        volts: counts.iter().map(|&k| adc.volts_from_counts(k)).collect(),
                    }),
                );
                sink.emit(
                    n,
                    RunEvent::DeltaP(DeltaP {
                        t_s: t,
                        p_a_pa: p.p_a_pa,
                        p_b_pa: p.p_b_pa,
                        delta_p_pa: p.dp_pa,
                    }),
                );
                sink.emit(
                    n,
                    RunEvent::QMeasured(QMeasured {
                        t_s: t,
                        q_ul_s: c.q_m3_s.map(|q| q / M3_PER_UL),
                        calibrated: c.q_m3_s.is_some(),
                    }),
                );
                let m = &ms.membranes;
                sink.emit(
                    n,
                    RunEvent::ModelQ(ModelQ {
                        t_s: t,
                        q_out_ul_s: ms.q_out_m3_s / M3_PER_UL,
                        q_in_ul_s: ms.q_in_m3_s / M3_PER_UL,
                        q_v1_ul_s: m[0].q_m3_s / M3_PER_UL,
                        q_c_ul_s: m[1].q_m3_s / M3_PER_UL,
                        q_v2_ul_s: m[2].q_m3_s / M3_PER_UL,
                    }),
                );
                let measured = match p.line_pa {
                    [Some(a), Some(b), Some(c)] => Some([a / 1e3, b / 1e3, c / 1e3]),
                    _ => None,
                };
                sink.emit(
                    n,
                    RunEvent::Lines(LinePressures {
                        t_s: t,
                        measured_kpa: measured,
                        model_kpa: [
                            m[0].line_pressure_pa / 1e3,
                            m[1].line_pressure_pa / 1e3,
                            m[2].line_pressure_pa / 1e3,
                        ],
                    }),
                );
            }
        }
        Ok(())
    }

    /// Samples received so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Samples lost to sequence gaps.
    pub fn lost_samples(&self) -> u64 {
        self.lost_samples
    }

    /// Whole cycles completed.
    pub fn cycles(&self) -> u64 {
        self.cycles
    }

    /// Edges applied from the schedule because their step event was lost.
    pub fn inferred_edges(&self) -> u64 {
        self.schedule.inferred_edges()
    }

    /// Step events that arrived after samples past their edge.
    pub fn late_step_events(&self) -> u64 {
        self.late_step_events
    }

    /// Emits `/run/summary` at the run time of the last sample, with `outcome`; returns the
    /// summary it was made from.
    /// A plan's open segment is closed first (its `/plan/result`).
    /// Its `segments` then has a row for every planned segment, those that did not start
    /// with the status `not_started` (no times, no Q_av).
    pub fn emit_summary(&mut self, outcome: &str, sink: &mut impl EventSink) -> Summary {
        if self.plan.is_open() {
            self.close_segment(true, sink);
        }
        let mut summary = self.summary();
        self.plan.add_not_started(&mut summary.segments);
        let t_end = self.run_time_s();
        sink.emit(
            At::Run(t_end),
            RunEvent::Summary(crate::topics::RunSummary {
                t_s: t_end,
                duration_s: summary.duration_s,
                cycles_completed: summary.cycles,
                outcome: outcome.to_string(),
                q_av_measured_ul_s: summary.q_av_measured_ul_s,
                q_av_model_ul_s: summary.q_av_model_ul_s,
            }),
        );
        summary
    }

    /// The summary so far (the caller fills `output`, `crc_errors` and recorder drops). A
    /// plan's open segment is its last row of `segments`, as it stands.
    pub fn summary(&self) -> Summary {
        let mut s = self.run_summary();
        let open = self
            .plan
            .result(None, self.last_sample_s, &segment_figures(&s));
        s.segments.extend(open);
        s
    }

    /// The summary without the open segment's row.
    fn run_summary(&self) -> Summary {
        let k = self.cfg.calibrator.mean_factor;
        let committed = self.cycles_acc.committed();
        Summary {
            output: String::new(),
            duration_s: self
                .first_sample_s
                .map_or(0.0, |t0| self.last_sample_s - t0),
            cycles: self.cycles,
            samples: self.samples,
            dropped: self.lost_samples,
            crc_errors: 0,
            q_av_balance_ul_s: self.calib.q_av_m3_s().map(|q| q / M3_PER_UL),
            q_av_balance_stderr_ul_s: self.q_av_stderr_m3_s.map(|q| q / M3_PER_UL),
            q_av_measured_ul_s: match (self.calib.scale_m3_s_per_pa(), committed.dp_count) {
                (Some(scale), n) if n > 0 => {
                    Some(scale * committed.dp_sum_pa / n as f64 / k / M3_PER_UL)
                }
                _ => None,
            },
            q_av_model_ul_s: committed.model_q_m3_s().map(|q| q / M3_PER_UL),
            q_rms_diff_ul_s: self.rms.rms(),
            gaps: self.gaps.count(),
            gap_s: self.gaps.total_s(),
            q_av_note: self.q_av_note(),
            q_av_source: Some(
                match self.cfg.q_av {
                    QavMode::Balance { .. } => "balance",
                    QavMode::Given { .. } => "given",
                }
                .to_string(),
            ),
            segments: self.plan.results().to_vec(),
            segments_planned: self.plan.planned(),
            setpoint_settled_s: self.plan.settled().map(|(t, _)| t),
            setpoint_settled_cycles: self.plan.settled().map(|(_, c)| c),
            setpoint_error_fraction: self.plan.error_fraction(),
        }
    }

    /// The plan's segment `index` starts at its warm-up edge at run time `t_s`: its drive,
    /// and a fresh calibration, balance fit, schedule, live model (at rest, its lines at
    /// 0 Pa, as the unit re-pressurises them for a new p0) and averages. The zero reading,
    /// the time base, the counters and the gaps carry on. Written on `/plan/segment`.
    fn open_segment(
        &mut self,
        index: usize,
        t_s: f64,
        sink: &mut impl EventSink,
    ) -> Result<(), CoreError> {
        let Some(seg) = self.plan.get(index).cloned() else {
            return Ok(());
        };
        self.cfg.drive = seg.drive.clone();
        let mut cs = self.cfg.calibrator;
        cs.cycle_period_s = seg.cycle_s();
        cs.first_steady_cycle = seg.settle_cycles;
        self.calib = Calibrator::new(cs)?;
        self.q_av_stderr_m3_s = None;
        if let QavMode::Given { q_av_m3_s } = self.cfg.q_av {
            self.set_q_av(q_av_m3_s, None)?;
        }
        self.model = PumpModel::new(
            &self.cfg.pump,
            &self.cfg.options,
            seg.drive.p0_pa,
            self.cfg.model_step_s,
        )?;
        self.model.start_at(t_s);
        self.trace(ModelOp::Restart {
            p0_pa: seg.drive.p0_pa,
            t_s,
        });
        self.last_model_volumes = self.model.volumes_m3();
        self.model_volume_t1_s = t_s;
        self.current_states = [false; 3];
        self.schedule = Schedule::default();
        self.discard_open_cycle();
        let committed_s = self.cycles_acc.committed().duration_s;
        self.cycles_acc = CycleAccumulator::default();
        self.rms = RmsDiff::default();
        self.cycle_open = None;
        self.steady_from_cycle = seg.settle_cycles;
        self.batches.forget_last();
        self.next_sequence = None;
        self.gaps.pumping_from(t_s + seg.cycle_s());
        if let QavMode::Balance {
            water_density_kg_m3,
            ..
        } = self.cfg.q_av
        {
            let steady_from_s = self.gaps.pumping_time_s(seg.steady_from_s(t_s));
            if let Some(b) = self.balance.as_mut() {
                b.restart(QavSettings {
                    water_density_kg_m3,
                    steady_from_s,
                    include_unstable: false,
                });
            }
        }
        if let Some(event) = self.plan.open(index, t_s, committed_s) {
            sink.emit(At::Run(t_s), RunEvent::PlanSegment(event));
        }
        Ok(())
    }

    /// The open segment ends (at the last sample): its results on `/plan/result`, kept for
    /// the summary's `segments`. `at_run_end`: the run ends with it (else the next segment
    /// starts, so it ran its length); its status then follows from what it ran, not from
    /// why the run ended, so that `replay` gives the same.
    fn close_segment(&mut self, at_run_end: bool, sink: &mut impl EventSink) {
        let figures = segment_figures(&self.run_summary());
        if let Some(r) = self.plan.close(at_run_end, self.last_sample_s, &figures) {
            sink.emit(At::Run(r.t_s), RunEvent::PlanResult(r));
        }
    }

    /// The setpoint's trim at run time `t_s`, when the open segment (the last one) has run
    /// its cycles: the next segment's f from the balance's Q_av over this one's steady part
    /// (`/setpoint`), added to the plan if it can end by the run's end.
    fn trim(&mut self, t_s: f64, sink: &mut impl EventSink) {
        let q = self
            .calib
            .q_av_m3_s()
            .filter(|_| self.q_av_stderr_m3_s.is_some());
        if let Some(state) = self.plan.trim(t_s, q, self.q_av_stderr_m3_s, self.cycles) {
            sink.emit(At::Run(t_s), RunEvent::Setpoint(state));
        }
    }

    /// A trim segment the core added, for the sequencer (once).
    pub fn take_new_segment(&mut self) -> Option<SegmentConfig> {
        self.plan.take_new_segment()
    }

    /// The plan's segments as they stand: the configured ones and a setpoint's trim
    /// segments added so far.
    pub fn segments(&self) -> &[SegmentConfig] {
        self.plan.segments()
    }

    /// The sensor chain's settings now (its offsets after the last zero reading).
    pub fn sensor_chain(&self) -> &SensorChainSettings {
        self.chain.settings()
    }

    /// The plan's segment that runs, as (index, segments in the plan).
    pub fn plan_segment(&self) -> Option<(usize, usize)> {
        self.plan.running()
    }
}

/// Applies the zero reading `zero` to `chain` and says so on `/log` at run time `t_s`:
/// `label` names the reading, `kept` what stays if it is refused. Returns the outcome.
fn apply_zero(
    chain: &mut SensorChain,
    zero: &ZeroReading,
    label: &str,
    kept: &str,
    t_s: f64,
    sink: &mut impl EventSink,
) -> String {
    let n = zero.samples();
    let (level, outcome) = match chain.apply_zero(zero, &ZeroSettings::default()) {
        Ok(()) => (
            crate::events::LogLevel::Info,
            format!("applied from {n} samples with the lines vented"),
        ),
        Err(e) => (
            crate::events::LogLevel::Warning,
            format!("refused ({e}); {kept}"),
        ),
    };
    sink.emit(
        At::Run(t_s),
        RunEvent::Log(crate::events::LogLine {
            t_s,
            level,
            message: format!("{label}: {outcome}"),
            name: CORE_LOG_NAME.into(),
        }),
    );
    outcome
}

/// The Q_av figures of `s` for a plan segment's result.
fn segment_figures(s: &Summary) -> SegmentFigures {
    SegmentFigures {
        q_av_balance_ul_s: s.q_av_balance_ul_s,
        q_av_balance_stderr_ul_s: s.q_av_balance_stderr_ul_s,
        q_av_measured_ul_s: s.q_av_measured_ul_s,
        q_av_model_ul_s: s.q_av_model_ul_s,
        q_rms_diff_ul_s: s.q_rms_diff_ul_s,
    }
}

/// A core that could not start or process.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CoreError {
    /// Signal chain or calibration.
    #[error(transparent)]
    Signal(#[from] SignalError),
    /// Model parameters.
    #[error(transparent)]
    Param(#[from] pumpbench_model::pump::ParamError),
    /// A configuration value beyond what the core takes (its memory and work budget).
    #[error("{field} = {value} is out of range; allowed {allowed}")]
    Limit {
        /// The field, as in the recording's `run_config.core_config`.
        field: &'static str,
        /// Its value.
        value: String,
        /// The allowed range.
        allowed: String,
    },
    /// An input the core could not process, named.
    #[error("{input}: {source}")]
    At {
        /// Which input (topic, sequence or index, unit time).
        input: String,
        /// Why.
        source: Box<CoreError>,
    },
}

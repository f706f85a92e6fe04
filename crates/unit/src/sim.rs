//! [`SimUnit`]: the sans-IO state machine of the simulated control unit.

use firmware_protocol::{
    Capabilities, CommandKind, ConfigError, FaultCode, FirmwareVersion, HostMsg, LineState,
    LineStates, NackReason, RunState, SampleBatch, SampleCounts, StartTime, UnitConfig, UnitMicros,
    UnitMsg, MAX_CHANNELS, MAX_SEQUENCE_STEPS, PROTOCOL_VERSION,
};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

use crate::physics::Physics;
use crate::physics::PhysicsSample;
use crate::settings::Deviation;
use crate::settings::Faults;
use crate::settings::SensorSettings;
use crate::settings::UnitSettings;
use pumpbench_bench::sensor::CHANNELS;
use pumpbench_bench::sensor::CH_LINES;
use pumpbench_bench::sensor::CH_SENSOR_A;
use pumpbench_bench::sensor::CH_SENSOR_B;
use pumpbench_model::pump::ParamError;

/// `StepEvent::step_index` of edges that come from ScheduleLines, SetLinesNow or a vent
/// (spec: 255, with `cycle_index` 0).
pub const EDGE_STEP_INDEX_COMMAND: u8 = 255;

/// Minimum time between two `Fault{FrameError}` reports, µs (spec: at most ~10/s).
pub const FRAME_ERROR_REPORT_INTERVAL_US: u64 = 100_000;

/// Why a [`SimUnit`] could not be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum UnitError {
    /// The pump or model options are invalid.
    #[error("invalid pump model: {0}")]
    Model(#[from] ParamError),
    /// A unit setting is out of range or inconsistent with another.
    #[error("invalid unit setting {field}: {reason}")]
    Settings {
        /// The setting.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

fn bad(field: &'static str, reason: impl Into<String>) -> UnitError {
    UnitError::Settings {
        field,
        reason: reason.into(),
    }
}

/// An accepted configuration and what the unit derived from it.
#[derive(Debug, Clone)]
struct Active {
    config: UnitConfig,
    /// Actual ADC period (rounded from the rate), µs.
    sample_period_us: u32,
    /// Enabled channels, ascending.
    channels: Vec<usize>,
    /// Per line: counts above `hi` or below `lo` on its line channel trip the limit.
    limit_counts: [(u16, u16); 3],
}

/// A sequence run: from Start (Armed) to Stop or a vent.
#[derive(Debug, Clone)]
struct Run {
    start: StartTime,
    t0: u64,
    /// Index (since t0, over all cycles) of the next sequence edge.
    next_edge: u64,
    /// Index (since t0) of the next sample.
    next_sample: u64,
    batch_sequence: u32,
    batch: SampleCounts,
    batch_first: UnitMicros,
}

/// What happens next, in priority order at equal times.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    Watchdog,
    SequenceEdge,
    ScheduledEdge,
    Sample,
}

/// The simulated control unit, sans IO.
///
/// Drive it with [`SimUnit::on_message`] for every decoded host message and
/// [`SimUnit::advance`] to let time pass; both take the current unit time and append what
/// the unit sends to `out`. Times must not go backwards (an earlier time is treated as the
/// latest one seen). No input makes it panic.
///
/// Behaviour follows `firmware-protocol/README.md`. Where the spec is silent:
/// - Edges (sequence and scheduled) are applied at exactly their due time (plus
///   [`Faults::edge_delay_us`]); a sequence edge and a scheduled edge due at the same time
///   are applied sequence first, so the host's scheduled command wins.
/// - Every change of the valve outputs is reported by a StepEvent, including the vents
///   (Vent, watchdog, over-pressure; `step_index` 255) when a line was not vented yet.
///   Answers come before the StepEvent their command causes.
/// - Sampling starts at the start time t₀ (sample 0 at t₀) and stops with the run; the
///   partial batch at Stop or a vent is sent (it holds fewer samples). The sample period
///   is `round(1e6 / sample_rate_hz)` µs.
/// - `Start` while Armed/Running with the same `StartTime` as the current run is
///   acknowledged and changes nothing (idempotent resend); a different one is `Busy`.
///   `Start{At(t)}` with `t ≤ now` is `ScheduleInPast`, as for ScheduleLines.
/// - Stop keeps the schedule queue; Configure keeps the lines and the queue. SetLinesNow
///   and ScheduleLines are accepted in `Vented` (the lines change) but only Configure or
///   Start leave the `Vented` state.
/// - The firmware refuses, beyond `UnitConfig::validate`: a negative p0, channels it does
///   not have, more steps than `max_sequence_steps` (all `InvalidConfig`), and
///   |p0| above [`UnitSettings::hardware_max_pa`] (`PressureLimit`).
/// - The watchdog fires when the silence lasts *longer* than the timeout (at
///   `last + timeout + 1 µs`), once; the next host message re-arms it.
/// - The over-pressure check compares each line channel's counts (while sampling, every
///   sample, noise and drift included) against the counts of ±`pressure_limit_pa`, so a
///   line sitting exactly at p0 = limit does not trip on quantisation alone.
/// - No unprompted Status: Status only answers Heartbeat (its counter is the echo).
/// - Frames the link dropped and unknown commands are reported when the next decoded
///   message arrives, before its answer ([`pumpbench_runtime::unit_task::run_unit`]).
///
/// [`Faults::deviations`] break these rules on purpose (for the conformance suite).
#[derive(Debug, Clone)]
pub struct SimUnit {
    capabilities: Capabilities,
    firmware_version: FirmwareVersion,
    sensors: SensorSettings,
    hardware_max_pa: i32,
    max_model_step_s: f64,
    faults: Faults,
    now: u64,
    state: RunState,
    active: Option<Active>,
    /// Commanded line outputs (what the firmware believes).
    lines: LineStates,
    /// Schedule queue, sorted by time.
    queue: Vec<(u64, LineStates)>,
    run: Option<Run>,
    /// Time the watchdog fires, if armed.
    watchdog_at: Option<u64>,
    physics: Physics,
    rng: Pcg64,
    noise: Option<Normal<f64>>,
    frame_errors_pending: u32,
    last_frame_error_report: Option<u64>,
}

fn emit(out: &mut impl Extend<UnitMsg>, msg: UnitMsg) {
    out.extend(std::iter::once(msg));
}

fn physical_bits(states: LineStates) -> [LineState; 3] {
    [states.v1, states.c, states.v2]
}

impl SimUnit {
    /// Builds a unit that has just booted (all lines vented, unconfigured) at
    /// `settings.boot_time`.
    pub fn new(settings: UnitSettings) -> Result<Self, UnitError> {
        let caps = settings.capabilities;
        let s = &settings.sensors;
        if !(1..=16).contains(&s.adc.bits) {
            return Err(bad("sensors.adc.bits", "must be 1 ..= 16"));
        }
        if u32::from(caps.adc_bits) != s.adc.bits {
            return Err(bad(
                "capabilities.adc_bits",
                format!(
                    "{} differs from the ADC's {} bits",
                    caps.adc_bits, s.adc.bits
                ),
            ));
        }
        if !(s.adc.vref_v.is_finite() && s.adc.vref_v > 0.0) {
            return Err(bad("sensors.adc.vref_v", "must be positive"));
        }
        match (caps.channel_count, caps.has_line_pressure_sensors) {
            (2, false) | (5, true) => {}
            _ => {
                return Err(bad(
                    "capabilities.channel_count",
                    "must be 2 without or 5 with line-pressure sensors",
                ))
            }
        }
        if caps.max_sample_rate_hz == 0 || caps.max_sample_rate_hz > 1_000_000 {
            return Err(bad(
                "capabilities.max_sample_rate_hz",
                "must be 1 ..= 1 000 000",
            ));
        }
        if caps.max_sequence_steps == 0 || usize::from(caps.max_sequence_steps) > MAX_SEQUENCE_STEPS
        {
            return Err(bad("capabilities.max_sequence_steps", "must be 1 ..= 16"));
        }
        if caps.schedule_queue_len == 0 {
            return Err(bad("capabilities.schedule_queue_len", "must be at least 1"));
        }
        if !(s.noise_v.is_finite() && s.noise_v >= 0.0) {
            return Err(bad("sensors.noise_v", "must be finite and ≥ 0"));
        }
        if !(s.r_sense_pa_s_per_m3.is_finite() && s.offset_pa.is_finite()) {
            return Err(bad("sensors", "r_sense and offset must be finite"));
        }
        for sensor in [s.sensor_a, s.sensor_b, s.line_sensor] {
            let ok = sensor.offset_v.is_finite()
                && sensor.span_v.is_finite()
                && sensor.span_v != 0.0
                && sensor.full_scale_pa.is_finite()
                && sensor.full_scale_pa != 0.0;
            if !ok {
                return Err(bad("sensors", "a sensor has a zero or non-finite span"));
            }
        }
        if settings.faults.drift_v_per_s.iter().any(|d| !d.is_finite()) {
            return Err(bad("faults.drift_v_per_s", "must be finite"));
        }
        if settings.hardware_max_pa <= 0 {
            return Err(bad("hardware_max_pa", "must be positive"));
        }
        if !(settings.max_model_step_s > 0.0 && settings.max_model_step_s <= 0.1) {
            return Err(bad("max_model_step_s", "must be in (0, 0.1] s"));
        }
        let noise = if s.noise_v > 0.0 {
            Some(Normal::new(0.0, s.noise_v).map_err(|e| bad("sensors.noise_v", e.to_string()))?)
        } else {
            None
        };
        let physics = Physics::new(
            &settings.pump,
            &settings.options,
            settings.boot_time,
            settings.max_model_step_s,
        )?;
        Ok(SimUnit {
            capabilities: caps,
            firmware_version: settings.firmware_version,
            sensors: settings.sensors,
            hardware_max_pa: settings.hardware_max_pa,
            max_model_step_s: settings.max_model_step_s,
            faults: settings.faults,
            now: settings.boot_time.0,
            state: RunState::Unconfigured,
            active: None,
            lines: LineStates::VENTED,
            queue: Vec::new(),
            run: None,
            watchdog_at: None,
            physics,
            rng: Pcg64::seed_from_u64(settings.seed),
            noise,
            frame_errors_pending: 0,
            last_frame_error_report: None,
        })
    }

    /// The latest unit time seen.
    pub fn now(&self) -> UnitMicros {
        UnitMicros(self.now)
    }

    /// The run state.
    pub fn state(&self) -> RunState {
        self.state
    }

    /// The commanded line outputs.
    pub fn lines(&self) -> LineStates {
        self.lines
    }

    /// The physical line states (differ from [`SimUnit::lines`] for a stuck valve).
    pub fn physical_lines(&self) -> [LineState; 3] {
        self.physics.states()
    }

    /// The accepted configuration, if any.
    pub fn config(&self) -> Option<&UnitConfig> {
        self.active.as_ref().map(|a| &a.config)
    }

    /// The actual sample period of the accepted configuration, µs.
    pub fn sample_period_us(&self) -> Option<u32> {
        self.active.as_ref().map(|a| a.sample_period_us)
    }

    /// The capabilities reported in HelloReply.
    pub fn capabilities(&self) -> Capabilities {
        self.capabilities
    }

    /// Entries in the schedule queue.
    pub fn queued_commands(&self) -> usize {
        self.queue.len()
    }

    /// The faults being injected.
    pub fn faults(&self) -> &Faults {
        &self.faults
    }

    /// Changes the faults from now on (non-finite drifts are replaced by 0).
    pub fn set_faults(&mut self, mut faults: Faults) {
        for d in &mut faults.drift_v_per_s {
            if !d.is_finite() {
                *d = 0.0;
            }
        }
        self.faults = faults;
    }

    /// The time the caller should advance the unit at least every so often, µs: one batch
    /// period, clamped to 1 … 10 ms (10 ms when not configured).
    pub fn tick_hint_us(&self) -> u64 {
        self.active
            .as_ref()
            .map(|a| u64::from(a.sample_period_us) * u64::from(a.config.samples_per_batch))
            .unwrap_or(10_000)
            .clamp(1_000, 10_000)
    }

    /// Unit time of the next edge (of the running table or a queued scheduled command), so
    /// that a driver can wake exactly then and report it without waiting for a tick.
    pub fn next_edge_due(&self) -> Option<UnitMicros> {
        let queued = self
            .queue
            .first()
            .map(|(t, _)| t.saturating_add(u64::from(self.faults.edge_delay_us)));
        [self.next_edge_time(), queued]
            .into_iter()
            .flatten()
            .min()
            .map(UnitMicros)
    }

    /// Lets time pass up to `now`: applies due edges, takes samples, sends full batches,
    /// runs the watchdog and the over-pressure check, reports pending frame errors.
    pub fn advance(&mut self, now: UnitMicros, out: &mut impl Extend<UnitMsg>) {
        let t_end = now.0.max(self.now);
        self.run_until(t_end, out);
        self.report_frame_errors(out);
    }

    /// Handles one decoded host message received at `now` (after advancing to `now`):
    /// exactly one answer, then what the command causes.
    pub fn on_message(&mut self, now: UnitMicros, msg: &HostMsg, out: &mut impl Extend<UnitMsg>) {
        self.advance(now, out);
        let now = self.now;
        self.rearm_watchdog();
        match msg {
            HostMsg::Hello { protocol_version } => {
                if *protocol_version == PROTOCOL_VERSION {
                    let reply_version = if self.faults.deviates(Deviation::WrongVersion) {
                        PROTOCOL_VERSION.wrapping_add(1)
                    } else {
                        PROTOCOL_VERSION
                    };
                    emit(
                        out,
                        UnitMsg::HelloReply {
                            protocol_version: reply_version,
                            firmware_version: self.firmware_version,
                            capabilities: self.capabilities,
                        },
                    );
                } else {
                    nack(out, CommandKind::Hello, NackReason::UnsupportedVersion);
                }
            }
            HostMsg::Configure(config) => match self.configure(config) {
                Ok(()) => ack(out, CommandKind::Configure),
                Err(NackReason::PressureLimit)
                    if self.faults.deviates(Deviation::WrongConfigNack) =>
                {
                    nack(out, CommandKind::Configure, NackReason::InvalidConfig)
                }
                Err(reason) => nack(out, CommandKind::Configure, reason),
            },
            HostMsg::ScheduleLines { at_us, lines } => match self.schedule(*at_us, *lines) {
                Ok(()) => ack(out, CommandKind::ScheduleLines),
                Err(reason) => nack(out, CommandKind::ScheduleLines, reason),
            },
            HostMsg::SetLinesNow { lines } => {
                if self.active.is_none() {
                    nack(out, CommandKind::SetLinesNow, NackReason::NotConfigured);
                } else {
                    ack(out, CommandKind::SetLinesNow);
                    self.apply_lines(now, *lines, None, out);
                }
            }
            HostMsg::Start { .. }
                if self.active.is_none()
                    && self.faults.deviates(Deviation::AcksStartUnconfigured) =>
            {
                ack(out, CommandKind::Start);
            }
            HostMsg::Start { start } => match self.start(*start) {
                Ok(()) => {
                    ack(out, CommandKind::Start);
                    // A start "now" has its first edge and sample at this very time.
                    self.run_until(now, out);
                }
                Err(reason) => nack(out, CommandKind::Start, reason),
            },
            HostMsg::Stop => {
                ack(out, CommandKind::Stop);
                if matches!(self.state, RunState::Armed | RunState::Running) {
                    self.end_run(out);
                    self.state = RunState::Idle;
                }
            }
            HostMsg::Vent => {
                ack(out, CommandKind::Vent);
                self.vent_all(now, out);
            }
            HostMsg::Heartbeat { counter } => emit(
                out,
                UnitMsg::Status {
                    t_unit_us: UnitMicros(now),
                    state: self.state,
                    heartbeat_counter: *counter,
                    queued_commands: u8::try_from(self.queue.len()).unwrap_or(u8::MAX),
                },
            ),
        }
    }

    /// Counts frames the link layer dropped (CRC, COBS, size, decode errors) at `now`; they
    /// are reported as `Fault{FrameError, detail = count}` at most every
    /// [`FRAME_ERROR_REPORT_INTERVAL_US`].
    pub fn on_frame_errors(
        &mut self,
        now: UnitMicros,
        dropped: u32,
        out: &mut impl Extend<UnitMsg>,
    ) {
        self.advance(now, out);
        self.frame_errors_pending = self.frame_errors_pending.saturating_add(dropped);
        self.report_frame_errors(out);
    }

    /// A frame passed its CRC but is not a known command (for link layers that can tell):
    /// `Fault{UnknownCommand, detail = first payload byte}`. Counts as host traffic for the
    /// watchdog.
    pub fn on_unknown_command(
        &mut self,
        now: UnitMicros,
        first_payload_byte: u8,
        out: &mut impl Extend<UnitMsg>,
    ) {
        self.advance(now, out);
        self.rearm_watchdog();
        emit(
            out,
            UnitMsg::Fault {
                t_unit_us: UnitMicros(self.now),
                code: FaultCode::UnknownCommand,
                detail: first_payload_byte,
            },
        );
    }

    // ----- commands -------------------------------------------------------------------

    fn configure(&mut self, config: &UnitConfig) -> Result<(), NackReason> {
        if matches!(self.state, RunState::Armed | RunState::Running) {
            return Err(NackReason::Busy);
        }
        match config.validate(self.capabilities.max_sample_rate_hz) {
            Ok(()) => {}
            Err(ConfigError::AboveLimit { .. }) => return Err(NackReason::PressureLimit),
            Err(_) => return Err(NackReason::InvalidConfig),
        }
        let fitted = if self.capabilities.has_line_pressure_sensors {
            0b1_1111
        } else {
            0b0_0011
        };
        if config.channel_mask.0 & !fitted != 0
            || config.sequence.len() > usize::from(self.capabilities.max_sequence_steps)
            || config.p0_pa.iter().any(|&p| p < 0)
        {
            return Err(NackReason::InvalidConfig);
        }
        if config.p0_pa.iter().any(|&p| p > self.hardware_max_pa) {
            return Err(NackReason::PressureLimit);
        }
        let sample_period_us = ((1e6 / f64::from(config.sample_rate_hz)).round() as u32).max(1);
        let mut channels = Vec::with_capacity(usize::from(MAX_CHANNELS));
        for ch in 0..usize::from(MAX_CHANNELS) {
            if config.channel_mask.0 & (1 << ch) != 0 {
                channels.push(ch);
            }
        }
        let adc = self.sensors.adc;
        let limit = f64::from(config.pressure_limit_pa);
        let line = self.sensors.line_sensor;
        let a = adc.counts_from_volts(line.volts_from_pa(limit));
        let b = adc.counts_from_volts(line.volts_from_pa(-limit));
        let bounds = (a.min(b), a.max(b));
        let limit_counts = [(bounds.0, bounds.1); 3];
        let p0 = config.p0_pa.map(f64::from);
        let step_s = self
            .max_model_step_s
            .min(f64::from(sample_period_us) * 1e-6);
        self.physics.reconfigure(UnitMicros(self.now), p0, step_s);
        self.active = Some(Active {
            config: config.clone(),
            sample_period_us,
            channels,
            limit_counts,
        });
        if self.state == RunState::Unconfigured || self.state == RunState::Vented {
            self.state = RunState::Idle;
        }
        self.rearm_watchdog();
        Ok(())
    }

    fn schedule(&mut self, at: UnitMicros, lines: LineStates) -> Result<(), NackReason> {
        if self.active.is_none() {
            return Err(NackReason::NotConfigured);
        }
        if at.0 <= self.now {
            return Err(NackReason::ScheduleInPast);
        }
        if let Some(slot) = self.queue.iter_mut().find(|(t, _)| *t == at.0) {
            slot.1 = lines;
            return Ok(());
        }
        if self.queue.len() >= usize::from(self.capabilities.schedule_queue_len) {
            return Err(NackReason::QueueFull);
        }
        let pos = self
            .queue
            .iter()
            .position(|(t, _)| *t > at.0)
            .unwrap_or(self.queue.len());
        self.queue.insert(pos, (at.0, lines));
        Ok(())
    }

    fn start(&mut self, start: StartTime) -> Result<(), NackReason> {
        if self.active.is_none() {
            return Err(NackReason::NotConfigured);
        }
        if matches!(self.state, RunState::Armed | RunState::Running) {
            return match &self.run {
                Some(run) if run.start == start => Ok(()),
                _ => Err(NackReason::Busy),
            };
        }
        let t0 = match start {
            StartTime::Now => self.now,
            StartTime::At(t) if t.0 <= self.now => return Err(NackReason::ScheduleInPast),
            StartTime::At(t) => t.0,
        };
        self.run = Some(Run {
            start,
            t0,
            next_edge: 0,
            next_sample: 0,
            batch_sequence: 0,
            batch: SampleCounts::new(),
            batch_first: UnitMicros(t0),
        });
        self.state = RunState::Armed;
        Ok(())
    }

    // ----- time -----------------------------------------------------------------------

    fn rearm_watchdog(&mut self) {
        if self.faults.deviates(Deviation::IgnoresWatchdog) {
            self.watchdog_at = None;
            return;
        }
        if self
            .faults
            .heartbeat_deaf_from
            .is_some_and(|t| self.now >= t.0)
        {
            return;
        }
        self.watchdog_at = self.active.as_ref().and_then(|a| {
            let timeout_ms = a.config.heartbeat_timeout_ms;
            (timeout_ms > 0).then(|| {
                self.now
                    .saturating_add(u64::from(timeout_ms) * 1000)
                    .saturating_add(1)
            })
        });
    }

    fn next_edge_time(&self) -> Option<u64> {
        let run = self.run.as_ref()?;
        let active = self.active.as_ref()?;
        let step = u64::from(active.config.step_period_us);
        let late = if self.faults.deviates(Deviation::LateEdges) {
            step
        } else {
            0
        };
        run.next_edge
            .checked_mul(step)?
            .checked_add(run.t0)?
            .checked_add(u64::from(self.faults.edge_delay_us))?
            .checked_add(late)
    }

    fn next_sample_time(&self) -> Option<u64> {
        let run = self.run.as_ref()?;
        let active = self.active.as_ref()?;
        run.next_sample
            .checked_mul(u64::from(active.sample_period_us))?
            .checked_add(run.t0)
    }

    fn next_event(&self) -> Option<(u64, Event)> {
        let candidates = [
            (self.watchdog_at, Event::Watchdog),
            (self.next_edge_time(), Event::SequenceEdge),
            (
                self.queue
                    .first()
                    .map(|(t, _)| t.saturating_add(u64::from(self.faults.edge_delay_us))),
                Event::ScheduledEdge,
            ),
            (self.next_sample_time(), Event::Sample),
        ];
        candidates
            .into_iter()
            .filter_map(|(t, e)| t.map(|t| (t, e)))
            .min()
    }

    fn run_until(&mut self, t_end: u64, out: &mut impl Extend<UnitMsg>) {
        while let Some((t, event)) = self.next_event() {
            if t > t_end {
                break;
            }
            self.now = self.now.max(t);
            match event {
                Event::Watchdog => {
                    self.watchdog_at = None;
                    self.vent_all(t, out);
                    self.fault(out, FaultCode::WatchdogVent, 0);
                }
                Event::SequenceEdge => self.sequence_edge(t, out),
                Event::ScheduledEdge => {
                    if !self.queue.is_empty() {
                        let (_, lines) = self.queue.remove(0);
                        self.delayed_edge(t, lines, None, out);
                    }
                }
                Event::Sample => self.take_sample(t, out),
            }
        }
        self.now = self.now.max(t_end);
    }

    fn sequence_edge(&mut self, t: u64, out: &mut impl Extend<UnitMsg>) {
        let (Some(run), Some(active)) = (self.run.as_mut(), self.active.as_ref()) else {
            return;
        };
        let n = active.config.sequence.len().max(1) as u64;
        let k = run.next_edge;
        run.next_edge = k.saturating_add(1);
        let step_index = (k % n) as u8;
        let cycle_index = (k / n) as u32;
        let Some(&lines) = active.config.sequence.get(usize::from(step_index)) else {
            return;
        };
        if self.state == RunState::Armed {
            self.state = RunState::Running;
        }
        self.delayed_edge(t, lines, Some((step_index, cycle_index)), out);
    }

    /// Applies an edge whose time `t` already includes [`Faults::edge_delay_us`]; a delay
    /// above one sample period breaks the spec's timing rule and is reported.
    fn delayed_edge(
        &mut self,
        t: u64,
        lines: LineStates,
        step: Option<(u8, u32)>,
        out: &mut impl Extend<UnitMsg>,
    ) {
        if let Some(period) = self.sample_period_us() {
            if self.faults.edge_delay_us > period {
                self.fault(out, FaultCode::ScheduleMissed, 0);
            }
        }
        self.apply_lines(t, lines, step, out);
    }

    fn take_sample(&mut self, t: u64, out: &mut impl Extend<UnitMsg>) {
        if self.state == RunState::Armed {
            self.state = RunState::Running;
        }
        let sample = self.physics.sample(UnitMicros(t));
        let volts = self.volts(t, &sample);
        let adc = self.sensors.adc;
        let counts = volts.map(|v| adc.counts_from_volts(v));
        let Some(active) = self.active.as_ref() else {
            return;
        };
        if self.capabilities.has_line_pressure_sensors {
            let tripped = CH_LINES
                .iter()
                .zip(active.limit_counts)
                .position(|(&ch, (lo, hi))| {
                    let c = counts[ch];
                    c < lo || c > hi
                });
            if let Some(line) = tripped {
                self.vent_all(t, out);
                self.fault(out, FaultCode::OverPressure, line as u8);
                return;
            }
        }
        let per_batch = usize::from(active.config.samples_per_batch) * active.channels.len();
        let Some(run) = self.run.as_mut() else {
            return;
        };
        if run.batch.is_empty() {
            run.batch_first = UnitMicros(t);
        }
        for &ch in &active.channels {
            // The batch holds channels × samples_per_batch ≤ 240 counts: cannot overflow.
            let _ = run.batch.push(counts[ch]);
        }
        run.next_sample = run.next_sample.saturating_add(1);
        if run.batch.len() >= per_batch {
            self.flush_batch(out);
        }
    }

    /// Voltages of all five channels at `t`.
    fn volts(&mut self, t: u64, s: &PhysicsSample) -> [f64; CHANNELS] {
        let sens = self.sensors;
        let p_b = sens.offset_pa;
        let p_a = p_b + sens.r_sense_pa_s_per_m3 * s.q_out_m3_s;
        let mut v = [0.0; CHANNELS];
        v[CH_SENSOR_A] = sens.sensor_a.volts_from_pa(p_a);
        v[CH_SENSOR_B] = sens.sensor_b.volts_from_pa(p_b);
        for (line, &ch) in CH_LINES.iter().enumerate() {
            v[ch] = sens.line_sensor.volts_from_pa(s.line_pressure_pa[line]);
        }
        let since_drift_s = t.saturating_sub(self.faults.drift_from.0) as f64 * 1e-6;
        for (ch, x) in v.iter_mut().enumerate() {
            if t >= self.faults.drift_from.0 {
                *x += self.faults.drift_v_per_s[ch] * since_drift_s;
            }
            if let Some(noise) = &self.noise {
                *x += noise.sample(&mut self.rng);
            }
        }
        v
    }

    fn flush_batch(&mut self, out: &mut impl Extend<UnitMsg>) {
        let Some(run) = self.run.as_mut() else {
            return;
        };
        if run.batch.is_empty() {
            return;
        }
        let Some(active) = self.active.as_ref() else {
            return;
        };
        let counts = std::mem::take(&mut run.batch);
        emit(
            out,
            UnitMsg::SampleBatch(SampleBatch {
                t_first_us: run.batch_first,
                sample_period_us: active.sample_period_us,
                sequence: run.batch_sequence,
                channel_count: active.channels.len() as u8,
                counts,
            }),
        );
        let skip = self.faults.deviates(Deviation::BatchGap) && run.batch_sequence == 2;
        run.batch_sequence = run.batch_sequence.wrapping_add(if skip { 2 } else { 1 });
    }

    // ----- lines ----------------------------------------------------------------------

    /// Sets the valve outputs at `t` and reports the edge.
    fn apply_lines(
        &mut self,
        t: u64,
        lines: LineStates,
        step: Option<(u8, u32)>,
        out: &mut impl Extend<UnitMsg>,
    ) {
        self.lines = lines;
        let mut physical = self.physics.states();
        for (i, (&commanded, phys)) in physical_bits(lines)
            .iter()
            .zip(physical.iter_mut())
            .enumerate()
        {
            let stuck = matches!(self.faults.stuck_from[i], Some(from) if t >= from.0);
            if !stuck {
                *phys = commanded;
            }
        }
        self.physics.set(UnitMicros(t), physical);
        let (step_index, cycle_index) = step.unwrap_or((EDGE_STEP_INDEX_COMMAND, 0));
        emit(
            out,
            UnitMsg::StepEvent {
                step_index,
                cycle_index,
                t_edge_us: UnitMicros(t),
                lines,
            },
        );
    }

    /// Ends the run (sequence and sampling), sending the partial batch.
    fn end_run(&mut self, out: &mut impl Extend<UnitMsg>) {
        self.flush_batch(out);
        self.run = None;
    }

    /// Vent, watchdog and over-pressure: all lines vented, run ended, queue cleared.
    fn vent_all(&mut self, t: u64, out: &mut impl Extend<UnitMsg>) {
        self.end_run(out);
        self.queue.clear();
        if self.lines != LineStates::VENTED {
            self.apply_lines(t, LineStates::VENTED, None, out);
        } else {
            // Stuck valves keep their state anyway; make sure free ones are vented.
            self.lines = LineStates::VENTED;
        }
        self.state = RunState::Vented;
    }

    fn fault(&self, out: &mut impl Extend<UnitMsg>, code: FaultCode, detail: u8) {
        emit(
            out,
            UnitMsg::Fault {
                t_unit_us: UnitMicros(self.now),
                code,
                detail,
            },
        );
    }

    fn report_frame_errors(&mut self, out: &mut impl Extend<UnitMsg>) {
        if self.frame_errors_pending == 0 {
            return;
        }
        let due = self
            .last_frame_error_report
            .is_none_or(|last| self.now.saturating_sub(last) >= FRAME_ERROR_REPORT_INTERVAL_US);
        if due {
            let detail = u8::try_from(self.frame_errors_pending).unwrap_or(u8::MAX);
            self.fault(out, FaultCode::FrameError, detail);
            self.frame_errors_pending = 0;
            self.last_frame_error_report = Some(self.now);
        }
    }
}

fn ack(out: &mut impl Extend<UnitMsg>, command: CommandKind) {
    emit(out, UnitMsg::Ack { command });
}

fn nack(out: &mut impl Extend<UnitMsg>, command: CommandKind, reason: NackReason) {
    emit(out, UnitMsg::Nack { command, reason });
}

//! [`SimUnit`]: the sans-IO state machine of the simulated control unit.

use firmware_protocol::{
    Capabilities, CommandKind, HostMsg, LineState, LineStates, NackReason, RunState, UnitConfig,
    UnitMicros, UnitMsg, MAX_SEQUENCE_STEPS, PROTOCOL_VERSION,
};
use pumpbench_unit_core::{Board, Counts, Injected, UnitCore, UnitIdentity};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64;

use crate::{
    physics::{Physics, PhysicsSample},
    settings::{Deviation, Faults, SensorSettings, UnitSettings},
};
use pumpbench_bench::sensor::{CHANNELS, CH_LINES, CH_SENSOR_A, CH_SENSOR_B};
use pumpbench_model::pump::ParamError;

pub use pumpbench_unit_core::{EDGE_STEP_INDEX_COMMAND, FRAME_ERROR_REPORT_INTERVAL_US};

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

/// The simulated control unit, sans IO.
///
/// Drive it with [`SimUnit::on_message`] for every decoded host message and
/// [`SimUnit::advance`] to let time pass; both take the current unit time and append what
/// the unit sends to `out`. Times must not go backwards (an earlier time is treated as the
/// latest one seen). No input makes it panic.
///
/// The behaviour is [`UnitCore`] (crate `pumpbench-unit-core`, the same core a firmware
/// runs); this type adds the simulated hardware behind its [`Board`] (the pump model,
/// sensors, noise, drift, stuck valves) and the deliberate [`Deviation`]s as hooks around
/// it. Behaviour follows `firmware-protocol/README.md`. Where the spec is silent:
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
    core: UnitCore,
    board: SimBoard,
    /// The counter of the last Heartbeat received ([`Deviation::UnpromptedStatus`]).
    last_heartbeat: u32,
}

/// The simulated hardware behind the core: valves into the pump model, sensors into the ADC.
#[derive(Debug, Clone)]
struct SimBoard {
    sensors: SensorSettings,
    max_model_step_s: f64,
    faults: Faults,
    physics: Physics,
    rng: Pcg64,
    noise: Option<Normal<f64>>,
}

impl Board for SimBoard {
    fn set_lines(&mut self, due: UnitMicros, lines: LineStates) -> UnitMicros {
        let mut physical = self.physics.states();
        for (i, (&commanded, phys)) in physical_bits(lines)
            .iter()
            .zip(physical.iter_mut())
            .enumerate()
        {
            let stuck = matches!(self.faults.stuck_from[i], Some(from) if due.0 >= from.0);
            if !stuck {
                *phys = commanded;
            }
        }
        self.physics.set(due, physical);
        due
    }

    fn sample(&mut self, t: UnitMicros) -> Counts {
        let sample = self.physics.sample(t);
        let volts = self.volts(t.0, &sample);
        let adc = self.sensors.adc;
        volts.map(|v| adc.counts_from_volts(v))
    }

    fn line_limit_counts(&self, limit_pa: i32, _adc_bits: u8) -> [(u16, u16); 3] {
        let adc = self.sensors.adc;
        let limit = f64::from(limit_pa);
        let line = self.sensors.line_sensor;
        let a = adc.counts_from_volts(line.volts_from_pa(limit));
        let b = adc.counts_from_volts(line.volts_from_pa(-limit));
        [(a.min(b), a.max(b)); 3]
    }

    fn configured(&mut self, now: UnitMicros, config: &UnitConfig, sample_period_us: u32) {
        let p0 = config.p0_pa.map(f64::from);
        let step_s = self
            .max_model_step_s
            .min(f64::from(sample_period_us) * 1e-6);
        self.physics.reconfigure(now, p0, step_s);
    }
}

impl SimBoard {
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
}

fn physical_bits(states: LineStates) -> [LineState; 3] {
    [states.v1, states.c, states.v2]
}

fn emit(out: &mut impl Extend<UnitMsg>, msg: UnitMsg) {
    out.extend(std::iter::once(msg));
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
        if caps.max_sequence_steps == 0 || usize::from(caps.max_sequence_steps) > MAX_SEQUENCE_STEPS
        {
            return Err(bad("capabilities.max_sequence_steps", "must be 1 ..= 16"));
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
        if !(settings.max_model_step_s > 0.0 && settings.max_model_step_s <= 0.1) {
            return Err(bad("max_model_step_s", "must be in (0, 0.1] s"));
        }
        let core = UnitCore::new(
            UnitIdentity {
                capabilities: caps,
                firmware_version: settings.firmware_version,
                hardware_max_pa: settings.hardware_max_pa,
            },
            settings.boot_time,
        )
        .map_err(|e| {
            let (field, range) = e.describe();
            bad(field, range)
        })?;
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
        let mut unit = SimUnit {
            core,
            last_heartbeat: 0,
            board: SimBoard {
                sensors: settings.sensors,
                max_model_step_s: settings.max_model_step_s,
                faults: settings.faults,
                physics,
                rng: Pcg64::seed_from_u64(settings.seed),
                noise,
            },
        };
        unit.update_injected();
        Ok(unit)
    }

    /// The latest unit time seen.
    pub fn now(&self) -> UnitMicros {
        self.core.now()
    }

    /// The run state.
    pub fn state(&self) -> RunState {
        self.core.state()
    }

    /// The commanded line outputs.
    pub fn lines(&self) -> LineStates {
        self.core.lines()
    }

    /// The physical line states (differ from [`SimUnit::lines`] for a stuck valve).
    pub fn physical_lines(&self) -> [LineState; 3] {
        self.board.physics.states()
    }

    /// The accepted configuration, if any.
    pub fn config(&self) -> Option<&UnitConfig> {
        self.core.config()
    }

    /// The actual sample period of the accepted configuration, µs.
    pub fn sample_period_us(&self) -> Option<u32> {
        self.core.sample_period_us()
    }

    /// The capabilities reported in HelloReply.
    pub fn capabilities(&self) -> Capabilities {
        self.core.identity().capabilities
    }

    /// Entries in the schedule queue.
    pub fn queued_commands(&self) -> usize {
        self.core.queued_commands()
    }

    /// The faults being injected.
    pub fn faults(&self) -> &Faults {
        &self.board.faults
    }

    /// Changes the faults from now on (non-finite drifts are replaced by 0).
    pub fn set_faults(&mut self, mut faults: Faults) {
        for d in &mut faults.drift_v_per_s {
            if !d.is_finite() {
                *d = 0.0;
            }
        }
        self.board.faults = faults;
        self.update_injected();
    }

    /// The time the caller should advance the unit at least every so often, µs: one batch
    /// period, clamped to 1 … 10 ms (10 ms when not configured).
    pub fn tick_hint_us(&self) -> u64 {
        self.core
            .config()
            .zip(self.core.sample_period_us())
            .map(|(c, period)| u64::from(period) * u64::from(c.samples_per_batch))
            .unwrap_or(10_000)
            .clamp(1_000, 10_000)
    }

    /// Unit time of the next edge (of the running table or a queued scheduled command), so
    /// that a driver can wake exactly then and report it without waiting for a tick.
    pub fn next_edge_due(&self) -> Option<UnitMicros> {
        self.core.next_edge_due()
    }

    /// Lets time pass up to `now`: applies due edges, takes samples, sends full batches,
    /// runs the watchdog and the over-pressure check, reports pending frame errors.
    pub fn advance(&mut self, now: UnitMicros, out: &mut impl Extend<UnitMsg>) {
        let mut buf = Vec::new();
        self.core
            .advance(now, &mut self.board, &mut |m| buf.push(m));
        self.deliver(buf, out);
    }

    /// Handles one decoded host message received at `now` (after advancing to `now`):
    /// exactly one answer, then what the command causes.
    pub fn on_message(&mut self, now: UnitMicros, msg: &HostMsg, out: &mut impl Extend<UnitMsg>) {
        let mut buf = Vec::new();
        self.core
            .advance(now, &mut self.board, &mut |m| buf.push(m));
        if let HostMsg::Heartbeat { counter } = msg {
            self.last_heartbeat = *counter;
        }
        let watchdog = self.core.watchdog_deadline();
        if matches!(msg, HostMsg::Start { .. })
            && self.core.config().is_none()
            && self.deviates(Deviation::AcksStartUnconfigured)
        {
            buf.push(UnitMsg::Ack {
                command: CommandKind::Start,
            });
        } else {
            self.core
                .on_message(now, msg, &mut self.board, &mut |m| buf.push(m));
        }
        self.watchdog_hooks(watchdog);
        if let HostMsg::Configure(config) = msg {
            self.update_injected();
            let above = config
                .p0_pa
                .iter()
                .any(|p| p.unsigned_abs() > config.pressure_limit_pa.unsigned_abs());
            if above && self.deviates(Deviation::LimitBeforeInvalid) {
                for m in &mut buf {
                    if let UnitMsg::Nack {
                        command: CommandKind::Configure,
                        reason: reason @ NackReason::InvalidConfig,
                    } = m
                    {
                        *reason = NackReason::PressureLimit;
                    }
                }
            }
        }
        self.deliver(buf, out);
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
        let mut buf = Vec::new();
        self.core
            .on_frame_errors(now, dropped, &mut self.board, &mut |m| buf.push(m));
        self.deliver(buf, out);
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
        let mut buf = Vec::new();
        self.core
            .advance(now, &mut self.board, &mut |m| buf.push(m));
        let watchdog = self.core.watchdog_deadline();
        self.core
            .on_unknown_command(now, first_payload_byte, &mut self.board, &mut |m| {
                buf.push(m)
            });
        self.watchdog_hooks(watchdog);
        self.deliver(buf, out);
    }

    // ----- hooks around the core ------------------------------------------------------

    fn deviates(&self, d: Deviation) -> bool {
        self.board.faults.deviates(d)
    }

    /// After a message that re-armed the watchdog: a unit whose watchdog is disabled
    /// ([`Deviation::IgnoresWatchdog`]) or deaf ([`Faults::heartbeat_deaf_from`]) keeps
    /// none / the deadline it had before the message.
    fn watchdog_hooks(&mut self, before: Option<UnitMicros>) {
        if self.deviates(Deviation::IgnoresWatchdog) {
            self.core.set_watchdog_deadline(None);
        } else if self
            .board
            .faults
            .heartbeat_deaf_from
            .is_some_and(|t| self.core.now() >= t)
        {
            self.core.set_watchdog_deadline(before);
        }
    }

    /// The core's timing faults from [`Faults::edge_delay_us`] and [`Deviation::LateEdges`]
    /// (one step period of the accepted configuration).
    fn update_injected(&mut self) {
        let shift = if self.deviates(Deviation::LateEdges) {
            self.core.config().map_or(0, |c| c.step_period_us)
        } else {
            0
        };
        self.core.set_injected(Injected {
            edge_delay_us: self.board.faults.edge_delay_us,
            sequence_shift_us: shift,
        });
    }

    /// Sends what the core produced, with the message-level deviations applied.
    fn deliver(&self, buf: Vec<UnitMsg>, out: &mut impl Extend<UnitMsg>) {
        for mut msg in buf {
            match &mut msg {
                UnitMsg::HelloReply {
                    protocol_version, ..
                } if self.deviates(Deviation::WrongVersion) => {
                    *protocol_version = PROTOCOL_VERSION.wrapping_add(1);
                }
                UnitMsg::Nack {
                    command: CommandKind::Configure,
                    reason,
                } if *reason == NackReason::PressureLimit
                    && self.deviates(Deviation::WrongConfigNack) =>
                {
                    *reason = NackReason::InvalidConfig;
                }
                UnitMsg::SampleBatch(batch)
                    if batch.sequence > 2 && self.deviates(Deviation::BatchGap) =>
                {
                    batch.sequence = batch.sequence.wrapping_add(1);
                }
                _ => {}
            }
            let unprompted = matches!(&msg, UnitMsg::SampleBatch(b) if b.sequence == 5)
                && self.deviates(Deviation::UnpromptedStatus);
            emit(out, msg);
            if unprompted {
                emit(
                    out,
                    UnitMsg::Status {
                        t_unit_us: self.core.now(),
                        state: self.core.state(),
                        heartbeat_counter: self.last_heartbeat,
                        queued_commands: u8::try_from(self.core.queued_commands())
                            .unwrap_or(u8::MAX),
                    },
                );
            }
        }
    }
}

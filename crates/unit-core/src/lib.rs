//! The pumpbench control unit's behaviour, as firmware-protocol/README.md ("Behaviour and
//! timing") specifies it: `no_std`, no allocation, sans IO.
//!
//! ```text
//!  decoded HostMsg ──on_message(now)──►┌──────────┐──UnitMsg──► out (encode + send)
//!  frame errors ──on_frame_errors(now)►│ UnitCore │
//!  unknown tags ─on_unknown_command───►│          │──set_lines(due, lines)──► Board (valves)
//!  timer ─────────────advance(now)────►└──────────┘──sample(t)─────────────► Board (ADC)
//! ```
//!
//! The core owns no clock: every call carries the unit time, and the core processes
//! everything due up to that time (watchdog, sequence edges at t₀ + k·period, scheduled
//! edges, samples) in time order, in the spec's order at equal times. What happens at the
//! valves and the ADC goes through the [`Board`] trait, so the same code runs in the
//! simulated unit (a pump model behind the board) and in a firmware (GPIO and an ADC).
//! Every message the unit sends is handed to an `out` callback in the order it must leave.
//!
//! [`next_event_due`](UnitCore::next_event_due) tells a firmware when to call
//! [`advance`](UnitCore::advance) next (program a timer compare for it).
#![no_std]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

#[cfg(test)]
extern crate std;

use firmware_protocol::{
    Capabilities, CommandKind, ConfigError, FaultCode, FirmwareVersion, HostMsg, LineStates,
    NackReason, RunState, SampleBatch, SampleCounts, StartTime, UnitConfig, UnitMicros, UnitMsg,
    MAX_CHANNELS, MAX_SEQUENCE_STEPS, PROTOCOL_VERSION,
};

#[cfg(test)]
mod tests;

/// `StepEvent::step_index` of edges that come from ScheduleLines, SetLinesNow or a vent
/// (spec: 255, with `cycle_index` 0).
pub const EDGE_STEP_INDEX_COMMAND: u8 = 255;

/// Minimum time between two `Fault{FrameError}` reports, µs (spec: at most once per 100 ms).
pub const FRAME_ERROR_REPORT_INTERVAL_US: u64 = 100_000;

/// The deepest schedule queue the core holds (`Capabilities::schedule_queue_len` ≤ this).
pub const MAX_QUEUE_LEN: usize = 64;

/// ADC channels of the line-pressure transducers V1, C, V2.
pub const LINE_CHANNELS: [usize; 3] = [2, 3, 4];

/// All five ADC channels' counts of one sample (channels not fitted read 0).
pub type Counts = [u16; MAX_CHANNELS as usize];

/// The hardware around the core: valve outputs and the ADC.
pub trait Board {
    /// Sets the valve outputs to `lines`; the edge was due at `due`. Returns the unit time
    /// at which the outputs changed (≥ `due`; a simulation returns `due`, a firmware
    /// reads its clock). The core reports that time in the StepEvent and a change later
    /// than one sample period after `due` with `Fault{ScheduleMissed}`.
    fn set_lines(&mut self, due: UnitMicros, lines: LineStates) -> UnitMicros;

    /// Takes the sample due at `t`: every channel's counts (the core keeps the enabled
    /// ones and checks the line channels against the pressure limit).
    fn sample(&mut self, t: UnitMicros) -> Counts;

    /// The counts bounds `(low, high)` of each line channel (V1, C, V2) for a line pressure
    /// of ∓`limit_pa`: counts outside trip the over-pressure vent. The default is the
    /// spec's line-transducer transfer (V = V_s·(0.5 + 0.4·p / 100 kPa), ratiometric).
    fn line_limit_counts(&self, limit_pa: i32, adc_bits: u8) -> [(u16, u16); 3] {
        let lo = spec_line_counts(-i64::from(limit_pa), adc_bits);
        let hi = spec_line_counts(i64::from(limit_pa), adc_bits);
        [(lo.min(hi), lo.max(hi)); 3]
    }

    /// An accepted configuration at `now`, with the sample period the core derived from it
    /// (a firmware sets its ADC timer, a simulation its drive pressures).
    fn configured(&mut self, now: UnitMicros, config: &UnitConfig, sample_period_us: u32) {
        let _ = (now, config, sample_period_us);
    }

    /// Sampling starts at `t0` (Start accepted) or stops (`None`: Stop, Vent, a fault).
    fn sampling(&mut self, t0: Option<UnitMicros>) {
        let _ = t0;
    }
}

/// Counts of the spec's line transducer at `p_pa` for an ADC of `adc_bits` bits:
/// `round((0.5 + 0.4·p / 100 kPa)·(2^b − 1))`, clamped to the ADC's range.
pub fn spec_line_counts(p_pa: i64, adc_bits: u8) -> u16 {
    let full = (1i64 << adc_bits.clamp(1, 16)) - 1;
    // ratio = (500 000 + 4·p) / 1 000 000
    let num = (500_000 + 4 * p_pa.clamp(-10_000_000, 10_000_000)) * full;
    let counts = (num + 500_000).div_euclid(1_000_000);
    u16::try_from(counts.clamp(0, full)).unwrap_or(u16::MAX)
}

/// The unit's fixed properties.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnitIdentity {
    /// What HelloReply reports and the core enforces.
    pub capabilities: Capabilities,
    /// Firmware version reported in HelloReply.
    pub firmware_version: FirmwareVersion,
    /// The largest |p0| the unit's hardware drives, Pa (above: Nack PressureLimit).
    pub hardware_max_pa: i32,
}

impl UnitIdentity {
    /// The reference unit's identity (the firmwares in `firmware/` and the tools and tests
    /// that stand in for them): 5 channels of 12 bits (the two flow sensors and the three
    /// line sensors) sampled at up to `max_sample_rate_hz` per channel, tables of up to 16
    /// steps, a schedule queue of 16, a serial link and no CAN, firmware 0.1.0, p0 up to
    /// 100 kPa. The boards differ only in their rate (what their link carries).
    pub const fn reference(max_sample_rate_hz: u32) -> Self {
        UnitIdentity {
            capabilities: Capabilities {
                channel_count: 5,
                adc_bits: 12,
                max_sample_rate_hz,
                max_sequence_steps: 16,
                schedule_queue_len: 16,
                has_can: false,
                has_serial: true,
                has_line_pressure_sensors: true,
            },
            firmware_version: FirmwareVersion {
                major: 0,
                minor: 1,
                patch: 0,
            },
            hardware_max_pa: 100_000,
        }
    }
}

/// Why a [`UnitCore`] could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum IdentityError {
    /// `channel_count` is neither 2 (no line sensors) nor 5 (with line sensors).
    ChannelCount,
    /// `adc_bits` is not 1 ..= 16.
    AdcBits,
    /// `max_sample_rate_hz` is not 1 ..= 1 000 000.
    MaxSampleRate,
    /// `max_sequence_steps` is not 1 ..= 16.
    MaxSequenceSteps,
    /// `schedule_queue_len` is not 1 ..= [`MAX_QUEUE_LEN`].
    QueueLen,
    /// `hardware_max_pa` is not positive.
    HardwareMax,
}

impl IdentityError {
    /// The field at fault and its allowed range.
    pub const fn describe(self) -> (&'static str, &'static str) {
        match self {
            IdentityError::ChannelCount => (
                "capabilities.channel_count",
                "must be 2 without or 5 with line-pressure sensors",
            ),
            IdentityError::AdcBits => ("capabilities.adc_bits", "must be 1 ..= 16"),
            IdentityError::MaxSampleRate => {
                ("capabilities.max_sample_rate_hz", "must be 1 ..= 1 000 000")
            }
            IdentityError::MaxSequenceSteps => {
                ("capabilities.max_sequence_steps", "must be 1 ..= 16")
            }
            IdentityError::QueueLen => ("capabilities.schedule_queue_len", "must be 1 ..= 64"),
            IdentityError::HardwareMax => ("hardware_max_pa", "must be positive"),
        }
    }
}

impl core::fmt::Display for IdentityError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let (field, range) = self.describe();
        write!(f, "{field} {range}")
    }
}

impl core::error::Error for IdentityError {}

/// Deliberate timing faults, for simulators and for showing that the conformance suite
/// catches them. A firmware leaves them at the default (none).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Injected {
    /// Every sequence and scheduled edge is applied this much after its due time; above one
    /// sample period the core reports `Fault{ScheduleMissed}` for each, as the spec requires.
    pub edge_delay_us: u32,
    /// The sequence schedule is shifted this much later, unreported (a unit that breaks
    /// the edge-timing rule without knowing it).
    pub sequence_shift_us: u32,
}

/// The next output change the core makes by itself ([`UnitCore::next_output`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlannedOutput {
    /// When the outputs change (unit time; the core processes the edges then).
    pub due: UnitMicros,
    /// The outputs after every edge at `due`.
    pub lines: LineStates,
    /// How many edges the core applies at `due` (1, or 2: a sequence and a scheduled edge).
    pub edges: u8,
}

/// An accepted configuration and what the core derived from it.
#[derive(Debug, Clone)]
struct Active {
    config: UnitConfig,
    sample_period_us: u32,
    /// Enabled channels, ascending.
    channels: heapless::Vec<u8, { MAX_CHANNELS as usize }>,
    limit_counts: [(u16, u16); 3],
}

/// A run: from Start (Armed) to Stop or a vent.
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

/// What happens next; at equal times in this order (spec: watchdog expiry, sequence edge,
/// scheduled edge, sample).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    Watchdog,
    SequenceEdge,
    ScheduledEdge,
    Sample,
}

/// The unit's behaviour, sans IO (module docs).
///
/// Times must not go backwards (an earlier time is treated as the latest one seen). No
/// input makes it panic. Where the spec leaves a choice:
/// - `Start` while Armed/Running with the same `StartTime` as the current run is
///   acknowledged and changes nothing (idempotent resend); another one is `Busy`.
/// - Stop keeps the queue; Configure keeps the lines and the queue.
/// - The watchdog fires at `last + timeout + 1 µs` (the silence lasts *longer* than the
///   timeout), once; the next decoded host message re-arms it.
/// - The over-pressure check compares each line channel's counts at every sample while
///   sampling against [`Board::line_limit_counts`].
#[derive(Debug, Clone)]
pub struct UnitCore {
    identity: UnitIdentity,
    injected: Injected,
    now: u64,
    state: RunState,
    active: Option<Active>,
    lines: LineStates,
    /// Schedule queue, sorted by time.
    queue: heapless::Vec<(u64, LineStates), MAX_QUEUE_LEN>,
    run: Option<Run>,
    watchdog_at: Option<u64>,
    frame_errors_pending: u32,
    last_frame_error_report: Option<u64>,
}

impl UnitCore {
    /// A unit that has just booted at `boot` (all lines vented, unconfigured).
    ///
    /// Errors: capabilities out of range ([`IdentityError`]).
    pub fn new(identity: UnitIdentity, boot: UnitMicros) -> Result<Self, IdentityError> {
        let caps = identity.capabilities;
        match (caps.channel_count, caps.has_line_pressure_sensors) {
            (2, false) | (5, true) => {}
            _ => return Err(IdentityError::ChannelCount),
        }
        if !(1..=16).contains(&caps.adc_bits) {
            return Err(IdentityError::AdcBits);
        }
        if !(1..=1_000_000).contains(&caps.max_sample_rate_hz) {
            return Err(IdentityError::MaxSampleRate);
        }
        if caps.max_sequence_steps == 0 || usize::from(caps.max_sequence_steps) > MAX_SEQUENCE_STEPS
        {
            return Err(IdentityError::MaxSequenceSteps);
        }
        if caps.schedule_queue_len == 0 || usize::from(caps.schedule_queue_len) > MAX_QUEUE_LEN {
            return Err(IdentityError::QueueLen);
        }
        if identity.hardware_max_pa <= 0 {
            return Err(IdentityError::HardwareMax);
        }
        Ok(UnitCore {
            identity,
            injected: Injected::default(),
            now: boot.0,
            state: RunState::Unconfigured,
            active: None,
            lines: LineStates::VENTED,
            queue: heapless::Vec::new(),
            run: None,
            watchdog_at: None,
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

    /// The commanded valve outputs.
    pub fn lines(&self) -> LineStates {
        self.lines
    }

    /// The accepted configuration, if any.
    pub fn config(&self) -> Option<&UnitConfig> {
        self.active.as_ref().map(|a| &a.config)
    }

    /// The sample period of the accepted configuration, µs (`round(10⁶ / rate)`).
    pub fn sample_period_us(&self) -> Option<u32> {
        self.active.as_ref().map(|a| a.sample_period_us)
    }

    /// The unit's identity.
    pub fn identity(&self) -> &UnitIdentity {
        &self.identity
    }

    /// Entries in the schedule queue.
    pub fn queued_commands(&self) -> usize {
        self.queue.len()
    }

    /// The injected timing faults.
    pub fn injected(&self) -> Injected {
        self.injected
    }

    /// Injects timing faults from now on ([`Injected`]).
    pub fn set_injected(&mut self, injected: Injected) {
        self.injected = injected;
    }

    /// The unit time at which the watchdog fires, if armed.
    pub fn watchdog_deadline(&self) -> Option<UnitMicros> {
        self.watchdog_at.map(UnitMicros)
    }

    /// Overrides the watchdog deadline (fault injection: a unit whose watchdog is deaf or
    /// disabled). A firmware never calls this.
    pub fn set_watchdog_deadline(&mut self, at: Option<UnitMicros>) {
        self.watchdog_at = at.map(|t| t.0);
    }

    /// Unit time of the next edge (of the running table or a queued command).
    pub fn next_edge_due(&self) -> Option<UnitMicros> {
        let queued = self.queued_edge_time();
        [self.next_edge_time(), queued]
            .into_iter()
            .flatten()
            .min()
            .map(UnitMicros)
    }

    /// The next change of the valve outputs the core will make by itself if no message
    /// arrives first: a sequence edge, a scheduled edge, or the watchdog's vent. A firmware
    /// programs a timer compare for it, so the outputs change at the due time in an
    /// interrupt; when [`UnitCore::advance`] later reaches that time the core calls
    /// [`Board::set_lines`] `edges` times with that due time (and reports the edges), and
    /// the board answers with the time its interrupt wrote the outputs.
    ///
    /// `lines` are the outputs after every edge at `due` (a sequence edge and a scheduled
    /// edge at the same time: the scheduled one's). Not included: the over-pressure vent (it
    /// depends on a sample not yet taken) and answers to commands. The plan changes with
    /// every message the core handles: ask again after each.
    pub fn next_output(&self) -> Option<PlannedOutput> {
        let sequence = self.next_edge_time();
        let queued = self.queued_edge_time();
        let edge = [sequence, queued].into_iter().flatten().min();
        if let Some(watchdog) = self.watchdog_at {
            if edge.is_none_or(|e| watchdog <= e) {
                // The watchdog comes first (at equal times too): it ends the run and clears
                // the queue, so no edge follows; it changes the outputs only if a line is
                // not vented.
                return (self.lines != LineStates::VENTED).then_some(PlannedOutput {
                    due: UnitMicros(watchdog),
                    lines: LineStates::VENTED,
                    edges: 1,
                });
            }
        }
        let due = edge?;
        let mut planned = PlannedOutput {
            due: UnitMicros(due),
            lines: self.lines,
            edges: 0,
        };
        if sequence == Some(due) {
            if let Some(lines) = self.sequence_lines() {
                planned.lines = lines;
                planned.edges += 1;
            }
        }
        if queued == Some(due) {
            if let Some(&(_, lines)) = self.queue.first() {
                planned.lines = lines;
                planned.edges += 1;
            }
        }
        (planned.edges > 0).then_some(planned)
    }

    /// Unit time of the next thing the core must do by itself (watchdog, edge, sample, a
    /// pending frame-error report): a firmware calls [`UnitCore::advance`] then.
    pub fn next_event_due(&self) -> Option<UnitMicros> {
        let report = (self.frame_errors_pending > 0).then(|| {
            self.last_frame_error_report.map_or(self.now, |t| {
                t.saturating_add(FRAME_ERROR_REPORT_INTERVAL_US)
            })
        });
        [self.next_event().map(|(t, _)| t), report]
            .into_iter()
            .flatten()
            .min()
            .map(UnitMicros)
    }

    /// Lets time pass up to `now`: applies due edges, takes samples, sends full batches,
    /// runs the watchdog and the over-pressure check, reports pending frame errors.
    pub fn advance(
        &mut self,
        now: UnitMicros,
        board: &mut impl Board,
        out: &mut impl FnMut(UnitMsg),
    ) {
        let t_end = now.0.max(self.now);
        self.run_until(t_end, board, out);
        self.report_frame_errors(out);
    }

    /// Handles one decoded host message received at `now` (after advancing to `now`):
    /// exactly one answer, then what the command causes.
    pub fn on_message(
        &mut self,
        now: UnitMicros,
        msg: &HostMsg,
        board: &mut impl Board,
        out: &mut impl FnMut(UnitMsg),
    ) {
        self.advance(now, board, out);
        let now = self.now;
        self.rearm_watchdog();
        match msg {
            HostMsg::Hello { protocol_version } => {
                if *protocol_version == PROTOCOL_VERSION {
                    out(UnitMsg::HelloReply {
                        protocol_version: PROTOCOL_VERSION,
                        firmware_version: self.identity.firmware_version,
                        capabilities: self.identity.capabilities,
                    });
                } else {
                    nack(out, CommandKind::Hello, NackReason::UnsupportedVersion);
                }
            }
            HostMsg::Configure(config) => match self.configure(config, board) {
                Ok(()) => ack(out, CommandKind::Configure),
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
                    self.apply_lines(now, *lines, None, board, out);
                }
            }
            HostMsg::Start { start } => match self.start(*start) {
                Ok(true) => {
                    ack(out, CommandKind::Start);
                    if let Some(run) = &self.run {
                        board.sampling(Some(UnitMicros(run.t0)));
                    }
                    // A start "now" has its first edge and sample at this very time.
                    self.run_until(now, board, out);
                }
                Ok(false) => ack(out, CommandKind::Start),
                Err(reason) => nack(out, CommandKind::Start, reason),
            },
            HostMsg::Stop => {
                ack(out, CommandKind::Stop);
                if matches!(self.state, RunState::Armed | RunState::Running) {
                    self.end_run(board, out);
                    self.state = RunState::Idle;
                }
            }
            HostMsg::Vent => {
                ack(out, CommandKind::Vent);
                self.vent_all(now, board, out);
            }
            HostMsg::Heartbeat { counter } => out(UnitMsg::Status {
                t_unit_us: UnitMicros(now),
                state: self.state,
                heartbeat_counter: *counter,
                queued_commands: u8::try_from(self.queue.len()).unwrap_or(u8::MAX),
            }),
        }
    }

    /// Counts frames the link layer dropped (COBS, size, CRC, decode errors) at `now`; they
    /// are reported as `Fault{FrameError, detail = count}` at most every
    /// [`FRAME_ERROR_REPORT_INTERVAL_US`], and at the latest before the next answer. They do
    /// not re-arm the watchdog.
    pub fn on_frame_errors(
        &mut self,
        now: UnitMicros,
        dropped: u32,
        board: &mut impl Board,
        out: &mut impl FnMut(UnitMsg),
    ) {
        self.advance(now, board, out);
        self.frame_errors_pending = self.frame_errors_pending.saturating_add(dropped);
        self.report_frame_errors(out);
    }

    /// A frame passed its CRC but its first payload byte is no known tag:
    /// `Fault{UnknownCommand, detail = that byte}`. Re-arms the watchdog.
    pub fn on_unknown_command(
        &mut self,
        now: UnitMicros,
        first_payload_byte: u8,
        board: &mut impl Board,
        out: &mut impl FnMut(UnitMsg),
    ) {
        self.advance(now, board, out);
        self.rearm_watchdog();
        out(UnitMsg::Fault {
            t_unit_us: UnitMicros(self.now),
            code: FaultCode::UnknownCommand,
            detail: first_payload_byte,
        });
    }

    // ----- commands -------------------------------------------------------------------

    fn configure(&mut self, config: &UnitConfig, board: &mut impl Board) -> Result<(), NackReason> {
        if matches!(self.state, RunState::Armed | RunState::Running) {
            return Err(NackReason::Busy);
        }
        let caps = self.identity.capabilities;
        // Every InvalidConfig rule before PressureLimit (spec: order of Nack reasons).
        let fitted = if caps.has_line_pressure_sensors {
            0b1_1111
        } else {
            0b0_0011
        };
        let invalid = match config.validate(caps.max_sample_rate_hz) {
            Ok(()) | Err(ConfigError::AboveLimit { .. }) => false,
            Err(_) => true,
        };
        if invalid
            || config.channel_mask.0 & !fitted != 0
            || config.sequence.len() > usize::from(caps.max_sequence_steps)
            || config.p0_pa.iter().any(|&p| p < 0)
        {
            return Err(NackReason::InvalidConfig);
        }
        if config
            .p0_pa
            .iter()
            .any(|&p| p > config.pressure_limit_pa || p > self.identity.hardware_max_pa)
        {
            return Err(NackReason::PressureLimit);
        }
        let rate = config.sample_rate_hz.max(1);
        let sample_period_us = (1_000_000u32.saturating_add(rate / 2) / rate).max(1);
        let mut channels = heapless::Vec::new();
        for ch in 0..MAX_CHANNELS {
            if config.channel_mask.0 & (1 << ch) != 0 {
                // At most five channels: cannot overflow.
                let _ = channels.push(ch);
            }
        }
        let limit_counts = board.line_limit_counts(config.pressure_limit_pa, caps.adc_bits);
        board.configured(UnitMicros(self.now), config, sample_period_us);
        self.active = Some(Active {
            config: config.clone(),
            sample_period_us,
            channels,
            limit_counts,
        });
        if matches!(self.state, RunState::Unconfigured | RunState::Vented) {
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
        if self.queue.len() >= usize::from(self.identity.capabilities.schedule_queue_len) {
            return Err(NackReason::QueueFull);
        }
        let pos = self
            .queue
            .iter()
            .position(|(t, _)| *t > at.0)
            .unwrap_or(self.queue.len());
        self.queue
            .insert(pos, (at.0, lines))
            .map_err(|_| NackReason::QueueFull)
    }

    /// `Ok(true)`: a new run; `Ok(false)`: the same start again (nothing changes).
    fn start(&mut self, start: StartTime) -> Result<bool, NackReason> {
        if self.active.is_none() {
            return Err(NackReason::NotConfigured);
        }
        if matches!(self.state, RunState::Armed | RunState::Running) {
            return match &self.run {
                Some(run) if run.start == start => Ok(false),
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
        Ok(true)
    }

    // ----- time -----------------------------------------------------------------------

    fn rearm_watchdog(&mut self) {
        self.watchdog_at = self.active.as_ref().and_then(|a| {
            let timeout_ms = a.config.heartbeat_timeout_ms;
            (timeout_ms > 0).then(|| {
                self.now
                    .saturating_add(u64::from(timeout_ms) * 1000)
                    .saturating_add(1)
            })
        });
    }

    fn nominal_edge_time(&self) -> Option<u64> {
        let run = self.run.as_ref()?;
        let active = self.active.as_ref()?;
        run.next_edge
            .checked_mul(u64::from(active.config.step_period_us))?
            .checked_add(run.t0)?
            .checked_add(u64::from(self.injected.sequence_shift_us))
    }

    /// The lines of the next sequence edge.
    fn sequence_lines(&self) -> Option<LineStates> {
        let run = self.run.as_ref()?;
        let sequence = &self.active.as_ref()?.config.sequence;
        let n = sequence.len().max(1) as u64;
        sequence
            .get(usize::try_from(run.next_edge % n).ok()?)
            .copied()
    }

    fn next_edge_time(&self) -> Option<u64> {
        self.nominal_edge_time()?
            .checked_add(u64::from(self.injected.edge_delay_us))
    }

    fn queued_edge_time(&self) -> Option<u64> {
        self.queue
            .first()
            .map(|(t, _)| t.saturating_add(u64::from(self.injected.edge_delay_us)))
    }

    fn next_sample_time(&self) -> Option<u64> {
        let run = self.run.as_ref()?;
        let active = self.active.as_ref()?;
        run.next_sample
            .checked_mul(u64::from(active.sample_period_us))?
            .checked_add(run.t0)
    }

    fn next_event(&self) -> Option<(u64, Event)> {
        [
            (self.watchdog_at, Event::Watchdog),
            (self.next_edge_time(), Event::SequenceEdge),
            (self.queued_edge_time(), Event::ScheduledEdge),
            (self.next_sample_time(), Event::Sample),
        ]
        .into_iter()
        .filter_map(|(t, e)| t.map(|t| (t, e)))
        .min()
    }

    fn run_until(&mut self, t_end: u64, board: &mut impl Board, out: &mut impl FnMut(UnitMsg)) {
        while let Some((t, event)) = self.next_event() {
            if t > t_end {
                break;
            }
            self.now = self.now.max(t);
            match event {
                Event::Watchdog => {
                    self.watchdog_at = None;
                    self.vent_all(t, board, out);
                    self.fault(out, FaultCode::WatchdogVent, 0);
                }
                Event::SequenceEdge => self.sequence_edge(t, board, out),
                Event::ScheduledEdge => {
                    if !self.queue.is_empty() {
                        let (_, lines) = self.queue.remove(0);
                        self.timed_edge(t, lines, None, board, out);
                    }
                }
                Event::Sample => self.take_sample(t, board, out),
            }
        }
        self.now = self.now.max(t_end);
    }

    fn sequence_edge(&mut self, t: u64, board: &mut impl Board, out: &mut impl FnMut(UnitMsg)) {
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
        self.timed_edge(t, lines, Some((step_index, cycle_index)), board, out);
    }

    /// Applies a sequence or scheduled edge processed at `t` (its due time plus
    /// [`Injected::edge_delay_us`]); reports `Fault{ScheduleMissed}` when the outputs
    /// changed more than one sample period after the due time.
    fn timed_edge(
        &mut self,
        t: u64,
        lines: LineStates,
        step: Option<(u8, u32)>,
        board: &mut impl Board,
        out: &mut impl FnMut(UnitMsg),
    ) {
        let applied = self.apply_lines(t, lines, step, board, out);
        let due = t.saturating_sub(u64::from(self.injected.edge_delay_us));
        if let Some(period) = self.sample_period_us() {
            if applied.saturating_sub(due) > u64::from(period) {
                self.fault(out, FaultCode::ScheduleMissed, 0);
            }
        }
    }

    fn take_sample(&mut self, t: u64, board: &mut impl Board, out: &mut impl FnMut(UnitMsg)) {
        if self.state == RunState::Armed {
            self.state = RunState::Running;
        }
        let counts = board.sample(UnitMicros(t));
        let Some(active) = self.active.as_ref() else {
            return;
        };
        if self.identity.capabilities.has_line_pressure_sensors {
            let tripped =
                LINE_CHANNELS
                    .iter()
                    .zip(active.limit_counts)
                    .position(|(&ch, (lo, hi))| {
                        let c = counts.get(ch).copied().unwrap_or(0);
                        c < lo || c > hi
                    });
            if let Some(line) = tripped {
                self.vent_all(t, board, out);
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
            // channels × samples_per_batch ≤ 240 counts (validated): cannot overflow.
            let _ = run
                .batch
                .push(counts.get(usize::from(ch)).copied().unwrap_or(0));
        }
        run.next_sample = run.next_sample.saturating_add(1);
        if run.batch.len() >= per_batch {
            self.flush_batch(out);
        }
    }

    fn flush_batch(&mut self, out: &mut impl FnMut(UnitMsg)) {
        let (Some(run), Some(active)) = (self.run.as_mut(), self.active.as_ref()) else {
            return;
        };
        if run.batch.is_empty() {
            return;
        }
        let counts = core::mem::take(&mut run.batch);
        out(UnitMsg::SampleBatch(SampleBatch {
            t_first_us: run.batch_first,
            sample_period_us: active.sample_period_us,
            sequence: run.batch_sequence,
            channel_count: active.channels.len() as u8,
            counts,
        }));
        run.batch_sequence = run.batch_sequence.wrapping_add(1);
    }

    // ----- lines ----------------------------------------------------------------------

    /// Sets the valve outputs (due at `t`) and reports the edge; returns when they changed.
    fn apply_lines(
        &mut self,
        t: u64,
        lines: LineStates,
        step: Option<(u8, u32)>,
        board: &mut impl Board,
        out: &mut impl FnMut(UnitMsg),
    ) -> u64 {
        self.lines = lines;
        let applied = board.set_lines(UnitMicros(t), lines).0.max(t);
        let (step_index, cycle_index) = step.unwrap_or((EDGE_STEP_INDEX_COMMAND, 0));
        out(UnitMsg::StepEvent {
            step_index,
            cycle_index,
            t_edge_us: UnitMicros(applied),
            lines,
        });
        applied
    }

    /// Ends the run (sequence and sampling), sending the partial batch.
    fn end_run(&mut self, board: &mut impl Board, out: &mut impl FnMut(UnitMsg)) {
        self.flush_batch(out);
        if self.run.take().is_some() {
            board.sampling(None);
        }
    }

    /// Vent, watchdog and over-pressure: run ended, queue cleared, all lines vented.
    fn vent_all(&mut self, t: u64, board: &mut impl Board, out: &mut impl FnMut(UnitMsg)) {
        self.end_run(board, out);
        self.queue.clear();
        if self.lines != LineStates::VENTED {
            self.apply_lines(t, LineStates::VENTED, None, board, out);
        }
        self.state = RunState::Vented;
    }

    fn fault(&self, out: &mut impl FnMut(UnitMsg), code: FaultCode, detail: u8) {
        out(UnitMsg::Fault {
            t_unit_us: UnitMicros(self.now),
            code,
            detail,
        });
    }

    fn report_frame_errors(&mut self, out: &mut impl FnMut(UnitMsg)) {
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

fn ack(out: &mut impl FnMut(UnitMsg), command: CommandKind) {
    out(UnitMsg::Ack { command });
}

fn nack(out: &mut impl FnMut(UnitMsg), command: CommandKind, reason: NackReason) {
    out(UnitMsg::Nack { command, reason });
}

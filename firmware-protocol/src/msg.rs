//! Message types: [`HostMsg`] (host → unit) and [`UnitMsg`] (unit → host).
//!
//! These are plain serde types. On the serial link they are encoded with
//! postcard (see [`crate::serial`]); on CAN they are mapped to fixed frame
//! layouts (see [`crate::can`]). The declaration order of every enum variant
//! is part of the wire format: postcard writes the variant index, so variants
//! may only ever be appended (and doing so bumps [`crate::PROTOCOL_VERSION`]).

use core::fmt;

use serde::{
    de::{self, SeqAccess, Visitor},
    Deserialize, Deserializer, Serialize, Serializer,
};

/// Number of pneumatic lines (V1, C, V2).
pub const LINE_COUNT: usize = 3;

/// Maximum number of ADC channels a unit can report (two membrane pressure
/// sensors and three line-pressure sensors).
pub const MAX_CHANNELS: u8 = 5;

/// Maximum number of steps in a [`UnitConfig::sequence`] table.
pub const MAX_SEQUENCE_STEPS: usize = 16;

/// Maximum number of raw ADC counts in one [`SampleBatch`] (all channels
/// together). 240 is divisible by 1, 2, 3, 4 and 5, so e.g. 5 channels × 48
/// samples or 2 channels × 120 samples fill a batch exactly.
pub const MAX_BATCH_COUNTS: usize = 240;

/// A time on the unit's own monotonic clock, in microseconds since the unit
/// booted. Encoded as a postcard varint `u64` on serial and as a 48-bit
/// little-endian integer on CAN.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
#[serde(transparent)]
pub struct UnitMicros(pub u64);

impl UnitMicros {
    /// The time as a bare number of microseconds.
    pub const fn as_us(self) -> u64 {
        self.0
    }
}

/// The commanded state of one pneumatic line.
///
/// Wire value (postcard variant index and the 2-bit CAN code): `Low` = 0,
/// `High` = 1, `Vented` = 2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum LineState {
    /// State 0: the line is driven to −p0.
    Low,
    /// State 1: the line is driven to +p0.
    High,
    /// The line is vented to 0 (atmosphere). The power-on and safe state.
    #[default]
    Vented,
}

impl LineState {
    /// The 2-bit wire code (0, 1 or 2).
    pub const fn code(self) -> u8 {
        match self {
            LineState::Low => 0,
            LineState::High => 1,
            LineState::Vented => 2,
        }
    }

    /// The state for a 2-bit wire code, `None` for 3 or more.
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(LineState::Low),
            1 => Some(LineState::High),
            2 => Some(LineState::Vented),
            _ => None,
        }
    }
}

/// The states of the three lines together. Encoded as three bytes on serial
/// (V1, C, V2) and packed into one byte on CAN (bits 0–1 V1, 2–3 C, 4–5 V2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct LineStates {
    /// Line V1 (first valve membrane).
    pub v1: LineState,
    /// Line C (centre membrane).
    pub c: LineState,
    /// Line V2 (second valve membrane).
    pub v2: LineState,
}

impl LineStates {
    /// All three lines vented.
    pub const VENTED: LineStates = LineStates {
        v1: LineState::Vented,
        c: LineState::Vented,
        v2: LineState::Vented,
    };

    /// The packed CAN byte: bits 0–1 V1, bits 2–3 C, bits 4–5 V2, bits 6–7 zero.
    pub const fn packed(self) -> u8 {
        self.v1.code() | (self.c.code() << 2) | (self.v2.code() << 4)
    }

    /// Unpacks a CAN byte; `None` if a 2-bit field is 3 or bits 6–7 are set.
    pub const fn from_packed(byte: u8) -> Option<Self> {
        if byte & 0xC0 != 0 {
            return None;
        }
        let (Some(v1), Some(c), Some(v2)) = (
            LineState::from_code(byte & 3),
            LineState::from_code((byte >> 2) & 3),
            LineState::from_code((byte >> 4) & 3),
        ) else {
            return None;
        };
        Some(LineStates { v1, c, v2 })
    }
}

/// Which ADC channels are sampled: bit *i* set = channel *i* enabled.
///
/// Channel numbers: 0 = membrane pressure sensor A, 1 = membrane pressure
/// sensor B, 2 = line V1 pressure, 3 = line C pressure, 4 = line V2 pressure.
/// Bits 5–7 must be zero. Samples in a [`SampleBatch`] are interleaved in
/// ascending channel order of the enabled channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ChannelMask(pub u8);

impl ChannelMask {
    /// The two membrane pressure sensors only.
    pub const SENSORS: ChannelMask = ChannelMask(0b0_0011);
    /// All five channels.
    pub const ALL: ChannelMask = ChannelMask(0b1_1111);

    /// Number of enabled channels.
    pub const fn channel_count(self) -> u8 {
        self.0.count_ones() as u8
    }

    /// True when only channels 0–4 are selected and at least one is.
    pub const fn is_valid(self) -> bool {
        self.0 != 0 && self.0 & !Self::ALL.0 == 0
    }
}

/// A protocol version number; see [`crate::PROTOCOL_VERSION`].
pub type ProtocolVersion = u16;

/// A firmware's own semantic version.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct FirmwareVersion {
    /// Major version.
    pub major: u8,
    /// Minor version.
    pub minor: u8,
    /// Patch version.
    pub patch: u8,
}

/// The measurement and sequencing configuration of a run.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub struct UnitConfig {
    /// Drive pressure magnitude p0 of each line in pascal, in the order
    /// V1, C, V2. State `High` drives +p0, `Low` drives −p0.
    pub p0_pa: [i32; LINE_COUNT],
    /// The unit refuses (Nack `PressureLimit`) any configuration whose |p0|
    /// exceeds this, and vents all lines with a `OverPressure` fault when a
    /// measured line pressure exceeds it. Pascal, must be positive.
    pub pressure_limit_pa: i32,
    /// ADC sample rate per channel, hertz.
    pub sample_rate_hz: u32,
    /// Enabled ADC channels.
    pub channel_mask: ChannelMask,
    /// Samples per channel in one [`SampleBatch`]; channel count × this must
    /// not exceed [`MAX_BATCH_COUNTS`].
    pub samples_per_batch: u16,
    /// The step table: each entry is the line states of one step. A cycle
    /// runs the steps in order, then repeats.
    pub sequence: heapless::Vec<LineStates, MAX_SEQUENCE_STEPS>,
    /// Duration of one step, microseconds.
    pub step_period_us: u32,
    /// The unit vents all lines (fault `WatchdogVent`) when no host message
    /// arrived for this long, milliseconds. 0 disables the watchdog
    /// (bench use only).
    pub heartbeat_timeout_ms: u32,
}

/// Why a [`UnitConfig`] is not acceptable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The channel mask selects no channel or a channel above 4.
    #[error("channel mask {mask:#04x} selects no channel or a channel above 4")]
    BadChannelMask {
        /// The offending mask.
        mask: u8,
    },
    /// channel count × samples per batch is zero or above [`MAX_BATCH_COUNTS`].
    #[error("{channels} channels × {samples_per_batch} samples exceeds {max} counts per batch (or is zero)")]
    BatchTooLarge {
        /// Enabled channels.
        channels: u8,
        /// Requested samples per channel per batch.
        samples_per_batch: u16,
        /// [`MAX_BATCH_COUNTS`].
        max: usize,
    },
    /// Sample rate is zero or above the unit's maximum.
    #[error("sample rate {sample_rate_hz} Hz is zero or above the maximum {max_hz} Hz")]
    BadSampleRate {
        /// Requested rate.
        sample_rate_hz: u32,
        /// The largest rate allowed.
        max_hz: u32,
    },
    /// The sequence table is empty.
    #[error("the sequence table is empty")]
    EmptySequence,
    /// The step period is zero.
    #[error("the step period is zero")]
    ZeroStepPeriod,
    /// The pressure limit is not positive.
    #[error("pressure limit {pressure_limit_pa} Pa is not positive")]
    BadPressureLimit {
        /// The offending limit.
        pressure_limit_pa: i32,
    },
    /// A line's |p0| exceeds the pressure limit.
    #[error("line {line} p0 {p0_pa} Pa exceeds the limit {pressure_limit_pa} Pa")]
    AboveLimit {
        /// Line index (0 = V1, 1 = C, 2 = V2).
        line: u8,
        /// That line's p0.
        p0_pa: i32,
        /// The configured limit.
        pressure_limit_pa: i32,
    },
}

impl UnitConfig {
    /// Checks the rules a unit applies before accepting the configuration.
    /// `max_sample_rate_hz` is the unit's capability
    /// ([`Capabilities::max_sample_rate_hz`]).
    pub fn validate(&self, max_sample_rate_hz: u32) -> Result<(), ConfigError> {
        if !self.channel_mask.is_valid() {
            return Err(ConfigError::BadChannelMask {
                mask: self.channel_mask.0,
            });
        }
        let channels = self.channel_mask.channel_count();
        let counts = usize::from(channels) * usize::from(self.samples_per_batch);
        if counts == 0 || counts > MAX_BATCH_COUNTS {
            return Err(ConfigError::BatchTooLarge {
                channels,
                samples_per_batch: self.samples_per_batch,
                max: MAX_BATCH_COUNTS,
            });
        }
        if self.sample_rate_hz == 0 || self.sample_rate_hz > max_sample_rate_hz {
            return Err(ConfigError::BadSampleRate {
                sample_rate_hz: self.sample_rate_hz,
                max_hz: max_sample_rate_hz,
            });
        }
        if self.sequence.is_empty() {
            return Err(ConfigError::EmptySequence);
        }
        if self.step_period_us == 0 {
            return Err(ConfigError::ZeroStepPeriod);
        }
        if self.pressure_limit_pa <= 0 {
            return Err(ConfigError::BadPressureLimit {
                pressure_limit_pa: self.pressure_limit_pa,
            });
        }
        for (line, &p0_pa) in (0u8..).zip(self.p0_pa.iter()) {
            if p0_pa.unsigned_abs() > self.pressure_limit_pa.unsigned_abs() {
                return Err(ConfigError::AboveLimit {
                    line,
                    p0_pa,
                    pressure_limit_pa: self.pressure_limit_pa,
                });
            }
        }
        Ok(())
    }
}

/// When a [`HostMsg::Start`] takes effect.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum StartTime {
    /// As soon as the command is processed.
    Now,
    /// At this unit time (the first step edge is at exactly this time).
    At(UnitMicros),
}

/// Messages from the host to the unit.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum HostMsg {
    /// Opens a session. The unit answers [`UnitMsg::HelloReply`], or Nack
    /// `UnsupportedVersion` when it cannot speak `protocol_version`.
    Hello {
        /// The host's [`crate::PROTOCOL_VERSION`].
        protocol_version: ProtocolVersion,
    },
    /// Replaces the run configuration. Refused (`Busy`) while armed or
    /// running. Answered by Ack or Nack (`InvalidConfig`, `PressureLimit`,
    /// `Busy`).
    Configure(UnitConfig),
    /// Sets the line states at a future unit time (queued; see the spec's
    /// timing rules). Answered by Ack, or Nack `ScheduleInPast` /
    /// `QueueFull` / `NotConfigured`. A second one with the same `at_us`
    /// replaces the queued one.
    ScheduleLines {
        /// Unit time of the edge.
        at_us: UnitMicros,
        /// The states from that time on.
        lines: LineStates,
    },
    /// Sets the line states immediately. Answered by Ack, or Nack
    /// `NotConfigured` (no p0 known yet).
    SetLinesNow {
        /// The new states.
        lines: LineStates,
    },
    /// Starts running the configured sequence from step 0, cycle 0.
    /// Answered by Ack, or Nack `NotConfigured` / `ScheduleInPast` / `Busy`.
    Start {
        /// When the first step edge happens.
        start: StartTime,
    },
    /// Stops the sequence and sampling; lines keep their last state.
    /// Answered by Ack.
    Stop,
    /// Stops everything, clears the schedule queue and vents all lines.
    /// Always accepted, answered by Ack.
    Vent,
    /// Keeps the watchdog from venting. Answered by [`UnitMsg::Status`]
    /// echoing the counter.
    Heartbeat {
        /// Incremented (wrapping) by the host for every heartbeat.
        counter: u32,
    },
}

/// The kind of a host command, used by [`UnitMsg::Ack`] / [`UnitMsg::Nack`].
/// Wire value: declaration index (Hello = 0 … Heartbeat = 7).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum CommandKind {
    /// [`HostMsg::Hello`].
    Hello,
    /// [`HostMsg::Configure`].
    Configure,
    /// [`HostMsg::ScheduleLines`].
    ScheduleLines,
    /// [`HostMsg::SetLinesNow`].
    SetLinesNow,
    /// [`HostMsg::Start`].
    Start,
    /// [`HostMsg::Stop`].
    Stop,
    /// [`HostMsg::Vent`].
    Vent,
    /// [`HostMsg::Heartbeat`].
    Heartbeat,
}

impl CommandKind {
    /// All kinds in wire order.
    pub const ALL: [CommandKind; 8] = [
        CommandKind::Hello,
        CommandKind::Configure,
        CommandKind::ScheduleLines,
        CommandKind::SetLinesNow,
        CommandKind::Start,
        CommandKind::Stop,
        CommandKind::Vent,
        CommandKind::Heartbeat,
    ];
}

impl HostMsg {
    /// The kind of this command.
    pub const fn kind(&self) -> CommandKind {
        match self {
            HostMsg::Hello { .. } => CommandKind::Hello,
            HostMsg::Configure(_) => CommandKind::Configure,
            HostMsg::ScheduleLines { .. } => CommandKind::ScheduleLines,
            HostMsg::SetLinesNow { .. } => CommandKind::SetLinesNow,
            HostMsg::Start { .. } => CommandKind::Start,
            HostMsg::Stop => CommandKind::Stop,
            HostMsg::Vent => CommandKind::Vent,
            HostMsg::Heartbeat { .. } => CommandKind::Heartbeat,
        }
    }
}

/// Why the unit refused a command. Wire value: declaration index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum NackReason {
    /// The unit does not speak the host's protocol version.
    UnsupportedVersion,
    /// The configuration breaks a rule of [`UnitConfig::validate`].
    InvalidConfig,
    /// Start before any accepted Configure.
    NotConfigured,
    /// A pressure would exceed the configured limit.
    PressureLimit,
    /// A scheduled time is not in the future of the unit clock.
    ScheduleInPast,
    /// The schedule queue is full.
    QueueFull,
    /// The command is not allowed while a sequence is running.
    Busy,
    /// The unit does not implement this command.
    Unsupported,
}

/// The unit's run state, reported in [`UnitMsg::Status`].
/// Wire value: declaration index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RunState {
    /// No configuration accepted yet.
    Unconfigured,
    /// Configured, not running.
    Idle,
    /// Start accepted for a future time.
    Armed,
    /// Sequence and sampling running.
    Running,
    /// Vented after a Vent command or a fault; a new Start is needed.
    Vented,
}

/// Fault codes. Wire value: declaration index (also the CAN `code` byte).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum FaultCode {
    /// No host message for `heartbeat_timeout_ms`: all lines vented.
    /// `detail` = 0.
    WatchdogVent,
    /// A measured line pressure exceeded the limit: all lines vented.
    /// `detail` = line index (0 = V1, 1 = C, 2 = V2).
    OverPressure,
    /// The ADC produced samples faster than they could be sent; samples were
    /// lost (the next batch's `sequence` skips). `detail` = batches dropped
    /// (saturating at 255).
    AdcOverrun,
    /// A frame decoded (CRC good) but is not a known command.
    /// `detail` = the first payload byte (postcard variant index).
    UnknownCommand,
    /// Frames were dropped for CRC/COBS/size errors since the last report.
    /// `detail` = count (saturating at 255).
    FrameError,
    /// A scheduled edge could not be applied within one sample period.
    /// `detail` = 0.
    ScheduleMissed,
    /// A valve driver reported a fault. `detail` = line index.
    ValveDriver,
}

/// Unit capabilities, sent in [`UnitMsg::HelloReply`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Capabilities {
    /// Number of ADC channels fitted (2 or 5).
    pub channel_count: u8,
    /// ADC resolution in bits (12 by default); counts are `0..2^bits`.
    pub adc_bits: u8,
    /// Highest per-channel sample rate, hertz.
    pub max_sample_rate_hz: u32,
    /// Longest sequence table accepted (≤ [`MAX_SEQUENCE_STEPS`]).
    pub max_sequence_steps: u8,
    /// Depth of the ScheduleLines queue.
    pub schedule_queue_len: u8,
    /// The unit has a CAN interface.
    pub has_can: bool,
    /// The unit has a serial interface.
    pub has_serial: bool,
    /// The three line-pressure sensors (channels 2–4) are fitted.
    pub has_line_pressure_sensors: bool,
}

/// Raw ADC counts of one batch, interleaved per channel, at most
/// [`MAX_BATCH_COUNTS`]. On serial they travel as a postcard byte string of
/// fixed 2-byte little-endian values (varint length = 2 × count, then the
/// bytes), not as varints.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Default)]
pub struct SampleCounts(heapless::Vec<u16, MAX_BATCH_COUNTS>);

/// A [`SampleCounts`] or [`SampleBatch`] would hold more than
/// [`MAX_BATCH_COUNTS`] counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("more than {max} counts in a batch", max = MAX_BATCH_COUNTS)]
pub struct BatchFull;

impl SampleCounts {
    /// An empty batch.
    pub const fn new() -> Self {
        SampleCounts(heapless::Vec::new())
    }

    /// Copies counts from a slice.
    pub fn from_slice(counts: &[u16]) -> Result<Self, BatchFull> {
        heapless::Vec::from_slice(counts)
            .map(SampleCounts)
            .map_err(|_| BatchFull)
    }

    /// Appends one count.
    pub fn push(&mut self, count: u16) -> Result<(), BatchFull> {
        self.0.push(count).map_err(|_| BatchFull)
    }

    /// The counts.
    pub fn as_slice(&self) -> &[u16] {
        &self.0
    }

    /// Number of counts.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// True when there are no counts.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl Serialize for SampleCounts {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut bytes = [0u8; 2 * MAX_BATCH_COUNTS];
        for (dst, count) in bytes.chunks_exact_mut(2).zip(self.0.iter()) {
            dst.copy_from_slice(&count.to_le_bytes());
        }
        let used = bytes.get(..2 * self.0.len()).unwrap_or(&[]);
        serializer.serialize_bytes(used)
    }
}

impl<'de> Deserialize<'de> for SampleCounts {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct CountsVisitor;

        impl<'de> Visitor<'de> for CountsVisitor {
            type Value = SampleCounts;

            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(
                    f,
                    "an even number of bytes, at most {}",
                    2 * MAX_BATCH_COUNTS
                )
            }

            fn visit_bytes<E: de::Error>(self, bytes: &[u8]) -> Result<SampleCounts, E> {
                if bytes.len() % 2 != 0 || bytes.len() > 2 * MAX_BATCH_COUNTS {
                    return Err(E::invalid_length(bytes.len(), &self));
                }
                let mut counts = SampleCounts::new();
                for pair in bytes.chunks_exact(2) {
                    let count = u16::from_le_bytes([pair[0], pair[1]]);
                    counts
                        .push(count)
                        .map_err(|_| E::invalid_length(bytes.len(), &self))?;
                }
                Ok(counts)
            }

            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<SampleCounts, A::Error> {
                // Self-describing formats (e.g. JSON) present bytes as a list.
                let mut bytes = [0u8; 2 * MAX_BATCH_COUNTS];
                let mut len = 0usize;
                while let Some(byte) = seq.next_element::<u8>()? {
                    let slot = bytes
                        .get_mut(len)
                        .ok_or_else(|| de::Error::invalid_length(len + 1, &self))?;
                    *slot = byte;
                    len += 1;
                }
                self.visit_bytes(bytes.get(..len).unwrap_or(&[]))
            }
        }

        deserializer.deserialize_bytes(CountsVisitor)
    }
}

/// One batch of raw ADC samples.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SampleBatch {
    /// Unit time of the first sample (of the first channel) in the batch.
    pub t_first_us: UnitMicros,
    /// Time between consecutive samples of one channel, microseconds.
    pub sample_period_us: u32,
    /// Batch counter, +1 (wrapping) per batch since Start; a gap means lost
    /// batches.
    pub sequence: u32,
    /// Number of interleaved channels (the popcount of the channel mask).
    pub channel_count: u8,
    /// Raw counts: sample 0 of every enabled channel in ascending channel
    /// order, then sample 1, …; `counts.len()` is a multiple of
    /// `channel_count`.
    pub counts: SampleCounts,
}

impl SampleBatch {
    /// Samples per channel in this batch (0 if `channel_count` is 0).
    pub fn samples_per_channel(&self) -> usize {
        self.counts
            .len()
            .checked_div(usize::from(self.channel_count))
            .unwrap_or(0)
    }

    /// True when `channel_count` is 1–5 and divides the number of counts.
    pub fn is_well_formed(&self) -> bool {
        (1..=MAX_CHANNELS).contains(&self.channel_count)
            && self.counts.len() % usize::from(self.channel_count) == 0
    }

    /// Iterates over samples: each item holds one count per channel.
    pub fn samples(&self) -> core::slice::ChunksExact<'_, u16> {
        self.counts
            .as_slice()
            .chunks_exact(usize::from(self.channel_count.max(1)))
    }
}

/// Messages from the unit to the host.
// A SampleBatch is ~500 bytes inline; boxing is not an option without alloc.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum UnitMsg {
    /// Answer to [`HostMsg::Hello`].
    HelloReply {
        /// The unit's [`crate::PROTOCOL_VERSION`].
        protocol_version: ProtocolVersion,
        /// Firmware version.
        firmware_version: FirmwareVersion,
        /// What the unit can do.
        capabilities: Capabilities,
    },
    /// Raw ADC samples.
    SampleBatch(SampleBatch),
    /// A step edge was applied.
    StepEvent {
        /// Index into the sequence table.
        step_index: u8,
        /// Cycle number since Start (0-based, wrapping); 0 for ScheduleLines /
        /// SetLinesNow edges.
        cycle_index: u32,
        /// Unit time at which the valve outputs changed.
        t_edge_us: UnitMicros,
        /// The line states from that edge on.
        lines: LineStates,
    },
    /// Answer to [`HostMsg::Heartbeat`]; also usable for clock alignment.
    Status {
        /// Unit time when the status was made.
        t_unit_us: UnitMicros,
        /// Run state.
        state: RunState,
        /// The counter of the heartbeat being answered.
        heartbeat_counter: u32,
        /// ScheduleLines entries still queued.
        queued_commands: u8,
    },
    /// Something went wrong on the unit; sent unprompted.
    Fault {
        /// Unit time of the fault.
        t_unit_us: UnitMicros,
        /// What happened.
        code: FaultCode,
        /// Code-specific detail, see [`FaultCode`].
        detail: u8,
    },
    /// The command was accepted.
    Ack {
        /// Which command.
        command: CommandKind,
    },
    /// The command was refused; nothing changed.
    Nack {
        /// Which command.
        command: CommandKind,
        /// Why.
        reason: NackReason,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL_STATES: [LineState; 3] = [LineState::Low, LineState::High, LineState::Vented];

    #[test]
    fn line_states_pack_and_unpack() {
        for v1 in ALL_STATES {
            for c in ALL_STATES {
                for v2 in ALL_STATES {
                    let l = LineStates { v1, c, v2 };
                    assert_eq!(LineStates::from_packed(l.packed()), Some(l));
                }
            }
        }
        assert_eq!(LineStates::VENTED.packed(), 0b10_10_10);
        assert_eq!(LineStates::from_packed(0b11), None);
        assert_eq!(LineStates::from_packed(0x40), None);
        assert_eq!(LineStates::from_packed(0xFF), None);
    }

    #[test]
    fn channel_mask() {
        assert_eq!(ChannelMask::ALL.channel_count(), 5);
        assert!(ChannelMask::SENSORS.is_valid());
        assert!(!ChannelMask(0).is_valid());
        assert!(!ChannelMask(0x20).is_valid());
    }

    fn good() -> UnitConfig {
        UnitConfig {
            p0_pa: [20_000, -20_000, 0],
            pressure_limit_pa: 30_000,
            sample_rate_hz: 1_000,
            channel_mask: ChannelMask::ALL,
            samples_per_batch: 48,
            sequence: heapless::Vec::from_slice(&[LineStates::VENTED]).unwrap(),
            step_period_us: 1,
            heartbeat_timeout_ms: 0,
        }
    }

    #[test]
    fn config_validation() {
        assert_eq!(good().validate(10_000), Ok(()));
        let mut c = good();
        c.samples_per_batch = 49;
        assert!(matches!(
            c.validate(10_000),
            Err(ConfigError::BatchTooLarge { .. })
        ));
        let mut c = good();
        c.p0_pa[1] = -30_001;
        assert_eq!(
            c.validate(10_000),
            Err(ConfigError::AboveLimit {
                line: 1,
                p0_pa: -30_001,
                pressure_limit_pa: 30_000
            })
        );
        let mut c = good();
        c.p0_pa[0] = i32::MIN;
        assert!(c.validate(10_000).is_err());
        assert!(matches!(
            good().validate(999),
            Err(ConfigError::BadSampleRate { .. })
        ));
        let mut c = good();
        c.sequence.clear();
        assert_eq!(c.validate(10_000), Err(ConfigError::EmptySequence));
        let mut c = good();
        c.channel_mask = ChannelMask(0x21);
        assert!(matches!(
            c.validate(10_000),
            Err(ConfigError::BadChannelMask { mask: 0x21 })
        ));
    }

    #[test]
    fn enum_wire_values_are_declaration_indices() {
        assert_eq!(LineState::High.code(), LineState::High as u8);
        assert_eq!(CommandKind::ALL[7], CommandKind::Heartbeat);
        assert_eq!(FaultCode::ValveDriver as u8, 6);
        assert_eq!(NackReason::Unsupported as u8, 7);
        assert_eq!(RunState::Vented as u8, 4);
    }

    #[test]
    fn sample_counts_reject_odd_or_long_byte_strings() {
        let mut buf = [0u8; 600];
        // byte string of length 3
        let odd = [3u8, 1, 2, 3];
        assert!(postcard::from_bytes::<SampleCounts>(&odd).is_err());
        // 241 counts = 482 bytes: varint 482 = e2 03
        buf[0] = 0xe2;
        buf[1] = 0x03;
        assert!(postcard::from_bytes::<SampleCounts>(&buf[..484]).is_err());
        buf[0] = 0xe0; // 480 bytes = 240 counts
        let ok = postcard::from_bytes::<SampleCounts>(&buf[..482]).unwrap();
        assert_eq!(ok.len(), MAX_BATCH_COUNTS);
    }
}

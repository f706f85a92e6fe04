//! CAN mapping: classic CAN 2.0A frames (11-bit identifiers, ≤ 8 data
//! bytes). Every message has a fixed layout described in `pumpbench.dbc`;
//! CAN frames are already delimited and checksummed, so there is no COBS and
//! no extra CRC.
//!
//! All multi-byte fields are little-endian (DBC byte order `@1`, "Intel").
//! Unit times are 48-bit (≈ 8.9 years of uptime). Messages that need more
//! than 8 bytes are sent as *parts* with consecutive identifiers in
//! ascending order, so a priority-ordered transmit queue cannot reorder
//! them; the last part completes the message. Sample batches use one header
//! pair and numbered data frames.
//!
//! | id | name | dir | DLC | layout (byte offsets) |
//! | --- | --- | --- | --- | --- |
//! | 0x010 | VENT | h→u | 0 | — |
//! | 0x018 | FAULT | u→h | 8 | 0–5 t_unit_us, 6 code, 7 detail |
//! | 0x020 | STOP | h→u | 0 | — |
//! | 0x040 | SCHEDULE_LINES | h→u | 7 | 0–5 at_us, 6 lines |
//! | 0x041 | SET_LINES_NOW | h→u | 1 | 0 lines |
//! | 0x042 | START | h→u | 7 | 0–5 at_us (0 when now), 6 mode (0 now, 1 at) |
//! | 0x048 | STEP_EVENT | u→h | 8 | 0–5 t_edge_us, 6 step_index, 7 lines (part 1/2) |
//! | 0x049 | STEP_EVENT_CYCLE | u→h | 4 | 0–3 cycle_index (part 2/2) |
//! | 0x050 | ACK | u→h | 1 | 0 command |
//! | 0x051 | NACK | u→h | 2 | 0 command, 1 reason |
//! | 0x060 | HEARTBEAT | h→u | 4 | 0–3 counter |
//! | 0x068 | STATUS | u→h | 8 | 0–5 t_unit_us, 6 state, 7 queued_commands (part 1/2) |
//! | 0x069 | STATUS_HEARTBEAT | u→h | 4 | 0–3 heartbeat_counter (part 2/2) |
//! | 0x070 | HELLO | h→u | 2 | 0–1 protocol_version |
//! | 0x078 | HELLO_REPLY | u→h | 8 | 0–1 protocol_version, 2–4 firmware major/minor/patch, 5 channel_count, 6 adc_bits, 7 flags (part 1/2) |
//! | 0x079 | HELLO_REPLY_CAPS | u→h | 6 | 0–3 max_sample_rate_hz, 4 max_sequence_steps, 5 schedule_queue_len (part 2/2) |
//! | 0x080 | CFG_P0_A | h→u | 8 | 0–3 p0_v1_pa, 4–7 p0_c_pa (i32) |
//! | 0x081 | CFG_P0_B | h→u | 8 | 0–3 p0_v2_pa, 4–7 pressure_limit_pa (i32) |
//! | 0x082 | CFG_TIMING | h→u | 8 | 0–3 sample_rate_hz, 4–7 step_period_us |
//! | 0x083 | CFG_SEQ | h→u | 8 | 0 first_step, 1–7 up to 7 steps as line bytes, unused = 0xFF |
//! | 0x084 | CFG_COMMIT | h→u | 8 | 0 channel_mask, 1 step_count, 2–3 samples_per_batch, 4–7 heartbeat_timeout_ms |
//! | 0x300 | SAMPLE_HEADER | u→h | 8 | 0–5 t_first_us, 6 channel_count, 7 count_total |
//! | 0x301 | SAMPLE_INFO | u→h | 8 | 0–3 sequence, 4–7 sample_period_us |
//! | 0x302 | SAMPLE_DATA | u→h | 8 | 0 sequence & 0xFF, 1 frame_index, 2–7 three counts (u16), unused = 0 |
//!
//! A "lines" byte packs [`LineStates`]: bits 0–1 V1, 2–3 C, 4–5 V2
//! (0 low, 1 high, 2 vented). HELLO_REPLY flags: bit 0 has_can, bit 1
//! has_serial, bit 2 has_line_pressure_sensors.

use crate::msg::*;

/// Identifiers of every frame (lower = higher bus priority).
pub mod ids {
    /// Vent all lines (host → unit). Highest priority.
    pub const VENT: u16 = 0x010;
    /// Fault report (unit → host).
    pub const FAULT: u16 = 0x018;
    /// Stop (host → unit).
    pub const STOP: u16 = 0x020;
    /// Scheduled line command (host → unit).
    pub const SCHEDULE_LINES: u16 = 0x040;
    /// Immediate line command (host → unit).
    pub const SET_LINES_NOW: u16 = 0x041;
    /// Start (host → unit).
    pub const START: u16 = 0x042;
    /// Step event, part 1 (unit → host).
    pub const STEP_EVENT: u16 = 0x048;
    /// Step event, part 2: cycle index (unit → host).
    pub const STEP_EVENT_CYCLE: u16 = 0x049;
    /// Ack (unit → host).
    pub const ACK: u16 = 0x050;
    /// Nack (unit → host).
    pub const NACK: u16 = 0x051;
    /// Heartbeat (host → unit).
    pub const HEARTBEAT: u16 = 0x060;
    /// Status, part 1 (unit → host).
    pub const STATUS: u16 = 0x068;
    /// Status, part 2: heartbeat counter (unit → host).
    pub const STATUS_HEARTBEAT: u16 = 0x069;
    /// Hello (host → unit).
    pub const HELLO: u16 = 0x070;
    /// Hello reply, part 1 (unit → host).
    pub const HELLO_REPLY: u16 = 0x078;
    /// Hello reply, part 2: capabilities (unit → host).
    pub const HELLO_REPLY_CAPS: u16 = 0x079;
    /// Configure: p0 of V1 and C (host → unit), first part.
    pub const CFG_P0_A: u16 = 0x080;
    /// Configure: p0 of V2 and the pressure limit.
    pub const CFG_P0_B: u16 = 0x081;
    /// Configure: sample rate and step period.
    pub const CFG_TIMING: u16 = 0x082;
    /// Configure: up to 7 sequence steps (repeated).
    pub const CFG_SEQ: u16 = 0x083;
    /// Configure: the rest; completes the configuration.
    pub const CFG_COMMIT: u16 = 0x084;
    /// Sample batch header: time and sizes (unit → host).
    pub const SAMPLE_HEADER: u16 = 0x300;
    /// Sample batch header: sequence and period.
    pub const SAMPLE_INFO: u16 = 0x301;
    /// Sample batch data frame (repeated).
    pub const SAMPLE_DATA: u16 = 0x302;

    /// Every identifier sent host → unit.
    pub const HOST_TO_UNIT: [u16; 12] = [
        VENT,
        STOP,
        SCHEDULE_LINES,
        SET_LINES_NOW,
        START,
        HEARTBEAT,
        HELLO,
        CFG_P0_A,
        CFG_P0_B,
        CFG_TIMING,
        CFG_SEQ,
        CFG_COMMIT,
    ];
    /// Every identifier sent unit → host.
    pub const UNIT_TO_HOST: [u16; 12] = [
        FAULT,
        STEP_EVENT,
        STEP_EVENT_CYCLE,
        ACK,
        NACK,
        STATUS,
        STATUS_HEARTBEAT,
        HELLO_REPLY,
        HELLO_REPLY_CAPS,
        SAMPLE_HEADER,
        SAMPLE_INFO,
        SAMPLE_DATA,
    ];
}

/// Header frames (SAMPLE_HEADER, SAMPLE_INFO) per sample batch.
pub const SAMPLE_HEADER_FRAMES: usize = 2;
/// Counts carried by one SAMPLE_DATA frame.
pub const COUNTS_PER_DATA_FRAME: usize = 3;
/// Largest number of frames one message needs (a full sample batch).
pub const MAX_FRAMES_PER_MESSAGE: usize = can_frames_per_batch(MAX_BATCH_COUNTS);
/// Largest unit time representable on CAN (48 bits).
pub const MAX_CAN_TIME_US: u64 = (1 << 48) - 1;
/// Steps carried by one CFG_SEQ frame.
pub const STEPS_PER_SEQ_FRAME: usize = 7;
/// Filler for unused step bytes in CFG_SEQ.
pub const UNUSED_STEP: u8 = 0xFF;

/// Frames needed on CAN for one batch of `counts` counts.
pub const fn can_frames_per_batch(counts: usize) -> usize {
    SAMPLE_HEADER_FRAMES + counts.div_ceil(COUNTS_PER_DATA_FRAME)
}

/// An 11-bit standard identifier (checked `< 0x800`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct CanId(u16);

impl CanId {
    /// `None` when `raw` ≥ 0x800.
    pub const fn new(raw: u16) -> Option<CanId> {
        if raw < 0x800 {
            Some(CanId(raw))
        } else {
            None
        }
    }

    /// The raw identifier.
    pub const fn raw(self) -> u16 {
        self.0
    }
}

/// A classic CAN data frame with a standard identifier.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: CanId,
    len: u8,
    data: [u8; 8],
}

impl core::fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "CanFrame({:#05x} [", self.id.0)?;
        for b in self.data() {
            write!(f, "{b:02x}")?;
        }
        write!(f, "])")
    }
}

impl CanFrame {
    /// A frame; `None` when `data` is longer than 8 bytes.
    pub fn new(id: CanId, data: &[u8]) -> Option<CanFrame> {
        let mut buf = [0u8; 8];
        buf.get_mut(..data.len())?.copy_from_slice(data);
        Some(CanFrame {
            id,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// The identifier.
    pub const fn id(&self) -> CanId {
        self.id
    }

    /// The data length code (0–8).
    pub const fn dlc(&self) -> u8 {
        self.len
    }

    /// The data bytes.
    pub fn data(&self) -> &[u8] {
        self.data.get(..usize::from(self.len)).unwrap_or(&[])
    }

    fn raw(id: u16, len: u8, data: [u8; 8]) -> CanFrame {
        CanFrame {
            id: CanId(id & 0x7FF),
            len,
            data,
        }
    }
}

/// The frames of one message, in sending order.
#[derive(Clone)]
pub struct CanFrames {
    frames: [CanFrame; MAX_FRAMES_PER_MESSAGE],
    len: usize,
}

impl core::fmt::Debug for CanFrames {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_list().entries(self.as_slice()).finish()
    }
}

impl CanFrames {
    fn new() -> Self {
        CanFrames {
            frames: [CanFrame::raw(0, 0, [0; 8]); MAX_FRAMES_PER_MESSAGE],
            len: 0,
        }
    }

    fn push(&mut self, frame: CanFrame) {
        if let Some(slot) = self.frames.get_mut(self.len) {
            *slot = frame;
            self.len += 1;
        }
    }

    /// The frames.
    pub fn as_slice(&self) -> &[CanFrame] {
        self.frames.get(..self.len).unwrap_or(&[])
    }
}

impl<'a> IntoIterator for &'a CanFrames {
    type Item = &'a CanFrame;
    type IntoIter = core::slice::Iter<'a, CanFrame>;
    fn into_iter(self) -> Self::IntoIter {
        self.as_slice().iter()
    }
}

/// Why a message cannot be put on CAN.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum CanEncodeError {
    /// A field is too large for its CAN layout (only unit times, 48 bits).
    #[error("{field} = {value} exceeds the CAN layout's maximum {max}")]
    OutOfRange {
        /// The field.
        field: &'static str,
        /// Its value.
        value: u64,
        /// The largest value the layout holds.
        max: u64,
    },
}

/// Why received CAN frames did not make a message. Each error drops only the
/// message it names; the reassembler is ready for the next one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum CanDecodeError {
    /// The identifier is not in the map (for this direction).
    #[error("identifier {id:#05x} is not a frame of this direction")]
    UnknownId {
        /// The identifier.
        id: u16,
    },
    /// The frame has the wrong data length.
    #[error("frame {id:#05x} has {got} data bytes, expected {expected}")]
    BadLength {
        /// The identifier.
        id: u16,
        /// The layout's DLC.
        expected: u8,
        /// The frame's DLC.
        got: u8,
    },
    /// A field holds a value outside its range (e.g. line code 3, an unknown
    /// enum index).
    #[error("frame {id:#05x}: invalid value {value} in {field}")]
    BadValue {
        /// The identifier.
        id: u16,
        /// The field.
        field: &'static str,
        /// The raw value.
        value: u32,
    },
    /// A part of a multi-frame message arrived without the parts before it
    /// (a frame was lost); the partial message was dropped.
    #[error("frame {id:#05x} arrived out of sequence; partial message dropped")]
    OutOfSequence {
        /// The identifier of the frame that revealed the gap.
        id: u16,
    },
    /// A sample data frame is missing: the batch was dropped.
    #[error("sample batch {sequence_lo}: expected data frame {expected}, got {got}")]
    MissingSampleFrame {
        /// Low byte of the batch sequence.
        sequence_lo: u8,
        /// Expected frame index.
        expected: u8,
        /// Received frame index (or the frame that started a new batch).
        got: u8,
    },
}

/// Counters kept by a [`Reassembler`] (wrapping).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CanStats {
    /// Messages completed.
    pub messages_ok: u32,
    /// Frames ignored because they belong to the other direction.
    pub ignored_frames: u32,
    /// Errors of any kind.
    pub errors: u32,
    /// Sample batches lost to a missing frame.
    pub lost_batches: u32,
}

// ---- byte helpers ----

fn put(data: &mut [u8; 8], at: usize, bytes: &[u8]) {
    if let Some(dst) = data.get_mut(at..at + bytes.len()) {
        dst.copy_from_slice(bytes);
    }
}

fn time48(field: &'static str, t: UnitMicros) -> Result<[u8; 6], CanEncodeError> {
    if t.0 > MAX_CAN_TIME_US {
        return Err(CanEncodeError::OutOfRange {
            field,
            value: t.0,
            max: MAX_CAN_TIME_US,
        });
    }
    let b = t.0.to_le_bytes();
    Ok([b[0], b[1], b[2], b[3], b[4], b[5]])
}

fn get_u8(d: &[u8; 8], at: usize) -> u8 {
    d.get(at).copied().unwrap_or(0)
}

fn get_u16(d: &[u8; 8], at: usize) -> u16 {
    u16::from_le_bytes([get_u8(d, at), get_u8(d, at + 1)])
}

fn get_u32(d: &[u8; 8], at: usize) -> u32 {
    u32::from_le_bytes([
        get_u8(d, at),
        get_u8(d, at + 1),
        get_u8(d, at + 2),
        get_u8(d, at + 3),
    ])
}

fn get_time48(d: &[u8; 8], at: usize) -> UnitMicros {
    let mut b = [0u8; 8];
    for (i, slot) in b.iter_mut().take(6).enumerate() {
        *slot = get_u8(d, at + i);
    }
    UnitMicros(u64::from_le_bytes(b))
}

fn enum_index<T: Copy>(
    table: &[T],
    id: u16,
    field: &'static str,
    raw: u8,
) -> Result<T, CanDecodeError> {
    table
        .get(usize::from(raw))
        .copied()
        .ok_or(CanDecodeError::BadValue {
            id,
            field,
            value: u32::from(raw),
        })
}

fn lines_from(id: u16, raw: u8) -> Result<LineStates, CanDecodeError> {
    LineStates::from_packed(raw).ok_or(CanDecodeError::BadValue {
        id,
        field: "lines",
        value: u32::from(raw),
    })
}

/// Wire order of [`NackReason`].
pub const NACK_REASONS: [NackReason; 8] = [
    NackReason::UnsupportedVersion,
    NackReason::InvalidConfig,
    NackReason::NotConfigured,
    NackReason::PressureLimit,
    NackReason::ScheduleInPast,
    NackReason::QueueFull,
    NackReason::Busy,
    NackReason::Unsupported,
];
/// Wire order of [`RunState`].
pub const RUN_STATES: [RunState; 5] = [
    RunState::Unconfigured,
    RunState::Idle,
    RunState::Armed,
    RunState::Running,
    RunState::Vented,
];
/// Wire order of [`FaultCode`].
pub const FAULT_CODES: [FaultCode; 7] = [
    FaultCode::WatchdogVent,
    FaultCode::OverPressure,
    FaultCode::AdcOverrun,
    FaultCode::UnknownCommand,
    FaultCode::FrameError,
    FaultCode::ScheduleMissed,
    FaultCode::ValveDriver,
];

fn index_of<T: PartialEq>(table: &[T], v: &T) -> u8 {
    table.iter().position(|x| x == v).unwrap_or(0) as u8
}

// ---- encoders ----

fn frame(id: u16, len: u8, data: [u8; 8]) -> CanFrame {
    CanFrame::raw(id, len, data)
}

/// Encodes a host → unit message into CAN frames (send in order).
pub fn encode_host(msg: &HostMsg) -> Result<CanFrames, CanEncodeError> {
    let mut out = CanFrames::new();
    let mut d = [0u8; 8];
    match msg {
        HostMsg::Vent => out.push(frame(ids::VENT, 0, d)),
        HostMsg::Stop => out.push(frame(ids::STOP, 0, d)),
        HostMsg::ScheduleLines { at_us, lines } => {
            put(&mut d, 0, &time48("at_us", *at_us)?);
            d[6] = lines.packed();
            out.push(frame(ids::SCHEDULE_LINES, 7, d));
        }
        HostMsg::SetLinesNow { lines } => {
            d[0] = lines.packed();
            out.push(frame(ids::SET_LINES_NOW, 1, d));
        }
        HostMsg::Start { start } => {
            if let StartTime::At(t) = start {
                put(&mut d, 0, &time48("at_us", *t)?);
                d[6] = 1;
            }
            out.push(frame(ids::START, 7, d));
        }
        HostMsg::Heartbeat { counter } => {
            put(&mut d, 0, &counter.to_le_bytes());
            out.push(frame(ids::HEARTBEAT, 4, d));
        }
        HostMsg::Hello { protocol_version } => {
            put(&mut d, 0, &protocol_version.to_le_bytes());
            out.push(frame(ids::HELLO, 2, d));
        }
        HostMsg::Configure(cfg) => {
            let [v1, c, v2] = cfg.p0_pa;
            put(&mut d, 0, &v1.to_le_bytes());
            put(&mut d, 4, &c.to_le_bytes());
            out.push(frame(ids::CFG_P0_A, 8, d));
            d = [0; 8];
            put(&mut d, 0, &v2.to_le_bytes());
            put(&mut d, 4, &cfg.pressure_limit_pa.to_le_bytes());
            out.push(frame(ids::CFG_P0_B, 8, d));
            d = [0; 8];
            put(&mut d, 0, &cfg.sample_rate_hz.to_le_bytes());
            put(&mut d, 4, &cfg.step_period_us.to_le_bytes());
            out.push(frame(ids::CFG_TIMING, 8, d));
            for (chunk_index, chunk) in cfg.sequence.chunks(STEPS_PER_SEQ_FRAME).enumerate() {
                d = [UNUSED_STEP; 8];
                d[0] = (chunk_index * STEPS_PER_SEQ_FRAME) as u8;
                for (slot, step) in d.iter_mut().skip(1).zip(chunk) {
                    *slot = step.packed();
                }
                out.push(frame(ids::CFG_SEQ, 8, d));
            }
            d = [0; 8];
            d[0] = cfg.channel_mask.0;
            d[1] = cfg.sequence.len() as u8;
            put(&mut d, 2, &cfg.samples_per_batch.to_le_bytes());
            put(&mut d, 4, &cfg.heartbeat_timeout_ms.to_le_bytes());
            out.push(frame(ids::CFG_COMMIT, 8, d));
        }
    }
    Ok(out)
}

/// Encodes a unit → host message into CAN frames (send in order, frames of
/// one identifier through a FIFO).
pub fn encode_unit(msg: &UnitMsg) -> Result<CanFrames, CanEncodeError> {
    let mut out = CanFrames::new();
    let mut d = [0u8; 8];
    match msg {
        UnitMsg::Fault {
            t_unit_us,
            code,
            detail,
        } => {
            put(&mut d, 0, &time48("t_unit_us", *t_unit_us)?);
            d[6] = index_of(&FAULT_CODES, code);
            d[7] = *detail;
            out.push(frame(ids::FAULT, 8, d));
        }
        UnitMsg::StepEvent {
            step_index,
            cycle_index,
            t_edge_us,
            lines,
        } => {
            put(&mut d, 0, &time48("t_edge_us", *t_edge_us)?);
            d[6] = *step_index;
            d[7] = lines.packed();
            out.push(frame(ids::STEP_EVENT, 8, d));
            d = [0; 8];
            put(&mut d, 0, &cycle_index.to_le_bytes());
            out.push(frame(ids::STEP_EVENT_CYCLE, 4, d));
        }
        UnitMsg::Ack { command } => {
            d[0] = index_of(&CommandKind::ALL, command);
            out.push(frame(ids::ACK, 1, d));
        }
        UnitMsg::Nack { command, reason } => {
            d[0] = index_of(&CommandKind::ALL, command);
            d[1] = index_of(&NACK_REASONS, reason);
            out.push(frame(ids::NACK, 2, d));
        }
        UnitMsg::Status {
            t_unit_us,
            state,
            heartbeat_counter,
            queued_commands,
        } => {
            put(&mut d, 0, &time48("t_unit_us", *t_unit_us)?);
            d[6] = index_of(&RUN_STATES, state);
            d[7] = *queued_commands;
            out.push(frame(ids::STATUS, 8, d));
            d = [0; 8];
            put(&mut d, 0, &heartbeat_counter.to_le_bytes());
            out.push(frame(ids::STATUS_HEARTBEAT, 4, d));
        }
        UnitMsg::HelloReply {
            protocol_version,
            firmware_version,
            capabilities: caps,
        } => {
            put(&mut d, 0, &protocol_version.to_le_bytes());
            d[2] = firmware_version.major;
            d[3] = firmware_version.minor;
            d[4] = firmware_version.patch;
            d[5] = caps.channel_count;
            d[6] = caps.adc_bits;
            d[7] = u8::from(caps.has_can)
                | u8::from(caps.has_serial) << 1
                | u8::from(caps.has_line_pressure_sensors) << 2;
            out.push(frame(ids::HELLO_REPLY, 8, d));
            d = [0; 8];
            put(&mut d, 0, &caps.max_sample_rate_hz.to_le_bytes());
            d[4] = caps.max_sequence_steps;
            d[5] = caps.schedule_queue_len;
            out.push(frame(ids::HELLO_REPLY_CAPS, 6, d));
        }
        UnitMsg::SampleBatch(batch) => {
            put(&mut d, 0, &time48("t_first_us", batch.t_first_us)?);
            d[6] = batch.channel_count;
            d[7] = batch.counts.len() as u8; // ≤ MAX_BATCH_COUNTS = 240
            out.push(frame(ids::SAMPLE_HEADER, 8, d));
            d = [0; 8];
            put(&mut d, 0, &batch.sequence.to_le_bytes());
            put(&mut d, 4, &batch.sample_period_us.to_le_bytes());
            out.push(frame(ids::SAMPLE_INFO, 8, d));
            let seq_lo = batch.sequence as u8;
            for (index, chunk) in batch
                .counts
                .as_slice()
                .chunks(COUNTS_PER_DATA_FRAME)
                .enumerate()
            {
                d = [0; 8];
                d[0] = seq_lo;
                d[1] = index as u8;
                for (k, count) in chunk.iter().enumerate() {
                    put(&mut d, 2 + 2 * k, &count.to_le_bytes());
                }
                out.push(frame(ids::SAMPLE_DATA, 8, d));
            }
        }
    }
    Ok(out)
}

// ---- reassembly ----

/// Expected DLC of every identifier (both directions).
pub const fn expected_dlc(id: u16) -> Option<u8> {
    Some(match id {
        ids::VENT | ids::STOP => 0,
        ids::SET_LINES_NOW | ids::ACK => 1,
        ids::HELLO | ids::NACK => 2,
        ids::HEARTBEAT | ids::STEP_EVENT_CYCLE | ids::STATUS_HEARTBEAT => 4,
        ids::HELLO_REPLY_CAPS => 6,
        ids::SCHEDULE_LINES | ids::START => 7,
        ids::FAULT
        | ids::STEP_EVENT
        | ids::STATUS
        | ids::HELLO_REPLY
        | ids::CFG_P0_A
        | ids::CFG_P0_B
        | ids::CFG_TIMING
        | ids::CFG_SEQ
        | ids::CFG_COMMIT
        | ids::SAMPLE_HEADER
        | ids::SAMPLE_INFO
        | ids::SAMPLE_DATA => 8,
        _ => return None,
    })
}

/// Which side a reassembler is on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Direction {
    HostToUnit,
    UnitToHost,
}

fn direction_of(id: u16) -> Option<Direction> {
    if ids::HOST_TO_UNIT.contains(&id) {
        Some(Direction::HostToUnit)
    } else if ids::UNIT_TO_HOST.contains(&id) {
        Some(Direction::UnitToHost)
    } else {
        None
    }
}

/// A partial two-part message: the first part's data.
#[derive(Clone, Copy, Debug, Default)]
struct Pending {
    first: Option<[u8; 8]>,
}

impl Pending {
    fn take(&mut self, id: u16) -> Result<[u8; 8], CanDecodeError> {
        self.first
            .take()
            .ok_or(CanDecodeError::OutOfSequence { id })
    }
}

#[derive(Clone, Debug, Default)]
struct PendingConfig {
    /// Number of the next expected part: 0 none, 1 after P0_A, 2 after
    /// P0_B, 3 after TIMING (then SEQ frames, then COMMIT).
    stage: u8,
    cfg: UnitConfig,
}

#[derive(Clone, Debug)]
struct PendingBatch {
    /// 0 = idle, 1 = header seen, 2 = info seen.
    stage: u8,
    count_total: u8,
    next_index: u8,
    batch: SampleBatch,
}

/// Sans-IO reassembler for frames arriving at one side: `Reassembler<HostMsg>`
/// runs on the unit, `Reassembler<UnitMsg>` on the host. Frames of the other
/// direction are ignored (counted in [`CanStats::ignored_frames`]).
pub struct Reassembler<M> {
    dir: Direction,
    step: Pending,
    status: Pending,
    hello: Pending,
    config: PendingConfig,
    batch: PendingBatch,
    stats: CanStats,
    _msg: core::marker::PhantomData<fn() -> M>,
}

/// Reassembler on the unit side (receives [`HostMsg`]).
pub type HostMsgReassembler = Reassembler<HostMsg>;
/// Reassembler on the host side (receives [`UnitMsg`]).
pub type UnitMsgReassembler = Reassembler<UnitMsg>;

impl<M> core::fmt::Debug for Reassembler<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Reassembler")
            .field("dir", &self.dir)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl<M> Reassembler<M> {
    fn with_dir(dir: Direction) -> Self {
        Reassembler {
            dir,
            step: Pending::default(),
            status: Pending::default(),
            hello: Pending::default(),
            config: PendingConfig::default(),
            batch: PendingBatch {
                stage: 0,
                count_total: 0,
                next_index: 0,
                batch: SampleBatch {
                    t_first_us: UnitMicros(0),
                    sample_period_us: 0,
                    sequence: 0,
                    channel_count: 0,
                    counts: SampleCounts::new(),
                },
            },
            stats: CanStats::default(),
            _msg: core::marker::PhantomData,
        }
    }

    /// Counters since creation.
    pub fn stats(&self) -> CanStats {
        self.stats
    }

    /// Checks identifier, direction and DLC; `Ok(None)` = ignore the frame.
    fn check(&mut self, frame: &CanFrame) -> Result<Option<[u8; 8]>, CanDecodeError> {
        let id = frame.id().raw();
        let Some(dir) = direction_of(id) else {
            return Err(CanDecodeError::UnknownId { id });
        };
        if dir != self.dir {
            self.stats.ignored_frames = self.stats.ignored_frames.wrapping_add(1);
            return Ok(None);
        }
        let expected = expected_dlc(id).unwrap_or(8);
        if frame.dlc() != expected {
            return Err(CanDecodeError::BadLength {
                id,
                expected,
                got: frame.dlc(),
            });
        }
        Ok(Some(frame.data))
    }

    fn count(&mut self, r: &Result<Option<impl Sized>, CanDecodeError>) {
        match r {
            Ok(Some(_)) => self.stats.messages_ok = self.stats.messages_ok.wrapping_add(1),
            Ok(None) => {}
            Err(e) => {
                self.stats.errors = self.stats.errors.wrapping_add(1);
                if matches!(e, CanDecodeError::MissingSampleFrame { .. }) {
                    self.stats.lost_batches = self.stats.lost_batches.wrapping_add(1);
                }
            }
        }
    }
}

impl Reassembler<HostMsg> {
    /// A reassembler for the unit side.
    pub fn for_unit() -> Self {
        Self::with_dir(Direction::HostToUnit)
    }

    /// Takes one received frame; returns a message when one completes.
    pub fn push(&mut self, frame: &CanFrame) -> Result<Option<HostMsg>, CanDecodeError> {
        let r = self.push_inner(frame);
        self.count(&r);
        r
    }

    fn push_inner(&mut self, frame: &CanFrame) -> Result<Option<HostMsg>, CanDecodeError> {
        let Some(d) = self.check(frame)? else {
            return Ok(None);
        };
        let id = frame.id().raw();
        let msg = match id {
            ids::VENT => HostMsg::Vent,
            ids::STOP => HostMsg::Stop,
            ids::SCHEDULE_LINES => HostMsg::ScheduleLines {
                at_us: get_time48(&d, 0),
                lines: lines_from(id, d[6])?,
            },
            ids::SET_LINES_NOW => HostMsg::SetLinesNow {
                lines: lines_from(id, d[0])?,
            },
            ids::START => {
                let start = match d[6] {
                    0 if get_time48(&d, 0).0 == 0 => StartTime::Now,
                    1 => StartTime::At(get_time48(&d, 0)),
                    mode => {
                        return Err(CanDecodeError::BadValue {
                            id,
                            field: "mode",
                            value: u32::from(mode),
                        })
                    }
                };
                HostMsg::Start { start }
            }
            ids::HEARTBEAT => HostMsg::Heartbeat {
                counter: get_u32(&d, 0),
            },
            ids::HELLO => HostMsg::Hello {
                protocol_version: get_u16(&d, 0),
            },
            _ => return self.push_config(id, &d),
        };
        Ok(Some(msg))
    }

    fn push_config(&mut self, id: u16, d: &[u8; 8]) -> Result<Option<HostMsg>, CanDecodeError> {
        let pc = &mut self.config;
        let out_of_sequence = CanDecodeError::OutOfSequence { id };
        match id {
            ids::CFG_P0_A => {
                pc.cfg = UnitConfig::default();
                pc.cfg.p0_pa[0] = get_u32(d, 0) as i32;
                pc.cfg.p0_pa[1] = get_u32(d, 4) as i32;
                pc.stage = 1;
                Ok(None)
            }
            ids::CFG_P0_B if pc.stage == 1 => {
                pc.cfg.p0_pa[2] = get_u32(d, 0) as i32;
                pc.cfg.pressure_limit_pa = get_u32(d, 4) as i32;
                pc.stage = 2;
                Ok(None)
            }
            ids::CFG_TIMING if pc.stage == 2 => {
                pc.cfg.sample_rate_hz = get_u32(d, 0);
                pc.cfg.step_period_us = get_u32(d, 4);
                pc.stage = 3;
                Ok(None)
            }
            ids::CFG_SEQ if pc.stage == 3 => {
                let expected_first = pc.cfg.sequence.len();
                if usize::from(d[0]) != expected_first || expected_first % STEPS_PER_SEQ_FRAME != 0
                {
                    pc.stage = 0;
                    return Err(out_of_sequence);
                }
                let mut ended = false;
                for &raw in d.iter().skip(1) {
                    if raw == UNUSED_STEP {
                        ended = true;
                        continue;
                    }
                    let bad = CanDecodeError::BadValue {
                        id,
                        field: "step",
                        value: u32::from(raw),
                    };
                    if ended {
                        pc.stage = 0;
                        return Err(bad);
                    }
                    let Some(step) = LineStates::from_packed(raw) else {
                        pc.stage = 0;
                        return Err(bad);
                    };
                    if pc.cfg.sequence.push(step).is_err() {
                        pc.stage = 0;
                        return Err(bad);
                    }
                }
                Ok(None)
            }
            ids::CFG_COMMIT if pc.stage == 3 => {
                pc.stage = 0;
                let step_count = d[1];
                if usize::from(step_count) != pc.cfg.sequence.len() {
                    return Err(out_of_sequence);
                }
                pc.cfg.channel_mask = ChannelMask(d[0]);
                pc.cfg.samples_per_batch = get_u16(d, 2);
                pc.cfg.heartbeat_timeout_ms = get_u32(d, 4);
                Ok(Some(HostMsg::Configure(core::mem::take(&mut pc.cfg))))
            }
            _ => {
                pc.stage = 0;
                Err(out_of_sequence)
            }
        }
    }
}

impl Reassembler<UnitMsg> {
    /// A reassembler for the host side.
    pub fn for_host() -> Self {
        Self::with_dir(Direction::UnitToHost)
    }

    /// Takes one received frame; returns a message when one completes.
    pub fn push(&mut self, frame: &CanFrame) -> Result<Option<UnitMsg>, CanDecodeError> {
        let r = self.push_inner(frame);
        self.count(&r);
        r
    }

    fn push_inner(&mut self, frame: &CanFrame) -> Result<Option<UnitMsg>, CanDecodeError> {
        let Some(d) = self.check(frame)? else {
            return Ok(None);
        };
        let id = frame.id().raw();
        let msg = match id {
            ids::FAULT => UnitMsg::Fault {
                t_unit_us: get_time48(&d, 0),
                code: enum_index(&FAULT_CODES, id, "code", d[6])?,
                detail: d[7],
            },
            ids::ACK => UnitMsg::Ack {
                command: enum_index(&CommandKind::ALL, id, "command", d[0])?,
            },
            ids::NACK => UnitMsg::Nack {
                command: enum_index(&CommandKind::ALL, id, "command", d[0])?,
                reason: enum_index(&NACK_REASONS, id, "reason", d[1])?,
            },
            ids::STEP_EVENT => {
                lines_from(id, d[7])?;
                if self.step.first.replace(d).is_some() {
                    // the previous message's second part never came
                    return Err(CanDecodeError::OutOfSequence { id });
                }
                return Ok(None);
            }
            ids::STEP_EVENT_CYCLE => {
                let first = self.step.take(id)?;
                UnitMsg::StepEvent {
                    step_index: first[6],
                    cycle_index: get_u32(&d, 0),
                    t_edge_us: get_time48(&first, 0),
                    lines: lines_from(ids::STEP_EVENT, first[7])?,
                }
            }
            ids::STATUS => {
                enum_index(&RUN_STATES, id, "state", d[6])?;
                if self.status.first.replace(d).is_some() {
                    // the previous message's second part never came
                    return Err(CanDecodeError::OutOfSequence { id });
                }
                return Ok(None);
            }
            ids::STATUS_HEARTBEAT => {
                let first = self.status.take(id)?;
                UnitMsg::Status {
                    t_unit_us: get_time48(&first, 0),
                    state: enum_index(&RUN_STATES, ids::STATUS, "state", first[6])?,
                    heartbeat_counter: get_u32(&d, 0),
                    queued_commands: first[7],
                }
            }
            ids::HELLO_REPLY => {
                if d[7] & !0b111 != 0 {
                    return Err(CanDecodeError::BadValue {
                        id,
                        field: "flags",
                        value: u32::from(d[7]),
                    });
                }
                if self.hello.first.replace(d).is_some() {
                    // the previous message's second part never came
                    return Err(CanDecodeError::OutOfSequence { id });
                }
                return Ok(None);
            }
            ids::HELLO_REPLY_CAPS => {
                let first = self.hello.take(id)?;
                UnitMsg::HelloReply {
                    protocol_version: get_u16(&first, 0),
                    firmware_version: FirmwareVersion {
                        major: first[2],
                        minor: first[3],
                        patch: first[4],
                    },
                    capabilities: Capabilities {
                        channel_count: first[5],
                        adc_bits: first[6],
                        max_sample_rate_hz: get_u32(&d, 0),
                        max_sequence_steps: d[4],
                        schedule_queue_len: d[5],
                        has_can: first[7] & 1 != 0,
                        has_serial: first[7] & 2 != 0,
                        has_line_pressure_sensors: first[7] & 4 != 0,
                    },
                }
            }
            _ => return self.push_sample(id, &d),
        };
        Ok(Some(msg))
    }

    fn push_sample(&mut self, id: u16, d: &[u8; 8]) -> Result<Option<UnitMsg>, CanDecodeError> {
        let pb = &mut self.batch;
        match id {
            ids::SAMPLE_HEADER => {
                let abandoned = pb.stage != 0;
                let lost = CanDecodeError::MissingSampleFrame {
                    sequence_lo: pb.batch.sequence as u8,
                    expected: pb.next_index,
                    got: 0,
                };
                if usize::from(d[7]) > MAX_BATCH_COUNTS {
                    pb.stage = 0;
                    return Err(CanDecodeError::BadValue {
                        id,
                        field: "count_total",
                        value: u32::from(d[7]),
                    });
                }
                pb.stage = 1;
                pb.count_total = d[7];
                pb.next_index = 0;
                pb.batch.t_first_us = get_time48(d, 0);
                pb.batch.channel_count = d[6];
                pb.batch.counts = SampleCounts::new();
                if abandoned {
                    return Err(lost);
                }
                Ok(None)
            }
            ids::SAMPLE_INFO => {
                if pb.stage != 1 {
                    pb.stage = 0;
                    return Err(CanDecodeError::OutOfSequence { id });
                }
                pb.stage = 2;
                pb.batch.sequence = get_u32(d, 0);
                pb.batch.sample_period_us = get_u32(d, 4);
                Ok(self.finish_batch_if_complete())
            }
            _ => {
                // SAMPLE_DATA
                let expected = pb.next_index;
                if pb.stage != 2 || d[0] != pb.batch.sequence as u8 || d[1] != expected {
                    let err = CanDecodeError::MissingSampleFrame {
                        sequence_lo: d[0],
                        expected,
                        got: d[1],
                    };
                    pb.stage = 0;
                    return Err(err);
                }
                let remaining = usize::from(pb.count_total).saturating_sub(pb.batch.counts.len());
                for k in 0..remaining.min(COUNTS_PER_DATA_FRAME) {
                    // cannot overflow: count_total ≤ MAX_BATCH_COUNTS
                    let _ = pb.batch.counts.push(get_u16(d, 2 + 2 * k));
                }
                pb.next_index = pb.next_index.wrapping_add(1);
                Ok(self.finish_batch_if_complete())
            }
        }
    }

    fn finish_batch_if_complete(&mut self) -> Option<UnitMsg> {
        let pb = &mut self.batch;
        if pb.stage == 2 && pb.batch.counts.len() == usize::from(pb.count_total) {
            pb.stage = 0;
            let batch = core::mem::replace(
                &mut pb.batch,
                SampleBatch {
                    t_first_us: UnitMicros(0),
                    sample_period_us: 0,
                    sequence: 0,
                    channel_count: 0,
                    counts: SampleCounts::new(),
                },
            );
            return Some(UnitMsg::SampleBatch(batch));
        }
        None
    }
}

#[cfg(feature = "embedded-can")]
impl embedded_can::Frame for CanFrame {
    fn new(id: impl Into<embedded_can::Id>, data: &[u8]) -> Option<Self> {
        match id.into() {
            embedded_can::Id::Standard(sid) => CanFrame::new(CanId(sid.as_raw()), data),
            embedded_can::Id::Extended(_) => None,
        }
    }

    fn new_remote(_id: impl Into<embedded_can::Id>, _dlc: usize) -> Option<Self> {
        None // the protocol uses no remote frames
    }

    fn is_extended(&self) -> bool {
        false
    }

    fn is_remote_frame(&self) -> bool {
        false
    }

    fn id(&self) -> embedded_can::Id {
        // CanId is always < 0x800, so this never falls back.
        embedded_can::StandardId::new(self.id.0)
            .unwrap_or(embedded_can::StandardId::ZERO)
            .into()
    }

    fn dlc(&self) -> usize {
        usize::from(self.len)
    }

    fn data(&self) -> &[u8] {
        CanFrame::data(self)
    }
}

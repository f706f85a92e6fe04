//! Links to a control unit: small send/receive traits shared by every transport, so
//! the same service code runs against a real serial port, a pseudo-terminal, a CAN
//! socket, slcan, or memory. Only this module knows tokio-serial and socketcan.
//!
//! A link moves whole protocol messages (`firmware_protocol` types); each transport does
//! its own framing (COBS + CRC frames on byte streams, multi-frame CAN messages on CAN).
//! The in-memory link carries *encoded bytes*, so the codec runs in every test.

use std::fmt;

/// What went wrong on a link, shared by all transports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum LinkErrorKind {
    /// The other end went away (0-byte read, EIO, interface down): reconnect or stop.
    Disconnected,
    /// An I/O error that may be transient.
    Io,
    /// A frame could not be encoded (message too large for the transport).
    Encode,
    /// The configuration needs more bandwidth than the link carries.
    Capacity,
}

/// A link error: a kind plus a human-readable context.
#[derive(Debug, thiserror::Error)]
#[error("{kind:?}: {context}")]
pub struct LinkError {
    /// The kind.
    pub kind: LinkErrorKind,
    /// What was being done, and the underlying error.
    pub context: String,
}

impl LinkError {
    /// Builds an error.
    pub fn new(kind: LinkErrorKind, context: impl fmt::Display) -> Self {
        LinkError {
            kind,
            context: context.to_string(),
        }
    }
}

/// Counters every receiver keeps (never silent about lost data).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkStats {
    /// Messages decoded.
    pub messages: u64,
    /// Frames rejected for a bad CRC.
    pub crc_errors: u64,
    /// Frames that could not be decoded for another reason (oversize, malformed, lost CAN frame).
    pub decode_errors: u64,
    /// Of `decode_errors`, frames dropped for their framing: invalid COBS, too short,
    /// oversize (serial), out-of-order or lost parts (CAN).
    pub framing_errors: u64,
    /// Bytes of dropped serial frames (garbage on the line, damaged frames); CAN: frames
    /// of dropped messages.
    pub garbage_units: u64,
    /// Bytes (or CAN frames) received.
    pub rx_units: u64,
    /// Serial: frames whose body ends with the `0x01` code after a full `0xFF` block, which
    /// the spec's encoder must not append (they still decode; the sender is at fault).
    /// Not serialized (a conformance check's counter, not a link figure).
    #[serde(skip)]
    pub trailing_code_frames: u64,
}

/// Sends messages of type `M`.
#[allow(async_fn_in_trait)]
pub trait MsgTx<M> {
    /// Encodes, frames and sends one message.
    async fn send(&mut self, msg: &M) -> Result<(), LinkError>;
}

/// Receives messages of type `M`.
#[allow(async_fn_in_trait)]
pub trait MsgRx<M> {
    /// Waits for the next decoded message. Corrupted frames are counted in `stats` and
    /// skipped; a hang-up is `LinkErrorKind::Disconnected`.
    async fn recv(&mut self) -> Result<M, LinkError>;
    /// Counters so far.
    fn stats(&self) -> LinkStats;
    /// Takes the first payload bytes (message tags) of the frames dropped since the last
    /// call because they passed the CRC but did not decode, so that a unit can report the
    /// unknown ones (`Fault{UnknownCommand}`, firmware-protocol README, "Serial framing").
    /// Links that cannot tell return nothing.
    fn take_rejected_tags(&mut self) -> Vec<u8> {
        Vec::new()
    }
}

pub mod any;
pub mod can;
pub mod memory;
pub mod raw;
pub mod serial;
pub mod stream;

pub use any::{open_host_link, HostRx, HostTx, LinkSpec};
pub use memory::{memory_link, FaultStats, Faults, FaultyTx, HostEnd, UnitEnd};
pub use stream::{split_stream, StreamRx, StreamTx};

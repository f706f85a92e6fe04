//! The pumpbench control-unit protocol: message types, serial framing and
//! the CAN mapping shared by the host and any firmware.
//!
//! `no_std`, no allocation. The normative specification, including byte
//! layouts and golden vectors, is this crate's `README.md`.
//!
//! ```text
//!  host                                   unit
//!  HostMsg ──encode_frame──► bytes ──► FrameDecoder<HostMsg> ──► HostMsg
//!  UnitMsg ◄── FrameDecoder<UnitMsg> ◄── bytes ◄──encode_frame── UnitMsg
//!  (CAN: can::encode_* ──► CanFrame ──► can::Reassembler)
//! ```
#![no_std]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod can;
pub mod capacity;
mod msg;
pub mod serial;

pub use can::{CanFrame, CanId, HostMsgReassembler, Reassembler, UnitMsgReassembler};
pub use msg::*;
pub use serial::{
    decode_frame, encode_frame, has_trailing_code_after_full_block, DecoderStats, EncodeError,
    Feed, FrameBuf, FrameDecoder, FrameError, HostMsgDecoder, UnitMsgDecoder, MAX_FRAME_SIZE,
    MAX_PAYLOAD_SIZE,
};

/// The protocol version spoken by this crate. Exchanged in
/// [`HostMsg::Hello`] / [`UnitMsg::HelloReply`]; bumped on any change of the
/// wire format (see the Stability section of the README).
pub const PROTOCOL_VERSION: ProtocolVersion = 1;

//! CAN links: a small frame-level trait pair ([`CanFrameTx`] / [`CanFrameRx`])
//! with two transports, SocketCAN ([`socket`]) and slcan USB-CAN adapters
//! ([`slcan`]), and the message layer on top ([`CanMsgTx`] / [`CanMsgRx`])
//! using `firmware_protocol::can` (fixed layouts, multi-frame messages).
//!
//! ```text
//! HostMsg ─encode_host─► CanFrame… ─► CanFrameTx (SocketCAN | slcan) ══ bus ══
//! UnitMsg ◄─Reassembler─ CanFrame… ◄─ CanFrameRx (SocketCAN | slcan) ◄═ bus ══
//! ```
//!
//! On the command line a CAN link is `--can IFACE` (SocketCAN, e.g. `can0`)
//! or `--can slcan:PORT[@BAUD]` (e.g. `slcan:/dev/ttyACM0`), parsed into
//! [`CanSpec`] and opened by [`open_can`].

pub mod slcan;
pub mod socket;

use std::{fmt, marker::PhantomData, str::FromStr};

use firmware_protocol::{
    can::{
        encode_host, encode_unit, CanDecodeError, CanEncodeError, CanFrame, CanFrames, Reassembler,
    },
    HostMsg, UnitMsg,
};
use tokio::io::{ReadHalf, WriteHalf};
use tokio_serial::SerialStream;

use crate::link::{
    serial::{open_port, SerialSpec},
    LinkError, LinkErrorKind, LinkStats, MsgRx, MsgTx,
};

pub use slcan::{open_slcan, SlcanBitrate, SlcanRx, SlcanTx};
pub use socket::{open_socketcan, SocketCanRx, SocketCanTx};

/// Sends single CAN frames.
#[allow(async_fn_in_trait)]
pub trait CanFrameTx {
    /// Sends one classic frame (standard identifier).
    async fn send_frame(&mut self, frame: &CanFrame) -> Result<(), LinkError>;
}

/// Receives single CAN frames.
#[allow(async_fn_in_trait)]
pub trait CanFrameRx {
    /// Waits for the next classic data frame with a standard identifier.
    /// Frames of other kinds are skipped (counted as ignored), unparsable
    /// input is skipped (counted as malformed); a hang-up is
    /// [`LinkErrorKind::Disconnected`].
    async fn recv_frame(&mut self) -> Result<CanFrame, LinkError>;
    /// Counters so far.
    fn rx_stats(&self) -> CanRxStats;
}

/// Frame-level receive counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CanRxStats {
    /// Frames delivered.
    pub frames: u64,
    /// Frames or lines skipped because the protocol does not use them
    /// (extended, remote, error frames; adapter replies).
    pub ignored: u64,
    /// Input dropped as malformed (slcan lines).
    pub malformed: u64,
}

/// Messages that can be put on CAN (one impl per direction).
pub trait CanEncode {
    /// The frames of this message, in sending order.
    fn encode_can(&self) -> Result<CanFrames, CanEncodeError>;
}

impl CanEncode for HostMsg {
    fn encode_can(&self) -> Result<CanFrames, CanEncodeError> {
        encode_host(self)
    }
}

impl CanEncode for UnitMsg {
    fn encode_can(&self) -> Result<CanFrames, CanEncodeError> {
        encode_unit(self)
    }
}

/// Messages that can be reassembled from CAN frames.
pub trait CanDecode: Sized {
    /// A reassembler for the side that receives `Self`.
    fn reassembler() -> Reassembler<Self>;
    /// Pushes one frame.
    fn push(r: &mut Reassembler<Self>, frame: &CanFrame) -> Result<Option<Self>, CanDecodeError>;
}

impl CanDecode for UnitMsg {
    fn reassembler() -> Reassembler<Self> {
        Reassembler::for_host()
    }
    fn push(r: &mut Reassembler<Self>, frame: &CanFrame) -> Result<Option<Self>, CanDecodeError> {
        r.push(frame)
    }
}

impl CanDecode for HostMsg {
    fn reassembler() -> Reassembler<Self> {
        Reassembler::for_unit()
    }
    fn push(r: &mut Reassembler<Self>, frame: &CanFrame) -> Result<Option<Self>, CanDecodeError> {
        r.push(frame)
    }
}

/// Sends messages `M` as CAN frames on `F`.
///
/// Not cancel-safe in the middle of a multi-frame message: a cancelled send
/// leaves a partial message on the bus, which the receiver drops and counts.
pub struct CanMsgTx<F, M> {
    frames: F,
    _msg: PhantomData<fn(&M)>,
}

impl<F: fmt::Debug, M> fmt::Debug for CanMsgTx<F, M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CanMsgTx")
            .field("frames", &self.frames)
            .finish()
    }
}

impl<F, M> CanMsgTx<F, M> {
    /// Wraps a frame sender.
    pub fn new(frames: F) -> Self {
        CanMsgTx {
            frames,
            _msg: PhantomData,
        }
    }

    /// The frame sender.
    pub fn frames_mut(&mut self) -> &mut F {
        &mut self.frames
    }

    /// Gives the frame sender back.
    pub fn into_inner(self) -> F {
        self.frames
    }
}

impl<F: CanFrameTx, M: CanEncode> MsgTx<M> for CanMsgTx<F, M> {
    async fn send(&mut self, msg: &M) -> Result<(), LinkError> {
        let frames = msg
            .encode_can()
            .map_err(|e| LinkError::new(LinkErrorKind::Encode, e))?;
        for frame in &frames {
            self.frames.send_frame(frame).await?;
        }
        Ok(())
    }
}

/// Receives messages `M` from CAN frames on `F`. Cancel-safe (the
/// reassembler lives in `self`).
pub struct CanMsgRx<F, M> {
    frames: F,
    reassembler: Reassembler<M>,
    messages: u64,
    reassembly_errors: u64,
    last_error: Option<CanDecodeError>,
}

impl<F: fmt::Debug, M> fmt::Debug for CanMsgRx<F, M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CanMsgRx")
            .field("frames", &self.frames)
            .field("messages", &self.messages)
            .field("reassembly_errors", &self.reassembly_errors)
            .finish()
    }
}

impl<F: CanFrameRx, M: CanDecode> CanMsgRx<F, M> {
    /// Wraps a frame receiver.
    pub fn new(frames: F) -> Self {
        CanMsgRx {
            frames,
            reassembler: M::reassembler(),
            messages: 0,
            reassembly_errors: 0,
            last_error: None,
        }
    }

    /// Why the most recent message was dropped.
    pub fn last_error(&self) -> Option<CanDecodeError> {
        self.last_error
    }

    /// The reassembler's counters (ignored other-direction frames, lost
    /// batches).
    pub fn reassembler_stats(&self) -> firmware_protocol::can::CanStats {
        self.reassembler.stats()
    }

    /// The frame receiver.
    pub fn frames(&self) -> &F {
        &self.frames
    }
}

impl<F: CanFrameRx, M: CanDecode> MsgRx<M> for CanMsgRx<F, M> {
    async fn recv(&mut self) -> Result<M, LinkError> {
        loop {
            let frame = self.frames.recv_frame().await?;
            match M::push(&mut self.reassembler, &frame) {
                Ok(Some(msg)) => {
                    self.messages += 1;
                    return Ok(msg);
                }
                Ok(None) => {}
                Err(e) => {
                    self.reassembly_errors += 1;
                    self.last_error = Some(e);
                }
            }
        }
    }

    /// `rx_units` counts frames; `decode_errors` counts dropped messages
    /// (lost or bad frames) plus malformed transport input; CAN has no
    /// CRC errors visible here (the controller drops those frames).
    fn stats(&self) -> LinkStats {
        let fs = self.frames.rx_stats();
        LinkStats {
            messages: self.messages,
            crc_errors: 0,
            decode_errors: self.reassembly_errors + fs.malformed,
            framing_errors: self.reassembly_errors,
            garbage_units: fs.malformed,
            rx_units: fs.frames,
            trailing_code_frames: 0,
        }
    }
}

/// The default serial rate for slcan adapters when `@BAUD` is not given
/// (USB CDC adapters ignore it; UART-attached ones commonly use it).
pub const SLCAN_DEFAULT_BAUD: u32 = 115_200;

/// A CAN link as given on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CanSpec {
    /// SocketCAN interface (`can0`, `vcan0`).
    SocketCan {
        /// Interface name.
        iface: String,
    },
    /// slcan adapter on a serial port, opened at 1 Mbit/s CAN.
    Slcan(SerialSpec),
}

impl fmt::Display for CanSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CanSpec::SocketCan { iface } => f.write_str(iface),
            CanSpec::Slcan(s) => write!(f, "slcan:{s}"),
        }
    }
}

/// Why a `--can` value was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum CanSpecError {
    /// Not a valid Linux interface name (1–15 characters, no `/`, `:` or
    /// whitespace).
    #[error("{spec:?} is not a CAN interface name (expected e.g. can0, vcan0, or slcan:/dev/ttyACM0[@BAUD])")]
    BadInterface {
        /// The input.
        spec: String,
    },
    /// The serial part of `slcan:PORT[@BAUD]` is invalid.
    #[error("in {spec:?}: {source}")]
    BadSerial {
        /// The input.
        spec: String,
        /// What is wrong with it.
        source: crate::link::serial::SpecError,
    },
}

impl FromStr for CanSpec {
    type Err = CanSpecError;

    fn from_str(s: &str) -> Result<Self, CanSpecError> {
        if let Some(port) = s.strip_prefix("slcan:") {
            let serial =
                SerialSpec::parse_with_default(port, SLCAN_DEFAULT_BAUD).map_err(|source| {
                    CanSpecError::BadSerial {
                        spec: s.to_string(),
                        source,
                    }
                })?;
            return Ok(CanSpec::Slcan(serial));
        }
        let valid = !s.is_empty()
            && s.len() <= 15
            && s.chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | '@'));
        if !valid {
            return Err(CanSpecError::BadInterface {
                spec: s.to_string(),
            });
        }
        Ok(CanSpec::SocketCan {
            iface: s.to_string(),
        })
    }
}

/// Frame sender of any transport [`open_can`] opens.
#[derive(Debug)]
pub enum AnyCanTx {
    /// SocketCAN.
    SocketCan(SocketCanTx),
    /// slcan on a serial port.
    Slcan(SlcanTx<WriteHalf<SerialStream>>),
}

/// Frame receiver of any transport [`open_can`] opens.
#[derive(Debug)]
pub enum AnyCanRx {
    /// SocketCAN.
    SocketCan(SocketCanRx),
    /// slcan on a serial port.
    Slcan(SlcanRx<ReadHalf<SerialStream>>),
}

impl CanFrameTx for AnyCanTx {
    async fn send_frame(&mut self, frame: &CanFrame) -> Result<(), LinkError> {
        match self {
            AnyCanTx::SocketCan(t) => t.send_frame(frame).await,
            AnyCanTx::Slcan(t) => t.send_frame(frame).await,
        }
    }
}

impl CanFrameRx for AnyCanRx {
    async fn recv_frame(&mut self) -> Result<CanFrame, LinkError> {
        match self {
            AnyCanRx::SocketCan(r) => r.recv_frame().await,
            AnyCanRx::Slcan(r) => r.recv_frame().await,
        }
    }

    fn rx_stats(&self) -> CanRxStats {
        match self {
            AnyCanRx::SocketCan(r) => r.rx_stats(),
            AnyCanRx::Slcan(r) => r.rx_stats(),
        }
    }
}

/// Sender of messages `M` on an opened CAN link.
pub type CanTx<M> = CanMsgTx<AnyCanTx, M>;
/// Receiver of messages `M` on an opened CAN link.
pub type CanRx<M> = CanMsgRx<AnyCanRx, M>;

/// Opens the CAN link `spec` (for the host: `open_can::<HostMsg, UnitMsg>`).
/// slcan adapters get the `C`/`S8`/`O` handshake.
pub async fn open_can<Tx, Rx: CanDecode>(
    spec: &CanSpec,
) -> Result<(CanTx<Tx>, CanRx<Rx>), LinkError> {
    let (tx, rx) = match spec {
        CanSpec::SocketCan { iface } => {
            let (tx, rx) = open_socketcan(iface)?;
            (AnyCanTx::SocketCan(tx), AnyCanRx::SocketCan(rx))
        }
        CanSpec::Slcan(serial) => {
            let port = open_port(serial)?;
            let (tx, rx) = open_slcan(port, SlcanBitrate::MBIT_1).await?;
            (AnyCanTx::Slcan(tx), AnyCanRx::Slcan(rx))
        }
    };
    Ok((CanMsgTx::new(tx), CanMsgRx::new(rx)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_can_specs() {
        assert_eq!(
            "can0".parse::<CanSpec>().unwrap(),
            CanSpec::SocketCan {
                iface: "can0".into()
            }
        );
        assert_eq!(
            "slcan:/dev/ttyACM0".parse::<CanSpec>().unwrap(),
            CanSpec::Slcan(SerialSpec {
                path: "/dev/ttyACM0".into(),
                baud: SLCAN_DEFAULT_BAUD
            })
        );
        assert_eq!(
            "slcan:/dev/ttyUSB1@921600".parse::<CanSpec>().unwrap(),
            CanSpec::Slcan(SerialSpec {
                path: "/dev/ttyUSB1".into(),
                baud: 921_600
            })
        );
        for bad in [
            "",
            "slcan:",
            "slcan:@9600",
            "/dev/ttyUSB0",
            "a-very-long-interface",
            "slcn:/dev/x",
            "can 0",
        ] {
            assert!(bad.parse::<CanSpec>().is_err(), "{bad:?}");
        }
        let s: CanSpec = "slcan:/dev/ttyACM0@500000".parse().unwrap();
        assert_eq!(s.to_string().parse::<CanSpec>().unwrap(), s);
    }
}

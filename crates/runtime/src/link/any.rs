//! One host-side link type over every transport (memory, serial, SocketCAN and slcan), so
//! the session is called once whatever the link. A new transport adds a variant here.

use crate::link::{
    can::{open_can, CanRx, CanSpec, CanTx},
    memory::HostEnd,
    serial::{open_serial, SerialRx, SerialSpec, SerialTx},
    LinkError, LinkStats, MsgRx, MsgTx,
};
use firmware_protocol::{HostMsg, UnitMsg};

/// Where a host link goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkSpec {
    /// The built-in simulated unit, in memory.
    Memory,
    /// A serial port (`PORT[@BAUD]`).
    Serial(SerialSpec),
    /// SocketCAN or slcan.
    Can(CanSpec),
}

impl std::fmt::Display for LinkSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkSpec::Memory => f.write_str("sim"),
            LinkSpec::Serial(s) => write!(f, "serial:{s}"),
            LinkSpec::Can(c) => write!(f, "can:{c}"),
        }
    }
}

/// The sending half of any host link.
pub enum HostTx {
    /// In memory.
    Memory(<HostEnd as Halves>::Tx),
    /// Serial.
    Serial(SerialTx<HostMsg>),
    /// CAN.
    Can(CanTx<HostMsg>),
}

/// The receiving half of any host link.
pub enum HostRx {
    /// In memory.
    Memory(<HostEnd as Halves>::Rx),
    /// Serial.
    Serial(SerialRx<UnitMsg>),
    /// CAN.
    Can(CanRx<UnitMsg>),
}

/// The two halves of a link end.
pub trait Halves {
    /// Sender.
    type Tx;
    /// Receiver.
    type Rx;
}

impl<T, R> Halves for (T, R) {
    type Tx = T;
    type Rx = R;
}

impl HostTx {
    /// Wraps an in-memory host end.
    pub fn memory(end: HostEnd) -> (HostTx, HostRx) {
        (HostTx::Memory(end.0), HostRx::Memory(end.1))
    }
}

/// Opens a serial or CAN link (not [`LinkSpec::Memory`]: that one is made with its unit).
pub async fn open_host_link(spec: &LinkSpec) -> Result<(HostTx, HostRx), LinkError> {
    match spec {
        LinkSpec::Memory => Err(LinkError::new(
            crate::link::LinkErrorKind::Disconnected,
            "an in-memory link cannot be opened again",
        )),
        LinkSpec::Serial(s) => {
            let (tx, rx) = open_serial::<HostMsg, UnitMsg>(s)?;
            Ok((HostTx::Serial(tx), HostRx::Serial(rx)))
        }
        LinkSpec::Can(c) => {
            let (tx, rx) = open_can::<HostMsg, UnitMsg>(c).await?;
            Ok((HostTx::Can(tx), HostRx::Can(rx)))
        }
    }
}

impl MsgTx<HostMsg> for HostTx {
    async fn send(&mut self, msg: &HostMsg) -> Result<(), LinkError> {
        match self {
            HostTx::Memory(t) => t.send(msg).await,
            HostTx::Serial(t) => t.send(msg).await,
            HostTx::Can(t) => t.send(msg).await,
        }
    }
}

impl MsgRx<UnitMsg> for HostRx {
    async fn recv(&mut self) -> Result<UnitMsg, LinkError> {
        match self {
            HostRx::Memory(r) => r.recv().await,
            HostRx::Serial(r) => r.recv().await,
            HostRx::Can(r) => r.recv().await,
        }
    }

    fn stats(&self) -> LinkStats {
        match self {
            HostRx::Memory(r) => r.stats(),
            HostRx::Serial(r) => r.stats(),
            HostRx::Can(r) => r.stats(),
        }
    }
}

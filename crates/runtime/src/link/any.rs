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

impl LinkSpec {
    /// The flag that names this link on `pumpbench run`'s command line (the run's
    /// refusals name it).
    pub fn flag(&self) -> &'static str {
        match self {
            LinkSpec::Memory => "--sim",
            LinkSpec::Serial(_) => "--serial",
            LinkSpec::Can(_) => "--can",
        }
    }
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

/// A configuration a link cannot carry: its samples would take more than 80 % of the
/// link's capacity (the rest is for step events, status and heartbeats).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum CapacityError {
    /// A serial link's bytes per second.
    #[error("{channels} channels at {rate_hz} Hz need {need} B/s on the wire; {baud} baud carries {have} B/s (at most 80 % usable): lower --sample-rate-hz or raise the baud rate")]
    Serial {
        /// Channels sampled.
        channels: u8,
        /// Sample rate, Hz.
        rate_hz: u32,
        /// Bytes per second the samples need.
        need: u64,
        /// The link's baud rate.
        baud: u32,
        /// Bytes per second it carries.
        have: u64,
    },
    /// Classic CAN's frames per second.
    #[error("{channels} channels at {rate_hz} Hz need {need} CAN frames/s; classic CAN at 1 Mbit/s carries {have} (at most 80 % usable): lower --sample-rate-hz")]
    Can {
        /// Channels sampled.
        channels: u8,
        /// Sample rate, Hz.
        rate_hz: u32,
        /// Frames per second the samples need.
        need: u64,
        /// Frames per second the bus carries.
        have: u64,
    },
}

impl LinkSpec {
    /// Refuses `channels` sampled at `rate_hz` in batches of `per_batch` when the samples
    /// would take more than 80 % of the link's capacity (`firmware_protocol::capacity`).
    pub fn check_capacity(
        &self,
        channels: u8,
        rate_hz: u32,
        per_batch: u16,
    ) -> Result<(), CapacityError> {
        use firmware_protocol::capacity::{
            can_frames_per_s, can_link_frames_per_s, serial_bytes_per_s, serial_link_bytes_per_s,
        };
        match self {
            LinkSpec::Memory => Ok(()),
            LinkSpec::Serial(s) => {
                let need = serial_bytes_per_s(channels, rate_hz, per_batch);
                let have = u64::from(serial_link_bytes_per_s(s.baud));
                if need * 5 > have * 4 {
                    return Err(CapacityError::Serial {
                        channels,
                        rate_hz,
                        need,
                        baud: s.baud,
                        have,
                    });
                }
                Ok(())
            }
            LinkSpec::Can(_) => {
                let need = can_frames_per_s(channels, rate_hz, per_batch);
                let have = u64::from(can_link_frames_per_s(1_000_000));
                if need * 5 > have * 4 {
                    return Err(CapacityError::Can {
                        channels,
                        rate_hz,
                        need,
                        have,
                    });
                }
                Ok(())
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Each link's limit against `firmware_protocol::capacity` (5 channels, batches of 40):
    /// the last rate under 80 % passes, the first over it is refused with the figures.
    #[test]
    fn the_capacity_check_refuses_what_the_link_cannot_carry() {
        use firmware_protocol::capacity::{
            can_frames_per_s, can_link_frames_per_s, serial_bytes_per_s, serial_link_bytes_per_s,
        };
        let serial =
            LinkSpec::Serial(SerialSpec::parse_with_default("/dev/ttyUSB0", 921_600).unwrap());
        let have = u64::from(serial_link_bytes_per_s(921_600));
        let ok = |rate: u32| serial_bytes_per_s(5, rate, 40) * 5 <= have * 4;
        let first_refused = (1..=20_000)
            .find(|&r| !ok(r))
            .expect("a rate the serial link cannot carry");
        assert!(serial.check_capacity(5, first_refused - 1, 40).is_ok());
        let e = serial.check_capacity(5, first_refused, 40).unwrap_err();
        assert!(
            matches!(e, CapacityError::Serial { baud: 921_600, rate_hz, .. } if rate_hz == first_refused)
        );
        assert!(e.to_string().contains("921600 baud"), "{e}");

        let can = LinkSpec::Can("vcan0".parse().unwrap());
        let have = u64::from(can_link_frames_per_s(1_000_000));
        let ok = |rate: u32| can_frames_per_s(5, rate, 40) * 5 <= have * 4;
        let first_refused = (1..=20_000)
            .find(|&r| !ok(r))
            .expect("a rate CAN cannot carry");
        assert!(can.check_capacity(5, first_refused - 1, 40).is_ok());
        let e = can.check_capacity(5, first_refused, 40).unwrap_err();
        assert!(matches!(e, CapacityError::Can { .. }), "{e}");
        assert!(e.to_string().contains("CAN frames/s"), "{e}");

        assert!(LinkSpec::Memory.check_capacity(5, 20_000, 40).is_ok());
    }
}

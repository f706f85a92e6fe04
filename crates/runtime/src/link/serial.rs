//! Serial ports (USB-serial adapters, UARTs, pseudo-terminals) carrying the
//! serial framing of [`crate::link::stream`].
//!
//! ```text
//! "PORT[@BAUD]" ──parse──► SerialSpec ──open──► SerialStream ──split_stream──► (StreamTx, StreamRx)
//! ```
//!
//! The port is opened 8N1 without flow control, exclusively (a second open of
//! the same path fails). Any baud rate the driver accepts can be used; a
//! pseudo-terminal accepts and ignores it.

use std::{fmt, str::FromStr};

use tokio::io::{ReadHalf, WriteHalf};
use tokio_serial::{SerialPortBuilderExt, SerialPortType, SerialStream};

use crate::link::{
    stream::{split_stream, StreamRx, StreamTx},
    LinkError, LinkErrorKind,
};

/// The protocol's recommended UART rate (firmware-protocol README).
pub const DEFAULT_BAUD: u32 = 921_600;

/// Sender half of an open serial port.
pub type SerialTx<M> = StreamTx<WriteHalf<SerialStream>, M>;
/// Receiver half of an open serial port.
pub type SerialRx<M> = StreamRx<ReadHalf<SerialStream>, M>;

/// A serial port to open: path and baud rate, written `PORT[@BAUD]`
/// (`/dev/ttyUSB0`, `/dev/ttyACM0@115200`, `COM3@921600`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SerialSpec {
    /// Device path.
    pub path: String,
    /// Baud rate (bits per second).
    pub baud: u32,
}

impl SerialSpec {
    /// A port at [`DEFAULT_BAUD`].
    pub fn new(path: impl Into<String>) -> Self {
        SerialSpec {
            path: path.into(),
            baud: DEFAULT_BAUD,
        }
    }
}

impl fmt::Display for SerialSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}@{}", self.path, self.baud)
    }
}

/// Why a `PORT[@BAUD]` string was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SpecError {
    /// No port path before `@` (or an empty string).
    #[error("no serial port path in {spec:?} (expected PORT[@BAUD], e.g. /dev/ttyUSB0@921600)")]
    EmptyPath {
        /// The input.
        spec: String,
    },
    /// The part after `@` is not a positive integer that fits in `u32`.
    #[error("bad baud rate {baud:?} in {spec:?} (expected a positive integer, e.g. 921600)")]
    BadBaud {
        /// The input.
        spec: String,
        /// The text after `@`.
        baud: String,
    },
}

impl SerialSpec {
    /// Parses `PORT[@BAUD]`, using `default_baud` when no rate is given.
    /// The last `@` separates the baud rate when what follows it starts with
    /// a digit (digits and `_` allowed: `921_600`) or is empty; otherwise the
    /// whole string is the path (device paths may contain `@`).
    pub fn parse_with_default(s: &str, default_baud: u32) -> Result<Self, SpecError> {
        let (path, baud) = match s.rsplit_once('@') {
            Some((path, baud))
                if baud.is_empty() || baud.starts_with(|c: char| c.is_ascii_digit()) =>
            {
                let bad = || SpecError::BadBaud {
                    spec: s.to_string(),
                    baud: baud.to_string(),
                };
                let digits: String = baud.chars().filter(|&c| c != '_').collect();
                if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
                    return Err(bad());
                }
                match digits.parse::<u32>() {
                    Ok(rate) if rate > 0 => (path, rate),
                    _ => return Err(bad()),
                }
            }
            // `@` and a non-digit: a path with `@` in it if such a file exists, else a
            // mistyped baud rate.
            Some((_, baud)) if !std::path::Path::new(s).exists() => {
                return Err(SpecError::BadBaud {
                    spec: s.to_string(),
                    baud: baud.to_string(),
                })
            }
            _ => (s, default_baud),
        };
        if path.is_empty() {
            return Err(SpecError::EmptyPath {
                spec: s.to_string(),
            });
        }
        Ok(SerialSpec {
            path: path.to_string(),
            baud,
        })
    }
}

impl FromStr for SerialSpec {
    type Err = SpecError;

    /// Parses `PORT[@BAUD]` with [`DEFAULT_BAUD`]; see
    /// [`SerialSpec::parse_with_default`].
    fn from_str(s: &str) -> Result<Self, SpecError> {
        Self::parse_with_default(s, DEFAULT_BAUD)
    }
}

fn link_error_from_serial(what: &str, spec: &SerialSpec, e: &tokio_serial::Error) -> LinkError {
    use tokio_serial::ErrorKind as K;
    let kind = match e.kind() {
        K::NoDevice | K::Io(std::io::ErrorKind::NotFound) => LinkErrorKind::Disconnected,
        _ => LinkErrorKind::Io,
    };
    LinkError::new(kind, format_args!("{what} serial port {spec}: {e}"))
}

/// Opens a serial port as a raw byte stream (8N1, no flow control,
/// exclusive). Must be called inside a tokio runtime.
///
/// A missing device (`NotFound`, `NoDevice`, which includes "already open
/// elsewhere") is [`LinkErrorKind::Disconnected`]; other failures
/// [`LinkErrorKind::Io`].
pub fn open_port(spec: &SerialSpec) -> Result<SerialStream, LinkError> {
    tokio_serial::new(&spec.path, spec.baud)
        .data_bits(tokio_serial::DataBits::Eight)
        .parity(tokio_serial::Parity::None)
        .stop_bits(tokio_serial::StopBits::One)
        .flow_control(tokio_serial::FlowControl::None)
        .open_native_async()
        .map_err(|e| link_error_from_serial("opening", spec, &e))
}

/// Opens a serial port and returns a framed sender of `Tx` and receiver of
/// `Rx` (host: `open_serial::<HostMsg, UnitMsg>`).
pub fn open_serial<Tx, Rx>(spec: &SerialSpec) -> Result<(SerialTx<Tx>, SerialRx<Rx>), LinkError> {
    Ok(split_stream(open_port(spec)?))
}

/// One serial port found on this machine.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct PortInfo {
    /// Device path (`/dev/ttyUSB0`, `COM3`).
    pub path: String,
    /// How it is attached: `usb`, `pci`, `bluetooth` or `unknown`.
    pub kind: &'static str,
    /// USB vendor id.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub usb_vid: Option<u16>,
    /// USB product id.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub usb_pid: Option<u16>,
    /// USB manufacturer string.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub manufacturer: Option<String>,
    /// USB product string.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub product: Option<String>,
    /// USB serial number.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub serial_number: Option<String>,
}

impl From<tokio_serial::SerialPortInfo> for PortInfo {
    fn from(p: tokio_serial::SerialPortInfo) -> Self {
        let mut info = PortInfo {
            path: p.port_name,
            kind: "unknown",
            usb_vid: None,
            usb_pid: None,
            manufacturer: None,
            product: None,
            serial_number: None,
        };
        match p.port_type {
            SerialPortType::UsbPort(u) => {
                info.kind = "usb";
                info.usb_vid = Some(u.vid);
                info.usb_pid = Some(u.pid);
                info.manufacturer = u.manufacturer;
                info.product = u.product;
                info.serial_number = u.serial_number;
            }
            SerialPortType::PciPort => info.kind = "pci",
            SerialPortType::BluetoothPort => info.kind = "bluetooth",
            SerialPortType::Unknown => {}
        }
        info
    }
}

/// A pseudo-terminal pair to serve a unit on: the master end for the unit, the slave's
/// device path for a host to open. The pair keeps its own handle on the slave, so hosts
/// may close and reopen the path while the unit is served.
pub struct Pty {
    master: SerialStream,
    slave: SerialStream,
    path: String,
}

impl Pty {
    /// Creates the pair.
    pub fn open() -> Result<Pty, LinkError> {
        use tokio_serial::SerialPort;
        let (master, slave) = SerialStream::pair().map_err(|e| {
            LinkError::new(
                LinkErrorKind::Io,
                format!("creating a pseudo-terminal: {e}"),
            )
        })?;
        let path = slave.name().ok_or_else(|| {
            LinkError::new(LinkErrorKind::Io, "the pseudo-terminal has no slave path")
        })?;
        Ok(Pty {
            master,
            slave,
            path,
        })
    }

    /// The slave's device path (`/dev/pts/N`).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// The master end to serve on, and the slave's handle to keep open meanwhile.
    pub fn into_streams(
        self,
    ) -> (
        impl tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
        impl Sized,
    ) {
        (self.master, self.slave)
    }
}

/// Serial ports the OS reports (`tokio_serial::available_ports`), sorted by
/// path. Pseudo-terminals are not listed; containers often have no port.
pub fn list_ports() -> Result<Vec<PortInfo>, LinkError> {
    let mut ports: Vec<PortInfo> = tokio_serial::available_ports()
        .map_err(|e| LinkError::new(LinkErrorKind::Io, format_args!("listing serial ports: {e}")))?
        .into_iter()
        .map(PortInfo::from)
        .collect();
    ports.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(ports)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(s: &str) -> Result<SerialSpec, SpecError> {
        s.parse()
    }

    #[test]
    fn parses_port_and_baud() {
        assert_eq!(
            spec("/dev/ttyUSB0").unwrap(),
            SerialSpec::new("/dev/ttyUSB0")
        );
        assert_eq!(
            spec("/dev/ttyACM1@115200").unwrap(),
            SerialSpec {
                path: "/dev/ttyACM1".into(),
                baud: 115_200
            }
        );
        assert_eq!(spec("COM3@921_600").unwrap().baud, 921_600);
        assert_eq!(spec("COM3@3000000").unwrap().baud, 3_000_000);
        // '@' followed by a non-digit belongs to the path when that file exists...
        let dir = std::env::temp_dir().join(format!("pumpbench-spec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let odd = dir.join("usb@x");
        std::fs::write(&odd, b"").unwrap();
        let odd = odd.to_str().unwrap();
        assert_eq!(spec(odd).unwrap().path, odd);
        // ...and is a mistyped baud rate when it does not
        assert!(matches!(
            spec("/dev/serial/by-id/none@abc"),
            Err(SpecError::BadBaud { .. })
        ));
        assert_eq!(spec("a@1@9600").unwrap().path, "a@1");
    }

    #[test]
    fn rejects_bad_specs() {
        assert!(matches!(spec(""), Err(SpecError::EmptyPath { .. })));
        assert!(matches!(spec("@9600"), Err(SpecError::EmptyPath { .. })));
        for bad in ["p@", "p@0", "p@9x", "p@99999999999", "p@1_2x"] {
            assert!(spec(bad).is_err(), "{bad}");
        }
        // a message a user can act on
        let e = spec("p@96k").unwrap_err().to_string();
        assert!(e.contains("baud"), "{e}");
    }

    #[test]
    fn display_round_trips() {
        let s = SerialSpec {
            path: "/dev/ttyUSB0".into(),
            baud: 57_600,
        };
        assert_eq!(spec(&s.to_string()).unwrap(), s);
    }
}

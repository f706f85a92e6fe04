//! SocketCAN (Linux): `can0`, `vcan0`, … through `socketcan::tokio::CanSocket`.
//!
//! Only classic data frames with standard identifiers are delivered;
//! extended, remote and error frames are skipped and counted as ignored.

use std::{fmt, io, sync::Arc, time::Duration};

use firmware_protocol::can::{CanFrame, CanId};
use socketcan::{EmbeddedFrame, Frame, SocketOptions, StandardId};

use crate::link::{
    can::{CanFrameRx, CanFrameTx, CanRxStats},
    stream::link_error_from_io,
    LinkError, LinkErrorKind,
};

/// ENOBUFS: the interface's transmit queue is full (common on real
/// controllers when a whole 82-frame batch is written back to back).
const ENOBUFS: i32 = 105;
/// Wait between retries of a frame refused with ENOBUFS.
const NOBUFS_RETRY: Duration = Duration::from_millis(1);
/// Give up after this many ENOBUFS retries (≈ 1 s): the bus is probably
/// off or has no other node acknowledging.
const NOBUFS_MAX_RETRIES: u32 = 1000;

/// How often a waiting receiver checks the socket for a pending error.
pub const ERROR_POLL: Duration = Duration::from_millis(100);

/// `CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_SFF_MASK`: a filter mask that matches
/// standard data frames of one identifier only.
const STD_DATA_MASK: u32 = 0x8000_0000 | 0x4000_0000 | 0x7FF;

/// Sender half of a SocketCAN socket.
#[derive(Clone)]
pub struct SocketCanTx {
    sock: Arc<socketcan::tokio::CanSocket>,
    iface: Arc<str>,
}

/// Receiver half of a SocketCAN socket.
pub struct SocketCanRx {
    sock: Arc<socketcan::tokio::CanSocket>,
    iface: Arc<str>,
    stats: CanRxStats,
}

impl fmt::Debug for SocketCanTx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SocketCanTx")
            .field("iface", &self.iface)
            .finish_non_exhaustive()
    }
}

impl fmt::Debug for SocketCanRx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SocketCanRx")
            .field("iface", &self.iface)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

/// Opens a raw CAN socket on `iface` and splits it. Must be called inside a
/// tokio runtime. A missing interface, or a kernel without `AF_CAN`, is an
/// error (Disconnected when the interface does not exist, Io otherwise).
pub fn open_socketcan(iface: &str) -> Result<(SocketCanTx, SocketCanRx), LinkError> {
    let sock = socketcan::tokio::CanSocket::open(iface).map_err(|e| {
        let kind = match e.raw_os_error() {
            // ENODEV: no such interface
            Some(19) => LinkErrorKind::Disconnected,
            _ => LinkErrorKind::Io,
        };
        LinkError::new(kind, format_args!("opening CAN interface {iface}: {e}"))
    })?;
    let sock = Arc::new(sock);
    let iface: Arc<str> = Arc::from(iface);
    Ok((
        SocketCanTx {
            sock: Arc::clone(&sock),
            iface: Arc::clone(&iface),
        },
        SocketCanRx {
            sock,
            iface,
            stats: CanRxStats::default(),
        },
    ))
}

impl SocketCanRx {
    /// One raw frame, or the socket's pending error.
    ///
    /// The kernel reports "interface went down / was removed" by setting the
    /// socket error (`sk_err`), which epoll signals as `EPOLLERR` only; tokio's
    /// read readiness does not wake on that, so a plain `read_frame` would
    /// wait forever. A non-blocking read every [`ERROR_POLL`] returns that
    /// error (or a frame) instead.
    async fn read_raw(&self) -> io::Result<socketcan::CanFrame> {
        loop {
            tokio::select! {
                r = self.sock.read_frame() => return r,
                () = tokio::time::sleep(ERROR_POLL) => match self.sock.try_read_frame() {
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => {}
                    r => return r,
                },
            }
        }
    }

    /// Receives only standard data frames with these identifiers (kernel
    /// filter). An empty list receives nothing.
    pub fn set_id_filter(&self, ids: &[u16]) -> Result<(), LinkError> {
        let filters: Vec<socketcan::CanFilter> = ids
            .iter()
            .map(|&id| socketcan::CanFilter::new(u32::from(id & 0x7FF), STD_DATA_MASK))
            .collect();
        let r = if filters.is_empty() {
            self.sock.set_filter_drop_all()
        } else {
            self.sock.set_filters(&filters)
        };
        r.map_err(|e| link_error_from_io(&format!("setting CAN filters on {}", self.iface), &e))
    }

    /// The interface name.
    pub fn iface(&self) -> &str {
        &self.iface
    }
}

fn to_socketcan(frame: &CanFrame) -> Result<socketcan::CanFrame, LinkError> {
    StandardId::new(frame.id().raw())
        .and_then(|id| socketcan::CanFrame::new(id, frame.data()))
        .ok_or_else(|| LinkError::new(LinkErrorKind::Encode, format_args!("{frame:?}")))
}

/// The protocol frame for a received socketcan frame; `None` for frames the
/// protocol never uses (extended, remote, error).
fn from_socketcan(frame: &socketcan::CanFrame) -> Option<CanFrame> {
    match frame {
        socketcan::CanFrame::Data(d) if !d.is_extended() => {
            let id = u16::try_from(d.raw_id()).ok().and_then(CanId::new)?;
            CanFrame::new(id, d.data())
        }
        _ => None,
    }
}

impl CanFrameTx for SocketCanTx {
    async fn send_frame(&mut self, frame: &CanFrame) -> Result<(), LinkError> {
        let out = to_socketcan(frame)?;
        let mut retries = 0u32;
        loop {
            match self.sock.write_frame(out).await {
                Ok(()) => return Ok(()),
                Err(e) if e.raw_os_error() == Some(ENOBUFS) && retries < NOBUFS_MAX_RETRIES => {
                    retries += 1;
                    tokio::time::sleep(NOBUFS_RETRY).await;
                }
                Err(e) => return Err(send_error(&self.iface, &e)),
            }
        }
    }
}

fn send_error(iface: &str, e: &io::Error) -> LinkError {
    link_error_from_io(&format!("sending on {iface}"), e)
}

impl CanFrameRx for SocketCanRx {
    /// Interface down (ENETDOWN) or removed (ENODEV) is
    /// [`LinkErrorKind::Disconnected`], reported within [`ERROR_POLL`].
    async fn recv_frame(&mut self) -> Result<CanFrame, LinkError> {
        loop {
            let raw = self
                .read_raw()
                .await
                .map_err(|e| link_error_from_io(&format!("receiving on {}", self.iface), &e))?;
            match from_socketcan(&raw) {
                Some(frame) => {
                    self.stats.frames += 1;
                    return Ok(frame);
                }
                None => self.stats.ignored += 1,
            }
        }
    }

    fn rx_stats(&self) -> CanRxStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_convert_both_ways() {
        let f = CanFrame::new(CanId::new(0x302).unwrap(), &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let s = to_socketcan(&f).unwrap();
        assert_eq!(from_socketcan(&s), Some(f));
        let empty = CanFrame::new(CanId::new(0x010).unwrap(), &[]).unwrap();
        assert_eq!(from_socketcan(&to_socketcan(&empty).unwrap()), Some(empty));
        let ext =
            socketcan::CanFrame::new(socketcan::ExtendedId::new(0x302).unwrap(), &[1]).unwrap();
        assert_eq!(from_socketcan(&ext), None);
    }
}

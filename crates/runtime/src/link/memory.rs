//! An in-process link: two ends of a `tokio::io::duplex` pipe carrying the
//! real serial frames, so the codec runs in every test that uses it; and
//! [`FaultyTx`], a sender that drops or corrupts frames and adds latency.

use std::time::Duration;

use firmware_protocol::{HostMsg, UnitMsg};
use serde::Serialize;
use tokio::io::{AsyncWrite, DuplexStream, ReadHalf, WriteHalf};

use crate::link::{
    stream::{encode_frame_buf, split_stream, StreamRx, StreamTx},
    LinkError, MsgTx,
};

/// The host's end of a memory link: sends [`HostMsg`], receives [`UnitMsg`].
pub type HostEnd = (
    StreamTx<WriteHalf<DuplexStream>, HostMsg>,
    StreamRx<ReadHalf<DuplexStream>, UnitMsg>,
);

/// The unit's end of a memory link: sends [`UnitMsg`], receives [`HostMsg`].
pub type UnitEnd = (
    StreamTx<WriteHalf<DuplexStream>, UnitMsg>,
    StreamRx<ReadHalf<DuplexStream>, HostMsg>,
);

/// A connected pair of link ends over a `tokio::io::duplex` pipe holding at
/// most `buffer_bytes` in flight per direction (a writer waits when it is
/// full, like a slow UART). Dropping both halves of one end is a hang-up
/// for the other: its `recv` returns `Disconnected`, its `send` too.
///
/// `buffer_bytes` of 0 is raised to 1. Use at least
/// [`firmware_protocol::MAX_FRAME_SIZE`] to keep a frame from being split
/// between writes (harmless, but slower).
pub fn memory_link(buffer_bytes: usize) -> (HostEnd, UnitEnd) {
    let (host, unit) = tokio::io::duplex(buffer_bytes.max(1));
    (split_stream(host), split_stream(unit))
}

/// Which faults a [`FaultyTx`] injects. Counting is per frame, from 1:
/// with `drop_every: Some(3)` frames 3, 6, 9… are dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Faults {
    /// Drop every Nth frame (never written).
    pub drop_every: Option<u64>,
    /// Flip one byte inside every Nth frame (its receiver counts one CRC or
    /// framing error). A frame both dropped and corrupted is just dropped.
    pub corrupt_every: Option<u64>,
    /// Wait this long before writing each frame.
    pub latency: Duration,
}

/// What a [`FaultyTx`] did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultStats {
    /// Frames handed to `send`.
    pub frames: u64,
    /// Frames dropped.
    pub dropped: u64,
    /// Frames corrupted.
    pub corrupted: u64,
}

/// Wraps a [`StreamTx`] and injects [`Faults`] frame by frame.
#[derive(Debug)]
pub struct FaultyTx<W, M> {
    inner: StreamTx<W, M>,
    faults: Faults,
    stats: FaultStats,
}

impl<W, M> FaultyTx<W, M> {
    /// Wraps `inner`.
    pub fn new(inner: StreamTx<W, M>, faults: Faults) -> Self {
        FaultyTx {
            inner,
            faults,
            stats: FaultStats::default(),
        }
    }

    /// Changes the faults from the next frame on (counting continues).
    pub fn set_faults(&mut self, faults: Faults) {
        self.faults = faults;
    }

    /// What was done so far.
    pub fn fault_stats(&self) -> FaultStats {
        self.stats
    }

    /// The wrapped sender.
    pub fn into_inner(self) -> StreamTx<W, M> {
        self.inner
    }
}

fn hits(every: Option<u64>, n: u64) -> bool {
    matches!(every, Some(k) if k > 0 && n % k == 0)
}

impl<W: AsyncWrite + Unpin, M: Serialize> MsgTx<M> for FaultyTx<W, M> {
    async fn send(&mut self, msg: &M) -> Result<(), LinkError> {
        let frame = encode_frame_buf(msg)?;
        self.stats.frames += 1;
        let n = self.stats.frames;
        if !self.faults.latency.is_zero() {
            tokio::time::sleep(self.faults.latency).await;
        }
        if hits(self.faults.drop_every, n) {
            self.stats.dropped += 1;
            return Ok(());
        }
        let mut bytes = frame.as_bytes().to_vec();
        if hits(self.faults.corrupt_every, n) {
            // A body byte in the middle (never a delimiter); the new value is
            // non-zero, so the frame stays one frame and fails its CRC/COBS.
            let mid = bytes.len() / 2;
            if let Some(b) = bytes.get_mut(mid) {
                *b = if *b ^ 0x01 == 0 { *b ^ 0x02 } else { *b ^ 0x01 };
            }
            self.stats.corrupted += 1;
        }
        self.inner.send_raw(&bytes).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::{LinkErrorKind, MsgRx};

    #[tokio::test]
    async fn round_trip_and_hangup() {
        let ((mut htx, mut hrx), (mut utx, mut urx)) = memory_link(1024);
        htx.send(&HostMsg::Heartbeat { counter: 1 }).await.unwrap();
        assert_eq!(urx.recv().await.unwrap(), HostMsg::Heartbeat { counter: 1 });
        utx.send(&UnitMsg::Ack {
            command: firmware_protocol::CommandKind::Vent,
        })
        .await
        .unwrap();
        assert!(matches!(hrx.recv().await.unwrap(), UnitMsg::Ack { .. }));
        drop((utx, urx));
        assert_eq!(
            hrx.recv().await.unwrap_err().kind,
            LinkErrorKind::Disconnected
        );
        assert_eq!(
            htx.send(&HostMsg::Vent).await.unwrap_err().kind,
            LinkErrorKind::Disconnected
        );
    }

    #[tokio::test]
    async fn faults_are_counted_by_the_receiver() {
        let ((htx, _hrx), (_utx, mut urx)) = memory_link(4096);
        let mut tx = FaultyTx::new(
            htx,
            Faults {
                drop_every: Some(3),
                corrupt_every: Some(4),
                latency: Duration::ZERO,
            },
        );
        for counter in 1..=12 {
            tx.send(&HostMsg::Heartbeat { counter }).await.unwrap();
        }
        tx.send(&HostMsg::Vent).await.unwrap(); // frame 13: clean
        let mut got = Vec::new();
        loop {
            match urx.recv().await.unwrap() {
                HostMsg::Vent => break,
                HostMsg::Heartbeat { counter } => got.push(counter),
                other => panic!("unexpected {other:?}"),
            }
        }
        // dropped: 3, 6, 9, 12; corrupted: 4, 8 (12 was dropped)
        assert_eq!(got, vec![1, 2, 5, 7, 10, 11]);
        let s = urx.stats();
        assert_eq!(s.crc_errors + s.decode_errors, 2, "{s:?}");
        assert_eq!(
            tx.fault_stats(),
            FaultStats {
                frames: 13,
                dropped: 4,
                corrupted: 2
            }
        );
    }
}

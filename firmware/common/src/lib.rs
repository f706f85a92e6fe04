//! The board-independent part of the reference firmwares (firmware/qemu-lm3s6965,
//! firmware/nucleo-f446re): received bytes into the frame decoder and the unit core, the
//! core's messages encoded into a byte ring that the board's UART drains.
//!
//! ```text
//!  UART rx bytes ──► Rx::feed ──► FrameDecoder<HostMsg> ──► UnitCore ──┐
//!  the clock ──────► service ──► UnitCore::advance (edges, samples) ───┤
//!                                                                      ▼
//!  UART tx ◄── Tx::contiguous / consume (or pop) ◄── byte ring ◄── Tx::push (encode_frame)
//! ```
//!
//! A batch that does not fit in the ring is dropped and reported as `Fault{AdcOverrun}`
//! (detail: batches lost) before the next message that fits.
#![no_std]

#[cfg(test)]
extern crate std;

pub mod edges;
#[cfg(test)]
mod tests;

use firmware_protocol::{
    encode_frame, CommandKind, FaultCode, Feed, FrameError, HostMsgDecoder, UnitMicros, UnitMsg,
    MAX_FRAME_SIZE,
};
use heapless::Deque;
use pumpbench_unit_core::{Board, UnitCore};

/// Outgoing frames in a ring of `N` bytes.
pub struct Tx<const N: usize> {
    ring: Deque<u8, N>,
    overrun: u8,
    scratch: [u8; MAX_FRAME_SIZE],
}

impl<const N: usize> Default for Tx<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Tx<N> {
    /// An empty ring.
    pub const fn new() -> Self {
        Tx {
            ring: Deque::new(),
            overrun: 0,
            scratch: [0; MAX_FRAME_SIZE],
        }
    }

    /// Queues `msg` (made at `now`); a SampleBatch that does not fit is counted as lost.
    pub fn push(&mut self, now: UnitMicros, msg: &UnitMsg) {
        if self.overrun > 0 {
            let fault = UnitMsg::Fault {
                t_unit_us: now,
                code: FaultCode::AdcOverrun,
                detail: self.overrun,
            };
            if self.enqueue(&fault) {
                self.overrun = 0;
            }
        }
        if !self.enqueue(msg) && matches!(msg, UnitMsg::SampleBatch(_)) {
            self.overrun = self.overrun.saturating_add(1);
        }
    }

    /// Encodes `msg` into the ring; false (nothing queued) when it does not fit.
    fn enqueue(&mut self, msg: &UnitMsg) -> bool {
        let Ok(frame) = encode_frame(msg, &mut self.scratch) else {
            return false;
        };
        if self.ring.capacity() - self.ring.len() < frame.len() {
            return false;
        }
        for &b in frame.iter() {
            // Room was checked above.
            let _ = self.ring.push_back(b);
        }
        true
    }

    /// True when nothing waits to be sent.
    pub fn is_empty(&self) -> bool {
        self.ring.is_empty()
    }

    /// The next byte to send.
    pub fn front(&self) -> Option<u8> {
        self.ring.front().copied()
    }

    /// Drops the next byte (it was sent).
    pub fn pop(&mut self) {
        self.ring.pop_front();
    }

    /// The longest run of queued bytes that is contiguous in memory (for a DMA transfer).
    pub fn contiguous(&self) -> &[u8] {
        self.ring.as_slices().0
    }

    /// Drops the first `n` queued bytes (a transfer of them finished).
    pub fn consume(&mut self, n: usize) {
        for _ in 0..n {
            if self.ring.pop_front().is_none() {
                break;
            }
        }
    }
}

/// The tag of a frame that passed its CRC but is no known command, if that is why it failed.
fn unknown_tag(error: &FrameError, rejected: Option<u8>) -> Option<u8> {
    match (error, rejected) {
        (FrameError::Decode { .. }, Some(tag)) if usize::from(tag) >= CommandKind::ALL.len() => {
            Some(tag)
        }
        _ => None,
    }
}

/// Received bytes into host messages for the core.
#[derive(Default)]
pub struct Rx {
    decoder: HostMsgDecoder,
}

impl Rx {
    /// A decoder waiting for the first frame.
    pub fn new() -> Self {
        Rx {
            decoder: HostMsgDecoder::new(),
        }
    }

    /// One received byte at `now`: a completed frame goes to the core (its answers into
    /// `tx`), a bad one is counted (`Fault{FrameError}`) or reported as an unknown command.
    pub fn feed<B: Board, const N: usize>(
        &mut self,
        now: UnitMicros,
        byte: u8,
        core: &mut UnitCore,
        board: &mut B,
        tx: &mut Tx<N>,
    ) {
        let mut out = |m: UnitMsg| tx.push(now, &m);
        match self.decoder.feed(core::slice::from_ref(&byte)) {
            Feed::Consumed => {}
            Feed::Message { msg, .. } => core.on_message(now, &msg, board, &mut out),
            Feed::Error { error, .. } => {
                match unknown_tag(&error, self.decoder.rejected_first_byte()) {
                    Some(tag) => core.on_unknown_command(now, tag, board, &mut out),
                    None => core.on_frame_errors(now, 1, board, &mut out),
                }
            }
        }
    }
}

/// Lets the core process everything due by `now` (edges, samples, the watchdog); true
/// when something was due.
pub fn service<B: Board, const N: usize>(
    now: UnitMicros,
    core: &mut UnitCore,
    board: &mut B,
    tx: &mut Tx<N>,
) -> bool {
    if core.next_event_due().is_some_and(|t| t <= now) {
        core.advance(now, board, &mut |m| tx.push(now, &m));
        true
    } else {
        false
    }
}

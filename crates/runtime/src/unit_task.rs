//! The thin async shell around [`SimUnit`]: time from `tokio::time`, messages from a
//! link, link-level fault injection.

use std::{collections::VecDeque, time::Duration};

use firmware_protocol::{HostMsg, UnitMicros, UnitMsg};
use tokio::{
    sync::mpsc,
    time::{sleep_until, Instant},
};
use tokio_util::sync::CancellationToken;

use crate::{
    link,
    link::{FaultyTx, LinkError, LinkErrorKind, MsgRx, MsgTx, StreamTx},
};
use pumpbench_unit::{
    settings::{Deviation, Faults, Unplug},
    sim::SimUnit,
};

/// Messages buffered between the link reader and the unit.
const RX_QUEUE_DEPTH: usize = 64;

/// Why [`run_unit`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnitOutcome {
    /// The cancellation token was triggered.
    Cancelled,
    /// The host hung up (the receiver or the sender reported `Disconnected`).
    HostDisconnected,
    /// [`Faults::unplug_at`] was reached (with [`Unplug::Silent`], returned once cancelled).
    Unplugged,
}

/// Wraps a byte-stream sender so that it corrupts every `faults.corrupt_tx_every`th frame
/// (one body byte flipped: the host counts a CRC or framing error). Only corruption is
/// configured here; [`run_unit`] itself drops frames and adds latency.
pub fn faulty_unit_tx<W>(tx: StreamTx<W, UnitMsg>, faults: &Faults) -> FaultyTx<W, UnitMsg> {
    FaultyTx::new(
        tx,
        link::Faults {
            drop_every: None,
            corrupt_every: faults.corrupt_tx_every,
            latency: Duration::ZERO,
        },
    )
}

/// The unit clock on the tokio clock: unit time `base` at `start`.
#[derive(Debug, Clone, Copy)]
struct Clock {
    start: Instant,
    base: u64,
}

impl Clock {
    fn unit_now(&self) -> UnitMicros {
        let us = u64::try_from(self.start.elapsed().as_micros()).unwrap_or(u64::MAX);
        UnitMicros(self.base.saturating_add(us))
    }

    fn instant(&self, t: UnitMicros) -> Instant {
        let us = t.0.saturating_sub(self.base);
        self.start
            .checked_add(Duration::from_micros(us))
            .unwrap_or_else(far_future)
    }
}

fn far_future() -> Instant {
    Instant::now() + Duration::from_secs(365 * 24 * 3600)
}

/// What the reader forwards: a message with the receiver's dropped-frame total (frames
/// with an unknown tag excluded) and the tags of the unknown commands that came before it,
/// or the receiver's error.
type Received = Result<(HostMsg, u64, Vec<u8>), LinkError>;

/// A first payload byte that is no `HostMsg` tag (tags are `0..8`, firmware-protocol README).
fn is_unknown_tag(tag: u8) -> bool {
    usize::from(tag) >= firmware_protocol::CommandKind::ALL.len()
}

/// Runs the simulated unit on a link until `cancel` fires, the host hangs up or the
/// unplug fault triggers.
///
/// Time is read only through `tokio::time` (the unit clock is `unit.now()` at the call plus
/// the tokio time elapsed since), so tests run under `start_paused = true`. Received
/// messages go to [`SimUnit::on_message`] at their arrival time (plus
/// [`Faults::rx_latency`]); the unit is advanced every [`SimUnit::tick_hint_us`] and at every due edge; frames the
/// receiver dropped are reported through [`SimUnit::on_frame_errors`]. Outgoing messages
/// leave after [`Faults::tx_latency`], every [`Faults::drop_tx_every`]th is dropped.
///
/// Errors: a link error other than `Disconnected`.
pub async fn run_unit(
    unit: SimUnit,
    tx: impl MsgTx<UnitMsg>,
    rx: impl MsgRx<HostMsg>,
    cancel: CancellationToken,
) -> Result<UnitOutcome, LinkError> {
    run_unit_with_clock(unit, tx, rx, cancel, |_, _| {}).await
}

/// [`run_unit`] that first tells `on_clock(start, base)` where the unit clock sits on the
/// tokio clock: it reads `base` at the tokio instant `start` and runs with the tokio clock,
/// so unit time `t` is due at `start + (t − base)`. Called once, before anything is
/// served. An instrumentation hook for benchmarks that compare unit time (step edges)
/// with the wall clock; [`run_unit`] passes a no-op, so it costs nothing there.
pub async fn run_unit_with_clock(
    mut unit: SimUnit,
    mut tx: impl MsgTx<UnitMsg>,
    mut rx: impl MsgRx<HostMsg>,
    cancel: CancellationToken,
    on_clock: impl FnOnce(Instant, UnitMicros),
) -> Result<UnitOutcome, LinkError> {
    let (in_tx, mut in_rx) = mpsc::channel::<Received>(RX_QUEUE_DEPTH);
    // The receiver runs in its own future so that no pending `recv` is ever dropped by the
    // select loop (the trait does not promise cancel safety).
    let reader = async move {
        let mut unknown_total = 0u64;
        loop {
            let received = rx.recv().await;
            let stats = rx.stats();
            let mut unknown = rx.take_rejected_tags();
            unknown.retain(|&t| is_unknown_tag(t));
            unknown_total = unknown_total.saturating_add(unknown.len() as u64);
            let dropped = stats
                .crc_errors
                .saturating_add(stats.decode_errors)
                .saturating_sub(unknown_total);
            let end = received.is_err();
            if in_tx
                .send(received.map(|m| (m, dropped, unknown)))
                .await
                .is_err()
                || end
            {
                break;
            }
        }
        std::future::pending::<()>().await;
    };
    let serve = serve(&mut unit, &mut tx, &mut in_rx, &cancel, on_clock);
    tokio::select! {
        biased;
        outcome = serve => outcome,
        () = reader => Ok(UnitOutcome::Cancelled),
    }
}

/// Sends one message unless the drop fault takes it. `Ok(false)` = cancelled meanwhile.
async fn send_one(
    tx: &mut impl MsgTx<UnitMsg>,
    msg: &UnitMsg,
    counter: &mut u64,
    drop_every: Option<u64>,
    cancel: &CancellationToken,
) -> Result<bool, LinkError> {
    *counter = counter.wrapping_add(1);
    if matches!(drop_every, Some(k) if k > 0 && *counter % k == 0) {
        return Ok(true);
    }
    tokio::select! {
        biased;
        () = cancel.cancelled() => Ok(false),
        sent = tx.send(msg) => sent.map(|()| true),
    }
}

/// Maps a link error: a hang-up is an outcome, the rest an error.
fn link_outcome(e: LinkError) -> Result<UnitOutcome, LinkError> {
    if e.kind == LinkErrorKind::Disconnected {
        Ok(UnitOutcome::HostDisconnected)
    } else {
        Err(e)
    }
}

async fn serve(
    unit: &mut SimUnit,
    tx: &mut impl MsgTx<UnitMsg>,
    in_rx: &mut mpsc::Receiver<Received>,
    cancel: &CancellationToken,
    on_clock: impl FnOnce(Instant, UnitMicros),
) -> Result<UnitOutcome, LinkError> {
    let faults = unit.faults().clone();
    let clock = Clock {
        start: Instant::now(),
        base: unit.now().0,
    };
    on_clock(clock.start, UnitMicros(clock.base));
    let mut out: Vec<UnitMsg> = Vec::new();
    let mut tx_queue: VecDeque<(Instant, UnitMsg)> = VecDeque::new();
    let mut rx_queue: VecDeque<(Instant, HostMsg)> = VecDeque::new();
    let mut sent_count = 0u64;
    let mut dropped_seen = 0u64;
    let mut next_tick = Instant::now() + Duration::from_micros(unit.tick_hint_us());
    let unplug_at = faults.unplug_at.map(|t| clock.instant(t));
    loop {
        if unplug_at.is_some_and(|at| Instant::now() >= at) {
            if faults.unplug == Unplug::Silent {
                cancel.cancelled().await;
            }
            return Ok(UnitOutcome::Unplugged);
        }
        let far = far_future();
        let rx_due = rx_queue.front().map_or(far, |(t, _)| *t);
        let tx_due = tx_queue.front().map_or(far, |(t, _)| *t);
        // Wake at the next edge too, so its step event leaves then and not at the next tick.
        let edge_due = unit.next_edge_due().map(|t| clock.instant(t));
        tokio::select! {
            biased;
            () = cancel.cancelled() => return Ok(UnitOutcome::Cancelled),
            () = sleep_until(unplug_at.unwrap_or(far)), if unplug_at.is_some() => continue,
            received = in_rx.recv() => match received {
                None => return Ok(UnitOutcome::HostDisconnected),
                Some(Err(e)) => return link_outcome(e),
                Some(Ok((msg, dropped, unknown))) => {
                    let now = clock.unit_now();
                    if dropped > dropped_seen {
                        let n = u32::try_from(dropped - dropped_seen).unwrap_or(u32::MAX);
                        unit.on_frame_errors(now, n, &mut out);
                        dropped_seen = dropped;
                    }
                    for tag in unknown {
                        unit.on_unknown_command(now, tag, &mut out);
                    }
                    if faults.rx_latency.is_zero() {
                        unit.on_message(now, &msg, &mut out);
                    } else {
                        rx_queue.push_back((Instant::now() + faults.rx_latency, msg));
                    }
                }
            },
            () = sleep_until(rx_due), if !rx_queue.is_empty() => {
                if let Some((_, msg)) = rx_queue.pop_front() {
                    unit.on_message(clock.unit_now(), &msg, &mut out);
                }
            }
            () = sleep_until(tx_due), if !tx_queue.is_empty() => {
                let now = Instant::now();
                while tx_queue.front().is_some_and(|(t, _)| *t <= now) {
                    let Some((_, msg)) = tx_queue.pop_front() else { break };
                    match send_one(tx, &msg, &mut sent_count, faults.drop_tx_every, cancel).await {
                        Ok(true) => {}
                        Ok(false) => return Ok(UnitOutcome::Cancelled),
                        Err(e) => return link_outcome(e),
                    }
                }
            }
            () = sleep_until(edge_due.unwrap_or(far)), if edge_due.is_some() => {
                unit.advance(clock.unit_now(), &mut out);
            }
            () = sleep_until(next_tick) => {
                unit.advance(clock.unit_now(), &mut out);
                let tick = Duration::from_micros(unit.tick_hint_us());
                next_tick += tick;
                let now = Instant::now();
                if next_tick <= now {
                    next_tick = now + tick;
                }
            }
        }
        if faults.tx_latency.is_zero() {
            for msg in out.drain(..) {
                match send_one(tx, &msg, &mut sent_count, faults.drop_tx_every, cancel).await {
                    Ok(true) => {}
                    Ok(false) => return Ok(UnitOutcome::Cancelled),
                    Err(e) => return link_outcome(e),
                }
            }
        } else {
            let due = Instant::now() + faults.tx_latency;
            tx_queue.extend(out.drain(..).map(|m| (due, m)));
        }
    }
}

/// Serves `unit` on a byte stream (a pseudo-terminal master, one end of a
/// `tokio::io::duplex` pipe) with the serial framing, as `pumpbench sim-unit --pty` does:
/// [`faulty_unit_tx`] on the sending side; with [`Deviation::AcceptsBadCrc`] a reader
/// that repairs the CRC of every frame that would decode with it; with
/// [`Deviation::Cobs254`] a writer that re-encodes every outgoing frame with the 254-byte
/// COBS bug ([`link::raw::with_miscoded_254`]); with [`Deviation::TrailingCode`] one that
/// appends the trailing `0x01` after a final full block ([`link::raw::with_trailing_code`]).
///
/// Errors: as [`run_unit`], and a read or write error of the stream under a wrapper.
pub async fn serve_stream<S>(
    unit: SimUnit,
    stream: S,
    cancel: CancellationToken,
) -> Result<UnitOutcome, LinkError>
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite,
{
    let faults = unit.faults().clone();
    let (reader, writer) = tokio::io::split(stream);
    let repair = faults.deviates(Deviation::AcceptsBadCrc);
    let miscode = faults.deviates(Deviation::Cobs254);
    let trailing = faults.deviates(Deviation::TrailingCode);
    if !repair && !miscode && !trailing {
        let tx = faulty_unit_tx(link::StreamTx::new(writer), &faults);
        return run_unit(unit, tx, link::StreamRx::new(reader), cancel).await;
    }
    // The unit on two pipes; a copier between each pipe and the stream, which re-frames
    // what its deviation changes and passes the rest through.
    let pipe = 4 * firmware_protocol::MAX_FRAME_SIZE;
    let (unit_in, copier_in) = tokio::io::duplex(pipe);
    let (unit_out, copier_out) = tokio::io::duplex(pipe);
    let tx = faulty_unit_tx(link::StreamTx::new(unit_out), &faults);
    let rx = link::StreamRx::new(unit_in);
    let inbound = async {
        if repair {
            reframe(reader, copier_in, Reframe::RepairCrc).await
        } else {
            reframe(reader, copier_in, Reframe::None).await
        }
    };
    let outbound = async {
        if miscode {
            reframe(copier_out, writer, Reframe::Miscode254).await
        } else if trailing {
            reframe(copier_out, writer, Reframe::TrailingCode).await
        } else {
            reframe(copier_out, writer, Reframe::None).await
        }
    };
    let ended = |end: Result<(), LinkError>| match end {
        Ok(()) => Ok(UnitOutcome::HostDisconnected),
        Err(e) => link_outcome(e),
    };
    tokio::select! {
        outcome = run_unit(unit, tx, rx, cancel) => outcome,
        end = inbound => ended(end),
        end = outbound => ended(end),
    }
}

/// What [`reframe`] does to each frame it copies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reframe {
    /// Nothing: bytes pass unchanged.
    None,
    /// Host frames that decode once their CRC is fixed get the right CRC.
    RepairCrc,
    /// Every frame is re-encoded with the 254-byte COBS bug.
    Miscode254,
    /// A frame whose body ends with a full block gets the trailing `0x01` code.
    TrailingCode,
}

/// Copies frames from `r` to `w` (flushing after every read), changing each as `how`
/// says; frames it cannot change are copied unchanged. Returns at the end of `r`.
async fn reframe(
    mut r: impl tokio::io::AsyncRead + Unpin,
    mut w: impl tokio::io::AsyncWrite + Unpin,
    how: Reframe,
) -> Result<(), LinkError> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut body: Vec<u8> = Vec::new();
    let mut buf = [0u8; 1024];
    loop {
        let n = r
            .read(&mut buf)
            .await
            .map_err(|e| link::stream::link_error_from_io("reading (re-framing)", &e))?;
        if n == 0 {
            return Ok(());
        }
        let chunk = buf.get(..n).unwrap_or(&[]);
        let mut out = Vec::new();
        if how == Reframe::None {
            out.extend_from_slice(chunk);
        }
        for &byte in chunk.iter().filter(|_| how != Reframe::None) {
            if byte != 0 {
                if body.len() <= firmware_protocol::MAX_FRAME_SIZE {
                    body.push(byte);
                }
                continue;
            }
            if body.is_empty() {
                out.push(0);
                continue;
            }
            let changed = match how {
                Reframe::None => None,
                Reframe::RepairCrc => link::raw::with_crc_fixed(&body).filter(|frame| {
                    let mut copy = frame.clone();
                    firmware_protocol::decode_frame::<HostMsg>(&mut copy).is_ok()
                }),
                Reframe::Miscode254 => link::raw::with_miscoded_254(&body),
                Reframe::TrailingCode => link::raw::with_trailing_code(&body),
            };
            match changed {
                // The re-made frame carries both delimiters; the leading one was sent.
                Some(frame) => out.extend_from_slice(frame.get(1..).unwrap_or(&[])),
                None => {
                    out.extend_from_slice(&body);
                    out.push(0);
                }
            }
            body.clear();
        }
        w.write_all(&out)
            .await
            .map_err(|e| link::stream::link_error_from_io("writing (re-framing)", &e))?;
        w.flush()
            .await
            .map_err(|e| link::stream::link_error_from_io("flushing (re-framing)", &e))?;
    }
}

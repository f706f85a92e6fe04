//! slcan: the Lawicel ASCII protocol spoken by common USB-CAN adapters
//! (CANable, CANUSB, many clones) over a serial byte stream.
//!
//! ```text
//! host → adapter   C\r (close)  S8\r (1 Mbit/s)  O\r (open)  tIIILDD…\r (send a standard frame)
//! adapter → host   \r (ok)  \x07 (error)  z\r (sent)  tIIILDD…[TTTT]\r (received frame)
//! ```
//!
//! [`SlcanParser`] is a sans-IO line parser: feed it any chunks of the byte
//! stream, it yields [`SlcanEvent`]s and never panics; lines it cannot use are
//! counted. [`SlcanTx`] / [`SlcanRx`] are its async shells, and
//! [`open_slcan`] runs the `C`/`S`/`O` handshake on a stream.

use std::{fmt, time::Duration};

use firmware_protocol::can::{CanFrame, CanId};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadHalf, WriteHalf};

use crate::link::{
    can::{CanFrameRx, CanFrameTx, CanRxStats},
    stream::link_error_from_io,
    LinkError, LinkErrorKind,
};

/// Longest line the parser keeps (`T` + 8 id + 1 DLC + 16 data + 4
/// timestamp = 30, plus headroom); longer lines are dropped as malformed.
pub const MAX_LINE_BYTES: usize = 32;

/// Longest line [`encode_line`] writes: `t` + 3 + 1 + 16 + `\r`.
pub const MAX_TX_LINE_BYTES: usize = 22;

/// How long [`open_slcan`] waits for the adapter to answer a command.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(1000);

/// Quiet time after the initial close before the setup commands.
const SETTLE: Duration = Duration::from_millis(50);

/// Why a received line was not usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SlcanLineError {
    /// More than [`MAX_LINE_BYTES`] before `\r`.
    #[error("line longer than {MAX_LINE_BYTES} bytes")]
    TooLong,
    /// The first byte is not a known reply or frame.
    #[error("unknown line type {first:#04x}")]
    UnknownType {
        /// The first byte.
        first: u8,
    },
    /// A frame line has the wrong number of characters for its DLC.
    #[error("frame line of {len} bytes does not match its DLC")]
    BadLength {
        /// Line length without `\r`.
        len: usize,
    },
    /// A character that should be a hex digit is not.
    #[error("non-hex character {byte:#04x} in a frame line")]
    NotHex {
        /// The byte.
        byte: u8,
    },
    /// The DLC digit is above 8.
    #[error("DLC {dlc} above 8")]
    BadDlc {
        /// The DLC value.
        dlc: u8,
    },
    /// A standard identifier ≥ 0x800.
    #[error("standard identifier {id:#x} ≥ 0x800")]
    BadId {
        /// The identifier read.
        id: u32,
    },
    /// A line was cut short by a BEL (error) byte.
    #[error("line interrupted by BEL")]
    Interrupted,
}

/// One thing the adapter said.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlcanEvent {
    /// A received classic data frame with a standard identifier.
    Frame(CanFrame),
    /// `\r` (command accepted) or `z\r`/`Z\r` (frame queued for sending).
    Ack,
    /// BEL (0x07): command refused.
    Nack,
    /// A well-formed line the link does not use: extended or remote frames,
    /// version / serial number / status replies.
    Other,
    /// A line that could not be parsed; dropped.
    Malformed(SlcanLineError),
}

/// Counters of a [`SlcanParser`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SlcanStats {
    /// Standard data frames received.
    pub frames: u64,
    /// Acks (`\r`, `z\r`).
    pub acks: u64,
    /// Nacks (BEL).
    pub nacks: u64,
    /// Well-formed lines not used (extended/remote frames, replies).
    pub other: u64,
    /// Lines dropped as malformed.
    pub malformed: u64,
}

fn hex_val(byte: u8) -> Result<u8, SlcanLineError> {
    match byte {
        b'0'..=b'9' => Ok(byte - b'0'),
        b'a'..=b'f' => Ok(byte - b'a' + 10),
        b'A'..=b'F' => Ok(byte - b'A' + 10),
        _ => Err(SlcanLineError::NotHex { byte }),
    }
}

fn hex_u32(digits: &[u8]) -> Result<u32, SlcanLineError> {
    digits
        .iter()
        .try_fold(0u32, |acc, &b| Ok((acc << 4) | u32::from(hex_val(b)?)))
}

/// Checks a frame line body after the type letter: `id_digits` hex id, a
/// DLC digit, then `2·DLC` hex data digits (none for remote frames) and an
/// optional 4-digit timestamp. Returns (id, dlc, data digits).
fn split_frame(
    body: &[u8],
    id_digits: usize,
    remote: bool,
) -> Result<(u32, u8, &[u8]), SlcanLineError> {
    let len = body.len() + 1;
    let bad_len = SlcanLineError::BadLength { len };
    let id_part = body.get(..id_digits).ok_or(bad_len)?;
    let id = hex_u32(id_part)?;
    let dlc_byte = *body.get(id_digits).ok_or(bad_len)?;
    let dlc = hex_val(dlc_byte)?;
    if dlc > 8 {
        return Err(SlcanLineError::BadDlc { dlc });
    }
    let rest = body.get(id_digits + 1..).unwrap_or(&[]);
    let data_digits = if remote { 0 } else { 2 * usize::from(dlc) };
    if rest.len() != data_digits && rest.len() != data_digits + 4 {
        return Err(bad_len);
    }
    for &b in rest {
        hex_val(b)?;
    }
    Ok((id, dlc, rest.get(..data_digits).unwrap_or(&[])))
}

/// Parses one complete line (without its `\r`). Pure; never panics.
pub fn parse_line(line: &[u8]) -> SlcanEvent {
    match parse_line_inner(line) {
        Ok(event) => event,
        Err(e) => SlcanEvent::Malformed(e),
    }
}

fn parse_line_inner(line: &[u8]) -> Result<SlcanEvent, SlcanLineError> {
    let Some((&kind, body)) = line.split_first() else {
        return Ok(SlcanEvent::Ack);
    };
    match kind {
        b'z' | b'Z' if body.is_empty() => Ok(SlcanEvent::Ack),
        b't' => {
            let (id, dlc, digits) = split_frame(body, 3, false)?;
            let id = u16::try_from(id)
                .ok()
                .and_then(CanId::new)
                .ok_or(SlcanLineError::BadId { id })?;
            let mut data = [0u8; 8];
            for (slot, pair) in data.iter_mut().zip(digits.chunks_exact(2)) {
                let (hi, lo) = match pair {
                    [hi, lo] => (hex_val(*hi)?, hex_val(*lo)?),
                    _ => return Err(SlcanLineError::BadLength { len: line.len() }),
                };
                *slot = (hi << 4) | lo;
            }
            let data = data.get(..usize::from(dlc)).unwrap_or(&[]);
            CanFrame::new(id, data)
                .map(SlcanEvent::Frame)
                .ok_or(SlcanLineError::BadDlc { dlc })
        }
        b'T' => split_frame(body, 8, false).map(|_| SlcanEvent::Other),
        b'r' => split_frame(body, 3, true).map(|_| SlcanEvent::Other),
        b'R' => split_frame(body, 8, true).map(|_| SlcanEvent::Other),
        // version, serial number, status flags replies
        b'V' | b'v' | b'N' | b'F' => Ok(SlcanEvent::Other),
        first => Err(SlcanLineError::UnknownType { first }),
    }
}

/// The line that sends `frame`: `tIIIL` + data in upper-case hex + `\r`.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct SlcanLine {
    buf: [u8; MAX_TX_LINE_BYTES],
    len: usize,
}

impl SlcanLine {
    /// The bytes, `\r` included.
    pub fn as_bytes(&self) -> &[u8] {
        self.buf.get(..self.len).unwrap_or(&[])
    }
}

impl fmt::Debug for SlcanLine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "SlcanLine({:?})",
            String::from_utf8_lossy(self.as_bytes())
        )
    }
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

fn hex_digit(nibble: u16) -> u8 {
    HEX.get(usize::from(nibble & 0xF)).copied().unwrap_or(b'0')
}

/// Encodes a standard data frame as an slcan transmit line.
pub fn encode_line(frame: &CanFrame) -> SlcanLine {
    let mut buf = [0u8; MAX_TX_LINE_BYTES];
    let id = frame.id().raw();
    let mut bytes = [
        b't',
        hex_digit(id >> 8),
        hex_digit(id >> 4),
        hex_digit(id),
        hex_digit(u16::from(frame.dlc())),
    ]
    .to_vec();
    for &b in frame.data() {
        bytes.push(hex_digit(u16::from(b) >> 4));
        bytes.push(hex_digit(u16::from(b)));
    }
    bytes.push(b'\r');
    let len = bytes.len().min(MAX_TX_LINE_BYTES);
    if let (Some(dst), Some(src)) = (buf.get_mut(..len), bytes.get(..len)) {
        dst.copy_from_slice(src);
    }
    SlcanLine { buf, len }
}

/// Streaming, sans-IO slcan line parser.
#[derive(Clone)]
pub struct SlcanParser {
    line: [u8; MAX_LINE_BYTES],
    len: usize,
    overflow: bool,
    stats: SlcanStats,
}

impl Default for SlcanParser {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Debug for SlcanParser {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SlcanParser")
            .field("buffered", &self.len)
            .field("overflow", &self.overflow)
            .field("stats", &self.stats)
            .finish()
    }
}

impl SlcanParser {
    /// An empty parser.
    pub const fn new() -> Self {
        SlcanParser {
            line: [0; MAX_LINE_BYTES],
            len: 0,
            overflow: false,
            stats: SlcanStats {
                frames: 0,
                acks: 0,
                nacks: 0,
                other: 0,
                malformed: 0,
            },
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> SlcanStats {
        self.stats
    }

    fn count(&mut self, event: SlcanEvent) -> SlcanEvent {
        let s = &mut self.stats;
        match event {
            SlcanEvent::Frame(_) => s.frames += 1,
            SlcanEvent::Ack => s.acks += 1,
            SlcanEvent::Nack => s.nacks += 1,
            SlcanEvent::Other => s.other += 1,
            SlcanEvent::Malformed(_) => s.malformed += 1,
        }
        event
    }

    /// Consumes `input` up to the first byte that completes an event and
    /// returns it with the unread rest; `(None, [])` when all was consumed.
    /// `\n` is ignored; BEL is a Nack (a line it interrupts is counted
    /// malformed).
    pub fn feed<'a>(&mut self, input: &'a [u8]) -> (Option<SlcanEvent>, &'a [u8]) {
        let mut rest = input;
        while let Some((&byte, tail)) = rest.split_first() {
            rest = tail;
            match byte {
                b'\r' => {
                    let event = if self.overflow {
                        SlcanEvent::Malformed(SlcanLineError::TooLong)
                    } else {
                        parse_line(self.line.get(..self.len).unwrap_or(&[]))
                    };
                    self.len = 0;
                    self.overflow = false;
                    return (Some(self.count(event)), rest);
                }
                0x07 => {
                    if self.len > 0 || self.overflow {
                        self.count(SlcanEvent::Malformed(SlcanLineError::Interrupted));
                    }
                    self.len = 0;
                    self.overflow = false;
                    return (Some(self.count(SlcanEvent::Nack)), rest);
                }
                b'\n' => {}
                _ => {
                    if let Some(slot) = self.line.get_mut(self.len) {
                        *slot = byte;
                        self.len += 1;
                    } else {
                        self.overflow = true;
                    }
                }
            }
        }
        (None, rest)
    }

    /// Every event completed by `input`, in order.
    pub fn events(&mut self, input: &[u8]) -> Vec<SlcanEvent> {
        let mut out = Vec::new();
        let mut rest = input;
        while let (Some(event), tail) = self.feed(rest) {
            out.push(event);
            rest = tail;
        }
        out
    }
}

/// CAN bit rates of the `Sn` command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SlcanBitrate(u8);

impl SlcanBitrate {
    /// 1 Mbit/s (`S8`), the protocol's recommended rate.
    pub const MBIT_1: SlcanBitrate = SlcanBitrate(8);

    /// The setting for `bps`, `None` unless one of 10k, 20k, 50k, 100k,
    /// 125k, 250k, 500k, 800k, 1M.
    pub fn from_bps(bps: u32) -> Option<Self> {
        const RATES: [u32; 9] = [
            10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000,
        ];
        let index = RATES.iter().position(|&r| r == bps)?;
        u8::try_from(index).ok().map(SlcanBitrate)
    }

    /// The command line, e.g. `S8\r`.
    pub fn command(self) -> [u8; 3] {
        [b'S', b'0' + self.0.min(8), b'\r']
    }
}

impl Default for SlcanBitrate {
    fn default() -> Self {
        Self::MBIT_1
    }
}

/// Sends frames as slcan lines on a byte sink.
pub struct SlcanTx<W> {
    writer: W,
}

impl<W> fmt::Debug for SlcanTx<W> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SlcanTx").finish_non_exhaustive()
    }
}

impl<W: AsyncWrite + Unpin> SlcanTx<W> {
    /// Wraps a sink (the adapter must already be open: see [`open_slcan`]).
    pub fn new(writer: W) -> Self {
        SlcanTx { writer }
    }

    async fn write_line(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.writer
            .write_all(bytes)
            .await
            .map_err(|e| link_error_from_io("writing to the slcan adapter", &e))?;
        self.writer
            .flush()
            .await
            .map_err(|e| link_error_from_io("flushing the slcan adapter", &e))
    }

    /// Closes the CAN channel (`C\r`); the adapter stops sending frames.
    pub async fn close(&mut self) -> Result<(), LinkError> {
        self.write_line(b"C\r").await
    }
}

impl<W: AsyncWrite + Unpin> CanFrameTx for SlcanTx<W> {
    /// Writes one `t…\r` line. The adapter's `z\r`/BEL answers arrive on
    /// the receive side and are counted there (acks / nacks).
    async fn send_frame(&mut self, frame: &CanFrame) -> Result<(), LinkError> {
        self.write_line(encode_line(frame).as_bytes()).await
    }
}

/// Receives frames from slcan lines on a byte source.
pub struct SlcanRx<R> {
    reader: R,
    parser: SlcanParser,
    buf: Box<[u8; 1024]>,
    start: usize,
    end: usize,
    last_error: Option<SlcanLineError>,
}

impl<R> fmt::Debug for SlcanRx<R> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SlcanRx")
            .field("parser", &self.parser)
            .finish_non_exhaustive()
    }
}

impl<R: AsyncRead + Unpin> SlcanRx<R> {
    /// Wraps a source.
    pub fn new(reader: R) -> Self {
        SlcanRx {
            reader,
            parser: SlcanParser::new(),
            buf: Box::new([0; 1024]),
            start: 0,
            end: 0,
            last_error: None,
        }
    }

    /// The parser's counters.
    pub fn slcan_stats(&self) -> SlcanStats {
        self.parser.stats()
    }

    /// Why the most recent malformed line was dropped.
    pub fn last_error(&self) -> Option<SlcanLineError> {
        self.last_error
    }

    /// The next event of any kind (cancel-safe: state lives in `self`).
    pub async fn next_event(&mut self) -> Result<SlcanEvent, LinkError> {
        loop {
            if self.start < self.end {
                let input = self.buf.get(self.start..self.end).unwrap_or(&[]);
                let (event, rest) = self.parser.feed(input);
                self.start = self.end - rest.len();
                if let Some(event) = event {
                    if let SlcanEvent::Malformed(e) = event {
                        self.last_error = Some(e);
                    }
                    return Ok(event);
                }
            }
            let n = self
                .reader
                .read(&mut self.buf[..])
                .await
                .map_err(|e| link_error_from_io("reading from the slcan adapter", &e))?;
            if n == 0 {
                return Err(LinkError::new(
                    LinkErrorKind::Disconnected,
                    "slcan adapter: end of stream (0-byte read), unplugged?",
                ));
            }
            self.start = 0;
            self.end = n;
        }
    }

    /// Waits for the adapter's answer to a command: `Ok(true)` ack,
    /// `Ok(false)` nack; frames and other lines meanwhile are dropped
    /// (counted).
    async fn answer(&mut self, what: &str) -> Result<bool, LinkError> {
        let wait = async {
            loop {
                match self.next_event().await? {
                    SlcanEvent::Ack => return Ok(true),
                    SlcanEvent::Nack => return Ok(false),
                    _ => {}
                }
            }
        };
        match tokio::time::timeout(COMMAND_TIMEOUT, wait).await {
            Ok(r) => r,
            Err(_) => Err(LinkError::new(
                LinkErrorKind::Io,
                format_args!(
                    "slcan adapter did not answer {what} within {} ms",
                    COMMAND_TIMEOUT.as_millis()
                ),
            )),
        }
    }

    /// Reads and drops everything until the line is quiet for `quiet`.
    async fn drain(&mut self, quiet: Duration) -> Result<(), LinkError> {
        while let Ok(r) = tokio::time::timeout(quiet, self.next_event()).await {
            r?;
        }
        Ok(())
    }
}

impl<R: AsyncRead + Unpin> CanFrameRx for SlcanRx<R> {
    async fn recv_frame(&mut self) -> Result<CanFrame, LinkError> {
        loop {
            if let SlcanEvent::Frame(frame) = self.next_event().await? {
                return Ok(frame);
            }
        }
    }

    fn rx_stats(&self) -> CanRxStats {
        let s = self.parser.stats();
        CanRxStats {
            frames: s.frames,
            ignored: s.other,
            malformed: s.malformed,
        }
    }
}

/// Runs the adapter handshake on `stream` and splits it: `\rC\r` (abort a
/// partial command, close the channel; answers ignored), then `Sn\r` and
/// `O\r`, each of which must be acknowledged within [`COMMAND_TIMEOUT`].
pub async fn open_slcan<S: AsyncRead + AsyncWrite>(
    stream: S,
    bitrate: SlcanBitrate,
) -> Result<(SlcanTx<WriteHalf<S>>, SlcanRx<ReadHalf<S>>), LinkError> {
    let (r, w) = tokio::io::split(stream);
    let mut tx = SlcanTx::new(w);
    let mut rx = SlcanRx::new(r);
    tx.write_line(b"\rC\r").await?;
    rx.drain(SETTLE).await?;
    for (what, cmd) in [
        ("S (bit rate)", &bitrate.command()[..]),
        ("O (open)", b"O\r"),
    ] {
        tx.write_line(cmd).await?;
        if !rx.answer(what).await? {
            return Err(LinkError::new(
                LinkErrorKind::Io,
                format_args!("slcan adapter refused {what} (BEL)"),
            ));
        }
    }
    Ok((tx, rx))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(id: u16, data: &[u8]) -> CanFrame {
        CanFrame::new(CanId::new(id).unwrap(), data).unwrap()
    }

    #[test]
    fn encodes_lawicel_lines() {
        assert_eq!(
            encode_line(&frame(0x302, &[0x07, 0x00, 0x23, 0x01, 0xab])).as_bytes(),
            b"t302507002301AB\r"
        );
        assert_eq!(encode_line(&frame(0x010, &[])).as_bytes(), b"t0100\r");
        assert_eq!(
            encode_line(&frame(0x7ff, &[0xff; 8])).as_bytes(),
            b"t7FF8FFFFFFFFFFFFFFFF\r"
        );
    }

    #[test]
    fn parses_frames_acks_and_junk() {
        let mut p = SlcanParser::new();
        let ev = p.events(b"\rz\r\x07t0412abcd\rt0412ABCD1234\rT123456782abcd\rr1230\rV1013\rS8\rt8000\rt0413ab\rxx\x07");
        assert_eq!(
            ev,
            vec![
                SlcanEvent::Ack,
                SlcanEvent::Ack,
                SlcanEvent::Nack,
                SlcanEvent::Frame(frame(0x041, &[0xab, 0xcd])),
                SlcanEvent::Frame(frame(0x041, &[0xab, 0xcd])), // with a timestamp
                SlcanEvent::Other,
                SlcanEvent::Other,
                SlcanEvent::Other,
                SlcanEvent::Malformed(SlcanLineError::UnknownType { first: b'S' }),
                SlcanEvent::Malformed(SlcanLineError::BadId { id: 0x800 }),
                SlcanEvent::Malformed(SlcanLineError::BadLength { len: 7 }),
                SlcanEvent::Nack,
            ]
        );
        let s = p.stats();
        assert_eq!(s.malformed, 4, "{s:?}"); // 3 lines + the one BEL interrupted
        assert_eq!((s.frames, s.acks, s.nacks, s.other), (2, 2, 2, 3));
    }

    #[test]
    fn overlong_lines_are_dropped_and_parsing_resumes() {
        let mut p = SlcanParser::new();
        let mut input = vec![b't'; 100];
        input.extend_from_slice(b"\rt0100\r");
        assert_eq!(
            p.events(&input),
            vec![
                SlcanEvent::Malformed(SlcanLineError::TooLong),
                SlcanEvent::Frame(frame(0x010, &[]))
            ]
        );
    }

    #[test]
    fn bitrates() {
        assert_eq!(SlcanBitrate::default().command(), *b"S8\r");
        assert_eq!(SlcanBitrate::from_bps(125_000).unwrap().command(), *b"S4\r");
        assert_eq!(SlcanBitrate::from_bps(1_000_001), None);
    }
}

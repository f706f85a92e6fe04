//! The serial framing of `firmware_protocol` (postcard + CRC-32, COBS, `0x00`
//! delimiters) over any byte stream: a serial port, a pseudo-terminal, a
//! `tokio::io::duplex` pipe, or the serial byte stream under slcan.
//!
//! [`StreamTx`] encodes one frame per message and writes it whole;
//! [`StreamRx`] is a thin async shell around the sans-IO
//! [`firmware_protocol::FrameDecoder`]: it reads whatever the stream gives,
//! feeds it to the decoder and returns the next message, counting every
//! dropped frame in [`LinkStats`].

use std::{fmt, io, marker::PhantomData};

use firmware_protocol::{DecoderStats, Feed, FrameBuf, FrameDecoder, FrameError};
use serde::{de::DeserializeOwned, Serialize};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadHalf, WriteHalf};

use crate::link::{LinkError, LinkErrorKind, LinkStats, MsgRx, MsgTx};

/// Bytes read from the stream in one `read` call.
pub const READ_CHUNK_BYTES: usize = 4096;

/// Rejected tags a [`StreamRx`] keeps between two `take_rejected_tags` calls; more are
/// still counted as decode errors.
const MAX_REJECTED_TAGS: usize = 64;

/// Maps an I/O error to a [`LinkError`]: errors that mean "the other end is
/// gone" (EIO from a hung-up tty, broken pipe, reset, EOF inside a write,
/// ENXIO/ENODEV from an unplugged device) become
/// [`LinkErrorKind::Disconnected`], the rest [`LinkErrorKind::Io`].
pub fn link_error_from_io(what: &str, e: &io::Error) -> LinkError {
    let kind = if is_disconnect(e) {
        LinkErrorKind::Disconnected
    } else {
        LinkErrorKind::Io
    };
    LinkError::new(kind, format_args!("{what}: {e}"))
}

/// True when `e` means the peer or device went away.
pub fn is_disconnect(e: &io::Error) -> bool {
    use io::ErrorKind as K;
    const EIO: i32 = 5;
    const ENXIO: i32 = 6;
    const ENODEV: i32 = 19;
    const ENETDOWN: i32 = 100;
    if matches!(e.raw_os_error(), Some(EIO | ENXIO | ENODEV | ENETDOWN)) {
        return true;
    }
    matches!(
        e.kind(),
        K::BrokenPipe
            | K::ConnectionReset
            | K::ConnectionAborted
            | K::NotConnected
            | K::UnexpectedEof
            | K::WriteZero
    )
}

/// Sends messages of type `M` as serial frames over the byte sink `W`.
pub struct StreamTx<W, M> {
    writer: W,
    frames_sent: u64,
    _msg: PhantomData<fn(&M)>,
}

impl<W, M> fmt::Debug for StreamTx<W, M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StreamTx")
            .field("frames_sent", &self.frames_sent)
            .finish_non_exhaustive()
    }
}

impl<W, M> StreamTx<W, M> {
    /// Wraps a byte sink.
    pub fn new(writer: W) -> Self {
        StreamTx {
            writer,
            frames_sent: 0,
            _msg: PhantomData,
        }
    }

    /// Frames written so far.
    pub fn frames_sent(&self) -> u64 {
        self.frames_sent
    }

    /// The sink.
    pub fn get_ref(&self) -> &W {
        &self.writer
    }

    /// The sink, mutably (writing to it directly can break framing until the
    /// next delimiter; the receiver resynchronises).
    pub fn get_mut(&mut self) -> &mut W {
        &mut self.writer
    }

    /// Gives the sink back.
    pub fn into_inner(self) -> W {
        self.writer
    }
}

impl<W: AsyncWrite + Unpin, M> StreamTx<W, M> {
    /// Writes already framed bytes (one or more whole frames, or anything:
    /// used by fault injection) and flushes.
    pub async fn send_raw(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.writer
            .write_all(bytes)
            .await
            .map_err(|e| link_error_from_io("writing a frame", &e))?;
        self.writer
            .flush()
            .await
            .map_err(|e| link_error_from_io("flushing", &e))
    }
}

/// Encodes `msg` as one wire frame.
pub fn encode_frame_buf<M: Serialize>(msg: &M) -> Result<FrameBuf, LinkError> {
    FrameBuf::encode(msg).map_err(|e| LinkError::new(LinkErrorKind::Encode, e))
}

impl<W: AsyncWrite + Unpin, M: Serialize> MsgTx<M> for StreamTx<W, M> {
    async fn send(&mut self, msg: &M) -> Result<(), LinkError> {
        let frame = encode_frame_buf(msg)?;
        self.send_raw(frame.as_bytes()).await?;
        self.frames_sent = self.frames_sent.wrapping_add(1);
        Ok(())
    }
}

/// Receives messages of type `M` from serial frames on the byte source `R`.
///
/// `recv` is cancel-safe: the decoder state and unread bytes live in the
/// struct, so dropping a pending `recv` (e.g. in `select!`) loses nothing.
pub struct StreamRx<R, M> {
    reader: R,
    decoder: FrameDecoder<M>,
    buf: Box<[u8; READ_CHUNK_BYTES]>,
    start: usize,
    end: usize,
    stats: LinkStats,
    last_error: Option<FrameError>,
    /// The decoder's `dropped_bytes` already counted.
    garbage_seen: u32,
    /// First payload bytes of frames that passed the CRC but did not decode (bounded).
    rejected_tags: Vec<u8>,
}

impl<R, M> fmt::Debug for StreamRx<R, M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StreamRx")
            .field("stats", &self.stats)
            .field("unread", &(self.end - self.start))
            .field("decoder", &self.decoder)
            .finish_non_exhaustive()
    }
}

impl<R, M> StreamRx<R, M> {
    /// Wraps a byte source.
    pub fn new(reader: R) -> Self {
        StreamRx {
            reader,
            decoder: FrameDecoder::new(),
            buf: Box::new([0; READ_CHUNK_BYTES]),
            start: 0,
            end: 0,
            stats: LinkStats::default(),
            last_error: None,
            garbage_seen: 0,
            rejected_tags: Vec::new(),
        }
    }

    /// The decoder's own, finer-grained counters (oversize / framing /
    /// decode errors separately).
    pub fn decoder_stats(&self) -> DecoderStats {
        self.decoder.stats()
    }

    /// Why the most recent dropped frame was dropped.
    pub fn last_error(&self) -> Option<&FrameError> {
        self.last_error.as_ref()
    }

    /// Drops buffered bytes and any partial frame (e.g. after reopening).
    pub fn reset(&mut self) {
        self.start = 0;
        self.end = 0;
        self.decoder.reset();
    }

    /// The source.
    pub fn get_ref(&self) -> &R {
        &self.reader
    }

    /// Gives the source back (buffered bytes are lost).
    pub fn into_inner(self) -> R {
        self.reader
    }

    fn count_error(&mut self, error: FrameError) {
        if let (FrameError::Decode { .. }, Some(tag)) = (&error, self.decoder.rejected_first_byte())
        {
            if self.rejected_tags.len() < MAX_REJECTED_TAGS {
                self.rejected_tags.push(tag);
            }
        }
        match error {
            FrameError::Crc { .. } => self.stats.crc_errors += 1,
            FrameError::Cobs { .. } | FrameError::TooShort { .. } | FrameError::Oversize { .. } => {
                self.stats.decode_errors += 1;
                self.stats.framing_errors += 1;
            }
            _ => self.stats.decode_errors += 1,
        }
        self.last_error = Some(error);
    }

    /// Takes the decoder's dropped-byte count (it wraps at 2³²) into the 64-bit counter.
    fn sync_garbage(&mut self) {
        let now = self.decoder.stats().dropped_bytes;
        self.stats.garbage_units += u64::from(now.wrapping_sub(self.garbage_seen));
        self.garbage_seen = now;
    }
}

impl<R, M: DeserializeOwned> StreamRx<R, M> {
    /// Decodes the next message from the bytes already read, if one is
    /// complete. Never blocks.
    pub fn try_decode_buffered(&mut self) -> Option<M> {
        while self.start < self.end {
            let input = self.buf.get(self.start..self.end).unwrap_or(&[]);
            let (outcome, rest_len) = match self.decoder.feed(input) {
                Feed::Consumed => (None, 0),
                Feed::Message { msg, rest } => (Some(Ok(msg)), rest.len()),
                Feed::Error { error, rest } => (Some(Err(error)), rest.len()),
            };
            self.start = self.end - rest_len;
            match outcome {
                None => {}
                Some(Ok(msg)) => {
                    self.stats.messages += 1;
                    return Some(msg);
                }
                Some(Err(error)) => {
                    self.count_error(error);
                    self.sync_garbage();
                }
            }
        }
        self.start = 0;
        self.end = 0;
        None
    }
}

impl<R: AsyncRead + Unpin, M: DeserializeOwned> MsgRx<M> for StreamRx<R, M> {
    async fn recv(&mut self) -> Result<M, LinkError> {
        loop {
            if let Some(msg) = self.try_decode_buffered() {
                return Ok(msg);
            }
            // Buffer is empty here (try_decode_buffered consumed it all).
            let n = self
                .reader
                .read(&mut self.buf[..])
                .await
                .map_err(|e| link_error_from_io("reading", &e))?;
            if n == 0 {
                return Err(LinkError::new(
                    LinkErrorKind::Disconnected,
                    "end of stream (0-byte read): the other end hung up",
                ));
            }
            self.stats.rx_units += n as u64;
            self.start = 0;
            self.end = n;
        }
    }

    fn stats(&self) -> LinkStats {
        LinkStats {
            trailing_code_frames: u64::from(self.decoder.stats().trailing_code_frames),
            ..self.stats
        }
    }

    fn take_rejected_tags(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.rejected_tags)
    }
}

/// Splits a byte stream into a framed sender of `Tx` and a framed receiver
/// of `Rx`.
pub fn split_stream<S: AsyncRead + AsyncWrite, Tx, Rx>(
    s: S,
) -> (StreamTx<WriteHalf<S>, Tx>, StreamRx<ReadHalf<S>, Rx>) {
    let (r, w) = tokio::io::split(s);
    (StreamTx::new(w), StreamRx::new(r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_protocol::{HostMsg, UnitMsg};

    #[tokio::test]
    async fn byte_by_byte_and_garbage() {
        let (a, b) = tokio::io::duplex(64);
        let (mut tx, _rx_a) = split_stream::<_, HostMsg, UnitMsg>(a);
        let (_tx_b, mut rx) = split_stream::<_, UnitMsg, HostMsg>(b);
        let frame = encode_frame_buf(&HostMsg::Heartbeat { counter: 9 }).unwrap();
        let writer = tokio::spawn(async move {
            tx.send_raw(&[1, 2, 3, 0, 0xff, 0xfe]).await.unwrap();
            for byte in frame.as_bytes() {
                tx.send_raw(std::slice::from_ref(byte)).await.unwrap();
            }
            tx.send(&HostMsg::Vent).await.unwrap();
            tx
        });
        assert_eq!(rx.recv().await.unwrap(), HostMsg::Heartbeat { counter: 9 });
        assert_eq!(rx.recv().await.unwrap(), HostMsg::Vent);
        let s = rx.stats();
        assert_eq!(s.messages, 2);
        assert_eq!(s.crc_errors + s.decode_errors, 2, "{s:?}");
        drop(writer.await.unwrap());
    }

    /// Every byte is accounted for: good frames, framing errors and the bytes they held.
    #[tokio::test]
    async fn garbage_between_frames_is_counted_byte_by_byte() {
        let (a, b) = tokio::io::duplex(4096);
        let (mut tx, _rx_a) = split_stream::<_, HostMsg, UnitMsg>(a);
        let (_tx_b, mut rx) = split_stream::<_, UnitMsg, HostMsg>(b);
        let good = encode_frame_buf(&HostMsg::Heartbeat { counter: 1 }).unwrap();
        let mut oversize = vec![0x55u8; 700];
        oversize.push(0);
        let garbage: [&[u8]; 3] = [b"hello", &[0x02, 0x07, 0x09], &oversize];
        let mut wire = Vec::new();
        for g in garbage {
            wire.extend_from_slice(good.as_bytes());
            wire.extend_from_slice(g);
            wire.push(0);
        }
        wire.extend_from_slice(good.as_bytes());
        let total = wire.len() as u64;
        tx.send_raw(&wire).await.unwrap();
        for _ in 0..4 {
            assert_eq!(rx.recv().await.unwrap(), HostMsg::Heartbeat { counter: 1 });
        }
        let s = rx.stats();
        assert_eq!(s.messages, 4, "{s:?}");
        // "hello" (invalid COBS), 02 07 09 (too short), 700 bytes (oversize).
        assert_eq!(s.framing_errors, 3, "{s:?}");
        assert_eq!(s.decode_errors, 3, "{s:?}");
        assert_eq!(s.garbage_units, 5 + 3 + 700, "{s:?}");
        assert_eq!(s.rx_units, total, "{s:?}");
    }

    #[tokio::test]
    async fn eof_is_disconnected() {
        let (a, b) = tokio::io::duplex(64);
        let (_tx, mut rx) = split_stream::<_, UnitMsg, HostMsg>(b);
        drop(a);
        let e = rx.recv().await.unwrap_err();
        assert_eq!(e.kind, LinkErrorKind::Disconnected);
        // and again, without spinning
        let e = rx.recv().await.unwrap_err();
        assert_eq!(e.kind, LinkErrorKind::Disconnected);
    }
}

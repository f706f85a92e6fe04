//! Serial framing: postcard payload + CRC-32, COBS-encoded, between two
//! `0x00` delimiters.
//!
//! ```text
//! wire frame = 0x00 | COBS( postcard(msg) | crc32_le(postcard(msg)) ) | 0x00
//! ```
//!
//! The CRC is CRC-32/ISO-HDLC (the zlib/Ethernet CRC: polynomial 0x04C11DB7,
//! reflected, init 0xFFFFFFFF, xorout 0xFFFFFFFF, check value 0xCBF43926 for
//! `"123456789"`), computed over the postcard bytes and appended little-endian.
//!
//! Each frame starts *and* ends with a delimiter, so one lost delimiter never
//! merges two frames; receivers ignore empty frames (consecutive `0x00`).
//!
//! [`FrameDecoder`] is a sans-IO streaming decoder with a fixed buffer.

use core::marker::PhantomData;

use serde::{de::DeserializeOwned, Serialize};

/// Length of the CRC trailer inside a frame, bytes.
pub const CRC_LEN: usize = 4;

/// Largest postcard payload of any message, bytes. The largest message is a
/// full [`crate::SampleBatch`] (≤ 504 bytes); the rest is headroom.
pub const MAX_PAYLOAD_SIZE: usize = 512;

/// Largest COBS-encoded body (payload + CRC after COBS), bytes, without the
/// delimiters.
pub const MAX_ENCODED_BODY_SIZE: usize = cobs::max_encoding_length(MAX_PAYLOAD_SIZE + CRC_LEN);

/// Largest frame on the wire including both `0x00` delimiters: 521 bytes.
pub const MAX_FRAME_SIZE: usize = MAX_ENCODED_BODY_SIZE + 2;

/// Wire bytes a frame adds around a postcard payload of `payload_len` bytes:
/// CRC, COBS overhead and both delimiters.
pub const fn framing_overhead(payload_len: usize) -> usize {
    cobs::max_encoding_overhead(payload_len + CRC_LEN) + CRC_LEN + 2
}

const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// CRC-32/ISO-HDLC of `bytes`, as used in every serial frame.
pub fn crc32(bytes: &[u8]) -> u32 {
    CRC32.checksum(bytes)
}

/// Why a message could not be framed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum EncodeError {
    /// postcard could not serialize the message into [`MAX_PAYLOAD_SIZE`]
    /// bytes.
    #[error("message does not serialize into {max} bytes: {source}")]
    Payload {
        /// The postcard error.
        source: postcard::Error,
        /// [`MAX_PAYLOAD_SIZE`].
        max: usize,
    },
    /// The output buffer is shorter than the frame.
    #[error("output buffer of {available} bytes is too small (frame needs up to {needed})")]
    BufferTooSmall {
        /// Bytes needed in the worst case.
        needed: usize,
        /// Bytes given.
        available: usize,
    },
}

/// Encodes `msg` as one complete wire frame (both delimiters included) into
/// `out` and returns the used part. `out` of [`MAX_FRAME_SIZE`] bytes is
/// always large enough for a message of this crate.
pub fn encode_frame<'b, M: Serialize + ?Sized>(
    msg: &M,
    out: &'b mut [u8],
) -> Result<&'b [u8], EncodeError> {
    let mut body = [0u8; MAX_PAYLOAD_SIZE + CRC_LEN];
    let payload_len = {
        let (payload_buf, _) = body.split_at_mut(MAX_PAYLOAD_SIZE);
        postcard::to_slice(msg, payload_buf)
            .map_err(|source| EncodeError::Payload {
                source,
                max: MAX_PAYLOAD_SIZE,
            })?
            .len()
    };
    let crc = crc32(body.get(..payload_len).unwrap_or(&[]));
    let body_len = payload_len + CRC_LEN;
    if let Some(trailer) = body.get_mut(payload_len..body_len) {
        trailer.copy_from_slice(&crc.to_le_bytes());
    }
    let needed = cobs::max_encoding_length(body_len) + 2;
    let too_small = EncodeError::BufferTooSmall {
        needed,
        available: out.len(),
    };
    let Some(out) = out.get_mut(..needed) else {
        return Err(too_small);
    };
    let (first, rest) = out.split_first_mut().ok_or(too_small.clone())?;
    *first = 0;
    let body_src = body.get(..body_len).unwrap_or(&[]);
    let encoded_len = cobs::try_encode(body_src, rest).map_err(|_| too_small.clone())?;
    let end = encoded_len + 2;
    let closing = rest.get_mut(encoded_len).ok_or(too_small.clone())?;
    *closing = 0;
    out.get(..end).ok_or(too_small)
}

/// One encoded frame in a fixed buffer; handy when the frame must outlive
/// the call (e.g. to queue it).
#[derive(Clone)]
pub struct FrameBuf {
    buf: [u8; MAX_FRAME_SIZE],
    len: usize,
}

impl FrameBuf {
    /// Encodes `msg` into a new buffer.
    pub fn encode<M: Serialize + ?Sized>(msg: &M) -> Result<Self, EncodeError> {
        let mut buf = [0u8; MAX_FRAME_SIZE];
        let len = encode_frame(msg, &mut buf)?.len();
        Ok(FrameBuf { buf, len })
    }

    /// The wire bytes of the frame.
    pub fn as_bytes(&self) -> &[u8] {
        self.buf.get(..self.len).unwrap_or(&[])
    }
}

impl core::fmt::Debug for FrameBuf {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("FrameBuf")
            .field("bytes", &self.as_bytes())
            .finish()
    }
}

/// Why a received frame was dropped. Every error costs exactly the frame it
/// was found in; the decoder is ready for the next frame.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// More than [`MAX_ENCODED_BODY_SIZE`] bytes arrived without a
    /// delimiter; everything up to the next `0x00` was discarded.
    #[error("frame longer than {max_bytes} bytes ({discarded_bytes} bytes discarded)")]
    Oversize {
        /// [`MAX_ENCODED_BODY_SIZE`].
        max_bytes: usize,
        /// Bytes thrown away, up to the next delimiter.
        discarded_bytes: usize,
    },
    /// The bytes between two delimiters are not valid COBS.
    #[error("invalid COBS encoding in a {len}-byte frame")]
    Cobs {
        /// Encoded length of the frame.
        len: usize,
    },
    /// The decoded frame is too short to hold a payload and the CRC.
    #[error("frame of {len} decoded bytes is too short")]
    TooShort {
        /// Decoded length.
        len: usize,
    },
    /// The CRC trailer does not match the payload.
    #[error("CRC mismatch: frame says {received:#010x}, payload gives {computed:#010x}")]
    Crc {
        /// The CRC found in the frame.
        received: u32,
        /// The CRC computed over the payload.
        computed: u32,
    },
    /// The CRC matched but the payload is not a valid message.
    #[error("payload is not a valid message: {source}")]
    Decode {
        /// The postcard error.
        source: postcard::Error,
    },
    /// The payload holds a valid message followed by extra bytes.
    #[error("{extra} bytes after the message in the payload")]
    TrailingBytes {
        /// Unused payload bytes.
        extra: usize,
    },
}

/// Counters kept by a [`FrameDecoder`] (wrapping `u32`s).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames decoded into a message.
    pub frames_ok: u32,
    /// Frames dropped for [`FrameError::Crc`].
    pub crc_errors: u32,
    /// Frames dropped for [`FrameError::Oversize`].
    pub oversize_errors: u32,
    /// Frames dropped for [`FrameError::Cobs`] or [`FrameError::TooShort`].
    pub framing_errors: u32,
    /// Frames dropped for [`FrameError::Decode`] or
    /// [`FrameError::TrailingBytes`].
    pub decode_errors: u32,
    /// Bytes (between the delimiters, as received) of every dropped frame: garbage on
    /// the line and the remains of damaged frames (wrapping).
    pub dropped_bytes: u32,
    /// Frames (decoded or not) whose body ends with a `0x01` code byte right after a full
    /// `0xFF` block: the trailing code the spec's encoder must not append (README, "Serial
    /// framing", step 3). Such a frame still decodes; this counts the sender's fault.
    pub trailing_code_frames: u32,
}

/// True when a COBS `body` (between the delimiters) ends with a `0x01` code byte right
/// after a full block (code `0xFF`): the non-canonical trailing code. Walks the code bytes
/// only; a body that is not valid COBS gives false.
pub fn has_trailing_code_after_full_block(body: &[u8]) -> bool {
    let mut i = 0;
    let mut previous = None;
    while let Some(&code) = body.get(i) {
        if code == 0 {
            return false;
        }
        if i + 1 == body.len() {
            return code == 0x01 && previous == Some(0xFF);
        }
        previous = Some(code);
        i += usize::from(code);
    }
    false
}

/// Decodes one frame's bytes *between* the delimiters (COBS body, no
/// `0x00`) in place and deserializes the message.
pub fn decode_body<M: DeserializeOwned>(body: &mut [u8]) -> Result<M, FrameError> {
    let encoded_len = body.len();
    let decoded_len =
        cobs::decode_in_place(body).map_err(|_| FrameError::Cobs { len: encoded_len })?;
    let decoded = body
        .get(..decoded_len)
        .ok_or(FrameError::Cobs { len: encoded_len })?;
    if decoded_len <= CRC_LEN {
        return Err(FrameError::TooShort { len: decoded_len });
    }
    let (payload, trailer) = decoded.split_at(decoded_len - CRC_LEN);
    let mut crc_bytes = [0u8; CRC_LEN];
    crc_bytes.copy_from_slice(trailer);
    let received = u32::from_le_bytes(crc_bytes);
    let computed = crc32(payload);
    if received != computed {
        return Err(FrameError::Crc { received, computed });
    }
    let (msg, rest) =
        postcard::take_from_bytes::<M>(payload).map_err(|source| FrameError::Decode { source })?;
    if !rest.is_empty() {
        return Err(FrameError::TrailingBytes { extra: rest.len() });
    }
    Ok(msg)
}

/// Decodes a single complete wire frame (delimiters optional) held in a
/// mutable buffer. For streams use [`FrameDecoder`].
pub fn decode_frame<M: DeserializeOwned>(frame: &mut [u8]) -> Result<M, FrameError> {
    let start = usize::from(frame.first() == Some(&0));
    let end = match frame.last() {
        Some(0) if frame.len() > start => frame.len() - 1,
        _ => frame.len(),
    };
    let body = frame.get_mut(start..end).unwrap_or(&mut []);
    decode_body(body)
}

/// The outcome of one [`FrameDecoder::feed`] call.
#[derive(Debug, PartialEq, Eq)]
pub enum Feed<'a, M> {
    /// All input was consumed; no frame ended in it.
    Consumed,
    /// A frame ended and decoded; `rest` is the input after its delimiter.
    Message {
        /// The decoded message.
        msg: M,
        /// Unread input.
        rest: &'a [u8],
    },
    /// A frame ended but was dropped; `rest` is the input after its
    /// delimiter.
    Error {
        /// Why it was dropped.
        error: FrameError,
        /// Unread input.
        rest: &'a [u8],
    },
}

/// Streaming, sans-IO frame decoder for messages of type `M` with a fixed
/// buffer of [`MAX_ENCODED_BODY_SIZE`] bytes. Feed it any chunks of the byte
/// stream; it resynchronises at every `0x00`.
pub struct FrameDecoder<M> {
    buf: [u8; MAX_ENCODED_BODY_SIZE],
    len: usize,
    discarded: usize,
    stats: DecoderStats,
    /// First payload byte of the last frame that passed its CRC but did not deserialize.
    rejected_first_byte: Option<u8>,
    _msg: PhantomData<fn() -> M>,
}

/// Decoder for the unit side (receives [`crate::HostMsg`]).
pub type HostMsgDecoder = FrameDecoder<crate::HostMsg>;
/// Decoder for the host side (receives [`crate::UnitMsg`]).
pub type UnitMsgDecoder = FrameDecoder<crate::UnitMsg>;

impl<M> Default for FrameDecoder<M> {
    fn default() -> Self {
        Self::new()
    }
}

impl<M> core::fmt::Debug for FrameDecoder<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("FrameDecoder")
            .field("buffered", &self.len)
            .field("discarding", &self.discarded)
            .field("stats", &self.stats)
            .finish()
    }
}

impl<M> FrameDecoder<M> {
    /// A decoder with an empty buffer.
    pub const fn new() -> Self {
        FrameDecoder {
            buf: [0; MAX_ENCODED_BODY_SIZE],
            len: 0,
            discarded: 0,
            stats: DecoderStats {
                frames_ok: 0,
                crc_errors: 0,
                oversize_errors: 0,
                framing_errors: 0,
                decode_errors: 0,
                dropped_bytes: 0,
                trailing_code_frames: 0,
            },
            rejected_first_byte: None,
            _msg: PhantomData,
        }
    }

    /// Error counters since creation.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// The first payload byte (the message tag) of the most recent frame that ended
    /// with [`FrameError::Decode`]: it passed its CRC but is not a valid message. `None`
    /// when the most recent frame ended otherwise. A unit reports a tag it does not know
    /// with `Fault{UnknownCommand, detail = this byte}` (README, "Serial framing").
    pub fn rejected_first_byte(&self) -> Option<u8> {
        self.rejected_first_byte
    }

    /// Bytes of an unfinished frame currently buffered.
    pub fn buffered_len(&self) -> usize {
        self.len
    }

    /// Drops any partial frame (e.g. after the port was reopened).
    pub fn reset(&mut self) {
        self.len = 0;
        self.discarded = 0;
    }
}

impl<M: DeserializeOwned> FrameDecoder<M> {
    /// Consumes `input` up to and including the first delimiter that ends a
    /// non-empty frame, and reports that frame; call again with `rest`.
    pub fn feed<'a>(&mut self, input: &'a [u8]) -> Feed<'a, M> {
        let mut remaining = input;
        while let Some((&byte, rest)) = remaining.split_first() {
            remaining = rest;
            if byte != 0 {
                if self.discarded > 0 {
                    self.discarded += 1;
                } else if let Some(slot) = self.buf.get_mut(self.len) {
                    *slot = byte;
                    self.len += 1;
                } else {
                    self.discarded = self.len + 1;
                    self.len = 0;
                }
                continue;
            }
            // Delimiter.
            if self.discarded > 0 {
                let discarded_bytes = self.discarded;
                self.discarded = 0;
                self.stats.oversize_errors = self.stats.oversize_errors.wrapping_add(1);
                let n = u32::try_from(discarded_bytes).unwrap_or(u32::MAX);
                self.stats.dropped_bytes = self.stats.dropped_bytes.wrapping_add(n);
                return Feed::Error {
                    error: FrameError::Oversize {
                        max_bytes: MAX_ENCODED_BODY_SIZE,
                        discarded_bytes,
                    },
                    rest: remaining,
                };
            }
            if self.len == 0 {
                continue; // empty frame: leading delimiter or idle fill
            }
            let len = self.len;
            self.len = 0;
            let body = self.buf.get_mut(..len).unwrap_or(&mut []);
            if has_trailing_code_after_full_block(body) {
                self.stats.trailing_code_frames = self.stats.trailing_code_frames.wrapping_add(1);
            }
            let result = decode_body::<M>(body);
            // Decoded in place: the payload starts the buffer.
            self.rejected_first_byte = match &result {
                Err(FrameError::Decode { .. }) => self.buf.first().copied(),
                _ => None,
            };
            let stats = &mut self.stats;
            let counter = match &result {
                Ok(_) => &mut stats.frames_ok,
                Err(FrameError::Crc { .. }) => &mut stats.crc_errors,
                Err(FrameError::Oversize { .. }) => &mut stats.oversize_errors,
                Err(FrameError::Cobs { .. } | FrameError::TooShort { .. }) => {
                    &mut stats.framing_errors
                }
                Err(FrameError::Decode { .. } | FrameError::TrailingBytes { .. }) => {
                    &mut stats.decode_errors
                }
            };
            *counter = counter.wrapping_add(1);
            if result.is_err() {
                let n = u32::try_from(len).unwrap_or(u32::MAX);
                stats.dropped_bytes = stats.dropped_bytes.wrapping_add(n);
            }
            return match result {
                Ok(msg) => Feed::Message {
                    msg,
                    rest: remaining,
                },
                Err(error) => Feed::Error {
                    error,
                    rest: remaining,
                },
            };
        }
        Feed::Consumed
    }

    /// Iterates over every frame that ends in `input`.
    pub fn frames<'d, 'a>(&'d mut self, input: &'a [u8]) -> Frames<'d, 'a, M> {
        Frames {
            decoder: self,
            input,
        }
    }
}

/// Iterator returned by [`FrameDecoder::frames`].
#[derive(Debug)]
pub struct Frames<'d, 'a, M> {
    decoder: &'d mut FrameDecoder<M>,
    input: &'a [u8],
}

impl<M: DeserializeOwned> Iterator for Frames<'_, '_, M> {
    type Item = Result<M, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.decoder.feed(self.input) {
            Feed::Consumed => {
                self.input = &[];
                None
            }
            Feed::Message { msg, rest } => {
                self.input = rest;
                Some(Ok(msg))
            }
            Feed::Error { error, rest } => {
                self.input = rest;
                Some(Err(error))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;
    use crate::HostMsg;

    fn canonical(data: &[u8]) -> std::vec::Vec<u8> {
        let mut out = std::vec![0u8; cobs::max_encoding_length(data.len())];
        let n = cobs::encode(data, &mut out);
        out.truncate(n);
        out
    }

    #[test]
    fn the_trailing_code_after_a_full_block_is_recognised_and_nothing_else() {
        let full = [7u8; 254];
        let body = canonical(&full);
        assert_eq!(body.len(), 255, "the spec's encoder: n + n/254 bytes");
        assert!(!has_trailing_code_after_full_block(&body));
        let mut trailing = body.clone();
        trailing.push(0x01);
        assert!(has_trailing_code_after_full_block(&trailing));
        // Both decode to the same bytes.
        let mut a = body.clone();
        let mut b = trailing.clone();
        let (na, nb) = (
            cobs::decode_in_place(&mut a).unwrap(),
            cobs::decode_in_place(&mut b).unwrap(),
        );
        assert_eq!(a[..na], b[..nb]);
        // A zero after the full block: its codes 0x01 0x01 are needed.
        let mut with_zero = full.to_vec();
        with_zero.push(0);
        assert!(!has_trailing_code_after_full_block(&canonical(&with_zero)));
        // A 0x01 after a block that is not full is data's zero, not the trailing code.
        assert!(!has_trailing_code_after_full_block(&canonical(&[5, 0])));
        // Two full blocks, then the trailing code.
        let mut two = canonical(&[9u8; 508]);
        assert!(!has_trailing_code_after_full_block(&two));
        two.push(0x01);
        assert!(has_trailing_code_after_full_block(&two));
        assert!(!has_trailing_code_after_full_block(&[]));
        assert!(!has_trailing_code_after_full_block(&[0xFF, 1, 2]));
    }

    #[test]
    fn the_decoder_counts_frames_with_the_trailing_code_and_still_decodes_them() {
        // A payload + CRC of exactly 254 non-zero bytes: a one-channel batch of 120 counts
        // without a zero byte (tag 1, t_first 4 bytes, period 1, sequence 1, channel
        // count 1, length 2, counts 240, CRC 4), over t_first values (the CRC must hold no
        // zero byte) so that the body is one full block.
        let mut decoder = crate::UnitMsgDecoder::new();
        let mut tried = 0;
        for (n, t) in (2_100_000u64..2_100_100).map(|t| (120, t)) {
            let batch = crate::UnitMsg::SampleBatch(crate::SampleBatch {
                t_first_us: crate::UnitMicros(t),
                sample_period_us: 100,
                sequence: 1,
                channel_count: 1,
                counts: crate::SampleCounts::from_slice(&std::vec![0x0733; n]).unwrap(),
            });
            let frame = FrameBuf::encode(&batch).unwrap();
            let body = &frame.as_bytes()[1..frame.as_bytes().len() - 1];
            if body.len() != 255 || body[0] != 0xFF {
                continue;
            }
            tried += 1;
            let mut wire = std::vec![0u8];
            wire.extend_from_slice(body);
            wire.extend([0x01, 0x00]);
            let before = decoder.stats().trailing_code_frames;
            match decoder.feed(&wire) {
                Feed::Message { msg, .. } => assert_eq!(msg, batch),
                other => panic!("{other:?}"),
            }
            assert_eq!(decoder.stats().trailing_code_frames, before + 1);
            // The spec's own frame is not counted.
            let _ = decoder.feed(frame.as_bytes());
            assert_eq!(decoder.stats().trailing_code_frames, before + 1);
        }
        assert!(tried > 50, "{tried} frames with a full block");
    }

    proptest::proptest! {
        #[test]
        fn canonical_encodings_never_have_the_trailing_code(
            data in proptest::collection::vec(
                proptest::prop_oneof![9 => 1u8..=255, 1 => proptest::strategy::Just(0u8)],
                0..800,
            )
        ) {
            proptest::prop_assert!(!has_trailing_code_after_full_block(&canonical(&data)));
        }
    }

    #[test]
    fn decode_frame_accepts_with_or_without_delimiters() {
        let frame = FrameBuf::encode(&HostMsg::Vent).unwrap();
        let bytes = frame.as_bytes();
        assert_eq!(bytes.first(), Some(&0));
        assert_eq!(bytes.last(), Some(&0));
        for (a, b) in [(0, bytes.len()), (1, bytes.len() - 1), (1, bytes.len())] {
            let mut copy = [0u8; MAX_FRAME_SIZE];
            let part = &mut copy[..b - a];
            part.copy_from_slice(&bytes[a..b]);
            assert_eq!(decode_frame::<HostMsg>(part), Ok(HostMsg::Vent));
        }
    }

    #[test]
    fn short_and_empty_frames() {
        assert_eq!(
            decode_frame::<HostMsg>(&mut []),
            Err(FrameError::Cobs { len: 0 })
        );
        // COBS of [1, 2] is [3, 1, 2]: too short for a CRC
        assert_eq!(
            decode_frame::<HostMsg>(&mut [3, 1, 2]),
            Err(FrameError::TooShort { len: 2 })
        );
    }

    #[test]
    fn trailing_bytes_are_rejected() {
        // payload Vent (06) + junk byte, with a valid CRC
        let payload = [6u8, 0x55];
        let mut body = [0u8; 6];
        body[..2].copy_from_slice(&payload);
        body[2..].copy_from_slice(&crc32(&payload).to_le_bytes());
        let mut enc = [0u8; 16];
        let n = cobs::encode(&body, &mut enc);
        assert_eq!(
            decode_frame::<HostMsg>(&mut enc[..n]),
            Err(FrameError::TrailingBytes { extra: 1 })
        );
    }

    #[test]
    fn decoder_stats_count_each_kind() {
        let mut d = HostMsgDecoder::new();
        let frame = FrameBuf::encode(&HostMsg::Stop).unwrap();
        let f = frame.as_bytes();
        let mut stream = [0u8; 64];
        stream[..f.len()].copy_from_slice(f);
        stream[f.len()..2 * f.len()].copy_from_slice(f);
        stream[f.len() + 2] ^= 0x01; // corrupt the second frame
        let results: usize = d.frames(&stream[..2 * f.len()]).count();
        assert_eq!(results, 2);
        let s = d.stats();
        assert_eq!(s.frames_ok, 1);
        assert_eq!(s.crc_errors + s.framing_errors, 1);
    }
}

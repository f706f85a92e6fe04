//! Hand-made serial frames, for tests of a receiver (the conformance suite's bad frames, a
//! deliberately broken unit): COBS by hand, and a frame around any payload with any CRC.
//!
//! The framing is the one of firmware-protocol/README.md, "Serial framing":
//! `0x00 | COBS(payload | CRC32_LE(payload)) | 0x00`.

use firmware_protocol::serial::crc32;

/// COBS-encodes `data` (no delimiters): the output holds no zero byte.
pub fn cobs_encode(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + data.len() / 254 + 2);
    let mut code_at = out.len();
    out.push(0);
    let mut code: u8 = 1;
    for &byte in data {
        if byte == 0 {
            out[code_at] = code;
            code_at = out.len();
            out.push(0);
            code = 1;
        } else {
            out.push(byte);
            code += 1;
            if code == 0xFF {
                out[code_at] = code;
                code_at = out.len();
                out.push(0);
                code = 1;
            }
        }
    }
    out[code_at] = code;
    out
}

/// Decodes a COBS body (no delimiters); `None` when it is not valid COBS (a zero byte, or
/// a block that runs past the end).
pub fn cobs_decode(body: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(body.len());
    let mut i = 0;
    while i < body.len() {
        let code = usize::from(body[i]);
        if code == 0 {
            return None;
        }
        let block = body.get(i + 1..i + code)?;
        if block.contains(&0) {
            return None;
        }
        out.extend_from_slice(block);
        i += code;
        if code < 0xFF && i < body.len() {
            out.push(0);
        }
    }
    Some(out)
}

/// A whole frame (both delimiters) around `payload` with the given CRC trailer.
pub fn frame_with_crc(payload: &[u8], crc: u32) -> Vec<u8> {
    let mut body = payload.to_vec();
    body.extend_from_slice(&crc.to_le_bytes());
    let mut frame = vec![0];
    frame.extend(cobs_encode(&body));
    frame.push(0);
    frame
}

/// A whole frame around `payload` with its correct CRC.
pub fn frame_for_payload(payload: &[u8]) -> Vec<u8> {
    frame_with_crc(payload, crc32(payload))
}

/// The body (between the delimiters) re-framed with the correct CRC over its payload, if
/// it is valid COBS and holds more than a CRC; `None` otherwise.
pub fn with_crc_fixed(body: &[u8]) -> Option<Vec<u8>> {
    let decoded = cobs_decode(body)?;
    let payload_len = decoded.len().checked_sub(4).filter(|&n| n > 0)?;
    let payload = decoded.get(..payload_len)?;
    Some(frame_for_payload(payload))
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_protocol::{FrameBuf, HostMsg};

    #[test]
    fn matches_the_crate_encoder() {
        for msg in [
            HostMsg::Heartbeat { counter: 42 },
            HostMsg::Vent,
            HostMsg::Hello {
                protocol_version: 1,
            },
        ] {
            let frame = FrameBuf::encode(&msg).unwrap();
            let bytes = frame.as_bytes();
            let body = &bytes[1..bytes.len() - 1];
            let decoded = cobs_decode(body).unwrap();
            let payload = &decoded[..decoded.len() - 4];
            assert_eq!(frame_for_payload(payload), bytes);
            assert_eq!(with_crc_fixed(body).unwrap(), bytes);
        }
    }

    #[test]
    fn long_runs_and_invalid_bodies() {
        let data: Vec<u8> = (0..600u32).map(|i| (i % 251) as u8).collect();
        let enc = cobs_encode(&data);
        assert!(!enc.contains(&0));
        assert_eq!(cobs_decode(&enc).unwrap(), data);
        let ones = vec![1u8; 300];
        assert_eq!(cobs_decode(&cobs_encode(&ones)).unwrap(), ones);
        assert_eq!(cobs_decode(&[0xFF, 1, 2]), None);
        assert_eq!(cobs_decode(&[2, 0]), None);
        assert_eq!(with_crc_fixed(&[3, 1, 2]), None, "too short for a CRC");
    }
}

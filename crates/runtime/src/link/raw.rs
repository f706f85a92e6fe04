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

/// COBS-encodes `data` as the spec's encoder does (firmware-protocol/README.md, "Serial
/// framing": no trailing `0x01` after a final full block), except that with `miscode_254`
/// every maximal run of exactly 254 non-zero bytes gets the code 0xFE instead of 0xFF: the
/// deliberate encoder bug of `sim-unit --deviate cobs-254`. Runs of other lengths, and
/// everything with `miscode_254` false, encode exactly as firmware_protocol's encoder.
pub fn cobs_encode_spec(data: &[u8], miscode_254: bool) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + data.len() / 254 + 2);
    let segments: Vec<&[u8]> = data.split(|&b| b == 0).collect();
    let last = segments.len().saturating_sub(1);
    for (i, segment) in segments.iter().enumerate() {
        if miscode_254 && segment.len() == 254 {
            out.push(0xFE);
            out.extend_from_slice(segment);
            if i < last {
                out.push(1);
            }
            continue;
        }
        let mut rest = *segment;
        while rest.len() >= 254 {
            let (block, tail) = rest.split_at(254);
            out.push(0xFF);
            out.extend_from_slice(block);
            rest = tail;
        }
        // A zero follows (or this is the last segment): the closing block, omitted only
        // after a full block that ends the data.
        if !rest.is_empty() || i < last || segment.is_empty() {
            out.push(rest.len() as u8 + 1);
            out.extend_from_slice(rest);
        }
    }
    out
}

/// The frame body (between the delimiters) re-encoded by [`cobs_encode_spec`] with the
/// 254-byte bug, as a whole frame; `None` when `body` is not valid COBS.
pub fn with_miscoded_254(body: &[u8]) -> Option<Vec<u8>> {
    let decoded = cobs_decode(body)?;
    let mut frame = vec![0];
    frame.extend(cobs_encode_spec(&decoded, true));
    frame.push(0);
    Some(frame)
}

/// The frame body (between the delimiters) with the trailing `0x01` code byte the spec's
/// encoder must not append, as a whole frame: `Some` only when the body ends with a full
/// block (its last code is 0xFF and covers the body's end): the deliberate encoder bug of
/// `sim-unit --deviate trailing-01`.
pub fn with_trailing_code(body: &[u8]) -> Option<Vec<u8>> {
    let mut i = 0;
    let mut last = None;
    while let Some(&code) = body.get(i) {
        if code == 0 {
            return None;
        }
        last = Some((code, i + usize::from(code)));
        i += usize::from(code);
    }
    match last {
        Some((0xFF, end)) if end == body.len() => {
            let mut frame = vec![0];
            frame.extend_from_slice(body);
            frame.extend([0x01, 0]);
            Some(frame)
        }
        _ => None,
    }
}

/// The lengths of the maximal runs of non-zero bytes in `data` (the COBS blocks before
/// splitting at 254), in order; a zero at either end or two zeros in a row give runs of 0.
pub fn nonzero_runs(data: &[u8]) -> Vec<usize> {
    data.split(|&b| b == 0).map(<[u8]>::len).collect()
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

    /// The spec encoder equals the crate's on sample batches whose body holds runs of every
    /// length around the 254-byte block (ending the frame, or followed by a zero); with the
    /// bug exactly the frames holding a run of 254 differ, and those no longer decode.
    #[test]
    fn spec_encoder_matches_the_crate_and_the_bug_hits_only_254() {
        use firmware_protocol::{decode_frame, SampleBatch, SampleCounts, UnitMicros, UnitMsg};
        let mut seen = std::collections::BTreeSet::new();
        // Two sample periods (1- and 2-byte varints): bodies of both parities.
        for (n, period_us) in (100..140usize).flat_map(|n| [(n, 100), (n, 200)]) {
            // zero_at: a count whose low byte is 0 (a zero inside the counts), or none.
            for zero_at in [None, Some(n - 3), Some(n / 2)] {
                let counts: Vec<u16> = (0..n)
                    .map(|i| {
                        if Some(i) == zero_at {
                            0x0700
                        } else {
                            0x0701 + (i as u16 % 200)
                        }
                    })
                    .collect();
                let msg = UnitMsg::SampleBatch(SampleBatch {
                    t_first_us: UnitMicros(3_000_000),
                    sample_period_us: period_us,
                    sequence: 5,
                    channel_count: 1,
                    counts: SampleCounts::from_slice(&counts).unwrap(),
                });
                let frame = FrameBuf::encode(&msg).unwrap();
                let wire = frame.as_bytes();
                let body = cobs_decode(&wire[1..wire.len() - 1]).unwrap();
                let runs = nonzero_runs(&body);
                seen.extend(runs.iter().copied().filter(|r| (253..=255).contains(r)));
                let mut ours = vec![0];
                ours.extend(cobs_encode_spec(&body, false));
                ours.push(0);
                assert_eq!(ours, wire, "n {n}, zero at {zero_at:?}, runs {runs:?}");
                let bad = with_miscoded_254(&wire[1..wire.len() - 1]).unwrap();
                assert_eq!(bad != wire, runs.contains(&254), "n {n}: runs {runs:?}");
                let mut inner = bad[1..bad.len() - 1].to_vec();
                let decoded = decode_frame::<UnitMsg>(&mut inner);
                assert_eq!(
                    decoded.is_ok(),
                    !runs.contains(&254),
                    "n {n}: runs {runs:?}"
                );
                // The trailing-code bug: only a body ending with a full block, and the
                // frame still decodes to the same message.
                let trailing = with_trailing_code(&wire[1..wire.len() - 1]);
                assert_eq!(
                    trailing.is_some(),
                    runs.last() == Some(&254),
                    "n {n}: runs {runs:?}"
                );
                if let Some(t) = trailing {
                    let mut inner = t[1..t.len() - 1].to_vec();
                    assert!(firmware_protocol::has_trailing_code_after_full_block(
                        &inner
                    ));
                    assert_eq!(decode_frame::<UnitMsg>(&mut inner), Ok(msg.clone()));
                }
            }
        }
        assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![253, 254, 255]);
        assert_eq!(nonzero_runs(&[0, 1, 2, 0, 0, 3]), vec![0, 2, 0, 1]);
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

//! Serial framing properties: round trips through random chunking, garbage
//! resynchronisation, lost bytes, size limits and wire efficiency.

mod common;

use common::*;
use firmware_protocol::{
    serial::{framing_overhead, MAX_ENCODED_BODY_SIZE},
    *,
};
use proptest::prelude::*;

fn frame_of<M: serde::Serialize>(msg: &M) -> Vec<u8> {
    FrameBuf::encode(msg).unwrap().as_bytes().to_vec()
}

/// Feeds `bytes` in the given chunk sizes and collects every result.
fn decode_chunked<M: serde::de::DeserializeOwned>(
    bytes: &[u8],
    chunk_sizes: &[usize],
) -> (Vec<Result<M, FrameError>>, DecoderStats) {
    let mut decoder = FrameDecoder::<M>::new();
    let mut out = Vec::new();
    let mut rest = bytes;
    let mut sizes = chunk_sizes.iter().cycle();
    while !rest.is_empty() {
        let n = (*sizes.next().unwrap_or(&1)).clamp(1, rest.len());
        let (chunk, tail) = rest.split_at(n);
        rest = tail;
        out.extend(decoder.frames(chunk));
    }
    (out, decoder.stats())
}

fn largest_batch() -> UnitMsg {
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(u64::MAX),
        sample_period_us: u32::MAX,
        sequence: u32::MAX,
        channel_count: u8::MAX,
        counts: SampleCounts::from_slice(&[0xffff; MAX_BATCH_COUNTS]).unwrap(),
    })
}

fn largest_config() -> HostMsg {
    let mut cfg = example_config();
    cfg.p0_pa = [i32::MIN; 3];
    cfg.pressure_limit_pa = i32::MIN;
    cfg.sample_rate_hz = u32::MAX;
    cfg.samples_per_batch = u16::MAX;
    cfg.step_period_us = u32::MAX;
    cfg.heartbeat_timeout_ms = u32::MAX;
    cfg.sequence = heapless::Vec::from_slice(&[LineStates::VENTED; MAX_SEQUENCE_STEPS]).unwrap();
    HostMsg::Configure(cfg)
}

#[test]
fn largest_messages_fit_the_documented_limits() {
    let mut buf = [0u8; 1024];
    let batch_payload = postcard::to_slice(&largest_batch(), &mut buf)
        .unwrap()
        .len();
    assert_eq!(batch_payload, 504);
    assert!(batch_payload <= MAX_PAYLOAD_SIZE);
    let cfg_payload = postcard::to_slice(&largest_config(), &mut buf)
        .unwrap()
        .len();
    assert!(cfg_payload <= MAX_PAYLOAD_SIZE, "{cfg_payload}");
    assert_eq!(cfg_payload, 89, "README quotes this");
    let frame = frame_of(&largest_batch());
    assert!(frame.len() <= MAX_FRAME_SIZE);
    assert_eq!(MAX_FRAME_SIZE, 521);
    assert_eq!(frame.len(), 504 + framing_overhead(504));
}

#[test]
fn encode_into_short_buffer_is_an_error() {
    let mut buf = [0u8; 10];
    let err = encode_frame(&largest_batch(), &mut buf).unwrap_err();
    assert!(matches!(err, EncodeError::BufferTooSmall { .. }), "{err:?}");
}

#[test]
fn wire_efficiency_of_a_realistic_batch_is_at_least_80_percent() {
    for samples in [20usize, 48] {
        let msg = realistic_batch(samples);
        let wire = frame_of(&msg).len();
        let sample_bytes = samples * 5 * 2;
        let efficiency = sample_bytes as f64 / wire as f64;
        println!(
            "5 ch × {samples} samples: {sample_bytes} sample bytes in {wire} wire bytes = {:.1} %",
            efficiency * 100.0
        );
        assert!(efficiency >= 0.80, "{efficiency}");
        // the capacity helper's bound is an upper bound of the real size
        assert!(wire <= capacity::serial_batch_frame_bytes(5, samples as u16));
        println!(
            "  bound {} B; max rate at 100 %: serial {} Hz, CAN {} Hz",
            capacity::serial_batch_frame_bytes(5, samples as u16),
            capacity::serial_max_sample_rate_hz(5, samples as u16, 921_600, 1.0),
            capacity::can_max_sample_rate_hz(5, samples as u16, 1_000_000, 1.0)
        );
    }
}

#[test]
fn lost_delimiter_costs_nothing() {
    let a = frame_of(&HostMsg::Vent);
    let b = frame_of(&HostMsg::Heartbeat { counter: 9 });
    let mut stream = a.clone();
    stream.pop(); // trailing delimiter of `a` lost
    stream.extend(&b);
    let (out, _) = decode_chunked::<HostMsg>(&stream, &[3]);
    assert_eq!(
        out,
        vec![Ok(HostMsg::Vent), Ok(HostMsg::Heartbeat { counter: 9 })]
    );
}

#[test]
fn oversize_garbage_is_reported_once_and_skipped() {
    let mut stream = vec![0x55u8; 3 * MAX_ENCODED_BODY_SIZE];
    stream.extend(frame_of(&HostMsg::Stop));
    let (out, stats) = decode_chunked::<HostMsg>(&stream, &[100]);
    assert_eq!(out.len(), 2);
    assert!(
        matches!(out[0], Err(FrameError::Oversize { discarded_bytes, .. }) if discarded_bytes == 3 * MAX_ENCODED_BODY_SIZE)
    );
    assert_eq!(out[1], Ok(HostMsg::Stop));
    assert_eq!(stats.oversize_errors, 1);
    assert_eq!(stats.frames_ok, 1);
}

#[test]
fn corrupted_byte_is_a_crc_error() {
    let mut f = frame_of(&HostMsg::Heartbeat { counter: 77 });
    f[3] ^= 0x10;
    if f[3] == 0 {
        f[3] = 0x20;
    }
    let (out, stats) = decode_chunked::<HostMsg>(&f, &[64]);
    assert_eq!(out.len(), 1);
    assert!(out[0].is_err());
    assert_eq!(stats.frames_ok, 0);
}

#[test]
fn wrong_direction_is_a_decode_error_not_a_panic() {
    // A UnitMsg frame fed to a HostMsg decoder: CRC is fine, payload may or
    // may not parse; it must never panic.
    for (_, msg) in unit_examples() {
        let f = frame_of(&msg);
        let _ = decode_chunked::<HostMsg>(&f, &[7]);
    }
}

#[test]
fn json_round_trip_of_sample_counts() {
    let msg = realistic_batch(3);
    let json = serde_json::to_string(&msg).unwrap();
    let back: UnitMsg = serde_json::from_str(&json).unwrap();
    assert_eq!(back, msg);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn host_msgs_survive_random_chunking(
        msgs in proptest::collection::vec(arb_host_msg(), 1..6),
        chunks in proptest::collection::vec(1usize..64, 1..8),
    ) {
        let stream: Vec<u8> = msgs.iter().flat_map(frame_of).collect();
        let (out, stats) = decode_chunked::<HostMsg>(&stream, &chunks);
        let expected: Vec<Result<HostMsg, FrameError>> = msgs.into_iter().map(Ok).collect();
        prop_assert_eq!(out, expected);
        prop_assert_eq!(stats.crc_errors + stats.framing_errors + stats.decode_errors + stats.oversize_errors, 0);
    }

    #[test]
    fn unit_msgs_survive_random_chunking(
        msgs in proptest::collection::vec(arb_unit_msg(), 1..6),
        chunks in proptest::collection::vec(1usize..600, 1..8),
    ) {
        let stream: Vec<u8> = msgs.iter().flat_map(frame_of).collect();
        for m in &msgs {
            prop_assert!(frame_of(m).len() <= MAX_FRAME_SIZE);
        }
        let (out, _) = decode_chunked::<UnitMsg>(&stream, &chunks);
        let expected: Vec<Result<UnitMsg, FrameError>> = msgs.into_iter().map(Ok).collect();
        prop_assert_eq!(out, expected);
    }

    #[test]
    fn random_bytes_never_panic_and_a_following_frame_decodes(
        garbage in proptest::collection::vec(any::<u8>(), 0..2000),
        msg in arb_unit_msg(),
        chunks in proptest::collection::vec(1usize..300, 1..5),
    ) {
        let mut stream = garbage;
        stream.extend(frame_of(&msg));
        let (out, _) = decode_chunked::<UnitMsg>(&stream, &chunks);
        // Garbage may (very rarely) contain a valid frame, but the real frame
        // must come out last.
        prop_assert_eq!(out.last(), Some(&Ok(msg)));
    }

    #[test]
    fn random_bytes_alone_never_panic(
        garbage in proptest::collection::vec(any::<u8>(), 0..3000),
    ) {
        let _ = decode_chunked::<HostMsg>(&garbage, &[garbage.len().max(1)]);
        let _ = decode_chunked::<UnitMsg>(&garbage, &[17]);
    }

    #[test]
    fn lost_byte_costs_at_most_its_frame(
        msgs in proptest::collection::vec(arb_host_msg(), 3..6),
        victim_frame in 0usize..3,
        victim_byte_seed in any::<usize>(),
    ) {
        let frames: Vec<Vec<u8>> = msgs.iter().map(frame_of).collect();
        let mut stream = Vec::new();
        let mut victim_at = 0;
        for (i, f) in frames.iter().enumerate() {
            if i == victim_frame {
                victim_at = stream.len() + victim_byte_seed % f.len();
            }
            stream.extend(f);
        }
        stream.remove(victim_at);
        let (out, _) = decode_chunked::<HostMsg>(&stream, &[5]);
        let decoded: Vec<HostMsg> = out.into_iter().filter_map(Result::ok).collect();
        // Every frame other than the victim decodes, in order.
        let mut others: Vec<HostMsg> = msgs.clone();
        others.remove(victim_frame);
        let mut it = decoded.iter();
        for m in &others {
            prop_assert!(it.any(|d| d == m), "missing {:?}", m);
        }
        prop_assert!(decoded.len() <= msgs.len());
    }

    #[test]
    fn corrupted_byte_never_yields_a_wrong_message(
        msg in arb_host_msg(),
        pos_seed in any::<usize>(),
        flip in 1u8..=255,
    ) {
        let mut f = frame_of(&msg);
        let pos = 1 + pos_seed % (f.len() - 2);
        f[pos] ^= flip;
        let (out, _) = decode_chunked::<HostMsg>(&f, &[4]);
        for r in out {
            // CRC-32 catches any single corrupted byte
            prop_assert!(r.is_err(), "{:?}", r);
        }
    }
}

#[test]
fn memory_footprint() {
    use core::mem::size_of;
    let decoder = size_of::<FrameDecoder<HostMsg>>();
    let reassembler = size_of::<can::Reassembler<HostMsg>>();
    let frames = size_of::<can::CanFrames>();
    println!(
        "FrameDecoder {decoder} B, Reassembler {reassembler} B, CanFrames {frames} B, UnitMsg {} B",
        size_of::<UnitMsg>()
    );
    assert!(decoder < 600);
    assert!(frames < 1100);
}

#[test]
fn rejected_first_byte_names_the_tag_of_an_undecodable_frame() {
    // Tag 8 is no HostMsg; the CRC is right, so the frame fails in postcard.
    let payload = [8u8];
    let crc = firmware_protocol::serial::crc32(&payload).to_le_bytes();
    let body = [payload[0], crc[0], crc[1], crc[2], crc[3]];
    assert!(
        !body.contains(&0),
        "pick a payload whose CRC has no zero byte"
    );
    let mut frame = vec![0u8, 6];
    frame.extend_from_slice(&body);
    frame.push(0);
    let mut decoder = HostMsgDecoder::new();
    assert!(matches!(
        decoder.feed(&frame),
        Feed::Error {
            error: FrameError::Decode { .. },
            ..
        }
    ));
    assert_eq!(decoder.rejected_first_byte(), Some(8));
    let good = FrameBuf::encode(&HostMsg::Vent).unwrap();
    assert!(matches!(
        decoder.feed(good.as_bytes()),
        Feed::Message { .. }
    ));
    assert_eq!(decoder.rejected_first_byte(), None);
}

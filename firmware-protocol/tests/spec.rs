//! Figures that README.md states about the serial frame, checked against the encoder:
//! the SampleBatch frame-size bound and the table quoting it, and COBS at an exact
//! multiple of 254 bytes.

use firmware_protocol::{
    capacity::serial_batch_frame_bytes, serial::decode_body, FrameBuf, SampleBatch, SampleCounts,
    UnitMicros, UnitMsg,
};

fn readme() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md"))
        .expect("README.md of firmware-protocol")
}

fn batch(t_first_us: u64, period: u32, sequence: u32, channels: u8, counts: &[u16]) -> UnitMsg {
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(t_first_us),
        sample_period_us: period,
        sequence,
        channel_count: channels,
        counts: SampleCounts::from_slice(counts).expect("≤ 240 counts"),
    })
}

/// The worst case of the bound: every varint at its longest, every count byte non-zero
/// (so COBS adds its largest overhead); the bound is then exact from 64 counts on.
#[test]
fn the_frame_size_bound_is_reached_by_the_worst_case_batch_and_never_exceeded() {
    for (channels, samples) in [(5u8, 20u16), (5, 48), (2, 1), (2, 120), (1, 240), (3, 80)] {
        let n = usize::from(channels) * usize::from(samples);
        let bound = serial_batch_frame_bytes(channels, samples);
        let worst = batch(u64::MAX, u32::MAX, u32::MAX, channels, &vec![0xFFFF; n]);
        let frame = FrameBuf::encode(&worst).expect("encodes");
        // The bound counts a 2-byte length varint; under 128 count bytes it takes one.
        let exact = if 2 * n < 128 { bound - 1 } else { bound };
        assert_eq!(frame.as_bytes().len(), exact, "{channels} ch × {samples}");
        // Typical values (small varints, zero bytes in the counts) stay below it.
        let counts: Vec<u16> = (0..n).map(|i| (i * 37 % 4096) as u16).collect();
        let typical = batch(1_234_567_890, 100, 7, channels, &counts);
        let len = FrameBuf::encode(&typical)
            .expect("encodes")
            .as_bytes()
            .len();
        assert!(len < bound, "{channels} ch × {samples}: {len} ≥ {bound}");
    }
}

/// The capacity table's frame sizes and efficiencies are the bound's.
#[test]
fn the_readme_table_quotes_the_bound() {
    let text = readme();
    for samples in [20u16, 48] {
        let bytes = serial_batch_frame_bytes(5, samples);
        let efficiency = 100.0 * f64::from(2 * 5 * samples) / bytes as f64;
        let row = format!(
            "| serial, 5 ch × {samples} samples | {bytes} B/frame | **{efficiency:.1} %** |"
        );
        assert!(text.contains(&row), "README lacks the row {row:?}");
    }
}

/// Finds a batch whose payload + CRC is exactly 254 bytes: its COBS body is 255 bytes
/// (one 0xFF block, no trailing code byte), and a body with a trailing 0x01 decodes too.
#[test]
fn cobs_at_an_exact_multiple_of_254_bytes_has_no_trailing_block() {
    let mut found = 0;
    for shift in 0..40u32 {
        for n in 1..=240usize {
            // Non-zero bytes everywhere: counts 0x0101, non-zero varints.
            let msg = batch(1u64 << shift | 1, 101, 1, 1, &vec![0x0101; n]);
            let frame = FrameBuf::encode(&msg).expect("encodes");
            let bytes = frame.as_bytes();
            let body = &bytes[1..bytes.len() - 1];
            if body.len() != 255 {
                continue;
            }
            found += 1;
            assert_eq!(body[0], 0xFF, "one full block");
            assert!(!body.contains(&0), "COBS output has no zero");
            let mut plain = body.to_vec();
            assert_eq!(decode_body::<UnitMsg>(&mut plain), Ok(msg.clone()));
            let mut trailing = body.to_vec();
            trailing.push(0x01);
            assert_eq!(decode_body::<UnitMsg>(&mut trailing), Ok(msg.clone()));
        }
    }
    assert!(found > 0, "no batch of exactly 254 bytes of payload + CRC");
}

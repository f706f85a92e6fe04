//! Fuzzes the serial FrameDecoder for both directions.
//!
//! Invariants: no panic on any byte stream fed in any chunking; every
//! message that decodes re-encodes to a frame of at most MAX_FRAME_SIZE
//! bytes that decodes to the same message; the decoder's counters add up to
//! the number of results.
#![no_main]

use firmware_protocol::{
    decode_frame, encode_frame, FrameDecoder, HostMsg, UnitMsg, MAX_FRAME_SIZE,
};
use libfuzzer_sys::fuzz_target;
use serde::{de::DeserializeOwned, Serialize};

fn check<M>(data: &[u8], chunk: usize)
where
    M: Serialize + DeserializeOwned + PartialEq + core::fmt::Debug,
{
    let mut decoder = FrameDecoder::<M>::new();
    let mut results = 0u32;
    for piece in data.chunks(chunk) {
        for result in decoder.frames(piece) {
            results += 1;
            if let Ok(msg) = result {
                let mut buf = [0u8; MAX_FRAME_SIZE];
                let frame = encode_frame(&msg, &mut buf).expect("a decoded message re-encodes");
                assert!(frame.len() <= MAX_FRAME_SIZE);
                let mut copy = [0u8; MAX_FRAME_SIZE];
                let copy = &mut copy[..frame.len()];
                copy.copy_from_slice(frame);
                let again: M = decode_frame(copy).expect("re-encoded frame decodes");
                assert_eq!(again, msg);
            }
        }
    }
    let s = decoder.stats();
    let counted =
        s.frames_ok + s.crc_errors + s.oversize_errors + s.framing_errors + s.decode_errors;
    assert_eq!(counted, results);
}

fuzz_target!(|data: &[u8]| {
    let Some((&first, rest)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(first).max(1);
    check::<HostMsg>(rest, chunk);
    check::<UnitMsg>(rest, chunk);
});

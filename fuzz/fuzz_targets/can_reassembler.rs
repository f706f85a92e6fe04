//! Fuzzes the CAN reassemblers of both sides.
//!
//! Input: a sequence of frames, each `[id selector, id low, dlc, data...]`.
//! Invariants: no panic; every message that completes re-encodes to frames
//! that a fresh reassembler turns back into the same message without error.
#![no_main]

use firmware_protocol::can::{encode_host, encode_unit, ids, CanFrame, CanId, Reassembler};
use firmware_protocol::{HostMsg, UnitMsg};
use libfuzzer_sys::fuzz_target;

const ALL_IDS: [u16; 24] = {
    let mut all = [0u16; 24];
    let mut i = 0;
    while i < 12 {
        all[i] = ids::HOST_TO_UNIT[i];
        all[12 + i] = ids::UNIT_TO_HOST[i];
        i += 1;
    }
    all
};

fn frames(mut data: &[u8]) -> impl Iterator<Item = CanFrame> + '_ {
    core::iter::from_fn(move || {
        let (&[sel, lo, dlc], rest) = data.split_first_chunk::<3>()?;
        let id = match ALL_IDS.get(usize::from(sel)) {
            Some(&id) => id,
            None => (u16::from(sel & 0x07) << 8) | u16::from(lo),
        };
        let len = usize::from(dlc % 9).min(rest.len());
        let (payload, rest) = rest.split_at(len);
        data = rest;
        CanFrame::new(CanId::new(id)?, payload)
    })
}

fuzz_target!(|data: &[u8]| {
    let mut host_side = Reassembler::<UnitMsg>::for_host();
    let mut unit_side = Reassembler::<HostMsg>::for_unit();
    for frame in frames(data) {
        if let Ok(Some(msg)) = host_side.push(&frame) {
            let encoded = encode_unit(&msg).expect("decoded unit message re-encodes");
            let mut fresh = Reassembler::<UnitMsg>::for_host();
            let mut last = None;
            for f in &encoded {
                last = fresh.push(f).expect("re-encoded frames reassemble");
            }
            assert_eq!(last, Some(msg));
        }
        if let Ok(Some(msg)) = unit_side.push(&frame) {
            let encoded = encode_host(&msg).expect("decoded host message re-encodes");
            let mut fresh = Reassembler::<HostMsg>::for_unit();
            let mut last = None;
            for f in &encoded {
                last = fresh.push(f).expect("re-encoded frames reassemble");
            }
            assert_eq!(last, Some(msg));
        }
    }
});

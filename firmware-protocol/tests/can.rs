//! CAN mapping: round trips, lost-frame detection, robustness, and the DBC
//! file checked against the encoder with the `can-dbc` parser.

mod common;

use common::{
    can_expect::{expected_host, expected_unit, ExpectedFrame},
    *,
};
use firmware_protocol::{can::*, *};
use proptest::prelude::*;

fn can_safe_micros() -> impl Strategy<Value = UnitMicros> {
    (0u64..=MAX_CAN_TIME_US).prop_map(UnitMicros)
}

fn clamp_times_host(msg: HostMsg) -> HostMsg {
    let c = |t: UnitMicros| UnitMicros(t.0 & MAX_CAN_TIME_US);
    match msg {
        HostMsg::ScheduleLines { at_us, lines } => HostMsg::ScheduleLines {
            at_us: c(at_us),
            lines,
        },
        HostMsg::Start {
            start: StartTime::At(t),
        } => HostMsg::Start {
            start: StartTime::At(c(t)),
        },
        m => m,
    }
}

fn clamp_times_unit(msg: UnitMsg) -> UnitMsg {
    let c = |t: UnitMicros| UnitMicros(t.0 & MAX_CAN_TIME_US);
    match msg {
        UnitMsg::SampleBatch(mut b) => {
            b.t_first_us = c(b.t_first_us);
            UnitMsg::SampleBatch(b)
        }
        UnitMsg::StepEvent {
            step_index,
            cycle_index,
            t_edge_us,
            lines,
        } => UnitMsg::StepEvent {
            step_index,
            cycle_index,
            t_edge_us: c(t_edge_us),
            lines,
        },
        UnitMsg::Status {
            t_unit_us,
            state,
            heartbeat_counter,
            queued_commands,
        } => UnitMsg::Status {
            t_unit_us: c(t_unit_us),
            state,
            heartbeat_counter,
            queued_commands,
        },
        UnitMsg::Fault {
            t_unit_us,
            code,
            detail,
        } => UnitMsg::Fault {
            t_unit_us: c(t_unit_us),
            code,
            detail,
        },
        m => m,
    }
}

fn host_round_trip(msgs: &[HostMsg]) -> Vec<Result<HostMsg, CanDecodeError>> {
    let mut r = Reassembler::<HostMsg>::for_unit();
    let mut out = Vec::new();
    for m in msgs {
        for f in &encode_host(m).unwrap() {
            match r.push(f) {
                Ok(Some(m)) => out.push(Ok(m)),
                Ok(None) => {}
                Err(e) => out.push(Err(e)),
            }
        }
    }
    out
}

fn unit_frames(msgs: &[UnitMsg]) -> Vec<CanFrame> {
    msgs.iter()
        .flat_map(|m| encode_unit(m).unwrap().as_slice().to_vec())
        .collect()
}

fn unit_decode(frames: &[CanFrame]) -> Vec<Result<UnitMsg, CanDecodeError>> {
    let mut r = Reassembler::<UnitMsg>::for_host();
    frames
        .iter()
        .filter_map(|f| r.push(f).transpose())
        .collect()
}

/// Extra messages covering every enum value, both Start modes, the
/// longest sequence table and the largest batch.
fn extra_host() -> Vec<HostMsg> {
    let mut long = example_config();
    long.sequence = heapless::Vec::from_slice(&[example_lines(); MAX_SEQUENCE_STEPS]).unwrap();
    long.p0_pa = [-30_000, 0, i32::MAX];
    let mut empty = example_config();
    empty.sequence.clear();
    vec![HostMsg::Configure(long), HostMsg::Configure(empty)]
}

fn extra_unit() -> Vec<UnitMsg> {
    let mut v = vec![realistic_batch(20), realistic_batch(48)];
    for (i, code) in can::FAULT_CODES.iter().enumerate() {
        v.push(UnitMsg::Fault {
            t_unit_us: UnitMicros(MAX_CAN_TIME_US - i as u64),
            code: *code,
            detail: i as u8,
        });
    }
    for reason in can::NACK_REASONS {
        for command in CommandKind::ALL {
            v.push(UnitMsg::Nack { command, reason });
        }
    }
    for state in can::RUN_STATES {
        v.push(UnitMsg::Status {
            t_unit_us: UnitMicros(1),
            state,
            heartbeat_counter: u32::MAX,
            queued_commands: 255,
        });
    }
    v
}

#[test]
fn examples_round_trip_over_can() {
    let mut host: Vec<HostMsg> = host_examples().into_iter().map(|e| e.1).collect();
    host.extend(extra_host());
    let out = host_round_trip(&host);
    assert_eq!(out, host.into_iter().map(Ok).collect::<Vec<_>>());

    let mut unit: Vec<UnitMsg> = unit_examples().into_iter().map(|e| e.1).collect();
    unit.extend(extra_unit());
    let out = unit_decode(&unit_frames(&unit));
    assert_eq!(out, unit.into_iter().map(Ok).collect::<Vec<_>>());
}

#[test]
fn id_map_priorities() {
    let all: Vec<u16> = ids::HOST_TO_UNIT
        .iter()
        .chain(ids::UNIT_TO_HOST.iter())
        .copied()
        .collect();
    let min = *all.iter().min().unwrap();
    assert_eq!(min, ids::VENT, "Vent has the highest priority");
    let mut sorted = all.clone();
    sorted.sort();
    assert_eq!(sorted[1], ids::FAULT, "faults come right after Vent");
    // samples are the lowest priority
    for id in &all {
        assert!(*id < 0x800);
        if ![ids::SAMPLE_HEADER, ids::SAMPLE_INFO, ids::SAMPLE_DATA].contains(id) {
            assert!(*id < ids::SAMPLE_HEADER);
        }
    }
    sorted.dedup();
    assert_eq!(sorted.len(), all.len(), "ids are unique");
    assert!(CanId::new(0x800).is_none());
    assert_eq!(CanId::new(0x7ff).map(CanId::raw), Some(0x7ff));
}

#[test]
fn times_beyond_48_bits_are_refused() {
    let err = encode_unit(&UnitMsg::Fault {
        t_unit_us: UnitMicros(1 << 48),
        code: FaultCode::WatchdogVent,
        detail: 0,
    })
    .unwrap_err();
    assert!(matches!(
        err,
        CanEncodeError::OutOfRange {
            field: "t_unit_us",
            ..
        }
    ));
}

#[test]
fn lost_sample_frame_drops_only_that_batch() {
    let b1 = realistic_batch(20);
    let mut b2 = realistic_batch(20);
    if let UnitMsg::SampleBatch(b) = &mut b2 {
        b.sequence += 1;
    }
    let f1 = encode_unit(&b1).unwrap();
    let f2 = encode_unit(&b2).unwrap();
    for lost in 0..f1.as_slice().len() {
        let mut frames: Vec<CanFrame> = f1.as_slice().to_vec();
        frames.remove(lost);
        frames.extend_from_slice(f2.as_slice());
        let mut r = Reassembler::<UnitMsg>::for_host();
        let results: Vec<_> = frames
            .iter()
            .filter_map(|f| r.push(f).transpose())
            .collect();
        assert_eq!(results.last(), Some(&Ok(b2.clone())), "lost frame {lost}");
        assert!(
            results.iter().any(Result::is_err),
            "loss of frame {lost} detected"
        );
        assert!(!results.contains(&Ok(b1.clone())));
    }
}

#[test]
fn lost_config_frame_is_detected() {
    let cfg = HostMsg::Configure(example_config());
    let frames = encode_host(&cfg).unwrap();
    for lost in 0..frames.as_slice().len() {
        let mut r = Reassembler::<HostMsg>::for_unit();
        let mut got = Vec::new();
        for (i, f) in frames.as_slice().iter().enumerate() {
            if i != lost {
                got.push(r.push(f));
            }
        }
        assert!(!got.contains(&Ok(Some(cfg.clone()))), "lost {lost}");
        // the next complete configuration still decodes
        let results: Vec<_> = frames.as_slice().iter().map(|f| r.push(f)).collect();
        assert_eq!(results.last(), Some(&Ok(Some(cfg.clone()))));
    }
}

/// Spec ("Frames the unit cannot use"): a frame with an identifier not in the CAN table is
/// ignored: reported to the link layer as `UnknownId` (which drops it without an answer),
/// and a message in progress is not disturbed by it.
#[test]
fn frames_with_unknown_identifiers_are_ignored_mid_message() {
    let cfg = HostMsg::Configure(example_config());
    let frames = encode_host(&cfg).unwrap();
    let stray = CanFrame::new(CanId::new(0x7F0).unwrap(), &[1, 2, 3]).unwrap();
    let mut r = Reassembler::<HostMsg>::for_unit();
    let mut last = None;
    for (i, f) in frames.as_slice().iter().enumerate() {
        if i == 1 {
            assert_eq!(r.push(&stray), Err(CanDecodeError::UnknownId { id: 0x7F0 }));
        }
        last = Some(r.push(f));
    }
    assert_eq!(last, Some(Ok(Some(cfg))));
}

// ---- DBC ----

fn extract(data: &[u8; 8], start: u64, size: u64, signed: bool) -> i64 {
    let raw = u64::from_le_bytes(*data);
    let mask = if size == 64 {
        u64::MAX
    } else {
        (1u64 << size) - 1
    };
    let v = (raw >> start) & mask;
    if signed && size < 64 && v & (1 << (size - 1)) != 0 {
        (v | !mask) as i64
    } else {
        v as i64
    }
}

#[test]
fn dbc_matches_the_encoder() {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pumpbench.dbc")).unwrap();
    let dbc = can_dbc::Dbc::try_from(text.as_str()).expect("DBC parses");
    let find = |id: u16| {
        dbc.messages
            .iter()
            .find(|m| m.id == can_dbc::MessageId::Standard(id))
            .unwrap_or_else(|| panic!("DBC lacks {id:#05x}"))
    };
    // every id in the map is in the DBC, with the right DLC, and nothing else
    let all: Vec<u16> = ids::HOST_TO_UNIT
        .iter()
        .chain(&ids::UNIT_TO_HOST)
        .copied()
        .collect();
    assert_eq!(dbc.messages.len(), all.len());
    for id in &all {
        assert_eq!(
            find(*id).size,
            u64::from(expected_dlc(*id).unwrap()),
            "{id:#05x}"
        );
    }

    let mut cases: Vec<(Vec<CanFrame>, Vec<ExpectedFrame>)> = Vec::new();
    let mut host: Vec<HostMsg> = host_examples().into_iter().map(|e| e.1).collect();
    host.extend(extra_host());
    for m in &host {
        cases.push((
            encode_host(m).unwrap().as_slice().to_vec(),
            expected_host(m),
        ));
    }
    let mut unit: Vec<UnitMsg> = unit_examples().into_iter().map(|e| e.1).collect();
    unit.extend(extra_unit());
    for m in &unit {
        cases.push((
            encode_unit(m).unwrap().as_slice().to_vec(),
            expected_unit(m),
        ));
    }
    let mut seen = std::collections::BTreeSet::new();
    let mut checked_signals = 0;
    for (frames, expected) in cases {
        assert_eq!(frames.len(), expected.len());
        for (frame, (id, signals)) in frames.iter().zip(expected) {
            assert_eq!(frame.id().raw(), id);
            seen.insert(id);
            let msg = find(id);
            assert_eq!(u64::from(frame.dlc()), msg.size, "{}", msg.name);
            let mut data = [0u8; 8];
            data[..frame.data().len()].copy_from_slice(frame.data());
            let mut dbc_names: Vec<&str> = msg.signals.iter().map(|s| s.name.as_str()).collect();
            let mut want_names: Vec<&str> = signals.iter().map(|s| s.0.as_str()).collect();
            dbc_names.sort();
            want_names.sort();
            assert_eq!(dbc_names, want_names, "signals of {}", msg.name);
            for sig in &msg.signals {
                assert_eq!(sig.byte_order, can_dbc::ByteOrder::LittleEndian);
                assert_eq!((sig.factor, sig.offset), (1.0, 0.0));
                assert!(
                    sig.start_bit + sig.size <= msg.size * 8,
                    "{} fits",
                    sig.name
                );
                let signed = sig.value_type == can_dbc::ValueType::Signed;
                let got = extract(&data, sig.start_bit, sig.size, signed);
                let want = signals.iter().find(|s| s.0 == sig.name).unwrap().1;
                assert_eq!(got, want, "{}.{}", msg.name, sig.name);
                checked_signals += 1;
            }
        }
    }
    assert_eq!(seen.len(), all.len(), "every frame kind exercised");
    assert!(checked_signals > 500);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn host_msgs_round_trip(msgs in proptest::collection::vec(arb_host_msg(), 1..5)) {
        let msgs: Vec<HostMsg> = msgs.into_iter().map(clamp_times_host).collect();
        let out = host_round_trip(&msgs);
        prop_assert_eq!(out, msgs.into_iter().map(Ok).collect::<Vec<_>>());
    }

    #[test]
    fn unit_msgs_round_trip(msgs in proptest::collection::vec(arb_unit_msg(), 1..5)) {
        let msgs: Vec<UnitMsg> = msgs.into_iter().map(clamp_times_unit).collect();
        let out = unit_decode(&unit_frames(&msgs));
        prop_assert_eq!(out, msgs.into_iter().map(Ok).collect::<Vec<_>>());
    }

    #[test]
    fn random_frames_never_panic(
        frames in proptest::collection::vec((0u16..0x800, proptest::collection::vec(any::<u8>(), 0..=8)), 0..200),
        t in can_safe_micros(),
    ) {
        let mut host_side = Reassembler::<UnitMsg>::for_host();
        let mut unit_side = Reassembler::<HostMsg>::for_unit();
        for (id, data) in &frames {
            let f = CanFrame::new(CanId::new(*id).unwrap(), data).unwrap();
            let _ = host_side.push(&f);
            let _ = unit_side.push(&f);
        }
        // after any garbage, a complete message still decodes
        let msg = UnitMsg::StepEvent { step_index: 1, cycle_index: 2, t_edge_us: t, lines: example_lines() };
        let results: Vec<_> = encode_unit(&msg).unwrap().as_slice().iter().map(|f| host_side.push(f)).collect();
        prop_assert_eq!(results.last(), Some(&Ok(Some(msg))));
    }
}

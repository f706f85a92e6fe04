//! Golden byte vectors. These exact bytes are the wire format of
//! PROTOCOL_VERSION 1 and are repeated in README.md; changing any of them
//! is a protocol change and must bump PROTOCOL_VERSION (see README
//! "Stability").

mod common;

use firmware_protocol::*;

/// (message, postcard payload hex, wire frame hex), in the order of
/// `common::host_examples()` / `common::unit_examples()`.
const HOST_GOLDEN: &[(&str, &str, &str)] = &[
    ("Hello", "0001", "000106016922de3600"),
    ("Configure", "01c0b802c0b802c0b80280f104e8071f1406010000010100000100000101000001010001d08603f403", "001401c0b802c0b802c0b80280f104e8071f1406010103010101020101030101010301010b01d08603f403fe280f9c00"),
    ("ScheduleLines", "02c0843d010002", "000602c0843d010602d6edf0b200"),
    ("SetLinesNow", "03020202", "00090302020232a74dec00"),
    ("Start(Now)", "0400", "00020405fbd7b52500"),
    ("Start(At)", "040180897a", "000a040180897a1896ba3000"),
    ("Stop", "05", "000605021b68a200"),
    ("Vent", "06", "000606b84a613b00"),
    ("Heartbeat", "072a", "0007072aee4d23d500"),
];
const UNIT_GOLDEN: &[(&str, &str, &str)] = &[
    (
        "HelloReply",
        "0001000100050c904e1008010101",
        "0001020102010e050c904e10080101012fe68bc000",
    ),
    (
        "SampleBatch",
        "01c0843de807070208230156048907bc0a",
        "001601c0843de807070208230156048907bc0a7fe66b3100",
    ),
    (
        "StepEvent",
        "020203908b40010002",
        "0008020203908b400106022ee5ba1400",
    ),
    ("Status", "0387ad4b032a01", "000c0387ad4b032a017f27b97100"),
    ("Fault", "04c096b1020000", "000604c096b1020105f8cac78000"),
    ("Ack", "0501", "000705012cd6a94b00"),
    ("Nack", "060402", "00080604028801ae7100"),
];

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn check<M>(examples: Vec<(&'static str, M)>, golden: &[(&str, &str, &str)])
where
    M: serde::Serialize + serde::de::DeserializeOwned + PartialEq + core::fmt::Debug,
{
    assert_eq!(examples.len(), golden.len());
    for ((name, msg), &(gname, payload_hex, frame_hex)) in examples.into_iter().zip(golden) {
        assert_eq!(name, gname);
        let payload = payload_bytes(&msg);
        assert_eq!(
            common::hex(&payload),
            payload_hex,
            "{name}: postcard payload"
        );
        let mut buf = [0u8; MAX_FRAME_SIZE];
        let frame = encode_frame(&msg, &mut buf).unwrap();
        assert_eq!(common::hex(frame), frame_hex, "{name}: wire frame");
        let mut wire = unhex(frame_hex);
        let decoded: M = decode_frame(&mut wire).unwrap();
        assert_eq!(decoded, msg, "{name}: decode");
    }
}

fn payload_bytes<T: serde::Serialize>(t: &T) -> Vec<u8> {
    let mut buf = vec![0u8; 1024];
    let len = postcard::to_slice(t, &mut buf).unwrap().len();
    buf.truncate(len);
    buf
}

#[test]
fn host_golden_vectors() {
    check(common::host_examples(), HOST_GOLDEN);
}

#[test]
fn unit_golden_vectors() {
    check(common::unit_examples(), UNIT_GOLDEN);
}

#[test]
fn every_variant_has_a_golden_vector() {
    // Exhaustive matches: adding a variant fails to compile until a golden
    // vector (and this list) covers it.
    let host: Vec<HostMsg> = common::host_examples().into_iter().map(|e| e.1).collect();
    for kind in CommandKind::ALL {
        assert!(host.iter().any(|m| m.kind() == kind), "{kind:?}");
    }
    let unit: Vec<UnitMsg> = common::unit_examples().into_iter().map(|e| e.1).collect();
    let tag = |m: &UnitMsg| match m {
        UnitMsg::HelloReply { .. } => 0,
        UnitMsg::SampleBatch(_) => 1,
        UnitMsg::StepEvent { .. } => 2,
        UnitMsg::Status { .. } => 3,
        UnitMsg::Fault { .. } => 4,
        UnitMsg::Ack { .. } => 5,
        UnitMsg::Nack { .. } => 6,
    };
    let mut seen: Vec<u8> = unit.iter().map(tag).collect();
    seen.sort();
    seen.dedup();
    assert_eq!(seen, (0..7).collect::<Vec<u8>>());
}

#[test]
fn crc_parameters_match_the_spec() {
    // CRC-32/ISO-HDLC check value.
    assert_eq!(serial::crc32(b"123456789"), 0xCBF4_3926);
}

#[test]
fn protocol_version_is_one() {
    assert_eq!(PROTOCOL_VERSION, 1);
}

/// (message, CAN frames as `id#data` separated by spaces), same examples.
const CAN_GOLDEN: &[(&str, &str)] = &[
    ("Hello", "070#0100"),
    ("Configure", "080#204e0000204e0000 081#204e0000409c0000 082#e803000050c30000 083#00010504141011ff 084#1f061400f4010000"),
    ("ScheduleLines", "040#40420f00000021"),
    ("SetLinesNow", "041#2a"),
    ("Start(Now)", "042#00000000000000"),
    ("Start(At)", "042#80841e00000001"),
    ("Stop", "020#"),
    ("Vent", "010#"),
    ("Heartbeat", "060#2a000000"),
    ("HelloReply", "078#0100000100050c07 079#102700001008"),
    ("SampleBatch", "300#40420f0000000204 301#07000000e8030000 302#0700230156048907 302#0701bc0a00000000"),
    ("StepEvent", "048#9005100000000221 049#03000000"),
    ("Status", "068#87d6120000000301 069#2a000000"),
    ("Fault", "018#404b4c0000000000"),
    ("Ack", "050#01"),
    ("Nack", "051#0402"),
];

#[test]
fn can_golden_vectors() {
    let host = common::host_examples()
        .into_iter()
        .map(|(n, m)| (n, can::encode_host(&m).unwrap()));
    let unit = common::unit_examples()
        .into_iter()
        .map(|(n, m)| (n, can::encode_unit(&m).unwrap()));
    let all: Vec<_> = host.chain(unit).collect();
    assert_eq!(all.len(), CAN_GOLDEN.len());
    for ((name, frames), &(gname, want)) in all.iter().zip(CAN_GOLDEN) {
        assert_eq!(*name, gname);
        let got: Vec<String> = frames
            .as_slice()
            .iter()
            .map(|f| format!("{:03x}#{}", f.id().raw(), common::hex(f.data())))
            .collect();
        assert_eq!(got.join(" "), want, "{name}");
    }
}

#[test]
fn readme_quotes_every_golden_vector() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    for (name, payload, frame) in HOST_GOLDEN.iter().chain(UNIT_GOLDEN) {
        assert!(
            readme.contains(&format!("`{payload}`")),
            "README lacks payload of {name}"
        );
        assert!(
            readme.contains(&format!("`{frame}`")),
            "README lacks frame of {name}"
        );
    }
    for (name, frames) in CAN_GOLDEN {
        for f in frames.split(' ') {
            assert!(
                readme.contains(&format!("`{f}`")),
                "README lacks CAN frame {f} of {name}"
            );
        }
    }
    assert!(readme.contains(&format!("`PROTOCOL_VERSION` = **{PROTOCOL_VERSION}**")));
    assert!(readme.contains(&format!("`MAX_FRAME_SIZE` = **{MAX_FRAME_SIZE}**")));
    assert!(readme.contains(&format!("`MAX_PAYLOAD_SIZE` = **{MAX_PAYLOAD_SIZE}**")));
}

//! The serial link over real pseudo-terminals: the test plays the unit on
//! the master side, the code under test opens the slave path like a real
//! port (`/dev/pts/N@BAUD`).
#![allow(clippy::disallowed_methods)] // waits on and measures the wall clock; unbounded test pipes

use std::time::Duration;

use firmware_protocol::{
    Capabilities, CommandKind, FirmwareVersion, FrameBuf, HostMsg, SampleBatch, SampleCounts,
    UnitMicros, UnitMsg, PROTOCOL_VERSION,
};
use pumpbench_runtime::link::{
    serial::{open_serial, SerialRx, SerialSpec, SerialTx},
    split_stream, LinkErrorKind, MsgRx, MsgTx, StreamRx, StreamTx,
};
use tokio::{
    io::{AsyncWriteExt, ReadHalf, WriteHalf},
    time::timeout,
};
use tokio_serial::{SerialPort, SerialStream};

const LIMIT: Duration = Duration::from_secs(5);

type Device = (
    StreamTx<WriteHalf<SerialStream>, UnitMsg>,
    StreamRx<ReadHalf<SerialStream>, HostMsg>,
);
type Host = (SerialTx<HostMsg>, SerialRx<UnitMsg>);

/// A pty pair: the host end opened by path (as the app would), the device
/// end framed on the master.
fn pty_link(baud: u32) -> (Host, Device, SerialStream) {
    let (master, slave) = SerialStream::pair().expect("pty pair");
    let path = slave.name().expect("slave has a name");
    let spec: SerialSpec = format!("{path}@{baud}").parse().expect("spec");
    assert_eq!(spec.baud, baud);
    let host = open_serial::<HostMsg, UnitMsg>(&spec).expect("open the slave path");
    // the caller drops the pair's own slave handle after opening, so a hangup
    // is seen by the host only
    (host, split_stream(master), slave)
}

fn hello_reply() -> UnitMsg {
    UnitMsg::HelloReply {
        protocol_version: PROTOCOL_VERSION,
        firmware_version: FirmwareVersion {
            major: 0,
            minor: 1,
            patch: 0,
        },
        capabilities: Capabilities {
            channel_count: 5,
            adc_bits: 12,
            max_sample_rate_hz: 10_000,
            max_sequence_steps: 16,
            schedule_queue_len: 8,
            has_can: true,
            has_serial: true,
            has_line_pressure_sensors: true,
        },
    }
}

fn batch(sequence: u32) -> UnitMsg {
    let counts: Vec<u16> = (0..240u16).map(|i| i.wrapping_mul(17) & 0x0FFF).collect();
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(1_000_000 + u64::from(sequence) * 48_000),
        sample_period_us: 1000,
        sequence,
        channel_count: 5,
        counts: SampleCounts::from_slice(&counts).expect("240 counts fit"),
    })
}

#[tokio::test]
async fn messages_round_trip_both_ways() {
    let ((mut htx, mut hrx), (mut dtx, mut drx), slave) = pty_link(921_600);
    drop(slave);
    htx.send(&HostMsg::Hello {
        protocol_version: PROTOCOL_VERSION,
    })
    .await
    .unwrap();
    let got = timeout(LIMIT, drx.recv()).await.unwrap().unwrap();
    assert_eq!(
        got,
        HostMsg::Hello {
            protocol_version: PROTOCOL_VERSION
        }
    );
    dtx.send(&hello_reply()).await.unwrap();
    for seq in 0..20 {
        dtx.send(&batch(seq)).await.unwrap();
    }
    assert_eq!(
        timeout(LIMIT, hrx.recv()).await.unwrap().unwrap(),
        hello_reply()
    );
    for seq in 0..20 {
        assert_eq!(
            timeout(LIMIT, hrx.recv()).await.unwrap().unwrap(),
            batch(seq)
        );
    }
    let s = hrx.stats();
    assert_eq!((s.messages, s.crc_errors, s.decode_errors), (21, 0, 0));
    assert!(s.rx_units > 20 * 480, "{s:?}");
}

#[tokio::test]
async fn a_sustained_stream_arrives_complete_and_in_order() {
    // About 1 MB, far more than the pty buffers: the unit side waits for the host
    // (back-pressure) and no frame is lost, split or reordered.
    const N: u32 = 2_000;
    let ((_htx, mut hrx), (mut dtx, _drx), slave) = pty_link(921_600);
    drop(slave);
    let writer = tokio::spawn(async move {
        for seq in 0..N {
            dtx.send(&batch(seq)).await.unwrap();
        }
        dtx
    });
    for seq in 0..N {
        assert_eq!(
            timeout(LIMIT, hrx.recv()).await.unwrap().unwrap(),
            batch(seq)
        );
    }
    let _dtx = writer.await.unwrap();
    let s = hrx.stats();
    assert_eq!(
        (s.messages, s.crc_errors, s.decode_errors),
        (u64::from(N), 0, 0)
    );
}

#[tokio::test]
async fn any_baud_rate_opens() {
    for baud in [9_600, 115_200, 1_000_000, 3_000_000] {
        let ((mut htx, _hrx), (_dtx, mut drx), slave) = pty_link(baud);
        drop(slave);
        htx.send(&HostMsg::Vent).await.unwrap();
        assert_eq!(
            timeout(LIMIT, drx.recv()).await.unwrap().unwrap(),
            HostMsg::Vent
        );
    }
    // and the port reports the rate it was opened with
    let (_master, slave) = SerialStream::pair().unwrap();
    let path = slave.name().unwrap();
    drop(slave);
    let port =
        pumpbench_runtime::link::serial::open_port(&format!("{path}@57600").parse().unwrap())
            .unwrap();
    assert_eq!(port.baud_rate().unwrap(), 57_600);
}

#[tokio::test]
async fn garbage_and_a_corrupted_frame_are_skipped_and_counted() {
    let ((_htx, mut hrx), (dtx, _drx), slave) = pty_link(921_600);
    drop(slave);
    let mut raw = dtx.into_inner();
    let mut corrupted = FrameBuf::encode(&UnitMsg::Ack {
        command: CommandKind::Stop,
    })
    .unwrap()
    .as_bytes()
    .to_vec();
    let mid = corrupted.len() / 2;
    corrupted[mid] ^= 0x10;
    assert_ne!(corrupted[mid], 0);
    let good = FrameBuf::encode(&batch(7)).unwrap();
    let garbage: Vec<u8> = (1..=200u8).collect(); // no delimiter: one bad frame
    let mut wire = Vec::new();
    wire.extend_from_slice(&garbage);
    wire.extend_from_slice(&corrupted);
    wire.extend_from_slice(good.as_bytes());
    raw.write_all(&wire).await.unwrap();
    assert_eq!(timeout(LIMIT, hrx.recv()).await.unwrap().unwrap(), batch(7));
    let s = hrx.stats();
    assert_eq!(s.messages, 1);
    assert_eq!(s.crc_errors + s.decode_errors, 2, "{s:?}");
    assert_eq!(s.crc_errors, 1, "the corrupted Ack fails its CRC: {s:?}");
    assert_eq!(s.rx_units, wire.len() as u64);
}

#[tokio::test]
async fn hangup_gives_disconnected_promptly_on_both_halves() {
    let ((mut htx, mut hrx), device, slave) = pty_link(921_600);
    drop(slave);
    // a receive already pending when the adapter is unplugged
    let pending = tokio::spawn(async move {
        let r = hrx.recv().await;
        (r, hrx)
    });
    tokio::time::sleep(Duration::from_millis(50)).await;
    drop(device); // "unplug the USB adapter"
    let (r, mut hrx) = timeout(LIMIT, pending).await.expect("no hang").unwrap();
    assert_eq!(r.unwrap_err().kind, LinkErrorKind::Disconnected);
    // again: still Disconnected, at once (no busy loop, no hang)
    let t0 = std::time::Instant::now();
    for _ in 0..3 {
        let e = timeout(LIMIT, hrx.recv()).await.unwrap().unwrap_err();
        assert_eq!(e.kind, LinkErrorKind::Disconnected);
    }
    assert!(t0.elapsed() < Duration::from_secs(1));
    let e = timeout(LIMIT, htx.send(&HostMsg::Vent))
        .await
        .unwrap()
        .unwrap_err();
    assert_eq!(e.kind, LinkErrorKind::Disconnected, "{e}");
    assert!(e.context.contains("os error 5"), "EIO expected: {e}");
}

#[tokio::test]
async fn a_missing_port_is_an_error_not_a_panic() {
    let e = open_serial::<HostMsg, UnitMsg>(&"/dev/pumpbench-no-such-port@921600".parse().unwrap())
        .unwrap_err();
    assert_eq!(e.kind, LinkErrorKind::Disconnected, "{e}");
    assert!(e.context.contains("/dev/pumpbench-no-such-port"), "{e}");
    // the path of a pty whose master is gone also disappears
    let (master, slave) = SerialStream::pair().unwrap();
    let path = slave.name().unwrap();
    drop((master, slave));
    assert!(open_serial::<HostMsg, UnitMsg>(&SerialSpec::new(path)).is_err());
}

#[tokio::test]
async fn the_same_port_cannot_be_opened_twice() {
    let ((_htx, _hrx), _device, slave) = pty_link(921_600);
    let path = slave.name().unwrap();
    drop(slave);
    let e = open_serial::<HostMsg, UnitMsg>(&SerialSpec::new(path)).unwrap_err();
    assert!(e.to_string().contains("exclusive"), "{e}");
}

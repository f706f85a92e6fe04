//! slcan over a pseudo-terminal: the test plays the USB-CAN adapter on the
//! master side; the code under test opens the slave path via `--can
//! slcan:PATH`. Plus property tests of the line parser.
#![allow(clippy::disallowed_methods)] // waits on and measures the wall clock; unbounded test pipes

use std::time::Duration;

use firmware_protocol::{
    can::{encode_unit, CanFrame, CanId, Reassembler},
    ChannelMask, HostMsg, LineState, LineStates, SampleBatch, SampleCounts, UnitConfig, UnitMicros,
    UnitMsg,
};
use proptest::prelude::*;
use pumpbench_runtime::link::{
    can::{
        open_can,
        slcan::{encode_line, parse_line, SlcanEvent, SlcanParser},
        CanSpec,
    },
    LinkErrorKind, MsgRx, MsgTx,
};
use tokio::{
    io::{AsyncReadExt, AsyncWriteExt},
    sync::mpsc,
    time::timeout,
};
use tokio_serial::{SerialPort, SerialStream};

const LIMIT: Duration = Duration::from_secs(5);

/// How the fake adapter answers.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Mode {
    /// Acks everything, as a CANable does.
    Good,
    /// Refuses `O` with BEL.
    RefusesOpen,
    /// Never answers.
    Silent,
}

/// The fake adapter: every line the host wrote arrives on `lines`; bytes
/// sent on `to_host` are written to the host; dropping `to_host` unplugs it.
struct Adapter {
    spec: CanSpec,
    lines: mpsc::UnboundedReceiver<Vec<u8>>,
    to_host: mpsc::UnboundedSender<Vec<u8>>,
}

fn adapter(mode: Mode) -> Adapter {
    let (mut master, slave) = SerialStream::pair().expect("pty pair");
    let path = slave.name().expect("pty name");
    drop(slave);
    let (line_tx, lines) = mpsc::unbounded_channel();
    let (to_host, mut out_rx) = mpsc::unbounded_channel::<Vec<u8>>();
    tokio::spawn(async move {
        let mut buf = [0u8; 512];
        let mut line = Vec::new();
        let mut open = false;
        loop {
            tokio::select! {
                r = master.read(&mut buf) => {
                    let n = match r { Ok(0) | Err(_) => break, Ok(n) => n };
                    let mut answers = Vec::new();
                    for &b in &buf[..n] {
                        if b != b'\r' {
                            line.push(b);
                            continue;
                        }
                        let answer: &[u8] = match (mode, line.first()) {
                            (Mode::Silent, _) => b"",
                            (_, None | Some(b'C' | b'S')) => b"\r",
                            (Mode::Good, Some(b'O')) => { open = true; b"\r" }
                            (_, Some(b't')) if open => b"z\r",
                            _ => b"\x07",
                        };
                        answers.extend_from_slice(answer);
                        let _ = line_tx.send(std::mem::take(&mut line));
                    }
                    if master.write_all(&answers).await.is_err() { break; }
                }
                out = out_rx.recv() => match out {
                    Some(bytes) => if master.write_all(&bytes).await.is_err() { break },
                    None => break, // unplugged: drops the master
                },
            }
        }
    });
    Adapter {
        spec: format!("slcan:{path}").parse().expect("spec"),
        lines,
        to_host,
    }
}

fn batch_48(sequence: u32) -> UnitMsg {
    let counts: Vec<u16> = (0..240u16).map(|i| (i * 13) & 0x0FFF).collect();
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(2_000_000),
        sample_period_us: 250,
        sequence,
        channel_count: 5,
        counts: SampleCounts::from_slice(&counts).unwrap(),
    })
}

fn configure() -> HostMsg {
    use LineState::{High as H, Low as L};
    let mut cfg = UnitConfig {
        p0_pa: [20_000; 3],
        pressure_limit_pa: 40_000,
        sample_rate_hz: 1000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 48,
        step_period_us: 50_000,
        heartbeat_timeout_ms: 500,
        ..UnitConfig::default()
    };
    for (v1, c, v2) in [
        (L, L, H),
        (H, L, H),
        (H, L, L),
        (H, H, L),
        (H, H, H),
        (L, H, H),
    ] {
        cfg.sequence.push(LineStates { v1, c, v2 }).unwrap();
    }
    HostMsg::Configure(cfg)
}

/// slcan receive lines for a unit message, with a timestamp on every
/// other frame (as adapters with `Z1` send them).
fn unit_lines(msg: &UnitMsg) -> Vec<u8> {
    let mut out = Vec::new();
    for (i, f) in encode_unit(msg).unwrap().as_slice().iter().enumerate() {
        let line = encode_line(f);
        let bytes = line.as_bytes();
        if i % 2 == 1 {
            out.extend_from_slice(&bytes[..bytes.len() - 1]);
            out.extend_from_slice(format!("{:04X}\r", i * 7).as_bytes());
        } else {
            out.extend_from_slice(bytes);
        }
    }
    out
}

#[tokio::test]
async fn host_talks_to_a_fake_adapter() {
    let mut a = adapter(Mode::Good);
    let (mut tx, mut rx) = timeout(LIMIT, open_can::<HostMsg, UnitMsg>(&a.spec))
        .await
        .unwrap()
        .expect("open");
    // handshake: abort partial command, close, 1 Mbit/s, open
    let mut setup = Vec::new();
    for _ in 0..4 {
        setup.push(a.lines.recv().await.unwrap());
    }
    assert_eq!(setup, [&b""[..], b"C", b"S8", b"O"]);

    // host → unit: a 6-frame Configure; the adapter reassembles it
    tx.send(&configure()).await.unwrap();
    tx.send(&HostMsg::Vent).await.unwrap();
    let mut reasm = Reassembler::<HostMsg>::for_unit();
    let mut got = Vec::new();
    while got.len() < 2 {
        let line = timeout(LIMIT, a.lines.recv()).await.unwrap().unwrap();
        let SlcanEvent::Frame(f) = parse_line(&line) else {
            panic!("not a frame line: {line:?}");
        };
        if let Some(m) = reasm.push(&f).unwrap() {
            got.push(m);
        }
    }
    assert_eq!(got, vec![configure(), HostMsg::Vent]);

    // unit → host: two 82-frame batches with junk between the lines
    let mut wire = unit_lines(&batch_48(1));
    wire.extend_from_slice(b"z\rxyz\rt12\r\x07T123456780\rt7FF9\r");
    wire.extend_from_slice(&unit_lines(&batch_48(2)));
    a.to_host.send(wire).unwrap();
    assert_eq!(
        timeout(LIMIT, rx.recv()).await.unwrap().unwrap(),
        batch_48(1)
    );
    assert_eq!(
        timeout(LIMIT, rx.recv()).await.unwrap().unwrap(),
        batch_48(2)
    );
    let s = rx.stats();
    assert_eq!(s.messages, 2);
    assert_eq!(s.rx_units, 164, "{s:?}");
    // xyz, t12, t7FF9 malformed; the extended frame is ignored, not an error
    assert_eq!(s.decode_errors, 3, "{s:?}");
    assert_eq!(s.crc_errors, 0);

    // unplug: recv and send both report Disconnected, promptly
    drop(a.to_host);
    let e = timeout(LIMIT, rx.recv())
        .await
        .expect("no hang")
        .expect_err("nothing more was sent");
    assert_eq!(e.kind, LinkErrorKind::Disconnected, "{e}");
    let e = timeout(LIMIT, tx.send(&HostMsg::Vent))
        .await
        .unwrap()
        .unwrap_err();
    assert_eq!(e.kind, LinkErrorKind::Disconnected, "{e}");
}

#[tokio::test]
async fn an_adapter_that_refuses_open_is_an_error() {
    let a = adapter(Mode::RefusesOpen);
    let e = timeout(LIMIT, open_can::<HostMsg, UnitMsg>(&a.spec))
        .await
        .unwrap()
        .unwrap_err();
    assert_eq!(e.kind, LinkErrorKind::Io);
    assert!(e.context.contains("refused O"), "{e}");
}

#[tokio::test]
async fn a_silent_adapter_times_out() {
    let a = adapter(Mode::Silent);
    let t0 = std::time::Instant::now();
    let e = timeout(LIMIT, open_can::<HostMsg, UnitMsg>(&a.spec))
        .await
        .unwrap()
        .unwrap_err();
    assert!(e.context.contains("did not answer"), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(3));
}

fn arb_frame() -> impl Strategy<Value = CanFrame> {
    (0u16..0x800, proptest::collection::vec(any::<u8>(), 0..=8))
        .prop_map(|(id, data)| CanFrame::new(CanId::new(id).unwrap(), &data).unwrap())
}

proptest! {
    #[test]
    fn random_bytes_never_panic_and_the_parser_resyncs(
        junk in proptest::collection::vec(any::<u8>(), 0..400),
        cuts in proptest::collection::vec(0usize..400, 0..8),
        frame in arb_frame(),
    ) {
        let mut p = SlcanParser::new();
        let mut events = 0u64;
        let mut rest: &[u8] = &junk;
        let mut cuts = cuts;
        cuts.sort_unstable();
        let mut done = 0;
        for cut in cuts {
            let cut = cut.min(junk.len()).saturating_sub(done);
            let (chunk, tail) = rest.split_at(cut.min(rest.len()));
            events += p.events(chunk).len() as u64;
            done += chunk.len();
            rest = tail;
        }
        events += p.events(rest).len() as u64;
        let s = p.stats();
        // every event is counted; a BEL-interrupted line adds one malformed
        prop_assert!(s.frames + s.acks + s.nacks + s.other + s.malformed >= events);
        // after a CR, a valid line parses again
        let mut tail = b"\r".to_vec();
        tail.extend_from_slice(encode_line(&frame).as_bytes());
        let ev = p.events(&tail);
        prop_assert_eq!(ev.last(), Some(&SlcanEvent::Frame(frame)));
    }

    #[test]
    fn any_line_parses_without_panic(line in proptest::collection::vec(any::<u8>(), 0..40)) {
        if let SlcanEvent::Frame(f) = parse_line(&line) {
            // a line that parses as a frame re-encodes to an equivalent line
            let enc = encode_line(&f);
            let bytes = enc.as_bytes();
            prop_assert_eq!(parse_line(&bytes[..bytes.len() - 1]), SlcanEvent::Frame(f));
        }
    }

    #[test]
    fn encode_then_parse_round_trips(frames in proptest::collection::vec(arb_frame(), 1..20), split in 0usize..500) {
        let mut wire = Vec::new();
        for f in &frames {
            let line = encode_line(f);
            let bytes = line.as_bytes();
            prop_assert!(bytes.len() <= 22);
            prop_assert_eq!(parse_line(&bytes[..bytes.len() - 1]), SlcanEvent::Frame(*f));
            wire.extend_from_slice(bytes);
        }
        let (a, b) = wire.split_at(split.min(wire.len()));
        let mut p = SlcanParser::new();
        let mut ev = p.events(a);
        ev.extend(p.events(b));
        let want: Vec<SlcanEvent> = frames.iter().map(|f| SlcanEvent::Frame(*f)).collect();
        prop_assert_eq!(ev, want);
    }

    #[test]
    fn lowercase_hex_is_accepted(frame in arb_frame()) {
        let enc = encode_line(&frame);
        let lower = enc.as_bytes().to_ascii_lowercase();
        prop_assert_eq!(parse_line(&lower[..lower.len() - 1]), SlcanEvent::Frame(frame));
    }
}

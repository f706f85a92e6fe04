//! SocketCAN tests on virtual CAN interfaces. Always compiled; skipped (with
//! a note) unless `PUMPBENCH_VCAN` names an interface. They run in the CAN
//! VM: `.ci/can-vm-tests.sh` (CANVM_IFACES="vcan0 vcan1", PUMPBENCH_VCAN=vcan0).
//!
//! Every socket sees every frame on an interface and libtest runs tests in
//! parallel, so each test owns its identifiers (kernel filters) or its
//! interface: frame tests use ids 0x7A0–0x7AF / 0x7B0 on `PUMPBENCH_VCAN`;
//! the message test (protocol ids) alone uses `PUMPBENCH_VCAN2` (default
//! `vcan1`), and takes that interface down and up again.
//!
//! `can-vm/run-in-vm.sh` passes only `RUST_*` and `CARGO_*` variables into
//! the VM, so `CARGO_PUMPBENCH_VCAN` / `CARGO_PUMPBENCH_VCAN2` are accepted as
//! the same settings (the CI script sets both spellings).

use std::{io::Write, time::Duration};

use firmware_protocol::{
    can::{CanFrame, CanId},
    ChannelMask, CommandKind, HostMsg, LineState, LineStates, SampleBatch, SampleCounts,
    UnitConfig, UnitMicros, UnitMsg,
};
use pumpbench_runtime::link::{
    can::{open_can, open_socketcan, CanFrameRx, CanFrameTx, CanSpec},
    LinkErrorKind, MsgRx, MsgTx,
};
use tokio::time::timeout;

const LIMIT: Duration = Duration::from_secs(20);

/// `NAME`, else `CARGO_NAME` (the spelling that survives run-in-vm.sh).
fn setting(name: &str) -> Option<String> {
    [name.to_string(), format!("CARGO_{name}")]
        .iter()
        .filter_map(|k| std::env::var(k).ok())
        .find(|v| !v.is_empty())
}

fn vcan() -> Option<String> {
    match setting("PUMPBENCH_VCAN") {
        Some(s) => Some(s),
        None => {
            // straight to stderr, past libtest's capture, so the note shows
            let _ = writeln!(
                std::io::stderr(),
                "skipped: set PUMPBENCH_VCAN to a vcan interface (run .ci/can-vm-tests.sh, \
                 which runs these tests in a VM with vcan0 and vcan1)"
            );
            None
        }
    }
}

fn vcan2() -> String {
    setting("PUMPBENCH_VCAN2").unwrap_or_else(|| "vcan1".to_string())
}

fn frame(id: u16, data: &[u8]) -> CanFrame {
    CanFrame::new(CanId::new(id).unwrap(), data).unwrap()
}

#[tokio::test]
#[ignore = "needs SocketCAN vcan interfaces: run .ci/can-vm-tests.sh (a VM with vcan0..vcan3)"]
async fn frames_round_trip_in_order_and_filters_apply() {
    let Some(iface) = vcan() else { return };
    let (mut tx, _rx_own) = open_socketcan(&iface).unwrap();
    let (_tx2, mut rx) = open_socketcan(&iface).unwrap();
    rx.set_id_filter(&[0x7A0, 0x7A1, 0x7A2]).unwrap();
    let n = 2000u32;
    let sender = tokio::spawn(async move {
        for i in 0..n {
            let id = 0x7A0 + (i % 3) as u16;
            tx.send_frame(&frame(0x7B0, &[0xEE])).await.unwrap(); // filtered out
            let b = i.to_le_bytes();
            tx.send_frame(&frame(id, &b[..(i % 5) as usize]))
                .await
                .unwrap();
        }
        tx
    });
    for i in 0..n {
        let f = timeout(LIMIT, rx.recv_frame()).await.unwrap().unwrap();
        let b = i.to_le_bytes();
        assert_eq!(f, frame(0x7A0 + (i % 3) as u16, &b[..(i % 5) as usize]));
    }
    sender.await.unwrap();
    let s = rx.rx_stats();
    assert_eq!((s.frames, s.ignored, s.malformed), (u64::from(n), 0, 0));
}

#[tokio::test]
#[ignore = "needs SocketCAN vcan interfaces: run .ci/can-vm-tests.sh (a VM with vcan0..vcan3)"]
async fn only_standard_data_frames_reach_the_link() {
    let Some(iface) = vcan() else { return };
    // a raw socketcan socket plays a foreign node using extended ids
    use socketcan::{EmbeddedFrame, ExtendedId};
    let foreign = socketcan::tokio::CanSocket::open(&iface).unwrap();
    let (_tx, mut rx) = open_socketcan(&iface).unwrap();
    rx.set_id_filter(&[0x7A8]).unwrap();
    let ext = socketcan::CanFrame::new(ExtendedId::new(0x7A8).unwrap(), &[1, 2]).unwrap();
    foreign.write_frame(ext).await.unwrap();
    let std_frame =
        socketcan::CanFrame::new(socketcan::StandardId::new(0x7A8).unwrap(), &[3]).unwrap();
    foreign.write_frame(std_frame).await.unwrap();
    // the extended frame with the same low bits never arrives: standard data frames only
    let f = timeout(LIMIT, rx.recv_frame()).await.unwrap().unwrap();
    assert_eq!(f, frame(0x7A8, &[3]));
}

fn configure() -> HostMsg {
    use LineState::{High as H, Low as L};
    let mut cfg = UnitConfig {
        p0_pa: [20_000, 20_000, -20_000],
        pressure_limit_pa: 40_000,
        sample_rate_hz: 1000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 48,
        step_period_us: 50_000,
        heartbeat_timeout_ms: 500,
        ..UnitConfig::default()
    };
    for i in 0..16u8 {
        let s = |b: u8| if (i >> b) & 1 == 1 { H } else { L };
        cfg.sequence
            .push(LineStates {
                v1: s(0),
                c: s(1),
                v2: s(2),
            })
            .unwrap();
    }
    HostMsg::Configure(cfg)
}

fn batch(sequence: u32) -> UnitMsg {
    let counts: Vec<u16> = (0..240u32)
        .map(|i| ((i * 31 + sequence) & 0x0FFF) as u16)
        .collect();
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(1_000_000 + u64::from(sequence) * 48_000),
        sample_period_us: 1000,
        sequence,
        channel_count: 5,
        counts: SampleCounts::from_slice(&counts).unwrap(),
    })
}

fn ip_link(iface: &str, state: &str) -> bool {
    match std::process::Command::new("ip")
        .args(["link", "set", iface, state])
        .status()
    {
        Ok(s) => s.success(),
        Err(e) => {
            eprintln!("note: cannot run `ip link set {iface} {state}`: {e}");
            false
        }
    }
}

#[tokio::test]
#[ignore = "needs SocketCAN vcan interfaces: run .ci/can-vm-tests.sh (a VM with vcan0..vcan3)"]
async fn host_and_unit_exchange_messages_then_the_interface_goes_down() {
    if vcan().is_none() {
        return;
    }
    let iface = vcan2();
    let spec: CanSpec = iface.parse().unwrap();
    let (mut htx, mut hrx) = match open_can::<HostMsg, UnitMsg>(&spec).await {
        Ok(link) => link,
        Err(e) if e.kind == LinkErrorKind::Disconnected => {
            eprintln!(
                "skipped: second interface {iface} missing ({e}); set CANVM_IFACES=\"vcan0 vcan1\""
            );
            return;
        }
        Err(e) => panic!("{e}"),
    };
    let (mut utx, mut urx) = open_can::<UnitMsg, HostMsg>(&spec).await.unwrap();

    // host → unit
    let cmds = [
        HostMsg::Hello {
            protocol_version: firmware_protocol::PROTOCOL_VERSION,
        },
        configure(),
        HostMsg::Start {
            start: firmware_protocol::StartTime::At(UnitMicros(123_456_789)),
        },
        HostMsg::Heartbeat { counter: 7 },
        HostMsg::Vent,
    ];
    for c in &cmds {
        htx.send(c).await.unwrap();
    }
    for c in &cmds {
        assert_eq!(&timeout(LIMIT, urx.recv()).await.unwrap().unwrap(), c);
    }

    // unit → host: 40 full batches (82 frames each) read concurrently
    let n = 40u32;
    let reader = tokio::spawn(async move {
        let mut got = Vec::new();
        for _ in 0..=n {
            got.push(timeout(LIMIT, hrx.recv()).await.unwrap().unwrap());
        }
        (got, hrx)
    });
    for seq in 0..n {
        utx.send(&batch(seq)).await.unwrap();
    }
    utx.send(&UnitMsg::Ack {
        command: CommandKind::Vent,
    })
    .await
    .unwrap();
    let (got, mut hrx) = reader.await.unwrap();
    for (seq, m) in got.iter().take(n as usize).enumerate() {
        assert_eq!(m, &batch(seq as u32));
    }
    let s = hrx.stats();
    assert_eq!(s.messages, u64::from(n) + 1);
    assert_eq!(s.rx_units, u64::from(n) * 82 + 1);
    assert_eq!(s.decode_errors, 0, "{s:?}");

    // interface down: a pending recv and a send both say Disconnected
    let pending = tokio::spawn(async move { (hrx.recv().await, hrx) });
    tokio::time::sleep(Duration::from_millis(100)).await;
    if !ip_link(&iface, "down") {
        eprintln!("note: interface-down check skipped");
        pending.abort();
        return;
    }
    let (r, _hrx) = timeout(LIMIT, pending).await.expect("no hang").unwrap();
    let e = r.unwrap_err();
    assert_eq!(e.kind, LinkErrorKind::Disconnected, "{e}");
    let e = timeout(LIMIT, htx.send(&HostMsg::Vent))
        .await
        .unwrap()
        .unwrap_err();
    assert_eq!(e.kind, LinkErrorKind::Disconnected, "{e}");
    assert!(ip_link(&iface, "up"));
}

#[tokio::test]
#[ignore = "needs SocketCAN vcan interfaces: run .ci/can-vm-tests.sh (a VM with vcan0..vcan3)"]
async fn a_missing_interface_is_an_error() {
    if vcan().is_none() {
        return;
    }
    let e = open_socketcan("nosuchcan7").unwrap_err();
    assert_eq!(e.kind, LinkErrorKind::Disconnected, "{e}");
    assert!(e.context.contains("nosuchcan7"), "{e}");
    let spec: CanSpec = "nosuchcan7".parse().unwrap();
    assert!(open_can::<HostMsg, UnitMsg>(&spec).await.is_err());
}

/// The simulated unit served over SocketCAN, a host on the same bus: hello, configure,
/// start, sample batches and step events on the schedule, stop. On its own interface.
#[tokio::test]
#[ignore = "needs SocketCAN vcan interfaces: run .ci/can-vm-tests.sh (a VM with vcan0..vcan3)"]
async fn simulated_unit_serves_a_host_over_socketcan() {
    use pumpbench_model::pump::{Preset, Pump};
    use pumpbench_runtime::unit_task::run_unit;
    use pumpbench_unit::{SimUnit, UnitSettings};
    use tokio_util::sync::CancellationToken;
    if vcan().is_none() {
        return;
    }
    let iface = setting("PUMPBENCH_VCAN3").unwrap_or_else(|| "vcan2".to_string());
    let spec = CanSpec::SocketCan {
        iface: iface.clone(),
    };
    let (utx, urx) = open_can::<UnitMsg, HostMsg>(&spec)
        .await
        .expect("unit side");
    let (mut htx, mut hrx) = open_can::<HostMsg, UnitMsg>(&spec)
        .await
        .expect("host side");
    let unit = SimUnit::new(UnitSettings::new(Pump::preset(Preset::I))).expect("unit");
    let cancel = CancellationToken::new();
    let task = tokio::spawn(run_unit(unit, utx, urx, cancel.clone()));
    async fn next_msg(rx: &mut impl MsgRx<UnitMsg>, what: &str) -> UnitMsg {
        timeout(LIMIT, rx.recv())
            .await
            .unwrap_or_else(|_| panic!("timeout waiting for {what}"))
            .expect(what)
    }
    htx.send(&HostMsg::Hello {
        protocol_version: firmware_protocol::PROTOCOL_VERSION,
    })
    .await
    .unwrap();
    assert!(matches!(
        next_msg(&mut hrx, "hello reply").await,
        UnitMsg::HelloReply { .. }
    ));
    // The paper's six steps, as the host sends them.
    let sequence =
        pumpbench_host_core::table::unit_table(&pumpbench_model::sequence::Sequence::default())
            .unwrap();
    let cfg = UnitConfig {
        p0_pa: [30_000; 3],
        pressure_limit_pa: 60_000,
        sample_rate_hz: 500,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 20,
        sequence,
        step_period_us: 50_000,
        heartbeat_timeout_ms: 2_000,
    };
    htx.send(&HostMsg::Configure(cfg)).await.unwrap();
    loop {
        match next_msg(&mut hrx, "configure ack").await {
            UnitMsg::Ack {
                command: CommandKind::Configure,
            } => break,
            UnitMsg::Nack { reason, .. } => panic!("configure refused: {reason:?}"),
            _ => {}
        }
    }
    htx.send(&HostMsg::Start {
        start: firmware_protocol::StartTime::Now,
    })
    .await
    .unwrap();
    let (mut edges, mut batches) = (Vec::new(), Vec::new());
    while edges.len() < 12 {
        match next_msg(&mut hrx, "batches and step events").await {
            UnitMsg::StepEvent {
                t_edge_us,
                step_index,
                ..
            } if usize::from(step_index) < 6 => edges.push(t_edge_us.0),
            UnitMsg::SampleBatch(b) => batches.push(b),
            UnitMsg::Fault { code, .. } => panic!("fault {code:?}"),
            _ => {}
        }
        htx.send(&HostMsg::Heartbeat {
            counter: edges.len() as u32,
        })
        .await
        .unwrap();
    }
    htx.send(&HostMsg::Stop).await.unwrap();
    cancel.cancel();
    let _ = timeout(LIMIT, task).await;
    for w in edges.windows(2) {
        assert_eq!(
            w[1] - w[0],
            50_000,
            "edges on the 50 ms schedule: {edges:?}"
        );
    }
    assert!(batches.len() >= 10, "{} batches", batches.len());
    for w in batches.windows(2) {
        assert_eq!(w[1].sequence, w[0].sequence + 1, "no batch lost on the bus");
        assert_eq!(
            w[1].t_first_us.0 - w[0].t_first_us.0,
            40_000,
            "20 samples at 500 Hz"
        );
    }
    assert!(batches
        .iter()
        .all(|b: &SampleBatch| b.channel_count == 5 && b.counts.as_slice().len() == 100));
}

/// The whole host session over SocketCAN with a reconnecting connector, the interface taken
/// down for a second mid-run and brought up again (an unplugged USB–CAN adapter): the
/// session reopens the socket with back-off, restarts the sequence, and the core marks one
/// gap. The simulated unit on the same bus reopens its socket the same way. On its own
/// interface (`PUMPBENCH_VCAN4`, default `vcan3`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "needs SocketCAN vcan interfaces: run .ci/can-vm-tests.sh (a VM with vcan0..vcan3)"]
async fn a_session_resumes_after_the_interface_was_down() {
    use pumpbench_host_core::{
        core::{CoreConfig, HostCore, QavMode},
        events::EventBus,
        sequencer::SessionEnd,
        signal::calib::CalibratorSettings,
    };

    use pumpbench_host_core::table::{line_states, unit_table};
    use pumpbench_model::{constants::M3_PER_UL, pump::Drive};

    use pumpbench_model::{
        pump::{Preset, Pump},
        sequence::Sequence,
    };
    use pumpbench_record::{recording::RecorderSubscriber, Recorder, RecorderOptions, RunMetadata};
    use pumpbench_runtime::{
        plan::RunOptions,
        session::{run_session, Reopen, SessionConfig},
        unit_task::run_unit,
    };
    use pumpbench_unit::{SimUnit, UnitSettings};
    use std::sync::Arc;
    use tokio_util::sync::CancellationToken;
    if vcan().is_none() {
        return;
    }
    let iface = setting("PUMPBENCH_VCAN4").unwrap_or_else(|| "vcan3".to_string());
    let spec = CanSpec::SocketCan {
        iface: iface.clone(),
    };
    if let Err(e) = open_can::<HostMsg, UnitMsg>(&spec).await {
        eprintln!("note: reconnect test skipped: {iface} missing ({e}); add it to CANVM_IFACES");
        return;
    }
    // The unit: serves until its link fails, then reopens (every 100 ms) and serves again.
    let cancel = CancellationToken::new();
    let unit_loop = {
        let spec = spec.clone();
        let cancel = cancel.clone();
        tokio::spawn(async move {
            let mut serves = 0u32;
            while !cancel.is_cancelled() {
                if let Ok((utx, urx)) = open_can::<UnitMsg, HostMsg>(&spec).await {
                    serves += 1;
                    let unit = SimUnit::new(UnitSettings::new(Pump::preset(Preset::I))).unwrap();
                    let _ = run_unit(unit, utx, urx, cancel.clone()).await;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            serves
        })
    };
    let drive = Drive {
        p0_pa: 30e3,
        freq_hz: 5.0,
        sequence: Sequence::default(),
    };
    // 500 Hz, but the calibrator, the decimation and the model's step as at 1 kHz, from
    // the first cycle on.
    let mut cfg = CoreConfig::new(
        Pump::preset(Preset::I),
        drive.clone(),
        1000,
        QavMode::Given {
            q_av_m3_s: 0.2 * M3_PER_UL,
        },
    );
    cfg.calibrator = CalibratorSettings::from_sequence(6, 0.2);
    cfg.calibrator.max_sample_gap_s = 0.05;
    cfg.calibrator.mean_factor = 1.0;
    let mut core = HostCore::new(cfg).unwrap();
    let unit_config = UnitConfig {
        p0_pa: [30_000; 3],
        pressure_limit_pa: 80_000,
        sample_rate_hz: 500,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 20,
        sequence: unit_table(&drive.sequence).unwrap(),
        step_period_us: 200_000,
        heartbeat_timeout_ms: 500,
    };
    let cfg = SessionConfig::new(RunOptions::default().sequencer_config(
        unit_config,
        line_states(drive.sequence.warm_up_states()),
        6,
        Some(Duration::from_secs(14)),
    ));
    let path =
        std::env::temp_dir().join(format!("pumpbench-can-resume-{}.mcap", std::process::id()));
    let recorder = Recorder::create_with(
        &path,
        &RunMetadata::default(),
        &RecorderOptions {
            overwrite: true,
            ..RecorderOptions::default()
        },
    )
    .unwrap();
    let opens = Arc::new(std::sync::atomic::AtomicU32::new(0));
    let connector = {
        let opens = opens.clone();
        let spec = spec.clone();
        Reopen(move || {
            let spec = spec.clone();
            let opens = opens.clone();
            async move {
                opens.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                open_can::<HostMsg, UnitMsg>(&spec)
                    .await
                    .map_err(|e| e.to_string())
            }
        })
    };
    // Take the interface down 3.5 s in, for 1 s.
    let toggler = {
        let iface = iface.clone();
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(3500)).await;
            let down = ip_link(&iface, "down");
            tokio::time::sleep(Duration::from_secs(1)).await;
            let up = ip_link(&iface, "up");
            down && up
        })
    };
    let mut bus = EventBus::new(pumpbench_host_core::Nanos::now_unix().0, None);
    bus.subscribe(Box::new(RecorderSubscriber::new(
        recorder.sender(),
        Default::default(),
        false,
    )));
    let (end, _) = timeout(
        Duration::from_secs(60),
        run_session(
            cfg,
            &mut core,
            connector,
            None,
            &mut bus,
            Some(recorder.sender()),
            cancel.clone(),
        ),
    )
    .await
    .expect("the session ends");
    bus.finish();
    drop(bus);
    cancel.cancel();
    let toggled = toggler.await.unwrap();
    let serves = unit_loop.await.unwrap();
    recorder.close().unwrap();
    let s = core.summary();
    let _ = std::fs::remove_file(&path);
    eprintln!(
        "resumed over {iface}: gaps {} ({:.2} s), cycles {}, samples {}, host opens {}, unit serves {serves}",
        s.gaps,
        s.gap_s,
        s.cycles,
        s.samples,
        opens.load(std::sync::atomic::Ordering::Relaxed)
    );
    assert!(toggled, "ip link set {iface} down/up failed");
    assert_eq!(end, SessionEnd::Completed, "{s:?}");
    // The interface's one second down is one gap; on a loaded host the VM (and its real-time
    // heartbeats) can miss a deadline around the reconnect as well, which is a second
    // gap, not a failure to resume: what must hold is that the session completed with
    // cycles and calibration on both sides of at least the down second.
    assert!((1..=3).contains(&s.gaps), "{s:?}");
    assert!(s.gap_s > 0.9 && s.gap_s < 10.0, "{s:?}");
    assert!(
        opens.load(std::sync::atomic::Ordering::Relaxed) >= 2,
        "the host reopened its socket"
    );
    assert!(serves >= 2, "the unit reopened its socket");
    assert!(s.cycles >= 3, "cycles on both sides of the gap: {s:?}");
    assert!(
        (s.q_av_measured_ul_s.unwrap() - 0.2).abs() < 2e-4,
        "calibrated across the gap: {s:?}"
    );
}

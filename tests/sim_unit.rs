//! The simulated unit's task over real links: the in-memory link and a pseudo-terminal
//! opened by path like a host would.
//!
//! The memory-link tests run under paused tokio time (`start_paused = true`: the task reads
//! time only through `tokio::time`, so watchdog and schedule timing are exact and fast);
//! the pseudo-terminal test runs in real time.
#![allow(clippy::disallowed_methods)] // waits on and measures the wall clock; unbounded test pipes

use std::time::Duration;

use firmware_protocol::{
    ChannelMask, CommandKind, FaultCode, HostMsg, LineState, LineStates, RunState, SampleBatch,
    StartTime, UnitConfig, UnitMicros, UnitMsg, PROTOCOL_VERSION,
};
use pumpbench_runtime::{
    link::{memory_link, split_stream, LinkErrorKind, MsgRx, MsgTx},
    unit_task::{faulty_unit_tx, run_unit, UnitOutcome},
};
use pumpbench_unit::{SimUnit, UnitSettings, Unplug};
use tokio::time::{timeout, Instant};
use tokio_util::sync::CancellationToken;

use LineState::{High, Low};

const fn ls(v1: LineState, c: LineState, v2: LineState) -> LineStates {
    LineStates { v1, c, v2 }
}

const TABLE: [LineStates; 6] = [
    ls(Low, Low, High),
    ls(High, Low, High),
    ls(High, Low, Low),
    ls(High, High, Low),
    ls(High, High, High),
    ls(Low, High, High),
];

const LIMIT: Duration = Duration::from_secs(10);

fn config(step_period_us: u32, heartbeat_timeout_ms: u32) -> UnitConfig {
    let mut c = UnitConfig {
        p0_pa: [20_000; 3],
        pressure_limit_pa: 40_000,
        sample_rate_hz: 1_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 20,
        sequence: Default::default(),
        step_period_us,
        heartbeat_timeout_ms,
    };
    for s in TABLE {
        c.sequence.push(s).unwrap();
    }
    c
}

/// Receives until `pred` matches; returns everything received, the match last.
async fn recv_until(
    rx: &mut impl MsgRx<UnitMsg>,
    mut pred: impl FnMut(&UnitMsg) -> bool,
) -> Vec<UnitMsg> {
    let mut got = Vec::new();
    loop {
        let m = timeout(LIMIT, rx.recv())
            .await
            .expect("no answer in time")
            .expect("link error");
        let done = pred(&m);
        got.push(m);
        if done {
            return got;
        }
    }
}

fn batches(msgs: &[UnitMsg]) -> Vec<&SampleBatch> {
    msgs.iter()
        .filter_map(|m| match m {
            UnitMsg::SampleBatch(b) => Some(b),
            _ => None,
        })
        .collect()
}

fn edges(msgs: &[UnitMsg]) -> Vec<(u8, u32, u64, LineStates)> {
    msgs.iter()
        .filter_map(|m| match m {
            UnitMsg::StepEvent {
                step_index,
                cycle_index,
                t_edge_us,
                lines,
            } => Some((*step_index, *cycle_index, t_edge_us.0, *lines)),
            _ => None,
        })
        .collect()
}

fn is_ack(kind: CommandKind) -> impl FnMut(&UnitMsg) -> bool {
    move |m| matches!(m, UnitMsg::Ack { command } if *command == kind)
}

/// Heartbeat → Status: the unit time.
async fn unit_time(
    tx: &mut impl MsgTx<HostMsg>,
    rx: &mut impl MsgRx<UnitMsg>,
    counter: u32,
) -> (UnitMicros, RunState) {
    tx.send(&HostMsg::Heartbeat { counter }).await.unwrap();
    let got = recv_until(
        rx,
        |m| matches!(m, UnitMsg::Status { heartbeat_counter, .. } if *heartbeat_counter == counter),
    )
    .await;
    match got.last() {
        Some(UnitMsg::Status {
            t_unit_us, state, ..
        }) => (*t_unit_us, *state),
        _ => unreachable!(),
    }
}

/// Checks what a run produced: edges exactly on t0 + k·step, batches contiguous.
fn check_run(msgs: &[UnitMsg], t0: u64, step_us: u64, min_edges: usize, min_batches: usize) {
    let e = edges(msgs);
    assert!(e.len() >= min_edges, "{} edges", e.len());
    for (k, &(step, cycle, t, lines)) in e.iter().enumerate() {
        assert_eq!(t, t0 + step_us * k as u64, "edge {k}");
        assert_eq!((step as usize, cycle as usize), (k % 6, k / 6));
        assert_eq!(lines, TABLE[k % 6]);
    }
    let b = batches(msgs);
    assert!(b.len() >= min_batches, "{} batches", b.len());
    for (j, batch) in b.iter().enumerate() {
        assert_eq!(batch.sequence, j as u32);
        assert_eq!(batch.t_first_us.0, t0 + 20_000 * j as u64);
        assert_eq!(batch.channel_count, 5);
    }
}

#[tokio::test(start_paused = true)]
async fn session_over_the_memory_link() {
    let ((mut htx, mut hrx), (utx, urx)) = memory_link(8192);
    let unit = SimUnit::new(UnitSettings::default()).unwrap();
    let cancel = CancellationToken::new();
    let task = tokio::spawn(run_unit(unit, utx, urx, cancel.clone()));

    htx.send(&HostMsg::Hello {
        protocol_version: PROTOCOL_VERSION,
    })
    .await
    .unwrap();
    let got = recv_until(&mut hrx, |m| matches!(m, UnitMsg::HelloReply { .. })).await;
    assert_eq!(got.len(), 1);
    htx.send(&HostMsg::Configure(config(50_000, 300)))
        .await
        .unwrap();
    recv_until(&mut hrx, is_ack(CommandKind::Configure)).await;
    let (now, state) = unit_time(&mut htx, &mut hrx, 1).await;
    assert_eq!(state, RunState::Idle);
    let t0 = now.0 + 100_000;
    htx.send(&HostMsg::Start {
        start: StartTime::At(UnitMicros(t0)),
    })
    .await
    .unwrap();
    recv_until(&mut hrx, is_ack(CommandKind::Start)).await;

    // 0.7 s with a heartbeat every 100 ms
    let mut got = Vec::new();
    let end = Instant::now() + Duration::from_millis(700);
    let mut beat = tokio::time::interval(Duration::from_millis(100));
    let mut counter = 10;
    while Instant::now() < end {
        tokio::select! {
            m = hrx.recv() => got.push(m.unwrap()),
            _ = beat.tick() => {
                counter += 1;
                htx.send(&HostMsg::Heartbeat { counter }).await.unwrap();
            }
        }
    }
    htx.send(&HostMsg::Stop).await.unwrap();
    got.extend(recv_until(&mut hrx, is_ack(CommandKind::Stop)).await);
    assert!(
        !got.iter().any(|m| matches!(m, UnitMsg::Fault { .. })),
        "no fault expected"
    );
    // ≥ 0.6 s of running: 12 steps, 30 batches
    check_run(&got, t0, 50_000, 12, 29);
    let (_, state) = unit_time(&mut htx, &mut hrx, 99).await;
    assert_eq!(state, RunState::Idle);

    cancel.cancel();
    assert_eq!(task.await.unwrap().unwrap(), UnitOutcome::Cancelled);
}

#[tokio::test(start_paused = true)]
async fn watchdog_fires_when_the_host_goes_silent() {
    let ((mut htx, mut hrx), (utx, urx)) = memory_link(8192);
    let unit = SimUnit::new(UnitSettings::default()).unwrap();
    let cancel = CancellationToken::new();
    let task = tokio::spawn(run_unit(unit, utx, urx, cancel.clone()));
    htx.send(&HostMsg::Configure(config(50_000, 200)))
        .await
        .unwrap();
    recv_until(&mut hrx, is_ack(CommandKind::Configure)).await;
    htx.send(&HostMsg::Start {
        start: StartTime::Now,
    })
    .await
    .unwrap();
    let before = Instant::now();
    let got = recv_until(&mut hrx, |m| matches!(m, UnitMsg::Fault { .. })).await;
    let waited = before.elapsed();
    assert!(
        waited >= Duration::from_millis(200) && waited < Duration::from_millis(400),
        "{waited:?}"
    );
    let Some(UnitMsg::Fault { code, .. }) = got.last() else {
        unreachable!()
    };
    assert_eq!(*code, FaultCode::WatchdogVent);
    assert_eq!(edges(&got).last().unwrap().3, LineStates::VENTED);
    let (_, state) = unit_time(&mut htx, &mut hrx, 1).await;
    assert_eq!(state, RunState::Vented);
    // the host hangs up: the task ends
    drop((htx, hrx));
    assert_eq!(
        timeout(LIMIT, task).await.unwrap().unwrap().unwrap(),
        UnitOutcome::HostDisconnected
    );
}

#[tokio::test(start_paused = true)]
async fn link_faults_drop_corrupt_delay_and_unplug() {
    let ((mut htx, mut hrx), (utx, urx)) = memory_link(8192);
    let mut settings = UnitSettings::default();
    settings.faults.drop_tx_every = Some(3);
    settings.faults.corrupt_tx_every = Some(5);
    settings.faults.tx_latency = Duration::from_millis(30);
    settings.faults.unplug_at = Some(UnitMicros(2_500_000));
    settings.faults.unplug = Unplug::Close;
    let faults = settings.faults.clone();
    let unit = SimUnit::new(settings).unwrap();
    let cancel = CancellationToken::new();
    let task = tokio::spawn(run_unit(
        unit,
        faulty_unit_tx(utx, &faults),
        urx,
        cancel.clone(),
    ));
    // latency: the first answer takes at least 30 ms
    let sent_at = Instant::now();
    let (_, _) = unit_time(&mut htx, &mut hrx, 1).await;
    assert!(sent_at.elapsed() >= Duration::from_millis(30));
    // 14 more heartbeats, one every 40 ms: answers 3, 6, … are dropped; of the frames
    // that are sent, every 5th is corrupted.
    for counter in 2..=15u32 {
        tokio::time::sleep(Duration::from_millis(40)).await;
        htx.send(&HostMsg::Heartbeat { counter }).await.unwrap();
    }
    let mut answered = vec![1];
    while let Ok(m) = timeout(Duration::from_millis(300), hrx.recv()).await {
        if let UnitMsg::Status {
            heartbeat_counter, ..
        } = m.unwrap()
        {
            answered.push(heartbeat_counter);
        }
    }
    // sent: 1 2 4 5 7 8 10 11 13 14; corrupted: the 5th and 10th of those (7 and 14)
    assert_eq!(answered, [1, 2, 4, 5, 8, 10, 11, 13]);
    assert_eq!(hrx.stats().crc_errors + hrx.stats().decode_errors, 2);
    // the host sends garbage: the unit reports a FrameError fault
    htx.send_raw(&[0, 1, 2, 3, 4, 5, 6, 7, 0]).await.unwrap();
    htx.send(&HostMsg::Heartbeat { counter: 100 })
        .await
        .unwrap();
    let got = timeout(LIMIT, async {
        let mut got = Vec::new();
        while let Ok(m) = hrx.recv().await {
            got.push(m);
        }
        got
    })
    .await
    .unwrap();
    assert!(
        got.iter().any(|m| matches!(
            m,
            UnitMsg::Fault {
                code: FaultCode::FrameError,
                detail: 1,
                ..
            }
        )),
        "{got:?}"
    );
    // ...and at unit time 2.5 s the link is unplugged: recv above ended with a hang-up
    assert_eq!(task.await.unwrap().unwrap(), UnitOutcome::Unplugged);
    assert_eq!(
        hrx.recv().await.unwrap_err().kind,
        LinkErrorKind::Disconnected
    );
}

#[tokio::test(start_paused = true)]
async fn silent_unplug_keeps_the_link_open() {
    let ((mut htx, mut hrx), (utx, urx)) = memory_link(8192);
    let mut settings = UnitSettings::default();
    settings.faults.unplug_at = Some(UnitMicros(300_000));
    settings.faults.unplug = Unplug::Silent;
    let unit = SimUnit::new(settings).unwrap();
    let cancel = CancellationToken::new();
    let task = tokio::spawn(run_unit(unit, utx, urx, cancel.clone()));
    let (t, _) = unit_time(&mut htx, &mut hrx, 1).await;
    assert!(t.0 < 300_000);
    tokio::time::sleep(Duration::from_millis(400)).await;
    htx.send(&HostMsg::Heartbeat { counter: 2 }).await.unwrap();
    assert!(timeout(Duration::from_millis(300), hrx.recv())
        .await
        .is_err());
    cancel.cancel();
    assert_eq!(task.await.unwrap().unwrap(), UnitOutcome::Unplugged);
}

/// `sim-unit --pty` style: the unit serves on the master of a pty pair, the host opens the
/// slave by its path with tokio-serial. Real time (pty I/O and paused time do not mix).
#[tokio::test]
async fn session_over_a_pseudo_terminal() {
    use tokio_serial::{SerialPort, SerialStream};
    let (master, slave) = SerialStream::pair().expect("pty pair");
    let path = slave.name().expect("slave path");
    let (utx, urx) = split_stream::<_, UnitMsg, HostMsg>(master);
    let unit = SimUnit::new(UnitSettings::default()).unwrap();
    let cancel = CancellationToken::new();
    let task = tokio::spawn(run_unit(unit, utx, urx, cancel.clone()));

    let port = SerialStream::open(&tokio_serial::new(&path, 921_600)).expect("open slave");
    let (mut htx, mut hrx) = split_stream::<_, HostMsg, UnitMsg>(port);
    htx.send(&HostMsg::Hello {
        protocol_version: PROTOCOL_VERSION,
    })
    .await
    .unwrap();
    recv_until(&mut hrx, |m| matches!(m, UnitMsg::HelloReply { .. })).await;
    htx.send(&HostMsg::Configure(config(20_000, 1_000)))
        .await
        .unwrap();
    recv_until(&mut hrx, is_ack(CommandKind::Configure)).await;
    let (now, _) = unit_time(&mut htx, &mut hrx, 1).await;
    let t0 = now.0 + 50_000;
    htx.send(&HostMsg::Start {
        start: StartTime::At(UnitMicros(t0)),
    })
    .await
    .unwrap();
    let mut got = recv_until(&mut hrx, is_ack(CommandKind::Start)).await;
    // until 0.5 s of samples have arrived
    got.extend(
        recv_until(
            &mut hrx,
            |m| matches!(m, UnitMsg::SampleBatch(b) if b.sequence == 24),
        )
        .await,
    );
    htx.send(&HostMsg::Stop).await.unwrap();
    got.extend(recv_until(&mut hrx, is_ack(CommandKind::Stop)).await);
    check_run(&got, t0, 20_000, 24, 25);
    assert_eq!(hrx.stats().crc_errors + hrx.stats().decode_errors, 0);
    cancel.cancel();
    assert_eq!(task.await.unwrap().unwrap(), UnitOutcome::Cancelled);
    drop(slave);
}

/// Step events leave when their edge is due, not at the next batch tick: with batches of
/// 40 ms and an edge every 50 ms (edges between ticks), each event arrives at the edge's
/// own time on the (paused, exact) tokio clock.
#[tokio::test(start_paused = true)]
async fn step_events_leave_at_their_edge_not_at_the_next_tick() {
    let ((mut htx, mut hrx), (utx, urx)) = memory_link(1 << 16);
    let unit = SimUnit::new(UnitSettings::default()).unwrap();
    let cancel = CancellationToken::new();
    let (clock_tx, clock_rx) = tokio::sync::oneshot::channel();
    let task = tokio::spawn(pumpbench_runtime::unit_task::run_unit_with_clock(
        unit,
        utx,
        urx,
        cancel.clone(),
        move |start, base| {
            let _ = clock_tx.send((start, base));
        },
    ));
    let (start, base) = clock_rx.await.unwrap();
    let mut c = config(50_000, 0);
    c.samples_per_batch = 40;
    htx.send(&HostMsg::Configure(c)).await.unwrap();
    htx.send(&HostMsg::Start {
        start: StartTime::At(UnitMicros(base.0 + 7_000)),
    })
    .await
    .unwrap();
    let mut late = Vec::new();
    while late.len() < 12 {
        let m = timeout(LIMIT, hrx.recv()).await.unwrap().unwrap();
        if let UnitMsg::StepEvent { t_edge_us, .. } = m {
            let due = start + Duration::from_micros(t_edge_us.0 - base.0);
            late.push(Instant::now().saturating_duration_since(due));
        }
    }
    cancel.cancel();
    let _ = task.await;
    // The tokio clock's resolution is 1 ms; the batch tick would make them up to 40 ms late.
    assert!(
        late.iter().all(|d| *d <= Duration::from_millis(1)),
        "step events this late after their edges: {late:?}"
    );
}

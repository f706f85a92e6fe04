//! The async session: one future per resource, joined on one task, bounded channels
//! between them and one cancellation token.
//!
//! ```text
//!  link rx ──UnitMsg──▶ processor (HostCore: signal chain + live model) ──▶ recorder thread
//!     │                     ▲   ▲
//!     └─control─▶ sequencer │   └── balance (readings → Q_av)
//!                   │       └────── view (status line on stderr, 1 Hz)
//!  link tx ◀─HostMsg┘ + heartbeat
//! ```
//! Shutdown order: the sequencer stops the unit and vents the lines, the link is drained
//! for a short while, then the futures end and the caller finishes the recording.

use super::core::{HostCore, Sink, Summary};
use crate::link::{LinkErrorKind, MsgRx, MsgTx};
use crate::record::topics::{BalanceReading, UnitFault, UnitStatus};
use crate::record::{Nanos, RecordSender, TopicMessage};
use firmware_protocol::{
    HostMsg, LineState, LineStates, StartTime, UnitConfig, UnitMicros, UnitMsg, PROTOCOL_VERSION,
};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// Records into the recorder; a full queue is counted by the recorder, never blocks.
pub struct RecorderSink(pub RecordSender);

impl Sink for RecorderSink {
    fn put<M: TopicMessage>(&mut self, log_time: Nanos, msg: &M) {
        let _ = self.0.try_record(log_time, msg);
    }
}

/// A balance reading handed to the session.
#[derive(Debug, Clone)]
pub struct MassReading {
    /// Run time (unit time since the origin), s.
    pub t_s: f64,
    /// Mass, kg.
    pub mass_kg: f64,
    /// The balance's stability mark.
    pub stable: bool,
    /// The line as printed.
    pub raw_line: String,
}

/// Session settings.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// Sent in Configure.
    pub unit_config: UnitConfig,
    /// The warm-up states (the last step's).
    pub warm_up: LineStates,
    /// Steps per cycle.
    pub steps: usize,
    /// Run length after the warm-up edge; None = until cancelled.
    pub duration: Option<Duration>,
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// Print the live status line.
    pub show_status: bool,
    /// Drive the sequence (false for a passive listener).
    pub drive: bool,
    /// Length of the zero reading (lines vented, before the run); zero = none.
    pub zero: Duration,
}

/// Shared live figures for the status line and the caller.
#[derive(Debug, Default)]
pub struct LiveState {
    /// Last summary computed by the processor.
    pub summary: Mutex<Summary>,
    /// Link state text.
    pub link: Mutex<String>,
    /// Latest unit time seen, µs.
    pub unit_time_us: AtomicU64,
    /// Whether the unit reported a watchdog vent or the link dropped.
    pub link_lost: AtomicBool,
    /// CRC errors so far.
    pub crc_errors: AtomicU64,
}

/// How a session ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SessionEnd {
    /// The duration elapsed and the unit was stopped and vented.
    Completed,
    /// Cancelled (Ctrl-C): the unit was stopped and vented if the link allowed.
    Cancelled,
    /// The link went away.
    LinkLost(String),
    /// The unit refused the configuration or did not answer.
    UnitRefused(String),
}

/// Runs a session over a link until the duration elapses, the link drops or `cancel`.
#[allow(clippy::too_many_arguments)]
pub async fn run_session(
    cfg: SessionConfig,
    core: &mut HostCore,
    mut tx: impl MsgTx<HostMsg>,
    mut rx: impl MsgRx<UnitMsg>,
    mut balance: Option<mpsc::Receiver<MassReading>>,
    recorder: RecordSender,
    live: Arc<LiveState>,
    step_tap: Option<mpsc::Sender<UnitMsg>>,
    cancel: CancellationToken,
) -> SessionEnd {
    let (unit_tx, mut unit_rx) = mpsc::channel::<UnitMsg>(1024);
    let (ctl_tx, mut ctl_rx) = mpsc::channel::<UnitMsg>(64);
    let (cmd_tx, mut cmd_rx) = mpsc::channel::<HostMsg>(64);
    let end = Arc::new(Mutex::new(None::<SessionEnd>));
    let stop_all = cancel.child_token();

    // Link receiver: decoded messages to the processor, control ones to the sequencer too.
    let rx_fut = {
        let live = live.clone();
        let end = end.clone();
        let stop_all = stop_all.clone();
        async move {
            loop {
                let got = tokio::select! {
                    biased;
                    () = stop_all.cancelled() => break,
                    got = rx.recv() => got,
                };
                live.crc_errors
                    .store(rx.stats().crc_errors, Ordering::Relaxed);
                match got {
                    Ok(msg) => {
                        let control = matches!(
                            msg,
                            UnitMsg::HelloReply { .. }
                                | UnitMsg::Ack { .. }
                                | UnitMsg::Nack { .. }
                                | UnitMsg::StepEvent { .. }
                        );
                        if control {
                            let _ = ctl_tx.try_send(msg.clone());
                        }
                        if unit_tx.send(msg).await.is_err() {
                            break;
                        }
                    }
                    Err(e) => {
                        *live.link.lock().unwrap_or_else(|p| p.into_inner()) = format!("lost: {e}");
                        live.link_lost.store(true, Ordering::Relaxed);
                        end.lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .get_or_insert(SessionEnd::LinkLost(e.to_string()));
                        stop_all.cancel();
                        break;
                    }
                }
            }
        }
    };

    // Link sender with the heartbeat.
    let tx_fut = {
        let stop_all = stop_all.clone();
        let heartbeat = cfg.heartbeat;
        async move {
            let mut tick = tokio::time::interval(heartbeat);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut counter = 0u32;
            loop {
                let msg = tokio::select! {
                    biased;
                    m = cmd_rx.recv() => match m { Some(m) => m, None => break },
                    () = stop_all.cancelled() => break,
                    _ = tick.tick() => { counter = counter.wrapping_add(1); HostMsg::Heartbeat { counter } }
                };
                if let Err(e) = tx.send(&msg).await {
                    if e.kind == LinkErrorKind::Disconnected {
                        stop_all.cancel();
                        break;
                    }
                }
            }
        }
    };

    // Sequencer: hello, configure, warm-up edge, start at an exact unit time, duration, stop, vent.
    let seq_fut = {
        let end = end.clone();
        let stop_all = stop_all.clone();
        let cancel = cancel.clone();
        let cfg = cfg.clone();
        async move {
            let result = sequence(&cfg, &cmd_tx, &mut ctl_rx, &cancel).await;
            let outcome = match result {
                Ok(o) => o,
                Err(o) => o,
            };
            // Shutdown: stop, vent (best effort), drain briefly.
            let _ = cmd_tx.send(HostMsg::Stop).await;
            let _ = cmd_tx.send(HostMsg::Vent).await;
            tokio::time::sleep(Duration::from_millis(300)).await;
            end.lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert(outcome);
            stop_all.cancel();
        }
    };

    // Processor: the core, the recorder, the balance.
    let proc_fut = {
        let live = live.clone();
        let stop_all = stop_all.clone();
        let recorder = recorder.clone();
        async move {
            let mut sink = RecorderSink(recorder.clone());
            loop {
                tokio::select! {
                    biased;
                    m = unit_rx.recv() => {
                        let Some(msg) = m else { break };
                        match &msg {
                            UnitMsg::Status { t_unit_us, state, heartbeat_counter, queued_commands } => {
                                sink.put(Nanos::from_us(t_unit_us.0), &UnitStatus::new(0.0, t_unit_us.0, *state, *heartbeat_counter, *queued_commands));
                            }
                            UnitMsg::Fault { t_unit_us, code, detail } => {
                                sink.put(Nanos::from_us(t_unit_us.0), &UnitFault::new(0.0, t_unit_us.0, *code, *detail));
                            }
                            UnitMsg::SampleBatch(b) => {
                                live.unit_time_us.store(b.t_first_us.0, Ordering::Relaxed);
                            }
                            UnitMsg::StepEvent { .. } => {
                                if let Some(tap) = &step_tap {
                                    let _ = tap.try_send(msg.clone());
                                }
                            }
                            _ => {}
                        }
                        if let Err(e) = core.on_unit_msg(&msg, &mut sink) {
                            *live.link.lock().unwrap_or_else(|p| p.into_inner()) = format!("processing error: {e}");
                        }
                    }
                    r = async { match balance.as_mut() { Some(b) => b.recv().await, None => std::future::pending().await } } => {
                        let Some(r) = r else { balance = None; continue };
                        sink.put(Nanos::from_secs_f64(r.t_s.max(0.0)), &BalanceReading { t_s: r.t_s, mass_g: r.mass_kg * 1e3, stable: r.stable, raw_line: r.raw_line.clone() });
                        let _ = core.on_balance(r.t_s, r.mass_kg);
                    }
                    () = stop_all.cancelled(), if unit_rx.is_empty() => break,
                }
                *live.summary.lock().unwrap_or_else(|p| p.into_inner()) = core.summary();
            }
        }
    };

    // Live view.
    let view_fut = {
        let live = live.clone();
        let stop_all = stop_all.clone();
        let show = cfg.show_status;
        async move {
            if !show {
                return;
            }
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            let start = tokio::time::Instant::now();
            loop {
                tokio::select! {
                    biased;
                    () = stop_all.cancelled() => break,
                    _ = tick.tick() => {}
                }
                let s = live
                    .summary
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .clone();
                let link = live.link.lock().unwrap_or_else(|p| p.into_inner()).clone();
                let f = |x: Option<f64>| x.map_or("—".to_string(), |v| format!("{v:.4}"));
                eprint!(
                    "\r{:6.1} s | cycles {:4} | samples {:8} | Q_av balance {} ± {} µL/s, measured {}, model {} | lost {} | CRC errors {} | link {}   ",
                    start.elapsed().as_secs_f64(),
                    s.cycles,
                    s.samples,
                    f(s.q_av_balance_ul_s),
                    f(s.q_av_balance_stderr_ul_s),
                    f(s.q_av_measured_ul_s),
                    f(s.q_av_model_ul_s),
                    s.dropped,
                    live.crc_errors.load(Ordering::Relaxed),
                    if link.is_empty() { "ok" } else { link.as_str() }
                );
            }
            eprintln!();
        }
    };

    tokio::join!(rx_fut, tx_fut, seq_fut, proc_fut, view_fut);
    let outcome = end.lock().unwrap_or_else(|p| p.into_inner()).take();
    outcome.unwrap_or(SessionEnd::Cancelled)
}

async fn expect_reply(
    ctl: &mut mpsc::Receiver<UnitMsg>,
    cancel: &CancellationToken,
    what: &str,
    mut accept: impl FnMut(&UnitMsg) -> Option<Result<(), String>>,
) -> Result<(), SessionEnd> {
    let deadline = tokio::time::sleep(Duration::from_secs(3));
    tokio::pin!(deadline);
    loop {
        tokio::select! {
            biased;
            () = cancel.cancelled() => return Err(SessionEnd::Cancelled),
            m = ctl.recv() => {
                let Some(m) = m else { return Err(SessionEnd::LinkLost(format!("link closed waiting for {what}"))) };
                if let Some(r) = accept(&m) {
                    return r.map_err(SessionEnd::UnitRefused);
                }
            }
            () = &mut deadline => return Err(SessionEnd::UnitRefused(format!("no answer to {what} within 3 s"))),
        }
    }
}

async fn sequence(
    cfg: &SessionConfig,
    cmd: &mpsc::Sender<HostMsg>,
    ctl: &mut mpsc::Receiver<UnitMsg>,
    cancel: &CancellationToken,
) -> Result<SessionEnd, SessionEnd> {
    let send = |m: HostMsg| async move {
        cmd.send(m)
            .await
            .map_err(|_| SessionEnd::LinkLost("sender stopped".into()))
    };
    send(HostMsg::Hello {
        protocol_version: PROTOCOL_VERSION,
    })
    .await?;
    expect_reply(ctl, cancel, "Hello", |m| match m {
        UnitMsg::HelloReply {
            protocol_version, ..
        } if *protocol_version == PROTOCOL_VERSION => Some(Ok(())),
        UnitMsg::HelloReply {
            protocol_version, ..
        } => Some(Err(format!(
            "unit speaks protocol {protocol_version}, host {PROTOCOL_VERSION}"
        ))),
        _ => None,
    })
    .await?;
    if !cfg.drive {
        cancel.cancelled().await;
        return Ok(SessionEnd::Cancelled);
    }
    if !cfg.zero.is_zero() {
        // Zero reading: a one-step table with every line vented, sampled for `zero`.
        let mut zc = cfg.unit_config.clone();
        zc.sequence.clear();
        let _ = zc.sequence.push(all_lines(LineState::Vented));
        zc.step_period_us = 100_000;
        send(HostMsg::Configure(zc)).await?;
        expect_reply(ctl, cancel, "Configure (zero reading)", |m| match m {
            UnitMsg::Ack { .. } => Some(Ok(())),
            UnitMsg::Nack { reason, .. } => Some(Err(format!(
                "the unit refused the zero-reading configuration: {reason:?}"
            ))),
            _ => None,
        })
        .await?;
        send(HostMsg::Start {
            start: StartTime::Now,
        })
        .await?;
        tokio::select! {
            biased;
            () = cancel.cancelled() => return Err(SessionEnd::Cancelled),
            () = tokio::time::sleep(cfg.zero) => {}
        }
        send(HostMsg::Stop).await?;
        expect_reply(ctl, cancel, "Stop (zero reading)", |m| match m {
            UnitMsg::Ack {
                command: firmware_protocol::CommandKind::Stop,
            } => Some(Ok(())),
            _ => None,
        })
        .await?;
    }
    send(HostMsg::Configure(cfg.unit_config.clone())).await?;
    expect_reply(ctl, cancel, "Configure", |m| match m {
        UnitMsg::Ack { .. } => Some(Ok(())),
        UnitMsg::Nack { reason, .. } => Some(Err(format!(
            "the unit refused the configuration: {reason:?}"
        ))),
        _ => None,
    })
    .await?;
    // Warm-up edge now; its unit time is the run's origin.
    send(HostMsg::SetLinesNow { lines: cfg.warm_up }).await?;
    let mut origin = None;
    expect_reply(ctl, cancel, "the warm-up edge", |m| match m {
        UnitMsg::StepEvent {
            t_edge_us,
            step_index,
            ..
        } if usize::from(*step_index) >= cfg.steps => {
            origin = Some(t_edge_us.0);
            Some(Ok(()))
        }
        UnitMsg::Nack { reason, .. } => Some(Err(format!(
            "the unit refused the warm-up states: {reason:?}"
        ))),
        _ => None,
    })
    .await?;
    let origin = origin.unwrap_or(0);
    let period_us = u64::from(cfg.unit_config.step_period_us) * cfg.steps as u64;
    send(HostMsg::Start {
        start: StartTime::At(UnitMicros(origin + period_us)),
    })
    .await?;
    match cfg.duration {
        Some(d) => {
            tokio::select! {
                biased;
                () = cancel.cancelled() => Ok(SessionEnd::Cancelled),
                () = tokio::time::sleep(d) => Ok(SessionEnd::Completed),
            }
        }
        None => {
            cancel.cancelled().await;
            Ok(SessionEnd::Cancelled)
        }
    }
}

/// All three lines in one state.
pub fn all_lines(s: LineState) -> LineStates {
    LineStates { v1: s, c: s, v2: s }
}

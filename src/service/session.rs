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
use std::sync::atomic::{AtomicU64, Ordering};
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
    /// What to do when the link is lost.
    pub reconnect: ReconnectPolicy,
}

/// Reopening a lost link: waits of `first_wait`, doubling up to `max_wait`, until the link
/// is back, `give_up_after` has passed, or the run's duration is over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReconnectPolicy {
    /// First wait after the loss.
    pub first_wait: Duration,
    /// Longest wait between attempts.
    pub max_wait: Duration,
    /// Give up (the session ends with `LinkLost`) after this long; zero = never reconnect.
    pub give_up_after: Duration,
}

impl Default for ReconnectPolicy {
    fn default() -> Self {
        ReconnectPolicy {
            first_wait: Duration::from_millis(100),
            max_wait: Duration::from_secs(2),
            give_up_after: Duration::from_secs(60),
        }
    }
}

impl ReconnectPolicy {
    /// Never reconnect.
    pub const NEVER: ReconnectPolicy = ReconnectPolicy {
        first_wait: Duration::ZERO,
        max_wait: Duration::ZERO,
        give_up_after: Duration::ZERO,
    };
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
    /// CRC errors so far.
    pub crc_errors: AtomicU64,
    /// Run time of the latest sample, s, as `f64::to_bits` (the balance's time axis).
    pub run_time_s: AtomicU64,
}

impl LiveState {
    /// Run time of the latest sample, s.
    pub fn run_time_s(&self) -> f64 {
        f64::from_bits(self.run_time_s.load(Ordering::Relaxed))
    }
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
    /// The recording could not be written (a full disk, a file-size limit): the run was
    /// stopped and the lines vented; what was flushed before stays in the file.
    RecorderFailed(String),
}

/// Opens the link to the unit, and again after a loss.
#[allow(async_fn_in_trait)]
pub trait Connector {
    /// The sending half.
    type Tx: MsgTx<HostMsg>;
    /// The receiving half.
    type Rx: MsgRx<UnitMsg>;
    /// Opens the link; the error says why it could not.
    async fn connect(&mut self) -> Result<(Self::Tx, Self::Rx), String>;
    /// Whether a lost link may be opened again (false for an in-memory link).
    fn reconnects(&self) -> bool {
        true
    }
}

/// A link that exists once (an in-memory link): losing it ends the session.
pub struct OnceLink<T, R>(Option<(T, R)>);

impl<T, R> OnceLink<T, R> {
    /// Wraps an open link.
    pub fn new(tx: T, rx: R) -> Self {
        OnceLink(Some((tx, rx)))
    }
}

impl<T: MsgTx<HostMsg>, R: MsgRx<UnitMsg>> Connector for OnceLink<T, R> {
    type Tx = T;
    type Rx = R;
    async fn connect(&mut self) -> Result<(T, R), String> {
        self.0
            .take()
            .ok_or_else(|| "this link cannot be opened again".to_string())
    }
    fn reconnects(&self) -> bool {
        false
    }
}

/// A link opened by a function (a serial port or a CAN interface, opened again by path).
pub struct Reopen<F>(pub F);

impl<F, Fut, T, R> Connector for Reopen<F>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<(T, R), String>>,
    T: MsgTx<HostMsg>,
    R: MsgRx<UnitMsg>,
{
    type Tx = T;
    type Rx = R;
    async fn connect(&mut self) -> Result<(T, R), String> {
        (self.0)().await
    }
}

/// What the link futures hand to the processor. Unit messages travel inline (the rare
/// link events are small); boxing them would cost an allocation per message.
#[allow(clippy::large_enum_variant)]
enum Event {
    Unit(UnitMsg),
    Lost(String),
    Restored { wall_gap_s: f64, attempts: u32 },
}

/// How one connection of the session ended.
enum Segment {
    Done(SessionEnd),
    Lost(String),
}

/// What outlives one connection.
#[derive(Debug, Default)]
struct RunProgress {
    /// The sequence was started (a loss after this is resumed from).
    started: bool,
    /// End of the run (host time), set when the sequence first starts.
    deadline: Option<tokio::time::Instant>,
    /// Since when the link is down, and the connection attempts so far.
    down_since: Option<(tokio::time::Instant, u32)>,
    /// The next wait between attempts (kept across attempts whose port opened but whose
    /// unit did not answer; reset when the sequence restarts).
    backoff: Option<Duration>,
    /// CRC errors of earlier connections.
    crc_base: u64,
}

fn set_link(live: &LiveState, text: String) {
    *live.link.lock().unwrap_or_else(|p| p.into_inner()) = text;
}

/// Runs a session until the duration elapses, the link is lost for good or `cancel`.
///
/// A lost link (a port that hung up, an unplugged adapter) is opened again with back-off
/// (`cfg.reconnect`) when the connector allows it and the run had started: the loss and
/// the reconnection are marked on `/link/gap`, and the sequence restarts with a warm-up
/// period on the old schedule's time axis.
#[allow(clippy::too_many_arguments)]
pub async fn run_session<C: Connector>(
    cfg: SessionConfig,
    core: &mut HostCore,
    mut link: C,
    mut balance: Option<mpsc::Receiver<MassReading>>,
    recorder: RecordSender,
    live: Arc<LiveState>,
    step_tap: Option<mpsc::Sender<UnitMsg>>,
    cancel: CancellationToken,
) -> SessionEnd {
    let (ev_tx, mut ev_rx) = mpsc::channel::<Event>(1024);
    let stop_all = cancel.child_token();
    // Ends the run like Ctrl-C when the recorder fails, with that as the outcome.
    let abort = cancel.child_token();
    let abort_reason: Mutex<Option<SessionEnd>> = Mutex::new(None);

    let driver = {
        let live = live.clone();
        let stop_all = stop_all.clone();
        let cfg = cfg.clone();
        let abort = abort.clone();
        async move {
            let end = drive_link(&cfg, &mut link, &ev_tx, &live, &abort).await;
            drop(ev_tx);
            stop_all.cancel();
            end
        }
    };

    // Recorder watch: a write error (disk full) stops the run cleanly.
    let watch_fut = {
        let stop_all = stop_all.clone();
        let recorder = recorder.clone();
        let abort_reason = &abort_reason;
        let abort = abort.clone();
        async move {
            let mut tick = tokio::time::interval(Duration::from_millis(250));
            loop {
                tokio::select! {
                    biased;
                    () = stop_all.cancelled() => break,
                    _ = tick.tick() => {}
                }
                if let Some(e) = recorder.stats().first_error {
                    eprintln!("\nrecording failed: {e}; stopping the run");
                    *abort_reason.lock().unwrap_or_else(|p| p.into_inner()) =
                        Some(SessionEnd::RecorderFailed(e));
                    abort.cancel();
                    break;
                }
            }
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
                    m = ev_rx.recv() => {
                        let Some(ev) = m else { break };
                        let result = match ev {
                            Event::Unit(msg) => process_unit_msg(core, &msg, &mut sink, &live, step_tap.as_ref()),
                            Event::Lost(reason) => core.on_link_lost(&reason, &mut sink),
                            Event::Restored { wall_gap_s, attempts } => {
                                core.on_link_restored(wall_gap_s, attempts);
                                Ok(())
                            }
                        };
                        if let Err(e) = result {
                            set_link(&live, format!("processing error: {e}"));
                        }
                    }
                    r = async { match balance.as_mut() { Some(b) => b.recv().await, None => std::future::pending().await } } => {
                        let Some(r) = r else { balance = None; continue };
                        sink.put(Nanos::from_secs_f64(r.t_s.max(0.0)), &BalanceReading { t_s: r.t_s, mass_g: r.mass_kg * 1e3, stable: r.stable, raw_line: r.raw_line.clone() });
                        let _ = core.on_balance(r.t_s, r.mass_kg);
                    }
                    () = stop_all.cancelled(), if ev_rx.is_empty() => break,
                }
                live.run_time_s
                    .store(core.run_time_s().to_bits(), Ordering::Relaxed);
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
                    "\r{:6.1} s | cycles {:4} | samples {:8} | Q_av balance {} ± {} µL/s, measured {}, model {} | lost {} | CRC errors {} | gaps {} ({:.1} s) | link {}   ",
                    start.elapsed().as_secs_f64(),
                    s.cycles,
                    s.samples,
                    f(s.q_av_balance_ul_s),
                    f(s.q_av_balance_stderr_ul_s),
                    f(s.q_av_measured_ul_s),
                    f(s.q_av_model_ul_s),
                    s.dropped,
                    live.crc_errors.load(Ordering::Relaxed),
                    s.gaps,
                    s.gap_s,
                    if link.is_empty() { "ok" } else { link.as_str() }
                );
            }
            eprintln!();
        }
    };

    let (end, (), (), ()) = tokio::join!(driver, proc_fut, view_fut, watch_fut);
    let aborted = abort_reason
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .take();
    aborted.unwrap_or(end)
}

/// One unit message through the core (and the status/fault topics and the step tap).
fn process_unit_msg(
    core: &mut HostCore,
    msg: &UnitMsg,
    sink: &mut RecorderSink,
    live: &LiveState,
    step_tap: Option<&mpsc::Sender<UnitMsg>>,
) -> Result<(), super::core::CoreError> {
    match msg {
        UnitMsg::Status {
            t_unit_us,
            state,
            heartbeat_counter,
            queued_commands,
        } => {
            sink.put(
                Nanos::from_us(t_unit_us.0),
                &UnitStatus::new(
                    0.0,
                    t_unit_us.0,
                    *state,
                    *heartbeat_counter,
                    *queued_commands,
                ),
            );
        }
        UnitMsg::Fault {
            t_unit_us,
            code,
            detail,
        } => {
            sink.put(
                Nanos::from_us(t_unit_us.0),
                &UnitFault::new(0.0, t_unit_us.0, *code, *detail),
            );
        }
        UnitMsg::SampleBatch(b) => {
            live.unit_time_us.store(b.t_first_us.0, Ordering::Relaxed);
        }
        UnitMsg::StepEvent { .. } => {
            if let Some(tap) = step_tap {
                let _ = tap.try_send(msg.clone());
            }
        }
        _ => {}
    }
    core.on_unit_msg(msg, sink)
}

/// Connects, runs the sequence, and after a loss reconnects with back-off and resumes.
async fn drive_link<C: Connector>(
    cfg: &SessionConfig,
    link: &mut C,
    ev: &mpsc::Sender<Event>,
    live: &LiveState,
    cancel: &CancellationToken,
) -> SessionEnd {
    let (mut tx, mut rx) = match link.connect().await {
        Ok(pair) => pair,
        Err(e) => return SessionEnd::LinkLost(format!("opening the link: {e}")),
    };
    let mut run = RunProgress::default();
    loop {
        let lost = match segment(cfg, tx, rx, ev, live, &mut run, cancel).await {
            Segment::Done(end) => return end,
            Segment::Lost(reason) => reason,
        };
        let policy = cfg.reconnect;
        if !run.started || !link.reconnects() || policy.give_up_after.is_zero() {
            set_link(live, format!("lost: {lost}"));
            return SessionEnd::LinkLost(lost);
        }
        if run.down_since.is_none() {
            run.down_since = Some((tokio::time::Instant::now(), 0));
            let _ = ev.send(Event::Lost(lost.clone())).await;
            // Always said, also with --quiet: the recording now has a gap.
            eprintln!(
                "\nlink lost: {lost}; reconnecting (waits from {:.1} s doubling to {:.1} s, for up to {:.0} s)",
                policy.first_wait.as_secs_f64(),
                policy.max_wait.as_secs_f64(),
                policy.give_up_after.as_secs_f64()
            );
        }
        let (since, mut attempts) = run.down_since.unwrap_or((tokio::time::Instant::now(), 0));
        let mut wait = run.backoff.unwrap_or(policy.first_wait);
        let mut last_error = lost.clone();
        let pair = loop {
            if since.elapsed() >= policy.give_up_after {
                set_link(live, format!("lost: {lost}"));
                return SessionEnd::LinkLost(format!(
                    "{lost}; not back within {:.0} s ({attempts} attempts, last: {last_error})",
                    policy.give_up_after.as_secs_f64()
                ));
            }
            let left = run
                .deadline
                .map(|d| d.saturating_duration_since(tokio::time::Instant::now()));
            if left.is_some_and(|l| l.is_zero()) {
                set_link(live, format!("lost: {lost}"));
                return SessionEnd::LinkLost(format!(
                    "{lost}; the run's duration ended before the link came back ({attempts} attempts, last: {last_error})"
                ));
            }
            let nap = left.map_or(wait, |l| wait.min(l));
            set_link(
                live,
                format!(
                    "lost ({lost}); attempt {} in {:.1} s",
                    attempts + 1,
                    nap.as_secs_f64()
                ),
            );
            tokio::select! {
                biased;
                () = cancel.cancelled() => return SessionEnd::Cancelled,
                () = tokio::time::sleep(nap) => {}
            }
            if run
                .deadline
                .is_some_and(|d| tokio::time::Instant::now() >= d)
            {
                continue;
            }
            attempts += 1;
            run.down_since = Some((since, attempts));
            let opened = link.connect().await;
            wait = (wait * 2).min(policy.max_wait);
            run.backoff = Some(wait);
            match opened {
                Ok(pair) => break pair,
                Err(e) => last_error = e,
            }
        };
        (tx, rx) = pair;
        set_link(live, format!("reopened after {attempts} attempts"));
        eprintln!(
            "\nlink reopened after {:.1} s ({attempts} attempts); restarting the sequence",
            since.elapsed().as_secs_f64()
        );
    }
}

/// One connection: rx, tx with the heartbeat, and the sequencer, until the run ends or
/// the link is lost.
async fn segment<T: MsgTx<HostMsg>, R: MsgRx<UnitMsg>>(
    cfg: &SessionConfig,
    mut tx: T,
    mut rx: R,
    ev: &mpsc::Sender<Event>,
    live: &LiveState,
    run: &mut RunProgress,
    cancel: &CancellationToken,
) -> Segment {
    let (ctl_tx, mut ctl_rx) = mpsc::channel::<UnitMsg>(64);
    let (cmd_tx, mut cmd_rx) = mpsc::channel::<HostMsg>(64);
    let seg = CancellationToken::new();
    let lost: Mutex<Option<String>> = Mutex::new(None);
    let note_lost = |e: String| {
        lost.lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(e);
    };
    let crc_base = run.crc_base;

    // Link receiver: every message to the processor, control ones to the sequencer too.
    let rx_fut = async {
        let ctl_tx = ctl_tx;
        loop {
            let got = tokio::select! {
                biased;
                () = seg.cancelled() => break,
                got = rx.recv() => got,
            };
            live.crc_errors
                .store(crc_base + rx.stats().crc_errors, Ordering::Relaxed);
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
                    if ev.send(Event::Unit(msg)).await.is_err() {
                        break;
                    }
                }
                Err(e) => {
                    note_lost(e.to_string());
                    seg.cancel();
                    break;
                }
            }
        }
        drop(ctl_tx);
        crc_base + rx.stats().crc_errors
    };

    // Link sender with the heartbeat.
    let tx_fut = async {
        let mut tick = tokio::time::interval(cfg.heartbeat);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut counter = 0u32;
        loop {
            let msg = tokio::select! {
                biased;
                m = cmd_rx.recv() => match m { Some(m) => m, None => break },
                () = seg.cancelled() => break,
                _ = tick.tick() => { counter = counter.wrapping_add(1); HostMsg::Heartbeat { counter } }
            };
            if let Err(e) = tx.send(&msg).await {
                if e.kind == LinkErrorKind::Disconnected {
                    note_lost(e.to_string());
                    seg.cancel();
                    break;
                }
            }
        }
    };

    // Sequencer; on a normal end: stop, vent (best effort), drain briefly.
    let seq_fut = async {
        let result = sequence(cfg, &cmd_tx, &mut ctl_rx, cancel, &seg, run, ev).await;
        let reconnecting = run.down_since.is_some();
        let lost_now = lost.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let out = match (lost_now, result) {
            (Some(reason), _) | (None, Err(SessionEnd::LinkLost(reason))) => Segment::Lost(reason),
            // A reopened port with no unit answering yet: keep trying.
            (None, Err(SessionEnd::UnitRefused(reason)))
                if reconnecting && reason.starts_with(NO_ANSWER) =>
            {
                Segment::Lost(reason)
            }
            (None, Ok(end) | Err(end)) => {
                let _ = cmd_tx.send(HostMsg::Stop).await;
                let _ = cmd_tx.send(HostMsg::Vent).await;
                tokio::time::sleep(Duration::from_millis(300)).await;
                Segment::Done(end)
            }
        };
        seg.cancel();
        out
    };

    let (crc, (), out) = tokio::join!(rx_fut, tx_fut, seq_fut);
    run.crc_base = crc;
    out
}

/// How a missing answer is reported (and recognised while reconnecting).
const NO_ANSWER: &str = "no answer to";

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
            () = &mut deadline => return Err(SessionEnd::UnitRefused(format!("{NO_ANSWER} {what} within 3 s"))),
        }
    }
}

/// Hello, (the zero reading on the first connection), Configure, the warm-up edge, Start at
/// an exact unit time, then the rest of the run's duration.
async fn sequence(
    cfg: &SessionConfig,
    cmd: &mpsc::Sender<HostMsg>,
    ctl: &mut mpsc::Receiver<UnitMsg>,
    cancel: &CancellationToken,
    seg: &CancellationToken,
    run: &mut RunProgress,
    ev: &mpsc::Sender<Event>,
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
        tokio::select! {
            () = cancel.cancelled() => return Ok(SessionEnd::Cancelled),
            () = seg.cancelled() => return Err(SessionEnd::LinkLost("link lost".into())),
        }
    }
    if !cfg.zero.is_zero() && !run.started {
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
    if let Some((since, attempts)) = run.down_since {
        // Back after a loss: the core restarts its time axis at the coming warm-up edge.
        let wall_gap_s = since.elapsed().as_secs_f64();
        ev.send(Event::Restored {
            wall_gap_s,
            attempts,
        })
        .await
        .map_err(|_| SessionEnd::LinkLost("processor stopped".into()))?;
    }
    // Warm-up edge now; its unit time is the run's origin (or the restart's).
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
    run.started = true;
    run.down_since = None;
    run.backoff = None;
    if run.deadline.is_none() {
        run.deadline = cfg.duration.map(|d| tokio::time::Instant::now() + d);
    }
    let deadline = run.deadline;
    tokio::select! {
        biased;
        () = cancel.cancelled() => Ok(SessionEnd::Cancelled),
        () = seg.cancelled() => Err(SessionEnd::LinkLost("link lost".into())),
        () = async {
            match deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        } => Ok(SessionEnd::Completed),
    }
}

/// The protocol's line states for one step of the model's sequence (true = +p0).
pub fn line_states(bits: [bool; 3]) -> LineStates {
    let s = |b: bool| if b { LineState::High } else { LineState::Low };
    LineStates {
        v1: s(bits[0]),
        c: s(bits[1]),
        v2: s(bits[2]),
    }
}

/// The model's sequence as the unit's table; `Err(steps)` when it is longer than the wire
/// carries ([`firmware_protocol::MAX_SEQUENCE_STEPS`]).
pub fn unit_table(
    seq: &crate::model::sequence::Sequence,
) -> Result<heapless::Vec<LineStates, { firmware_protocol::MAX_SEQUENCE_STEPS }>, usize> {
    let mut table = heapless::Vec::new();
    for s in &seq.steps {
        table.push(line_states(*s)).map_err(|_| seq.steps.len())?;
    }
    Ok(table)
}

/// All three lines in one state.
pub fn all_lines(s: LineState) -> LineStates {
    LineStates { v1: s, c: s, v2: s }
}

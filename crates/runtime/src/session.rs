//! The async session: a thin shell around the sans-IO [`Sequencer`] and the [`HostCore`].
//!
//! ```text
//!  link rx ──UnitMsg──▶ core (signal chain + live model) ──RunEvent──▶ EventBus ──▶ subscribers
//!     │                   ▲                                   ▲
//!     └──────▶ sequencer ─┼── SeqEvent (phase, log, loss) ────┘
//!  link tx ◀──Command─────┘   balance readings ──▶ core
//! ```
//! One loop on one task: it sends what the sequencer asks, opens and closes the link,
//! hands every unit message to the core and the sequencer, and sleeps until the next
//! deadline, a message, a balance reading, the stats tick or cancellation. Time is read
//! only through `tokio::time`, so the same loop runs on the real clock and, under a paused
//! runtime, on the virtual clock. Shutdown order: the sequencer sends Stop and Vent, the
//! link is drained for its drain time, the loop returns, the caller finishes the bus (and
//! with it the recording).

use crate::link::{LinkError, LinkErrorKind, LinkStats as RxStats, MsgRx, MsgTx};
use firmware_protocol::{HostMsg, UnitMsg};
use pumpbench_host_core::{
    core::{HostCore, Summary},
    events::{At, EventBus, EventSink, LogLevel, Phase, Progress, RunEvent},
    sequencer::{Command, SeqEvent, Sequencer, SequencerConfig, SessionEnd},
    topics::{BalanceReading, LinkStats},
};
use pumpbench_record::RecordSender;
use std::{
    future::Future,
    pin::Pin,
    sync::{Arc, Mutex},
    time::Duration,
};
use tokio::{sync::mpsc, time::Instant};
use tokio_util::sync::CancellationToken;

pub use pumpbench_host_core::sequencer::{all_lines, ReconnectPolicy};

/// A balance reading handed to the session.
#[derive(Debug, Clone)]
pub struct MassReading {
    /// When it was taken: run time for the simulated balance; ignored when `received` is
    /// given.
    pub at: At,
    /// When its line arrived on the host (a real balance): the session maps this instant
    /// to run time on its own clock, so the stamp does not depend on when the balance task
    /// started or when the session got round to the reading.
    pub received: Option<Instant>,
    /// Mass, kg.
    pub mass_kg: f64,
    /// The balance's stability mark.
    pub stable: bool,
    /// The line as the balance sent it.
    pub raw_line: String,
}

/// What a balance task hands to the session: a reading, or a problem with the balance
/// (silence, garbage, an error reply, a lost port) that goes onto `/log` and the status
/// line at once, and into the summary's `q_av_note` when Q_av stays unknown.
#[derive(Debug, Clone)]
pub enum BalanceFeed {
    /// A reading.
    Reading(MassReading),
    /// A problem (warning) or its end (info), in words.
    Note {
        /// Warning for a problem, Info when readings resume.
        level: LogLevel,
        /// What happened.
        text: String,
    },
}

/// Session settings.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// The sequencer's settings.
    pub seq: SequencerConfig,
    /// How often `/link/stats` and the progress event are emitted.
    pub stats_period: Duration,
    /// The whole run's planned length for the progress events, s (every plan segment, a
    /// setpoint's trim segments and the zero readings between segments; None: until
    /// stopped).
    pub planned_s: Option<f64>,
}

impl SessionConfig {
    /// The session for `seq`: progress as often as [`crate::plan::RunOptions::default`] says, the
    /// planned length from `seq`'s duration and its later segments.
    pub fn new(seq: SequencerConfig) -> Self {
        let planned_s = seq.duration.map(|d| {
            d.as_secs_f64()
                + seq
                    .next_segments
                    .iter()
                    .map(|s| (s.duration + s.zero).as_secs_f64())
                    .sum::<f64>()
        });
        SessionConfig {
            seq,
            stats_period: crate::plan::RunOptions::default().stats_period,
            planned_s,
        }
    }
}

/// Opens the link to the unit, and again after a loss.
#[allow(async_fn_in_trait)]
pub trait Connector {
    /// The sending half.
    type Tx: MsgTx<HostMsg>;
    /// The receiving half.
    type Rx: MsgRx<UnitMsg> + 'static;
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

impl<T: MsgTx<HostMsg>, R: MsgRx<UnitMsg> + 'static> Connector for OnceLink<T, R> {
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
    Fut: Future<Output = Result<(T, R), String>>,
    T: MsgTx<HostMsg>,
    R: MsgRx<UnitMsg> + 'static,
{
    type Tx = T;
    type Rx = R;
    async fn connect(&mut self) -> Result<(T, R), String> {
        (self.0)().await
    }
}

/// The receiver's counters, shared between its future and the loop.
type SharedStats = Arc<Mutex<RxStats>>;

/// One open connection: the sender, and the receiver running in its own future (the trait
/// does not promise that `recv` is cancel-safe, so it is never dropped mid-frame).
struct Conn<T> {
    tx: T,
    msgs: mpsc::Receiver<Result<UnitMsg, LinkError>>,
    reader: Pin<Box<dyn Future<Output = ()>>>,
    stats: SharedStats,
}

impl<T> Conn<T> {
    fn new<R: MsgRx<UnitMsg> + 'static>(tx: T, mut rx: R) -> Self {
        let (msg_tx, msgs) = mpsc::channel(1024);
        let stats: SharedStats = Arc::default();
        let shared = stats.clone();
        let reader = Box::pin(async move {
            loop {
                let got = rx.recv().await;
                *shared.lock().unwrap_or_else(|p| p.into_inner()) = rx.stats();
                let end = got.is_err();
                if msg_tx.send(got).await.is_err() || end {
                    break;
                }
            }
            std::future::pending::<()>().await;
        });
        Conn {
            tx,
            msgs,
            reader,
            stats,
        }
    }

    async fn recv(&mut self) -> Option<Result<UnitMsg, LinkError>> {
        tokio::select! {
            biased;
            m = self.msgs.recv() => m,
            () = &mut self.reader => None,
        }
    }

    fn stats(&self) -> RxStats {
        *self.stats.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Counters over every connection of the run.
#[derive(Debug, Default, Clone, Copy)]
struct Totals {
    closed: RxStats,
}

impl Totals {
    fn with(&self, open: Option<RxStats>) -> RxStats {
        let o = open.unwrap_or_default();
        RxStats {
            messages: self.closed.messages + o.messages,
            crc_errors: self.closed.crc_errors + o.crc_errors,
            decode_errors: self.closed.decode_errors + o.decode_errors,
            framing_errors: self.closed.framing_errors + o.framing_errors,
            garbage_units: self.closed.garbage_units + o.garbage_units,
            rx_units: self.closed.rx_units + o.rx_units,
            trailing_code_frames: self.closed.trailing_code_frames + o.trailing_code_frames,
        }
    }
}

/// What woke the loop. Unit messages travel inline (an allocation per message would
/// cost more than the size).
#[allow(clippy::large_enum_variant)]
enum Woke {
    Cancel,
    Msg(Option<Result<UnitMsg, LinkError>>),
    Timeout,
    Balance(Option<BalanceFeed>),
    Tick,
}

/// The session's view of the run for its progress events.
#[derive(Debug, Clone, Copy)]
struct View {
    phase: Phase,
    duration_s: Option<f64>,
}

/// Runs a session until the duration elapses, the link is lost for good or `cancel`.
///
/// Everything the run produces goes into `bus`; `recorder` (if any) is watched for a
/// write error, which stops the run cleanly with [`SessionEnd::RecorderFailed`]. The
/// caller finishes the bus after this returns. Returns the outcome and the link's
/// counters over every connection.
pub async fn run_session<C: Connector>(
    cfg: SessionConfig,
    core: &mut HostCore,
    mut link: C,
    mut balance: Option<mpsc::Receiver<BalanceFeed>>,
    bus: &mut EventBus,
    recorder: Option<RecordSender>,
    cancel: CancellationToken,
) -> (SessionEnd, RxStats) {
    let t0 = Instant::now();
    let now = || t0.elapsed();
    let mut seq_cfg = cfg.seq;
    seq_cfg.reconnects = seq_cfg.reconnects && link.reconnects();
    let mut view = View {
        phase: Phase::Connecting,
        duration_s: cfg.planned_s,
    };
    let wanted = seq_cfg.unit_config.clone();
    let mut seq = Sequencer::new(seq_cfg);
    let mut conn: Option<Conn<C::Tx>> = None;
    let mut totals = Totals::default();
    let mut tick = tokio::time::interval(cfg.stats_period.max(Duration::from_millis(10)));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut cancelled = false;
    let mut recorder_failed = false;
    bus.set_host_now(0.0);
    seq.start(now());
    let end = loop {
        bus.set_host_now(now().as_secs_f64());
        // What the sequencer asks of the link.
        while let Some(c) = seq.poll_command() {
            match c {
                Command::Send(m) => {
                    let Some(cn) = conn.as_mut() else { continue };
                    if let Err(e) = cn.tx.send(&m).await {
                        if e.kind == LinkErrorKind::Disconnected {
                            close(&mut conn, &mut totals);
                            seq.handle_link_lost(now(), &e.to_string());
                        } else {
                            bus.log(
                                LogLevel::Warning,
                                "pumpbench.session",
                                format!("sending {}: {e}", msg_name(&m)),
                            );
                        }
                    }
                }
                Command::Connect => match link.connect().await {
                    Ok((tx, rx)) => {
                        conn = Some(Conn::new(tx, rx));
                        seq.handle_connected(now());
                    }
                    Err(e) => seq.handle_connect_failed(now(), &e),
                },
                Command::Disconnect => close(&mut conn, &mut totals),
            }
        }
        bus.set_host_now(now().as_secs_f64());
        // What the sequencer reports.
        while let Some(ev) = seq.poll_event() {
            match ev {
                SeqEvent::Phase(p) => {
                    view.phase = p;
                    bus.phase(p);
                    if p != Phase::Done {
                        bus.log(LogLevel::Info, "pumpbench.session", p.label());
                    }
                }
                SeqEvent::Log(level, text) => bus.log(level, "pumpbench.session", text),
                SeqEvent::LinkLost(reason) => {
                    if let Err(e) = core.on_link_lost(&reason, bus) {
                        bus.log(LogLevel::Error, "pumpbench.session", e.to_string());
                    }
                }
                SeqEvent::LinkRestored {
                    wall_gap_s,
                    attempts,
                } => {
                    core.on_link_restored(wall_gap_s, attempts);
                    bus.log(
                        LogLevel::Warning,
                        "pumpbench.session",
                        format!("link reopened after {wall_gap_s:.1} s ({attempts} attempts); restarting the sequence"),
                    );
                }
            }
        }
        if let Some(end) = seq.outcome() {
            break end.clone();
        }
        let deadline = seq.poll_timeout().map(|d| t0 + d);
        let woke = tokio::select! {
            biased;
            () = cancel.cancelled(), if !cancelled => Woke::Cancel,
            m = async { match conn.as_mut() { Some(c) => c.recv().await, None => std::future::pending().await } } => Woke::Msg(m),
            () = async { match deadline { Some(d) => tokio::time::sleep_until(d).await, None => std::future::pending().await } } => Woke::Timeout,
            r = async { match balance.as_mut() { Some(b) => b.recv().await, None => std::future::pending().await } } => Woke::Balance(r),
            _ = tick.tick() => Woke::Tick,
        };
        let t = now();
        bus.set_host_now(t.as_secs_f64());
        match woke {
            Woke::Cancel => {
                cancelled = true;
                bus.log(
                    LogLevel::Warning,
                    "pumpbench.session",
                    "interrupted: stopping the unit and venting the lines",
                );
                seq.cancel(t);
            }
            Woke::Msg(Some(Ok(msg))) => {
                if let UnitMsg::SampleBatch(b) = &msg {
                    bus.observe_unit(b.t_first_us.0);
                }
                if let UnitMsg::HelloReply { capabilities, .. } = &msg {
                    if let Some(reason) = unfit(capabilities, &wanted, core.adc_bits()) {
                        seq.refuse(
                            t,
                            pumpbench_host_core::sequencer::Refusal::Capabilities { reason },
                        );
                    }
                }
                if let Err(e) = core.on_unit_msg(&msg, bus) {
                    bus.log(
                        LogLevel::Error,
                        "pumpbench.session",
                        format!("processing error: {e}"),
                    );
                }
                // A setpoint's next trim segment, chosen by the core's controller.
                if let Some(next) = core.take_new_segment() {
                    let d = Duration::from_secs_f64(next.duration_s());
                    let s = seq.settings_at(next.drive.freq_hz, d);
                    seq.push_segment(s);
                }
                if let UnitMsg::Fault { code, detail, .. } = &msg {
                    bus.log(
                        LogLevel::Warning,
                        "pumpbench.unit",
                        format!("the unit reports a fault: {code:?} (detail {detail})"),
                    );
                }
                seq.handle_unit_msg(t, &msg);
            }
            Woke::Msg(Some(Err(e))) => {
                close(&mut conn, &mut totals);
                seq.handle_link_lost(t, &e.to_string());
            }
            Woke::Msg(None) => {
                close(&mut conn, &mut totals);
                seq.handle_link_lost(t, "the link's receiver stopped");
            }
            Woke::Timeout => seq.handle_timeout(t),
            Woke::Balance(Some(BalanceFeed::Reading(r))) => balance_reading(core, bus, &r, t0),
            Woke::Balance(Some(BalanceFeed::Note { level, text })) => {
                if level >= LogLevel::Warning {
                    core.note_balance_problem(&text);
                }
                bus.log(level, "pumpbench.balance", text);
            }
            Woke::Balance(None) => balance = None,
            Woke::Tick => {
                emit_stats(bus, &totals, conn.as_ref(), recorder.as_ref());
                emit_progress(bus, core, view, conn.is_some());
                if !recorder_failed {
                    if let Some(e) = recorder.as_ref().and_then(|r| r.stats().first_error) {
                        recorder_failed = true;
                        bus.log(
                            LogLevel::Error,
                            "pumpbench.recorder",
                            format!("recording failed: {e}; stopping the run"),
                        );
                        seq.abort(t, SessionEnd::RecorderFailed(e));
                    }
                }
            }
        }
    };
    close(&mut conn, &mut totals);
    bus.set_host_now(now().as_secs_f64());
    emit_stats::<C::Tx>(bus, &totals, None, recorder.as_ref());
    (end, totals.closed)
}

fn close<T>(conn: &mut Option<Conn<T>>, totals: &mut Totals) {
    if let Some(c) = conn.take() {
        totals.closed = totals.with(Some(c.stats()));
    }
}

fn msg_name(m: &HostMsg) -> &'static str {
    match m {
        HostMsg::Hello { .. } => "Hello",
        HostMsg::Configure(_) => "Configure",
        HostMsg::ScheduleLines { .. } => "ScheduleLines",
        HostMsg::SetLinesNow { .. } => "SetLinesNow",
        HostMsg::Start { .. } => "Start",
        HostMsg::Stop => "Stop",
        HostMsg::Vent => "Vent",
        HostMsg::Heartbeat { .. } => "Heartbeat",
    }
}

/// What in the unit's reported capabilities does not fit the run, if anything: the host
/// reads counts with its own ADC resolution, and asks for channels, a rate and a table.
pub fn unfit(
    caps: &firmware_protocol::Capabilities,
    wanted: &firmware_protocol::UnitConfig,
    host_adc_bits: u32,
) -> Option<String> {
    if u32::from(caps.adc_bits) != host_adc_bits {
        return Some(format!(
            "it reports {}-bit ADC counts and the host's signal chain reads {host_adc_bits}-bit counts (V = counts · V_ref / (2^bits − 1)); its volts would be misread",
            caps.adc_bits
        ));
    }
    let highest = 8 - wanted.channel_mask.0.leading_zeros() as u8;
    if caps.channel_count < highest {
        return Some(format!(
            "it has {} ADC channels and the run samples channel {} (mask {:#07b})",
            caps.channel_count,
            highest.saturating_sub(1),
            wanted.channel_mask.0
        ));
    }
    if wanted.sample_rate_hz > caps.max_sample_rate_hz {
        return Some(format!(
            "it samples at most {} Hz and the run asks {} Hz (--sample-rate-hz)",
            caps.max_sample_rate_hz, wanted.sample_rate_hz
        ));
    }
    if wanted.sequence.len() > usize::from(caps.max_sequence_steps) {
        return Some(format!(
            "it takes at most {} sequence steps and the run has {}",
            caps.max_sequence_steps,
            wanted.sequence.len()
        ));
    }
    None
}

/// A balance reading: recorded, and into the core's Q_av fit.
fn balance_reading(core: &mut HostCore, bus: &mut EventBus, r: &MassReading, t0: Instant) {
    let at = match r.received {
        Some(i) => At::Host(i.saturating_duration_since(t0).as_secs_f64()),
        None => r.at,
    };
    let t_s = match at {
        At::Run(t) => t,
        At::Host(h) => bus.run_time_of_host(h),
        At::Unit(_) => return,
    };
    let mass_g = r.mass_kg * 1e3;
    bus.emit(
        At::Run(t_s),
        RunEvent::Balance(BalanceReading {
            t_s,
            mass_g,
            stable: r.stable,
            raw_line: r.raw_line.clone(),
        }),
    );
    // The core takes the mass as recorded (g → kg), so a replay computes the same bits.
    if let Err(e) = core.on_balance(t_s, mass_g * 1e-3, r.stable) {
        bus.log(LogLevel::Warning, "pumpbench.balance", e.to_string());
    }
}

fn emit_stats<T>(
    bus: &mut EventBus,
    totals: &Totals,
    conn: Option<&Conn<T>>,
    recorder: Option<&RecordSender>,
) {
    let s = totals.with(conn.map(Conn::stats));
    let now = bus.host_now_s();
    bus.emit(
        At::Host(now),
        RunEvent::LinkStats(LinkStats {
            t_s: f64::NAN,
            messages: s.messages,
            crc_errors: s.crc_errors,
            decode_errors: s.decode_errors,
            dropped: recorder.map_or(0, |r| r.stats().total_dropped()),
            framing_errors: s.framing_errors,
            garbage_units: s.garbage_units,
            rx_units: s.rx_units,
        }),
    );
}

fn emit_progress(bus: &mut EventBus, core: &HostCore, view: View, link_open: bool) {
    let now = bus.host_now_s();
    let summary: Summary = core.summary();
    bus.emit(
        At::Host(now),
        RunEvent::Progress(Box::new(Progress {
            t_s: f64::NAN,
            phase: view.phase,
            duration_s: view.duration_s,
            link_open,
            summary,
        })),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::RunOptions;
    use firmware_protocol::{ChannelMask, LineState, UnitConfig};
    use pumpbench_host_core::sequencer::{all_lines, SegmentSettings};

    fn unit_config() -> UnitConfig {
        UnitConfig {
            p0_pa: [30_000; 3],
            pressure_limit_pa: 80_000,
            sample_rate_hz: 1000,
            channel_mask: ChannelMask::ALL,
            samples_per_batch: 40,
            sequence: heapless::Vec::new(),
            step_period_us: 333_333,
            heartbeat_timeout_ms: 500,
        }
    }

    /// The progress events' planned length is the whole plan's (the status line's
    /// "running t / planned s"), not the first segment's.
    #[test]
    fn the_planned_length_counts_every_segment_and_its_zero_reading() {
        let opts = RunOptions::default();
        let lines = all_lines(LineState::Vented);
        let mut seq = opts.sequencer_config(unit_config(), lines, 6, Some(Duration::from_secs(20)));
        assert_eq!(SessionConfig::new(seq.clone()).planned_s, Some(20.0));
        for (len_s, zero_ms) in [(30, 0), (40, 2_500)] {
            seq.next_segments.push(SegmentSettings {
                unit_config: unit_config(),
                warm_up: lines,
                steps: 6,
                duration: Duration::from_secs(len_s),
                zero: Duration::from_millis(zero_ms),
            });
        }
        let cfg = SessionConfig::new(seq.clone());
        assert_eq!(cfg.planned_s, Some(92.5));
        assert_eq!(cfg.stats_period, opts.stats_period);
        seq.duration = None;
        assert_eq!(SessionConfig::new(seq).planned_s, None);
    }
}

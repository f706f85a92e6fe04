//! The host's sequencing as a sans-IO state machine: unit messages and time in; commands
//! for the link, the next deadline and the outcome out. It never touches a socket or a
//! clock, so it is tested by stepping `now` by hand; the async session
//! ([`pumpbench_runtime::session`]) is a thin shell that feeds it.
//!
//! The sequence (a firmware author can test against it, see `firmware-protocol/README.md`):
//! open the link → Hello (answer within [`SequencerConfig::reply_timeout`]) → on the first
//! connection a zero reading: Configure a one-step table with every line vented, Start
//! now, sample for [`SequencerConfig::zero`], Stop → Configure the run's table → the
//! warm-up states now (SetLinesNow; the unit's StepEvent for it is the run's origin) →
//! Start at origin + one period → the run's duration → Stop → Vent → drain for
//! [`SequencerConfig::drain`]. Heartbeats every [`SequencerConfig::heartbeat`] while the
//! link is open.
//!
//! A lost link (the shell reports it, or no frame arrives for
//! [`SequencerConfig::watchdog`]) is reopened with back-off ([`ReconnectPolicy`]) once
//! the run has started; the sequence then restarts as at the start (without the zero
//! reading), on the old schedule's time axis.
//!
//! Methods in the order quinn-proto sorts them: `handle_*` for what arrived or fired,
//! `cancel`/`abort` for the application, `poll_*` for what the caller must do next
//! (drain [`Sequencer::poll_command`] and [`Sequencer::poll_event`] after every call,
//! then sleep until [`Sequencer::poll_timeout`]).

use crate::events::{LogLevel, Phase};
use firmware_protocol::{
    CommandKind, HostMsg, LineState, LineStates, NackReason, StartTime, UnitConfig, UnitMicros,
    UnitMsg, PROTOCOL_VERSION,
};
use std::{collections::VecDeque, fmt, time::Duration};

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

/// What the sequencer needs to know.
#[derive(Debug, Clone)]
pub struct SequencerConfig {
    /// Sent in Configure.
    pub unit_config: UnitConfig,
    /// The warm-up states (the last step's).
    pub warm_up: LineStates,
    /// Steps per cycle.
    pub steps: usize,
    /// Run length after Start is sent; None = until cancelled.
    pub duration: Option<Duration>,
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// Drive the sequence (false: Hello, then listen until cancelled).
    pub drive: bool,
    /// Length of the zero reading (lines vented, before the run); zero = none.
    pub zero: Duration,
    /// What to do when the link is lost.
    pub reconnect: ReconnectPolicy,
    /// Whether the link can be opened again (false for an in-memory link).
    pub reconnects: bool,
    /// How long the unit has to answer a command.
    pub reply_timeout: Duration,
    /// How long the link is drained after Stop and Vent.
    pub drain: Duration,
    /// No frame from the unit for this long (while the link is open and Hello was
    /// answered) is a lost link.
    pub watchdog: Duration,
    /// An experiment plan's segments after the first (whose settings are the fields
    /// above), run back to back: at the end of each, Stop → Configure the next → its
    /// warm-up states → Start one period later, without a new zero reading.
    pub next_segments: Vec<SegmentSettings>,
}

/// What the sequencer sends for one segment of a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentSettings {
    /// Sent in Configure.
    pub unit_config: UnitConfig,
    /// The warm-up states.
    pub warm_up: LineStates,
    /// Steps per cycle.
    pub steps: usize,
    /// Its length from its warm-up edge.
    pub duration: Duration,
    /// A zero reading before it (the plan's `rezero`): after the previous segment's Stop,
    /// the one-step all-vented table for this long (the settle time
    /// [`crate::core::REZERO_SETTLE_S`] and the zero reading), then Stop; zero = none.
    pub zero: Duration,
}

impl SequencerConfig {
    /// The host-side link watchdog for a configuration: no frame for longer than the
    /// largest of 1 s, five heartbeat periods (every heartbeat is answered by a Status)
    /// and three batch periods.
    pub fn watchdog_for(unit_config: &UnitConfig, heartbeat: Duration) -> Duration {
        let batch_s = f64::from(unit_config.samples_per_batch.max(1))
            / f64::from(unit_config.sample_rate_hz.max(1));
        let batch = Duration::from_secs_f64(batch_s.min(3600.0));
        Duration::from_secs(1).max(heartbeat * 5).max(batch * 3)
    }
}

/// Why the unit refused the run.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum Refusal {
    /// No answer within the reply timeout.
    NoAnswer {
        /// What was asked.
        what: &'static str,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// The unit answered Nack.
    Nack {
        /// What was asked.
        what: &'static str,
        /// The unit's reason.
        reason: NackReason,
    },
    /// The unit speaks another protocol version.
    ProtocolVersion {
        /// The unit's version.
        unit: u16,
        /// Ours.
        host: u16,
    },
    /// The unit's reported capabilities do not fit the run (ADC resolution, channels,
    /// rate, table length): the host will not misread its data.
    Capabilities {
        /// What does not fit, in words.
        reason: String,
    },
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::NoAnswer { what, timeout_ms } => {
                write!(
                    f,
                    "no answer to {what} within {:.1} s",
                    *timeout_ms as f64 / 1e3
                )
            }
            Refusal::Nack { what, reason } => write!(f, "the unit refused {what}: {reason:?}"),
            Refusal::ProtocolVersion { unit, host } => {
                write!(f, "the unit speaks protocol {unit}, the host {host}")
            }
            Refusal::Capabilities { reason } => write!(f, "the unit cannot run this: {reason}"),
        }
    }
}

/// How a session ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SessionEnd {
    /// The duration elapsed and the unit was stopped and vented.
    Completed,
    /// Cancelled (a signal): the unit was stopped and vented if the link allowed.
    Cancelled,
    /// The link went away for good.
    LinkLost(String),
    /// The unit refused the configuration or did not answer.
    UnitRefused(Refusal),
    /// The recording could not be written (a full disk, a file-size limit): the run was
    /// stopped and the lines vented; what was flushed before stays in the file.
    RecorderFailed(String),
}

impl SessionEnd {
    /// The name recorded in `/run/summary.outcome`.
    pub const fn name(&self) -> &'static str {
        match self {
            SessionEnd::Completed => "Completed",
            SessionEnd::Cancelled => "Cancelled",
            SessionEnd::LinkLost(_) => "LinkLost",
            SessionEnd::UnitRefused(_) => "UnitRefused",
            SessionEnd::RecorderFailed(_) => "RecorderFailed",
        }
    }
}

impl fmt::Display for SessionEnd {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SessionEnd::Completed => f.write_str("completed"),
            SessionEnd::Cancelled => f.write_str("cancelled"),
            SessionEnd::LinkLost(r) => write!(f, "link lost: {r}"),
            SessionEnd::UnitRefused(r) => write!(f, "{r}"),
            SessionEnd::RecorderFailed(r) => write!(f, "recording failed: {r}"),
        }
    }
}

/// What the shell must do.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Send this message.
    Send(HostMsg),
    /// Open the link (answer with `handle_connected` or `handle_connect_failed`).
    Connect,
    /// Close the link (the watchdog found it silent); `handle_link_lost` follows.
    Disconnect,
}

/// What the sequencer reports (for the event stream and the core).
#[derive(Debug, Clone, PartialEq)]
pub enum SeqEvent {
    /// The phase changed.
    Phase(Phase),
    /// A line for the log.
    Log(LogLevel, String),
    /// The link was lost during the run (the core abandons the open cycle).
    LinkLost(String),
    /// The link is back and configured; the next warm-up edge restarts the run.
    LinkRestored {
        /// Host time from the loss to now, s.
        wall_gap_s: f64,
        /// Connection attempts.
        attempts: u32,
    },
}

#[derive(Debug, Clone, PartialEq)]
enum State {
    Connecting,
    Hello {
        deadline: Duration,
    },
    Listening,
    ZeroConfigure {
        deadline: Duration,
    },
    Zeroing {
        until: Duration,
    },
    ZeroStop {
        deadline: Duration,
    },
    SegmentStop {
        deadline: Duration,
    },
    /// A restart found the unit still running the sequence from before the gap (the host
    /// gave up on a link the unit kept): Stop, then the configuration.
    RestartStop {
        deadline: Duration,
    },
    Configure {
        deadline: Duration,
    },
    WarmUpEdge {
        deadline: Duration,
    },
    Running,
    Backoff {
        until: Duration,
    },
    Stopping {
        until: Duration,
        end: SessionEnd,
    },
    Done(SessionEnd),
}

/// How often a unit may vent itself in one run before the host gives up on it.
pub const MAX_SELF_VENTS: u32 = 3;

/// The sequencer.
#[derive(Debug)]
pub struct Sequencer {
    cfg: SequencerConfig,
    state: State,
    commands: VecDeque<Command>,
    events: VecDeque<SeqEvent>,
    /// The link is open (between `handle_connected` and the loss).
    connected: bool,
    next_heartbeat: Option<Duration>,
    heartbeat_counter: u32,
    last_rx: Duration,
    /// The sequence was started (a loss after this is resumed from).
    started: bool,
    /// End of the run, set when the sequence first starts.
    run_deadline: Option<Duration>,
    /// Since when the link is down, and the connection attempts so far.
    down_since: Option<(Duration, u32)>,
    /// Times the unit vented its lines by itself in this run.
    self_vents: u32,
    /// The next wait between attempts (kept across attempts whose port opened but whose
    /// unit did not answer; reset when the sequence restarts).
    backoff: Option<Duration>,
    last_error: String,
    lost_reason: String,
    /// Unit time of the run's origin, µs.
    origin_us: Option<u64>,
    /// Segments of the plan started after the first.
    segments_done: usize,
    /// Length of the zero reading under way.
    zero_len: Duration,
    /// This connection already stopped a unit that answered Busy to a restart's Configure
    /// (a second Busy is refused).
    restart_stopped: bool,
    /// Unit time of the warm-up edge the sequence (re)started from, µs: a Status or Fault
    /// stamped before it is from before the (re)start, not news of a vent.
    running_from_us: Option<u64>,
}

impl Sequencer {
    /// A sequencer; call [`Sequencer::start`] to begin.
    pub fn new(cfg: SequencerConfig) -> Self {
        let zero_len = cfg.zero;
        Sequencer {
            cfg,
            state: State::Connecting,
            commands: VecDeque::new(),
            events: VecDeque::new(),
            connected: false,
            next_heartbeat: None,
            heartbeat_counter: 0,
            last_rx: Duration::ZERO,
            started: false,
            run_deadline: None,
            down_since: None,
            self_vents: 0,
            backoff: None,
            last_error: String::new(),
            lost_reason: String::new(),
            origin_us: None,
            segments_done: 0,
            zero_len,
            restart_stopped: false,
            running_from_us: None,
        }
    }

    /// Adds a segment right after the one that runs (a setpoint's next trim segment,
    /// before the plan's later segments); it runs if it is given before that one ends.
    pub fn push_segment(&mut self, s: SegmentSettings) {
        let at = self.segments_done.min(self.cfg.next_segments.len());
        self.cfg.next_segments.insert(at, s);
    }

    /// The settings of a segment like the current one at `freq_hz`, lasting `duration`.
    pub fn settings_at(&self, freq_hz: f64, duration: Duration) -> SegmentSettings {
        let mut unit_config = self.cfg.unit_config.clone();
        unit_config.step_period_us = (1e6 / freq_hz).round() as u32;
        SegmentSettings {
            unit_config,
            warm_up: self.cfg.warm_up,
            steps: self.cfg.steps,
            duration,
            zero: Duration::ZERO,
        }
    }

    /// The plan's segment that runs (0 for a single run).
    pub fn segment(&self) -> usize {
        self.segments_done
    }

    // ---- getters ----

    /// The outcome, once the session is over.
    pub fn outcome(&self) -> Option<&SessionEnd> {
        match &self.state {
            State::Done(end) => Some(end),
            _ => None,
        }
    }

    /// Whether the sequence has started.
    pub fn started(&self) -> bool {
        self.started
    }

    /// Unit time of the origin (the first warm-up edge), µs.
    pub fn origin_us(&self) -> Option<u64> {
        self.origin_us
    }

    /// The run's end on the session's clock, once started.
    pub fn run_deadline(&self) -> Option<Duration> {
        self.run_deadline
    }

    // ---- handle_* ----

    /// Begins: asks the shell to open the link.
    pub fn start(&mut self, _now: Duration) {
        self.phase(Phase::Connecting);
        self.commands.push_back(Command::Connect);
    }

    /// The link is open.
    pub fn handle_connected(&mut self, now: Duration) {
        if !matches!(self.state, State::Connecting) {
            return;
        }
        self.connected = true;
        self.restart_stopped = false;
        self.last_rx = now;
        self.next_heartbeat = Some(now + self.cfg.heartbeat);
        self.send(HostMsg::Hello {
            protocol_version: PROTOCOL_VERSION,
        });
        self.state = State::Hello {
            deadline: now + self.cfg.reply_timeout,
        };
    }

    /// Opening the link failed.
    pub fn handle_connect_failed(&mut self, now: Duration, error: &str) {
        if !matches!(self.state, State::Connecting) {
            return;
        }
        if self.down_since.is_none() {
            self.finish(SessionEnd::LinkLost(format!("opening the link: {error}")));
            return;
        }
        self.last_error = error.to_string();
        self.schedule_attempt(now);
    }

    /// The link reported a loss (a hang-up, an I/O error).
    pub fn handle_link_lost(&mut self, now: Duration, reason: &str) {
        if !self.connected {
            return;
        }
        self.connected = false;
        self.next_heartbeat = None;
        match std::mem::replace(&mut self.state, State::Connecting) {
            State::Stopping { end, .. } => {
                self.finish(end);
                return;
            }
            State::Done(end) => {
                self.state = State::Done(end);
                return;
            }
            _ => {}
        }
        self.lost(now, reason.to_string());
    }

    /// A message from the unit.
    pub fn handle_unit_msg(&mut self, now: Duration, msg: &UnitMsg) {
        if !self.connected {
            return;
        }
        self.last_rx = now;
        // A unit that vents its lines by itself while the sequence runs (its watchdog
        // fired, or it reports Vented) no longer pumps: handled like a lost link.
        if matches!(self.state, State::Running) {
            let vented = match msg {
                UnitMsg::Fault {
                    code: firmware_protocol::FaultCode::WatchdogVent,
                    t_unit_us,
                    ..
                } => Some(("its watchdog fired (Fault WatchdogVent)", t_unit_us)),
                UnitMsg::Fault {
                    code: firmware_protocol::FaultCode::OverPressure,
                    t_unit_us,
                    ..
                } => Some((
                    "a line pressure exceeded its limit (Fault OverPressure)",
                    t_unit_us,
                )),
                UnitMsg::Status {
                    state: firmware_protocol::RunState::Vented,
                    t_unit_us,
                    ..
                } => Some(("its status says Vented", t_unit_us)),
                _ => None,
            };
            // Stamped before the warm-up edge the sequence started from (a Status or a
            // Fault that a busy host reads late, after a restart): old news.
            let stale = |t: &UnitMicros| self.running_from_us.is_some_and(|from| t.0 < from);
            if let Some((why, _)) = vented.filter(|(_, t)| !stale(t)) {
                self.vented_by_unit(now, format!("the unit vented its lines by itself: {why}"));
                return;
            }
        }
        match (&self.state, msg) {
            (
                State::Hello { .. },
                UnitMsg::HelloReply {
                    protocol_version, ..
                },
            ) => {
                if *protocol_version != PROTOCOL_VERSION {
                    let r = Refusal::ProtocolVersion {
                        unit: *protocol_version,
                        host: PROTOCOL_VERSION,
                    };
                    self.refused(now, r);
                } else if !self.cfg.drive {
                    self.state = State::Listening;
                } else if !self.cfg.zero.is_zero() && !self.started {
                    self.begin_zero(now, self.cfg.zero);
                } else {
                    self.configure(now);
                }
            }
            (State::ZeroConfigure { .. }, UnitMsg::Ack { .. }) => {
                self.phase(Phase::ZeroReading);
                self.send(HostMsg::Start {
                    start: StartTime::Now,
                });
                self.state = State::Zeroing {
                    until: now + self.zero_len,
                };
            }
            (State::ZeroConfigure { .. }, UnitMsg::Nack { reason, .. }) => {
                let r = Refusal::Nack {
                    what: "the zero-reading configuration",
                    reason: *reason,
                };
                self.refused(now, r);
            }
            (
                State::ZeroStop { .. },
                UnitMsg::Ack {
                    command: CommandKind::Stop,
                },
            ) => self.configure(now),
            (
                State::RestartStop { .. },
                UnitMsg::Ack {
                    command: CommandKind::Stop,
                },
            ) => self.configure(now),
            (
                State::Configure { .. },
                UnitMsg::Nack {
                    reason: NackReason::Busy,
                    ..
                },
            ) if self.down_since.is_some() && !self.restart_stopped => {
                // The host gave up on the link (its own watchdog) while the unit kept
                // running: the unit refuses a new configuration until it is stopped.
                self.restart_stopped = true;
                self.log(
                    LogLevel::Warning,
                    "the unit still runs the sequence from before the gap (Nack Busy to \
                     Configure): stopping it, then restarting"
                        .into(),
                );
                self.send(HostMsg::Stop);
                self.state = State::RestartStop {
                    deadline: now + self.cfg.reply_timeout,
                };
            }
            (
                State::SegmentStop { .. },
                UnitMsg::Ack {
                    command: CommandKind::Stop,
                },
            ) => {
                let Some(next) = self.cfg.next_segments.get(self.segments_done).cloned() else {
                    self.stop(now, SessionEnd::Completed);
                    return;
                };
                self.segments_done += 1;
                self.cfg.unit_config = next.unit_config;
                self.cfg.warm_up = next.warm_up;
                self.cfg.steps = next.steps;
                self.cfg.duration = Some(next.duration);
                self.run_deadline = None;
                self.log(
                    LogLevel::Info,
                    format!(
                        "plan segment {} of {}{}",
                        self.segments_done + 1,
                        self.cfg.next_segments.len() + 1,
                        if next.zero.is_zero() {
                            ""
                        } else {
                            " (a zero reading first)"
                        }
                    ),
                );
                if next.zero.is_zero() {
                    self.configure(now);
                } else {
                    self.begin_zero(now, next.zero);
                }
            }
            (State::Configure { .. }, UnitMsg::Ack { .. }) => {
                if let Some((since, attempts)) = self.down_since {
                    self.events.push_back(SeqEvent::LinkRestored {
                        wall_gap_s: (now.saturating_sub(since)).as_secs_f64(),
                        attempts,
                    });
                }
                self.phase(Phase::WarmUp);
                self.send(HostMsg::SetLinesNow {
                    lines: self.cfg.warm_up,
                });
                self.state = State::WarmUpEdge {
                    deadline: now + self.cfg.reply_timeout,
                };
            }
            (State::Configure { .. }, UnitMsg::Nack { reason, .. }) => {
                let r = Refusal::Nack {
                    what: "the configuration",
                    reason: *reason,
                };
                self.refused(now, r);
            }
            (
                State::WarmUpEdge { .. },
                UnitMsg::StepEvent {
                    t_edge_us,
                    step_index,
                    ..
                },
            ) if usize::from(*step_index) >= self.cfg.steps => {
                let origin = t_edge_us.0;
                self.origin_us.get_or_insert(origin);
                self.running_from_us = Some(origin);
                let period_us =
                    u64::from(self.cfg.unit_config.step_period_us) * self.cfg.steps as u64;
                self.send(HostMsg::Start {
                    start: StartTime::At(UnitMicros(origin + period_us)),
                });
                self.started = true;
                if self.down_since.take().is_some() {
                    self.log(LogLevel::Info, "sequence restarted after the gap".into());
                }
                self.backoff = None;
                if self.run_deadline.is_none() {
                    self.run_deadline = self.cfg.duration.map(|d| now + d);
                }
                self.phase(Phase::Running);
                self.state = State::Running;
            }
            (State::WarmUpEdge { .. }, UnitMsg::Nack { reason, .. }) => {
                let r = Refusal::Nack {
                    what: "the warm-up states",
                    reason: *reason,
                };
                self.refused(now, r);
            }
            _ => {}
        }
    }

    /// Time passed: fires every deadline at or before `now`.
    pub fn handle_timeout(&mut self, now: Duration) {
        if let Some(hb) = self.next_heartbeat {
            if now >= hb && self.connected && !matches!(self.state, State::Stopping { .. }) {
                self.heartbeat_counter = self.heartbeat_counter.wrapping_add(1);
                self.send(HostMsg::Heartbeat {
                    counter: self.heartbeat_counter,
                });
                self.next_heartbeat = Some(now + self.cfg.heartbeat);
            }
        }
        if self.connected
            && !matches!(
                self.state,
                State::Hello { .. } | State::Stopping { .. } | State::Done(_)
            )
            && now >= self.last_rx + self.cfg.watchdog
        {
            let silent = now.saturating_sub(self.last_rx).as_secs_f64();
            self.drop_link(
                now,
                format!(
                    "no frame from the unit for {silent:.1} s (the watchdog allows {:.1} s)",
                    self.cfg.watchdog.as_secs_f64()
                ),
            );
            return;
        }
        match self.state.clone() {
            State::Hello { deadline } if now >= deadline => {
                self.no_answer(now, "Hello");
            }
            State::ZeroConfigure { deadline } if now >= deadline => {
                self.no_answer(now, "Configure (zero reading)");
            }
            State::ZeroStop { deadline } if now >= deadline => {
                self.no_answer(now, "Stop (zero reading)");
            }
            State::SegmentStop { deadline } if now >= deadline => {
                self.no_answer(now, "Stop (between plan segments)");
            }
            State::RestartStop { deadline } if now >= deadline => {
                self.no_answer(now, "Stop (a unit still running at the restart)");
            }
            State::Configure { deadline } if now >= deadline => {
                self.no_answer(now, "Configure");
            }
            State::WarmUpEdge { deadline } if now >= deadline => {
                self.no_answer(now, "the warm-up edge");
            }
            State::Zeroing { until } if now >= until => {
                self.send(HostMsg::Stop);
                self.state = State::ZeroStop {
                    deadline: now + self.cfg.reply_timeout,
                };
            }
            State::Running if self.run_deadline.is_some_and(|d| now >= d) => {
                if self.segments_done < self.cfg.next_segments.len() {
                    // The next segment of the plan: Stop, then its configuration.
                    self.send(HostMsg::Stop);
                    self.state = State::SegmentStop {
                        deadline: now + self.cfg.reply_timeout,
                    };
                } else {
                    self.stop(now, SessionEnd::Completed);
                }
            }
            State::Backoff { until } if now >= until => self.attempt(now),
            State::Stopping { until, end } if now >= until => self.finish(end),
            _ => {}
        }
    }

    // ---- the application's commands ----

    /// Stops the run (a signal): Stop and Vent if the link is open, then the drain.
    pub fn cancel(&mut self, now: Duration) {
        self.abort(now, SessionEnd::Cancelled);
    }

    /// Stops the run with `end` as the outcome (a failed recorder).
    pub fn abort(&mut self, now: Duration, end: SessionEnd) {
        match self.state {
            State::Done(_) | State::Stopping { .. } => {}
            _ if self.connected => self.stop(now, end),
            _ => self.finish(end),
        }
    }

    // ---- poll_* ----

    /// The next command for the link.
    pub fn poll_command(&mut self) -> Option<Command> {
        self.commands.pop_front()
    }

    /// The next event for the stream.
    pub fn poll_event(&mut self) -> Option<SeqEvent> {
        self.events.pop_front()
    }

    /// When to call [`Sequencer::handle_timeout`] next (None: only on input).
    pub fn poll_timeout(&self) -> Option<Duration> {
        let state = match &self.state {
            State::Hello { deadline }
            | State::ZeroConfigure { deadline }
            | State::ZeroStop { deadline }
            | State::SegmentStop { deadline }
            | State::RestartStop { deadline }
            | State::Configure { deadline }
            | State::WarmUpEdge { deadline } => Some(*deadline),
            State::Zeroing { until } | State::Backoff { until } | State::Stopping { until, .. } => {
                Some(*until)
            }
            State::Running => self.run_deadline,
            State::Connecting | State::Listening | State::Done(_) => None,
        };
        let watchdog = (self.connected
            && !matches!(
                self.state,
                State::Hello { .. } | State::Stopping { .. } | State::Done(_)
            ))
        .then_some(self.last_rx + self.cfg.watchdog);
        let hb = self
            .next_heartbeat
            .filter(|_| self.connected && !matches!(self.state, State::Stopping { .. }));
        [state, watchdog, hb].into_iter().flatten().min()
    }

    // ---- internals ----

    fn send(&mut self, msg: HostMsg) {
        self.commands.push_back(Command::Send(msg));
    }

    fn phase(&mut self, p: Phase) {
        self.events.push_back(SeqEvent::Phase(p));
    }

    fn log(&mut self, level: LogLevel, text: String) {
        self.events.push_back(SeqEvent::Log(level, text));
    }

    /// A zero reading of `len`: the run's configuration with a one-step all-vented table
    /// (100 ms steps), Start now, Stop after `len`, then the run's configuration.
    fn begin_zero(&mut self, now: Duration, len: Duration) {
        let mut zc = self.cfg.unit_config.clone();
        zc.sequence.clear();
        let _ = zc.sequence.push(all_lines(LineState::Vented));
        zc.step_period_us = 100_000;
        self.zero_len = len;
        self.send(HostMsg::Configure(zc));
        self.state = State::ZeroConfigure {
            deadline: now + self.cfg.reply_timeout,
        };
    }

    fn configure(&mut self, now: Duration) {
        self.send(HostMsg::Configure(self.cfg.unit_config.clone()));
        self.state = State::Configure {
            deadline: now + self.cfg.reply_timeout,
        };
    }

    fn stop(&mut self, now: Duration, end: SessionEnd) {
        self.phase(Phase::Stopping);
        self.send(HostMsg::Stop);
        self.send(HostMsg::Vent);
        self.state = State::Stopping {
            until: now + self.cfg.drain,
            end,
        };
    }

    fn finish(&mut self, end: SessionEnd) {
        self.connected = false;
        self.next_heartbeat = None;
        self.phase(Phase::Done);
        self.state = State::Done(end);
    }

    fn no_answer(&mut self, now: Duration, what: &'static str) {
        let r = Refusal::NoAnswer {
            what,
            timeout_ms: u64::try_from(self.cfg.reply_timeout.as_millis()).unwrap_or(u64::MAX),
        };
        if self.down_since.is_some() {
            // A reopened port whose unit does not answer yet: keep trying.
            self.commands.push_back(Command::Disconnect);
            self.connected = false;
            self.next_heartbeat = None;
            self.state = State::Connecting;
            self.last_error = r.to_string();
            self.schedule_attempt(now);
        } else {
            self.refused(now, r);
        }
    }

    /// The unit stopped pumping on its own while the link stays up: a gap like a lost
    /// link's, then the sequence is restarted on the same link (Hello, Configure, warm-up,
    /// Start), at most [`MAX_SELF_VENTS`] times a run. With `--reconnect-timeout-s 0`, or
    /// before the run proper, the run ends instead.
    fn vented_by_unit(&mut self, now: Duration, reason: String) {
        self.self_vents += 1;
        if !self.started || self.cfg.reconnect.give_up_after.is_zero() {
            self.drop_link(now, format!("{reason}; it no longer pumps"));
            return;
        }
        if self.self_vents > MAX_SELF_VENTS {
            let text = format!("{reason}, {} times in this run; giving up", self.self_vents);
            self.log(LogLevel::Error, format!("link lost: {text}"));
            self.stop(now, SessionEnd::LinkLost(text));
            return;
        }
        self.down_since = Some((now, 0));
        self.lost_reason = reason.clone();
        self.events.push_back(SeqEvent::LinkLost(reason.clone()));
        self.log(
            LogLevel::Warning,
            format!("{reason}; restarting the sequence on the same link"),
        );
        self.state = State::Connecting;
        self.handle_connected(now);
    }

    /// The host gives up on a connection that is still open (a silent or self-vented
    /// unit): closed, and the reconnect path takes over.
    fn drop_link(&mut self, now: Duration, reason: String) {
        self.commands.push_back(Command::Disconnect);
        self.lost_reason = reason.clone();
        self.connected = false;
        self.next_heartbeat = None;
        self.state = State::Connecting;
        self.lost(now, reason);
    }

    /// The shell found the unit unfit (its capabilities): refused like a Nack.
    pub fn refuse(&mut self, now: Duration, r: Refusal) {
        if !matches!(self.state, State::Done(_) | State::Stopping { .. }) {
            self.refused(now, r);
        }
    }

    fn refused(&mut self, now: Duration, r: Refusal) {
        self.log(LogLevel::Error, r.to_string());
        // Leave the unit safe: Stop and Vent, then the drain.
        self.stop(now, SessionEnd::UnitRefused(r));
    }

    /// The link is gone (`connected` is already false).
    fn lost(&mut self, now: Duration, reason: String) {
        let policy = self.cfg.reconnect;
        if !self.started || !self.cfg.reconnects || policy.give_up_after.is_zero() {
            self.log(LogLevel::Error, format!("link lost: {reason}"));
            self.finish(SessionEnd::LinkLost(reason));
            return;
        }
        if self.down_since.is_none() {
            self.down_since = Some((now, 0));
            self.lost_reason = reason.clone();
            self.events.push_back(SeqEvent::LinkLost(reason.clone()));
            self.log(
                LogLevel::Warning,
                format!(
                    "link lost: {reason}; reconnecting (waits from {:.1} s doubling to {:.1} s, for up to {:.0} s)",
                    policy.first_wait.as_secs_f64(),
                    policy.max_wait.as_secs_f64(),
                    policy.give_up_after.as_secs_f64()
                ),
            );
        }
        self.last_error = reason;
        self.schedule_attempt(now);
    }

    /// Waits before the next attempt, or gives up.
    fn schedule_attempt(&mut self, now: Duration) {
        let policy = self.cfg.reconnect;
        let (since, attempts) = self.down_since.unwrap_or((now, 0));
        let lost = self.lost_reason.clone();
        if now.saturating_sub(since) >= policy.give_up_after {
            let text = format!(
                "{lost}; not back within {:.0} s ({attempts} attempts, last: {})",
                policy.give_up_after.as_secs_f64(),
                self.last_error
            );
            self.log(LogLevel::Error, format!("link lost: {text}"));
            self.finish(SessionEnd::LinkLost(text));
            return;
        }
        let left = self.run_deadline.map(|d| d.saturating_sub(now));
        if left.is_some_and(|l| l.is_zero()) {
            let text = format!(
                "{lost}; the run's duration ended before the link came back ({attempts} attempts, last: {})",
                self.last_error
            );
            self.log(LogLevel::Error, format!("link lost: {text}"));
            self.finish(SessionEnd::LinkLost(text));
            return;
        }
        let wait = self.backoff.unwrap_or(policy.first_wait);
        let nap = left.map_or(wait, |l| wait.min(l));
        self.phase(Phase::Reconnecting);
        self.state = State::Backoff { until: now + nap };
    }

    fn attempt(&mut self, now: Duration) {
        if self.run_deadline.is_some_and(|d| now >= d) {
            self.schedule_attempt(now);
            return;
        }
        let policy = self.cfg.reconnect;
        if let Some((since, attempts)) = self.down_since {
            self.down_since = Some((since, attempts + 1));
        }
        let wait = self.backoff.unwrap_or(policy.first_wait);
        self.backoff = Some((wait * 2).min(policy.max_wait));
        self.state = State::Connecting;
        self.commands.push_back(Command::Connect);
    }
}

/// All three lines in one state.
pub fn all_lines(s: LineState) -> LineStates {
    LineStates { v1: s, c: s, v2: s }
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_protocol::ChannelMask;

    fn cfg() -> SequencerConfig {
        let mut sequence = heapless::Vec::new();
        for _ in 0..6 {
            let _ = sequence.push(all_lines(LineState::High));
        }
        let unit_config = UnitConfig {
            p0_pa: [30_000; 3],
            pressure_limit_pa: 80_000,
            sample_rate_hz: 1000,
            channel_mask: ChannelMask::ALL,
            samples_per_batch: 40,
            sequence,
            step_period_us: 333_333,
            heartbeat_timeout_ms: 500,
        };
        SequencerConfig {
            watchdog: SequencerConfig::watchdog_for(&unit_config, Duration::from_millis(100)),
            unit_config,
            warm_up: all_lines(LineState::Low),
            steps: 6,
            duration: Some(Duration::from_secs(10)),
            heartbeat: Duration::from_millis(100),
            drive: true,
            zero: Duration::from_millis(500),
            reconnect: ReconnectPolicy::default(),
            reconnects: true,
            reply_timeout: Duration::from_secs(3),
            drain: Duration::from_millis(300),
            next_segments: Vec::new(),
        }
    }

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    fn sent(s: &mut Sequencer) -> Vec<Command> {
        std::iter::from_fn(|| s.poll_command()).collect()
    }

    fn hello_reply() -> UnitMsg {
        let us = pumpbench_unit::UnitSettings::new(pumpbench_model::pump::Pump::preset(
            pumpbench_model::pump::Preset::I,
        ));
        UnitMsg::HelloReply {
            protocol_version: PROTOCOL_VERSION,
            firmware_version: us.firmware_version,
            capabilities: us.capabilities,
        }
    }

    fn ack(command: CommandKind) -> UnitMsg {
        UnitMsg::Ack { command }
    }

    fn edge(t_us: u64, step_index: u8) -> UnitMsg {
        UnitMsg::StepEvent {
            step_index,
            cycle_index: 0,
            t_edge_us: UnitMicros(t_us),
            lines: all_lines(LineState::Low),
        }
    }

    /// Drives a sequencer to Running at host time 1 s with origin 5 s on the unit clock.
    fn running() -> Sequencer {
        let mut s = Sequencer::new(cfg());
        s.start(ms(0));
        assert_eq!(sent(&mut s), vec![Command::Connect]);
        s.handle_connected(ms(0));
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::Hello { .. })]
        ));
        s.handle_unit_msg(ms(10), &hello_reply());
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::Configure(_))]
        ));
        s.handle_unit_msg(ms(20), &ack(CommandKind::Configure));
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::Start {
                start: StartTime::Now
            })]
        ));
        s.handle_unit_msg(
            ms(100),
            &UnitMsg::Status {
                t_unit_us: UnitMicros(1),
                state: firmware_protocol::RunState::Running,
                heartbeat_counter: 1,
                queued_commands: 0,
            },
        );
        s.handle_timeout(ms(520));
        let c = sent(&mut s);
        assert!(c.contains(&Command::Send(HostMsg::Stop)), "{c:?}");
        s.handle_unit_msg(ms(530), &ack(CommandKind::Stop));
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::Configure(_))]
        ));
        s.handle_unit_msg(ms(540), &ack(CommandKind::Configure));
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::SetLinesNow { .. })]
        ));
        s.handle_unit_msg(ms(1000), &edge(5_000_000, 6));
        let c = sent(&mut s);
        assert_eq!(
            c,
            vec![Command::Send(HostMsg::Start {
                start: StartTime::At(UnitMicros(5_000_000 + 6 * 333_333))
            })]
        );
        assert!(s.started());
        s
    }

    #[test]
    fn a_unit_that_vents_itself_is_restarted_on_the_same_link_then_given_up() {
        let mut s = running();
        let vent = UnitMsg::Fault {
            t_unit_us: UnitMicros(6_000_000),
            code: firmware_protocol::FaultCode::WatchdogVent,
            detail: 0,
        };
        // Each vent stamped after the warm-up edge the sequence restarted from.
        let vent_at = |round: u32| UnitMsg::Fault {
            t_unit_us: UnitMicros(6_000_000 + 10_000_000 * u64::from(round - 1)),
            code: firmware_protocol::FaultCode::WatchdogVent,
            detail: 0,
        };
        let mut t = 1100;
        for round in 1..=MAX_SELF_VENTS {
            if round > 1 {
                // The previous round's vent, read again late: stamped before the restart.
                s.handle_unit_msg(ms(t), &vent);
                let old_status = UnitMsg::Status {
                    t_unit_us: UnitMicros(6_500_000),
                    state: firmware_protocol::RunState::Vented,
                    heartbeat_counter: 1,
                    queued_commands: 0,
                };
                s.handle_unit_msg(ms(t), &old_status);
                assert!(
                    sent(&mut s).is_empty(),
                    "round {round}: stale vents ignored"
                );
            }
            s.handle_unit_msg(ms(t), &vent_at(round));
            let c = sent(&mut s);
            assert!(
                matches!(c[..], [Command::Send(HostMsg::Hello { .. })]),
                "round {round}: restarted in place, no Disconnect: {c:?}"
            );
            let ev: Vec<SeqEvent> = std::iter::from_fn(|| s.poll_event()).collect();
            assert!(
                ev.iter()
                    .any(|e| matches!(e, SeqEvent::LinkLost(r) if r.contains("vented its lines"))),
                "{ev:?}"
            );
            // The restart: Hello → Configure → warm-up edge → Start.
            s.handle_unit_msg(ms(t + 10), &hello_reply());
            assert!(matches!(
                sent(&mut s)[..],
                [Command::Send(HostMsg::Configure(_))]
            ));
            s.handle_unit_msg(ms(t + 20), &ack(CommandKind::Configure));
            assert!(matches!(
                sent(&mut s)[..],
                [Command::Send(HostMsg::SetLinesNow { .. })]
            ));
            s.handle_unit_msg(
                ms(t + 30),
                &edge(7_000_000 + 10_000_000 * u64::from(round - 1), 6),
            );
            let c = sent(&mut s);
            assert!(
                matches!(c[..], [Command::Send(HostMsg::Start { .. })]),
                "{c:?}"
            );
            t += 200;
        }
        s.handle_unit_msg(ms(t), &vent_at(MAX_SELF_VENTS + 1));
        let c = sent(&mut s);
        assert!(c.contains(&Command::Send(HostMsg::Stop)), "given up: {c:?}");
        s.handle_timeout(ms(t + 5_000));
        assert!(
            matches!(s.outcome(), Some(SessionEnd::LinkLost(r)) if r.contains("times in this run")),
            "{:?}",
            s.outcome()
        );
    }

    #[test]
    fn an_over_pressure_vent_restarts_and_other_faults_do_not() {
        let fault = |code| UnitMsg::Fault {
            t_unit_us: UnitMicros(6_000_000),
            code,
            detail: 1,
        };
        let mut s = running();
        for code in [
            firmware_protocol::FaultCode::ScheduleMissed,
            firmware_protocol::FaultCode::AdcOverrun,
            firmware_protocol::FaultCode::FrameError,
        ] {
            s.handle_unit_msg(ms(1100), &fault(code));
            assert!(sent(&mut s).is_empty(), "{code:?} vents nothing");
            let ev: Vec<SeqEvent> = std::iter::from_fn(|| s.poll_event()).collect();
            assert!(
                !ev.iter().any(|e| matches!(e, SeqEvent::LinkLost(_))),
                "{code:?}: {ev:?}"
            );
        }
        s.handle_unit_msg(ms(1200), &fault(firmware_protocol::FaultCode::OverPressure));
        let c = sent(&mut s);
        assert!(
            matches!(c[..], [Command::Send(HostMsg::Hello { .. })]),
            "restarted: {c:?}"
        );
        let ev: Vec<SeqEvent> = std::iter::from_fn(|| s.poll_event()).collect();
        assert!(
            ev.iter()
                .any(|e| matches!(e, SeqEvent::LinkLost(r) if r.contains("OverPressure"))),
            "{ev:?}"
        );
    }

    #[test]
    fn the_whole_sequence_on_a_hand_stepped_clock() {
        let mut s = running();
        assert_eq!(s.origin_us(), Some(5_000_000));
        assert_eq!(s.run_deadline(), Some(ms(11_000)));
        // Heartbeats every 100 ms, answered: the watchdog stays quiet.
        let mut beats = 0;
        let mut t = 1000;
        while t < 11_000 {
            t += 50;
            s.handle_unit_msg(ms(t), &ack(CommandKind::Heartbeat));
            s.handle_timeout(ms(t));
            beats += sent(&mut s)
                .iter()
                .filter(|c| matches!(c, Command::Send(HostMsg::Heartbeat { .. })))
                .count();
        }
        assert!((95..=101).contains(&beats), "{beats} heartbeats in 10 s");
        // At the deadline: Stop, Vent, then the drain, then Completed.
        s.handle_timeout(ms(11_000));
        assert_eq!(s.outcome(), None);
        s.handle_timeout(ms(11_300));
        assert_eq!(s.outcome(), Some(&SessionEnd::Completed));
        let events: Vec<_> = std::iter::from_fn(|| s.poll_event()).collect();
        let phases: Vec<Phase> = events
            .iter()
            .filter_map(|e| match e {
                SeqEvent::Phase(p) => Some(*p),
                _ => None,
            })
            .collect();
        assert_eq!(
            phases,
            vec![
                Phase::Connecting,
                Phase::ZeroReading,
                Phase::WarmUp,
                Phase::Running,
                Phase::Stopping,
                Phase::Done
            ]
        );
    }

    #[test]
    fn a_silent_unit_is_a_lost_link_and_is_reopened_with_back_off() {
        let mut s = running();
        sent(&mut s);
        // Nothing arrives: the watchdog fires after its bound (1 s here).
        s.handle_timeout(ms(1900));
        assert!(!sent(&mut s).contains(&Command::Disconnect));
        let due = s.poll_timeout().unwrap();
        assert!(due <= ms(2000), "{due:?}");
        s.handle_timeout(ms(2000));
        let c = sent(&mut s);
        assert_eq!(c.last(), Some(&Command::Disconnect), "{c:?}");
        let ev: Vec<_> = std::iter::from_fn(|| s.poll_event()).collect();
        assert!(ev
            .iter()
            .any(|e| matches!(e, SeqEvent::LinkLost(r) if r.contains("no frame"))));
        // Back-off: 0.1 s, then 0.2 s, 0.4 s between failed opens.
        let mut opens = vec![];
        for _ in 0..4 {
            let now = s.poll_timeout().unwrap();
            s.handle_timeout(now);
            if sent(&mut s) == vec![Command::Connect] {
                opens.push(now);
                s.handle_connect_failed(now, "no such port");
            }
        }
        assert_eq!(opens, vec![ms(2100), ms(2300), ms(2700), ms(3500)]);
        // It comes back: Hello, Configure (no zero reading), LinkRestored, warm-up, Start.
        let now = s.poll_timeout().unwrap();
        s.handle_timeout(now);
        assert_eq!(sent(&mut s), vec![Command::Connect]);
        s.handle_connected(now);
        s.handle_unit_msg(now, &hello_reply());
        assert!(matches!(
            sent(&mut s)[..],
            [
                Command::Send(HostMsg::Hello { .. }),
                Command::Send(HostMsg::Configure(_))
            ]
        ));
        s.handle_unit_msg(now, &ack(CommandKind::Configure));
        let ev: Vec<_> = std::iter::from_fn(|| s.poll_event()).collect();
        assert!(ev
            .iter()
            .any(|e| matches!(e, SeqEvent::LinkRestored { attempts: 5, .. })));
        s.handle_unit_msg(now, &edge(9_000_000, 6));
        assert!(matches!(
            sent(&mut s)[..],
            [_, Command::Send(HostMsg::Start { .. })]
        ));
        // The run's end is unchanged by the gap.
        assert_eq!(s.run_deadline(), Some(ms(11_000)));
    }

    /// The host's watchdog gave up on a link the unit kept (a starved host): at the
    /// restart the unit still runs and answers Busy. It is stopped and configured again,
    /// once; a second Busy is a refusal.
    #[test]
    fn a_unit_still_running_at_the_restart_is_stopped_then_configured() {
        let nack_busy = UnitMsg::Nack {
            command: CommandKind::Configure,
            reason: NackReason::Busy,
        };
        let reopened = |s: &mut Sequencer| {
            sent(s);
            s.handle_timeout(ms(2000));
            assert_eq!(sent(s).last(), Some(&Command::Disconnect));
            let now = s.poll_timeout().unwrap();
            s.handle_timeout(now);
            assert_eq!(sent(s), vec![Command::Connect]);
            s.handle_connected(now);
            s.handle_unit_msg(now, &hello_reply());
            assert!(matches!(
                sent(s)[..],
                [
                    Command::Send(HostMsg::Hello { .. }),
                    Command::Send(HostMsg::Configure(_))
                ]
            ));
            now
        };
        let mut s = running();
        let now = reopened(&mut s);
        s.handle_unit_msg(now, &nack_busy);
        assert_eq!(sent(&mut s), vec![Command::Send(HostMsg::Stop)]);
        let ev: Vec<_> = std::iter::from_fn(|| s.poll_event()).collect();
        assert!(
            ev.iter().any(
                |e| matches!(e, SeqEvent::Log(LogLevel::Warning, t) if t.contains("still runs"))
            ),
            "{ev:?}"
        );
        s.handle_unit_msg(now, &ack(CommandKind::Stop));
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::Configure(_))]
        ));
        s.handle_unit_msg(now, &ack(CommandKind::Configure));
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::SetLinesNow { .. })]
        ));
        s.handle_unit_msg(now, &edge(9_000_000, 6));
        assert!(matches!(
            sent(&mut s)[..],
            [Command::Send(HostMsg::Start { .. })]
        ));
        assert!(s.outcome().is_none());

        // A unit that stays Busy after the Stop is refused (Stop and Vent, then the end).
        let mut s = running();
        let now = reopened(&mut s);
        s.handle_unit_msg(now, &nack_busy);
        s.handle_unit_msg(now, &ack(CommandKind::Stop));
        sent(&mut s);
        s.handle_unit_msg(now, &nack_busy);
        let c = sent(&mut s);
        assert!(c.contains(&Command::Send(HostMsg::Vent)), "{c:?}");
        s.handle_timeout(now + ms(5_000));
        assert!(
            matches!(s.outcome(), Some(SessionEnd::UnitRefused(_))),
            "{:?}",
            s.outcome()
        );
    }

    #[test]
    fn a_link_that_stays_away_ends_the_run_at_the_give_up_time() {
        let mut c = cfg();
        c.reconnect.give_up_after = Duration::from_secs(2);
        c.duration = None;
        let mut s = Sequencer::new(c);
        s.start(ms(0));
        s.handle_connected(ms(0));
        s.handle_unit_msg(ms(1), &hello_reply());
        s.handle_unit_msg(ms(2), &ack(CommandKind::Configure));
        s.handle_timeout(ms(502));
        s.handle_unit_msg(ms(503), &ack(CommandKind::Stop));
        s.handle_unit_msg(ms(504), &ack(CommandKind::Configure));
        s.handle_unit_msg(ms(505), &edge(1, 6));
        s.handle_link_lost(ms(600), "hung up");
        let mut guard = 0;
        while s.outcome().is_none() && guard < 100 {
            guard += 1;
            let now = s.poll_timeout().unwrap();
            s.handle_timeout(now);
            for c in sent(&mut s) {
                if c == Command::Connect {
                    s.handle_connect_failed(now, "gone");
                }
            }
        }
        match s.outcome() {
            Some(SessionEnd::LinkLost(r)) => assert!(r.contains("not back within 2 s"), "{r}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_refused_configuration_is_typed_and_leaves_the_lines_vented() {
        let mut s = Sequencer::new(cfg());
        s.start(ms(0));
        s.handle_connected(ms(0));
        s.handle_unit_msg(ms(1), &hello_reply());
        sent(&mut s);
        s.handle_unit_msg(
            ms(2),
            &UnitMsg::Nack {
                command: CommandKind::Configure,
                reason: NackReason::InvalidConfig,
            },
        );
        let c = sent(&mut s);
        assert_eq!(
            c,
            vec![Command::Send(HostMsg::Stop), Command::Send(HostMsg::Vent)]
        );
        s.handle_timeout(ms(302));
        assert_eq!(
            s.outcome(),
            Some(&SessionEnd::UnitRefused(Refusal::Nack {
                what: "the zero-reading configuration",
                reason: NackReason::InvalidConfig
            }))
        );
    }

    #[test]
    fn cancel_during_the_zero_reading_stops_and_vents() {
        let mut s = Sequencer::new(cfg());
        s.start(ms(0));
        s.handle_connected(ms(0));
        s.handle_unit_msg(ms(1), &hello_reply());
        s.handle_unit_msg(ms(2), &ack(CommandKind::Configure));
        sent(&mut s);
        s.cancel(ms(200));
        assert_eq!(
            sent(&mut s),
            vec![Command::Send(HostMsg::Stop), Command::Send(HostMsg::Vent)]
        );
        s.handle_timeout(ms(500));
        assert_eq!(s.outcome(), Some(&SessionEnd::Cancelled));
    }

    #[test]
    fn no_answer_to_hello_is_a_typed_refusal() {
        let mut s = Sequencer::new(cfg());
        s.start(ms(0));
        s.handle_connected(ms(0));
        assert_eq!(s.poll_timeout(), Some(ms(100)), "first heartbeat");
        let mut now = ms(0);
        while s.outcome().is_none() {
            now = s.poll_timeout().unwrap();
            s.handle_timeout(now);
        }
        assert_eq!(now, ms(3300), "3 s reply timeout + drain");
        assert!(matches!(
            s.outcome(),
            Some(SessionEnd::UnitRefused(Refusal::NoAnswer {
                what: "Hello",
                ..
            }))
        ));
    }
}

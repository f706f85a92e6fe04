//! One typed event stream for a run.
//!
//! Everything a run produces — the host core's samples, derived signals and model output,
//! step events, unit status and faults, balance readings, link statistics and gaps, log
//! lines, phase changes and the summary — is a [`RunEvent`], emitted into an
//! [`EventSink`]. The live run's sink is an [`EventBus`]: it puts every event on the run's
//! one time base and hands it to each [`Subscriber`] (the recorder, the terminal status
//! line, tests, a live view). `replay` feeds a recording's inputs back through the same
//! core into a bus of its own, so it re-emits the same stream.
//!
//! Time base: an event's time is given as an [`At`]: run time (s since the origin, the
//! unit time of the warm-up edge), unit time (µs on the unit's clock) or host time (s on
//! the session's clock since it started). Until the origin is known (the zero reading,
//! Hello, the first status replies), the bus holds events back; once the core reports the
//! origin, it maps them (negative run times before the origin) and delivers them. The
//! wall-clock start of the run is then fixed: `start_unix_ns` = the wall clock at the
//! origin, and every event's log time = `start_unix_ns` + its run time.
//!
//! Subscribers are called synchronously and must not block: a subscriber that needs a
//! queue (an async task) uses a bounded one and counts what it drops
//! ([`ChannelSubscriber`]), so a slow subscriber never stalls acquisition.

use crate::{
    topics::{
        BalanceReading, CycleQav, DeltaP, FoxgloveLog, LinePressures, LinkGap, LinkStats, ModelQ,
        PlanResult, PlanSegment, QMeasured, RawBatch, RunSummary, SetpointState, SignalVolts,
        Topic, TopicMessage, UnitFault, UnitStatus, UnitStep,
    },
    Nanos,
};

use std::sync::Arc;

/// When an event happened, on one of the run's clocks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum At {
    /// Run time, s since the origin.
    Run(f64),
    /// Unit time, µs on the unit's clock (mapped with the origin's unit time).
    Unit(u64),
    /// Host time, s on the session's clock since it started (mapped with the host time
    /// at which the origin was seen).
    Host(f64),
}

impl LogLine {
    /// The line as `foxglove.Log`, stamped `log_time` (its wall-clock time).
    pub fn to_foxglove(&self, log_time: Nanos) -> crate::topics::FoxgloveLog {
        crate::topics::FoxgloveLog {
            timestamp: crate::topics::FoxgloveTime::from_unix_ns(log_time.0),
            level: self.level as u8,
            message: self.message.clone(),
            name: self.name.clone(),
            file: String::new(),
            line: 0,
        }
    }
}

/// Severity of a log line (the `foxglove.Log` levels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum LogLevel {
    /// Diagnostics.
    Debug = 1,
    /// What the run is doing.
    Info = 2,
    /// Something the user should know; the run goes on.
    Warning = 3,
    /// The run cannot go on as asked.
    Error = 4,
}

impl LogLevel {
    /// From a `foxglove.Log` level (5 fatal reads as error, 0 unknown as info).
    pub const fn from_foxglove(level: u8) -> Self {
        match level {
            1 => LogLevel::Debug,
            3 => LogLevel::Warning,
            4 | 5 => LogLevel::Error,
            _ => LogLevel::Info,
        }
    }
}

/// One line the run prints (recorded on `/log`).
#[derive(Debug, Clone, PartialEq)]
pub struct LogLine {
    /// Run time, s.
    pub t_s: f64,
    /// Severity.
    pub level: LogLevel,
    /// The text.
    pub message: String,
    /// Who said it (`pumpbench.session`, `pumpbench.core`, `pumpbench.balance`, …).
    pub name: String,
}

/// What the run is doing (for the status line and a live view; not recorded as a topic:
/// each change is also a `/log` line).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Opening the link, Hello.
    Connecting,
    /// Lines vented, sensors sampled for their offsets.
    ZeroReading,
    /// Configure, warm-up edge, the warm-up period.
    WarmUp,
    /// The sequence runs.
    Running,
    /// The link is down; reopening it.
    Reconnecting,
    /// Stop, Vent, drain.
    Stopping,
    /// Over.
    Done,
}

impl Phase {
    /// A short name for the status line.
    pub const fn label(self) -> &'static str {
        match self {
            Phase::Connecting => "connecting",
            Phase::ZeroReading => "zero reading",
            Phase::WarmUp => "warm-up",
            Phase::Running => "running",
            Phase::Reconnecting => "reconnecting",
            Phase::Stopping => "stopping",
            Phase::Done => "done",
        }
    }
}

/// A phase change.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseChange {
    /// Run time, s.
    pub t_s: f64,
    /// The new phase.
    pub phase: Phase,
}

/// A snapshot of the run for a status line or a live view, every stats period (not
/// recorded: its figures are in the other topics and the summary).
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// Run time, s.
    pub t_s: f64,
    /// What the run is doing.
    pub phase: Phase,
    /// The run's planned duration, s (None: until stopped).
    pub duration_s: Option<f64>,
    /// The link is open.
    pub link_open: bool,
    /// The core's summary so far.
    pub summary: crate::core::Summary,
}

/// Everything a run produces. Every variant but [`RunEvent::Phase`] is recorded on the
/// topic [`RunEvent::topic`] names.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum RunEvent {
    /// `/unit/raw_batch`.
    RawBatch(RawBatch),
    /// `/signal/volts`.
    Volts(SignalVolts),
    /// `/signal/delta_p`.
    DeltaP(DeltaP),
    /// `/signal/q_measured`.
    QMeasured(QMeasured),
    /// `/model/q`.
    ModelQ(ModelQ),
    /// `/lines/pressure`.
    Lines(LinePressures),
    /// `/unit/step`.
    Step(UnitStep),
    /// `/balance/reading`.
    Balance(BalanceReading),
    /// `/unit/status`.
    Status(UnitStatus),
    /// `/unit/fault`.
    Fault(UnitFault),
    /// `/link/stats`.
    LinkStats(LinkStats),
    /// `/link/gap`.
    LinkGap(LinkGap),
    /// `/log`.
    Log(LogLine),
    /// `/run/summary`.
    Summary(RunSummary),
    /// `/cycle/qav`.
    CycleQav(CycleQav),
    /// `/plan/segment`.
    PlanSegment(PlanSegment),
    /// `/plan/result`.
    PlanResult(PlanResult),
    /// `/setpoint`.
    Setpoint(SetpointState),
    /// A phase change (not recorded).
    Phase(PhaseChange),
    /// A progress snapshot (not recorded).
    Progress(Box<Progress>),
}

/// `$body` for the message `$m` inside any variant (every message has a `t_s`).
macro_rules! each_variant {
    ($ev:expr, $m:ident => $body:expr) => {
        match $ev {
            RunEvent::RawBatch($m) => $body,
            RunEvent::Volts($m) => $body,
            RunEvent::DeltaP($m) => $body,
            RunEvent::QMeasured($m) => $body,
            RunEvent::ModelQ($m) => $body,
            RunEvent::Lines($m) => $body,
            RunEvent::Step($m) => $body,
            RunEvent::Balance($m) => $body,
            RunEvent::Status($m) => $body,
            RunEvent::Fault($m) => $body,
            RunEvent::LinkStats($m) => $body,
            RunEvent::LinkGap($m) => $body,
            RunEvent::Log($m) => $body,
            RunEvent::Summary($m) => $body,
            RunEvent::CycleQav($m) => $body,
            RunEvent::PlanSegment($m) => $body,
            RunEvent::PlanResult($m) => $body,
            RunEvent::Setpoint($m) => $body,
            RunEvent::Phase($m) => $body,
            RunEvent::Progress($m) => $body,
        }
    };
}

/// `$body` for the message `$m` of a recorded variant, `$log` for a log line `$l`, `$none`
/// for the events that are not recorded: the one list of which events are recorded (their
/// topics follow from their message types).
macro_rules! recorded {
    ($ev:expr, $m:ident => $body:expr, $l:ident => $log:expr, none => $none:expr) => {
        match $ev {
            RunEvent::RawBatch($m) => $body,
            RunEvent::Volts($m) => $body,
            RunEvent::DeltaP($m) => $body,
            RunEvent::QMeasured($m) => $body,
            RunEvent::ModelQ($m) => $body,
            RunEvent::Lines($m) => $body,
            RunEvent::Step($m) => $body,
            RunEvent::Balance($m) => $body,
            RunEvent::Status($m) => $body,
            RunEvent::Fault($m) => $body,
            RunEvent::LinkStats($m) => $body,
            RunEvent::LinkGap($m) => $body,
            RunEvent::Summary($m) => $body,
            RunEvent::CycleQav($m) => $body,
            RunEvent::PlanSegment($m) => $body,
            RunEvent::PlanResult($m) => $body,
            RunEvent::Setpoint($m) => $body,
            RunEvent::Log($l) => $log,
            RunEvent::Phase(_) | RunEvent::Progress(_) => $none,
        }
    };
}

impl RunEvent {
    /// The topic this event is recorded on (`None`: not recorded): its message type's
    /// [`TopicMessage::TOPIC`].
    pub fn topic(&self) -> Option<Topic> {
        fn of<M: TopicMessage>(_: &M) -> Topic {
            M::TOPIC
        }
        recorded!(self, m => Some(of(m)), _l => Some(FoxgloveLog::TOPIC), none => None)
    }

    /// The topic and the JSON payload the recording holds for this event at `log_time`
    /// (`None`: not recorded). A `/log` line becomes a `foxglove.Log` stamped `log_time`.
    pub fn encode_json(&self, log_time: Nanos) -> Option<(Topic, Vec<u8>)> {
        fn enc<M: TopicMessage>(m: &M) -> Option<(Topic, Vec<u8>)> {
            serde_json::to_vec(m).ok().map(|p| (M::TOPIC, p))
        }
        recorded!(self, m => enc(m), l => enc(&l.to_foxglove(log_time)), none => None)
    }

    /// The event's run time, s.
    pub fn t_s(&self) -> f64 {
        each_variant!(self, m => m.t_s)
    }

    /// Sets the event's run time, s.
    pub fn set_t_s(&mut self, t_s: f64) {
        each_variant!(self, m => m.t_s = t_s)
    }
}

/// Where the core and the sequencer put their events.
pub trait EventSink {
    /// One event; `at` says on which clock `ev`'s time is (its `t_s` field is set from it).
    fn emit(&mut self, at: At, ev: RunEvent);
    /// The core found the run's origin: the unit time of the warm-up edge, µs.
    fn origin(&mut self, _unit_us: u64) {}
}

/// Drops every event (fits that only need the core's summary).
#[derive(Debug, Default)]
pub struct Discard;

impl EventSink for Discard {
    fn emit(&mut self, _at: At, _ev: RunEvent) {}
}

/// The run's start: fixed once the origin is known.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunStart {
    /// Wall clock at the origin (run time 0), Unix ns.
    pub unix_ns: u64,
}

impl RunStart {
    /// The log time of run time `t_s` (clamped at the epoch).
    pub fn log_time(self, t_s: f64) -> Nanos {
        // Whole ns in integers: an f64 of Unix ns only resolves 256 ns.
        let offset = if t_s.is_finite() {
            (t_s * 1e9).round() as i128
        } else {
            0
        };
        let ns = (i128::from(self.unix_ns) + offset).clamp(0, i128::from(u64::MAX));
        Nanos(ns as u64)
    }
}

/// Receives the bus's events, synchronously; must not block.
pub trait Subscriber: Send {
    /// The origin is known: the run's start on the wall clock (called once, before the
    /// first event).
    fn on_start(&mut self, _start: RunStart) {}
    /// One event, with its log time (start + run time).
    fn on_event(&mut self, log_time: Nanos, ev: &RunEvent);
    /// The run is over (called once, after the last event).
    fn on_finish(&mut self) {}
    /// An event this subscriber hands back to the bus (a note from a live view), asked
    /// after each delivery; the bus gives it the time of the event just delivered and
    /// delivers it to every subscriber.
    fn poll_injected(&mut self) -> Option<RunEvent> {
        None
    }
    /// Whether this subscriber takes the events before the origin as they happen (a
    /// terminal status line: the zero reading may last a minute), with provisional times
    /// (run time counted from the session's start, log time from the wall clock now),
    /// instead of held and timed at the origin. Such a subscriber is not given them again.
    fn early(&self) -> bool {
        false
    }
}

/// Events held back until the origin is known (bounded: the zero reading at the highest
/// rate, plus margin). Past it the oldest raw batches are dropped and counted.
const MAX_PENDING: usize = 200_000;

/// The live run's sink: the time base and the subscribers.
pub struct EventBus {
    /// Host time now, s since the session started (set by the shell before each input).
    host_now_s: f64,
    /// Wall clock at host time 0, Unix ns.
    wall_at_host0_ns: u64,
    /// A start given by the user (`--start-time`), Unix ns: the wall clock at the origin.
    fixed_start_ns: Option<u64>,
    /// (unit time µs, host time s) of the origin.
    origin: Option<(u64, f64)>,
    /// The latest unit time seen, with the host time it was seen at (a fallback origin
    /// when the run never reached one).
    last_unit: Option<(u64, f64)>,
    start: Option<RunStart>,
    pending: Vec<(At, RunEvent)>,
    pending_dropped: u64,
    subscribers: Vec<Box<dyn Subscriber>>,
    finished: bool,
}

impl std::fmt::Debug for EventBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EventBus")
            .field("origin", &self.origin)
            .field("start", &self.start)
            .field("pending", &self.pending.len())
            .field("subscribers", &self.subscribers.len())
            .finish()
    }
}

impl EventBus {
    /// A bus whose host time 0 is at wall-clock `wall_at_host0_ns` (Unix ns); with
    /// `fixed_start_ns`, the run's start is that instead (the virtual clock's
    /// `--start-time`).
    pub fn new(wall_at_host0_ns: u64, fixed_start_ns: Option<u64>) -> Self {
        EventBus {
            host_now_s: 0.0,
            wall_at_host0_ns,
            fixed_start_ns,
            origin: None,
            last_unit: None,
            start: None,
            pending: Vec::new(),
            pending_dropped: 0,
            subscribers: Vec::new(),
            finished: false,
        }
    }

    /// Adds a subscriber.
    pub fn subscribe(&mut self, s: Box<dyn Subscriber>) {
        self.subscribers.push(s);
    }

    /// Sets the host time, s since the session started.
    pub fn set_host_now(&mut self, host_s: f64) {
        self.host_now_s = host_s;
    }

    /// Host time now, s.
    pub fn host_now_s(&self) -> f64 {
        self.host_now_s
    }

    /// Notes a unit time seen now (the fallback origin of a run that never started).
    pub fn observe_unit(&mut self, unit_us: u64) {
        self.last_unit = Some((unit_us, self.host_now_s));
    }

    /// The run's start, once known.
    pub fn start(&self) -> Option<RunStart> {
        self.start
    }

    /// Run time of host time `host_s` (before the origin: relative to now).
    pub fn run_time_of_host(&self, host_s: f64) -> f64 {
        match self.origin {
            Some((_, h0)) => host_s - h0,
            None => host_s - self.host_now_s,
        }
    }

    /// Events that could not be held until the origin (counted, never silent).
    pub fn pending_dropped(&self) -> u64 {
        self.pending_dropped
    }

    /// Emits a log line at host time now.
    pub fn log(&mut self, level: LogLevel, name: &'static str, message: impl Into<String>) {
        let message = message.into();
        match level {
            LogLevel::Debug => tracing::debug!(target: "pumpbench", "{message}"),
            LogLevel::Info => tracing::info!(target: "pumpbench", "{message}"),
            LogLevel::Warning => tracing::warn!(target: "pumpbench", "{message}"),
            LogLevel::Error => tracing::error!(target: "pumpbench", "{message}"),
        }
        let now = self.host_now_s;
        self.emit(
            At::Host(now),
            RunEvent::Log(LogLine {
                t_s: f64::NAN,
                level,
                message,
                name: name.to_string(),
            }),
        );
    }

    /// A phase change at host time now.
    pub fn phase(&mut self, phase: Phase) {
        let now = self.host_now_s;
        self.emit(
            At::Host(now),
            RunEvent::Phase(PhaseChange {
                t_s: f64::NAN,
                phase,
            }),
        );
    }

    fn resolve(&self, at: At) -> f64 {
        let (ou, oh) = self.origin.unwrap_or((0, 0.0));
        match at {
            At::Run(t) => t,
            At::Unit(us) => (us as f64 - ou as f64) * 1e-6,
            At::Host(h) => h - oh,
        }
    }

    fn set_start(&mut self, unit_us: u64, host_s: f64) {
        self.origin = Some((unit_us, host_s));
        let unix_ns = self.fixed_start_ns.unwrap_or_else(|| {
            RunStart {
                unix_ns: self.wall_at_host0_ns,
            }
            .log_time(host_s)
            .0
        });
        let start = RunStart { unix_ns };
        self.start = Some(start);
        for s in &mut self.subscribers {
            s.on_start(start);
        }
        for (at, mut ev) in std::mem::take(&mut self.pending) {
            let t = self.resolve(at);
            ev.set_t_s(t);
            self.deliver_to(start, &ev, |s| !s.early());
        }
    }

    fn deliver(&mut self, start: RunStart, ev: &RunEvent) {
        self.deliver_to(start, ev, |_| true);
    }

    /// Delivers `ev` to the subscribers `to` selects (and what they inject, to all of
    /// those).
    fn deliver_to(&mut self, start: RunStart, ev: &RunEvent, to: fn(&dyn Subscriber) -> bool) {
        let log_time = start.log_time(ev.t_s());
        for s in self.subscribers.iter_mut().filter(|s| to(s.as_ref())) {
            s.on_event(log_time, ev);
        }
        let injected: Vec<RunEvent> = self
            .subscribers
            .iter_mut()
            .filter(|s| to(s.as_ref()))
            .filter_map(|s| s.poll_injected())
            .collect();
        for mut e in injected {
            e.set_t_s(ev.t_s());
            for s in self.subscribers.iter_mut().filter(|s| to(s.as_ref())) {
                s.on_event(log_time, &e);
            }
        }
    }

    /// Ends the stream: a run that never found its origin takes the latest unit time seen
    /// (or now) as its origin, so that what it recorded is still delivered.
    pub fn finish(&mut self) {
        if self.finished {
            return;
        }
        if self.start.is_none() {
            let (u, h) = self.last_unit.unwrap_or((0, self.host_now_s));
            self.set_start(u, h);
        }
        self.finished = true;
        for s in &mut self.subscribers {
            s.on_finish();
        }
    }
}

impl EventSink for EventBus {
    fn emit(&mut self, at: At, mut ev: RunEvent) {
        match self.start {
            Some(start) => {
                let t = self.resolve(at);
                ev.set_t_s(t);
                self.deliver(start, &ev);
            }
            None => {
                if self.subscribers.iter().any(|s| s.early()) {
                    // Provisional times: run time from the session's start, log time the
                    // wall clock now (the start that puts t_s at host time now).
                    let mut early = ev.clone();
                    early.set_t_s(self.resolve(at));
                    let now = RunStart {
                        unix_ns: self.wall_at_host0_ns,
                    }
                    .log_time(self.host_now_s)
                    .0;
                    let start = RunStart {
                        unix_ns: now.saturating_sub((early.t_s().max(0.0) * 1e9) as u64),
                    };
                    self.deliver_to(start, &early, |s| s.early());
                }
                if self.pending.len() >= MAX_PENDING {
                    if let Some(i) = self
                        .pending
                        .iter()
                        .position(|(_, e)| matches!(e, RunEvent::RawBatch(_)))
                    {
                        self.pending.remove(i);
                    }
                    self.pending_dropped += 1;
                }
                self.pending.push((at, ev));
            }
        }
    }

    fn origin(&mut self, unit_us: u64) {
        if self.start.is_none() {
            let now = self.host_now_s;
            self.set_start(unit_us, now);
        }
    }
}

/// Every event but the full-rate raw batches (a status line or a view).
pub fn not_raw(ev: &RunEvent) -> bool {
    !matches!(ev, RunEvent::RawBatch(_))
}

/// Collects every event in memory (tests, `run --plot`).
#[derive(Debug, Clone, Default)]
pub struct Collected(pub Arc<std::sync::Mutex<Vec<(Nanos, RunEvent)>>>);

impl Collected {
    /// The events so far.
    pub fn take(&self) -> Vec<(Nanos, RunEvent)> {
        std::mem::take(&mut *self.0.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

/// A subscriber that keeps the events `filter` passes in a [`Collected`].
pub struct Collector {
    into: Collected,
    filter: fn(&RunEvent) -> bool,
    /// Keep at least the latest this many events, at most twice as many (None: all).
    keep_latest: Option<usize>,
}

impl Collector {
    /// A collector into `into`, keeping every event (tests: a run of bounded length).
    pub fn new(into: Collected, filter: fn(&RunEvent) -> bool) -> Self {
        Collector {
            into,
            filter,
            keep_latest: None,
        }
    }

    /// A collector that keeps only the latest events, in bounded memory whatever the run's
    /// length: at least `keep` and at most 2 × `keep` (the oldest half is dropped at once,
    /// so each event is moved at most once).
    pub fn latest(into: Collected, filter: fn(&RunEvent) -> bool, keep: usize) -> Self {
        Collector {
            into,
            filter,
            keep_latest: Some(keep.max(1)),
        }
    }
}

impl Subscriber for Collector {
    fn on_event(&mut self, log_time: Nanos, ev: &RunEvent) {
        if (self.filter)(ev) {
            let mut v = self.into.0.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(keep) = self.keep_latest {
                if v.len() >= 2 * keep {
                    let cut = v.len() - keep;
                    v.drain(..cut);
                }
            }
            v.push((log_time, ev.clone()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log_at(bus: &mut EventBus, host_s: f64, text: &str) {
        bus.set_host_now(host_s);
        bus.log(LogLevel::Info, "test", text);
    }

    /// A subscriber that wants the events before the origin as they happen.
    struct Early(Collected);

    impl Subscriber for Early {
        fn early(&self) -> bool {
            true
        }
        fn on_event(&mut self, log_time: Nanos, ev: &RunEvent) {
            self.0 .0.lock().unwrap().push((log_time, ev.clone()));
        }
    }

    #[test]
    fn an_early_subscriber_sees_the_events_before_the_origin_at_once_and_once() {
        let (early, held) = (Collected::default(), Collected::default());
        let wall0 = 1_700_000_000_000_000_000;
        let mut bus = EventBus::new(wall0, None);
        bus.subscribe(Box::new(Early(early.clone())));
        bus.subscribe(Box::new(Collector::new(held.clone(), |_| true)));
        log_at(&mut bus, 0.5, "zero reading");
        let now = early.take();
        assert_eq!(now.len(), 1, "delivered at once");
        assert_eq!(
            now[0].0,
            Nanos(wall0 + 500_000_000),
            "log time: the wall clock now"
        );
        assert!(held.take().is_empty(), "the others wait for the origin");
        bus.set_host_now(2.0);
        bus.origin(10_000_000);
        log_at(&mut bus, 3.0, "running");
        let later: Vec<String> = early
            .take()
            .into_iter()
            .filter_map(|(_, e)| match e {
                RunEvent::Log(l) => Some(l.message),
                _ => None,
            })
            .collect();
        assert_eq!(later, ["running"], "not given the held events again");
        let all = held.take();
        assert_eq!(all.len(), 2);
        assert!((all[0].1.t_s() + 1.5).abs() < 1e-9, "timed at the origin");
    }

    #[test]
    fn events_before_the_origin_get_negative_run_times_and_wall_clock_log_times() {
        let got = Collected::default();
        let mut bus = EventBus::new(1_700_000_000_000_000_000, None);
        bus.subscribe(Box::new(Collector::new(got.clone(), |_| true)));
        log_at(&mut bus, 0.25, "hello");
        bus.emit(
            At::Unit(9_500_000),
            RunEvent::LinkStats(LinkStats {
                t_s: f64::NAN,
                messages: 1,
                crc_errors: 0,
                decode_errors: 0,
                dropped: 0,
                framing_errors: 0,
                garbage_units: 0,
                rx_units: 0,
            }),
        );
        assert!(got.take().is_empty(), "held until the origin");
        bus.set_host_now(1.25);
        bus.origin(10_000_000);
        log_at(&mut bus, 2.25, "running");
        let ev = got.take();
        let t: Vec<f64> = ev.iter().map(|(_, e)| e.t_s()).collect();
        assert_eq!(t, vec![-1.0, -0.5, 1.0]);
        let start = bus.start().unwrap().unix_ns;
        assert_eq!(start, 1_700_000_001_250_000_000);
        for (log_time, e) in &ev {
            let dt = log_time.0 as f64 - start as f64 - e.t_s() * 1e9;
            assert!(dt.abs() < 1e3, "{dt} ns");
        }
    }

    #[test]
    fn a_fixed_start_is_the_wall_clock_at_the_origin() {
        let mut bus = EventBus::new(5, Some(1_000_000_000_000));
        bus.set_host_now(3.0);
        bus.origin(1);
        assert_eq!(
            bus.start(),
            Some(RunStart {
                unix_ns: 1_000_000_000_000
            })
        );
    }

    #[test]
    fn a_run_without_origin_still_delivers_at_finish() {
        let got = Collected::default();
        let mut bus = EventBus::new(0, Some(10_000_000_000));
        bus.subscribe(Box::new(Collector::new(got.clone(), |_| true)));
        bus.set_host_now(1.0);
        bus.observe_unit(4_000_000);
        log_at(&mut bus, 2.0, "refused");
        bus.finish();
        let ev = got.take();
        assert_eq!(ev.len(), 1);
        assert_eq!(ev[0].1.t_s(), 1.0);
    }

    /// Hands back one note, once.
    struct Noter(Option<&'static str>);

    impl Subscriber for Noter {
        fn on_event(&mut self, _log_time: Nanos, _ev: &RunEvent) {}
        fn poll_injected(&mut self) -> Option<RunEvent> {
            self.0.take().map(|m| {
                RunEvent::Log(LogLine {
                    t_s: f64::NAN,
                    level: LogLevel::Info,
                    message: m.into(),
                    name: "test".into(),
                })
            })
        }
    }

    #[test]
    fn an_injected_event_reaches_every_subscriber_at_the_current_time() {
        let got = Collected::default();
        let mut bus = EventBus::new(0, Some(0));
        bus.subscribe(Box::new(Collector::new(got.clone(), |_| true)));
        bus.subscribe(Box::new(Noter(Some("a note"))));
        bus.origin(0);
        log_at(&mut bus, 2.5, "first");
        log_at(&mut bus, 3.0, "second");
        let ev: Vec<(f64, String)> = got
            .take()
            .into_iter()
            .map(|(_, e)| match e {
                RunEvent::Log(l) => (l.t_s, l.message),
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(
            ev,
            vec![
                (2.5, "first".to_string()),
                (2.5, "a note".to_string()),
                (3.0, "second".to_string())
            ]
        );
    }
}

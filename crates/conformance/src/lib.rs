//! `pumpbench conformance`: drives a control unit through the behaviours of
//! firmware-protocol/README.md and reports one row per check.
//!
//! Above the runtime (it drives a unit over any of its links); it may not depend on the
//! host core's analysis or the CLI.
//!
//! ```text
//!  run_suite(tx, rx) ──► Driver ──HostMsg / raw bytes──► link ──► unit
//!                          ▲                                        │
//!                          └──── reader task ◄── UnitMsg ◄── link ◄─┘
//!                          checks: hello · every message in every state · config limits ·
//!                          schedule · bad frames · Start At timing · Stop · watchdog
//! ```
//!
//! The driver is generic over the link ([`MsgTx`] + [`RawTx`], [`MsgRx`]) and reads time
//! only through `tokio::time`, so the tests run it in-process against the simulated unit on
//! tokio's paused clock and the CLI runs it over a serial port or CAN in real time.
//!
//! Where the spec is silent the suite expects what the reference simulated unit
//! (`pumpbench sim-unit`, [`pumpbench_unit::SimUnit`]) does; [`SPEC_SILENT_RULES`] lists those
//! expectations.
#![warn(missing_docs)]

mod checks;

use std::{collections::HashSet, fmt, time::Duration};

use firmware_protocol::{CommandKind, HostMsg, NackReason, RunState, UnitMicros, UnitMsg};
use serde::Serialize;
use tokio::{
    io::AsyncWrite,
    sync::mpsc,
    time::{timeout_at, Instant},
};

use pumpbench_runtime::link::{HostTx, LinkError, LinkStats, MsgRx, MsgTx, StreamTx};

/// How long the suite waits for the answer to one message. The spec requires 20 ms; the
/// rest is room for the host and the link (a loaded CI machine, a USB adapter).
pub const ANSWER_TIMEOUT: Duration = Duration::from_millis(500);

/// Messages buffered between the link reader and the checks.
const INBOX_DEPTH: usize = 4096;

/// Expectations of the suite that the spec's text does not state; they follow the
/// reference simulated unit. One line each, for the report and the spec's authors.
pub const SPEC_SILENT_RULES: &[&str] = &[
    "Vent is accepted while Unconfigured and leads to Vented; Configure from there is accepted (Idle).",
    "Stop is acknowledged in every state; it changes the state only from Armed/Running (to Idle), so Stop while Vented stays Vented.",
    "ScheduleLines and SetLinesNow are accepted while Vented (once configured) and do not leave Vented.",
    "Start{Now} while Running with Start{Now} is acknowledged and changes nothing (idempotent resend); a Start with another start time while Armed/Running is Nack Busy.",
    "Start{At(t)} with t <= the unit's now is Nack ScheduleInPast, as for ScheduleLines.",
    "After Start{Now} is acknowledged the next Status says Running (Armed is accepted too).",
    "A unit with 5 channels has line-pressure sensors and one with 2 has none; capabilities: adc_bits 1..=16, max_sample_rate_hz >= 1, max_sequence_steps 1..=16, schedule_queue_len >= 1, has_serial / has_can true for the link in use.",
    "A Configure whose table has more than 16 steps does not decode on serial: no answer, Fault{FrameError}; more steps than max_sequence_steps (but <= 16) is Nack InvalidConfig.",
    "Channel mask bits at or above channel_count are Nack InvalidConfig.",
    "Dropped frames and unknown commands are reported (Fault{FrameError} / Fault{UnknownCommand}) at the latest when the next valid frame arrives (the suite waits up to 600 ms after its answer).",
    "A frame with a known tag but a malformed body, or trailing bytes, is a decode error (Fault{FrameError}, no answer, no effect); an unknown tag is one >= 8.",
    "Sample 0 of a run is taken at t0 (the first batch's t_first_us is within one sample period after t0); sample_period_us is within 1 % (at least 1 µs) of 1e6 / sample_rate_hz.",
    "Every batch but the last of a run holds channels × samples_per_batch counts; batches are contiguous (t_first of batch i+1 = t_first of batch i + its samples × sample_period_us).",
    "After Ack{Stop}: no sequence StepEvent and at most one (partial) SampleBatch; the state is Idle. The same after Fault{WatchdogVent} (state Vented).",
    "The watchdog fires no earlier than heartbeat_timeout_ms after the last host message and at most max(20 ms, 5 % of the timeout) later (unit clock: Fault.t_unit_us against the Status of the last Heartbeat).",
    "The watchdog vents the lines with a StepEvent (step_index 255, all Vented) before its Fault; the queue is empty afterwards (Status.queued_commands 0).",
    "A Configure accepted after a watchdog vent re-arms the watchdog.",
];

/// The outcome of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// The unit did what the spec requires.
    Pass,
    /// It did not.
    Fail,
    /// Not applicable on this link or in this unit's state (say why in `observed`).
    Skip,
}

impl fmt::Display for Verdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Verdict::Pass => "PASS",
            Verdict::Fail => "FAIL",
            Verdict::Skip => "SKIP",
        })
    }
}

/// One row of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// Stable identifier, `group.name` (e.g. `state.running.configure`).
    pub id: String,
    /// What was done.
    pub what: String,
    /// What the spec requires.
    pub expected: String,
    /// What the unit did.
    pub observed: String,
    /// The verdict.
    pub verdict: Verdict,
}

/// The whole run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// The link, as given (`serial:/dev/pts/3@921600`).
    pub link: String,
    /// Checks passed.
    pub passed: usize,
    /// Checks failed.
    pub failed: usize,
    /// Checks skipped.
    pub skipped: usize,
    /// Every check, in the order run.
    pub checks: Vec<Check>,
}

impl Report {
    fn new(link: String, checks: Vec<Check>) -> Self {
        let count = |v| checks.iter().filter(|c| c.verdict == v).count();
        Report {
            link,
            passed: count(Verdict::Pass),
            failed: count(Verdict::Fail),
            skipped: count(Verdict::Skip),
            checks,
        }
    }

    /// True when no check failed.
    pub fn all_passed(&self) -> bool {
        self.failed == 0
    }

    /// The check with this id.
    pub fn check(&self, id: &str) -> Option<&Check> {
        self.checks.iter().find(|c| c.id == id)
    }

    /// The report as a table with `|` columns: id, what, expected, observed, result.
    pub fn table(&self) -> String {
        let head = ["id", "what", "expected", "observed", "result"];
        let rows: Vec<[String; 5]> = self
            .checks
            .iter()
            .map(|c| {
                [
                    c.id.clone(),
                    c.what.clone(),
                    c.expected.clone(),
                    c.observed.clone(),
                    c.verdict.to_string(),
                ]
            })
            .collect();
        let mut width = head.map(|h| h.chars().count());
        for row in &rows {
            for (w, cell) in width.iter_mut().zip(row) {
                *w = (*w).max(cell.chars().count());
            }
        }
        let line = |cells: &[String]| {
            let mut s = String::from("|");
            for (cell, w) in cells.iter().zip(width) {
                let pad = w.saturating_sub(cell.chars().count());
                s.push(' ');
                s.push_str(cell);
                s.push_str(&" ".repeat(pad));
                s.push_str(" |");
            }
            s.push('\n');
            s
        };
        let mut out = line(&head.map(String::from));
        out.push_str(&line(&width.map(|w| "-".repeat(w))));
        for row in &rows {
            out.push_str(&line(row));
        }
        out.push_str(&format!(
            "{} checks on {}: {} passed, {} failed, {} skipped\n",
            self.checks.len(),
            self.link,
            self.passed,
            self.failed,
            self.skipped
        ));
        out
    }
}

/// Why the suite could not finish.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConformanceError {
    /// The link failed (unplugged, I/O error).
    #[error("link error during the conformance run: {0}")]
    Link(#[from] LinkError),
}

/// Sends bytes that are not (or not only) well-formed frames: the bad-frame checks.
#[allow(async_fn_in_trait)]
pub trait RawTx {
    /// True when the link is a byte stream with the serial framing.
    fn raw_supported(&self) -> bool;
    /// Writes `bytes` as they are.
    async fn send_raw_bytes(&mut self, bytes: &[u8]) -> Result<(), LinkError>;
}

impl<W: AsyncWrite + Unpin> RawTx for StreamTx<W, HostMsg> {
    fn raw_supported(&self) -> bool {
        true
    }

    async fn send_raw_bytes(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.send_raw(bytes).await
    }
}

impl RawTx for HostTx {
    fn raw_supported(&self) -> bool {
        // A match, not `matches!`: a new link type must say whether it carries raw bytes.
        match self {
            HostTx::Memory(_) | HostTx::Serial(_) => true,
            HostTx::Can(_) => false,
        }
    }

    async fn send_raw_bytes(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        match self {
            HostTx::Memory(t) => t.send_raw(bytes).await,
            HostTx::Serial(t) => t.send_raw(bytes).await,
            HostTx::Can(_) => Err(LinkError::new(
                pumpbench_runtime::link::LinkErrorKind::Encode,
                "raw bytes cannot be sent on CAN",
            )),
        }
    }
}

/// Runs every check against the unit behind `tx`/`rx` and returns the report. `link`
/// names the link in the report; `has_serial_framing` says whether the link is a byte
/// stream (the bad-frame checks need it; they are skipped on CAN).
///
/// The unit should be freshly powered on (Unconfigured): the checks of the Unconfigured
/// state are skipped otherwise. It is left Vented.
///
/// Errors: a link error (the report so far is lost; the CLI says so).
pub async fn run_suite<T, R>(
    mut tx: T,
    mut rx: R,
    link: impl Into<String>,
) -> Result<Report, ConformanceError>
where
    T: MsgTx<HostMsg> + RawTx,
    R: MsgRx<UnitMsg>,
{
    let (in_tx, mut in_rx) = mpsc::channel::<Inbound>(INBOX_DEPTH);
    // The receiver runs in its own future so that no pending `recv` is dropped by a
    // timeout (the trait does not promise cancel safety).
    let reader = async move {
        loop {
            let received = rx.recv().await.map(|m| (m, rx.stats()));
            let end = received.is_err();
            if in_tx.send(received).await.is_err() || end {
                break;
            }
        }
        std::future::pending::<()>().await;
    };
    let suite = async {
        let mut d = Driver::new(&mut tx, &mut in_rx);
        checks::run_all(&mut d).await?;
        Ok::<_, ConformanceError>(d.checks)
    };
    let checks = tokio::select! {
        biased;
        checks = suite => checks?,
        () = reader => Vec::new(),
    };
    Ok(Report::new(link.into(), checks))
}

/// What the link reader forwards: a message with the receiver's counters after it.
type Inbound = Result<(UnitMsg, LinkStats), LinkError>;

/// A received message.
#[derive(Debug, Clone)]
struct Received {
    msg: UnitMsg,
}

/// What a Heartbeat's Status said.
#[derive(Debug, Clone, Copy)]
struct StatusInfo {
    t_unit: UnitMicros,
    state: RunState,
    queued: u8,
}

/// The link plus what the checks need to talk to it.
struct Driver<'a, T> {
    tx: &'a mut T,
    inbox: &'a mut mpsc::Receiver<Inbound>,
    /// The receiver's counters as of the last message (frames it dropped: CRC, COBS).
    link_stats: LinkStats,
    /// Everything received that was not the answer being waited for.
    log: Vec<Received>,
    heartbeat_counter: u32,
    checks: Vec<Check>,
    /// Messages received from the unit so far (any kind).
    received: usize,
    /// Counters of every Heartbeat sent (also inside raw frames), and of those a Status
    /// has answered: a Status is the answer to one Heartbeat, once.
    heartbeats_sent: HashSet<u32>,
    heartbeats_answered: HashSet<u32>,
    /// Status messages that answered no Heartbeat sent, or one already answered.
    unprompted_status: Vec<String>,
}

impl<'a, T: MsgTx<HostMsg> + RawTx> Driver<'a, T> {
    fn new(tx: &'a mut T, inbox: &'a mut mpsc::Receiver<Inbound>) -> Self {
        Driver {
            tx,
            inbox,
            link_stats: LinkStats::default(),
            log: Vec::new(),
            heartbeat_counter: 0x1000,
            checks: Vec::new(),
            received: 0,
            heartbeats_sent: HashSet::new(),
            heartbeats_answered: HashSet::new(),
            unprompted_status: Vec::new(),
        }
    }

    /// Writes raw bytes; the Heartbeats of any valid frames among them count as sent.
    async fn send_raw(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        let mut decoder = firmware_protocol::HostMsgDecoder::new();
        for msg in decoder.frames(bytes).flatten() {
            if let HostMsg::Heartbeat { counter } = msg {
                self.heartbeats_sent.insert(counter);
            }
        }
        self.tx.send_raw_bytes(bytes).await
    }

    /// Notes a received Status against the Heartbeats sent.
    fn note_status(&mut self, msg: &UnitMsg) {
        let UnitMsg::Status {
            heartbeat_counter,
            state,
            ..
        } = msg
        else {
            return;
        };
        let why = if !self.heartbeats_sent.contains(heartbeat_counter) {
            "no Heartbeat sent with that counter"
        } else if !self.heartbeats_answered.insert(*heartbeat_counter) {
            "that Heartbeat was answered already"
        } else {
            return;
        };
        self.unprompted_status.push(format!(
            "Status{{{state:?}, #{heartbeat_counter}}} after {} messages: {why}",
            self.received
        ));
    }

    fn record(
        &mut self,
        id: impl Into<String>,
        what: impl Into<String>,
        expected: impl Into<String>,
        observed: impl Into<String>,
        pass: bool,
    ) {
        self.checks.push(Check {
            id: id.into(),
            what: what.into(),
            expected: expected.into(),
            observed: observed.into(),
            verdict: if pass { Verdict::Pass } else { Verdict::Fail },
        });
    }

    fn skip(
        &mut self,
        id: impl Into<String>,
        what: impl Into<String>,
        expected: impl Into<String>,
        why: impl Into<String>,
    ) {
        self.checks.push(Check {
            id: id.into(),
            what: what.into(),
            expected: expected.into(),
            observed: why.into(),
            verdict: Verdict::Skip,
        });
    }

    /// The next message before `deadline`, `None` at the deadline.
    async fn recv_before(&mut self, deadline: Instant) -> Result<Option<Received>, LinkError> {
        match timeout_at(deadline, self.inbox.recv()).await {
            Err(_) => Ok(None),
            Ok(None) => Err(LinkError::new(
                pumpbench_runtime::link::LinkErrorKind::Disconnected,
                "the link reader stopped",
            )),
            Ok(Some(Err(e))) => Err(e),
            Ok(Some(Ok((msg, stats)))) => {
                self.received += 1;
                self.link_stats = stats;
                self.note_status(&msg);
                Ok(Some(Received { msg }))
            }
        }
    }

    async fn send(&mut self, msg: &HostMsg) -> Result<(), LinkError> {
        if let HostMsg::Heartbeat { counter } = msg {
            self.heartbeats_sent.insert(*counter);
        }
        self.tx.send(msg).await
    }

    /// Sends `msg` and waits for the next answer (HelloReply, Status, Ack, Nack); other
    /// messages go to the log. `None` when none came in [`ANSWER_TIMEOUT`].
    async fn request(&mut self, msg: &HostMsg) -> Result<Option<UnitMsg>, LinkError> {
        self.send(msg).await?;
        self.next_answer().await
    }

    async fn next_answer(&mut self) -> Result<Option<UnitMsg>, LinkError> {
        let deadline = Instant::now() + ANSWER_TIMEOUT;
        while let Some(r) = self.recv_before(deadline).await? {
            if is_answer(&r.msg) {
                return Ok(Some(r.msg));
            }
            self.log.push(r);
        }
        Ok(None)
    }

    fn next_counter(&mut self) -> u32 {
        self.heartbeat_counter = self.heartbeat_counter.wrapping_add(1);
        self.heartbeat_counter
    }

    /// A Heartbeat and its Status (`None` if the answer is missing or not its Status).
    /// Answers before the Status (to earlier messages) are skipped.
    async fn heartbeat(&mut self) -> Result<Option<StatusInfo>, LinkError> {
        let counter = self.next_counter();
        self.send(&HostMsg::Heartbeat { counter }).await?;
        let deadline = Instant::now() + ANSWER_TIMEOUT;
        while let Some(r) = self.recv_before(deadline).await? {
            match r.msg {
                UnitMsg::Status {
                    t_unit_us,
                    state,
                    heartbeat_counter,
                    queued_commands,
                } if heartbeat_counter == counter => {
                    return Ok(Some(StatusInfo {
                        t_unit: t_unit_us,
                        state,
                        queued: queued_commands,
                    }))
                }
                _ => self.log.push(r),
            }
        }
        Ok(None)
    }

    /// Receives into the log for `duration`.
    async fn listen(&mut self, duration: Duration) -> Result<(), LinkError> {
        let deadline = Instant::now() + duration;
        while let Some(r) = self.recv_before(deadline).await? {
            self.log.push(r);
        }
        Ok(())
    }

    /// Receives into the log until `pred` matches a message (returned, also logged) or
    /// `duration` passes.
    async fn wait_for(
        &mut self,
        duration: Duration,
        mut pred: impl FnMut(&UnitMsg) -> bool,
    ) -> Result<Option<Received>, LinkError> {
        let deadline = Instant::now() + duration;
        while let Some(r) = self.recv_before(deadline).await? {
            let hit = pred(&r.msg);
            self.log.push(r.clone());
            if hit {
                return Ok(Some(r));
            }
        }
        Ok(None)
    }
}

fn is_answer(m: &UnitMsg) -> bool {
    matches!(
        m,
        UnitMsg::HelloReply { .. }
            | UnitMsg::Status { .. }
            | UnitMsg::Ack { .. }
            | UnitMsg::Nack { .. }
    )
}

/// A short text for a message.
fn show(m: &UnitMsg) -> String {
    match m {
        UnitMsg::HelloReply {
            protocol_version,
            firmware_version: fw,
            ..
        } => format!(
            "HelloReply{{v{protocol_version}, fw {}.{}.{}}}",
            fw.major, fw.minor, fw.patch
        ),
        UnitMsg::SampleBatch(b) => format!("SampleBatch{{seq {}}}", b.sequence),
        UnitMsg::StepEvent {
            step_index,
            cycle_index,
            t_edge_us,
            ..
        } => format!(
            "StepEvent{{{step_index}/{cycle_index} at {} µs}}",
            t_edge_us.0
        ),
        UnitMsg::Status {
            state,
            heartbeat_counter,
            ..
        } => format!("Status{{{state:?}, #{heartbeat_counter}}}"),
        UnitMsg::Fault { code, detail, .. } => format!("Fault{{{code:?}, {detail}}}"),
        UnitMsg::Ack { command } => format!("Ack{{{command:?}}}"),
        UnitMsg::Nack { command, reason } => format!("Nack{{{command:?}, {reason:?}}}"),
    }
}

fn show_answer(m: Option<&UnitMsg>) -> String {
    m.map_or_else(
        || format!("no answer in {} ms", ANSWER_TIMEOUT.as_millis()),
        show,
    )
}

/// The answer a message must get.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Want {
    HelloReply,
    /// A HelloReply of any version (the state checks; `hello.reply` checks the version).
    AnyHelloReply,
    Status,
    Ack(CommandKind),
    Nack(CommandKind, NackReason),
}

impl Want {
    fn matches(self, m: Option<&UnitMsg>) -> bool {
        match (self, m) {
            (
                Want::HelloReply,
                Some(UnitMsg::HelloReply {
                    protocol_version, ..
                }),
            ) => *protocol_version == firmware_protocol::PROTOCOL_VERSION,
            (Want::AnyHelloReply, Some(UnitMsg::HelloReply { .. }))
            | (Want::Status, Some(UnitMsg::Status { .. })) => true,
            (Want::Ack(k), Some(UnitMsg::Ack { command })) => *command == k,
            (Want::Nack(k, r), Some(UnitMsg::Nack { command, reason })) => {
                *command == k && *reason == r
            }
            _ => false,
        }
    }
}

impl fmt::Display for Want {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Want::HelloReply => write!(f, "HelloReply{{v{}}}", firmware_protocol::PROTOCOL_VERSION),
            Want::AnyHelloReply => f.write_str("HelloReply"),
            Want::Status => f.write_str("Status"),
            Want::Ack(k) => write!(f, "Ack{{{k:?}}}"),
            Want::Nack(k, r) => write!(f, "Nack{{{k:?}, {r:?}}}"),
        }
    }
}

//! The checks, in the order they run. Each cites the part of firmware-protocol/README.md
//! it checks; the rules the README does not state are in [`crate::SPEC_SILENT_RULES`].

use std::time::Duration;

use firmware_protocol::{
    Capabilities, ChannelMask, CommandKind, FaultCode, FrameBuf, HostMsg, LineState, LineStates,
    NackReason, RunState, SampleBatch, StartTime, UnitConfig, UnitMicros, UnitMsg,
    MAX_BATCH_COUNTS, MAX_SEQUENCE_STEPS, PROTOCOL_VERSION,
};
use tokio::time::{sleep, Instant};

mod cobs;
mod more;

use crate::{show, show_answer, Driver, RawTx, StatusInfo, Want, ANSWER_TIMEOUT};
use pumpbench_runtime::link::{
    raw::{cobs_decode, frame_for_payload, frame_with_crc},
    LinkError, MsgTx,
};

use LineState::{High, Low};

const fn ls(v1: LineState, c: LineState, v2: LineState) -> LineStates {
    LineStates { v1, c, v2 }
}

/// The paper's table (docs/MODEL.md §"Sequence"), V1 C V2.
const TABLE: [LineStates; 6] = [
    ls(Low, Low, High),
    ls(High, Low, High),
    ls(High, Low, Low),
    ls(High, High, Low),
    ls(High, High, High),
    ls(Low, High, High),
];

/// Step period of the suite's configuration, µs.
const STEP_PERIOD_US: u32 = 20_000;
/// Watchdog timeout of the watchdog checks, ms.
const WATCHDOG_MS: u32 = 300;
/// How long a frame check waits for the unit's fault after the answer to the next
/// valid frame (the unit reports frame errors at most ~10/s).
const FAULT_WAIT: Duration = Duration::from_millis(600);
/// Far enough ahead that a scheduled command never fires during the suite, µs.
const FAR_US: u64 = 3_600_000_000;

/// What the suite assumes when HelloReply is missing.
const FALLBACK_CAPS: Capabilities = Capabilities {
    channel_count: 2,
    adc_bits: 12,
    max_sample_rate_hz: 1_000,
    max_sequence_steps: 6,
    schedule_queue_len: 1,
    has_can: false,
    has_serial: true,
    has_line_pressure_sensors: false,
};

/// The suite's valid configuration for a unit with `caps`.
fn base_config(caps: &Capabilities, heartbeat_timeout_ms: u32) -> UnitConfig {
    let channels = caps.channel_count.clamp(1, 5);
    let steps = usize::from(caps.max_sequence_steps).clamp(1, TABLE.len());
    let mut c = UnitConfig {
        p0_pa: [20_000; 3],
        pressure_limit_pa: 40_000,
        sample_rate_hz: caps.max_sample_rate_hz.clamp(1, 1_000),
        channel_mask: ChannelMask((1u8 << channels) - 1),
        samples_per_batch: (MAX_BATCH_COUNTS / usize::from(channels)).min(20) as u16,
        sequence: Default::default(),
        step_period_us: STEP_PERIOD_US,
        heartbeat_timeout_ms,
    };
    for s in TABLE.iter().take(steps) {
        let _ = c.sequence.push(*s);
    }
    c
}

/// The postcard payload of `msg` (what a frame carries before the CRC).
fn payload_of(msg: &HostMsg) -> Vec<u8> {
    let Ok(frame) = FrameBuf::encode(msg) else {
        return Vec::new();
    };
    let bytes = frame.as_bytes();
    let body = bytes.get(1..bytes.len().saturating_sub(1)).unwrap_or(&[]);
    let mut decoded = cobs_decode(body).unwrap_or_default();
    decoded.truncate(decoded.len().saturating_sub(4));
    decoded
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    loop {
        let byte = (v & 0x7F) as u8;
        v >>= 7;
        if v == 0 {
            out.push(byte);
            return;
        }
        out.push(byte | 0x80);
    }
}

fn zigzag(v: i32) -> u64 {
    u64::from(((v << 1) ^ (v >> 31)) as u32)
}

/// The payload of a Configure with the fields of `c` but `steps` table entries, by hand
/// (README, "Postcard encoding"): the crate's types cannot hold more than 16.
fn configure_payload_with_steps(c: &UnitConfig, steps: usize) -> Vec<u8> {
    let mut p = vec![1u8];
    for p0 in c.p0_pa {
        varint(&mut p, zigzag(p0));
    }
    varint(&mut p, zigzag(c.pressure_limit_pa));
    varint(&mut p, u64::from(c.sample_rate_hz));
    p.push(c.channel_mask.0);
    varint(&mut p, u64::from(c.samples_per_batch));
    varint(&mut p, steps as u64);
    for i in 0..steps {
        let s = TABLE[i % TABLE.len()];
        p.extend([s.v1.code(), s.c.code(), s.v2.code()]);
    }
    varint(&mut p, u64::from(c.step_period_us));
    varint(&mut p, u64::from(c.heartbeat_timeout_ms));
    p
}

pub(super) async fn run_all<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
) -> Result<(), LinkError> {
    let started = Instant::now();
    let caps = hello(d).await?;
    if !unit_answers(d, started).await? {
        return Ok(());
    }
    let caps = caps.unwrap_or(FALLBACK_CAPS);
    states(d, &caps).await?;
    config_limits(d, &caps).await?;
    schedule(d, &caps).await?;
    frames(d, &caps).await?;
    more::run(d, &caps).await?;
    start_at(d, &caps).await?;
    watchdog(d, &caps).await?;
    // Leave the unit safe.
    let _ = d.request(&HostMsg::Vent).await?;
    status_prompted(d);
    Ok(())
}

/// Every Status of the whole run answered one Heartbeat, once (README, "Behaviour and
/// timing": a unit must not send Status unprompted; every host message is answered
/// exactly once).
fn status_prompted<T: MsgTx<HostMsg> + RawTx>(d: &mut Driver<'_, T>) {
    let what = "every Status received during the suite, against the Heartbeats sent (also those inside raw frames)";
    let expected = "each Status echoes the counter of a Heartbeat the suite sent, and each Heartbeat is answered by one Status only: none unprompted";
    let observed = if d.unprompted_status.is_empty() {
        format!(
            "{} Heartbeats answered, no other Status",
            d.heartbeats_answered.len()
        )
    } else {
        let first: Vec<&str> = d
            .unprompted_status
            .iter()
            .take(3)
            .map(String::as_str)
            .collect();
        format!(
            "{} unprompted: {}",
            d.unprompted_status.len(),
            first.join("; ")
        )
    };
    let pass = d.unprompted_status.is_empty();
    d.record("order.status_prompted", what, expected, observed, pass);
}

/// Heartbeats sent after a silent Hello, [`ANSWER_TIMEOUT`] each, before the unit is
/// called dead: with the Hello checks' four messages, 8 messages over 4 s.
const DEAD_UNIT_RETRIES: usize = 4;

/// True when the unit has answered anything. A unit that stays silent through the Hello
/// checks and [`DEAD_UNIT_RETRIES`] more Heartbeats is reported as not answering (one
/// failed check, `unit.answers`) and the rest is not run: every further check would wait
/// [`ANSWER_TIMEOUT`] in vain (about 100 of them, some 45 s).
async fn unit_answers<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    started: Instant,
) -> Result<bool, LinkError> {
    for _ in 0..DEAD_UNIT_RETRIES {
        if d.received > 0 {
            break;
        }
        let _ = d.heartbeat().await?;
    }
    if d.received > 0 {
        return Ok(true);
    }
    let waited = Instant::now().duration_since(started).as_secs_f64();
    d.record(
        "unit.answers",
        format!(
            "Heartbeat, Hello ×2, Heartbeat, then {DEAD_UNIT_RETRIES} Heartbeats, {} ms apart",
            ANSWER_TIMEOUT.as_millis()
        ),
        "an answer to each (Status, HelloReply, Nack)",
        format!(
            "nothing received in {waited:.1} s: the unit is not answering (powered? on this port, baud or bus? running firmware that speaks protocol {PROTOCOL_VERSION}?); the other checks were not run"
        ),
        false,
    );
    // Leave it safe, in case it listens without answering.
    let _ = d.send(&HostMsg::Vent).await;
    Ok(false)
}

// ----- Hello (README "Behaviour and timing", Hello; "Messages", Capabilities) ---------

async fn hello<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
) -> Result<Option<Capabilities>, LinkError> {
    let before = d.heartbeat().await?;
    let reply = d
        .request(&HostMsg::Hello {
            protocol_version: PROTOCOL_VERSION,
        })
        .await?;
    let caps = match &reply {
        Some(UnitMsg::HelloReply { capabilities, .. }) => Some(*capabilities),
        _ => None,
    };
    d.record(
        "hello.reply",
        format!("Hello{{{PROTOCOL_VERSION}}}"),
        Want::HelloReply.to_string(),
        show_answer(reply.as_ref()),
        Want::HelloReply.matches(reply.as_ref()),
    );
    match caps {
        Some(c) => {
            let problems = capability_problems(&c, d.tx.raw_supported());
            let observed = format!(
                "{} ch, {} bit, {} Hz, {} steps, queue {}, can {}, serial {}, line sensors {}{}",
                c.channel_count,
                c.adc_bits,
                c.max_sample_rate_hz,
                c.max_sequence_steps,
                c.schedule_queue_len,
                c.has_can,
                c.has_serial,
                c.has_line_pressure_sensors,
                if problems.is_empty() {
                    String::new()
                } else {
                    format!(": {}", problems.join("; "))
                }
            );
            d.record(
                "hello.capabilities",
                "HelloReply capabilities",
                "2 ch without / 5 ch with line sensors, 1–16 bit, rate ≥ 1 Hz, 1–16 steps, queue ≥ 1, the link in use flagged",
                observed,
                problems.is_empty(),
            );
        }
        None => d.skip(
            "hello.capabilities",
            "HelloReply capabilities",
            "sane capabilities",
            "no HelloReply",
        ),
    }
    let other = PROTOCOL_VERSION.wrapping_add(1);
    let reply = d
        .request(&HostMsg::Hello {
            protocol_version: other,
        })
        .await?;
    let want = Want::Nack(CommandKind::Hello, NackReason::UnsupportedVersion);
    d.record(
        "hello.unsupported_version",
        format!("Hello{{{other}}}"),
        want.to_string(),
        show_answer(reply.as_ref()),
        want.matches(reply.as_ref()),
    );
    let after = d.heartbeat().await?;
    let (b, a) = (before.map(|s| s.state), after.map(|s| s.state));
    d.record(
        "hello.keeps_state",
        "Status before and after the Hellos",
        "the same state",
        format!("{b:?} → {a:?}"),
        b.is_some() && b == a,
    );
    d.log.clear();
    Ok(caps)
}

fn capability_problems(c: &Capabilities, serial: bool) -> Vec<String> {
    let mut p = Vec::new();
    match (c.channel_count, c.has_line_pressure_sensors) {
        (2, false) | (5, true) => {}
        (n, s) => p.push(format!("{n} channels with line sensors {s}")),
    }
    if !(1..=16).contains(&c.adc_bits) {
        p.push(format!("adc_bits {}", c.adc_bits));
    }
    if c.max_sample_rate_hz == 0 {
        p.push("max_sample_rate_hz 0".into());
    }
    if c.max_sequence_steps == 0 || usize::from(c.max_sequence_steps) > MAX_SEQUENCE_STEPS {
        p.push(format!("max_sequence_steps {}", c.max_sequence_steps));
    }
    if c.schedule_queue_len == 0 {
        p.push("schedule_queue_len 0".into());
    }
    if serial && !c.has_serial {
        p.push("has_serial false on a serial link".into());
    }
    if !serial && !c.has_can {
        p.push("has_can false on a CAN link".into());
    }
    p
}

// ----- Every host message in every state (README "Messages"; "Behaviour and timing") ---

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Setup {
    Unconfigured,
    Configured,
    Running,
    Stopped,
    Vented,
}

impl Setup {
    fn name(self) -> &'static str {
        match self {
            Setup::Unconfigured => "unconfigured",
            Setup::Configured => "configured",
            Setup::Running => "running",
            Setup::Stopped => "stopped",
            Setup::Vented => "vented",
        }
    }

    fn state(self) -> RunState {
        match self {
            Setup::Unconfigured => RunState::Unconfigured,
            Setup::Configured | Setup::Stopped => RunState::Idle,
            Setup::Running => RunState::Running,
            Setup::Vented => RunState::Vented,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cmd {
    Hello,
    Heartbeat,
    Configure,
    ScheduleLines,
    SetLinesNow,
    StartNow,
    StartLater,
    Stop,
    Vent,
}

impl Cmd {
    fn id(self) -> &'static str {
        match self {
            Cmd::Hello => "hello",
            Cmd::Heartbeat => "heartbeat",
            Cmd::Configure => "configure",
            Cmd::ScheduleLines => "schedule_lines",
            Cmd::SetLinesNow => "set_lines_now",
            Cmd::StartNow => "start_now",
            Cmd::StartLater => "start_at",
            Cmd::Stop => "stop",
            Cmd::Vent => "vent",
        }
    }

    fn describe(self) -> &'static str {
        match self {
            Cmd::Hello => "Hello{1}",
            Cmd::Heartbeat => "Heartbeat",
            Cmd::Configure => "Configure (valid)",
            Cmd::ScheduleLines => "ScheduleLines{now + 1 h, all Vented}",
            Cmd::SetLinesNow => "SetLinesNow{all Vented}",
            Cmd::StartNow => "Start{Now}",
            Cmd::StartLater => "Start{At(now + 1 h)}",
            Cmd::Stop => "Stop",
            Cmd::Vent => "Vent",
        }
    }
}

/// What the spec (and, where silent, the reference) requires of `cmd` in `setup`: the
/// answer and the states allowed after it.
fn expectation(setup: Setup, cmd: Cmd) -> (Want, &'static [RunState]) {
    use CommandKind as K;
    use RunState as S;
    let stay: &'static [RunState] = match setup {
        Setup::Unconfigured => &[S::Unconfigured],
        Setup::Configured | Setup::Stopped => &[S::Idle],
        Setup::Running => &[S::Running],
        Setup::Vented => &[S::Vented],
    };
    let unconfigured = setup == Setup::Unconfigured;
    let busy = setup == Setup::Running;
    match cmd {
        Cmd::Hello => (Want::AnyHelloReply, stay),
        Cmd::Heartbeat => (Want::Status, stay),
        Cmd::Configure if busy => (Want::Nack(K::Configure, NackReason::Busy), stay),
        Cmd::Configure => (Want::Ack(K::Configure), &[S::Idle]),
        Cmd::ScheduleLines if unconfigured => (
            Want::Nack(K::ScheduleLines, NackReason::NotConfigured),
            stay,
        ),
        Cmd::ScheduleLines => (Want::Ack(K::ScheduleLines), stay),
        Cmd::SetLinesNow if unconfigured => {
            (Want::Nack(K::SetLinesNow, NackReason::NotConfigured), stay)
        }
        Cmd::SetLinesNow => (Want::Ack(K::SetLinesNow), stay),
        Cmd::StartNow | Cmd::StartLater if unconfigured => {
            (Want::Nack(K::Start, NackReason::NotConfigured), stay)
        }
        Cmd::StartNow if busy => (Want::Ack(K::Start), stay),
        Cmd::StartLater if busy => (Want::Nack(K::Start, NackReason::Busy), stay),
        Cmd::StartNow => (Want::Ack(K::Start), &[S::Running, S::Armed]),
        Cmd::StartLater => (Want::Ack(K::Start), &[S::Armed]),
        Cmd::Stop if busy => (Want::Ack(K::Stop), &[S::Idle]),
        Cmd::Stop => (Want::Ack(K::Stop), stay),
        Cmd::Vent => (Want::Ack(K::Vent), &[S::Vented]),
    }
}

/// Brings the unit into `setup` (from any configured state). `Err` says what went wrong.
async fn enter<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    setup: Setup,
    config: &UnitConfig,
) -> Result<Result<StatusInfo, String>, LinkError> {
    let expect = |got: Option<UnitMsg>, want: Want| -> Result<(), String> {
        if want.matches(got.as_ref()) {
            Ok(())
        } else {
            Err(format!(
                "{want} expected, got {}",
                show_answer(got.as_ref())
            ))
        }
    };
    if setup != Setup::Unconfigured {
        let _ = d.request(&HostMsg::Stop).await?;
        let got = d.request(&HostMsg::Configure(config.clone())).await?;
        if let Err(e) = expect(got, Want::Ack(CommandKind::Configure)) {
            return Ok(Err(format!("Configure: {e}")));
        }
    }
    if matches!(setup, Setup::Running | Setup::Stopped) {
        let got = d
            .request(&HostMsg::Start {
                start: StartTime::Now,
            })
            .await?;
        if let Err(e) = expect(got, Want::Ack(CommandKind::Start)) {
            return Ok(Err(format!("Start: {e}")));
        }
    }
    if setup == Setup::Stopped {
        let got = d.request(&HostMsg::Stop).await?;
        if let Err(e) = expect(got, Want::Ack(CommandKind::Stop)) {
            return Ok(Err(format!("Stop: {e}")));
        }
    }
    if setup == Setup::Vented {
        let got = d.request(&HostMsg::Vent).await?;
        if let Err(e) = expect(got, Want::Ack(CommandKind::Vent)) {
            return Ok(Err(format!("Vent: {e}")));
        }
    }
    Ok(match d.heartbeat().await? {
        Some(s) if s.state == setup.state() => Ok(s),
        Some(s) => Err(format!("state {:?}, not {:?}", s.state, setup.state())),
        None => Err("no Status".into()),
    })
}

fn build(cmd: Cmd, now: UnitMicros, counter: u32, config: &UnitConfig) -> HostMsg {
    match cmd {
        Cmd::Hello => HostMsg::Hello {
            protocol_version: PROTOCOL_VERSION,
        },
        Cmd::Heartbeat => HostMsg::Heartbeat { counter },
        Cmd::Configure => HostMsg::Configure(config.clone()),
        Cmd::ScheduleLines => HostMsg::ScheduleLines {
            at_us: UnitMicros(now.0.saturating_add(FAR_US)),
            lines: LineStates::VENTED,
        },
        Cmd::SetLinesNow => HostMsg::SetLinesNow {
            lines: LineStates::VENTED,
        },
        Cmd::StartNow => HostMsg::Start {
            start: StartTime::Now,
        },
        Cmd::StartLater => HostMsg::Start {
            start: StartTime::At(UnitMicros(now.0.saturating_add(FAR_US))),
        },
        Cmd::Stop => HostMsg::Stop,
        Cmd::Vent => HostMsg::Vent,
    }
}

async fn states<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let config = base_config(caps, 0);
    use Cmd::*;
    // Unconfigured can be seen once only: commands that keep the state first, then Vent,
    // then Configure (from the Vented state the Vent left).
    let unconfigured = [
        Hello,
        Heartbeat,
        ScheduleLines,
        SetLinesNow,
        StartNow,
        StartLater,
        Stop,
        Vent,
        Configure,
    ];
    let first = d.heartbeat().await?;
    match first {
        Some(s) if s.state == RunState::Unconfigured => {
            for cmd in unconfigured {
                let now = d.heartbeat().await?.map_or(s.t_unit, |s| s.t_unit);
                if cmd == Configure {
                    cell(d, Setup::Unconfigured, cmd, now, &config, &[RunState::Idle]).await?;
                } else {
                    let (_, after) = expectation(Setup::Unconfigured, cmd);
                    cell(d, Setup::Unconfigured, cmd, now, &config, after).await?;
                }
            }
        }
        other => {
            let why = format!(
                "the unit is not Unconfigured ({}); power-cycle it to run these",
                other.map_or("no Status".to_string(), |s| format!("{:?}", s.state))
            );
            for cmd in unconfigured {
                let (want, _) = expectation(Setup::Unconfigured, cmd);
                d.skip(
                    format!("state.unconfigured.{}", cmd.id()),
                    format!("{} while Unconfigured", cmd.describe()),
                    want.to_string(),
                    why.clone(),
                );
            }
        }
    }
    let all = [
        Hello,
        Heartbeat,
        Configure,
        ScheduleLines,
        SetLinesNow,
        StartNow,
        StartLater,
        Stop,
        Vent,
    ];
    for setup in [
        Setup::Configured,
        Setup::Running,
        Setup::Stopped,
        Setup::Vented,
    ] {
        for cmd in all {
            let (want, after) = expectation(setup, cmd);
            let id = format!("state.{}.{}", setup.name(), cmd.id());
            let what = format!("{} while {}", cmd.describe(), setup.name());
            match enter(d, setup, &config).await? {
                Ok(s) => cell(d, setup, cmd, s.t_unit, &config, after).await?,
                Err(e) => d.record(
                    id,
                    what,
                    format!("{want}; then {}", states_text(after)),
                    format!("could not enter the state: {e}"),
                    false,
                ),
            }
        }
    }
    let _ = d.request(&HostMsg::Vent).await?;
    d.log.clear();
    Ok(())
}

fn states_text(states: &[RunState]) -> String {
    states
        .iter()
        .map(|s| format!("{s:?}"))
        .collect::<Vec<_>>()
        .join(" or ")
}

/// One cell of the matrix: sends `cmd` in `setup`, checks the answer and the state after.
async fn cell<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    setup: Setup,
    cmd: Cmd,
    now: UnitMicros,
    config: &UnitConfig,
    after: &[RunState],
) -> Result<(), LinkError> {
    let (want, _) = expectation(setup, cmd);
    let counter = d.next_counter();
    let msg = build(cmd, now, counter, config);
    let got = d.request(&msg).await?;
    let mut ok = want.matches(got.as_ref());
    if let (
        Cmd::Heartbeat,
        Some(UnitMsg::Status {
            heartbeat_counter,
            state,
            ..
        }),
    ) = (cmd, got.as_ref())
    {
        ok &= *heartbeat_counter == counter && *state == setup.state();
    }
    let state = d.heartbeat().await?;
    let state_ok = state.is_some_and(|s| after.contains(&s.state));
    d.record(
        format!("state.{}.{}", setup.name(), cmd.id()),
        format!("{} while {}", cmd.describe(), setup.name()),
        format!("{want}; then {}", states_text(after)),
        format!(
            "{}; then {}",
            show_answer(got.as_ref()),
            state.map_or("no Status".to_string(), |s| format!("{:?}", s.state))
        ),
        ok && state_ok,
    );
    d.log.clear();
    Ok(())
}

// ----- Configuration limits (README "Messages", UnitConfig; UnitConfig::validate) -----

async fn config_limits<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let base = base_config(caps, 0);
    let channels = caps.channel_count.clamp(1, 5);
    let invalid = NackReason::InvalidConfig;
    let mut cases: Vec<(&str, String, UnitConfig, NackReason)> = Vec::new();
    let mut with = |id: &'static str, what: String, f: &dyn Fn(&mut UnitConfig), r| {
        let mut c = base.clone();
        f(&mut c);
        cases.push((id, what, c, r));
    };
    with(
        "config.rate_zero",
        "sample_rate_hz 0".into(),
        &|c| c.sample_rate_hz = 0,
        invalid,
    );
    let above = caps.max_sample_rate_hz.saturating_add(1);
    with(
        "config.rate_above_max",
        format!("sample_rate_hz {above} (max_sample_rate_hz + 1)"),
        &|c| c.sample_rate_hz = above,
        invalid,
    );
    with(
        "config.batch_zero",
        "samples_per_batch 0".into(),
        &|c| c.samples_per_batch = 0,
        invalid,
    );
    let too_many = (MAX_BATCH_COUNTS / usize::from(channels) + 1) as u16;
    with(
        "config.batch_too_large",
        format!("{channels} channels × {too_many} samples per batch (> 240 counts)"),
        &|c| c.samples_per_batch = too_many,
        invalid,
    );
    with(
        "config.mask_empty",
        "channel_mask 0".into(),
        &|c| c.channel_mask = ChannelMask(0),
        invalid,
    );
    let beyond = base.channel_mask.0 | (1u8 << channels);
    with(
        "config.mask_beyond_channels",
        format!("channel_mask {beyond:#04x} (a bit at or above channel_count {channels})"),
        &|c| c.channel_mask = ChannelMask(beyond),
        invalid,
    );
    with(
        "config.mask_high_bits",
        "channel_mask with bit 7".into(),
        &|c| c.channel_mask = ChannelMask(c.channel_mask.0 | 0x80),
        invalid,
    );
    with(
        "config.table_empty",
        "an empty sequence table".into(),
        &|c| c.sequence.clear(),
        invalid,
    );
    with(
        "config.step_period_zero",
        "step_period_us 0".into(),
        &|c| c.step_period_us = 0,
        invalid,
    );
    with(
        "config.limit_not_positive",
        "pressure_limit_pa 0 (p0 0)".into(),
        &|c| {
            c.pressure_limit_pa = 0;
            c.p0_pa = [0; 3];
        },
        invalid,
    );
    let over = base.pressure_limit_pa.saturating_add(1);
    with(
        "config.order.invalid_before_limit",
        format!("sample_rate_hz {above} (above max) and p0 of line V1 {over} Pa (above the limit)"),
        &|c| {
            c.sample_rate_hz = above;
            c.p0_pa[0] = over;
        },
        invalid,
    );
    with(
        "config.order.negative_before_limit",
        format!("p0 of line V2 −{over} Pa: negative, and its magnitude above the limit"),
        &|c| c.p0_pa[2] = -over,
        invalid,
    );
    with(
        "config.p0_above_limit",
        "p0 of line C 40 001 Pa with the limit 40 000 Pa".into(),
        &|c| c.p0_pa[1] = 40_001,
        NackReason::PressureLimit,
    );
    let max_steps = usize::from(caps.max_sequence_steps);
    if (1..MAX_SEQUENCE_STEPS).contains(&max_steps) {
        with(
            "config.table_too_long",
            format!("{} steps (max_sequence_steps + 1)", max_steps + 1),
            &|c| {
                c.sequence.clear();
                for i in 0..=max_steps {
                    let _ = c.sequence.push(TABLE[i % TABLE.len()]);
                }
            },
            invalid,
        );
    }
    let Ok(_) = enter(d, Setup::Configured, &base).await? else {
        for (id, what, _, reason) in cases {
            d.record(
                id,
                what,
                format!("Nack{{Configure, {reason:?}}}"),
                "could not configure the unit first",
                false,
            );
        }
        return Ok(());
    };
    for (id, what, config, reason) in cases {
        let want = Want::Nack(CommandKind::Configure, reason);
        let got = d.request(&HostMsg::Configure(config)).await?;
        let state = d.heartbeat().await?;
        d.record(
            id,
            what,
            format!("{want}; stays Idle"),
            format!(
                "{}; {}",
                show_answer(got.as_ref()),
                state.map_or("no Status".into(), |s| format!("{:?}", s.state))
            ),
            want.matches(got.as_ref()) && state.is_some_and(|s| s.state == RunState::Idle),
        );
    }
    if max_steps == MAX_SEQUENCE_STEPS {
        let what = "a Configure frame with 17 steps (beyond the 16 the format allows)";
        let expected = "no answer, Fault{FrameError}";
        if d.tx.raw_supported() {
            let frame = frame_for_payload(&configure_payload_with_steps(&base, 17));
            frame_check(d, "config.table_too_long", what, expected, frame, None).await?;
        } else {
            d.skip(
                "config.table_too_long",
                what,
                expected,
                "needs a serial link",
            );
        }
    }
    d.log.clear();
    Ok(())
}

// ----- Scheduled commands (README "Behaviour and timing", Scheduled commands; Vent) -----

async fn schedule<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let base = base_config(caps, 0);
    let Ok(s) = enter(d, Setup::Configured, &base).await? else {
        d.record(
            "schedule.setup",
            "Configure",
            "Ack{Configure}, Idle",
            "refused",
            false,
        );
        return Ok(());
    };
    let now = s.t_unit;
    let past = HostMsg::ScheduleLines {
        at_us: now,
        lines: LineStates::VENTED,
    };
    let want = Want::Nack(CommandKind::ScheduleLines, NackReason::ScheduleInPast);
    let got = d.request(&past).await?;
    d.record(
        "schedule.in_past",
        "ScheduleLines{at_us = a unit time already passed}",
        want.to_string(),
        show_answer(got.as_ref()),
        want.matches(got.as_ref()),
    );
    let want = Want::Nack(CommandKind::Start, NackReason::ScheduleInPast);
    let got = d
        .request(&HostMsg::Start {
            start: StartTime::At(now),
        })
        .await?;
    d.record(
        "schedule.start_in_past",
        "Start{At(a unit time already passed)}",
        want.to_string(),
        show_answer(got.as_ref()),
        want.matches(got.as_ref()),
    );
    let depth = u64::from(caps.schedule_queue_len.max(1));
    let at = |i: u64| UnitMicros(now.0 + FAR_US + i * 1_000);
    let mut refused = None;
    for i in 0..depth {
        let got = d
            .request(&HostMsg::ScheduleLines {
                at_us: at(i),
                lines: LineStates::VENTED,
            })
            .await?;
        if !Want::Ack(CommandKind::ScheduleLines).matches(got.as_ref()) {
            refused = Some((i, show_answer(got.as_ref())));
            break;
        }
    }
    let full = d
        .request(&HostMsg::ScheduleLines {
            at_us: at(depth),
            lines: LineStates::VENTED,
        })
        .await?;
    let want = Want::Nack(CommandKind::ScheduleLines, NackReason::QueueFull);
    let queued = d.heartbeat().await?.map(|s| s.queued);
    d.record(
        "schedule.queue_full",
        format!("{depth} ScheduleLines (schedule_queue_len) then one more"),
        format!("{depth} × Ack, then {want}; queued_commands {depth}"),
        match &refused {
            Some((i, got)) => format!("command {} answered {got}", i + 1),
            None => format!("{}; queued_commands {queued:?}", show_answer(full.as_ref())),
        },
        refused.is_none() && want.matches(full.as_ref()) && queued.map(u64::from) == Some(depth),
    );
    let got = d
        .request(&HostMsg::ScheduleLines {
            at_us: at(0),
            lines: ls(Low, Low, Low),
        })
        .await?;
    let queued = d.heartbeat().await?.map(|s| s.queued);
    let want = Want::Ack(CommandKind::ScheduleLines);
    d.record(
        "schedule.replace_same_time",
        "ScheduleLines with the at_us of a queued one, queue full",
        format!("{want} (replaces it); queued_commands {depth}"),
        format!("{}; queued_commands {queued:?}", show_answer(got.as_ref())),
        want.matches(got.as_ref()) && queued.map(u64::from) == Some(depth),
    );
    let got = d.request(&HostMsg::Vent).await?;
    let status = d.heartbeat().await?;
    let want = Want::Ack(CommandKind::Vent);
    d.record(
        "vent.clears_queue",
        "Vent with a full queue",
        format!("{want}; Vented, queued_commands 0"),
        format!(
            "{}; {}",
            show_answer(got.as_ref()),
            status.map_or("no Status".into(), |s| format!(
                "{:?}, queued_commands {}",
                s.state, s.queued
            ))
        ),
        want.matches(got.as_ref())
            && status.is_some_and(|s| s.state == RunState::Vented && s.queued == 0),
    );
    d.log.clear();
    Ok(())
}

// ----- Bad frames (README "Serial framing", receiver rules) ----------------------------

/// Sends `bytes` (none of them a valid frame that needs an answer, but for
/// `answered`), then a Heartbeat: the Heartbeat must be answered with its own Status and
/// nothing else; the unit must report `Fault{UnknownCommand, unknown}` if given, else
/// `Fault{FrameError}`.
async fn frame_check<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    id: &str,
    what: &str,
    expected: &str,
    bytes: Vec<u8>,
    unknown: Option<u8>,
) -> Result<(), LinkError> {
    d.log.clear();
    d.send_raw(&bytes).await?;
    let counter = d.next_counter();
    d.send(&HostMsg::Heartbeat { counter }).await?;
    let mut stray = Vec::new();
    let mut status = false;
    let deadline = Instant::now() + ANSWER_TIMEOUT;
    while let Some(r) = d.recv_before(deadline).await? {
        match &r.msg {
            UnitMsg::Status {
                heartbeat_counter, ..
            } if *heartbeat_counter == counter => {
                status = true;
                d.log.push(r);
                break;
            }
            m if crate::is_answer(m) => stray.push(show(m)),
            _ => d.log.push(r),
        }
    }
    let wanted = |m: &UnitMsg| match (m, unknown) {
        (
            UnitMsg::Fault {
                code: FaultCode::UnknownCommand,
                detail,
                ..
            },
            Some(tag),
        ) => *detail == tag,
        (
            UnitMsg::Fault {
                code: FaultCode::FrameError,
                detail,
                ..
            },
            None,
        ) => *detail >= 1,
        _ => false,
    };
    let mut fault = d.log.iter().any(|r| wanted(&r.msg));
    if !fault {
        fault = d.wait_for(FAULT_WAIT, wanted).await?.is_some();
    }
    let faults: Vec<String> = d
        .log
        .iter()
        .filter(|r| matches!(r.msg, UnitMsg::Fault { .. }))
        .map(|r| show(&r.msg))
        .collect();
    let observed = format!(
        "{}; next Heartbeat {}; faults: {}",
        if stray.is_empty() {
            "no answer".to_string()
        } else {
            format!("answered {}", stray.join(", "))
        },
        if status { "answered" } else { "not answered" },
        if faults.is_empty() {
            "none".to_string()
        } else {
            faults.join(", ")
        }
    );
    d.record(
        id,
        what,
        expected,
        observed,
        stray.is_empty() && status && fault,
    );
    d.log.clear();
    Ok(())
}

async fn frames<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let dropped = "dropped (no answer), the next frame answered, Fault{FrameError}";
    let list = [
        ("frames.bad_crc", "a Heartbeat frame with a wrong CRC"),
        (
            "frames.truncated",
            "the first half of a Heartbeat frame, then 0x00",
        ),
        (
            "frames.garbage_between",
            "garbage bytes between two Heartbeat frames",
        ),
        ("frames.oversize", "600 bytes without a delimiter"),
        (
            "frames.malformed",
            "a Heartbeat frame without its counter (tag 7 only)",
        ),
        ("frames.trailing_bytes", "a Vent frame with a trailing byte"),
        ("frames.unknown_tag", "a frame with tag 8 and a good CRC"),
    ];
    if !d.tx.raw_supported() {
        for (id, what) in list {
            d.skip(
                id,
                what,
                dropped,
                "CAN: frames are checked by the controller",
            );
        }
        return Ok(());
    }
    let base = base_config(caps, 0);
    if enter(d, Setup::Configured, &base).await?.is_err() {
        for (id, what) in list {
            d.record(
                id,
                what,
                dropped,
                "could not configure the unit first",
                false,
            );
        }
        return Ok(());
    }
    let hb = |counter| payload_of(&HostMsg::Heartbeat { counter });
    let crc = |p: &[u8]| firmware_protocol::serial::crc32(p);
    // bad CRC
    let p = hb(0x0BAD);
    let bytes = frame_with_crc(&p, crc(&p) ^ 0x5A5A_5A5A);
    frame_check(d, list[0].0, list[0].1, dropped, bytes, None).await?;
    // truncated
    let full = frame_for_payload(&hb(0x0BAE));
    let mut bytes = full.get(..full.len() / 2).unwrap_or(&[]).to_vec();
    bytes.push(0);
    frame_check(d, list[1].0, list[1].1, dropped, bytes, None).await?;
    // garbage between two good frames: both answered
    let a = d.next_counter();
    let mut bytes = frame_for_payload(&hb(a));
    bytes.extend([0x13, 0x37, 0xFF, 0x42, 0x99, 0x01]);
    let b = d.next_counter();
    bytes.extend(frame_for_payload(&hb(b)));
    garbage_check(d, list[2].0, list[2].1, bytes, [a, b]).await?;
    // oversize
    let mut bytes = vec![0u8];
    bytes.extend([0x55u8; 600]);
    bytes.push(0);
    frame_check(d, list[3].0, list[3].1, dropped, bytes, None).await?;
    // malformed and trailing bytes
    frame_check(
        d,
        list[4].0,
        list[4].1,
        dropped,
        frame_for_payload(&[7]),
        None,
    )
    .await?;
    let vent_state = "dropped (no answer, not vented), the next frame answered, Fault{FrameError}";
    frame_check(
        d,
        list[5].0,
        list[5].1,
        vent_state,
        frame_for_payload(&[6, 0]),
        None,
    )
    .await?;
    let state = d.heartbeat().await?.map(|s| s.state);
    if state != Some(RunState::Idle) {
        if let Some(last) = d.checks.last_mut() {
            last.verdict = crate::Verdict::Fail;
            last.observed.push_str(&format!("; state {state:?}"));
        }
    }
    frame_check(
        d,
        list[6].0,
        list[6].1,
        "no answer, Fault{UnknownCommand, 8}, the next frame answered",
        frame_for_payload(&[8]),
        Some(8),
    )
    .await?;
    d.log.clear();
    Ok(())
}

async fn garbage_check<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    id: &str,
    what: &str,
    bytes: Vec<u8>,
    counters: [u32; 2],
) -> Result<(), LinkError> {
    d.log.clear();
    d.send_raw(&bytes).await?;
    let mut answered = Vec::new();
    let deadline = Instant::now() + ANSWER_TIMEOUT;
    while answered.len() < 2 {
        let Some(r) = d.recv_before(deadline).await? else {
            break;
        };
        match &r.msg {
            UnitMsg::Status {
                heartbeat_counter, ..
            } => answered.push(*heartbeat_counter),
            m if crate::is_answer(m) => answered.push(u32::MAX),
            _ => d.log.push(r),
        }
    }
    let frame_error = |m: &UnitMsg| {
        matches!(
            m,
            UnitMsg::Fault {
                code: FaultCode::FrameError,
                ..
            }
        )
    };
    let mut fault = d.log.iter().any(|r| frame_error(&r.msg));
    if !fault {
        fault = d.wait_for(FAULT_WAIT, frame_error).await?.is_some();
    }
    d.record(
        id,
        what,
        "both Heartbeats answered in order, Fault{FrameError} for the garbage",
        format!(
            "answers to {:?} (sent {counters:?}); Fault{{FrameError}} {}",
            answered,
            if fault { "seen" } else { "not seen" }
        ),
        answered == counters && fault,
    );
    d.log.clear();
    Ok(())
}

// ----- Start At, edges, sampling, Stop (README "Behaviour and timing") ---------------

fn batches(log: &[crate::Received]) -> Vec<&SampleBatch> {
    log.iter()
        .filter_map(|r| match &r.msg {
            UnitMsg::SampleBatch(b) => Some(b),
            _ => None,
        })
        .collect()
}

async fn start_at<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let config = base_config(caps, 0);
    let ids = [
        "start_at.armed",
        "start_at.edges",
        "sampling.period",
        "sampling.batches",
        "sampling.count",
        "stop.ack",
        "stop.quiet",
    ];
    let Ok(s) = enter(d, Setup::Configured, &config).await? else {
        for id in ids {
            d.record(
                id,
                "Start{At} run",
                "a run",
                "could not configure the unit first",
                false,
            );
        }
        return Ok(());
    };
    let n = config.sequence.len() as u64;
    let step = u64::from(config.step_period_us);
    let t0 = s.t_unit.0 + 200_000;
    let duration = 2 * n * step;
    let t_cut = t0 + duration;
    d.log.clear();
    let got = d
        .request(&HostMsg::Start {
            start: StartTime::At(UnitMicros(t0)),
        })
        .await?;
    let armed = d.heartbeat().await?;
    let want = Want::Ack(CommandKind::Start);
    d.record(
        ids[0],
        "Start{At(now + 200 ms)}, then Heartbeat",
        format!("{want}; Armed before t0"),
        format!(
            "{}; {}",
            show_answer(got.as_ref()),
            armed.map_or("no Status".into(), |s| format!(
                "{:?} at t0 − {} µs",
                s.state,
                t0 as i64 - s.t_unit.0 as i64
            ))
        ),
        want.matches(got.as_ref())
            && armed.is_some_and(|s| s.state == RunState::Armed || s.t_unit.0 >= t0),
    );
    // Wait (heartbeating) until the unit clock is well past the end of two cycles.
    let give_up =
        Instant::now() + Duration::from_micros(duration + 200_000) + Duration::from_secs(5);
    loop {
        sleep(Duration::from_millis(50)).await;
        let now = d.heartbeat().await?;
        if now.is_some_and(|s| s.t_unit.0 >= t_cut + 2 * step) || Instant::now() >= give_up {
            break;
        }
    }
    let got = d.request(&HostMsg::Stop).await?;
    let stop_at = d.log.len();
    let after = d.heartbeat().await?;
    d.listen(Duration::from_micros(3 * step)).await?;
    let want = Want::Ack(CommandKind::Stop);
    d.record(
        ids[5],
        "Stop while Running",
        format!("{want}; then Idle"),
        format!(
            "{}; then {}",
            show_answer(got.as_ref()),
            after.map_or("no Status".into(), |s| format!("{:?}", s.state))
        ),
        want.matches(got.as_ref()) && after.is_some_and(|s| s.state == RunState::Idle),
    );
    let (before_stop, after_stop) = d.log.split_at(stop_at.min(d.log.len()));
    let late_edges = after_stop
        .iter()
        .filter(|r| matches!(r.msg, UnitMsg::StepEvent { step_index, .. } if step_index != 255))
        .count();
    let late_batches = batches(after_stop).len();
    let quiet = (late_edges, late_batches);
    // Edges.
    let period_us = batches(before_stop)
        .first()
        .map_or(1e6 / f64::from(config.sample_rate_hz), |b| {
            f64::from(b.sample_period_us)
        });
    let edges = edge_problems(before_stop, &config, t0, t_cut, period_us);
    let sampling = sampling_problems(before_stop, &config, t0, t_cut);
    d.record(
        ids[1],
        format!("sequence edges of 2 cycles from t0 ({n} steps of {} ms)", step / 1000),
        "every edge k of cycle c once, in order, lines from the table, t_edge_us − (t0 + (c·N + k)·step) in [0, one sample period]",
        text(&edges),
        edges.is_ok(),
    );
    let [period, batch, count] = sampling;
    d.record(
        ids[2],
        format!("sample_period_us at {} Hz", config.sample_rate_hz),
        format!(
            "≈ {:.0} µs (within 1 %)",
            1e6 / f64::from(config.sample_rate_hz)
        ),
        text(&period),
        period.is_ok(),
    );
    d.record(
        ids[3],
        format!("batches of {} samples × {} channels", config.samples_per_batch, config.channel_mask.channel_count()),
        "sequence 0, 1, 2, … contiguous; full batches; t_first contiguous; first sample within one period after t0",
        text(&batch),
        batch.is_ok(),
    );
    d.record(
        ids[4],
        format!("samples in [t0, t0 + {} ms)", duration / 1000),
        format!(
            "rate × duration = {} (± 1)",
            (duration as f64 * 1e-6 * f64::from(config.sample_rate_hz)).round()
        ),
        text(&count),
        count.is_ok(),
    );
    d.record(
        ids[6],
        "messages in the 3 step periods after Ack{Stop}",
        "no sequence StepEvent, at most one (partial) SampleBatch",
        format!("{} sequence StepEvents, {} SampleBatches", quiet.0, quiet.1),
        quiet.0 == 0 && quiet.1 <= 1,
    );
    d.log.clear();
    Ok(())
}

fn edge_problems(
    log: &[crate::Received],
    config: &UnitConfig,
    t0: u64,
    t_cut: u64,
    period_us: f64,
) -> Result<String, String> {
    let n = config.sequence.len() as u64;
    let step = u64::from(config.step_period_us);
    let events: Vec<(u8, u32, u64, LineStates)> = log
        .iter()
        .filter_map(|r| match r.msg {
            UnitMsg::StepEvent {
                step_index,
                cycle_index,
                t_edge_us,
                lines,
            } if step_index != 255 => Some((step_index, cycle_index, t_edge_us.0, lines)),
            _ => None,
        })
        .collect();
    let expected: Vec<u64> = (0..).take_while(|j| t0 + j * step < t_cut).collect();
    let mut worst: u64 = 0;
    for &j in &expected {
        let (k, c) = ((j % n) as u8, (j / n) as u32);
        let due = t0 + j * step;
        let Some(&(_, _, t, lines)) = events.iter().find(|e| e.0 == k && e.1 == c) else {
            return Err(format!(
                "no StepEvent for step {k} of cycle {c} (due at {due} µs); {} events",
                events.len()
            ));
        };
        if Some(&lines) != config.sequence.get(usize::from(k)) {
            return Err(format!(
                "step {k} of cycle {c}: lines {lines:?}, not the table's"
            ));
        }
        if t < due || (t - due) as f64 > period_us {
            return Err(format!(
                "step {k} of cycle {c}: t_edge_us {t}, due {due} ({:+} µs; one sample period {period_us:.0} µs)",
                t as i64 - due as i64
            ));
        }
        worst = worst.max(t - due);
    }
    let in_order = events
        .windows(2)
        .all(|w| (w[0].1, w[0].0) < (w[1].1, w[1].0) && w[0].2 <= w[1].2);
    if !in_order {
        return Err("StepEvents out of order or repeated".into());
    }
    Ok(format!(
        "{} edges, latest {worst} µs after due",
        expected.len()
    ))
}

fn sampling_problems(
    log: &[crate::Received],
    config: &UnitConfig,
    t0: u64,
    t_cut: u64,
) -> [Result<String, String>; 3] {
    let b = batches(log);
    if b.is_empty() {
        let none = Err("no SampleBatch".to_string());
        return [none.clone(), none.clone(), none];
    }
    let nominal = 1e6 / f64::from(config.sample_rate_hz);
    let p = b[0].sample_period_us;
    let tol = (nominal * 0.01).max(1.0);
    let period = if b.iter().any(|x| x.sample_period_us != p) {
        Err("sample_period_us changes between batches".to_string())
    } else if (f64::from(p) - nominal).abs() > tol {
        Err(format!("{p} µs"))
    } else {
        Ok(format!("{p} µs"))
    };
    let channels = config.channel_mask.channel_count();
    let full = usize::from(channels) * usize::from(config.samples_per_batch);
    let batch = (|| {
        let first = b[0].t_first_us.0;
        if first < t0 || first > t0 + u64::from(p) {
            return Err(format!("first sample at {first} µs, t0 {t0} µs"));
        }
        for (i, x) in b.iter().enumerate() {
            if x.sequence != i as u32 {
                return Err(format!("batch {i} has sequence {}", x.sequence));
            }
            if x.channel_count != channels {
                return Err(format!("batch {i}: channel_count {}", x.channel_count));
            }
            let last = i + 1 == b.len();
            if x.counts.len() % usize::from(channels.max(1)) != 0
                || (!last && x.counts.len() != full)
            {
                return Err(format!(
                    "batch {i}: {} counts, {full} expected",
                    x.counts.len()
                ));
            }
            if let Some(next) = b.get(i + 1) {
                let samples = (x.counts.len() / usize::from(channels.max(1))) as u64;
                let want = x.t_first_us.0 + samples * u64::from(x.sample_period_us);
                if next.t_first_us.0 != want {
                    return Err(format!(
                        "batch {}: t_first_us {}, {want} expected (contiguous)",
                        i + 1,
                        next.t_first_us.0
                    ));
                }
            }
        }
        Ok(format!("{} batches, sequence 0…{}", b.len(), b.len() - 1))
    })();
    let samples: u64 = b
        .iter()
        .map(|x| {
            let k = (x.counts.len() / usize::from(channels.max(1))) as u64;
            (0..k)
                .filter(|i| {
                    let t = x.t_first_us.0 + i * u64::from(x.sample_period_us);
                    t >= t0 && t < t_cut
                })
                .count() as u64
        })
        .sum();
    let want = ((t_cut - t0) as f64 * 1e-6 * f64::from(config.sample_rate_hz)).round();
    let count = if (samples as f64 - want).abs() <= 1.0 {
        Ok(format!("{samples}"))
    } else {
        Err(format!("{samples}"))
    };
    [period, batch, count]
}

// ----- Watchdog (README "Behaviour and timing", Watchdog) -----------------------------

async fn watchdog<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let config = base_config(caps, WATCHDOG_MS);
    let timeout_us = u64::from(WATCHDOG_MS) * 1000;
    let tol_us = (timeout_us / 20).max(20_000);
    let expected_fire = format!(
        "Fault{{WatchdogVent, 0}} {}…{} ms after the last Heartbeat's Status",
        WATCHDOG_MS,
        (timeout_us + tol_us) / 1000
    );
    let ids = [
        "watchdog.kept_alive",
        "watchdog.fires",
        "watchdog.vented",
        "watchdog.rearm",
    ];
    let _ = d.request(&HostMsg::Vent).await?;
    let configured = d.request(&HostMsg::Configure(config.clone())).await?;
    let started = d
        .request(&HostMsg::Start {
            start: StartTime::Now,
        })
        .await?;
    if !Want::Ack(CommandKind::Configure).matches(configured.as_ref())
        || !Want::Ack(CommandKind::Start).matches(started.as_ref())
    {
        for id in ids {
            d.record(
                id,
                "watchdog",
                "a run with the watchdog",
                "Configure or Start refused",
                false,
            );
        }
        return Ok(());
    }
    d.log.clear();
    // Kept alive by heartbeats every timeout / 3.
    let keep = Duration::from_micros(timeout_us / 3);
    let mut last = None;
    for _ in 0..9 {
        sleep(keep).await;
        last = d.heartbeat().await?;
    }
    let vented_early = d.log.iter().any(|r| {
        matches!(
            r.msg,
            UnitMsg::Fault {
                code: FaultCode::WatchdogVent,
                ..
            }
        )
    });
    d.record(
        ids[0],
        format!(
            "Heartbeat every {} ms for {} ms while Running",
            timeout_us / 3000,
            3 * timeout_us / 1000
        ),
        "no Fault{WatchdogVent}; still Running",
        format!(
            "{}; {}",
            if vented_early {
                "Fault{WatchdogVent}"
            } else {
                "no fault"
            },
            last.map_or("no Status".into(), |s| format!("{:?}", s.state))
        ),
        !vented_early && last.is_some_and(|s| s.state == RunState::Running),
    );
    // A queued command, which the vent must clear; then silence.
    let got = d
        .request(&HostMsg::ScheduleLines {
            at_us: UnitMicros(last.map_or(0, |s| s.t_unit.0) + FAR_US),
            lines: LineStates::VENTED,
        })
        .await?;
    let queued_ok = Want::Ack(CommandKind::ScheduleLines).matches(got.as_ref());
    let fired = silence(d, timeout_us, tol_us).await?;
    d.record(
        ids[1],
        format!("silence after a Heartbeat, heartbeat_timeout_ms {WATCHDOG_MS}"),
        expected_fire.clone(),
        text(&fired),
        fired.is_ok(),
    );
    let fault_at = d.log.iter().position(|r| {
        matches!(
            r.msg,
            UnitMsg::Fault {
                code: FaultCode::WatchdogVent,
                ..
            }
        )
    });
    d.listen(Duration::from_micros(3 * u64::from(config.step_period_us)))
        .await?;
    let status = d.heartbeat().await?;
    let vent_edge = d.log.iter().any(|r| {
        matches!(r.msg, UnitMsg::StepEvent { step_index: 255, lines, .. } if lines == LineStates::VENTED)
    });
    let (after_edges, after_batches) = fault_at.map_or((0, 0), |i| {
        let rest = d.log.get(i + 1..).unwrap_or(&[]);
        (
            rest.iter()
                .filter(
                    |r| matches!(r.msg, UnitMsg::StepEvent { step_index, .. } if step_index != 255),
                )
                .count(),
            batches(rest).len(),
        )
    });
    d.record(
        ids[2],
        "after the watchdog fired",
        "StepEvent{255, all Vented}; Status Vented, queued_commands 0; no sequence edge, at most one partial batch after the fault",
        format!(
            "vent edge {}; {}; {after_edges} sequence edges, {after_batches} batches after the fault{}",
            if vent_edge { "seen" } else { "not seen" },
            status.map_or("no Status".into(), |s| format!("{:?}, queued_commands {}", s.state, s.queued)),
            if queued_ok { "" } else { " (the ScheduleLines was refused)" }
        ),
        fault_at.is_some()
            && vent_edge
            && status.is_some_and(|s| s.state == RunState::Vented && s.queued == 0)
            && after_edges == 0
            && after_batches <= 1,
    );
    // Re-arm: Configure again, heartbeats keep it, silence fires it again.
    d.log.clear();
    let configured = d.request(&HostMsg::Configure(config.clone())).await?;
    let mut last = None;
    for _ in 0..6 {
        sleep(keep).await;
        last = d.heartbeat().await?;
    }
    let early = d.log.iter().any(|r| {
        matches!(
            r.msg,
            UnitMsg::Fault {
                code: FaultCode::WatchdogVent,
                ..
            }
        )
    });
    let fired = silence(d, timeout_us, tol_us).await?;
    d.record(
        ids[3],
        "Configure after the vent, heartbeats for 2 timeouts, then silence",
        format!("Ack{{Configure}}; Idle, no fault while heartbeating; then {expected_fire}"),
        format!(
            "{}; {}, {}; then {}",
            show_answer(configured.as_ref()),
            last.map_or("no Status".into(), |s| format!("{:?}", s.state)),
            if early {
                "fault while heartbeating"
            } else {
                "no fault while heartbeating"
            },
            text(&fired)
        ),
        Want::Ack(CommandKind::Configure).matches(configured.as_ref())
            && last.is_some_and(|s| s.state == RunState::Idle)
            && !early
            && fired.is_ok(),
    );
    d.log.clear();
    Ok(())
}

/// A Heartbeat, then silence until `Fault{WatchdogVent}` (or the timeout + 1 s): whether
/// it came in time on the unit clock.
async fn silence<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    timeout_us: u64,
    tol_us: u64,
) -> Result<Result<String, String>, LinkError> {
    let Some(last) = d.heartbeat().await? else {
        return Ok(Err("no Status to the last Heartbeat".into()));
    };
    let wait = Duration::from_micros(timeout_us + tol_us) + Duration::from_secs(1);
    let fault = d
        .wait_for(wait, |m| {
            matches!(
                m,
                UnitMsg::Fault {
                    code: FaultCode::WatchdogVent,
                    ..
                }
            )
        })
        .await?;
    Ok(match fault.map(|r| r.msg) {
        Some(UnitMsg::Fault {
            t_unit_us, detail, ..
        }) => {
            let dt = t_unit_us.0 as i64 - last.t_unit.0 as i64;
            let text = format!(
                "Fault{{WatchdogVent, {detail}}} {:.1} ms after",
                dt as f64 / 1000.0
            );
            if detail == 0 && dt >= timeout_us as i64 && dt <= (timeout_us + tol_us) as i64 {
                Ok(text)
            } else {
                Err(text)
            }
        }
        _ => Err(format!(
            "no Fault{{WatchdogVent}} in {} ms",
            wait.as_millis()
        )),
    })
}

fn text(r: &Result<String, String>) -> String {
    match r {
        Ok(s) | Err(s) => s.clone(),
    }
}

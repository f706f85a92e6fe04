//! Host tests of the core against the spec's rules (firmware-protocol/README.md,
//! "Behaviour and timing"), with a board whose line channels follow the commanded lines.

use std::vec::Vec;

use firmware_protocol::{
    Capabilities, ChannelMask, CommandKind, FaultCode, FirmwareVersion, HostMsg, LineState,
    LineStates, NackReason, RunState, StartTime, UnitConfig, UnitMicros, UnitMsg,
};

use super::{
    spec_line_counts, Board, Counts, Injected, PlannedOutput, UnitCore, UnitIdentity,
    EDGE_STEP_INDEX_COMMAND,
};

const H: LineState = LineState::High;
const L: LineState = LineState::Low;
const V: LineState = LineState::Vented;

fn ls(v1: LineState, c: LineState, v2: LineState) -> LineStates {
    LineStates { v1, c, v2 }
}

/// Valves and an ADC: line channels read the spec transfer of ±p0 per commanded state
/// (plus `extra_pa` on line C), sensor channels a ramp, so batches are distinguishable.
#[derive(Default, Clone)]
struct TestBoard {
    edges: Vec<(u64, LineStates)>,
    samples: Vec<u64>,
    lines: Option<LineStates>,
    p0_pa: [i32; 3],
    extra_pa: i64,
    /// The board applies every edge this much late (a slow firmware).
    lateness_us: u64,
    sampling: Vec<Option<u64>>,
}

impl Board for TestBoard {
    fn set_lines(&mut self, due: UnitMicros, lines: LineStates) -> UnitMicros {
        self.edges.push((due.0, lines));
        self.lines = Some(lines);
        UnitMicros(due.0 + self.lateness_us)
    }

    fn sample(&mut self, t: UnitMicros) -> Counts {
        self.samples.push(t.0);
        let lines = self.lines.unwrap_or(LineStates::VENTED);
        let p = |s: LineState, p0: i32| match s {
            LineState::High => i64::from(p0),
            LineState::Low => -i64::from(p0),
            LineState::Vented => 0,
        };
        let ramp = (t.0 / 1000 % 4096) as u16;
        [
            ramp,
            4095 - ramp,
            spec_line_counts(p(lines.v1, self.p0_pa[0]), 12),
            spec_line_counts(p(lines.c, self.p0_pa[1]) + self.extra_pa, 12),
            spec_line_counts(p(lines.v2, self.p0_pa[2]), 12),
        ]
    }

    fn configured(&mut self, _now: UnitMicros, config: &UnitConfig, _period: u32) {
        self.p0_pa = config.p0_pa;
    }

    fn sampling(&mut self, t0: Option<UnitMicros>) {
        self.sampling.push(t0.map(|t| t.0));
    }
}

fn identity() -> UnitIdentity {
    UnitIdentity {
        capabilities: Capabilities {
            channel_count: 5,
            adc_bits: 12,
            max_sample_rate_hz: 10_000,
            max_sequence_steps: 16,
            schedule_queue_len: 4,
            has_can: false,
            has_serial: true,
            has_line_pressure_sensors: true,
        },
        firmware_version: FirmwareVersion {
            major: 0,
            minor: 1,
            patch: 0,
        },
        hardware_max_pa: 80_000,
    }
}

fn config() -> UnitConfig {
    let mut sequence = heapless::Vec::new();
    for s in [ls(H, L, L), ls(H, H, L), ls(L, H, L)] {
        sequence.push(s).unwrap();
    }
    UnitConfig {
        p0_pa: [20_000; 3],
        pressure_limit_pa: 40_000,
        sample_rate_hz: 1000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 20,
        sequence,
        step_period_us: 50_000,
        heartbeat_timeout_ms: 500,
    }
}

#[derive(Clone)]
struct Rig {
    core: UnitCore,
    board: TestBoard,
    out: Vec<UnitMsg>,
}

impl Rig {
    fn new() -> Self {
        Rig {
            core: UnitCore::new(identity(), UnitMicros(1_000)).unwrap(),
            board: TestBoard::default(),
            out: Vec::new(),
        }
    }

    fn send(&mut self, t: u64, msg: HostMsg) -> Vec<UnitMsg> {
        let mut out = Vec::new();
        self.core
            .on_message(UnitMicros(t), &msg, &mut self.board, &mut |m| out.push(m));
        self.out.extend(out.iter().cloned());
        out
    }

    fn advance(&mut self, t: u64) -> Vec<UnitMsg> {
        let mut out = Vec::new();
        self.core
            .advance(UnitMicros(t), &mut self.board, &mut |m| out.push(m));
        self.out.extend(out.iter().cloned());
        out
    }

    fn configured(t: u64) -> Self {
        let mut rig = Rig::new();
        assert_eq!(
            rig.send(t, HostMsg::Configure(config())),
            [ack(CommandKind::Configure)]
        );
        rig
    }
}

fn ack(command: CommandKind) -> UnitMsg {
    UnitMsg::Ack { command }
}

fn nack(command: CommandKind, reason: NackReason) -> UnitMsg {
    UnitMsg::Nack { command, reason }
}

fn step_events(msgs: &[UnitMsg]) -> Vec<(u8, u32, u64, LineStates)> {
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

fn batches(msgs: &[UnitMsg]) -> Vec<&firmware_protocol::SampleBatch> {
    msgs.iter()
        .filter_map(|m| match m {
            UnitMsg::SampleBatch(b) => Some(b),
            _ => None,
        })
        .collect()
}

fn faults(msgs: &[UnitMsg]) -> Vec<(FaultCode, u8)> {
    msgs.iter()
        .filter_map(|m| match m {
            UnitMsg::Fault { code, detail, .. } => Some((*code, *detail)),
            _ => None,
        })
        .collect()
}

#[test]
fn boots_unconfigured_and_refuses_what_needs_a_configuration() {
    let mut rig = Rig::new();
    assert_eq!(rig.core.state(), RunState::Unconfigured);
    assert_eq!(
        rig.send(
            2_000,
            HostMsg::Start {
                start: StartTime::Now
            }
        ),
        [nack(CommandKind::Start, NackReason::NotConfigured)]
    );
    assert_eq!(
        rig.send(
            3_000,
            HostMsg::ScheduleLines {
                at_us: UnitMicros(1),
                lines: LineStates::VENTED
            }
        ),
        [nack(CommandKind::ScheduleLines, NackReason::NotConfigured)],
        "NotConfigured comes before ScheduleInPast"
    );
    assert_eq!(
        rig.send(4_000, HostMsg::SetLinesNow { lines: ls(H, H, H) }),
        [nack(CommandKind::SetLinesNow, NackReason::NotConfigured)]
    );
    assert!(
        rig.board.edges.is_empty(),
        "a Nack must not change anything"
    );
    assert_eq!(
        rig.send(
            5_000,
            HostMsg::Hello {
                protocol_version: 2
            }
        ),
        [nack(CommandKind::Hello, NackReason::UnsupportedVersion)]
    );
    let reply = rig.send(
        6_000,
        HostMsg::Hello {
            protocol_version: 1,
        },
    );
    assert!(
        matches!(reply.as_slice(), [UnitMsg::HelloReply { protocol_version: 1, capabilities, .. }] if *capabilities == identity().capabilities)
    );
}

#[test]
fn configure_nack_reasons_follow_the_spec_order() {
    let mut rig = Rig::new();
    let cases: Vec<(&str, UnitConfig, NackReason)> = {
        let mut v = Vec::new();
        let mut c = config();
        c.channel_mask = ChannelMask(0);
        c.p0_pa = [50_000; 3];
        v.push((
            "empty mask and p0 above the limit",
            c,
            NackReason::InvalidConfig,
        ));
        let mut c = config();
        c.p0_pa = [-50_000, 0, 0];
        v.push(("negative p0 beyond the limit", c, NackReason::InvalidConfig));
        let mut c = config();
        c.sample_rate_hz = 20_000;
        c.p0_pa = [90_000; 3];
        c.pressure_limit_pa = 100_000;
        v.push((
            "rate above max and p0 above hardware",
            c,
            NackReason::InvalidConfig,
        ));
        let mut c = config();
        c.p0_pa = [90_000; 3];
        c.pressure_limit_pa = 100_000;
        v.push((
            "p0 above what the hardware drives",
            c,
            NackReason::PressureLimit,
        ));
        let mut c = config();
        c.p0_pa = [40_001, 0, 0];
        v.push(("p0 above the limit", c, NackReason::PressureLimit));
        v
    };
    for (what, c, reason) in cases {
        assert_eq!(
            rig.send(10_000, HostMsg::Configure(c)),
            [nack(CommandKind::Configure, reason)],
            "{what}"
        );
        assert_eq!(rig.core.state(), RunState::Unconfigured, "{what}");
    }
    // Busy before InvalidConfig.
    rig.send(20_000, HostMsg::Configure(config()));
    rig.send(
        21_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let mut bad = config();
    bad.step_period_us = 0;
    assert_eq!(
        rig.send(22_000, HostMsg::Configure(bad)),
        [nack(CommandKind::Configure, NackReason::Busy)]
    );
}

#[test]
fn edges_fall_on_t0_plus_k_periods_without_drift_and_samples_see_the_new_lines() {
    let mut rig = Rig::configured(10_000);
    let t0 = 1_000_000;
    assert_eq!(
        rig.send(
            20_000,
            HostMsg::Start {
                start: StartTime::At(UnitMicros(t0))
            }
        ),
        [ack(CommandKind::Start)]
    );
    assert_eq!(rig.core.state(), RunState::Armed);
    // Keep the watchdog fed with odd, irregular ticks; the schedule must not care.
    let mut t = 20_000;
    let mut hb = 0;
    while t < t0 + 3_000_000 {
        t += 7_919;
        rig.advance(t);
        if t / 100_000 != (t - 7_919) / 100_000 {
            hb += 1;
            rig.send(t, HostMsg::Heartbeat { counter: hb });
        }
    }
    let edges = step_events(&rig.out);
    assert_eq!(edges.len(), 61, "3 s of 50 ms steps, both ends included");
    for (k, &(step, cycle, t_edge, lines)) in edges.iter().enumerate() {
        let k = k as u64;
        assert_eq!(t_edge, t0 + k * 50_000, "edge {k}");
        assert_eq!(u64::from(step), k % 3);
        assert_eq!(u64::from(cycle), k / 3);
        assert_eq!(lines, config().sequence[(k % 3) as usize]);
    }
    assert_eq!(rig.core.state(), RunState::Running);
    let b = batches(&rig.out);
    assert_eq!(b.len(), 150, "3000 samples in batches of 20");
    for (i, batch) in b.iter().enumerate() {
        assert_eq!(batch.sequence, i as u32);
        assert_eq!(batch.t_first_us.0, t0 + i as u64 * 20_000);
        assert_eq!(batch.counts.len(), 100);
        assert_eq!(batch.sample_period_us, 1000);
    }
    // Sample 0 is at the first edge and sees its lines (V1 High).
    let first = &b[0].counts.as_slice()[..5];
    assert_eq!(first[2], spec_line_counts(20_000, 12));
    assert_eq!(first[3], spec_line_counts(-20_000, 12));
}

#[test]
fn stop_sends_the_partial_batch_after_its_ack_and_keeps_lines_and_queue() {
    let mut rig = Rig::configured(10_000);
    rig.send(
        20_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    rig.send(
        30_000,
        HostMsg::ScheduleLines {
            at_us: UnitMicros(900_000),
            lines: ls(V, V, H),
        },
    );
    assert_eq!(batches(&rig.advance(45_200)).len(), 1, "samples 20 … 39 ms");
    let out = rig.send(45_500, HostMsg::Stop);
    assert_eq!(out[0], ack(CommandKind::Stop));
    let b = batches(&out);
    assert_eq!(b.len(), 1, "the partial batch");
    assert_eq!(
        b[0].counts.len(),
        5 * 6,
        "samples 20 … 25 ms of the second batch"
    );
    assert_eq!(out.len(), 2, "nothing else: no vent");
    assert_eq!(rig.core.state(), RunState::Idle);
    assert_eq!(rig.core.lines(), ls(H, L, L));
    assert_eq!(rig.core.queued_commands(), 1);
    assert_eq!(rig.board.sampling, [Some(20_000), None]);
    // The queued edge still happens while Idle.
    rig.send(400_000, HostMsg::Heartbeat { counter: 1 });
    rig.send(800_000, HostMsg::Heartbeat { counter: 2 });
    let later = rig.advance(1_000_000);
    assert!(faults(&rig.out).is_empty());
    assert_eq!(
        step_events(&later),
        [(EDGE_STEP_INDEX_COMMAND, 0, 900_000, ls(V, V, H))]
    );
}

#[test]
fn watchdog_fires_once_after_the_timeout_and_vents_with_the_partial_batch_first() {
    let mut rig = Rig::configured(10_000);
    rig.send(
        20_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    rig.send(
        30_000,
        HostMsg::ScheduleLines {
            at_us: UnitMicros(5_000_000),
            lines: ls(H, H, H),
        },
    );
    let last = 100_000;
    rig.send(last, HostMsg::Heartbeat { counter: 1 });
    assert!(
        faults(&rig.advance(last + 500_000)).is_empty(),
        "not at exactly the timeout"
    );
    let out = rig.advance(last + 500_001);
    let kinds: Vec<&str> = out
        .iter()
        .map(|m| match m {
            UnitMsg::SampleBatch(_) => "batch",
            UnitMsg::StepEvent { .. } => "step",
            UnitMsg::Fault { .. } => "fault",
            _ => "other",
        })
        .collect();
    assert_eq!(kinds.last(), Some(&"fault"));
    let n = kinds.len();
    assert_eq!(&kinds[n - 3..], ["batch", "step", "fault"], "{kinds:?}");
    assert_eq!(step_events(&out).last().unwrap().3, LineStates::VENTED);
    assert_eq!(faults(&out), [(FaultCode::WatchdogVent, 0)]);
    assert_eq!(rig.core.state(), RunState::Vented);
    assert_eq!(rig.core.queued_commands(), 0);
    assert!(rig.advance(3_000_000).is_empty(), "fires once per silence");
    // The next host message re-arms it with the configuration kept.
    rig.send(3_000_000, HostMsg::Heartbeat { counter: 2 });
    assert_eq!(
        faults(&rig.advance(3_500_001)),
        [(FaultCode::WatchdogVent, 0)]
    );
}

#[test]
fn over_pressure_vents_and_names_the_line() {
    let mut rig = Rig::configured(10_000);
    rig.board.extra_pa = 30_000; // line C reads −20 kPa + 30 kPa at Low, +50 kPa at High
    rig.send(
        20_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let out = rig.advance(200_000);
    // Step 1 (t 70 ms) drives C High: 50 kPa > 40 kPa.
    assert_eq!(faults(&out), [(FaultCode::OverPressure, 1)]);
    assert_eq!(rig.core.state(), RunState::Vented);
    let edges = step_events(&rig.out);
    assert_eq!(
        edges.last().unwrap(),
        &(EDGE_STEP_INDEX_COMMAND, 0, 70_000, LineStates::VENTED)
    );
}

#[test]
fn schedule_queue_sorts_replaces_and_fills() {
    let mut rig = Rig::configured(10_000);
    for (i, at) in [400_000u64, 100_000, 300_000, 200_000]
        .into_iter()
        .enumerate()
    {
        let lines = [ls(H, V, V), ls(V, H, V), ls(V, V, H), ls(L, L, L)][i];
        assert_eq!(
            rig.send(
                20_000,
                HostMsg::ScheduleLines {
                    at_us: UnitMicros(at),
                    lines
                }
            ),
            [ack(CommandKind::ScheduleLines)]
        );
    }
    assert_eq!(
        rig.send(
            21_000,
            HostMsg::ScheduleLines {
                at_us: UnitMicros(500_000),
                lines: ls(H, H, H)
            }
        ),
        [nack(CommandKind::ScheduleLines, NackReason::QueueFull)]
    );
    assert_eq!(
        rig.send(
            21_000,
            HostMsg::ScheduleLines {
                at_us: UnitMicros(21_000),
                lines: ls(H, H, H)
            }
        ),
        [nack(CommandKind::ScheduleLines, NackReason::ScheduleInPast)],
        "ScheduleInPast comes before QueueFull"
    );
    assert_eq!(
        rig.send(
            22_000,
            HostMsg::ScheduleLines {
                at_us: UnitMicros(300_000),
                lines: ls(H, H, H)
            }
        ),
        [ack(CommandKind::ScheduleLines)],
        "same at_us replaces even when full"
    );
    let edges: Vec<(u64, LineStates)> = step_events(&rig.advance(450_000))
        .into_iter()
        .map(|(_, _, t, l)| (t, l))
        .collect();
    assert_eq!(
        edges,
        [
            (100_000, ls(V, H, V)),
            (200_000, ls(L, L, L)),
            (300_000, ls(H, H, H)),
            (400_000, ls(H, V, V)),
        ]
    );
}

#[test]
fn a_sequence_edge_and_a_scheduled_edge_at_the_same_time_apply_sequence_first() {
    let mut rig = Rig::configured(10_000);
    rig.send(
        20_000,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(100_000)),
        },
    );
    rig.send(
        21_000,
        HostMsg::ScheduleLines {
            at_us: UnitMicros(150_000),
            lines: ls(V, V, V),
        },
    );
    rig.advance(160_000);
    let edges = step_events(&rig.out);
    assert_eq!(edges[1], (1, 0, 150_000, ls(H, H, L)));
    assert_eq!(edges[2], (EDGE_STEP_INDEX_COMMAND, 0, 150_000, ls(V, V, V)));
    assert_eq!(
        rig.core.lines(),
        ls(V, V, V),
        "the host's scheduled command wins"
    );
}

#[test]
fn the_plan_names_the_next_output_change_with_both_edges_at_one_time_and_the_watchdog_vent() {
    let mut rig = Rig::configured(2_000);
    // Configured, idle, lines vented: the watchdog would change nothing.
    assert_eq!(rig.core.next_output(), None);
    rig.send(3_000, HostMsg::SetLinesNow { lines: ls(H, V, V) });
    assert_eq!(
        rig.core.next_output(),
        Some(PlannedOutput {
            due: UnitMicros(3_000 + 500_000 + 1),
            lines: LineStates::VENTED,
            edges: 1,
        })
    );
    rig.send(
        4_000,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(100_000)),
        },
    );
    let at = UnitMicros(150_000);
    rig.send(
        5_000,
        HostMsg::ScheduleLines {
            at_us: at,
            lines: ls(V, V, H),
        },
    );
    assert_eq!(
        rig.core.next_output(),
        Some(PlannedOutput {
            due: UnitMicros(100_000),
            lines: ls(H, L, L),
            edges: 1
        })
    );
    rig.advance(100_000);
    // The second sequence edge and the scheduled edge at 150 ms: the scheduled one last.
    assert_eq!(
        rig.core.next_output(),
        Some(PlannedOutput {
            due: at,
            lines: ls(V, V, H),
            edges: 2
        })
    );
}

#[test]
fn late_edges_are_reported_and_carry_the_time_the_outputs_changed() {
    let mut rig = Rig::configured(10_000);
    rig.board.lateness_us = 1_500; // more than one 1 ms sample period
    rig.send(
        20_000,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(100_000)),
        },
    );
    let out = rig.advance(100_000);
    assert_eq!(step_events(&out)[0].2, 101_500);
    assert_eq!(faults(&out), [(FaultCode::ScheduleMissed, 0)]);
    let mut rig = Rig::configured(10_000);
    rig.core.set_injected(Injected {
        edge_delay_us: 500,
        sequence_shift_us: 0,
    });
    rig.send(
        20_000,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(100_000)),
        },
    );
    let out = rig.advance(100_600);
    assert_eq!(step_events(&out)[0].2, 100_500);
    assert!(faults(&out).is_empty(), "within one sample period");
}

#[test]
fn start_is_idempotent_for_the_same_start_time_only() {
    let mut rig = Rig::configured(10_000);
    let at = StartTime::At(UnitMicros(100_000));
    rig.send(20_000, HostMsg::Start { start: at });
    assert_eq!(
        rig.send(30_000, HostMsg::Start { start: at }),
        [ack(CommandKind::Start)]
    );
    assert_eq!(
        rig.send(
            40_000,
            HostMsg::Start {
                start: StartTime::At(UnitMicros(30_000))
            }
        ),
        [nack(CommandKind::Start, NackReason::Busy)],
        "Busy comes before ScheduleInPast"
    );
    assert_eq!(
        rig.board.sampling,
        [Some(100_000)],
        "the resend started nothing"
    );
}

#[test]
fn frame_errors_are_reported_at_most_every_100_ms_and_do_not_feed_the_watchdog() {
    let mut rig = Rig::configured(10_000);
    let mut out = Vec::new();
    rig.core
        .on_frame_errors(UnitMicros(20_000), 2, &mut rig.board, &mut |m| out.push(m));
    rig.core
        .on_frame_errors(UnitMicros(30_000), 3, &mut rig.board, &mut |m| out.push(m));
    assert_eq!(faults(&out), [(FaultCode::FrameError, 2)]);
    assert_eq!(
        rig.core.next_event_due(),
        Some(UnitMicros(120_000)).min(rig.core.watchdog_deadline())
    );
    rig.core
        .advance(UnitMicros(120_000), &mut rig.board, &mut |m| out.push(m));
    assert_eq!(
        faults(&out),
        [(FaultCode::FrameError, 2), (FaultCode::FrameError, 3)]
    );
    // Configure at 10 ms armed the watchdog for 510 ms + 1 µs; frame errors did not move it.
    assert_eq!(rig.core.watchdog_deadline(), Some(UnitMicros(510_001)));
    let mut out = Vec::new();
    rig.core
        .on_unknown_command(UnitMicros(200_000), 9, &mut rig.board, &mut |m| out.push(m));
    assert_eq!(faults(&out), [(FaultCode::UnknownCommand, 9)]);
    assert_eq!(
        rig.core.watchdog_deadline(),
        Some(UnitMicros(700_001)),
        "unknown commands do"
    );
}

#[test]
fn vent_from_every_state_acks_first_and_sends_an_edge_only_if_a_line_was_not_vented() {
    let mut rig = Rig::new();
    assert_eq!(rig.send(2_000, HostMsg::Vent), [ack(CommandKind::Vent)]);
    assert_eq!(rig.core.state(), RunState::Vented);
    assert_eq!(
        rig.send(
            3_000,
            HostMsg::Start {
                start: StartTime::Now
            }
        ),
        [nack(CommandKind::Start, NackReason::NotConfigured)],
        "vented before any configuration: still unconfigured behaviour"
    );
    rig.send(4_000, HostMsg::Configure(config()));
    assert_eq!(rig.core.state(), RunState::Idle);
    rig.send(5_000, HostMsg::SetLinesNow { lines: ls(H, V, V) });
    let out = rig.send(6_000, HostMsg::Vent);
    assert_eq!(out[0], ack(CommandKind::Vent));
    assert_eq!(
        step_events(&out),
        [(EDGE_STEP_INDEX_COMMAND, 0, 6_000, LineStates::VENTED)]
    );
    // SetLinesNow in Vented changes the lines, not the state; Start leaves Vented.
    rig.send(7_000, HostMsg::SetLinesNow { lines: ls(L, V, V) });
    assert_eq!(rig.core.state(), RunState::Vented);
    let out = rig.send(
        8_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    assert_eq!(out[0], ack(CommandKind::Start));
    assert_eq!(rig.core.state(), RunState::Running);
}

#[test]
fn long_batches_of_48_samples_fill_240_counts() {
    let mut rig = Rig::new();
    let mut c = config();
    c.samples_per_batch = 48;
    c.sample_rate_hz = 10_000;
    rig.send(2_000, HostMsg::Configure(c));
    rig.send(
        3_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    for (hb, t) in (3_000..=203_000).step_by(50_000).enumerate() {
        rig.send(t, HostMsg::Heartbeat { counter: hb as u32 });
    }
    let b = batches(&rig.out);
    assert_eq!(b.len(), 2000 / 48);
    assert!(b
        .iter()
        .all(|b| b.counts.len() == 240 && b.sample_period_us == 100));
    for pair in b.windows(2) {
        assert_eq!(pair[1].t_first_us.0, pair[0].t_first_us.0 + 4_800);
    }
}

#[test]
fn spec_line_transfer_is_mid_scale_at_zero_and_clamped() {
    assert_eq!(spec_line_counts(0, 12), 2048); // round(0.5 · 4095) = 2047.5 → 2048
    assert_eq!(spec_line_counts(100_000, 12), 3686); // 0.9 · 4095 = 3685.5
    assert_eq!(spec_line_counts(-100_000, 12), 410); // 0.1 · 4095 = 409.5
    assert_eq!(spec_line_counts(-1_000_000, 12), 0);
    assert_eq!(spec_line_counts(1_000_000, 16), 65_535);
}

#[test]
fn refuses_capabilities_out_of_range() {
    let mut id = identity();
    id.capabilities.channel_count = 3;
    assert!(UnitCore::new(id, UnitMicros(0)).is_err());
    let mut id = identity();
    id.capabilities.schedule_queue_len = 65;
    assert!(UnitCore::new(id, UnitMicros(0)).is_err());
}

#[test]
fn the_reference_identity_is_taken_and_reported_at_its_rate() {
    for rate_hz in [8_000, 10_000] {
        let id = UnitIdentity::reference(rate_hz);
        let core = UnitCore::new(id, UnitMicros(0)).unwrap();
        let caps = core.identity().capabilities;
        assert_eq!(caps.max_sample_rate_hz, rate_hz);
        assert_eq!((caps.channel_count, caps.adc_bits), (5, 12));
        assert!(caps.has_line_pressure_sensors && caps.has_serial && !caps.has_can);
        assert_eq!(core.identity().hardware_max_pa, 100_000);
    }
    // Out of range, it is refused as any identity is.
    assert!(UnitCore::new(UnitIdentity::reference(0), UnitMicros(0)).is_err());
}

mod properties {
    //! Any sequence of host messages at any times: no panic, exactly one answer per message
    //! (and it comes first), nothing answer-like unprompted, StepEvent times never go
    //! backwards, every batch well formed.
    use super::*;
    use proptest::prelude::*;

    fn any_lines() -> impl Strategy<Value = LineStates> {
        let s = prop_oneof![Just(H), Just(L), Just(V)];
        (s.clone(), s.clone(), s).prop_map(|(v1, c, v2)| LineStates { v1, c, v2 })
    }

    fn any_config() -> impl Strategy<Value = UnitConfig> {
        (
            prop_oneof![Just(20_000), Just(-1), Just(50_000)],
            prop_oneof![Just(1_000u32), Just(0), Just(20_000), Just(3_333)],
            prop_oneof![Just(0x1Fu8), Just(0x03), Just(0), Just(0x80)],
            prop_oneof![Just(20u16), Just(48), Just(0), Just(49)],
            0usize..5,
            prop_oneof![Just(10_000u32), Just(0), Just(7_777)],
            prop_oneof![Just(0u32), Just(50), Just(500)],
        )
            .prop_map(|(p0, rate, mask, per_batch, steps, period, timeout)| {
                let mut c = config();
                c.p0_pa = [p0, 20_000, 20_000];
                c.sample_rate_hz = rate;
                c.channel_mask = ChannelMask(mask);
                c.samples_per_batch = per_batch;
                c.sequence.truncate(steps);
                c.step_period_us = period;
                c.heartbeat_timeout_ms = timeout;
                c
            })
    }

    fn any_msg() -> impl Strategy<Value = HostMsg> {
        prop_oneof![
            (0u16..3).prop_map(|v| HostMsg::Hello {
                protocol_version: v
            }),
            any_config().prop_map(HostMsg::Configure),
            (0u64..3_000_000, any_lines()).prop_map(|(t, lines)| HostMsg::ScheduleLines {
                at_us: UnitMicros(t),
                lines
            }),
            any_lines().prop_map(|lines| HostMsg::SetLinesNow { lines }),
            Just(HostMsg::Start {
                start: StartTime::Now
            }),
            (0u64..3_000_000).prop_map(|t| HostMsg::Start {
                start: StartTime::At(UnitMicros(t))
            }),
            Just(HostMsg::Stop),
            Just(HostMsg::Vent),
            any::<u32>().prop_map(|counter| HostMsg::Heartbeat { counter }),
        ]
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

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        #[test]
        fn one_answer_per_message_and_ordered_output(
            steps in proptest::collection::vec((0u64..60_000, any_msg()), 1..60)
        ) {
            let mut rig = Rig::new();
            let mut t = 1_000;
            let mut last_edge = 0;
            for (dt, msg) in steps {
                t += dt;
                // Time passes first (what the unit does by itself), then the message.
                for m in rig.advance(t) {
                    prop_assert!(!is_answer(&m), "unprompted {m:?}");
                }
                let out = rig.send(t, msg.clone());
                prop_assert_eq!(out.iter().filter(|m| is_answer(m)).count(), 1, "{:?} → {:?}", msg, out);
                prop_assert!(is_answer(&out[0]), "{:?} → {:?}", msg, out);
            }
            for m in &rig.out {
                if let UnitMsg::StepEvent { t_edge_us, .. } = m {
                    prop_assert!(t_edge_us.0 >= last_edge);
                    last_edge = t_edge_us.0;
                }
                if let UnitMsg::SampleBatch(b) = m {
                    prop_assert!(b.is_well_formed());
                    prop_assert!(b.counts.len() <= 240);
                }
            }
        }

        /// After any message, the planned output change (what a firmware arms its timer
        /// compare with) is exactly what the core then does by itself: no output change
        /// before it, `edges` changes at its due time ending at its lines, and none at all
        /// when there is no plan. (The over-pressure vent is outside the plan; this board's
        /// line pressures stay within the limit.)
        #[test]
        fn the_planned_output_is_what_the_core_then_does(
            steps in proptest::collection::vec((0u64..60_000, any_msg()), 1..40)
        ) {
            let mut rig = Rig::new();
            let mut t = 1_000;
            for (dt, msg) in steps {
                t += dt;
                rig.advance(t);
                rig.send(t, msg);
                let plan = rig.core.next_output();
                let mut ahead = rig.clone();
                let before = ahead.board.edges.len();
                let horizon = plan.map_or(t + 3_000_000, |p| p.due.0);
                let out = ahead.advance(horizon);
                prop_assert!(faults(&out).iter().all(|(c, _)| *c != FaultCode::OverPressure));
                let edges = &ahead.board.edges[before..];
                match plan {
                    None => prop_assert!(edges.is_empty(), "no plan, but {edges:?}"),
                    Some(PlannedOutput { due, lines, edges: n }) => {
                        prop_assert!(due.0 > t || (due.0 == t && n > 0));
                        prop_assert_eq!(edges.len(), usize::from(n), "{:?} → {:?}", plan, edges);
                        prop_assert!(edges.iter().all(|(at, _)| *at == due.0), "{:?} → {:?}", plan, edges);
                        prop_assert_eq!(edges.last().map(|e| e.1), Some(lines));
                    }
                }
            }
        }
    }
}

//! Shared test fixtures: one example message of every kind and proptest
//! strategies for arbitrary messages.
#![allow(dead_code)]

pub mod can_expect;

use firmware_protocol::*;
use proptest::prelude::*;

/// The 6-step peristaltic sequence used in examples.
pub fn six_step_sequence() -> heapless::Vec<LineStates, MAX_SEQUENCE_STEPS> {
    use LineState::{High as H, Low as L};
    let steps = [
        (H, L, L),
        (H, H, L),
        (L, H, L),
        (L, H, H),
        (L, L, H),
        (H, L, H),
    ];
    let mut v = heapless::Vec::new();
    for (v1, c, v2) in steps {
        v.push(LineStates { v1, c, v2 }).unwrap();
    }
    v
}

pub fn example_config() -> UnitConfig {
    UnitConfig {
        p0_pa: [20_000, 20_000, 20_000],
        pressure_limit_pa: 40_000,
        sample_rate_hz: 1_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 20,
        sequence: six_step_sequence(),
        step_period_us: 50_000,
        heartbeat_timeout_ms: 500,
    }
}

pub fn example_lines() -> LineStates {
    LineStates {
        v1: LineState::High,
        c: LineState::Low,
        v2: LineState::Vented,
    }
}

/// (name, message) for every host message kind.
pub fn host_examples() -> Vec<(&'static str, HostMsg)> {
    vec![
        (
            "Hello",
            HostMsg::Hello {
                protocol_version: PROTOCOL_VERSION,
            },
        ),
        ("Configure", HostMsg::Configure(example_config())),
        (
            "ScheduleLines",
            HostMsg::ScheduleLines {
                at_us: UnitMicros(1_000_000),
                lines: example_lines(),
            },
        ),
        (
            "SetLinesNow",
            HostMsg::SetLinesNow {
                lines: LineStates::VENTED,
            },
        ),
        (
            "Start(Now)",
            HostMsg::Start {
                start: StartTime::Now,
            },
        ),
        (
            "Start(At)",
            HostMsg::Start {
                start: StartTime::At(UnitMicros(2_000_000)),
            },
        ),
        ("Stop", HostMsg::Stop),
        ("Vent", HostMsg::Vent),
        ("Heartbeat", HostMsg::Heartbeat { counter: 42 }),
    ]
}

pub fn example_capabilities() -> Capabilities {
    Capabilities {
        channel_count: 5,
        adc_bits: 12,
        max_sample_rate_hz: 10_000,
        max_sequence_steps: 16,
        schedule_queue_len: 8,
        has_can: true,
        has_serial: true,
        has_line_pressure_sensors: true,
    }
}

/// (name, message) for every unit message kind.
pub fn unit_examples() -> Vec<(&'static str, UnitMsg)> {
    vec![
        (
            "HelloReply",
            UnitMsg::HelloReply {
                protocol_version: PROTOCOL_VERSION,
                firmware_version: FirmwareVersion {
                    major: 0,
                    minor: 1,
                    patch: 0,
                },
                capabilities: example_capabilities(),
            },
        ),
        (
            "SampleBatch",
            UnitMsg::SampleBatch(SampleBatch {
                t_first_us: UnitMicros(1_000_000),
                sample_period_us: 1_000,
                sequence: 7,
                channel_count: 2,
                counts: SampleCounts::from_slice(&[0x0123, 0x0456, 0x0789, 0x0abc]).unwrap(),
            }),
        ),
        (
            "StepEvent",
            UnitMsg::StepEvent {
                step_index: 2,
                cycle_index: 3,
                t_edge_us: UnitMicros(1_050_000),
                lines: example_lines(),
            },
        ),
        (
            "Status",
            UnitMsg::Status {
                t_unit_us: UnitMicros(1_234_567),
                state: RunState::Running,
                heartbeat_counter: 42,
                queued_commands: 1,
            },
        ),
        (
            "Fault",
            UnitMsg::Fault {
                t_unit_us: UnitMicros(5_000_000),
                code: FaultCode::WatchdogVent,
                detail: 0,
            },
        ),
        (
            "Ack",
            UnitMsg::Ack {
                command: CommandKind::Configure,
            },
        ),
        (
            "Nack",
            UnitMsg::Nack {
                command: CommandKind::Start,
                reason: NackReason::NotConfigured,
            },
        ),
    ]
}

/// A realistic batch: 5 channels × `samples` samples of 12-bit counts.
pub fn realistic_batch(samples: usize) -> UnitMsg {
    let mut counts = SampleCounts::new();
    for i in 0..samples * 5 {
        counts.push(((i * 37 + 2048) % 4096) as u16).unwrap();
    }
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(3_600_000_000),
        sample_period_us: 1_000,
        sequence: 123_456,
        channel_count: 5,
        counts,
    })
}

pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

// ---- proptest strategies ----

pub fn arb_line_state() -> impl Strategy<Value = LineState> {
    prop_oneof![
        Just(LineState::Low),
        Just(LineState::High),
        Just(LineState::Vented)
    ]
}

pub fn arb_lines() -> impl Strategy<Value = LineStates> {
    (arb_line_state(), arb_line_state(), arb_line_state()).prop_map(|(v1, c, v2)| LineStates {
        v1,
        c,
        v2,
    })
}

pub fn arb_micros() -> impl Strategy<Value = UnitMicros> {
    prop_oneof![any::<u64>(), 0u64..(1 << 48)].prop_map(UnitMicros)
}

pub fn arb_config() -> impl Strategy<Value = UnitConfig> {
    (
        any::<[i32; 3]>(),
        any::<i32>(),
        any::<u32>(),
        any::<u8>(),
        any::<u16>(),
        proptest::collection::vec(arb_lines(), 0..=MAX_SEQUENCE_STEPS),
        any::<u32>(),
        any::<u32>(),
    )
        .prop_map(
            |(p0_pa, limit, rate, mask, spb, seq, period, hb)| UnitConfig {
                p0_pa,
                pressure_limit_pa: limit,
                sample_rate_hz: rate,
                channel_mask: ChannelMask(mask),
                samples_per_batch: spb,
                sequence: heapless::Vec::from_slice(&seq).unwrap(),
                step_period_us: period,
                heartbeat_timeout_ms: hb,
            },
        )
}

pub fn arb_host_msg() -> impl Strategy<Value = HostMsg> {
    prop_oneof![
        any::<u16>().prop_map(|protocol_version| HostMsg::Hello { protocol_version }),
        arb_config().prop_map(HostMsg::Configure),
        (arb_micros(), arb_lines())
            .prop_map(|(at_us, lines)| HostMsg::ScheduleLines { at_us, lines }),
        arb_lines().prop_map(|lines| HostMsg::SetLinesNow { lines }),
        Just(HostMsg::Start {
            start: StartTime::Now
        }),
        arb_micros().prop_map(|t| HostMsg::Start {
            start: StartTime::At(t)
        }),
        Just(HostMsg::Stop),
        Just(HostMsg::Vent),
        any::<u32>().prop_map(|counter| HostMsg::Heartbeat { counter }),
    ]
}

pub fn arb_command() -> impl Strategy<Value = CommandKind> {
    proptest::sample::select(CommandKind::ALL.to_vec())
}

pub fn arb_nack_reason() -> impl Strategy<Value = NackReason> {
    proptest::sample::select(vec![
        NackReason::UnsupportedVersion,
        NackReason::InvalidConfig,
        NackReason::NotConfigured,
        NackReason::PressureLimit,
        NackReason::ScheduleInPast,
        NackReason::QueueFull,
        NackReason::Busy,
        NackReason::Unsupported,
    ])
}

pub fn arb_fault_code() -> impl Strategy<Value = FaultCode> {
    proptest::sample::select(vec![
        FaultCode::WatchdogVent,
        FaultCode::OverPressure,
        FaultCode::AdcOverrun,
        FaultCode::UnknownCommand,
        FaultCode::FrameError,
        FaultCode::ScheduleMissed,
        FaultCode::ValveDriver,
    ])
}

pub fn arb_run_state() -> impl Strategy<Value = RunState> {
    proptest::sample::select(vec![
        RunState::Unconfigured,
        RunState::Idle,
        RunState::Armed,
        RunState::Running,
        RunState::Vented,
    ])
}

pub fn arb_batch() -> impl Strategy<Value = SampleBatch> {
    (
        arb_micros(),
        any::<u32>(),
        any::<u32>(),
        1u8..=5,
        proptest::collection::vec(any::<u16>(), 0..=MAX_BATCH_COUNTS),
    )
        .prop_map(
            |(t_first_us, sample_period_us, sequence, channel_count, counts)| SampleBatch {
                t_first_us,
                sample_period_us,
                sequence,
                channel_count,
                counts: SampleCounts::from_slice(&counts).unwrap(),
            },
        )
}

pub fn arb_unit_msg() -> impl Strategy<Value = UnitMsg> {
    prop_oneof![
        (
            any::<u16>(),
            any::<(u8, u8, u8)>(),
            any::<(u8, u8, u32, u8, u8, bool, bool, bool)>()
        )
            .prop_map(
                |(protocol_version, (major, minor, patch), c)| UnitMsg::HelloReply {
                    protocol_version,
                    firmware_version: FirmwareVersion {
                        major,
                        minor,
                        patch
                    },
                    capabilities: Capabilities {
                        channel_count: c.0,
                        adc_bits: c.1,
                        max_sample_rate_hz: c.2,
                        max_sequence_steps: c.3,
                        schedule_queue_len: c.4,
                        has_can: c.5,
                        has_serial: c.6,
                        has_line_pressure_sensors: c.7,
                    },
                }
            ),
        arb_batch().prop_map(UnitMsg::SampleBatch),
        (any::<u8>(), any::<u32>(), arb_micros(), arb_lines()).prop_map(
            |(step_index, cycle_index, t_edge_us, lines)| UnitMsg::StepEvent {
                step_index,
                cycle_index,
                t_edge_us,
                lines
            }
        ),
        (arb_micros(), arb_run_state(), any::<u32>(), any::<u8>()).prop_map(
            |(t_unit_us, state, heartbeat_counter, queued_commands)| UnitMsg::Status {
                t_unit_us,
                state,
                heartbeat_counter,
                queued_commands
            }
        ),
        (arb_micros(), arb_fault_code(), any::<u8>()).prop_map(|(t_unit_us, code, detail)| {
            UnitMsg::Fault {
                t_unit_us,
                code,
                detail,
            }
        }),
        arb_command().prop_map(|command| UnitMsg::Ack { command }),
        (arb_command(), arb_nack_reason())
            .prop_map(|(command, reason)| UnitMsg::Nack { command, reason }),
    ]
}

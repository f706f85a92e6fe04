//! Expected CAN signal values of a message, written from the message fields
//! (independently of the encoder) and named as in `pumpbench.dbc`.

use firmware_protocol::{can::ids, *};

/// One expected frame: identifier and (signal name, value) pairs.
pub type ExpectedFrame = (u16, Vec<(String, i64)>);

fn s(name: &str, v: impl Into<i64>) -> (String, i64) {
    (name.to_string(), v.into())
}

fn lines(prefix: &str, l: LineStates) -> Vec<(String, i64)> {
    vec![
        s(&format!("{prefix}V1"), l.v1 as u8),
        s(&format!("{prefix}C"), l.c as u8),
        s(&format!("{prefix}V2"), l.v2 as u8),
    ]
}

fn with(mut a: Vec<(String, i64)>, b: Vec<(String, i64)>) -> Vec<(String, i64)> {
    a.extend(b);
    a
}

pub fn expected_host(msg: &HostMsg) -> Vec<ExpectedFrame> {
    match msg {
        HostMsg::Vent => vec![(ids::VENT, vec![])],
        HostMsg::Stop => vec![(ids::STOP, vec![])],
        HostMsg::ScheduleLines { at_us, lines: l } => vec![(
            ids::SCHEDULE_LINES,
            with(vec![s("at_us", at_us.0 as i64)], lines("", *l)),
        )],
        HostMsg::SetLinesNow { lines: l } => vec![(ids::SET_LINES_NOW, lines("", *l))],
        HostMsg::Start { start } => {
            let (at, mode) = match start {
                StartTime::Now => (0, 0),
                StartTime::At(t) => (t.0 as i64, 1),
            };
            vec![(ids::START, vec![s("at_us", at), s("mode", mode)])]
        }
        HostMsg::Heartbeat { counter } => vec![(ids::HEARTBEAT, vec![s("counter", *counter)])],
        HostMsg::Hello { protocol_version } => {
            vec![(ids::HELLO, vec![s("protocol_version", *protocol_version)])]
        }
        HostMsg::Configure(c) => {
            let mut v = vec![
                (
                    ids::CFG_P0_A,
                    vec![s("p0_v1_pa", c.p0_pa[0]), s("p0_c_pa", c.p0_pa[1])],
                ),
                (
                    ids::CFG_P0_B,
                    vec![
                        s("p0_v2_pa", c.p0_pa[2]),
                        s("pressure_limit_pa", c.pressure_limit_pa),
                    ],
                ),
                (
                    ids::CFG_TIMING,
                    vec![
                        s("sample_rate_hz", c.sample_rate_hz),
                        s("step_period_us", c.step_period_us),
                    ],
                ),
            ];
            for (chunk_index, chunk) in c.sequence.chunks(7).enumerate() {
                let mut sigs = vec![s("first_step", (chunk_index * 7) as i64)];
                for k in 0..7 {
                    match chunk.get(k) {
                        Some(step) => sigs.extend(lines(&format!("Step{k}_"), *step)),
                        None => {
                            for line in ["V1", "C", "V2"] {
                                sigs.push(s(&format!("Step{k}_{line}"), 3));
                            }
                        }
                    }
                }
                v.push((ids::CFG_SEQ, sigs));
            }
            v.push((
                ids::CFG_COMMIT,
                vec![
                    s("channel_mask", c.channel_mask.0),
                    s("step_count", c.sequence.len() as i64),
                    s("samples_per_batch", c.samples_per_batch),
                    s("heartbeat_timeout_ms", c.heartbeat_timeout_ms),
                ],
            ));
            v
        }
    }
}

pub fn expected_unit(msg: &UnitMsg) -> Vec<ExpectedFrame> {
    match msg {
        UnitMsg::Fault {
            t_unit_us,
            code,
            detail,
        } => vec![(
            ids::FAULT,
            vec![
                s("t_unit_us", t_unit_us.0 as i64),
                s("code", *code as u8),
                s("detail", *detail),
            ],
        )],
        UnitMsg::StepEvent {
            step_index,
            cycle_index,
            t_edge_us,
            lines: l,
        } => vec![
            (
                ids::STEP_EVENT,
                with(
                    vec![
                        s("t_edge_us", t_edge_us.0 as i64),
                        s("step_index", *step_index),
                    ],
                    lines("", *l),
                ),
            ),
            (ids::STEP_EVENT_CYCLE, vec![s("cycle_index", *cycle_index)]),
        ],
        UnitMsg::Ack { command } => vec![(ids::ACK, vec![s("command", *command as u8)])],
        UnitMsg::Nack { command, reason } => vec![(
            ids::NACK,
            vec![s("command", *command as u8), s("reason", *reason as u8)],
        )],
        UnitMsg::Status {
            t_unit_us,
            state,
            heartbeat_counter,
            queued_commands,
        } => vec![
            (
                ids::STATUS,
                vec![
                    s("t_unit_us", t_unit_us.0 as i64),
                    s("state", *state as u8),
                    s("queued_commands", *queued_commands),
                ],
            ),
            (
                ids::STATUS_HEARTBEAT,
                vec![s("heartbeat_counter", *heartbeat_counter)],
            ),
        ],
        UnitMsg::HelloReply {
            protocol_version,
            firmware_version: fw,
            capabilities: c,
        } => vec![
            (
                ids::HELLO_REPLY,
                vec![
                    s("protocol_version", *protocol_version),
                    s("fw_major", fw.major),
                    s("fw_minor", fw.minor),
                    s("fw_patch", fw.patch),
                    s("channel_count", c.channel_count),
                    s("adc_bits", c.adc_bits),
                    s("has_can", c.has_can as u8),
                    s("has_serial", c.has_serial as u8),
                    s(
                        "has_line_pressure_sensors",
                        c.has_line_pressure_sensors as u8,
                    ),
                ],
            ),
            (
                ids::HELLO_REPLY_CAPS,
                vec![
                    s("max_sample_rate_hz", c.max_sample_rate_hz),
                    s("max_sequence_steps", c.max_sequence_steps),
                    s("schedule_queue_len", c.schedule_queue_len),
                ],
            ),
        ],
        UnitMsg::SampleBatch(b) => {
            let mut v = vec![
                (
                    ids::SAMPLE_HEADER,
                    vec![
                        s("t_first_us", b.t_first_us.0 as i64),
                        s("channel_count", b.channel_count),
                        s("count_total", b.counts.len() as i64),
                    ],
                ),
                (
                    ids::SAMPLE_INFO,
                    vec![
                        s("sequence", b.sequence),
                        s("sample_period_us", b.sample_period_us),
                    ],
                ),
            ];
            for (i, chunk) in b.counts.as_slice().chunks(3).enumerate() {
                let c = |k: usize| i64::from(chunk.get(k).copied().unwrap_or(0));
                v.push((
                    ids::SAMPLE_DATA,
                    vec![
                        s("sequence_lo", b.sequence & 0xff),
                        s("frame_index", i as i64),
                        s("count0", c(0)),
                        s("count1", c(1)),
                        s("count2", c(2)),
                    ],
                ));
            }
            v
        }
    }
}

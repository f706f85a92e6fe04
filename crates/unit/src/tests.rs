//! Sans-IO tests of the simulated unit: no runtime, the test is the clock.

use firmware_protocol::{
    ChannelMask, CommandKind, FaultCode, HostMsg, LineState, LineStates, NackReason, RunState,
    SampleBatch, StartTime, UnitConfig, UnitMicros, UnitMsg, PROTOCOL_VERSION,
};

use super::*;
use pumpbench_bench::sensor::PressureSensor;
use pumpbench_model::{
    pump::{ModelOptions, Preset, Pump},
    sim::PumpModel,
};
use LineState::{High, Low, Vented};

const fn ls(v1: LineState, c: LineState, v2: LineState) -> LineStates {
    LineStates { v1, c, v2 }
}

/// The default table (docs/MODEL.md §"Sequence") (V1, C, V2): 001 101 100 110 111 011.
const TABLE: [LineStates; 6] = [
    ls(Low, Low, High),
    ls(High, Low, High),
    ls(High, Low, Low),
    ls(High, High, Low),
    ls(High, High, High),
    ls(Low, High, High),
];

fn config() -> UnitConfig {
    let mut c = UnitConfig {
        p0_pa: [20_000; 3],
        pressure_limit_pa: 40_000,
        sample_rate_hz: 1_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 20,
        sequence: Default::default(),
        step_period_us: 50_000,
        heartbeat_timeout_ms: 0,
    };
    for s in TABLE {
        c.sequence.push(s).unwrap();
    }
    c
}

fn unit_with(settings: UnitSettings) -> SimUnit {
    SimUnit::new(settings).unwrap()
}

fn unit() -> SimUnit {
    unit_with(UnitSettings::default())
}

fn send(u: &mut SimUnit, t_us: u64, msg: HostMsg) -> Vec<UnitMsg> {
    let mut out = Vec::new();
    u.on_message(UnitMicros(t_us), &msg, &mut out);
    out
}

fn advance(u: &mut SimUnit, t_us: u64) -> Vec<UnitMsg> {
    let mut out = Vec::new();
    u.advance(UnitMicros(t_us), &mut out);
    out
}

/// Advances in uneven chunks (so nothing depends on the caller's tick).
fn advance_chunked(u: &mut SimUnit, from_us: u64, to_us: u64) -> Vec<UnitMsg> {
    let mut out = Vec::new();
    let mut t = from_us;
    let chunks = [7_013u64, 1, 333, 19_999, 4_444];
    let mut i = 0;
    while t < to_us {
        t = (t + chunks[i % chunks.len()]).min(to_us);
        i += 1;
        u.advance(UnitMicros(t), &mut out);
    }
    out
}

fn configured(settings: UnitSettings, c: &UnitConfig) -> SimUnit {
    let mut u = unit_with(settings);
    let out = send(&mut u, 0, HostMsg::Configure(c.clone()));
    assert_eq!(
        out,
        [UnitMsg::Ack {
            command: CommandKind::Configure
        }]
    );
    u
}

fn batches(msgs: &[UnitMsg]) -> Vec<&SampleBatch> {
    msgs.iter()
        .filter_map(|m| match m {
            UnitMsg::SampleBatch(b) => Some(b),
            _ => None,
        })
        .collect()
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

fn faults(msgs: &[UnitMsg]) -> Vec<(u64, FaultCode, u8)> {
    msgs.iter()
        .filter_map(|m| match m {
            UnitMsg::Fault {
                t_unit_us,
                code,
                detail,
            } => Some((t_unit_us.0, *code, *detail)),
            _ => None,
        })
        .collect()
}

/// Samples of one channel (index into the enabled channels) over batches, with times.
fn channel(batches: &[&SampleBatch], index: usize) -> Vec<(u64, u16)> {
    let mut v = Vec::new();
    for b in batches {
        for (i, s) in b.samples().enumerate() {
            v.push((
                b.t_first_us.0 + i as u64 * u64::from(b.sample_period_us),
                s[index],
            ));
        }
    }
    v
}

fn status(u: &mut SimUnit, t_us: u64) -> (RunState, u8) {
    match send(u, t_us, HostMsg::Heartbeat { counter: 7 }).last() {
        Some(UnitMsg::Status {
            state,
            heartbeat_counter: 7,
            queued_commands,
            t_unit_us,
        }) if t_unit_us.0 == t_us => (*state, *queued_commands),
        other => panic!("expected a Status, got {other:?}"),
    }
}

#[test]
fn hello_reply_and_version_mismatch() {
    let mut u = unit();
    let out = send(
        &mut u,
        5,
        HostMsg::Hello {
            protocol_version: PROTOCOL_VERSION,
        },
    );
    let [UnitMsg::HelloReply {
        protocol_version,
        capabilities,
        ..
    }] = out.as_slice()
    else {
        panic!("{out:?}")
    };
    assert_eq!(*protocol_version, PROTOCOL_VERSION);
    assert_eq!(capabilities.channel_count, 5);
    assert_eq!(capabilities.adc_bits, 12);
    assert_eq!(capabilities.max_sample_rate_hz, 20_000);
    assert!(capabilities.has_serial && capabilities.has_can);
    assert!(capabilities.has_line_pressure_sensors);
    let out = send(
        &mut u,
        6,
        HostMsg::Hello {
            protocol_version: 2,
        },
    );
    assert_eq!(
        out,
        [UnitMsg::Nack {
            command: CommandKind::Hello,
            reason: NackReason::UnsupportedVersion
        }]
    );
    assert_eq!(status(&mut u, 7), (RunState::Unconfigured, 0));
}

#[test]
fn configure_ack_and_nacks() {
    let mut u = unit();
    let nack = |reason| {
        vec![UnitMsg::Nack {
            command: CommandKind::Configure,
            reason,
        }]
    };
    // over the limit
    let mut c = config();
    c.p0_pa[1] = 40_001;
    assert_eq!(
        send(&mut u, 1, HostMsg::Configure(c)),
        nack(NackReason::PressureLimit)
    );
    // over what the regulators can supply
    let mut c = config();
    c.p0_pa = [150_000; 3];
    c.pressure_limit_pa = 200_000;
    assert_eq!(
        send(&mut u, 2, HostMsg::Configure(c)),
        nack(NackReason::PressureLimit)
    );
    // bad rates, mask, table, period, negative p0
    for bad in [
        UnitConfig {
            sample_rate_hz: 0,
            ..config()
        },
        UnitConfig {
            sample_rate_hz: 20_001,
            ..config()
        },
        UnitConfig {
            channel_mask: ChannelMask(0x20),
            ..config()
        },
        UnitConfig {
            samples_per_batch: 49,
            ..config()
        },
        UnitConfig {
            step_period_us: 0,
            ..config()
        },
        UnitConfig {
            sequence: Default::default(),
            ..config()
        },
        UnitConfig {
            p0_pa: [20_000, -1, 0],
            ..config()
        },
    ] {
        assert_eq!(
            send(&mut u, 3, HostMsg::Configure(bad.clone())),
            nack(NackReason::InvalidConfig),
            "{bad:?}"
        );
    }
    // a Nack changed nothing
    assert_eq!(status(&mut u, 4), (RunState::Unconfigured, 0));
    assert!(u.config().is_none());
    let out = send(&mut u, 5, HostMsg::Configure(config()));
    assert_eq!(
        out,
        [UnitMsg::Ack {
            command: CommandKind::Configure
        }]
    );
    assert_eq!(status(&mut u, 6), (RunState::Idle, 0));
    assert_eq!(u.sample_period_us(), Some(1_000));
    // busy while armed
    send(
        &mut u,
        7,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(1_000_000)),
        },
    );
    assert_eq!(
        send(&mut u, 8, HostMsg::Configure(config())),
        nack(NackReason::Busy)
    );

    // a 2-channel unit cannot sample the line channels
    let mut s = UnitSettings::default();
    s.capabilities.channel_count = 2;
    s.capabilities.has_line_pressure_sensors = false;
    let mut u2 = unit_with(s);
    assert_eq!(
        send(&mut u2, 0, HostMsg::Configure(config())),
        nack(NackReason::InvalidConfig)
    );
    let c = UnitConfig {
        channel_mask: ChannelMask::SENSORS,
        ..config()
    };
    assert_eq!(
        send(&mut u2, 1, HostMsg::Configure(c)),
        [UnitMsg::Ack {
            command: CommandKind::Configure
        }]
    );
}

#[test]
fn commands_before_configure_are_refused() {
    let mut u = unit();
    let lines = TABLE[0];
    for (msg, kind) in [
        (
            HostMsg::ScheduleLines {
                at_us: UnitMicros(10),
                lines,
            },
            CommandKind::ScheduleLines,
        ),
        (HostMsg::SetLinesNow { lines }, CommandKind::SetLinesNow),
        (
            HostMsg::Start {
                start: StartTime::Now,
            },
            CommandKind::Start,
        ),
    ] {
        assert_eq!(
            send(&mut u, 1, msg),
            [UnitMsg::Nack {
                command: kind,
                reason: NackReason::NotConfigured
            }]
        );
    }
    assert_eq!(
        send(&mut u, 2, HostMsg::Stop),
        [UnitMsg::Ack {
            command: CommandKind::Stop
        }]
    );
    assert_eq!(u.lines(), LineStates::VENTED);
}

#[test]
fn scheduled_lines_apply_at_their_time() {
    let mut u = configured(UnitSettings::default(), &config());
    // Times off the sample grid and off any tick, sent out of order.
    let plan = [
        (1_234_567u64, ls(High, Low, Vented)),
        (1_000_321, ls(Low, Low, High)),
        (2_000_001, ls(High, High, High)),
    ];
    for (at, lines) in plan {
        assert_eq!(
            send(
                &mut u,
                1_000,
                HostMsg::ScheduleLines {
                    at_us: UnitMicros(at),
                    lines
                }
            ),
            [UnitMsg::Ack {
                command: CommandKind::ScheduleLines
            }]
        );
    }
    // Same time replaces; past is refused.
    let replaced = ls(Vented, High, Low);
    send(
        &mut u,
        1_001,
        HostMsg::ScheduleLines {
            at_us: UnitMicros(2_000_001),
            lines: replaced,
        },
    );
    assert_eq!(
        send(
            &mut u,
            1_002,
            HostMsg::ScheduleLines {
                at_us: UnitMicros(1_002),
                lines: replaced
            }
        ),
        [UnitMsg::Nack {
            command: CommandKind::ScheduleLines,
            reason: NackReason::ScheduleInPast
        }]
    );
    assert_eq!(status(&mut u, 1_003), (RunState::Idle, 3));
    let out = advance_chunked(&mut u, 1_003, 3_000_000);
    let events = step_events(&out);
    let expected: Vec<_> = [
        (1_000_321u64, ls(Low, Low, High)),
        (1_234_567, ls(High, Low, Vented)),
        (2_000_001, replaced),
    ]
    .into_iter()
    .map(|(t, l)| (EDGE_STEP_INDEX_COMMAND, 0, t, l))
    .collect();
    // Edge time error 0 (≤ one sample period is the requirement).
    assert_eq!(events, expected);
    assert_eq!(u.lines(), replaced);
    assert_eq!(status(&mut u, 3_000_001), (RunState::Idle, 0));
}

#[test]
fn schedule_queue_fills_up() {
    let mut s = UnitSettings::default();
    s.capabilities.schedule_queue_len = 2;
    let mut u = configured(s, &config());
    let lines = TABLE[1];
    let mut reply = |t| {
        send(
            &mut u,
            10,
            HostMsg::ScheduleLines {
                at_us: UnitMicros(t),
                lines,
            },
        )
    };
    assert_eq!(
        reply(100),
        [UnitMsg::Ack {
            command: CommandKind::ScheduleLines
        }]
    );
    assert_eq!(
        reply(200),
        [UnitMsg::Ack {
            command: CommandKind::ScheduleLines
        }]
    );
    assert_eq!(
        reply(300),
        [UnitMsg::Nack {
            command: CommandKind::ScheduleLines,
            reason: NackReason::QueueFull
        }]
    );
    // replacing a queued one still works when full
    assert_eq!(
        reply(200),
        [UnitMsg::Ack {
            command: CommandKind::ScheduleLines
        }]
    );
}

#[test]
fn start_at_gives_step_events_on_the_step_period() {
    let c = config();
    let mut u = configured(UnitSettings::default(), &c);
    let t0 = 500_017u64;
    let start = HostMsg::Start {
        start: StartTime::At(UnitMicros(t0)),
    };
    assert_eq!(
        send(&mut u, 100, start.clone()),
        [UnitMsg::Ack {
            command: CommandKind::Start
        }]
    );
    assert_eq!(status(&mut u, 200).0, RunState::Armed);
    // resend: idempotent; another start time: busy
    assert_eq!(
        send(&mut u, 300, start.clone()),
        [UnitMsg::Ack {
            command: CommandKind::Start
        }]
    );
    assert_eq!(
        send(
            &mut u,
            301,
            HostMsg::Start {
                start: StartTime::Now
            }
        ),
        [UnitMsg::Nack {
            command: CommandKind::Start,
            reason: NackReason::Busy
        }]
    );
    let t_end = t0 + 3 * 6 * 50_000 + 25_000; // 3 cycles and half a step
    let out = advance_chunked(&mut u, 301, t_end);
    assert_eq!(status(&mut u, t_end).0, RunState::Running);
    let events = step_events(&out);
    assert_eq!(events.len(), 3 * 6 + 1);
    for (k, &(step, cycle, t, lines)) in events.iter().enumerate() {
        assert_eq!(step as usize, k % 6);
        assert_eq!(cycle as usize, k / 6);
        assert_eq!(t, t0 + 50_000 * k as u64, "edge {k}");
        assert_eq!(lines, TABLE[k % 6]);
    }
    // in the past
    send(&mut u, t_end + 1, HostMsg::Stop);
    assert_eq!(
        send(
            &mut u,
            t_end + 2,
            HostMsg::Start {
                start: StartTime::At(UnitMicros(t_end))
            }
        ),
        [UnitMsg::Nack {
            command: CommandKind::Start,
            reason: NackReason::ScheduleInPast
        }]
    );
}

#[test]
fn start_now_has_its_first_edge_at_the_command() {
    let mut u = configured(UnitSettings::default(), &config());
    let out = send(
        &mut u,
        77_777,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    assert_eq!(
        out[0],
        UnitMsg::Ack {
            command: CommandKind::Start
        }
    );
    assert_eq!(step_events(&out), [(0, 0, 77_777, TABLE[0])]);
    assert_eq!(status(&mut u, 77_778).0, RunState::Running);
}

#[test]
fn sample_batches_count_sequence_and_times() {
    let c = config();
    let mut u = configured(UnitSettings::default(), &c);
    let t0 = 1_000_000u64;
    send(
        &mut u,
        10,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(t0)),
        },
    );
    // one second of sampling: samples at t0 + i ms, i = 0..1000
    let out = advance_chunked(&mut u, 10, t0 + 1_000_000 - 1);
    let b = batches(&out);
    assert_eq!(b.len(), 1000 / 20);
    for (j, batch) in b.iter().enumerate() {
        assert_eq!(batch.sequence, j as u32);
        assert_eq!(batch.t_first_us.0, t0 + 20_000 * j as u64);
        assert_eq!(batch.sample_period_us, 1_000);
        assert_eq!(batch.channel_count, 5);
        assert_eq!(batch.counts.len(), 100);
        assert!(batch.is_well_formed());
    }
    // Stop sends nothing more here (the batch is complete), then sampling stops.
    let out = send(&mut u, t0 + 1_000_000 - 1, HostMsg::Stop);
    assert_eq!(
        out,
        [UnitMsg::Ack {
            command: CommandKind::Stop
        }]
    );
    assert!(batches(&advance(&mut u, t0 + 2_000_000)).is_empty());
    // A restart counts from 0 again; a stop mid-batch sends the partial batch.
    let t1 = t0 + 3_000_000;
    send(
        &mut u,
        t0 + 2_000_001,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(t1)),
        },
    );
    let mut out = advance(&mut u, t1 + 25_500);
    out.extend(send(&mut u, t1 + 25_500, HostMsg::Stop));
    let b = batches(&out);
    assert_eq!(b.len(), 2);
    assert_eq!((b[0].sequence, b[1].sequence), (0, 1));
    assert_eq!(b[1].samples_per_channel(), 6); // samples at 20..=25 ms
    assert_eq!(status(&mut u, t1 + 30_000).0, RunState::Idle);
}

#[test]
fn sample_period_is_the_rounded_adc_period() {
    let c = UnitConfig {
        sample_rate_hz: 3_000,
        channel_mask: ChannelMask::SENSORS,
        samples_per_batch: 30,
        ..config()
    };
    let mut u = configured(UnitSettings::default(), &c);
    send(
        &mut u,
        0,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let b = advance(&mut u, 99_999);
    let b = batches(&b);
    assert_eq!(b[0].sample_period_us, 333);
    assert_eq!(b[0].channel_count, 2);
    assert_eq!(b[1].t_first_us.0, 30 * 333);
}

/// ΔP decoded from the counts through the sensors' inverse matches R_sense·Q_out of an
/// independent PumpModel driven by the same edges, within the noise.
#[test]
fn counts_decode_to_the_models_delta_p_within_noise() {
    let noise_v = 1e-3;
    let mut settings = UnitSettings::default();
    settings.sensors.noise_v = noise_v;
    settings.seed = 42;
    let sensors = settings.sensors;
    let c = config();
    let mut u = configured(settings, &c);
    let t0 = 100_000u64;
    send(
        &mut u,
        10,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(t0)),
        },
    );
    let t_end = t0 + 4 * 6 * 50_000;
    let out = advance_chunked(&mut u, 10, t_end);
    let b = batches(&out);
    let a_counts = channel(&b, 0);
    let b_counts = channel(&b, 1);
    let line_counts: Vec<_> = (2..5).map(|i| channel(&b, i)).collect();

    let pump = Pump::preset(Preset::I);
    let mut reference = PumpModel::new(&pump, &ModelOptions::default(), 20_000.0, 1e-3).unwrap();
    let adc = sensors.adc;
    let pa = |s: &PressureSensor, c: u16| s.pa_from_volts(adc.volts_from_counts(c));
    let (mut sum, mut sum2, mut peak) = (0.0, 0.0, 0.0f64);
    let (mut line_sum2, mut n_line) = (0.0, 0usize);
    let mut k_next = 0u64;
    for (i, (&(t, ca), &(_, cb))) in a_counts.iter().zip(b_counts.iter()).enumerate() {
        while t0 + 50_000 * k_next <= t {
            reference.advance_to((t0 + 50_000 * k_next) as f64 * 1e-6);
            reference.command(TABLE[(k_next % 6) as usize].map_high());
            k_next += 1;
        }
        reference.advance_to(t as f64 * 1e-6);
        let s = reference.sample();
        let dp_model = sensors.r_sense_pa_s_per_m3 * s.q_out_m3_s;
        let dp_meas = pa(&sensors.sensor_a, ca) - pa(&sensors.sensor_b, cb);
        let e = dp_meas - dp_model;
        sum += e;
        sum2 += e * e;
        peak = peak.max(dp_model.abs());
        for (m, lc) in line_counts.iter().enumerate() {
            let e = pa(&sensors.line_sensor, lc[i].1) - s.membranes[m].line_pressure_pa;
            line_sum2 += e * e;
            n_line += 1;
        }
    }
    let n = a_counts.len() as f64;
    assert_eq!(a_counts.len(), 1200);
    // Expected per-channel σ in Pa: noise plus quantisation (LSB²/12).
    let sigma = |s: &PressureSensor| {
        let per_v = s.full_scale_pa / s.span_v;
        let lsb_v = adc.vref_v / f64::from(adc.max_count());
        ((noise_v * per_v).powi(2) + (lsb_v * per_v).powi(2) / 12.0).sqrt()
    };
    let sigma_dp = (2.0f64).sqrt() * sigma(&sensors.sensor_a);
    let mean = sum / n;
    let rms = (sum2 / n).sqrt();
    assert!(
        peak > 20.0 * sigma_dp,
        "signal {peak} Pa vs noise {sigma_dp} Pa"
    );
    assert!(mean.abs() < 4.0 * sigma_dp / n.sqrt() + 0.2, "mean {mean}");
    assert!(
        rms > 0.8 * sigma_dp && rms < 1.2 * sigma_dp,
        "rms {rms} vs σ {sigma_dp}"
    );
    let line_rms = (line_sum2 / n_line as f64).sqrt();
    let sigma_line = sigma(&sensors.line_sensor);
    assert!(
        line_rms > 0.8 * sigma_line && line_rms < 1.2 * sigma_line,
        "line rms {line_rms} vs σ {sigma_line}"
    );
}

trait MapHigh {
    fn map_high(self) -> [bool; 3];
}

impl MapHigh for LineStates {
    fn map_high(self) -> [bool; 3] {
        [self.v1, self.c, self.v2].map(|s| s == High)
    }
}

#[test]
fn noise_is_reproducible_from_the_seed() {
    let run = |seed| {
        let mut s = UnitSettings::default();
        s.sensors.noise_v = 5e-3;
        s.seed = seed;
        let mut u = configured(s, &config());
        send(
            &mut u,
            0,
            HostMsg::Start {
                start: StartTime::Now,
            },
        );
        advance(&mut u, 100_000)
    };
    assert_eq!(run(1), run(1));
    assert_ne!(run(1), run(2));
}

#[test]
fn watchdog_vents_after_the_timeout_and_heartbeats_keep_it_alive() {
    let c = UnitConfig {
        heartbeat_timeout_ms: 500,
        ..config()
    };
    let mut u = configured(UnitSettings::default(), &c);
    send(
        &mut u,
        1_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    // heartbeats every 300 ms for 5 s: no fault
    let mut out = Vec::new();
    for k in 1..=17u32 {
        let t = 1_000 + 300_000 * u64::from(k);
        out.extend(advance(&mut u, t - 1));
        out.extend(send(&mut u, t, HostMsg::Heartbeat { counter: k }));
    }
    let t = 1_000 + 300_000 * 17;
    assert!(faults(&out).is_empty(), "{:?}", faults(&out));
    assert!(batches(&out).len() > 200);
    // silence: exactly "longer than 500 ms" after the last message
    let out = advance(&mut u, t + 500_000);
    assert!(faults(&out).is_empty());
    let out = advance_chunked(&mut u, t + 500_000, t + 2_000_000);
    assert_eq!(faults(&out), [(t + 500_001, FaultCode::WatchdogVent, 0)]);
    let vent = step_events(&out)
        .into_iter()
        .find(|e| e.3 == LineStates::VENTED)
        .expect("vent edge");
    assert_eq!((vent.0, vent.2), (EDGE_STEP_INDEX_COMMAND, t + 500_001));
    // nothing after the vent: no batches, no edges
    assert!(out
        .iter()
        .skip_while(|m| !matches!(m, UnitMsg::Fault { .. }))
        .all(|m| matches!(m, UnitMsg::Fault { .. })));
    assert!(batches(&advance(&mut u, t + 3_000_000)).is_empty());
    assert_eq!(u.lines(), LineStates::VENTED);
    assert_eq!(u.physical_lines(), [Vented; 3]);
    assert_eq!(status(&mut u, t + 3_000_001).0, RunState::Vented);
    // Start leaves Vented; the configuration was kept
    let out = send(
        &mut u,
        t + 3_000_002,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    assert_eq!(
        out[0],
        UnitMsg::Ack {
            command: CommandKind::Start
        }
    );
    assert_eq!(status(&mut u, t + 3_000_003).0, RunState::Running);
}

#[test]
fn vent_command_stops_everything_and_clears_the_queue() {
    let mut u = configured(UnitSettings::default(), &config());
    send(
        &mut u,
        0,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    send(
        &mut u,
        10,
        HostMsg::ScheduleLines {
            at_us: UnitMicros(900_000),
            lines: TABLE[3],
        },
    );
    advance(&mut u, 100_500);
    let out = send(&mut u, 100_500, HostMsg::Vent);
    assert_eq!(
        out[0],
        UnitMsg::Ack {
            command: CommandKind::Vent
        }
    );
    // the partial batch (samples 100..=100 ms) and the vent edge
    assert_eq!(batches(&out).len(), 1);
    assert_eq!(step_events(&out), [(255, 0, 100_500, LineStates::VENTED)]);
    assert_eq!(status(&mut u, 100_501), (RunState::Vented, 0));
    let later = advance(&mut u, 2_000_000);
    assert!(later.is_empty(), "{later:?}");
    // Vent again: still Ack, no edge
    assert_eq!(
        send(&mut u, 2_000_001, HostMsg::Vent),
        [UnitMsg::Ack {
            command: CommandKind::Vent
        }]
    );
}

/// Mean line pressure (Pa) of line `line` over the batches after `from_us`.
fn mean_line_pa(b: &[&SampleBatch], line: usize, from_us: u64, sensor: &PressureSensor) -> f64 {
    let adc = pumpbench_bench::sensor::Adc::default();
    let v: Vec<f64> = channel(b, 2 + line)
        .into_iter()
        .filter(|(t, _)| *t >= from_us)
        .map(|(_, c)| sensor.pa_from_volts(adc.volts_from_counts(c)))
        .collect();
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn stuck_valve_ignores_commands() {
    let mut s = UnitSettings::default();
    s.faults.stuck_from[1] = Some(UnitMicros(0)); // C stuck vented from power-on
    let line_sensor = s.sensors.line_sensor;
    let mut u = configured(s, &config());
    // hold all lines High by command
    let out = send(
        &mut u,
        0,
        HostMsg::SetLinesNow {
            lines: ls(High, High, High),
        },
    );
    assert_eq!(step_events(&out), [(255, 0, 0, ls(High, High, High))]);
    let mut c = config();
    c.sequence.clear();
    c.sequence.push(ls(High, High, High)).unwrap();
    send(&mut u, 1, HostMsg::Configure(c));
    send(
        &mut u,
        2,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let out = advance(&mut u, 600_000);
    let b = batches(&out);
    // the firmware believes C is High; the line-pressure channel says 0 Pa
    assert_eq!(u.lines(), ls(High, High, High));
    assert_eq!(u.physical_lines(), [High, Vented, High]);
    assert!((mean_line_pa(&b, 0, 300_000, &line_sensor) - 20e3).abs() < 100.0);
    assert!(mean_line_pa(&b, 1, 0, &line_sensor).abs() < 100.0);
    assert!((mean_line_pa(&b, 2, 300_000, &line_sensor) - 20e3).abs() < 100.0);

    // A valve that sticks later keeps its state, even through Vent.
    let mut s = UnitSettings::default();
    s.faults.stuck_from[0] = Some(UnitMicros(100_000));
    let mut u = configured(s, &config());
    send(
        &mut u,
        0,
        HostMsg::SetLinesNow {
            lines: ls(Low, Low, Low),
        },
    );
    send(&mut u, 200_000, HostMsg::Vent);
    assert_eq!(u.physical_lines(), [Low, Vented, Vented]);
}

#[test]
fn drift_adds_volts_per_second() {
    let mut s = UnitSettings::default();
    s.faults.drift_v_per_s[1] = 0.05; // sensor b
    s.faults.drift_from = UnitMicros(1_000_000);
    let mut u = configured(s, &config());
    send(
        &mut u,
        0,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let out = advance(&mut u, 3_000_000 - 1);
    let b = batches(&out);
    let adc = pumpbench_bench::sensor::Adc::default();
    let sb = channel(&b, 1);
    let v_at = |t: u64| adc.volts_from_counts(sb.iter().find(|s| s.0 == t).unwrap().1);
    let v0 = PressureSensor::honeywell_40pc001b(5.0).volts_from_pa(3000.0);
    let lsb = 5.0 / 4095.0;
    assert!((v_at(500_000) - v0).abs() <= lsb);
    assert!((v_at(1_000_000) - v0).abs() <= lsb);
    assert!((v_at(2_999_000) - (v0 + 0.05 * 1.999)).abs() <= lsb);
}

#[test]
fn line_sensor_drift_trips_the_pressure_limit() {
    let mut s = UnitSettings::default();
    // channel 3 = line C; +1 V/s = +50 kPa/s on the line transducer
    s.faults.drift_v_per_s[3] = 1.0;
    let line = s.sensors.line_sensor;
    let mut u = configured(s, &config());
    send(
        &mut u,
        0,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let out = advance(&mut u, 2_000_000);
    let f = faults(&out);
    assert_eq!(f.len(), 1, "{f:?}");
    let (t, code, detail) = f[0];
    assert_eq!((code, detail), (FaultCode::OverPressure, 1));
    // C is at −20 or +20 kPa; the drift moves the reading by 50 kPa/s: it exceeds
    // 40 kPa within (40 + 20) / 50 s = 1.2 s at the latest.
    assert!(t > 300_000 && t <= 1_200_000, "t = {t}");
    assert_eq!(u.state(), RunState::Vented);
    assert_eq!(u.lines(), LineStates::VENTED);
    // the vent happened on the sample whose reading first exceeded the limit
    let b = batches(&out);
    let last = channel(&b, 3).last().copied().unwrap();
    let adc = pumpbench_bench::sensor::Adc::default();
    assert!(line.pa_from_volts(adc.volts_from_counts(last.1)) <= 40_000.0 + 100.0);
    // no fault at p0 = limit without noise (quantisation alone does not trip)
    let c = UnitConfig {
        p0_pa: [40_000; 3],
        ..config()
    };
    let mut u = configured(UnitSettings::default(), &c);
    send(
        &mut u,
        0,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    assert!(faults(&advance(&mut u, 2_000_000)).is_empty());
}

#[test]
fn late_edges_are_reported_as_schedule_missed() {
    let mut s = UnitSettings::default();
    s.faults.edge_delay_us = 1_500; // > one sample period (1 ms)
    let mut u = configured(s, &config());
    send(
        &mut u,
        0,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(10_000)),
        },
    );
    send(
        &mut u,
        1,
        HostMsg::ScheduleLines {
            at_us: UnitMicros(20_000),
            lines: TABLE[4],
        },
    );
    let out = advance(&mut u, 70_000);
    let e = step_events(&out);
    assert_eq!(
        e.iter().map(|e| e.2).collect::<Vec<_>>(),
        [11_500, 21_500, 61_500]
    );
    assert_eq!(
        faults(&out),
        [
            (11_500, FaultCode::ScheduleMissed, 0),
            (21_500, FaultCode::ScheduleMissed, 0),
            (61_500, FaultCode::ScheduleMissed, 0)
        ]
    );
    // within one sample period: no fault
    let mut s = UnitSettings::default();
    s.faults.edge_delay_us = 900;
    let mut u = configured(s, &config());
    send(
        &mut u,
        0,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let out = advance(&mut u, 70_000);
    assert_eq!(step_events(&out)[1].2, 50_900);
    assert!(faults(&out).is_empty());
}

#[test]
fn frame_errors_are_reported_at_most_ten_times_a_second() {
    let mut u = unit();
    let mut out = Vec::new();
    u.on_frame_errors(UnitMicros(1_000), 2, &mut out);
    u.on_frame_errors(UnitMicros(50_000), 3, &mut out);
    u.on_frame_errors(UnitMicros(60_000), 400, &mut out);
    u.advance(UnitMicros(100_999), &mut out);
    u.advance(UnitMicros(101_000), &mut out);
    u.advance(UnitMicros(500_000), &mut out);
    assert_eq!(
        faults(&out),
        [
            (1_000, FaultCode::FrameError, 2),
            (101_000, FaultCode::FrameError, 255)
        ]
    );
    let mut out = Vec::new();
    u.on_unknown_command(UnitMicros(600_000), 0x2a, &mut out);
    assert_eq!(faults(&out), [(600_000, FaultCode::UnknownCommand, 0x2a)]);
}

#[test]
fn time_going_backwards_is_clamped() {
    let mut u = configured(UnitSettings::default(), &config());
    send(
        &mut u,
        1_000_000,
        HostMsg::Start {
            start: StartTime::Now,
        },
    );
    let out = send(&mut u, 5, HostMsg::Heartbeat { counter: 1 });
    assert!(matches!(
        out.last(),
        Some(UnitMsg::Status {
            t_unit_us: UnitMicros(1_000_000),
            ..
        })
    ));
}

#[test]
fn invalid_settings_are_refused() {
    let mut s = UnitSettings::default();
    s.sensors.noise_v = f64::NAN;
    assert!(matches!(SimUnit::new(s), Err(UnitError::Settings { .. })));
    let mut s = UnitSettings::default();
    s.capabilities.adc_bits = 10;
    assert!(matches!(SimUnit::new(s), Err(UnitError::Settings { .. })));
    let mut s = UnitSettings::default();
    s.pump.material.youngs_modulus_pa = -1.0;
    assert!(matches!(SimUnit::new(s), Err(UnitError::Model(_))));
}

mod hostile {
    //! Any message sequence at any times: no panic, exactly one answer per message.
    use super::*;
    use proptest::prelude::*;

    fn any_lines() -> impl Strategy<Value = LineStates> {
        let s = prop_oneof![Just(Low), Just(High), Just(Vented)];
        (s.clone(), s.clone(), s).prop_map(|(v1, c, v2)| LineStates { v1, c, v2 })
    }

    fn any_config() -> impl Strategy<Value = UnitConfig> {
        (
            prop::array::uniform3(prop_oneof![Just(20_000), any::<i32>()]),
            prop_oneof![Just(40_000), any::<i32>()],
            prop_oneof![Just(1_000u32), 0u32..30_000, any::<u32>()],
            any::<u8>(),
            prop_oneof![Just(20u16), any::<u16>()],
            prop::collection::vec(any_lines(), 0..=16),
            prop_oneof![Just(50_000u32), 0u32..10, any::<u32>()],
            prop_oneof![Just(0u32), 1u32..1000, any::<u32>()],
        )
            .prop_map(|(p0, limit, rate, mask, spb, seq, step, hb)| {
                let mut c = UnitConfig {
                    p0_pa: p0,
                    pressure_limit_pa: limit,
                    sample_rate_hz: rate,
                    channel_mask: ChannelMask(mask),
                    samples_per_batch: spb,
                    sequence: Default::default(),
                    step_period_us: step,
                    heartbeat_timeout_ms: hb,
                };
                for s in seq {
                    let _ = c.sequence.push(s);
                }
                c
            })
    }

    fn any_time() -> impl Strategy<Value = UnitMicros> {
        prop_oneof![0u64..3_000_000, any::<u64>()].prop_map(UnitMicros)
    }

    fn any_msg() -> impl Strategy<Value = HostMsg> {
        prop_oneof![
            any::<u16>().prop_map(|v| HostMsg::Hello {
                protocol_version: v
            }),
            any_config().prop_map(HostMsg::Configure),
            Just(HostMsg::Configure(config())),
            (any_time(), any_lines())
                .prop_map(|(at_us, lines)| HostMsg::ScheduleLines { at_us, lines }),
            any_lines().prop_map(|lines| HostMsg::SetLinesNow { lines }),
            Just(HostMsg::Start {
                start: StartTime::Now
            }),
            any_time().prop_map(|t| HostMsg::Start {
                start: StartTime::At(t)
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
        #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
        #[test]
        fn never_panics_and_answers_once(
            steps in prop::collection::vec((0u64..200_000, any_msg()), 1..25),
            drift in -2.0f64..2.0,
        ) {
            let mut s = UnitSettings::default();
            s.sensors.noise_v = 2e-3;
            s.faults.drift_v_per_s[2] = drift;
            let mut u = unit_with(s);
            let mut t = 0u64;
            for (dt, msg) in steps {
                t = t.saturating_add(dt);
                let mut out = Vec::new();
                u.on_message(UnitMicros(t), &msg, &mut out);
                prop_assert_eq!(out.iter().filter(|m| is_answer(m)).count(), 1);
                for m in &out {
                    if let UnitMsg::SampleBatch(b) = m {
                        prop_assert!(b.is_well_formed());
                        // the wire format accepts everything the unit makes
                        prop_assert!(firmware_protocol::FrameBuf::encode(m).is_ok());
                    }
                }
                let mut out = Vec::new();
                u.advance(UnitMicros(t.saturating_add(dt / 2)), &mut out);
                prop_assert!(out.iter().all(|m| !is_answer(m)));
            }
        }
    }
}

//! A plan through the sequencer and the host core with the simulated unit, sans-IO, on one
//! test clock (as the session runs them): the zero reading a plan asks for between
//! segments (`rezero`), under a drifting sensor.

use crate::{
    core::{CoreConfig, HostCore, QavMode, SegmentConfig, REZERO_SETTLE_S},
    events::{At, EventSink, RunEvent},
    sequencer::{Command, ReconnectPolicy, SegmentSettings, Sequencer, SequencerConfig},
    table::{line_states, unit_table},
    topics::{PlanResult, SegmentStatus},
};
use firmware_protocol::{ChannelMask, UnitConfig, UnitMicros, UnitMsg};
use pumpbench_bench::sensor::{CH_SENSOR_A, CH_SENSOR_B};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, Preset, Pump},
    sequence::Sequence,
};
use pumpbench_unit::{SimUnit, UnitSettings};
use std::time::Duration;

const FREQ_HZ: f64 = 5.0;
const ZERO_S: f64 = 0.5;
/// Sensor a's drift, V/s (about 6 Pa/s).
const DRIFT_V_PER_S: f64 = 1e-3;

#[derive(Default)]
struct Seen {
    logs: Vec<(f64, String)>,
    results: Vec<PlanResult>,
}

impl EventSink for Seen {
    fn emit(&mut self, _at: At, ev: RunEvent) {
        match ev {
            RunEvent::Log(l) => self.logs.push((l.t_s, l.message)),
            RunEvent::PlanResult(r) => self.results.push(r),
            _ => {}
        }
    }
}

fn segment(p0_pa: f64, rezero: bool) -> SegmentConfig {
    SegmentConfig {
        drive: Drive {
            p0_pa,
            freq_hz: FREQ_HZ,
            sequence: Sequence::default(),
        },
        settle_cycles: 1,
        cycles: 8,
        target_q_m3_s: None,
        setpoint: None,
        rezero,
    }
}

fn unit_config(s: &SegmentConfig) -> UnitConfig {
    UnitConfig {
        p0_pa: [s.drive.p0_pa as i32; 3],
        pressure_limit_pa: 80_000,
        sample_rate_hz: 1_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 40,
        sequence: unit_table(&s.drive.sequence).unwrap(),
        step_period_us: (1e6 / FREQ_HZ) as u32,
        heartbeat_timeout_ms: 500,
    }
}

/// A run of `segments` with sensor a drifting: the core's configuration, every unit
/// message the core took (a recording's inputs), and the core at the end.
fn run(segments: &[SegmentConfig]) -> (CoreConfig, Vec<UnitMsg>, HostCore, Seen) {
    let mut us = UnitSettings::new(Pump::preset(Preset::I));
    us.faults.drift_v_per_s[CH_SENSOR_A] = DRIFT_V_PER_S;
    let mut unit = SimUnit::new(us).unwrap();
    let mut cfg = CoreConfig::new(
        Pump::preset(Preset::I),
        segments[0].drive.clone(),
        1000,
        QavMode::Given {
            q_av_m3_s: 0.2 * M3_PER_UL,
        },
    );
    cfg.segments = segments.to_vec();
    let mut core = HostCore::new(cfg.clone()).unwrap();
    let first = unit_config(&segments[0]);
    let mut seq = Sequencer::new(SequencerConfig {
        watchdog: SequencerConfig::watchdog_for(&first, Duration::from_millis(100)),
        warm_up: line_states(segments[0].drive.sequence.warm_up_states()),
        unit_config: first,
        steps: 6,
        duration: Some(Duration::from_secs_f64(segments[0].duration_s())),
        heartbeat: Duration::from_millis(100),
        drive: true,
        zero: Duration::from_secs_f64(ZERO_S),
        reconnect: ReconnectPolicy::NEVER,
        reconnects: false,
        reply_timeout: Duration::from_secs(3),
        drain: Duration::from_millis(300),
        next_segments: segments[1..]
            .iter()
            .map(|s| SegmentSettings {
                unit_config: unit_config(s),
                warm_up: line_states(s.drive.sequence.warm_up_states()),
                steps: s.drive.sequence.len(),
                duration: Duration::from_secs_f64(s.duration_s()),
                zero: if s.rezero {
                    Duration::from_secs_f64(REZERO_SETTLE_S + ZERO_S)
                } else {
                    Duration::ZERO
                },
            })
            .collect(),
    });
    let mut seen = Seen::default();
    let mut inputs = Vec::new();
    let mut out: Vec<UnitMsg> = Vec::new();
    seq.start(Duration::ZERO);
    for now_us in (0..120_000_000u64).step_by(1_000) {
        let now = Duration::from_micros(now_us);
        seq.handle_timeout(now);
        while let Some(c) = seq.poll_command() {
            match c {
                Command::Connect => seq.handle_connected(now),
                Command::Send(m) => unit.on_message(UnitMicros(now_us), &m, &mut out),
                Command::Disconnect => {}
            }
        }
        unit.advance(UnitMicros(now_us), &mut out);
        for m in out.drain(..) {
            core.on_unit_msg(&m, &mut seen).unwrap();
            seq.handle_unit_msg(now, &m);
            inputs.push(m);
        }
        while seq.poll_event().is_some() {}
        if seq.outcome().is_some() {
            break;
        }
    }
    assert!(seq.outcome().is_some(), "the plan did not end");
    core.emit_summary("completed", &mut seen);
    (cfg, inputs, core, seen)
}

fn offsets(core: &HostCore) -> (f64, f64) {
    let c = core.sensor_chain();
    (
        c.sensor(CH_SENSOR_A).unwrap().offset_v,
        c.sensor(CH_SENSOR_B).unwrap().offset_v,
    )
}

/// Without `rezero` the first zero reading holds for the whole plan; with it, the zero
/// reading before segment 1 takes the drift since the first (sensor a's offset moves by
/// the drift over the time between the two windows, sensor b's stays), from the samples
/// after the settle time, and a replay of the inputs gives the same.
#[test]
fn a_zero_reading_between_segments_takes_the_drift_and_replays_the_same() {
    let plain = run(&[segment(30e3, false), segment(40e3, false)]);
    let again = run(&[segment(30e3, false), segment(40e3, true)]);
    let (a0, b0) = offsets(&plain.2);
    let (a1, b1) = offsets(&again.2);
    let zero_logs: Vec<&(f64, String)> = again
        .3
        .logs
        .iter()
        .filter(|(_, m)| m.starts_with("zero reading"))
        .collect();
    assert_eq!(zero_logs.len(), 2, "{:?}", again.3.logs);
    let (t_rezero, msg) = zero_logs[1];
    assert!(
        msg.starts_with("zero reading before plan segment 1: applied from"),
        "{msg}"
    );
    let n: u64 = msg.split_whitespace().find_map(|w| w.parse().ok()).unwrap();
    // The window is ZERO_S of samples at 1 kHz after the settle time (the Stop ends it
    // within a batch).
    assert!((460..=540).contains(&n), "{msg}");
    assert!(!plain
        .3
        .logs
        .iter()
        .any(|(_, m)| m.contains("before plan segment")));
    // Sensor a drifted by the drift rate over the time between the two windows (the first
    // ends at the origin, the second just before segment 1's warm-up edge).
    let elapsed_s = t_rezero - ZERO_S / 2.0 - (-ZERO_S / 2.0);
    let wanted = DRIFT_V_PER_S * elapsed_s;
    assert!(elapsed_s > 12.0, "{elapsed_s}");
    assert!(
        ((a1 - a0) - wanted).abs() < 0.1 * wanted,
        "sensor a moved {} V, the drift {wanted} V",
        a1 - a0
    );
    assert!((b1 - b0).abs() < 2e-4, "sensor b moved {} V", b1 - b0);
    // Both segments ran to their end, with the same number of cycles as without.
    for s in [&plain.3.results, &again.3.results] {
        assert_eq!(s.len(), 2);
        assert!(
            s.iter()
                .all(|r| r.status == SegmentStatus::Completed && r.cycles == 8),
            "{s:#?}"
        );
    }
    // The inputs replayed through a fresh core: the same zero, the same results.
    let (cfg, inputs, core, seen) = again;
    let mut replay = HostCore::new(cfg).unwrap();
    let mut seen2 = Seen::default();
    for m in &inputs {
        replay.on_unit_msg(m, &mut seen2).unwrap();
    }
    replay.emit_summary("Replayed", &mut seen2);
    assert_eq!(offsets(&replay), offsets(&core));
    assert_eq!(seen2.results, seen.results);
    assert_eq!(seen2.logs, seen.logs);
}

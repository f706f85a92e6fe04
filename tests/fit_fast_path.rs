//! The fit's fast path (the host core replayed once, recording its model's part; then only
//! the model per trial pump, `fit::series::Prepared`) against the full replay of the host
//! core with the trial pump (`fit::series::replay_summary` / `replay_series`), for several
//! parameter sets: on a simulated recording, on the recording with corrupted and dropped
//! frames (step events filled from the schedule), and on a run with a link gap and a
//! restart. The objective and the Jacobian's series must agree to 1e-9 relative (the fast
//! path solves the membranes' contact radii only where a flow or volume is needed, so its
//! Newton iterations start elsewhere: they agree to their tolerance, ~1e-12, not to the bit).

use firmware_protocol::{
    ChannelMask, HostMsg, StartTime, UnitConfig, UnitMicros, UnitMsg, PROTOCOL_VERSION,
};
use pumpbench_analysis::fit::{
    objective,
    series::{prepare, replay_series, replay_summary},
    simulated::{sim_core_config, simulate_recording, SimSpec},
    FitParam,
};
use pumpbench_host_core::{
    core::{CoreConfig, QavMode},
    table::{line_states, unit_table},
};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, Preset, Pump},
    sequence::Sequence,
};
use pumpbench_record::inputs::{load_inputs, CoreInput};
use pumpbench_unit::{SimUnit, UnitSettings};
use std::path::Path;

/// Relative agreement asked of the objective and of every model sample.
const TOLERANCE: f64 = 1e-9;

/// The nominal pump with parameters scaled: (E, η, R_hyd chamber, throttle) factors.
fn scaled(nominal: &Pump, f: [f64; 4]) -> Pump {
    let mut p = nominal.clone();
    for (q, k) in [
        FitParam::YoungsModulus,
        FitParam::Viscosity,
        FitParam::RHydChamber,
        FitParam::ThrottleArea,
    ]
    .into_iter()
    .zip(f)
    {
        let v = q.get(&p) * k;
        q.set(&mut p, v);
    }
    p
}

const SETS: [[f64; 4]; 4] = [
    [1.0, 1.0, 1.0, 1.0],
    [1.2, 0.8, 1.0, 1.0],
    [0.9, 1.1, 1.3, 0.9],
    [1.1, 0.75, 0.8, 1.15],
];

/// Compares both paths on `cfg` and `inputs` for every parameter set; returns the
/// objectives.
fn agree(what: &str, cfg: &CoreConfig, inputs: &[CoreInput]) -> Vec<f64> {
    let prepared = prepare(cfg, inputs).unwrap();
    assert!(prepared.trace_len() > 0, "{what}: empty trace");
    let mut objectives = Vec::new();
    for f in SETS {
        let pump = scaled(&cfg.pump, f);
        let full = replay_summary(cfg, &pump, inputs).unwrap();
        let fast = prepared.summary(&pump, 1).unwrap();
        let fast2 = prepared.summary(&pump, 3).unwrap();
        assert_eq!(
            fast, fast2,
            "{what} {f:?}: the thread count changed the result"
        );
        // The least-squares solver's residual vector: the same summary, independent of the
        // threads, and its mean square is the full replay's RMS².
        let (rs, res) = prepared.residuals(&pump, 1).unwrap();
        assert_eq!(rs, fast, "{what} {f:?}: residuals' summary");
        assert_eq!(res, prepared.residuals(&pump, 3).unwrap().1, "{what} {f:?}");
        let rms = full.q_rms_diff_ul_s.unwrap();
        let from_res = (res.iter().map(|e| e * e).sum::<f64>() / res.len() as f64).sqrt();
        assert!(
            (from_res - rms).abs() <= TOLERANCE * rms,
            "{what} {f:?}: RMS {rms} by the full replay, {from_res} from {} residuals",
            res.len()
        );
        let (a, b) = (objective(&full, 10.0), objective(&fast, 10.0));
        assert!(a.is_finite() && a > 0.0, "{what} {f:?}: objective {a}");
        assert!(
            (a - b).abs() <= TOLERANCE * a,
            "{what} {f:?}: objective {a} by the full replay, {b} by the fast path"
        );
        for (x, y, name) in [
            (full.q_rms_diff_ul_s, fast.q_rms_diff_ul_s, "RMS"),
            (full.q_av_model_ul_s, fast.q_av_model_ul_s, "model Q_av"),
        ] {
            let (x, y) = (x.unwrap(), y.unwrap());
            assert!(
                (x - y).abs() <= TOLERANCE * x.abs(),
                "{what} {f:?}: {name} {x} vs {y}"
            );
        }
        // Everything else in the summary comes from the measured side: equal.
        let mut same = fast.clone();
        same.q_rms_diff_ul_s = full.q_rms_diff_ul_s;
        same.q_av_model_ul_s = full.q_av_model_ul_s;
        assert_eq!(same, full, "{what} {f:?}");
        // The Jacobian's series: the same samples, measured equal, model within tolerance.
        let (_, sf) = replay_series(cfg, &pump, inputs).unwrap();
        let (_, sq) = prepared.series(&pump, 2).unwrap();
        assert!(!sf.t_s.is_empty());
        assert_eq!(sf.t_s, sq.t_s, "{what} {f:?}");
        assert_eq!(sf.cycle, sq.cycle);
        assert_eq!(sf.cycles, sq.cycles);
        assert_eq!(sf.q_measured_ul_s, sq.q_measured_ul_s);
        let scale = sf.q_model_ul_s.iter().fold(0.0f64, |m, q| m.max(q.abs()));
        for (i, (x, y)) in sf.q_model_ul_s.iter().zip(&sq.q_model_ul_s).enumerate() {
            assert!(
                (x - y).abs() <= TOLERANCE * scale,
                "{what} {f:?}: model Q at t = {} s: {x} vs {y}",
                sf.t_s[i]
            );
        }
        objectives.push(a);
    }
    // The parameter sets are far apart: agreeing to 1e-9 is not agreeing on a constant.
    for w in objectives.windows(2) {
        assert!((w[0] / w[1] - 1.0).abs() > 1e-3, "{what}: {objectives:?}");
    }
    objectives
}

#[test]
fn the_fast_path_gives_the_full_replays_objective_on_a_simulated_recording() {
    let nominal = Pump::preset(Preset::III);
    let truth = scaled(&nominal, [1.1, 0.9, 1.1, 1.0]);
    let sim = simulate_recording(&SimSpec::new(nominal, truth, 40e3, 5.0, 12.0, 3)).unwrap();
    agree("simulated", &sim.cfg, &sim.inputs);
}

#[test]
fn the_fast_path_follows_the_schedule_over_lost_step_events() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/pump3-30kpa-5hz-faults.mcap");
    let rec = load_inputs(&path).unwrap();
    agree("faults recording", &rec.cfg, &rec.inputs);
}

/// The core's inputs from the unit's messages (none while the link is down); the unit
/// time of a step event among them.
fn take(out: Vec<UnitMsg>, inputs: &mut Vec<CoreInput>, up: bool) -> Option<u64> {
    let mut edge = None;
    for m in out.into_iter().filter(|_| up) {
        match m {
            UnitMsg::StepEvent {
                step_index,
                cycle_index,
                t_edge_us,
                lines,
            } => {
                edge = Some(t_edge_us.0);
                inputs.push(CoreInput::Step {
                    step_index,
                    cycle_index,
                    t_unit_us: t_edge_us.0,
                    lines,
                });
            }
            UnitMsg::SampleBatch(b) => inputs.push(CoreInput::Batch(Box::new(b))),
            _ => {}
        }
    }
    edge
}

/// The unit on a 1 ms clock, with the heartbeat while the link is up.
struct Bench {
    unit: SimUnit,
    inputs: Vec<CoreInput>,
    now_us: u64,
    heartbeat: u32,
}

impl Bench {
    fn send(&mut self, msg: &HostMsg) -> Option<u64> {
        let mut out = Vec::new();
        self.unit.on_message(UnitMicros(self.now_us), msg, &mut out);
        take(out, &mut self.inputs, true)
    }

    fn run_for(&mut self, dt_us: u64, up: bool) -> Option<u64> {
        let end = self.now_us + dt_us;
        let mut edge = None;
        while self.now_us < end {
            self.now_us += 1_000;
            if up && self.now_us % 100_000 == 0 {
                self.heartbeat += 1;
                let hb = HostMsg::Heartbeat {
                    counter: self.heartbeat,
                };
                self.send(&hb);
            }
            let mut out = Vec::new();
            self.unit.advance(UnitMicros(self.now_us), &mut out);
            edge = edge.or(take(out, &mut self.inputs, up));
        }
        edge
    }

    /// Hello, Configure, the warm-up edge now, Start one period (6 steps of 0.2 s) later.
    fn start(&mut self, config: UnitConfig, warm_up: [bool; 3]) {
        let mut edge = None;
        for msg in [
            HostMsg::Hello {
                protocol_version: PROTOCOL_VERSION,
            },
            HostMsg::Configure(config),
            HostMsg::SetLinesNow {
                lines: line_states(warm_up),
            },
        ] {
            edge = edge.or(self.send(&msg));
        }
        edge = edge.or(self.run_for(2_000, true));
        let edge = edge.expect("the warm-up edge");
        self.send(&HostMsg::Start {
            start: StartTime::At(UnitMicros(edge + 1_200_000)),
        });
    }
}

/// A run of the simulated unit with the link cut for 2 s at 5.1 s and the sequence
/// restarted as the session does it; the unit's clock restarted when `reset`.
fn run_with_gap(reset: bool) -> (CoreConfig, Vec<CoreInput>) {
    let drive = Drive {
        p0_pa: 30e3,
        freq_hz: 5.0,
        sequence: Sequence::default(),
    };
    let mut cfg = sim_core_config(&Pump::preset(Preset::III), &drive);
    cfg.q_av = QavMode::Given {
        q_av_m3_s: 0.2 * M3_PER_UL,
    };
    let config = UnitConfig {
        p0_pa: [30_000; 3],
        pressure_limit_pa: 80_000,
        sample_rate_hz: 1_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 40,
        sequence: unit_table(&drive.sequence).unwrap(),
        step_period_us: 200_000,
        heartbeat_timeout_ms: 500,
    };
    let truth = scaled(&Pump::preset(Preset::III), [1.1, 0.9, 1.0, 1.0]);
    let unit = || SimUnit::new(UnitSettings::new(truth.clone())).unwrap();
    let warm_up = drive.sequence.warm_up_states();
    let mut b = Bench {
        unit: unit(),
        inputs: Vec::new(),
        now_us: 0,
        heartbeat: 0,
    };
    b.start(config.clone(), warm_up);
    b.run_for(5_100_000, true);
    b.inputs.push(CoreInput::Lost("test: cut".into()));
    b.run_for(2_000_000, false);
    if reset {
        b.unit = unit();
        b.now_us = 0;
    }
    b.inputs.push(CoreInput::Restored(2.0, 1));
    b.start(config, warm_up);
    b.run_for(8_000_000, true);
    (cfg, b.inputs)
}

#[test]
fn the_fast_path_handles_a_link_gap_and_the_restart_as_the_core_does() {
    for reset in [false, true] {
        let (cfg, inputs) = run_with_gap(reset);
        let full = replay_summary(&cfg, &cfg.pump, &inputs).unwrap();
        assert_eq!(full.gaps, 1, "reset {reset}: {full:?}");
        agree(&format!("gap (clock reset {reset})"), &cfg, &inputs);
    }
}

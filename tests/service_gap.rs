//! A link gap through the host core, sans-IO: the simulated unit and the core on one test
//! clock, the link cut for 3 s mid-run and the sequence restarted as the session does it
//! (Hello, Configure, warm-up edge, Start one period later). Against the same run without
//! the gap: the averages over whole steady cycles are unchanged, the gap is marked, and the
//! run's time axis follows the unit's clock when it ran on, and the host's when it restarted.

use firmware_protocol::{
    ChannelMask, HostMsg, RunState, StartTime, UnitConfig, UnitMicros, UnitMsg, PROTOCOL_VERSION,
};
use pumpbench_bench::balance::WATER_DENSITY_20C_KG_M3;
use pumpbench_host_core::{
    core::{CoreConfig, HostCore, QavMode, Summary},
    events::{At, EventSink, RunEvent},
    table::{line_states, unit_table},
    topics::{CycleQav, LinkGap},
};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, Preset, Pump},
    sequence::Sequence,
};
use pumpbench_unit::{SimUnit, UnitSettings};

const P0_PA: f64 = 30e3;
const FREQ_HZ: f64 = 5.0;
const Q_AV_UL_S: f64 = 0.2;
const TICK_US: u64 = 1_000;

/// The `/link/gap` and `/cycle/qav` records.
#[derive(Default)]
struct Gaps(Vec<LinkGap>, Vec<CycleQav>);

impl EventSink for Gaps {
    fn emit(&mut self, _at: At, ev: RunEvent) {
        match ev {
            RunEvent::LinkGap(g) => self.0.push(g),
            RunEvent::CycleQav(c) => self.1.push(c),
            _ => {}
        }
    }
}

fn drive() -> Drive {
    Drive {
        p0_pa: P0_PA,
        freq_hz: FREQ_HZ,
        sequence: Sequence::default(),
    }
}

fn core() -> HostCore {
    core_with(QavMode::Given {
        q_av_m3_s: Q_AV_UL_S * M3_PER_UL,
    })
}

fn core_with(q_av: QavMode) -> HostCore {
    HostCore::new(CoreConfig::new(
        Pump::preset(Preset::I),
        drive(),
        1000,
        q_av,
    ))
    .unwrap()
}

fn unit_config() -> UnitConfig {
    let d = drive();
    UnitConfig {
        p0_pa: [P0_PA as i32; 3],
        pressure_limit_pa: 80_000,
        sample_rate_hz: 1_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 40,
        sequence: unit_table(&d.sequence).unwrap(),
        step_period_us: (1e6 / FREQ_HZ) as u32,
        heartbeat_timeout_ms: 500,
    }
}

/// The unit and the core on one clock; messages pass while the link is up.
struct Bench {
    unit: SimUnit,
    core: HostCore,
    sink: Gaps,
    /// Unit time now, µs.
    now_us: u64,
    link_up: bool,
    heartbeat: u32,
    last_step: Option<UnitMsg>,
    /// Unit time window in which every message but Status is lost (lost output), µs.
    mute: Option<(u64, u64)>,
    /// Time the unit spent running its table, s (what a balance sees pumped).
    running_s: f64,
    /// Balance readings every 200 ms: every `unstable_every`-th one is marked unstable
    /// and off by a growing amount.
    balance: Option<u64>,
    readings: u64,
    /// Unit time of the first warm-up edge (the run's origin), µs.
    origin_us: Option<u64>,
}

impl Bench {
    fn new() -> Self {
        Bench {
            unit: SimUnit::new(UnitSettings::new(Pump::preset(Preset::I))).unwrap(),
            core: core(),
            sink: Gaps::default(),
            now_us: 0,
            link_up: true,
            heartbeat: 0,
            last_step: None,
            mute: None,
            running_s: 0.0,
            balance: None,
            readings: 0,
            origin_us: None,
        }
    }

    /// A bench whose core fits Q_av from a balance reading every 200 ms.
    fn with_balance(unstable_every: u64) -> Self {
        let mut b = Bench::new();
        b.core = core_with(QavMode::Balance {
            water_density_kg_m3: WATER_DENSITY_20C_KG_M3,
            steady_from_s: 2.0 * 6.0 / FREQ_HZ,
            min_readings: 5,
        });
        b.balance = Some(unstable_every);
        b
    }

    fn deliver(&mut self, out: Vec<UnitMsg>) {
        if !self.link_up {
            return;
        }
        for m in out {
            let muted = self
                .mute
                .is_some_and(|(a, b)| (a..b).contains(&self.now_us));
            if muted && !matches!(m, UnitMsg::Status { .. }) {
                continue;
            }
            if let UnitMsg::StepEvent { t_edge_us, .. } = &m {
                self.last_step = Some(m.clone());
                self.origin_us.get_or_insert(t_edge_us.0);
            }
            self.core.on_unit_msg(&m, &mut self.sink).unwrap();
        }
    }

    fn send(&mut self, msg: HostMsg) {
        let mut out = Vec::new();
        self.unit
            .on_message(UnitMicros(self.now_us), &msg, &mut out);
        self.deliver(out);
    }

    /// Runs the clock for `dt_s`, with a heartbeat every 100 ms while the link is up.
    fn run_for(&mut self, dt_s: f64) {
        let end = self.now_us + (dt_s * 1e6) as u64;
        while self.now_us < end {
            self.now_us += TICK_US;
            if self.link_up && self.now_us % 100_000 == 0 {
                self.heartbeat += 1;
                let hb = HostMsg::Heartbeat {
                    counter: self.heartbeat,
                };
                self.send(hb);
            }
            let mut out = Vec::new();
            self.unit.advance(UnitMicros(self.now_us), &mut out);
            self.deliver(out);
            if self.unit.state() == RunState::Running {
                self.running_s += TICK_US as f64 * 1e-6;
            }
            self.read_balance();
        }
    }

    /// The balance (it reads on, whatever the link): the mass of what the pump pumped at
    /// Q_AV_UL_S while the unit ran its table, stamped on the host clock (here the unit's).
    fn read_balance(&mut self) {
        let (Some(every), Some(origin)) = (self.balance, self.origin_us) else {
            return;
        };
        if self.now_us % 200_000 != 0 {
            return;
        }
        self.readings += 1;
        let unstable = every > 0 && self.readings % every == 0;
        let t_s = (self.now_us - origin) as f64 * 1e-6;
        // An unsettled reading, further off the later it comes (0.5 mg per 10 s).
        let mass_kg = 20e-3
            + WATER_DENSITY_20C_KG_M3 * Q_AV_UL_S * M3_PER_UL * self.running_s
            + if unstable { 0.5e-6 * t_s / 10.0 } else { 0.0 };
        self.core.on_balance(t_s, mass_kg, !unstable).unwrap();
    }

    /// Hello, Configure, the warm-up edge now, Start one period after it.
    fn start_sequence(&mut self) {
        self.send(HostMsg::Hello {
            protocol_version: PROTOCOL_VERSION,
        });
        self.send(HostMsg::Configure(unit_config()));
        self.last_step = None;
        self.send(HostMsg::SetLinesNow {
            lines: line_states(drive().sequence.warm_up_states()),
        });
        self.run_for(0.002);
        let Some(UnitMsg::StepEvent { t_edge_us, .. }) = self.last_step else {
            panic!("no warm-up edge");
        };
        let period_us = (6.0 * 1e6 / FREQ_HZ) as u64;
        self.send(HostMsg::Start {
            start: StartTime::At(UnitMicros(t_edge_us.0 + period_us)),
        });
    }

    fn summary(&self) -> Summary {
        self.core.summary()
    }
}

const RUN_S: f64 = 24.0;
const LOST_AT_S: f64 = 7.1;
const GAP_S: f64 = 3.0;

fn reference() -> Summary {
    let mut b = Bench::new();
    b.start_sequence();
    b.run_for(RUN_S);
    b.summary()
}

/// The run with a gap; `restart_unit` replaces the unit by a fresh one (its clock from 0).
fn with_gap(restart_unit: bool) -> (Summary, Vec<LinkGap>, f64, u64) {
    let b = bench_with_gap(restart_unit);
    let end_s = b.core.run_time_s();
    let inferred = b.core.inferred_edges();
    (b.summary(), b.sink.0, end_s, inferred)
}

/// Runs `b` through the sequence with the cut of `with_gap`.
fn gap_run(b: &mut Bench, restart_unit: bool) {
    b.start_sequence();
    b.run_for(LOST_AT_S);
    b.link_up = false;
    b.core.on_link_lost("test: cut", &mut b.sink).unwrap();
    b.run_for(GAP_S);
    if restart_unit {
        b.unit = SimUnit::new(UnitSettings::new(Pump::preset(Preset::I))).unwrap();
        b.now_us = 0;
    }
    b.link_up = true;
    b.core.on_link_restored(GAP_S, 2);
    b.start_sequence();
    b.run_for(RUN_S - LOST_AT_S - GAP_S);
}

/// The bench after the run with a gap.
fn bench_with_gap(restart_unit: bool) -> Bench {
    let mut b = Bench::new();
    gap_run(&mut b, restart_unit);
    b
}

#[test]
fn no_per_cycle_record_is_cut_by_the_gap_and_the_restart_cycle_is_not_steady() {
    for reset in [false, true] {
        let b = bench_with_gap(reset);
        let (gaps, cycles) = (&b.sink.0, &b.sink.1);
        let (lost, resumed) = (gaps[1].t_lost_s, gaps[1].t_s);
        assert!(!cycles.is_empty());
        for c in cycles {
            assert!(
                c.t_end_s <= lost || c.t_start_s >= resumed,
                "reset {reset}: {c:?} overlaps the gap {lost}..{resumed}"
            );
            assert_eq!(c.q_av_measured_ul_s.is_some(), c.residual_ul_s.is_some());
        }
        // Q_av given by hand: calibrated from the first steady cycle the calibrator has
        // averaged on, in each segment.
        let uncalibrated: Vec<u32> = cycles
            .iter()
            .filter(|c| c.q_av_measured_ul_s.is_none())
            .map(|c| c.cycle_index)
            .collect();
        assert!(uncalibrated.len() <= 2, "reset {reset}: {uncalibrated:?}");
        let before = cycles.iter().filter(|c| c.t_end_s <= lost).count();
        let after: Vec<&CycleQav> = cycles.iter().filter(|c| c.t_start_s >= resumed).collect();
        assert!(
            before >= 3 && after.len() >= 5,
            "{before} / {}",
            after.len()
        );
        // The first cycle after the restart (one period after the restart edge) is not
        // steady: the first record starts a period later.
        let period_s = 6.0 / FREQ_HZ;
        assert!(
            after[0].t_start_s > resumed + 1.5 * period_s,
            "reset {reset}: first record after the gap {:?}, restart at {resumed}",
            after[0]
        );
        // Every cycle written is counted in the summary's averages: the same cycles.
        let s = b.summary();
        let mean_model =
            cycles.iter().map(|c| c.q_av_model_ul_s).sum::<f64>() / cycles.len() as f64;
        let q = s.q_av_model_ul_s.unwrap();
        assert!((mean_model - q).abs() < 1e-3 * q, "{mean_model} vs {q}");
    }
}

#[test]
fn a_gap_leaves_the_steady_averages_unchanged_and_is_marked() {
    let r = reference();
    assert_eq!(r.gaps, 0);
    for reset in [false, true] {
        let (s, gaps, end_s, inferred) = with_gap(reset);
        assert_eq!(
            inferred, 0,
            "every edge after the restart is matched to its step event"
        );
        assert_eq!(s.gaps, 1, "reset {reset}: {s:?}");
        assert_eq!(gaps.len(), 2, "{gaps:?}");
        assert_eq!(gaps[0].event, LinkGap::LOST);
        assert_eq!(gaps[0].reason, "test: cut");
        let g = &gaps[1];
        assert_eq!(g.event, LinkGap::RESUMED);
        assert_eq!(g.unit_clock_reset, reset, "{g:?}");
        assert_eq!(g.attempts, 2);
        assert_eq!(g.wall_gap_s, GAP_S);
        // The gap runs from the last sample before the cut (the last whole batch, 40 ms)
        // to the restart edge.
        assert!(
            g.gap_s >= GAP_S - 1e-9 && g.gap_s < GAP_S + 0.045,
            "gap {} s for a {GAP_S} s cut",
            g.gap_s
        );
        assert_eq!(s.gap_s, g.gap_s);
        // The run's time axis: continuous across the gap either way.
        assert!(
            (end_s - (RUN_S - 0.2)).abs() < 0.3,
            "the run ends at {end_s} s"
        );
        // Fewer whole cycles, but the same averages over the steady ones.
        // The cut loses its own 3 s, the cycle it falls in and the 1.2 s warm-up period.
        assert!(
            s.cycles + 4 <= r.cycles && s.cycles + 6 >= r.cycles,
            "{} cycles with the gap vs {} without",
            s.cycles,
            r.cycles
        );
        let (qm, qr) = (s.q_av_model_ul_s.unwrap(), r.q_av_model_ul_s.unwrap());
        assert!(
            (qm / qr - 1.0).abs() < 2e-3,
            "model Q_av {qm} with the gap vs {qr} without"
        );
        let q = s.q_av_measured_ul_s.unwrap();
        assert!(
            (q - Q_AV_UL_S).abs() < 2e-4,
            "calibrated Q_av {q} vs the given {Q_AV_UL_S}"
        );
        let (rs, rr) = (s.q_rms_diff_ul_s.unwrap(), r.q_rms_diff_ul_s.unwrap());
        assert!(
            rs < 1.5 * rr + 0.01,
            "RMS(measured − model) {rs} with the gap vs {rr} without: the restart is aligned"
        );
        assert_eq!(s.dropped, 0, "a gap is not counted as dropped samples");
    }
}

/// The balance's Q_av across a gap: the readings taken while the link is down and during
/// the restart's warm-up (no pumping) are left out, and the mass step of the gap (the unit
/// pumps on until its watchdog vents) gets its own intercept. Unstable readings (`?`,
/// off by 0.05 mg/s here) are left out of the fit.
#[test]
fn the_balance_q_av_holds_across_a_gap_and_ignores_unstable_readings() {
    for (unstable_every, gap) in [(0, false), (0, true), (4, false), (4, true)] {
        let mut b = Bench::with_balance(unstable_every);
        if gap {
            gap_run(&mut b, false);
        } else {
            b.start_sequence();
            b.run_for(RUN_S);
        }
        let s = b.summary();
        let q = s.q_av_balance_ul_s.expect("Q_av from the balance");
        let se = s.q_av_balance_stderr_ul_s.unwrap();
        assert!(
            (q / Q_AV_UL_S - 1.0).abs() < 2e-3,
            "unstable every {unstable_every}, gap {gap}: Q_av {q} ± {se} µL/s vs {Q_AV_UL_S} pumped"
        );
    }
}

/// A whole steady cycle whose output (samples and step events) is lost, the link up
/// (Status still answers): left out of the averages, not counted as a cycle of no flow.
#[test]
fn a_cycle_without_samples_is_left_out_of_the_averages() {
    let r = reference();
    let mut b = Bench::new();
    b.start_sequence();
    let t0 = b.origin_us.expect("warm-up edge") + 1_200_000;
    // Cycle 6 and a bit either side: 1.5 s of output lost.
    b.mute = Some((t0 + 6 * 1_200_000 - 150_000, t0 + 7 * 1_200_000 + 150_000));
    b.run_for(RUN_S);
    let s = b.summary();
    assert!(s.dropped > 1000, "{} samples lost", s.dropped);
    let (qm, qr) = (s.q_av_model_ul_s.unwrap(), r.q_av_model_ul_s.unwrap());
    assert!(
        (qm / qr - 1.0).abs() < 2e-3,
        "model Q_av {qm} with a lost cycle vs {qr} without"
    );
    let q = s.q_av_measured_ul_s.unwrap();
    assert!(
        (q - Q_AV_UL_S).abs() < 2e-3,
        "calibrated Q_av {q} vs the given {Q_AV_UL_S}"
    );
}

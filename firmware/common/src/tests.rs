//! Host tests of the timer-driven edges ([`crate::edges`]) with the unit core: a simulated
//! compare timer (its interrupt fires when the clock's low 32 bits reach the armed value,
//! or at once when armed late, never while masked) and a main loop whose passes come
//! 1–300 µs apart and whose sampling takes time, as a firmware's does while it encodes.
//! Run: `cargo test -p pumpbench-fw-common --target x86_64-unknown-linux-gnu` in firmware/.

use std::vec::Vec;

use firmware_protocol::{
    ChannelMask, FaultCode, HostMsg, LineState, LineStates, StartTime, UnitConfig, UnitMicros,
    UnitMsg,
};
use pumpbench_unit_core::{Board, Counts, UnitCore, UnitIdentity};

use crate::edges::{EdgeTimer, TimedEdges};

/// A small deterministic generator (xorshift64).
struct Rng(u64);

impl Rng {
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % n.max(1)
    }
}

fn word_of(lines: LineStates) -> u32 {
    let code = |s: LineState| match s {
        LineState::High => 1,
        LineState::Low => 2,
        LineState::Vented => 0,
    };
    // Never 0: bit 8 marks a valid word.
    0x100 | code(lines.v1) | code(lines.c) << 2 | code(lines.v2) << 4
}

/// The compare timer and the outputs.
#[derive(Default)]
struct SimTimer {
    now: u64,
    /// The armed compare value and word.
    armed: Option<(u32, u32)>,
    pending: bool,
    masked: u32,
    fired: Option<(u32, u32)>,
    out: u32,
    /// Every write of the outputs: (time, word, by the interrupt).
    writes: Vec<(u64, u32, bool)>,
}

impl SimTimer {
    fn interrupt(&mut self) {
        self.pending = false;
        if let Some((_, word)) = self.armed.take() {
            self.out = word;
            self.writes.push((self.now, word, true));
            self.fired = Some((word, self.now as u32));
        }
    }

    /// Time passes (not masked): the compare matches when the low 32 bits reach its value.
    fn pass(&mut self, us: u64) {
        assert_eq!(self.masked, 0);
        if let Some((due_low, _)) = self.armed {
            let ahead = u64::from(due_low.wrapping_sub(self.now as u32));
            if ahead > 0 && ahead <= us {
                self.now += ahead;
                self.interrupt();
                self.now += us - ahead;
                return;
            }
        }
        self.now += us;
    }
}

impl EdgeTimer for SimTimer {
    fn word(&self, lines: LineStates) -> u32 {
        word_of(lines)
    }
    fn arm(&mut self, due_low: u32, word: u32) {
        self.armed = Some((due_low, word));
        // At or past the value: the software compare event (the interrupt pends).
        if (self.now as u32).wrapping_sub(due_low) < 1 << 31 {
            self.pending = true;
        }
    }
    fn disarm(&mut self) {
        self.armed = None;
        self.pending = false;
    }
    fn take_fired(&mut self) -> Option<(u32, u32)> {
        self.fired.take()
    }
    fn write(&mut self, word: u32) {
        self.out = word;
        self.writes.push((self.now, word, false));
    }
    fn now(&mut self) -> u64 {
        self.now
    }
    fn masked<R>(&mut self, f: impl FnOnce(&mut Self) -> R) -> R {
        self.masked += 1;
        let r = f(self);
        self.masked -= 1;
        if self.masked == 0 && self.pending {
            self.interrupt();
        }
        r
    }
}

struct SimBoard {
    edges: TimedEdges,
    timer: SimTimer,
    rng: Rng,
}

impl Board for SimBoard {
    fn set_lines(&mut self, due: UnitMicros, lines: LineStates) -> UnitMicros {
        self.edges.set_lines(&mut self.timer, due, lines)
    }

    fn sample(&mut self, _t: UnitMicros) -> Counts {
        // Taking and batching a sample takes time; an encode now and then takes longer.
        let us = if self.rng.below(50) == 0 {
            self.rng.below(250)
        } else {
            self.rng.below(4)
        };
        self.timer.pass(us);
        [2048; 5]
    }
}

fn identity() -> UnitIdentity {
    UnitIdentity::reference(10_000)
}

fn config() -> UnitConfig {
    let mut sequence = heapless::Vec::new();
    let (h, l, v) = (LineState::High, LineState::Low, LineState::Vented);
    for (v1, c, v2) in [(h, l, l), (h, h, l), (l, h, v), (v, v, h)] {
        let _ = sequence.push(LineStates { v1, c, v2 });
    }
    UnitConfig {
        p0_pa: [20_000; 3],
        pressure_limit_pa: 40_000,
        // 10 kHz: a sample period of 100 µs, shorter than the loop's longest passes.
        sample_rate_hz: 10_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 48,
        sequence,
        step_period_us: 2_000,
        heartbeat_timeout_ms: 50,
    }
}

fn any_lines(rng: &mut Rng) -> LineStates {
    let s = |r: u64| match r {
        0 => LineState::High,
        1 => LineState::Low,
        _ => LineState::Vented,
    };
    LineStates {
        v1: s(rng.below(3)),
        c: s(rng.below(3)),
        v2: s(rng.below(3)),
    }
}

/// The longest gap between two loop passes, µs (three sample periods).
const MAX_PASS_US: u64 = 300;

/// A host message at the simulated now, then the arming after it.
fn send(core: &mut UnitCore, board: &mut SimBoard, out: &mut Vec<UnitMsg>, msg: HostMsg) {
    let now = UnitMicros(board.timer.now);
    core.on_message(now, &msg, board, &mut |m| out.push(m));
    board
        .edges
        .sync(&mut board.timer, core.next_output(), core.lines());
}

/// One simulated run from unit time `boot` (near a 32-bit wrap of the compare when asked).
fn run(seed: u64, boot: u64) {
    let mut rng = Rng(seed | 1);
    let mut board = SimBoard {
        edges: TimedEdges::new(),
        timer: SimTimer {
            now: boot,
            out: word_of(LineStates::VENTED),
            ..SimTimer::default()
        },
        rng: Rng(seed.rotate_left(17) | 1),
    };
    let mut core = UnitCore::new(identity(), UnitMicros(boot)).unwrap();
    let mut out: Vec<UnitMsg> = Vec::new();
    send(
        &mut core,
        &mut board,
        &mut out,
        HostMsg::Configure(config()),
    );
    send(
        &mut core,
        &mut board,
        &mut out,
        HostMsg::Start {
            start: StartTime::At(UnitMicros(boot + 1_000)),
        },
    );
    let mut counter = 0;
    for pass in 0..20_000u32 {
        // The loop's pass: up to 300 µs (three sample periods) after the last.
        let gap = 1 + rng.below(MAX_PASS_US);
        board.timer.pass(gap);
        if pass % 40 == 0 {
            counter += 1;
            send(
                &mut core,
                &mut board,
                &mut out,
                HostMsg::Heartbeat { counter },
            );
        }
        match rng.below(400) {
            0 => {
                let at = UnitMicros(board.timer.now + 1 + rng.below(5_000));
                let lines = any_lines(&mut rng);
                send(
                    &mut core,
                    &mut board,
                    &mut out,
                    HostMsg::ScheduleLines { at_us: at, lines },
                );
            }
            1 => {
                let lines = any_lines(&mut rng);
                send(
                    &mut core,
                    &mut board,
                    &mut out,
                    HostMsg::SetLinesNow { lines },
                );
            }
            2 => send(&mut core, &mut board, &mut out, HostMsg::Vent),
            3 => send(&mut core, &mut board, &mut out, HostMsg::Stop),
            4 | 5 => {
                if rng.below(2) == 0 {
                    send(
                        &mut core,
                        &mut board,
                        &mut out,
                        HostMsg::Configure(config()),
                    );
                }
                let t0 = board.timer.now + rng.below(3_000);
                send(
                    &mut core,
                    &mut board,
                    &mut out,
                    HostMsg::Start {
                        start: StartTime::At(UnitMicros(t0)),
                    },
                );
            }
            _ => {}
        }
        let now = UnitMicros(board.timer.now);
        if core.next_event_due().is_some_and(|t| t <= now) {
            core.advance(now, &mut board, &mut |m| out.push(m));
        }
        board
            .edges
            .sync(&mut board.timer, core.next_output(), core.lines());
        // The outputs are the core's lines, or the planned edge the interrupt has written
        // ahead of the core.
        let plan = core.next_output();
        let ahead =
            plan.is_some_and(|p| p.due.0 <= board.timer.now && board.timer.out == word_of(p.lines));
        assert!(
            board.timer.out == word_of(core.lines()) || ahead,
            "seed {seed} pass {pass}: outputs {:#x}, core {:?}, plan {plan:?}",
            board.timer.out,
            core.lines()
        );
    }

    let edges: Vec<(u8, u64, LineStates)> = out
        .iter()
        .filter_map(|m| match m {
            UnitMsg::StepEvent {
                step_index,
                t_edge_us,
                lines,
                ..
            } => Some((*step_index, t_edge_us.0, *lines)),
            _ => None,
        })
        .collect();
    let sequence_edges = edges.iter().filter(|e| e.0 != 255).count();
    assert!(
        sequence_edges > 500,
        "seed {seed}: {sequence_edges} sequence edges"
    );
    // Every edge reported changed the outputs at the reported time (an edge that shares
    // its time with the next one was overwritten in the same write).
    for (i, &(step, t, lines)) in edges.iter().enumerate() {
        if edges.get(i + 1).is_some_and(|e| e.1 == t) {
            continue;
        }
        assert!(
            board
                .timer
                .writes
                .iter()
                .any(|&(at, w, _)| at == t && w == word_of(lines)),
            "seed {seed}: StepEvent {step} at {t} µs ({lines:?}) was not written then"
        );
    }
    // Sequence edges are written by the interrupt at their due time, although the loop's
    // passes come up to three sample periods apart: no ScheduleMissed.
    let by_interrupt = edges
        .iter()
        .filter(|&&(step, t, _)| {
            step != 255
                && board
                    .timer
                    .writes
                    .iter()
                    .any(|&(at, _, isr)| isr && at == t)
        })
        .count();
    assert!(
        by_interrupt * 10 >= sequence_edges * 9,
        "seed {seed}: {by_interrupt} of {sequence_edges} sequence edges by the interrupt"
    );
    // The one compare holds the next output change only: an edge due less than a loop pass
    // after the one before it is written by the loop, and reported late (ScheduleMissed)
    // when that is more than a sample period. Every ScheduleMissed is such an edge.
    let mut missed = 0;
    for m in &out {
        if let UnitMsg::Fault {
            code: FaultCode::ScheduleMissed,
            t_unit_us,
            ..
        } = m
        {
            missed += 1;
            let due = t_unit_us.0;
            let crowded = edges
                .iter()
                .any(|&(_, t, _)| t < due && due - t <= MAX_PASS_US + 300);
            assert!(
                crowded,
                "seed {seed}: an edge due at {due} µs was late with no edge just before it"
            );
        }
    }
    assert!(
        missed * 100 <= sequence_edges,
        "seed {seed}: {missed} ScheduleMissed of {sequence_edges} sequence edges"
    );
}

#[test]
fn timer_driven_edges_are_written_on_time_and_the_outputs_follow_the_core() {
    for seed in 1..=6u64 {
        run(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15), 5_000_000);
    }
}

#[test]
fn timer_driven_edges_across_the_compare_s_32_bit_wrap() {
    for seed in 1..=3u64 {
        // The run crosses 2³² µs of unit time (the compare's low 32 bits wrap).
        run(
            seed.wrapping_mul(0xD1B5_4A32_D192_ED03),
            (1 << 32) - 2_000_000,
        );
    }
}

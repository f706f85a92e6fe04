//! The Nucleo's hardware behind the core's [`Board`]: six valve outputs on GPIOB (through
//! a ULN2803A to the solenoids) and ADC1's scans, one per sample period, triggered by TIM2
//! and written by DMA into a ring.
//!
//! Edges are timer-driven: after every call into the core the main loop hands the core's
//! next planned output change ([`UnitCore::next_output`]) to [`Nucleo::sync`], which arms
//! TIM5's compare with it; the compare interrupt writes all six outputs at the due time.
//! When the core later processes that edge, [`Board::set_lines`] finds it written and
//! returns the time the interrupt wrote it (so StepEvent times and the core's
//! `ScheduleMissed` rule see the interrupt's time). An edge the interrupt has not written
//! (armed too late, or not planned: SetLinesNow, Vent, the over-pressure vent) is written
//! by `set_lines` itself at once. A planned edge the core then drops (a message changed
//! the plan after the interrupt wrote it) is undone by `sync`, which writes the core's
//! lines back.
//!
//! Sample k of a run is due at t₀ + k·P. TIM2 starts [`LEAD_US`] before t₀ (Start At) or at
//! once (Start Now), so scan j is complete at `start + j·P + SCAN_US`; the sample due at t
//! is the latest scan complete by then (the same index k for Start At; for Start Now the
//! conversion one period earlier, a fixed lag of at most P). The ring holds
//! [`hw::RING_SCANS`] scans: the main loop must take each within that many periods.

use cortex_m::interrupt;
use firmware_protocol::{LineState, LineStates, UnitConfig, UnitMicros};
use pumpbench_unit_core::{Board, Counts, PlannedOutput};

use crate::{clock, hw};

/// How long before t₀ the sample timer starts, µs (more than one scan).
pub const LEAD_US: u64 = 30;
/// One scan of five channels: 5 × (84 + 12) ADC cycles at 21 MHz, rounded up, µs.
pub const SCAN_US: u64 = 23;

/// An output change armed on TIM5's compare, or written by its interrupt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Edge {
    /// Due time, µs on the unit clock.
    due: u64,
    /// GPIOB's BSRR word.
    word: u32,
}

/// An armed edge the interrupt wrote, not yet taken by the core.
#[derive(Debug, Clone, Copy)]
struct Fired {
    edge: Edge,
    /// When the interrupt wrote it, µs on the unit clock.
    at: u64,
    /// The core's `set_lines` calls at `edge.due` it still answers.
    calls_left: u8,
}

/// Plans further ahead than this are not armed yet (the compare sees 32 bits), µs.
const ARM_HORIZON_US: u64 = 1 << 31;

/// The valves and the ADC.
#[derive(Debug)]
pub struct Nucleo {
    armed_edge: Option<(Edge, u8)>,
    fired: Option<Fired>,
    period_us: u32,
    /// The time to start the sample timer (a Start At ahead).
    armed: Option<u64>,
    /// When the sample timer started (TIM5, µs since boot).
    started: Option<u64>,
}

impl Nucleo {
    /// Every valve off, not sampling.
    pub const fn new() -> Self {
        Nucleo {
            armed_edge: None,
            fired: None,
            period_us: 1_000,
            armed: None,
            started: None,
        }
    }

    /// Starts the sample timer when its time has come; call every loop pass.
    pub fn poll(&mut self, now: UnitMicros) {
        if self.armed.is_some_and(|at| now.0 >= at) {
            self.armed = None;
            self.start();
        }
    }

    /// Arms TIM5's compare with the core's next planned output change (call after every
    /// call into the core, with its `next_output()` and `lines()`), collects what the
    /// interrupt wrote, and undoes a written edge the core no longer plans.
    pub fn sync(&mut self, plan: Option<PlannedOutput>, core_lines: LineStates) {
        let planned = plan.map(|p| {
            let edge = Edge {
                due: p.due.0,
                word: hw::valve_word(valve_bits(p.lines)),
            };
            (edge, p.edges)
        });
        let core_word = hw::valve_word(valve_bits(core_lines));
        // Interrupts masked from here on: straight-line code (the latency bound of an edge
        // includes the longest such section, firmware/README.md).
        interrupt::free(|_| {
            self.collect_fired();
            if let Some(fired) = self.fired {
                if planned.is_some_and(|(edge, _)| edge == fired.edge) {
                    // Written ahead of the core, which has yet to reach it.
                    return;
                }
                // The core has taken it (its plan moved on) or dropped it: the outputs are
                // the core's lines.
                self.fired = None;
                hw::write_valves(core_word);
            }
            let now = clock::now().0;
            match planned {
                Some(p) if self.armed_edge == Some(p) => {}
                Some((edge, calls)) if edge.due.saturating_sub(now) < ARM_HORIZON_US => {
                    self.armed_edge = Some((edge, calls));
                    hw::arm_edge(edge.due as u32, edge.word);
                }
                _ => {
                    self.armed_edge = None;
                    hw::disarm_edge();
                }
            }
        });
    }

    /// Moves what the interrupt wrote (if anything) from the armed edge to `fired`; call
    /// with interrupts masked.
    fn collect_fired(&mut self) {
        let Some((_, at_low)) = hw::take_fired() else {
            return;
        };
        let Some((edge, calls)) = self.armed_edge.take() else {
            return;
        };
        // The interrupt ran at or after the due time (a compare match, or at once for a
        // due time already reached when armed), less than 2³¹ µs later.
        let late = at_low.wrapping_sub(edge.due as u32);
        let late = if late < 1 << 31 { u64::from(late) } else { 0 };
        self.fired = Some(Fired {
            edge,
            at: edge.due + late,
            calls_left: calls,
        });
    }

    fn start(&mut self) {
        let low = hw::start_sampling(self.period_us);
        // The 64-bit time of that TIM5 count (read just before, so at most one wrap back).
        let now = clock::now().0;
        let back = (now as u32).wrapping_sub(low);
        self.started = Some(now - u64::from(back));
    }
}

/// The protocol's valve bits: bit 2i drives line i to +p0, bit 2i+1 to −p0; both off vents.
pub fn valve_bits(lines: LineStates) -> u8 {
    [lines.v1, lines.c, lines.v2]
        .iter()
        .enumerate()
        .fold(0, |bits, (i, s)| match s {
            LineState::High => bits | 1 << (2 * i),
            LineState::Low => bits | 1 << (2 * i + 1),
            LineState::Vented => bits,
        })
}

impl Board for Nucleo {
    fn set_lines(&mut self, due: UnitMicros, lines: LineStates) -> UnitMicros {
        let word = hw::valve_word(valve_bits(lines));
        interrupt::free(|_| {
            self.collect_fired();
            if let Some(fired) = self.fired.as_mut() {
                if fired.edge.due == due.0 && fired.calls_left > 0 {
                    // The interrupt wrote this edge (the outputs after every edge at `due`).
                    fired.calls_left -= 1;
                    return UnitMicros(fired.at);
                }
            }
            // Not written by the timer: at once, and nothing armed may overwrite it
            // (`sync` arms the next plan after this call into the core).
            self.armed_edge = None;
            hw::disarm_edge();
            hw::write_valves(word);
            UnitMicros(clock::now().0.max(due.0))
        })
    }

    fn sample(&mut self, t: UnitMicros) -> Counts {
        let Some(start) = self.started else {
            // Not started (a Start At whose lead the loop missed): start now.
            self.start();
            return self.sample(t);
        };
        let period = u64::from(self.period_us.max(1));
        let first_done = start + SCAN_US + 1;
        // Scan 0 may still be converting (Start Now): wait for it (once per run).
        while clock::now().0 < first_done {}
        let index = t.0.saturating_sub(first_done) / period;
        hw::scan(index)
    }

    fn configured(&mut self, _now: UnitMicros, _config: &UnitConfig, sample_period_us: u32) {
        self.period_us = sample_period_us;
    }

    fn sampling(&mut self, t0: Option<UnitMicros>) {
        hw::stop_sampling();
        self.started = None;
        self.armed = None;
        if let Some(t0) = t0 {
            let at = t0.0.saturating_sub(LEAD_US);
            if clock::now().0 >= at {
                self.start();
            } else {
                self.armed = Some(at);
            }
        }
    }
}

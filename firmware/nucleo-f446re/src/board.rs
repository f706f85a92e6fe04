//! The Nucleo's hardware behind the core's [`Board`]: six valve outputs on GPIOB (through
//! a ULN2803A to the solenoids) and ADC1's scans, one per sample period, triggered by TIM2
//! and written by DMA into a ring.
//!
//! Edges are timer-driven (`pumpbench_fw_common::edges`): after every call into the core
//! the main loop hands the core's next planned output change to [`Nucleo::sync`], which
//! arms TIM5's compare channel 1 with it; the compare interrupt (`hw::on_edge_compare`)
//! writes all six outputs at the due time, and [`Board::set_lines`] answers with that
//! time when the core reaches the edge.
//!
//! Sample k of a run is due at t₀ + k·P. TIM2 starts [`LEAD_US`] before t₀ (Start At) or at
//! once (Start Now), so scan j is complete at `start + j·P + SCAN_US`; the sample due at t
//! is the latest scan complete by then (the same index k for Start At; for Start Now the
//! conversion one period earlier, a fixed lag of at most P). The ring holds
//! [`hw::RING_SCANS`] scans: the main loop must take each within that many periods.

use cortex_m::interrupt;
use firmware_protocol::{LineState, LineStates, UnitConfig, UnitMicros};
use pumpbench_fw_common::edges::{EdgeTimer, TimedEdges};
use pumpbench_unit_core::{Board, Counts, PlannedOutput};

use crate::{clock, hw};

/// How long before t₀ the sample timer starts, µs (more than one scan).
pub const LEAD_US: u64 = 30;
/// One scan of five channels: 5 × (84 + 12) ADC cycles at 21 MHz, rounded up, µs.
pub const SCAN_US: u64 = 23;

/// TIM5's compare and GPIOB's set/reset register, for the timer-driven edges.
#[derive(Debug)]
struct Tim5Edges;

impl EdgeTimer for Tim5Edges {
    fn word(&self, lines: LineStates) -> u32 {
        hw::valve_word(valve_bits(lines))
    }
    fn arm(&mut self, due_low: u32, word: u32) {
        hw::arm_edge(due_low, word);
    }
    fn disarm(&mut self) {
        hw::disarm_edge();
    }
    fn take_fired(&mut self) -> Option<(u32, u32)> {
        hw::take_fired()
    }
    fn write(&mut self, word: u32) {
        hw::write_valves(word);
    }
    fn now(&mut self) -> u64 {
        clock::now().0
    }
    fn masked<R>(&mut self, f: impl FnOnce(&mut Self) -> R) -> R {
        interrupt::free(|_| f(self))
    }
}

/// The valves and the ADC.
#[derive(Debug)]
pub struct Nucleo {
    edges: TimedEdges,
    timer: Tim5Edges,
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
            edges: TimedEdges::new(),
            timer: Tim5Edges,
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
    /// call into the core, with its `next_output()` and `lines()`).
    pub fn sync(&mut self, plan: Option<PlannedOutput>, core_lines: LineStates) {
        self.edges.sync(&mut self.timer, plan, core_lines);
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
        self.edges.set_lines(&mut self.timer, due, lines)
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

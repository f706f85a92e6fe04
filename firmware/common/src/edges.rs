//! Timer-driven edges: the board-independent half of writing the valve outputs from a
//! timer compare interrupt at the due time (the Nucleo firmware's TIM5; the hardware half
//! is an [`EdgeTimer`]).
//!
//! After every call into the core the main loop hands the core's next planned output
//! change ([`UnitCore::next_output`](pumpbench_unit_core::UnitCore::next_output)) to
//! [`TimedEdges::sync`], which arms the compare with it; the interrupt writes the outputs
//! at the due time. When the core later processes that edge, its
//! [`Board::set_lines`](pumpbench_unit_core::Board::set_lines) goes to
//! [`TimedEdges::set_lines`], which finds it written and returns the time the interrupt
//! wrote it (so StepEvent times and the core's `ScheduleMissed` rule see the interrupt's
//! time). An edge the interrupt has not written (armed too late, or never planned:
//! SetLinesNow, Vent, the over-pressure vent) is written by `set_lines` at once. A written
//! edge the core then drops (a message changed the plan after the interrupt wrote it) is
//! undone by `sync`, which writes the core's lines back.

use firmware_protocol::{LineStates, UnitMicros};
use pumpbench_unit_core::PlannedOutput;

/// The hardware half: a compare on the unit clock's low 32 bits whose interrupt writes a
/// stored output word, and the outputs themselves. Every method but [`EdgeTimer::masked`]
/// is called with the interrupt masked.
pub trait EdgeTimer {
    /// The output word for `lines` (what one write of the outputs register takes).
    fn word(&self, lines: LineStates) -> u32;
    /// Arms the compare: the interrupt writes `word` when the clock's low 32 bits reach
    /// `due_low`, or at once when they already have.
    fn arm(&mut self, due_low: u32, word: u32);
    /// Disarms the compare (an edge already written stays for [`EdgeTimer::take_fired`]).
    fn disarm(&mut self);
    /// What the interrupt wrote since the last call: its word and the clock's low 32 bits
    /// just after the write.
    fn take_fired(&mut self) -> Option<(u32, u32)>;
    /// Writes the outputs now.
    fn write(&mut self, word: u32);
    /// The unit clock, µs.
    fn now(&mut self) -> u64;
    /// Runs `f` with the interrupt masked.
    fn masked<R>(&mut self, f: impl FnOnce(&mut Self) -> R) -> R;
}

/// An output change armed on the compare, or written by its interrupt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Edge {
    /// Due time, µs on the unit clock.
    due: u64,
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
pub const ARM_HORIZON_US: u64 = 1 << 31;

/// The main loop's side of the timer-driven edges (module docs).
#[derive(Debug, Default)]
pub struct TimedEdges {
    armed: Option<(Edge, u8)>,
    fired: Option<Fired>,
}

impl TimedEdges {
    /// Nothing armed.
    pub const fn new() -> Self {
        TimedEdges {
            armed: None,
            fired: None,
        }
    }

    /// Arms the compare with the core's next planned output change (call after every call
    /// into the core, with its `next_output()` and `lines()`), collects what the interrupt
    /// wrote, and undoes a written edge the core no longer plans.
    pub fn sync<T: EdgeTimer>(
        &mut self,
        timer: &mut T,
        plan: Option<PlannedOutput>,
        core_lines: LineStates,
    ) {
        let planned = plan.map(|p| {
            let edge = Edge {
                due: p.due.0,
                word: timer.word(p.lines),
            };
            (edge, p.edges)
        });
        let core_word = timer.word(core_lines);
        // Masked from here on: straight-line code (the latency bound of an edge includes
        // the longest such section, firmware/README.md).
        timer.masked(|timer| {
            self.collect_fired(timer);
            if let Some(fired) = self.fired {
                if planned.is_some_and(|(edge, _)| edge == fired.edge) {
                    // Written ahead of the core, which has yet to reach it.
                    return;
                }
                // The core has taken it (its plan moved on) or dropped it: the outputs are
                // the core's lines.
                self.fired = None;
                timer.write(core_word);
            }
            let now = timer.now();
            match planned {
                Some(p) if self.armed == Some(p) => {}
                Some((edge, calls)) if edge.due.saturating_sub(now) < ARM_HORIZON_US => {
                    self.armed = Some((edge, calls));
                    timer.arm(edge.due as u32, edge.word);
                }
                _ => {
                    self.armed = None;
                    timer.disarm();
                }
            }
        });
    }

    /// The core's [`Board::set_lines`](pumpbench_unit_core::Board::set_lines): the time the
    /// interrupt wrote this edge, or (not written by the timer) writes it now and returns
    /// now.
    pub fn set_lines<T: EdgeTimer>(
        &mut self,
        timer: &mut T,
        due: UnitMicros,
        lines: LineStates,
    ) -> UnitMicros {
        let word = timer.word(lines);
        timer.masked(|timer| {
            self.collect_fired(timer);
            if let Some(fired) = self.fired.as_mut() {
                if fired.edge.due == due.0 && fired.calls_left > 0 {
                    // The interrupt wrote this edge (the outputs after every edge at `due`).
                    fired.calls_left -= 1;
                    return UnitMicros(fired.at);
                }
            }
            // Not written by the timer: at once, and nothing armed may overwrite it
            // (`sync` arms the next plan after this call into the core).
            self.armed = None;
            timer.disarm();
            timer.write(word);
            UnitMicros(timer.now().max(due.0))
        })
    }

    /// Moves what the interrupt wrote (if anything) from the armed edge to `fired`.
    fn collect_fired<T: EdgeTimer>(&mut self, timer: &mut T) {
        let Some((_, at_low)) = timer.take_fired() else {
            return;
        };
        let Some((edge, calls)) = self.armed.take() else {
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
}

//! A recording's inputs to the host core, decoded once: `replay` feeds them to one core,
//! `fit` to one core per trial parameter set.

use super::core::{CoreError, HostCore, Sink};
use firmware_protocol::SampleBatch;

/// One input of the host core, decoded from a recording.
#[derive(Debug, Clone)]
pub enum CoreInput {
    /// A step event (`/unit/step`).
    Step {
        /// Table step (≥ the table's length: a commanded edge).
        step_index: u8,
        /// Cycle counter.
        cycle_index: u32,
        /// Unit time of the edge, µs.
        t_unit_us: u64,
        /// The line states.
        lines: firmware_protocol::LineStates,
    },
    /// A batch of raw samples (`/unit/raw_batch`).
    Batch(Box<SampleBatch>),
    /// A balance reading (`/balance/reading`): run time, s, and mass, kg.
    Balance(f64, f64),
    /// The link was lost (`/link/gap`, event "lost").
    Lost(String),
    /// The link came back (`/link/gap`, event "resumed"): host wall-clock gap, s, attempts.
    Restored(f64, u32),
}

/// Feeds decoded inputs to a core, in order.
pub fn feed(
    core: &mut HostCore,
    inputs: &[CoreInput],
    sink: &mut impl Sink,
) -> Result<(), CoreError> {
    for input in inputs {
        match input {
            CoreInput::Step {
                step_index,
                cycle_index,
                t_unit_us,
                lines,
            } => core.on_step(*step_index, *cycle_index, *t_unit_us, *lines, sink)?,
            CoreInput::Batch(b) => core.on_batch(b, sink)?,
            CoreInput::Balance(t_s, mass_kg) => core.on_balance(*t_s, *mass_kg)?,
            CoreInput::Lost(reason) => core.on_link_lost(reason, sink)?,
            CoreInput::Restored(wall_gap_s, attempts) => {
                core.on_link_restored(*wall_gap_s, *attempts)
            }
        }
    }
    Ok(())
}

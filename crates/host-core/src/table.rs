//! The model's step sequence as the unit's table of line states (the protocol's form).
use firmware_protocol::{LineState, LineStates};

/// The protocol's line states for one step of the model's sequence (true = +p0).
pub fn line_states(bits: [bool; 3]) -> LineStates {
    let s = |b: bool| if b { LineState::High } else { LineState::Low };
    LineStates {
        v1: s(bits[0]),
        c: s(bits[1]),
        v2: s(bits[2]),
    }
}

/// The model's sequence as the unit's table; `Err(steps)` when it is longer than the wire
/// carries ([`firmware_protocol::MAX_SEQUENCE_STEPS`]).
pub fn unit_table(
    seq: &pumpbench_model::sequence::Sequence,
) -> Result<heapless::Vec<LineStates, { firmware_protocol::MAX_SEQUENCE_STEPS }>, usize> {
    let mut table = heapless::Vec::new();
    for s in &seq.steps {
        table.push(line_states(*s)).map_err(|_| seq.steps.len())?;
    }
    Ok(table)
}

//! The control unit's step sequence, as data (docs/MODEL.md §"Sequence").
//!
//! Lines are (V1, C, V2) in channel order inlet – V1 – C – V2 – outlet. State 1 (`true`)
//! is +p0 (valve closed, chamber pushed down), 0 is −p0 (valve open, chamber lifted).
//! Each step lasts 1/f; one warm-up period of n/f with the lines commanded to the last
//! step's states precedes step 1 (the paper's first "period").

use serde::{Deserialize, Serialize};

/// Index of each line in `[V1, C, V2]` arrays.
pub const V1: usize = 0;
/// Index of the chamber line.
pub const C: usize = 1;
/// Index of the outlet-side valve line.
pub const V2: usize = 2;
/// Line names in order.
pub const LINE_NAMES: [&str; 3] = ["V1", "C", "V2"];
/// Longest sequence accepted.
pub const MAX_STEPS: usize = 64;

/// A sequence of line states, one `[V1, C, V2]` triple per step.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sequence {
    /// Line states per step, true = state 1 (+p0).
    pub steps: Vec<[bool; 3]>,
}

impl Default for Sequence {
    /// The paper's 6-step algorithm (docs/MODEL.md §"Sequence"): 1:(0,0,1) 2:(1,0,1) 3:(1,0,0) 4:(1,1,0) 5:(1,1,1) 6:(0,1,1).
    fn default() -> Self {
        Sequence::from_bits(&[
            [0, 0, 1],
            [1, 0, 1],
            [1, 0, 0],
            [1, 1, 0],
            [1, 1, 1],
            [0, 1, 1],
        ])
        .expect("the default sequence is valid")
    }
}

/// A sequence that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SequenceError {
    /// No steps, or more than [`MAX_STEPS`].
    #[error("sequence.steps has {count} steps; allowed 1..={MAX_STEPS}")]
    Length {
        /// Steps given.
        count: usize,
    },
    /// A state other than 0 or 1.
    #[error("sequence.steps[{step}][{line}] = {value}; allowed 0 or 1")]
    State {
        /// Step index (0-based).
        step: usize,
        /// Line index (0 = V1, 1 = C, 2 = V2).
        line: usize,
        /// Value given.
        value: i64,
    },
}

impl Sequence {
    /// From 0/1 triples as written in a config file.
    pub fn from_bits(bits: &[[i64; 3]]) -> Result<Self, SequenceError> {
        if bits.is_empty() || bits.len() > MAX_STEPS {
            return Err(SequenceError::Length { count: bits.len() });
        }
        let mut steps = Vec::with_capacity(bits.len());
        for (step, row) in bits.iter().enumerate() {
            let mut s = [false; 3];
            for (line, &value) in row.iter().enumerate() {
                s[line] = match value {
                    0 => false,
                    1 => true,
                    _ => return Err(SequenceError::State { step, line, value }),
                };
            }
            steps.push(s);
        }
        Ok(Sequence { steps })
    }

    /// Number of steps in one cycle.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// Whether there are no steps (never true for a validated sequence).
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The states of step `k` counted from the first step after the warm-up (wrapping).
    pub fn states(&self, k: usize) -> [bool; 3] {
        self.steps[k % self.steps.len()]
    }

    /// The states commanded during the warm-up period: the last step's.
    pub fn warm_up_states(&self) -> [bool; 3] {
        self.steps[self.steps.len() - 1]
    }

    /// As 0/1 triples.
    pub fn to_bits(&self) -> Vec<[u8; 3]> {
        self.steps.iter().map(|s| s.map(u8::from)).collect()
    }
}

/// Where the fluid a membrane displaces goes (docs/MODEL.md §"Routing to the ports").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Route {
    /// To the outlet.
    Outlet,
    /// To the inlet.
    Inlet,
    /// Closed valves on both sides.
    Trapped,
    /// No closed valve on either side.
    Unrouted,
}

/// Routing of each membrane `[V1, C, V2]` for commanded states. A membrane's fluid goes
/// to the outlet if some valve strictly between it and the inlet is closed and none
/// strictly between it and the outlet is; to the inlet in the mirror case.
pub fn routes(states: [bool; 3]) -> [Route; 3] {
    let valves = [(V1, 0usize), (V2, 2usize)]; // (line index, position along the channel)
    let positions = [0usize, 1, 2]; // V1, C, V2
    let mut out = [Route::Unrouted; 3];
    for (m, &pos) in positions.iter().enumerate() {
        let closed_inlet_side = valves.iter().any(|&(line, vp)| vp < pos && states[line]);
        let closed_outlet_side = valves.iter().any(|&(line, vp)| vp > pos && states[line]);
        out[m] = match (closed_inlet_side, closed_outlet_side) {
            (true, false) => Route::Outlet,
            (false, true) => Route::Inlet,
            (true, true) => Route::Trapped,
            (false, false) => Route::Unrouted,
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_sequence_routes_the_chamber_stroke_to_the_outlet() {
        let s = Sequence::default();
        // Step 4 (1,1,0): chamber pushed down with V1 closed, V2 open → outlet.
        assert_eq!(routes(s.states(3))[C], Route::Outlet);
        // Step 1 (0,0,1): chamber lifted with V1 open, V2 closed → drawn from the inlet.
        assert_eq!(routes(s.states(0))[C], Route::Inlet);
        // Step 5 (1,1,1): both valves closed → the chamber's fluid is trapped.
        assert_eq!(routes(s.states(4))[C], Route::Trapped);
        // Valve V1 with V2 open has no closed valve on either side.
        assert_eq!(routes([false, false, false])[V1], Route::Unrouted);
        assert_eq!(routes([true, false, true])[V1], Route::Inlet);
        assert_eq!(routes([true, false, false])[V2], Route::Outlet);
        assert_eq!(s.warm_up_states(), [false, true, true]);
    }

    #[test]
    fn bad_sequences_are_refused_with_the_field() {
        let e = Sequence::from_bits(&[[0, 2, 1]]).unwrap_err();
        assert_eq!(e.to_string(), "sequence.steps[0][1] = 2; allowed 0 or 1");
        assert!(Sequence::from_bits(&[]).is_err());
    }
}

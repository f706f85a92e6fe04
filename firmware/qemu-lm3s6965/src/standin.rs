//! The ADC stand-in behind the core's [`Board`]: the emulator tests protocol and timing,
//! not physics. Line pressures are first-order responses (time constant [`LINE_TAU_US`])
//! to the valve states (±p0 or 0), ΔP between the membrane sensors is a stored waveform
//! over one cycle of the step table, and every value goes through the spec's sensor
//! transfers (firmware-protocol/README.md, "ADC transfer") into 12-bit counts.

use firmware_protocol::{LineState, LineStates, UnitConfig, UnitMicros};
use pumpbench_unit_core::{spec_line_counts, Board, Counts};

use crate::{clock, hw};

/// Time constant of a line's pressure after a valve edge, µs.
pub const LINE_TAU_US: f32 = 13_000.0;

/// Hydrostatic pressure at both membrane sensors, Pa.
const OFFSET_PA: f32 = 300.0;

/// ΔP over one cycle of the step table at p0 = 50 kPa, Pa: a raised cosine from 150 to
/// 600 Pa in 32 phases.
const DELTA_P_PA: [u16; 32] = [
    150, 154, 167, 188, 216, 250, 289, 331, 375, 419, 461, 500, 534, 562, 583, 596, 600, 596, 583,
    562, 534, 500, 461, 419, 375, 331, 289, 250, 216, 188, 167, 154,
];

/// One line's pressure since its last edge.
#[derive(Debug, Clone, Copy)]
struct Line {
    t_edge_us: u64,
    from_pa: f32,
    to_pa: f32,
}

impl Line {
    fn pressure_pa(&self, t_us: u64) -> f32 {
        let dt = t_us.saturating_sub(self.t_edge_us) as f32;
        self.to_pa + (self.from_pa - self.to_pa) * libm::expf(-dt / LINE_TAU_US)
    }
}

/// Valves on GPIO port B, the ADC stand-in for the samples.
#[derive(Debug)]
pub struct StandIn {
    p0_pa: [f32; 3],
    commanded: LineStates,
    lines: [Line; 3],
    t0_us: Option<u64>,
    cycle_us: u64,
}

impl StandIn {
    /// All lines vented at 0 Pa.
    pub const fn new() -> Self {
        const AT_REST: Line = Line {
            t_edge_us: 0,
            from_pa: 0.0,
            to_pa: 0.0,
        };
        StandIn {
            p0_pa: [0.0; 3],
            commanded: LineStates::VENTED,
            lines: [AT_REST; 3],
            t0_us: None,
            cycle_us: 1,
        }
    }
}

fn valve_bits(lines: LineStates) -> u8 {
    [lines.v1, lines.c, lines.v2]
        .iter()
        .enumerate()
        .fold(0, |bits, (i, s)| match s {
            LineState::High => bits | 1 << (2 * i),
            LineState::Low => bits | 1 << (2 * i + 1),
            LineState::Vented => bits,
        })
}

/// Counts of a 40PC001B at `p_pa` (V = V_s·(0.1 + 0.8·P / 6 894.76 Pa)), 12 bits.
fn sensor_counts(p_pa: f32) -> u16 {
    let ratio = 0.1 + 0.8 * p_pa / 6_894.76;
    libm::roundf(ratio * 4095.0).clamp(0.0, 4095.0) as u16
}

impl Board for StandIn {
    fn set_lines(&mut self, due: UnitMicros, lines: LineStates) -> UnitMicros {
        hw::set_valves(valve_bits(lines));
        let t = clock::now().0.max(due.0);
        self.commanded = lines;
        for (i, state) in [lines.v1, lines.c, lines.v2].into_iter().enumerate() {
            let to_pa = match state {
                LineState::High => self.p0_pa[i],
                LineState::Low => -self.p0_pa[i],
                LineState::Vented => 0.0,
            };
            let line = &mut self.lines[i];
            if to_pa != line.to_pa {
                *line = Line {
                    t_edge_us: t,
                    from_pa: line.pressure_pa(t),
                    to_pa,
                };
            }
        }
        UnitMicros(t)
    }

    fn sample(&mut self, t: UnitMicros) -> Counts {
        let pumping = self.commanded != LineStates::VENTED;
        let delta_p_pa = match self.t0_us {
            Some(t0) if pumping => {
                let phase = t.0.saturating_sub(t0) % self.cycle_us;
                let index = (phase * DELTA_P_PA.len() as u64 / self.cycle_us) as usize;
                let p0_mean = (self.p0_pa[0] + self.p0_pa[1] + self.p0_pa[2]) / 3.0;
                f32::from(DELTA_P_PA[index.min(DELTA_P_PA.len() - 1)]) * p0_mean / 50_000.0
            }
            _ => 0.0,
        };
        let line = |i: usize| spec_line_counts(self.lines[i].pressure_pa(t.0) as i64, 12);
        [
            sensor_counts(OFFSET_PA + delta_p_pa),
            sensor_counts(OFFSET_PA),
            line(0),
            line(1),
            line(2),
        ]
    }

    fn configured(&mut self, _now: UnitMicros, config: &UnitConfig, _sample_period_us: u32) {
        self.p0_pa = config.p0_pa.map(|p| p as f32);
        let steps = config.sequence.len().max(1) as u64;
        self.cycle_us = (steps * u64::from(config.step_period_us)).max(1);
    }

    fn sampling(&mut self, t0: Option<UnitMicros>) {
        self.t0_us = t0.map(|t| t.0);
    }
}

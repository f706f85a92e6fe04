//! The unit's "true" physics: the pump model driven by the physical line states.
//!
//! The same pieces as [`pumpbench_model::sim::PumpModel`] (one
//! [`MembraneModel`] per line, built exactly as `PumpModel::with_modes` builds them, and
//! [`routes`] for the ports), kept per line because the unit needs what `PumpModel`
//! cannot give: a p0 per line (`UnitConfig::p0_pa` is per line) and a vented state.
//!
//! **Vented lines.** The model's pneumatic line only knows edges towards ±p0, there is no
//! vent edge. A line that goes `Vented` is therefore modelled as returning *instantly* to
//! the model's initial state: line at 0 Pa, membrane at rest (its membrane model is
//! rebuilt at that time, with its own time origin). The real vent transient (the line
//! decays through the throttle in ~1/A ≈ 13 ms, the viscous membrane relaxes over
//! hundreds of ms and pushes fluid while doing so) is not modelled. A vented valve counts
//! as open for the routing. Commanding High/Low from Vented starts an edge from 0 Pa,
//! exactly as the model's first edge at t = 0.

use firmware_protocol::{LineState, UnitMicros};

use pumpbench_model::{
    membrane::MembraneModel,
    modes::{modes, Mode},
    pump::{ModelOptions, ParamError, Pump},
    sequence::{routes, Route, C},
};

/// One line and its membrane.
#[derive(Debug, Clone)]
struct LinePhysics {
    model: MembraneModel,
    /// Unit time of the model's t = 0, µs.
    origin_us: u64,
    state: LineState,
    p0_pa: f64,
    step_s: f64,
}

/// What the sensors see at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PhysicsSample {
    /// Line pressures V1, C, V2 (before the valve clamp), Pa.
    pub line_pressure_pa: [f64; 3],
    /// Flow out of the outlet port, m³/s.
    pub q_out_m3_s: f64,
    /// Flow per membrane V1, C, V2, m³/s.
    pub q_membrane_m3_s: [f64; 3],
}

/// The pump model of the unit, on the unit clock.
#[derive(Debug, Clone)]
pub struct Physics {
    pump: Pump,
    options: ModelOptions,
    modes: Vec<Mode>,
    a_per_s: f64,
    lines: [LinePhysics; 3],
}

fn seconds(t: UnitMicros, origin_us: u64) -> f64 {
    t.0.saturating_sub(origin_us) as f64 * 1e-6
}

impl Physics {
    /// All lines vented (0 Pa, membranes at rest) at unit time `t`, with p0 = 0 until
    /// [`Physics::reconfigure`].
    pub fn new(
        pump: &Pump,
        options: &ModelOptions,
        t: UnitMicros,
        step_s: f64,
    ) -> Result<Self, ParamError> {
        pump.validate()?;
        options.validate()?;
        let table = modes(options.modes);
        let a_per_s = pump.pneumatics.rate_per_s();
        let build = |i: usize| LinePhysics {
            model: build_membrane(pump, options, &table, a_per_s, i, 0.0, step_s),
            origin_us: t.0,
            state: LineState::Vented,
            p0_pa: 0.0,
            step_s,
        };
        let lines = [build(0), build(1), build(2)];
        Ok(Physics {
            pump: pump.clone(),
            options: *options,
            modes: table,
            a_per_s,
            lines,
        })
    }

    /// The physical line states.
    pub fn states(&self) -> [LineState; 3] {
        [
            self.lines[0].state,
            self.lines[1].state,
            self.lines[2].state,
        ]
    }

    /// Sets p0 per line and the model step. A line whose p0 or step changes gets a new
    /// model at `t` (at rest, 0 Pa); if it is High or Low it is commanded again at `t`,
    /// i.e. it re-pressurises from 0 Pa to the new p0.
    pub fn reconfigure(&mut self, t: UnitMicros, p0_pa: [f64; 3], step_s: f64) {
        for (i, &p0) in p0_pa.iter().enumerate() {
            let line = &self.lines[i];
            if line.p0_pa == p0 && line.step_s == step_s {
                continue;
            }
            let state = line.state;
            self.rebuild(i, t, p0, step_s);
            if let Some(high) = drive(state) {
                self.lines[i].model.command(high);
                self.lines[i].state = state;
            }
        }
    }

    fn rebuild(&mut self, i: usize, t: UnitMicros, p0_pa: f64, step_s: f64) {
        let model = build_membrane(
            &self.pump,
            &self.options,
            &self.modes,
            self.a_per_s,
            i,
            p0_pa,
            step_s,
        );
        self.lines[i] = LinePhysics {
            model,
            origin_us: t.0,
            state: LineState::Vented,
            p0_pa,
            step_s,
        };
    }

    /// Applies physical line states at `t` (≥ every earlier call's time).
    pub fn set(&mut self, t: UnitMicros, states: [LineState; 3]) {
        for (i, &state) in states.iter().enumerate() {
            if self.lines[i].state == state {
                continue;
            }
            match drive(state) {
                None => {
                    let (p0, step) = (self.lines[i].p0_pa, self.lines[i].step_s);
                    self.rebuild(i, t, p0, step);
                }
                Some(high) => {
                    let line = &mut self.lines[i];
                    line.model.advance_to(seconds(t, line.origin_us));
                    line.model.command(high);
                    line.state = state;
                }
            }
        }
    }

    /// Advances every membrane to `t`.
    pub fn advance_to(&mut self, t: UnitMicros) {
        for line in &mut self.lines {
            line.model.advance_to(seconds(t, line.origin_us));
        }
    }

    /// Advances to `t` and returns what the sensors see.
    pub fn sample(&mut self, t: UnitMicros) -> PhysicsSample {
        self.advance_to(t);
        let closed = self.states().map(|s| s == LineState::High);
        let route = routes(closed);
        let mut out = PhysicsSample::default();
        for (i, line) in self.lines.iter_mut().enumerate() {
            let st = line.model.state();
            out.line_pressure_pa[i] = st.line_pressure_pa;
            out.q_membrane_m3_s[i] = st.q_m3_s;
            if route[i] == Route::Outlet {
                out.q_out_m3_s += st.q_m3_s;
            }
        }
        out
    }
}

/// High = +p0 (`true`), Low = −p0 (`false`), Vented = no drive.
fn drive(state: LineState) -> Option<bool> {
    match state {
        LineState::High => Some(true),
        LineState::Low => Some(false),
        LineState::Vented => None,
    }
}

fn build_membrane(
    pump: &Pump,
    options: &ModelOptions,
    table: &[Mode],
    a_per_s: f64,
    i: usize,
    p0_pa: f64,
    step_s: f64,
) -> MembraneModel {
    MembraneModel::new(
        &pump.membranes[i],
        &pump.material,
        options,
        table,
        pump.channel_height_m,
        a_per_s,
        p0_pa,
        i != C,
        step_s,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use pumpbench_model::{pump::Preset, sim::PumpModel};
    use LineState::{High, Low, Vented};

    #[test]
    fn matches_pump_model_with_equal_p0() {
        let pump = Pump::preset(Preset::I);
        let opt = ModelOptions::default();
        let mut ours = Physics::new(&pump, &opt, UnitMicros(0), 1e-3).unwrap();
        ours.reconfigure(UnitMicros(0), [20e3; 3], 1e-3);
        let mut reference = PumpModel::new(&pump, &opt, 20e3, 1e-3).unwrap();
        let steps = [[Low, Low, High], [High, Low, High], [High, Low, Low]];
        for (k, s) in steps.iter().enumerate() {
            let t = UnitMicros(100_000 * k as u64);
            ours.set(t, *s);
            reference.advance_to(t.0 as f64 * 1e-6);
            reference.command(s.map(|x| x == High));
            for j in 1..=10u64 {
                let tj = UnitMicros(t.0 + 10_000 * j);
                let a = ours.sample(tj);
                reference.advance_to(tj.0 as f64 * 1e-6);
                let b = reference.sample();
                assert!(
                    (a.q_out_m3_s - b.q_out_m3_s).abs() <= 1e-9 * b.q_out_m3_s.abs() + 1e-18,
                    "{a:?} vs {b:?}"
                );
                for m in 0..3 {
                    let pb = b.membranes[m].line_pressure_pa;
                    assert!((a.line_pressure_pa[m] - pb).abs() < 1e-6, "{a:?} vs {b:?}");
                }
            }
        }
    }

    #[test]
    fn vent_returns_to_rest_and_repressurises() {
        let pump = Pump::preset(Preset::I);
        let mut p = Physics::new(&pump, &ModelOptions::default(), UnitMicros(0), 1e-3).unwrap();
        p.reconfigure(UnitMicros(0), [10e3, 20e3, 30e3], 1e-3);
        p.set(UnitMicros(0), [High, Low, High]);
        let s = p.sample(UnitMicros(200_000));
        assert!((s.line_pressure_pa[0] - 10e3).abs() < 1.0, "{s:?}");
        assert!((s.line_pressure_pa[1] + 20e3).abs() < 1.0, "{s:?}");
        assert!((s.line_pressure_pa[2] - 30e3).abs() < 1.0, "{s:?}");
        p.set(UnitMicros(200_000), [Vented, Low, High]);
        let s = p.sample(UnitMicros(200_001));
        assert_eq!(s.line_pressure_pa[0], 0.0);
        assert_eq!(s.q_membrane_m3_s[0], 0.0);
        p.set(UnitMicros(300_000), [High, Low, High]);
        let s = p.sample(UnitMicros(500_000));
        assert!((s.line_pressure_pa[0] - 10e3).abs() < 1.0, "{s:?}");
    }
}

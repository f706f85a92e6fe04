//! The whole pump: three membranes on their lines, the step sequence, routing to the
//! ports and the averages (docs/MODEL.md §"Sequence", §"Routing to the ports").
//!
//! [`PumpModel`] is streaming (commands and `advance_to`, O(modes) work per step), so
//! the same code runs live beside a real unit; [`simulate`] drives it through the
//! warm-up and `settle + cycles` periods of a sequence for the `model` command.

use crate::{
    membrane::{MembraneModel, MembraneState},
    modes::{modes, Mode},
    pump::{Drive, ModelOptions, ParamError, Pump},
    sequence::{routes, Route, C},
};

/// The streaming model of a pump.
#[derive(Debug, Clone)]
pub struct PumpModel {
    membranes: [MembraneModel; 3],
    commanded: [bool; 3],
    a_per_s: f64,
}

/// One output sample of the pump model.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PumpSample {
    /// Time since the start (t = 0, lines at 0 Pa), s.
    pub t_s: f64,
    /// Per membrane [V1, C, V2].
    pub membranes: [MembraneState; 3],
    /// Flow into the inlet port (fluid pushed back out of the inlet), m³/s.
    pub q_in_m3_s: f64,
    /// Flow out of the outlet port, m³/s.
    pub q_out_m3_s: f64,
    /// Flow between two closed valves, m³/s.
    pub q_trapped_m3_s: f64,
    /// Flow with no closed valve on either side, m³/s.
    pub q_unrouted_m3_s: f64,
}

impl PumpModel {
    /// A pump at rest, lines at 0 Pa, with internal steps of at most `max_step_s`.
    pub fn new(
        pump: &Pump,
        options: &ModelOptions,
        p0_pa: f64,
        max_step_s: f64,
    ) -> Result<Self, ParamError> {
        pump.validate()?;
        options.validate()?;
        let table = modes(options.modes);
        Ok(Self::with_modes(pump, options, p0_pa, max_step_s, &table))
    }

    /// As [`PumpModel::new`], with precomputed modes (at least `options.modes`).
    pub fn with_modes(
        pump: &Pump,
        options: &ModelOptions,
        p0_pa: f64,
        max_step_s: f64,
        table: &[Mode],
    ) -> Self {
        let a = pump.pneumatics.rate_per_s();
        let mk = |i: usize| {
            MembraneModel::new(
                &pump.membranes[i],
                &pump.material,
                options,
                table,
                pump.channel_height_m,
                a,
                p0_pa,
                i != C,
                max_step_s,
            )
        };
        PumpModel {
            membranes: [mk(0), mk(1), mk(2)],
            commanded: [false; 3],
            a_per_s: a,
        }
    }

    /// Moves the clock of a model that was never commanded to `t_s`
    /// ([`MembraneModel::start_at`]): a pump at rest from `t_s` on.
    pub fn start_at(&mut self, t_s: f64) {
        for m in &mut self.membranes {
            m.start_at(t_s);
        }
    }

    /// A (s⁻¹) of the lines.
    pub fn a_per_s(&self) -> f64 {
        self.a_per_s
    }

    /// The membranes [V1, C, V2].
    pub fn membranes(&self) -> &[MembraneModel; 3] {
        &self.membranes
    }

    /// The membranes [V1, C, V2], taken apart (each runs on its own: they share nothing
    /// but the routing, which is applied to their outputs).
    pub fn into_membranes(self) -> [MembraneModel; 3] {
        self.membranes
    }

    /// Commands all three lines at the current time (true = +p0).
    pub fn command(&mut self, states: [bool; 3]) {
        for (m, &s) in self.membranes.iter_mut().zip(states.iter()) {
            m.command(s);
        }
        self.commanded = states;
    }

    /// Commanded states.
    pub fn commanded(&self) -> [bool; 3] {
        self.commanded
    }

    /// Advances all membranes to `t_s`.
    pub fn advance_to(&mut self, t_s: f64) {
        for m in &mut self.membranes {
            m.advance_to(t_s);
        }
    }

    /// Displaced volumes [V1, C, V2], m³.
    pub fn volumes_m3(&mut self) -> [f64; 3] {
        [
            self.membranes[0].volume_m3(),
            self.membranes[1].volume_m3(),
            self.membranes[2].volume_m3(),
        ]
    }

    /// The sample at the current time.
    pub fn sample(&mut self) -> PumpSample {
        let states = [
            self.membranes[0].state(),
            self.membranes[1].state(),
            self.membranes[2].state(),
        ];
        let r = routes(self.commanded);
        let mut s = PumpSample {
            t_s: self.membranes[0].time_s(),
            membranes: states,
            ..Default::default()
        };
        for (st, route) in states.iter().zip(r.iter()) {
            match route {
                Route::Outlet => s.q_out_m3_s += st.q_m3_s,
                Route::Inlet => s.q_in_m3_s += st.q_m3_s,
                Route::Trapped => s.q_trapped_m3_s += st.q_m3_s,
                Route::Unrouted => s.q_unrouted_m3_s += st.q_m3_s,
            }
        }
        s
    }
}

/// What to simulate.
#[derive(Debug, Clone)]
pub struct SimSettings {
    /// Steady cycles evaluated.
    pub cycles: usize,
    /// Cycles run after the warm-up and before the evaluated ones.
    pub settle_cycles: usize,
    /// Output step, s.
    pub dt_s: f64,
}

/// The most model steps (of at most 1 ms) one simulation may take: about a minute of CPU
/// in a release build (100,000 cycles at 3 Hz fit).
pub const MAX_MODEL_STEPS: f64 = 2.5e8;

/// The most output samples a simulation that keeps its waveforms may produce (each
/// sample is ~120 bytes: 10 M samples are ~1.2 GB).
pub const MAX_KEPT_SAMPLES: f64 = 1e7;

impl SimSettings {
    /// Checks the settings with `drive` against their ranges and the budgets
    /// ([`MAX_MODEL_STEPS`]; with `kept`, the samples to keep against
    /// [`MAX_KEPT_SAMPLES`]), before anything is computed or allocated.
    pub fn validate(&self, drive: &Drive, kept: Option<f64>) -> Result<(), ParamError> {
        drive.validate()?;
        let out_of_range = |field: &str, value: f64, allowed: &str| ParamError::OutOfRange {
            field: field.into(),
            value,
            allowed: allowed.into(),
        };
        if !(1..=100_000).contains(&self.cycles) {
            return Err(out_of_range("cycles", self.cycles as f64, "[1, 100000]"));
        }
        if self.settle_cycles > 100_000 {
            return Err(out_of_range(
                "settle_cycles",
                self.settle_cycles as f64,
                "[0, 100000]",
            ));
        }
        if !(self.dt_s >= 1e-6 && self.dt_s <= 0.1) {
            return Err(out_of_range("dt_ms", self.dt_s * 1e3, "[0.001, 100]"));
        }
        let n = drive.sequence.len() as f64;
        let cycles = (1 + self.settle_cycles + self.cycles) as f64;
        let pump_time_s = cycles * n / drive.freq_hz;
        let step_s = self.dt_s / (self.dt_s / 1e-3).ceil();
        let steps = pump_time_s / step_s;
        if steps.is_nan() || steps > MAX_MODEL_STEPS {
            return Err(ParamError::Budget {
                what: format!(
                    "model steps ({pump_time_s:.3e} s of pump time in steps of {:.3} ms)",
                    step_s * 1e3
                ),
                value: steps,
                limit: MAX_MODEL_STEPS,
                hint: "lower --cycles or --settle-cycles, or raise --freq-hz or --dt-ms".into(),
            });
        }
        let samples = self.cycles as f64 * n / drive.freq_hz / self.dt_s * kept.unwrap_or(0.0);
        if samples.is_nan() || samples > MAX_KEPT_SAMPLES {
            return Err(ParamError::Budget {
                what: "waveform samples kept for the plot".into(),
                value: samples,
                limit: MAX_KEPT_SAMPLES,
                hint: "lower --cycles, raise --dt-ms, or drop --plot (--csv streams)".into(),
            });
        }
        Ok(())
    }
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            cycles: 5,
            settle_cycles: 1,
            dt_s: 1e-3,
        }
    }
}

/// Volumes routed over the evaluated cycles, m³.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct RoutedVolumes {
    /// Out of the outlet.
    pub outlet_m3: f64,
    /// Back out of the inlet.
    pub inlet_m3: f64,
    /// Between closed valves.
    pub trapped_m3: f64,
    /// With no closed valve on either side.
    pub unrouted_m3: f64,
}

/// Result of [`simulate`].
#[derive(Debug, Clone)]
pub struct SimResult {
    /// Samples over the evaluated cycles (every `dt_s`, both ends included).
    pub samples: Vec<PumpSample>,
    /// Start of the evaluated window, s.
    pub t_start_s: f64,
    /// End of the evaluated window, s.
    pub t_end_s: f64,
    /// Routed volumes over the evaluated window (exact: differences of displaced volumes
    /// at the step edges, where the routing changes).
    pub volumes: RoutedVolumes,
    /// Net outlet volume ÷ window duration, m³/s.
    pub q_av_m3_s: f64,
    /// Chamber stroke: max − min of its displaced volume over the window, m³.
    pub stroke_m3: f64,
    /// A of the lines, s⁻¹.
    pub a_per_s: f64,
    /// Largest outlet flow over the output samples, m³/s.
    pub q_out_peak_m3_s: f64,
    /// Smallest outlet flow over the output samples, m³/s.
    pub q_out_min_m3_s: f64,
}

/// Runs the warm-up, `settle_cycles` and `cycles` of the sequence and evaluates the last `cycles`.
pub fn simulate(
    pump: &Pump,
    drive: &Drive,
    options: &ModelOptions,
    settings: &SimSettings,
) -> Result<SimResult, ParamError> {
    settings.validate(drive, Some(1.0))?;
    let mut samples = Vec::new();
    let mut r = simulate_streaming(pump, drive, options, settings, |s| samples.push(*s))?;
    r.samples = samples;
    Ok(r)
}

/// As [`simulate`], but each output sample goes to `on_sample` instead of being kept
/// ([`SimResult::samples`] is empty): memory independent of the number of cycles.
pub fn simulate_streaming(
    pump: &Pump,
    drive: &Drive,
    options: &ModelOptions,
    settings: &SimSettings,
    mut on_sample: impl FnMut(&PumpSample),
) -> Result<SimResult, ParamError> {
    settings.validate(drive, None)?;
    let max_step = settings.dt_s / (settings.dt_s / 1e-3).ceil();
    let mut model = PumpModel::new(pump, options, drive.p0_pa, max_step)?;
    let n = drive.sequence.len();
    let step_s = 1.0 / drive.freq_hz;
    let warm_s = n as f64 * step_s;
    let t_start = warm_s + (settings.settle_cycles * n) as f64 * step_s;
    let total_steps = (settings.settle_cycles + settings.cycles) * n;
    let t_end = warm_s + total_steps as f64 * step_s;
    let step_time = |k: usize| warm_s + k as f64 * step_s;

    model.command(drive.sequence.warm_up_states());
    let first_eval_step = settings.settle_cycles * n;
    let out_count = ((t_end - t_start) / settings.dt_s).round() as usize;
    let mut q_peak = f64::NEG_INFINITY;
    let mut q_min = f64::INFINITY;
    let mut volumes = RoutedVolumes::default();
    let mut next_out = 0usize; // output k at t_start + k dt
    let mut v_min = f64::INFINITY;
    let mut v_max = f64::NEG_INFINITY;
    let mut emit = |model: &mut PumpModel, t: f64| {
        model.advance_to(t);
        let s = model.sample();
        let vc = s.membranes[C].volume_m3;
        v_min = v_min.min(vc);
        v_max = v_max.max(vc);
        q_peak = q_peak.max(s.q_out_m3_s);
        q_min = q_min.min(s.q_out_m3_s);
        on_sample(&s);
    };
    for k in 0..total_steps {
        let t0 = step_time(k);
        let t1 = step_time(k + 1);
        model.advance_to(t0);
        model.command(drive.sequence.states(k));
        let evaluated = k >= first_eval_step;
        let v0 = model.volumes_m3();
        if evaluated {
            while next_out <= out_count {
                let t = t_start + next_out as f64 * settings.dt_s;
                if t > t1 + 1e-12 * t1 || (t >= t1 - 1e-12 * t1 && k + 1 < total_steps) {
                    break;
                }
                emit(&mut model, t.min(t_end));
                next_out += 1;
            }
        }
        model.advance_to(t1);
        if evaluated {
            let v1 = model.volumes_m3();
            let r = routes(drive.sequence.states(k));
            for m in 0..3 {
                let dv = v1[m] - v0[m];
                match r[m] {
                    Route::Outlet => volumes.outlet_m3 += dv,
                    Route::Inlet => volumes.inlet_m3 += dv,
                    Route::Trapped => volumes.trapped_m3 += dv,
                    Route::Unrouted => volumes.unrouted_m3 += dv,
                }
            }
        }
    }
    while next_out <= out_count {
        emit(&mut model, t_end);
        next_out += 1;
    }
    Ok(SimResult {
        samples: Vec::new(),
        t_start_s: t_start,
        t_end_s: t_end,
        q_av_m3_s: volumes.outlet_m3 / (t_end - t_start),
        volumes,
        stroke_m3: v_max - v_min,
        a_per_s: model.a_per_s(),
        q_out_peak_m3_s: q_peak,
        q_out_min_m3_s: q_min,
    })
}

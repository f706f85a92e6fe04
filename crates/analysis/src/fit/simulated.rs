//! Simulated recordings with a known truth, sans-IO: the simulated unit (the true pump,
//! sensor noise) and a simulated balance on one clock, their messages decoded into the
//! host core's inputs exactly as a recording's are. For the recovery tests, the fit
//! benchmark and the import tests (which write the sensor voltages as scope files).

use firmware_protocol::{
    ChannelMask, HostMsg, StartTime, UnitConfig, UnitMicros, UnitMsg, PROTOCOL_VERSION,
};
use pumpbench_bench::balance::sim::{SimBalanceSettings, SimulatedBalance};
use pumpbench_host_core::{
    core::{CoreConfig, QavMode},
    table::{line_states, unit_table},
};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, ModelOptions, ParamError, Pump},
    sequence::Sequence,
    sim::{simulate, SimSettings},
};
use pumpbench_record::inputs::CoreInput;
use pumpbench_unit::{SimUnit, UnitSettings};

/// What to simulate.
#[derive(Debug, Clone)]
pub struct SimSpec {
    /// The host's nominal pump (the fit's start).
    pub nominal: Pump,
    /// The simulated pump.
    pub truth: Pump,
    /// p0, Pa.
    pub p0_pa: f64,
    /// Step rate, Hz.
    pub freq_hz: f64,
    /// Run time after the warm-up edge, s.
    pub duration_s: f64,
    /// Gaussian noise on every sensor voltage, V.
    pub noise_v: f64,
    /// Balance noise, kg (0.1 mg for an EX224).
    pub balance_noise_kg: f64,
    /// Seed of the unit's and the balance's noise.
    pub seed: u64,
    /// Drift on each ADC channel's voltage from power-on, V/s (the unit's
    /// `Faults::drift_v_per_s`; zero by default).
    pub drift_v_per_s: [f64; pumpbench_bench::sensor::CHANNELS],
}

impl SimSpec {
    /// A spec with the defaults of `pumpbench run --sim` (1 kHz, 2 mV noise, 0.1 mg balance).
    pub fn new(
        nominal: Pump,
        truth: Pump,
        p0_pa: f64,
        freq_hz: f64,
        duration_s: f64,
        seed: u64,
    ) -> Self {
        SimSpec {
            nominal,
            truth,
            p0_pa,
            freq_hz,
            duration_s,
            noise_v: 2e-3,
            balance_noise_kg: 1e-7,
            seed,
            drift_v_per_s: [0.0; pumpbench_bench::sensor::CHANNELS],
        }
    }
}

/// A simulated recording's core configuration and inputs.
#[derive(Debug, Clone)]
pub struct Simulated {
    /// As `run` would store it (the nominal pump as the live model).
    pub cfg: CoreConfig,
    /// The decoded inputs.
    pub inputs: Vec<CoreInput>,
    /// The true pump's Q_av by the model, µL/s.
    pub q_av_truth_ul_s: f64,
}

/// Why a simulation could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A parameter out of range.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The simulated unit or balance refused its settings.
    #[error("simulated unit or balance: {0}")]
    Setup(String),
}

/// The core configuration `run --sim` stores for this drive.
pub fn sim_core_config(nominal: &Pump, drive: &Drive) -> CoreConfig {
    let steps = drive.sequence.len();
    let q_av = QavMode::balance(2.0 * steps as f64 / drive.freq_hz);
    CoreConfig::new(nominal.clone(), drive.clone(), 1000, q_av)
}

/// Runs the simulated unit and balance for `spec`.
pub fn simulate_recording(spec: &SimSpec) -> Result<Simulated, SimError> {
    let drive = Drive {
        p0_pa: spec.p0_pa,
        freq_hz: spec.freq_hz,
        sequence: Sequence::default(),
    };
    drive.validate()?;
    spec.truth.validate()?;
    let truth_q = simulate(
        &spec.truth,
        &drive,
        &ModelOptions::default(),
        &SimSettings {
            cycles: 4,
            settle_cycles: 2,
            dt_s: 1e-3,
        },
    )?
    .q_av_m3_s;
    let mut us = UnitSettings::new(spec.truth.clone());
    us.sensors.noise_v = spec.noise_v;
    us.seed = spec.seed;
    us.faults.drift_v_per_s = spec.drift_v_per_s;
    let mut unit = SimUnit::new(us).map_err(|e| SimError::Setup(e.to_string()))?;
    let mut balance = SimulatedBalance::new(SimBalanceSettings {
        noise_sd_kg: spec.balance_noise_kg,
        seed: spec.seed ^ 0x5eed,
        ..SimBalanceSettings::default()
    })
    .map_err(|e| SimError::Setup(e.to_string()))?;
    let table = unit_table(&drive.sequence).map_err(|n| SimError::Setup(format!("{n} steps")))?;
    let config = UnitConfig {
        p0_pa: [spec.p0_pa as i32; 3],
        pressure_limit_pa: 100_000,
        sample_rate_hz: 1_000,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 40,
        sequence: table,
        step_period_us: (1e6 / spec.freq_hz).round() as u32,
        heartbeat_timeout_ms: 500,
    };
    let mut inputs = Vec::new();
    let mut now_us = 0u64;
    let mut out = Vec::new();
    let take = |out: &mut Vec<UnitMsg>, inputs: &mut Vec<CoreInput>, warm: &mut Option<u64>| {
        for m in out.drain(..) {
            match m {
                UnitMsg::StepEvent {
                    step_index,
                    cycle_index,
                    t_edge_us,
                    lines,
                } => {
                    if warm.is_none() {
                        *warm = Some(t_edge_us.0);
                    }
                    inputs.push(CoreInput::Step {
                        step_index,
                        cycle_index,
                        t_unit_us: t_edge_us.0,
                        lines,
                    });
                }
                UnitMsg::SampleBatch(b) => inputs.push(CoreInput::Batch(Box::new(b))),
                _ => {}
            }
        }
    };
    let mut warm: Option<u64> = None;
    for msg in [
        HostMsg::Hello {
            protocol_version: PROTOCOL_VERSION,
        },
        HostMsg::Configure(config),
        HostMsg::SetLinesNow {
            lines: line_states(drive.sequence.warm_up_states()),
        },
    ] {
        unit.on_message(UnitMicros(now_us), &msg, &mut out);
        take(&mut out, &mut inputs, &mut warm);
    }
    let period_us = (drive.sequence.len() as f64 * 1e6 / spec.freq_hz) as u64;
    let mut started = false;
    let end_us = (spec.duration_s * 1e6) as u64;
    let mut heartbeat = 0u32;
    let mut next_balance_us = 0u64;
    while warm.is_none_or(|w| now_us < w + end_us) {
        now_us += 1_000;
        if now_us % 100_000 == 0 {
            heartbeat += 1;
            unit.on_message(
                UnitMicros(now_us),
                &HostMsg::Heartbeat { counter: heartbeat },
                &mut out,
            );
        }
        unit.advance(UnitMicros(now_us), &mut out);
        take(&mut out, &mut inputs, &mut warm);
        if let (Some(w), false) = (warm, started) {
            unit.on_message(
                UnitMicros(now_us),
                &HostMsg::Start {
                    start: StartTime::At(UnitMicros(w + period_us)),
                },
                &mut out,
            );
            take(&mut out, &mut inputs, &mut warm);
            started = true;
        }
        if let Some(w) = warm {
            // The balance: 5 readings a second from the warm-up edge, the true Q_av's volume
            // flowing in from the table's start.
            if now_us >= w && now_us >= next_balance_us {
                let t_s = (now_us - w) as f64 * 1e-6;
                let dt = 0.2;
                if t_s >= period_us as f64 * 1e-6 {
                    balance.add_volume_m3(truth_q * dt);
                }
                let r = balance.reading();
                inputs.push(CoreInput::Balance(t_s, r.mass_kg()));
                next_balance_us = now_us + 200_000;
            }
        }
        if now_us > 3_600_000_000 {
            return Err(SimError::Setup(
                "the unit never sent its warm-up edge".into(),
            ));
        }
    }
    Ok(Simulated {
        cfg: sim_core_config(&spec.nominal, &drive),
        inputs,
        q_av_truth_ul_s: truth_q / M3_PER_UL,
    })
}

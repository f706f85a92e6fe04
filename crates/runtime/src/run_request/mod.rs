//! A run as the user asks for it, and its planning: [`RunRequest`] holds what a run may be
//! given (plain data, SI units, with today's defaults in its `Default`), and
//! [`plan_run`] checks it and turns it into a [`RunPlan`] before anything is opened (the
//! `--plan` and `--truth` files and the pump's config file are read here; no device is
//! opened, nothing is written).
//!
//! A refusal is a [`RunRequestError`] naming the setting by the flag that gives it on
//! `pumpbench run`'s command line (`--zero-s`, `--mean-factor`, …) and the allowed range;
//! [`RunRequestError::field`] gives that name alone.
//!
//! The parts: [`pump`] (the pump and the model options from a preset, a config file and
//! overrides), `checks` (the checks of the settings and of every drive), `segments` (a
//! `--plan` file's segments and the `--target-q-ul-s` setpoint), `build` (the unit's, the
//! core's and the sequencer's configurations, the metadata, the simulated unit and the
//! balance).

mod build;
mod checks;
pub mod pump;
#[cfg(test)]
mod run_tests;
mod segments;
#[cfg(test)]
mod tests;

pub use pump::{ModelConfig, PumpRequest};

use crate::{
    link::{serial::SerialSpec, LinkSpec},
    plan::{ClockKind, PlanError, RunOptions, RunPlan},
};
use pumpbench_record::split::SplitPolicy;
use std::{collections::BTreeMap, path::PathBuf, time::Duration};

/// What a run is given: the link, the pump and the drive, the acquisition, the simulated
/// unit's settings, the recording and its metadata. Plain data in SI units; `Default` is
/// a simulated run (the defaults of `pumpbench run`). Build one with
/// `RunRequest::default()` and set what differs.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct RunRequest {
    /// The link to the unit (`--sim`: [`LinkSpec::Memory`], `--serial`, `--can`).
    pub link: LinkSpec,
    /// The pump, its config file and the model options (the material and geometry
    /// overrides describe the simulated pump's truth only).
    pub pump: PumpRequest,
    /// Supply pressure p0, Pa (`--p0-kpa`); None: the config file's, or
    /// [`RunRequest::DEFAULT_P0_PA`].
    pub p0_pa: Option<f64>,
    /// Step rate f, Hz (`--freq-hz`); None: the config file's, or
    /// [`RunRequest::DEFAULT_FREQ_HZ`].
    pub freq_hz: Option<f64>,
    /// A flow-rate setpoint, m³/s (`--target-q-ul-s`).
    pub target_q_m3_s: Option<f64>,
    /// An experiment plan file (`--plan`, TOML).
    pub plan: Option<PathBuf>,
    /// Run length after the warm-up edge (`--duration`); None: until cancelled.
    pub duration: Option<Duration>,
    /// The recording (`--output`); None: a timestamped name under `recordings-out/`.
    pub output: Option<PathBuf>,
    /// Replace an existing recording (`--overwrite`).
    pub overwrite: bool,
    /// Q_av measured by hand, m³/s (`--q-av-ul-s`).
    pub q_av_m3_s: Option<f64>,
    /// Sample rate of the unit's ADC, Hz (`--sample-rate-hz`).
    pub sample_rate_hz: u32,
    /// Resolution of the unit's ADC counts, bits (`--adc-bits`; signed so that a value
    /// out of range can be refused with its figure).
    pub adc_bits: i64,
    /// Full scale of the unit's ADC, V (`--adc-vref-v`).
    pub adc_vref_v: f64,
    /// Pressure limit the unit enforces, Pa (`--pressure-limit-kpa`).
    pub pressure_limit_pa: f64,
    /// The simulated pump's true parameters, a TOML file (`--truth`).
    pub truth: Option<PathBuf>,
    /// The simulated unit's noise on every ADC input, V RMS (`--noise-v`); None:
    /// [`RunOptions::sim_noise_v`].
    pub noise_v: Option<f64>,
    /// Seed of the simulated unit's and balance's noise (`--seed`); None:
    /// [`RunRequest::DEFAULT_SEED`].
    pub seed: Option<u64>,
    /// The calibration's k (`--mean-factor`); None: 1 (the simulated unit's sensors see
    /// the whole outlet flow); a real link needs it.
    pub mean_factor: Option<f64>,
    /// The simulated unit drops every N-th frame it sends (`--sim-drop-every`).
    pub sim_drop_every: Option<u64>,
    /// The simulated unit corrupts every N-th frame it sends (`--sim-corrupt-every`).
    pub sim_corrupt_every: Option<u64>,
    /// The simulated unit's link goes silent this long after it starts, s of unit time
    /// (`--sim-unplug-after-s`).
    pub sim_unplug_after_s: Option<f64>,
    /// An OHAUS balance on a serial port (`--balance`).
    pub balance: Option<SerialSpec>,
    /// The zero reading before the run, s (`--zero-s`); 0 keeps the configured offsets.
    pub zero_s: f64,
    /// How long a lost serial or CAN link is reopened for, s (`--reconnect-timeout-s`);
    /// 0 ends the run at the loss.
    pub reconnect_timeout_s: f64,
    /// Real or virtual clock (`--sim-clock`).
    pub clock: ClockKind,
    /// The run's start on the wall clock, Unix ns (`--start-time`; virtual clock only).
    pub start_time_unix_ns: Option<u64>,
    /// Lab metadata, recorded in `run_config.meta` (`--meta`).
    pub meta: BTreeMap<String, String>,
    /// A note, recorded in `run_config.note` (`--note`).
    pub note: Option<String>,
    /// The command line, recorded in `run_config.cli_args`.
    pub cli_args: String,
    /// Split recordings (`--split-every`, `--split-size`).
    pub split: SplitPolicy,
    /// Free space to keep where the recording goes, bytes (`--disk-margin-mb`).
    pub disk_margin_bytes: u64,
    /// The run's policy: batching, timeouts, periods.
    pub options: RunOptions,
}

impl RunRequest {
    /// p0 when neither the request nor the config file gives one, Pa.
    pub const DEFAULT_P0_PA: f64 = 30e3;
    /// f when neither the request nor the config file gives one, Hz.
    pub const DEFAULT_FREQ_HZ: f64 = 3.0;
    /// The simulated unit's and balance's seed when none is given.
    pub const DEFAULT_SEED: u64 = 1;
    /// The ADC's sample rate, Hz.
    pub const DEFAULT_SAMPLE_RATE_HZ: u32 = 1000;
    /// The ADC's resolution, bits.
    pub const DEFAULT_ADC_BITS: i64 = 12;
    /// The ADC's full scale, V.
    pub const DEFAULT_ADC_VREF_V: f64 = 5.0;
    /// The unit's pressure limit, Pa.
    pub const DEFAULT_PRESSURE_LIMIT_PA: f64 = 80e3;
    /// The zero reading before the run, s.
    pub const DEFAULT_ZERO_S: f64 = 0.5;
    /// How long a lost link is reopened for, s.
    pub const DEFAULT_RECONNECT_TIMEOUT_S: f64 = 60.0;
    /// Free space to keep where the recording goes, bytes (1000 MB).
    pub const DEFAULT_DISK_MARGIN_BYTES: u64 = 1_000_000_000;

    /// The seed of the simulated unit and balance.
    pub fn seed(&self) -> u64 {
        self.seed.unwrap_or(Self::DEFAULT_SEED)
    }
}

impl Default for RunRequest {
    fn default() -> Self {
        RunRequest {
            link: LinkSpec::Memory,
            pump: PumpRequest::default(),
            p0_pa: None,
            freq_hz: None,
            target_q_m3_s: None,
            plan: None,
            duration: None,
            output: None,
            overwrite: false,
            q_av_m3_s: None,
            sample_rate_hz: Self::DEFAULT_SAMPLE_RATE_HZ,
            adc_bits: Self::DEFAULT_ADC_BITS,
            adc_vref_v: Self::DEFAULT_ADC_VREF_V,
            pressure_limit_pa: Self::DEFAULT_PRESSURE_LIMIT_PA,
            truth: None,
            noise_v: None,
            seed: None,
            mean_factor: None,
            sim_drop_every: None,
            sim_corrupt_every: None,
            sim_unplug_after_s: None,
            balance: None,
            zero_s: Self::DEFAULT_ZERO_S,
            reconnect_timeout_s: Self::DEFAULT_RECONNECT_TIMEOUT_S,
            clock: ClockKind::Real,
            start_time_unix_ns: None,
            meta: BTreeMap::new(),
            note: None,
            cli_args: String::new(),
            split: SplitPolicy::default(),
            disk_margin_bytes: Self::DEFAULT_DISK_MARGIN_BYTES,
            options: RunOptions::default(),
        }
    }
}

/// What `--target-q-ul-s` chose, for the caller to say: f from the nominal model at p0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetpointChoice {
    /// The wanted Q_av, m³/s.
    pub target_q_m3_s: f64,
    /// p0, Pa.
    pub p0_pa: f64,
    /// The feed-forward f, Hz.
    pub freq_hz: f64,
    /// The nominal model's Q_av at that f, m³/s.
    pub q_model_m3_s: f64,
    /// Whole cycles per trim segment.
    pub trim_cycles: u32,
}

/// A planned run: the plan, and what planning chose that the user should hear.
#[derive(Debug, Clone)]
pub struct PlannedRun {
    /// The validated plan.
    pub plan: RunPlan,
    /// With `--target-q-ul-s`: the feed-forward f chosen.
    pub setpoint: Option<SetpointChoice>,
}

/// A request refused, or a file it names that cannot be read. Every variant names its
/// setting as `pumpbench run`'s flag ([`RunRequestError::field`]).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunRequestError {
    /// A value outside its allowed range.
    #[error("{field} = {value} is out of range; allowed {allowed}")]
    OutOfRange {
        /// The setting's flag, e.g. `--zero-s`.
        field: &'static str,
        /// The value given, in the flag's unit.
        value: String,
        /// The allowed range, with its unit.
        allowed: &'static str,
    },
    /// A setting refused: with this link, with another setting, or without one it needs.
    #[error("{message}")]
    Refused {
        /// The setting's flag.
        field: &'static str,
        /// Why, naming the settings involved.
        message: String,
    },
    /// A file that cannot be read (a failure of the system, not of the request).
    #[error("{context}")]
    Read {
        /// The flag naming the file.
        field: &'static str,
        /// What was read.
        context: String,
        /// Why.
        source: std::io::Error,
    },
    /// An error of a part (a file's content, the drive, the model), with what it was about.
    #[error("{context}")]
    In {
        /// The flag concerned.
        field: &'static str,
        /// What it was about.
        context: String,
        /// The part's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The pump's or the model's parameters.
    #[error(transparent)]
    Param(#[from] pumpbench_model::pump::ParamError),
    /// The link cannot carry the samples.
    #[error(transparent)]
    Capacity(#[from] crate::link::any::CapacityError),
    /// Settings that span several parts.
    #[error(transparent)]
    Plan(#[from] PlanError),
    /// The metadata could not be written as JSON.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

impl RunRequestError {
    /// The flag of the setting refused (None: an error of the pump's, the model's or the
    /// plan's own checks, which name their parameter in the message).
    pub fn field(&self) -> Option<&'static str> {
        match self {
            RunRequestError::OutOfRange { field, .. }
            | RunRequestError::Refused { field, .. }
            | RunRequestError::Read { field, .. }
            | RunRequestError::In { field, .. } => Some(field),
            _ => None,
        }
    }

    pub(crate) fn refused(field: &'static str, message: impl Into<String>) -> Self {
        RunRequestError::Refused {
            field,
            message: message.into(),
        }
    }

    pub(crate) fn out_of_range(
        field: &'static str,
        value: impl std::fmt::Display,
        allowed: &'static str,
    ) -> Self {
        RunRequestError::OutOfRange {
            field,
            value: value.to_string(),
            allowed,
        }
    }

    pub(crate) fn within(
        field: &'static str,
        context: impl Into<String>,
        source: impl Into<Box<dyn std::error::Error + Send + Sync>>,
    ) -> Self {
        RunRequestError::In {
            field,
            context: context.into(),
            source: source.into(),
        }
    }
}

/// Checks the request and builds the run's plan; nothing is opened or written.
pub fn plan_run(r: &RunRequest) -> Result<PlannedRun, RunRequestError> {
    checks::refuse_conflicts(r)?;
    let drives = segments::drives(r)?;
    checks::refuse_zero_s(r)?;
    let truth = pump::truth(r, &drives.model)?;
    build::plan(r, drives, truth)
}

/// `v` (SI) in a flag's unit of `si_per_unit` SI units, as the user most likely typed it:
/// the shortest decimal that gives `v` again (`2000` µL/s, not `2000.0000000000002`).
pub(crate) fn in_unit(v: f64, si_per_unit: f64) -> f64 {
    let direct = v / si_per_unit;
    if !direct.is_finite() {
        return direct;
    }
    for digits in 1..=17 {
        let text = format!("{:.*e}", digits - 1, direct);
        if let Ok(x) = text.parse::<f64>() {
            if x * si_per_unit == v {
                return x;
            }
        }
    }
    direct
}

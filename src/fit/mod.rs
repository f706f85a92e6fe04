//! Fitting the model's parameters to a recording: the host core is replayed over the
//! recorded inputs with trial parameters, and the RMS of measured − model Q(t) over the
//! steady whole cycles (the same samples `run` reports as `q_rms_diff_ul_s`) is minimised by
//! Nelder–Mead over ln(parameter / nominal), so every parameter stays positive and steps
//! are relative.

pub mod nelder_mead;

use crate::model::pump::{ParamError, Pump};
use crate::service::core::{CoreConfig, CoreError, HostCore, Summary};
use crate::service::events::Discard;
use crate::service::inputs::{feed, CoreInput};

/// A parameter `fit` can vary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitParam {
    /// Young modulus E of the membranes.
    YoungsModulus,
    /// Viscosity η (Kelvin–Voigt).
    Viscosity,
    /// Hydraulic resistance of the chamber's channel section.
    RHydChamber,
    /// Hydraulic resistance of both valves' channel sections.
    RHydValve,
    /// Throttle area S̃ of the pneumatic lines.
    ThrottleArea,
}

impl FitParam {
    /// Every parameter, in the order of `--params` help.
    pub const ALL: [FitParam; 5] = [
        FitParam::YoungsModulus,
        FitParam::Viscosity,
        FitParam::RHydChamber,
        FitParam::RHydValve,
        FitParam::ThrottleArea,
    ];

    /// The name on the command line and in JSON.
    pub const fn name(self) -> &'static str {
        match self {
            FitParam::YoungsModulus => "e_kpa",
            FitParam::Viscosity => "eta_kpa_s",
            FitParam::RHydChamber => "r_hyd_chamber_pa_s_per_mm3",
            FitParam::RHydValve => "r_hyd_valve_pa_s_per_mm3",
            FitParam::ThrottleArea => "throttle_area_mm2",
        }
    }

    /// The parameter named `name` (as [`FitParam::name`], or with dashes as in the
    /// `model` flags: `e-kpa`).
    pub fn parse(name: &str) -> Option<FitParam> {
        let n = name.trim().replace('-', "_");
        FitParam::ALL.into_iter().find(|p| p.name() == n)
    }

    /// Factor from SI to the unit in the name.
    pub const fn display_per_si(self) -> f64 {
        match self {
            FitParam::YoungsModulus | FitParam::Viscosity => 1e-3,
            FitParam::RHydChamber | FitParam::RHydValve => 1e-9,
            FitParam::ThrottleArea => 1e6,
        }
    }

    /// The value in `pump`, SI.
    pub fn get(self, pump: &Pump) -> f64 {
        match self {
            FitParam::YoungsModulus => pump.material.youngs_modulus_pa,
            FitParam::Viscosity => pump.material.viscosity_pa_s,
            FitParam::RHydChamber => pump.membranes[1].r_hyd_pa_s_per_m3,
            FitParam::RHydValve => pump.membranes[0].r_hyd_pa_s_per_m3,
            FitParam::ThrottleArea => pump.pneumatics.throttle_area_m2,
        }
    }

    /// Sets the value in `pump`, SI.
    pub fn set(self, pump: &mut Pump, v: f64) {
        match self {
            FitParam::YoungsModulus => pump.material.youngs_modulus_pa = v,
            FitParam::Viscosity => pump.material.viscosity_pa_s = v,
            FitParam::RHydChamber => pump.membranes[1].r_hyd_pa_s_per_m3 = v,
            FitParam::RHydValve => {
                pump.membranes[0].r_hyd_pa_s_per_m3 = v;
                pump.membranes[2].r_hyd_pa_s_per_m3 = v;
            }
            FitParam::ThrottleArea => pump.pneumatics.throttle_area_m2 = v,
        }
    }
}

/// Why a fit could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    /// No parameter to vary.
    #[error("no parameter to fit; give one or more of {}", names())]
    NoParameters,
    /// A parameter given twice.
    #[error("parameter {0} is given twice")]
    Duplicate(&'static str),
    /// A nominal value that cannot be varied relatively.
    #[error("cannot fit {name}: its nominal value {value} is not positive (the fit varies ln(value/nominal))")]
    NotPositive {
        /// The parameter.
        name: &'static str,
        /// Its nominal value in its unit.
        value: f64,
    },
    /// The recording gives nothing to compare.
    #[error("the recording has no calibrated samples in steady whole cycles to fit against (Q_av unknown, or the run too short)")]
    NothingToFit,
    /// The nominal configuration itself is invalid.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The core failed on the recording's inputs.
    #[error(transparent)]
    Core(#[from] CoreError),
}

fn names() -> String {
    FitParam::ALL
        .iter()
        .map(|p| p.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// One fitted parameter.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FittedParam {
    /// Its name (with the unit of the values).
    pub name: &'static str,
    /// The nominal value (the recording's live model).
    pub nominal: f64,
    /// The fitted value.
    pub fitted: f64,
    /// The simulated pump's true value when the recording has one (`--sim` runs).
    pub truth: Option<f64>,
}

/// The outcome.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FitReport {
    /// The fitted parameters.
    pub params: Vec<FittedParam>,
    /// RMS(measured − model Q) with the nominal parameters, µL/s.
    pub rms_nominal_ul_s: f64,
    /// … with the fitted ones, µL/s.
    pub rms_fitted_ul_s: f64,
    /// The model's Q_av with the nominal parameters, µL/s.
    pub q_av_model_nominal_ul_s: Option<f64>,
    /// … with the fitted ones, µL/s.
    pub q_av_model_fitted_ul_s: Option<f64>,
    /// Q_av of the balance (or given), µL/s, with its standard error.
    pub q_av_balance_ul_s: Option<f64>,
    /// Its standard error, µL/s.
    pub q_av_balance_stderr_ul_s: Option<f64>,
    /// Objective evaluations (replays of the recording, plus trials outside the valid ranges).
    pub evaluations: usize,
    /// Whether the simplex met its tolerances.
    pub converged: bool,
}

/// The fit's objective, (µL/s)²: RMS(Q − model)² + w·(Q_av model − Q_av balance)². The
/// waveform carries the time constants (η, the throttle, R_hyd), the balance the absolute
/// scale (E): a waveform-only fit lets small shape differences pull the scale.
pub fn objective(s: &Summary, q_av_weight: f64) -> f64 {
    let Some(rms) = s.q_rms_diff_ul_s else {
        return f64::INFINITY;
    };
    let dq = match (s.q_av_model_ul_s, s.q_av_balance_ul_s) {
        (Some(m), Some(b)) => m - b,
        _ => 0.0,
    };
    rms * rms + q_av_weight * dq * dq
}

/// Replays `inputs` through a core built from `cfg` with `pump` as its model.
pub fn replay_with(
    cfg: &CoreConfig,
    pump: &Pump,
    inputs: &[CoreInput],
) -> Result<Summary, CoreError> {
    let mut c = cfg.clone();
    c.pump = pump.clone();
    let mut core = HostCore::new(c)?;
    feed(&mut core, inputs, &mut Discard)?;
    Ok(core.summary())
}

/// Fits `params` of the recording's nominal pump (`cfg.pump`) to its measured Q(t).
/// `truth`: the simulated pump, if known, for the report. `progress` is called after each
/// replay with the evaluation count and the best RMS so far, µL/s.
pub fn fit(
    cfg: &CoreConfig,
    inputs: &[CoreInput],
    params: &[FitParam],
    truth: Option<&Pump>,
    q_av_weight: f64,
    settings: &nelder_mead::Settings,
    mut progress: impl FnMut(usize, f64),
) -> Result<FitReport, FitError> {
    if params.is_empty() {
        return Err(FitError::NoParameters);
    }
    for (i, p) in params.iter().enumerate() {
        if params[..i].contains(p) {
            return Err(FitError::Duplicate(p.name()));
        }
    }
    let nominal = cfg.pump.clone();
    nominal.validate()?;
    let base: Vec<f64> = params.iter().map(|p| p.get(&nominal)).collect();
    for (p, v) in params.iter().zip(&base) {
        if !(*v > 0.0 && v.is_finite()) {
            return Err(FitError::NotPositive {
                name: p.name(),
                value: v * p.display_per_si(),
            });
        }
    }
    let pump_at = |x: &[f64]| {
        let mut pump = nominal.clone();
        for ((p, b), xi) in params.iter().zip(&base).zip(x) {
            p.set(&mut pump, b * xi.exp());
        }
        pump
    };
    // The simplex starts at the nominal point (x = 0) and never drops its best vertex, so
    // the first replay is the nominal one and the best replay seen is the fitted one.
    let mut first: Option<Summary> = None;
    let mut best: Option<(f64, Summary)> = None;
    let mut count = 0usize;
    let min = nelder_mead::minimize(
        |x| {
            let pump = pump_at(x);
            if pump.validate().is_err() {
                return Ok(f64::INFINITY);
            }
            let s = replay_with(cfg, &pump, inputs)?;
            if first.is_none() {
                if s.q_rms_diff_ul_s.is_none() {
                    return Err(FitError::NothingToFit);
                }
                first = Some(s.clone());
            }
            let v = objective(&s, q_av_weight);
            count += 1;
            if best.as_ref().is_none_or(|(b, _)| v < *b) {
                best = Some((v, s));
            }
            progress(count, best.as_ref().map_or(v, |(b, _)| *b));
            Ok::<f64, FitError>(v)
        },
        &vec![0.0; params.len()],
        settings,
    )?;
    let (Some(first), Some((_, last))) = (first, best) else {
        return Err(FitError::NothingToFit);
    };
    Ok(FitReport {
        params: params
            .iter()
            .zip(&base)
            .zip(&min.x)
            .map(|((p, b), x)| FittedParam {
                name: p.name(),
                nominal: b * p.display_per_si(),
                fitted: b * x.exp() * p.display_per_si(),
                truth: truth.map(|t| p.get(t) * p.display_per_si()),
            })
            .collect(),
        rms_nominal_ul_s: first.q_rms_diff_ul_s.unwrap_or(f64::NAN),
        rms_fitted_ul_s: last.q_rms_diff_ul_s.unwrap_or(f64::NAN),
        q_av_model_nominal_ul_s: first.q_av_model_ul_s,
        q_av_model_fitted_ul_s: last.q_av_model_ul_s,
        q_av_balance_ul_s: last.q_av_balance_ul_s,
        q_av_balance_stderr_ul_s: last.q_av_balance_stderr_ul_s,
        evaluations: min.evaluations,
        converged: min.converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::pump::Preset;

    #[test]
    fn parameters_round_trip_through_the_pump_and_their_names() {
        let mut pump = Pump::preset(Preset::III);
        for (i, p) in FitParam::ALL.into_iter().enumerate() {
            assert_eq!(FitParam::parse(p.name()), Some(p));
            let v = p.get(&pump) * (1.0 + 0.1 * (i + 1) as f64);
            p.set(&mut pump, v);
            assert_eq!(p.get(&pump), v);
        }
        assert_eq!(
            pump.membranes[0].r_hyd_pa_s_per_m3,
            pump.membranes[2].r_hyd_pa_s_per_m3
        );
        assert_eq!(FitParam::parse("E"), None);
        assert_eq!(FitParam::parse("eta-kpa-s"), Some(FitParam::Viscosity));
        assert!(
            (FitParam::YoungsModulus.get(&Pump::preset(Preset::I)) * 1e-3 - 760.0).abs() < 1e-9
        );
    }
}

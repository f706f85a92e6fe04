//! Fitting the model's parameters to a recording: the RMS of measured − model Q(t) over the
//! steady whole cycles (the same samples `run` reports as `q_rms_diff_ul_s`), as a replay of
//! the host core with trial parameters would compute it, plus the weighted Q_av mismatch
//! ([`objective`]), is minimised over x = ln(parameter / nominal), so every parameter stays
//! positive and steps are relative. The host core is replayed once per recording, recording
//! what it does with its model; each evaluation then runs only the model of the trial pump
//! over that trace ([`series::Prepared`], [`pumpbench_host_core::trace`]).
//!
//! The solver ([`Method`]): by default Levenberg–Marquardt on the residual vector whose
//! squares sum to the objective ([`levenberg_marquardt`]; each evaluation gives all the
//! residuals, so a Gauss–Newton step converges in a few iterations of p + 1 evaluations, the
//! Jacobian's p columns in parallel), started from the nominal pump; when it does not
//! converge, the Nelder–Mead simplex ([`nelder_mead`], the method before it) goes on from
//! its best point with the rest of the budget. `Method::NelderMead` is the simplex alone.
//! The standard errors come from their own central-difference Jacobian at the fitted point
//! ([`uncertainty`], below in [`fit_joint`]).

pub mod config;
pub mod levenberg_marquardt;
pub mod nelder_mead;
pub mod run;
pub mod series;
pub mod simulated;
pub mod uncertainty;

use pumpbench_host_core::core::{CoreConfig, CoreError, Summary};
use pumpbench_model::pump::{ParamError, Pump};
use pumpbench_record::inputs::CoreInput;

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
    /// No recording given.
    #[error("no recording to fit")]
    NoRecordings,
    /// A fitted parameter's nominal value differs between recordings fitted jointly.
    #[error("cannot fit {name} jointly: its nominal value is {first} in the first recording and {other} in {label}; fit recordings of the same nominal pump together (or give --config)")]
    NominalsDiffer {
        /// The parameter.
        name: &'static str,
        /// Its nominal value in the first recording.
        first: f64,
        /// … in the other one.
        other: f64,
        /// That recording.
        label: String,
    },
    /// The compared samples changed between the Jacobian's replays.
    #[error("{0}: the compared samples differ between nearby parameter values (calibration unstable); no standard errors")]
    Unstable(String),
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
    /// Statistical standard error of `fitted` (cycle-clustered sandwich, delta method):
    /// what averages away with more cycles; same unit; null when the data do not
    /// determine it.
    pub stderr: Option<f64>,
    /// The Q_av calibration's part alone (the balance's standard error, or the stated
    /// error of a given Q_av), same unit.
    pub stderr_calibration: Option<f64>,
    /// The model–data discrepancy's part alone (the mean residual waveform propagated
    /// through the fit), same unit.
    pub stderr_discrepancy: Option<f64>,
    /// The total standard error: statistical, calibration and discrepancy together (with
    /// their covariances), same unit.
    pub stderr_total: Option<f64>,
    /// 95 % interval `[low, high]` from the total (built in ln(value), Student's t over
    /// the cycles).
    pub ci95: Option<[f64; 2]>,
}

/// How well the fitted model describes a recording.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Goodness {
    /// RMS(measured − model Q) with the fitted parameters, at every compared sample, µL/s.
    pub rms_fitted_ul_s: Option<f64>,
    /// The noise floor measured from the data: RMS of the residuals' cycle-to-cycle spread
    /// at a fixed phase of the cycle (what no model can fit), µL/s.
    pub noise_floor_ul_s: Option<f64>,
    /// RMS of the part of the residual that is the same in every cycle (the mean residual
    /// waveform less its noise), µL/s.
    pub systematic_ul_s: Option<f64>,
    /// `systematic_ul_s` ÷ the RMS of the measured Q's waveform about its mean: the share
    /// of the signal the model misses.
    pub systematic_fraction: Option<f64>,
    /// The fitted model's Q_av, µL/s.
    pub q_av_model_ul_s: Option<f64>,
    /// The calibration's Q_av, µL/s.
    pub q_av_calibration_ul_s: Option<f64>,
    /// Where it comes from: `balance`, `given` or `imported`.
    pub q_av_source: Option<String>,
    /// model − calibration, µL/s.
    pub q_av_difference_ul_s: Option<f64>,
    /// The difference the intervals allow: 3 × the root of the calibration's variance and
    /// the fitted model's Q_av variance (from the total covariance), µL/s.
    pub q_av_difference_allowed_ul_s: Option<f64>,
    /// Whether the model describes the recording (no goodness warning).
    pub adequate: bool,
}

impl Goodness {
    /// No figures: what a recording without a run has (adequate, nothing measured).
    pub const NONE: Goodness = Goodness {
        rms_fitted_ul_s: None,
        noise_floor_ul_s: None,
        systematic_ul_s: None,
        systematic_fraction: None,
        q_av_model_ul_s: None,
        q_av_calibration_ul_s: None,
        q_av_source: None,
        q_av_difference_ul_s: None,
        q_av_difference_allowed_ul_s: None,
        adequate: true,
    };
}

/// One recording's part of a fit.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RecordingFit {
    /// The recording (as given).
    pub file: String,
    /// Whole steady cycles compared.
    pub cycles: usize,
    /// Samples compared.
    pub samples: usize,
    /// RMS(measured − model Q) with the nominal parameters, µL/s.
    pub rms_nominal_ul_s: Option<f64>,
    /// … with the fitted ones, µL/s.
    pub rms_fitted_ul_s: Option<f64>,
    /// The model's Q_av with the nominal parameters, µL/s.
    pub q_av_model_nominal_ul_s: Option<f64>,
    /// … with the fitted ones, µL/s.
    pub q_av_model_fitted_ul_s: Option<f64>,
    /// Q_av of the balance (or given), µL/s.
    pub q_av_balance_ul_s: Option<f64>,
    /// Its standard error, µL/s.
    pub q_av_balance_stderr_ul_s: Option<f64>,
    /// Where the Q_av comes from: `balance`, `given` (by hand to `run`) or `imported`
    /// (given to `import`).
    pub q_av_source: Option<String>,
    /// How well the fitted model describes this recording.
    pub goodness: Goodness,
    /// p0, kPa.
    pub p0_kpa: f64,
    /// Step rate f, Hz.
    pub freq_hz: f64,
}

/// The outcome.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FitReport {
    /// The fitted parameters.
    pub params: Vec<FittedParam>,
    /// RMS(measured − model Q) with the nominal parameters, µL/s (several recordings: the
    /// root of the mean of their squares).
    pub rms_nominal_ul_s: f64,
    /// … with the fitted ones, µL/s.
    pub rms_fitted_ul_s: f64,
    /// The model's Q_av with the nominal parameters, µL/s (one recording only).
    pub q_av_model_nominal_ul_s: Option<f64>,
    /// … with the fitted ones, µL/s.
    pub q_av_model_fitted_ul_s: Option<f64>,
    /// Q_av of the balance (or given), µL/s, with its standard error.
    pub q_av_balance_ul_s: Option<f64>,
    /// Its standard error, µL/s.
    pub q_av_balance_stderr_ul_s: Option<f64>,
    /// Objective evaluations (each a replay of every recording, plus trials outside the
    /// valid ranges).
    pub evaluations: usize,
    /// Whether the solver met its tolerances.
    pub converged: bool,
    /// The solver that gave the fitted point: `levenberg-marquardt`, `nelder-mead`, or
    /// `levenberg-marquardt, then nelder-mead` (the simplex's fallback when
    /// Levenberg–Marquardt did not converge).
    pub method: &'static str,
    /// Correlation matrix of the fitted parameters, in the order of `params` (null entries:
    /// undetermined).
    pub correlation: Vec<Vec<f64>>,
    /// Whole steady cycles compared (all recordings): the blocks of the standard errors.
    pub cycles: usize,
    /// How `stderr` and `ci95` were computed.
    pub uncertainty_method: &'static str,
    /// Whether every parameter is determined by the data (no identifiability warning).
    pub identifiable: bool,
    /// How well the fitted model describes the data (several recordings: the worst
    /// recording's figures; see `recordings[].goodness`).
    pub goodness: Goodness,
    /// Whether the model describes every recording (no goodness warning).
    pub adequate: bool,
    /// Identifiability and goodness warnings (empty when none).
    pub warnings: Vec<String>,
    /// Passes over the recordings in all: one replay of the host core per recording (which
    /// records the model's part, `series::Prepared`) plus the model's runs over it for the
    /// objective and the Jacobian.
    pub replays: usize,
    /// Each recording's part.
    pub recordings: Vec<RecordingFit>,
}

/// The method named in [`FitReport::uncertainty_method`].
pub const UNCERTAINTY_METHOD: &str = "stderr: sandwich of the per-cycle scores with Newey-West weights over neighbouring cycles, in ln(parameter); stderr_total adds the Q_av calibration's error and the model-data discrepancy (the mean residual waveform's spectrum less its noise, and the Q_av tension, propagated through the fit); ci95 from the total, Student t over cycles - 1";

/// A goodness warning when the part of the residual that is the same in every cycle is
/// more than this fraction of the measured Q's waveform (RMS about its mean).
pub const MAX_SYSTEMATIC_FRACTION: f64 = 0.1;
/// … and more than this multiple of the noise floor.
pub const MAX_SYSTEMATIC_TO_NOISE: f64 = 2.0;

/// A warning when a 95 % interval is wider than this fraction of the fitted value.
pub const MAX_CI_WIDTH_FRACTION: f64 = 0.5;
/// A warning when two parameters are correlated beyond this |ρ|.
pub const MAX_ABS_CORRELATION: f64 = 0.99;
/// Step of the central differences of the Jacobian, in ln(parameter).
pub const JACOBIAN_STEP: f64 = 0.01;

/// One recording to fit.
#[derive(Debug, Clone)]
pub struct Dataset<'a> {
    /// A label for reports (the file name).
    pub label: String,
    /// The recording's core configuration (its `pump` is the nominal).
    pub cfg: &'a CoreConfig,
    /// Its decoded inputs.
    pub inputs: &'a [CoreInput],
    /// The simulated pump, if known.
    pub truth: Option<Pump>,
    /// Standard error of a Q_av given by hand (the recording has no balance), µL/s.
    pub q_av_stderr_ul_s: Option<f64>,
    /// Whether the recording was made by `import` (a given Q_av is then `imported`).
    pub imported: bool,
}

/// Where a recording's Q_av comes from: `balance`, `given` or `imported`.
pub fn q_av_source(cfg: &CoreConfig, imported: bool) -> &'static str {
    match (&cfg.q_av, imported) {
        (pumpbench_host_core::core::QavMode::Balance { .. }, _) => "balance",
        (_, true) => "imported",
        _ => "given",
    }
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
    series::replay_summary(cfg, pump, inputs)
}

/// Runs `job(i)` for i in 0..n on up to `threads` threads, results in order.
pub fn parallel_map<T: Send>(n: usize, threads: usize, job: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = threads.clamp(1, n.max(1));
    if threads == 1 {
        return (0..n).map(job).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut out: Vec<(usize, T)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if i >= n {
                            break;
                        }
                        mine.push((i, job(i)));
                    }
                    mine
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    out.sort_by_key(|(i, _)| *i);
    out.into_iter().map(|(_, t)| t).collect()
}

/// Threads for replays: the machine's cores.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Which solver minimises the objective.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Levenberg–Marquardt on the residual vector ([`levenberg_marquardt`]), with the
    /// simplex as its fallback: the default, a few iterations of p + 1 evaluations.
    #[default]
    LevenbergMarquardt,
    /// The Nelder–Mead simplex on the objective's value ([`nelder_mead`]): the method before
    /// Levenberg–Marquardt, about 50·p evaluations.
    NelderMead,
}

impl Method {
    /// The name on the command line and in the report's `method`.
    pub const fn name(self) -> &'static str {
        match self {
            Method::LevenbergMarquardt => "levenberg-marquardt",
            Method::NelderMead => "nelder-mead",
        }
    }
}

/// How a fit minimises its objective.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// The solver.
    pub method: Method,
    /// Most objective evaluations in all (each runs the model over every recording once;
    /// a Jacobian column counts as one). Levenberg–Marquardt stops at the lesser of this
    /// and its own `max_evaluations`; the simplex gets what is left (its own
    /// `max_evaluations` is not used).
    pub max_evaluations: usize,
    /// Levenberg–Marquardt's tolerance and steps.
    pub levenberg_marquardt: levenberg_marquardt::Settings,
    /// The simplex's tolerances.
    pub nelder_mead: nelder_mead::Settings,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            method: Method::default(),
            max_evaluations: 300,
            levenberg_marquardt: levenberg_marquardt::Settings::default(),
            nelder_mead: nelder_mead::Settings::default(),
        }
    }
}

impl Settings {
    /// The defaults with `method` and at most `max_evaluations`.
    pub fn new(method: Method, max_evaluations: usize) -> Self {
        Settings {
            method,
            max_evaluations,
            ..Settings::default()
        }
    }
}

/// What the solvers' evaluations add up to.
struct Tally {
    /// The first evaluation's summaries (the nominal point).
    first: Option<Vec<Summary>>,
    /// Evaluations inside the valid ranges.
    count: usize,
    /// The least objective so far.
    best: f64,
    /// Model runs over the recordings' traces.
    replays: usize,
}

/// A solver's result.
struct Minimum {
    x: Vec<f64>,
    evaluations: usize,
    converged: bool,
}

/// The residual vector of the objective at each of `points` (None: a trial pump outside the
/// valid ranges): per recording, measured − model Q at its N compared samples ÷ √N, then
/// √w·(Q_av,model − Q_av,balance) (0 without a Q_av). Its squares sum to the sum of the
/// recordings' [`objective`]s. The points' runs (points × recordings) share the threads,
/// the rest going to each run's membranes.
fn residual_batch(
    points: &[Vec<f64>],
    prepared: &[series::Prepared],
    pump_for: &(dyn Fn(usize, &[f64]) -> Pump + Sync),
    q_av_weight: f64,
    threads: usize,
    tally: &mut Tally,
    progress: &mut dyn FnMut(usize, f64),
) -> Result<Vec<Option<Vec<f64>>>, FitError> {
    let n_rec = prepared.len();
    let pumps: Vec<Option<Vec<Pump>>> = points
        .iter()
        .map(|x| {
            let ps: Vec<Pump> = (0..n_rec).map(|r| pump_for(r, x)).collect();
            ps.iter().all(|p| p.validate().is_ok()).then_some(ps)
        })
        .collect();
    let jobs: Vec<(usize, usize, &Pump)> = pumps
        .iter()
        .enumerate()
        .filter_map(|(k, ps)| ps.as_ref().map(|ps| (k, ps)))
        .flat_map(|(k, ps)| ps.iter().enumerate().map(move |(r, p)| (k, r, p)))
        .collect();
    let outer = threads.clamp(1, jobs.len().max(1));
    let inner = (threads / outer).max(1);
    let runs = parallel_map(jobs.len(), outer, |i| {
        let (_, r, pump) = jobs[i];
        prepared[r].residuals(pump, inner)
    });
    tally.replays += runs.len();
    let mut runs = runs.into_iter();
    let mut out = Vec::with_capacity(points.len());
    for ps in &pumps {
        if ps.is_none() {
            out.push(None);
            continue;
        }
        let mut summaries = Vec::with_capacity(n_rec);
        let mut v = Vec::new();
        for _ in 0..n_rec {
            let Some(run) = runs.next() else {
                return Err(FitError::NothingToFit);
            };
            let (s, e) = run?;
            let scale = 1.0 / (e.len().max(1) as f64).sqrt();
            v.extend(e.iter().map(|e| e * scale));
            let dq = match (s.q_av_model_ul_s, s.q_av_balance_ul_s) {
                (Some(m), Some(b)) => m - b,
                _ => 0.0,
            };
            v.push(q_av_weight.sqrt() * dq);
            summaries.push(s);
        }
        if tally.first.is_none() {
            if summaries.iter().any(|s| s.q_rms_diff_ul_s.is_none()) {
                return Err(FitError::NothingToFit);
            }
            tally.first = Some(summaries.clone());
        }
        let f: f64 = summaries.iter().map(|s| objective(s, q_av_weight)).sum();
        tally.count += 1;
        tally.best = tally.best.min(f);
        progress(tally.count, tally.best);
        out.push(f.is_finite().then_some(v));
    }
    Ok(out)
}

/// Fits `params` of the recording's nominal pump (`cfg.pump`) to its measured Q(t).
/// `truth`: the simulated pump, if known, for the report. `progress` is called after each
/// replay with the evaluation count and the best objective so far, (µL/s)².
pub fn fit(
    cfg: &CoreConfig,
    inputs: &[CoreInput],
    params: &[FitParam],
    truth: Option<&Pump>,
    q_av_weight: f64,
    settings: &Settings,
    progress: impl FnMut(usize, f64),
) -> Result<FitReport, FitError> {
    let d = Dataset {
        label: String::new(),
        cfg,
        inputs,
        truth: truth.cloned(),
        q_av_stderr_ul_s: None,
        imported: false,
    };
    fit_joint(&[d], params, q_av_weight, settings, 1, progress)
}

/// The checks of a joint fit; the fitted parameters' nominal values (SI).
fn check_joint(data: &[Dataset<'_>], params: &[FitParam]) -> Result<Vec<f64>, FitError> {
    if params.is_empty() {
        return Err(FitError::NoParameters);
    }
    if data.is_empty() {
        return Err(FitError::NoRecordings);
    }
    for (i, p) in params.iter().enumerate() {
        if params[..i].contains(p) {
            return Err(FitError::Duplicate(p.name()));
        }
    }
    for d in data {
        d.cfg.pump.validate()?;
    }
    let nominal = &data[0].cfg.pump;
    let base: Vec<f64> = params.iter().map(|p| p.get(nominal)).collect();
    for (p, v) in params.iter().zip(&base) {
        if !(*v > 0.0 && v.is_finite()) {
            return Err(FitError::NotPositive {
                name: p.name(),
                value: v * p.display_per_si(),
            });
        }
        for d in &data[1..] {
            let other = p.get(&d.cfg.pump);
            if (other / v - 1.0).abs() > 1e-9 {
                return Err(FitError::NominalsDiffer {
                    name: p.name(),
                    first: v * p.display_per_si(),
                    other: other * p.display_per_si(),
                    label: d.label.clone(),
                });
            }
        }
    }
    Ok(base)
}

/// Fits `params`, shared by every recording (one E, one η, …), to all of `data` at once:
/// the objective is the sum of each recording's [`objective`]; each recording keeps its own
/// Q_av calibration (its balance scales its measured Q) as its nuisance parameter. Every
/// fitted parameter must have the same nominal value in every recording. Replays run on up
/// to `threads` threads.
pub fn fit_joint(
    data: &[Dataset<'_>],
    params: &[FitParam],
    q_av_weight: f64,
    settings: &Settings,
    threads: usize,
    progress: impl FnMut(usize, f64),
) -> Result<FitReport, FitError> {
    check_joint(data, params)?;
    // Each recording replayed once through the host core, recording its model's part; every
    // evaluation below runs only the model over that trace (`series::Prepared`).
    let prepared = parallel_map(data.len(), threads, |i| {
        series::prepare(data[i].cfg, data[i].inputs)
    })
    .into_iter()
    .collect::<Result<Vec<_>, _>>()?;
    fit_prepared(
        data,
        &prepared,
        params,
        q_av_weight,
        settings,
        threads,
        progress,
    )
}

/// As [`fit_joint`], with each recording already prepared (`prepared[i]` for `data[i]`, by
/// [`series::prepare`], [`series::prepare_bounded`] or [`series::prepare_stream`]): the
/// `inputs` of `data` are not read.
///
/// In four stages: the solvers find the minimum ([`Problem::minimize`]); central
/// differences around it give each recording's Jacobian ([`Problem::jacobian_runs`]);
/// each recording's uncertainty terms and report follow ([`Problem::recording`]); the
/// budget gives the parameters' errors, and the warnings judge what the data determine
/// ([`identifiability_warnings`]) and whether the model describes each recording
/// ([`judge_recordings`]).
pub fn fit_prepared(
    data: &[Dataset<'_>],
    prepared: &[series::Prepared],
    params: &[FitParam],
    q_av_weight: f64,
    settings: &Settings,
    threads: usize,
    progress: impl FnMut(usize, f64),
) -> Result<FitReport, FitError> {
    let base = check_joint(data, params)?;
    if prepared.len() != data.len() {
        return Err(FitError::NoRecordings);
    }
    let problem = Problem {
        data,
        prepared,
        params,
        base,
        q_av_weight,
        threads,
    };
    let (min, method, tally) = problem.minimize(settings, progress)?;
    let mut replays = data.len() + tally.replays;
    let Some(first) = tally.first else {
        return Err(FitError::NothingToFit);
    };
    let jobs = problem.jacobian_runs(&min.x)?;
    replays += jobs.len();
    let n_var = 2 * params.len() + 1;
    let mut parts = Vec::with_capacity(data.len());
    for (r, at) in jobs.chunks(n_var).enumerate() {
        parts.push(problem.recording(r, at, &first[r])?);
    }
    let mut warnings: Vec<String> = parts
        .iter()
        .filter(|part| part.q_av_unknown_error)
        .map(|part| {
            format!(
                "{}: Q_av is given without a standard error, so its error is not in the intervals (give --q-av-stderr-ul-s)",
                part.fit.file
            )
        })
        .collect();
    let terms: Vec<uncertainty::Terms> = parts
        .iter_mut()
        .map(|p| std::mem::take(&mut p.terms))
        .collect();
    let budget = match uncertainty::budget(&terms, params.len()) {
        Ok(b) => Some(b),
        Err(e) => {
            warnings.push(format!("no standard errors: {e}"));
            None
        }
    };
    let fitted = problem.fitted_params(&min.x, budget.as_ref());
    let cov = budget.as_ref().map(|b| &b.total);
    let correlation = cov.map_or_else(
        || vec![vec![f64::NAN; params.len()]; params.len()],
        |c| c.correlation(),
    );
    let cycles: usize = parts.iter().map(|p| p.fit.cycles).sum();
    identifiability_warnings(
        &mut warnings,
        params,
        &fitted,
        &correlation,
        cycles,
        cov.is_some(),
    );
    let identifiable = warnings.is_empty();
    let recordings = judge_recordings(parts, budget.as_ref(), &mut warnings);
    let adequate = recordings.iter().all(|r| r.goodness.adequate);
    let pooled = |f: &dyn Fn(&RecordingFit) -> Option<f64>| {
        let v: Vec<f64> = recordings
            .iter()
            .map(|r| f(r).unwrap_or(f64::NAN))
            .collect();
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
    };
    let one = |f: &dyn Fn(&RecordingFit) -> Option<f64>| {
        if recordings.len() == 1 {
            f(&recordings[0])
        } else {
            None
        }
    };
    Ok(FitReport {
        rms_nominal_ul_s: pooled(&|r| r.rms_nominal_ul_s),
        rms_fitted_ul_s: pooled(&|r| r.rms_fitted_ul_s),
        q_av_model_nominal_ul_s: one(&|r| r.q_av_model_nominal_ul_s),
        q_av_model_fitted_ul_s: one(&|r| r.q_av_model_fitted_ul_s),
        q_av_balance_ul_s: one(&|r| r.q_av_balance_ul_s),
        q_av_balance_stderr_ul_s: one(&|r| r.q_av_balance_stderr_ul_s),
        evaluations: min.evaluations,
        converged: min.converged,
        method,
        params: fitted,
        correlation,
        cycles,
        uncertainty_method: UNCERTAINTY_METHOD,
        identifiable,
        goodness: worst_goodness(&recordings),
        adequate,
        warnings,
        replays,
        recordings,
    })
}

/// A joint fit's fixed inputs: the recordings, their traces, the parameters (fitted as
/// x = ln(value / nominal)) and their nominal values.
struct Problem<'a, 'd> {
    data: &'a [Dataset<'d>],
    prepared: &'a [series::Prepared],
    params: &'a [FitParam],
    /// The parameters' nominal values (SI).
    base: Vec<f64>,
    q_av_weight: f64,
    threads: usize,
}

/// One recording's part of the fit, before the budget.
struct RecordingPart {
    terms: uncertainty::Terms,
    /// The measured waveform's RMS about its mean (the signal the model describes), µL/s.
    signal_rms_ul_s: f64,
    /// ∂Q_av,model/∂x (None: a run without a model Q_av).
    q_av_gradient: Option<Vec<f64>>,
    /// A Q_av given without a standard error, weighed in the objective.
    q_av_unknown_error: bool,
    fit: RecordingFit,
}

impl Problem<'_, '_> {
    /// Recording `r`'s nominal pump with the parameters at `x`.
    fn pump_at(&self, r: usize, x: &[f64]) -> Pump {
        let mut pump = self.data[r].cfg.pump.clone();
        for ((p, b), xi) in self.params.iter().zip(&self.base).zip(x) {
            p.set(&mut pump, b * xi.exp());
        }
        pump
    }

    /// Threads for `jobs` runs: across the runs first, the rest to each run's membranes.
    fn split(&self, jobs: usize) -> (usize, usize) {
        let outer = self.threads.clamp(1, jobs.max(1));
        (outer, (self.threads / outer).max(1))
    }

    /// Every recording's summary at `x` (None: a trial pump outside the valid ranges).
    fn summaries(&self, x: &[f64]) -> Result<Option<Vec<Summary>>, FitError> {
        let n = self.data.len();
        let pumps: Vec<Pump> = (0..n).map(|r| self.pump_at(r, x)).collect();
        if pumps.iter().any(|p| p.validate().is_err()) {
            return Ok(None);
        }
        let (outer, inner) = self.split(n);
        let out = parallel_map(n, outer, |i| self.prepared[i].summary(&pumps[i], inner));
        Ok(Some(out.into_iter().collect::<Result<Vec<_>, _>>()?))
    }

    /// The solvers: Levenberg–Marquardt on the residuals (or the simplex alone, as
    /// `settings` say), the simplex from its best point when it did not converge. Both
    /// start at the nominal point (x = 0), so the first evaluation is the nominal one
    /// (`Tally::first`).
    fn minimize(
        &self,
        settings: &Settings,
        mut progress: impl FnMut(usize, f64),
    ) -> Result<(Minimum, &'static str, Tally), FitError> {
        let mut tally = Tally {
            first: None,
            count: 0,
            best: f64::INFINITY,
            replays: 0,
        };
        let start = vec![0.0; self.params.len()];
        let mut method = settings.method.name();
        let mut min = match settings.method {
            Method::LevenbergMarquardt => {
                let lm_settings = levenberg_marquardt::Settings {
                    max_evaluations: settings
                        .max_evaluations
                        .min(settings.levenberg_marquardt.max_evaluations),
                    ..settings.levenberg_marquardt
                };
                let pump_for = |r: usize, x: &[f64]| self.pump_at(r, x);
                let lm = levenberg_marquardt::minimize(
                    |points: &[Vec<f64>]| {
                        residual_batch(
                            points,
                            self.prepared,
                            &pump_for,
                            self.q_av_weight,
                            self.threads,
                            &mut tally,
                            &mut progress,
                        )
                    },
                    &start,
                    &lm_settings,
                )?;
                Minimum {
                    converged: lm.converged(),
                    x: lm.x,
                    evaluations: lm.evaluations,
                }
            }
            Method::NelderMead => Minimum {
                x: start.clone(),
                evaluations: 0,
                converged: false,
            },
        };
        // The simplex: the method asked for, or the fallback when Levenberg–Marquardt did
        // not converge (from its best point, with the rest of the budget).
        let remaining = settings.max_evaluations.saturating_sub(min.evaluations);
        let fallback = !min.converged && remaining > self.params.len() + 1;
        if settings.method == Method::NelderMead || fallback {
            if settings.method == Method::LevenbergMarquardt {
                method = "levenberg-marquardt, then nelder-mead";
            }
            let nm_settings = nelder_mead::Settings {
                max_evaluations: remaining,
                ..settings.nelder_mead
            };
            let nm = nelder_mead::minimize(
                |x| {
                    let Some(s) = self.summaries(x)? else {
                        return Ok(f64::INFINITY);
                    };
                    tally.replays += s.len();
                    if tally.first.is_none() {
                        if s.iter().any(|s| s.q_rms_diff_ul_s.is_none()) {
                            return Err(FitError::NothingToFit);
                        }
                        tally.first = Some(s.clone());
                    }
                    let v: f64 = s.iter().map(|s| objective(s, self.q_av_weight)).sum();
                    tally.count += 1;
                    tally.best = tally.best.min(v);
                    progress(tally.count, tally.best);
                    Ok::<f64, FitError>(v)
                },
                &min.x,
                &nm_settings,
            )?;
            min = Minimum {
                x: nm.x,
                evaluations: min.evaluations + nm.evaluations,
                converged: nm.converged,
            };
        }
        Ok((min, method, tally))
    }

    /// The Jacobian's runs: central differences around the fitted point `x`, per
    /// recording (2p + 1 runs each: the point, then +h and −h in each parameter). Not the
    /// solver's: Levenberg–Marquardt's last Jacobian is a forward difference
    /// (first-order) taken at the point before its last step, over every compared sample,
    /// while the sandwich wants ∂e/∂x at the fitted point at the records' samples, to
    /// second order, the same whichever solver found the point (9 of the 31 runs of the
    /// 4-parameter bench fit, docs/ANALYSIS.md §"Speed").
    fn jacobian_runs(&self, x: &[f64]) -> Result<Vec<(Summary, series::Series)>, FitError> {
        let h = JACOBIAN_STEP;
        let n_var = 2 * self.params.len() + 1;
        let (outer, inner) = self.split(self.data.len() * n_var);
        let jobs = parallel_map(self.data.len() * n_var, outer, |k| {
            let (r, v) = (k / n_var, k % n_var);
            let mut x = x.to_vec();
            if v > 0 {
                let j = (v - 1) / 2;
                x[j] += if v % 2 == 1 { h } else { -h };
            }
            let pump = self.pump_at(r, &x);
            self.prepared[r].series(&pump, inner)
        });
        Ok(jobs.into_iter().collect::<Result<Vec<_>, _>>()?)
    }

    /// Recording `r`'s uncertainty terms and report from its Jacobian's runs `at`
    /// ([`Problem::jacobian_runs`]) and its nominal summary `f0`.
    fn recording(
        &self,
        r: usize,
        at: &[(Summary, series::Series)],
        f0: &Summary,
    ) -> Result<RecordingPart, FitError> {
        let d = &self.data[r];
        let p = self.params.len();
        let h = JACOBIAN_STEP;
        let (s0, c) = &at[0];
        let n = c.t_s.len();
        let mut jac = vec![0.0; n * p];
        let mut g = vec![0.0; p];
        let mut have_q_av = true;
        for j in 0..p {
            let (sp, cp) = &at[1 + 2 * j];
            let (sm, cm) = &at[2 + 2 * j];
            if cp.t_s.len() != n || cm.t_s.len() != n {
                return Err(FitError::Unstable(d.label.clone()));
            }
            for i in 0..n {
                jac[i * p + j] = -(cp.q_model_ul_s[i] - cm.q_model_ul_s[i]) / (2.0 * h);
            }
            match (sp.q_av_model_ul_s, sm.q_av_model_ul_s) {
                (Some(a), Some(b)) => g[j] = (a - b) / (2.0 * h),
                _ => have_q_av = false,
            }
        }
        let q_av_se = s0.q_av_balance_stderr_ul_s.or(d.q_av_stderr_ul_s);
        let balance = match (s0.q_av_balance_ul_s, s0.q_av_model_ul_s) {
            (Some(b), Some(_)) => Some((b, q_av_se.unwrap_or(0.0))),
            _ => None,
        };
        let q_av_unknown_error = balance.is_some() && q_av_se.is_none() && self.q_av_weight > 0.0;
        let terms = uncertainty::Terms {
            residual: (0..n)
                .map(|i| c.q_measured_ul_s[i] - c.q_model_ul_s[i])
                .collect(),
            measured: c.q_measured_ul_s.clone(),
            cycle: c.cycle.clone(),
            jacobian: jac,
            q_av_gradient: if have_q_av && balance.is_some() {
                g.clone()
            } else {
                Vec::new()
            },
            q_av_weight: self.q_av_weight,
            balance,
            q_av_model: s0.q_av_model_ul_s,
            discrepancy_group: (1.0 / self.prepared[r].thinning().records_share)
                .round()
                .max(1.0) as usize,
            phase: c
                .t_s
                .iter()
                .map(|t| (t / series::cycle_period_s(d.cfg)).rem_euclid(1.0))
                .collect(),
        };
        let signal_rms_ul_s = {
            let m = c.q_measured_ul_s.iter().sum::<f64>() / n.max(1) as f64;
            (c.q_measured_ul_s
                .iter()
                .map(|q| (q - m).powi(2))
                .sum::<f64>()
                / n.max(1) as f64)
                .sqrt()
        };
        let source = q_av_source(d.cfg, d.imported).to_string();
        let fit = RecordingFit {
            file: d.label.clone(),
            cycles: c.cycles,
            samples: n,
            rms_nominal_ul_s: f0.q_rms_diff_ul_s,
            rms_fitted_ul_s: s0.q_rms_diff_ul_s,
            q_av_model_nominal_ul_s: f0.q_av_model_ul_s,
            q_av_model_fitted_ul_s: s0.q_av_model_ul_s,
            q_av_balance_ul_s: s0.q_av_balance_ul_s,
            q_av_balance_stderr_ul_s: q_av_se,
            q_av_source: Some(source.clone()),
            goodness: Goodness {
                rms_fitted_ul_s: s0.q_rms_diff_ul_s,
                q_av_model_ul_s: s0.q_av_model_ul_s,
                q_av_calibration_ul_s: s0.q_av_balance_ul_s,
                q_av_source: Some(source),
                q_av_difference_ul_s: match (s0.q_av_model_ul_s, s0.q_av_balance_ul_s) {
                    (Some(m), Some(b)) => Some(m - b),
                    _ => None,
                },
                ..Goodness::NONE
            },
            p0_kpa: d.cfg.drive.p0_pa * 1e-3,
            freq_hz: d.cfg.drive.freq_hz,
        };
        Ok(RecordingPart {
            terms,
            signal_rms_ul_s,
            q_av_gradient: have_q_av.then_some(g),
            q_av_unknown_error,
            fit,
        })
    }

    /// The fitted parameters at `x`, in display units, with their errors from `budget`.
    fn fitted_params(&self, x: &[f64], budget: Option<&uncertainty::Budget>) -> Vec<FittedParam> {
        let p = self.params.len();
        let diag =
            |m: &[Vec<f64>]| -> Vec<f64> { (0..p).map(|i| m[i][i].max(0.0).sqrt()).collect() };
        let se_stat = budget.map(|b| diag(&b.statistical.cov));
        let se_cal = budget.map(|b| diag(&b.calibration));
        let se_disc = budget.map(|b| diag(&b.discrepancy));
        let se_x = budget.map(|b| b.total.stderr());
        let t95 = budget.map_or(f64::NAN, |b| b.total.t95());
        let truth = {
            let t: Vec<Option<&Pump>> = self.data.iter().map(|d| d.truth.as_ref()).collect();
            t[0].filter(|t0| {
                self.params.iter().all(|p| {
                    t.iter()
                        .all(|ti| ti.is_some_and(|ti| (p.get(ti) / p.get(t0) - 1.0).abs() < 1e-9))
                })
            })
        };
        self.params
            .iter()
            .enumerate()
            .map(|(j, p)| {
                let v = self.base[j] * x[j].exp() * p.display_per_si();
                let pick =
                    |s: &Option<Vec<f64>>| s.as_ref().map(|s| s[j]).filter(|s| s.is_finite());
                let se = pick(&se_x);
                FittedParam {
                    name: p.name(),
                    nominal: self.base[j] * p.display_per_si(),
                    fitted: v,
                    truth: truth.map(|t| p.get(t) * p.display_per_si()),
                    stderr: pick(&se_stat).map(|s| v * s),
                    stderr_calibration: pick(&se_cal).map(|s| v * s),
                    stderr_discrepancy: pick(&se_disc).map(|s| v * s),
                    stderr_total: se.map(|s| v * s),
                    ci95: se.map(|s| [v * (-t95 * s).exp(), v * (t95 * s).exp()]),
                }
            })
            .collect()
    }
}

/// What the data do not determine: a parameter whose interval is wider than
/// [`MAX_CI_WIDTH_FRACTION`] of its value, two parameters correlated beyond
/// [`MAX_ABS_CORRELATION`], standard errors from fewer than 5 cycles.
fn identifiability_warnings(
    warnings: &mut Vec<String>,
    params: &[FitParam],
    fitted: &[FittedParam],
    correlation: &[Vec<f64>],
    cycles: usize,
    have_errors: bool,
) {
    for q in fitted {
        match q.ci95 {
            Some([lo, hi]) if (hi - lo) > MAX_CI_WIDTH_FRACTION * q.fitted => warnings.push(format!(
                "{} is not determined by the data: its 95 % interval [{lo:.4}, {hi:.4}] is wider than {:.0} % of the fitted {:.4}",
                q.name,
                MAX_CI_WIDTH_FRACTION * 100.0,
                q.fitted
            )),
            _ => {}
        }
    }
    for a in 0..params.len() {
        for b in a + 1..params.len() {
            let r = correlation[a][b];
            if r.abs() > MAX_ABS_CORRELATION {
                warnings.push(format!(
                    "{} and {} are correlated (ρ = {r:.3}): the data determine a combination of them, not each",
                    params[a].name(),
                    params[b].name()
                ));
            }
        }
    }
    if have_errors && cycles < 5 {
        warnings.push(format!(
            "only {cycles} whole steady cycles: the standard errors are rough"
        ));
    }
}

/// Each recording's goodness from the budget's spread, and whether the model describes
/// it: not when its systematic mismatch is more than [`MAX_SYSTEMATIC_FRACTION`] of the
/// waveform and [`MAX_SYSTEMATIC_TO_NOISE`] times the noise, nor when the fitted model's
/// Q_av differs from the calibration's by more than the intervals allow (3 standard
/// deviations of the calibration's and the fitted model's Q_av errors, G·Cov·G).
fn judge_recordings(
    parts: Vec<RecordingPart>,
    budget: Option<&uncertainty::Budget>,
    warnings: &mut Vec<String>,
) -> Vec<RecordingFit> {
    let many = parts.len() > 1;
    let cov = budget.map(|b| &b.total);
    let mut recordings = Vec::with_capacity(parts.len());
    for (r, part) in parts.into_iter().enumerate() {
        let mut rec = part.fit;
        let g = &mut rec.goodness;
        if let Some(sp) = budget.map(|b| b.spread[r]) {
            g.noise_floor_ul_s = sp.noise_floor_ul_s;
            g.systematic_ul_s = sp.systematic_ul_s;
            g.systematic_fraction = sp
                .systematic_ul_s
                .map(|s| s / part.signal_rms_ul_s)
                .filter(|f| f.is_finite());
        }
        if let (Some(cov), Some(grad)) = (cov, part.q_av_gradient.as_ref()) {
            let p = grad.len();
            let var_model: f64 = (0..p)
                .map(|j| {
                    (0..p)
                        .map(|k| grad[j] * cov.cov[j][k] * grad[k])
                        .sum::<f64>()
                })
                .sum();
            let se_cal = rec.q_av_balance_stderr_ul_s.unwrap_or(0.0);
            g.q_av_difference_allowed_ul_s =
                Some(3.0 * (se_cal * se_cal + var_model.max(0.0)).sqrt());
        }
        let label = if many {
            format!("{}: ", rec.file)
        } else {
            String::new()
        };
        if let (Some(sys), Some(noise), Some(frac)) =
            (g.systematic_ul_s, g.noise_floor_ul_s, g.systematic_fraction)
        {
            if frac > MAX_SYSTEMATIC_FRACTION && sys > MAX_SYSTEMATIC_TO_NOISE * noise {
                g.adequate = false;
                warnings.push(format!(
                    "{label}the model does not describe this recording: RMS {:.3} µL/s against {noise:.3} µL/s of cycle-to-cycle noise ({sys:.3} µL/s the same in every cycle, {:.0} % of the measured waveform); the intervals give precision, not accuracy",
                    g.rms_fitted_ul_s.unwrap_or(f64::NAN),
                    100.0 * frac
                ));
            }
        }
        if let (Some(d), Some(allowed)) = (g.q_av_difference_ul_s, g.q_av_difference_allowed_ul_s) {
            if d.abs() > allowed {
                g.adequate = false;
                warnings.push(format!(
                    "{label}the fitted model's Q_av {:.4} µL/s differs from the {} Q_av {:.4} µL/s by {d:+.4} µL/s, more than the intervals allow ({allowed:.4}): the model cannot match both the waveform and the average flow; check the Q_av, the pump and p0",
                    g.q_av_model_ul_s.unwrap_or(f64::NAN),
                    g.q_av_source.as_deref().unwrap_or("calibration"),
                    g.q_av_calibration_ul_s.unwrap_or(f64::NAN),
                ));
            }
        }
        recordings.push(rec);
    }
    recordings
}

/// The worst recording's goodness: the largest systematic fraction among the inadequate
/// ones, else overall.
fn worst_goodness(recordings: &[RecordingFit]) -> Goodness {
    recordings
        .iter()
        .max_by(|a, b| {
            (!a.goodness.adequate).cmp(&!b.goodness.adequate).then(
                a.goodness
                    .systematic_fraction
                    .unwrap_or(0.0)
                    .total_cmp(&b.goodness.systematic_fraction.unwrap_or(0.0)),
            )
        })
        .map_or(Goodness::NONE, |r| r.goodness.clone())
}

/// The nominal pump with the report's fitted values.
pub fn fitted_pump(nominal: &Pump, report: &FitReport) -> Pump {
    let mut pump = nominal.clone();
    for q in &report.params {
        if let Some(p) = FitParam::parse(q.name) {
            p.set(&mut pump, q.fitted / p.display_per_si());
        }
    }
    pump
}

#[cfg(test)]
mod tests {
    use super::*;
    use pumpbench_model::pump::Preset;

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

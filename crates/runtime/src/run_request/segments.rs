//! The run's drives: the single run's, a `--plan` file's segments, or the
//! `--target-q-ul-s` setpoint's first trim segment, each checked as a single run's is.

use super::{checks::check_drive, ModelConfig, RunRequest, RunRequestError, SetpointChoice};
use crate::experiment::{ExperimentPlan, SegmentDrive};
use pumpbench_host_core::{
    core::SegmentConfig,
    setpoint::{choose_freq, trim_cycles, SetpointConfig},
};
use pumpbench_model::pump::{Drive, ModelOptions, Pump};
use std::{path::Path, time::Duration};

/// What the drives of a run come to.
pub(super) struct Drives {
    /// The pump and model options (with the overrides: the simulated pump's base).
    pub model: ModelConfig,
    /// The host's nominal pump.
    pub nominal: Pump,
    /// The first drive (the run's, or the first segment's).
    pub drive: Drive,
    /// The first drive's length (None: until cancelled).
    pub duration: Option<Duration>,
    /// The segments (empty: a single run).
    pub segments: Vec<SegmentConfig>,
    /// The setpoint's controller.
    pub setpoint: Option<SetpointConfig>,
    /// What the setpoint chose.
    pub choice: Option<SetpointChoice>,
    /// The plan file's text, recorded with the run.
    pub plan_text: Option<String>,
}

/// Reads the plan, builds the pump and checks every drive.
pub(super) fn drives(r: &RunRequest) -> Result<Drives, RunRequestError> {
    let (experiment, plan_text) = match &r.plan {
        None => (None, None),
        Some(path) => {
            let (x, text) = read_plan(r, path)?;
            (Some(x), Some(text))
        }
    };
    let mut pump = r.pump.clone();
    if let Some(p) = experiment.as_ref().and_then(|x| x.pump) {
        if pump.preset.is_some_and(|q| q != p) {
            return Err(RunRequestError::refused(
                "--pump",
                "--pump and `pump` in the --plan file name different presets; keep one",
            ));
        }
        pump.preset = Some(p);
    }
    let model = pump.build()?;
    let drive = Drive {
        p0_pa: r.p0_pa.or(model.p0_pa).unwrap_or(RunRequest::DEFAULT_P0_PA),
        freq_hz: r
            .freq_hz
            .or(model.freq_hz)
            .unwrap_or(RunRequest::DEFAULT_FREQ_HZ),
        sequence: model.sequence.clone(),
    };
    // The host's nominal model: the material overrides only describe the simulated truth.
    let nominal = pump.nominal(model.options)?;
    let mut setpoint = None;
    let mut choice = None;
    let segments = match (&experiment, r.target_q_m3_s) {
        (Some(x), _) => plan_segments(r, x, &drive, &nominal, &model.options)?,
        (None, Some(q)) => {
            let (seg, sp, c) = setpoint_segment(r, q, &drive, &nominal, &model.options)?;
            setpoint = Some(sp);
            choice = Some(c);
            vec![seg]
        }
        (None, None) => {
            check_drive(r, &drive, r.duration)?;
            Vec::new()
        }
    };
    let (drive, duration) = match segments.first() {
        Some(s) => (
            s.drive.clone(),
            Some(Duration::from_secs_f64(s.duration_s())),
        ),
        None => (drive, r.duration),
    };
    Ok(Drives {
        model,
        nominal,
        drive,
        duration,
        segments,
        setpoint,
        choice,
        plan_text,
    })
}

/// Reads and expands the plan file (the settings it replaces refused).
fn read_plan(r: &RunRequest, path: &Path) -> Result<(ExperimentPlan, String), RunRequestError> {
    for (flag, given) in [
        ("--target-q-ul-s", r.target_q_m3_s.is_some()),
        ("--duration", r.duration.is_some()),
        ("--q-av-ul-s", r.q_av_m3_s.is_some()),
    ] {
        if given {
            let why = if flag == "--duration" {
                "the plan's segments give the run's length"
            } else if flag == "--target-q-ul-s" {
                "give a segment `target_q_ul_s` in the plan"
            } else {
                "every segment has a Q_av of its own (from the balance)"
            };
            return Err(RunRequestError::refused(
                flag,
                format!("{flag} does not go with --plan: {why}"),
            ));
        }
    }
    let text = std::fs::read_to_string(path).map_err(|source| RunRequestError::Read {
        field: "--plan",
        context: format!("reading {}", path.display()),
        source,
    })?;
    let x = crate::experiment::parse(&text)
        .map_err(|e| RunRequestError::within("--plan", format!("--plan {}", path.display()), e))?;
    if r.zero_s == 0.0 && x.segments.iter().skip(1).any(|s| s.rezero) {
        return Err(RunRequestError::refused(
            "--zero-s",
            format!(
                "--plan {}: `rezero = true` asks for zero readings between segments; --zero-s 0 takes none (give --zero-s > 0)",
                path.display()
            ),
        ));
    }
    Ok((x, text))
}

/// The f a setpoint may set, Hz: from 0.5 Hz up to 5 samples per step (at most 50 Hz).
fn setpoint_range_hz(r: &RunRequest) -> (f64, f64) {
    (0.5, (f64::from(r.sample_rate_hz) / 5.0).clamp(0.5, 50.0))
}

/// The plan's segments as the core runs them, each checked as a single run's drive is.
fn plan_segments(
    r: &RunRequest,
    x: &ExperimentPlan,
    base: &Drive,
    nominal: &Pump,
    options: &ModelOptions,
) -> Result<Vec<SegmentConfig>, RunRequestError> {
    let path = r.plan.as_deref().unwrap_or(Path::new(""));
    let mut out = Vec::with_capacity(x.segments.len());
    for (i, seg) in x.segments.iter().enumerate() {
        let mut drive = base.clone();
        if let Some(p) = seg.p0_pa {
            drive.p0_pa = p;
        }
        if let Some(s) = &seg.sequence {
            drive.sequence = s.clone();
        }
        let (target_q_m3_s, choice) = match seg.drive {
            None => (None, None),
            Some(SegmentDrive::Freq { freq_hz }) => {
                drive.freq_hz = freq_hz;
                (None, None)
            }
            Some(SegmentDrive::TargetQ { q_av_m3_s }) => {
                // The feed-forward f from the nominal model, trimmed within the segment's
                // length as `--target-q-ul-s` is.
                let (lo, hi) = setpoint_range_hz(r);
                let c = choose_freq(nominal, options, &drive, q_av_m3_s, lo, hi).map_err(|e| {
                    RunRequestError::within(
                        "--plan",
                        format!("--plan {}: segment {i}", path.display()),
                        e,
                    )
                })?;
                drive.freq_hz = c.freq_hz;
                (Some(q_av_m3_s), Some(c))
            }
        };
        let what = format!(
            "--plan {}: segment {i} (p0 = {} kPa, f = {} Hz)",
            path.display(),
            drive.p0_pa / 1e3,
            drive.freq_hz
        );
        let cycle_s = drive.sequence.len() as f64 / drive.freq_hz;
        let cycles = seg.cycles(cycle_s);
        if cycles == 0 {
            return Err(RunRequestError::refused(
                "--plan",
                format!(
                    "{what}: duration_s leaves no whole cycle after the warm-up period and {} settle cycles ({cycle_s} s each)",
                    seg.settle_cycles
                ),
            ));
        }
        let mut sc = SegmentConfig {
            drive,
            settle_cycles: seg.settle_cycles,
            cycles,
            target_q_m3_s,
            setpoint: None,
            // The first segment's zero reading is the run's.
            rezero: seg.rezero && i > 0,
        };
        check_drive(r, &sc.drive, Some(Duration::from_secs_f64(sc.duration_s())))
            .map_err(|e| RunRequestError::within("--plan", what, e))?;
        if let (Some(q), Some(c)) = (target_q_m3_s, choice) {
            // Its trim segments fill its planned length: the first at the feed-forward f
            // for at most the trim window's cycles, then one per trim while it fits.
            let (lo, hi) = setpoint_range_hz(r);
            let length_s = sc.duration_s();
            sc.cycles = sc.cycles.min(trim_cycles(cycle_s));
            sc.setpoint = Some(SetpointConfig::new(q, &c, lo, hi, length_s));
        }
        out.push(sc);
    }
    Ok(out)
}

/// `--target-q-ul-s`: the first trim segment at the feed-forward f from the nominal
/// model, and the controller's settings (the run's length is the request's duration).
fn setpoint_segment(
    r: &RunRequest,
    q: f64,
    base: &Drive,
    nominal: &Pump,
    options: &ModelOptions,
) -> Result<(SegmentConfig, SetpointConfig, SetpointChoice), RunRequestError> {
    use pumpbench_model::constants::M3_PER_UL;
    if !(q > 0.0 && q <= 1000.0 * M3_PER_UL) {
        return Err(RunRequestError::out_of_range(
            "--target-q-ul-s",
            super::in_unit(q, M3_PER_UL),
            "(0, 1000] µL/s",
        ));
    }
    if r.freq_hz.is_some() {
        return Err(RunRequestError::refused(
            "--target-q-ul-s",
            "--target-q-ul-s and --freq-hz both set f; keep one",
        ));
    }
    if r.q_av_m3_s.is_some() {
        return Err(RunRequestError::refused(
            "--target-q-ul-s",
            "--target-q-ul-s trims f from the balance's Q_av; --q-av-ul-s does not go with it",
        ));
    }
    let Some(total) = r.duration else {
        return Err(RunRequestError::refused(
            "--target-q-ul-s",
            "--target-q-ul-s needs --duration (the trim runs in segments until then)",
        ));
    };
    let (lo, hi) = setpoint_range_hz(r);
    let c = choose_freq(nominal, options, base, q, lo, hi)
        .map_err(|e| RunRequestError::within("--target-q-ul-s", "--target-q-ul-s", e))?;
    let mut drive = base.clone();
    drive.freq_hz = c.freq_hz;
    let cycle_s = drive.sequence.len() as f64 / drive.freq_hz;
    let seg = SegmentConfig {
        drive,
        settle_cycles: 1,
        cycles: trim_cycles(cycle_s),
        target_q_m3_s: Some(q),
        setpoint: None,
        rezero: false,
    };
    check_drive(r, &seg.drive, Some(total))
        .map_err(|e| RunRequestError::within("--target-q-ul-s", "--target-q-ul-s", e))?;
    if seg.duration_s() > total.as_secs_f64() {
        return Err(RunRequestError::refused(
            "--duration",
            format!(
                "--duration {} s is shorter than one trim segment ({:.1} s at the feed-forward f = {:.3} Hz)",
                total.as_secs_f64(),
                seg.duration_s(),
                c.freq_hz
            ),
        ));
    }
    let choice = SetpointChoice {
        target_q_m3_s: q,
        p0_pa: base.p0_pa,
        freq_hz: c.freq_hz,
        q_model_m3_s: c.q_model_m3_s,
        trim_cycles: seg.cycles,
    };
    let sp = SetpointConfig::new(q, &c, lo, hi, total.as_secs_f64());
    Ok((seg, sp, choice))
}

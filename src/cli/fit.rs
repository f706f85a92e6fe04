//! `pumpbench fit FILE.mcap`: fits model parameters (E, η, the hydraulic resistances, the
//! throttle area) to a recording's measured Q(t).

use crate::fit::{fit, nelder_mead, FitParam, FitReport};
use crate::model::pump::Pump;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `pumpbench fit`.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// The recording.
    pub file: PathBuf,
    /// Parameters to fit, comma-separated: e_kpa, eta_kpa_s, r_hyd_chamber_pa_s_per_mm3,
    /// r_hyd_valve_pa_s_per_mm3, throttle_area_mm2.
    #[arg(long, value_delimiter = ',', default_value = "e_kpa,eta_kpa_s")]
    pub params: Vec<String>,
    /// Weight w of the Q_av mismatch in the objective RMS(Q − model)² + w·(Q_av model −
    /// Q_av balance)²; 0 fits the waveform alone.
    #[arg(long, default_value_t = 10.0)]
    pub q_av_weight: f64,
    /// Most replays of the recording.
    #[arg(long, default_value_t = 300)]
    pub max_evaluations: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress line.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `pumpbench fit`.
pub fn run(a: FitArgs) -> Result<u8> {
    if !a.file.exists() {
        bail!("{}: no such file", a.file.display());
    }
    let mut params = Vec::new();
    for name in &a.params {
        let p = FitParam::parse(name).with_context(|| {
            format!(
                "--params: unknown parameter {name:?}; allowed: {}",
                FitParam::ALL.map(|p| p.name()).join(", ")
            )
        })?;
        params.push(p);
    }
    if !(a.q_av_weight >= 0.0 && a.q_av_weight <= 1e6) {
        bail!(
            "--q-av-weight = {} is out of range; allowed [0, 1e6]",
            a.q_av_weight
        );
    }
    if !(10..=100_000).contains(&a.max_evaluations) {
        bail!(
            "--max-evaluations = {} is out of range; allowed [10, 100000]",
            a.max_evaluations
        );
    }
    let data = crate::service::inputs::load_inputs(&a.file)?;
    let truth: Option<Pump> = data
        .run_config
        .get("pump_truth")
        .and_then(|t| serde_json::from_str(t).ok());
    let settings = nelder_mead::Settings {
        max_evaluations: a.max_evaluations,
        ..nelder_mead::Settings::default()
    };
    #[allow(clippy::disallowed_methods)] // reports the fit's wall time
    let started = std::time::Instant::now();
    let report = fit(
        &data.cfg,
        &data.inputs,
        &params,
        truth.as_ref(),
        a.q_av_weight,
        &settings,
        |n, best| {
            if !a.quiet {
                eprint!(
                    "\rreplay {n:4} of at most {} | best objective {best:.6} (µL/s)² | {:.1} s   ",
                    a.max_evaluations,
                    started.elapsed().as_secs_f64()
                );
                let _ = std::io::stderr().flush();
            }
        },
    )
    .with_context(|| format!("fitting {}", a.file.display()))?;
    if !a.quiet {
        eprintln!();
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_report(&report);
    }
    Ok(0)
}

fn print_report(r: &FitReport) {
    let f = |x: Option<f64>| x.map_or("—".to_string(), |v| format!("{v:.4}"));
    println!(
        "{:<28} {:>12} {:>12} {:>12}",
        "parameter", "nominal", "fitted", "truth"
    );
    for p in &r.params {
        println!(
            "{:<28} {:>12.5} {:>12.5} {:>12}",
            p.name,
            p.nominal,
            p.fitted,
            p.truth.map_or("—".to_string(), |t| format!("{t:.5}"))
        );
    }
    println!(
        "RMS(Q − model)   {:.5} → {:.5} µL/s",
        r.rms_nominal_ul_s, r.rms_fitted_ul_s
    );
    println!(
        "Q_av model       {} → {} µL/s (balance {} ± {} µL/s)",
        f(r.q_av_model_nominal_ul_s),
        f(r.q_av_model_fitted_ul_s),
        f(r.q_av_balance_ul_s),
        f(r.q_av_balance_stderr_ul_s)
    );
    println!(
        "{} replays, {}",
        r.evaluations,
        if r.converged {
            "converged"
        } else {
            "stopped at --max-evaluations (not converged)"
        }
    );
}

//! `pumpbench fit FILE.mcap [FILE2.mcap …]`: fits model parameters (E, η, the hydraulic
//! resistances, the throttle area) to recordings' measured Q(t), with standard errors and
//! 95 % intervals; several recordings are fitted jointly, or each on its own (`--each`).

use crate::cli::progress::{Mode, Progress};
use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_analysis::fit::{
    config::pump_toml,
    default_threads, fitted_pump,
    run::{fit_recordings, table_csv, table_markdown, FitOptions, Observer, Outcome, Row},
    series::Thinning,
    FitParam, FitReport, Method,
};
use pumpbench_record::output::write_text;
use std::path::PathBuf;

/// Arguments of `pumpbench fit`.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// Recordings (MCAP), or folders of them (every `*.mcap` inside). Several are fitted
    /// jointly (one value of each parameter for all) unless --each.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Parameters to fit, comma-separated: e_kpa, eta_kpa_s, r_hyd_chamber_pa_s_per_mm3,
    /// r_hyd_valve_pa_s_per_mm3, throttle_area_mm2.
    #[arg(long, value_delimiter = ',', default_value = "e_kpa,eta_kpa_s")]
    pub params: Vec<String>,
    /// Weight w of the Q_av mismatch in the objective RMS(Q − model)² + w·(Q_av model −
    /// Q_av balance)²; 0 fits the waveform alone.
    #[arg(long, default_value_t = 10.0)]
    pub q_av_weight: f64,
    /// Most objective evaluations (each one replay of every recording; a Jacobian column
    /// counts as one).
    #[arg(long, default_value_t = 300)]
    pub max_evaluations: usize,
    /// The solver: levenberg-marquardt (alias lm; least squares on the residuals, a few
    /// iterations, falling back to the simplex if it does not converge) or nelder-mead (the
    /// simplex alone, the method before).
    #[arg(long, value_enum, default_value_t = MethodArg::LevenbergMarquardt)]
    pub method: MethodArg,
    /// Fit every recording on its own (in parallel) instead of jointly.
    #[arg(long)]
    pub each: bool,
    /// With --each: write the table of fitted parameters per recording here as CSV, and
    /// beside it (same name, `.md`) as Markdown.
    #[arg(long)]
    pub table: Option<PathBuf>,
    /// Write the fitted pump as a TOML configuration (for `--config`, `run --truth`,
    /// `fit --config`). Not with --each.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Start from (and report as nominal) the pump in this TOML file instead of each
    /// recording's live model.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Standard error of a Q_av given by hand (recordings without a balance, e.g. imported
    /// with --q-av-ul-s), µL/s; default: the value stored by `import --q-av-stderr-ul-s`.
    #[arg(long)]
    pub q_av_stderr_ul_s: Option<f64>,
    /// Fit only this first fraction of each recording (its inputs in file order), in (0, 1].
    #[arg(long, default_value_t = 1.0)]
    pub first_fraction: f64,
    /// Replace existing output files.
    #[arg(long)]
    pub overwrite: bool,
    /// Threads for replays (default: the machine's cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print the report as JSON (--each: an array of reports).
    #[arg(long)]
    pub json: bool,
    /// No progress (on a terminal a bar, otherwise a line every 5 s).
    #[arg(long)]
    pub quiet: bool,
}

/// `--method`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// Levenberg–Marquardt, with the simplex as its fallback.
    #[value(name = "levenberg-marquardt", alias = "lm")]
    LevenbergMarquardt,
    /// The Nelder–Mead simplex.
    #[value(name = "nelder-mead")]
    NelderMead,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Method {
        match m {
            MethodArg::LevenbergMarquardt => Method::LevenbergMarquardt,
            MethodArg::NelderMead => Method::NelderMead,
        }
    }
}

/// Recordings named by `files` (folders expanded to their `*.mcap`, sorted).
pub fn expand_recordings(files: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for f in files {
        if f.is_dir() {
            let mut inside: Vec<PathBuf> = std::fs::read_dir(f)
                .with_context(|| format!("reading folder {}", f.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                .collect();
            inside.sort();
            if inside.is_empty() {
                bail!("{}: no *.mcap recordings in this folder", f.display());
            }
            out.extend(inside);
        } else if f.exists() {
            out.push(f.clone());
        } else {
            bail!("{}: no such file", f.display());
        }
    }
    Ok(out)
}

/// Runs `pumpbench fit`.
pub fn run(a: FitArgs) -> Result<u8> {
    let (files, params, threads) = crate::cli::usage::usage(check(&a))?;
    fit(&a, files, params, threads)
}

/// The flags and paths, before anything is read.
fn check(a: &FitArgs) -> Result<(Vec<PathBuf>, Vec<FitParam>, usize)> {
    let files = expand_recordings(&a.files)?;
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
    if !(a.first_fraction > 0.0 && a.first_fraction <= 1.0) {
        bail!(
            "--first-fraction = {} is out of range; allowed (0, 1]",
            a.first_fraction
        );
    }
    if let Some(se) = a.q_av_stderr_ul_s {
        if !(se > 0.0 && se <= 1e6) {
            bail!("--q-av-stderr-ul-s = {se} is out of range; allowed (0, 1e6]");
        }
    }
    let threads = a.threads.unwrap_or_else(default_threads);
    if !(1..=256).contains(&threads) {
        bail!("--threads = {threads} is out of range; allowed [1, 256]");
    }
    if a.each && a.output.is_some() {
        bail!("--output writes one fitted pump: not with --each (use --table)");
    }
    if a.table.is_some() && !a.each {
        bail!("--table is the per-recording table of --each");
    }
    {
        let mut inputs: Vec<(&str, &std::path::Path)> =
            a.files.iter().map(|f| ("FILES", f.as_path())).collect();
        if let Some(c) = &a.config {
            inputs.push(("--config", c.as_path()));
        }
        crate::cli::paths::refuse_clashes(
            &inputs,
            &[
                ("--output", a.output.as_deref()),
                ("--table", a.table.as_deref()),
            ],
        )?;
    }
    for out in [a.output.as_ref(), a.table.as_ref()].into_iter().flatten() {
        if out.exists() && !a.overwrite {
            bail!(
                "{} already exists (give --overwrite to replace it)",
                out.display()
            );
        }
    }
    Ok((files, params, threads))
}

/// The progress of a fit, on the status line.
struct Shown {
    progress: std::sync::Mutex<Option<Progress>>,
    mode: Mode,
    each: Option<u64>,
    max_evaluations: u64,
}

impl Shown {
    fn with<T>(&self, f: impl FnOnce(&Progress) -> T) -> Option<T> {
        self.progress.lock().ok()?.as_ref().map(f)
    }

    fn finish(&self) {
        if let Some(p) = self.progress.lock().ok().and_then(|mut p| p.take()) {
            p.finish();
        }
    }
}

impl Observer for Shown {
    fn warning(&self, text: &str) {
        eprintln!("warning: {text}");
    }

    fn prepared(&self, label: &str, t: &Thinning) {
        if !t.is_whole() {
            eprintln!(
                "note: {label}: the fit compares {:.3} % of its {} samples in steady whole cycles and takes the standard errors from {:.3} % of its {} records (an even share of every cycle's phase)",
                100.0 * t.compared_share,
                t.compared,
                100.0 * t.records_share,
                t.records
            );
        }
        if self.each.is_none() {
            // The evaluations follow.
            let mut p = self.progress.lock().ok();
            if let Some(p) = p.as_mut() {
                if let Some(old) = p.take() {
                    old.finish();
                }
                **p = Some(Progress::start(
                    self.mode,
                    "fit",
                    Some(self.max_evaluations),
                    "evaluations at most",
                ));
            }
        }
    }

    fn reading(&self, label: &str, inputs: u64, parts: (usize, usize)) {
        if self.each.is_none() {
            self.with(|p| {
                p.set_position(inputs);
                let part = crate::cli::progress::part_of(parts);
                p.set_message(match part {
                    Some(part) => format!("replaying {label}, {part}"),
                    None => format!("replaying {label}"),
                });
            });
        }
    }

    fn evaluation(&self, count: usize, best: f64) {
        self.with(|p| {
            p.set_position(count as u64);
            p.set_message(format!("best objective {best:.6} (µL/s)²"));
        });
    }

    fn run_done(&self) {
        self.with(Progress::inc);
    }
}

fn fit(a: &FitArgs, files: Vec<PathBuf>, params: Vec<FitParam>, threads: usize) -> Result<u8> {
    let config = match &a.config {
        Some(p) => Some((
            p.clone(),
            std::fs::read_to_string(p).with_context(|| format!("--config {}", p.display()))?,
        )),
        None => None,
    };
    let opts = FitOptions {
        params,
        q_av_weight: a.q_av_weight,
        max_evaluations: a.max_evaluations,
        method: a.method.into(),
        each: a.each,
        config,
        q_av_stderr_ul_s: a.q_av_stderr_ul_s,
        first_fraction: a.first_fraction,
        threads,
        ..FitOptions::default()
    };
    let mode = Mode::detect(a.quiet);
    let n_runs = pumpbench_record::inputs::group_runs(&files).len() as u64;
    let shown = Shown {
        progress: std::sync::Mutex::new(Some(if a.each {
            Progress::start(mode, "fit --each", Some(n_runs), "recordings")
        } else {
            Progress::start(mode, "fit: replaying", None, "inputs")
        })),
        mode,
        each: a.each.then_some(n_runs),
        max_evaluations: a.max_evaluations as u64,
    };
    let outcome = fit_recordings(&files, &opts, &shown);
    shown.finish();
    match outcome? {
        Outcome::Each { reports, rows } => print_each(a, &reports, &rows),
        Outcome::Joint {
            report,
            files,
            nominal,
        } => {
            if let Some(out) = &a.output {
                let pump = fitted_pump(&nominal, &report);
                let mut header = vec![format!(
                    "pumpbench {} fit of {}",
                    env!("CARGO_PKG_VERSION"),
                    files
                        .iter()
                        .map(|f| f.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )];
                for p in &report.params {
                    header.push(format!(
                        "{} = {} (95 % interval {})",
                        p.name,
                        p.fitted,
                        p.ci95
                            .map_or("unknown".to_string(), |[l, h]| format!("[{l}, {h}]"))
                    ));
                }
                write_text(out, &pump_toml(&pump, &header), a.overwrite)?;
            }
            if a.json {
                outln!("{}", serde_json::to_string(&report)?);
            } else {
                print_report(&report)?;
            }
            Ok(0)
        }
    }
}

/// Prints (and writes, with --table) the --each table; 3 when a run could not be fitted.
fn print_each(a: &FitArgs, reports: &[FitReport], rows: &[Row]) -> Result<u8> {
    let failed = rows.iter().filter(|r| matches!(r, Row::Failed(..))).count();
    if let Some(t) = &a.table {
        write_text(t, &table_csv(reports, rows), a.overwrite)?;
        write_text(
            &t.with_extension("md"),
            &table_markdown(reports, rows),
            a.overwrite,
        )?;
    }
    if a.json {
        let mut arr: Vec<serde_json::Value> = Vec::with_capacity(rows.len());
        for row in rows {
            arr.push(match row {
                Row::Fitted(i) => serde_json::to_value(&reports[*i])?,
                Row::Failed(file, why) => serde_json::json!({"file": file, "error": why}),
            });
        }
        outln!("{}", serde_json::Value::Array(arr));
    } else {
        out!("{}", table_markdown(reports, rows));
        for r in reports {
            for w in &r.warnings {
                outln!("warning: {}: {w}", r.recordings[0].file);
            }
        }
    }
    if failed > 0 {
        eprintln!(
            "error: {failed} of {} recordings could not be fitted (see the table)",
            rows.len()
        );
        return Ok(3);
    }
    Ok(0)
}

fn print_report(r: &FitReport) -> Result<()> {
    let f = |x: Option<f64>| x.map_or("—".to_string(), |v| format!("{v:.4}"));
    outln!(
        "{:<28} {:>12} {:>12} {:>10} {:>12} {:>25} {:>12}",
        "parameter",
        "nominal",
        "fitted",
        "stderr",
        "stderr_total",
        "95 % interval",
        "truth"
    );
    let se = |s: Option<f64>| s.map_or("—".to_string(), |s| Sig(s).to_string());
    for p in &r.params {
        outln!(
            "{:<28} {:>12.5} {:>12.5} {:>10} {:>12} {:>25} {:>12}",
            p.name,
            p.nominal,
            p.fitted,
            se(p.stderr),
            se(p.stderr_total),
            p.ci95
                .map_or("—".to_string(), |[l, h]| format!("[{l:.4}, {h:.4}]")),
            p.truth.map_or("—".to_string(), |t| format!("{t:.5}"))
        );
    }
    outln!(
        "  stderr: statistical (averages away with more cycles); stderr_total adds the Q_av calibration's error and the model-data discrepancy; the interval is from the total"
    );
    if r.params.len() > 1 {
        outln!("correlation:");
        for (p, row) in r.params.iter().zip(&r.correlation) {
            let cells: Vec<String> = row.iter().map(|v| format!("{v:>7.3}")).collect();
            outln!("  {:<28} {}", p.name, cells.join(" "));
        }
    }
    outln!(
        "RMS(Q − model)   {:.5} → {:.5} µL/s",
        r.rms_nominal_ul_s,
        r.rms_fitted_ul_s
    );
    if r.recordings.len() == 1 {
        outln!(
            "Q_av model       {} → {} µL/s ({} {} ± {} µL/s)",
            f(r.q_av_model_nominal_ul_s),
            f(r.q_av_model_fitted_ul_s),
            r.recordings[0]
                .q_av_source
                .as_deref()
                .unwrap_or("calibration"),
            f(r.q_av_balance_ul_s),
            f(r.q_av_balance_stderr_ul_s)
        );
    } else {
        for rec in &r.recordings {
            outln!(
                "  {}: {} cycles, RMS {} → {} µL/s (noise floor {}), Q_av model {} ({} {} ± {}) µL/s",
                rec.file,
                rec.cycles,
                f(rec.rms_nominal_ul_s),
                f(rec.rms_fitted_ul_s),
                f(rec.goodness.noise_floor_ul_s),
                f(rec.q_av_model_fitted_ul_s),
                rec.q_av_source.as_deref().unwrap_or("calibration"),
                f(rec.q_av_balance_ul_s),
                f(rec.q_av_balance_stderr_ul_s)
            );
        }
    }
    outln!(
        "{} evaluations ({} replays, {}), {}; {} whole cycles; uncertainties: {}",
        r.evaluations,
        r.replays,
        r.method,
        if r.converged {
            "converged"
        } else {
            "stopped at --max-evaluations (not converged)"
        },
        r.cycles,
        r.uncertainty_method
    );
    let g = &r.goodness;
    outln!(
        "goodness         RMS {} µL/s against a noise floor of {} µL/s ({} the same in every cycle); Q_av model − {} {} µL/s (allowed ±{}): {}",
        f(g.rms_fitted_ul_s),
        f(g.noise_floor_ul_s),
        f(g.systematic_ul_s),
        g.q_av_source.as_deref().unwrap_or("calibration"),
        f(g.q_av_difference_ul_s),
        f(g.q_av_difference_allowed_ul_s),
        if r.adequate {
            "adequate"
        } else {
            "NOT adequate"
        }
    );
    for w in &r.warnings {
        outln!("warning: {w}");
    }
    Ok(())
}

/// A value printed with 4 significant digits in `{:.3}` (so a small standard error is
/// never `0.000`).
struct Sig(f64);

impl std::fmt::Display for Sig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.0;
        if v == 0.0 || !v.is_finite() {
            return write!(f, "{v}");
        }
        let digits = (3 - v.abs().log10().floor() as i32).max(0) as usize;
        write!(f, "{v:.digits$}")
    }
}

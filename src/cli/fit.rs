//! `pumpbench fit FILE.mcap [FILE2.mcap …]`: fits model parameters (E, η, the hydraulic
//! resistances, the throttle area) to recordings' measured Q(t), with standard errors and
//! 95 % intervals; several recordings are fitted jointly, or each on its own (`--each`).

use crate::cli::progress::{Mode, Progress};
use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_analysis::fit::{
    config::{pump_from_toml, pump_toml},
    default_threads, fit_joint, fitted_pump, Dataset, FitParam, FitReport, Method,
};
use pumpbench_model::pump::Pump;
use pumpbench_record::output::write_text;
use std::path::{Path, PathBuf};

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
#[allow(
    clippy::too_many_lines,
    reason = "longer than the workspace's limit; to be split"
)]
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

/// A loaded run as the fit's datasets: itself, or (an experiment plan's recording) one
/// per segment, fitted jointly. `files` already ends with the run's name.
fn push_datasets(
    files: &mut Vec<PathBuf>,
    loaded: &mut Vec<(pumpbench_record::inputs::CoreInputs, Option<Pump>)>,
    run0: &Path,
    data: pumpbench_record::inputs::CoreInputs,
    truth: Option<Pump>,
) -> Result<()> {
    let segments = pumpbench_analysis::plan::split_segments(&data.cfg, &data.inputs)
        .with_context(|| format!("reading the plan's segments of {}", run0.display()))?;
    if segments.is_empty() {
        loaded.push((data, truth));
        return Ok(());
    }
    files.pop();
    for seg in segments {
        files.push(PathBuf::from(format!(
            "{} segment {}",
            run0.display(),
            seg.index
        )));
        let part = pumpbench_record::inputs::CoreInputs {
            run_config: data.run_config.clone(),
            cfg: seg.cfg,
            inputs: seg.inputs,
            recorded: Default::default(),
            crc_errors: data.crc_errors,
            link_dropped: data.link_dropped,
            start_unix_ns: data.start_unix_ns,
            warning: None,
            damage: None,
        };
        loaded.push((part, truth.clone()));
    }
    Ok(())
}

fn fit(a: &FitArgs, files: Vec<PathBuf>, params: Vec<FitParam>, threads: usize) -> Result<u8> {
    let config_text = match &a.config {
        Some(p) => {
            Some(std::fs::read_to_string(p).with_context(|| format!("--config {}", p.display()))?)
        }
        None => None,
    };
    // The parts of a split recording are one run (one dataset, named after part 0).
    let runs = pumpbench_record::inputs::group_runs(&files);
    let mut files: Vec<PathBuf> = Vec::with_capacity(runs.len());
    let mut loaded = Vec::with_capacity(runs.len());
    // With --each a recording that cannot be read is a row of the table, not the end.
    let mut load_failures: Vec<(String, String)> = Vec::new();
    for run in &runs {
        let mut data = match pumpbench_record::inputs::load_inputs_set(run) {
            Ok(d) => d,
            Err(e) if a.each => {
                load_failures.push((run[0].display().to_string(), format!("{e:#}")));
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        files.push(run[0].clone());
        if let Some(w) = &data.warning {
            eprintln!("warning: {w}");
        }
        if a.first_fraction < 1.0 {
            let keep = (data.inputs.len() as f64 * a.first_fraction).ceil() as usize;
            data.inputs.truncate(keep);
        }
        if let Some(text) = &config_text {
            data.cfg.pump = pump_from_toml(text, &data.cfg.pump).with_context(|| {
                format!(
                    "--config {}",
                    a.config.as_deref().unwrap_or(Path::new("")).display()
                )
            })?;
        }
        let truth: Option<Pump> = data
            .run_config
            .get("pump_truth")
            .and_then(|t| serde_json::from_str(t).ok());
        push_datasets(&mut files, &mut loaded, &run[0], data, truth)?;
    }
    let datasets: Vec<Dataset<'_>> = files
        .iter()
        .zip(&loaded)
        .map(|(f, (d, t))| Dataset {
            label: f.display().to_string(),
            cfg: &d.cfg,
            inputs: &d.inputs,
            truth: t.clone(),
            q_av_stderr_ul_s: a.q_av_stderr_ul_s.or_else(|| {
                d.run_config
                    .get("q_av_stderr_ul_s")
                    .and_then(|v| v.parse().ok())
            }),
            imported: d.run_config.contains_key("imported_from"),
        })
        .collect();
    let settings = pumpbench_analysis::fit::Settings::new(a.method.into(), a.max_evaluations);
    let mode = Mode::detect(a.quiet);
    if a.each {
        let n = datasets.len();
        let per = (threads / n.max(1)).max(1);
        let progress = Progress::start(mode, "fit --each", Some(n as u64), "recordings");
        let results = pumpbench_analysis::fit::parallel_map(n, threads.min(n), |i| {
            let r = pumpbench_analysis::fit::fit_joint(
                std::slice::from_ref(&datasets[i]),
                &params,
                a.q_av_weight,
                &settings,
                per,
                |_, _| {},
            );
            progress.inc();
            r
        });
        progress.finish();
        let mut reports = Vec::with_capacity(n);
        let mut rows = Vec::with_capacity(n);
        let mut failed = 0usize;
        for (r, d) in results.into_iter().zip(&datasets) {
            match r {
                Ok(rep) => {
                    rows.push(Row::Fitted(reports.len()));
                    reports.push(rep);
                }
                Err(e) => {
                    failed += 1;
                    rows.push(Row::Failed(d.label.clone(), format!("{e:#}")));
                }
            }
        }
        // Files that could not be loaded at all are failures of the table too.
        for (file, why) in &load_failures {
            failed += 1;
            rows.push(Row::Failed(file.clone(), why.clone()));
        }
        if let Some(t) = &a.table {
            let csv = table_csv(&reports, &rows);
            write_text(t, &csv, a.overwrite)?;
            write_text(
                &t.with_extension("md"),
                &table_markdown(&reports, &rows),
                a.overwrite,
            )?;
        }
        if a.json {
            let mut arr: Vec<serde_json::Value> = Vec::with_capacity(rows.len());
            for row in &rows {
                arr.push(match row {
                    Row::Fitted(i) => serde_json::to_value(&reports[*i])?,
                    Row::Failed(file, why) => serde_json::json!({"file": file, "error": why}),
                });
            }
            outln!("{}", serde_json::Value::Array(arr));
        } else {
            out!("{}", table_markdown(&reports, &rows));
            for r in &reports {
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
        return Ok(0);
    }
    let progress = Progress::start(
        mode,
        "fit",
        Some(a.max_evaluations as u64),
        "evaluations at most",
    );
    let report = fit_joint(
        &datasets,
        &params,
        a.q_av_weight,
        &settings,
        threads,
        |n, best| {
            progress.set_position(n as u64);
            progress.set_message(format!("best objective {best:.6} (µL/s)²"));
        },
    )
    .with_context(|| {
        format!(
            "fitting {}",
            files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        )
    })?;
    progress.finish();
    if let Some(out) = &a.output {
        let pump = fitted_pump(&datasets[0].cfg.pump, &report);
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

fn opt(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x}"))
}

/// One row of the `--each` table: a fitted recording (its index in the reports) or one
/// that could not be fitted, with the reason.
#[derive(Debug, Clone)]
pub enum Row {
    /// Fitted: the index of its report.
    Fitted(usize),
    /// Not fitted: the file and why.
    Failed(String, String),
}

fn csv_cell(v: &str) -> String {
    if v.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", v.replace('"', "\"\""))
    } else {
        v.to_string()
    }
}

/// The per-recording table as CSV: file, p0, f, cycles, then per parameter its fitted
/// value, standard error and interval, then the RMS and Q_av columns, `identifiable`, then
/// per parameter its total standard error, and `adequate`, the noise floor, the systematic
/// part, the Q_av's source and, for a recording that could not be fitted, the error.
pub fn table_csv(reports: &[FitReport], rows: &[Row]) -> String {
    let mut s = String::from("file,p0_kpa,freq_hz,cycles");
    let names: Vec<&str> = reports
        .first()
        .map(|r| r.params.iter().map(|p| p.name).collect())
        .unwrap_or_default();
    for n in &names {
        s += &format!(",{n},{n}_stderr,{n}_ci95_low,{n}_ci95_high,{n}_truth");
    }
    s += ",rms_nominal_ul_s,rms_fitted_ul_s,q_av_balance_ul_s,q_av_balance_stderr_ul_s,q_av_model_fitted_ul_s,identifiable";
    for n in &names {
        s += &format!(",{n}_stderr_total");
    }
    s += ",adequate,noise_floor_ul_s,systematic_ul_s,q_av_source,error\n";
    for row in rows {
        let r = match row {
            Row::Fitted(i) => &reports[*i],
            Row::Failed(file, why) => {
                s += &csv_cell(file);
                s += &",".repeat(3 + 5 * names.len() + 6 + names.len() + 5);
                s += &csv_cell(why);
                s += "\n";
                continue;
            }
        };
        let Some(rec) = r.recordings.first() else {
            continue;
        };
        s += &format!(
            "{},{},{},{}",
            csv_cell(&rec.file),
            rec.p0_kpa,
            rec.freq_hz,
            rec.cycles
        );
        for p in &r.params {
            s += &format!(
                ",{},{},{},{},{}",
                p.fitted,
                opt(p.stderr),
                opt(p.ci95.map(|c| c[0])),
                opt(p.ci95.map(|c| c[1])),
                opt(p.truth)
            );
        }
        s += &format!(
            ",{},{},{},{},{},{}",
            opt(rec.rms_nominal_ul_s),
            opt(rec.rms_fitted_ul_s),
            opt(rec.q_av_balance_ul_s),
            opt(rec.q_av_balance_stderr_ul_s),
            opt(rec.q_av_model_fitted_ul_s),
            r.identifiable
        );
        for p in &r.params {
            s += &format!(",{}", opt(p.stderr_total));
        }
        s += &format!(
            ",{},{},{},{},\n",
            rec.goodness.adequate,
            opt(rec.goodness.noise_floor_ul_s),
            opt(rec.goodness.systematic_ul_s),
            rec.q_av_source.as_deref().unwrap_or("")
        );
    }
    s
}

/// The per-recording table as Markdown.
pub fn table_markdown(reports: &[FitReport], rows: &[Row]) -> String {
    let mut s = String::from("| recording | p0 (kPa) | f (Hz) | cycles |");
    let mut rule = String::from("|---|---:|---:|---:|");
    let np = reports.first().map_or(0, |r| r.params.len());
    if let Some(r) = reports.first() {
        for p in &r.params {
            s += &format!(" {} (95 % interval) |", p.name);
            rule += "---|";
        }
    }
    s += " RMS fitted (µL/s) | noise floor (µL/s) | identifiable | adequate |\n";
    rule += "---:|---:|---|---|\n";
    s += &rule;
    let short = |f: &str| {
        Path::new(f)
            .file_name()
            .map_or(f.to_string(), |n| n.to_string_lossy().into_owned())
    };
    for row in rows {
        let r = match row {
            Row::Fitted(i) => &reports[*i],
            Row::Failed(file, why) => {
                let why = why.replace('|', "\\|").replace('\n', " ");
                s += &format!("| {} | — | — | — |", short(file));
                s += &" — |".repeat(np);
                s += &format!(" — | — | failed: {why} | — |\n");
                continue;
            }
        };
        let Some(rec) = r.recordings.first() else {
            continue;
        };
        s += &format!(
            "| {} | {:.1} | {:.2} | {} |",
            short(&rec.file),
            rec.p0_kpa,
            rec.freq_hz,
            rec.cycles
        );
        for p in &r.params {
            s += &match p.ci95 {
                Some([l, h]) => format!(" {:.4} [{l:.4}, {h:.4}] |", p.fitted),
                None => format!(" {:.4} [—] |", p.fitted),
            };
        }
        s += &format!(
            " {} | {} | {} | {} |\n",
            rec.rms_fitted_ul_s
                .map_or("—".into(), |v| format!("{v:.4}")),
            rec.goodness
                .noise_floor_ul_s
                .map_or("—".into(), |v| format!("{v:.4}")),
            if r.identifiable { "yes" } else { "no" },
            if rec.goodness.adequate { "yes" } else { "no" }
        );
    }
    s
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

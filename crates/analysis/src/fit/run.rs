//! The fit of recordings on disk, as `pumpbench fit` runs it: each run (one file, or the
//! parts of a split recording) is read as a stream and replayed once through the host core
//! into a bounded model trace ([`series::prepare_stream`], [`TraceBounds`]), then fitted
//! jointly or each on its own ([`FitOptions`], [`fit_recordings`]). Nothing but the traces
//! is held, so memory does not grow with the recordings' length: a recording longer than
//! the bounds is compared at an even share of its samples (see [`TraceBounds`]).

use super::{
    config::{pump_from_toml, PumpFileError},
    default_threads, fit_prepared, parallel_map,
    series::{self, Prepared, Thinning},
    Dataset, FitError, FitParam, FitReport, Method, Settings,
};
use pumpbench_host_core::{core::CoreConfig, trace::TraceBounds};
use pumpbench_model::pump::Pump;
use pumpbench_record::inputs::{group_runs, InputStream, LoadError};
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

/// What a fit of recordings does: the flags of `pumpbench fit`, with their defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    /// The parameters to fit.
    pub params: Vec<FitParam>,
    /// Weight w of the Q_av mismatch in the objective.
    pub q_av_weight: f64,
    /// Most objective evaluations.
    pub max_evaluations: usize,
    /// The solver.
    pub method: Method,
    /// Fit every run on its own (in parallel) instead of jointly.
    pub each: bool,
    /// Start from (and report as nominal) the pump in this TOML text instead of each
    /// recording's live model: the file's name (for messages) and its text.
    pub config: Option<(PathBuf, String)>,
    /// Standard error of a given Q_av, µL/s (default: the value stored by `import`).
    pub q_av_stderr_ul_s: Option<f64>,
    /// Fit only this first fraction of each run's inputs (in file order), (0, 1].
    pub first_fraction: f64,
    /// Threads for the replays.
    pub threads: usize,
    /// What each run's trace keeps at most.
    pub bounds: TraceBounds,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            params: vec![FitParam::YoungsModulus, FitParam::Viscosity],
            q_av_weight: 10.0,
            max_evaluations: 300,
            method: Method::LevenbergMarquardt,
            each: false,
            config: None,
            q_av_stderr_ul_s: None,
            first_fraction: 1.0,
            threads: default_threads(),
            bounds: TraceBounds::default(),
        }
    }
}

/// Why a fit of recordings stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunError {
    /// A recording could not be read.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The `config` pump could not be read.
    #[error("--config {path}")]
    Config {
        /// The file.
        path: String,
        /// Why.
        #[source]
        source: PumpFileError,
    },
    /// An experiment plan's recording could not be split into its segments, or a
    /// segment not replayed.
    #[error("reading the plan's segments of {file}")]
    Plan {
        /// The recording (or the segment).
        file: String,
        /// Why.
        #[source]
        source: pumpbench_host_core::core::CoreError,
    },
    /// The fit failed.
    #[error("fitting {files}")]
    Fit {
        /// The recordings, comma-separated.
        files: String,
        /// Why.
        #[source]
        source: FitError,
    },
}

/// What a fit reports as it goes (called from the fit's threads).
pub trait Observer: Sync {
    /// A warning about a recording (damage, a part missing), without the `warning: `.
    fn warning(&self, _text: &str) {}
    /// A run was read and replayed: its label and how much of it the trace keeps.
    fn prepared(&self, _label: &str, _thinning: &Thinning) {}
    /// Inputs fed so far in the replay of the run `label`, and its parts read to their end
    /// of its parts (a split set's; (0, 1) for one file).
    fn reading(&self, _label: &str, _inputs: u64, _parts: (usize, usize)) {}
    /// A joint fit's evaluation count and best objective so far, (µL/s)².
    fn evaluation(&self, _count: usize, _best: f64) {}
    /// With `each`: one more run fitted (or failed).
    fn run_done(&self) {}
}

/// An observer that ignores everything.
#[derive(Debug, Clone, Copy, Default)]
pub struct Quiet;

impl Observer for Quiet {}

/// One row of the `each` table: a fitted run (its index in the reports) or one that could
/// not be fitted, with the reason.
#[derive(Debug, Clone)]
pub enum Row {
    /// Fitted: the index of its report.
    Fitted(usize),
    /// Not fitted: the file and why.
    Failed(String, String),
}

/// The outcome of [`fit_recordings`].
#[derive(Debug, Clone)]
pub enum Outcome {
    /// One joint fit.
    Joint {
        /// The report.
        report: Box<FitReport>,
        /// The runs fitted (each named by its first file).
        files: Vec<PathBuf>,
        /// The first run's nominal pump (with `config`, that pump).
        nominal: Pump,
    },
    /// Every run on its own.
    Each {
        /// The reports of the runs fitted.
        reports: Vec<FitReport>,
        /// The table's rows, fitted ones in the order given, then the runs that could not
        /// be read.
        rows: Vec<Row>,
    },
}

/// One run opened: what a [`Dataset`] needs (its stream is opened again where it is
/// replayed: a stream stays on its thread).
struct Opened {
    label: String,
    paths: Vec<PathBuf>,
    cfg: CoreConfig,
    run_config: BTreeMap<String, String>,
    /// An experiment plan's segment: its inputs, in memory (a plan's recording is read
    /// whole to be split, [`crate::plan::split_segments`]); None: replayed from `paths`.
    segment_inputs: Option<Vec<pumpbench_record::inputs::CoreInput>>,
}

/// Fits `opts.params` to the runs in `files` (the parts of a split recording are one run,
/// named after part 0): jointly, or each on its own with `opts.each`.
pub fn fit_recordings(
    files: &[PathBuf],
    opts: &FitOptions,
    observer: &dyn Observer,
) -> Result<Outcome, RunError> {
    let runs = group_runs(files);
    let mut opened = Vec::with_capacity(runs.len());
    // With `each` a run that cannot be read is a row of the table, not the end.
    let mut load_failures: Vec<(String, String)> = Vec::new();
    for run in &runs {
        let stream = match InputStream::open(run) {
            Ok(s) => s,
            Err(e) if opts.each => {
                load_failures.push((run[0].display().to_string(), e.to_string()));
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let mut cfg = stream.cfg.clone();
        if let Some((path, text)) = &opts.config {
            cfg.pump = pump_from_toml(text, &cfg.pump).map_err(|source| RunError::Config {
                path: path.display().to_string(),
                source,
            })?;
        }
        let run_config = stream.run_config.clone();
        if cfg.segments.is_empty() {
            opened.push(Opened {
                label: run[0].display().to_string(),
                paths: run.clone(),
                cfg,
                run_config,
                segment_inputs: None,
            });
            continue;
        }
        // An experiment plan's recording: one dataset per segment, fitted jointly.
        let mut stream = stream;
        let inputs = stream.inputs().collect::<Result<Vec<_>, _>>()?;
        let segments =
            crate::plan::split_segments(&cfg, &inputs).map_err(|source| RunError::Plan {
                file: run[0].display().to_string(),
                source,
            })?;
        for seg in segments {
            opened.push(Opened {
                label: format!("{} segment {}", run[0].display(), seg.index),
                paths: run.clone(),
                cfg: seg.cfg,
                run_config: run_config.clone(),
                segment_inputs: Some(seg.inputs),
            });
        }
    }
    let settings = Settings::new(opts.method, opts.max_evaluations);
    let threads = opts.threads.max(1);
    if opts.each {
        return Ok(fit_each(opened, load_failures, opts, &settings, observer));
    }
    // One name per dataset: the run's, or (a plan) each segment's.
    let files: Vec<PathBuf> = opened.iter().map(|o| PathBuf::from(&o.label)).collect();
    let joined = || {
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let n = opened.len();
    let traces = parallel_map(n, threads, |i| prepare(&opened[i], opts, observer))
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?;
    let held = opened;
    let truths: Vec<Option<Pump>> = held.iter().map(truth_of).collect();
    let datasets: Vec<Dataset<'_>> = held
        .iter()
        .zip(&truths)
        .map(|(o, t)| dataset(o, t.clone(), opts))
        .collect();
    let report = fit_prepared(
        &datasets,
        &traces,
        &opts.params,
        opts.q_av_weight,
        &settings,
        threads,
        |count, best| observer.evaluation(count, best),
    )
    .map_err(|source| RunError::Fit {
        files: joined(),
        source,
    })?;
    let nominal = held
        .first()
        .map(|o| o.cfg.pump.clone())
        .ok_or(RunError::Fit {
            files: joined(),
            source: FitError::NoRecordings,
        })?;
    Ok(Outcome::Joint {
        report: Box::new(report),
        files,
        nominal,
    })
}

fn fit_each(
    opened: Vec<Opened>,
    load_failures: Vec<(String, String)>,
    opts: &FitOptions,
    settings: &Settings,
    observer: &dyn Observer,
) -> Outcome {
    let n = opened.len();
    let threads = opts.threads.max(1);
    let per = (threads / n.max(1)).max(1);
    let results = parallel_map(n, threads.min(n), |i| {
        let o = &opened[i];
        let r = prepare(o, opts, observer).and_then(|p| {
            let d = dataset(o, truth_of(o), opts);
            fit_prepared(
                std::slice::from_ref(&d),
                std::slice::from_ref(&p),
                &opts.params,
                opts.q_av_weight,
                settings,
                per,
                |_, _| {},
            )
            .map_err(|source| RunError::Fit {
                files: o.label.clone(),
                source,
            })
        });
        observer.run_done();
        r
    });
    let labels: Vec<String> = opened.iter().map(|o| o.label.clone()).collect();
    let mut reports = Vec::with_capacity(n);
    let mut rows = Vec::with_capacity(n + load_failures.len());
    for (r, label) in results.into_iter().zip(&labels) {
        match r {
            Ok(rep) => {
                rows.push(Row::Fitted(reports.len()));
                reports.push(rep);
            }
            // The fit's own error, as the table has always shown it (without the
            // "fitting FILE" the joint fit's error starts with).
            Err(RunError::Fit { source, .. }) => {
                rows.push(Row::Failed(label.clone(), source.to_string()));
            }
            Err(e) => rows.push(Row::Failed(label.clone(), e.to_string())),
        }
    }
    // Runs that could not be opened at all are failures of the table too.
    for (file, why) in load_failures {
        rows.push(Row::Failed(file, why));
    }
    Outcome::Each { reports, rows }
}

/// Replays one run from its stream into a bounded trace (a counting pass first when only a
/// fraction is fitted).
fn prepare(o: &Opened, opts: &FitOptions, observer: &dyn Observer) -> Result<Prepared, RunError> {
    if let Some(inputs) = &o.segment_inputs {
        let n = ((inputs.len() as f64) * opts.first_fraction.min(1.0)).ceil() as usize;
        let p = series::prepare_bounded(&o.cfg, &inputs[..n.min(inputs.len())], opts.bounds)
            .map_err(|source| RunError::Plan {
                file: o.label.clone(),
                source,
            })?;
        observer.prepared(&o.label, &p.thinning());
        return Ok(p);
    }
    let limit = if opts.first_fraction < 1.0 {
        // The inputs in all, counted on a stream of their own.
        let mut count = InputStream::open(&o.paths)?;
        let mut n = 0u64;
        for i in count.inputs() {
            i?;
            n += 1;
        }
        Some((n as f64 * opts.first_fraction).ceil() as u64)
    } else {
        None
    };
    let mut stream = InputStream::open(&o.paths)?;
    let p = series::prepare_stream(&mut stream, &o.cfg, limit, opts.bounds, |n, parts| {
        observer.reading(&o.label, n, parts);
    })?;
    if let (Some(w), _) = stream.finish() {
        observer.warning(&w);
    }
    observer.prepared(&o.label, &p.thinning());
    Ok(p)
}

fn truth_of(o: &Opened) -> Option<Pump> {
    o.run_config
        .get("pump_truth")
        .and_then(|t| serde_json::from_str(t).ok())
}

fn dataset<'a>(o: &'a Opened, truth: Option<Pump>, opts: &FitOptions) -> Dataset<'a> {
    Dataset {
        label: o.label.clone(),
        cfg: &o.cfg,
        inputs: &[],
        truth,
        q_av_stderr_ul_s: opts.q_av_stderr_ul_s.or_else(|| {
            o.run_config
                .get("q_av_stderr_ul_s")
                .and_then(|v| v.parse().ok())
        }),
        imported: o.run_config.contains_key("imported_from"),
    }
}

fn opt(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x}"))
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

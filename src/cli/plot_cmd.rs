//! `pumpbench plot FILE.mcap --output F.png`: the measured cycle against the model's (mean
//! ± SD of the steady cycles, the steps marked), the line pressures and the residual;
//! `pumpbench plot --qav A.mcap B.mcap … --output F.svg`: Q_av against f and p0 from several
//! recordings against the model's curves;
//! `pumpbench plot --trend FILES… --output F.png`: Q_av per cycle, measured and modelled,
//! against run time, the residual and the balance's rolling slope (one run: a file, the
//! parts of a split recording or their folder).

use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_analysis::{
    figures::{draw_cycle, draw_qav, QavCurve, QavPoint},
    fit::config::pump_from_toml,
};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, Pump},
    sim::{simulate, SimSettings},
};
use std::path::{Path, PathBuf};

/// Arguments of `pumpbench plot`.
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// Recordings (one without --qav; folders are expanded to their *.mcap; with --trend
    /// one run: a file or the parts of a split recording).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Draw Q_av against f and against p0 from the recordings instead of the cycle.
    #[arg(long, conflicts_with = "trend")]
    pub qav: bool,
    /// Draw Q_av per cycle (`/cycle/qav`: measured and modelled) against run time, the
    /// residual, and the balance's rolling slope, of one run (a file, or the parts of a
    /// split recording, or their folder).
    #[arg(long, conflicts_with = "fit")]
    pub trend: bool,
    /// With --trend: the trailing window of the balance's rolling slope, s ([1, 86400]).
    #[arg(long, value_name = "S", default_value_t = pumpbench_analysis::trend::DEFAULT_WINDOW_S, requires = "trend")]
    pub window_s: f64,
    /// The image: `.png` or `.svg`.
    #[arg(long)]
    pub output: PathBuf,
    /// A fitted pump (TOML, e.g. from `fit --output`): drawn beside the nominal model (with
    /// --qav: the model curves of the recordings of the pump it names).
    #[arg(long)]
    pub fit: Option<PathBuf>,
    /// Title (default: the recording and its p0 and f).
    #[arg(long)]
    pub title: Option<String>,
    /// Replace an existing image.
    #[arg(long)]
    pub overwrite: bool,
}

/// The flags and paths, before anything is read: the recordings.
fn check(a: &PlotArgs) -> Result<Vec<PathBuf>> {
    let mut inputs: Vec<(&str, &std::path::Path)> =
        a.files.iter().map(|f| ("FILES", f.as_path())).collect();
    if let Some(f) = &a.fit {
        inputs.push(("--fit", f.as_path()));
    }
    crate::cli::paths::refuse_clashes(&inputs, &[("--output", Some(a.output.as_path()))])?;
    if a.output.exists() && !a.overwrite {
        bail!(
            "--output {} already exists (give --overwrite to replace it)",
            a.output.display()
        );
    }
    if a.trend && !(a.window_s.is_finite() && (1.0..=86_400.0).contains(&a.window_s)) {
        bail!(
            "--window-s {} is out of range; allowed [1, 86400] s",
            a.window_s
        );
    }
    let files = crate::cli::fit::expand_recordings(&a.files)?;
    // The cycle plot draws one run: a file or the parts of one split recording (a missing
    // or foreign part is refused by name when the set is opened).
    let runs = pumpbench_record::inputs::group_runs(&files);
    if !a.qav && !a.trend && runs.len() != 1 {
        bail!(
            "plot draws the cycle of one run ({} given: {}); --qav draws several",
            runs.len(),
            runs.iter()
                .map(|r| r[0].display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(files)
}

/// The Q_av points of one recording, with the configuration of each: a plan's recording
/// gives one per segment (its balance's Q_av over its steady part ± its standard error), a
/// single run one.
fn qav_points_of(
    f: &Path,
    cfg: &pumpbench_host_core::core::CoreConfig,
    s: &pumpbench_host_core::core::Summary,
) -> Vec<(pumpbench_host_core::core::CoreConfig, f64, f64)> {
    let mut found = Vec::new();
    if s.segments.is_empty() {
        match s.q_av_balance_ul_s {
            Some(q) => found.push((cfg.clone(), q, s.q_av_balance_stderr_ul_s.unwrap_or(0.0))),
            None => eprintln!(
                "warning: {}: no Q_av (no balance readings); left out",
                f.display()
            ),
        }
    }
    for r in &s.segments {
        // A setpoint's trim segments after the first are not in the recorded configuration:
        // the same table at the p0 and f of its row.
        let seg = cfg
            .segments
            .get(r.index as usize)
            .or(cfg.segments.last())
            .filter(|_| r.status != pumpbench_host_core::topics::SegmentStatus::NotStarted);
        let (Some(q), Some(seg)) = (r.q_av_balance_ul_s, seg) else {
            eprintln!(
                "warning: {}: plan segment {} has no Q_av; left out",
                f.display(),
                r.index
            );
            continue;
        };
        let mut c = cfg.clone();
        c.drive = seg.drive.clone();
        c.drive.p0_pa = r.p0_kpa * 1e3;
        c.drive.freq_hz = r.f_hz;
        c.segments.clear();
        found.push((c, q, r.q_av_balance_stderr_ul_s.unwrap_or(0.0)));
    }
    found
}

/// Runs `pumpbench plot`.
pub fn run(a: PlotArgs) -> Result<u8> {
    let files = crate::cli::usage::usage(check(&a))?;
    if a.trend {
        return trend(&a, &files);
    }
    let fit_text = match &a.fit {
        Some(p) => {
            Some(std::fs::read_to_string(p).with_context(|| format!("--fit {}", p.display()))?)
        }
        None => None,
    };
    let fitted = |nominal: &Pump| -> Result<Option<Pump>> {
        fit_text
            .as_deref()
            .map(|t| pump_from_toml(t, nominal))
            .transpose()
            .with_context(|| {
                format!(
                    "--fit {}",
                    a.fit
                        .as_ref()
                        .map_or(String::new(), |p| p.display().to_string())
                )
            })
    };
    if !a.qav {
        let runs = pumpbench_record::inputs::group_runs(&files);
        let [run] = runs.as_slice() else {
            bail!(
                "plot draws the cycle of one run ({} given: {}); --qav draws several",
                runs.len(),
                runs.iter()
                    .map(|r| r[0].display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        };
        let mut data = pumpbench_record::inputs::InputStream::open(run)?;
        let fp = fitted(&data.cfg.pump)?;
        let cfg = data.cfg.clone();
        let folded =
            pumpbench_analysis::figures::fold_cycle_stream(&cfg, &mut data.inputs(), fp.as_ref())
                .with_context(|| format!("folding {}", files[0].display()))?;
        if let (Some(w), _) = data.finish() {
            eprintln!("warning: {w}; the plot shows only what was intact");
        }
        let title = a.title.clone().unwrap_or_else(|| {
            format!(
                "{}: pump {}, p0 = {} kPa, f = {} Hz, one cycle T = {:.3} s",
                files[0]
                    .file_name()
                    .map_or(String::new(), |n| n.to_string_lossy().into_owned()),
                data.cfg.pump.name,
                data.cfg.drive.p0_pa * 1e-3,
                data.cfg.drive.freq_hz,
                folded.period_s
            )
        });
        draw_cycle(&a.output, &title, &folded, a.overwrite)?;
        eprintln!("{} cycles folded → {}", folded.cycles, a.output.display());
        return Ok(0);
    }
    let mut points = Vec::new();
    let mut groups_f: Vec<(String, f64, Pump, pumpbench_host_core::core::CoreConfig)> = Vec::new();
    let mut groups_p: Vec<(String, f64, Pump, pumpbench_host_core::core::CoreConfig)> = Vec::new();
    let mut f_all = Vec::new();
    let mut p_all = Vec::new();
    for f in &files {
        let mut stream = pumpbench_record::inputs::InputStream::open(std::slice::from_ref(f))?;
        let s = pumpbench_analysis::fit::series::replay_summary_stream(&mut stream)
            .with_context(|| format!("replaying {}", f.display()))?;
        if let (Some(w), _) = stream.finish() {
            eprintln!("warning: {w}; the plot shows only what was intact");
        }
        let data = stream;
        // The fitted pump applies to the recordings of the pump it names; others are nominal.
        let pump = fitted(&data.cfg.pump)?
            .filter(|p| p.name == data.cfg.pump.name)
            .unwrap_or_else(|| data.cfg.pump.clone());
        let found = qav_points_of(f, &data.cfg, &s);
        for (cfg, q, stderr) in found {
            let (p0, fr) = (cfg.drive.p0_pa * 1e-3, cfg.drive.freq_hz);
            points.push(QavPoint {
                pump: cfg.pump.name.clone(),
                p0_kpa: p0,
                freq_hz: fr,
                q_av_ul_s: q,
                stderr_ul_s: stderr,
            });
            f_all.push(fr);
            p_all.push(p0);
            if !groups_f
                .iter()
                .any(|g| g.0 == cfg.pump.name && (g.1 - p0).abs() < 1e-9)
            {
                groups_f.push((cfg.pump.name.clone(), p0, pump.clone(), cfg.clone()));
            }
            if !groups_p
                .iter()
                .any(|g| g.0 == cfg.pump.name && (g.1 - fr).abs() < 1e-9)
            {
                groups_p.push((cfg.pump.name.clone(), fr, pump.clone(), cfg));
            }
        }
    }
    if points.is_empty() {
        bail!("no recording has a Q_av to plot");
    }
    let grid = |v: &[f64]| {
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min) * 0.5;
        let hi = v.iter().copied().fold(0.0, f64::max) * 1.5;
        (0..=16)
            .map(move |k| lo + (hi - lo) * k as f64 / 16.0)
            .collect::<Vec<f64>>()
    };
    let which = if a.fit.is_some() { "fitted" } else { "nominal" };
    let curve =
        |pump: &Pump, cfg: &pumpbench_host_core::core::CoreConfig, p0_kpa: f64, f_hz: f64| {
            let drive = Drive {
                p0_pa: p0_kpa * 1e3,
                freq_hz: f_hz,
                sequence: cfg.drive.sequence.clone(),
            };
            simulate(
                pump,
                &drive,
                &cfg.options,
                &SimSettings {
                    cycles: 3,
                    settle_cycles: 2,
                    dt_s: 1e-3,
                },
            )
            .map_or(f64::NAN, |r| r.q_av_m3_s / M3_PER_UL)
        };
    let by_f: Vec<QavCurve> = groups_f
        .iter()
        .map(|(name, p0, pump, cfg)| {
            let x = grid(&f_all);
            QavCurve {
                pump: name.clone(),
                tag: format!("p0 = {p0} kPa"),
                q_av_ul_s: x.iter().map(|f| curve(pump, cfg, *p0, *f)).collect(),
                x,
            }
        })
        .collect();
    let by_p0: Vec<QavCurve> = groups_p
        .iter()
        .map(|(name, fr, pump, cfg)| {
            let x = grid(&p_all);
            QavCurve {
                pump: name.clone(),
                tag: format!("f = {fr} Hz"),
                q_av_ul_s: x.iter().map(|p| curve(pump, cfg, *p, *fr)).collect(),
                x,
            }
        })
        .collect();
    let title = a.title.clone().unwrap_or_else(|| {
        format!(
            "Average flow rate Q_av: {} points against the model",
            points.len()
        )
    });
    let model_label = format!("model ({which})");
    draw_qav(
        &a.output,
        &title,
        &points,
        &by_f,
        &by_p0,
        &model_label,
        a.overwrite,
    )?;
    eprintln!("{} points → {}", points.len(), a.output.display());
    Ok(0)
}

/// `plot --trend`: one run's per-cycle Q_av against run time.
fn trend(a: &PlotArgs, files: &[PathBuf]) -> Result<u8> {
    use pumpbench_analysis::trend::{
        cycle_points, read_run, replay_cycles_stream, rolling_balance_ul_s,
    };
    if !(a.window_s.is_finite() && (1.0..=86_400.0).contains(&a.window_s)) {
        bail!(
            "--window-s {} is out of range; allowed [1, 86400] s",
            a.window_s
        );
    }
    let runs = pumpbench_record::inputs::group_runs(files);
    let [run] = runs.as_slice() else {
        bail!(
            "plot --trend draws one run ({} given: {}): a file, or the parts of one split recording",
            runs.len(),
            runs.iter()
                .map(|r| r[0].display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    let first = run
        .first()
        .map_or(std::path::Path::new(""), |p| p.as_path());
    let read = read_run(run)?;
    let mut data = read.data;
    if read.refused > 0 {
        eprintln!(
            "warning: {}: {} /cycle/qav, /balance/reading or /link/gap messages did not decode and were left out",
            first.display(),
            read.refused
        );
    }
    let cfg: Option<pumpbench_host_core::core::CoreConfig> = read
        .run_config
        .as_ref()
        .and_then(|rc| rc.get("core_config"))
        .and_then(|c| serde_json::from_str(c).ok());
    if data.cycles.is_empty() {
        // A recording made before /cycle/qav: recompute it as replay would.
        let mut inputs = pumpbench_record::inputs::InputStream::open(run)?;
        let cfg = inputs.cfg.clone();
        data.cycles = replay_cycles_stream(&cfg, &mut inputs.inputs())
            .with_context(|| format!("replaying {}", first.display()))?;
        if let (Some(w), _) = inputs.finish() {
            eprintln!("warning: {w}");
        }
        data.recomputed = true;
    } else {
        for w in &read.warnings {
            eprintln!("warning: {w}");
        }
    }
    let density = match cfg.as_ref().map(|c| c.q_av) {
        Some(pumpbench_host_core::core::QavMode::Balance {
            water_density_kg_m3,
            ..
        }) => water_density_kg_m3,
        _ => pumpbench_model::constants::WATER_DENSITY_20C_KG_M3,
    };
    let slope = rolling_balance_ul_s(&data.balance, &data.gaps, a.window_s, density);
    let residuals: Vec<(f64, f64)> = data
        .cycles
        .iter()
        .filter_map(|c| {
            c.residual_ul_s
                .map(|r| (0.5 * (c.t_start_s + c.t_end_s), r))
        })
        .collect();
    let trend_line = pumpbench_analysis::trend::residual_trend(&residuals);
    let fig = pumpbench_analysis::figures::TrendFigure {
        cycles: cycle_points(&data.cycles),
        balance_slope: slope,
        window_s: a.window_s,
        residual_trend: trend_line.ok(),
    };
    let span_s = data.cycles.last().map_or(0.0, |c| c.t_end_s);
    let (unit, per) = pumpbench_analysis::trend::time_unit(span_s);
    let title = a.title.clone().unwrap_or_else(|| {
        let name = first
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        match &cfg {
            Some(c) => format!(
                "{name}: Q_av per cycle over {:.1} {unit}, pump {}, p0 = {} kPa, f = {} Hz",
                span_s / per,
                c.pump.name,
                c.drive.p0_pa * 1e-3,
                c.drive.freq_hz
            ),
            None => format!("{name}: Q_av per cycle over {:.1} {unit}", span_s / per),
        }
    });
    pumpbench_analysis::figures::draw_trend(&a.output, &title, &fig, a.overwrite)?;
    eprintln!(
        "{} cycles{}, residual trend {} → {}",
        data.cycles.len(),
        if data.recomputed {
            " (recomputed: the recording has no /cycle/qav)"
        } else {
            ""
        },
        match &trend_line {
            Ok(t) => format!("{:+.3e} µL/s per h", t.slope_ul_s_per_s * 3600.0),
            Err(why) => format!("not given ({why})"),
        },
        a.output.display()
    );
    Ok(0)
}

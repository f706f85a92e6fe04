//! `pumpbench model`: the paper's model at the design stage.

use crate::cli::{
    progress::{Mode, Progress},
    usage::usage,
};
use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_model::{
    constants::{M3_PER_UL, PA_PER_KPA},
    modes::LoadCoefficient,
    pump::{Drive, FlowArea, Preset},
    sim::{simulate, simulate_streaming, PumpSample, SimResult, SimSettings},
    summary::ModelSummary,
};
use pumpbench_runtime::run_request::PumpRequest;
use std::{
    io::Write,
    path::{Path, PathBuf},
};

use crate::cli::{run::HEADING_PUMP, HEADING_OUTPUT};

/// `model --help`'s heading of what is evaluated.
const HEADING_EVAL: &str = "Evaluation";

/// Pump, drive and model parameters shared by `model` and `run`.
#[derive(Debug, Clone, Args)]
pub struct PumpArgs {
    /// Pump preset (paper §2); a --config file may start from another [default: I].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub pump: Option<Preset>,
    /// Supply pressure p0, kPa (a comma-separated list with --sweep) [default: 30, or the
    /// --config file's p0_kpa].
    #[arg(long, value_delimiter = ',', help_heading = HEADING_PUMP)]
    pub p0_kpa: Vec<f64>,
    /// Step rate f, Hz: one step lasts 1/f, a cycle 6/f (a list with --sweep) [default: 3,
    /// or the --config file's freq_hz].
    #[arg(long, value_delimiter = ',', help_heading = HEADING_PUMP)]
    pub freq_hz: Vec<f64>,
    /// Modes in the eigen-expansion (1..=12) [default: 4].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub modes: Option<usize>,
    /// TOML file with pump, material, pneumatics, sequence and model keys.
    #[arg(long, help_heading = HEADING_PUMP)]
    pub config: Option<PathBuf>,
    /// Young modulus E, kPa [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub e_kpa: Option<f64>,
    /// PDMS viscosity η, kPa·s (0 = Hookean) [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub eta_kpa_s: Option<f64>,
    /// Poisson ratio ν [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub nu: Option<f64>,
    /// PDMS density ρ, kg/m³ [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub rho_kg_m3: Option<f64>,
    /// Hydrodynamic resistance at the chamber, Pa·s/mm³ [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub r_hyd_chamber_pa_s_per_mm3: Option<f64>,
    /// Hydrodynamic resistance at each valve, Pa·s/mm³ [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub r_hyd_valve_pa_s_per_mm3: Option<f64>,
    /// Throttle orifice cross-section S̃, mm² [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub throttle_area_mm2: Option<f64>,
    /// Channel height z0, µm [default: the preset's].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub channel_height_um: Option<f64>,
    /// L_n: `projection` (consistent) or `paper` (as printed) [default: projection].
    #[arg(long, value_parser = parse_ln, help_heading = HEADING_PUMP)]
    pub ln: Option<LoadCoefficient>,
    /// Flow integral: `projected` or `surface` (paper's surface element) [default: projected].
    #[arg(long, help_heading = HEADING_PUMP)]
    pub flow_area: Option<FlowArea>,
    /// Add 1/(1 − ν²) to the viscous term like D carries.
    #[arg(long, help_heading = HEADING_PUMP)]
    pub viscous_poisson: bool,
}

/// Arguments of `pumpbench model`.
#[derive(Debug, Args)]
pub struct ModelArgs {
    /// Pump, drive and model parameters.
    #[command(flatten)]
    pub p: PumpArgs,
    /// Steady cycles to evaluate.
    #[arg(long, default_value_t = 5, help_heading = HEADING_EVAL)]
    pub cycles: usize,
    /// Cycles run and discarded after the warm-up period.
    #[arg(long, default_value_t = 1, help_heading = HEADING_EVAL)]
    pub settle_cycles: usize,
    /// Output step, ms.
    #[arg(long, default_value_t = 1.0, help_heading = HEADING_EVAL)]
    pub dt_ms: f64,
    /// Print one JSON object instead of the summary.
    #[arg(long, help_heading = HEADING_OUTPUT)]
    pub json: bool,
    /// Write the waveforms over the evaluated cycles (or the sweep table) as CSV.
    #[arg(long, help_heading = HEADING_OUTPUT)]
    pub csv: Option<PathBuf>,
    /// Draw p(t) and Q(t) over the evaluated cycles (.svg or .png).
    #[arg(long, help_heading = HEADING_OUTPUT)]
    pub plot: Option<PathBuf>,
    /// Sweep one parameter: `freq-hz=START:STOP:STEP` or `p0-kpa=START:STOP:STEP`; the
    /// table goes to --csv FILE, or to stdout without --csv.
    #[arg(long, help_heading = HEADING_EVAL)]
    pub sweep: Option<String>,
    /// Replace an existing --csv or --plot file.
    #[arg(long, help_heading = HEADING_OUTPUT)]
    pub overwrite: bool,
    /// No progress for a sweep or a long run (on a terminal a bar, otherwise a line every 5 s).
    #[arg(long, help_heading = HEADING_OUTPUT)]
    pub quiet: bool,
}

fn parse_ln(s: &str) -> Result<LoadCoefficient, String> {
    match s {
        "projection" => Ok(LoadCoefficient::Projection),
        "paper" => Ok(LoadCoefficient::Paper),
        _ => Err(format!("`{s}`: allowed `projection` or `paper`")),
    }
}

pub use pumpbench_runtime::run_request::ModelConfig;

/// The pump and the model options the flags ask for, in SI units.
pub fn pump_request(a: &PumpArgs) -> PumpRequest {
    let mut r = PumpRequest::default();
    r.preset = a.pump;
    r.config.clone_from(&a.config);
    r.youngs_modulus_pa = a.e_kpa.map(|v| v * 1e3);
    r.viscosity_pa_s = a.eta_kpa_s.map(|v| v * 1e3);
    r.poisson_ratio = a.nu;
    r.density_kg_m3 = a.rho_kg_m3;
    r.r_hyd_chamber_pa_s_per_m3 = a.r_hyd_chamber_pa_s_per_mm3.map(|v| v * 1e9);
    r.r_hyd_valve_pa_s_per_m3 = a.r_hyd_valve_pa_s_per_mm3.map(|v| v * 1e9);
    r.throttle_area_m2 = a.throttle_area_mm2.map(|v| v * 1e-6);
    r.channel_height_m = a.channel_height_um.map(|v| v * 1e-6);
    r.modes = a.modes;
    r.load = a.ln;
    r.flow_area = a.flow_area;
    r.viscous_poisson = a.viscous_poisson;
    r
}

/// The validated pump and model options: the preset, the config file, then the flags.
pub fn build_config(a: &PumpArgs) -> Result<ModelConfig> {
    Ok(pump_request(a).build()?)
}

/// Runs `pumpbench model`.
pub fn run(a: ModelArgs) -> Result<()> {
    let cfg = usage(check(&a))?;
    let settings = SimSettings {
        cycles: a.cycles,
        settle_cycles: a.settle_cycles,
        dt_s: a.dt_ms * 1e-3,
    };
    if let Some(spec) = &a.sweep {
        return run_sweep(&a, &cfg, &settings, spec);
    }
    let drive = usage(single_drive(&a, &cfg, &settings))?;
    run_one(&a, &cfg, &settings, &drive)
}

/// The paths and the configuration, before anything is computed or opened.
fn check(a: &ModelArgs) -> Result<ModelConfig> {
    let outputs = [("--csv", a.csv.as_deref()), ("--plot", a.plot.as_deref())];
    let inputs: Vec<(&str, &Path)> =
        a.p.config
            .iter()
            .map(|c| ("--config", c.as_path()))
            .collect();
    crate::cli::paths::refuse_clashes(&inputs, &outputs)?;
    for (flag, path) in outputs {
        if let Some(p) = path.filter(|p| p.exists() && !a.overwrite) {
            bail!(
                "{flag} {} already exists (give --overwrite to replace it)",
                p.display()
            );
        }
    }
    if let Some(p) = &a.plot {
        crate::cli::plot::check_extension("--plot", p)?;
    }
    build_config(&a.p)
}

/// The one drive of a run without `--sweep`, checked with the settings.
fn single_drive(a: &ModelArgs, cfg: &ModelConfig, settings: &SimSettings) -> Result<Drive> {
    if a.p.p0_kpa.len() > 1 || a.p.freq_hz.len() > 1 {
        bail!("--p0-kpa and --freq-hz take one value each unless --sweep is given");
    }
    let p0_pa =
        a.p.p0_kpa
            .first()
            .map(|v| v * PA_PER_KPA)
            .or(cfg.p0_pa)
            .unwrap_or(30e3);
    let freq_hz = a.p.freq_hz.first().copied().or(cfg.freq_hz).unwrap_or(3.0);
    let drive = Drive {
        p0_pa,
        freq_hz,
        sequence: cfg.sequence.clone(),
    };
    // Ranges and budgets before any file is created.
    settings.validate(&drive, a.plot.as_ref().map(|_| 1.0))?;
    Ok(drive)
}

/// Model steps (of at most 1 ms) above which `model` shows its progress.
const LONG_MODEL_STEPS: f64 = 1e7;

/// The progress of a model run long enough to need one: cycles done of those simulated
/// after the warm-up.
fn model_progress(
    quiet: bool,
    settings: &SimSettings,
    drive: &Drive,
) -> Option<(Progress, f64, f64)> {
    let n = drive.sequence.len() as f64;
    let cycle_s = n / drive.freq_hz;
    let cycles = (1 + settings.settle_cycles + settings.cycles) as f64;
    let step_s = settings.dt_s / (settings.dt_s / 1e-3).ceil();
    if cycles * cycle_s / step_s < LONG_MODEL_STEPS {
        return None;
    }
    let total = (settings.settle_cycles + settings.cycles) as u64;
    let p = Progress::start(Mode::detect(quiet), "model", Some(total), "cycles");
    Some((p, cycle_s, cycle_s))
}

fn run_one(a: &ModelArgs, cfg: &ModelConfig, settings: &SimSettings, drive: &Drive) -> Result<()> {
    if a.plot.is_none() {
        let progress = model_progress(a.quiet, settings, drive);
        // No plot: the waveforms stream (to --csv, if given) and are not kept, so memory
        // does not grow with --cycles.
        let mut csv = match &a.csv {
            Some(path) => {
                let mut w = pumpbench_record::output::AtomicFile::create(path, true)?;
                writeln!(w, "{WAVEFORM_HEADER}")?;
                Some((w, path))
            }
            None => None,
        };
        let mut failed: Option<std::io::Error> = None;
        let result = simulate_streaming(&cfg.pump, drive, &cfg.options, settings, |s| {
            if let Some((p, warm_s, cycle_s)) = &progress {
                p.set_position(((s.t_s - warm_s) / cycle_s).max(0.0) as u64);
            }
            if let (Some((w, _)), None) = (csv.as_mut(), failed.as_ref()) {
                if let Err(e) = write_waveform_row(w, s) {
                    failed = Some(e);
                }
            }
        })?;
        if let Some((w, path)) = csv {
            if let Some(e) = failed {
                return Err(e).with_context(|| format!("writing {}", path.display()));
            }
            w.commit()
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if let Some((p, _, _)) = progress {
            p.finish();
        }
        let summary = ModelSummary::new(&cfg.pump, drive, &cfg.options, settings, &result);
        let mut out = std::io::stdout().lock();
        if a.json {
            serde_json::to_writer(&mut out, &summary)?;
            writeln!(out).context("writing to standard output")?;
        } else {
            print_summary(&mut out, &summary).context("writing to standard output")?;
        }
        return Ok(());
    }
    let result = simulate(&cfg.pump, drive, &cfg.options, settings)?;
    let summary = ModelSummary::new(&cfg.pump, drive, &cfg.options, settings, &result);
    if let Some(path) = &a.csv {
        write_waveforms_csv(path, &result)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.plot {
        plot_run(path, &summary, &result)?;
    }
    let mut out = std::io::stdout().lock();
    if a.json {
        serde_json::to_writer(&mut out, &summary)?;
        writeln!(out).context("writing to standard output")?;
    } else {
        print_summary(&mut out, &summary).context("writing to standard output")?;
    }
    Ok(())
}

fn print_summary(out: &mut impl Write, s: &ModelSummary) -> Result<()> {
    let st = &s.settings;
    writeln!(
        out,
        "pump {} at p0 = {} kPa, f = {} Hz ({} modes, L_n {:?}, flow area {:?}{})",
        st.pump,
        st.p0_kpa,
        st.freq_hz,
        st.modes,
        st.ln,
        st.flow_area,
        if st.viscous_poisson {
            ", viscous Poisson factor"
        } else {
            ""
        }
    )?;
    writeln!(out, "  pneumatics: A = {:.3} 1/s; edges from 0 Pa: up {:.2} ms, down {:.2} ms; full swing: up {:.2} ms, down {:.2} ms", s.a_per_s, s.edge_up_ms, s.edge_dn_ms, s.edge_up_full_ms, s.edge_dn_full_ms)?;
    let l: Vec<String> = s.lambdas.iter().map(|x| format!("{x:.6}")).collect();
    writeln!(out, "  eigenvalues λ: {}", l.join(", "))?;
    writeln!(
        out,
        "  chamber relaxation time (mode 1): {:.2} ms",
        s.chamber_tau_ms
    )?;
    writeln!(
        out,
        "  over {} steady cycles ({} settle):",
        st.cycles, st.settle_cycles
    )?;
    writeln!(out, "    Q_av (outlet)      {:10.4} µL/s", s.q_av_ul_s)?;
    writeln!(
        out,
        "    Q_out peak / min   {:10.4} / {:.4} µL/s",
        s.q_out_peak_ul_s, s.q_out_min_ul_s
    )?;
    writeln!(out, "    Q_in average       {:10.4} µL/s", s.q_in_av_ul_s)?;
    writeln!(out, "    chamber stroke     {:10.3} nL", s.stroke_nl)?;
    writeln!(
        out,
        "    volumes: outlet {:.3} nL, inlet {:.3} nL, trapped {:.3} nL, unrouted {:.3} nL",
        s.volume_outlet_nl, s.volume_inlet_nl, s.volume_trapped_nl, s.volume_unrouted_nl
    )?;
    Ok(())
}

/// The CSV header of the waveform file (a public interface).
pub const WAVEFORM_HEADER: &str =
    "t_s,p_v1_pa,p_c_pa,p_v2_pa,q_v1_ul_s,q_c_ul_s,q_v2_ul_s,q_in_ul_s,q_out_ul_s,q_trapped_ul_s";

fn write_waveform_row(w: &mut impl Write, s: &PumpSample) -> std::io::Result<()> {
    let m = &s.membranes;
    writeln!(
        w,
        "{:.6},{:.3},{:.3},{:.3},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e}",
        s.t_s,
        m[0].pressure_pa,
        m[1].pressure_pa,
        m[2].pressure_pa,
        m[0].q_m3_s / M3_PER_UL,
        m[1].q_m3_s / M3_PER_UL,
        m[2].q_m3_s / M3_PER_UL,
        s.q_in_m3_s / M3_PER_UL,
        s.q_out_m3_s / M3_PER_UL,
        s.q_trapped_m3_s / M3_PER_UL
    )
}

fn write_waveforms_csv(path: &Path, r: &SimResult) -> Result<()> {
    let mut w = pumpbench_record::output::AtomicFile::create(path, true)?;
    writeln!(w, "{WAVEFORM_HEADER}")?;
    for s in &r.samples {
        write_waveform_row(&mut w, s)?;
    }
    w.commit()?;
    Ok(())
}

fn plot_run(path: &Path, s: &ModelSummary, r: &SimResult) -> Result<()> {
    let t: Vec<f64> = r.samples.iter().map(|x| x.t_s).collect();
    let p: Vec<Vec<f64>> = (0..3)
        .map(|i| {
            r.samples
                .iter()
                .map(|x| x.membranes[i].pressure_pa / 1e3)
                .collect()
        })
        .collect();
    let q_out: Vec<f64> = r.samples.iter().map(|x| x.q_out_m3_s / M3_PER_UL).collect();
    let q_in: Vec<f64> = r.samples.iter().map(|x| x.q_in_m3_s / M3_PER_UL).collect();
    let q_c: Vec<f64> = r
        .samples
        .iter()
        .map(|x| x.membranes[1].q_m3_s / M3_PER_UL)
        .collect();
    let data = crate::cli::plot::PlotData {
        t_s: &t,
        pressures_kpa: [&p[0], &p[1], &p[2]],
        flows_ul_s: vec![("Q_out", &q_out), ("Q_in", &q_in), ("Q_chamber", &q_c)],
    };
    let title = format!(
        "pump {}: p0 = {} kPa, f = {} Hz, Q_av = {:.3} µL/s",
        s.settings.pump, s.settings.p0_kpa, s.settings.freq_hz, s.q_av_ul_s
    );
    crate::cli::plot::write_plot(path, &title, &data)
        .with_context(|| format!("writing plot {}", path.display()))
}

/// Parses `name=START:STOP:STEP`.
fn parse_sweep(spec: &str) -> Result<(String, Vec<f64>)> {
    let (name, range) = spec
        .split_once('=')
        .with_context(|| format!("--sweep `{spec}`: expected NAME=START:STOP:STEP"))?;
    let parts: Vec<&str> = range.split(':').collect();
    if parts.len() != 3 {
        bail!("--sweep `{spec}`: expected NAME=START:STOP:STEP");
    }
    let num = |s: &str| {
        s.trim()
            .parse::<f64>()
            .with_context(|| format!("--sweep `{spec}`: `{s}` is not a number"))
    };
    let (start, stop, step) = (num(parts[0])?, num(parts[1])?, num(parts[2])?);
    if step.is_nan() || step <= 0.0 || stop < start {
        bail!("--sweep `{spec}`: need STEP > 0 and STOP ≥ START");
    }
    let n = ((stop - start) / step + 1e-9).floor() as usize + 1;
    if n > 10_000 {
        bail!("--sweep `{spec}`: {n} points; allowed at most 10000");
    }
    Ok((
        name.to_string(),
        (0..n).map(|i| start + i as f64 * step).collect(),
    ))
}

fn run_sweep(a: &ModelArgs, cfg: &ModelConfig, settings: &SimSettings, spec: &str) -> Result<()> {
    let points = usage(sweep_points(a, cfg, settings, spec))?;
    let progress = Progress::start(
        Mode::detect(a.quiet),
        "sweep",
        Some(points.len() as u64),
        "points",
    );
    let mut rows = Vec::with_capacity(points.len());
    for &(p0_kpa, freq_hz) in &points {
        let drive = Drive {
            p0_pa: p0_kpa * PA_PER_KPA,
            freq_hz,
            sequence: cfg.sequence.clone(),
        };
        let r = simulate_streaming(&cfg.pump, &drive, &cfg.options, settings, |_| {})?;
        let s = ModelSummary::new(&cfg.pump, &drive, &cfg.options, settings, &r);
        rows.push((p0_kpa, freq_hz, s));
        progress.inc();
    }
    progress.finish();
    write_sweep(a, cfg, &rows)
}

/// The sweep's points, every one checked before the first is computed.
fn sweep_points(
    a: &ModelArgs,
    cfg: &ModelConfig,
    settings: &SimSettings,
    spec: &str,
) -> Result<Vec<(f64, f64)>> {
    let (name, values) = parse_sweep(spec)?;
    if a.plot.is_some() {
        bail!("--plot draws one run's waveforms and does not go with --sweep; write the sweep with --csv FILE (or --json) instead");
    }
    match name.as_str() {
        "p0-kpa" if !a.p.p0_kpa.is_empty() => {
            bail!("--sweep p0-kpa=… and --p0-kpa both set p0; keep one")
        }
        "freq-hz" if !a.p.freq_hz.is_empty() => {
            bail!("--sweep freq-hz=… and --freq-hz both set f; keep one")
        }
        _ => {}
    }
    let p0_list: Vec<f64> = if a.p.p0_kpa.is_empty() {
        vec![cfg.p0_pa.map_or(30.0, |p| p / 1e3)]
    } else {
        a.p.p0_kpa.clone()
    };
    let f_list: Vec<f64> = if a.p.freq_hz.is_empty() {
        vec![cfg.freq_hz.unwrap_or(3.0)]
    } else {
        a.p.freq_hz.clone()
    };
    let points: Vec<(f64, f64)> = match name.as_str() {
        "freq-hz" => p0_list
            .iter()
            .flat_map(|&p| values.iter().map(move |&f| (p, f)))
            .collect(),
        "p0-kpa" => f_list
            .iter()
            .flat_map(|&f| values.iter().map(move |&p| (p, f)))
            .collect(),
        other => bail!("--sweep `{other}`: allowed parameters are freq-hz and p0-kpa"),
    };
    if points.len() > 10_000 {
        bail!("--sweep: {} points; at most 10000", points.len());
    }
    // Every point is checked before the first one is computed.
    for &(p0_kpa, freq_hz) in &points {
        let drive = Drive {
            p0_pa: p0_kpa * PA_PER_KPA,
            freq_hz,
            sequence: cfg.sequence.clone(),
        };
        settings
            .validate(&drive, None)
            .with_context(|| format!("--sweep point p0 = {p0_kpa} kPa, f = {freq_hz} Hz"))?;
    }
    Ok(points)
}

/// The sweep's table: to `--csv` (then the readable table is not printed), as JSON with
/// `--json`, else the readable table on stdout.
fn write_sweep(a: &ModelArgs, cfg: &ModelConfig, rows: &[(f64, f64, ModelSummary)]) -> Result<()> {
    if let Some(path) = &a.csv {
        let mut w = pumpbench_record::output::AtomicFile::create(path, true)?;
        writeln!(
            w,
            "p0_kpa,freq_hz,q_av_ul_s,q_out_peak_ul_s,q_out_min_ul_s,stroke_nl"
        )?;
        for (p, f, s) in rows {
            writeln!(
                w,
                "{p},{f},{},{},{},{}",
                s.q_av_ul_s, s.q_out_peak_ul_s, s.q_out_min_ul_s, s.stroke_nl
            )?;
        }
        w.commit()?;
    }
    let mut out = std::io::stdout().lock();
    if a.json {
        let v: Vec<_> = rows.iter().map(|(p, f, s)| serde_json::json!({"p0_kpa": p, "freq_hz": f, "q_av_ul_s": s.q_av_ul_s, "q_out_peak_ul_s": s.q_out_peak_ul_s, "q_out_min_ul_s": s.q_out_min_ul_s, "stroke_nl": s.stroke_nl})).collect();
        serde_json::to_writer(&mut out, &v)?;
        writeln!(out)?;
    } else if let Some(path) = &a.csv {
        writeln!(
            out,
            "pump {}: {} points → {}",
            cfg.pump.name,
            rows.len(),
            path.display()
        )?;
    } else {
        writeln!(out, "pump {}: Q_av (µL/s)", cfg.pump.name)?;
        writeln!(
            out,
            "{:>10} {:>10} {:>12} {:>14} {:>12}",
            "p0_kpa", "freq_hz", "q_av_ul_s", "q_out_peak_ul_s", "stroke_nl"
        )?;
        for (p, f, s) in rows {
            writeln!(
                out,
                "{p:>10} {f:>10} {:>12.4} {:>14.4} {:>12.2}",
                s.q_av_ul_s, s.q_out_peak_ul_s, s.stroke_nl
            )?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn sweep_spec_parses_and_refuses_bad_input() {
        let (n, v) = parse_sweep("freq-hz=1:10:1").unwrap();
        assert_eq!(n, "freq-hz");
        assert_eq!(v.len(), 10);
        assert_eq!(v[9], 10.0);
        assert!(parse_sweep("freq-hz=1:10").is_err());
        assert!(parse_sweep("freq-hz=5:1:1").is_err());
        assert!(parse_sweep("freq-hz=1:x:1").is_err());
    }

    #[test]
    fn arguments_parse() {
        let cli = crate::cli::Cli::try_parse_from([
            "pumpbench",
            "model",
            "--pump",
            "III",
            "--p0-kpa",
            "30,50",
            "--ln",
            "paper",
        ])
        .unwrap();
        let crate::cli::Command::Model(a) = cli.command else {
            panic!("not model")
        };
        let a = *a;
        assert_eq!(a.p.p0_kpa, vec![30.0, 50.0]);
        assert_eq!(a.p.ln, Some(LoadCoefficient::Paper));
        assert!(crate::cli::Cli::try_parse_from(["pumpbench", "model", "--ln", "other"]).is_err());
    }
}

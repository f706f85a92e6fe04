//! `pumpbench import SCOPE.csv --pump P --p0-kpa X --freq-hz Y (--q-av-ul-s Q | --balance F)
//! --output OUT.mcap`: an oscilloscope capture (Tektronix MSO/DPO CSV, or plain CSV) as a
//! recording for `replay`, `fit` and `plot`.

use crate::cli::progress::{Mode, Progress};
use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_analysis::import::{
    decode_text, import, parse_balance_log, read_capture, read_input, write_recording, Capture,
    ImportSpec, QavSource, ZeroSpec,
};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Preset, Pump},
};
use std::{collections::BTreeMap, path::PathBuf};

/// Arguments of `pumpbench import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The capture: a Tektronix CSV (MSO/DPO: header block, then TIME,CH1,…; TDS1000/TDS2000:
    /// one file per channel, settings beside the data), a Tektronix "Save All" folder
    /// (ALL0000/), or a CSV whose first row names the columns, time (s) first.
    pub file: PathBuf,
    /// Column of sensor a (upstream 40PC001B output, V).
    #[arg(long, default_value = "CH1")]
    pub sensor_a: String,
    /// Column of sensor b (downstream, V).
    #[arg(long, default_value = "CH2")]
    pub sensor_b: String,
    /// Column of the chamber line C's pressure transducer (±100 kPa, 2.5 V at 0), if recorded.
    #[arg(long)]
    pub line_c: Option<String>,
    /// The pump.
    #[arg(long, value_enum)]
    pub pump: Preset,
    /// A TOML pump file (as --config elsewhere) applied over the preset.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Supply pressure p0, kPa.
    #[arg(long)]
    pub p0_kpa: f64,
    /// Step rate f, Hz.
    #[arg(long)]
    pub freq_hz: f64,
    /// Q_av measured by other means, µL/s.
    #[arg(long, conflicts_with = "balance")]
    pub q_av_ul_s: Option<f64>,
    /// Standard error of --q-av-ul-s, µL/s (stored in the recording for `fit`'s intervals).
    #[arg(long, requires = "q_av_ul_s")]
    pub q_av_stderr_ul_s: Option<f64>,
    /// A file of OHAUS balance print lines (one reading a line, e.g. "    20.0123 g").
    #[arg(long)]
    pub balance: Option<PathBuf>,
    /// Time between balance lines, s: needed for OHAUS print lines without times (no
    /// default: a scale prints at the interval it is set to).
    #[arg(long)]
    pub balance_interval_s: Option<f64>,
    /// Time of the first balance line on the capture's time axis, s (default: the first
    /// sample's time).
    #[arg(long, allow_hyphen_values = true)]
    pub balance_start_s: Option<f64>,
    /// ΔP's zero from a stretch of this capture with the pump stopped or the lines vented:
    /// START,END on the capture's time axis, s. The pumping part used is the rest after
    /// (or before) it.
    #[arg(long, value_name = "START,END", allow_hyphen_values = true)]
    pub zero_window_s: Option<String>,
    /// ΔP's zero from a separate capture taken with no flow (same channels).
    #[arg(long, conflicts_with = "zero_window_s")]
    pub zero_capture: Option<PathBuf>,
    /// ΔP's zero as a known offset of P_a − P_b at rest, Pa.
    #[arg(long, allow_hyphen_values = true, conflicts_with_all = ["zero_window_s", "zero_capture"])]
    pub zero_offset_pa: Option<f64>,
    /// The recording to write.
    #[arg(long)]
    pub output: PathBuf,
    /// Replace an existing output.
    #[arg(long)]
    pub overwrite: bool,
    /// Print the import's report as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress (on a terminal a spinner, otherwise a line every 5 s).
    #[arg(long)]
    pub quiet: bool,
}

/// Each channel's mean volts over the samples of `cap` with time in [from, to].
fn channel_means(cap: &Capture, names: &[(&str, &str)], from: f64, to: f64) -> Result<Vec<f64>> {
    let mut out = Vec::new();
    for (flag, name) in names {
        let v = cap
            .column(name)
            .with_context(|| format!("{flag} {name:?}: no such column in the zero's capture"))?;
        let xs: Vec<f64> = cap
            .t_s
            .iter()
            .zip(v)
            .filter(|(t, x)| **t >= from && **t <= to && x.is_finite())
            .map(|(_, x)| *x)
            .collect();
        if xs.len() < 16 {
            bail!(
                "ΔP's zero: {} samples of {flag} {name:?} in [{from}, {to}] s; at least 16 are needed",
                xs.len()
            );
        }
        out.push(xs.iter().sum::<f64>() / xs.len() as f64);
    }
    Ok(out)
}

/// The samples of `cap` with time in [from, to].
fn cut(cap: &Capture, from: f64, to: f64) -> Capture {
    let keep: Vec<usize> = (0..cap.t_s.len())
        .filter(|i| cap.t_s[*i] >= from && cap.t_s[*i] <= to)
        .collect();
    Capture {
        header: cap.header.clone(),
        columns: cap.columns.clone(),
        t_s: keep.iter().map(|i| cap.t_s[*i]).collect(),
        values: cap
            .values
            .iter()
            .map(|v| keep.iter().map(|i| v[*i]).collect())
            .collect(),
    }
}

fn finite(flag: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if !(v.is_finite() && v >= lo && v <= hi) {
        bail!("{flag} = {v} is out of range; allowed [{lo}, {hi}]");
    }
    Ok(())
}

/// Runs `pumpbench import`.
pub fn run(a: ImportArgs) -> Result<u8> {
    let zero_window = crate::cli::usage::usage(check(&a))?;
    import_capture(&a, zero_window)
}

/// The flags and paths, before anything is read; the zero's window, when given.
fn check(a: &ImportArgs) -> Result<Option<(f64, f64)>> {
    if let Some(se) = a.q_av_stderr_ul_s {
        if !(se > 0.0 && se <= 1e6) {
            bail!("--q-av-stderr-ul-s = {se} is out of range; allowed (0, 1e6]");
        }
    }
    if let Some(q) = a.q_av_ul_s {
        if !(q > 0.0 && q <= 1e6) {
            bail!("--q-av-ul-s = {q} is out of range; allowed (0, 1e6]");
        }
    }
    if a.q_av_ul_s.is_none() && a.balance.is_none() {
        bail!("give the average flow: --q-av-ul-s Q or --balance FILE");
    }
    if !a.file.exists() {
        bail!("{}: no such file", a.file.display());
    }
    if !(a.p0_kpa > 0.0 && a.p0_kpa <= 100.0) {
        bail!("--p0-kpa = {} is out of range; allowed (0, 100]", a.p0_kpa);
    }
    if !(a.freq_hz > 0.0 && a.freq_hz <= 100.0) {
        bail!(
            "--freq-hz = {} is out of range; allowed (0, 100]",
            a.freq_hz
        );
    }
    if let Some(i) = a.balance_interval_s {
        if !(i > 0.0 && i <= 3600.0) {
            bail!("--balance-interval-s = {i} is out of range; allowed (0, 3600]");
        }
    }
    if let Some(t) = a.balance_start_s {
        finite("--balance-start-s", t, -1e9, 1e9)?;
    }
    if let Some(x) = a.zero_offset_pa {
        finite("--zero-offset-pa", x, -10_000.0, 10_000.0)?;
    }
    let zero_window: Option<(f64, f64)> = match &a.zero_window_s {
        None => None,
        Some(w) => {
            let v: Vec<Option<f64>> = w.split(',').map(|x| x.trim().parse().ok()).collect();
            match v.as_slice() {
                [Some(z0), Some(z1)] if z0.is_finite() && z1.is_finite() && z1 > z0 => {
                    Some((*z0, *z1))
                }
                _ => bail!(
                    "--zero-window-s = {w:?}: give START,END, two finite times in s on the capture's axis with END > START"
                ),
            }
        }
    };
    {
        let mut inputs = vec![("FILE", a.file.as_path())];
        if let Some(b) = &a.balance {
            inputs.push(("--balance", b.as_path()));
        }
        if let Some(c) = &a.config {
            inputs.push(("--config", c.as_path()));
        }
        if let Some(z) = &a.zero_capture {
            inputs.push(("--zero-capture", z.as_path()));
        }
        crate::cli::paths::refuse_clashes(&inputs, &[("--output", Some(a.output.as_path()))])?;
    }
    if a.output.exists() && !a.overwrite {
        bail!(
            "{} already exists (give --overwrite to replace it)",
            a.output.display()
        );
    }
    Ok(zero_window)
}

/// The import's specification from the flags: ΔP's zero (a window of `cap`, which is then
/// cut to the pumping part beside it, a no-flow capture, an offset, or an estimate) and
/// the average flow (given, or a balance log, whose format is returned too).
fn spec_from_flags(
    a: &ImportArgs,
    cap: &mut Capture,
    zero_window: Option<(f64, f64)>,
    pump: Pump,
) -> Result<(ImportSpec, Option<&'static str>)> {
    // ΔP's zero.
    let mut names = vec![
        ("--sensor-a", a.sensor_a.as_str()),
        ("--sensor-b", a.sensor_b.as_str()),
    ];
    if let Some(c) = &a.line_c {
        names.push(("--line-c", c.as_str()));
    }
    let measured = |m: Vec<f64>, from: &'static str| ZeroSpec::Measured {
        a_v: m[0],
        b_v: m[1],
        c_v: m.get(2).copied(),
        from,
    };
    let zero = if let Some((z0, z1)) = zero_window {
        let m = channel_means(cap, &names, z0, z1).context("--zero-window-s")?;
        // The pumping part: the longer side of the capture beside the window.
        let (t_first, t_last) = (cap.t_s[0], cap.t_s[cap.t_s.len() - 1]);
        *cap = if t_last - z1 >= z0 - t_first {
            cut(cap, z1, t_last)
        } else {
            cut(cap, t_first, z0)
        };
        if cap.t_s.len() < 2 {
            bail!("--zero-window-s {z0},{z1}: no pumping samples are left beside the window");
        }
        measured(m, "capture_window")
    } else if let Some(z) = &a.zero_capture {
        let zc = read_capture(z).with_context(|| format!("--zero-capture {}", z.display()))?;
        let m = channel_means(&zc, &names, f64::NEG_INFINITY, f64::INFINITY)
            .with_context(|| format!("--zero-capture {}", z.display()))?;
        measured(m, "no_flow_capture")
    } else if let Some(x) = a.zero_offset_pa {
        ZeroSpec::OffsetPa(x)
    } else {
        ZeroSpec::Estimate
    };
    let mut balance_format = None;
    let q_av = match (&a.q_av_ul_s, &a.balance) {
        (Some(q), None) => {
            if !(*q > 0.0 && *q <= 1e6) {
                bail!("--q-av-ul-s = {q} is out of range; allowed (0, 1e6]");
            }
            QavSource::Given(q * M3_PER_UL)
        }
        (None, Some(f)) => {
            let t = decode_text(
                &read_input(f, "--balance")
                    .with_context(|| format!("--balance {}", f.display()))?,
            );
            let log = parse_balance_log(
                &t,
                a.balance_start_s.unwrap_or(cap.t_s[0]),
                a.balance_interval_s,
            )
            .with_context(|| format!("--balance {}", f.display()))?;
            if log.readings.len() < 5 {
                bail!(
                    "--balance {}: {} readings; at least 5 are needed",
                    f.display(),
                    log.readings.len()
                );
            }
            if log.format != "ohaus" && a.balance_interval_s.is_some() {
                eprintln!(
                    "warning: --balance {}: its lines carry times ({}); --balance-interval-s is not used",
                    f.display(),
                    log.format
                );
            }
            balance_format = Some(log.format);
            QavSource::Balance(log.readings)
        }
        _ => bail!("give the average flow: --q-av-ul-s Q or --balance FILE"),
    };
    let spec = ImportSpec {
        sensor_a: a.sensor_a.clone(),
        sensor_b: a.sensor_b.clone(),
        line_c: a.line_c.clone(),
        pump,
        p0_pa: a.p0_kpa * 1e3,
        freq_hz: a.freq_hz,
        q_av,
        zero,
    };
    Ok((spec, balance_format))
}

fn import_capture(a: &ImportArgs, zero_window: Option<(f64, f64)>) -> Result<u8> {
    // The capture is read whole (at most 1 GiB; not a FIFO or device).
    let mut cap = read_capture(&a.file).with_context(|| format!("{}", a.file.display()))?;
    if let Some(u) = cap.header_value("Vertical Units") {
        if !u.eq_ignore_ascii_case("V") {
            eprintln!("warning: Vertical Units is {u:?}; the values are taken as volts");
        }
    }
    let mut pump = Pump::preset(a.pump);
    if let Some(p) = &a.config {
        let t = std::fs::read_to_string(p).with_context(|| format!("--config {}", p.display()))?;
        pump = pumpbench_analysis::fit::config::pump_from_toml(&t, &pump)
            .with_context(|| format!("--config {}", p.display()))?;
    }
    let (spec, balance_format) = spec_from_flags(a, &mut cap, zero_window, pump)?;
    let q_av_source = if a.balance.is_some() {
        "balance"
    } else {
        "imported"
    };
    let progress = Progress::start(
        Mode::detect(a.quiet),
        &format!("import {}", a.file.display()),
        None,
        "",
    );
    let imp = import(&cap, &spec).with_context(|| format!("importing {}", a.file.display()));
    progress.finish();
    let imp = imp?;
    let mut rc = BTreeMap::new();
    rc.insert("imported_from".to_string(), a.file.display().to_string());
    rc.insert(
        "cli_args".to_string(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    for key in [
        "Model",
        "Firmware Version",
        "Sample Interval",
        "Record Length",
    ] {
        if let Some(v) = cap.header_value(key).or_else(|| {
            (key == "Model")
                .then(|| cap.header_value("Model Number"))
                .flatten()
        }) {
            rc.insert(
                format!("scope_{}", key.to_ascii_lowercase().replace(' ', "_")),
                v.to_string(),
            );
        }
    }
    if let Some(se) = a.q_av_stderr_ul_s {
        if !(se > 0.0 && se <= 1e6) {
            bail!("--q-av-stderr-ul-s = {se} is out of range; allowed (0, 1e6]");
        }
        rc.insert("q_av_stderr_ul_s".into(), se.to_string());
    }
    rc.insert("q_av_source".into(), q_av_source.into());
    rc.insert("phase_s".into(), imp.phase_s.to_string());
    rc.insert("phase_stderr_s".into(), imp.phase_stderr_s.to_string());
    rc.insert("zero_source".into(), imp.zero.source.into());
    rc.insert(
        "zero_delta_p_offset_pa".into(),
        imp.zero.delta_p_offset_pa.to_string(),
    );
    if let Some(se) = imp.zero.delta_p_offset_stderr_pa {
        rc.insert("zero_delta_p_offset_stderr_pa".into(), se.to_string());
    }
    let summary = write_recording(&a.output, &imp, rc, a.overwrite)?;
    let mut warnings = imp.warnings.clone();
    if summary.q_av_balance_ul_s.is_none() {
        warnings.push(format!(
            "Q_av is unknown: {}; fit, plot and replay find no calibrated samples",
            summary
                .q_av_note
                .as_deref()
                .unwrap_or("the balance readings gave no estimate")
        ));
    }
    let scope_model = cap
        .header_value("Model")
        .or_else(|| cap.header_value("Model Number"));
    let report = serde_json::json!({
        "output": a.output.display().to_string(),
        "scope_model": scope_model,
        "capture_samples": cap.t_s.len(),
        "sample_period_s": imp.sample_period_s,
        "phase_s": imp.phase_s,
        "phase_stderr_s": imp.phase_stderr_s,
        "phase_cycles": imp.phase_cycles,
        "phase_from": imp.phase_from,
        "cycles": summary.cycles,
        "q_av_balance_ul_s": summary.q_av_balance_ul_s,
        "q_av_balance_stderr_ul_s": summary.q_av_balance_stderr_ul_s.or(a.q_av_stderr_ul_s),
        "q_av_source": q_av_source,
        "balance_format": balance_format,
        "zero": imp.zero,
        "q_rms_diff_ul_s": summary.q_rms_diff_ul_s,
        "warnings": warnings,
    });
    if a.json {
        outln!("{report}");
    } else {
        let f = |x: Option<f64>| x.map_or("—".to_string(), |v| format!("{v:.4}"));
        outln!(
            "{} → {}: {} cycles; step 1 at t = {:.5} ± {:.5} s on the capture's axis (from {}, {} cycles)",
            a.file.display(),
            a.output.display(),
            summary.cycles,
            imp.phase_s,
            imp.phase_stderr_s,
            imp.phase_from,
            imp.phase_cycles
        );
        outln!(
            "Q_av {q_av_source}    {} ± {} µL/s{}",
            f(summary.q_av_balance_ul_s),
            f(summary.q_av_balance_stderr_ul_s.or(a.q_av_stderr_ul_s)),
            balance_format.map_or(String::new(), |b| format!(" (balance log: {b})"))
        );
        outln!(
            "ΔP zero          {:+.3} Pa ({}{})",
            imp.zero.delta_p_offset_pa,
            imp.zero.source,
            imp.zero
                .delta_p_offset_stderr_pa
                .map_or(String::new(), |s| format!(", ± {s:.3} Pa"))
        );
        for w in &warnings {
            outln!("warning: {w}");
        }
    }
    Ok(0)
}

//! `pumpbench import SCOPE.csv --pump P --p0-kpa X --freq-hz Y (--q-av-ul-s Q | --balance F)
//! --output OUT.mcap`: an oscilloscope capture (Tektronix MSO/DPO CSV, or plain CSV) as a
//! recording for `replay`, `fit` and `plot`.

use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_analysis::import::import;
use pumpbench_analysis::import::parse_balance_lines;
use pumpbench_analysis::import::parse_capture;
use pumpbench_analysis::import::write_recording;
use pumpbench_analysis::import::ImportSpec;
use pumpbench_analysis::import::QavSource;
use pumpbench_model::constants::M3_PER_UL;
use pumpbench_model::pump::Preset;
use pumpbench_model::pump::Pump;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Arguments of `pumpbench import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The capture: a Tektronix CSV (header block, then TIME,CH1,…) or a CSV whose first
    /// row names the columns, time (s) first.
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
    /// Time between balance lines, s.
    #[arg(long, default_value_t = 0.1)]
    pub balance_interval_s: f64,
    /// Time of the first balance line on the capture's time axis, s (default: the first
    /// sample's time).
    #[arg(long)]
    pub balance_start_s: Option<f64>,
    /// The recording to write.
    #[arg(long)]
    pub output: PathBuf,
    /// Replace an existing output.
    #[arg(long)]
    pub overwrite: bool,
    /// Print the import's report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `pumpbench import`.
pub fn run(a: ImportArgs) -> Result<u8> {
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
    if !(a.balance_interval_s > 0.0 && a.balance_interval_s <= 3600.0) {
        bail!(
            "--balance-interval-s = {} is out of range; allowed (0, 3600]",
            a.balance_interval_s
        );
    }
    {
        let mut inputs = vec![("FILE", a.file.as_path())];
        if let Some(b) = &a.balance {
            inputs.push(("--balance", b.as_path()));
        }
        if let Some(c) = &a.config {
            inputs.push(("--config", c.as_path()));
        }
        crate::cli::paths::refuse_clashes(&inputs, &[("--output", Some(a.output.as_path()))])?;
    }
    if a.output.exists() && !a.overwrite {
        bail!(
            "{} already exists (give --overwrite to replace it)",
            a.output.display()
        );
    }
    // The capture is read whole: its size is checked against that memory budget first.
    const MAX_CAPTURE_BYTES: u64 = 2 << 30;
    let size = std::fs::metadata(&a.file)
        .with_context(|| format!("reading {}", a.file.display()))?
        .len();
    if size > MAX_CAPTURE_BYTES {
        bail!(
            "{} is {size} bytes; import reads a capture whole, at most {MAX_CAPTURE_BYTES} bytes (2 GiB): split the capture",
            a.file.display()
        );
    }
    let text = std::fs::read_to_string(&a.file)
        .with_context(|| format!("reading {}", a.file.display()))?;
    let cap = parse_capture(&text).with_context(|| format!("{}", a.file.display()))?;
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
    let q_av = match (&a.q_av_ul_s, &a.balance) {
        (Some(q), None) => {
            if !(*q > 0.0 && *q <= 1e6) {
                bail!("--q-av-ul-s = {q} is out of range; allowed (0, 1e6]");
            }
            QavSource::Given(q * M3_PER_UL)
        }
        (None, Some(f)) => {
            let t =
                std::fs::read_to_string(f).with_context(|| format!("--balance {}", f.display()))?;
            let r = parse_balance_lines(
                &t,
                a.balance_start_s.unwrap_or(cap.t_s[0]),
                a.balance_interval_s,
            );
            if r.len() < 5 {
                bail!(
                    "--balance {}: {} readings; at least 5 are needed",
                    f.display(),
                    r.len()
                );
            }
            QavSource::Balance(r)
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
    };
    let imp = import(&cap, &spec).with_context(|| format!("importing {}", a.file.display()))?;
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
        if let Some(v) = cap.header_value(key) {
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
    rc.insert("phase_s".into(), imp.phase_s.to_string());
    rc.insert("phase_stderr_s".into(), imp.phase_stderr_s.to_string());
    let summary = write_recording(&a.output, &imp, rc, a.overwrite)?;
    let report = serde_json::json!({
        "output": a.output.display().to_string(),
        "scope_model": cap.header_value("Model"),
        "capture_samples": cap.t_s.len(),
        "sample_period_s": imp.sample_period_s,
        "phase_s": imp.phase_s,
        "phase_stderr_s": imp.phase_stderr_s,
        "phase_cycles": imp.phase_cycles,
        "phase_from": imp.phase_from,
        "cycles": summary.cycles,
        "q_av_balance_ul_s": summary.q_av_balance_ul_s,
        "q_rms_diff_ul_s": summary.q_rms_diff_ul_s,
    });
    if a.json {
        outln!("{report}");
    } else {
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
    }
    Ok(0)
}

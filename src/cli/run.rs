//! `pumpbench run`: drive the sequence on a unit (real or simulated), acquire, calibrate,
//! run the model live and record everything into one MCAP file.
//!
//! Exit codes: 0 completed, 1 error (nothing run, or the run failed), 2 bad command line,
//! 3 completed but incomplete (data dropped, the link lost and resumed, or no Q_av from
//! the --balance), 130 interrupted by SIGINT, 143 by SIGTERM or SIGHUP (the file is
//! finished first).

use crate::cli::{
    model::{pump_request, PumpArgs},
    status::StatusLine,
    usage::{usage, EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, EXIT_TERMINATED},
};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use pumpbench_analysis::run_figure::RunPicture;
use pumpbench_host_core::{
    core::Summary,
    events::{RunEvent, Subscriber},
    sequencer::SessionEnd,
};
use pumpbench_model::constants::{M3_PER_UL, PA_PER_KPA};
use pumpbench_record::recording::unix_ns_from_rfc3339;
use pumpbench_runtime::{
    link::{
        can::CanSpec,
        serial::{SerialSpec, DEFAULT_BAUD as SERIAL_DEFAULT_BAUD},
        LinkSpec,
    },
    plan::{execute, ClockKind, RunPlan},
    run_request::{plan_run, RunRequest},
};
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
    sync::{Arc, Mutex},
    time::Duration,
};
use tokio_util::sync::CancellationToken;

/// `run --help`'s headings.
const HEADING_UNIT: &str = "The unit and the link";
/// The pump and the drive (the flags `run` shares with `model`).
pub const HEADING_PUMP: &str = "The pump, the drive and the model";
const HEADING_ACQ: &str = "Acquisition and calibration";
const HEADING_SIM: &str = "The simulated unit (with --sim)";
const HEADING_REC: &str = "Recording";
const HEADING_OUT: &str = crate::cli::HEADING_OUTPUT;

/// `run --help` for the flags `run` shares with `model`: the material and geometry flags
/// describe the simulated pump's truth (a heading of their own), and `run` takes one p0
/// and one f (no `--sweep`).
pub fn adjust_help(cmd: clap::Command) -> clap::Command {
    let truth = [
        ("e_kpa", "Young modulus E, kPa"),
        ("eta_kpa_s", "PDMS viscosity η, kPa·s (0 = Hookean)"),
        ("nu", "Poisson ratio ν"),
        ("rho_kg_m3", "PDMS density ρ, kg/m³"),
        (
            "r_hyd_chamber_pa_s_per_mm3",
            "hydrodynamic resistance at the chamber, Pa·s/mm³",
        ),
        (
            "r_hyd_valve_pa_s_per_mm3",
            "hydrodynamic resistance at each valve, Pa·s/mm³",
        ),
        ("throttle_area_mm2", "throttle orifice cross-section S̃, mm²"),
        ("channel_height_um", "channel height z0, µm"),
    ];
    let mut cmd = cmd
        .mut_arg("p0_kpa", |a| {
            a.help("Supply pressure p0, kPa [default: 30, or the --config file's p0_kpa]")
                .long_help(None)
        })
        .mut_arg("freq_hz", |a| {
            a.help("Step rate f, Hz: one step lasts 1/f, a cycle 6/f [default: 3, or the --config file's freq_hz]")
                .long_help(None)
        });
    for (id, what) in truth {
        cmd = cmd.mut_arg(id, |a| {
            a.help(format!(
                "The simulated pump's true {what}; the live model keeps the nominal pump [default: the preset's]"
            ))
            .long_help(None)
            .help_heading(HEADING_SIM)
        });
    }
    cmd
}

/// `--sim-clock`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum)]
pub enum SimClock {
    /// The wall clock.
    #[default]
    Real,
    /// A virtual clock, as fast as the CPU allows (with --sim only).
    Virtual,
}

/// Arguments of `pumpbench run`.
#[derive(Debug, Args)]
#[command(group(clap::ArgGroup::new("link").required(true).args(["sim", "serial", "can"])))]
pub struct RunArgs {
    /// Use the built-in simulated unit (in memory).
    #[arg(long, help_heading = HEADING_UNIT)]
    pub sim: bool,
    /// Serial port of a real unit, `PORT[@BAUD]` (default 921600 baud).
    #[arg(long, help_heading = HEADING_UNIT)]
    pub serial: Option<String>,
    /// CAN interface of a real unit, `IFACE` or `slcan:PORT[@BAUD]`.
    #[arg(long, help_heading = HEADING_UNIT)]
    pub can: Option<String>,
    // The order of the fields is the order of the headings in `run --help`.
    /// Pump, p0, f, model and (with --sim) truth overrides, as for `pumpbench model`.
    #[command(flatten, next_help_heading = HEADING_PUMP)]
    pub model: PumpArgs,
    /// A flow-rate setpoint, µL/s: f chosen at p0 from the nominal model, then trimmed
    /// from the balance's Q_av (PI on f) in segments until --duration.
    #[arg(long, value_name = "Q", allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub target_q_ul_s: Option<f64>,
    /// An experiment plan (TOML): segments at other p0 and f (grid and list sweeps), run
    /// back to back into one recording without a new zero reading; its length is the plan's.
    #[arg(long, value_name = "PLAN.toml", help_heading = HEADING_ACQ)]
    pub plan: Option<PathBuf>,
    /// Run length after the warm-up edge, seconds (`30`, `30s`, `2min`, `24h`); default: until Ctrl-C.
    #[arg(long, value_parser = parse_duration, help_heading = HEADING_ACQ)]
    pub duration: Option<Duration>,
    /// MCAP file to write (default: a timestamped name under ./recordings-out/).
    #[arg(long, help_heading = HEADING_REC)]
    pub output: Option<PathBuf>,
    /// Overwrite the output file if it exists.
    #[arg(long, help_heading = HEADING_REC)]
    pub overwrite: bool,
    /// Q_av measured by hand, µL/s (instead of the balance).
    #[arg(long, allow_negative_numbers = true, help_heading = HEADING_UNIT)]
    pub q_av_ul_s: Option<f64>,
    /// Sample rate of the unit's ADC, Hz.
    #[arg(long, default_value_t = RunRequest::DEFAULT_SAMPLE_RATE_HZ, help_heading = HEADING_ACQ)]
    pub sample_rate_hz: u32,
    /// Resolution of the unit's ADC counts, bits (8–16): the unit must report the same in
    /// its HelloReply, or the run is refused. With --sim, the simulated unit's ADC too.
    #[arg(
        long,
        default_value_t = RunRequest::DEFAULT_ADC_BITS,
        value_name = "BITS",
        allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub adc_bits: i64,
    /// Full scale of the unit's ADC, V (V = counts · V_ref / (2^bits − 1)); the supply of
    /// the ratiometric sensors. Not on the wire: recorded with the run.
    #[arg(
        long,
        default_value_t = RunRequest::DEFAULT_ADC_VREF_V,
        value_name = "V",
        allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub adc_vref_v: f64,
    /// Pressure limit the unit enforces, kPa.
    #[arg(long, default_value_t = RunRequest::DEFAULT_PRESSURE_LIMIT_PA / PA_PER_KPA, allow_negative_numbers = true, help_heading = HEADING_PUMP)]
    pub pressure_limit_kpa: f64,
    /// With --sim: a TOML file (as for --config) with the simulated pump's true parameters.
    #[arg(long, help_heading = HEADING_SIM)]
    pub truth: Option<PathBuf>,
    /// With --sim: noise on every ADC input, V (RMS) [default: 0.002].
    #[arg(long, allow_negative_numbers = true, help_heading = HEADING_SIM)]
    pub noise_v: Option<f64>,
    /// With --sim: seed of the simulated unit's and balance's noise [default: 1].
    #[arg(long, help_heading = HEADING_SIM)]
    pub seed: Option<u64>,
    /// The k of Q = ΔP·Q_av/((1/(k·T))∫ΔP dt): the paper's open connection scheme has 2;
    /// the simulated unit's sensors see the whole outlet flow, so --sim defaults to 1.
    #[arg(long, allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub mean_factor: Option<f64>,
    /// With --sim: the unit drops every N-th frame it sends (fault injection).
    #[arg(long, help_heading = HEADING_SIM)]
    pub sim_drop_every: Option<u64>,
    /// With --sim: the unit corrupts every N-th frame it sends (fault injection).
    #[arg(long, help_heading = HEADING_SIM)]
    pub sim_corrupt_every: Option<u64>,
    /// With --sim: the unit's link goes silent S seconds after the unit starts (unit time;
    /// fault injection: a lost link).
    #[arg(long, value_name = "S", help_heading = HEADING_SIM)]
    pub sim_unplug_after_s: Option<f64>,
    /// OHAUS balance on a serial port, `PORT[@BAUD]` (default 9600): Q_av from its readings.
    #[arg(long, help_heading = HEADING_UNIT)]
    pub balance: Option<String>,
    /// The live view (`--live`, `--live-control`, `--foxglove`).
    #[command(flatten)]
    pub live: crate::cli::live::LiveArgs,
    /// After the run, draw Q(t) measured vs model and the line pressures (.svg or .png).
    #[arg(long, help_heading = HEADING_OUT)]
    pub plot: Option<PathBuf>,
    /// Zero reading before the run (lines vented), s; 0 keeps the configured offsets.
    #[arg(long, default_value_t = RunRequest::DEFAULT_ZERO_S, allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub zero_s: f64,
    /// After losing a serial or CAN link, keep trying to reopen it (waits from 0.1 s
    /// doubling to 2 s) for this long, s; 0 ends the run at the loss.
    #[arg(long, default_value_t = RunRequest::DEFAULT_RECONNECT_TIMEOUT_S, allow_negative_numbers = true, help_heading = HEADING_UNIT)]
    pub reconnect_timeout_s: f64,
    /// No status line and no info lines (warnings and errors are still printed).
    #[arg(long, help_heading = HEADING_OUT)]
    pub quiet: bool,
    /// Print a JSON summary at the end.
    #[arg(long, help_heading = HEADING_OUT)]
    pub json: bool,
    /// With --sim: `real` (default) or `virtual` (the simulated unit, the balance and the
    /// host on a virtual clock, as fast as the CPU allows; same --seed, same data).
    #[arg(long, value_enum, default_value_t = SimClock::Real, help_heading = HEADING_SIM)]
    pub sim_clock: SimClock,
    /// The run's start on the wall clock (RFC 3339, e.g. 2026-12-15T09:30:00Z); only with
    /// --sim-clock virtual (default: the real start).
    #[arg(long, help_heading = HEADING_SIM)]
    pub start_time: Option<String>,
    /// Lab metadata recorded in run_config.meta, `KEY=VALUE` (repeatable: operator,
    /// sample, chip, …).
    #[arg(long = "meta", value_name = "KEY=VALUE", help_heading = HEADING_REC)]
    pub meta: Vec<String>,
    /// A note recorded in run_config.note.
    #[arg(long, help_heading = HEADING_REC)]
    pub note: Option<String>,
    /// Long runs: split recordings and the disk-space check.
    #[command(flatten, next_help_heading = HEADING_REC)]
    pub long: crate::cli::run_long::LongRunArgs,
}

/// Parses `30`, `30s`, `1.5min`, `500ms`, `24h`.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let t = s.trim();
    let (num, scale) = if let Some(x) = t.strip_suffix("min") {
        (x, 60.0)
    } else if let Some(x) = t.strip_suffix('h') {
        (x, 3600.0)
    } else if let Some(x) = t.strip_suffix("ms") {
        (x, 1e-3)
    } else if let Some(x) = t.strip_suffix('s') {
        (x, 1.0)
    } else {
        (t, 1.0)
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: expected seconds, e.g. 30, 30s, 2min or 1.5h"))?;
    let secs = v * scale;
    if !(secs > 0.0 && secs <= 7.0 * 86400.0) {
        return Err(format!("`{s}`: allowed (0 s, 7 days]"));
    }
    Ok(Duration::from_secs_f64(secs))
}

/// The link `--sim`, `--serial` or `--can` names.
fn link_spec(a: &RunArgs) -> Result<LinkSpec> {
    if a.sim {
        Ok(LinkSpec::Memory)
    } else {
        real_link_spec(a.serial.as_deref(), a.can.as_deref())
    }
}

/// The real unit's link named by `--serial PORT[@BAUD]` or `--can IFACE|slcan:PORT[@BAUD]`
/// (shared by `run` and `conformance`).
pub(crate) fn real_link_spec(serial: Option<&str>, can: Option<&str>) -> Result<LinkSpec> {
    if let Some(s) = serial {
        Ok(LinkSpec::Serial(
            SerialSpec::parse_with_default(s, SERIAL_DEFAULT_BAUD)
                .map_err(|e| anyhow::anyhow!("--serial {s}: {e}"))?,
        ))
    } else if let Some(c) = can {
        Ok(LinkSpec::Can(
            c.parse::<CanSpec>()
                .map_err(|e| anyhow::anyhow!("--can {c}: {e}"))?,
        ))
    } else {
        bail!("give one of --sim, --serial PORT[@BAUD], --can IFACE|slcan:PORT");
    }
}

/// `--meta KEY=VALUE` pairs.
fn parse_meta(items: &[String]) -> Result<BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    for item in items {
        let Some((k, v)) = item.split_once('=') else {
            bail!("--meta {item}: expected KEY=VALUE (e.g. --meta operator=ada)");
        };
        let k = k.trim();
        if k.is_empty() || k.len() > 64 || v.len() > 4096 {
            bail!("--meta {item}: the key must have 1 to 64 characters and the value at most 4096");
        }
        if out.insert(k.to_string(), v.to_string()).is_some() {
            bail!("--meta {k}: given twice");
        }
    }
    Ok(out)
}

/// The run's request from the flags: the flags' units converted to SI, the link, the
/// balance's port, the start time and the metadata parsed (the checks and the defaults
/// are the library's, `pumpbench_runtime::run_request`).
fn request(a: &RunArgs) -> Result<RunRequest> {
    let m = &a.model;
    if m.p0_kpa.len() > 1 || m.freq_hz.len() > 1 {
        bail!("--p0-kpa and --freq-hz take one value each for `run`");
    }
    let mut r = RunRequest::default();
    r.link = link_spec(a)?;
    r.pump = pump_request(m);
    r.p0_pa = m.p0_kpa.first().map(|v| v * PA_PER_KPA);
    r.freq_hz = m.freq_hz.first().copied();
    r.target_q_m3_s = a.target_q_ul_s.map(|q| q * M3_PER_UL);
    r.plan.clone_from(&a.plan);
    r.duration = a.duration;
    r.output.clone_from(&a.output);
    r.overwrite = a.overwrite;
    r.q_av_m3_s = a.q_av_ul_s.map(|q| q * M3_PER_UL);
    r.sample_rate_hz = a.sample_rate_hz;
    r.adc_bits = a.adc_bits;
    r.adc_vref_v = a.adc_vref_v;
    r.pressure_limit_pa = a.pressure_limit_kpa * PA_PER_KPA;
    r.truth.clone_from(&a.truth);
    r.noise_v = a.noise_v;
    r.seed = a.seed;
    r.mean_factor = a.mean_factor;
    r.sim_drop_every = a.sim_drop_every;
    r.sim_corrupt_every = a.sim_corrupt_every;
    r.sim_unplug_after_s = a.sim_unplug_after_s;
    r.balance = a
        .balance
        .as_deref()
        .map(|port| {
            SerialSpec::parse_with_default(port, pumpbench_runtime::balance_port::DEFAULT_BAUD_RATE)
                .map_err(|e| anyhow::anyhow!("--balance {port}: {e}"))
        })
        .transpose()?;
    r.zero_s = a.zero_s;
    r.reconnect_timeout_s = a.reconnect_timeout_s;
    r.clock = match a.sim_clock {
        SimClock::Real => ClockKind::Real,
        SimClock::Virtual => ClockKind::Virtual,
    };
    r.start_time_unix_ns = a
        .start_time
        .as_deref()
        .map(|t| {
            unix_ns_from_rfc3339(t).with_context(|| {
                format!("--start-time {t}: expected an RFC 3339 time after 1970, e.g. 2026-12-15T09:30:00Z")
            })
        })
        .transpose()?;
    r.meta = parse_meta(&a.meta)?;
    r.note.clone_from(&a.note);
    r.cli_args = std::env::args().collect::<Vec<_>>().join(" ");
    r.split = a.long.split_policy();
    r.disk_margin_bytes = a.long.disk_margin_bytes();
    Ok(r)
}

/// Turns the flags into a validated plan (nothing is opened or written here); says the
/// setpoint's feed-forward f unless `--quiet`.
pub fn plan(a: &RunArgs) -> Result<RunPlan> {
    let planned = plan_run(&request(a)?)?;
    if let (Some(c), Some(q_ul_s), false) = (planned.setpoint, a.target_q_ul_s, a.quiet) {
        eprintln!(
            "setpoint Q_av = {q_ul_s} µL/s at p0 = {} kPa: f = {:.4} Hz from the nominal model (Q_av there {:.4} µL/s), trimmed every {} cycles from the balance",
            c.p0_pa / 1e3,
            c.freq_hz,
            c.q_model_m3_s / M3_PER_UL,
            c.trim_cycles
        );
    }
    Ok(planned.plan)
}

/// The signal that stopped a run (its exit code is 128 + the number).
/// Every signal cancels `cancel` (the run: Stop → Vent → finish the file) and `hurry`
/// (the live servers' last waits after the run); a second one exits at once.
pub(super) fn listen_for_signals(
    cancel: CancellationToken,
    hurry: CancellationToken,
) -> std::sync::Arc<std::sync::atomic::AtomicI32> {
    use std::sync::atomic::{AtomicI32, Ordering};
    let got = std::sync::Arc::new(AtomicI32::new(0));
    let flag = got.clone();
    // A small runtime of its own, so that the run's clock (real or virtual) is not involved.
    // The handlers are installed before this returns, so that a signal at any later
    // moment stops the run cleanly.
    use tokio::signal::unix::{signal, SignalKind};
    let Ok(rt) = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .build()
    else {
        return got;
    };
    let handlers = {
        let _in = rt.enter();
        (
            signal(SignalKind::interrupt()),
            signal(SignalKind::terminate()),
            signal(SignalKind::hangup()),
        )
    };
    let (Ok(mut int), Ok(mut term), Ok(mut hup)) = handlers else {
        return got;
    };
    std::thread::spawn(move || {
        rt.block_on(async move {
            loop {
                let n = tokio::select! {
                    _ = int.recv() => 2,
                    _ = term.recv() => 15,
                    _ = hup.recv() => 1,
                };
                if flag.swap(n, Ordering::SeqCst) != 0 {
                    // A second signal during the stop: exit now, with the file as flushed.
                    eprintln!("\nsecond signal: exiting at once; the recording is valid up to its last flushed chunk");
                    std::process::exit(if n == 2 { 130 } else { 143 });
                }
                cancel.cancel();
                hurry.cancel();
            }
        });
    });
    got
}

/// Runs `pumpbench run`; returns the process exit code.
pub fn run(a: RunArgs) -> Result<u8> {
    let plan = usage(plan(&a))?;
    let output = plan.first_file();
    usage(check_outputs(&a, &plan, &output))?;
    crate::cli::live::check(
        &a.live,
        plan.core.drive.sequence.len(),
        plan.core.drive.freq_hz,
    )
    .map_err(|e| anyhow::Error::new(crate::cli::usage::UsageError::from(e)))?;
    create_output_folder(&output)?;
    let picture = Arc::new(Mutex::new(RunPicture::new(
        plan.core.drive.sequence.len() as f64 / plan.core.drive.freq_hz,
    )));
    let plot_title = plot_title(&plan, &output);
    let mut subscribers: Vec<Box<dyn Subscriber>> = vec![Box::new(StatusLine::start(a.quiet))];
    if a.plot.is_some() {
        // The last cycles, the whole run's envelope and Q_av per cycle: memory bounded
        // whatever the run's length.
        subscribers.push(Box::new(PictureSubscriber(picture.clone())));
    }
    let cancel = CancellationToken::new();
    let title = output.display().to_string();
    let (live, live_subscribers) = crate::cli::live::start_for_run(
        &a.live,
        &crate::cli::live::RunLive {
            steps: plan.core.drive.sequence.len(),
            freq_hz: plan.core.drive.freq_hz,
            title: &title,
            settings: &plan.metadata.run_config,
        },
        &cancel,
    )?;
    subscribers.extend(live_subscribers);
    let hurry = CancellationToken::new();
    let signal = listen_for_signals(cancel.clone(), hurry.clone());
    let report = execute(plan, subscribers, cancel)?;
    // A signal after the run ended (while the live servers finish) only cuts their waits
    // short: the run completed, and its exit code says so.
    let sig = signal.load(std::sync::atomic::Ordering::SeqCst);
    live.finish(&hurry);
    let mut summary: Summary = report.summary;
    if let Some(e) = &report.unit_error {
        eprintln!("simulated unit: {e}");
    }
    if let (Err(e), SessionEnd::RecorderFailed(_)) = (&report.closed, &report.end) {
        // The run was stopped for it: the summary so far, then the error.
        print_result(&summary, a.json)?;
        let cause = report
            .recorder_stats
            .first_error
            .clone()
            .unwrap_or_else(|| e.to_string());
        bail!(
            "writing {} failed after {} bytes: {cause}; the run was stopped and the lines vented. What was flushed before the failure stays in the file (`pumpbench replay` reads an unfinished file up to its last whole chunk)",
            output.display(),
            report.recorder_stats.bytes_written
        );
    }
    report
        .closed
        .with_context(|| format!("finishing {}", output.display()))?;
    summary.output = output.display().to_string();
    print_result(&summary, a.json)?;
    if let Some(plot) = &a.plot {
        let picture = picture.lock().unwrap_or_else(|p| p.into_inner());
        pumpbench_analysis::run_figure::draw_run(plot, &plot_title, &picture, true)
            .with_context(|| format!("writing {}", plot.display()))?;
        if !a.json {
            outln!("plot            {}", plot.display());
        }
    }
    let cancelled = matches!(report.end, SessionEnd::Cancelled);
    match report.end {
        SessionEnd::Completed | SessionEnd::Cancelled => {}
        SessionEnd::LinkLost(e) => bail!(
            "link lost: {e} (the recording {} is valid up to here)",
            summary.output
        ),
        SessionEnd::UnitRefused(e) => bail!("{e}"),
        SessionEnd::RecorderFailed(e) => bail!("writing {}: {e}", summary.output),
    }
    Ok(match sig {
        2 => EXIT_INTERRUPTED,
        n if n > 0 => EXIT_TERMINATED,
        // No signal: Stop or Vent on the live page cancelled the run.
        _ if cancelled => EXIT_INTERRUPTED,
        _ if summary.dropped > 0 || summary.gaps > 0 => EXIT_INCOMPLETE,
        _ if a.balance.is_some() && summary.q_av_balance_ul_s.is_none() => EXIT_INCOMPLETE,
        _ => EXIT_OK,
    })
}

/// The outputs, before anything is opened: not an input, not a folder, not replaced
/// without `--overwrite`.
fn check_outputs(a: &RunArgs, plan: &RunPlan, output: &Path) -> Result<()> {
    crate::cli::paths::refuse_clashes(
        &[("--truth", a.truth.as_deref().unwrap_or(Path::new("")))],
        &[("--output", Some(output)), ("--plot", a.plot.as_deref())],
    )?;
    for (flag, path) in [("--output", Some(output)), ("--plot", a.plot.as_deref())] {
        let Some(p) = path else { continue };
        if p.is_dir() {
            bail!(
                "{flag} {} is a folder; give a file name in it, e.g. {}",
                p.display(),
                p.join(if flag == "--plot" {
                    "plot.png"
                } else {
                    "run.mcap"
                })
                .display()
            );
        }
        if p.exists() && !a.overwrite {
            bail!(
                "{flag} {} already exists (give --overwrite to replace it)",
                p.display()
            );
        }
    }
    if let Some(p) = &a.plot {
        crate::cli::plot::check_extension("--plot", p)?;
    }
    if plan.split.every_s.is_some() || plan.split.size_bytes.is_some() {
        // The parts' names: a folder there would stop the run at the split.
        let p0 = &plan.output;
        if p0.is_dir() {
            bail!(
                "--output {} is a folder; give the split set's name in it, e.g. {}",
                p0.display(),
                p0.join("run.mcap").display()
            );
        }
    }
    Ok(())
}

/// Creates the recording's missing folders: the first thing a run writes, so that a folder
/// that cannot be made is said as such (not as a lack of free space where it would go).
fn create_output_folder(output: &Path) -> Result<()> {
    let Some(dir) = output.parent().filter(|d| !d.as_os_str().is_empty()) else {
        return Ok(());
    };
    if dir.is_dir() {
        return Ok(());
    }
    std::fs::create_dir_all(dir).with_context(|| {
        format!(
            "--output {}: cannot create the folder {}",
            output.display(),
            dir.display()
        )
    })
}

fn print_result(s: &Summary, json: bool) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if json {
        writeln!(out, "{}", serde_json::to_string(s)?).context("writing to standard output")?;
    } else {
        write_summary(&mut out, s).context("writing to standard output")?;
    }
    out.flush().context("writing the summary to stdout")?;
    Ok(())
}

/// Feeds the run's events to the picture `run --plot` draws.
struct PictureSubscriber(Arc<Mutex<RunPicture>>);

impl Subscriber for PictureSubscriber {
    fn on_event(&mut self, _log_time: pumpbench_host_core::Nanos, ev: &RunEvent) {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .on_event(ev);
    }
}

/// The picture's title: the recording's file name (not its path), the pump and the drive.
fn plot_title(plan: &RunPlan, output: &Path) -> String {
    let name = output
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    format!(
        "{name}: pump {}, p0 = {} kPa, f = {} Hz",
        plan.core.pump.name,
        plan.core.drive.p0_pa * 1e-3,
        plan.core.drive.freq_hz
    )
}

/// Prints the summary for a person.
pub fn print_summary(s: &Summary) -> Result<()> {
    let mut out = std::io::stdout().lock();
    write_summary(&mut out, s).context("writing to standard output")
}

/// Writes the summary for a person.
pub fn write_summary(out: &mut impl std::io::Write, s: &Summary) -> std::io::Result<()> {
    let f = |x: Option<f64>| x.map_or("—".to_string(), |v| significant(v, 4));
    writeln!(out, "recording       {}", s.output)?;
    writeln!(
        out,
        "duration        {:.2} s, {} whole cycles, {} samples, {} dropped, {} CRC errors",
        s.duration_s, s.cycles, s.samples, s.dropped, s.crc_errors
    )?;
    let source = s.q_av_source.as_deref().unwrap_or("balance");
    writeln!(
        out,
        "Q_av {source:<10} {} ± {} µL/s{}",
        f(s.q_av_balance_ul_s),
        s.q_av_balance_stderr_ul_s
            .map_or("—".to_string(), |v| significant(v, 2)),
        match source {
            "given" => " (given by hand)",
            "imported" => " (given to import)",
            _ => "",
        }
    )?;
    writeln!(
        out,
        "Q_av measured   {} µL/s (calibrated Q(t) over whole steady cycles)",
        f(s.q_av_measured_ul_s)
    )?;
    writeln!(
        out,
        "Q_av model      {} µL/s (live model, nominal parameters)",
        f(s.q_av_model_ul_s)
    )?;
    writeln!(out, "RMS(Q − model)  {} µL/s", f(s.q_rms_diff_ul_s))?;
    if s.gaps > 0 {
        writeln!(
            out,
            "link gaps       {} ({:.2} s without data; the cycles they touch are left out)",
            s.gaps, s.gap_s
        )?;
    }
    if let Some(note) = &s.q_av_note {
        writeln!(out, "note            {note}")?;
    }
    if let Some(e) = s.setpoint_error_fraction {
        writeln!(
            out,
            "setpoint        last trim error {:+.2} %; {}",
            100.0 * e,
            match (s.setpoint_settled_s, s.setpoint_settled_cycles) {
                (Some(t), Some(c)) => format!("within ±2 % at {t:.1} s, after {c} whole cycles"),
                _ => "not within ±2 %".to_string(),
            }
        )?;
    }
    write_segments(out, s)
}

/// A plan's segments: one row each (the Q_av figures above are the last segment's).
fn write_segments(out: &mut impl std::io::Write, s: &Summary) -> std::io::Result<()> {
    let Some(planned) = s.segments_planned else {
        return Ok(());
    };
    use pumpbench_host_core::topics::SegmentStatus;
    let done = s
        .segments
        .iter()
        .filter(|r| r.status == SegmentStatus::Completed)
        .count();
    let started = s
        .segments
        .iter()
        .filter(|r| r.status != SegmentStatus::NotStarted)
        .count();
    writeln!(
        out,
        "segments        {done} of {planned} completed ({started} started; the Q_av lines above are the last segment's)",
    )?;
    let t = |v: f64| {
        if v.is_finite() {
            format!("{v:.2}")
        } else {
            "—".to_string()
        }
    };
    let f = |x: Option<f64>| x.map_or("—".to_string(), |v| significant(v, 4));
    writeln!(
        out,
        "  {:>3} {:>7} {:>6} {:>9} {:>9} {:>6} {:>11} {:>9} {:>9} {:>9} {:>9}  status",
        "#",
        "p0_kPa",
        "f_Hz",
        "t_start_s",
        "t_end_s",
        "cycles",
        "Q_bal_µL/s",
        "±_µL/s",
        "Q_meas",
        "Q_model",
        "RMS"
    )?;
    for r in &s.segments {
        writeln!(
            out,
            "  {:>3} {:>7} {:>6} {:>9} {:>9} {:>6} {:>11} {:>9} {:>9} {:>9} {:>9}  {}",
            r.index,
            significant(r.p0_kpa, 4),
            significant(r.f_hz, 4),
            t(r.t_start_s),
            t(r.t_end_s),
            format!("{}/{}", r.cycles, r.cycles_planned),
            f(r.q_av_balance_ul_s),
            r.q_av_balance_stderr_ul_s
                .map_or("—".to_string(), |v| significant(v, 2)),
            f(r.q_av_measured_ul_s),
            f(r.q_av_model_ul_s),
            f(r.q_rms_diff_ul_s),
            r.status.name()
        )?;
    }
    Ok(())
}

/// `v` with `digits` significant digits (`0.6021`, `0.0000032`, `1.2e-12`): a small
/// standard error never reads `0.0000`.
pub fn significant(v: f64, digits: usize) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let magnitude = v.abs().log10().floor() as i64;
    let decimals = digits as i64 - 1 - magnitude;
    if !(-1..=9).contains(&decimals) && magnitude.abs() > 5 {
        format!("{:.*e}", digits.saturating_sub(1), v)
    } else {
        format!("{:.*}", decimals.max(0) as usize, v)
    }
}

#[cfg(test)]
mod summary_tests {
    use super::*;

    #[test]
    fn figures_keep_their_significant_digits() {
        assert_eq!(significant(0.602_14, 4), "0.6021");
        assert_eq!(significant(3.2e-6, 2), "0.0000032");
        assert_eq!(significant(1.234e-12, 2), "1.2e-12");
        assert_eq!(significant(12.345, 4), "12.35");
        assert_eq!(significant(12_345.6, 4), "12346");
        assert_eq!(significant(0.0, 4), "0");
        let s = Summary {
            q_av_balance_ul_s: Some(0.602_1),
            q_av_balance_stderr_ul_s: Some(0.000_003_1),
            ..Summary::default()
        };
        let mut out = Vec::new();
        write_summary(&mut out, &s).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.contains("Q_av balance    0.6021 ± 0.0000031 µL/s"),
            "{text}"
        );
        assert!(!text.contains("0.0000 "), "{text}");
    }
}

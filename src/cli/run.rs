//! `pumpbench run`: drive the sequence on a unit (real or simulated), acquire, calibrate,
//! run the model live and record everything into one MCAP file.
//!
//! Exit codes: 0 completed, 1 error (nothing run, or the run failed), 2 bad command line,
//! 3 completed but incomplete (data dropped, the link lost and resumed, or no Q_av from
//! the --balance), 130 interrupted by SIGINT, 143 by SIGTERM or SIGHUP (the file is
//! finished first).

use crate::cli::{
    model::{build_config, PumpArgs},
    status::StatusLine,
    usage::{usage, EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, EXIT_TERMINATED},
};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use firmware_protocol::{ChannelMask, UnitConfig};
use pumpbench_analysis::run_figure::RunPicture;
use pumpbench_bench::sensor::CHANNELS;
use pumpbench_host_core::{
    core::{CoreConfig, QavMode, SegmentConfig, Summary},
    events::{RunEvent, Subscriber},
    sequencer::{ReconnectPolicy, SegmentSettings, SequencerConfig, SessionEnd},
    signal::{calib::CalibratorSettings, chain::SensorChainSettings},
    table::{line_states, unit_table},
};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{ConfigFile, Preset, Pump},
    sequence::Sequence,
};
use pumpbench_record::{recording::unix_ns_from_rfc3339, RecorderOptions, RunMetadata};
use pumpbench_runtime::{
    balances::SimBalance,
    link::{
        can::CanSpec,
        serial::{SerialSpec, DEFAULT_BAUD as SERIAL_DEFAULT_BAUD},
        LinkSpec,
    },
    plan::{execute, BalancePlan, ClockKind, RunOptions, RunPlan},
};
use pumpbench_unit::UnitSettings;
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
    #[arg(long, default_value_t = 1000, help_heading = HEADING_ACQ)]
    pub sample_rate_hz: u32,
    /// Resolution of the unit's ADC counts, bits (8–16): the unit must report the same in
    /// its HelloReply, or the run is refused. With --sim, the simulated unit's ADC too.
    #[arg(
        long,
        default_value_t = 12,
        value_name = "BITS",
        allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub adc_bits: i64,
    /// Full scale of the unit's ADC, V (V = counts · V_ref / (2^bits − 1)); the supply of
    /// the ratiometric sensors. Not on the wire: recorded with the run.
    #[arg(
        long,
        default_value_t = 5.0,
        value_name = "V",
        allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub adc_vref_v: f64,
    /// Pressure limit the unit enforces, kPa.
    #[arg(long, default_value_t = 80.0, allow_negative_numbers = true, help_heading = HEADING_PUMP)]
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
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true, help_heading = HEADING_ACQ)]
    pub zero_s: f64,
    /// After losing a serial or CAN link, keep trying to reopen it (waits from 0.1 s
    /// doubling to 2 s) for this long, s; 0 ends the run at the loss.
    #[arg(long, default_value_t = 60.0, allow_negative_numbers = true, help_heading = HEADING_UNIT)]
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

/// `--truth` describes the simulated pump only: keys for the drive or the model options
/// would be ignored there, so they are refused.
fn refuse_non_pump_keys(file: &ConfigFile, path: &Path) -> Result<()> {
    let m = &file.model;
    let found = [
        ("p0_kpa", file.p0_kpa.is_some()),
        ("freq_hz", file.freq_hz.is_some()),
        ("[sequence]", file.sequence.is_some()),
        (
            "[model]",
            m.modes.is_some()
                || m.ln.is_some()
                || m.flow_area.is_some()
                || m.viscous_poisson.is_some(),
        ),
    ];
    if let Some((key, _)) = found.iter().find(|(_, f)| *f) {
        bail!(
            "--truth {}: `{key}` does not describe the pump (the truth file takes `pump` and the [material], [valve1], [chamber], [valve2], [channel] and [pneumatics] tables); give it with --config or the flags",
            path.display()
        );
    }
    Ok(())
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

fn default_output() -> PathBuf {
    let secs = pumpbench_host_core::Nanos::now_unix().0 / 1_000_000_000;
    PathBuf::from("recordings-out").join(format!("run-{secs}.mcap"))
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

/// Flags that do not apply to the link, or contradict each other: refused, naming both.
fn refuse_conflicts(a: &RunArgs) -> Result<()> {
    let link = if a.sim {
        "--sim"
    } else if a.serial.is_some() {
        "--serial"
    } else {
        "--can"
    };
    if !a.sim {
        let m = &a.model;
        let sim_only: [(&str, bool); 16] = [
            ("--truth", a.truth.is_some()),
            ("--sim-unplug-after-s", a.sim_unplug_after_s.is_some()),
            ("--noise-v", a.noise_v.is_some()),
            ("--seed", a.seed.is_some()),
            ("--sim-drop-every", a.sim_drop_every.is_some()),
            ("--sim-corrupt-every", a.sim_corrupt_every.is_some()),
            ("--e-kpa", m.e_kpa.is_some()),
            ("--eta-kpa-s", m.eta_kpa_s.is_some()),
            ("--nu", m.nu.is_some()),
            ("--rho-kg-m3", m.rho_kg_m3.is_some()),
            (
                "--r-hyd-chamber-pa-s-per-mm3",
                m.r_hyd_chamber_pa_s_per_mm3.is_some(),
            ),
            (
                "--r-hyd-valve-pa-s-per-mm3",
                m.r_hyd_valve_pa_s_per_mm3.is_some(),
            ),
            ("--throttle-area-mm2", m.throttle_area_mm2.is_some()),
            ("--channel-height-um", m.channel_height_um.is_some()),
            ("--sim-clock", a.sim_clock != SimClock::Real),
            ("--start-time", a.start_time.is_some()),
        ];
        if let Some((flag, _)) = sim_only.iter().find(|(_, given)| *given) {
            let why = match *flag {
                "--truth" | "--e-kpa" | "--eta-kpa-s" | "--nu" | "--rho-kg-m3"
                | "--r-hyd-chamber-pa-s-per-mm3" | "--r-hyd-valve-pa-s-per-mm3"
                | "--throttle-area-mm2" | "--channel-height-um" => {
                    "it describes the simulated pump's truth, which a real unit's pump does not take; give the host's nominal pump with --pump or --config FILE"
                }
                "--sim-clock" => "a real unit runs on the wall clock",
                "--start-time" => "a real run starts when it starts",
                _ => "it configures the simulated unit",
            };
            bail!("{flag} goes with --sim, not with {link}: {why}");
        }
        if a.q_av_ul_s.is_none() && a.balance.is_none() {
            bail!("with a real unit give --q-av-ul-s (Q_av measured by hand) or --balance PORT (an OHAUS balance)");
        }
        if a.mean_factor.is_none() {
            bail!("with {link} give --mean-factor K, the k of the calibration Q = k·ΔP·Q_av/∫ΔP: 2 for the paper's open connection scheme, 1 when the sensors see the whole outlet flow (as `pumpbench sim-unit`'s do); the host cannot tell which from the unit");
        }
    }
    if a.sim && a.balance.is_some() {
        bail!("--balance does not go with --sim: the simulated unit comes with a simulated balance (give --q-av-ul-s to replace it)");
    }
    if a.balance.is_some() && a.q_av_ul_s.is_some() {
        bail!("--balance and --q-av-ul-s both give Q_av; keep one");
    }
    if let Some(q) = a.q_av_ul_s {
        if !(q > 0.0 && q <= 1000.0) {
            bail!("--q-av-ul-s = {q} is out of range; allowed (0, 1000] µL/s");
        }
    }
    if let Some(v) = a.noise_v {
        if !(0.0..=1.0).contains(&v) {
            bail!("--noise-v = {v} is out of range; allowed [0, 1] V");
        }
    }
    for (flag, n) in [
        ("--sim-drop-every", a.sim_drop_every),
        ("--sim-corrupt-every", a.sim_corrupt_every),
    ] {
        if n == Some(0) {
            bail!("{flag} = 0 is out of range; allowed [1, 2^64)");
        }
    }
    if let Some(s) = a.sim_unplug_after_s {
        if !(s.is_finite() && (0.0..=7.0 * 86_400.0).contains(&s)) {
            bail!("--sim-unplug-after-s = {s} is out of range; allowed [0, 604800] s");
        }
    }
    if !(a.pressure_limit_kpa > 0.0 && a.pressure_limit_kpa <= 1000.0) {
        bail!(
            "--pressure-limit-kpa = {} is out of range; allowed (0, 1000]",
            a.pressure_limit_kpa
        );
    }
    if !(1..=100_000).contains(&a.sample_rate_hz) {
        bail!(
            "--sample-rate-hz = {} is out of range; allowed [1, 100000]",
            a.sample_rate_hz
        );
    }
    Ok(())
}

/// A run must be able to measure: steps of a few samples, and (with --duration) the
/// warm-up plus two whole cycles.
fn refuse_unmeasurable(
    a: &RunArgs,
    duration: Option<Duration>,
    freq_hz: f64,
    steps: usize,
) -> Result<()> {
    const MIN_SAMPLES_PER_STEP: f64 = 5.0;
    let per_step = f64::from(a.sample_rate_hz) / freq_hz;
    if per_step < MIN_SAMPLES_PER_STEP {
        bail!(
            "--freq-hz {freq_hz} at --sample-rate-hz {}: {per_step:.2} samples per step; at least {MIN_SAMPLES_PER_STEP} are needed to see a step (lower --freq-hz or raise --sample-rate-hz)",
            a.sample_rate_hz
        );
    }
    if let Some(d) = duration {
        let cycle_s = steps as f64 / freq_hz;
        let min_s = 3.0 * cycle_s;
        if d.as_secs_f64() < min_s - 1e-9 {
            bail!(
                "--duration {} s is shorter than the warm-up cycle plus two whole cycles ({min_s} s at {freq_hz} Hz with {steps} steps): nothing steady could be measured",
                d.as_secs_f64()
            );
        }
    }
    Ok(())
}

/// The checks every drive of a run takes (a single run's, and every segment of a plan):
/// the drive's ranges, the samples per step, the warm-up and two cycles within
/// `duration`, p0 within the pressure limit, the table on the wire.
fn check_drive(
    a: &RunArgs,
    drive: &pumpbench_model::pump::Drive,
    duration: Option<Duration>,
) -> Result<()> {
    drive.validate()?;
    refuse_unmeasurable(a, duration, drive.freq_hz, drive.sequence.len())?;
    if drive.p0_pa > a.pressure_limit_kpa * 1e3 {
        bail!(
            "p0_kpa = {} is above --pressure-limit-kpa {}",
            drive.p0_pa / 1e3,
            a.pressure_limit_kpa
        );
    }
    unit_table(&drive.sequence).map_err(|n| {
        anyhow::anyhow!(
            "sequence.steps: {n} steps; at most {} go on the wire",
            firmware_protocol::MAX_SEQUENCE_STEPS
        )
    })?;
    Ok(())
}

/// Reads and expands `--plan FILE` (the flags it replaces refused).
fn read_plan(
    a: &RunArgs,
    path: &Path,
) -> Result<(pumpbench_runtime::experiment::ExperimentPlan, String)> {
    for (flag, given) in [
        ("--target-q-ul-s", a.target_q_ul_s.is_some()),
        ("--duration", a.duration.is_some()),
        ("--q-av-ul-s", a.q_av_ul_s.is_some()),
    ] {
        if given {
            bail!(
                "{flag} does not go with --plan: {}",
                if flag == "--duration" {
                    "the plan's segments give the run's length"
                } else if flag == "--target-q-ul-s" {
                    "give a segment `target_q_ul_s` in the plan"
                } else {
                    "every segment has a Q_av of its own (from the balance)"
                }
            );
        }
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let x = pumpbench_runtime::experiment::parse(&text)
        .with_context(|| format!("--plan {}", path.display()))?;
    if a.zero_s == 0.0 && x.segments.iter().skip(1).any(|s| s.rezero) {
        bail!(
            "--plan {}: `rezero = true` asks for zero readings between segments; --zero-s 0 takes none (give --zero-s > 0)",
            path.display()
        );
    }
    Ok((x, text))
}

/// The plan's segments as the core runs them, each checked as a single run's drive is.
fn plan_segments(
    a: &RunArgs,
    x: &pumpbench_runtime::experiment::ExperimentPlan,
    base: &pumpbench_model::pump::Drive,
    nominal: &Pump,
    options: &pumpbench_model::pump::ModelOptions,
) -> Result<Vec<SegmentConfig>> {
    use pumpbench_runtime::experiment::SegmentDrive;
    let path = a.plan.as_deref().unwrap_or(Path::new(""));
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
                let (lo, hi) = setpoint_range_hz(a);
                let c = pumpbench_host_core::setpoint::choose_freq(
                    nominal, options, &drive, q_av_m3_s, lo, hi,
                )
                .with_context(|| format!("--plan {}: segment {i}", path.display()))?;
                drive.freq_hz = c.freq_hz;
                (Some(q_av_m3_s), Some(c))
            }
        };
        let what_text = format!(
            "--plan {}: segment {i} (p0 = {} kPa, f = {} Hz)",
            path.display(),
            drive.p0_pa / 1e3,
            drive.freq_hz
        );
        let what = || what_text.clone();
        let cycle_s = drive.sequence.len() as f64 / drive.freq_hz;
        let cycles = seg.cycles(cycle_s);
        if cycles == 0 {
            bail!(
                "{}: duration_s leaves no whole cycle after the warm-up period and {} settle cycles ({cycle_s} s each)",
                what(),
                seg.settle_cycles
            );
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
        check_drive(a, &sc.drive, Some(Duration::from_secs_f64(sc.duration_s())))
            .with_context(what)?;
        if let (Some(q), Some(c)) = (target_q_m3_s, choice) {
            // Its trim segments fill its planned length: the first at the feed-forward f
            // for at most the trim window's cycles, then one per trim while it fits.
            let (lo, hi) = setpoint_range_hz(a);
            let length_s = sc.duration_s();
            sc.cycles = sc
                .cycles
                .min(pumpbench_host_core::setpoint::trim_cycles(cycle_s));
            sc.setpoint = Some(pumpbench_host_core::setpoint::SetpointConfig::new(
                q, &c, lo, hi, length_s,
            ));
        }
        out.push(sc);
    }
    Ok(out)
}

/// The f a setpoint may set, Hz: from 0.5 Hz up to 5 samples per step (at most 50 Hz).
fn setpoint_range_hz(a: &RunArgs) -> (f64, f64) {
    (0.5, (f64::from(a.sample_rate_hz) / 5.0).clamp(0.5, 50.0))
}

/// `--target-q-ul-s Q`: the first trim segment at the feed-forward f from the nominal
/// model, and the controller's settings (the run's length is `--duration`).
fn setpoint_segment(
    a: &RunArgs,
    q_ul_s: f64,
    base: &pumpbench_model::pump::Drive,
    nominal: &Pump,
    options: &pumpbench_model::pump::ModelOptions,
) -> Result<(SegmentConfig, pumpbench_host_core::setpoint::SetpointConfig)> {
    use pumpbench_host_core::setpoint::{choose_freq, trim_cycles, SetpointConfig};
    if !(q_ul_s > 0.0 && q_ul_s <= 1000.0) {
        bail!("--target-q-ul-s = {q_ul_s} is out of range; allowed (0, 1000] µL/s");
    }
    if !a.model.freq_hz.is_empty() {
        bail!("--target-q-ul-s and --freq-hz both set f; keep one");
    }
    if a.q_av_ul_s.is_some() {
        bail!("--target-q-ul-s trims f from the balance's Q_av; --q-av-ul-s does not go with it");
    }
    let Some(total) = a.duration else {
        bail!("--target-q-ul-s needs --duration (the trim runs in segments until then)");
    };
    let (lo, hi) = setpoint_range_hz(a);
    let q = q_ul_s * M3_PER_UL;
    let c = choose_freq(nominal, options, base, q, lo, hi).context("--target-q-ul-s")?;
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
    check_drive(a, &seg.drive, Some(total)).context("--target-q-ul-s")?;
    if seg.duration_s() > total.as_secs_f64() {
        bail!(
            "--duration {} s is shorter than one trim segment ({:.1} s at the feed-forward f = {:.3} Hz)",
            total.as_secs_f64(),
            seg.duration_s(),
            c.freq_hz
        );
    }
    if !a.quiet {
        eprintln!(
            "setpoint Q_av = {q_ul_s} µL/s at p0 = {} kPa: f = {:.4} Hz from the nominal model (Q_av there {:.4} µL/s), trimmed every {} cycles from the balance",
            base.p0_pa / 1e3,
            c.freq_hz,
            c.q_model_m3_s / M3_PER_UL,
            seg.cycles
        );
    }
    let sp = SetpointConfig::new(q, &c, lo, hi, total.as_secs_f64());
    Ok((seg, sp))
}

/// Turns the flags into a validated plan (nothing is opened or written here).
#[allow(
    clippy::too_many_lines,
    reason = "longer than the workspace's limit; to be split"
)]
pub fn plan(a: &RunArgs) -> Result<RunPlan> {
    refuse_conflicts(a)?;
    let link = link_spec(a)?;
    let clock = match a.sim_clock {
        SimClock::Real => ClockKind::Real,
        SimClock::Virtual if a.sim => ClockKind::Virtual,
        SimClock::Virtual => {
            bail!("--sim-clock virtual needs --sim (a real unit runs on the wall clock)")
        }
    };
    let start_time_unix_ns = match &a.start_time {
        None => None,
        Some(_) if clock != ClockKind::Virtual => {
            bail!("--start-time goes with --sim-clock virtual (a real run starts when it starts)")
        }
        Some(t) => Some(unix_ns_from_rfc3339(t).with_context(|| {
            format!(
                "--start-time {t}: expected an RFC 3339 time after 1970, e.g. 2026-12-15T09:30:00Z"
            )
        })?),
    };
    let meta = parse_meta(&a.meta)?;
    let (experiment, plan_text) = match &a.plan {
        None => (None, None),
        Some(path) => {
            let (x, text) = read_plan(a, path)?;
            (Some(x), Some(text))
        }
    };
    let mut model_args = a.model.clone();
    if let Some(p) = experiment.as_ref().and_then(|x| x.pump) {
        if model_args.pump.is_some_and(|q| q != p) {
            bail!("--pump and `pump` in the --plan file name different presets; keep one");
        }
        model_args.pump = Some(p);
    }
    let cfg = build_config(&model_args)?;
    if a.model.p0_kpa.len() > 1 || a.model.freq_hz.len() > 1 {
        bail!("--p0-kpa and --freq-hz take one value each for `run`");
    }
    let p0_pa = a
        .model
        .p0_kpa
        .first()
        .map(|v| v * 1e3)
        .or(cfg.p0_pa)
        .unwrap_or(30e3);
    let freq_hz = a
        .model
        .freq_hz
        .first()
        .copied()
        .or(cfg.freq_hz)
        .unwrap_or(3.0);
    let drive = pumpbench_model::pump::Drive {
        p0_pa,
        freq_hz,
        sequence: cfg.sequence.clone(),
    };
    // The host's nominal model: the CLI material overrides only describe the truth in --sim.
    let nominal = {
        let mut p = Pump::preset(model_args.pump.unwrap_or(Preset::I));
        if let Some(path) = &a.model.config {
            let text = std::fs::read_to_string(path)?;
            let file = ConfigFile::parse(&text)?;
            let (mut seq, mut opt) = (Sequence::default(), cfg.options);
            file.apply(&mut p, &mut seq, &mut opt)?;
        }
        p
    };
    let base_drive = drive.clone();
    let mut setpoint = None;
    let segments = match (&experiment, a.target_q_ul_s) {
        (Some(x), _) => plan_segments(a, x, &base_drive, &nominal, &cfg.options)?,
        (None, Some(q)) => {
            let (seg, sp) = setpoint_segment(a, q, &base_drive, &nominal, &cfg.options)?;
            setpoint = Some(sp);
            vec![seg]
        }
        (None, None) => {
            check_drive(a, &drive, a.duration)?;
            Vec::new()
        }
    };
    let (drive, duration) = match segments.first() {
        Some(s) => (
            s.drive.clone(),
            Some(Duration::from_secs_f64(s.duration_s())),
        ),
        None => (drive, a.duration),
    };
    let (p0_pa, freq_hz) = (drive.p0_pa, drive.freq_hz);
    if !(a.zero_s >= 0.0 && a.zero_s <= 60.0) {
        bail!("--zero-s = {} is out of range; allowed [0, 60]", a.zero_s);
    }
    // The simulated pump's truth: the nominal pump, then --truth, then the CLI overrides.
    let mut truth: Pump = cfg.pump.clone();
    if let Some(path) = &a.truth {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let file =
            ConfigFile::parse(&text).with_context(|| format!("parsing {}", path.display()))?;
        refuse_non_pump_keys(&file, path)?;
        let (mut seq, mut opt) = (Sequence::default(), cfg.options);
        file.apply(&mut truth, &mut seq, &mut opt)
            .with_context(|| format!("in {}", path.display()))?;
        truth.validate()?;
    }
    let step_us = (1e6 / freq_hz).round() as u32;
    let seq = unit_table(&drive.sequence).map_err(|n| {
        anyhow::anyhow!(
            "sequence.steps: {n} steps; at most {} go on the wire",
            firmware_protocol::MAX_SEQUENCE_STEPS
        )
    })?;
    let opts = RunOptions::default();
    let samples_per_batch = opts.samples_per_batch;
    link.check_capacity(CHANNELS as u8, a.sample_rate_hz, samples_per_batch)?;
    let unit_config = UnitConfig {
        p0_pa: [p0_pa.round() as i32; 3],
        pressure_limit_pa: (a.pressure_limit_kpa * 1e3).round() as i32,
        sample_rate_hz: a.sample_rate_hz,
        channel_mask: ChannelMask::ALL,
        samples_per_batch,
        sequence: seq,
        step_period_us: step_us,
        heartbeat_timeout_ms: opts.heartbeat_timeout_ms(),
    };
    let steps = drive.sequence.len();
    let cycle_s = steps as f64 / freq_hz;
    let mut calib = CalibratorSettings::from_sequence(steps, 1.0 / freq_hz);
    calib.first_steady_cycle = segments.first().map_or(1, |s| s.settle_cycles);
    // A gap of `max_sample_gap_samples` sample periods or more abandons the cycles it falls in (a lost link).
    calib.max_sample_gap_s = opts.max_sample_gap_s(a.sample_rate_hz);
    // A real link needs --mean-factor (refuse_conflicts); the simulated unit's sensors
    // see the whole outlet flow.
    calib.mean_factor = a.mean_factor.unwrap_or(1.0);
    if !(a.reconnect_timeout_s >= 0.0 && a.reconnect_timeout_s <= 86_400.0) {
        bail!(
            "--reconnect-timeout-s = {} is out of range; allowed [0, 86400]",
            a.reconnect_timeout_s
        );
    }
    if !(calib.mean_factor > 0.0 && calib.mean_factor <= 10.0) {
        bail!(
            "--mean-factor = {} is out of range; allowed (0, 10]",
            calib.mean_factor
        );
    }
    if !(8..=16).contains(&a.adc_bits) {
        bail!(
            "--adc-bits = {} is out of range; allowed [8, 16]",
            a.adc_bits
        );
    }
    if !(a.adc_vref_v > 0.0 && a.adc_vref_v <= 50.0) {
        bail!(
            "--adc-vref-v = {} is out of range; allowed (0, 50] V",
            a.adc_vref_v
        );
    }
    let chain = SensorChainSettings::ratiometric(pumpbench_bench::sensor::Adc {
        bits: a.adc_bits as u32,
        vref_v: a.adc_vref_v,
    });
    let q_av = match a.q_av_ul_s {
        Some(q) => QavMode::Given {
            q_av_m3_s: q * M3_PER_UL,
        },
        None => QavMode::balance(2.0 * cycle_s),
    };
    let mut core = CoreConfig::new(nominal.clone(), drive.clone(), a.sample_rate_hz, q_av);
    core.options = cfg.options;
    core.chain = chain;
    core.calibrator = calib;
    core.segments = segments.clone();
    core.setpoint = setpoint;
    let output = a.output.clone().unwrap_or_else(default_output);
    let mut metadata = RunMetadata::default();
    let rc = &mut metadata.run_config;
    rc.insert(
        "cli_args".into(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    rc.insert("pump_nominal".into(), serde_json::to_string(&nominal)?);
    if a.sim {
        // Only the simulated pump's truth is known; a real unit's recording has none.
        rc.insert("pump_truth".into(), serde_json::to_string(&truth)?);
    }
    rc.insert("p0_kpa".into(), (p0_pa / 1e3).to_string());
    rc.insert("freq_hz".into(), freq_hz.to_string());
    rc.insert(
        "sequence".into(),
        serde_json::to_string(&drive.sequence.to_bits())?,
    );
    rc.insert("sample_rate_hz".into(), a.sample_rate_hz.to_string());
    rc.insert("samples_per_batch".into(), samples_per_batch.to_string());
    rc.insert("model_options".into(), serde_json::to_string(&cfg.options)?);
    rc.insert("link".into(), link.to_string());
    rc.insert(
        "clock".into(),
        match clock {
            ClockKind::Real => "real",
            ClockKind::Virtual => "virtual",
        }
        .into(),
    );
    rc.insert("seed".into(), a.seed.unwrap_or(1).to_string());
    rc.insert("meta".into(), serde_json::to_string(&meta)?);
    if let Some(n) = &a.note {
        rc.insert("note".into(), n.clone());
    }
    if let Some(t) = &plan_text {
        rc.insert("plan".into(), t.clone());
    }
    rc.insert("core_config".into(), serde_json::to_string(&core)?);
    metadata
        .calibration
        .insert("sensor_chain".into(), serde_json::to_string(&chain)?);
    metadata
        .calibration
        .insert("mean_factor".into(), calib.mean_factor.to_string());
    let heartbeat = opts.heartbeat;
    let next_segments = segments
        .iter()
        .skip(1)
        .map(|s| {
            let mut uc = unit_config.clone();
            uc.p0_pa = [s.drive.p0_pa.round() as i32; 3];
            uc.step_period_us = (1e6 / s.drive.freq_hz).round() as u32;
            uc.sequence = unit_table(&s.drive.sequence)
                .map_err(|n| anyhow::anyhow!("sequence.steps: {n} steps"))?;
            Ok(SegmentSettings {
                unit_config: uc,
                warm_up: line_states(s.drive.sequence.warm_up_states()),
                steps: s.drive.sequence.len(),
                duration: Duration::from_secs_f64(s.duration_s()),
                zero: rezero_length(s, a.zero_s),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let seq_cfg = SequencerConfig {
        watchdog: SequencerConfig::watchdog_for(&unit_config, heartbeat),
        unit_config,
        warm_up: line_states(drive.sequence.warm_up_states()),
        steps,
        duration,
        heartbeat,
        drive: true,
        zero: Duration::from_secs_f64(a.zero_s),
        reconnect: if a.reconnect_timeout_s > 0.0 {
            ReconnectPolicy {
                give_up_after: Duration::from_secs_f64(a.reconnect_timeout_s),
                ..ReconnectPolicy::default()
            }
        } else {
            ReconnectPolicy::NEVER
        },
        reconnects: !a.sim,
        reply_timeout: opts.reply_timeout,
        drain: opts.drain,
        next_segments,
    };
    let sim_unit = a.sim.then(|| {
        let mut us = UnitSettings::new(truth.clone());
        us.options = cfg.options;
        us.sensors.noise_v = a.noise_v.unwrap_or(opts.sim_noise_v);
        us.seed = a.seed.unwrap_or(1);
        us.faults.drop_tx_every = a.sim_drop_every;
        us.faults.corrupt_tx_every = a.sim_corrupt_every;
        if let Some(s) = a.sim_unplug_after_s {
            us.faults.unplug_at = Some(firmware_protocol::UnitMicros(
                us.boot_time.0 + (s * 1e6).round() as u64,
            ));
            us.faults.unplug = pumpbench_unit::Unplug::Silent;
        }
        us.capabilities.adc_bits = a.adc_bits as u8;
        us.sensors.adc = chain.adc;
        us
    });
    let balance = match (&link, &a.balance) {
        (LinkSpec::Memory, _) => BalancePlan::Sim(Box::new(SimBalance {
            truth,
            options: cfg.options,
            drive,
            seed: a.seed.unwrap_or(1),
            period: opts.balance_period,
            segments: segments.iter().map(|s| s.drive.clone()).collect(),
        })),
        (_, Some(port)) => BalancePlan::Ohaus(
            SerialSpec::parse_with_default(port, 9600)
                .map_err(|e| anyhow::anyhow!("--balance {port}: {e}"))?,
        ),
        (_, None) => BalancePlan::None,
    };
    let plan = RunPlan {
        link,
        sim_unit,
        core,
        seq: seq_cfg,
        balance,
        output,
        recorder: RecorderOptions {
            create_dirs: true,
            overwrite: a.overwrite,
            ..RecorderOptions::default()
        },
        metadata,
        clock,
        start_time_unix_ns,
        stats_period: opts.stats_period,
        split: a.long.split_policy(),
        disk: Some(
            a.long
                .disk_plan(ChannelMask::ALL.0.count_ones(), a.sample_rate_hz),
        ),
        duration_s: if segments.is_empty() || setpoint.is_some() {
            a.duration.map(|d| d.as_secs_f64())
        } else {
            Some(
                segments
                    .iter()
                    .map(|s| {
                        // A setpoint segment's trim segments fill its planned length.
                        s.setpoint
                            .map_or(s.duration_s(), |sp| sp.total_s.max(s.duration_s()))
                            + rezero_length(s, a.zero_s).as_secs_f64()
                    })
                    .sum(),
            )
        },
    };
    plan.validate()?;
    Ok(plan)
}

/// How long the unit is vented for a segment's zero reading between segments (none: zero).
fn rezero_length(s: &SegmentConfig, zero_s: f64) -> Duration {
    if s.rezero {
        Duration::from_secs_f64(pumpbench_host_core::core::REZERO_SETTLE_S + zero_s)
    } else {
        Duration::ZERO
    }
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

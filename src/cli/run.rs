//! `pumpbench run`: drive the sequence on a unit (real or simulated), acquire, calibrate,
//! run the model live and record everything into one MCAP file.
//!
//! Exit codes: 0 completed, 1 error, 3 completed but data was dropped.

use super::model::{build_config, PumpArgs};
use crate::link::can::{open_can, CanSpec};
use crate::link::memory::memory_link;
use crate::link::serial::{open_serial, SerialSpec, DEFAULT_BAUD as SERIAL_DEFAULT_BAUD};
use crate::model::constants::{M3_PER_UL, WATER_DENSITY_20C_KG_M3};
use crate::model::pump::{ConfigFile, Preset, Pump};
use crate::model::sequence::{routes, Route, Sequence};
use crate::model::sim::PumpModel;
use crate::record::{Recorder, RecorderOptions, RunMetadata};
use crate::service::core::{CoreConfig, HostCore, QavMode, Summary};
use crate::service::session::{
    line_states, run_session, unit_table, LiveState, MassReading, OnceLink, ReconnectPolicy,
    Reopen, SessionConfig, SessionEnd,
};
use crate::signal::calib::CalibratorSettings;
use crate::signal::chain::SensorChainSettings;
use crate::signal::sensor::CHANNELS;
use crate::unit::{faulty_unit_tx, run_unit, SimUnit, UnitSettings};
use anyhow::{bail, Context, Result};
use clap::Args;
use firmware_protocol::{ChannelMask, HostMsg, LineState, UnitConfig, UnitMsg};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio_util::sync::CancellationToken;

/// Arguments of `pumpbench run`.
#[derive(Debug, Args)]
#[command(group(clap::ArgGroup::new("link").required(true).args(["sim", "serial", "can"])))]
pub struct RunArgs {
    /// Use the built-in simulated unit (in memory).
    #[arg(long)]
    pub sim: bool,
    /// Serial port of a real unit, `PORT[@BAUD]` (default 921600 baud).
    #[arg(long)]
    pub serial: Option<String>,
    /// CAN interface of a real unit, `IFACE` or `slcan:PORT[@BAUD]`.
    #[arg(long)]
    pub can: Option<String>,
    /// Run length after the warm-up edge, seconds (`30`, `30s`, `2min`); default: until Ctrl-C.
    #[arg(long, value_parser = parse_duration)]
    pub duration: Option<Duration>,
    /// MCAP file to write (default: a timestamped name under ./recordings-out/).
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Overwrite the output file if it exists.
    #[arg(long)]
    pub overwrite: bool,
    /// Q_av measured by hand, µL/s (instead of the balance).
    #[arg(long)]
    pub q_av_ul_s: Option<f64>,
    /// Sample rate of the unit's ADC, Hz.
    #[arg(long, default_value_t = 1000)]
    pub sample_rate_hz: u32,
    /// Pressure limit the unit enforces, kPa.
    #[arg(long, default_value_t = 80.0)]
    pub pressure_limit_kpa: f64,
    /// With --sim: a TOML file (as for --config) with the simulated pump's true parameters.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// With --sim: noise on every ADC input, V (RMS).
    #[arg(long, default_value_t = 0.002)]
    pub noise_v: f64,
    /// With --sim: seed of the simulated unit's and balance's noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The k of Q = ΔP·Q_av/((1/(k·T))∫ΔP dt): the paper's open connection scheme has 2;
    /// the simulated unit's sensors see the whole outlet flow, so --sim defaults to 1.
    #[arg(long)]
    pub mean_factor: Option<f64>,
    /// With --sim: the unit drops every N-th frame it sends (fault injection).
    #[arg(long)]
    pub sim_drop_every: Option<u64>,
    /// With --sim: the unit corrupts every N-th frame it sends (fault injection).
    #[arg(long)]
    pub sim_corrupt_every: Option<u64>,
    /// OHAUS balance on a serial port, `PORT[@BAUD]` (default 9600): Q_av from its readings.
    #[arg(long)]
    pub balance: Option<String>,
    /// After the run, draw Q(t) measured vs model and the line pressures (.svg or .png).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Zero reading before the run (lines vented), s; 0 keeps the configured offsets.
    #[arg(long, default_value_t = 0.5)]
    pub zero_s: f64,
    /// After losing a serial or CAN link, keep trying to reopen it (waits from 0.1 s
    /// doubling to 2 s) for this long, s; 0 ends the run at the loss.
    #[arg(long, default_value_t = 60.0)]
    pub reconnect_timeout_s: f64,
    /// No live status line.
    #[arg(long)]
    pub quiet: bool,
    /// Print a JSON summary at the end.
    #[arg(long)]
    pub json: bool,
    /// Pump, p0, f, model and (with --sim) truth overrides, as for `pumpbench model`.
    #[command(flatten)]
    pub model: PumpArgs,
}

/// The link `run` drives.
#[derive(Debug, Clone)]
enum Link {
    Sim,
    Serial(SerialSpec),
    Can(CanSpec),
}

impl std::fmt::Display for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Link::Sim => f.write_str("sim"),
            Link::Serial(s) => write!(f, "serial:{s}"),
            Link::Can(c) => write!(f, "can:{c}"),
        }
    }
}

/// Refuses a configuration the link cannot carry (at most 80 % of its capacity for the
/// samples, leaving room for step events, status and heartbeats).
fn check_capacity(link: &Link, channels: u8, rate_hz: u32, per_batch: u16) -> Result<()> {
    use firmware_protocol::capacity::{
        can_frames_per_s, can_link_frames_per_s, serial_bytes_per_s, serial_link_bytes_per_s,
    };
    match link {
        Link::Sim => Ok(()),
        Link::Serial(s) => {
            let need = serial_bytes_per_s(channels, rate_hz, per_batch);
            let have = u64::from(serial_link_bytes_per_s(s.baud));
            if need * 5 > have * 4 {
                bail!("{channels} channels at {rate_hz} Hz need {need} B/s on the wire; {} baud carries {have} B/s (at most 80 % usable): lower --sample-rate-hz or raise the baud rate", s.baud);
            }
            Ok(())
        }
        Link::Can(_) => {
            let need = can_frames_per_s(channels, rate_hz, per_batch);
            let have = u64::from(can_link_frames_per_s(1_000_000));
            if need * 5 > have * 4 {
                bail!("{channels} channels at {rate_hz} Hz need {need} CAN frames/s; classic CAN at 1 Mbit/s carries {have} (at most 80 % usable): lower --sample-rate-hz");
            }
            Ok(())
        }
    }
}

/// An OHAUS balance on a serial port: `CP`, then every reading with the run time of the
/// latest sample (from the first non-vented step event on).
async fn ohaus_balance(
    port: &str,
    mut steps: tokio::sync::mpsc::Receiver<UnitMsg>,
    out: tokio::sync::mpsc::Sender<MassReading>,
    live: Arc<LiveState>,
    cancel: CancellationToken,
) -> Result<()> {
    use crate::balance::{BalanceCommand, BalancePort};
    let spec = SerialSpec::parse_with_default(port, 9600)
        .map_err(|e| anyhow::anyhow!("--balance {port}: {e}"))?;
    let stream = crate::link::serial::open_port(&spec)
        .with_context(|| format!("opening the balance on {spec}"))?;
    let mut bal = BalancePort::new(stream);
    bal.send(BalanceCommand::ContinuousPrint)
        .await
        .context("sending CP to the balance")?;
    let mut started = false;
    loop {
        tokio::select! {
            biased;
            () = cancel.cancelled() => break,
            m = steps.recv() => {
                if let Some(UnitMsg::StepEvent { lines, .. }) = m {
                    if [lines.v1, lines.c, lines.v2].iter().any(|l| *l != LineState::Vented) {
                        started = true;
                    }
                }
            }
            r = bal.next_reading() => {
                let r = r.context("reading the balance")?;
                if !started { continue };
                // The run time of the latest sample (continuous across link gaps).
                let t = live.run_time_s();
                let reading = MassReading { t_s: t, mass_kg: r.reading.mass_kg(), stable: r.reading.stable, raw_line: crate::balance::format_reading(&r.reading) };
                if out.send(reading).await.is_err() {
                    break;
                }
            }
        }
    }
    let _ = bal.send(BalanceCommand::StopPrinting).await;
    Ok(())
}

/// Parses `30`, `30s`, `1.5min`.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let t = s.trim();
    let (num, scale) = if let Some(x) = t.strip_suffix("min") {
        (x, 60.0)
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
        .map_err(|_| format!("`{s}`: expected seconds, e.g. 30, 30s or 2min"))?;
    let secs = v * scale;
    if !(secs > 0.0 && secs <= 7.0 * 86400.0) {
        return Err(format!("`{s}`: allowed (0 s, 7 days]"));
    }
    Ok(Duration::from_secs_f64(secs))
}

fn default_output() -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from("recordings-out").join(format!("run-{secs}.mcap"))
}

/// Runs `pumpbench run`; returns the process exit code.
pub fn run(a: RunArgs) -> Result<u8> {
    let link = if a.sim {
        Link::Sim
    } else if let Some(s) = &a.serial {
        Link::Serial(
            SerialSpec::parse_with_default(s, SERIAL_DEFAULT_BAUD)
                .map_err(|e| anyhow::anyhow!("--serial {s}: {e}"))?,
        )
    } else if let Some(c) = &a.can {
        Link::Can(
            c.parse::<CanSpec>()
                .map_err(|e| anyhow::anyhow!("--can {c}: {e}"))?,
        )
    } else {
        bail!("give one of --sim, --serial PORT[@BAUD], --can IFACE|slcan:PORT");
    };
    if !a.sim && a.q_av_ul_s.is_none() && a.balance.is_none() {
        bail!("with a real unit give --q-av-ul-s (Q_av measured by hand) or --balance PORT (an OHAUS balance)");
    }
    let cfg = build_config(&a.model)?;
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
    let drive = crate::model::pump::Drive {
        p0_pa,
        freq_hz,
        sequence: cfg.sequence.clone(),
    };
    drive.validate()?;
    if p0_pa > a.pressure_limit_kpa * 1e3 {
        bail!(
            "p0_kpa = {} is above --pressure-limit-kpa {}",
            p0_pa / 1e3,
            a.pressure_limit_kpa
        );
    }
    // The simulated pump's truth: the nominal pump, then --truth, then the CLI overrides.
    let mut truth: Pump = cfg.pump.clone();
    if let Some(path) = &a.truth {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let file =
            ConfigFile::parse(&text).with_context(|| format!("parsing {}", path.display()))?;
        let (mut seq, mut opt) = (Sequence::default(), cfg.options);
        file.apply(&mut truth, &mut seq, &mut opt)
            .with_context(|| format!("in {}", path.display()))?;
        truth.validate()?;
    }
    // The host's nominal model: the CLI material overrides only describe the truth in --sim.
    let nominal = {
        let mut p = Pump::preset(a.model.pump.unwrap_or(Preset::I));
        if let Some(path) = &a.model.config {
            let text = std::fs::read_to_string(path)?;
            let file = ConfigFile::parse(&text)?;
            let (mut seq, mut opt) = (Sequence::default(), cfg.options);
            file.apply(&mut p, &mut seq, &mut opt)?;
        }
        p
    };
    let step_us = (1e6 / freq_hz).round() as u32;
    let seq = unit_table(&drive.sequence).map_err(|n| {
        anyhow::anyhow!(
            "sequence.steps: {n} steps; at most {} go on the wire",
            firmware_protocol::MAX_SEQUENCE_STEPS
        )
    })?;
    let samples_per_batch: u16 = 40;
    check_capacity(&link, CHANNELS as u8, a.sample_rate_hz, samples_per_batch)?;
    let unit_config = UnitConfig {
        p0_pa: [p0_pa.round() as i32; 3],
        pressure_limit_pa: (a.pressure_limit_kpa * 1e3).round() as i32,
        sample_rate_hz: a.sample_rate_hz,
        channel_mask: ChannelMask::ALL,
        samples_per_batch,
        sequence: seq,
        step_period_us: step_us,
        heartbeat_timeout_ms: 500,
    };
    let steps = drive.sequence.len();
    let warm_up = line_states(drive.sequence.warm_up_states());
    let cycle_s = steps as f64 / freq_hz;
    let mut calib = CalibratorSettings::from_sequence(steps, 1.0 / freq_hz);
    calib.first_steady_cycle = 1;
    // A gap of 50 sample periods or more abandons the cycles it falls in (a lost link).
    calib.max_sample_gap_s = 50.0 / f64::from(a.sample_rate_hz.max(1));
    calib.mean_factor = a.mean_factor.unwrap_or(if a.sim { 1.0 } else { 2.0 });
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
    let core_cfg = CoreConfig {
        pump: nominal.clone(),
        options: cfg.options,
        drive: drive.clone(),
        chain: SensorChainSettings::default(),
        channel_mask: ChannelMask::ALL.0,
        calibrator: calib,
        decimate: (a.sample_rate_hz / 100).max(1),
        model_step_s: (1.0 / f64::from(a.sample_rate_hz.max(1))).min(1e-3),
        q_av: match a.q_av_ul_s {
            Some(q) => QavMode::Given {
                q_av_m3_s: q * M3_PER_UL,
            },
            None => QavMode::Balance {
                water_density_kg_m3: WATER_DENSITY_20C_KG_M3,
                steady_from_s: 2.0 * cycle_s,
                min_readings: 5,
            },
        },
    };
    let mut core = HostCore::new(core_cfg.clone()).context("setting up the signal chain")?;
    let output = a.output.clone().unwrap_or_else(default_output);
    let mut meta = RunMetadata::default();
    meta.run_config.insert(
        "cli_args".into(),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    meta.run_config
        .insert("pump_nominal".into(), serde_json::to_string(&nominal)?);
    meta.run_config
        .insert("pump_truth".into(), serde_json::to_string(&truth)?);
    meta.run_config
        .insert("p0_kpa".into(), (p0_pa / 1e3).to_string());
    meta.run_config
        .insert("freq_hz".into(), freq_hz.to_string());
    meta.run_config.insert(
        "sequence".into(),
        serde_json::to_string(&drive.sequence.to_bits())?,
    );
    meta.run_config
        .insert("sample_rate_hz".into(), a.sample_rate_hz.to_string());
    meta.run_config
        .insert("samples_per_batch".into(), samples_per_batch.to_string());
    meta.run_config
        .insert("model_options".into(), serde_json::to_string(&cfg.options)?);
    meta.run_config.insert("link".into(), link.to_string());
    meta.calibration.insert(
        "sensor_chain".into(),
        serde_json::to_string(&SensorChainSettings::default())?,
    );
    meta.calibration
        .insert("mean_factor".into(), calib.mean_factor.to_string());
    meta.run_config
        .insert("core_config".into(), serde_json::to_string(&core_cfg)?);
    let ropts = RecorderOptions {
        create_dirs: true,
        overwrite: a.overwrite,
        ..RecorderOptions::default()
    };
    let recorder = Recorder::create_with(&output, &meta, &ropts)
        .with_context(|| format!("creating {}", output.display()))?;

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let live = Arc::new(LiveState::default());
    let cancel = CancellationToken::new();
    let session_cfg = SessionConfig {
        unit_config,
        warm_up,
        steps,
        duration: a.duration,
        heartbeat: Duration::from_millis(100),
        show_status: !a.quiet,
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
    };
    let (end, unit_end) = rt.block_on(async {
        let c = cancel.clone();
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                c.cancel();
            }
        });
        let (bal_tx, bal_rx) = tokio::sync::mpsc::channel(256);
        let (tap_tx, tap_rx) = tokio::sync::mpsc::channel(256);
        let balance = async {
            match (&link, &a.balance) {
                (Link::Sim, _) => {
                    sim_balance(
                        truth.clone(),
                        cfg.options,
                        drive.clone(),
                        tap_rx,
                        bal_tx,
                        live.clone(),
                        a.seed,
                        cancel.child_token(),
                    )
                    .await;
                    Ok(())
                }
                (_, Some(port)) => {
                    ohaus_balance(port, tap_rx, bal_tx, live.clone(), cancel.child_token()).await
                }
                (_, None) => Ok(()),
            }
        };
        let session = async {
            match &link {
                Link::Sim => {
                    let (host, unit_side) = memory_link(1 << 20);
                    let mut us = UnitSettings::new(truth.clone());
                    us.options = cfg.options;
                    us.sensors.noise_v = a.noise_v;
                    us.seed = a.seed;
                    us.faults.drop_tx_every = a.sim_drop_every;
                    us.faults.corrupt_tx_every = a.sim_corrupt_every;
                    let unit_tx = faulty_unit_tx(unit_side.0, &us.faults);
                    let unit = SimUnit::new(us).context("simulated unit")?;
                    let unit_cancel = cancel.child_token();
                    let unit_fut = run_unit(unit, unit_tx, unit_side.1, unit_cancel.clone());
                    let session = async {
                        let end = run_session(
                            session_cfg,
                            &mut core,
                            OnceLink::new(host.0, host.1),
                            Some(bal_rx),
                            recorder.sender(),
                            live.clone(),
                            Some(tap_tx),
                            cancel.clone(),
                        )
                        .await;
                        unit_cancel.cancel();
                        end
                    };
                    let (end, unit_end) = tokio::join!(session, unit_fut);
                    anyhow::Ok((end, unit_end.map(|_| ()).map_err(|e| e.to_string())))
                }
                Link::Serial(spec) => {
                    // Opened here first for a clear error; opened again after a loss.
                    let first = open_serial::<HostMsg, UnitMsg>(spec)
                        .with_context(|| format!("opening {spec}"))?;
                    let mut first = Some(first);
                    let connector = Reopen(|| {
                        let pair = match first.take() {
                            Some(p) => Ok(p),
                            None => open_serial::<HostMsg, UnitMsg>(spec)
                                .map_err(|e| format!("opening {spec}: {e}")),
                        };
                        std::future::ready(pair)
                    });
                    let end = run_session(
                        session_cfg,
                        &mut core,
                        connector,
                        Some(bal_rx),
                        recorder.sender(),
                        live.clone(),
                        Some(tap_tx),
                        cancel.clone(),
                    )
                    .await;
                    Ok((end, Ok(())))
                }
                Link::Can(spec) => {
                    let first = open_can::<HostMsg, UnitMsg>(spec)
                        .await
                        .with_context(|| format!("opening {spec}"))?;
                    let mut first = Some(first);
                    let connector = Reopen(|| {
                        let first = first.take();
                        async move {
                            match first {
                                Some(p) => Ok(p),
                                None => open_can::<HostMsg, UnitMsg>(spec)
                                    .await
                                    .map_err(|e| format!("opening {spec}: {e}")),
                            }
                        }
                    });
                    let end = run_session(
                        session_cfg,
                        &mut core,
                        connector,
                        Some(bal_rx),
                        recorder.sender(),
                        live.clone(),
                        Some(tap_tx),
                        cancel.clone(),
                    )
                    .await;
                    Ok((end, Ok(())))
                }
            }
        };
        let (r, b) = tokio::join!(session, balance);
        if let Err(e) = b {
            eprintln!("balance: {e:#}");
        }
        r
    })?;
    if let Some(z) = core.zero_outcome() {
        if !a.quiet {
            eprintln!("zero reading: {z}");
        }
    }
    let mut summary: Summary = core.summary();
    let crc_errors = live.crc_errors.load(Ordering::Relaxed);
    let _ = recorder.sender().record_blocking(
        crate::record::Nanos::from_secs_f64(summary.duration_s.max(0.0)),
        &crate::record::topics::LinkStats {
            t_s: summary.duration_s,
            messages: 0,
            crc_errors,
            decode_errors: 0,
            dropped: 0,
        },
    );
    let _ = recorder.sender().record_blocking(
        crate::record::Nanos::from_secs_f64(summary.duration_s.max(0.0)),
        &crate::record::topics::RunSummary {
            t_s: summary.duration_s,
            duration_s: summary.duration_s,
            cycles_completed: summary.cycles,
            outcome: format!("{end:?}"),
            q_av_measured_ul_s: summary.q_av_measured_ul_s,
            q_av_model_ul_s: summary.q_av_model_ul_s,
        },
    );
    let rec_stats = recorder.stats();
    let closed = recorder.close();
    if let (Err(e), SessionEnd::RecorderFailed(_)) = (&closed, &end) {
        // The run was stopped for it: the summary so far, then the error.
        summary.output = output.display().to_string();
        summary.crc_errors = crc_errors;
        if a.json {
            println!("{}", serde_json::to_string(&summary)?);
        } else {
            print_summary(&summary);
        }
        let cause = rec_stats
            .first_error
            .clone()
            .unwrap_or_else(|| e.to_string());
        bail!(
            "writing {} failed after {} bytes: {cause}; the run was stopped and the lines vented. What was flushed before the failure stays in the file (`pumpbench replay` reads an unfinished file up to its last whole chunk)",
            output.display(),
            rec_stats.bytes_written
        );
    }
    closed.with_context(|| format!("finishing {}", output.display()))?;
    summary.output = output.display().to_string();
    summary.crc_errors = live.crc_errors.load(Ordering::Relaxed);
    summary.dropped += rec_stats.total_dropped();
    if let Err(e) = unit_end {
        eprintln!("simulated unit: {e}");
    }
    if a.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_summary(&summary);
    }
    if let Some(plot) = &a.plot {
        plot_recording(&output, plot)?;
        if !a.json {
            println!("plot            {}", plot.display());
        }
    }
    match end {
        SessionEnd::Completed | SessionEnd::Cancelled => {}
        SessionEnd::LinkLost(e) => bail!(
            "link lost: {e} (the recording {} is valid up to here)",
            summary.output
        ),
        SessionEnd::UnitRefused(e) => bail!("{e}"),
        SessionEnd::RecorderFailed(e) => bail!("writing {}: {e}", summary.output),
    }
    Ok(if summary.dropped > 0 || summary.gaps > 0 {
        3
    } else {
        0
    })
}

/// Draws Q(t) measured vs model (and the model's line pressures) from a recording.
pub fn plot_recording(recording: &std::path::Path, plot: &std::path::Path) -> Result<()> {
    let (_, q, model) = super::replay::replay_file(recording, None)?;
    let t: Vec<f64> = q.iter().map(|x| x.t_s).collect();
    let qm: Vec<f64> = q
        .iter()
        .map(|x| if x.calibrated { x.q_ul_s } else { f64::NAN })
        .collect();
    let qo: Vec<f64> = model.iter().map(|x| x.q_out_ul_s).collect();
    let rec = crate::record::Recording::open(recording)?;
    let lines: Vec<crate::record::topics::LinePressures> =
        rec.decode_topic()?.into_iter().map(|(_, m)| m).collect();
    let p: Vec<Vec<f64>> = (0..3)
        .map(|i| lines.iter().map(|l| l.measured_kpa[i]).collect())
        .collect();
    let n = t.len().min(p[0].len()).min(qo.len());
    // A gap in the data (a lost link) breaks every curve: a row of NaN between the points.
    let mut cols: [Vec<f64>; 6] = Default::default();
    let dt_min = t[..n]
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .fold(f64::INFINITY, f64::min);
    for i in 0..n {
        if i > 0 && t[i] - t[i - 1] > 10.0 * dt_min {
            for c in &mut cols {
                c.push(f64::NAN);
            }
        }
        for (c, v) in cols
            .iter_mut()
            .zip([t[i], p[0][i], p[1][i], p[2][i], qm[i], qo[i]])
        {
            c.push(v);
        }
    }
    let [t, p0, p1, p2, qm, qo] = &cols;
    let data = super::plot::PlotData {
        t_s: t,
        pressures_kpa: [p0, p1, p2],
        flows_ul_s: vec![("Q measured", qm), ("Q model (outlet)", qo)],
    };
    super::plot::write_plot(
        plot,
        &format!("{}: Q(t) measured vs model", recording.display()),
        &data,
    )
    .with_context(|| format!("writing {}", plot.display()))
}

/// Prints the summary for a person.
pub fn print_summary(s: &Summary) {
    let f = |x: Option<f64>| x.map_or("—".to_string(), |v| format!("{v:.4}"));
    println!("recording       {}", s.output);
    println!(
        "duration        {:.2} s, {} whole cycles, {} samples, {} dropped, {} CRC errors",
        s.duration_s, s.cycles, s.samples, s.dropped, s.crc_errors
    );
    println!(
        "Q_av balance    {} ± {} µL/s",
        f(s.q_av_balance_ul_s),
        f(s.q_av_balance_stderr_ul_s)
    );
    println!(
        "Q_av measured   {} µL/s (calibrated Q(t) over whole steady cycles)",
        f(s.q_av_measured_ul_s)
    );
    println!(
        "Q_av model      {} µL/s (live model, nominal parameters)",
        f(s.q_av_model_ul_s)
    );
    println!("RMS(Q − model)  {} µL/s", f(s.q_rms_diff_ul_s));
    if s.gaps > 0 {
        println!(
            "link gaps       {} ({:.2} s without data; the cycles they touch are left out)",
            s.gaps, s.gap_s
        );
    }
}

/// The simulated balance: the true pump's model follows the unit's schedule (anchored by
/// the first step event it sees, so lost frames do not change the truth) and gives the
/// outlet volume; the mass of water (0.1 mg resolution, seeded noise) is read at 5 Hz.
#[allow(clippy::too_many_arguments)]
async fn sim_balance(
    truth: Pump,
    options: crate::model::pump::ModelOptions,
    drive: crate::model::pump::Drive,
    mut steps: tokio::sync::mpsc::Receiver<UnitMsg>,
    out: tokio::sync::mpsc::Sender<MassReading>,
    live: Arc<LiveState>,
    seed: u64,
    cancel: CancellationToken,
) {
    let Ok(mut model) = PumpModel::new(&truth, &options, drive.p0_pa, 1e-3) else {
        return;
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0x0ba1_a4ce);
    let noise =
        Normal::new(0.0, 0.1e-6).unwrap_or_else(|_| Normal::new(0.0, 1e-12).expect("valid"));
    let n = drive.sequence.len() as u64;
    let step_s = 1.0 / drive.freq_hz;
    // (origin unit time µs, run time of table edge 0 s)
    let mut anchor: Option<(u64, f64)> = None;
    let mut next_edge: u64 = 0;
    let mut last_v = [0.0; 3];
    let mut volume = 0.0;
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    let tare_kg = 20e-3;
    let advance = |model: &mut PumpModel, t: f64, last_v: &mut [f64; 3], volume: &mut f64| {
        model.advance_to(t);
        let v = model.volumes_m3();
        let r = routes(model.commanded());
        for m in 0..3 {
            if r[m] == Route::Outlet {
                *volume += v[m] - last_v[m];
            }
        }
        *last_v = v;
    };
    loop {
        tokio::select! {
            biased;
            () = cancel.cancelled() => break,
            m = steps.recv() => {
                let Some(UnitMsg::StepEvent { t_edge_us, step_index, cycle_index, lines }) = m else {
                    if m.is_none() { break } else { continue }
                };
                let vented = [lines.v1, lines.c, lines.v2].iter().all(|l| *l == LineState::Vented);
                if anchor.is_none() && !vented {
                    let k = u64::from(cycle_index) * n + u64::from(step_index);
                    let (origin, t0) = if u64::from(step_index) >= n {
                        (t_edge_us.0, n as f64 * step_s)
                    } else {
                        let origin = t_edge_us.0.saturating_sub(((k + n) as f64 * step_s * 1e6) as u64);
                        (origin, n as f64 * step_s)
                    };
                    anchor = Some((origin, t0));
                    model.command(drive.sequence.warm_up_states());
                }
            }
            _ = tick.tick() => {
                let Some((origin, t0)) = anchor else { continue };
                let now = live.unit_time_us.load(Ordering::Relaxed);
                let t = (now.saturating_sub(origin)) as f64 * 1e-6;
                while t0 + next_edge as f64 * step_s <= t {
                    advance(&mut model, t0 + next_edge as f64 * step_s, &mut last_v, &mut volume);
                    model.command(drive.sequence.states(next_edge as usize));
                    next_edge += 1;
                }
                advance(&mut model, t, &mut last_v, &mut volume);
                let mass = tare_kg + volume * WATER_DENSITY_20C_KG_M3 + noise.sample(&mut rng);
                let mass = (mass / 1e-7).round() * 1e-7; // 0.1 mg resolution
                let line = format!("{:>12.4} g", mass * 1e3);
                if out.send(MassReading { t_s: t, mass_kg: mass, stable: true, raw_line: line }).await.is_err() {
                    break;
                }
            }
        }
    }
}

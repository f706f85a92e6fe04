//! `pumpbench sim-unit`: the simulated control unit served on a pseudo-terminal or a CAN
//! interface, so a host (this program's `run`, or any other) talks to it through the real
//! link code.
//!
//! `--pty` creates a pseudo-terminal pair, prints the slave device path on stdout as the
//! first line (diagnostics go to stderr) and serves the unit on the master until Ctrl-C.
//! The unit keeps its own handle on the slave open, so hosts may close and reopen the path.
//! `--can IFACE` serves on SocketCAN (`can0`, `vcan0`) or an slcan adapter
//! (`slcan:PORT[@BAUD]`).

use std::{io::Write, time::Duration};

use anyhow::{bail, Context};
use firmware_protocol::{HostMsg, UnitMicros, UnitMsg};
use tokio_util::sync::CancellationToken;

use pumpbench_bench::sensor::CHANNELS;
use pumpbench_model::pump::{Preset, Pump};
use pumpbench_runtime::{
    link::{
        can::{open_can, CanSpec},
        serial::Pty,
    },
    unit_task::{run_unit, serve_stream, UnitOutcome},
};
use pumpbench_unit::{Deviation, SimUnit, UnitSettings, Unplug};

/// Arguments of `pumpbench sim-unit`.
#[derive(Debug, Clone, clap::Args)]
pub struct SimUnitArgs {
    /// Serve on a new pseudo-terminal; its slave path is the first line on stdout.
    #[arg(long, conflicts_with = "can", required_unless_present = "can")]
    pub pty: bool,
    /// Serve on a CAN interface: SocketCAN `IFACE` (e.g. `vcan0`) or `slcan:PORT[@BAUD]`.
    #[arg(long, value_name = "IFACE")]
    pub can: Option<String>,
    /// The unit's true pump (paper's preset).
    #[arg(long, default_value = "I")]
    pub pump: Preset,
    /// Largest p0 the unit's regulators supply, kPa: a Configure asking for more is refused
    /// (`PressureLimit`) whatever its own limit says.
    #[arg(long = "max-p0-kpa", default_value_t = 100.0, value_name = "KPA")]
    pub max_p0_kpa: f64,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Gaussian noise on every ADC channel, volts (standard deviation).
    #[arg(long, default_value_t = 0.002, value_name = "V")]
    pub noise_v: f64,
    /// Flow resistance between the two membrane-pressure sensors, Pa·s/mm³.
    #[arg(long, default_value_t = 150.0, value_name = "PA_S_PER_MM3")]
    pub r_sense: f64,
    /// Hydrostatic pressure at both sensors, Pa.
    #[arg(long, default_value_t = 3000.0, value_name = "PA")]
    pub offset_pa: f64,
    /// Highest sample rate the unit offers, Hz.
    #[arg(long, default_value_t = 20_000, value_name = "HZ")]
    pub max_sample_rate_hz: u32,
    /// Fault: drop every Nth outgoing message.
    #[arg(long, value_name = "N")]
    pub drop_every: Option<u64>,
    /// Fault: corrupt every Nth outgoing frame (--pty only).
    #[arg(long, value_name = "N")]
    pub corrupt_every: Option<u64>,
    /// Fault: outgoing messages leave this much later, ms.
    #[arg(long, default_value_t = 0, value_name = "MS")]
    pub latency_ms: u64,
    /// Fault: the valve of this line (v1, c, v2) is stuck from power-on.
    #[arg(long, value_name = "LINE", value_parser = parse_line)]
    pub stuck: Vec<usize>,
    /// Fault: add drift to a channel, `CH:V_PER_S` (channel 0–4), from power-on.
    #[arg(long, value_name = "CH:V_PER_S", value_parser = parse_drift)]
    pub drift: Vec<(usize, f64)>,
    /// The unit's ADC resolution, bits (8–16; it reports it in HelloReply and its counts
    /// use it).
    #[arg(long, default_value_t = 12, value_name = "BITS")]
    pub adc_bits: u8,
    /// Fault: this many seconds after start the unit stops heeding heartbeats, so its
    /// watchdog vents the lines mid-run (the link stays up).
    #[arg(long, value_name = "S")]
    pub self_vent_after_s: Option<f64>,
    /// Fault: the unit goes silent this many seconds after start.
    #[arg(long, value_name = "S")]
    pub unplug_after_s: Option<f64>,
    /// Deliberately break one rule of the protocol (repeatable), to see `pumpbench
    /// conformance` catch it: ignores-watchdog, acks-start-unconfigured, wrong-config-nack,
    /// late-edges, batch-gap, accepts-bad-crc (--pty only), limit-before-invalid,
    /// wrong-version, cobs-254 (--pty only), trailing-01 (--pty only), unprompted-status.
    #[arg(long, value_name = "NAME")]
    pub deviate: Vec<Deviation>,
    /// With --pty: also make a symbolic link at PATH to the slave device (an existing
    /// symbolic link there is replaced), so that a host can reopen the same path after the
    /// unit restarts; removed when the unit stops.
    #[arg(long, value_name = "PATH", requires = "pty")]
    pub link: Option<std::path::PathBuf>,
}

fn parse_line(s: &str) -> Result<usize, String> {
    match s.to_ascii_lowercase().as_str() {
        "v1" | "0" => Ok(0),
        "c" | "1" => Ok(1),
        "v2" | "2" => Ok(2),
        _ => Err(format!("{s:?} is not a line (v1, c or v2)")),
    }
}

fn parse_drift(s: &str) -> Result<(usize, f64), String> {
    let (ch, v) = s
        .split_once(':')
        .ok_or_else(|| format!("{s:?}: expected CH:V_PER_S"))?;
    let ch: usize = ch
        .trim()
        .parse()
        .map_err(|_| format!("{ch:?} is not a channel number"))?;
    if ch >= CHANNELS {
        return Err(format!("channel {ch} does not exist (0–4)"));
    }
    let v: f64 = v
        .trim()
        .parse()
        .map_err(|_| format!("{v:?} is not a number"))?;
    if !v.is_finite() {
        return Err(format!("{v} V/s is not finite"));
    }
    Ok((ch, v))
}

impl SimUnitArgs {
    /// The unit settings these arguments describe.
    pub fn settings(&self) -> anyhow::Result<UnitSettings> {
        let mut s = UnitSettings::new(Pump::preset(self.pump));
        if !(self.max_p0_kpa.is_finite() && self.max_p0_kpa > 0.0 && self.max_p0_kpa <= 1e6) {
            bail!("--max-p0-kpa {} must be in (0, 1e6]", self.max_p0_kpa);
        }
        s.hardware_max_pa = (self.max_p0_kpa * 1e3).round() as i32;
        s.seed = self.seed;
        s.sensors.noise_v = self.noise_v;
        if !(self.r_sense.is_finite() && self.offset_pa.is_finite()) {
            bail!("--r-sense and --offset-pa must be finite");
        }
        s.sensors.r_sense_pa_s_per_m3 = self.r_sense * 1e9;
        s.sensors.offset_pa = self.offset_pa;
        s.capabilities.max_sample_rate_hz = self.max_sample_rate_hz;
        if !(8..=16).contains(&self.adc_bits) {
            bail!(
                "--adc-bits = {} is out of range; allowed [8, 16]",
                self.adc_bits
            );
        }
        s.capabilities.adc_bits = self.adc_bits;
        s.sensors.adc.bits = u32::from(self.adc_bits);
        s.capabilities.has_can = self.can.is_some();
        s.capabilities.has_serial = self.pty;
        s.faults.drop_tx_every = self.drop_every;
        s.faults.corrupt_tx_every = self.corrupt_every;
        s.faults.tx_latency = Duration::from_millis(self.latency_ms);
        for &line in &self.stuck {
            s.faults.stuck_from[line] = Some(UnitMicros(0));
        }
        for &(ch, v) in &self.drift {
            s.faults.drift_v_per_s[ch] = v;
        }
        if let Some(after) = self.self_vent_after_s {
            if !(after.is_finite() && after >= 0.0) {
                bail!("--self-vent-after-s {after} must be ≥ 0");
            }
            s.faults.heartbeat_deaf_from = Some(UnitMicros((after * 1e6).round() as u64));
        }
        if let Some(after) = self.unplug_after_s {
            if !(after.is_finite() && after >= 0.0) {
                bail!("--unplug-after-s {after} must be ≥ 0");
            }
            s.faults.unplug_at = Some(UnitMicros((after * 1e6).round() as u64));
            s.faults.unplug = Unplug::Silent;
        }
        s.faults.deviations = self.deviate.clone();
        Ok(s)
    }
}

/// Runs `pumpbench sim-unit` until Ctrl-C.
pub fn run(a: SimUnitArgs) -> anyhow::Result<()> {
    let unit = crate::cli::usage::usage(check(&a))?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    runtime.block_on(serve(a, unit))
}

/// The flags, before anything is opened: the unit they describe.
fn check(a: &SimUnitArgs) -> anyhow::Result<SimUnit> {
    let settings = a.settings()?;
    if a.can.is_some() && a.corrupt_every.is_some() {
        bail!("--corrupt-every works on --pty only (CAN frames are checked by the controller)");
    }
    if a.can.is_some() && a.deviate.contains(&Deviation::AcceptsBadCrc) {
        bail!("--deviate accepts-bad-crc works on --pty only (CAN frames are checked by the controller)");
    }
    if a.can.is_some() && a.deviate.contains(&Deviation::Cobs254) {
        bail!("--deviate cobs-254 works on --pty only (CAN frames carry no COBS)");
    }
    if a.can.is_some() && a.deviate.contains(&Deviation::TrailingCode) {
        bail!("--deviate trailing-01 works on --pty only (CAN frames carry no COBS)");
    }
    if let Some(iface) = &a.can {
        iface
            .parse::<CanSpec>()
            .with_context(|| format!("--can {iface:?}"))?;
    }
    SimUnit::new(settings).context("the simulated unit's settings")
}

async fn serve(a: SimUnitArgs, unit: SimUnit) -> anyhow::Result<()> {
    if !a.deviate.is_empty() {
        let names: Vec<&str> = a.deviate.iter().map(|d| d.name()).collect();
        eprintln!(
            "sim-unit: deliberately deviating from the spec: {}",
            names.join(", ")
        );
    }
    let cancel = CancellationToken::new();
    // SIGINT, SIGTERM (`kill`, systemd, `timeout`) and SIGHUP all stop the unit the same
    // way, so that its --link is removed.
    let on_signal = cancel.clone();
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).context("listening for SIGTERM")?;
        let mut hup = signal(SignalKind::hangup()).context("listening for SIGHUP")?;
        tokio::spawn(async move {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
                _ = hup.recv() => {}
            }
            on_signal.cancel();
        });
    }
    let outcome = if let Some(iface) = &a.can {
        let spec: CanSpec = iface.parse().with_context(|| format!("--can {iface:?}"))?;
        let (tx, rx) = open_can::<UnitMsg, HostMsg>(&spec)
            .await
            .with_context(|| format!("opening CAN {spec}"))?;
        eprintln!("sim-unit: serving on CAN {spec}; Ctrl-C to stop");
        run_unit(unit, tx, rx, cancel).await?
    } else {
        let pty = Pty::open()?;
        let path = pty.path().to_string();
        if let Some(link) = &a.link {
            make_link(link, &path)?;
        }
        let mut stdout = std::io::stdout();
        writeln!(stdout, "{path}").and_then(|()| stdout.flush())?;
        eprintln!("sim-unit: serving on {path}; Ctrl-C to stop");
        let (master, slave) = pty.into_streams();
        let outcome = serve_stream(unit, master, cancel).await;
        if let Some(link) = &a.link {
            // Only our own link: a newer unit may have replaced it.
            if std::fs::read_link(link).is_ok_and(|t| t == std::path::Path::new(&path)) {
                let _ = std::fs::remove_file(link);
            }
        }
        drop(slave);
        outcome?
    };
    match outcome {
        UnitOutcome::Cancelled => eprintln!("sim-unit: stopped"),
        UnitOutcome::HostDisconnected => eprintln!("sim-unit: the link closed"),
        UnitOutcome::Unplugged => eprintln!("sim-unit: unplugged (fault injection)"),
    }
    Ok(())
}

/// A symbolic link at `link` to `target`, replacing an existing symbolic link.
fn make_link(link: &std::path::Path, target: &str) -> anyhow::Result<()> {
    match std::fs::symlink_metadata(link) {
        Ok(m) if m.file_type().is_symlink() => std::fs::remove_file(link)
            .with_context(|| format!("--link {}: removing the old link", link.display()))?,
        Ok(_) => bail!(
            "--link {}: exists and is not a symbolic link; not replacing it",
            link.display()
        ),
        Err(_) => {}
    }
    std::os::unix::fs::symlink(target, link)
        .with_context(|| format!("--link {}: creating the link to {target}", link.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Wrap {
        #[command(flatten)]
        args: SimUnitArgs,
    }

    fn parse(argv: &[&str]) -> Result<SimUnitArgs, clap::Error> {
        Wrap::try_parse_from(std::iter::once("sim-unit").chain(argv.iter().copied()))
            .map(|w| w.args)
    }

    #[test]
    fn parses_and_builds_settings() {
        let a = parse(&[
            "--pty",
            "--pump",
            "II",
            "--seed",
            "7",
            "--noise-v",
            "0.001",
            "--stuck",
            "c",
            "--drift",
            "1:0.05",
            "--drop-every",
            "10",
        ])
        .unwrap();
        let s = a.settings().unwrap();
        assert_eq!(s.pump, Pump::preset(Preset::II));
        assert_eq!(s.seed, 7);
        assert_eq!(s.sensors.noise_v, 0.001);
        assert_eq!(s.faults.stuck_from[1], Some(UnitMicros(0)));
        assert_eq!(s.faults.drift_v_per_s[1], 0.05);
        assert_eq!(s.faults.drop_tx_every, Some(10));
        assert!(s.capabilities.has_serial && !s.capabilities.has_can);
        assert!(SimUnit::new(s).is_ok());
    }

    #[test]
    fn parses_deviations() {
        let a = parse(&[
            "--pty",
            "--deviate",
            "late-edges",
            "--deviate",
            "wrong-version",
        ])
        .unwrap();
        let s = a.settings().unwrap();
        assert_eq!(
            s.faults.deviations,
            [Deviation::LateEdges, Deviation::WrongVersion]
        );
        assert!(parse(&["--pty", "--deviate", "late"]).is_err());
        for d in Deviation::ALL {
            assert_eq!(d.name().parse::<Deviation>(), Ok(d));
        }
    }

    #[test]
    fn refuses_bad_arguments() {
        assert!(parse(&[]).is_err(), "needs --pty or --can");
        assert!(parse(&["--pty", "--can", "vcan0"]).is_err());
        assert!(parse(&["--pty", "--stuck", "x"]).is_err());
        assert!(parse(&["--pty", "--drift", "7:1"]).is_err());
        assert!(parse(&["--pty", "--drift", "1"]).is_err());
        let a = parse(&["--pty", "--noise-v=-1"]).unwrap();
        assert!(SimUnit::new(a.settings().unwrap()).is_err());
    }
}

//! The balance tasks that feed a session with [`MassReading`]s: an OHAUS balance on a
//! serial port, or the simulated balance that weighs the true pump's outflow.

use crate::{
    balance_port::{BalanceCommand, BalancePort},
    link::serial::SerialSpec,
    session::{BalanceFeed, MassReading},
};
use firmware_protocol::LineState;
use pumpbench_host_core::{
    events::{At, LogLevel, RunEvent},
    Nanos,
};
use pumpbench_model::{
    constants::WATER_DENSITY_20C_KG_M3,
    pump::{Drive, ModelOptions, Pump},
    sequence::{routes, Route},
    sim::PumpModel,
};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// Why a balance task stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BalanceTaskError {
    /// The port could not be opened.
    #[error("opening the balance on {port}: {source}")]
    Open {
        /// The port.
        port: String,
        /// Why.
        source: crate::link::LinkError,
    },
    /// Reading or writing the port failed.
    #[error("the balance on {port}: {source}")]
    Io {
        /// The port.
        port: String,
        /// Why.
        source: pumpbench_bench::balance::BalanceError,
    },
}

/// How long a balance may stay without a reading before the run is told (OHAUS balances
/// print several times a second in continuous mode).
pub const BALANCE_SILENCE: Duration = Duration::from_secs(5);

/// An OHAUS balance on a serial port: `CP`, then every reading stamped with its arrival
/// on the host clock (the session maps it to run time). Ends with `cancel` or when the
/// session stops listening. A balance that stays silent or sends only garbage for
/// [`BALANCE_SILENCE`], answers `ES`, or whose port fails is reported at once through
/// `out` ([`BalanceFeed::Note`]); the run goes on (uncalibrated if no reading comes).
pub async fn ohaus_balance(
    spec: SerialSpec,
    out: mpsc::Sender<BalanceFeed>,
    cancel: CancellationToken,
) -> Result<(), BalanceTaskError> {
    let port = spec.to_string();
    let warn = |text: String| BalanceFeed::Note {
        level: LogLevel::Warning,
        text,
    };
    let stream = match crate::link::serial::open_port(&spec) {
        Ok(s) => s,
        Err(source) => {
            let e = BalanceTaskError::Open { port, source };
            let _ = out
                .send(warn(format!("{e}; the run goes on without the balance")))
                .await;
            return Err(e);
        }
    };
    ohaus_balance_on(BalancePort::new(stream), &port, out, cancel).await
}

/// [`ohaus_balance`] on an opened stream (a serial port, a pseudo-terminal, memory);
/// `port` names it in the notes.
pub async fn ohaus_balance_on<S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin>(
    mut bal: BalancePort<S>,
    port: &str,
    out: mpsc::Sender<BalanceFeed>,
    cancel: CancellationToken,
) -> Result<(), BalanceTaskError> {
    let warn = |text: String| BalanceFeed::Note {
        level: LogLevel::Warning,
        text,
    };
    let result = ohaus_loop(&mut bal, port, &out, &cancel).await;
    if let Err(e) = &result {
        let _ = out
            .send(warn(format!("{e}; the run goes on without the balance")))
            .await;
    }
    // Best effort, bounded: a port nobody reads must not hold the run.
    let _ = tokio::time::timeout(
        Duration::from_millis(200),
        bal.send(BalanceCommand::StopPrinting),
    )
    .await;
    result
}

async fn ohaus_loop<S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin>(
    bal: &mut BalancePort<S>,
    port: &str,
    out: &mpsc::Sender<BalanceFeed>,
    cancel: &CancellationToken,
) -> Result<(), BalanceTaskError> {
    let io = |source| BalanceTaskError::Io {
        port: port.to_string(),
        source,
    };
    tokio::select! {
        biased;
        () = cancel.cancelled() => return Ok(()),
        r = tokio::time::timeout(BALANCE_SILENCE, bal.send(BalanceCommand::ContinuousPrint)) => match r {
            Ok(r) => r.map_err(io)?,
            Err(_) => return Err(io(pumpbench_bench::balance::BalanceError::Timeout {
                waited_ms: BALANCE_SILENCE.as_millis() as u64,
            })),
        },
    }
    let t0 = tokio::time::Instant::now();
    let mut silent = false;
    loop {
        let r = tokio::select! {
            biased;
            () = cancel.cancelled() => return Ok(()),
            r = tokio::time::timeout(BALANCE_SILENCE, bal.next_reading()) => r,
        };
        let note = match r {
            Ok(Ok(r)) => {
                if silent {
                    silent = false;
                    let back = BalanceFeed::Note {
                        level: LogLevel::Info,
                        text: format!("the balance on {port} sends readings again"),
                    };
                    if out.send(back).await.is_err() {
                        return Ok(());
                    }
                }
                let reading = MassReading {
                    at: At::Host(t0.elapsed().as_secs_f64()),
                    received: Some(r.received_at),
                    mass_kg: r.reading.mass_kg(),
                    stable: r.reading.stable,
                    raw_line: r.raw_line,
                };
                if out.send(BalanceFeed::Reading(reading)).await.is_err() {
                    return Ok(());
                }
                continue;
            }
            Ok(Err(pumpbench_bench::balance::BalanceError::ErrorReply)) => {
                format!(
                    "the balance on {port} answered ES (error): it did not take the print command"
                )
            }
            Ok(Err(e)) => return Err(io(e)),
            Err(_) if silent => continue,
            Err(_) => {
                silent = true;
                let c = bal.counters();
                format!(
                    "no reading from the balance on {port} for {} s ({} lines received, {} malformed): check the cable, its baud rate (OHAUS default 9600 8N1) and that it prints; Q(t) stays uncalibrated until readings come",
                    BALANCE_SILENCE.as_secs(),
                    c.lines,
                    c.malformed
                )
            }
        };
        let note = BalanceFeed::Note {
            level: LogLevel::Warning,
            text: note,
        };
        if out.send(note).await.is_err() {
            return Ok(());
        }
    }
}

/// The simulated balance's settings.
#[derive(Debug, Clone)]
pub struct SimBalance {
    /// The pump's true parameters.
    pub truth: Pump,
    /// Model options.
    pub options: ModelOptions,
    /// p0, f, sequence.
    pub drive: Drive,
    /// Seed of the reading noise.
    pub seed: u64,
    /// Reading period.
    pub period: Duration,
    /// An experiment plan's drives, one per segment (empty: a single run at `drive`); a
    /// `/plan/segment` event restarts the true pump at its segment's drive.
    pub segments: Vec<Drive>,
}

/// The simulated balance: the true pump's model follows the unit's schedule (anchored by
/// the first non-vented step event on the run's time axis, so lost frames do not change
/// the truth) and gives the outlet volume; the mass of water (0.1 mg resolution, seeded
/// noise of 0.1 mg RMS) is read every `period` at the run time of the latest samples.
/// `events` carries the run's step events and raw batches (a bus subscriber).
pub async fn simulated_balance(
    s: SimBalance,
    mut events: mpsc::Receiver<(Nanos, RunEvent)>,
    out: mpsc::Sender<BalanceFeed>,
    cancel: CancellationToken,
) {
    let Ok(mut model) = PumpModel::new(&s.truth, &s.options, s.drive.p0_pa, 1e-3) else {
        return;
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(s.seed ^ 0x0ba1_a4ce);
    let Ok(noise) = Normal::new(0.0, 0.1e-6) else {
        return;
    };
    let mut drive = s.drive.clone();
    let mut n = drive.sequence.len() as u64;
    let mut step_s = 1.0 / drive.freq_hz;
    // Run time of the model's t = 0 (the warm-up edge).
    let mut origin_s: Option<f64> = None;
    let mut latest_s = f64::NEG_INFINITY;
    let mut next_edge: u64 = 0;
    // The next planned segment's drive, and the last segment's setpoint (µL/s, p0 kPa,
    // steps): a setpoint's trim segments are not among the planned ones.
    let mut planned: usize = 0;
    let mut last_target: Option<(f64, f64, u32)> = None;
    let mut last_v = [0.0; 3];
    let mut volume = 0.0;
    let mut tick = tokio::time::interval(s.period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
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
            m = events.recv() => match m {
                None => break,
                Some((_, RunEvent::RawBatch(b))) => latest_s = latest_s.max(b.t_s),
                Some((_, RunEvent::Step(st))) => {
                    let vented = [st.lines.v1_state, st.lines.c_state, st.lines.v2_state]
                        .iter()
                        .all(|c| *c == LineState::Vented.code());
                    if origin_s.is_none() && !vented {
                        let k = u64::from(st.cycle_index) * n + u64::from(st.step_index);
                        origin_s = Some(if u64::from(st.step_index) >= n {
                            st.t_s
                        } else {
                            st.t_s - (k + n) as f64 * step_s
                        });
                        model.command(drive.sequence.warm_up_states());
                    }
                }
                Some((_, RunEvent::PlanSegment(seg))) => {
                    // The unit re-pressurises its lines at the segment's configuration: the
                    // true pump restarts at rest at the warm-up edge, the water weighed so
                    // far stays on the balance.
                    // A planned segment's drive (its table; p0 and f as the event says), or
                    // a setpoint's trim segment, inserted after the segment it trims (the
                    // same target, p0 and table length: that segment's table at its f).
                    let trim = seg.target_q_ul_s.is_some()
                        && last_target.is_some_and(|(q, p, n)| {
                            Some(q) == seg.target_q_ul_s && p == seg.p0_kpa && n == seg.steps
                        });
                    let sequence = if trim {
                        drive.sequence.clone()
                    } else {
                        let table = s.segments.get(planned).map(|d| d.sequence.clone());
                        planned += 1;
                        table.unwrap_or_else(|| drive.sequence.clone())
                    };
                    last_target = seg.target_q_ul_s.map(|q| (q, seg.p0_kpa, seg.steps));
                    let d = Drive {
                        p0_pa: seg.p0_kpa * 1e3,
                        freq_hz: seg.f_hz,
                        sequence,
                    };
                    let d = &d;
                    if let Some(origin) = origin_s {
                        let t = seg.t_s - origin;
                        if t > 0.0 {
                            advance(&mut model, t, &mut last_v, &mut volume);
                        }
                    }
                    let Ok(fresh) = PumpModel::new(&s.truth, &s.options, d.p0_pa, 1e-3) else { continue };
                    model = fresh;
                    drive = d.clone();
                    n = drive.sequence.len() as u64;
                    step_s = 1.0 / drive.freq_hz;
                    origin_s = Some(seg.t_s);
                    next_edge = 0;
                    last_v = model.volumes_m3();
                    model.command(drive.sequence.warm_up_states());
                }
                Some(_) => {}
            },
            _ = tick.tick() => {
                let Some(origin) = origin_s else { continue };
                let t = latest_s - origin;
                if t.is_nan() || t <= 0.0 {
                    continue;
                }
                let t0 = n as f64 * step_s;
                while t0 + next_edge as f64 * step_s <= t {
                    advance(&mut model, t0 + next_edge as f64 * step_s, &mut last_v, &mut volume);
                    model.command(drive.sequence.states(next_edge as usize));
                    next_edge += 1;
                }
                advance(&mut model, t, &mut last_v, &mut volume);
                let mass = tare_kg + volume * WATER_DENSITY_20C_KG_M3 + noise.sample(&mut rng);
                let mass = (mass / 1e-7).round() * 1e-7; // 0.1 mg resolution
                let line = format!("{:>12.4} g", mass * 1e3);
                let reading = MassReading { at: At::Run(origin + t), received: None, mass_kg: mass, stable: true, raw_line: line };
                if out.send(BalanceFeed::Reading(reading)).await.is_err() {
                    break;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncWriteExt;

    /// Runs the OHAUS task on one end of a memory pipe for `run` of virtual time while
    /// `device` plays the balance; returns the notes and readings it handed on, and how
    /// the task ended once cancelled.
    async fn drive<F, Fut>(run: Duration, device: F) -> (Vec<BalanceFeed>, bool)
    where
        F: FnOnce(tokio::io::DuplexStream) -> Fut,
        Fut: std::future::Future<Output = ()> + Send + 'static,
    {
        let (host, dev) = tokio::io::duplex(4096);
        let (tx, mut rx) = mpsc::channel(64);
        let cancel = CancellationToken::new();
        let task = tokio::spawn(ohaus_balance_on(
            BalancePort::new(host),
            "test-port",
            tx,
            cancel.clone(),
        ));
        let dev_task = tokio::spawn(device(dev));
        tokio::time::sleep(run).await;
        cancel.cancel();
        let ended_ok = task.await.expect("task").is_ok();
        dev_task.abort();
        let mut got = Vec::new();
        while let Ok(m) = rx.try_recv() {
            got.push(m);
        }
        (got, ended_ok)
    }

    /// The device side: a reading every 200 ms, every third one marked unstable (`?`), as
    /// an OHAUS prints them.
    async fn print_readings(dev: &mut tokio::io::DuplexStream) {
        for i in 0u32.. {
            let line = if i % 3 == 2 {
                "     20.0003 g ?\r\n"
            } else {
                "     20.0001 g  \r\n"
            };
            let _ = dev.write_all(line.as_bytes()).await;
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    /// At least 5 readings of [`print_readings`], each keeping the line as the balance sent
    /// it (stability mark included) and stamped on arrival, unstable ones among them.
    fn check_raw_lines(feed: &[BalanceFeed]) {
        let readings: Vec<&MassReading> = feed
            .iter()
            .filter_map(|f| match f {
                BalanceFeed::Reading(r) => Some(r),
                _ => None,
            })
            .collect();
        assert!(readings.len() >= 5, "{feed:?}");
        for r in &readings {
            let want = if r.stable {
                "     20.0001 g  "
            } else {
                "     20.0003 g ?"
            };
            assert_eq!(r.raw_line, want, "{r:?}");
            assert!(r.received.is_some(), "stamped on arrival");
        }
        assert!(readings.iter().any(|r| !r.stable));
    }

    fn warnings(feed: &[BalanceFeed]) -> Vec<&str> {
        feed.iter()
            .filter_map(|f| match f {
                BalanceFeed::Note {
                    level: LogLevel::Warning,
                    text,
                } => Some(text.as_str()),
                _ => None,
            })
            .collect()
    }

    #[tokio::test(start_paused = true)]
    async fn a_silent_balance_is_reported_once_and_the_task_ends_with_the_run() {
        let (feed, ok) = drive(Duration::from_secs(12), |dev| async move {
            // Holds the port open and never answers.
            let _dev = dev;
            std::future::pending::<()>().await;
        })
        .await;
        assert!(ok);
        let w = warnings(&feed);
        assert_eq!(w.len(), 1, "{feed:?}");
        assert!(w[0].contains("no reading from the balance on test-port for 5 s"));
        assert!(w[0].contains("0 lines received"));
    }

    #[tokio::test(start_paused = true)]
    async fn garbage_is_counted_then_readings_resume() {
        let (feed, ok) = drive(Duration::from_secs(14), |mut dev| async move {
            for _ in 0..40 {
                let _ = dev.write_all(b"\x01\xfe#garbage!\r\n").await;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            print_readings(&mut dev).await;
        })
        .await;
        assert!(ok);
        check_raw_lines(&feed);
        let w = warnings(&feed);
        assert_eq!(w.len(), 1, "{feed:?}");
        assert!(w[0].contains("malformed"), "{}", w[0]);
        assert!(!w[0].contains(" 0 malformed"), "{}", w[0]);
        let back = feed.iter().position(|f| {
            matches!(f, BalanceFeed::Note { level: LogLevel::Info, text } if text.contains("again"))
        });
        let first_reading = feed
            .iter()
            .position(|f| matches!(f, BalanceFeed::Reading(_)));
        assert!(back.is_some() && first_reading > back, "{feed:?}");
    }

    #[tokio::test(start_paused = true)]
    async fn an_error_reply_is_reported_and_reading_goes_on() {
        let (feed, ok) = drive(Duration::from_secs(2), |mut dev| async move {
            let _ = dev.write_all(b"ES\r\n").await;
            print_readings(&mut dev).await;
        })
        .await;
        assert!(ok);
        check_raw_lines(&feed);
        assert!(warnings(&feed)[0].contains("answered ES"));
    }

    #[tokio::test(start_paused = true)]
    async fn a_lost_port_is_reported_and_ends_the_task_with_the_error() {
        let (host, dev) = tokio::io::duplex(64);
        let (tx, mut rx) = mpsc::channel(8);
        drop(dev);
        let r = ohaus_balance_on(
            BalancePort::new(host),
            "test-port",
            tx,
            CancellationToken::new(),
        )
        .await;
        assert!(r.is_err());
        let Some(BalanceFeed::Note { level, text }) = rx.recv().await else {
            panic!("no note")
        };
        assert_eq!(level, LogLevel::Warning);
        assert!(text.contains("goes on without the balance"), "{text}");
    }
}

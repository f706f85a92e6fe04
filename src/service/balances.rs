//! The balance tasks that feed a session with [`MassReading`]s: an OHAUS balance on a
//! serial port, or the simulated balance that weighs the true pump's outflow.

use super::events::{At, RunEvent};
use super::session::MassReading;
use crate::balance::{BalanceCommand, BalancePort};
use crate::link::serial::SerialSpec;
use crate::model::constants::WATER_DENSITY_20C_KG_M3;
use crate::model::pump::{Drive, ModelOptions, Pump};
use crate::model::sequence::{routes, Route};
use crate::model::sim::PumpModel;
use crate::record::Nanos;
use firmware_protocol::LineState;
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
        source: crate::balance::BalanceError,
    },
}

/// An OHAUS balance on a serial port: `CP`, then every reading stamped with its arrival
/// on the host clock (the session maps it to run time). Ends with `cancel` or when the
/// session stops listening.
pub async fn ohaus_balance(
    spec: SerialSpec,
    out: mpsc::Sender<MassReading>,
    cancel: CancellationToken,
) -> Result<(), BalanceTaskError> {
    let port = spec.to_string();
    let stream =
        crate::link::serial::open_port(&spec).map_err(|source| BalanceTaskError::Open {
            port: port.clone(),
            source,
        })?;
    let mut bal = BalancePort::new(stream);
    let io = |source| BalanceTaskError::Io {
        port: port.clone(),
        source,
    };
    bal.send(BalanceCommand::ContinuousPrint)
        .await
        .map_err(io)?;
    let t0 = tokio::time::Instant::now();
    loop {
        let r = tokio::select! {
            biased;
            () = cancel.cancelled() => break,
            r = bal.next_reading() => r.map_err(io)?,
        };
        let reading = MassReading {
            at: At::Host(t0.elapsed().as_secs_f64()),
            mass_kg: r.reading.mass_kg(),
            stable: r.reading.stable,
            raw_line: crate::balance::format_reading(&r.reading),
        };
        if out.send(reading).await.is_err() {
            break;
        }
    }
    let _ = bal.send(BalanceCommand::StopPrinting).await;
    Ok(())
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
}

/// The simulated balance: the true pump's model follows the unit's schedule (anchored by
/// the first non-vented step event on the run's time axis, so lost frames do not change
/// the truth) and gives the outlet volume; the mass of water (0.1 mg resolution, seeded
/// noise of 0.1 mg RMS) is read every `period` at the run time of the latest samples.
/// `events` carries the run's step events and raw batches (a bus subscriber).
pub async fn simulated_balance(
    s: SimBalance,
    mut events: mpsc::Receiver<(Nanos, RunEvent)>,
    out: mpsc::Sender<MassReading>,
    cancel: CancellationToken,
) {
    let Ok(mut model) = PumpModel::new(&s.truth, &s.options, s.drive.p0_pa, 1e-3) else {
        return;
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(s.seed ^ 0x0ba1_a4ce);
    let Ok(noise) = Normal::new(0.0, 0.1e-6) else {
        return;
    };
    let n = s.drive.sequence.len() as u64;
    let step_s = 1.0 / s.drive.freq_hz;
    // Run time of the model's t = 0 (the warm-up edge).
    let mut origin_s: Option<f64> = None;
    let mut latest_s = f64::NEG_INFINITY;
    let mut next_edge: u64 = 0;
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
                        model.command(s.drive.sequence.warm_up_states());
                    }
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
                    model.command(s.drive.sequence.states(next_edge as usize));
                    next_edge += 1;
                }
                advance(&mut model, t, &mut last_v, &mut volume);
                let mass = tare_kg + volume * WATER_DENSITY_20C_KG_M3 + noise.sample(&mut rng);
                let mass = (mass / 1e-7).round() * 1e-7; // 0.1 mg resolution
                let line = format!("{:>12.4} g", mass * 1e3);
                let reading = MassReading { at: At::Run(origin + t), mass_kg: mass, stable: true, raw_line: line };
                if out.send(reading).await.is_err() {
                    break;
                }
            }
        }
    }
}

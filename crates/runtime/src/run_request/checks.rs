//! The checks of a request's settings: what does not go with the link or with each other,
//! the ranges, and the checks every drive of a run takes.

use super::{in_unit, RunRequest, RunRequestError};
use crate::{link::LinkSpec, plan::ClockKind};
use pumpbench_host_core::table::unit_table;
use pumpbench_model::{constants::M3_PER_UL, pump::Drive};
use std::time::Duration;

/// Settings that do not apply to the link, or contradict each other: refused, naming
/// both; then the ranges of the link's, the balance's and the simulated unit's settings.
pub(super) fn refuse_conflicts(r: &RunRequest) -> Result<(), RunRequestError> {
    let sim = r.link == LinkSpec::Memory;
    if !sim {
        refuse_sim_only(r)?;
    }
    if sim && r.balance.is_some() {
        return Err(RunRequestError::refused("--balance", "--balance does not go with --sim: the simulated unit comes with a simulated balance (give --q-av-ul-s to replace it)"));
    }
    if r.balance.is_some() && r.q_av_m3_s.is_some() {
        return Err(RunRequestError::refused(
            "--balance",
            "--balance and --q-av-ul-s both give Q_av; keep one",
        ));
    }
    if let Some(q) = r.q_av_m3_s {
        if !(q > 0.0 && q <= 1000.0 * M3_PER_UL) {
            let q = in_unit(q, M3_PER_UL);
            return Err(RunRequestError::out_of_range(
                "--q-av-ul-s",
                q,
                "(0, 1000] µL/s",
            ));
        }
    }
    refuse_sim_ranges(r)?;
    if !(r.pressure_limit_pa > 0.0 && r.pressure_limit_pa <= 1000e3) {
        return Err(RunRequestError::out_of_range(
            "--pressure-limit-kpa",
            in_unit(r.pressure_limit_pa, 1e3),
            "(0, 1000]",
        ));
    }
    if !(1..=100_000).contains(&r.sample_rate_hz) {
        return Err(RunRequestError::out_of_range(
            "--sample-rate-hz",
            r.sample_rate_hz,
            "[1, 100000]",
        ));
    }
    if r.clock == ClockKind::Virtual && !sim {
        return Err(RunRequestError::refused(
            "--sim-clock",
            "--sim-clock virtual needs --sim (a real unit runs on the wall clock)",
        ));
    }
    if r.start_time_unix_ns.is_some() && r.clock != ClockKind::Virtual {
        return Err(RunRequestError::refused(
            "--start-time",
            "--start-time goes with --sim-clock virtual (a real run starts when it starts)",
        ));
    }
    Ok(())
}

/// With a real unit: the simulated unit's settings refused, and Q_av's source and the
/// calibration's k required.
fn refuse_sim_only(r: &RunRequest) -> Result<(), RunRequestError> {
    let link = r.link.flag();
    let mut sim_only: Vec<(&'static str, bool)> = vec![
        ("--truth", r.truth.is_some()),
        ("--sim-unplug-after-s", r.sim_unplug_after_s.is_some()),
        ("--noise-v", r.noise_v.is_some()),
        ("--seed", r.seed.is_some()),
        ("--sim-drop-every", r.sim_drop_every.is_some()),
        ("--sim-corrupt-every", r.sim_corrupt_every.is_some()),
    ];
    sim_only.extend(r.pump.truth_overrides());
    sim_only.extend([
        ("--sim-clock", r.clock != ClockKind::Real),
        ("--start-time", r.start_time_unix_ns.is_some()),
    ]);
    if let Some((flag, _)) = sim_only.iter().find(|(_, given)| *given) {
        let why = match *flag {
            "--sim-clock" => "a real unit runs on the wall clock",
            "--start-time" => "a real run starts when it starts",
            "--sim-unplug-after-s" | "--noise-v" | "--seed" | "--sim-drop-every"
            | "--sim-corrupt-every" => "it configures the simulated unit",
            _ => "it describes the simulated pump's truth, which a real unit's pump does not take; give the host's nominal pump with --pump or --config FILE",
        };
        return Err(RunRequestError::refused(
            flag,
            format!("{flag} goes with --sim, not with {link}: {why}"),
        ));
    }
    if r.q_av_m3_s.is_none() && r.balance.is_none() {
        return Err(RunRequestError::refused("--q-av-ul-s", "with a real unit give --q-av-ul-s (Q_av measured by hand) or --balance PORT (an OHAUS balance)"));
    }
    if r.mean_factor.is_none() {
        return Err(RunRequestError::refused("--mean-factor", format!("with {link} give --mean-factor K, the k of the calibration Q = k·ΔP·Q_av/∫ΔP: 2 for the paper's open connection scheme, 1 when the sensors see the whole outlet flow (as `pumpbench sim-unit`'s do); the host cannot tell which from the unit")));
    }
    Ok(())
}

/// The simulated unit's noise and faults.
fn refuse_sim_ranges(r: &RunRequest) -> Result<(), RunRequestError> {
    if let Some(v) = r.noise_v {
        if !(0.0..=1.0).contains(&v) {
            return Err(RunRequestError::out_of_range("--noise-v", v, "[0, 1] V"));
        }
    }
    for (flag, n) in [
        ("--sim-drop-every", r.sim_drop_every),
        ("--sim-corrupt-every", r.sim_corrupt_every),
    ] {
        if n == Some(0) {
            return Err(RunRequestError::out_of_range(flag, 0, "[1, 2^64)"));
        }
    }
    if let Some(s) = r.sim_unplug_after_s {
        if !(s.is_finite() && (0.0..=7.0 * 86_400.0).contains(&s)) {
            return Err(RunRequestError::out_of_range(
                "--sim-unplug-after-s",
                s,
                "[0, 604800] s",
            ));
        }
    }
    Ok(())
}

/// The zero reading's length.
pub(super) fn refuse_zero_s(r: &RunRequest) -> Result<(), RunRequestError> {
    if !(r.zero_s >= 0.0 && r.zero_s <= 60.0) {
        return Err(RunRequestError::out_of_range(
            "--zero-s", r.zero_s, "[0, 60]",
        ));
    }
    Ok(())
}

/// The reconnection's length, the calibration's k and the ADC.
pub(super) fn refuse_acquisition_ranges(
    r: &RunRequest,
    mean_factor: f64,
) -> Result<(), RunRequestError> {
    if !(r.reconnect_timeout_s >= 0.0 && r.reconnect_timeout_s <= 86_400.0) {
        return Err(RunRequestError::out_of_range(
            "--reconnect-timeout-s",
            r.reconnect_timeout_s,
            "[0, 86400]",
        ));
    }
    if !(mean_factor > 0.0 && mean_factor <= 10.0) {
        return Err(RunRequestError::out_of_range(
            "--mean-factor",
            mean_factor,
            "(0, 10]",
        ));
    }
    if !(8..=16).contains(&r.adc_bits) {
        return Err(RunRequestError::out_of_range(
            "--adc-bits",
            r.adc_bits,
            "[8, 16]",
        ));
    }
    if !(r.adc_vref_v > 0.0 && r.adc_vref_v <= 50.0) {
        return Err(RunRequestError::out_of_range(
            "--adc-vref-v",
            r.adc_vref_v,
            "(0, 50] V",
        ));
    }
    Ok(())
}

/// A run must be able to measure: steps of a few samples, and (with a duration) the
/// warm-up plus two whole cycles.
fn refuse_unmeasurable(
    r: &RunRequest,
    duration: Option<Duration>,
    freq_hz: f64,
    steps: usize,
) -> Result<(), RunRequestError> {
    const MIN_SAMPLES_PER_STEP: f64 = 5.0;
    let per_step = f64::from(r.sample_rate_hz) / freq_hz;
    if per_step < MIN_SAMPLES_PER_STEP {
        return Err(RunRequestError::refused(
            "--freq-hz",
            format!(
                "--freq-hz {freq_hz} at --sample-rate-hz {}: {per_step:.2} samples per step; at least {MIN_SAMPLES_PER_STEP} are needed to see a step (lower --freq-hz or raise --sample-rate-hz)",
                r.sample_rate_hz
            ),
        ));
    }
    if let Some(d) = duration {
        let cycle_s = steps as f64 / freq_hz;
        let min_s = 3.0 * cycle_s;
        if d.as_secs_f64() < min_s - 1e-9 {
            return Err(RunRequestError::refused(
                "--duration",
                format!(
                    "--duration {} s is shorter than the warm-up cycle plus two whole cycles ({min_s} s at {freq_hz} Hz with {steps} steps): nothing steady could be measured",
                    d.as_secs_f64()
                ),
            ));
        }
    }
    Ok(())
}

/// The checks every drive of a run takes (a single run's, and every segment of a plan):
/// the drive's ranges, the samples per step, the warm-up and two cycles within
/// `duration`, p0 within the pressure limit, the table on the wire.
pub(super) fn check_drive(
    r: &RunRequest,
    drive: &Drive,
    duration: Option<Duration>,
) -> Result<(), RunRequestError> {
    drive.validate()?;
    refuse_unmeasurable(r, duration, drive.freq_hz, drive.sequence.len())?;
    if drive.p0_pa > r.pressure_limit_pa {
        return Err(RunRequestError::refused(
            "--p0-kpa",
            format!(
                "p0_kpa = {} is above --pressure-limit-kpa {}",
                drive.p0_pa / 1e3,
                in_unit(r.pressure_limit_pa, 1e3)
            ),
        ));
    }
    wire_table(&drive.sequence)?;
    Ok(())
}

/// The sequence as the unit's table (at most `MAX_SEQUENCE_STEPS` steps).
pub(super) fn wire_table(
    seq: &pumpbench_model::sequence::Sequence,
) -> Result<
    heapless::Vec<firmware_protocol::LineStates, { firmware_protocol::MAX_SEQUENCE_STEPS }>,
    RunRequestError,
> {
    unit_table(seq).map_err(|n| {
        RunRequestError::refused(
            "sequence.steps",
            format!(
                "sequence.steps: {n} steps; at most {} go on the wire",
                firmware_protocol::MAX_SEQUENCE_STEPS
            ),
        )
    })
}

//! The run's configurations from its checked drives: the unit's, the core's and the
//! sequencer's, the recording's metadata, the simulated unit and the balance.

use super::{
    checks::{refuse_acquisition_ranges, wire_table},
    segments::Drives,
    PlannedRun, RunRequest, RunRequestError,
};
use crate::{
    balances::SimBalance,
    disk::{estimate_bytes_per_s, DiskPlan, FreeSpaceSource},
    link::LinkSpec,
    plan::{BalancePlan, ClockKind, RunPlan},
};
use firmware_protocol::{ChannelMask, UnitConfig};
use pumpbench_bench::sensor::CHANNELS;
use pumpbench_host_core::{
    core::{CoreConfig, QavMode, SegmentConfig, REZERO_SETTLE_S},
    sequencer::{ReconnectPolicy, SegmentSettings, SequencerConfig},
    signal::{calib::CalibratorSettings, chain::SensorChainSettings},
    table::line_states,
};
use pumpbench_model::pump::Pump;
use pumpbench_record::{RecorderOptions, RunMetadata};
use pumpbench_unit::UnitSettings;
use std::{path::PathBuf, time::Duration};

/// The plan from the checked drives and the simulated pump's truth.
pub(super) fn plan(r: &RunRequest, d: Drives, truth: Pump) -> Result<PlannedRun, RunRequestError> {
    let opts = r.options;
    let table = wire_table(&d.drive.sequence)?;
    r.link
        .check_capacity(CHANNELS as u8, r.sample_rate_hz, opts.samples_per_batch)?;
    let unit_config = UnitConfig {
        p0_pa: [d.drive.p0_pa.round() as i32; 3],
        pressure_limit_pa: r.pressure_limit_pa.round() as i32,
        sample_rate_hz: r.sample_rate_hz,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: opts.samples_per_batch,
        sequence: table,
        step_period_us: (1e6 / d.drive.freq_hz).round() as u32,
        heartbeat_timeout_ms: opts.heartbeat_timeout_ms(),
    };
    let core = core_config(r, &d)?;
    let metadata = metadata(r, &d, &truth, &core)?;
    let seq = sequencer_config(r, &d, unit_config)?;
    let sim_unit = (r.link == LinkSpec::Memory).then(|| sim_unit(r, &d, &truth, &core));
    let balance = match (&r.link, &r.balance) {
        (LinkSpec::Memory, _) => BalancePlan::Sim(Box::new(SimBalance {
            truth,
            options: d.model.options,
            drive: d.drive.clone(),
            seed: r.seed(),
            period: opts.balance_period,
            segments: d.segments.iter().map(|s| s.drive.clone()).collect(),
        })),
        (_, Some(port)) => BalancePlan::Ohaus(port.clone()),
        (_, None) => BalancePlan::None,
    };
    let plan = RunPlan {
        link: r.link.clone(),
        sim_unit,
        core,
        seq,
        balance,
        output: r.output.clone().unwrap_or_else(default_output),
        recorder: RecorderOptions {
            create_dirs: true,
            overwrite: r.overwrite,
            ..RecorderOptions::default()
        },
        metadata,
        clock: r.clock,
        start_time_unix_ns: r.start_time_unix_ns,
        stats_period: opts.stats_period,
        split: r.split,
        disk: Some(DiskPlan {
            bytes_per_s: estimate_bytes_per_s(ChannelMask::ALL.0.count_ones(), r.sample_rate_hz),
            margin_bytes: r.disk_margin_bytes,
            source: FreeSpaceSource::System,
        }),
        duration_s: planned_duration_s(r, &d),
    };
    plan.validate()?;
    Ok(PlannedRun {
        plan,
        setpoint: d.choice,
    })
}

/// A timestamped name under `recordings-out/`.
fn default_output() -> PathBuf {
    let secs = pumpbench_host_core::Nanos::now_unix().0 / 1_000_000_000;
    PathBuf::from("recordings-out").join(format!("run-{secs}.mcap"))
}

/// The run's planned length, for the disk-space check (None: until cancelled).
fn planned_duration_s(r: &RunRequest, d: &Drives) -> Option<f64> {
    if d.segments.is_empty() || d.setpoint.is_some() {
        return r.duration.map(|t| t.as_secs_f64());
    }
    Some(
        d.segments
            .iter()
            .map(|s| {
                // A setpoint segment's trim segments fill its planned length.
                s.setpoint
                    .map_or(s.duration_s(), |sp| sp.total_s.max(s.duration_s()))
                    + rezero_length(s, r.zero_s).as_secs_f64()
            })
            .sum(),
    )
}

/// How long the unit is vented for a segment's zero reading between segments (none: zero).
fn rezero_length(s: &SegmentConfig, zero_s: f64) -> Duration {
    if s.rezero {
        Duration::from_secs_f64(REZERO_SETTLE_S + zero_s)
    } else {
        Duration::ZERO
    }
}

/// The host core: the nominal pump, the drive, the signal chain, the calibration, Q_av's
/// source, the segments and the setpoint (the acquisition's ranges checked first).
fn core_config(r: &RunRequest, d: &Drives) -> Result<CoreConfig, RunRequestError> {
    let steps = d.drive.sequence.len();
    let cycle_s = steps as f64 / d.drive.freq_hz;
    let mut calib = CalibratorSettings::from_sequence(steps, 1.0 / d.drive.freq_hz);
    calib.first_steady_cycle = d.segments.first().map_or(1, |s| s.settle_cycles);
    // A gap of `max_sample_gap_samples` sample periods or more abandons the cycles it
    // falls in (a lost link).
    calib.max_sample_gap_s = r.options.max_sample_gap_s(r.sample_rate_hz);
    // A real link needs a mean factor (checked first); the simulated unit's sensors see
    // the whole outlet flow.
    calib.mean_factor = r.mean_factor.unwrap_or(1.0);
    refuse_acquisition_ranges(r, calib.mean_factor)?;
    let chain = SensorChainSettings::ratiometric(pumpbench_bench::sensor::Adc {
        bits: r.adc_bits as u32,
        vref_v: r.adc_vref_v,
    });
    let q_av = match r.q_av_m3_s {
        Some(q) => QavMode::Given { q_av_m3_s: q },
        None => QavMode::balance(2.0 * cycle_s),
    };
    let mut core = CoreConfig::new(d.nominal.clone(), d.drive.clone(), r.sample_rate_hz, q_av);
    core.options = d.model.options;
    core.chain = chain;
    core.calibrator = calib;
    core.segments = d.segments.clone();
    core.setpoint = d.setpoint;
    Ok(core)
}

/// The recording's metadata: `run_config` (the command line, the pumps, the drive, the
/// acquisition, the link, the clock, the seed, the lab's metadata, the plan, the core's
/// configuration) and `calibration` (the sensor chain, the mean factor).
fn metadata(
    r: &RunRequest,
    d: &Drives,
    truth: &Pump,
    core: &CoreConfig,
) -> Result<RunMetadata, RunRequestError> {
    let mut metadata = RunMetadata::default();
    let rc = &mut metadata.run_config;
    rc.insert("cli_args".into(), r.cli_args.clone());
    rc.insert("pump_nominal".into(), serde_json::to_string(&d.nominal)?);
    if r.link == LinkSpec::Memory {
        // Only the simulated pump's truth is known; a real unit's recording has none.
        rc.insert("pump_truth".into(), serde_json::to_string(truth)?);
    }
    rc.insert("p0_kpa".into(), (d.drive.p0_pa / 1e3).to_string());
    rc.insert("freq_hz".into(), d.drive.freq_hz.to_string());
    rc.insert(
        "sequence".into(),
        serde_json::to_string(&d.drive.sequence.to_bits())?,
    );
    rc.insert("sample_rate_hz".into(), r.sample_rate_hz.to_string());
    rc.insert(
        "samples_per_batch".into(),
        r.options.samples_per_batch.to_string(),
    );
    rc.insert(
        "model_options".into(),
        serde_json::to_string(&d.model.options)?,
    );
    rc.insert("link".into(), r.link.to_string());
    rc.insert(
        "clock".into(),
        match r.clock {
            ClockKind::Real => "real",
            ClockKind::Virtual => "virtual",
        }
        .into(),
    );
    rc.insert("seed".into(), r.seed().to_string());
    rc.insert("meta".into(), serde_json::to_string(&r.meta)?);
    if let Some(n) = &r.note {
        rc.insert("note".into(), n.clone());
    }
    if let Some(t) = &d.plan_text {
        rc.insert("plan".into(), t.clone());
    }
    rc.insert("core_config".into(), serde_json::to_string(core)?);
    metadata
        .calibration
        .insert("sensor_chain".into(), serde_json::to_string(&core.chain)?);
    metadata.calibration.insert(
        "mean_factor".into(),
        core.calibrator.mean_factor.to_string(),
    );
    Ok(metadata)
}

/// The sequencer: the unit's configuration, the warm-up, the zero reading, the
/// reconnection, the timeouts and the later segments' unit settings.
fn sequencer_config(
    r: &RunRequest,
    d: &Drives,
    unit_config: UnitConfig,
) -> Result<SequencerConfig, RunRequestError> {
    let opts = r.options;
    let next_segments = d
        .segments
        .iter()
        .skip(1)
        .map(|s| {
            let mut uc = unit_config.clone();
            uc.p0_pa = [s.drive.p0_pa.round() as i32; 3];
            uc.step_period_us = (1e6 / s.drive.freq_hz).round() as u32;
            uc.sequence = wire_table(&s.drive.sequence)?;
            Ok(SegmentSettings {
                unit_config: uc,
                warm_up: line_states(s.drive.sequence.warm_up_states()),
                steps: s.drive.sequence.len(),
                duration: Duration::from_secs_f64(s.duration_s()),
                zero: rezero_length(s, r.zero_s),
            })
        })
        .collect::<Result<Vec<_>, RunRequestError>>()?;
    Ok(SequencerConfig {
        zero: Duration::from_secs_f64(r.zero_s),
        reconnect: if r.reconnect_timeout_s > 0.0 {
            ReconnectPolicy {
                give_up_after: Duration::from_secs_f64(r.reconnect_timeout_s),
                ..ReconnectPolicy::default()
            }
        } else {
            ReconnectPolicy::NEVER
        },
        reconnects: r.link != LinkSpec::Memory,
        next_segments,
        ..opts.sequencer_config(
            unit_config,
            line_states(d.drive.sequence.warm_up_states()),
            d.drive.sequence.len(),
            d.duration,
        )
    })
}

/// The simulated unit: the true pump, its noise, seed, faults and ADC.
fn sim_unit(r: &RunRequest, d: &Drives, truth: &Pump, core: &CoreConfig) -> UnitSettings {
    let mut us = UnitSettings::new(truth.clone());
    us.options = d.model.options;
    us.sensors.noise_v = r.noise_v.unwrap_or(r.options.sim_noise_v);
    us.seed = r.seed();
    us.faults.drop_tx_every = r.sim_drop_every;
    us.faults.corrupt_tx_every = r.sim_corrupt_every;
    if let Some(s) = r.sim_unplug_after_s {
        us.faults.unplug_at = Some(firmware_protocol::UnitMicros(
            us.boot_time.0 + (s * 1e6).round() as u64,
        ));
        us.faults.unplug = pumpbench_unit::Unplug::Silent;
    }
    us.capabilities.adc_bits = r.adc_bits as u8;
    us.sensors.adc = core.chain.adc;
    us
}

//! The planning of a run from its request: the defaults, every range refusal naming its
//! setting, the conflicts with a real link, the files, the metadata written.
#![allow(
    clippy::field_reassign_with_default,
    reason = "requests are built as a caller outside the crate must: the type is non_exhaustive"
)]

use super::*;
use crate::{link::serial::SerialSpec, plan::BalancePlan};
use pumpbench_model::constants::M3_PER_UL;

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-run-request-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn file(name: &str, text: &str) -> PathBuf {
    let p = temp(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// A real unit on a serial port with what it needs (Q_av by hand, the mean factor).
fn real() -> RunRequest {
    let mut r = RunRequest::default();
    r.link = LinkSpec::Serial(SerialSpec::parse_with_default("/dev/ttyUSB7", 921_600).unwrap());
    r.q_av_m3_s = Some(0.3 * M3_PER_UL);
    r.mean_factor = Some(2.0);
    r
}

fn refusal(r: &RunRequest) -> RunRequestError {
    match plan_run(r) {
        Ok(_) => panic!("planned: {r:?}"),
        Err(e) => e,
    }
}

#[test]
fn the_default_request_is_a_simulated_run_with_today_s_defaults() {
    let p = plan_run(&RunRequest::default()).unwrap().plan;
    assert_eq!(p.link, LinkSpec::Memory);
    assert_eq!(p.core.drive.p0_pa, 30e3);
    assert_eq!(p.core.drive.freq_hz, 3.0);
    assert_eq!(p.seq.unit_config.sample_rate_hz, 1000);
    assert_eq!(p.core.calibrator.mean_factor, 1.0);
    assert_eq!(p.core.calibrator.first_steady_cycle, 1);
    assert_eq!(p.core.chain.adc.bits, 12);
    assert_eq!(p.core.chain.adc.vref_v, 5.0);
    let unit = p.sim_unit.as_ref().unwrap();
    assert_eq!(unit.seed, 1);
    assert_eq!(unit.sensors.noise_v, 0.002);
    assert_eq!(unit.capabilities.adc_bits, 12);
    assert_eq!(unit.faults.drop_tx_every, None);
    let uc = &p.seq.unit_config;
    assert_eq!(uc.p0_pa, [30_000; 3]);
    assert_eq!(uc.pressure_limit_pa, 80_000);
    assert_eq!(uc.samples_per_batch, 40);
    assert_eq!(uc.heartbeat_timeout_ms, 500);
    assert_eq!(uc.step_period_us, 333_333);
    assert_eq!(p.seq.zero, Duration::from_millis(500));
    assert_eq!(p.seq.reconnect.give_up_after, Duration::from_secs(60));
    assert!(
        !p.seq.reconnects,
        "the simulated unit in memory is never reopened"
    );
    assert_eq!(p.seq.duration, None);
    assert_eq!(p.seq.reply_timeout, Duration::from_secs(3));
    assert_eq!(p.disk.as_ref().unwrap().margin_bytes, 1_000_000_000);
    assert_eq!(p.clock, ClockKind::Real);
    assert!(
        p.output.starts_with("recordings-out"),
        "{}",
        p.output.display()
    );
    let BalancePlan::Sim(b) = &p.balance else {
        panic!("{:?}", p.balance);
    };
    assert_eq!((b.seed, b.period), (1, Duration::from_millis(200)));
    assert!(matches!(
        p.core.q_av,
        pumpbench_host_core::core::QavMode::Balance { .. }
    ));
}

#[test]
fn every_range_refusal_names_its_flag_and_the_allowed_range() {
    type Change = fn(&mut RunRequest);
    let cases: [(&str, Change, &str); 14] = [
        (
            "--zero-s",
            |r| r.zero_s = 61.0,
            "--zero-s = 61 is out of range; allowed [0, 60]",
        ),
        (
            "--zero-s",
            |r| r.zero_s = f64::NAN,
            "--zero-s = NaN is out of range; allowed [0, 60]",
        ),
        (
            "--mean-factor",
            |r| r.mean_factor = Some(0.0),
            "--mean-factor = 0 is out of range; allowed (0, 10]",
        ),
        (
            "--adc-bits",
            |r| r.adc_bits = 17,
            "--adc-bits = 17 is out of range; allowed [8, 16]",
        ),
        (
            "--adc-vref-v",
            |r| r.adc_vref_v = 51.0,
            "--adc-vref-v = 51 is out of range; allowed (0, 50] V",
        ),
        (
            "--reconnect-timeout-s",
            |r| r.reconnect_timeout_s = -1.0,
            "--reconnect-timeout-s = -1 is out of range; allowed [0, 86400]",
        ),
        (
            "--q-av-ul-s",
            |r| r.q_av_m3_s = Some(2000.0 * M3_PER_UL),
            "--q-av-ul-s = 2000 is out of range; allowed (0, 1000] µL/s",
        ),
        (
            "--noise-v",
            |r| r.noise_v = Some(1.5),
            "--noise-v = 1.5 is out of range; allowed [0, 1] V",
        ),
        (
            "--sim-drop-every",
            |r| r.sim_drop_every = Some(0),
            "--sim-drop-every = 0 is out of range; allowed [1, 2^64)",
        ),
        (
            "--sim-corrupt-every",
            |r| r.sim_corrupt_every = Some(0),
            "--sim-corrupt-every = 0 is out of range; allowed [1, 2^64)",
        ),
        (
            "--sim-unplug-after-s",
            |r| r.sim_unplug_after_s = Some(f64::INFINITY),
            "--sim-unplug-after-s = inf is out of range; allowed [0, 604800] s",
        ),
        (
            "--pressure-limit-kpa",
            |r| r.pressure_limit_pa = 1000.7e3,
            "--pressure-limit-kpa = 1000.7 is out of range; allowed (0, 1000]",
        ),
        (
            "--sample-rate-hz",
            |r| r.sample_rate_hz = 100_001,
            "--sample-rate-hz = 100001 is out of range; allowed [1, 100000]",
        ),
        (
            "--target-q-ul-s",
            |r| {
                r.target_q_m3_s = Some(-0.5 * M3_PER_UL);
                r.duration = Some(Duration::from_secs(60));
            },
            "--target-q-ul-s = -0.5 is out of range; allowed (0, 1000] µL/s",
        ),
    ];
    for (field, change, message) in cases {
        let mut r = RunRequest::default();
        change(&mut r);
        let e = refusal(&r);
        assert!(matches!(e, RunRequestError::OutOfRange { .. }), "{e:?}");
        assert_eq!(e.field(), Some(field), "{e}");
        assert_eq!(e.to_string(), message);
    }
    // Each boundary that is allowed plans.
    let mut r = RunRequest::default();
    r.zero_s = 60.0;
    r.mean_factor = Some(10.0);
    r.adc_bits = 16;
    r.adc_vref_v = 50.0;
    r.reconnect_timeout_s = 0.0;
    r.q_av_m3_s = Some(1000.0 * M3_PER_UL);
    r.noise_v = Some(1.0);
    r.sim_unplug_after_s = Some(604_800.0);
    r.pressure_limit_pa = 1000e3;
    let p = plan_run(&r).unwrap().plan;
    assert_eq!(
        p.seq.reconnect,
        pumpbench_host_core::sequencer::ReconnectPolicy::NEVER
    );
    assert_eq!(p.core.chain.adc.bits, 16);
}

#[test]
fn a_real_unit_refuses_the_simulated_unit_s_settings_and_needs_q_av_and_k() {
    assert!(plan_run(&real()).is_ok());
    type Change = fn(&mut RunRequest);
    let cases: [(&str, Change, &str); 7] = [
        (
            "--seed",
            |r| r.seed = Some(3),
            "--seed goes with --sim, not with --serial: it configures the simulated unit",
        ),
        (
            "--e-kpa",
            |r| r.pump.youngs_modulus_pa = Some(9e5),
            "--e-kpa goes with --sim, not with --serial: it describes the simulated pump's truth",
        ),
        (
            "--truth",
            |r| r.truth = Some("t.toml".into()),
            "--truth goes with --sim, not with --serial",
        ),
        (
            "--sim-clock",
            |r| r.clock = ClockKind::Virtual,
            "--sim-clock goes with --sim, not with --serial: a real unit runs on the wall clock",
        ),
        (
            "--q-av-ul-s",
            |r| r.q_av_m3_s = None,
            "with a real unit give --q-av-ul-s",
        ),
        (
            "--mean-factor",
            |r| r.mean_factor = None,
            "with --serial give --mean-factor K",
        ),
        (
            "--balance",
            |r| r.balance = Some(SerialSpec::parse_with_default("/dev/ttyUSB8", 9600).unwrap()),
            "--balance and --q-av-ul-s both give Q_av; keep one",
        ),
    ];
    for (field, change, start) in cases {
        let mut r = real();
        change(&mut r);
        let e = refusal(&r);
        assert_eq!(e.field(), Some(field), "{e}");
        assert!(e.to_string().starts_with(start), "{e}");
    }
    let mut r = RunRequest::default();
    r.balance = Some(SerialSpec::parse_with_default("/dev/ttyUSB8", 9600).unwrap());
    assert_eq!(refusal(&r).field(), Some("--balance"));
    let mut r = RunRequest::default();
    r.start_time_unix_ns = Some(1);
    assert_eq!(refusal(&r).field(), Some("--start-time"));
}

#[test]
fn the_metadata_holds_every_key_of_the_run_and_a_real_unit_has_no_truth() {
    let mut r = RunRequest::default();
    r.clock = ClockKind::Virtual;
    r.seed = Some(7);
    r.note = Some("chip 4".into());
    r.cli_args = "pumpbench run --sim".into();
    r.meta.insert("operator".into(), "ada".into());
    r.p0_pa = Some(25e3);
    r.freq_hz = Some(2.5);
    let p = plan_run(&r).unwrap().plan;
    let rc = &p.metadata.run_config;
    let keys: Vec<&str> = rc.keys().map(String::as_str).collect();
    let mut want = vec![
        "cli_args",
        "clock",
        "core_config",
        "freq_hz",
        "link",
        "meta",
        "model_options",
        "note",
        "p0_kpa",
        "pump_nominal",
        "pump_truth",
        "sample_rate_hz",
        "samples_per_batch",
        "seed",
        "sequence",
    ];
    want.sort_unstable();
    assert_eq!(keys, want);
    assert_eq!(rc["cli_args"], "pumpbench run --sim");
    assert_eq!(rc["p0_kpa"], "25");
    assert_eq!(rc["freq_hz"], "2.5");
    assert_eq!(rc["link"], "sim");
    assert_eq!(rc["clock"], "virtual");
    assert_eq!(rc["seed"], "7");
    assert_eq!(rc["samples_per_batch"], "40");
    assert_eq!(rc["meta"], r#"{"operator":"ada"}"#);
    assert_eq!(rc["note"], "chip 4");
    let cal: Vec<&str> = p.metadata.calibration.keys().map(String::as_str).collect();
    assert_eq!(cal, ["mean_factor", "sensor_chain"]);
    assert_eq!(p.metadata.calibration["mean_factor"], "1");
    let core: serde_json::Value = serde_json::from_str(&rc["core_config"]).unwrap();
    assert_eq!(core["drive"]["p0_pa"], 25e3);

    let p = plan_run(&real()).unwrap().plan;
    let rc = &p.metadata.run_config;
    assert!(
        !rc.contains_key("pump_truth"),
        "a real unit's pump has no known truth"
    );
    assert!(!rc.contains_key("note") && !rc.contains_key("plan"));
    assert_eq!(rc["link"], "serial:/dev/ttyUSB7@921600");
    assert_eq!(p.metadata.calibration["mean_factor"], "2");
    assert!(p.seq.reconnects);
    assert!(p.sim_unit.is_none());
}

#[test]
fn the_files_are_read_and_refused_naming_their_flag() {
    // The config file gives p0 and f unless the request does.
    let cfg = file("cfg.toml", "pump = \"II\"\np0_kpa = 35\nfreq_hz = 2.5\n");
    let mut r = RunRequest::default();
    r.pump.config = Some(cfg.clone());
    let p = plan_run(&r).unwrap().plan;
    assert_eq!((p.core.drive.p0_pa, p.core.drive.freq_hz), (35e3, 2.5));
    assert_eq!(
        p.core.pump.name,
        pumpbench_model::pump::Pump::preset(pumpbench_model::pump::Preset::II).name
    );
    r.p0_pa = Some(40e3);
    assert_eq!(plan_run(&r).unwrap().plan.core.drive.p0_pa, 40e3);
    // The truth file changes the simulated pump only; the overrides too.
    let truth = file("truth.toml", "[material]\nyoungs_modulus_kpa = 700\n");
    let mut r = RunRequest::default();
    r.truth = Some(truth);
    r.pump.throttle_area_m2 = Some(2e-8);
    let p = plan_run(&r).unwrap().plan;
    let unit = p.sim_unit.unwrap();
    assert_eq!(unit.pump.material.youngs_modulus_pa, 700e3);
    assert_eq!(unit.pump.pneumatics.throttle_area_m2, 2e-8);
    assert_ne!(p.core.pump.material.youngs_modulus_pa, 700e3);
    assert_ne!(p.core.pump.pneumatics.throttle_area_m2, 2e-8);
    // A truth file with a drive key is refused; a missing one is a failure to read.
    let mut r = RunRequest::default();
    r.truth = Some(file("bad-truth.toml", "p0_kpa = 40\n"));
    let e = refusal(&r);
    assert_eq!(e.field(), Some("--truth"));
    assert!(
        e.to_string()
            .contains("`p0_kpa` does not describe the pump"),
        "{e}"
    );
    for (field, set) in [
        (
            "--truth",
            (|r: &mut RunRequest, p| r.truth = Some(p)) as fn(&mut RunRequest, PathBuf),
        ),
        ("--config", |r, p| r.pump.config = Some(p)),
        ("--plan", |r, p| r.plan = Some(p)),
    ] {
        let mut r = RunRequest::default();
        set(&mut r, temp("missing.toml"));
        let e = refusal(&r);
        assert_eq!(e.field(), Some(field));
        let RunRequestError::Read { source, .. } = &e else {
            panic!("{e:?}");
        };
        assert_eq!(source.kind(), std::io::ErrorKind::NotFound);
    }
}

#[test]
fn a_plan_file_gives_the_segments_and_refuses_the_settings_it_replaces() {
    let plan = file(
        "plan.toml",
        "rezero = true\n[[segment]]\np0_kpa = 30\nf_hz = [2, 4]\ncycles = 3\n",
    );
    let mut r = RunRequest::default();
    r.plan = Some(plan.clone());
    let p = plan_run(&r).unwrap().plan;
    assert_eq!(p.core.segments.len(), 2);
    assert_eq!(p.core.drive.freq_hz, 2.0);
    assert_eq!(p.seq.next_segments.len(), 1);
    assert!(p.metadata.run_config["plan"].contains("rezero = true"));
    // The second segment's zero reading is planned into the run's length.
    let second = &p.core.segments[1];
    assert!(second.rezero);
    let want = p.core.segments[0].duration_s()
        + second.duration_s()
        + pumpbench_host_core::core::REZERO_SETTLE_S
        + r.zero_s;
    assert!((p.duration_s.unwrap() - want).abs() < 1e-9);
    r.zero_s = 0.0;
    assert_eq!(refusal(&r).field(), Some("--zero-s"));
    r.zero_s = 0.5;
    r.duration = Some(Duration::from_secs(10));
    let e = refusal(&r);
    assert_eq!(e.field(), Some("--duration"));
    assert_eq!(
        e.to_string(),
        "--duration does not go with --plan: the plan's segments give the run's length"
    );
}

#[test]
fn a_setpoint_chooses_f_from_the_nominal_model_and_needs_a_duration() {
    let mut r = RunRequest::default();
    r.target_q_m3_s = Some(0.4 * M3_PER_UL);
    assert_eq!(refusal(&r).field(), Some("--target-q-ul-s"));
    r.duration = Some(Duration::from_secs(60));
    let planned = plan_run(&r).unwrap();
    let c = planned.setpoint.unwrap();
    assert_eq!(c.target_q_m3_s, 0.4 * M3_PER_UL);
    assert_eq!(c.freq_hz, planned.plan.core.drive.freq_hz);
    assert!(
        (c.q_model_m3_s / (0.4 * M3_PER_UL) - 1.0).abs() < 0.01,
        "{c:?}"
    );
    assert_eq!(planned.plan.core.setpoint.unwrap().total_s, 60.0);
    assert_eq!(planned.plan.core.segments[0].cycles, c.trim_cycles);
    r.freq_hz = Some(3.0);
    assert_eq!(
        refusal(&r).to_string(),
        "--target-q-ul-s and --freq-hz both set f; keep one"
    );
}

#[test]
fn a_value_in_the_flag_s_unit_reads_as_typed() {
    for x in [0.1, 0.3, 2000.0, 1000.5, 12.34, 1e-7, 999.999, -0.5, 0.0] {
        assert_eq!(in_unit(x * M3_PER_UL, M3_PER_UL), x);
        assert_eq!(in_unit(x * 1e3, 1e3), x);
    }
    assert!(in_unit(f64::NAN, M3_PER_UL).is_nan());
    assert_eq!(in_unit(f64::INFINITY, 1e3), f64::INFINITY);
}

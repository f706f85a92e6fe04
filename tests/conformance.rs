//! The conformance suite in-process against the simulated unit, on tokio's paused clock:
//! the reference unit passes every check, and each deliberate deviation fails the check
//! that names it while the checks it has nothing to do with still pass.

use firmware_protocol::{HostMsg, UnitMsg};
use pumpbench_conformance::run_suite;
use pumpbench_conformance::Report;
use pumpbench_conformance::Verdict;
use pumpbench_runtime::link::split_stream;
use pumpbench_runtime::unit_task::serve_stream;
use pumpbench_unit::Deviation;
use pumpbench_unit::SimUnit;
use pumpbench_unit::UnitSettings;
use tokio_util::sync::CancellationToken;

/// Runs the suite against a simulated unit with `deviations`, over a byte pipe carrying
/// the serial framing (the link code of `sim-unit --pty` and of the host).
async fn suite_against(deviations: &[Deviation]) -> Report {
    let mut settings = UnitSettings::default();
    settings.capabilities.has_can = false;
    settings.faults.deviations = deviations.to_vec();
    let unit = SimUnit::new(settings).unwrap();
    let (host, unit_side) = tokio::io::duplex(8 * firmware_protocol::MAX_FRAME_SIZE);
    let (tx, rx) = split_stream::<_, HostMsg, UnitMsg>(host);
    let cancel = CancellationToken::new();
    let served = serve_stream(unit, unit_side, cancel.clone());
    tokio::pin!(served);
    let suite = run_suite(tx, rx, "memory");
    let report = tokio::select! {
        report = suite => report.expect("the suite ran to its end"),
        outcome = &mut served => panic!("the unit stopped first: {outcome:?}"),
    };
    cancel.cancel();
    report
}

fn failed(report: &Report) -> Vec<&str> {
    report
        .checks
        .iter()
        .filter(|c| c.verdict == Verdict::Fail)
        .map(|c| c.id.as_str())
        .collect()
}

#[tokio::test(start_paused = true)]
async fn the_reference_unit_passes_every_check() {
    let report = suite_against(&[]).await;
    print!("{}", report.table());
    assert!(report.all_passed(), "failed: {:?}", failed(&report));
    assert_eq!(
        report.skipped, 0,
        "nothing is skipped on a serial link to a fresh unit"
    );
    // The suite covers what the spec asks for (ids are stable: CI and the README use them).
    for id in [
        "hello.reply",
        "hello.capabilities",
        "hello.unsupported_version",
        "state.unconfigured.start_now",
        "state.running.configure",
        "state.vented.heartbeat",
        "config.rate_above_max",
        "config.batch_zero",
        "config.mask_beyond_channels",
        "config.table_too_long",
        "config.p0_above_limit",
        "frames.bad_crc",
        "frames.truncated",
        "frames.garbage_between",
        "frames.unknown_tag",
        "start_at.edges",
        "sampling.batches",
        "sampling.count",
        "stop.quiet",
        "watchdog.fires",
        "watchdog.rearm",
    ] {
        assert_eq!(
            report.check(id).map(|c| c.verdict),
            Some(Verdict::Pass),
            "{id}"
        );
    }
    // 5 states × the host messages, plus the other groups.
    let states = report
        .checks
        .iter()
        .filter(|c| c.id.starts_with("state."))
        .count();
    assert_eq!(states, 9 * 5);
}

/// The check that names each deviation, and checks that must still pass with it.
fn catches(d: Deviation) -> (&'static str, &'static [&'static str]) {
    match d {
        Deviation::IgnoresWatchdog => {
            ("watchdog.fires", &["watchdog.kept_alive", "start_at.edges"])
        }
        Deviation::AcksStartUnconfigured => (
            "state.unconfigured.start_now",
            &["state.configured.start_now", "watchdog.fires"],
        ),
        Deviation::WrongConfigNack => (
            "config.p0_above_limit",
            &[
                "config.rate_zero",
                "config.mask_empty",
                "state.configured.configure",
            ],
        ),
        Deviation::LateEdges => (
            "start_at.edges",
            &["sampling.batches", "sampling.count", "watchdog.fires"],
        ),
        Deviation::BatchGap => (
            "sampling.batches",
            &["sampling.count", "start_at.edges", "frames.bad_crc"],
        ),
        Deviation::AcceptsBadCrc => (
            "frames.bad_crc",
            &[
                "frames.truncated",
                "frames.garbage_between",
                "frames.unknown_tag",
            ],
        ),
        Deviation::LimitBeforeInvalid => (
            "config.order.negative_before_limit",
            &["config.p0_above_limit", "config.rate_zero", "config.order.busy_first"],
        ),
        Deviation::WrongVersion => (
            "hello.reply",
            &["hello.unsupported_version", "state.configured.hello"],
        ),
    }
}

#[tokio::test(start_paused = true)]
async fn each_deviation_fails_the_check_that_names_it() {
    for d in Deviation::ALL {
        let report = suite_against(&[d]).await;
        let (named, still_pass) = catches(d);
        let failed = failed(&report);
        println!("{d}: failed {failed:?}");
        assert!(!report.all_passed(), "{d}: nothing failed");
        assert!(
            failed.contains(&named),
            "{d}: {named} passed; failed: {failed:?}"
        );
        for id in still_pass {
            assert_eq!(
                report.check(id).map(|c| c.verdict),
                Some(Verdict::Pass),
                "{d}: {id} should not be affected; failed: {failed:?}"
            );
        }
        // A deviation breaks one rule: far fewer failures than checks.
        assert!(failed.len() <= 6, "{d}: {failed:?}");
    }
}

#[test]
fn usage_errors_exit_2() {
    let bin = env!("CARGO_BIN_EXE_pumpbench");
    let code = |args: &[&str]| {
        std::process::Command::new(bin)
            .args(args)
            .output()
            .expect("runs")
            .status
            .code()
    };
    assert_eq!(code(&["conformance"]), Some(2), "no link");
    assert_eq!(
        code(&["conformance", "--serial", "@921600"]),
        Some(2),
        "no port path"
    );
    assert_eq!(
        code(&["conformance", "--serial", "a", "--can", "vcan0"]),
        Some(2)
    );
    assert_eq!(
        code(&["sim-unit", "--pty", "--deviate", "nonsense"]),
        Some(2)
    );
    // A port that does not exist is an error of the run, not of its usage.
    assert_eq!(
        code(&["conformance", "--serial", "/nonexistent/pumpbench-port"]),
        Some(1)
    );
}

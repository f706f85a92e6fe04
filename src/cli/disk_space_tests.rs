//! The disk-space check of a run (issue 13), with the free space given by hand
//! ([`FreeSpaceSource`]): a run that cannot fit its duration is refused with the figures
//! before anything is written; a run whose free space falls below the margin gets a
//! warning on `/log` while it runs. (A unit test of the binary while the run plan is built
//! from the flags here.)

use crate::cli::run::{plan, RunArgs};
use clap::Parser;
use pumpbench_host_core::events::{Collected, Collector, RunEvent};
use pumpbench_record::Recording;
use pumpbench_runtime::{
    disk::{DiskError, FreeSpaceSource},
    plan::{execute, PlanError},
};
use std::path::PathBuf;
use tokio_util::sync::CancellationToken;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    run: RunArgs,
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-disk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn args(out: &std::path::Path, duration: &str) -> RunArgs {
    let out = out.display().to_string();
    Cli::parse_from([
        "run",
        "--sim",
        "--sim-clock",
        "virtual",
        "--duration",
        duration,
        "--quiet",
        "--overwrite",
        "--output",
        &out,
    ])
    .run
}

#[test]
fn a_run_that_cannot_fit_is_refused_with_the_figures() {
    let out = temp("refused.mcap");
    let mut p = plan(&args(&out, "3600")).unwrap();
    p.disk.as_mut().unwrap().source = FreeSpaceSource::Fixed(50_000_000);
    let err = execute(p, Vec::new(), CancellationToken::new()).unwrap_err();
    let PlanError::Disk(DiskError::TooLittleSpace {
        free_mb, need_mb, ..
    }) = &err
    else {
        panic!("{err}");
    };
    assert_eq!(*free_mb, 50.0);
    assert!(*need_mb > 100.0, "{err}");
    let text = err.to_string();
    assert!(
        text.contains("50 MB free") && text.contains("MB/h"),
        "{text}"
    );
    assert!(!out.exists(), "nothing is written before the refusal");
}

#[test]
fn low_free_space_during_the_run_is_a_warning_on_log() {
    let out = temp("warned.mcap");
    let mut p = plan(&args(&out, "40")).unwrap();
    {
        let d = p.disk.as_mut().unwrap();
        // Enough before the run (1 kB/s estimated for 40 s, 1.5 MB free, 1 MB margin): no
        // warning then; the real recording (~30 kB/s) drains it below the margin.
        d.bytes_per_s = 1000.0;
        d.margin_bytes = 1_000_000;
        d.source = FreeSpaceSource::Draining { start: 1_500_000 };
    }
    let logs = Collected::default();
    let sub = Collector::new(logs.clone(), |e| matches!(e, RunEvent::Log(_)));
    let report = execute(p, vec![Box::new(sub)], CancellationToken::new()).unwrap();
    report.closed.unwrap();
    let warnings: Vec<(f64, String)> = logs
        .take()
        .into_iter()
        .filter_map(|(_, e)| match e {
            RunEvent::Log(l) if l.name == "pumpbench.disk" => Some((l.t_s, l.message)),
            _ => None,
        })
        .collect();
    assert!(!warnings.is_empty(), "no disk warning");
    assert!(
        warnings[0].0 > 0.0,
        "during the run, not before: {warnings:?}"
    );
    assert!(warnings[0].1.contains("disk space low"), "{warnings:?}");
    // On /log in the recording too.
    let rec = Recording::open(&out).unwrap();
    let n = rec
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| {
            m.topic == "/log" && String::from_utf8_lossy(&m.data).contains("disk space low")
        })
        .count();
    assert_eq!(n, warnings.len());
    let _ = std::fs::remove_file(&out);
}

fn args_with(out: &std::path::Path, extra: &[&str]) -> RunArgs {
    let out = out.display().to_string();
    let mut argv = vec![
        "run",
        "--sim",
        "--sim-clock",
        "virtual",
        "--quiet",
        "--overwrite",
        "--output",
        &out,
    ];
    argv.extend_from_slice(extra);
    Cli::parse_from(argv).run
}

/// A day in one file is read back as a stream: `run` no longer warns about its span.
#[test]
fn a_day_in_one_file_is_not_warned_about() {
    let out = temp("warned-split.mcap");
    let mut p = plan(&args_with(
        &out,
        &["--sample-rate-hz", "10000", "--duration", "24h"],
    ))
    .unwrap();
    // Whatever this machine's free space: 1 TB (the disk check is another test's).
    p.disk.as_mut().unwrap().source = FreeSpaceSource::Fixed(1_000_000_000_000);
    let cancel = CancellationToken::new();
    cancel.cancel(); // the run stops at once, with a finished file
    let report = execute(p, Vec::new(), cancel).unwrap();
    report.closed.unwrap();
    let rec = Recording::open(&out).unwrap();
    let logs: Vec<String> = rec
        .messages()
        .unwrap()
        .into_iter()
        .filter(|m| m.topic == "/log")
        .map(|m| String::from_utf8_lossy(&m.data).into_owned())
        .collect();
    assert!(!logs.is_empty(), "the run's start is on /log");
    assert!(
        !logs.iter().any(|l| l.contains("--split-every")),
        "{logs:#?}"
    );
    let _ = std::fs::remove_file(&out);
}

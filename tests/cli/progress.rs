//! Progress on long work (issue 22): when stderr is not a terminal (here a pipe), `fit`,
//! `replay`, `export` and `model --sweep` write whole lines (a start, one every 5 s, an
//! end), never a carriage return, and end with a newline; nothing with `--quiet`. A
//! sweep's table goes to stdout only without `--csv`.

use std::path::{Path, PathBuf};

use crate::harness::bin;

fn recording() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/pump1-30kpa-3hz.mcap")
}

/// (stdout, stderr) of a command that must succeed.
fn run(dir: &Path, args: &[&str]) -> (String, String) {
    let o = bin().args(args).current_dir(dir).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(0), "{args:?}: {err}");
    (String::from_utf8_lossy(&o.stdout).into_owned(), err)
}

fn assert_plain_progress(label: &str, err: &str, done: &str) {
    assert!(!err.contains('\r'), "a carriage return in a log: {err:?}");
    assert!(err.ends_with('\n'), "{err:?}");
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with(label)).collect();
    assert!(
        lines.first().is_some_and(|l| l.ends_with(": started")),
        "{err}"
    );
    assert!(
        lines
            .last()
            .is_some_and(|l| l.contains(": done, ") && l.contains(done)),
        "{err}"
    );
}

#[test]
fn long_work_writes_whole_lines_into_a_log_and_nothing_when_quiet() {
    let dir = std::env::temp_dir().join(format!("pumpbench-progress-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rec = recording();
    let rec = rec.to_str().unwrap();

    // model --sweep: the table on stdout without --csv, only a line naming the file with it.
    let sweep = ["model", "--sweep", "freq-hz=1:4:1", "--cycles", "2"];
    let (out, err) = run(&dir, &sweep);
    assert_plain_progress("sweep", &err, "4/4 points");
    assert_eq!(
        out.lines()
            .filter(|l| l.trim_start().starts_with("30 "))
            .count(),
        4,
        "{out}"
    );
    let (out, err) = run(&dir, &[&sweep[..], &["--csv", "sweep.csv"]].concat());
    assert_plain_progress("sweep", &err, "4/4 points");
    assert_eq!(out.lines().count(), 1, "{out}");
    assert!(out.contains("4 points → sweep.csv"), "{out}");
    assert_eq!(
        std::fs::read_to_string(dir.join("sweep.csv"))
            .unwrap()
            .lines()
            .count(),
        5
    );
    let (_, err) = run(&dir, &[&sweep[..], &["--quiet"]].concat());
    assert!(err.is_empty(), "{err}");

    // replay and export.
    let (_, err) = run(&dir, &["replay", rec]);
    assert_plain_progress("replay", &err, "working");
    let (_, err) = run(&dir, &["replay", rec, "--quiet"]);
    assert!(!err.contains("replay"), "{err}");
    let export = ["export", rec, "--topic", "/model/q", "--output", "q.csv"];
    let (_, err) = run(&dir, &export);
    assert_plain_progress("export", &err, "1/1 files");
    let (_, err) = run(&dir, &[&export[..], &["--overwrite", "--quiet"]].concat());
    assert!(!err.contains("export"), "{err}");

    // fit: the evaluations so far and the best objective.
    let fit = ["fit", rec, "--params", "e_kpa", "--max-evaluations", "10"];
    let (_, err) = run(&dir, &fit);
    assert_plain_progress("fit", &err, "evaluations at most");
    assert!(
        err.contains("best objective") || err.lines().count() >= 2,
        "{err}"
    );
    let (_, err) = run(&dir, &[&fit[..], &["--quiet"]].concat());
    assert!(!err.contains("fit:"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

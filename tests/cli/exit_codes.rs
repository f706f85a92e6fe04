//! Exit codes that mean one thing (issue 22): 2 for every refusal of the command line
//! before anything is opened, in every command; 1 for a failure during the work.

use std::{
    path::{Path, PathBuf},
    process::{Command, Stdio},
};

use crate::harness::bin;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-exit-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn recording() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/pump1-30kpa-3hz.mcap")
}

/// (exit code, stderr) of `args` run in `dir`.
fn run_in(dir: &Path, args: &[&str]) -> (Option<i32>, String) {
    let o = bin()
        .args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn every_command_refuses_a_bad_value_with_exit_code_2_naming_the_flag() {
    let dir = scratch("refusals");
    std::fs::write(dir.join("t.csv"), "p_kpa,w0_um\n10,5\n20,10\n").unwrap();
    std::fs::write(dir.join("cap.csv"), "t_s,CH1,CH2\n0,1,1\n0.001,1,1\n").unwrap();
    std::fs::create_dir_all(dir.join("folder")).unwrap();
    std::fs::write(dir.join("a-file"), "x").unwrap();
    let rec = recording();
    let rec = rec.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        // run: the ranges of the issue, a live flag, an output that is a folder.
        (
            vec!["run", "--sim", "--freq-hz", "500", "--duration", "10"],
            "--freq-hz",
        ),
        (
            vec!["run", "--sim", "--p0-kpa", "90", "--duration", "10"],
            "--pressure-limit-kpa",
        ),
        (
            vec![
                "run",
                "--sim",
                "--duration",
                "10",
                "--live",
                "127.0.0.1:0",
                "--live-rate-hz",
                "0",
            ],
            "--live-rate-hz",
        ),
        (
            vec!["run", "--sim", "--duration", "10", "--live-control"],
            "--live-control",
        ),
        (
            vec!["run", "--sim", "--duration", "10", "--output", "folder"],
            "is a folder",
        ),
        (
            vec![
                "run",
                "--sim",
                "--duration",
                "10",
                "--output",
                "folder",
                "--overwrite",
            ],
            "is a folder",
        ),
        (
            vec!["run", "--sim", "--duration", "10", "--output", "a-file"],
            "--overwrite",
        ),
        (
            vec!["run", "--sim", "--sample-rate-hz", "0"],
            "--sample-rate-hz",
        ),
        (vec!["run", "--sim", "--adc-bits", "4"], "--adc-bits"),
        (
            vec!["run", "--serial", "/dev/null", "--seed", "1"],
            "--seed",
        ),
        (vec!["run", "--sim", "--sweep", "freq-hz=1:2:1"], "--sweep"),
        (vec!["model", "--cycles", "0"], "cycles"),
        (vec!["model", "--sweep", "freq-hz=5:1:1"], "--sweep"),
        (vec!["model", "--p0-kpa", "30,40"], "--sweep"),
        (
            vec![
                "young",
                "--table",
                "t.csv",
                "--radius-mm",
                "0",
                "--thickness-um",
                "100",
            ],
            "--radius-mm",
        ),
        (
            vec![
                "young",
                "--table",
                "missing.csv",
                "--radius-mm",
                "1",
                "--thickness-um",
                "100",
            ],
            "--table",
        ),
        (vec!["replay", "missing.mcap"], "missing.mcap"),
        (
            vec![
                "replay",
                rec,
                "--live",
                "127.0.0.1:0",
                "--live-rate-hz",
                "0",
            ],
            "--live-rate-hz",
        ),
        (vec!["replay", rec, "--live-control"], "--live-control"),
        (
            vec!["fit", rec, "--max-evaluations", "1"],
            "--max-evaluations",
        ),
        (vec!["fit", rec, "--params", "bogus"], "--params"),
        (
            vec![
                "export", rec, "--topic", "/model/q", "--topic", "/model/q", "--output", "-",
            ],
            "--topic",
        ),
        (
            vec!["export", rec, "--topic", "/model/q", "--output", "a-file"],
            "--overwrite",
        ),
        (
            vec![
                "import",
                "cap.csv",
                "--pump",
                "I",
                "--p0-kpa",
                "500",
                "--freq-hz",
                "3",
                "--q-av-ul-s",
                "0.5",
                "--output",
                "x.mcap",
            ],
            "--p0-kpa",
        ),
        (
            vec![
                "import",
                "cap.csv",
                "--pump",
                "I",
                "--p0-kpa",
                "30",
                "--freq-hz",
                "3",
                "--output",
                "x.mcap",
            ],
            "--q-av-ul-s",
        ),
        (
            vec![
                "plot",
                rec,
                "--trend",
                "--window-s",
                "0",
                "--output",
                "x.png",
            ],
            "--window-s",
        ),
        (vec!["plot", rec, rec, "--output", "x.png"], "--qav"),
        (vec!["sim-unit", "--pty", "--adc-bits", "4"], "--adc-bits"),
        (
            vec!["sim-unit", "--pty", "--max-p0-kpa", "0"],
            "--max-p0-kpa",
        ),
        (
            vec!["conformance", "--serial", "/dev/no-such-port@fast"],
            "--serial",
        ),
        (vec!["ports", "--bogus"], "--bogus"),
        (vec!["completions", "tcsh"], "tcsh"),
        (vec!["man", "--output", "a-file"], "--output"),
    ];
    let mut wrong = Vec::new();
    for (args, names) in &cases {
        let (code, err) = run_in(&dir, args);
        if code != Some(2) || !err.contains(names) {
            wrong.push(format!(
                "{args:?}: exit {code:?}, expected 2 naming {names:?}: {err}"
            ));
        }
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
    // Nothing was written by a refusal.
    assert!(!dir.join("x.mcap").exists() && !dir.join("x.png").exists());
    assert!(std::fs::read_dir(dir.join("folder"))
        .unwrap()
        .next()
        .is_none());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn failures_during_the_work_exit_1() {
    let dir = scratch("failures");
    std::fs::write(dir.join("junk.mcap"), "not an MCAP file at all").unwrap();
    std::fs::write(dir.join("tiny.csv"), "p_kpa,w0_um\n10,1e-300\n20,2\n").unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["replay", "junk.mcap"], "junk.mcap"),
        (
            vec![
                "export",
                "junk.mcap",
                "--topic",
                "/model/q",
                "--output",
                "-",
            ],
            "junk.mcap",
        ),
        // The table's content is read during the work: the field and its range are named.
        (
            vec![
                "young",
                "--table",
                "tiny.csv",
                "--radius-mm",
                "1.25",
                "--thickness-um",
                "440",
            ],
            "w0_um",
        ),
        // A folder that cannot be made: said as such, not as a lack of free space.
        (
            vec![
                "run",
                "--sim",
                "--duration",
                "10",
                "--output",
                "/proc/nope/x.mcap",
            ],
            "cannot create the folder /proc/nope",
        ),
    ];
    let mut wrong = Vec::new();
    for (args, names) in &cases {
        let (code, err) = run_in(&dir, args);
        if code != Some(1) || !err.contains(names) {
            wrong.push(format!(
                "{args:?}: exit {code:?}, expected 1 naming {names:?}: {err}"
            ));
        }
        if args[0] == "run" {
            assert!(!err.contains("MB free"), "{err}");
        }
        if args[0] == "young" {
            assert!(
                err.contains("out of range") && err.contains("1e-300"),
                "{err}"
            );
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sim_unit_removes_its_link_on_sigterm() {
    use std::io::BufRead;
    let dir = scratch("sigterm");
    let link = dir.join("unit");
    let mut unit = bin()
        .args(["sim-unit", "--pty", "--link"])
        .arg(&link)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    std::io::BufReader::new(unit.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    assert_eq!(std::fs::read_link(&link).unwrap(), Path::new(first.trim()));
    let killed = Command::new("kill")
        .args(["-TERM", &unit.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    // Bounded wait for the exit (not a timing assertion: a unit that ignores SIGTERM
    // never exits).
    let mut status = None;
    for _ in 0..200 {
        if let Some(s) = unit.try_wait().unwrap() {
            status = Some(s);
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let Some(status) = status else {
        let _ = unit.kill();
        panic!("sim-unit did not stop on SIGTERM");
    };
    assert_eq!(status.code(), Some(0), "stopped cleanly");
    assert!(
        std::fs::symlink_metadata(&link).is_err(),
        "the link is removed on SIGTERM"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

//! `run --split-every` / `--split-size` end to end (issue 13): a split virtual-clock run's
//! parts, concatenated, hold exactly the unsplit run's messages on every topic; each part
//! is complete on its own (its metadata repeated, the same time base); `replay` and
//! `export` take the parts as one run.

use pumpbench_record::{Recording, METADATA_RECORDER, METADATA_RUN_CONFIG, METADATA_SPLIT};
use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

use crate::harness::{bin, SimRun};

fn temp(name: &str) -> PathBuf {
    crate::harness::temp_in("cli-split", name)
}

fn run(out: &Path, extra: &[&str]) -> serde_json::Value {
    let o = SimRun::new()
        .seed(3)
        .freq_hz(5)
        .duration(45)
        .start_time("2026-12-15T09:30:00Z")
        .quiet()
        .json()
        .overwrite()
        .output(out)
        .args(extra)
        .run();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Every message of `files`, in file order: topic → (sequence, log time, payload).
fn messages(files: &[PathBuf]) -> BTreeMap<String, Vec<(u32, u64, Vec<u8>)>> {
    let mut out: BTreeMap<String, Vec<(u32, u64, Vec<u8>)>> = BTreeMap::new();
    for f in files {
        for m in Recording::open(f).unwrap().messages().unwrap() {
            out.entry(m.topic.clone())
                .or_default()
                .push((m.sequence, m.log_time.0, m.data));
        }
    }
    out
}

fn parts(out: &Path) -> Vec<PathBuf> {
    let dir = out.parent().unwrap();
    let stem = out.file_stem().unwrap().to_string_lossy().into_owned();
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(&format!("{stem}-"))
        })
        .collect();
    v.sort();
    v
}

#[test]
fn split_parts_concatenate_to_the_unsplit_run() {
    let whole = temp("whole.mcap");
    let split = temp("split.mcap");
    let a = run(&whole, &[]);
    let b = run(&split, &["--split-every", "10"]);
    let files = parts(&split);
    // 45 s split every 10 s at cycle starts (every 1.2 s at 5 Hz): five parts.
    assert_eq!(files.len(), 5, "{files:?}");
    assert!(files[0].ends_with("split-0000.mcap"));
    assert!(!split.exists(), "the set's name itself is not written");
    assert_eq!(a["samples"], b["samples"]);
    assert_eq!(b["output"], files[0].display().to_string());

    let (ma, mb) = (messages(std::slice::from_ref(&whole)), messages(&files));
    assert_eq!(ma.keys().collect::<Vec<_>>(), mb.keys().collect::<Vec<_>>());
    for (topic, want) in &ma {
        let got = &mb[topic];
        assert_eq!(got.len(), want.len(), "{topic}: message count");
        assert!(
            got == want,
            "{topic}: the parts differ from the unsplit run"
        );
    }
    assert!(ma["/unit/raw_batch"].len() > 1000);
    // The per-cycle topic across the seams: each steady cycle once, in order, none lost (a
    // cycle's record is written at its end, the next part's first cycle start).
    let cycles: Vec<serde_json::Value> = mb["/cycle/qav"]
        .iter()
        .map(|m| serde_json::from_slice(&m.2).unwrap())
        .collect();
    // 45 s at 5 Hz: 37 whole cycles, the first of them not steady.
    assert_eq!(cycles.len() as u64, a["cycles"].as_u64().unwrap() - 1);
    for w in cycles.windows(2) {
        assert_eq!(
            w[1]["cycle_index"].as_u64(),
            w[0]["cycle_index"].as_u64().map(|i| i + 1),
            "{} then {}",
            w[0],
            w[1]
        );
    }
    let mut at_seams = 0;
    for f in &files[1..] {
        let meta = Recording::open(f).unwrap().metadata().unwrap();
        let t: f64 = meta[METADATA_SPLIT]["t_start_s"].parse().unwrap();
        let here = messages(std::slice::from_ref(f));
        let ends: Vec<f64> = here["/cycle/qav"]
            .iter()
            .map(|m| {
                serde_json::from_slice::<serde_json::Value>(&m.2).unwrap()["t_end_s"]
                    .as_f64()
                    .unwrap()
            })
            .collect();
        // The cycle that ends at the seam is in the part that begins there.
        at_seams += ends.iter().filter(|e| (**e - t).abs() < 1e-9).count();
        assert!(
            ends.iter().all(|e| *e >= t - 1e-9),
            "{}: {ends:?}",
            f.display()
        );
    }
    assert_eq!(at_seams, files.len() - 1, "one cycle ends at each seam");

    // Each part on its own: the metadata repeated (the same time base), its index, its
    // own counters; a later part begins at a cycle start (a /unit/step with step 0).
    let whole_meta = Recording::open(&whole).unwrap().metadata().unwrap();
    let mut counted = 0u64;
    for (k, f) in files.iter().enumerate() {
        let rec = Recording::open(f).unwrap();
        let meta = rec.metadata().unwrap();
        assert_eq!(
            meta[METADATA_RUN_CONFIG]["start_time_unix_ns"],
            whole_meta[METADATA_RUN_CONFIG]["start_time_unix_ns"]
        );
        assert_eq!(meta["versions"], whole_meta["versions"]);
        assert_eq!(meta[METADATA_SPLIT]["index"], k.to_string());
        assert_eq!(meta[METADATA_SPLIT]["first_file"], "split-0000.mcap");
        counted += meta[METADATA_RECORDER]["messages/unit/raw_batch"]
            .parse::<u64>()
            .unwrap();
        if k > 0 {
            let first = rec.messages().unwrap();
            let step = first.iter().find(|m| m.topic == "/unit/step").unwrap();
            let v: serde_json::Value = serde_json::from_slice(&step.data).unwrap();
            assert_eq!(v["step_index"], 0, "part {k} starts at a cycle start");
            let t: f64 = meta[METADATA_SPLIT]["t_start_s"].parse().unwrap();
            assert_eq!(v["t_s"].as_f64().unwrap(), t);
        }
    }
    assert_eq!(counted, ma["/unit/raw_batch"].len() as u64);

    // replay takes the parts (in any order) as one run, and recomputes the same summary.
    let mut shuffled = files.clone();
    shuffled.reverse();
    let o = bin()
        .arg("replay")
        .args(&shuffled)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = bin()
        .arg("replay")
        .arg(&whole)
        .arg("--json")
        .output()
        .unwrap();
    let w: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in [
        "samples",
        "cycles",
        "q_av_balance_ul_s",
        "q_av_measured_ul_s",
        "q_av_model_ul_s",
    ] {
        assert_eq!(r[k], w[k], "{k}");
    }
    // plot --trend takes the parts as one run; a set and another file are two runs.
    let png = temp("trend.png");
    let o = bin()
        .args(["plot", "--trend"])
        .args(&shuffled)
        .args(["--overwrite", "--output"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains(&format!("{} cycles", cycles.len())),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = bin()
        .args(["plot", "--trend"])
        .args(&files)
        .arg(&whole)
        .args(["--overwrite", "--output"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("2 given"));
    let _ = std::fs::remove_file(&png);
    // A part missing in the middle is refused, naming it.
    let o = bin()
        .arg("replay")
        .args([&files[0], &files[2]])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("part 1 is missing"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    // export: the parts give the unsplit run's CSV, byte for byte.
    let csv = |inputs: &[PathBuf], name: &str| {
        let out = temp(name);
        let o = bin()
            .arg("export")
            .args(inputs)
            .args([
                "--topic",
                "/signal/delta_p",
                "--topic",
                "/unit/step",
                "--overwrite",
                "--output",
            ])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read(&out).unwrap()
    };
    assert!(csv(&files, "split.csv") == csv(std::slice::from_ref(&whole), "whole.csv"));

    for f in files.iter().chain([&whole]) {
        let _ = std::fs::remove_file(f);
    }
}

#[test]
fn split_by_size() {
    let split = temp("bysize.mcap");
    run(&split, &["--split-size", "1", "--sample-rate-hz", "5000"]);
    let files = parts(&split);
    assert!(files.len() >= 2, "{files:?}");
    for f in &files[..files.len() - 1] {
        let len = std::fs::metadata(f).unwrap().len();
        // Split at the first cycle start after 1 MB: a cycle is far less than 1 MB.
        assert!(
            (1_000_000..1_400_000).contains(&len),
            "{}: {len} bytes",
            f.display()
        );
    }
    for f in &files {
        let _ = std::fs::remove_file(f);
    }
}

#[test]
fn split_flags_out_of_range_are_refused() {
    for (flag, value, want) in [
        ("--split-every", "5", "[10 s, 7 days]"),
        ("--split-size", "0", "[1, 1000000] MB"),
    ] {
        let o = SimRun::real_clock().duration(5).args([flag, value]).run();
        assert_eq!(o.status.code(), Some(2));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(flag) && err.contains(want), "{err}");
    }
}

/// Issue 23: a set that is not one whole run is refused by every command that reads sets,
/// naming the part: the first, a middle or the last part missing, a part given twice, a
/// part of another run.
#[test]
fn a_set_that_is_not_one_whole_run_is_refused_by_name_everywhere() {
    let split = temp("refuse.mcap");
    run(&split, &["--split-every", "10"]);
    let files = parts(&split);
    assert_eq!(files.len(), 5, "{files:?}");
    let dup = temp("refuse-copy-of-part-2.mcap");
    std::fs::copy(&files[2], &dup).unwrap();
    // The same set's names, another run (another start time).
    let other_dir = temp("other");
    std::fs::create_dir_all(&other_dir).unwrap();
    let other = other_dir.join("refuse.mcap");
    let o = SimRun::new()
        .seed(4)
        .freq_hz(5)
        .duration(25)
        .start_time("2026-12-15T10:30:00Z")
        .quiet()
        .overwrite()
        .args(["--split-every", "10"])
        .output(&other)
        .run();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let foreign = parts(&other)[2].clone();
    let name = |i: usize| format!("refuse-{i:04}.mcap");
    let without = |k: usize| -> Vec<PathBuf> {
        files
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != k)
            .map(|(_, f)| f.clone())
            .collect()
    };
    let mut twice = files.clone();
    twice.push(dup.clone());
    let mut mixed = without(2);
    mixed.push(foreign.clone());
    let cases: Vec<(&str, Vec<PathBuf>, Vec<String>)> = vec![
        (
            "first missing",
            without(0),
            vec!["part 0 is missing".into(), name(0)],
        ),
        (
            "middle missing",
            without(2),
            vec!["part 2 is missing".into(), name(2)],
        ),
        (
            "last missing",
            without(4),
            vec!["part 4 is missing".into(), name(4)],
        ),
        ("twice", twice, vec!["given twice".into(), "part 2".into()]),
        // Named as the other run's file (`2 runs given (…)`), or as the part it lacks
        // (`fit`, which fits several runs, reads each).
        ("another run", mixed, vec![name(2)]),
    ];
    let png = temp("refuse.png");
    let csv = temp("refuse.csv");
    let commands: Vec<Vec<String>> = vec![
        vec!["replay".into()],
        vec!["replay".into(), "--live".into(), "127.0.0.1:0".into()],
        vec![
            "export".into(),
            "--topic".into(),
            "/signal/delta_p".into(),
            "--overwrite".into(),
            "--output".into(),
            csv.display().to_string(),
        ],
        vec![
            "plot".into(),
            "--trend".into(),
            "--overwrite".into(),
            "--output".into(),
            png.display().to_string(),
        ],
        vec![
            "plot".into(),
            "--overwrite".into(),
            "--output".into(),
            png.display().to_string(),
        ],
        vec![
            "fit".into(),
            "--quiet".into(),
            "--max-evaluations".into(),
            "10".into(),
        ],
    ];
    for (case, inputs, says) in &cases {
        for cmd in &commands {
            let o = bin().args(cmd).args(inputs).output().unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(!o.status.success(), "{case}: {cmd:?} accepted the set");
            for s in says {
                assert!(err.contains(s.as_str()), "{case}: {cmd:?} said {err}");
            }
        }
    }
    assert!(
        !csv.exists() && !png.exists(),
        "nothing is written for a refused set"
    );
    for f in files.iter().chain([&dup]) {
        let _ = std::fs::remove_file(f);
    }
    let _ = std::fs::remove_dir_all(&other_dir);
}

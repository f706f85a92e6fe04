//! The help that guides (issue 22): every flag the README (and docs/ANALYSIS.md for the
//! analysis commands) names exists in `--help`, every flag of `--help` is documented
//! there, `run --help` is under headings with its defaults, no help speaks of flags its
//! command does not take; shell completions and man pages are generated from the same
//! definition.

use std::{
    collections::{BTreeMap, BTreeSet},
    path::Path,
};

use crate::harness::bin;

fn stdout_of(args: &[&str]) -> String {
    let o = bin().args(args).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)).unwrap()
}

/// The commands `pumpbench --help` lists.
fn commands() -> Vec<String> {
    let help = stdout_of(&["--help"]);
    let mut out = Vec::new();
    let mut inside = false;
    for line in help.lines() {
        if line.starts_with("Commands:") {
            inside = true;
            continue;
        }
        if inside {
            if !line.starts_with("  ") {
                break;
            }
            let name = line.split_whitespace().next().unwrap();
            if name != "help" {
                out.push(name.to_string());
            }
        }
    }
    assert!(out.len() >= 11, "{help}");
    out
}

/// The long flags of a help text's option lines (`  -x, --flag <V>  text` or `  --flag`).
fn help_flags(help: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for line in help.lines() {
        let t = line.trim_start();
        let t = t
            .strip_prefix(|c: char| c == '-')
            .filter(|r| {
                r.starts_with(|c: char| c.is_ascii_alphabetic()) && r.get(1..3) == Some(", ")
            })
            .map(|r| &r[3..])
            .unwrap_or(t);
        if let Some(rest) = t.strip_prefix("--") {
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                .collect();
            out.insert(format!("--{name}"));
        }
    }
    out
}

/// `--flag` tokens of a piece of text.
fn flags_in(text: &str) -> Vec<String> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i + 2 < b.len() {
        let before_ok = i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'-');
        if before_ok && b[i] == b'-' && b[i + 1] == b'-' && b[i + 2].is_ascii_lowercase() {
            let mut j = i + 2;
            while j < b.len() && (b[j].is_ascii_alphanumeric() || b[j] == b'-') {
                j += 1;
            }
            out.push(text[i..j].trim_end_matches('-').to_string());
            i = j;
        } else {
            i += 1;
        }
    }
    out
}

/// The code of a Markdown text: inline code spans and the lines of fenced blocks.
fn code_pieces(md: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut fenced = false;
    for line in md.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            out.push(line.to_string());
            continue;
        }
        let mut parts = line.split('`');
        parts.next();
        while let Some(code) = parts.next() {
            out.push(code.to_string());
            parts.next();
        }
    }
    out
}

/// Flags a document names, by the command they belong to: a piece of code that names
/// `pumpbench CMD` gives its flags to CMD; otherwise the flags go to the commands of the
/// section (a `## ` heading naming `pumpbench CMD` and further `CMD`s), or to "" (any
/// command) outside those. Code of other programs (`cargo`, `tools/…`, `python`) is skipped.
fn documented(md: &str, commands: &[String]) -> BTreeMap<String, BTreeSet<String>> {
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut section: Vec<String> = Vec::new();
    for chunk in md.split("\n## ") {
        let heading = chunk.lines().next().unwrap_or("");
        section.clear();
        if heading.contains("`pumpbench ") {
            for code in heading.split('`').skip(1).step_by(2) {
                let name = code.trim_start_matches("pumpbench ").trim();
                if commands.iter().any(|c| c == name) {
                    section.push(name.to_string());
                }
            }
        }
        for code in code_pieces(chunk) {
            let skip = ["cargo ", "tools/", "python", "./", "mcap "];
            if skip.iter().any(|s| code.trim_start().starts_with(s)) {
                continue;
            }
            // Per `pumpbench CMD` on the piece (a line may hold two commands); a piece that
            // starts with a command's name (`run --truth`) is that command's.
            let mut rest = code.as_str();
            let first = code.split_whitespace().next().unwrap_or("");
            let mut owner: Vec<String> =
                if code.contains(' ') && commands.iter().any(|c| c == first) {
                    vec![first.to_string()]
                } else {
                    section.clone()
                };
            loop {
                let Some(at) = rest.find("pumpbench ") else {
                    let keys = keys_of(&owner);
                    for f in flags_in(rest) {
                        for k in &keys {
                            out.entry(k.clone()).or_default().insert(f.clone());
                        }
                    }
                    break;
                };
                let keys = keys_of(&owner);
                for f in flags_in(&rest[..at]) {
                    for k in &keys {
                        out.entry(k.clone()).or_default().insert(f.clone());
                    }
                }
                rest = &rest[at + "pumpbench ".len()..];
                let word: String = rest.chars().take_while(|c| !c.is_whitespace()).collect();
                owner = if commands.contains(&word) {
                    vec![word]
                } else {
                    vec![String::new()]
                };
            }
        }
    }
    out
}

/// The key flags are filed under: "" (any command), a command, or the commands of a
/// section on several ("fit|export|import|plot": the flag belongs to one of them).
fn keys_of(owner: &[String]) -> Vec<String> {
    vec![owner.join("|")]
}

#[test]
fn every_flag_of_the_readme_is_in_the_help_and_every_help_flag_in_the_readme() {
    let commands = commands();
    let mut help: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for c in &commands {
        let mut flags = help_flags(&stdout_of(&[c, "--help"]));
        // Every command's own; the README says them once, for all.
        flags.remove("--help");
        flags.remove("--verbose");
        help.insert(c.clone(), flags);
    }
    let readme = read("README.md");
    let analysis = read("docs/ANALYSIS.md");
    let doc_readme = documented(&readme, &commands);
    let doc_analysis = documented(&analysis, &commands);
    let mut problems = Vec::new();
    // Documented → exists.
    for (doc, name) in [
        (&doc_readme, "README.md"),
        (&doc_analysis, "docs/ANALYSIS.md"),
    ] {
        for (cmd, flags) in doc {
            for f in flags {
                if f == "--help" || f == "--version" || f == "--verbose" {
                    continue;
                }
                let ok = if cmd.is_empty() {
                    help.values().any(|h| h.contains(f))
                } else {
                    cmd.split('|').any(|c| help[c].contains(f))
                };
                if !ok {
                    let whose = if cmd.is_empty() { "any command" } else { cmd };
                    problems.push(format!(
                        "{name} names {f} for {whose}, which its --help does not list"
                    ));
                }
            }
        }
    }
    // Exists → documented (the analysis commands in docs/ANALYSIS.md, which the README
    // points to for their flags).
    let analysis_commands = ["fit", "export", "import", "plot"];
    let of = |doc: &BTreeMap<String, BTreeSet<String>>, cmd: &str| -> BTreeSet<String> {
        doc.iter()
            .filter(|(k, _)| k.split('|').any(|c| c == cmd))
            .flat_map(|(_, v)| v.iter().cloned())
            .collect()
    };
    for (cmd, flags) in &help {
        let mut docs = of(&doc_readme, cmd);
        if analysis_commands.contains(&cmd.as_str()) {
            docs.extend(of(&doc_analysis, cmd));
        }
        for f in flags {
            if !docs.contains(f) {
                problems.push(format!("`{cmd} --help` lists {f}, which the README (or docs/ANALYSIS.md) does not document for {cmd}"));
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    // The README says -v and --verbose once, for every command.
    assert!(readme.contains("`-v`") && readme.contains("`--verbose`"));
}

#[test]
fn the_test_above_can_see_a_missing_flag() {
    // The parser of the README finds flags by command, in code spans and code blocks.
    let commands: Vec<String> = ["run", "model", "plot"].map(String::from).to_vec();
    let md = "## `pumpbench run`\n| `--sim` | x |\n```sh\npumpbench plot --trend x\n```\ntext `--duration T` and `pumpbench model --sweep a`, `model --csv F`\n## Other\n`--json`\n## `pumpbench model`, `plot`: two\n`--qav`\n";
    let d = documented(md, &commands);
    assert_eq!(
        d["run"],
        BTreeSet::from(["--sim".to_string(), "--duration".to_string()])
    );
    assert_eq!(d["plot"], BTreeSet::from(["--trend".to_string()]));
    assert_eq!(
        d["model"],
        BTreeSet::from(["--sweep".to_string(), "--csv".to_string()])
    );
    assert_eq!(d[""], BTreeSet::from(["--json".to_string()]));
    assert_eq!(d["model|plot"], BTreeSet::from(["--qav".to_string()]));
    let h = help_flags("Options:\n  -v, --verbose...  x\n      --sim  Use\n      --p0-kpa <P0_KPA>  p\n  -h, --help  Print\n");
    assert_eq!(
        h,
        BTreeSet::from(["--verbose", "--sim", "--p0-kpa", "--help"].map(String::from))
    );
}

#[test]
fn run_help_is_under_headings_with_defaults_and_no_stale_text() {
    let help = stdout_of(&["run", "--help"]);
    let headings = [
        "The unit and the link:",
        "The pump, the drive and the model:",
        "Acquisition and calibration:",
        "Recording:",
        "The simulated unit (with --sim):",
        "Live view:",
        "Output:",
    ];
    let mut at = 0;
    for h in headings {
        let i = help[at..]
            .find(&format!("\n{h}\n"))
            .unwrap_or_else(|| panic!("no heading {h:?} after byte {at}:\n{help}"));
        at += i + 1;
    }
    // Each flag under its heading.
    let section = |h: &str| {
        let i = help.find(&format!("\n{h}\n")).unwrap();
        let rest = &help[i + h.len() + 2..];
        // To the next heading (a line that does not start with a space).
        let end = rest
            .match_indices('\n')
            .map(|(i, _)| i + 1)
            .find(|&i| rest[i..].starts_with(|c: char| c.is_ascii_alphabetic()))
            .unwrap_or(rest.len());
        rest[..end].to_string()
    };
    for (h, flags) in [
        (
            "The unit and the link:",
            &["--sim", "--serial", "--can", "--balance"][..],
        ),
        (
            "The simulated unit (with --sim):",
            &[
                "--truth",
                "--seed",
                "--noise-v",
                "--e-kpa",
                "--throttle-area-mm2",
                "--sim-clock",
            ][..],
        ),
        (
            "Acquisition and calibration:",
            &["--sample-rate-hz", "--adc-bits", "--adc-vref-v", "--zero-s"][..],
        ),
        (
            "Recording:",
            &[
                "--output",
                "--overwrite",
                "--split-every",
                "--disk-margin-mb",
            ][..],
        ),
        (
            "Live view:",
            &["--live", "--live-control", "--foxglove"][..],
        ),
        ("Output:", &["--json", "--quiet", "--verbose"][..]),
    ] {
        let s = section(h);
        for f in flags {
            assert!(help_flags(&s).contains(*f), "{f} not under {h}:\n{s}");
        }
    }
    let line = |flag: &str| {
        let i = help
            .find(&format!("--{flag} "))
            .or_else(|| help.find(&format!("--{flag}\n")))
            .unwrap_or_else(|| panic!("--{flag}"));
        let rest = &help[i..];
        // The flag's text runs to the next flag or heading.
        let end = rest
            .match_indices('\n')
            .map(|(k, _)| k + 1)
            .find(|&k| {
                let l = &rest[k..];
                l.trim_start().starts_with('-') || l.starts_with(|c: char| c.is_ascii_alphabetic())
            })
            .unwrap_or(rest.len());
        rest[..end].split_whitespace().collect::<Vec<_>>().join(" ")
    };
    assert!(line("pump").contains("[default: I]"), "{}", line("pump"));
    assert!(
        line("p0-kpa").contains("[default: 30"),
        "{}",
        line("p0-kpa")
    );
    assert!(
        line("freq-hz").contains("[default: 3"),
        "{}",
        line("freq-hz")
    );
    for m in [
        "e-kpa",
        "eta-kpa-s",
        "nu",
        "rho-kg-m3",
        "throttle-area-mm2",
        "channel-height-um",
    ] {
        assert!(line(m).contains("[default: the preset's]"), "{}", line(m));
    }
    assert!(line("sample-rate-hz").contains("[default: 1000]"));
    assert!(!help.contains("--sweep"), "run takes no --sweep:\n{help}");
    // --quiet says what the README says.
    assert!(
        line("quiet")
            .contains("No status line and no info lines (warnings and errors are still printed)"),
        "{}",
        line("quiet")
    );
    let readme = read("README.md");
    assert!(readme.contains("| `--quiet` | | no status line and no info lines (warnings and errors are still printed) |"));
}

#[test]
fn no_help_lists_a_flag_its_command_refuses_and_plot_names_trend() {
    let replay = stdout_of(&["replay", "--help"]);
    assert!(!replay.contains("--live-control"), "{replay}");
    assert!(!replay.contains("--foxglove"), "{replay}");
    assert!(replay.contains("--live "), "{replay}");
    let top = stdout_of(&["--help"]);
    let plot = top
        .lines()
        .find(|l| l.trim_start().starts_with("plot "))
        .unwrap();
    assert!(plot.contains("--trend"), "{plot}");
    let model = stdout_of(&["model", "--help"]);
    assert!(model.contains("--sweep"));
}

#[test]
fn completions_are_generated_for_every_shell() {
    let bash = stdout_of(&["completions", "bash"]);
    assert!(bash.contains("_pumpbench()"), "{bash:.200}");
    for f in ["--sample-rate-hz", "--live-control", "--sweep", "--trend"] {
        assert!(bash.contains(f), "bash completion lacks {f}");
    }
    let zsh = stdout_of(&["completions", "zsh"]);
    assert!(zsh.starts_with("#compdef pumpbench"), "{zsh:.200}");
    assert!(zsh.contains("--adc-vref-v"));
    let fish = stdout_of(&["completions", "fish"]);
    assert!(fish.contains("complete -c pumpbench"));
    for shell in ["elvish", "powershell"] {
        assert!(!stdout_of(&["completions", shell]).is_empty());
    }
    let o = bin().args(["completions", "tcsh"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn man_pages_are_generated_for_every_command() {
    let top = stdout_of(&["man"]);
    assert!(top.contains(".TH pumpbench 1"), "{top:.300}");
    assert!(
        top.contains("completions") && top.contains("sim\\-unit"),
        "{top}"
    );
    let dir = std::env::temp_dir().join(format!("pumpbench-man-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let o = bin().args(["man", "--output", d]).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let commands = commands();
    for c in &commands {
        let page = std::fs::read_to_string(dir.join(format!("pumpbench-{c}.1")))
            .unwrap_or_else(|e| panic!("pumpbench-{c}.1: {e}"));
        assert!(
            page.contains(&format!(".TH pumpbench-{c} 1"))
                && page.contains(env!("CARGO_PKG_VERSION")),
            "{page:.200}"
        );
    }
    let run = std::fs::read_to_string(dir.join("pumpbench-run.1")).unwrap();
    assert!(run.contains("sample\\-rate\\-hz"), "{run:.500}");
    // Existing pages are replaced only with --overwrite.
    let o = bin().args(["man", "--output", d]).output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    let o = bin()
        .args(["man", "--output", d, "--overwrite"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    let _ = std::fs::remove_dir_all(&dir);
}

/// GitHub's anchor of a Markdown heading.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

fn anchors(md: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut fenced = false;
    for line in md.lines() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
        }
        if !fenced && line.starts_with('#') {
            let s = slug(line.trim_start_matches('#'));
            let mut k = 0;
            let mut name = s.clone();
            while !out.insert(name.clone()) {
                k += 1;
                name = format!("{s}-{k}");
            }
        }
    }
    out
}

#[test]
fn the_relative_links_of_the_readme_and_the_docs_resolve() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut docs = vec![
        root.join("README.md"),
        root.join("ARCHITECTURE.md"),
        root.join("firmware-protocol/README.md"),
        root.join("firmware/README.md"),
        root.join("recordings/README.md"),
    ];
    for e in std::fs::read_dir(root.join("docs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md") {
            docs.push(p);
        }
    }
    let mut broken = Vec::new();
    let mut checked = 0;
    for doc in docs.iter().filter(|d| d.exists()) {
        let text = std::fs::read_to_string(doc).unwrap();
        for (i, _) in text.match_indices("](") {
            let rest = &text[i + 2..];
            let Some(end) = rest.find(')') else { continue };
            let target = rest[..end].trim();
            if target.contains("://") || target.starts_with("mailto:") || target.is_empty() {
                continue;
            }
            checked += 1;
            let (file, anchor) = target.split_once('#').unwrap_or((target, ""));
            let path = if file.is_empty() {
                doc.clone()
            } else {
                doc.parent().unwrap().join(file)
            };
            let name = doc.strip_prefix(root).unwrap().display().to_string();
            if !path.exists() {
                broken.push(format!("{name}: {target}: no such file"));
                continue;
            }
            if !anchor.is_empty() && path.extension().is_some_and(|x| x == "md") {
                let heads = anchors(&std::fs::read_to_string(&path).unwrap());
                if !heads.contains(anchor) {
                    broken.push(format!("{name}: {target}: no heading with that anchor"));
                }
            }
        }
    }
    assert!(checked > 20, "{checked} links");
    assert!(broken.is_empty(), "{}", broken.join("\n"));
    assert_eq!(
        slug("`pumpbench fit`, `export`: analysis"),
        "pumpbench-fit-export-analysis"
    );
    assert_eq!(
        slug("Speed (`cargo bench --bench fit`)"),
        "speed-cargo-bench---bench-fit"
    );
}

#[test]
fn the_live_page_asks_before_stop_and_vent_and_says_they_end_the_run() {
    let page = read("crates/runtime/src/live/page.html");
    for id in ["btn-stop", "btn-vent"] {
        let handler = page
            .lines()
            .find(|l| l.contains(&format!("$(\"{id}\").onclick")))
            .unwrap_or_else(|| panic!("no handler for {id}"));
        assert!(handler.contains("confirm("), "{handler}");
        let button = page
            .lines()
            .find(|l| l.contains(&format!("id=\"{id}\"")))
            .unwrap();
        assert!(button.contains("ends the run"), "{button}");
    }
    assert!(page.contains("ENDS_RUN") && page.contains("exit code 130"));
    // A paused replay reads "paused", also after a seek (whose replayed events say running).
    assert!(page.contains(r#"replayPaused && recordedPhase !== "done" ? "paused""#));
    assert!(page.contains("replayPaused = !!r.paused;\n  showPhase();"));
}

//! The conformance suite in-process against the simulated unit, on tokio's paused clock:
//! the reference unit passes every check, and each deliberate deviation fails the check
//! that names it while the checks it has nothing to do with still pass.

use firmware_protocol::{HostMsg, UnitMsg};
use pumpbench_conformance::{run_suite, Report, Verdict};
use pumpbench_runtime::{link::split_stream, unit_task::serve_stream};
use pumpbench_unit::{Deviation, SimUnit, UnitSettings};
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
        "frames.cobs_254",
        "frames.no_trailing_01",
        "order.status_prompted",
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
            &[
                "config.p0_above_limit",
                "config.rate_zero",
                "config.order.busy_first",
            ],
        ),
        Deviation::WrongVersion => (
            "hello.reply",
            &["hello.unsupported_version", "state.configured.hello"],
        ),
        Deviation::Cobs254 => (
            "frames.cobs_254",
            &["frames.bad_crc", "sampling.batches", "sampling.long_frames"],
        ),
        Deviation::TrailingCode => (
            "frames.no_trailing_01",
            &["frames.cobs_254", "frames.bad_crc", "sampling.long_frames"],
        ),
        Deviation::UnpromptedStatus => (
            "order.status_prompted",
            &["hello.reply", "config.rate_zero", "frames.bad_crc"],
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

/// A unit that answers nothing (unpowered, the wrong port or baud): the suite says so
/// after the Hello checks and a few more Heartbeats, not after waiting in vain on every
/// check.
#[tokio::test(start_paused = true)]
async fn a_dead_unit_is_reported_as_not_answering_without_running_every_check() {
    // The other end of the pipe is held open and never written: nothing answers.
    let (host, _dead_unit) = tokio::io::duplex(8 * firmware_protocol::MAX_FRAME_SIZE);
    let (tx, rx) = split_stream::<_, HostMsg, UnitMsg>(host);
    let t0 = tokio::time::Instant::now();
    let report = run_suite(tx, rx, "memory").await.expect("the suite ends");
    let took = t0.elapsed();
    print!("{}", report.table());
    let dead = report.check("unit.answers").expect("a unit.answers row");
    assert_eq!(dead.verdict, Verdict::Fail);
    assert!(dead.observed.contains("not answering"), "{}", dead.observed);
    // The Hello checks and this one: nothing else waited for an answer.
    assert!(
        report.checks.len() <= 5,
        "{} checks ran",
        report.checks.len()
    );
    assert!(report.check("state.unconfigured.start_now").is_none());
    // Virtual time (the paused clock): 8 messages of 500 ms each.
    assert!(
        took <= std::time::Duration::from_secs(5),
        "{took:?} of waiting before saying so"
    );
}

// ----- every MUST of the spec maps to a check (firmware-protocol/conformance-map.toml) -----

/// The normative sentences of the spec: every sentence (a table row counts as one) that says
/// "must", "is refused" or "is answered", outside code blocks, with `**` removed and
/// whitespace collapsed. The RFC 2119 sentence that defines the words is not a rule.
fn normative_sentences(readme: &str) -> Vec<String> {
    let mut blocks: Vec<String> = Vec::new();
    let mut current = String::new();
    let mut in_code = false;
    let flush = |current: &mut String, blocks: &mut Vec<String>| {
        if !current.trim().is_empty() {
            blocks.push(std::mem::take(current));
        }
        current.clear();
    };
    for line in readme.lines() {
        let s = line.trim();
        if s.starts_with("```") {
            in_code = !in_code;
            flush(&mut current, &mut blocks);
            continue;
        }
        if in_code {
            continue;
        }
        if s.is_empty() || s.starts_with('#') {
            flush(&mut current, &mut blocks);
            continue;
        }
        if s.starts_with('|') {
            flush(&mut current, &mut blocks);
            blocks.push(s.to_string());
            continue;
        }
        let numbered = s
            .split_once(". ")
            .is_some_and(|(n, _)| !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()));
        if s.starts_with("- ") || numbered {
            flush(&mut current, &mut blocks);
        }
        current.push(' ');
        current.push_str(s);
    }
    flush(&mut current, &mut blocks);
    let mut out = Vec::new();
    for block in blocks {
        let text = block.replace("**", "");
        let text = text.split_whitespace().collect::<Vec<_>>().join(" ");
        let text = text
            .strip_prefix("- ")
            .map(str::to_string)
            .unwrap_or_else(|| match text.split_once(". ") {
                Some((n, rest)) if n.chars().all(|c| c.is_ascii_digit()) => rest.to_string(),
                _ => text.clone(),
            });
        // Sentences end at ". " before an upper-case letter, a backtick, `*` or `(`.
        let chars: Vec<char> = text.chars().collect();
        let mut start = 0;
        let mut sentences = Vec::new();
        for i in 0..chars.len() {
            let end = matches!(chars[i], '.' | '!' | '?')
                && chars.get(i + 1) == Some(&' ')
                && chars
                    .get(i + 2)
                    .is_some_and(|c| c.is_uppercase() || matches!(c, '`' | '*' | '('));
            if end {
                sentences.push(chars[start..=i].iter().collect::<String>());
                start = i + 2;
            }
        }
        if start < chars.len() {
            sentences.push(chars[start..].iter().collect::<String>());
        }
        for s in sentences {
            let lower = s.to_lowercase();
            let words: Vec<&str> = lower
                .split(|c: char| !c.is_alphanumeric())
                .filter(|w| !w.is_empty())
                .collect();
            let normative = words.contains(&"must")
                || words
                    .windows(2)
                    .any(|w| w == ["is", "refused"] || w == ["is", "answered"]);
            if normative && !s.contains("RFC 2119") {
                out.push(s.trim().to_string());
            }
        }
    }
    out
}

#[derive(serde::Deserialize)]
struct SpecMap {
    rule: Vec<MappedRule>,
}

#[derive(serde::Deserialize)]
struct MappedRule {
    sentence: String,
    checks: Vec<String>,
}

#[tokio::test(start_paused = true)]
async fn every_normative_sentence_maps_to_a_check() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("firmware-protocol/README.md")).unwrap();
    let map: SpecMap = toml::from_str(
        &std::fs::read_to_string(root.join("firmware-protocol/conformance-map.toml")).unwrap(),
    )
    .expect("the mapping parses");
    let sentences = normative_sentences(&readme);
    assert!(
        sentences.len() >= 28,
        "found only {} sentences",
        sentences.len()
    );
    let unmapped: Vec<&String> = sentences
        .iter()
        .filter(|s| !map.rule.iter().any(|r| s.starts_with(&r.sentence)))
        .collect();
    assert!(
        unmapped.is_empty(),
        "normative sentences without a check: {unmapped:#?}"
    );
    let stale: Vec<&str> = map
        .rule
        .iter()
        .filter(|r| !sentences.iter().any(|s| s.starts_with(&r.sentence)))
        .map(|r| r.sentence.as_str())
        .collect();
    assert!(
        stale.is_empty(),
        "entries that match no sentence: {stale:#?}"
    );
    // Every named row runs (against the reference unit), every named test exists.
    let report = suite_against(&[]).await;
    let ids: Vec<&str> = report.checks.iter().map(|c| c.id.as_str()).collect();
    for rule in &map.rule {
        assert!(!rule.checks.is_empty(), "{}: no check", rule.sentence);
        for check in &rule.checks {
            if let Some(test) = check.strip_prefix("test:") {
                let (file, function) = test.split_once("::").expect("test:FILE::FUNCTION");
                let source = std::fs::read_to_string(root.join(file))
                    .unwrap_or_else(|e| panic!("{check}: {e}"));
                assert!(
                    source.contains(&format!("fn {function}(")),
                    "{check}: no such test"
                );
            } else if let Some(prefix) = check.strip_suffix('*') {
                assert!(
                    ids.iter().any(|id| id.starts_with(prefix)),
                    "{check}: no row under it"
                );
            } else {
                assert!(
                    ids.contains(&check.as_str()),
                    "{check}: not a row of the suite"
                );
            }
        }
    }
}

#[test]
fn the_sentence_splitter_finds_rules_in_lists_tables_and_paragraphs() {
    let text = "# T\n\nA unit may do X. It must do Y when\nZ holds. Done.\n\n- First **must** item.\n- Second item.\n\n| a | b is refused |\n\n```text\ncode must not count\n```\n\n**Must** and may are used as in RFC 2119: ok.\n";
    assert_eq!(
        normative_sentences(text),
        [
            "It must do Y when Z holds.",
            "First must item.",
            "| a | b is refused |"
        ]
    );
}

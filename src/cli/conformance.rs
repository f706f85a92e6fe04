//! `pumpbench conformance`: runs the conformance suite ([`pumpbench_conformance`]) against a
//! unit on a serial port or CAN and prints a pass/fail table (or JSON).
//!
//! Exit codes: 0 every check passed, 1 a check failed or the link failed, 2 usage error.

use anyhow::Context;

use pumpbench_conformance::{run_suite, SPEC_SILENT_RULES};
use pumpbench_runtime::link::open_host_link;

/// Arguments of `pumpbench conformance`.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("link").required(true).args(["serial", "can"])))]
pub struct ConformanceArgs {
    /// The unit's serial port, `PORT[@BAUD]` (default 921600 baud).
    #[arg(long)]
    pub serial: Option<String>,
    /// The unit's CAN interface, `IFACE` or `slcan:PORT[@BAUD]` (the bad-frame checks are
    /// skipped on CAN).
    #[arg(long, value_name = "IFACE")]
    pub can: Option<String>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Also print the rules the suite assumes where the spec is silent.
    #[arg(long)]
    pub rules: bool,
}

/// Runs the suite; the exit code is 0 when every check passed, 1 when one failed.
pub fn run(a: ConformanceArgs) -> anyhow::Result<u8> {
    let spec = crate::cli::usage::usage(crate::cli::run::real_link_spec(
        a.serial.as_deref(),
        a.can.as_deref(),
    ))?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    let report = runtime.block_on(async {
        let (tx, rx) = open_host_link(&spec)
            .await
            .with_context(|| format!("opening {spec}"))?;
        run_suite(tx, rx, spec.to_string())
            .await
            .with_context(|| format!("conformance run on {spec}"))
    })?;
    if let Some(c) = report
        .check("unit.answers")
        .filter(|c| c.verdict == pumpbench_conformance::Verdict::Fail)
    {
        eprintln!("error: {spec}: {}", c.observed);
    }
    if a.json {
        let mut value = serde_json::to_value(&report).context("encoding the report")?;
        if a.rules {
            value["spec_silent_rules"] = serde_json::json!(SPEC_SILENT_RULES);
        }
        outln!("{value}");
    } else {
        out!("{}", report.table());
        if a.rules {
            outln!("\nRules assumed where the spec is silent (as the reference sim-unit does):");
            for rule in SPEC_SILENT_RULES {
                outln!("- {rule}");
            }
        }
    }
    Ok(if report.all_passed() { 0 } else { 1 })
}

//! `pumpbench export FILE.mcap --topic T [--topic T2 …] --format csv --output OUT.csv`:
//! any recorded topic at its full rate as CSV (see docs/ANALYSIS.md for the columns).

use crate::analysis::export::{export_csv, ExportError};
use crate::analysis::output::AtomicFile;
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

/// Output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// Comma-separated values with a header row.
    Csv,
}

/// Arguments of `pumpbench export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The recording.
    pub file: PathBuf,
    /// Topic to export (repeat for several: a `topic` column comes first), e.g.
    /// /signal/q_measured, /model/q, /signal/delta_p, /signal/volts, /lines/pressure,
    /// /unit/raw_batch, /unit/step, /balance/reading.
    #[arg(long = "topic", required = true)]
    pub topics: Vec<String>,
    /// Output format.
    #[arg(long, value_enum, default_value = "csv")]
    pub format: Format,
    /// Output file, `-` for standard output.
    #[arg(long)]
    pub output: PathBuf,
    /// Replace an existing output file.
    #[arg(long)]
    pub overwrite: bool,
}

/// Runs `pumpbench export`.
pub fn run(a: ExportArgs) -> Result<u8> {
    if !a.file.exists() {
        bail!("{}: no such file", a.file.display());
    }
    for (i, t) in a.topics.iter().enumerate() {
        if a.topics[..i].contains(t) {
            bail!("--topic {t} is given twice");
        }
    }
    let Format::Csv = a.format;
    let report = if a.output.as_os_str() == "-" {
        let stdout = std::io::stdout();
        let mut w = std::io::BufWriter::new(stdout.lock());
        match export_csv(&a.file, &a.topics, &mut w) {
            // The reader closed the pipe (`| head`): not an error.
            Err(ExportError::Write(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => {
                return Ok(0)
            }
            r => r.with_context(|| format!("exporting {}", a.file.display()))?,
        }
    } else {
        let mut f = AtomicFile::create(&a.output, a.overwrite)?;
        let r = export_csv(&a.file, &a.topics, &mut f)
            .with_context(|| format!("exporting {}", a.file.display()))?;
        f.commit()?;
        r
    };
    if let Some(d) = &report.damage {
        let kept: u64 = report.messages.values().sum();
        eprintln!(
            "warning: {}",
            d.warning(&a.file.display().to_string(), kept as usize)
        );
    }
    if report.undecodable > 0 {
        eprintln!(
            "warning: {} messages were not valid JSON and were skipped",
            report.undecodable
        );
    }
    if a.output.as_os_str() != "-" {
        eprintln!("{} rows → {}", report.rows, a.output.display());
    }
    Ok(0)
}

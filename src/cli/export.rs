//! `pumpbench export FILE.mcap --topic T [--topic T2 …] --format csv|parquet --output OUT`:
//! any recorded topic at its full rate as CSV or Parquet (see docs/ANALYSIS.md for the
//! columns).

use crate::cli::progress::{Mode, Progress};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use pumpbench_analysis::export::{export_csv_set, export_parquet_set, ExportError};
use pumpbench_record::output::AtomicFile;
use std::path::PathBuf;

/// Output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// Comma-separated values with a header row.
    Csv,
    /// Apache Parquet: typed columns (f64, i64, boolean, text; nullable), uncompressed; a
    /// folder of them reads as one table in pandas, polars, DuckDB or Spark.
    Parquet,
}

/// Arguments of `pumpbench export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The recording: one file, or the parts of a split recording (or a folder holding
    /// them), exported as one run: one header, the parts' rows in order.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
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
    /// No progress (on a terminal a bar, otherwise a line every 5 s).
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `pumpbench export`.
pub fn run(a: ExportArgs) -> Result<u8> {
    let parts = crate::cli::usage::usage(check(&a))?;
    let parts = parts.as_slice();
    let progress = Progress::start(
        Mode::detect(a.quiet),
        &format!("export {}", parts[0].display()),
        Some(parts.len() as u64),
        "files",
    );
    let report = match (a.format, a.output.as_os_str() == "-") {
        (Format::Csv, true) => {
            let stdout = std::io::stdout();
            let mut w = std::io::BufWriter::new(stdout.lock());
            match export_csv_set(parts, &a.topics, &mut w) {
                // The reader closed the pipe (`| head`): not an error.
                Err(ExportError::Write(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => {
                    return Ok(0)
                }
                r => r.with_context(|| format!("exporting {}", parts[0].display()))?,
            }
        }
        (Format::Parquet, true) => {
            let w = std::io::BufWriter::new(std::io::stdout());
            export_parquet_set(parts, &a.topics, w)
                .with_context(|| format!("exporting {}", parts[0].display()))?
        }
        (format, false) => {
            let mut f = AtomicFile::create(&a.output, a.overwrite)?;
            let r = match format {
                Format::Csv => export_csv_set(parts, &a.topics, &mut f),
                Format::Parquet => export_parquet_set(parts, &a.topics, &mut f),
            }
            .with_context(|| format!("exporting {}", parts[0].display()))?;
            f.commit()?;
            r
        }
    };
    progress.set_position(parts.len() as u64);
    progress.finish();
    for w in &report.damaged_parts {
        eprintln!("warning: {w}");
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

/// The flags and paths, before anything is read: the parts of one run.
fn check(a: &ExportArgs) -> Result<Vec<PathBuf>> {
    let files = crate::cli::fit::expand_recordings(&a.files)?;
    let runs = pumpbench_record::inputs::group_runs(&files);
    let [parts] = runs.as_slice() else {
        bail!(
            "{} runs given ({}): export takes one run, a file or the parts of one split recording",
            runs.len(),
            runs.iter()
                .map(|r| r[0].display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    for (i, t) in a.topics.iter().enumerate() {
        if a.topics[..i].contains(t) {
            bail!("--topic {t} is given twice");
        }
    }
    if a.output.as_os_str() != "-" {
        let inputs: Vec<(&str, &std::path::Path)> =
            files.iter().map(|f| ("FILE", f.as_path())).collect();
        crate::cli::paths::refuse_clashes(&inputs, &[("--output", Some(a.output.as_path()))])?;
    }
    if a.output.as_os_str() != "-" && a.output.exists() && !a.overwrite {
        bail!(
            "--output {} already exists (give --overwrite to replace it)",
            a.output.display()
        );
    }
    Ok(parts.clone())
}

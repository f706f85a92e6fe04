//! `pumpbench export FILE.mcap --topic T [--topic T2 …] --format csv --output OUT.csv`:
//! any recorded topic at its full rate as CSV (see docs/ANALYSIS.md for the columns).

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use pumpbench_analysis::export::export_csv;
use pumpbench_analysis::export::ExportError;
use pumpbench_analysis::export::ExportReport;
use pumpbench_record::output::AtomicFile;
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
}

/// Runs `pumpbench export`.
pub fn run(a: ExportArgs) -> Result<u8> {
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
    let Format::Csv = a.format;
    let report = if a.output.as_os_str() == "-" {
        let stdout = std::io::stdout();
        let mut w = std::io::BufWriter::new(stdout.lock());
        match export_parts(parts, &a.topics, &mut w) {
            // The reader closed the pipe (`| head`): not an error.
            Err(ExportError::Write(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => {
                return Ok(0)
            }
            r => r.with_context(|| format!("exporting {}", parts[0].display()))?,
        }
    } else {
        let mut f = AtomicFile::create(&a.output, a.overwrite)?;
        let r = export_parts(parts, &a.topics, &mut f)
            .with_context(|| format!("exporting {}", parts[0].display()))?;
        f.commit()?;
        r
    };
    if let Some(d) = &report.damage {
        let kept: u64 = report.messages.values().sum();
        eprintln!(
            "warning: {}",
            d.warning(&parts[parts.len() - 1].display().to_string(), kept as usize)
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

/// Exports the parts of one run in order: the first part's header, then every part's rows
/// (each part has the same topics, hence the same header).
fn export_parts(
    parts: &[PathBuf],
    topics: &[String],
    out: &mut impl std::io::Write,
) -> Result<ExportReport, ExportError> {
    let mut total = ExportReport::default();
    for (k, p) in parts.iter().enumerate() {
        let r = if k == 0 {
            export_csv(p, topics, out)
        } else {
            export_csv(
                p,
                topics,
                &mut SkipFirstLine {
                    inner: out,
                    done: false,
                },
            )
        }?;
        total.rows += r.rows;
        for (t, n) in r.messages {
            *total.messages.entry(t).or_default() += n;
        }
        total.undecodable += r.undecodable;
        if r.truncated.is_some() {
            total.truncated = r.truncated;
        }
        if total.damage.is_none() {
            total.damage = r.damage;
        }
    }
    Ok(total)
}

/// Drops everything up to and including the first newline (a later part's header).
struct SkipFirstLine<'a, W: std::io::Write> {
    inner: &'a mut W,
    done: bool,
}

impl<W: std::io::Write> std::io::Write for SkipFirstLine<'_, W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.done {
            return self.inner.write(buf);
        }
        if let Some(i) = buf.iter().position(|&b| b == b'\n') {
            self.done = true;
            self.inner.write_all(&buf[i + 1..])?;
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

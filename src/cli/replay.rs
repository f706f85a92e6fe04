//! `pumpbench replay FILE.mcap`: re-runs the signal chain and the model over a recording's
//! raw samples, step events and balance readings, reports the same summary as `run`, and
//! checks the recomputed channels against the recorded ones.

use crate::cli::progress::{part_of, Mode, Progress};
use anyhow::{bail, Result};
use clap::Args;
use pumpbench_analysis::replay::replay_stream_observed;
use std::path::{Path, PathBuf};

/// Arguments of `pumpbench replay`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recording: one file, the parts of a split recording (`run-0000.mcap
    /// run-0001.mcap …`, in any order) or a folder holding them, replayed as one run.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
    /// Print the summary as JSON (the same object as `run --json`, plus the comparison).
    #[arg(long)]
    pub json: bool,
    /// Write the recomputed channels to a new MCAP file.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Export the recomputed decimated samples as CSV.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Replace --output or --csv if it exists.
    #[arg(long)]
    pub overwrite: bool,
    /// No progress (on a terminal a spinner, otherwise a line every 5 s).
    #[arg(long)]
    pub quiet: bool,
    /// Play the recording on the live page (`--live [ADDR]`; pause, speed, seek).
    #[command(flatten)]
    pub live: crate::cli::live::ReplayLiveArgs,
}

/// Runs `pumpbench replay`.
pub fn run(a: ReplayArgs) -> Result<u8> {
    let files = crate::cli::usage::usage(check(&a))?;
    if a.live.live.is_some() {
        return crate::cli::live::replay_live(&files, &a.live);
    }
    let progress = Progress::start(
        Mode::detect(a.quiet),
        &format!("replay {}", files[0].display()),
        None,
        "",
    );
    let replayed = (|| -> Result<_> {
        let mut parts_read = |parts| {
            if let Some(p) = part_of(parts) {
                progress.set_message(p);
            }
        };
        Ok(match &a.csv {
            Some(path) => {
                let mut w = pumpbench_record::output::AtomicFile::create(path, a.overwrite)?;
                let r = replay_stream_observed(
                    &files,
                    a.output.as_deref(),
                    Some(&mut w),
                    None,
                    &mut parts_read,
                )?;
                w.commit()?;
                r
            }
            None => {
                replay_stream_observed(&files, a.output.as_deref(), None, None, &mut parts_read)?
            }
        })
    })();
    progress.finish();
    let report = replayed?;
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    if a.json {
        outln!("{}", serde_json::to_string(&report)?);
    } else {
        crate::cli::run::print_summary(&report.summary)?;
        for (k, v) in &report.recomputed_max_abs_diff {
            outln!("recomputed vs recorded, max |Δ| {k}: {v:.3e}");
        }
    }
    Ok(0)
}

/// The flags and paths, before anything is read: the files of one run.
fn check(a: &ReplayArgs) -> Result<Vec<PathBuf>> {
    let files = crate::cli::fit::expand_recordings(&a.files)?;
    let runs = pumpbench_record::inputs::group_runs(&files);
    let [files] = runs.as_slice() else {
        bail!(
            "{} runs given ({}): replay takes one run, a file or the parts of one split recording",
            runs.len(),
            runs.iter()
                .map(|r| r[0].display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    let outputs = [
        ("--output", a.output.as_deref()),
        ("--csv", a.csv.as_deref()),
    ];
    let inputs: Vec<(&str, &Path)> = files.iter().map(|f| ("FILE", f.as_path())).collect();
    crate::cli::paths::refuse_clashes(&inputs, &outputs)?;
    for (flag, path) in outputs {
        if let Some(p) = path.filter(|p| p.exists() && !a.overwrite) {
            bail!(
                "{flag} {} already exists (give --overwrite to replace it)",
                p.display()
            );
        }
    }
    Ok(files.clone())
}

//! `pumpbench completions SHELL` (clap_complete) and `pumpbench man` (clap_mangen): both
//! generated from the same command definition as the parser and `--help`.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::{io::Write, path::PathBuf};

/// Arguments of `pumpbench completions`.
#[derive(Debug, Args)]
pub struct CompletionsArgs {
    /// The shell: bash, zsh, fish, elvish or powershell. E.g. bash:
    /// `pumpbench completions bash > ~/.local/share/bash-completion/completions/pumpbench`.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

/// Arguments of `pumpbench man`.
#[derive(Debug, Args)]
pub struct ManArgs {
    /// Write `pumpbench.1` and one page per command (`pumpbench-run.1`, …) into this folder
    /// (created if missing) instead of printing `pumpbench.1` on stdout.
    #[arg(long, value_name = "DIR", help_heading = crate::cli::HEADING_OUTPUT)]
    pub output: Option<PathBuf>,
    /// Replace existing pages in --output.
    #[arg(long, requires = "output", help_heading = crate::cli::HEADING_OUTPUT)]
    pub overwrite: bool,
}

/// Prints the completion script.
pub fn completions(a: &CompletionsArgs) -> Result<()> {
    let mut cmd = crate::cli::command();
    let mut buf = Vec::new();
    clap_complete::generate(a.shell, &mut cmd, "pumpbench", &mut buf);
    std::io::stdout()
        .lock()
        .write_all(&buf)
        .context("writing to standard output")
}

/// The man pages: `pumpbench.1`, then `pumpbench-COMMAND.1` for every command.
pub fn man_pages() -> Result<Vec<(String, Vec<u8>)>> {
    let cmd = crate::cli::command();
    let mut pages = Vec::new();
    let mut top = Vec::new();
    clap_mangen::Man::new(cmd.clone())
        .render(&mut top)
        .context("rendering the man page")?;
    pages.push(("pumpbench.1".to_string(), top));
    for sub in cmd.get_subcommands() {
        let name = format!("pumpbench-{}", sub.get_name());
        let sub = sub
            .clone()
            .name(name.clone())
            .bin_name(name.clone())
            .version(env!("CARGO_PKG_VERSION"));
        let mut page = Vec::new();
        clap_mangen::Man::new(sub)
            .render(&mut page)
            .with_context(|| format!("rendering the man page of {name}"))?;
        pages.push((format!("{name}.1"), page));
    }
    Ok(pages)
}

/// Prints `pumpbench.1`, or writes every page into `--output DIR`.
pub fn man(a: &ManArgs) -> Result<()> {
    let Some(dir) = &a.output else {
        let pages = man_pages()?;
        return std::io::stdout()
            .lock()
            .write_all(&pages[0].1)
            .context("writing to standard output");
    };
    crate::cli::usage::usage(check_output(dir, a.overwrite))?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let pages = man_pages()?;
    for (name, bytes) in &pages {
        let path = dir.join(name);
        let mut f = pumpbench_record::output::AtomicFile::create(&path, a.overwrite)?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", path.display()))?;
        f.commit()
            .with_context(|| format!("writing {}", path.display()))?;
    }
    eprintln!("{} man pages → {}", pages.len(), dir.display());
    Ok(())
}

fn check_output(dir: &std::path::Path, overwrite: bool) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        bail!("--output {}: is not a folder", dir.display());
    }
    if !overwrite && dir.join("pumpbench.1").exists() {
        bail!(
            "--output {}: pumpbench.1 already exists there (give --overwrite to replace the pages)",
            dir.display()
        );
    }
    Ok(())
}
